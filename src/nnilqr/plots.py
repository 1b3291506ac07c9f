"""Figures of a closed-loop run, the paper's set (Figures 4-9): matplotlib with the Agg backend.

- path against the reference (true and GPS-measured positions);
- commanded against actual speed, with the reference speed;
- the commands over time with their bounds drawn: pedal, brake and steering rate (GEM) or
  v and ω commands (Warthog).

Run-log columns used: ``t, x_true, y_true, x_meas, y_meas, v_true, v_ref, u_<control>`` for
each control name (see sim.py), plus ``cte_true`` for the error panel.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd
from numpy.typing import ArrayLike


def plot_path(
    log: pd.DataFrame,
    ref_x: ArrayLike,
    ref_y: ArrayLike,
    out: Path,
    title: str = "",
    others: Sequence[tuple[str, pd.DataFrame]] = (),
) -> Path:
    """Driven path (true, and GPS as dots) over the reference; ``others`` adds labelled paths."""
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ax.plot(ref_x, ref_y, "k--", lw=1.2, label="reference")
    if {"x_meas", "y_meas"} <= set(log.columns):
        ax.plot(log["x_meas"], log["y_meas"], ".", ms=1.5, color="0.6", label="GPS (measured)")
    ax.plot(log["x_true"], log["y_true"], lw=1.6, label="vehicle (true)")
    for name, other in others:
        ax.plot(other["x_true"], other["y_true"], lw=1.0, label=name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "path")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out)


def plot_speed(log: pd.DataFrame, out: Path, speed_command: str | None = None) -> Path:
    """Reference, commanded (when the vehicle has a speed command) and actual speed."""
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    t = log["t"]
    ax.plot(t, log["v_ref"], "k--", lw=1.2, label="reference speed")
    if speed_command is not None and f"u_{speed_command}" in log.columns:
        ax.plot(t, log[f"u_{speed_command}"], lw=1.0, label=f"commanded ({speed_command})")
    ax.plot(t, log["v_true"], lw=1.5, label="actual speed")
    ax.set_ylabel("speed [m/s]")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    ax2.plot(t, log["cte_true"], lw=1.2, label="cross-track error (true)")
    if "cte_meas" in log.columns:
        ax2.plot(t, log["cte_meas"], lw=0.8, alpha=0.7, label="cross-track error (GPS)")
    ax2.axhline(0.0, color="k", lw=0.6)
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("error [m]")
    ax2.legend(loc="best", fontsize=8)
    ax2.grid(alpha=0.3)
    return _save(fig, out)


def plot_commands(
    log: pd.DataFrame,
    control_names: Sequence[str],
    control_units: Sequence[str],
    lower: Sequence[float],
    upper: Sequence[float],
    out: Path,
) -> Path:
    """One panel per command with its bounds drawn as red dashed lines."""
    m = len(control_names)
    fig, axes = plt.subplots(m, 1, figsize=(8, 2.2 * m), sharex=True, squeeze=False)
    t = log["t"]
    for i, (name, unit) in enumerate(zip(control_names, control_units, strict=True)):
        ax = axes[i, 0]
        ax.plot(t, log[f"u_{name}"], lw=1.0)
        for b in (lower[i], upper[i]):
            ax.axhline(b, color="r", ls="--", lw=0.8)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, out)


def _save(fig: plt.Figure, out: Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_validation(
    model: Any,
    x: ArrayLike,
    u: ArrayLike,
    segment: ArrayLike,
    out: Path,
    *,
    coverage: Any = None,
    horizon_s: float = 3.0,
    seconds: float = 30.0,
    title: str = "",
) -> Path:
    """What a model does on a log: open-loop rollouts against the measured signals, and where
    the log lies in the training coverage.

    Top row, one panel per state: the measured state over the first ``seconds`` of the longest
    segment, with MLP and ARX rollouts restarted from the measured state every ``horizon_s``.
    Bottom row: the log's (state 0, state 1) and (command 0, command 1) (or the first two
    channels of x, u) against the training ranges (dashed box: min/max, dotted: 1-99 %),
    samples with an OOD score above 1 in red.

    Args:
        model: an :class:`~nnilqr.dynamics.MLPModel` (with its ARX baseline).
        x: ``[K, n]`` measured states; u: ``[K, m]``; segment: ``[K]`` (time order).
        out: the figure file (``.png``/``.svg``/``.pdf``).
        coverage: the model's :class:`~nnilqr.coverage.Coverage` (None: no ranges, no colours).
    """
    import numpy as np

    from nnilqr.validation import _arx_rollout, _mlp_rollout

    X, U = np.asarray(x, float), np.asarray(u, float)
    seg = np.asarray(segment)
    n = X.shape[1]
    ids, counts = np.unique(seg, return_counts=True)
    rows = np.flatnonzero(seg == ids[np.argmax(counts)])
    rows = rows[: max(2, round(seconds / model.dt))]
    H = max(1, round(horizon_s / model.dt))
    starts = rows[::H][: max(1, (rows.size - 1) // H)]
    idx = starts[:, None] + np.arange(H)[None, :]
    idx = idx[idx[:, -1] <= rows[-1]] if idx.size else idx
    starts = idx[:, 0] if idx.size else starts[:0]
    fig, axes = plt.subplots(2, max(n, 2), figsize=(5 * max(n, 2), 7), squeeze=False)
    t = (rows - rows[0]) * model.dt
    units = list(model.state_units) or [""] * n
    arx = model.arx
    pm = np.asarray(_mlp_rollout(model, X[starts], U[idx])) if idx.size else None
    pa = (
        np.asarray(_arx_rollout(arx.A, arx.B, arx.c, X[starts], U[idx]))
        if idx.size and arx is not None
        else None
    )
    for i in range(n):
        ax = axes[0, i]
        ax.plot(t, X[rows, i], "k-", lw=1.2, label="measured")
        for j in range(idx.shape[0] if idx.size else 0):
            tt = (idx[j] + 1 - rows[0]) * model.dt
            ax.plot(tt, pm[j, :, i], "C0-", lw=1, label="MLP rollout" if j == 0 else None)
            if pa is not None:
                ax.plot(tt, pa[j, :, i], "C1--", lw=1, label="ARX rollout" if j == 0 else None)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"{model.state_names[i]} [{units[i]}]")
        ax.set_title(f"{model.state_names[i]}: {horizon_s:g} s rollouts")
        ax.legend(fontsize=8)
    Z = np.concatenate([X, U], axis=1)
    names = [*model.state_names, *model.control_names]
    all_units = [*units, *(list(model.control_units) or [""] * U.shape[1])]
    pairs = (
        [(0, 1), (n, n + 1)]
        if n >= 2 and U.shape[1] >= 2
        else [(0, n), (0, min(n + 1, Z.shape[1] - 1))]
    )
    bad = coverage.score(X, U) > 1.0 if coverage is not None else np.zeros(len(Z), bool)
    for k, (a, b) in enumerate(pairs):
        ax = axes[1, k]
        ax.plot(Z[~bad, a], Z[~bad, b], ".", ms=2, color="C0", alpha=0.4, label="in coverage")
        if bad.any():
            ax.plot(Z[bad, a], Z[bad, b], ".", ms=2, color="C3", alpha=0.6, label="OOD score > 1")
        if coverage is not None:
            for lo, hi, ls in (
                (coverage.minimum, coverage.maximum, "--"),
                (coverage.q_low, coverage.q_high, ":"),
            ):
                ax.add_patch(
                    plt.Rectangle(
                        (lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b], fill=False, ls=ls, color="k"
                    )
                )
        ax.set_xlabel(f"{names[a]} [{all_units[a]}]")
        ax.set_ylabel(f"{names[b]} [{all_units[b]}]")
        ax.set_title("log vs training ranges (dashed: min-max, dotted: 1-99 %)", fontsize=9)
        ax.legend(fontsize=8)
    for k in range(len(pairs), axes.shape[1]):
        axes[1, k].axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out)
