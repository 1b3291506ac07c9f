"""The track library: the paper's reference paths, the simulated human driver that records them,
and the real driven references of ../shared/data/real.

Nagariya & Saripalli track a GEM e6 on circular, oval, snake, eight and combination references
and a Warthog on a combination reference, all recorded by a person driving the vehicle with a
VN-300 GNSS/INS logging poses and speeds. The paper gives neither the geometry nor the speeds
beyond "7-10 m/s" (GEM) and "3-4 m/s" (Warthog), so every size below is an ESTIMATE chosen to
be plausible for a parking-lot test (GEM) and a campus field (Warthog):

==================  =======  ==========================================================  ======
track               vehicle  ideal geometry (estimate)                                   cruise
==================  =======  ==========================================================  ======
gem-circle          gem      circle R = 30 m, two laps, counter-clockwise                 8 m/s
gem-oval            gem      stadium: 60 m straights, R = 20 m half-turns with 10 m       9 m/s
                             clothoid entries/exits
gem-snake           gem      sinusoid y = 6 sin(2 pi x / 70) m over 3 periods, 40 m       8 m/s
                             straight lead-in and lead-out on its inflection tangent
gem-eight           gem      two R = 25 m lobes joined by straights crossing at 90 deg,   8 m/s
                             8 m clothoid transitions
gem-combination     gem      per half: 40 m straight, a 3.5 m lane change, 20 m         9 m/s
                             straight, a tight 90 deg turn (R = 15 m), 15 m straight, a
                             wide 90 deg turn (R = 30 m), 10 m straight; the half twice
warthog-combination warthog  the same plan at Warthog scale: 20 m straights, a 2 m lane   3.5 m/s
                             change, 90 deg turns of R = 12 m and 18 m
==================  =======  ==========================================================  ======

Speed profiles (the human's intent): the cruise speed, capped in curves by a lateral
acceleration limit ``v <= sqrt(a_lat / |kappa|)`` (GEM 2.5 m/s^2, Warthog 0.8 m/s^2:
estimates, the Warthog's from what the calibrated skid-steer plant can turn at 3-4 m/s), then
limited by an acceleration (GEM 0.6, Warthog 0.5 m/s^2) and a deceleration (GEM 1.0, Warthog
0.8 m/s^2) along the path: a run starts at rest at s = 0 and stops at its end, as a person
recording a reference does (which is why the paper's MVEs are large at the start).

Geometry is built from pieces of linearly varying curvature (straights, arcs, clothoids) and a
sinusoid: heading is exact, positions are integrated with ``scipy.integrate.cumulative_simpson``
on a 1 cm grid; closed tracks close by symmetry (the closing gap is < 1e-6 m, tested).

Recording (``record_reference``): a simulated human drives the plant along the ideal path --
pure pursuit on the ideal path (look-ahead 0.7 s x speed, 4-12 m; Warthog 1 s, 2-5 m), a
0.2 s reaction delay on the perceived pose (which the driver dead-reckons over the delay, as
people anticipate), inner loops on the felt steering angle / yaw rate without delay, a PI speed
loop with 0.4 s preview, small seeded Ornstein-Uhlenbeck wobble on the steering and speed
intent -- and a :class:`nnilqr.sensors.Gps` records fixes, which become a
:class:`nnilqr.reference.Reference` through ``Reference.from_xy(..., gps_sigma=...)``. Commands
are mapped per vehicle by the plant's control names: GEM ``(throttle, brake, steer_rate_cmd)``
(a rough pedal map the driver "knows" plus the PI, a proportional loop on the road-wheel angle),
Warthog ``(v_cmd, w_cmd)`` (PI on speed; yaw rate from pure pursuit with a PI on the yaw-rate
error, since the skid-steer turns far less than commanded). The paper's eight includes a GPS
speed glitch (0.8 m/s reported around 25 s): ``glitch=True`` reproduces it.

Real references (need ../shared/data/real): ``rellis-loop`` (Warthog, RELLIS, UTM 14N),
``rellis-hangar`` (Warthog, UTM 14N), ``warthog-tamu-odom-3`` and ``-4`` (Warthog, TAMU, paths
dead-reckoned from wheel odometry) and ``gem-tamu-path`` (the GEM's own GPS log, lat/lon).
Recorded paths (real references and reference files) keep their driven speed, capped where a
bend is tighter than the vehicle can take at that speed (``VehicleDef.max_lateral_accel``,
``max_yaw_rate``; :func:`nnilqr.reference.cap_speed` with the curvature averaged over
:data:`RECORDED_SMOOTHING`, braking before the bend at :data:`RECORDED_DECEL`). The ideal
tracks' speed profiles above are never capped: Table I's references are what the simulated
human drove.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import cumulative_simpson, cumulative_trapezoid

from nnilqr import vehicles
from nnilqr.reference import CleanOptions, LocalFrame, PathError, Reference, clean_path
from nnilqr.sensors import Gps, GpsConfig, wrap_angle
from nnilqr.vehicles.base import Plant
from nnilqr.vehicles.definition import VehicleDef

__all__ = [
    "REAL_REFERENCES",
    "TRACKS",
    "Arc",
    "Clothoid",
    "DriverConfig",
    "Glitch",
    "HumanDriver",
    "IdealPath",
    "RealReferenceSpec",
    "Recording",
    "Sine",
    "Straight",
    "TrackSpec",
    "dead_reckon",
    "default_driver",
    "default_plant",
    "ideal_geometry",
    "ideal_path",
    "list_tracks",
    "load_reference",
    "plot_track",
    "record_reference",
    "record_run",
    "recorded",
    "speed_profile",
]

_FINE_DS = 0.01  # m, integration grid of the ideal geometry
_PATH_DS = 0.1  # m, spacing of IdealPath arrays
_DEFAULT_REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"


def _default_real_dir() -> Path:
    """../shared/data/real next to the repository (NNILQR_REAL_DATA overrides)."""
    env = os.environ.get("NNILQR_REAL_DATA")
    return Path(env) if env else _DEFAULT_REAL


# ============================================================================ geometry pieces
@dataclass(frozen=True)
class Clothoid:
    """A piece whose curvature goes linearly from ``k0`` to ``k1`` (1/m, left positive) over
    ``length`` m: a straight (k0 = k1 = 0), an arc (k0 = k1) or a clothoid."""

    length: float
    k0: float
    k1: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length) and self.length > 0):
            raise ValueError(f"Clothoid: length must be > 0 m, got {self.length!r}")
        if not (math.isfinite(self.k0) and math.isfinite(self.k1)):
            raise ValueError(f"Clothoid: k0, k1 must be finite, got {self.k0!r}, {self.k1!r}")

    def local(self, ds: float) -> tuple[NDArray, NDArray, NDArray]:
        """Samples (s, heading, curvature) [n], heading relative to the entry heading."""
        n = max(math.ceil(self.length / ds), 2)
        s = np.linspace(0.0, self.length, n + 1)
        kappa = self.k0 + (self.k1 - self.k0) * s / self.length
        th = self.k0 * s + 0.5 * (self.k1 - self.k0) * s**2 / self.length
        return s, th, kappa


def Straight(length: float) -> Clothoid:
    """A straight piece of ``length`` m."""
    return Clothoid(length, 0.0, 0.0)


def Arc(length: float, curvature: float) -> Clothoid:
    """A circular arc of ``length`` m and signed ``curvature`` 1/m."""
    return Clothoid(length, curvature, curvature)


@dataclass(frozen=True)
class Sine:
    """The sinusoid y = amplitude sin(2 pi x / wavelength) over ``periods`` periods, entered at
    its inflection at x = 0 (so it joins a straight on the inflection tangent)."""

    amplitude: float
    wavelength: float
    periods: float

    def __post_init__(self) -> None:
        for name in ("amplitude", "wavelength", "periods"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"Sine: {name} must be > 0, got {val!r}")

    def local(self, ds: float) -> tuple[NDArray, NDArray, NDArray]:
        """Samples (s, heading, curvature) [n] relative to the entry heading."""
        k = 2 * math.pi / self.wavelength
        a = self.amplitude
        xs = np.linspace(0.0, self.periods * self.wavelength, 200_001)
        d1 = a * k * np.cos(k * xs)
        d2 = -a * k * k * np.sin(k * xs)
        sp = np.sqrt(1.0 + d1 * d1)
        s_of_x = cumulative_simpson(sp, x=xs, initial=0.0)
        n = max(math.ceil(s_of_x[-1] / ds), 2)
        s = np.linspace(0.0, s_of_x[-1], n + 1)
        x = np.interp(s, s_of_x, xs)
        d1 = a * k * np.cos(k * x)
        d2 = -a * k * k * np.sin(k * x)
        th = np.arctan(d1) - math.atan(a * k)
        kappa = d2 / (1.0 + d1 * d1) ** 1.5
        return s, th, kappa


Piece = Clothoid | Sine


def _build(
    pieces: Sequence[Piece], ds: float = _FINE_DS, heading0: float = 0.0
) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """Chain pieces from the origin at ``heading0`` -> (s, x, y, heading, curvature) [n]."""
    s_all, th_all, k_all = [np.zeros(1)], [np.array([heading0])], [np.zeros(1)]
    s0, th0 = 0.0, heading0
    for i, p in enumerate(pieces):
        s, th, kappa = p.local(ds)
        if i == 0:
            k_all[0] = kappa[:1].copy()
        s_all.append(s0 + s[1:])
        th_all.append(th0 + th[1:])
        k_all.append(kappa[1:])
        s0 += float(s[-1])
        th0 += float(th[-1])
    s = np.concatenate(s_all)
    th = np.concatenate(th_all)
    kappa = np.concatenate(k_all)
    x = cumulative_simpson(np.cos(th), x=s, initial=0.0)
    y = cumulative_simpson(np.sin(th), x=s, initial=0.0)
    return s, x, y, th, kappa


# ============================================================================ specs
@dataclass(frozen=True)
class Glitch:
    """A GPS speed glitch on a recorded reference: fixes taken within ``duration`` s centred at
    ``time`` s after the start report ``speed`` m/s (the paper's eight: 0.8 m/s near 25 s)."""

    time: float = 25.0
    speed: float = 0.8
    duration: float = 0.4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time) and self.time >= 0):
            raise ValueError(f"Glitch: time must be >= 0 s, got {self.time!r}")
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"Glitch: speed must be >= 0 m/s, got {self.speed!r}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"Glitch: duration must be > 0 s, got {self.duration!r}")


