"""Tests of the multi-step (rollout) training loss of nnilqr.dynamics: its windows, its value
against a hand-written numpy rollout, its one-step limit, training with it and its errors."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import nnilqr  # noqa: F401  (float64 JAX)
from nnilqr import dynamics as dyn

DT = 0.05
KW = dict(state_names=("a", "b"), control_names=("c", "d"), dt=DT, progress=False)


def linear_data(K: int, seed: int = 0, segments: int = 4):
    """A stable linear system x+ = A x + B u (2 states, 2 commands) under piecewise-constant
    random commands, cut into ``segments`` equal contiguous segments."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.9, 0.05], [-0.04, 0.85]])
    B = np.array([[0.1, 0.0], [0.02, 0.15]])
    u = np.repeat(rng.uniform(-1, 1, (K // 10 + 1, 2)), 10, axis=0)[:K]
    x = np.zeros((K + 1, 2))
    for k in range(K):
        x[k + 1] = A @ x[k] + B @ u[k]
    seg = np.repeat(np.arange(segments), -(-K // segments))[:K]
    return x[:-1], u, x[1:], seg


def random_model(seed: int, n: int = 2, m: int = 2) -> dyn.MLPModel:
    """A random increment MLP with a non-zero linear skip and non-trivial whitening."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    w = dyn.init_weights(k1, (n + m, 8, 8, n))
    w = tuple((W * (3.0 if i == len(w) - 1 else 1.0), b + 0.05) for i, (W, b) in enumerate(w))
    r = jax.random.uniform(k2, (4, n + m), minval=0.5, maxval=2.0)
    lin = 0.2 * jax.random.normal(k3, (n + m, n))
    norm = dyn.Normalizer(r[0], r[1], 0.1 * r[2, :n], r[3, :n], jnp.ones((n,)), lin)
    names = tuple(f"s{i}" for i in range(n)), tuple(f"c{i}" for i in range(m))
    return dyn.MLPModel(w, norm, *names, DT)


def np_step(model: dyn.MLPModel, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """One step of the whitened MLP with ReLU, in numpy: ``x [n], u [m] -> [n]``."""
    nm = model.normalizer
    z = (np.concatenate([x, u]) - np.asarray(nm.in_mean)) / np.asarray(nm.in_std)
    h = z
    for W, b in model.weights[:-1]:
        h = np.maximum(h @ np.asarray(W) + np.asarray(b), 0.0)
    W, b = model.weights[-1]
    y = h @ np.asarray(W) + np.asarray(b) + z @ np.asarray(nm.linear)
    y = y * np.asarray(nm.out_std) + np.asarray(nm.out_mean)
    return np.asarray(nm.delta_mask) * x + y


def np_windows(segment: np.ndarray, block: np.ndarray, H: int, stride: int) -> list[list[int]]:
    """Windows written out by hand: in every run of equal (segment, block) ids, a window
    starts every ``min(stride, H)`` rows and takes the next ``H`` rows of the run (fewer at
    its end)."""
    K = segment.shape[0]
    out, start = [], 0
    for k in range(1, K + 1):
        if k == K or segment[k] != segment[k - 1] or block[k] != block[k - 1]:
            for s in range(start, k, min(stride, H)):
                out.append(list(range(s, min(s + H, k))))
            start = k
    return out


def np_rollout_loss(model, x, u, y, windows) -> float:
    """The rollout loss by hand: each window rolled out from its measured first state under
    the logged commands, squared error over out_std, mean over real steps and outputs."""
    std = np.asarray(model.normalizer.out_std)
    total, count = 0.0, 0
    for win in windows:
        xh = x[win[0]].copy()
        for r in win:
            xh = np_step(model, xh, u[r])
            total += float(np.sum(((xh - y[r]) / std) ** 2))
            count += x.shape[1]
    return total / count


# ------------------------------------------------------------------------ loss values


def test_rollout_loss_equals_a_numpy_rollout():
    x, u, y, seg = linear_data(400, seed=1)
    model = random_model(0)
    block = np.repeat(np.arange(400 // 37 + 1), 37)[:400]  # blocks cut across segments
    for H, stride in ((1, 1), (5, 2), (7, 7), (12, 5)):
        rows, mask = dyn.rollout_windows(seg, block, H, stride)
        got = float(dyn.rollout_loss(model.weights, model.normalizer, x, u, y, rows, mask))
        want = np_rollout_loss(model, x, u, y, np_windows(seg, block, H, stride))
        np.testing.assert_allclose(got, want, rtol=1e-10)


def test_one_step_limit_is_the_whitened_target_mse():
    x, u, y, seg = linear_data(300, seed=2)
    model = random_model(3)
    rows, mask = dyn.rollout_windows(seg, None, 1, 5)
    assert rows.shape == (300, 1) and mask.all()
    np.testing.assert_array_equal(rows[:, 0], np.arange(300))  # every row, once
    got = float(dyn.rollout_loss(model.weights, model.normalizer, x, u, y, rows, mask))
    nm = model.normalizer
    # the paper's loss: MSE of the whitened increment target against the network's output
    z = (np.concatenate([x, u], 1) - np.asarray(nm.in_mean)) / np.asarray(nm.in_std)
    h = z
    for W, b in model.weights[:-1]:
        h = np.maximum(h @ np.asarray(W) + np.asarray(b), 0.0)
    out = h @ np.asarray(model.weights[-1][0]) + np.asarray(model.weights[-1][1])
    out = out + z @ np.asarray(nm.linear)
    target = (y - x - np.asarray(nm.out_mean)) / np.asarray(nm.out_std)
    np.testing.assert_allclose(got, np.mean((out - target) ** 2), rtol=1e-12)
    # and the one-step prediction error in units of out_std, computed the same way
    pred = np.asarray(model.predict(x, u))
    np.testing.assert_allclose(got, np.mean(((pred - y) / np.asarray(nm.out_std)) ** 2), rtol=1e-14)


@pytest.mark.parametrize("H", [1, 4])
def test_fit_early_stops_on_the_same_loss_over_the_validation_windows(H):
    """The kept weights' validation loss is the rollout loss of the returned model on the
    windows of the validation blocks, written out by hand (with H = 1 the one-step MSE)."""
    x, u, y, seg = linear_data(800, seed=4)
    cfg = dyn.FitConfig(epochs=3, batch_size=32, block_seconds=2.0, rollout_steps=H, seed=1)
    model, summary = dyn.fit(x, u, y, seg, config=cfg, **KW)
    split = summary.split
    wins = [w for w in np_windows(seg, split.block, H, cfg.rollout_stride) if split.val[w[0]]]
    want = np_rollout_loss(model, x, u, y, wins)
    np.testing.assert_allclose(summary.best_val_loss, want, rtol=1e-10)
    assert model.metadata["architecture"]["rollout_steps"] == H


# ----------------------------------------------------------------------------- windows


@st.composite
def layouts(draw):
    """Random segment layouts (ids of consecutive segments differ, an id may come back
    later) with random early-stopping block cuts."""
    lengths = draw(st.lists(st.integers(1, 25), min_size=1, max_size=10))
    ids = [0]
    for _ in lengths[1:]:
        ids.append(draw(st.integers(0, 3).filter(lambda i, last=ids[-1]: i != last)))
    seg = np.repeat(np.asarray(ids), lengths)
    K = seg.shape[0]
    cuts = draw(st.lists(st.integers(1, max(K - 1, 1)), max_size=6)) if K > 1 else []
    block = np.zeros(K, np.int64)
    for c in cuts:
        block[c:] += 1
    return seg, block, lengths


@settings(max_examples=60, deadline=None)
@given(layout=layouts(), H=st.integers(1, 12), stride=st.integers(1, 12))
def test_windows_never_cross_a_segment_boundary(layout, H, stride):
    seg, block, lengths = layout
    if H > max(lengths):
        with pytest.raises(ValueError, match="rollout_steps"):
            dyn.rollout_windows(seg, block, H, stride)
        return
    rows, mask = dyn.rollout_windows(seg, block, H, stride)
    assert rows.shape == mask.shape and rows.shape[1] == H and mask[:, 0].all()
    seg_no = np.repeat(np.arange(len(lengths)), lengths)  # which segment, not just its id
    for r, m in zip(rows, mask, strict=True):
        real = r[m]
        np.testing.assert_array_equal(real, np.arange(real[0], real[0] + real.size))
        assert np.all(seg_no[real] == seg_no[real[0]])  # one segment
        assert np.all(block[real] == block[real[0]])  # one block
    covered = np.zeros(seg.shape[0], bool)
    covered[rows[mask]] = True
    assert covered.all()
    # the same windows as written out by hand
    want = np_windows(seg, block, H, stride)
    assert [list(r[m]) for r, m in zip(rows, mask, strict=True)] == want


# ---------------------------------------------------------------------------- training


def test_short_fit_with_rollouts_lowers_the_multistep_loss():
    """On a linear system, a plain MLP (no ARX start) trained a few epochs on 8-step rollouts
    lowers the 8-step loss on held-out data well below that of its initial weights."""
    x, u, y, seg = linear_data(2400, seed=5)
    xt, ut, yt, segt = linear_data(600, seed=6)
    cfg = dyn.FitConfig(
        epochs=15, batch_size=32, block_seconds=2.0, linear_skip=False, rollout_steps=8, seed=0
    )
    model, summary = dyn.fit(x, u, y, seg, config=cfg, **KW)
    init, _ = dyn.fit(x, u, y, seg, config=dataclasses.replace(cfg, epochs=1, lr=1e-14), **KW)
    rows, mask = dyn.rollout_windows(segt, None, 8, 1)

    def held_out(m):
        return float(dyn.rollout_loss(m.weights, m.normalizer, xt, ut, yt, rows, mask))

    assert held_out(model) < 0.2 * held_out(init), (held_out(model), held_out(init))
    assert summary.train_loss[-1] < 0.5 * summary.train_loss[0], summary.train_loss
    assert summary.best_val_loss < summary.val_loss[0], summary.val_loss


# ------------------------------------------------------------------------------ errors


@pytest.mark.parametrize("H", [0, -3])
def test_rollout_steps_below_one_is_refused(H):
    with pytest.raises(ValueError, match=r"FitConfig\.rollout_steps must be a positive integer"):
        dyn.FitConfig(rollout_steps=H)
    with pytest.raises(ValueError, match=r"FitConfig\.rollout_steps"):
        dyn.rollout_windows(np.zeros(5, np.int64), None, H, 1)


def test_rollout_steps_longer_than_every_segment_names_the_lengths():
    x, u, y, _ = linear_data(600)
    seg = np.repeat([0, 1, 2], [250, 200, 150])
    cfg = dyn.FitConfig(epochs=1, block_seconds=2.0, rollout_steps=251)
    with pytest.raises(ValueError, match=r"rollout_steps = 251 .*250, 200, 150.*at most 250"):
        dyn.fit(x, u, y, seg, config=cfg, **KW)
    # as long as the longest segment: accepted (windows end with their block)
    _, mask = dyn.rollout_windows(seg, None, 250, 50)
    assert mask.sum(1).max() == 250


@pytest.mark.parametrize("command", ["train", "validate"])
def test_cli_refuses_rollout_steps_below_one(command, tmp_path):
    from nnilqr.cli import app

    data = tmp_path / "log.csv"
    data.write_text("v_c,w_c,v,w,v_out,w_out,dt\n")
    args = {
        "train": ["train", "-v", "warthog", "-d", str(data), "-o", str(tmp_path / "m.npz")],
        "validate": ["validate", "--by-session", "-v", "warthog", "-d", str(data)],
    }[command]
    res = CliRunner().invoke(app, [*args, "--rollout-steps", "0"])
    assert res.exit_code != 0
    assert "--rollout-steps must be >= 1, got 0" in res.output


def _lag_csv(path, seconds: float, seed: int):
    """A warthog-paired CSV (20 Hz) of a first-order lag under held random commands."""
    rng = np.random.default_rng(seed)
    n = int(seconds / DT)
    cmd = np.repeat(rng.uniform([-2, -1], [2, 1], (n // 20 + 1, 2)), 20, axis=0)[:n]
    lines, x = ["v_c,w_c,v,w,v_out,w_out,dt"], np.zeros(2)
    for i in range(n):
        xn = x + 0.15 * (cmd[i] - x) + rng.normal(0, 0.005, 2)
        lines.append(",".join(f"{v:.9f}" for v in (*cmd[i], *x, *xn)) + f",{DT}")
        x = xn
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_passes_rollout_steps_to_the_fits(tmp_path):
    from nnilqr.cli import app

    a, b = _lag_csv(tmp_path / "a.csv", 30, 1), _lag_csv(tmp_path / "b.csv", 30, 2)
    out = tmp_path / "loso.json"
    res = CliRunner().invoke(
        app,
        ["validate", "--by-session", "-v", "warthog", "-d", f"{a}:one", "-d", f"{b}:two",
         "--epochs", "1", "--rollout-steps", "3", "--json", str(out), "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["fit_config"]["rollout_steps"] == 3
    model = tmp_path / "m.npz"
    res = CliRunner().invoke(
        app,
        ["train", "-v", "warthog", "-d", str(a), "-o", str(model), "--epochs", "1",
         "--rollout-steps", "1", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    cfg = dyn.load(model).metadata["training"]["config"]
    assert (cfg["rollout_steps"], cfg["rollout_stride"]) == (1, 1)  # the paper's loss
