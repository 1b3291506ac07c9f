"""Tests of nnilqr.dynamics: fit, split, whitening, Jacobians, jit, model file."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nnilqr
from nnilqr import dynamics as dyn

DT = 0.05
SAT = 1.5


def lag_data(K: int = 3000, seed: int = 0, segments: int = 5):
    """First-order lag with saturation: x+ = x + 0.2 (clip(u, -1.5, 1.5) - x), 2 channels,
    piecewise-constant random commands, ``segments`` contiguous segments."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-2.2, 2.2, (K // 15 + 1, 2)), 15, axis=0)[:K]
    x = np.zeros((K + 1, 2))
    for k in range(K):
        x[k + 1] = x[k] + 0.2 * (np.clip(u[k], -SAT, SAT) - x[k])
    seg = np.repeat(np.arange(segments), -(-K // segments))[:K]
    return x[:-1], u, x[1:], seg


FAST = dyn.FitConfig(
    epochs=40,
    batch_size=32,
    patience=15,
    block_seconds=10.0,
    rollout_steps=1,
    rollout_stride=1,
    seed=3,
)


@pytest.fixture(scope="module")
def lag_fit():
    x, u, y, seg = lag_data()
    model, summary = dyn.fit(
        x,
        u,
        y,
        seg,
        state_names=("v", "w"),
        control_names=("v_cmd", "w_cmd"),
        state_units=("m/s", "rad/s"),
        control_units=("m/s", "rad/s"),
        dt=DT,
        config=FAST,
        provenance={"source": "synthetic lag"},
        progress=False,
    )
    return model, summary, (x, u, y, seg)


def random_model(seed: int, activation: str = "relu", delta: bool = True, n: int = 2, m: int = 3):
    key = jax.random.PRNGKey(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    w = dyn.init_weights(k1, (n + m, 16, 16, n))
    w = tuple((W * (10.0 if i == len(w) - 1 else 1.0), b + 0.1) for i, (W, b) in enumerate(w))
    r = jax.random.uniform(k2, (4, n + m), minval=0.5, maxval=2.0)
    lin = 0.3 * jax.random.normal(k3, (n + m, n))
    norm = dyn.Normalizer(
        r[0], r[1], r[2, :n], r[3, :n], jnp.full((n,), 1.0 if delta else 0.0), lin
    )
    return dyn.MLPModel(
        w,
        norm,
        tuple(f"s{i}" for i in range(n)),
        tuple(f"c{i}" for i in range(m)),
        0.1,
        activation=activation,
    )


# ---------------------------------------------------------------------------- fitting


def test_fits_first_order_lag_with_saturation(lag_fit):
    model, summary, (x, u, y, _seg) = lag_fit
    pred = np.asarray(model.predict(x, u))
    rmse = np.sqrt(np.mean((pred - y) ** 2, axis=0))
    assert np.all(rmse < 0.02), rmse  # states span about +-1.5
    # the saturation is learned: a held command beyond the limit settles at the limit
    arx = model.arx
    assert arx is not None
    u_hold = jnp.array([2.1, -2.1])
    step = jax.jit(model.predict)
    xk, xa = jnp.zeros(2), np.zeros(2)
    for _ in range(60):
        xk = step(xk, u_hold)
        xa = np.asarray(arx.predict(xa, u_hold))
    err_mlp = np.abs(np.asarray(xk) - [SAT, -SAT])
    err_arx = np.abs(xa - [SAT, -SAT])
    assert np.all(err_mlp < 0.2), xk
    assert np.all(err_mlp < 0.6 * err_arx), (xk, xa)
    # and it beats the linear ARX fitted on the same rows, which cannot saturate
    arx_rmse = np.sqrt(np.mean((np.asarray(arx.predict(x, u)) - y) ** 2, axis=0))
    assert np.all(rmse < arx_rmse)
    assert summary.best_epoch >= 1 and summary.epochs_run <= FAST.epochs
    assert summary.n_train + summary.n_val == x.shape[0]
    assert len(summary.val_loss) == summary.epochs_run
    assert summary.best_val_loss == pytest.approx(min(summary.val_loss))


def test_whitening_uses_training_rows_only():
    x, u, y, seg = lag_data(K=1200, segments=4)
    x = x.copy()
    # make the later half very different, so train-only and all-row statistics disagree
    x[600:] += 5.0
    y = y.copy()
    y[600:] += 5.0
    cfg = dataclasses.replace(FAST, epochs=2, block_seconds=5.0)
    model, summary = dyn.fit(
        x,
        u,
        y,
        seg,
        state_names=("a", "b"),
        control_names=("c", "d"),
        dt=DT,
        config=cfg,
        progress=False,
    )
    tr = summary.split.train
    xu = np.concatenate([x, u], 1)
    np.testing.assert_allclose(model.normalizer.in_mean, xu[tr].mean(0), rtol=1e-12)
    np.testing.assert_allclose(model.normalizer.in_std, xu[tr].std(0), rtol=1e-12)
    np.testing.assert_allclose(model.normalizer.out_mean, (y - x)[tr].mean(0), atol=1e-14)
    np.testing.assert_allclose(model.normalizer.out_std, (y - x)[tr].std(0), rtol=1e-12)
    assert not np.allclose(model.normalizer.in_mean, xu.mean(0))


def test_fit_is_deterministic_for_a_seed():
    x, u, y, seg = lag_data(K=400, segments=2)
    cfg = dataclasses.replace(FAST, epochs=2, block_seconds=5.0)
    kw = dict(state_names=("a", "b"), control_names=("c", "d"), dt=DT, progress=False)
    m1, s1 = dyn.fit(x, u, y, seg, config=cfg, **kw)
    m2, s2 = dyn.fit(x, u, y, seg, config=cfg, **kw)
    m3, _ = dyn.fit(x, u, y, seg, config=dataclasses.replace(cfg, seed=4), **kw)
    for (W1, b1), (W2, b2) in zip(m1.weights, m2.weights, strict=True):
        np.testing.assert_array_equal(W1, W2)
        np.testing.assert_array_equal(b1, b2)
    assert s1.val_loss == s2.val_loss
    assert not np.array_equal(m1.weights[0][0], m3.weights[0][0])


def test_fit_rejects_bad_input():
    x, u, y, seg = lag_data(K=400)
    kw = dict(state_names=("a", "b"), control_names=("c", "d"), dt=DT, progress=False)
    xb = x.copy()
    xb[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"x has 1 non-finite rows.*row 7"):
        dyn.fit(xb, u, y, seg, **kw)
    with pytest.raises(ValueError, match="state names"):
        dyn.fit(x, u, y, seg, **{**kw, "state_names": ("a",)})
    with pytest.raises(ValueError, match="segment"):
        dyn.fit(x, u, y, seg[:-1], **kw)
    with pytest.raises(ValueError, match="expected x"):
        dyn.fit(x, u[:-1], y, seg, **kw)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("epochs", 0),
        ("batch_size", -1),
        ("lr", 0.0),
        ("lr", float("nan")),
        ("patience", 0),
        ("val_fraction", 1.0),
        ("val_fraction", 0.0),
        ("block_seconds", -2.0),
        ("weight_decay", -1e-3),
        ("hidden", ()),
        ("hidden", (64, 0)),
        ("activation", "sigmoidish"),
        ("lr_final_fraction", 0.0),
        ("warmup_epochs", -1),
        ("seed", 1.5),
    ],
)
def test_fitconfig_validation_names_the_parameter(field, value):
    with pytest.raises(ValueError, match=rf"FitConfig\.{field}"):
        dyn.FitConfig(**{field: value})


# ---------------------------------------------------------------------------- split


def _check_split(sp: dyn.Split, seg: np.ndarray):
    K = seg.shape[0]
    covered = np.zeros(K, dtype=int)
    for s, a, e, v in sp.blocks:
        assert 0 <= a < e <= K
        covered[a:e] += 1
        assert np.all(seg[a:e] == s) or True  # with t, a block may cross short segment breaks
        assert np.all(sp.val[a:e] == v), "a block is split between train and validation"
    assert np.all(covered == 1), "blocks must tile the rows exactly once"
    assert sp.val.any() and sp.train.any()


def test_split_is_by_whole_blocks_never_random_rows():
    seg = np.repeat([0, 1, 2], [700, 300, 1000])
    sp = dyn.block_split(seg, 0.05, val_fraction=0.2, block_seconds=5.0, seed=0)
    _check_split(sp, seg)
    L = 100  # 5 s at 20 Hz
    for s, a, e, _ in sp.blocks:
        assert np.all(seg[a:e] == s)  # without t, a block never spans a segment break
        assert e - a <= 1.5 * L
    # validation rows come in long runs (whole blocks), unlike a random-row split
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], sp.val.astype(int), [0]]))))[::2]
    assert runs.min() >= L / 2
    assert abs(sp.val.mean() - 0.2) < 0.06
    # a different seed draws different blocks
    sp2 = dyn.block_split(seg, 0.05, val_fraction=0.2, block_seconds=5.0, seed=1)
    assert not np.array_equal(sp.val, sp2.val)


