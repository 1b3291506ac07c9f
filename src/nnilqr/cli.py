"""The `nnilqr` command line: wires the modules together (docs/design.md, "Data flow").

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
- ``nnilqr faults``: the fault-injection campaign (every fault kind of ``nnilqr.faults`` on
  both vehicles, several seeds) -> a table as Markdown and JSON, with its invariants.
- ``nnilqr config show``: the controller's effective settings for a vehicle, with units.

``--vehicle`` takes a built-in vehicle (``gem``, ``warthog``) or a vehicle file ``PATH.toml``
(``nnilqr.vehicles.files``); nothing here knows a vehicle by name.

Heavy imports (JAX, MuJoCo, commonroad) happen inside the commands so that ``--help`` and
``--version`` answer at once. A bad input (missing file, unusable log, bad option value) ends
with exit code 2 and one red line that names the file or parameter, never a traceback; set the
environment variable ``NNILQR_TRACEBACK=1`` to see the traceback instead.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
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
    rich_markup_mode=None,  # help text as written: brackets ([log], [[state]]) are not markup
)
tracks_app = typer.Typer(
    rich_markup_mode=None,
    help="The reference-path library: the paper's tracks and the real driven references.",
    no_args_is_help=True,
)
app.add_typer(tracks_app, name="tracks")
ros2_app = typer.Typer(
    rich_markup_mode=None,
    help=(
        "The live ROS 2 nodes (control, sim, record). They run in the ROS 2 environment "
        "(.venv-ros2, `make ros2-env`); pass `--help` after the node name for its options. "
        "`topics --vehicle V` lists the topics V runs on (no ROS needed)."
    ),
    no_args_is_help=True,
)
app.add_typer(ros2_app, name="ros2")
config_app = typer.Typer(
    help="The controller's settings (mpc.toml).", no_args_is_help=True, rich_markup_mode=None
)
app.add_typer(config_app, name="config")

#: exit code of every user error (bad file, unusable log, bad option value)
EXIT_USAGE = 2
#: exit code of a `track` run that ended before the end of its reference (its files written)
EXIT_INCOMPLETE = 3


VehicleOpt = Annotated[
    str,
    typer.Option(
        "--vehicle",
        "-v",
        help="A built-in vehicle (gem, warthog) or a vehicle file PATH.toml (see the README, "
        "'Add your vehicle').",
        show_default=False,
    ),
]
MapOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--map",
        help="Log column of a channel, CHANNEL=COLUMN (repeat), for CSV/Parquet logs in any "
        "layout, e.g. --map v=speed --map v_cmd=cmd_lin: such a log is then read as a generic "
        "CSV/Parquet, whatever its header resembles (a ROS 2 bag: CHANNEL=TOPIC[:FIELD]). Adds "
        "to, and overrides, the vehicle file's [log] map.",
        show_default=False,
    ),
]
TimeOpt = Annotated[
    str | None,
    typer.Option(
        "--time",
        help="Time column of a generic CSV/Parquet log, COLUMN[:UNIT] with UNIT s, ms, us or ns "
        "(default s), e.g. --time stamp:ns.",
        show_default=False,
    ),
]
RowDtOpt = Annotated[
    float | None,
    typer.Option(
        "--row-dt",
        help="Row spacing in seconds of a generic CSV/Parquet log without a time column (its "
        "rows evenly spaced), e.g. --row-dt 0.05; instead of --time.",
        show_default=False,
    ),
]
ForceOpt = Annotated[bool, typer.Option("--force", help="Overwrite the output file if it exists.")]


def _jobs_option(note: str = "") -> Any:
    """The ``--jobs/-j`` option of a command that runs closed loops in a worker pool (default:
    the CPU cores); ``note`` is appended to its help."""
    return Annotated[
        int | None,
        typer.Option(
            "--jobs", "-j", min=1,
            help=f"Worker processes (default: the CPU cores).{' ' + note if note else ''}",
        ),
    ]  # fmt: skip


def _vehicle(text: str) -> Any:
    """The :class:`~nnilqr.vehicles.definition.VehicleDef` of ``--vehicle``."""
    from nnilqr import vehicles

    return vehicles.get(text)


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
    warnings.showwarning = _warning_line


def _warning_line(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    """A library warning under the command line: one line on stderr, ``warning: <message>``
    (not the source file and line a Python warning names)."""
    import sys

    print(f"warning: {message}", file=sys.stderr if file is None else file)


# ----------------------------------------------------------------------------------------------
# shared helpers
# ----------------------------------------------------------------------------------------------


#: columns of the tables when the output is not a terminal (a pipe, a file, CI): wide enough
#: that no table truncates its cells
PIPE_WIDTH = 160


def _console(quiet: bool = False) -> Any:
    import sys

    from rich.console import Console

    return Console(quiet=quiet, width=None if sys.stdout.isatty() else PIPE_WIDTH)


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


#: exit code after Ctrl-C (128 + SIGINT, the shell's convention)
EXIT_INTERRUPTED = 130
#: exit code after SIGTERM (128 + SIGTERM)
EXIT_TERMINATED = 143


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that it takes the same way out."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated


@contextlib.contextmanager
def _interrupt_is_one_line(what: str) -> Iterator[None]:
    """Ctrl-C or SIGTERM inside (a terminal, a job runner's timeout, systemd): the workers
    are stopped as for Ctrl-C, then one line on stderr (``interrupted: <what>`` or
    ``terminated: <what>``), exit code 130 or 143, no traceback (the workers ignore SIGINT;
    the command stops them)."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _raise_terminated) if main else None
    try:
        yield
    except KeyboardInterrupt as exc:
        from rich.console import Console

        term = isinstance(exc, _Terminated)
        word = "terminated" if term else "interrupted"
        Console(stderr=True).print(f"[yellow]{word}:[/] {what}", soft_wrap=True)
        raise typer.Exit(EXIT_TERMINATED if term else EXIT_INTERRUPTED) from None
    finally:
        if main:
            signal.signal(signal.SIGTERM, old)


def _check_files(paths: Sequence[Path], what: str = "data file") -> None:
    for p in paths:
        if not p.exists():
            raise _fail(f"{what} not found: {p}")


def _check_out(path: Path, suffix: str, option: str, force: bool = True) -> None:
    if path.suffix != suffix:
        raise _fail(f"{option} {path}: the file name must end in {suffix}")
    if not force and path.exists():
        raise _fail(f"{option} {path} exists: pass --force to overwrite it")
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)


def _layout(
    vdef: Any | None,
    fmt: str,
    mapping: list[str] | None,
    time_col: str | None,
    row_dt: float | None = None,
) -> Callable[[Path], tuple[str, dict[str, str] | None, dict[str, Any]]]:
    """How each data file is read: ``path -> (format, mapping, reader options)`` for
    ``logs.read_log``, from ``--format``, ``--map``, ``--time`` and ``--row-dt`` and the
    vehicle file's ``[log]`` table (none when ``vdef`` is None), in this order:

    1. ``--format`` named (not ``auto``): that format; the vehicle's ``[log]`` map, timing and
       unit scales only when it is generic (csv, parquet); the flags always.
    2. a log nnilqr wrote (an nnilqr Parquet file: ``collect``, ``track``): read as such (its
       channels are named inside); a ROS 2 bag, unless the vehicle's ``[log]`` names its
       topics (``format = "ros-bag"``): as a bag, its channels on the vehicle's default
       topics (``nnilqr.ros2.topics``: what ``nnilqr ros2 record --vehicle`` records),
       ``--map`` naming others.
    3. the vehicle's ``[log]`` format (not ``auto``): it, with its map, timing and scales,
       updated by the flags.
    4. ``--map``, ``--time`` or ``--row-dt`` given: a generic CSV/Parquet log (as the file's
       first bytes say) with the vehicle's map updated by them.
    5. the layout detected from the header; where none matches, the vehicle's ``[log]`` map
       as a generic log, else an error that says how to name the columns.
    """
    from nnilqr.logs import CHANNELS, LogError, detect_format

    own = (*vdef.spec.state_names, *vdef.spec.control_names) if vdef is not None else ()
    flags = dict[str, str]()
    for item in mapping or []:
        chan, sep, col = item.partition("=")
        if not sep or not chan.strip() or not col.strip():
            raise ValueError(f"--map {item!r}: expected CHANNEL=COLUMN, e.g. --map v=speed")
        chan = chan.strip()
        if chan not in CHANNELS and chan not in own:
            whose = f"the {vdef.name}'s are {', '.join(own)}; " if vdef is not None else ""
            extra = ", ".join(c for c in CHANNELS if c not in own)
            raise ValueError(
                f"--map {item!r}: {chan!r} is no channel ({whose}others a log may hold: {extra})"
            )
        flags[chan] = col.strip()

    def timing(tc: str | None, rdt: float | None, what: str) -> dict[str, Any]:
        if tc:
            col, _, unit = tc.partition(":")
            unit = unit or "s"
            if unit not in ("s", "ms", "us", "ns"):
                raise ValueError(f"{what} {tc!r}: unknown unit {unit!r}; use one of s, ms, us, ns")
            return {"time": col, "time_unit": unit}
        return {} if rdt is None else {"row_dt": float(rdt)}

    if row_dt is not None and not (math.isfinite(row_dt) and row_dt > 0):
        raise ValueError(f"--row-dt must be a positive number of seconds, got {row_dt}")
    if time_col and row_dt is not None:
        raise ValueError("--time and --row-dt: give the time column or the row spacing, not both")
    own_time = timing(time_col, row_dt, "--time")
    given = bool(flags or own_time)
    v_map = dict(vdef.log_mapping) if vdef is not None else {}
    v_time = timing(vdef.log_time, vdef.log_row_dt, "[log] time") if vdef is not None else {}
    v_scale = dict(vdef.log_scale) if vdef is not None else {}
    v_fmt = vdef.log_format if vdef is not None else "auto"
    bag_map: dict[str, str] = {}  # a bag recorded on the vehicle's default ROS 2 topics
    if vdef is not None:
        from nnilqr.ros2.topics import vehicle_topics

        try:
            bag_map = vehicle_topics(vdef).bag_mapping()
        except ValueError:  # a state no ROS 2 topic measures: its bag needs --map
            pass

    def generic(name: str, with_vehicle: bool) -> tuple[str, dict[str, str] | None, dict]:
        mp = {**(v_map if with_vehicle else {}), **flags}
        opts = dict(own_time or (v_time if with_vehicle else {}))
        if with_vehicle and v_scale:
            opts["scale"] = {k: v for k, v in v_scale.items() if k in mp}
        return name, (mp or None), opts

    def named(name: str, path: Path | None = None) -> tuple[str, dict[str, str] | None, dict]:
        if name in ("csv", "parquet"):  # the generic one the file is: its first bytes say
            return generic(_generic_kind(path) if path is not None else name, True)
        return name, (flags or None), dict(own_time)

    chosen: dict[Path, tuple[str, dict[str, str] | None, dict[str, Any]]] = {}

    def resolve(path: Path) -> tuple[str, dict[str, str] | None, dict[str, Any]]:
        # each file once: reading it and recording its layout in the provenance ask twice
        if path in chosen:
            return chosen[path]
        name, mp, opts = pick(path)
        if name in ("csv", "parquet") and not ({"time", "row_dt"} & set(opts)):
            raise LogError(
                f"{path}: a generic {name} log needs its timing: --time COLUMN[:UNIT] (its time "
                f"column) or --row-dt SECONDS (its rows' spacing), or time / row_dt in the "
                f"vehicle file's [log] table"
            )
        chosen[path] = (name, mp, opts)
        return chosen[path]

    def pick(path: Path) -> tuple[str, dict[str, str] | None, dict[str, Any]]:
        if fmt != "auto":
            return named(fmt, path)
        try:
            found: str | None = detect_format(path)
            missed = None
        except LogError as err:  # no layout matches the header: kept for the message below
            found, missed = None, err
        if found == "nnilqr-parquet":
            if given:
                _console().print(
                    f"[yellow]note:[/] {path}: a log nnilqr wrote names its channels and "
                    f"times; --map, --time and --row-dt are not applied to it",
                    soft_wrap=True,
                )
            return found, None, {}
        if found == "ros-bag" and v_fmt != "ros-bag":  # a bag: on the vehicle's topics
            return found, ({**bag_map, **flags} or None), dict(own_time)
        if v_fmt != "auto":
            return named(v_fmt, path)
        if given or (found is None and v_map):  # (a bag was read as a bag above)
            return generic(_generic_kind(path), True)
        if found is not None:
            return named(found) if found == "parquet" else (found, None, {})
        head = str(missed).split("; use ")[0]  # the header it read; then the CLI's way
        raise LogError(
            f"{head}; name its columns: --map CHANNEL=COLUMN for every state and command "
            f"of the vehicle and --time COLUMN[:UNIT] (or --row-dt SECONDS), or a vehicle "
            f"file (--vehicle FILE.toml) whose [log] table does; or --format NAME for a "
            f"known layout (nnilqr train --help)"
        )

    return resolve


