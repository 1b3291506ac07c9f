"""Tests for nnilqr.reference: spline fit, arc length, projection, geodesy, bad input, real data."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import cumulative_trapezoid

from nnilqr.reference import (
    CleanOptions,
    FitOptions,
    LocalFrame,
    PathError,
    Reference,
    cap_speed,
    clean_path,
    progress_window,
    wrap_angle,
)

R = 20.0


def circle(n: int, laps: float = 1.0, radius: float = R, endpoint: bool = False):
    t = np.linspace(0.0, 2 * np.pi * laps, n, endpoint=endpoint)
    return radius * np.cos(t), radius * np.sin(t)


def figure_eight(n: int = 400, a: float = 30.0):
    """Lemniscate of Gerono x = a sin t, y = a sin t cos t: crosses itself at the origin."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return a * np.sin(t), a * np.sin(t) * np.cos(t)


def noisy_circle(seed: int, spacing: float = 0.5, sigma: float = 0.25):
    n = int(2 * np.pi * R / spacing)
    x, y = circle(n)
    rng = np.random.default_rng(seed)
    return x + rng.normal(0, sigma, n), y + rng.normal(0, sigma, n)


# ---------------------------------------------------------------------------------------------
# geometry of the fit


@pytest.mark.parametrize("closed", [True, False])
def test_circle_curvature_and_length(closed: bool) -> None:
    n = 126  # 1 m spacing on R = 20 m
    laps = 1.0 if closed else 0.75
    x, y = circle(n, laps, endpoint=not closed)
    ref = Reference.from_xy(x, y, np.full(n, 5.0), closed=closed)
    true_length = 2 * np.pi * R * laps
    assert abs(ref.length / true_length - 1) < 0.005
    # interior (not-a-knot ends of an open spline are less accurate)
    inner = slice(None) if closed else slice(len(ref.s) // 20, -len(ref.s) // 20)
    assert np.max(np.abs(ref.curvature[inner] * R - 1)) < 0.01
    assert ref.closed is closed
    assert abs(ref.turning - 2 * np.pi * laps) < 1e-3
    # positions on the circle, arc length uniform
    assert np.max(np.abs(np.hypot(ref.x, ref.y) - R)) < 1e-3
    step = np.hypot(np.diff(ref.x), np.diff(ref.y))
    assert np.ptp(step) < 1e-3 * step.mean()


def test_clockwise_circle_has_negative_curvature() -> None:
    x, y = circle(126)
    ref = Reference.from_xy(x, -y, np.full(126, 5.0), closed=True)
    assert np.all(ref.curvature < 0)
    assert ref.turning == pytest.approx(-2 * np.pi, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_circle_smoothing_helps(seed: int) -> None:
    """sigma = 0.25 m white noise on R = 20 m, 0.5 m spacing. Documented bounds: length within
    1 %, mean curvature within 3 %, curvature RMS error below 15 % and max error below 40 %
    (measured over seeds 0-9: <= 0.2 %, <= 1 %, <= 7 %, <= 24 %). Interpolating the same
    fixes is far worse."""
    x, y = noisy_circle(seed)
    v = np.full(x.size, 5.0)
    smooth = Reference.from_xy(x, y, v, closed=True, gps_sigma=0.25)
    raw = Reference.from_xy(x, y, v, closed=True)
    true_length = 2 * np.pi * R
    k_err = smooth.curvature * R - 1
    raw_err = raw.curvature * R - 1
    assert abs(smooth.length / true_length - 1) < 0.01
    assert abs(np.mean(smooth.curvature) * R - 1) < 0.03
    assert np.sqrt(np.mean(k_err**2)) < 0.15
    assert np.max(np.abs(k_err)) < 0.40
    assert np.sqrt(np.mean(raw_err**2)) > 10 * np.sqrt(np.mean(k_err**2))
    assert abs(raw.length / true_length - 1) > 10 * abs(smooth.length / true_length - 1)
    # the fitted curve stays close to the true circle (smoothing shrinks it slightly inwards:
    # RMS 0.05-0.13 m, max <= 0.37 m over seeds 0-5) and the residual matches the noise
    radial = np.hypot(smooth.x, smooth.y) - R
    assert np.sqrt(np.mean(radial**2)) < 0.15 and np.max(np.abs(radial)) < 0.45
    assert 0.15 < smooth.report.residual_rms < 0.35
    assert smooth.report.reparametrized


def test_dense_noisy_samples_need_the_foot_point_pass() -> None:
    """0.1 m spacing, sigma 0.25 m: chord-length parameters are mostly noise."""
    x, y = noisy_circle(3, spacing=0.1)
    v = np.full(x.size, 5.0)
    two = Reference.from_xy(x, y, v, closed=True, gps_sigma=0.25)
    one = Reference.from_xy(
        x, y, v, closed=True, options=FitOptions(gps_sigma=0.25, reparametrize=False)
    )
    rms2 = np.sqrt(np.mean((two.curvature * R - 1) ** 2))
    rms1 = np.sqrt(np.mean((one.curvature * R - 1) ** 2))
    assert rms2 < 0.15
    assert rms2 < 0.5 * rms1


def test_three_laps_heading_continuous() -> None:
    # an open recording of three laps, and the closed one-lap path sampled over three laps
    n = 3 * 126
    x, y = circle(n, laps=3.0, endpoint=True)
    rng = np.random.default_rng(4)
    xn, yn = x + rng.normal(0, 0.1, n), y + rng.normal(0, 0.1, n)
    ref = Reference.from_xy(xn, yn, np.full(n, 4.0), gps_sigma=0.1)
    assert ref.heading[-1] - ref.heading[0] == pytest.approx(6 * np.pi, abs=0.1)
    assert np.max(np.abs(np.diff(ref.heading))) < 5 * ref.ds / R
    loop = Reference.from_xy(*circle(126), np.full(126, 4.0), closed=True)
    s = np.linspace(0, 3 * loop.length, 5000)
    h = loop.sample(s).heading
    assert h[-1] - h[0] == pytest.approx(6 * np.pi, abs=1e-3)
    assert np.max(np.abs(np.diff(h))) < 2 * (s[1] - s[0]) / R


def test_closed_and_open_sampling_beyond_the_ends() -> None:
    x, y = circle(126)
    v = 5.0 + np.sin(np.linspace(0, 2 * np.pi, 126, endpoint=False))
    loop = Reference.from_xy(x, y, v, closed=True)
    L = loop.length
    s = np.array([0.3, 10.0, 77.7])
    a, b, c = loop.sample(s), loop.sample(s + L), loop.sample(s - 2 * L)
    for f in ("x", "y", "curvature", "speed"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-9)
        np.testing.assert_allclose(getattr(a, f), getattr(c, f), atol=1e-9)
    np.testing.assert_allclose(b.heading - a.heading, 2 * np.pi, atol=1e-9)
    np.testing.assert_allclose(a.heading - c.heading, 4 * np.pi, atol=1e-9)
    # position continuous across the seam
    seam = loop.sample(np.array([L - 1e-6, L + 1e-6]))
    assert math.hypot(seam.x[1] - seam.x[0], seam.y[1] - seam.y[0]) < 1e-5

    xo, yo = circle(100, laps=0.5, endpoint=True)
    arc = Reference.from_xy(xo, yo, np.linspace(2.0, 6.0, 100))
    lo, hi = arc.sample(np.array([-5.0, 0.0])), arc.sample(np.array([arc.length, arc.length + 9]))
    for f in ("x", "y", "heading", "curvature", "speed"):
        assert getattr(lo, f)[0] == getattr(lo, f)[1]
        assert getattr(hi, f)[0] == getattr(hi, f)[1]
    assert hi.speed[0] == pytest.approx(6.0, abs=0.05)
    assert lo.speed[0] == pytest.approx(2.0, abs=0.05)


def test_speed_profile_smoothed_and_non_negative() -> None:
    n = 252
    x, y = circle(n)
    s_true = np.linspace(0, 2 * np.pi * R, n, endpoint=False)
    v_true = 3.0 + 2.0 * np.cos(s_true / R)
    rng = np.random.default_rng(5)
    ref = Reference.from_xy(x, y, v_true + rng.normal(0, 0.05, n), closed=True)
    s = np.linspace(0, ref.length, 1000)
    err = ref.sample(s).speed - (3.0 + 2.0 * np.cos(s / R))
    assert np.max(np.abs(err)) < 0.06
    # a stop in the profile: the smoothed speed never goes below 0
    v_stop = np.where(np.abs(s_true - 60) < 10, 0.0, 4.0)
    stop = Reference.from_xy(x, y, v_stop, closed=True)
    assert stop.speed.min() >= 0.0
    assert stop.sample(np.linspace(-50, 300, 3001)).speed.min() >= 0.0


def test_table_is_uniform_and_consistent() -> None:
    x, y = figure_eight()
    ref = Reference.from_xy(x, y, np.full(x.size, 6.0), closed=True)
    tab = ref.table(0.5)
    K = tab.s.size
    assert all(a.shape == (K,) and a.dtype == np.float64 for a in tab[:6])
    np.testing.assert_allclose(np.diff(tab.s), tab.ds, rtol=1e-9)
    assert tab.ds <= 0.5 and K * tab.ds == pytest.approx(ref.length)
    assert tab.closed and abs(tab.turning) < 1e-6  # an eight turns left then right
    open_tab = Reference.from_xy(*circle(50, 0.5, endpoint=True), np.ones(50)).table(0.3)
    assert open_tab.s[0] == 0.0 and open_tab.s[-1] == pytest.approx(open_tab.length)
    # heading matches the direction of the table's own chords
    chord = np.arctan2(np.diff(tab.y), np.diff(tab.x))
    assert np.max(np.abs(wrap_angle(chord - tab.heading[:-1]))) < 2 * tab.ds * 0.2


# ---------------------------------------------------------------------------------------------
# projection


def test_cross_track_sign_and_heading_error_wrap() -> None:
    x = np.linspace(0.0, 50.0, 26)
    ref = Reference.from_xy(x, np.zeros_like(x), np.full(26, 3.0))
    left = ref.project(20.0, 1.5, 0.0)
    assert left.cross_track == pytest.approx(1.5, abs=1e-9)
    assert left.s == pytest.approx(20.0, abs=1e-9)
    right = ref.project(20.0, -0.7, 0.0)
    assert right.cross_track == pytest.approx(-0.7, abs=1e-9)
    assert ref.project(10.0, 0.0, 0.3).heading_error == pytest.approx(0.3)
    assert ref.project(10.0, 0.0, 2 * np.pi + 0.3).heading_error == pytest.approx(0.3)
    assert ref.project(10.0, 0.0, -np.pi).heading_error == pytest.approx(np.pi)
    assert ref.project(10.0, 0.0, np.pi).heading_error == pytest.approx(np.pi)
    assert ref.project(10.0, 0.0, -3.0 * np.pi / 2).heading_error == pytest.approx(np.pi / 2)
    # beyond the ends of an open path: clamped to the end, cross-track from its normal
    past = ref.project(60.0, 2.0, 0.0)
    assert past.s == pytest.approx(ref.length) and past.cross_track == pytest.approx(2.0)
    before = ref.project(-4.0, -1.0, 0.0)
    assert before.s == 0.0 and before.cross_track == pytest.approx(-1.0)


def test_projection_on_circle_left_is_inside() -> None:
    ref = Reference.from_xy(*circle(126), np.full(126, 5.0), closed=True)
    p = ref.project(0.0, R - 2.0, np.pi)  # CCW circle at the top heads -x; inside is left
    assert p.cross_track == pytest.approx(2.0, abs=1e-4)
    assert p.heading_error == pytest.approx(0.0, abs=1e-4)
    assert p.curvature == pytest.approx(1 / R, rel=1e-3)
    assert p.s == pytest.approx(np.pi / 2 * R, rel=1e-4)


def test_figure_eight_crossing_keeps_branch() -> None:
    x, y = figure_eight()
    ref = Reference.from_xy(x, y, np.full(x.size, 6.0), closed=True)
    # the crossing is at s = 0 and s = L/2; branch A passes it heading +45 deg, branch B -45.
    sa = ref.project(0.0, 0.0, np.pi / 4, s_prev=0.0)
    sb = ref.project(0.0, 0.0, -np.pi / 4, s_prev=ref.length / 2)
    assert abs(wrap_angle(sa.heading_ref - sb.heading_ref)) > 1.2
    # a point 0.5 m from the crossing along branch B (0.05 m off it): nearer to B than to A
    pb, nb = sb.heading_ref, sb.heading_ref + np.pi / 2
    px = 0.5 * math.cos(pb) + 0.05 * math.cos(nb)
    py = 0.5 * math.sin(pb) + 0.05 * math.sin(nb)
    near = ref.project(px, py, sa.heading_ref)  # global: the other branch (B)
    kept = ref.project(px, py, sa.heading_ref, s_prev=sa.s)  # tracking A: stays on A
    assert abs(near.cross_track) == pytest.approx(0.05, abs=0.01)
    assert abs(wrap_angle(near.heading_ref - sb.heading_ref)) < 0.05
    assert abs(kept.s - sa.s) < 1.0
    assert abs(kept.heading_error) < 0.05
    assert abs(kept.cross_track) > 0.3
    # a whole pass through the crossing: s increases smoothly, never jumps to the other lobe
    s_true = np.linspace(ref.length - 15.0, ref.length + 15.0, 200)
    r = ref.sample(s_true)
    off = 0.4 * np.sin(np.linspace(0, 6, 200))
    xs, ys = r.x - off * np.sin(r.heading), r.y + off * np.cos(r.heading)
    proj = ref.project_many(xs, ys, r.heading, s0=s_true[0])
    np.testing.assert_allclose(proj.s, s_true, atol=1e-3)
    np.testing.assert_allclose(proj.cross_track, off, atol=1e-3)
    assert np.all(np.diff(proj.s) > 0)


def test_projection_of_a_pose_in_another_frame_is_a_clear_error() -> None:
    """A pose in degrees against a path in metres, or in another UTM zone, is reported with
    the pose and the path's extent (it used to overflow the KD-tree into an IndexError)."""
    ref = Reference.from_xy(*circle(126), np.full(126, 5.0), closed=True)
    for x in (2e8, 1e200, -3e9):
        with pytest.raises(PathError, match=r"pose 0 at .* outside the path's extent"):
            ref.project(x, 0.0, 0.0)
    with pytest.raises(PathError, match="pose 2 at"):
        ref.project_many([0.0, 1.0, 5e8], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    ref.project(5e6, 0.0, 0.0)  # far but plausible (UTM-sized offsets): projected


def test_project_many_matches_project_and_wraps_laps() -> None:
    ref = Reference.from_xy(*circle(126), np.full(126, 5.0), closed=True)
    s_true = np.linspace(1.0, 2.5 * ref.length, 800)
    r = ref.sample(s_true)
    d = -1.0  # 1 m to the right of the path (outside this CCW circle)
    xs, ys = r.x - d * np.sin(r.heading), r.y + d * np.cos(r.heading)
    proj = ref.project_many(xs, ys, r.heading + 0.1)
    np.testing.assert_allclose(proj.s, s_true, atol=1e-6)
    np.testing.assert_allclose(proj.cross_track, d, atol=1e-6)
    np.testing.assert_allclose(proj.heading_error, 0.1, atol=1e-9)
    assert np.all(np.diff(proj.s) > 0) and proj.s[-1] > 2 * ref.length  # continuous over laps
    # radially outward points: the fitted curve is a circle to ~1e-6, so s to ~1e-4
    radial = ref.project_many(r.x * 1.05, r.y * 1.05, r.heading)
    np.testing.assert_allclose(radial.s, s_true, atol=1e-4)
    np.testing.assert_allclose(radial.cross_track, -0.05 * R, atol=1e-4)
    one = ref.project(xs[400], ys[400], r.heading[400], s_prev=s_true[399])
    assert one.s == pytest.approx(proj.s[400], abs=1e-9)
    assert one.cross_track == pytest.approx(d, abs=1e-6)
    # without s_prev a closed path's projection lies in [0, length)
    assert 0.0 <= ref.project(xs[700], ys[700], 0.0).s < ref.length


# hypothesis: random smooth open curves built from a random curvature profile
@st.composite
def smooth_curves(draw):
    length = draw(st.floats(20.0, 60.0))
    k0 = draw(st.floats(-0.08, 0.08))
    k1 = draw(st.floats(0.0, 0.08))
    omega = draw(st.floats(0.05, 0.5))
    phase = draw(st.floats(0.0, 2 * np.pi))
    th0 = draw(st.floats(-np.pi, np.pi))
    s = np.linspace(0.0, length, 2001)
    th = th0 + k0 * s + k1 / omega * (np.cos(phase) - np.cos(omega * s + phase))
    x = cumulative_trapezoid(np.cos(th), s, initial=0.0)
    y = cumulative_trapezoid(np.sin(th), s, initial=0.0)
    step = max(1, int(draw(st.floats(0.5, 1.5)) / (s[1] - s[0])))
    return x[::step], y[::step]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(curve=smooth_curves(), data=st.data())
def test_property_points_on_path_project_to_zero(curve, data) -> None:
    x, y = curve
    ref = Reference.from_xy(x, y, np.full(x.size, 2.0))
    s = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=8))) * ref.length
    r = ref.sample(s)
    for i in range(s.size):
        p = ref.project(r.x[i], r.y[i], r.heading[i])
        assert abs(p.cross_track) < 1e-6
        assert math.hypot(p.x_ref - r.x[i], p.y_ref - r.y[i]) < 1e-6
        # an offset point, tracked from its own arc length, gives the offset back
        d = data.draw(st.floats(-2.0, 2.0))
        if 2.0 < s[i] < ref.length - 2.0:
            q = ref.project(
                r.x[i] - d * math.sin(r.heading[i]),
                r.y[i] + d * math.cos(r.heading[i]),
                r.heading[i],
                s_prev=s[i],
            )
            assert q.cross_track == pytest.approx(d, abs=1e-6)
            # the heading spline agrees with the path's tangent to ~1e-6 rad, so the offset
            # point's foot lies within |d| * 1e-6 of s[i]
            assert q.s == pytest.approx(s[i], abs=1e-5)


