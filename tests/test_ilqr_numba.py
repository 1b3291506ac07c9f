"""The compiled (Numba) warm iLQR solve against its oracle, the JAX solve (src/nnilqr/ilqr.py).

Problems: both kinematics families the kernel knows (bicycle, unicycle), both formulations,
with and without the control-rate penalty, the lever random per problem, on small random MLPs
(``dynamics.init_weights`` with a random normalizer: whitening, linear skip, delta mask).
Each random problem is a short closed loop on the model itself: solve, step the error state
to the plan's next state (plus noise), shift the plan, warm-start the next solve with its
``mu``, so the solves are the MPC's warm problems. On every solve: the same status and
iterations, the cost within 1e-8 relative, the controls within 1e-6. Also: the contract
(finite controls within bounds, the statuses) on bad inputs, with hypothesis; problems the
kernel does not know raise ValueError and the MPC keeps JAX; the MPC on both backends gives
the same commands in a closed loop.

The JAX solves compile once per problem shape; a persistent XLA cache (``NNILQR_TEST_XLA_CACHE``,
default in the temp folder) keeps reruns fast, as Numba's own on-disk cache does for the kernel.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import nnilqr  # noqa: F401  (enables float64)
from nnilqr import dynamics, ilqr, ilqr_numba
from nnilqr.mpc import MPC, MPCConfig, Observation
from nnilqr.reference import Reference
from nnilqr.vehicles.base import VehicleSpec
from nnilqr.vehicles.tracking import TrackingWeights, bicycle_problem, unicycle_problem

if not jax.config.jax_compilation_cache_dir:
    jax.config.update(
        "jax_compilation_cache_dir",
        os.environ.get(
            "NNILQR_TEST_XLA_CACHE", str(Path(tempfile.gettempdir()) / "nnilqr-test-xla")
        ),
    )
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

N = 20  # horizon
K = 24  # reference window rows
HIDDEN = (16, 16)
SETTINGS = ilqr.Settings(max_iterations=4)
DT = {"bicycle": 1.0 / 30.0, "unicycle": 0.05}
BOUNDS = {
    "bicycle": ((0.0, 0.0, -math.radians(60.0)), (1.0, 1.0, math.radians(60.0))),
    "unicycle": ((-4.5, -math.pi), (4.5, math.pi)),
}
CONTROLS = {"bicycle": ("throttle", "brake", "steer_rate_cmd"), "unicycle": ("v_cmd", "w_cmd")}
VARIANTS = [
    (family, formulation, smooth)
    for family in ("bicycle", "unicycle")
    for formulation in ("paper", "frenet")
    for smooth in (False, True)
]
_PROBLEMS: dict[tuple, object] = {}


def make_problem(family: str, formulation: str, smooth: bool, activation: str = "relu"):
    """One problem object per variant (the JAX solve compiles once per problem object)."""
    key = (family, formulation, smooth, activation)
    if key not in _PROBLEMS:
        m = len(CONTROLS[family])
        weights = TrackingWeights(
            control=(0.01,) * (m - 1) + (0.1,), control_rate=(0.05,) * m if smooth else None
        )
        common = dict(
            vehicle=f"test-{family}",
            control_names=CONTROLS[family],
            bounds=BOUNDS[family],
            weights=weights,
            dt=DT[family],
            horizon_points=K,
            formulation=formulation,
        )
        step = dynamics.MLPStep(activation)
        if family == "bicycle":
            p = bicycle_problem(step, wheelbase=2.5, max_steer=0.61, **common)
        else:
            p = unicycle_problem(step, **common)
        _PROBLEMS[key] = p
    return _PROBLEMS[key]


def random_mlp(rng: np.random.Generator, m: int) -> tuple:
    """``(weights, normalizer)`` of a random small MLP of ``(v, second) x u -> (v, second)``."""
    nin = 2 + m
    weights = dynamics.init_weights(
        jax.random.PRNGKey(int(rng.integers(1 << 30))), (nin, *HIDDEN, 2)
    )
    weights = tuple((W, b + 0.1 * rng.normal(size=b.shape)) for W, b in weights)
    normalizer = dynamics.Normalizer(
        in_mean=jnp.asarray(rng.normal(size=nin) * 0.3),
        in_std=jnp.asarray(rng.uniform(0.3, 2.0, nin)),
        out_mean=jnp.asarray(rng.normal(size=2) * 0.02),
        out_std=jnp.asarray(rng.uniform(0.02, 0.2, 2)),
        delta_mask=jnp.asarray(rng.integers(0, 2, 2).astype(float)),
        linear=jnp.asarray(rng.normal(size=(nin, 2)) * 0.2),
    )
    return weights, normalizer


def random_window(rng: np.random.Generator) -> np.ndarray:
    """``[K, 6]`` reference window: increasing s, smooth random curvature and speed."""
    s = rng.uniform(-5, 5) + np.cumsum(rng.uniform(0.1, 0.5, K))
    kappa = rng.normal() * 0.1 + 0.05 * np.sin(s * rng.uniform(0.1, 1.0))
    speed = np.abs(rng.uniform(0.5, 4.0) + 0.3 * np.cos(s))
    zeros = np.zeros(K)
    return np.column_stack([s, zeros, zeros, zeros, kappa, speed])


def random_state(rng: np.random.Generator, problem, window: np.ndarray) -> np.ndarray:
    x0 = np.zeros(problem.n)
    x0[:6] = rng.normal(size=6) * np.array([0.5, 0.3, 0.5, 0.3, 0.2, 0.3])
    x0[6] = rng.uniform(0.0, 4.0)
    x0[7] = rng.normal() * 0.3
    if "phi" in problem.state_names:
        x0[problem.index("phi")] = rng.uniform(-0.5, 0.5)
    if problem.formulation == "frenet":
        x0[problem.index("s")] = window[0, 0] + (rng.uniform(0, 0.5) if rng.random() < 0.5 else 0)
    if problem.weights.smooth:
        lo, hi = problem.lower, problem.upper
        x0[-problem.m :] = rng.uniform(lo, hi)
    return x0


def jax_solve(problem, x0, U0, params, mu0, settings=SETTINGS):
    return ilqr.solve(
        problem.dynamics, problem.cost, problem.terminal_cost, x0, U0, params,
        problem.lower, problem.upper, settings, mu0=mu0,
    )  # fmt: skip


def assert_same(a: ilqr.Solution, b: ilqr.Solution, what: str) -> None:
    assert b.status == a.status, f"{what}: status {b.status.name} != {a.status.name}"
    assert int(b.iterations) == int(a.iterations), what
    ca, cb = float(a.cost), float(b.cost)
    if math.isfinite(ca):
        assert abs(cb - ca) <= 1e-8 * max(abs(ca), 1e-12), f"{what}: cost {cb!r} != {ca!r}"
    else:
        assert cb == ca, what
    np.testing.assert_allclose(b.U, np.asarray(a.U), rtol=0, atol=1e-6, err_msg=what)
    np.testing.assert_allclose(float(b.mu), float(a.mu), rtol=1e-6, atol=1e-12, err_msg=what)
    np.testing.assert_allclose(float(b.alpha), float(a.alpha), rtol=1e-12, err_msg=what)


def assert_contract(sol: ilqr.Solution, lower, upper) -> None:
    U = np.asarray(sol.U)
    assert np.all(np.isfinite(U))
    assert np.all(U >= np.asarray(lower) - 1e-12) and np.all(U <= np.asarray(upper) + 1e-12)
    assert isinstance(sol.status, ilqr.Status)


# ----------------------------------------------------------------------------- equivalence


@pytest.mark.parametrize(("family", "formulation", "smooth"), VARIANTS)
def test_matches_jax_on_warm_closed_loop_problems(family, formulation, smooth) -> None:
    problem = make_problem(family, formulation, smooth)
    rng = np.random.default_rng(VARIANTS.index((family, formulation, smooth)))
    statuses = set()
    for case in range(6):
        model = random_mlp(rng, problem.m)
        window = random_window(rng)
        lever = float(rng.choice([0.0, rng.uniform(-1.0, 1.5)]))
        params = problem.make_params(window, model, lever=lever)
        x0 = random_state(rng, problem, window)
        # a rough initial plan (partly outside the bounds: clipped by both solvers)
        U0 = rng.uniform(problem.lower - 0.2, problem.upper + 0.2, size=(N, problem.m))
        mu0 = 0.0
        for step in range(5):  # a short closed loop on the model: the MPC's warm problems
            what = f"{family}/{formulation}/smooth={smooth} case {case} step {step}"
            a = jax_solve(problem, x0, U0, params, mu0)
            b = ilqr_numba.solve(problem, x0, U0, params, problem.lower, problem.upper,
                                 SETTINGS, mu0=mu0)  # fmt: skip
            assert_same(a, b, what)
            np.testing.assert_allclose(b.X, np.asarray(a.X), rtol=1e-9, atol=1e-9, err_msg=what)
            assert_contract(b, problem.lower, problem.upper)
            statuses.add(b.status)
            x0 = np.asarray(a.X[1]) + rng.normal(size=problem.n) * 0.01
            if formulation == "frenet":
                x0[problem.index("s")] = max(x0[problem.index("s")], window[0, 0])
            U0 = np.asarray(ilqr.shift_controls(a.U))
            mu0 = float(a.mu)
    assert statuses <= {ilqr.Status.MAX_ITERATIONS, ilqr.Status.CONVERGED}


@pytest.mark.parametrize("bounds", ["clamp", "box"])
def test_matches_jax_clamp_mode_and_other_activations(bounds) -> None:
    """The paper's clamp mode, and tanh / softplus hidden layers (one problem each)."""
    rng = np.random.default_rng(7)
    s = dataclasses.replace(SETTINGS, bounds=bounds)
    variants = [("unicycle", "frenet", False, "relu")] if bounds == "clamp" else []
    variants += [] if bounds == "clamp" else [("bicycle", "frenet", True, "tanh"),
                                              ("unicycle", "paper", False, "softplus")]  # fmt: skip
    for family, formulation, smooth, activation in variants:
        problem = make_problem(family, formulation, smooth, activation)
        for case in range(4):
            window = random_window(rng)
            params = problem.make_params(window, random_mlp(rng, problem.m), lever=0.4)
            x0 = random_state(rng, problem, window)
            U0 = rng.uniform(problem.lower, problem.upper, size=(N, problem.m))
            a = jax_solve(problem, x0, U0, params, 0.0, s)
            b = ilqr_numba.solve(problem, x0, U0, params, problem.lower, problem.upper, s)
            assert_same(a, b, f"{bounds} {family}/{formulation}/{activation} case {case}")


