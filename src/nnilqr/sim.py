"""Closed-loop simulation: plant + sensors + estimator + controller, at the vehicle's rate.

One run (:func:`run`): the vehicle starts at rest at the reference's start, as in the paper
(which explains its large maximum speed errors). Every control period:

1. the sensors measure the plant's true state: a VN-300-like GNSS/INS (``sensors.Gps``:
   Gauss-Markov position offset plus white noise, fixes at the receiver's rate, heading and
   speed noise, optional latency and dropouts) and odometry for the learned model's states
   (speed, yaw rate or steering rate) and the steering angle, with white noise;
2. the estimator (``estimate.PoseFilter``) propagates with odometry and fuses fresh fixes and
   the INS heading, as a real stack would (``SimConfig.estimator=False`` feeds the raw GNSS
   pose to the controller instead);
3. the controller computes the command (its time, estimator included, is logged);
4. the plant integrates the command for one period.

The run ends when the vehicle reaches the end of the path (open) or completes ``laps`` laps
(closed) — ``completed`` — or at the time limit, or when the plant's state turns non-finite.

The run log (:class:`RunResult.log`, Parquet via :meth:`RunResult.save`) has one row per step:
``t``; true ``x_true, y_true, heading_true, v_true``; GNSS ``x_meas, y_meas, heading_meas,
v_meas, gps_valid``; estimate ``x_est, y_est, heading_est``; the reference projection of the
true position ``s_true, cte_true, heading_err_true, v_ref`` and of the GNSS position
``cte_meas, v_ref_meas``; the commands ``u_<name>``; the controller's record ``s_ctrl,
cte_ctrl`` (its own projection of the estimated pose), ``status, iterations, cost, solve_ms,
fallback, safe_stop``; and ``step_ms`` (estimator + controller).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rich.progress import Progress

from nnilqr.estimate import FilterConfig, PoseFilter
from nnilqr.metrics import RunMetrics, run_metrics
from nnilqr.mpc import Controller, Observation
from nnilqr.reference import Reference
from nnilqr.sensors import Gps, GpsConfig
from nnilqr.vehicles.base import Plant

#: odometry white noise by plant state name (estimates: wheel odometry, IMU, steering report)
DEFAULT_ODOMETRY_SIGMA: dict[str, float] = {
    "v": 0.03,
    "w": 0.02,
    "yaw_rate": 0.02,
    "steer": 0.002,
    "steer_rate": 0.01,
}


@dataclass(frozen=True)
class SimConfig:
    """Sensors, estimator and stopping rules of a closed-loop run.

    Attributes:
        gps: the GNSS/INS model (DESIGN.md: VN-300-like).
        odometry_sigma: white noise on the plant states the controller reads directly.
        estimator: fuse odometry and GNSS in a Kalman filter (True) or feed the raw GNSS pose.
        filter: the filter's noise figures.
        laps: laps of a closed path to drive.
        time_limit_factor: the run stops (not completed) after
            ``factor * nominal time + time_limit_extra`` s, nominal = length / mean ref speed.
        time_limit_extra: s, see above.
        end_tolerance: m, an open path is done when the projection is this close to its end.
        projection_window: m, search half-width of the metric projections (true and GNSS).
    """

    gps: GpsConfig = field(default_factory=GpsConfig)
    odometry_sigma: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_ODOMETRY_SIGMA))
    estimator: bool = True
    filter: FilterConfig = field(default_factory=FilterConfig)
    laps: int = 1
    time_limit_factor: float = 2.0
    time_limit_extra: float = 20.0
    end_tolerance: float = 0.5
    projection_window: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.laps, bool) or not isinstance(self.laps, int) or self.laps < 1:
            raise ValueError(f"SimConfig.laps must be an integer >= 1, got {self.laps!r}")
        for name in ("time_limit_factor", "end_tolerance", "projection_window"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SimConfig.{name} must be positive and finite, got {v!r}")
        if not (math.isfinite(self.time_limit_extra) and self.time_limit_extra >= 0):
            raise ValueError(
                f"SimConfig.time_limit_extra must be >= 0, got {self.time_limit_extra}"
            )
        for k, s in self.odometry_sigma.items():
            if not (math.isfinite(s) and s >= 0):
                raise ValueError(
                    f"SimConfig.odometry_sigma[{k!r}] must be finite and >= 0, got {s}"
                )


@dataclass(frozen=True)
class RunResult:
    """One closed-loop run.

    Attributes:
        log: the run log (module docstring), one row per control period.
        completed: the vehicle reached the end of the path (or its laps) in time.
        reason: why the run ended (``"completed"``, ``"time_limit"``, ``"nonfinite_state"``).
        metrics: ACE/MCE/AVE/MVE true and measured, solver figures.
        control_names: names of the ``u_<name>`` columns.
        out_of_bounds: commands the controller emitted outside the bounds or non-finite
            (the plant clipped and counted them; must be 0).
    """

    log: pd.DataFrame
    completed: bool
    reason: str
    metrics: RunMetrics
    control_names: tuple[str, ...]
    out_of_bounds: int

    def save(self, path: str | Path) -> Path:
        """Write the run log to Parquet (completion and reason in its metadata)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = self.log.copy()
        table.attrs = {"completed": self.completed, "reason": self.reason}
        table.to_parquet(path, index=False)
        return path


