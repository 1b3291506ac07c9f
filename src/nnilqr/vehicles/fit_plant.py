"""Calibration of a vehicle file's plant: fit ``[plant]`` parameters to a real log.

Every vehicle file gets this calibration (``VehicleDef.calibration``, used by ``nnilqr
calibrate --vehicle PATH.toml``), whatever its family: the logged commands are replayed open
loop through the family's own plant (``plants.py``) over :func:`~nnilqr.vehicles.calibration.
replay_windows` windows, each re-initialised at the logged state, and the free parameters are
fitted to the measured response with ``scipy.optimize.least_squares``.

- Re-initialisation: the family's learned states (the vehicle's state names) from the log's
  first row of the window; the steering angle from a logged ``steer`` channel where there is
  one (clipped to ``max_steer``; the kinematic bicycle starts straight otherwise); the lagged
  actuator states (acceleration, drive and brake force) at the steady value of the window's
  first command. Process noise is switched off for the replay.
- Residual: the replay error of every learned state on every compared row, each channel
  divided by its replay RMSE with the start parameters (at least a tenth of the channel's
  spread), so that m/s and rad/s weigh alike and every channel's relative improvement counts
  the same (a small, noisy channel such as a lateral velocity does not dominate).
- Parameters: scaled to ``z in [0, 1]`` between their bounds (:func:`free_bounds`): lags
  (s) in ``[0.005, 2]`` and gains by the table :data:`ABSOLUTE_BOUNDS`, log-scaled; resistances
  that may vanish (:data:`MAY_VANISH`) linear from 0; every other parameter log-scaled within
  a factor :data:`RELATIVE_RANGE` of its start value. Bounded trust-region least squares with
  forward differences of :data:`DIFF_STEP` in ``z``.
- Budget: ``budget`` counts every replay of the fitting windows, the finite differences
  included; when it is spent the best parameters seen are returned.
- Held-out comparison: the fitted plant, the start parameters and a naive per-channel
  first-order lag (:class:`LagBaseline`, least squares on the fitting rows), replayed over the
  held-out windows in the same way.

Shapes: a uniform log of ``T`` rows; ``X [T, n]`` logged learned states, ``U [T, m]`` logged
commands (command ``k`` applied from row ``k``), ``segment [T]`` run ids.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nnilqr.vehicles.calibration import (
    Calibrate,
    CalibrationJob,
    CalibrationReport,
    CalibrationResult,
    replay_windows,
)
from nnilqr.vehicles.families import Vehicle, build_plant, override_params

__all__ = [
    "ABSOLUTE_BOUNDS",
    "DEFAULT_FREE",
    "LagBaseline",
    "calibration",
    "calibration_channels",
    "fit_plant",
    "free_bounds",
    "replay",
    "write_plant_toml",
]

#: the parameters fitted when ``--free`` names none: the pedal (or velocity) maps and the lags
DEFAULT_FREE: Mapping[str, tuple[str, ...]] = {
    "unicycle": ("v_tau", "w_tau", "v_gain", "w_gain"),
    "kinematic-bicycle": (
        "accel_max", "top_speed", "brake_decel", "rolling", "drag", "throttle_tau", "steer_tau",
    ),
    "dynamic-single-track": (
        "drive_force_max", "brake_force", "coast_force", "drag_area", "throttle_tau",
        "brake_tau", "cornering_stiffness",
    ),
}  # fmt: skip

#: bounds of parameters whose sensible range does not scale with the start value (log-scaled)
ABSOLUTE_BOUNDS: Mapping[str, tuple[float, float]] = {
    "v_tau": (0.005, 2.0),
    "w_tau": (0.005, 2.0),
    "throttle_tau": (0.005, 2.0),
    "brake_tau": (0.005, 2.0),
    "steer_tau": (0.005, 2.0),
    "v_gain": (0.05, 2.0),
    "w_gain": (0.05, 2.0),
    "friction": (0.3, 2.5),
}

#: parameters that may be zero: linear bounds ``[0, max(RELATIVE_RANGE * start, hi(params))]``
MAY_VANISH: Mapping[str, Callable[[Any], float]] = {
    "rolling": lambda q: 2.0,  # m/s^2
    "drag": lambda q: 1.0,  # 1/s
    "coast_force": lambda q: 2.0 * q.mass,  # N: 2 m/s^2 of deceleration
    "drag_area": lambda q: 2.0,  # m^2
}

#: every other parameter is fitted within [start / RELATIVE_RANGE, start * RELATIVE_RANGE]
RELATIVE_RANGE = 5.0
#: forward-difference step in the scaled parameters z
DIFF_STEP = 0.01
#: residual of a row the plant could not replay (a rejected parameter set, a non-finite state)
_PENALTY = 1e3


# ---------------------------------------------------------------------------------- bounds
@dataclass(frozen=True)
class _Free:
    """One free parameter and its scaling ``z in [0, 1] -> value``."""

    name: str
    lo: float
    hi: float
    log: bool

    def value(self, z: float) -> float:
        z = min(1.0, max(0.0, z))
        if self.log:
            return self.lo * (self.hi / self.lo) ** z
        return self.lo + z * (self.hi - self.lo)

    def z(self, value: float) -> float:
        if self.log:
            out = math.log(value / self.lo) / math.log(self.hi / self.lo)
        else:
            out = (value - self.lo) / (self.hi - self.lo)
        return min(1.0, max(0.0, out))


def free_bounds(
    vehicle: Vehicle, params: Any, free: Sequence[str]
) -> dict[str, tuple[float, float]]:
    """``name -> (lower, upper)`` of each free parameter around the start ``params`` (module
    docstring).

    Raises:
        ValueError: an unknown parameter, or one that starts at 0 and has no natural scale
            (start it elsewhere with ``--start``).
    """
    return {f.name: (f.lo, f.hi) for f in _free_set(vehicle, params, free)}


def _free_set(vehicle: Vehicle, params: Any, free: Sequence[str]) -> list[_Free]:
    known = [f.name for f in dataclasses.fields(params)]
    if not free:
        raise ValueError("calibrate: free must name at least one parameter")
    out = []
    for name in free:
        if name not in known:
            raise ValueError(
                f"calibrate: {name!r} is not a parameter of the {vehicle.family.name} plant; "
                f"known: {', '.join(known)}"
            )
        start = float(getattr(params, name))
        if name == "process_noise":
            raise ValueError("calibrate: process_noise cannot be fitted (the replay is noise-free)")
        if name in ABSOLUTE_BOUNDS:
            lo, hi = ABSOLUTE_BOUNDS[name]
            out.append(_Free(name, min(lo, start) if start > 0 else lo, max(hi, start), True))
        elif name in MAY_VANISH:
            hi = max(RELATIVE_RANGE * start, MAY_VANISH[name](params))
            out.append(_Free(name, 0.0, hi, False))
        elif start > 0:
            out.append(_Free(name, start / RELATIVE_RANGE, start * RELATIVE_RANGE, True))
        else:
            raise ValueError(
                f"calibrate: {name!r} starts at {start}, which gives no range to search; "
                "start from a non-zero value (--start FILE.toml)"
            )
    if len(set(free)) != len(free):
        raise ValueError(f"calibrate: free names a parameter twice: {list(free)}")
    return out


# ---------------------------------------------------------------------------------- replay
def calibration_channels(vehicle: Vehicle) -> tuple[str, ...]:
    """Log channels the calibration reads: the learned states, the commands and, when logged
    (optional), the steering angle ``steer``."""
    spec = vehicle.spec
    names = (*spec.state_names, *spec.control_names)
    if vehicle.family.name != "unicycle" and "steer" not in names:
        names = (*names, "steer")
    return names


def _lag_state(plant: Any, family: str, u: NDArray[np.float64], v: float) -> dict[str, float]:
    """The lagged actuator states at the steady value of command ``u [m]`` at speed ``v``."""
    lo, hi = plant.spec.lower_array, plant.spec.upper_array
    u = np.clip(np.where(np.isfinite(u), u, np.asarray(plant.spec.safe_command)), lo, hi)
    if family == "kinematic-bicycle":
        a = plant.accel_target(float(u[0]), float(u[1]), v)
        return {"accel": a, "drive": a}
    if family == "dynamic-single-track":
        drive, brake = plant.force(float(u[0]), float(u[1]), v)
        return {"drive_force": drive, "brake_force": brake}
    return {}


def replay(
    vehicle: Vehicle,
    params: Any,
    X: NDArray[np.float64],
    U: NDArray[np.float64],
    windows: Sequence[tuple[int, int]],
    steer: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Open-loop replay of each window through the family plant with ``params``.

    Args:
        vehicle: the vehicle file's family, spec and geometry.
        params: plant parameters (the family's dataclass); process noise is ignored.
        X: ``[T, n]`` logged learned states (``spec.state_names``).
        U: ``[T, m]`` logged commands.
        windows: ``[(start, stop), ...]`` from ``replay_windows``.
        steer: ``[T]`` logged steering angle (rad), or None.

    Returns:
        ``[T, n]`` predicted states, NaN outside the compared rows (``start + 1 .. stop - 1``).

    Raises:
        ValueError: parameters the plant rejects.
    """
    family = vehicle.family.name
    if getattr(params, "process_noise", 0.0):
        params = dataclasses.replace(params, process_noise=0.0)
    plant = build_plant(vehicle, params)
    names = vehicle.spec.state_names
    idx = [plant.state_names.index(n) for n in names]
    max_steer = float(vehicle.geometry.get("max_steer", 0.0))
    pred = np.full(X.shape, np.nan)
    for a, b in windows:
        start = {n: float(x) for n, x in zip(names, X[a], strict=True)}
        if family != "unicycle":
            start[names[0]] = max(0.0, start[names[0]])
            if steer is not None and math.isfinite(steer[a]):
                start["steer"] = min(max_steer, max(-max_steer, float(steer[a])))
            start.update(_lag_state(plant, family, U[a], start[names[0]]))
        plant.reset(seed=0, state=start)
        for k in range(a, b - 1):
            s = plant.step(U[k])
            pred[k + 1] = s[idx]
    return pred


