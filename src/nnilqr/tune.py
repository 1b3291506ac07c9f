"""One tuner for every controller (``nnilqr tune``): Optuna's TPE sampler searches each
controller's own parameters with the same budget on training tracks, and the result is
evaluated on different tracks.

Search spaces (:func:`search_space`), each parameter log-uniform in ``[default / 4,
default x 4]`` around the shipped default:

- ``nnilqr``: the cost weights of ``TrackingWeights`` (``A``: cross-track, heading, speed and
  their rates; ``B``: one per command; ``B_rate``, the command-rate penalty that keeps the
  commands smooth: one per command, from :data:`RATE_OFF`, off, to :data:`RATE_MAX` where
  the vehicle's defaults have none) and the horizon (integer, ``[default / 2, default x
  3 / 2]`` steps);
- a baseline (``baselines.default_params``): every top-level positive float field of its
  parameter dataclass (pure pursuit: its look-ahead gains; Stanley: its gains; LQR: its
  weights and linearisation speeds); the nested inner loops (steering, speed) keep their
  tuned defaults. A sampled set the dataclass rejects (e.g. max < min look-ahead) scores
  :data:`FAIL_SCORE`.

Objective (lower is better), over the training tracks, one run each under each scenario of
``TuneConfig.scenarios`` (the stress suite's conditions: tuning for speed, say, with
``nominal-rtk`` and ``speed-1.5x``), seed ``seed``:
``mean(true ACE) + mve_weight x mean(true MVE)`` in metres (``TuneConfig.mve_weight``,
default :data:`MVE_WEIGHT`); a run that does not complete
scores :data:`FAIL_SCORE` (never averaged as if it had). The defaults are the first trial,
so a tuned set is never worse than the defaults on the training tracks; with ``start`` (a file
this tuner wrote, e.g. the one a controller ships with) its parameters are the second
(:func:`values_from_file`, clipped into the search space), so re-tuning after a change of the
simulation keeps the old set unless the search finds a better one. The same number of
trials (``trials``, the enqueued ones included) is the budget of every controller.

Each trial's runs may run side by side in worker processes (``TuneConfig.jobs``; the trials
stay in order, so the study does not depend on it), and an ``nnilqr`` study may fix
``MPCConfig`` settings for every trial (``TuneConfig.mpc_options``, e.g. the yaw gain; a
``start`` file's are kept by default), which its tuned file keeps.

Tracks: names of ``tracks.load_reference``, or ``s-curve:SECONDS`` for the short S-curve of
``stress.short_reference`` (tests). Training and evaluation tracks must be disjoint.

Outputs (:func:`write`): ``<controller>.toml`` (``nnilqr``: the ``mpc.toml`` layout that
``control_config.effective`` and ``nnilqr track --mpc-config`` read; a baseline: its
parameter dataclass's fields under ``[params]``, which ``baselines.load_params`` and the
``--params`` option of ``nnilqr track``, ``stress`` and ``paper`` read) and
``<controller>-tune.json`` (every trial, the best, the evaluation of the defaults and the
tuned set on the evaluation tracks, the wall time). Both files name the controller and the
vehicle (``controller``, ``vehicle``), so a file is never applied to another.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from nnilqr import baselines, dynamics, experiments, stress, tracks, vehicles
from nnilqr.mpc import MPCConfig
from nnilqr.reference import Reference
from nnilqr.vehicles.tracking import TrackingWeights

#: m per m/s: weight of the MVE in the objective
MVE_WEIGHT = 0.1
#: m: the score of a run that does not complete, or of a parameter set that is rejected
FAIL_SCORE = 10.0
#: the search range of every parameter: default / SPREAD .. default * SPREAD
SPREAD = 4.0
#: weights of ``TrackingWeights`` that are searched (besides ``control``)
WEIGHT_FIELDS: tuple[str, ...] = (
    "cross_track", "heading", "speed", "cross_track_rate", "heading_rate", "speed_rate",
)  # fmt: skip
#: the command-rate weights' search range (``TrackingWeights.control_rate``) for a vehicle whose
#: defaults have no rate penalty: log-uniform from RATE_OFF, where the penalty is off (the
#: defaults' value, so the first trial is still the defaults), to RATE_MAX
RATE_OFF, RATE_MAX = 1e-3, 1.0
#: default training and evaluation tracks per vehicle (disjoint)
DEFAULT_TRACKS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "gem": (("gem-circle", "gem-snake"), ("gem-oval", "gem-eight", "gem-combination")),
    "warthog": (("rellis-loop",), ("warthog-combination",)),
}


@dataclass(frozen=True)
class Param:
    """One searched parameter: ``name`` (dotted for a command weight, ``control.0``), its
    default and bounds, whether it is an integer."""

    name: str
    default: float
    low: float
    high: float
    integer: bool = False


@dataclass(frozen=True)
class TuneConfig:
    """What ``nnilqr tune`` runs.

    Attributes:
        vehicle: a vehicle name (``vehicles.get``).
        controller: one of ``stress.CONTROLLERS`` the vehicle supports.
        trials: the budget, Optuna trials (the defaults are the first).
        train_tracks: tracks the objective is measured on.
        eval_tracks: tracks the defaults and the tuned set are compared on (disjoint).
        seed: the runs' seed and the sampler's.
        scenarios: conditions every track is driven under, names of ``stress.SCENARIOS``
            (speed, ground, actuation, sensors; default ``nominal-rtk``: the paper's speeds
            and ground with RTK-class sensing, so that the error against the true position
            reflects the controller, not the receiver). The objective and the evaluation
            average over every (track, scenario) pair.
        model: the learned model (.npz) for ``nnilqr``.
        start: a tuned file of this controller and vehicle (``<controller>.toml``) whose
            parameters are the second trial (module docstring), or None.
        mpc_options: ``nnilqr`` only: fixed ``MPCConfig`` settings of every trial (say
            ``{"yaw_gain": True}``), written into the tuned file's ``[mpc]`` beside the
            horizon; the horizon itself is the search's. Empty with a ``start`` file: that
            file's fixed settings (:func:`mpc_options_from_file`), so a re-tune keeps them;
            given, they must equal the start file's where it fixes any.
        jobs: worker processes for each trial's runs (its tracks x scenarios, run side by
            side in a spawned pool; None: the CPU cores, at most the runs of a trial). The
            trials stay in order and every run is the one a single process makes, so the
            study is the same for any ``jobs``.
        progress: show a progress bar.
        mve_weight: m per m/s, >= 0 and finite: the weight of the mean MVE in the objective
            (default :data:`MVE_WEIGHT`; the shipped files were tuned with it).
    """

    vehicle: str
    controller: str
    trials: int = 30
    train_tracks: tuple[str, ...] = ()
    eval_tracks: tuple[str, ...] = ()
    seed: int = 0
    scenarios: tuple[str, ...] = ("nominal-rtk",)
    model: Path | None = None
    start: Path | None = None
    mpc_options: Mapping[str, Any] = field(default_factory=dict, hash=False)
    jobs: int | None = None
    progress: bool = True
    mve_weight: float = MVE_WEIGHT
    _tracks: tuple[tuple[str, ...], tuple[str, ...]] = field(default=((), ()), repr=False)
    _start_values: dict[str, float] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        vdef = vehicles.get(self.vehicle)
        w = self.mve_weight
        if (
            isinstance(w, bool)
            or not isinstance(w, int | float)
            or not (math.isfinite(w) and w >= 0)
        ):
            raise ValueError(f"TuneConfig.mve_weight must be >= 0 and finite, got {w!r}")
        if self.controller not in stress.CONTROLLERS:
            raise ValueError(
                f"TuneConfig.controller must be one of {stress.CONTROLLERS}, "
                f"got {self.controller!r}"
            )
        if not experiments.supports(self.controller, vdef):
            raise ValueError(f"TuneConfig: {self.controller} cannot drive the {vdef.name}")
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"TuneConfig.trials must be an integer >= 1, got {self.trials!r}")
        opts = dict(self.mpc_options)
        if opts and self.controller != experiments.NNILQR:
            raise ValueError(f"TuneConfig.mpc_options: only nnilqr has them, not {self.controller}")
        if "horizon" in opts:
            raise ValueError("TuneConfig.mpc_options: the horizon is searched, not fixed")
        try:
            MPCConfig(**opts)
        except (TypeError, ValueError) as err:
            raise ValueError(f"TuneConfig.mpc_options: {err}") from None
        if opts.get("yaw_gain") and vdef.kinematics != "kinematic-bicycle":
            raise ValueError(
                f"TuneConfig.mpc_options: yaw_gain scales a kinematic bicycle's yaw rate; the "
                f"{vdef.name} is {vdef.kinematics}"
            )
        object.__setattr__(self, "mpc_options", opts)
        j = self.jobs
        if j is not None and (isinstance(j, bool) or not isinstance(j, int) or j < 1):
            raise ValueError(f"TuneConfig.jobs must be an integer >= 1 or None, got {j!r}")
        train, evl = DEFAULT_TRACKS.get(vdef.name, ((), ()))
        train = tuple(self.train_tracks) or train
        evl = tuple(self.eval_tracks) or evl
        if not train or not evl:
            raise ValueError(
                f"the {vdef.name} has no built-in tuning tracks: name them with --train and "
                f"--eval (TuneConfig.train_tracks / eval_tracks), disjoint, each a track name "
                f"or a reference CSV (x, y, v), e.g. --train loop.csv --eval figure8.csv"
            )
        both = sorted(set(train) & set(evl))
        if both:
            raise ValueError(f"TuneConfig: tracks {both} are both training and evaluation tracks")
        object.__setattr__(self, "_tracks", (train, evl))
        names = tuple(self.scenarios)
        if not names or len(set(names)) != len(names):
            raise ValueError(f"TuneConfig.scenarios: name one or more, each once; got {names}")
        for name in names:
            try:
                sc = stress.scenario(name)
            except ValueError as err:  # an unknown name: the known ones are listed
                raise ValueError(f"TuneConfig.scenarios: {err}") from None
            if not sc.applies(vdef.name):
                raise ValueError(f"TuneConfig.scenarios: {name} cannot run on the {vdef.name}")
        object.__setattr__(self, "scenarios", names)
        if self.start is not None:
            if self.trials < 2:
                raise ValueError("TuneConfig: start is the second trial; trials must be >= 2")
            values = values_from_file(self.controller, vdef.name, self.start)  # errors now
            object.__setattr__(self, "_start_values", values)
            if self.controller == experiments.NNILQR:  # the start's fixed [mpc] settings
                fixed = mpc_options_from_file(vdef.name, self.start)
                if not self.mpc_options:
                    object.__setattr__(self, "mpc_options", fixed)
                elif fixed and fixed != dict(self.mpc_options):
                    raise ValueError(
                        f"TuneConfig: the start file {self.start} fixes [mpc] {fixed}, "
                        f"mpc_options {dict(self.mpc_options)}: give the same (or none, to "
                        "keep the start file's)"
                    )
        if self.controller == experiments.NNILQR:
            if self.model is None or not Path(self.model).is_file():
                raise ValueError(f"TuneConfig.model: nnilqr needs a model file, got {self.model}")

    @property
    def training(self) -> tuple[str, ...]:
        """The training tracks (defaults: :data:`DEFAULT_TRACKS`)."""
        return self._tracks[0]

    @property
    def evaluation(self) -> tuple[str, ...]:
        """The evaluation tracks (defaults: :data:`DEFAULT_TRACKS`)."""
        return self._tracks[1]


def search_space(controller: str, vehicle: str) -> list[Param]:
    """The parameters tuned for ``controller`` on ``vehicle`` (module docstring)."""
    vdef = vehicles.get(vehicle)
    out: list[Param] = []
    if controller == experiments.NNILQR:
        w = vdef.default_weights
        for name in WEIGHT_FIELDS:
            d = float(getattr(w, name))
            if d > 0:
                out.append(Param(name, d, d / SPREAD, d * SPREAD))
        for i, d in enumerate(w.control):
            out.append(Param(f"control.{i}", float(d), d / SPREAD, d * SPREAD))
        for i in range(len(w.control)):  # the command-rate penalty (smooth commands)
            if w.control_rate is None or not w.control_rate[i] > 0:
                out.append(Param(f"control_rate.{i}", RATE_OFF, RATE_OFF, RATE_MAX))
            else:
                d = float(w.control_rate[i])
                out.append(Param(f"control_rate.{i}", d, d / SPREAD, d * SPREAD))
        h = int(vdef.default_horizon)
        out.append(Param("horizon", h, max(h // 2, 2), (3 * h) // 2, integer=True))
        return out
    params = baselines.default_params(controller, vdef)
    for f in dataclasses.fields(params):
        d = getattr(params, f.name)
        if isinstance(d, float) and not isinstance(d, bool) and d > 0:
            out.append(Param(f.name, d, d / SPREAD, d * SPREAD))
    return out


def build(controller: str, vehicle: str, values: Mapping[str, float]) -> dict[str, Any]:
    """The controller's settings from sampled ``values``: ``{"weights", "horizon"}`` for
    ``nnilqr``, ``{"params"}`` (the parameter dataclass) for a baseline.

    Raises:
        ValueError: the settings' dataclass rejects the values.
    """
    vdef = vehicles.get(vehicle)
    if controller == experiments.NNILQR:
        w = vdef.default_weights
        control = tuple(values.get(f"control.{i}", c) for i, c in enumerate(w.control))
        kw: dict[str, Any] = {k: v for k, v in values.items() if k in WEIGHT_FIELDS}
        default_rate = w.control_rate or (0.0,) * len(w.control)
        rate = tuple(float(values.get(f"control_rate.{i}", r)) for i, r in enumerate(default_rate))
        rate = tuple(0.0 if r <= RATE_OFF else r for r in rate)  # at the floor: off
        kw["control_rate"] = rate if any(r > 0 for r in rate) else w.control_rate
        weights = dataclasses.replace(w, control=control, **kw)
        return {"weights": weights, "horizon": int(values.get("horizon", vdef.default_horizon))}
    base = baselines.default_params(controller, vdef)
    names = {f.name for f in dataclasses.fields(base)}
    return {"params": dataclasses.replace(base, **{k: v for k, v in values.items() if k in names})}


def values_from_file(controller: str, vehicle: str, path: str | Path) -> dict[str, float]:
    """The search-space values (:func:`search_space`) of the tuned file ``path``, read by the
    controller's own loader (``control_config.effective``, ``baselines.load_params``): the
    inverse of :func:`build` and :func:`config_toml`, each value clipped into its range (an
    integer rounded; a command-rate weight that is off reads as :data:`RATE_OFF`).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a file of another controller or vehicle, or a bad value (the loader's
            message, naming the file).
    """
    vdef = vehicles.get(vehicle)
    if controller == experiments.NNILQR:
        from nnilqr.control_config import effective

        cc = effective(vdef, path)
        w = cc.weights
        given: dict[str, float] = {k: float(getattr(w, k)) for k in WEIGHT_FIELDS}
        given.update({f"control.{i}": float(c) for i, c in enumerate(w.control)})
        rate = w.control_rate or (0.0,) * len(w.control)
        given.update({f"control_rate.{i}": max(float(r), RATE_OFF) for i, r in enumerate(rate)})
        given["horizon"] = float(cc.mpc.horizon)
    else:
        p = baselines.load_params(controller, vdef, path)
        given = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
    out: dict[str, float] = {}
    for prm in search_space(controller, vehicle):
        v = min(max(float(given[prm.name]), prm.low), prm.high)
        out[prm.name] = round(v) if prm.integer else v
    return out


def mpc_options_from_file(vehicle: str, path: str | Path) -> dict[str, Any]:
    """The fixed ``MPCConfig`` settings of an ``nnilqr`` settings file (``mpc.toml``, or a file
    this tuner wrote): the ``[mpc]`` keys it sets, the horizon aside (the search's), read and
    checked by ``control_config.effective`` (its vehicle, controller and values).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the loader's message; or a formulation other than ``"frenet"`` (the one
            the tuner searches).
    """
    import tomllib

    from nnilqr.control_config import effective

    cc = effective(vehicles.get(vehicle), path)
    if cc.formulation != "frenet":
        raise ValueError(
            f"{path}: formulation {cc.formulation!r}; the tuner searches the frenet formulation"
        )
    table = tomllib.loads(Path(path).read_text()).get("mpc", {})
    return {k: getattr(cc.mpc, k) for k in table if k not in ("horizon", "weights")}


def load_track(name: str, vehicle: str) -> Reference:
    """A track by name, or ``s-curve:SECONDS`` (module docstring)."""
    if name.startswith("s-curve:"):
        return stress.short_reference(vehicle, float(name.split(":", 1)[1]))
    return tracks.load_reference(name, vehicle=vehicle, seed=0)


def _run(
    vehicle: str,
    controller: str,
    settings: Mapping[str, Any],
    track: str,
    scenario_name: str,
    seed: int,
    refs: dict[str, Reference],
    cache: dict[Any, Any],
    model: dynamics.MLPModel | None,
    mpc_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One run of the controller with ``settings`` (and, ``nnilqr``, the fixed ``mpc_options``)
    on ``track`` under ``scenario_name``: its row (true ACE, MVE, completion, measured ACE).
    ``refs`` and ``cache`` (the MPC's problems, valid for one ``settings``) are kept by the
    caller between runs."""
    vdef = vehicles.get(vehicle)
    if track not in refs:
        refs[track] = load_track(track, vehicle)
    sc = stress.scenario(scenario_name)
    ref = sc.reference(refs[track], float(vdef.top_speed))
    if controller == experiments.NNILQR:
        key = (settings["horizon"], settings["weights"])
        if cache.get("settings") != key:  # the weights are part of the problem
            cache.clear()
            cache["settings"] = key
        ctrl = experiments.make_mpc(
            vdef, model, ref,
            config=MPCConfig(horizon=settings["horizon"], **(mpc_options or {})),
            weights=settings["weights"], cache=cache.setdefault("problems", {}),
        )  # fmt: skip
    else:
        ctrl = baselines.make_baseline(controller, vdef, ref, params=settings["params"])
    result = sc.run(vehicle, ctrl, ref, seed)
    m = result.metrics.to_dict()
    return {
        "track": track, "scenario": scenario_name, "completed": bool(result.completed),
        "ace": float(m["ace"]), "mve": float(m["mve"]), "ace_measured": float(m["ace_measured"]),
    }  # fmt: skip


