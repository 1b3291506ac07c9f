"""The paper's experiments end to end: collect, train, track every reference with every
controller, report.

For each vehicle: drive its plant with a simulated joystick (``collect``), train the MLP on
that log (``dynamics.fit``), then run each selected controller (:data:`CONTROLLERS`) on each of
the vehicle's paper tracks in closed loop (``sim.run``), on the same plant, sensors, reference,
seed and metrics, and write per run the log (Parquet), the metrics and the figures; then
Table I, the controller comparison table (``report``) and an HTML report.

Controllers (``PaperConfig.controllers``, ``nnilqr paper --controllers``):

- ``"nnilqr"`` -- the paper's controller: iLQR-MPC on the MLP trained on simulated joystick
  driving; runs once per formulation (``"frenet"``, ``"paper"``).
- ``"pure-pursuit"``, ``"stanley"`` (GEM only), ``"lqr"`` -- the classical baselines of
  ``baselines.py`` (tuned once, see there); they have no error-state formulation, their rows
  say ``formulation = "-"`` (:data:`NO_FORMULATION`).
- ``"ilqr-nominal"`` -- ablation 1, no learning: the same iLQR-MPC and tracking problem on a
  NOMINAL model of the velocity states (each vehicle definition's ``nominal_model``, e.g.
  ``gem.GemNominal``, ``warthog.WarthogNominal``); once per formulation.
- ``"ilqr-real"`` -- ablation 2, the sim-to-real gap, for vehicles whose definition names a
  real log (``VehicleDef.real_log``: the Warthog's TAMU paired log): the same iLQR-MPC on an
  MLP trained on the REAL log under the real-data folder (:func:`train_on_real_log`) instead of
  simulated driving, run on the same (calibrated) plant. When the real-data folder is absent it
  is skipped with a printed note (and a ``notes`` entry in results.json).

A controller a vehicle does not support (Stanley on a skid-steer robot, ``ilqr-real`` on a
vehicle without a real log) is skipped for that vehicle with a note.

Tuned settings (``PaperConfig.params``, ``nnilqr paper --params DIR``): a folder of ``nnilqr
tune``'s outputs, one ``<controller>.toml`` per tuned controller (:func:`tuned_file`): a
baseline's ``[params]`` (``baselines.load_params``) and ``nnilqr``'s ``mpc.toml``
(``control_config.effective``, for the ``nnilqr`` controller only). A controller without a
file keeps its defaults; which file each controller used is printed and is a ``notes`` entry.

Output layout: ``<vehicle>/model.npz`` (and ``<vehicle>/model-real.npz``); per run
``<vehicle>/<track>/<formulation>/`` for ``nnilqr`` (the layout of earlier versions),
``<vehicle>/<track>/<controller>/`` for a baseline and ``<vehicle>/<track>/<controller>-
<formulation>/`` for an ablation (:func:`run_dir`); per track ``<vehicle>/<track>/paths.png``
overlays every controller's true path.

A tracking problem depends on the vehicle, the model, and the formulation, not on the track (the
reference enters through ``params``), so one problem, hence one compiled solver, serves every
track of a vehicle, controller and formulation.

Parallelism (:func:`paper`, ``PaperConfig.jobs``, ``nnilqr paper --jobs``): the trainings and the
runs are independent tasks, run by ``jobs`` spawned worker processes (default: one per core),
each with single-threaded XLA and BLAS (:data:`WORKER_XLA_FLAGS`, :data:`WORKER_ENV`). A
worker keeps the problems it compiled (an iLQR solver's first step costs 15-30 s of CPU
compiling, measured on this machine), and the scheduler gives a run preferably to a worker that
has its solver (:func:`pick_run`). The results do not depend on ``jobs``: every task is seeded by
the configuration alone, and a model reaches the runs through its saved file whatever the
worker (tests/test_experiments.py compares jobs=1 and jobs=2 field by field, but for the
measured times, :data:`TIMING_FIELDS`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
import shutil
import signal
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from nnilqr import collect, dynamics, logs, plots, report, sim, tracks, vehicles
from nnilqr.baselines import BASELINES, load_params, make_baseline, supports_baseline
from nnilqr.coverage import Coverage, dataset_coverage
from nnilqr.mpc import MPC, Controller, MPCConfig
from nnilqr.reference import Reference
from nnilqr.vehicles.definition import VehicleDef

#: the paper's tracks per vehicle (Table I)
PAPER_TRACKS: dict[str, tuple[str, ...]] = {
    "gem": ("gem-circle", "gem-oval", "gem-snake", "gem-eight", "gem-combination"),
    "warthog": ("warthog-combination",),
}
FORMULATIONS: tuple[str, ...] = ("frenet", "paper")

#: our controller: iLQR-MPC on the MLP trained on simulated driving
NNILQR = "nnilqr"
#: ablation 1: iLQR-MPC on the nominal lag model (no learning)
NOMINAL = "ilqr-nominal"
#: ablation 2: iLQR-MPC on the MLP trained on the real TAMU Warthog log
REAL_LOG = "ilqr-real"
#: controllers built on the iLQR-MPC (run once per formulation)
ILQR_CONTROLLERS: tuple[str, ...] = (NNILQR, NOMINAL, REAL_LOG)
#: every controller ``nnilqr paper`` knows, in report order
CONTROLLERS: tuple[str, ...] = (NNILQR, *BASELINES, NOMINAL, REAL_LOG)
#: the controllers ``nnilqr tune`` writes a ``<controller>.toml`` for (:func:`tuned_settings`)
TUNABLE: tuple[str, ...] = (NNILQR, *BASELINES)


def supports(controller: str, vehicle: str | VehicleDef) -> bool:
    """Whether ``controller`` (:data:`CONTROLLERS`) can drive ``vehicle``: the iLQR ones on
    any vehicle (``ilqr-real`` needs a definition that names a real log), a baseline on the
    vehicles whose command interface it knows (``baselines.supports_baseline``)."""
    vdef = vehicles.get(vehicle)
    if controller in (NNILQR, NOMINAL):
        return True
    if controller == REAL_LOG:
        return vdef.real_log is not None
    return supports_baseline(controller, vdef)


#: the ``formulation`` of a baseline's results row (baselines have no error-state formulation)
NO_FORMULATION = "-"
#: the default selection: ours and every baseline. The ablations cost one more MPC run per
#: track and formulation each (and ``ilqr-real`` a training on the real log), about doubling
#: the MPC time of ``make demo`` (target <= 10 min on 2 cores), so they are opt-in:
#: ``--controllers all`` or ``--controllers nnilqr,ilqr-nominal,ilqr-real``. A baseline run
#: costs little CPU next to an MPC run (no solver), so all of them are in by default.
DEFAULT_CONTROLLERS: tuple[str, ...] = (NNILQR, *BASELINES)


def default_real_data() -> Path:
    """../shared/data/real next to the repository (``NNILQR_REAL_DATA`` overrides)."""
    env = os.environ.get("NNILQR_REAL_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "real"


def parse_controllers(text: str) -> tuple[str, ...]:
    """``"nnilqr,lqr"`` -> ``("nnilqr", "lqr")``; ``"all"`` -> :data:`CONTROLLERS`.

    Raises:
        ValueError: an unknown or repeated name, or an empty list (naming the known ones).
    """
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names == ("all",):
        return CONTROLLERS
    _check_controllers(names, "--controllers")
    return names


def _check_controllers(names: Sequence[str], what: str) -> None:
    if isinstance(names, str) or not names:
        raise ValueError(f"{what} must be a non-empty list of names from {CONTROLLERS}")
    bad = [n for n in names if n not in CONTROLLERS]
    if bad:
        raise ValueError(f"{what}: unknown controller(s) {bad}; known: {', '.join(CONTROLLERS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{what}: a controller is named twice in {list(names)}")


@dataclass(frozen=True)
class PaperConfig:
    """What ``nnilqr paper`` runs.

    Attributes:
        vehicles: which vehicles.
        minutes: simulated joystick driving per vehicle, minutes (the paper: about an hour).
        epochs: training epochs (early stopping may end sooner); also for ``ilqr-real``.
        seed: seeds collection, training, references and runs.
        formulations: error-state formulations the iLQR controllers run (``frenet`` default,
            ``paper``).
        tracks: per vehicle, the tracks to run (default: the paper's).
        iterations: iLQR iterations per MPC step.
        controllers: which controllers (:data:`CONTROLLERS`, module docstring); default
            :data:`DEFAULT_CONTROLLERS` = ``nnilqr`` and every baseline. Each runs on the
            vehicles it supports (:func:`supports`); the others are skipped with a note.
        real_data: folder of the real logs for ``ilqr-real`` (None: :func:`default_real_data`).
        progress: show progress bars.
        sim: sensors, estimator and stopping rules of every run (default ``SimConfig()``).
        jobs: worker processes for the trainings and runs (:func:`paper`); None (default): the
            CPU cores this process may run on (:func:`worker_count`). Results do not depend
            on it.
        mpc_config: a controller settings file (``control_config``: horizon, weights, rate
            penalties) for the iLQR controllers, or None for each vehicle's defaults; its
            formulation is ignored (``formulations`` decides), ``iterations`` wins over it.
        params: a folder of ``nnilqr tune``'s ``<controller>.toml`` files (module docstring,
            "Tuned settings"; :func:`tuned_file`), or None: every controller keeps its
            defaults. Its ``nnilqr.toml`` and ``mpc_config`` exclude each other.
    """

    vehicles: tuple[str, ...] = ("gem", "warthog")
    minutes: float = 60.0
    epochs: int = 200
    seed: int = 0
    formulations: tuple[str, ...] = FORMULATIONS
    tracks: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(PAPER_TRACKS))
    iterations: int = 3
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    real_data: Path | None = None
    progress: bool = True
    jobs: int | None = None
    sim: sim.SimConfig = field(default_factory=sim.SimConfig)
    mpc_config: Path | None = None
    params: Path | None = None

    def __post_init__(self) -> None:
        j = self.jobs
        if j is not None and (isinstance(j, bool) or not isinstance(j, int) or j < 1):
            raise ValueError(f"PaperConfig.jobs must be an integer >= 1 or None, got {j!r}")
        for v in self.vehicles:
            vehicles.get(v)
            if v not in PAPER_TRACKS and not self.tracks.get(v):
                raise ValueError(
                    f"PaperConfig: no tracks for vehicle {v!r} (the paper's tracks are "
                    f"{', '.join(f'{k}: {len(t)}' for k, t in PAPER_TRACKS.items())}); track "
                    "another vehicle with `nnilqr track`"
                )
        if not (np.isfinite(self.minutes) and self.minutes > 0):
            raise ValueError(f"PaperConfig.minutes must be positive, got {self.minutes}")
        if self.epochs < 1:
            raise ValueError(f"PaperConfig.epochs must be >= 1, got {self.epochs}")
        bad = [f for f in self.formulations if f not in FORMULATIONS]
        if bad or not self.formulations:
            raise ValueError(f"PaperConfig.formulations must be from {FORMULATIONS}, got {bad}")
        _check_controllers(self.controllers, "PaperConfig.controllers")
        if self.iterations < 1:
            raise ValueError(f"PaperConfig.iterations must be >= 1, got {self.iterations}")
        if not isinstance(self.sim, sim.SimConfig):
            raise ValueError(f"PaperConfig.sim must be a sim.SimConfig, got {self.sim!r}")
        if self.params is not None and not Path(self.params).is_dir():
            raise ValueError(f"PaperConfig.params: {self.params} is not a folder")

    @classmethod
    def quick(cls, **over: Any) -> PaperConfig:
        """The ``--quick`` run: a few minutes of data, few epochs, one short track each."""
        kw: dict[str, Any] = dict(
            minutes=6.0,
            epochs=40,
            tracks={"gem": ("gem-snake",), "warthog": ("warthog-combination",)},
        )
        kw.update(over)
        return cls(**kw)

    @property
    def workers(self) -> int:
        """``jobs``, or the number of CPU cores when it is None."""
        return worker_count(self.jobs)

    def controllers_for(self, vehicle: str) -> tuple[str, ...]:
        """The selected controllers that ``vehicle`` supports, in selection order."""
        return tuple(c for c in self.controllers if supports(c, vehicle))


# ---------------------------------------------------------------------------- training
def train_on_simulated_driving(
    vehicle: str,
    minutes: float,
    seed: int,
    epochs: int,
    *,
    plant: Any = None,
    progress: bool = True,
    timings: dict[str, float] | None = None,
) -> tuple[dynamics.MLPModel, dynamics.TrainSummary, logs.Log]:
    """Drive the vehicle's plant with a simulated joystick for ``minutes`` and fit the MLP
    (its training coverage, ``coverage.dataset_coverage``, in the model's ``coverage``
    metadata: the MPC scores every step against it).

    Args:
        timings: when given, receives the wall seconds of the two phases, ``"collect_s"``
            (driving the plant, building the log) and ``"train_s"`` (the fit).

    Returns:
        ``(model, training summary, the collected log)``.
    """
    vdef = vehicles.get(vehicle)
    t0 = time.perf_counter()
    plant = vdef.plant()[0] if plant is None else plant
    rec = collect.drive(plant, vdef.joystick(plant), minutes, seed, progress=progress)
    log = collect.record_to_log(
        rec,
        vdef.log_channels,
        source=f"simulated joystick driving, {vdef.name}, {minutes:g} min, seed {seed}",
        meta={"vehicle": vdef.name, "seed": seed, "minutes": minutes},
    )
    ds = logs.to_dataset(log, vdef.spec.state_names, vdef.spec.control_names)
    t1 = time.perf_counter()
    model, summary = dynamics.fit(
        ds.x,
        ds.u,
        ds.x_next,
        ds.segment,
        state_names=ds.state_names,
        control_names=ds.control_names,
        dt=ds.dt,
        config=dynamics.FitConfig(epochs=epochs, seed=seed),
        provenance={"source": log.source},
        progress=progress,
    )
    model = model.replace_metadata(coverage=dataset_coverage(ds).to_dict())
    if timings is not None:
        timings["collect_s"] = t1 - t0
        timings["train_s"] = time.perf_counter() - t1
    return model, summary, log


def real_log(vehicle: str | VehicleDef, real_data: str | Path | None = None) -> Path:
    """The vehicle's real driving log (``VehicleDef.real_log``) under ``real_data``.

    Raises:
        FileNotFoundError: the folder or the log is absent (naming the path), or the vehicle
            names no real log.
    """
    vdef = vehicles.get(vehicle)
    if vdef.real_log is None:
        raise FileNotFoundError(f"the {vdef.name} definition names no real log")
    root = default_real_data() if real_data is None else Path(real_data)
    if not root.is_dir():
        raise FileNotFoundError(f"real-data folder {root} not found (../shared is absent?)")
    found = sorted(root.glob(vdef.real_log))
    if not found:
        raise FileNotFoundError(f"no {vdef.real_log} under {root}")
    return found[-1]


def train_on_real_log(
    vehicle: str | VehicleDef, path: str | Path, seed: int, epochs: int, *, progress: bool = True
) -> tuple[dynamics.MLPModel, dynamics.TrainSummary, logs.Dataset, list[logs.CleaningReport]]:
    """Fit the vehicle's MLP on a real log (the ``ilqr-real`` ablation).

    The log is read, cleaned and paired by ``logs.load_dataset`` in the vehicle's layout
    (``VehicleDef.log_format``, detected when ``"auto"``; its cleaning report says what was
    removed) and fitted with the same ``dynamics.FitConfig`` as the simulated data, but for the
    epochs and seed; its training coverage goes into the model's ``coverage`` metadata.

    Returns:
        ``(model, training summary, the dataset, the cleaning reports)``.
    """
    vdef = vehicles.get(vehicle)
    spec = vdef.spec
    ds, reports = logs.load_dataset(
        [Path(path)], vdef.log_format, spec.state_names, spec.control_names, spec.dt
    )
    model, summary = dynamics.fit(
        ds.x,
        ds.u,
        ds.x_next,
        ds.segment,
        state_names=ds.state_names,
        control_names=ds.control_names,
        dt=ds.dt,
        t=ds.t,
        config=dynamics.FitConfig(epochs=epochs, seed=seed),
        provenance={"source": str(path), "format": vdef.log_format, "pairs": len(ds)},
        progress=progress,
    )
    model = model.replace_metadata(coverage=dataset_coverage(ds).to_dict())
    return model, summary, ds, reports


def make_mpc(
    vehicle: str | VehicleDef,
    model: dynamics.MLPModel | None,
    reference: Reference,
    formulation: str = "frenet",
    *,
    iterations: int = 3,
    cache: dict[Any, Any] | None = None,
    controller: str = NNILQR,
    config: MPCConfig | None = None,
    weights: Any = None,
    ensemble: Sequence[dynamics.MLPModel] | None = None,
) -> MPC:
    """The iLQR-MPC ``controller`` (one of :data:`ILQR_CONTROLLERS`) of ``vehicle`` tracking
    ``reference``.

    Args:
        vehicle: a vehicle name, file or definition (``vehicles.get``).
        model: the learned model (``nnilqr``: trained on simulated driving; ``ilqr-real``: on
            the real log); unused (may be None) for ``ilqr-nominal``.
        iterations: iLQR iterations per step (ignored when ``config`` is given).
        cache: reuses problems (and so compiled solvers) across tracks, keyed by what
            builds them: vehicle, controller, formulation, window points, ``weights`` and
            the model (the same object).
        config: the receding-horizon settings (default: the vehicle's horizon, ``iterations``).
        weights: cost weights (``TrackingWeights``; default the vehicle's).
        ensemble: the model file's ensemble members (``dynamics.load_ensemble``, member 0 =
            ``model``); with two or more the MPC records their predictive spread per step
            (``MPC``'s ``ensemble``). Unused for ``ilqr-nominal``.

    Raises:
        ValueError: unknown controller, or a learned controller without a model.
    """
    if controller not in ILQR_CONTROLLERS:
        raise ValueError(f"make_mpc: {controller!r} is not one of {ILQR_CONTROLLERS}")
    vdef = vehicles.get(vehicle)
    if config is None:
        config = MPCConfig(horizon=vdef.default_horizon, iterations=iterations)
    # everything the problem is built from: a cached problem of other weights, window or
    # model is another problem (the model by identity, kept alive in the entry)
    key = (vdef.name, controller, formulation, config.window_points, weights,
           None if controller == NOMINAL or model is None else id(model))  # fmt: skip
    try:
        hash(key)
    except TypeError:  # weights that cannot be a key: no reuse
        cache = None
    hit = cache.get(key) if cache is not None else None
    if hit is not None and (controller == NOMINAL or hit[2] is model):
        problem, params = hit[0], hit[1]
    else:
        if controller == NOMINAL:
            problem, params = vdef.nominal_problem(config.window_points, formulation, weights)
        else:
            if model is None:
                raise ValueError(f"make_mpc: controller {controller!r} needs a learned model")
            problem, params = vdef.tracking_problem(
                model, config.window_points, formulation, weights
            )
        if cache is not None:
            cache[key] = (problem, params, None if controller == NOMINAL else model)
    coverage = None
    if controller != NOMINAL and model is not None and "coverage" in model.metadata:
        coverage = Coverage.from_dict(model.metadata["coverage"])
    members = None if controller == NOMINAL else ensemble
    return MPC(
        problem, params, reference, vdef.spec, config, name=controller, coverage=coverage,
        ensemble=members,
    )  # fmt: skip


def make_controller(
    name: str,
    vehicle: str | VehicleDef,
    reference: Reference,
    *,
    model: dynamics.MLPModel | None = None,
    formulation: str = "frenet",
    iterations: int = 3,
    cache: dict[Any, Any] | None = None,
    config: MPCConfig | None = None,
    weights: Any = None,
    params: Any = None,
    ensemble: Sequence[dynamics.MLPModel] | None = None,
) -> Controller:
    """Any controller of :data:`CONTROLLERS` for ``vehicle`` on ``reference``: an iLQR-MPC
    (:func:`make_mpc`; ``model``, ``formulation``, ``config``, ``weights`` and ``ensemble``
    apply) or a baseline (``baselines.make_baseline`` with ``params``, its parameter
    dataclass, e.g. from ``baselines.load_params``; None: its tuned defaults; the MPC's
    arguments are ignored).

    Raises:
        ValueError: unknown name, or a controller the vehicle does not support.
    """
    _check_controllers((name,), "controller")
    vdef = vehicles.get(vehicle)
    if not supports(name, vdef):
        able = [c for c in CONTROLLERS if supports(c, vdef)]
        raise ValueError(
            f"controller {name!r} is not available for the {vdef.name} "
            f"({vdef.command_interface} commands; it takes {', '.join(able)})"
        )
    if name in ILQR_CONTROLLERS:
        return make_mpc(
            vdef,
            model,
            reference,
            formulation,
            iterations=iterations,
            cache=cache,
            controller=name,
            config=config,
            weights=weights,
            ensemble=ensemble,
        )
    return make_baseline(name, vdef, reference, params=params)


def tuned_file(directory: str | Path, vehicle: str | VehicleDef, controller: str) -> Path | None:
    """``nnilqr tune``'s file for ``controller`` on ``vehicle`` in ``directory``:
    ``<directory>/<vehicle>/<controller>.toml`` if it exists, else ``<directory>/<controller>
    .toml`` unless its ``vehicle`` key names another vehicle (that file is the other
    vehicle's), else None (the controller keeps its defaults)."""
    vdef = vehicles.get(vehicle)
    folder = Path(directory)
    own = folder / vdef.name / f"{controller}.toml"
    if own.is_file():
        return own
    flat = folder / f"{controller}.toml"
    if not flat.is_file():
        return None
    try:
        named = tomllib.loads(flat.read_text()).get("vehicle", vdef.name)
    except tomllib.TOMLDecodeError:
        return flat  # the reader names the syntax error
    return flat if named == vdef.name else None


def tuned_settings(
    directory: str | Path | None,
    vehicle: str | VehicleDef,
    controller: str,
    overrides: dict[str, Any] | None = None,
) -> tuple[Any, str]:
    """The tuned settings of ``controller`` on ``vehicle`` from ``directory``
    (:func:`tuned_file`) and where they came from: ``(settings, source)``, ``settings`` a
    baseline's parameter dataclass (``baselines.load_params``), ``nnilqr``'s
    ``control_config.ControllerConfig`` (updated by ``overrides``, flat keys such as
    ``"mpc.iterations"``), or None (no file, or a controller ``nnilqr tune`` does not tune:
    its defaults); ``source`` the file's path or ``"defaults"``.

    Raises:
        ValueError: a bad file (naming it and the key).
    """
    if directory is None or controller not in TUNABLE:
        return None, "defaults"
    path = tuned_file(directory, vehicle, controller)
    if path is None:
        return None, "defaults"
    if controller == NNILQR:
        from nnilqr.control_config import effective

        return effective(vehicles.get(vehicle), path, overrides), str(path)
    return load_params(controller, vehicle, path), str(path)


def run_dir(out: Path, vehicle: str, track: str, controller: str, formulation: str) -> Path:
    """Where a run's log, metrics and figures go (module docstring, "Output layout")."""
    base = Path(out) / vehicle / track
    if controller == NNILQR:
        return base / formulation
    if controller in ILQR_CONTROLLERS:
        return base / f"{controller}-{formulation}"
    return base / controller


def run_label(controller: str, formulation: str) -> str:
    """A run's short name in figures and reports: ``"nnilqr (frenet)"``, ``"lqr"``."""
    return controller if formulation == NO_FORMULATION else f"{controller} ({formulation})"


def run_track(
    vehicle: str | VehicleDef,
    controller: Controller,
    reference: Reference,
    *,
    seed: int = 0,
    out_dir: Path | None = None,
    label: str = "",
    plant: Any = None,
    sim_config: sim.SimConfig | None = None,
    progress: bool = False,
) -> tuple[sim.RunResult, list[Path]]:
    """One closed-loop run; with ``out_dir`` also its log (Parquet) and figures."""
    vdef = vehicles.get(vehicle)
    plant = vdef.plant()[0] if plant is None else plant
    result = sim.run(
        plant,
        controller,
        reference,
        vdef.spec.state_names,
        seed=seed,
        config=sim.SimConfig() if sim_config is None else sim_config,
        progress=progress,
        label=label,
    )
    figs: list[Path] = []
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        result.save(out_dir / "log.parquet")
        (out_dir / "metrics.json").write_text(
            json.dumps(
                result.metrics.to_dict()
                | {"completed": result.completed, "reason": result.reason, "detail": result.detail},
                indent=2,
            )
        )
        tab = reference.table(max(reference.length / 3000, 0.05))
        spec = vdef.spec
        speed_cmd = "v_cmd" if "v_cmd" in spec.control_names else None
        figs = [
            plots.plot_path(result.log, tab.x, tab.y, out_dir / "path.png", title=label),
            plots.plot_speed(result.log, out_dir / "speed.png", speed_command=speed_cmd),
            plots.plot_commands(
                result.log,
                spec.control_names,
                spec.control_units,
                spec.lower,
                spec.upper,
                out_dir / "commands.png",
            ),
        ]
    return result, figs


def run_row(
    vehicle: str,
    track: str,
    formulation: str,
    result: sim.RunResult,
    controller: str = NNILQR,
) -> dict[str, Any]:
    """A results.json ``runs`` row (``formulation`` is :data:`NO_FORMULATION` for a
    baseline)."""
    row: dict[str, Any] = {
        "vehicle": vehicle,
        "track": track,
        "formulation": formulation,
        "controller": controller,
        "completed": bool(result.completed),
        "reason": result.reason,
        "out_of_bounds_commands": int(result.out_of_bounds),
        "duration_s": float(result.log["t"].iloc[-1]),
    }
    row.update(result.metrics.to_dict())
    return row


def plot_overlay(
    runs: Sequence[tuple[str, sim.RunResult]], reference: Reference, out: Path, title: str
) -> Path:
    """Every controller's TRUE path on one track over its reference, one figure (GPS fixes
    left out: each run's own path figure has them); ``runs`` is ``[(label, result)]``."""
    tab = reference.table(max(reference.length / 3000, 0.05))
    first_label, first = runs[0]
    log = first.log.drop(columns=["x_meas", "y_meas"], errors="ignore")
    others = [(label, r.log) for label, r in runs[1:]]
    return plots.plot_path(
        log, tab.x, tab.y, out, title=f"{title}: {first_label} (solid) and others", others=others
    )


# ---------------------------------------------------------------------------- the paper run
#: XLA flags of a worker process: one thread, so ``jobs`` workers share the cores without
#: oversubscription (appended to the parent's ``XLA_FLAGS``)
WORKER_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: environment of a worker process besides XLA_FLAGS: single-threaded BLAS (numpy, scipy)
WORKER_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
#: results.json ``runs`` fields that are measured times, not results (they differ from run to
#: run of the same configuration; every other field is reproducible for a seed, whatever
#: ``jobs``)
TIMING_FIELDS: tuple[str, ...] = (
    "wall_s",
    "cpu_s",
    "solve_ms_p50",
    "solve_ms_p99",
    "solve_ms_max",
    "compile_ms",
)


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of :func:`paper`: a controller (and formulation) on a track.

    Attributes:
        vehicle, track, controller: what runs.
        formulation: the iLQR error-state formulation, :data:`NO_FORMULATION` for a baseline.
        index: its place in the serial order (results.json lists runs in that order).
    """

    vehicle: str
    track: str
    controller: str
    formulation: str
    index: int

    @property
    def name(self) -> str:
        """``"nnilqr (frenet)"``, ``"lqr"`` (:func:`run_label`)."""
        return run_label(self.controller, self.formulation)

    @property
    def label(self) -> str:
        """``"gem-snake: nnilqr (frenet)"``."""
        return f"{self.track}: {self.name}"

    @property
    def problem(self) -> tuple[str, str, str] | None:
        """The tracking problem (so the compiled solver) it needs, None for a baseline: the
        key of :func:`make_mpc`'s cache."""
        if self.controller in ILQR_CONTROLLERS:
            return (self.vehicle, self.controller, self.formulation)
        return None


def plan_runs(config: PaperConfig, chosen: dict[str, tuple[str, ...]]) -> list[RunSpec]:
    """Every run of ``config`` in the serial order (vehicle, track, controller, formulation),
    ``chosen`` giving each vehicle's runnable controllers."""
    specs: list[RunSpec] = []
    for vehicle in config.vehicles:
        for track in config.tracks.get(vehicle, ()):
            for controller in chosen.get(vehicle, ()):
                forms = config.formulations if controller in ILQR_CONTROLLERS else (NO_FORMULATION,)
                for formulation in forms:
                    specs.append(RunSpec(vehicle, track, controller, formulation, len(specs)))
    return specs


@dataclass(frozen=True)
class _TrainJob:
    vehicle: str
    kind: str  # NNILQR (simulated driving) or REAL_LOG
    path: Path  # where the model is saved
    real_log: Path | None = None


@dataclass
class _WorkerState:
    """What a worker process keeps between its tasks: tracking problems (so compiled solvers,
    :func:`make_mpc`'s cache) and loaded models, by file."""

    problems: dict[tuple[str, ...], Any] = field(default_factory=dict)
    models: dict[str, tuple[dynamics.MLPModel, ...]] = field(default_factory=dict)


def worker_count(jobs: int | None) -> int:
    """Worker processes of a pool: ``jobs``, or when it is None the CPU cores this process may
    run on (its affinity, as a container or ``taskset`` limits it; ``os.cpu_count()`` where
    the platform has no affinity)."""
    if jobs is not None:
        return jobs
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # no sched_getaffinity (macOS, Windows)
        return max(os.cpu_count() or 1, 1)


#: the worker's state; set in worker processes only (:func:`_worker_init`)
_WORKER: _WorkerState | None = None


def _worker_init() -> None:
    global _WORKER
    _WORKER = _WorkerState()
    ignore_interrupt()


def ignore_interrupt() -> None:
    """In a worker process: ignore SIGINT. Ctrl-C reaches every process of the terminal's
    group; the parent handles it (stops the workers, one line), so no worker prints a
    ``KeyboardInterrupt`` traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def interrupts_ignored() -> Iterator[None]:
    """SIGINT ignored while worker processes are spawned inside (a pool spawns them in
    ``submit``): a spawned process inherits the ignored signal and Python keeps it ignored, so
    a worker never prints a ``KeyboardInterrupt`` traceback, even while it is still importing
    (before its initializer runs :func:`ignore_interrupt`). A Ctrl-C inside is lost; the
    parent's handler is restored after. Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's workers at once, running tasks included (after Ctrl-C or a failure)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    # the executor's management thread, taken before shutdown forgets it (shutdown drops its
    # reference even without waiting, so a second shutdown would not join it)
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=5)
    # let the management thread see its workers gone and close its wake-up pipe now: still
    # running at the interpreter's exit, it races the exit hook, which then writes to the
    # closed pipe and prints an "Exception ignored" traceback after the one-line message
    if manager is not None and manager.is_alive():
        manager.join(timeout=10)
    pool.shutdown(wait=True, cancel_futures=True)


def _worker_ready() -> int:
    """A no-op task that makes the pool start its process (under the worker environment)."""
    return os.getpid()


def start_pool(jobs: int) -> ProcessPoolExecutor:
    """A spawned pool of ``jobs`` workers, started now: under the worker environment
    (:func:`_worker_environment`; a pool spawns its processes only as tasks are submitted, so
    each worker is made to start here, before the environment is restored) and ignoring
    Ctrl-C (:func:`interrupts_ignored`). A worker that cannot start raises here."""
    ctx = multiprocessing.get_context("spawn")  # JAX is not fork-safe
    with _worker_environment(), interrupts_ignored():
        pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init)
        started = [pool.submit(_worker_ready) for _ in range(jobs)]
    try:
        for f in started:
            f.result()
    except BaseException:
        stop_pool(pool)
        raise
    return pool


def _train_job(job: _TrainJob, config: PaperConfig) -> dict[str, Any]:
    """Worker task: train one model, save it to ``job.path``; returns its summary and times."""
    t0, c0 = time.perf_counter(), time.process_time()
    if job.kind == NNILQR:
        phases: dict[str, float] = {}
        model, summary, _ = train_on_simulated_driving(
            job.vehicle,
            config.minutes,
            config.seed,
            config.epochs,
            progress=False,
            timings=phases,
        )
        text = f"{summary.epochs_run} epochs, best validation loss {summary.best_val_loss:.3g}"
    else:
        assert job.real_log is not None
        t1 = time.perf_counter()
        model, summary, ds, reports = train_on_real_log(
            job.vehicle, job.real_log, config.seed, config.epochs, progress=False
        )
        phases = {"train_s": time.perf_counter() - t1}
        read = sum(r.rows_read for r in reports)
        kept = sum(r.rows_kept for r in reports)
        text = (
            f"real log {job.real_log.name}: {read} rows read, {kept} kept by the cleaning, "
            f"{len(ds)} pairs; {summary.epochs_run} epochs, best validation loss "
            f"{summary.best_val_loss:.3g}"
        )
    dynamics.save(model, job.path)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"text": text, "wall_s": wall, "cpu_s": cpu, **phases}


