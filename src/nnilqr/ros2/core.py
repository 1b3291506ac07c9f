"""The ROS-free part of the live nodes: controller construction, the control loop, its watchdog.

The live control loop, written without ROS so that it can be tested in any environment. It
has two halves that the ``control`` node runs in two threads, so that the timer never waits for
a solve (a real-time loop: the rate holds whatever a solve costs):

- the solver (:class:`SolverThread`, a plain thread): each time fresh odometry arrives,
  :meth:`ControlLoop.solve` runs the estimator and the MPC on it and publishes a
  :class:`Plan`, the solve's first command followed by the MPC's shifted plan (``MPC.plan``),
  time-indexed from the time of the state it was solved from;
- the tick (:meth:`ControlLoop.tick`, the node's timer at the vehicle's rate; well
  under a millisecond of work): the watchdog, then the latest plan's command for now, row
  ``k = floor((now - plan.t) / dt)`` (``k = 0``, the solve's first command, when the solve
  ran on the latest odometry; a later row when the solver fell behind), returning the command
  ``[m]`` and a :class:`TickReport` (what goes on the diagnostics topic).

The node only converts messages into calls: :meth:`ControlLoop.on_odometry`
(``nav_msgs/Odometry``: pose and twist; for the GEM also the steering angle and rate,
:meth:`ControlLoop.on_steering`), :meth:`ControlLoop.on_fix` (``sensor_msgs/NavSatFix``,
optional).

Watchdog (checked first on every tick; a stop moves the previous command one rate-limited step
toward the safe command per tick, :func:`~nnilqr.vehicles.base.safe_stop_command`, and every
command passes :func:`~nnilqr.vehicles.base.sanitize_command`: finite, within bounds):

- no odometry received yet (or, with ``estimator="fix"``, no GNSS fix for
  ``fix_timeout``): safe stop, not latched (the loop starts when they arrive);
- odometry older than ``LoopConfig.odom_timeout``: safe stop, latched until :meth:`reset`;
- no plan yet, or the latest plan older than ``LoopConfig.plan_timeout`` (the solver is stuck
  or starved): safe stop, not latched (tracking resumes with the next plan);
- a solver failure streak or the vehicle off the path: the MPC's own safe stop (latched in the
  MPC, ``MPCConfig.max_failures`` / ``max_cross_track`` / ``max_heading_error``), eased here;
- deadline misses, counted and reported, never blocking: a solve that took longer than a
  control period, and a tick that came more than half a period late (or whose own work took
  longer than a period).

Estimation: ``estimator="odom"`` takes the pose of the odometry message as it is (the pose of a
localization stack, e.g. a GNSS/INS); ``"fix"`` runs :class:`~nnilqr.estimate.PoseFilter`:
propagation with the odometry's speed and yaw rate, updates with fresh GNSS fixes (converted to
the reference's local frame by :class:`~nnilqr.reference.LocalFrame`) and with the odometry's
heading (the INS heading). A fix is weighed by the horizontal covariance its receiver reports
(:func:`fix_sigma`; ``LoopConfig.fix_covariance``), else by ``FilterConfig.sigma_gps``; the
filter's figures are node parameters ``filter.<name>`` (:func:`filter_config`).

Settings and references: :func:`controller_config` layers the vehicle's defaults, an
``mpc.toml``, command-line options and the node's ROS parameters into one
:class:`~nnilqr.control_config.ControllerConfig`; :class:`PathMPC` is the controller whose
reference arrives at run time (a ``nav_msgs/Path``, :func:`reference_from_path`).

Clock: the loop takes its times from ``clock`` or the ``now`` given; the node passes its ROS
clock (wall time, or ``/clock`` with ``use_sim_time``), the tests their own numbers. Only the
work times (``solve_ms``, ``tick_ms``) are measured on the wall clock.

Shapes: a command ``u`` is ``[m]`` (``m = len(spec.control_names)``), a pose ``[3]``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nnilqr import control_config, dynamics
from nnilqr.control_config import ControllerConfig
from nnilqr.coverage import Coverage
from nnilqr.estimate import FilterConfig, PoseFilter
from nnilqr.mpc import MPC, Controller, MPCConfig, Observation, StepRecord
from nnilqr.reference import LocalFrame, Reference
from nnilqr.ros2.topics import state_sources
from nnilqr.vehicles.base import VehicleSpec, safe_stop_command, sanitize_command
from nnilqr.vehicles.definition import VehicleDef

#: origin (lat, lon in deg) of the local frame in which references in metres are given, used to
#: convert NavSatFix messages; an arbitrary default on the Texas A&M campus (the paper's site)
DEFAULT_ORIGIN: tuple[float, float] = (30.6187, -96.3365)

#: watchdog statuses of :class:`TickReport` (besides the MPC's own status names)
NO_ODOMETRY = "no_odometry"
STALE_ODOMETRY = "stale_odometry"
NO_FIX = "no_fix"
NO_PLAN = "no_plan"
STALE_PLAN = "stale_plan"
#: status of :class:`PathMPC` before its first reference has arrived
NO_REFERENCE = "no_reference"


#: ``sensor_msgs/NavSatFix.position_covariance_type`` of a fix that reports no covariance
COVARIANCE_TYPE_UNKNOWN = 0


def fix_sigma(covariance: Sequence[float], covariance_type: int) -> float | None:
    """The horizontal standard deviation (m per axis) a ``NavSatFix`` reports: the root of the
    mean of its east and north variances (``position_covariance[0]`` and ``[4]``, ENU, m^2);
    None when the type is unknown or the variances are not finite and positive."""
    if int(covariance_type) == COVARIANCE_TYPE_UNKNOWN or len(covariance) < 5:
        return None
    ve, vn = float(covariance[0]), float(covariance[4])
    var = 0.5 * (ve + vn)
    if not (math.isfinite(ve) and math.isfinite(vn) and ve >= 0 and vn >= 0 and var > 0):
        return None
    return math.sqrt(var)


#: the pose filter's settings that are node parameters (``filter.<name>``)
FILTER_PARAMETERS = (
    "sigma_v", "sigma_w", "slip", "sigma_gps", "sigma_heading", "estimate_lever",
    "initial_lever_sigma", "sigma_lever_rate", "max_lever",
)  # fmt: skip


def filter_parameter_defaults() -> dict[str, bool | float]:
    """What the control node declares for the pose filter: ``{name: default}`` for each of
    :data:`FILTER_PARAMETERS` (``filter.<name>``), as plain Python bools and floats."""
    base = FilterConfig()
    out: dict[str, bool | float] = {}
    for k in FILTER_PARAMETERS:
        v = getattr(base, k)
        out[k] = v if isinstance(v, bool) else float(v)
    return out


def filter_config(values: Mapping[str, Any]) -> FilterConfig:
    """A :class:`FilterConfig` from ``{name: value}`` (names of :data:`FILTER_PARAMETERS`,
    as the ``filter.<name>`` node parameters give them; the others keep their defaults).

    Raises:
        ValueError: an unknown name, or a value the filter refuses (naming the parameter).
    """
    unknown = sorted(set(values) - set(FILTER_PARAMETERS))
    if unknown:
        raise ValueError(f"unknown filter parameter(s) {unknown}; known: {FILTER_PARAMETERS}")
    base = FilterConfig()
    kw = {k: _coerce(v, getattr(base, k)) for k, v in values.items()}
    try:
        return FilterConfig(**kw)
    except (TypeError, ValueError) as err:
        raise ValueError(f"filter parameters {kw}: {err}") from err


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Planar yaw (rad) -> unit quaternion ``(x, y, z, w)``."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Quaternion ``(x, y, z, w)`` -> yaw (rad) in (-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def vehicle_def(vehicle: str | VehicleDef) -> VehicleDef:
    """The definition of ``vehicle``: a built-in name or a vehicle file (``vehicles.get``)."""
    from nnilqr import vehicles

    return vehicles.get(vehicle)


def vehicle_spec(vehicle: str | VehicleDef) -> VehicleSpec:
    """The :class:`VehicleSpec` of ``vehicle`` (a name or a vehicle file)."""
    return vehicle_def(vehicle).spec


def default_horizon(vehicle: str | VehicleDef) -> int:
    """The vehicle's default MPC horizon (``VehicleDef.default_horizon``, about 2 s)."""
    return int(vehicle_def(vehicle).default_horizon)