def _rmse(pred: NDArray[np.float64], meas: NDArray[np.float64]) -> tuple[float, ...]:
    """RMSE per channel ``[n]`` over the rows where ``pred [T, n]`` is finite."""
    ok = np.isfinite(pred).all(axis=1)
    if not ok.any():
        return tuple(float("nan") for _ in range(pred.shape[1]))
    e = pred[ok] - meas[ok]
    return tuple(float(x) for x in np.sqrt(np.mean(e * e, axis=0)))


# ---------------------------------------------------------------------------------- baseline
@dataclass(frozen=True)
class LagBaseline:
    """The naive model: one first-order lag per learned state, driven by all commands,
    ``dy_c/dt = (offset_c + gains_c . u - y_c) / tau_c`` (forward Euler at ``dt``).

    Attributes:
        offset: ``[n]`` target at zero command.
        gains: ``[n][m]`` steady-state gain of each command.
        tau: ``[n]`` time constants, s (at least one period).
        nonnegative: ``[n]`` channels kept >= 0 in a replay (the pedal families' speed).
    """

    offset: tuple[float, ...]
    gains: tuple[tuple[float, ...], ...]
    tau: tuple[float, ...]
    nonnegative: tuple[bool, ...]

    @classmethod
    def fit(
        cls,
        X: NDArray[np.float64],
        U: NDArray[np.float64],
        segment: NDArray[np.int64],
        dt: float,
        nonnegative: tuple[bool, ...],
    ) -> LagBaseline:
        """Least squares of ``(y[k+1] - y[k]) / dt`` on ``[1, u[k], y[k]]`` per channel over
        consecutive rows of one run (``X [T, n]``, ``U [T, m]``, ``segment [T]``)."""
        ok = np.flatnonzero(
            (segment[1:] == segment[:-1])
            & np.isfinite(X[1:]).all(axis=1)
            & np.isfinite(X[:-1]).all(axis=1)
            & np.isfinite(U[:-1]).all(axis=1)
        )
        if ok.size < U.shape[1] + 2:
            raise ValueError(f"first-order lag: only {ok.size} usable rows")
        offsets, gains, taus = [], [], []
        for c in range(X.shape[1]):
            A = np.column_stack([np.ones(ok.size), U[ok], X[ok, c]])
            y = (X[ok + 1, c] - X[ok, c]) / dt
            coef, *_ = np.linalg.lstsq(A, y, rcond=None)
            rate = float(np.clip(-coef[-1], 1e-3, 1.0 / dt))  # 1/tau, stable under Euler
            tau = 1.0 / rate
            offsets.append(float(coef[0]) * tau)
            gains.append(tuple(float(g) * tau for g in coef[1:-1]))
            taus.append(tau)
        return cls(tuple(offsets), tuple(gains), tuple(taus), tuple(nonnegative))

    def replay(
        self,
        X: NDArray[np.float64],
        U: NDArray[np.float64],
        windows: Sequence[tuple[int, int]],
        dt: float,
    ) -> NDArray[np.float64]:
        """``[T, n]`` replay of each window from its logged first row, as :func:`replay`."""
        off, g = np.asarray(self.offset), np.asarray(self.gains)
        rate, floor = dt / np.asarray(self.tau), np.asarray(self.nonnegative)
        pred = np.full(X.shape, np.nan)
        u_all = np.where(np.isfinite(U), U, 0.0)
        for a, b in windows:
            y = X[a].astype(np.float64).copy()
            for k in range(a, b - 1):
                y = y + (off + g @ u_all[k] - y) * rate
                y = np.where(floor, np.maximum(y, 0.0), y)
                pred[k + 1] = y
        return pred


