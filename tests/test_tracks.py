"""Tests of the track library and the simulated human driver (src/nnilqr/tracks.py)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.ndimage import uniform_filter1d

from nnilqr import tracks as T
from nnilqr import vehicles
from nnilqr.reference import Reference, cap_speed
from nnilqr.sensors import GpsConfig
from nnilqr.vehicles.gem import GemPlant
from nnilqr.vehicles.warthog import WarthogPlant

# ------------------------------------------------------------------------------ helpers


def _follow(path: T.IdealPath, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sequential nearest ideal sample of each point (never jumping branches or laps) ->
    (index [n], distance [n])."""
    idx = np.empty(len(xs), int)
    dist = np.empty(len(xs))
    j = 0
    for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
        lo, hi = max(j - 50, 0), min(j + 200, len(path.s) - 1)
        d2 = (path.x[lo : hi + 1] - x) ** 2 + (path.y[lo : hi + 1] - y) ** 2
        k = int(np.argmin(d2))
        j = lo + k
        idx[i], dist[i] = j, math.sqrt(d2[k])
    return idx, dist


@pytest.fixture(scope="module")
def runs() -> dict[str, T.Recording]:
    """One recording per ideal track with the real plants, seed 0."""
    return {n: T.recorded(n) for n in T.TRACKS}  # cached: load_reference shares them


# ------------------------------------------------------------------------------ geometry

#: independent expectations: length of one lap (m), total turning per lap (rad), 1/R max
EXPECTED = {
    "gem-circle": (2 * math.pi * 30, 2 * math.pi, 1 / 30),
    "gem-oval": (2 * (60 + 20 * math.pi + 10), 2 * math.pi, 1 / 20),
    "gem-snake": (None, 0.0, 6 * (2 * math.pi / 70) ** 2),
    "gem-eight": (None, 0.0, 1 / 25),
    "gem-combination": (None, 2 * math.pi, 1 / 15),
    "warthog-combination": (None, 2 * math.pi, 1 / 12),
}


def _sine_length(a: float, lam: float, periods: float) -> float:
    k = 2 * math.pi / lam
    return quad(
        lambda x: math.sqrt(1 + (a * k * math.cos(k * x)) ** 2), 0, periods * lam, limit=200
    )[0]


@pytest.mark.parametrize("name", list(T.TRACKS))
def test_ideal_geometry(name: str) -> None:
    spec = T.TRACKS[name]
    g = T.ideal_geometry(name, laps=1)
    length, turning, kmax = EXPECTED[name]
    if name == "gem-snake":
        length = 80.0 + _sine_length(6.0, 70.0, 3.0)
    if length is not None:
        assert g.length == pytest.approx(length, rel=1e-5)
    assert g.heading[-1] - g.heading[0] == pytest.approx(turning, abs=1e-9)
    assert float(np.max(np.abs(g.curvature))) == pytest.approx(kmax, rel=1e-3)
    # samples are evenly spaced along the curve
    seg = np.hypot(np.diff(g.x), np.diff(g.y))
    np.testing.assert_allclose(seg, np.diff(g.s), rtol=1e-3)
    gap = math.hypot(g.x[-1] - g.x[0], g.y[-1] - g.y[0])
    if spec.closed:
        assert gap < 1e-6
    else:
        assert gap > 100.0
    # curvature is the derivative of heading
    dh = np.gradient(g.heading, g.s)
    inner = slice(5, -5)
    assert np.percentile(np.abs(dh - g.curvature)[inner], 99) < 2e-3


def test_eight_crosses_itself_at_right_angles() -> None:
    g = T.ideal_geometry("gem-eight")
    half = len(g.s) // 2
    assert math.hypot(g.x[half], g.y[half]) < 0.05  # back at the crossing after one lobe
    dh = (g.heading[half] - g.heading[0]) % (2 * math.pi)
    assert min(dh, 2 * math.pi - dh) == pytest.approx(math.pi / 2, abs=1e-3)
    # the lobes lie on either side of the crossing
    assert g.x.max() > 40 and g.x.min() < -40