def build_problem(
    vehicle: str | VehicleDef,
    model: dynamics.MLPModel,
    horizon_points: int,
    formulation: str,
    weights: Any = None,
) -> tuple[Any, Any]:
    """``(problem, model_params)``: the vehicle's tracking problem on the learned ``model``
    with a reference window of ``horizon_points`` rows (``VehicleDef.tracking_problem``)."""
    return vehicle_def(vehicle).tracking_problem(model, horizon_points, formulation, weights)


def load_model(vehicle: str, path: str | Path) -> dynamics.MLPModel:
    """Load a model file and check that it models ``vehicle``'s states and commands."""
    model = dynamics.load(path)
    spec = vehicle_spec(vehicle)
    if tuple(model.state_names) != tuple(spec.state_names) or tuple(model.control_names) != tuple(
        spec.control_names
    ):
        raise ValueError(
            f"{path}: the model maps {model.state_names} x {model.control_names}, the {vehicle} "
            f"needs {spec.state_names} x {spec.control_names}"
        )
    if not math.isclose(model.dt, spec.dt, rel_tol=1e-6):
        raise ValueError(f"{path}: model dt {model.dt} s differs from the {vehicle}'s {spec.dt} s")
    return model


def load_reference(name_or_file: str, vehicle: str) -> Reference:
    """A reference by track name or CSV file (see :func:`nnilqr.tracks.load_reference`)."""
    from nnilqr import tracks

    return tracks.load_reference(name_or_file, vehicle=vehicle)


def build_mpc(
    vehicle: str,
    model_path: str | Path,
    reference: Reference,
    *,
    formulation: str = "frenet",
    config: MPCConfig | None = None,
    weights: Any = None,
) -> MPC:
    """The MPC of ``vehicle`` on the model in ``model_path`` along ``reference``.

    ``config`` defaults to :class:`~nnilqr.mpc.MPCConfig` with the vehicle's horizon
    (:func:`default_horizon`), ``weights`` to the vehicle's cost weights.
    """
    model = load_model(vehicle, model_path)
    cfg = config if config is not None else MPCConfig(horizon=default_horizon(vehicle))
    problem, params = build_problem(vehicle, model, cfg.window_points, formulation, weights)
    return MPC(
        problem, params, reference, vehicle_spec(vehicle), cfg, coverage=_coverage(model),
        ensemble=dynamics.load_ensemble(model_path),
    )  # fmt: skip


