"""The warm iLQR solve of the tracking problems as one Numba-compiled CPU kernel.

What it is
----------
The same solver as :func:`nnilqr.ilqr.solve` (the reference: JAX is this module's oracle), for
a :class:`~nnilqr.vehicles.tracking.TrackingProblem` whose learned model is the MLP
(:class:`~nnilqr.dynamics.MLPStep`), written as ``numba.njit(cache=True)`` loops over float64
arrays allocated once per solve. On XLA:CPU a warm MPC step (N = 60, 3 iterations) executes
tens of thousands of tiny kernels, each paying dispatch; here it is one call.

Contract (as :mod:`nnilqr.ilqr`)
--------------------------------
- Same algorithm, step for step: rollout; linearization of the error-state propagation
  ``gamma`` (vehicles/tracking.py) with analytic Jacobians (the MLP's chained through its
  layers, with whitening, delta mask and linear skip as in ``dynamics._mlp_value_and_jacobian``;
  the kinematics' written out, with JAX's conventions at the corners of ``clip``/``max``:
  half the slope at a tie); the cost's gradients and Hessians; the backward pass with
  Levenberg-Marquardt ``mu`` on ``V_xx`` and the quadratic schedule; the projected-Newton box
  QP with its Armijo search (``ilqr.box_qp``) or the clamp mode; the backtracking line search
  with the same acceptance and convergence rules; the same :class:`~nnilqr.ilqr.Status` codes.
  Every returned control is finite and within the bounds, whatever the status.
- Kinematics supported, keyed on ``problem._kinematics.family``: ``"bicycle"`` (speed,
  steering-angle rate from the model, steering angle integrated and clipped to
  ``+-max_steer``, yaw rate ``v tan(phi) / L``), ``"unicycle"`` (speed and yaw rate from the
  model) and ``"single-track"`` (longitudinal speed, lateral speed ``vy`` and yaw rate from a
  three-output model; ``vy`` moves the tracked point sideways with the lever term: ``b yaw``
  reads ``vy + b yaw``); both formulations (``"paper"``, ``"frenet"``), the lever
  ``params["lever"]`` and the control-rate penalty (``u_prev`` in the state). Any other
  family, or a model that is not an :class:`~nnilqr.dynamics.MLPStep`, raises ValueError
  naming it (:func:`check_problem`), and the MPC keeps the JAX backend.
- :func:`solve` mirrors ``ilqr.solve(problem.dynamics, problem.cost, problem.terminal_cost,
  x0, U0, params, lower, upper, settings, mu0=...)`` and returns an :class:`ilqr.Solution`
  (numpy arrays). :class:`Solver` is the MPC's per-step entry: error state, params and solve
  from the raw observation, as ``mpc.fused_step`` does in JAX, and the solved plan's pedal
  projection and shift for the next warm start (:meth:`Solver.finish`), compiled too, so
  that only the MPC's checks and records stay in Python.

Where the time goes (``benchmarks/bench_mpc.py`` profiles each pass)
--------------------------------------------------------------------
- The MLP is most of the arithmetic. A ReLU layer after the first runs over its active
  inputs only (about half the units of a trained layer are zero at a point; an inactive unit
  adds exactly nothing, for finite weights): the weight rows of the active units added four at
  a time, vectorized over the outputs, and its Jacobian the same way backwards over the active
  units' rows of the transposed weights. Other hidden layers run as dot products over the rows
  of the transposed weights (two rows per pass), the Jacobian backwards from all (two or three)
  outputs in one pass over each layer. A rollout keeps each step's activation slopes, so the
  derivatives of the accepted trajectory need only the backward half (the forward values are
  its next states).
- ``F = [f_x f_u]`` is sparse (the kinematics rows have a few entries): the backward pass
  forms ``F'V_xx F``, ``F'V_x`` and ``f_u'F`` over each row's nonzero columns only, and the
  symmetric ``V_xx`` update over its upper triangle.
- Summation orders differ from JAX's (rounding only; the MLP's dot products may also be
  reassociated): the tests hold the two to the same statuses and iterations, costs within
  1e-8 relative and controls within 1e-6.

The first call of a process loads the compiled kernel from Numba's on-disk cache (compiling it
once, some tens of seconds, when the cache is missing or stale).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from nnilqr import ilqr
from nnilqr.dynamics import MLPStep
from nnilqr.vehicles.tracking import FRENET_MIN_DENOMINATOR, PEDAL_SNAP, TrackingProblem

__all__ = ["FAMILIES", "Solver", "check_problem", "pack_model", "solve"]

FAMILIES = ("bicycle", "unicycle", "single-track")
"""Kinematics families the kernel knows (``problem._kinematics.family``)."""

_BICYCLE, _UNICYCLE, _SINGLE_TRACK = 0, 1, 2
_FAMILY_CODE = {"bicycle": _BICYCLE, "unicycle": _UNICYCLE, "single-track": _SINGLE_TRACK}
#: the learned model's state size ``n_m`` of each family (outputs of the MLP)
_MODEL_DIM = {"bicycle": 2, "unicycle": 2, "single-track": 3}
_ACTIVATION_CODE = {"relu": 0, "tanh": 1, "softplus": 2}
_RUNNING = -1
_NONFINITE = int(ilqr.Status.NONFINITE)
_INVALID = int(ilqr.Status.INVALID_INPUT)
_REGFAIL = int(ilqr.Status.REGULARIZATION_FAILED)
_CONVERGED = int(ilqr.Status.CONVERGED)
_LSFAIL = int(ilqr.Status.LINE_SEARCH_FAILED)
_MAXIT = int(ilqr.Status.MAX_ITERATIONS)
_FLOOR = float(FRENET_MIN_DENOMINATOR)
_PEDAL_SNAP = float(PEDAL_SNAP)
_NORMALIZER_FIELDS = ("in_mean", "in_std", "out_mean", "out_std", "delta_mask", "linear")

_jit = numba.njit(cache=True, error_model="numpy")
#: the MLP's dot products may be reassociated (vectorized) and fused: rounding-level changes,
#: no change to NaN / inf handling (no "nnan" / "ninf" flags)
_jit_dots = numba.njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract"})


# ----------------------------------------------------------------------------- scalar helpers


@_jit
def _maximum(a: float, b: float) -> float:
    """``jnp.maximum``: NaN-propagating."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@_jit
def _minimum(a: float, b: float) -> float:
    """``jnp.minimum``: NaN-propagating."""
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


@_jit
def _clip(x: float, lo: float, hi: float) -> float:
    """``jnp.clip(x, lo, hi) = minimum(hi, maximum(lo, x))``."""
    return _minimum(hi, _maximum(lo, x))


@_jit
def _clip_slope(x: float, lo: float, hi: float) -> float:
    """Derivative of :func:`_clip` in ``x`` as JAX takes it (half the slope at a tie)."""
    d1 = 1.0 if x > lo else (0.5 if x == lo else 0.0)
    y = _maximum(lo, x)
    d2 = 1.0 if y < hi else (0.5 if y == hi else 0.0)
    return d1 * d2


@_jit
def _up(x: float) -> float:
    """``tracking._up``: ``max(x, 0)``, its slope 1 at 0 (:func:`_up_slope`); NaN gives 0."""
    return x if x >= 0.0 else 0.0


@_jit
def _up_slope(x: float) -> float:
    return 1.0 if x >= 0.0 else 0.0


@_jit
def _down(x: float) -> float:
    """``tracking._down``: ``max(-x, 0)``, its slope 0 at 0."""
    return -x if x < 0.0 else 0.0


@_jit
def _net_pedal(u, pi, pf):
    """``(above, a)``: the throttle above idle and the net pedal of ``u [m]`` (``pi``, ``pf``
    as :func:`_gamma` takes them; ``tracking.Pedals._net``)."""
    above = u[pi[6]] - pf[4]
    return above, _up(above) / (pf[5] - pf[4]) - (u[pi[7]] - pf[6]) / (pf[7] - pf[6])


@_jit
def _floor_slope(z: float, floor: float) -> float:
    """Derivative of ``jnp.maximum(z, floor)`` in ``z``."""
    return 1.0 if z > floor else (0.5 if z == floor else 0.0)


@_jit
def _wrap(a: float) -> float:
    """``tracking.wrap_angle``: to (-pi, pi]."""
    return math.pi - np.mod(math.pi - a, 2.0 * math.pi)


@_jit
def _interp(x: float, xp: NDArray, fa: NDArray, fb: NDArray) -> tuple[float, float, float, float]:
    """``tracking._interp`` of two columns at ``x`` and the slopes: ``(fa, fb, dfa/dx, dfb/dx)``."""
    K = xp.shape[0]
    lo, hi = 0, K  # count of knots <= x (searchsorted side="right")
    while lo < hi:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    i = lo - 1
    if i < 0:
        i = 0
    if i > K - 2:
        i = K - 2
    x0, x1 = xp[i], xp[i + 1]
    raw = (x - x0) / (x1 - x0)
    w = _clip(raw, 0.0, 1.0)
    dw = _clip_slope(raw, 0.0, 1.0) / (x1 - x0)
    da, db = fa[i + 1] - fa[i], fb[i + 1] - fb[i]
    return fa[i] + w * da, fb[i] + w * db, da * dw, db * dw


@_jit
def _act(a: float, code: int) -> float:
    if code == 0:
        return a if not (a <= 0.0) else 0.0  # NaN propagates, as jax.nn.relu
    if code == 1:
        return math.tanh(a)
    return _maximum(a, 0.0) + math.log1p(math.exp(-abs(a)))  # logaddexp(a, 0)


@_jit
def _dact(a: float, code: int) -> float:
    if code == 0:
        return 1.0 if a > 0.0 else 0.0
    if code == 1:
        t = math.tanh(a)
        return 1.0 - t * t
    return 1.0 / (1.0 + math.exp(-a))


# ----------------------------------------------------------------------------- the MLP


@_jit_dots
def _dense(h, WT, woff, d_in, d_out, out):
    """``out[j] = sum_k h[k] WT[woff + j d_in + k]`` for ``j < d_out``: a layer as dot products
    over the rows of its transposed weights, two rows per pass over ``h``."""
    j = 0
    while j + 1 < d_out:
        r0 = WT[woff + j * d_in : woff + (j + 1) * d_in]
        r1 = WT[woff + (j + 1) * d_in : woff + (j + 2) * d_in]
        a0, a1 = 0.0, 0.0
        for k in range(d_in):
            a0 += h[k] * r0[k]
            a1 += h[k] * r1[k]
        out[j], out[j + 1] = a0, a1
        j += 2
    if j < d_out:
        r0 = WT[woff + j * d_in : woff + (j + 1) * d_in]
        a0 = 0.0
        for k in range(d_in):
            a0 += h[k] * r0[k]
        out[j] = a0


