"""Tests of nnilqr.adaptation (RLS on the last layer) and of its past-only evaluation."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nnilqr  # noqa: F401  (float64)
from nnilqr import dynamics as dyn
from nnilqr import validation as val
from nnilqr.adaptation import AdaptationConfig, RLSAdapter, YawGain, hidden_features


def random_model(seed: int = 0, n: int = 2, m: int = 2, hidden=(16, 16)) -> dyn.MLPModel:
    """A random increment MLP with a non-trivial normalizer and skip term."""
    rng = np.random.default_rng(seed)
    layers = dyn.init_weights(jax.random.PRNGKey(seed), (n + m, *hidden, n))
    layers = (*layers[:-1], (layers[-1][0] * 5.0, jnp.asarray(rng.normal(size=n) * 0.1)))
    norm = dyn.Normalizer(
        jnp.asarray(rng.normal(size=n + m) * 0.3),
        jnp.asarray(rng.uniform(0.5, 2.0, size=n + m)),
        jnp.asarray(rng.normal(size=n) * 0.01),
        jnp.asarray(rng.uniform(0.05, 0.2, size=n)),
        jnp.ones(n),
        jnp.asarray(rng.normal(size=(n + m, n)) * 0.1),
    )
    names = tuple(f"x{i}" for i in range(n)), tuple(f"u{i}" for i in range(m))
    return dyn.MLPModel(layers, norm, *names, dt=0.05)


def perturbed(model: dyn.MLPModel, seed: int, scale: float = 0.3) -> dyn.MLPModel:
    """The same model with its last layer, bias and skip term moved by a known amount."""
    rng = np.random.default_rng(seed)
    W, b = model.weights[-1]
    W2 = W + rng.normal(size=W.shape) * scale
    b2 = b + rng.normal(size=b.shape) * scale
    lin2 = model.normalizer.linear + rng.normal(size=model.normalizer.linear.shape) * scale
    return dataclasses.replace(
        model,
        weights=(*model.weights[:-1], (W2, b2)),
        normalizer=dataclasses.replace(model.normalizer, linear=lin2),
    )


def drive(model: dyn.MLPModel, K: int, seed: int, noise: float = 0.0):
    """States and commands of ``model`` driven by random commands: x [K, n], u, x_next."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.5, 1.5, size=(K, model.m))
    x = np.zeros((K, model.n))
    y = np.zeros((K, model.n))
    xx = np.zeros(model.n)
    for k in range(K):
        x[k] = xx
        xx = np.asarray(model.predict(xx, u[k])) + noise * rng.normal(size=model.n)
        y[k] = xx
    return x, u, y