def _coverage(model: dynamics.MLPModel) -> Coverage | None:
    """The training coverage stored in the model file (None in older files)."""
    d = model.metadata.get("coverage")
    return None if d is None else Coverage.from_dict(d)


def mpc_factory(
    vehicle: str, model_path: str | Path, config: ControllerConfig
) -> Callable[[Reference], MPC]:
    """``make(reference) -> MPC``: the vehicle's MPC on the model in ``model_path`` with the
    settings, weights and formulation of ``config``, along any reference. The tracking problem
    is built once, so every MPC it makes shares one compiled solver (compiled at the first
    step of the first of them)."""
    model = load_model(vehicle, model_path)
    problem, params = build_problem(
        vehicle, model, config.mpc.window_points, config.formulation, config.weights
    )
    spec = vehicle_spec(vehicle)
    coverage = _coverage(model)
    members = dynamics.load_ensemble(model_path)  # K = 1: no spread (StepRecord.spread NaN)

    def make(reference: Reference) -> MPC:
        return MPC(
            problem, params, reference, spec, config.mpc, coverage=coverage, ensemble=members
        )

    return make


# -- the controller's settings as ROS 2 parameters ------------------------------------------
def parameter_defaults(config: ControllerConfig) -> dict[str, Any]:
    """What the control node declares: every knob of ``config`` under its flat ROS 2 name
    (:meth:`~nnilqr.control_config.ControllerConfig.ros_parameters`: ``mpc.horizon``,
    ``weights.heading``, ``formulation``, ...), with its value in ``config`` as the default;
    tuples as lists, and None for an optional knob that is unset (``weights.control_rate``)."""
    names = {"formulation": None}
    for prefix, obj in (("mpc", config.mpc), ("weights", config.weights)):
        names.update({f"{prefix}.{f.name}": None for f in dataclasses.fields(obj)})
    names.update(config.ros_parameters())
    return names


def _coerce(value: Any, default: Any) -> Any:
    """A ROS parameter's value in the type of the knob's default: an integral float for an
    integer knob (YAML ``30.0``), an int for a float knob, a list for a tuple."""
    if isinstance(default, bool) or isinstance(value, bool):
        return value
    if isinstance(default, int) and isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(default, float) and isinstance(value, int):
        return float(value)
    if isinstance(value, list | tuple) and not value:
        return None  # an empty list: the optional knob unset
    if isinstance(value, list | tuple):
        return tuple(float(v) if isinstance(v, int) else v for v in value)
    return value


def controller_config(
    vehicle: str | VehicleDef,
    mpc_config: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    parameters: Mapping[str, Any] | None = None,
) -> ControllerConfig:
    """The control node's settings: the vehicle's defaults, then the file ``mpc_config``
    (``mpc.toml``, :mod:`nnilqr.control_config`), then ``overrides`` (the node's command-line
    options, flat names), then ``parameters`` (the ROS 2 parameters' values, from ``-p`` or a
    ``--params-file``; None: not set).

    Raises:
        FileNotFoundError: ``mpc_config`` does not exist.
        ValueError: an unknown name or a bad value, naming the file or parameter and the key.
    """
    vdef = vehicle_def(vehicle)
    merged = {k: v for k, v in (overrides or {}).items() if v is not None}
    base = parameter_defaults(control_config.effective(vdef, mpc_config, merged))
    for name, value in (parameters or {}).items():
        if value is None:
            continue
        if name not in base:
            raise ValueError(
                f"ROS parameter {name!r}: not a controller setting; known: {', '.join(base)}"
            )
        merged[name] = _coerce(value, base[name])
    try:
        return control_config.effective(vdef, mpc_config, merged)
    except ValueError as err:
        raise ValueError(f"{err} (with the ROS parameters {sorted(parameters or {})})") from None


# -- a reference from a nav_msgs/Path --------------------------------------------------------
def path_speeds(
    x: ArrayLike, y: ArrayLike, t: ArrayLike | None = None, speed: float | None = None
) -> NDArray[np.float64]:
    """Reference speeds ``[M]`` (m/s) for path poses ``x, y [M]`` (m).

    ``speed`` (m/s, >= 0) gives every pose that speed. Without it the poses' times ``t [M]``
    (s, strictly increasing: a trajectory, as the poses' header stamps of a ``nav_msgs/Path``
    from a planner that times its plan) give each pose the mean speed of the segments next to
    it (distance over time).

    Raises:
        ValueError: no ``speed`` and no usable times (missing, not finite, or not strictly
            increasing: a geometric path, whose poses carry no time), or a negative ``speed``.
    """
    xa, ya = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
    if xa.shape != ya.shape:
        raise ValueError(f"path: {xa.size} x but {ya.size} y")
    if speed is not None:
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"reference speed must be finite and >= 0 m/s, got {speed}")
        return np.full(xa.shape, float(speed))
    if t is None:
        raise ValueError("path poses without times: give a reference speed")
    ta = np.asarray(t, float).ravel()
    if ta.shape != xa.shape:
        raise ValueError(f"path: {xa.size} poses but {ta.size} times")
    dt = np.diff(ta)
    if xa.size < 2 or not (np.all(np.isfinite(ta)) and np.all(dt > 0)):
        raise ValueError(
            "path poses carry no strictly increasing times (a geometric path): give a "
            "reference speed"
        )
    seg = np.hypot(np.diff(xa), np.diff(ya)) / dt  # [M - 1]
    v = np.empty(xa.shape)
    v[0], v[-1] = seg[0], seg[-1]
    v[1:-1] = 0.5 * (seg[:-1] + seg[1:])
    return v


