r"""Error-state tracking problems for iLQR, built on a learned model of the velocity states.

A tracking problem turns "follow this reference path at this speed" into the solver's contract
(docs/design.md, "Contracts"): ``dynamics(x, u, t, params) -> x_next``, ``cost(x, u, t, params) ->
scalar`` and ``terminal_cost(x, params) -> scalar``, pure JAX float64 functions of arrays. It is
generic over the learned model: it only calls

    ``model_step(xm [n_m], u [m], model_params) -> xm_next [n_m]``

(for the paper's MLP: ``lambda xm, u, p: dynamics.mlp_apply(p[0], p[1], xm, u)`` with
``model_params = (weights, normalizer)``). Everything that changes from one MPC step to the next
(the model weights, the reference window, the reference speed, the cost weights) lives in the
``params`` pytree built by :meth:`TrackingProblem.make_params`, with fixed shapes, so a jitted
solver never retraces. This module knows nothing of file formats, solvers or plants.

Units: SI and radians throughout (a steering-rate command of 60 deg/s is ``math.radians(60)``
rad/s here); the vehicle modules convert if their logs use other units.

Notation: ``dt`` the control period; ``d_e`` the signed cross-track error, POSITIVE when the
vehicle is LEFT of the path (counter-clockwise from the path tangent); ``theta_e = wrap(theta -
heading_ref)`` in (-pi, pi]; ``v_e = v - v_ref``; ``kappa`` the reference curvature (positive
for a left turn); ``wrap`` maps to (-pi, pi].

State vectors (``psi``, the solver's ``x``)
--------------------------------------------
- GEM ``"paper"``, n = 9: ``(d_e, theta_e, v_e, d_e_dot, theta_e_dot, v_e_dot, v, phi_dot,
  phi)``
- GEM ``"frenet"``, n = 10: the same, then ``s``
- Warthog ``"paper"``, n = 8: ``(d_e, theta_e, v_e, d_e_dot, theta_e_dot, v_e_dot, v, w)``
- Warthog ``"frenet"``, n = 9: the same, then ``s``
- single track (:func:`single_track_problem`) ``"paper"``, n = 9: ``(d_e, theta_e, v_e,
  d_e_dot, theta_e_dot, v_e_dot, v, vy, w)``; ``"frenet"``, n = 10: then ``s``. Its lateral
  velocity ``vy`` adds to the lever term: ``b yaw`` below reads ``vy + b yaw``.

``s`` is the arc length of the vehicle's projection on the path, in the same (unwrapped,
increasing) coordinate as the reference window's ``s`` column. With a control-rate penalty
(``TrackingWeights.control_rate`` set) the previous command ``u_prev [m]`` is appended
(names ``u_prev_<control>``): the dynamics copy ``u_t`` into it, so the rate ``u_t - u_{t-1}``
is penalized over the whole horizon, the first step against the command last applied
(:meth:`TrackingProblem.error_state` takes it). The learned model's states are ``(v, phi_dot)``
(GEM, speed and steering-angle rate) and ``(v, w)`` (Warthog, speed and yaw rate); the GEM's
steering angle ``phi`` is integrated here, clipped to ``+-max_steer``.

Propagation ``gamma``: ``psi_{t+1} = gamma(psi_t, u_t)``
---------------------------------------------------------
Common to both formulations (``yaw(.)`` is the vehicle's yaw rate: GEM ``v tan(phi) / L``,
wheelbase ``L``, bicycle geometry; Warthog ``w``, unicycle geometry)::

    xm_{t+1}      = model_step(xm_t, u_t)            # GEM xm = (v, phi_dot); Warthog (v, w)
    phi_{t+1}     = clip(phi_t + phi_dot_t dt, -max_steer, max_steer)      # GEM only
    a_t           = (v_{t+1} - v_t) / dt             # the model's acceleration over the step
    d_e_{t+1}     = d_e_t + d_e_dot_t dt
    theta_e_{t+1} = wrap(theta_e_t + theta_e_dot_t dt)
    d_e_dot_{t+1} = v_{t+1} sin(theta_e_{t+1}) + b yaw(x_{t+1}) cos(theta_e_{t+1})

``b`` (``params["lever"]``, m; default 0) is the tracked point's lateral velocity per unit yaw
rate: a point ``b`` ahead of the vehicle's no-slip point (a car's rear axle; a skid-steer's
instantaneous centre of rotation) moves sideways at ``b yaw`` in a turn. The state estimator
identifies it (``estimate.PoseFilter.lever``; the GEM tracked at its centre of gravity has
``b`` about ``l_r``); with ``b = 0`` the formulas are the paper's.

``"paper"`` (Nagariya & Saripalli 2020, as reconstructed, see below): the reference is frozen at
the projection for the whole horizon: straight, with constant speed ``v_p`` (the projection's
speed; it enters only through ``v_e_0 = v_0 - v_p`` from ``error_state``, and the paper
formulation reads nothing from the window)::

    v_e_{t+1}         = v_e_t + a_t dt               # = v_{t+1} - v_p
    v_e_dot_{t+1}     = a_t
    theta_e_dot_{t+1} = yaw(x_{t+1})                 # the vehicle's yaw rate ONLY

so on a curve ``theta_e`` drifts by ``kappa v dt`` per step even when the vehicle follows the
path exactly (the known weakness docs/design.md asks to fix, kept here as a selectable baseline).

``"frenet"`` (default): exact Frenet-frame kinematics along the curved reference, with the
reference curvature ``kappa(s)`` and speed ``v_ref(s)`` read from the window by linear
interpolation (as ``jnp.interp``: constant beyond the window's ends)::

    s_dot_t           = (v_t cos(theta_e_t) - b yaw(x_t) sin(theta_e_t)) / D(1 - kappa(s_t) d_e_t)
    s_{t+1}           = s_t + s_dot_t dt
    v_e_{t+1}         = v_e_t + (v_{t+1} - v_t) - (v_ref(s_{t+1}) - v_ref(s_t))
    v_e_dot_{t+1}     = a_t - (v_ref(s_{t+1}) - v_ref(s_t)) / dt
    theta_e_dot_{t+1} = yaw(x_{t+1}) - kappa(s_{t+1}) s_dot_{t+1}
    s_dot_{t+1}       = (v_{t+1} cos(theta_e_{t+1}) - b yaw(x_{t+1}) sin(theta_e_{t+1}))
                        / D(1 - kappa(s_{t+1}) d_e_{t+1})

``D(z) = max(z, FRENET_MIN_DENOMINATOR)`` keeps ``s_dot`` finite when the vehicle nears the
centre of curvature (``d_e -> 1/kappa``), far outside where the MPC keeps tracking. A vehicle
on the path (``d_e = theta_e = v_e = 0``) at the reference speed, on a circle of radius ``R``
with the steady-state steering ``tan(phi) = L / R`` (Warthog: ``w = v / R``), stays at zero
error: ``theta_e_dot = v / R - v / R = 0``.

The rates ``d_e_dot``, ``theta_e_dot``, ``v_e_dot`` are carried in the state (as the paper does)
so that the cost can damp them; each error is advanced with explicit Euler from the rate stored
at ``t``; ``v_e`` uses the model's speed at ``t + 1`` exactly (it needs ``u_t``, which ``gamma``
has), so it never lags the model. Every derivative is automatic (``jax.jacfwd``); ``clip`` and
``max`` have one-sided derivatives at their corners, the interpolation is piecewise linear in ``s``.

Source of the paper's ``gamma`` (reconstruction, please read)
--------------------------------------------------------------
The paper is Nagariya & Saripalli, "An Iterative LQR Controller for Off-Road and On-Road
Vehicles using a Neural Network Dynamics Model", IEEE IV 2020 (arXiv 2007.14492; ar5iv page
``ar5iv.labs.arxiv.org/html/2007.14492``). The stored copies reachable from this project hold only
its abstract and introduction, not the tracking section, so the equation labelled ``gamma`` could
not be read. What is implemented is reconstructed from what is known of it (docs/design.md's
summary): the 9-tuple ``psi``, the GEM state ``(x, y, theta, phi, v, phi_dot)`` with the bicycle
model, the learned ``f`` for ``(v, phi_dot)``, ``theta_e`` propagated with the vehicle's yaw rate
only, and ``v_p`` constant over the horizon; the discretisation above (explicit Euler of the error
kinematics, rates re-evaluated at the new state) is this module's choice. Should the paper's
exact text become available, compare it with ``_propagate`` below (the only place to change).

Cost
----
``cost = e^T A e + u^T B u [+ (u - u_prev)^T B_rate (u - u_prev)] [+ pedals.overlap_cost(u)]``
with ``e = psi[:6]``
(``theta_e`` wrapped again), i.e. ``psi^T A psi`` with ``A`` diagonal and zero on the vehicle
states ``(v, phi_dot, phi)`` / ``(v, w)`` (the paper's "last three entries zero"), on ``s`` and
on ``u_prev``; terminal ``terminal_scale * e^T A e``. The weights are in ``params`` (a sweep
changes them without recompiling). Defaults (each vehicle definition's ``default_weights``):
the paper's numeric ``A`` and ``B`` were not available (see above), so these are sensible,
untuned starting values, documented on :class:`TrackingWeights`. Note the paper's ``u^T B u``
pulls the commands towards zero, hence a small steady-state speed bias (throttle or ``v_cmd``
is needed to hold speed); keep ``B`` small, and prefer ``control_rate`` for smoothness.

Pedals
------
A car's throttle and brake are two commands, but the learned model only ever saw them one at a
time (a driver, and the simulated joystick, either presses the pedal or releases it to its
idle value and brakes). Off that line the model extrapolates, and an optimizer that may press
both finds plans the model rates well and the vehicle does not do (measured on the GEM: the
plan held throttle 0.4 and brake 0.27, the model predicted constant speed, and the solver sat
there while the cross-track error grew to 0.47 m). With :class:`Pedals` given, a plan's two
pedals are one net pedal ``a = max(p - idle, 0) / (p_hi - idle) - (b - b_lo) / (b_hi - b_lo)``
in ``[-1, 1]``, and the propagation feeds the model ``pedals.command(u)``: ``a > 0`` pressed
as throttle, ``a < 0`` as brake from ``brake_start`` on (past the brake's dead band, where a
command does nothing and the learned model is flat and noisy: a plan resting there held the
GEM's brake at 0.4 for seconds while the car fell 3 m/s behind), the other pedal released.
The MPC sends ``command`` of its plan, so the vehicle is driven exactly as the model predicted,
and keeps its plans on the pedal line (``project``, idempotent); the plan's distance from that
line is costed (``overlap_weight``). The problem's throttle lower bound is the idle value
(below it the throttle would have no effect on the model, a dead zone a gradient cannot
leave).

This module imports nothing of ``nnilqr``; the vehicle definitions call :func:`bicycle_problem`
(steered cars) or :func:`unicycle_problem` (skid-steer robots, anything driven by a twist) with
their specification's names, bounds and geometry.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ERROR_NAMES",
    "FORMULATIONS",
    "FRENET_MIN_DENOMINATOR",
    "PathPoint",
    "Pedals",
    "TrackingProblem",
    "TrackingWeights",
    "bicycle_problem",
    "rollout",
    "single_track_problem",
    "unicycle_problem",
    "wrap_angle",
]

ModelStep = Callable[[jax.Array, jax.Array, Any], jax.Array]
"""``model_step(xm [n_m], u [m], model_params) -> xm_next [n_m]``, pure and differentiable."""

FORMULATIONS = ("paper", "frenet")
"""Error-state propagations: the paper's (reconstructed) and the curvature-correct default."""

