"""The stress suite (``nnilqr stress``): where a model-predictive controller on a learned model
should beat geometry, measured on every controller, several seeds each.

Scenarios are data, one table (:data:`SCENARIOS`); each row says what changes from the
paper's conditions (the paper's track and speeds, good ground, the default sensors):

- ``speed``: the reference speed scaled by ``speed_scale`` (1.5x, 2x), capped at 95 % of the
  vehicle's top speed and at :data:`LATERAL_LIMIT` (0.5 g) of lateral acceleration
  ``v^2 |kappa|`` (never below the paper's own speed);
- ``friction``: the ground's friction scaled (``friction-change`` fault from t = 0: wet 0.6,
  ice 0.2), or the plant started on another of its terrains (``terrain``: the Warthog's sand
  and gravel, calibrated to the shared DRIVE logs); a terrain scenario applies to the vehicles
  whose plant knows that terrain (``VehicleDef.terrains``). ``ice`` keeps the paper's speeds,
  which ice cannot carry through the GEM's bends; ``ice-slow`` slows the reference as a
  driver would for the ground (``grip``: bends, acceleration and braking at most 0.1 g,
  ``Reference.with_speed_cap``), so that it measures control on ice, not physics;
- ``actuation``: an extra first-order command lag of the vehicle's own actuator time constant
  (``actuator-lag`` fault; the sum of the lags' time constants doubles: "lag x2"), a payload of
  +50 % of the mass (``payload`` fault);
- ``sensing``: GNSS/INS output 100 ms late (``gnss-latency`` fault), and the two sensor grades,
  RTK-class (:data:`RTK`: 2 cm) and VN-300-class (``sensors.GpsConfig()``, the default).

Every scenario but ``nominal-vn300`` runs with RTK-class sensing: with a VN-300 the error
against the true position is dominated by the receiver's slowly varying offset, which no
controller can see, so it cannot tell controllers apart (``nominal-vn300`` shows that).

Controllers: ``nnilqr`` (the iLQR-MPC on the MLP trained on simulated joystick driving,
``experiments.make_controller``) and the classical baselines (pure pursuit, Stanley, LQR, each
on the vehicles whose command interface it knows, with their tuned defaults), on the same
plant, reference, sensors and seed. ``StressConfig.params`` (``nnilqr stress --params DIR``)
replaces the defaults by ``nnilqr tune``'s ``<controller>.toml`` files
(``experiments.tuned_file``: ``DIR/<vehicle>/<controller>.toml`` or ``DIR/<controller>.toml``);
a controller without a file keeps its defaults, and the results say which file each used.
``StressConfig.baseline_params`` (``--baseline-params LABEL=DIR``, repeatable) runs every
baseline once more on each further folder's file, as its own row ``<baseline> (LABEL)`` (a
baseline without a file there is not repeated): the verdict then takes the best baseline over
all of its files, the baselines' best case.
A seed seeds the plant, the sensors and the odometry noise of a run (``sim.run``); the
reference is the paper's recorded one (seed 0).

Per (vehicle, scenario, controller) the table gives the number of runs, completed runs and
runs with a safe stop, and, over the COMPLETED runs only, the mean and 95 % Student-t interval
over seeds of the true and GPS-measured ACE, the MCE, the MVE, the median solve time and the
OOD share (the learned model's steps outside its training coverage, :func:`ood_share`; a
model file without a coverage, and a baseline, have none); a controller that did not
complete every seed is marked as such (``done k/n``) and one that
completed none has no figures ("did not complete"). Per (vehicle, scenario) the verdict
compares ``nnilqr``'s true ACE with the best baseline that completed every seed:
``win`` (>= 30 % lower, intervals apart; or nnilqr completed every seed where no baseline
that ran did), ``loss`` (> 5 % higher), else ``tie``.

Parallelism: a spawned process pool (``experiments``' worker environment, single-threaded
XLA, SIGINT ignored in workers); a worker keeps its compiled solvers; the rows do not depend
on the number of workers. Ctrl-C stops the workers and raises KeyboardInterrupt, with nothing
written.

Outputs (:func:`write`): ``stress.json`` (config, every run, the table, the verdicts),
``stress.md`` (the table) and one figure per scenario family, ``stress-<family>.png``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import Progress
from scipy import stats

from nnilqr import dynamics, experiments, sim, tracks, vehicles
from nnilqr.faults import make_fault
from nnilqr.reference import Reference
from nnilqr.sensors import GpsConfig

#: m/s^2, standard gravity (``Scenario.grip`` is in g)
G = 9.81
#: m/s^2, lateral acceleration the speed scenarios do not exceed (0.5 g)
LATERAL_LIMIT = 0.5 * G
#: RTK-class GNSS/INS: 2 cm offset (1 sigma per axis) and 1 cm white noise; heading and speed
#: noise as the VN-300-class default (estimates of a dual-antenna RTK INS)
RTK = GpsConfig(offset_sigma=0.02, white_sigma=0.01)
#: VN-300-class GNSS/INS: the default sensors model (``sensors.GpsConfig``)
VN300 = GpsConfig()
SENSORS: dict[str, GpsConfig] = {"rtk": RTK, "vn300": VN300}
#: every controller the suite knows (the baselines run where they are supported)
CONTROLLERS: tuple[str, ...] = (experiments.NNILQR, *experiments.BASELINES)
#: the track each vehicle is stressed on (the paper's, so the paper's speeds are known)
DEFAULT_TRACKS: dict[str, str] = {"gem": "gem-combination", "warthog": "warthog-combination"}
#: win / loss thresholds of the verdict (module docstring)
WIN_FRACTION = 0.30
LOSS_FRACTION = 0.05


@dataclass(frozen=True)
class Scenario:
    """One row of the scenario table: what changes from the paper's conditions.

    Attributes:
        name: unique name.
        family: the figure it is drawn in (``speed``, ``friction``, ``actuation``, ``sensing``).
        what: one line on what it models.
        speed_scale: reference-speed factor (capped, module docstring). Default 1.
        sensors: sensor grade, a key of :data:`SENSORS`. Default ``"rtk"``.
        fault: a fault kind of ``nnilqr.faults.FAULTS`` active for the whole run, or None.
        magnitude: the fault's magnitude (its class's unit), or None for its default.
        magnitudes: per-vehicle overrides of ``magnitude``: ``((vehicle, value), ...)``.
        terrain: the terrain the plant starts on, or None (its default); the scenario then
            applies only to vehicles whose plant knows it.
        grip: the reference slowed for the ground, in g: its speed capped for at most
            ``grip * g`` of lateral acceleration in bends, speeding up and braking at most as
            much (after ``speed_scale``); None (default): not slowed.
    """

    name: str
    family: str
    what: str
    speed_scale: float = 1.0
    sensors: str = "rtk"
    fault: str | None = None
    magnitude: float | None = None
    magnitudes: tuple[tuple[str, float], ...] = ()
    terrain: str | None = None
    grip: float | None = None

    def __post_init__(self) -> None:
        if not self.name or not self.family:
            raise ValueError(f"Scenario: name and family must be non-empty, got {self!r}")
        if not (math.isfinite(self.speed_scale) and self.speed_scale > 0):
            raise ValueError(
                f"Scenario {self.name}: speed_scale must be positive, got {self.speed_scale}"
            )
        if self.sensors not in SENSORS:
            raise ValueError(
                f"Scenario {self.name}: sensors must be one of {tuple(SENSORS)}, "
                f"got {self.sensors!r}"
            )
        if self.grip is not None and not (math.isfinite(self.grip) and self.grip > 0):
            raise ValueError(f"Scenario {self.name}: grip must be positive (g), got {self.grip}")
        if self.fault is not None:
            make_fault(self.fault, 0.0, **self._fault_kw(None))  # validates kind and magnitude

    def _fault_kw(self, vehicle: str | None) -> dict[str, Any]:
        mag = dict(self.magnitudes).get(vehicle, self.magnitude) if vehicle else self.magnitude
        return {} if mag is None else {"magnitude": float(mag)}

    def applies(self, vehicle: str) -> bool:
        """Whether the scenario can run on ``vehicle`` (a terrain its plant knows)."""
        return self.terrain is None or self.terrain in vehicles.get(vehicle).terrains

    def sim_config(self, vehicle: str) -> sim.SimConfig:
        """The run's sensors and faults on ``vehicle``."""
        faults = ()
        if self.fault is not None:
            faults = (make_fault(self.fault, 0.0, math.inf, **self._fault_kw(vehicle)),)
        return sim.SimConfig(gps=SENSORS[self.sensors], faults=faults)

    def run(self, vehicle: str, controller: Any, ref: Reference, seed: int) -> sim.RunResult:
        """One closed loop of ``controller`` along ``ref`` (:meth:`reference` of the track)
        under this scenario: ``vehicle``'s plant on the scenario's terrain, its sensors and
        faults (:meth:`sim_config`)."""
        vdef = vehicles.get(vehicle)
        plant = vdef.plant(terrain=self.terrain)[0]
        return sim.run(
            plant, controller, ref, vdef.spec.state_names, seed=seed,
            config=self.sim_config(vehicle),
        )  # fmt: skip

    def reference(self, ref: Reference, top_speed: float) -> Reference:
        """``ref`` with its speed scaled by ``speed_scale`` and capped (module docstring), then
        slowed for ``grip``."""
        if self.speed_scale != 1.0:
            ref = dataclasses.replace(ref, speed=scaled_speed(ref, self.speed_scale, top_speed))
        if self.grip is not None:
            a = self.grip * G
            ref = ref.with_speed_cap(
                max_lateral_accel=a, max_yaw_rate=math.inf, max_accel=a, max_decel=a,
                ramp_given=True,
            )[0]  # fmt: skip
        return ref


