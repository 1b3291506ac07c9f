"""Tests of the generic iLQR solver: oracles, finite differences, properties, faults."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nnilqr import ilqr
from nnilqr.ilqr import Settings, Status

HYP = settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)

# ----------------------------------------------------------------------------- problems

DT = 0.1


def unicycle(x, u, t, p):
    """x = (px, py, heading) [3], u = (speed, turn rate) [2]."""
    return x + DT * jnp.array([u[0] * jnp.cos(x[2]), u[0] * jnp.sin(x[2]), u[1]])


def unicycle_cost(x, u, t, p):
    return 0.01 * jnp.sum(u**2) + 0.1 * jnp.sum((x[:2] - p) ** 2) + 0.01 * jnp.sin(x[2]) ** 2


def unicycle_terminal(x, p):
    return 10.0 * jnp.sum((x[:2] - p) ** 2) + x[2] ** 2


GOAL = jnp.array([1.0, 1.0])
N_UNI = 20


def total_cost(dynamics, cost, terminal, x0, U, p):
    """Single-shooting cost J(U), an oracle independent of the solver's internals."""

    def step(x, inp):
        u, t = inp
        return dynamics(x, u, t, p), cost(x, u, t, p)

    xN, cs = jax.lax.scan(step, x0, (U, jnp.arange(U.shape[0])))
    return jnp.sum(cs) + terminal(xN, p)


def scipy_optimum(dynamics, cost, terminal, x0, U0, p, lower=None, upper=None):
    """Reference optimum from scipy's L-BFGS-B on the single-shooting cost."""
    N, m = U0.shape
    f = jax.jit(
        jax.value_and_grad(lambda u: total_cost(dynamics, cost, terminal, x0, u.reshape(N, m), p))
    )

    def fun(u):
        v, g = f(jnp.asarray(u))
        return float(v), np.asarray(g)

    bounds = None
    if lower is not None:
        bounds = list(zip(np.tile(lower, N), np.tile(upper, N), strict=True))
    res = scipy.optimize.minimize(
        fun,
        np.asarray(U0).ravel(),
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": 5000, "ftol": 1e-15, "gtol": 1e-11},
    )
    return res.fun, res.x.reshape(N, m)


# Linear-quadratic problem: affine dynamics, tracking cost with a cross term.
rng0 = np.random.default_rng(0)
N_LQ, n_LQ, m_LQ = 12, 4, 2
A_LQ = np.eye(4) + 0.1 * rng0.normal(size=(4, 4))
B_LQ = 0.2 * rng0.normal(size=(4, 2))
C_LQ = 0.05 * rng0.normal(size=4)
Q_LQ = np.diag([1.0, 0.5, 0.2, 0.1])
R_LQ = np.diag([0.3, 0.2])
S_LQ = 0.05 * rng0.normal(size=(2, 4))  # l_ux cross term; [[Q, S'], [S, R]] stays PD
QF_LQ = 5.0 * np.eye(4)


def lq_dynamics(x, u, t, p):
    return jnp.asarray(A_LQ) @ x + jnp.asarray(B_LQ) @ u + jnp.asarray(C_LQ)


def lq_cost(x, u, t, p):
    e = x - p[t]
    return 0.5 * e @ Q_LQ @ e + 0.5 * u @ R_LQ @ u + u @ S_LQ @ e


def lq_terminal(x, p):
    e = x - p[-1]
    return 0.5 * e @ QF_LQ @ e


