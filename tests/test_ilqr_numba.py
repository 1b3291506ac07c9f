"""The compiled (Numba) warm iLQR solve against its oracle, the JAX solve (src/nnilqr/ilqr.py).

Problems: the kinematics families the kernel knows (bicycle, unicycle, single track), both
formulations, with and without the control-rate penalty, the lever random per problem, on small
random MLPs (``dynamics.init_weights`` with a random normalizer: whitening, linear skip, delta
mask; three outputs for the single track).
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
from nnilqr import dynamics, ilqr, ilqr_numba, vehicles
from nnilqr.mpc import MPC, MPCConfig, Observation
from nnilqr.reference import Reference
from nnilqr.vehicles.base import VehicleSpec
from nnilqr.vehicles.tracking import (
    Pedals,
    TrackingWeights,
    bicycle_problem,
    single_track_problem,
    unicycle_problem,
)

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
FAMILIES = ("bicycle", "unicycle", "single-track")
DT = {"bicycle": 1.0 / 30.0, "unicycle": 0.05, "single-track": 0.04}
BOUNDS = {
    "bicycle": ((0.0, 0.0, -math.radians(60.0)), (1.0, 1.0, math.radians(60.0))),
    "unicycle": ((-4.5, -math.pi), (4.5, math.pi)),
    "single-track": ((0.0, 0.0, -0.3), (1.0, 1.0, 0.3)),
}
CONTROLS = {
    "bicycle": ("throttle", "brake", "steer_rate_cmd"),
    "unicycle": ("v_cmd", "w_cmd"),
    "single-track": ("throttle", "brake", "steer"),
}
STATES = {"bicycle": ("v", "phi_dot"), "unicycle": ("v", "w"), "single-track": ("v", "vy", "w")}
#: (family, formulation, smooth, pedals): every combination without pedals, and the pedal
#: families with their throttle and brake projected to one net pedal (tracking.Pedals)
VARIANTS = [
    (family, formulation, smooth, False)
    for family in FAMILIES
    for formulation in ("paper", "frenet")
    for smooth in (False, True)
] + [
    ("bicycle", "frenet", True, True),
    ("bicycle", "paper", False, True),
    ("single-track", "frenet", False, True),
    ("single-track", "paper", True, True),
]
PEDAL_IDLE = 0.2
BRAKE_START = 0.3  # braking begins past a dead band
_PROBLEMS: dict[tuple, object] = {}


def make_problem(
    family: str, formulation: str, smooth: bool, activation: str = "relu", pedals: bool = False
):
    """One problem object per variant (the JAX solve compiles once per problem object)."""
    key = (family, formulation, smooth, activation, pedals)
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
        if pedals:
            common["pedals"] = Pedals.of(
                CONTROLS[family], *BOUNDS[family], idle=PEDAL_IDLE, brake_start=BRAKE_START
            )
        step = dynamics.MLPStep(activation)
        if family == "bicycle":
            p = bicycle_problem(step, wheelbase=2.5, max_steer=0.61, **common)
        elif family == "single-track":
            p = single_track_problem(step, **common)
        else:
            p = unicycle_problem(step, **common)
        _PROBLEMS[key] = p
    return _PROBLEMS[key]


def model_dim(problem) -> int:
    """``n_m``, the size of the problem's learned model state (its MLP's outputs)."""
    return problem._kinematics.model_dim


def problem_mlp(rng: np.random.Generator, problem) -> tuple:
    """:func:`random_mlp` of the problem's shapes (commands, learned model states)."""
    return random_mlp(rng, problem.m, model_dim(problem))