def _generic_kind(path: Path) -> str:
    """``"parquet"`` for a Parquet file (its magic bytes, whatever its name), else ``"csv"``."""
    try:
        with open(path, "rb") as fh:
            return "parquet" if fh.read(4) == b"PAR1" else "csv"
    except OSError:
        return "parquet" if path.suffix == ".parquet" else "csv"


def _pair_key(*ids: Any) -> Any:
    """Row-wise ids [K] of the distinct consecutive runs of the given id arrays [K] each."""
    import numpy as np

    a = np.stack([np.asarray(i) for i in ids], axis=1)
    change = np.any(np.diff(a, axis=0) != 0, axis=1)
    return np.concatenate([[0], np.cumsum(change)]).astype(np.int64)


def _rollout_fields(rollout_steps: int | None) -> dict[str, int]:
    """FitConfig fields of ``--rollout-steps H``: ``rollout_steps`` (and with ``H = 1`` a
    window at every row, the paper's one-step loss); none when the option is not given."""
    if rollout_steps is None:
        return {}
    return {"rollout_steps": rollout_steps, **({"rollout_stride": 1} if rollout_steps == 1 else {})}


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

    try:
        sp = block_split(
            ds.segment, ds.dt, val_fraction=fraction, block_seconds=block_s, seed=seed, t=ds.t
        )
    except ValueError as err:
        raise ValueError(
            f"{ds.source or 'the data'}: {len(ds)} pairs "
            f"({len(ds) * ds.dt:.3g} s at {ds.dt:g} s), too few to hold out "
            f"{fraction:.0%} in blocks of {block_s:g} s ({err}); more or longer logs, or a "
            f"smaller --block-seconds"
        ) from None
    key = _pair_key(ds.segment, sp.block)
    keyed = dataclasses.replace(ds, segment=key)
    train = keyed.take(sp.train)
    test = keyed.take(sp.val)
    return train, test, sp


def _load_pairs(
    data: Sequence[Path],
    fmt: str,
    spec: Any,
    console: Any,
    quiet: bool,
    layout: Callable[[Path], tuple[str, dict[str, str] | None, dict[str, Any]]],
    labels: Sequence[str] | None = None,
) -> tuple[Any, list[Any]]:
    """Read ``data`` (each file as ``layout`` says, :func:`_layout`) into the model's pairs;
    print each file's cleaning report and the layout chosen where ``--format`` was auto."""
    from nnilqr.logs import load_dataset, reports_table

    _check_files(data)
    ds, reports = load_dataset(
        list(data), fmt, spec.state_names, spec.control_names, spec.dt, progress=not quiet,
        labels=labels, layout=layout,
    )  # fmt: skip
    for r in reports:
        console.print(r.rich_table())
        if r.format != fmt:
            console.print(f"format {fmt} -> [bold]{r.format}[/] for {r.file}")
    if len(reports) > 1:
        console.print(reports_table(reports))
    return ds, reports


def _foreign_logs(data: Sequence[Path], vdef: Any | None, console: Any) -> None:
    """Warn of a log nnilqr collected with another vehicle (its Parquet metadata names it):
    a model of this vehicle would learn that one's dynamics."""
    if vdef is None:
        return
    from nnilqr.logs import collected_with

    for path in data:
        other = collected_with(path) if path.is_file() else None
        if other and other != vdef.name:
            console.print(
                f"[yellow]{path}: collected with the {other}, not the {vdef.name}[/]: a model of "
                f"the {vdef.name} trained on it learns the {other}'s dynamics",
                soft_wrap=True,
            )


def _commands_beyond_bounds(ds: Any, vdef: Any | None, console: Any) -> None:
    """Say which logged commands lie outside the vehicle's command bounds (a yellow line per
    command: the share of pairs, the extreme value, the bounds). They are kept: the log is
    what the vehicle did; but the MPC never sends such a command, and a share of them often
    means a wrong unit or bound in the vehicle file."""
    import numpy as np

    if vdef is None or len(ds) == 0:
        return
    spec = vdef.spec
    for j, name in enumerate(ds.control_names):
        if name not in spec.control_names:
            continue
        k = spec.control_names.index(name)
        lo, hi = float(spec.lower_array[k]), float(spec.upper_array[k])
        tol = 1e-6 * max(1.0, abs(lo), abs(hi))
        u = ds.u[:, j]
        out = (u < lo - tol) | (u > hi + tol)
        if not out.any():
            continue
        worst = float(u[out][np.argmax(np.abs(u[out]))])
        unit = spec.control_units[k] if k < len(spec.control_units) else ""
        console.print(
            f"[yellow]{name}: {out.mean():.1%} of the logged commands lie outside the "
            f"{vdef.name}'s bounds [{lo:g}, {hi:g}] {unit} (up to {worst:g})[/]: kept, but the "
            f"MPC never sends them; a wrong unit or bound in the vehicle file?",
            soft_wrap=True,
        )


def _data_labels(
    data: Sequence[Path], labels: Sequence[str] | None
) -> tuple[list[Path], list[str]]:
    """Split ``--data PATH[:LABEL]`` into paths and session labels; ``--label`` (one per
    ``--data``) overrides them; the default label is the file name without its suffix."""
    paths, labs = [], []
    for p in data:
        head, sep, tail = str(p).rpartition(":")
        if sep and head and tail and "/" not in tail and not p.exists():
            paths.append(Path(head))
            labs.append(tail)
        else:
            paths.append(p)
            labs.append(p.stem)
    if labels:
        if len(labels) != len(paths):
            raise _fail(f"--label given {len(labels)} times for {len(paths)} --data files")
        labs = [str(v) for v in labels]
    return paths, labs


def _file_hashes(paths: Sequence[Path], labels: Sequence[str]) -> list[dict[str, Any]]:
    """Provenance of each data file: path, session label, size and sha256. A folder (a ROS 2
    bag: metadata.yaml and its storage files) is hashed over its files in name order, each
    file's path within it and then its bytes; its size is theirs together."""
    import hashlib

    out = []
    for p, lab in zip(paths, labels, strict=True):
        h = hashlib.sha256()
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        for f in files:
            if p.is_dir():
                h.update(f.relative_to(p).as_posix().encode() + b"\0")
            with f.open("rb") as fh:
                for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                    h.update(block)
        size = sum(f.stat().st_size for f in files)
        out.append({"path": str(p), "label": lab, "bytes": size, "sha256": h.hexdigest()})
    return out


def _command_line() -> list[str]:
    """The running command as arguments: ``nnilqr <command>`` and its options as parsed
    (defaults left out)."""
    import click

    ctx = click.get_current_context(silent=True)
    if ctx is None:
        import sys

        return ["nnilqr", *sys.argv[1:]]
    out = ["nnilqr", ctx.info_name or ""]
    for param in ctx.command.params:
        value = ctx.params.get(param.name or "")
        if value is None or value == param.default or value == []:
            continue
        opt = param.opts[0] if param.opts else str(param.name)
        for v in value if isinstance(value, list | tuple) else [value]:
            out += [opt] if v is True else [opt, str(v)]
    return out