@dataclass(frozen=True)
class TrackSpec:
    """One ideal track of the library.

    Attributes:
        name: registry key, ``<vehicle>-<shape>``.
        vehicle: the name of the vehicle that drives it (``nnilqr.vehicles.get``).
        description: one line on the geometry and speeds (estimates, see the module docstring).
        pieces: the geometry, chained from the origin at heading ``heading0``.
        closed: the geometry is a loop (it returns to its start pose).
        laps: laps driven in one recorded run (closed tracks; 1 for open ones).
        v_cruise: m/s, intended speed on straights.
        a_lat: m/s^2, lateral acceleration limit that sets the speed in curves.
        a_accel: m/s^2, acceleration limit of the profile.
        a_decel: m/s^2, deceleration limit of the profile.
        glitch: the track's GPS speed glitch, applied when ``record_reference(glitch=True)``.
        heading0: rad, heading at the start.
    """

    name: str
    vehicle: str
    description: str
    pieces: tuple[Piece, ...]
    closed: bool
    v_cruise: float
    a_lat: float
    a_accel: float
    a_decel: float
    laps: int = 1
    glitch: Glitch | None = None
    heading0: float = 0.0

    def __post_init__(self) -> None:
        if self.vehicle not in vehicles.names():
            raise ValueError(
                f"TrackSpec {self.name!r}: vehicle must be a built-in vehicle "
                f"({', '.join(vehicles.names())}), got {self.vehicle!r}"
            )
        for name in ("v_cruise", "a_lat", "a_accel", "a_decel"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"TrackSpec {self.name!r}: {name} must be > 0, got {val!r}")
        if not (isinstance(self.laps, int) and self.laps >= 1):
            raise ValueError(f"TrackSpec {self.name!r}: laps must be an int >= 1")
        if self.laps > 1 and not self.closed:
            raise ValueError(f"TrackSpec {self.name!r}: laps > 1 needs a closed track")
        if not self.pieces:
            raise ValueError(f"TrackSpec {self.name!r}: no geometry pieces")


@dataclass(frozen=True)
class RealReferenceSpec:
    """A real driven reference in ../shared/data/real.

    Attributes:
        name: registry key.
        vehicle: the vehicle that drove it.
        description: one line.
        pattern: file glob relative to the real-data folder.
        coords: ``"utm14"`` (easting/northing, UTM zone 14N), ``"latlon"`` (degrees), ``"xy"``
            (local metres) or ``"odom"`` (no positions: the path is dead-reckoned from the
            speed ``v``, yaw rate ``w`` and time ``t`` columns, starting at the origin heading
            east).
        header: the file has a header row (else columns are ``columns``).
        columns: column names when there is no header.
        x, y, v: column names of the two coordinates and the speed.
        w, t: ``"odom"``: column names of the yaw rate (rad/s) and the time (s).
        gps_sigma: m, white position noise assumed by the spline fit.
        min_speed: m/s, rows slower than this are dropped (stand-still, reversing) and counted.
        outer: a track's outer boundary (file glob; ``pattern`` is then the inner one, both
            headerless ``x, y`` in local metres): the reference is the centreline between the
            boundaries, driven once from rest to rest with the speed profile of ``v_cruise``
            and ``a_lat`` (:func:`centreline_reference`); ``v`` is then unused.
        v_cruise: m/s, cruise speed of a centreline reference.
        a_lat: m/s^2, lateral acceleration that caps its speed in curves.
    """

    name: str
    vehicle: str
    description: str
    pattern: str
    coords: str
    header: bool
    x: str
    y: str
    v: str
    columns: tuple[str, ...] = ()
    gps_sigma: float = 0.05
    min_speed: float = 0.3
    outer: str | None = None
    v_cruise: float = 15.0
    a_lat: float = 4.0
    w: str = ""
    t: str = ""


def _lane_change(offset: float, length: float) -> tuple[Clothoid, ...]:
    """Four clothoids (left in, left out, right in, right out) shifting the path sideways by
    ~``offset`` m over ``length`` m; the peak curvature solves the offset for small angles."""
    q = length / 4
    # small-angle lateral offset of the 4-clothoid S: offset = 2 kappa q^2 (computed exactly
    # by integration in the tests; ~1 % off for these angles)
    kappa = offset / (2 * q * q)
    return (
        Clothoid(q, 0, kappa),
        Clothoid(q, kappa, 0),
        Clothoid(q, 0, -kappa),
        Clothoid(q, -kappa, 0),
    )


def _turn(angle: float, radius: float, transition: float) -> tuple[Clothoid, ...]:
    """A turn by ``angle`` rad (left positive) on an arc of ``radius`` m with clothoid entry and
    exit of ``transition`` m each."""
    k = math.copysign(1.0 / radius, angle)
    arc = abs(angle) * radius - transition
    if arc <= 0:
        raise ValueError(f"turn: transition {transition} m too long for {angle} rad at R={radius}")
    return (Clothoid(transition, 0.0, k), Arc(arc, k), Clothoid(transition, k, 0.0))


def _eight(radius: float, transition: float, crossing: float) -> tuple[tuple[Clothoid, ...], float]:
    """Pieces of a figure eight starting at its crossing, heading ``crossing / 2`` rad, and that
    heading. Right lobe clockwise, then the mirrored left lobe; the straight through the
    crossing is solved so that each lobe returns to the crossing."""
    alpha = crossing / 2
    turn = _turn(-(math.pi + 2 * alpha), radius, transition)
    _, _, y, _, _ = _build(turn, heading0=alpha)
    straight = -float(y[-1]) / (2 * math.sin(alpha))
    lobe_r = (Straight(straight), *turn, Straight(straight))
    lobe_l = (
        Straight(straight),
        *_turn(math.pi + 2 * alpha, radius, transition),
        Straight(straight),
    )
    return (*lobe_r, *lobe_l), alpha


def _combination(
    straights: tuple[float, float, float, float],
    lane: tuple[float, float],
    tight: float,
    wide: float,
    transition: float,
) -> tuple[Clothoid, ...]:
    """Half a combination loop (heading change pi), to be driven twice."""
    a, b, c, d = straights
    half = (
        Straight(a),
        *_lane_change(*lane),
        Straight(b),
        *_turn(math.pi / 2, tight, transition),
        Straight(c),
        *_turn(math.pi / 2, wide, transition),
        Straight(d),
    )
    return half + half


