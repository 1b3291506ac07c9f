"""Tracking and solver metrics of a closed-loop run (the paper's Table I and more).

- ACE / MCE: mean and maximum absolute cross-track error, m.
- AVE / MVE: mean and maximum absolute speed error ``|v − v_ref|`` at the closest reference
  point, m/s.
- Solve time p50 / p99 / max in milliseconds of the warm solves, and the counts of fallback and
  safe-stop steps. The first solve compiles the solver (JIT: seconds, not milliseconds): it is
  left out of the solve-time figures and reported alone as ``compile_ms``. The first solve is
  the first row that ran solver iterations (``iterations > 0``) when the log has that column,
  else the first row with a finite ``solve_ms``.

Each tracking figure comes two ways (docs/design.md): against the TRUE position and speed (the
honest figure, ``true``) and from what the vehicle's GPS reported (``measured``, the way the
paper measured, comparable to its Table I).

A run log is a table (pandas DataFrame) with at least the columns of :data:`RUN_COLUMNS`.
The measured figures use the rows where the GPS had a fix (finite ``cte_meas`` and
``v_meas``) and, when the log has it, ``v_ref_meas`` (the reference speed at the GPS
position's projection) instead of ``v_ref``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

#: columns a run log must have for :func:`run_metrics`
RUN_COLUMNS: tuple[str, ...] = (
    "cte_true",
    "cte_meas",
    "v_true",
    "v_meas",
    "v_ref",
    "solve_ms",
    "fallback",
    "safe_stop",
)


@dataclass(frozen=True)
class TrackingErrors:
    """ACE, MCE (m), AVE, MVE (m/s) over one run."""

    ace: float
    mce: float
    ave: float
    mve: float


@dataclass(frozen=True)
class RunMetrics:
    """All figures of one run: tracking errors true and measured, solver figures."""

    true: TrackingErrors
    measured: TrackingErrors
    solve_ms_p50: float
    solve_ms_p99: float
    solve_ms_max: float
    fallback_steps: int
    safe_stop_steps: int
    steps: int
    compile_ms: float = float("nan")

    def to_dict(self) -> dict[str, float | int]:
        """Flat dictionary: ``ace, mce, ave, mve`` (true), ``*_measured``, solver figures."""
        out: dict[str, float | int] = dict(asdict(self.true))
        out.update({f"{k}_measured": v for k, v in asdict(self.measured).items()})
        out.update(
            solve_ms_p50=self.solve_ms_p50,
            solve_ms_p99=self.solve_ms_p99,
            solve_ms_max=self.solve_ms_max,
            compile_ms=self.compile_ms,
            fallback_steps=self.fallback_steps,
            safe_stop_steps=self.safe_stop_steps,
            steps=self.steps,
        )
        return out


def _finite_1d(name: str, a: ArrayLike) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"{name} has {bad.size} non-finite values (first at index {bad[0]})")
    return arr


def tracking_errors(cte: ArrayLike, v: ArrayLike, v_ref: ArrayLike) -> TrackingErrors:
    """ACE, MCE, AVE, MVE from per-step cross-track errors and speeds.

    Args:
        cte: signed cross-track error ``[T]`` m.
        v: speed ``[T]`` m/s.
        v_ref: reference speed at the closest reference point ``[T]`` m/s.
    """
    e = _finite_1d("cte", cte)
    vv = _finite_1d("v", v)
    vr = _finite_1d("v_ref", v_ref)
    if not e.size == vv.size == vr.size:
        raise ValueError(f"lengths differ: cte {e.size}, v {vv.size}, v_ref {vr.size}")
    ae, av = np.abs(e), np.abs(vv - vr)
    return TrackingErrors(
        ace=float(ae.mean()), mce=float(ae.max()), ave=float(av.mean()), mve=float(av.max())
    )


def run_metrics(log: pd.DataFrame) -> RunMetrics:
    """Every figure of one run from its run log (columns :data:`RUN_COLUMNS`)."""
    missing = [c for c in RUN_COLUMNS if c not in log.columns]
    if missing:
        raise ValueError(f"run log lacks columns {missing} (has {list(log.columns)})")
    if len(log) == 0:
        raise ValueError("run log has no rows")
    solve_all = log["solve_ms"].to_numpy(dtype=np.float64)
    finite = np.isfinite(solve_all)
    first = np.flatnonzero(finite)
    if "iterations" in log.columns:
        ran = np.flatnonzero(finite & (log["iterations"].to_numpy(dtype=np.float64) > 0))
        first = ran if ran.size else first
    compile_ms = float(solve_all[first[0]]) if first.size else float("nan")
    warm = finite.copy()
    if first.size:
        warm[first[0]] = False
    solve = solve_all[warm]
    if solve.size == 0:
        solve = np.array([np.nan])
    v_ref_meas = log["v_ref_meas"] if "v_ref_meas" in log.columns else log["v_ref"]
    has_fix = (
        np.isfinite(log["cte_meas"].to_numpy(float))
        & np.isfinite(log["v_meas"].to_numpy(float))
        & np.isfinite(v_ref_meas.to_numpy(float))
    )
    if not has_fix.any():
        raise ValueError("run log has no row with a GPS fix (cte_meas, v_meas all non-finite)")
    return RunMetrics(
        true=tracking_errors(log["cte_true"], log["v_true"], log["v_ref"]),
        measured=tracking_errors(
            log["cte_meas"][has_fix], log["v_meas"][has_fix], v_ref_meas[has_fix]
        ),
        solve_ms_p50=float(np.percentile(solve, 50)),
        solve_ms_p99=float(np.percentile(solve, 99)),
        solve_ms_max=float(np.max(solve)),
        fallback_steps=int(np.sum(log["fallback"].to_numpy(dtype=bool))),
        safe_stop_steps=int(np.sum(log["safe_stop"].to_numpy(dtype=bool))),
        steps=len(log),
        compile_ms=compile_ms,
    )