def _coverage_of(ds: Any) -> Any:
    """The training coverage (ranges and GMM density) of a Dataset's (x, u)."""
    from nnilqr.coverage import dataset_coverage

    return dataset_coverage(ds)


#: share of a log outside the training coverage above which validate warns
OOD_WARN_FRACTION = 0.05


def _coverage_line(cov: Any, ds: Any, console: Any, what: str) -> dict[str, Any]:
    """Print (and return) how much of ``ds`` lies outside ``cov``; yellow above 5 %."""
    summ = cov.summary(ds.x, ds.u)
    worst = max(summ["outside_range_fraction_per_channel"].items(), key=lambda kv: kv[1])
    line = (
        f"coverage of {what}: {summ['outside_range_fraction']:.1%} of {summ['samples']} samples "
        f"outside the training ranges (most: {worst[0]} {worst[1]:.1%}), "
        f"{summ['ood_fraction']:.1%} with OOD score > 1"
    )
    if max(summ["outside_range_fraction"], summ["ood_fraction"]) > OOD_WARN_FRACTION:
        console.print(
            f"[yellow]warning: {line}: the model is asked about states and commands it was not "
            "trained on; its figures there are extrapolation[/]"
        )
    else:
        console.print(line)
    return summ


def _model_coverage(model: Any) -> Any:
    """The Coverage stored in a model file, or None (older files have none)."""
    from nnilqr.coverage import Coverage

    d = model.metadata.get("coverage")
    return None if d is None else Coverage.from_dict(d)


def _check_json_out(path: Path | None) -> None:
    """Refuse a --json that cannot be written before any work is done."""
    if path is not None and path.is_dir():
        raise _fail(f"--json {path}: a directory; name the file to write (e.g. {path}/out.json)")


def _write_json(path: Path, obj: Any, console: Any) -> None:
    import json

    from nnilqr.dynamics import _json_default

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, default=_json_default))
    console.print(f"wrote {path}")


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
LabelOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--label",
        help="Session label of each --data file, in order (repeat; or write --data PATH:LABEL). "
        "Files with the same label form one session. Default: the file name.",
        show_default=False,
    ),
]
FigureOpt = Annotated[
    Path | None,
    typer.Option(
        "--figure",
        help="Write a figure (.png/.svg/.pdf): rollouts against the measured signals and the "
        "log against the training coverage.",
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
            "drive-slip, drive-raw, iac, nnilqr-parquet, ros-bag, csv, parquet (the last two "
            "with --map). Default: the vehicle file's [log] format, else auto."
        ),
    ),
]


RolloutStepsOpt = Annotated[
    int | None,
    typer.Option(
        "--rollout-steps",
        help="Training loss over open-loop rollouts of H steps: the model rolled out from each "
        "window's measured first state under the logged commands, loss = mean squared "
        "whitened error over the H steps; windows never cross a segment or session border. "
        "1 is the paper's one-step loss. Default: FitConfig's (10).",
    ),
]


@app.command()
def train(
    vehicle: VehicleOpt,
    data: DataOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Model file to write (.npz).")],
    format: FormatOpt = "auto",
    mapping: MapOpt = None,
    time_col: TimeOpt = None,
    row_dt: RowDtOpt = None,
    force: ForceOpt = False,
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
        Path | None,
        typer.Option(
            "--json",
            help="Also write everything shown as JSON: validation table and its context, "
            "coverage, cleaning reports, training summary, provenance.",
        ),
    ] = None,
    labels: LabelOpt = None,
    figure: FigureOpt = None,
    ensemble: Annotated[
        int,
        typer.Option(
            "--ensemble",
            help="Train K models that differ in their seed (seed, seed+1, ...) and write them "
            "in one file; member 0 is the model K = 1 gives and the one the MPC plans on, the "
            "others give the predictive spread that validate reports.",
        ),
    ] = 1,
    rollout_steps: RolloutStepsOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing.")] = False,
) -> None:
    """Learn the vehicle's dynamics (the paper's MLP) from driving logs.

    Reads and cleans each log (prints the cleaning report), resamples it to the vehicle's rate
    and channels (Warthog 20 Hz: x = (v, w), u = (v_cmd, w_cmd); GEM 30 Hz: x = (v,
    steer_rate), u = (throttle, brake, steer_rate_cmd); a vehicle file: its [[state]] and
    [[control]] channels), holds out --test-fraction of the data in whole time
    blocks, trains on the rest (with its own early-stopping split) and prints the validation
    table on the held-out blocks: one-step and 1 s / 3 s open-loop rollout RMSE of the MLP, the
    linear ARX baseline and persistence, with the MLP's gain over ARX. The model file also
    holds the training coverage (per-channel ranges and a density model of (x, u), printed),
    which `validate` and the MPC use to say when they leave it, and its provenance (files
    with sha256 hashes and session labels, the command, the version).

    Example:

        \b
        nnilqr train --vehicle warthog --data warthog_dynamics_data.csv --out warthog.npz

        \b
        nnilqr train --vehicle vehicles/rc_car.toml --data run.csv --out rc.npz

        \b
        nnilqr train --vehicle vehicles/rc_car.toml --data other.csv --map v=speed_mps \\
            --map steer_rate_cmd=servo_rate --time stamp:us --out rc2.npz

    The first reads run.csv as the vehicle file's [log] table says; the second renames two of
    its columns and the time for a log written otherwise.
    """
    if not 0.0 < test_fraction < 1.0:
        raise _fail(f"--test-fraction must lie in (0, 1), got {test_fraction}")
    if not (math.isfinite(block_seconds) and block_seconds > 0):
        raise _fail(f"--block-seconds must be positive, got {block_seconds}")
    if epochs < 1:
        raise _fail(f"--epochs must be >= 1, got {epochs}")
    if ensemble < 1:
        raise _fail(f"--ensemble must be >= 1, got {ensemble}")
    if rollout_steps is not None and rollout_steps < 1:
        raise _fail(f"--rollout-steps must be >= 1, got {rollout_steps}")
    _check_out(out, ".npz", "--out", force)
    _check_json_out(json_out)
    console = _console(quiet)
    t0 = time.perf_counter()
    with _user_errors():
        from nnilqr.dynamics import FitConfig, fit_ensemble, save
        from nnilqr.validation import ensemble_spread, validate

        vdef = _vehicle(vehicle)
        spec = vdef.dataset_spec
        data, labs = _data_labels(data, labels)
        layout = _layout(vdef, format, mapping, time_col, row_dt)
        ds, reports = _load_pairs(data, format, spec, console, quiet, layout, labs)
        _commands_beyond_bounds(ds, vdef, console)
        _foreign_logs(data, vdef, console)
        duration = len(ds) * ds.dt
        test_block = _auto_block(duration, block_seconds)
        train_ds, test_ds, _ = _holdout(ds, test_fraction, test_block, seed)
        cfg = FitConfig(
            epochs=epochs,
            seed=seed,
            block_seconds=_auto_block(len(train_ds) * ds.dt, FitConfig.block_seconds),
            **_rollout_fields(rollout_steps),
        )
        # the vehicle's units: the log's columns were converted to them, and a model of them
        # is checked against the vehicle it is loaded for
        sp = vdef.spec
        units = {
            **dict(ds.units),
            **dict(zip(sp.state_names, sp.state_units, strict=True)),
            **dict(zip(sp.control_names, sp.control_units, strict=True)),
        }
        members, summaries = fit_ensemble(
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
                "vehicle": vdef.name,
                "vehicle_source": (
                    str(Path(vdef.source).resolve())
                    if vdef.source.endswith(".toml")
                    else vdef.source
                ),
                "files": [str(p) for p in data],
                "data": _file_hashes(data, labs),
                "sessions": list(ds.sessions),
                "command": _command_line(),
                "format": format,
                "layouts": [
                    dict(zip(("format", "mapping", "options"), layout(p), strict=True), file=str(p))
                    for p in data
                ],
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
            members=ensemble,
        )
        model, summary = members[0], summaries[0]
        cov = _coverage_of(train_ds)
        model = model.replace_metadata(coverage=cov.to_dict())
        save(model, out, members=members[1:])
        console.print(cov.rich_table())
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
        spread = None
        if ensemble > 1:
            spread = ensemble_spread(members, test_ds.x, test_ds.u, test_ds.x_next, test_ds.segment)
            console.print(spread.rich_table("ensemble spread on the held-out blocks"))
        test_cov = _coverage_line(cov, test_ds, console, "the held-out blocks")
        if figure is not None:
            from nnilqr.plots import plot_validation

            plot_validation(
                model, test_ds.x, test_ds.u, test_ds.segment, figure,
                coverage=cov, title=f"{out.name}: held-out blocks",
            )  # fmt: skip
            console.print(f"wrote {figure}")
        if json_out is not None:
            _write_json(
                json_out,
                {
                    "validation": table.to_json(),
                    "validation_info": table.info(),
                    "units": units,
                    "coverage": {
                        "ranges": cov.rows(),
                        "model": cov.to_dict(),
                        "held_out": test_cov,
                    },
                    "training": summary.to_dict(history=False),
                    "provenance": model.metadata["provenance"],
                    "model": str(out),
                    "ensemble_spread": None if spread is None else spread.to_json(),
                },
                console,
            )
    console.print(f"total wall time {time.perf_counter() - t0:.1f} s")


