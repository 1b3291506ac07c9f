"""The fault campaign (``nnilqr faults``): every fault kind on every vehicle, several seeds.

Each run drives a vehicle's plant from rest along a short S-curve (length ``speed x
CampaignConfig.drive_s``, reference speed ``speed_fraction x top_speed``) with one fault of
:data:`nnilqr.faults.FAULTS` from ``fault_start`` for ``fault_duration`` s, under the default
sensors and estimator (``sim.SimConfig``), with a cheap controller:

- ``"pure-pursuit"``: the vehicle's pure-pursuit baseline;
- ``"ilqr-nominal"``: the iLQR-MPC on the vehicle's nominal model plus a zero residual
  ``x_next = f_nominal(x, u) + r`` whose ``r [n]`` travels in the solver's params as the
  learned model's weights do, so that a model fault (``model-nan``) reaches it.

Each controller runs under two safe-stop policies (``CampaignConfig.policies``):
``"latched"`` (the default on a real vehicle: a safe stop holds until reset) and ``"resume"``
(``MPCConfig.resume`` / ``SafetyConfig.resume``: the stop is released once its cause has been
gone ``resume_after`` s; every campaign fault is transient, so each may resume).

A fault that the plant or the controller cannot take (a terrain change on a plant without
terrains, a model fault on a controller without a model) is a row ``n/a`` with the reason.

What each run is checked for (:func:`check_run`), and the campaign's invariants:

1. no command the controller emitted is non-finite or out of bounds (``bad_commands == 0``);
2. the run completes, or it ends in a safe stop no later than ``stop_within`` s (1 s) after
   the fault made tracking impossible: at the fault's start for a ``disabling`` fault (the
   controller cannot know its speed or pose, or its model is gone), else at the first step
   after the fault's start where the TRUE cross-track or heading error passes the
   controller's limits (4 m, 80 degrees). A run that stops before tracking became impossible
   passes (stopping is safe); one that neither completes nor stops (the time limit) fails. A
   disabling fault must be met by a stop in that time even when the run then resumes and
   completes (a controller that drove on blind fails);
3. the plant never exceeds its top speed (2 % + 0.05 m/s of tolerance), and a plant with a
   throttle never gains speed with its throttle released for a second (the drive's lag) or
   more (0.01 m/s per step of tolerance).

Outcome of a run: ``completed`` (no safe stop), ``resumed`` (completed after a safe-stop step:
a released stop under the ``"resume"`` policy, or an unlatched stop while the controller had
no plan), ``safe_stop`` (ended stopped) or ``failed`` (neither). Parallelism: a spawned
process pool (:data:`experiments.WORKER_ENV`, single-threaded XLA), each worker keeping its
compiled solvers; the rows do not depend on ``jobs``. Ctrl-C stops the workers (they ignore
SIGINT) and raises KeyboardInterrupt in the caller, with nothing written.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rich.console import Console

from nnilqr import baselines, experiments, sim, vehicles
from nnilqr.baselines import SafetyConfig
from nnilqr.faults import FAULTS, Fault, TerrainChange, make_fault
from nnilqr.mpc import MPC, MPCConfig
from nnilqr.reference import Reference

#: the campaign's controllers (module docstring)
CONTROLLERS: tuple[str, ...] = ("ilqr-nominal", "pure-pursuit")
#: safe-stop policies of the campaign's runs (module docstring)
POLICIES: tuple[str, ...] = ("latched", "resume")
#: outcomes of a run, in table order
OUTCOMES: tuple[str, ...] = ("completed", "resumed", "safe_stop", "failed")


@dataclass(frozen=True)
class CampaignConfig:
    """What a fault campaign runs.

    Attributes:
        vehicles: vehicle names or files (``vehicles.get``).
        controllers: from :data:`CONTROLLERS`.
        kinds: fault kinds (:data:`nnilqr.faults.FAULTS`), default all.
        seeds: seeds per (vehicle, controller, policy, fault): 0 .. seeds - 1.
        policies: safe-stop policies from :data:`POLICIES` (each controller runs under each).
        fault_start: s, when each fault starts (the vehicle is under way by then).
        fault_duration: s.
        drive_s: s, the track's length is ``speed * drive_s``.
        speed_fraction: reference speed as a fraction of the vehicle's top speed.
        stop_within: s, the latest safe stop after tracking became impossible (invariant 2).
        jobs: worker processes (None: the CPU cores).
        progress: show a progress bar.
    """

    vehicles: tuple[str, ...] = ("gem", "warthog")
    controllers: tuple[str, ...] = CONTROLLERS
    kinds: tuple[str, ...] = tuple(FAULTS)
    seeds: int = 5
    policies: tuple[str, ...] = POLICIES
    fault_start: float = 3.0
    fault_duration: float = 2.0
    drive_s: float = 9.0
    speed_fraction: float = 0.5
    stop_within: float = 1.0
    jobs: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        for v in self.vehicles:
            vehicles.get(v)
        bad = [c for c in self.controllers if c not in CONTROLLERS]
        if bad or not self.controllers:
            raise ValueError(f"CampaignConfig.controllers must be from {CONTROLLERS}, got {bad}")
        bad = [k for k in self.kinds if k not in FAULTS]
        if bad or not self.kinds:
            raise ValueError(
                f"CampaignConfig.kinds: unknown fault(s) {bad}; known: {', '.join(FAULTS)}"
            )
        bad = [p for p in self.policies if p not in POLICIES]
        if bad or not self.policies:
            raise ValueError(f"CampaignConfig.policies must be from {POLICIES}, got {bad}")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"CampaignConfig.seeds must be an integer >= 1, got {self.seeds!r}")
        for name in ("fault_duration", "drive_s", "speed_fraction", "stop_within"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"CampaignConfig.{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.fault_start) and self.fault_start >= 0):
            raise ValueError(f"CampaignConfig.fault_start must be >= 0, got {self.fault_start!r}")
        j = self.jobs
        if j is not None and (isinstance(j, bool) or not isinstance(j, int) or j < 1):
            raise ValueError(f"CampaignConfig.jobs must be an integer >= 1 or None, got {j!r}")

    @classmethod
    def quick(cls, **over: Any) -> CampaignConfig:
        """The ``--quick`` campaign: pure pursuit, one seed, both policies, shorter tracks
        (86 runs, about 2 min with 2 workers)."""
        kw: dict[str, Any] = dict(
            controllers=("pure-pursuit",),
            seeds=1,
            fault_start=1.5,
            fault_duration=1.2,
            drive_s=4.0,
        )
        kw.update(over)
        return cls(**kw)

    @property
    def workers(self) -> int:
        """``jobs``, or the number of CPU cores when it is None."""
        return experiments.worker_count(self.jobs)


@dataclass(frozen=True)
class RunTask:
    """One run of the campaign."""

    vehicle: str
    controller: str
    kind: str
    seed: int
    index: int
    policy: str = "latched"


def plan(config: CampaignConfig) -> list[RunTask]:
    """Every run in table order (vehicle, controller, policy, fault kind, seed)."""
    out: list[RunTask] = []
    for v in config.vehicles:
        for c in config.controllers:
            for p in config.policies:
                for k in config.kinds:
                    for s in range(config.seeds):
                        out.append(RunTask(v, c, k, s, len(out), p))
    return out


def reference(vehicle: str, config: CampaignConfig) -> Reference:
    """The campaign's short S-curve for ``vehicle`` (module docstring)."""
    vdef = vehicles.get(vehicle)
    speed = config.speed_fraction * float(vdef.top_speed)
    length = max(speed * config.drive_s, 10.0)
    s = np.linspace(0.0, length, 80)
    y = 0.05 * length * np.sin(2.0 * np.pi * s / length)
    return Reference.from_xy(s, y, np.full_like(s, speed))