def test_hot_start_converges() -> None:
    """From scratch to convergence (many iterations), then a hot start: CONVERGED in <= 1
    (the oracle test of docs/design.md, on the kernel alone: no extra JAX compilation)."""
    problem = make_problem("bicycle", "frenet", False)
    rng = np.random.default_rng(3)
    window = random_window(rng)
    params = problem.make_params(window, random_mlp(rng, problem.m), lever=0.2)
    x0 = random_state(rng, problem, window)
    s = ilqr.Settings(max_iterations=60)
    U0 = np.tile((problem.lower + problem.upper) / 2, (N, 1))
    b = ilqr_numba.solve(problem, x0, U0, params, problem.lower, problem.upper, s)
    assert b.status == ilqr.Status.CONVERGED
    assert np.all(np.diff(b.stats.cost_history[: b.iterations + 1]) <= 0)  # monotone descent
    hot = ilqr_numba.solve(problem, x0, b.U, params, problem.lower, problem.upper, s, mu0=b.mu)
    assert hot.status == ilqr.Status.CONVERGED and hot.iterations <= 1


def test_error_state_matches_problem_error_state() -> None:
    rng = np.random.default_rng(11)
    for family, formulation, smooth in VARIANTS:
        problem = make_problem(family, formulation, smooth)
        solver = ilqr_numba.Solver(problem, SETTINGS)
        for _ in range(5):
            pose = rng.normal(size=3) * np.array([2.0, 2.0, 3.0])
            xm = np.array([rng.uniform(0, 4), rng.normal() * 0.3])
            point = np.array([rng.uniform(0, 50), *rng.normal(size=3), rng.normal() * 0.1, 2.0])
            steer = float(rng.uniform(-0.5, 0.5))
            u_prev = rng.uniform(problem.lower, problem.upper)
            lever, accel = float(rng.uniform(-1, 1)), float(rng.normal())
            proj = dict(zip(("s", "x", "y", "heading", "curvature", "speed"), point, strict=True))
            want = problem.error_state(
                pose, xm, proj, steer=steer if family == "bicycle" else None, accel=accel,
                u_prev=u_prev if smooth else None, lever=lever,
            )  # fmt: skip
            got = solver.error_state(pose, xm, point, steer, accel, u_prev, lever)
            np.testing.assert_allclose(got, np.asarray(want), rtol=1e-13, atol=1e-13)