@app.command(name="validate")
def validate_cmd(
    data: DataOpt,
    model: Annotated[
        Path | None,
        typer.Option(
            "--model", "-m", help="Model file from `nnilqr train` (optional with --by-session)."
        ),
    ] = None,
    format: FormatOpt = "auto",
    vehicle: Annotated[
        str | None,
        typer.Option(
            "--vehicle",
            "-v",
            help="The vehicle (name or PATH.toml) whose [log] table reads the data; default: "
            "the channels and rate stored in the model.",
        ),
    ] = None,
    mapping: MapOpt = None,
    time_col: TimeOpt = None,
    row_dt: RowDtOpt = None,
    json_out: Annotated[
        Path | None,
        typer.Option(
            "--json",
            help=(
                "Write everything shown as JSON: {validation: {output: {one_step_rmse|"
                "rollout_1s_rmse|rollout_3s_rmse: {mlp, arx, persistence}}}, validation_info, "
                "coverage, cleaning, by_session} (null where not computable)."
            ),
        ),
    ] = None,
    labels: LabelOpt = None,
    figure: FigureOpt = None,
    by_session: Annotated[
        bool,
        typer.Option(
            "--by-session",
            help="Leave-one-session-out: for each session (--label / PATH:LABEL), train on "
            "all the others and validate on it; one log alone is cut into --chunks sessions.",
        ),
    ] = False,
    chunks: Annotated[
        int, typer.Option(help="With --by-session and one session: contiguous parts to cut.")
    ] = 5,
    epochs: Annotated[int, typer.Option(help="With --by-session: maximum training epochs.")] = 100,
    seed: Annotated[int, typer.Option(help="With --by-session: training seed.")] = 0,
    rollout_steps: Annotated[
        int | None,
        typer.Option(
            "--rollout-steps",
            help="With --by-session: each fold's training loss over open-loop rollouts of H "
            "steps (as `train --rollout-steps`; 1 is the paper's one-step loss). Default: "
            "FitConfig's (10).",
        ),
    ] = None,
    adapt: Annotated[
        bool,
        typer.Option(
            "--adapt",
            help="Also evaluate online adaptation: walk each session in time, fit the model's "
            "last layer by recursive least squares on the steps before each rollout start "
            "only, and print the 1 s / 3 s rollout RMSE with and without it (with "
            "--by-session: of each fold's model on its held-out session).",
        ),
    ] = False,
    forgetting: Annotated[
        float, typer.Option(help="With --adapt: the RLS forgetting factor in (0, 1].")
    ] = 0.995,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing.")] = False,
) -> None:
    """Validate a trained model on a log: the same table as `train` prints.

    The log is read, cleaned and resampled with the model's own state/command names and rate;
    the ARX baseline is the one fitted at training time (stored in the model file). Use data the
    model was not trained on (another session, another terrain).

    With a model that carries its training coverage, it also reports the share of the log
    outside the training ranges and above the OOD score threshold, in yellow above 5 %.

    With --by-session it runs leave-one-session-out instead (train on all sessions but one,
    validate on the held-out one, for each) and prints the per-session table; the channels
    and rate are the --vehicle's (or the --model's).

    Example:

        \b
        nnilqr validate --model warthog.npz --data other_session.csv --json table.json

        \b
        nnilqr validate --by-session --vehicle warthog --data a.csv:day1 --data b.csv:day2

        \b
        nnilqr validate --model warthog.npz --adapt --data a.csv:day1 --data b.csv:day2
    """
    _check_json_out(json_out)
    console = _console(quiet)
    if model is None and not (by_session and vehicle is not None):
        raise _fail("--model is required (or --by-session with --vehicle)")
    if not (math.isfinite(forgetting) and 0.0 < forgetting <= 1.0):
        raise _fail(f"--forgetting must lie in (0, 1], got {forgetting}")
    adapt_cfg = None
    if adapt:
        from nnilqr.adaptation import AdaptationConfig

        adapt_cfg = AdaptationConfig(forgetting=forgetting)
    if model is not None:
        _check_files([model], "model file")
    if chunks < 2:
        raise _fail(f"--chunks must be >= 2, got {chunks}")
    if rollout_steps is not None and rollout_steps < 1:
        raise _fail(f"--rollout-steps must be >= 1, got {rollout_steps}")
    with _user_errors():
        from nnilqr.dynamics import load_ensemble
        from nnilqr.logs import DatasetSpec
        from nnilqr.validation import ensemble_spread, validate

        members = load_ensemble(model) if model is not None else ()
        mdl = members[0] if members else None
        vdef = _vehicle(vehicle) if vehicle is not None else None
        if vdef is not None and mdl is not None:  # both: they must describe the same model
            from nnilqr.vehicles.base import learned_model_step

            try:
                learned_model_step(mdl, vdef.spec)
            except ValueError as err:
                raise ValueError(f"--vehicle {vehicle} does not fit {model}: {err}") from None
        if vdef is None and mdl is not None:  # the vehicle file it was trained with reads logs
            source = mdl.metadata.get("provenance", {}).get("vehicle_source", "")
            if str(source).endswith(".toml") and Path(source).is_file():
                vdef = _vehicle(str(source))
                console.print(f"logs read as the model's vehicle file says: {source}")
            elif str(source).endswith(".toml"):
                console.print(
                    f"[yellow]the model's vehicle file {source} is not there[/]: its [log] "
                    f"table cannot read the logs (pass --vehicle FILE.toml)",
                    soft_wrap=True,
                )
        if mdl is not None:
            spec = DatasetSpec(mdl.state_names, mdl.control_names, mdl.dt)
        else:
            spec = vdef.dataset_spec
        data, labs = _data_labels(data, labels)
        layout = _layout(vdef, format, mapping, time_col, row_dt)
        ds, reports = _load_pairs(data, format, spec, console, quiet, layout, labs)
        _commands_beyond_bounds(ds, vdef, console)
        _foreign_logs(data, vdef, console)
        if by_session:
            _by_session(
                ds, reports, data, labs, chunks, epochs, seed, console, quiet, json_out,
                adapt_cfg, rollout_steps,
            )  # fmt: skip
            return
        assert mdl is not None and model is not None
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
        spread = None
        if len(members) > 1:
            spread = ensemble_spread(members, ds.x, ds.u, ds.x_next, ds.segment)
            console.print(spread.rich_table())
        adaptation = None
        if adapt_cfg is not None:
            adaptation = _adaptation(mdl, ds, adapt_cfg, console)
        cov = _model_coverage(mdl)
        cov_summary = None
        if cov is None:
            console.print("coverage: the model file holds no training coverage (older file)")
        else:
            cov_summary = _coverage_line(cov, ds, console, "the log")
            per = {}
            for i, lab in enumerate(ds.sessions):
                part = ds.take(ds.session == i)
                if len(part) and len(ds.sessions) > 1:
                    per[lab] = cov.summary(part.x, part.u)
            if per:
                cov_summary = {**cov_summary, "per_session": per}
        if figure is not None:
            from nnilqr.plots import plot_validation

            plot_validation(
                mdl, ds.x, ds.u, ds.segment, figure, coverage=cov,
                title=f"{model.name} on {', '.join(p.name for p in data)}",
            )  # fmt: skip
            console.print(f"wrote {figure}")
        if json_out is not None:
            _write_json(
                json_out,
                {
                    "validation": table.to_json(),
                    "validation_info": table.info(),
                    "units": dict(ds.units),
                    "coverage": {
                        "ranges": None if cov is None else cov.rows(),
                        "log": cov_summary,
                    },
                    "cleaning": [_report_dict(r) for r in reports],
                    "data": _file_hashes(data, labs),
                    "model": str(model),
                    "ensemble_spread": None if spread is None else spread.to_json(),
                    "adaptation": adaptation,
                },
                console,
            )


def _adaptation(
    model: Any, ds: Any, cfg: Any, console: Any, label: str | None = None
) -> list[dict[str, Any]]:
    """``validate --adapt``: rollout RMSE with and without online adaptation, per session of
    ``ds`` (or of all of it as ``label``); printed and returned as JSON-ready dicts."""
    from nnilqr.validation import adaptation_table, validate_adaptation

    parts = [(label, ds)] if label is not None else [
        (lab, ds.take(ds.session == i)) for i, lab in enumerate(ds.sessions)
    ]  # fmt: skip
    results = [
        validate_adaptation(model, p.x, p.u, p.x_next, p.segment, config=cfg, label=str(lab))
        for lab, p in parts
        if len(p)
    ]
    console.print(
        adaptation_table(results, title=f"online adaptation (forgetting {cfg.forgetting:g})")
    )
    return [r.to_json() for r in results]


