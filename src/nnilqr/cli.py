"""The `nnilqr` command line: wires the modules together (see DESIGN.md, "Data flow").

Commands (each has ``--help`` with an example):

- ``nnilqr train``: driving logs -> cleaning report -> MLP dynamics model (``.npz``), with the
  validation table (MLP vs ARX vs persistence) on a held-out split of whole time blocks.
- ``nnilqr validate``: a model file + a log -> the same table, optionally as JSON.
- ``nnilqr calibrate``: fit a plant's free parameters to a real log by open-loop replay -> TOML.
- ``nnilqr collect``: drive a plant with a simulated joystick -> a Parquet log that ``train``
  reads unchanged.
- ``nnilqr tracks list`` / ``nnilqr tracks show``: the reference-path library.
- ``nnilqr track``: one closed-loop run of the iLQR MPC on a learned model -> log, metrics,
  figures.
- ``nnilqr paper``: the paper's experiments end to end (``make demo``).

Heavy imports (JAX, MuJoCo, commonroad) happen inside the commands so that ``--help`` and
``--version`` answer at once. A bad input (missing file, unusable log, bad option value) ends
with exit code 2 and one red line that names the file or parameter, never a traceback; set the
environment variable ``NNILQR_TRACEBACK=1`` to see the traceback instead.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import time
import warnings
from collections.abc import Iterator, Sequence
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from nnilqr import __version__

app = typer.Typer(
    name="nnilqr",
    help=(
        "Learn a wheeled vehicle's dynamics from driving logs with a small neural network, "
        "then track reference paths with an iLQR model-predictive controller built on it."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
tracks_app = typer.Typer(
    help="The reference-path library: the paper's tracks and the real driven references.",
    no_args_is_help=True,
)
app.add_typer(tracks_app, name="tracks")
ros2_app = typer.Typer(
    help=(
        "The live ROS 2 nodes (control, sim, record). They run in the ROS 2 environment "
        "(.venv-ros2, `make ros2-env`); pass `--help` after the node name for its options."
    ),
    no_args_is_help=True,
)
app.add_typer(ros2_app, name="ros2")

#: exit code of every user error (bad file, unusable log, bad option value)
EXIT_USAGE = 2


class Vehicle(StrEnum):
    """Vehicles known to the command line."""

    warthog = "warthog"
    gem = "gem"


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"nnilqr {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False,
        "--version",
        callback=_version_callback,
        is_eager=True,
        help="Print the version and exit.",
    ),
) -> None:
    """nnilqr: neural-network dynamics + iLQR tracking for wheeled vehicles."""


# ----------------------------------------------------------------------------------------------
# shared helpers
# ----------------------------------------------------------------------------------------------


def _console(quiet: bool = False) -> Any:
    from rich.console import Console

    return Console(quiet=quiet)


def _fail(message: str) -> typer.Exit:
    """Print ``message`` as one red line on stderr; return the Exit(2) to raise."""
    from rich.console import Console
    from rich.markup import escape

    Console(stderr=True).print(f"[bold red]error:[/] [red]{escape(message)}[/]", soft_wrap=True)
    return typer.Exit(EXIT_USAGE)


@contextlib.contextmanager
def _user_errors() -> Iterator[None]:
    """Turn the errors a user can cause (missing/corrupt file, unusable log, bad value) into
    one red line and exit code 2. The messages of these errors name the file or parameter."""
    from nnilqr.dynamics import ModelFileError
    from nnilqr.logs import LogError

    try:
        yield
    except typer.Exit:  # click's Exit is a RuntimeError: let our own exits through unchanged
        raise
    except (LogError, ModelFileError, FileNotFoundError, IsADirectoryError, ValueError) as err:
        if os.environ.get("NNILQR_TRACEBACK"):
            raise
        raise _fail(str(err)) from None
    except RuntimeError as err:  # a simulation that went wrong: not the user's fault, exit 1
        if os.environ.get("NNILQR_TRACEBACK"):
            raise
        _fail(str(err))
        raise typer.Exit(1) from None


def _check_files(paths: Sequence[Path], what: str = "data file") -> None:
    for p in paths:
        if not p.exists():
            raise _fail(f"{what} not found: {p}")


def _check_out(path: Path, suffix: str, option: str) -> None:
    if path.suffix != suffix:
        raise _fail(f"{option} {path}: the file name must end in {suffix}")
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)


def _dataset_spec(vehicle: Vehicle) -> Any:
    from nnilqr import logs

    return logs.WARTHOG if vehicle is Vehicle.warthog else logs.GEM


def _pair_key(*ids: Any) -> Any:
    """Row-wise ids [K] of the distinct consecutive runs of the given id arrays [K] each."""
    import numpy as np

    a = np.stack([np.asarray(i) for i in ids], axis=1)
    change = np.any(np.diff(a, axis=0) != 0, axis=1)
    return np.concatenate([[0], np.cumsum(change)]).astype(np.int64)


def _auto_block(duration_s: float, default: float, blocks: int = 10) -> float:
    """A block length: ``default`` s, shortened so that ``duration_s`` holds ``blocks`` blocks."""
    return float(min(default, max(duration_s / blocks, 0.5)))


def _holdout(ds: Any, fraction: float, block_s: float, seed: int) -> tuple[Any, Any, Any]:
    """Split a Dataset into (train, test, split) by whole time blocks.

    Both sides get segment ids of their (segment, block) runs, so no pair run, rollout or
    early-stopping window spans a removed block.
    """
    import dataclasses

    from nnilqr.dynamics import block_split

    sp = block_split(
        ds.segment, ds.dt, val_fraction=fraction, block_seconds=block_s, seed=seed, t=ds.t
    )
    key = _pair_key(ds.segment, sp.block)
    keyed = dataclasses.replace(ds, segment=key)
    train = keyed.take(sp.train)
    test = keyed.take(sp.val)
    return train, test, sp


def _load_pairs(
    data: Sequence[Path], fmt: str, spec: Any, console: Any, quiet: bool
) -> tuple[Any, list[Any]]:
    from nnilqr.logs import load_dataset, reports_table

    _check_files(data)
    ds, reports = load_dataset(
        list(data), fmt, spec.state_names, spec.control_names, spec.dt, progress=not quiet
    )
    for r in reports:
        console.print(r.rich_table())
        if r.format != fmt:
            console.print(f"format auto -> [bold]{r.format}[/] for {r.file}")
    if len(reports) > 1:
        console.print(reports_table(reports))
    return ds, reports


def _report_dict(r: Any) -> dict[str, Any]:
    return {
        "file": r.file,
        "format": r.format,
        "rows_read": r.rows_read,
        "rows_kept": r.rows_kept,
        "segments": r.segments,
        "removed": r.removed,
        "time_faults": dict(r.time_faults),
        "resampled": dict(r.resampled or {}),
    }


def _gain_line(table: Any) -> str:
    """One line: MLP's RMSE gain over ARX per output and metric, in percent."""
    import numpy as np

    def cell(name: str, imp: float, arx: float, mlp: float) -> str:
        if not (np.isfinite(arx) and np.isfinite(mlp)):
            return f"{name} n/a"
        if arx <= 1e-9 * max(mlp, 1e-300) or arx < 1e-12:
            return f"{name} n/a (ARX exact: {arx:.1e})"
        return f"{name} {imp:+.1f} %"

    parts = []
    for metric in table.metrics:
        imp = table.improvement(metric)
        arx, mlp = table.values[metric]["arx"], table.values[metric]["mlp"]
        vals = ", ".join(
            cell(n, float(i), float(a), float(m))
            for n, i, a, m in zip(table.output_names, imp, arx, mlp, strict=True)
        )
        parts.append(f"{metric}: {vals}")
    return "MLP gain over ARX (RMSE reduction) - " + "; ".join(parts)


