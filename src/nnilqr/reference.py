"""Reference paths: spline fit of recorded poses, arc-length tables, projection, local frames.

A :class:`Reference` is built from M ordered positions with speeds (a human-driven GPS log, a
waypoint file, a track from the library) and turned into arrays over arc length ``s`` that a
controller can slice: position ``x, y`` [m], heading [rad, unwrapped, continuous over laps],
signed curvature [1/m, counter-clockwise positive] and the reference speed [m/s, >= 0].

Pipeline (``Reference.from_xy``; ``from_utm`` and ``from_latlon`` first map to a local frame):

1. Validation. Arrays of equal length, finite (the error names the array and the first bad
   index), speeds >= 0 (``FitOptions.negative_speed_tol`` tolerates, clips and counts tiny
   negative readings such as -0.01 m/s odometry noise at stand-still), a non-zero extent.
2. Cleaning. Consecutive repeated fixes are merged into one (a GPS at 5 Hz logged at 30 Hz
   repeats each fix ~6 times): the position is kept once, the speed is the mean of the run.
   For a closed path a final fix equal to the first is dropped. At least 4 distinct fixes must
   remain. Everything removed is counted in :class:`CleaningReport` (``Reference.report``).
3. Geometry. A parametric cubic B-spline through the fixes (``scipy.interpolate.splprep``,
   FITPACK, periodic for closed paths). Without ``gps_sigma`` it interpolates (chord-length
   parameter). With ``gps_sigma = sigma`` (per-axis standard deviation of white position
   noise, metres) it smooths in two passes:

   * pass 1, chord-length parameter: both coordinates of every fix carry residuals, so the
     smoothing bound is ``s = sigma**2 * (n + 2 sqrt(2 n))`` with ``n = 2 M`` scalar residuals
     (the expected chi-square sum plus two standard deviations; with weights 1/sigma this is
     FITPACK's recommended ``m + sqrt(2 m)`` band, taken at its safe end). Note that this is
     ``M * sigma_h**2`` (plus the margin) with ``sigma_h**2 = 2 sigma**2`` the horizontal
     mean-square error;
   * pass 2, foot-point parameter: each fix is re-parametrised by the arc length of its
     orthogonal foot point on the pass-1 curve (searched only near its previous parameter, so
     laps and self-crossings are not confused). Along-track noise is then absorbed by the
     parameter and only the cross-track residual remains: ``n = M``.

   Chord-length parameters of noisy, densely spaced fixes are themselves noisy (the chord
   between two fixes 0.1 m apart with 0.25 m noise is mostly noise), which makes pass 1 chase
   noise in curvature; pass 2 removes that. Measured on a R = 20 m circle, sigma = 0.25 m,
   seeds 0-9 (worst seed; interpolating the same fixes gives curvature errors of 10^3 %):

   ========  =====  ============  ============  ============  ================
   spacing   pass   length err    kappa RMS     kappa max     radial RMS err
   ========  =====  ============  ============  ============  ================
   0.1 m     2      0.07 %        6 %           18 %          0.07 m
   0.1 m     1      0.09 %        84 %          494 %         0.05 m
   0.5 m     2      0.21 %        7 %           26 %          0.13 m
   0.5 m     1      0.18 %        17 %          54 %          0.13 m
   1.0 m     2      0.20 %        10 %          27 %          0.16 m
   ========  =====  ============  ============  ============  ================

   The margin in ``s`` buys robust curvature at the price of a slight inward shrinkage in
   turns (the radial error above, ~0.1 m for sigma = 0.25 m).
4. Arc length. The curve's speed ``|dP/du|`` is integrated on a dense parameter grid
   (``scipy.integrate.cumulative_trapezoid``, 4 nodes per output cell), inverted, and the curve
   is evaluated on a uniform arc-length grid of spacing ~``FitOptions.resolution``; heading and
   curvature come from the B-spline's exact first and second derivatives there. Cubic splines
   over that grid (``scipy.interpolate.CubicSpline``, periodic for closed paths) serve
   :meth:`Reference.sample`.
5. Speed. ``s_i -> v_i`` is smoothed with ``splrep`` (FITPACK; weights 1/speed_sigma, bound
   ``n + 2 sqrt(2 n)``, periodic for closed paths), evaluated on the grid and clipped at 0
   (clipped grid points are counted).

Closed paths wrap ``s`` modulo the length (heading gains the total turning per lap); open paths
clamp ``s`` to ``[0, length]``: the reference stops at its ends.

Speed cap (:func:`cap_speed`, :meth:`Reference.with_speed_cap`): a recorded speed may be more
than the vehicle can turn at (a skid-steer robot driven at 3.2 m/s round a 2.5 m radius needs
1.25 rad/s). The cap ``min(sqrt(a_lat / |kappa|), omega / |kappa|)``, with the curvature
averaged over the vehicle's length, ramped by a forward (acceleration) and a backward
(deceleration) pass so that the vehicle brakes before the bend, bounds the recorded speed.

Projection (:meth:`Reference.project`, :meth:`Reference.project_many`): the nearest point of
the grid's polyline (globally via a KD-tree, or within +-window of ``s_prev``), then the root
of ``(P(s) - p) . P'(s)`` within one grid cell (``scipy.optimize.brentq`` for a few poses,
``scipy.optimize.elementwise.find_root`` vectorised for many). Where two branches are within
1 mm of equally near (a crossing, a cusp that retraces itself) the one nearest ``s_prev`` in arc
length wins. The cross-track error is the offset along the path's left normal at the foot
point (beyond an open path's end: along the end's normal).

Geodesy (pyproj). ``from_latlon`` maps WGS84 fixes to a local transverse-Mercator frame centred
at the first fix (``+proj=tmerc +lat_0 +lon_0 +k=1 +ellps=WGS84``: x east, y north, scale 1 at
the origin, so distances are ground distances to ~1e-8 within a few km). ``from_utm`` needs the
zone (or EPSG code) explicitly: the TAMU logs sit on the UTM 14/15 boundary at -96 deg, and the
same numbers in the wrong zone are a point ~600 km away. UTM grid distances are scaled by up to
1e-3 and grid north is rotated (meridian convergence, ~1.4 deg at RELLIS), so UTM input is
re-projected to the local frame rather than shifted. The frame is kept (``Reference.frame``) so
results can be mapped back (:meth:`Reference.to_latlon`). Heights are ignored (the ellipsoid at
h = 0; a 100 m height changes distances by 1.6e-5).

This module is a foundation: it imports nothing from nnilqr.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
import pyproj
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import BSpline, CubicSpline, PchipInterpolator, splprep, splrep
from scipy.ndimage import gaussian_filter1d, uniform_filter1d
from scipy.optimize import brentq, elementwise
from scipy.spatial import cKDTree

__all__ = [
    "CleanOptions",
    "CleanedPath",
    "CleaningReport",
    "FitOptions",
    "LocalFrame",
    "PathError",
    "PathReport",
    "PathSegment",
    "Projection",
    "RefSample",
    "Reference",
    "ReferenceTable",
    "SelfCrossing",
    "SpeedCap",
    "cap_speed",
    "clean_path",
    "progress_window",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi
_MIN_POINTS = 4
_MAX_GRID = 2_000_000
#: a pose farther than this from the path's bounding box cannot be a vehicle on it (2.5x the
#: Earth's circumference): a frame or unit mix-up, reported instead of projected
MAX_POSE_DISTANCE = 1e8


class PathError(ValueError):
    """Bad input to a reference: the message names the array or parameter and where."""


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to (-pi, pi]; shape preserved (a float in, a float out)."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), _TWO_PI)
    return float(w) if np.ndim(w) == 0 else w


def _chi2_bound(n: int) -> float:
    """Smoothing bound for n weighted residuals of unit variance: mean plus two std devs."""
    return float(n + 2.0 * math.sqrt(2.0 * n))


@dataclass(frozen=True)
class FitOptions:
    """How recorded poses become a reference (see the module docstring for the rules).

    Attributes:
        gps_sigma: per-axis standard deviation of white position noise [m]; None or 0 means
            the fixes are exact and the spline interpolates them. Default None. Only the white
            part can be smoothed away: a slowly varying offset (the VN-300's Gauss-Markov
            error, sigma ~0.2-0.3 m over tens of seconds) looks like path and stays in it, so
            pass the white part here (a few cm for that receiver).
        speed_sigma: standard deviation of the speed readings [m/s] used to smooth s -> v;
            0 interpolates. Default 0.05 (the VN-300's quoted speed accuracy, an estimate).
        resolution: target spacing of the internal arc-length grid [m]. Default 0.05; it is
            coarsened automatically so that the grid has at most 2e6 points.
        negative_speed_tol: negative speeds down to -tol [m/s] are clipped to 0 and counted;
            below -tol they are an error. Default 0 (any negative speed is an error).
        reparametrize: with gps_sigma, refit on foot-point arc lengths (pass 2). Default True.
        search_margin: half-width of the foot-point search in pass 2, in units of
            (gps_sigma + median fix spacing) [-]. Default 6.
    """

    gps_sigma: float | None = None
    speed_sigma: float = 0.05
    resolution: float = 0.05
    negative_speed_tol: float = 0.0
    reparametrize: bool = True
    search_margin: float = 6.0

    def __post_init__(self) -> None:
        if self.gps_sigma is not None and not (
            math.isfinite(self.gps_sigma) and self.gps_sigma >= 0
        ):
            raise PathError(f"gps_sigma must be finite and >= 0 m, got {self.gps_sigma!r}")
        if not (math.isfinite(self.speed_sigma) and self.speed_sigma >= 0):
            raise PathError(f"speed_sigma must be finite and >= 0 m/s, got {self.speed_sigma!r}")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise PathError(f"resolution must be finite and > 0 m, got {self.resolution!r}")
        if not (math.isfinite(self.negative_speed_tol) and self.negative_speed_tol >= 0):
            raise PathError(
                f"negative_speed_tol must be finite and >= 0 m/s, got {self.negative_speed_tol!r}"
            )
        if not (math.isfinite(self.search_margin) and self.search_margin > 0):
            raise PathError(f"search_margin must be finite and > 0, got {self.search_margin!r}")


@dataclass(frozen=True, eq=False)
class CleaningReport:
    """What the fit removed, changed and measured. ``summary()`` gives one readable line.

    Attributes:
        n_input: rows given.
        n_duplicates: consecutive repeated fixes merged away (their speeds averaged in).
        duplicate_rows: [n_duplicates] input row indices that were merged away.
        closing_duplicate: a closed path's last fix equal to its first was dropped.
        n_negative_speeds_clipped: speeds in [-negative_speed_tol, 0) set to 0.
        n_used: distinct fixes the spline was fitted to.
        gps_sigma: the position noise assumed [m] (None: interpolation).
        smoothing: FITPACK bound ``s`` of the final position fit (weighted units; 0: interp).
        reparametrized: pass 2 (foot-point parameters) was run.
        residual_rms: RMS orthogonal distance of the used fixes from the fitted curve [m].
        residual_max: largest such distance [m]; residual_max_row: its input row.
        n_speed_grid_clipped: grid points where the smoothed speed left the range of the
            (merged, clipped) speed data and was clipped to it (so it is >= 0).
        heading_rms_deviation: RMS of wrap(given heading - path heading) at the fixes [rad]
            (None when no heading was given; near pi: the vehicle drove the path in reverse or
            its heading is flipped).
        heading_median_deviation: median of wrap(given heading - path heading) [rad]: a
            constant offset (a heading in another frame) shows here.
        reversal_rows: input rows where the recorded fixes turn back on themselves (the angle
            between consecutive chords exceeds 120 deg): a reversal or a jump of the fix. Kept
            in the fit (they make cusps); meaningful only where fixes are spaced well beyond
            their noise.
        length: arc length of the fitted path [m].
    """

    n_input: int
    n_duplicates: int
    duplicate_rows: np.ndarray
    closing_duplicate: bool
    n_negative_speeds_clipped: int
    n_used: int
    gps_sigma: float | None
    smoothing: float
    reparametrized: bool
    residual_rms: float
    residual_max: float
    residual_max_row: int
    n_speed_grid_clipped: int
    heading_rms_deviation: float | None
    heading_median_deviation: float | None
    reversal_rows: np.ndarray
    length: float

    def summary(self) -> str:
        """One line: rows in, removed, used, residuals and length."""
        parts = [
            f"{self.n_input} rows",
            f"{self.n_duplicates} repeated fixes merged",
        ]
        if self.closing_duplicate:
            parts.append("closing fix dropped")
        if self.n_negative_speeds_clipped:
            parts.append(f"{self.n_negative_speeds_clipped} negative speeds clipped to 0")
        parts.append(f"{self.n_used} fixes fitted")
        fit = "interpolated" if not self.smoothing else f"smoothed (sigma={self.gps_sigma} m)"
        parts.append(
            f"{fit}, residual rms {self.residual_rms:.3f} m, max {self.residual_max:.3f} m "
            f"(row {self.residual_max_row})"
        )
        if self.n_speed_grid_clipped:
            parts.append(f"{self.n_speed_grid_clipped} grid speeds clipped to the data range")
        if self.reversal_rows.size:
            rows = ", ".join(str(r) for r in self.reversal_rows[:5])
            more = ", ..." if self.reversal_rows.size > 5 else ""
            parts.append(f"{self.reversal_rows.size} reversals (rows {rows}{more})")
        if self.heading_rms_deviation is not None:
            parts.append(
                f"heading deviation rms {self.heading_rms_deviation:.3f} rad, "
                f"median {self.heading_median_deviation:+.4f} rad"
            )
        parts.append(f"length {self.length:.2f} m")
        return "; ".join(parts)


@dataclass(frozen=True)
class LocalFrame:
    """Local transverse-Mercator frame (x east, y north, metres) centred at (lat0, lon0).

    Attributes:
        lat0: latitude of the origin [deg], in [-90, 90].
        lon0: longitude of the origin [deg], in [-180, 180].
    """

    lat0: float
    lon0: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat0) and -90.0 <= self.lat0 <= 90.0):
            raise PathError(f"LocalFrame.lat0 must be in [-90, 90] deg, got {self.lat0!r}")
        if not (math.isfinite(self.lon0) and -180.0 <= self.lon0 <= 180.0):
            raise PathError(f"LocalFrame.lon0 must be in [-180, 180] deg, got {self.lon0!r}")

    @property
    def proj(self) -> str:
        """The PROJ string of the frame."""
        return (
            f"+proj=tmerc +lat_0={self.lat0!r} +lon_0={self.lon0!r} +k=1 +x_0=0 +y_0=0 "
            "+ellps=WGS84 +units=m +no_defs"
        )

    @cached_property
    def _forward(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs("EPSG:4326", self.proj, always_xy=True)

    @cached_property
    def _inverse(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(self.proj, "EPSG:4326", always_xy=True)

    def to_local(self, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 latitude, longitude [deg], shape [N] -> local x (east), y (north) [m], [N]."""
        x, y = self._forward.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.asarray(x, float), np.asarray(y, float)

    def to_latlon(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local x, y [m], shape [N] -> WGS84 latitude, longitude [deg], [N]."""
        lon, lat = self._inverse.transform(np.asarray(x, float), np.asarray(y, float))
        return np.asarray(lat, float), np.asarray(lon, float)


class RefSample(NamedTuple):
    """Reference quantities at arc lengths s, each array shaped like s."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    speed: np.ndarray


class ReferenceTable(NamedTuple):
    """Uniform arc-length table for a controller (plain numpy arrays, fixed grid).

    ``s, x, y, heading, curvature, speed`` are [K]. Open paths: K points from 0 to length
    inclusive. Closed paths: K points in [0, length), index k + K is k one lap on (heading +
    ``turning``). ``ds = length / (K - 1)`` (open) or ``length / K`` (closed).
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    speed: np.ndarray
    ds: float
    length: float
    closed: bool
    turning: float


class Projection(NamedTuple):
    """A pose projected onto the path (floats for one pose, arrays [N] for many).

    s: arc length of the foot point [m] (closed paths: in [0, length) without s_prev,
    continuous across laps near s_prev with it). cross_track: signed distance, left of the
    path positive [m]. heading_error: wrap(heading - heading_ref) in (-pi, pi]. speed,
    curvature, x_ref, y_ref, heading_ref: the reference at s.
    """

    s: np.ndarray | float
    cross_track: np.ndarray | float
    heading_error: np.ndarray | float
    speed: np.ndarray | float
    curvature: np.ndarray | float
    x_ref: np.ndarray | float
    y_ref: np.ndarray | float
    heading_ref: np.ndarray | float


# ----------------------------------------------------------------------------------------------
# input checks


def _finite_arc_lengths(s: Any, where: str) -> np.ndarray:
    """``s`` as a float array; PathError naming ``where`` and the first non-finite entry."""
    s = np.asarray(s, dtype=np.float64)
    if not np.isfinite(s).all():
        i = int(np.flatnonzero(~np.isfinite(s.ravel()))[0])
        raise PathError(f"{where}: s[{i}] = {float(s.ravel()[i])} is not finite")
    return s


def _compiled() -> Any:
    """:mod:`nnilqr.reference_numba`, imported on first use (Numba loads only when needed)."""
    global _COMPILED
    if _COMPILED is None:
        from nnilqr import reference_numba

        _COMPILED = reference_numba
    return _COMPILED


_COMPILED: Any = None


def _as_1d(name: str, a: object) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 1:
        raise PathError(f"{name} must be a 1-D array, got shape {arr.shape}")
    return arr


def _check_finite(name: str, a: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        i = int(bad[0])
        raise PathError(
            f"{name}[{i}] = {float(a[i])} is not finite ({bad.size} non-finite value(s) in {name}, "
            f"first at index {i})"
        )


def _check_inputs(arrays: dict[str, np.ndarray]) -> int:
    lengths = {k: v.shape[0] for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        desc = ", ".join(f"{k}: {n}" for k, n in lengths.items())
        raise PathError(f"arrays must have the same length ({desc})")
    for k, v in arrays.items():
        _check_finite(k, v)
    return next(iter(lengths.values()))


# ----------------------------------------------------------------------------------------------
# recorded paths: cleaning, cusps, self-crossings


@dataclass(frozen=True)
class CleanOptions:
    """How :func:`clean_path` reads a recorded path (each default with its reason).

    Attributes:
        stationary_speed: |v| below this [m/s] is barely moving: such rows carry no direction
            and consecutive ones within ``jitter_radius`` are one stop. Default 0.3 (a Warthog
            or GEM creeping slower than that is standing still or turning on the spot).
        jitter_radius: radius [m] of a stop: consecutive slow rows within it of the stop's
            first row are merged into one point at their centroid. Default 2.0 (a GNSS
            antenna a metre off the axle of a robot spinning on the spot, plus the receiver's
            wander).
        duplicate_distance: consecutive points closer than this [m] are one; the later ones
            are dropped and their speeds averaged into the first. Default 0.01.
        cusp_angle: a turn between consecutive chords above this [rad] is a cusp (the path
            turns back on itself). Default 150 deg (sharp corners of 120-150 deg, driven at
            walking pace, are kept as corners).
        crossing_distance: two stretches of path closer than this [m], at least
            ``crossing_gap`` apart along the path, are a self-crossing. Default 2.0.
        crossing_gap: arc-length separation [m] below which near points are neighbours, not a
            crossing; None: ``4 * crossing_distance``. Default None.
        reversals: ``"split"`` (default): cusps split the path into segments with a
            direction; ``"error"``: a cusp raises :class:`PathError` naming its arc length.
        pivot_length: a turn of more than ``cusp_angle`` within this arc length [m] is a
            cusp too (a pivot: the vehicle turned nearly on the spot while creeping, the turn
            spread over several chords, so no single chord pair shows it). Default 2.0 (a
            stop's ``jitter_radius``); 0 turns the rule off.
        smoothing_length: standard deviation [m] over arc length of a Gaussian low-pass of
            each segment's positions (:meth:`CleanedPath.segment`; ``scipy.ndimage`` on a
            uniform resampling): wiggles shorter than about this, which a vehicle of that
            size cannot follow, are removed; a turn of radius R moves inward by about
            ``smoothing_length**2 / (2 R)``. Default 0 (off): the caller knows the vehicle
            (``tracks.load_reference`` passes its length scale). The largest shift is in the
            report.
    """

    stationary_speed: float = 0.3
    jitter_radius: float = 2.0
    duplicate_distance: float = 0.01
    cusp_angle: float = math.radians(150.0)
    crossing_distance: float = 2.0
    crossing_gap: float | None = None
    reversals: str = "split"
    pivot_length: float = 2.0
    smoothing_length: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "stationary_speed",
            "jitter_radius",
            "duplicate_distance",
            "pivot_length",
            "smoothing_length",
        ):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise PathError(f"CleanOptions.{name} must be finite and >= 0, got {val!r}")
        if not (math.isfinite(self.cusp_angle) and 0 < self.cusp_angle <= math.pi):
            raise PathError(
                f"CleanOptions.cusp_angle must be in (0, pi] rad, got {self.cusp_angle!r}"
            )
        if not (math.isfinite(self.crossing_distance) and self.crossing_distance > 0):
            raise PathError(
                f"CleanOptions.crossing_distance must be finite and > 0 m, got "
                f"{self.crossing_distance!r}"
            )
        if self.crossing_gap is not None and not (
            math.isfinite(self.crossing_gap) and self.crossing_gap > 0
        ):
            raise PathError(f"CleanOptions.crossing_gap must be > 0 m, got {self.crossing_gap!r}")
        if self.reversals not in ("split", "error"):
            raise PathError(
                f"CleanOptions.reversals must be 'split' or 'error', got {self.reversals!r}"
            )

    @property
    def gap(self) -> float:
        """The arc-length separation [m] that makes near points a crossing."""
        return 4.0 * self.crossing_distance if self.crossing_gap is None else self.crossing_gap


@dataclass(frozen=True)
class PathSegment:
    """A stretch of a cleaned path driven in one direction, between cusps.

    Attributes:
        start, stop: indices into the cleaned arrays, ``start`` inclusive, ``stop`` exclusive
            (neighbouring segments share their cusp point).
        first_row, last_row: input rows of its first and last points.
        direction: +1 driven forward along the point order, -1 backward (negative speeds).
        s_start, s_end: chord arc length [m] of its ends along the cleaned path.
    """

    start: int
    stop: int
    first_row: int
    last_row: int
    direction: int
    s_start: float
    s_end: float

    @property
    def length(self) -> float:
        """Chord length of the segment [m]."""
        return self.s_end - self.s_start


@dataclass(frozen=True)
class SelfCrossing:
    """Two stretches of a path closer than ``CleanOptions.crossing_distance``.

    Attributes:
        s_a, s_b: chord arc lengths [m] of the closest pair of points, s_a < s_b.
        row_a, row_b: the input rows nearest to them.
        distance: their distance [m].
    """

    s_a: float
    s_b: float
    row_a: int
    row_b: int
    distance: float

    @property
    def gap(self) -> float:
        """Arc length between the two stretches [m]: a projection searching wider can jump."""
        return self.s_b - self.s_a


@dataclass(frozen=True, eq=False)
class PathReport:
    """What :func:`clean_path` merged, dropped and found; ``summary()`` gives one line.

    Arc lengths are chord lengths along the cleaned points from the first one [m].

    Attributes:
        n_input: rows given.
        n_kept: points after cleaning.
        n_jitter_merged: slow rows merged into stops (a stop of k rows counts k - 1).
        stops: [n_stops, 2] first and last input row of each merged stop.
        n_duplicates: points dropped as (near) duplicates of the previous one.
        duplicate_rows: [n_duplicates] their input rows.
        n_reverse_rows: rows with v <= -stationary_speed (driven backwards).
        cusp_rows: [n_cusps] input rows where the path turns back (heading flip above
            ``cusp_angle`` or a change of the speed's sign); cusp_s: [n_cusps] their arc lengths.
        segments: the stretches between cusps, each with its direction.
        crossings: where the path passes within ``crossing_distance`` of itself.
        length: chord length of the cleaned path [m].
        n_pivots: cusps found by the ``pivot_length`` rule (a turn spread over several
            chords), included in ``cusp_rows``.
        smoothing_length: the low-pass of the segments' positions [m] (0: none).
        smoothing_shift: the largest distance a point moved in it [m]; smoothing_shift_s:
            its arc length [m] (NaN without smoothing).
    """

    n_input: int
    n_kept: int
    n_jitter_merged: int
    stops: np.ndarray
    n_duplicates: int
    duplicate_rows: np.ndarray
    n_reverse_rows: int
    cusp_rows: np.ndarray
    cusp_s: np.ndarray
    segments: tuple[PathSegment, ...]
    crossings: tuple[SelfCrossing, ...]
    length: float
    n_pivots: int = 0
    smoothing_length: float = 0.0
    smoothing_shift: float = 0.0
    smoothing_shift_s: float = math.nan

    @property
    def min_crossing_gap(self) -> float:
        """Smallest arc length between two stretches that nearly touch [m] (inf: none)."""
        return min((c.gap for c in self.crossings), default=math.inf)

    def summary(self) -> str:
        """One line: rows in and kept, what was merged or dropped, cusps, segments, crossings."""
        parts = [f"{self.n_input} rows, {self.n_kept} kept"]
        if self.n_jitter_merged:
            parts.append(
                f"{self.n_jitter_merged} stationary rows merged into {len(self.stops)} stops "
                f"(rows {_ranges(self.stops)})"
            )
        if self.n_duplicates:
            parts.append(f"{self.n_duplicates} duplicate points dropped")
        if self.n_reverse_rows:
            parts.append(f"{self.n_reverse_rows} rows driven in reverse")
        if self.n_pivots:
            parts.append(f"{self.n_pivots} pivots (a turn back within a few metres)")
        if self.cusp_rows.size:
            at = ", ".join(
                f"s = {s:.1f} m (row {r})"
                for r, s in zip(self.cusp_rows[:6], self.cusp_s[:6], strict=True)
            )
            more = ", ..." if self.cusp_rows.size > 6 else ""
            parts.append(f"{self.cusp_rows.size} cusps at {at}{more}")
            segs = ", ".join(
                f"{seg.s_start:.1f}-{seg.s_end:.1f} m {'fwd' if seg.direction > 0 else 'rev'}"
                for seg in self.segments[:6]
            )
            more = ", ..." if len(self.segments) > 6 else ""
            parts.append(f"{len(self.segments)} segments ({segs}{more})")
        if self.crossings:
            parts.append(
                f"{len(self.crossings)} self-crossings within the crossing distance (closest "
                f"branches {self.min_crossing_gap:.1f} m apart along the path)"
            )
        if self.smoothing_length > 0:
            parts.append(
                f"positions low-passed at {self.smoothing_length:g} m (wiggles the vehicle "
                f"cannot follow; largest shift {self.smoothing_shift:.2f} m at s = "
                f"{self.smoothing_shift_s:.1f} m)"
            )
        parts.append(f"length {self.length:.1f} m")
        return "; ".join(parts)


@dataclass(frozen=True, eq=False)
class CleanedPath:
    """A recorded path after :func:`clean_path`.

    Attributes:
        x, y: [n] positions [m] (merged stops at their centroid).
        v: [n] speed magnitudes [m/s], >= 0 (the sign is in ``direction``).
        direction: [n] +1 forward, -1 backward, 0 standing (a stop).
        rows: [n] input row of each point (a stop: its first row).
        s: [n] chord arc length from the first point [m].
        report: counts and places of what was merged, dropped and found.
    """

    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    direction: np.ndarray
    rows: np.ndarray
    s: np.ndarray
    report: PathReport

    def segment(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions x, y [n_k] (m; low-passed at ``report.smoothing_length``) and speeds v
        [n_k] (m/s, >= 0) of segment k."""
        seg = self.report.segments[k]
        sl = slice(seg.start, seg.stop)
        x, y = _low_pass(self.x[sl], self.y[sl], self.report.smoothing_length)
        return x, y, self.v[sl]

    def longest(self, direction: int | None = 1) -> int:
        """Index of the longest segment (of the given direction; None: any direction)."""
        segs = self.report.segments
        cand = [i for i, g in enumerate(segs) if direction is None or g.direction == direction]
        if not cand:
            raise PathError(f"the path has no segment of direction {direction}")
        return max(cand, key=lambda i: segs[i].length)


def _low_pass(x: np.ndarray, y: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions x, y [n] low-passed over chord arc length by a Gaussian of standard deviation
    ``length`` [m] (on a uniform resampling, ``scipy.ndimage.gaussian_filter1d``); each end is
    continued by the path mirrored through it (odd reflection), so the ends stay put and a
    straight end stays straight. Unchanged when ``length`` is 0 or there are fewer than 4
    points."""
    if not length > 0 or len(x) < 4:
        return x, y
    s = np.r_[0.0, np.cumsum(np.hypot(np.diff(x), np.diff(y)))]
    ds = min(length / 4.0, max(float(np.median(np.diff(s))), 1e-3))
    n = min(math.ceil(s[-1] / ds) + 1, _MAX_GRID)
    su = np.linspace(0.0, s[-1], max(n, 2))
    sigma = length / (su[1] - su[0])
    pad = min(math.ceil(4.0 * sigma), su.size - 1)

    def filt(c: np.ndarray) -> np.ndarray:
        ext = np.r_[2.0 * c[0] - c[pad:0:-1], c, 2.0 * c[-1] - c[-2 : -pad - 2 : -1]]
        return gaussian_filter1d(ext, sigma, mode="nearest")[pad : pad + c.size]

    xs, ys = filt(np.interp(su, s, x)), filt(np.interp(su, s, y))
    return np.interp(s, su, xs), np.interp(s, su, ys)


def _pivots(hd: np.ndarray, s_mid: np.ndarray, angle: float, length: float) -> list[int]:
    """Point indices where the chord headings hd [n - 1] (rad), at chord midpoints s_mid
    [n - 1] (m), turn by more than ``angle`` within ``length`` m: the point of the
    sharpest chord-to-chord turn in each such stretch."""
    if not length > 0 or hd.size < 3:
        return []
    h = hd[0] + np.r_[0.0, np.cumsum(wrap_angle(np.diff(hd)))]  # unwrapped along the path
    out: list[int] = []
    i = 0
    while i < h.size - 1:
        hi = int(np.searchsorted(s_mid, s_mid[i] + length, side="right"))
        turn = np.abs(h[i:hi] - h[i])
        j = int(np.argmax(turn > angle)) if np.any(turn > angle) else -1
        if j < 0:
            i += 1
            continue
        d = np.abs(np.diff(h[i : i + j + 1]))  # the turns between chords i .. i + j
        out.append(i + int(np.argmax(d)) + 1)  # the point between the sharpest pair
        i += j + 1
    return out


def _ranges(stops: np.ndarray) -> str:
    """``"a-b, c-d, ..."`` for the first few [k, 2] row ranges."""
    out = ", ".join(f"{a}-{b}" for a, b in stops[:5])
    return out + (", ..." if len(stops) > 5 else "")


def _merge_stops(
    x: np.ndarray, y: np.ndarray, v: np.ndarray, slow: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Group rows: consecutive slow rows within radius of the group's first row are one.

    Returns the group index of each row [M] and the [n_stops, 2] first/last rows of the
    groups of two or more rows.
    """
    m = len(x)
    group = np.empty(m, dtype=int)
    stops = []
    g, i = -1, 0
    while i < m:
        g += 1
        j = i + 1
        if slow[i]:
            while j < m and slow[j] and math.hypot(x[j] - x[i], y[j] - y[i]) <= radius:
                j += 1
            if j - i > 1:
                stops.append((i, j - 1))
        group[i:j] = g
        i = j
    return group, np.asarray(stops, dtype=int).reshape(-1, 2)


def _crossings(
    x: np.ndarray, y: np.ndarray, s: np.ndarray, rows: np.ndarray, opts: CleanOptions
) -> tuple[SelfCrossing, ...]:
    """Self-crossings of the polyline x, y [n] with arc lengths s [n] (resampled finely)."""
    r, gap = opts.crossing_distance, opts.gap
    if s[-1] <= gap:
        return ()
    step = r / 4.0
    sf = np.linspace(0.0, s[-1], max(math.ceil(s[-1] / step), 1) + 1)
    xf, yf = np.interp(sf, s, x), np.interp(sf, s, y)
    pairs = cKDTree(np.column_stack([xf, yf])).query_pairs(r, output_type="ndarray")
    if pairs.size == 0:
        return ()
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[sf[pairs[:, 1]] - sf[pairs[:, 0]] > gap]
    if pairs.size == 0:
        return ()
    dist = np.hypot(xf[pairs[:, 0]] - xf[pairs[:, 1]], yf[pairs[:, 0]] - yf[pairs[:, 1]])
    # one crossing per cluster of pairs (both ends within 2 gap of the cluster's first pair)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    pairs, dist = pairs[order], dist[order]
    out: list[SelfCrossing] = []
    used = np.zeros(len(pairs), dtype=bool)
    for i in range(len(pairs)):
        if used[i]:
            continue
        a0, b0 = sf[pairs[i, 0]], sf[pairs[i, 1]]
        member = (
            ~used
            & (np.abs(sf[pairs[:, 0]] - a0) <= 2 * gap)
            & (np.abs(sf[pairs[:, 1]] - b0) <= 2 * gap)
        )
        used |= member
        k = np.flatnonzero(member)[np.argmin(dist[member])]
        sa, sb = float(sf[pairs[k, 0]]), float(sf[pairs[k, 1]])
        ia = int(np.clip(np.searchsorted(s, sa), 0, len(s) - 1))
        ib = int(np.clip(np.searchsorted(s, sb), 0, len(s) - 1))
        out.append(SelfCrossing(sa, sb, int(rows[ia]), int(rows[ib]), float(dist[k])))
    return tuple(out)


def clean_path(
    x: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    *,
    options: CleanOptions | None = None,
) -> CleanedPath:
    """Clean a recorded path: positions x, y [M] (m, a metric frame) and speeds v [M] (m/s).

    1. Stops: consecutive rows with |v| < ``stationary_speed`` within ``jitter_radius`` of the
       stop's first row become one point at their centroid (speed: their mean |v|).
    2. Duplicates: points within ``duplicate_distance`` of the previous kept point are dropped,
       their speeds averaged into it.
    3. Direction: from the point order and the speed's sign (+1 for v >= stationary_speed, -1
       for v <= -stationary_speed, 0 at stops), never from a logged heading (a flipped
       ``th`` column is common). Cusps: a turn between consecutive chords above
       ``cusp_angle``, or a change of the moving direction. ``reversals="split"`` splits the
       path there into :class:`PathSegment` s; ``"error"`` raises naming the arc length.
    4. Self-crossings: stretches within ``crossing_distance`` of each other, at least
       ``crossing_gap`` apart along the path (reported only; a projection must not jump
       between them).
    5. Pivots: a turn of more than ``cusp_angle`` within ``pivot_length`` of arc is a cusp
       (split there); with ``smoothing_length`` each segment's positions are low-passed
       (:meth:`CleanedPath.segment`), the largest shift reported.

    Nothing is removed silently: :class:`PathReport` counts and places every merged and
    dropped row.

    Raises:
        PathError: unequal or non-finite arrays, fewer than 2 distinct points, or a cusp with
            ``reversals="error"``.
    """
    opts = options if options is not None else CleanOptions()
    px, py, pv = _as_1d("x", x), _as_1d("y", y), _as_1d("v", v)
    m_in = _check_inputs({"x": px, "y": py, "v": pv})
    if m_in < 2:
        raise PathError(f"clean_path: need at least 2 rows, got {m_in}")
    slow = np.abs(pv) < opts.stationary_speed
    group, stops = _merge_stops(px, py, pv, slow, opts.jitter_radius)
    counts = np.bincount(group)
    gx, gy = np.bincount(group, px) / counts, np.bincount(group, py) / counts
    gv = np.bincount(group, np.abs(pv)) / counts
    first = np.r_[True, np.diff(group) > 0]
    grows = np.flatnonzero(first)
    gdir = np.where(pv[first] >= opts.stationary_speed, 1, 0)
    gdir = np.where(pv[first] <= -opts.stationary_speed, -1, gdir)
    gdir[counts > 1] = 0  # a merged stop carries no direction
    # (near) duplicates of the previous kept point
    keep = np.ones(len(gx), dtype=bool)
    last = 0
    for i in range(1, len(gx)):
        if math.hypot(gx[i] - gx[last], gy[i] - gy[last]) <= opts.duplicate_distance:
            keep[i] = False
        else:
            last = i
    owner = np.cumsum(keep) - 1  # the kept point each group was merged into
    n_owner = np.bincount(owner)
    ox, oy = gx[keep], gy[keep]
    ov = np.bincount(owner, gv) / n_owner
    odir = gdir[keep]
    orows = grows[keep]
    dup_groups = np.flatnonzero(~keep)
    duplicate_rows = grows[dup_groups]
    n = len(ox)
    if n < 2:
        raise PathError(
            f"clean_path: the {m_in} rows hold fewer than 2 distinct points (all within "
            f"{opts.duplicate_distance} m or one stop)"
        )
    chord = np.hypot(np.diff(ox), np.diff(oy))
    s = np.r_[0.0, np.cumsum(chord)]
    # cusps: heading flips between consecutive chords, changes of the moving direction
    hd = np.arctan2(np.diff(oy), np.diff(ox))
    turn = np.abs(wrap_angle(np.diff(hd))) if n > 2 else np.zeros(0)
    cusp = set((np.flatnonzero(turn > opts.cusp_angle) + 1).tolist())
    s_mid = 0.5 * (s[:-1] + s[1:])
    pivots = set(_pivots(hd, s_mid, opts.cusp_angle, opts.pivot_length)) - cusp
    cusp |= pivots
    moving = np.flatnonzero(odir != 0)
    for j, k in itertools.pairwise(moving):
        if odir[j] != odir[k]:
            cusp.add(int(k - 1) if k - 1 > 0 else int(k))
    cusp_idx = np.asarray(sorted(c for c in cusp if 0 < c < n - 1), dtype=int)
    if cusp_idx.size and opts.reversals == "error":
        at = ", ".join(f"s = {s[c]:.2f} m (row {orows[c]})" for c in cusp_idx[:5])
        raise PathError(
            f"the path turns back on itself ({cusp_idx.size} cusp(s): {at}); a reference is "
            "driven one way: split it (CleanOptions(reversals='split')) and follow one segment"
        )
    bounds = np.r_[0, cusp_idx, n - 1]
    segments = []
    for a, b in itertools.pairwise(bounds):
        d = odir[a : b + 1]
        fwd, rev = int(np.sum(d > 0)), int(np.sum(d < 0))
        segments.append(
            PathSegment(
                start=int(a),
                stop=int(b) + 1,
                first_row=int(orows[a]),
                last_row=int(orows[b]),
                direction=-1 if rev > fwd else 1,
                s_start=float(s[a]),
                s_end=float(s[b]),
            )
        )
    report = PathReport(
        n_input=m_in,
        n_kept=n,
        n_jitter_merged=int(np.sum(counts - 1)),
        stops=stops,
        n_duplicates=int(dup_groups.size),
        duplicate_rows=duplicate_rows,
        n_reverse_rows=int(np.sum(pv <= -opts.stationary_speed)),
        cusp_rows=orows[cusp_idx],
        cusp_s=s[cusp_idx],
        segments=tuple(segments),
        crossings=_crossings(ox, oy, s, orows, opts),
        length=float(s[-1]),
        n_pivots=sum(0 < c < n - 1 for c in pivots),
        smoothing_length=float(opts.smoothing_length),
    )
    if opts.smoothing_length > 0:
        shift, at = 0.0, math.nan
        for seg in segments:
            sl = slice(seg.start, seg.stop)
            fx, fy = _low_pass(ox[sl], oy[sl], opts.smoothing_length)
            d = np.hypot(fx - ox[sl], fy - oy[sl])
            if d.size and float(d.max()) > shift:
                shift, at = float(d.max()), float(s[sl][int(np.argmax(d))])
        report = dataclasses.replace(report, smoothing_shift=shift, smoothing_shift_s=at)
    for a in (ox, oy, ov, odir, orows, s):
        a.setflags(write=False)
    return CleanedPath(x=ox, y=oy, v=ov, direction=odir, rows=orows, s=s, report=report)


def progress_window(
    window: float,
    speed: float,
    elapsed: float,
    *,
    factor: float = 2.0,
    slack: float = 1.0,
) -> float:
    """Search half-width [m] for the next projection: ``min(window, factor |v| dt + slack)``.

    A vehicle at speed v [m/s] moves at most |v| elapsed [s] along the path between two
    projections (the foot point faster only inside a tight turn: ``factor`` covers a
    cross-track error up to half the turning radius); ``slack`` [m] lets a stale projection
    catch up and covers a vehicle turning on the spot. Bounding the search so keeps the
    projection on its branch where the path passes within a few metres of itself. A
    non-finite speed or elapsed time gives ``window``.
    """
    if not (math.isfinite(speed) and math.isfinite(elapsed)):
        return window
    return min(window, factor * abs(speed) * max(elapsed, 0.0) + slack)


@dataclass(frozen=True)
class SpeedCap:
    """What :func:`cap_speed` lowered.

    Attributes:
        capped_length: m of path where the speed was lowered (by more than 1e-6 m/s).
        max_cut: m/s, the largest reduction.
        max_cut_s: m, where it is.
    """

    capped_length: float
    max_cut: float
    max_cut_s: float

    def summary(self) -> str:
        """One line: ``speed capped on X m of path, max cut Y m/s at s = Z m``."""
        if self.capped_length <= 0.0:
            return "speed within the vehicle's limits"
        return (
            f"speed capped on {self.capped_length:.1f} m of path, max cut {self.max_cut:.2f} "
            f"m/s at s = {self.max_cut_s:.1f} m"
        )


def _limit(name: str, value: float, allow_inf: bool) -> float:
    ok = value > 0 and (math.isfinite(value) or (allow_inf and value == math.inf))
    if not ok:
        more = " (or inf: no limit)" if allow_inf else ""
        raise PathError(f"cap_speed: {name} must be > 0{more}, got {value!r}")
    return float(value)


def cap_speed(
    s: np.ndarray,
    curvature: np.ndarray,
    speed: np.ndarray,
    *,
    max_lateral_accel: float,
    max_yaw_rate: float,
    max_accel: float,
    max_decel: float,
    closed: bool = False,
    length: float = 0.0,
    ramp_given: bool = False,
) -> np.ndarray:
    """Speeds [K] that the vehicle can drive round the path's bends.

    The curvature cap ``c(s) = min(sqrt(max_lateral_accel / |kappa|), max_yaw_rate / |kappa|)``
    (``kappa`` averaged over ``length`` m of path centred at s: a vehicle of that size turns
    through a kink by its heading change over its length, not at the kink's spike) is limited
    along the path by a forward pass (``c_i <= sqrt(c_{i-1}^2 + 2 max_accel ds)``: it speeds
    up after a bend no faster than ``max_accel``) and a backward pass (``max_decel``: it
    brakes before a bend), and the result is ``min(speed, c)``: where the given speed is
    already below the ramped cap (straights, starts and stops) it is kept as it is.

    Args:
        s: [K] increasing arc length (m).
        curvature: [K] signed curvature (1/m).
        speed: [K] speed (m/s, >= 0), e.g. the recorded one.
        max_lateral_accel: m/s^2, > 0 (inf: no limit).
        max_yaw_rate: rad/s, > 0 (inf: no limit).
        max_accel, max_decel: m/s^2, > 0 and finite.
        closed: the path is a loop whose last point repeats the first: the passes wrap round.
        length: m, >= 0, the window the curvature is averaged over (0: none).
        ramp_given: the given speed's own changes are limited too (the passes run over
            ``min(speed, c)``): a start, stop or step in ``speed`` then also speeds up and
            brakes at most at ``max_accel`` / ``max_decel`` (e.g. a reference slowed for
            slippery ground). False (default): kept as given.

    Returns:
        [K] capped speed (m/s), <= ``speed`` everywhere.

    Raises:
        PathError: arrays of different lengths, non-finite or fewer than 2 points, s not
            increasing, a negative speed, a limit <= 0.
    """
    arrays = {n: _as_1d(n, a) for n, a in (("s", s), ("curvature", curvature), ("speed", speed))}
    k = _check_inputs(arrays)
    if k < 2:
        raise PathError(f"cap_speed: need at least 2 points, got {k}")
    s, kappa, v = arrays["s"], arrays["curvature"], arrays["speed"]
    ds = np.diff(s)
    if np.any(ds <= 0):
        i = int(np.flatnonzero(ds <= 0)[0])
        raise PathError(f"cap_speed: s must increase, s[{i + 1}] <= s[{i}]")
    if np.any(v < 0):
        i = int(np.flatnonzero(v < 0)[0])
        raise PathError(f"cap_speed: speed[{i}] = {float(v[i])} is negative")
    a_lat = _limit("max_lateral_accel", max_lateral_accel, True)
    w_max = _limit("max_yaw_rate", max_yaw_rate, True)
    a_acc = _limit("max_accel", max_accel, False)
    a_dec = _limit("max_decel", max_decel, False)
    if not (math.isfinite(length) and length >= 0):
        raise PathError(f"cap_speed: length must be >= 0 m, got {length!r}")
    n_win = round(length / float(np.mean(ds)))
    if n_win > 1:
        body = kappa[:-1] if closed else kappa
        mean = uniform_filter1d(body, n_win, mode="wrap" if closed else "nearest")
        kappa = np.append(mean, mean[0]) if closed else mean
    ak = np.abs(kappa)
    with np.errstate(divide="ignore"):
        cap = np.minimum(np.sqrt(a_lat / ak), w_max / ak)  # inf where straight
    if ramp_given:
        cap = np.minimum(cap, v)
        if closed:  # the last point repeats the first: one speed there
            cap[0] = cap[-1] = min(cap[0], cap[-1])
    if closed:
        # three laps, the middle one kept: the ramps wrap across the seam
        cap = np.concatenate([cap[:-1]] * 3 + [cap[-1:]])
        ds = np.concatenate([ds] * 3)
    for i in range(1, len(cap)):
        cap[i] = min(cap[i], math.sqrt(cap[i - 1] ** 2 + 2.0 * a_acc * ds[i - 1]))
    for i in range(len(cap) - 2, -1, -1):
        cap[i] = min(cap[i], math.sqrt(cap[i + 1] ** 2 + 2.0 * a_dec * ds[i]))
    if closed:
        cap = cap[k - 1 : 2 * k - 1]
    return np.minimum(v, cap)


# ----------------------------------------------------------------------------------------------
# the fit


@dataclass(frozen=True)
class _Curve:
    """A parametric B-spline P(u) [2] with its arc-length table (dense, monotone)."""

    spl: BSpline
    u0: float
    u1: float
    closed: bool
    u_dense: np.ndarray
    s_dense: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s_dense[-1])

    def u_of_s(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.s_dense, self.u_dense)

    def s_of_u(self, u: np.ndarray) -> np.ndarray:
        return np.interp(u, self.u_dense, self.s_dense)

    def eval(self, u: np.ndarray, nu: int = 0) -> np.ndarray:
        if self.closed:
            u = self.u0 + np.mod(u - self.u0, self.u1 - self.u0)
        return np.asarray(self.spl(u, nu), float)  # [len(u), 2]


def _make_curve(
    pts: np.ndarray, u: np.ndarray, closed: bool, s_bound: float, w: float | None, n_dense: int
) -> _Curve:
    """Fit P(u) to pts [M, 2] at strictly increasing parameters u ([M], closed: [M + 1])."""
    # closed: u [M + 1], its last entry is u[0] + period, where the first point repeats
    x = np.vstack([pts, pts[:1]]).T if closed else pts.T
    uu = u
    w_arr = np.full(x.shape[1], w if s_bound > 0 else 1.0)
    # FITPACK parcur/clocur (Fortran): the Python make_splprep is ~100x slower at M ~ 2000
    (t, c, k), _ = splprep(x, w=w_arr, u=uu, k=3, s=s_bound, per=int(closed), quiet=1)
    n = len(t) - k - 1
    spl = BSpline(t, np.column_stack([ci[:n] for ci in c]), k)
    u0, u1 = float(uu[0]), float(uu[-1])
    u_dense = np.linspace(u0, u1, n_dense)
    speed = np.linalg.norm(spl(u_dense, 1), axis=1)
    s_dense = cumulative_trapezoid(speed, u_dense, initial=0.0)
    return _Curve(spl, u0, u1, closed, u_dense, s_dense)


def _foot_points(
    curve: _Curve, pts: np.ndarray, s_guess: np.ndarray, half_width: float, ds: float
) -> tuple[np.ndarray, np.ndarray]:
    """Arc length [M] and signed orthogonal distance [M] of pts [M, 2] near s_guess on curve.

    Searched on a grid of spacing ds within +-half_width of s_guess, refined by one tangent
    step; open curves are extended along their end tangents (s may leave [0, length]).
    """
    L = curve.length
    n_grid = max(math.ceil(L / ds), 4)
    sg = np.linspace(0.0, L, n_grid + 1)
    dsg = L / n_grid
    G = curve.eval(curve.u_of_s(sg))  # [n+1, 2]
    D1 = curve.eval(curve.u_of_s(sg), 1)
    T = D1 / np.linalg.norm(D1, axis=1, keepdims=True)
    w = max(math.ceil(half_width / dsg), 1)
    offs = np.arange(-w, w + 1)
    centre = np.rint(s_guess / dsg).astype(int)
    a = np.empty(len(pts), dtype=int)
    chunk = max(1, 2_000_000 // offs.size)  # keep the [chunk, 2w + 1] distance block small
    for lo in range(0, len(pts), chunk):
        hi = min(lo + chunk, len(pts))
        idx = centre[lo:hi, None] + offs[None, :]
        idx = np.mod(idx, n_grid) if curve.closed else np.clip(idx, 0, n_grid)
        d2 = np.sum((G[idx] - pts[lo:hi, None, :]) ** 2, axis=2)
        a[lo:hi] = idx[np.arange(hi - lo), np.argmin(d2, axis=1)]
    rel = pts - G[a]
    step = np.sum(rel * T[a], axis=1)
    if curve.closed:
        step = np.clip(step, -dsg, dsg)
    else:
        inner = (a > 0) & (a < n_grid)
        step = np.where(inner, np.clip(step, -dsg, dsg), step)
        step = np.where((a == 0) & (step > dsg), dsg, step)
        step = np.where((a == n_grid) & (step < -dsg), -dsg, step)
    s = sg[a] + step
    if curve.closed:
        # unwrap each foot point to the lap of its guess
        s = s + L * np.rint((s_guess - s) / L)
    dist = rel[:, 1] * T[a, 0] - rel[:, 0] * T[a, 1]
    return s, dist


def _merge_ties(u: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Average entries whose parameters coincide so that u becomes strictly increasing."""
    keep = np.r_[True, np.diff(u) > 0]
    if keep.all():
        return (u, *arrays)
    group = np.cumsum(keep) - 1
    counts = np.bincount(group)
    out = [u[keep]]
    for a in arrays:
        if a.ndim == 1:
            out.append(np.bincount(group, a) / counts)
        else:
            out.append(np.stack([np.bincount(group, c) / counts for c in a.T], axis=1))
    return tuple(out)


def _fit(
    x: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    heading: np.ndarray | None,
    closed: bool,
    opts: FitOptions,
    frame: LocalFrame | None,
) -> Reference:
    arrays = {"x": x, "y": y, "v": v}
    if heading is not None:
        arrays["heading"] = heading
    m_in = _check_inputs(arrays)
    if m_in < _MIN_POINTS:
        raise PathError(f"need at least {_MIN_POINTS} poses, got {m_in}")
    v = v.copy()
    neg = np.flatnonzero(v < 0)
    small = neg[v[neg] >= -opts.negative_speed_tol]
    big = neg[v[neg] < -opts.negative_speed_tol]
    if big.size:
        i = int(big[0])
        raise PathError(
            f"v[{i}] = {float(v[i])} m/s is negative ({big.size} speed(s) below "
            f"-negative_speed_tol = -{opts.negative_speed_tol} m/s, first at index {i}; a "
            "reversal? FitOptions(negative_speed_tol=...) clips small ones to 0 and counts them)"
        )
    v[small] = 0.0
    extent = max(np.ptp(x), np.ptp(y))
    if extent == 0.0:
        raise PathError(
            f"path of zero length: all {m_in} poses are at x={float(x[0])}, y={float(y[0])}"
        )

    # consecutive duplicates: keep the first fix of a run, average the run's speeds
    new = np.r_[True, (np.diff(x) != 0) | (np.diff(y) != 0)]
    dup_rows = np.flatnonzero(~new)
    group = np.cumsum(new) - 1
    rows = np.flatnonzero(new)
    px, py = x[new], y[new]
    pv = np.bincount(group, v) / np.bincount(group)
    ph = heading[new] if heading is not None else None
    closing = False
    if closed and len(px) > 1 and px[-1] == px[0] and py[-1] == py[0]:
        closing = True
        px, py, pv, rows = px[:-1], py[:-1], pv[:-1], rows[:-1]
        ph = ph[:-1] if ph is not None else None
    m = len(px)
    if m < _MIN_POINTS:
        raise PathError(
            f"need at least {_MIN_POINTS} distinct fixes, got {m} after merging "
            f"{dup_rows.size} repeated fixes"
            + (" and the closing fix" if closing else "")
            + f" out of {m_in} poses"
        )
    pts = np.column_stack([px, py])
    ring = np.vstack([pts, pts[:1]]) if closed else pts
    chord = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    total = float(chord.sum())
    if not total > 1e-6:
        raise PathError(f"path of zero length (total chord length {total:.3g} m)")
    seg = np.diff(ring, axis=0)
    cos_turn = np.sum(seg[:-1] * seg[1:], axis=1) / np.maximum(chord[:-1] * chord[1:], 1e-300)
    reversals = rows[1 : len(cos_turn) + 1][cos_turn < -0.5]
    u = np.concatenate([[0.0], np.cumsum(chord)])  # [m + 1] closed (back to the start), [m] open

    res = max(opts.resolution, total / _MAX_GRID)
    n_dense = int(min(max(4 * total / res, 20 * m), 4 * _MAX_GRID))
    sigma = opts.gps_sigma or 0.0
    if sigma > 0:
        s1 = _chi2_bound(2 * m)
        curve = _make_curve(pts, u, closed, s1, 1.0 / sigma, n_dense)
        s_bound = s1
        u_data = u[:m]
        if opts.reparametrize:
            half = opts.search_margin * (sigma + float(np.median(chord)))
            if closed:
                half = min(half, curve.length / 4)
            s_guess = curve.s_of_u(u[:m])
            s_fp, _ = _foot_points(curve, pts, s_guess, half, res)
            if closed:
                s_fp = np.mod(s_fp, curve.length)
            order = np.argsort(s_fp, kind="stable")
            s_sorted, pts_sorted = _merge_ties(s_fp[order], pts[order])
            if closed:
                s_sorted = np.concatenate([s_sorted, [s_sorted[0] + curve.length]])
            s_bound = _chi2_bound(len(pts_sorted))
            curve = _make_curve(pts_sorted, s_sorted, closed, s_bound, 1.0 / sigma, n_dense)
            # the refit is parametrised by pass-1 arc length: each fix keeps its foot point
            u_data = s_fp
    else:
        s_bound = 0.0
        curve = _make_curve(pts, u, closed, 0.0, None, n_dense)
        u_data = u[:m]

    L = curve.length
    if not L > 1e-6:
        raise PathError(f"path of zero length (fitted length {L:.3g} m)")
    n_cells = max(math.ceil(L / res), 8)
    s_grid = np.linspace(0.0, L, n_cells + 1)
    if closed:
        # s = 0 at the foot point of the first fix
        s_start = float(curve.s_of_u(np.asarray([u_data[0]]))[0])
        u_grid = curve.u_of_s(np.mod(s_grid + s_start, L))
        u_grid[-1] = u_grid[0]
    else:
        s_start = 0.0
        u_grid = curve.u_of_s(s_grid)
    P = curve.eval(u_grid)
    D1 = curve.eval(u_grid, 1)
    D2 = curve.eval(u_grid, 2)
    sp = np.linalg.norm(D1, axis=1)
    if np.any(sp < 1e-6):  # u is in metres (chord or arc length): |dP/du| is about 1
        k = int(np.argmin(sp))
        raise PathError(
            f"the fitted curve has a cusp near s = {s_grid[k]:.2f} m; check the fixes there or "
            "raise gps_sigma"
        )
    hd = np.unwrap(np.arctan2(D1[:, 1], D1[:, 0]))
    kappa = (D1[:, 0] * D2[:, 1] - D1[:, 1] * D2[:, 0]) / sp**3

    # speed profile over s
    s_data = curve.s_of_u(u_data) - s_start
    if closed:
        s_data = np.mod(s_data, L)
    order = np.argsort(s_data, kind="stable")
    sv, vv = _merge_ties(s_data[order], pv[order])
    if closed:
        sv = np.concatenate([sv, [sv[0] + L]])
        vv = np.concatenate([vv, [vv[0]]])
    if len(sv) >= 4 + int(closed):
        if opts.speed_sigma > 0:
            w_v, s_v = np.full(len(sv), 1.0 / opts.speed_sigma), _chi2_bound(len(sv))
        else:
            w_v, s_v = np.ones(len(sv)), 0.0
        t, c, k = splrep(sv, vv, w=w_v, k=3, s=s_v, per=int(closed), quiet=1)
        vs = BSpline(t, c[: len(t) - k - 1], k)
        if closed:
            speed = np.asarray(vs(sv[0] + np.mod(s_grid - sv[0], L)), float)
        else:
            speed = np.asarray(vs(np.clip(s_grid, sv[0], sv[-1])), float)
    else:
        speed = np.interp(s_grid, sv, vv)
    # a spline may overshoot where the speed data jump (a stop, a reversal's cusp): keep the
    # profile within the range of the data (and >= 0), counting what was clipped
    v_lo, v_hi = float(np.min(pv)), float(np.max(pv))
    n_clip = int(np.sum((speed < v_lo) | (speed > v_hi)))
    speed = np.clip(speed, v_lo, v_hi)
    if closed:
        speed[-1] = speed[0]

    # residuals and heading deviation at the fixes
    _, res_d = _foot_points(
        curve, pts, curve.s_of_u(u_data), max(5 * res, 3 * (sigma + np.median(chord))), res
    )
    absd = np.abs(res_d)
    kmax = int(np.argmax(absd))
    hdev = hmed = None
    if ph is not None:
        th_path = np.arctan2(*curve.eval(u_data, 1)[:, ::-1].T)
        dev = wrap_angle(ph - th_path)
        hdev, hmed = float(np.sqrt(np.mean(dev**2))), float(np.median(dev))
    report = CleaningReport(
        n_input=m_in,
        n_duplicates=int(dup_rows.size),
        duplicate_rows=dup_rows,
        closing_duplicate=closing,
        n_negative_speeds_clipped=int(small.size),
        n_used=m,
        gps_sigma=opts.gps_sigma,
        smoothing=float(s_bound),
        reparametrized=bool(sigma > 0 and opts.reparametrize),
        residual_rms=float(np.sqrt(np.mean(res_d**2))),
        residual_max=float(absd[kmax]),
        residual_max_row=int(rows[kmax]),
        n_speed_grid_clipped=n_clip,
        heading_rms_deviation=hdev,
        heading_median_deviation=hmed,
        reversal_rows=reversals,
        length=float(L),
    )
    if closed:
        P[-1] = P[0]
        kappa[-1] = kappa[0]
        hd[-1] = hd[0] + _TWO_PI * round((hd[-1] - hd[0]) / _TWO_PI)
    return Reference(
        s=s_grid,
        x=P[:, 0].copy(),
        y=P[:, 1].copy(),
        heading=hd,
        curvature=kappa,
        speed=speed,
        closed=closed,
        frame=frame,
        report=report,
    )


# ----------------------------------------------------------------------------------------------
# the reference


@dataclass(frozen=True, eq=False)
class Reference:
    """A path over arc length: uniform tables [K] and interpolants over them.

    Build it with :meth:`from_xy`, :meth:`from_utm` or :meth:`from_latlon`; the constructor
    takes the tables directly (e.g. from a saved reference) and checks them.

    Attributes:
        s: [K] uniform arc-length grid from 0 to the length [m].
        x, y: [K] position [m] (closed: last equals first).
        heading: [K] unwrapped heading [rad] (closed: last = first + total turning).
        curvature: [K] signed curvature, counter-clockwise positive [1/m].
        speed: [K] reference speed [m/s], >= 0.
        closed: the path is a loop (s wraps modulo the length).
        frame: the local frame x, y are in (None when built from local x/y).
        report: what the fit removed and measured (None when built from tables).
        path_report: what :func:`clean_path` merged, dropped and found in the recorded path
            the reference was cut from (None when the path was not cleaned).
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    speed: np.ndarray
    closed: bool = False
    frame: LocalFrame | None = None
    report: CleaningReport | None = field(default=None, repr=False)
    path_report: PathReport | None = field(default=None, repr=False)

    def __repr__(self) -> str:
        geo = f", frame=({self.frame.lat0:.7f}, {self.frame.lon0:.7f})" if self.frame else ""
        return (
            f"Reference(length={self.length:.3f} m, closed={self.closed}, K={len(self.s)}, "
            f"ds={self.ds:.4f} m{geo})"
        )

    def __post_init__(self) -> None:
        names = ("s", "x", "y", "heading", "curvature", "speed")
        arrs = {n: _as_1d(n, getattr(self, n)) for n in names}
        k = _check_inputs(arrs)
        if k < _MIN_POINTS:
            raise PathError(f"Reference tables need at least {_MIN_POINTS} points, got {k}")
        s = arrs["s"]
        ds = np.diff(s)
        if s[0] != 0.0 or np.any(ds <= 0) or np.ptp(ds) > 1e-6 * ds.mean():
            raise PathError("Reference.s must be a uniform increasing grid starting at 0")
        bad = np.flatnonzero(arrs["speed"] < 0)
        if bad.size:
            i = int(bad[0])
            raise PathError(f"Reference.speed[{i}] = {float(arrs['speed'][i])} is negative")
        for n, a in arrs.items():
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, n, a)
        if self.closed:
            turns = (self.heading[-1] - self.heading[0]) / _TWO_PI
            if (
                abs(self.x[-1] - self.x[0]) > 1e-9 * max(1.0, self.length)
                or abs(self.y[-1] - self.y[0]) > 1e-9 * max(1.0, self.length)
                or abs(turns - round(turns)) > 1e-6
            ):
                raise PathError(
                    "closed Reference: the last table row must repeat the first (heading + 2 pi n)"
                )

    # -- constructors ------------------------------------------------------------------------

    @classmethod
    def from_xy(
        cls,
        x: np.ndarray,
        y: np.ndarray,
        v: np.ndarray,
        *,
        closed: bool = False,
        gps_sigma: float | None = None,
        heading: np.ndarray | None = None,
        options: FitOptions | None = None,
        frame: LocalFrame | None = None,
    ) -> Reference:
        """Fit a reference to local positions x, y [M] (m) with speeds v [M] (m/s).

        heading [M] (rad, optional) is only compared with the fitted heading (report).
        gps_sigma overrides ``options.gps_sigma``. frame: the local frame x, y are in, if any.
        """
        opts = options if options is not None else FitOptions()
        if gps_sigma is not None:
            opts = dataclasses.replace(opts, gps_sigma=gps_sigma)
        h = _as_1d("heading", heading) if heading is not None else None
        return _fit(_as_1d("x", x), _as_1d("y", y), _as_1d("v", v), h, closed, opts, frame)

    @classmethod
    def from_latlon(
        cls,
        lat: np.ndarray,
        lon: np.ndarray,
        v: np.ndarray,
        *,
        closed: bool = False,
        gps_sigma: float | None = None,
        heading: np.ndarray | None = None,
        options: FitOptions | None = None,
    ) -> Reference:
        """Fit a reference to WGS84 fixes lat, lon [M] (deg) with speeds v [M] (m/s).

        The local frame is centred at the first fix. heading [M]: ENU yaw (rad, CCW from east),
        compared with the fitted heading in the report only.
        """
        la, lo, vv = _as_1d("lat", lat), _as_1d("lon", lon), _as_1d("v", v)
        _check_inputs({"lat": la, "lon": lo, "v": vv})
        for name, a, lim in (("lat", la, 90.0), ("lon", lo, 180.0)):
            bad = np.flatnonzero(np.abs(a) > lim)
            if bad.size:
                i = int(bad[0])
                raise PathError(f"{name}[{i}] = {float(a[i])} deg is outside [-{lim:g}, {lim:g}]")
        if la.size == 0:
            raise PathError(f"need at least {_MIN_POINTS} poses, got 0")
        frame = LocalFrame(float(la[0]), float(lo[0]))
        x, y = frame.to_local(la, lo)
        return cls.from_xy(
            x,
            y,
            vv,
            closed=closed,
            gps_sigma=gps_sigma,
            heading=heading,
            options=options,
            frame=frame,
        )

    @classmethod
    def from_utm(
        cls,
        easting: np.ndarray,
        northing: np.ndarray,
        v: np.ndarray,
        *,
        zone: int | None = None,
        south: bool = False,
        epsg: int | None = None,
        closed: bool = False,
        gps_sigma: float | None = None,
        heading: np.ndarray | None = None,
        heading_frame: str = "grid",
        options: FitOptions | None = None,
    ) -> Reference:
        """Fit a reference to UTM easting, northing [M] (m) with speeds v [M] (m/s).

        Give the zone (1-60, with ``south``) or an EPSG code: it is never guessed (RELLIS and
        TAMU data are zone 14N, EPSG 32614). The fixes are re-projected to a local frame at the
        first fix. heading [M] (rad, CCW), compared with the fitted heading (report only):
        ``heading_frame="grid"`` (default) means from UTM grid east and is rotated into the
        local frame (meridian convergence, ~-1.35 deg at RELLIS); ``"enu"`` means from true
        east (an INS / robot_localization yaw) and is used as is. The RELLIS logs' ``th`` is
        ``"enu"``: its median deviation from the path is 0.002 rad as enu, 0.026 as grid.
        """
        if heading_frame not in ("grid", "enu"):
            raise PathError(f"heading_frame must be 'grid' or 'enu', got {heading_frame!r}")
        if (zone is None) == (epsg is None):
            raise PathError(
                "from_utm needs exactly one of zone= (1-60, with south=) or epsg= (e.g. zone=14 "
                "or epsg=32614 for the TAMU/RELLIS logs): UTM coordinates are ambiguous without "
                "their zone and the TAMU sites lie on the 14/15 boundary at -96 deg"
            )
        if zone is not None:
            if not (isinstance(zone, int | np.integer) and 1 <= int(zone) <= 60):
                raise PathError(f"zone must be an integer in 1..60, got {zone!r}")
            epsg = (32700 if south else 32600) + int(zone)
        try:
            crs = pyproj.CRS.from_epsg(int(epsg))
        except pyproj.exceptions.CRSError as exc:
            raise PathError(f"epsg={epsg!r} is not a known CRS: {exc}") from exc
        if crs.utm_zone is None:
            raise PathError(f"epsg={epsg} ({crs.name}) is not a UTM zone")
        e, n, vv = _as_1d("easting", easting), _as_1d("northing", northing), _as_1d("v", v)
        arrays = {"easting": e, "northing": n, "v": vv}
        if heading is not None:
            arrays["heading"] = _as_1d("heading", heading)
        _check_inputs(arrays)
        if e.size == 0:
            raise PathError(f"need at least {_MIN_POINTS} poses, got 0")
        for name, a, lo, hi in (("easting", e, 1e5, 9e5), ("northing", n, 0.0, 1e7)):
            bad = np.flatnonzero((a < lo) | (a > hi))
            if bad.size:
                i = int(bad[0])
                raise PathError(
                    f"{name}[{i}] = {float(a[i])} m is outside the UTM range [{lo:.0f}, {hi:.0f}]: "
                    "local coordinates? use Reference.from_xy"
                )
        to_geo = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
        lon0, lat0 = to_geo.transform(e[0], n[0])
        frame = LocalFrame(float(lat0), float(lon0))
        to_local = pyproj.Transformer.from_crs(crs, frame.proj, always_xy=True)
        x, y = (np.asarray(c, float) for c in to_local.transform(e, n))
        h = None
        if heading is not None and heading_frame == "enu":
            h = arrays["heading"]
        elif heading is not None:
            th = arrays["heading"]
            x2, y2 = (
                np.asarray(c, float) for c in to_local.transform(e + np.cos(th), n + np.sin(th))
            )
            h = np.arctan2(y2 - y, x2 - x)
        return cls.from_xy(
            x,
            y,
            vv,
            closed=closed,
            gps_sigma=gps_sigma,
            heading=h,
            options=options,
            frame=frame,
        )

    # -- properties and interpolants ---------------------------------------------------------

    @property
    def length(self) -> float:
        """Arc length of the path [m] (one lap for a closed path)."""
        return float(self.s[-1])

    @property
    def ds(self) -> float:
        """Spacing of the internal grid [m]."""
        return float(self.s[1] - self.s[0])

    @property
    def turning(self) -> float:
        """Total heading change over the path (one lap) [rad]; 2 pi n for a closed path."""
        return float(self.heading[-1] - self.heading[0])

    @cached_property
    def _splines(self) -> tuple:
        bc = "periodic" if self.closed else "not-a-knot"
        sxy = CubicSpline(self.s, np.column_stack([self.x, self.y]), bc_type=bc)  # [.., 2]
        dxy = sxy.derivative()
        trend = self.turning / self.length if self.closed else 0.0
        sh = CubicSpline(self.s, self.heading - trend * self.s, bc_type=bc)
        sk = CubicSpline(self.s, self.curvature, bc_type=bc)
        sv = PchipInterpolator(self.s, self.speed)
        return sxy, dxy, sh, sk, sv, trend

    @cached_property
    def _packed(self) -> Any:
        """The grid and the splines' coefficients for the compiled queries (reference_numba)."""
        from nnilqr import reference_numba

        return reference_numba.pack(
            self.s, self.x, self.y, self._splines, self.length, self.ds, self.turning, self.closed
        )

    @cached_property
    def _extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the path's points, m."""
        return float(self.x.min()), float(self.x.max()), float(self.y.min()), float(self.y.max())

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(np.column_stack([self.x, self.y]))

    def wrap_s(self, s: np.ndarray | float) -> np.ndarray:
        """Arc length mapped onto the table: modulo the length (closed) or clamped (open)."""
        s = np.asarray(s, dtype=float)
        if self.closed:
            return np.mod(s, self.length)
        return np.clip(s, 0.0, self.length)

    def sample(self, s: np.ndarray | float) -> RefSample:
        """Reference at arc lengths s (any shape, m) -> RefSample of arrays shaped like s.

        Closed paths wrap s (heading continues: + turning per lap); open paths clamp s to
        [0, length]. Scalars and 1-D arrays are evaluated by the compiled kernel
        (:mod:`nnilqr.reference_numba`, the same spline pieces); other shapes by scipy.
        """
        s = _finite_arc_lengths(s, "sample")
        if s.ndim == 1:
            return RefSample(*_compiled().sample(self._packed, s))
        if s.ndim == 0:
            return RefSample(*_compiled().sample(self._packed, s.reshape(1)).reshape(5))
        return self._sample_scipy(s)

    def sample_table(self, s: np.ndarray) -> np.ndarray:
        """:meth:`sample` at the finite arc lengths ``s [W]`` (m) as one table ``[W, 6]`` of
        columns ``(s, x, y, heading, curvature, speed)`` (``s`` as given, unwrapped): the
        MPC's reference window, built without a column stack.

        Raises:
            PathError: ``s`` is not one-dimensional, or not finite.
        """
        s = _finite_arc_lengths(s, "sample_table")
        if s.ndim != 1:
            raise PathError(f"sample_table: s must be one-dimensional, got shape {s.shape}")
        return _compiled().table(self._packed, s)

    def _sample_scipy(self, s: np.ndarray) -> RefSample:
        """:meth:`sample` by scipy's splines (any shape of finite s): the kernel's oracle."""
        sxy, _, sh, sk, sv, trend = self._splines
        if self.closed:
            lap = np.floor(s / self.length)
            sw = np.clip(s - lap * self.length, 0.0, self.length)
        else:
            lap = 0.0
            sw = np.clip(s, 0.0, self.length)
        heading = sh(sw) + trend * sw + self.turning * lap
        xy = sxy(sw)
        return RefSample(
            x=xy[..., 0], y=xy[..., 1], heading=heading, curvature=sk(sw), speed=sv(sw)
        )

    def table(self, ds: float) -> ReferenceTable:
        """Uniform table of spacing ~ds [m] (adjusted to divide the length) for a controller."""
        if not (math.isfinite(ds) and ds > 0):
            raise PathError(f"table: ds must be finite and > 0 m, got {ds!r}")
        n = max(math.ceil(self.length / ds), 1)
        if n > _MAX_GRID:
            raise PathError(f"table: ds = {ds} m gives {n} points (> {_MAX_GRID})")
        if self.closed:
            s = np.arange(n) * (self.length / n)
            step = self.length / n
        else:
            s = np.linspace(0.0, self.length, n + 1)
            step = self.length / n
        r = self.sample(s)
        return ReferenceTable(
            s=s,
            x=r.x,
            y=r.y,
            heading=r.heading,
            curvature=r.curvature,
            speed=r.speed,
            ds=float(step),
            length=self.length,
            closed=self.closed,
            turning=self.turning,
        )

    def with_speed_cap(
        self,
        *,
        max_lateral_accel: float,
        max_yaw_rate: float,
        max_accel: float,
        max_decel: float,
        length: float = 0.0,
        ramp_given: bool = False,
    ) -> tuple[Reference, SpeedCap]:
        """This path with its speed [K] capped by :func:`cap_speed` on its own grid (limits in
        m/s^2 and rad/s; inf: none; ``length`` m: the curvature's averaging window;
        ``ramp_given``: the speed's own changes ramped too), and what was cut. The geometry
        is unchanged."""
        v = cap_speed(
            self.s,
            self.curvature,
            self.speed,
            max_lateral_accel=max_lateral_accel,
            max_yaw_rate=max_yaw_rate,
            max_accel=max_accel,
            max_decel=max_decel,
            closed=self.closed,
            length=length,
            ramp_given=ramp_given,
        )
        cut = self.speed - v
        lowered = cut > 1e-6
        # each grid point stands for one cell of path (the closed path's last point repeats
        # the first)
        n = int(lowered[:-1].sum()) if self.closed else int(lowered.sum())
        i = int(np.argmax(cut))
        report = SpeedCap(
            capped_length=min(n * self.ds, self.length),
            max_cut=float(max(cut[i], 0.0)),
            max_cut_s=float(self.s[i]),
        )
        return dataclasses.replace(self, speed=v), report

    def to_latlon(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local x, y [N] (m) -> WGS84 lat, lon [N] (deg); needs a geodetic frame."""
        if self.frame is None:
            raise PathError("this reference has no geodetic frame (it was built from x/y)")
        return self.frame.to_latlon(x, y)

    def to_local(self, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 lat, lon [N] (deg) -> local x, y [N] (m); needs a geodetic frame."""
        if self.frame is None:
            raise PathError("this reference has no geodetic frame (it was built from x/y)")
        return self.frame.to_local(lat, lon)

    # -- projection --------------------------------------------------------------------------

    def _window_index(self, px: float, py: float, s_prev: float, window: float) -> float:
        """Arc length (unwrapped near s_prev) of the nearest point of the grid's polyline
        within +-window of s_prev; among points within 1 mm of the nearest distance (a
        crossing, a cusp retracing itself) the one closest in arc length to s_prev wins."""
        ds = self.ds
        n = len(self.s) - 1
        w = max(math.ceil(window / ds), 1)
        if self.closed:
            w = min(w, n // 2)
        c = math.floor(s_prev / ds)
        k = np.arange(c - w, c + w + 1)
        i0 = np.mod(k, n) if self.closed else np.clip(k, 0, n - 1)
        x0, y0 = self.x[i0], self.y[i0]
        ex, ey = self.x[i0 + 1] - x0, self.y[i0 + 1] - y0
        t = np.clip(((px - x0) * ex + (py - y0) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        d = np.hypot(px - x0 - t * ex, py - y0 - t * ey)
        s_cand = ((k if self.closed else i0) + t) * ds
        near = d <= d.min() + 1e-3
        j = np.flatnonzero(near)[np.argmin(np.abs(s_cand[near] - s_prev))]
        return float(s_cand[j])

    def _refine(self, px: np.ndarray, py: np.ndarray, s0: np.ndarray) -> np.ndarray:
        """Foot points near grid arc lengths s0 [N]: root of (P(s) - p) . P'(s) in s0 +- ds."""
        sxy, dxy = self._splines[:2]
        ds = self.ds

        def g(s: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
            sw = self.wrap_s(s)
            p, d = sxy(sw), dxy(sw)
            return (p[..., 0] - px) * d[..., 0] + (p[..., 1] - py) * d[..., 1]

        a, b = s0 - ds, s0 + ds
        if not self.closed:
            a, b = np.clip(a, 0.0, self.length), np.clip(b, 0.0, self.length)
        ga, gb = g(a, px, py), g(b, px, py)
        s = s0.copy()
        ok = (ga <= 0) & (gb >= 0) & (b > a)
        if np.count_nonzero(ok) > 8:
            r = elementwise.find_root(g, (a[ok], b[ok]), args=(px[ok], py[ok]))
            s[ok] = np.where(r.success, r.x, s0[ok])
        else:  # scalar Brent is much cheaper for a handful of poses (a controller's one)
            for i in np.flatnonzero(ok):
                s[i] = brentq(lambda t, i=i: float(g(t, px[i], py[i])), a[i], b[i], xtol=1e-12)
        # no bracket: an open end (the point lies beyond it) or a point far inside a tight
        # turn; keep the best of the candidates
        rest = np.flatnonzero(~ok)
        if rest.size:
            cand = np.stack([a[rest], s0[rest], b[rest]], axis=1)
            cw = self.wrap_s(cand)
            p = sxy(cw)
            d2 = (p[..., 0] - px[rest, None]) ** 2 + (p[..., 1] - py[rest, None]) ** 2
            s[rest] = cand[np.arange(rest.size), np.argmin(d2, axis=1)]
        return s

    def _projection(
        self, px: np.ndarray, py: np.ndarray, ph: np.ndarray, s: np.ndarray
    ) -> Projection:
        r = self._sample_scipy(s)
        c, sn = np.cos(r.heading), np.sin(r.heading)
        cross = -(px - r.x) * sn + (py - r.y) * c
        return Projection(
            s=s,
            cross_track=cross,
            heading_error=wrap_angle(ph - r.heading),
            speed=r.speed,
            curvature=r.curvature,
            x_ref=r.x,
            y_ref=r.y,
            heading_ref=r.heading,
        )

    def project(
        self,
        x: float,
        y: float,
        heading: float,
        s_prev: float | None = None,
        window: float = 10.0,
    ) -> Projection:
        """Project one pose (m, m, rad) onto the path -> Projection of floats.

        Without s_prev: the globally nearest point (closed: s in [0, length)). With s_prev:
        the nearest point within +-window metres of arc length of s_prev, so the projection
        stays on its branch where the path crosses itself (closed: s continuous across laps).
        """
        if s_prev is None:
            p = self.project_many([x], [y], [heading], window=window)
            return Projection(*(float(f[0]) for f in p))
        x, y, heading, s_prev = float(x), float(y), float(heading), float(s_prev)
        for name, v in (("x", x), ("y", y), ("heading", heading)):
            if not math.isfinite(v):
                raise PathError(f"project: {name} = {v} is not finite")
        if not math.isfinite(s_prev):
            raise PathError(f"s_prev must be finite, got {s_prev!r}")
        if not (math.isfinite(window) and window > 0):
            raise PathError(f"window must be finite and > 0 m, got {window!r}")
        x0, x1, y0, y1 = self._extent
        if max(x0 - x, x - x1, y0 - y, y - y1) > MAX_POSE_DISTANCE:
            self._check_extent(np.array([x]), np.array([y]))  # raises, with the message
        r = _compiled().project(self._packed, x, y, heading, s_prev, float(window))
        return Projection(*r.tolist())

    def _check_extent(self, px: np.ndarray, py: np.ndarray) -> None:
        """PathError when a pose [N] lies more than MAX_POSE_DISTANCE outside the path's box."""
        x0, x1, y0, y1 = self._extent
        far = np.maximum(np.maximum(x0 - px, px - x1), np.maximum(y0 - py, py - y1))
        if np.any(far > MAX_POSE_DISTANCE):
            i = int(np.argmax(far > MAX_POSE_DISTANCE))
            raise PathError(
                f"pose {i} at ({px[i]:.6g}, {py[i]:.6g}) m is {far[i]:.3g} m outside the path's "
                f"extent (x {x0:.6g}..{x1:.6g}, y {y0:.6g}..{y1:.6g}): poses and path must be "
                "in the same local metric frame (is one of them in degrees, or in another UTM "
                "zone?)"
            )

    def project_many(
        self,
        xs: np.ndarray,
        ys: np.ndarray,
        headings: np.ndarray,
        s0: float | None = None,
        window: float = 10.0,
    ) -> Projection:
        """Project a sequence of poses [N] -> Projection of arrays [N], sequentially continuous.

        Pose 0 is projected globally (or near s0 when given), pose i near the projection of
        pose i-1 (within +-window m), as a controller tracking the path would.
        """
        px, py, ph = _as_1d("xs", xs), _as_1d("ys", ys), _as_1d("headings", headings)
        n = _check_inputs({"xs": px, "ys": py, "headings": ph})
        if n == 0:
            raise PathError("project_many: no poses given")
        if not (math.isfinite(window) and window > 0):
            raise PathError(f"window must be finite and > 0 m, got {window!r}")
        if s0 is not None and not math.isfinite(s0):
            raise PathError(f"s_prev must be finite, got {s0!r}")
        self._check_extent(px, py)
        coarse = np.empty(n)
        if s0 is None:
            _, k = self._tree.query([px[0], py[0]])
            prev = float(self.s[int(k)])
            if self.closed and prev >= self.length:
                prev = 0.0
            coarse[0] = self._window_index(px[0], py[0], prev, 2.0 * self.ds)
        else:
            coarse[0] = self._window_index(px[0], py[0], float(s0), window)
        for i in range(1, n):
            coarse[i] = self._window_index(px[i], py[i], coarse[i - 1], window)
        s = self._refine(px, py, coarse)
        if self.closed and s0 is None:
            # the first pose's lap is [0, length); later ones continue from it
            lap = math.floor(s[0] / self.length)
            s = s - lap * self.length
        return self._projection(px, py, ph, s)
