"""Generic iterative LQR (iLQR / box-DDP) in JAX, float64. Knows nothing of vehicles.

Problem
-------
Minimise over controls ``U = (u_0, ..., u_{N-1})``::

    J(U) = sum_{t=0}^{N-1} cost(x_t, u_t, t, params) + terminal_cost(x_N, params)
    subject to  x_{t+1} = dynamics(x_t, u_t, t, params),  x_0 = x0,  lower_t <= u_t <= upper_t.

Contract
--------
- ``dynamics(x [n], u [m], t [], params) -> x_next [n]``, ``cost(x [n], u [m], t [], params) ->
  []``, ``terminal_cost(x [n], params) -> []``: pure, jax-traceable functions. ``t`` is the integer
  step index (a traced scalar). ``params`` is any pytree (an MPC passes its reference there); it
  may change between calls without recompiling. Shapes: ``x0 [n]``, ``U0 [N, m]``, ``X [N+1, n]``,
  ``lower``/``upper`` ``[m]`` or per step ``[N, m]`` (``None`` = unbounded).
- One jit-compiled function per ``(dynamics, cost, terminal_cost, settings, shapes)``: the
  callables are static jit arguments, hashed by identity, so pass the *same* function objects on
  every call (a fresh ``lambda`` per call recompiles). :func:`trace_count` counts traces.
- The solver returns data, not exceptions: :class:`Solution` with a :class:`Status`. Whatever the
  status, ``Solution.U`` is finite and inside ``[lower, upper]``: it is the best (lowest-cost)
  iterate, which is ``U0`` with non-finite entries replaced by 0 and clipped to the bounds when no
  step was accepted. Invalid input (wrong shapes, ``lower > upper``, NaN bounds, non-finite
  ``x0``, negative ``mu0``) gives ``Status.INVALID_INPUT`` (the only exception raised is for a
  ``U0`` that is not a non-empty 2-D array, for which no valid control exists).
  :func:`solve_or_raise` raises :class:`SolveError` for callers who prefer exceptions.
- Algorithm (Tassa, Erez & Todorov 2012; Nagariya & Saripalli, Algorithm 1): derivatives of all
  N steps at once (:func:`linearize`, :func:`quadratize`: vmap of jacfwd / hessian); a backward
  pass (:func:`backward_pass`, a ``lax.scan``) with Levenberg-Marquardt ``mu`` added to ``V_xx``
  and the quadratic increase/decrease schedule of Tassa et al.; a forward pass (:func:`rollout`)
  with a backtracking line search on ``alpha`` (``Settings.line_search_batch`` step sizes rolled
  out at once with vmap, the largest accepted one taken), accepting on sufficient decrease
  ``J - J_new >= accept_ratio * expected(alpha)`` (a non-finite cost is no
  decrease). Bounds: ``Settings(bounds="clamp")`` clips in the forward pass only, as in the
  paper; ``"box"`` (default) also solves a box-constrained QP per step in the backward pass
  (:func:`box_qp`, projected Newton as in Tassa, Mansard & Todorov 2014) and zeroes the feedback
  rows of the clamped controls.
- Warm start (MPC): ``solve(..., U0=shift_controls(prev.U), mu0=prev.mu)`` with a small
  ``Settings.max_iterations``; ``Solution.stats.K`` holds the last feedback gains.
- :func:`solve_pure` is the same solver as a pure, traceable function (vmap it over scenarios).
- State differences ``x - X_t`` in the forward pass are plain subtractions: a problem whose state
  holds angles should express them so that this is meaningful (e.g. error states).
"""

from __future__ import annotations

import dataclasses
import enum
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_solve

import nnilqr  # noqa: F401  (enables float64 before any array is made)

Array = jax.Array
Dynamics = Callable[[Array, Array, Array, Any], Array]
Cost = Callable[[Array, Array, Array, Any], Array]
TerminalCost = Callable[[Array, Any], Array]

__all__ = [
    "BackwardPassResult",
    "BoxQPResult",
    "Derivatives",
    "Settings",
    "Solution",
    "SolveError",
    "Stats",
    "Status",
    "backward_pass",
    "box_qp",
    "linearize",
    "quadratize",
    "rollout",
    "shift_controls",
    "solve",
    "solve_or_raise",
    "solve_pure",
    "trace_count",
]

_RUNNING = -1


class Status(enum.IntEnum):
    """Why the solver stopped."""

    CONVERGED = 0  #: relative cost decrease, expected decrease or step below tolerance
    MAX_ITERATIONS = 1  #: ``Settings.max_iterations`` reached (the usual MPC outcome)
    LINE_SEARCH_FAILED = 2  #: no alpha gave sufficient decrease and ``mu`` passed ``mu_max``
    REGULARIZATION_FAILED = 3  #: ``Q_uu`` stayed non positive definite up to ``mu_max``
    NONFINITE = 4  #: the rollout of ``U0`` or the derivatives at the iterate are not finite
    INVALID_INPUT = 5  #: shapes, bounds, ``x0`` or ``mu0`` are invalid; nothing was solved


class SolveError(RuntimeError):
    """Raised by :func:`solve_or_raise`; ``.solution`` holds the (valid) :class:`Solution`."""

    def __init__(self, message: str, solution: Solution) -> None:
        super().__init__(message)
        self.solution = solution


