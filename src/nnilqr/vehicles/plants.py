"""Plants of the vehicle families that a vehicle file names: the simulated ground truth.

One plant per kinematics family (``families.py`` picks it), each satisfying
:class:`nnilqr.vehicles.base.Plant` (deterministic for a seed, counts clipped commands, never
integrates a non-finite or out-of-bound command: :func:`~nnilqr.vehicles.base.sanitize_command`):

- :class:`SkidSteerPlant` (``unicycle``): a skid-steer robot behind a velocity controller,
  one first-order lag per channel with steady-state gains (the skid: a real skid-steer turns
  less than commanded) and acceleration limits; integrates ``x, y, heading``.
- :class:`KinematicBicyclePlant` (``kinematic-bicycle``): commonroad-vehicle-models' kinematic
  single-track model ``vehicle_dynamics_ks`` (reference point: the rear axle), driven by a
  throttle/brake -> acceleration map with a lag and a steering servo (a first-order lag on the
  steering-rate command, stopped at the angle limit by the library's ``steering_constraints``).
- :class:`SingleTrackPlant` (``dynamic-single-track``): commonroad's single-track model
  ``vehicle_dynamics_st`` (reference point: the centre of gravity; linear tyres with friction,
  load transfer), driven by a throttle/brake -> force map (drive force with a power limit,
  brake force per command unit, a constant coast force, aerodynamic drag) and a steering servo
  that chases the steering-angle command. Below ``kinematic_below`` the body follows the
  kinematic model about the centre of gravity (commonroad's ``vehicle_dynamics_ks_cog``
  geometry), where the tyre model is stiff and meaningless.
- :class:`LearnedPlant` (any family): a learned model (``dynamics.load``) steps the velocity
  states and the family's kinematics integrates the pose: the "digital twin" for a vehicle
  nobody wrote a simulator for.

Every plant's true state starts ``x, y, heading`` (m, m, rad, continuous heading), then the
learned model's states by the vehicle's names (the first is the speed ``v``), then extras
(``steer``, ``yaw_rate``, ...; see each class). Parameters are frozen dataclasses validated at
construction; :func:`params_from_table` builds them from a TOML table.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.utils.steering_constraints import steering_constraints
from vehiclemodels.vehicle_dynamics_ks import vehicle_dynamics_ks
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

from nnilqr.vehicles.base import VehicleSpec, sanitize_command

_G = 9.81


# ---------------------------------------------------------------------------------- parameters
def _check_fields(obj: Any, positive: tuple[str, ...]) -> None:
    name = type(obj).__name__
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"{name}.{f.name} must be a finite number, got {v!r}")
        if v < 0 or (f.name in positive and v == 0):
            need = "> 0" if f.name in positive else ">= 0"
            raise ValueError(f"{name}.{f.name} must be {need}, got {v!r}")
        object.__setattr__(obj, f.name, float(v))


@dataclass(frozen=True)
class SkidSteerParams:
    """First-order-lag skid-steer (:class:`SkidSteerPlant`). Defaults: a Warthog-sized robot
    (estimates).

    Attributes:
        v_tau: s, speed lag of the velocity controller. Default 0.3.
        w_tau: s, yaw-rate lag. Default 0.2.
        v_gain: steady-state v / v_cmd. Default 1.0.
        w_gain: steady-state w / w_cmd (the skid: below 1 turns less than commanded).
            Default 0.5.
        max_accel: m/s^2, largest change of v per second. Default 2.0.
        max_yaw_accel: rad/s^2, largest change of w per second. Default 5.0.
        process_noise: m/s^2, standard deviation of a random acceleration held over each
            control period (the yaw rate gets the same number in rad/s^2). Default 0.
    """

    v_tau: float = 0.3
    w_tau: float = 0.2
    v_gain: float = 1.0
    w_gain: float = 0.5
    max_accel: float = 2.0
    max_yaw_accel: float = 5.0
    process_noise: float = 0.0

    def __post_init__(self) -> None:
        _check_fields(self, ("v_tau", "w_tau", "v_gain", "w_gain", "max_accel", "max_yaw_accel"))


@dataclass(frozen=True)
class KinematicBicycleParams:
    """Throttle/brake map and steering servo of :class:`KinematicBicyclePlant`. Defaults: a
    1:10 RC car (estimates). Geometry (wheelbase, max steer) comes from the vehicle file.

    The commanded acceleration (before the lag ``throttle_tau``) at speed ``v``::

        a = accel_max * throttle * max(0, 1 - v / top_speed) - brake_decel * brake
            - rolling * [v > 0] - drag * v

    Attributes:
        accel_max: m/s^2 at full throttle from rest. Default 4.0.
        top_speed: m/s where the throttle's push vanishes. Default 5.0.
        brake_decel: m/s^2 at full brake. Default 6.0.
        rolling: m/s^2, rolling resistance. Default 0.2.
        drag: 1/s, linear drag. Default 0.1.
        throttle_tau: s, lag of the acceleration behind its command. Default 0.1.
        steer_tau: s, lag of the steering rate behind its command (the servo). Default 0.05.
        steer_rate_max: rad/s, fastest steering. Default 6.0.
        process_noise: m/s^2, random longitudinal acceleration per period. Default 0.
    """

    accel_max: float = 4.0
    top_speed: float = 5.0
    brake_decel: float = 6.0
    rolling: float = 0.2
    drag: float = 0.1
    throttle_tau: float = 0.1
    steer_tau: float = 0.05
    steer_rate_max: float = 6.0
    process_noise: float = 0.0

    def __post_init__(self) -> None:
        _check_fields(
            self, ("accel_max", "top_speed", "throttle_tau", "steer_tau", "steer_rate_max")
        )


@dataclass(frozen=True)
class SingleTrackParams:
    """Body, tyres, drivetrain and steering servo of :class:`SingleTrackPlant`. Defaults: the
    Dallara AV-21 (``vehicles/iac.toml`` documents where each number comes from).

    Longitudinal force (N) before the lags, at speed ``v``::

        F = min(drive_force_max * throttle, drive_power_max / max(v, 1)) - brake_force * brake
            - coast_force * [v > 0] - 0.5 * air_density * drag_area * v^2

    Attributes:
        mass: kg. Default 790.
        yaw_inertia: kg m^2. Default 1000.
        cog_to_front: m, CoG to front axle (lf). Default 1.248.
        cog_to_rear: m, CoG to rear axle (lr). Default 1.7328.
        cog_height: m. Default 0.3.
        cornering_stiffness: 1/rad, lateral force per unit normal load and slip angle (the
            same front and rear: commonroad's st model). Default 20.
        friction: tyre-road friction coefficient. Default 1.5.
        drive_force_max: N at full throttle. Default 6100.
        drive_power_max: W. Default 300000.
        brake_force: N per unit of the brake command (per kPa for a pressure). Default 1.71.
        coast_force: N, engine braking and rolling resistance while moving. Default 810.
        drag_area: m^2, drag coefficient times frontal area. Default 0.82.
        air_density: kg/m^3. Default 1.2.
        throttle_tau: s, drive force lag. Default 0.08.
        brake_tau: s, brake force lag. Default 0.08.
        steer_tau: s, steering servo: steering rate = (command - angle) / steer_tau. Default 0.05.
        steer_rate_max: rad/s. Default 1.0.
        kinematic_below: m/s, below this speed the kinematic model is used. Default 1.0.
        process_noise: m/s^2, random longitudinal acceleration per period. Default 0.
    """

    mass: float = 790.0
    yaw_inertia: float = 1000.0
    cog_to_front: float = 1.248
    cog_to_rear: float = 1.7328
    cog_height: float = 0.3
    cornering_stiffness: float = 20.0
    friction: float = 1.5
    drive_force_max: float = 6100.0
    drive_power_max: float = 300000.0
    brake_force: float = 1.71
    coast_force: float = 810.0
    drag_area: float = 0.82
    air_density: float = 1.2
    throttle_tau: float = 0.08
    brake_tau: float = 0.08
    steer_tau: float = 0.05
    steer_rate_max: float = 1.0
    kinematic_below: float = 1.0
    process_noise: float = 0.0

    def __post_init__(self) -> None:
        _check_fields(
            self,
            (
                "mass", "yaw_inertia", "cog_to_front", "cog_to_rear", "cornering_stiffness",
                "friction", "drive_power_max", "throttle_tau", "brake_tau", "steer_tau",
                "steer_rate_max", "kinematic_below",
            ),
        )  # fmt: skip

    @property
    def wheelbase(self) -> float:
        """m, ``cog_to_front + cog_to_rear``."""
        return self.cog_to_front + self.cog_to_rear


def params_from_table(cls: type, table: Mapping[str, Any], where: str) -> Any:
    """Build the parameter dataclass ``cls`` from a TOML table (missing keys keep defaults).

    Raises:
        ValueError: one line naming ``where`` and the bad key.
    """
    known = {f.name for f in fields(cls)}
    for key in table:
        if key not in known:
            raise ValueError(
                f"{where}: unknown plant parameter {key!r}; known: {', '.join(sorted(known))}"
            )
    try:
        return cls(**dict(table))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {err}") from None


def params_dict(params: Any) -> dict[str, float]:
    """A parameter dataclass as a JSON-ready dict."""
    return dataclasses.asdict(params)


# ---------------------------------------------------------------------------------- helpers
def _reset_values(plant: Any, state: ArrayLike | Mapping[str, float] | None) -> dict[str, float]:
    """Named reset values from a mapping or an array in ``plant.state_names`` order."""
    names = plant.state_names
    where = f"{type(plant).__name__}.reset"
    if state is None:
        return {}
    if isinstance(state, Mapping):
        unknown = sorted(set(state) - set(names))
        if unknown:
            raise ValueError(f"{where}: unknown state name(s) {unknown}; known: {names}")
        vals = {k: float(v) for k, v in state.items()}
    else:
        arr = np.asarray(state, dtype=np.float64)
        if arr.shape != (len(names),):
            raise ValueError(f"{where}: state must have shape ({len(names)},), got {arr.shape}")
        vals = dict(zip(names, arr.tolist(), strict=True))
    bad = sorted(k for k, v in vals.items() if not math.isfinite(v))
    if bad:
        raise ValueError(f"{where}: non-finite state entries {bad}")
    return vals


def _lag(tau: float, h: float) -> float:
    """Fraction of the gap a first-order lag of time constant ``tau`` closes in ``h``."""
    return 1.0 - math.exp(-h / tau)


def _commonroad(wheelbase: float, max_steer: float, steer_rate_max: float, top_speed: float) -> Any:
    """commonroad ``VehicleParameters`` with the file's geometry (the rest set per plant)."""
    p = parameters_vehicle2()
    p.a = p.b = 0.5 * wheelbase
    p.steering.min, p.steering.max = -max_steer, max_steer
    p.steering.v_min, p.steering.v_max = -steer_rate_max, steer_rate_max
    p.longitudinal.v_min = 0.0  # no reversing: a braked car at rest stays at rest
    p.longitudinal.v_max = 2.0 * top_speed
    p.longitudinal.v_switch = 2.0 * top_speed
    p.longitudinal.a_max = 50.0
    return p


def _rk4(f: Any, x: list[float], u: list[float], p: Any, h: float) -> list[float]:
    k1 = f(x, u, p)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], u, p)
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], u, p)
    k4 = f([a + h * b for a, b in zip(x, k3, strict=True)], u, p)
    return [
        a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
        for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
    ]


