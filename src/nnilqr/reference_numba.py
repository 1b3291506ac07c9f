"""A controller's path queries (one pose's projection, a window's samples) as compiled kernels.

:class:`~nnilqr.reference.Reference` answers them with scipy: its cubic splines
(``CubicSpline``, ``PchipInterpolator``) for sampling and ``brentq`` for the foot point. That
is the reference implementation, and this module's oracle; for one pose every scipy call pays
tens of microseconds of Python dispatch, and a control period makes a few hundred of them (a
projection, a window of samples): about half a millisecond, a third of a warm MPC solve.

Here the same queries run as ``numba.njit(cache=True)`` functions over the splines' own
piecewise-polynomial coefficients (the ``c`` and ``x`` arrays of scipy's ``PPoly``, packed
once per reference by :func:`pack`): nothing is fitted or interpolated anew, the kernels only
evaluate the polynomials scipy built.

- :func:`sample` mirrors ``Reference.sample`` for a 1-D array of arc lengths: interval
  ``x[i] <= s < x[i + 1]`` (the last point in the last interval) as scipy finds it, Horner's
  rule in ``s - x[i]``; closed paths wrap ``s`` by laps with the heading continued by the
  total turning per lap, open paths clamp ``s`` to ``[0, length]``.
- :func:`project` mirrors ``Reference.project`` with ``s_prev`` given: the nearest point of
  the grid's polyline within ``+-window`` of ``s_prev`` (ties within 1 mm go to the candidate
  nearest ``s_prev`` in arc length), then the root of ``g(s) = (P(s) - p) . P'(s)`` in one
  grid cell either side. Where ``g`` brackets a root the kernel runs Newton's method on ``g``
  (``g'(s) = |P'|^2 + (P - p) . P''``, exact for the cubic), kept inside the bracket by
  bisection whenever a Newton step would leave it or not shrink it enough, to
  ``|step| <= 1e-12`` m; scipy's ``brentq`` stops at ``xtol = 1e-12`` in the same bracket, so
  the two foot points agree to about that. Without a bracket (beyond an open end, deep inside
  a tight turn) the nearest of the cell's two ends and the grid point wins, as in scipy's path.

Input checks (finite pose, finite ``s_prev``, positive window, the pose within
``MAX_POSE_DISTANCE`` of the path) stay with ``Reference.project``, which raises
:class:`~nnilqr.reference.PathError` before a kernel runs.

This module imports nothing of ``nnilqr``; ``reference.py`` imports it lazily (the first
projection of a process loads the compiled kernels from Numba's on-disk cache, or compiles
them once, a few seconds, when the cache is missing).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["PackedPath", "pack", "project", "sample", "table"]

_TWO_PI = 2.0 * math.pi
_ROOT_TOL = 1e-12  # m, the foot point's tolerance (brentq's xtol in Reference._refine)
_TIE = 1e-3  # m, polyline distances this close to the nearest are ties (Reference)


class PackedPath(NamedTuple):
    """A reference's grid and spline coefficients as plain arrays for the kernels.

    ``K`` grid points, ``K - 1`` polynomial pieces:

    - ``s, x, y [K]``: the arc-length grid and the polyline through the grid points, m;
    - ``c [5, 4, K - 1]``: the cubic pieces (highest power first) of x, y, the heading with its
      trend removed (``heading = h(s) + trend s``), the curvature and the speed (PCHIP);
    - ``d [2, 3, K - 1]``: the pieces of dx/ds, dy/ds (as ``CubicSpline.derivative`` gives);
    - ``scalars [5]``: ``(length, ds, turning, trend, closed)``, closed as 1.0 / 0.0.
    """

    s: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    c: NDArray[np.float64]
    d: NDArray[np.float64]
    scalars: NDArray[np.float64]


def pack(
    s: NDArray[np.float64],
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    splines: tuple[Any, ...],
    length: float,
    ds: float,
    turning: float,
    closed: bool,
) -> PackedPath:
    """Pack a reference for the kernels.

    Args:
        s, x, y: ``[K]`` the arc-length grid and the grid points, m.
        splines: ``Reference._splines``: ``(sxy, dxy, sh, sk, sv, trend)``, scipy ``PPoly``
            objects over ``s`` (``sxy``/``dxy`` with two columns, x and y).
        length, ds, turning: the path's length and grid spacing (m) and total turning (rad).
        closed: the path is a loop.

    Returns:
        The :class:`PackedPath`.

    Raises:
        ValueError: a spline's breakpoints are not the grid ``s`` or its degree is not the
            expected one (the kernels evaluate cubic pieces over ``s`` only).
    """
    sxy, dxy, sh, sk, sv, trend = splines
    grid = np.ascontiguousarray(s, dtype=np.float64)
    for name, sp, order in (
        ("position", sxy, 4),
        ("position derivative", dxy, 3),
        ("heading", sh, 4),
        ("curvature", sk, 4),
        ("speed", sv, 4),
    ):
        if sp.c.shape[0] != order or not np.array_equal(sp.x, grid):
            raise ValueError(
                f"reference_numba.pack: the {name} spline has {sp.c.shape[0]} coefficients per "
                f"piece over {sp.x.size} breakpoints; expected {order} over the {grid.size}-point "
                "arc-length grid"
            )

    c = np.stack([sxy.c[:, :, 0], sxy.c[:, :, 1], sh.c, sk.c, sv.c])
    d = np.stack([dxy.c[:, :, 0], dxy.c[:, :, 1]])
    return PackedPath(
        s=grid,
        x=np.ascontiguousarray(x, dtype=np.float64),
        y=np.ascontiguousarray(y, dtype=np.float64),
        c=np.ascontiguousarray(c, dtype=np.float64),
        d=np.ascontiguousarray(d, dtype=np.float64),
        scalars=np.array([length, ds, turning, float(trend), 1.0 if closed else 0.0]),
    )


# ----------------------------------------------------------------------------------------------
# kernels


@numba.njit(cache=True)
def _interval(grid: NDArray[np.float64], s: float) -> int:
    """The piece ``i`` with ``grid[i] <= s < grid[i + 1]``, clipped to ``[0, K - 2]``."""
    i = np.searchsorted(grid, s, side="right") - 1
    if i < 0:
        return 0
    if i > grid.size - 2:
        return grid.size - 2
    return i


@numba.njit(cache=True)
def _poly(c: NDArray[np.float64], q: int, i: int, z: float) -> float:
    """Piece ``i`` of curve ``q`` of ``c [curves, k, pieces]`` (highest power first) at
    offset ``z``."""
    r = c[q, 0, i]
    for j in range(1, c.shape[1]):
        r = r * z + c[q, j, i]
    return r


@numba.njit(cache=True)
def _wrap_s(s: float, length: float, closed: bool) -> float:
    """``Reference.wrap_s`` of one arc length."""
    if closed:
        r = s - math.floor(s / length) * length  # np.mod: the sign of the divisor
        return r
    return min(max(s, 0.0), length)


@numba.njit(cache=True)
def _wrap_angle(a: float) -> float:
    """``reference.wrap_angle`` of one angle: into (-pi, pi]."""
    b = math.pi - a
    return math.pi - (b - math.floor(b / _TWO_PI) * _TWO_PI)


@numba.njit(cache=True, inline="always")
def _laps(s: float, scalars: NDArray[np.float64]) -> tuple[float, float]:
    """``(sw, lap)``: arc length ``s`` in the path's first lap (a closed path's laps counted in
    ``lap``; an open path's ``s`` clamped, ``lap`` 0), within ``[0, length]``."""
    length = scalars[0]
    if scalars[4] != 0.0:
        lap = math.floor(s / length)
        return min(max(s - lap * length, 0.0), length), lap
    return min(max(s, 0.0), length), 0.0