@dataclasses.dataclass(frozen=True)
class Settings:
    """Every knob of the solver, with its default and why. Hashable (a static jit argument).

    Attributes:
        bounds: ``"box"`` (default): box-QP in the backward pass plus clipping in the forward
            pass; ``"clamp"``: clipping in the forward pass only (the paper). ``"box"`` does not
            stall when bounds are active.
        max_iterations: outer iterations (backward pass + line search), >= 1. 100 solves a
            problem from scratch; an MPC warm start uses 1-5.
        mu_init: initial Levenberg-Marquardt ``mu`` (>= 0) added to ``V_xx``; 0 = regularise only
            when ``Q_uu`` is not positive definite. ``solve(mu0=...)`` overrides it per call.
        mu_min: smallest non-zero ``mu`` (> 0); a decrease below it sets ``mu`` to 0.
        mu_max: ``mu`` above this ends the solve (regularization / line search failed).
        mu_factor: base ``delta_0 > 1`` of the quadratic schedule of Tassa et al. 2012:
            increase ``delta = max(delta_0, delta*delta_0)``, ``mu = max(mu_min, mu*delta)``;
            decrease ``delta = min(1/delta_0, delta/delta_0)``, ``mu = mu*delta`` (0 below mu_min).
        alpha_init: first step size tried in the line search, in (0, 1].
        alpha_shrink: factor in (0, 1) between successive step sizes.
        line_search_steps: number of step sizes tried, >= 1 (smallest alpha is
            ``alpha_init * alpha_shrink**(line_search_steps - 1)``, 0.5**9 ~ 2e-3 by default).
        line_search_batch: step sizes rolled out at once (``vmap`` over alpha), >= 1. The
            search takes the largest accepted alpha of the first batch that has one, so the
            result equals the one-at-a-time search (``1``); a batch costs little more than a
            single rollout on a CPU, whose rollout time is loop overhead, not arithmetic.
            Default 1: the warm-started MPC usually accepts alpha = 1, and batches of 4
            measured 5-10 % slower there; larger batches pay when many steps are rejected
            (cold starts).
        accept_ratio: accept a step when the actual decrease is at least this fraction of the
            decrease the quadratic model expects, in [0, 1). 0.1 as in Tassa et al.
        cost_tolerance: converged when the relative cost decrease of a step, or the expected
            decrease of the next step, is below this (relative to ``|J|``), >= 0.
        step_tolerance: converged when ``max|U_new - U| <= step_tolerance * (1 + max|U|)``, >= 0.
        qp_max_iterations: projected-Newton iterations of the box QP per step, >= 1.
        qp_tolerance: box-QP stops when the free gradient's max-norm is below
            ``qp_tolerance * (1 + max|g|)``, > 0.
    """

    bounds: str = "box"
    max_iterations: int = 100
    mu_init: float = 0.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 2.0
    alpha_init: float = 1.0
    alpha_shrink: float = 0.5
    line_search_steps: int = 10
    line_search_batch: int = 1
    accept_ratio: float = 0.1
    cost_tolerance: float = 1e-8
    step_tolerance: float = 1e-8
    qp_max_iterations: int = 20
    qp_tolerance: float = 1e-10

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ValueError(f"Settings.{name}={getattr(self, name)!r}: {why}")

        if self.bounds not in ("box", "clamp"):
            bad("bounds", "must be 'box' or 'clamp'")
        for name in (
            "max_iterations",
            "line_search_steps",
            "line_search_batch",
            "qp_max_iterations",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                bad(name, "must be an integer >= 1")
        for name in (
            "mu_init",
            "mu_min",
            "mu_max",
            "mu_factor",
            "alpha_init",
            "alpha_shrink",
            "accept_ratio",
            "cost_tolerance",
            "step_tolerance",
            "qp_tolerance",
        ):
            if not np.isfinite(getattr(self, name)):
                bad(name, "must be finite")
        if self.mu_init < 0:
            bad("mu_init", "must be >= 0")
        if self.mu_min <= 0:
            bad("mu_min", "must be > 0")
        if self.mu_max <= self.mu_min:
            bad("mu_max", f"must be > mu_min={self.mu_min}")
        if self.mu_init > self.mu_max:
            bad("mu_init", f"must be <= mu_max={self.mu_max}")
        if self.mu_factor <= 1:
            bad("mu_factor", "must be > 1")
        if not 0 < self.alpha_init <= 1:
            bad("alpha_init", "must be in (0, 1]")
        if not 0 < self.alpha_shrink < 1:
            bad("alpha_shrink", "must be in (0, 1)")
        if not 0 <= self.accept_ratio < 1:
            bad("accept_ratio", "must be in [0, 1)")
        if self.cost_tolerance < 0:
            bad("cost_tolerance", "must be >= 0")
        if self.step_tolerance < 0:
            bad("step_tolerance", "must be >= 0")
        if self.qp_tolerance <= 0:
            bad("qp_tolerance", "must be > 0")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Stats:
    """Per-iteration and summary figures (fixed shapes; ``I = Settings.max_iterations``).

    Attributes:
        cost_history: ``[I+1]`` cost of ``U0`` then after each iteration (NaN after the end).
        mu_history: ``[I]`` ``mu`` used in each iteration's accepted backward pass.
        alpha_history: ``[I]`` accepted step size per iteration (0 = rejected or no step).
        line_search_steps: ``[I]`` rollouts tried by each iteration's line search.
        regularization_increases: ``[]`` total ``mu`` increases due to a non-PD ``Q_uu``.
        expected_reduction: ``[]`` model decrease of the last backward pass at alpha = 1.
        gradient_norm: ``[]`` max-norm of the projected gradient ``dJ/dU`` (components at a
            bound pointing outward removed) at the last iterate where derivatives were taken.
        K: ``[N, m, n]`` feedback gains of the last successful backward pass.
        k: ``[N, m]`` feedforward steps of the last successful backward pass.
    """

    cost_history: Array
    mu_history: Array
    alpha_history: Array
    line_search_steps: Array
    regularization_increases: Array
    expected_reduction: Array
    gradient_norm: Array
    K: Array
    k: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Solution:
    """Result of :func:`solve`.

    Attributes:
        X: ``[N+1, n]`` rollout of ``U`` from ``x0`` (may be non-finite when ``status`` is
            ``NONFINITE`` or ``INVALID_INPUT``).
        U: ``[N, m]`` controls: always finite and inside the bounds.
        cost: ``[]`` total cost of ``U`` (``inf`` when not finite).
        iterations: ``[]`` outer iterations run.
        mu: ``[]`` final regularization (pass as ``mu0`` to the next warm-started solve).
        alpha: ``[]`` step size of the last iteration (0 when it took no step).
        status: :class:`Status` (an int array inside :func:`solve_pure`).
        stats: :class:`Stats`.
    """

    X: Array
    U: Array
    cost: Array
    iterations: Array
    mu: Array
    alpha: Array
    status: Any
    stats: Stats


class _Counter:
    """Number of times the solver core was traced (one trace = one compilation)."""

    def __init__(self) -> None:
        self.value = 0


_TRACES = _Counter()


def trace_count() -> int:
    """How many times the jitted solver core has been traced in this process."""
    return _TRACES.value


# ----------------------------------------------------------------------------- combinators


def linearize(
    fun: Dynamics, X: Array, U: Array, t: Array, params: Any = None
) -> tuple[Array, Array]:
    """Jacobians of ``fun(x, u, t, params) -> [n_out]`` at every step, all at once.

    Args:
        X: ``[N, n]`` states, U: ``[N, m]`` controls, t: ``[N]`` step indices.
    Returns:
        ``(A [N, n_out, n], B [N, n_out, m])`` with ``A_t = d fun / dx``, ``B_t = d fun / du``.
    """
    jac = jax.jacfwd(fun, argnums=(0, 1))
    return jax.vmap(jac, in_axes=(0, 0, 0, None))(X, U, t, params)


def quadratize(
    fun: Cost, X: Array, U: Array, t: Array, params: Any = None
) -> tuple[Array, Array, Array, Array, Array]:
    """Gradients and Hessian blocks of a scalar ``fun(x, u, t, params)`` at every step.

    Args:
        X: ``[N, n]`` states, U: ``[N, m]`` controls, t: ``[N]`` step indices.
    Returns:
        ``(l_x [N, n], l_u [N, m], l_xx [N, n, n], l_ux [N, m, n], l_uu [N, m, m])``.
    """

    def one(x: Array, u: Array, tt: Array) -> tuple[Array, ...]:
        gx, gu = jax.grad(fun, argnums=(0, 1))(x, u, tt, params)
        (hxx, _), (hux, huu) = jax.hessian(fun, argnums=(0, 1))(x, u, tt, params)
        return gx, gu, hxx, hux, huu

    return jax.vmap(one)(X, U, t)


class Derivatives(NamedTuple):
    """Local model of the problem around ``(X, U)`` (shapes as in :func:`linearize`)."""

    fx: Array  # [N, n, n]
    fu: Array  # [N, n, m]
    lx: Array  # [N, n]
    lu: Array  # [N, m]
    lxx: Array  # [N, n, n]
    lux: Array  # [N, m, n]
    luu: Array  # [N, m, m]
    vx: Array  # [n]  terminal gradient
    vxx: Array  # [n, n] terminal Hessian


def derivatives(
    dynamics: Dynamics,
    cost: Cost,
    terminal_cost: TerminalCost,
    X: Array,
    U: Array,
    params: Any = None,
) -> Derivatives:
    """All derivatives the backward pass needs at ``X [N+1, n]``, ``U [N, m]``."""
    t = jnp.arange(U.shape[0])
    fx, fu = linearize(dynamics, X[:-1], U, t, params)
    lx, lu, lxx, lux, luu = quadratize(cost, X[:-1], U, t, params)
    vx = jax.grad(terminal_cost)(X[-1], params)
    vxx = jax.hessian(terminal_cost)(X[-1], params)
    return Derivatives(fx, fu, lx, lu, lxx, lux, luu, vx, vxx)


# ----------------------------------------------------------------------------- box QP


class BoxQPResult(NamedTuple):
    """Result of :func:`box_qp` for an ``m``-dimensional QP."""

    x: Array  # [m] minimiser
    free: Array  # [m] bool, False where x is at a bound with the gradient pointing outward
    inverse: Array  # [m, m] inverse of H on the free block, identity elsewhere
    ok: Array  # [] bool, H was positive definite on every free block met
    iterations: Array  # [] projected-Newton iterations


def _sym(H: Array) -> Array:
    return 0.5 * (H + H.T)


#: command sizes up to this use the unrolled small factorization below
_SMALL_M = 4


def _cholesky(H: Array) -> Array:
    """Lower Cholesky factor of ``H [m, m]``; NaN entries where ``H`` is not positive definite.

    For ``m <= _SMALL_M`` the factorization is written out entry by entry: a few fused scalar
    operations instead of a LAPACK call, which inside the backward pass's scan costs more in
    dispatch than in arithmetic. Larger ``m`` use ``jnp.linalg.cholesky`` (same NaN convention).
    """
    m = H.shape[0]
    if m > _SMALL_M:
        return jnp.linalg.cholesky(H)
    L = [[jnp.zeros((), H.dtype) for _ in range(m)] for _ in range(m)]
    for j in range(m):
        d = H[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), jnp.zeros((), H.dtype))
        # sqrt of a non-positive pivot: NaN, as LAPACK reports failure (checked by callers)
        L[j][j] = jnp.sqrt(jnp.where(d > 0, d, jnp.nan))
        for i in range(j + 1, m):
            off = H[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), H.dtype))
            L[i][j] = off / L[j][j]
    return jnp.stack([jnp.stack(row) for row in L])