# ---------------------------------------------------------------------------------- skid-steer
class SkidSteerPlant:
    """First-order-lag skid-steer (module docstring). Commands ``(v_cmd, w_cmd) [2]``.

    State ``[7]``: ``x, y, heading, <v>, <w>, yaw_rate, accel`` with ``<v>, <w>`` the vehicle's
    state names (``yaw_rate`` repeats ``w`` for the estimator; ``accel`` is the last period's
    speed change / dt).
    """

    def __init__(self, spec: VehicleSpec, params: SkidSteerParams | None = None) -> None:
        self.spec = spec
        self.params = SkidSteerParams() if params is None else params
        self.state_names = ("x", "y", "heading", *spec.state_names, "yaw_rate", "accel")
        self.clipped_commands = 0
        self._s = np.zeros(len(self.state_names))
        self._rng = np.random.default_rng(0)

    def reset(
        self, seed: int | None = None, state: ArrayLike | Mapping[str, float] | None = None
    ) -> NDArray[np.float64]:
        """Reset (module docstring); ``yaw_rate`` follows ``w``. Returns ``[7]``."""
        vals = _reset_values(self, state)
        self._rng = np.random.default_rng(seed)
        self.clipped_commands = 0
        self._s = np.array([vals.get(n, 0.0) for n in self.state_names])
        self._s[5] = self._s[4]
        self._s[6] = 0.0
        return self._s.copy()

    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """One period under ``(v_cmd, w_cmd)``; returns the state ``[7]``."""
        u_safe, changed = sanitize_command(u, self.spec)
        self.clipped_commands += int(changed)
        q, dt = self.params, self.spec.dt
        x, y, th, v, w = self._s[:5]
        dv = (q.v_gain * u_safe[0] - v) * _lag(q.v_tau, dt)
        dw = (q.w_gain * u_safe[1] - w) * _lag(q.w_tau, dt)
        dv = float(np.clip(dv, -q.max_accel * dt, q.max_accel * dt))
        dw = float(np.clip(dw, -q.max_yaw_accel * dt, q.max_yaw_accel * dt))
        if q.process_noise > 0:
            e = self._rng.standard_normal(2) * q.process_noise * dt
            dv, dw = dv + float(e[0]), dw + float(e[1])
        v1, w1 = v + dv, w + dw
        th_mid = th + 0.5 * (w + w1) * 0.5 * dt
        vm = 0.5 * (v + v1)
        x, y = x + vm * math.cos(th_mid) * dt, y + vm * math.sin(th_mid) * dt
        th = th + 0.5 * (w + w1) * dt
        self._s = np.array([x, y, th, v1, w1, w1, dv / dt])
        return self._s.copy()