ERROR_NAMES = ("d_e", "theta_e", "v_e", "d_e_dot", "theta_e_dot", "v_e_dot")
"""The six penalized entries, first in every ``psi``."""

FRENET_MIN_DENOMINATOR = 0.1
"""Floor on ``1 - kappa d_e`` in the Frenet ``s_dot`` (vehicle near the centre of curvature)."""


def wrap_angle(a: ArrayLike) -> jax.Array:
    """Wrap angles to (-pi, pi] (``-pi`` maps to ``pi``). Shape-preserving, differentiable."""
    a = jnp.asarray(a)
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


# --------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------


def _check_weight(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"TrackingWeights.{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"TrackingWeights.{name} must be finite and >= 0, got {value!r}")
    if v > MAX_WEIGHT:
        raise ValueError(
            f"TrackingWeights.{name} = {value!r} exceeds {MAX_WEIGHT:g}: the cost's squares "
            f"lose the other terms to rounding, then overflow (scale every weight down instead)"
        )
    return v


#: the largest cost weight (every weight of the tuned files lies within 1e-3..10)
MAX_WEIGHT = 1e8


@dataclass(frozen=True)
class TrackingWeights:
    """Diagonal cost weights (``A`` on the errors, ``B`` on the commands), validated here.

    Defaults are untuned, sensible starting values (the paper's numbers were not available):
    1 m of cross-track error costs as much as 0.7 rad of heading error or 1.4 m/s of speed
    error; the rates are damped about ten times more lightly.

    Attributes:
        control: ``B`` diagonal ``[m]``, one strictly positive weight per command (keeps the
            control Hessian positive definite); its length is checked by the builders.
        cross_track: weight on ``d_e`` (1/m^2). Default 1.0.
        heading: weight on ``theta_e`` (1/rad^2). Default 2.0.
        speed: weight on ``v_e`` ((s/m)^2). Default 0.5.
        cross_track_rate: weight on ``d_e_dot``. Default 0.1.
        heading_rate: weight on ``theta_e_dot``. Default 0.1.
        speed_rate: weight on ``v_e_dot``. Default 0.05.
        control_rate: ``[m]`` weights on ``u_t - u_{t-1}`` (smoothness), or None (default) for
            none. Setting it appends ``u_prev`` to the state (see the module docstring).
        terminal_scale: terminal ``A_T = terminal_scale * A``. Default 1.0 (the paper's
            terminal ``psi^T A psi``).
    """

    control: tuple[float, ...]
    cross_track: float = 1.0
    heading: float = 2.0
    speed: float = 0.5
    cross_track_rate: float = 0.1
    heading_rate: float = 0.1
    speed_rate: float = 0.05
    control_rate: tuple[float, ...] | None = None
    terminal_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "cross_track",
            "heading",
            "speed",
            "cross_track_rate",
            "heading_rate",
            "speed_rate",
            "terminal_scale",
        ):
            object.__setattr__(self, name, _check_weight(name, getattr(self, name)))
        if isinstance(self.control, (str, bytes)) or not isinstance(self.control, Sequence):
            raise ValueError(
                f"TrackingWeights.control must be a sequence of numbers, got {self.control!r}"
            )
        control = tuple(_check_weight(f"control[{i}]", c) for i, c in enumerate(self.control))
        if not control:
            raise ValueError("TrackingWeights.control must have one weight per command, got ()")
        for i, c in enumerate(control):
            if c <= 0.0:
                raise ValueError(
                    f"TrackingWeights.control[{i}] must be > 0 (keeps the control Hessian "
                    f"positive definite), got {c}"
                )
        object.__setattr__(self, "control", control)
        if self.control_rate is not None:
            if isinstance(self.control_rate, (str, bytes)) or not isinstance(
                self.control_rate, Sequence
            ):
                raise ValueError(
                    "TrackingWeights.control_rate must be None or a sequence of numbers, "
                    f"got {self.control_rate!r}"
                )
            rate = tuple(
                _check_weight(f"control_rate[{i}]", c) for i, c in enumerate(self.control_rate)
            )
            if len(rate) != len(control):
                raise ValueError(
                    f"TrackingWeights.control_rate has {len(rate)} entries, control has "
                    f"{len(control)}"
                )
            object.__setattr__(self, "control_rate", rate)

    @property
    def error_diagonal(self) -> NDArray[np.float64]:
        """``A`` on the six errors ``ERROR_NAMES``, ``[6]``."""
        return np.array(
            [
                self.cross_track,
                self.heading,
                self.speed,
                self.cross_track_rate,
                self.heading_rate,
                self.speed_rate,
            ]
        )

    @property
    def smooth(self) -> bool:
        """True when a control-rate penalty is set (the state then carries ``u_prev``)."""
        return self.control_rate is not None