def _cho_solve(L: Array, B: Array) -> Array:
    """Solve ``L L^T X = B`` for ``X`` (``B [m]`` or ``[m, k]``), ``L`` from :func:`_cholesky`."""
    m = L.shape[0]
    if m > _SMALL_M:
        return cho_solve((L, True), B)
    y: list[Array] = []
    for i in range(m):  # forward: L y = B
        acc = B[i] - sum((L[i, k] * y[k] for k in range(i)), jnp.zeros_like(B[i]))
        y.append(acc / L[i, i])
    x: list[Array] = [jnp.zeros_like(B[0])] * m
    for i in reversed(range(m)):  # backward: L^T x = y
        acc = y[i] - sum((L[k, i] * x[k] for k in range(i + 1, m)), jnp.zeros_like(B[i]))
        x[i] = acc / L[i, i]
    return jnp.stack(x)


def _inverse_small(H: Array) -> tuple[Array, Array]:
    """Inverse of a symmetric ``H [m, m]``, ``m <= 3``, by its adjugate; ``ok`` = positive
    definite (Sylvester: every leading principal minor > 0). NaN entries when not ``ok``.

    One division per matrix: inside a scan step, XLA:CPU gives every division or square root
    with several users a kernel of its own (~0.5 us each), which a Cholesky factor and two
    triangular solves pay a dozen times over.
    """
    m = H.shape[0]
    if m == 1:
        det = H[0, 0]
        ok = det > 0
        adj = jnp.ones((1, 1), H.dtype)
    elif m == 2:
        a, b, d = H[0, 0], H[0, 1], H[1, 1]
        det = a * d - b * b
        ok = (a > 0) & (det > 0)
        adj = jnp.stack([jnp.stack([d, -b]), jnp.stack([-b, a])])
    else:
        a, b, c = H[0, 0], H[0, 1], H[0, 2]
        e, f, i = H[1, 1], H[1, 2], H[2, 2]
        A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
        E, F, I = a * i - c * c, b * c - a * f, a * e - b * b
        det = a * A + b * B + c * C
        ok = (a > 0) & (I > 0) & (det > 0)
        adj = jnp.stack([jnp.stack([A, B, C]), jnp.stack([B, E, F]), jnp.stack([C, F, I])])
    inv = adj * jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), jnp.nan)
    return inv, ok