@_jit
def _active(D, off, d, idx) -> int:
    """The units ``i < d`` whose ``D[off + i]`` is nonzero, in order, into ``idx``; their count.
    (Branch-free: the index is written at every step and kept when the unit counts.)"""
    cnt = 0
    for i in range(d):
        idx[cnt] = i
        cnt += 1 if D[off + i] != 0.0 else 0
    return cnt


@_jit_dots
def _add_rows(R, off, width, idx, coef, cnt, out):
    """``out[:width] = sum_q coef[q] R[off + idx[q] width : off + (idx[q] + 1) width]`` for
    ``q < cnt``: rows of a row-major block added four at a time, vectorized along the row."""
    o = out[:width]
    for j in range(width):
        o[j] = 0.0
    q = 0
    while q + 3 < cnt:
        k0, k1, k2, k3 = idx[q], idx[q + 1], idx[q + 2], idx[q + 3]
        c0, c1, c2, c3 = coef[q], coef[q + 1], coef[q + 2], coef[q + 3]
        r0 = R[off + k0 * width : off + (k0 + 1) * width]
        r1 = R[off + k1 * width : off + (k1 + 1) * width]
        r2 = R[off + k2 * width : off + (k2 + 1) * width]
        r3 = R[off + k3 * width : off + (k3 + 1) * width]
        for j in range(width):
            o[j] += (c0 * r0[j] + c1 * r1[j]) + (c2 * r2[j] + c3 * r3[j])
        q += 4
    while q < cnt:
        k0 = idx[q]
        c0 = coef[q]
        r0 = R[off + k0 * width : off + (k0 + 1) * width]
        for j in range(width):
            o[j] += c0 * r0[j]
        q += 1


@_jit_dots
def _dense_active(h, W, woff, d_in, d_out, out, idx, coef):
    """``out[j] = sum_k h[k] W[woff + k d_out + j]`` for ``j < d_out`` over the nonzero ``h[k]``
    only (a ReLU layer's inactive units add exactly nothing to finite weights): the rows of
    ``W`` of the active inputs (:func:`_add_rows`); ``idx``, ``coef [d_in]`` scratch."""
    cnt = _active(h, 0, d_in, idx)
    for q in range(cnt):
        coef[q] = h[idx[q]]
    _add_rows(W, woff, d_out, idx, coef, cnt, out)


@_jit_dots
def _mlp(xm, u, mlp, act, z, ha, hb, Dt, y, idx, coef):
    """Next model state ``y [n_m] = dynamics.mlp_apply(xm [n_m], u [m])``; keeps each hidden
    unit's activation slope in ``Dt [sum of hidden sizes]`` (what :func:`_mlp_jacobian` needs);
    ``idx [h]`` (int) and ``coef [h]`` are scratch.

    ``mlp = (sizes [L+1], W (layers [in, out] row-major, flat), bias (flat), in_mean, in_std,
    out_mean, out_std, delta_mask, linT [n_m, n_m+m], WT (layers [out, in] row-major, flat))``,
    as :func:`pack_model` packs them. The first layer (few inputs) runs as row updates over
    ``W``; a ReLU layer after it as row updates over the rows of its active inputs
    (:func:`_dense_active`: about half the units of a trained ReLU layer are inactive at a
    point); other layers as dot products over ``WT``.
    """
    sizes, W, bias, in_mean, in_std, out_mean, out_std, dmask, linT, WT = mlp
    nm = xm.shape[0]
    nin = nm + u.shape[0]
    for c in range(nm):
        z[c] = (xm[c] - in_mean[c]) / in_std[c]
    for c in range(u.shape[0]):
        z[nm + c] = (u[c] - in_mean[nm + c]) / in_std[nm + c]
    nl = sizes.shape[0] - 1
    h, hn = ha, hb
    d_out = sizes[1]
    for j in range(d_out):
        hn[j] = 0.0
    for k in range(nin):
        zk = z[k]
        # a slice, so that the index is a plain range variable: no negative-index
        # wraparound test in the loop, which would keep LLVM from vectorizing it
        Wk = W[k * d_out : (k + 1) * d_out]
        for j in range(d_out):
            hn[j] += zk * Wk[j]
    woff, boff, doff = 0, 0, 0
    d_in = nin
    for layer in range(nl - 1):  # hidden layers: a = h W + b, h = act(a)
        d_out = sizes[layer + 1]
        if layer > 0 and act == 0:
            _dense_active(h, W, woff, d_in, d_out, hn, idx, coef)
        elif layer > 0:
            _dense(h, WT, woff, d_in, d_out, hn)
        if act == 0:  # relu, as a select (no branch per unit): the loop vectorizes
            for j in range(d_out):
                a = hn[j] + bias[boff + j]
                hn[j] = a if not (a <= 0.0) else 0.0  # NaN propagates, as jax.nn.relu
                Dt[doff + j] = 1.0 if a > 0.0 else 0.0
        else:
            for j in range(d_out):
                a = hn[j] + bias[boff + j]
                hn[j] = _act(a, act)
                Dt[doff + j] = _dact(a, act)
        woff += d_in * d_out
        boff += d_out
        doff += d_out
        d_in = d_out
        h, hn = hn, h
    _dense(h, WT, woff, d_in, nm, hn)  # output layer, linear skip, de-normalization, delta mask
    for j in range(nm):
        skip = 0.0
        for c in range(nin):
            skip += z[c] * linT[j, c]
        y[j] = dmask[j] * xm[j] + ((hn[j] + bias[boff + j] + skip) * out_std[j] + out_mean[j])


@_jit_dots
def _back_active(WT, wo, d_prev, D, doff, g, p, idx, cnt, coef):
    """``p[k] = sum_i W_l[k, i] D[doff + i] g[i]`` for ``k < d_prev`` over the ``cnt`` units
    ``i = idx[:cnt]`` whose slope is nonzero (:func:`_active`), ``W_l`` the layer whose
    transpose starts at ``WT[wo]``: the rows of ``WT`` of the active units
    (:func:`_add_rows`); ``coef [cnt]`` scratch."""
    for q in range(cnt):
        i = idx[q]
        coef[q] = g[i] * D[doff + i]
    _add_rows(WT, wo, d_prev, idx, coef, cnt, p)


@_jit_dots
def _mlp_jacobian(Dt, mlp, act, gb, Jm, idx, coef):
    """``Jm = d y / d (xm, u) [n_m, n_m+m]`` of :func:`_mlp` at the point whose activation
    slopes ``Dt`` it kept: ``dynamics._mlp_value_and_jacobian``'s product of layer Jacobians,
    taken from the outputs (two, or three: :func:`_mlp_jacobian3`) backwards together (one pass
    over each layer's weights; through a ReLU layer after the first, over its active units only:
    :func:`_back_active`). ``gb [2 n_m, h]``, ``idx [h]`` (int) and ``coef [h]`` are scratch."""
    sizes, W, _bias, _in_mean, in_std, _out_mean, out_std, dmask, linT, WT = mlp
    nl = sizes.shape[0] - 1
    if sizes[nl] == 3:
        _mlp_jacobian3(Dt, mlp, act, gb, Jm, idx, coef)
        return
    nin = sizes[0]
    wo, do_ = 0, 0
    for layer in range(nl - 1):
        wo += sizes[layer] * sizes[layer + 1]
        do_ += sizes[layer + 1]
    di = sizes[nl - 1]
    g0, g1, p0, p1 = gb[0], gb[1], gb[2], gb[3]
    for i in range(di):  # the output layer's columns (rows of its WT)
        g0[i] = WT[wo + i]
        g1[i] = WT[wo + di + i]
    for layer in range(nl - 2, -1, -1):  # g <- (W_l (g * D_l)), back to the inputs
        do_ -= di
        d_prev = sizes[layer]
        wo -= d_prev * di
        if layer > 0 and act == 0:
            cnt = _active(Dt, do_, di, idx)
            _back_active(WT, wo, d_prev, Dt, do_, g0, p0, idx, cnt, coef)
            _back_active(WT, wo, d_prev, Dt, do_, g1, p1, idx, cnt, coef)
            g0, p0 = p0, g0
            g1, p1 = p1, g1
            di = d_prev
            continue
        for i in range(di):
            d = Dt[do_ + i]
            g0[i] *= d
            g1[i] *= d
        for k in range(d_prev):
            Wk = W[wo + k * di : wo + (k + 1) * di]
            a0, a1 = 0.0, 0.0
            for i in range(di):
                a0 += Wk[i] * g0[i]
                a1 += Wk[i] * g1[i]
            p0[k], p1[k] = a0, a1
        g0, p0 = p0, g0
        g1, p1 = p1, g1
        di = d_prev
    for c in range(nin):
        Jm[0, c] = out_std[0] * (g0[c] * (1.0 / in_std[c]) + linT[0, c] / in_std[c])
        Jm[1, c] = out_std[1] * (g1[c] * (1.0 / in_std[c]) + linT[1, c] / in_std[c])
    Jm[0, 0] += dmask[0]
    Jm[1, 1] += dmask[1]