def test_lane_change_offsets_sideways() -> None:
    from nnilqr.tracks import _build, _lane_change

    _, x, y, th, _ = _build(_lane_change(3.5, 40.0))
    assert th[-1] == pytest.approx(0.0, abs=1e-12)
    assert y[-1] == pytest.approx(3.5, rel=0.03)
    assert x[-1] == pytest.approx(40.0, rel=0.01)


@pytest.mark.parametrize("name", list(T.TRACKS))
def test_speed_profile_in_the_papers_ranges(name: str) -> None:
    spec = T.TRACKS[name]
    g = T.ideal_geometry(name)
    v = g.speed
    assert v[0] == 0.0 and v[-1] == 0.0  # a run from rest to rest
    assert np.all(v >= 0) and v.max() <= spec.v_cruise + 1e-12
    lo, hi = (7.0, 10.0) if spec.vehicle == "gem" else (3.0, 4.0)
    assert lo <= v.max() <= hi
    # slower in curves: lateral acceleration bounded
    assert float(np.max(v**2 * np.abs(g.curvature))) <= spec.a_lat + 1e-9
    acc = np.diff(v**2) / (2 * np.diff(g.s))  # dv/dt = d(v^2)/ds / 2
    assert acc.max() <= spec.a_accel * (1 + 1e-9) and acc.min() >= -spec.a_decel * (1 + 1e-9)
    # in the tightest curve the profile is limited by a_lat, not by cruise
    k = int(np.argmax(np.abs(g.curvature)))
    assert (
        v[k]
        == pytest.approx(min(spec.v_cruise, math.sqrt(spec.a_lat / abs(g.curvature[k]))), rel=1e-6)
        or v[k] < spec.v_cruise
    )
    steady = T.ideal_geometry(name, steady=True) if spec.closed else None
    if steady is not None:
        assert steady.speed[0] == pytest.approx(steady.speed[-1])
        assert steady.speed.min() > 0.5 * spec.v_cruise


def test_ideal_path_arrays() -> None:
    x, y, v = T.ideal_path("gem-oval", ds=0.5)
    assert x.shape == y.shape == v.shape and len(x) == pytest.approx(265.66 / 0.5, abs=2)
    xs, ys, vs = T.ideal_path("gem-oval", ds=1.0, steady=True)
    ref = Reference.from_xy(xs, ys, vs, closed=True)
    assert ref.length == pytest.approx(265.66, rel=1e-3)
    assert float(np.max(np.abs(ref.curvature))) == pytest.approx(1 / 20, rel=0.03)
    with pytest.raises(ValueError, match="ds"):
        T.ideal_path("gem-oval", ds=0.0)
    with pytest.raises(ValueError, match="laps"):
        T.ideal_geometry("gem-snake", laps=2)


@settings(max_examples=30, deadline=None)
@given(
    kappa=st.lists(st.floats(-0.5, 0.5), min_size=5, max_size=60),
    v_cruise=st.floats(1.0, 12.0),
    a_lat=st.floats(0.2, 4.0),
    a_acc=st.floats(0.2, 2.0),
    a_dec=st.floats(0.2, 3.0),
)
def test_speed_profile_bounds(kappa, v_cruise, a_lat, a_acc, a_dec) -> None:
    s = np.arange(len(kappa)) * 0.7
    k = np.asarray(kappa)
    v = T.speed_profile(s, k, v_cruise, a_lat, a_acc, a_dec)
    assert np.all(np.isfinite(v)) and np.all(v >= 0) and np.all(v <= v_cruise + 1e-12)
    assert v[0] == 0 and v[-1] == 0
    assert np.all(v**2 * np.abs(k) <= a_lat * (1 + 1e-9))
    dv2 = np.diff(v**2) / np.diff(s)
    assert np.all(dv2 <= 2 * a_acc * (1 + 1e-9)) and np.all(dv2 >= -2 * a_dec * (1 + 1e-9))


# ------------------------------------------------------------------------------ recording


