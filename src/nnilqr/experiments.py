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
  NOMINAL model of the velocity states with first-order actuator lags
  (:class:`GemNominal`, :class:`WarthogNominal`); once per formulation.
- ``"ilqr-real"`` -- ablation 2 (Warthog only), and issue 6's sim-to-real gap: the same
  iLQR-MPC on an MLP trained on the REAL TAMU Warthog log (``warthog_tamu/
  warthog_dynamics_data__*.csv`` under the real-data folder, :func:`train_on_real_warthog_log`)
  instead of simulated driving, run on the same (TAMU-calibrated) plant. When the real-data
  folder is absent it is skipped with a printed note (and a ``notes`` entry in results.json).

A controller a vehicle does not support (Stanley on the skid-steer Warthog, ``ilqr-real`` on
the GEM) is skipped for that vehicle with a note.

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
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from nnilqr import collect, dynamics, logs, plots, report, sim, tracks
from nnilqr.baselines import BASELINES, SUPPORTED, make_baseline
from nnilqr.mpc import MPC, Controller, MPCConfig
from nnilqr.reference import Reference
from nnilqr.vehicles import gem as gem_vehicle
from nnilqr.vehicles import get as get_vehicle
from nnilqr.vehicles import warthog as warthog_vehicle
from nnilqr.vehicles.tracking import TrackingProblem, gem_problem, warthog_problem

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
#: vehicles each controller supports
CONTROLLER_VEHICLES: dict[str, tuple[str, ...]] = {
    NNILQR: ("gem", "warthog"),
    NOMINAL: ("gem", "warthog"),
    REAL_LOG: ("warthog",),
    **SUPPORTED,
}
#: the ``formulation`` of a baseline's results row (baselines have no error-state formulation)
NO_FORMULATION = "-"
#: the default selection: ours and every baseline. The ablations cost one more MPC run per
#: track and formulation each (and ``ilqr-real`` a training on the real log), about doubling
#: the MPC time of ``make demo`` (target <= 10 min on 2 cores), so they are opt-in:
#: ``--controllers all`` or ``--controllers nnilqr,ilqr-nominal,ilqr-real``. A baseline run
#: costs little CPU next to an MPC run (no solver), so all of them are in by default.
DEFAULT_CONTROLLERS: tuple[str, ...] = (NNILQR, *BASELINES)
#: the real TAMU Warthog paired log, relative to the real-data folder
REAL_WARTHOG_GLOB = "warthog_tamu/warthog_dynamics_data__*.csv"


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
            vehicles it supports (:data:`CONTROLLER_VEHICLES`); the others are skipped with a
            note.
        real_data: folder of the real logs for ``ilqr-real`` (None: :func:`default_real_data`).
        progress: show progress bars.
        sim: sensors, estimator and stopping rules of every run (default ``SimConfig()``).
        jobs: worker processes for the trainings and runs (:func:`paper`); None (default): the
            number of CPU cores (``os.cpu_count()``). Results do not depend on it.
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

    def __post_init__(self) -> None:
        j = self.jobs
        if j is not None and (isinstance(j, bool) or not isinstance(j, int) or j < 1):
            raise ValueError(f"PaperConfig.jobs must be an integer >= 1 or None, got {j!r}")
        for v in self.vehicles:
            get_vehicle(v)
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
        return self.jobs if self.jobs is not None else max(os.cpu_count() or 1, 1)

    def controllers_for(self, vehicle: str) -> tuple[str, ...]:
        """The selected controllers that ``vehicle`` supports, in selection order."""
        return tuple(c for c in self.controllers if vehicle in CONTROLLER_VEHICLES[c])


# ---------------------------------------------------------------------------- nominal models
def _softplus_hinge(x: jax.Array, width: float) -> jax.Array:
    """``max(x, 0)`` smoothed over ``width``: ``width * softplus(x / width)`` (so a pedal below
    its dead band still has a small, nonzero derivative for iLQR to follow)."""
    return width * jax.nn.softplus(x / width)


_GEM_P = gem_vehicle.GemParams()
_G = 9.81


