"""Replay RMSE of the calibrated plants vs a naive first-order lag on held-out windows of real logs.

Usage::

    .venv/bin/python benchmarks/bench_plants.py           # real logs, ~30 s CPU (1-2 min wall)
    .venv/bin/python benchmarks/bench_plants.py --smoke   # no real data: plant-made logs, < 1 min
    .venv/bin/python benchmarks/bench_plants.py --logs gem_tamu drive_asphalt   # a subset

What it measures: each plant, with its DEFAULT parameters (the calibrated ones), is
replayed open loop over windows of a real log: every window starts at the logged state and is
driven by the logged commands only; the RMSE of the replayed against the logged speed (and yaw
rate for the Warthog) is the figure. The same is done for a naive per-channel first-order lag
(``FirstOrderLag`` of the vehicle module), fitted by least squares on the part of the log that
precedes the held-out windows, so that the gain of the physics is visible. Targets: Warthog
v <= 0.3 m/s and w <= 0.3 rad/s, GEM speed <= 0.4 m/s.

Held-out split (chronological, stated per log in the table and the JSON): the windows of a log
are taken in file order; the LAST ``holdout`` fraction of them is scored, the rows before the
first scored window fit the first-order lag. The plant defaults were calibrated (see the vehicle
modules' docstrings, ``gem.CALIBRATION`` and ``warthog.DEFAULT_TERRAINS``) on:

* Warthog asphalt friction, max_torque, max_yaw_accel: the TAMU paired log
  (``warthog_dynamics_data`` 2019-09-20) with its last 30 % held out; grass sliding friction:
  RELLIS ``rellis_train_gps1`` with 40 % held out (the module's table; read here as the last
  40 %). The calibration's own resampling of the paired log is not recorded (it had 45 held-out
  windows; ``read_log``'s pairs give 26 here, over about the same last 30 % of the file). The TAMU
  stream log of 2020-01-20 (``warthog_odom``/``warthog_cmd``, another day, up to 4.95 m/s) and
  DRIVE's asphalt windows were not used by any fit (DRIVE's fit was not adopted).
* GEM drivetrain and brakes: every 2nd of the first 70 % of the TAMU GEM log's 10 s windows; the
  last 30 % scored here were not used.

Logs are read with :func:`nnilqr.logs.read_log` (its formats: ``warthog-paired``,
``warthog-streams``, ``warthog-rellis``, ``drive-slip``, ``gem-tamu``) and put on the vehicle's
clock with :func:`nnilqr.logs.resample`. One step of our own: the TAMU paired log's reader ends
a segment at every timing fault (median 4 rows a segment, mostly one skipped odometry sample);
segments whose stamps follow each other within ``--bridge-s`` (0.3 s: at most 5 missing samples)
are joined before resampling, so states are interpolated over those holes and commands held.
Segments where the stamps go backwards stay cut.

The real logs are found in ``../shared/data/real`` relative to the repository (or
``$NNILQR_REAL_DATA``); a log that is absent is skipped with a message (a fresh clone has none).
``--smoke`` drives each plant with the simulated joystick (``nnilqr.collect``) for a short while,
writes the log to Parquet, reads it back with ``read_log`` and runs the same pipeline on short
windows: the plant should replay its own log almost exactly.

GEM diagnostic (printed and in the JSON): the plant's speed RMSE after removing, per window,
the best constant-acceleration drift ``c t`` of its error. It is an oracle (fitted on the scored
error itself), not a model: it bounds what an unmodelled per-window force such as road grade
(the log has no altitude) could explain.

Output: a rich table, ``benchmarks/results/bench_plants.json`` (with machine info) and a figure
``benchmarks/results/bench_plants.png`` (logged vs plant vs first-order lag over a few held-out
windows of each log).
"""

from __future__ import annotations

import os

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rich.console import Console
from rich.table import Table

from nnilqr.logs import Log, read_log, resample, write_parquet
from nnilqr.vehicles import gem as gm
from nnilqr.vehicles import get as get_vehicle
from nnilqr.vehicles import warthog as wm
from nnilqr.vehicles.calibration import replay_windows

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("NNILQR_REAL_DATA", ROOT.parent / "shared" / "data" / "real"))
RESULTS = ROOT / "benchmarks" / "results"
TARGETS = {"warthog": {"v": 0.3, "w": 0.3}, "gem": {"v": 0.4}}
UNITS = {"v": "m/s", "w": "rad/s"}