# --------------------------------------------------------------------------------------------
# Reference points and windows
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PathPoint:
    """A point of the reference: the vehicle's projection (foot point) on the path.

    Attributes:
        s: arc length, m (same coordinate as the window's ``s``).
        x, y: position, m.
        heading: path tangent direction, rad.
        curvature: signed curvature, 1/m (positive turning left).
        speed: reference speed, m/s.
    """

    s: float
    x: float
    y: float
    heading: float
    curvature: float
    speed: float


def _get(obj: Any, name: str, what: str) -> Any:
    if isinstance(obj, Mapping):
        if name not in obj:
            raise ValueError(f"{what} has no entry {name!r} (has {sorted(obj)})")
        return obj[name]
    if not hasattr(obj, name):
        raise ValueError(f"{what} ({type(obj).__name__}) has no attribute {name!r}")
    return getattr(obj, name)


def _get_any(obj: Any, names: tuple[str, ...], what: str) -> Any:
    for name in names:
        if (isinstance(obj, Mapping) and name in obj) or (
            not isinstance(obj, Mapping) and hasattr(obj, name)
        ):
            return obj[name] if isinstance(obj, Mapping) else getattr(obj, name)
    have = sorted(obj) if isinstance(obj, Mapping) else type(obj).__name__
    raise ValueError(f"{what} has no {' or '.join(map(repr, names))} ({have})")


def _is_traced(*arrays: Any) -> bool:
    return any(isinstance(a, jax.core.Tracer) for a in arrays)