def random_mlp(rng: np.random.Generator, m: int, nm: int = 2) -> tuple:
    """``(weights, normalizer)`` of a random small MLP of ``xm [nm] x u [m] -> xm [nm]``."""
    nin = nm + m
    weights = dynamics.init_weights(
        jax.random.PRNGKey(int(rng.integers(1 << 30))), (nin, *HIDDEN, nm)
    )
    weights = tuple((W, b + 0.1 * rng.normal(size=b.shape)) for W, b in weights)
    normalizer = dynamics.Normalizer(
        in_mean=jnp.asarray(rng.normal(size=nin) * 0.3),
        in_std=jnp.asarray(rng.uniform(0.3, 2.0, nin)),
        out_mean=jnp.asarray(rng.normal(size=nm) * 0.02),
        out_std=jnp.asarray(rng.uniform(0.02, 0.2, nm)),
        delta_mask=jnp.asarray(rng.integers(0, 2, nm).astype(float)),
        linear=jnp.asarray(rng.normal(size=(nin, nm)) * 0.2),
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
    if "vy" in problem.state_names:  # single track: (v, vy, w)
        x0[problem.index("w")] = rng.normal() * 0.3
    if problem.formulation == "frenet":
        x0[problem.index("s")] = window[0, 0] + (rng.uniform(0, 0.5) if rng.random() < 0.5 else 0)
    if problem.weights.smooth:
        lo, hi = problem.lower, problem.upper
        x0[-problem.m :] = rng.uniform(lo, hi)
    return x0


def warm(problem, U0: np.ndarray) -> np.ndarray:
    """The plan the MPC would warm-start from: with pedals, clipped and projected to the
    pedal line (the MPC keeps its plans there). Off it, a plan pressing both pedals equally
    sits on a tie of the projection where the overlap cost's Hessian is singular, and the
    two backends' rounding then picks different points of a nearly flat box QP."""
    if problem.pedals is None:
        return U0
    return problem.pedals.project_numpy(np.clip(U0, problem.lower, problem.upper))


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


@pytest.mark.parametrize(("family", "formulation", "smooth", "pedals"), VARIANTS)
def test_matches_jax_on_warm_closed_loop_problems(family, formulation, smooth, pedals) -> None:
    problem = make_problem(family, formulation, smooth, pedals=pedals)
    rng = np.random.default_rng(VARIANTS.index((family, formulation, smooth, pedals)))
    statuses = set()
    for case in range(6):
        model = problem_mlp(rng, problem)
        window = random_window(rng)
        lever = float(rng.choice([0.0, rng.uniform(-1.0, 1.5)]))
        # the bicycle's yaw rate scaled (MPCConfig.yaw_gain); other families ignore it
        gain = float(rng.uniform(0.6, 1.3)) if family == "bicycle" and case % 2 else 1.0
        params = problem.make_params(window, model, lever=lever, yaw_gain=gain)
        x0 = random_state(rng, problem, window)
        # a rough initial plan (partly outside the bounds: clipped by both solvers)
        U0 = warm(problem, rng.uniform(problem.lower - 0.2, problem.upper + 0.2, (N, problem.m)))
        mu0 = 0.0
        for step in range(5):  # a short closed loop on the model: the MPC's warm problems
            what = f"{family}/{formulation}/smooth={smooth}/pedals={pedals} case {case} step {step}"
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
            U0 = warm(problem, np.asarray(ilqr.shift_controls(a.U)))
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
            params = problem.make_params(window, problem_mlp(rng, problem), lever=0.4)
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
    params = problem.make_params(window, problem_mlp(rng, problem), lever=0.2)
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
    for family, formulation, smooth, pedals in VARIANTS:
        problem = make_problem(family, formulation, smooth, pedals=pedals)
        solver = ilqr_numba.Solver(problem, SETTINGS)
        for _ in range(5):
            pose = rng.normal(size=3) * np.array([2.0, 2.0, 3.0])
            xm = np.array([rng.uniform(0, 4), *rng.normal(size=model_dim(problem) - 1) * 0.3])
            point = np.array([rng.uniform(0, 50), *rng.normal(size=3), rng.normal() * 0.1, 2.0])
            steer = float(rng.uniform(-0.5, 0.5))
            u_prev = rng.uniform(problem.lower, problem.upper)
            lever, accel = float(rng.uniform(-1, 1)), float(rng.normal())
            gain = float(rng.uniform(0.6, 1.3))
            proj = dict(zip(("s", "x", "y", "heading", "curvature", "speed"), point, strict=True))
            want = problem.error_state(
                pose, xm, proj, steer=steer if family == "bicycle" else None, accel=accel,
                u_prev=u_prev if smooth else None, lever=lever, yaw_gain=gain,
            )  # fmt: skip
            got = solver.error_state(pose, xm, point, steer, accel, u_prev, lever, gain)
            np.testing.assert_allclose(got, np.asarray(want), rtol=1e-13, atol=1e-13)
            if family == "bicycle" and formulation == "paper":  # the heading error's rate
                yaw = gain * xm[0] * math.tan(steer) / problem._kinematics.wheelbase
                assert got[4] == pytest.approx(yaw, rel=1e-12, abs=1e-15)
            elif family != "bicycle":  # a learned yaw rate: the gain is ignored
                plain = solver.error_state(pose, xm, point, steer, accel, u_prev, lever)
                np.testing.assert_array_equal(got, plain)


def test_finish_is_the_pedal_projection_and_the_shift_bit_for_bit() -> None:
    """``Solver.finish``: the plan on the pedal line exactly as ``Pedals.project_numpy`` (both
    pedals pressed, released, out of their bounds) and that plan advanced one period, its last
    row repeated, as the MPC's numpy path; without pedals the plan itself."""
    from nnilqr.mpc import _shift

    rng = np.random.default_rng(5)
    for family, formulation, smooth, pedals in VARIANTS:
        problem = make_problem(family, formulation, smooth, pedals=pedals)
        solver = ilqr_numba.Solver(problem, SETTINGS)
        for n in (1, 2, N):
            U = rng.uniform(-0.5, 1.5, size=(n, problem.m))
            plan, nxt = solver.finish(U)
            want = U if problem.pedals is None else problem.pedals.project_numpy(U)
            np.testing.assert_array_equal(plan, want)
            np.testing.assert_array_equal(nxt, _shift(want, 1))
            assert plan is not U and not np.shares_memory(plan, nxt)
        with pytest.raises(ValueError, match="finish: U must be"):
            solver.finish(np.zeros((N, problem.m + 1)))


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
    family, formulation, smooth, pedals = variant
    problem = make_problem(family, formulation, smooth, pedals=pedals)
    rng = np.random.default_rng(seed)
    window = random_window(rng)
    params = problem.make_params(window, problem_mlp(rng, problem), lever=0.3)
    x0 = random_state(rng, problem, window)
    for i, v in x_bad:
        x0[i % problem.n] = v
    U0 = warm(problem, rng.uniform(problem.lower, problem.upper, size=(N, problem.m)))
    for t, j, v in u_bad:
        U0[t, j % problem.m] = v
    b = ilqr_numba.solve(problem, x0, U0, params, problem.lower, problem.upper, SETTINGS, mu0=mu0)
    assert_contract(b, problem.lower, problem.upper)
    if not np.all(np.isfinite(x0)) or not (math.isfinite(mu0) and mu0 >= 0):
        assert b.status == ilqr.Status.INVALID_INPUT
    a = jax_solve(problem, x0, U0, params, mu0)
    usable = (ilqr.Status.CONVERGED, ilqr.Status.MAX_ITERATIONS)
    huge = bool(np.any(np.abs(x0[np.isfinite(x0)]) >= 1e6))
    if (math.isfinite(mu0) and mu0 > 1e6) or (huge and np.all(np.isfinite(x0))):
        # with mu ~ 1e12 every step is ~1e-12 of the gradient step, and with a state of 1e6
        # the cost is ~1e12: whether the cost change passes the convergence test, and whether
        # the regularized Q_uu (entries ~1e12) tests positive definite, are decided by
        # round-off, which differs between the two summation orders. The contract (checked
        # above) is what holds there.
        return
    assert b.status == a.status
    if b.status in usable and np.isfinite(a.cost):
        assert_same(a, b, "bad inputs")


def test_invalid_bounds_and_shapes() -> None:
    problem = make_problem("unicycle", "frenet", False)
    rng = np.random.default_rng(5)
    window = random_window(rng)
    params = problem.make_params(window, problem_mlp(rng, problem))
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
    kin = dataclasses.replace(problem._kinematics, family="tricycle")
    other = dataclasses.replace(problem, _kinematics=kin)
    with pytest.raises(ValueError, match="tricycle"):
        ilqr_numba.check_problem(other)
    three = dataclasses.replace(problem._kinematics, family="single-track", model_dim=2)
    with pytest.raises(ValueError, match="model state of size 2"):
        ilqr_numba.check_problem(dataclasses.replace(problem, _kinematics=three))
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
    states = STATES[family]
    return VehicleSpec(
        name=f"test-{family}", dt=DT[family], state_names=states,
        state_units=("",) * len(states),
        control_names=CONTROLS[family], control_units=("",) * len(lo), lower=lo, upper=hi,
        safe_command=tuple(0.0 for _ in lo), stop_rates=tuple(1.0 for _ in lo),
    )  # fmt: skip


@pytest.mark.parametrize("family", FAMILIES)
def test_mpc_backends_give_the_same_commands(family) -> None:
    """A short closed loop (kinematic plant driven by the MLP itself) with the JAX MPC; the
    Numba MPC, fed the same observations, commands the same within 1e-6."""
    rng = np.random.default_rng(21)
    m = len(CONTROLS[family])
    nm = len(STATES[family])
    model = random_mlp(rng, m, nm)
    config = MPCConfig(horizon=N, iterations=3, window_points=K)
    weights = TrackingWeights(control=(0.01,) * m)
    common = dict(
        vehicle=f"test-{family}", control_names=CONTROLS[family], bounds=BOUNDS[family],
        weights=weights, dt=DT[family], horizon_points=K,
    )  # fmt: skip
    if family == "bicycle":
        problem = bicycle_problem(dynamics.MLPStep(), wheelbase=2.5, max_steer=0.61, **common)
    elif family == "single-track":
        problem = single_track_problem(dynamics.MLPStep(), **common)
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
    px, py, th, phi = 0.0, 0.5, 0.05, 0.0
    xm = np.array([1.5] + [0.0] * (nm - 1))  # (v, phi_dot), (v, w) or (v, vy, w)
    for k in range(12):
        obs = Observation(
            t=k * dt, pose=np.array([px, py, th]), model_state=xm.copy(),
            steer=phi if family == "bicycle" else None, lever=0.3,
        )  # fmt: skip
        (ua, ra), (ub, rb) = (c.step(obs) for c in mpcs)
        assert rb.status == ra.status and rb.iterations == ra.iterations
        np.testing.assert_allclose(ub, ua, rtol=0, atol=1e-6)
        assert abs(rb.cost - ra.cost) <= 1e-8 * abs(ra.cost)
        px, py, th, phi = _drive(family, px, py, th, phi, xm, dt, 2.5, 0.61)
        xm = np.asarray(dynamics.mlp_apply(*model, xm, ua))


def _drive(family, px, py, th, phi, xm, dt, L, max_steer):
    """One explicit-Euler step of the pose (and the bicycle's steering angle) from the model
    state ``xm``: ``(px, py, th, phi)`` next."""
    v = float(xm[0])
    vy = float(xm[1]) if family == "single-track" else 0.0
    if family == "bicycle":
        yaw = v * math.tan(phi) / L
        phi = float(np.clip(phi + float(xm[1]) * dt, -max_steer, max_steer))
    else:
        yaw = float(xm[-1])
    c, s = math.cos(th), math.sin(th)
    return px + (v * c - vy * s) * dt, py + (v * s + vy * c) * dt, th + yaw * dt, phi


# ----------------------------------------------------------------------------- recorded problems
#
# The vehicles' own tracking problems (weights, bounds, geometry of vehicles.get(...)) in
# closed loops; each warm MPC solve the Numba MPC made is recorded (its arguments) and solved
# again by the JAX oracle, mpc.fused_step, which also builds the error state from the same
# observation. Fast: a model with a first-order lag in its linear skip term and small random
# hidden layers, driving itself (its kinematics integrated, as in the MPC test above). Slow
# (NNILQR_SLOW_TESTS=1 -m slow, >= 1,000 problems): tiny models trained on the vehicles'
# simulated joystick driving (cached in NNILQR_TEST_MODELS when set), the vehicles' plants with
# GNSS noise and the EKF (sim.run).

RC_CAR = str(vehicles.EXAMPLES_DIR / "rc_car.toml")
IAC = str(vehicles.EXAMPLES_DIR / "iac.toml")


def lag_model(vdef, rng: np.random.Generator) -> dynamics.MLPModel:
    """An MLP of the vehicle's shapes whose linear skip term is a first-order lag of the
    model states toward the commands (bicycle: speed from throttle - brake; single track:
    speed from throttle - brake, yaw rate from the steering angle), plus small random hidden
    layers."""
    spec = vdef.spec
    m = len(spec.control_names)
    nm = len(spec.state_names)
    nin = nm + m
    lin = np.zeros((nin, nm))
    in_std = np.ones(nin)
    dt = spec.dt
    if nm == 3:  # (v, vy, w) <- (throttle, brake pressure kPa, steering angle)
        in_std[4] = 1000.0  # the brake pressure, whitened
        lin[0, 0], lin[3, 0], lin[4, 0] = -0.02 * dt, 7.7 * dt, -2.2 * dt
        lin[1, 1], lin[5, 1] = -0.3, -0.1
        lin[2, 2], lin[5, 2] = -0.3, 0.3 * 0.4 * vdef.top_speed / 3.0
    elif m == 2:  # (v, w) <- (v_cmd, w_cmd)
        lin[0, 0], lin[2, 0], lin[1, 1], lin[3, 1] = -0.3, 0.3, -0.3, 0.3
    else:  # (v, steer rate) <- (throttle, brake, steer-rate command)
        lin[0, 0], lin[2, 0], lin[3, 0] = -0.2 * dt, 4.0 * dt, -6.0 * dt
        lin[1, 1], lin[4, 1] = -0.3, 0.3
    weights = dynamics.init_weights(
        jax.random.PRNGKey(int(rng.integers(1 << 30))), (nin, 64, 64, nm)
    )
    weights = tuple(
        (W * (0.02 if i == 2 else 1.0), b + 0.05 * rng.normal(size=b.shape))
        for i, (W, b) in enumerate(weights)
    )
    normalizer = dynamics.Normalizer(
        in_mean=jnp.zeros(nin), in_std=jnp.asarray(in_std), out_mean=jnp.zeros(nm),
        out_std=jnp.ones(nm), delta_mask=jnp.ones(nm), linear=jnp.asarray(lin),
    )  # fmt: skip
    return dynamics.MLPModel(
        weights=weights, normalizer=normalizer, state_names=spec.state_names,
        control_names=spec.control_names, dt=spec.dt,
    )  # fmt: skip


def recording_mpc(vdef, model, reference, formulation: str, horizon: int) -> tuple[MPC, list]:
    """The vehicle's Numba MPC, its kernel wrapped to record each solve's arguments."""
    config = MPCConfig(horizon=horizon, iterations=3, backend="numba")
    problem, params = vdef.tracking_problem(model, config.window_points, formulation)
    mpc = MPC(problem, params, reference, vdef.spec, config)
    assert mpc.backend == "numba", mpc.backend_note
    calls: list = []
    kernel = mpc._numba
    inner = kernel.step

    def step(*args):
        calls.append(tuple(np.array(a, copy=True) if isinstance(a, np.ndarray) else a
                           for a in args))  # fmt: skip
        return inner(*args)

    kernel.step = step
    return mpc, calls


def check_recorded(mpc: MPC, calls: list, rng: np.random.Generator) -> int:
    """Each recorded solve by the kernel and by ``mpc.fused_step``, every other one with the
    lever moved (both see the same arguments); returns the number compared."""
    from nnilqr import mpc as mpc_module

    kernel = ilqr_numba.Solver(mpc.problem, mpc._settings)
    statuses = set()
    for i, args in enumerate(calls[1:]):  # the first solve is the cold start
        args = list(args)
        if i % 2:
            args[6] = float(args[6]) + float(rng.uniform(-0.6, 0.6))
        b = kernel.step(*args)
        a = jax.device_get(
            mpc_module.fused_step(mpc.problem, mpc._settings, *args[:11], mpc._lower_N,
                                  mpc._upper_N)
        )  # fmt: skip
        a = ilqr.Solution(
            X=None, U=a.U, cost=a.cost, iterations=a.iterations, mu=a.mu,
            alpha=b.alpha,  # fused_step does not return it
            status=ilqr.Status(int(a.status)), stats=None,
        )  # fmt: skip
        assert_same(a, b, f"{mpc.problem.vehicle}/{mpc.problem.formulation} problem {i}")
        assert_contract(b, mpc.lower, mpc.upper)
        statuses.add(b.status)
    assert ilqr.Status.MAX_ITERATIONS in statuses or ilqr.Status.CONVERGED in statuses
    return len(calls) - 1


def _curve(top_speed: float, length: float) -> Reference:
    x = np.linspace(0.0, length, 400)
    return Reference.from_xy(
        x, 0.1 * length * np.sin(x / (0.2 * length)), np.full(x.size, 0.5 * top_speed)
    )


@pytest.mark.parametrize(
    ("vehicle", "formulation"),
    [("warthog", "frenet"), ("gem", "paper"), (RC_CAR, "frenet"), (IAC, "frenet"),
     (IAC, "paper")],
    ids=["warthog-unicycle-frenet", "gem-bicycle-paper", "rc_car-bicycle-frenet",
         "iac-single-track-frenet", "iac-single-track-paper"],
)  # fmt: skip
def test_matches_jax_on_recorded_vehicle_problems(vehicle, formulation) -> None:
    """Closed loops on the vehicles' own problems (the model drives itself); every warm
    solve of the Numba MPC equals the JAX oracle's."""
    vdef = vehicles.get(vehicle)
    rng = np.random.default_rng(31)
    model = lag_model(vdef, rng)
    spec = vdef.spec
    ref = _curve(vdef.top_speed, 40.0 * vdef.top_speed)
    mpc, calls = recording_mpc(vdef, model, ref, formulation, horizon=30)
    bicycle = "phi" in mpc.problem.state_names
    L = float(mpc.problem._kinematics.wheelbase) if bicycle else 1.0
    ms = float(mpc.problem._kinematics.max_steer) if bicycle else 1.0
    family = mpc.problem._kinematics.family
    px, py, th, phi = 0.0, 0.3, 0.1, 0.0
    xm = np.zeros(len(spec.state_names))
    xm[0] = 0.4 * vdef.top_speed
    params = mpc.model_params
    for k in range(40):
        obs = Observation(
            t=k * spec.dt, pose=np.array([px, py, th]) + rng.normal(size=3) * [0.02, 0.02, 0.005],
            model_state=xm.copy(), steer=phi if bicycle else None, lever=0.25,
        )  # fmt: skip
        u, _ = mpc.step(obs)
        px, py, th, phi = _drive(family, px, py, th, phi, xm, spec.dt, L, ms)
        xm = np.asarray(dynamics.mlp_apply(*params, xm, u))
    assert check_recorded(mpc, calls, rng) >= 30


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("NNILQR_SLOW_TESTS") != "1",
    reason="minutes of training and closed loops; run with NNILQR_SLOW_TESTS=1 -m slow",
)
def test_matches_jax_on_1000_recorded_closed_loop_problems(tmp_path_factory) -> None:
    """>= 1,000 warm problems from closed loops of trained models on the vehicles' plants
    (sim.run: GNSS noise, EKF, its lever estimate), the bicycle and unicycle families, both
    formulations."""
    cache = Path(os.environ.get("NNILQR_TEST_MODELS", tmp_path_factory.mktemp("models")))
    rng = np.random.default_rng(41)
    total = sum(_recorded_closed_loops(v, cache, 175, rng) for v in ("warthog", "gem", RC_CAR))
    assert total >= 1000


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("NNILQR_SLOW_TESTS") != "1",
    reason="minutes of training and closed loops; run with NNILQR_SLOW_TESTS=1 -m slow",
)
def test_matches_jax_on_1000_recorded_single_track_problems(tmp_path_factory) -> None:
    """>= 1,000 warm problems of the single-track family (the IAC car, both formulations)
    from closed loops of a trained model on its plant (sim.run)."""
    cache = Path(os.environ.get("NNILQR_TEST_MODELS", tmp_path_factory.mktemp("models")))
    assert _recorded_closed_loops(IAC, cache, 505, np.random.default_rng(43)) >= 1000