@_jit_dots
def _mlp_jacobian3(Dt, mlp, act, gb, Jm, idx, coef):
    """:func:`_mlp_jacobian` of a three-output MLP (``Jm [3, 3+m]``, ``gb [6, h]``): the three
    outputs backwards together."""
    sizes, W, _bias, _in_mean, in_std, _out_mean, out_std, dmask, linT, WT = mlp
    nl = sizes.shape[0] - 1
    nin = sizes[0]
    wo, do_ = 0, 0
    for layer in range(nl - 1):
        wo += sizes[layer] * sizes[layer + 1]
        do_ += sizes[layer + 1]
    di = sizes[nl - 1]
    g0, g1, g2, p0, p1, p2 = gb[0], gb[1], gb[2], gb[3], gb[4], gb[5]
    for i in range(di):  # the output layer's columns (rows of its WT)
        g0[i] = WT[wo + i]
        g1[i] = WT[wo + di + i]
        g2[i] = WT[wo + 2 * di + i]
    for layer in range(nl - 2, -1, -1):  # g <- (W_l (g * D_l)), back to the inputs
        do_ -= di
        d_prev = sizes[layer]
        wo -= d_prev * di
        if layer > 0 and act == 0:
            cnt = _active(Dt, do_, di, idx)
            _back_active(WT, wo, d_prev, Dt, do_, g0, p0, idx, cnt, coef)
            _back_active(WT, wo, d_prev, Dt, do_, g1, p1, idx, cnt, coef)
            _back_active(WT, wo, d_prev, Dt, do_, g2, p2, idx, cnt, coef)
            g0, p0 = p0, g0
            g1, p1 = p1, g1
            g2, p2 = p2, g2
            di = d_prev
            continue
        for i in range(di):
            d = Dt[do_ + i]
            g0[i] *= d
            g1[i] *= d
            g2[i] *= d
        for k in range(d_prev):
            Wk = W[wo + k * di : wo + (k + 1) * di]
            a0, a1, a2 = 0.0, 0.0, 0.0
            for i in range(di):
                a0 += Wk[i] * g0[i]
                a1 += Wk[i] * g1[i]
                a2 += Wk[i] * g2[i]
            p0[k], p1[k], p2[k] = a0, a1, a2
        g0, p0 = p0, g0
        g1, p1 = p1, g1
        g2, p2 = p2, g2
        di = d_prev
    for c in range(nin):
        Jm[0, c] = out_std[0] * (g0[c] * (1.0 / in_std[c]) + linT[0, c] / in_std[c])
        Jm[1, c] = out_std[1] * (g1[c] * (1.0 / in_std[c]) + linT[1, c] / in_std[c])
        Jm[2, c] = out_std[2] * (g2[c] * (1.0 / in_std[c]) + linT[2, c] / in_std[c])
    for j in range(3):
        Jm[j, j] += dmask[j]


# ----------------------------------------------------------------------------- gamma


@_jit
def _gamma(x, u, xn, F, jac, pi, pf, ref, mlp, act, mw, Dt):
    """``xn = gamma(x [n], u [m])`` (vehicles/tracking.py), the MLP's activation slopes kept in
    ``Dt``; or (``jac``) ``F = [f_x f_u] [n, n+m]`` at a point already stepped, ``xn`` then
    being its next state ``gamma(x, u)`` (read, not written) and ``Dt`` its slopes.
    ``pi = (family, frenet, smooth, i_u, activation, pedals, throttle, brake)``, ``pf = (dt,
    L, max_steer, lever, idle, throttle_max, brake_min, brake_max, overlap_weight,
    brake_start)``: with ``pedals`` the model sees ``tracking.Pedals.command(u)``, its control
    columns chained through it."""
    z, ha, hb, gb, y, Jm, xm, G, uq = mw[:9]
    idx, coef = mw[11], mw[12]
    n, m = x.shape[0], u.shape[0]
    nz = n + m
    family, frenet, smooth = pi[0], pi[1], pi[2]
    dt, L, ms, b = pf[0], pf[1], pf[2], pf[3]
    pedals = pi[5] != 0
    it, ib = pi[6], pi[7]
    for c in range(m):
        uq[c] = u[c]
    if pedals:  # the net pedal a: throttle above idle minus brake, as fractions of their spans
        span_t, span_b, span_o = pf[5] - pf[4], pf[7] - pf[6], pf[7] - pf[9]
        above, a = _net_pedal(u, pi, pf)
        if abs(a) < _PEDAL_SNAP:  # both released near the switch (tracking.Pedals.command)
            a = 0.0
        uq[it] = pf[4] + _up(a) * span_t
        # braking from brake_start on (past the dead band), as tracking.Pedals.command
        uq[ib] = pf[9] + _down(a) * span_o if a < 0.0 else pf[6]
    nm = xm.shape[0]  # the model's states: x[6 : 6 + nm]
    nv = 2 if family == _UNICYCLE else 3
    i_s = 6 + nv
    i_u = i_s + (1 if frenet else 0)
    d, th, ve, dd, dth = x[0], x[1], x[2], x[3], x[4]
    v = x[6]
    if jac:
        v_n, s2 = xn[6], xn[7]
        s3 = xn[8] if nm == 3 else 0.0
        _mlp_jacobian(Dt, mlp, act, gb, Jm, idx, coef)
    else:
        for j in range(nm):
            xm[j] = x[6 + j]
        _mlp(xm, uq, mlp, act, z, ha, hb, Dt, y, idx, coef)
        v_n, s2 = y[0], y[1]
        s3 = y[2] if nm == 3 else 0.0
    # rows of G: 0 v_n, 1 second model output, 2 yaw, 3 yaw_n, 4 phi_n, 5 accel, 6..11
    # scratch, 12 side (the tracked point's lateral velocity), 13 side_n, 14 third model output
    if jac:
        for r in range(G.shape[0]):
            for c in range(nz):
                G[r, c] = 0.0
        for j in range(nm):
            row = 14 if j == 2 else j
            for c in range(nm):
                G[row, 6 + c] = Jm[j, c]
            for c in range(m):
                G[row, n + c] = Jm[j, nm + c]
            if pedals:  # d model / d (throttle, brake) through Pedals.command (one-sided)
                pos = _up_slope(a)
                neg = 1.0 if a < 0.0 else 0.0  # jnp.where: the branch taken
                ha_ = _up_slope(above)
                jt, jb = Jm[j, nm + it], Jm[j, nm + ib]
                da_t, da_b = ha_ / span_t, -1.0 / span_b  # d a / d throttle, d a / d brake
                g_a = jt * pos * span_t - jb * neg * span_o  # d model / d a
                G[row, n + it] = g_a * da_t
                G[row, n + ib] = g_a * da_b
    if family == _BICYCLE:
        pd, phi = x[7], x[8]
        raw = phi + pd * dt
        phi_n = _clip(raw, -ms, ms)
        tphi = math.tan(phi)
        tphin = math.tan(phi_n)
        yaw = v * tphi / L
        yaw_n = v_n * tphin / L
        if jac:
            cg = _clip_slope(raw, -ms, ms)
            G[4, 8] = cg
            G[4, 7] = cg * dt
            G[2, 6] = tphi / L
            G[2, 8] = v * (1.0 + tphi * tphi) / L
            a1, a2 = tphin / L, v_n * (1.0 + tphin * tphin) / L
            for c in range(nz):
                G[3, c] = a1 * G[0, c] + a2 * G[4, c]
    elif family == _UNICYCLE:
        phi_n = 0.0
        yaw = x[7]
        yaw_n = s2
        if jac:
            G[2, 7] = 1.0
            for c in range(nz):
                G[3, c] = G[1, c]
    else:  # single track: (v, vy, w) from the model
        phi_n = 0.0
        yaw = x[8]
        yaw_n = s3
        if jac:
            G[2, 8] = 1.0
            for c in range(nz):
                G[3, c] = G[14, c]
    # the tracked point's lateral velocity: b yaw, plus the body's vy (single track)
    if family == _SINGLE_TRACK:
        side = x[7] + b * yaw
        side_n = s2 + b * yaw_n
    else:
        side = b * yaw
        side_n = b * yaw_n
    if jac:
        for c in range(nz):
            G[12, c] = b * G[2, c]
            G[13, c] = b * G[3, c]
        if family == _SINGLE_TRACK:
            G[12, 7] += 1.0
            for c in range(nz):
                G[13, c] += G[1, c]
    accel = (v_n - v) / dt
    d_n = d + dd * dt
    th_n = _wrap(th + dth * dt)
    sn, cn = math.sin(th_n), math.cos(th_n)
    dd_n = v_n * sn + side_n * cn
    if jac:
        for r in range(n):
            for c in range(nz):
                F[r, c] = 0.0
        for c in range(nz):
            G[5, c] = G[0, c] / dt
        G[5, 6] -= 1.0 / dt
        F[0, 0] = 1.0
        F[0, 3] = dt
        F[1, 1] = 1.0
        F[1, 4] = dt
        for c in range(nz):
            F[3, c] = sn * G[0, c] + v_n * cn * F[1, c] + cn * G[13, c] - side_n * sn * F[1, c]
    if not jac:
        xn[0], xn[1], xn[3] = d_n, th_n, dd_n
    if frenet:
        s = x[i_s]
        kap, vr, dk, dvr_ds = _interp(s, ref[0], ref[1], ref[2])
        st, ct = math.sin(th), math.cos(th)
        along = v * ct - side * st
        zz = 1.0 - kap * d
        den = _maximum(zz, _FLOOR)
        s_n = s + along / den * dt
        kap_n, vr_n, dk_n, dvr_n = _interp(s_n, ref[0], ref[1], ref[2])
        dvr = vr_n - vr
        ve_n = ve + (v_n - v) - dvr
        dve_n = accel - dvr / dt
        along_n = v_n * cn - side_n * sn
        den_n = _maximum(1.0 - kap_n * d_n, _FLOOR)
        sdot_n = along_n / den_n
        dth_n = yaw_n - kap_n * sdot_n
        if jac:
            # G rows 6 along, 7 den, 8 s_n (then F), 9 along_n, 10 den_n, 11 sdot_n
            cd = _floor_slope(zz, _FLOOR)
            for c in range(nz):
                G[6, c] = -st * G[12, c]
            G[6, 6] += ct
            G[6, 1] += -v * st - side * ct
            G[7, i_s] = cd * (-(dk * d))
            G[7, 0] = cd * (-kap)
            for c in range(nz):
                F[i_s, c] = dt * (G[6, c] / den - along / (den * den) * G[7, c])
            F[i_s, i_s] += 1.0
            cdn = _floor_slope(1.0 - kap_n * d_n, _FLOOR)
            for c in range(nz):
                gk = dk_n * F[i_s, c]
                gdvr = dvr_n * F[i_s, c]
                if c == i_s:
                    gdvr -= dvr_ds
                F[2, c] = G[0, c] - gdvr
                F[5, c] = G[5, c] - gdvr / dt
                G[9, c] = cn * G[0, c] - v_n * sn * F[1, c] - sn * G[13, c] - side_n * cn * F[1, c]
                G[10, c] = cdn * (-(d_n * gk + kap_n * F[0, c]))
                G[11, c] = G[9, c] / den_n - along_n / (den_n * den_n) * G[10, c]
                F[4, c] = G[3, c] - sdot_n * gk - kap_n * G[11, c]
            F[2, 2] += 1.0
            F[2, 6] -= 1.0
        if not jac:
            xn[i_s] = s_n
    else:
        ve_n = ve + accel * dt
        dve_n = accel
        dth_n = yaw_n
        if jac:
            for c in range(nz):
                F[2, c] = dt * G[5, c]
                F[5, c] = G[5, c]
                F[4, c] = G[3, c]
            F[2, 2] += 1.0
    if not jac:
        xn[2], xn[4], xn[5] = ve_n, dth_n, dve_n
        xn[6], xn[7] = v_n, s2
        if family == _BICYCLE:
            xn[8] = phi_n
        elif family == _SINGLE_TRACK:
            xn[8] = s3
    if jac:
        for c in range(nz):
            F[6, c] = G[0, c]
            F[7, c] = G[1, c]
            if family == _BICYCLE:
                F[8, c] = G[4, c]
            elif family == _SINGLE_TRACK:
                F[8, c] = G[14, c]
    if smooth:
        for j in range(m):
            if jac:
                F[i_u + j, n + j] = 1.0
            else:
                xn[i_u + j] = u[j]


