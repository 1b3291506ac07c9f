"""Online adaptation of a learned MLP's last layer by recursive least squares (RLS).

The MLP (:mod:`nnilqr.dynamics`) predicts, in whitened units,

    r_t = ((x_{t+1} - delta_mask * x_t) - out_mean) / out_std = phi_t @ theta

with the features ``phi_t = (h_t, 1, z_t)`` of one step: ``h_t [h]`` the last hidden layer's
activations, ``1`` for the bias, and ``z_t = ((x_t, u_t) - in_mean) / in_std [n + m]`` the
whitened input of the linear skip term. ``theta [p, n]`` stacks the parameters that adapt
(``AdaptationConfig.parameters``: the bias ``b_L [n]``; with ``"last_layer"`` also the
weights ``W_L [h, n]``; with ``"all"`` also the skip term ``linear [n + m, n]``; the features
shrink to match, and the trained parts that stay fixed are subtracted from the target), so it
is linear in the output: each measured step ``(x_t, u_t,
x_{t+1})`` is one row of a least-squares problem in ``theta``, solved recursively in
information form (one information matrix ``L [p, p]`` shared by the ``n`` outputs, whose
regressors are the same), with exponential forgetting of the data but not of the prior
(regularized forgetting, as in Gunnarsson, "Combining tracking and regularization in
recursive least squares identification", CDC 1996):

    L_t   = lambda L_{t-1}   + phi phi'  + (1 - lambda) L_0,        L_0 = I / prior_variance
    eta_t = lambda eta_{t-1} + phi r_t'  + (1 - lambda) L_0 theta_0
    theta_t = L_t^{-1} eta_t      (Cholesky factorization, scipy.linalg.cho_factor / cho_solve)

- ``lambda`` (``forgetting``) in (0, 1] discounts old steps: a memory of about
  ``1 / (1 - lambda)`` steps, so the fit follows a plant that changes. With ``lambda = 1`` the
  parameters are exactly the ridge solution ``argmin |Phi theta - R|^2 + |theta - theta_0|^2 /
  prior_variance`` of all the steps so far.
- The prior toward the trained ``theta_0`` is never forgotten: ``L_t >= L_0``, so the
  covariance ``P = L^{-1}`` never exceeds ``prior_variance * I``. Plain forgetting would let
  ``P`` grow without bound in the directions the data does not excite ("wind-up"), after
  which one step can move the parameters far; here the parameters of an unexcited direction
  return to the trained ones instead.
- A guard keeps the adapted parameters finite and within ``max_deviation`` (per entry, whitened
  units) of the trained ones: a step with a non-finite sample is skipped, a step whose one-step
  residual exceeds ``max_residual`` (a glitch, not dynamics) is skipped, and an update that
  would give non-finite parameters, a matrix that is not positive definite, or parameters
  beyond the bound, falls back to the trained parameters and the prior. Each is counted
  (:attr:`RLSAdapter.stats`).

Only the values of the last layer (and of the skip term) change, so the adapted
``(weights, normalizer)`` have the trained model's shapes and every solver backend takes them
unchanged.

The kinematic part adapts too (:class:`YawGain`). A vehicle whose yaw rate is not learned but
follows from its steering geometry (the kinematic bicycle: ``v tan(phi) / L``) turns less than
that at high lateral acceleration (its tyres slip: it understeers), and the MPC, planning on
the geometry, then runs wide in every fast bend. :class:`YawGain` fits the ratio ``g`` of the
measured yaw rate (the heading's change between two observations) to the kinematic one, a
scalar least-squares fit with the same regularized forgetting as above (the prior ``g_0 = 1``,
the geometry, never forgotten: on a straight, where the kinematic yaw rate is near zero and
says nothing, ``g`` returns to 1); the MPC scales the kinematic yaw rate of its problem by it
(``TrackingProblem.make_params(yaw_gain=...)``, ``MPCConfig.yaw_gain``).

This module works on arrays only (numpy, scipy), and imports nothing of ``nnilqr``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "PARAMETERS", "AdaptationConfig", "AdaptationStats", "RLSAdapter", "YawGain",
    "hidden_features",
]  # fmt: skip


PARAMETERS = ("bias", "last_layer", "all")
"""What :class:`AdaptationConfig.parameters` may adapt."""


@dataclass(frozen=True)
class AdaptationConfig:
    """Settings of the recursive least squares on the last layer (module docstring).

    Attributes:
        forgetting: ``lambda`` in (0, 1]; memory of about ``1 / (1 - lambda)`` steps. Default
            0.995 (about 10 s at 20 Hz, 7 s at 30 Hz): long enough to average the odometry's
            noise over several manoeuvres, short enough to follow a change of terrain. A
            faster one does not make the offset follow the state-dependent error: on the TAMU
            stream sessions (README) 0.98 / 0.95 / 0.9 gain 9-15 / 7-9 / 5-6 % in ``v``
            against 8-17 % at 0.995.
        prior_variance: the prior covariance ``P_0 = prior_variance * I`` of the parameters
            around the trained ones, whitened units (a smaller value adapts more slowly);
            also the bound of the covariance ``P``. Default 0.01: a prior worth about 100
            steps of well-excited data.
        max_deviation: the largest allowed ``|theta - theta_0|`` of any entry, whitened
            units; beyond it the adapter falls back to the trained parameters.
        max_residual: a step whose whitened one-step residual exceeds this in any output is
            skipped as a glitch (a jump of the odometry), not fitted.
        parameters: which parameters adapt: ``"bias"`` (default: the last layer's bias
            ``b_L`` only, an output offset), ``"last_layer"`` (``W_L`` and ``b_L``) or
            ``"all"`` (``W_L``, ``b_L`` and the linear skip term). Measured on the five real
            TAMU Warthog stream sessions (34-66 % outside the training range) with a model
            trained on the paired joystick log (1 s rollouts, README): the offset never makes
            a rollout worse by more than 2 % and gains 8-17 % in ``v``, nothing in ``omega``;
            even the best constant offset fitted on a whole session in hindsight gains only
            7-15 % / 0-2 %, because the error there is a function of state and command
            (acceleration and yaw-rate response far from the trained one), which an offset
            cannot represent. The whole-session ``W_L`` would gain 32-47 % / 13-32 %, but
            fitted online it is not safe: with ``prior_variance=3e-4, forgetting=0.999`` it
            gains 28-40 % in ``v`` on four sessions while making ``omega`` 27 % worse on the
            shortest one (the one-step fit on strongly autocorrelated residuals weakens the
            fitted damping, and rollouts in a new regime run away). So the offset is the
            default.
        outputs: indices of the model outputs that adapt (their columns of the parameters),
            or None (default): all. The others keep the trained parameters, and only the
            adapted outputs' residuals count for ``max_residual``.
    """

    forgetting: float = 0.995
    prior_variance: float = 0.01
    max_deviation: float = 5.0
    max_residual: float = 25.0
    parameters: str = "bias"
    outputs: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.outputs is not None:
            outs = tuple(self.outputs)
            ints = all(isinstance(i, int | np.integer) and not isinstance(i, bool) for i in outs)
            if not outs or not ints or len(set(outs)) != len(outs) or min(outs) < 0:
                raise ValueError(
                    f"AdaptationConfig.outputs must be distinct output indices >= 0 (or None: "
                    f"all), got {self.outputs!r}"
                )
            object.__setattr__(self, "outputs", tuple(int(i) for i in outs))
        if not (math.isfinite(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            raise ValueError(
                f"AdaptationConfig.forgetting must lie in (0, 1], got {self.forgetting!r}"
            )
        for name in ("prior_variance", "max_deviation", "max_residual"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (
                isinstance(v, int | float) and math.isfinite(v) and v > 0
            ):
                raise ValueError(f"AdaptationConfig.{name} must be positive and finite, got {v!r}")
        if self.parameters not in PARAMETERS:
            raise ValueError(
                f"AdaptationConfig.parameters must be one of {PARAMETERS}, got {self.parameters!r}"
            )

    @property
    def hidden(self) -> bool:
        """True when the last layer's weights ``W_L`` adapt."""
        return self.parameters in ("last_layer", "all")

    @property
    def linear(self) -> bool:
        """True when the linear skip term adapts."""
        return self.parameters == "all"