def _run_job(
    spec: RunSpec,
    reference: Reference,
    model_path: Path | None,
    config: PaperConfig,
    out: Path,
    tuned: Any = None,
) -> tuple[dict[str, Any], list[Path], sim.RunResult]:
    """Worker task: one closed-loop run with its log and figures (:func:`run_track`);
    returns ``(results row, figures, result)``. ``tuned``: the controller's settings from
    :func:`tuned_settings`, or None. The worker's problem cache serves every run of the same
    vehicle, controller and formulation, so each worker compiles a solver once."""
    state = _WORKER if _WORKER is not None else _WorkerState()
    t0, c0 = time.perf_counter(), time.process_time()
    model, members = None, None
    if model_path is not None:
        key = str(model_path)
        if key not in state.models:  # every member: the MPC reports their spread (K > 1)
            state.models[key] = dynamics.load_ensemble(model_path)
        members = state.models[key]
        model = members[0]
    mpc_config, weights = None, None
    if config.mpc_config is not None:
        from nnilqr.control_config import effective

        cc = effective(vehicles.get(spec.vehicle), config.mpc_config,
                       {"mpc.iterations": config.iterations})  # fmt: skip
        mpc_config, weights = cc.mpc, cc.weights
    params = None
    if tuned is not None and spec.controller == NNILQR:
        mpc_config = dataclasses.replace(tuned.mpc, iterations=config.iterations)
        weights = tuned.weights
    elif tuned is not None:
        params = tuned
    ctrl = make_controller(
        spec.controller,
        spec.vehicle,
        reference,
        model=model,
        ensemble=members,
        formulation=spec.formulation,
        iterations=config.iterations,
        cache=state.problems,
        config=mpc_config,
        weights=weights,
        params=params,
    )
    result, figs = run_track(
        spec.vehicle,
        ctrl,
        reference,
        seed=config.seed,
        out_dir=run_dir(out, spec.vehicle, spec.track, spec.controller, spec.formulation),
        label=spec.label,
        sim_config=config.sim,
    )
    row = run_row(spec.vehicle, spec.track, spec.formulation, result, spec.controller)
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0
    return row, figs, result