def reference_from_path(
    x: ArrayLike, y: ArrayLike, t: ArrayLike | None = None, speed: float | None = None
) -> Reference:
    """A :class:`~nnilqr.reference.Reference` through path poses ``x, y [M]`` (m, the
    reference's local frame), with speeds from :func:`path_speeds`. Consecutive repeated
    points (a planner's duplicates) are dropped before the fit.

    Raises:
        ValueError: as :func:`path_speeds`, or a path the reference cannot be fitted to (too
            few distinct points, zero length, non-finite values).
    """
    xa, ya = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
    return _fit_path(xa, ya, path_speeds(xa, ya, t, speed))


def _fit_path(x: NDArray, y: NDArray, v: NDArray) -> Reference:
    keep = np.ones(x.shape, bool)
    keep[1:] = np.hypot(np.diff(x), np.diff(y)) > 1e-6
    return Reference.from_xy(x[keep], y[keep], v[keep])


class PathMPC:
    """An MPC whose reference arrives while it runs (a ``nav_msgs/Path`` topic), as a
    :class:`~nnilqr.mpc.Controller`.

    Until the first reference has arrived every step returns the safe-stop command (eased from
    the previous one) with status :data:`NO_REFERENCE` (a safe stop, not latched). A new
    reference is handed over with :meth:`set_reference` (a ready
    :class:`~nnilqr.reference.Reference`) or :meth:`set_path` (poses, fitted later); either only
    records it, so the subscriber's thread never waits for a fit or a solve. The next
    :meth:`step` (the solver's thread) fits it, builds an MPC on it with ``make`` and steps
    that; the previous MPC's plan, regularization and latched stop carry over (a new reference
    does not clear a safe stop, and warm-starts the solve). A reference that cannot be fitted
    is rejected (:attr:`error`) and the previous one kept. A path equal to the current one is
    ignored (a planner that republishes its plan costs nothing).

    Args:
        make: ``make(reference) -> MPC`` (:func:`mpc_factory`).
        spec: the vehicle.
        reference: a first reference, or None to wait for one.
    """

    def __init__(
        self,
        make: Callable[[Reference], MPC],
        spec: VehicleSpec,
        reference: Reference | None = None,
    ) -> None:
        self.make = make
        self.spec = spec
        self.name = "nnilqr"
        self._lock = threading.Lock()
        self._pending: Callable[[], Reference] | None = None
        self._key: tuple[bytes, ...] | None = None
        self.mpc: MPC | None = None if reference is None else make(reference)
        self.references = 0 if reference is None else 1
        self.error: str | None = None
        self.rejected = 0
        self.u_last = np.clip(
            np.asarray(spec.safe_command, float), spec.lower_array, spec.upper_array
        )

    @property
    def reference(self) -> Reference | None:
        """The reference tracked now (None before the first)."""
        return None if self.mpc is None else self.mpc.reference

    @property
    def plan(self) -> NDArray[np.float64] | None:
        """The current MPC's shifted plan ``[N, m]`` (``MPC.plan``); None without an MPC."""
        return None if self.mpc is None else self.mpc.plan

    def set_reference(self, reference: Reference) -> None:
        """Track ``reference`` from the next step on."""
        with self._lock:
            self._key = None
            self._pending = lambda: reference

    def set_path(
        self, x: ArrayLike, y: ArrayLike, t: ArrayLike | None = None, speed: float | None = None
    ) -> bool:
        """Track the path through ``x, y [M]`` (m) from the next step on, speeds from the
        poses' times ``t [M]`` (s) or ``speed`` (m/s, :func:`path_speeds`); the fit runs in the
        next step. Returns False (and records nothing) when the path is the one tracked or
        pending already (times compared relative to the first pose's).

        Raises:
            ValueError: the path has no speeds (:func:`path_speeds`); nothing is recorded.
        """
        xa, ya = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        ta = None if t is None else np.asarray(t, float).ravel()
        v = path_speeds(xa, ya, ta, speed)
        rel = b"" if ta is None or ta.size == 0 else (ta - ta[0]).tobytes()
        key = (xa.tobytes(), ya.tobytes(), rel, repr(speed).encode())
        with self._lock:
            if key == self._key:
                return False
            self._key = key
            self._pending = lambda: _fit_path(xa, ya, v)
        return True

    def _adopt(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        try:
            new = self.make(pending())
        except ValueError as err:
            self.error = str(err)
            self.rejected += 1
            return
        old = self.mpc
        if old is not None:  # warm start, regularization and a latched stop carry over
            new.plan = old.plan.copy()
            new.mu = old.mu
            new.started = old.started
            new.u_last = old.u_last.copy()
            new.stopping = old.stopping
            new.failures = old.failures
            new.startup = old.startup
        self.mpc = new
        self.references += 1
        self.error = None

    def reset(self) -> None:
        """Reset the current MPC (the reference stays); a pending one is kept."""
        if self.mpc is not None:
            self.mpc.reset()
        self.u_last = np.clip(
            np.asarray(self.spec.safe_command, float), self.spec.lower_array, self.spec.upper_array
        )

    def step(self, obs: Observation) -> tuple[NDArray[np.float64], StepRecord]:
        """Adopt a pending reference, then the MPC's step; the safe command before any."""
        self._adopt()
        if self.mpc is not None:
            u, rec = self.mpc.step(obs)
            self.u_last = u
            return u, rec
        u = safe_stop_command(self.u_last, self.spec)
        u, _ = sanitize_command(u, self.spec)
        self.u_last = u
        return u, StepRecord(
            status=NO_REFERENCE,
            iterations=0,
            cost=math.nan,
            solve_ms=0.0,
            fallback=False,
            safe_stop=True,
            s=math.nan,
            cross_track=math.nan,
            heading_error=math.nan,
            v_ref=math.nan,
        )


@dataclass(frozen=True)
class LoopConfig:
    """Watchdog and estimator settings of the live control loop.

    Attributes:
        odom_timeout: s, odometry older than this stops the vehicle (latched). Default 0.3:
            six periods at 20 Hz. On the loaded 2-core test machine the odometry's age at a
            tick reached 0.15-0.19 s while tracking, and ticks came up to 0.17 s apart, so
            0.3 s leaves a margin on both sides: no false stop, and the stop (the timeout
            plus at most one, possibly late, tick) begins within 0.5 s of the last odometry.
            Must lie in (0, 0.5] (the requirement: odometry older than 0.5 s must stop the vehicle).
        plan_timeout: s, a plan whose state is older than this (the solver has produced
            nothing newer: stuck, or starved of CPU) is not advanced further: safe-stop
            commands until a fresh plan arrives (not latched). Default 0.5 s, a third of a
            1.5 s horizon. Must be positive.
        estimator: ``"odom"`` (pose of the odometry message) or ``"fix"`` (Kalman filter of
            odometry and GNSS fixes, module docstring).
        origin: ``(lat, lon)`` deg of the local frame of the reference, for GNSS fixes.
        filter: noise figures of the pose filter (``estimator="fix"``).
        fix_timeout: s, with ``estimator="fix"`` a filter that has had no fix for this long is
            treated like stale odometry (dead reckoning drifts).
        fix_covariance: fuse each fix with the horizontal standard deviation its receiver
            reports (``NavSatFix.position_covariance``, :func:`fix_sigma`), when it reports
            one; False, or a fix without one: ``filter.sigma_gps``. Default True: an RTK
            receiver's fixes are then trusted as such (a filter left at a VN-300's 0.25 m
            leans on dead reckoning, which drifts at a car's speeds; on a slow vehicle with
            good odometry the longer averaging can be better: ``README``, Stress).
    """

    odom_timeout: float = 0.3
    plan_timeout: float = 0.5
    estimator: str = "odom"
    origin: tuple[float, float] = DEFAULT_ORIGIN
    filter: FilterConfig = field(default_factory=FilterConfig)
    fix_timeout: float = 2.0
    fix_covariance: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.odom_timeout) and 0 < self.odom_timeout <= 0.5):
            raise ValueError(
                f"LoopConfig.odom_timeout must lie in (0, 0.5] s, got {self.odom_timeout}"
            )
        if not (math.isfinite(self.plan_timeout) and self.plan_timeout > 0):
            raise ValueError(f"LoopConfig.plan_timeout must be positive, got {self.plan_timeout}")
        if self.estimator not in ("odom", "fix"):
            raise ValueError(
                f"LoopConfig.estimator must be 'odom' or 'fix', got {self.estimator!r}"
            )
        if not (math.isfinite(self.fix_timeout) and self.fix_timeout > 0):
            raise ValueError(f"LoopConfig.fix_timeout must be positive, got {self.fix_timeout}")
        LocalFrame(float(self.origin[0]), float(self.origin[1]))  # validates the origin