def _masked_inverse(H: Array, free: Array) -> tuple[Array, Array]:
    """Inverse of ``H [m, m]`` restricted to ``free`` (identity on the other rows/columns) and
    whether that block is positive definite (NaN entries when not)."""
    m = H.shape[0]
    eye = jnp.eye(m, dtype=H.dtype)
    Hm = jnp.where(free[:, None] & free[None, :], H, eye)
    if m <= 3:
        return _inverse_small(Hm)
    L = _cholesky(Hm)
    return _cho_solve(L, eye), jnp.all(jnp.isfinite(L))


def _clamped(x: Array, grad: Array, lower: Array, upper: Array) -> Array:
    return ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))


def box_qp(
    H: Array,
    g: Array,
    lower: Array,
    upper: Array,
    x0: Array | None = None,
    max_iterations: int = 20,
    tolerance: float = 1e-10,
    line_search_steps: int = 20,
) -> BoxQPResult:
    """Minimise ``g.x + x.H.x / 2`` subject to ``lower <= x <= upper`` by projected Newton.

    Each iteration: the clamped set is the controls at a bound whose gradient points outward;
    a Newton step on the free block (``H_ff`` inverted by its adjugate for m <= 3, by Cholesky
    above) is followed by a projected Armijo backtracking search. Stops when the free gradient
    is below ``tolerance * (1 + max|g|)``, when no step decreases the objective, or after
    ``max_iterations``.

    Args:
        H: ``[m, m]`` symmetric Hessian (positive definite on the free block for ``ok``).
        g: ``[m]`` gradient at 0. lower, upper: ``[m]`` bounds (may be infinite; need
            ``lower <= 0 <= upper`` only if ``x0`` is None and 0 should be feasible).
        x0: ``[m]`` warm start (clipped into the box); zeros if None.
    Returns:
        :class:`BoxQPResult`; ``inverse`` and ``free`` are those of the returned ``x``.
    """
    H = _sym(H)
    x = jnp.clip(jnp.zeros_like(g) if x0 is None else x0, lower, upper)
    scale = 1.0 + jnp.max(jnp.abs(g))

    def q(z: Array) -> Array:
        return g @ z + 0.5 * z @ H @ z

    def optimal(x: Array, grad: Array) -> tuple[Array, Array]:
        free = ~_clamped(x, grad, lower, upper)
        return free, jnp.max(jnp.abs(jnp.where(free, grad, 0.0))) <= tolerance * scale

    def body(state: tuple[Array, Array, Array, Array]) -> tuple[Array, Array, Array, Array]:
        it, x, _, ok = state
        grad = g + H @ x
        free, small = optimal(x, grad)
        gfree = jnp.where(free, grad, 0.0)
        Hinv, ok_l = _masked_inverse(H, free)
        dx = jnp.where(free, -(Hinv @ gfree), 0.0)
        f0 = q(x)
        # projected Armijo search, every step size at once (m is small: one fused evaluation
        # instead of a nested loop), the largest accepted step taken
        steps = 0.5 ** jnp.arange(line_search_steps, dtype=x.dtype)
        xs = jnp.clip(x[None, :] + steps[:, None] * dx[None, :], lower, upper)
        qs = xs @ g + 0.5 * jnp.einsum("si,ij,sj->s", xs, H, xs)
        ok_ls = qs <= f0 + 1e-4 * ((xs - x[None, :]) @ grad)
        accepted = jnp.any(ok_ls)
        xn = xs[jnp.argmax(ok_ls)]
        # the optimality test of the new point is done here, not at the next iteration's
        # start: a Newton step that lands on the optimum (the usual case once the active set
        # is right, e.g. from a warm start) ends the loop after one iteration instead of two
        _, small_n = optimal(xn, g + H @ xn)
        moved = ~small & ok_l & accepted
        x_new = jnp.where(moved, xn, x)
        stop = ~moved | small_n
        return it + 1, x_new, stop, ok & (ok_l | small)

    def cond(state: tuple[Array, Array, Array, Array]) -> Array:
        return (state[0] < max_iterations) & ~state[2]

    it, x, _, ok = lax.while_loop(
        cond, body, (jnp.asarray(0), x, jnp.asarray(False), jnp.asarray(True))
    )
    free = ~_clamped(x, g + H @ x, lower, upper)
    Hinv, ok_f = _masked_inverse(H, free)
    return BoxQPResult(x=x, free=free, inverse=Hinv, ok=ok & ok_f, iterations=it)


# ----------------------------------------------------------------------------- passes


class BackwardPassResult(NamedTuple):
    """Result of :func:`backward_pass`."""

    k: Array  # [N, m] feedforward steps
    K: Array  # [N, m, n] feedback gains
    dV1: Array  # [] sum_t k_t.Q_u   (expected change = alpha*dV1 + alpha^2*dV2)
    dV2: Array  # [] sum_t k_t.Q_uu_reg.k_t / 2
    ok: Array  # [] bool: Q_uu (regularised) positive definite where needed at every step
    gradient: Array  # [N, m] open-loop gradient dJ/dU_t (adjoint recursion)


