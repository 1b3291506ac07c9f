"""Polaris GEM e6 plant: commonroad's single-track drift model inside a drivetrain, brakes and
a steering actuator, with its calibration against a logged drive.

Contract:
    * ``SPEC`` -- the learned model's view of the car: state ``(v, steer_rate)``, command
      ``u = (throttle p, brake b, steering-rate command) [3]`` in ``[0,1] x [0,1] x
      [-60, 60] deg/s`` at 30 Hz (Nagariya & Saripalli).
    * :class:`GemParams` -- ONE documented parameter set (frozen, validated, TOML in and out);
      its defaults are the values calibrated on the TAMU GEM log (see ``CALIBRATION`` below).
    * :class:`GemPlant` -- satisfies :class:`nnilqr.vehicles.base.Plant`. Body and tyres are
      ``vehiclemodels.vehicle_dynamics_std.vehicle_dynamics_std`` (commonroad-vehicle-models,
      single-track drift model, Pacejka tyres, blended with the kinematic model below 0.2 m/s),
      whose inputs are the front-wheel steering velocity and a longitudinal acceleration that the
      library turns into drive/brake wheel torques. Around it this module adds
        - the drivetrain: pedal -> motor force (dead band, coasting regeneration, peak force,
          power limit, 25 mph governor) through a first-order lag;
        - the brakes: b -> brake force through a first-order lag;
        - rolling resistance and aerodynamic drag;
        - the steering actuator: rate command -> steering velocity through a first-order lag,
          stopped at the road-wheel angle limit by the library's own ``steering_constraints``.
      The net force / mass is the library's acceleration input. No reversing: the command set
      has no gear selector, so speed is kept >= 0 and a braked car at rest stays at rest.
    * :func:`calibrate`, :func:`replay_rmse` -- open-loop replay of logged commands over 10 s
      windows re-initialised at the logged speed, fitted with ``scipy.optimize.least_squares``;
      :func:`fit_first_order_lag` / :func:`lag_replay_rmse` -- the naive baseline.

Integration (measured 2026-12-13): the std model's tyre-slip and wheel-spin dynamics are stiff
at walking speed. Explicit RK4 of the library function stays finite at every step tried
(<= 8.3 ms) but is only accurate at <= 2 ms (launch from rest: 2.67 m/s after 1.5 s vs 2.68 at
0.125 ms; 1.51 at 5 ms, 0.36 at 8.3 ms), i.e. >= 17 sub-steps = 68 library calls per control
period. The plant instead takes linearly-implicit (Rosenbrock-) Euler steps with a
forward-difference Jacobian of the library function over the 5 stiff states (6 library calls
per sub-step): 1 sub-step per control period at speed, 8 below ``low_speed`` = 3 m/s. Both
numbers are measured on a full-throttle launch against RK4 at 0.1-0.5 ms: with a 1 m/s
threshold the rear wheel spins up numerically between 1 and 3 m/s, and with 4 low-speed
sub-steps a 5 m/s^2 acceleration spike appears near 1 m/s (reference peak 2.9 m/s^2); both are
guarded by the full-throttle test. Agreement with RK4 at 0.67 ms from 5 m/s is within 0.03 m/s
(tested). The steering angle follows the actuator's rate explicitly (limit-constrained by the
library's ``steering_constraints``) before each implicit solve; actuators are integrated
exactly (exponential) over each sub-step with their input held. Cost: about 6 library calls
(~150-350 us CPU) per control step at speed and 48 below 3 m/s; 60 simulated minutes (108k steps)
of mixed driving take roughly 40-70 s of one unloaded core.

Shapes: ``u [3]``; true state ``[p]`` with ``p = len(STATE_NAMES)``; logs ``commands [T, 3]``,
``speed [T]``, ``segment [T]``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from vehiclemodels.init_std import init_std
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.utils.steering_constraints import steering_constraints
from vehiclemodels.utils.tire_model import formula_lateral
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std

from nnilqr.vehicles.base import Plant, VehicleSpec, check_field, sanitize_command
from nnilqr.vehicles.calibration import (
    CalibrationJob,
    CalibrationReport,
    CalibrationResult,
    replay_windows,
)
from nnilqr.vehicles.definition import VehicleDef
from nnilqr.vehicles.tracking import (
    ModelStep,
    Pedals,
    TrackingProblem,
    TrackingWeights,
    bicycle_problem,
)

_DEG = math.pi / 180.0

SPEC = VehicleSpec(
    name="gem",
    dt=1.0 / 30.0,
    state_names=("v", "steer_rate"),
    state_units=("m/s", "rad/s"),
    control_names=("throttle", "brake", "steer_rate_cmd"),
    control_units=("1", "1", "rad/s"),
    lower=(0.0, 0.0, -60.0 * _DEG),
    upper=(1.0, 1.0, 60.0 * _DEG),
    safe_command=(0.0, 1.0, 0.0),
    stop_rates=(10.0, 2.0, 10.0),
)
"""GEM specification: 30 Hz; a safe stop releases the pedal and zeroes the steering rate at
once (10 per second) and ramps the brake in at 2 per second (full brake in 0.5 s)."""

#: MPC horizon, steps (2 s at 30 Hz)
DEFAULT_HORIZON = 60
#: channels of a simulated log (``collect.record_to_log``): log channel <- plant state
LOG_CHANNELS: dict[str, str] = {
    "v": "v",
    "steer": "steer",
    "steer_rate": "steer_rate",
    "w": "yaw_rate",
    "x": "x",
    "y": "y",
    "heading": "heading",
}
#: GEM joystick: time constant (s) with which the steering-rate command chases the stick's
#: road-wheel angle target (an estimate of how briskly a person turns the wheel)
JOYSTICK_STEER_CHASE_S = 0.3

#: entries of the plant's true state ``[p]``
STATE_NAMES: tuple[str, ...] = (
    "x",  # m, CoG position, world frame
    "y",  # m
    "heading",  # rad, yaw angle, continuous (not wrapped)
    "steer",  # rad, front road-wheel angle
    "v",  # m/s, speed of the CoG (>= 0)
    "steer_rate",  # rad/s, steering velocity the wheels actually turn at
    "yaw_rate",  # rad/s, positive = left
    "slip_angle",  # rad, body slip angle at the CoG
    "accel",  # m/s^2, (v_end - v_start) / dt over the last control period
    "omega_front",  # rad/s, front wheel spin
    "omega_rear",  # rad/s, rear wheel spin
    "drive_force",  # N, lagged motor force at the contact patch (negative: regeneration)
    "brake_force",  # N, lagged brake force at the contact patch
)
_IDX = {n: i for i, n in enumerate(STATE_NAMES)}

#: which std-model states (x1..x9 of commonroad) are solved implicitly: v, yaw rate, slip angle,
#: two wheel speeds (x, y and yaw angle do not feed back into the right-hand side; the steering
#: angle's rate is the actuator's, integrated explicitly and clipped at the limit)
_IMPLICIT = (3, 5, 6, 7, 8)
_IMPLICIT_LIST = list(_IMPLICIT)
#: m/s, below this speed the library blends to its kinematic model (its ``v_min``); the
#: backward-sliding model of ``GemPlant._sliding_rhs`` applies above it
_V_KINEMATIC = 0.1
#: m/s, contact-patch speed below which a sliding tyre's friction is linear in its speed
_V_SLIDE = 0.05
#: s, time constant with which the ground stops a wheel that the body drags backwards (the
#: library's own wheel-speed relaxation constant at low speed)
_WHEEL_STOP_TAU = 0.02
_EYE = np.eye(len(_IMPLICIT))

#: Where the defaults come from. "estimate" = engineering estimate, not a measured value.
CALIBRATION = (
    "drive_force_max, pedal_zero, coast_regen_force, drive_tau, brake_force_max, brake_zero, "
    "brake_tau, rolling_resistance: calibrate() with least_squares (13 evaluations, xtol) on "
    "every 2nd of the first 70 % of the 10 s windows (19 windows) of the TAMU GEM e6 log "
    "gem_tamu/dynamics_data__2020-01-03_65b7cc5.csv, commands (accel, break, d/dt of steer / "
    "steering_ratio), initial speed and road-wheel angle from the log. Speed replay RMSE: "
    "0.45 m/s on the fitting windows, 0.55 m/s on the 16 held-out windows (last 30 %); the "
    "naive first-order lag fitted on the first 70 % gets 0.65 m/s there (a memoryless "
    "lookup table of mean acceleration over pedal x brake x speed bins gets 0.49). The fit ran "
    "with low_speed=1 m/s and 4 low-speed sub-steps; the figures above are recomputed with the "
    "final integrator settings. The 0.4 m/s target is not met (unmodelled grade and "
    "speed-signal noise, std 0.1 m/s, are the suspects)."
)


@dataclass(frozen=True)
class GemParams:
    """Every number of the GEM e6 plant, with its source ("estimate" where none is published).

    Body (Polaris GEM e6, six-seat low-speed vehicle):
        mass: kg, vehicle with sensors and two people. Estimate: e6 curb mass about 750 kg
            (Polaris brochures quote roughly 1,600-1,700 lb) + autonomy kit + occupants.
        wheelbase: m. 3.5 m as used for the GEM e6 by UT Dallas' Nova stack (WHEEL_BASE = 3.5);
            the e6 is the long six-seat GEM (the two-seat e2 is 1.753 m, UIUC gem_description).
        cog_to_front: m, CoG to front axle (commonroad ``a``). Estimate: 55 % of the wheelbase
            (batteries and motor at the rear, so 45 % of the weight on the front axle).
        yaw_inertia: kg m^2 (commonroad ``I_z``). Estimate: m * a * b * 0.9 (a passenger-car rule
            of thumb), about 2,700 kg m^2.
        cog_height: m (commonroad ``h_s``). Estimate for a tall cab on 12" wheels.
        wheel_radius: m (commonroad ``R_w``). 0.292 m: wheel diameter 0.584 m in UIUC's GEM
            URDF (gem_description).
        wheel_inertia: kg m^2 per axle (commonroad ``I_y_w``, one lumped wheel per axle).
            Estimate: two 12" wheels (~0.35 kg m^2 each) plus the motor rotor reflected through
            the reduction on the rear axle.
        brake_front_share: fraction of brake torque on the front axle (commonroad ``T_sb``).
            Estimate: front discs, rear drums.
        drive_front_share: fraction of drive torque on the front axle (``T_se``): 0, rear drive.
    Tyres (Pacejka magic formula of commonroad's ``tire_model``; coefficients not listed here
    are the library's ADAMS passenger-car set, ``vehiclemodels/parameters/parameters_tire.yaml``):
        tire_p_cx1, tire_p_ex1, tire_p_kx1, tire_p_cy1, tire_p_ey1, tire_p_ky1: shape, curvature
            and stiffness (per unit load) factors; library values (estimate for the GEM's
            low-rolling-resistance tyres).
        tire_p_dx1, tire_p_dy1: peak friction. Estimate 0.9 (dry asphalt, LSV tyres).
    Steering:
        max_steer: rad, road-wheel angle limit. 0.37 rad from the TAMU log: rows held at full
            steering command (|wheel| > 9 rad for 2 s, 1.5-3.5 m/s) turn on a median radius of
            9 m (yaw rate / speed), atan(L / 9 m) = 0.37; UT Dallas' Nova uses 0.42 for the e6.
        steer_rate_max: rad/s, actuator rate limit: 60 deg/s, the paper's command bound.
        steer_tau: s, actuator lag from rate command to rate. Estimate.
        steering_ratio: steering-wheel angle / road-wheel angle, used only to turn a logged
            steering-wheel angle into a road-wheel angle: the log's +-11 rad wheel command
            reaches +-max_steer, 11 / 0.37 = 29.7.
    Drivetrain (AC induction motor, single reduction):
        pedal_idle: the released pedal value of the drive-by-wire (0.209 in the TAMU log).
        pedal_zero: pedal where motor force crosses zero (end of the dead band). Calibrated.
        coast_regen_force: N, regenerative drag at pedal_idle (fades linearly to 0 at
            pedal_zero and below regen_fade_speed). Calibrated.
        regen_fade_speed: m/s, speed below which coasting regeneration fades out. Estimate.
        drive_force_max: N, motor force at full pedal below the power limit. Calibrated.
        drive_power_max: W, motor power limit: 6.5 kW (Polaris' GEM line is quoted at 5.0-6.5
            kW, iTechPost 2015).
        top_speed: m/s, controller governor: 25 mph (LSV limit, Polaris).
        governor_band: m/s, motor force fades to zero over this band below top_speed. Estimate.
        drive_tau: s, lag from pedal to motor force. Calibrated.
    Brakes:
        brake_zero: brake command where braking force starts (the by-wire brake's dead band:
            in the TAMU log b < 0.6 barely decelerates more than coasting). Calibrated.
        brake_force_max: N, brake force at b = 1 (below tyre saturation). Calibrated.
        brake_tau: s, lag from brake command to force (by-wire actuator). Calibrated.
    Resistances:
        rolling_resistance: coefficient c_rr (force c_rr m g while moving). Calibrated.
        drag_area: m^2, C_d A. Estimate: C_d ~ 0.8 (boxy cab) x A ~ 2.4 m^2.
        air_density: kg/m^3, ISA sea level.
    Integration:
        substeps: linearly-implicit Euler sub-steps per control period (1/30 s) at speed.
        substeps_low_speed: sub-steps per control period when the period starts below
            ``low_speed`` (launch and stop, where the saturating tyre slip is most nonlinear).
            Measured: 8 is the smallest power of two without a launch artefact.
        low_speed: m/s, threshold of the rule above (a fixed rule, so runs stay deterministic).
    """

    # body
    mass: float = 900.0
    wheelbase: float = 3.5
    cog_to_front: float = 1.925
    yaw_inertia: float = 2700.0
    cog_height: float = 0.6
    wheel_radius: float = 0.292
    wheel_inertia: float = 1.2
    brake_front_share: float = 0.6
    drive_front_share: float = 0.0
    # tyres
    tire_p_cx1: float = 1.6411
    tire_p_dx1: float = 0.9
    tire_p_ex1: float = 0.46403
    tire_p_kx1: float = 22.303
    tire_p_cy1: float = 1.3507
    tire_p_dy1: float = 0.9
    tire_p_ey1: float = -0.0074722
    tire_p_ky1: float = -21.92
    # steering
    max_steer: float = 0.37
    steer_rate_max: float = 60.0 * _DEG
    steer_tau: float = 0.1
    steering_ratio: float = 29.7
    # drivetrain
    pedal_idle: float = 0.209
    pedal_zero: float = 0.2805
    coast_regen_force: float = 2.8
    regen_fade_speed: float = 1.0
    drive_force_max: float = 2851.0
    drive_power_max: float = 6500.0
    top_speed: float = 11.18
    governor_band: float = 1.0
    drive_tau: float = 0.287
    # brakes
    brake_zero: float = 0.5894
    brake_force_max: float = 3690.0
    brake_tau: float = 0.102
    # resistances
    rolling_resistance: float = 0.0111
    drag_area: float = 1.9
    air_density: float = 1.2
    # integration
    substeps: int = 1
    substeps_low_speed: int = 8
    low_speed: float = 3.0

    def __post_init__(self) -> None:
        positive = (
            "mass wheelbase cog_to_front yaw_inertia cog_height wheel_radius wheel_inertia "
            "tire_p_cx1 tire_p_dx1 tire_p_kx1 tire_p_cy1 tire_p_dy1 max_steer steer_rate_max "
            "steer_tau steering_ratio drive_force_max drive_power_max top_speed governor_band "
            "drive_tau brake_force_max brake_tau air_density regen_fade_speed low_speed"
        ).split()
        for f in fields(self):
            val = getattr(self, f.name)
            if f.name in ("substeps", "substeps_low_speed"):
                if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < 1:
                    raise ValueError(f"GemParams.{f.name} must be an integer >= 1, got {val!r}")
                continue
            if isinstance(val, bool) or not isinstance(val, int | float | np.floating | np.integer):
                raise ValueError(f"GemParams.{f.name} must be a number, got {val!r}")
            if not math.isfinite(val):
                raise ValueError(f"GemParams.{f.name} must be finite, got {val}")
            if f.name in positive and val <= 0:
                raise ValueError(f"GemParams.{f.name} must be > 0, got {val}")
        if not self.cog_to_front < self.wheelbase:
            raise ValueError(
                f"GemParams.cog_to_front ({self.cog_to_front}) must be < wheelbase "
                f"({self.wheelbase})"
            )
        for name in ("brake_front_share", "drive_front_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"GemParams.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.tire_p_ky1 >= 0:
            raise ValueError(
                f"GemParams.tire_p_ky1 must be < 0 (commonroad's sign convention), "
                f"got {self.tire_p_ky1}"
            )
        if self.max_steer >= math.pi / 2:
            raise ValueError(f"GemParams.max_steer must be < pi/2, got {self.max_steer}")
        if not 0.0 <= self.pedal_idle < self.pedal_zero < 1.0:
            raise ValueError(
                "GemParams: need 0 <= pedal_idle < pedal_zero < 1, got "
                f"pedal_idle={self.pedal_idle}, pedal_zero={self.pedal_zero}"
            )
        if not 0.0 <= self.brake_zero < 1.0:
            raise ValueError(f"GemParams.brake_zero must lie in [0, 1), got {self.brake_zero}")
        for name in ("coast_regen_force", "rolling_resistance", "drag_area"):
            if getattr(self, name) < 0:
                raise ValueError(f"GemParams.{name} must be >= 0, got {getattr(self, name)}")

    def replace(self, **changes: Any) -> GemParams:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_toml(self, path: str | Path) -> None:
        """Write every parameter as ``name = value`` under a ``[gem]`` table."""
        lines = ["# nnilqr GEM e6 plant parameters (see nnilqr.vehicles.gem.GemParams)", "[gem]"]
        for f in fields(self):
            val = getattr(self, f.name)
            lines.append(
                f"{f.name} = {int(val)}" if isinstance(val, int) else f"{f.name} = {val!r}"
            )
        Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")

    @classmethod
    def from_toml(cls, path: str | Path) -> GemParams:
        """Read parameters from a TOML file (a ``[gem]`` table or top-level keys); missing keys
        keep their defaults.

        Raises:
            ValueError: unknown key or invalid value, naming the file.
        """
        path = Path(path)
        with path.open("rb") as fh:
            data = tomllib.load(fh)
        table = data.get("gem", data)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"{path}: unknown GemParams key(s) {unknown}")
        try:
            return cls(**table)
        except (ValueError, TypeError) as err:
            raise ValueError(f"{path}: {err}") from err


@lru_cache(maxsize=1)
def _library_tire_defaults() -> Any:
    """commonroad's ADAMS tyre coefficient set (the ones GemParams does not override)."""
    return parameters_vehicle2().tire


def commonroad_parameters(params: GemParams) -> Any:
    """Build commonroad's ``VehicleParameters`` for the GEM from ``params``.

    The library's longitudinal limits are set wide (the drivetrain here limits force), with
    ``v_min = 0`` so that its ``acceleration_constraints`` holds a braked car at rest.
    """
    p = parameters_vehicle2()  # a fresh mutable dataclass; every field the std model reads is set
    p.m = params.mass
    p.a = params.cog_to_front
    p.b = params.wheelbase - params.cog_to_front
    p.I_z = params.yaw_inertia
    p.h_s = params.cog_height
    p.h_cg = params.cog_height
    p.R_w = params.wheel_radius
    p.I_y_w = params.wheel_inertia
    p.T_sb = params.brake_front_share
    p.T_se = params.drive_front_share
    p.steering.min = -params.max_steer
    p.steering.max = params.max_steer
    p.steering.v_min = -params.steer_rate_max
    p.steering.v_max = params.steer_rate_max
    p.longitudinal.v_min = 0.0
    p.longitudinal.v_max = 2.0 * params.top_speed
    p.longitudinal.v_switch = 2.0 * params.top_speed
    p.longitudinal.a_max = 30.0
    tire = dataclasses.replace(
        _library_tire_defaults(),
        p_cx1=params.tire_p_cx1,
        p_dx1=params.tire_p_dx1,
        p_ex1=params.tire_p_ex1,
        p_kx1=params.tire_p_kx1,
        p_cy1=params.tire_p_cy1,
        p_dy1=params.tire_p_dy1,
        p_ey1=params.tire_p_ey1,
        p_ky1=params.tire_p_ky1,
    )
    p.tire = tire
    return p


def brake_force_target(params: GemParams, brake: float) -> float:
    """Brake force (N) the by-wire brake applies at command ``b`` before its lag: zero below
    ``brake_zero``, linear to ``brake_force_max`` at b = 1."""
    q = params
    return q.brake_force_max * max(0.0, brake - q.brake_zero) / (1.0 - q.brake_zero)


def drive_force_target(params: GemParams, pedal: float, v: float) -> float:
    """Motor force (N, at the contact patch) the controller asks for at pedal ``p`` and speed
    ``v`` before the lag: positive above ``pedal_zero`` (peak force, power limit, governor),
    coasting regeneration between ``pedal_idle`` and ``pedal_zero``."""
    q = params
    if pedal >= q.pedal_zero:
        force = q.drive_force_max * (pedal - q.pedal_zero) / (1.0 - q.pedal_zero)
        force = min(force, q.drive_power_max / max(v, 0.5))
        return force * min(1.0, max(0.0, (q.top_speed - v) / q.governor_band))
    depth = min(1.0, (q.pedal_zero - pedal) / (q.pedal_zero - q.pedal_idle))
    return -q.coast_regen_force * depth * min(1.0, max(v, 0.0) / q.regen_fade_speed)


class GemPlant:
    """Simulated GEM e6 (see the module docstring); satisfies :class:`~nnilqr.vehicles.base.Plant`.

    Args:
        params: the parameter set (defaults: calibrated values).
        process_noise: standard deviation (m/s^2) of a random longitudinal acceleration held over
            each control period; the yaw rate gets ``process_noise / wheelbase`` rad/s^2. 0: none.
    """

    spec: VehicleSpec = SPEC
    state_names: tuple[str, ...] = STATE_NAMES

    def __init__(self, params: GemParams | None = None, process_noise: float = 0.0) -> None:
        if params is None:
            params = GemParams()
        if not isinstance(params, GemParams):
            raise ValueError(f"GemPlant: params must be a GemParams, got {type(params).__name__}")
        if not (math.isfinite(process_noise) and process_noise >= 0):
            raise ValueError(
                f"GemPlant: process_noise must be finite and >= 0, got {process_noise}"
            )
        self.params = params
        self.process_noise = float(process_noise)
        self._cr = commonroad_parameters(params)
        self._rng = np.random.default_rng(0)
        self.clipped_commands = 0
        self._x: list[float] = [0.0] * 9  # commonroad std state x1..x9
        self._drive = 0.0
        self._brake = 0.0
        self._rate = 0.0
        self._accel = 0.0
        self._built = params
        self.reset()

    def set_scales(self, mass: float = 1.0, friction: float = 1.0) -> None:
        """Scale the mass (a payload; the yaw inertia with it) and the tyres' peak friction
        (``tire_p_dx1``, ``tire_p_dy1``) relative to the parameters the plant was built with,
        mid-run (the state is kept); ``set_scales()`` restores them (``nnilqr.faults``).

        Raises:
            ValueError: a scale that is not finite and > 0.
        """
        for name, val in (("mass", mass), ("friction", friction)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"GemPlant.set_scales: {name} must be finite and > 0, got {val}")
        b = self._built
        self.params = dataclasses.replace(
            b,
            mass=b.mass * mass,
            yaw_inertia=b.yaw_inertia * mass,
            tire_p_dx1=b.tire_p_dx1 * friction,
            tire_p_dy1=b.tire_p_dy1 * friction,
        )
        self._cr = commonroad_parameters(self.params)

    # ------------------------------------------------------------------ state in and out
    def reset(
        self, seed: int | None = None, state: ArrayLike | Mapping[str, float] | None = None
    ) -> NDArray[np.float64]:
        """Reset to ``state`` (a mapping name -> value over :data:`STATE_NAMES`, or an array
        ``[p]`` in that order; None: at rest at the origin). Wheel speeds not given roll with
        ``v`` (commonroad's ``init_std``); ``accel`` is ignored. Returns the state ``[p]``.

        Raises:
            ValueError: unknown name, wrong length, non-finite value, v < 0, |steer| > max_steer.
        """
        self._rng = np.random.default_rng(seed)
        self.clipped_commands = 0
        vals: dict[str, float] = {}
        if state is not None:
            if isinstance(state, Mapping):
                unknown = sorted(set(state) - set(STATE_NAMES))
                if unknown:
                    raise ValueError(
                        f"GemPlant.reset: unknown state name(s) {unknown}; known: {STATE_NAMES}"
                    )
                vals = {k: float(v) for k, v in state.items()}
            else:
                arr = np.asarray(state, dtype=np.float64)
                if arr.shape != (len(STATE_NAMES),):
                    raise ValueError(
                        f"GemPlant.reset: state array must have shape "
                        f"({len(STATE_NAMES)},) for {STATE_NAMES}, got {arr.shape}"
                    )
                vals = dict(zip(STATE_NAMES, arr.tolist(), strict=True))
        bad = [k for k, v in vals.items() if not math.isfinite(v)]
        if bad:
            raise ValueError(f"GemPlant.reset: non-finite state entries {bad}")
        v = vals.get("v", 0.0)
        steer = vals.get("steer", 0.0)
        if v < 0:
            raise ValueError(f"GemPlant.reset: v must be >= 0 (the GEM does not reverse), got {v}")
        if abs(steer) > self.params.max_steer:
            raise ValueError(
                f"GemPlant.reset: |steer| = {abs(steer)} exceeds max_steer {self.params.max_steer}"
            )
        core = [
            vals.get("x", 0.0),
            vals.get("y", 0.0),
            steer,
            v,
            vals.get("heading", 0.0),
            vals.get("yaw_rate", 0.0),
            vals.get("slip_angle", 0.0),
        ]
        x = init_std(core, self._cr)
        if "omega_front" in vals:
            x[7] = max(0.0, vals["omega_front"])
        if "omega_rear" in vals:
            x[8] = max(0.0, vals["omega_rear"])
        self._x = [float(a) for a in x]
        self._drive = vals.get("drive_force", 0.0)
        self._brake = max(0.0, vals.get("brake_force", 0.0))
        self._rate = vals.get("steer_rate", 0.0)
        self._accel = 0.0
        return self.state

    @property
    def state(self) -> NDArray[np.float64]:
        """The true state ``[p]`` in :data:`STATE_NAMES` order."""
        x = self._x
        rate = steering_constraints(x[2], self._rate, self._cr.steering)
        return np.array(
            [
                x[0],
                x[1],
                x[4],
                x[2],
                x[3],
                rate,
                x[5],
                x[6],
                self._accel,
                x[7],
                x[8],
                self._drive,
                self._brake,
            ],
            dtype=np.float64,
        )

    # ------------------------------------------------------------------ dynamics
    def _jacobian(self, u: list[float], f0: list[float]) -> NDArray[np.float64]:
        """Forward-difference Jacobian ``[9, 5]`` of the library's right-hand side with respect
        to the implicitly solved states (:data:`_IMPLICIT`)."""
        x = self._x
        jac = np.empty((9, len(_IMPLICIT)))
        for j, i in enumerate(_IMPLICIT):
            eps = 1e-6 * max(1.0, abs(x[i]))
            xp = list(x)
            xp[i] += eps
            fp = self._rhs(xp, u)
            for r in range(9):
                jac[r, j] = (fp[r] - f0[r]) / eps
        return jac

    def _rhs(self, x: list[float], u: list[float]) -> list[float]:
        """Right-hand side ``[9]`` of the std state ``x [9]`` under ``u = (steering velocity,
        acceleration) [2]``: commonroad's std model, or :meth:`_sliding_rhs` while a wheel
        travels backwards along its own axis (a spinning car) faster than the library's
        kinematic speed.

        The library's tyre slips assume forward travel of each wheel: its longitudinal slip
        divides by ``max(0, u_w)`` (``u_w`` the wheel's speed along its axis) and its slip
        angles are ``atan`` of a ratio, so once a spinning car's wheel moves backwards, its
        locked-wheel force pushes the car along that motion: the car gains energy (speed rose
        from 2.4 to 18 m/s at peak friction 0.3, full brake, no throttle).
        """
        if x[3] > _V_KINEMATIC:
            v, steer, yaw_rate, beta = x[3], x[2], x[5], x[6]
            u_rear = v * math.cos(beta)
            u_front = u_rear * math.cos(steer) + (
                v * math.sin(beta) + self._cr.a * yaw_rate
            ) * math.sin(steer)
            if min(u_rear, u_front) < 0.0:
                return self._sliding_rhs(x, u)
        return vehicle_dynamics_std(x, u, self._cr)

    def _sliding_rhs(self, x: list[float], u: list[float]) -> list[float]:
        """Right-hand side ``[9]`` of a spinning body, a wheel sliding backwards (states and
        inputs as :meth:`_rhs`). The wheels cannot turn backwards (the library and this plant
        keep wheel spin >= 0), so they are held at rest and each axle's tyre slides: Coulomb
        friction opposite its contact-patch velocity, of the full-slide force of the library's
        own lateral Pacejka curve at the axle's load (continuous with its lateral force at
        +-90 deg), made linear below ``_V_SLIDE`` m/s of patch speed. Every tyre force opposes
        its patch's velocity, so the body's kinetic energy (translation and yaw) can only
        decrease."""
        p = self._cr
        g = 9.81
        lf, lr, m = p.a, p.b, p.m
        v, yaw, yaw_rate, beta = x[3], x[4], x[5], x[6]
        vx, vy = v * math.cos(beta), v * math.sin(beta)
        fx = fy = mz = 0.0
        for load, arm in (
            (m * (-u[1] * p.h_s + g * lr) / (lf + lr), lf),
            (m * (u[1] * p.h_s + g * lf) / (lf + lr), -lr),
        ):
            cy = vy + arm * yaw_rate  # contact patch velocity (vx, cy), body frame
            slide = abs(formula_lateral(0.5 * math.pi, 0.0, max(load, 0.0), p.tire)[0])
            k = slide / max(math.hypot(vx, cy), _V_SLIDE)
            fx -= k * vx
            fy -= k * cy
            mz -= arm * k * cy
        ax, ay = fx / m, fy / m  # body-frame acceleration less the rotation terms
        return [
            v * math.cos(beta + yaw),
            v * math.sin(beta + yaw),
            steering_constraints(x[2], u[0], p.steering),
            (vx * ax + vy * ay) / v,
            yaw_rate,
            mz / p.I_z,
            (vx * ay - vy * ax) / (v * v) - yaw_rate,
            -x[7] / _WHEEL_STOP_TAU,
            -x[8] / _WHEEL_STOP_TAU,
        ]

    def _kinetic_energy(self) -> float:
        """J, kinetic energy of the body (translation and yaw) and the two wheels."""
        x, p = self._x, self._cr
        return 0.5 * (p.m * x[3] ** 2 + p.I_z * x[5] ** 2 + p.I_y_w * (x[7] ** 2 + x[8] ** 2))

    def _passive_step(self, u: list[float], h: float, passive: bool, depth: int = 0) -> None:
        """:meth:`_rosenbrock_euler` over ``h``; when ``passive`` (no motor force pushes: only
        brakes, resistances and tyres act) a step that raised the kinetic energy is an
        integration error (a linearly-implicit step across the tyre curves' kinks at +-90 deg
        of slip): it is redone as two half steps, down to 1/8, and what energy remains gained
        is removed by scaling the velocities (speed, yaw rate, wheel spins)."""
        if not passive:
            self._rosenbrock_euler(u, h)
            return
        x = self._x
        e0 = self._kinetic_energy()
        saved = list(x)
        self._rosenbrock_euler(u, h)
        if self._kinetic_energy() <= e0:
            return
        if depth < 3:
            x[:] = saved
            self._passive_step(u, 0.5 * h, passive, depth + 1)
            self._passive_step(u, 0.5 * h, passive, depth + 1)
        e1 = self._kinetic_energy()
        if e1 > e0:
            scale = math.sqrt(e0 / e1)
            for i in (3, 5, 7, 8):
                x[i] *= scale

    def _rosenbrock_euler(self, u: list[float], h: float) -> None:
        """One linearly-implicit Euler step of commonroad's std model with input ``u`` held:
        ``(I - h J) dz = h f(z)`` on the states of :data:`_IMPLICIT`."""
        x = self._x
        # steering angle first, with the library's limit-constrained rate: the tyres of this
        # step see the end-of-step angle (as implicit Euler does)
        x[2] += h * steering_constraints(x[2], u[0], self._cr.steering)
        f0 = self._rhs(list(x), u)
        jac = self._jacobian(u, f0)
        f0a = np.asarray(f0)
        w = _EYE - h * jac[_IMPLICIT_LIST, :]
        dz = np.linalg.solve(w, h * f0a[_IMPLICIT_LIST])
        lin = jac @ dz  # first-order change of every rate over the step
        for j, i in enumerate(_IMPLICIT):
            x[i] += float(dz[j])
        for i in (0, 1, 4):  # positions and heading: trapezoid on the linearised rates
            x[i] += h * (f0[i] + 0.5 * float(lin[i]))

    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """Advance one control period ``SPEC.dt`` under ``u = (throttle, brake, steer_rate_cmd)``
        ``[3]``; a non-finite or out-of-bound command is replaced/clipped
        (:func:`~nnilqr.vehicles.base.sanitize_command`) and counted in ``clipped_commands``.
        Returns the true state ``[p]``."""
        u_safe, changed = sanitize_command(u, SPEC)
        if changed:
            self.clipped_commands += 1
        pedal, brake, rate_cmd = (float(a) for a in u_safe)
        q = self.params
        x = self._x
        n = q.substeps_low_speed if x[3] < q.low_speed else q.substeps
        h = SPEC.dt / n
        keep_d = math.exp(-h / q.drive_tau)
        keep_b = math.exp(-h / q.brake_tau)
        keep_s = math.exp(-h / q.steer_tau)
        weight = q.mass * 9.81
        v_start = x[3]
        for _ in range(n):
            v = x[3]
            self._drive += (drive_force_target(q, pedal, v) - self._drive) * (1.0 - keep_d)
            self._brake += (brake_force_target(q, brake) - self._brake) * (1.0 - keep_b)
            self._rate += (rate_cmd - self._rate) * (1.0 - keep_s)
            resist = self._brake + q.rolling_resistance * weight
            if v > 0.0:
                force = self._drive - resist - 0.5 * q.air_density * q.drag_area * v * v
            else:  # at rest: brake and rolling resistance hold up to their force, never push back
                force = max(0.0, self._drive - resist)
            self._passive_step([self._rate, force / q.mass], h, self._drive <= 0.0)
            if x[3] <= 0.0:  # came to rest within the sub-step: stop, do not reverse
                x[3] = 0.0
                x[5] = 0.0
                x[6] = 0.0
            x[7] = max(0.0, x[7])
            x[8] = max(0.0, x[8])
            x[2] = min(q.max_steer, max(-q.max_steer, x[2]))
        if self.process_noise > 0.0:
            e = self._rng.standard_normal(2) * self.process_noise * SPEC.dt
            if x[3] > 0.0:
                x[3] = max(0.0, x[3] + float(e[0]))
                x[5] += float(e[1]) / q.wheelbase
        self._accel = (x[3] - v_start) / SPEC.dt
        return self.state


# ---------------------------------------------------------------------------- calibration
#: groups of GemParams fields that ``calibrate(free=...)`` accepts by name
FREE_GROUPS: dict[str, tuple[str, ...]] = {
    "drive gains": ("drive_force_max",),
    "deadband": ("pedal_zero",),
    "coast": ("coast_regen_force",),
    "lag": ("drive_tau",),
    "brake": ("brake_force_max", "brake_zero"),
    "brake lag": ("brake_tau",),
    "rolling": ("rolling_resistance",),
    "drag": ("drag_area",),
    "power": ("drive_power_max",),
}
_BOUNDS: dict[str, tuple[float, float]] = {
    "drive_force_max": (200.0, 8000.0),
    "pedal_zero": (0.215, 0.6),
    "coast_regen_force": (0.0, 1500.0),
    "drive_tau": (0.02, 3.0),
    "brake_force_max": (200.0, 15000.0),
    "brake_zero": (0.0, 0.9),
    "brake_tau": (0.02, 2.0),
    "rolling_resistance": (0.0, 0.1),
    "drag_area": (0.0, 6.0),
    "drive_power_max": (500.0, 30000.0),
}


def _check_log(
    commands: ArrayLike, speed: ArrayLike, segment: ArrayLike | None, steer: ArrayLike | None
) -> tuple[NDArray, NDArray, NDArray, NDArray | None]:
    cmd = np.asarray(commands, dtype=np.float64)
    v = np.asarray(speed, dtype=np.float64)
    if cmd.ndim != 2 or cmd.shape[1] != 3:
        raise ValueError(f"commands must have shape [T, 3] {SPEC.control_names}, got {cmd.shape}")
    t = cmd.shape[0]
    if v.shape != (t,):
        raise ValueError(f"speed must have shape [{t}] like commands, got {v.shape}")
    seg = np.zeros(t, dtype=np.int64) if segment is None else np.asarray(segment)
    if seg.shape != (t,):
        raise ValueError(f"segment must have shape [{t}] like commands, got {seg.shape}")
    st = None if steer is None else np.asarray(steer, dtype=np.float64)
    if st is not None and st.shape != (t,):
        raise ValueError(f"steer must have shape [{t}] like commands, got {st.shape}")
    for name, arr in (("commands", cmd), ("speed", v), ("steer", st)):
        if arr is not None and not np.all(np.isfinite(arr)):
            rows = np.flatnonzero(~np.isfinite(arr).reshape(t, -1).all(axis=1))
            raise ValueError(f"{name} has {rows.size} non-finite row(s), first at row {rows[0]}")
    return cmd, v, seg, st


def replay(
    params: GemParams,
    commands: ArrayLike,
    speed: ArrayLike,
    window: tuple[int, int],
    steer: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Replay ``commands[start:stop-1]`` open loop from the logged ``speed[start]`` (and
    ``steer[start]``, clipped to the angle limit); lag states start at their steady value.
    Returns the simulated speed ``[stop - start]`` (the first entry is the logged one)."""
    cmd = np.asarray(commands, dtype=np.float64)
    v = np.asarray(speed, dtype=np.float64)
    a, b = window
    plant = GemPlant(params)
    v0 = max(0.0, float(v[a]))
    init = {
        "v": v0,
        "drive_force": drive_force_target(params, float(cmd[a, 0]), v0),
        "brake_force": brake_force_target(params, float(cmd[a, 1])),
    }
    if steer is not None:
        init["steer"] = float(np.clip(np.asarray(steer)[a], -params.max_steer, params.max_steer))
    plant.reset(seed=0, state=init)
    out = np.empty(b - a)
    out[0] = v0
    iv = _IDX["v"]
    for k in range(a, b - 1):
        out[k - a + 1] = plant.step(cmd[k])[iv]
    return out


def _residuals(
    params: GemParams,
    cmd: NDArray,
    v: NDArray,
    windows: Sequence[tuple[int, int]],
    steer: NDArray | None,
) -> NDArray[np.float64]:
    return np.concatenate(
        [replay(params, cmd, v, w, steer)[1:] - v[w[0] + 1 : w[1]] for w in windows]
    )


def replay_rmse(
    params: GemParams,
    commands: ArrayLike,
    speed: ArrayLike,
    segment: ArrayLike | None,
    dt: float,
    *,
    steer: ArrayLike | None = None,
    window_s: float = 10.0,
    windows: Sequence[tuple[int, int]] | None = None,
) -> float:
    """Speed RMSE (m/s) of the plant replaying ``commands [T, 3]`` open loop over 10 s windows,
    each re-initialised at the logged ``speed [T]``; ``windows`` overrides the window split."""
    cmd, v, seg, st = _check_log(commands, speed, segment, steer)
    _check_dt(dt)
    ws = replay_windows(seg, dt, window_s) if windows is None else list(windows)
    if not ws:
        raise ValueError(f"no {window_s} s window fits in the log ({v.size} rows at dt={dt})")
    r = _residuals(params, cmd, v, ws, st)
    return float(np.sqrt(np.mean(r * r)))


def _check_dt(dt: float) -> None:
    if abs(dt - SPEC.dt) > 1e-6:
        raise ValueError(f"dt={dt}: the GEM plant steps at {SPEC.dt} s; resample the log first")


def _resolve_free(free: Sequence[str]) -> tuple[str, ...]:
    names: list[str] = []
    known = {f.name for f in fields(GemParams)}
    for item in free:
        group = FREE_GROUPS.get(item, (item,) if item in _BOUNDS else None)
        if group is None:
            hint = sorted(FREE_GROUPS) + sorted(_BOUNDS)
            what = "is not calibratable" if item in known else "is unknown"
            raise ValueError(f"calibrate: free parameter {item!r} {what}; choose from {hint}")
        names.extend(g for g in group if g not in names)
    return tuple(names)


def calibrate(
    commands: ArrayLike,
    speed: ArrayLike,
    segment: ArrayLike | None,
    dt: float,
    *,
    steer: ArrayLike | None = None,
    free: Sequence[str] = ("drive gains", "deadband", "coast", "lag", "brake", "rolling"),
    x0: GemParams | None = None,
    window_s: float = 10.0,
    windows: Sequence[tuple[int, int]] | None = None,
    max_evaluations: int = 60,
    diff_step: float = 0.02,
) -> tuple[GemParams, CalibrationReport]:
    """Fit the plant's free parameters to a logged drive by open-loop replay.

    Replays ``commands [T, 3]`` over ``window_s`` windows (never across a change of
    ``segment [T]``), each re-initialised at the logged ``speed [T]`` (and ``steer [T]``, road-wheel
    angle rad, when given), and minimises the speed residuals with
    ``scipy.optimize.least_squares`` (trust-region reflective, bounded, parameters scaled by their
    start values).

    Args:
        free: GemParams field names or group names of :data:`FREE_GROUPS`.
        x0: start point and the values of everything not fitted (default: ``GemParams()``).
        windows: explicit ``(start, stop)`` windows (e.g. a training split) instead of all.
        max_evaluations: evaluation budget of the optimizer.
        diff_step: relative finite-difference step of the optimizer's Jacobian; large enough
            (2 %) to step over the replay's small non-smooth kinks (clamps at rest, dead bands).

    Returns:
        ``(fitted GemParams, CalibrationReport)``.
    """
    cmd, v, seg, st = _check_log(commands, speed, segment, steer)
    _check_dt(dt)
    base = GemParams() if x0 is None else x0
    names = _resolve_free(free)
    ws = replay_windows(seg, dt, window_s) if windows is None else list(windows)
    if not ws:
        raise ValueError(f"no {window_s} s window fits in the log ({v.size} rows at dt={dt})")
    start = np.array([getattr(base, n) for n in names], dtype=np.float64)
    lo = np.array([_BOUNDS[n][0] for n in names])
    hi = np.array([_BOUNDS[n][1] for n in names])
    start = np.clip(start, lo, hi)
    scale = np.maximum(np.abs(start), 1e-3)

    def make(z: NDArray) -> GemParams:
        return base.replace(**{n: float(val) for n, val in zip(names, z * scale, strict=True)})

    def fun(z: NDArray) -> NDArray:
        try:
            return _residuals(make(z), cmd, v, ws, st)
        except ValueError:  # e.g. pedal_zero pushed next to pedal_idle: a large, finite penalty
            return np.full(sum(b - a - 1 for a, b in ws), 1e3)

    r0 = fun(start / scale)
    sol = least_squares(
        fun,
        start / scale,
        bounds=(lo / scale, hi / scale),
        x_scale=1.0,
        diff_step=diff_step,
        max_nfev=max_evaluations,
        xtol=1e-6,
        ftol=1e-6,
    )
    fitted = make(sol.x)
    report = CalibrationReport(
        free=names,
        initial=tuple(float(a) for a in start),
        fitted=tuple(float(getattr(fitted, n)) for n in names),
        channels=RMSE_CHANNELS,
        rmse_initial=(float(np.sqrt(np.mean(r0 * r0))),),
        rmse_fitted=(float(np.sqrt(np.mean(sol.fun * sol.fun))),),
        windows=len(ws),
        evaluations=int(sol.nfev),
        success=bool(sol.success),
        message=str(sol.message),
    )
    return fitted, report


# ---------------------------------------------------------------------------- naive baseline
@dataclass(frozen=True)
class FirstOrderLag:
    """Naive baseline ``v' = (k_p p - k_b b - c - v) / tau`` (v >= 0), fitted by linear least
    squares on one-step speed differences.

    Attributes:
        k_throttle: m/s per unit pedal.
        k_brake: m/s per unit brake.
        offset: m/s.
        tau: s.
    """

    k_throttle: float
    k_brake: float
    offset: float
    tau: float

    def __post_init__(self) -> None:
        for f in fields(self):
            if not math.isfinite(getattr(self, f.name)):
                raise ValueError(f"FirstOrderLag.{f.name} must be finite")
        if self.tau <= 0:
            raise ValueError(f"FirstOrderLag.tau must be > 0, got {self.tau}")


def fit_first_order_lag(
    commands: ArrayLike,
    speed: ArrayLike,
    segment: ArrayLike | None,
    dt: float,
    rows: NDArray[np.int64] | None = None,
) -> FirstOrderLag:
    """Least-squares fit of :class:`FirstOrderLag` to ``(v[t+1]-v[t])/dt`` on
    ``[1, p, b, v]`` at rows ``rows`` (default: every row whose successor is in the same
    segment)."""
    cmd, v, seg, _ = _check_log(commands, speed, segment, None)
    ok = np.flatnonzero(seg[1:] == seg[:-1])
    if rows is not None:
        ok = np.intersect1d(ok, np.asarray(rows))
    if ok.size < 4:
        raise ValueError(f"fit_first_order_lag: only {ok.size} usable rows")
    a = np.column_stack([np.ones(ok.size), cmd[ok, 0], cmd[ok, 1], v[ok]])
    y = (v[ok + 1] - v[ok]) / dt
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    c0, cp, cb, cv = (float(c) for c in coef)
    if cv >= 0:
        raise ValueError(f"fit_first_order_lag: fitted speed coefficient {cv} >= 0 (no lag)")
    tau = -1.0 / cv
    return FirstOrderLag(k_throttle=cp * tau, k_brake=-cb * tau, offset=-c0 * tau, tau=tau)


def lag_replay_rmse(
    model: FirstOrderLag,
    commands: ArrayLike,
    speed: ArrayLike,
    segment: ArrayLike | None,
    dt: float,
    *,
    window_s: float = 10.0,
    windows: Sequence[tuple[int, int]] | None = None,
) -> float:
    """The :func:`replay_rmse` figure for the naive first-order lag (forward Euler at ``dt``)."""
    cmd, v, seg, _ = _check_log(commands, speed, segment, None)
    ws = replay_windows(seg, dt, window_s) if windows is None else list(windows)
    if not ws:
        raise ValueError(f"no {window_s} s window fits in the log ({v.size} rows at dt={dt})")
    res = []
    for a, b in ws:
        sim = float(v[a])
        for k in range(a, b - 1):
            target = model.k_throttle * cmd[k, 0] - model.k_brake * cmd[k, 1] - model.offset
            sim = max(0.0, sim + dt * (target - sim) / model.tau)
            res.append(sim - v[k + 1])
    r = np.asarray(res)
    return float(np.sqrt(np.mean(r * r)))


_STEER_INDEX = STATE_NAMES.index("steer")


def joystick_command(
    stick: ArrayLike, state: ArrayLike, params: GemParams | None = None
) -> NDArray[np.float64]:
    """A person's joystick on the GEM: stick ``[2]`` in [-1, 1], plant state ``[p]`` ->
    (throttle, brake, steer_rate_cmd) ``[3]``.

    Axis 0 > 0 presses the pedal from its released value ``pedal_idle`` to 1; axis 0 < 0
    releases it and brakes with ``-axis 0`` (never pedal and brake at once). Axis 1 sets a
    target road-wheel angle ``axis 1 * max_steer`` that the steering-rate command chases with
    time constant :data:`JOYSTICK_STEER_CHASE_S`, clipped to ±60 deg/s.
    """
    p = GemParams() if params is None else params
    a, b = (float(c) for c in np.clip(np.asarray(stick, dtype=np.float64), -1.0, 1.0))
    throttle = p.pedal_idle + max(a, 0.0) * (1.0 - p.pedal_idle)
    brake = max(-a, 0.0)
    steer = float(np.asarray(state, dtype=np.float64)[_STEER_INDEX])
    rate = (b * p.max_steer - steer) / JOYSTICK_STEER_CHASE_S
    lo, hi = SPEC.lower_array[2], SPEC.upper_array[2]
    return np.array([throttle, brake, float(np.clip(rate, lo, hi))])


RMSE_CHANNELS: tuple[str, ...] = ("v m/s",)
"""The channels a calibration compares, with units."""

DEFAULT_FREE: tuple[str, ...] = ("drive gains", "deadband", "coast", "lag", "brake", "rolling")
"""What :func:`calibrate` fits by default (groups of :data:`FREE_GROUPS`)."""


# ---------------------------------------------------------------------------- nominal model
_P0 = GemParams()
#: the drive-by-wire's throttle and brake, never pressed together: the throttle released reads
#: ``pedal_idle``, braking begins at the calibrated ``brake_zero`` (vehicles/tracking.py,
#: "Pedals")
PEDALS = Pedals.of(
    SPEC.control_names, SPEC.lower, SPEC.upper, idle=_P0.pedal_idle, brake_start=_P0.brake_zero
)
_G = 9.81


def _softplus_hinge(x: Any, width: float) -> Any:
    """``max(x, 0)`` smoothed over ``width``: ``width * softplus(x / width)`` (so a pedal below
    its dead band still has a small, nonzero derivative for iLQR to follow)."""
    import jax

    return width * jax.nn.softplus(x / width)


@dataclass(frozen=True)
class GemNominal:
    """Nominal GEM model of the learned state ``(v, steer_rate)`` (the ``ilqr-nominal``
    ablation, no learning).

    ``model_step(xm [2], u [3], None) -> xm_next [2]`` (:func:`nominal_model_step`)::

        a        = a_drive(throttle, v) - a_brake(brake) - resist_accel tanh(v / 0.2) - drag v^2
        v'       = max(v + a dt, 0)                                   # no reversing
        rate'    = rate + (1 - exp(-dt / steer_tau)) (steer_rate_cmd - rate)

    with ``a_drive = min(drive_accel h(throttle - pedal_zero) / (1 - pedal_zero), power_accel /
    max(v, 0.5))`` and ``a_brake = brake_accel h(brake - brake_zero) / (1 - brake_zero)``, ``h``
    the hinge ``max(x, 0)`` smoothed over ``deadband_width`` (:func:`_softplus_hinge`).

    Lags per channel: steering rate, first order with ``steer_tau`` (exact discretisation);
    throttle and brake, quasi-static (lag 0): the learned model's state ``(v, steer_rate)``
    has no place for a lagged force (the tracking problems carry only that state), so the
    plant's drivetrain lag (0.29 s) and brake lag (0.10 s) are not modelled -- like the
    learned MLP, which sees the same state. The numbers are the plant's own
    (:class:`GemParams` defaults: the TAMU calibration and the published motor power): the
    ablation asks what LEARNING buys over a physics model with the right parameters, not over a
    wrong one. Tyres, slip, the governor and coasting regeneration are left out.

    Attributes:
        steer_tau: s, steering actuator lag (GemParams.steer_tau = 0.1, an estimate).
        drive_accel: m/s^2 at full pedal: drive_force_max / mass = 2851 / 900.
        power_accel: m^2/s^3, motor power / mass = 6500 / 900 (accel <= power_accel / v).
        pedal_zero: end of the pedal dead band (GemParams.pedal_zero).
        brake_accel: m/s^2 at full brake: brake_force_max / mass = 3690 / 900.
        brake_zero: end of the brake dead band (GemParams.brake_zero).
        resist_accel: m/s^2, rolling resistance c_rr g = 0.0111 * 9.81.
        drag: 1/m, 0.5 rho C_d A / mass = 0.5 * 1.2 * 1.9 / 900.
        deadband_width: smoothing width of the dead-band hinges, in pedal travel. Default 0.1:
            wide enough that iLQR, starting from released pedals, sees the throttle's effect
            through the dead band (measured: with 0.02 the derivative there is ~1e-6 m/s^2 per
            unit of pedal, the MPC never pressed the pedal and the car sat at the start until
            the time limit). Its price: at the dead band's edge the model predicts 0.3 m/s^2
            the plant does not give.
    """

    steer_tau: float = _P0.steer_tau
    drive_accel: float = _P0.drive_force_max / _P0.mass
    power_accel: float = _P0.drive_power_max / _P0.mass
    pedal_zero: float = _P0.pedal_zero
    brake_accel: float = _P0.brake_force_max / _P0.mass
    brake_zero: float = _P0.brake_zero
    resist_accel: float = _P0.rolling_resistance * _G
    drag: float = 0.5 * _P0.air_density * _P0.drag_area / _P0.mass
    deadband_width: float = 0.1

    def __post_init__(self) -> None:
        for name in ("steer_tau", "drive_accel", "power_accel", "brake_accel", "deadband_width"):
            check_field(self, name, strict=True)
        for name in ("resist_accel", "drag"):
            check_field(self, name, strict=False)
        for name in ("pedal_zero", "brake_zero"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v < 1.0):
                raise ValueError(f"GemNominal.{name} must lie in [0, 1), got {v!r}")


def nominal_model_step(nominal: GemNominal | None = None) -> ModelStep:
    """The nominal model as a tracking problem's ``model_step(xm [2], u [3], None) -> [2]``
    (a pure JAX function; see :class:`GemNominal`)."""
    import jax.numpy as jnp

    g = GemNominal() if nominal is None else nominal
    if not isinstance(g, GemNominal):
        raise ValueError(f"gem nominal model: need a GemNominal, got {g!r}")
    dt = SPEC.dt
    keep_s = math.exp(-dt / g.steer_tau)

    def step(xm: Any, u: Any, model_params: Any) -> Any:
        v, rate = xm[0], xm[1]
        w = g.deadband_width
        drive = g.drive_accel * _softplus_hinge(u[0] - g.pedal_zero, w) / (1 - g.pedal_zero)
        drive = jnp.minimum(drive, g.power_accel / jnp.maximum(v, 0.5))
        brake = g.brake_accel * _softplus_hinge(u[1] - g.brake_zero, w) / (1 - g.brake_zero)
        a = drive - brake - g.resist_accel * jnp.tanh(v / 0.2) - g.drag * v * v
        v_next = jnp.maximum(v + a * dt, 0.0)
        rate_next = keep_s * rate + (1.0 - keep_s) * u[2]
        return jnp.stack([v_next, rate_next])

    return step


# ---------------------------------------------------------------------------- definition
DEFAULT_WEIGHTS = TrackingWeights(control=(0.05, 0.01, 0.1))
"""Cost weights: ``B`` = 0.05 on the pedal, 0.01 on the brake, 0.1 (s/rad)^2 on the
steering-rate command; ``A`` the ``TrackingWeights`` defaults.

Why the pedal costs five times the brake (chosen before :data:`PEDALS` fed the model one net
pedal, which now keeps it off that combination altogether): the MLP learns from joystick
driving, where the pedal and the brake are never pressed together, so its prediction for both
at once is an extrapolation, and on the trained GEM model it is wrong (at 7 m/s, pedal 0.65
with brake 0.8 predicts -6 m/s^2; the plant decelerates at 1.2 m/s^2, at 2.0 on the brake
alone). With a pedal weight of 0.01 the MPC used that combination to brake, and ran up to 3-4
m/s too fast where the reference slows (MVE 3.2-4.0 m/s on the five paper tracks against
0.8-1.0 for the baselines). Measured on those tracks (frenet, seed 0, the ``nnilqr paper``
model): pedal weight 0.03 / 0.05 / 0.1 gave MVE up to 0.90 / 0.35 / 1.13 m/s, and 0.3 kept the
car at rest (the pedal's dead band hides small pedal commands from the model's gradient); with
0.05 the true ACE changed by -0.01 to +0.01 m, the true MCE on gem-combination rose from 0.45
to 0.57 m (the baselines': 0.54-0.71)."""


def _problem(
    model_step: ModelStep,
    horizon_points: int,
    formulation: str = "frenet",
    weights: TrackingWeights | None = None,
) -> TrackingProblem:
    return bicycle_problem(
        model_step,
        vehicle=SPEC.name,
        control_names=SPEC.control_names,
        bounds=(SPEC.lower, SPEC.upper),
        weights=DEFAULT_WEIGHTS if weights is None else weights,
        wheelbase=_P0.wheelbase,
        max_steer=_P0.max_steer,
        dt=SPEC.dt,
        horizon_points=horizon_points,
        formulation=formulation,
        pedals=PEDALS,
    )


def make_plant(file: Path | None = None, terrain: str | None = None) -> tuple[Plant, dict]:
    """The plant with default parameters or those of a TOML ``file`` (from calibrate); the GEM
    has no terrain option. Returns ``(plant, parameters as a dict)``."""
    params = GemParams.from_toml(file) if file is not None else GemParams()
    return GemPlant(params), dataclasses.asdict(params)


def _joystick(plant: Plant) -> Any:
    """The joystick bound to the plant's own parameters (pedal idle, steering limit)."""
    params = getattr(plant, "params", None)
    return lambda stick, state: joystick_command(stick, state, params=params)


def calibrate_log(job: CalibrationJob) -> CalibrationResult:
    """The vehicle's calibration (``VehicleDef.calibration``): fit on the job's ``fit`` rows
    of a uniform 30 Hz log (v, throttle, brake, steer_rate_cmd, and steer when logged), compare
    the plant, the start parameters and a first-order lag on its ``held`` rows (speed RMSE).
    The GEM plant has no terrains; scipy's least_squares reports no evaluations, so
    ``job.progress`` is not called; ``job.free`` defaults to :data:`DEFAULT_FREE`."""
    log, fit, held, segment = job.log, job.fit, job.held, job.segment
    window_s, start = job.window_s, job.start
    cmd = np.column_stack([log[c] for c in SPEC.control_names])
    v = log["v"]
    steer = log["steer"] if "steer" in log else None
    x0 = GemParams.from_toml(start) if start else GemParams()
    st_fit = None if steer is None else steer[fit]
    st_held = None if steer is None else steer[held]
    params, rep = calibrate(
        cmd[fit], v[fit], segment[fit], SPEC.dt, steer=st_fit, free=job.free or DEFAULT_FREE,
        x0=x0, window_s=window_s, max_evaluations=job.budget,
    )  # fmt: skip
    lag = fit_first_order_lag(cmd[fit], v[fit], segment[fit], SPEC.dt)
    h = (cmd[held], v[held], segment[held], SPEC.dt)
    rows = (
        ("plant, calibrated", (replay_rmse(params, *h, steer=st_held, window_s=window_s),)),
        ("plant, start parameters", (replay_rmse(x0, *h, steer=st_held, window_s=window_s),)),
        ("first-order lag", (lag_replay_rmse(lag, *h, window_s=window_s),)),
    )
    return CalibrationResult(params, rep, ("v RMSE m/s",), rows, params.to_toml)


DEFINITION = VehicleDef(
    spec=SPEC,
    kinematics="kinematic-bicycle",
    command_interface="pedals-steer-rate",
    description="Polaris GEM e6 car (commonroad drift model + drivetrain), 30 Hz, "
    "x = (v, steer_rate)",
    problem=_problem,
    nominal_model=nominal_model_step,
    make_plant=make_plant,
    joystick=_joystick,
    log_channels=LOG_CHANNELS,
    default_horizon=DEFAULT_HORIZON,
    default_weights=DEFAULT_WEIGHTS,
    top_speed=_P0.top_speed,
    geometry={
        "wheelbase": _P0.wheelbase,
        "max_steer": _P0.max_steer,
        "cog_to_front": _P0.cog_to_front,
    },
    calibration=calibrate_log,
    calibration_channels=("v", *SPEC.control_names, "steer"),
)
"""The GEM as the rest of nnilqr sees it."""