def _by_session(
    ds: Any,
    reports: Sequence[Any],
    data: Sequence[Path],
    labs: Sequence[str],
    chunks: int,
    epochs: int,
    seed: int,
    console: Any,
    quiet: bool,
    json_out: Path | None,
    adapt_cfg: Any = None,
    rollout_steps: int | None = None,
) -> None:
    """``validate --by-session``: leave-one-session-out on ``ds`` (one session alone is cut
    into ``chunks`` contiguous parts), with the held-out session's coverage (and with
    ``adapt_cfg`` the online adaptation of each fold's model on its held-out session); each
    fold trains with ``rollout_steps`` (None: FitConfig's default)."""
    import dataclasses

    import numpy as np

    from nnilqr.dynamics import FitConfig
    from nnilqr.validation import leave_one_session_out, loso_table

    sessions, ses = ds.sessions, ds.session
    note = ""
    if len(sessions) < 2:
        K = len(ds)
        ses = np.minimum((np.arange(K) * chunks) // max(K, 1), chunks - 1)
        sessions = tuple(f"{sessions[0]}#{c + 1}/{chunks}" for c in range(chunks))
        note = f" (one session: cut into {chunks} contiguous parts)"
    # pair runs end at session borders, so no training window spans a held-out session
    ds = dataclasses.replace(ds, segment=_pair_key(ds.segment, ses), session=ses, sessions=sessions)
    units = dict(ds.units)
    block = _auto_block(len(ds) * ds.dt * (1 - 1 / len(sessions)), FitConfig.block_seconds)
    cfg = FitConfig(epochs=epochs, seed=seed, block_seconds=block, **_rollout_fields(rollout_steps))
    folds = leave_one_session_out(
        ds.x, ds.u, ds.x_next, ds.segment, ds.session, ds.sessions,
        state_names=ds.state_names, control_names=ds.control_names, dt=ds.dt,
        state_units=[units.get(c, "") for c in ds.state_names],
        control_units=[units.get(c, "") for c in ds.control_names], t=ds.t, config=cfg,
        progress=None if quiet else console.print,
    )  # fmt: skip
    console.print(loso_table(folds, title=f"leave-one-session-out{note}"))
    out = []
    for f in folds:
        train = ds.take(ds.session != ds.sessions.index(f.session))
        test = ds.take(ds.session == ds.sessions.index(f.session))
        cov = _coverage_of(train)
        summ = _coverage_line(cov, test, console, f"held-out session {f.session}")
        out.append({**f.to_json(), "coverage": summ})
        if adapt_cfg is not None:
            out[-1]["adaptation"] = _adaptation(f.model, test, adapt_cfg, console, f.session)
    if json_out is not None:
        _write_json(
            json_out,
            {
                "by_session": out,
                "units": units,
                "note": note.strip(" ()"),
                "fit_config": cfg.to_dict(),
                "cleaning": [_report_dict(r) for r in reports],
                "data": _file_hashes(data, labs),
            },
            console,
        )


# ----------------------------------------------------------------------------------------------
# plants: calibrate / collect
# ----------------------------------------------------------------------------------------------


def _plant(vdef: Any, plant_file: Path | None, terrain: str | None) -> tuple[Any, dict[str, Any]]:
    """The vehicle's plant (default parameters, a TOML from calibrate, or a learned model
    ``.npz`` as the plant) and its parameters as a JSON-ready dict."""
    return vdef.plant(plant_file, vdef.check_terrain(terrain))


def _check_drive(rec: Any, vdef: Any) -> None:
    """Refuse to write a drive whose plant diverged (non-finite states, or |v| beyond twice the
    vehicle's top speed); the message names the first bad row and time so the plant bug can be
    replayed."""
    import numpy as np

    v = rec.true[:, rec.state_names.index("v")]
    bad = ~np.isfinite(rec.true).all(axis=1) | (np.abs(v) > 2.0 * vdef.top_speed)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise RuntimeError(
            f"the {vdef.name} plant diverged at row {k} (t = {rec.t[k]:.2f} s, v = "
            f"{v[k]:.3g} m/s, {int(bad.sum())} of {bad.size} rows bad; command before it "
            f"{np.round(rec.commands[max(k - 1, 0)], 4).tolist()}); nothing written"
        )


TerrainOpt = Annotated[
    str | None,
    typer.Option(
        help="The plant's ground, for vehicles that have terrains (Warthog: asphalt, grass, "
        "gravel, sand; default the first)."
    ),
]
PlantOpt = Annotated[
    Path | None,
    typer.Option(
        "--plant",
        help="Plant parameters (TOML from `nnilqr calibrate`), or a learned model (.npz) to "
        "use as the plant (a digital twin trained on other data).",
    ),
]


@app.command()
def collect(
    vehicle: VehicleOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Log file to write (.parquet).")],
    minutes: Annotated[float, typer.Option(help="Simulated driving time, minutes.")] = 60.0,
    seed: Annotated[int, typer.Option(help="Seed of the stick signal, plant and noise.")] = 0,
    terrain: TerrainOpt = None,
    plant_toml: PlantOpt = None,
    force: ForceOpt = False,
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

        \b
        nnilqr collect --vehicle warthog --minutes 60 --seed 1 --terrain grass --out grass.parquet
    """
    if not (math.isfinite(minutes) and minutes > 0):
        raise _fail(f"--minutes must be positive, got {minutes}")
    _check_out(out, ".parquet", "--out", force)
    if plant_toml is not None:
        _check_files([plant_toml], "plant file")
    console = _console(quiet)
    with _user_errors():
        import numpy as np

        from nnilqr.collect import OdometryNoise, drive, record_to_log
        from nnilqr.logs import write_parquet

        vdef = _vehicle(vehicle)
        terrain = vdef.check_terrain(terrain)
        plant, params = _plant(vdef, plant_toml, terrain)
        noise = OdometryNoise()
        t0 = time.perf_counter()
        rec = drive(plant, vdef.joystick(plant), minutes, seed, noise=noise, progress=not quiet)
        wall = time.perf_counter() - t0
        _check_drive(rec, vdef)
        meta = {
            "vehicle": vdef.name,
            "vehicle_source": vdef.source,
            "seed": seed,
            "minutes": minutes,
            "terrain": terrain,
            "plant_file": str(plant_toml) if plant_toml else None,
            "plant_params": params,
            "noise_sigma": dict(noise.sigma),
            "clipped_commands": rec.clipped_commands,
            "dt": float(plant.spec.dt),
            "time_source": "simulation clock",
            "generator": "nnilqr collect",
        }
        source = f"nnilqr collect --vehicle {vehicle} --seed {seed}"
        log = record_to_log(rec, vdef.log_channels, source=source, meta=meta)
        write_parquet(log, out)
    from rich.table import Table

    tab = Table(title=f"collected {minutes:g} min of {vdef.name} driving -> {out.name}")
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
    vehicle: VehicleOpt,
    data: Annotated[Path, typer.Option("--data", "-d", help="A real driving log of the vehicle.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Plant parameters to write (.toml).")],
    format: FormatOpt = "auto",
    mapping: MapOpt = None,
    time_col: TimeOpt = None,
    row_dt: RowDtOpt = None,
    force: ForceOpt = False,
    terrain: Annotated[
        str | None,
        typer.Option(
            help="The ground the log was driven on, for plants with terrains (its "
            "friction can be fitted; Warthog: asphalt, grass, gravel, sand)."
        ),
    ] = None,
    free: Annotated[
        list[str] | None,
        typer.Option(
            "--free",
            help=(
                "Parameter to fit (repeat for several). Default: the vehicle's default set "
                "(Warthog: torsional, max_torque, max_accel, max_yaw_accel; GEM: drive gains, "
                "deadband, coast, lag, brake, rolling; a vehicle file: its family's pedal maps "
                "and lags, nnilqr.vehicles.fit_plant.DEFAULT_FREE)."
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
    of a naive first-order lag fitted on the same windows (targets of the built-in plants:
    Warthog v <= 0.3 m/s, w <= 0.3 rad/s; GEM speed <= 0.4 m/s).

    Example:

        \b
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
    _check_out(out, ".toml", "--out", force)
    console = _console(quiet)
    with _user_errors():
        from nnilqr.logs import check_spacing, read_log, resample
        from nnilqr.vehicles.calibration import CalibrationJob

        vdef = _vehicle(vehicle)
        if vdef.calibration is None:
            raise ValueError(f"the {vdef.name} plant has no calibration ({vdef.source})")
        given = terrain
        terrain = vdef.check_terrain(terrain)
        fmt, mp, opts = _layout(vdef, format, mapping, time_col, row_dt)(data)
        log, report = read_log(data, fmt, mapping=mp, **opts)
        console.print(report.rich_table())
        if report.format != format:
            console.print(f"format {format} -> [bold]{report.format}[/] for {data}")
        if given is None and vdef.terrains:
            console.print(
                f"[yellow]no --terrain: fitting the {vdef.name}'s default ground, "
                f"{terrain!r}[/] (its grounds: {', '.join(vdef.terrains)})"
            )
        check_spacing(log, vdef.spec.dt)
        own = (*vdef.spec.state_names, *vdef.spec.control_names)  # required; others if logged
        need = [c for c in vdef.calibration_channels if c in own or c in log]
        missing = [c for c in need if c not in log]
        if missing:
            raise ValueError(f"{data}: the {vdef.name} calibration needs channel(s) {missing}; "
                             f"the log has {list(log.names)}")  # fmt: skip
        u = resample(log.select(need), vdef.spec.dt)
        sp, seg = _replay_blocks(u, window_s, holdout, seed)
        t0 = time.perf_counter()
        from rich.progress import Progress

        with Progress(disable=quiet, transient=True, console=console) as bar:
            task = bar.add_task(f"calibrating {vdef.name}", total=max_evals + 2)

            def tick(k: int, cost: float) -> None:
                bar.update(task, completed=k, description=f"calibrating (cost {cost:.4f})")

            result = vdef.calibration(
                CalibrationJob(
                    u, sp.train, sp.val, seg, terrain=terrain,
                    free=tuple(free) if free else None, start=start, window_s=window_s,
                    budget=max_evals, progress=tick,
                )
            )  # fmt: skip
        console.print(result.report.summary())
        result.write(out)
        rows, names = result.rows, result.columns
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


# ----------------------------------------------------------------------------------------------
# tracks
# ----------------------------------------------------------------------------------------------


@tracks_app.command("list")
def tracks_list(
    vehicle: Annotated[
        str | None, typer.Option("--vehicle", "-v", help="Only this vehicle's tracks.")
    ] = None,
) -> None:
    """List the tracks: name, vehicle, length, speed range, description.

    Ideal tracks (the paper's shapes, sizes and speeds documented as estimates in
    nnilqr.tracks) show their lap length and the intended speed range (the lowest curve speed
    to the cruise speed; a recorded run also starts and ends at rest). Real references are read
    from ../shared/data/real when used; their size is in the description.

    Example:

        \b
        nnilqr tracks list --vehicle gem
    """
    import numpy as np
    from rich.table import Table

    from nnilqr import tracks

    tab = Table(title="tracks")
    for col in ("name", "vehicle", "length m", "speed m/s", "description"):
        tab.add_column(col, justify="right" if col in ("length m", "speed m/s") else "left")
    for name in tracks.list_tracks(_vehicle(vehicle).name if vehicle else None):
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

        \b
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


MpcConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--mpc-config",
        help="The controller's settings (TOML: formulation, [mpc] horizon/iterations/bounds, "
        "[weights] incl. control_rate); `nnilqr config show` prints the effective values.",
    ),
]


ParamsDirOpt = Annotated[
    Path | None,
    typer.Option(
        "--params",
        help="Folder of tuned settings from `nnilqr tune --out`: CONTROLLER.toml, or "
        "VEHICLE/CONTROLLER.toml when several vehicles were tuned. A controller without a "
        "file keeps its defaults; the output says which file each controller used.",
    ),
]


def _controller_config(
    vdef: Any,
    path: Path | None,
    formulation: Any = None,
    horizon: int | None = None,
    iterations: int | None = None,
) -> Any:
    """The effective controller settings: the vehicle's defaults, the file, then the options."""
    from nnilqr.control_config import effective
    from nnilqr.mpc import MAX_HORIZON

    if path is not None and path.is_dir():
        raise ValueError(f"--mpc-config {path}: a directory, not a settings file (mpc.toml)")
    over: dict[str, Any] = {}
    if formulation is not None:
        over["formulation"] = str(formulation.value)
    if horizon is not None:
        if not 1 <= horizon <= MAX_HORIZON:
            raise ValueError(f"--horizon must lie in 1..{MAX_HORIZON} steps, got {horizon}")
        over["mpc.horizon"] = horizon
    if iterations is not None:
        if iterations < 1:
            raise ValueError(f"--iterations must be >= 1, got {iterations}")
        over["mpc.iterations"] = iterations
    return effective(vdef, path, over)


class Formulation(StrEnum):
    """Error-state formulations of the tracking problem."""

    frenet = "frenet"
    paper = "paper"


#: the files ``nnilqr track`` writes into its --out folder
RUN_FILES: tuple[str, ...] = (
    "log.parquet",
    "metrics.json",
    "path.png",
    "speed.png",
    "commands.png",
)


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
    vehicle: VehicleOpt,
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
    plant: PlantOpt = None,
    terrain: TerrainOpt = None,
    mpc_config: MpcConfigOpt = None,
    params: Annotated[
        Path | None,
        typer.Option(
            "--params",
            help="A baseline's tuned parameters: the CONTROLLER.toml `nnilqr tune` wrote, or "
            "the folder holding it (default: the baseline's built-in defaults). For the iLQR "
            "controllers use --mpc-config.",
        ),
    ] = None,
    formulation: Annotated[
        Formulation | None,
        typer.Option(
            help="iLQR error-state formulation (frenet: curvature-correct). Default: the "
            "--mpc-config file's, else frenet."
        ),
    ] = None,
    horizon: Annotated[
        int | None, typer.Option(help="MPC horizon, steps (default: the config's / vehicle's).")
    ] = None,
    iterations: Annotated[
        int | None, typer.Option(help="iLQR iterations per MPC step (default 3).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seeds the sensors, the plant and the reference.")] = 0,
    force: Annotated[
        bool, typer.Option("--force", help="Overwrite the run files already in OUT.")
    ] = False,
) -> None:
    """Track a reference in closed loop: the iLQR MPC on a learned model (default), the iLQR
    MPC on the nominal model, or a classical baseline.

    Writes OUT/log.parquet (true, measured and estimated state, commands, solver records),
    OUT/metrics.json and the figures (path, speed and error, commands with bounds), and prints
    the metrics: ACE/MCE/AVE/MVE against the TRUE position, and as the GPS saw it.

    Exit code 0 when the run reaches the end of the reference; 3 when it ends before (time
    limit, safe stop, a diverged or non-finite state, no position fix): its files are written
    all the same and metrics.json says why ("reason", "detail").

    Example:

        \b
        nnilqr track --vehicle warthog --model w.npz --reference warthog-combination --out runs/w

        \b
        nnilqr track --vehicle gem --controller stanley --reference gem-oval --out runs/stanley

        \b
        nnilqr track --vehicle gem --controller stanley --params runs/tune/stanley.toml \\
            --reference gem-oval --out runs/stanley-tuned

        \b
        nnilqr track --vehicle vehicles/rc_car.toml --controller ilqr-nominal \\
            --reference path.csv --mpc-config mpc.toml --out runs/rc
    """
    from rich.table import Table

    name = controller.value
    if name == TrackController.nnilqr and model is None:
        raise _fail("--model is required with --controller nnilqr (a model from `nnilqr train`)")
    there = [f for f in RUN_FILES if (out / f).exists()]
    if there and not force:
        raise _fail(f"--out {out} holds a run ({', '.join(there)}): pass --force to overwrite it")
    if model is not None:
        _check_files([model], "model file")
    if plant is not None:
        _check_files([plant], "plant file")
    if params is not None and name in ("nnilqr", "ilqr-nominal"):
        raise _fail(f"--params is for the baselines; {name} reads its settings from --mpc-config")
    if coords == "utm" and utm_zone is None:
        raise _fail("--coords utm needs --utm-zone ZONE, the reference's UTM zone (14 at TAMU)")
    if utm_zone is not None and coords != "utm":
        raise _fail(f"--utm-zone is for --coords utm; the reference is read as --coords {coords}")
    with _user_errors():
        from nnilqr import baselines, dynamics, experiments, tracks

        vdef = _vehicle(vehicle)
        cfg = _controller_config(vdef, mpc_config, formulation, horizon, iterations)
        tuned = None
        if params is not None:
            path = experiments.tuned_file(params, vdef, name) if params.is_dir() else params
            if path is None:
                raise ValueError(
                    f"--params {params}: no {name}.toml for the {vdef.name} in it (nor in "
                    f"{params / vdef.name})"
                )
            tuned = baselines.load_params(name, vdef, path)
            _console().print(f"{name} parameters: {path}", soft_wrap=True)
        # every member of an ensemble file: the MPC logs their predictive spread per step
        members = dynamics.load_ensemble(model) if model is not None and name == "nnilqr" else ()
        mdl = members[0] if members else None
        ref = tracks.load_reference(
            reference, vehicle=vdef, seed=seed, coords=coords, utm_zone=utm_zone
        )
        ref = _speed_limited(ref, vdef, cfg.mpc if name in experiments.ILQR_CONTROLLERS else None)
        plant_obj, _ = _plant(vdef, plant, terrain)
        ctrl = experiments.make_controller(
            name, vdef, ref, model=mdl, formulation=cfg.formulation, config=cfg.mpc,
            weights=cfg.weights, params=tuned, ensemble=members,
        )  # fmt: skip
        form = cfg.formulation if name in experiments.ILQR_CONTROLLERS else "-"
        label = f"{Path(reference).name}: {experiments.run_label(name, form)}"
        result, figs = experiments.run_track(
            vdef, ctrl, ref, seed=seed, out_dir=out, label=label, plant=plant_obj,
            progress=True,
        )  # fmt: skip
    m = result.metrics
    tab = Table(title=f"{vdef.name} on {label}: {result.reason}")
    for col in ("", "ACE m", "MCE m", "AVE m/s", "MVE m/s"):
        tab.add_column(col, justify="right")
    for row_name, e in (("true position", m.true), ("as the GPS saw it", m.measured)):
        tab.add_row(row_name, *(f"{v:.3f}" for v in (e.ace, e.mce, e.ave, e.mve)))
    console = _console()
    console.print(tab)
    console.print(
        f"solve time p50 {m.solve_ms_p50:.2f} ms, p99 {m.solve_ms_p99:.2f} ms, max "
        f"{m.solve_ms_max:.2f} ms (the first solve, compiling: {m.compile_ms:.0f} ms); "
        f"{m.fallback_steps} fallback and {m.safe_stop_steps} "
        f"safe-stop steps of {m.steps}; {result.out_of_bounds} commands out of bounds"
    )
    console.print(f"wrote {out}/log.parquet, metrics.json, " + ", ".join(p.name for p in figs))
    if not result.completed:
        from rich.console import Console
        from rich.markup import escape

        why = result.reason + (f": {result.detail}" if result.detail else "")
        Console(stderr=True).print(
            f"[yellow]the run did not complete[/] ({escape(why)})", soft_wrap=True
        )
        raise typer.Exit(EXIT_INCOMPLETE)


def _speed_limited(ref: Any, vdef: Any, mpc: Any | None) -> Any:
    """``ref`` with its speed capped at what the vehicle may drive: its top speed and, for a
    vehicle commanded in speed (``twist``), the MPC's speed limit (``[mpc] command_upper``'s
    first entry); a note says so. The run's time limit and speed errors then follow the
    capped reference, as the vehicle will drive it."""
    import dataclasses

    import numpy as np

    limit, why = float(vdef.top_speed), f"the {vdef.name}'s top speed"
    upper = None if mpc is None else mpc.command_upper
    if upper is not None and vdef.command_interface == "twist" and upper[0] < limit:
        limit, why = float(upper[0]), f"the MPC's command_upper for {vdef.spec.control_names[0]}"
    top = float(np.max(ref.speed))
    if top <= limit:
        return ref
    _console().print(
        f"[yellow]reference speed capped at {limit:.2f} m/s[/] ({why}; the reference reaches "
        f"{top:.2f} m/s)",
        soft_wrap=True,
    )
    return dataclasses.replace(ref, speed=np.minimum(ref.speed, limit))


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
        list[str] | None,
        typer.Option("--vehicle", help="Vehicles to run (default both of the paper's)."),
    ] = None,
    mpc_config: MpcConfigOpt = None,
    params: ParamsDirOpt = None,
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
    jobs: _jobs_option("The trainings and runs share them; results do not depend on it.") = None,
    force: Annotated[
        bool,
        typer.Option("--force", help="Replace OUT if it exists (once the new run is complete)."),
    ] = False,
) -> None:
    """The paper's experiments end to end: for each vehicle collect simulated joystick data,
    train the MLP, track all of its paper tracks with every selected controller (the iLQR ones
    with both formulations), and write OUT/results.json, OUT/table.md (Table I beside the
    paper's, the controller comparison) and OUT/report.html.

    Example:

        \b
        nnilqr paper --quick --out runs/quick

        \b
        nnilqr paper --vehicle warthog --controllers nnilqr,ilqr-real,lqr --out runs/real

        \b
        nnilqr paper --vehicle gem --params runs/tune --out runs/tuned

    --params reads `nnilqr tune`'s files: a baseline's CONTROLLER.toml, and nnilqr.toml for
    the nnilqr controller (then leave out --mpc-config, which sets every iLQR controller).

    OUT is written whole or not at all (a temporary folder beside it, renamed at the end);
    Ctrl-C stops the workers and leaves OUT as it was.
    """
    from nnilqr import experiments

    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise _fail(f"--out {out} exists and is not empty: pass --force to replace it")

    kw: dict[str, Any] = {"seed": seed}
    if minutes is not None:
        kw["minutes"] = minutes
    if epochs is not None:
        kw["epochs"] = epochs
    if vehicles:
        kw["vehicles"] = tuple(vehicles)
    if mpc_config is not None:
        kw["mpc_config"] = mpc_config
    if params is not None:
        kw["params"] = params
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
        with _interrupt_is_one_line(f"{out} left as it was"):
            results = experiments.paper(out, config, console=console, force=force)
    console.print((out / "table.md").read_text())
    t = results["timings"]
    console.print(
        f"total {t['total_s']:.0f} s with {t['jobs']:g} worker(s) (models "
        f"{t.get('models_s', 0):.0f} s, runs {t['runs_wall_s']:.0f} s, report "
        f"{t['report_s']:.0f} s); wrote "
        f"{out}/results.json, table.md, report.html"
    )