# ---------------------------------------------------------------------------------- bicycle
class KinematicBicyclePlant:
    """commonroad's kinematic single track with a pedal map and a steering servo (module
    docstring). Commands ``(throttle [0,1], brake [0,1], steer_rate_cmd rad/s) [3]``.

    State ``[9]``: ``x, y, heading`` (rear axle), ``<v>, <steer_rate>`` (the vehicle's state
    names: speed, actual steering rate), ``steer`` (rad), ``yaw_rate``, ``accel`` (the lagged
    acceleration, m/s^2), ``drive`` (its command before the lag).
    """

    def __init__(
        self,
        spec: VehicleSpec,
        wheelbase: float,
        max_steer: float,
        params: KinematicBicycleParams | None = None,
        substeps: int = 2,
    ) -> None:
        self.spec = spec
        self.params = KinematicBicycleParams() if params is None else params
        self.wheelbase = float(wheelbase)
        self.max_steer = float(max_steer)
        self.substeps = int(substeps)
        q = self.params
        self._cr = _commonroad(self.wheelbase, self.max_steer, q.steer_rate_max, q.top_speed)
        self.state_names = (
            "x", "y", "heading", *spec.state_names, "steer", "yaw_rate", "accel", "drive",
        )  # fmt: skip
        self.clipped_commands = 0
        self._rng = np.random.default_rng(0)
        self.reset()

    def reset(
        self, seed: int | None = None, state: ArrayLike | Mapping[str, float] | None = None
    ) -> NDArray[np.float64]:
        """Reset (module docstring); ``yaw_rate`` follows from ``v`` and ``steer``."""
        vals = _reset_values(self, state)
        v_name, r_name = self.spec.state_names[:2]
        v = vals.get(v_name, 0.0)
        steer = vals.get("steer", 0.0)
        if v < 0 or abs(steer) > self.max_steer:
            raise ValueError(
                f"KinematicBicyclePlant.reset: need v >= 0 and |steer| <= {self.max_steer}, "
                f"got v={v}, steer={steer}"
            )
        self._rng = np.random.default_rng(seed)
        self.clipped_commands = 0
        # commonroad ks state: x, y, steering angle, speed, yaw angle
        self._x = [vals.get("x", 0.0), vals.get("y", 0.0), steer, v, vals.get("heading", 0.0)]
        self._rate = vals.get(r_name, 0.0)
        self._accel = vals.get("accel", 0.0)
        self._drive = vals.get("drive", self._accel)
        return self.state

    @property
    def state(self) -> NDArray[np.float64]:
        """The true state ``[9]`` (class docstring)."""
        x = self._x
        rate = steering_constraints(x[2], self._rate, self._cr.steering)
        yaw = x[3] * math.tan(x[2]) / self.wheelbase
        return np.array(
            [x[0], x[1], x[4], x[3], rate, x[2], yaw, self._accel, self._drive], dtype=np.float64
        )

    def accel_target(self, throttle: float, brake: float, v: float) -> float:
        """m/s^2 the pedals ask for at speed ``v`` (before the lag; class docstring)."""
        q = self.params
        push = q.accel_max * throttle * max(0.0, 1.0 - v / q.top_speed)
        resist = q.rolling if v > 0 else 0.0
        return push - q.brake_decel * brake - resist - q.drag * v

    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """One period under ``(throttle, brake, steer_rate_cmd)``; returns the state ``[9]``."""
        u_safe, changed = sanitize_command(u, self.spec)
        self.clipped_commands += int(changed)
        throttle, brake, rate_cmd = (float(a) for a in u_safe)
        q = self.params
        h = self.spec.dt / self.substeps
        keep_a, keep_s = _lag(q.throttle_tau, h), _lag(q.steer_tau, h)
        for _ in range(self.substeps):
            x = self._x
            self._drive = self.accel_target(throttle, brake, x[3])
            self._accel += (self._drive - self._accel) * keep_a
            self._rate += (rate_cmd - self._rate) * keep_s
            a = self._accel if x[3] > 0 else max(0.0, self._accel)
            x = _rk4(vehicle_dynamics_ks, x, [self._rate, a], self._cr, h)
            x[3] = max(0.0, x[3])
            x[2] = min(self.max_steer, max(-self.max_steer, x[2]))
            self._x = x
        if q.process_noise > 0 and self._x[3] > 0:
            e = float(self._rng.standard_normal()) * q.process_noise * self.spec.dt
            self._x[3] = max(0.0, self._x[3] + e)
        return self.state