def backward_pass(
    d: Derivatives,
    mu: Array | float,
    du_lower: Array,
    du_upper: Array,
    k_init: Array | None = None,
    box: bool = True,
    qp_max_iterations: int = 20,
    qp_tolerance: float = 1e-10,
) -> BackwardPassResult:
    """Riccati-like recursion with ``mu`` added to ``V_xx`` (Tassa et al. 2012, eq. 10).

    ``Q_uu = l_uu + f_u'(V_xx + mu I) f_u`` and ``Q_ux = l_ux + f_u'(V_xx + mu I) f_x``
    give ``k``, ``K``; the value update uses the unregularised blocks.

    Args:
        d: :class:`Derivatives` at the current trajectory.
        mu: ``[]`` regularization (>= 0).
        du_lower, du_upper: ``[N, m]`` bounds on the step, ``lower - U`` and ``upper - U``.
        k_init: ``[N, m]`` warm start of the box QP (zeros if None).
        box: True solves the box QP per step (clamped rows of ``k`` and ``K`` zero); False
            ignores the bounds (the paper's clamp mode).
    Returns:
        :class:`BackwardPassResult`.
    """
    N, n, m = d.fu.shape
    nm = n + m
    if k_init is None:
        k_init = jnp.zeros((N, m), d.fu.dtype)

    # per-step blocks that do not depend on the recursion, for all steps at once: F = [f_x f_u]
    # [N, n, n+m], the u rows of F'F (the mu term of Q_uu and Q_ux), and the cost's Hessian
    # and gradient in the same (x, u) blocks
    F = jnp.concatenate([d.fx, d.fu], axis=2)
    FtF_u = jnp.einsum("tki,tkj->tij", d.fu, F)  # [N, m, n+m]
    Lq = jnp.concatenate(
        [
            jnp.concatenate([d.lxx, jnp.swapaxes(d.lux, 1, 2)], axis=2),
            jnp.concatenate([d.lux, d.luu], axis=2),
        ],
        axis=1,
    )  # [N, n+m, n+m]
    lq = jnp.concatenate([d.lx, d.lu], axis=1)  # [N, n+m]
    eye_n = jnp.eye(n, dtype=F.dtype)

    # The recursion is written with few, larger products: XLA:CPU runs a scan step as a
    # sequence of kernels, each costing ~0.2 us of dispatch whatever its size, so the number
    # of operations per step, not their arithmetic, is what the backward pass costs here.
    def step(P: Array, inp: tuple[Array, ...]):
        # P [n, n+2] = [V_xx | V_x | lambda] (lambda: the open-loop adjoint, for the gradient)
        Ft, Mu, Lt, lt, lo, hi, k0 = inp
        A = P[:, :n] @ Ft  # V_xx F [n, n+m]
        B = Ft.T @ jnp.concatenate([A, P[:, n:]], axis=1)  # [F'V_xx F | F'V_x | F'lambda]
        Q = _sym(Lt + B[:, :nm])  # [[Q_xx Q_xu] [Q_ux Q_uu]]
        q = lt + B[:, nm]  # [Q_x; Q_u]
        Qu, Quu, Qux = q[n:], Q[n:, n:], Q[n:, :n]
        Quu_r = _sym(Quu + mu * Mu[:, n:])
        Qux_r = Qux + mu * Mu[:, :n]
        if box:
            res = box_qp(Quu_r, Qu, lo, hi, k0, qp_max_iterations, qp_tolerance)
            k, free, ok_t = res.x, res.free, res.ok
            K = jnp.where(free[:, None], -(res.inverse @ jnp.where(free[:, None], Qux_r, 0)), 0)
        else:
            Hinv, ok_t = _masked_inverse(Quu_r, jnp.ones((m,), bool))
            Kk = -(Hinv @ jnp.concatenate([Qux_r, Qu[:, None]], axis=1))
            K, k = Kk[:, :n], Kk[:, n]
        # value update with the unregularised blocks: with T = [[I, 0], [K, k]] [n+m, n+1],
        # T'Q T holds V_xx (top left), the K'Q_uu k + Q_xu k part of V_x and k'Q_uu k
        T = jnp.concatenate(
            [jnp.concatenate([eye_n, jnp.zeros((n, 1), F.dtype)], axis=1),
             jnp.concatenate([K, k[:, None]], axis=1)],
            axis=0,
        )  # fmt: skip
        V = T.T @ jnp.concatenate([Q @ T, q[:, None]], axis=1)  # [n+1, n+2]
        Vxx_new = _sym(V[:n, :n])
        Vx_new = V[:n, n] + V[:n, n + 1]  # Q_x + K'Q_u + Q_xu k + K'Q_uu k
        lam_new = lt[:n] + B[:n, nm + 1]
        gu = lt[n:] + B[n:, nm + 1]
        dv1 = V[n, n + 1]  # k'Q_u
        dv2 = 0.5 * (V[n, n] + mu * (k @ Mu[:, n:] @ k))  # k'Q_uu_reg k / 2
        out = jnp.concatenate(
            [k, K.reshape(-1), jnp.stack([dv1, dv2, ok_t.astype(F.dtype)]), gu]
        )  # fmt: skip
        return jnp.concatenate([Vxx_new, Vx_new[:, None], lam_new[:, None]], axis=1), out

    P0 = jnp.concatenate([_sym(d.vxx), d.vx[:, None], d.vx[:, None]], axis=1)
    xs = (F, FtF_u, Lq, lq, du_lower, du_upper, k_init)
    _, out = lax.scan(step, P0, xs, reverse=True)
    k = out[:, :m]
    K = out[:, m : m + m * n].reshape(N, m, n)
    dv = out[:, m + m * n : m + m * n + 2]
    ok_steps = out[:, m + m * n + 2] > 0.5
    gu = out[:, m + m * n + 3 :]
    ok = jnp.all(ok_steps) & jnp.all(jnp.isfinite(k)) & jnp.all(jnp.isfinite(K))
    return BackwardPassResult(
        k=k, K=K, dV1=jnp.sum(dv[:, 0]), dV2=jnp.sum(dv[:, 1]), ok=ok, gradient=gu
    )


def _simulate(
    dynamics: Dynamics, cost: Cost, terminal_cost: TerminalCost, x0: Array, U: Array, params: Any
) -> tuple[Array, Array]:
    """Open-loop rollout: ``(X [N+1, n], J [])``."""

    def step(x: Array, inp: tuple[Array, Array]) -> tuple[Array, tuple[Array, Array]]:
        u, tt = inp
        return dynamics(x, u, tt, params), (x, cost(x, u, tt, params))

    xN, (Xs, cs) = lax.scan(step, x0, (U, jnp.arange(U.shape[0])))
    return jnp.concatenate([Xs, xN[None]]), jnp.sum(cs) + terminal_cost(xN, params)