# ---------------------------------------------------------------------------------- fit
class _BudgetSpent(Exception):
    """Raised inside the optimizer when the evaluation budget is spent."""


def fit_plant(
    vehicle: Vehicle,
    X: NDArray[np.float64],
    U: NDArray[np.float64],
    segment: NDArray[np.int64],
    *,
    start: Any = None,
    free: Sequence[str] | None = None,
    steer: NDArray[np.float64] | None = None,
    window_s: float = 10.0,
    budget: int = 60,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[Any, CalibrationReport]:
    """Fit the family plant's free parameters to a log by open-loop replay (module docstring).

    Args:
        vehicle: the vehicle file (family, spec, geometry, ``[plant]`` parameters).
        X: ``[T, n]`` logged learned states.
        U: ``[T, m]`` logged commands.
        segment: ``[T]`` run ids; no window crosses a change.
        start: starting parameters (default: the file's ``[plant]``).
        free: parameters to fit (default :data:`DEFAULT_FREE` of the family).
        steer: ``[T]`` logged steering angle, or None.
        window_s: replay window, s.
        budget: replays of the fitting windows the fit may use (finite differences included).
        progress: called with (evaluations, mean squared scaled residual) after each replay.

    Returns:
        ``(fitted parameters, CalibrationReport)``.

    Raises:
        ValueError: bad shapes, no whole window, an unknown or unscalable free parameter.
    """
    from scipy.optimize import least_squares

    base = vehicle.params if start is None else start
    names = tuple(DEFAULT_FREE[vehicle.family.name] if free is None else free)
    frees = _free_set(vehicle, base, names)
    dt = vehicle.spec.dt
    X, U, seg = _check(vehicle, X, U, segment)
    wins = replay_windows(seg, dt, window_s, min_s=1.0)
    if not wins:
        raise ValueError(f"calibrate: the log has no run of at least 1 s ({seg.size} rows)")
    if budget < 1:
        raise ValueError(f"calibrate: budget must be >= 1, got {budget}")
    compared = np.zeros(seg.size, dtype=bool)
    for a, b in wins:
        compared[a + 1 : b] = True
    meas = X[compared]

    def params_of(z: NDArray[np.float64]) -> Any:
        vals = {f.name: f.value(float(zi)) for f, zi in zip(frees, z, strict=True)}
        return dataclasses.replace(base, **vals)

    def error(z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Replay error ``[rows, n]`` on the compared rows (NaN: not replayable)."""
        try:
            return replay(vehicle, params_of(z), X, U, wins, steer)[compared] - meas
        except ValueError:  # a parameter combination the plant rejects
            return np.full(meas.shape, np.nan)

    # each channel in units of its start replay error (at least a tenth of its spread), so that
    # every channel's relative improvement counts alike
    z0 = np.array([f.z(float(getattr(base, f.name))) for f in frees])
    e0 = error(z0)
    spread = np.nanstd(meas, axis=0)
    with np.errstate(invalid="ignore"):
        scale = np.fmax(np.sqrt(np.nanmean(e0 * e0, axis=0)), 0.1 * spread)
    scale = np.where(np.isfinite(scale) & (scale > 1e-12), scale, 1.0)

    def scaled(e: NDArray[np.float64]) -> NDArray[np.float64]:
        r = (e / scale).ravel(order="F")  # channel-major: [n * rows]
        return np.where(np.isfinite(r), r, _PENALTY)

    cache: dict[bytes, NDArray[np.float64]] = {}
    best: list[Any] = [math.inf, None]

    def record(key: bytes, z: NDArray[np.float64], r: NDArray[np.float64]) -> None:
        cache[key] = r
        cost = float(np.mean(r * r))
        if cost < best[0]:
            best[0], best[1] = cost, z.copy()
        if progress is not None:
            progress(len(cache), cost)

    def fun(z: NDArray[np.float64]) -> NDArray[np.float64]:
        z = np.clip(np.asarray(z, dtype=np.float64), 0.0, 1.0)
        key = z.tobytes()
        if key in cache:
            return cache[key]
        if len(cache) >= budget:
            raise _BudgetSpent
        record(key, z, scaled(error(z)))
        return cache[key]

    def jac(z: NDArray[np.float64]) -> NDArray[np.float64]:
        z = np.clip(np.asarray(z, dtype=np.float64), 0.0, 1.0)
        r0 = fun(z)
        cols = []
        for i in range(z.size):
            step = DIFF_STEP if z[i] + DIFF_STEP <= 1.0 else -DIFF_STEP
            zi = z.copy()
            zi[i] += step
            cols.append((fun(zi) - r0) / step)
        return np.column_stack(cols)

    z0 = np.clip(z0, 0.0, 1.0)
    record(z0.tobytes(), z0, scaled(e0))
    r0 = cache[z0.tobytes()]
    try:
        sol = least_squares(fun, z0, jac=jac, bounds=(0.0, 1.0), method="trf", max_nfev=budget)
        message, success = str(sol.message), bool(sol.success)
    except _BudgetSpent:
        message, success = f"the budget of {budget} evaluations is spent", False
    z_fit = best[1]
    fitted = params_of(z_fit)
    rf = cache[np.clip(z_fit, 0.0, 1.0).tobytes()]
    n_rows = int(compared.sum())

    def rmse(r: NDArray[np.float64]) -> tuple[float, ...]:
        e = r.reshape(len(scale), n_rows) * scale[:, None]
        return tuple(float(x) for x in np.sqrt(np.mean(e * e, axis=1)))

    spec = vehicle.spec
    report = CalibrationReport(
        free=names,
        initial=tuple(float(getattr(base, n)) for n in names),
        fitted=tuple(float(getattr(fitted, n)) for n in names),
        channels=tuple(f"{n} {u}" for n, u in zip(spec.state_names, spec.state_units, strict=True)),
        rmse_initial=rmse(r0),
        rmse_fitted=rmse(rf),
        windows=len(wins),
        evaluations=len(cache),
        success=success,
        message=message,
    )
    return fitted, report


def _check(
    vehicle: Vehicle, X: Any, U: Any, segment: Any
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    X = np.asarray(X, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    seg = np.asarray(segment)
    n, m = len(vehicle.spec.state_names), len(vehicle.spec.control_names)
    if X.ndim != 2 or X.shape[1] != n:
        raise ValueError(f"calibrate: states must have shape [T, {n}], got {X.shape}")
    if U.shape != (X.shape[0], m):
        raise ValueError(f"calibrate: commands must have shape [{X.shape[0]}, {m}], got {U.shape}")
    if seg.shape != (X.shape[0],):
        raise ValueError(f"calibrate: segment must have shape [{X.shape[0]}], got {seg.shape}")
    return X, U, seg.astype(np.int64)


# ---------------------------------------------------------------------------------- output
def write_plant_toml(
    vehicle: Vehicle, params: Any, path: Path, report: CalibrationReport | None = None
) -> None:
    """Write ``params`` as a ``[plant]`` table (every parameter, SI) that ``--plant FILE.toml``
    (``families.override_params``) reads back exactly; a comment header says what was fitted."""
    lines = [f"# {vehicle.spec.name} plant parameters (SI), written by nnilqr calibrate"]
    lines.append(f"# vehicle file: {vehicle.source}")
    if report is not None:
        lines.append(f"# fitted: {', '.join(report.free)}")
        lines.append(f"# {report.summary()}")
    lines.append("")
    lines.append("[plant]")
    for f in dataclasses.fields(params):
        lines.append(f"{f.name} = {float(getattr(params, f.name))!r}")
    Path(path).write_text("\n".join(lines) + "\n")


def calibration(vehicle: Vehicle) -> Calibrate:
    """``VehicleDef.calibration`` of a vehicle file (``calibration.Calibrate``): fit on the
    job's ``fit`` rows of a uniform log, compare the fitted plant, the start parameters and a
    first-order lag on its ``held`` rows (RMSE of every learned state). File plants know one
    ground, so ``job.terrain`` is not used."""
    spec = vehicle.spec

    def calibrate(job: CalibrationJob) -> CalibrationResult:
        """Fit on ``job.log``'s ``fit`` rows, compare on its ``held`` rows (masks ``[T]``)."""
        log, fit, held, segment = job.log, job.fit, job.held, job.segment
        start, free, window_s = job.start, job.free, job.window_s
        X = np.column_stack([np.asarray(log[n], dtype=np.float64) for n in spec.state_names])
        U = np.column_stack([np.asarray(log[n], dtype=np.float64) for n in spec.control_names])
        steer = None
        if vehicle.family.name != "unicycle" and "steer" in log:
            steer = np.asarray(log["steer"], dtype=np.float64)
        seg = np.asarray(segment)
        x0 = vehicle.params if start is None else override_params(vehicle, Path(start))
        st_fit = None if steer is None else steer[fit]
        params, report = fit_plant(
            vehicle, X[fit], U[fit], seg[fit], start=x0, free=free, steer=st_fit,
            window_s=window_s, budget=job.budget, progress=job.progress,
        )  # fmt: skip
        nonneg = tuple(i == 0 and vehicle.family.name != "unicycle" for i in range(X.shape[1]))
        lag = LagBaseline.fit(X[fit], U[fit], seg[fit], spec.dt, nonneg)
        Xh, Uh, st_h = X[held], U[held], None if steer is None else steer[held]
        wins = replay_windows(seg[held], spec.dt, window_s, min_s=1.0)
        if not wins:
            raise ValueError("calibrate: no held-out window of at least 1 s")
        rows = (
            ("plant, calibrated", _rmse(replay(vehicle, params, Xh, Uh, wins, st_h), Xh)),
            ("plant, start parameters", _rmse(replay(vehicle, x0, Xh, Uh, wins, st_h), Xh)),
            ("first-order lag", _rmse(lag.replay(Xh, Uh, wins, spec.dt), Xh)),
        )
        columns = tuple(
            f"{n} RMSE {u}" for n, u in zip(spec.state_names, spec.state_units, strict=True)
        )
        return CalibrationResult(
            params, report, columns, rows,
            lambda path: write_plant_toml(vehicle, params, Path(path), report),
        )  # fmt: skip

    return calibrate