@dataclass(frozen=True)
class Case:
    """One log to score.

    Attributes:
        key: short name (``--logs``).
        vehicle: ``"warthog"`` or ``"gem"``.
        title: what the log is.
        pattern: glob under the real-data folder (the first match is used).
        format: ``read_log`` format name.
        window_s: replay window length, s (DRIVE's windows are 2 s: 40 rows at 20 Hz).
        holdout: fraction of the windows, the last ones in file order, that is scored.
        terrain: Warthog terrain of the plant.
        bridge_s: join segments whose stamps follow within this gap, s (0: never).
        calibration: how the plant defaults relate to this log.
    """

    key: str
    vehicle: str
    title: str
    pattern: str
    format: str
    window_s: float = 10.0
    holdout: float = 0.3
    terrain: str = "asphalt"
    bridge_s: float = 0.0
    calibration: str = ""
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.vehicle not in TARGETS:
            raise ValueError(f"Case {self.key}: vehicle must be one of {sorted(TARGETS)}")
        if not 0.0 < self.holdout < 1.0:
            raise ValueError(f"Case {self.key}: holdout must lie in (0, 1), got {self.holdout}")
        if not self.window_s > 0:
            raise ValueError(f"Case {self.key}: window_s must be > 0, got {self.window_s}")


CASES: tuple[Case, ...] = (
    Case(
        "tamu_paired", "warthog", "Warthog TAMU paired log 2019-09-20 (asphalt)",
        "warthog_tamu/warthog_dynamics_data__2019-09-20_*.csv", "warthog-paired",
        bridge_s=0.3,
        calibration="defaults fitted on the first 70 % of this log; scored: last 30 %",
    ),
    Case(
        "tamu_streams", "warthog", "Warthog TAMU odom+cmd streams 2020-01-20 (asphalt)",
        "warthog_tamu/warthog_odom__2020-01-20_*.csv", "warthog-streams",
        calibration="another day's run, not used by any fit; scored: last 30 %",
    ),
    Case(
        "rellis_grass", "warthog", "Warthog RELLIS rellis_train_gps1 (grass)",
        "warthog_rellis/env_ranger__rellis_train_gps1.csv", "warthog-rellis", holdout=0.4,
        terrain="grass",
        calibration="grass sliding friction fitted on the first 60 %; scored: last 40 %",
    ),
    Case(
        "drive_asphalt", "warthog", "Warthog DRIVE slip windows (asphalt, 2 s steps)",
        "warthog_drive_norlab/warthog_wheels_asphalt__slip_dataset_all__*.csv", "drive-slip",
        window_s=1.95, holdout=0.25,
        calibration="not used by the defaults (DRIVE fit not adopted); scored: last 25 %",
    ),
    Case(
        "gem_tamu", "gem", "GEM e6 TAMU log 2020-01-03",
        "gem_tamu/dynamics_data__*.csv", "gem-tamu",
        calibration="defaults fitted on every 2nd window of the first 70 %; scored: last 30 %",
    ),
)  # fmt: skip


# ----------------------------------------------------------------------------- loading


def bridge_segments(log: Log, max_gap_s: float) -> Log:
    """Join consecutive segments of ``log`` whose stamps follow within ``max_gap_s`` seconds.

    Time must increase across the join (a backwards stamp keeps the cut). Returns a new Log with
    renumbered segments ``[T]``; ``meta["bridged"]`` counts the joins and the largest gap.
    """
    t, seg = log.t, log.segment
    if max_gap_s <= 0 or log.n_rows < 2:
        return log
    dt = np.diff(t)
    cut = np.diff(seg) != 0
    join = cut & (dt > 0) & (dt <= max_gap_s)
    new = np.concatenate([[0], np.cumsum(cut & ~join)]).astype(np.int64)
    meta = dict(log.meta)
    meta["bridged"] = {
        "joins": int(join.sum()),
        "cuts_kept": int((cut & ~join).sum()),
        "max_gap_s": float(dt[join].max()) if join.any() else 0.0,
        "limit_s": max_gap_s,
    }
    return Log(
        t=t, channels=dict(log.channels), units=dict(log.units), segment=new,
        source=log.source, meta=meta,
    )  # fmt: skip