@dataclass(frozen=True)
class AdaptationStats:
    """Counters of an :class:`RLSAdapter` since its last :meth:`~RLSAdapter.reset`.

    Attributes:
        updates: steps fitted.
        skipped_nonfinite: steps skipped for a non-finite state, command or next state.
        skipped_residual: steps skipped for a residual above ``max_residual``.
        fallbacks: updates that would have left the bound or become non-finite, after which
            the adapter went back to the trained parameters.
    """

    updates: int = 0
    skipped_nonfinite: int = 0
    skipped_residual: int = 0
    fallbacks: int = 0

    def to_dict(self) -> dict[str, int]:
        """JSON-ready form."""
        return dict(self.__dict__)


_ACT = {
    "relu": lambda a: np.maximum(a, 0.0),
    "tanh": np.tanh,
    "softplus": lambda a: np.logaddexp(0.0, a),
}


def hidden_features(
    weights: Sequence[tuple[Any, Any]],
    normalizer: Any,
    x: ArrayLike,
    u: ArrayLike,
    *,
    activation: str = "relu",
    hidden: bool = True,
    linear: bool = True,
) -> NDArray[np.float64]:
    """The regressors ``phi = (h, 1, z)`` of the last layer (module docstring).

    Args:
        weights: the MLP's layers ``((W_0, b_0), ..., (W_L, b_L))``.
        normalizer: its normalizer (``in_mean``, ``in_std`` used).
        x: states ``[n]`` or ``[K, n]``.
        u: commands ``[m]`` or ``[K, m]``.
        activation: hidden activation: ``"relu"``, ``"tanh"`` or ``"softplus"``.
        hidden: include the last hidden activations ``h``.
        linear: append the whitened input ``z [n + m]``.

    Returns:
        ``[p]`` or ``[K, p]`` with ``p = (h +) 1 (+ n + m)``.
    """
    if activation not in _ACT:
        raise ValueError(f"hidden_features: activation {activation!r} unknown, use {sorted(_ACT)}")
    act = _ACT[activation]
    xu = np.concatenate([np.asarray(x, np.float64), np.asarray(u, np.float64)], axis=-1)
    z = (xu - np.asarray(normalizer.in_mean)) / np.asarray(normalizer.in_std)
    h = z
    for W, b in weights[:-1]:
        h = act(h @ np.asarray(W) + np.asarray(b))
    parts = ([h] if hidden else []) + [np.ones((*h.shape[:-1], 1))]
    if linear:
        parts.append(z)
    return np.concatenate(parts, axis=-1)


