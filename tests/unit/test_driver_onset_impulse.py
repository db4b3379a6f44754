"""How the driver starts a reflex (companion/core/driver.py): it hands the reflex the force impulse between the
collision's onset and its first tick, so that the impedance reflex's glide does not depend on the IMU rate, and
the pre-empting tick does not delay the next one."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config.vehicle import load_vehicle
from companion.core.control.controller import ControllerParams, ControlState, ReactionKind
from companion.core.driver import ONSET_IMPULSE_MAX_STEP_S, ONSET_IMPULSE_WINDOW_S, Driver
from companion.core.supervision.supervisor import Detection
from tests.unit.test_driver import output, run

F_X_N = -3.0  # the low-passed estimate right after a rigid impact (K_I^f = 3, ~1 N s)


@pytest.fixture(scope="module")
def vehicle():  # type: ignore[no-untyped-def]
    return load_vehicle("paper-quad")


def test_the_onset_impulse_is_the_trapezoid_from_the_estimate_before_the_onset(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN estimates every 4 ms: zero up to 1.000 s, F_X_N from the onset sample at 1.004 s on
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.IMPEDANCE))
    run(d, 0.0, 1.004)
    for t in (1.004, 1.008):
        d.on_output(output(t, f=(F_X_N, 0.0, 0.0)))
    # THEN the onset interval counts half (the pulse lies somewhere in it), each later interval in full
    ix, iy, iz = d.onset_impulse(1.004, 1.008)
    assert ix == pytest.approx(0.5 * 0.004 * F_X_N + 0.004 * F_X_N, rel=1e-9)
    assert (iy, iz) == (0.0, 0.0)
    # a window too old is cut at ONSET_IMPULSE_WINDOW_S before the tick
    assert d.onset_impulse(0.0, 1.008)[0] == pytest.approx(ix, rel=1e-9)
    assert d.onset_impulse(1.008 - ONSET_IMPULSE_WINDOW_S, 1.008)[0] == pytest.approx(ix, rel=1e-9)


def test_no_impulse_across_a_gap_in_the_estimates(vehicle) -> None:  # type: ignore[no-untyped-def]
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.IMPEDANCE))
    run(d, 0.0, 1.0)
    t = 1.0 + 2 * ONSET_IMPULSE_MAX_STEP_S  # estimates missing (rejected samples) across the onset
    d.on_output(output(t, f=(F_X_N, 0.0, 0.0)))
    assert d.onset_impulse(t, t) == (0.0, 0.0, 0.0)


def test_the_impedance_reflex_starts_with_the_onset_impulse(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN two impedance drivers, one detecting on the onset sample, one a sample later (a slower IMU)
    p = ControllerParams(reaction=ReactionKind.IMPEDANCE)
    v_d = []
    for late in (False, True):
        d = Driver(vehicle, p)
        run(d, 0.0, 1.5)  # estimates up to 1.496 s
        t_c = 1.5
        det = Detection(t_c, (1.0, 0.0, 0.0), (-0.27, 0.0, -1.0), (-0.27, 0.0, 0.0))
        t_r = t_c + (0.004 if late else 0.0)
        if late:
            d.on_output(output(t_c, f=(F_X_N, 0.0, 0.0)))
        tk = d.on_output(output(t_r, f=(F_X_N, 0.0, 0.0), detections=[det]))
        assert tk is not None and tk.output.state is ControlState.REFLEX
        v_d.append(tk.output.reference.vel_ned[0])
    # THEN the later reflex's damping reference carries the target dynamics' velocity from the extra interval
    g = p.k_r / p.m_v_kg
    assert v_d[0] == pytest.approx(g * 0.5 * 0.004 * F_X_N, rel=1e-9)
    assert v_d[1] == pytest.approx(g * 1.5 * 0.004 * F_X_N, rel=1e-9)


def test_the_impedance_glide_hardly_depends_on_the_imu_rate() -> None:
    # GIVEN the paper's wall flown in process with the impedance reflex, IMU at 1 kHz and at 250 Hz
    from companion.evaluate.closed_loop import ClosedLoop
    from companion.evaluate.run import controller_params, pipeline_config
    from sim.scenario import load_scenario

    rest = []
    for rate in (1000.0, 250.0):
        sc = load_scenario("wall")
        sc = sc.model_copy(update={"imu": sc.imu.model_copy(update={"rate_hz": rate})})
        cl = ClosedLoop(sc, pipeline_config(sc), controller_params("impedance", None, 100.0)).run()
        rest.append(cl.evaluation.sim.truth.data[-1, 1:4].copy())
    # THEN the ~2.8 m glides end within 2 cm (3.6 cm apart before the onset impulse: 1.2 cm per ms of period)
    assert np.linalg.norm(rest[0] - rest[1]) < 0.02, rest


def test_a_pre_empting_tick_starts_the_schedule_anew(vehicle) -> None:  # type: ignore[no-untyped-def]
    # GIVEN two drivers on one 250 Hz stream with a 100 Hz control rate, a detection between two scheduled ticks
    # in one of them
    samples = [0.004 * k for k in range(1, 400)]
    plain = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP))
    ticks_plain = [t for t in samples if plain.on_output(output(t)) is not None]
    t_det = next(t for t in samples if t > 1.0 and t not in ticks_plain)
    det = Detection(t_det, (-1.0, 0.0, 0.0), (1.0, 0.0, -1.0), (0.27, 0.0, 0.0))
    hit = Driver(vehicle, ControllerParams(reaction=ReactionKind.STOP))
    ticks_hit = [t for t in samples if hit.on_output(output(t, detections=[det] if t == t_det else [])) is not None]
    # THEN the schedule before it is unchanged, and the reflex's ticks follow its first a period apart (on the
    # first sample at or after each mark): the first setpoint is held for one period, never longer
    assert [t for t in ticks_hit if t < t_det] == [t for t in ticks_plain if t < t_det]
    after = [t for t in ticks_hit if t >= t_det]
    assert after[0] == t_det
    marks = [t_det + 0.01 * k for k in range(1, 6)]
    assert after[1:6] == [next(t for t in samples if t >= m - 1e-9) for m in marks]


@pytest.mark.parametrize("rate_hz", [250.0, 4000.0])
def test_the_onset_impulse_covers_its_whole_window_at_any_imu_rate(vehicle, rate_hz: float) -> None:  # type: ignore[no-untyped-def]
    # GIVEN a constant force estimate at a fast or slow IMU rate (the history is kept by time, not by count)
    d = Driver(vehicle, ControllerParams(reaction=ReactionKind.IMPEDANCE))
    dt = 1.0 / rate_hz
    n = round(1.0 / dt)
    for i in range(n + 1):
        d.on_output(output(i * dt, f=(F_X_N, 0.0, 0.0)))
    t = n * dt
    # THEN the impulse over the whole window is the force times the window (and the interval that reaches into
    # it from the estimate before), whatever the rate
    ix = d.onset_impulse(0.0, t)[0]
    assert F_X_N * (ONSET_IMPULSE_WINDOW_S + dt) - 1e-9 <= ix <= F_X_N * ONSET_IMPULSE_WINDOW_S + 1e-9