def test_split_follows_time_axis_across_short_breaks():
    # 2000 rows at 20 Hz with a segment break every 5 rows (a gappy log) and a file restart
    seg = np.arange(2000) // 5
    t = np.concatenate([np.arange(1200) * 0.05, np.arange(800) * 0.05])
    sp = dyn.block_split(seg, 0.05, val_fraction=0.25, block_seconds=10.0, seed=0, t=t)
    _check_split(sp, seg)
    sizes = np.array([e - a for _, a, e, _ in sp.blocks])
    assert sizes.max() == 200 and len(sizes) == 10  # 60 s -> 6 blocks, 40 s -> 4 blocks
    assert any(a == 1200 for _, a, _, _ in sp.blocks)  # the restart starts a block


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 400), min_size=1, max_size=8),
    frac=st.floats(0.05, 0.6),
    block=st.floats(0.5, 30.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_split_property(lengths, frac, block, seed):
    seg = np.repeat(np.arange(len(lengths)), lengths)
    L = max(1, round(block / 0.05))

    def blocks_of(n: int) -> int:  # a last block under half a block joins the one before
        b = max(1, -(-n // L))
        return b - 1 if b > 1 and n - (b - 1) * L < L / 2 else b

    nblocks = sum(blocks_of(n) for n in lengths)
    if nblocks < 2:
        with pytest.raises(ValueError, match="block"):
            dyn.block_split(seg, 0.05, val_fraction=frac, block_seconds=block, seed=seed)
        return
    sp = dyn.block_split(seg, 0.05, val_fraction=frac, block_seconds=block, seed=seed)
    _check_split(sp, seg)
    for s, a, e, _ in sp.blocks:
        assert np.all(seg[a:e] == s)


# ---------------------------------------------------------------------------- jacobian, jit


@pytest.mark.parametrize(("activation", "delta"), [("relu", True), ("relu", False), ("tanh", True)])
def test_jacobian_matches_central_differences(activation, delta):
    model = random_model(1, activation, delta)
    rng = np.random.default_rng(0)
    eps = 1e-6
    pred, jac = jax.jit(model.predict), jax.jit(model.jacobian)
    jfwd = jax.jit(jax.jacfwd(model.predict, argnums=(0, 1)))
    for _ in range(5):
        x = rng.normal(size=2) * 2
        u = rng.normal(size=3) * 2
        A, B = jac(x, u)
        f = lambda xx, uu: np.asarray(pred(xx, uu))  # noqa: E731
        A_fd = np.stack([(f(x + eps * e, u) - f(x - eps * e, u)) / (2 * eps) for e in np.eye(2)], 1)
        B_fd = np.stack([(f(x, u + eps * e) - f(x, u - eps * e)) / (2 * eps) for e in np.eye(3)], 1)
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-7)
        assert A.dtype == jnp.float64
        # and equal to autodiff
        Aj, Bj = jfwd(jnp.asarray(x), jnp.asarray(u))
        np.testing.assert_allclose(A, Aj, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(B, Bj, rtol=1e-12, atol=1e-12)


def _sq_fast(w, nrm, x, u, act):
    return jnp.sum(dyn.mlp_step(w, nrm, x, u, act) ** 2)


def _sq_plain(w, nrm, x, u, act):
    return jnp.sum(dyn.mlp_apply(w, nrm, x, u, activation=act) ** 2)


@pytest.mark.parametrize(("activation", "delta"), [("relu", True), ("tanh", False)])
def test_mlp_step_derivatives_equal_the_plain_function(activation, delta):
    """mlp_step's analytic JVP rule: the same Jacobians as central differences and as autodiff
    of mlp_apply, forward and reverse, inside a larger function (extra zero tangents, as the
    controller's error state has), and the same gradient with respect to the weights."""
    model = random_model(2, activation, delta)
    w, nrm, act = model.weights, model.normalizer, model.activation
    plain = lambda x, u: dyn.mlp_apply(w, nrm, x, u, activation=act)  # noqa: E731
    fast = lambda x, u: dyn.mlp_step(w, nrm, x, u, act)  # noqa: E731

    def outer(step):  # a state of 4 with the model's 2 inside, as a tracking problem uses it
        return lambda z, u: jnp.concatenate([step(z[1:3] * 1.5, u), z[:1] * z[3:] + u[:1]])

    rng = np.random.default_rng(1)
    eps = 1e-6
    for _ in range(4):
        z = jnp.asarray(rng.normal(size=4) * 2)
        u = jnp.asarray(rng.normal(size=3) * 2)
        np.testing.assert_allclose(outer(fast)(z, u), outer(plain)(z, u), rtol=1e-14)
        for jac in (jax.jacfwd, jax.jacrev):
            got = jax.jit(jac(outer(fast), argnums=(0, 1)))(z, u)
            ref = jax.jit(jac(outer(plain), argnums=(0, 1)))(z, u)
            for a, b in zip(got, ref, strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)

        def f(zz, u=u):
            return np.asarray(outer(fast)(zz, u))

        A_fd = np.stack([(f(z + eps * e) - f(z - eps * e)) / (2 * eps) for e in np.eye(4)], 1)
        np.testing.assert_allclose(jax.jacfwd(outer(fast))(z, u), A_fd, rtol=1e-6, atol=1e-7)

        x2 = z[1:3]
        g_fast = jax.grad(_sq_fast)(w, nrm, x2, u, act)
        g_plain = jax.grad(_sq_plain)(w, nrm, x2, u, act)
        leaves = zip(
            jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_plain), strict=True
        )
        for a, b in leaves:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # batched points take the plain function's derivative
    X, U = jnp.asarray(rng.normal(size=(5, 2))), jnp.asarray(rng.normal(size=(5, 3)))
    tx = jnp.asarray(rng.normal(size=(5, 2)))
    _, t_fast = jax.jvp(lambda x: dyn.mlp_step(w, nrm, x, U, act), (X,), (tx,))
    _, t_plain = jax.jvp(lambda x: dyn.mlp_apply(w, nrm, x, U, activation=act), (X,), (tx,))
    np.testing.assert_allclose(t_fast, t_plain, rtol=1e-12, atol=1e-12)


def test_predict_and_jacobian_batched_equal_unbatched(lag_fit):
    model = lag_fit[0]
    rng = np.random.default_rng(5)
    X, U = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))
    P = model.predict(X, U)
    A, B = model.jacobian(X, U)
    assert P.shape == (7, 2) and A.shape == (7, 2, 2) and B.shape == (7, 2, 2)
    for i in range(7):
        np.testing.assert_allclose(P[i], model.predict(X[i], U[i]), rtol=1e-14, atol=1e-15)
        Ai, Bi = model.jacobian(X[i], U[i])
        np.testing.assert_allclose(A[i], Ai, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(B[i], Bi, rtol=1e-14, atol=1e-15)


def test_model_and_pure_apply_work_inside_jit(lag_fit):
    model = lag_fit[0]
    x, u = jnp.array([0.3, -0.2]), jnp.array([1.0, 0.5])

    @jax.jit
    def step(mdl, x, u):
        A, B = mdl.jacobian(x, u)
        return mdl.predict(x, u), A, B

    p, A, B = step(model, x, u)
    np.testing.assert_allclose(p, model.predict(x, u), rtol=1e-14)
    np.testing.assert_allclose(A, model.jacobian(x, u)[0], rtol=1e-14)
    np.testing.assert_allclose(B, model.jacobian(x, u)[1], rtol=1e-14)
    # weights through params of a pure function (how vehicle problems pass them to iLQR)
    params = {"weights": model.weights, "norm": model.normalizer}
    f = jax.jit(lambda x, u, p: dyn.mlp_apply(p["weights"], p["norm"], x, u))
    np.testing.assert_allclose(f(x, u, params), p, rtol=1e-14)
    # differentiable with respect to the weights too
    g = jax.grad(lambda p: jnp.sum(dyn.mlp_apply(p["weights"], p["norm"], x, u) ** 2))(params)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(g))
    leaves = jax.tree_util.tree_leaves(model)
    assert len(leaves) == 2 * len(model.weights) + 6  # names, dt, metadata are static


