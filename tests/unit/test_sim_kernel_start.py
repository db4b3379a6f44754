"""The kernel's own pieces that replace library calls: a fused multiply-add that is the same compiled and in
Python, the estimate's normalisation without BLAS (the sum OpenBLAS forms), the waypoint reference, and a
simulator start-up that does not import scipy.linalg."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from numba import njit

from sim.kernel.reference import REF_LEN, reference_sample
from sim.kernel.rotation import fma, sum_squares4
from sim.trajectory import WaypointTrajectory
from tests.simtools import scenario

ROOT = Path(__file__).resolve().parents[2]


@njit(cache=False)
def _fma_compiled(a: np.ndarray, b: np.ndarray, c: np.ndarray, out: np.ndarray) -> None:
    for i in range(a.shape[0]):
        out[i] = fma(a[i], b[i], c[i])


@njit(cache=False)
def _sum_squares_compiled(r: np.ndarray) -> float:
    return sum_squares4(r)


def test_fma_rounds_once_compiled_and_in_python() -> None:
    # GIVEN products whose exact value a plain multiply-then-add rounds twice
    rng = np.random.default_rng(3)
    a, b = rng.standard_normal(2000), rng.standard_normal(2000)
    c = -a * b  # the product rounded: fma gives the rounding error itself, the plain sum gives 0
    out = np.empty_like(a)
    _fma_compiled(a, b, c, out)
    py = np.array([fma(x, y, z) for x, y, z in zip(a, b, c, strict=True)])
    # THEN compiled and Python agree bit for bit, and they are the exact residual, not a * b + c
    assert np.array_equal(out, py)
    assert np.count_nonzero(py) > 1900
    assert np.all(a * b + c == 0.0)
    assert fma(0.1, 10.0, -1.0) == 2.0**-54  # 0.1 * 10 exactly, minus 1: the binary 0.1's error


def test_sum_squares_is_blas_ddot_order_on_this_cpu() -> None:
    # GIVEN near-unit quaternions (what the estimate normalises)
    rng = np.random.default_rng(4)
    q = rng.standard_normal((3000, 4))
    q = q / np.linalg.norm(q, axis=1)[:, None] + rng.standard_normal(q.shape) * 1e-3
    ours = np.array([_sum_squares_compiled(r) for r in q])
    # THEN compiled and Python agree, and within an ulp of the exact sum
    assert np.array_equal(ours, [sum_squares4(r) for r in q])
    exact = np.array([math.fsum(float(x) * float(x) for x in r) for r in q])
    assert np.all(np.abs(ours - exact) <= 2.0 * np.spacing(exact))
    # AND where numpy's BLAS uses fused multiply-adds (x86-64 OpenBLAS kernels do), it is that very sum
    blas = np.array([np.dot(r, r) for r in q])
    plain = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3]
    if not np.array_equal(blas, plain):  # this BLAS fuses
        assert np.array_equal(ours, blas)


def test_reference_holds_the_ends_and_is_continuous() -> None:
    last = {"t_s": 4.0, "pos_ned_m": [2.0, 1.0, -1.0], "vel_ned_m_s": [0.0, 0.5, 0.0]}
    sc = scenario(reference={"waypoints": [{"t_s": 1.0, "pos_ned_m": [0.0, 0.0, -1.0]},
                                           {"t_s": 3.0, "pos_ned_m": [2.0, 0.0, -1.0]}, last]})
    tr = WaypointTrajectory(sc.reference.waypoints, 0.0)
    out = np.empty(REF_LEN)
    reference_sample(tr.table, 0.5, out)
    assert np.array_equal(out[0:3], [0.0, 0.0, -1.0]) and not out[3:9].any()
    p, v, a, _ = tr.sample(5.0)  # past the end: the last waypoint's velocity, a constant-velocity leg
    np.testing.assert_allclose(p, [2.0, 1.5, -1.0])
    np.testing.assert_allclose(v, [0.0, 0.5, 0.0])
    # position, velocity and acceleration continuous across a waypoint; velocity the derivative of position
    eps = 1e-7
    lo, hi = tr.sample(3.0 - eps), tr.sample(3.0 + eps)
    for k in range(3):
        np.testing.assert_allclose(lo[k], hi[k], atol=1e-5)
    pm, pp = tr.sample(2.0 - 1e-6)[0], tr.sample(2.0 + 1e-6)[0]
    np.testing.assert_allclose((pp - pm) / 2e-6, tr.sample(2.0)[1], atol=1e-6)


def test_simulator_start_up_does_not_import_scipy_linalg() -> None:
    # GIVEN a fresh interpreter that runs a short hover headless (numba's cached kernel loads)
    code = ("import sys\nfrom sim.runner import run_headless\nfrom sim.scenario import load_scenario\n"
            "run_headless(load_scenario('hover'), duration_s=0.02)\nprint('scipy.linalg' in sys.modules)\n"
            "import numpy as np, numba\n"
            "print(numba.njit(lambda a, b: np.dot(a, b))(np.ones(3), np.ones(3)), 'scipy.linalg' in sys.modules)\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MAVLINK20": "1"}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                       check=True)
    # THEN scipy.linalg was not imported for it, and numba's linear algebra still works afterwards
    assert r.stdout.split() == ["False", "3.0", "True"]