# ----------------------------------------------------------------------------- the cost


@_jit
def _overlap_residual(u, pi, pf, a):
    """``u - project(u)`` on (throttle, brake) for the net pedal ``a`` of ``u [m]``."""
    span_t, span_b = pf[5] - pf[4], pf[7] - pf[6]
    rp = u[pi[6]] - (pf[4] + _up(a) * span_t)
    rb = u[pi[7]] - (pf[6] + _down(a) * span_b)
    return rp, rb


@_jit
def _overlap_cost(u, pi, pf):
    """``tracking.Pedals.overlap_cost(u)`` (``pf[8]`` its weight), the value only."""
    a = _net_pedal(u, pi, pf)[1]
    rp, rb = _overlap_residual(u, pi, pf, a)
    return pf[8] * (rp * rp + rb * rb)


@_jit
def _overlap(u, pi, pf, g, H):
    """:func:`_overlap_cost` with its gradient over (throttle, brake) into ``g [2]`` and its
    Hessian into ``H [2, 2]`` (exact: the projection is piecewise linear; one-sided slopes at
    its kinks, as in JAX)."""
    span_t, span_b, c = pf[5] - pf[4], pf[7] - pf[6], pf[8]
    above, a = _net_pedal(u, pi, pf)
    rp, rb = _overlap_residual(u, pi, pf, a)
    pos, neg = _up_slope(a), (1.0 if a < 0.0 else 0.0)
    da_t, da_b = _up_slope(above) / span_t, -1.0 / span_b
    # J = I - d project / d (throttle, brake)
    j00, j01 = 1.0 - pos * span_t * da_t, -pos * span_t * da_b
    j10, j11 = neg * span_b * da_t, 1.0 + neg * span_b * da_b
    g[0] = 2.0 * c * (j00 * rp + j10 * rb)
    g[1] = 2.0 * c * (j01 * rp + j11 * rb)
    H[0, 0] = 2.0 * c * (j00 * j00 + j10 * j10)
    H[0, 1] = 2.0 * c * (j00 * j01 + j10 * j11)
    H[1, 0] = H[0, 1]
    H[1, 1] = 2.0 * c * (j01 * j01 + j11 * j11)
    return c * (rp * rp + rb * rb)


@_jit
def _cost(x, u, w, smooth, i_u, pi, pf):
    """``e'Ae + u'Bu [+ du'B_rate du] [+ pedal overlap]``; ``w = (q, q_terminal, r, r_rate)``."""
    q, r, rr = w[0], w[2], w[3]
    c = 0.0
    for i in range(6):
        e = _wrap(x[i]) if i == 1 else x[i]
        c += q[i] * e * e
    cu = 0.0
    for j in range(u.shape[0]):
        cu += r[j] * u[j] * u[j]
    c = c + cu
    if smooth:
        cr = 0.0
        for j in range(u.shape[0]):
            du = u[j] - x[i_u + j]
            cr += rr[j] * du * du
        c = c + cr
    if pi[5] != 0:
        c = c + _overlap_cost(u, pi, pf)
    return c


@_jit
def _terminal(x, w):
    qT = w[1]
    c = 0.0
    for i in range(6):
        e = _wrap(x[i]) if i == 1 else x[i]
        c += qT[i] * e * e
    return c


# ----------------------------------------------------------------------------- passes


@_jit
def _all_finite(a) -> bool:
    for v in a.flat:
        if not np.isfinite(v):
            return False
    return True


@_jit
def _simulate(x0, U, X, pi, pf, ref, w, mlp, act, mw, Fdummy, Dx):
    """Open-loop rollout of ``U [N, m]`` into ``X [N+1, n]`` (the MLP's slopes into
    ``Dx [N, h]``); returns the cost."""
    N = U.shape[0]
    smooth, i_u = pi[2], pi[3]
    X[0, :] = x0
    J = 0.0
    for t in range(N):
        J += _cost(X[t], U[t], w, smooth, i_u, pi, pf)
        _gamma(X[t], U[t], X[t + 1], Fdummy, False, pi, pf, ref, mlp, act, mw, Dx[t])
    return J + _terminal(X[N], w)


@_jit
def _rollout(x0, X, U, k, K, alpha, lo, hi, Xn, Un, pi, pf, ref, w, mlp, act, mw, dx, Fd, Dn):
    """``u_t = clip(U_t + alpha k_t + K_t (x_t - X_t))`` into ``Xn``, ``Un`` (the MLP's slopes
    into ``Dn [N, h]``); returns the cost."""
    N, m = U.shape
    n = x0.shape[0]
    smooth, i_u = pi[2], pi[3]
    Xn[0, :] = x0
    J = 0.0
    for t in range(N):
        for i in range(n):
            dx[i] = Xn[t, i] - X[t, i]
        for j in range(m):
            fb = 0.0
            for i in range(n):
                fb += K[t, j, i] * dx[i]
            Un[t, j] = _clip(U[t, j] + alpha * k[t, j] + fb, lo[t, j], hi[t, j])
        J += _cost(Xn[t], Un[t], w, smooth, i_u, pi, pf)
        _gamma(Xn[t], Un[t], Xn[t + 1], Fd, False, pi, pf, ref, mlp, act, mw, Dn[t])
    return J + _terminal(Xn[N], w)


@_jit
def _masked_inverse(H, free, Hm, inv):
    """``ilqr._masked_inverse``: inverse of ``H`` on the free block (identity elsewhere) into
    ``inv``; returns whether that block is positive definite (NaN entries when not)."""
    m = H.shape[0]
    for i in range(m):
        for j in range(m):
            if free[i] and free[j]:
                Hm[i, j] = H[i, j]
            else:
                Hm[i, j] = 1.0 if i == j else 0.0
    if m <= 3:
        if m == 1:
            det = Hm[0, 0]
            ok = det > 0
            inv[0, 0] = 1.0
        elif m == 2:
            a, b, d = Hm[0, 0], Hm[0, 1], Hm[1, 1]
            det = a * d - b * b
            ok = (a > 0) and (det > 0)
            inv[0, 0], inv[0, 1], inv[1, 0], inv[1, 1] = d, -b, -b, a
        else:
            a, b, c = Hm[0, 0], Hm[0, 1], Hm[0, 2]
            e, f, i9 = Hm[1, 1], Hm[1, 2], Hm[2, 2]
            A, B, C = e * i9 - f * f, c * f - b * i9, b * f - c * e
            E, Fc, I3 = a * i9 - c * c, b * c - a * f, a * e - b * b
            det = a * A + b * B + c * C
            ok = (a > 0) and (I3 > 0) and (det > 0)
            inv[0, 0], inv[0, 1], inv[0, 2] = A, B, C
            inv[1, 0], inv[1, 1], inv[1, 2] = B, E, Fc
            inv[2, 0], inv[2, 1], inv[2, 2] = C, Fc, I3
        s = (1.0 / det) if ok else math.nan
        for i in range(m):
            for j in range(m):
                inv[i, j] = inv[i, j] * s
        return ok
    # m > 3: Cholesky, then the inverse column by column (NaN when not positive definite)
    Lc = np.zeros((m, m))
    ok = True
    for j in range(m):
        dsum = Hm[j, j]
        for k in range(j):
            dsum -= Lc[j, k] * Lc[j, k]
        if not dsum > 0:
            ok = False
        Lc[j, j] = math.sqrt(dsum) if dsum > 0 else math.nan
        for i in range(j + 1, m):
            off = Hm[i, j]
            for k in range(j):
                off -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = off / Lc[j, j]
    yv = np.zeros(m)
    for col in range(m):
        for i in range(m):
            acc = 1.0 if i == col else 0.0
            for k in range(i):
                acc -= Lc[i, k] * yv[k]
            yv[i] = acc / Lc[i, i]
        for i in range(m - 1, -1, -1):
            acc = yv[i]
            for k in range(i + 1, m):
                acc -= Lc[k, i] * inv[k, col]
            inv[i, col] = acc / Lc[i, i]
    return ok


@_jit
def _box_qp(H0, g, lo, hi, x0, max_it, tol, x, free, inv, H, Hm, grad, dx, xs, xn):
    """``ilqr.box_qp`` (projected Newton, projected Armijo search over 20 halvings) into ``x``,
    ``free``, ``inv``; returns ``ok``."""
    m = g.shape[0]
    for i in range(m):
        for j in range(m):
            H[i, j] = 0.5 * (H0[i, j] + H0[j, i])
    scale = 0.0
    for i in range(m):
        x[i] = _clip(x0[i], lo[i], hi[i])
        scale = _maximum(scale, abs(g[i]))
    scale = 1.0 + scale
    ok = True
    it = 0
    stop = False
    while it < max_it and not stop:
        # gradient, free set, optimality at x
        gmax = 0.0
        for i in range(m):
            acc = g[i]
            for j in range(m):
                acc += H[i, j] * x[j]
            grad[i] = acc
        for i in range(m):
            clamped = (x[i] <= lo[i] and grad[i] > 0) or (x[i] >= hi[i] and grad[i] < 0)
            free[i] = not clamped
            if free[i]:
                gmax = _maximum(gmax, abs(grad[i]))
        small = gmax <= tol * scale
        ok_l = _masked_inverse(H, free, Hm, inv)
        moved = False
        small_n = False
        if ok_l and not small:
            for i in range(m):
                if free[i]:
                    acc = 0.0
                    for j in range(m):
                        if free[j]:
                            acc += inv[i, j] * grad[j]
                    dx[i] = -acc
                else:
                    dx[i] = 0.0
            f0 = 0.0
            for i in range(m):
                hx = 0.0
                for j in range(m):
                    hx += H[i, j] * x[j]
                f0 += g[i] * x[i] + 0.5 * x[i] * hx
            step = 1.0
            accepted = False
            for _ in range(20):
                qs = 0.0
                lin = 0.0
                for i in range(m):
                    xs[i] = _clip(x[i] + step * dx[i], lo[i], hi[i])
                for i in range(m):
                    hx = 0.0
                    for j in range(m):
                        hx += H[i, j] * xs[j]
                    qs += xs[i] * g[i] + 0.5 * xs[i] * hx
                    lin += (xs[i] - x[i]) * grad[i]
                if qs <= f0 + 1e-4 * lin:
                    accepted = True
                    break
                step *= 0.5
            if accepted:
                moved = True
                gmax = 0.0
                for i in range(m):
                    xn[i] = xs[i]
                for i in range(m):
                    acc = g[i]
                    for j in range(m):
                        acc += H[i, j] * xn[j]
                    clamped = (xn[i] <= lo[i] and acc > 0) or (xn[i] >= hi[i] and acc < 0)
                    if not clamped:
                        gmax = _maximum(gmax, abs(acc))
                small_n = gmax <= tol * scale
                for i in range(m):
                    x[i] = xn[i]
        stop = (not moved) or small_n
        ok = ok and (ok_l or small)
        it += 1
    for i in range(m):
        acc = g[i]
        for j in range(m):
            acc += H[i, j] * x[j]
        clamped = (x[i] <= lo[i] and acc > 0) or (x[i] >= hi[i] and acc < 0)
        free[i] = not clamped
    ok_f = _masked_inverse(H, free, Hm, inv)
    return ok and ok_f