# ----------------------------------------------------------------------------------------------
# train / validate
# ----------------------------------------------------------------------------------------------

DataOpt = Annotated[
    list[Path],
    typer.Option(
        "--data",
        "-d",
        help="A driving log (CSV, Parquet, ROS bag). Repeat the option for several files.",
        show_default=False,
    ),
]
FormatOpt = Annotated[
    str,
    typer.Option(
        "--format",
        "-f",
        help=(
            "Log layout: 'auto' detects it from the header (and says which it chose), or a "
            "name: warthog-paired, warthog-streams, warthog-rellis, gem-tamu, gem-tamu-pairs, "
            "drive-slip, drive-raw, iac, nnilqr-parquet, ros-bag."
        ),
    ),
]


@app.command()
def train(
    vehicle: Annotated[
        Vehicle, typer.Option("--vehicle", "-v", help="Which vehicle's model to learn.")
    ],
    data: DataOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Model file to write (.npz).")],
    format: FormatOpt = "auto",
    epochs: Annotated[int, typer.Option(help="Maximum training epochs (early stopping).")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, splits and batches.")] = 0,
    test_fraction: Annotated[
        float, typer.Option(help="Fraction of the data held out (whole time blocks) for the table.")
    ] = 0.2,
    block_seconds: Annotated[
        float,
        typer.Option(help="Length of the held-out time blocks, s (shortened for short logs)."),
    ] = 60.0,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the validation table as JSON.")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing.")] = False,
) -> None:
    """Learn the vehicle's dynamics (the paper's MLP) from driving logs.

    Reads and cleans each log (prints the cleaning report), resamples it to the vehicle's rate
    (Warthog 20 Hz: x = (v, w), u = (v_cmd, w_cmd); GEM 30 Hz: x = (v, steer_rate),
    u = (throttle, brake, steer_rate_cmd)), holds out --test-fraction of the data in whole time
    blocks, trains on the rest (with its own early-stopping split) and prints the validation
    table on the held-out blocks: one-step and 1 s / 3 s open-loop rollout RMSE of the MLP, the
    linear ARX baseline and persistence, with the MLP's gain over ARX.

    Example:

        nnilqr train --vehicle warthog --data warthog_dynamics_data.csv --out warthog.npz
    """
    if not 0.0 < test_fraction < 1.0:
        raise _fail(f"--test-fraction must lie in (0, 1), got {test_fraction}")
    if not (math.isfinite(block_seconds) and block_seconds > 0):
        raise _fail(f"--block-seconds must be positive, got {block_seconds}")
    if epochs < 1:
        raise _fail(f"--epochs must be >= 1, got {epochs}")
    _check_out(out, ".npz", "--out")
    console = _console(quiet)
    t0 = time.perf_counter()
    with _user_errors():
        from nnilqr.dynamics import FitConfig, fit, save
        from nnilqr.validation import validate

        spec = _dataset_spec(vehicle)
        ds, reports = _load_pairs(data, format, spec, console, quiet)
        duration = len(ds) * ds.dt
        test_block = _auto_block(duration, block_seconds)
        train_ds, test_ds, _ = _holdout(ds, test_fraction, test_block, seed)
        cfg = FitConfig(
            epochs=epochs,
            seed=seed,
            block_seconds=_auto_block(len(train_ds) * ds.dt, FitConfig.block_seconds),
        )
        units = dict(ds.units)
        model, summary = fit(
            train_ds.x,
            train_ds.u,
            train_ds.x_next,
            train_ds.segment,
            state_names=ds.state_names,
            control_names=ds.control_names,
            dt=ds.dt,
            state_units=[units.get(n, "") for n in ds.state_names],
            control_units=[units.get(n, "") for n in ds.control_names],
            t=train_ds.t,
            config=cfg,
            provenance={
                "vehicle": vehicle.value,
                "files": [str(p) for p in data],
                "format": format,
                "cleaning": [_report_dict(r) for r in reports],
                "test_split": {
                    "fraction": test_fraction,
                    "block_seconds": test_block,
                    "seed": seed,
                    "train_pairs": len(train_ds),
                    "test_pairs": len(test_ds),
                },
            },
            progress=not quiet,
        )
        save(model, out)
        console.print(
            f"trained on {len(train_ds)} pairs ({summary.n_train} fit / {summary.n_val} early-"
            f"stopping) in {summary.wall_time_s:.1f} s: {summary.epochs_run} epochs, best "
            f"{summary.best_epoch}{' (stopped early)' if summary.stopped_early else ''}; "
            f"wrote {out}"
        )
        table = validate(
            model,
            test_ds.x,
            test_ds.u,
            test_ds.x_next,
            test_ds.segment,
            test_ds.dt,
            label=f"held-out {test_fraction:.0%} of {', '.join(p.name for p in data)} "
            f"({test_block:.3g} s blocks)",
        )
        console.print(table.rich_table())
        console.print(_gain_line(table))
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(table.dumps())
            console.print(f"wrote {json_out}")
    console.print(f"total wall time {time.perf_counter() - t0:.1f} s")