def numpy_riccati(x0, U_bar, ref):
    """Independent affine LQR about the nominal (X_bar, U_bar): returns U, k, K."""
    N = U_bar.shape[0]
    X_bar = [np.asarray(x0)]
    for t in range(N):
        X_bar.append(A_LQ @ X_bar[-1] + B_LQ @ U_bar[t] + C_LQ)
    P = QF_LQ.copy()
    p = QF_LQ @ (X_bar[N] - ref[N])
    ks, Ks = [None] * N, [None] * N
    for t in reversed(range(N)):
        e = X_bar[t] - ref[t]
        lx = Q_LQ @ e + S_LQ.T @ U_bar[t]
        lu = R_LQ @ U_bar[t] + S_LQ @ e
        Qx, Qu = lx + A_LQ.T @ p, lu + B_LQ.T @ p
        Qxx = Q_LQ + A_LQ.T @ P @ A_LQ
        Quu = R_LQ + B_LQ.T @ P @ B_LQ
        Qux = S_LQ + B_LQ.T @ P @ A_LQ
        Quu_inv = np.linalg.inv(Quu)
        ks[t], Ks[t] = -Quu_inv @ Qu, -Quu_inv @ Qux
        P = Qxx - Qux.T @ Quu_inv @ Qux
        P = 0.5 * (P + P.T)
        p = Qx - Qux.T @ Quu_inv @ Qu
    x, U = np.asarray(x0), []
    for t in range(N):
        U.append(U_bar[t] + ks[t] + Ks[t] @ (x - X_bar[t]))
        x = A_LQ @ x + B_LQ @ U[-1] + C_LQ
    return np.array(U), np.array(ks), np.array(Ks)


def lq_ref(N, seed=1):
    r = np.random.default_rng(seed)
    return jnp.asarray(r.normal(size=(N + 1, n_LQ)))


# ----------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("bounds", "clip"),
        ("max_iterations", 0),
        ("max_iterations", 2.5),
        ("mu_init", -1.0),
        ("mu_min", -1e-6),
        ("mu_min", 0.0),
        ("mu_max", 1e-7),
        ("mu_factor", 1.0),
        ("alpha_init", 0.0),
        ("alpha_init", 1.5),
        ("alpha_shrink", 1.0),
        ("line_search_steps", 0),
        ("line_search_batch", 0),
        ("accept_ratio", 1.0),
        ("cost_tolerance", -1.0),
        ("step_tolerance", float("nan")),
        ("qp_tolerance", 0.0),
        ("qp_max_iterations", 0),
    ],
)
def test_settings_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        Settings(**{field: value})


def test_settings_is_frozen_and_hashable():
    s = Settings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.max_iterations = 3  # type: ignore[misc]
    assert hash(s) == hash(Settings())


# ----------------------------------------------------------------------------- box QP

_box_qp = jax.jit(ilqr.box_qp)


def test_box_qp_satisfies_kkt_and_matches_scipy():
    rng = np.random.default_rng(3)
    for _ in range(30):
        M = rng.normal(size=(3, 3))
        H = M @ M.T + 0.1 * np.eye(3)
        g = 3 * rng.normal(size=3)
        lo = -rng.uniform(0.0, 1.0, 3)
        hi = rng.uniform(0.0, 1.0, 3)
        res = _box_qp(H, g, lo, hi, None)
        x = np.asarray(res.x)
        assert bool(res.ok)
        assert np.all(x >= lo) and np.all(x <= hi)
        grad = g + H @ x
        at_lo, at_hi = x <= lo, x >= hi
        inner = ~at_lo & ~at_hi
        assert np.all(np.abs(grad[inner]) < 1e-8)
        assert np.all(grad[at_lo] > -1e-8) and np.all(grad[at_hi] < 1e-8)
        # clamped set = at a bound with the gradient pointing outward
        np.testing.assert_array_equal(
            ~np.asarray(res.free), (at_lo & (grad > 0)) | (at_hi & (grad < 0))
        )
        ref = scipy.optimize.minimize(
            lambda z, H=H, g=g: (g @ z + 0.5 * z @ H @ z, g + H @ z),
            np.zeros(3),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(lo, hi, strict=True)),
            options={"ftol": 1e-15, "gtol": 1e-12},
        )
        assert g @ x + 0.5 * x @ H @ x <= ref.fun + 1e-9