@dataclass(frozen=True)
class Plan:
    """What one solve produced: a time-indexed command sequence.

    Attributes:
        t: s (on the loop's clock), the time of the state the plan was solved from: the
            odometry's stamp (``estimator="odom"``) or the time the filter was propagated to.
        commands: ``[K, m]``, ``commands[k]`` is meant for the period ``[t + k dt, t + (k+1)
            dt)``: row 0 is the solve's first command, rows 1.. the controller's shifted plan
            (``MPC.plan``; a controller without one gives ``K = 1``, its command held).
        status: the controller's status name.
        safe_stop: the controller asked for a safe stop (its own, e.g. the MPC's latched one).
        fallback: the controller's command came from its previous plan (a failed solve).
        cross_track: m, of the pose it was solved from.
        iterations: solver iterations.
        solve_ms: wall time of the solve (estimator and controller step), ms.
        seq: number of the solve since the last reset (1, 2, ...).
        ood: the controller's OOD score of the state it solved from (NaN when it has none).
        spread: the controller's ensemble spread of the solve (``StepRecord.spread``; NaN
            without an ensemble or when the step did not solve).
        yaw_gain: the yaw gain the solve planned with (``StepRecord.yaw_gain``; NaN unless
            ``MPCConfig.yaw_gain``, and when the step did not solve).
    """

    t: float
    commands: NDArray[np.float64]
    status: str
    safe_stop: bool
    fallback: bool
    cross_track: float
    iterations: int
    solve_ms: float
    seq: int
    ood: float = math.nan
    spread: float = math.nan
    yaw_gain: float = math.nan


