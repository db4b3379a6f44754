"""Estimator parameters: frozen, validated (``ValueError`` names the field), units in the names."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import Enum

from companion.core.estimation.enums import InputModel

THRUST_SCALE_MIN = 0.1  # a modelled or learned thrust scale outside [MIN, MAX] is refused as implausible
THRUST_SCALE_MAX = 10.0


def _bad(obj: object, name: str, what: str, value: object) -> ValueError:
    return ValueError(f"{type(obj).__name__}.{name} must be {what}, got {value!r}")


def _positive(obj: object, name: str) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
        raise _bad(obj, name, "a finite number > 0", v)


def _non_negative(obj: object, name: str) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
        raise _bad(obj, name, "a finite number >= 0", v)


def _boolean(obj: object, name: str) -> None:
    v = getattr(obj, name)
    if not isinstance(v, bool):
        raise _bad(obj, name, "a bool", v)


@dataclass(frozen=True, slots=True)
class GatingParams:
    """Freshness limits, gap/reboot detection and plausibility limits for input samples."""

    max_age_attitude_s: float = 0.1  # ATTITUDE_QUATERNION at >= 20 Hz
    max_age_input_s: float = 0.1  # motor outputs / thrust setpoint
    max_age_position_s: float = 0.3  # LOCAL_POSITION_NED is often ~30 Hz
    max_gap_s: float = 0.1  # a longer IMU gap resets the estimator
    backwards_tol_s: float = 0.1  # time going back by more than this is a reboot: reset
    quat_norm_tol: float = 0.05  # | |q| - 1 | above: rejected; below: renormalised
    max_accel_m_s2: float = 2000.0  # |specific force| plausibility limit (impacts included)
    max_gyro_rad_s: float = 100.0
    max_speed_m_s: float = 200.0
    max_thrust_factor: float = 4.0  # setpoint thrust above this x the vehicle's maximum is implausible
    max_pending: int = 256  # queued input samples per stream (timestamps ahead of the IMU)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "max_pending":
                if not isinstance(self.max_pending, int) or self.max_pending < 1:
                    raise _bad(self, "max_pending", "an int >= 1", self.max_pending)
            elif f.name == "backwards_tol_s":
                _non_negative(self, f.name)
            else:
                _positive(self, f.name)
        if self.quat_norm_tol >= 1.0:
            raise _bad(self, "quat_norm_tol", "< 1", self.quat_norm_tol)


@dataclass(frozen=True, slots=True)
class KalmanParams:
    """Noise model of the Kalman estimator (continuous-time densities; per-sample R = density^2 / dt).

    ``force_bandwidth_rad_s`` / ``torque_bandwidth_rad_s`` set the random-walk
    densities so that the filter's nominal bandwidth matches the observers'
    gains (None: use ``k_i_force_rad_s`` / ``k_i_torque_rad_s``). Force is
    observed directly through the accelerometer (1st order: ``q = (w m s_a)^2``);
    torque through the gyro after one integration (2nd order: ``q = I^2 w^4 s_g^2``).
    """

    accel_noise_m_s2_rthz: float = 0.02  # incl. vibration
    gyro_noise_rad_s_rthz: float = 1e-3
    vel_noise_m_s: float = 0.05  # per LocalPosition sample
    force_bandwidth_rad_s: float | None = None
    torque_bandwidth_rad_s: float | None = None
    # Model error of the control wrench (white process noise on w and v). Large values
    # slow the torque response below torque_bandwidth_rad_s: the filter then explains
    # a rate change as control-torque noise rather than as external torque.
    control_torque_noise_nm_rthz: float = 1e-6
    control_force_noise_n_rthz: float = 1e-2
    p0_force_n: float = 10.0  # initial 1-sigma of the wrench states
    p0_torque_nm: float = 1.0
    p0_vel_m_s: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("force_bandwidth_rad_s", "torque_bandwidth_rad_s"):
                if getattr(self, f.name) is not None:
                    _positive(self, f.name)
            elif f.name.startswith("control_"):
                _non_negative(self, f.name)
            else:
                _positive(self, f.name)


class CalibrationApply(Enum):
    """What becomes of a learned thrust model (docs/ESTIMATION.md, "Thrust model learned in flight")."""

    AUTO = "auto"  # reported, and applied (logged) once the fit is confident: both estimators of the pipeline
    REPORT = "report"  # reported only; the model of the vehicle file and EstimatorParams.thrust_scale stay


@dataclass(frozen=True, slots=True)
class ThrustLearningParams:
    """The in-flight learner of the rotor curve (scale and THR_MDL_FAC) and when its fit is applied."""

    enabled: bool = True
    lowpass_s: float = 0.1  # the same first-order low-pass on both sides of the regression
    forget_s: float = 60.0  # exponential forgetting time constant of the data
    prior_scale_sigma: float = 0.2  # 1-sigma of the vehicle file's scale, a prior never forgotten
    prior_fac_sigma: float = 0.1  # 1-sigma of its THR_MDL_FAC (the shape)
    fit_noise_frac: float = 0.01  # nominal 1-sigma of the low-passed thrust, fraction of the weight
    min_thrust_ratio: float = 0.5  # modelled thrust / weight: outside, no sample (ground, free fall)
    max_thrust_ratio: float = 2.5
    max_tilt_rad: float = 0.8
    settle_s: float = 0.5  # after the gate opens (a take-off, a contact's end), wait this long
    commit_delay_s: float = 1.0  # a sample enters the fit this much later; the gate closing drops it before
    standing_s: float = 1.5  # a contact opening within this of the flight's start is a standing bias: learned
    apply_min_data_s: float = 1.0  # data fitted before a first application
    apply_max_sigma: float = 0.01  # 1-sigma of the predicted thrust at the operating point, fraction
    apply_min_change: float = 0.03  # the learned curve must differ by this fraction somewhere in use (scale_tolerance)
    apply_period_s: float = 2.0  # at most one application per this time
    apply_confirm_s: float = 2.0  # the difference must have held this long
    report_period_s: float = 10.0  # a THRUST_MODEL event at least this often while learning

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "enabled":
                _boolean(self, f.name)
            else:
                _positive(self, f.name)
        if self.min_thrust_ratio >= self.max_thrust_ratio:
            raise _bad(self, "min_thrust_ratio", "below max_thrust_ratio", self.min_thrust_ratio)
        if self.forget_s <= self.lowpass_s:
            raise _bad(self, "forget_s", "above lowpass_s", self.forget_s)


@dataclass(frozen=True, slots=True)
class CalibrationParams:
    """Hover / landed phase detection for the thrust-scale check; the thrust-model learner and its policy."""

    enabled: bool = True
    hover_window_s: float = 2.0  # continuous hover time per thrust-scale estimate
    landed_window_s: float = 1.0  # continuous rest time per accelerometer-offset estimate
    smoothing_s: float = 0.2  # time constant of the phase detector's low-pass
    max_accel_m_s2: float = 0.5  # |r''| (smoothed) below: not accelerating
    max_rate_rad_s: float = 0.2  # |w| (smoothed) below
    max_tilt_rad: float = 0.35
    max_speed_m_s: float = 1.0  # when velocity is known
    min_hover_thrust_ratio: float = 0.5  # modelled thrust / weight in hover
    max_hover_thrust_ratio: float = 2.0
    max_landed_thrust_ratio: float = 0.3  # below: can only be resting on something
    scale_tolerance: float = 0.03  # |relative scale - 1| above: THRUST_SCALE_ERROR
    apply: CalibrationApply = CalibrationApply.AUTO  # the pipeline applies a confident learned model
    learning: ThrustLearningParams = field(default_factory=ThrustLearningParams)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "enabled":
                _boolean(self, f.name)
            elif f.name == "apply":
                if not isinstance(self.apply, CalibrationApply):
                    raise _bad(self, "apply", "a CalibrationApply", self.apply)
            elif f.name == "learning":
                if not isinstance(self.learning, ThrustLearningParams):
                    raise _bad(self, "learning", "a ThrustLearningParams", self.learning)
            else:
                _positive(self, f.name)
        if self.min_hover_thrust_ratio >= self.max_hover_thrust_ratio:
            raise _bad(self, "min_hover_thrust_ratio", "below max_hover_thrust_ratio", self.min_hover_thrust_ratio)
        if self.max_landed_thrust_ratio >= self.min_hover_thrust_ratio:
            raise _bad(self, "max_landed_thrust_ratio", "below min_hover_thrust_ratio", self.max_landed_thrust_ratio)


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Parameters shared by every estimator kind.

    ``k_i_force_rad_s`` / ``k_i_torque_rad_s`` are the paper's ``K_I^f`` /
    ``K_I^m`` (rad/s, the inverse time constants of the estimate's first-order
    response). ``thrust_scale`` multiplies the modelled control wrench
    (true = scale x model): the starting model. The estimator itself applies
    nothing it learns; the pipeline replaces the model in flight under
    ``calibration.apply`` (docs/ESTIMATION.md). ``lever_arm=None`` compensates the IMU's offset
    from the centre of mass iff ``vehicle.imu_pos_b`` is non-zero.
    ``warmup_s=None`` means five time constants of the slower gain.
    """

    k_i_force_rad_s: float = 10.0
    k_i_torque_rad_s: float = 12.0
    input_model: InputModel = InputModel.MOTOR_OUTPUTS
    motor_lag: bool = True  # run the first-order motor model (tau_up_s / tau_down_s)
    thrust_scale: float = 1.0
    lever_arm: bool | None = None
    drag: bool = True  # subtract D(v) v where a fresh velocity is known
    warmup_s: float | None = None
    gating: GatingParams = field(default_factory=GatingParams)
    kalman: KalmanParams = field(default_factory=KalmanParams)
    calibration: CalibrationParams = field(default_factory=CalibrationParams)

    def __post_init__(self) -> None:
        _positive(self, "k_i_force_rad_s")
        _positive(self, "k_i_torque_rad_s")
        _positive(self, "thrust_scale")
        if not THRUST_SCALE_MIN <= self.thrust_scale <= THRUST_SCALE_MAX:
            raise _bad(self, "thrust_scale", f"within [{THRUST_SCALE_MIN:g}, {THRUST_SCALE_MAX:g}]", self.thrust_scale)
        if not isinstance(self.input_model, InputModel):
            raise _bad(self, "input_model", "an InputModel", self.input_model)
        _boolean(self, "motor_lag")
        _boolean(self, "drag")
        if self.lever_arm is not None:
            _boolean(self, "lever_arm")
        if self.warmup_s is not None:
            _non_negative(self, "warmup_s")
        for name, cls in (("gating", GatingParams), ("kalman", KalmanParams), ("calibration", CalibrationParams)):
            if not isinstance(getattr(self, name), cls):
                raise _bad(self, name, f"a {cls.__name__}", getattr(self, name))

    @property
    def warmup_effective_s(self) -> float:
        if self.warmup_s is not None:
            return self.warmup_s
        return 5.0 / min(self.k_i_force_rad_s, self.k_i_torque_rad_s)