@app.command(name="faults")
def faults_cmd(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder for faults.md and faults.json.")
    ] = Path("runs/faults"),
    quick: Annotated[
        bool,
        typer.Option("--quick", help="Pure pursuit, one seed, short tracks (under 2 minutes)."),
    ] = False,
    vehicles: Annotated[
        list[str] | None,
        typer.Option("--vehicle", help="Vehicles (default gem and warthog; repeat)."),
    ] = None,
    kinds: Annotated[
        str | None,
        typer.Option("--faults", help="Comma-separated fault kinds (default all; see --list)."),
    ] = None,
    controllers: Annotated[
        str | None,
        typer.Option(
            "--controllers",
            help="Comma-separated: ilqr-nominal, pure-pursuit (default both; quick: pure-pursuit).",
        ),
    ] = None,
    policies: Annotated[
        str | None,
        typer.Option(
            "--policies",
            help="Comma-separated safe-stop policies: latched, resume (default both).",
        ),
    ] = None,
    seeds: Annotated[
        int | None, typer.Option(min=1, help="Seeds per run (default 5; quick 1).")
    ] = None,
    jobs: _jobs_option() = None,
    list_kinds: Annotated[
        bool, typer.Option("--list", help="List the fault kinds with what each models.")
    ] = False,
    force: ForceOpt = False,
) -> None:
    """Fault-injection campaign: every fault kind (GNSS dropout, latency, bias jumps, sensor
    NaN, frozen estimator, command delay, stuck actuator, payload, friction and terrain
    changes, model NaN, clock faults, ...) on each vehicle, controller and seed, in a process
    pool. Writes OUT/faults.md and OUT/faults.json: per fault completed / resumed / safe stop /
    failed runs, bad commands, max cross-track, time from fault to stop, and the invariants (0
    bad commands; complete or safe stop within 1 s of tracking becoming impossible; the plant
    within its top speed, no speed gained without throttle). Exit code 1 when an invariant
    fails.

    Example:

        \b
        nnilqr faults --quick --out runs/faults-quick

        \b
        nnilqr faults --vehicle warthog --faults gnss-dropout,odometry-nan --seeds 3
    """
    from nnilqr.faults import FAULTS

    console = _console()
    if list_kinds:
        for kind, cls in FAULTS.items():
            doc = " ".join((cls.__doc__ or "").split("\n\n")[0].split())
            console.print(f"[bold]{kind}[/] ({cls.unit}): {doc}", soft_wrap=True)
        return
    paths = [out / "faults.json", out / "faults.md"]
    there = [p.name for p in paths if p.exists()]
    if there and not force:
        raise _fail(f"--out {out} holds {', '.join(there)}: pass --force to overwrite")
    with _user_errors():
        from nnilqr import fault_campaign

        kw: dict[str, Any] = {}
        if vehicles:
            kw["vehicles"] = tuple(vehicles)
        if kinds is not None:
            kw["kinds"] = tuple(k.strip() for k in kinds.split(",") if k.strip())
        if controllers is not None:
            kw["controllers"] = tuple(c.strip() for c in controllers.split(",") if c.strip())
        if policies is not None:
            kw["policies"] = tuple(p.strip() for p in policies.split(",") if p.strip())
        if seeds is not None:
            kw["seeds"] = seeds
        if jobs is not None:
            kw["jobs"] = jobs
        make = fault_campaign.CampaignConfig.quick if quick else fault_campaign.CampaignConfig
        config = make(**kw)
        with _interrupt_is_one_line("fault campaign stopped, nothing written"):
            results = fault_campaign.run_campaign(config, console=console)
        written = fault_campaign.write(results, out, force=True)
    console.print(written["markdown"].read_text())
    console.print(f"wrote {written['markdown']}, {written['json']}")
    if not results["invariants"]["ok"]:
        raise typer.Exit(1)