# ---------------------------------------------------------------------------------- single track
class SingleTrackPlant:
    """commonroad's dynamic single track with a drivetrain, brakes and a steering servo (module
    docstring). Commands ``(throttle [0,1], brake [brake unit], steer rad) [3]``.

    State ``[12]``: ``x, y, heading`` (CoG), ``<v>, <vy>, <w>`` (the vehicle's state names:
    body-frame longitudinal and lateral velocity of the CoG, yaw rate), ``steer`` (rad),
    ``speed`` (|velocity|), ``slip_angle`` (rad), ``accel`` (m/s^2 over the last period),
    ``drive_force``, ``brake_force`` (N, lagged).
    """

    def __init__(
        self, spec: VehicleSpec, max_steer: float, params: SingleTrackParams | None = None
    ) -> None:
        self.spec = spec
        self.params = SingleTrackParams() if params is None else params
        self.max_steer = float(max_steer)
        q = self.params
        top = float(max(np.max(np.abs(spec.upper_array)), 30.0))
        p = _commonroad(q.wheelbase, self.max_steer, q.steer_rate_max, 3.0 * top)
        p.a, p.b = q.cog_to_front, q.cog_to_rear
        p.m, p.I_z, p.h_s = q.mass, q.yaw_inertia, q.cog_height
        # commonroad st reads mu = p_dy1 and C_S = -p_ky1 / p_dy1
        p.tire = dataclasses.replace(
            p.tire, p_dy1=q.friction, p_ky1=-q.cornering_stiffness * q.friction
        )
        self._cr = p
        self.state_names = (
            "x", "y", "heading", *spec.state_names, "steer", "speed", "slip_angle", "accel",
            "drive_force", "brake_force",
        )  # fmt: skip
        self.clipped_commands = 0
        self._rng = np.random.default_rng(0)
        self.reset()

    def reset(
        self, seed: int | None = None, state: ArrayLike | Mapping[str, float] | None = None
    ) -> NDArray[np.float64]:
        """Reset from body velocities (module docstring); ``speed``/``slip_angle`` follow."""
        vals = _reset_values(self, state)
        nv, ny, nw = self.spec.state_names[:3]
        vx, vy = vals.get(nv, 0.0), vals.get(ny, 0.0)
        steer = vals.get("steer", 0.0)
        if vx < 0 or abs(steer) > self.max_steer:
            raise ValueError(
                f"SingleTrackPlant.reset: need {nv} >= 0 and |steer| <= {self.max_steer}, got "
                f"{nv}={vx}, steer={steer}"
            )
        self._rng = np.random.default_rng(seed)
        self.clipped_commands = 0
        speed = math.hypot(vx, vy)
        beta = math.atan2(vy, vx) if speed > 0 else 0.0
        # commonroad st state: x, y, steering angle, speed, yaw angle, yaw rate, slip angle
        self._x = [
            vals.get("x", 0.0), vals.get("y", 0.0), steer, speed, vals.get("heading", 0.0),
            vals.get(nw, 0.0), beta,
        ]  # fmt: skip
        if speed < self.params.kinematic_below:
            self._kinematic_body()
        self._drive = vals.get("drive_force", 0.0)
        self._brake = vals.get("brake_force", 0.0)
        self._accel = 0.0
        return self.state

    @property
    def state(self) -> NDArray[np.float64]:
        """The true state ``[12]`` (class docstring)."""
        x = self._x
        vx, vy = x[3] * math.cos(x[6]), x[3] * math.sin(x[6])
        return np.array(
            [
                x[0], x[1], x[4], vx, vy, x[5], x[2], x[3], x[6], self._accel, self._drive,
                self._brake,
            ],
            dtype=np.float64,
        )  # fmt: skip

    def force(self, throttle: float, brake: float, v: float) -> tuple[float, float]:
        """``(drive, brake)`` force targets in N at speed ``v`` (before the lags)."""
        q = self.params
        drive = min(q.drive_force_max * throttle, q.drive_power_max / max(v, 1.0))
        return drive, q.brake_force * brake

    def _kinematic_body(self) -> None:
        """Slip angle and yaw rate of the kinematic model about the CoG."""
        x, q = self._x, self.params
        x[6] = math.atan(math.tan(x[2]) * q.cog_to_rear / q.wheelbase)
        x[5] = x[3] * math.cos(x[6]) * math.tan(x[2]) / q.wheelbase

    def _substeps(self, v: float) -> int:
        """RK4 sub-steps for a stable integration of the tyre dynamics at speed ``v``: the
        lateral modes decay at about ``friction * stiffness * g / v`` (1/s)."""
        q = self.params
        rate = 2.0 * q.friction * q.cornering_stiffness * _G / max(v, q.kinematic_below)
        return int(min(200, max(1, math.ceil(self.spec.dt * rate / 2.0))))

    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """One period under ``(throttle, brake, steer)``; returns the state ``[12]``."""
        u_safe, changed = sanitize_command(u, self.spec)
        self.clipped_commands += int(changed)
        throttle, brake, steer_cmd = (float(a) for a in u_safe)
        steer_cmd = min(self.max_steer, max(-self.max_steer, steer_cmd))
        q, dt = self.params, self.spec.dt
        v_start = self._x[3]
        n = self._substeps(v_start)
        h = dt / n
        keep_d, keep_b = _lag(q.throttle_tau, h), _lag(q.brake_tau, h)
        for _ in range(n):
            x = self._x
            v = x[3]
            drive, brake_f = self.force(throttle, brake, v)
            self._drive += (drive - self._drive) * keep_d
            self._brake += (brake_f - self._brake) * keep_b
            resist = self._brake + (q.coast_force if v > 0 else 0.0)
            if v > 0:
                f = self._drive - resist - 0.5 * q.air_density * q.drag_area * v * v
            else:  # at rest: brakes and coasting hold, never push back
                f = max(0.0, self._drive - resist)
            rate = (steer_cmd - x[2]) / q.steer_tau
            ctrl = [rate, f / q.mass]
            if v >= q.kinematic_below:
                x = _rk4(vehicle_dynamics_st, x, ctrl, self._cr, h)
            else:
                x = self._kinematic_step(x, ctrl, h)
            x[3] = max(0.0, x[3])
            x[2] = min(self.max_steer, max(-self.max_steer, x[2]))
            self._x = x
            if x[3] < q.kinematic_below:
                self._kinematic_body()
        if q.process_noise > 0 and self._x[3] > 0:
            e = float(self._rng.standard_normal()) * q.process_noise * dt
            self._x[3] = max(0.0, self._x[3] + e)
        self._accel = (self._x[3] - v_start) / dt
        return self.state

    def _kinematic_step(self, x: list[float], ctrl: list[float], h: float) -> list[float]:
        """Explicit Euler of the kinematic model about the CoG (positions at the slip angle)."""
        q, cr = self.params, self._cr
        rate = steering_constraints(x[2], ctrl[0], cr.steering)
        accel = ctrl[1] if x[3] > 0 else max(0.0, ctrl[1])
        beta = math.atan(math.tan(x[2]) * q.cog_to_rear / q.wheelbase)
        yaw = x[3] * math.cos(beta) * math.tan(x[2]) / q.wheelbase
        return [
            x[0] + h * x[3] * math.cos(beta + x[4]),
            x[1] + h * x[3] * math.sin(beta + x[4]),
            x[2] + h * rate,
            x[3] + h * accel,
            x[4] + h * yaw,
            yaw,
            beta,
        ]