def scaled_speed(ref: Reference, scale: float, top_speed: float) -> np.ndarray:
    """Reference speed ``[K]`` times ``scale``, capped at 95 % of ``top_speed`` and at
    :data:`LATERAL_LIMIT` of lateral acceleration, never below the reference's own speed."""
    with np.errstate(divide="ignore"):
        lateral = np.sqrt(LATERAL_LIMIT / np.abs(ref.curvature))
    cap = np.minimum(lateral, 0.95 * float(top_speed))
    return np.maximum(ref.speed, np.minimum(scale * ref.speed, cap))


#: the scenario table (module docstring); per-vehicle lag magnitudes are each plant's own
#: dominant actuator time constant (GEM steering and brake 0.1 s; Warthog speed and yaw-rate
#: loops about 0.25 s)
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("nominal-vn300", "sensing", "paper's speeds and ground, VN-300-class GNSS/INS",
             sensors="vn300"),
    Scenario("nominal-rtk", "sensing", "paper's speeds and ground, RTK-class GNSS/INS (2 cm)"),
    Scenario("gnss-latency", "sensing", "GNSS/INS output 100 ms late", fault="gnss-latency",
             magnitude=0.1),
    Scenario("speed-1.5x", "speed", "reference speed x1.5 (<= 0.5 g, <= 95 % top speed)",
             speed_scale=1.5),
    Scenario("speed-2x", "speed", "reference speed x2 (<= 0.5 g, <= 95 % top speed)",
             speed_scale=2.0),
    Scenario("wet", "friction", "ground friction x0.6 (wet)", fault="friction-change",
             magnitude=0.6),
    Scenario("ice", "friction", "ground friction x0.2 (ice)", fault="friction-change",
             magnitude=0.2),
    Scenario("ice-slow", "friction", "ground friction x0.2, reference slowed to 0.1 g",
             fault="friction-change", magnitude=0.2, grip=0.1),
    Scenario("gravel", "friction", "plant on its gravel terrain", terrain="gravel"),
    Scenario("sand", "friction", "plant on its sand terrain", terrain="sand"),
    Scenario("lag-2x", "actuation", "extra first-order command lag of the actuators' own",
             fault="actuator-lag", magnitude=0.1, magnitudes=(("gem", 0.1), ("warthog", 0.25))),
    Scenario("payload+50%", "actuation", "payload of 50 % of the vehicle's mass",
             fault="payload", magnitude=0.5),
)  # fmt: skip
SCENARIO_NAMES: tuple[str, ...] = tuple(s.name for s in SCENARIOS)
if len(set(SCENARIO_NAMES)) != len(SCENARIO_NAMES):  # pragma: no cover  (a table typo)
    raise ValueError("stress.SCENARIOS: scenario names must be unique")