def samples(model: dyn.MLPModel, K: int, seed: int):
    """Independent random steps of ``model``: x [K, n], u [K, m], x_next [K, n]."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, size=(K, model.n))
    u = rng.uniform(-2, 2, size=(K, model.m))
    return x, u, np.asarray(model.predict(x, u))


def test_features_reproduce_the_model_and_the_adapted_params_keep_its_shapes() -> None:
    model = random_model()
    ad = RLSAdapter(model.weights, model.normalizer, model.activation)
    x, u, _ = drive(model, 50, 1)
    np.testing.assert_allclose(ad.predict(x[7], u[7]), model.predict(x[7], u[7]), atol=1e-12)
    phi = hidden_features(model.weights, model.normalizer, x, u)
    assert phi.shape == (50, 16 + 1 + 4)
    assert ad.features(x, u).shape == (50, 1)  # the default adapts the bias only
    w, nrm = ad.params
    assert [np.shape(a) for L in w for a in L] == [np.shape(a) for L in model.weights for a in L]
    assert np.shape(nrm.linear) == np.shape(model.normalizer.linear)


@pytest.mark.parametrize("parameters", ["all", "last_layer", "bias"])
def test_rls_recovers_a_known_last_layer_perturbation_as_batch_least_squares(parameters) -> None:
    """Oracle: without forgetting, RLS from P0 = s I around theta_0 is the ridge solution
    argmin |Phi theta - R|^2 + |theta - theta_0|^2 / s, solved here by numpy lstsq; with a
    weak prior and noise-free data it is the perturbed (true) last layer."""
    model = random_model(2)
    true = perturbed(model, 3)
    if parameters != "all":  # the skip term stays the trained one
        true = dataclasses.replace(
            true, normalizer=dataclasses.replace(true.normalizer, linear=model.normalizer.linear)
        )
    if parameters == "bias":  # and so does W_L
        W, b = true.weights[-1]
        true = dataclasses.replace(true, weights=(*true.weights[:-1], (model.weights[-1][0], b)))
    x, u, y = samples(true, 400, 4)  # independent samples: every feature excited
    s = 1e3
    cfg = AdaptationConfig(
        forgetting=1.0, prior_variance=s, max_deviation=100.0, parameters=parameters
    )
    ad = RLSAdapter(model.weights, model.normalizer, model.activation, cfg)
    for k in range(400):
        assert ad.update(x[k], u[k], y[k])
    Phi, R = ad.features(x, u), ad.target(x, u, y)
    p = Phi.shape[1]
    A = np.vstack([Phi, np.eye(p) / np.sqrt(s)])
    B = np.vstack([R, ad.theta0 / np.sqrt(s)])
    ridge = np.linalg.lstsq(A, B, rcond=None)[0]
    np.testing.assert_allclose(ad.theta, ridge, atol=1e-6)
    assert np.linalg.matrix_rank(Phi) == p  # identifiable: the truth is the only fit
    W, b, lin = ad.split()
    np.testing.assert_allclose(W, true.weights[-1][0], atol=1e-3)
    np.testing.assert_allclose(b, true.weights[-1][1], atol=1e-3)
    np.testing.assert_allclose(lin, true.normalizer.linear, atol=1e-3)
    # the adapted params predict as the true model
    adapted = dataclasses.replace(model, weights=ad.params[0], normalizer=ad.params[1])
    np.testing.assert_allclose(adapted.predict(x, u), true.predict(x, u), atol=1e-4)
    assert ad.stats.updates == 400 and ad.stats.fallbacks == 0


def test_forgetting_follows_a_change_and_without_it_the_fit_averages() -> None:
    """Two plants in sequence: with forgetting the parameters end near the second plant's,
    without it they stay between the two (the least-squares fit of all the data)."""
    model = random_model(5)
    a, b = perturbed(model, 6, 0.2), perturbed(model, 7, 0.2)
    xa, ua, ya = samples(a, 600, 8)
    xb, ub, yb = samples(b, 300, 9)
    x, u, y = np.vstack([xa, xb]), np.vstack([ua, ub]), np.vstack([ya, yb])
    errs = {}
    for lam in (1.0, 0.97):
        cfg = AdaptationConfig(
            forgetting=lam, prior_variance=10.0, max_deviation=100.0, parameters="all"
        )
        ad = RLSAdapter(model.weights, model.normalizer, model.activation, cfg)
        for k in range(x.shape[0]):
            ad.update(x[k], u[k], y[k])
        assert ad.stats.updates == x.shape[0], ad.stats
        test_x, test_u, _ = samples(b, 200, 10)
        pred = np.array([ad.predict(xx, uu) for xx, uu in zip(test_x, test_u, strict=True)])
        errs[lam] = float(np.sqrt(np.mean((pred - np.asarray(b.predict(test_x, test_u))) ** 2)))
        assert np.linalg.eigvalsh(ad.P).max() <= cfg.prior_variance * (1 + 1e-9)  # bounded
    assert errs[0.97] < 0.2 * errs[1.0], errs


def test_forgetting_without_excitation_does_not_wind_up() -> None:
    """The same sample over and over (no excitation in most directions): with forgetting, P
    would grow as lambda^-k in the unexcited directions; its eigenvalues stay bounded."""
    model = random_model(11)
    cfg = AdaptationConfig(forgetting=0.9, parameters="all")
    ad = RLSAdapter(model.weights, model.normalizer, model.activation, cfg)
    x, u = np.array([0.5, -0.2]), np.array([1.0, 0.3])
    for _ in range(2000):
        ad.update(x, u, model.predict(x, u) + 0.01)
    eig = np.linalg.eigvalsh(ad.P)
    assert np.isfinite(ad.P).all() and eig.max() <= cfg.prior_variance * 1.000001
    assert ad.deviation <= cfg.max_deviation


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0]),
)


@settings(max_examples=60, deadline=None)
@given(
    data=st.lists(st.lists(finite_or_not, min_size=6, max_size=6), min_size=1, max_size=20),
    lam=st.floats(0.5, 1.0),
)
def test_guard_keeps_parameters_finite_and_bounded_whatever_the_data(data, lam) -> None:
    model = random_model(12)
    cfg = AdaptationConfig(forgetting=lam, max_deviation=2.0, parameters="all")
    ad = RLSAdapter(model.weights, model.normalizer, model.activation, cfg)
    for row in data:
        r = np.asarray(row)
        fitted = ad.update(r[:2], r[2:4], r[4:6])
        assert np.isfinite(ad.theta).all() and np.isfinite(ad.P).all()
        assert ad.deviation <= cfg.max_deviation
        if not np.isfinite(r).all():
            assert not fitted
        w, _ = ad.params
        assert all(np.isfinite(np.asarray(a)).all() for L in w for a in L)
    s = ad.stats
    assert s.updates + s.skipped_nonfinite + s.skipped_residual + s.fallbacks == len(data)


def test_a_step_beyond_the_bound_falls_back_to_the_trained_parameters() -> None:
    model = random_model(13)
    cfg = AdaptationConfig(max_deviation=0.05, max_residual=1e6, prior_variance=100.0)
    ad = RLSAdapter(model.weights, model.normalizer, model.activation, cfg)
    x, u = np.array([0.1, 0.2]), np.array([0.3, -0.4])
    assert not ad.update(x, u, np.asarray(model.predict(x, u)) + 10.0)  # a huge residual
    assert ad.stats.fallbacks == 1 and ad.deviation == 0.0
    np.testing.assert_array_equal(ad.theta, ad.theta0)


def test_config_is_checked_at_construction() -> None:
    for kw in (
        {"forgetting": 0.0},
        {"forgetting": 1.5},
        {"prior_variance": -1.0},
        {"max_deviation": float("nan")},
        {"max_residual": 0},
        {"parameters": "weights"},
        {"outputs": ()},
        {"outputs": (0, 0)},
        {"outputs": (-1,)},
        {"outputs": (0.5,)},
    ):
        with pytest.raises(ValueError, match=f"AdaptationConfig.{next(iter(kw))}"):
            AdaptationConfig(**kw)
    model = random_model()
    with pytest.raises(ValueError, match=r"outputs \[2\] names an output beyond"):
        RLSAdapter(model.weights, model.normalizer, config=AdaptationConfig(outputs=(2,)))


@pytest.mark.parametrize("parameters", ["bias", "last_layer"])
def test_outputs_adapt_only_their_own_columns_as_the_full_fit_does(parameters) -> None:
    """``outputs=(0,)``: each output's column is its own least squares (one information
    matrix), so the adapted column equals the full fit's and the other stays the trained one;
    the adapted model then predicts output 1 as the trained model does."""
    model = random_model(2)
    true = perturbed(model, 3)
    x, u, y = samples(true, 300, 4)
    base = AdaptationConfig(forgetting=0.99, prior_variance=1.0, max_deviation=100.0,
                            parameters=parameters)  # fmt: skip
    full = RLSAdapter(model.weights, model.normalizer, model.activation, base)
    one = RLSAdapter(model.weights, model.normalizer, model.activation,
                     dataclasses.replace(base, outputs=(0,)))  # fmt: skip
    for k in range(300):
        assert full.update(x[k], u[k], y[k]) and one.update(x[k], u[k], y[k])
    np.testing.assert_allclose(one.theta[:, 0], full.theta[:, 0], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(one.theta[:, 1], one.theta0[:, 1])
    assert np.max(np.abs(full.theta[:, 1] - full.theta0[:, 1])) > 1e-3  # it would have moved
    adapted = dataclasses.replace(model, weights=one.params[0], normalizer=one.params[1])
    np.testing.assert_allclose(adapted.predict(x, u)[:, 1], model.predict(x, u)[:, 1],
                               rtol=1e-12, atol=1e-12)  # fmt: skip


def test_past_only_evaluation_cannot_see_the_future() -> None:
    """Poisoning every row from T on with NaN leaves the parameters (and so the rollouts) of
    every start up to T unchanged; and the parameters at a start do not depend on that
    start's own step."""
    model = random_model(14)
    true = perturbed(model, 15)
    x, u, y = drive(true, 300, 16, noise=0.01)
    ad = RLSAdapter(model.weights, model.normalizer, model.activation)
    starts = np.arange(0, 300, 7)
    theta, _ = val.adapted_parameters(ad, x, u, y, starts)
    T = 150
    xp, up, yp = x.copy(), u.copy(), y.copy()
    xp[T:], up[T:], yp[T:] = np.nan, np.nan, np.nan
    theta_p, stats = val.adapted_parameters(ad, xp, up, yp, starts)
    early = starts <= T
    np.testing.assert_array_equal(theta_p[early], theta[early])
    assert stats[0].skipped_nonfinite == 300 - T
    # changing row t itself does not change the parameters read at t
    yq = y.copy()
    yq[starts[5]] += 1.0
    theta_q, _ = val.adapted_parameters(ad, x, u, yq, starts)
    np.testing.assert_array_equal(theta_q[:6], theta[:6])
    assert not np.array_equal(theta_q[6:], theta[6:])
    np.testing.assert_array_equal(theta[0], ad.theta0)  # nothing known at the first row


