"""The compiled path queries (reference_numba) against scipy's (Reference, the oracle)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nnilqr import reference_numba
from nnilqr.reference import PathError, Projection, Reference


def _paths() -> dict[str, Reference]:
    t = np.linspace(0.0, 2 * np.pi, 400, endpoint=False)
    eight = Reference.from_xy(
        30 * np.sin(t), 30 * np.sin(t) * np.cos(t), 6 + np.cos(t), closed=True
    )
    tc = np.linspace(0.0, 2 * np.pi, 126, endpoint=False)
    clockwise = Reference.from_xy(20 * np.cos(tc), -20 * np.sin(tc), np.full(126, 5.0), closed=True)
    u = np.linspace(0.0, 60.0, 121)
    snake = Reference.from_xy(u, 4 * np.sin(u / 5), 2 + u / 30)  # open, speed rising
    rng = np.random.default_rng(3)
    noisy = Reference.from_xy(
        u + rng.normal(0, 0.05, u.size), 0.02 * (u - 30) ** 2, np.full(u.size, 3.0), gps_sigma=0.05
    )
    return {"eight": eight, "clockwise": clockwise, "snake": snake, "noisy": noisy}


PATHS = _paths()


def _oracle(ref: Reference, px: float, py: float, ph: float, s_prev: float, w: float) -> Projection:
    p = ref.project_many([px], [py], [ph], s0=s_prev, window=w)  # scipy: the reference
    return Projection(*(float(f[0]) for f in p))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(sorted(PATHS)),
    frac=st.floats(-0.2, 2.3),
    offset=st.floats(-6.0, 6.0),
    along=st.floats(-3.0, 3.0),
    dh=st.floats(-3.5, 3.5),
    lag=st.floats(-4.0, 4.0),
    window=st.floats(0.2, 15.0),
)
def test_projection_equals_scipy(name, frac, offset, along, dh, lag, window) -> None:
    """Any pose near (or far beyond the ends of) open and closed paths, any s_prev and window:
    the compiled projection's fields equal scipy's to the foot point's tolerance."""
    ref = PATHS[name]
    s = frac * ref.length
    r = ref._sample_scipy(np.array(s))
    h = float(r.heading)
    px = float(r.x) - math.sin(h) * offset + math.cos(h) * along
    py = float(r.y) + math.cos(h) * offset + math.sin(h) * along
    s_prev = s + lag
    got = ref.project(px, py, h + dh, s_prev=s_prev, window=window)
    want = _oracle(ref, px, py, h + dh, s_prev, window)
    assert all(isinstance(v, float) for v in got)
    for field in Projection._fields:
        a, b = getattr(got, field), getattr(want, field)
        if field == "heading_error":  # wrapped: compare on the circle
            a, b = 0.0, math.remainder(a - b, 2 * math.pi)
        assert a == pytest.approx(b, abs=1e-8), (field, a, b)


@settings(max_examples=100, deadline=None)
@given(
    name=st.sampled_from(sorted(PATHS)),
    s=st.lists(st.floats(-100.0, 400.0), min_size=1, max_size=70),
)
def test_sample_equals_scipy(name, s) -> None:
    """1-D and scalar arc lengths, inside, beyond the ends and laps on: the same values."""
    ref = PATHS[name]
    s = np.array(s)
    got, want = ref.sample(s), ref._sample_scipy(s)
    for a, b in zip(got, want, strict=True):
        assert a.shape == s.shape
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-10)
    one, ref_one = ref.sample(float(s[0])), ref._sample_scipy(np.array(float(s[0])))
    for a, b in zip(one, ref_one, strict=True):
        assert np.ndim(a) == 0
        assert float(a) == pytest.approx(float(b), rel=1e-12, abs=1e-10)


@settings(max_examples=50, deadline=None)
@given(name=st.sampled_from(sorted(PATHS)), s=st.lists(st.floats(-100.0, 400.0), max_size=70))
def test_the_sample_table_holds_s_and_the_samples(name, s) -> None:
    """``sample_table``: the arc lengths as given (unwrapped), then the samples, column by
    column; bad shapes and non-finite arc lengths raise naming them."""
    ref = PATHS[name]
    s = np.array(s, dtype=np.float64)
    table = ref.sample_table(s)
    assert table.shape == (s.shape[0], 6)
    np.testing.assert_array_equal(table[:, 0], s)
    for c, column in enumerate(ref.sample(s) if s.size else [np.empty(0)] * 5, start=1):
        np.testing.assert_array_equal(table[:, c], column)
    with pytest.raises(PathError, match="one-dimensional"):
        ref.sample_table(np.zeros((2, 2)))
    with pytest.raises(PathError, match=r"s\[1\] = nan"):
        ref.sample_table(np.array([0.0, np.nan]))