@numba.njit(cache=True, inline="always")
def _piece_into(
    c: NDArray[np.float64],
    scalars: NDArray[np.float64],
    i: int,
    z: float,
    sw: float,
    lap: float,
    out: NDArray[np.float64],
    o: int,
) -> None:
    """``out[o : o + 5] = (x, y, heading, curvature, speed)`` of piece ``i`` at offset ``z``
    into it, the heading continued by the trend at ``sw`` and the turning of ``lap`` laps."""
    for q in range(5):
        out[o + q] = _poly(c, q, i, z)
    out[o + 2] += scalars[3] * sw + scalars[2] * lap


@numba.njit(cache=True)
def _sample_into(
    grid: NDArray[np.float64],
    c: NDArray[np.float64],
    scalars: NDArray[np.float64],
    s: float,
    out: NDArray[np.float64],
) -> None:
    """``out [5] = (x, y, heading, curvature, speed)`` at arc length ``s`` (Reference.sample)."""
    sw, lap = _laps(s, scalars)
    i = _interval(grid, sw)
    _piece_into(c, scalars, i, sw - grid[i], sw, lap, out, 0)


@numba.njit(cache=True)
def _sample_kernel(
    grid: NDArray[np.float64], c: NDArray[np.float64], scalars: NDArray[np.float64], s: NDArray
) -> NDArray[np.float64]:
    out = np.empty((5, s.size))
    r = np.empty(5)
    for j in range(s.size):
        _sample_into(grid, c, scalars, s[j], r)
        for q in range(5):
            out[q, j] = r[q]
    return out


