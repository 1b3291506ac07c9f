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
(closed) — ``completed`` — or at the time limit, or when the plant diverges (its state turns
non-finite, ``nonfinite_state``, or its speed passes ``SimConfig.max_speed``, ``diverged``), or
when the controller gave up waiting for its first fix (``no_fix_timeout``).

The run log (:class:`RunResult.log`, Parquet via :meth:`RunResult.save`) has one row per step:
``t``; true ``x_true, y_true, heading_true, v_true``; GNSS ``x_meas, y_meas, heading_meas,
v_meas, gps_valid``; estimate ``x_est, y_est, heading_est``; the reference projection of the
true position ``s_true, cte_true, heading_err_true, v_ref`` and of the GNSS position
``cte_meas, v_ref_meas``; the commands ``u_<name>``; the controller's record ``s_ctrl,
cte_ctrl`` (its own projection of the estimated pose), ``status, iterations, cost, solve_ms,
fallback, safe_stop, ood`` (the OOD score against the model's training coverage, NaN
without one), ``spread`` (the ensemble's predictive spread, ``StepRecord.spread``: NaN without
an ensemble and on steps that did not solve), ``yaw_gain`` (``StepRecord.yaw_gain``: NaN unless
the MPC fits one); and ``step_ms`` (estimator + controller).
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rich.progress import Progress

from nnilqr.estimate import FilterConfig, PoseFilter
from nnilqr.faults import Fault, FaultInjector
from nnilqr.metrics import RunMetrics, TrackingErrors, run_metrics
from nnilqr.mpc import Controller, Observation
from nnilqr.reference import Reference, progress_window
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


#: m, the smallest GNSS noise the default pose filter assumes (a noiseless simulated receiver)
MIN_FILTER_GPS_SIGMA = 1e-3