def test_adaptation_lowers_the_rollout_error_of_a_changed_plant_and_a_session_resets() -> None:
    """A plant whose last layer differs from the model's: the adapted rollouts are far
    better; on the model's own plant adaptation costs little; sessions start afresh."""
    model = random_model(17)
    # a next-state (not increment) model: its trajectories stay bounded without clipping
    nrm = dataclasses.replace(model.normalizer, delta_mask=jnp.zeros(2), out_std=jnp.full(2, 0.5))
    model = dataclasses.replace(model, normalizer=nrm)
    true = perturbed(model, 18)
    x, u, y = drive(true, 1200, 19, noise=0.005)
    seg = np.zeros(1200, np.int64)
    cfg = AdaptationConfig(parameters="all", prior_variance=1.0)
    res = val.validate_adaptation(
        model, x, u, y, seg, config=cfg, horizons=(0.5, 1.0), label="changed"
    )
    for key in res.fixed:
        assert np.all(res.adapted[key] < 0.2 * res.fixed[key]), (key, res.to_json())
    assert res.stats.updates == 1200 and res.stats.fallbacks == 0
    # on the training plant itself adaptation changes little
    x0, u0, y0 = drive(model, 1200, 20, noise=0.005)
    same = val.validate_adaptation(model, x0, u0, y0, seg, config=cfg, horizons=(1.0,))
    assert np.all(same.adapted["rollout_1s_rmse"] < 1.5 * same.fixed["rollout_1s_rmse"] + 0.01)
    # a new session starts again from the trained model
    ad = RLSAdapter(model.weights, model.normalizer, model.activation)
    ses = np.repeat([0, 1], 600)
    theta, stats = val.adapted_parameters(ad, x, u, y, np.array([599, 600, 601]), ses)
    np.testing.assert_array_equal(theta[1], ad.theta0)
    assert not np.array_equal(theta[0], ad.theta0) and len(stats) == 2
    table = val.adaptation_table([res])
    assert table.row_count == model.n