def _make_tracks() -> dict[str, TrackSpec]:
    gem = {"vehicle": "gem", "a_lat": 2.5, "a_accel": 0.6, "a_decel": 1.0}
    wart = {"vehicle": "warthog", "a_lat": 0.8, "a_accel": 0.5, "a_decel": 0.8}
    half_oval = (Straight(30.0), *_turn(math.pi, 20.0, 10.0), Straight(30.0))
    eight, alpha = _eight(25.0, 8.0, math.pi / 2)
    snake = (Straight(40.0), Sine(6.0, 70.0, 3.0), Straight(40.0))
    specs = [
        TrackSpec(
            "gem-circle",
            description="circle R = 30 m, 2 laps CCW, 8 m/s",
            pieces=(Arc(2 * math.pi * 30.0, 1 / 30.0),),
            closed=True,
            laps=2,
            v_cruise=8.0,
            **gem,
        ),
        TrackSpec(
            "gem-oval",
            description="stadium: 60 m straights, R = 20 m turns, 9 m/s (7.1 in the turns)",
            pieces=half_oval + half_oval,
            closed=True,
            v_cruise=9.0,
            **gem,
        ),
        TrackSpec(
            "gem-snake",
            description="sinusoid 6 m x 70 m, 3 periods, 40 m lead-in/out, "
            "8 m/s (7.2 at the peaks)",
            pieces=snake,
            closed=False,
            heading0=0.0,
            v_cruise=8.0,
            **gem,
        ),
        TrackSpec(
            "gem-eight",
            description="figure eight of two R = 25 m lobes crossing at 90 "
            "deg, 8 m/s (7.9 in the lobes); GPS speed glitch option",
            pieces=eight,
            closed=True,
            heading0=alpha,
            v_cruise=8.0,
            glitch=Glitch(25.0, 0.8, 0.4),
            **gem,
        ),
        TrackSpec(
            "gem-combination",
            description="straights, 3.5 m lane changes, 90 deg turns "
            "of R = 15 m and 30 m, 9 m/s (6.1 in the tight turns)",
            pieces=_combination((40.0, 20.0, 15.0, 10.0), (3.5, 40.0), 15.0, 30.0, 8.0),
            closed=True,
            v_cruise=9.0,
            **gem,
        ),
        TrackSpec(
            "warthog-combination",
            description="straights, 2 m lane changes, 90 deg "
            "turns of R = 12 m and 18 m, 3.5 m/s (3.1 in the tight turns)",
            pieces=_combination((20.0, 10.0, 8.0, 6.0), (2.0, 20.0), 12.0, 18.0, 4.0),
            closed=True,
            v_cruise=3.5,
            **wart,
        ),
    ]
    return {s.name: s for s in specs}


#: the paper's six references as ideal tracks, by name
TRACKS: Mapping[str, TrackSpec] = _make_tracks()

#: real driven references in ../shared/data/real, by name
REAL_REFERENCES: Mapping[str, RealReferenceSpec] = {
    r.name: r
    for r in (
        RealReferenceSpec(
            "rellis-loop",
            "warthog",
            "RELLIS campus, human-driven Warthog waypoints (UTM 14N): 2,135 points, 1.3 km of "
            "overlapping laps, up to 4 m/s",
            "warthog_rellis/env_ranger__real_waypoints*.csv",
            "utm14",
            header=False,
            columns=("x", "y", "th", "v", "z"),
            x="x",
            y="y",
            v="v",
        ),
        RealReferenceSpec(
            "rellis-hangar",
            "warthog",
            "RELLIS hangar, human-driven Warthog waypoints (UTM 14N): 138 points, ~80 m, 1.6 m/s",
            "warthog_rellis/warthog_real__new_hanger_waypoints*.csv",
            "utm14",
            header=True,
            x="x",
            y="y",
            v="v",
        ),
        *(
            RealReferenceSpec(
                f"warthog-tamu-odom-{k}",
                "warthog",
                f"TAMU Warthog run {k} (2020-01-21), the path dead-reckoned from its 20 Hz wheel "
                f"odometry: {length}, up to 4 m/s{note}",
                f"warthog_tamu/warthog_odom_{k}__*.csv",
                "odom",
                header=True,
                x="",
                y="",
                v="v",
                w="w",
                t="t",
            )
            for k, length, note in (
                (3, "~276 m", " (warthog_odom_2 is its first 85 s)"),
                (4, "~92 m", ""),
            )
        ),
        RealReferenceSpec(
            "lvms-centreline",
            "iac",
            "Las Vegas Motor Speedway, the centreline between the deep-dynamics data set's "
            "inner and outer bounds: one 2.47 km lap from rest to rest, 15 m/s cruise",
            "car_iac_deepdynamics/lvms_inner_bound.csv",
            "xy",
            header=False,
            columns=("x", "y"),
            x="x",
            y="y",
            v="",
            outer="car_iac_deepdynamics/lvms_outer_bound.csv",
        ),
        RealReferenceSpec(
            "gem-tamu-path",
            "gem",
            "TAMU GEM e6 GPS log (lat/lon, 30 Hz rows, 5 Hz fixes): the car's own driven path",
            "gem_tamu/dynamics_data__*.csv",
            "latlon",
            header=True,
            x="x",
            y="y",
            v="vel",
        ),
    )
}


def list_tracks(vehicle: str | None = None) -> list[str]:
    """Names of the ideal tracks and real references (optionally of one vehicle), sorted."""
    names = [n for n, s in TRACKS.items() if vehicle in (None, s.vehicle)]
    names += [n for n, s in REAL_REFERENCES.items() if vehicle in (None, s.vehicle)]
    return sorted(names)


def _unknown(name: str) -> ValueError:
    return ValueError(f"unknown track {name!r}; known: {', '.join(list_tracks())}")


def _resolve(name: str, vehicle: str | None = None) -> str:
    """Full registry name: ``name`` itself, or ``<vehicle>-<name>`` ("eight" with gem)."""
    if name in TRACKS or name in REAL_REFERENCES:
        full = name
    elif vehicle is not None and f"{vehicle}-{name}" in TRACKS:
        full = f"{vehicle}-{name}"
    else:
        raise _unknown(name)
    spec = TRACKS.get(full) or REAL_REFERENCES[full]
    if vehicle is not None and spec.vehicle != vehicle:
        raise ValueError(f"track {full!r} is a {spec.vehicle} reference, not {vehicle}")
    return full


# ============================================================================ ideal path
@dataclass(frozen=True, eq=False)
class IdealPath:
    """An ideal track sampled every ~0.1 m of arc length.

    Attributes:
        s, x, y, heading, curvature, speed: [n] arc length (m), position (m), heading (rad,
            continuous), curvature (1/m, left positive), the intended speed (m/s).
        closed: the geometry is a loop (closed paths: the last sample equals the first).
        lap_length: m, length of one lap (closed) or of the path (open).
        name: the track.
    """

    s: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]
    curvature: NDArray[np.float64]
    speed: NDArray[np.float64]
    closed: bool
    lap_length: float
    name: str

    @property
    def length(self) -> float:
        """Arc length of the sampled path (all laps) (m)."""
        return float(self.s[-1])


def speed_profile(
    s: NDArray[np.float64],
    curvature: NDArray[np.float64],
    v_cruise: float,
    a_lat: float,
    a_accel: float,
    a_decel: float,
    v_start: float | None = 0.0,
    v_end: float | None = 0.0,
) -> NDArray[np.float64]:
    """Speed profile [n] over arc length ``s [n]`` for ``curvature [n]``: the cruise speed
    capped at sqrt(a_lat / |kappa|), then a forward (acceleration) and a backward (deceleration)
    pass. ``v_start`` / ``v_end``: speed at the ends (None: free)."""
    v = np.minimum(v_cruise, np.sqrt(a_lat / np.maximum(np.abs(curvature), 1e-12)))
    ds = np.diff(s)
    if v_start is not None:
        v[0] = min(v[0], v_start)
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * a_accel * ds[i - 1]))
    if v_end is not None:
        v[-1] = min(v[-1], v_end)
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a_decel * ds[i]))
    return v


@lru_cache(maxsize=32)
def _geometry(name: str) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    spec = TRACKS[name]
    s, x, y, th, k = _build(spec.pieces, heading0=spec.heading0)
    n = max(round(s[-1] / _PATH_DS), 8)
    idx = np.round(np.linspace(0, len(s) - 1, n + 1)).astype(int)
    out = tuple(a[idx] for a in (s, x, y, th, k))
    for a in out:
        a.setflags(write=False)
    return out  # type: ignore[return-value]