def test_box_qp_stops_when_the_newton_step_lands_on_the_optimum():
    """One iteration when the first Newton step is the answer (interior optimum from zero, or a
    warm start on the right active set); the result equals a cold solve's."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        M = rng.normal(size=(3, 3))
        H = M @ M.T + 0.5 * np.eye(3)
        x_star = rng.uniform(-0.5, 0.5, 3)
        g = -H @ x_star
        res = _box_qp(H, g, -np.ones(3), np.ones(3), None)
        assert int(res.iterations) == 1
        np.testing.assert_allclose(res.x, x_star, atol=1e-10)
        # bounds active: a cold start needs more than one step; a warm start at its answer one
        lo, hi = -0.2 * np.ones(3), 0.2 * np.ones(3)
        cold = _box_qp(H, g, lo, hi, None)
        warm = _box_qp(H, g, lo, hi, cold.x)
        assert int(warm.iterations) == 1
        np.testing.assert_allclose(warm.x, cold.x, atol=1e-10)
        np.testing.assert_array_equal(warm.free, cold.free)


def test_box_qp_flags_indefinite_free_block():
    H = np.diag([1.0, -1.0])
    res = _box_qp(H, np.array([1.0, 0.0]), -np.ones(2), np.ones(2), None)
    assert not bool(res.ok)
    # the same Hessian is fine when the negative direction is clamped by its gradient
    res2 = _box_qp(H, np.array([1.0, 5.0]), -np.ones(2), np.ones(2), np.array([0.0, -1.0]))
    assert bool(res2.ok)
    np.testing.assert_allclose(res2.x, [-1.0, -1.0])


# ----------------------------------------------------------------------------- small solves


@HYP
@given(
    m=st.integers(1, 5),
    seed=st.integers(0, 2**31 - 1),
    shift=st.floats(-2.0, 2.0),
    bits=st.integers(0, 31),
)
def test_masked_inverse_matches_numpy_and_flags_indefinite(m, seed, shift, bits):
    """The adjugate inverse (m <= 3) and the Cholesky one (m > 3) of H on a free block equal
    numpy's inverse of the masked matrix; not ok (and NaN) when that block is not PD."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(m, m))
    H = M @ M.T / m + shift * np.eye(m)
    free = np.array([(bits >> i) & 1 == 1 for i in range(m)])
    inv, ok = jax.jit(ilqr._masked_inverse)(jnp.asarray(H), jnp.asarray(free))
    Hm = np.where(free[:, None] & free[None, :], H, np.eye(m))
    eig = np.linalg.eigvalsh(Hm)
    if np.all(eig > 1e-3):
        assert bool(ok)
        ref = np.linalg.inv(Hm)
        np.testing.assert_allclose(inv, ref, rtol=1e-8, atol=1e-9 * np.abs(ref).max())
    elif np.any(eig < -1e-9):
        assert not bool(ok)
        assert not np.all(np.isfinite(np.asarray(inv)))


