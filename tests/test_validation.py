"""Tests of nnilqr.validation: ARX, rollout windows, hand-computable RMSE, table and errors."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

import nnilqr  # noqa: F401  (float64)
from nnilqr import dynamics as dyn
from nnilqr import validation as val


def constant_step_model(step: float, n: int = 1, m: int = 1, dt: float = 0.5) -> dyn.MLPModel:
    """An MLPModel that predicts exactly ``x + step``: zero weights, delta target with mean
    ``step`` (so the rollout is hand-computable)."""
    h = 4
    w = (
        (jnp.zeros((n + m, h)), jnp.zeros(h)),
        (jnp.zeros((h, n)), jnp.zeros(n)),
    )
    norm = dyn.Normalizer(
        jnp.zeros(n + m),
        jnp.ones(n + m),
        jnp.full(n, step),
        jnp.ones(n),
        jnp.ones(n),
        jnp.zeros((n + m, n)),
    )
    return dyn.MLPModel(w, norm, tuple(f"x{i}" for i in range(n)), ("u",), dt)


def ramp_data(K: int = 40, segments: int = 2):
    """x_t = t within each segment (x_{t+1} = x_t + 1), u = 0."""
    seg = np.repeat(np.arange(segments), K // segments)
    x = np.concatenate([np.arange(K // segments, dtype=float)] * segments)[:, None]
    return x, np.zeros((K, 1)), x + 1.0, seg


def test_arx_recovers_a_known_linear_system_exactly():
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.05, 0.0], [-0.1, 0.8, 0.02], [0.0, 0.1, 0.95]])
    B = rng.normal(size=(3, 2))
    c = np.array([0.1, -0.2, 0.3])
    x = rng.normal(size=(200, 3))
    u = rng.normal(size=(200, 2))
    y = x @ A.T + u @ B.T + c
    arx = val.fit_arx(x, u, y)
    np.testing.assert_allclose(arx.A, A, atol=1e-12)
    np.testing.assert_allclose(arx.B, B, atol=1e-12)
    np.testing.assert_allclose(arx.c, c, atol=1e-12)
    np.testing.assert_allclose(arx.predict(x[0], u[0]), y[0], atol=1e-12)
    back = dyn.ArxModel.from_dict(json.loads(json.dumps(arx.to_dict())))
    for k in ("A", "B", "c"):
        np.testing.assert_array_equal(getattr(back, k), getattr(arx, k))  # JSON is exact
    with pytest.raises(ValueError, match="too few"):
        val.fit_arx(x[:3], u[:3], y[:3])


def test_rollout_starts_respect_segments():
    seg = np.array([0, 0, 0, 1, 1, 1, 1, 2])
    np.testing.assert_array_equal(val.rollout_starts(seg, 3, None), [0, 3, 4])
    np.testing.assert_array_equal(val.rollout_starts(seg, 1, None), np.arange(8))
    assert val.rollout_starts(seg, 5, None).size == 0
    # subsampling keeps evenly spaced starts, including both ends
    s = val.rollout_starts(np.zeros(1000, int), 10, 5)
    assert s.size == 5 and s[0] == 0 and s[-1] == 990  # 991 valid starts
    assert np.all(np.abs(np.diff(s) - 247.5) <= 1)
    # a segment id that comes back later is a new run, not a continuation
    np.testing.assert_array_equal(val.rollout_starts(np.array([0, 0, 1, 0, 0]), 2, None), [0, 3])
    with pytest.raises(ValueError, match="horizon"):
        val.rollout_starts(seg, 0, None)


@settings(max_examples=50, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 30), min_size=1, max_size=6),
    H=st.integers(1, 12),
)
def test_rollout_starts_property(lengths, H):
    seg = np.repeat(np.arange(len(lengths)), lengths)
    starts = val.rollout_starts(seg, H, None)
    assert starts.size == sum(max(0, n - H + 1) for n in lengths)
    for k in starts:
        assert np.all(seg[k : k + H] == seg[k])


def test_rollout_rmse_on_a_hand_computable_case():
    x, u, y, seg = ramp_data(K=40, segments=2)  # two segments of 20 rows
    exact = constant_step_model(1.0)  # x + 1: the true system
    arx = dyn.ArxModel(np.eye(1), np.zeros((1, 1)), np.array([0.5]))  # x + 0.5
    tab = val.validate(exact, x, u, y, seg, 0.5, arx=arx, max_starts=None)
    # 1 s = 2 steps, 3 s = 6 steps at dt = 0.5
    assert tab.horizon_steps == {"rollout_1s_rmse": 2, "rollout_3s_rmse": 6}
    assert tab.n_starts == {"rollout_1s_rmse": 2 * 19, "rollout_3s_rmse": 2 * 15}
    v = tab.values
    # persistence: error j after j steps -> RMSE over steps 1..H = sqrt((H+1)(2H+1)/6)
    assert v["one_step_rmse"]["persistence"][0] == pytest.approx(1.0)
    assert v["rollout_1s_rmse"]["persistence"][0] == pytest.approx(math.sqrt(3 * 5 / 6))
    assert v["rollout_3s_rmse"]["persistence"][0] == pytest.approx(math.sqrt(7 * 13 / 6))
    # ARX steps 0.5 per step: half the persistence error
    assert v["rollout_3s_rmse"]["arx"][0] == pytest.approx(0.5 * math.sqrt(7 * 13 / 6))
    assert v["one_step_rmse"]["arx"][0] == pytest.approx(0.5)
    for metric in val.METRICS:
        assert v[metric]["mlp"][0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(tab.improvement("rollout_3s_rmse"), [100.0])
    j = tab.to_json()
    assert set(j) == {"x0"}
    assert set(j["x0"]) == set(val.METRICS)
    for metric in val.METRICS:
        assert set(j["x0"][metric]) == {"mlp", "arx", "persistence"}
    assert j["x0"]["one_step_rmse"]["persistence"] == pytest.approx(1.0)
    json.dumps(j)  # serializable


def test_rollout_matches_a_python_loop():
    model = constant_step_model(0.25, n=1)
    rng = np.random.default_rng(2)
    X0 = rng.normal(size=(3, 1))
    U = rng.normal(size=(3, 4, 1))
    out = np.asarray(val.rollout(model.predict, X0, U))
    assert out.shape == (3, 4, 1)
    for s in range(3):
        xk = X0[s]
        for j in range(4):
            xk = np.asarray(model.predict(xk, U[s, j]))
            np.testing.assert_allclose(out[s, j], xk, rtol=1e-14)


def test_short_segments_give_nan_and_json_null():
    x, u, y, seg = ramp_data(K=40, segments=8)  # segments of 5 rows: no 3 s (6-step) rollout
    model = constant_step_model(1.0)
    arx = val.fit_arx(x, u, y)
    tab = val.validate(model, x, u, y, seg, arx=arx)
    assert tab.n_starts["rollout_3s_rmse"] == 0
    assert np.isnan(tab.values["rollout_3s_rmse"]["mlp"]).all()
    assert tab.to_json()["x0"]["rollout_3s_rmse"] == {"mlp": None, "arx": None, "persistence": None}
    assert tab.info()["improvement_over_arx_percent"]["x0"]["rollout_3s_rmse"] is None
    console = Console(record=True, width=140)
    tab.print(console)
    text = console.export_text()
    assert "n/a" in text and "MLP vs ARX" in text and "rollout_1s_rmse" in text


def test_validate_uses_the_stored_arx_and_checks_input(tmp_path):
    rng = np.random.default_rng(1)
    K = 600
    u = np.repeat(rng.uniform(-1, 1, (K // 10, 1)), 10, axis=0)
    x = np.zeros((K + 1, 1))
    for k in range(K):
        x[k + 1] = 0.9 * x[k] + 0.1 * np.tanh(3 * u[k])
    seg = np.repeat([0, 1], K // 2)
    cfg = dyn.FitConfig(epochs=3, block_seconds=3.0, rollout_steps=1, rollout_stride=1)
    model, _ = dyn.fit(
        x[:-1],
        u,
        x[1:],
        seg,
        state_names=("v",),
        control_names=("u",),
        dt=0.05,
        config=cfg,
        progress=False,
    )
    back = dyn.load(dyn.save(model, tmp_path / "m.npz"))
    t1 = val.validate(model, x[:-1], u, x[1:], seg)
    t2 = val.validate(back, x[:-1], u, x[1:], seg, 0.05, state_names=("v",))
    assert t1.to_json() == t2.to_json()  # the ARX came back from the file
    with pytest.raises(ValueError, match="dt"):
        val.validate(model, x[:-1], u, x[1:], seg, 0.1)
    with pytest.raises(ValueError, match="states"):
        val.validate(model, x[:-1], u, x[1:], seg, state_names=("w",))
    with pytest.raises(ValueError, match="m=2"):
        val.validate(model, x[:-1], np.hstack([u, u]), x[1:], seg)
    bare = model.replace_metadata(arx=None)
    with pytest.raises(ValueError, match="no ARX"):
        val.validate(bare, x[:-1], u, x[1:], seg)
    xb = x[:-1].copy()
    xb[3] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        val.validate(model, xb, u, x[1:], seg)


def test_leave_one_session_out_holds_each_session_out_and_tabulates_it() -> None:
    rng = np.random.default_rng(0)
    K = 900
    u = np.repeat(rng.uniform(-1, 1, (K // 15, 1)), 15, axis=0)
    x = np.zeros((K + 1, 1))
    for k in range(K):
        x[k + 1] = 0.8 * x[k] + 0.2 * u[k]
    session = np.repeat([0, 1, 2], K // 3)
    folds = val.leave_one_session_out(
        x[:-1], u, x[1:], session, session, ("a", "b", "c", "empty"),
        state_names=("v",), control_names=("c",), dt=0.1, state_units=("m/s",),
        config=dyn.FitConfig(epochs=1, hidden=(8,), block_seconds=3.0),
    )  # fmt: skip
    assert [f.session for f in folds] == ["a", "b", "c"]  # a session without pairs is skipped
    assert all(f.train_pairs == 600 and f.test_pairs == 300 for f in folds)
    assert folds[1].table.label == "held-out session b"
    # the held-out session's data never reached its model: ARX fitted on the others only
    arx_b = dyn.fit_arx(x[:-1][session != 1], u[session != 1], x[1:][session != 1])
    np.testing.assert_allclose(folds[1].model.arx.A, arx_b.A, atol=1e-12)
    buf = Console(file=None, width=200, record=True)
    buf.print(val.loso_table(folds))
    text = buf.export_text()
    assert "3s MLP/ARX" in text and "v [m/s]" in text
    assert "n/a (ARX exact)" in text  # the data are exactly linear: ARX is exact
    assert json.loads(json.dumps(folds[0].to_json()))["session"] == "a"
    with pytest.raises(ValueError, match="two sessions"):
        val.leave_one_session_out(
            x[:-1], u, x[1:], session, np.zeros(K, int), ("a",),
            state_names=("v",), control_names=("c",), dt=0.1,
        )  # fmt: skip


def _lag_csv(path, seconds: float = 40.0, seed: int = 0):
    """A warthog-paired CSV (20 Hz) of a first-order lag driven by held random commands."""
    rng = np.random.default_rng(seed)
    dt, n = 0.05, int(seconds / 0.05)
    cmd = np.repeat(rng.uniform([-2, -1], [2, 1], size=(n // 20 + 1, 2)), 20, axis=0)[:n]
    lines, x = ["v_c,w_c,v,w,v_out,w_out,dt"], np.zeros(2)
    for i in range(n):
        xn = x + 0.15 * (cmd[i] - x) + rng.normal(0, 0.005, 2)
        lines.append(
            f"{cmd[i, 0]:.6f},{cmd[i, 1]:.6f},{x[0]:.9f},{x[1]:.9f},{xn[0]:.9f},{xn[1]:.9f},{dt}"
        )
        x = xn
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_train_ensemble_then_validate_adapt_reports_spread_and_adaptation(tmp_path):
    from typer.testing import CliRunner

    from nnilqr.cli import app

    runner = CliRunner()
    csv = _lag_csv(tmp_path / "lag.csv")
    model = tmp_path / "m.npz"
    res = runner.invoke(
        app,
        ["train", "-v", "warthog", "-d", str(csv), "-o", str(model), "--epochs", "2",
         "--ensemble", "2", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(dyn.load_ensemble(model)) == 2
    out = tmp_path / "v.json"
    res = runner.invoke(
        app,
        ["validate", "-m", str(model), "-d", f"{csv}:lag", "--adapt", "--forgetting", "0.99",
         "--json", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "online adaptation" in res.output and "ensemble spread" in res.output
    doc = json.loads(out.read_text())
    (ad,) = doc["adaptation"]
    assert ad["label"] == "lag" and ad["config"]["forgetting"] == 0.99
    for per in ad["outputs"].values():
        for vals in per.values():
            assert vals["fixed"] >= 0 and vals["adapted"] >= 0
    spread = doc["ensemble_spread"]
    assert spread["members"] == 2
    assert all(v["spread"] > 0 for per in spread["outputs"].values() for v in per.values())
    res = runner.invoke(app, ["validate", "-m", str(model), "-d", str(csv), "--forgetting", "0"])
    assert res.exit_code != 0 and "--forgetting" in res.output
