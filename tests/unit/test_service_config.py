"""The daemon's configuration: shipped files, validation naming the dotted key, --set overrides,
the defaults shared with ``companion evaluate``, and the conversion into core objects."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pydantic import BaseModel

from companion.cli import build_parser
from companion.config.errors import ConfigError
from companion.config.paths import config_root
from companion.config.service import (
    AutopilotChoice,
    ControlMode,
    JournalSettings,
    LinkSettings,
    ReturnMode,
    ServiceConfig,
    StreamSettings,
    apply_overrides,
    check_link_url,
    load_service_config,
    parse_override,
    parse_service_config,
)
from companion.core.control.controller import AfterReflex, ControllerParams, InteractionMode, ReactionKind
from companion.core.control.envelope import EnvelopeParams
from companion.core.estimation import EstimatorKind, EstimatorParams, GatingParams, InputModel
from companion.core.pipeline import PipelineConfig
from companion.core.supervision.supervisor import SupervisorParams
from companion.evaluate.run import controller_params, pipeline_config
from sim.scenario import load_scenario

SHIPPED = sorted((config_root() / "companion").glob("*.toml"))


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ----------------------------------------------------------------------------- shipped files


def test_the_three_shipped_configs_exist() -> None:
    assert {p.stem for p in SHIPPED} >= {"sim", "px4", "ardupilot"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_config_loads_and_converts(path: Path) -> None:
    cfg = load_service_config(path)
    assert isinstance(cfg.to_pipeline_config(), PipelineConfig)
    assert isinstance(cfg.to_controller_params(), ControllerParams)
    assert cfg.vehicle_params().mass_kg > 0
    # the docs keep network examples on this machine
    assert "127.0.0.1" in cfg.link.url


def test_shipped_configs_name_their_autopilot() -> None:
    kinds = {p.stem: load_service_config(p).autopilot.kind for p in SHIPPED}
    assert kinds["px4"] is AutopilotChoice.PX4
    assert kinds["ardupilot"] is AutopilotChoice.ARDUPILOT
    assert load_service_config(config_root() / "companion" / "ardupilot.toml").autopilot.set_guid_options is True
    assert load_service_config(config_root() / "companion" / "px4.toml").link.url == "udpin:127.0.0.1:14540"


# ----------------------------------------------------------------------------- defaults == evaluate's


def _evaluate_args(*extra: str):  # type: ignore[no-untyped-def]
    return build_parser().parse_args(["evaluate", "--scenario", "hover", "--out", "unused", *extra])


def test_defaults_equal_evaluate_defaults() -> None:
    # GIVEN companion evaluate's default flags on a default scenario
    args = _evaluate_args()
    scenario = load_scenario(args.scenario)
    assert scenario.physics.motor_lag is True  # the daemon's default motor model
    evaluated = pipeline_config(scenario, estimator=args.estimator, k_force=args.k_force, k_torque=args.k_torque)
    # WHEN the daemon starts without a file
    daemon = load_service_config(None).to_pipeline_config()
    # THEN both run the same pipeline, and it is the one written out here
    assert daemon == evaluated
    assert daemon == PipelineConfig(
        estimator=EstimatorKind.HYBRID,
        estimator_params=EstimatorParams(k_i_force_rad_s=3.0, k_i_torque_rad_s=12.0, motor_lag=True),
        supervisor=SupervisorParams(),
    )


def test_default_control_equals_evaluate_control_defaults() -> None:
    # evaluate builds a controller once any control flag is given; the other flags keep their defaults
    args = _evaluate_args("--offboard")
    evaluated = controller_params(args.reaction, args.mode, args.control_rate)
    daemon = load_service_config(None).to_controller_params()
    assert daemon == evaluated
    assert daemon == ControllerParams(reaction=ReactionKind.NONE, interaction=InteractionMode.OFF, rate_hz=100.0)


@pytest.mark.parametrize(("flags", "sets"), [
    (["--reaction", "bounce"], ["control.reaction=bounce"]),
    (["--mode", "impedance"], ["control.mode=impedance"]),
    (["--mode", "impedance-full", "--control-rate", "250"], ["control.mode=impedance-full", "control.rate_hz=250"]),
])
def test_evaluate_flags_map_like_the_config(flags: list[str], sets: list[str]) -> None:
    args = _evaluate_args(*flags)
    assert controller_params(args.reaction, args.mode, args.control_rate) == \
        load_service_config(None, sets).to_controller_params()


def test_evaluate_estimator_flags_map_like_the_config() -> None:
    scenario = load_scenario("hover")
    evaluated = pipeline_config(scenario, estimator="kalman", k_force=30.0, k_torque=40.0)
    daemon = load_service_config(None, ["estimator.kind=kalman", "estimator.k_force_rad_s=30",
                                        "estimator.k_torque_rad_s=40"]).to_pipeline_config()
    assert evaluated == daemon
    assert evaluated.estimator is EstimatorKind.KALMAN
    assert evaluated.estimator_params.k_i_force_rad_s == 30.0


def test_evaluate_rejects_a_bad_estimator_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"estimator\.kind"):
        pipeline_config(load_scenario("hover"), estimator="magic")


# ----------------------------------------------------------------------------- unknown keys, bad values


@pytest.mark.parametrize(("text", "key"), [
    ("bogus = 1\n", "bogus"),
    ("[nonsense]\nx = 1\n", "nonsense"),
    ("[vehicle]\ncolour = 'red'\n", "vehicle.colour"),
    ("[link]\nport = 14540\n", "link.port"),
    ("[streams]\nimu_rate = 250\n", "streams.imu_rate"),
    ("[estimator]\nk_force = 3\n", "estimator.k_force"),
    ("[estimator.gating]\nmax_age_s = 1\n", "estimator.gating.max_age_s"),
    ("[supervisor]\nthreshold = 1\n", "supervisor.threshold"),
    ("[control]\nspeed = 1\n", "control.speed"),
    ("[control.envelope]\ntilt_max = 30\n", "control.envelope.tilt_max"),
    ("[autopilot]\nfirmware = 'px4'\n", "autopilot.firmware"),
    ("[journal]\nfile = 'x'\n", "journal.file"),
    ("[logging]\nformat = 'x'\n", "logging.format"),
])
def test_unknown_key_anywhere_names_the_dotted_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_service_config(_write(tmp_path, text))
    assert f"{key}: unknown key" in str(ei.value)


@pytest.mark.parametrize(("text", "key"), [
    ("[vehicle]\nsysid = 256\n", "vehicle.sysid"),
    ("[vehicle]\nname = 'no-such-vehicle'\n", "vehicle.name"),
    ("[vehicle]\nname = '../x'\n", "vehicle.name"),
    ("[vehicle]\nvehicle_id = 'a/b'\n", "vehicle.vehicle_id"),
    ("[vehicle]\nname = 'paper-quad'\nfile = 'x.toml'\n", "vehicle.file"),
    ("[vehicle]\nfile = 'missing.toml'\n", "vehicle.file"),
    ("[link]\nurl = 'http://127.0.0.1:80'\n", "link.url"),
    ("[link]\nurl = 'udpin:127.0.0.1:70000'\n", "link.url"),
    ("[link]\nurl = '/dev/ttyACM0'\n", "link.url"),
    ("[link]\nown_compid = 0\n", "link.own_compid"),
    ("[link]\nown_sysid = 300\n", "link.own_sysid"),
    ("[link]\nheartbeat_hz = 0\n", "link.heartbeat_hz"),
    ("[link]\nreconnect_backoff_initial_s = 20\nreconnect_backoff_max_s = 5\n", "link.reconnect_backoff_initial_s"),
    ("[link]\nsigning_key_file = 'no-such.key'\n", "link.signing_key_file"),
    ("[link]\nsigning_timestamp_file = 'ts'\n", "link.signing_timestamp_file"),
    ("[streams]\nimu_hz = 5000\n", "streams.imu_hz"),
    ("[streams]\nimu_hz = 0\n", "streams.imu_hz"),
    ("[streams]\nmin_rate_fraction = 1.5\n", "streams.min_rate_fraction"),
    ("[streams]\nstale_timeout_s = -1\n", "streams.stale_timeout_s"),
    ("[estimator]\nkind = 'magic'\n", "estimator.kind"),
    ("[estimator]\nk_force_rad_s = 0\n", "estimator.k_force_rad_s"),
    ("[estimator]\nk_torque_rad_s = nan\n", "estimator.k_torque_rad_s"),
    ("[estimator]\ninput_model = 'esc'\n", "estimator.input_model"),
    ("[estimator]\nthrust_scale = 20\n", "estimator.thrust_scale"),
    ("[estimator]\nmotor_lag = 'maybe'\n", "estimator.motor_lag"),
    ("[estimator.gating]\nmax_gap_s = 0\n", "estimator.gating.max_gap_s"),
    ("[supervisor]\nf_c_n = [0.6, 0.6]\n", "supervisor.f_c_n"),
    ("[supervisor]\nf_c_n = -1\n", "supervisor.f_c_n"),
    ("[supervisor]\nk_baseline_rad_s = 200\n", "supervisor.k_baseline_rad_s"),
    ("[supervisor]\nretrigger_ratio = 0.5\n", "supervisor.retrigger_ratio"),
    ("[supervisor]\nf_contact_n = inf\n", "supervisor.f_contact_n"),
    ("[control]\nmode = 'offboard'\n", "control.mode"),
    ("[control]\nreaction = 'flee'\n", "control.reaction"),
    ("[control]\nrate_hz = 30\n", "control.rate_hz"),
    ("[control]\nrate_hz = 300\n", "control.rate_hz"),
    ("[control]\nsetpoint_rate_hz = 20\n", "control.setpoint_rate_hz"),
    ("[control]\nafter_reflex = 'land'\n", "control.after_reflex"),
    ("[control]\nbounce_distance_m = 0\n", "control.bounce_distance_m"),
    ("[control]\ninteraction_damping_n_s_m = [1, -1, 1]\n", "control.interaction_damping_n_s_m"),
    ("[control.envelope]\ntilt_max_deg = 85\n", "control.envelope.tilt_max_deg"),
    ("[control.envelope]\nthrust_max_frac = 1.2\n", "control.envelope.thrust_max_frac"),
    ("[autopilot]\nkind = 'betaflight'\n", "autopilot.kind"),
    ("[autopilot]\nreturn_mode = 'land'\n", "autopilot.return_mode"),
    ("[autopilot]\nset_guid_options = 'sometimes'\n", "autopilot.set_guid_options"),
    ("[journal]\nrotate_bytes = 100\n", "journal.rotate_bytes"),
    ("[journal]\nrotate_bytes = -1\n", "journal.rotate_bytes"),
    ("[logging]\nlevel = 'loud'\n", "logging.level"),
    ("[journal]\npath = ''\n", "journal.path"),
    ("[vehicle]\nfile = ' '\n", "vehicle.file"),
    ("link = 3\n", "link"),
])
def test_bad_value_names_the_dotted_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_service_config(_write(tmp_path, text))
    assert f"{key}: " in str(ei.value)
    assert str(tmp_path) in str(ei.value)  # and the file


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_service_config(_write(tmp_path, "[link\n"))
    with pytest.raises(ConfigError, match="not found"):
        load_service_config(tmp_path / "absent.toml")


def test_a_broken_vehicle_file_is_reported_against_vehicle_file(tmp_path: Path) -> None:
    _write(tmp_path, "name = 'x'\n", "bad-vehicle.toml")
    with pytest.raises(ConfigError, match=r"vehicle\.file: the vehicle file is invalid"):
        load_service_config(_write(tmp_path, "[vehicle]\nfile = 'bad-vehicle.toml'\n"))


# ----------------------------------------------------------------------------- link addresses


@pytest.mark.parametrize("url", [
    "udpin:127.0.0.1:14540", "udpin:0.0.0.0:14550", "udpout:192.168.1.20:14550", "udp:127.0.0.1:14540",
    "tcp:127.0.0.1:5760", "tcpin:0.0.0.0:5760", "tcp:autopilot.local:5760", "udpin:[::1]:14540",
    "udpin://127.0.0.1:14540", "/dev/ttyACM0:921600", "/dev/serial/by-id/usb-ArduPilot_0-if00:115200",
    "/dev/ttyAMA0,57600", "serial:/dev/ttyUSB0:57600",
])
def test_any_plausible_address_is_accepted(url: str) -> None:
    assert check_link_url(url) == url
    assert load_service_config(None, [f"link.url={url}"]).link_settings().url == url


@pytest.mark.parametrize("url", ["", "127.0.0.1:14540", "udpin:127.0.0.1", "udpout:127.0.0.1:0", "ftp:host:21",
                                 "/dev/ttyACM0", "/dev/ttyACM0:fast", "udpin:bad host:14540"])
def test_implausible_addresses_are_refused(url: str) -> None:
    with pytest.raises(ValueError):
        check_link_url(url)


# ----------------------------------------------------------------------------- --set overrides


def test_override_values_are_toml_with_a_string_fallback() -> None:
    assert parse_override("control.rate_hz=120") == (["control", "rate_hz"], 120)
    assert parse_override("estimator.k_force_rad_s=2.5") == (["estimator", "k_force_rad_s"], 2.5)
    assert parse_override("autopilot.set_guid_options=false") == (["autopilot", "set_guid_options"], False)
    assert parse_override("vehicle.name=hexa-x") == (["vehicle", "name"], "hexa-x")
    assert parse_override('vehicle.name="hexa-x"') == (["vehicle", "name"], "hexa-x")
    assert parse_override("link.url=tcp:127.0.0.1:5760") == (["link", "url"], "tcp:127.0.0.1:5760")
    assert parse_override("supervisor.f_c_n=[1, 2, 3]") == (["supervisor", "f_c_n"], [1, 2, 3])
    assert parse_override(" control.mode = impedance ") == (["control", "mode"], "impedance")


def test_overrides_numbers_strings_booleans_nested(tmp_path: Path) -> None:
    path = _write(tmp_path, "[control]\nrate_hz = 80\nreaction = 'stop'\n")
    cfg = load_service_config(path, [
        "control.rate_hz=200",  # a number over the file's value
        "control.reaction=bounce",  # a bare string over the file's value
        "autopilot.set_guid_options=false",  # a boolean
        "control.envelope.tilt_max_deg=20.5",  # a nested table absent from the file
        "estimator.gating.max_gap_s=0.2",
        "vehicle.name=hexa-x",
        "vehicle.vehicle_id=7",  # a number given to a string key is its text
        "supervisor.f_c_n=0.8",  # one number for all three axes
    ])
    cp = cfg.to_controller_params()
    assert cp.rate_hz == 200.0
    assert cp.reaction is ReactionKind.BOUNCE
    assert cp.envelope.tilt_max_deg == 20.5
    assert cfg.autopilot_settings().set_guid_options is False
    assert cfg.to_pipeline_config().estimator_params.gating.max_gap_s == 0.2
    assert cfg.to_pipeline_config().supervisor.f_c_n == (0.8, 0.8, 0.8)
    assert cfg.vehicle_settings().path.stem == "hexa-x"
    assert cfg.vehicle_settings().vehicle_id == "7"
    assert cfg.vehicle_params().name == load_service_config(None, ["vehicle.name=hexa-x"]).vehicle_params().name


def test_overrides_are_applied_in_order_and_do_not_touch_the_input() -> None:
    data = {"control": {"rate_hz": 80}}
    out = apply_overrides(data, ["control.rate_hz=90", "control.rate_hz=110"])
    assert out == {"control": {"rate_hz": 110}}
    assert data == {"control": {"rate_hz": 80}}


@pytest.mark.parametrize(("override", "key"), [
    ("control.rate_hz=10", "control.rate_hz"),
    ("control.rate_hz=fast", "control.rate_hz"),
    ("control.mode=offboard", "control.mode"),
    ("autopilot.set_guid_options=sometimes", "autopilot.set_guid_options"),
    ("link.url=nowhere", "link.url"),
    ("control.envelope.tilt_max_deg=90", "control.envelope.tilt_max_deg"),
    ("control.envelope=3", "control.envelope"),
    ("journal.path=", "journal.path"),
])
def test_bad_override_value_names_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_service_config(None, [override])
    assert f"{key}: " in str(ei.value)
    assert "--set" in str(ei.value)


@pytest.mark.parametrize(("override", "key"), [
    ("control.speed=1", "control.speed"),
    ("nonsense.x=1", "nonsense.x"),
    ("control.envelope.tilt=1", "control.envelope.tilt"),
    ("control.rate_hz.x=1", "control.rate_hz.x"),
])
def test_unknown_override_key_names_it(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_service_config(None, [override])
    assert f"{key}: unknown key" in str(ei.value)


@pytest.mark.parametrize("override", ["control.rate_hz", "=3", "control..rate_hz=3", "control.=1"])
def test_malformed_override_is_an_error(override: str) -> None:
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_service_config(None, [override])


# ----------------------------------------------------------------------------- conversions


def test_conversion_to_core_objects(tmp_path: Path) -> None:
    path = _write(tmp_path, """