# ---------------------------------------------------------------------------- model file


def test_save_load_round_trip_is_exact(lag_fit, tmp_path):
    model = lag_fit[0]
    path = dyn.save(model, tmp_path / "m.npz")
    back = dyn.load(path)
    for (W1, b1), (W2, b2) in zip(model.weights, back.weights, strict=True):
        np.testing.assert_array_equal(W1, W2)
        np.testing.assert_array_equal(b1, b2)
    for a, b in zip(
        jax.tree_util.tree_leaves(model.normalizer),
        jax.tree_util.tree_leaves(back.normalizer),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert back.state_names == ("v", "w") and back.control_units == ("m/s", "rad/s")
    assert back.dt == model.dt and back.metadata == model.metadata
    assert back.metadata_json == model.metadata_json
    meta = back.metadata
    assert meta["version"] == nnilqr.__version__
    assert meta["architecture"]["hidden"] == [64, 64]
    assert meta["provenance"] == {"source": "synthetic lag"}
    assert meta["split"]["rows"] == lag_fit[2][0].shape[0]
    np.testing.assert_array_equal(back.arx.A, model.arx.A)
    x = np.array([[0.1, 0.2], [1.0, -1.0]])
    np.testing.assert_array_equal(back.predict(x, x), model.predict(x, x))


def test_load_errors_name_the_file(lag_fit, tmp_path):
    missing = tmp_path / "nope.npz"
    with pytest.raises(FileNotFoundError, match=r"nope\.npz"):
        dyn.load(missing)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    with pytest.raises(dyn.ModelFileError, match=r"garbage\.npz"):
        dyn.load(garbage)
    good = dyn.save(lag_fit[0], tmp_path / "good.npz")
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(good.read_bytes()[:500])
    with pytest.raises(dyn.ModelFileError, match=r"trunc\.npz"):
        dyn.load(truncated)
    nometa = tmp_path / "nometa.npz"
    np.savez(nometa, W0=np.zeros((2, 2)))
    with pytest.raises(dyn.ModelFileError, match=r"nometa.npz.*metadata"):
        dyn.load(nometa)
    z = dict(np.load(good))
    header = json.loads(str(z["metadata"]))
    other = tmp_path / "other.npz"
    np.savez(other, **{**z, "metadata": np.array(json.dumps({**header, "format": "x/9"}))})
    with pytest.raises(dyn.ModelFileError, match=r"other.npz.*incompatible"):
        dyn.load(other)
    short = tmp_path / "short.npz"
    np.savez(short, **{k: v for k, v in z.items() if k != "W1"})
    with pytest.raises(dyn.ModelFileError, match=r"short.npz.*W1"):
        dyn.load(short)
    badshape = tmp_path / "badshape.npz"
    np.savez(badshape, **{**z, "norm_in_std": np.ones(7)})
    with pytest.raises(dyn.ModelFileError, match=r"badshape.npz.*norm_in_std"):
        dyn.load(badshape)
    with pytest.raises(ValueError, match=r"\.npz"):
        dyn.save(lag_fit[0], tmp_path / "m.json")


@pytest.mark.parametrize(
    ("array", "value", "match"),
    [
        ("W0", np.nan, r"'W0'.*non-finite"),
        ("b1", np.inf, r"'b1'.*non-finite"),
        ("norm_linear", -np.inf, r"'norm_linear'.*non-finite"),
        ("norm_in_mean", np.nan, r"'norm_in_mean'.*non-finite"),
        ("norm_in_std", 0.0, r"'norm_in_std'.*std.*<= 0"),
        ("norm_in_std", -1.0, r"'norm_in_std'.*std.*<= 0"),
        ("norm_out_std", 0.0, r"'norm_out_std'.*std.*<= 0"),
        ("norm_out_std", np.inf, r"'norm_out_std'.*non-finite"),
    ],
)
def test_load_refuses_nonfinite_or_degenerate_arrays(tmp_path, array, value, match):
    good = dyn.save(random_model(0), tmp_path / "good.npz")
    z = dict(np.load(good))
    bad = np.array(z[array], dtype=np.float64)
    bad.reshape(-1)[0] = value
    path = tmp_path / "bad.npz"
    np.savez(path, **{**z, array: bad})
    with pytest.raises(dyn.ModelFileError, match=rf"bad\.npz.*{match}") as err:
        dyn.load(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("array", "factor"),
    [("W2", 1e300), ("norm_out_std", 1e200), ("norm_in_std", 1e-300)],
)
def test_load_refuses_a_model_whose_prediction_overflows(lag_fit, tmp_path, array, factor):
    """Every entry finite and every std positive, but the one-step prediction over the
    training data's own range is no vehicle's: refused at load, naming the file."""
    good = dyn.save(lag_fit[0], tmp_path / "good.npz")
    assert dyn.load(good).predict(np.zeros(2), np.zeros(2)) is not None  # the good one loads
    z = dict(np.load(good))
    # the training data's range, as `nnilqr train` stores it with the coverage
    header = json.loads(str(z["metadata"]))
    mean, std = z["norm_in_mean"], z["norm_in_std"]
    header.setdefault("metadata", {})["coverage"] = {
        "minimum": (mean - 3 * std).tolist(), "maximum": (mean + 3 * std).tolist(),
        "mean": mean.tolist(),
    }  # fmt: skip
    z["metadata"] = np.array(json.dumps(header))
    ranged = tmp_path / "ranged.npz"
    np.savez(ranged, **z)
    dyn.load(ranged)  # the same model with its range: loads
    path = tmp_path / "bad.npz"
    np.savez(path, **{**z, array: np.asarray(z[array], dtype=np.float64) * factor})
    with pytest.raises(dyn.ModelFileError, match=r"bad\.npz: the model predicts a one-step"):
        dyn.load(path)


def test_load_refuses_a_file_that_is_no_npz(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("x,y,v\n0,0,1\n")
    with pytest.raises(dyn.ModelFileError, match=r"notes\.npz: not an nnilqr model .*zip"):
        dyn.load(text)
    with pytest.raises(dyn.ModelFileError, match=r"a directory"):
        dyn.load(tmp_path)


def test_save_is_atomic_and_can_refuse_to_overwrite(tmp_path, monkeypatch):
    model = random_model(0)
    path = dyn.save(model, tmp_path / "sub" / "m.npz")
    before = path.read_bytes()
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not a private temp file's 0600
    with pytest.raises(FileExistsError, match=r"m\.npz"):
        dyn.save(random_model(1), path, overwrite=False)
    assert path.read_bytes() == before

    # a save that fails while writing leaves the old file intact and no temporary behind
    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        dyn.save(random_model(1), path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["m.npz"]
    dyn.save(random_model(1), path)  # overwrite=True is the default
    assert path.read_bytes() != before
    assert sorted(p.name for p in path.parent.iterdir()) == ["m.npz"]
    fresh = dyn.save(model, tmp_path / "new.npz", overwrite=False)
    np.testing.assert_array_equal(dyn.load(fresh).weights[0][0], model.weights[0][0])


def test_model_construction_checks_shapes():
    m = random_model(0)
    with pytest.raises(ValueError, match="layer shapes"):
        dyn.MLPModel(m.weights, m.normalizer, ("a",), ("b", "c", "d"), 0.1)
    with pytest.raises(ValueError, match="dt"):
        dyn.MLPModel(m.weights, m.normalizer, m.state_names, m.control_names, -1.0)
    with pytest.raises(ValueError, match="state_units"):
        dyn.MLPModel(m.weights, m.normalizer, m.state_names, m.control_names, 0.1, ("m/s",))


def test_plain_mlp_and_rollout_windows():
    x, u, y, seg = lag_data(K=600, segments=3)
    kw = dict(state_names=("a", "b"), control_names=("c", "d"), dt=DT, progress=False)
    cfg = dyn.FitConfig(epochs=2, block_seconds=3.0, linear_skip=False, rollout_steps=4)
    model, _ = dyn.fit(x, u, y, seg, config=cfg, **kw)
    np.testing.assert_array_equal(model.normalizer.linear, 0.0)  # the paper's plain MLP
    assert model.metadata["architecture"]["linear_skip"] is False
    assert model.predict_delta
    # the affine start of linear_skip is the least-squares fit: with no epochs of change
    # (lr tiny) the model's one-step error equals the ARX's
    cfg2 = dyn.FitConfig(epochs=1, lr=1e-12, block_seconds=3.0, rollout_steps=1)
    m2, _ = dyn.fit(x, u, y, seg, config=cfg2, **kw)
    err = np.sqrt(np.mean((np.asarray(m2.predict(x, u)) - y) ** 2))
    err_arx = np.sqrt(np.mean((np.asarray(m2.arx.predict(x, u)) - y) ** 2))
    assert err == pytest.approx(err_arx, rel=1e-6)
    # windows longer than every block (60 rows) are cut at the block's end, not refused
    _m3, s3 = dyn.fit(x, u, y, seg, config=dataclasses.replace(cfg, rollout_steps=150), **kw)
    assert s3.epochs_run == 2 and np.isfinite(s3.best_val_loss)
    # longer than every segment (200 rows): refused, naming the parameter and the lengths
    with pytest.raises(ValueError, match=r"rollout_steps = 500 .*200, 200, 200"):
        dyn.fit(x, u, y, seg, config=dataclasses.replace(cfg, rollout_steps=500), **kw)


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 30), min_size=1, max_size=12),
    H=st.integers(1, 12),
    stride=st.integers(1, 12),
)
def test_rollout_windows_cover_every_row_and_never_cross_a_run(lengths, H, stride):
    run_key = np.repeat(np.arange(len(lengths)), lengths)
    rows, mask = dyn._windows(run_key, H, min(stride, H))
    assert rows.shape == mask.shape == (rows.shape[0], H)
    assert np.all(mask[:, 0])  # a window always holds its first step
    # real steps are consecutive rows of one run; padding repeats the last real row
    assert np.all(run_key[rows] == run_key[rows[:, :1]])
    real = np.where(mask, rows - rows[:, :1], -1)
    assert np.all(real[mask] == np.nonzero(mask)[1])
    n_real = mask.sum(1)
    assert np.all(rows[np.arange(len(rows)), n_real - 1] == rows[:, -1])
    # every row of every run is a real step of some window, short runs included
    covered = np.zeros(run_key.shape[0], bool)
    covered[rows[mask]] = True
    assert covered.all()
    # a window is full (H steps) whenever its run has H rows left
    run_end = np.cumsum(lengths)[run_key[rows[:, 0]]]
    left = run_end - rows[:, 0]
    np.testing.assert_array_equal(n_real, np.minimum(H, left))


