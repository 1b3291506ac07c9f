"""Training time and validation tables of the MLP dynamics on the real logs.

Usage::

    .venv/bin/python benchmarks/bench_train.py            # real logs, a few minutes on 2 cores
    .venv/bin/python benchmarks/bench_train.py --smoke    # tiny synthetic data, 2 epochs

What it measures (written to ``benchmarks/results/bench_train.json`` with machine info):

0. ``nnilqr paper``'s training step, timed per vehicle: 60 minutes of simulated joystick
   driving on the plant (``--simulated-minutes``), then the fit with the paper run's defaults:
   collect and fit wall time, samples/s, epochs to the early stop. Needs no real data.
1. Warthog TAMU paired log (``warthog_dynamics_data``): training time and throughput of
   :func:`nnilqr.dynamics.fit` on the whole log (~25k pairs, target <= 60 s), and
   the held-out validation table (MLP vs ARX vs persistence) for both target forms
   (``predict_delta`` True/False) and for the paper's one-step loss (``rollout_steps=1``),
   trained on 80 % of the log and validated on the other 20 % (whole 60 s time blocks).
2. GEM TAMU (``dynamics_data``): the same held-out table, state (v, steer_rate), commands
   (throttle, brake, steer_rate_cmd).
3. DRIVE (norlab Warthog on wheels, slip windows): train on two terrains, validate on the third
   (each terrain held out once). Windows are 2 s long, so only the 1 s rollout exists.

Data loading: ``nnilqr.logs.load_dataset`` when it exists and accepts the layout (it resamples
the paired Warthog log onto a 20 Hz clock); otherwise the fallback parsers below (numpy/pandas:
rows with off-nominal dt removed and the segment cut), and the JSON says which was used.
"""

from __future__ import annotations

import os

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import argparse
import json
import re
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rich.console import Console
from rich.table import Table

from nnilqr.dynamics import FitConfig, block_split, fit
from nnilqr.experiments import PaperConfig, train_on_simulated_driving
from nnilqr.validation import ValidationTable, validate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("NNILQR_REAL_DATA", ROOT.parent / "shared" / "data" / "real"))
console = Console()
USE_LOGS = True  # set by --loader


@dataclass
class Pairs:
    """One-step pairs as arrays, with names, dt, a cleaning report and the loader used."""

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    segment: np.ndarray
    t: np.ndarray
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    state_units: tuple[str, ...]
    control_units: tuple[str, ...]
    dt: float
    source: str
    report: dict[str, Any] = field(default_factory=dict)

    def take(self, mask: np.ndarray, segment: np.ndarray | None = None) -> Pairs:
        seg = self.segment if segment is None else segment
        return replace(
            self,
            x=self.x[mask],
            u=self.u[mask],
            x_next=self.x_next[mask],
            segment=seg[mask],
            t=self.t[mask],
        )


# ------------------------------------------------------------------------------------------
# Fallback parsers (used when nnilqr.logs is absent)
# ------------------------------------------------------------------------------------------


