"""One vehicle, one definition: everything the rest of nnilqr needs to know about a vehicle.

A :class:`VehicleDef` is data plus a few factories. The command line, the experiments, the
track library, the baselines, the ROS 2 nodes and the gymnasium environments read a vehicle only
through it, so nothing outside ``vehicles/`` branches on a vehicle's name. The two built-in
vehicles (``gem.py``, ``warthog.py``) define theirs in Python because their plants are special
(commonroad's drift model with a drivetrain; a MuJoCo skid-steer); a user's vehicle is a TOML
file that names a kinematics family and its parameters (``vehicles/files.py``).

What the fields mean to the rest of the package:

- ``spec``: names, units, bounds, control period, safe command and rate limits
  (:class:`~nnilqr.vehicles.base.VehicleSpec`); the learned model maps ``spec.state_names x
  spec.control_names`` to the next state.
- ``kinematics``: how the learned model's states move the vehicle in the plane
  (:data:`KINEMATICS`), the error-state dynamics of the tracking problem build on it.
- ``command_interface``: what the actuators take (:data:`COMMAND_INTERFACES`): the baselines
  and the ROS 2 nodes pick their control law and message types from it.
- ``problem``: ``problem(model_step, horizon_points, formulation, weights) -> TrackingProblem``
  with the vehicle's geometry and bounds; :meth:`VehicleDef.tracking_problem` puts a learned
  model into it, :meth:`VehicleDef.nominal_problem` the vehicle's physics model.
- ``make_plant(file, terrain) -> (plant, params)``: the simulated vehicle (ground truth of every
  closed loop), its parameters from a TOML file or the defaults.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from nnilqr.vehicles.base import Plant, VehicleSpec, learned_model_step
from nnilqr.vehicles.calibration import Calibrate
from nnilqr.vehicles.tracking import FORMULATIONS, ModelStep, TrackingProblem, TrackingWeights

#: kinematics families: how the learned states move the vehicle
KINEMATICS: tuple[str, ...] = ("unicycle", "kinematic-bicycle", "dynamic-single-track")

#: actuator interfaces: "twist" (linear + angular velocity, a skid-steer robot or any vehicle
#: behind a velocity controller), "pedals-steer-rate" (throttle, brake, steering-rate command,
#: the GEM's drive-by-wire), "pedals-steer" (throttle, brake, steering-angle command)
COMMAND_INTERFACES: tuple[str, ...] = ("twist", "pedals-steer-rate", "pedals-steer")

ProblemBuilder = Callable[[ModelStep, int, str, TrackingWeights | None], TrackingProblem]
"""``problem(model_step, horizon_points, formulation, weights) -> TrackingProblem``."""

PlantFactory = Callable[[Path | None, str | None], tuple[Plant, dict[str, Any]]]
"""``make_plant(file, terrain) -> (plant, params as a JSON-ready dict)``."""

Joystick = Callable[[Any, Any], Any]
"""``joystick(stick [2] in [-1, 1], plant state [p]) -> command [m]``."""


#: m/s^2, the friction-limited default lateral acceleration of a reference: 0.4 g, about half
#: of a road tyre's grip on dry asphalt (mu ~ 0.8), a margin that leaves the controller room to
#: correct (an estimate; a vehicle file's ``max_lateral_accel`` overrides it)
DEFAULT_LATERAL_ACCEL: float = 0.4 * 9.80665


def _frozen(mapping: Mapping[str, Any]) -> Mapping[str, Any]:
    return MappingProxyType(dict(mapping))


@dataclass(frozen=True)
class VehicleDef:
    """A vehicle as the rest of nnilqr sees it (module docstring).

    Attributes:
        spec: names, units, bounds, control period, safe command, stop rates.
        kinematics: one of :data:`KINEMATICS`.
        command_interface: one of :data:`COMMAND_INTERFACES`.
        description: one line for listings.
        problem: the tracking-problem builder (:data:`ProblemBuilder`).
        nominal_model: ``nominal_model() -> model_step``: the physics model of the learned state
            that the ``ilqr-nominal`` controller uses (no learning).
        make_plant: the plant factory (:data:`PlantFactory`).
        joystick: ``joystick(plant) -> joystick_fn`` (:data:`Joystick`), bound to the plant's own
            parameters, for simulated driving (``nnilqr collect``).
        log_channels: channels of a simulated log: log channel <- plant state name.
        default_horizon: MPC horizon, steps (about 2 s).
        default_weights: cost weights of the tracking problem.
        top_speed: m/s; a plant faster than twice this has diverged.
        geometry: named lengths and limits (m, rad) for the baselines and estimators:
            ``wheelbase``, ``max_steer``, ``cog_to_rear`` where they apply.
        terrains: grounds the plant knows (empty: none; the first is the default).
        calibration: fits the plant to a real log (``calibration.Calibrate``: a
            ``CalibrationJob`` in, a ``CalibrationResult`` out), or None.
        calibration_channels: log channels the calibration reads.
        driver: overrides of ``tracks.DriverConfig`` for the simulated human who records
            references on this vehicle.
        real_log: glob, relative to the real-data folder, of the vehicle's real driving log
            (the ``ilqr-real`` controller trains on it), or None.
        log_format: layout of the vehicle's logs (``logs.FORMATS`` name or ``"auto"``).
        log_mapping: channel -> column of a generic CSV/Parquet log.
        log_time: the time column of a generic log, ``"column[:unit]"``, or None.
        log_row_dt: s, the row spacing of a generic log without a time column, or None.
        log_scale: channel -> factor from the unit a generic log gives the channel in to its
            SI unit (a vehicle file's ``deg/s`` command: pi / 180), for the channels not in SI.
        source: ``"built-in"`` or the file the definition was read from.
        lateral_accel_limit: m/s^2, the largest lateral acceleration a reference may ask for,
            or None: :data:`DEFAULT_LATERAL_ACCEL` (see :attr:`max_lateral_accel`).
        yaw_rate_limit: rad/s, the largest yaw rate a reference may ask for, or None: derived
            from the spec (see :attr:`max_yaw_rate`).
    """

    spec: VehicleSpec
    kinematics: str
    command_interface: str
    description: str
    problem: ProblemBuilder
    nominal_model: Callable[[], ModelStep]
    make_plant: PlantFactory
    joystick: Callable[[Plant], Joystick]
    log_channels: Mapping[str, str]
    default_horizon: int
    default_weights: TrackingWeights
    top_speed: float
    geometry: Mapping[str, float] = field(default_factory=dict)
    terrains: tuple[str, ...] = ()
    calibration: Calibrate | None = None
    calibration_channels: tuple[str, ...] = ()
    driver: Mapping[str, Any] = field(default_factory=dict)
    real_log: str | None = None
    log_format: str = "auto"
    log_mapping: Mapping[str, str] = field(default_factory=dict)
    log_time: str | None = None
    log_row_dt: float | None = None
    log_scale: Mapping[str, float] = field(default_factory=dict)
    source: str = "built-in"
    lateral_accel_limit: float | None = None
    yaw_rate_limit: float | None = None

    def __post_init__(self) -> None:
        where = f"vehicle {self.spec.name!r} ({self.source})"
        for name in ("lateral_accel_limit", "yaw_rate_limit"):
            val = getattr(self, name)
            if val is not None and not (isinstance(val, int | float) and 0 < val < math.inf):
                raise ValueError(f"{where}: {name} must be a positive number or None, got {val!r}")
        if self.kinematics not in KINEMATICS:
            raise ValueError(
                f"{where}: unknown kinematics {self.kinematics!r}; known: {', '.join(KINEMATICS)}"
            )
        if self.command_interface not in COMMAND_INTERFACES:
            raise ValueError(
                f"{where}: unknown command_interface {self.command_interface!r}; known: "
                f"{', '.join(COMMAND_INTERFACES)}"
            )
        if isinstance(self.default_horizon, bool) or not (
            isinstance(self.default_horizon, int) and self.default_horizon >= 1
        ):
            raise ValueError(f"{where}: default_horizon must be an integer >= 1")
        if not (self.top_speed > 0):
            raise ValueError(f"{where}: top_speed must be positive, got {self.top_speed}")
        for name in ("log_channels", "geometry", "driver", "log_mapping", "log_scale"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        object.__setattr__(self, "terrains", tuple(self.terrains))

    @property
    def name(self) -> str:
        """The vehicle's short name (``spec.name``)."""
        return self.spec.name

    @property
    def max_lateral_accel(self) -> float:
        """m/s^2, the lateral acceleration that caps a reference's speed in bends
        (``v <= sqrt(a / |kappa|)``): ``lateral_accel_limit``, else
        :data:`DEFAULT_LATERAL_ACCEL`."""
        if self.lateral_accel_limit is not None:
            return float(self.lateral_accel_limit)
        return DEFAULT_LATERAL_ACCEL

    @property
    def max_yaw_rate(self) -> float:
        """rad/s, the yaw rate that caps a reference's speed in bends (``v <= w / |kappa|``):
        ``yaw_rate_limit``, else, for a ``twist`` vehicle, the bound of its yaw-rate command
        (the second control); else inf (a car's yaw rate in a bend is ``v |kappa|``, bounded
        through its lateral acceleration)."""
        if self.yaw_rate_limit is not None:
            return float(self.yaw_rate_limit)
        if self.command_interface == "twist" and len(self.spec.control_names) >= 2:
            return float(max(abs(self.spec.lower[1]), abs(self.spec.upper[1])))
        return math.inf

    @property
    def dataset_spec(self) -> Any:
        """The learned model's channels and step as a :class:`nnilqr.logs.DatasetSpec`."""
        from nnilqr.logs import DatasetSpec

        return DatasetSpec(self.spec.state_names, self.spec.control_names, self.spec.dt)

    def check_terrain(self, terrain: str | None) -> str | None:
        """``terrain`` if the plant knows it (None: the default); ValueError otherwise."""
        if terrain is None:
            return self.terrains[0] if self.terrains else None
        if not self.terrains:
            if terrain in ("", "default", "asphalt"):
                return None
            raise ValueError(f"--terrain {terrain!r}: the {self.name} plant has no terrain option")
        if terrain not in self.terrains:
            raise ValueError(
                f"--terrain {terrain!r}: the {self.name} plant knows {', '.join(self.terrains)}"
            )
        return terrain

    def plant(
        self, file: str | Path | None = None, terrain: str | None = None
    ) -> tuple[Plant, dict[str, Any]]:
        """A fresh plant: the vehicle's own (default parameters, or a parameter TOML ``file``),
        or, when ``file`` is a learned model (``.npz``), that model as the plant (a digital
        twin: the model's velocity states stepped, the pose integrated with the vehicle's
        kinematics). Returns ``(plant, parameters as a JSON-ready dict)``."""
        if file is not None and Path(file).suffix == ".npz":
            from nnilqr.dynamics import load
            from nnilqr.vehicles.plants import LearnedPlant

            g = self.geometry
            try:
                plant = LearnedPlant(
                    self.spec,
                    load(file),
                    self.kinematics,
                    speed_limit=2.0 * self.top_speed,
                    wheelbase=g.get("wheelbase"),
                    max_steer=g.get("max_steer"),
                )
            except ValueError as err:
                raise ValueError(f"--plant {file}: {err}") from None
            return plant, {"model": str(file), "kinematics": self.kinematics}
        return self.make_plant(None if file is None else Path(file), terrain)

    def tracking_problem(
        self,
        model: Any,
        horizon_points: int,
        formulation: str = "frenet",
        weights: TrackingWeights | None = None,
    ) -> tuple[TrackingProblem, Any]:
        """The tracking problem on a learned :class:`~nnilqr.dynamics.MLPModel`.

        Returns:
            ``(problem, model_params)`` for :class:`nnilqr.mpc.MPC`.

        Raises:
            ValueError: the model's states or commands are not the vehicle's, or a bad
                formulation.
        """
        self._check_formulation(formulation)
        step, params = learned_model_step(model, self.spec)
        return self.problem(step, horizon_points, formulation, weights), params

    def nominal_problem(
        self,
        horizon_points: int,
        formulation: str = "frenet",
        weights: TrackingWeights | None = None,
    ) -> tuple[TrackingProblem, None]:
        """The same tracking problem on the vehicle's nominal physics model (no learning)."""
        self._check_formulation(formulation)
        return self.problem(self.nominal_model(), horizon_points, formulation, weights), None

    def _check_formulation(self, formulation: str) -> None:
        if formulation not in FORMULATIONS:
            raise ValueError(
                f"{self.name}: formulation must be one of {FORMULATIONS}, got {formulation!r}"
            )