def scenario(name: str) -> Scenario:
    """The scenario ``name`` of :data:`SCENARIOS`; ValueError listing the known ones."""
    for s in SCENARIOS:
        if s.name == name:
            return s
    raise ValueError(f"unknown stress scenario {name!r}; known: {', '.join(SCENARIO_NAMES)}")


@dataclass(frozen=True)
class StressConfig:
    """What ``nnilqr stress`` runs.

    Attributes:
        vehicles: vehicle names (``vehicles.get``).
        scenarios: names from :data:`SCENARIOS` (each runs on the vehicles it applies to).
        controllers: from :data:`CONTROLLERS` (each on the vehicles it supports).
        seeds: seeds per (vehicle, scenario, controller): 0 .. seeds - 1 (>= 2: an interval
            needs two).
        tracks: per vehicle, the track name (``tracks.load_reference``); default
            :data:`DEFAULT_TRACKS`. ``short`` replaces it with a short S-curve.
        short: drive a short S-curve at half the top speed for ``short_s`` s instead of the
            track (the quick suite).
        short_s: s, the S-curve's nominal duration.
        models: per vehicle, a learned model file (.npz) for ``nnilqr``; a vehicle without one
            gets a model trained on ``minutes`` of simulated joystick driving (seed 0).
        minutes: simulated driving for a model that is trained here, minutes.
        epochs: training epochs for such a model.
        jobs: worker processes (None: the CPU cores).
        progress: show progress bars.
        params: a folder of ``nnilqr tune``'s ``<controller>.toml`` files (module docstring),
            or None: every controller keeps its defaults.
        baseline_params: ``((label, folder), ...)``: each baseline also runs on its file in
            each folder, as the controller ``"<baseline> (<label>)"`` (module docstring).
    """

    vehicles: tuple[str, ...] = ("gem", "warthog")
    scenarios: tuple[str, ...] = SCENARIO_NAMES
    controllers: tuple[str, ...] = CONTROLLERS
    seeds: int = 5
    tracks: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_TRACKS))
    short: bool = False
    short_s: float = 9.0
    models: dict[str, Path] = field(default_factory=dict)
    minutes: float = 60.0
    epochs: int = 200
    jobs: int | None = None
    progress: bool = True
    params: Path | None = None
    baseline_params: tuple[tuple[str, Path], ...] = ()

    def __post_init__(self) -> None:
        if not self.vehicles:
            raise ValueError("StressConfig.vehicles must name at least one vehicle")
        for v in self.vehicles:
            vehicles.get(v)
            if not self.short and v not in self.tracks:
                raise ValueError(
                    f"no track to stress {v!r} on: name one with --track {v}=PATH.csv (a "
                    f"reference CSV with x, y and v columns; StressConfig.tracks)"
                )
        if not self.scenarios:
            raise ValueError("StressConfig.scenarios must name at least one scenario")
        for s in self.scenarios:
            scenario(s)
        bad = [c for c in self.controllers if c not in CONTROLLERS]
        if bad or not self.controllers:
            raise ValueError(f"StressConfig.controllers must be from {CONTROLLERS}, got {bad}")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 2:
            raise ValueError(f"StressConfig.seeds must be an integer >= 2, got {self.seeds!r}")
        for name in ("short_s", "minutes"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"StressConfig.{name} must be positive and finite, got {v!r}")
        if self.epochs < 1:
            raise ValueError(f"StressConfig.epochs must be >= 1, got {self.epochs}")
        for v, p in self.models.items():
            if not Path(p).is_file():
                raise ValueError(f"StressConfig.models[{v!r}]: model file {p} not found")
        j = self.jobs
        if j is not None and (isinstance(j, bool) or not isinstance(j, int) or j < 1):
            raise ValueError(f"StressConfig.jobs must be an integer >= 1 or None, got {j!r}")
        if self.params is not None and not Path(self.params).is_dir():
            raise ValueError(f"StressConfig.params: {self.params} is not a folder")
        try:
            pairs = tuple(
                (str(label).strip(), Path(folder)) for label, folder in self.baseline_params
            )
        except (TypeError, ValueError):
            raise ValueError(
                "StressConfig.baseline_params must be ((label, folder), ...), got "
                f"{self.baseline_params!r}"
            ) from None
        object.__setattr__(self, "baseline_params", pairs)
        labels = [label for label, _ in pairs]
        for label, folder in pairs:
            if not label or any(ch in label for ch in "()="):
                raise ValueError(
                    f"StressConfig.baseline_params: label {label!r} must be a non-empty name "
                    "without parentheses or '='"
                )
            if not folder.is_dir():
                raise ValueError(
                    f"StressConfig.baseline_params[{label!r}]: {folder} is not a folder"
                )
            if not any(_baselines_with_file(self.controllers, folder, v) for v in self.vehicles):
                chosen = [c for c in self.controllers if c in experiments.BASELINES]
                raise ValueError(
                    f"StressConfig.baseline_params[{label!r}]: {folder} holds no file of a "
                    f"selected baseline ({', '.join(chosen) or 'none selected'}) for the "
                    "selected vehicles (an nnilqr.toml there is not used)"
                )
        if len(set(labels)) != len(labels):
            raise ValueError(f"StressConfig.baseline_params: labels must be unique, got {labels}")

    @classmethod
    def quick(cls, **over: Any) -> StressConfig:
        """The ``--quick`` suite: the GEM, pure pursuit and LQR, two scenarios, two seeds,
        a 5 s S-curve (under a minute)."""
        kw: dict[str, Any] = dict(
            vehicles=("gem",),
            scenarios=("nominal-rtk", "speed-1.5x"),
            controllers=("pure-pursuit", "lqr"),
            seeds=2,
            short=True,
            short_s=5.0,
        )
        kw.update(over)
        return cls(**kw)

    @property
    def workers(self) -> int:
        """``jobs``, or the number of CPU cores when it is None."""
        return experiments.worker_count(self.jobs)


