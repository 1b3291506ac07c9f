"""Kinematics families of the vehicle files: channel roles, units, nominal models, tracking
problems, plants and joysticks.

A vehicle file (``files.py``) names one family; the family says what its channels mean (in
order), which units they may have, and builds everything a :class:`VehicleDef` needs from the
file's numbers:

===================== ==================== ======================================== ===========
family                learned state x      command u                                interface
===================== ==================== ======================================== ===========
unicycle              (v, w)               (v_cmd, w_cmd)                           twist
kinematic-bicycle     (v, steer_rate)      (throttle, brake, steer_rate_cmd)        pedals-
                                                                                    steer-rate
dynamic-single-track  (v, vy, w)           (throttle, brake, steer)                 pedals-steer
===================== ==================== ======================================== ===========

(the names are free, the order and the kind of unit are not). Tracking problems:
:func:`~nnilqr.vehicles.tracking.unicycle_problem`, :func:`~nnilqr.vehicles.tracking.
bicycle_problem` (the steering angle integrated from the learned rate) and
:func:`~nnilqr.vehicles.tracking.single_track_problem` (the lateral velocity in the path
kinematics). Plants: ``plants.py``. Nominal models (the ``ilqr-nominal`` controller: no
learning) are the plant's physics with the file's parameters, in JAX, without the actuator
lags the learned state cannot carry (throttle/brake lags; see each ``*_nominal``).

Units: every channel unit must parse (:data:`UNITS`); bounds, safe commands and rate limits
are given in the channel's unit and converted to the SI unit of its kind at load (``deg`` ->
rad, ``km/h`` -> m/s, ``%`` -> fraction); pressures stay in kPa (a brake pressure is only
ever a command, its scale does not matter to the model). Plant and geometry values may be
numbers (SI) or strings with a unit (``"23 deg"``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nnilqr.vehicles.base import Plant, VehicleSpec
from nnilqr.vehicles.plants import (
    KinematicBicycleParams,
    KinematicBicyclePlant,
    SingleTrackParams,
    SingleTrackPlant,
    SkidSteerParams,
    SkidSteerPlant,
    params_dict,
    params_from_table,
)
from nnilqr.vehicles.tracking import (
    ModelStep,
    Pedals,
    TrackingProblem,
    TrackingWeights,
    bicycle_problem,
    single_track_problem,
    unicycle_problem,
)

# ---------------------------------------------------------------------------------- units
#: unit -> (kind, factor to the kind's SI unit); the SI unit of each kind is :data:`SI`
UNITS: Mapping[str, tuple[str, float]] = {
    "m/s": ("speed", 1.0),
    "km/h": ("speed", 1.0 / 3.6),
    "kmph": ("speed", 1.0 / 3.6),
    "mph": ("speed", 0.44704),
    "rad/s": ("angular rate", 1.0),
    "deg/s": ("angular rate", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "deg": ("angle", math.pi / 180.0),
    "1": ("ratio", 1.0),
    "%": ("ratio", 0.01),
    "kPa": ("pressure", 1.0),
    "Pa": ("pressure", 1e-3),
    "bar": ("pressure", 100.0),
    "psi": ("pressure", 6.894757),
    "m": ("length", 1.0),
    "cm": ("length", 0.01),
    "mm": ("length", 1e-3),
    "s": ("time", 1.0),
    "ms": ("time", 1e-3),
    "us": ("time", 1e-6),
    "ns": ("time", 1e-9),
    "m/s^2": ("acceleration", 1.0),
    "kg": ("mass", 1.0),
    "kg m^2": ("inertia", 1.0),
    "N": ("force", 1.0),
    "kN": ("force", 1000.0),
    "W": ("power", 1.0),
    "kW": ("power", 1000.0),
    "hp": ("power", 745.7),
    "1/rad": ("stiffness", 1.0),
    "1/s": ("rate", 1.0),
    "Hz": ("rate", 1.0),
}
#: the SI unit (pressure: kPa) each kind is converted to
SI: Mapping[str, str] = {
    "speed": "m/s",
    "angular rate": "rad/s",
    "angle": "rad",
    "ratio": "1",
    "pressure": "kPa",
    "length": "m",
    "time": "s",
    "acceleration": "m/s^2",
    "mass": "kg",
    "inertia": "kg m^2",
    "force": "N",
    "power": "W",
    "stiffness": "1/rad",
    "rate": "1/s",
}


def parse_unit(unit: Any) -> tuple[str, float]:
    """``(kind, factor to SI)`` of a unit string (:data:`UNITS`; spaces ignored, ``m/s2`` and
    ``m/s²`` accepted). Raises ValueError (without a location: callers add it)."""
    if not isinstance(unit, str):
        raise ValueError(f"unit must be a string, got {unit!r}")
    key = unit.strip().replace("²", "^2").replace("m/s2", "m/s^2").replace("kph", "km/h")
    for cand in (key, key.replace(" ", ""), key.lower()):
        if cand in UNITS:
            return UNITS[cand]
    raise ValueError(f"unit {unit!r} does not parse; known: {', '.join(UNITS)}")


def parse_quantity(value: Any, kind: str | None = None) -> float:
    """A number (taken as SI) or a string ``"<number> <unit>"`` converted to SI.

    Args:
        value: ``2.5`` or ``"23 deg"``.
        kind: the unit kind the value must have (None: any).

    Raises:
        ValueError: not a number, a unit that does not parse or of another kind, non-finite.
    """
    if isinstance(value, bool):
        raise ValueError(f"expected a number, got {value!r}")
    if isinstance(value, int | float):
        out = float(value)
    elif isinstance(value, str):
        parts = value.strip().split(None, 1)
        try:
            number = float(parts[0])
        except (ValueError, IndexError):
            raise ValueError(f"expected '<number> <unit>', got {value!r}") from None
        if len(parts) == 1:
            out = number
        else:
            got, factor = parse_unit(parts[1])
            if kind is not None and got != kind:
                raise ValueError(f"{value!r} is {_a(got)}, expected {_a(kind)} ({SI[kind]})")
            out = number * factor
    else:
        raise ValueError(f"expected a number or '<number> <unit>', got {value!r}")
    if not math.isfinite(out):
        raise ValueError(f"expected a finite number, got {value!r}")
    return out


# ---------------------------------------------------------------------------------- families
@dataclass(frozen=True)
class Role:
    """One channel slot of a family: what it means and the unit kinds it accepts."""

    meaning: str
    kinds: tuple[str, ...]


@dataclass(frozen=True)
class Family:
    """A kinematics family (module docstring).

    Attributes:
        name: the ``kinematics`` value of a vehicle file.
        states: roles of the learned state ``[n]``, in order.
        controls: roles of the command ``[m]``, in order.
        command_interface: a :data:`~nnilqr.vehicles.definition.COMMAND_INTERFACES` name.
        params: the plant parameter dataclass (the ``[plant]`` table's keys).
        geometry: required ``[geometry]`` keys (m, rad).
    """

    name: str
    states: tuple[Role, ...]
    controls: tuple[Role, ...]
    command_interface: str
    params: type
    geometry: tuple[str, ...]


_SPEED, _RATE, _ANGLE, _RATIO = ("speed",), ("angular rate",), ("angle",), ("ratio",)

FAMILIES: Mapping[str, Family] = {
    "unicycle": Family(
        "unicycle",
        (Role("speed", _SPEED), Role("yaw rate", _RATE)),
        (Role("speed command", _SPEED), Role("yaw-rate command", _RATE)),
        "twist",
        SkidSteerParams,
        (),
    ),
    "kinematic-bicycle": Family(
        "kinematic-bicycle",
        (Role("speed", _SPEED), Role("steering rate", _RATE)),
        (
            Role("throttle", _RATIO),
            Role("brake", _RATIO),
            Role("steering-rate command", _RATE),
        ),
        "pedals-steer-rate",
        KinematicBicycleParams,
        ("wheelbase", "max_steer"),
    ),
    "dynamic-single-track": Family(
        "dynamic-single-track",
        (
            Role("longitudinal speed", _SPEED),
            Role("lateral speed", _SPEED),
            Role("yaw rate", _RATE),
        ),
        (
            Role("throttle", _RATIO),
            Role("brake", ("ratio", "pressure")),
            Role("steering angle", _ANGLE),
        ),
        "pedals-steer",
        SingleTrackParams,
        ("max_steer",),
    ),
}
"""The families a vehicle file may name, by name."""


@dataclass(frozen=True)
class Vehicle:
    """What a family's builders read of a parsed vehicle file (``files.VehicleFile``).

    Attributes:
        family: the :class:`Family`.
        spec: the vehicle's specification (SI units).
        geometry: ``[geometry]`` values in m and rad.
        params: the plant parameters from ``[plant]`` (the family's dataclass).
        weights: the default tracking weights.
        top_speed: m/s.
        source: the file, for messages.
        pedals: ``[pedals]`` (``idle``, ``brake_start``, SI), empty when not given.
    """

    family: Family
    spec: VehicleSpec
    geometry: Mapping[str, float]
    params: Any
    weights: TrackingWeights
    top_speed: float
    source: str
    pedals: Mapping[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------------- nominal
def unicycle_nominal(vehicle: Vehicle) -> ModelStep:
    """``model_step(xm [2], u [2], None) -> [2]``: the skid-steer plant's lags and gains
    (exact discretisation; the acceleration limits are left out: they are corners)."""
    import jax.numpy as jnp

    q, dt = vehicle.params, vehicle.spec.dt
    kv, kw = 1.0 - math.exp(-dt / q.v_tau), 1.0 - math.exp(-dt / q.w_tau)

    def step(xm: Any, u: Any, model_params: Any) -> Any:
        return jnp.stack(
            [xm[0] + kv * (q.v_gain * u[0] - xm[0]), xm[1] + kw * (q.w_gain * u[1] - xm[1])]
        )

    return step


def bicycle_nominal(vehicle: Vehicle) -> ModelStep:
    """``model_step((v, steer_rate) [2], (throttle, brake, steer_rate_cmd) [3], None) -> [2]``:
    the plant's pedal map without its acceleration lag (explicit Euler, ``v >= 0``) and its
    steering servo (exact)."""
    import jax.numpy as jnp

    q, dt = vehicle.params, vehicle.spec.dt
    ks = 1.0 - math.exp(-dt / q.steer_tau)

    def step(xm: Any, u: Any, model_params: Any) -> Any:
        v, rate = xm[0], xm[1]
        push = q.accel_max * u[0] * jnp.maximum(0.0, 1.0 - v / q.top_speed)
        rolling = q.rolling * jnp.tanh(v / 0.1)
        a = push - q.brake_decel * u[1] - rolling - q.drag * v
        cmd = jnp.clip(u[2], -q.steer_rate_max, q.steer_rate_max)
        return jnp.stack([jnp.maximum(v + a * dt, 0.0), rate + ks * (cmd - rate)])

    return step


#: sub-steps and the speed floor of the slip angles in :func:`single_track_nominal`
SINGLE_TRACK_NOMINAL_SUBSTEPS = 8
SINGLE_TRACK_NOMINAL_MIN_SPEED = 2.0


def single_track_nominal(vehicle: Vehicle) -> ModelStep:
    """``model_step((vx, vy, w) [3], (throttle, brake, steer) [3], None) -> [3]``: a dynamic
    bicycle with the plant's numbers: tyre force ``mu Fz tanh(C alpha)`` (commonroad's linear
    ``mu C Fz alpha`` for small slip, saturating at ``mu Fz``), static axle loads, the
    plant's force map without its lags, the steering angle taken as commanded; explicit
    Euler in :data:`SINGLE_TRACK_NOMINAL_SUBSTEPS` sub-steps with the slip angles' speed
    floored at :data:`SINGLE_TRACK_NOMINAL_MIN_SPEED` m/s (the model is meant for driving
    speed, not for launching)."""
    import jax.numpy as jnp

    q = vehicle.params
    max_steer = vehicle.geometry["max_steer"]
    n = SINGLE_TRACK_NOMINAL_SUBSTEPS
    h = vehicle.spec.dt / n
    lf, lr, m, iz = q.cog_to_front, q.cog_to_rear, q.mass, q.yaw_inertia
    fz_f, fz_r = m * 9.81 * lr / q.wheelbase, m * 9.81 * lf / q.wheelbase
    c, mu = q.cornering_stiffness, q.friction

    def step(xm: Any, u: Any, model_params: Any) -> Any:
        delta = jnp.clip(u[2], -max_steer, max_steer)
        x = xm
        for _ in range(n):
            vx, vy, w = x[0], x[1], x[2]
            vxf = jnp.maximum(vx, SINGLE_TRACK_NOMINAL_MIN_SPEED)
            alpha_f = delta - jnp.arctan((vy + lf * w) / vxf)
            alpha_r = -jnp.arctan((vy - lr * w) / vxf)
            fy_f = mu * fz_f * jnp.tanh(c * alpha_f)
            fy_r = mu * fz_r * jnp.tanh(c * alpha_r)
            drive = jnp.minimum(q.drive_force_max * u[0], q.drive_power_max / jnp.maximum(vx, 1.0))
            resist = q.brake_force * u[1] + q.coast_force * jnp.tanh(vx / 0.5)
            fx = drive - resist - 0.5 * q.air_density * q.drag_area * vx * vx
            dvx = fx / m - fy_f * jnp.sin(delta) / m + w * vy
            dvy = (fy_f * jnp.cos(delta) + fy_r) / m - w * vx
            dw = (lf * fy_f * jnp.cos(delta) - lr * fy_r) / iz
            x = jnp.stack([jnp.maximum(vx + h * dvx, 0.0), vy + h * dvy, w + h * dw])
        return x

    return step


# ---------------------------------------------------------------------------------- problems
def problem_builder(vehicle: Vehicle) -> Callable[..., TrackingProblem]:
    """``problem(model_step, horizon_points, formulation, weights) -> TrackingProblem`` with
    the vehicle's names, bounds, geometry and default weights; a pedal family's throttle and
    brake (its first two commands) are never pressed together (``tracking.Pedals``, the
    throttle released at ``[pedals] idle``, braking from ``brake_start``: default both at
    their lower bounds)."""
    spec, name = vehicle.spec, vehicle.family.name
    pedals = None
    if vehicle.family.command_interface.startswith("pedals"):  # (throttle, brake, steering)
        names = spec.control_names
        try:
            pedals = Pedals.of(
                names, spec.lower, spec.upper, throttle=names[0], brake=names[1],
                idle=vehicle.pedals.get("idle"), brake_start=vehicle.pedals.get("brake_start"),
            )  # fmt: skip
        except ValueError as err:
            raise ValueError(f"{vehicle.source}: pedals: {err}") from None

    def problem(
        model_step: ModelStep,
        horizon_points: int,
        formulation: str = "frenet",
        weights: TrackingWeights | None = None,
    ) -> TrackingProblem:
        common = dict(
            vehicle=spec.name,
            control_names=spec.control_names,
            bounds=(spec.lower, spec.upper),
            weights=vehicle.weights if weights is None else weights,
            dt=spec.dt,
            horizon_points=horizon_points,
            formulation=formulation,
        )
        if name == "unicycle":  # a twist: no pedals
            return unicycle_problem(model_step, **common)
        if name == "kinematic-bicycle":
            return bicycle_problem(
                model_step,
                wheelbase=vehicle.geometry["wheelbase"],
                max_steer=vehicle.geometry["max_steer"],
                pedals=pedals,
                **common,
            )
        return single_track_problem(model_step, pedals=pedals, **common)

    return problem


def nominal_model(vehicle: Vehicle) -> Callable[[], ModelStep]:
    """``nominal_model() -> model_step`` of the vehicle's family (see the ``*_nominal``)."""
    build = {
        "unicycle": unicycle_nominal,
        "kinematic-bicycle": bicycle_nominal,
        "dynamic-single-track": single_track_nominal,
    }[vehicle.family.name]
    return lambda: build(vehicle)


# ---------------------------------------------------------------------------------- plants
def build_plant(vehicle: Vehicle, params: Any) -> Plant:
    """The family's plant with parameters ``params`` (the family's dataclass)."""
    spec, g = vehicle.spec, vehicle.geometry
    if vehicle.family.name == "unicycle":
        return SkidSteerPlant(spec, params)
    if vehicle.family.name == "kinematic-bicycle":
        return KinematicBicyclePlant(spec, g["wheelbase"], g["max_steer"], params)
    return SingleTrackPlant(spec, g["max_steer"], params)


def plant_factory(vehicle: Vehicle) -> Callable[..., tuple[Plant, dict[str, Any]]]:
    """``make_plant(file, terrain) -> (plant, params dict)``.

    ``file`` None: the vehicle file's ``[plant]`` table. A ``.toml``: a plant parameter file
    whose keys (top level or a ``[plant]`` table) override the vehicle file's. (A learned model
    as the plant is ``VehicleDef.plant``'s, for every vehicle.) ``terrain`` is not used (these
    plants know one ground).
    """

    def make_plant(
        file: Path | str | None = None, terrain: str | None = None
    ) -> tuple[Plant, dict[str, Any]]:
        del terrain
        params = vehicle.params
        if file is not None:
            params = override_params(vehicle, Path(file))
        return build_plant(vehicle, params), params_dict(params)

    return make_plant


def override_params(vehicle: Vehicle, path: Path) -> Any:
    """The vehicle's plant parameters with those of a plant TOML ``path`` applied (keys at the
    top level or in a ``[plant]`` table; values numbers or ``"<number> <unit>"``).

    Raises:
        ValueError: one line naming the file and the bad key.
    """
    import dataclasses
    import tomllib

    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"plant parameter file not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from None
    table = data.get("plant", data)
    if not isinstance(table, Mapping):
        raise ValueError(f"{path}: plant: must be a table")
    merged = dataclasses.asdict(vehicle.params)
    merged.update(plant_values(table, str(path), vehicle.family))
    return params_from_table(vehicle.family.params, merged, str(path))


def plant_values(table: Mapping[str, Any], where: str, family: Family) -> dict[str, float]:
    """The ``[plant]`` table's values in SI (numbers or ``"<number> <unit>"``); unknown keys
    and bad values are one-line ValueErrors naming ``where`` and ``plant.<key>``."""
    from dataclasses import fields

    known = {f.name for f in fields(family.params)}
    out = {}
    for key, value in table.items():
        if key not in known:
            raise ValueError(
                f"{where}: plant.{key}: unknown parameter of the {family.name} plant; known: "
                f"{', '.join(sorted(known))}"
            )
        try:
            out[key] = parse_quantity(value)
        except ValueError as err:
            raise ValueError(f"{where}: plant.{key}: {err}") from None
    return out


# ---------------------------------------------------------------------------------- joysticks
#: time constant (s) with which a steering-rate joystick chases the stick's angle target
JOYSTICK_STEER_CHASE_S = 0.3


#: the share of the tyres' grip a joystick driver steers up to at speed (a plant with tyres)
JOYSTICK_GRIP_SHARE = 0.8
#: the joystick driver's speed limit, times the vehicle's top speed
JOYSTICK_SPEED_SHARE = 1.5


def joystick(vehicle: Vehicle) -> Callable[[Plant], Callable[[Any, Any], Any]]:
    """``joystick(plant) -> fn(stick [2] in [-1, 1], state [p]) -> command [m]``.

    twist: the sticks scale to the upper bounds. Pedals: axis 0 > 0 presses the throttle to
    its upper bound, < 0 brakes (never both); axis 1 sets a steering angle ``axis 1 *
    max_steer``, commanded directly (pedals-steer) or chased by the steering rate with time
    constant :data:`JOYSTICK_STEER_CHASE_S` (pedals-steer-rate). As a driver does, the
    throttle is released beyond :data:`JOYSTICK_SPEED_SHARE` times the vehicle's top speed
    (the log covers some speed beyond what the references ask, never a run-away that the
    collection would take for a diverged plant), and on a plant with tyres (its parameters
    have a ``friction``) the angle is kept within what they hold at the speed driven:
    ``|steer| <= atan(wheelbase * a / v^2)``, ``a`` :data:`JOYSTICK_GRIP_SHARE` of
    ``friction * g`` (a car at 40 m/s steered 0.2 rad spins, and the log it leaves is of a
    spin, not of driving).
    """
    spec = vehicle.spec
    lo, hi = spec.lower_array, spec.upper_array
    interface = vehicle.family.command_interface
    max_steer = vehicle.geometry.get("max_steer", 0.0)
    wheelbase = vehicle.geometry.get("wheelbase", 0.0)
    v_max = JOYSTICK_SPEED_SHARE * float(vehicle.top_speed)

    def bind(plant: Plant) -> Callable[[Any, Any], Any]:
        i_steer = plant.state_names.index("steer") if "steer" in plant.state_names else None
        i_v = plant.state_names.index(spec.state_names[0])
        friction = getattr(getattr(plant, "params", None), "friction", None)
        grip = JOYSTICK_GRIP_SHARE * 9.81 * float(friction) if friction else math.inf

        def fn(stick: Any, state: Any) -> Any:
            a, b = (float(c) for c in np.clip(np.asarray(stick, dtype=np.float64), -1.0, 1.0))
            if interface == "twist":
                return np.clip(np.array([a, b]) * hi, lo, hi)
            v = float(np.asarray(state)[i_v])
            if v >= v_max:
                a = min(a, 0.0)
            limit = max_steer
            if math.isfinite(grip) and wheelbase > 0 and v > 0:
                limit = min(max_steer, math.atan(wheelbase * grip / (v * v)))
            target = b * limit
            if interface == "pedals-steer":
                steer = target
            else:
                now = 0.0 if i_steer is None else float(np.asarray(state)[i_steer])
                steer = (target - now) / JOYSTICK_STEER_CHASE_S
            u = np.array([max(a, 0.0) * hi[0], max(-a, 0.0) * hi[1], steer])
            return np.clip(u, lo, hi)

        return fn

    return bind


def log_channels(vehicle: Vehicle) -> dict[str, str]:
    """Channels of a simulated log: log channel <- plant state name."""
    names = vehicle.spec.state_names
    out = {"x": "x", "y": "y", "heading": "heading"}
    out.update({n: n for n in names})
    if vehicle.family.name != "unicycle":
        out["steer"] = "steer"
    if "w" not in names:
        out["w"] = "yaw_rate"
    return out


def geometry_for_definition(vehicle: Vehicle) -> dict[str, float]:
    """``VehicleDef.geometry``: wheelbase, max_steer and the CoG's distance to the rear axle
    (the no-slip point: 0 for the kinematic bicycle, tracked at its rear axle)."""
    g = dict(vehicle.geometry)
    if vehicle.family.name == "dynamic-single-track":
        g.setdefault("wheelbase", vehicle.params.wheelbase)
        g["cog_to_rear"] = vehicle.params.cog_to_rear
    elif vehicle.family.name == "kinematic-bicycle":
        g["cog_to_rear"] = 0.0
    return g


def _a(word: str) -> str:
    """``word`` with its indefinite article (an angle, a length)."""
    return f"{'an' if word[:1] in 'aeiou' else 'a'} {word}"