@pytest.mark.parametrize("name", list(T.TRACKS))
def test_recorded_reference_near_the_ideal(runs, name: str) -> None:
    rec = runs[name]
    ref, path = rec.reference, rec.path
    assert isinstance(ref, Reference) and not ref.closed
    idx, dist = _follow(path, ref.x, ref.y)
    # the GPS offset (0.25 m per axis, tau 30 s) plus the driver's error; measured at seed 0:
    # max 0.41-0.65 m, mean 0.15-0.30 m over seeds 0-3
    assert dist.max() < 1.0
    assert dist.mean() < 0.5
    assert ref.length == pytest.approx(path.length, rel=0.03)
    # the speeds the GPS recorded follow the driver's intent
    dv = ref.speed - path.speed[idx]
    assert float(np.sqrt(np.mean(dv**2))) < 0.5
    # the true path stays near the ideal too, and every command was within bounds
    names = T.default_plant(T.TRACKS[name].vehicle).state_names
    _, dtrue = _follow(path, rec.states[:, names.index("x")], rec.states[:, names.index("y")])
    assert dtrue.max() < 0.5  # measured 0.13-0.18 m
    spec = T.default_plant(T.TRACKS[name].vehicle).spec
    assert np.all(rec.commands >= spec.lower_array) and np.all(rec.commands <= spec.upper_array)
    # fixes were taken at the receiver's rate or slower, time-ordered
    assert np.all(np.diff(rec.fixes[:, 0]) >= 0.2 - 1e-9)
    assert not rec.glitched.any()


def test_recording_is_deterministic_for_a_seed(runs) -> None:
    again = T.record_run("gem-circle", GemPlant(), seed=0)
    base = runs["gem-circle"]
    np.testing.assert_array_equal(again.states, base.states)
    np.testing.assert_array_equal(again.fixes, base.fixes)
    np.testing.assert_array_equal(again.reference.x, base.reference.x)
    other = T.record_run("gem-circle", GemPlant(), seed=1)
    assert not np.array_equal(other.fixes[:, 1], base.fixes[:, 1][: len(other.fixes)])
    # the loader serves the cached recording (short names work with a vehicle)
    assert T.load_reference("circle", vehicle="gem") is base.reference
    with pytest.raises(ValueError):
        base.fixes[0, 0] = 1.0  # cached arrays are read-only


def test_glitch_reproduces_the_papers_eight_speed_drop(runs) -> None:
    clean = runs["gem-eight"]
    rec = T.record_run("gem-eight", GemPlant(), seed=0, glitch=True)
    g = T.TRACKS["gem-eight"].glitch
    assert rec.glitched.any()
    assert np.all(np.abs(rec.fixes[rec.glitched, 0] - g.time) <= g.duration / 2)
    np.testing.assert_array_equal(rec.fixes[rec.glitched, 3], g.speed)
    # everything else is the clean run (same seed)
    np.testing.assert_array_equal(rec.fixes[:, :3], clean.fixes[:, :3])
    np.testing.assert_array_equal(rec.fixes[~rec.glitched, 3], clean.fixes[~rec.glitched, 3])

    # the reference speed drops to ~0.8 m/s there, where the clean one cruises
    def cruise_min(ref: Reference) -> float:
        mid = (ref.s > 60.0) & (ref.s < ref.length - 40.0)  # away from start and stop
        return float(ref.speed[mid].min())

    assert cruise_min(rec.reference) < 1.5
    assert cruise_min(clean.reference) > 5.0
    with pytest.raises(ValueError, match="no GPS glitch"):
        T.record_run("gem-circle", GemPlant(), glitch=True)


def test_closed_recording_gives_a_steady_loop() -> None:
    rec = T.record_run("gem-circle", GemPlant(), seed=0, closed=True)
    ref = rec.reference
    assert ref.closed
    assert ref.length == pytest.approx(2 * math.pi * 30, rel=0.02)
    assert float(ref.speed.min()) > 7.0 and float(ref.speed.max()) < 8.6
    r = np.hypot(ref.x, ref.y - 30.0)  # the circle starts at the origin heading east, CCW
    assert np.abs(r - 30).max() < 1.0
    with pytest.raises(ValueError, match="open"):
        T.record_run("gem-snake", GemPlant(), closed=True)


