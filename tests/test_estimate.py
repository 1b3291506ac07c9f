"""The pose filter (estimate.py): it beats raw GPS, skips bad measurements, wraps angles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnilqr.estimate import FilterConfig, PoseFilter, wrap_angle


def simulate_circle(seed: int, n: int = 1200, dt: float = 0.05) -> dict[str, np.ndarray]:
    """A vehicle on a 10 m circle at 3 m/s; odometry and white-noise GPS/heading."""
    rng = np.random.default_rng(seed)
    v, w = 3.0, 0.3
    t = np.arange(n) * dt
    th = w * t
    x, y = v / w * np.sin(th), v / w * (1 - np.cos(th))
    return {
        "x": x,
        "y": y,
        "th": th,
        "v_meas": v + rng.normal(0, 0.05, n),
        "w_meas": w + rng.normal(0, 0.02, n),
        "gx": x + rng.normal(0, 0.25, n),
        "gy": y + rng.normal(0, 0.25, n),
        "gth": th + rng.normal(0, np.deg2rad(0.3), n),
    }


def run_filter(d: dict[str, np.ndarray], dt: float = 0.05) -> np.ndarray:
    f = PoseFilter()
    f.reset(d["gx"][0], d["gy"][0], d["gth"][0])
    est = [f.z.copy()]
    for k in range(1, d["x"].size):
        f.predict(d["v_meas"][k - 1], d["w_meas"][k - 1], dt)
        f.update_gps(d["gx"][k], d["gy"][k])
        f.update_heading(d["gth"][k])
        est.append(f.z.copy())
    return np.array(est)


def test_filter_beats_raw_gps_on_circle() -> None:
    d = simulate_circle(seed=1)
    est = run_filter(d)
    settle = 100
    raw = np.hypot(d["gx"] - d["x"], d["gy"] - d["y"])[settle:]
    err = np.hypot(est[:, 0] - d["x"], est[:, 1] - d["y"])[settle:]
    assert np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(raw**2))
    th_err = wrap_angle(est[:, 2] - d["th"])[settle:]
    assert np.max(np.abs(th_err)) < np.deg2rad(1.0)


def test_lever_is_identified_and_removes_the_lateral_bias_in_turns() -> None:
    """A point 1.5 m ahead of the no-slip point (a car's CoG ahead of its rear axle) on a
    20 m circle: it slides outward at b w. The filter learns b and tracks the point without
    bias; the unicycle filter (no lever) lags it by a steady lateral offset."""
    rng = np.random.default_rng(4)
    b_true, r0, v, dt, n = 1.5, 20.0, 6.0, 0.05, 2400
    w = v / r0
    t = np.arange(n) * dt
    th = w * t  # body heading; the no-slip point circles with radius r0
    xr, yr = r0 * np.sin(th), r0 * (1 - np.cos(th))
    x, y = xr + b_true * np.cos(th), yr + b_true * np.sin(th)  # the tracked point
    gx, gy = x + rng.normal(0, 0.25, n), y + rng.normal(0, 0.25, n)
    gth = th + rng.normal(0, np.deg2rad(0.3), n)
    lateral = {}
    levers = {}
    for estimate in (True, False):
        f = PoseFilter(FilterConfig(estimate_lever=estimate))
        f.reset(gx[0], gy[0], gth[0])
        err = []
        for k in range(1, n):
            f.predict(v + rng.normal(0, 0.05), w + rng.normal(0, 0.02), dt)
            f.update_gps(gx[k], gy[k])
            f.update_heading(gth[k])
            dx, dy = f.z[0] - x[k], f.z[1] - y[k]
            err.append(-np.sin(th[k]) * dx + np.cos(th[k]) * dy)
        lateral[estimate] = float(np.mean(err[n // 2 :]))
        levers[estimate] = f.lever
    assert abs(levers[True] - b_true) < 0.25
    assert levers[False] == 0.0
    assert abs(lateral[True]) < 0.05
    assert abs(lateral[False]) > 4 * abs(lateral[True]) and abs(lateral[False]) > 0.1


def test_nonfinite_measurements_are_skipped_and_counted() -> None:
    f = PoseFilter()
    f.reset(0.0, 0.0, 0.0)
    assert not f.update_gps(math.nan, 1.0)
    assert not f.update_heading(math.inf)
    f.predict(math.nan, 0.1, 0.05)
    assert f.skipped == 3
    assert np.all(np.isfinite(f.z)) and np.all(np.isfinite(f.P))


def test_heading_innovation_wraps_across_pi() -> None:
    f = PoseFilter()
    f.reset(0.0, 0.0, math.pi - 0.01)
    f.update_heading(-math.pi + 0.01)  # 0.02 rad away across the cut, not 2π - 0.02
    assert abs(wrap_angle(f.z[2] - math.pi)) < 0.02


def test_reset_rejects_nonfinite_pose() -> None:
    with pytest.raises(ValueError, match="finite"):
        PoseFilter().reset(0.0, math.nan, 0.0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"sigma_v": -1.0}, "sigma_v"),
        ({"sigma_gps": 0.0}, "sigma_gps"),
        ({"initial_sigma": (1.0, 1.0)}, "initial_sigma"),
        ({"initial_lever_sigma": 0.0}, "initial_lever_sigma"),
        ({"sigma_lever_rate": -0.1}, "sigma_lever_rate"),
    ],
)
def test_config_validation(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FilterConfig(**kw)  # type: ignore[arg-type]


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-5, 5),
            st.floats(-2, 2),
            st.floats(-50, 50),
            st.floats(-50, 50),
            st.floats(-10, 10),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_covariance_stays_symmetric_positive_definite(steps: list[tuple[float, ...]]) -> None:
    f = PoseFilter()
    f.reset(0.0, 0.0, 0.0)
    for v, w, gx, gy, gth in steps:
        f.predict(v, w, 0.05)
        f.update_gps(gx, gy)
        f.update_heading(gth)
        np.testing.assert_allclose(f.P, f.P.T, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(f.P) > 0)
        assert -math.pi < f.z[2] <= math.pi


@given(st.floats(-1e3, 1e3))
def test_wrap_angle_range(a: float) -> None:
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


def test_a_fix_is_weighed_by_its_own_sigma_when_it_has_one() -> None:
    """``update_gps(x, y, sigma)``: a fix reported at 2 cm pulls the estimate almost onto
    itself, one at the configured 0.25 m only part way; a sigma that is None, NaN, zero or
    negative falls back to ``sigma_gps`` (the same update as without one)."""

    def after(sigma: float | None) -> np.ndarray:
        f = PoseFilter(FilterConfig())
        f.reset(0.0, 0.0, 0.0)
        f.update_gps(1.0, 0.0, sigma)
        return f.state.copy()

    tight, loose = after(0.02)[0], after(None)[0]
    assert 0.99 < tight <= 1.0
    assert 0.0 < loose < 0.9
    for bad in (math.nan, 0.0, -1.0, math.inf):
        np.testing.assert_array_equal(after(bad), after(None))