def test_multistep_training_on_many_short_segments_improves_on_arx():
    """A log cut into segments mostly shorter than the rollout window (as the TAMU Warthog
    log's exact pairs are: median 3 pairs) must still train: every pair is used, training
    does not stop at epoch 1 with a growing validation loss, and the MLP beats the ARX fit it
    starts from (the saturating lag is nonlinear)."""
    x, u, y, _ = lag_data(K=3000, seed=5)
    rng = np.random.default_rng(1)
    seg = np.repeat(np.arange(3000), rng.integers(2, 9, 3000))[:3000]  # runs of 2..8 rows
    cut = np.flatnonzero(np.diff(seg) != 0) + 1
    assert np.median(np.diff(np.r_[0, cut, 3000])) <= 5
    # a window as long as the longest run (8): most runs are shorter than it
    cfg = dyn.FitConfig(epochs=30, batch_size=64, patience=10, rollout_steps=8, seed=2)
    kw = dict(state_names=("a", "b"), control_names=("c", "d"), dt=DT, progress=False)
    model, summary = dyn.fit(x[:2400], u[:2400], y[:2400], seg[:2400], config=cfg, **kw)
    assert summary.best_epoch > 1, summary.val_loss
    assert summary.best_val_loss < 0.7 * summary.val_loss[0], summary.val_loss
    # held-out rows (never seen, not even for early stopping): one-step error below ARX's
    xt, ut, yt = x[2400:], u[2400:], y[2400:]
    rmse = np.sqrt(np.mean((np.asarray(model.predict(xt, ut)) - yt) ** 2, axis=0))
    arx_rmse = np.sqrt(np.mean((np.asarray(model.arx.predict(xt, ut)) - yt) ** 2, axis=0))
    assert np.all(rmse < 0.8 * arx_rmse), (rmse, arx_rmse)


