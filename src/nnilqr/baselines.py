"""Classical path-tracking baselines on the controller interface of ``mpc.py``.

Every baseline is a :class:`~nnilqr.mpc.Controller` (``spec``, ``name``, ``reset()``,
``step(obs) -> (u [m], StepRecord)``), so ``sim.run`` and the CLI drive them exactly as they
drive the iLQR MPC:

- GEM (``u = (throttle, brake, steer_rate_cmd) [3]``):
    * ``"pure-pursuit"`` -- geometric pure pursuit about the rear axle, look-ahead scheduled
      with speed ``L_d = clip(k v + L_min, L_min, L_max)``, ``delta = atan(2 L sin(alpha) /
      l_d)``;
    * ``"stanley"`` -- Stanley about the front axle, ``delta = -theta_e - atan(k e / (k_soft +
      v))`` (cross-track left positive);
    * ``"lqr"`` -- discrete LQR on the kinematic error state ``(e, de, theta_e, dtheta_e,
      v_e)`` with inputs (road-wheel angle offset, acceleration), re-linearised every step at the
      current speed and path curvature (the gains are cached per linearisation point rounded
      to 0.25 m/s and 0.001 1/m, :class:`GainCache`; the Riccati equation is solved by
      doubling, :func:`solve_dare`, about 1 ms).
  Each gives a target road-wheel angle; :class:`SteerLoop` turns it into a rate command
  ``clip(gain (delta* - delta), +-rate_max)`` within the +-60 deg/s bound. Speed: a PID on
  ``v_ref - v`` gives an acceleration demand that :class:`GemSpeedLoop` maps to throttle OR
  brake (never both), past the pedals' dead bands, with a switching hysteresis (no chattering)
  and conditional-integration anti-windup.
- Warthog (``u = (v_cmd, w_cmd) [2]``):
    * ``"pure-pursuit"`` -- curvature pure pursuit ``w = v kappa_pp``, ``kappa_pp = 2 sin(alpha)
      / L_d``;
    * ``"lqr"`` -- discrete LQR on ``(e, theta_e, v_e)`` with inputs (speed-command offset,
      yaw-rate offset), re-linearised every step.
  Both send ``v_cmd = v_ref + PI`` and a yaw-rate demand through :class:`WarthogLoops`: the
  skid-steer plant turns far less than commanded (measured w / w_cmd about 0.45-0.5 at 3 m/s on
  asphalt), so the yaw-rate demand is scaled by a feed-forward gain and closed with a PI on the
  measured yaw rate.
  Stanley is a front-axle law for a steered car; it is not defined for the skid-steer Warthog.

Safety, the same semantics as the MPC: a non-finite observation (or a GEM observation without
the steering angle) gives a command one safe-stop step toward ``spec.safe_command``
(:func:`~nnilqr.vehicles.base.safe_stop_command`); after ``SafetyConfig.max_invalid``
consecutive invalid observations, when the vehicle is off the path (|cross-track| or
|heading error| past the limits), or when the pose has stopped changing while the vehicle
moves (``"stale_pose"``), a safe stop is latched until :meth:`reset`, or, with
``SafetyConfig.resume``, until its cause has been gone ``resume_after`` s
(:class:`~nnilqr.mpc.SafeStopGuard`, the MPC's rule). Every command passes through
:func:`~nnilqr.vehicles.base.sanitize_command`: finite, within the bounds.

Tuning (once, never per track, 2026-12-13): every parameter set below was tuned by a small
grid search on ONE track per vehicle, in closed loop on the real plant (``GemPlant()``,
``WarthogPlant()`` on asphalt) with the default sensors and estimator (``sim.SimConfig()``,
seed 0): GEM a counter-clockwise circle of radius 20 m at 8 m/s, Warthog a counter-clockwise
circle of radius 10 m at 3 m/s, both ``Reference.from_xy`` of 200 points, ``closed=True``, one
lap from rest. Order: GEM pure pursuit's look-ahead (objective: TRUE average cross-track error,
ACE, of a completed lap with no safe stop), then the GEM speed loop by the average speed error
(AVE) on the same runs, then Stanley's and LQR's gains with that speed loop (ACE); Warthog pure
pursuit's look-ahead with two yaw-loop settings, then the Warthog LQR weights (ACE). 50 runs in
all. The grids, the chosen values and the ranges seen are in each dataclass's docstring.
Under the VN-300-like GNSS offset, softer gains won nearly everywhere (several choices sit
on a grid edge): tight gains chase the position noise.

Parameter files: :func:`load_params` reads a baseline's parameters from TOML (``[params]``,
the ``<controller>.toml`` that ``nnilqr tune`` writes), keeping these defaults for the keys
left out.

Shapes: pose ``[3]`` (x, y, heading); GEM model state ``[2]`` (v, steer_rate), Warthog ``[2]``
(v, w); commands ``[m]``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from nnilqr import vehicles
from nnilqr.mpc import Controller, Observation, SafeStopGuard, StartupWait, StepRecord
from nnilqr.reference import PathError, Reference, progress_window, wrap_angle
from nnilqr.vehicles import gem as gem_vehicle
from nnilqr.vehicles import warthog as warthog_vehicle
from nnilqr.vehicles.base import VehicleSpec, safe_stop_command, sanitize_command
from nnilqr.vehicles.definition import VehicleDef

#: baseline names accepted by :func:`make_baseline`
BASELINES: tuple[str, ...] = ("pure-pursuit", "stanley", "lqr")
#: command interfaces (``VehicleDef.command_interface``) each baseline has a control law for:
#: "twist" is a skid-steer / velocity-commanded vehicle (the Warthog's classes),
#: "pedals-steer-rate" a car with throttle, brake and a steering-rate command (the GEM's);
#: Stanley is a front-axle law, so it needs a steered car
SUPPORTED: dict[str, tuple[str, ...]] = {
    "pure-pursuit": ("pedals-steer-rate", "twist"),
    "stanley": ("pedals-steer-rate",),
    "lqr": ("pedals-steer-rate", "twist"),
}

_GEM_DEFAULTS = gem_vehicle.GemParams()


# ---------------------------------------------------------------------------- validation
def _check_number(
    owner: str, name: str, value: Any, *, lo: float = 0.0, strict: bool = True
) -> None:
    """Raise a ValueError naming ``owner.name`` unless ``value`` is a finite number > lo
    (``>= lo`` when not strict)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{owner}.{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or (v <= lo if strict else v < lo):
        rel = ">" if strict else ">="
        raise ValueError(f"{owner}.{name} must be finite and {rel} {lo:g}, got {value!r}")


def _check_fields(obj: Any, positive: tuple[str, ...], nonneg: tuple[str, ...]) -> None:
    owner = type(obj).__name__
    for name in positive:
        _check_number(owner, name, getattr(obj, name))
    for name in nonneg:
        _check_number(owner, name, getattr(obj, name), strict=False)


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SafetyConfig:
    """When a baseline stops the vehicle (same semantics and defaults as ``MPCConfig``).

    Attributes:
        max_cross_track: m, |cross-track error| beyond which the vehicle is off the path: a
            safe stop is latched until reset (default 4.0, as the MPC).
        max_heading_error: rad, |heading error| beyond which the vehicle is stopped (80 deg).
        max_invalid: consecutive invalid observations that latch a safe stop (before that,
            each invalid step eases the command one step toward the safe command), default 5.
        projection_window: m, search half-width of arc length around the last projection.
        startup_timeout: s, the longest wait for the first finite pose (as
            ``MPCConfig.startup_timeout``: waiting steps command the safe command with status
            ``"waiting_for_fix"`` and are not invalid observations; past it the baseline
            stops with status ``"no_fix_timeout"``, latched until reset). Default 5 s.
        resume, resume_after, resume_margin: leaving a safe stop once its cause has been gone
            (as ``MPCConfig``; :class:`~nnilqr.mpc.SafeStopGuard`): default off (latched
            until reset), 2 s, 0.5 of the limits. The restart resets the baseline's loops
            (integrators) and ramps the commands at the vehicle's stop rates.
        stale_pose_after, stale_pose_speed: a pose unchanged for more than 0.5 s while the
            measured speed exceeds 0.3 m/s is stale: safe stop, status ``"stale_pose"`` (as
            ``MPCConfig``).
    """

    max_cross_track: float = 4.0
    max_heading_error: float = math.radians(80.0)
    max_invalid: int = 5
    projection_window: float = 10.0
    startup_timeout: float = 5.0
    resume: bool = False
    resume_after: float = 2.0
    resume_margin: float = 0.5
    stale_pose_after: float = 0.5
    stale_pose_speed: float = 0.3

    def __post_init__(self) -> None:
        _check_fields(
            self,
            (
                "max_cross_track",
                "max_heading_error",
                "projection_window",
                "startup_timeout",
                "resume_after",
                "resume_margin",
                "stale_pose_after",
                "stale_pose_speed",
            ),
            (),
        )
        if not isinstance(self.resume, bool):
            raise ValueError(f"SafetyConfig.resume must be True or False, got {self.resume!r}")
        if not self.resume_after > self.stale_pose_after:  # a frozen pose never clears
            raise ValueError(
                f"SafetyConfig.resume_after ({self.resume_after}) must exceed "
                f"stale_pose_after ({self.stale_pose_after}): a pose frozen at standstill must "
                "never resume"
            )
        if self.resume_margin > 1.0:
            raise ValueError(
                f"SafetyConfig.resume_margin must lie in (0, 1], got {self.resume_margin}"
            )
        v = self.max_invalid
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"SafetyConfig.max_invalid must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class GemGeometry:
    """The GEM's geometry as a controller knows it (defaults: ``GemParams()``).

    Attributes:
        wheelbase: m, 3.5 (GemParams.wheelbase).
        cog_to_front: m, CoG (the pose the estimator reports) to the front axle, 1.925; the
            rear axle is ``wheelbase - cog_to_front`` behind the CoG.
        max_steer: rad, road-wheel angle limit, 0.37 (GemParams.max_steer).
    """

    wheelbase: float = _GEM_DEFAULTS.wheelbase
    cog_to_front: float = _GEM_DEFAULTS.cog_to_front
    max_steer: float = _GEM_DEFAULTS.max_steer

    def __post_init__(self) -> None:
        _check_fields(self, ("wheelbase", "max_steer"), ("cog_to_front",))
        if self.cog_to_front > self.wheelbase:
            raise ValueError(
                f"GemGeometry.cog_to_front ({self.cog_to_front}) must be <= wheelbase "
                f"({self.wheelbase})"
            )
        if self.max_steer >= math.pi / 2:
            raise ValueError(f"GemGeometry.max_steer must be < pi/2, got {self.max_steer}")

    @property
    def cog_to_rear(self) -> float:
        """m, CoG to the rear axle."""
        return self.wheelbase - self.cog_to_front


@dataclass(frozen=True)
class SteerLoop:
    """Target road-wheel angle -> steering-rate command: ``clip(gain (delta* - delta),
    +-rate_max)``.

    Attributes:
        gain: 1/s, proportional gain on the angle error. Default 6.0 (the actuator's lag is
            0.1 s; 6/s keeps the loop well damped and reaches the 60 deg/s limit for errors
            above 10 deg).
        rate_max: rad/s, largest rate commanded (default 60 deg/s, the GEM's bound; the
            command is also clipped to the vehicle's bound).
    """

    gain: float = 6.0
    rate_max: float = math.radians(60.0)

    def __post_init__(self) -> None:
        _check_fields(self, ("gain", "rate_max"), ())

    def command(self, target: float, steer: float) -> float:
        """Rate command in rad/s toward ``target`` from the measured angle ``steer`` (rad)."""
        return float(np.clip(self.gain * (target - steer), -self.rate_max, self.rate_max))


@dataclass(frozen=True)
class GemSpeedLoop:
    """PID on the speed error -> acceleration demand -> throttle OR brake.

    ``a = kp (v_ref - v) + ki I - kd dv/dt`` (derivative on the measured speed, low-passed
    with time constant ``d_tau``). A positive demand opens the throttle past its dead band,
    ``throttle = throttle_zero + a / throttle_accel``; a negative one applies the brake past
    its dead band, ``brake = brake_zero + |a| / brake_accel``; the other pedal is 0. The loop
    switches from throttle to brake only when ``a < -deadband`` and back when ``a >
    deadband`` (hysteresis: near zero demand both pedals sit at their dead band, i.e. the car
    coasts, and the mode does not chatter). Anti-windup: the integrator stops while the pedal
    in use is saturated in the error's direction, and ``|ki I| <= i_max``.

    Attributes:
        kp: (m/s^2)/(m/s). Tuned with pure pursuit (its chosen look-ahead): grid
            {0.5, 1.0, 2.0} x ki {0.1, 0.3, 0.6} (9 runs), objective true AVE (dominated by
            the launch from rest): chose kp = 2.0 (AVE 1.00 m/s; 1.46 at kp = 0.5).
        ki: (m/s^2)/m, chose 0.1 (same grid; the three ki values differ by < 0.05 m/s AVE).
        kd: s, derivative gain on the measured speed (default 0.05: little damping is needed
            with the drivetrain's 0.29 s lag).
        d_tau: s, low-pass time constant of the derivative (default 0.1).
        i_max: m/s^2, limit of the integral term (default 1.0: holds the speed against
            rolling resistance and drag, about 0.2 m/s^2 at 8 m/s).
        deadband: m/s^2, hysteresis half-width of the throttle/brake switch (default 0.15).
        throttle_zero: pedal where drive force starts, 0.2805 (GemParams.pedal_zero, from the
            calibration).
        throttle_accel: m/s^2 per unit of pedal above ``throttle_zero``: drive_force_max /
            mass / (1 - pedal_zero) = 2851 / 900 / 0.72 = 4.4.
        brake_zero: brake command where force starts, 0.59 (GemParams.brake_zero).
        brake_accel: m/s^2 per unit of brake above ``brake_zero``: 3690 / 900 / 0.41 = 10.0.
    """

    kp: float = 2.0
    ki: float = 0.1
    kd: float = 0.05
    d_tau: float = 0.1
    i_max: float = 1.0
    deadband: float = 0.15
    throttle_zero: float = _GEM_DEFAULTS.pedal_zero
    throttle_accel: float = 4.4
    brake_zero: float = _GEM_DEFAULTS.brake_zero
    brake_accel: float = 10.0

    def __post_init__(self) -> None:
        _check_fields(
            self,
            ("d_tau", "throttle_accel", "brake_accel"),
            ("kp", "ki", "kd", "i_max", "deadband", "throttle_zero", "brake_zero"),
        )
        for name in ("throttle_zero", "brake_zero"):
            if getattr(self, name) >= 1.0:
                raise ValueError(
                    f"GemSpeedLoop.{name} must lie in [0, 1), got {getattr(self, name)}"
                )


@dataclass(frozen=True)
class GemPurePursuitParams:
    """GEM pure pursuit about the rear axle.

    ``L_d = clip(k_lookahead v + min_lookahead, min_lookahead, max_lookahead)``; the goal is
    the path point ``L_d`` of arc length ahead of the rear axle's foot point (past an open
    path's end: on the line that continues its last heading); ``delta* = atan(2 L sin(alpha) /
    l_d)`` with ``alpha`` the goal's bearing from the heading and ``l_d`` its distance.

    Tuned (module docstring; GEM circle R = 20 m at 8 m/s): grid k_lookahead {0.3, 0.5, 0.8}
    x min_lookahead {2, 4, 6} m (9 runs), objective true ACE: chose k_lookahead = 0.5 s,
    min_lookahead = 6.0 m (ACE 0.31 m; the grid's range was 0.31-0.38 m; 6 m is the grid's
    edge). Then the speed loop's (kp, ki) on the same track by AVE (:class:`GemSpeedLoop`).

    Attributes:
        k_lookahead: s, look-ahead growth with speed.
        min_lookahead: m.
        max_lookahead: m (default 20).
        steer: the steering-rate loop.
        speed: the speed loop.
        geometry: wheelbase and axle positions.
    """

    k_lookahead: float = 0.5
    min_lookahead: float = 6.0
    max_lookahead: float = 20.0
    steer: SteerLoop = field(default_factory=SteerLoop)
    speed: GemSpeedLoop = field(default_factory=GemSpeedLoop)
    geometry: GemGeometry = field(default_factory=GemGeometry)

    def __post_init__(self) -> None:
        _check_fields(self, ("min_lookahead", "max_lookahead"), ("k_lookahead",))
        if self.max_lookahead < self.min_lookahead:
            raise ValueError(
                f"GemPurePursuitParams.max_lookahead ({self.max_lookahead}) must be >= "
                f"min_lookahead ({self.min_lookahead})"
            )


@dataclass(frozen=True)
class GemStanleyParams:
    """GEM Stanley about the front axle.

    ``delta* = -theta_e - atan(k e_f / (k_soft + v))`` with ``e_f`` the front axle's
    cross-track error (left positive) and ``theta_e`` the heading error at its foot point. No
    curvature feed-forward: on a circle the ``-theta_e`` term already supplies the steady-state
    angle (the front wheel's velocity is tangent when ``theta_e = -delta``), so adding
    ``atan(L kappa)`` would leave a steady offset ``e_f = tan(delta_ff) (k_soft + v) / k``.

    Tuned (GEM circle R = 20 m at 8 m/s, with the tuned :class:`GemSpeedLoop`): grid k
    {0.5, 1.0, 2.0, 4.0} x k_soft {0.5, 2.0} m/s (8 runs), objective true ACE: chose k = 0.5,
    k_soft = 0.5 (ACE 0.35 m, grid edge; 0.36-0.61 m elsewhere: larger k follows the GNSS
    noise). With exact sensors a front-axle law leaves the CoG inside a circle (geometry).

    Attributes:
        k: gain on the cross-track error, (m/s)/m.
        k_soft: m/s, softening speed (keeps the law finite at rest).
        steer, speed, geometry: as in :class:`GemPurePursuitParams`.
    """

    k: float = 0.5
    k_soft: float = 0.5
    steer: SteerLoop = field(default_factory=SteerLoop)
    speed: GemSpeedLoop = field(default_factory=GemSpeedLoop)
    geometry: GemGeometry = field(default_factory=GemGeometry)

    def __post_init__(self) -> None:
        _check_fields(self, ("k", "k_soft"), ())


@dataclass(frozen=True)
class GemLQRParams:
    """GEM LQR on the kinematic error dynamics, re-linearised every step.

    Error state ``x = (e, de, theta_e, dtheta_e, v_e)`` (cross-track of the CoG, left
    positive; its rate ``v sin theta_e``; the course error ``theta_e = heading error + beta``,
    with ``beta = atan(l_r tan(delta) / L)`` the kinematic slip angle at the CoG, so a car
    driving the path exactly reads zero; its rate ``v tan(delta) / L - v kappa``; ``v - v_ref``);
    inputs ``(delta - delta_ff, a)`` with ``delta_ff = atan(L kappa)``. Discretised at the
    control period with the steering input acting through the heading-rate state one step
    later (a crude model of the actuator's lag), at ``v_lin = max(v, v_min)``::

        e+ = e + dt de;  de+ = v theta_e + v dt dtheta_e;  theta_e+ = theta_e + dt dtheta_e
        dtheta_e+ = (v / L) sec^2(delta_ff) (delta - delta_ff);  v_e+ = v_e + dt a

    ``K`` from ``solve_dare(A, B, diag(q), diag(r))`` at the rounded point
    (:class:`GainCache`); ``u = -K x``. The acceleration
    goes to the speed loop's pedal map, with the loop's integral term (its kp and kd unused).

    Tuned (GEM circle R = 20 m at 8 m/s, with the tuned :class:`GemSpeedLoop`): grid q_e
    {0.5, 2, 8} x r_steer {3, 10, 30} (9 runs) with the other weights fixed, objective true
    ACE: chose q_e = 0.5, r_steer = 30 (ACE 0.32 m, a corner of the grid; 0.33-0.43 m
    elsewhere). A first grid with r_steer = 1 went unstable at q_e >= 2 (30 Hz, actuator lag).

    Attributes:
        q_e, q_de, q_theta, q_dtheta, q_v: diagonal state weights (defaults 0.5, 0, 1, 0, 1).
        r_steer: weight on the steering-angle offset (rad^-2 scale), 30.
        r_accel: weight on the acceleration, 1.
        v_min: m/s, smallest linearisation speed (the lateral dynamics vanish at rest), 1.0.
        v_max: m/s, largest linearisation speed (above the GEM's 11.2 m/s governor), 15.0.
        steer, speed, geometry: as in :class:`GemPurePursuitParams`.
    """

    q_e: float = 0.5
    q_de: float = 0.0
    q_theta: float = 1.0
    q_dtheta: float = 0.0
    q_v: float = 1.0
    r_steer: float = 30.0
    r_accel: float = 1.0
    v_min: float = 1.0
    v_max: float = 15.0
    steer: SteerLoop = field(default_factory=SteerLoop)
    speed: GemSpeedLoop = field(default_factory=GemSpeedLoop)
    geometry: GemGeometry = field(default_factory=GemGeometry)

    def __post_init__(self) -> None:
        _check_fields(
            self,
            ("q_e", "q_theta", "q_v", "r_steer", "r_accel", "v_min", "v_max"),
            ("q_de", "q_dtheta"),
        )
        if self.v_max < self.v_min:
            raise ValueError(f"GemLQRParams.v_max ({self.v_max}) must be >= v_min ({self.v_min})")


@dataclass(frozen=True)
class WarthogLoops:
    """The Warthog's inner loops: speed command and yaw-rate command.

    ``v_cmd = v_des + kp_v (v_des - v) + ki_v I_v``;
    ``w_cmd = w_ff_gain w_des + kp_w (w_des - w) + ki_w I_w``. The feed-forward gain
    compensates the skid-steer plant's low yaw response (w / w_cmd about 0.45-0.5 at 3 m/s);
    the PI removes what remains. Anti-windup: an integrator stops while its command is at a
    bound, and ``|ki I| <= i_max``.

    Tuned (Warthog circle R = 10 m at 3 m/s, with pure pursuit): (w_ff_gain, ki_w) in
    {(1, 0), (2, 1)} (with the look-ahead grid, see :class:`WarthogPurePursuitParams`),
    objective true ACE: chose w_ff_gain = 2.0, ki_w = 1.0 (kp_v, ki_v, kp_w, i_max set by
    hand, not searched).

    Attributes:
        kp_v: (m/s)/(m/s), default 0.5.
        ki_v: 1/s, default 0.5.
        w_ff_gain: yaw-rate feed-forward gain, default 2.0.
        kp_w: default 0.5.
        ki_w: 1/s, default 1.0.
        i_max: limit of each integral term in command units (m/s or rad/s), default 1.0.
    """

    kp_v: float = 0.5
    ki_v: float = 0.5
    w_ff_gain: float = 2.0
    kp_w: float = 0.5
    ki_w: float = 1.0
    i_max: float = 1.0

    def __post_init__(self) -> None:
        _check_fields(self, ("w_ff_gain",), ("kp_v", "ki_v", "kp_w", "ki_w", "i_max"))


@dataclass(frozen=True)
class WarthogPurePursuitParams:
    """Warthog pure pursuit on curvature: ``w_des = v kappa_pp``, ``kappa_pp = 2 sin(alpha) /
    l_d``, the goal ``L_d = clip(k_lookahead v + min_lookahead, min_lookahead, max_lookahead)``
    of arc length ahead of the robot's foot point; ``v_des = v_ref``.

    Tuned (Warthog circle R = 10 m at 3 m/s): grid k_lookahead {0.3, 0.6} x min_lookahead
    {1.0, 2.0} m x (w_ff_gain, ki_w) {(1, 0), (2, 1)} (8 runs), objective true ACE: chose
    k_lookahead = 0.3 s, min_lookahead = 2.0 m with (w_ff_gain, ki_w) = (2, 1) (ACE 0.21 m;
    0.35-1.18 m with (1, 0): the robot under-turns without the yaw-rate loop).

    Attributes:
        k_lookahead: s.
        min_lookahead: m.
        max_lookahead: m (default 10).
        loops: the speed and yaw-rate loops.
    """

    k_lookahead: float = 0.3
    min_lookahead: float = 2.0
    max_lookahead: float = 10.0
    loops: WarthogLoops = field(default_factory=WarthogLoops)

    def __post_init__(self) -> None:
        _check_fields(self, ("min_lookahead", "max_lookahead"), ("k_lookahead",))
        if self.max_lookahead < self.min_lookahead:
            raise ValueError(
                f"WarthogPurePursuitParams.max_lookahead ({self.max_lookahead}) must be >= "
                f"min_lookahead ({self.min_lookahead})"
            )


@dataclass(frozen=True)
class WarthogLQRParams:
    """Warthog LQR on the unicycle's error dynamics, re-linearised every step at the speed.

    State ``(e, theta_e, v_e)``, inputs ``(dv, dw) = (v_cmd - v_ref, w - v kappa)``, with the
    speed following its command through a first-order lag ``speed_tau``::

        e+ = e + dt v theta_e;  theta_e+ = theta_e + dt dw;
        v_e+ = (1 - dt/tau) v_e + (dt/tau) dv

    ``v_des = v_ref + dv``, ``w_des = v kappa + dw``, then :class:`WarthogLoops`.

    Tuned (Warthog circle R = 10 m at 3 m/s): grid q_e {1, 4, 16} x r_w {0.3, 1, 3} (9 runs),
    objective true ACE: chose q_e = 1.0, r_w = 3.0 (ACE 0.23 m, grid edge; the grid spanned
    0.23-0.28 m except q_e = 16, r_w = 0.3, which went unstable and was stopped). Tighter
    gains follow the GNSS offset more closely (lower measured, higher true ACE).

    Attributes:
        q_e, q_theta, q_v: diagonal state weights (1, 1, 1).
        r_v, r_w: input weights (1, 3).
        v_min: m/s, smallest linearisation speed, 0.5.
        v_max: m/s, largest linearisation speed, 6.0 (above the 4.5 m/s command bound).
        speed_tau: s, speed lag of the model, 0.3.
        loops: the speed and yaw-rate loops (the speed loop's kp_v is added to LQR's dv).
    """

    q_e: float = 1.0
    q_theta: float = 1.0
    q_v: float = 1.0
    r_v: float = 1.0
    r_w: float = 3.0
    v_min: float = 0.5
    v_max: float = 6.0
    speed_tau: float = 0.3
    loops: WarthogLoops = field(default_factory=WarthogLoops)

    def __post_init__(self) -> None:
        _check_fields(
            self, ("q_e", "q_theta", "q_v", "r_v", "r_w", "v_min", "v_max", "speed_tau"), ()
        )
        if self.v_max < self.v_min:
            raise ValueError(
                f"WarthogLQRParams.v_max ({self.v_max}) must be >= v_min ({self.v_min})"
            )


# ---------------------------------------------------------------------------- helpers
def solve_dare(
    A: NDArray[np.float64],
    B: NDArray[np.float64],
    Q: NDArray[np.float64],
    R: NDArray[np.float64],
    *,
    tol: float = 1e-13,
    max_iter: int = 60,
) -> NDArray[np.float64]:
    """Stabilising solution ``P [n, n]`` of the discrete algebraic Riccati equation
    ``P = Q + A^T P A - A^T P B (R + B^T P B)^-1 B^T P A`` for ``A [n, n]``, ``B [n, m]``,
    ``Q [n, n]`` (symmetric, >= 0), ``R [m, m]`` (symmetric, > 0).

    The structure-preserving doubling algorithm (Chu, Fan, Lin, Wang 2004): with ``G = B R^-1
    B^T``, ``W = I + G_k H_k``::

        A_k+1 = A_k W^-1 A_k;  G_k+1 = G_k + A_k W^-1 G_k A_k^T;  H_k+1 = H_k + A_k^T H_k W^-1 A_k

    from ``(A, G, Q)``; ``H_k -> P`` quadratically (each step doubles the horizon). It stops
    when ``|H_k+1 - H_k|_1 <= tol |H_k+1|_1``. On the baselines' 3- and 5-state models it
    takes about 10 steps, 1 ms in all, against 7 ms for ``scipy.linalg.solve_discrete_are``
    (its QZ decomposition; measured on this 2-core machine), and agrees with it to ~1e-12
    relative. When it does not converge within ``max_iter`` steps or turns non-finite (a
    problem that is not stabilisable/detectable), it falls back to scipy's solver (which then
    raises for a problem without a stabilising solution).
    """
    n = A.shape[0]
    eye = np.eye(n)
    Ak = np.array(A, dtype=np.float64)
    G = B @ np.linalg.solve(R, B.T)
    H = np.array(Q, dtype=np.float64)
    with contextlib.suppress(np.linalg.LinAlgError), np.errstate(over="ignore", invalid="ignore"):
        for _ in range(max_iter):
            W = eye + G @ H
            WA = np.linalg.solve(W, Ak)
            WG = np.linalg.solve(W, G)
            H_next = H + Ak.T @ H @ WA
            G = G + Ak @ WG @ Ak.T
            Ak = Ak @ WA
            if not np.all(np.isfinite(H_next)):
                break
            if np.linalg.norm(H_next - H, 1) <= tol * np.linalg.norm(H_next, 1):
                return 0.5 * (H_next + H_next.T)
            H = H_next
    return scipy.linalg.solve_discrete_are(A, B, Q, R)


def lqr_gain(
    A: NDArray[np.float64], B: NDArray[np.float64], Q: NDArray[np.float64], R: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Infinite-horizon discrete LQR gain ``K [m, n]`` (``u = -K x``) for ``A [n, n]``,
    ``B [n, m]``, ``Q [n, n]``, ``R [m, m]``, from the Riccati solution of
    :func:`solve_dare`."""
    P = solve_dare(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


class GainCache:
    """LQR gains by quantised linearisation point, so the DARE is solved once per point.

    One solve (:func:`solve_dare`) costs about 1 ms (``scipy.linalg.solve_discrete_are``: 7 to
    30 ms on this 2-core machine, up to a control period); speed and curvature are rounded to
    ``v_step`` (m/s) and ``kappa_step`` (1/m) and the gain of each rounded point is kept (at
    most ``size`` points, least recently used dropped). A GEM run misses the cache at about a
    third of its steps (the curvature changes along a track).
    """

    def __init__(self, v_step: float = 0.25, kappa_step: float = 1e-3, size: int = 512) -> None:
        self.v_step, self.kappa_step, self.size = v_step, kappa_step, size
        self._store: dict[tuple[int, int], NDArray[np.float64]] = {}

    def key(self, v: float, curvature: float) -> tuple[int, int]:
        """The rounded point ``(round(v / v_step), round(curvature / kappa_step))``."""
        return round(v / self.v_step), round(curvature / self.kappa_step)

    def get(self, v: float, curvature: float, solve: Any) -> NDArray[np.float64]:
        """Gain at the rounded point; ``solve(v_q, kappa_q) -> K`` computes a missing one."""
        k = self.key(v, curvature)
        K = self._store.pop(k, None)
        if K is None:
            K = solve(k[0] * self.v_step, k[1] * self.kappa_step)
        self._store[k] = K
        if len(self._store) > self.size:
            self._store.pop(next(iter(self._store)))
        return K


def gem_error_model(
    v: float, curvature: float, wheelbase: float, dt: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The GEM LQR's discrete error model (``GemLQRParams``) at speed ``v`` (m/s) and path
    curvature (1/m): ``A [5, 5]``, ``B [5, 2]``."""
    d_ff = math.atan(wheelbase * curvature)
    A = np.array(
        [
            [1.0, dt, 0.0, 0.0, 0.0],
            [0.0, 0.0, v, v * dt, 0.0],
            [0.0, 0.0, 1.0, dt, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0],
        ]
    )
    B = np.zeros((5, 2))
    B[3, 0] = v / (wheelbase * math.cos(d_ff) ** 2)
    B[4, 1] = dt
    return A, B


def warthog_error_model(
    v: float, speed_tau: float, dt: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The Warthog LQR's discrete error model (``WarthogLQRParams``) at speed ``v`` (m/s):
    ``A [3, 3]``, ``B [3, 2]``."""
    lag = min(dt / speed_tau, 1.0)
    A = np.array([[1.0, dt * v, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0 - lag]])
    B = np.array([[0.0, 0.0], [0.0, dt], [lag, 0.0]])
    return A, B


def _goal_point(reference: Reference, s_goal: float) -> tuple[float, float]:
    """Path point at arc length ``s_goal``; past an open path's end, on the line continuing
    its last heading (so the goal never stalls at the end)."""
    if not reference.closed and s_goal > reference.length:
        end = reference.sample(reference.length)
        over = s_goal - reference.length
        return (
            float(end.x) + over * math.cos(float(end.heading)),
            float(end.y) + over * math.sin(float(end.heading)),
        )
    r = reference.sample(s_goal)
    return float(r.x), float(r.y)


def _check_spec(spec: VehicleSpec, interface: str, controls: str) -> None:
    if len(spec.control_names) != len(controls.split(",")):
        raise ValueError(
            f"a {interface} baseline needs the commands ({controls}), spec {spec.name!r} has "
            f"{tuple(spec.control_names)}"
        )


class _PI:
    """A PI integrator with conditional-integration anti-windup (internal)."""

    def __init__(self, ki: float, i_max: float) -> None:
        self.ki, self.i_max = ki, i_max
        self.value = 0.0  # the integral TERM (ki * integral), command units

    def term(self) -> float:
        return self.value

    def update(self, error: float, dt: float, saturated_high: bool, saturated_low: bool) -> None:
        if (saturated_high and error > 0) or (saturated_low and error < 0):
            return
        self.value = float(np.clip(self.value + self.ki * error * dt, -self.i_max, self.i_max))


# ---------------------------------------------------------------------------- the base class
class _Baseline:
    """Checks, projection, safe stop and records shared by every baseline (internal)."""

    name: str

    def __init__(self, reference: Reference, spec: VehicleSpec, safety: SafetyConfig) -> None:
        if not isinstance(reference, Reference):
            raise ValueError(f"{type(self).__name__}: reference must be a Reference")
        if not isinstance(safety, SafetyConfig):
            raise ValueError(f"{type(self).__name__}: safety must be a SafetyConfig")
        self.reference = reference
        self.spec = spec
        self.safety = safety
        self.reset()

    def reset(self, s0: float | None = None) -> None:
        """Forget the previous run: projection, integrators, latched safe stop.

        ``s0``: arc length where the vehicle starts (the first projection searches near it, so
        a path whose end returns to its start is not entered at its end); None: global.
        """
        self.s_prev: float | None = s0
        self._t_proj: float | None = None  # time of the last projection
        self.invalid = 0
        self.guard = SafeStopGuard.from_config(self.spec, self.safety)
        self.startup = StartupWait(self.safety.startup_timeout)
        self.u_last = np.asarray(self.spec.safe_command, dtype=np.float64).copy()
        self._reset_loops()

    def _reset_loops(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _needs_steer(self) -> bool:
        return False

    def _control(self, obs: Observation, pose: NDArray[np.float64], proj: Any) -> NDArray:
        raise NotImplementedError  # pragma: no cover

    @property
    def stopping(self) -> bool:
        """A safe stop is latched (:class:`~nnilqr.mpc.SafeStopGuard`)."""
        return self.guard.stopping

    def _emit(self, u: ArrayLike) -> NDArray[np.float64]:
        u = np.clip(np.asarray(u, dtype=np.float64), self.spec.lower_array, self.spec.upper_array)
        u_safe, _ = sanitize_command(self.guard.limit(u, self.u_last), self.spec)
        self.u_last = u_safe
        return u_safe

    def _record(self, status: str, proj: Any, t0: float, safe_stop: bool) -> StepRecord:
        return StepRecord(
            status=status,
            iterations=0,
            cost=math.nan,
            solve_ms=(time.perf_counter() - t0) * 1e3,
            fallback=False,
            safe_stop=safe_stop,
            s=math.nan if proj is None else float(proj.s),
            cross_track=math.nan if proj is None else float(proj.cross_track),
            heading_error=math.nan if proj is None else float(proj.heading_error),
            v_ref=math.nan if proj is None else float(proj.speed),
        )

    def _stop(self, proj: Any, t0: float, status: str, latch: bool) -> tuple[NDArray, StepRecord]:
        """A safe-stop step: ``latch`` a new cause ``status``, or ease toward the safe command
        without latching (:meth:`_hold` is the step of a stop already latched)."""
        if latch:
            self.guard.latch(status)
        u = self._emit(safe_stop_command(self.u_last, self.spec))
        return u, self._record(status, proj, t0, safe_stop=True)

    def _hold(self, proj: Any, t0: float) -> tuple[NDArray, StepRecord]:
        """A step of the latched stop, reported with the status of its latest cause."""
        u = self._emit(safe_stop_command(self.u_last, self.spec))
        return u, self._record(self.guard.cause or "safe_stop", proj, t0, safe_stop=True)

    def _invalid(self, t0: float) -> tuple[NDArray, StepRecord]:
        self.invalid += 1
        if self.stopping:  # stopped: stay stopped, the resume count starts over
            self.guard.interrupt()
            return self._hold(None, t0)
        latch = self.invalid >= self.safety.max_invalid
        return self._stop(None, t0, "safe_stop" if latch else "invalid_observation", latch)

    def step(self, obs: Observation) -> tuple[NDArray[np.float64], StepRecord]:
        """One control period: ``(u [m], record)``; u finite and within the bounds."""
        t0 = time.perf_counter()
        if np.shape(obs.pose) == (3,) and np.size(obs.model_state) >= 1:
            waiting = self.startup.check(obs)
            if waiting is not None:  # before the first fix: at rest, not an invalid step
                u = self._emit(safe_stop_command(self.u_last, self.spec))
                return u, self._record(waiting, None, t0, safe_stop=waiting == "no_fix_timeout")
        valid = (
            obs.finite
            and np.shape(obs.pose) == (3,)
            and np.size(obs.model_state) >= 1
            and not (self._needs_steer() and obs.steer is None)
        )
        if not valid:
            return self._invalid(t0)
        pose = np.asarray(obs.pose, dtype=np.float64)
        v = float(np.asarray(obs.model_state, dtype=np.float64).ravel()[0])
        stale = self.guard.observe(pose, v)  # a hung estimator
        window = self.safety.projection_window
        if self._t_proj is not None:  # progress bounded by the speed: no jump across a crossing
            window = progress_window(window, v, max(obs.t - self._t_proj, self.spec.dt))
        try:
            proj = self.reference.project(
                pose[0], pose[1], pose[2], s_prev=self.s_prev, window=window
            )
        except (PathError, IndexError):  # a pose the path cannot be projected from (overflow)
            return self._invalid(t0)
        self.invalid = 0
        self.s_prev = float(proj.s)
        self._t_proj = float(obs.t)
        if self.stopping:  # latched until reset, or until the cause is gone (safety.resume)
            if not self.guard.may_resume(proj, ok=not stale):
                return self._hold(proj, t0)
            self._reset_loops()  # the restart from a stop begins with empty integrators
        if stale:
            return self._stop(proj, t0, "stale_pose", latch=True)
        if self.guard.off_path(proj):  # |cross-track| or |heading error| past the limits
            return self._stop(proj, t0, "safe_stop", latch=True)
        u = self._control(obs, pose, proj)
        return self._emit(u), self._record(self.name, proj, t0, safe_stop=False)


# ---------------------------------------------------------------------------- GEM
class _GemBaseline(_Baseline):
    """GEM steering-angle target -> rate command, speed PID -> pedals (internal)."""

    params: Any

    def __init__(
        self, reference: Reference, spec: VehicleSpec, params: Any, safety: SafetyConfig
    ) -> None:
        _check_spec(spec, "pedals-steer-rate", "throttle, brake, steering rate")
        self.params = params
        super().__init__(reference, spec, safety)

    def _needs_steer(self) -> bool:
        return True

    def _reset_loops(self) -> None:
        sp: GemSpeedLoop = self.params.speed
        self._int = _PI(sp.ki, sp.i_max)
        self._braking = False
        self._v_prev: float | None = None
        self._dv = 0.0

    def _target_steer(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> float:
        raise NotImplementedError  # pragma: no cover

    def _feedback_accel(self, obs: Observation, proj: Any, v: float) -> float:
        """Proportional and derivative part of the acceleration demand (m/s^2)."""
        sp: GemSpeedLoop = self.params.speed
        return sp.kp * (float(proj.speed) - v) - sp.kd * self._dv

    def _pedals(self, accel: float, error: float) -> tuple[float, float]:
        """Acceleration demand -> (throttle, brake), one of them 0; updates the integrator."""
        sp: GemSpeedLoop = self.params.speed
        if self._braking and accel > sp.deadband:
            self._braking = False
        elif not self._braking and accel < -sp.deadband:
            self._braking = True
        lo, hi = self.spec.lower_array, self.spec.upper_array
        if self._braking:
            raw = sp.brake_zero + max(-accel, 0.0) / sp.brake_accel
            brake = float(np.clip(raw, lo[1], hi[1]))
            throttle = 0.0
            sat_high, sat_low = False, raw >= hi[1]
        else:
            raw = sp.throttle_zero + max(accel, 0.0) / sp.throttle_accel
            throttle = float(np.clip(raw, lo[0], hi[0]))
            brake = 0.0
            sat_high, sat_low = raw >= hi[0], False
        self._int.update(error, self.spec.dt, sat_high, sat_low)
        return throttle, brake

    def _control(self, obs: Observation, pose: NDArray, proj: Any) -> NDArray:
        v = max(float(obs.model_state[0]), 0.0)
        dt = self.spec.dt
        if self._v_prev is not None:
            tau = self.params.speed.d_tau
            raw = (v - self._v_prev) / dt
            self._dv += (raw - self._dv) * (dt / (tau + dt))
        self._v_prev = v
        geo: GemGeometry = self.params.geometry
        target = float(
            np.clip(self._target_steer(obs, pose, proj, v), -geo.max_steer, geo.max_steer)
        )
        rate = self.params.steer.command(target, float(obs.steer))
        accel = self._feedback_accel(obs, proj, v) + self._int.term()
        throttle, brake = self._pedals(accel, float(proj.speed) - v)
        return np.array([throttle, brake, rate])


class GemPurePursuit(_GemBaseline):
    """GEM pure pursuit (:class:`GemPurePursuitParams`); a :class:`~nnilqr.mpc.Controller`."""

    def __init__(
        self,
        reference: Reference,
        spec: VehicleSpec = gem_vehicle.SPEC,
        params: GemPurePursuitParams | None = None,
        safety: SafetyConfig | None = None,
        name: str = "pure-pursuit",
    ) -> None:
        params = GemPurePursuitParams() if params is None else params
        if not isinstance(params, GemPurePursuitParams):
            raise ValueError(f"GemPurePursuit: params must be GemPurePursuitParams, got {params!r}")
        self.name = name
        super().__init__(reference, spec, params, safety or SafetyConfig())

    def lookahead(self, v: float) -> float:
        """Look-ahead distance in m at speed ``v`` (m/s)."""
        p = self.params
        return float(np.clip(p.k_lookahead * v + p.min_lookahead, p.min_lookahead, p.max_lookahead))

    def _target_steer(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> float:
        geo = self.params.geometry
        b = geo.cog_to_rear
        th = float(pose[2])
        rx, ry = pose[0] - b * math.cos(th), pose[1] - b * math.sin(th)
        s_rear = float(proj.s) - b * math.cos(float(proj.heading_error))
        gx, gy = _goal_point(self.reference, s_rear + self.lookahead(v))
        ld = max(math.hypot(gx - rx, gy - ry), 1e-3)
        alpha = float(wrap_angle(math.atan2(gy - ry, gx - rx) - th))
        return math.atan2(2.0 * geo.wheelbase * math.sin(alpha), ld)


class GemStanley(_GemBaseline):
    """GEM Stanley (:class:`GemStanleyParams`); a :class:`~nnilqr.mpc.Controller`."""

    def __init__(
        self,
        reference: Reference,
        spec: VehicleSpec = gem_vehicle.SPEC,
        params: GemStanleyParams | None = None,
        safety: SafetyConfig | None = None,
        name: str = "stanley",
    ) -> None:
        params = GemStanleyParams() if params is None else params
        if not isinstance(params, GemStanleyParams):
            raise ValueError(f"GemStanley: params must be GemStanleyParams, got {params!r}")
        self.name = name
        super().__init__(reference, spec, params, safety or SafetyConfig())

    def _target_steer(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> float:
        p = self.params
        a = p.geometry.cog_to_front
        th = float(pose[2])
        fx, fy = pose[0] + a * math.cos(th), pose[1] + a * math.sin(th)
        front = self.reference.project(
            fx, fy, th, s_prev=float(proj.s) + a, window=max(2.0 * a, 1.0)
        )
        return -float(front.heading_error) - math.atan(
            p.k * float(front.cross_track) / (p.k_soft + v)
        )


class GemLQR(_GemBaseline):
    """GEM LQR steering and speed (:class:`GemLQRParams`); a :class:`~nnilqr.mpc.Controller`."""

    def __init__(
        self,
        reference: Reference,
        spec: VehicleSpec = gem_vehicle.SPEC,
        params: GemLQRParams | None = None,
        safety: SafetyConfig | None = None,
        name: str = "lqr",
    ) -> None:
        params = GemLQRParams() if params is None else params
        if not isinstance(params, GemLQRParams):
            raise ValueError(f"GemLQR: params must be GemLQRParams, got {params!r}")
        self.name = name
        p = params
        self._Q = np.diag([p.q_e, p.q_de, p.q_theta, p.q_dtheta, p.q_v])
        self._R = np.diag([p.r_steer, p.r_accel])
        self._gains = GainCache()
        self._lqr_accel = 0.0
        super().__init__(reference, spec, params, safety or SafetyConfig())

    def gain(self, v: float, curvature: float) -> NDArray[np.float64]:
        """LQR gain ``K [2, 5]`` at speed ``v`` (clipped to ``[v_min, v_max]``) and curvature
        (clipped to what the steering reaches; both rounded, :class:`GainCache`)."""
        L = self.params.geometry.wheelbase

        def solve(vq: float, kq: float) -> NDArray[np.float64]:
            A, B = gem_error_model(vq, kq, L, self.spec.dt)
            return lqr_gain(A, B, self._Q, self._R)

        v_lin = min(max(v, self.params.v_min), self.params.v_max)
        k_max = math.tan(self.params.geometry.max_steer) / L
        return self._gains.get(v_lin, min(max(curvature, -k_max), k_max), solve)

    def _target_steer(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> float:
        geo = self.params.geometry
        L = geo.wheelbase
        kappa = float(proj.curvature)
        # the CoG moves along heading + beta (kinematic slip angle), not along the heading:
        # the error state uses the course, else a perfect circle would read as an error
        beta = math.atan(geo.cog_to_rear * math.tan(float(obs.steer)) / L)
        e, th_e = float(proj.cross_track), float(proj.heading_error) + beta
        x = np.array(
            [
                e,
                v * math.sin(th_e),
                th_e,
                v * math.tan(float(obs.steer)) / L - v * kappa,
                v - float(proj.speed),
            ]
        )
        u = -self.gain(v, kappa) @ x
        self._lqr_accel = float(u[1])
        return math.atan(L * kappa) + float(u[0])

    def _feedback_accel(self, obs: Observation, proj: Any, v: float) -> float:
        return self._lqr_accel


# ---------------------------------------------------------------------------- Warthog
class _WarthogBaseline(_Baseline):
    """Warthog (v_des, w_des) -> inner speed and yaw-rate loops (internal)."""

    params: Any

    def __init__(
        self, reference: Reference, spec: VehicleSpec, params: Any, safety: SafetyConfig
    ) -> None:
        _check_spec(spec, "twist", "linear velocity, angular velocity")
        if np.size(spec.state_names) < 2:
            raise ValueError("Warthog baselines need the model state (v, w)")
        self.params = params
        super().__init__(reference, spec, safety)

    def _reset_loops(self) -> None:
        lp: WarthogLoops = self.params.loops
        self._iv = _PI(lp.ki_v, lp.i_max)
        self._iw = _PI(lp.ki_w, lp.i_max)

    def _desired(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> tuple[float, float]:
        raise NotImplementedError  # pragma: no cover

    def _speed_feedback(self, v_des: float, v: float) -> float:
        return self.params.loops.kp_v * (v_des - v)

    def _control(self, obs: Observation, pose: NDArray, proj: Any) -> NDArray:
        xm = np.asarray(obs.model_state, dtype=np.float64)
        v = float(xm[0])
        w = float(xm[1]) if xm.size > 1 else 0.0
        v_des, w_des = self._desired(obs, pose, proj, v)
        lp: WarthogLoops = self.params.loops
        lo, hi = self.spec.lower_array, self.spec.upper_array
        v_raw = v_des + self._speed_feedback(v_des, v) + self._iv.term()
        w_raw = lp.w_ff_gain * w_des + lp.kp_w * (w_des - w) + self._iw.term()
        dt = self.spec.dt
        self._iv.update(v_des - v, dt, v_raw >= hi[0], v_raw <= lo[0])
        self._iw.update(w_des - w, dt, w_raw >= hi[1], w_raw <= lo[1])
        return np.array([v_raw, w_raw])


class WarthogPurePursuit(_WarthogBaseline):
    """Warthog curvature pure pursuit (:class:`WarthogPurePursuitParams`)."""

    def __init__(
        self,
        reference: Reference,
        spec: VehicleSpec = warthog_vehicle.SPEC,
        params: WarthogPurePursuitParams | None = None,
        safety: SafetyConfig | None = None,
        name: str = "pure-pursuit",
    ) -> None:
        params = WarthogPurePursuitParams() if params is None else params
        if not isinstance(params, WarthogPurePursuitParams):
            raise ValueError(
                f"WarthogPurePursuit: params must be WarthogPurePursuitParams, got {params!r}"
            )
        self.name = name
        super().__init__(reference, spec, params, safety or SafetyConfig())

    def lookahead(self, v: float) -> float:
        """Look-ahead distance in m at speed ``v`` (m/s)."""
        p = self.params
        return float(
            np.clip(p.k_lookahead * abs(v) + p.min_lookahead, p.min_lookahead, p.max_lookahead)
        )

    def _desired(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> tuple[float, float]:
        gx, gy = _goal_point(self.reference, float(proj.s) + self.lookahead(v))
        ld = max(math.hypot(gx - pose[0], gy - pose[1]), 1e-3)
        alpha = float(wrap_angle(math.atan2(gy - pose[1], gx - pose[0]) - pose[2]))
        kappa = 2.0 * math.sin(alpha) / ld
        return float(proj.speed), max(v, 0.0) * kappa


class WarthogLQR(_WarthogBaseline):
    """Warthog LQR on (e, theta_e, v_e) (:class:`WarthogLQRParams`)."""

    def __init__(
        self,
        reference: Reference,
        spec: VehicleSpec = warthog_vehicle.SPEC,
        params: WarthogLQRParams | None = None,
        safety: SafetyConfig | None = None,
        name: str = "lqr",
    ) -> None:
        params = WarthogLQRParams() if params is None else params
        if not isinstance(params, WarthogLQRParams):
            raise ValueError(f"WarthogLQR: params must be WarthogLQRParams, got {params!r}")
        self.name = name
        p = params
        self._Q = np.diag([p.q_e, p.q_theta, p.q_v])
        self._R = np.diag([p.r_v, p.r_w])
        self._gains = GainCache()
        super().__init__(reference, spec, params, safety or SafetyConfig())

    def gain(self, v: float) -> NDArray[np.float64]:
        """LQR gain ``K [2, 3]`` at speed ``v`` (floored at ``v_min``, rounded:
        :class:`GainCache`)."""

        def solve(vq: float, _: float) -> NDArray[np.float64]:
            A, B = warthog_error_model(vq, self.params.speed_tau, self.spec.dt)
            return lqr_gain(A, B, self._Q, self._R)

        v_lin = min(max(abs(v), self.params.v_min), self.params.v_max)
        return self._gains.get(v_lin, 0.0, solve)

    def _desired(self, obs: Observation, pose: NDArray, proj: Any, v: float) -> tuple[float, float]:
        x = np.array([float(proj.cross_track), float(proj.heading_error), v - float(proj.speed)])
        dv, dw = (float(a) for a in -self.gain(v) @ x)
        return float(proj.speed) + dv, max(v, 0.0) * float(proj.curvature) + dw

    def _speed_feedback(self, v_des: float, v: float) -> float:
        return 0.0  # LQR's dv already feeds the speed error back


# ---------------------------------------------------------------------------- factory
_CLASSES: dict[tuple[str, str], tuple[type, type]] = {
    ("pure-pursuit", "pedals-steer-rate"): (GemPurePursuit, GemPurePursuitParams),
    ("stanley", "pedals-steer-rate"): (GemStanley, GemStanleyParams),
    ("lqr", "pedals-steer-rate"): (GemLQR, GemLQRParams),
    ("pure-pursuit", "twist"): (WarthogPurePursuit, WarthogPurePursuitParams),
    ("lqr", "twist"): (WarthogLQR, WarthogLQRParams),
}


def supports_baseline(name: str, vehicle: str | VehicleDef) -> bool:
    """Whether baseline ``name`` has a control law for ``vehicle``'s command interface."""
    vdef = vehicles.get(vehicle)
    return name in SUPPORTED and vdef.command_interface in SUPPORTED[name]


def default_params(name: str, vehicle: str | VehicleDef) -> Any:
    """The tuned default parameter dataclass of baseline ``name`` on ``vehicle``, with the
    vehicle's own geometry (``VehicleDef.geometry``) where the control law needs one."""
    vdef = _check_name(name, vehicle)
    params = _CLASSES[(name, vdef.command_interface)][1]()
    if hasattr(params, "geometry"):
        g = dict(vdef.geometry)
        if "cog_to_front" not in g and "wheelbase" in g:  # never another car's CoG position
            g["cog_to_front"] = g["wheelbase"] - g.get("cog_to_rear", 0.5 * g["wheelbase"])
        geo = GemGeometry(**{k: g[k] for k in ("wheelbase", "cog_to_front", "max_steer") if k in g})
        params = dataclasses.replace(params, geometry=geo)
    return params


#: nested parameter tables a parameter file may not set: they come from the vehicle definition
_FROM_VEHICLE: tuple[str, ...] = ("geometry",)
#: top-level keys of a baseline's parameter file besides ``[params]``
_FILE_KEYS: tuple[str, ...] = ("controller", "vehicle", "params")


def _apply_table(obj: Any, table: Any, path: Path, name: str) -> Any:
    """``obj`` (a parameter dataclass) updated by TOML table ``[name]`` of file ``path``: its
    fields, nested dataclasses as sub-tables, each a finite number; a ValueError names the
    file, the table and the key."""
    where = f"{path} [{name}]"
    if not isinstance(table, dict):
        raise ValueError(f"{where}: must be a table of parameters, got {table!r}")
    fields = {f.name for f in dataclasses.fields(obj)}
    known = sorted(fields - set(_FROM_VEHICLE))
    updates: dict[str, Any] = {}
    for key, value in table.items():
        if key in _FROM_VEHICLE:
            raise ValueError(
                f"{where} {key}: comes from the vehicle definition (VehicleDef.geometry) and "
                "cannot be set in a parameter file"
            )
        if key not in fields:
            raise ValueError(f"{where}: unknown key {key!r}; known: {', '.join(known)}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            updates[key] = _apply_table(current, value, path, f"{name}.{key}")
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where} {key}: must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{where} {key}: must be finite, got {value!r}")
        if isinstance(current, int) and not isinstance(current, bool):
            if not float(value).is_integer():
                raise ValueError(f"{where} {key}: must be an integer, got {value!r}")
            value = int(value)
        updates[key] = float(value) if isinstance(current, float) else value
    try:
        return dataclasses.replace(obj, **updates)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def load_params(name: str, vehicle: str | VehicleDef, path: str | Path) -> Any:
    """Baseline ``name``'s parameter dataclass on ``vehicle`` from a TOML file: the tuned
    defaults (:func:`default_params`) updated by the file's ``[params]`` table. This is the
    ``<controller>.toml`` that ``nnilqr tune`` writes::

        controller = "pure-pursuit"     # optional; when given, must be ``name``
        vehicle = "gem"                 # optional; when given, must be the vehicle's name

        [params]                        # any number field of the parameter dataclass
        k_lookahead = 0.42              # (GemPurePursuitParams: s)
        min_lookahead = 5.1             # m

        [params.speed]                  # a nested loop as a sub-table (optional)
        kp = 2.5

    Keys left out keep their defaults; ``geometry`` comes from the vehicle and cannot be set.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: not valid TOML, an iLQR-MPC settings file (``mpc.toml``), a file for
            another controller or vehicle, an unknown key, a value that is not a finite
            number, or one the dataclass rejects (e.g. not positive) -- naming the file and
            the key.
    """
    vdef = _check_name(name, vehicle)
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} parameter file not found: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{p}: not valid TOML ({err})") from None
    if "params" not in data and ({"mpc", "weights", "formulation"} & set(data)):
        raise ValueError(
            f"{p}: this is an iLQR-MPC settings file (mpc.toml: [mpc], [weights]), not a "
            f"parameter file of the {name} baseline ([params]); pass it as the MPC's settings "
            "(--mpc-config)"
        )
    unknown = sorted(set(data) - set(_FILE_KEYS))
    if unknown:
        raise ValueError(
            f"{p}: unknown table(s) or key(s) {unknown}; a baseline's parameter file has "
            "controller, vehicle and [params]"
        )
    for key, want in (("controller", name), ("vehicle", vdef.name)):
        if key in data and data[key] != want:
            raise ValueError(
                f"{p}: {key} = {data[key]!r}: the file is for {data[key]!r}, not {want!r}"
            )
    return _apply_table(default_params(name, vdef), data.get("params", {}), p, "params")


def _check_name(name: str, vehicle: str | VehicleDef) -> VehicleDef:
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose one of {BASELINES}")
    vdef = vehicles.get(vehicle)
    if not supports_baseline(name, vdef):
        raise ValueError(
            f"baseline {name!r} has no control law for the {vdef.name}'s "
            f"{vdef.command_interface!r} commands (it knows {', '.join(SUPPORTED[name])}); "
            "Stanley is a front-axle law for a steered car"
        )
    return vdef


def make_baseline(
    name: str,
    vehicle: str | VehicleDef,
    reference: Reference,
    spec: VehicleSpec | None = None,
    params: Any = None,
    safety: SafetyConfig | None = None,
) -> Controller:
    """Build baseline ``name`` (one of :data:`BASELINES`) for ``vehicle`` (a name, a vehicle
    file or a definition, ``vehicles.get``) on ``reference``.

    Args:
        spec: the vehicle's spec (default: the definition's).
        params: its parameter dataclass (default: the tuned defaults, :func:`default_params`).
        safety: off-path limits and invalid-observation handling.

    Raises:
        ValueError: unknown name or vehicle, a control law the vehicle's commands do not fit
            (Stanley on a skid-steer), params of the wrong type.
    """
    vdef = _check_name(name, vehicle)
    cls, pcls = _CLASSES[(name, vdef.command_interface)]
    if spec is None:
        spec = vdef.spec
    if params is None:
        params = default_params(name, vdef)
    if not isinstance(params, pcls):
        raise ValueError(
            f"make_baseline({name!r}, {vdef.name!r}): params must be {pcls.__name__}, "
            f"got {type(params).__name__}"
        )
    return cls(reference, spec, params, safety)


__all__ = [
    "BASELINES",
    "SUPPORTED",
    "GainCache",
    "GemGeometry",
    "GemLQR",
    "GemLQRParams",
    "GemPurePursuit",
    "GemPurePursuitParams",
    "GemSpeedLoop",
    "GemStanley",
    "GemStanleyParams",
    "SafetyConfig",
    "SteerLoop",
    "WarthogLQR",
    "WarthogLQRParams",
    "WarthogLoops",
    "WarthogPurePursuit",
    "WarthogPurePursuitParams",
    "default_params",
    "gem_error_model",
    "load_params",
    "lqr_gain",
    "make_baseline",
    "solve_dare",
    "supports_baseline",
    "warthog_error_model",
]