@pytest.mark.parametrize("parameters", ["bias", "last_layer"])
def test_hindsight_parameters_are_the_ridge_fit_of_each_session(parameters) -> None:
    """Oracle: the whole-session parameters equal RLS without forgetting run over the session
    (the ridge solution); each session gets its own; a non-finite row is left out."""
    model = random_model(21)
    true = perturbed(model, 22)
    x, u, y = samples(true, 300, 23)
    y = np.array(y)
    y[10] = np.nan
    cfg = AdaptationConfig(forgetting=1.0, parameters=parameters, max_deviation=100.0)
    ad = RLSAdapter(model.weights, model.normalizer, model.activation, cfg)
    ses = np.repeat([0, 1], 150)
    theta = val.hindsight_parameters(ad, x, u, y, ses)
    assert theta.shape == (300, ad.p, ad.n)
    for s in (0, 1):
        ad.reset()
        for k in np.flatnonzero(ses == s):
            ad.update(x[k], u[k], y[k])
        rows = ses == s
        np.testing.assert_allclose(theta[rows], np.broadcast_to(ad.theta, theta[rows].shape))
    assert not np.allclose(theta[0], theta[-1])


def test_hindsight_bound_is_reported_and_a_bias_cannot_explain_a_gain_error() -> None:
    """A plant whose skip term differs (a command-dependent error): the whole-session last
    layer explains much of it, a whole-session bias little; both are in the result, its JSON
    and the table."""
    model = random_model(24)
    nrm = dataclasses.replace(model.normalizer, delta_mask=jnp.zeros(2), out_std=jnp.full(2, 0.5))
    model = dataclasses.replace(model, normalizer=nrm)
    lin = model.normalizer.linear
    true = dataclasses.replace(
        model, normalizer=dataclasses.replace(nrm, linear=lin.at[2:].multiply(1.5))
    )
    x, u, y = drive(true, 1500, 25, noise=0.005)
    seg = np.zeros(1500, np.int64)
    got = {}
    for par in ("bias", "all"):
        cfg = AdaptationConfig(parameters=par, prior_variance=1.0, forgetting=1.0)
        res = val.validate_adaptation(model, x, u, y, seg, config=cfg, horizons=(1.0,))
        got[par] = res.hindsight_change("rollout_1s_rmse")
        assert res.to_json()["outputs"]["x0"]["rollout_1s_rmse"]["hindsight"] is not None
        assert len(val.adaptation_table([res]).columns) == 2 + 4 + 1
    assert np.all(got["all"] < -30.0), got
    assert np.all(got["bias"] > -10.0), got
    off = val.validate_adaptation(model, x, u, y, seg, horizons=(1.0,), hindsight=False)
    assert not off.hindsight and np.isnan(off.hindsight_change("rollout_1s_rmse")).all()
    assert len(val.adaptation_table([off]).columns) == 2 + 3 + 1