@HYP
@given(
    m=st.integers(1, 6),
    seed=st.integers(0, 2**31 - 1),
    shift=st.floats(-2.0, 2.0),
)
def test_small_cholesky_matches_lapack_and_flags_indefinite(m, seed, shift):
    """The unrolled factorization (m <= 4) and solve agree with numpy; NaN when not PD."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(m, m))
    H = M @ M.T / m + shift * np.eye(m)
    B = rng.normal(size=(m, 3))
    L = np.asarray(jax.jit(ilqr._cholesky)(jnp.asarray(H)))
    if np.all(np.linalg.eigvalsh(H) > 1e-9):
        np.testing.assert_allclose(L, np.linalg.cholesky(H), rtol=1e-8, atol=1e-10)
        X = np.asarray(jax.jit(ilqr._cho_solve)(jnp.asarray(L), jnp.asarray(B)))
        np.testing.assert_allclose(H @ X, B, rtol=1e-7, atol=1e-8)
        x = np.asarray(jax.jit(ilqr._cho_solve)(jnp.asarray(L), jnp.asarray(B[:, 0])))
        np.testing.assert_allclose(x, X[:, 0], rtol=1e-10, atol=1e-12)
    elif np.any(np.linalg.eigvalsh(H) < -1e-9):
        assert not np.all(np.isfinite(L))


@pytest.mark.parametrize("batch", [3, 10])
def test_batched_line_search_equals_one_at_a_time(batch):
    """Same iterates, step sizes and rollout counts bounded as documented, for any batch."""
    x0 = jnp.array([0.0, 0.0, 3.0])  # facing away from the goal: the search backtracks
    U0 = jnp.full((N_UNI, 2), 0.9)
    lo, hi = np.array([-1.0, -1.5]), np.array([1.0, 1.5])
    base = Settings(max_iterations=8, line_search_steps=7)
    one = ilqr.solve(unicycle, unicycle_cost, unicycle_terminal, x0, U0, GOAL, lo, hi, base)
    many = ilqr.solve(
        unicycle,
        unicycle_cost,
        unicycle_terminal,
        x0,
        U0,
        GOAL,
        lo,
        hi,
        dataclasses.replace(base, line_search_batch=batch),
    )
    assert many.status == one.status
    np.testing.assert_allclose(many.U, one.U, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(many.stats.alpha_history, one.stats.alpha_history)
    tried_one = np.asarray(one.stats.line_search_steps)
    tried_many = np.asarray(many.stats.line_search_steps)
    # a batch rolls out whole batches: at least as many rollouts, at most one batch more
    assert np.all(tried_many >= tried_one)
    assert np.all(tried_many <= np.minimum(tried_one + batch - 1, base.line_search_steps))
    assert np.min(one.stats.alpha_history) <= 0.25  # the search did backtrack


# ----------------------------------------------------------------------------- LQ oracle


@pytest.mark.parametrize("mode", ["box", "clamp"])
def test_one_iteration_equals_riccati(mode):
    ref = lq_ref(N_LQ)
    x0 = jnp.array([1.0, -0.5, 0.3, 0.2])
    U0 = jnp.asarray(np.random.default_rng(2).normal(size=(N_LQ, m_LQ)))
    s = Settings(bounds=mode, max_iterations=1, mu_init=0.0, alpha_init=1.0)
    assert mode == "clamp" or s == Settings(max_iterations=1)  # shares a compile below
    sol = ilqr.solve(lq_dynamics, lq_cost, lq_terminal, x0, U0, ref, settings=s)
    U_ric, k_ric, K_ric = numpy_riccati(np.asarray(x0), np.asarray(U0), np.asarray(ref))
    assert sol.iterations == 1 and float(sol.alpha) == 1.0
    np.testing.assert_allclose(sol.U, U_ric, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sol.stats.k, k_ric, rtol=0, atol=1e-8)
    np.testing.assert_allclose(sol.stats.K, K_ric, rtol=0, atol=1e-8)
    # the Riccati controls are optimal: the open-loop gradient vanishes
    g = jax.grad(lambda U: total_cost(lq_dynamics, lq_cost, lq_terminal, x0, U, ref))(sol.U)
    assert float(jnp.max(jnp.abs(g))) < 1e-8


# ----------------------------------------------------------------------------- derivatives


def central_jacobian(f, z, eps=1e-6):
    z = np.asarray(z, float)
    cols = []
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        cols.append((np.asarray(f(z + dz)) - np.asarray(f(z - dz))) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_linearize_quadratize_match_central_differences():
    rng = np.random.default_rng(4)
    N = 5
    X = jnp.asarray(rng.normal(size=(N, 3)))
    U = jnp.asarray(rng.normal(size=(N, 2)))
    t = jnp.arange(N)
    A, B = jax.jit(ilqr.linearize, static_argnums=0)(unicycle, X, U, t, GOAL)
    lx, lu, lxx, lux, luu = jax.jit(ilqr.quadratize, static_argnums=0)(unicycle_cost, X, U, t, GOAL)
    f = jax.jit(unicycle)
    c = jax.jit(unicycle_cost)
    gx = jax.jit(jax.grad(unicycle_cost, argnums=0))
    gu = jax.jit(jax.grad(unicycle_cost, argnums=1))
    for i in range(N):
        x, u = np.asarray(X[i]), np.asarray(U[i])
        np.testing.assert_allclose(
            A[i], central_jacobian(lambda z, u=u, i=i: f(z, u, i, GOAL), x), atol=1e-8
        )
        np.testing.assert_allclose(
            B[i], central_jacobian(lambda z, x=x, i=i: f(x, z, i, GOAL), u), atol=1e-8
        )

        def c_x(z, u=u, i=i):
            return c(z, u, i, GOAL)

        def c_u(z, x=x, i=i):
            return c(x, z, i, GOAL)

        np.testing.assert_allclose(lx[i], central_jacobian(c_x, x), atol=1e-8)
        np.testing.assert_allclose(lu[i], central_jacobian(c_u, u), atol=1e-8)
        np.testing.assert_allclose(
            lxx[i], central_jacobian(lambda z, u=u, i=i: gx(z, u, i, GOAL), x), atol=1e-7
        )
        np.testing.assert_allclose(
            luu[i], central_jacobian(lambda z, x=x, i=i: gu(x, z, i, GOAL), u), atol=1e-7
        )
        np.testing.assert_allclose(
            lux[i], central_jacobian(lambda z, u=u, i=i: gu(z, u, i, GOAL), x), atol=1e-7
        )


def test_backward_pass_gradient_matches_finite_differences():
    """The adjoint gradient of the backward pass (stats.gradient_norm's source) is dJ/dU."""
    rng = np.random.default_rng(5)
    N = 8
    x0 = jnp.array([0.1, -0.2, 0.3])
    U = jnp.asarray(rng.normal(size=(N, 2)))
    inf = jnp.full((N, 2), jnp.inf)

    @jax.jit
    def grad_and_terminal(U):
        X, _ = ilqr._simulate(unicycle, unicycle_cost, unicycle_terminal, x0, U, GOAL)
        d = ilqr.derivatives(unicycle, unicycle_cost, unicycle_terminal, X, U, GOAL)
        return X, d, ilqr.backward_pass(d, 0.0, -inf, inf, box=False)

    X, d, r = grad_and_terminal(U)
    assert bool(r.ok)
    J = jax.jit(
        lambda u: total_cost(unicycle, unicycle_cost, unicycle_terminal, x0, u.reshape(N, 2), GOAL)
    )
    fd = central_jacobian(J, np.asarray(U).ravel()).reshape(N, 2)
    np.testing.assert_allclose(r.gradient, fd, atol=1e-7)
    # terminal derivatives against differences too
    np.testing.assert_allclose(
        d.vx,
        central_jacobian(lambda z: unicycle_terminal(z, GOAL), np.asarray(X[-1])),
        atol=1e-7,
    )


# ----------------------------------------------------------------------------- convergence


@pytest.fixture(scope="module")
def unicycle_solution():
    x0 = jnp.zeros(3)
    U0 = jnp.zeros((N_UNI, 2))
    sol = ilqr.solve(unicycle, unicycle_cost, unicycle_terminal, x0, U0, GOAL)
    return x0, sol


def test_converges_to_scipy_optimum_and_hot_start(unicycle_solution):
    x0, sol = unicycle_solution
    assert sol.status == Status.CONVERGED
    J_ref, _ = scipy_optimum(
        unicycle, unicycle_cost, unicycle_terminal, x0, jnp.zeros((N_UNI, 2)), GOAL
    )
    assert abs(float(sol.cost) - J_ref) <= 1e-7 * abs(J_ref)
    g = jax.grad(lambda U: total_cost(unicycle, unicycle_cost, unicycle_terminal, x0, U, GOAL))(
        sol.U
    )
    assert float(jnp.max(jnp.abs(g))) < 1e-4
    assert float(sol.stats.gradient_norm) < 1e-3
    hist = np.asarray(sol.stats.cost_history)[: int(sol.iterations) + 1]
    assert np.all(np.diff(hist) <= 0)  # monotone: only decreasing steps are accepted
    hot = ilqr.solve(unicycle, unicycle_cost, unicycle_terminal, x0, sol.U, GOAL, mu0=sol.mu)
    assert hot.status == Status.CONVERGED
    assert int(hot.iterations) <= 1
    assert float(hot.cost) <= float(sol.cost) + 1e-12


def test_new_params_and_x0_do_not_retrace(unicycle_solution):
    _, sol = unicycle_solution
    before = ilqr.trace_count()
    costs = []
    for i in range(4):
        goal = jnp.array([1.0 + 0.2 * i, 0.5 - 0.1 * i])
        x0_i = jnp.array([0.05 * i, -0.05 * i, 0.1 * i])
        s = ilqr.solve(
            unicycle,
            unicycle_cost,
            unicycle_terminal,
            x0_i,
            ilqr.shift_controls(sol.U),
            goal,
            mu0=sol.mu,
        )
        assert s.status in (Status.CONVERGED, Status.MAX_ITERATIONS)
        costs.append(float(s.cost))
    assert ilqr.trace_count() == before
    assert len(set(costs)) == 4  # the new params were really used


def test_max_iterations_one_gives_status_and_progress():
    """Active bounds: one iteration is not enough (same compiled solver as the LQ oracle)."""
    ref = lq_ref(N_LQ)
    lo, hi = -0.2 * np.ones(2), 0.2 * np.ones(2)
    sol = ilqr.solve(
        lq_dynamics,
        lq_cost,
        lq_terminal,
        jnp.array([3.0, -2.0, 1.0, 0.5]),
        jnp.zeros((N_LQ, 2)),
        ref,
        lower=lo,
        upper=hi,
        settings=Settings(max_iterations=1),
    )
    assert sol.status == Status.MAX_ITERATIONS
    assert int(sol.iterations) == 1
    assert float(sol.cost) < float(sol.stats.cost_history[0])
    assert np.all(np.isfinite(sol.U)) and np.all(sol.U >= lo) and np.all(sol.U <= hi)
    more = ilqr.solve(
        lq_dynamics,
        lq_cost,
        lq_terminal,
        jnp.array([3.0, -2.0, 1.0, 0.5]),
        sol.U,
        ref,
        lower=lo,
        upper=hi,
    )
    assert float(more.cost) <= float(sol.cost)  # a warm restart never loses progress


def test_box_beats_clamp_when_bounds_are_active(capsys):
    """Clamping (the paper's) stalls above the optimum, box bounds do not."""
    x0 = jnp.zeros(3)
    U0 = jnp.zeros((N_UNI, 2))
    lo, hi = jnp.array([-1.0, -0.5]), jnp.array([1.0, 0.5])
    out = {}
    for mode in ("box", "clamp"):
        out[mode] = ilqr.solve(
            unicycle,
            unicycle_cost,
            unicycle_terminal,
            x0,
            U0,
            GOAL,
            lower=lo,
            upper=hi,
            settings=Settings(bounds=mode),
        )
    J_ref, _ = scipy_optimum(
        unicycle, unicycle_cost, unicycle_terminal, x0, U0, GOAL, np.asarray(lo), np.asarray(hi)
    )
    box, clamp = out["box"], out["clamp"]
    with capsys.disabled():
        print(
            f"\n[box vs clamp] optimum (L-BFGS-B) {J_ref:.4f}; "
            f"box {float(box.cost):.4f} in {int(box.iterations)} it ({box.status.name}); "
            f"clamp {float(clamp.cost):.4f} in {int(clamp.iterations)} it "
            f"({clamp.status.name})"
        )
    for s in (box, clamp):
        assert np.all(s.U >= lo) and np.all(s.U <= hi)
    assert np.any(np.isclose(box.U, lo) | np.isclose(box.U, hi))  # bounds are active
    assert float(box.cost) <= J_ref * (1 + 1e-5)
    assert float(box.cost) < float(clamp.cost) - 0.1
    assert clamp.status == Status.LINE_SEARCH_FAILED  # the paper's stall


# ----------------------------------------------------------------------------- properties

# XLA on CPU flushes subnormal floats to zero, so bounds are drawn without subnormals.
FLOATS = {"allow_subnormal": False}


@HYP
@given(
    N=st.sampled_from([N_LQ, 7]),
    x0=st.lists(st.floats(-3, 3, **FLOATS), min_size=4, max_size=4),
    center=st.lists(st.floats(-1.5, 1.5, **FLOATS), min_size=2, max_size=2),
    width=st.lists(st.floats(0.0, 2.0, **FLOATS), min_size=2, max_size=2),
    per_step=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_bounds_respected_and_box_not_worse_than_clamp(N, x0, center, width, per_step, seed):
    """Convex problems (affine dynamics, quadratic cost, boxes): box reaches the optimum, so
    it is never worse than clamp. Clamp runs at one horizon only, to keep compiles few."""
    rng = np.random.default_rng(seed)
    lo = np.asarray(center) - 0.5 * np.asarray(width)
    hi = np.asarray(center) + 0.5 * np.asarray(width)
    # XLA:CPU flushes subnormal numbers to zero, so a bound that the subtraction above leaves
    # subnormal (|b| < 2.2e-308, e.g. lo = 1.1e-308) cannot be honoured to the bit; no real
    # bound is one: such bounds are snapped to 0 here
    tiny = np.finfo(np.float64).tiny
    lo, hi = (np.where(np.abs(b) < tiny, 0.0, b) for b in (lo, hi))
    if per_step:
        jitter = rng.uniform(0, 0.3, size=(N, 2))
        lo, hi = lo - jitter, hi + jitter
    U0 = jnp.asarray(rng.normal(size=(N, 2)) * 2)
    ref = lq_ref(N, seed)
    costs = {}
    for mode in ("box", "clamp") if N == N_LQ else ("box",):
        sol = ilqr.solve(
            lq_dynamics,
            lq_cost,
            lq_terminal,
            jnp.asarray(x0),
            U0,
            ref,
            lower=lo,
            upper=hi,
            settings=Settings(bounds=mode),
        )
        U = np.asarray(sol.U)
        assert np.all(np.isfinite(U))
        assert np.all(U >= np.broadcast_to(lo, U.shape)) and np.all(
            U <= np.broadcast_to(hi, U.shape)
        )
        assert sol.status != Status.INVALID_INPUT
        assert np.isfinite(float(sol.cost))
        costs[mode] = float(sol.cost)
    if "clamp" in costs:
        assert costs["box"] <= costs["clamp"] + 1e-6 * (1 + abs(costs["clamp"]))


@HYP
@given(
    x0=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=3),
    U0=st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=64),
        min_size=2 * N_UNI,
        max_size=2 * N_UNI,
    ),
)
def test_any_input_gives_finite_bounded_controls(x0, U0):
    lo, hi = jnp.array([-1.0, -0.5]), jnp.array([1.0, 0.5])
    sol = ilqr.solve(
        unicycle,
        unicycle_cost,
        unicycle_terminal,
        jnp.asarray(x0),
        jnp.asarray(U0).reshape(N_UNI, 2),
        GOAL,
        lower=lo,
        upper=hi,
    )
    U = np.asarray(sol.U)
    assert np.all(np.isfinite(U)) and np.all(U >= lo) and np.all(U <= hi)
    if not np.all(np.isfinite(x0)):
        assert sol.status == Status.INVALID_INPUT
    else:
        assert sol.status != Status.INVALID_INPUT