@settings(max_examples=60, deadline=None)
@given(
    heading=st.floats(-1e4, 1e4, allow_nan=False),
    px=st.floats(-50, 50),
    py=st.floats(-50, 50),
)
def test_property_heading_error_in_range(heading, px, py) -> None:
    ref = _EIGHT
    p = ref.project(px, py, heading)
    assert -np.pi < p.heading_error <= np.pi
    assert math.isfinite(p.cross_track) and 0.0 <= p.s < ref.length
    assert -np.pi < wrap_angle(heading) <= np.pi


_EIGHT = Reference.from_xy(*figure_eight(200), np.full(200, 5.0), closed=True)


# ---------------------------------------------------------------------------------------------
# cleaning and bad input


def test_duplicates_removed_and_reported() -> None:
    x, y = circle(60)
    xr, yr = np.repeat(x, 6), np.repeat(y, 6)
    v = np.repeat(np.linspace(1, 2, 60), 6) + np.tile([0, 0.1, 0.2, 0.3, 0.4, 0.5], 60)
    ref = Reference.from_xy(xr, yr, v)
    assert ref.report.n_input == 360
    assert ref.report.n_duplicates == 300
    assert ref.report.n_used == 60 and not ref.report.closing_duplicate
    assert ref.report.duplicate_rows[:5].tolist() == [1, 2, 3, 4, 5]
    assert "300 repeated fixes merged" in ref.report.summary()
    # the merged speed is the run's mean (1 + 0.25 at the first fix)
    assert ref.sample(0.0).speed == pytest.approx(1.25, abs=0.05)
    assert ref.sample(ref.length).speed == pytest.approx(2.25, abs=0.05)
    # a closed recording that ends on its first fix
    closed_again = Reference.from_xy(np.r_[x, x[0]], np.r_[y, y[0]], np.ones(61), closed=True)
    assert closed_again.report.closing_duplicate and closed_again.report.n_used == 60