@dataclass(frozen=True)
class GemNominal:
    """Nominal GEM model of the learned state ``(v, steer_rate)`` (ablation 1, no learning).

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
    (:class:`~nnilqr.vehicles.gem.GemParams` defaults: the TAMU calibration and the published
    motor power): the ablation asks what LEARNING buys over a physics model with the right
    parameters, not over a wrong one. Tyres, slip, the governor and coasting regeneration are
    left out.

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

    steer_tau: float = _GEM_P.steer_tau
    drive_accel: float = _GEM_P.drive_force_max / _GEM_P.mass
    power_accel: float = _GEM_P.drive_power_max / _GEM_P.mass
    pedal_zero: float = _GEM_P.pedal_zero
    brake_accel: float = _GEM_P.brake_force_max / _GEM_P.mass
    brake_zero: float = _GEM_P.brake_zero
    resist_accel: float = _GEM_P.rolling_resistance * _G
    drag: float = 0.5 * _GEM_P.air_density * _GEM_P.drag_area / _GEM_P.mass
    deadband_width: float = 0.1

    def __post_init__(self) -> None:
        for name in ("steer_tau", "drive_accel", "power_accel", "brake_accel", "deadband_width"):
            _check_positive(self, name)
        for name in ("resist_accel", "drag"):
            _check_positive(self, name, strict=False)
        for name in ("pedal_zero", "brake_zero"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v < 1.0):
                raise ValueError(f"GemNominal.{name} must lie in [0, 1), got {v!r}")


@dataclass(frozen=True)
class WarthogNominal:
    """Nominal Warthog model of the learned state ``(v, w)`` (ablation 1, no learning).

    ``model_step(xm [2], u [2], None) -> xm_next [2]``: one first-order lag per channel, exact
    discretisation at ``dt`` (:func:`nominal_model_step`)::

        v' = v + (1 - exp(-dt / v_tau)) (v_gain v_cmd - v)
        w' = w + (1 - exp(-dt / w_tau)) (w_gain w_cmd - w)

    Nominal means the unicycle kinematics a skid-steer's datasheet promises: the robot does
    what it is told, after a lag (gains 1). The real robot turns far less than commanded
    (w / w_cmd about 0.3-0.5, ../shared/data/README.md, reproduced by the plant): that is the
    skid the learned model has to discover, and what this ablation leaves out on purpose.

    Attributes:
        v_tau: s, speed lag. Estimate, 0.3 s: the low-level controller's 2 m/s^2 limit
            (WarthogParams.max_accel) takes about that long for the 0.5 m/s steps of tracking.
        w_tau: s, yaw-rate lag. Estimate, 0.2 s (5 rad/s^2 limit, 1 rad/s steps).
        v_gain: steady-state v / v_cmd (nominal 1).
        w_gain: steady-state w / w_cmd (nominal 1: no skid knowledge).
    """

    v_tau: float = 0.3
    w_tau: float = 0.2
    v_gain: float = 1.0
    w_gain: float = 1.0

    def __post_init__(self) -> None:
        for name in ("v_tau", "w_tau", "v_gain", "w_gain"):
            _check_positive(self, name)


def _check_positive(obj: Any, name: str, strict: bool = True) -> None:
    v = getattr(obj, name)
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or (v <= 0 if strict else v < 0):
        rel = "> 0" if strict else ">= 0"
        raise ValueError(f"{type(obj).__name__}.{name} must be finite and {rel}, got {v!r}")


def nominal_model_step(
    vehicle: str, nominal: GemNominal | WarthogNominal | None = None
) -> Callable[[jax.Array, jax.Array, Any], jax.Array]:
    """The nominal model of ``vehicle`` as a tracking problem's ``model_step``.

    Returns:
        ``model_step(xm [2], u [m], model_params) -> xm_next [2]``, a pure JAX function
        (``model_params`` is unused: pass None); see :class:`GemNominal`,
        :class:`WarthogNominal`.

    Raises:
        ValueError: unknown vehicle, or ``nominal`` of the other vehicle.
    """
    if vehicle == "gem":
        g = GemNominal() if nominal is None else nominal
        if not isinstance(g, GemNominal):
            raise ValueError(f"nominal_model_step('gem'): need a GemNominal, got {g!r}")
        dt = gem_vehicle.SPEC.dt
        keep_s = math.exp(-dt / g.steer_tau)

        def gem_step(xm: jax.Array, u: jax.Array, model_params: Any) -> jax.Array:
            v, rate = xm[0], xm[1]
            w = g.deadband_width
            drive = g.drive_accel * _softplus_hinge(u[0] - g.pedal_zero, w) / (1 - g.pedal_zero)
            drive = jnp.minimum(drive, g.power_accel / jnp.maximum(v, 0.5))
            brake = g.brake_accel * _softplus_hinge(u[1] - g.brake_zero, w) / (1 - g.brake_zero)
            a = drive - brake - g.resist_accel * jnp.tanh(v / 0.2) - g.drag * v * v
            v_next = jnp.maximum(v + a * dt, 0.0)
            rate_next = keep_s * rate + (1.0 - keep_s) * u[2]
            return jnp.stack([v_next, rate_next])

        return gem_step
    if vehicle == "warthog":
        h = WarthogNominal() if nominal is None else nominal
        if not isinstance(h, WarthogNominal):
            raise ValueError(f"nominal_model_step('warthog'): need a WarthogNominal, got {h!r}")
        dt = warthog_vehicle.SPEC.dt
        kv = 1.0 - math.exp(-dt / h.v_tau)
        kw = 1.0 - math.exp(-dt / h.w_tau)

        def warthog_step(xm: jax.Array, u: jax.Array, model_params: Any) -> jax.Array:
            return jnp.stack(
                [xm[0] + kv * (h.v_gain * u[0] - xm[0]), xm[1] + kw * (h.w_gain * u[1] - xm[1])]
            )

        return warthog_step
    raise ValueError(f"nominal_model_step: unknown vehicle {vehicle!r}; use 'gem' or 'warthog'")


def nominal_problem(
    vehicle: str,
    horizon_points: int,
    formulation: str = "frenet",
    nominal: GemNominal | WarthogNominal | None = None,
) -> tuple[TrackingProblem, None]:
    """The vehicle's tracking problem (same builder, bounds, weights, geometry as
    ``<vehicle>.tracking_problem``) on its nominal model; returns ``(problem, None)``."""
    step = nominal_model_step(vehicle, nominal)
    if vehicle == "gem":
        spec = gem_vehicle.SPEC
        problem = gem_problem(
            step,
            _GEM_P.wheelbase,
            spec.dt,
            horizon_points,
            formulation=formulation,
            bounds=(spec.lower, spec.upper),
            max_steer=_GEM_P.max_steer,
        )
    else:
        spec = warthog_vehicle.SPEC
        problem = warthog_problem(
            step, spec.dt, horizon_points, formulation=formulation, bounds=(spec.lower, spec.upper)
        )
    return problem, None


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
    """Drive the vehicle's plant with a simulated joystick for ``minutes`` and fit the MLP.

    Args:
        timings: when given, receives the wall seconds of the two phases, ``"collect_s"``
            (driving the plant, building the log) and ``"train_s"`` (the fit).

    Returns:
        ``(model, training summary, the collected log)``.
    """
    mod = get_vehicle(vehicle)
    t0 = time.perf_counter()
    plant = tracks.default_plant(vehicle) if plant is None else plant
    rec = collect.drive(plant, mod.joystick_command, minutes, seed, progress=progress)
    log = collect.record_to_log(
        rec,
        mod.LOG_CHANNELS,
        source=f"simulated joystick driving, {vehicle}, {minutes:g} min, seed {seed}",
        meta={"vehicle": vehicle, "seed": seed, "minutes": minutes},
    )
    ds = logs.to_dataset(log, mod.SPEC.state_names, mod.SPEC.control_names)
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
    if timings is not None:
        timings["collect_s"] = t1 - t0
        timings["train_s"] = time.perf_counter() - t1
    return model, summary, log


def real_warthog_log(real_data: str | Path | None = None) -> Path:
    """The real TAMU Warthog paired log (:data:`REAL_WARTHOG_GLOB`) under ``real_data``.

    Raises:
        FileNotFoundError: the folder or the log is absent (naming the path).
    """
    root = default_real_data() if real_data is None else Path(real_data)
    if not root.is_dir():
        raise FileNotFoundError(f"real-data folder {root} not found (../shared is absent?)")
    found = sorted(root.glob(REAL_WARTHOG_GLOB))
    if not found:
        raise FileNotFoundError(f"no {REAL_WARTHOG_GLOB} under {root}")
    return found[-1]


def train_on_real_warthog_log(
    path: str | Path, seed: int, epochs: int, *, progress: bool = True
) -> tuple[dynamics.MLPModel, dynamics.TrainSummary, logs.Dataset, list[logs.CleaningReport]]:
    """Fit the Warthog MLP on the real TAMU paired log (the ``ilqr-real`` ablation).

    The log is read, cleaned and paired by ``logs.load_dataset(..., "warthog-paired", ("v",
    "w"), ("v_cmd", "w_cmd"), 0.05)`` (its cleaning report says what was removed) and fitted
    with the same ``dynamics.FitConfig`` as the simulated data, but for the epochs and seed.

    Returns:
        ``(model, training summary, the dataset, the cleaning reports)``.
    """
    spec = warthog_vehicle.SPEC
    ds, reports = logs.load_dataset(
        [Path(path)], "warthog-paired", spec.state_names, spec.control_names, spec.dt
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
        provenance={"source": str(path), "format": "warthog-paired", "pairs": len(ds)},
        progress=progress,
    )
    return model, summary, ds, reports


def make_mpc(
    vehicle: str,
    model: dynamics.MLPModel | None,
    reference: Reference,
    formulation: str = "frenet",
    *,
    iterations: int = 3,
    cache: dict[tuple[str, ...], Any] | None = None,
    controller: str = NNILQR,
) -> MPC:
    """The iLQR-MPC ``controller`` (one of :data:`ILQR_CONTROLLERS`) of ``vehicle`` tracking
    ``reference``.

    Args:
        model: the learned model (``nnilqr``: trained on simulated driving; ``ilqr-real``: on
            the real log); unused (may be None) for ``ilqr-nominal``.
        cache: reuses problems (and so compiled solvers) across tracks, keyed by
            ``(vehicle, controller, formulation)``.

    Raises:
        ValueError: unknown controller, or a learned controller without a model.
    """
    if controller not in ILQR_CONTROLLERS:
        raise ValueError(f"make_mpc: {controller!r} is not one of {ILQR_CONTROLLERS}")
    mod = get_vehicle(vehicle)
    config = MPCConfig(horizon=mod.DEFAULT_HORIZON, iterations=iterations)
    key = (vehicle, controller, formulation)
    if cache is not None and key in cache:
        problem, params = cache[key]
    else:
        if controller == NOMINAL:
            problem, params = nominal_problem(vehicle, config.window_points, formulation)
        else:
            if model is None:
                raise ValueError(f"make_mpc: controller {controller!r} needs a learned model")
            problem, params = mod.tracking_problem(model, config.window_points, formulation)
        if cache is not None:
            cache[key] = (problem, params)
    return MPC(problem, params, reference, mod.SPEC, config, name=controller)


def make_controller(
    name: str,
    vehicle: str,
    reference: Reference,
    *,
    model: dynamics.MLPModel | None = None,
    formulation: str = "frenet",
    iterations: int = 3,
    cache: dict[tuple[str, ...], Any] | None = None,
) -> Controller:
    """Any controller of :data:`CONTROLLERS` for ``vehicle`` on ``reference``: an iLQR-MPC
    (:func:`make_mpc`; ``model`` and ``formulation`` apply) or a baseline
    (``baselines.make_baseline`` with its tuned defaults; both are ignored).

    Raises:
        ValueError: unknown name, or a controller the vehicle does not support.
    """
    _check_controllers((name,), "controller")
    if vehicle not in CONTROLLER_VEHICLES[name]:
        raise ValueError(
            f"controller {name!r} is not available for the {vehicle!r} (it supports "
            f"{', '.join(CONTROLLER_VEHICLES[name])})"
        )
    if name in ILQR_CONTROLLERS:
        return make_mpc(
            vehicle,
            model,
            reference,
            formulation,
            iterations=iterations,
            cache=cache,
            controller=name,
        )
    return make_baseline(name, vehicle, reference)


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
    vehicle: str,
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
    mod = get_vehicle(vehicle)
    plant = tracks.default_plant(vehicle) if plant is None else plant
    result = sim.run(
        plant,
        controller,
        reference,
        mod.MODEL_STATE_NAMES,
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
            json.dumps(result.metrics.to_dict() | {"completed": result.completed}, indent=2)
        )
        tab = reference.table(max(reference.length / 3000, 0.05))
        spec = mod.SPEC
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
    models: dict[str, dynamics.MLPModel] = field(default_factory=dict)


#: the worker's state; set in worker processes only (:func:`_worker_init`)
_WORKER: _WorkerState | None = None


def _worker_init() -> None:
    global _WORKER
    _WORKER = _WorkerState()


def _worker_ready() -> int:
    """A no-op task that makes the pool start its process (under the worker environment)."""
    return os.getpid()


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
        model, summary, ds, reports = train_on_real_warthog_log(
            job.real_log, config.seed, config.epochs, progress=False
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
    spec: RunSpec, reference: Reference, model_path: Path | None, config: PaperConfig, out: Path
) -> tuple[dict[str, Any], list[Path], sim.RunResult]:
    """Worker task: one closed-loop run with its log and figures (:func:`run_track`);
    returns ``(results row, figures, result)``. The worker's problem cache serves every run of
    the same vehicle, controller and formulation, so each worker compiles a solver once."""
    state = _WORKER if _WORKER is not None else _WorkerState()
    t0, c0 = time.perf_counter(), time.process_time()
    model = None
    if model_path is not None:
        key = str(model_path)
        if key not in state.models:
            state.models[key] = dynamics.load(model_path)
        model = state.models[key]
    ctrl = make_controller(
        spec.controller,
        spec.vehicle,
        reference,
        model=model,
        formulation=spec.formulation,
        iterations=config.iterations,
        cache=state.problems,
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


def paper(
    out_dir: str | Path,
    config: PaperConfig = PaperConfig(),
    console: Console | None = None,
    on_run: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the paper's experiments (module docstring) into ``out_dir``.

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
                path = real_warthog_log(config.real_data)
            except FileNotFoundError as err:
                note = f"{vehicle}: {REAL_LOG} skipped: {err}"
                console.print(f"[yellow]note:[/] {note}")
                notes.append(note)
                runnable.remove(REAL_LOG)
            else:
                model_path = out / vehicle / "model-real.npz"
                train_jobs.append(_TrainJob(vehicle, REAL_LOG, model_path, path))
        chosen[vehicle] = tuple(runnable)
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
    finally:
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