def load_warthog_paired(path: Path, dt: float = 0.05) -> Pairs:
    """Paired Warthog log: header lines repeat (new session), one line is two rows glued
    together, ``dt`` has 0.1/0.15 s gaps (dropped samples), negative values and one 50 s jump.
    Rows whose dt lies outside [0.5, 1.5] * 0.05 s are removed and cut the segment; exact
    repeated rows are removed; header and malformed lines cut the segment."""
    cols = ["v_c", "w_c", "v", "w", "v_out", "w_out", "dt"]
    rows, seg_ids = [], []
    seg, headers, malformed = 0, 0, 0
    for line in path.read_text().splitlines():
        f = line.split(",")
        if line.startswith("v_c"):
            headers += 1
            seg += 1
            continue
        try:
            vals = [float(a) for a in f]
        except ValueError:
            vals = []
        if len(vals) != 7:
            malformed += 1
            seg += 1
            continue
        rows.append(vals)
        seg_ids.append(seg)
    a = np.asarray(rows)
    segs = np.asarray(seg_ids)
    d = dict(zip(cols, a.T, strict=True))
    n_read = a.shape[0]
    # time axis: cumulative |dt| (negative stamps are jitter: the state change over such a row
    # is that of a nominal step), continuous across sessions
    t = np.cumsum(np.abs(d["dt"]))
    finite = np.isfinite(a).all(axis=1)
    repeat = np.zeros(n_read, dtype=bool)
    repeat[1:] = (a[1:] == a[:-1]).all(axis=1) & (segs[1:] == segs[:-1])
    good_dt = (d["dt"] > 0.5 * dt) & (d["dt"] < 1.5 * dt)
    keep = finite & ~repeat & good_dt
    # every removed row cuts its segment: new id after each removed row
    seg_new = (segs * (n_read + 1) + np.cumsum(~keep))[keep]
    _, seg_new = np.unique(seg_new, return_inverse=True)
    report = {
        "rows_read": int(n_read),
        "header_lines": headers,
        "malformed_lines": malformed,
        "non_finite_rows": int((~finite).sum()),
        "repeated_rows": int(repeat.sum()),
        "negative_dt_rows": int((d["dt"] < 0).sum()),
        "gap_dt_rows(>1.5 dt)": int((d["dt"] >= 1.5 * dt).sum()),
        "other_bad_dt_rows": int(((d["dt"] >= 0) & (d["dt"] <= 0.5 * dt)).sum()),
        "rows_kept": int(keep.sum()),
        "segments": int(seg_new.max() + 1),
    }
    return Pairs(
        x=np.stack([d["v"], d["w"]], 1)[keep],
        u=np.stack([d["v_c"], d["w_c"]], 1)[keep],
        x_next=np.stack([d["v_out"], d["w_out"]], 1)[keep],
        segment=seg_new.astype(np.int64),
        t=t[keep],
        state_names=("v", "w"),
        control_names=("v_cmd", "w_cmd"),
        state_units=("m/s", "rad/s"),
        control_units=("m/s", "rad/s"),
        dt=dt,
        source=f"fallback parser: {path.name}",
        report=report,
    )


def load_gem(path: Path, dt: float = 1 / 30) -> Pairs:
    """GEM TAMU log at 30 Hz (no timestamps). State (v, steer_rate), commands (throttle =
    ``accel`` pedal, brake = ``break``, steer_rate_cmd). There is no steering measurement: with
    ``s`` the steering-wheel command (rad), ``steer_rate_t = (s_t - s_{t-1}) / dt`` and
    ``steer_rate_cmd_t = (s_{t+1} - s_t) / dt``, so the steering state is the command delayed
    one step by construction and the information of the comparison lies in ``v``."""
    d = pd.read_csv(path)
    need = ["vel", "accel", "break", "steer"]
    missing = [c for c in need if c not in d.columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}")
    a = d[need].to_numpy(float)
    finite = np.isfinite(a).all(axis=1)
    if not finite.all():
        raise ValueError(f"{path}: {int((~finite).sum())} non-finite rows")
    v, p, b, s = a.T
    rate = np.diff(s) / dt  # rate[k] = (s[k+1] - s[k]) / dt
    k = np.arange(1, len(v) - 1)  # pairs k -> k+1 need s[k-1], s[k], s[k+1]
    x = np.stack([v[k], rate[k - 1]], 1)
    u = np.stack([p[k], b[k], rate[k]], 1)
    y = np.stack([v[k + 1], rate[k]], 1)
    return Pairs(
        x=x,
        u=u,
        x_next=y,
        segment=np.zeros(len(k), dtype=np.int64),
        t=k * dt,
        state_names=("v", "steer_rate"),
        control_names=("throttle", "brake", "steer_rate_cmd"),
        state_units=("m/s", "rad/s"),
        control_units=("1", "1", "rad/s"),
        dt=dt,
        source=f"fallback parser: {path.name}",
        report={"rows_read": len(v), "pairs": len(k), "segments": 1},
    )