def ideal_geometry(name: str, laps: int | None = None, steady: bool = False) -> IdealPath:
    """The ideal track ``name`` sampled every ~0.1 m, with its speed profile.

    Args:
        name: a key of :data:`TRACKS`.
        laps: laps to unroll (closed tracks; default the spec's ``laps``).
        steady: the periodic cruise profile of one lap (no start from rest, no stop) instead
            of a run from rest to rest; needs a closed track, ignores ``laps``.

    Returns:
        The :class:`IdealPath`.

    Raises:
        ValueError: unknown name (listing the known ones), laps on an open track.
    """
    if name not in TRACKS:
        raise _unknown(name)
    spec = TRACKS[name]
    s1, x1, y1, th1, k1 = _geometry(name)
    lap = float(s1[-1])
    if steady:
        if not spec.closed:
            raise ValueError(f"{name}: steady needs a closed track")
        laps = 1
    n_laps = spec.laps if laps is None else laps
    if n_laps != 1 and not spec.closed:
        raise ValueError(f"{name}: laps = {n_laps} on an open track")
    if not (isinstance(n_laps, int) and n_laps >= 1):
        raise ValueError(f"{name}: laps must be an int >= 1, got {n_laps!r}")
    turning = float(th1[-1] - th1[0])
    parts = [(s1 + i * lap, th1 + i * turning) for i in range(n_laps)]
    s = np.concatenate([parts[0][0]] + [p[0][1:] for p in parts[1:]])
    th = np.concatenate([parts[0][1]] + [p[1][1:] for p in parts[1:]])
    x = np.concatenate([x1] + [x1[1:]] * (n_laps - 1))
    y = np.concatenate([y1] + [y1[1:]] * (n_laps - 1))
    k = np.concatenate([k1] + [k1[1:]] * (n_laps - 1))
    prof = (spec.v_cruise, spec.a_lat, spec.a_accel, spec.a_decel)
    if steady:
        # the periodic profile: middle lap of three, free ends
        s3 = np.concatenate([s1, s1[1:] + lap, s1[1:] + 2 * lap])
        k3 = np.concatenate([k1, k1[1:], k1[1:]])
        v3 = speed_profile(s3, k3, *prof, v_start=None, v_end=None)
        m = len(s1) - 1
        v = v3[m : 2 * m + 1].copy()
    else:
        v = speed_profile(s, k, *prof)
    return IdealPath(s, x, y, th, k, v, spec.closed, lap, name)