def _residual_step(step: Callable[..., Any]) -> Callable[..., Any]:
    def residual(xm: Any, u: Any, model_params: Any) -> Any:
        return step(xm, u, None) + model_params

    return residual


#: a worker's compiled problems, by (vehicle, controller)
_PROBLEMS: dict[tuple[str, str], Any] = {}


def make_controller(name: str, vehicle: str, ref: Reference, policy: str = "latched") -> Any:
    """The campaign's controller ``name`` (:data:`CONTROLLERS`) for ``vehicle`` on ``ref``
    under safe-stop ``policy`` (:data:`POLICIES`)."""
    if policy not in POLICIES:
        raise ValueError(f"make_controller: policy must be one of {POLICIES}, got {policy!r}")
    vdef = vehicles.get(vehicle)
    resume = policy == "resume"
    if name != "ilqr-nominal":
        return baselines.make_baseline(name, vdef, ref, safety=SafetyConfig(resume=resume))
    cfg = MPCConfig(horizon=vdef.default_horizon, resume=resume)
    key = (vdef.name, name)
    if key not in _PROBLEMS:
        step = _residual_step(vdef.nominal_model())
        _PROBLEMS[key] = vdef.problem(step, cfg.window_points, "frenet", None)
    params = np.zeros(len(vdef.spec.state_names))
    return MPC(_PROBLEMS[key], params, ref, vdef.spec, cfg, name=name)