# ----------------------------------------------------------------------------- contract

_BAD = st.sampled_from([math.nan, math.inf, -math.inf, 1e6, -1e6, 1e300])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    variant=st.sampled_from(VARIANTS),
    seed=st.integers(0, 2**31 - 1),
    x_bad=st.lists(st.tuples(st.integers(0, 12), _BAD), max_size=3),
    u_bad=st.lists(st.tuples(st.integers(0, N - 1), st.integers(0, 2), _BAD), max_size=4),
    mu0=st.sampled_from([0.0, 1e-3, 1e12, -1.0, math.nan]),
)
def test_contract_on_bad_inputs(variant, seed, x_bad, u_bad, mu0) -> None:
    """NaN / huge states and controls, bad mu: finite controls within bounds, JAX's status."""
    problem = make_problem(*variant)
    rng = np.random.default_rng(seed)
    window = random_window(rng)
    params = problem.make_params(window, random_mlp(rng, problem.m), lever=0.3)
    x0 = random_state(rng, problem, window)
    for i, v in x_bad:
        x0[i % problem.n] = v
    U0 = rng.uniform(problem.lower, problem.upper, size=(N, problem.m))
    for t, j, v in u_bad:
        U0[t, j % problem.m] = v
    b = ilqr_numba.solve(problem, x0, U0, params, problem.lower, problem.upper, SETTINGS, mu0=mu0)
    assert_contract(b, problem.lower, problem.upper)
    if not np.all(np.isfinite(x0)) or not (math.isfinite(mu0) and mu0 >= 0):
        assert b.status == ilqr.Status.INVALID_INPUT
    a = jax_solve(problem, x0, U0, params, mu0)
    usable = (ilqr.Status.CONVERGED, ilqr.Status.MAX_ITERATIONS)
    if math.isfinite(mu0) and mu0 > 1e6:
        # with mu ~ 1e12 every step is ~1e-12 of the gradient step: whether the cost change
        # passes the convergence test is decided by round-off, which differs between the two
        # summation orders. Both keep the contract and agree the solve is usable.
        assert (a.status in usable) == (b.status in usable)
        return
    assert b.status == a.status
    if b.status in usable and np.isfinite(a.cost):
        assert_same(a, b, "bad inputs")


