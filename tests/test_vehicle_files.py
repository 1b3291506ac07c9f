"""Vehicles from TOML files: loading, one-line errors, plant contracts, the single-track
kinematics' derivatives, an RC-car closed loop, the plant calibration and the IAC car's learned
model on real data."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nnilqr import vehicles
from nnilqr.vehicles.base import Plant
from nnilqr.vehicles.calibration import CalibrationJob
from nnilqr.vehicles.files import load_vehicle, read_vehicle_file
from nnilqr.vehicles.tracking import TrackingWeights, single_track_problem

RC = vehicles.EXAMPLES_DIR / "rc_car.toml"
IAC = vehicles.EXAMPLES_DIR / "iac.toml"
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
IAC_LOG = REAL / "car_iac_deepdynamics" / "LVMS_23_01_04_B.csv"


# ---------------------------------------------------------------------------------- loading
def test_shipped_files_load() -> None:
    rc = load_vehicle(RC)
    assert rc.kinematics == "kinematic-bicycle" and rc.command_interface == "pedals-steer-rate"
    assert rc.spec.dt == pytest.approx(0.05)
    assert rc.geometry["max_steer"] == pytest.approx(math.radians(23.0))
    assert rc.default_horizon == 30 and rc.source == str(RC)
    iac = load_vehicle(IAC)
    assert iac.kinematics == "dynamic-single-track" and iac.spec.state_names == ("v", "vy", "w")
    assert iac.spec.control_names == ("throttle", "brake_pressure", "steer")
    # throttle bounds given in % arrive as a fraction; kPa stays kPa
    assert iac.spec.upper == pytest.approx((1.0, 2800.0, 0.2))
    assert iac.spec.control_units == ("1", "kPa", "rad")
    assert iac.log_format == "iac"
    assert read_vehicle_file(IAC).log_scale == {"throttle": 0.01}
    # vehicles.get reads a path ending in .toml through the same loader
    assert vehicles.get(str(RC)).spec == rc.spec


BASE = """
name = "bad"
kinematics = "unicycle"
rate_hz = 20
[[state]]
name = "v"
unit = "m/s"
[[state]]
name = "w"
unit = "rad/s"
[[control]]
name = "v_cmd"
unit = "m/s"
lower = -2.0
upper = 2.0
[[control]]
name = "w_cmd"
unit = "rad/s"
lower = -1.0
upper = 1.0
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda t: t.replace('"unicycle"', '"hovercraft"'), "kinematics"),
        (lambda t: t.replace('"rad/s"\nlower', '"furlong"\nlower'), "control[1].unit"),
        (lambda t: t.replace('"rad/s"\n[[control]]', '"m"\n[[control]]'), "state[1].unit"),
        (lambda t: t.replace("lower = -2.0", "lower = 3.0"), "control[0].lower"),
        (lambda t: t[: t.rindex("[[control]]")], "control"),
        (lambda t: t.replace("upper = 1.0", ""), "control[1].upper"),
        (lambda t: "speed_of_light = 3\n" + t, "speed_of_light"),
        (lambda t: t.replace("rate_hz = 20", ""), "rate_hz"),
        (lambda t: t.replace("rate_hz = 20", "rate_hz = 1e9"), "rate_hz"),
        (lambda t: t.replace("rate_hz = 20", "rate_hz = 1e-9"), "rate_hz"),
        (lambda t: t.replace("rate_hz = 20", "dt = 60.0"), "dt"),
        (lambda t: t + '[log]\nformat = "csv"\nrow_dt = -1\n', "log.row_dt"),
        (lambda t: t + '[log]\nformat = "iac"\nrow_dt = 0.1\n', "log.row_dt"),
        (lambda t: t + '[log]\nformat = "csv"\ntime = "t"\n[log.map]\nv = "speed"\n', "log.map.w"),
        (lambda t: t + '[log]\nformat = "morse"\n', "log.format"),
        (lambda t: t + "[mpc.weights]\ncontrol = [1.0]\n", "mpc.weights.control"),
        (lambda t: t + "[plant]\nwarp = 9\n", "plant.warp"),
        (lambda t: t + '[plant]\nv_tau = "3 furlong"\n', "plant.v_tau"),
        (lambda t: "max_lateral_accel = -1.0\n" + t, "max_lateral_accel"),
        (lambda t: 'max_yaw_rate = "2 m/s"\n' + t, "max_yaw_rate"),
    ],
)
def test_bad_input_is_one_line_naming_file_and_key(tmp_path: Path, edit, key: str) -> None:
    path = _write(tmp_path, edit(BASE))
    with pytest.raises(ValueError) as info:
        load_vehicle(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: ")
    assert f": {key}: " in msg, msg


def test_bicycle_without_geometry_or_enough_controls_names_the_key(tmp_path: Path) -> None:
    text = BASE.replace('"unicycle"', '"kinematic-bicycle"')
    with pytest.raises(ValueError, match=r": control: 2 given; the kinematic-bicycle family"):
        load_vehicle(_write(tmp_path, text))
    text = RC.read_text().replace("[geometry]\nwheelbase = 0.26", "[geometry]")
    with pytest.raises(ValueError, match=r": geometry.wheelbase: missing"):
        load_vehicle(_write(tmp_path, text))
    text = RC.read_text().replace('max_steer = "23 deg"', 'max_steer = "23 kg"')
    with pytest.raises(ValueError, match=r": geometry.max_steer: .*mass"):
        load_vehicle(_write(tmp_path, text))
    text = RC.read_text().replace('max_steer = "23 deg"', 'max_steer = "200 deg"')
    with pytest.raises(ValueError, match=r": geometry.max_steer: '200 deg' is a quarter turn"):
        load_vehicle(_write(tmp_path, text))


def test_units_convert_and_top_speed_parses(tmp_path: Path) -> None:
    text = BASE.replace(
        'unit = "rad/s"\nlower = -1.0\nupper = 1.0', 'unit = "deg/s"\nlower = -90\nupper = 90'
    ).replace("rate_hz = 20", 'rate_hz = 20\ntop_speed = "7.2 km/h"')
    vf = read_vehicle_file(_write(tmp_path, text))
    assert vf.vehicle.spec.upper[1] == pytest.approx(math.pi / 2)
    assert vf.vehicle.spec.control_units[1] == "rad/s"
    assert vf.vehicle.top_speed == pytest.approx(2.0)
    assert vf.log_scale == {"w_cmd": pytest.approx(math.pi / 180)}


def test_turn_limits_from_the_file_or_what_the_family_knows(tmp_path: Path) -> None:
    """The reference speed cap's limits: the file's keys (units converted), else half the
    single track's tyre grip, the skid-steer plant's yaw rate at full command, or 0.4 g and no
    yaw limit for a car."""
    text = 'max_lateral_accel = 2.5\nmax_yaw_rate = "45 deg/s"\n' + BASE
    given = load_vehicle(_write(tmp_path, text))
    assert given.max_lateral_accel == pytest.approx(2.5)
    assert given.max_yaw_rate == pytest.approx(math.pi / 4)
    uni = load_vehicle(_write(tmp_path, BASE + "[plant]\nw_gain = 0.4\n"))
    assert uni.max_yaw_rate == pytest.approx(0.4 * 1.0)  # w_gain x the 1 rad/s w_cmd bound
    assert uni.max_lateral_accel == pytest.approx(0.4 * 9.80665)
    iac = load_vehicle(IAC)
    assert iac.max_lateral_accel == pytest.approx(0.5 * 1.5 * 9.80665)  # friction 1.5
    assert iac.max_yaw_rate == math.inf
    rc = load_vehicle(RC)
    assert rc.max_lateral_accel == pytest.approx(0.4 * 9.80665) and rc.max_yaw_rate == math.inf
    # the built-in vehicles: the Warthog's measured skid-steer limits, the GEM's 0.4 g
    assert vehicles.get("warthog").max_yaw_rate < vehicles.get("warthog").spec.upper[1]
    assert vehicles.get("gem").max_lateral_accel == pytest.approx(0.4 * 9.80665)
    with pytest.raises(ValueError, match="lateral_accel_limit must be a positive number"):
        dataclasses.replace(vehicles.get("gem"), lateral_accel_limit=0.0)


# ---------------------------------------------------------------------------------- plants
def _unicycle(tmp_path: Path):
    return load_vehicle(_write(tmp_path, BASE))


PLANTS = ["unicycle", "rc", "iac"]


def _definition(kind: str, tmp_path: Path):
    return {"unicycle": lambda: _unicycle(tmp_path), "rc": lambda: load_vehicle(RC),
            "iac": lambda: load_vehicle(IAC)}[kind]()  # fmt: skip


def _start(defn) -> dict[str, float]:
    return {"v": 0.5 * defn.top_speed}


def _drive(plant: Plant, seed: int, steps: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = plant.spec.lower_array, plant.spec.upper_array
    out = []
    for _ in range(steps):
        out.append(plant.step(lo + (hi - lo) * rng.random(lo.size)))
    return np.array(out)


@pytest.mark.parametrize("kind", PLANTS)
def test_plant_contract(kind: str, tmp_path: Path) -> None:
    defn = _definition(kind, tmp_path)
    plant, params = defn.make_plant(None, None)
    assert isinstance(plant, Plant) and params
    runs = []
    for _ in range(2):
        plant.reset(seed=3, state=_start(defn))
        runs.append(_drive(plant, seed=1))
    np.testing.assert_array_equal(runs[0], runs[1])  # deterministic
    assert np.all(np.isfinite(runs[0]))
    i_v = plant.state_names.index("v")
    assert np.all(np.abs(runs[0][:, i_v]) <= 2.0 * defn.top_speed)
    # non-finite and out-of-bound commands are replaced, counted, never integrated
    plant.reset(seed=0, state=_start(defn))
    assert plant.clipped_commands == 0
    s = plant.step(np.full(plant.spec.lower_array.size, np.nan))
    s = plant.step(plant.spec.upper_array + 10.0)
    assert plant.clipped_commands == 2 and np.all(np.isfinite(s))


def _left_command(defn) -> np.ndarray:
    """Hold speed, steer left."""
    hi = defn.spec.upper_array
    if defn.command_interface == "twist":
        return np.array([0.5 * hi[0], 0.5 * hi[1]])
    if defn.command_interface == "pedals-steer":
        return np.array([0.15, 0.0, 0.5 * hi[2]])
    return np.array([0.3, 0.0, 0.5 * hi[2]])


@pytest.mark.parametrize("kind", PLANTS)
def test_left_steering_turns_left(kind: str, tmp_path: Path) -> None:
    defn = _definition(kind, tmp_path)
    plant, _ = defn.make_plant(None, None)
    s = plant.reset(seed=0, state=_start(defn))
    for _ in range(40):
        s = plant.step(_left_command(defn))
    yaw = s[plant.state_names.index("yaw_rate" if "yaw_rate" in plant.state_names else "w")]
    assert yaw > 0.0
    assert s[plant.state_names.index("heading")] > 0.0


def test_plant_file_overrides_the_vehicle_plant_table(tmp_path: Path) -> None:
    override = tmp_path / "plant.toml"
    override.write_text('[plant]\naccel_max = 1.0\nsteer_rate_max = "90 deg/s"\n')
    _, params = load_vehicle(RC).make_plant(override, None)
    assert params["accel_max"] == 1.0 and params["brake_decel"] == 6.0
    assert params["steer_rate_max"] == pytest.approx(math.pi / 2)
    override.write_text("[plant]\nwarp = 1\n")
    with pytest.raises(ValueError, match=r"plant.toml: plant.warp: unknown"):
        load_vehicle(RC).make_plant(override, None)


def test_learned_model_as_the_plant(tmp_path: Path) -> None:
    """A model trained on the RC plant's driving steps the velocities; the pose follows."""
    from nnilqr.dynamics import FitConfig, fit, save

    defn = load_vehicle(RC)
    plant, _ = defn.make_plant(None, None)
    plant.reset(seed=0, state={"v": 1.0})
    states = _drive(plant, seed=2, steps=600)
    rng = np.random.default_rng(2)
    lo, hi = plant.spec.lower_array, plant.spec.upper_array
    U = lo + (hi - lo) * rng.random((600, lo.size))
    X = states[:, [plant.state_names.index(n) for n in defn.spec.state_names]]
    model, _ = fit(
        X[:-1], U[1:], X[1:], np.zeros(599, np.int64),
        state_names=defn.spec.state_names, control_names=defn.spec.control_names,
        dt=defn.spec.dt, config=FitConfig(hidden=(8, 8), epochs=3), progress=False,
    )  # fmt: skip
    path = save(model, tmp_path / "twin.npz")
    twin, info = defn.plant(path, None)
    assert info["model"] == str(path)
    runs = []
    for _ in range(2):
        twin.reset(seed=0, state={"v": 1.0})
        runs.append(_drive(twin, seed=4, steps=100))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.all(np.isfinite(runs[0]))
    i_v = twin.state_names.index("v")
    assert np.all(np.abs(runs[0][:, i_v]) <= 2.0 * defn.top_speed)
    assert twin.step([np.nan, 0.0, 0.0]) is not None and twin.clipped_commands == 1
    # a model of another vehicle is refused, naming the option
    with pytest.raises(ValueError, match="--plant"):
        load_vehicle(IAC).plant(path, None)


# ---------------------------------------------------------------------------------- kinematics
def _single_track(formulation: str):
    def model_step(xm, u, p):
        return xm * 0.9 + jnp.stack([u[0], 0.1 * u[2], 0.2 * u[2] * xm[0]]) * 0.1

    return single_track_problem(
        model_step, vehicle="st", control_names=("throttle", "brake", "steer"),
        bounds=((0, 0, -0.3), (1, 1, 0.3)), weights=TrackingWeights(control=(0.1, 0.1, 0.1)),
        dt=0.04, horizon_points=16, formulation=formulation,
    )  # fmt: skip


@pytest.mark.parametrize("formulation", ["frenet", "paper"])
def test_single_track_jacobians_match_central_differences(formulation: str) -> None:
    prob = _single_track(formulation)
    s = np.linspace(0.0, 30.0, 16)
    window = {"s": s, "curvature": 0.02 + 0.01 * np.sin(s / 5), "speed": 15 + 0.1 * s}
    params = prob.make_params(window, None, lever=0.4)
    rng = np.random.default_rng(0)
    x = np.array([0.3, 0.05, -0.5, 0.2, 0.01, 0.1, 14.0, 0.3, 0.2] + ([5.0] * (prob.n - 9)))
    u = np.array([0.3, 0.1, 0.05])
    x = x + 0.01 * rng.standard_normal(prob.n)
    f = jax.jit(prob.dynamics)
    fx = jax.jacfwd(f, 0)(jnp.asarray(x), jnp.asarray(u), 0, params)
    fu = jax.jacfwd(f, 1)(jnp.asarray(x), jnp.asarray(u), 0, params)
    eps = 1e-6

    def central(f, z, i):
        dz = np.zeros_like(z)
        dz[i] = eps
        return (np.asarray(f(z + dz)) - np.asarray(f(z - dz))) / (2 * eps)

    num_x = np.column_stack(
        [central(lambda z: f(jnp.asarray(z), u, 0, params), x, i) for i in range(prob.n)]
    )
    num_u = np.column_stack(
        [central(lambda z: f(x, jnp.asarray(z), 0, params), u, i) for i in range(3)]
    )
    np.testing.assert_allclose(fx, num_x, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(fu, num_u, rtol=1e-5, atol=1e-7)


def test_lateral_velocity_moves_the_cross_track_error() -> None:
    """On a straight path, heading along it: d_e_dot is the lateral velocity vy (+ b w)."""
    prob = _single_track("frenet")
    point = {"x": 0.0, "y": 0.0, "heading": 0.0, "curvature": 0.0, "speed": 10.0, "s": 0.0}
    x0 = prob.error_state(np.array([0.0, 0.0, 0.0]), np.array([10.0, 0.5, 0.1]), point, lever=0.2)
    assert float(x0[prob.index("d_e_dot")]) == pytest.approx(0.5 + 0.2 * 0.1)
    assert float(x0[prob.index("theta_e_dot")]) == pytest.approx(0.1)


# ---------------------------------------------------------------------------------- closed loop
def test_rc_car_tracks_a_circle_on_its_nominal_problem() -> None:
    from nnilqr.mpc import MPC, MPCConfig
    from nnilqr.reference import Reference
    from nnilqr.sensors import GpsConfig
    from nnilqr.sim import SimConfig, run

    defn = load_vehicle(RC)
    config = MPCConfig(horizon=20, iterations=3, window_points=32)
    problem, params = defn.nominal_problem(config.window_points)
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    radius, speed = 2.0, 1.5
    ref = Reference.from_xy(
        radius * np.sin(th), radius * (1 - np.cos(th)), np.full(th.size, speed), closed=True
    )
    plant, _ = defn.make_plant(None, None)
    gps = GpsConfig(
        offset_sigma=0.0, white_sigma=0.0, heading_sigma=0.0, speed_sigma=0.0, fix_rate=None
    )
    result = run(
        plant, MPC(problem, params, ref, defn.spec, config), ref, defn.spec.state_names,
        config=SimConfig(gps=gps, odometry_sigma={}, estimator=False),
    )  # fmt: skip
    assert result.completed, result.reason
    assert result.out_of_bounds == 0
    late = result.log[result.log["t"] > 3.0]
    assert np.abs(late["cte_true"]).max() < 0.3
    assert np.abs(late["v_true"] - late["v_ref"]).mean() < 0.3
    # a left (counter-clockwise) circle: the car steers left, on average
    assert plant.state[plant.state_names.index("steer")] > 0.0


# ---------------------------------------------------------------------------------- calibration
def _plant_log(defn, params, minutes: float, seed: int):
    """A uniform log of the family plant with ``params`` driven by the vehicle's joystick."""
    from nnilqr import collect
    from nnilqr.logs import resample
    from nnilqr.vehicles.families import build_plant

    vehicle = read_vehicle_file(defn.source).vehicle
    plant = build_plant(vehicle, params)
    rec = collect.drive(plant, defn.joystick(plant), minutes, seed, progress=False)
    log = collect.record_to_log(rec, dict(defn.log_channels), source="test")
    need = [c for c in defn.calibration_channels if c in log]
    return resample(log.select(need), defn.spec.dt)


def _blocks(log, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Fit mask [T] (two blocks of three) and block ids [T] of ``window_s`` blocks."""
    block = np.arange(log.n_rows) // round(window_s / float(log.meta["dt"]))
    return block % 3 != 2, block.astype(np.int64)


def test_calibration_recovers_plant_parameters_and_writes_a_plant_toml(tmp_path: Path) -> None:
    defn = load_vehicle(RC)
    start = read_vehicle_file(RC).vehicle.params
    true = dataclasses.replace(start, accel_max=3.0, throttle_tau=0.2, steer_tau=0.08)
    log = _plant_log(defn, true, minutes=0.5, seed=3)
    fit, block = _blocks(log, 5.0)
    free = ("accel_max", "throttle_tau", "steer_tau")
    assert defn.calibration is not None
    res = defn.calibration(CalibrationJob(log, fit, ~fit, block, free=free, window_s=5.0,
                                          budget=30))  # fmt: skip
    for name in free:
        assert getattr(res.params, name) == pytest.approx(getattr(true, name), rel=0.05), name
    assert res.report.evaluations <= 30 and res.report.free == free
    assert all(b < a for a, b in zip(res.report.rmse_initial, res.report.rmse_fitted, strict=True))
    assert res.columns == ("v RMSE m/s", "steer_rate RMSE rad/s")
    rows = dict(res.rows)
    assert set(rows) == {"plant, calibrated", "plant, start parameters", "first-order lag"}
    assert rows["plant, calibrated"][0] < rows["plant, start parameters"][0]
    assert rows["plant, calibrated"][0] < rows["first-order lag"][0]
    # the written TOML is a --plant file that gives back exactly the fitted parameters
    path = tmp_path / "plant.toml"
    res.write(path)
    _, params = defn.make_plant(path, None)
    assert params == dataclasses.asdict(res.params)


@pytest.mark.parametrize("kind", PLANTS)
def test_calibration_runs_for_every_family(kind: str, tmp_path: Path) -> None:
    defn = _definition(kind, tmp_path)
    assert defn.calibration is not None
    assert defn.calibration_channels[: len(defn.spec.state_names)] == defn.spec.state_names
    log = _plant_log(defn, read_vehicle_file(defn.source).vehicle.params, 0.1, seed=1)
    fit, block = _blocks(log, 2.0)
    res = defn.calibration(CalibrationJob(log, fit, ~fit, block, window_s=2.0, budget=2))
    assert res.report.evaluations <= 2 and len(res.report.free) >= 4
    n = len(defn.spec.state_names)
    assert len(res.columns) == n and all(len(v) == n for _, v in res.rows)
    assert all(np.isfinite(v).all() for _, v in res.rows)
    with pytest.raises(ValueError, match=r"not a parameter of the .* plant; known"):
        defn.calibration(CalibrationJob(log, fit, ~fit, block, free=("warp",), window_s=2.0,
                                        budget=2))  # fmt: skip


def test_calibrate_command_takes_a_vehicle_file(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from nnilqr.cli import app

    runner = CliRunner()
    data, out = tmp_path / "rc.parquet", tmp_path / "plant.toml"
    res = runner.invoke(app, ["collect", "--vehicle", str(RC), "--minutes", "0.25", "--seed",
                              "2", "--quiet", "--out", str(data)])  # fmt: skip
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["calibrate", "--vehicle", str(RC), "--data", str(data), "--out",
                              str(out), "--free", "accel_max", "--window-s", "2",
                              "--max-evals", "3"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "first-order lag" in res.output and "held-out" in res.output
    _, fitted = load_vehicle(RC).make_plant(out, None)
    default = dataclasses.asdict(read_vehicle_file(RC).vehicle.params)
    assert math.isfinite(fitted.pop("accel_max")) and default.pop("accel_max") > 0
    assert fitted == default


# ---------------------------------------------------------------------------------- real data
@pytest.mark.real_data
@pytest.mark.skipif(not IAC_LOG.exists(), reason=f"real IAC log not found at {IAC_LOG}")
def test_iac_model_beats_arx_on_held_out_time_blocks() -> None:
    from nnilqr.dynamics import FitConfig, block_split, fit
    from nnilqr.logs import load_dataset
    from nnilqr.validation import validate

    defn = load_vehicle(IAC)
    s = defn.spec
    ds, _ = load_dataset([IAC_LOG], defn.log_format, s.state_names, s.control_names, s.dt,
                         progress=False)  # fmt: skip
    split = block_split(ds.segment, ds.dt, val_fraction=0.3, block_seconds=30.0, seed=0, t=ds.t)
    ids = np.stack([ds.segment, split.block], axis=1)
    key = np.concatenate([[0], np.cumsum(np.any(np.diff(ids, axis=0) != 0, axis=1))])
    keyed = dataclasses.replace(ds, segment=key.astype(np.int64))
    train, test = keyed.take(split.train), keyed.take(split.val)
    model, _ = fit(
        train.x, train.u, train.x_next, train.segment, state_names=s.state_names,
        control_names=s.control_names, dt=s.dt, t=train.t,
        config=FitConfig(hidden=(32, 32), epochs=8, seed=0), progress=False,
    )  # fmt: skip
    table = validate(model, test.x, test.u, test.x_next, test.segment, test.dt)
    gain = table.improvement("rollout_1s_rmse")
    i_v, i_w = s.state_names.index("v"), s.state_names.index("w")
    assert gain[i_v] > 5.0 and gain[i_w] > 0.0, gain
    assert np.nanmean(table.improvement("rollout_3s_rmse")) > 0.0


def test_pedals_table_sets_idle_and_brake_start_and_is_checked(tmp_path: Path) -> None:
    """``[pedals]``: the MPC's problem plans the throttle from ``idle`` and brakes from
    ``brake_start`` (tracking.Pedals); without it both sit at their lower bounds; a twist
    vehicle has no pedals; a bad value names the file."""
    text = RC.read_text()
    plain, _ = vehicles.get(RC).nominal_problem(5)
    assert plain.pedals is not None and plain.pedals.idle == plain.lower[0]
    assert plain.pedals.brake_start is None
    path = tmp_path / "car.toml"
    path.write_text(text + "\n[pedals]\nidle = 0.05\nbrake_start = 0.2\n")
    problem, _ = vehicles.get(path).nominal_problem(5)
    assert problem.pedals.idle == 0.05 and problem.pedals.brake_start == 0.2
    assert problem.lower[0] == 0.05
    bad = tmp_path / "bad_car.toml"
    bad.write_text(text + "\n[pedals]\nbrake_start = 1.5\n")
    with pytest.raises(ValueError, match=r"bad_car\.toml: pedals: .*brake_start"):
        vehicles.get(bad)
    with pytest.raises(ValueError, match="has no pedals"):
        read_vehicle_file(_write(tmp_path, BASE + "\n[pedals]\nidle = 0\n"))


def test_the_joystick_drives_a_car_with_tyres_within_its_grip_and_speed() -> None:
    """The IAC car's simulated joystick (a race car with power for far beyond its top speed):
    the throttle is released past 1.5x the top speed, and at speed the steering angle stays
    within the tyres' grip, so the drive is of driving, not of a spin (it once ran away to
    2x the top speed and the collection stopped it as diverged)."""
    from nnilqr import collect
    from nnilqr.vehicles.families import JOYSTICK_GRIP_SHARE, JOYSTICK_SPEED_SHARE

    defn = load_vehicle(IAC)
    plant = defn.plant()[0]
    rec = collect.drive(plant, defn.joystick(plant), 4.0, seed=0, progress=False)
    assert np.all(np.isfinite(rec.true))
    names = rec.state_names
    v = rec.true[:, names.index("v")]
    top = defn.top_speed
    assert v.max() > top, "the drive covers speeds beyond the references' top"
    assert v.max() <= 1.05 * JOYSTICK_SPEED_SHARE * top
    steer = rec.commands[:, defn.spec.control_names.index("steer")]
    L = plant.params.cog_to_front + plant.params.cog_to_rear
    a_lat = v**2 * np.tan(np.abs(steer)) / L
    grip = JOYSTICK_GRIP_SHARE * 9.81 * plant.params.friction
    assert np.all(a_lat[v > 5.0] <= grip * (1 + 1e-9))
    assert np.any(a_lat[v > 5.0] > 0.5 * grip), "the steering still uses the grip"