def _baselines_with_file(controllers: Sequence[str], folder: Path, vehicle: str) -> list[str]:
    """The baselines among ``controllers`` with a tuned file for ``vehicle`` in ``folder``."""
    return [
        c for c in controllers
        if c in experiments.BASELINES and experiments.tuned_file(folder, vehicle, c) is not None
    ]  # fmt: skip


@dataclass(frozen=True)
class RunTask:
    """One run of the suite; ``variant``: the label of the ``baseline_params`` folder whose
    file a baseline runs on ("": ``params``)."""

    vehicle: str
    scenario: str
    controller: str
    seed: int
    index: int
    variant: str = ""

    @property
    def label(self) -> str:
        """The row's controller name: ``controller``, or ``"controller (variant)"``."""
        return f"{self.controller} ({self.variant})" if self.variant else self.controller


def plan(config: StressConfig) -> list[RunTask]:
    """Every run in table order (vehicle, scenario, controller, seed), skipping scenarios and
    controllers a vehicle cannot take; per scenario, after the controllers, each baseline
    again for each ``baseline_params`` folder that has its file (``RunTask.variant``)."""
    out: list[RunTask] = []
    for v in config.vehicles:
        variants = [
            (label, [c for c in _baselines_with_file(config.controllers, folder, v)
                     if experiments.supports(c, v)])
            for label, folder in config.baseline_params
        ]  # fmt: skip
        for name in config.scenarios:
            if not scenario(name).applies(v):
                continue
            for c in config.controllers:
                if not experiments.supports(c, v):
                    continue
                for s in range(config.seeds):
                    out.append(RunTask(v, name, c, s, len(out)))
            for label, chosen in variants:
                for c in chosen:
                    for s in range(config.seeds):
                        out.append(RunTask(v, name, c, s, len(out), variant=label))
    return out