def _split(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(t.strip() for t in text.split(",") if t.strip())


def _pairs(items: Sequence[str], option: str, what: str, name: str = "VEHICLE") -> dict[str, str]:
    """``["gem=a.npz"]`` -> ``{"gem": "a.npz"}``; ValueError naming the option for an item
    that is not ``NAME=WHAT`` or a name given twice."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"{option} {item!r}: expected {name}={what}")
        if key.strip() in out:
            raise ValueError(f"{option}: {key.strip()} given twice")
        out[key.strip()] = value.strip()
    return out


def _for_vehicles(pairs: dict[str, str], chosen: Sequence[str]) -> dict[str, str]:
    """``pairs`` keyed as the ``--vehicle`` options are: a key that is a chosen vehicle's name
    (``rc_car`` for ``--vehicle vehicles/rc_car.toml``) becomes that option's text."""
    from nnilqr import vehicles

    by_name: dict[str, str] = {}
    for v in chosen:
        try:
            by_name.setdefault(vehicles.get(v).name, v)
        except (KeyError, ValueError, FileNotFoundError):
            continue  # the config names the bad vehicle itself
    return {(k if k in chosen else by_name.get(k, k)): val for k, val in pairs.items()}


@app.command(name="stress")
def stress_cmd(
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Folder for stress.md, stress.json and the figures."),
    ] = Path("runs/stress"),
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="GEM, pure pursuit and LQR, two scenarios, two seeds, a short S-curve.",
        ),
    ] = False,
    vehicles: Annotated[
        list[str] | None,
        typer.Option("--vehicle", help="Vehicles (default gem and warthog; repeat)."),
    ] = None,
    scenarios: Annotated[
        str | None,
        typer.Option("--scenarios", help="Comma-separated scenario names (default all; --list)."),
    ] = None,
    controllers: Annotated[
        str | None,
        typer.Option(
            "--controllers",
            help="Comma-separated: nnilqr, pure-pursuit, stanley, lqr (default all).",
        ),
    ] = None,
    models: Annotated[
        list[str] | None,
        typer.Option(
            "--model",
            help="VEHICLE=PATH.npz, the learned model nnilqr uses on VEHICLE (repeat); a "
            "vehicle without one gets a model trained on 60 min of simulated driving.",
        ),
    ] = None,
    track: Annotated[
        list[str] | None,
        typer.Option(
            "--track",
            help="VEHICLE=TRACK, the track VEHICLE is stressed on: a track name or a "
            "reference CSV (x, y, v); VEHICLE is its name or the --vehicle text (repeat; "
            "default gem-combination, warthog-combination; a vehicle file needs one).",
        ),
    ] = None,
    seeds: Annotated[
        int | None, typer.Option(min=2, help="Seeds per run (default 5; quick 2).")
    ] = None,
    params: ParamsDirOpt = None,
    baseline_params: Annotated[
        list[str] | None,
        typer.Option(
            "--baseline-params",
            help="LABEL=DIR: every baseline with a file in DIR runs once more on it, as the "
            "row 'BASELINE (LABEL)' (repeat); the verdict takes the best baseline over all "
            "its files. E.g. speed-tuned=tuned/gem-speed.",
        ),
    ] = None,
    jobs: _jobs_option() = None,
    list_scenarios: Annotated[
        bool, typer.Option("--list", help="List the scenarios with what each changes.")
    ] = False,
    force: ForceOpt = False,
) -> None:
    """Stress suite: every controller (the iLQR MPC on the learned model, pure pursuit,
    Stanley, LQR) on each vehicle under the scenarios of nnilqr.stress.SCENARIOS (speed x1.5
    and x2, wet and icy ground, the Warthog's sand and gravel, actuator lag x2, payload +50 %,
    GNSS latency 100 ms, RTK-class and VN-300-class sensing), several seeds each, in a
    process pool. Writes OUT/stress.md and OUT/stress.json (true and GPS-measured ACE, MCE,
    MVE, completion, safe stops, solve time, with 95 % intervals over the completed seeds; a
    controller that did not complete is marked, never averaged in; the verdict of nnilqr
    against the best baseline) and a figure per scenario family, OUT/stress-<family>.png.

    Example:

        \b
        nnilqr stress --quick --out runs/stress-quick

        \b
        nnilqr stress --vehicle gem --model gem=runs/paper/gem/model.npz --seeds 5

        \b
        nnilqr stress --vehicle gem --params runs/tune   # tuned files from `nnilqr tune`

        \b
        nnilqr stress --vehicle gem --params tuned --baseline-params speed-tuned=tuned/gem-speed
    """
    from nnilqr import stress

    console = _console()
    if list_scenarios:
        for s in stress.SCENARIOS:
            console.print(f"[bold]{s.name}[/] ({s.family}): {s.what}", soft_wrap=True)
        return
    with _user_errors():
        kw: dict[str, Any] = {}
        if vehicles:
            kw["vehicles"] = tuple(vehicles)
        if (names := _split(scenarios)) is not None:
            kw["scenarios"] = names
        if (names := _split(controllers)) is not None:
            kw["controllers"] = names
        chosen = tuple(vehicles) if vehicles else stress.StressConfig.vehicles
        if models:
            pairs = _for_vehicles(_pairs(models, "--model", "PATH.npz"), chosen)
            kw["models"] = {v: Path(p) for v, p in pairs.items()}
        if track:
            pairs = _for_vehicles(_pairs(track, "--track", "TRACK"), chosen)
            kw["tracks"] = {**stress.DEFAULT_TRACKS, **pairs}
        if seeds is not None:
            kw["seeds"] = seeds
        if jobs is not None:
            kw["jobs"] = jobs
        if params is not None:
            kw["params"] = params
        if baseline_params:
            pairs = _pairs(baseline_params, "--baseline-params", "DIR", name="LABEL")
            kw["baseline_params"] = tuple((k, Path(d)) for k, d in pairs.items())
        config = (stress.StressConfig.quick if quick else stress.StressConfig)(**kw)
        families = list(dict.fromkeys(stress.scenario(s).family for s in config.scenarios))
        there = [p.name for p in stress.output_paths(out, families).values() if p.exists()]
        if there and not force:
            raise _fail(f"--out {out} holds {', '.join(there)}: pass --force to overwrite")
        with _interrupt_is_one_line("stress suite stopped, nothing written"):
            results = stress.run_suite(config, console=console, model_dir=out / "models")
        written = stress.write(results, out, force=True)
    console.print(written["markdown"].read_text())
    console.print(f"wrote {', '.join(str(p) for p in written.values())}")


