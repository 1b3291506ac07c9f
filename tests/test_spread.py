"""The ensemble's predictive spread: the numpy forward of the MLP equals the model's own
prediction, and the spread (``mpc.EnsembleSpread``) is zero for identical members, positive for
different ones, and the documented RMS of the members' whitened standard deviations.

The MPC's use of it (``StepRecord.spread``, the run log, ``MPCConfig.risk_weight``) is tested
in test_mpc.py."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnilqr import dynamics, vehicles
from nnilqr.dynamics import ACTIVATIONS, MLPModel, Normalizer
from nnilqr.mpc import EnsembleSpread

N, M, HIDDEN = 2, 2, (16, 16)


def random_mlp(
    seed: int,
    activation: str = "relu",
    delta: tuple[float, ...] = (1.0, 0.0),
    hidden: tuple[int, ...] = HIDDEN,
) -> MLPModel:
    """An MLP ``(v, w), (v_cmd, w_cmd) -> (v, w)`` with random weights, whitening and skip;
    ``delta``: 1 where it predicts the increment."""
    rng = np.random.default_rng(seed)
    sizes = (N + M, *hidden, N)
    weights = tuple(
        (jnp.asarray(rng.normal(0, 1 / np.sqrt(a), (a, b))), jnp.asarray(rng.normal(0, 0.1, b)))
        for a, b in itertools.pairwise(sizes)
    )
    norm = Normalizer(
        in_mean=jnp.asarray(rng.normal(0, 1, N + M)),
        in_std=jnp.asarray(rng.uniform(0.5, 2.0, N + M)),
        out_mean=jnp.asarray(rng.normal(0, 0.1, N)),
        out_std=jnp.asarray(rng.uniform(0.05, 0.5, N)),
        delta_mask=jnp.asarray(delta),
        linear=jnp.asarray(rng.normal(0, 0.3, (N + M, N))),
    )
    return MLPModel(
        weights, norm, ("v", "w"), ("v_cmd", "w_cmd"), 0.05, ("m/s", "rad/s"),
        ("m/s", "rad/s"), activation,
    )  # fmt: skip


@pytest.mark.parametrize("hidden", [(16, 16), (8,), (), (8, 8, 8)])
@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_the_numpy_forward_equals_each_members_prediction(
    activation: str, hidden: tuple[int, ...]
) -> None:
    """Whitening, skip and increment mask folded into the stacked layers: the same numbers as
    ``MLPModel.predict`` (states predicted as increments and directly, 0 to 3 hidden layers)."""
    members = [random_mlp(k, activation, hidden=hidden) for k in range(3)]
    ens = EnsembleSpread(members)
    rng = np.random.default_rng(1)
    for x, u in zip(rng.normal(0, 2, (20, N)), rng.normal(0, 2, (20, M)), strict=True):
        P = ens.predict(x, u)
        assert P.shape == (3, N)
        for k, mem in enumerate(members):
            np.testing.assert_allclose(P[k], np.asarray(mem.predict(x, u)), rtol=1e-10, atol=1e-13)
    # the documented definition: RMS over outputs of sd (ddof 0) / out_std of member 0
    sd = np.std(np.stack([np.asarray(mem.predict(x, u)) for mem in members]), axis=0)
    np.testing.assert_allclose(ens.per_channel(x, u), sd, rtol=1e-9)
    expected = np.sqrt(np.mean((sd / np.asarray(members[0].normalizer.out_std)) ** 2))
    assert ens(x, u) == pytest.approx(expected, rel=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    x=st.lists(st.floats(-5, 5), min_size=N, max_size=N),
    u=st.lists(st.floats(-5, 5), min_size=M, max_size=M),
)
def test_spread_is_zero_for_identical_members_and_positive_for_different_ones(
    x: list[float], u: list[float]
) -> None:
    same = EnsembleSpread([random_mlp(0)] * 3)
    assert 0.0 <= same(x, u) < 1e-12  # zero to rounding (the stacked products' order)
    assert np.all(same.per_channel(x, u) < 1e-12)
    other = EnsembleSpread([random_mlp(0), random_mlp(1)])
    s = other(x, u)
    assert np.isfinite(s) and s > 0.0


def test_spread_grows_with_the_members_disagreement() -> None:
    base = random_mlp(0)
    x, u = np.array([1.0, 0.1]), np.array([2.0, 0.0])

    def shifted(by: float) -> MLPModel:  # member 0 with its output bias moved by `by` (whitened)
        W, b = base.weights[-1]
        return MLPModel(
            (*base.weights[:-1], (W, b + by)), base.normalizer, base.state_names,
            base.control_names, base.dt, base.state_units, base.control_units, base.activation,
        )  # fmt: skip

    small = EnsembleSpread([base, shifted(0.1)])(x, u)
    large = EnsembleSpread([base, shifted(1.0)])(x, u)
    assert small == pytest.approx(0.05, rel=1e-9)  # two members 0.1 apart: sd 0.05 per output
    assert large == pytest.approx(0.5, rel=1e-9)


def test_members_that_do_not_fit_are_refused() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        EnsembleSpread([random_mlp(0)])
    with pytest.raises(ValueError, match="member 1 differs"):
        EnsembleSpread([random_mlp(0, "relu"), random_mlp(1, "tanh")])


def test_an_ensemble_model_file_gives_the_mpc_its_members(tmp_path) -> None:
    """``experiments.make_controller`` with the members of a K = 2 file: the MPC records their
    spread at (model state, command emitted); with K = 1 it has none (NaN)."""
    from nnilqr import dynamics, experiments
    from nnilqr.mpc import Observation
    from nnilqr.reference import Reference

    path = dynamics.save(random_mlp(0), tmp_path / "m.npz", members=[random_mlp(1)])
    members = dynamics.load_ensemble(path)
    assert len(members) == 2
    x = np.linspace(0.0, 20.0, 21)
    ref = Reference.from_xy(x, np.zeros_like(x), np.full(x.size, 1.5))
    obs = Observation(0.0, np.array([2.0, 0.0, 0.0]), np.array([1.0, 0.0]))
    for ens, expect_spread in ((members, True), (members[:1], False)):
        mpc = experiments.make_controller("nnilqr", "warthog", ref, model=members[0], ensemble=ens)
        u, rec = mpc.step(obs)
        assert rec.status in ("converged", "max_iterations"), rec.status
        if expect_spread:
            assert rec.spread == pytest.approx(EnsembleSpread(members)(obs.model_state, u))
            assert rec.spread > 0.0
        else:
            assert np.isnan(rec.spread)
    nominal = experiments.make_controller("ilqr-nominal", "warthog", ref, ensemble=members)
    assert nominal.ensemble is None  # the nominal model has no ensemble


def test_the_ros2_node_plans_with_every_member_of_the_model_file(tmp_path) -> None:
    """The node's MPC (``ros2.core.build_mpc`` and ``mpc_factory``) loads the whole ensemble:
    the diagnostics' spread is then a number, and a K = 1 file keeps it NaN."""
    from nnilqr import tracks
    from nnilqr.ros2 import core

    two = dynamics.save(random_mlp(0), tmp_path / "two.npz", members=[random_mlp(1)])
    one = dynamics.save(random_mlp(0), tmp_path / "one.npz")
    ref = tracks.load_reference("warthog-combination", vehicle="warthog")
    config = core.controller_config(vehicles.get("warthog"))
    for path, k in ((two, 2), (one, None)):
        for mpc in (
            core.build_mpc("warthog", path, ref),
            core.mpc_factory("warthog", path, config)(ref),
        ):
            if k is None:
                assert mpc.ensemble is None
            else:
                assert mpc.ensemble is not None and mpc.ensemble.members == k