# ---------------------------------------------------------------------------- ensembles


def _same_model(a: dyn.MLPModel, b: dyn.MLPModel) -> None:
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_ensemble_of_one_is_the_single_model_and_members_differ_by_seed(lag_fit):
    model, _, (x, u, y, seg) = lag_fit
    kw = dict(
        state_names=("v", "w"), control_names=("v_cmd", "w_cmd"), state_units=("m/s", "rad/s"),
        control_units=("m/s", "rad/s"), dt=DT, config=FAST,
        provenance={"source": "synthetic lag"}, progress=False,
    )  # fmt: skip
    (one,), _ = dyn.fit_ensemble(x, u, y, seg, members=1, **kw)
    _same_model(one, model)
    # K = 1: the paper's model, unchanged (metadata equal but for the timings)
    drop = ("wall_time_s", "compile_time_s", "samples_per_s")
    strip = lambda m: {**m, "training": {k: v for k, v in m["training"].items() if k not in drop}}  # noqa: E731
    assert strip(one.metadata) == strip(model.metadata) and "ensemble" not in one.metadata
    two, sums = dyn.fit_ensemble(x[:1500], u[:1500], y[:1500], seg[:1500], members=2, **kw)
    assert [m.metadata["ensemble"]["seed"] for m in two] == [FAST.seed, FAST.seed + 1]
    assert not np.array_equal(two[0].weights[0][0], two[1].weights[0][0])
    assert len(sums) == 2
    with pytest.raises(ValueError, match="members"):
        dyn.fit_ensemble(x, u, y, seg, members=0, **kw)