def short_reference(vehicle: str, duration_s: float) -> Reference:
    """A short S-curve for the quick suite: ``half top speed x duration_s`` long, its speed
    profile (``tracks.speed_profile``) starting at 0.3 m/s, accelerating and braking at
    1 m/s^2 to a cruise at half the top speed, within :data:`LATERAL_LIMIT`, ending at a
    quarter of the cruise."""
    speed = 0.5 * float(vehicles.get(vehicle).top_speed)
    length = max(speed * duration_s, 10.0)
    s = np.linspace(0.0, length, 80)
    y = 0.05 * length * np.sin(2.0 * np.pi * s / length)
    kappa = -0.05 * length * (2.0 * np.pi / length) ** 2 * np.sin(2.0 * np.pi * s / length)
    v = tracks.speed_profile(s, kappa, speed, LATERAL_LIMIT, 1.0, 1.0, 0.3, 0.25 * speed)
    return Reference.from_xy(s, y, v)


#: a worker's references, models and compiled problems
_CACHE: dict[str, dict[Any, Any]] = {"refs": {}, "models": {}, "problems": {}}


def base_reference(vehicle: str, config: StressConfig) -> Reference:
    """The unscaled reference of ``vehicle`` (its track, or the short S-curve), cached."""
    key = (vehicle, config.short, config.short_s, config.tracks.get(vehicle))
    refs = _CACHE["refs"]
    if key not in refs:
        if config.short:
            refs[key] = short_reference(vehicle, config.short_s)
        else:
            refs[key] = tracks.load_reference(config.tracks[vehicle], vehicle=vehicle, seed=0)
    return refs[key]


def tuned(config: StressConfig) -> tuple[dict[tuple[str, str], Any], dict[str, dict[str, str]]]:
    """The settings of every (vehicle, row) of the plan, a row being a task's ``label``, from
    ``config.params`` or its ``baseline_params`` folder (``experiments.tuned_settings``):
    ``({(vehicle, label): settings or None}, {vehicle: {label: file or "defaults"}})``.

    Raises:
        ValueError: a bad file (naming it and the key).
    """
    folders = {"": config.params, **dict(config.baseline_params)}
    settings: dict[tuple[str, str], Any] = {}
    sources: dict[str, dict[str, str]] = {}
    for t in plan(config):
        key = (t.vehicle, t.label)
        if key not in settings:
            settings[key], source = experiments.tuned_settings(
                folders[t.variant], t.vehicle, t.controller
            )
            sources.setdefault(t.vehicle, {})[t.label] = source
    return settings, sources


def run_one(
    task: RunTask, config: StressConfig, model_path: Path | None, settings: Any = None
) -> dict[str, Any]:
    """Worker task: one run; returns its row (the run's metrics, completion, safe stops).
    ``settings``: the controller's tuned settings (:func:`tuned`), or None for its defaults."""
    t0 = time.perf_counter()
    vdef = vehicles.get(task.vehicle)
    sc = scenario(task.scenario)
    ref = sc.reference(base_reference(task.vehicle, config), float(vdef.top_speed))
    model = None
    if task.controller == experiments.NNILQR:
        if model_path is None:
            raise ValueError(f"stress: no model for {task.vehicle} (nnilqr needs one)")
        key = str(model_path)
        if key not in _CACHE["models"]:  # every member: the MPC plans on member 0
            _CACHE["models"][key] = dynamics.load_ensemble(model_path)
        members = _CACHE["models"][key]
        model = members[0]
    kw: dict[str, Any] = {}
    if settings is not None and task.controller == experiments.NNILQR:
        kw = dict(formulation=settings.formulation, config=settings.mpc, weights=settings.weights)
    elif settings is not None:
        kw = {"params": settings}
    if model is not None:
        kw["ensemble"] = members
    ctrl = experiments.make_controller(
        task.controller, vdef, ref, model=model, cache=_CACHE["problems"], **kw
    )
    result = sc.run(task.vehicle, ctrl, ref, task.seed)
    m = result.metrics.to_dict()
    row: dict[str, Any] = asdict(task)
    row["controller"] = task.label
    row.update(
        completed=bool(result.completed),
        reason=result.reason,
        safe_stop=bool(m["safe_stop_steps"] > 0),
        bad_commands=int(result.out_of_bounds),
        ace=float(m["ace"]),
        ace_measured=float(m["ace_measured"]),
        mce=float(m["mce"]),
        mve=float(m["mve"]),
        solve_ms=float(m["solve_ms_p50"]),
        ood=ood_share(result.log, getattr(getattr(ctrl, "config", None), "ood_threshold", 1.0)),
        steps=int(m["steps"]),
        max_ref_speed=float(np.max(ref.speed)),
        wall_s=time.perf_counter() - t0,
    )
    return row


def ood_share(log: Any, threshold: float = 1.0) -> float:
    """Share of a run log's scored steps whose OOD score (its ``ood`` column: the model's
    training coverage against the state and command) exceeds ``threshold``; NaN when no step
    was scored (a baseline, or a model file without a coverage)."""
    if "ood" not in log:
        return math.nan
    score = np.asarray(log["ood"], dtype=np.float64)
    scored = np.isfinite(score)
    if not scored.any():
        return math.nan
    return float(np.mean(score[scored] > threshold))