def test_record_checks_the_plant_and_driver() -> None:
    with pytest.raises(ValueError, match="warthog plant"):
        T.record_run("gem-circle", WarthogPlant())
    with pytest.raises(ValueError, match="unknown track"):
        T.record_run("gem-square", GemPlant())

    class Odd:
        control_names = ("a", "b")
        dt, lower, upper = 0.1, (0, 0), (1, 1)

    with pytest.raises(ValueError, match="no command mapping"):
        T.HumanDriver(T.ideal_geometry("gem-circle"), Odd(), ("x", "y", "heading", "v"))
    with pytest.raises(ValueError, match="lack"):
        T.HumanDriver(T.ideal_geometry("gem-circle"), GemPlant.spec, ("x", "y"))
    with pytest.raises(ValueError, match="lookahead_min"):
        T.DriverConfig(lookahead_min=10.0, lookahead_max=5.0)
    with pytest.raises(ValueError, match="speed_kp"):
        T.DriverConfig(speed_kp=-1.0)


def test_driver_stays_within_bounds_under_a_noisy_gps() -> None:
    # a worse GPS changes the reference, never the driver (it sees the truth)
    rec = T.record_run(
        "warthog-combination",
        WarthogPlant(),
        seed=2,
        gps=GpsConfig(offset_sigma=0.5, white_sigma=0.1),
    )
    assert np.all(np.isfinite(rec.commands))
    _, dist = _follow(rec.path, rec.reference.x, rec.reference.y)
    assert dist.max() < 2.0
    assert dist.mean() > 0.1  # the larger offset shows


# ------------------------------------------------------------------------------ names, files


def test_unknown_names_list_the_known_ones() -> None:
    with pytest.raises(ValueError) as err:
        T.load_reference("gem-square")
    for n in T.list_tracks():
        assert n in str(err.value)
    with pytest.raises(ValueError, match="warthog reference"):
        T.load_reference("rellis-loop", vehicle="gem")
    with pytest.raises(ValueError, match="unknown track"):
        T.ideal_geometry("nope")
    assert set(T.list_tracks("warthog")) == {
        "warthog-combination",
        "rellis-loop",
        "rellis-hangar",
        "warthog-tamu-odom-3",
        "warthog-tamu-odom-4",
    }
    assert T.list_tracks("iac") == ["lvms-centreline"]
    assert len(T.list_tracks()) == 12


def test_missing_real_data_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="real_waypoints"):
        T.load_reference("rellis-loop", real_data_dir=tmp_path)


def test_reference_from_a_csv_file(tmp_path: Path) -> None:
    x, y, v = T.ideal_path("gem-snake", ds=1.0)
    f = tmp_path / "snake.csv"
    np.savetxt(f, np.column_stack([x, y, v]), delimiter=",", header="x,y,vel", comments="")
    ref = T.load_reference(f)
    assert ref.length == pytest.approx(T.ideal_geometry("gem-snake").length, rel=2e-3)
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="needs columns"):
        T.load_reference(bad)
    with pytest.raises(FileNotFoundError, match=r"missing\.csv"):
        T.load_reference(tmp_path / "missing.csv")


def test_a_latlon_reference_may_name_its_columns_lat_and_lon(tmp_path: Path) -> None:
    f = tmp_path / "ll.csv"
    rows = [f"{30.62 + 1e-5 * k},{-96.34 + 1e-5 * (k % 7)},2.0" for k in range(60)]
    f.write_text("lat,lon,v\n" + "\n".join(rows) + "\n")
    ref = T.load_reference(f, coords="latlon")
    assert 50.0 < ref.length < 150.0
    with pytest.raises(ValueError, match=r"ll.csv: needs columns x, y and v .*lat, lon"):
        T.load_reference(f)  # read as x, y metres it names the latitude columns


def _ref_csv(tmp_path: Path, x, y, v, name: str = "r.csv") -> Path:
    f = tmp_path / name
    f.write_text("x,y,v\n" + "".join(f"{a},{b},{c}\n" for a, b, c in zip(x, y, v, strict=True)))
    return f