class RLSAdapter:
    """Recursive least squares on an MLP's last layer (module docstring).

    Args:
        weights: the trained layers ``((W_0 [n+m, h_0], b_0), ..., (W_L [h, n], b_L [n]))``.
        normalizer: the trained normalizer (``in_mean [n+m]``, ``in_std``, ``out_mean [n]``,
            ``out_std [n]``, ``delta_mask [n]``, ``linear [n+m, n]``).
        activation: the hidden activation's name.
        config: the :class:`AdaptationConfig`.
    """

    def __init__(
        self,
        weights: Sequence[tuple[Any, Any]],
        normalizer: Any,
        activation: str = "relu",
        config: AdaptationConfig = AdaptationConfig(),
    ) -> None:
        if len(weights) < 2:
            raise ValueError("RLSAdapter: the MLP needs at least one hidden layer")
        if activation not in _ACT:
            raise ValueError(f"RLSAdapter: activation {activation!r} unknown, use {sorted(_ACT)}")
        self.weights = tuple(weights)
        self.normalizer = normalizer
        self.activation = activation
        self.config = config
        W_L, b_L = (np.asarray(a, np.float64) for a in weights[-1])
        self.h, self.n = W_L.shape
        lin = np.asarray(normalizer.linear, np.float64)
        self.nm = lin.shape[0]
        if b_L.shape != (self.n,) or lin.shape != (self.nm, self.n):
            raise ValueError(
                f"RLSAdapter: last layer {W_L.shape}, {b_L.shape} and skip term {lin.shape} "
                "do not fit together"
            )
        blocks = ([W_L] if config.hidden else []) + [b_L[None, :]]
        blocks += [lin] if config.linear else []
        self.theta0 = np.concatenate(blocks, axis=0)  # [p, n]
        if not np.isfinite(self.theta0).all():
            raise ValueError("RLSAdapter: the trained last layer holds non-finite values")
        self.p = self.theta0.shape[0]
        #: the output columns that adapt ([n] bool, ``config.outputs``)
        self._adapted = np.ones(self.n, dtype=bool)
        if config.outputs is not None:
            if max(config.outputs) >= self.n:
                raise ValueError(
                    f"RLSAdapter: AdaptationConfig.outputs {list(config.outputs)} names an output "
                    f"beyond the model's {self.n}"
                )
            self._adapted[:] = False
            self._adapted[list(config.outputs)] = True
        self._out_mean = np.asarray(normalizer.out_mean, np.float64)
        self._out_std = np.asarray(normalizer.out_std, np.float64)
        self._delta = np.asarray(normalizer.delta_mask, np.float64)
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the trained parameters and the prior; counters to zero."""
        self._prior()
        self.stats = AdaptationStats()

    def _prior(self) -> None:
        self.theta = self.theta0.copy()
        self.L = np.eye(self.p) / self.config.prior_variance  # information matrix [p, p]
        self.eta = self.L @ self.theta0  # information vector [p, n]
        self._params: tuple[Any, Any] | None = None

    def _fall_back(self) -> None:
        self._prior()
        self.stats = replace(self.stats, fallbacks=self.stats.fallbacks + 1)

    @property
    def P(self) -> NDArray[np.float64]:
        """The covariance ``L^{-1} [p, p]`` of the parameters (at most ``prior_variance * I``)."""
        return scipy.linalg.cho_solve(scipy.linalg.cho_factor(self.L), np.eye(self.p))

    # -- the update -------------------------------------------------------------------------
    def features(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Regressors ``phi [p]`` of one step ``x [n], u [m]`` (or ``[K, p]`` of a batch)."""
        return hidden_features(
            self.weights, self.normalizer, x, u,
            activation=self.activation, hidden=self.config.hidden, linear=self.config.linear,
        )  # fmt: skip

    def target(self, x: ArrayLike, u: ArrayLike, x_next: ArrayLike) -> NDArray[np.float64]:
        """Whitened target ``r [n]`` (or ``[K, n]``) of the step ``x [n], u [m] -> x_next [n]``
        (less the output of the trained parts that are not adapted)."""
        x = np.asarray(x, np.float64)
        r = (np.asarray(x_next, np.float64) - self._delta * x - self._out_mean) / self._out_std
        return r - self._fixed(x, u)

    def _fixed(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64] | float:
        """Whitened output of the trained parts that are not adapted: ``h @ W_L`` without
        ``hidden``, ``z @ linear`` without ``linear`` (0 when everything is adapted)."""
        cfg = self.config
        if cfg.hidden and cfg.linear:
            return 0.0
        both = hidden_features(
            self.weights, self.normalizer, x, u, activation=self.activation
        )  # (h, 1, z)
        out = 0.0
        if not cfg.hidden:
            out = out + both[..., : self.h] @ np.asarray(self.weights[-1][0], np.float64)
        if not cfg.linear:
            out = out + both[..., self.h + 1 :] @ np.asarray(self.normalizer.linear, np.float64)
        return out

    def update(self, x: ArrayLike, u: ArrayLike, x_next: ArrayLike) -> bool:
        """Fit one measured step ``x [n], u [m] -> x_next [n]``. Returns True when fitted
        (False: skipped or fallen back, see :attr:`stats`)."""
        x = np.asarray(x, np.float64)
        u = np.asarray(u, np.float64)
        x_next = np.asarray(x_next, np.float64)
        if not (np.isfinite(x).all() and np.isfinite(u).all() and np.isfinite(x_next).all()):
            self.stats = replace(self.stats, skipped_nonfinite=self.stats.skipped_nonfinite + 1)
            return False
        with np.errstate(over="ignore", invalid="ignore"):  # huge values: skipped below
            phi, r = self.features(x, u), self.target(x, u, x_next)
        return self.update_whitened(phi, r)

    def update_whitened(self, phi: ArrayLike, r: ArrayLike) -> bool:
        """Fit one step given its regressors ``phi [p]`` and whitened target ``r [n]``
        (:meth:`features`, :meth:`target`). Returns True when fitted."""
        phi = np.asarray(phi, np.float64)
        r = np.asarray(r, np.float64)
        if not (np.isfinite(phi).all() and np.isfinite(r).all()):
            self.stats = replace(self.stats, skipped_nonfinite=self.stats.skipped_nonfinite + 1)
            return False
        e = r - phi @ self.theta  # [n]
        if np.max(np.abs(e[self._adapted])) > self.config.max_residual:
            self.stats = replace(self.stats, skipped_residual=self.stats.skipped_residual + 1)
            return False
        lam = self.config.forgetting
        prior = (1.0 - lam) / self.config.prior_variance
        L = lam * self.L + np.outer(phi, phi)
        L[np.diag_indices(self.p)] += prior
        eta = lam * self.eta + np.outer(phi, r) + prior * self.theta0
        try:
            theta = scipy.linalg.cho_solve(scipy.linalg.cho_factor(L, check_finite=True), eta)
        except (np.linalg.LinAlgError, ValueError):  # not positive definite, or not finite
            self._fall_back()
            return False
        # the other outputs keep the trained parameters (each column is solved on its own, so
        # their columns of eta are never used: nothing to keep in step with them)
        theta[:, ~self._adapted] = self.theta0[:, ~self._adapted]
        if (
            not np.isfinite(theta).all()
            or np.max(np.abs(theta - self.theta0)) > self.config.max_deviation
        ):
            self._fall_back()
            return False
        self.theta, self.L, self.eta = theta, L, eta
        self._params = None
        self.stats = replace(self.stats, updates=self.stats.updates + 1)
        return True

    # -- the adapted model ------------------------------------------------------------------
    def split(self, theta: ArrayLike | None = None) -> tuple[NDArray, NDArray, NDArray]:
        """``(W_L [h, n], b_L [n], linear [n+m, n])`` of ``theta [p, n]`` (default: the current
        parameters); the parts that are not adapted are the trained ones."""
        th = self.theta if theta is None else np.asarray(theta, np.float64)
        i = self.h if self.config.hidden else 0
        W = th[:i] if self.config.hidden else np.asarray(self.weights[-1][0], np.float64)
        lin = th[i + 1 :] if self.config.linear else np.asarray(self.normalizer.linear)
        return W, th[i], lin

    @property
    def params(self) -> tuple[tuple[tuple[Any, Any], ...], Any]:
        """The adapted ``(weights, normalizer)``: the trained shapes, the last layer (and skip
        term) replaced; the same object until the next fitted step."""
        if self._params is None:
            W, b, lin = self.split()
            weights = (*self.weights[:-1], (W.copy(), b.copy()))
            self._params = (weights, replace(self.normalizer, linear=np.array(lin)))
        return self._params

    @property
    def deviation(self) -> float:
        """``max |theta - theta_0|``, whitened units (0 at the trained parameters)."""
        return float(np.max(np.abs(self.theta - self.theta0)))

    def predict(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """One-step prediction of the adapted model: ``x [n], u [m] -> [n]`` (numpy)."""
        x = np.asarray(x, np.float64)
        r = self.features(x, u) @ self.theta + self._fixed(x, u)
        return self._delta * x + r * self._out_std + self._out_mean


class YawGain:
    """Online fit of the measured over the kinematic yaw rate of a bicycle (module docstring).

    Each :meth:`update` with a new observation (time, heading, speed, steering angle) adds the
    period since the last one: the measured yaw rate ``w = wrap(heading - heading_prev) / dt``
    against the kinematic ``k = v_mean tan(phi_mean) / wheelbase`` (means of the period's two
    ends), as one row of the least squares ``w = g k``, in information form with regularized
    forgetting over time (``lambda = exp(-dt / memory)``, ``a = 1 - lambda``: each row weighs
    its share of the memory, so the fit does not depend on the observation rate):

        I_t = lambda I_{t-1} + a (prior_weight + k^2),
        e_t = lambda e_{t-1} + a (prior_weight + k w),        g = e_t / I_t

    A row counts only while the vehicle steers (``|phi_mean| >= min_steer`` rad) at
    ``|v_mean| >= min_speed`` m/s: near the straight-ahead angle the steering sensor's zero
    offset ``phi_0`` is as large as the angle itself, and a straight driven with it would drag
    the gain toward 0; there the data term is left out (the prior still pulls the gain back to
    1 over the memory). In a bend at ``phi`` such an offset still biases the gain by about
    ``phi_0 / phi`` (a 0.005 rad offset: 5 % at 0.1 rad), so the steering zero is worth
    calibrating. ``prior_weight``, (rad/s)^2, is the squared kinematic yaw rate at which the
    prior weighs as much as the data (at 0.3 rad/s a bend's data outweighs the default 100
    times). The gain returned is clipped to ``bounds``.

    Whatever the inputs, the gain is finite and within ``bounds``: a non-finite value, a
    period that is not positive or longer than ``max_gap`` s (a pause in the observations: no
    rate is taken across it), or a measured yaw rate beyond ``max_yaw_rate`` (a heading
    glitch) adds no row (:attr:`skipped` counts them).

    Args:
        wheelbase: ``L``, m (> 0).
        memory: s (> 0), the forgetting's time constant. Default 2 s: a bend's worth.
        prior_weight: (rad/s)^2 (> 0), default 0.001.
        bounds: ``(low, high)`` of the gain, ``0 < low <= 1 <= high``; default (0.7, 1.3):
            the MPC never plans a turn more than 1.4 times or less than 0.77 times the
            geometry's.
        min_steer: rad (> 0), default 0.03 (three times a 0.01 rad sensor zero offset).
        min_speed: m/s (> 0), default 1.
        max_gap: s, default 0.5.
        max_yaw_rate: rad/s, default 3.
    """

    def __init__(
        self,
        wheelbase: float,
        memory: float = 2.0,
        prior_weight: float = 0.001,
        bounds: tuple[float, float] = (0.7, 1.3),
        min_steer: float = 0.03,
        min_speed: float = 1.0,
        max_gap: float = 0.5,
        max_yaw_rate: float = 3.0,
    ) -> None:
        for name, v in (
            ("wheelbase", wheelbase), ("memory", memory), ("prior_weight", prior_weight),
            ("min_steer", min_steer), ("min_speed", min_speed), ("max_gap", max_gap),
            ("max_yaw_rate", max_yaw_rate),
        ):  # fmt: skip
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"YawGain.{name} must be finite and > 0, got {v!r}")
        lo, hi = (float(b) for b in bounds)
        if not (0.0 < lo <= 1.0 <= hi and math.isfinite(hi)):
            raise ValueError(f"YawGain.bounds must satisfy 0 < low <= 1 <= high, got {bounds!r}")
        self.wheelbase, self.memory, self.prior_weight = float(wheelbase), memory, prior_weight
        self.bounds, self.min_steer, self.min_speed = (lo, hi), min_steer, min_speed
        self.max_gap, self.max_yaw_rate = max_gap, max_yaw_rate
        self.reset()

    def reset(self) -> None:
        """Forget every observation: the gain is 1 (the geometry)."""
        self._info, self._eta = self.prior_weight, self.prior_weight
        self._last: tuple[float, float, float, float] | None = None
        self.gain = 1.0
        self.skipped = 0

    def update(self, t: float, heading: float, speed: float, steer: float) -> float:
        """Add the period since the last observation (class docstring); returns the gain."""
        now = (float(t), float(heading), float(speed), float(steer))
        last, self._last = self._last, now
        if not all(map(math.isfinite, now)):
            self._last = None  # no rate across a bad observation either
            self.skipped += 1
            return self.gain
        if last is None:
            return self.gain
        dt = now[0] - last[0]
        w = math.remainder(now[1] - last[1], 2.0 * math.pi) / dt if dt > 0 else math.nan
        if not (0.0 < dt <= self.max_gap) or not abs(w) <= self.max_yaw_rate:
            self.skipped += 1
            return self.gain
        v, phi = 0.5 * (now[2] + last[2]), 0.5 * (now[3] + last[3])
        k = v * math.tan(phi) / self.wheelbase
        a = -math.expm1(-dt / self.memory)  # 1 - lambda
        info = (1.0 - a) * self._info + a * self.prior_weight
        eta = (1.0 - a) * self._eta + a * self.prior_weight
        if abs(phi) >= self.min_steer and abs(v) >= self.min_speed:  # a turn: a row of data
            info, eta = info + a * k * k, eta + a * k * w
        if not (math.isfinite(info) and math.isfinite(eta) and info > 0.0):
            self.skipped += 1
            return self.gain
        self._info, self._eta = info, eta
        self.gain = min(max(eta / info, self.bounds[0]), self.bounds[1])
        return self.gain