@numba.njit(cache=True)
def _table_kernel(
    grid: NDArray[np.float64], c: NDArray[np.float64], scalars: NDArray[np.float64], s: NDArray
) -> NDArray[np.float64]:
    """``[W, 6]`` rows ``(s, x, y, heading, curvature, speed)`` at the arc lengths ``s [W]``:
    :func:`_sample_into` of each, its interval found by walking at most 8 cells on from the
    last row's when the wrapped arc lengths ascend (a window's rows are a cell or two apart),
    by bisection otherwise (the same interval: the largest ``i`` with ``grid[i] <= s``,
    clipped to ``[0, K - 2]``)."""
    out = np.empty((s.size, 6))
    flat = out.reshape(-1)  # row j's samples at 6 j + 1, after its arc length
    last = grid.size - 2
    i = 0
    sw_prev = -np.inf
    for j in range(s.size):
        sw, lap = _laps(s[j], scalars)
        steps = 0
        if sw >= sw_prev:  # a few cells on from the last row's interval, else bisection
            while i < last and grid[i + 1] <= sw and steps < 8:
                i += 1
                steps += 1
        if sw < sw_prev or (steps == 8 and i < last and grid[i + 1] <= sw):
            i = _interval(grid, sw)
        sw_prev = sw
        flat[6 * j] = s[j]
        _piece_into(c, scalars, i, sw - grid[i], sw, lap, flat, 6 * j + 1)
    return out


@numba.njit(cache=True)
def _foot_terms(
    grid: NDArray[np.float64],
    c: NDArray[np.float64],
    d: NDArray[np.float64],
    scalars: NDArray[np.float64],
    s: float,
    px: float,
    py: float,
) -> tuple[float, float, float]:
    """``(g(s), g'(s), |P(s) - p|^2)`` with ``g = (P - p) . P'`` at the wrapped ``s``."""
    sw = _wrap_s(s, scalars[0], scalars[4] != 0.0)
    i = _interval(grid, sw)
    z = sw - grid[i]
    ex, ey = _poly(c, 0, i, z) - px, _poly(c, 1, i, z) - py
    tx, ty = _poly(d, 0, i, z), _poly(d, 1, i, z)
    ax = 2.0 * d[0, 0, i] * z + d[0, 1, i]  # P'' from the derivative's own pieces
    ay = 2.0 * d[1, 0, i] * z + d[1, 1, i]
    return ex * tx + ey * ty, tx * tx + ty * ty + ex * ax + ey * ay, ex * ex + ey * ey