def test_invalid_bounds_and_shapes() -> None:
    problem = make_problem("unicycle", "frenet", False)
    rng = np.random.default_rng(5)
    window = random_window(rng)
    params = problem.make_params(window, random_mlp(rng, problem.m))
    x0 = random_state(rng, problem, window)
    U0 = np.full((N, problem.m), np.nan)
    lo, hi = np.array([1.0, -1.0]), np.array([0.0, 1.0])  # lower > upper on command 0
    b = ilqr_numba.solve(problem, x0, U0, params, lo, hi, SETTINGS)
    assert b.status == ilqr.Status.INVALID_INPUT and np.all(np.isfinite(b.U))
    a = ilqr.solve(
        problem.dynamics, problem.cost, problem.terminal_cost, x0, U0, params, lo, hi, SETTINGS
    )
    assert a.status == ilqr.Status.INVALID_INPUT
    b = ilqr_numba.solve(problem, x0[:-1], U0, params, problem.lower, problem.upper, SETTINGS)
    assert b.status == ilqr.Status.INVALID_INPUT and np.all(np.isfinite(b.U))
    with pytest.raises(ValueError, match="U0"):
        ilqr_numba.solve(problem, x0, np.zeros(3), params)


# ----------------------------------------------------------------------------- unknown problems