def ideal_path(
    name: str, ds: float = 0.5, laps: int | None = None, steady: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The ideal track as ``(x, y, v)`` arrays [n], sampled every ~``ds`` m (closed and
    ``steady``: one lap without the repeated end point, ready for
    ``Reference.from_xy(x, y, v, closed=True)``). See :func:`ideal_geometry`."""
    if not (math.isfinite(ds) and ds > 0):
        raise ValueError(f"ideal_path: ds must be > 0 m, got {ds!r}")
    g = ideal_geometry(name, laps=laps, steady=steady)
    n = max(round(g.length / ds), 4)
    s = np.linspace(0.0, g.length, n + 1)
    if steady:
        s = s[:-1]
    return (np.interp(s, g.s, g.x), np.interp(s, g.s, g.y), np.interp(s, g.s, g.speed))


# ============================================================================ the driver
@dataclass(frozen=True)
class DriverConfig:
    """The simulated human driver (all values are estimates of a calm, attentive driver).

    Attributes:
        reaction_delay: s, age of the state the driver acts on.
        lookahead_time: s, pure-pursuit look-ahead distance = lookahead_time * speed ...
        lookahead_min, lookahead_max: m, ... clipped to this range.
        preview: s, the speed intent is read this far ahead on the profile (anticipation).
        speed_kp: 1/s, speed-loop proportional gain (acceleration per m/s of error).
        speed_ki: 1/s^2, speed-loop integral gain.
        integral_limit: m/s, bound of the speed-loop integrator state.
        steer_gain: 1/s, GEM: steering-rate command per rad of road-wheel angle error.
        wheelbase: m, GEM: the wheelbase the driver steers by (pure pursuit).
        pursuit_offset: m, the pure-pursuit point lies this far behind the state's x, y (the
            GEM's rear axle is 1.575 m behind its centre of gravity).
        yaw_gain: Warthog: the driver's guess of yaw-rate response / command (feedforward).
        yaw_kp, yaw_ki: Warthog: PI gains on the yaw-rate error (-, 1/s).
        yaw_integral_limit: rad/s, bound of the yaw-rate integrator.
        wobble_steer: rad (GEM road-wheel angle) or 1/m (Warthog curvature) RMS of the human
            wobble on the steering intent; wobble_speed: m/s RMS on the speed intent.
        wobble_tau: s, correlation time of the wobble (Ornstein-Uhlenbeck).
        pedal_map: GEM: (acceleration m/s^2, pedal) pairs the driver believes, increasing.
        brake_gain: GEM: deceleration (m/s^2) the driver expects per unit brake.
        coast_decel: GEM: deceleration (m/s^2) the driver expects with the pedal released.
    """

    reaction_delay: float = 0.2
    lookahead_time: float = 0.7
    lookahead_min: float = 4.0
    lookahead_max: float = 12.0
    preview: float = 0.4
    speed_kp: float = 2.0
    speed_ki: float = 0.3
    integral_limit: float = 2.0
    steer_gain: float = 6.0
    wheelbase: float = 3.5
    pursuit_offset: float = 1.575
    yaw_gain: float = 0.25
    yaw_kp: float = 2.0
    yaw_ki: float = 4.0
    yaw_integral_limit: float = 1.0
    wobble_steer: float = math.radians(0.2)
    wobble_speed: float = 0.05
    wobble_tau: float = 1.5
    pedal_map: tuple[tuple[float, float], ...] = (
        (-0.3, 0.209),
        (-0.15, 0.3),
        (0.45, 0.4),
        (0.8, 0.5),
        (1.2, 0.6),
        (2.5, 1.0),
    )
    brake_gain: float = 4.4
    coast_decel: float = 0.3

    def __post_init__(self) -> None:
        nonneg = (
            "pursuit_offset",
            "reaction_delay",
            "preview",
            "speed_kp",
            "speed_ki",
            "yaw_kp",
            "yaw_ki",
            "wobble_steer",
            "wobble_speed",
            "coast_decel",
        )
        pos = (
            "lookahead_time",
            "lookahead_min",
            "lookahead_max",
            "integral_limit",
            "steer_gain",
            "wheelbase",
            "yaw_gain",
            "yaw_integral_limit",
            "wobble_tau",
            "brake_gain",
        )
        for name in nonneg:
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"DriverConfig: {name} must be finite and >= 0, got {val!r}")
        for name in pos:
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"DriverConfig: {name} must be finite and > 0, got {val!r}")
        if self.lookahead_min > self.lookahead_max:
            raise ValueError("DriverConfig: lookahead_min > lookahead_max")
        acc = [a for a, _ in self.pedal_map]
        ped = [p for _, p in self.pedal_map]
        if len(acc) < 2 or np.any(np.diff(acc) <= 0) or np.any(np.diff(ped) < 0):
            raise ValueError("DriverConfig: pedal_map must be >= 2 increasing (accel, pedal)")


def default_driver(vehicle: str) -> DriverConfig:
    """The driver used for ``vehicle``'s recordings: :class:`DriverConfig` with the vehicle
    definition's overrides (``VehicleDef.driver``; the Warthog's: shorter look-ahead, slower)."""
    return DriverConfig(**dict(vehicles.get(vehicle).driver))


class HumanDriver:
    """Pure pursuit + PI speed loop with a reaction delay and seeded wobble (see module doc).

    Args:
        path: the ideal path to follow (its ``speed`` is the speed intent).
        spec: the plant's :class:`~nnilqr.vehicles.base.VehicleSpec` (dt, control names,
            bounds); the control names pick the command mapping.
        state_names: names of the plant's true state ``[p]`` (needs x, y, heading, v; the
            GEM mapping uses ``steer`` when present, the Warthog one ``w``).
        config: the driver's parameters.
        seed: seeds the wobble.
    """

    def __init__(
        self,
        path: IdealPath,
        spec: Any,
        state_names: Sequence[str],
        config: DriverConfig | None = None,
        seed: int | None = 0,
    ) -> None:
        self.path = path
        self.spec = spec
        self.config = DriverConfig() if config is None else config
        names = tuple(state_names)
        missing = [n for n in ("x", "y", "heading", "v") if n not in names]
        if missing:
            raise ValueError(f"HumanDriver: the plant's state_names {names} lack {missing}")
        self._i = {n: names.index(n) for n in names}
        controls = tuple(spec.control_names)
        if controls == ("throttle", "brake", "steer_rate_cmd"):
            self.mode = "pedals"
        elif controls == ("v_cmd", "w_cmd"):
            self.mode = "velocity"
        else:
            raise ValueError(
                f"HumanDriver: no command mapping for controls {controls}; known: "
                "(throttle, brake, steer_rate_cmd) and (v_cmd, w_cmd)"
            )
        if self.mode == "velocity" and "w" not in names:
            raise ValueError(f"HumanDriver: a (v_cmd, w_cmd) plant must report 'w'; has {names}")
        self.dt = float(spec.dt)
        self._lo = np.asarray(spec.lower, float)
        self._hi = np.asarray(spec.upper, float)
        self._rng = np.random.default_rng(seed)
        self._delay = round(self.config.reaction_delay / self.dt)
        self._seen: deque[NDArray] = deque(maxlen=self._delay + 2)
        self._idx = 0
        self._int_v = 0.0
        self._int_w = 0.0
        self._steer_est = 0.0
        self._wob = np.zeros(2)
        self._dv_ds = np.gradient(path.speed, path.s)

    @property
    def s(self) -> float:
        """Arc length of the driver's current projection on the path (m)."""
        return float(self.path.s[self._idx])

    def _project(self, x: float, y: float) -> int:
        """Nearest path sample within a window ahead of / behind the last one (never jumps to
        another branch of a self-crossing path)."""
        p = self.path
        ds = float(p.s[1] - p.s[0])
        back, ahead = int(2.0 / ds), int(8.0 / ds)
        lo, hi = max(self._idx - back, 0), min(self._idx + ahead, len(p.s) - 1)
        d2 = (p.x[lo : hi + 1] - x) ** 2 + (p.y[lo : hi + 1] - y) ** 2
        return lo + int(np.argmin(d2))

    def command(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """The command ``[m]`` (within the plant's bounds) for the true state ``[p]`` now;
        the driver acts on the state ``reaction_delay`` ago."""
        cfg, p = self.config, self.path
        self._seen.append(np.asarray(state, float))
        seen = self._seen[0]
        x, y = seen[self._i["x"]], seen[self._i["y"]]
        th, v = seen[self._i["heading"]], seen[self._i["v"]]
        if len(self._seen) > self._delay + 1:
            # the driver anticipates: the pose perceived `reaction_delay` ago is dead-reckoned
            # over the delay with the perceived speed and turn rate
            seen = self._seen[1]
            x, y = seen[self._i["x"]], seen[self._i["y"]]
            th_new, v = seen[self._i["heading"]], seen[self._i["v"]]
            w = wrap_angle(th_new - th) / self.dt
            tau = self._delay * self.dt
            mid = th_new + 0.5 * w * tau
            x, y, th = x + v * tau * math.cos(mid), y + v * tau * math.sin(mid), th_new + w * tau
        self._idx = self._project(x, y)
        x = x - cfg.pursuit_offset * math.cos(th)
        y = y - cfg.pursuit_offset * math.sin(th)
        # wobble: Ornstein-Uhlenbeck, exact discretisation
        a = math.exp(-self.dt / cfg.wobble_tau)
        self._wob = a * self._wob + math.sqrt(1 - a * a) * self._rng.standard_normal(2)
        ds = float(p.s[1] - p.s[0])
        ld = min(max(cfg.lookahead_time * max(v, 0.0), cfg.lookahead_min), cfg.lookahead_max)
        j = min(self._idx + round(ld / ds), len(p.s) - 1)
        tx, ty = p.x[j] - x, p.y[j] - y
        if j == len(p.s) - 1:  # past the end: aim along the final tangent
            ext = ld - (p.s[-1] - p.s[self._idx])
            tx += ext * math.cos(p.heading[-1])
            ty += ext * math.sin(p.heading[-1])
        dist = max(math.hypot(tx, ty), 1e-3)
        alpha = wrap_angle(math.atan2(ty, tx) - th)
        kappa = 2.0 * math.sin(alpha) / dist
        # speed intent with preview, feedforward acceleration from the profile's slope
        k_prev = min(self._idx + round(cfg.preview * max(v, 0.0) / ds), len(p.s) - 1)
        v_tgt = max(float(p.speed[k_prev]) + cfg.wobble_speed * self._wob[1], 0.0)
        a_ff = v_tgt * float(self._dv_ds[k_prev])
        e = v_tgt - v
        done = self._idx >= len(p.s) - 1 or (p.s[-1] - p.s[self._idx] < 0.5 and v < 0.3)
        if self.mode == "pedals":
            u = self._pedals(self._seen[-1], v, e, a_ff, kappa, done)
        else:
            u = self._velocity(self._seen[-1], v, v_tgt, e, kappa, done)
        return np.clip(u, self._lo, self._hi)

    def _pedals(
        self, now: NDArray, v: float, e: float, a_ff: float, kappa: float, done: bool
    ) -> NDArray[np.float64]:
        """GEM mapping; ``now`` is the current state (the driver feels the wheel at once)."""
        cfg = self.config
        self._int_v = min(max(self._int_v + e * self.dt, -cfg.integral_limit), cfg.integral_limit)
        a_cmd = a_ff + cfg.speed_kp * e + cfg.speed_ki * self._int_v
        acc, ped = zip(*cfg.pedal_map, strict=True)
        if done:
            pedal, brake = ped[0], 1.0
        elif a_cmd >= -cfg.coast_decel:
            pedal, brake = float(np.interp(a_cmd, acc, ped)), 0.0
        else:
            pedal, brake = ped[0], min((-a_cmd - cfg.coast_decel) / cfg.brake_gain, 1.0)
        delta_tgt = math.atan(cfg.wheelbase * kappa) + cfg.wobble_steer * self._wob[0]
        if "steer" in self._i:
            delta = now[self._i["steer"]]
        else:  # the driver's own idea of where the wheel is
            delta = self._steer_est
        rate = cfg.steer_gain * (delta_tgt - delta)
        rate = min(max(rate, self._lo[2]), self._hi[2])
        self._steer_est += rate * self.dt
        return np.array([pedal, brake, rate])

    def _velocity(
        self, now: NDArray, v: float, v_tgt: float, e: float, kappa: float, done: bool
    ) -> NDArray[np.float64]:
        """Warthog mapping; the yaw-rate loop acts on the current state (felt at once)."""
        cfg = self.config
        if done:
            return np.zeros(2)
        self._int_v = min(max(self._int_v + e * self.dt, -cfg.integral_limit), cfg.integral_limit)
        v_cmd = v_tgt + cfg.speed_kp * e + cfg.speed_ki * self._int_v
        w_des = max(v, 0.0) * (kappa + cfg.wobble_steer * self._wob[0])
        ew = w_des - now[self._i["w"]]
        self._int_w = min(
            max(self._int_w + ew * self.dt, -cfg.yaw_integral_limit), cfg.yaw_integral_limit
        )
        w_cmd = w_des / cfg.yaw_gain + cfg.yaw_kp * ew + cfg.yaw_ki * self._int_w
        return np.array([v_cmd, w_cmd])

    def finished(self, state: NDArray[np.float64]) -> bool:
        """True once the vehicle has stopped at (or passed) the end of the path."""
        p = self.path
        x, y, v = (state[self._i[n]] for n in ("x", "y", "v"))
        rem = p.s[-1] - p.s[self._project(x, y)]
        return bool(rem < 1.0 and abs(v) < 0.05) or bool(rem <= 0.0)


# ============================================================================ recording
@dataclass(frozen=True, eq=False)
class Recording:
    """One recorded run.

    Attributes:
        name: the track.
        reference: the fitted reference.
        path: the ideal path that was driven.
        t: [T] s, time of each control step; states: [T, p] true states; commands: [T, m].
        fixes: [M, 4] recorded GPS fixes (t, x, y, v) that went into the fit (after the
            glitch, if any).
        glitched: [M] bool, fixes whose speed the glitch replaced.
    """

    name: str
    reference: Reference
    path: IdealPath
    t: NDArray[np.float64]
    states: NDArray[np.float64]
    commands: NDArray[np.float64]
    fixes: NDArray[np.float64]
    glitched: NDArray[np.bool_]


def default_plant(vehicle: str) -> Plant:
    """A fresh plant of ``vehicle`` with its default parameters (``VehicleDef.plant``)."""
    return vehicles.get(vehicle).plant()[0]


def record_run(
    name: str,
    plant: Plant,
    seed: int = 0,
    gps: GpsConfig | None = None,
    glitch: bool = False,
    closed: bool = False,
    driver: DriverConfig | None = None,
    gps_sigma: float | None = None,
    min_spacing: float = 0.5,
) -> Recording:
    """Drive ``plant`` around track ``name`` with the simulated human and record it.

    Args:
        name: a key of :data:`TRACKS`.
        plant: any :class:`~nnilqr.vehicles.base.Plant` of the track's vehicle.
        seed: seeds the plant, the driver's wobble and the GPS.
        gps: the GPS model (default :class:`GpsConfig`()).
        glitch: apply the track's GPS speed glitch (only tracks that have one).
        closed: closed tracks only: drive a warm-up lap, record the next lap at the steady
            profile and return a closed reference; default: one run from rest to rest over
            the spec's laps (an open reference).
        driver: the driver (default :func:`default_driver` of the vehicle).
        gps_sigma: m, white noise the spline fit assumes (default: the GPS's white_sigma: the
            fit removes the fix-to-fix noise; the slowly varying offset stays in the
            reference, as it does in a real recording).
        min_spacing: m, a fix is recorded when it is this far from the last recorded one (a
            waypoint recorder; stand-still fixes are not repeated).

    Returns:
        The :class:`Recording` (``.reference`` is the fitted Reference).

    Raises:
        ValueError: unknown track, a plant of another vehicle, glitch on a track without one,
            closed on an open track.
        RuntimeError: the driver did not reach the end in 3x the planned time.
    """
    if name not in TRACKS:
        raise _unknown(name)
    spec = TRACKS[name]
    if plant.spec.name != spec.vehicle:
        raise ValueError(f"{name} is a {spec.vehicle} track; got a {plant.spec.name} plant")
    if glitch and spec.glitch is None:
        with_glitch = [n for n, s in TRACKS.items() if s.glitch is not None]
        raise ValueError(f"{name} has no GPS glitch; tracks with one: {with_glitch}")
    if closed and not spec.closed:
        raise ValueError(f"{name} is open: closed=True needs a closed track")
    if not (math.isfinite(min_spacing) and min_spacing >= 0):
        raise ValueError(f"min_spacing must be >= 0 m, got {min_spacing!r}")
    gps_cfg = GpsConfig() if gps is None else gps
    if closed:
        base = ideal_geometry(name, laps=3)
        lap = base.lap_length
        steady = ideal_geometry(name, steady=True)
        v = base.speed.copy()
        v_lap = np.interp(np.mod(base.s, lap), steady.s, steady.speed)
        # rest -> steady over the warm-up lap, steady over lap 2, stop in lap 3
        start = speed_profile(
            base.s,
            base.curvature,
            spec.v_cruise,
            spec.a_lat,
            spec.a_accel,
            spec.a_decel,
            v_start=0.0,
            v_end=None,
        )
        v = np.minimum(start, v_lap)
        stop_at = 2 * lap + 0.3 * lap
        tail = np.sqrt(2 * spec.a_decel * np.maximum(stop_at - base.s, 0.0))
        v = np.minimum(v, tail)
        keep = base.s <= stop_at
        path = dataclasses.replace(
            base,
            **{k: getattr(base, k)[keep] for k in ("s", "x", "y", "heading", "curvature")},
            speed=v[keep],
        )
    else:
        path = ideal_geometry(name)
    drv = HumanDriver(
        path, plant.spec, plant.state_names, driver or default_driver(spec.vehicle), seed=seed
    )
    sensor = Gps(gps_cfg, seed)
    names = tuple(plant.state_names)
    x0 = np.zeros(len(names))
    x0[names.index("x")], x0[names.index("y")] = path.x[0], path.y[0]
    x0[names.index("heading")] = path.heading[0]
    state = np.asarray(plant.reset(seed=seed, state=x0), float)
    ix, iy, ih, iv = (names.index(n) for n in ("x", "y", "heading", "v"))
    dt = float(plant.spec.dt)
    planned = float(
        np.sum(np.diff(path.s) / np.maximum(0.5 * (path.speed[1:] + path.speed[:-1]), 0.3))
    )
    max_steps = int(3 * planned / dt) + 100
    ts, states, cmds, fixes, s_fix = [], [], [], [], []
    last_fix_t = -math.inf
    last_xy: tuple[float, float] | None = None
    for k in range(max_steps):
        t = k * dt
        m = sensor.measure(t, state[ix], state[iy], state[ih], state[iv])
        if m.valid and m.t_fix > last_fix_t:
            last_fix_t = m.t_fix
            if last_xy is None or math.hypot(m.x - last_xy[0], m.y - last_xy[1]) >= min_spacing:
                # speed over ground is a magnitude
                fixes.append((m.t_fix, m.x, m.y, max(m.v, 0.0)))
                s_fix.append(drv.s)
                last_xy = (m.x, m.y)
        u = drv.command(state)
        ts.append(t)
        states.append(state)
        cmds.append(u)
        state = np.asarray(plant.step(u), float)
        if drv.finished(state):
            break
    else:
        raise RuntimeError(
            f"{name}: the driver did not finish in {max_steps} steps ({max_steps * dt:.0f} s, "
            f"3x the planned {planned:.0f} s); reached s = {drv.s:.1f} of {path.length:.1f} m"
        )
    fx = np.asarray(fixes, float)
    s_fx = np.asarray(s_fix, float)
    glitched = np.zeros(len(fx), bool)
    if glitch:
        g = spec.glitch
        assert g is not None
        glitched = np.abs(fx[:, 0] - g.time) <= g.duration / 2
        fx[glitched, 3] = g.speed
    sigma = gps_cfg.white_sigma if gps_sigma is None else gps_sigma
    if closed:
        lap_mask = (s_fx >= path.lap_length) & (s_fx < 2 * path.lap_length)
        sel = fx[lap_mask]
        ref = Reference.from_xy(sel[:, 1], sel[:, 2], sel[:, 3], closed=True, gps_sigma=sigma)
    else:
        ref = Reference.from_xy(fx[:, 1], fx[:, 2], fx[:, 3], closed=False, gps_sigma=sigma)
    return Recording(
        name, ref, path, np.asarray(ts), np.asarray(states), np.asarray(cmds), fx, glitched
    )


def record_reference(
    name: str,
    plant: Plant,
    seed: int = 0,
    gps: GpsConfig | None = None,
    glitch: bool = False,
    closed: bool = False,
) -> Reference:
    """Record track ``name`` the paper's way (:func:`record_run`) and return the Reference."""
    return record_run(name, plant, seed=seed, gps=gps, glitch=glitch, closed=closed).reference


def recorded(name: str, seed: int = 0, glitch: bool = False, closed: bool = False) -> Recording:
    """:func:`record_run` with the vehicle's :func:`default_plant`, default GPS and driver,
    cached per process (a recording costs 1-3 s of CPU; measured). The arrays are read-only."""
    if name not in TRACKS:
        raise _unknown(name)
    return _recorded(name, int(seed), bool(glitch), bool(closed))


@lru_cache(maxsize=32)
def _recorded(name: str, seed: int, glitch: bool, closed: bool) -> Recording:
    rec = record_run(
        name, default_plant(TRACKS[name].vehicle), seed=seed, glitch=glitch, closed=closed
    )
    for a in (rec.t, rec.states, rec.commands, rec.fixes, rec.glitched):
        a.setflags(write=False)
    return rec


# ============================================================================ loading
def _read_real(spec: RealReferenceSpec, folder: Path) -> tuple[Path, NDArray, NDArray, NDArray]:
    import pandas as pd

    files = sorted(folder.glob(spec.pattern))
    if not files:
        raise FileNotFoundError(
            f"{spec.name}: no file matching {folder / spec.pattern} (the real data live in "
            f"../shared/data/real, absent on a fresh clone; set real_data_dir or NNILQR_REAL_DATA)"
        )
    path = files[0]
    if spec.header:
        df = pd.read_csv(path)
    else:
        df = pd.read_csv(path, header=None, names=list(spec.columns))
    cols = [spec.t, spec.v, spec.w] if spec.coords == "odom" else [spec.x, spec.y, spec.v]
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; has {list(df.columns)}")
    a = df[cols].to_numpy(float)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{path}: {int(bad.sum())} row(s) with non-finite values, first row "
            f"{int(np.flatnonzero(bad)[0])}"
        )
    if spec.coords == "odom":
        x, y = dead_reckon(a[:, 0], a[:, 1], a[:, 2], label=str(path))
        return path, x, y, a[:, 1]
    return path, a[:, 0], a[:, 1], a[:, 2]