# --------------------------------------------------------------------------------------------
# The MPC with adaptation on, in closed loop
# --------------------------------------------------------------------------------------------


def lag_mlp(gain: float, offset: float = 0.0, hidden: int = 8) -> dyn.MLPModel:
    """A Warthog MLP whose skip term is the first-order lag ``x' = x + gain (u - x)`` per
    channel (v, w), plus ``offset`` on v per period (a drag the commands do not know), and
    whose hidden part is random with a zero last layer."""
    layers = dyn.init_weights(jax.random.PRNGKey(1), (4, hidden, hidden, 2))
    layers = (*layers[:-1], (jnp.zeros((hidden, 2)), jnp.array([offset, 0.0])))
    lin = jnp.array([[-gain, 0.0], [0.0, -gain], [gain, 0.0], [0.0, gain]])
    norm = dyn.Normalizer(jnp.zeros(4), jnp.ones(4), jnp.zeros(2), jnp.ones(2), jnp.ones(2), lin)
    return dyn.MLPModel(
        layers, norm, ("v", "w"), ("v_cmd", "w_cmd"), dt=0.05, metadata_json='{"arx": null}'
    )


class Recorder:
    """Delegates to an MPC and keeps each observation's model state, command and the model
    parameters the step planned on."""

    def __init__(self, mpc) -> None:
        self.mpc, self.spec, self.name = mpc, mpc.spec, mpc.name
        self.rows: list[tuple[np.ndarray, np.ndarray, object]] = []

    def reset(self, s0=None) -> None:
        self.mpc.reset(s0)
        self.rows = []

    def step(self, obs):
        u, rec = self.mpc.step(obs)
        self.rows.append((np.asarray(obs.model_state, float), u.copy(), self.mpc.model_params))
        return u, rec