@_jit
def _derivatives(X, U, F, lq, pi, pf, ref, w, mlp, act, mw, Dx):
    """``F [N, n, n+m]`` and the cost gradients ``lq [N, n+m]`` at ``(X, U)``, a trajectory of
    the dynamics whose MLP slopes ``Dx [N, h]`` its rollout kept; finite?"""
    N, m = U.shape
    n = X.shape[1]
    smooth, i_u = pi[2], pi[3]
    q, r, rr = w[0], w[2], w[3]
    ok = True
    for t in range(N):
        _gamma(X[t], U[t], X[t + 1], F[t], True, pi, pf, ref, mlp, act, mw, Dx[t])
        for c in range(n + m):
            lq[t, c] = 0.0
        for i in range(6):
            e = _wrap(X[t, i]) if i == 1 else X[t, i]
            lq[t, i] = 2.0 * q[i] * e
        for j in range(m):
            lq[t, n + j] = 2.0 * r[j] * U[t, j]
            if smooth:
                du = U[t, j] - X[t, i_u + j]
                lq[t, n + j] += 2.0 * rr[j] * du
                lq[t, i_u + j] = -2.0 * rr[j] * du
        if pi[5] != 0:  # the pedal overlap's gradient
            og = mw[9]
            _overlap(U[t], pi, pf, og, mw[10])
            lq[t, n + pi[6]] += og[0]
            lq[t, n + pi[7]] += og[1]
        if ok and not (_all_finite(F[t]) and _all_finite(lq[t])):
            ok = False
    return ok


@_jit
def _backward(F, lq, xN, U, lo, hi, k0, mu, box, qp_it, qp_tol, w, pi, pf, kn, Kn, gu, dv, ws):
    """``ilqr.backward_pass`` into ``kn [N, m]``, ``Kn [N, m, n]``, ``gu [N, m]``,
    ``dv = (dV1, dV2)``; returns ``ok``."""
    N, n, nz = F.shape
    m = nz - n
    smooth, i_u = pi[2], pi[3]
    qT, r, rr = w[1], w[2], w[3]
    (Vxx, Vx, lam, A, Q, qv, lamF, Mu, Quu, Qux, Kt, kt, M1, free, inv, H, Hm, qu, gw, dxw,
     xsw, xnw, du_lo, du_hi, kinit, cols, ncol, quk_w, og, oH) = ws  # fmt: skip
    # terminal: V_xx = 2 diag(q_T) on the errors, V_x = lambda = its gradient
    for i in range(n):
        for j in range(n):
            Vxx[i, j] = 0.0
        Vx[i] = 0.0
    for i in range(6):
        e = _wrap(xN[i]) if i == 1 else xN[i]
        Vxx[i, i] = 2.0 * qT[i]
        Vx[i] = 2.0 * qT[i] * e
    for i in range(n):
        lam[i] = Vx[i]
    ok = True
    dv1, dv2 = 0.0, 0.0
    for t in range(N - 1, -1, -1):
        Ft = F[t]
        # F is sparse (the kinematics rows have few entries): each row's nonzero columns, and
        # the products over them only (skipping exact zeros of a finite F changes no sum)
        for k in range(n):
            cnt = 0
            Fk = Ft[k]
            for c in range(nz):
                if Fk[c] != 0.0:
                    cols[k, cnt] = c
                    cnt += 1
            ncol[k] = cnt
        for i in range(n):  # A = V_xx F [n, nz]
            Ai = A[i]
            Vi = Vxx[i]
            for c in range(nz):
                Ai[c] = 0.0
            for k in range(n):
                v = Vi[k]
                Fk = Ft[k]
                ck = cols[k]
                for idx in range(ncol[k]):
                    c = ck[idx]
                    Ai[c] += v * Fk[c]
        for a in range(nz):  # Q = F'V_xx F, q = l + F'V_x, F'lambda
            Qa = Q[a]
            for c in range(nz):
                Qa[c] = 0.0
            qv[a] = lq[t, a]
            lamF[a] = 0.0
        # F'V_xx F is symmetric (V_xx is): its upper triangle, mirrored
        for k in range(n):
            Fk = Ft[k]
            Ak = A[k]
            vk, lk = Vx[k], lam[k]
            ck = cols[k]
            for idx in range(ncol[k]):
                a = ck[idx]
                f = Fk[a]
                Qa = Q[a]
                for c in range(a, nz):
                    Qa[c] += f * Ak[c]
                qv[a] += f * vk
                lamF[a] += f * lk
        for a in range(nz):
            for c in range(a):
                Q[a, c] = Q[c, a]
        for i in range(6):  # the cost's Hessian: 2 diag(q) on the errors, 2 diag(r) on u
            Q[i, i] += 2.0 * w[0][i]
        for j in range(m):
            Q[n + j, n + j] += 2.0 * r[j]
            if smooth:
                Q[n + j, n + j] += 2.0 * rr[j]
                Q[i_u + j, i_u + j] += 2.0 * rr[j]
                Q[n + j, i_u + j] += -2.0 * rr[j]
                Q[i_u + j, n + j] += -2.0 * rr[j]
        if pi[5] != 0:  # the pedal overlap's Hessian
            _overlap(U[t], pi, pf, og, oH)
            it, ib = n + pi[6], n + pi[7]
            Q[it, it] += oH[0, 0]
            Q[it, ib] += oH[0, 1]
            Q[ib, it] += oH[1, 0]
            Q[ib, ib] += oH[1, 1]
        for j in range(m):  # Mu = f_u' F (zero without regularization: it is scaled by mu)
            Mj = Mu[j]
            for c in range(nz):
                Mj[c] = 0.0
            if mu == 0.0:
                continue
            for k in range(n):
                Fk = Ft[k]
                f = Fk[n + j]
                if f != 0.0:
                    ck = cols[k]
                    for idx in range(ncol[k]):
                        c = ck[idx]
                        Mj[c] += f * Fk[c]
        for i in range(m):
            for j in range(m):
                Quu[i, j] = 0.5 * ((Q[n + i, n + j] + mu * Mu[i, n + j])
                                   + (Q[n + j, n + i] + mu * Mu[j, n + i]))  # fmt: skip
            for c in range(n):
                Qux[i, c] = Q[n + i, c] + mu * Mu[i, c]
            du_lo[i] = lo[t, i] - U[t, i]
            du_hi[i] = hi[t, i] - U[t, i]
            kinit[i] = k0[t, i]
            qu[i] = qv[n + i]  # Q_u
        if box:
            ok_t = _box_qp(Quu, qu, du_lo, du_hi, kinit, qp_it, qp_tol, kt, free, inv, H, Hm,
                           gw, dxw, xsw, xnw)  # fmt: skip
            for i in range(m):
                for c in range(n):
                    if free[i]:
                        acc = 0.0
                        for j in range(m):
                            if free[j]:
                                acc += inv[i, j] * Qux[j, c]
                        Kt[i, c] = -acc
                    else:
                        Kt[i, c] = 0.0
        else:
            for i in range(m):
                free[i] = True
            ok_t = _masked_inverse(Quu, free, Hm, inv)
            for i in range(m):
                acc = 0.0
                for j in range(m):
                    acc += inv[i, j] * qv[n + j]
                kt[i] = -acc
                for c in range(n):
                    acc = 0.0
                    for j in range(m):
                        acc += inv[i, j] * Qux[j, c]
                    Kt[i, c] = -acc
        ok = ok and ok_t
        # value update with the unregularized blocks
        for i in range(m):  # M1 = Q_ux + Q_uu K [m, n]
            for c in range(n):
                acc = Q[n + i, c]
                for j in range(m):
                    acc += Q[n + i, n + j] * Kt[j, c]
                M1[i, c] = acc
        # V_xx = Q_xx + Q_xu K + K'(Q_ux + Q_uu K): symmetric, so the upper triangle, mirrored
        for a in range(n):
            Va = Vxx[a]
            Qa = Q[a]
            for c in range(a, n):
                Va[c] = Qa[c]
            for j in range(m):
                qja, kja = Q[n + j, a], Kt[j, a]
                Kj, Mj = Kt[j], M1[j]
                for c in range(a, n):
                    Va[c] += qja * Kj[c] + kja * Mj[c]
        for a in range(n):
            for c in range(a):
                Vxx[a, c] = Vxx[c, a]
        quk = 0.0
        kqk = 0.0
        kmk = 0.0
        for i in range(m):
            quk += kt[i] * qv[n + i]
            acc = 0.0
            acc2 = 0.0
            for j in range(m):
                acc += Q[n + i, n + j] * kt[j]
                acc2 += Mu[i, n + j] * kt[j]
            quk_w[i] = acc + qv[n + i]  # Q_uu k + Q_u
            kqk += kt[i] * acc
            kmk += kt[i] * acc2
        for a in range(n):  # V_x = Q_x + Q_xu k + K'(Q_uu k + Q_u)
            acc = qv[a]
            for j in range(m):
                acc += Q[n + j, a] * kt[j] + Kt[j, a] * quk_w[j]
            Vx[a] = acc
            lam[a] = lq[t, a] + lamF[a]
        for j in range(m):
            gu[t, j] = lq[t, n + j] + lamF[n + j]
            kn[t, j] = kt[j]
            for c in range(n):
                Kn[t, j, c] = Kt[j, c]
        dv1 += quk
        dv2 += 0.5 * (kqk + mu * kmk)
    dv[0], dv[1] = dv1, dv2
    return ok and _all_finite(kn) and _all_finite(Kn)