def test_ensemble_file_round_trip_and_old_files_load_as_one_member(tmp_path):
    members = [random_model(s) for s in (0, 1, 2)]
    path = dyn.save(members[0], tmp_path / "e.npz", members=members[1:])
    back = dyn.load_ensemble(path)
    assert len(back) == 3
    for a, b in zip(members, back, strict=True):
        _same_model(a, b)
    _same_model(dyn.load(path), members[0])  # load: member 0, the model the MPC plans on
    single = dyn.save(members[0], tmp_path / "one.npz")
    assert len(dyn.load_ensemble(single)) == 1
    # a file without the "members" header entry (written before ensembles) is K = 1
    with np.load(single) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["metadata"][()]))
    del header["members"]
    arrays["metadata"] = np.array(json.dumps(header))
    np.savez(tmp_path / "old.npz", **arrays)
    (old,) = dyn.load_ensemble(tmp_path / "old.npz")
    _same_model(old, members[0])
    # a corrupt member is refused, naming it
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["m2_W1"] = arrays["m2_W1"] * np.nan
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(dyn.ModelFileError, match=r"bad\.npz.*m2_W1.*non-finite"):
        dyn.load_ensemble(tmp_path / "bad.npz")
    other = random_model(3, n=3)
    with pytest.raises(ValueError, match="member 1 differs"):
        dyn.save(members[0], tmp_path / "x.npz", members=[other])


