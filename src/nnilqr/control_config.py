"""The controller's knobs in one TOML file (``mpc.toml``): horizon, iterations, bounds mode,
formulation, cost weights and rate penalties.

Layout (every key optional; what is left out keeps the vehicle's default)::

    controller = "nnilqr"           # optional; when given, must be "nnilqr"
    vehicle = "gem"                 # optional; when given, must be the vehicle's name
    formulation = "frenet"          # or "paper"

    [mpc]                           # any field of nnilqr.mpc.MPCConfig
    horizon = 60                    # steps
    iterations = 3
    bounds = "box"                  # or "clamp" (the paper's)
    adaptation = true               # fit the model's last layer online (default false)
    adaptation_forgetting = 0.995   # RLS forgetting factor, memory 1 / (1 - f) steps
    yaw_gain = true                 # bicycle: scale its kinematic yaw rate by the measured
                                    # over the kinematic one, fitted online (default false)
    command_upper = [0.5, 1.0, 1.0]  # command limits tighter than the vehicle's, one per
                                    # command in its order and units (also command_lower);
                                    # within the vehicle's bounds, holding its safe command

    [weights]                       # any field of nnilqr.vehicles.tracking.TrackingWeights
                                    # (also accepted as [mpc.weights], as in a vehicle file)
    cross_track = 1.0               # 1/m^2
    heading = 2.0                   # 1/rad^2
    control = [0.05, 0.01, 0.1]     # one per command, in the vehicle's command order
                                    # (GEM defaults: pedal, brake, steering rate)
    control_rate = [0.0, 0.0, 0.05] # per command; leave out for no rate penalty

A classical baseline's parameter file (``controller = ...`` and ``[params]``, as ``nnilqr tune``
writes it) is not read here: ``nnilqr.baselines.load_params`` reads it.

The same values are the ROS 2 control node's parameters (``mpc.horizon``, ``weights.heading``,
...), so one file configures a simulation and the vehicle. :func:`effective` merges a file with a
vehicle's defaults; ``nnilqr config show`` prints the result with units.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nnilqr.mpc import MPCConfig, adaptation_outputs, command_limits
from nnilqr.vehicles.definition import VehicleDef
from nnilqr.vehicles.tracking import FORMULATIONS, TrackingWeights

#: the controller a settings file is for (its optional ``controller`` key)
MPC_CONTROLLER = "nnilqr"

#: units of the documented knobs, for ``nnilqr config show``
UNITS: Mapping[str, str] = {
    "mpc.horizon": "steps",
    "mpc.iterations": "per step",
    "mpc.cold_start_solves": "solves",
    "mpc.max_failures": "steps",
    "mpc.max_cross_track": "m",
    "mpc.max_heading_error": "rad",
    "mpc.window_points": "rows",
    "mpc.min_window_ds": "m",
    "mpc.projection_window": "m",
    "mpc.startup_timeout": "s",
    "mpc.resume_after": "s",
    "mpc.resume_margin": "of the limits",
    "mpc.stale_pose_after": "s",
    "mpc.stale_pose_speed": "m/s",
    "mpc.launch_speed": "m/s",
    "mpc.yaw_gain_memory": "s",
    "mpc.risk_weight": "per unit of spread (whitened)",
    "mpc.adaptation_max_deviation": "whitened units",
    "mpc.adaptation_prior_variance": "whitened units^2",
    "mpc.command_lower": "per command, its units",
    "mpc.command_upper": "per command, its units",
    "weights.cross_track": "1/m^2",
    "weights.heading": "1/rad^2",
    "weights.speed": "(s/m)^2",
    "weights.cross_track_rate": "(s/m)^2",
    "weights.heading_rate": "(s/rad)^2",
    "weights.speed_rate": "(s^2/m)^2",
}


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the iLQR-MPC takes from a configuration file.

    Attributes:
        mpc: the receding-horizon settings.
        weights: the tracking cost weights.
        formulation: the error-state formulation (``"frenet"`` or ``"paper"``).
        source: the file read, or ``"defaults"``.
    """

    mpc: MPCConfig
    weights: TrackingWeights
    formulation: str = "frenet"
    source: str = "defaults"

    def __post_init__(self) -> None:
        if self.formulation not in FORMULATIONS:
            raise ValueError(
                f"{self.source}: formulation must be one of {FORMULATIONS}, got "
                f"{self.formulation!r}"
            )

    def rows(self) -> list[tuple[str, str, str]]:
        """``(key, value, unit)`` of every setting, for printing."""
        out = [("formulation", self.formulation, "")]
        for prefix, obj in (("mpc", self.mpc), ("weights", self.weights)):
            for f in dataclasses.fields(obj):
                key = f"{prefix}.{f.name}"
                value = getattr(obj, f.name)
                unit = UNITS.get(key, "")
                if key == "weights.control" or key == "weights.control_rate":
                    unit = "per command"
                out.append((key, _show(value), unit))
        return out

    def ros_parameters(self) -> dict[str, Any]:
        """The settings as flat ROS 2 parameter names (``mpc.horizon``, ``weights.heading``)."""
        params: dict[str, Any] = {"formulation": self.formulation}
        for prefix, obj in (("mpc", self.mpc), ("weights", self.weights)):
            for f in dataclasses.fields(obj):
                value = getattr(obj, f.name)
                if value is None:
                    continue
                params[f"{prefix}.{f.name}"] = list(value) if isinstance(value, tuple) else value
        return params