@dataclass(frozen=True)
class SimConfig:
    """Sensors, estimator and stopping rules of a closed-loop run.

    Attributes:
        gps: the GNSS/INS model (docs/design.md: VN-300-like).
        odometry_sigma: white noise on the plant states the controller reads directly.
        estimator: fuse odometry and GNSS in a Kalman filter (True) or feed the raw GNSS pose.
        filter: the pose filter's noise figures; None (default): :class:`FilterConfig`'s
            defaults with its GNSS noise matched to ``gps`` (:attr:`pose_filter`).
        laps: laps of a closed path to drive.
        time_limit_factor: the run stops (not completed) after
            ``factor * nominal time + time_limit_extra`` s, nominal = length / mean ref speed.
        time_limit_extra: s, see above.
        end_tolerance: m, an open path is done when the projection is this close to its end.
        projection_window: m, search half-width of the metric projections (true and GNSS).
        max_speed: m/s; a plant whose |v| exceeds it has diverged and the run ends
            (``"diverged"``). None (default): twice the vehicle's top speed as its definition
            gives it (``vehicles.get(name).top_speed``), or, for a vehicle the registry does
            not know, twice the reference's top speed plus 5 m/s.
        faults: faults injected into the run (:mod:`nnilqr.faults`; default none). With
            faults the run log has two more column kinds: ``fault`` (the active kinds,
            comma-separated, empty when none) and ``applied_<name>`` (the command the
            actuators applied; ``u_<name>`` stays the controller's).
    """

    gps: GpsConfig = field(default_factory=GpsConfig)
    odometry_sigma: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_ODOMETRY_SIGMA))
    estimator: bool = True
    filter: FilterConfig | None = None
    laps: int = 1
    time_limit_factor: float = 2.0
    time_limit_extra: float = 20.0
    end_tolerance: float = 0.5
    projection_window: float = 10.0
    max_speed: float | None = None
    faults: tuple[Fault, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.faults, tuple) or not all(isinstance(f, Fault) for f in self.faults):
            raise ValueError(
                f"SimConfig.faults must be a tuple of nnilqr.faults.Fault, got {self.faults!r}"
            )
        if isinstance(self.laps, bool) or not isinstance(self.laps, int) or self.laps < 1:
            raise ValueError(f"SimConfig.laps must be an integer >= 1, got {self.laps!r}")
        for name in ("time_limit_factor", "end_tolerance", "projection_window"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SimConfig.{name} must be positive and finite, got {v!r}")
        if self.max_speed is not None and not (
            math.isfinite(self.max_speed) and self.max_speed > 0
        ):
            raise ValueError(
                f"SimConfig.max_speed must be positive and finite, got {self.max_speed}"
            )
        if not (math.isfinite(self.time_limit_extra) and self.time_limit_extra >= 0):
            raise ValueError(
                f"SimConfig.time_limit_extra must be >= 0, got {self.time_limit_extra}"
            )
        for k, s in self.odometry_sigma.items():
            if not (math.isfinite(s) and s >= 0):
                raise ValueError(
                    f"SimConfig.odometry_sigma[{k!r}] must be finite and >= 0, got {s}"
                )

    @property
    def pose_filter(self) -> FilterConfig:
        """The filter the run uses: ``filter``, or by default :class:`FilterConfig`'s figures
        with the GNSS noise of the receiver, ``gps.position_sigma`` (its total position
        standard deviation per axis, at least :data:`MIN_FILTER_GPS_SIGMA`), as the filter of
        a real stack is set to its receiver's grade. Calibrated on the tuner's training tracks
        (pure pursuit, RTK-class fixes, README): within 5 % of the best of 1 cm - 0.25 m on
        both vehicles, where a filter left at a VN-300's 0.25 m behind the 2 cm receiver was
        the worst (it leans on dead reckoning, which drifts)."""
        if self.filter is not None:
            return self.filter
        return FilterConfig(sigma_gps=max(self.gps.position_sigma, MIN_FILTER_GPS_SIGMA))


@dataclass(frozen=True)
class RunResult:
    """One closed-loop run.

    Attributes:
        log: the run log (module docstring), one row per control period.
        completed: the vehicle reached the end of the path (or its laps) in time.
        reason: why the run ended (``"completed"``, ``"time_limit"``, ``"nonfinite_state"``,
            ``"diverged"``, ``"no_fix_timeout"``); :attr:`detail` says more.
        metrics: ACE/MCE/AVE/MVE true and measured, solver figures.
        control_names: names of the ``u_<name>`` columns.
        out_of_bounds: commands the controller emitted outside the bounds or non-finite
            (the plant clipped and counted them; must be 0).
        detail: one line on why the run ended early (time, state), empty when completed.
    """

    log: pd.DataFrame
    completed: bool
    reason: str
    metrics: RunMetrics
    control_names: tuple[str, ...]
    out_of_bounds: int
    detail: str = ""

    def save(self, path: str | Path) -> Path:
        """Write the run log to Parquet (completion and reason in its metadata)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = self.log.copy()
        table.attrs = {"completed": self.completed, "reason": self.reason, "detail": self.detail}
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


def _metrics(log: pd.DataFrame) -> RunMetrics:
    """``run_metrics`` of the run log; a run that ended before its first GNSS fix has no
    measured figures (NaN) but keeps the true ones."""
    measured = log[["cte_meas", "v_meas", "v_ref_meas"]].to_numpy(dtype=np.float64)
    if np.isfinite(measured).all(axis=1).any():  # a fix with a usable position (not NaN)
        return run_metrics(log)
    fix = log.assign(cte_meas=0.0, v_meas=0.0, v_ref_meas=0.0)  # placeholders, replaced below
    nan = TrackingErrors(ace=math.nan, mce=math.nan, ave=math.nan, mve=math.nan)
    return replace(run_metrics(fix), measured=nan)


def divergence_speed(spec_name: str, reference: Reference, config: SimConfig) -> float:
    """m/s beyond which a plant has diverged (:attr:`SimConfig.max_speed`'s rule)."""
    if config.max_speed is not None:
        return float(config.max_speed)
    try:
        from nnilqr import vehicles

        return 2.0 * float(vehicles.get(spec_name).top_speed)
    except (AttributeError, ImportError, ValueError, FileNotFoundError):
        top = float(np.max(reference.table(max(reference.length / 4000, 0.05)).speed))
        return 2.0 * top + 5.0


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
    faults = FaultInjector(config.faults, plant, controller, seed) if config.faults else None
    gps = Gps(config.gps, seed=seed)
    rng = np.random.default_rng([seed, 2])
    filt = PoseFilter(config.pose_filter)
    table = reference.table(max(reference.length / 4000, 0.05))
    mean_speed = max(float(np.mean(table.speed)), 0.5)
    total = reference.length * (config.laps if reference.closed else 1)
    t_limit = config.time_limit_factor * total / mean_speed + config.time_limit_extra
    n_max = math.ceil(t_limit / dt)
    # the projections start at the path's start: a recorded run returns there at its end
    s_true_prev: float | None = 0.0
    s_start = 0.0
    s_meas_prev: float | None = 0.0
    t_meas_prev = -math.inf  # time of the last GNSS projection (-inf: none yet, full window)
    last_fix_t = -math.inf
    rows: list[dict[str, Any]] = []
    reason = "time_limit"
    completed = False
    w_name = "w" if "w" in index else ("yaw_rate" if "yaw_rate" in index else None)
    v_diverged = divergence_speed(spec.name, reference, config)
    detail = ""
    with contextlib.ExitStack() as stack:
        bar = stack.enter_context(Progress(disable=not progress, transient=True))
        if faults is not None:
            stack.callback(faults.close)  # the plant and the controller as they were built
        task = bar.add_task(label or f"{spec.name} on the path", total=n_max)
        for k in range(n_max):
            t = k * dt
            if faults is not None:
                faults.begin_step(t)
            if not np.all(np.isfinite(state)):
                bad = [n for n, a in zip(names, state, strict=True) if not math.isfinite(a)]
                reason, detail = "nonfinite_state", f"t = {t:.2f} s: plant state {bad} non-finite"
                break
            if abs(float(state[index["v"]])) > v_diverged:
                reason = "diverged"
                detail = (
                    f"t = {t:.2f} s: plant speed {float(state[index['v']]):.3g} m/s exceeds "
                    f"{v_diverged:.3g} m/s (SimConfig.max_speed's rule): the plant diverged"
                )
                break
            x, y, th, v = (float(state[index[n]]) for n in ("x", "y", "heading", "v"))
            # progress bounded by the speed: the metrics never jump across a self-crossing
            w_true = (
                config.projection_window
                if k == 0
                else progress_window(config.projection_window, v, dt)
            )
            pt = reference.project(x, y, th, s_prev=s_true_prev, window=w_true)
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
            if faults is not None:
                m = faults.gnss(t, m, th)
            t0 = time.perf_counter()
            odo = _measure_states(model_state_names, state, index, config.odometry_sigma, rng)
            steer = (
                float(state[index["steer"]])
                + config.odometry_sigma.get("steer", 0.0) * rng.standard_normal()
                if steered
                else None
            )
            if faults is not None:
                odo, steer = faults.odometry(
                    t, odo, steer, model_state_names, config.odometry_sigma
                )
            fresh = m.valid and m.t_fix > last_fix_t
            if config.estimator:
                if not filt.initialised:
                    if m.valid and all(map(math.isfinite, (m.x, m.y, m.heading))):
                        filt.reset(m.x, m.y, m.heading)
                else:
                    w_meas = (
                        float(state[index[w_name]])
                        + config.odometry_sigma.get(w_name, 0.0) * rng.standard_normal()
                        if w_name is not None
                        else math.nan
                    )
                    if faults is not None:
                        sw = config.odometry_sigma.get(w_name or "w", 0.0)
                        w_meas = faults.yaw_rate(t, w_meas, sw)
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
            t_obs = t
            if faults is not None:
                pose = faults.estimator(t, pose, filt if config.estimator else None)
                t_obs = faults.clock(t)
            obs = Observation(t=t_obs, pose=pose, model_state=odo, steer=steer, lever=lever)
            u, rec = controller.step(obs)
            step_ms = (time.perf_counter() - t0) * 1e3
            if m.valid and math.isfinite(m.x) and math.isfinite(m.y):
                w_meas = progress_window(config.projection_window, v, t - t_meas_prev)
                pm = reference.project(m.x, m.y, m.heading, s_prev=s_meas_prev, window=w_meas)
                s_meas_prev, t_meas_prev = float(pm.s), t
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
                "ood": rec.ood,
                "spread": rec.spread,
                "yaw_gain": rec.yaw_gain,
                "step_ms": step_ms,
            }
            for name, val in zip(spec.control_names, u, strict=True):
                row[f"u_{name}"] = float(val)
            if faults is not None:
                row["fault"] = ",".join(faults.active_kinds)
                u = faults.command(t, np.asarray(u, dtype=np.float64))
                for name, val in zip(spec.control_names, u, strict=True):
                    row[f"applied_{name}"] = float(val)
            rows.append(row)
            if rec.status == "no_fix_timeout":
                reason = "no_fix_timeout"
                detail = f"t = {t:.2f} s: the controller had no position fix in its startup time"
                break
            state = np.asarray(plant.step(u), dtype=np.float64)
            if k % 50 == 0:
                bar.update(task, completed=k)
    log = pd.DataFrame(rows)
    if log.empty:
        raise ValueError(f"sim.run: the run produced no step (reason: {reason})")
    if reason == "time_limit":
        along = (s_true_prev or 0.0) - s_start
        goal = config.laps * reference.length if reference.closed else reference.length
        detail = f"the {t_limit:.0f} s time limit reached {along:.1f} m along {goal:.1f} m"
        if bool(log["safe_stop"].any()):
            t_stop = float(log["t"][log["safe_stop"].to_numpy(dtype=bool)].iloc[0])
            detail += f"; the controller in safe stop from t = {t_stop:.2f} s"
    lo, hi = spec.lower_array, spec.upper_array
    U = log[[f"u_{n}" for n in spec.control_names]].to_numpy()
    oob = int(np.sum(~np.all(np.isfinite(U) & (U >= lo) & (U <= hi), axis=1)))
    return RunResult(
        log=log,
        completed=completed,
        reason=reason,
        metrics=_metrics(log),
        control_names=tuple(spec.control_names),
        out_of_bounds=oob,
        detail=detail,
    )