#: a pool worker's tracks, problems and models, kept between the runs it is given
_WORKER: dict[str, Any] = {}


def _worker_run(
    vehicle: str,
    controller: str,
    model_path: str | None,
    settings: Mapping[str, Any],
    track: str,
    scenario_name: str,
    seed: int,
    mpc_options: Mapping[str, Any],
) -> dict[str, Any]:
    """:func:`_run` in a pool worker, its tracks, problems and model kept in :data:`_WORKER`."""
    models = _WORKER.setdefault("models", {})
    if model_path is not None and model_path not in models:
        models[model_path] = dynamics.load(model_path)
    model = None if model_path is None else models[model_path]
    refs = _WORKER.setdefault("refs", {})
    cache = _WORKER.setdefault("cache", {})
    return _run(
        vehicle, controller, settings, track, scenario_name, seed, refs, cache, model, mpc_options
    )


def evaluate(
    config: TuneConfig,
    settings: Mapping[str, Any],
    track_names: Sequence[str],
    refs: dict[str, Reference],
    cache: dict[Any, Any],
    model: dynamics.MLPModel | None,
    pool: ProcessPoolExecutor | None = None,
) -> dict[str, Any]:
    """Run the controller with ``settings`` (:func:`build`) once per track and scenario
    (``config.scenarios``): per-run true ACE, MVE, completion, and the objective (module
    docstring). ``pool``: run them side by side in its workers (the same rows, in the same
    order)."""
    pairs = [(name, sc_name) for name in track_names for sc_name in config.scenarios]
    if pool is None:
        rows = [
            _run(config.vehicle, config.controller, settings, name, sc_name, config.seed, refs,
                 cache, model, config.mpc_options)
            for name, sc_name in pairs
        ]  # fmt: skip
    else:
        path = None if config.model is None else str(config.model)
        futures = [
            pool.submit(_worker_run, config.vehicle, config.controller, path, settings,
                        name, sc_name, config.seed, config.mpc_options)
            for name, sc_name in pairs
        ]  # fmt: skip
        rows = [f.result() for f in futures]
    done = [r for r in rows if r["completed"]]
    if len(done) < len(rows):
        score = FAIL_SCORE
    else:
        score = float(
            np.mean([r["ace"] for r in rows])
            + config.mve_weight * np.mean([r["mve"] for r in rows])
        )
    return {"runs": rows, "objective": score}