[estimator]
kind = "momentum"
k_force_rad_s = 5
k_torque_rad_s = 20
input_model = "setpoint"
motor_lag = false
drag = false
thrust_scale = 1.1
lever_arm = true
warmup_s = 0.7
[estimator.gating]
max_age_attitude_s = 0.2
max_age_input_s = 0.15
max_age_position_s = 0.5
max_gap_s = 0.25
backwards_tol_s = 0.0

[supervisor]
f_c_n = [0.7, 0.8, 0.9]
k_detect_rad_s = 80
k_baseline_rad_s = 10
f_contact_n = 0.5
retrigger_ratio = 3

[control]
mode = "admittance"
reaction = "bounce"
rate_hz = 150
after_reflex = "resume"
bounce_distance_m = 0.3
virtual_mass_kg = 0.4
admittance_damping_n_s_m = 4
impedance_damping_n_s_m = 0.5
k_r = 2
settle_speed_m_s = 0.1
settle_time_s = 1
reflex_timeout_s = 5
min_reflex_height_m = 0.5
interaction_virtual_mass_kg = 0.3
interaction_damping_n_s_m = [1, 2, 3]
interaction_stiffness_n_m = [0, 0, 1]
admittance_force_compensation = true
[control.envelope]
tilt_max_deg = 25
thrust_min_frac = 0.2
thrust_max_frac = 0.8
tilt_rate_max_deg_s = 300
thrust_rate_max_frac_s = 5
""")
    cfg = load_service_config(path)
    assert cfg.to_pipeline_config() == PipelineConfig(
        estimator=EstimatorKind.MOMENTUM,
        estimator_params=EstimatorParams(
            k_i_force_rad_s=5.0, k_i_torque_rad_s=20.0, input_model=InputModel.SETPOINT, motor_lag=False,
            drag=False, thrust_scale=1.1, lever_arm=True, warmup_s=0.7,
            gating=GatingParams(max_age_attitude_s=0.2, max_age_input_s=0.15, max_age_position_s=0.5,
                                max_gap_s=0.25, backwards_tol_s=0.0)),
        supervisor=SupervisorParams(f_c_n=(0.7, 0.8, 0.9), k_detect_rad_s=80.0, k_baseline_rad_s=10.0,
                                    f_contact_n=0.5, retrigger_ratio=3.0),
    )
    assert cfg.to_controller_params() == ControllerParams(
        rate_hz=150.0, reaction=ReactionKind.BOUNCE, interaction=InteractionMode.ADMITTANCE,
        after_reflex=AfterReflex.RESUME, bounce_distance_m=0.3, m_v_kg=0.4, admittance_damping_n_s_m=4.0,
        impedance_damping_n_s_m=0.5, k_r=2.0, settle_speed_m_s=0.1, settle_time_s=1.0, reflex_timeout_s=5.0,
        min_reflex_height_m=0.5, interaction_m_v_kg=0.3, interaction_damping_n_s_m=(1.0, 2.0, 3.0),
        interaction_stiffness_n_m=(0.0, 0.0, 1.0), admittance_force_compensation=True,
        envelope=EnvelopeParams(tilt_max_deg=25.0, thrust_min_frac=0.2, thrust_max_frac=0.8,
                                tilt_rate_max_deg_s=300.0, thrust_rate_max_frac_s=5.0),
    )


@pytest.mark.parametrize(("mode", "interaction"), [
    ("monitor", InteractionMode.OFF), ("admittance", InteractionMode.ADMITTANCE),
    ("impedance", InteractionMode.IMPEDANCE), ("impedance-full", InteractionMode.IMPEDANCE_FULL),
])
def test_mode_maps_onto_the_interaction_mode(mode: str, interaction: InteractionMode) -> None:
    cfg = load_service_config(None, [f"control.mode={mode}"])
    assert cfg.control_loop().mode is ControlMode(mode)
    assert cfg.to_controller_params().interaction is interaction


def test_supervisor_defaults_are_the_core_defaults_and_inf_is_accepted() -> None:
    assert parse_service_config({}).supervisor.to_params() == SupervisorParams()
    assert math.isinf(load_service_config(None, ["supervisor.retrigger_ratio=inf"]).supervisor.retrigger_ratio)


def test_typed_accessors_defaults() -> None:
    cfg = load_service_config(None)
    assert cfg.link_settings() == LinkSettings(
        url="udpin:127.0.0.1:14540", signing_key_file=None, signing_timestamp_file=None, own_sysid=None,
        own_compid=191, heartbeat_hz=1.0, reconnect_backoff_initial_s=0.5, reconnect_backoff_max_s=10.0,
        autopilot_timeout_s=3.0)
    assert cfg.stream_settings() == StreamSettings(imu_hz=250.0, attitude_hz=250.0, position_hz=50.0,
                                                   motor_outputs_hz=250.0, extended_sys_state_hz=5.0,
                                                   min_rate_fraction=0.5, stale_timeout_s=0.1)
    assert cfg.journal_settings() == JournalSettings(path=None, rotate_bytes=64 * 1024 * 1024)
    ap = cfg.autopilot_settings()
    assert (ap.kind, ap.set_guid_options, ap.return_mode) == (AutopilotChoice.AUTO, True, ReturnMode.HOLD)
    loop = cfg.control_loop()
    assert (loop.mode, loop.rate_hz, loop.setpoint_rate_hz) == (ControlMode.MONITOR, 100.0, 100.0)
    vs = cfg.vehicle_settings()
    assert (vs.path.name, vs.vehicle_id, vs.sysid) == ("paper-quad.toml", "paper-quad", 0)
    assert cfg.log_level == 30


def test_relative_paths_in_a_file_are_relative_to_it(tmp_path: Path) -> None:
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "link.key").write_bytes(bytes(32))
    vehicle = (config_root() / "vehicles" / "hummingbird.toml").read_text()
    _write(tmp_path, vehicle, "my-quad.toml")
    path = _write(tmp_path, """