# ---------------------------------------------------------------------------------- learned
_NP_ACTIVATIONS = {
    "relu": lambda a: np.maximum(a, 0.0),
    "tanh": np.tanh,
    "softplus": lambda a: np.logaddexp(a, 0.0),
}


class LearnedPlant:
    """A learned model as the plant (module docstring): ``dynamics.load(...)`` steps the
    velocity states, the family's kinematics integrates the pose (explicit midpoint).

    State: ``x, y, heading``, the model's states (the vehicle's names), then ``steer``
    (kinematic bicycle: the integrated angle, clipped at ``max_steer``) and ``yaw_rate``.
    Each velocity state is kept within ``+-speed_limit`` (a learned model driven outside its
    data can diverge); a non-finite prediction holds the previous state and is counted in
    ``nonfinite_predictions``.

    Args:
        spec: the vehicle; the model must map ``spec.state_names x spec.control_names``.
        model: a :class:`nnilqr.dynamics.MLPModel`.
        kinematics: the family (``"unicycle"``, ``"kinematic-bicycle"``,
            ``"dynamic-single-track"``).
        speed_limit: bound on every velocity state (m/s or rad/s), e.g. twice the top speed.
        wheelbase: m (kinematic bicycle only).
        max_steer: rad (kinematic bicycle only).
        process_noise: standard deviation of a random change of the first state per period
            (m/s). Default 0.
    """

    def __init__(
        self,
        spec: VehicleSpec,
        model: Any,
        kinematics: str,
        speed_limit: float,
        wheelbase: float | None = None,
        max_steer: float | None = None,
        process_noise: float = 0.0,
    ) -> None:
        if tuple(model.state_names) != spec.state_names or tuple(model.control_names) != (
            spec.control_names
        ):
            raise ValueError(
                f"{spec.name}: the plant model maps {tuple(model.state_names)} x "
                f"{tuple(model.control_names)}; the vehicle needs {spec.state_names} x "
                f"{spec.control_names}"
            )
        if not math.isclose(float(model.dt), spec.dt, rel_tol=1e-6):
            raise ValueError(f"{spec.name}: the plant model's dt {model.dt} is not {spec.dt}")
        if kinematics == "kinematic-bicycle" and not (wheelbase and max_steer):
            raise ValueError(f"{spec.name}: a kinematic-bicycle plant needs wheelbase, max_steer")
        self.spec = spec
        self.kinematics = kinematics
        self.speed_limit = float(speed_limit)
        self.wheelbase = float(wheelbase or 0.0)
        self.max_steer = float(max_steer or 0.0)
        self.process_noise = float(process_noise)
        self._weights = [(np.asarray(W), np.asarray(b)) for W, b in model.weights]
        nz = model.normalizer
        self._norm = tuple(
            np.asarray(a)
            for a in (nz.in_mean, nz.in_std, nz.out_mean, nz.out_std, nz.delta_mask, nz.linear)
        )
        self._act = _NP_ACTIVATIONS[model.activation]
        extra = ("steer", "yaw_rate") if kinematics == "kinematic-bicycle" else ("yaw_rate",)
        self.state_names = ("x", "y", "heading", *spec.state_names, *extra)
        self.clipped_commands = 0
        self.nonfinite_predictions = 0
        self._rng = np.random.default_rng(0)
        self.reset()

    def predict(self, xm: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The model's next state ``[n]`` from ``xm [n]`` and ``u [m]`` (numpy float64)."""
        in_mean, in_std, out_mean, out_std, delta, linear = self._norm
        z = (np.concatenate([xm, u]) - in_mean) / in_std
        h = z
        for W, b in self._weights[:-1]:
            h = self._act(h @ W + b)
        W, b = self._weights[-1]
        return delta * xm + (h @ W + b + z @ linear) * out_std + out_mean

    def reset(
        self, seed: int | None = None, state: ArrayLike | Mapping[str, float] | None = None
    ) -> NDArray[np.float64]:
        """Reset (class docstring); ``yaw_rate`` follows from the model states."""
        vals = _reset_values(self, state)
        self._rng = np.random.default_rng(seed)
        self.clipped_commands = 0
        self.nonfinite_predictions = 0
        self._pose = np.array([vals.get(n, 0.0) for n in ("x", "y", "heading")])
        self._xm = np.array([vals.get(n, 0.0) for n in self.spec.state_names])
        self._steer = float(np.clip(vals.get("steer", 0.0), -self.max_steer, self.max_steer))
        return self.state

    def _yaw(self, xm: NDArray[np.float64], steer: float) -> float:
        if self.kinematics == "kinematic-bicycle":
            return float(xm[0] * math.tan(steer) / self.wheelbase)
        if self.kinematics == "dynamic-single-track":
            return float(xm[2])
        return float(xm[1])

    @property
    def state(self) -> NDArray[np.float64]:
        """The true state (class docstring)."""
        extra = [self._yaw(self._xm, self._steer)]
        if self.kinematics == "kinematic-bicycle":
            extra = [self._steer, *extra]
        return np.concatenate([self._pose, self._xm, extra])

    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """One period: the model's prediction, then the pose. Returns the state."""
        u_safe, changed = sanitize_command(u, self.spec)
        self.clipped_commands += int(changed)
        dt = self.spec.dt
        xm0, steer0 = self._xm, self._steer
        xm1 = self.predict(xm0, u_safe)
        if not np.all(np.isfinite(xm1)):
            self.nonfinite_predictions += 1
            xm1 = xm0.copy()
        if self.process_noise > 0:
            xm1[0] += float(self._rng.standard_normal()) * self.process_noise
        xm1 = np.clip(xm1, -self.speed_limit, self.speed_limit)
        steer1 = steer0
        if self.kinematics == "kinematic-bicycle":
            steer1 = float(np.clip(steer0 + xm1[1] * dt, -self.max_steer, self.max_steer))
        x, y, th = self._pose
        yaw0, yaw1 = self._yaw(xm0, steer0), self._yaw(xm1, steer1)
        th_mid = th + 0.25 * (yaw0 + yaw1) * dt
        vx = 0.5 * (xm0[0] + xm1[0])
        vy = 0.5 * (xm0[1] + xm1[1]) if self.kinematics == "dynamic-single-track" else 0.0
        x += (vx * math.cos(th_mid) - vy * math.sin(th_mid)) * dt
        y += (vx * math.sin(th_mid) + vy * math.cos(th_mid)) * dt
        self._pose = np.array([x, y, th + 0.5 * (yaw0 + yaw1) * dt])
        self._xm, self._steer = xm1, steer1
        return self.state