@dataclass
class Arrays:
    """A uniform log as the replay functions take it (rows ``T``).

    Attributes:
        commands: ``[T, m]`` (Warthog: v_cmd, w_cmd; GEM: throttle, brake, steer_rate_cmd).
        measured: ``[T, n]`` (Warthog: v, w; GEM: v).
        segment: ``[T]`` contiguous-segment ids.
        steer: ``[T]`` road-wheel angle (GEM) or None.
        dt: row spacing, s.
        info: what reading and resampling did.
    """

    commands: NDArray[np.float64]
    measured: NDArray[np.float64]
    segment: NDArray[np.int64]
    steer: NDArray[np.float64] | None
    dt: float
    info: dict[str, Any]


def to_arrays(log: Log, vehicle: str, bridge_s: float = 0.0) -> Arrays:
    """Select, bridge and resample ``log`` onto the vehicle's clock; arrays for the replays."""
    spec = wm.SPEC if vehicle == "warthog" else gm.SPEC
    if vehicle == "warthog":
        names = ["v", "w", "v_cmd", "w_cmd"]
    else:
        names = ["v", "throttle", "brake", "steer_rate_cmd", "steer"]
    sel = bridge_segments(log.select(names), bridge_s)
    u = resample(sel, spec.dt)
    if vehicle == "warthog":
        cmd = np.column_stack([u["v_cmd"], u["w_cmd"]])
        meas = np.column_stack([u["v"], u["w"]])
        steer = None
    else:
        cmd = np.column_stack([u[c] for c in gm.SPEC.control_names])
        meas = np.asarray(u["v"])[:, None]
        steer = np.asarray(u["steer"])
    info = {
        "rows_read": log.n_rows,
        "segments_read": log.n_segments,
        "rows_resampled": u.n_rows,
        "segments_resampled": u.n_segments,
        "bridged": sel.meta.get("bridged"),
        "files": {k: str(v) for k, v in log.meta.items() if k.endswith("_file")},
        "dt": spec.dt,
    }
    return Arrays(cmd, meas, np.asarray(u.segment), steer, spec.dt, info)


# ----------------------------------------------------------------------------- scoring


def windows_of(arr: Arrays, vehicle: str, window_s: float) -> list[tuple[int, int]]:
    """Full replay windows ``[(start, stop)]`` (the shared calibration window rule)."""
    return replay_windows(arr.segment, arr.dt, window_s)


def _warthog_lag_path(
    lag: wm.FirstOrderLag, U: NDArray, Y: NDArray, a: int, b: int, dt: float
) -> NDArray[np.float64]:
    """The lag's replay ``[b - a, 2]`` of one window (the recursion of its ``replay_rmse``)."""
    g, k = np.asarray(lag.gain), dt / np.asarray(lag.tau)
    out = np.empty((b - a, 2))
    y = Y[a].copy()
    out[0] = y
    for i in range(a, b - 1):
        y = y + (g * U[i] - y) * k
        out[i - a + 1] = y
    return out


def _gem_lag_path(lag: gm.FirstOrderLag, cmd: NDArray, v: NDArray, a: int, b: int, dt: float):
    """The lag's replay ``[b - a]`` of one window (the recursion of ``lag_replay_rmse``)."""
    out = np.empty(b - a)
    sim = float(v[a])
    out[0] = sim
    for k in range(a, b - 1):
        target = lag.k_throttle * cmd[k, 0] - lag.k_brake * cmd[k, 1] - lag.offset
        sim = max(0.0, sim + dt * (target - sim) / lag.tau)
        out[k - a + 1] = sim
    return out


