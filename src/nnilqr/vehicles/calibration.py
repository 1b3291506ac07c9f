"""What every plant calibration shares: its report and its replay windows.

A plant is calibrated against a real log by replaying the logged commands open loop over short
windows, each re-initialised at the logged state, and fitting the plant's free parameters to the
measured response (scipy.optimize). Each vehicle module implements the replay of its own plant;
this module holds the one report type and the one window helper they all use.

Shapes: ``segment [T]`` ids of contiguous, evenly spaced runs of rows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class CalibrationReport:
    """What a calibration did and how well the result replays the fitting windows.

    Attributes:
        free: names of the fitted parameters ``[k]``.
        initial: their starting values ``[k]``.
        fitted: their fitted values ``[k]``.
        channels: the compared channels, with units (``("v m/s", "w rad/s")``).
        rmse_initial: replay RMSE per channel with the starting parameters.
        rmse_fitted: replay RMSE per channel with the fitted parameters.
        windows: number of replay windows fitted.
        evaluations: objective evaluations the optimizer used (the budget is
            ``max_evaluations``).
        success: the optimizer's success flag.
        message: the optimizer's message.
    """

    free: tuple[str, ...]
    initial: tuple[float, ...]
    fitted: tuple[float, ...]
    channels: tuple[str, ...]
    rmse_initial: tuple[float, ...]
    rmse_fitted: tuple[float, ...]
    windows: int
    evaluations: int
    success: bool
    message: str

    def __post_init__(self) -> None:
        k = len(self.free)
        if len(self.initial) != k or len(self.fitted) != k:
            raise ValueError("CalibrationReport: free, initial and fitted differ in length")
        c = len(self.channels)
        if len(self.rmse_initial) != c or len(self.rmse_fitted) != c:
            raise ValueError("CalibrationReport: channels and the RMSE tuples differ in length")

    def summary(self) -> str:
        """One line: fitted values, RMSE before -> after per channel, budget used."""
        fitted = dict(zip(self.free, (round(x, 5) for x in self.fitted), strict=True))
        start = dict(zip(self.free, (round(x, 5) for x in self.initial), strict=True))
        rmse = ", ".join(
            f"{ch.split()[0]} {a:.4f} -> {b:.4f} {' '.join(ch.split()[1:])}".rstrip()
            for ch, a, b in zip(self.channels, self.rmse_initial, self.rmse_fitted, strict=True)
        )
        return (
            f"fitted {fitted} from {start}: fit-window RMSE {rmse} ({self.evaluations} "
            f"evaluations, {self.windows} windows; {self.message})"
        )


@dataclass(frozen=True)
class CalibrationJob:
    """What a vehicle's calibration (``VehicleDef.calibration``) is asked to do.

    Attributes:
        log: a uniform :class:`nnilqr.logs.Log` at the vehicle's ``dt`` holding its
            ``calibration_channels``.
        fit: ``[T]`` bool, the rows of the whole replay windows to fit on.
        held: ``[T]`` bool, the held-out rows the result table compares on.
        segment: ``[T]`` ids of the runs no replay window may cross.
        terrain: the ground the log was driven on (plants with terrains), or None.
        free: names of the parameters to fit, or None for the vehicle's default set.
        start: a plant parameter TOML to start from, or None for the defaults.
        window_s: replay window length, s.
        budget: objective evaluations the optimizer may use.
        progress: called with (evaluations, cost) as the fit goes, or None.
    """

    log: Any
    fit: NDArray[np.bool_]
    held: NDArray[np.bool_]
    segment: NDArray[np.int64]
    terrain: str | None = None
    free: tuple[str, ...] | None = None
    start: Path | None = None
    window_s: float = 10.0
    budget: int = 60
    progress: Callable[[int, float], None] | None = None


@dataclass(frozen=True)
class CalibrationResult:
    """What a vehicle's calibration returns to the command line.

    Attributes:
        params: the fitted plant parameters (the vehicle's own parameter object).
        report: the fit (:class:`CalibrationReport`).
        columns: names of the held-out RMSE columns, with units (``"v RMSE m/s"``).
        rows: ``(label, values)`` per model compared on the held-out windows (the fitted plant,
            the start parameters, a first-order lag); ``values`` in ``columns`` order.
        write: ``write(path)`` saves ``params`` as the TOML that the plant factory reads.
    """

    params: Any
    report: CalibrationReport
    columns: tuple[str, ...]
    rows: tuple[tuple[str, tuple[float, ...]], ...]
    write: Callable[[Path], None]


Calibrate = Callable[[CalibrationJob], CalibrationResult]
"""``calibrate(job) -> CalibrationResult``: fit a plant's free parameters to a real log by
open-loop replay of its commands (each vehicle's own replay, this module's windows)."""


def replay_windows(
    segment: ArrayLike, dt: float, window_s: float = 10.0, min_s: float | None = None
) -> list[tuple[int, int]]:
    """Cut a log into replay windows that never cross a change of ``segment``.

    A window holds ``round(window_s / dt)`` rows; consecutive windows of a run share their
    boundary row (one window's last state is the next one's start). A run's tail shorter than
    ``min_s`` seconds of rows (default, and at most, ``window_s``: only whole windows) is left
    out. A run of
    exactly one window's rows (a time block of ``window_s`` seconds) gives one window.

    Args:
        segment: ``[T]`` segment id per row.
        dt: row spacing, s.
        window_s: window length, s.
        min_s: shortest tail window kept, s (None: ``window_s``).

    Returns:
        ``[(start, stop), ...]`` row ranges: a window replays the commands of rows
        ``start .. stop - 2`` and compares rows ``start + 1 .. stop - 1``.

    Raises:
        ValueError: a window shorter than two rows, or a non-positive ``dt``.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"replay_windows: dt must be positive, got {dt}")
    seg = np.asarray(segment)
    n = round(window_s / dt)
    if n < 2:
        raise ValueError(f"replay_windows: window_s={window_s} is shorter than two rows at dt={dt}")
    n_min = n if min_s is None else min(n, max(round(min_s / dt), 2))
    out: list[tuple[int, int]] = []
    edges = np.flatnonzero(np.diff(seg) != 0) + 1
    starts = np.concatenate([[0], edges]).astype(int)
    stops = np.concatenate([edges, [seg.size]]).astype(int)
    for a, b in zip(starts.tolist(), stops.tolist(), strict=True):
        k = a
        while b - k >= n_min:
            stop = min(k + n, b)
            out.append((k, stop))
            if stop == b:
                break
            k = stop - 1
    return out
