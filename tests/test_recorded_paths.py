"""Recorded paths end to end: a controller's projection through a self-crossing, and the
Warthog following the real RELLIS paths (skipped without ../shared/data/real).

Cheap controllers only (pure pursuit: no training, no compile); closed loops short.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from nnilqr import baselines, experiments, tracks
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


def _real_reference(real_data: Path, name: str, s_max: float | None = None) -> Reference:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ref = tracks.load_reference(name, real_data_dir=real_data)
    assert any("merged" in str(w.message) for w in caught), "cleaning is reported"
    if s_max is None or s_max >= ref.length:
        return ref
    t = ref.table(0.5)
    keep = t.s <= s_max
    return Reference.from_xy(t.x[keep], t.y[keep], t.speed[keep])


@pytest.mark.parametrize(
    ("name", "s_max"),
    [
        ("rellis-hangar", None),  # the whole hangar path, ~73 m, two tight turns
        # the loop's first 195 m: corners and, at s ~ 140 m, a small loop turning 460 deg in
        # 10 m that crosses itself (before the bounded projection: safe stop latched there)
        ("rellis-loop", 195.0),
    ],
)
def test_warthog_follows_a_real_rellis_path(real_data: Path, name: str, s_max: float) -> None:
    ref = _real_reference(real_data, name, s_max)
    ctrl = baselines.make_baseline("pure-pursuit", "warthog", ref)
    result, _ = experiments.run_track("warthog", ctrl, ref)
    assert result.completed, result.reason
    assert result.metrics.safe_stop_steps == 0
    assert result.out_of_bounds == 0
    log = result.log
    assert np.abs(log["cte_true"]).max() < 2.0
    # the metrics' projection never jumps either: at most ~2 |v| dt + slack per step
    assert np.diff(log["s_true"].to_numpy()).max() < 1.5