def _bad(match: str, *args, **kwargs):
    with pytest.raises(PathError, match=match):
        Reference.from_xy(*args, **kwargs)


def test_bad_inputs_raise_informative_errors() -> None:
    x, y = circle(20)
    v = np.ones(20)
    _bad(
        r"at least 4 distinct fixes, got 3 after merging 7 repeated",
        np.repeat(x[:3], [3, 4, 3]),
        np.repeat(y[:3], [3, 4, 3]),
        np.ones(10),
    )
    _bad(r"at least 4 poses, got 3", x[:3], y[:3], v[:3])
    xn = x.copy()
    xn[7] = np.nan
    _bad(r"x\[7\] = nan is not finite", xn, y, v)
    yi = y.copy()
    yi[3] = np.inf
    _bad(r"y\[3\] = inf", x, yi, v)
    vn = v.copy()
    vn[11] = np.nan
    _bad(r"v\[11\]", x, y, vn)
    vneg = v.copy()
    vneg[5] = -0.3
    _bad(r"v\[5\] = -0.3 m/s is negative.*negative_speed_tol", x, y, vneg)
    _bad(r"zero length: all 6 poses", np.full(6, 3.0), np.full(6, 4.0), np.ones(6))
    _bad(r"zero length \(total chord", np.array([0, 1e-9, 2e-9, 3e-9]), np.zeros(4), np.ones(4))
    _bad(r"same length \(x: 20, y: 19, v: 20\)", x, y[:-1], v)
    _bad(r"heading", x, y, v, heading=np.ones(3))
    hn = np.zeros(20)
    hn[2] = np.nan
    _bad(r"heading\[2\]", x, y, v, heading=hn)
    _bad(r"1-D", np.ones((4, 2)), y, v)
    with pytest.raises(PathError, match="gps_sigma"):
        FitOptions(gps_sigma=-1.0)
    with pytest.raises(PathError, match="resolution"):
        FitOptions(resolution=0.0)
    with pytest.raises(PathError, match="speed_sigma"):
        FitOptions(speed_sigma=float("nan"))
    ref = Reference.from_xy(x, y, v, closed=True)
    with pytest.raises(PathError, match="window"):
        ref.project(0.0, 0.0, 0.0, s_prev=1.0, window=-1.0)
    with pytest.raises(PathError, match=r"ys\[0\]"):
        ref.project(0.0, float("nan"), 0.0)
    with pytest.raises(PathError, match="ds"):
        ref.table(0.0)
    with pytest.raises(PathError, match="not finite"):
        ref.sample(np.array([0.0, np.inf]))
    with pytest.raises(PathError, match="no geodetic frame"):
        ref.to_latlon(np.zeros(1), np.zeros(1))