@settings(max_examples=80, deadline=None)
@given(
    name=st.sampled_from(sorted(PATHS)),
    s0=st.floats(-20.0, 400.0),
    gaps=st.lists(
        st.one_of(st.floats(0.0, 0.2), st.floats(0.2, 30.0), st.floats(-5.0, 0.0)), max_size=90
    ),
)
def test_a_window_table_is_the_samples_bit_for_bit(name, s0, gaps) -> None:
    """A window's rows ascend a cell or two apart (the table walks on from the last row's
    interval): every row is exactly ``sample``'s, also across a closed path's seam, past an
    open path's ends, after jumps of many cells and where the arc lengths fall back."""
    ref = PATHS[name]
    s = s0 + np.concatenate([[0.0], np.cumsum(gaps)])
    table = ref.sample_table(s)
    np.testing.assert_array_equal(table[:, 0], s)
    for c, column in enumerate(ref.sample(s), start=1):
        np.testing.assert_array_equal(table[:, c], column)


def test_samples_at_grid_points_are_the_tables() -> None:
    """At the grid's own arc lengths the splines give the tables back (exact interpolation)."""
    for ref in PATHS.values():
        r = ref.sample(ref.s)
        np.testing.assert_allclose(r.x, ref.x, atol=1e-9)
        np.testing.assert_allclose(r.y, ref.y, atol=1e-9)
        np.testing.assert_allclose(r.heading, ref.heading, atol=1e-9)
        np.testing.assert_allclose(r.speed, ref.speed, atol=1e-9)


def test_projection_keeps_its_branch_at_the_crossing() -> None:
    """At the figure eight's crossing the branch nearest s_prev wins, as in scipy's path."""
    ref = PATHS["eight"]
    for s_prev in (0.0, ref.length / 2, ref.length):
        got = ref.project(0.05, 0.02, 0.7, s_prev=s_prev, window=5.0)
        want = _oracle(ref, 0.05, 0.02, 0.7, s_prev, 5.0)
        assert got.s == pytest.approx(want.s, abs=1e-9)
        assert abs(got.s - s_prev) < 2.0


def test_points_on_the_path_project_onto_themselves() -> None:
    """Foot point of a point on the path: its own arc length, zero cross-track."""
    ref = PATHS["snake"]
    for s in np.linspace(0.5, ref.length - 0.5, 37):
        r = ref.sample(s)
        p = ref.project(float(r.x), float(r.y), float(r.heading), s_prev=s + 0.3, window=2.0)
        assert p.s == pytest.approx(s, abs=1e-9)
        assert abs(p.cross_track) < 1e-9
        assert abs(p.heading_error) < 1e-9


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((math.nan, 0.0, 0.0, 1.0, 3.0), "x = nan"),
        ((0.0, math.inf, 0.0, 1.0, 3.0), "y = inf"),
        ((0.0, 0.0, math.nan, 1.0, 3.0), "heading = nan"),
        ((0.0, 0.0, 0.0, math.nan, 3.0), "s_prev must be finite"),
        ((0.0, 0.0, 0.0, 1.0, 0.0), "window must be finite and > 0"),
        ((3e8, 0.0, 0.0, 1.0, 3.0), "outside the path's extent"),
    ],
)
def test_bad_projection_input_is_a_clear_error(args, match) -> None:
    x, y, h, s_prev, w = args
    with pytest.raises(PathError, match=match):
        PATHS["snake"].project(x, y, h, s_prev=s_prev, window=w)


def test_pack_rejects_splines_off_the_grid() -> None:
    ref = PATHS["snake"]
    sxy, dxy, _, sk, sv, trend = ref._splines
    with pytest.raises(ValueError, match="the heading spline"):
        reference_numba.pack(
            ref.s, ref.x, ref.y, (sxy, dxy, dxy, sk, sv, trend), ref.length, ref.ds, 0.0, False
        )