@app.command(name="validate")
def validate_cmd(
    model: Annotated[Path, typer.Option("--model", "-m", help="Model file from `nnilqr train`.")],
    data: DataOpt,
    format: FormatOpt = "auto",
    json_out: Annotated[
        Path | None,
        typer.Option(
            "--json",
            help=(
                "Write the table as JSON: {output: {one_step_rmse|rollout_1s_rmse|"
                "rollout_3s_rmse: {mlp, arx, persistence}}} (null where not computable)."
            ),
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing.")] = False,
) -> None:
    """Validate a trained model on a log: the same table as `train` prints.

    The log is read, cleaned and resampled with the model's own state/command names and rate;
    the ARX baseline is the one fitted at training time (stored in the model file). Use data the
    model was not trained on (another session, another terrain).

    Example:

        nnilqr validate --model warthog.npz --data other_session.csv --json table.json
    """
    console = _console(quiet)
    _check_files([model], "model file")
    with _user_errors():
        from nnilqr.dynamics import load
        from nnilqr.logs import DatasetSpec
        from nnilqr.validation import validate

        mdl = load(model)
        spec = DatasetSpec(mdl.state_names, mdl.control_names, mdl.dt)
        ds, _ = _load_pairs(data, format, spec, console, quiet)
        table = validate(
            mdl,
            ds.x,
            ds.u,
            ds.x_next,
            ds.segment,
            ds.dt,
            label=f"{model.name} on {', '.join(p.name for p in data)}",
        )
        console.print(table.rich_table())
        console.print(_gain_line(table))
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(table.dumps())
            console.print(f"wrote {json_out}")


# ----------------------------------------------------------------------------------------------
# plants: calibrate / collect
# ----------------------------------------------------------------------------------------------


def _joystick(vehicle: Vehicle, plant: Any) -> Any:
    """The vehicle module's ``joystick_command(stick [2], state [p]) -> u [m]``; the GEM's is
    bound to the plant's own parameters (pedal idle, steering limit), e.g. from ``--plant``."""
    import functools

    mod = importlib.import_module(f"nnilqr.vehicles.{vehicle.value}")
    if vehicle is Vehicle.gem:
        return functools.partial(mod.joystick_command, params=plant.params)
    return mod.joystick_command


def _plant(vehicle: Vehicle, plant_toml: Path | None, terrain: str) -> tuple[Any, dict[str, Any]]:
    """A plant (default or from a TOML) and its parameters as a JSON-ready dict."""
    import dataclasses

    if vehicle is Vehicle.warthog:
        from nnilqr.vehicles.warthog import WarthogParams, WarthogPlant

        params = WarthogParams.from_toml(plant_toml) if plant_toml else WarthogParams()
        return WarthogPlant(params, terrain=terrain), params.to_dict()
    from nnilqr.vehicles.gem import GemParams, GemPlant

    if terrain != "asphalt":
        raise ValueError(f"--terrain {terrain!r}: the GEM plant has no terrain option")
    params = GemParams.from_toml(plant_toml) if plant_toml else GemParams()
    return GemPlant(params), dataclasses.asdict(params)


#: |v| (m/s) above which a simulated drive has diverged: twice the top speed (Warthog 4.5 m/s,
#: GEM 25 mph = 11.2 m/s)
_DIVERGED_SPEED = {Vehicle.warthog: 9.0, Vehicle.gem: 22.4}


def _check_drive(rec: Any, vehicle: Vehicle) -> None:
    """Refuse to write a drive whose plant diverged (non-finite states, or |v| beyond twice the
    top speed); the message names the first bad row and time so the plant bug can be replayed."""
    import numpy as np

    v = rec.true[:, rec.state_names.index("v")]
    bad = ~np.isfinite(rec.true).all(axis=1) | (np.abs(v) > _DIVERGED_SPEED[vehicle])
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise RuntimeError(
            f"the {vehicle.value} plant diverged at row {k} (t = {rec.t[k]:.2f} s, v = "
            f"{v[k]:.3g} m/s, {int(bad.sum())} of {bad.size} rows bad; command before it "
            f"{np.round(rec.commands[max(k - 1, 0)], 4).tolist()}); nothing written"
        )


@app.command()
def collect(
    vehicle: Annotated[Vehicle, typer.Option("--vehicle", "-v", help="Which plant to drive.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Log file to write (.parquet).")],
    minutes: Annotated[float, typer.Option(help="Simulated driving time, minutes.")] = 60.0,
    seed: Annotated[int, typer.Option(help="Seed of the stick signal, plant and noise.")] = 0,
    terrain: Annotated[
        str, typer.Option(help="Warthog ground: asphalt, grass, gravel or sand.")
    ] = "asphalt",
    plant_toml: Annotated[
        Path | None,
        typer.Option("--plant", help="Plant parameters (TOML from `nnilqr calibrate`)."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing.")] = False,
) -> None:
    """Drive a simulated vehicle with a simulated joystick and write the log.

    A person's stick (holds, steps, ramps, smooth wander, reversing on the Warthog, braking on
    the GEM) drives the plant over the whole envelope; the log holds the measured states (true
    plus odometry/GPS-like noise) and the commands in the same channel names the real readers
    produce (Warthog: v, w, v_cmd, w_cmd, x, y, heading; GEM: v, steer, steer_rate, w,
    throttle, brake, steer_rate_cmd, x, y, heading), with vehicle, seed, minutes and the plant
    parameters in its metadata, so that `nnilqr train --data LOG.parquet` takes it unchanged.

    Example:

        nnilqr collect --vehicle warthog --minutes 60 --seed 1 --terrain grass --out grass.parquet
    """
    if not (math.isfinite(minutes) and minutes > 0):
        raise _fail(f"--minutes must be positive, got {minutes}")
    _check_out(out, ".parquet", "--out")
    if plant_toml is not None:
        _check_files([plant_toml], "plant file")
    console = _console(quiet)
    with _user_errors():
        import numpy as np

        from nnilqr.collect import OdometryNoise, drive, record_to_log
        from nnilqr.logs import write_parquet

        plant, params = _plant(vehicle, plant_toml, terrain)
        noise = OdometryNoise()
        t0 = time.perf_counter()
        joystick = _joystick(vehicle, plant)
        rec = drive(plant, joystick, minutes, seed, noise=noise, progress=not quiet)
        wall = time.perf_counter() - t0
        _check_drive(rec, vehicle)
        meta = {
            "vehicle": vehicle.value,
            "seed": seed,
            "minutes": minutes,
            "terrain": terrain if vehicle is Vehicle.warthog else None,
            "plant_file": str(plant_toml) if plant_toml else None,
            "plant_params": params,
            "noise_sigma": dict(noise.sigma),
            "clipped_commands": rec.clipped_commands,
            "dt": float(plant.spec.dt),
            "time_source": "simulation clock",
            "generator": "nnilqr collect",
        }
        mod = importlib.import_module(f"nnilqr.vehicles.{vehicle.value}")
        source = f"nnilqr collect --vehicle {vehicle.value} --seed {seed}"
        log = record_to_log(rec, mod.LOG_CHANNELS, source=source, meta=meta)
        write_parquet(log, out)
    from rich.table import Table

    tab = Table(title=f"collected {minutes:g} min of {vehicle.value} driving -> {out.name}")
    for col in ("channel", "unit", "min", "max"):
        tab.add_column(col, justify="left" if col in ("channel", "unit") else "right")
    for name in log.names:
        a = log[name]
        tab.add_row(name, log.units[name], f"{np.min(a):.3f}", f"{np.max(a):.3f}")
    console.print(tab)
    console.print(
        f"{log.n_rows} rows at {plant.spec.dt:g} s, {rec.clipped_commands} commands clipped, "
        f"simulated in {wall:.1f} s; wrote {out}"
    )


def _replay_blocks(log: Any, window_s: float, holdout: float, seed: int) -> tuple[Any, Any]:
    """Masks [T] (fit, held-out) and segment ids [T] of whole replay windows of a uniform log."""
    from nnilqr.dynamics import block_split

    sp = block_split(log.segment, float(log.meta["dt"]), val_fraction=holdout,
                     block_seconds=window_s, seed=seed)  # fmt: skip
    return sp, _pair_key(log.segment, sp.block)


@app.command()
def calibrate(
    vehicle: Annotated[Vehicle, typer.Option("--vehicle", "-v", help="Which plant to fit.")],
    data: Annotated[Path, typer.Option("--data", "-d", help="A real driving log of the vehicle.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Plant parameters to write (.toml).")],
    format: FormatOpt = "auto",
    terrain: Annotated[
        str, typer.Option(help="Warthog: the ground the log was driven on (friction fitted).")
    ] = "asphalt",
    free: Annotated[
        list[str] | None,
        typer.Option(
            "--free",
            help=(
                "Parameter to fit (repeat for several). Default: the vehicle module's default set "
                "(Warthog: torsional, max_torque, max_accel, max_yaw_accel; GEM: drive gains, "
                "deadband, coast, lag, brake, rolling)."
            ),
            show_default=False,
        ),
    ] = None,
    window_s: Annotated[float, typer.Option(help="Replay window length, s.")] = 10.0,
    holdout: Annotated[
        float, typer.Option(help="Fraction of the windows held out for the RMSE table.")
    ] = 0.3,
    max_evals: Annotated[int, typer.Option(help="Optimizer budget (objective evaluations).")] = 60,
    seed: Annotated[int, typer.Option(help="Seed of the window split.")] = 0,
    start: Annotated[
        Path | None, typer.Option("--start", help="Start from these parameters (TOML).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing.")] = False,
) -> None:
    """Fit a plant's free parameters to a real log by replaying its commands open loop.

    The log is cut into windows of --window-s seconds, each replayed from the logged state;
    --holdout of them (whole windows, seeded) are kept out of the fit. The fitted parameters go
    to a TOML file that `nnilqr collect --plant` (and the plant classes) load. The table shows
    the replay RMSE on the held-out windows of the fitted plant, of the starting parameters and
    of a naive first-order lag fitted on the same windows (issue targets: Warthog v <= 0.3 m/s,
    w <= 0.3 rad/s; GEM speed <= 0.4 m/s).

    Example:

        nnilqr calibrate --vehicle gem --data dynamics_data.csv --out gem.toml
    """
    if not 0.0 < holdout < 1.0:
        raise _fail(f"--holdout must lie in (0, 1), got {holdout}")
    if not (math.isfinite(window_s) and window_s > 0):
        raise _fail(f"--window-s must be positive, got {window_s}")
    if max_evals < 1:
        raise _fail(f"--max-evals must be >= 1, got {max_evals}")
    _check_files([data])
    if start is not None:
        _check_files([start], "plant file")
    _check_out(out, ".toml", "--out")
    console = _console(quiet)
    with _user_errors():
        from nnilqr.logs import read_log, resample

        spec = _dataset_spec(vehicle)
        log, report = read_log(data, format)
        console.print(report.rich_table())
        if report.format != format:
            console.print(f"format auto -> [bold]{report.format}[/] for {data}")
        chans = [*spec.state_names, *spec.control_names]
        if vehicle is Vehicle.gem:
            chans = ["v", *spec.control_names] + (["steer"] if "steer" in log else [])
        u = resample(log.select(list(dict.fromkeys(chans))), spec.dt)
        sp, seg = _replay_blocks(u, window_s, holdout, seed)
        t0 = time.perf_counter()
        if vehicle is Vehicle.warthog:
            rows, params = _calibrate_warthog(
                u, sp, seg, terrain, free, window_s, max_evals, start, console, quiet
            )
            names = ("v RMSE m/s", "w RMSE rad/s")
        else:
            if terrain != "asphalt":
                raise ValueError(f"--terrain {terrain!r}: the GEM plant has no terrain option")
            rows, params = _calibrate_gem(u, sp, seg, free, window_s, max_evals, start, console)
            names = ("v RMSE m/s",)
        params.to_toml(out)
    from rich.table import Table

    n_fit = len({int(s) for s in seg[sp.train]})
    n_held = len({int(s) for s in seg[sp.val]})
    tab = Table(
        title=f"replay RMSE on {n_held} held-out {window_s:g} s windows of {data.name} "
        f"(fitted on {n_fit})"
    )
    tab.add_column("model")
    for n in names:
        tab.add_column(n, justify="right")
    for label, vals in rows:
        tab.add_row(label, *(f"{v:.4f}" if math.isfinite(v) else "n/a" for v in vals))
    console.print(tab)
    console.print(f"calibrated in {time.perf_counter() - t0:.1f} s; wrote {out}")


def _calibrate_warthog(
    u: Any, sp: Any, seg: Any, terrain: str, free: list[str] | None, window_s: float,
    max_evals: int, start: Path | None, console: Any, quiet: bool,
) -> tuple[list[tuple[str, tuple[float, ...]]], Any]:  # fmt: skip
    import numpy as np
    from rich.progress import Progress

    from nnilqr.vehicles import warthog as wm

    U = np.column_stack([u["v_cmd"], u["w_cmd"]])
    Y = np.column_stack([u["v"], u["w"]])
    tr, va = sp.train, sp.val
    x0 = wm.WarthogParams.from_toml(start) if start else wm.WarthogParams()
    with Progress(disable=quiet, transient=True, console=console) as bar:
        task = bar.add_task("calibrating warthog", total=max_evals + 2)

        def tick(k: int, cost: float) -> None:
            bar.update(task, completed=k, description=f"calibrating warthog (cost {cost:.4f})")

        params, rep = wm.calibrate(
            U[tr], Y[tr], seg[tr], wm.SPEC.dt, terrain=terrain,
            free=tuple(free) if free else wm.DEFAULT_FREE, x0=x0, window_s=window_s,
            max_evaluations=max_evals, progress=tick,
        )  # fmt: skip
    console.print(
        f"fitted {dict(zip(rep.free, (round(x, 5) for x in rep.x), strict=True))} from "
        f"{dict(zip(rep.free, (round(x, 5) for x in rep.x0), strict=True))}: fit-window RMSE "
        f"v {rep.rmse_v0:.4f} -> {rep.rmse_v:.4f} m/s, w {rep.rmse_w0:.4f} -> {rep.rmse_w:.4f} "
        f"rad/s ({rep.n_evaluations} evaluations, {rep.n_windows} windows; {rep.message})"
    )
    lag = wm.FirstOrderLag.fit(U[tr], Y[tr], seg[tr], wm.SPEC.dt)
    held = (U[va], Y[va], seg[va], wm.SPEC.dt)
    rows = [
        ("plant, calibrated", wm.replay_rmse(params, *held, terrain=terrain, window_s=window_s)),
        ("plant, start parameters", wm.replay_rmse(x0, *held, terrain=terrain, window_s=window_s)),
        ("first-order lag", lag.replay_rmse(*held, window_s=window_s)),
    ]
    return rows, params


def _calibrate_gem(
    u: Any, sp: Any, seg: Any, free: list[str] | None, window_s: float, max_evals: int,
    start: Path | None, console: Any,
) -> tuple[list[tuple[str, tuple[float, ...]]], Any]:  # fmt: skip
    import inspect

    import numpy as np

    from nnilqr.vehicles import gem as gm

    cmd = np.column_stack([u[c] for c in gm.SPEC.control_names])
    v = u["v"]
    steer = u["steer"] if "steer" in u else None
    tr, va = sp.train, sp.val
    x0 = gm.GemParams.from_toml(start) if start else gm.GemParams()
    default_free = inspect.signature(gm.calibrate).parameters["free"].default
    st_tr = None if steer is None else steer[tr]
    st_va = None if steer is None else steer[va]
    with console.status("calibrating gem (scipy least_squares over the replay windows)"):
        params, rep = gm.calibrate(
            cmd[tr], v[tr], seg[tr], gm.SPEC.dt, steer=st_tr,
            free=tuple(free) if free else default_free, x0=x0, window_s=window_s,
            max_nfev=max_evals,
        )  # fmt: skip
    console.print(
        f"fitted {dict(zip(rep.free, (round(x, 5) for x in rep.fitted), strict=True))} from "
        f"{dict(zip(rep.free, (round(x, 5) for x in rep.initial), strict=True))}: fit-window "
        f"speed RMSE {rep.rmse_initial:.4f} -> {rep.rmse_fitted:.4f} m/s ({rep.nfev} "
        f"evaluations, {rep.n_windows} windows; {rep.message})"
    )
    lag = gm.fit_first_order_lag(cmd[tr], v[tr], seg[tr], gm.SPEC.dt)
    held = (cmd[va], v[va], seg[va], gm.SPEC.dt)
    rows = [
        ("plant, calibrated", (gm.replay_rmse(params, *held, steer=st_va, window_s=window_s),)),
        ("plant, start parameters", (gm.replay_rmse(x0, *held, steer=st_va, window_s=window_s),)),
        ("first-order lag", (gm.lag_replay_rmse(lag, *held, window_s=window_s),)),
    ]
    return rows, params


# ----------------------------------------------------------------------------------------------
# tracks
# ----------------------------------------------------------------------------------------------


@tracks_app.command("list")
def tracks_list(
    vehicle: Annotated[
        Vehicle | None, typer.Option("--vehicle", "-v", help="Only this vehicle's tracks.")
    ] = None,
) -> None:
    """List the tracks: name, vehicle, length, speed range, description.

    Ideal tracks (the paper's shapes, sizes and speeds documented as estimates in
    nnilqr.tracks) show their lap length and the intended speed range (the lowest curve speed
    to the cruise speed; a recorded run also starts and ends at rest). Real references are read
    from ../shared/data/real when used; their size is in the description.

    Example:

        nnilqr tracks list --vehicle gem
    """
    import numpy as np
    from rich.table import Table

    from nnilqr import tracks

    tab = Table(title="tracks")
    for col in ("name", "vehicle", "length m", "speed m/s", "description"):
        tab.add_column(col, justify="right" if col in ("length m", "speed m/s") else "left")
    for name in tracks.list_tracks(vehicle.value if vehicle else None):
        if name in tracks.TRACKS:
            s = tracks.TRACKS[name]
            g = tracks.ideal_geometry(name)
            cap = np.minimum(s.v_cruise, np.sqrt(s.a_lat / np.maximum(np.abs(g.curvature), 1e-12)))
            length = f"{g.lap_length:.0f}" + (f" x{s.laps}" if s.laps > 1 else "")
            tab.add_row(name, s.vehicle, length, f"{cap.min():.1f}-{s.v_cruise:.1f}", s.description)
        else:
            r = tracks.REAL_REFERENCES[name]
            tab.add_row(name, r.vehicle, "real", "real", r.description)
    _console().print(tab)


@tracks_app.command("show")
def tracks_show(
    name: Annotated[str, typer.Argument(help="A track name from `nnilqr tracks list`.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Figure to write (.png).")],
    seed: Annotated[int, typer.Option(help="Seed of the simulated driver and GPS.")] = 0,
    glitch: Annotated[
        bool, typer.Option(help="Add the track's GPS speed glitch (the paper's eight).")
    ] = False,
) -> None:
    """Record a track the paper's way and plot it (path coloured by speed, speed over s).

    An ideal track is driven by the simulated human on the vehicle's plant and recorded by the
    simulated GPS, then fitted with the smoothing spline; the ideal geometry is overlaid. A real
    reference is read from ../shared/data/real.

    Example:

        nnilqr tracks show gem-eight --glitch --out eight.png
    """
    _check_out(out, ".png", "--out")
    with _user_errors():
        from nnilqr import tracks

        if name not in tracks.list_tracks():
            raise ValueError(f"unknown track {name!r}; known: {', '.join(tracks.list_tracks())}")
        console = _console()
        with console.status(f"recording {name}"), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ref = tracks.load_reference(name, seed=seed, glitch=glitch)
        for w in caught:  # e.g. rows of a real reference dropped as too slow: say so
            console.print(f"[yellow]note:[/] {w.message}")
        ideal = tracks.ideal_geometry(name) if name in tracks.TRACKS else None
        tracks.plot_track(ref, ideal, out=out, title=f"{name}: {ref.length:.0f} m")
    console.print(
        f"{name}: {ref.length:.0f} m, {'closed' if ref.closed else 'open'}, speed "
        f"{float(ref.speed.min()):.1f}-{float(ref.speed.max()):.1f} m/s; wrote {out}"
    )


# ----------------------------------------------------------------------------------------------
# closed loop: track / paper
# ----------------------------------------------------------------------------------------------


class Formulation(StrEnum):
    """Error-state formulations of the tracking problem."""

    frenet = "frenet"
    paper = "paper"


class TrackController(StrEnum):
    """Controllers of `nnilqr track` (`nnilqr paper --controllers` also knows ilqr-real, which
    is nnilqr on a model trained on the real log: here, pass that model to nnilqr)."""

    nnilqr = "nnilqr"
    ilqr_nominal = "ilqr-nominal"
    pure_pursuit = "pure-pursuit"
    stanley = "stanley"
    lqr = "lqr"


@app.command()
def track(
    vehicle: Annotated[Vehicle, typer.Option("--vehicle", "-v", help="Which vehicle.")],
    reference: Annotated[
        str,
        typer.Option(
            "--reference",
            "-r",
            help="A track name (`nnilqr tracks list`) or a CSV with x, y and v columns.",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the run's outputs.")],
    model: Annotated[
        Path | None,
        typer.Option("--model", "-m", help="Learned model (.npz); needed by nnilqr only."),
    ] = None,
    controller: Annotated[
        TrackController,
        typer.Option(
            "--controller",
            "-c",
            help="nnilqr (iLQR-MPC on --model), ilqr-nominal (iLQR-MPC on the nominal lag "
            "model, no learning), or a baseline: pure-pursuit, stanley (GEM), lqr.",
        ),
    ] = TrackController.nnilqr,
    coords: Annotated[
        str, typer.Option(help="Coordinates of a reference CSV: xy, utm or latlon.")
    ] = "xy",
    utm_zone: Annotated[int | None, typer.Option(help="UTM zone of a utm reference CSV.")] = None,
    plant: Annotated[
        Path | None, typer.Option("--plant", help="Plant parameters (.toml, from calibrate).")
    ] = None,
    terrain: Annotated[str, typer.Option(help="Warthog: ground of the plant.")] = "asphalt",
    formulation: Annotated[
        Formulation,
        typer.Option(help="iLQR error-state formulation (frenet: curvature-correct)."),
    ] = Formulation.frenet,
    iterations: Annotated[int, typer.Option(help="iLQR iterations per MPC step.")] = 3,
    seed: Annotated[int, typer.Option(help="Seeds the sensors, the plant and the reference.")] = 0,
) -> None:
    """Track a reference in closed loop: the iLQR MPC on a learned model (default), the iLQR
    MPC on the nominal model, or a classical baseline.

    Writes OUT/log.parquet (true, measured and estimated state, commands, solver records),
    OUT/metrics.json and the figures (path, speed and error, commands with bounds), and prints
    the metrics: ACE/MCE/AVE/MVE against the TRUE position, and as the GPS saw it.

    Example:

        nnilqr track --vehicle warthog --model w.npz --reference warthog-combination --out runs/w

        nnilqr track --vehicle gem --controller stanley --reference gem-oval --out runs/stanley
    """
    from rich.table import Table

    name = controller.value
    if name == TrackController.nnilqr and model is None:
        raise _fail("--model is required with --controller nnilqr (a model from `nnilqr train`)")
    if model is not None:
        _check_files([model], "model file")
    if plant is not None:
        _check_files([plant], "plant file")
    with _user_errors():
        from nnilqr import dynamics, experiments, tracks

        mdl = dynamics.load(model) if model is not None and name == "nnilqr" else None
        ref = tracks.load_reference(
            reference, vehicle=vehicle.value, seed=seed, coords=coords, utm_zone=utm_zone
        )
        plant_obj, _ = _plant(vehicle, plant, terrain)
        ctrl = experiments.make_controller(
            name,
            vehicle.value,
            ref,
            model=mdl,
            formulation=formulation.value,
            iterations=iterations,
        )
        form = formulation.value if name in experiments.ILQR_CONTROLLERS else "-"
        label = f"{reference}: {experiments.run_label(name, form)}"
        result, figs = experiments.run_track(
            vehicle.value, ctrl, ref, seed=seed, out_dir=out, label=label, plant=plant_obj,
            progress=True,
        )  # fmt: skip
    m = result.metrics
    tab = Table(title=f"{vehicle.value} on {label}: {result.reason}")
    for col in ("", "ACE m", "MCE m", "AVE m/s", "MVE m/s"):
        tab.add_column(col, justify="right")
    for row_name, e in (("true position", m.true), ("as the GPS saw it", m.measured)):
        tab.add_row(row_name, *(f"{v:.3f}" for v in (e.ace, e.mce, e.ave, e.mve)))
    console = _console()
    console.print(tab)
    console.print(
        f"solve time p50 {m.solve_ms_p50:.2f} ms, p99 {m.solve_ms_p99:.2f} ms, max "
        f"{m.solve_ms_max:.2f} ms; {m.fallback_steps} fallback and {m.safe_stop_steps} "
        f"safe-stop steps of {m.steps}; {result.out_of_bounds} commands out of bounds"
    )
    console.print(f"wrote {out}/log.parquet, metrics.json, " + ", ".join(p.name for p in figs))


@app.command()
def paper(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for all outputs.")] = Path(
        "runs/paper"
    ),
    quick: Annotated[
        bool, typer.Option("--quick", help="A few minutes of data, one short track each.")
    ] = False,
    minutes: Annotated[
        float | None, typer.Option(help="Simulated driving per vehicle (default 60; quick 6).")
    ] = None,
    epochs: Annotated[int | None, typer.Option(help="Training epochs (default 200).")] = None,
    seed: Annotated[int, typer.Option(help="Seeds everything.")] = 0,
    vehicles: Annotated[
        list[Vehicle] | None, typer.Option("--vehicle", help="Vehicles to run (default both).")
    ] = None,
    formulations: Annotated[
        list[Formulation] | None,
        typer.Option("--formulation", help="Formulations to run (default both)."),
    ] = None,
    controllers: Annotated[
        str | None,
        typer.Option(
            "--controllers",
            help="Comma-separated controllers, or 'all': nnilqr, pure-pursuit, stanley, lqr, "
            "ilqr-nominal (iLQR on the nominal lag model), ilqr-real (Warthog: iLQR on a model "
            "trained on the real TAMU log; skipped with a note without ../shared/data/real). "
            "Default: nnilqr and the baselines.",
        ),
    ] = None,
    real_data: Annotated[
        Path | None,
        typer.Option("--real-data", help="Folder of the real logs (default ../shared/data/real)."),
    ] = None,
    jobs: Annotated[
        int | None,
        typer.Option(
            "--jobs",
            "-j",
            min=1,
            help="Worker processes for the trainings and runs (default: the CPU cores). "
            "Results do not depend on it.",
        ),
    ] = None,
) -> None:
    """The paper's experiments end to end: for each vehicle collect simulated joystick data,
    train the MLP, track all of its paper tracks with every selected controller (the iLQR ones
    with both formulations), and write OUT/results.json, OUT/table.md (Table I beside the
    paper's, the controller comparison) and OUT/report.html.

    Example:

        nnilqr paper --quick --out runs/quick

        nnilqr paper --vehicle warthog --controllers nnilqr,ilqr-real,lqr --out runs/real
    """
    from nnilqr import experiments

    kw: dict[str, Any] = {"seed": seed}
    if minutes is not None:
        kw["minutes"] = minutes
    if epochs is not None:
        kw["epochs"] = epochs
    if vehicles:
        kw["vehicles"] = tuple(v.value for v in vehicles)
    if formulations:
        kw["formulations"] = tuple(f.value for f in formulations)
    if real_data is not None:
        kw["real_data"] = real_data
    if jobs is not None:
        kw["jobs"] = jobs
    console = _console()
    with _user_errors():
        if controllers is not None:
            kw["controllers"] = experiments.parse_controllers(controllers)
        config = experiments.PaperConfig.quick(**kw) if quick else experiments.PaperConfig(**kw)
        results = experiments.paper(out, config, console=console)
    console.print((out / "table.md").read_text())
    t = results["timings"]
    console.print(
        f"total {t['total_s']:.0f} s with {t['jobs']:g} worker(s) (models "
        f"{t.get('models_s', 0):.0f} s, runs {t['runs_wall_s']:.0f} s, report "
        f"{t['report_s']:.0f} s); wrote "
        f"{out}/results.json, table.md, report.html"
    )


# ----------------------------------------------------------------------------------------------
# ROS 2: the live nodes run in their own environment
# ----------------------------------------------------------------------------------------------

_ROS_NODES = {
    "control": "the MPC as a node: /odom (+ /fix) in, /cmd_vel or GEM commands out, watchdog",
    "sim": "the calibrated plant as a node: commands in, odometry and GPS out",
    "record": "record the run's topics to a ROS 2 bag (MCAP) that `nnilqr train` reads",
}


def _run_ros_node(node: str, args: list[str]) -> None:
    """Run ``nnilqr.ros2.<node>`` here when rclpy imports, else in .venv-ros2's Python."""
    import importlib.util
    import sys

    module = {"record": "bag"}.get(node, node)
    if importlib.util.find_spec("rclpy") is not None:
        mod = importlib.import_module(f"nnilqr.ros2.{module}")
        raise typer.Exit(mod.main(args) or 0)
    root = Path(__file__).resolve().parents[2]
    py = root / ".venv-ros2" / "bin" / "python"
    if not py.exists():
        raise _fail(
            f"ROS 2 is not installed here: run `make ros2-env` (it builds {py.parent.parent})"
        )
    os.execv(str(py), [str(py), "-m", f"nnilqr.ros2.{module}", *args])
    sys.exit(1)  # pragma: no cover  (execv does not return)


def _ros_command(node: str) -> None:
    def command(ctx: typer.Context) -> None:
        _run_ros_node(node, list(ctx.args))

    command.__doc__ = (
        f"{_ROS_NODES[node][0].upper()}{_ROS_NODES[node][1:]}.\n\n"
        f"All options go to the node: `nnilqr ros2 {node} --help` lists them."
    )
    ros2_app.command(
        name=node,
        context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
        add_help_option=False,
    )(command)


for _node in _ROS_NODES:
    _ros_command(_node)

if __name__ == "__main__":  # pragma: no cover
    app()