@numba.njit(cache=True)
def _window_index(
    grid_x: NDArray[np.float64],
    grid_y: NDArray[np.float64],
    scalars: NDArray[np.float64],
    px: float,
    py: float,
    s_prev: float,
    window: float,
) -> float:
    """``Reference._window_index``: the polyline's nearest point within +-window of s_prev."""
    ds, closed = scalars[1], scalars[4] != 0.0
    n = grid_x.size - 1
    w = max(math.ceil(window / ds), 1)
    if closed:
        w = min(w, n // 2)
    c = math.floor(s_prev / ds)
    cnt = 2 * w + 1
    dist = np.empty(cnt)
    scand = np.empty(cnt)
    dmin = math.inf
    for j in range(cnt):
        k = c - w + j
        if closed:
            i0 = k % n  # Python's modulo: non-negative for n > 0
        else:
            i0 = min(max(k, 0), n - 1)
        x0, y0 = grid_x[i0], grid_y[i0]
        ex, ey = grid_x[i0 + 1] - x0, grid_y[i0 + 1] - y0
        t = ((px - x0) * ex + (py - y0) * ey) / (ex * ex + ey * ey)
        t = min(max(t, 0.0), 1.0)
        d = math.hypot(px - x0 - t * ex, py - y0 - t * ey)
        dist[j] = d
        scand[j] = ((k if closed else i0) + t) * ds
        if d < dmin:
            dmin = d
    best, gap = 0.0, math.inf
    for j in range(cnt):
        if dist[j] <= dmin + _TIE:
            g = abs(scand[j] - s_prev)
            if g < gap:
                best, gap = scand[j], g
    return best


@numba.njit(cache=True)
def _project_kernel(
    grid: NDArray[np.float64],
    grid_x: NDArray[np.float64],
    grid_y: NDArray[np.float64],
    c: NDArray[np.float64],
    d: NDArray[np.float64],
    scalars: NDArray[np.float64],
    px: float,
    py: float,
    ph: float,
    s_prev: float,
    window: float,
) -> NDArray[np.float64]:
    length, ds, closed = scalars[0], scalars[1], scalars[4] != 0.0
    s0 = _window_index(grid_x, grid_y, scalars, px, py, s_prev, window)
    a, b = s0 - ds, s0 + ds
    if not closed:
        a, b = min(max(a, 0.0), length), min(max(b, 0.0), length)
    ga, _, da = _foot_terms(grid, c, d, scalars, a, px, py)
    gb, _, db = _foot_terms(grid, c, d, scalars, b, px, py)
    if ga <= 0.0 and gb >= 0.0 and b > a:
        lo, hi = a, b  # g(lo) <= 0 <= g(hi)
        if ga == 0.0:
            s, hi = a, a
        elif gb == 0.0:
            s, lo = b, b
        else:
            s = s0 if a < s0 < b else 0.5 * (a + b)
        step_prev = hi - lo
        for _ in range(200):
            if hi - lo <= _ROOT_TOL:
                break
            g, dg, _ = _foot_terms(grid, c, d, scalars, s, px, py)
            if g == 0.0:
                break
            if g < 0.0:
                lo = s
            else:
                hi = s
            newton = dg > 0.0
            if newton:
                t = s - g / dg
                newton = lo < t < hi and abs(g / dg) <= 0.5 * step_prev
            if newton:
                step_prev = abs(t - s)
                s = t
                if step_prev <= _ROOT_TOL:
                    break
            else:
                step_prev = 0.5 * (hi - lo)
                s = 0.5 * (lo + hi)
    else:  # no bracket: the nearest of the cell's ends and the grid point
        _, _, d0 = _foot_terms(grid, c, d, scalars, s0, px, py)
        s = a
        best = da
        if d0 < best:
            s, best = s0, d0
        if db < best:
            s = b
    r = np.empty(5)
    _sample_into(grid, c, scalars, s, r)
    out = np.empty(8)
    out[0] = s
    out[1] = -(px - r[0]) * math.sin(r[2]) + (py - r[1]) * math.cos(r[2])
    out[2] = _wrap_angle(ph - r[2])
    out[3] = r[4]
    out[4] = r[3]
    out[5] = r[0]
    out[6] = r[1]
    out[7] = r[2]
    return out


# ----------------------------------------------------------------------------------------------
# entries


def sample(path: PackedPath, s: NDArray[np.float64]) -> NDArray[np.float64]:
    """The reference at finite arc lengths ``s [W]`` (m) -> ``[5, W]`` rows ``(x, y,
    heading, curvature, speed)`` (m, m, rad, 1/m, m/s), as ``Reference.sample``."""
    s = np.ascontiguousarray(s, dtype=np.float64)
    return _sample_kernel(path.s, path.c, path.scalars, s)


def table(path: PackedPath, s: NDArray[np.float64]) -> NDArray[np.float64]:
    """The reference at finite arc lengths ``s [W]`` (m) as one table ``[W, 6]`` of columns
    ``(s, x, y, heading, curvature, speed)``: the rows of :func:`sample`, bit for bit, with
    ``s`` as given (``Reference.sample_table``)."""
    s = np.ascontiguousarray(s, dtype=np.float64)
    return _table_kernel(path.s, path.c, path.scalars, s)


def project(
    path: PackedPath, px: float, py: float, ph: float, s_prev: float, window: float
) -> NDArray[np.float64]:
    """One pose (m, m, rad), projected near ``s_prev`` (m, +-``window`` m) -> ``[8]``: ``(s,
    cross_track, heading_error, speed, curvature, x_ref, y_ref, heading_ref)``, the fields of
    ``reference.Projection`` in order. Inputs are checked by the caller (module docstring)."""
    return _project_kernel(
        path.s, path.x, path.y, path.c, path.d, path.scalars,
        float(px), float(py), float(ph), float(s_prev), float(window),
    )  # fmt: skip