# ----------------------------------------------------------------------------- the solver


@_jit
def _workspace(N, n, m, sizes):
    """The solve's work arrays for ``N`` steps, ``n`` states, ``m`` commands and the MLP's layer
    ``sizes``: ``(mw, Dx, Dn, Fd, F, lq, dxr, Xn, Un, Uold, kn, Kn, gu, dv, ws)`` as
    :func:`_solve_kernel` passes them to the passes."""
    nz = n + m
    hmax = 0
    for i in range(sizes.shape[0]):
        hmax = max(hmax, sizes[i])
    nin = sizes[0]
    nm = sizes[sizes.shape[0] - 1]
    hsum = 0
    for i in range(1, sizes.shape[0] - 1):
        hsum += sizes[i]
    mw = (np.empty(nin), np.empty(hmax), np.empty(hmax), np.empty((2 * nm, hmax)), np.empty(nm),
          np.empty((nm, nin)), np.empty(nm), np.zeros((15, nz)), np.empty(m), np.empty(2),
          np.empty((2, 2)), np.empty(hmax, np.int64), np.empty(hmax))  # fmt: skip
    Dx = np.empty((N, hsum))  # the MLP's activation slopes along X, and along a trial Xn
    Dn = np.empty((N, hsum))
    Fd = np.empty((n, nz))
    F = np.empty((N, n, nz))
    lq = np.empty((N, nz))
    dxr = np.empty(n)
    Xn = np.empty((N + 1, n))
    Un = np.empty((N, m))
    Uold = np.empty((N, m))
    kn = np.zeros((N, m))
    Kn = np.zeros((N, m, n))
    gu = np.empty((N, m))
    dv = np.empty(2)
    ws = (np.empty((n, n)), np.empty(n), np.empty(n), np.empty((n, nz)), np.empty((nz, nz)),
          np.empty(nz), np.empty(nz), np.empty((m, nz)), np.empty((m, m)), np.empty((m, n)),
          np.empty((m, n)), np.empty(m), np.empty((m, n)), np.empty(m, np.bool_),
          np.empty((m, m)), np.empty((m, m)), np.empty((m, m)), np.empty(m), np.empty(m),
          np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m),
          np.empty((n, nz), np.int64), np.empty(n, np.int64), np.empty(m), np.empty(2),
          np.empty((2, 2)))  # fmt: skip
    return mw, Dx, Dn, Fd, F, lq, dxr, Xn, Un, Uold, kn, Kn, gu, dv, ws