def _r(a: NDArray[np.float64]) -> list[Any]:
    """A trace for the JSON, rounded to 4 decimals (plots only)."""
    return np.round(np.asarray(a, dtype=np.float64), 4).tolist()


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    return {
        "median": float(np.median(a)),
        "p25": float(np.percentile(a, 25)),
        "p75": float(np.percentile(a, 75)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def score(
    arr: Arrays,
    vehicle: str,
    window_s: float,
    holdout: float,
    terrain: str = "asphalt",
    n_plot: int = 3,
) -> dict[str, Any]:
    """Replay the plant (default parameters) and the first-order lag on the held-out windows.

    The pooled RMSE per channel is the vehicle module's ``replay_rmse`` over all held-out windows
    (the plant) and the lag's own replay function; per-window RMSEs give median and spread.

    Returns:
        A JSON-ready dict: split, pooled and per-window RMSE, lag parameters, plot traces.
    """
    ws = windows_of(arr, vehicle, window_s)
    if len(ws) < 2:
        raise ValueError(f"only {len(ws)} full {window_s:g} s window(s) in the log")
    n_fit = min(len(ws) - 1, max(1, round((1.0 - holdout) * len(ws))))
    held = ws[n_fit:]
    first_held = held[0][0]
    U, Y, seg, dt = arr.commands, arr.measured, arr.segment, arr.dt
    chans = ("v", "w") if vehicle == "warthog" else ("v",)
    per: dict[str, dict[str, list[float]]] = {c: {"plant": [], "lag": []} for c in chans}
    pooled: dict[str, dict[str, float]] = {c: {} for c in chans}
    plots = []
    diagnostic: dict[str, Any] = {}
    plot_idx = set(np.linspace(0, len(held) - 1, min(n_plot, len(held))).round().astype(int))
    if vehicle == "warthog":
        lag_w = wm.FirstOrderLag.fit(U[:first_held], Y[:first_held], seg[:first_held], dt)
        lag_info = {"gain": list(lag_w.gain), "tau_s": list(lag_w.tau)}
        pred = wm.simulate_windows(wm.WarthogParams(), U, Y, held, terrain)
        for j, (a, b) in enumerate(held):
            lp = _warthog_lag_path(lag_w, U, Y, a, b, dt)
            # the library's own figures for this one window (slices hold exactly one window)
            sl = slice(a, b)
            lv, lw = lag_w.replay_rmse(U[sl], Y[sl], seg[sl], dt, window_s=window_s)
            e_p = pred[a + 1 : b] - Y[a + 1 : b]
            e_l = lp[1:] - Y[a + 1 : b]
            for c, ch in enumerate(chans):
                per[ch]["plant"].append(float(np.sqrt(np.mean(e_p[:, c] ** 2))))
                per[ch]["lag"].append(float(np.sqrt(np.mean(e_l[:, c] ** 2))))
            assert abs(per["v"]["lag"][-1] - lv) < 1e-9 and abs(per["w"]["lag"][-1] - lw) < 1e-9
            if j in plot_idx:
                plots.append(
                    {"start_row": a, "logged": _r(Y[a:b]),
                     "plant": _r(np.vstack([Y[a], pred[a + 1 : b]])), "lag": _r(lp),
                     "commands": _r(U[a:b])}
                )  # fmt: skip
        # pooled, through the library: segment ids that isolate each held-out window
        rows = np.concatenate([np.arange(a, b) for a, b in held])
        wid = np.concatenate([np.full(b - a, i) for i, (a, b) in enumerate(held)])
        pv, pw = wm.replay_rmse(
            wm.WarthogParams(), U[rows], Y[rows], wid, dt, terrain=terrain, window_s=window_s
        )
        lv, lw = lag_w.replay_rmse(U[rows], Y[rows], wid, dt, window_s=window_s)
        pooled = {"v": {"plant": pv, "lag": lv}, "w": {"plant": pw, "lag": lw}}
    else:
        v = Y[:, 0]
        lag_g = gm.fit_first_order_lag(U, v, seg, dt, rows=np.arange(max(first_held - 1, 0)))
        lag_info = {
            "k_throttle": lag_g.k_throttle, "k_brake": lag_g.k_brake, "offset": lag_g.offset,
            "tau_s": lag_g.tau,
        }  # fmt: skip
        params = gm.GemParams()
        drift_c, drift_res = [], []
        for j, (a, b) in enumerate(held):
            sim = gm.replay(params, U, v, (a, b), arr.steer)
            lp = _gem_lag_path(lag_g, U, v, a, b, dt)
            # diagnostic: the best constant-acceleration drift e ~ c t of this window's error
            e, tt = sim[1:] - v[a + 1 : b], np.arange(1, b - a) * dt
            drift_c.append(float(e @ tt / (tt @ tt)))
            drift_res.append(e - drift_c[-1] * tt)
            per["v"]["plant"].append(float(np.sqrt(np.mean((sim[1:] - v[a + 1 : b]) ** 2))))
            per["v"]["lag"].append(float(np.sqrt(np.mean((lp[1:] - v[a + 1 : b]) ** 2))))
            lib = gm.lag_replay_rmse(lag_g, U, v, seg, dt, windows=[(a, b)])
            assert abs(per["v"]["lag"][-1] - lib) < 1e-9
            if j in plot_idx:
                plots.append(
                    {"start_row": a, "logged": _r(v[a:b]), "plant": _r(sim),
                     "lag": _r(lp), "commands": _r(U[a:b])}
                )  # fmt: skip
        pooled = {
            "v": {
                "plant": gm.replay_rmse(params, U, v, seg, dt, steer=arr.steer, windows=held),
                "lag": gm.lag_replay_rmse(lag_g, U, v, seg, dt, windows=held),
            }
        }
        res = np.concatenate(drift_res)
        diagnostic = {
            "what": "plant speed RMSE after removing, per window, the best constant-acceleration "
            "drift c*t (an oracle bound on what a per-window grade or constant force explains)",
            "rmse_drift_removed": float(np.sqrt(np.mean(res**2))),
            "drift_m_s2": drift_c,
            "equivalent_grade_deg_median": math.degrees(float(np.median(np.abs(drift_c))) / 9.81),
        }
    out: dict[str, Any] = {
        "windows_total": len(ws),
        "windows_before_holdout": n_fit,
        "windows_scored": len(held),
        "window_s": (held[0][1] - held[0][0] - 1) * dt,
        "first_scored_row": int(first_held),
        "lag_fit_rows": int(first_held),
        "lag": lag_info,
        "channels": {},
        "plots": plots,
        "dt": dt,
    }
    if vehicle == "gem":
        out["diagnostic"] = diagnostic
    for ch in chans:
        tgt = TARGETS[vehicle][ch]
        out["channels"][ch] = {
            "unit": UNITS[ch],
            "target": tgt,
            "plant_rmse": pooled[ch]["plant"],
            "lag_rmse": pooled[ch]["lag"],
            "plant_windows": _stats(per[ch]["plant"]),
            "lag_windows": _stats(per[ch]["lag"]),
            "plant_met": bool(pooled[ch]["plant"] <= tgt),
            "lag_met": bool(pooled[ch]["lag"] <= tgt),
            "plant_per_window": per[ch]["plant"],
            "lag_per_window": per[ch]["lag"],
        }
    return out


# ----------------------------------------------------------------------------- the logs


def real_log(case: Case, real: Path) -> tuple[Log | None, str]:
    """The case's log read with ``read_log`` or (None, why it was skipped)."""
    if not real.is_dir():
        return None, f"real logs not found at {real} (../shared is absent on a fresh clone)"
    hits = sorted(real.glob(case.pattern))
    if not hits:
        return None, f"no file matches {real / case.pattern}"
    log, _ = read_log(hits[0], case.format, **case.options)
    return log, str(hits[0])


def smoke_log(vehicle: str, seconds: float, seed: int, folder: Path) -> tuple[Log, str]:
    """A short noise-free joystick drive of the default plant, through Parquet and read_log."""
    from nnilqr.collect import OdometryNoise, drive, record_to_log

    vdef = get_vehicle(vehicle)
    plant = vdef.plant()[0]
    rec = drive(
        plant, vdef.joystick(plant), seconds / 60.0, seed,
        noise=OdometryNoise(sigma={}), progress=False,
    )  # fmt: skip
    log = record_to_log(rec, vdef.log_channels, source=f"smoke {vehicle} seed {seed}")
    path = write_parquet(log, folder / f"smoke_{vehicle}.parquet")
    back, _ = read_log(path, "nnilqr-parquet")
    return back, f"{seconds:g} s joystick drive of the default {vehicle} plant (noise-free)"


# ----------------------------------------------------------------------------- output


def _fmt(x: float) -> str:
    return f"{x:.3f}" if math.isfinite(x) else "n/a"


def results_table(rows: list[dict[str, Any]]) -> Table:
    """One row per log and channel: pooled RMSE, median [p25-p75] over windows, target."""
    tab = Table(title="Open-loop replay RMSE on held-out windows (plant = default parameters)")
    for c in ("log", "ch", "scored windows", "plant RMSE", "plant median [IQR]", "lag RMSE",
              "lag median [IQR]", "target", "plant met", "lag met"):  # fmt: skip
        tab.add_column(c, justify="left" if c in ("log", "ch") else "right")
    for r in rows:
        if "skipped" in r:
            tab.add_row(r["key"], "-", "skipped", r["skipped"][:60], *[""] * 6)
            continue
        s = r["score"]
        for ch, c in s["channels"].items():
            pw, lw = c["plant_windows"], c["lag_windows"]
            tab.add_row(
                r["key"], f"{ch} {c['unit']}",
                f"{s['windows_scored']}/{s['windows_total']} x {s['window_s']:.2g} s",
                _fmt(c["plant_rmse"]),
                f"{_fmt(pw['median'])} [{_fmt(pw['p25'])}-{_fmt(pw['p75'])}]",
                _fmt(c["lag_rmse"]),
                f"{_fmt(lw['median'])} [{_fmt(lw['p25'])}-{_fmt(lw['p75'])}]",
                f"<= {c['target']:g}", "yes" if c["plant_met"] else "NO",
                "yes" if c["lag_met"] else "no",
            )  # fmt: skip
    return tab


def figure(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """Logged vs plant vs first-order lag over the plotted held-out windows of each log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in rows if "score" in r]
    if not done:
        return None
    fig, axes = plt.subplots(len(done), 2, figsize=(13, 2.6 * len(done)), squeeze=False)
    for i, r in enumerate(done):
        s = r["score"]
        dt = s["dt"]
        t0 = 0.0
        for j, p in enumerate(s["plots"]):
            log, pl, lg = (np.asarray(p[k]) for k in ("logged", "plant", "lag"))
            cmd = np.asarray(p["commands"])
            t = t0 + np.arange(log.shape[0]) * dt
            lab = j == 0
            if r["vehicle"] == "warthog":
                for c, name in ((0, "v m/s"), (1, "w rad/s")):
                    ax = axes[i, c]
                    ax.plot(t, cmd[:, c], color="0.7", lw=0.8, label="command" if lab else None)
                    ax.plot(t, log[:, c], "k", lw=1.2, label="logged" if lab else None)
                    ax.plot(t, pl[:, c], "C0", lw=1.0, label="plant" if lab else None)
                    ax.plot(t, lg[:, c], "C3--", lw=1.0, label="first-order lag" if lab else None)
                    ax.set_ylabel(name)
            else:
                ax = axes[i, 0]
                ax.plot(t, log, "k", lw=1.2, label="logged" if lab else None)
                ax.plot(t, pl, "C0", lw=1.0, label="plant" if lab else None)
                ax.plot(t, lg, "C3--", lw=1.0, label="first-order lag" if lab else None)
                ax.set_ylabel("v m/s")
                ax2 = axes[i, 1]
                ax2.plot(t, cmd[:, 0], "C2", lw=1.0, label="throttle" if lab else None)
                ax2.plot(t, cmd[:, 1], "C1", lw=1.0, label="brake" if lab else None)
                ax2.set_ylabel("command")
            for ax in axes[i]:
                ax.axvline(t[-1], color="0.85", lw=0.8)
            t0 = t[-1] + dt
        for c in range(2):
            axes[i, c].set_title(f"{r['key']}: " + (
                ("v", "w")[c] if r["vehicle"] == "warthog" else ("speed", "pedal / brake")[c]
            ) + " (held-out windows, each restarted at the logged state)", fontsize=8)  # fmt: skip
            axes[i, c].legend(fontsize=7, loc="upper right")
        axes[i, 0].set_xlabel("s (windows end to end)", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _without_traces(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` without the plotted traces (the figure has them)."""
    if "score" not in row:
        return row
    score = {k: v for k, v in row["score"].items() if k != "plots"}
    return {**row, "score": score}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write the JSON and the figure; returns 0."""
    parser = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Targets: Warthog v <= 0.3 m/s, w <= 0.3 rad/s; GEM speed <= 0.4 m/s.",
    )
    keys = [c.key for c in CASES]
    parser.add_argument(
        "--smoke", action="store_true",
        help="no real data: short plant-made logs, short windows (for the test suite)",
    )  # fmt: skip
    parser.add_argument(
        "--logs", nargs="+", choices=keys, default=keys, metavar="LOG",
        help=f"which real logs to score (default: all of {', '.join(keys)})",
    )  # fmt: skip
    parser.add_argument("--real", type=Path, default=REAL, help=f"real-data folder ({REAL})")
    parser.add_argument(
        "--out", type=Path, default=RESULTS / "bench_plants.json",
        help="JSON output file (default: benchmarks/results/bench_plants.json)",
    )  # fmt: skip
    parser.add_argument(
        "--figure", type=Path, default=None,
        help="figure file (default: the JSON's path with .png)",
    )  # fmt: skip
    parser.add_argument(
        "--plot-windows", type=int, default=3, help="held-out windows drawn per log"
    )
    parser.add_argument(
        "--traces", action="store_true",
        help="also write the plotted traces to the JSON (they are in the figure; ~200 kB)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    console = Console(width=170)
    machine = machine_info()
    rows: list[dict[str, Any]] = []
    t_all = time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        if args.smoke:
            jobs: list[tuple[Case, Callable[[], tuple[Log | None, str]]]] = []
            for v in ("warthog", "gem"):
                note = "plant-made log: the plant replays itself"
                case = Case(f"smoke_{v}", v, f"smoke {v}", "", "nnilqr-parquet", 3.0, 0.3,
                            calibration=note)  # fmt: skip
                jobs.append((case, lambda v=v: smoke_log(v, 20.0, 3, Path(tmp))))
        else:
            jobs = [(c, lambda c=c: real_log(c, args.real)) for c in CASES if c.key in args.logs]
        for case, load in jobs:
            t0 = time.process_time()
            row: dict[str, Any] = {"key": case.key, "vehicle": case.vehicle, "title": case.title}
            log, where = load()
            if log is None:
                console.print(f"[yellow]skipping {case.key}[/]: {where}")
                rows.append({**row, "skipped": where})
                continue
            arr = to_arrays(log, case.vehicle, case.bridge_s)
            s = score(arr, case.vehicle, case.window_s, case.holdout, case.terrain,
                      args.plot_windows)  # fmt: skip
            row.update(
                source=where, format=case.format, holdout=case.holdout,
                split=f"windows in file order; last {case.holdout:.0%} scored, the rows before "
                f"them fit the first-order lag; {case.calibration}",
                terrain=case.terrain if case.vehicle == "warthog" else None,
                reading=arr.info, score=s, cpu_s=time.process_time() - t0,
            )  # fmt: skip
            rows.append(row)
            console.print(f"{case.key}: {s['windows_scored']} windows in {row['cpu_s']:.1f} s CPU")
    console.print(results_table(rows))
    for r in rows:
        if "split" in r:
            console.print(f"[dim]{r['key']}: {r['split']}[/]")
        if "diagnostic" in r.get("score", {}):
            d = r["score"]["diagnostic"]
            console.print(
                f"{r['key']}: plant RMSE with a per-window constant-acceleration drift removed "
                f"{d['rmse_drift_removed']:.3f} m/s (median |drift| = "
                f"{d['equivalent_grade_deg_median']:.2f} deg of grade; oracle diagnostic)"
            )
    fig_path = args.figure or args.out.with_suffix(".png")
    drawn = figure(rows, fig_path)
    machine["load_average_end"] = list(os.getloadavg())
    doc = {
        "benchmark": "bench_plants",
        "smoke": args.smoke,
        "machine": machine,
        "targets": TARGETS,
        "cpu_s": time.process_time() - t_all,
        "logs": rows if args.traces else [_without_traces(r) for r in rows],
        "figure": str(drawn) if drawn else None,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, default=float) + "\n")
    console.print(f"wrote {args.out}" + (f" and {drawn}" if drawn else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