def test_unknown_kinematics_or_model_raise_naming_them() -> None:
    problem = make_problem("bicycle", "paper", False)
    kin = dataclasses.replace(problem._kinematics, family="single_track")
    other = dataclasses.replace(problem, _kinematics=kin)
    with pytest.raises(ValueError, match="single_track"):
        ilqr_numba.check_problem(other)
    lag = unicycle_problem(
        lambda xm, u, p: xm + 0.25 * (u - xm), vehicle="lag", control_names=CONTROLS["unicycle"],
        bounds=BOUNDS["unicycle"], weights=TrackingWeights(control=(0.01, 0.01)), dt=0.05,
        horizon_points=K,
    )  # fmt: skip
    with pytest.raises(ValueError, match="MLPStep"):
        ilqr_numba.Solver(lag)
    with pytest.raises(ValueError, match="backend"):
        MPCConfig(backend="torch")


# ----------------------------------------------------------------------------- the MPC


def _spec(family: str) -> VehicleSpec:
    lo, hi = BOUNDS[family]
    states = ("v", "phi_dot") if family == "bicycle" else ("v", "w")
    return VehicleSpec(
        name=f"test-{family}", dt=DT[family], state_names=states, state_units=("", ""),
        control_names=CONTROLS[family], control_units=("",) * len(lo), lower=lo, upper=hi,
        safe_command=tuple(0.0 for _ in lo), stop_rates=tuple(1.0 for _ in lo),
    )  # fmt: skip


@pytest.mark.parametrize("family", ["bicycle", "unicycle"])
def test_mpc_backends_give_the_same_commands(family) -> None:
    """A short closed loop (kinematic plant driven by the MLP itself) with the JAX MPC; the
    Numba MPC, fed the same observations, commands the same within 1e-6."""
    rng = np.random.default_rng(21)
    m = len(CONTROLS[family])
    model = random_mlp(rng, m)
    config = MPCConfig(horizon=N, iterations=3, window_points=K)
    weights = TrackingWeights(control=(0.01,) * m)
    common = dict(
        vehicle=f"test-{family}", control_names=CONTROLS[family], bounds=BOUNDS[family],
        weights=weights, dt=DT[family], horizon_points=K,
    )  # fmt: skip
    if family == "bicycle":
        problem = bicycle_problem(dynamics.MLPStep(), wheelbase=2.5, max_steer=0.61, **common)
    else:
        problem = unicycle_problem(dynamics.MLPStep(), **common)
    x = np.linspace(0, 80, 80)
    ref = Reference.from_xy(x, 0.02 * x**1.5, np.full(x.size, 2.0))
    mpcs = [
        MPC(problem, model, ref, _spec(family), dataclasses.replace(config, backend=backend))
        for backend in ("jax", "numba")
    ]
    assert [c.backend for c in mpcs] == ["jax", "numba"]
    dt = DT[family]
    px, py, th, v, second, phi = 0.0, 0.5, 0.05, 1.5, 0.0, 0.0
    for k in range(12):
        obs = Observation(
            t=k * dt, pose=np.array([px, py, th]), model_state=np.array([v, second]),
            steer=phi if family == "bicycle" else None, lever=0.3,
        )  # fmt: skip
        (ua, ra), (ub, rb) = (c.step(obs) for c in mpcs)
        assert rb.status == ra.status and rb.iterations == ra.iterations
        np.testing.assert_allclose(ub, ua, rtol=0, atol=1e-6)
        assert abs(rb.cost - ra.cost) <= 1e-8 * abs(ra.cost)
        xm = np.asarray(dynamics.mlp_apply(*model, np.array([v, second]), ua))
        yaw = v * math.tan(phi) / 2.5 if family == "bicycle" else second
        px, py, th = px + v * math.cos(th) * dt, py + v * math.sin(th) * dt, th + yaw * dt
        if family == "bicycle":
            phi = float(np.clip(phi + second * dt, -0.61, 0.61))
        v, second = float(xm[0]), float(xm[1])