@settings(max_examples=40, deadline=None)
@given(
    which=st.sampled_from(["x", "y", "v", "heading"]),
    index=st.integers(0, 29),
    value=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_property_non_finite_input_is_named(which, index, value) -> None:
    x, y = circle(30)
    arrays = {"x": x.copy(), "y": y.copy(), "v": np.ones(30), "heading": np.zeros(30)}
    arrays[which][index] = value
    with pytest.raises(PathError, match=rf"^{which}\[{index}\] = -?(nan|inf) is not finite"):
        Reference.from_xy(arrays["x"], arrays["y"], arrays["v"], heading=arrays["heading"])


def test_tables_are_checked_at_construction() -> None:
    ref = Reference.from_xy(*circle(40), np.ones(40), closed=True)
    fields = {f: getattr(ref, f) for f in ("s", "x", "y", "heading", "curvature", "speed")}
    again = Reference(**fields, closed=True)
    np.testing.assert_array_equal(again.sample(3.0).x, ref.sample(3.0).x)
    with pytest.raises(ValueError, match="read-only"):
        ref.x[0] = 1.0
    s_bad = fields["s"].copy()
    s_bad[5] += 1e-3
    with pytest.raises(PathError, match="uniform"):
        Reference(**{**fields, "s": s_bad}, closed=True)
    v_bad = fields["speed"].copy()
    v_bad[3] = -1.0
    with pytest.raises(PathError, match=r"speed\[3\] = -1.0"):
        Reference(**{**fields, "speed": v_bad}, closed=True)
    x_bad = fields["x"].copy()
    x_bad[-1] += 0.5
    with pytest.raises(PathError, match="repeat the first"):
        Reference(**{**fields, "x": x_bad}, closed=True)
    with pytest.raises(PathError, match=r"same length \(s: 2"):
        Reference(**{**fields, "s": fields["s"][:-1]}, closed=True)


def test_small_negative_speeds_clipped_when_tolerated() -> None:
    x, y = circle(20)
    v = np.ones(20)
    v[[2, 9]] = -0.01
    ref = Reference.from_xy(x, y, v, options=FitOptions(negative_speed_tol=0.05))
    assert ref.report.n_negative_speeds_clipped == 2
    assert ref.speed.min() >= 0


# ---------------------------------------------------------------------------------------------
# geodesy


def test_latlon_round_trip_near_tamu() -> None:
    rng = np.random.default_rng(6)
    lat = 30.62 + rng.uniform(-0.02, 0.02, 200)
    lon = -96.34 + rng.uniform(-0.02, 0.02, 200)  # straddles the UTM 14/15 boundary at -96
    frame = LocalFrame(30.62, -96.34)
    x, y = frame.to_local(lat, lon)
    lat2, lon2 = frame.to_latlon(x, y)
    m_per_deg = 111_000.0
    assert np.max(np.abs(lat2 - lat)) * m_per_deg < 1e-3
    assert np.max(np.abs(lon2 - lon)) * m_per_deg * math.cos(math.radians(30.62)) < 1e-3
    # the frame is a ground frame: 0.01 deg of latitude is ~1108.6 m there
    xa, ya = frame.to_local(np.array([30.62, 30.63]), np.array([-96.34, -96.34]))
    assert ya[1] - ya[0] == pytest.approx(1108.6, abs=1.0)
    assert abs(xa[1] - xa[0]) < 1e-6


def test_from_latlon_and_from_utm_agree_across_the_zone_boundary() -> None:
    import pyproj

    t = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    lat = 30.62 + 0.0003 * np.sin(t)
    lon = -96.0004 + 0.0004 * np.cos(t)  # a ~70 m loop across -96 deg
    v = np.full(80, 3.0)
    ref_ll = Reference.from_latlon(lat, lon, v, closed=True)
    assert ref_ll.frame.lat0 == lat[0] and ref_ll.frame.lon0 == lon[0]
    for epsg in (32614, 32615):
        e, n = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True).transform(
            lon, lat
        )
        # grid heading of the path's direction (central differences of the UTM coordinates)
        th = np.arctan2(np.roll(n, -1) - np.roll(n, 1), np.roll(e, -1) - np.roll(e, 1))
        ref_u = Reference.from_utm(e, n, v, epsg=epsg, closed=True, heading=th)
        np.testing.assert_allclose(ref_u.x, ref_ll.x, atol=1e-3)
        np.testing.assert_allclose(ref_u.y, ref_ll.y, atol=1e-3)
        assert ref_u.frame.lat0 == pytest.approx(lat[0], abs=1e-9)
        assert abs(ref_u.report.heading_median_deviation) < 0.003
        # the same numbers taken as true-east yaw are off by the meridian convergence,
        # ~3 deg * sin(30.6 deg) = 0.027 rad, of opposite sign in zones 14 and 15
        enu = Reference.from_utm(e, n, v, epsg=epsg, closed=True, heading=th, heading_frame="enu")
        expected = 0.0267 if epsg == 32614 else -0.0267
        assert enu.report.heading_median_deviation == pytest.approx(expected, abs=0.003)
    # zone 15 numbers read as zone 14 put the path hundreds of km away
    e15, n15 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32615", always_xy=True).transform(
        lon, lat
    )
    wrong = Reference.from_utm(e15, n15, v, zone=14, closed=True)
    assert abs(wrong.frame.lon0 - lon[0]) > 3.0
    # mapping the reference back gives the fixes' neighbourhood
    la, lo = ref_ll.to_latlon(ref_ll.x[:1], ref_ll.y[:1])
    assert abs(la[0] - lat[0]) * 111_000 < 0.5 and abs(lo[0] - lon[0]) * 96_000 < 0.5