def rollout(
    dynamics: Dynamics,
    cost: Cost,
    terminal_cost: TerminalCost,
    x0: Array,
    X: Array,
    U: Array,
    k: Array,
    K: Array,
    alpha: Array | float,
    lower: Array,
    upper: Array,
    params: Any = None,
) -> tuple[Array, Array, Array]:
    """Forward pass ``u_t = clip(U_t + alpha k_t + K_t (x_t - X_t), lower_t, upper_t)``.

    Args:
        x0: ``[n]``; X: ``[N+1, n]`` nominal states; U: ``[N, m]`` nominal controls;
        k: ``[N, m]``; K: ``[N, m, n]``; lower, upper: ``[N, m]``.
    Returns:
        ``(X_new [N+1, n], U_new [N, m], J_new [])``.
    """

    def step(x: Array, inp: tuple[Array, ...]) -> tuple[Array, tuple[Array, Array, Array]]:
        xt, ut, kt, Kt, lo, hi, tt = inp
        u = jnp.clip(ut + alpha * kt + Kt @ (x - xt), lo, hi)
        return dynamics(x, u, tt, params), (x, u, cost(x, u, tt, params))

    t = jnp.arange(U.shape[0])
    xN, (Xs, Us, cs) = lax.scan(step, x0, (X[:-1], U, k, K, lower, upper, t))
    return jnp.concatenate([Xs, xN[None]]), Us, jnp.sum(cs) + terminal_cost(xN, params)


# ----------------------------------------------------------------------------- solver core


def _mu_increase(mu: Array, delta: Array, s: Settings) -> tuple[Array, Array]:
    delta = jnp.maximum(s.mu_factor, delta * s.mu_factor)
    return jnp.maximum(s.mu_min, mu * delta), delta


def _mu_decrease(mu: Array, delta: Array, s: Settings) -> tuple[Array, Array]:
    delta = jnp.minimum(1.0 / s.mu_factor, delta / s.mu_factor)
    mu = mu * delta
    return jnp.where(mu > s.mu_min, mu, 0.0), delta


class _State(NamedTuple):
    it: Array
    X: Array
    U: Array
    J: Array
    mu: Array
    delta: Array
    alpha: Array
    status: Array
    k: Array
    K: Array
    cost_history: Array
    mu_history: Array
    alpha_history: Array
    ls_steps: Array
    reg_increases: Array
    expected: Array
    grad_norm: Array


def _empty_stats(N: int, n: int, m: int, s: Settings, J0: Array) -> Stats:
    I = s.max_iterations
    return Stats(
        cost_history=jnp.full((I + 1,), jnp.nan).at[0].set(J0),
        mu_history=jnp.full((I,), jnp.nan),
        alpha_history=jnp.zeros((I,)),
        line_search_steps=jnp.zeros((I,), jnp.int32),
        regularization_increases=jnp.asarray(0, jnp.int32),
        expected_reduction=jnp.asarray(jnp.nan),
        gradient_norm=jnp.asarray(jnp.nan),
        K=jnp.zeros((N, m, n)),
        k=jnp.zeros((N, m)),
    )


def _initial_controls(U0: Array, lower: Array, upper: Array) -> Array:
    """``U0 [N, m]`` with non-finite entries set to 0, clipped to the bounds ``[N, m]``.

    Unusable bounds (NaN, ``lower = +inf``, ``upper = -inf``) are ignored so the result is
    always finite.
    """
    lo = jnp.where(jnp.isnan(lower) | (lower == jnp.inf), -jnp.inf, lower)
    hi = jnp.where(jnp.isnan(upper) | (upper == -jnp.inf), jnp.inf, upper)
    return jnp.clip(jnp.where(jnp.isfinite(U0), U0, 0.0), lo, hi)


def _shapes_agree(
    dynamics: Dynamics, cost: Cost, terminal_cost: TerminalCost, x: Array, u: Array, params: Any
) -> bool:
    """Trace-time check that ``x [n]``, ``u [m]`` fit the problem's functions.

    A function that cannot be traced with these shapes counts as a mismatch; the error is
    reported as a warning (once per compilation) rather than raised.
    """
    t = jnp.asarray(0)
    try:
        out = jax.eval_shape(dynamics, x, u, t, params)
        c = jax.eval_shape(cost, x, u, t, params)
        tc = jax.eval_shape(terminal_cost, x, params)
    except (TypeError, ValueError, IndexError) as err:
        warnings.warn(
            f"iLQR: problem functions fail on x {x.shape}, u {u.shape}: {err}; "
            "returning Status.INVALID_INPUT",
            stacklevel=3,
        )
        return False
    ok = out.shape == x.shape and c.shape == () and tc.shape == ()
    if not ok:
        warnings.warn(
            f"iLQR: shape mismatch: x0 {x.shape}, dynamics -> {out.shape}, cost -> {c.shape}, "
            f"terminal_cost -> {tc.shape}; returning Status.INVALID_INPUT",
            stacklevel=3,
        )
    return ok