def test_mpc_with_adaptation_tracks_in_bounds_and_learns_a_changed_plant(tmp_path) -> None:
    """The model says the Warthog follows its commands with a lag; the plant (a learned-model
    plant, as on soft ground) loses 0.04 m/s of speed every period on top. With adaptation
    on, the closed loop's commands stay finite and in bounds, and the one-step prediction
    error of the parameters each step planned on (fitted on the past only) falls well below
    the trained model's."""
    from nnilqr import vehicles
    from nnilqr.mpc import MPC, MPCConfig
    from nnilqr.reference import Reference
    from nnilqr.sim import SimConfig, run

    vdef = vehicles.get("warthog")
    model, plant_model = lag_mlp(0.3), lag_mlp(0.3, offset=-0.04)
    dyn.save(plant_model, tmp_path / "plant.npz")
    s = np.linspace(0.0, 16.0, 33)
    ref = Reference.from_xy(s, 1.5 * np.sin(s / 5.0), np.full(s.size, 2.0))
    cfg = MPCConfig(
        horizon=20, iterations=3, window_points=64, adaptation=True,
        adaptation_prior_variance=0.1,  # a prior worth ~10 steps: the test sees the learning
    )  # fmt: skip
    problem, params = vdef.tracking_problem(model, cfg.window_points)
    mpc = MPC(problem, params, ref, vdef.spec, cfg)
    assert mpc.adapter is not None and mpc.trained_params is params
    rec = Recorder(mpc)
    plant, _ = vdef.plant(tmp_path / "plant.npz")
    result = run(plant, rec, ref, vdef.spec.state_names, seed=0, config=SimConfig())
    assert result.out_of_bounds == 0
    U = np.array([u for _, u, _ in rec.rows])
    assert np.isfinite(U).all()
    assert np.all(U >= vdef.spec.lower_array - 1e-12) and np.all(U <= vdef.spec.upper_array + 1e-12)
    assert mpc.adapter.stats.updates > 80 and mpc.adapter.stats.fallbacks == 0
    err_trained, err_adapted = [], []
    for (x0, u0, p0), (x1, _, _) in zip(rec.rows[:-1], rec.rows[1:], strict=True):
        err_trained.append(np.asarray(model.predict(x0, u0)) - x1)
        w, nrm = p0  # the parameters of the step that emitted u0: fitted before x1 was seen
        err_adapted.append(np.asarray(dyn.mlp_apply(w, nrm, x0, u0)) - x1)
    half = len(err_trained) // 2
    rmse_t = np.sqrt(np.mean(np.square(err_trained[half:]), axis=0))
    rmse_a = np.sqrt(np.mean(np.square(err_adapted[half:]), axis=0))
    bias_t = np.mean(err_trained[half:], axis=0)
    bias_a = np.mean(err_adapted[half:], axis=0)
    figures = (rmse_t, rmse_a, bias_t, bias_a)
    # v: the trained model predicts the drag-free speed (error ~ +0.04 m/s per period, sign
    # checked); the adapted one has learned the drag
    assert bias_t[0] > 0.03 and abs(bias_a[0]) < 0.3 * bias_t[0], figures
    assert rmse_a[0] < 0.9 * rmse_t[0], figures
    assert rmse_a[1] < 1.1 * rmse_t[1] + 1e-3, figures  # w: nothing to learn, nothing lost
    # reset: back to the trained model
    mpc.reset()
    assert mpc.model_params is params and mpc.adapter.deviation == 0.0
    # the speed's output alone: the yaw rate's parameters stay the trained ones
    only_v = dataclasses.replace(cfg, adaptation_outputs=["v"])
    only_v = MPC(problem, params, ref, vdef.spec, only_v)
    assert mpc.adapter.config.outputs is None and only_v.adapter.config.outputs == (0,)
    with pytest.raises(ValueError, match=r"adaptation_outputs: \['speed'\] not among"):
        MPC(problem, params, ref, vdef.spec, dataclasses.replace(cfg, adaptation_outputs=["speed"]))


def test_mpc_adaptation_needs_an_mlp_and_checks_its_config() -> None:
    from nnilqr.mpc import MPCConfig

    with pytest.raises(ValueError, match=r"MPCConfig\.adaptation_forgetting"):
        MPCConfig(adaptation=True, adaptation_forgetting=0.0)
    with pytest.raises(ValueError, match=r"MPCConfig\.adaptation must be True or False"):
        MPCConfig(adaptation=1)
    with pytest.raises(ValueError, match=r"MPCConfig\.adaptation_outputs must be a list"):
        MPCConfig(adaptation=True, adaptation_outputs="v")


# ----------------------------------------------------------------------------- the yaw gain