@_jit
def _solve_kernel(
    x0, U0, lower, upper, mu0, iset, fset, pi, pf, ref, w, mlp,
    X, U, Kfb, kff, hist_cost, hist_mu, hist_alpha, hist_ls, out_f, out_i,
):  # fmt: skip
    """The iLQR solve of ``ilqr.solve_pure`` (module docstring); results in the out arrays."""
    N, m = U0.shape
    n = x0.shape[0]
    max_it, ls_steps, ls_batch, qp_it, box = iset[0], iset[1], iset[2], iset[3], iset[4]
    mu_min, mu_max, mu_factor = fset[0], fset[1], fset[2]
    alpha_init, alpha_shrink, accept_ratio = fset[3], fset[4], fset[5]
    cost_tol, step_tol, qp_tol = fset[6], fset[7], fset[8]
    act = pi[4]
    # work arrays, once per solve
    mw, Dx, Dn, Fd, F, lq, dxr, Xn, Un, Uold, kn, Kn, gu, dv, ws = _workspace(N, n, m, mlp[0])
    # validity and the initial controls (finite, clipped to the usable bounds)
    valid = _all_finite(x0) and np.isfinite(mu0) and mu0 >= 0
    for t in range(N):
        for j in range(m):
            lo_, hi_ = lower[t, j], upper[t, j]
            if lo_ != lo_ or hi_ != hi_ or not (lo_ <= hi_) or lo_ == np.inf or hi_ == -np.inf:
                valid = False
            lo_c = -np.inf if (lo_ != lo_ or lo_ == np.inf) else lo_
            hi_c = np.inf if (hi_ != hi_ or hi_ == -np.inf) else hi_
            u0 = U0[t, j] if np.isfinite(U0[t, j]) else 0.0
            U[t, j] = _clip(u0, lo_c, hi_c)
    J = _simulate(x0, U, X, pi, pf, ref, w, mlp, act, mw, Fd, Dx)
    finite0 = np.isfinite(J) and _all_finite(X)
    status = _INVALID if not valid else (_RUNNING if finite0 else _NONFINITE)
    if not (finite0 and valid):
        J = np.inf
    hist_cost[:] = np.nan
    hist_cost[0] = J
    hist_mu[:] = np.nan
    hist_alpha[:] = 0.0
    hist_ls[:] = 0
    kff[:] = 0.0
    Kfb[:] = 0.0
    mu, delta, alpha = mu0, 1.0, 0.0
    reg_total, expected, gnorm = 0, np.nan, np.nan
    it = 0
    P = min(ls_batch, ls_steps)
    while status == _RUNNING:
        finite_d = _derivatives(X, U, F, lq, pi, pf, ref, w, mlp, act, mw, Dx)
        alpha = 0.0
        if not finite_d:
            hist_cost[it + 1] = J
            hist_mu[it] = mu
            it += 1
            status = _NONFINITE
            break
        tries = 0
        while True:
            if tries > 0:
                delta = max(mu_factor, delta * mu_factor)
                mu = max(mu_min, mu * delta)
            ok = _backward(F, lq, X[N], U, lower, upper, kff, mu, box, qp_it, qp_tol, w, pi,
                           pf, kn, Kn, gu, dv, ws)  # fmt: skip
            tries += 1
            if ok or not (mu <= mu_max):
                break
        n_inc = tries - 1
        expected1 = -(dv[0] + dv[1])
        conv_pre = ok and expected1 <= cost_tol * abs(J)
        do_search = ok and not conv_pre
        accepted = False
        i_ls = 0
        Jn = J
        if do_search:
            for j in range(ls_steps):
                a = alpha_init * alpha_shrink**j
                Jn = _rollout(x0, X, U, kn, Kn, a, lower, upper, Xn, Un, pi,
                              pf, ref, w, mlp, act, mw, dxr, Fd, Dn)  # fmt: skip
                finite = np.isfinite(Jn) and _all_finite(Xn) and _all_finite(Un)
                actual = J - Jn
                exp_a = -(a * dv[0] + a * a * dv[1])
                if finite and actual > 0 and actual >= accept_ratio * exp_a:
                    accepted = True
                    alpha = a
                    i_ls = min((j // P + 1) * P, ls_steps)
                    break
            if not accepted:
                i_ls = ls_steps
        Uold[:, :] = U
        Jold = J
        if accepted:
            X[:, :] = Xn
            U[:, :] = Un
            Dx, Dn = Dn, Dx
            J = Jn
        ls_failed = do_search and not accepted
        if ls_failed:
            delta_next = max(mu_factor, delta * mu_factor)
            mu_next = max(mu_min, mu * delta_next)
        else:
            delta_next = min(1.0 / mu_factor, delta / mu_factor)
            mu_next = mu * delta_next
            if not mu_next > mu_min:
                mu_next = 0.0
        dmax, umax = 0.0, 0.0
        for t in range(N):
            for j in range(m):
                dmax = _maximum(dmax, abs(U[t, j] - Uold[t, j]))
                umax = _maximum(umax, abs(U[t, j]))
        step_small = dmax <= step_tol * (1.0 + umax)
        conv_post = accepted and ((Jold - J <= cost_tol * abs(Jold)) or step_small)
        hist_cost[it + 1] = J
        hist_mu[it] = mu
        hist_alpha[it] = alpha
        hist_ls[it] = i_ls
        it += 1
        if not ok:
            status = _REGFAIL
        elif conv_pre or conv_post:
            status = _CONVERGED
        elif ls_failed and mu_next > mu_max:
            status = _LSFAIL
        elif it >= max_it:
            status = _MAXIT
        gnorm = 0.0
        for t in range(N):
            for j in range(m):
                g = gu[t, j]
                if (Uold[t, j] <= lower[t, j] and g > 0) or (Uold[t, j] >= upper[t, j] and g < 0):
                    g = 0.0
                gnorm = _maximum(gnorm, abs(g))
        reg_total += n_inc
        if ok:
            mu, delta = mu_next, delta_next
            kff[:, :] = kn
            Kfb[:, :, :] = Kn
            expected = expected1
    out_f[0], out_f[1], out_f[2], out_f[3], out_f[4] = J, mu, alpha, expected, gnorm
    out_i[0], out_i[1], out_i[2] = it, status, reg_total


@_jit
def _error_state_kernel(pose, xm, point, steer, accel, u_prev, lever, pi, wheelbase, x0) -> int:
    """``problem.error_state`` into ``x0``: ``psi_0`` from ``pose [3]``, ``model_state
    xm [n_m]``, the projection ``point [6]`` and ``u_prev [m]`` (:meth:`Solver.error_state`);
    returns the entries written (the caller checks it against ``x0``'s size)."""
    px, py, pth = pose[0], pose[1], pose[2]
    s, xr, yr, h, kappa, vr = point[0], point[1], point[2], point[3], point[4], point[5]
    family, frenet, smooth = pi[0], pi[1], pi[2]
    nm = xm.shape[0]
    dx, dy = px - xr, py - yr
    d = -math.sin(h) * dx + math.cos(h) * dy
    th = math.pi - (math.pi - (pth - h)) % (2.0 * math.pi)
    v = xm[0]
    if family == _BICYCLE:
        yaw = v * math.tan(steer) / wheelbase
    else:
        yaw = xm[2] if family == _SINGLE_TRACK else xm[1]
    side = xm[1] + lever * yaw if family == _SINGLE_TRACK else lever * yaw
    if frenet:
        along = v * math.cos(th) - side * math.sin(th)
        dth = yaw - kappa * (along / max(1.0 - kappa * d, _FLOOR))
    else:
        dth = yaw
    dd = v * math.sin(th) + side * math.cos(th)
    k = 0
    for val in (d, th, v - vr, dd, dth, accel):
        if k < x0.shape[0]:
            x0[k] = val
        k += 1
    for c in range(nm):
        if k < x0.shape[0]:
            x0[k] = xm[c]
        k += 1
    if family == _BICYCLE:
        if k < x0.shape[0]:
            x0[k] = steer
        k += 1
    if frenet:
        if k < x0.shape[0]:
            x0[k] = s
        k += 1
    if smooth:
        for c in range(u_prev.shape[0]):
            if k < x0.shape[0]:
                x0[k] = u_prev[c]
            k += 1
    return k


@_jit
def _finish_plan(U, pi, pf, projected, shifted):
    """The solved plan ``U [N, m]`` on the pedal line (``tracking.Pedals.project_numpy``, when
    the problem has pedals: ``pi[5]``) into ``projected [N, m]``, and that plan advanced one
    period, its last row repeated (``mpc._shift(projected, 1)``), into ``shifted [N, m]``."""
    N, m = U.shape
    for t in range(N):
        for j in range(m):
            projected[t, j] = U[t, j]
    if pi[5] != 0:
        it, ib = pi[6], pi[7]
        idle, tmax, bmin, bmax = pf[4], pf[5], pf[6], pf[7]
        for t in range(N):
            a = _up(U[t, it] - idle) / (tmax - idle) - (U[t, ib] - bmin) / (bmax - bmin)
            projected[t, it] = idle + _up(a) * (tmax - idle)
            projected[t, ib] = bmin + _down(a) * (bmax - bmin) if a < 0.0 else bmin
    for t in range(N):
        src = t + 1 if t + 1 < N else N - 1
        for j in range(m):
            shifted[t, j] = projected[src, j]


# ----------------------------------------------------------------------------- Python side


def check_problem(problem: TrackingProblem) -> None:
    """Raise ValueError unless the kernel knows ``problem``'s kinematics and model.

    Raises:
        ValueError: naming the unknown kinematics family, formulation or model.
    """
    if not isinstance(problem, TrackingProblem):
        raise ValueError(f"ilqr_numba: need a TrackingProblem, got {type(problem).__name__}")
    kin = problem._kinematics
    family = getattr(kin, "family", "custom")
    if family not in FAMILIES:
        raise ValueError(
            f"ilqr_numba: {problem.vehicle}: kinematics family {family!r} is not compiled "
            f"(known: {', '.join(FAMILIES)}); use the JAX backend"
        )
    if problem.formulation not in ("paper", "frenet"):
        raise ValueError(f"ilqr_numba: unknown formulation {problem.formulation!r}")
    if not isinstance(kin.model_step, MLPStep):
        raise ValueError(
            f"ilqr_numba: {problem.vehicle}: the model_step {kin.model_step!r} is not an "
            "nnilqr.dynamics.MLPStep (only the learned MLP is compiled); use the JAX backend"
        )
    if kin.model_dim != _MODEL_DIM[family]:
        raise ValueError(
            f"ilqr_numba: {family} kinematics with a model state of size {kin.model_dim} "
            f"(compiled: {_MODEL_DIM[family]})"
        )
    if family == "single-track" and kin.lateral_index != 1:
        raise ValueError(
            f"ilqr_numba: single-track kinematics with the lateral velocity at "
            f"{kin.lateral_index} (compiled: 1, the model state (v, vy, w))"
        )
    if family == "bicycle":
        for name in ("wheelbase", "max_steer", "dt"):
            v = float(getattr(kin, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ilqr_numba: bicycle kinematics without a valid {name} ({v})")


def _model_leaves(model_params: Any) -> list[Any]:
    """The arrays of ``(weights, normalizer)`` in a fixed order (unpacked as given; anything
    else: the object itself, which :func:`pack_model` then rejects)."""
    try:
        weights, nrm = model_params
        leaves = [x for layer in weights for x in layer]
        leaves += [getattr(nrm, k) for k in _NORMALIZER_FIELDS]
    except (TypeError, ValueError, AttributeError):
        return [model_params]
    return leaves


def _mutable(a: Any) -> bool:
    """Whether ``a``'s values may change while it stays the same object."""
    return not isinstance(a, (jax.Array, int, float))


def _f64(a: Any) -> NDArray[np.float64]:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64))


def pack_model(model_params: Any, m: int, nm: int = 2) -> tuple[NDArray, ...]:
    """``(weights, normalizer)`` of the MLP as the kernel's flat arrays.

    Args:
        model_params: ``(weights ((W_0 [nm+m, h_0], b_0), ..., (W_L [h, nm], b_L)),
            normalizer)``.
        m: the number of commands.
        nm: the number of model states (outputs): 2 or 3.
    Returns:
        ``(sizes [L+1] int64, W flat (each layer [in, out] row-major), bias flat,
        in_mean [nm+m], in_std [nm+m], out_mean [nm], out_std [nm], delta_mask [nm],
        linT [nm, nm+m], WT flat (each layer [out, in] row-major))``.
    Raises:
        ValueError: the parameters are not such an MLP with at least one hidden layer, or
            ``nm`` is not 2 or 3.
    """
    if nm not in (2, 3):
        raise ValueError(f"ilqr_numba: the kernel's MLP has 2 or 3 outputs, not {nm}")
    try:
        weights, nrm = model_params
        layers = [(_f64(W), _f64(b)) for W, b in weights]
        norm = [_f64(getattr(nrm, k)) for k in _NORMALIZER_FIELDS[:4]]
        dmask, lin = _f64(nrm.delta_mask), _f64(nrm.linear)
    except (TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"ilqr_numba: model_params are not (weights, normalizer): {exc}") from exc
    if len(layers) < 2:
        raise ValueError("ilqr_numba: the MLP needs at least one hidden layer")
    sizes = [layers[0][0].shape[0]] + [W.shape[1] for W, _ in layers]
    nin = nm + m
    for (W, b), d_in, d_out in zip(layers, sizes[:-1], sizes[1:], strict=True):
        if W.shape != (d_in, d_out) or b.shape != (d_out,):
            raise ValueError(f"ilqr_numba: MLP layer shapes {W.shape}, {b.shape} do not chain")
    if sizes[0] != nin or sizes[-1] != nm or lin.shape != (nin, nm):
        raise ValueError(f"ilqr_numba: MLP maps {sizes[0]} -> {sizes[-1]}, need {nin} -> {nm}")
    for name, a in zip(_NORMALIZER_FIELDS[:5], (*norm, dmask), strict=True):
        want = (nin,) if name.startswith("in_") else (nm,)
        if a.shape != want:
            raise ValueError(f"ilqr_numba: normalizer {name} has shape {a.shape}, need {want}")
    wt = np.concatenate([W.ravel() for W, _ in layers])
    wt_t = np.concatenate([W.T.ravel() for W, _ in layers])
    bias = np.concatenate([b for _, b in layers])
    return (np.asarray(sizes, np.int64), wt, bias, *norm, dmask, _f64(lin.T), wt_t)


class Solver:
    """The compiled solve of one tracking problem with fixed settings (the MPC's backend).

    Args:
        problem: a tracking problem the kernel knows (:func:`check_problem`).
        settings: iLQR settings (:class:`ilqr.Settings`).
    Raises:
        ValueError: the problem's kinematics or model are not compiled.
    """

    def __init__(self, problem: TrackingProblem, settings: ilqr.Settings = ilqr.Settings()) -> None:
        check_problem(problem)
        kin = problem._kinematics
        self.problem = problem
        self.settings = settings
        s = settings
        self._iset = np.array(
            [s.max_iterations, s.line_search_steps, s.line_search_batch, s.qp_max_iterations,
             1 if s.bounds == "box" else 0],
            dtype=np.int64,
        )  # fmt: skip
        self._fset = np.array(
            [s.mu_min, s.mu_max, s.mu_factor, s.alpha_init, s.alpha_shrink, s.accept_ratio,
             s.cost_tolerance, s.step_tolerance, s.qp_tolerance],
            dtype=np.float64,
        )  # fmt: skip
        bicycle = kin.family == "bicycle"
        frenet = problem.formulation == "frenet"
        smooth = problem.weights.smooth
        self._nm = _MODEL_DIM[kin.family]
        nv = 2 if kin.family == "unicycle" else 3
        i_u = 6 + nv + (1 if frenet else 0)
        pedals = problem.pedals
        self._pi = np.array(
            [_FAMILY_CODE[kin.family], int(frenet), int(smooth), i_u,
             _ACTIVATION_CODE[kin.model_step.activation], int(pedals is not None),
             0 if pedals is None else pedals.throttle, 0 if pedals is None else pedals.brake],
            dtype=np.int64,
        )  # fmt: skip
        self._geometry = (
            float(kin.dt) if bicycle else float(problem.dt),
            float(kin.wheelbase) if bicycle else 1.0,
            float(kin.max_steer) if bicycle else 1.0,
        )
        self._pedals = (0.0, 1.0, 0.0, 1.0, 0.0, 0.0) if pedals is None else (
            pedals.idle, pedals.throttle_max, pedals.brake_min, pedals.brake_max,
            pedals.overlap_weight, pedals.braking_from,
        )  # fmt: skip
        self._dt = float(problem.dt)
        #: the kernel's float parameters (geometry, lever, pedals); the wheelbase (``L`` over the
        #: yaw gain) and the lever are set per solve
        self._pf = np.array([*self._geometry, 0.0, *self._pedals], dtype=np.float64)
        self._model_leaves: list[Any] | None = None  # the packed parameters' arrays, kept
        self._model_copies: list[tuple[int, NDArray]] = []  # copies of the mutable ones
        self._model: tuple[NDArray, ...] | None = None
        self._bounds_key: Any = None
        self._bounds: tuple[NDArray, NDArray] | None = None
        w = problem.weights
        self._default_weights = self._weights(w)

    @staticmethod
    def _weights(w: Any) -> tuple[NDArray, ...]:
        q = _f64(w.error_diagonal)
        rate = w.control_rate if w.control_rate is not None else (0.0,) * len(w.control)
        return (q, q * w.terminal_scale, _f64(w.control), _f64(rate))

    def model(self, model_params: Any) -> tuple[NDArray, ...]:
        """The packed MLP (:func:`pack_model`), cached on the parameters' content.

        A hit needs the same array objects as the packed ones (kept alive, so their ids stay
        theirs) and, for mutable (numpy) arrays, the same values as the copies taken when
        packing: parameters changed in place, or new parameters (an online adaptation), are
        packed again; a JAX array is immutable, its identity is its content.
        """
        leaves = _model_leaves(model_params)
        old = self._model_leaves
        hit = (
            self._model is not None
            and old is not None
            and len(leaves) == len(old)
            and all(a is b for a, b in zip(leaves, old, strict=True))
            and all(np.array_equal(leaves[i], c, equal_nan=True) for i, c in self._model_copies)
        )
        if not hit:
            self._model = pack_model(model_params, self.problem.m, self._nm)
            self._model_leaves = leaves
            self._model_copies = [
                (i, np.array(a, copy=True)) for i, a in enumerate(leaves) if _mutable(a)
            ]
        assert self._model is not None
        return self._model

    # -- the solve ---------------------------------------------------------------------------
    def solve(
        self,
        x0: ArrayLike,
        U0: ArrayLike,
        params: dict[str, Any],
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
        *,
        mu0: float | None = None,
    ) -> ilqr.Solution:
        """As ``ilqr.solve`` on the problem: ``x0 [n]``, ``U0 [N, m]``, ``params`` from
        ``problem.make_params``, ``lower``/``upper`` ``[m]`` or ``[N, m]`` (None: unbounded).

        Returns:
            :class:`ilqr.Solution` of numpy arrays, ``status`` an :class:`ilqr.Status`.
        Raises:
            ValueError: only if ``U0`` is not a non-empty 2-D array.
        """
        p = self.problem
        U0 = np.asarray(U0, dtype=np.float64)
        if U0.ndim != 2 or U0.shape[0] < 1 or U0.shape[1] < 1:
            raise ValueError(f"solve: U0 must be a non-empty [N, m] array, got shape {U0.shape}")
        N, m = U0.shape
        x0 = np.asarray(x0, dtype=np.float64)
        lo = _bounds(-np.inf if lower is None else lower, N, m)
        hi = _bounds(np.inf if upper is None else upper, N, m)
        mu = float(self.settings.mu_init if mu0 is None else mu0)
        if x0.shape != (p.n,) or m != p.m or lo is None or hi is None:
            return _invalid(U0, lo, hi, x0, self.settings)
        ref = (_f64(params["ref_s"]), _f64(params["ref_curvature"]), _f64(params["ref_speed"]))
        w = (_f64(params["q"]), _f64(params["q_terminal"]), _f64(params["r"]),
             _f64(params["r_rate"]))  # fmt: skip
        lever = float(np.asarray(params["lever"]))
        gain = float(np.asarray(params.get("yaw_gain", 1.0)))
        return self._run(
            x0, U0, lo, hi, mu, ref, w, lever, self.model(params["model"]), gain
        )  # fmt: skip

    def _wheelbase(self, yaw_gain: float) -> float:
        """The bicycle's wheelbase for the kernel: ``L / yaw_gain`` (its yaw rate ``v tan(phi)
        / L`` scaled by the gain, ``TrackingProblem.make_params``); other families: 1."""
        L = self._geometry[1]
        if self._pi[0] != _BICYCLE:
            return L
        if not (math.isfinite(yaw_gain) and yaw_gain > 0.0):
            raise ValueError(f"yaw_gain must be finite and > 0, got {yaw_gain!r}")
        return L / yaw_gain

    def _run(self, x0, U0, lo, hi, mu, ref, w, lever, mlp, yaw_gain=1.0) -> ilqr.Solution:
        N, m = U0.shape
        n = x0.shape[0]
        I = self.settings.max_iterations
        pf = self._pf.copy()
        pf[1] = self._wheelbase(yaw_gain)
        pf[3] = lever
        X = np.empty((N + 1, n))
        U = np.empty((N, m))
        K = np.empty((N, m, n))
        k = np.empty((N, m))
        hc, hm, ha = np.empty(I + 1), np.empty(I), np.empty(I)
        hl = np.empty(I, np.int64)
        out_f = np.empty(5)
        out_i = np.empty(3, np.int64)
        _solve_kernel(
            x0, np.ascontiguousarray(U0), lo, hi, float(mu), self._iset, self._fset, self._pi,
            pf, ref, w, mlp, X, U, K, k, hc, hm, ha, hl, out_f, out_i,
        )  # fmt: skip
        return ilqr.Solution(
            X=X,
            U=U,
            cost=out_f[0],
            iterations=int(out_i[0]),
            mu=out_f[1],
            alpha=out_f[2],
            status=ilqr.Status(int(out_i[1])),
            stats=ilqr.Stats(
                cost_history=hc,
                mu_history=hm,
                alpha_history=ha,
                line_search_steps=hl,
                regularization_increases=int(out_i[2]),
                expected_reduction=out_f[3],
                gradient_norm=out_f[4],
                K=K,
                k=k,
            ),
        )

    # -- the MPC's step ----------------------------------------------------------------------
    def error_state(
        self,
        pose: ArrayLike,
        model_state: ArrayLike,
        point: ArrayLike,
        steer: float,
        accel: float,
        u_prev: ArrayLike,
        lever: float,
        yaw_gain: float = 1.0,
    ) -> NDArray[np.float64]:
        """``problem.error_state`` in numpy: ``psi_0 [n]`` from ``pose [3]``, ``model_state
        [n_m]`` and the projection ``point [6] = (s, x, y, heading, curvature, speed)``
        (``steer`` and ``yaw_gain`` read by the bicycle only)."""
        p = self.problem
        pose, xm, point = _f64(pose), _f64(model_state), _f64(point)
        u_prev = _f64(u_prev).reshape(-1)  # read with the control-rate penalty only
        if pose.shape != (3,) or point.shape != (6,):
            raise ValueError(
                f"error_state: pose has shape {pose.shape} and point {point.shape}, need (3,)"
                " and (6,)"
            )
        if xm.shape != (self._nm,):
            raise ValueError(f"error_state: model_state has shape {xm.shape}, need ({self._nm},)")
        x0 = np.empty(p.n)
        k = _error_state_kernel(
            pose, xm, point, float(steer), float(accel), u_prev, float(lever), self._pi,
            self._wheelbase(float(yaw_gain)), x0,
        )  # fmt: skip
        if k != p.n:
            raise ValueError(f"error_state: got {k} entries, the problem has {p.n}")
        return x0

    def finish(self, U: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """A solved plan ``U [N, m]`` for the MPC: ``(plan, next)``, ``plan`` on the pedal line
        (``tracking.Pedals.project_numpy``, bit for bit; ``U``'s values without pedals) and
        ``next`` that plan advanced one period, its last row repeated (the next step's warm
        start); two new ``[N, m]`` arrays."""
        U = _f64(U)
        if U.ndim != 2 or U.shape[1] != self.problem.m or U.shape[0] < 1:
            raise ValueError(f"finish: U must be [N, {self.problem.m}], got shape {U.shape}")
        plan, nxt = np.empty_like(U), np.empty_like(U)
        _finish_plan(U, self._pi, self._pf, plan, nxt)
        return plan, nxt

    def step(
        self,
        pose: ArrayLike,
        model_state: ArrayLike,
        point: ArrayLike,
        steer: float,
        accel: float,
        u_prev: ArrayLike,
        lever: float,
        window: ArrayLike,
        model_params: Any,
        U0: ArrayLike,
        mu0: float,
        lower: ArrayLike,
        upper: ArrayLike,
        yaw_gain: float = 1.0,
    ) -> ilqr.Solution:
        """One MPC solve, the arguments of ``mpc.fused_step`` (``window [K, 6]``, ``U0 [N, m]``,
        ``lower``/``upper`` ``[m]`` or ``[N, m]``), with the problem's default weights."""
        x0 = self.error_state(pose, model_state, point, steer, accel, u_prev, lever, yaw_gain)
        U0 = np.asarray(U0, dtype=np.float64)
        N, m = U0.shape
        key = (id(lower), id(upper), N)
        if self._bounds is None or self._bounds_key != key:
            lo, hi = _bounds(lower, N, m), _bounds(upper, N, m)
            if lo is None or hi is None:
                return _invalid(U0, lo, hi, x0, self.settings)
            self._bounds, self._bounds_key = (lo, hi), key
            self._bounds_refs = (lower, upper)  # keep the ids valid
        lo, hi = self._bounds
        win = np.asarray(window, dtype=np.float64)
        ref = (_f64(win[:, 0]), _f64(win[:, 4]), _f64(win[:, 5]))
        return self._run(
            x0, U0, lo, hi, float(mu0), ref, self._default_weights, float(lever),
            self.model(model_params), float(yaw_gain),
        )  # fmt: skip


def _bounds(value: Any, N: int, m: int) -> NDArray[np.float64] | None:
    b = np.asarray(value, dtype=np.float64)
    if b.shape in ((m,), (), (N, m)):
        return np.ascontiguousarray(np.broadcast_to(b, (N, m)))
    return None


def _invalid(U0: NDArray, lo: Any, hi: Any, x0: NDArray, s: ilqr.Settings) -> ilqr.Solution:
    """``Status.INVALID_INPUT`` with finite controls inside the usable bounds."""
    N, m = U0.shape
    n = x0.shape[0] if x0.ndim == 1 else 0
    U = np.where(np.isfinite(U0), U0, 0.0)
    if lo is not None and hi is not None:
        lo_c = np.where(np.isnan(lo) | (lo == np.inf), -np.inf, lo)
        hi_c = np.where(np.isnan(hi) | (hi == -np.inf), np.inf, hi)
        U = np.clip(U, lo_c, hi_c)
    I = s.max_iterations
    return ilqr.Solution(
        X=np.full((N + 1, n), np.nan),
        U=U,
        cost=np.inf,
        iterations=0,
        mu=float(s.mu_init),
        alpha=0.0,
        status=ilqr.Status.INVALID_INPUT,
        stats=ilqr.Stats(
            cost_history=np.full(I + 1, np.nan),
            mu_history=np.full(I, np.nan),
            alpha_history=np.zeros(I),
            line_search_steps=np.zeros(I, np.int64),
            regularization_increases=0,
            expected_reduction=np.nan,
            gradient_norm=np.nan,
            K=np.zeros((N, m, n)),
            k=np.zeros((N, m)),
        ),
    )


_SOLVERS: dict[tuple[int, ilqr.Settings], tuple[TrackingProblem, Solver]] = {}


def solve(
    problem: TrackingProblem,
    x0: ArrayLike,
    U0: ArrayLike,
    params: dict[str, Any],
    lower: ArrayLike | None = None,
    upper: ArrayLike | None = None,
    settings: ilqr.Settings = ilqr.Settings(),
    *,
    mu0: float | None = None,
) -> ilqr.Solution:
    """``ilqr.solve(problem.dynamics, problem.cost, problem.terminal_cost, x0, U0, params,
    lower, upper, settings, mu0=mu0)``, compiled (shapes as there; None bounds: unbounded).

    Raises:
        ValueError: the problem is not compiled (:func:`check_problem`), or ``U0`` is not a
            non-empty 2-D array.
    """
    key = (id(problem), settings)
    hit = _SOLVERS.get(key)
    if hit is None or hit[0] is not problem:
        hit = (problem, Solver(problem, settings))
        _SOLVERS[key] = hit
    return hit[1].solve(x0, U0, params, lower, upper, mu0=mu0)