# ----------------------------------------------------------------------------- faults


def wall_dynamics(x, u, t, p):
    """1-D integrator that returns NaN once the state passes 1.5."""
    return jnp.where(x[0] > 1.5, jnp.nan, x + u)


def wall_cost(x, u, t, p):
    return 0.1 * jnp.sum(u**2)


def wall_terminal(x, p):
    return jnp.sum((x - 3.0) ** 2)


def test_nan_dynamics_past_a_state():
    U0 = jnp.zeros((10, 1))
    sol = ilqr.solve(
        wall_dynamics, wall_cost, wall_terminal, jnp.zeros(1), U0, lower=[-1.0], upper=[1.0]
    )
    assert sol.status in (Status.CONVERGED, Status.LINE_SEARCH_FAILED, Status.MAX_ITERATIONS)
    assert np.all(np.isfinite(sol.U)) and np.all(np.isfinite(sol.X))
    assert float(sol.cost) < float(sol.stats.cost_history[0])  # it made progress
    assert np.all(np.asarray(sol.X)[:-1, 0] <= 1.5)
    # starting beyond the wall: nothing finite to improve on
    U0_bad = jnp.full((10, 1), 5.0).at[0, 0].set(jnp.nan)
    bad = ilqr.solve(
        wall_dynamics, wall_cost, wall_terminal, jnp.array([2.0]), U0_bad, lower=[-1.0], upper=[1.0]
    )
    assert bad.status == Status.NONFINITE
    assert int(bad.iterations) == 0
    np.testing.assert_array_equal(bad.U, np.r_[0.0, np.ones(9)][:, None])


