"""Coverage of the training data: ranges, the calibrated OOD score, its storage in a model
file, and its separation of a shifted dataset (synthetic) and of the real TAMU Warthog
closed-loop runs from held-out blocks of the training log."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from nnilqr.coverage import Coverage, fit_coverage

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "warthog_tamu"
NAMES = ("v", "w", "v_cmd", "w_cmd")


def _walk(K: int, seed: int, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A stationary smooth process (AR(1), correlation time 20 steps) of (x [K, 2], u [K, 2]),
    u leading x, offset by ``shift``."""
    rng = np.random.default_rng(seed)
    e = rng.normal(0, 0.3, (K, 2))
    u = np.empty((K, 2))
    u[0] = e[0] / 0.3
    for k in range(1, K):
        u[k] = 0.95 * u[k - 1] + e[k]
    u = u + shift
    x = 0.9 * np.roll(u, 1, axis=0) + rng.normal(0, 0.02, (K, 2))
    return x, u


@pytest.mark.parametrize("method", ["knn", "gmm"])
def test_score_separates_a_shifted_dataset_from_held_out_training(method: str) -> None:
    x, u = _walk(6000, 0)
    cov = fit_coverage(x[:4000], u[:4000], names=NAMES, method=method)
    held_x, held_u = _walk(2000, 1)  # the same process, another draw
    far_x, far_u = _walk(2000, 2, shift=5.0)  # the same motion, shifted out of range
    s_in, s_out = cov.score(held_x, held_u), cov.score(far_x, far_u)
    assert np.mean(s_in > 1.0) <= 0.10
    assert np.mean(s_out > 1.0) >= 0.95
    assert np.median(s_out) > 3 * np.median(s_in)


def test_calibration_puts_one_percent_of_held_out_blocks_above_one() -> None:
    rng = np.random.default_rng(3)
    z = rng.normal(size=(5000, 3))
    cov = fit_coverage(z[:, :2], z[:, 2:], names=("a", "b", "c"), method="gmm", chunks=20)
    s = cov.score(*np.hsplit(rng.normal(size=(20000, 3)), [2]))
    assert 0.003 < np.mean(s > 1.0) < 0.03  # calibrated at the 99 % quantile


def test_ranges_and_outside_fractions() -> None:
    x = np.column_stack([np.linspace(0, 1, 200), np.linspace(-1, 1, 200)])
    u = np.column_stack([np.linspace(0, 2, 200)])
    cov = fit_coverage(x, u, names=("v", "w", "c"), units=("m/s", "rad/s", "m/s"))
    np.testing.assert_allclose(cov.minimum, [0, -1, 0])
    np.testing.assert_allclose(cov.maximum, [1, 1, 2])
    np.testing.assert_allclose(cov.q_high, np.quantile(np.column_stack([x, u]), 0.99, axis=0))
    out = cov.outside_ranges([[0.5, 0.0], [1.5, 0.0]], [[1.0], [3.0]])
    assert out.tolist() == [[False, False, False], [True, False, True]]
    summ = cov.summary([[0.5, 0.0], [1.5, 0.0]], [[1.0], [3.0]])
    assert summ["outside_range_fraction"] == 0.5
    assert summ["outside_range_fraction_per_channel"] == {"v": 0.5, "w": 0.0, "c": 0.5}
    assert [r["unit"] for r in cov.rows()] == ["m/s", "rad/s", "m/s"]


def test_nonfinite_sample_scores_infinite_and_score_one_matches_batch() -> None:
    x, u = _walk(1000, 4)
    cov = fit_coverage(x, u, names=NAMES, method="gmm")
    s = cov.score([[np.nan, 0.0], x[5]], [u[0], u[5]])
    assert s[0] == np.inf and np.isfinite(s[1])
    assert cov.score_one(x[5], u[5]) == pytest.approx(s[1], rel=1e-12)


@pytest.mark.parametrize("method", ["knn", "gmm"])
def test_dict_round_trip_is_exact_and_json_ready(method: str) -> None:
    x, u = _walk(1200, 5)
    cov = fit_coverage(x, u, names=NAMES, units=("m/s", "rad/s", "m/s", "rad/s"), method=method)
    back = Coverage.from_dict(json.loads(json.dumps(cov.to_dict())))
    np.testing.assert_array_equal(back.score(x, u), cov.score(x, u))
    assert back.units == cov.units and back.method == method
    with pytest.raises(ValueError, match="malformed"):
        Coverage.from_dict({"names": ["a"]})


def test_bad_inputs_raise() -> None:
    x, u = _walk(500, 6)
    with pytest.raises(ValueError, match="names"):
        fit_coverage(x, u, names=("v",))
    with pytest.raises(ValueError, match="method"):
        fit_coverage(x, u, names=NAMES, method="svm")
    with pytest.raises(ValueError, match="non-finite"):
        fit_coverage(np.full_like(x, np.nan), u, names=NAMES)
    cov = fit_coverage(x, u, names=NAMES)
    with pytest.raises(ValueError, match="std"):
        dataclasses.replace(cov, std=np.zeros(4))