def _turn(gain: YawGain, ratio: float, seconds: float, v: float, steer: float, t0: float = 0.0,
          h0: float = 0.0, dt: float = 1 / 30) -> tuple[float, float]:  # fmt: skip
    """Drive ``seconds`` at ``v`` and ``steer`` with a yaw rate ``ratio`` times the kinematic
    one (wheelbase ``gain.wheelbase``); returns the last (t, heading)."""
    w = ratio * v * math.tan(steer) / gain.wheelbase
    t, h = t0, h0
    for _ in range(round(seconds / dt)):
        t, h = t + dt, h + w * dt
        gain.update(t, math.remainder(h, 2 * math.pi), v, steer)
    return t, h


def test_the_yaw_gain_finds_the_measured_over_the_kinematic_yaw_rate() -> None:
    """In a bend the gain is the ratio of the yaw rates (0.8: the car turns less than its
    geometry says), across the heading's wrap; on a straight, where the kinematic yaw rate says
    nothing, it returns to 1 (the geometry) as the bend is forgotten."""
    for ratio in (0.8, 1.0, 1.2):
        g = YawGain(wheelbase=2.5, memory=2.0)
        assert g.gain == 1.0
        t, h = _turn(g, ratio, 6.0, v=8.0, steer=0.12)  # ~0.39 rad/s: 2.3 rad, wraps
        assert g.gain == pytest.approx(ratio, abs=0.01)
        _turn(g, ratio, 2.0, v=8.0, steer=0.0, t0=t, h0=h)
        assert g.gain == pytest.approx(ratio, abs=0.02)  # a short straight: still remembered
        _turn(g, ratio, 20.0, v=8.0, steer=0.0, t0=t + 2.0, h0=h)
        assert g.gain == pytest.approx(1.0, abs=0.01)
        assert g.skipped == 0
    g = YawGain(wheelbase=2.5)
    _turn(g, 0.2, 6.0, v=8.0, steer=0.12)
    assert g.gain == 0.7  # clipped to its bounds
    g.reset()
    assert (g.gain, g.skipped) == (1.0, 0)


def test_the_yaw_gain_ignores_a_steering_offset_and_the_observation_rate() -> None:
    """A straight driven with the steering sensor 0.01 rad off zero (measured yaw rate 0), at
    5 and at 10 m/s: not a turn, so the gain stays at the geometry's 1; and a bend observed
    at 30 Hz and at 100 Hz gives the same gain (each row weighs its share of the memory)."""
    for v in (5.0, 10.0):
        g = YawGain(wheelbase=1.75)
        _turn(g, 0.0, 10.0, v=v, steer=0.01)
        assert g.gain == 1.0
    gains = []
    for hz in (30, 100):
        g = YawGain(wheelbase=1.75)
        _turn(g, 0.85, 1.5, v=6.0, steer=0.05, dt=1 / hz)  # 0.17 rad/s: the prior still counts
        gains.append(g.gain)
    assert 0.85 < gains[0] < 0.95 and gains[1] == pytest.approx(gains[0], abs=0.005)


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(
        st.tuples(
            st.floats(-1.0, 2.0), st.floats(allow_nan=True, allow_infinity=True),
            st.floats(allow_nan=True, allow_infinity=True), st.floats(-1.5, 1.5),
        ),
        max_size=40,
    )
)  # fmt: skip
def test_the_yaw_gain_stays_finite_and_bounded_whatever_it_is_fed(rows) -> None:
    """Any times, headings, speeds and angles (NaN, inf, time running back, gaps, glitches):
    the gain is finite and within its bounds; what cannot be a period is counted, not fitted."""
    g = YawGain(wheelbase=1.75, bounds=(0.6, 1.4))
    t = 0.0
    for dt, h, v, steer in rows:
        t += dt
        out = g.update(t, h, v, steer)
        assert math.isfinite(out) and 0.6 <= out <= 1.4 and out == g.gain


def test_yaw_gain_arguments_are_checked() -> None:
    for kw in ({"wheelbase": 0.0}, {"wheelbase": 2.0, "memory": math.nan},
               {"wheelbase": 2.0, "bounds": (1.1, 1.5)}, {"wheelbase": 2.0, "bounds": (0.0, 1.0)},
               {"wheelbase": 2.0, "prior_weight": -1.0}):  # fmt: skip
        with pytest.raises(ValueError, match="YawGain"):
            YawGain(**kw)
