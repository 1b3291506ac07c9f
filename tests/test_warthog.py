"""Tests of the MuJoCo Warthog plant, its parameters and its calibration."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nnilqr.vehicles.base import Plant
from nnilqr.vehicles.calibration import replay_windows
from nnilqr.vehicles.warthog import (
    PLANT_STATE_NAMES,
    SPEC,
    FirstOrderLag,
    TerrainFriction,
    WarthogParams,
    WarthogPlant,
    calibrate,
    replay_rmse,
)

IV, IW = PLANT_STATE_NAMES.index("v"), PLANT_STATE_NAMES.index("w")
IWL, IWR = PLANT_STATE_NAMES.index("wheel_left"), PLANT_STATE_NAMES.index("wheel_right")


@pytest.fixture(scope="module")
def plant() -> WarthogPlant:
    return WarthogPlant()


def drive(plant: WarthogPlant, u: tuple[float, float], seconds: float) -> np.ndarray:
    """Hold command ``u`` from rest; true states [N, p]."""
    plant.reset(seed=0)
    return np.array([plant.step(u) for _ in range(round(seconds / SPEC.dt))])


def smooth_commands(seed: int, seconds: float) -> np.ndarray:
    """Joystick-like commands [T, 2]: random holds with ramps, within the bounds."""
    rng = np.random.default_rng(seed)
    n = round(seconds / SPEC.dt)
    knots = np.arange(0, n + 40, 40)
    v = rng.uniform(-1.0, 3.0, knots.size)
    w = rng.uniform(-2.0, 2.0, knots.size)
    t = np.arange(n)
    return np.stack([np.interp(t, knots, v), np.interp(t, knots, w)], axis=1)


# ------------------------------------------------------------------ interface and physics
def test_satisfies_plant_protocol(plant: WarthogPlant) -> None:
    assert isinstance(plant, Plant)
    assert plant.spec is SPEC
    assert plant.state_names[:5] == ("x", "y", "heading", "v", "w")
    s = plant.reset()
    assert s.shape == (len(plant.state_names),)
    np.testing.assert_allclose(s[[IV, IW]], 0.0, atol=1e-9)


def test_straight_line_acceleration_and_top_speed(plant: WarthogPlant) -> None:
    S = drive(plant, (4.5, 0.0), 8.0)
    v = S[:, IV]
    # accelerates: monotone (to numerical jitter) and faster at 1 s than at 0.5 s
    assert v[19] > v[9] > 0.5
    assert np.all(np.diff(v[:30]) > -1e-3)
    # saturates near 4 m/s (the TAMU log: commanded 4.95, odometry about 4) below the command
    top = v[-20:].mean()
    assert 3.7 < top < 4.4
    assert np.ptp(v[-20:]) < 0.05
    # straight: no yaw, no lateral drift
    assert abs(S[-1, 1]) < 0.05 and abs(S[-1, IW]) < 1e-3


def test_low_speed_tracks_command(plant: WarthogPlant) -> None:
    v = drive(plant, (1.0, 0.0), 5.0)[-20:, IV].mean()
    assert 0.92 < v <= 1.01  # the real v/v_cmd is 0.92-1.0


def test_reverse_is_symmetric(plant: WarthogPlant) -> None:
    fwd = drive(plant, (1.5, 0.0), 4.0)[-1, IV]
    rev = drive(plant, (-1.5, 0.0), 4.0)[-1, IV]
    assert rev == pytest.approx(-fwd, abs=0.02)


def test_spin_in_place(plant: WarthogPlant) -> None:
    S = drive(plant, (0.0, 1.5), 5.0)
    assert S[-20:, IW].mean() > 0.1  # positive command -> positive (counter-clockwise) yaw rate
    assert np.hypot(S[-1, 0], S[-1, 1]) < 0.3  # little translation
    assert abs(S[-20:, IV].mean()) < 0.05
    # left side runs backwards, right forwards
    assert S[-1, IWL] < 0 < S[-1, IWR]
    S = drive(plant, (0.0, -1.5), 5.0)
    assert S[-20:, IW].mean() < -0.1


@pytest.mark.parametrize("terrain", ["asphalt", "grass"])
def test_turns_far_less_than_commanded(terrain: str) -> None:
    p = WarthogPlant(terrain=terrain)
    S = drive(p, (1.0, 0.8), 6.0)
    ratio = S[-20:, IW].mean() / 0.8
    assert 0.05 < ratio < 0.6  # measured: median 0.32 (TAMU), 0.20 (RELLIS grass)
    assert S[-20:, IV].mean() / 1.0 > 0.85  # while the speed is kept


def test_braking_to_rest(plant: WarthogPlant) -> None:
    plant.reset()
    for _ in range(60):
        plant.step((3.0, 0.5))
    S = np.array([plant.step((0.0, 0.0)) for _ in range(80)])
    assert abs(S[-1, IV]) < 0.02 and abs(S[-1, IW]) < 0.02
    moved = np.hypot(*(S[-1, :2] - S[-10, :2]))
    assert moved < 0.02


def test_terrain_ordering() -> None:
    """Stated physics: sand (low sliding, high rolling friction) slips more and is slower."""
    out = {}
    for terrain in ("asphalt", "sand"):
        S = drive(WarthogPlant(terrain=terrain), (2.0, 0.0), 3.0)
        wheel_v = 0.3 * 0.5 * (S[-10:, IWL] + S[-10:, IWR]).mean()
        v = S[-10:, IV].mean()
        out[terrain] = (v, (wheel_v - v) / wheel_v)
    assert out["sand"][1] > out["asphalt"][1] >= -1e-3  # longitudinal slip
    assert out["sand"][0] < out["asphalt"][0]


def test_reset_state_by_names_and_arrays(plant: WarthogPlant) -> None:
    s = plant.reset(state={"v": 2.0, "w": 0.3, "heading": 1.0, "x": 5.0})
    assert s[IV] == pytest.approx(2.0, abs=1e-6)
    assert s[IW] == pytest.approx(0.3, abs=1e-6)
    assert s[PLANT_STATE_NAMES.index("heading")] == pytest.approx(1.0, abs=1e-9)
    assert s[0] == pytest.approx(5.0)
    s2 = plant.reset(state=np.array([2.0, 0.3]))
    assert s2[IV] == pytest.approx(2.0, abs=1e-6)
    s3 = plant.reset(state=s)
    np.testing.assert_allclose(s3, s, atol=1e-6)
    with pytest.raises(ValueError, match="unknown state names"):
        plant.reset(state={"speed": 1.0})
    with pytest.raises(ValueError, match="shape"):
        plant.reset(state=np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        plant.reset(state={"v": math.nan})


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(
        st.tuples(
            st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10)),
            st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10)),
        ),
        min_size=1,
        max_size=8,
    )
)
def test_bad_commands_clipped_counted_finite(plant: WarthogPlant, cmds: list) -> None:
    plant.reset(seed=1)
    expected = 0
    for u in cmds:
        arr = np.asarray(u, float)
        bad = (~np.isfinite(arr)).any() or np.any(np.abs(arr) > SPEC.upper_array)
        expected += int(bad)
        s = plant.step(arr)
        assert np.all(np.isfinite(s))
        assert abs(s[IV]) < 5.0 and abs(s[IW]) < 4.0
    assert plant.clipped_commands == expected


def test_command_shape_error(plant: WarthogPlant) -> None:
    with pytest.raises(ValueError, match="shape"):
        plant.step([1.0, 0.0, 0.0])


def test_determinism_and_noise() -> None:
    U = smooth_commands(3, 4.0)
    runs = []
    for seed in (7, 7, 8):
        p = WarthogPlant(process_noise=0.5)
        p.reset(seed=seed)
        runs.append(np.array([p.step(u) for u in U]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0] - runs[2]).max() > 1e-4  # the seed matters
    quiet = WarthogPlant()
    quiet.reset(seed=7)
    base = np.array([quiet.step(u) for u in U])
    assert np.abs(runs[0] - base).max() > 1e-4  # the noise acts
    with pytest.raises(ValueError, match="process_noise"):
        WarthogPlant(process_noise=-1.0)


# ------------------------------------------------------------------ parameters
def test_toml_round_trip(tmp_path: Path) -> None:
    p = WarthogParams(kp=123.0).with_values("sand", {"torsional": 0.2})
    path = tmp_path / "warthog.toml"
    p.to_toml(path)
    assert WarthogParams.from_toml(path) == p
    (tmp_path / "partial.toml").write_text("max_torque = 300.0\n")
    assert WarthogParams.from_toml(tmp_path / "partial.toml").max_torque == 300.0
    (tmp_path / "bad.toml").write_text("max_torq = 300.0\n")
    with pytest.raises(ValueError, match=r"bad\.toml.*max_torq"):
        WarthogParams.from_toml(tmp_path / "bad.toml")


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"mass": -1.0}, "mass"),
        ({"wheel_radius": 0.0}, "wheel_radius"),
        ({"max_torque": math.nan}, "max_torque"),
        ({"ki": -5.0}, "ki"),
        ({"physics_dt": 0.003}, "physics_dt"),
        ({"wheel_mass": 80.0}, "wheel_mass"),
        ({"wheelbase": 0.5}, "wheelbase"),
        ({"kp": 0.0, "ki": 0.0}, "kp"),
    ],
)
def test_parameter_validation(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        WarthogParams(**kwargs)


def test_terrain_validation() -> None:
    with pytest.raises(ValueError, match="sliding"):
        TerrainFriction("ice", sliding=0.0, torsional=0.0, rolling=0.0)
    with pytest.raises(ValueError, match="unknown terrain 'moon'"):
        WarthogPlant(terrain="moon")
    t = TerrainFriction("ice", 0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match="repeat"):
        WarthogParams(terrains=(t, t))
    with pytest.raises(ValueError, match="unknown parameter"):
        WarthogParams().with_values("asphalt", {"colour": 1.0})


# ------------------------------------------------------------------ calibration
def test_replay_windows_respect_segments() -> None:
    seg = np.r_[np.zeros(450, int), np.ones(30, int), np.full(250, 2)]
    wins = replay_windows(seg, 0.05, window_s=10.0, min_s=1.0)
    assert wins[0] == (0, 200) and wins[1] == (199, 399)
    for a, b in wins:
        assert len(set(seg[a:b])) == 1
    assert all(b - a >= 21 for a, b in wins)


def test_calibration_recovers_known_parameters() -> None:
    """A log the plant made with a known no-load speed and sliding friction: the fit finds both.

    The PI servo and Coulomb contact make a small stick-slip limit cycle in yaw (about 0.03
    rad/s), whose phase shifts with any parameter change, so the replay error has a noise floor
    of about 0.02: sliding friction is identifiable to about 10 %, the no-load speed (top speed)
    to well under 1 %.
    """
    n = 300
    t = np.arange(n)
    U = np.zeros((n, 2))
    U[:140, 0] = 4.5  # run up to top speed
    U[140:, 0] = np.interp(t[140:], [140, 200, 250, 300], [2.0, 1.0, 0.0, 1.5])
    U[140:, 1] = np.interp(t[140:], [140, 200, 250, 300], [0.5, 1.2, 1.5, -1.0])
    true = WarthogParams().with_values("asphalt", {"sliding": 0.6, "no_load_speed": 12.5})
    p = WarthogPlant(true)
    Y = np.array([p.reset()[[IV, IW]]] + [p.step(u)[[IV, IW]] for u in U[:-1]])
    x0 = WarthogParams()  # sliding 0.9, no_load_speed 13.8
    fitted, rep = calibrate(
        U,
        Y,
        np.zeros(n, int),
        free=("sliding", "no_load_speed"),
        x0=x0,
        window_s=15.0,
        max_evaluations=30,
    )
    assert fitted.no_load_speed == pytest.approx(12.5, rel=0.02)
    assert fitted.friction("asphalt").sliding == pytest.approx(0.6, rel=0.2)
    (rv0, rw0), (rv, rw) = rep.rmse_initial, rep.rmse_fitted
    assert rv < 0.3 * rv0 and rw < rw0
    assert fitted.friction("sand") == x0.friction("sand")  # other terrains untouched


def test_calibration_input_errors() -> None:
    U = np.zeros((50, 2))
    with pytest.raises(ValueError, match="measured"):
        calibrate(U, np.zeros((49, 2)), np.zeros(50))
    with pytest.raises(ValueError, match="non-finite"):
        bad = U.copy()
        bad[3, 1] = np.nan
        replay_rmse(WarthogParams(), bad, U, np.zeros(50))
    with pytest.raises(ValueError, match="dt"):
        calibrate(U, U, np.zeros(50), dt=0.1)
    with pytest.raises(ValueError, match="cannot fit"):
        calibrate(U, U, np.zeros(50), free=("colour",))


def _tamu_paired(path: Path, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first ``rows`` rows of the TAMU paired log on a 0.05 s grid (pandas; the file holds
    several concatenated parts, each with its header, and a truncated line between them)."""
    text = path.read_text().split("v_c,w_c,v,w,v_out,w_out,dt")[1]
    lines = [ln for ln in text.strip().splitlines() if ln.count(",") == 6][:rows]
    d = pd.read_csv(
        io.StringIO("\n".join(lines)), header=None, names=["vc", "wc", "v", "w", "vo", "wo", "dt"]
    )
    t = np.r_[0.0, np.cumsum(d.dt.to_numpy()[:-1])]
    o = np.argsort(t, kind="stable")
    t, meas, cmd = t[o], d[["v", "w"]].to_numpy()[o], d[["vc", "wc"]].to_numpy()[o]
    keep = np.r_[True, np.diff(t) > 1e-6]
    t, meas, cmd = t[keep], meas[keep], cmd[keep]
    grid = np.arange(t[0], t[-1], SPEC.dt)
    Y = np.stack([np.interp(grid, t, meas[:, c]) for c in (0, 1)], axis=1)
    U = cmd[np.searchsorted(t, grid, side="right") - 1]
    return U, Y, np.zeros(len(grid), int)


def test_real_tamu_replay_and_calibration(real_data: Path) -> None:
    path = next((real_data / "warthog_tamu").glob("warthog_dynamics_data__*.csv"))
    U, Y, seg = _tamu_paired(path, rows=1300)  # about 65 s
    fit, held = slice(0, 800), slice(800, None)
    rv, rw = replay_rmse(WarthogParams(), U[held], Y[held], seg[held])
    assert rv <= 0.3 and rw <= 0.3  # the plant's targets, with the calibrated defaults
    lag = FirstOrderLag.fit(U[fit], Y[fit], seg[fit])
    lv, lw = lag.replay_rmse(U[held], Y[held], seg[held])
    assert np.isfinite([lv, lw]).all()
    x0 = WarthogParams().with_values("asphalt", {"torsional": 0.3})
    _, rep = calibrate(U[fit], Y[fit], seg[fit], free=("torsional",), x0=x0, max_evaluations=8)
    assert rep.rmse_fitted[1] <= rep.rmse_initial[1]
    assert rep.rmse_fitted[1] < 0.3