def test_model_file_keeps_coverage_and_old_files_load(tmp_path: Path) -> None:
    from nnilqr.dynamics import FitConfig, fit, load, save

    x, u = _walk(1500, 7)
    model, _ = fit(
        x[:-1], u[:-1], x[1:], np.zeros(1499, int), state_names=("v", "w"),
        control_names=("v_cmd", "w_cmd"), dt=0.05,
        config=FitConfig(epochs=1, hidden=(8,), block_seconds=5.0), progress=False,
    )  # fmt: skip
    save(model, tmp_path / "old.npz")
    assert "coverage" not in load(tmp_path / "old.npz").metadata
    cov = fit_coverage(x, u, names=NAMES, method="gmm")
    save(model.replace_metadata(coverage=cov.to_dict()), tmp_path / "new.npz")
    back = Coverage.from_dict(load(tmp_path / "new.npz").metadata["coverage"])
    np.testing.assert_array_equal(back.score(x, u), cov.score(x, u))


def _windows(ds, model, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping H-step windows within segments: row indices [W, H] and the rollout
    RMSE of each (states scaled by their std), [W]."""
    from nnilqr.validation import _mlp_rollout

    starts, s = [], 0
    while s + H <= len(ds):
        if ds.segment[s] == ds.segment[s + H - 1]:
            starts.append(s)
            s += H
        else:
            s += 1
    idx = np.asarray(starts)[:, None] + np.arange(H)
    pred = np.asarray(_mlp_rollout(model, ds.x[idx[:, 0]], ds.u[idx]))
    err = np.sqrt(np.mean(((pred - ds.x_next[idx]) / ds.x.std(axis=0)) ** 2, axis=(1, 2)))
    return idx, err


@pytest.mark.skipif(
    not (REAL / "warthog_dynamics_data__2019-09-20_da1521c.csv").is_file(),
    reason="needs ../shared/data/real/warthog_tamu (the real TAMU Warthog logs)",
)
def test_real_warthog_ood_score_flags_the_windows_the_model_gets_wrong() -> None:
    """Model and coverage from the paired joystick log (80 % of it in whole blocks); the
    closed-loop stream sessions are the new data. A 1 s window is flagged when its mean OOD
    score exceeds 1; a window is bad when its rollout error exceeds 3x the median error on
    the held-out blocks of the training log."""
    from nnilqr import vehicles
    from nnilqr.dynamics import FitConfig, block_split, fit
    from nnilqr.logs import load_dataset

    spec = vehicles.get("warthog").dataset_spec
    names = (spec.state_names, spec.control_names, spec.dt)
    tr, _ = load_dataset(REAL / "warthog_dynamics_data__2019-09-20_da1521c.csv", "auto", *names)
    streams = sorted(REAL.glob("*warthog_odom_*.csv"))  # the five sessions, each once
    te, _ = load_dataset(streams, "auto", *names)
    sp = block_split(tr.segment, tr.dt, val_fraction=0.2, block_seconds=30, seed=0, t=tr.t)
    key = np.concatenate([[0], np.cumsum((np.diff(tr.segment) != 0) | (np.diff(sp.block) != 0))])
    tr = dataclasses.replace(tr, segment=key)
    fit_ds, held = tr.take(sp.train), tr.take(sp.val)
    model, _ = fit(
        fit_ds.x, fit_ds.u, fit_ds.x_next, fit_ds.segment, state_names=spec.state_names,
        control_names=spec.control_names, dt=spec.dt, t=fit_ds.t,
        config=FitConfig(epochs=15, block_seconds=30), progress=False,
    )  # fmt: skip
    cov = fit_coverage(fit_ds.x, fit_ds.u, names=(*spec.state_names, *spec.control_names))
    H = round(1.0 / spec.dt)
    i_held, e_held = _windows(held, model, H)
    i_new, e_new = _windows(te, model, H)
    bad = e_new > 3 * np.median(e_held)
    flag_new = cov.score(te.x, te.u)[i_new].mean(axis=1) > 1.0
    flag_held = cov.score(held.x, held.u)[i_held].mean(axis=1) > 1.0
    assert bad.sum() >= 20, "the closed-loop runs should hold windows the model gets wrong"
    figures = (
        f"flagged {flag_new[bad].mean():.1%} of {int(bad.sum())} bad windows, "
        f"{flag_held.mean():.1%} false alarms on {flag_held.size} held-out windows"
    )
    assert flag_new[bad].mean() >= 0.90, figures
    assert flag_held.mean() <= 0.10, figures
    print(figures)