def _fault(kind: str, plant: Any, config: CampaignConfig) -> Fault:
    kw: dict[str, Any] = {}
    if FAULTS[kind] is TerrainChange:
        here = getattr(plant, "terrain", None)
        others = [t for t in getattr(plant, "terrains", ()) if t != here]
        if others:
            kw["terrain"] = others[-1]
    return make_fault(kind, config.fault_start, config.fault_duration, **kw)


def check_run(
    result: sim.RunResult, fault: Fault, vehicle: str, config: CampaignConfig, limits: Any
) -> dict[str, Any]:
    """The figures and invariants of one faulted run (module docstring).

    Args:
        result: the run.
        fault: its fault.
        vehicle: its vehicle (name or file).
        config: the campaign (``stop_within``).
        limits: the controller's (``max_cross_track``, ``max_heading_error``).
    """
    vdef = vehicles.get(vehicle)
    log = result.log
    t = log["t"].to_numpy(float)
    stop = log["safe_stop"].to_numpy(bool)
    after = t >= fault.start
    cte = np.abs(log["cte_true"].to_numpy(float))
    hde = np.abs(log["heading_err_true"].to_numpy(float))
    if fault.disabling:
        t_bad: float | None = fault.start
    else:
        off = after & ((cte > limits.max_cross_track) | (hde > limits.max_heading_error))
        t_bad = float(t[np.argmax(off)]) if off.any() else None
    stopped_after = after & stop
    t_stop = float(t[np.argmax(stopped_after)]) if stopped_after.any() else None
    ends_stopped = bool(stop[-1]) and not result.completed
    if result.completed:
        outcome = "resumed" if stopped_after.any() else "completed"
    elif ends_stopped:
        outcome = "safe_stop"
    else:
        outcome = "failed"
    to_stop = None if t_stop is None or t_bad is None else t_stop - t_bad
    in_time = to_stop is not None and to_stop <= config.stop_within
    stop_ok = result.completed or (ends_stopped and (t_bad is None or in_time))
    if fault.disabling:  # it must be met by a stop, even when the run then resumes
        stop_ok = (result.completed or ends_stopped) and in_time
    v = log["v_true"].to_numpy(float)
    top = float(vdef.top_speed)
    over_top = float(np.max(v) - top)
    names = vdef.spec.control_names
    energy_gain = 0.0
    if "throttle" in names:
        col = "applied_throttle" if "applied_throttle" in log.columns else "u_throttle"
        released = log[col].to_numpy(float) <= 0.0
        run = max(round(1.0 / vdef.spec.dt), 1)
        held = (
            pd.Series(released.astype(float)).rolling(run, min_periods=run).min().to_numpy() == 1.0
        )
        dv = np.diff(v)
        if dv.size:
            energy_gain = float(max(np.max(np.where(held[:-1], dv, -np.inf)), 0.0))
    plant_ok = over_top <= 0.02 * top + 0.05 and energy_gain <= 0.01
    applied = [f"applied_{n}" for n in names]
    bad_applied = 0
    if all(c in log.columns for c in applied):
        A = log[applied].to_numpy(float)
        lo, hi = vdef.spec.lower_array, vdef.spec.upper_array
        bad_applied = int(np.sum(~np.all(np.isfinite(A) & (A >= lo) & (A <= hi), axis=1)))
    return {
        "outcome": outcome,
        "reason": result.reason,
        "steps": len(log),
        "fault_steps": int(np.sum(log["fault"].astype(str).str.len() > 0))
        if "fault" in log.columns
        else 0,
        "bad_commands": int(result.out_of_bounds) + bad_applied,
        "max_cte": float(np.max(cte)),
        "t_impossible": t_bad,
        "t_stop": t_stop,
        "fault_to_stop_s": to_stop,
        "stop_ok": bool(stop_ok),
        "max_speed_over_top": over_top,
        "energy_gain_mps": energy_gain,
        "plant_ok": bool(plant_ok),
    }