def test_from_utm_requires_a_zone() -> None:
    e = 754855.0 + np.arange(10.0)
    n = np.full(10, 3390420.0) + np.sin(np.arange(10.0))
    with pytest.raises(PathError, match="zone"):
        Reference.from_utm(e, n, np.ones(10))
    with pytest.raises(PathError, match="exactly one"):
        Reference.from_utm(e, n, np.ones(10), zone=14, epsg=32614)
    with pytest.raises(PathError, match=r"1\.\.60"):
        Reference.from_utm(e, n, np.ones(10), zone=61)
    with pytest.raises(PathError, match="heading_frame"):
        Reference.from_utm(e, n, np.ones(10), zone=14, heading=np.zeros(10), heading_frame="x")
    with pytest.raises(PathError, match="not a UTM zone"):
        Reference.from_utm(e, n, np.ones(10), epsg=4326)
    with pytest.raises(PathError, match=r"easting\[0\].*from_xy"):
        Reference.from_utm(e - 754855.0, n, np.ones(10), zone=14)
    with pytest.raises(PathError, match=r"lat\[1\] = 95.0 deg is outside \[-90, 90\]"):
        Reference.from_latlon(np.array([30.0, 95.0, 30.0, 30.0]), np.zeros(4), np.ones(4))


# ---------------------------------------------------------------------------------------------
# real references (skipped without ../shared/data/real)


def test_real_rellis_hanger_path(real_data) -> None:
    df = pd.read_csv(real_data / "warthog_rellis" / "warthog_real__new_hanger_waypoints.csv")
    assert list(df.columns) == ["x", "y", "th", "v", "z"]
    opts = FitOptions(gps_sigma=0.05, negative_speed_tol=0.05)
    with pytest.raises(PathError, match=r"v\[0\] = -0.0115"):
        Reference.from_utm(df.x, df.y, df.v, zone=14)
    full = Reference.from_utm(
        df.x, df.y, df.v, zone=14, heading=df.th, heading_frame="enu", options=opts
    )
    rep = full.report
    assert rep.n_input == 138 and rep.n_negative_speeds_clipped == int((df.v < 0).sum()) == 6
    # the file starts and ends with a short hook back over the path: both are flagged
    assert rep.reversal_rows.tolist() == [4, 136]
    # th points opposite to the order of the waypoints (driven in reverse, or th flipped)
    assert rep.heading_rms_deviation > 2.5 and abs(rep.heading_median_deviation) > 2.9
    assert 70.0 < full.length < 85.0
    # without the hooks: a smooth ~73 m path a Warthog drives at ~1.6 m/s
    ref = Reference.from_utm(df.x[5:137], df.y[5:137], df.v[5:137], zone=14, options=opts)
    assert ref.report.reversal_rows.size == 0
    assert 70.0 < ref.length < 80.0
    assert np.max(np.abs(ref.curvature)) < 1.0  # tightest turn ~2 m radius
    assert 1.3 < np.median(ref.speed) < 1.8 and ref.speed.min() >= 0.0
    assert ref.report.residual_rms < 0.1


def test_real_rellis_loop(real_data) -> None:
    df = pd.read_csv(
        real_data / "warthog_rellis" / "env_ranger__real_waypoints.csv",
        header=None,
        names=["x", "y", "th", "v", "z"],
    )
    assert len(df) == 2135
    args = (df.x.to_numpy(), df.y.to_numpy(), df.v.to_numpy())
    # the log reverses at about -1 m/s around rows 1985-1988: an error unless tolerated
    with pytest.raises(PathError, match=r"v\[1985\] = -0.435"):
        Reference.from_utm(*args, zone=14, options=FitOptions(negative_speed_tol=0.2))
    opts = FitOptions(gps_sigma=0.05, negative_speed_tol=1.1)
    th = df.th.to_numpy()
    ref = Reference.from_utm(
        *args, zone=14, closed=True, heading=th, heading_frame="enu", options=opts
    )
    rep = ref.report
    # th is a true-east yaw: as a grid heading it is off by the meridian convergence there
    grid = Reference.from_utm(*args, zone=14, closed=True, heading=th, options=opts).report
    assert abs(rep.heading_median_deviation) < 0.01
    assert grid.heading_median_deviation == pytest.approx(-0.0236, abs=0.005)
    assert rep.n_negative_speeds_clipped == 11
    assert {1410, 1671, 1988} <= set(rep.reversal_rows.tolist())  # where the log reverses
    assert 1250.0 < ref.length < 1320.0
    assert np.percentile(np.abs(ref.curvature), 95) < 1.0  # cusps only at the reversals
    assert rep.heading_rms_deviation < 0.5
    assert 2.0 < np.mean(ref.speed) < 3.5 and ref.speed.max() < 4.5
    assert rep.residual_rms < 0.1
    # the fitted path, walked along over two laps, projects onto itself without branch jumps
    # (it crosses itself many times; at the reversals' near-cusps a second foot point lies
    # within millimetres, so there s may differ by one grid cell)
    s = np.arange(0.0, 2 * ref.length, 1.0)
    r = ref.sample(s)
    proj = ref.project_many(r.x, r.y, r.heading, s0=0.0)
    assert np.max(np.abs(proj.s - s)) < 0.1
    assert np.max(np.abs(proj.cross_track)) < 0.01
    assert np.mean(np.abs(proj.s - s) < 1e-6) > 0.99


def test_real_gem_gps_path(real_data) -> None:
    df = pd.read_csv(real_data / "gem_tamu" / "dynamics_data__2020-01-03_65b7cc5.csv")
    lat, lon, vel = df.x.to_numpy(), df.y.to_numpy(), df.vel.to_numpy()
    ref = Reference.from_latlon(lat, lon, vel, gps_sigma=0.1)
    rep = ref.report
    assert rep.n_input == len(df) == 15908
    assert rep.n_duplicates == 13267 and rep.n_used == 2641  # ~5 of 6 rows repeat a fix
    assert f"{rep.n_duplicates} repeated fixes merged" in rep.summary()
    assert ref.frame.lat0 == lat[0] and ref.frame.lon0 == lon[0]
    assert 1800.0 < ref.length < 1950.0
    assert np.max(np.abs(ref.curvature)) < 0.35  # a car: turning radius > ~3 m
    assert ref.speed.max() < 10.0 and ref.speed.min() >= 0.0
    assert rep.residual_rms < 0.15
    # the only turn-backs in the fixes are GPS jitter while (nearly) standing
    assert np.all(vel[rep.reversal_rows] < 0.1)
    # the path maps back to the logged fixes' neighbourhood
    la, lo = ref.to_latlon(ref.x[[0, -1]], ref.y[[0, -1]])
    assert abs(la[0] - lat[0]) * 111_000 < 1.0 and abs(la[1] - lat[-1]) * 111_000 < 1.0
    assert abs(lo[0] - lon[0]) * 96_000 < 1.0 and abs(lo[1] - lon[-1]) * 96_000 < 1.0