def _train(vehicle: str, config: StressConfig, path: Path) -> str:
    """Worker task: train ``vehicle``'s model on simulated driving, save it to ``path``."""
    model, _summary, _ = experiments.train_on_simulated_driving(
        vehicle, config.minutes, 0, config.epochs, progress=False
    )
    dynamics.save(model, path)
    return str(path)


#: metrics summarized over seeds (key in a run row -> column stem)
METRICS: tuple[str, ...] = ("ace", "ace_measured", "mce", "mve", "solve_ms", "ood")


def interval(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and 95 % Student-t interval of the mean, ``(mean, low, high)``; the interval is
    NaN with fewer than two values, the mean with none."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(a.mean())
    if a.size < 2:
        return mean, math.nan, math.nan
    sem = float(stats.sem(a))
    if sem == 0.0:
        return mean, mean, mean
    lo, hi = stats.t.interval(0.95, a.size - 1, loc=mean, scale=sem)
    return mean, float(lo), float(hi)


def summarize(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (vehicle, scenario, controller), in the order of the runs: runs,
    completed, safe stops, bad commands and, over the completed runs only, each metric's
    mean and 95 % interval (``<metric>``, ``<metric>_lo``, ``<metric>_hi``); ``status`` is
    ``"ok"``, ``"done k/n"`` or ``"did not complete"``."""
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["vehicle"], r["scenario"], r["controller"]), []).append(r)
    table = []
    for (v, sc, c), rs in groups.items():
        done = [r for r in rs if r["completed"]]
        row: dict[str, Any] = {"vehicle": v, "scenario": sc, "controller": c, "runs": len(rs)}
        row["completed"] = len(done)
        row["safe_stops"] = sum(bool(r["safe_stop"]) for r in rs)
        row["bad_commands"] = sum(int(r["bad_commands"]) for r in rs)
        if not done:
            row["status"] = "did not complete"
        elif len(done) < len(rs):
            row["status"] = f"done {len(done)}/{len(rs)}"
        else:
            row["status"] = "ok"
        for k in METRICS:  # a row without a metric (older results: no "ood") counts as NaN
            values = [float(r.get(k, math.nan)) for r in done]
            row[k], row[f"{k}_lo"], row[f"{k}_hi"] = interval(values)
        table.append(row)
    return table


def verdicts(table: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (vehicle, scenario) with an ``nnilqr`` row: its true ACE and MVE against the best
    baseline that completed every seed (lowest mean true ACE), and the verdict (module
    docstring); ``"win"`` with a ``note`` when nnilqr completed every seed and no baseline
    that ran did, ``"no baseline"`` when none ran, ``"did not complete"`` when nnilqr did not
    complete every seed."""
    out = []
    keys = list(dict.fromkeys((r["vehicle"], r["scenario"]) for r in table))
    for v, sc in keys:
        rows = [r for r in table if r["vehicle"] == v and r["scenario"] == sc]
        ours = next((r for r in rows if r["controller"] == experiments.NNILQR), None)
        if ours is None:
            continue
        ran = [r for r in rows if r["controller"] != experiments.NNILQR]
        base = [r for r in ran if r["status"] == "ok"]
        best = min(base, key=lambda r: r["ace"], default=None)
        best_mve = min((r["mve"] for r in base), default=math.nan)
        row: dict[str, Any] = {"vehicle": v, "scenario": sc, "best_baseline": None}
        row.update(ace=ours["ace"], mve=ours["mve"], best_mve=best_mve)
        if ours["status"] != "ok":
            row.update(verdict="did not complete", ace_change=math.nan, best_ace=math.nan)
        elif best is None and ran:  # every baseline that ran failed a seed; nnilqr none
            row.update(
                verdict="win", ace_change=math.nan, best_ace=math.nan,
                note="no baseline completed every seed",
            )  # fmt: skip
        elif best is None:
            row.update(verdict="no baseline", ace_change=math.nan, best_ace=math.nan)
        else:
            change = ours["ace"] / best["ace"] - 1.0 if best["ace"] > 0 else math.nan
            apart = ours["ace_hi"] < best["ace_lo"]
            if change <= -WIN_FRACTION and apart:
                verdict = "win"
            elif change > LOSS_FRACTION:
                verdict = "loss"
            else:
                verdict = "tie"
            row.update(
                best_baseline=best["controller"], best_ace=best["ace"], ace_change=change,
                verdict=verdict,
            )  # fmt: skip
        row["mve_ok"] = bool(math.isfinite(best_mve) and ours["mve"] <= best_mve)
        out.append(row)
    return out


def _gather(
    pool: ProcessPoolExecutor, futures: Mapping[Future[Any], Any], bar: Progress, label: str
) -> dict[Any, Any]:
    out: dict[Any, Any] = {}
    bar_id = bar.add_task(label, total=len(futures))
    pending = set(futures)
    while pending:
        done, pending = wait(pending, return_when=FIRST_COMPLETED)
        for f in done:
            out[futures[f]] = f.result()
            bar.advance(bar_id)
    return out


def run_suite(
    config: StressConfig = StressConfig(),
    console: Console | None = None,
    model_dir: Path | None = None,
) -> dict[str, Any]:
    """Train the missing models, then run every task of ``config`` (:func:`plan`) in a
    spawned pool.

    Args:
        model_dir: where models trained here are saved (default: a ``models`` folder in the
            current directory's ``runs/stress``); unused when ``config.models`` covers every
            vehicle or ``nnilqr`` is not selected.

    Returns:
        ``{"config", "runs" (rows in plan order), "table" (:func:`summarize`), "verdicts",
        "params" (per vehicle and controller, the settings file used or ``"defaults"``),
        "timings"}``.

    Raises:
        ValueError: no run applies, or a bad settings file in ``config.params`` or a
            ``config.baseline_params`` folder.
        KeyboardInterrupt: on Ctrl-C, after the workers were stopped.
    """
    console = console or Console()
    tasks = plan(config)
    if not tasks:
        raise ValueError("stress: no scenario applies to the selected vehicles and controllers")
    settings, sources = tuned(config)
    if config.params is not None or config.baseline_params:
        for v, used in sources.items():
            for c, source in used.items():
                console.print(f"{v} {c} parameters: {source}", soft_wrap=True)
    models: dict[str, Path] = {v: Path(p) for v, p in config.models.items()}
    need = sorted({t.vehicle for t in tasks if t.controller == experiments.NNILQR} - set(models))
    t0 = time.perf_counter()
    jobs = max(1, min(config.workers, len(tasks)))
    pool = experiments.start_pool(jobs)
    try:
        with experiments._progress_bar(console, config.progress) as bar:
            if need:
                folder = Path(model_dir) if model_dir is not None else Path("runs/stress/models")
                folder.mkdir(parents=True, exist_ok=True)
                with experiments.interrupts_ignored():
                    futs = {pool.submit(_train, v, config, folder / f"{v}.npz"): v for v in need}
                trained = _gather(pool, futs, bar, "training models")
                models.update({v: Path(p) for v, p in trained.items()})
            t_runs = time.perf_counter()
            with experiments.interrupts_ignored():
                futs = {
                    pool.submit(
                        run_one, t, config, models.get(t.vehicle),
                        settings[(t.vehicle, t.label)],
                    ): t.index
                    for t in tasks
                }  # fmt: skip
            rows = _gather(pool, futs, bar, "stress runs")
    except BaseException:
        experiments.stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    wall = time.perf_counter() - t0
    runs = [rows[i] for i in range(len(tasks))]
    table = summarize(runs)
    cfg = {k: _plain(v) for k, v in asdict(config).items()}
    cfg["models"] = {v: str(p) for v, p in models.items()}
    return {
        "config": cfg,
        "scenarios": [asdict(scenario(s)) for s in config.scenarios],
        "runs": runs,
        "table": table,
        "verdicts": verdicts(table),
        "params": sources,
        "timings": {
            "wall_s": wall,
            "runs_wall_s": time.perf_counter() - t_runs,
            "runs": len(runs),
            "steps": sum(r["steps"] for r in runs),
            "jobs": jobs,
        },
    }


def _plain(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, Path):
        return str(v)
    return v


def _ci(row: Mapping[str, Any], key: str) -> str:
    m, lo, hi = row[key], row[f"{key}_lo"], row[f"{key}_hi"]
    if not math.isfinite(m):
        return "-"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{m:.2f}"
    return f"{m:.2f} [{lo:.2f}, {hi:.2f}]"


TABLE_COLUMNS: tuple[str, ...] = (
    "vehicle", "scenario", "controller", "status", "completed", "safe_stops", "ACE true",
    "ACE GPS", "MCE", "MVE", "solve ms", "OOD share",
)  # fmt: skip


def markdown(results: Mapping[str, Any]) -> str:
    """The suite's table (means with 95 % intervals over the completed seeds) and verdicts
    as Markdown."""
    lines = [
        "Means over the completed seeds with 95 % Student-t intervals; ACE true = against the "
        "true position, ACE GPS = as measured from the GPS the vehicle saw.",
        "",
        "| " + " | ".join(TABLE_COLUMNS) + " |",
        "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|",
    ]
    for r in results["table"]:
        cells = [
            r["vehicle"], r["scenario"], r["controller"], r["status"],
            f"{r['completed']}/{r['runs']}", str(r["safe_stops"]), _ci(r, "ace"),
            _ci(r, "ace_measured"), _ci(r, "mce"), _ci(r, "mve"), _ci(r, "solve_ms"),
            _ci(r, "ood"),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    if results["verdicts"]:
        lines += [
            "",
            f"Verdict on the true ACE against the best baseline that completed every seed: "
            f"win = >= {WIN_FRACTION:.0%} lower with the intervals apart, loss = more than "
            f"{LOSS_FRACTION:.0%} higher, else tie.",
            "",
            "| vehicle | scenario | best baseline | ACE nnilqr | ACE best | change | verdict | "
            "MVE nnilqr | best MVE | MVE <= best |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for v in results["verdicts"]:
            ch = "-" if not math.isfinite(v["ace_change"]) else f"{v['ace_change']:+.0%}"
            lines.append(
                f"| {v['vehicle']} | {v['scenario']} | {v['best_baseline'] or '-'} | "
                f"{_num(v['ace'])} | {_num(v['best_ace'])} | {ch} | {v['verdict']}"
                f"{' (' + v['note'] + ')' if v.get('note') else ''} | "
                f"{_num(v['mve'])} | {_num(v['best_mve'])} | {'yes' if v['mve_ok'] else 'no'} |"
            )
        counts = {k: sum(v["verdict"] == k for v in results["verdicts"]) for k in ("win", "tie")}
        counts["loss"] = sum(v["verdict"] == "loss" for v in results["verdicts"])
        lines += [
            "",
            f"nnilqr: {counts['win']} win(s), {counts['tie']} tie(s), {counts['loss']} loss(es) "
            f"in {len(results['verdicts'])} scenario(s).",
        ]
    used = results.get("params", {})
    if any(s != "defaults" for per in used.values() for s in per.values()):
        lines += ["", "Parameters: " + "; ".join(
            f"{v} {c}: {s}" for v, per in used.items() for c, s in per.items()
        ) + "."]  # fmt: skip
    tim = results["timings"]
    lines += ["", f"{tim['runs']} runs, {tim['steps']} control steps, {tim['jobs']} worker(s), "
              f"{tim['wall_s']:.0f} s."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _num(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:.2f}"


def plot_family(results: Mapping[str, Any], family: str, out: Path) -> Path:
    """One figure of a scenario family: per vehicle (rows) the true ACE and the MVE (columns)
    of each controller in each scenario, means with their 95 % intervals; a controller that
    did not complete every seed is drawn hatched and labelled, one with no completed seed
    as "DNF"."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s["name"] for s in results["scenarios"] if s["family"] == family]
    rows = [r for r in results["table"] if r["scenario"] in names]
    vehs = list(dict.fromkeys(r["vehicle"] for r in rows))
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    fig, axes = plt.subplots(len(vehs), 2, figsize=(11, 3.2 * len(vehs)), squeeze=False)
    width = 0.8 / max(len(ctrls), 1)
    for i, v in enumerate(vehs):
        scs = [s for s in names if any(r["vehicle"] == v and r["scenario"] == s for r in rows)]
        for j, (key, unit) in enumerate((("ace", "true ACE, m"), ("mve", "MVE, m/s"))):
            ax = axes[i][j]
            labelled: set[str] = set()
            for k, c in enumerate(ctrls):
                for x, s in enumerate(scs):
                    r = next(
                        (q for q in rows if (q["vehicle"], q["scenario"], q["controller"])
                         == (v, s, c)), None,
                    )  # fmt: skip
                    if r is None:
                        continue
                    pos = x - 0.4 + width * (k + 0.5)
                    if not math.isfinite(r[key]):
                        ax.text(pos, 0.0, "DNF", rotation=90, ha="center", va="bottom",
                                fontsize=7)  # fmt: skip
                        continue
                    lo, hi = r[f"{key}_lo"], r[f"{key}_hi"]
                    err = None
                    if math.isfinite(lo) and math.isfinite(hi):
                        err = [[r[key] - lo], [hi - r[key]]]
                    ax.bar(
                        pos, r[key], width, yerr=err, capsize=2, color=f"C{k}",
                        hatch="//" if r["status"] != "ok" else None,
                        label=None if c in labelled else c,
                    )  # fmt: skip
                    labelled.add(c)
            ax.set_xticks(range(len(scs)), scs, fontsize=8)
            ax.set_ylabel(unit)
            ax.set_title(f"{v}: {family}", fontsize=9)
            ax.grid(axis="y", alpha=0.3)
        axes[i][0].legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def output_paths(out_dir: Path, families: Sequence[str]) -> dict[str, Path]:
    """The files :func:`write` writes into ``out_dir`` for ``families``."""
    out_dir = Path(out_dir)
    paths = {"json": out_dir / "stress.json", "markdown": out_dir / "stress.md"}
    paths.update({f: out_dir / f"stress-{f}.png" for f in families})
    return paths


def write(results: Mapping[str, Any], out_dir: Path, force: bool = False) -> dict[str, Path]:
    """Write ``stress.json``, ``stress.md`` and a figure per scenario family into ``out_dir``
    (each written beside and renamed: a file is whole or absent).

    Raises:
        FileExistsError: a file exists and ``force`` is False.
    """
    families = list(dict.fromkeys(s["family"] for s in results["scenarios"]))
    paths = output_paths(out_dir, families)
    if not force:
        there = [str(p) for p in paths.values() if p.exists()]
        if there:
            raise FileExistsError(f"{', '.join(there)} exist(s): pass --force to overwrite")
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    texts = {
        "json": json.dumps(_no_nan(results), indent=2) + "\n",
        "markdown": markdown(results),
    }
    for key, text in texts.items():
        tmp = paths[key].with_name(f".{paths[key].name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, paths[key])
    for f in families:
        tmp = paths[f].with_name(f".{paths[f].stem}.tmp.png")
        plot_family(results, f, tmp)
        os.replace(tmp, paths[f])
    return paths


def _no_nan(v: Any) -> Any:
    """NaN and infinities as JSON null, recursively."""
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_no_nan(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return _no_nan(v.item())
    return v