def _recorded_closed_loops(vehicle, cache: Path, steps: int, rng: np.random.Generator) -> int:
    """Closed loops (``steps`` periods each formulation) of a tiny model trained on the
    vehicle's simulated joystick driving (cached in ``cache``) on its plant; every recorded
    warm solve checked against the JAX oracle. Returns the number compared."""
    from nnilqr import experiments, sim, tracks

    vdef = vehicles.get(vehicle)
    path = cache / f"{vdef.name}_tiny.npz"
    if path.exists():
        model = dynamics.load(path)
    else:
        model, _, _ = experiments.train_on_simulated_driving(vehicle, 0.3, 0, 3, progress=False)
        dynamics.save(model, path)
    track = {"warthog": "warthog-combination", "gem": "gem-snake"}.get(vehicle)
    ref = (tracks.load_reference(track, vehicle=vehicle, seed=0) if track
           else _curve(vdef.top_speed, 60.0 * vdef.top_speed))  # fmt: skip
    total = 0
    for formulation in ("frenet", "paper"):
        mpc, calls = recording_mpc(vdef, model, ref, formulation, horizon=60)
        table = ref.table(max(ref.length / 4000, 0.05))
        factor = steps * vdef.spec.dt * max(float(np.mean(table.speed)), 0.5) / ref.length
        sim.run(
            vdef.plant()[0], mpc, ref, vdef.spec.state_names, seed=0,
            config=sim.SimConfig(time_limit_factor=factor, time_limit_extra=0.0),
        )  # fmt: skip
        total += check_recorded(mpc, calls, rng)
    return total