def load_drive_slip(path: Path, segment_offset: int = 0, dt: float = 0.05) -> Pairs:
    """DRIVE slip windows (one 2 s window a row, steps ``_0``..``_39``): state (icp_vel_x,
    icp_vel_yaw), command body velocities from the wheel-speed commands with radius 0.3 m and
    baseline 1.08 m. Each window is a segment of 39 pairs."""
    R, Bl = 0.3, 1.08
    d = pd.read_csv(path)
    steps = sorted(int(m.group(1)) for c in d.columns if (m := re.fullmatch(r"cmd_left_(\d+)", c)))

    def col(name: str) -> np.ndarray:
        return d[[f"{name}_{i}" for i in steps]].to_numpy(float)

    cl, cr, vx, wz = col("cmd_left"), col("cmd_right"), col("icp_vel_x"), col("icp_vel_yaw")
    vc, wc = R * (cl + cr) / 2, R * (cr - cl) / Bl
    ok = np.isfinite(np.stack([cl, cr, vx, wz])).all(axis=(0, 2))
    W, S = vx.shape
    xs = np.stack([vx, wz], -1)[ok]
    us = np.stack([vc, wc], -1)[ok]
    nwin = xs.shape[0]
    return Pairs(
        x=xs[:, :-1].reshape(-1, 2),
        u=us[:, :-1].reshape(-1, 2),
        x_next=xs[:, 1:].reshape(-1, 2),
        segment=np.repeat(np.arange(nwin) + segment_offset, S - 1),
        t=np.tile(np.arange(S - 1) * dt, nwin),
        state_names=("v", "w"),
        control_names=("v_cmd", "w_cmd"),
        state_units=("m/s", "rad/s"),
        control_units=("m/s", "rad/s"),
        dt=dt,
        source=f"fallback parser: {path.name}",
        report={"windows": W, "windows_kept": nwin, "steps": S},
    )


def load_with_logs(paths: list[Path], fmt: str, vehicle: str) -> Pairs | None:
    """Pairs from ``nnilqr.logs.load_dataset`` (cleaning and resampling by the logs module);
    ``None`` when that module is absent or refuses the file (the fallback parser is used)."""
    if not USE_LOGS:
        return None
    try:
        from nnilqr import logs
    except ImportError:
        return None
    spec = logs.GEM if vehicle == "gem" else logs.WARTHOG
    try:
        ds, reports = logs.load_dataset(
            paths,
            format=fmt,
            state_names=spec.state_names,
            control_names=spec.control_names,
            dt=spec.dt,
        )
    except Exception as e:  # report and fall back, never hide it
        console.print(f"[yellow]nnilqr.logs could not load {fmt}: {e!r}; using the fallback[/]")
        return None
    units = {"v": "m/s", "w": "rad/s", "steer_rate": "rad/s", "v_cmd": "m/s", "w_cmd": "rad/s"}
    return Pairs(
        x=np.asarray(ds.x),
        u=np.asarray(ds.u),
        x_next=np.asarray(ds.x_next),
        segment=np.asarray(ds.segment, dtype=np.int64),
        t=np.asarray(ds.t, dtype=float),
        state_names=tuple(ds.state_names),
        control_names=tuple(ds.control_names),
        state_units=tuple(units.get(n, "1") for n in ds.state_names),
        control_units=tuple(units.get(n, "1") for n in ds.control_names),
        dt=float(ds.dt),
        source=f"nnilqr.logs ({fmt}): " + ", ".join(p.name for p in paths),
        report={"reports": [str(r) for r in reports]},
    )


def concat(parts: list[Pairs]) -> Pairs:
    off, segs, ts = 0, [], []
    for p in parts:
        segs.append(p.segment + off)
        off += int(p.segment.max()) + 1
        ts.append(p.t + (ts[-1][-1] + 1000.0 if ts else 0.0))  # time restarts per file
    p0 = parts[0]
    return replace(
        p0,
        x=np.concatenate([p.x for p in parts]),
        u=np.concatenate([p.u for p in parts]),
        x_next=np.concatenate([p.x_next for p in parts]),
        segment=np.concatenate(segs),
        t=np.concatenate(ts),
        source=" + ".join(p.source for p in parts),
    )


# ------------------------------------------------------------------------------------------
# Experiments
# ------------------------------------------------------------------------------------------


def fit_pairs(p: Pairs, cfg: FitConfig, progress: bool) -> tuple[Any, Any]:
    return fit(
        p.x,
        p.u,
        p.x_next,
        p.segment,
        state_names=p.state_names,
        control_names=p.control_names,
        state_units=p.state_units,
        control_units=p.control_units,
        dt=p.dt,
        t=p.t,
        config=cfg,
        provenance={"source": p.source, "cleaning": p.report},
        progress=progress,
    )


def holdout(p: Pairs, fraction: float, block_seconds: float, seed: int) -> tuple[Pairs, Pairs]:
    """Train/test split by whole time blocks; test segments are (segment, block) pairs so a
    rollout never spans a removed block."""
    sp = block_split(
        p.segment, p.dt, val_fraction=fraction, block_seconds=block_seconds, seed=seed, t=p.t
    )
    _, seg_test = np.unique(np.stack([p.segment, sp.block], 1), axis=0, return_inverse=True)
    return p.take(sp.train), p.take(sp.val, segment=seg_test.ravel().astype(np.int64))