def _show(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, tuple):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    return str(value)


#: what a key of each declared type takes (bool is no number here: true is not 1.0)
_KINDS: dict[str, tuple[str, Any]] = {
    "float": ("a number", lambda v: isinstance(v, int | float) and not isinstance(v, bool)),
    "int": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "str": ("a string", lambda v: isinstance(v, str)),
}


def _fields(cls: type, table: Any, where: str) -> dict[str, Any]:
    """The keys of one table as ``cls`` field values: each known, and of its field's type
    (``float``, ``int``, ``bool`` and ``str`` fields; others as the class checks them)."""
    if not isinstance(table, Mapping):
        raise ValueError(f"{where}: must be a table of keys, got {table!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {', '.join(sorted(fields))}")
    out = {}
    for k, v in table.items():
        declared = fields[k].type if isinstance(fields[k].type, str) else fields[k].type.__name__
        kind = _KINDS.get(declared)
        if kind is not None and not kind[1](v):
            raise ValueError(f"{where} {k}: must be {kind[0]}, got {v!r}")
        if isinstance(v, list):
            v = tuple(v)
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{where} {k}: must be finite, got {v}")
        out[k] = v
    return out


def defaults(vehicle: VehicleDef) -> ControllerConfig:
    """The vehicle's own defaults (its horizon and cost weights)."""
    return ControllerConfig(
        mpc=MPCConfig(horizon=vehicle.default_horizon), weights=vehicle.default_weights
    )


def effective(
    vehicle: VehicleDef,
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> ControllerConfig:
    """The vehicle's defaults, updated by the file ``path`` (TOML, module docstring) and then
    by ``overrides`` (flat keys as in :meth:`ControllerConfig.ros_parameters`, e.g. from the
    command line or ROS parameters).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a TOML syntax error, a baseline's parameter file, a file for another
            vehicle, an unknown key, or a bad value -- naming the file and the key.
    """
    base = defaults(vehicle)
    where = "defaults"
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        where = str(p)
        if not p.exists():
            raise FileNotFoundError(f"controller config not found: {p}")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{p}: not valid TOML ({err})") from None
    for key, value in (overrides or {}).items():
        section, _, name = key.partition(".")
        if name:
            data.setdefault(section, {})[name] = value
        else:
            data[section] = value
    nested = data.get("mpc", {}).get("weights") if isinstance(data.get("mpc"), dict) else None
    if nested is not None:  # [mpc.weights], as in a vehicle file, is [weights]
        data["mpc"] = {k: v for k, v in data["mpc"].items() if k != "weights"}
        data.setdefault("weights", {}).update(nested)
    if "params" in data or data.get("controller", MPC_CONTROLLER) != MPC_CONTROLLER:
        what = data.get("controller", "a classical")
        raise ValueError(
            f"{where}: this is a parameter file of the {what} baseline (controller and "
            "[params], read by nnilqr.baselines.load_params: pass it with --params), not an "
            "iLQR-MPC settings file (formulation, [mpc], [weights])"
        )
    data.pop("controller", None)
    if data.get("vehicle", vehicle.name) != vehicle.name:
        raise ValueError(
            f"{where}: vehicle = {data['vehicle']!r}: the file is for the {data['vehicle']}, "
            f"not the {vehicle.name}"
        )
    data.pop("vehicle", None)
    unknown = sorted(set(data) - {"formulation", "mpc", "weights"})
    if unknown:
        raise ValueError(f"{where}: unknown table(s) or key(s) {unknown}; use formulation, "
                         "[mpc] and [weights]")  # fmt: skip
    try:
        mpc = dataclasses.replace(
            base.mpc, **_fields(MPCConfig, data.get("mpc", {}), f"{where} [mpc]")
        )
        weights = dataclasses.replace(
            base.weights, **_fields(TrackingWeights, data.get("weights", {}), f"{where} [weights]")
        )
    except (TypeError, ValueError) as err:  # the dataclasses' names are the file's tables
        msg = str(err).replace("MPCConfig.", "[mpc] ").replace("TrackingWeights.", "[weights] ")
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    try:
        adaptation_outputs(mpc, vehicle.spec)
    except ValueError as err:
        raise ValueError(f"{where} [mpc] {str(err).removeprefix('MPCConfig.')}") from None
    m = len(vehicle.spec.control_names)
    for name in ("control", "control_rate"):
        value = getattr(weights, name)
        if value is not None and len(value) != m:
            raise ValueError(
                f"{where} [weights] {name}: {len(value)} entries, the {vehicle.name} has {m} "
                f"commands {vehicle.spec.control_names}"
            )
    try:
        command_limits(mpc, vehicle.spec)
    except ValueError as err:
        raise ValueError(f"{where} [mpc] {err}") from None
    return ControllerConfig(
        mpc=mpc,
        weights=weights,
        formulation=str(data.get("formulation", base.formulation)),
        source=where,
    )