[vehicle]
file = "my-quad.toml"
[link]
signing_key_file = "keys/link.key"
signing_timestamp_file = "keys/link.ts"
[journal]
path = "events.jsonl"
rotate_bytes = 0
""", "sub.toml")
    cfg = load_service_config(path, ["journal.path=/tmp/elsewhere.jsonl"])
    assert cfg.vehicle_settings().path == tmp_path / "my-quad.toml"
    assert cfg.vehicle_settings().vehicle_id == "my-quad"  # the file's stem
    assert cfg.link_settings().signing_key_file == tmp_path / "keys" / "link.key"
    assert cfg.link_settings().signing_timestamp_file == tmp_path / "keys" / "link.ts"
    assert cfg.journal_settings() == JournalSettings(path=Path("/tmp/elsewhere.jsonl"), rotate_bytes=0)
    assert load_service_config(path).journal_settings().path == tmp_path / "events.jsonl"


def test_the_model_is_frozen() -> None:
    cfg = ServiceConfig()
    with pytest.raises(ValueError):
        cfg.control.rate_hz = 10  # type: ignore[misc]


# ----------------------------------------------------------------------------- docs/CONFIG.md

DOC = Path(__file__).resolve().parents[2] / "docs" / "CONFIG.md"


def _keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    out = []
    for name, f in model.model_fields.items():
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _keys(ann, f"{prefix}{name}.")
        else:
            out.append(f"{prefix}{name}")
    return out


def test_every_key_is_documented() -> None:
    text = DOC.read_text()
    for key in _keys(ServiceConfig):
        table, _, leaf = key.rpartition(".")
        assert f"## `[{table}]`" in text or f"`[{table}]`" in text, table
        assert f"`{leaf}`" in text, key


def test_the_documented_example_loads(tmp_path: Path) -> None:
    text = DOC.read_text().split("## Example", 1)[1].split("\n## ", 1)[0]
    toml = "\n".join(line[4:] for line in text.splitlines() if line.startswith("    "))
    cfg = load_service_config(_write(tmp_path, toml))
    assert cfg.vehicle_settings().vehicle_id == "hexa1"
    assert cfg.to_controller_params().reaction is ReactionKind.BOUNCE


# ----------------------------------------------------------------------------- [zenoh]


def test_zenoh_is_off_by_default_and_its_settings_are_plain() -> None:
    cfg = parse_service_config({})
    zs = cfg.zenoh_settings()
    assert zs.enabled is False and zs.mode.value == "peer" and zs.listen == () and zs.connect == ()
    assert zs.wrench_hz == 50.0 and zs.wrench_encoding.value == "json" and zs.commands is False
    cfg = parse_service_config({"zenoh": {"enabled": True, "listen": ["tcp/127.0.0.1:7447"],
                                          "connect": ["tcp/127.0.0.1:7448"], "wrench_hz": 250,
                                          "wrench_encoding": "compact"}})
    zs = cfg.zenoh_settings()
    assert zs.listen == ("tcp/127.0.0.1:7447",) and zs.connect == ("tcp/127.0.0.1:7448",)
    assert zs.wrench_hz == 250.0 and zs.wrench_encoding.value == "compact"


@pytest.mark.parametrize(("table", "key"), [
    ({"listen": ["127.0.0.1:7447"]}, "zenoh.listen"),  # the protocol is missing
    ({"connect": ["tcp/"]}, "zenoh.connect"),
    ({"wrench_hz": -1}, "zenoh.wrench_hz"),
    ({"wrench_hz": 5000}, "zenoh.wrench_hz"),
    ({"wrench_encoding": "cbor"}, "zenoh.wrench_encoding"),
    ({"mode": "satellite"}, "zenoh.mode"),
    ({"event_queue": 1}, "zenoh.event_queue"),
    ({"multicast": True}, "zenoh.multicast"),  # unknown: scouting is not configurable here
    ({"enabled": True, "mode": "client"}, "zenoh.connect"),  # a client without a router to connect to
    ({"config_file": ""}, "zenoh.config_file"),
])
def test_bad_zenoh_values_name_the_key(table: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_service_config({"zenoh": table})


def test_zenoh_config_file_must_exist_and_is_relative_to_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.config_file: no such file"):
        load_service_config(_write(tmp_path, '[zenoh]\nconfig_file = "acl.json5"\n'))
    (tmp_path / "acl.json5").write_text("{}")
    cfg = load_service_config(_write(tmp_path, '[zenoh]\nconfig_file = "acl.json5"\n'))
    assert cfg.zenoh.config_file == tmp_path / "acl.json5"


def test_zenoh_flags_turn_it_on_and_replace_the_endpoints() -> None:
    from companion.cli import _run_overrides

    args = build_parser().parse_args(["run", "--zenoh-listen", "tcp/127.0.0.1:7447", "--zenoh-connect",
                                      "tcp/127.0.0.1:7448", "--zenoh-connect", "tcp/127.0.0.1:7449"])
    cfg = load_service_config(None, _run_overrides(args))
    assert cfg.zenoh.enabled and cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"]
    args = build_parser().parse_args(["run"])
    assert not load_service_config(None, _run_overrides(args)).zenoh.enabled