def dead_dynamics(x, u, t, p):
    """u[1] has no effect on the state: its negative curvature cannot be regularised away."""
    return x + u[:1]


def indefinite_cost(x, u, t, p):
    return jnp.sum(x**2) + u[0] ** 2 - u[1] ** 2


def _sq_terminal(x, p):
    return jnp.sum(x**2)


def test_indefinite_cost_hessian_gives_regularization_failed():
    U0 = jnp.full((6, 2), 0.3)
    for lower, upper in ((None, None), ([-1.0, -1.0], [1.0, 1.0])):
        sol = ilqr.solve(
            dead_dynamics, indefinite_cost, _sq_terminal, jnp.ones(1), U0, lower=lower, upper=upper
        )
        assert sol.status == Status.REGULARIZATION_FAILED
        assert int(sol.stats.regularization_increases) > 0
        assert float(sol.mu) > Settings().mu_max
        np.testing.assert_array_equal(sol.U, U0)


# ----------------------------------------------------------------------------- invalid input


def _grow_dynamics(x, u, t, p):
    return jnp.concatenate([x, u])


def test_invalid_input_gives_status_and_valid_controls(unicycle_solution):
    x0, _ = unicycle_solution
    U0 = jnp.full((N_UNI, 2), 2.0)
    lo, hi = jnp.array([-1.0, -0.5]), jnp.array([1.0, 0.5])

    def run(**kw):
        args = {"x0": x0, "U0": U0, "lower": lo, "upper": hi} | kw
        return ilqr.solve(
            unicycle,
            unicycle_cost,
            unicycle_terminal,
            args["x0"],
            args["U0"],
            GOAL,
            lower=args["lower"],
            upper=args["upper"],
            mu0=kw.get("mu0"),
        )

    cases = {
        "nan x0": run(x0=jnp.array([0.0, jnp.nan, 0.0])),
        "inf x0": run(x0=jnp.array([0.0, jnp.inf, 0.0])),
        "lower > upper": run(lower=jnp.array([-1.0, 0.6])),
        "nan bound": run(upper=jnp.array([jnp.nan, 0.5])),
        "infinite lower": run(lower=jnp.array([jnp.inf, -0.5]), upper=jnp.array([jnp.inf, 0.5])),
        "negative mu0": run(mu0=-1.0),
        "bounds wrong shape": run(lower=jnp.zeros(3)),
    }
    with pytest.warns(UserWarning, match="INVALID_INPUT"):
        cases["x0 wrong length"] = run(x0=jnp.zeros(4))
    with pytest.warns(UserWarning, match="shape mismatch"):
        cases["dynamics output shape"] = ilqr.solve(
            _grow_dynamics, unicycle_cost, unicycle_terminal, x0, U0, GOAL
        )
    for name, sol in cases.items():
        assert sol.status == Status.INVALID_INPUT, name
        assert np.all(np.isfinite(sol.U)), name
        assert sol.U.shape == (N_UNI, 2), name
    np.testing.assert_array_equal(cases["nan x0"].U, jnp.broadcast_to(hi, (N_UNI, 2)))
    with pytest.raises(ilqr.SolveError, match="INVALID_INPUT"):
        ilqr.solve_or_raise(
            unicycle, unicycle_cost, unicycle_terminal, x0, U0, GOAL, lower=hi, upper=lo
        )
    with pytest.raises(ValueError, match="U0"):
        ilqr.solve(unicycle, unicycle_cost, unicycle_terminal, x0, jnp.zeros(5), GOAL)


def test_shift_controls():
    U = jnp.arange(8.0).reshape(4, 2)
    np.testing.assert_array_equal(ilqr.shift_controls(U), [[2, 3], [4, 5], [6, 7], [6, 7]])
    np.testing.assert_array_equal(ilqr.shift_controls(U, 2, fill=[0, 0])[2:], 0)
    with pytest.raises(ValueError, match="steps"):
        ilqr.shift_controls(U, 5)
