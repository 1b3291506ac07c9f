"""Recorded paths end to end: a controller's projection through a self-crossing, the Warthog
following the real RELLIS paths and its TAMU runs dead-reckoned from odometry, and the GEM its
own TAMU GPS path (skipped without ../shared/data/real), each cleaned, cut at its cusps and
pivots, low-passed at the vehicle's scale and its speed capped in bends at the vehicle's limits
by ``tracks.load_reference``.

Cheap controllers only (pure pursuit, and the iLQR-MPC on the nominal model: no training);
closed loops short.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d

from nnilqr import baselines, experiments, tracks, vehicles
from nnilqr.mpc import Observation
from nnilqr.reference import Reference


def _trochoid_loops() -> Reference:
    """A path with two small loops, each crossing itself (~9 m of path per loop)."""
    t = np.linspace(-np.pi, 3 * np.pi, 400)
    x, y = 2.0 * t - 3.2 * np.sin(t), -3.2 * np.cos(t)
    return Reference.from_xy(x, y, np.ones_like(x))


def test_baseline_projection_follows_a_small_loop() -> None:
    """Half a metre inside a loop the other branch is nearer; a 10 m search jumped to it, the
    heading error passed its limit and the safe stop latched. Bounded by the speed, the
    projection follows the path through both crossings."""
    ref = _trochoid_loops()
    ctrl = baselines.make_baseline("pure-pursuit", "warthog", ref)
    ctrl.reset(s0=0.5)
    dt, v, off = 0.05, 1.0, 0.5
    s_path = np.arange(0.5, ref.length - 0.5, v * dt)
    r = ref.sample(s_path)
    s_ctrl = []
    for k, (x, y, h) in enumerate(zip(r.x, r.y, r.heading, strict=True)):
        pose = np.array([x - off * np.sin(h), y + off * np.cos(h), h])
        _, rec = ctrl.step(Observation(k * dt, pose, np.array([v, 0.0]), None))
        assert not rec.safe_stop, f"safe stop at s = {s_path[k]:.2f} m ({rec.status})"
        s_ctrl.append(rec.s)
    assert np.max(np.abs(np.asarray(s_ctrl) - s_path)) < 1e-3


def _real_reference(
    real_data: Path, name: str, s_max: float | None = None, segment: int | None = None
) -> Reference:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ref = tracks.load_reference(name, real_data_dir=real_data, segment=segment)
    assert any("merged" in str(w.message) for w in caught), "cleaning is reported"
    assert any("low-passed at" in str(w.message) for w in caught), "so is the smoothing"
    if s_max is None or s_max >= ref.length:
        return ref
    t = ref.table(0.5)
    keep = t.s <= s_max
    return Reference.from_xy(t.x[keep], t.y[keep], t.speed[keep])


@pytest.mark.parametrize(
    ("name", "segment", "s_max", "controller"),
    [
        ("rellis-hangar", None, None, "pure-pursuit"),  # the whole path, ~73 m, tight turns
        ("rellis-hangar", None, None, "ilqr-nominal"),  # the same with the iLQR-MPC
        # the loop's first segment, whole (~225 m): at s ~ 140 m a small loop turning 460 deg
        # in 10 m that crosses itself (before the bounded projection: safe stop latched
        # there); at s ~ 210 m an S of 0.5-1 m radii, 150 deg within 3 m (before the
        # low-pass at the vehicle's scale: heading error past its limit, safe stop); it ends
        # at a pivot (a turn back within 2 m), where the cleaner cuts it
        ("rellis-loop", 0, None, "pure-pursuit"),
        # the same with the iLQR-MPC: at s ~ 57 m a turn of 160 deg within 2.3 m, slower than
        # 1 m/s after the speed cap, where the MPC stood still before the launch floor
        ("rellis-loop", 0, None, "ilqr-nominal"),
        ("rellis-loop", None, 195.0, "pure-pursuit"),  # the longest segment's first 195 m
        # TAMU runs dead-reckoned from wheel odometry, whole: bends of 0.5-0.9 m radius at s ~
        # 30, 47, 63 and 79 m recorded at up to 3.2 m/s (1.25 rad/s at s ~ 78 m; uncapped, the
        # plant, which turns at ~1.1 rad/s at most at that speed, drifted 4 m off there)
        ("warthog-tamu-odom-3", 0, None, "pure-pursuit"),
        ("warthog-tamu-odom-3", 0, None, "ilqr-nominal"),
        ("warthog-tamu-odom-4", None, None, "pure-pursuit"),
        ("warthog-tamu-odom-4", None, None, "ilqr-nominal"),
    ],
)
def test_warthog_follows_a_real_path(
    real_data: Path, name: str, segment: int | None, s_max: float | None, controller: str
) -> None:
    ref = _real_reference(real_data, name, s_max, segment)
    ctrl = experiments.make_controller(controller, "warthog", ref)
    result, _ = experiments.run_track("warthog", ctrl, ref)
    assert result.completed, result.reason
    assert result.metrics.safe_stop_steps == 0
    assert result.out_of_bounds == 0
    log = result.log
    assert np.abs(log["cte_true"]).max() < 2.0
    # the metrics' projection never jumps either: at most ~2 |v| dt + slack per step
    assert np.diff(log["s_true"].to_numpy()).max() < 1.5


@pytest.mark.parametrize(
    ("name", "segment"),
    [("warthog-tamu-odom-3", 0), ("warthog-tamu-odom-4", None), ("rellis-loop", 0)],
)
def test_real_warthog_paths_are_slowed_to_what_the_vehicle_can_turn(
    real_data: Path, name: str, segment: int | None
) -> None:
    """Each path turns tighter than the Warthog can at its recorded speed: the reference asks
    for at most the vehicle's yaw rate and lateral acceleration (its curvature averaged over
    the vehicle's length, ``tracks.RECORDED_SMOOTHING``), and the warning says so."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ref = tracks.load_reference(name, real_data_dir=real_data, segment=segment)
    assert any("speed capped on" in str(w.message) for w in caught)
    d = vehicles.get("warthog")
    n = round(tracks.RECORDED_SMOOTHING / ref.ds)
    k = np.abs(uniform_filter1d(ref.curvature, n, mode="nearest"))
    assert np.max(ref.speed * k) <= d.max_yaw_rate * (1 + 1e-9)
    assert np.max(ref.speed**2 * k) <= d.max_lateral_accel * (1 + 1e-9)
    assert np.max(ref.speed * k) > 0.99 * d.max_yaw_rate  # and the limit binds somewhere
    assert ref.speed.max() > 3.0  # the straights keep their recorded speed


@pytest.mark.parametrize("controller", ["pure-pursuit", "ilqr-nominal"])
def test_gem_follows_its_own_tamu_gps_path(real_data: Path, controller: str) -> None:
    """The GEM's TAMU GPS log (lat/lon, fixes repeated ~6 times, stops): the first 300 m of
    the cleaned, low-passed path, tracked by the GEM plant to its end."""
    ref = _real_reference(real_data, "gem-tamu-path", 300.0)
    ctrl = experiments.make_controller(controller, "gem", ref)
    result, _ = experiments.run_track("gem", ctrl, ref)
    assert result.completed, result.reason
    assert result.metrics.safe_stop_steps == 0 and result.out_of_bounds == 0
    assert np.abs(result.log["cte_true"]).max() < 2.5
