"""A vehicle from a TOML file, no Python: :func:`load_vehicle` -> :class:`VehicleDef`.

The file names a kinematics family (``families.py``) and its numbers; examples in the
repository's ``vehicles/`` folder (``rc_car.toml`` is the documented "add your vehicle"
example, ``iac.toml`` the Dallara AV-21). Schema (keys not listed are errors)::

    name = "rc_car"                  # [a-z0-9_-]+, the vehicle's short name
    description = "one line"
    kinematics = "kinematic-bicycle" # unicycle | kinematic-bicycle | dynamic-single-track
    rate_hz = 20                     # control rate; or dt = 0.05 (s): exactly one
    top_speed = 3.0                  # m/s, or "11 km/h" (unicycle: default the v_cmd bound)
    real_log = "glob"                # optional: the vehicle's real log, relative to the
                                     # real-data folder
    max_lateral_accel = 3.0          # optional, m/s^2: caps recorded references' speed in
                                     # bends, v <= sqrt(a / |kappa|) (default: half the
                                     # [plant] friction's grip, else 0.4 g)
    max_yaw_rate = "60 deg/s"        # optional, rad/s or "<n> deg/s": v <= w / |kappa|
                                     # (default: unicycle w_gain x the w_cmd bound, else none)

    [[state]]                        # the learned model's state, in the family's order
    name = "v"                       # the first state is the speed and is named "v"
    unit = "m/s"

    [[control]]                      # the commands, in the family's order
    name = "throttle"
    unit = "1"
    lower = 0.0                      # bounds, in the channel's unit; lower <= upper
    upper = 1.0
    safe = 0.0                       # the command that stops the vehicle (default 0,
                                     # clipped into the bounds)
    rate_limit = 10.0                # optional: unit per second on the way to `safe` during
                                     # a safe stop (given for one control: needed for all)

    [geometry]                       # m and rad, numbers or "<number> <unit>"
    wheelbase = 0.26                 # kinematic-bicycle (the single track: cog_to_front +
    max_steer = "23 deg"             # cog_to_rear of [plant]); max_steer: both cars

    [plant]                          # the family's plant parameters (plants.py), SI or
    accel_max = 4.0                  # "<number> <unit>"; --plant FILE.toml overrides them

    [mpc]
    horizon = 30                     # steps (default: about 2 s)
    [mpc.weights]                    # TrackingWeights fields; control (one per command,
    cross_track = 1.0                # default 0.01 / bound^2), control_rate (optional)

    [log]                            # how the vehicle's logs are read (nnilqr.logs)
    format = "csv"                   # a logs.FORMATS name or "auto" (default)
    time = "stamp:ms"                # csv/parquet: the time column[:unit], unit s|ms|us|ns
                                     # (or row_dt = 0.05: the rows' spacing, s, no column)
    [log.map]                        # csv/parquet: channel -> column, every state and
    v = "speed"                      # control channel (plus x, y, heading, ... optional)

    [pedals]                         # optional, pedal families: the throttle's released
    idle = 0.0                       # value and the brake command where braking begins
    brake_start = 0.0                # (its dead band's end), in the commands' units; the
                                     # MPC never presses both (tracking.Pedals)

    [driver]                         # optional overrides of tracks.DriverConfig

Every file vehicle can be calibrated (``nnilqr calibrate --vehicle PATH.toml``): the family
plant's free ``[plant]`` parameters are fitted to a real log by open-loop replay
(``fit_plant.py``), and the result is a plant TOML that ``--plant FILE.toml`` reads.

Units (``families.UNITS``): bounds, safe values and rate limits are converted at load to the
SI unit of their kind (``deg`` -> rad, ``deg/s`` -> rad/s, ``km/h`` -> m/s, ``%`` -> 1;
pressures stay kPa), and the specification carries the SI unit; a log column of a channel is
read in the channel's unit, :attr:`VehicleFile.log_scale` gives the factor to SI per channel
(the generic csv/parquet readers' ``scale`` option). Every bad input is one ValueError line
``<file>: <key>: <what is wrong>``.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from nnilqr.vehicles.base import VehicleSpec
from nnilqr.vehicles.definition import DEFAULT_LATERAL_ACCEL, VehicleDef
from nnilqr.vehicles.families import (
    FAMILIES,
    SI,
    Family,
    Vehicle,
    geometry_for_definition,
    joystick,
    log_channels,
    nominal_model,
    parse_quantity,
    parse_unit,
    plant_factory,
    plant_values,
    problem_builder,
)
from nnilqr.vehicles.fit_plant import calibration, calibration_channels
from nnilqr.vehicles.plants import params_from_table
from nnilqr.vehicles.tracking import TrackingWeights

__all__ = ["VehicleFile", "load_vehicle", "read_vehicle_file"]

_TOP_KEYS = (
    "name", "description", "kinematics", "rate_hz", "dt", "top_speed", "real_log", "state",
    "control", "geometry", "plant", "mpc", "log", "driver", "max_lateral_accel", "max_yaw_rate",
    "pedals",
)  # fmt: skip
#: m/s^2, standard gravity
_G = 9.80665
_STATE_KEYS = ("name", "unit", "description")
_CONTROL_KEYS = ("name", "unit", "lower", "upper", "safe", "rate_limit", "description")
_GEOMETRY_KINDS = {"wheelbase": "length", "max_steer": "angle", "track_width": "length"}
_LOG_KEYS = ("format", "time", "row_dt", "map")
#: Hz, the control rates a vehicle file may give (a controller and its learned model step at
#: this rate: below, nothing tracks; above, a horizon of seconds is thousands of steps)
RATE_HZ = (0.5, 1000.0)
_GENERIC_FORMATS = ("csv", "parquet")
_NAME = re.compile(r"^[a-z0-9][a-z0-9_\-]*$")
#: channels a log map may name besides the vehicle's own (poses, measured steering)
_EXTRA_CHANNELS = ("x", "y", "heading", "steer", "lat", "lon")


@dataclass(frozen=True)
class VehicleFile:
    """A parsed and validated vehicle file (module docstring).

    Attributes:
        path: the file.
        vehicle: what the family builders read (spec, geometry, plant parameters, weights).
        description: one line.
        horizon: the MPC horizon, steps.
        log_format: ``logs.FORMATS`` name or ``"auto"``.
        log_mapping: channel -> column (generic formats).
        log_time: ``"column[:unit]"`` or None.
        log_row_dt: s, the row spacing of a generic log without a time column, or None.
        log_scale: channel -> factor from the channel's file unit to its SI unit, for the
            channels whose unit is not SI (generic readers' ``scale`` option).
        file_units: channel -> the unit the file gives (before conversion).
        driver: overrides of ``tracks.DriverConfig``.
        real_log: glob of the vehicle's real log, or None.
        max_lateral_accel: m/s^2, the reference speed cap's lateral acceleration.
        max_yaw_rate: rad/s, the reference speed cap's yaw rate (inf: none).
    """

    path: Path
    vehicle: Vehicle
    description: str
    horizon: int
    log_format: str
    log_mapping: Mapping[str, str]
    log_time: str | None
    log_row_dt: float | None
    log_scale: Mapping[str, float]
    file_units: Mapping[str, str]
    driver: Mapping[str, Any]
    real_log: str | None
    max_lateral_accel: float = DEFAULT_LATERAL_ACCEL
    max_yaw_rate: float = math.inf

    def definition(self) -> VehicleDef:
        """The :class:`VehicleDef` of this file."""
        v = self.vehicle
        return VehicleDef(
            spec=v.spec,
            kinematics=v.family.name,
            command_interface=v.family.command_interface,
            description=self.description,
            problem=problem_builder(v),
            nominal_model=nominal_model(v),
            make_plant=plant_factory(v),
            joystick=joystick(v),
            log_channels=log_channels(v),
            default_horizon=self.horizon,
            default_weights=v.weights,
            top_speed=v.top_speed,
            geometry=geometry_for_definition(v),
            calibration=calibration(v),
            calibration_channels=calibration_channels(v),
            driver=self.driver,
            real_log=self.real_log,
            log_format=self.log_format,
            log_mapping=self.log_mapping,
            log_time=self.log_time,
            log_row_dt=self.log_row_dt,
            log_scale=self.log_scale,
            source=str(self.path),
            lateral_accel_limit=self.max_lateral_accel,
            yaw_rate_limit=None if math.isinf(self.max_yaw_rate) else self.max_yaw_rate,
        )


def load_vehicle(path: str | Path) -> VehicleDef:
    """The vehicle defined by the TOML file ``path`` (module docstring).

    Raises:
        FileNotFoundError: no such file.
        ValueError: one line ``<file>: <key>: <what is wrong>``.
    """
    return read_vehicle_file(path).definition()


class _Where:
    """Builds the one-line errors ``<file>: <key>: <message>``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def error(self, key: str, message: str) -> ValueError:
        return ValueError(f"{self.path}: {key}: {message}")


def _table(data: Mapping[str, Any], key: str, w: _Where, required: bool = False) -> dict:
    if key not in data:
        if required:
            raise w.error(key, "missing (a table)")
        return {}
    value = data[key]
    if not isinstance(value, Mapping):
        raise w.error(key, f"must be a table, got {type(value).__name__}")
    return dict(value)


def _unknown(table: Mapping[str, Any], known: tuple[str, ...], key: str, w: _Where) -> None:
    for k in table:
        if k not in known:
            where = f"{key}.{k}" if key else k
            raise w.error(where, f"unknown key; known: {', '.join(known)}")


def _number(value: Any, key: str, w: _Where) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise w.error(key, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise w.error(key, f"must be finite, got {value!r}")
    return float(value)


def _string(data: Mapping[str, Any], key: str, w: _Where, default: str | None = None) -> str:
    if key not in data:
        if default is None:
            raise w.error(key, "missing (a string)")
        return default
    value = data[key]
    if not isinstance(value, str) or not value.strip():
        raise w.error(key, f"must be a non-empty string, got {value!r}")
    return value


def _channels(data: Mapping[str, Any], key: str, roles: tuple, family: Family, w: _Where) -> list:
    items = data.get(key)
    what = "states" if key == "state" else "controls"
    expected = ", ".join(r.meaning for r in roles)
    if items is None:
        raise w.error(
            key, f"missing: the {family.name} family needs {len(roles)} {what} ({expected})"
        )
    if not isinstance(items, list) or not all(isinstance(c, Mapping) for c in items):
        raise w.error(key, f"must be an array of tables ([[{key}]] entries)")
    if len(items) != len(roles):
        raise w.error(
            key,
            f"{len(items)} given; the {family.name} family needs {len(roles)} {what} in this "
            f"order: {expected}",
        )
    out = []
    seen: set[str] = set()
    for i, (item, role) in enumerate(zip(items, roles, strict=True)):
        at = f"{key}[{i}]"
        _unknown(item, _STATE_KEYS if key == "state" else _CONTROL_KEYS, at, w)
        name = _string(item, "name", _Where(w.path)) if "name" in item else None
        if name is None:
            raise w.error(f"{at}.name", f"missing (the {role.meaning} channel's name)")
        if not _NAME.match(name.replace(".", "_")) or name in seen:
            raise w.error(f"{at}.name", f"{name!r} must be a distinct identifier")
        seen.add(name)
        if "unit" not in item:
            raise w.error(f"{at}.unit", f"missing (the unit of {name!r})")
        try:
            kind, factor = parse_unit(item["unit"])
        except ValueError as err:
            raise w.error(f"{at}.unit", str(err)) from None
        if kind not in role.kinds:
            allowed = " or ".join(f"{k} ({SI[k]})" for k in role.kinds)
            raise w.error(
                f"{at}.unit",
                f"{item['unit']!r} is a {kind}; {name!r} is the {family.name} family's "
                f"{role.meaning}, which needs a {allowed}",
            )
        out.append((name, item, kind, factor))
    return out


def read_vehicle_file(path: str | Path) -> VehicleFile:
    """Parse and validate a vehicle file (module docstring) without building the definition.

    Raises:
        FileNotFoundError: no such file.
        ValueError: one line ``<file>: <key>: <what is wrong>``.
    """
    path = Path(path)
    w = _Where(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"vehicle file not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    _unknown(data, _TOP_KEYS, "", w)

    name = _string(data, "name", w)
    if not _NAME.match(name):
        raise w.error("name", f"{name!r} must match [a-z0-9][a-z0-9_-]*")
    description = _string(data, "description", w, default=f"{name} (from {path.name})")
    kin = _string(data, "kinematics", w)
    if kin not in FAMILIES:
        raise w.error("kinematics", f"unknown family {kin!r}; known: {', '.join(FAMILIES)}")
    family = FAMILIES[kin]

    if ("rate_hz" in data) == ("dt" in data):
        raise w.error("rate_hz", "give exactly one of rate_hz (Hz) or dt (s)")
    if "rate_hz" in data:
        rate = _number(data["rate_hz"], "rate_hz", w)
        if not RATE_HZ[0] <= rate <= RATE_HZ[1]:
            raise w.error("rate_hz", f"{rate:g} Hz lies outside {RATE_HZ[0]:g}-{RATE_HZ[1]:g} Hz")
        dt = 1.0 / rate
    else:
        dt = _number(data["dt"], "dt", w)
        if not 1.0 / RATE_HZ[1] <= dt <= 1.0 / RATE_HZ[0]:
            raise w.error(
                "dt",
                f"{dt:g} s lies outside {1 / RATE_HZ[1]:g}-{1 / RATE_HZ[0]:g} s (the rate "
                f"{RATE_HZ[0]:g}-{RATE_HZ[1]:g} Hz)",
            )

    states = _channels(data, "state", family.states, family, w)
    controls = _channels(data, "control", family.controls, family, w)
    if states[0][0] != "v":
        raise w.error("state[0].name", f"the speed state must be named 'v', got {states[0][0]!r}")
    clash = {s[0] for s in states} & {c[0] for c in controls}
    if clash:
        raise w.error("control", f"names {sorted(clash)} are also state names")

    lower, upper, safe, rates = [], [], [], []
    for i, (cname, item, _, factor) in enumerate(controls):
        at = f"control[{i}]"
        for key in ("lower", "upper"):
            if key not in item:
                raise w.error(f"{at}.{key}", f"missing (the bound of {cname!r}, {item['unit']})")
        lo = _number(item["lower"], f"{at}.lower", w) * factor
        hi = _number(item["upper"], f"{at}.upper", w) * factor
        if lo > hi:
            raise w.error(
                f"{at}.lower", f"lower {item['lower']} > upper {item['upper']} for {cname!r}"
            )
        s = _number(item["safe"], f"{at}.safe", w) * factor if "safe" in item else 0.0
        if "safe" in item and not lo <= s <= hi:
            bounds = f"[{item['lower']}, {item['upper']}]"
            raise w.error(f"{at}.safe", f"{item['safe']} lies outside {bounds}")
        s = min(max(s, lo), hi)
        lower.append(lo)
        upper.append(hi)
        safe.append(s)
        if "rate_limit" in item:
            r = _number(item["rate_limit"], f"{at}.rate_limit", w) * factor
            if r <= 0:
                raise w.error(f"{at}.rate_limit", f"must be positive, got {item['rate_limit']}")
            rates.append(r)
        else:
            rates.append(None)
    if all(r is None for r in rates):
        stop_rates = None
    else:
        missing = [i for i, r in enumerate(rates) if r is None]
        if missing:
            raise w.error(
                f"control[{missing[0]}].rate_limit",
                "missing: give rate_limit for every control or for none",
            )
        stop_rates = tuple(float(r) for r in rates)
    try:
        spec = VehicleSpec(
            name=name,
            dt=dt,
            state_names=tuple(s[0] for s in states),
            state_units=tuple(SI[s[2]] for s in states),
            control_names=tuple(c[0] for c in controls),
            control_units=tuple(SI[c[2]] for c in controls),
            lower=tuple(lower),
            upper=tuple(upper),
            safe_command=tuple(safe),
            stop_rates=stop_rates,
        )
    except ValueError as err:
        raise w.error("control", str(err)) from None

    geometry = _geometry(data, family, w)
    table = _table(data, "plant", w)
    values = plant_values(table, str(path), family)
    params = params_from_table(family.params, values, f"{path}: plant")
    if kin == "dynamic-single-track" and "wheelbase" in geometry:
        if not math.isclose(geometry["wheelbase"], params.wheelbase, rel_tol=1e-3):
            raise w.error(
                "geometry.wheelbase",
                f"{geometry['wheelbase']} m differs from plant cog_to_front + cog_to_rear = "
                f"{params.wheelbase} m",
            )

    if "top_speed" in data:
        try:
            top = parse_quantity(data["top_speed"], "speed")
        except ValueError as err:
            raise w.error("top_speed", str(err)) from None
        if top <= 0:
            raise w.error("top_speed", f"must be positive, got {data['top_speed']}")
    elif kin == "unicycle":
        top = max(abs(spec.lower[0]), abs(spec.upper[0]))
    else:
        raise w.error("top_speed", "missing (m/s, or '<number> km/h')")

    horizon, weights = _mpc(data, spec, w)
    log_format, mapping, time, row_dt = _log(data, spec, w)
    file_units = {s[0]: s[1]["unit"] for s in states} | {c[0]: c[1]["unit"] for c in controls}
    scale = {n: f for n, _, _, f in (*states, *controls) if f != 1.0}
    driver = _table(data, "driver", w)
    real_log = _string(data, "real_log", w) if "real_log" in data else None
    a_lat, w_max = _turn_limits(data, kin, spec, params, w)
    pedals = _pedals(data, family, controls, w)
    vehicle = Vehicle(family, spec, geometry, params, weights, top, str(path), pedals)
    return VehicleFile(
        path=path,
        vehicle=vehicle,
        description=description,
        horizon=horizon,
        log_format=log_format,
        log_mapping=mapping,
        log_time=time,
        log_row_dt=row_dt,
        log_scale=scale,
        file_units=file_units,
        driver=driver,
        real_log=real_log,
        max_lateral_accel=a_lat,
        max_yaw_rate=w_max,
    )


def _turn_limits(
    data: Mapping[str, Any], kin: str, spec: VehicleSpec, params: Any, w: _Where
) -> tuple[float, float]:
    """``(max_lateral_accel m/s^2, max_yaw_rate rad/s)``: the file's values, else what the
    family knows: half the tyre grip ``friction g / 2`` (dynamic single track) or 0.4 g; the
    skid-steer plant's steady yaw rate at its full command, ``w_gain * |w_cmd| bound``
    (unicycle), else no yaw-rate limit (inf)."""
    out = []
    for key, kind in (("max_lateral_accel", "acceleration"), ("max_yaw_rate", "angular rate")):
        if key not in data:
            out.append(None)
            continue
        try:
            val = parse_quantity(data[key], kind)
        except ValueError as err:
            raise w.error(key, str(err)) from None
        if val <= 0:
            raise w.error(key, f"must be positive, got {data[key]!r}")
        out.append(val)
    a_lat, w_max = out
    if a_lat is None:
        friction = getattr(params, "friction", None)
        a_lat = 0.5 * friction * _G if friction is not None else DEFAULT_LATERAL_ACCEL
    if w_max is None:
        if kin == "unicycle":
            w_max = params.w_gain * max(abs(spec.lower[1]), abs(spec.upper[1]))
        else:
            w_max = math.inf
    return float(a_lat), float(w_max)


def _geometry(data: Mapping[str, Any], family: Family, w: _Where) -> dict[str, float]:
    table = _table(data, "geometry", w, required=bool(family.geometry))
    _unknown(table, tuple(_GEOMETRY_KINDS), "geometry", w)
    out = {}
    for key, value in table.items():
        try:
            out[key] = parse_quantity(value, _GEOMETRY_KINDS[key])
        except ValueError as err:
            raise w.error(f"geometry.{key}", str(err)) from None
        if out[key] <= 0:
            raise w.error(f"geometry.{key}", f"must be positive, got {value!r}")
        if key == "max_steer" and out[key] >= math.pi / 2:
            raise w.error(
                f"geometry.{key}",
                f"{value!r} is a quarter turn or more: the road wheels' angle is below 90 deg (a "
                f"steering-wheel angle divided by the steering ratio)",
            )
    for key in family.geometry:
        if key not in out:
            raise w.error(f"geometry.{key}", f"missing (the {family.name} family needs it)")
    return out


def _pedals(data: Mapping[str, Any], family: Family, controls: list, w: _Where) -> dict:
    """``[pedals]``: the throttle's released value ``idle`` and the brake command where
    braking begins, ``brake_start`` (the end of its dead band), in the commands' file units;
    a pedal family only (its first two commands)."""
    table = _table(data, "pedals", w)
    if not table:
        return {}
    if not family.command_interface.startswith("pedals"):
        raise w.error("pedals", f"the {family.name} family has no pedals")
    _unknown(table, ("idle", "brake_start"), "pedals", w)
    out = {}
    for key, i in (("idle", 0), ("brake_start", 1)):
        if key in table:
            out[key] = _number(table[key], f"pedals.{key}", w) * controls[i][3]
    return out


def _mpc(data: Mapping[str, Any], spec: VehicleSpec, w: _Where) -> tuple[int, TrackingWeights]:
    table = _table(data, "mpc", w)
    _unknown(table, ("horizon", "weights"), "mpc", w)
    horizon = table.get("horizon", max(2, round(2.0 / spec.dt)))
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise w.error("mpc.horizon", f"must be an integer >= 1, got {horizon!r}")
    wt = dict(table.get("weights", {}))
    if not isinstance(table.get("weights", {}), Mapping):
        raise w.error("mpc.weights", "must be a table")
    known = tuple(f.name for f in fields(TrackingWeights))
    _unknown(wt, known, "mpc.weights", w)
    if "control" not in wt:
        wt["control"] = [
            0.01 / max(abs(lo), abs(hi), 1e-9) ** 2
            for lo, hi in zip(spec.lower, spec.upper, strict=True)
        ]
    m = len(spec.control_names)
    for key in ("control", "control_rate"):
        if key in wt:
            if not isinstance(wt[key], list) or len(wt[key]) != m:
                raise w.error(
                    f"mpc.weights.{key}", f"must be a list of {m} numbers, one per command"
                )
            wt[key] = tuple(wt[key])
    try:
        weights = TrackingWeights(**wt)
    except (TypeError, ValueError) as err:
        raise w.error("mpc.weights", str(err)) from None
    return horizon, weights


def _log(
    data: Mapping[str, Any], spec: VehicleSpec, w: _Where
) -> tuple[str, dict[str, str], str | None, float | None]:
    from nnilqr.logs import CHANNELS, FORMATS

    table = _table(data, "log", w)
    _unknown(table, _LOG_KEYS, "log", w)
    fmt = _string(table, "format", w, default="auto") if "format" in table else "auto"
    if fmt != "auto" and fmt not in FORMATS:
        raise w.error("log.format", f"unknown format {fmt!r}; known: auto, {', '.join(FORMATS)}")
    mapping = table.get("map", {})
    if not isinstance(mapping, Mapping):
        raise w.error("log.map", "must be a table channel -> column")
    own = (*spec.state_names, *spec.control_names)
    for ch, col in mapping.items():
        if ch not in own and ch not in _EXTRA_CHANNELS and ch not in CHANNELS:
            raise w.error(
                f"log.map.{ch}", f"unknown channel; the vehicle's channels are {', '.join(own)}"
            )
        if not isinstance(col, str) or not col:
            raise w.error(f"log.map.{ch}", f"must be a column name, got {col!r}")
    time = table.get("time")
    if time is not None:
        if not isinstance(time, str) or not time:
            raise w.error("log.time", f"must be 'column[:unit]', got {time!r}")
        col, _, unit = time.rpartition(":") if ":" in time else (time, "", "")
        if unit and unit not in ("s", "ms", "us", "ns"):
            raise w.error("log.time", f"unit {unit!r} must be one of s, ms, us, ns")
        if not col:
            raise w.error("log.time", f"no column in {time!r}")
    row_dt = table.get("row_dt")
    if row_dt is not None:
        ok = isinstance(row_dt, int | float) and not isinstance(row_dt, bool)
        if not (ok and math.isfinite(row_dt) and row_dt > 0):
            raise w.error("log.row_dt", f"must be a positive number of seconds, got {row_dt!r}")
        row_dt = float(row_dt)
    if time is not None and row_dt is not None:
        raise w.error("log.row_dt", "give the time column or the row spacing, not both")
    if fmt in _GENERIC_FORMATS or (fmt == "auto" and mapping):
        missing = [ch for ch in own if ch not in mapping]
        if missing:
            raise w.error(f"log.map.{missing[0]}", "missing channel: map every state and control")
        if time is None and row_dt is None:
            raise w.error(
                "log.time",
                f"missing: a {fmt} log needs its time column[:unit] (or row_dt, its rows' spacing)",
            )
    elif mapping:
        raise w.error("log.map", f"format {fmt!r} has fixed columns; a map needs csv or parquet")
    elif row_dt is not None:
        raise w.error("log.row_dt", f"format {fmt!r} knows its timing; row_dt needs csv or parquet")
    return fmt, {str(k): str(v) for k, v in mapping.items()}, time, row_dt