def dead_reckon(
    t: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64], label: str = "odom"
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions x, y [M] (m) of a unicycle driven at speed v [M] (m/s) and yaw rate w [M]
    (rad/s) at times t [M] (s, increasing), from the origin heading east: heading and positions
    integrated with ``scipy.integrate.cumulative_trapezoid``. Raises ValueError (naming
    ``label`` and the first row) on a time that does not increase."""
    dt = np.diff(t)
    bad = np.flatnonzero(~(dt > 0))
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f"{label}: time must increase, row {i}: t = {t[i]!r} after {t[i - 1]!r}")
    heading = cumulative_trapezoid(w, t, initial=0.0)
    x = cumulative_trapezoid(v * np.cos(heading), t, initial=0.0)
    y = cumulative_trapezoid(v * np.sin(heading), t, initial=0.0)
    return x, y


#: m/s^2, the acceleration and deceleration of a recorded path's speed cap
#: (:func:`nnilqr.reference.cap_speed`) on its way out of and into a bend it slows for: a calm
#: driver's (estimates; the simulated human's profiles use 0.5-0.6 and 0.8-1.0)
RECORDED_ACCEL = 0.5
RECORDED_DECEL = 1.0


#: m, the low-pass of recorded paths' positions (``CleanOptions.smoothing_length``): about
#: the size of the vehicles here (a Warthog is 1.5 m long, the GEM's wheelbase 1.75 m);
#: wiggles below it, recording noise or manoeuvres tighter than the vehicle, are removed
RECORDED_SMOOTHING = 1.0


def _cleaned_reference(
    label: str,
    x: NDArray,
    y: NDArray,
    v: NDArray,
    *,
    utm_zone: int | None,
    frame: LocalFrame | None,
    gps_sigma: float | None,
    min_speed: float,
    segment: int | None,
    vehicle: VehicleDef | None,
) -> Reference:
    """Clean a recorded path x, y [M] (metres: UTM with ``utm_zone``, else local in ``frame``),
    v [M] (m/s) with :func:`~nnilqr.reference.clean_path`, keep one segment between its cusps
    (``segment``; None: the longest driven forward), drop its points slower than
    ``min_speed``, fit the reference and cap its speed in bends at the ``vehicle``'s limits
    (:meth:`~nnilqr.reference.Reference.with_speed_cap`; None: not capped). Anything merged,
    dropped, cut or capped is one warning."""
    cleaned = clean_path(x, y, v, options=CleanOptions(smoothing_length=RECORDED_SMOOTHING))
    rep = cleaned.report
    segs = rep.segments
    if segment is None:
        k = cleaned.longest(direction=1)
    elif isinstance(segment, int | np.integer) and -len(segs) <= segment < len(segs):
        k = int(segment) % len(segs)
    else:
        raise ValueError(
            f"{label}: segment must be an integer in 0..{len(segs) - 1} (the path has "
            f"{len(segs)} segment(s) between cusps: {rep.summary()}), got {segment!r}"
        )
    seg = segs[k]
    xs, ys, vs = cleaned.segment(k)
    slow = vs < min_speed
    xs, ys, vs = xs[~slow], ys[~slow], vs[~slow]
    notes = []
    if len(segs) > 1:
        notes.append(
            f"kept segment {k} of {len(segs)} (s = {seg.s_start:.1f}-{seg.s_end:.1f} m, rows "
            f"{seg.first_row}-{seg.last_row}, "
            f"{'forward' if seg.direction > 0 else 'reverse'}): cut at its cusps"
        )
    if slow.any():
        notes.append(f"dropped {int(slow.sum())} of its points slower than {min_speed} m/s")
    if utm_zone is not None:
        ref = Reference.from_utm(xs, ys, vs, zone=utm_zone, gps_sigma=gps_sigma)
    else:
        ref = Reference.from_xy(xs, ys, vs, gps_sigma=gps_sigma, frame=frame)
    if vehicle is not None:
        ref, cap = ref.with_speed_cap(
            max_lateral_accel=vehicle.max_lateral_accel,
            max_yaw_rate=vehicle.max_yaw_rate,
            max_accel=RECORDED_ACCEL,
            max_decel=RECORDED_DECEL,
            length=RECORDED_SMOOTHING,
        )
        if cap.capped_length > 0:
            limits = f"{vehicle.max_lateral_accel:.2f} m/s^2 lateral"
            if math.isfinite(vehicle.max_yaw_rate):
                limits += f", {vehicle.max_yaw_rate:.2f} rad/s yaw"
            notes.append(f"{cap.summary()} (the {vehicle.name}'s {limits})")
    if rep.n_jitter_merged or rep.n_duplicates or notes:
        warnings.warn(f"{label}: {rep.summary()}; " + "; ".join(notes), stacklevel=4)
    return dataclasses.replace(ref, path_report=rep)


def centreline_reference(
    inner: NDArray[np.float64],
    outer: NDArray[np.float64],
    v_cruise: float,
    a_lat: float,
    a_accel: float = 1.5,
    a_decel: float = 2.0,
    spacing: float = 2.0,
) -> Reference:
    """The centreline between a track's two boundaries, driven once from rest to rest.

    Each boundary ``[K, 2]`` (local metres, a closed loop or not) is resampled every
    ``spacing`` m; a centreline point is the midpoint of an inner point and the nearest outer
    point. The speed profile is :func:`speed_profile` of the centreline's curvature.

    Raises:
        ValueError: boundaries that are not ``[K, 2]`` finite arrays of at least 4 points, or
            more than 100 m apart somewhere (not the two sides of one track).
    """
    from scipy.spatial import cKDTree

    pts = []
    for name, b in (("inner", inner), ("outer", outer)):
        b = np.asarray(b, dtype=np.float64)
        if b.ndim != 2 or b.shape[1] != 2 or len(b) < 4 or not np.isfinite(b).all():
            raise ValueError(f"centreline: the {name} boundary must be [K >= 4, 2] finite")
        seg = np.r_[0.0, np.cumsum(np.hypot(*np.diff(b, axis=0).T))]
        keep = np.r_[True, np.diff(seg) > 1e-9]
        s = np.arange(0.0, seg[keep][-1], spacing)
        pts.append(np.column_stack([np.interp(s, seg[keep], b[keep, i]) for i in (0, 1)]))
    dist, idx = cKDTree(pts[1]).query(pts[0])
    if np.max(dist) > 100.0:
        raise ValueError(
            f"centreline: the boundaries are {np.max(dist):.0f} m apart at inner point "
            f"{int(np.argmax(dist))} (not the two sides of one track?)"
        )
    mid = 0.5 * (pts[0] + pts[1][idx])
    coarse = Reference.from_xy(mid[:, 0], mid[:, 1], np.full(len(mid), v_cruise), gps_sigma=0.05)
    tab = coarse.table(spacing)
    v = speed_profile(tab.s, tab.curvature, v_cruise, a_lat, a_accel, a_decel, 0.0, 0.0)
    return Reference.from_xy(tab.x, tab.y, v, gps_sigma=0.05)


def _load_centreline(spec: RealReferenceSpec, folder: Path) -> Reference:
    assert spec.outer is not None
    bounds = []
    for pattern in (spec.pattern, spec.outer):
        files = sorted(folder.glob(pattern))
        if not files:
            raise FileNotFoundError(
                f"{spec.name}: no file matching {folder / pattern} (the real data live in "
                "../shared/data/real, absent on a fresh clone)"
            )
        try:
            bounds.append(np.loadtxt(files[0], delimiter=",", ndmin=2)[:, :2])
        except ValueError as err:
            raise ValueError(f"{files[0]}: not a headerless x, y CSV ({err})") from None
    return centreline_reference(bounds[0], bounds[1], spec.v_cruise, spec.a_lat)


def _load_real(spec: RealReferenceSpec, folder: Path, segment: int | None = None) -> Reference:
    if spec.outer is not None:
        return _load_centreline(spec, folder)
    path, x, y, v = _read_real(spec, folder)
    label = f"{spec.name} ({path.name})"
    common = {
        "gps_sigma": spec.gps_sigma,
        "min_speed": spec.min_speed,
        "segment": segment,
        "vehicle": vehicles.get(spec.vehicle),
    }
    if spec.coords in ("xy", "odom"):
        return _cleaned_reference(label, x, y, v, utm_zone=None, frame=None, **common)
    if spec.coords == "utm14":
        return _cleaned_reference(label, x, y, v, utm_zone=14, frame=None, **common)
    frame = LocalFrame(float(x[0]), float(y[0]))
    lx, ly = frame.to_local(x, y)
    return _cleaned_reference(label, lx, ly, v, utm_zone=None, frame=frame, **common)


#: the fewest points a reference file may have
MIN_REFERENCE_POINTS = 4
#: m, the largest extent of a reference file (x or y; latitude and longitude: 1 degree)
MAX_REFERENCE_EXTENT = 1e5
#: m, the shortest path a reference file may describe
MIN_REFERENCE_LENGTH = 1.0


def _reference_columns(path: Path, coords: str) -> tuple[NDArray, NDArray, NDArray]:
    """``x, y, v [K]`` of a reference CSV, checked: the columns there and numeric, every
    value finite (the first bad one named by column and line), enough points, a speed above
    zero somewhere, and with ``coords="latlon"`` every latitude and longitude in range."""
    import pandas as pd

    try:
        df = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        raise ValueError(f"{path}: an empty file; a reference needs a header x,y,v, rows") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable CSV file ({str(err).splitlines()[0]})") from None
    vcol = next((c for c in ("v", "vel", "speed") if c in df.columns), None)
    if coords == "latlon" and "x" not in df.columns and {"lat", "lon"} <= set(df.columns):
        df = df.rename(columns={"lat": "x", "lon": "y"})
    if "x" not in df.columns or "y" not in df.columns or vcol is None:
        raise ValueError(
            f"{path}: needs columns x, y and v (or vel/speed; with --coords latlon x = latitude "
            f"and y = longitude, or columns lat, lon); has {list(df.columns)}"
        )
    cols = {}
    for c in ("x", "y", vcol):
        num = pd.to_numeric(df[c], errors="coerce").to_numpy(float)
        bad = ~np.isfinite(num)
        if bad.any():
            i = int(np.argmax(bad))
            raw = df[c].iloc[i]
            raise ValueError(
                f"{path}: column {c!r}, line {i + 2}: "
                f"{repr(raw) if isinstance(raw, str) else raw} is not a finite number "
                f"({int(bad.sum())} such value(s) in the column)"
            )
        cols[c] = num
    x, y, v = cols["x"], cols["y"], cols[vcol]
    if len(x) < MIN_REFERENCE_POINTS:
        raise ValueError(
            f"{path}: {len(x)} point(s); a reference needs at least {MIN_REFERENCE_POINTS}"
        )
    if not np.any(v > 0):
        raise ValueError(
            f"{path}: column {vcol!r} is never above 0 m/s: nothing to drive (speeds in m/s, "
            f"forward positive)"
        )
    if coords == "latlon":
        for c, a, lim in (("x", x, 90.0), ("y", y, 180.0)):
            out = np.abs(a) > lim
            if out.any():
                i = int(np.argmax(out))
                raise ValueError(
                    f"{path}: column {c!r} (the {'latitude' if c == 'x' else 'longitude'}, "
                    f"degrees), line {i + 2}: {a[i]:g} outside [-{lim:g}, {lim:g}]"
                )
    wide = 1.0 if coords == "latlon" else MAX_REFERENCE_EXTENT
    unit = "degrees" if coords == "latlon" else "m"
    for c, a in (("x", x), ("y", y)):
        if np.ptp(a) > wide:
            raise ValueError(
                f"{path}: column {c!r} spans {np.ptp(a):g} {unit}, more than a reference may "
                f"({wide:g} {unit}); are --coords ({coords}) and the units right?"
            )
    if coords != "latlon" and (
        0 < max(np.ptp(x), np.ptp(y)) < 1e-2  # some points apart, but by under a centimetre
        and 1.0 <= abs(x[0]) <= 90
        and 1.0 <= abs(y[0]) <= 180
    ):
        raise ValueError(
            f"{path}: every point lies within 1 cm in {coords} metres; are x, y latitude and "
            f"longitude (--coords latlon)?"
        )
    return x, y, v


def load_reference(
    name_or_path: str | Path,
    vehicle: str | VehicleDef | None = None,
    real_data_dir: str | Path | None = None,
    *,
    seed: int = 0,
    glitch: bool = False,
    closed: bool = False,
    coords: str = "xy",
    utm_zone: int | None = None,
    gps_sigma: float | None = None,
    segment: int | None = None,
) -> Reference:
    """A reference by name or file.

    Names: an ideal track (recorded with the vehicle's default plant, cached per process;
    with ``vehicle`` the short form works: ``"eight"`` -> ``gem-eight``), or a real reference
    (:data:`REAL_REFERENCES`, read from ``real_data_dir``, default ../shared/data/real).
    A path: a CSV with a header naming ``x``, ``y`` and one of ``v``/``vel``/``speed``, in
    ``coords`` ``"xy"`` (local metres), ``"utm"`` (needs ``utm_zone``) or ``"latlon"``
    (x = latitude, y = longitude, degrees).

    Recorded paths (real references and files) are cleaned first
    (:func:`~nnilqr.reference.clean_path`: stops merged, duplicates dropped, cusps and
    self-crossings found) and cut at their cusps into segments driven one way; the reference
    is segment ``segment`` (None: the longest driven forward). What was merged, dropped or
    cut is one warning and ``Reference.path_report``. Their speed is capped in bends at the
    vehicle's limits (a real reference's own vehicle; a file's ``vehicle``, a name or a
    :class:`~nnilqr.vehicles.VehicleDef`; a file without one keeps its speed), reported in
    the same warning; ideal tracks are never capped.

    Raises:
        ValueError: unknown name (listing the known ones), a reference of another vehicle,
            bad columns, a segment the path does not have.
        FileNotFoundError: the file (or the real-data folder) is missing.
    """
    text = str(name_or_path)
    if Path(text).is_dir():
        raise ValueError(f"reference {text}: a directory, not a track name or a CSV file")
    looks_like_file = isinstance(name_or_path, Path) or text.endswith((".csv", ".CSV"))
    vdef = vehicles.get(vehicle) if isinstance(vehicle, str) else vehicle
    if not looks_like_file:
        full = _resolve(text, None if vdef is None else vdef.name)
        if full in REAL_REFERENCES:
            folder = Path(real_data_dir) if real_data_dir is not None else _default_real_dir()
            return _load_real(REAL_REFERENCES[full], folder, segment)
        return recorded(full, seed, glitch, closed).reference
    path = Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"reference file {path} not found")
    if coords not in ("xy", "utm", "latlon"):
        raise ValueError(f"coords must be xy, utm or latlon, got {coords!r}")
    if coords == "utm" and utm_zone is None:
        raise ValueError(f"{path}: coords='utm' needs utm_zone (e.g. 14 for RELLIS/TAMU)")
    x, y, v = _reference_columns(path, coords)
    common = {"gps_sigma": gps_sigma, "min_speed": 0.0, "segment": segment, "vehicle": vdef}
    frame = None
    if coords == "latlon":
        frame = LocalFrame(float(x[0]), float(y[0]))
        x, y = frame.to_local(x, y)
    zone = utm_zone if coords == "utm" else None
    try:
        ref = _cleaned_reference(str(path), x, y, v, utm_zone=zone, frame=frame, **common)
    except PathError as err:  # the path's own geometry: say which file
        msg = str(err)
        raise PathError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    if ref.length < MIN_REFERENCE_LENGTH:
        raise ValueError(
            f"{path}: the path is {ref.length:.3g} m long; a reference needs at least "
            f"{MIN_REFERENCE_LENGTH:g} m (are --coords ({coords}) and the units right?)"
        )
    return ref


# ============================================================================ plotting
def plot_track(
    ref: Reference,
    path: IdealPath | tuple[NDArray, NDArray, NDArray] | None = None,
    out: str | Path = "track.png",
    title: str | None = None,
) -> Path:
    """Plot a reference (path coloured by speed, speed over arc length) to a PNG.

    Args:
        ref: the reference.
        path: optional ideal path to overlay (an :class:`IdealPath` or ``(x, y, v)`` arrays).
        out: the PNG file to write (folders are created).
        title: figure title.

    Returns:
        The written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    try:
        if path is not None:
            px, py, _ = (path.x, path.y, path.speed) if isinstance(path, IdealPath) else path
            ax0.plot(px, py, "k--", lw=0.8, label="ideal")
        pts = np.column_stack([ref.x, ref.y])
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        lc = LineCollection(segs, cmap="viridis", linewidths=2)
        lc.set_array(0.5 * (ref.speed[1:] + ref.speed[:-1]))
        ax0.add_collection(lc)
        fig.colorbar(lc, ax=ax0, label="reference speed (m/s)")
        ax0.plot(ref.x[0], ref.y[0], "go", label="start")
        ax0.set_aspect("equal", adjustable="datalim")
        ax0.autoscale_view()
        ax0.set_xlabel("x (m)")
        ax0.set_ylabel("y (m)")
        ax0.legend(loc="best")
        ax1.plot(ref.s, ref.speed, label="reference")
        if path is not None:
            if isinstance(path, IdealPath):
                ax1.plot(path.s, path.speed, "k--", lw=0.8, label="ideal")
        ax1.set_xlabel("arc length s (m)")
        ax1.set_ylabel("speed (m/s)")
        ax1.grid(alpha=0.3)
        ax1.legend(loc="best")
        fig.suptitle(
            title
            or f"reference: {ref.length:.0f} m, "
            f"{'closed' if ref.closed else 'open'}, speed {ref.speed.max():.1f} m/s max"
        )
        fig.tight_layout()
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out