def solve_pure(
    dynamics: Dynamics,
    cost: Cost,
    terminal_cost: TerminalCost,
    settings: Settings,
    x0: Array,
    U0: Array,
    params: Any,
    lower: Array,
    upper: Array,
    mu0: Array,
) -> Solution:
    """The solver as a pure, traceable function (jit it, vmap it over scenarios).

    Same contract as :func:`solve` except: ``lower``/``upper`` must be full ``[N, m]`` arrays
    (use ``-inf``/``inf`` for unbounded), ``mu0`` is a ``[]`` array, and ``status`` is an int
    array (``Status(int(sol.status))`` converts it).
    """
    _TRACES.value += 1
    s = settings
    x0 = jnp.asarray(x0, jnp.float64)
    U0 = jnp.asarray(U0, jnp.float64)
    lower = jnp.asarray(lower, jnp.float64)
    upper = jnp.asarray(upper, jnp.float64)
    mu0 = jnp.asarray(mu0, jnp.float64)
    N, m = U0.shape
    n = x0.shape[0]
    U_init = _initial_controls(U0, lower, upper)

    if not _shapes_agree(dynamics, cost, terminal_cost, x0, U0[0], params):
        return Solution(
            X=jnp.full((N + 1, n), jnp.nan),
            U=U_init,
            cost=jnp.asarray(jnp.inf),
            iterations=jnp.asarray(0, jnp.int32),
            mu=mu0,
            alpha=jnp.asarray(0.0),
            status=jnp.asarray(Status.INVALID_INPUT, jnp.int32),
            stats=_empty_stats(N, n, m, s, jnp.asarray(jnp.inf)),
        )

    valid = (
        jnp.all(jnp.isfinite(x0))
        & ~jnp.any(jnp.isnan(lower))
        & ~jnp.any(jnp.isnan(upper))
        & jnp.all(lower <= upper)
        & jnp.all(lower < jnp.inf)
        & jnp.all(upper > -jnp.inf)
        & jnp.isfinite(mu0)
        & (mu0 >= 0)
    )
    X0, J0 = _simulate(dynamics, cost, terminal_cost, x0, U_init, params)
    finite0 = jnp.isfinite(J0) & jnp.all(jnp.isfinite(X0))
    status0 = jnp.where(
        ~valid, Status.INVALID_INPUT, jnp.where(finite0, _RUNNING, Status.NONFINITE)
    ).astype(jnp.int32)
    J0 = jnp.where(finite0 & valid, J0, jnp.inf)
    st0 = _empty_stats(N, n, m, s, J0)
    state = _State(
        it=jnp.asarray(0, jnp.int32),
        X=X0,
        U=U_init,
        J=J0,
        mu=mu0,
        delta=jnp.asarray(1.0),
        alpha=jnp.asarray(0.0),
        status=status0,
        k=st0.k,
        K=st0.K,
        cost_history=st0.cost_history,
        mu_history=st0.mu_history,
        alpha_history=st0.alpha_history,
        ls_steps=st0.line_search_steps,
        reg_increases=st0.regularization_increases,
        expected=st0.expected_reduction,
        grad_norm=st0.gradient_norm,
    )
    box = s.bounds == "box"

    def body(st: _State) -> _State:
        d = derivatives(dynamics, cost, terminal_cost, st.X, st.U, params)
        finite_d = jnp.all(
            jnp.asarray([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(d)])
        )
        du_lo, du_hi = lower - st.U, upper - st.U

        def attempt(mu: Array) -> BackwardPassResult:
            return backward_pass(
                d, mu, du_lo, du_hi, st.k, box, s.qp_max_iterations, s.qp_tolerance
            )

        # One traced copy of the backward pass: the first try runs inside the loop too.
        def reg_cond(c: tuple) -> Array:
            mu, _, r, tries = c
            return (tries == 0) | (~r.ok & (mu <= s.mu_max) & finite_d)

        def reg_body(c: tuple) -> tuple:
            mu, delta, _, tries = c
            mu, delta = lax.cond(tries > 0, lambda: _mu_increase(mu, delta, s), lambda: (mu, delta))
            return mu, delta, attempt(mu), tries + 1

        dummy = BackwardPassResult(
            k=st.k,
            K=st.K,
            dV1=jnp.asarray(0.0),
            dV2=jnp.asarray(0.0),
            ok=jnp.asarray(False),
            gradient=jnp.zeros_like(st.U),
        )
        mu, delta, r, tries = lax.while_loop(
            reg_cond, reg_body, (st.mu, st.delta, dummy, jnp.asarray(0, jnp.int32))
        )
        n_inc = tries - 1
        bp_ok = r.ok & finite_d
        expected1 = -(r.dV1 + r.dV2)
        converged_pre = bp_ok & (expected1 <= s.cost_tolerance * jnp.abs(st.J))
        do_search = bp_ok & ~converged_pre

        P = min(s.line_search_batch, s.line_search_steps)
        n_batches = -(-s.line_search_steps // P)
        tries = jnp.arange(n_batches * P)
        alphas = s.alpha_init * s.alpha_shrink ** jnp.minimum(tries, s.line_search_steps - 1)

        def trial(alpha: Array) -> tuple[Array, Array, Array]:
            return rollout(
                dynamics, cost, terminal_cost, x0, st.X, st.U, r.k, r.K, alpha, lower, upper, params
            )

        def ls_cond(c: tuple) -> Array:
            return do_search & (c[0] < n_batches) & ~c[1]

        def ls_body(c: tuple) -> tuple:
            b = c[0]
            a = lax.dynamic_slice(alphas, (b * P,), (P,))
            Xb, Ub, Jb = jax.vmap(trial)(a)
            finite = (
                jnp.isfinite(Jb)
                & jnp.all(jnp.isfinite(Xb), axis=(1, 2))
                & jnp.all(jnp.isfinite(Ub), axis=(1, 2))
            )
            actual = st.J - Jb
            expected = -(a * r.dV1 + a**2 * r.dV2)
            ok = finite & (actual > 0) & (actual >= s.accept_ratio * expected)
            ok = ok & (b * P + jnp.arange(P) < s.line_search_steps)
            j = jnp.argmax(ok)  # the largest accepted alpha of this batch
            tried = jnp.minimum((b + 1) * P, s.line_search_steps)
            return b + 1, jnp.any(ok), a[j], Xb[j], Ub[j], Jb[j], tried

        _, accepted, alpha, Xn, Un, Jn, i_ls = lax.while_loop(
            ls_cond,
            ls_body,
            (
                jnp.asarray(0, jnp.int32),
                jnp.asarray(False),
                jnp.asarray(0.0),
                st.X,
                st.U,
                st.J,
                jnp.asarray(0, jnp.int32),
            ),
        )
        alpha = jnp.where(accepted, alpha, 0.0)
        X = jnp.where(accepted, Xn, st.X)
        U = jnp.where(accepted, Un, st.U)
        J = jnp.where(accepted, Jn, st.J)
        mu_dec, delta_dec = _mu_decrease(mu, delta, s)
        mu_inc, delta_inc = _mu_increase(mu, delta, s)
        ls_failed = do_search & ~accepted
        mu_next = jnp.where(ls_failed, mu_inc, mu_dec)
        delta_next = jnp.where(ls_failed, delta_inc, delta_dec)
        step_small = jnp.max(jnp.abs(U - st.U)) <= s.step_tolerance * (1 + jnp.max(jnp.abs(U)))
        converged_post = accepted & ((st.J - J <= s.cost_tolerance * jnp.abs(st.J)) | step_small)
        it = st.it + 1
        status = jnp.select(
            [
                ~finite_d,
                ~r.ok,
                converged_pre | converged_post,
                ls_failed & (mu_next > s.mu_max),
                it >= s.max_iterations,
            ],
            [
                Status.NONFINITE,
                Status.REGULARIZATION_FAILED,
                Status.CONVERGED,
                Status.LINE_SEARCH_FAILED,
                Status.MAX_ITERATIONS,
            ],
            _RUNNING,
        ).astype(jnp.int32)
        g = r.gradient
        g = jnp.where(((st.U <= lower) & (g > 0)) | ((st.U >= upper) & (g < 0)), 0.0, g)
        return _State(
            it=it,
            X=X,
            U=U,
            J=J,
            mu=jnp.where(bp_ok, mu_next, mu),
            delta=jnp.where(bp_ok, delta_next, delta),
            alpha=alpha,
            status=status,
            k=jnp.where(bp_ok, r.k, st.k),
            K=jnp.where(bp_ok, r.K, st.K),
            cost_history=st.cost_history.at[st.it + 1].set(J),
            mu_history=st.mu_history.at[st.it].set(mu),
            alpha_history=st.alpha_history.at[st.it].set(alpha),
            ls_steps=st.ls_steps.at[st.it].set(i_ls),
            reg_increases=st.reg_increases + n_inc,
            expected=jnp.where(bp_ok, expected1, st.expected),
            grad_norm=jnp.where(finite_d, jnp.max(jnp.abs(g)), st.grad_norm),
        )

    st = lax.while_loop(lambda st: st.status == _RUNNING, body, state)
    return Solution(
        X=st.X,
        U=st.U,
        cost=st.J,
        iterations=st.it,
        mu=st.mu,
        alpha=st.alpha,
        status=st.status,
        stats=Stats(
            cost_history=st.cost_history,
            mu_history=st.mu_history,
            alpha_history=st.alpha_history,
            line_search_steps=st.ls_steps,
            regularization_increases=st.reg_increases,
            expected_reduction=st.expected,
            gradient_norm=st.grad_norm,
            K=st.K,
            k=st.k,
        ),
    )


_solve_jit = jax.jit(solve_pure, static_argnums=(0, 1, 2, 3))


# ----------------------------------------------------------------------------- public API


def _bounds(value: Any, N: int, m: int, fill: float) -> Array | None:
    """``[N, m]`` bound array, or None when the shape is neither ``[m]`` nor ``[N, m]``."""
    if value is None:
        return jnp.full((N, m), fill)
    b = jnp.asarray(value, jnp.float64)
    if b.shape == (m,) or b.shape == () or b.shape == (N, m):
        return jnp.broadcast_to(b, (N, m))
    return None


def solve(
    dynamics: Dynamics,
    cost: Cost,
    terminal_cost: TerminalCost,
    x0: Any,
    U0: Any,
    params: Any = None,
    lower: Any = None,
    upper: Any = None,
    settings: Settings = Settings(),
    *,
    mu0: float | Array | None = None,
) -> Solution:
    """Solve the problem of the module docstring from ``x0 [n]`` and initial controls ``U0``.

    Args:
        dynamics, cost, terminal_cost: see the module docstring (same objects every call).
        x0: ``[n]`` initial state. U0: ``[N, m]`` initial (warm-start) controls.
        params: pytree passed to the three functions; changes do not recompile.
        lower, upper: ``[m]`` or ``[N, m]`` control bounds; None = unbounded.
        settings: :class:`Settings` (static: a new value compiles once more).
        mu0: initial regularization, default ``settings.mu_init`` (warm start: ``prev.mu``).
    Returns:
        :class:`Solution` with ``status`` a :class:`Status`.
    Raises:
        ValueError: only if ``U0`` is not a non-empty 2-D array (no valid control exists).
    """
    U0 = jnp.asarray(U0, jnp.float64)
    if U0.ndim != 2 or U0.shape[0] < 1 or U0.shape[1] < 1:
        raise ValueError(f"solve: U0 must be a non-empty [N, m] array, got shape {U0.shape}")
    N, m = U0.shape
    x0 = jnp.asarray(x0, jnp.float64)
    lo = _bounds(lower, N, m, -jnp.inf)
    hi = _bounds(upper, N, m, jnp.inf)
    mu = jnp.asarray(settings.mu_init if mu0 is None else mu0, jnp.float64)
    if x0.ndim != 1 or lo is None or hi is None or mu.shape != ():
        n = x0.shape[0] if x0.ndim == 1 else 0
        if lo is None or hi is None:
            U = jnp.where(jnp.isfinite(U0), U0, 0.0)
        else:
            U = _initial_controls(U0, lo, hi)
        return Solution(
            X=jnp.full((N + 1, n), jnp.nan),
            U=U,
            cost=jnp.asarray(jnp.inf),
            iterations=jnp.asarray(0, jnp.int32),
            mu=jnp.asarray(settings.mu_init),
            alpha=jnp.asarray(0.0),
            status=Status.INVALID_INPUT,
            stats=_empty_stats(N, n, m, settings, jnp.asarray(jnp.inf)),
        )
    sol = _solve_jit(dynamics, cost, terminal_cost, settings, x0, U0, params, lo, hi, mu)
    return dataclasses.replace(sol, status=Status(int(sol.status)))


def solve_or_raise(*args: Any, **kwargs: Any) -> Solution:
    """:func:`solve`, raising :class:`SolveError` unless the status is CONVERGED or
    MAX_ITERATIONS (the outcomes an MPC treats as usable)."""
    sol = solve(*args, **kwargs)
    if sol.status not in (Status.CONVERGED, Status.MAX_ITERATIONS):
        raise SolveError(
            f"iLQR stopped with status {sol.status.name} after {int(sol.iterations)} "
            f"iterations (cost {float(sol.cost):.6g}, mu {float(sol.mu):.3g})",
            sol,
        )
    return sol


def shift_controls(U: Any, steps: int = 1, fill: Any = None) -> Array:
    """Warm start for the next MPC step: ``U [N, m]`` shifted ``steps`` ahead.

    The vacated tail repeats the last control, or ``fill [m]`` when given.
    """
    U = jnp.asarray(U, jnp.float64)
    if not 0 <= steps <= U.shape[0]:
        raise ValueError(f"shift_controls: steps={steps} must be in [0, N={U.shape[0]}]")
    tail = U[-1] if fill is None else jnp.asarray(fill, jnp.float64)
    return jnp.concatenate([U[steps:], jnp.broadcast_to(tail, (steps, U.shape[1]))])