# ---------------------------------------------------------------------------------------------
# recorded paths: cleaning, cusps, self-crossings, bounded projection


def _trochoid_loops() -> Reference:
    """A path with two small loops, each crossing itself (~9 m of path per loop)."""
    t = np.linspace(-np.pi, 3 * np.pi, 400)
    x, y = 2.0 * t - 3.2 * np.sin(t), -3.2 * np.cos(t)
    return Reference.from_xy(x, y, np.ones_like(x))


def test_clean_path_merges_stops_and_drops_duplicates() -> None:
    x = np.r_[np.arange(0.0, 10.0, 0.5), 10.0 + 0.3 * np.cos(np.arange(8)), 10.5, 11.0, 11.0]
    y = np.r_[np.zeros(20), 0.3 * np.sin(np.arange(8)), 0.0, 0.0, 0.0]
    v = np.r_[np.ones(20), np.full(8, 0.02), 1.0, 1.0, 1.0]
    cleaned = clean_path(x, y, v)
    rep = cleaned.report
    assert rep.n_input == 31
    assert rep.stops.tolist() == [[20, 27]] and rep.n_jitter_merged == 7
    assert rep.duplicate_rows.tolist() == [30] and rep.n_duplicates == 1
    assert rep.n_kept == 31 - 7 - 1 == len(cleaned.x)
    i = int(np.flatnonzero(cleaned.rows == 20)[0])  # the stop: one point at its centroid
    assert cleaned.x[i] == pytest.approx(np.mean(x[20:28])) and cleaned.direction[i] == 0
    assert "7 stationary rows merged into 1 stops (rows 20-27)" in rep.summary()
    assert "1 duplicate points dropped" in rep.summary()
    assert len(rep.segments) == 1 and rep.cusp_rows.size == 0 and not rep.crossings


def test_clean_path_splits_a_reversal_into_directed_segments() -> None:
    # forward 10 m east, back 4 m (negative speed), then forward north-west
    fwd = np.arange(0.0, 10.01, 0.5)
    back = 10.0 - np.arange(0.5, 4.01, 0.5)
    x = np.r_[fwd, back, np.full(10, 6.0) - 0.3 * np.arange(1, 11)]
    y = np.r_[np.zeros(fwd.size + back.size), 0.5 * np.arange(1, 11)]
    v = np.r_[np.ones(fwd.size), -np.ones(back.size), np.ones(10)]
    rep = clean_path(x, y, v).report
    assert rep.n_reverse_rows == back.size
    # the turn back (a heading flip) and the end of the reversal (the speed's sign)
    assert rep.cusp_rows.tolist() == [20, 28] and rep.cusp_s[0] == pytest.approx(10.0)
    dirs = [g.direction for g in rep.segments]
    assert dirs == [1, -1, 1]
    assert rep.segments[0].s_end == pytest.approx(10.0) and rep.segments[1].length == 4.0
    with pytest.raises(PathError, match=r"s = 10\.00 m \(row 20\)"):
        clean_path(x, y, v, options=CleanOptions(reversals="error"))
    with pytest.raises(PathError, match="reversals"):
        CleanOptions(reversals="drop")


def test_clean_path_finds_self_crossings() -> None:
    ref = _trochoid_loops()
    t = ref.table(0.5)
    rep = clean_path(t.x, t.y, t.speed).report
    assert len(rep.crossings) >= 2 and rep.cusp_rows.size == 0
    assert all(c.distance < 2.0 for c in rep.crossings)
    # the branches meeting at a crossing lie a loop (~9-10 m) apart along the path
    assert 8.0 < rep.min_crossing_gap < 12.0
    assert "self-crossings" in rep.summary()


def test_bounded_projection_stays_on_its_branch_through_a_loop() -> None:
    ref = _trochoid_loops()
    s = np.arange(0.5, ref.length - 0.5, 0.05)  # 1 m/s at 20 Hz
    r = ref.sample(s)
    off = 0.5  # half a metre left of the path: inside a loop the other branch is nearer
    px, py = r.x - off * np.sin(r.heading), r.y + off * np.cos(r.heading)
    wide = ref.project_many(px, py, r.heading, s0=s[0], window=10.0)
    assert np.max(np.abs(wide.s - s)) > 5.0  # a 10 m search jumps to the other branch
    w = progress_window(10.0, 1.0, 0.05)
    assert w == pytest.approx(1.1)
    p = ref.project_many(px, py, r.heading, s0=s[0], window=w)
    assert np.max(np.abs(p.s - s)) < 1e-4
    assert np.max(np.abs(p.heading_error)) < 1e-4
    assert progress_window(10.0, 50.0, 1.0) == 10.0  # never wider than the window given
    assert progress_window(10.0, math.nan, 0.05) == 10.0
    assert progress_window(10.0, 0.0, 0.05) == 1.0  # turning on the spot: the slack only


def test_real_paths_cleaned(real_data) -> None:
    rellis = real_data / "warthog_rellis"
    df = pd.read_csv(rellis / "env_ranger__real_waypoints.csv", header=None)
    rep = clean_path(df[0], df[1], df[3]).report
    assert rep.n_input == 2135
    # turning on the spot at s ~ 643 m: one stop (plus its tail), then a cusp
    assert rep.stops[0].tolist() == [1084, 1102] and rep.n_jitter_merged == 23
    # and two pivots (a turn back within 2 m while moving: s ~ 242 m and ~ 1232 m)
    assert rep.cusp_rows.tolist() == [405, 1109, 1671, 1842, 1984, 1988, 2065]
    assert rep.n_pivots == 2
    assert rep.cusp_s[1] == pytest.approx(643.0, abs=1.0)
    assert [g.direction for g in rep.segments] == [1, 1, 1, 1, 1, -1, 1, 1]
    assert rep.segments[0].length == pytest.approx(241.8, abs=1.0)
    assert rep.n_reverse_rows == 4 and len(rep.crossings) > 100  # overlapping laps
    # the hangar path: its th is ~pi off the travel direction, its speeds positive: forward
    df = pd.read_csv(rellis / "warthog_real__new_hanger_waypoints.csv")
    cleaned = clean_path(df.x, df.y, df.v)
    rep = cleaned.report
    assert rep.stops.tolist() == [[0, 4], [136, 137]]
    k = cleaned.longest()
    assert rep.segments[k].direction == 1 and 72.0 < rep.segments[k].length < 76.0