def _measure_states(
    names: tuple[str, ...],
    state: np.ndarray,
    index: dict[str, int],
    sigma: dict[str, float],
    rng: np.random.Generator,
) -> np.ndarray:
    out = np.empty(len(names))
    for i, name in enumerate(names):
        out[i] = state[index[name]] + sigma.get(name, 0.0) * rng.standard_normal()
    return out


def run(
    plant: Plant,
    controller: Controller,
    reference: Reference,
    model_state_names: tuple[str, ...],
    *,
    seed: int = 0,
    config: SimConfig = SimConfig(),
    progress: bool = False,
    label: str = "",
) -> RunResult:
    """Drive ``plant`` with ``controller`` along ``reference`` (module docstring).

    Args:
        plant: the simulated vehicle; its ``state_names`` must hold ``x, y, heading, v`` and the
            names in ``model_state_names`` (and ``steer`` for a steered vehicle).
        controller: an :class:`~nnilqr.mpc.Controller` (MPC or a baseline).
        reference: the path.
        model_state_names: plant states the controller's model reads, e.g. ``("v", "w")`` or
            ``("v", "steer_rate")``.
        seed: seeds the plant, the GNSS and the odometry noise.
        config: sensors, estimator, stopping rules.
        progress: show a rich progress bar.
        label: text of the progress bar.

    Returns:
        A :class:`RunResult`.

    Raises:
        ValueError: the plant lacks a state the run needs.
    """
    names = tuple(plant.state_names)
    index = {n: i for i, n in enumerate(names)}
    needed = ("x", "y", "heading", "v", *model_state_names)
    missing = [n for n in needed if n not in index]
    if missing:
        raise ValueError(f"sim.run: plant {plant.spec.name!r} has no state(s) {missing} ({names})")
    steered = "steer" in index and "steer" not in model_state_names
    spec = plant.spec
    dt = spec.dt
    start = reference.sample(0.0)
    state = np.asarray(
        plant.reset(
            seed=seed,
            state={
                "x": float(start.x),
                "y": float(start.y),
                "heading": float(start.heading),
                "v": 0.0,
            },
        ),
        dtype=np.float64,
    )
    controller.reset(s0=0.0)  # the run starts at the path's start
    gps = Gps(config.gps, seed=seed)
    rng = np.random.default_rng([seed, 2])
    filt = PoseFilter(config.filter)
    table = reference.table(max(reference.length / 4000, 0.05))
    mean_speed = max(float(np.mean(table.speed)), 0.5)
    total = reference.length * (config.laps if reference.closed else 1)
    t_limit = config.time_limit_factor * total / mean_speed + config.time_limit_extra
    n_max = math.ceil(t_limit / dt)
    # the projections start at the path's start: a recorded run returns there at its end
    s_true_prev: float | None = 0.0
    s_start = 0.0
    s_meas_prev: float | None = 0.0
    last_fix_t = -math.inf
    rows: list[dict[str, Any]] = []
    reason = "time_limit"
    completed = False
    w_name = "w" if "w" in index else ("yaw_rate" if "yaw_rate" in index else None)
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(label or f"{spec.name} on the path", total=n_max)
        for k in range(n_max):
            t = k * dt
            if not np.all(np.isfinite(state)):
                reason = "nonfinite_state"
                break
            x, y, th, v = (float(state[index[n]]) for n in ("x", "y", "heading", "v"))
            pt = reference.project(x, y, th, s_prev=s_true_prev, window=config.projection_window)
            if k == 0:
                s_start = float(pt.s)  # a closed path's start may project onto its seam, s = L
            s_true_prev = float(pt.s)
            if reference.closed:
                done = pt.s - s_start >= config.laps * reference.length - config.end_tolerance
            else:
                done = pt.s >= reference.length - config.end_tolerance
            if done and k > 0:
                completed, reason = True, "completed"
                break
            m = gps.measure(t, x, y, th, v)
            t0 = time.perf_counter()
            odo = _measure_states(model_state_names, state, index, config.odometry_sigma, rng)
            steer = (
                float(state[index["steer"]])
                + config.odometry_sigma.get("steer", 0.0) * rng.standard_normal()
                if steered
                else None
            )
            fresh = m.valid and m.t_fix > last_fix_t
            if config.estimator:
                if not filt.initialised:
                    if m.valid and math.isfinite(m.heading):
                        filt.reset(m.x, m.y, m.heading)
                else:
                    w_meas = (
                        float(state[index[w_name]])
                        + config.odometry_sigma.get(w_name, 0.0) * rng.standard_normal()
                        if w_name is not None
                        else math.nan
                    )
                    filt.predict(float(odo[0]), w_meas, dt)
                    if fresh:
                        filt.update_gps(m.x, m.y)
                    filt.update_heading(m.heading)
                pose = filt.z.copy() if filt.initialised else np.full(3, np.nan)
            else:
                pose = np.array([m.x, m.y, m.heading])
            if fresh:
                last_fix_t = m.t_fix
            lever = filt.lever if config.estimator and filt.initialised else 0.0
            obs = Observation(t=t, pose=pose, model_state=odo, steer=steer, lever=lever)
            u, rec = controller.step(obs)
            step_ms = (time.perf_counter() - t0) * 1e3
            if m.valid:
                pm = reference.project(
                    m.x, m.y, m.heading, s_prev=s_meas_prev, window=config.projection_window
                )
                s_meas_prev = float(pm.s)
                cte_meas, v_ref_meas = float(pm.cross_track), float(pm.speed)
            else:
                cte_meas, v_ref_meas = math.nan, math.nan
            row = {
                "t": t,
                "x_true": x,
                "y_true": y,
                "heading_true": th,
                "v_true": v,
                "x_meas": m.x,
                "y_meas": m.y,
                "heading_meas": m.heading,
                "v_meas": m.v,
                "gps_valid": bool(m.valid),
                "x_est": float(pose[0]),
                "y_est": float(pose[1]),
                "heading_est": float(pose[2]),
                "s_true": float(pt.s),
                "cte_true": float(pt.cross_track),
                "heading_err_true": float(pt.heading_error),
                "v_ref": float(pt.speed),
                "cte_meas": cte_meas,
                "v_ref_meas": v_ref_meas,
                "s_ctrl": rec.s,
                "cte_ctrl": rec.cross_track,
                "status": rec.status,
                "iterations": rec.iterations,
                "cost": rec.cost,
                "solve_ms": rec.solve_ms,
                "fallback": rec.fallback,
                "safe_stop": rec.safe_stop,
                "step_ms": step_ms,
            }
            for name, val in zip(spec.control_names, u, strict=True):
                row[f"u_{name}"] = float(val)
            rows.append(row)
            state = np.asarray(plant.step(u), dtype=np.float64)
            if k % 50 == 0:
                bar.update(task, completed=k)
    log = pd.DataFrame(rows)
    if log.empty:
        raise ValueError(f"sim.run: the run produced no step (reason: {reason})")
    lo, hi = spec.lower_array, spec.upper_array
    U = log[[f"u_{n}" for n in spec.control_names]].to_numpy()
    oob = int(np.sum(~np.all(np.isfinite(U) & (U >= lo) & (U <= hi), axis=1)))
    return RunResult(
        log=log,
        completed=completed,
        reason=reason,
        metrics=run_metrics(log),
        control_names=tuple(spec.control_names),
        out_of_bounds=oob,
    )