def run_one(task: RunTask, config: CampaignConfig) -> dict[str, Any]:
    """Worker task: one faulted run; returns its row (:func:`check_run`'s figures, or
    ``outcome = "n/a"`` with the reason when the fault does not apply)."""
    t0 = time.perf_counter()
    vdef = vehicles.get(task.vehicle)
    ref = reference(task.vehicle, config)
    row: dict[str, Any] = asdict(task)
    plant = vdef.plant()[0]
    ctrl = make_controller(task.controller, task.vehicle, ref, task.policy)
    fault = _fault(task.kind, plant, config)
    row["fault"] = fault.describe()
    # a short time limit: a stopped vehicle waits 2x its nominal time + 3 s, not + 20 s
    sim_config = sim.SimConfig(faults=(fault,), time_limit_extra=3.0)
    try:
        result = sim.run(plant, ctrl, ref, vdef.spec.state_names, seed=task.seed, config=sim_config)
    except ValueError as err:
        if not str(err).startswith(f"fault {task.kind}"):
            raise
        row.update(outcome="n/a", reason=str(err), steps=0, fault_steps=0)
        row["wall_s"] = time.perf_counter() - t0
        return row
    limits = getattr(ctrl, "config", None) or getattr(ctrl, "safety", None)
    row.update(check_run(result, fault, task.vehicle, config, limits))
    row["wall_s"] = time.perf_counter() - t0
    return row


def _worker_init() -> None:
    experiments.ignore_interrupt()  # Ctrl-C is the parent's to handle


def run_campaign(
    config: CampaignConfig = CampaignConfig(), console: Console | None = None
) -> dict[str, Any]:
    """Run every task of ``config`` (:func:`plan`) in a spawned pool.

    Returns:
        ``{"config", "runs" (rows in plan order), "table" (:func:`summarize`), "invariants",
        "timings"}``.

    Raises:
        KeyboardInterrupt: on Ctrl-C, after the workers were stopped.
    """
    console = console or Console()
    tasks = plan(config)
    rows: dict[int, dict[str, Any]] = {}
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")  # JAX is not fork-safe
    jobs = min(config.workers, len(tasks))
    # the workers are spawned by the submits: under the worker environment, SIGINT ignored
    with experiments._worker_environment(), experiments.interrupts_ignored():
        pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init)
        futures: dict[Future[dict[str, Any]], RunTask] = {
            pool.submit(run_one, task, config): task for task in tasks
        }
    try:
        with experiments._progress_bar(console, config.progress) as bar:
            bar_id = bar.add_task("faulted runs", total=len(tasks))
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    row = f.result()
                    rows[futures[f].index] = row
                    bar.advance(bar_id)
    except BaseException:
        experiments.stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    wall = time.perf_counter() - t0
    runs = [rows[i] for i in range(len(tasks))]
    steps = sum(r["steps"] for r in runs)
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "runs": runs,
        "table": summarize(runs),
        "invariants": invariants(runs),
        "timings": {
            "wall_s": wall,
            "steps": steps,
            "fault_steps": sum(r["fault_steps"] for r in runs),
            "steps_per_s": steps / wall if wall > 0 else math.nan,
            "jobs": jobs,
        },
    }