def test_clean_path_splits_at_a_pivot_spread_over_several_chords() -> None:
    """A turn back of 170 deg along a 0.9 m arc (no chord pair turns more than 20 deg) is a
    pivot: a cusp, the path split there; without the rule it is one segment."""
    east = np.arange(0.0, 10.0, 0.25)
    a = np.linspace(-np.pi / 2, np.pi / 2 - np.radians(10), 10)  # 170 deg around r = 0.3 m
    back = np.arange(0.25, 8.0, 0.25)
    hx = 10.0 + 0.3 * np.cos(a[-1]) - back * np.cos(np.radians(10))
    hy = 0.3 + 0.3 * np.sin(a[-1]) + back * np.sin(np.radians(10))
    x = np.r_[east, 10.0 + 0.3 * np.cos(a), hx]
    y = np.r_[np.zeros(east.size), 0.3 + 0.3 * np.sin(a), hy]
    v = np.ones(x.size)
    chords = np.arctan2(np.diff(y), np.diff(x))
    assert np.max(np.abs(np.angle(np.exp(1j * np.diff(chords))))) < np.radians(25)
    rep = clean_path(x, y, v).report
    assert rep.n_pivots == 1 and len(rep.segments) == 2
    assert east.size <= rep.cusp_rows[0] < east.size + a.size
    assert rep.cusp_s[0] == pytest.approx(10.0 + 0.45, abs=0.5)
    assert "1 pivots" in rep.summary()
    assert len(clean_path(x, y, v, options=CleanOptions(pivot_length=0.0)).report.segments) == 1
    with pytest.raises(PathError, match="pivot_length"):
        CleanOptions(pivot_length=-1.0)


def test_clean_path_low_pass_removes_sub_vehicle_wiggles_and_keeps_turns() -> None:
    """A 0.3 m wiggle of 1.5 m wavelength on a straight, then a turn of R = 10 m: low-passed
    at 1 m the wiggle is gone (Gaussian gain exp(-2 pi^2 sigma^2 / lambda^2) ~ 1e-4) and the
    turn moves inward by about sigma^2 / (2 R) = 5 cm; the report's largest shift is the
    measured one."""
    s1 = np.arange(0.0, 30.0, 0.1)
    wig = np.where((s1 > 10) & (s1 < 20), 0.3 * np.sin(2 * np.pi * s1 / 1.5), 0.0)
    th = np.arange(0.01, np.pi / 2, 0.01)
    x = np.r_[s1, 30.0 + 10.0 * np.sin(th)]
    y = np.r_[wig, 10.0 - 10.0 * np.cos(th)]
    v = np.ones(x.size)
    raw = clean_path(x, y, v)
    smooth = clean_path(x, y, v, options=CleanOptions(smoothing_length=1.0, pivot_length=0.0))
    assert len(smooth.report.segments) == 1
    xs, ys, _ = smooth.segment(0)
    xr, yr, _ = raw.segment(0)
    np.testing.assert_array_equal(xr, raw.x) and np.testing.assert_array_equal(yr, raw.y)
    straight = (xs > 12) & (xs < 18)
    assert np.max(np.abs(ys[straight])) < 0.01  # the wiggle is gone
    assert np.hypot(xs[[0, -1]] - x[[0, -1]], ys[[0, -1]] - y[[0, -1]]).max() < 1e-9  # ends
    turn = np.arange(s1.size + 20, x.size - 20)  # away from the turn's ends
    r = np.hypot(xs[turn] - 30.0, ys[turn] - 10.0)
    assert np.all(r < 10.0) and np.all(r > 10.0 - 0.1)  # inward, by about 5 cm
    shift = np.hypot(xs - x, ys - y)
    assert smooth.report.smoothing_shift == pytest.approx(shift.max())
    assert smooth.report.smoothing_shift == pytest.approx(0.3, abs=0.02)  # the wiggle's crest
    assert "low-passed at 1 m" in smooth.report.summary()
    assert raw.report.smoothing_shift == 0.0 and "low-passed" not in raw.report.summary()


# ---------------------------------------------------------------------------------- speed cap
_LIMITS = {"max_lateral_accel": 1.5, "max_yaw_rate": 1.0, "max_accel": 0.5, "max_decel": 1.0}


