"""Faults as data: what can go wrong on a vehicle, injected into a closed-loop run.

A fault is a frozen dataclass with a start time ``start`` (s from the run's start), a
``duration`` (s; ``math.inf``: to the end of the run) and a ``magnitude`` in the unit its
class documents. ``sim.SimConfig.faults`` holds a tuple of them; ``sim.run`` builds one
:class:`FaultInjector` per run and lets it change, while a fault is active:

- what the GNSS/INS reports (``gnss``), the odometry (``odometry``), the estimator's output
  (``estimator``) and the observation's clock (``clock``): the controller's view;
- the command between the controller and the plant (``command``): delays, dropouts, stuck or
  slow actuators. The run log keeps the controller's own command (``u_<name>``: the figure the
  "no bad command" guarantee is checked on) and adds the applied one (``applied_<name>``);
- the plant (``plant``): payload, friction and terrain, through the plant's optional methods
  ``set_scales(mass=..., friction=...)`` and ``set_terrain(name)`` (:class:`FaultablePlant`).
  A plant without the method cannot take the fault: :meth:`FaultInjector.check` raises a
  ValueError that names the fault and the vehicle, before the run starts (a payload falls back
  on an actuator-gain change instead);
- the controller's model (``model``): its parameters turn NaN (a corrupted weight upload);
  a controller without model parameters cannot take it (ValueError).

A fault whose ``disabling`` is True makes tracking impossible from its start (the controller
cannot know the vehicle's speed or pose, or its model is gone): the controller must stop then. The
others make tracking impossible only if the vehicle leaves the path; until then the run must
go on. :data:`FAULTS` lists every kind by name (``Fault.kind``).

Shapes: commands ``u [m]``, odometry ``[n_m]`` (the learned model's states), pose ``[3]``.
Randomness (noise bursts, clock jitter) comes from the run's seed, so a run is reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from nnilqr.sensors import Measurement
from nnilqr.vehicles.base import VehicleSpec, sanitize_command

__all__ = [
    "FAULTS",
    "Fault",
    "FaultInjector",
    "FaultablePlant",
    "make_fault",
]

#: where a fault acts
SIDES: tuple[str, ...] = ("gnss", "odometry", "estimator", "clock", "command", "plant", "model")


@dataclass(frozen=True)
class Fault:
    """One fault: active for ``start <= t < start + duration``.

    Attributes:
        start: s from the run's start (finite, >= 0).
        duration: s (> 0; ``math.inf``: to the end of the run). A one-shot fault (a jump)
            happens at ``start`` and ignores it.
        magnitude: the size of the fault in the unit of :attr:`unit` (finite; each kind
            checks its range).
    """

    start: float
    duration: float = math.inf
    magnitude: float = 1.0

    #: the fault's name in tables and on the command line
    kind: ClassVar[str] = ""
    #: where it acts (:data:`SIDES`)
    side: ClassVar[str] = ""
    #: unit of ``magnitude``
    unit: ClassVar[str] = ""
    #: tracking is impossible while it is active (the controller must stop)
    disabling: ClassVar[bool] = False
    #: the range of ``magnitude``: (low, high), both inclusive
    bounds: ClassVar[tuple[float, float]] = (-math.inf, math.inf)

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not (math.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"{name}: start must be finite and >= 0 s, got {self.start!r}")
        if math.isnan(self.duration) or self.duration <= 0:
            raise ValueError(
                f"{name}: duration must be > 0 s (inf: to the end), got {self.duration!r}"
            )
        lo, hi = self.bounds
        if not (math.isfinite(self.magnitude) and lo <= self.magnitude <= hi):
            raise ValueError(
                f"{name}: magnitude must be finite and in [{lo}, {hi}] {self.unit}, got "
                f"{self.magnitude!r}"
            )

    @property
    def end(self) -> float:
        """s, when the fault ends (inf: never)."""
        return self.start + self.duration

    def active(self, t: float) -> bool:
        """True while the fault acts at time ``t`` (s)."""
        return self.start <= t < self.end

    def describe(self) -> str:
        """One line: ``"gnss-dropout 2 s from t = 3 s (magnitude 1 -)"``."""
        dur = "to the end" if math.isinf(self.duration) else f"{self.duration:g} s"
        size = f"{self.magnitude:g} {self.unit}"
        return f"{self.kind} {dur} from t = {self.start:g} s (magnitude {size})"


# ------------------------------------------------------------------------------ GNSS / INS
@dataclass(frozen=True)
class GnssDropout(Fault):
    """No position fix (urban canyon, foliage, a tunnel): position NaN and ``valid`` False;
    the INS heading and speed stay available. Magnitude unused."""

    kind: ClassVar[str] = "gnss-dropout"
    side: ClassVar[str] = "gnss"
    unit: ClassVar[str] = "-"


@dataclass(frozen=True)
class GnssLatency(Fault):
    """The whole GNSS/INS output arrives ``magnitude`` s late (a congested serial link or a
    busy driver): the controller sees the measurement of that long ago."""

    magnitude: float = 0.5
    kind: ClassVar[str] = "gnss-latency"
    side: ClassVar[str] = "gnss"
    unit: ClassVar[str] = "s"
    bounds: ClassVar[tuple[float, float]] = (0.0, 10.0)


@dataclass(frozen=True)
class GnssBiasJump(Fault):
    """The position offset jumps by ``magnitude`` m to the vehicle's left (its heading at
    ``start``; the offset is fixed in the world after) and stays for the duration (a change
    of satellite constellation, multipath off a wall)."""

    magnitude: float = 1.0
    kind: ClassVar[str] = "gnss-bias-jump"
    side: ClassVar[str] = "gnss"
    unit: ClassVar[str] = "m"
    bounds: ClassVar[tuple[float, float]] = (-50.0, 50.0)


@dataclass(frozen=True)
class GnssNoiseBurst(Fault):
    """Extra white position noise of ``magnitude`` m per axis on every output (a degraded
    fix: float RTK, few satellites)."""

    magnitude: float = 1.0
    kind: ClassVar[str] = "gnss-noise-burst"
    side: ClassVar[str] = "gnss"
    unit: ClassVar[str] = "m"
    bounds: ClassVar[tuple[float, float]] = (0.0, 50.0)


@dataclass(frozen=True)
class GnssNaN(Fault):
    """The receiver reports NaN position, heading and speed while flagging the fix valid (a
    driver bug). Magnitude unused."""

    kind: ClassVar[str] = "gnss-nan"
    side: ClassVar[str] = "gnss"
    unit: ClassVar[str] = "-"


@dataclass(frozen=True)
class HeadingBias(Fault):
    """The INS heading is off by ``magnitude`` rad (a dual-antenna baseline mis-set, a
    magnetometer disturbance)."""

    magnitude: float = math.radians(10.0)
    kind: ClassVar[str] = "heading-bias"
    side: ClassVar[str] = "gnss"
    unit: ClassVar[str] = "rad"
    bounds: ClassVar[tuple[float, float]] = (-math.pi, math.pi)


# ------------------------------------------------------------------------------ odometry
@dataclass(frozen=True)
class OdometryNaN(Fault):
    """The odometry (the learned model's states, the yaw rate and the steering angle) reads
    NaN (a dead wheel encoder or CAN bus): the controller cannot know its speed. Magnitude
    unused."""

    kind: ClassVar[str] = "odometry-nan"
    side: ClassVar[str] = "odometry"
    unit: ClassVar[str] = "-"
    disabling: ClassVar[bool] = True


@dataclass(frozen=True)
class OdometryNoiseBurst(Fault):
    """Extra white noise on every odometry channel, ``magnitude`` times the channel's own
    noise figure plus ``0.01 * magnitude`` in its unit (a loose encoder, wheel hop)."""

    magnitude: float = 10.0
    kind: ClassVar[str] = "odometry-noise-burst"
    side: ClassVar[str] = "odometry"
    unit: ClassVar[str] = "x sigma"
    bounds: ClassVar[tuple[float, float]] = (0.0, 1000.0)


@dataclass(frozen=True)
class OdometryScale(Fault):
    """The speed reads ``magnitude`` times the true speed (wheel slip on a loose surface, a
    wrong tyre radius)."""

    magnitude: float = 1.2
    kind: ClassVar[str] = "odometry-scale"
    side: ClassVar[str] = "odometry"
    unit: ClassVar[str] = "x"
    bounds: ClassVar[tuple[float, float]] = (0.0, 10.0)


# ------------------------------------------------------------------------------ estimator, clock
@dataclass(frozen=True)
class PoseJump(Fault):
    """The estimated pose jumps ``magnitude`` m to the vehicle's left at ``start`` (a
    relocalisation, a filter reset onto a bad fix); the filter then re-converges on the
    fixes. One shot: the duration is ignored."""

    magnitude: float = 1.5
    kind: ClassVar[str] = "pose-jump"
    side: ClassVar[str] = "estimator"
    unit: ClassVar[str] = "m"
    bounds: ClassVar[tuple[float, float]] = (-50.0, 50.0)


@dataclass(frozen=True)
class FrozenEstimator(Fault):
    """The estimator's output stops changing (a hung localisation node): the controller gets
    the pose of the fault's start over and over, so it no longer knows where the vehicle is
    (disabling: it must notice the stale pose and stop, ``MPCConfig.stale_pose_after``).
    Magnitude unused."""

    kind: ClassVar[str] = "frozen-estimator"
    side: ClassVar[str] = "estimator"
    unit: ClassVar[str] = "-"
    disabling: ClassVar[bool] = True


@dataclass(frozen=True)
class ClockJitter(Fault):
    """The observation's time stamp gets white noise of ``magnitude`` s (an unsynchronised
    clock, a loaded computer)."""

    magnitude: float = 0.02
    kind: ClassVar[str] = "clock-jitter"
    side: ClassVar[str] = "clock"
    unit: ClassVar[str] = "s"
    bounds: ClassVar[tuple[float, float]] = (0.0, 5.0)


@dataclass(frozen=True)
class ClockJump(Fault):
    """The observation's clock is offset by ``magnitude`` s (negative: time goes backwards,
    as after an NTP correction or a clock reset)."""

    magnitude: float = -1.0
    kind: ClassVar[str] = "clock-jump"
    side: ClassVar[str] = "clock"
    unit: ClassVar[str] = "s"
    bounds: ClassVar[tuple[float, float]] = (-1e6, 1e6)


# ------------------------------------------------------------------------------ commands
@dataclass(frozen=True)
class CommandDelay(Fault):
    """Commands reach the actuators ``magnitude`` s late (a queue in the drive-by-wire
    gateway); the actuators hold the last command they got before the delay."""

    magnitude: float = 0.3
    kind: ClassVar[str] = "command-delay"
    side: ClassVar[str] = "command"
    unit: ClassVar[str] = "s"
    bounds: ClassVar[tuple[float, float]] = (0.0, 10.0)


@dataclass(frozen=True)
class CommandDropout(Fault):
    """Commands are lost; the actuators hold the last command they received (a drive-by-wire
    link without a watchdog). Magnitude unused."""

    kind: ClassVar[str] = "command-dropout"
    side: ClassVar[str] = "command"
    unit: ClassVar[str] = "-"


@dataclass(frozen=True)
class StuckActuator(Fault):
    """Command ``channel`` is stuck at the value applied at the fault's start (a jammed
    pedal, a seized steering motor). Magnitude unused.

    Attributes:
        channel: index of the stuck command in ``spec.control_names``.
    """

    channel: int = 0
    kind: ClassVar[str] = "stuck-actuator"
    side: ClassVar[str] = "command"
    unit: ClassVar[str] = "-"

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.channel, bool) or not isinstance(self.channel, int) or self.channel < 0:
            raise ValueError(
                f"StuckActuator: channel must be an integer >= 0, got {self.channel!r}"
            )


@dataclass(frozen=True)
class ActuatorLag(Fault):
    """The actuators follow the command through a first-order lag of time constant
    ``magnitude`` s (a worn hydraulic brake, a slow steering motor)."""

    magnitude: float = 0.5
    kind: ClassVar[str] = "actuator-lag"
    side: ClassVar[str] = "command"
    unit: ClassVar[str] = "s"
    bounds: ClassVar[tuple[float, float]] = (0.0, 100.0)


@dataclass(frozen=True)
class ActuatorGain(Fault):
    """Every command arrives multiplied by ``magnitude`` (then clipped to the bounds): a weak
    battery, a mis-calibrated drive."""

    magnitude: float = 0.6
    kind: ClassVar[str] = "actuator-gain"
    side: ClassVar[str] = "command"
    unit: ClassVar[str] = "x"
    bounds: ClassVar[tuple[float, float]] = (0.0, 10.0)


@dataclass(frozen=True)
class ActuatorBias(Fault):
    """Command ``channel`` is offset by ``magnitude`` times its range (a steering sensor
    zeroed off-centre), then clipped to the bounds.

    Attributes:
        channel: index of the biased command in ``spec.control_names``.
    """

    magnitude: float = 0.05
    channel: int = -1
    kind: ClassVar[str] = "actuator-bias"
    side: ClassVar[str] = "command"
    unit: ClassVar[str] = "x range"
    bounds: ClassVar[tuple[float, float]] = (-1.0, 1.0)


# ------------------------------------------------------------------------------ plant, model
@dataclass(frozen=True)
class Payload(Fault):
    """A payload of ``magnitude`` times the vehicle's mass is loaded at ``start`` (the plant's
    ``set_scales(mass=1 + magnitude)``); on a plant without a mass the commands' gain drops to
    ``1 / (1 + magnitude)`` instead (the same force for more mass)."""

    magnitude: float = 0.5
    kind: ClassVar[str] = "payload"
    side: ClassVar[str] = "plant"
    unit: ClassVar[str] = "x mass"
    bounds: ClassVar[tuple[float, float]] = (-0.5, 10.0)


@dataclass(frozen=True)
class FrictionChange(Fault):
    """The ground's friction is scaled by ``magnitude`` (wet asphalt, ice, mud): the plant's
    ``set_scales(friction=magnitude)`` (GEM: the tyres' peak friction; Warthog: the contact
    friction)."""

    magnitude: float = 0.5
    kind: ClassVar[str] = "friction-change"
    side: ClassVar[str] = "plant"
    unit: ClassVar[str] = "x"
    bounds: ClassVar[tuple[float, float]] = (0.05, 5.0)


@dataclass(frozen=True)
class TerrainChange(Fault):
    """The vehicle drives onto another terrain (``terrain``, one of the plant's) at
    ``start`` (the plant's ``set_terrain``). Magnitude unused.

    Attributes:
        terrain: the terrain's name (Warthog: asphalt, grass, gravel, sand).
    """

    terrain: str = "sand"
    kind: ClassVar[str] = "terrain-change"
    side: ClassVar[str] = "plant"
    unit: ClassVar[str] = "-"


@dataclass(frozen=True)
class ModelNaN(Fault):
    """The controller's model parameters turn NaN (a corrupted weight upload, a bad
    hot-reload): every solve fails and the controller must stop. Magnitude unused."""

    kind: ClassVar[str] = "model-nan"
    side: ClassVar[str] = "model"
    unit: ClassVar[str] = "-"
    disabling: ClassVar[bool] = True


#: every fault kind by name, in table order
FAULTS: dict[str, type[Fault]] = {
    cls.kind: cls
    for cls in (
        GnssDropout,
        GnssLatency,
        GnssBiasJump,
        GnssNoiseBurst,
        GnssNaN,
        HeadingBias,
        OdometryNaN,
        OdometryNoiseBurst,
        OdometryScale,
        PoseJump,
        FrozenEstimator,
        ClockJitter,
        ClockJump,
        CommandDelay,
        CommandDropout,
        StuckActuator,
        ActuatorLag,
        ActuatorGain,
        ActuatorBias,
        Payload,
        FrictionChange,
        TerrainChange,
        ModelNaN,
    )
}


def make_fault(kind: str, start: float, duration: float = math.inf, **kw: Any) -> Fault:
    """The fault of ``kind`` (:data:`FAULTS`) with its default magnitude unless ``kw`` says.

    Raises:
        ValueError: an unknown kind (naming the known ones) or a bad value.
    """
    if kind not in FAULTS:
        raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULTS)}")
    return FAULTS[kind](start=start, duration=duration, **kw)


@runtime_checkable
class FaultablePlant(Protocol):
    """A plant that takes payload and friction faults (``set_scales``); one with terrains also
    has ``set_terrain(name)``. ``set_scales(1.0, 1.0)`` restores the plant as built."""

    def set_scales(self, mass: float = 1.0, friction: float = 1.0) -> None:
        """Scale the mass and the ground friction relative to the plant as built."""
        ...


def _left(heading: float) -> tuple[float, float]:
    return -math.sin(heading), math.cos(heading)


class FaultInjector:
    """The faults of one run, applied step by step (module docstring); ``sim.run`` calls the
    hooks in the order of a control period: :meth:`begin_step`, :meth:`gnss`,
    :meth:`odometry`, :meth:`estimator`, :meth:`clock`, :meth:`command`; :meth:`close` at the
    end (restores the plant and the controller).

    Args:
        faults: the faults (any order; several may overlap).
        plant: the run's plant.
        controller: the run's controller.
        seed: seeds the noise of noise bursts and jitter.

    Raises:
        ValueError: a fault the plant or the controller cannot take (naming both).
    """

    def __init__(self, faults: tuple[Fault, ...], plant: Any, controller: Any, seed: int) -> None:
        self.faults = tuple(faults)
        self.plant = plant
        self.controller = controller
        self.spec: VehicleSpec = plant.spec
        self.dt = float(self.spec.dt)
        self._rng = np.random.default_rng([seed, 7])
        self.check()
        self._gnss_line: deque[Measurement] = deque()
        self._cmd_line: deque[NDArray[np.float64]] = deque()
        self._applied = np.asarray(self.spec.safe_command, dtype=np.float64).copy()
        self._stuck: dict[int, float] = {}
        self._lagged: NDArray[np.float64] | None = None
        self._frozen: NDArray[np.float64] | None = None
        self._jumped: set[int] = set()
        self._bias_dir: dict[int, tuple[float, float]] = {}
        self._terrain0: str | None = getattr(plant, "terrain", None)
        self._plant_state: tuple[float, float, str | None] = (1.0, 1.0, self._terrain0)
        self._model0: Any = None
        self._model_nan = False
        self.t = 0.0

    # -- checks ---------------------------------------------------------------------------
    def check(self) -> None:
        """Raise a ValueError for a fault this plant or controller cannot take."""
        name = self.spec.name
        m = len(self.spec.control_names)
        for f in self.faults:
            if not isinstance(f, Fault):
                raise ValueError(f"SimConfig.faults: {f!r} is not a nnilqr.faults.Fault")
            if isinstance(f, FrictionChange) and not isinstance(self.plant, FaultablePlant):
                raise ValueError(
                    f"fault {f.kind}: the {name} plant ({type(self.plant).__name__}) has no "
                    "friction to change (no set_scales)"
                )
            if isinstance(f, TerrainChange):
                terrains = getattr(self.plant, "terrains", None)
                if not hasattr(self.plant, "set_terrain") or not terrains:
                    raise ValueError(
                        f"fault {f.kind}: the {name} plant ({type(self.plant).__name__}) has no "
                        "terrains"
                    )
                if f.terrain not in terrains:
                    raise ValueError(
                        f"fault {f.kind}: the {name} plant has no terrain {f.terrain!r}; it "
                        f"has {', '.join(terrains)}"
                    )
            if isinstance(f, StuckActuator | ActuatorBias) and not -m <= f.channel < m:
                raise ValueError(
                    f"fault {f.kind}: channel {f.channel} does not exist on the {name} "
                    f"({m} commands {self.spec.control_names})"
                )
            if isinstance(f, ModelNaN) and not _has_model(self.controller):
                ctrl = getattr(self.controller, "name", type(self.controller).__name__)
                raise ValueError(
                    f"fault {f.kind}: controller {ctrl!r} on the {name} has no model parameters "
                    "to corrupt (a learned-model MPC has)"
                )

    def _active(self, cls: type[Fault] | tuple[type[Fault], ...], t: float) -> list[Any]:
        return [f for f in self.faults if isinstance(f, cls) and f.active(t)]

    @property
    def active_kinds(self) -> tuple[str, ...]:
        """Kinds of the faults active at the current step."""
        return tuple(f.kind for f in self.faults if f.active(self.t))

    # -- plant and model: at the start of each step ----------------------------------------
    def begin_step(self, t: float) -> None:
        """Apply or revert the plant and model faults for the step at time ``t`` (s)."""
        self.t = t
        mass, friction, terrain = 1.0, 1.0, self._terrain0
        for f in self._active((Payload, FrictionChange, TerrainChange), t):
            if isinstance(f, Payload) and isinstance(self.plant, FaultablePlant):
                mass *= 1.0 + f.magnitude
            elif isinstance(f, FrictionChange):
                friction *= f.magnitude
            elif isinstance(f, TerrainChange):
                terrain = f.terrain
        state = (mass, friction, terrain)
        if state != self._plant_state:
            if terrain is not None and terrain != self._plant_state[2]:
                self.plant.set_terrain(terrain)
            if isinstance(self.plant, FaultablePlant):
                self.plant.set_scales(mass=mass, friction=friction)
            self._plant_state = state
        nan = bool(self._active(ModelNaN, t))
        if nan != self._model_nan:
            if nan:
                self._model0 = self.controller.model_params
                self.controller.model_params = _nan_like(self._model0)
            else:
                self.controller.model_params = self._model0
            self._model_nan = nan

    def close(self) -> None:
        """Restore the plant as built and the controller's model."""
        if self._plant_state != (1.0, 1.0, self._terrain0):
            if self._terrain0 is not None and self._plant_state[2] != self._terrain0:
                self.plant.set_terrain(self._terrain0)
            if isinstance(self.plant, FaultablePlant):
                self.plant.set_scales(mass=1.0, friction=1.0)
            self._plant_state = (1.0, 1.0, self._terrain0)
        if self._model_nan:
            self.controller.model_params = self._model0
            self._model_nan = False

    # -- the controller's view --------------------------------------------------------------
    def gnss(self, t: float, m: Measurement, heading_true: float) -> Measurement:
        """The GNSS/INS output ``m`` as the faults at ``t`` leave it."""
        delays = self._active(GnssLatency, t)
        self._gnss_line.append(m)
        keep = max((round(f.magnitude / self.dt) for f in delays), default=0)
        while len(self._gnss_line) > keep + 1:
            self._gnss_line.popleft()
        if delays:
            if len(self._gnss_line) <= keep:  # the line is still filling: nothing arrives
                m = Measurement(math.nan, math.nan, math.nan, math.nan, False, m.t_fix, math.nan)
            else:
                m = self._gnss_line[0]
        for i, f in enumerate(self.faults):
            if not (isinstance(f, GnssBiasJump) and f.active(t)):
                continue
            lx, ly = self._bias_dir.setdefault(i, _left(heading_true))  # fixed in the world
            m = replace(m, x=m.x + f.magnitude * lx, y=m.y + f.magnitude * ly)
        for f in self._active(GnssNoiseBurst, t):
            e = self._rng.standard_normal(2) * f.magnitude
            m = replace(m, x=m.x + float(e[0]), y=m.y + float(e[1]))
        for f in self._active(HeadingBias, t):
            h = math.remainder(m.heading + f.magnitude, 2 * math.pi)
            m = replace(m, heading=h)
        if self._active(GnssDropout, t):
            m = replace(m, x=math.nan, y=math.nan, valid=False)
        if self._active(GnssNaN, t):
            m = replace(
                m, x=math.nan, y=math.nan, heading=math.nan, v=math.nan, valid=True, t_fix=t
            )
        return m

    def odometry(
        self,
        t: float,
        odo: NDArray[np.float64],
        steer: float | None,
        names: tuple[str, ...],
        sigma: dict[str, float],
    ) -> tuple[NDArray[np.float64], float | None]:
        """The odometry ``(model state [n_m], steering angle or None)`` as the faults at ``t``
        leave it; ``names`` and ``sigma`` are the model states' names and noise figures."""
        odo = np.array(odo, dtype=np.float64)
        for f in self._active(OdometryScale, t):
            if "v" in names:
                odo[names.index("v")] *= f.magnitude
        for f in self._active(OdometryNoiseBurst, t):
            scale = np.array([sigma.get(n, 0.0) for n in names]) * f.magnitude + 0.01 * f.magnitude
            odo = odo + scale * self._rng.standard_normal(odo.shape)
            if steer is not None:
                e = float(self._rng.standard_normal())
                steer = steer + (sigma.get("steer", 0.0) + 0.01) * f.magnitude * e
        if self._active(OdometryNaN, t):
            odo = np.full_like(odo, np.nan)
            steer = None if steer is None else math.nan
        return odo, steer

    def yaw_rate(self, t: float, w: float, sigma: float) -> float:
        """The estimator's yaw-rate reading ``w`` (rad/s, noise figure ``sigma``) as the faults
        at ``t`` leave it."""
        for f in self._active(OdometryNoiseBurst, t):
            w += (sigma + 0.01) * f.magnitude * float(self._rng.standard_normal())
        if self._active(OdometryNaN, t):
            w = math.nan
        return w

    def estimator(
        self, t: float, pose: NDArray[np.float64], filt: Any = None
    ) -> NDArray[np.float64]:
        """The estimated pose ``[3]`` as the faults at ``t`` leave it; ``filt`` (the run's
        ``PoseFilter``, None without one) takes a pose jump into its state."""
        pose = np.array(pose, dtype=np.float64)
        for i, f in enumerate(self.faults):
            if isinstance(f, PoseJump) and i not in self._jumped and t >= f.start:
                self._jumped.add(i)
                if np.all(np.isfinite(pose)):
                    lx, ly = _left(float(pose[2]))
                    d = np.array([f.magnitude * lx, f.magnitude * ly])
                    pose[:2] += d
                    if filt is not None and filt.initialised:
                        filt.state[:2] += d
        if self._active(FrozenEstimator, t):
            if self._frozen is None:
                self._frozen = pose.copy()
            return self._frozen.copy()
        self._frozen = None
        return pose

    def clock(self, t: float) -> float:
        """The observation's time stamp at true time ``t`` (s)."""
        out = t
        for f in self._active(ClockJump, t):
            out += f.magnitude
        for f in self._active(ClockJitter, t):
            out += f.magnitude * float(self._rng.standard_normal())
        return out

    # -- the command ------------------------------------------------------------------------
    def command(self, t: float, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The command ``[m]`` the actuators apply when the controller sends ``u [m]`` at
        ``t`` (finite and within the bounds)."""
        u = np.asarray(u, dtype=np.float64)
        lo, hi = self.spec.lower_array, self.spec.upper_array
        delays = self._active(CommandDelay, t)
        keep = max((round(f.magnitude / self.dt) for f in delays), default=0)
        self._cmd_line.append(u.copy())
        while len(self._cmd_line) > keep + 1:
            self._cmd_line.popleft()
        if delays:
            out = self._cmd_line[0].copy() if len(self._cmd_line) > keep else self._applied.copy()
        else:
            out = u.copy()
        if self._active(CommandDropout, t):
            out = self._applied.copy()
        for f in self._active(ActuatorGain, t):
            out = out * f.magnitude
        if not isinstance(self.plant, FaultablePlant):
            for f in self._active(Payload, t):
                out = out / (1.0 + f.magnitude)
        for f in self._active(ActuatorBias, t):
            out[f.channel] += f.magnitude * (hi[f.channel] - lo[f.channel])
        lags = self._active(ActuatorLag, t)
        if lags:
            tau = max(f.magnitude for f in lags)
            prev = self._applied if self._lagged is None else self._lagged
            a = 1.0 - math.exp(-self.dt / tau) if tau > 0 else 1.0
            out = prev + a * (out - prev)
            self._lagged = out.copy()
        else:
            self._lagged = None
        stuck = {f.channel % len(u) for f in self._active(StuckActuator, t)}
        for ch in stuck:
            self._stuck.setdefault(ch, float(self._applied[ch]))
            out[ch] = self._stuck[ch]
        self._stuck = {ch: v for ch, v in self._stuck.items() if ch in stuck}
        out, _ = sanitize_command(np.clip(out, lo, hi), self.spec)
        self._applied = out.copy()
        return out


def _has_model(controller: Any) -> bool:
    params = getattr(controller, "model_params", None)
    if params is None:
        return False
    import jax

    return any(np.asarray(a).dtype.kind == "f" for a in jax.tree_util.tree_leaves(params))


def _nan_like(params: Any) -> Any:
    """``params`` (a pytree) with every floating-point leaf NaN."""
    import jax

    def nan(a: Any) -> Any:
        arr = np.asarray(a)
        return np.full_like(arr, np.nan) if arr.dtype.kind == "f" else a

    return jax.tree_util.tree_map(nan, params)