@dataclass(frozen=True)
class TickReport:
    """What one tick did (published on the diagnostics topic).

    Attributes:
        status: the MPC's status name (of the plan the command came from), or
            :data:`NO_ODOMETRY` / :data:`STALE_ODOMETRY` / :data:`NO_FIX` / :data:`NO_PLAN` /
            :data:`STALE_PLAN`.
        safe_stop: the command is a safe-stop command.
        latched: the stop stays on until :meth:`ControlLoop.reset`.
        solve_ms: wall time of the latest solve (estimator and MPC), ms (NaN before the first).
        cross_track: signed cross-track error of the pose of the latest plan, m (NaN when
            unknown).
        odom_age: s since the last odometry's stamp (inf before the first).
        deadline_misses: ``solve_overruns + late_ticks`` so far.
        ticks: ticks so far.
        fallback: the plan's command came from the controller's previous plan (failed solve).
        iterations: solver iterations of the latest plan.
        tick_ms: wall time of this tick's own work, ms.
        plan_age: s since the state of the plan the command came from (NaN without a plan).
        advanced: periods the plan was advanced for this command (0: its first command).
        solves: solves so far.
        solve_overruns: solves that took longer than a control period.
        late_ticks: ticks that came more than half a period late (more than 1.5 periods after
            the previous tick), or whose own work took longer than a period.
        ood: OOD score of the latest plan's state against the model's training coverage
            (NaN without one or before the first plan).
        spread: the ensemble's predictive spread of the latest plan (``StepRecord.spread``,
            whitened output units; NaN without an ensemble, before the first plan, or when
            that solve failed).
        yaw_gain: the latest plan's yaw gain (``StepRecord.yaw_gain``; NaN unless
            ``MPCConfig.yaw_gain``, before the first plan, and when that solve failed).
    """

    status: str
    safe_stop: bool
    latched: bool
    solve_ms: float
    cross_track: float
    odom_age: float
    deadline_misses: int
    ticks: int
    fallback: bool = False
    iterations: int = 0
    tick_ms: float = 0.0
    plan_age: float = math.nan
    advanced: int = 0
    solves: int = 0
    solve_overruns: int = 0
    late_ticks: int = 0
    ood: float = math.nan
    spread: float = math.nan
    yaw_gain: float = math.nan


@dataclass(frozen=True)
class _Odom:
    t: float
    pose: NDArray[np.float64]
    v: float
    w: float
    vy: float = math.nan