def test_spread_is_zero_for_identical_members_and_positive_otherwise():
    from nnilqr import validation as val

    rng = np.random.default_rng(0)
    a, b = random_model(4), random_model(5)
    x = rng.uniform(-1, 1, size=(400, 2))
    u = rng.uniform(-1, 1, size=(400, 3))
    y = np.asarray(a.predict(x, u))
    seg = np.zeros(400, np.int64)
    same = val.ensemble_spread([a, a, a], x, u, y, seg, horizons=(0.5,))
    for key in same.spread:
        np.testing.assert_allclose(same.spread[key], 0.0, atol=1e-12)
        assert np.all(np.isnan(same.correlation[key]))  # no spread: no correlation
    np.testing.assert_allclose(same.rmse["one_step_rmse"], 0.0, atol=1e-12)
    two = val.ensemble_spread([a, b], x, u, y, seg, horizons=(0.5,))
    # two members: the spread is half their difference, exactly
    d = np.asarray(b.predict(x, u)) - np.asarray(a.predict(x, u))
    np.testing.assert_allclose(
        two.spread["one_step_rmse"], np.sqrt(np.mean((d / 2) ** 2, axis=0)), rtol=1e-10
    )
    assert np.all(two.spread["rollout_0.5s_rmse"] > 0)
    json.dumps(two.to_json())
    assert two.rich_table().row_count == 2 * 2