def _pool(config: TuneConfig) -> tuple[ProcessPoolExecutor | None, int]:
    """The study's worker pool and its size: ``config.jobs`` workers (None: the CPU cores), at
    most the runs of one trial; no pool when that is one (the runs stay in this process)."""
    runs = len(config.scenarios) * max(len(config.training), len(config.evaluation))
    jobs = min(experiments.worker_count(config.jobs), runs)
    if jobs <= 1:
        return None, 1
    return experiments.start_pool(jobs), jobs


def tune(config: TuneConfig, console: Console | None = None) -> dict[str, Any]:
    """Run the study (module docstring); returns ``{"config", "space", "trials", "best",
    "evaluation": {"default", "tuned"}, "wall_s", "workers"}`` (``workers``: the processes
    the runs used, 1 when they ran in this one)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    console = console or Console()
    space = search_space(config.controller, config.vehicle)
    refs: dict[str, Reference] = {}
    cache: dict[Any, Any] = {}
    trials: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    pool, workers = _pool(config)
    # the runs' model: loaded here only when they run here (pool workers load their own)
    model = dynamics.load(config.model) if config.model is not None and pool is None else None

    def objective(trial: optuna.Trial) -> float:
        values: dict[str, float] = {}
        for p in space:
            if p.integer:
                values[p.name] = trial.suggest_int(p.name, int(p.low), int(p.high))
            else:
                values[p.name] = trial.suggest_float(p.name, p.low, p.high, log=True)
        try:
            settings = build(config.controller, config.vehicle, values)
        except ValueError as err:
            trials.append({"values": values, "objective": FAIL_SCORE, "rejected": str(err)})
            return FAIL_SCORE
        res = evaluate(config, settings, config.training, refs, cache, model, pool)
        trials.append({"values": values, **res})
        return res["objective"]

    try:
        out = _study(config, console, space, objective, pool, refs, cache, model, trials)
    except BaseException:
        if pool is not None:
            experiments.stop_pool(pool)
        raise
    if pool is not None:
        pool.shutdown(wait=True)
    return {**out, "wall_s": time.perf_counter() - t0, "workers": workers}


def _study(
    config: TuneConfig,
    console: Console,
    space: list[Param],
    objective: Any,
    pool: ProcessPoolExecutor | None,
    refs: dict[str, Reference],
    cache: dict[Any, Any],
    model: dynamics.MLPModel | None,
    trials: list[dict[str, Any]],
) -> dict[str, Any]:
    """The Optuna study of :func:`tune`, then the evaluation of the defaults and the best set
    (without the wall time)."""
    import optuna

    sampler = optuna.samplers.TPESampler(seed=config.seed)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    study.enqueue_trial({p.name: (int(p.default) if p.integer else p.default) for p in space})
    start = config._start_values  # read when the config was made
    if start is not None:
        study.enqueue_trial(start, skip_if_exists=True)  # not twice when it is the defaults
    bar = Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=console, disable=not config.progress,
    )  # fmt: skip
    with bar:
        task = bar.add_task(f"tuning {config.controller} on {config.vehicle}", total=config.trials)

        def advance(*_: Any) -> None:
            bar.advance(task)

        study.optimize(objective, n_trials=config.trials, callbacks=[advance])
    best = dict(study.best_params)
    defaults = {p.name: p.default for p in space}
    evaluation = {
        "default": evaluate(config, build(config.controller, config.vehicle, defaults),
                            config.evaluation, refs, cache, model, pool),
        "tuned": evaluate(config, build(config.controller, config.vehicle, best),
                          config.evaluation, refs, cache, model, pool),
    }  # fmt: skip
    cfg = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()}
    cfg.pop("_tracks", None)
    cfg.pop("_start_values", None)
    cfg.update(
        train_tracks=list(config.training), eval_tracks=list(config.evaluation),
        scenarios=list(config.scenarios), start_values=start,
    )  # fmt: skip
    return {
        "config": cfg,
        "space": [dataclasses.asdict(p) for p in space],
        "trials": trials,
        "best": {"values": best, "objective": float(study.best_value)},
        "evaluation": evaluation,
    }


def config_toml(
    controller: str,
    vehicle: str,
    values: Mapping[str, float],
    mpc_options: Mapping[str, Any] | None = None,
) -> str:
    """The tuned settings as TOML (module docstring, "Outputs"): ``controller`` and
    ``vehicle`` keys, then ``[mpc]`` (the horizon and the fixed ``mpc_options``) and
    ``[weights]`` (``nnilqr``, read by ``control_config.effective``) or ``[params]`` (a
    baseline, read by ``baselines.load_params``)."""
    settings = build(controller, vehicle, values)
    data: dict[str, Any] = {"controller": controller, "vehicle": vehicles.get(vehicle).name}
    if controller == experiments.NNILQR:
        w: TrackingWeights = settings["weights"]
        weights = {k: float(getattr(w, k)) for k in WEIGHT_FIELDS}
        weights["control"] = [float(c) for c in w.control]
        if w.control_rate is not None:
            weights["control_rate"] = [float(c) for c in w.control_rate]
        data.update(mpc={"horizon": settings["horizon"], **(mpc_options or {})}, weights=weights)
    else:
        p = settings["params"]
        data["params"] = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)
                          if isinstance(getattr(p, f.name), float)}  # fmt: skip
    head = f"# {controller} on {vehicle}, tuned by `nnilqr tune` (nnilqr.tune)\n"
    return head + tomli_w.dumps(data)


def write(results: Mapping[str, Any], out_dir: Path, force: bool = False) -> dict[str, Path]:
    """Write ``<controller>.toml`` and ``<controller>-tune.json`` into ``out_dir``.

    Raises:
        FileExistsError: a file exists and ``force`` is False.
    """
    c, v = results["config"]["controller"], results["config"]["vehicle"]
    out_dir = Path(out_dir)
    paths = {"toml": out_dir / f"{c}.toml", "json": out_dir / f"{c}-tune.json"}
    if not force:
        there = [str(p) for p in paths.values() if p.exists()]
        if there:
            raise FileExistsError(f"{', '.join(there)} exist(s): pass --force to overwrite")
    out_dir.mkdir(parents=True, exist_ok=True)
    texts = {
        "toml": config_toml(
            c, v, results["best"]["values"], results["config"].get("mpc_options") or None
        ),
        "json": json.dumps(stress._no_nan(dict(results)), indent=2) + "\n",
    }
    for k, text in texts.items():
        tmp = paths[k].with_name(f".{paths[k].name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, paths[k])
    return paths