def test_packed_model_follows_parameters_changed_in_place() -> None:
    """The kernel caches the packed MLP; parameters whose values change (numpy arrays written
    in place, as an online adaptation might) are packed again, never served stale."""
    problem = make_problem("unicycle", "frenet", False)
    rng = np.random.default_rng(13)
    weights, nrm = problem_mlp(rng, problem)
    weights = tuple((np.array(W), np.array(b)) for W, b in weights)  # mutable leaves
    nrm = dynamics.Normalizer(*(np.array(getattr(nrm, f)) for f in nrm.__dataclass_fields__))
    model = (weights, nrm)
    window = random_window(rng)
    x0 = random_state(rng, problem, window)
    U0 = rng.uniform(problem.lower, problem.upper, size=(N, problem.m))
    solver = ilqr_numba.Solver(problem, SETTINGS)
    params = problem.make_params(window, model, lever=0.2)
    first = solver.solve(x0, U0, params, problem.lower, problem.upper)
    assert solver.model(model) is solver.model(model)  # unchanged: a cache hit
    weights[-1][0][:] *= 1.5  # the last layer, in place
    nrm.linear[:] += 0.05
    again = solver.solve(x0, U0, params, problem.lower, problem.upper)
    fresh = ilqr_numba.Solver(problem, SETTINGS).solve(x0, U0, params, problem.lower, problem.upper)
    assert again.cost == fresh.cost and np.array_equal(again.U, fresh.U)
    assert again.cost != first.cost