@pytest.mark.parametrize(
    ("edit", "coords", "match"),
    [
        (lambda x, y, v: (x, y, ["3"] * 40 + ["abc"] + ["3"] * 39), "xy",
         r"r.csv: column 'v', line 42: 'abc' is not a finite number"),
        (lambda x, y, v: (["nan", *x[1:]], y, v), "xy", r"r.csv: column 'x', line 2: nan"),
        (lambda x, y, v: (x[:3], y[:3], v[:3]), "xy", r"r.csv: 3 point\(s\); .* at least 4"),
        (lambda x, y, v: (x, y, ["0"] * 80), "xy", r"r.csv: column 'v' is never above 0"),
        (lambda x, y, v: (x, y, ["-2"] * 80), "xy", r"r.csv: column 'v' is never above 0"),
        (lambda x, y, v: ([f"{1e4 * float(a)}" for a in x], y, v), "xy",
         r"r.csv: column 'x' spans 790000 m, more than a reference may"),
        (lambda x, y, v: ([f"{30.6 + 1e-3 * float(a)}" for a in x[:50]] + ["35.6"] * 30,
                          [f"{-96.3 + 1e-3 * float(b)}" for b in y], v), "latlon",
         r"r.csv: column 'x' spans 5 degrees"),
        (lambda x, y, v: ([f"{30.6 + 1e-3 * float(a)}" for a in x[:79]] + ["91"],
                          [f"{-96.3 + 1e-3 * float(b)}" for b in y], v), "latlon",
         r"r.csv: column 'x' \(the latitude, degrees\), line 81: 91 outside \[-90, 90\]"),
        (lambda x, y, v: ([f"{30.6 + 1e-8 * i}" for i in range(80)],
                          [f"{-96.3 + 1e-8 * i}" for i in range(80)], v), "xy",
         r"r.csv: every point lies within 1 cm .*--coords latlon"),
        (lambda x, y, v: (["0"] * 80, ["0"] * 80, v), "xy", r"r.csv: clean_path: .* distinct"),
    ],
)  # fmt: skip
def test_a_bad_reference_file_is_named_with_its_column_and_line(tmp_path, edit, coords, match):
    """Each bad reference CSV: one error naming the file, and the column and line where one
    value is wrong; never a reference of nonsense (a path of degrees read as metres, a
    speed of zero) nor a search that runs for minutes over thousands of kilometres."""
    s = np.linspace(0.0, 79.0, 80)
    x, y, v = ([f"{a:.6f}" for a in col] for col in (s, 5 * np.sin(s / 10), np.full(80, 3.0)))
    path = _ref_csv(tmp_path, *edit(x, y, v))
    with pytest.raises(ValueError, match=match):
        T.load_reference(path, coords=coords)
    if coords == "xy":  # the same rows unedited load
        T.load_reference(_ref_csv(tmp_path, x, y, v, "good.csv"))
    with pytest.raises(ValueError, match="a directory"):
        T.load_reference(str(tmp_path))