def table_entry(tab: ValidationTable, extra: dict[str, Any]) -> dict[str, Any]:
    return {"table": tab.to_json(), "info": tab.info(), **extra}


def run_holdout(
    name: str, p: Pairs, cfg: FitConfig, progress: bool, block_seconds: float, seed: int = 1
) -> dict[str, Any]:
    train, test = holdout(p, 0.2, block_seconds, seed)
    model, summ = fit_pairs(train, cfg, progress)
    tab = validate(model, test.x, test.u, test.x_next, test.segment, test.dt, label=name)
    tab.print(console)
    return table_entry(
        tab,
        {
            "train_pairs": int(train.x.shape[0]),
            "test_pairs": int(test.x.shape[0]),
            "predict_delta": cfg.predict_delta,
            "fit": summ.to_dict(history=False),
        },
    )


def synthetic(K: int = 600, seed: int = 0) -> Pairs:
    """First-order lag with saturation: x+ = x + 0.2 (clip(u, -1.5, 1.5) - x)."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-2, 2, (K // 20 + 1, 2)), 20, axis=0)[:K]
    x = np.zeros((K + 1, 2))
    for k in range(K):
        x[k + 1] = x[k] + 0.2 * (np.clip(u[k], -1.5, 1.5) - x[k])
    return Pairs(
        x=x[:-1],
        u=u,
        x_next=x[1:],
        segment=np.repeat(np.arange(3), -(-K // 3))[:K],
        t=np.arange(K) * 0.05,
        state_names=("v", "w"),
        control_names=("v_cmd", "w_cmd"),
        state_units=("m/s", "rad/s"),
        control_units=("m/s", "rad/s"),
        dt=0.05,
        source="synthetic first-order lag",
    )


def summary_table(results: dict[str, Any]) -> Table:
    t = Table(title="MLP improvement over ARX (held-out, %)")
    for c in ("experiment", "output", "one-step", "rollout 1 s", "rollout 3 s"):
        t.add_column(c)
    for name, r in results.items():
        if not isinstance(r, dict) or "info" not in r:
            continue
        for out, imp in r["info"]["improvement_over_arx_percent"].items():
            t.add_row(
                name,
                out,
                *(
                    "n/a" if imp.get(k) is None else f"{imp[k]:+.1f}"
                    for k in ("one_step_rmse", "rollout_1s_rmse", "rollout_3s_rmse")
                ),
            )
    return t


def train_simulated(vehicle: str, minutes: float, epochs: int, progress: bool) -> dict[str, Any]:
    """Section 0: ``nnilqr paper``'s training step alone, timed: drive the plant with the
    simulated joystick for ``minutes`` and fit the MLP (the paper's defaults, seed 0).

    Returns:
        collect and fit wall seconds, pairs, samples/s, epochs run, early stop.
    """
    timings: dict[str, float] = {}
    c0 = time.process_time()
    _, summ, log = train_on_simulated_driving(
        vehicle, minutes, 0, epochs, progress=progress, timings=timings
    )
    out = {
        "vehicle": vehicle,
        "minutes": minutes,
        "log_rows": int(log.t.shape[0]),
        "collect_wall_s": timings.get("collect_s"),
        "train_wall_s": timings.get("train_s"),
        "process_cpu_s": time.process_time() - c0,
        **summ.to_dict(history=False),
    }
    console.print(
        f"{vehicle}: {minutes:g} simulated min: collect {out['collect_wall_s']:.1f} s, "
        f"fit {out['train_wall_s']:.1f} s ({summ.epochs_run} epochs, best {summ.best_epoch}, "
        f"early stop {summ.stopped_early}, {summ.samples_per_s:,.0f} samples/s)"
    )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny synthetic data, 2 epochs")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_train.json")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--skip-drive", action="store_true")
    ap.add_argument(
        "--simulated-minutes",
        type=float,
        default=60.0,
        help="simulated joystick driving per vehicle for the throughput section "
        "(what `nnilqr paper` trains on; 0 skips it)",
    )
    ap.add_argument(
        "--loader",
        choices=("auto", "fallback"),
        default="auto",
        help="auto: nnilqr.logs when it loads the file, else the fallback parsers",
    )
    args = ap.parse_args(argv)
    progress = not args.no_progress
    global USE_LOGS
    USE_LOGS = args.loader == "auto"
    res: dict[str, Any] = {"machine": machine_info(), "smoke": args.smoke}
    t_start = time.perf_counter()

    if args.simulated_minutes > 0 or args.smoke:
        minutes = 0.5 if args.smoke else args.simulated_minutes
        epochs = 2 if args.smoke else PaperConfig().epochs
        for vehicle in ("gem",) if args.smoke else ("gem", "warthog"):
            res[f"simulated_{vehicle}"] = train_simulated(vehicle, minutes, epochs, progress)
    if args.smoke:
        p = synthetic()
        cfg = FitConfig(epochs=2, batch_size=64, block_seconds=3.0, patience=2, rollout_steps=4)
        res["synthetic"] = run_holdout("synthetic", p, cfg, progress, block_seconds=3.0)
        res["train"] = {"pairs": res["synthetic"]["train_pairs"], **res["synthetic"]["fit"]}
    elif not REAL.is_dir():
        console.print(f"[yellow]real logs not found at {REAL}: their sections skipped[/]")
        res["real_logs"] = f"skipped: {REAL} not found"
    else:
        cfg = FitConfig()
        wpath = next((REAL / "warthog_tamu").glob("warthog_dynamics_data__*.csv"))
        w = load_with_logs([wpath], "warthog-paired", "warthog") or load_warthog_paired(wpath)
        console.print(f"Warthog data: {w.source}, {w.x.shape[0]} pairs")
        res["warthog_cleaning"] = w.report
        res["warthog_source"] = w.source
        # 1. training time on the whole log
        model, summ = fit_pairs(w, cfg, progress)
        res["train_warthog_full_log"] = {"pairs": int(w.x.shape[0]), **summ.to_dict(history=False)}
        console.print(
            f"training on {w.x.shape[0]} pairs: {summ.wall_time_s:.1f} s "
            f"({summ.epochs_run} epochs, compile {summ.compile_time_s:.1f} s, "
            f"{summ.samples_per_s:,.0f} samples/s)"
        )
        # 2. delta vs absolute target on the held-out Warthog blocks
        for delta in (True, False):
            res[f"warthog_tamu_delta={delta}"] = run_holdout(
                f"Warthog TAMU held-out (predict_delta={delta})",
                w,
                replace(cfg, predict_delta=delta),
                progress,
                block_seconds=60.0,
            )
        res["warthog_tamu_paper_one_step_loss"] = run_holdout(
            "Warthog TAMU held-out (paper's one-step loss, rollout_steps=1)",
            w,
            replace(cfg, rollout_steps=1, rollout_stride=1),
            progress,
            block_seconds=60.0,
        )
        gpath = next((REAL / "gem_tamu").glob("dynamics_data__*.csv"))
        g = load_with_logs([gpath], "gem-tamu", "gem") or load_gem(gpath)
        console.print(f"GEM data: {g.source}, {g.x.shape[0]} pairs")
        res["gem_cleaning"] = g.report
        res["gem_source"] = g.source
        res["gem_tamu"] = run_holdout("GEM TAMU held-out", g, cfg, progress, block_seconds=60.0)
        if not args.skip_drive:
            files = {
                m.group(1): f
                for f in sorted((REAL / "warthog_drive_norlab").glob("*slip_dataset_all*.csv"))
                if (m := re.match(r"warthog_wheels_([a-z]+)_", f.name))
            }
            parts = {
                k: load_with_logs([f], "drive-slip", "warthog") or load_drive_slip(f)
                for k, f in files.items()
            }
            for held in parts:
                train = concat([p for k, p in parts.items() if k != held])
                test = parts[held]
                model, summ = fit_pairs(train, replace(cfg, block_seconds=2.0), progress)
                name = f"DRIVE train {'+'.join(k for k in parts if k != held)} -> {held}"
                tab = validate(
                    model, test.x, test.u, test.x_next, test.segment, test.dt, label=name
                )
                tab.print(console)
                res[f"drive_heldout_{held}"] = table_entry(
                    tab,
                    {
                        "train_pairs": int(train.x.shape[0]),
                        "test_pairs": int(test.x.shape[0]),
                        "fit": summ.to_dict(history=False),
                    },
                )
    res["total_wall_s"] = time.perf_counter() - t_start
    console.print(summary_table(res))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    console.print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