@pytest.mark.parametrize("nm", [2, 3])
@pytest.mark.parametrize("hidden", [(8,), (16, 16), (7, 5, 9)])
@pytest.mark.parametrize("activation", ["relu", "tanh", "softplus"])
@pytest.mark.parametrize("shift", [0.0, -50.0, 50.0])
def test_kernel_mlp_value_and_jacobian_match_jax(hidden, activation, nm, shift) -> None:
    """The kernel's MLP (one, two, three hidden layers; odd widths; two or three outputs)
    against ``dynamics.mlp_apply`` and its JAX Jacobian, at random points; with the hidden
    biases shifted so that every ReLU unit is inactive (-50) or active (+50), the ends of the
    kernel's active-unit loops."""
    rng = np.random.default_rng(len(hidden) * 7 + len(activation) + 100 * (nm - 2))
    m = 3
    nin = nm + m
    weights = dynamics.init_weights(jax.random.PRNGKey(3), (nin, *hidden, nm))
    weights = tuple(
        (W, b + 0.1 * rng.normal(size=b.shape) + (shift if i < len(hidden) else 0.0))
        for i, (W, b) in enumerate(weights)
    )
    _, nrm = random_mlp(rng, m, nm)
    mlp = ilqr_numba.pack_model((weights, nrm), m, nm)
    code = ilqr_numba._ACTIVATION_CODE[activation]
    h = max(hidden)
    z, ha, hb, gb = np.empty(nin), np.empty(h), np.empty(h), np.empty((2 * nm, h))
    Dt, y, Jm = np.empty(sum(hidden)), np.empty(nm), np.empty((nm, nin))
    idx, coef = np.empty(h, np.int64), np.empty(h)

    def f(xu):
        return dynamics.mlp_apply(weights, nrm, xu[:nm], xu[nm:], activation=activation)

    jac = jax.jit(jax.jacfwd(f))
    for _ in range(5):
        xu = rng.normal(size=nin)
        ilqr_numba._mlp(xu[:nm].copy(), xu[nm:].copy(), mlp, code, z, ha, hb, Dt, y, idx, coef)
        ilqr_numba._mlp_jacobian(Dt, mlp, code, gb, Jm, idx, coef)
        np.testing.assert_allclose(y, np.asarray(f(jnp.asarray(xu))), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(Jm, np.asarray(jac(jnp.asarray(xu))), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(("family", "formulation", "smooth", "pedals"), VARIANTS)
def test_kernel_gamma_jacobian_matches_central_differences(
    family, formulation, smooth, pedals
) -> None:
    """The kernel's analytic ``F = [f_x f_u]`` of ``gamma`` against central differences of
    its own rollout step (smooth tanh MLP; random points away from the corners of ``clip``,
    the Frenet floor and the window's knots, which a step of 1e-6 crosses with negligible
    probability)."""
    problem = make_problem(family, formulation, smooth, "tanh", pedals)
    rng = np.random.default_rng(100 + VARIANTS.index((family, formulation, smooth, pedals)))
    solver = ilqr_numba.Solver(problem, SETTINGS)
    n, m = problem.n, problem.m
    for case in range(5):
        window = random_window(rng)
        params = problem.make_params(window, problem_mlp(rng, problem), lever=rng.uniform(-1, 1))
        mlp = solver.model(params["model"])
        ref = tuple(np.asarray(params[k], dtype=np.float64)
                    for k in ("ref_s", "ref_curvature", "ref_speed"))  # fmt: skip
        pf = np.array([*solver._geometry, float(params["lever"]), *solver._pedals])
        mw = ilqr_numba._workspace(1, n, m, mlp[0])[0]
        Dt = np.empty(sum(int(h) for h in mlp[0][1:-1]))
        kernel = (solver._pi, pf, ref, mlp, solver._pi[4], mw, Dt)
        x = random_state(rng, problem, window)
        u = rng.uniform(problem.lower, problem.upper)
        xu = np.concatenate([x, u])
        xn, _ = _gamma(xu, n, kernel)  # the point's MLP slopes into Dt, then its F
        _, F = _gamma(xu, n, kernel, xn)
        h = 1e-6
        fd = np.empty((n, n + m))
        for c in range(n + m):
            e = np.zeros(n + m)
            e[c] = h
            fd[:, c] = (_gamma(xu + e, n, kernel)[0] - _gamma(xu - e, n, kernel)[0]) / (2 * h)
        np.testing.assert_allclose(F, fd, rtol=1e-5, atol=1e-6, err_msg=f"{family} case {case}")


def _gamma(xu: np.ndarray, n: int, kernel: tuple, xn: np.ndarray | None = None):
    """The kernel's ``gamma`` at ``xu = (x [n], u [m])``: ``(x_next, None)``, or with ``xn``
    (the point's next state, its MLP slopes left in the workspace by the step) ``(xn, F)``."""
    m = xu.shape[0] - n
    x, u = xu[:n].copy(), xu[n:].copy()
    F = np.zeros((n, n + m))
    if xn is None:
        out = np.empty(n)
        ilqr_numba._gamma(x, u, out, F, False, *kernel)
        return out, None
    ilqr_numba._gamma(x, u, xn, F, True, *kernel)
    return xn, F


def test_command_limits_bind_in_both_backends() -> None:
    """``MPCConfig.command_upper``: the GEM at rest far behind its reference wants more than
    half throttle; with the throttle limited to 0.5 every emitted command and every plan of
    both backends stays at or below it (and within the vehicle's bounds otherwise)."""
    vdef = vehicles.get("gem")
    model = lag_model(vdef, np.random.default_rng(4))
    ref = _curve(vdef.top_speed, 80.0)
    spec = vdef.spec
    hi = (0.5, spec.upper[1], spec.upper[2])
    peak = {}
    for backend in ("numba", "jax"):
        for limit in (None, hi):
            config = MPCConfig(horizon=30, backend=backend, command_upper=limit)
            problem, params = vdef.tracking_problem(model, config.window_points, "frenet")
            mpc = MPC(problem, params, ref, spec, config)
            assert mpc.backend == backend, mpc.backend_note
            r = ref.sample(0.0)
            throttle = []
            for k in range(15):
                pose = np.array([float(r.x), float(r.y), float(r.heading)])
                obs = Observation(k * spec.dt, pose, np.array([0.0, 0.0]), steer=0.0)
                u, rec = mpc.step(obs)
                assert np.all(np.isfinite(u)) and not rec.safe_stop, rec.status
                assert np.all(u >= spec.lower_array) and np.all(u <= spec.upper_array)
                throttle += [float(u[0]), float(np.max(mpc.plan[:, 0]))]
            peak[backend, limit is not None] = max(throttle)
    for backend in ("numba", "jax"):
        assert peak[backend, False] > 0.6, peak  # the limit binds
        assert peak[backend, True] <= 0.5 + 1e-12, peak