class ControlLoop:
    """The live control loop around a :class:`~nnilqr.mpc.Controller` (module docstring).

    Two entry points run in two threads of the node: :meth:`solve` (the solver worker, see
    :class:`SolverThread`) and :meth:`tick` (the timer). They share only immutable snapshots
    (the latest odometry, the latest :class:`Plan`) swapped by single assignments, so a tick
    never waits for a solve. :meth:`reset` and :meth:`solve` exclude each other (a lock).

    Args:
        controller: the MPC (or any :class:`~nnilqr.mpc.Controller`).
        config: watchdog and estimator settings.
        clock: time source in s (default ``time.monotonic``) of the default ``now`` of
            :meth:`tick` and :meth:`solve`; the times given to ``on_*`` must be on the same
            clock (the node uses its ROS clock and the messages' header stamps).
    """

    def __init__(
        self,
        controller: Controller,
        config: LoopConfig = LoopConfig(),
        clock: Any = time.monotonic,
    ) -> None:
        self.controller = controller
        self.spec: VehicleSpec = controller.spec
        self.config = config
        self.clock = clock
        odometry, steering = state_sources(self.spec)  # a state without a topic: ValueError
        self._steered = "steer" in steering
        self._sources = tuple(  # per model state: ("odom", attribute) or ("steer", index)
            ("odom", n) if n in odometry else ("steer", 1 if n == "steer_rate" else 0)
            for n in self.spec.state_names
        )
        self._frame = LocalFrame(float(config.origin[0]), float(config.origin[1]))
        self._lock = threading.Lock()
        self._new_odom = threading.Event()
        self.reset()

    def reset(self) -> None:
        """Forget odometry, fixes, the filter, plans, counters and a latched stop; reset the
        controller. Waits for a solve in progress to finish."""
        with self._lock:
            self.controller.reset()
            self._odom: _Odom | None = None
            self._new_odom.clear()
            self._steer: tuple[float, float] | None = None  # (angle rad, rate rad/s)
            self._fix: tuple[float, float, float, float | None] | None = None  # (t, x, y, sigma)
            self._fix_used = -math.inf
            self._filter = PoseFilter(self.config.filter)
            self._t_predict: float | None = None
            self._plan: Plan | None = None
            self.latched = False
            self.solves = 0
            self.solve_overruns = 0
            self.late_ticks = 0
            self.ticks = 0
            self._t_tick: float | None = None
            self.u_last = np.clip(
                np.asarray(self.spec.safe_command, float),
                self.spec.lower_array,
                self.spec.upper_array,
            )

    @property
    def deadline_misses(self) -> int:
        """Solves longer than a period plus late ticks, since the last reset."""
        return self.solve_overruns + self.late_ticks

    @property
    def plan(self) -> Plan | None:
        """The latest :class:`Plan` (None before the first solve after a reset)."""
        return self._plan

    # -- inputs ---------------------------------------------------------------------------
    def on_odometry(
        self,
        t: float,
        x: float,
        y: float,
        heading: float,
        v: float,
        w: float,
        vy: float = math.nan,
    ) -> None:
        """Odometry arrived at time ``t`` (on ``clock``): pose (m, rad), speed m/s, yaw rate
        rad/s and lateral speed m/s (``twist.linear.y``; a model with a ``vy`` state needs it).
        Wakes the solver (:meth:`wait_for_odometry`)."""
        pose = np.array([x, y, heading], dtype=np.float64)
        self._odom = _Odom(float(t), pose, float(v), float(w), float(vy))
        self._new_odom.set()

    def on_steering(self, angle: float | None = None, rate: float | None = None) -> None:
        """GEM steering report: road-wheel angle (rad) and/or its rate (rad/s)."""
        a0, r0 = self._steer if self._steer is not None else (math.nan, math.nan)
        self._steer = (a0 if angle is None else float(angle), r0 if rate is None else float(rate))

    def on_fix(self, t: float, lat: float, lon: float, sigma: float | None = None) -> None:
        """A GNSS fix (deg) arrived at time ``t``; converted to the reference's local frame.
        ``sigma``: its horizontal standard deviation (m per axis) as the receiver reports it
        (:func:`fix_sigma`), or None."""
        if not (math.isfinite(lat) and math.isfinite(lon)):
            return
        x, y = self._frame.to_local(np.array([lat]), np.array([lon]))
        own = sigma if self.config.fix_covariance else None
        self._fix = (float(t), float(x[0]), float(y[0]), own)

    def wait_for_odometry(self, timeout: float) -> bool:
        """Block up to ``timeout`` s for odometry newer than the last call's; True if some
        arrived (and consume the notification)."""
        if self._new_odom.wait(timeout):
            self._new_odom.clear()
            return True
        return False

    # -- the solver -----------------------------------------------------------------------
    def _pose(self, now: float, odom: _Odom) -> tuple[NDArray[np.float64], float] | None:
        """``(pose [3], t)``: the estimated pose and the time it refers to; None without a
        (recent) fix."""
        if self.config.estimator == "odom":
            return odom.pose, odom.t
        f = self._filter
        fix = self._fix  # read once: the subscriptions run in another thread
        if not f.initialised:
            if fix is None or not math.isfinite(odom.pose[2]):
                return None
            f.reset(fix[1], fix[2], float(odom.pose[2]))
            self._fix_used = fix[0]
            self._t_predict = now
            return f.z.copy(), now
        dt = max(now - (self._t_predict if self._t_predict is not None else now), 0.0)
        self._t_predict = now
        f.predict(odom.v, odom.w, dt)
        if fix is not None and fix[0] > self._fix_used:
            f.update_gps(fix[1], fix[2], fix[3])
            self._fix_used = fix[0]
        f.update_heading(float(odom.pose[2]))
        if now - self._fix_used > self.config.fix_timeout:
            return None
        return f.z.copy(), now

    def solve(self, now: float | None = None) -> Plan | None:
        """Run the estimator and the controller on the latest odometry at time ``now``
        (default ``clock()``) and publish the result as the latest :class:`Plan` (returned).

        Returns None, and runs nothing, without odometry, with stale odometry, after a
        latched stop, or with ``estimator="fix"`` and no recent fix: :meth:`tick` stops then.
        """
        with self._lock:
            t0 = time.perf_counter()
            now = self.clock() if now is None else float(now)
            odom = self._odom  # read once: the subscriptions run in another thread
            if odom is None or self.latched or now - odom.t > self.config.odom_timeout:
                return None
            est = self._pose(now, odom)
            if est is None:
                return None
            pose, t_state = est
            # the filter's lateral lever (estimate.py); a localization stack's pose: unknown, 0
            lever = self._filter.lever if self.config.estimator == "fix" else 0.0
            steer = self._steer if self._steer is not None else (math.nan, math.nan)
            state = np.array(
                [getattr(odom, k) if src == "odom" else steer[k] for src, k in self._sources]
            )
            obs = Observation(
                t=t_state,
                pose=pose,
                model_state=state,
                steer=steer[0] if self._steered else None,
                lever=lever,
            )
            u, rec = self.controller.step(obs)
            rows = [np.asarray(u, dtype=np.float64).reshape(1, -1)]
            shifted = getattr(self.controller, "plan", None)  # MPC.plan: the shifted plan
            if shifted is not None:
                shifted = np.asarray(shifted, dtype=np.float64)
                if shifted.ndim == 2 and shifted.shape[1] == rows[0].shape[1]:
                    rows.append(shifted)
            ms = (time.perf_counter() - t0) * 1e3
            if ms > self.spec.dt * 1e3:
                self.solve_overruns += 1
            self.solves += 1
            plan = Plan(
                t=t_state,
                commands=np.concatenate(rows, axis=0),
                status=str(rec.status),
                safe_stop=bool(rec.safe_stop),
                fallback=bool(rec.fallback),
                cross_track=float(rec.cross_track),
                iterations=int(rec.iterations),
                solve_ms=ms,
                seq=self.solves,
                ood=float(getattr(rec, "ood", math.nan)),
                spread=float(getattr(rec, "spread", math.nan)),
                yaw_gain=float(getattr(rec, "yaw_gain", math.nan)),
            )
            self._plan = plan
            return plan

    # -- the tick -------------------------------------------------------------------------
    def _stop(
        self, status: str, latch: bool, t0: float, odom_age: float, plan: Plan | None
    ) -> tuple[NDArray, TickReport]:
        self.latched = self.latched or latch
        u = safe_stop_command(self.u_last, self.spec)
        return self._finish(u, t0, status, True, odom_age, plan, math.nan, 0)

    def _finish(
        self,
        u: ArrayLike,
        t0: float,
        status: str,
        stop: bool,
        odom_age: float,
        plan: Plan | None,
        plan_age: float,
        advanced: int,
    ) -> tuple[NDArray, TickReport]:
        u_safe, _ = sanitize_command(u, self.spec)  # the last guard: finite and within bounds
        self.u_last = u_safe
        ms = (time.perf_counter() - t0) * 1e3
        if ms > self.spec.dt * 1e3:
            self.late_ticks += 1
        return u_safe, TickReport(
            status=status,
            safe_stop=stop,
            latched=self.latched,
            solve_ms=math.nan if plan is None else plan.solve_ms,
            cross_track=math.nan if plan is None else plan.cross_track,
            odom_age=odom_age,
            deadline_misses=self.deadline_misses,
            ticks=self.ticks,
            fallback=False if plan is None else plan.fallback,
            iterations=0 if plan is None else plan.iterations,
            tick_ms=ms,
            plan_age=plan_age,
            advanced=advanced,
            solves=self.solves,
            solve_overruns=self.solve_overruns,
            late_ticks=self.late_ticks,
            ood=math.nan if plan is None else plan.ood,
            spread=math.nan if plan is None else plan.spread,
            yaw_gain=math.nan if plan is None else plan.yaw_gain,
        )

    def tick(self, now: float | None = None) -> tuple[NDArray[np.float64], TickReport]:
        """One control period at time ``now`` (default ``clock()``): ``(u [m], report)``.

        Cheap and never waits for a solve: the watchdog, then the latest plan's command for
        ``now`` (module docstring). A safe stop moves the previous command one rate-limited
        step toward the safe command.
        """
        t0 = time.perf_counter()
        now = self.clock() if now is None else float(now)
        self.ticks += 1
        if self._t_tick is not None and now - self._t_tick > 1.5 * self.spec.dt:
            self.late_ticks += 1
        self._t_tick = now
        odom = self._odom  # read once: the subscriptions run in another thread
        plan = self._plan  # read once: the solver runs in another thread
        if odom is None:
            return self._stop(NO_ODOMETRY, False, t0, math.inf, plan)
        age = now - odom.t
        if self.latched or age > self.config.odom_timeout:
            return self._stop(STALE_ODOMETRY, True, t0, age, plan)
        if self.config.estimator == "fix":
            fix = self._fix
            if fix is None or now - fix[0] > self.config.fix_timeout:
                return self._stop(NO_FIX, False, t0, age, plan)
        if plan is None:
            return self._stop(NO_PLAN, False, t0, age, plan)
        plan_age = now - plan.t
        if plan_age > self.config.plan_timeout:
            return self._stop(STALE_PLAN, False, t0, age, plan)
        k = max(math.floor(plan_age / self.spec.dt + 1e-9), 0)
        k = min(k, len(plan.commands) - 1)
        if plan.safe_stop:  # the controller's own stop: eased here, one step per tick
            u = safe_stop_command(self.u_last, self.spec)
            return self._finish(u, t0, plan.status, True, age, plan, plan_age, k)
        return self._finish(plan.commands[k], t0, plan.status, False, age, plan, plan_age, k)