@contextlib.contextmanager
def _worker_environment() -> Any:
    """Set the worker environment (:data:`WORKER_XLA_FLAGS`, :data:`WORKER_ENV`) in this
    process while workers start (a spawned process inherits it), then restore it."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} {WORKER_XLA_FLAGS}".strip()
    new = {"XLA_FLAGS": flags, **WORKER_ENV}
    old = {k: os.environ.get(k) for k in new}
    os.environ.update(new)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _Slot:
    """One worker process (a one-process pool, so the scheduler chooses which worker runs a
    task) and the problems it has compiled."""

    def __init__(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # JAX is not fork-safe
        self.pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=_worker_init)
        self.problems: set[tuple[str, str, str]] = set()
        self.future: Future[Any] | None = None
        self.task: Any = None


def pick_run(
    ready: Sequence[RunSpec], own: set[tuple[str, str, str]], compiled: set[tuple[str, str, str]]
) -> RunSpec:
    """The next run for a free worker that has compiled the problems ``own`` (all workers
    together: ``compiled``): an iLQR run whose solver it has, or one no worker has compiled,
    before one another worker already compiled (a second compilation, only to keep a worker
    busy); among those the long ones first (iLQR before baselines), then in the serial order.
    """

    def rank(spec: RunSpec) -> tuple[int, int, int]:
        p = spec.problem
        duplicate = p is not None and p not in own and p in compiled
        return (int(duplicate), 0 if p is not None else 1, spec.index)

    if not ready:
        raise ValueError("pick_run: no run is ready")
    return min(ready, key=rank)


def _progress_bar(console: Console, enabled: bool) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=not enabled,
    )


def _paper_into(
    out_dir: str | Path,
    config: PaperConfig = PaperConfig(),
    console: Console | None = None,
    on_run: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the paper's experiments (module docstring) into ``out_dir`` (:func:`paper` gives it
    a temporary folder and renames it at the end).

    Writes ``results.json``, ``table.md`` (Table I and the controller comparison),
    ``report.html``, per vehicle the model(s), per run the run log, metrics and figures
    (:func:`run_dir`) and per track the overlay of every controller's path. Returns the
    results dictionary (``runs``, ``paper``, ``comparison``, ``notes``, ``timings``).

    Parallelism: the trainings and the runs are tasks for ``config.jobs`` worker processes
    (spawned, JAX single-threaded in each, :data:`WORKER_XLA_FLAGS`); a vehicle's iLQR runs
    start when its model is saved, the baselines at once. Each worker keeps its compiled
    solvers, and a run goes preferably to a worker that has compiled its problem (:func:`pick_run`),
    so a solver is compiled once per worker at most. Every task is seeded by the
    configuration alone, so the results (all but :data:`TIMING_FIELDS`) do not depend on
    ``jobs`` or on which worker ran what; ``runs`` is in the serial order. ``on_run`` is
    called with each row as its run completes (completion order).

    ``timings`` (wall seconds): ``workers_start_s``; per vehicle ``<v>_collect_s``,
    ``<v>_train_s`` (and ``<v>_train_real_s``), ``<v>_collect_train_s`` (their sum, the
    task's time); ``collect_s``, ``train_s`` (summed over vehicles), ``runs_s`` (the runs'
    ``wall_s`` summed: worker time), ``models_s`` (start to the last model saved), ``runs_
    wall_s`` (first run started to last run done; the runs overlap the trainings),
    ``report_s`` (overlays, tables, HTML), ``total_s``; and ``jobs``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    console = console or Console()
    timings: dict[str, float] = {"jobs": config.workers}
    notes: list[str] = []
    t_all = time.perf_counter()
    chosen: dict[str, tuple[str, ...]] = {}
    train_jobs: list[_TrainJob] = []
    for vehicle in config.vehicles:
        picked = config.controllers_for(vehicle)
        skipped = [c for c in config.controllers if c not in picked]
        if skipped:
            note = f"{vehicle}: {', '.join(skipped)} not defined for this vehicle, skipped"
            console.print(f"[yellow]note:[/] {note}")
            notes.append(note)
        runnable = list(picked)
        if NNILQR in picked:
            train_jobs.append(_TrainJob(vehicle, NNILQR, out / vehicle / "model.npz"))
        if REAL_LOG in picked:
            try:
                path = real_log(vehicle, config.real_data)
            except FileNotFoundError as err:
                note = f"{vehicle}: {REAL_LOG} skipped: {err}"
                console.print(f"[yellow]note:[/] {note}")
                notes.append(note)
                runnable.remove(REAL_LOG)
            else:
                model_path = out / vehicle / "model-real.npz"
                train_jobs.append(_TrainJob(vehicle, REAL_LOG, model_path, path))
        chosen[vehicle] = tuple(runnable)
    tuned: dict[tuple[str, str], Any] = {}
    if config.params is not None:
        for vehicle, names in chosen.items():
            for name in names:
                if name not in TUNABLE:
                    continue
                settings, source = tuned_settings(config.params, vehicle, name)
                if settings is not None and name == NNILQR and config.mpc_config is not None:
                    raise ValueError(
                        f"paper: both --mpc-config {config.mpc_config} and {source} set the "
                        f"{NNILQR} controller's settings on the {vehicle}: pass one of them"
                    )
                tuned[(vehicle, name)] = settings
                note = f"{vehicle}: {name} parameters: {source}"
                console.print(f"[yellow]note:[/] {note}", soft_wrap=True)
                notes.append(note)
    specs = plan_runs(config, chosen)
    model_paths = {(j.vehicle, j.kind): j.path for j in train_jobs}
    # a baseline needs no model: ready at once; an iLQR run when its model is saved
    waiting = [s for s in specs if (s.vehicle, s.controller) in model_paths]
    ready = [s for s in specs if (s.vehicle, s.controller) not in model_paths]
    trained: set[tuple[str, str]] = set()
    references: dict[tuple[str, str], Reference] = {}
    outcomes: dict[int, tuple[dict[str, Any], list[Path], sim.RunResult]] = {}
    queue: list[Any] = list(train_jobs)  # trainings first (they gate the iLQR runs)
    t_runs0 = t_runs1 = math.nan
    slots: list[_Slot] = []
    try:
        with _progress_bar(console, config.progress) as bar:
            n_tasks = len(train_jobs) + len(specs)
            if n_tasks:
                t0 = time.perf_counter()
                with _worker_environment():
                    slots = [_Slot() for _ in range(min(config.workers, n_tasks))]
                    with interrupts_ignored():  # the workers are spawned by these submits
                        started = [slot.pool.submit(_worker_ready) for slot in slots]
                    for f in started:
                        f.result()  # a worker that cannot start raises here
                timings["workers_start_s"] = time.perf_counter() - t0
            bar_train = bar.add_task("collect + train", total=len(train_jobs))
            bar_runs = bar.add_task("closed-loop runs", total=len(specs))
            for job in train_jobs:
                console.print(
                    f"[bold]{job.vehicle}[/]: "
                    + (
                        f"{config.minutes:g} min of simulated joystick driving, then training"
                        if job.kind == NNILQR
                        else f"training on the real log {job.real_log}"
                    )
                )
            while queue or ready or waiting or any(s.future for s in slots):
                for slot in slots:
                    if slot.future is not None:
                        continue
                    if queue:
                        job = queue.pop(0)
                        slot.task = job
                        slot.future = slot.pool.submit(_train_job, job, config)
                    elif ready:
                        compiled = set().union(*(s.problems for s in slots))
                        spec = pick_run(ready, slot.problems, compiled)
                        ready.remove(spec)
                        key = (spec.vehicle, spec.track)
                        if key not in references:
                            references[key] = tracks.load_reference(
                                spec.track, vehicle=spec.vehicle, seed=config.seed
                            )
                        if spec.problem is not None:
                            slot.problems.add(spec.problem)
                        if math.isnan(t_runs0):
                            t_runs0 = time.perf_counter()
                        slot.task = spec
                        slot.future = slot.pool.submit(
                            _run_job,
                            spec,
                            references[key],
                            model_paths.get((spec.vehicle, spec.controller)),
                            config,
                            out,
                            tuned.get((spec.vehicle, spec.controller)),
                        )
                busy = [s.future for s in slots if s.future is not None]
                if not busy:
                    raise RuntimeError(f"paper: runs wait for a model never trained: {waiting}")
                wait(busy, return_when=FIRST_COMPLETED)
                for slot in slots:
                    if slot.future is None or not slot.future.done():
                        continue
                    task, res = slot.task, slot.future.result()
                    slot.future = slot.task = None
                    if isinstance(task, _TrainJob):
                        v = task.vehicle
                        if task.kind == NNILQR:
                            timings[f"{v}_collect_s"] = res["collect_s"]
                            timings[f"{v}_train_s"] = res["train_s"]
                            timings[f"{v}_collect_train_s"] = res["wall_s"]
                            timings[f"{v}_collect_train_cpu_s"] = res["cpu_s"]
                        else:
                            timings[f"{v}_train_real_s"] = res["wall_s"]
                            timings[f"{v}_train_real_cpu_s"] = res["cpu_s"]
                        timings["models_s"] = time.perf_counter() - t_all
                        console.print(f"  {v} {task.kind}: trained: {res['text']}")
                        bar.advance(bar_train)
                        trained.add((v, task.kind))
                        now = [s for s in waiting if (s.vehicle, s.controller) in trained]
                        waiting = [s for s in waiting if s not in now]
                        ready.extend(now)
                        continue
                    row, figs, result = res
                    outcomes[task.index] = res
                    t_runs1 = time.perf_counter()
                    bar.advance(bar_runs)
                    if on_run is not None:
                        on_run(row)
                    console.print(
                        f"  {row['vehicle']} {task.label}: "
                        f"{'completed' if row['completed'] else row['reason']}, "
                        f"ACE {row['ace']:.2f} m (GPS {row['ace_measured']:.2f}), MCE "
                        f"{row['mce']:.2f} m, AVE {row['ave']:.2f} m/s, solve p50 "
                        f"{row['solve_ms_p50']:.1f} ms ({row['wall_s']:.0f} s)"
                    )
    except BaseException:  # Ctrl-C or a failed task: stop the workers now, running tasks too
        for slot in slots:
            stop_pool(slot.pool)
        raise
    for slot in slots:
        slot.pool.shutdown(wait=True, cancel_futures=True)
    t_report = time.perf_counter()
    rows: list[dict[str, Any]] = []
    figures: dict[str, Sequence[Path]] = {}
    overlays: dict[str, Path] = {}
    by_track: dict[tuple[str, str], list[tuple[str, sim.RunResult]]] = {}
    for spec in specs:
        row, figs, result = outcomes[spec.index]
        rows.append(row)
        figures[f"{spec.vehicle} {spec.label}"] = figs
        by_track.setdefault((spec.vehicle, spec.track), []).append((spec.name, result))
    for (vehicle, track), track_runs in by_track.items():
        overlays[f"{vehicle} {track}"] = plot_overlay(
            track_runs,
            references[(vehicle, track)],
            out / vehicle / track / "paths.png",
            f"{vehicle} {track}",
        )
    paths = report.write_results(rows, out, notes=notes)
    report.write_html(rows, figures, out, overlays=overlays, notes=notes)
    t_end = time.perf_counter()
    timings["collect_s"] = sum(timings.get(f"{v}_collect_s", 0.0) for v in config.vehicles)
    timings["train_s"] = sum(
        timings.get(f"{v}_{k}", 0.0) for v in config.vehicles for k in ("train_s", "train_real_s")
    )
    timings["runs_s"] = sum(r["wall_s"] for r in rows)
    timings["runs_cpu_s"] = sum(r["cpu_s"] for r in rows)
    timings["runs_wall_s"] = 0.0 if math.isnan(t_runs0) else t_runs1 - t_runs0
    timings["report_s"] = t_end - t_report
    timings["total_s"] = t_end - t_all
    results = json.loads(paths["results"].read_text())
    results["timings"] = timings
    paths["results"].write_text(json.dumps(results, indent=2) + "\n")
    return results


def paper(
    out_dir: str | Path,
    config: PaperConfig = PaperConfig(),
    console: Console | None = None,
    on_run: Callable[[dict[str, Any]], None] | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Run the paper's experiments (module docstring) into the new folder ``out_dir``: all of
    ``results.json``, ``table.md``, ``report.html``, the models, the run logs, metrics and
    figures (:func:`run_dir`) and the overlays, or nothing.

    Everything is written to a temporary folder beside ``out_dir`` that is renamed to it at the
    end; an interrupted or failed run (Ctrl-C: the workers are stopped at once) removes it and
    leaves ``out_dir`` as it was. With ``force`` an existing ``out_dir`` is replaced (only once
    the new one is complete). Returns the results dictionary (``runs``, ``paper``,
    ``comparison``, ``notes``, ``timings``; :func:`_paper_into` has the details).

    Raises:
        FileExistsError: ``out_dir`` exists, is not empty, and ``force`` is False.
    """
    final = Path(out_dir)
    if final.exists() and not final.is_dir():
        raise FileExistsError(f"{final} exists and is not a folder")
    if final.is_dir() and any(final.iterdir()) and not force:
        raise FileExistsError(f"{final} exists and is not empty: pass --force to replace it")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
    try:
        results = _paper_into(tmp, config, console, on_run)
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".old", dir=final.parent))
            old.rmdir()
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return results