def _window_columns(window: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(s [K], curvature [K], speed [K])`` of a window table or object."""
    if isinstance(window, Mapping) or (
        hasattr(window, "s") and hasattr(window, "curvature") and hasattr(window, "speed")
    ):
        cols = [
            jnp.asarray(_get(window, k, "reference window")) for k in ("s", "curvature", "speed")
        ]
        return cols[0], cols[1], cols[2]
    table = jnp.asarray(window)
    if table.ndim != 2 or table.shape[1] != 6:
        raise ValueError(
            "reference window must be a [K, 6] table with columns (s, x, y, heading, curvature, "
            f"speed), or have s/curvature/speed arrays; got an array of shape {table.shape}"
        )
    return table[:, 0], table[:, 4], table[:, 5]


def _check_window(s: Any, kappa: Any, speed: Any, K: int) -> None:
    for name, col in (("s", s), ("curvature", kappa), ("speed", speed)):
        if col.shape != (K,):
            raise ValueError(
                f"reference window column {name!r} has shape {col.shape}, the problem was built "
                f"with horizon_points={K}"
            )
    s_np, k_np, v_np = (np.asarray(c, dtype=np.float64) for c in (s, kappa, speed))
    for name, col in (("s", s_np), ("curvature", k_np), ("speed", v_np)):
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            raise ValueError(
                f"reference window column {name!r} has {bad.size} non-finite value(s), first at "
                f"row {int(bad[0])}"
            )
    steps = np.diff(s_np)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise ValueError(
            f"reference window column 's' must increase strictly; row {int(bad[0]) + 1} "
            f"({s_np[bad[0] + 1]}) does not exceed row {int(bad[0])} ({s_np[bad[0]]})"
        )
    bad = np.flatnonzero(v_np < 0)
    if bad.size:
        raise ValueError(
            f"reference window column 'speed' has {bad.size} negative value(s), first at row "
            f"{int(bad[0])} ({v_np[bad[0]]})"
        )


#: net pedal below which :meth:`Pedals.command` releases both pedals
PEDAL_SNAP = 1e-9


@dataclass(frozen=True)
class Pedals:
    """A throttle and a brake that are never pressed together (module docstring, "Pedals").

    Attributes:
        throttle: index of the throttle command in ``u``.
        brake: index of the brake command in ``u``.
        idle: the throttle's released value (the drive-by-wire's reading with the foot off;
            the GEM's 0.209), within the throttle's bounds.
        throttle_max: the throttle's upper bound (> idle).
        brake_min: the brake's released value (its lower bound).
        brake_max: the brake's upper bound (> brake_min).
        brake_start: the brake command where braking begins (the end of the brake's dead
            band, a calibrated property: the GEM's 0.589), in ``[brake_min, brake_max)``; None:
            ``brake_min``. Braking commands skip the dead band (:meth:`command`).
        overlap_weight: cost per squared unit of the plan's distance from its projection,
            ``|u - project(u)|^2`` on the two pedals (>= 0). The model cannot tell plans on
            the same net pedal apart; this term can, so the planned pedals are unique (and
            stay near the pedal line) instead of drifting along a flat direction that only
            the small command cost holds. Default 1.0 (commands in [0, 1]).
    """

    throttle: int
    brake: int
    idle: float
    throttle_max: float
    brake_min: float
    brake_max: float
    brake_start: float | None = None
    overlap_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.throttle == self.brake or min(self.throttle, self.brake) < 0:
            raise ValueError(
                f"Pedals: throttle and brake must be two command indices, got "
                f"{self.throttle} and {self.brake}"
            )
        vals = (self.idle, self.throttle_max, self.brake_min, self.brake_max)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError(f"Pedals: idle and bounds must be finite, got {vals}")
        if self.brake_start is not None and not (
            math.isfinite(float(self.brake_start))
            and self.brake_min <= self.brake_start < self.brake_max
        ):
            raise ValueError(
                f"Pedals: brake_start must lie in [brake_min, brake_max) = [{self.brake_min}, "
                f"{self.brake_max}), got {self.brake_start}"
            )
        if not (math.isfinite(float(self.overlap_weight)) and self.overlap_weight >= 0):
            raise ValueError(f"Pedals: overlap_weight must be >= 0, got {self.overlap_weight}")
        if not self.throttle_max > self.idle:
            raise ValueError(
                f"Pedals: throttle_max ({self.throttle_max}) must exceed idle ({self.idle})"
            )
        if not self.brake_max > self.brake_min:
            raise ValueError(
                f"Pedals: brake_max ({self.brake_max}) must exceed brake_min ({self.brake_min})"
            )

    @classmethod
    def of(
        cls,
        control_names: Sequence[str],
        lower: ArrayLike,
        upper: ArrayLike,
        idle: float | None = None,
        throttle: str = "throttle",
        brake: str = "brake",
        brake_start: float | None = None,
    ) -> Pedals:
        """The pedals named ``throttle`` and ``brake`` in ``control_names`` with the bounds
        ``lower [m]``, ``upper [m]``; ``idle`` None: the throttle's lower bound;
        ``brake_start`` None: braking begins at the brake's lower bound.

        Raises:
            ValueError: a name missing, or an idle outside the throttle's bounds.
        """
        names = tuple(control_names)
        for name in (throttle, brake):
            if name not in names:
                raise ValueError(f"Pedals: no command {name!r} among {names}")
        lo = np.asarray(lower, dtype=np.float64)
        hi = np.asarray(upper, dtype=np.float64)
        t, b = names.index(throttle), names.index(brake)
        idle = float(lo[t]) if idle is None else float(idle)
        if not lo[t] <= idle < hi[t]:
            raise ValueError(
                f"Pedals: idle {idle} must lie in the {throttle} bounds [{lo[t]}, {hi[t]})"
            )
        start = None if brake_start is None else float(brake_start)
        return cls(t, b, idle, float(hi[t]), float(lo[b]), float(hi[b]), start)

    @property
    def braking_from(self) -> float:
        """The brake command where braking begins: ``brake_start``, or ``brake_min``."""
        return self.brake_min if self.brake_start is None else float(self.brake_start)

    def _net(self, u: Any, xp: Any) -> Any:
        """The net pedal ``a [...]`` in ``[-1, 1]`` of planned commands ``u [..., m]`` (a
        float for one numpy command: the MPC's per-step calls, where a ufunc per scalar would
        cost more than the arithmetic)."""
        span_t = self.throttle_max - self.idle
        span_b = self.brake_max - self.brake_min
        if xp is np and u.ndim == 1:
            above = float(u[self.throttle]) - self.idle
            return _up_float(above) / span_t - (float(u[self.brake]) - self.brake_min) / span_b
        a = _up(u[..., self.throttle] - self.idle, xp) / span_t
        return a - (u[..., self.brake] - self.brake_min) / span_b

    def _press(self, u: Any, a: Any, start: float, xp: Any) -> Any:
        """``u [..., m]`` with its pedals pressed for the net pedal ``a [...]``: throttle from
        ``idle`` for ``a > 0``, brake from ``start`` for ``a < 0``, the other released (a new
        array; ``xp`` is ``jnp`` or ``np``)."""
        if xp is np and u.ndim == 1:  # one command, ``a`` a float (as :meth:`_net`)
            a = float(a)
            throttle = self.idle + _up_float(a) * (self.throttle_max - self.idle)
            brake = start + (-a) * (self.brake_max - start) if a < 0.0 else self.brake_min
        else:
            throttle = self.idle + _up(a, xp) * (self.throttle_max - self.idle)
            below = start + _down(a, xp) * (self.brake_max - start)
            brake = xp.where(a < 0.0, below, self.brake_min)
        if xp is jnp:
            return u.at[..., self.throttle].set(throttle).at[..., self.brake].set(brake)
        u = np.array(u, dtype=np.float64)
        u[..., self.throttle], u[..., self.brake] = throttle, brake
        return u

    def command(self, u: Any) -> jax.Array:
        """The pedals the vehicle is sent, and the model sees, for a planned ``u [m]``: the
        net pedal pressed as throttle (``a > 0``) or as brake from ``brake_start`` on
        (``a < 0``, past the dead band), the other pedal released; a net pedal within
        :data:`PEDAL_SNAP` of zero releases both (the brake jumps to ``brake_start`` at the
        switch, so round-off there must not decide). Every kink is one-sided, the throttle
        side owning ``a = 0`` (its slopes are those of ``a > 0``), so that the coasting point,
        where plans rest, has one linearization and not an average of two."""
        u = jnp.asarray(u)
        a = self._net(u, jnp)
        # snapped to zero in value only: the slopes stay those at a = 0
        a = jnp.where(jnp.abs(a) < PEDAL_SNAP, a - jax.lax.stop_gradient(a), a)
        return self._press(u, a, self.braking_from, jnp)

    def command_numpy(self, U: ArrayLike) -> NDArray[np.float64]:
        """:meth:`command` of every row of ``U [..., m]`` in numpy (a copy)."""
        U = np.asarray(U, dtype=np.float64)
        a = self._net(U, np)
        if U.ndim == 1:  # a float (:meth:`_net`)
            a = 0.0 if abs(a) < PEDAL_SNAP else a
        else:
            a = np.where(np.abs(a) < PEDAL_SNAP, 0.0, a)
        return self._press(U, a, self.braking_from, np)

    def planned(self, U: ArrayLike) -> NDArray[np.float64]:
        """The planned commands ``[..., m]`` whose :meth:`command` is the sent ``U [..., m]``
        (the inverse on the pedal line; a brake inside the dead band reads as released):
        what the problem compares the next plan's first command with (``u_prev``)."""
        U = np.asarray(U, dtype=np.float64)
        start = self.braking_from
        if U.ndim == 1:  # one command: floats (as :meth:`_net`)
            b, above = float(U[self.brake]), float(U[self.throttle]) - self.idle
            if b > start:
                a = -(b - start) / (self.brake_max - start)
            else:  # NaN stays NaN (released below), as np.maximum
                a = (0.0 if above < 0.0 else above) / (self.throttle_max - self.idle)
            return self._press(U, a, self.brake_min, np)
        brake = np.maximum(U[..., self.brake] - start, 0.0) / (self.brake_max - start)
        brake = np.where(U[..., self.brake] > start, brake, 0.0)
        throttle = np.maximum(U[..., self.throttle] - self.idle, 0.0) / (
            self.throttle_max - self.idle
        )
        return self._press(U, np.where(brake > 0.0, -brake, throttle), self.brake_min, np)

    def project(self, u: Any) -> jax.Array:
        """``u [m]`` with its two pedals replaced by the net pedal's, as planned commands: on
        the pedal line, linear in the net pedal (module docstring; one-sided kinks as
        :meth:`command`)."""
        u = jnp.asarray(u)
        return self._press(u, self._net(u, jnp), self.brake_min, jnp)

    def overlap_cost(self, u: Any) -> jax.Array:
        """``overlap_weight |u - project(u)|^2`` over the two pedals of ``u [m]``, scalar."""
        u = jnp.asarray(u)
        d = u - self.project(u)
        return self.overlap_weight * (d[self.throttle] ** 2 + d[self.brake] ** 2)

    def project_numpy(self, U: ArrayLike) -> NDArray[np.float64]:
        """:meth:`project` of every row of ``U [..., m]`` in numpy (a copy)."""
        U = np.asarray(U, dtype=np.float64)
        return self._press(U, self._net(U, np), self.brake_min, np)


def _up(x: Any, xp: Any) -> Any:
    """``max(x, 0)`` with the slope 1 at ``x = 0`` (and 0 for NaN: ``where`` picks 0)."""
    return xp.where(x >= 0.0, x, 0.0)


def _up_float(x: float) -> float:
    """:func:`_up` of a float (0 for NaN)."""
    return x if x >= 0.0 else 0.0


def _down(x: Any, xp: Any) -> Any:
    """``max(-x, 0)`` with the slope 0 at ``x = 0``."""
    return xp.where(x < 0.0, -x, 0.0)


# --------------------------------------------------------------------------------------------
# Vehicle geometry: how the learned model's states move the vehicle
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Kinematics:
    """Vehicle part of ``psi``: its names, one step, and the yaw rate it implies."""

    vehicle: str
    state_names: tuple[str, ...]  # vehicle states in psi (after the six errors)
    model_dim: int  # n_m, the learned model's state size
    control_names: tuple[str, ...]
    step: Callable[[jax.Array, jax.Array, Any], jax.Array]  # (vs, u, model_params) -> vs'
    model_step: ModelStep
    yaw_rate: Callable[[jax.Array], jax.Array]  # vs -> omega
    needs_steer: bool
    # what a compiled backend (ilqr_numba) keys on: the family and its geometry numbers
    family: str = "custom"  # "bicycle", "unicycle", "single-track", or one only JAX knows
    wheelbase: float = math.nan  # bicycle: L, m
    max_steer: float = math.nan  # bicycle: steering-angle limit, rad
    # index in vs of the body's lateral velocity v_y (single-track: it moves the tracked
    # point sideways like the lever term b * yaw); None: no lateral velocity state
    lateral_index: int | None = None
    dt: float = math.nan  # bicycle: period of the steering-angle integration, s


def _bicycle_kinematics(
    vehicle: str,
    model_step: ModelStep,
    control_names: tuple[str, ...],
    wheelbase: float,
    dt: float,
    max_steer: float,
) -> _Kinematics:
    def step(vs: jax.Array, u: jax.Array, model_params: Any) -> jax.Array:
        xm_next = jnp.asarray(model_step(vs[:2], u, model_params))
        phi_next = jnp.clip(vs[2] + vs[1] * dt, -max_steer, max_steer)
        return jnp.concatenate([xm_next, phi_next[None]])

    def yaw_rate(vs: jax.Array) -> jax.Array:
        return vs[0] * jnp.tan(vs[2]) / wheelbase

    return _Kinematics(
        vehicle,
        ("v", "phi_dot", "phi"),
        2,
        control_names,
        step,
        model_step,
        yaw_rate,
        needs_steer=True,
        family="bicycle",
        wheelbase=wheelbase,
        max_steer=max_steer,
        dt=dt,
    )


def _unicycle_kinematics(
    vehicle: str, model_step: ModelStep, control_names: tuple[str, ...]
) -> _Kinematics:
    def step(vs: jax.Array, u: jax.Array, model_params: Any) -> jax.Array:
        return jnp.asarray(model_step(vs, u, model_params))

    def yaw_rate(vs: jax.Array) -> jax.Array:
        return vs[1]

    return _Kinematics(
        vehicle,
        ("v", "w"),
        2,
        control_names,
        step,
        model_step,
        yaw_rate,
        needs_steer=False,
        family="unicycle",
    )


def _single_track_kinematics(
    vehicle: str, model_step: ModelStep, control_names: tuple[str, ...]
) -> _Kinematics:
    def step(vs: jax.Array, u: jax.Array, model_params: Any) -> jax.Array:
        return jnp.asarray(model_step(vs, u, model_params))

    def yaw_rate(vs: jax.Array) -> jax.Array:
        return vs[2]

    return _Kinematics(
        vehicle,
        ("v", "vy", "w"),
        3,
        control_names,
        step,
        model_step,
        yaw_rate,
        needs_steer=False,
        family="single-track",
        lateral_index=1,
    )


def _interp(x: jax.Array, xp: jax.Array, *fps: jax.Array) -> tuple[jax.Array, ...]:
    """``jnp.interp(x, xp, fp)`` for each ``fp [K]`` at one scalar ``x``, with one search.

    Same values and derivatives as ``jnp.interp`` (linear between the knots ``xp [K]``,
    strictly increasing; constant beyond the ends). The knot is found by comparing ``x`` with
    all ``K`` knots at once (``searchsorted(method="compare_all")``): one fused reduction
    instead of ``jnp.interp``'s binary-search loop, which costs a nested loop per call inside
    the solver's scans (measured 2-3x slower rollouts for K = 128).
    """
    K = xp.shape[0]
    i = jnp.clip(jnp.searchsorted(xp, x, side="right", method="compare_all") - 1, 0, K - 2)
    x0, x1 = xp[i], xp[i + 1]
    w = jnp.clip((x - x0) / (x1 - x0), 0.0, 1.0)
    return tuple(fp[i] + w * (fp[i + 1] - fp[i]) for fp in fps)


def _side_velocity(kin: _Kinematics, vs: jax.Array, b: Any, yaw: jax.Array) -> jax.Array:
    """Lateral velocity of the tracked point in the body frame: ``b yaw`` (the lever) plus the
    body's own ``v_y`` where the kinematics carry it (single-track)."""
    if kin.lateral_index is None:
        return b * yaw
    return vs[kin.lateral_index] + b * yaw


def _frenet_denominator(z: jax.Array) -> jax.Array:
    return jnp.maximum(z, FRENET_MIN_DENOMINATOR)


def _propagate(
    kin: _Kinematics, frenet: bool, smooth: bool, dt: float
) -> Callable[[jax.Array, jax.Array, Any, Any], jax.Array]:
    """Build ``gamma``: ``(psi [n], u [m], t, params) -> psi_next [n]`` (module docstring)."""
    nv = len(kin.state_names)
    i_s = 6 + nv

    def dynamics(x: jax.Array, u: jax.Array, t: Any, params: Any) -> jax.Array:
        del t  # time-invariant: the reference enters through s and params
        x = jnp.asarray(x)
        u = jnp.asarray(u)
        d, th, ve, dd, dth = x[0], x[1], x[2], x[3], x[4]
        vs = x[6:i_s]
        vs_next = kin.step(vs, u, params["model"])
        v, v_next = vs[0], vs_next[0]
        accel = (v_next - v) / dt
        b = params["lever"]
        yaw, yaw_next = kin.yaw_rate(vs), kin.yaw_rate(vs_next)
        if kin.family == "bicycle":  # the measured over the kinematic yaw rate (make_params)
            g = params.get("yaw_gain", 1.0)
            yaw, yaw_next = g * yaw, g * yaw_next
        side, side_next = _side_velocity(kin, vs, b, yaw), _side_velocity(kin, vs_next, b, yaw_next)
        d_next = d + dd * dt
        th_next = wrap_angle(th + dth * dt)
        dd_next = v_next * jnp.sin(th_next) + side_next * jnp.cos(th_next)
        tail = []
        if frenet:
            s = x[i_s]
            ref_s = params["ref_s"]
            kappa, vr = _interp(s, ref_s, params["ref_curvature"], params["ref_speed"])
            along = v * jnp.cos(th) - side * jnp.sin(th)
            s_next = s + along / _frenet_denominator(1.0 - kappa * d) * dt
            kappa_next, vr_next = _interp(
                s_next, ref_s, params["ref_curvature"], params["ref_speed"]
            )
            dvr = vr_next - vr
            ve_next = ve + (v_next - v) - dvr
            dve_next = accel - dvr / dt
            along_next = v_next * jnp.cos(th_next) - side_next * jnp.sin(th_next)
            s_dot_next = along_next / _frenet_denominator(1.0 - kappa_next * d_next)
            dth_next = yaw_next - kappa_next * s_dot_next
            tail.append(s_next[None])
        else:
            ve_next = ve + accel * dt
            dve_next = accel
            dth_next = yaw_next
        if smooth:
            tail.append(u)
        errors = jnp.stack([d_next, th_next, ve_next, dd_next, dth_next, dve_next])
        return jnp.concatenate([errors, vs_next, *tail])

    return dynamics


def _costs(
    smooth: bool, i_u: int, m: int, pedals: Pedals | None = None
) -> tuple[Callable[..., jax.Array], Callable[..., jax.Array]]:
    def errors(x: jax.Array) -> jax.Array:
        return jnp.concatenate([x[:1], wrap_angle(x[1:2]), x[2:6]])

    def cost(x: jax.Array, u: jax.Array, t: Any, params: Any) -> jax.Array:
        """``e^T A e + u^T B u [+ du^T B_rate du]``; x ``[n]``, u ``[m]``, scalar."""
        del t
        x = jnp.asarray(x)
        u = jnp.asarray(u)
        e = errors(x)
        c = jnp.sum(params["q"] * e * e) + jnp.sum(params["r"] * u * u)
        if smooth:
            du = u - x[i_u : i_u + m]
            c = c + jnp.sum(params["r_rate"] * du * du)
        if pedals is not None:
            c = c + pedals.overlap_cost(u)
        return c

    def terminal_cost(x: jax.Array, params: Any) -> jax.Array:
        """``terminal_scale * e^T A e``; x ``[n]``, scalar."""
        e = errors(jnp.asarray(x))
        return jnp.sum(params["q_terminal"] * e * e)

    return cost, terminal_cost


# --------------------------------------------------------------------------------------------
# The problem
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TrackingProblem:
    """One vehicle's error-state tracking problem, ready for ``ilqr.solve``.

    Use: ``params = problem.make_params(window, model_params)`` and
    ``x0 = problem.error_state(pose, model_state, projection, ...)`` every MPC step, then
    ``ilqr.solve(problem.dynamics, problem.cost, problem.terminal_cost, x0, U0, params,
    problem.lower, problem.upper)``.

    Attributes:
        vehicle: the vehicle's name.
        formulation: ``"paper"`` or ``"frenet"``.
        dynamics: ``gamma(x [n], u [m], t, params) -> x_next [n]``.
        cost: ``(x [n], u [m], t, params) -> scalar``.
        terminal_cost: ``(x [n], params) -> scalar``.
        n: state size (see the module docstring's table).
        m: command size.
        lower: command lower bounds ``[m]``.
        upper: command upper bounds ``[m]``.
        state_names: names of the entries of ``psi``, ``n`` of them.
        control_names: names of the commands, ``m`` of them.
        dt: control period, s.
        horizon_points: ``K``, rows of the reference window that ``make_params`` takes.
        weights: the default cost weights (copied into ``params``).
        pedals: the throttle and brake the propagation projects to one net pedal (module
            docstring, "Pedals"), or None: the commands reach the model as they are. The MPC
            emits ``pedals.project_numpy(u)``.
    """

    vehicle: str
    formulation: str
    dynamics: Callable[[Any, Any, Any, Any], jax.Array]
    cost: Callable[[Any, Any, Any, Any], jax.Array]
    terminal_cost: Callable[[Any, Any], jax.Array]
    n: int
    m: int
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    dt: float
    horizon_points: int
    weights: TrackingWeights
    _kinematics: _Kinematics = field(repr=False)
    pedals: Pedals | None = None

    def index(self, name: str) -> int:
        """Position of the entry ``name`` in ``psi``; ValueError naming the known ones."""
        if name not in self.state_names:
            raise ValueError(f"{self.vehicle}: no state {name!r}; states are {self.state_names}")
        return self.state_names.index(name)

    def make_params(
        self,
        ref_window: Any,
        model_params: Any,
        *,
        weights: TrackingWeights | None = None,
        check: bool = True,
        lever: Any = 0.0,
        yaw_gain: Any = 1.0,
    ) -> dict[str, Any]:
        """The ``params`` pytree for one solve (fixed shapes: no retrace between MPC steps).

        Args:
            ref_window: the reference over the horizon, starting at the current projection:
                a ``[K, 6]`` table with columns ``(s, x, y, heading, curvature, speed)``, or a
                mapping/object with ``s``, ``curvature``, ``speed`` arrays ``[K]``. ``s``
                increases strictly, in the coordinate of ``error_state``'s ``s``; it should
                reach past the horizon's travel (beyond its ends ``kappa`` and ``v_ref`` are
                held constant).
            model_params: the learned model's parameters, passed to ``model_step`` unchanged.
            weights: cost weights; default ``self.weights``. Their ``control_rate`` must be set
                (or not) as when the problem was built, since it shapes the state.
            check: validate the window and the model's output shape (needs concrete arrays;
                pass False under ``jit``; the model check traces ``model_step`` once, so an
                MPC may check on its first step only).
            lever: ``b`` in m, the tracked point's lateral velocity per unit yaw rate (the
                state estimator's lever, ``estimate.PoseFilter.lever``; module docstring).
            yaw_gain: the kinematic bicycle's yaw rate ``v tan(phi) / L`` is scaled by it: the
                vehicle's measured yaw rate over the kinematic one (below 1: it turns less
                than its geometry says, as a car understeers at high lateral acceleration;
                ``adaptation.YawGain`` estimates it online). Default 1: the geometry. Other
                families learn their yaw rate and ignore it.

        Returns:
            ``{"model", "ref_s" [K], "ref_curvature" [K], "ref_speed" [K], "q" [6],
            "q_terminal" [6], "r" [m], "r_rate" [m], "lever" [], "yaw_gain" []}`` (``r_rate``
            zeros without a rate penalty). A ``params`` without ``yaw_gain`` reads as 1.

        Raises:
            ValueError: a window of the wrong size, non-finite, with non-increasing ``s`` or
                negative speed; a model whose output is not ``[n_m]``; weights that do not fit.
        """
        s, kappa, speed = _window_columns(ref_window)
        w = self.weights if weights is None else weights
        if not isinstance(w, TrackingWeights):
            raise ValueError(f"weights must be a TrackingWeights, got {type(w).__name__}")
        _check_weights_fit(w, self.m, self.vehicle)
        if w.smooth != self.weights.smooth:
            raise ValueError(
                f"{self.vehicle}: weights.control_rate must be "
                f"{'set' if self.weights.smooth else 'None'} as when the problem was built "
                "(it decides whether the state carries u_prev)"
            )
        if check and not _is_traced(s, kappa, speed):
            _check_window(s, kappa, speed, self.horizon_points)
            kin = self._kinematics
            try:
                out = jax.eval_shape(
                    kin.model_step,
                    jax.ShapeDtypeStruct((kin.model_dim,), jnp.float64),
                    jax.ShapeDtypeStruct((self.m,), jnp.float64),
                    model_params,
                )
            except Exception as exc:
                raise ValueError(
                    f"{self.vehicle}: model_step fails on a state [{kin.model_dim}] and a command "
                    f"[{self.m}] with these model_params: {exc}"
                ) from exc
            shape = getattr(out, "shape", None)
            if shape != (kin.model_dim,):
                raise ValueError(
                    f"{self.vehicle}: model_step must return the next model state "
                    f"[{kin.model_dim}] {kin.state_names[: kin.model_dim]}, got shape {shape}"
                )
        if check and not _is_traced(yaw_gain):
            g = float(np.asarray(yaw_gain))
            if not (math.isfinite(g) and g > 0.0):
                raise ValueError(f"{self.vehicle}: yaw_gain must be finite and > 0, got {g!r}")
        q = jnp.asarray(w.error_diagonal)
        rate = w.control_rate if w.control_rate is not None else (0.0,) * self.m
        return {
            "model": model_params,
            "ref_s": jnp.asarray(s, dtype=jnp.float64),
            "ref_curvature": jnp.asarray(kappa, dtype=jnp.float64),
            "ref_speed": jnp.asarray(speed, dtype=jnp.float64),
            "q": q,
            "q_terminal": q * w.terminal_scale,
            "r": jnp.asarray(w.control, dtype=jnp.float64),
            "r_rate": jnp.asarray(rate, dtype=jnp.float64),
            "lever": jnp.asarray(lever, dtype=jnp.float64),
            "yaw_gain": jnp.asarray(yaw_gain, dtype=jnp.float64),
        }

    def error_state(
        self,
        pose: ArrayLike,
        model_state: ArrayLike,
        projection: Any,
        *,
        steer: ArrayLike | None = None,
        accel: ArrayLike = 0.0,
        u_prev: ArrayLike | None = None,
        lever: ArrayLike = 0.0,
        yaw_gain: ArrayLike = 1.0,
    ) -> jax.Array:
        """The initial error state ``psi_0 [n]`` from a pose and its projection on the path.

        Traceable (jnp only): the MPC may jit it.

        Args:
            pose: ``(x, y, theta)`` of the vehicle, m and rad.
            model_state: the learned model's state ``[n_m]``: GEM ``(v, phi_dot)``, Warthog
                ``(v, w)``.
            projection: the foot point on the path: a :class:`PathPoint`, a
                ``reference.Projection`` (``x_ref, y_ref, heading_ref`` are read), or any
                mapping/object with ``x, y, heading, curvature, speed`` and (frenet) ``s``.
                ``d_e`` and ``theta_e`` are computed here from the pose and the foot point.
            steer: GEM road-wheel angle ``phi`` (rad); required for the GEM, refused for the
                Warthog.
            accel: current ``v_e_dot`` estimate (e.g. ``(v - v_prev) / dt``), default 0.
            u_prev: the command applied last ``[m]``; required when the weights carry a
                control-rate penalty.
            lever: ``b`` in m (as in :meth:`make_params`; pass the same value).
            yaw_gain: as in :meth:`make_params` (pass the same value).

        Returns:
            ``psi_0`` with ``d_e`` positive left of the path and ``theta_e`` in (-pi, pi].

        Raises:
            ValueError: missing ``steer`` / ``u_prev``, wrong shapes, a projection without the
                fields named above.
        """
        kin = self._kinematics
        pose = jnp.asarray(pose, dtype=jnp.float64)
        xm = jnp.asarray(model_state, dtype=jnp.float64)
        if pose.shape != (3,):
            raise ValueError(f"{self.vehicle}: pose must be (x, y, theta), got shape {pose.shape}")
        if xm.shape != (kin.model_dim,):
            raise ValueError(
                f"{self.vehicle}: model_state must have shape ({kin.model_dim},) for "
                f"{kin.state_names[: kin.model_dim]}, got {xm.shape}"
            )
        if kin.needs_steer:
            if steer is None:
                raise ValueError(f"{self.vehicle}: error_state needs the steering angle 'steer'")
            vs = jnp.concatenate([xm, jnp.asarray(steer, dtype=jnp.float64).reshape(1)])
        else:
            if steer is not None:
                raise ValueError(f"{self.vehicle}: has no steering angle; pass steer=None")
            vs = xm
        what = "projection"
        xr, yr, h, kappa, vr = (
            jnp.asarray(_get_any(projection, k, what), dtype=jnp.float64)
            for k in (
                ("x", "x_ref"),
                ("y", "y_ref"),
                ("heading", "heading_ref"),
                ("curvature",),
                ("speed",),
            )
        )
        dx, dy = pose[0] - xr, pose[1] - yr
        d = -jnp.sin(h) * dx + jnp.cos(h) * dy
        th = wrap_angle(pose[2] - h)
        v = vs[0]
        b = jnp.asarray(lever, dtype=jnp.float64)
        yaw = kin.yaw_rate(vs)
        if kin.family == "bicycle":
            yaw = jnp.asarray(yaw_gain, dtype=jnp.float64) * yaw
        side = _side_velocity(kin, vs, b, yaw)
        if self.formulation == "frenet":
            along = v * jnp.cos(th) - side * jnp.sin(th)
            s_dot = along / _frenet_denominator(1.0 - kappa * d)
            dth = yaw - kappa * s_dot
        else:
            dth = yaw
        dd = v * jnp.sin(th) + side * jnp.cos(th)
        errors = jnp.stack([d, th, v - vr, dd, dth, jnp.asarray(accel, dtype=jnp.float64)])
        parts = [errors, vs]
        if self.formulation == "frenet":
            parts.append(jnp.asarray(_get(projection, "s", what), dtype=jnp.float64).reshape(1))
        if self.weights.smooth:
            if u_prev is None:
                raise ValueError(
                    f"{self.vehicle}: the weights penalize the control rate; error_state needs "
                    "u_prev (the command applied last)"
                )
            up = jnp.asarray(u_prev, dtype=jnp.float64)
            if up.shape != (self.m,):
                raise ValueError(
                    f"{self.vehicle}: u_prev must have shape ({self.m},), got {up.shape}"
                )
            parts.append(up)
        return jnp.concatenate(parts)


def rollout(problem: TrackingProblem, x0: ArrayLike, U: ArrayLike, params: Any) -> jax.Array:
    """Propagate ``gamma`` from ``x0 [n]`` under ``U [N, m]``; returns ``X [N+1, n]``."""
    U = jnp.asarray(U, dtype=jnp.float64)

    def body(x: jax.Array, tu: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        t, u = tu
        x_next = problem.dynamics(x, u, t, params)
        return x_next, x_next

    x0 = jnp.asarray(x0, dtype=jnp.float64)
    _, X = jax.lax.scan(body, x0, (jnp.arange(U.shape[0]), U))
    return jnp.concatenate([x0[None], X])


# --------------------------------------------------------------------------------------------
# Builders
# --------------------------------------------------------------------------------------------


def _check_weights_fit(w: TrackingWeights, m: int, vehicle: str) -> None:
    if len(w.control) != m:
        raise ValueError(
            f"{vehicle}: weights.control has {len(w.control)} entries, the vehicle has {m} commands"
        )


def _check_bounds(bounds: Any, m: int, vehicle: str) -> tuple[NDArray, NDArray]:
    try:
        lower, upper = bounds
    except (TypeError, ValueError):
        raise ValueError(
            f"{vehicle}: bounds must be (lower [m], upper [m]), got {bounds!r}"
        ) from None
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    for name, b in (("lower", lo), ("upper", hi)):
        if b.shape != (m,):
            raise ValueError(f"{vehicle}: bounds {name} must have shape ({m},), got {b.shape}")
        if not np.all(np.isfinite(b)):
            raise ValueError(f"{vehicle}: bounds {name} must be finite, got {b.tolist()}")
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{vehicle}: bounds lower > upper for command {i} ({lo[i]} > {hi[i]})")
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


def _check_positive(name: str, value: Any, vehicle: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{vehicle}: {name} must be a positive number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{vehicle}: {name} must be positive and finite, got {value!r}")
    return v


def _build(
    kin: _Kinematics,
    dt: float,
    horizon_points: Any,
    formulation: str,
    weights: TrackingWeights,
    bounds: Any,
    pedals: Pedals | None = None,
) -> TrackingProblem:
    vehicle = kin.vehicle
    if formulation not in FORMULATIONS:
        raise ValueError(
            f"{vehicle}: formulation must be one of {FORMULATIONS}, got {formulation!r}"
        )
    if isinstance(horizon_points, bool) or not isinstance(horizon_points, (int, np.integer)):
        raise ValueError(f"{vehicle}: horizon_points must be an integer, got {horizon_points!r}")
    if horizon_points < 2:
        raise ValueError(f"{vehicle}: horizon_points must be >= 2, got {horizon_points}")
    if not isinstance(weights, TrackingWeights):
        raise ValueError(
            f"{vehicle}: weights must be a TrackingWeights, got {type(weights).__name__}"
        )
    m = len(kin.control_names)
    _check_weights_fit(weights, m, vehicle)
    lo, hi = _check_bounds(bounds, m, vehicle)
    if pedals is not None:  # the throttle is planned from its released value up
        kin = _with_pedals(kin, _check_pedals(pedals, lo, hi, vehicle))
        lo = lo.copy()
        lo[pedals.throttle] = pedals.idle
        lo.setflags(write=False)
    frenet = formulation == "frenet"
    smooth = weights.smooth
    names = ERROR_NAMES + kin.state_names + (("s",) if frenet else ())
    i_u = len(names)
    if smooth:
        names = names + tuple(f"u_prev_{c}" for c in kin.control_names)
    cost, terminal_cost = _costs(smooth, i_u, m, pedals)
    return TrackingProblem(
        vehicle=vehicle,
        formulation=formulation,
        dynamics=_propagate(kin, frenet, smooth, dt),
        cost=cost,
        terminal_cost=terminal_cost,
        n=len(names),
        m=m,
        lower=lo,
        upper=hi,
        state_names=names,
        control_names=kin.control_names,
        dt=dt,
        horizon_points=int(horizon_points),
        weights=weights,
        _kinematics=kin,
        pedals=pedals,
    )


def _check_pedals(pedals: Any, lo: NDArray, hi: NDArray, vehicle: str) -> Pedals:
    if not isinstance(pedals, Pedals):
        raise ValueError(f"{vehicle}: pedals must be a Pedals, got {type(pedals).__name__}")
    m = lo.shape[0]
    t, b = pedals.throttle, pedals.brake
    if max(t, b) >= m:
        raise ValueError(f"{vehicle}: pedals index {max(t, b)} outside the {m} commands")
    if not (lo[t] <= pedals.idle and pedals.throttle_max <= hi[t]):
        raise ValueError(
            f"{vehicle}: pedals idle {pedals.idle} .. throttle_max {pedals.throttle_max} must "
            f"lie within the throttle bounds [{lo[t]}, {hi[t]}]"
        )
    if not (lo[b] <= pedals.brake_min and pedals.brake_max <= hi[b]):  # brake_start: inside
        raise ValueError(
            f"{vehicle}: pedals brake {pedals.brake_min} .. {pedals.brake_max} must lie within "
            f"the brake bounds [{lo[b]}, {hi[b]}]"
        )
    return pedals


def _with_pedals(kin: _Kinematics, pedals: Pedals) -> _Kinematics:
    """``kin`` whose step feeds the model the pedals the vehicle is sent."""
    inner = kin.step

    def step(vs: jax.Array, u: jax.Array, model_params: Any) -> jax.Array:
        return inner(vs, pedals.command(u), model_params)

    return dataclasses.replace(kin, step=step)


def _check_common(
    model_step: Any, vehicle: str, dt: Any, control_names: Sequence[str]
) -> tuple[float, tuple[str, ...]]:
    """What every problem builder checks first: a callable model, ``dt > 0``, distinct
    command names; returns ``(dt, control_names)``."""
    if not callable(model_step):
        raise ValueError(f"{vehicle}: model_step must be callable, got {model_step!r}")
    names = tuple(str(n) for n in control_names)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"{vehicle}: control_names must be distinct names, got {names}")
    return _check_positive("dt", dt, vehicle), names


def bicycle_problem(
    model_step: ModelStep,
    *,
    vehicle: str,
    control_names: Sequence[str],
    bounds: tuple[Sequence[float], Sequence[float]],
    weights: TrackingWeights,
    wheelbase: float,
    max_steer: float,
    dt: float,
    horizon_points: int,
    formulation: str = "frenet",
    pedals: Pedals | None = None,
) -> TrackingProblem:
    """The error-state tracking problem of a steered car (kinematic bicycle geometry) whose
    learned model gives ``(v, phi_dot)``, speed and steering-angle rate (the GEM's).

    Args:
        model_step: learned ``(v, phi_dot)`` step, ``(xm [2], u [m], model_params) -> [2]``.
        vehicle, control_names, bounds, weights, dt, horizon_points, formulation, pedals: as
            in :func:`unicycle_problem`.
        wheelbase: ``L``, m (> 0).
        max_steer: road-wheel angle limit for ``phi``, rad (> 0).

    Returns:
        the :class:`TrackingProblem` (``n`` = 9 paper, 10 frenet, plus ``m`` with a rate
        penalty).

    Raises:
        ValueError: naming the bad parameter.
    """
    dt, names = _check_common(model_step, vehicle, dt, control_names)
    L = _check_positive("wheelbase", wheelbase, vehicle)
    max_steer = _check_positive("max_steer", max_steer, vehicle)
    kin = _bicycle_kinematics(vehicle, model_step, names, L, dt, max_steer)
    return _build(kin, dt, horizon_points, formulation, weights, bounds, pedals)


def unicycle_problem(
    model_step: ModelStep,
    *,
    vehicle: str,
    control_names: Sequence[str],
    bounds: tuple[Sequence[float], Sequence[float]],
    weights: TrackingWeights,
    dt: float,
    horizon_points: int,
    formulation: str = "frenet",
    pedals: Pedals | None = None,
) -> TrackingProblem:
    """The error-state tracking problem of a vehicle whose learned model gives ``(v, w)``,
    speed and yaw rate directly (unicycle geometry: a skid-steer robot, or any vehicle behind a
    velocity controller).

    The paper gives no formulation for the Warthog; this one is the bicycle's with the unicycle
    in place of the bicycle: the yaw rate is ``w`` (module docstring).

    Args:
        model_step: learned ``(v, w)`` step, ``(xm [2], u [m], model_params) -> [2]``.
        vehicle: the vehicle's name (in messages and ``TrackingProblem.vehicle``).
        control_names: the commands ``[m]``.
        bounds: ``(lower [m], upper [m])`` of the commands.
        weights: cost weights (``control`` has ``m`` entries).
        dt: control period, s (> 0).
        horizon_points: ``K``, rows of the reference window passed to ``make_params``.
        formulation: ``"frenet"`` (default) or ``"paper"``.
        pedals: a throttle and brake never pressed together (:class:`Pedals`), or None.

    Returns:
        the :class:`TrackingProblem` (``n`` = 8 paper, 9 frenet, plus ``m`` with a rate
        penalty).

    Raises:
        ValueError: naming the bad parameter.
    """
    dt, names = _check_common(model_step, vehicle, dt, control_names)
    kin = _unicycle_kinematics(vehicle, model_step, names)
    return _build(kin, dt, horizon_points, formulation, weights, bounds, pedals)


def single_track_problem(
    model_step: ModelStep,
    *,
    vehicle: str,
    control_names: Sequence[str],
    bounds: tuple[Sequence[float], Sequence[float]],
    weights: TrackingWeights,
    dt: float,
    horizon_points: int,
    formulation: str = "frenet",
    pedals: Pedals | None = None,
) -> TrackingProblem:
    """The error-state tracking problem of a car with lateral slip (dynamic single track)
    whose learned model gives ``(v, vy, w)``: body-frame longitudinal and lateral velocity of
    the tracked point (m/s, ``vy`` positive to the left) and yaw rate (rad/s).

    The same propagation as the unicycle's with ``v = v_x`` and the lateral velocity entering
    the path kinematics as the lever term does (module docstring): ``d_e_dot = v sin(theta_e)
    + (vy + b w) cos(theta_e)``, ``s_dot = (v cos(theta_e) - (vy + b w) sin(theta_e)) / D(1 -
    kappa d_e)``; ``theta_e`` is the heading error of the body axis (not of the velocity).

    Args:
        model_step: learned ``(v, vy, w)`` step, ``(xm [3], u [m], model_params) -> [3]``.
        vehicle, control_names, bounds, weights, dt, horizon_points, formulation, pedals: as
            in :func:`unicycle_problem` (the commands e.g. throttle, brake, steering angle).

    Returns:
        the :class:`TrackingProblem` (``n`` = 9 paper, 10 frenet, plus ``m`` with a rate
        penalty).

    Raises:
        ValueError: naming the bad parameter.
    """
    dt, names = _check_common(model_step, vehicle, dt, control_names)
    kin = _single_track_kinematics(vehicle, model_step, names)
    return _build(kin, dt, horizon_points, formulation, weights, bounds, pedals)