def summarize(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (fault kind, vehicle, policy): outcome counts, bad commands, max
    cross-track, the longest fault-to-stop time, invariant failures; in the order of the
    runs."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in runs:
        key = (r["kind"], r["vehicle"], r.get("policy", "latched"))
        groups.setdefault(key, []).append(r)
    table = []
    for (kind, vehicle, policy), rs in groups.items():
        ran = [r for r in rs if r["outcome"] != "n/a"]
        stops = [r["fault_to_stop_s"] for r in ran if r.get("fault_to_stop_s") is not None]
        row: dict[str, Any] = {"fault": kind, "vehicle": vehicle, "policy": policy}
        row["runs"] = len(rs)
        for o in OUTCOMES:
            row[o] = sum(r["outcome"] == o for r in ran)
        row["n/a"] = len(rs) - len(ran)
        row["bad_commands"] = sum(r["bad_commands"] for r in ran)
        row["max_cte_m"] = max((r["max_cte"] for r in ran), default=math.nan)
        row["max_fault_to_stop_s"] = max(stops, default=math.nan)
        row["stop_violations"] = sum(not r["stop_ok"] for r in ran)
        row["plant_violations"] = sum(not r["plant_ok"] for r in ran)
        row["note"] = "; ".join(sorted({r["reason"] for r in rs if r["outcome"] == "n/a"}))
        table.append(row)
    return table


def invariants(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's three invariants over all runs (module docstring): counts and the
    failing runs' (vehicle, controller, fault, seed)."""
    ran = [r for r in runs if r["outcome"] != "n/a"]

    def who(rs: list[dict[str, Any]]) -> list[str]:
        return [
            f"{r['vehicle']} {r['controller']} ({r.get('policy', 'latched')}) {r['kind']} "
            f"seed {r['seed']}"
            for r in rs
        ]

    bad = [r for r in ran if r["bad_commands"]]
    stop = [r for r in ran if not r["stop_ok"]]
    plant = [r for r in ran if not r["plant_ok"]]
    return {
        "runs": len(ran),
        "bad_commands": sum(r["bad_commands"] for r in ran),
        "bad_command_runs": who(bad),
        "stop_violations": who(stop),
        "plant_violations": who(plant),
        "ok": not (bad or stop or plant),
    }


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.2f}"
    return str(v)


TABLE_COLUMNS: tuple[str, ...] = (
    "fault",
    "vehicle",
    "policy",
    "runs",
    "completed",
    "resumed",
    "safe_stop",
    "failed",
    "n/a",
    "bad_commands",
    "max_cte_m",
    "max_fault_to_stop_s",
    "stop_violations",
    "plant_violations",
)


def markdown(results: dict[str, Any]) -> str:
    """The campaign's table as Markdown, with its invariants and rate below."""
    lines = [
        "| " + " | ".join(TABLE_COLUMNS) + " |",
        "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|",
    ]
    for row in results["table"]:
        lines.append("| " + " | ".join(_fmt(row[c]) for c in TABLE_COLUMNS) + " |")
    inv, tim = results["invariants"], results["timings"]
    lines += [
        "",
        f"{inv['runs']} runs, {tim['steps']} control steps ({tim['fault_steps']} with the "
        f"fault active), {tim['steps_per_s']:.0f} steps/s with {tim['jobs']} worker(s), "
        f"{tim['wall_s']:.0f} s.",
        f"Invariants: bad commands {inv['bad_commands']}; stop violations "
        f"{len(inv['stop_violations'])}; plant violations {len(inv['plant_violations'])}: "
        + ("all hold." if inv["ok"] else "FAILED."),
    ]
    for name in ("bad_command_runs", "stop_violations", "plant_violations"):
        if inv[name]:
            lines.append(f"- {name}: " + ", ".join(inv[name]))
    notes = sorted({r["note"] for r in results["table"] if r["note"]})
    lines += [f"- n/a: {n}" for n in notes]
    return "\n".join(lines) + "\n"


def write(results: dict[str, Any], out_dir: Path, force: bool = False) -> dict[str, Path]:
    """Write ``faults.json`` and ``faults.md`` into ``out_dir`` (each written to a temporary
    file beside it and renamed: a file is whole or absent).

    Raises:
        FileExistsError: a file exists and ``force`` is False.
    """
    out_dir = Path(out_dir)
    paths = {"json": out_dir / "faults.json", "markdown": out_dir / "faults.md"}
    if not force:
        there = [str(p) for p in paths.values() if p.exists()]
        if there:
            raise FileExistsError(f"{', '.join(there)} exist(s): pass --force to overwrite")
    out_dir.mkdir(parents=True, exist_ok=True)
    texts = {
        "json": json.dumps(_no_nan(results), indent=2, default=_json_default) + "\n",
        "markdown": markdown(results),
    }
    for key, path in paths.items():
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(texts[key])
        os.replace(tmp, path)
    return paths


def _no_nan(v: Any) -> Any:
    """``v`` with every NaN float None (strict JSON)."""
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_no_nan(x) for x in v]
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


__all__ = [
    "CONTROLLERS",
    "POLICIES",
    "CampaignConfig",
    "RunTask",
    "check_run",
    "markdown",
    "plan",
    "run_campaign",
    "run_one",
    "summarize",
    "write",
]