def test_plot_track_writes_a_png(runs, tmp_path: Path) -> None:
    rec = runs["gem-eight"]
    out = T.plot_track(rec.reference, rec.path, out=tmp_path / "fig" / "eight.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


# ------------------------------------------------------------------------------ real data


@pytest.mark.real_data
def test_real_references(real_data: Path) -> None:
    expected = {  # name: (length m, max speed m/s) measured from the files
        "rellis-hangar": (73.0, 1.75),
        # its longest segment, between a pivot (a turn back within 2 m) at s ~ 242 m and
        # the turn back at s ~ 643 m of the log
        "rellis-loop": (382.0, 4.4),
        "gem-tamu-path": (1861.0, 9.5),
    }
    for name, (length, vmax) in expected.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ref = T.load_reference(name, real_data_dir=real_data)
        assert any("dropped" in str(w.message) for w in caught), name  # cleaning is reported
        assert ref.length == pytest.approx(length, rel=0.03), name
        assert 0.3 < float(ref.speed.max()) <= vmax, name
        assert ref.frame is not None and not ref.closed
        assert ref.report is not None and ref.report.residual_rms < 0.1
    # the GEM log's repeated fixes were merged by the reference fit
    with pytest.warns(
        UserWarning, match=r"gem-tamu-path \(dynamics_data.*duplicate points dropped"
    ):
        gem = T.load_reference("gem-tamu-path", vehicle="gem", real_data_dir=real_data)
    assert gem.path_report.n_duplicates > 10_000


# ---------------------------------------------------------------------------------- speed cap
@pytest.mark.parametrize("name", sorted(T.TRACKS))
def test_paper_track_profiles_lie_within_the_vehicle_limits(name: str) -> None:
    """The ideal tracks' speed profiles (Table I's references) already respect the vehicle's
    lateral and yaw limits: the recorded-path cap would change nothing there."""
    d = vehicles.get(T.TRACKS[name].vehicle)
    g = T.ideal_geometry(name)
    v = cap_speed(
        g.s, g.curvature, g.speed,
        max_lateral_accel=d.max_lateral_accel, max_yaw_rate=d.max_yaw_rate,
        max_accel=T.RECORDED_ACCEL, max_decel=T.RECORDED_DECEL,
    )  # fmt: skip
    assert np.array_equal(v, g.speed)


def test_paper_tracks_are_never_capped() -> None:
    """The recorded snake's fit has a curvature spike (0.24 1/m at its lead-out) that the cap
    would slow for; the paper's references are what the simulated human drove, uncapped."""
    rec = T.recorded("gem-snake").reference
    d = vehicles.get("gem")
    _, cap = rec.with_speed_cap(
        max_lateral_accel=d.max_lateral_accel, max_yaw_rate=d.max_yaw_rate,
        max_accel=T.RECORDED_ACCEL, max_decel=T.RECORDED_DECEL,
    )  # fmt: skip
    assert cap.capped_length > 0  # the cap would bite here ...
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ... and loading the track reports no cap
        ref = T.load_reference("snake", vehicle="gem")
    assert np.array_equal(ref.speed, rec.speed)


def test_a_reference_file_is_capped_for_its_vehicle(tmp_path: Path) -> None:
    """A file path driven at 3.2 m/s round a 2.5 m radius: capped for the Warthog, with the
    cap in the cleaning warning; without a vehicle the driven speed is kept."""
    t = np.linspace(0.0, np.pi, 200)
    straight = np.linspace(-30.0, -0.2, 150)
    x = np.concatenate([straight, 2.5 * np.sin(t), straight[::-1]])
    y = np.concatenate([np.zeros(150), 2.5 - 2.5 * np.cos(t), np.full(150, 5.0)])
    path = tmp_path / "u_turn.csv"
    import pandas as pd

    pd.DataFrame({"x": x, "y": y, "v": np.full_like(x, 3.2)}).to_csv(path, index=False)
    with pytest.warns(UserWarning, match=r"speed capped on .* m of path, max cut .* m/s"):
        ref = T.load_reference(path, vehicle="warthog")
    d = vehicles.get("warthog")
    # the curvature as the cap sees it: averaged over the vehicle's length
    n = round(T.RECORDED_SMOOTHING / ref.ds)
    k = np.abs(uniform_filter1d(ref.curvature, n, mode="nearest"))
    with np.errstate(divide="ignore"):
        cap = np.minimum(np.sqrt(d.max_lateral_accel / k), d.max_yaw_rate / k)
    assert np.all(ref.speed <= cap * (1 + 1e-9))
    turn = np.abs(ref.curvature) > 0.3
    assert turn.any() and ref.speed[turn].min() < 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = T.load_reference(path)
    assert raw.speed.max() == pytest.approx(3.2, abs=0.05) and raw.speed[turn].min() > 3.0


def test_dead_reckoning_drives_a_circle() -> None:
    t = np.linspace(0.0, 4 * np.pi, 4001)  # v = 1 m/s, w = 0.5 rad/s: radius 2 m, one lap
    x, y = T.dead_reckon(t, np.ones_like(t), np.full_like(t, 0.5))
    assert np.allclose(x, 2.0 * np.sin(0.5 * t), atol=1e-5)
    assert np.allclose(y, 2.0 - 2.0 * np.cos(0.5 * t), atol=1e-5)
    with pytest.raises(ValueError, match=r"run.csv: time must increase, row 2"):
        T.dead_reckon(np.array([0.0, 0.05, 0.05, 0.1]), np.ones(4), np.zeros(4), "run.csv")