@app.command(name="tune")
def tune_cmd(
    vehicle: VehicleOpt,
    controller: Annotated[
        str,
        typer.Option("--controller", "-c", help="nnilqr, pure-pursuit, stanley (GEM) or lqr."),
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder for CONTROLLER.toml and its JSON.")
    ] = Path("runs/tune"),
    trials: Annotated[
        int, typer.Option(min=1, help="The budget: Optuna trials (the defaults are the first).")
    ] = 30,
    train: Annotated[
        str | None,
        typer.Option(
            "--train", help="Comma-separated training tracks (default per vehicle, nnilqr.tune)."
        ),
    ] = None,
    evaluate: Annotated[
        str | None,
        typer.Option("--eval", help="Comma-separated evaluation tracks, disjoint from --train."),
    ] = None,
    scenarios: Annotated[
        str | None,
        typer.Option(
            "--scenarios",
            help="Comma-separated stress scenarios every track is driven under (default "
            "nominal-rtk; `nnilqr stress --list` lists them), e.g. nominal-rtk,speed-1.5x.",
        ),
    ] = None,
    model: Annotated[
        Path | None, typer.Option("--model", "-m", help="Learned model (.npz); nnilqr only.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seeds the runs and the sampler.")] = 0,
    start: Annotated[
        Path | None,
        typer.Option(
            "--start",
            help="A CONTROLLER.toml this tuner wrote (e.g. the shipped one): its parameters "
            "are the second trial, after the defaults, so a re-tune keeps them unless it "
            "finds better.",
        ),
    ] = None,
    jobs: _jobs_option(
        "Each trial's runs (tracks x scenarios) side by side; the study is the same for any number."
    ) = None,
    mpc_config: Annotated[
        Path | None,
        typer.Option(
            "--mpc-config",
            help="nnilqr: an mpc.toml whose [mpc] settings every trial uses and the tuned file "
            "keeps (e.g. yaw_gain = true); its horizon, if any, is left to the search. Without "
            "it, a --start file's [mpc] settings are kept.",
        ),
    ] = None,
    mve_weight: Annotated[
        float,
        typer.Option(
            "--mve-weight",
            help="m per m/s: the objective is mean true ACE + this x mean MVE (the shipped "
            "files: 0.1).",
        ),
    ] = 0.1,
    force: ForceOpt = False,
) -> None:
    """Tune one controller's own parameters with Optuna's TPE sampler (iLQR: cost weights and
    horizon; pure pursuit: look-ahead gains; Stanley: gains; LQR: weights) on training tracks,
    the objective mean true ACE + 0.1 x mean MVE (--mve-weight; a run that does not complete
    scores 10 m),
    and compare the defaults with the tuned set on disjoint evaluation tracks. Every track is
    driven under each of --scenarios (the stress suite's conditions). Writes
    OUT/CONTROLLER.toml (nnilqr: an mpc.toml that --mpc-config reads; a baseline: its
    parameter table that --params reads) and OUT/CONTROLLER-tune.json (every trial, the evaluation,
    the wall time). `nnilqr stress --params OUT` and `nnilqr paper --params OUT` then run
    every controller with a file in OUT on its tuned settings.

    Example:

        \b
        nnilqr tune --vehicle gem --controller stanley --trials 30 --out runs/tune

        \b
        nnilqr tune --vehicle gem --controller nnilqr --model gem.npz --trials 30

        \b
        nnilqr tune --vehicle gem --controller lqr --scenarios nominal-rtk,speed-1.5x

        \b
        nnilqr tune --vehicle gem --controller lqr --start tuned/gem/lqr.toml --force
    """
    console = _console()
    with _user_errors():
        from nnilqr import tune

        config = tune.TuneConfig(
            vehicle=vehicle, controller=controller, trials=trials,
            train_tracks=_split(train) or (), eval_tracks=_split(evaluate) or (),
            seed=seed, model=model, start=start, jobs=jobs, mve_weight=mve_weight,
            mpc_options=tune.mpc_options_from_file(vehicle, mpc_config) if mpc_config else {},
            **({"scenarios": tuple(_split(scenarios))} if scenarios else {}),
        )  # fmt: skip
        paths = [out / f"{controller}.toml", out / f"{controller}-tune.json"]
        there = [p.name for p in paths if p.exists()]
        if there and not force:
            raise _fail(f"--out {out} holds {', '.join(there)}: pass --force to overwrite")
        with _interrupt_is_one_line("tuning stopped, nothing written"):
            results = tune.tune(config, console=console)
        written = tune.write(results, out, force=True)
    ev = results["evaluation"]
    console.print(
        f"best training objective {results['best']['objective']:.3f} m in {trials} trials "
        f"({results['wall_s']:.0f} s, {results['workers']} worker(s)); evaluation objective: "
        f"defaults "
        f"{ev['default']['objective']:.3f}, tuned {ev['tuned']['objective']:.3f}"
    )
    console.print(f"wrote {written['toml']}, {written['json']}")


@config_app.command("show")
def config_show(
    vehicle: VehicleOpt,
    mpc_config: MpcConfigOpt = None,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the values as JSON (ROS 2 parameter names).")
    ] = False,
) -> None:
    """Print the controller's effective settings for a vehicle, with units: the vehicle's
    defaults, updated by --mpc-config. The same names are the ROS 2 control node's parameters.

    Example:

        \b
        nnilqr config show --vehicle gem --mpc-config mpc.toml
    """
    import json

    from rich.table import Table

    with _user_errors():
        vdef = _vehicle(vehicle)
        cfg = _controller_config(vdef, mpc_config)
    if json_out:
        typer.echo(json.dumps(cfg.ros_parameters(), indent=2))
        return
    tab = Table(title=f"controller settings for {vdef.name} ({cfg.source})")
    for col in ("setting", "value", "unit"):
        tab.add_column(col)
    for key, value, unit in cfg.rows():
        tab.add_row(key, value, unit)
    names = ", ".join(
        f"{n} [{u}]" for n, u in zip(vdef.spec.control_names, vdef.spec.control_units, strict=True)
    )
    _console().print(tab)
    _console().print(f"commands (order of control and control_rate): {names}")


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


@ros2_app.command("topics")
def ros2_topics(vehicle: VehicleOpt) -> None:
    """List the ROS 2 topics a vehicle runs on: what the control node subscribes to (the
    odometry fields and steering reports the model's states come from) and publishes (the
    commands, with units and the ROS parameter that renames each), as the sim node mirrors them
    and `nnilqr ros2 record --vehicle` records them. Needs no ROS.

    Example:

        \b
        nnilqr ros2 topics --vehicle vehicles/iac.toml
    """
    from rich.table import Table

    with _user_errors():
        from nnilqr.ros2.topics import vehicle_topics

        vdef = _vehicle(vehicle)
        topics = vehicle_topics(vdef)
    spec = vdef.spec
    units = dict(zip(spec.state_names, spec.state_units, strict=True))
    tab = Table(title=f"ROS 2 topics of the {vdef.name}")
    for col in ("direction", "topic", "message", "carries", "unit", "parameter"):
        tab.add_column(col)
    tab.add_row("in", "/odom", "nav_msgs/Odometry", "pose (x, y, yaw)", "m, rad", "odom_topic")
    for name, field_ in topics.odometry.items():
        tab.add_row("in", "/odom", "nav_msgs/Odometry", f"{name} ({field_})", units[name], "")
    for name, (param, topic) in topics.steering.items():
        unit = "rad" if name == "steer" else "rad/s"
        tab.add_row("in", topic, "std_msgs/Float64", name, unit, param)
    tab.add_row("in", "/fix", "sensor_msgs/NavSatFix", "GNSS fix (with --fix)", "deg", "fix_topic")
    if topics.twist:
        names = ", ".join(spec.control_names)
        tab.add_row(
            "out", "/cmd_vel", "geometry_msgs/Twist", f"{names} (linear.x, angular.z)",
            ", ".join(spec.control_units), "cmd_topic",
        )  # fmt: skip
    for c in topics.commands:
        tab.add_row("out", c.default, "std_msgs/Float64", c.name, c.unit, c.param)
    tab.add_row(
        "out", "/diagnostics", "diagnostic_msgs/DiagnosticArray", "status, solve time, ...",
        "", "diagnostics_topic",
    )  # fmt: skip
    _console().print(tab)


if __name__ == "__main__":  # pragma: no cover
    app()