class SolverThread:
    """The solver worker: a daemon thread that runs :meth:`ControlLoop.solve` each time fresh
    odometry arrives (at most once per odometry message; when a solve takes longer than the
    odometry period it picks up the latest message, skipping the ones in between).

    Args:
        loop: the control loop.
        idle_timeout: s to wait for odometry before looking again whether to stop.
    """

    def __init__(self, loop: ControlLoop, idle_timeout: float = 0.1) -> None:
        if not (math.isfinite(idle_timeout) and idle_timeout > 0):
            raise ValueError(f"SolverThread: idle_timeout must be positive, got {idle_timeout}")
        self.loop = loop
        self.idle_timeout = float(idle_timeout)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="nnilqr-solver", daemon=True)

    def start(self) -> SolverThread:
        """Start the thread; returns self."""
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to end and wait up to ``timeout`` s for the solve in progress."""
        self._stop.set()
        self.loop._new_odom.set()  # wake it
        if self._thread.is_alive():
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        """True while the thread runs."""
        return self._thread.is_alive()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.loop.wait_for_odometry(self.idle_timeout) and not self._stop.is_set():
                    self.loop.solve()
        except BaseException as e:  # reported by the node; the tick's plan watchdog stops
            self.error = e
            raise


def warm_up(loop: ControlLoop, reference: Reference, steps: int = 2) -> float:
    """Compile the controller before going live: step it on the reference's start at rest,
    then reset the loop. Returns the wall time it took, s."""
    t0 = time.perf_counter()
    r = reference.sample(0.0)
    spec = loop.spec
    for k in range(steps):
        xm = np.zeros(len(spec.state_names))
        steer = 0.0 if loop._steered else None
        loop.controller.step(
            Observation(
                t=k * spec.dt,
                pose=np.array([float(r.x), float(r.y), float(r.heading)]),
                model_state=xm,
                steer=steer,
            )
        )
    loop.reset()
    return time.perf_counter() - t0