def _bend(ds: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """50 m straight, 10 m of radius 2.5 m, 50 m straight, driven at 3.2 m/s: s, kappa, v."""
    s = np.arange(0.0, 110.0 + ds / 2, ds)
    kappa = np.where((s >= 50.0) & (s <= 60.0), 1.0 / 2.5, 0.0)
    return s, kappa, np.full_like(s, 3.2)


def test_speed_cap_in_a_bend_brakes_before_it_and_keeps_the_straights() -> None:
    s, kappa, v = _bend()
    out = cap_speed(s, kappa, v, **_LIMITS)
    bend = (s >= 50.0) & (s <= 60.0)
    # in the bend: min(sqrt(1.5 * 2.5), 1.0 * 2.5) = 1.936 m/s (the lateral limit binds)
    assert np.allclose(out[bend], math.sqrt(1.5 * 2.5))
    # before it, braking at 1 m/s^2 from 3.2 m/s: v^2 = v_bend^2 + 2 a (50 - s)
    d_brake = (3.2**2 - 1.5 * 2.5) / (2 * 1.0)
    ramp = (s < 50.0) & (s > 50.0 - d_brake)
    assert np.allclose(out[ramp], np.sqrt(1.5 * 2.5 + 2 * 1.0 * (50.0 - s[ramp])), atol=1e-9)
    # after it, speeding up at 0.5 m/s^2; far from the bend the driven speed is kept
    assert np.all(out <= v)
    assert np.all(out[s < 50.0 - d_brake - 0.1] == 3.2)
    assert np.all(out[s > 60.0 + (3.2**2 - 1.5 * 2.5) / (2 * 0.5) + 0.1] == 3.2)
    dv2 = np.diff(out**2) / np.diff(s)
    assert dv2.min() >= -2 * 1.0 - 1e-9 and dv2.max() <= 2 * 0.5 + 1e-9
    # the yaw limit binds in a tighter bend: radius 1 m, min(sqrt(1.5), 1.0) = 1 m/s
    out1 = cap_speed(s, np.where(kappa > 0, 1.0, 0.0), v, **_LIMITS)
    assert np.allclose(out1[bend], 1.0)


def test_speed_cap_keeps_a_slow_or_straight_path_and_a_slow_recorded_speed() -> None:
    s, kappa, v = _bend()
    assert np.array_equal(cap_speed(s, np.zeros_like(s), v, **_LIMITS), v)
    slow = np.full_like(s, 1.0)  # under every cap: the driven speed, start and stop kept
    slow[:5] = 0.0
    assert np.array_equal(cap_speed(s, kappa, slow, **_LIMITS), slow)
    none = dict(_LIMITS, max_lateral_accel=math.inf, max_yaw_rate=math.inf)
    assert np.array_equal(cap_speed(s, kappa, v, **none), v)


def test_speed_cap_ramps_the_given_speed_when_asked() -> None:
    """``ramp_given``: a start from rest and a step down in the given speed speed up and brake
    within the limits too; the bends' cap and everything already within the limits stay."""
    s, kappa, v = _bend()
    v = v.copy()
    v[:5] = 0.0  # a start from rest
    v[s > 80.0] = 1.0  # a step down on the last straight
    kept = cap_speed(s, kappa, v, **_LIMITS)
    ramped = cap_speed(s, kappa, v, **_LIMITS, ramp_given=True)
    assert np.all(ramped <= kept) and np.all(ramped <= v)
    dv2 = np.diff(ramped**2) / np.diff(s)
    assert dv2.max() <= 2 * 0.5 + 1e-9 and dv2.min() >= -2 * 1.0 - 1e-9
    dv2_kept = np.diff(kept**2) / np.diff(s)
    assert dv2_kept.max() > 2 * 0.5 and dv2_kept.min() < -2 * 1.0  # the steps, as given
    bend = (s >= 50.0) & (s <= 60.0)
    assert np.allclose(ramped[bend], kept[bend])
    # from rest at 0.5 m/s^2: v^2 = 2 a (s - s_0) until the given 3.2 m/s
    s0 = s[4]
    up = (s > s0) & (s < s0 + 3.2**2 / (2 * 0.5) - 0.1)
    assert np.allclose(ramped[up], np.sqrt(2 * 0.5 * (s[up] - s0)), atol=1e-9)
    # braking at 1 m/s^2 into the step: v^2 = 1 + 2 a (80 - s)
    s1 = s[s > 80.0][0]  # the first point of the step
    down = (s < s1) & (s > s1 - (3.2**2 - 1.0) / (2 * 1.0) + 0.1)
    assert np.allclose(ramped[down], np.sqrt(1.0 + 2 * 1.0 * (s1 - s[down])), atol=1e-9)
    calm = np.full_like(s, 1.0)  # already within every limit: unchanged either way
    assert np.array_equal(cap_speed(s, kappa, calm, **_LIMITS, ramp_given=True), calm)
    # a loop whose given speed stops at the seam (its last point is its first): braked into
    # and started from the stop on both sides of the seam
    loop = np.full_like(s, 3.0)
    loop[-1] = 0.0
    out = cap_speed(s, np.zeros_like(s), loop, **_LIMITS, closed=True, ramp_given=True)
    assert out[0] == out[-1] == 0.0
    dv2 = np.diff(out**2) / np.diff(s)
    assert dv2.max() <= 2 * 0.5 + 1e-9 and dv2.min() >= -2 * 1.0 - 1e-9


def test_speed_cap_averages_a_kink_over_the_vehicle_length() -> None:
    """A kink: 1 rad of heading within 0.2 m (kappa 5 1/m). Averaged over 1 m, the vehicle
    turns through it at 1 rad/m, and the cap is that of a 1 m radius."""
    s, _, v = _bend(ds=0.01)
    kappa = np.where((s >= 50.0) & (s < 50.2), 5.0, 0.0)
    spike = cap_speed(s, kappa, v, **_LIMITS)
    averaged = cap_speed(s, kappa, v, **_LIMITS, length=1.0)
    assert spike.min() == pytest.approx(1.0 / 5.0)  # the yaw limit at kappa 5
    assert averaged.min() == pytest.approx(1.0, rel=0.02)  # min(sqrt(1.5 / 1), 1 / 1)
    with pytest.raises(PathError, match="length must be >= 0 m"):
        cap_speed(s, kappa, v, **_LIMITS, length=-1.0)


def test_speed_cap_wraps_round_a_closed_path() -> None:
    """A bend just after the seam of a loop: the braking ramp lies at the end of the lap."""
    s = np.arange(0.0, 100.0 + 0.025, 0.05)
    kappa = np.where((s > 2.0) & (s < 8.0), 0.5, 0.0)
    v = np.full_like(s, 3.0)
    closed = cap_speed(s, kappa, v, **_LIMITS, closed=True)
    opened = cap_speed(s, kappa, v, **_LIMITS)
    assert closed[-1] == closed[0] < 3.0  # braking already at the seam
    # braking from 3 m/s to sqrt(1.5 / 0.5) at 1 m/s^2 takes 3 m: from s = 99 m of the lap
    assert np.all(closed[s > 99.05] < 3.0) and np.all(opened[s > 97.0] == 3.0)
    assert np.all(closed[(s > 20.0) & (s < 98.95)] == 3.0)


def test_reference_with_speed_cap_reports_what_it_cut() -> None:
    t = np.linspace(0.0, 1.0, 400)
    x = np.concatenate([np.linspace(-40.0, 0.0, 200), 2.5 * np.sin(np.pi * t), np.zeros(1)])
    y = np.concatenate([np.zeros(200), 2.5 - 2.5 * np.cos(np.pi * t), np.zeros(1)])
    x, y = x[:-1], y[:-1]
    ref = Reference.from_xy(x, y, np.full_like(x, 3.2))
    capped, cap = ref.with_speed_cap(**_LIMITS)
    assert np.array_equal(capped.x, ref.x) and np.array_equal(capped.curvature, ref.curvature)
    cut = ref.speed - capped.speed
    assert cap.max_cut == pytest.approx(cut.max()) and cap.max_cut > 1.0
    assert cap.capped_length == pytest.approx(np.count_nonzero(cut > 1e-6) * ref.ds)
    assert "speed capped on" in cap.summary() and "max cut" in cap.summary()
    _, none = ref.with_speed_cap(**dict(_LIMITS, max_lateral_accel=1e9, max_yaw_rate=1e9))
    assert none.capped_length == 0.0 and "within" in none.summary()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"max_lateral_accel": 0.0}, "max_lateral_accel must be > 0"),
        ({"max_yaw_rate": -1.0}, "max_yaw_rate must be > 0"),
        ({"max_decel": math.inf}, "max_decel must be > 0, got inf"),
        ({"max_accel": math.nan}, "max_accel must be > 0"),
    ],
)
def test_speed_cap_rejects_bad_limits(change: dict, match: str) -> None:
    s, kappa, v = _bend()
    with pytest.raises(PathError, match=match):
        cap_speed(s, kappa, v, **{**_LIMITS, **change})


def test_speed_cap_rejects_bad_arrays() -> None:
    s, kappa, v = _bend()
    with pytest.raises(PathError, match="s must increase"):
        cap_speed(s[::-1], kappa, v, **_LIMITS)
    with pytest.raises(PathError, match=r"speed\[3\] = -1.0 is negative"):
        cap_speed(s, kappa, np.where(np.arange(len(s)) == 3, -1.0, v), **_LIMITS)
    with pytest.raises(PathError):
        cap_speed(s, kappa[:-1], v, **_LIMITS)
