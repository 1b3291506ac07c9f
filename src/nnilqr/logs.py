"""Driving logs: one canonical in-memory form, readers for every layout, cleaning, pairing.

Contract
--------
* A :class:`Log` is a time axis ``t`` [T] in seconds plus named channels [T] with units, split
  into contiguous ``segment`` ids [T] (0, 0, ..., 1, 1, ...). Within a segment time strictly
  increases; across a segment break anything may happen (a time jump, time going backwards, a
  file restart or a repeated header line, a malformed line, a stale command stream).
* :func:`read_log` reads one file (or bag) in a named format (``FORMATS``; ``"auto"`` detects it
  from the header with :func:`detect_format`), cleans it and returns ``(Log, CleaningReport)``.
  Every row read is accounted for: ``rows_read == rows_kept + sum(report.removed.values())``
  (checked when the report is built).
* :func:`resample` puts a log on a uniform clock per segment: linear interpolation for states,
  zero-order hold for commands, never across a segment break.
* :func:`to_dataset` turns a uniform log into ``(x_t, u_t) -> x_{t+1}`` pairs (:class:`Dataset`)
  that never span a segment break; :func:`load_dataset` does read + clean + resample + pair for
  several files.
* Anything unusable raises :class:`LogError` (a ``ValueError``) naming the file, the channel or
  column and the counts.

Canonical channels (name: unit, meaning)
----------------------------------------
``v`` m/s measured forward speed / body linear velocity; ``w`` rad/s measured yaw rate, CCW
positive; ``v_cmd`` m/s and ``w_cmd`` rad/s commanded linear and angular velocity; ``throttle``
pedal command in [0, 1]; ``brake`` brake command in [0, 1]; ``steer`` rad road-wheel steering
angle (or its command where nothing is measured); ``steer_rate`` rad/s road-wheel steering rate
(the GEM's phi-dot state); ``steer_rate_cmd`` rad/s its command; ``x``, ``y`` m planar position
(UTM or a local frame, see ``meta``); ``heading`` rad yaw, CCW from +x, wrapped to (-pi, pi];
``lat``, ``lon`` degrees WGS84. Readers may add other channels with their own units (see
``CHANNELS`` and each format's docstring).

Cleaning, in order (``CleaningOptions`` holds the knobs)
--------------------------------------------------------
1. CSV files are read with pandas' reader (quoted fields, a UTF-8 byte-order mark). Lines that
   do not parse (wrong field count, text in a numeric column) are ``malformed`` and start a new
   segment; a repeated header line is a file restart (``repeated_headers``) and starts a new
   segment. A run of at least ``DUPLICATE_BLOCK_ROWS`` (1,000) rows that repeats an earlier run
   of the file row for row (same stamps and values) is removed (``duplicate_block_rows``) and
   starts a new segment.
2. Rows with a non-finite value in any channel or in time are removed (``nonfinite``, counted
   per channel; a row is removed once however many of its values are bad). Rows with a value
   outside its channel's plausible range (``PLAUSIBLE_BOUNDS``, ``CleaningOptions.bounds``)
   are removed (``implausible``, counted per channel) and break the segment.
3. Time going backwards by more than ``reorder_window`` starts a new segment
   (``time_faults["backwards"]``); smaller backward steps are out-of-order arrivals and are put
   back in time order (``time_faults["reordered"]`` rows moved, none removed).
4. A row equal to the previous one in every channel and in time is a ``duplicate`` and
   removed (with time synthesised from the row index, equal in every channel, for formats
   whose noisy channels make exact repeats implausible: ``warthog-rellis``, ``gem-tamu``); a row
   with the same time but other values is removed as ``time_faults["zero_dt"]`` (first kept).
5. A step longer than ``max_gap`` (default ``gap_factor`` x the file's median step) starts a new
   segment (``time_faults["gaps"]``).
6. Segments with fewer than ``min_rows`` rows are dropped (``short_segment_rows``; the
   default depends on the format).
Format readers may remove rows for reasons of their own (``dropouts``: GPS dropouts, a row of
zeros, samples with no command), always counted.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import re
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

__all__ = [
    "ANGLE_CHANNELS",
    "CHANNELS",
    "COMMAND_CHANNELS",
    "DUPLICATE_BLOCK_ROWS",
    "FORMATS",
    "PLAUSIBLE_BOUNDS",
    "CleaningOptions",
    "CleaningReport",
    "Dataset",
    "DatasetSpec",
    "Format",
    "Log",
    "LogError",
    "detect_format",
    "load_dataset",
    "read_log",
    "read_parquet",
    "reports_table",
    "resample",
    "to_dataset",
    "write_parquet",
]

# ----------------------------------------------------------------------------------------------
# Schema
# ----------------------------------------------------------------------------------------------

#: Canonical channel name -> (unit, meaning).
CHANNELS: Mapping[str, tuple[str, str]] = MappingProxyType(
    {
        "v": ("m/s", "measured forward speed / body linear velocity"),
        "w": ("rad/s", "measured yaw rate, counter-clockwise positive"),
        "v_cmd": ("m/s", "commanded linear velocity"),
        "w_cmd": ("rad/s", "commanded angular velocity, counter-clockwise positive"),
        "throttle": ("1", "throttle / accelerator pedal command in [0, 1]"),
        "brake": ("1", "brake command in [0, 1]"),
        "steer": ("rad", "road-wheel steering angle (or its command), left positive"),
        "steer_rate": ("rad/s", "road-wheel steering rate (GEM phi-dot state)"),
        "steer_rate_cmd": ("rad/s", "commanded road-wheel steering rate"),
        "x": ("m", "planar position east / x"),
        "y": ("m", "planar position north / y"),
        "heading": ("rad", "yaw angle CCW from +x, wrapped to (-pi, pi]"),
        "lat": ("deg", "WGS84 latitude"),
        "lon": ("deg", "WGS84 longitude"),
    }
)

#: Channels that are commands: zero-order hold in :func:`resample` and when merging streams.
COMMAND_CHANNELS: tuple[str, ...] = ("v_cmd", "w_cmd", "throttle", "brake", "steer_rate_cmd")
#: Channels that are angles: unwrapped before interpolation, wrapped to (-pi, pi] after.
ANGLE_CHANNELS: tuple[str, ...] = ("heading",)


class LogError(ValueError):
    """A log that cannot be used; the message names the file, the channel/column and counts."""


def _unit(name: str) -> str:
    return CHANNELS[name][0] if name in CHANNELS else "1"


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _readonly(a: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Log:
    """A cleaned driving log.

    Attributes:
        t: [T] float64 time in seconds, strictly increasing within each segment.
        channels: name -> [T] float64 values (read-only arrays).
        units: name -> unit string, one per channel.
        segment: [T] int64 contiguous segment ids 0..S-1, nondecreasing.
        source: where the data came from (a path, or a description).
        meta: JSON-serialisable provenance (format, options, dt when uniform, ...).
    """

    t: np.ndarray
    channels: Mapping[str, np.ndarray]
    units: Mapping[str, str]
    segment: np.ndarray
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = _readonly(self.t)
        if t.ndim != 1:
            raise LogError(f"{self.source}: t must be 1-D, got shape {t.shape}")
        n = t.shape[0]
        if not np.all(np.isfinite(t)):
            raise LogError(f"{self.source}: {int(np.sum(~np.isfinite(t)))} non-finite times")
        chans = {}
        for name, vals in self.channels.items():
            a = _readonly(vals)
            if a.shape != (n,):
                raise LogError(f"{self.source}: channel {name!r} has shape {a.shape}, t has {n}")
            chans[name] = a
        missing_units = sorted(set(chans) - set(self.units))
        if missing_units:
            raise LogError(f"{self.source}: no unit for channel(s) {missing_units}")
        seg = _readonly(self.segment, np.int64)
        if seg.shape != (n,):
            raise LogError(f"{self.source}: segment has shape {seg.shape}, t has {n}")
        if n:
            ds = np.diff(seg)
            if seg[0] != 0 or np.any((ds != 0) & (ds != 1)):
                raise LogError(f"{self.source}: segment ids must be contiguous 0, 1, ... in order")
            same = ds == 0
            if np.any(np.diff(t)[same] <= 0):
                k = int(np.count_nonzero(np.diff(t)[same] <= 0))
                raise LogError(f"{self.source}: time not increasing within a segment ({k} steps)")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "channels", MappingProxyType(chans))
        object.__setattr__(self, "units", MappingProxyType({k: str(self.units[k]) for k in chans}))
        object.__setattr__(self, "segment", seg)
        object.__setattr__(self, "meta", dict(self.meta))

    def __getitem__(self, name: str) -> np.ndarray:
        """Channel values [T]; ``log["t"]`` is the time axis."""
        if name == "t":
            return self.t
        try:
            return self.channels[name]
        except KeyError:
            raise KeyError(f"{self.source}: no channel {name!r}; has {list(self.names)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.channels

    def __len__(self) -> int:
        return self.n_rows

    @property
    def names(self) -> tuple[str, ...]:
        """Channel names, in order."""
        return tuple(self.channels)

    @property
    def n_rows(self) -> int:
        """Number of samples T."""
        return int(self.t.shape[0])

    @property
    def n_segments(self) -> int:
        """Number of segments S."""
        return int(self.segment[-1]) + 1 if self.n_rows else 0

    @property
    def duration(self) -> float:
        """Sum of the segments' durations, seconds."""
        return float(sum(s.t[-1] - s.t[0] for s in self.segments()))

    def segments(self) -> Iterator[Log]:
        """Yield each segment as its own :class:`Log` (segment ids reset to 0)."""
        if not self.n_rows:
            return
        bounds = np.flatnonzero(np.diff(self.segment)) + 1
        starts = np.concatenate([[0], bounds])
        stops = np.concatenate([bounds, [self.n_rows]])
        for a, b in zip(starts, stops, strict=True):
            yield self._take(np.arange(a, b))

    def _take(self, idx: np.ndarray) -> Log:
        seg = self.segment[idx]
        _, seg = np.unique(seg, return_inverse=True)
        return Log(
            t=self.t[idx],
            channels={k: v[idx] for k, v in self.channels.items()},
            units=dict(self.units),
            segment=seg,
            source=self.source,
            meta=dict(self.meta),
        )

    def select(self, names: Sequence[str]) -> Log:
        """A log with only the channels ``names`` (LogError naming any missing one)."""
        missing = [n for n in names if n not in self.channels]
        if missing:
            raise LogError(
                f"{self.source}: missing channel(s) {missing}; has {list(self.names)} "
                f"({self.n_rows} rows)"
            )
        return Log(
            t=self.t,
            channels={n: self.channels[n] for n in names},
            units={n: self.units[n] for n in names},
            segment=self.segment,
            source=self.source,
            meta=dict(self.meta),
        )

    def equals(self, other: Log) -> bool:
        """Exact equality of times, channels (order included), units, segments, source, meta."""
        return (
            isinstance(other, Log)
            and self.names == other.names
            and dict(self.units) == dict(other.units)
            and np.array_equal(self.t, other.t)
            and np.array_equal(self.segment, other.segment)
            and all(
                np.array_equal(self.channels[k], other.channels[k], equal_nan=True)
                for k in self.names
            )
            and self.source == other.source
            and self.meta == other.meta
        )

    def to_pandas(self) -> Any:
        """A ``pandas.DataFrame`` with columns t, segment and the channels."""
        import pandas as pd

        return pd.DataFrame({"t": self.t, "segment": self.segment, **self.channels})


# ----------------------------------------------------------------------------------------------
# Cleaning report and options
# ----------------------------------------------------------------------------------------------


#: Physically plausible range (low, high) per channel, in the channel's unit. A row with a value
#: outside is removed and counted (``implausible``): a sensor glitch, a wrong unit or a corrupt
#: file, never data to train on. The bounds are generous on purpose (several times what any
#: logged vehicle reaches: the IAC car 21 m/s, the Warthog 5 m/s and 4 rad/s): they catch
#: glitches, not hard driving. Pedals get 5 % slack for calibration offsets; ``steer_rate``
#: allows the GEM log's raw differencing (18 rad/s). Channels not listed (``heading``, which a
#: generic file may hold unwrapped, ``brake_pressure``, ...) are not checked. Override or
#: disable (None) per channel with ``CleaningOptions(bounds={channel: (low, high) | None})``.
PLAUSIBLE_BOUNDS: Mapping[str, tuple[float, float]] = MappingProxyType(
    {
        "v": (-100.0, 100.0),
        "v_cmd": (-100.0, 100.0),
        "vy": (-100.0, 100.0),
        "w": (-20.0, 20.0),
        "w_cmd": (-20.0, 20.0),
        "w_wheels": (-20.0, 20.0),
        "throttle": (-0.05, 1.05),
        "brake": (-0.05, 1.05),
        "steer": (-1.6, 1.6),
        "steer_wheel": (-50.0, 50.0),
        "steer_rate": (-50.0, 50.0),
        "steer_rate_cmd": (-50.0, 50.0),
        "wheel_left": (-1000.0, 1000.0),
        "wheel_right": (-1000.0, 1000.0),
        "ax": (-100.0, 100.0),
        "x": (-1e8, 1e8),
        "y": (-1e8, 1e8),
        "lat": (-90.0, 90.0),
        "lon": (-180.0, 180.0),
    }
)


@dataclass(frozen=True)
class CleaningOptions:
    """Knobs of the generic cleaning (see the module docstring for the order of the steps).

    Attributes:
        max_gap: a step longer than this (s) starts a new segment; None: ``gap_factor`` x the
            file's median positive step.
        gap_factor: multiple of the median step used when ``max_gap`` is None (3.5 lets a
            20 Hz log lose two consecutive samples and still be interpolated, not three).
        min_rows: segments with fewer rows are dropped (a pair needs 2). None: the format's
            default (10 for most, so a segment holds at least a few steps of dynamics; 2 for
            ``warthog-paired``, whose exact one-step pairs come in short runs).
        reorder_window: backward time steps up to this size (s) are out-of-order arrivals and
            are re-sorted; larger ones are segment breaks. None: the format's default (0).
        bounds: channel -> (low, high) plausible range, or None to check nothing on that
            channel; merged over :data:`PLAUSIBLE_BOUNDS`. Rows with a value outside are
            removed (``implausible``) and the segment breaks there.
    """

    max_gap: float | None = None
    gap_factor: float = 3.5
    min_rows: int | None = None
    reorder_window: float | None = None
    bounds: Mapping[str, tuple[float, float] | None] | None = None

    def __post_init__(self) -> None:
        if self.max_gap is not None and not (math.isfinite(self.max_gap) and self.max_gap > 0):
            raise ValueError(f"max_gap must be a positive finite number, got {self.max_gap}")
        if not (math.isfinite(self.gap_factor) and self.gap_factor > 1.0):
            raise ValueError(f"gap_factor must be finite and > 1, got {self.gap_factor}")
        if self.min_rows is not None and (int(self.min_rows) != self.min_rows or self.min_rows < 2):
            raise ValueError(f"min_rows must be an integer >= 2, got {self.min_rows}")
        if self.reorder_window is not None and not (
            math.isfinite(self.reorder_window) and self.reorder_window >= 0
        ):
            raise ValueError(f"reorder_window must be >= 0, got {self.reorder_window}")
        if self.bounds is not None:
            checked: dict[str, tuple[float, float] | None] = {}
            for name, b in dict(self.bounds).items():
                if b is None:
                    checked[str(name)] = None
                    continue
                try:
                    lo, hi = (float(x) for x in b)
                except (TypeError, ValueError):
                    raise ValueError(
                        f"bounds[{name!r}] must be (low, high) or None, got {b!r}"
                    ) from None
                if math.isnan(lo) or math.isnan(hi) or lo > hi:
                    raise ValueError(f"bounds[{name!r}]: need low <= high, got ({lo}, {hi})")
                checked[str(name)] = (lo, hi)
            object.__setattr__(self, "bounds", MappingProxyType(checked))

    def channel_bounds(self) -> dict[str, tuple[float, float]]:
        """The plausible range of every checked channel: :data:`PLAUSIBLE_BOUNDS` with
        ``bounds`` applied (a None entry removes the channel)."""
        out = dict(PLAUSIBLE_BOUNDS)
        for name, b in (self.bounds or {}).items():
            if b is None:
                out.pop(name, None)
            else:
                out[name] = b
        return out


_CLEANING_KEYS = tuple(f.name for f in dataclasses.fields(CleaningOptions))


@dataclass(frozen=True)
class CleaningReport:
    """What reading and cleaning one file did. All row counts are in samples.

    Attributes:
        file: the file read.
        format: the format used (the detected one when ``"auto"`` was asked).
        rows_read: data rows (samples) read, header excluded; blank lines are not rows.
        malformed_lines: lines that did not parse (each removed; one line may hold
            ``samples_per_line`` samples).
        repeated_headers: header lines repeated inside the file (file restarts).
        nonfinite: channel -> number of non-finite values found.
        nonfinite_rows: rows removed because at least one value was non-finite.
        duplicates: rows removed as exact repeats of the previous row.
        duplicate_block_rows: rows removed because they repeat, row for row, an earlier run of
            at least :data:`DUPLICATE_BLOCK_ROWS` rows of the file (same stamps and values).
        duplicate_blocks: how many such runs were removed.
        implausible: channel -> number of finite values outside its plausible range
            (:data:`PLAUSIBLE_BOUNDS`, ``CleaningOptions.bounds``).
        implausible_rows: rows removed because at least one value was implausible.
        time_faults: ``backwards`` (segment breaks), ``gaps`` (segment breaks), ``zero_dt``
            (rows removed), ``reordered`` (rows moved back into time order, none removed);
            formats may add their own informational counts (``warthog-paired``: rows whose
            ``dt`` is ``dt_negative``, ``dt_zero``, ``dt_off_step`` or a ``dt_gap``, each a
            segment break).
        dropouts: format-specific reason -> rows removed (GPS dropout, zero row, no command...).
        flags: informational counts, nothing removed (stale GPS fixes, chain breaks, ...).
        short_segments: segments dropped for having fewer than ``min_rows`` rows.
        short_segment_rows: rows in those segments.
        segments: segments kept.
        rows_kept: rows in the returned log.
        samples_per_line: samples one line holds (40 for ``drive-slip`` windows, else 1).
        time_source: where time came from (a column, stamps, a row index x a rate).
        notes: human-readable remarks (estimates used, options, companion files).
        resampled: filled by :func:`load_dataset`: dt, rows and segments after resampling.
    """

    file: str
    format: str
    rows_read: int
    malformed_lines: int = 0
    repeated_headers: int = 0
    nonfinite: Mapping[str, int] = field(default_factory=dict)
    nonfinite_rows: int = 0
    duplicates: int = 0
    time_faults: Mapping[str, int] = field(default_factory=dict)
    dropouts: Mapping[str, int] = field(default_factory=dict)
    flags: Mapping[str, int] = field(default_factory=dict)
    short_segments: int = 0
    short_segment_rows: int = 0
    segments: int = 0
    rows_kept: int = 0
    samples_per_line: int = 1
    time_source: str = ""
    notes: tuple[str, ...] = ()
    resampled: Mapping[str, float] | None = None
    duplicate_block_rows: int = 0
    duplicate_blocks: int = 0
    implausible: Mapping[str, int] = field(default_factory=dict)
    implausible_rows: int = 0

    def __post_init__(self) -> None:
        for name in ("nonfinite", "time_faults", "dropouts", "flags", "implausible"):
            object.__setattr__(
                self, name, MappingProxyType({k: int(v) for k, v in getattr(self, name).items()})
            )
        tf = {"backwards": 0, "gaps": 0, "zero_dt": 0, "reordered": 0}
        tf.update(self.time_faults)
        object.__setattr__(self, "time_faults", MappingProxyType(tf))
        total = self.rows_kept + sum(self.removed.values())
        if total != self.rows_read:
            raise AssertionError(
                f"{self.file}: cleaning lost track of rows: read {self.rows_read}, kept "
                f"{self.rows_kept} + removed {dict(self.removed)} = {total}"
            )

    @property
    def removed(self) -> dict[str, int]:
        """Rows removed, by category; they add up with ``rows_kept`` to ``rows_read``."""
        out = {
            "malformed": self.malformed_lines * self.samples_per_line,
            "repeated_headers": self.repeated_headers,
            "nonfinite": self.nonfinite_rows,
            "duplicates": self.duplicates,
            "duplicate_block": self.duplicate_block_rows,
            "implausible": self.implausible_rows,
            "zero_dt": self.time_faults.get("zero_dt", 0),
            "short_segments": self.short_segment_rows,
        }
        out.update({f"dropout:{k}": v for k, v in self.dropouts.items()})
        return out

    def _rows(self) -> list[tuple[str, str]]:
        nf = {k: v for k, v in self.nonfinite.items() if v}
        imp = {k: v for k, v in self.implausible.items() if v}
        rows = [
            ("file", Path(self.file).name),
            ("format", self.format),
            ("time", self.time_source),
            ("rows read", str(self.rows_read)),
            ("malformed lines", str(self.malformed_lines)),
            ("repeated headers", str(self.repeated_headers)),
            ("non-finite rows", f"{self.nonfinite_rows} {nf if nf else ''}".strip()),
            ("duplicates", str(self.duplicates)),
            (
                "duplicate blocks",
                f"{self.duplicate_blocks} ({self.duplicate_block_rows} rows)",
            ),
            ("implausible rows", f"{self.implausible_rows} {imp if imp else ''}".strip()),
            ("time faults", ", ".join(f"{k} {v}" for k, v in self.time_faults.items())),
            ("dropouts", ", ".join(f"{k} {v}" for k, v in self.dropouts.items()) or "0"),
            ("short segments", f"{self.short_segments} ({self.short_segment_rows} rows)"),
            ("segments", str(self.segments)),
            ("rows kept", str(self.rows_kept)),
        ]
        if self.flags:
            rows.append(("flags", ", ".join(f"{k} {v}" for k, v in self.flags.items())))
        if self.resampled:
            rows.append(("resampled", ", ".join(f"{k} {v:g}" for k, v in self.resampled.items())))
        rows.extend(("note", n) for n in self.notes)
        return rows

    def __str__(self) -> str:
        return "\n".join(f"{k:>16}: {v}" for k, v in self._rows())

    def rich_table(self) -> Any:
        """This report as a ``rich.table.Table``."""
        from rich.table import Table

        table = Table(title=f"cleaning {Path(self.file).name}", show_header=False)
        table.add_column("what", style="bold")
        table.add_column("count")
        for k, v in self._rows():
            table.add_row(k, v)
        return table

    def __rich__(self) -> Any:
        return self.rich_table()


def reports_table(reports: Sequence[CleaningReport]) -> Any:
    """Several reports side by side as one ``rich.table.Table`` (one row per file)."""
    from rich.table import Table

    table = Table(title="cleaning reports")
    for col in ("file", "format", "read", "kept", "segments", "removed", "time faults"):
        table.add_column(col)
    for r in reports:
        removed = ", ".join(f"{k} {v}" for k, v in r.removed.items() if v) or "-"
        tf = ", ".join(f"{k} {v}" for k, v in r.time_faults.items() if v) or "-"
        table.add_row(
            Path(r.file).name, r.format, str(r.rows_read), str(r.rows_kept), str(r.segments),
            removed, tf,
        )  # fmt: skip
    return table


# ----------------------------------------------------------------------------------------------
# Raw (reader output) and the generic cleaning
# ----------------------------------------------------------------------------------------------


@dataclass
class _Raw:
    """What a reader hands to the cleaning: rows left after the reader's own removals."""

    t: np.ndarray
    channels: dict[str, np.ndarray]
    units: dict[str, str]
    brk: np.ndarray  # [N] bool: a new segment starts at this row
    rows_read: int
    time_source: str
    synthetic_time: bool = False
    # with synthetic time, a row equal to the previous in every channel is a re-emitted
    # duplicate (only for formats whose noisy channels make exact repeats implausible)
    repeats_are_duplicates: bool = False
    malformed: int = 0
    repeated_headers: int = 0
    duplicates: int = 0
    duplicate_block_rows: int = 0
    duplicate_blocks: int = 0
    nonfinite: Counter = field(default_factory=Counter)
    nonfinite_rows: int = 0
    dropouts: Counter = field(default_factory=Counter)
    flags: Counter = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    samples_per_line: int = 1
    reorder_window: float = 0.0
    min_rows: int = 10  # the format's default for CleaningOptions.min_rows
    time_faults: Counter = field(default_factory=Counter)  # format-specific, merged by _clean

    def remove(
        self, drop: np.ndarray, reason: str = "", kind: str = "dropout", hole: bool | None = None
    ) -> None:
        """Remove rows ``drop`` [N] bool and count them under ``kind`` (dropout: ``reason``;
        or ``duplicate``, ``duplicate_block``, ``nonfinite``).

        A segment break on a removed row moves to the next kept row; with ``hole`` (default for
        dropouts) every removed row breaks the segment after it, so no pair spans it.
        """
        n = int(np.count_nonzero(drop))
        if not n:
            return
        if kind == "dropout":
            self.dropouts[reason] += n
        elif kind == "duplicate":
            self.duplicates += n
        elif kind == "duplicate_block":
            self.duplicate_block_rows += n
        elif kind == "nonfinite":
            self.nonfinite_rows += n
        else:
            raise ValueError(f"unknown removal kind {kind!r}")
        hole = kind == "dropout" if hole is None else hole
        keep = ~drop
        self.brk = _carry_breaks(self.brk, keep, drop if hole else None)[keep]
        self.t = self.t[keep]
        self.channels = {k: v[keep] for k, v in self.channels.items()}
        if len(self.brk):
            self.brk[0] = True


def _carry_breaks(brk: np.ndarray, keep: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
    """Full-length break flags where the break of each removed row (and, with ``extra`` [N]
    bool, each flagged removed row) moves to the next kept row."""
    out = brk & keep
    src = np.flatnonzero(~keep & (brk if extra is None else (brk | extra)))
    kept = np.flatnonzero(keep)
    j = np.searchsorted(kept, src)
    out[kept[j[j < len(kept)]]] = True
    return out


def _clean(raw: _Raw, path: str, fmt: str, opts: CleaningOptions) -> tuple[Log, CleaningReport]:
    names = list(raw.channels)
    n = len(raw.t)
    t = np.asarray(raw.t, dtype=float)
    V = (
        np.column_stack([np.asarray(raw.channels[c], dtype=float) for c in names])
        if names
        else np.empty((n, 0))
    )
    brk = np.asarray(raw.brk, dtype=bool).copy()
    if n:
        brk[0] = True
    nonfinite = Counter(raw.nonfinite)
    # 2. non-finite rows
    fin = np.isfinite(V)
    fin_t = np.isfinite(t)
    for j, c in enumerate(names):
        k = int(np.count_nonzero(~fin[:, j]))
        if k:
            nonfinite[c] += k
    if np.any(~fin_t):
        nonfinite["t"] += int(np.count_nonzero(~fin_t))
    keep = fin_t & fin.all(axis=1)
    nonfinite_rows = raw.nonfinite_rows + int(np.count_nonzero(~keep))
    # 2b. physically implausible values: removed, and no pair may span the hole they leave
    implausible: Counter = Counter()
    outside = np.zeros(n, bool)
    limits = opts.channel_bounds()
    for j, c in enumerate(names):
        if c not in limits:
            continue
        lo, hi = limits[c]
        out = fin[:, j] & ((V[:, j] < lo) | (V[:, j] > hi))
        k = int(np.count_nonzero(out))
        if k:
            implausible[c] += k
            outside |= out
            if k >= 0.01 * n:
                raw.notes.append(
                    f"{c}: {k} of {n} values outside the plausible range [{lo:g}, {hi:g}] "
                    f"{raw.units.get(c, _unit(c))}: a wrong unit or scale? (bounds= to change)"
                )
    outside &= keep
    implausible_rows = int(np.count_nonzero(outside))
    keep &= ~outside
    brk = _carry_breaks(brk, keep, outside)[keep]
    t, V = t[keep], V[keep]
    if len(t):
        brk[0] = True
    window = raw.reorder_window if opts.reorder_window is None else opts.reorder_window
    tf = Counter({"backwards": 0, "gaps": 0, "zero_dt": 0, "reordered": 0})
    tf.update(raw.time_faults)
    min_rows = raw.min_rows if opts.min_rows is None else opts.min_rows
    duplicates = raw.duplicates
    # median step over the raw chunks, for the gap threshold
    starts = np.flatnonzero(brk)
    stops = np.append(starts[1:], len(t)) if starts.size else starts
    steps = np.concatenate([np.diff(t[a:b]) for a, b in zip(starts, stops, strict=True)] or [[]])
    pos = steps[steps > 0]
    max_gap = opts.max_gap
    if max_gap is None:
        max_gap = opts.gap_factor * float(np.median(pos)) if pos.size else math.inf
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    for a, b in zip(starts, stops, strict=True):
        tc, Vc = t[a:b], V[a:b]
        d = np.diff(tc)
        cut = d < -window if window > 0 else d < 0
        tf["backwards"] += int(np.count_nonzero(cut))
        bounds = np.concatenate([[0], np.flatnonzero(cut) + 1, [len(tc)]])
        for a2, b2 in itertools.pairwise(bounds):
            ts, Vs = tc[a2:b2], Vc[a2:b2]
            if window > 0 and np.any(np.diff(ts) < 0):
                order = np.argsort(ts, kind="stable")
                tf["reordered"] += int(np.count_nonzero(order != np.arange(len(ts))))
                ts, Vs = ts[order], Vs[order]
            if len(ts) > 1:
                same_v = np.all(Vs[1:] == Vs[:-1], axis=1)
                same_t = np.diff(ts) == 0
                dup = same_v & (same_t | (raw.synthetic_time and raw.repeats_are_duplicates))
                zero = same_t & ~dup
                duplicates += int(np.count_nonzero(dup))
                tf["zero_dt"] += int(np.count_nonzero(zero))
                k = np.concatenate([[True], ~(dup | zero)])
                ts, Vs = ts[k], Vs[k]
            gap = np.diff(ts) > max_gap
            tf["gaps"] += int(np.count_nonzero(gap))
            gb = np.concatenate([[0], np.flatnonzero(gap) + 1, [len(ts)]])
            for a3, b3 in itertools.pairwise(gb):
                if b3 > a3:
                    pieces.append((ts[a3:b3], Vs[a3:b3]))
    short = [p for p in pieces if len(p[0]) < min_rows]
    kept = [p for p in pieces if len(p[0]) >= min_rows]
    rows_kept = sum(len(p[0]) for p in kept)
    if raw.duplicate_blocks:
        raw.notes.append(
            f"{raw.duplicate_blocks} duplicated block(s) of >= {DUPLICATE_BLOCK_ROWS} rows "
            f"repeating earlier rows of the file: {raw.duplicate_block_rows} rows removed"
        )
    report = CleaningReport(
        file=path,
        format=fmt,
        rows_read=raw.rows_read,
        malformed_lines=raw.malformed,
        repeated_headers=raw.repeated_headers,
        nonfinite=dict(nonfinite),
        nonfinite_rows=nonfinite_rows,
        duplicates=duplicates,
        duplicate_block_rows=raw.duplicate_block_rows,
        duplicate_blocks=raw.duplicate_blocks,
        implausible=dict(implausible),
        implausible_rows=implausible_rows,
        time_faults=dict(tf),
        dropouts=dict(raw.dropouts),
        flags=dict(raw.flags),
        short_segments=len(short),
        short_segment_rows=sum(len(p[0]) for p in short),
        segments=len(kept),
        rows_kept=rows_kept,
        samples_per_line=raw.samples_per_line,
        time_source=raw.time_source,
        notes=tuple(raw.notes),
    )
    if not kept:
        raise LogError(
            f"{path}: nothing left after cleaning ({fmt}): read {raw.rows_read} rows, removed "
            f"{ {k: v for k, v in report.removed.items() if v} }, time faults "
            f"{dict(report.time_faults)}; channels {names}"
        )
    tt = np.concatenate([p[0] for p in kept])
    VV = np.concatenate([p[1] for p in kept])
    seg = np.concatenate([np.full(len(p[0]), i, dtype=np.int64) for i, p in enumerate(kept)])
    meta = {"format": fmt, "time_source": raw.time_source, **raw.meta}
    log = Log(
        t=tt,
        channels={c: VV[:, j] for j, c in enumerate(names)},
        units={c: raw.units.get(c, _unit(c)) for c in names},
        segment=seg,
        source=path,
        meta=meta,
    )
    return log, report


# ----------------------------------------------------------------------------------------------
# CSV line parser
# ----------------------------------------------------------------------------------------------


@dataclass
class _Table:
    header: list[str]
    cols: dict[str, np.ndarray]
    brk: np.ndarray  # [N] bool
    line_index: np.ndarray  # [N] index of the row among data lines (malformed lines included)
    rows_read: int
    malformed: int
    repeated_headers: int
    duplicate_block_rows: int = 0
    duplicate_blocks: int = 0


#: A run of at least this many consecutive rows that repeats, row for row, an earlier run of the
#: same file (same time stamps and values) is a duplicated block: removed and counted.
DUPLICATE_BLOCK_ROWS = 1000

_PANDAS_CSV = {
    "header": None,
    "dtype": str,
    "keep_default_na": False,
    "skip_blank_lines": True,
    "encoding": "utf-8-sig",
    "encoding_errors": "replace",
    "index_col": False,
    "engine": "python",  # pads short lines with NaN (the C engine pads with ""), quotes handled
}


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def _csv_cells(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Every non-blank line of CSV bytes as string fields, by pandas' reader (quoted fields,
    a UTF-8 byte-order mark). Returns cells [L, W] (object; NaN past a line's last field) and
    the number of fields of each line [L]."""
    import pandas as pd

    width = max((ln.count(b",") for ln in data.splitlines()), default=0) + 1
    try:
        df = pd.read_csv(io.BytesIO(data), names=list(range(width)), **_PANDAS_CSV)
    except pd.errors.EmptyDataError:
        return np.empty((0, width), dtype=object), np.zeros(0, dtype=np.int64)
    except (pd.errors.ParserError, ValueError, csv.Error) as err:
        raise LogError(f"{path}: not a readable CSV file ({_one_line(err)})") from None
    cells = df.to_numpy(dtype=object)
    present = ~df.isna().to_numpy()
    last = width - np.argmax(present[:, ::-1], axis=1)
    return cells, np.where(present.any(axis=1), last, 0).astype(np.int64)


def _header_fields(fields: Sequence[Any]) -> list[str]:
    names = [str(c).strip() for c in fields]
    if names:
        names[0] = names[0].lstrip("#").strip()
    return names


def _csv_header(path: Path) -> tuple[list[str], bool]:
    """Column names from the first non-blank line of a CSV (quotes and a UTF-8 byte-order mark
    handled; a leading ``#`` dropped) and whether that line starts with ``#``."""
    try:
        with open(path, "rb") as fh:
            line = next((ln for ln in fh if ln.strip() and ln.strip() != b"\xef\xbb\xbf"), b"")
    except OSError as err:
        raise LogError(f"{path}: cannot read ({_one_line(err)})") from None
    if not line:
        raise LogError(f"{path}: empty file (no header line)")
    cells, nfields = _csv_cells(path, line)
    if not len(cells):
        raise LogError(f"{path}: empty file (no header line)")
    first = cells[0, : int(nfields[0])]
    return _header_fields(first), str(first[0]).lstrip().startswith("#")


def _floats(col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """String cells [N] -> float64 values [N] (an empty cell is NaN) and a [N] bool mask of
    cells that are not numbers."""
    out = np.full(len(col), math.nan)
    bad = np.zeros(len(col), bool)
    for i, c in enumerate(col):
        s = str(c).strip()
        if s:
            try:
                out[i] = float(s)
            except ValueError:
                bad[i] = True
    return out, bad


def _duplicate_blocks(values: np.ndarray, min_rows: int) -> tuple[np.ndarray, int]:
    """Rows [N] bool in runs of >= ``min_rows`` consecutive rows of ``values`` [N, k] that repeat,
    row for row, an earlier run (the k-th row of the run equals the k-th row of the earlier one,
    all distinct), and the number of such runs. Values compare bit for bit (NaN-aware)."""
    n = len(values)
    if n < 2 * min_rows:
        return np.zeros(n, bool), 0
    rows = np.ascontiguousarray(values, dtype=np.float64)
    keys = rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    src = first[inverse.ravel()]  # index of the first row with the same values
    repeat = src < np.arange(n)
    cont = np.zeros(n, bool)
    cont[1:] = repeat[1:] & repeat[:-1] & (src[1:] == src[:-1] + 1)
    start = repeat & ~cont
    run = np.cumsum(start)
    lengths = np.bincount(run[repeat], minlength=run.max() + 1) if repeat.any() else np.zeros(1)
    long = lengths >= min_rows
    long[0] = False
    mask = repeat & long[run]
    return mask, int(np.count_nonzero(long))


def _read_table(path: Path, usecols: Sequence[str], optional: Sequence[str] = ()) -> _Table:
    """Parse a CSV (pandas' reader: quoted fields and a UTF-8 byte-order mark are handled),
    keeping ``usecols`` (+ present ``optional``) as float64.

    A line with another number of fields than the header, or text in a kept column, is
    malformed; a line equal to the header is a repeated header; both start a new chunk
    (``brk``). Runs of ``DUPLICATE_BLOCK_ROWS`` rows repeating an earlier run are removed
    (counted, and the next row starts a chunk).
    """
    try:
        data = path.read_bytes()
    except OSError as err:
        raise LogError(f"{path}: cannot read ({_one_line(err)})") from None
    cells, nfields = _csv_cells(path, data)
    if not len(cells):
        raise LogError(f"{path}: empty file (no header line)")
    nf = int(nfields[0])
    header = _header_fields(cells[0, :nf])
    missing = [c for c in usecols if c not in header]
    if missing:
        raise LogError(f"{path}: missing column(s) {missing}; header has {header}")
    twice = sorted({c for c in usecols if header.count(c) > 1})
    if twice:
        raise LogError(f"{path}: column(s) {twice} appear more than once in the header: which "
                       f"one is meant? (header {header})")  # fmt: skip
    want = list(usecols) + [c for c in optional if c in header and c not in usecols]
    idx = [header.index(c) for c in want]
    body, nb = cells[1:], nfields[1:]
    n = len(body)
    first = [str(c).strip().lstrip("#").strip() for c in body[:, 0]] if n else []
    hdr = np.zeros(n, bool)
    for i in np.flatnonzero((nb == nf) & (np.array(first, dtype=object) == header[0])):
        hdr[i] = all(str(c).strip() == h for c, h in zip(body[i, 1:nf], header[1:], strict=True))
    wrong_count = (nb != nf) & ~hdr
    malformed = wrong_count.copy()
    ok = ~hdr & ~malformed
    vals = np.full((n, len(want)), math.nan)
    text: dict[str, int] = {}
    for j, col in enumerate(idx):
        v, bad = _floats(body[ok, col])
        vals[ok, j] = v
        malformed[np.flatnonzero(ok)[bad]] = True
        if bad.any():
            text[want[j]] = int(np.count_nonzero(bad))
    ok = ~hdr & ~malformed
    if not ok.any():
        raise LogError(
            f"{path}: no usable data rows: {n} row(s) after the header, "
            f"{int(np.count_nonzero(wrong_count))} with a field count other than the header's "
            f"{nf}, {int(np.count_nonzero(malformed & ~wrong_count))} with text in a numeric "
            f"column{f' {text}' if text else ''}, {int(np.count_nonzero(hdr))} repeated "
            f"header(s); columns used {want}"
        )
    brk = np.concatenate([[True], ~ok[:-1]]) if n else np.zeros(0, bool)
    line_index = np.cumsum(~hdr) - 1
    dup, blocks = _duplicate_blocks(vals[ok], DUPLICATE_BLOCK_ROWS)
    keep = np.zeros(n, bool)
    keep[np.flatnonzero(ok)[~dup]] = True
    hole = np.zeros(n, bool)
    hole[np.flatnonzero(ok)[dup]] = True
    brk = _carry_breaks(brk | ~ok, keep, hole)
    return _Table(
        header=header,
        cols={c: vals[keep, j] for j, c in enumerate(want)},
        brk=brk[keep],
        line_index=line_index[keep].astype(np.int64),
        rows_read=n,
        malformed=int(np.count_nonzero(malformed)),
        repeated_headers=int(np.count_nonzero(hdr)),
        duplicate_block_rows=int(np.count_nonzero(dup)),
        duplicate_blocks=blocks,
    )


def _raw_from_table(tab: _Table, t: np.ndarray, channels: dict[str, np.ndarray], **kw: Any) -> _Raw:
    units = kw.pop("units", {})
    return _Raw(
        t=np.asarray(t, dtype=float),
        channels={k: np.asarray(v, dtype=float) for k, v in channels.items()},
        units={k: units.get(k, _unit(k)) for k in channels},
        brk=tab.brk.copy(),
        rows_read=tab.rows_read,
        malformed=tab.malformed,
        repeated_headers=tab.repeated_headers,
        duplicate_block_rows=tab.duplicate_block_rows,
        duplicate_blocks=tab.duplicate_blocks,
        **kw,
    )


# ----------------------------------------------------------------------------------------------
# Format readers
# ----------------------------------------------------------------------------------------------

_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def _check_options(fmt: str, options: Mapping[str, Any], allowed: Sequence[str]) -> None:
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise LogError(f"format {fmt!r}: unknown option(s) {bad}; allowed {sorted(allowed)}")


def _positive(fmt: str, name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise LogError(f"format {fmt!r}: option {name}={value!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise LogError(f"format {fmt!r}: option {name}={value!r} must be positive and finite")
    return v


def _mapped_columns(
    path: Path, fmt: str, mapping: Mapping[str, str] | None, options: Mapping[str, Any]
) -> tuple[dict[str, str], dict[str, float], str | None, float, float | None, dict[str, str]]:
    """Validate a generic mapping: canonical name -> column, plus time options."""
    if not mapping:
        raise LogError(
            f"{path}: format {fmt!r} needs mapping={{channel: column}} (e.g. {{'v': 'speed'}})"
        )
    by_col: dict[str, list[str]] = {}
    for ch, col in mapping.items():
        by_col.setdefault(col, []).append(ch)
    shared = {col: chs for col, chs in by_col.items() if len(chs) > 1}
    if shared:
        col, chs = next(iter(shared.items()))
        raise LogError(
            f"{path}: channels {chs} are all mapped to column {col!r}; each channel needs its "
            f"own column"
        )
    _check_options(fmt, options, ("time", "time_unit", "row_dt", "scale", "units"))
    time_col = options.get("time")
    row_dt = options.get("row_dt")
    if (time_col is None) == (row_dt is None):
        raise LogError(f"{path}: format {fmt!r} needs exactly one of time=COLUMN or row_dt=SECONDS")
    unit = options.get("time_unit", "s")
    if unit not in _TIME_UNITS:
        raise LogError(f"{path}: time_unit={unit!r} not one of {sorted(_TIME_UNITS)}")
    scale = {k: float(v) for k, v in (options.get("scale") or {}).items()}
    units = dict(options.get("units") or {})
    unknown = [k for k in mapping if k not in CHANNELS and k not in units]
    if unknown:
        raise LogError(
            f"{path}: channel(s) {unknown} are not canonical ({sorted(CHANNELS)}); give their "
            f"units with units={{name: unit}}"
        )
    rdt = _positive(fmt, "row_dt", row_dt) if row_dt is not None else None
    return dict(mapping), scale, time_col, _TIME_UNITS[unit], rdt, units


def _generic_raw(
    cols: Mapping[str, np.ndarray], tab: _Table, mapping: dict[str, str], scale: dict[str, float],
    time_col: str | None, tscale: float, row_dt: float | None, units: dict[str, str],
) -> _Raw:  # fmt: skip
    chans = {k: cols[c] * scale.get(k, 1.0) for k, c in mapping.items()}
    if time_col is not None:
        t = cols[time_col] * tscale
        src, synth = f"column {time_col!r}", False
    else:
        t = tab.line_index * row_dt
        src, synth = f"row index x {row_dt} s", True
    return _raw_from_table(
        tab, t, chans, time_source=src, synthetic_time=synth,
        units={k: units.get(k, _unit(k)) for k in chans},
    )  # fmt: skip


def _read_csv(path: Path, mapping: Mapping[str, str] | None, options: dict) -> _Raw:
    """Generic CSV: ``mapping`` canonical -> column; ``time=COL`` (+ ``time_unit``) or
    ``row_dt``; ``scale={channel: factor}``; ``units={channel: unit}`` for extra channels."""
    m, scale, tcol, tscale, rdt, units = _mapped_columns(path, "csv", mapping, options)
    use = list(dict.fromkeys(list(m.values()) + ([tcol] if tcol else [])))
    tab = _read_table(path, use)
    return _generic_raw(tab.cols, tab, m, scale, tcol, tscale, rdt, units)


def _read_parquet_generic(path: Path, mapping: Mapping[str, str] | None, options: dict) -> _Raw:
    """Generic Parquet with the same mapping and time options as ``csv``."""
    import pyarrow.parquet as pq

    m, scale, tcol, tscale, rdt, units = _mapped_columns(path, "parquet", mapping, options)
    use = list(dict.fromkeys(list(m.values()) + ([tcol] if tcol else [])))
    try:
        table = pq.read_table(path)
    except Exception as err:
        raise LogError(f"{path}: not a readable Parquet file ({_one_line(err)})") from None
    missing = [c for c in use if c not in table.column_names]
    if missing:
        raise LogError(f"{path}: missing column(s) {missing}; has {table.column_names}")
    cols = {}
    for c in use:
        try:
            cols[c] = np.asarray(table.column(c).to_numpy(zero_copy_only=False), dtype=float)
        except (TypeError, ValueError):
            raise LogError(
                f"{path}: column {c!r} is not numeric ({table.column(c).type}, "
                f"{table.num_rows} rows)"
            ) from None
    n = table.num_rows
    dup, blocks = _duplicate_blocks(
        np.column_stack([cols[c] for c in use]).reshape(n, len(use)), DUPLICATE_BLOCK_ROWS
    )
    keep = ~dup
    brk = _carry_breaks(np.zeros(n, bool), keep, dup)[keep]
    cols = {c: v[keep] for c, v in cols.items()}
    tab = _Table(
        header=table.column_names, cols=cols, brk=brk, line_index=np.flatnonzero(keep),
        rows_read=n, malformed=0, repeated_headers=0,
        duplicate_block_rows=int(np.count_nonzero(dup)), duplicate_blocks=blocks,
    )  # fmt: skip
    return _generic_raw(cols, tab, m, scale, tcol, tscale, rdt, units)


def _read_warthog_paired(path: Path, mapping: Any, options: dict) -> _Raw:
    """TAMU Warthog paired samples ``v_c, w_c, v, w, v_out, w_out, dt``: one transition a row.

    The file was written by a ROS ``ApproximateTimeSynchronizer`` callback (cmd_vel, odometry)
    in akhil22/data_processing: row k holds the odometry sample (v, w) of callback k with the
    command matched to it (v_c, w_c), the sample of callback k+1 (v_out, w_out), and ``dt``, the
    difference of the two odometry header stamps. So (v_out, w_out) of row k is (v, w) of row
    k+1 (exactly, on the real file), and a row whose dt is one nominal ``step`` is an exact
    one-step pair (x_t, u_t) -> x_{t+step}. The reader keeps the rows in file order and uses
    only those pairs; it never re-sorts or interpolates. Every other row ends its segment:

    * ``dt < 0`` (``time_faults["dt_negative"]``): the synchronizer emitted an older odometry
      sample after a newer one. On the real file this is not stamp jitter: in 98 % of such rows
      on a clear speed trend, v_out - v goes against the trend (the pair runs backwards in
      time), and sorting by stamp makes the speed smooth again in 93 %;
    * ``dt == 0`` (``dt_zero``), ``0 < dt < step (1 - step_tol)`` (``dt_off_step``);
    * ``dt > step (1 + step_tol)`` (``dt_gap``): odometry samples were skipped (0.1, 0.15 s...);
    * (v_out, w_out) not within ``chain_tol`` of the next row's (v, w) (``flags["chain_breaks"]``);
    * the last row before the end of the file, a repeated header, a malformed line or a removed
      row (``flags["no_next_row"]``): its v_out is not the v of any row.

    A row is kept when it starts a usable pair or ends one (the final state of a segment);
    rows that do neither are removed (``dropouts["outside_step_pairs"]``). Exact repeats of the
    previous row are ``duplicates``; rows with a non-finite value are removed and break the
    segment (``nonfinite`` per column). Time: the odometry stamp of a segment's first row
    (cumulative ``dt`` since the chunk's start, restarting at 0 after a header), then exactly
    ``step`` per row, so :func:`resample` at ``step`` returns the file's own samples.

    Options: ``step`` (s, default 0.05: the 20 Hz odometry), ``step_tol`` (fraction of step,
    default 0.25), ``chain_tol`` (absolute, m/s and rad/s, default 1e-9). The format's default
    ``min_rows`` is 2: usable pairs come in short runs between timing faults (median 3 pairs on
    the real file) and every pair is a valid sample.
    """
    fmt = "warthog-paired"
    _check_options(fmt, options, ("step", "step_tol", "chain_tol"))
    step = _positive(fmt, "step", options.get("step", 0.05))
    step_tol = _positive(fmt, "step_tol", options.get("step_tol", 0.25))
    if step_tol >= 0.5:
        raise LogError(f"{path}: format {fmt!r}: option step_tol={step_tol} must be < 0.5")
    try:
        chain_tol = float(options.get("chain_tol", 1e-9))
    except (TypeError, ValueError):
        chain_tol = math.nan
    if not (math.isfinite(chain_tol) and chain_tol >= 0):
        raise LogError(
            f"{path}: format {fmt!r}: option chain_tol={options.get('chain_tol')!r} must be a "
            "finite number >= 0"
        )
    cols = ["v_c", "w_c", "v", "w", "v_out", "w_out", "dt"]
    tab = _read_table(path, cols)
    c = tab.cols
    raw = _raw_from_table(
        tab, np.zeros(len(tab.brk)),
        {"v": c["v"], "w": c["w"], "v_cmd": c["v_c"], "w_cmd": c["w_c"],
         "_vo": c["v_out"], "_wo": c["w_out"], "_dt": c["dt"]},
        time_source=f"odometry stamp (cumulative 'dt') of each segment's first row, then {step} s",
        min_rows=2,
    )  # fmt: skip
    raw.remove(_consecutive_same(raw.channels), kind="duplicate")
    # a removed row (non-finite value) leaves a hole: no pair may span it
    bad = np.zeros(len(raw.t), bool)
    for name, col in zip(raw.channels, cols[2:4] + cols[:2] + cols[4:], strict=True):
        nf = ~np.isfinite(raw.channels[name])
        if np.any(nf):
            raw.nonfinite[col] += int(np.count_nonzero(nf))
            bad |= nf
    raw.remove(bad, kind="nonfinite", hole=True)
    ch, brk, n = raw.channels, raw.brk, len(raw.t)
    if not n:
        raise LogError(
            f"{path}: no usable rows: {raw.rows_read} read, {raw.nonfinite_rows} with a "
            f"non-finite value {dict(raw.nonfinite)}, {raw.duplicates} duplicates, "
            f"{raw.malformed} malformed, {raw.duplicate_block_rows} in duplicated blocks"
        )
    d = ch["_dt"]
    lo, hi = step * (1.0 - step_tol), step * (1.0 + step_tol)
    is_step = (d >= lo) & (d <= hi)
    faults = {
        "dt_negative": d < 0,
        "dt_zero": d == 0,
        "dt_off_step": (d > 0) & (d < lo),
        "dt_gap": d > hi,
    }
    for k, m in faults.items():
        raw.time_faults[k] += int(np.count_nonzero(m))
    has_next = np.zeros(n, bool)
    has_next[:-1] = ~brk[1:]
    chain = np.zeros(n, bool)
    chain[:-1] = (np.abs(ch["_vo"][:-1] - ch["v"][1:]) <= chain_tol) & (
        np.abs(ch["_wo"][:-1] - ch["w"][1:]) <= chain_tol
    )
    raw.flags["chain_breaks"] += int(np.count_nonzero(has_next & ~chain))
    raw.flags["no_next_row"] += int(np.count_nonzero(~has_next))
    pair = is_step & has_next & chain  # row k -> row k+1 is an exact one-step pair
    pos = d[np.isfinite(d) & (d > 0)]
    med = float(np.median(pos)) if pos.size else math.nan
    if n and not pair.any() and pos.size and not (lo <= med <= hi):
        raise LogError(
            f"{path}: no row of {n} has a dt within {step_tol:g} x step={step} s (median dt "
            f"{med:.4g} s): pass the logger's step, e.g. step={med:.4g}"
        )
    ends = np.zeros(n, bool)
    ends[1:] = pair[:-1]
    kept = pair | ends
    # stamps (cumulative dt per chunk) for the segment starts, then exactly one step per row
    stamp = np.zeros(n)
    starts = np.flatnonzero(brk)
    for a, b in zip(starts, np.append(starts[1:], n), strict=True):
        stamp[a:b] = np.concatenate([[0.0], np.cumsum(d[a : b - 1])])
    new_seg = kept & ~ends  # a kept row that no pair leads into starts a segment
    seg_id = np.cumsum(new_seg) - 1
    first = np.flatnonzero(new_seg)
    idx = np.arange(n)
    t = np.zeros(n)
    t[kept] = stamp[first[seg_id[kept]]] + step * (idx[kept] - first[seg_id[kept]])
    raw.t = t
    raw.brk = new_seg.copy()
    raw.channels = {k: v for k, v in ch.items() if not k.startswith("_")}
    raw.units = {k: _unit(k) for k in raw.channels}
    raw.remove(~kept, "outside_step_pairs", kind="dropout", hole=False)
    raw.notes.append(
        f"rows kept in file order; pairs only where {lo:g} <= dt <= {hi:g} s and (v_out, w_out) "
        "is the next row's (v, w): no re-sorting, no interpolation"
    )
    return raw


def _consecutive_same(channels: Mapping[str, np.ndarray]) -> np.ndarray:
    """[N] bool: row equal (NaN-aware) to the previous row in every given column."""
    cols = list(channels.values())
    n = len(cols[0]) if cols else 0
    same = np.zeros(n, bool)
    if n > 1:
        eq = np.ones(n - 1, bool)
        for a in cols:
            eq &= (a[1:] == a[:-1]) | (np.isnan(a[1:]) & np.isnan(a[:-1]))
        same[1:] = eq
    return same


def _clock_periods(t: np.ndarray, reset: float) -> np.ndarray:
    """Period id [N] of each sample of a stream in file order: a step back in time of more than
    ``reset`` seconds (a clock reset, a restarted recording) starts the next period. Samples
    with a non-finite stamp take the period of the sample before them."""
    fin = np.flatnonzero(np.isfinite(t))
    start = np.zeros(len(t), np.int64)
    if len(fin) > 1:
        start[fin[1:][np.diff(t[fin]) < -reset]] = 1
    return np.cumsum(start)


@dataclass
class _Period:
    """One clock period of a stream: stamps t [M] sorted and unique, values V [M, k]."""

    t: np.ndarray
    V: np.ndarray
    first_row: int  # data row (file order) where the period starts


def _stream(
    path: Path, vcol: str, wcol: str, tcol: str, reset: float
) -> tuple[list[_Period], dict]:
    """Read a (value, value, time) stream, split into clock periods at backward time steps
    longer than ``reset`` s; within a period, finite rows sorted by stamp (small out-of-order
    arrivals), the last of equal stamps kept."""
    tab = _read_table(path, [vcol, wcol, tcol])
    t = tab.cols[tcol]
    V = np.column_stack([tab.cols[vcol], tab.cols[wcol]])
    ok = np.isfinite(t) & np.isfinite(V).all(1)
    stats = {
        "rows_read": tab.rows_read, "malformed": tab.malformed, "nonfinite": int((~ok).sum()),
        "duplicate_block_rows": tab.duplicate_block_rows, "reordered": 0, "same_stamp": 0,
    }  # fmt: skip
    period = _clock_periods(np.where(ok, t, np.nan), reset)
    periods = []
    for p in range(int(period[-1]) + 1 if len(period) else 0):
        rows = np.flatnonzero(ok & (period == p))
        if not rows.size:
            continue
        tp, Vp = t[rows], V[rows]
        order = np.argsort(tp, kind="stable")
        stats["reordered"] += int(np.count_nonzero(order != np.arange(len(tp))))
        tp, Vp = tp[order], Vp[order]
        last = np.append(np.diff(tp) != 0, True)  # keep the last of equal stamps
        stats["same_stamp"] += int(np.count_nonzero(~last))
        periods.append(_Period(tp[last], Vp[last], int(tab.line_index[rows[0]])))
    if not periods:
        raise LogError(f"{path}: no usable rows in stream ({stats})")
    return periods, stats


def _hold(ts: np.ndarray, V: np.ndarray, t: np.ndarray, timeout: float) -> tuple[np.ndarray, ...]:
    """Zero-order hold of stream (ts [M], V [M, k]) at times t [N]; invalid where the last
    value is older than ``timeout`` or none exists yet. Returns values [N, k], valid [N]."""
    i = np.searchsorted(ts, t, side="right") - 1
    valid = i >= 0
    ii = np.clip(i, 0, None)
    valid &= (t - ts[ii]) <= timeout
    return V[ii], valid


def _interp(ts: np.ndarray, V: np.ndarray, t: np.ndarray, timeout: float) -> tuple[np.ndarray, ...]:
    """Linear interpolation of stream at t; invalid outside it or across a gap > timeout."""
    out = np.column_stack([np.interp(t, ts, V[:, j]) for j in range(V.shape[1])])
    i = np.searchsorted(ts, t, side="right")
    lo = np.clip(i - 1, 0, len(ts) - 1)
    hi = np.clip(i, 0, len(ts) - 1)
    valid = (t >= ts[0]) & (t <= ts[-1]) & ((ts[hi] - ts[lo]) <= timeout)
    return out, valid


def _companion(
    path: Path, fmt: str, given: Any, kind: str, pairs: Sequence[tuple[str, str]]
) -> Path:
    if given is not None:
        p = Path(given)
        if not p.exists():
            raise LogError(f"{path}: format {fmt!r}: {kind} file {p} does not exist")
        return p
    tried = []
    for a, b in pairs:
        if a in path.name:
            p = path.with_name(path.name.replace(a, b, 1))
            tried.append(str(p))
            if p.exists():
                return p
    raise LogError(
        f"{path}: format {fmt!r}: no {kind} file found (tried {tried}); pass {kind}=PATH"
    )


def _mixed_rows(
    t: np.ndarray, period: np.ndarray, cmd: Sequence[_Period], r: int, timeout: float
) -> int:
    """Odometry rows [of periods r and r+1] that one global sort of both periods' commands
    would hold a command from the other period (what a clock reset would mix)."""
    rows = np.flatnonzero((period == r) | (period == r + 1))
    tc = np.concatenate([cmd[r].t, cmd[r + 1].t])
    side = np.concatenate([np.zeros(len(cmd[r].t), int), np.ones(len(cmd[r + 1].t), int)])
    order = np.argsort(tc, kind="stable")
    tc, side = tc[order], side[order]
    i = np.searchsorted(tc, t[rows], side="right") - 1
    ok = (i >= 0) & np.isfinite(t[rows])
    ok[ok] &= (t[rows][ok] - tc[i[ok]]) <= timeout
    return int(np.count_nonzero(ok & (side[np.clip(i, 0, None)] != period[rows] - r)))


def _read_warthog_streams(path: Path, mapping: Any, options: dict) -> _Raw:
    """TAMU Warthog separate streams: odometry ``v, w, t`` (20 Hz) and cmd_vel ``v_c, w_c, t_c``
    (~16 Hz), epoch seconds. ``path`` may be either file; the other is found by replacing
    ``odom`` with ``cmd`` (then ``twist``) in the name, or given as ``cmd=`` / ``odom=``.
    The odometry stamps are the clock; the command is zero-order held onto them (the command in
    force at each odometry sample). Odometry samples with no command yet, or whose command is
    older than ``cmd_timeout`` (0.5 s: cmd_vel normally arrives every ~60 ms), are removed
    (``dropouts["no_command"]``) and break the segment.

    Clock resets: time stepping back by more than ``clock_reset`` (0.25 s, four command
    periods; smaller backward steps in the command stream are out-of-order arrivals, re-sorted)
    splits both streams into periods, and odometry of period k is paired only with commands of
    period k, never with those of another period that happen to carry nearby stamps. Both
    files must show the same number of resets (else a LogError naming both). Each reset is
    counted in ``time_faults["clock_resets"]``, starts a new segment, and gets a note with its
    rows and how many odometry rows a single sorted clock would have paired with a command from
    the other period (their total in ``flags["clock_reset_rows"]``).
    """
    _check_options("warthog-streams", options, ("cmd", "odom", "cmd_timeout", "clock_reset"))
    timeout = _positive("warthog-streams", "cmd_timeout", options.get("cmd_timeout", 0.5))
    reset = _positive("warthog-streams", "clock_reset", options.get("clock_reset", 0.25))
    header, _ = _csv_header(path)
    if "t_c" in header:
        cmd_path = path
        odom_path = _companion(
            path,
            "warthog-streams",
            options.get("odom"),
            "odom",
            [("cmd", "odom"), ("twist", "odom")],
        )
    else:
        odom_path = path
        cmd_path = _companion(
            path, "warthog-streams", options.get("cmd"), "cmd", [("odom", "cmd"), ("odom", "twist")]
        )
    tab = _read_table(odom_path, ["v", "w", "t"])
    cmd, cstats = _stream(cmd_path, "v_c", "w_c", "t_c", reset)
    raw = _raw_from_table(
        tab, tab.cols["t"], {"v": tab.cols["v"], "w": tab.cols["w"]},
        time_source=f"odometry stamps {odom_path.name} (epoch s)",
    )  # fmt: skip
    period = _clock_periods(raw.t, reset)
    n_odom = int(period[-1]) + 1
    if n_odom != len(cmd):
        at = [int(tab.line_index[i]) for i in np.flatnonzero(np.diff(period)) + 1]
        raise LogError(
            f"{odom_path}: {n_odom - 1} clock reset(s) (time back by more than {reset:g} s, at "
            f"data rows {at}) but {cmd_path} has {len(cmd) - 1} (at data rows "
            f"{[p.first_row for p in cmd[1:]]}): cannot tell which commands belong to which "
            f"odometry; split the files at the resets or set clock_reset ({len(raw.t)} odometry "
            f"rows, {cstats['rows_read']} command rows)"
        )
    held = np.full((len(raw.t), 2), np.nan)
    valid = np.zeros(len(raw.t), bool)
    for p, c in enumerate(cmd):  # commands are held only within their own clock period
        rows = np.flatnonzero(period == p)
        held[rows], valid[rows] = _hold(c.t, c.V, raw.t[rows], timeout)
    raw.channels["v_cmd"], raw.channels["w_cmd"] = held[:, 0], held[:, 1]
    raw.units.update(v_cmd="m/s", w_cmd="rad/s")
    starts = np.flatnonzero(np.diff(period)) + 1
    raw.brk[starts] = True
    mixed_total = 0
    for r, row in enumerate(starts):
        mixed = _mixed_rows(raw.t, period, cmd, r, timeout)
        mixed_total += mixed
        prev = raw.t[:row][np.isfinite(raw.t[:row])]
        before = float(prev[-1]) if prev.size else math.nan
        raw.notes.append(
            f"clock reset {r + 1}: odometry data row {int(tab.line_index[row])} "
            f"(t {before:.3f} -> {raw.t[row]:.3f} s), command data row {cmd[r + 1].first_row}; "
            f"{mixed} odometry rows would take a command from the other side of the reset "
            "if the streams were sorted as one: each side is paired with its own commands"
        )
    if len(starts):
        raw.time_faults["clock_resets"] += len(starts)
        raw.flags["clock_reset_rows"] += mixed_total
    raw.remove(~valid & np.isfinite(raw.t), "no_command")
    raw.notes.append(
        f"commands from {cmd_path.name}: {cstats}; zero-order hold within each clock period, "
        f"timeout {timeout} s"
    )
    raw.meta.update(odom_file=str(odom_path), cmd_file=str(cmd_path))
    return raw


def _read_warthog_rellis(path: Path, mapping: Any, options: dict) -> _Raw:
    """RELLIS Warthog runs ``x, y, th, vel, w, v_cmd, w_cmd`` (UTM 14N m, no timestamps).

    Time is the row index x ``row_dt`` (0.060 s, the spacing measured from displacement / speed
    and heading change / yaw rate; malformed lines keep their slot). GPS dropouts are removed
    (``dropouts["gps_dropout"]``): a zero coordinate, a fix more than 20 km from the run's median
    fix, or an isolated fix more than ``max_gps_jump`` (2 m, ~8x the top speed x row_dt) from
    both neighbours. Fixes that repeat while the robot moves (|vel| > 0.1 m/s) are kept as a
    held fix and counted in ``flags["gps_stale"]``.
    """
    _check_options("warthog-rellis", options, ("row_dt", "max_gps_jump"))
    row_dt = _positive("warthog-rellis", "row_dt", options.get("row_dt", 0.060))
    jump = _positive("warthog-rellis", "max_gps_jump", options.get("max_gps_jump", 2.0))
    tab = _read_table(path, ["x", "y", "th", "vel", "w", "v_cmd", "w_cmd"])
    c = tab.cols
    raw = _raw_from_table(
        tab, tab.line_index * row_dt,
        {"x": c["x"], "y": c["y"], "heading": _wrap(c["th"]), "v": c["vel"], "w": c["w"],
         "v_cmd": c["v_cmd"], "w_cmd": c["w_cmd"]},
        time_source=f"row index x {row_dt} s", synthetic_time=True,
        repeats_are_duplicates=True,
    )  # fmt: skip
    x, y = raw.channels["x"], raw.channels["y"]
    bad = (x == 0) | (y == 0)
    fin = np.isfinite(x) & np.isfinite(y) & ~bad
    if np.any(fin):
        mx, my = np.median(x[fin]), np.median(y[fin])
        bad |= np.hypot(x - mx, y - my) > 20e3
    if len(x) > 2:
        d = np.hypot(np.diff(x), np.diff(y))
        spike = np.zeros(len(x), bool)
        spike[1:-1] = (d[:-1] > jump) & (d[1:] > jump)
        bad |= spike
    raw.remove(bad, "gps_dropout")
    x, y, v = raw.channels["x"], raw.channels["y"], raw.channels["v"]
    stale = (np.diff(x) == 0) & (np.diff(y) == 0) & (np.abs(v[1:]) > 0.1)
    raw.flags["gps_stale"] += int(np.count_nonzero(stale))
    raw.meta.update(frame="UTM zone 14N", row_dt=row_dt)
    return raw


def _gem_steering(
    steer_wheel: np.ndarray, t: np.ndarray, brk: np.ndarray, ratio: float, window: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road-wheel angle, steer_rate, steer_rate_cmd from a steering-wheel command, per chunk.

    steer = savgol(steer_wheel / ratio) (window rows, quadratic; window 1: no smoothing);
    steer_rate_cmd[k] = (steer[k+1] - steer[k]) / (t[k+1] - t[k]) (the rate commanded over the
    next step); steer_rate[k] = (steer[k] - steer[k-1]) / (t[k] - t[k-1]) (the rate over the step
    that led here). So steer_rate[k+1] == steer_rate_cmd[k]. Edges are NaN.
    """
    from scipy.signal import savgol_filter

    road = steer_wheel / ratio
    out = np.full_like(road, np.nan)
    rate = np.full_like(road, np.nan)
    rcmd = np.full_like(road, np.nan)
    if not len(road):  # no rows left (every one removed before): nothing to differentiate
        return out, rate, rcmd
    starts = np.flatnonzero(brk)
    if not starts.size or starts[0] != 0:
        starts = np.concatenate([[0], starts])
    for a, b in zip(starts, np.append(starts[1:], len(road)), strict=True):
        s = road[a:b]
        if window > 1 and len(s) >= window and np.all(np.isfinite(s)):
            s = savgol_filter(s, window, 2, mode="interp")
        out[a:b] = s
        if b - a >= 2:
            r = np.diff(s) / np.diff(t[a:b])
            rcmd[a : b - 1] = r
            rate[a + 1 : b] = r
    return out, rate, rcmd


def _read_gem_tamu(path: Path, mapping: Any, options: dict) -> _Raw:
    """TAMU GEM e6 ``x, y, theta, vel, accel, steer, omega, break`` (no timestamps, 30 Hz).

    Channels: ``lat``/``lon`` from x/y (they are degrees); ``v`` = vel; ``throttle`` = accel
    (the pedal command as logged, 0.209 idle .. 0.81); ``brake`` = break; ``w`` = -omega (the
    logged IMU value is the yaw rate with its sign flipped: regression slope on the GPS heading
    rate is -1.01); ``steer_wheel`` = steer (steering-wheel angle command, rad);
    ``steer`` = road-wheel angle = Savitzky-Golay-smoothed steer_wheel / ``steering_ratio``;
    ``steer_rate``/``steer_rate_cmd`` by differencing it (see ``_gem_steering``).
    ``steering_ratio`` 29.7 is derived from the log itself, not measured: rows held at full
    steering-wheel command (|wheel| > 9 rad for 2 s, 1.5-3.5 m/s) turn on a median radius of
    9 m, i.e. a road-wheel lock of atan(3.5 m / 9 m) = 0.37 rad for the 10.99 rad wheel lock
    (see ``GemParams.max_steer``); no measured steering exists in this log.
    ``steer_smooth`` (7 rows = 0.23 s; odd; 1 = off) is the Savitzky-Golay window (quadratic,
    so ramps keep their slope). Measured on the real log: the command moves between centre and
    full lock in 2-4 rows (0.07-0.13 s) and otherwise holds; raw 30 Hz differencing gives
    road-wheel rates with 99th percentile 11.7 rad/s and maximum 18 rad/s, one-row spikes no
    steering actuator follows; the window (about one such manoeuvre) halves them (99th
    percentile 5.7, max 9.2 rad/s). Even smoothed, ~19 % of rows exceed the paper's 60 deg/s
    bound on the steering-rate command: the logged command is faster than the actuator.
    The first and last row of each chunk have no difference (``dropouts["steer_rate_edge"]``).
    GPS fixes repeat for ~5 of 6 rows (5 Hz receiver): held, counted in ``flags``.
    ``theta`` is always 0 in this log and is ignored.
    """
    _check_options("gem-tamu", options, ("row_dt", "steering_ratio", "steer_smooth"))
    row_dt = _positive("gem-tamu", "row_dt", options.get("row_dt", 1.0 / 30.0))
    ratio = _positive("gem-tamu", "steering_ratio", options.get("steering_ratio", 29.7))
    window = options.get("steer_smooth", 7)
    if not isinstance(window, int) or window < 1 or (window > 1 and window % 2 == 0):
        raise LogError(f"format 'gem-tamu': steer_smooth={window!r} must be 1 or an odd int >= 3")
    tab = _read_table(path, ["x", "y", "vel", "accel", "steer", "omega", "break"])
    c = tab.cols
    raw = _raw_from_table(
        tab, tab.line_index * row_dt,
        {"lat": c["x"], "lon": c["y"], "v": c["vel"], "throttle": c["accel"],
         "brake": c["break"], "w": -c["omega"], "steer_wheel": c["steer"]},
        time_source=f"row index x {row_dt:.6g} s", synthetic_time=True,
        units={"steer_wheel": "rad"},
    )  # fmt: skip
    # full-row repeats and non-finite rows go before differencing, so rates use true neighbours
    raw.remove(_consecutive_same(raw.channels), kind="duplicate")
    for k, v in raw.channels.items():
        raw.nonfinite[k] += int(np.count_nonzero(~np.isfinite(v)))
    raw.remove(~np.all([np.isfinite(v) for v in raw.channels.values()], axis=0), kind="nonfinite")
    steer, rate, rcmd = _gem_steering(raw.channels["steer_wheel"], raw.t, raw.brk, ratio, window)
    raw.channels.update(steer=steer, steer_rate=rate, steer_rate_cmd=rcmd)
    raw.units.update(steer="rad", steer_rate="rad/s", steer_rate_cmd="rad/s")
    raw.remove(~(np.isfinite(rate) & np.isfinite(rcmd)), "steer_rate_edge")
    lat, lon = raw.channels["lat"], raw.channels["lon"]
    raw.flags["gps_repeat"] += int(np.count_nonzero((np.diff(lat) == 0) & (np.diff(lon) == 0)))
    raw.notes.append(f"steering_ratio {ratio:g} (derived), steer_smooth {window} rows")
    raw.meta.update(steering_ratio=ratio, steer_smooth=window, row_dt=row_dt)
    return raw


def _read_gem_pairs(path: Path, mapping: Any, options: dict) -> _Raw:
    """TAMU GEM longitudinal pairs ``vx, pedal_c, brake_c, v_out`` (no timestamps, 30 Hz):
    ``v`` = vx, ``throttle`` = pedal_c, ``brake`` = brake_c; v_out (the next vx) only breaks a
    segment where the chain does not hold (``flags["chain_breaks"]``)."""
    _check_options("gem-tamu-pairs", options, ("row_dt",))
    row_dt = _positive("gem-tamu-pairs", "row_dt", options.get("row_dt", 1.0 / 30.0))
    tab = _read_table(path, ["vx", "pedal_c", "brake_c", "v_out"])
    c = tab.cols
    raw = _raw_from_table(
        tab, tab.line_index * row_dt,
        {"v": c["vx"], "throttle": c["pedal_c"], "brake": c["brake_c"]},
        time_source=f"row index x {row_dt:.6g} s", synthetic_time=True,
    )  # fmt: skip
    if len(c["vx"]) > 1:
        chain = c["v_out"][:-1] == c["vx"][1:]
        raw.flags["chain_breaks"] += int(np.count_nonzero(~chain & ~raw.brk[1:]))
        raw.brk[1:] |= ~chain
    return raw


def _read_drive_slip(path: Path, mapping: Any, options: dict) -> _Raw:
    """Norlab DRIVE slip windows: one row = 40 steps at 20 Hz, columns suffixed ``_0`` .. ``_39``.

    Per step: ``v_cmd = r (wl + wr) / 2``, ``w_cmd = r (wr - wl) / b`` from the commanded wheel
    speeds ``cmd_left_i, cmd_right_i`` (rad/s), ``radius`` 0.3 m, ``baseline`` 1.08 m (the
    dataset's calibration); ``v``, ``w`` from ICP body velocity ``icp_vel_x_i``, ``icp_vel_yaw_i``
    (``icp_vx_i``, ``icp_omega_i`` in the torch-ready layout); ``wheel_left``/``wheel_right``
    measured wheel speeds when present. Each window is its own segment; times are synthetic
    (window k starts at k x 10 s). Counts are in samples (lines x 40).
    """
    _check_options("drive-slip", options, ("radius", "baseline", "dt"))
    r = _positive("drive-slip", "radius", options.get("radius", 0.3))
    b = _positive("drive-slip", "baseline", options.get("baseline", 1.08))
    dt = _positive("drive-slip", "dt", options.get("dt", 0.05))
    header, _ = _csv_header(path)
    vx = "icp_vel_x" if "icp_vel_x_0" in header else "icp_vx"
    wz = "icp_vel_yaw" if "icp_vel_yaw_0" in header else "icp_omega"
    steps = sorted(int(m.group(1)) for h in header if (m := re.fullmatch(r"cmd_left_(\d+)", h)))
    if not steps:
        raise LogError(f"{path}: drive-slip needs columns cmd_left_0..; header has {header[:8]}...")
    K = len(steps)
    names = ["cmd_left", "cmd_right", vx, wz]
    opt = ["left_wheel_vel", "right_wheel_vel"]
    tab = _read_table(
        path, [f"{n}_{i}" for n in names for i in steps], [f"{n}_{i}" for n in opt for i in steps]
    )
    N = len(tab.brk)

    def grid(n: str) -> np.ndarray:
        return np.column_stack([tab.cols[f"{n}_{i}"] for i in steps]).reshape(-1)

    wl, wr = grid("cmd_left"), grid("cmd_right")
    chans = {"v_cmd": r * (wl + wr) / 2.0, "w_cmd": r * (wr - wl) / b, "v": grid(vx), "w": grid(wz)}
    units = {}
    if all(f"{n}_{i}" in tab.cols for n in opt for i in steps):
        chans["wheel_left"], chans["wheel_right"] = grid("left_wheel_vel"), grid("right_wheel_vel")
        units = {"wheel_left": "rad/s", "wheel_right": "rad/s"}
    t = (tab.line_index[:, None] * 10.0 + np.arange(K)[None, :] * dt).reshape(-1)
    brk = np.zeros((N, K), bool)
    brk[:, 0] = True
    raw = _Raw(
        t=t, channels=chans, units={k: units.get(k, _unit(k)) for k in chans},
        brk=brk.reshape(-1), rows_read=tab.rows_read * K - tab.repeated_headers * (K - 1),
        malformed=tab.malformed, repeated_headers=tab.repeated_headers,
        duplicate_block_rows=tab.duplicate_block_rows * K, duplicate_blocks=tab.duplicate_blocks,
        time_source=f"synthetic: window x 10 s + step x {dt} s", synthetic_time=True,
        samples_per_line=K,
    )  # fmt: skip
    raw.notes.append(f"{N} windows x {K} steps; radius {r} m, baseline {b} m")
    raw.meta.update(radius=r, baseline=b, window_steps=K)
    return raw


def _quat_yaw(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _read_drive_raw(path: Path, mapping: Any, options: dict) -> _Raw:
    """Norlab DRIVE raw 20 Hz dataframe: ``ros_time`` (ns) and many signals.

    ``v_cmd``, ``w_cmd`` = cmd_vel_x, cmd_vel_omega; ``w`` = imu_z (gyro yaw rate);
    ``v`` = r (wl + wr) / 2 from the measured wheel speeds meas_left_vel/meas_right_vel
    (wheel odometry: it overestimates speed when the tracks slip); ``w_wheels`` = r (wr - wl) / b;
    ``x``, ``y``, ``heading`` from the ICP pose (updated ~5 Hz, held in between). Rows whose
    ros_time is 0 (the first row is all zeros) are removed (``dropouts["zero_row"]``).
    """
    _check_options("drive-raw", options, ("radius", "baseline"))
    r = _positive("drive-raw", "radius", options.get("radius", 0.3))
    b = _positive("drive-raw", "baseline", options.get("baseline", 1.08))
    cols = ["ros_time", "cmd_vel_x", "cmd_vel_omega", "meas_left_vel", "meas_right_vel", "imu_z"]
    pose = ["icp_pos_x", "icp_pos_y", "icp_quat_x", "icp_quat_y", "icp_quat_z", "icp_quat_w"]
    tab = _read_table(path, cols, pose)
    c = tab.cols
    wl, wr = c["meas_left_vel"], c["meas_right_vel"]
    chans = {
        "v": r * (wl + wr) / 2.0, "w": c["imu_z"], "v_cmd": c["cmd_vel_x"],
        "w_cmd": c["cmd_vel_omega"], "w_wheels": r * (wr - wl) / b,
    }  # fmt: skip
    if all(p in c for p in pose):
        chans.update(
            x=c["icp_pos_x"], y=c["icp_pos_y"],
            heading=_quat_yaw(c["icp_quat_x"], c["icp_quat_y"], c["icp_quat_z"], c["icp_quat_w"]),
        )  # fmt: skip
    raw = _raw_from_table(
        tab, c["ros_time"] / 1e9, chans, time_source="column 'ros_time' (ns)",
        units={"w_wheels": "rad/s"},
    )  # fmt: skip
    raw.remove(c["ros_time"] == 0, "zero_row")
    raw.meta.update(radius=r, baseline=b)
    return raw


_IAC_COLS = {
    "x": "x(m)", "y": "y(m)", "v": "vx(m/s)", "vy": "vy(m/s)", "heading": "phi(rad)",
    "steer": "delta(rad)", "w": "omega(rad/s)", "ax": "ax(m/s^2)",
    "steer_rate": "deltadelta(rad/s)", "throttle": "throttle_ped_cmd(%)",
    "brake_pressure": "brake_ped_cmd(kPa)",
}  # fmt: skip


def _read_iac(path: Path, mapping: Any, options: dict) -> _Raw:
    """deep-dynamics IAC CSV (header starts with ``# ``), 25 Hz, ``time(s)`` epoch seconds.

    ``v`` = vx, ``vy`` lateral velocity (m/s), ``heading`` = phi (wrapped), ``steer`` = delta,
    ``w`` = omega, ``ax`` (m/s^2), ``steer_rate`` = deltadelta, ``throttle`` = throttle_ped_cmd
    / 100, ``brake_pressure`` = brake_ped_cmd (kPa; not normalised: the pedal's full scale is
    not in the data).
    """
    _check_options("iac", options, ())
    tab = _read_table(path, ["time(s)", *_IAC_COLS.values()])
    c = tab.cols
    chans = {k: c[col] for k, col in _IAC_COLS.items()}
    chans["throttle"] = chans["throttle"] / 100.0
    chans["heading"] = _wrap(chans["heading"])
    return _raw_from_table(
        tab, c["time(s)"], chans, time_source="column 'time(s)' (epoch s)",
        units={"vy": "m/s", "ax": "m/s^2", "brake_pressure": "kPa"},
    )  # fmt: skip


# -- ROS bags -----------------------------------------------------------------------------------


def _msg_field(msg: Any, path: str) -> float:
    for part in path.split("."):
        msg = getattr(msg, part)
    return float(msg)


def _stamp(msg: Any) -> float | None:
    h = getattr(msg, "header", None)
    if h is None:
        return None
    s = h.stamp
    sec = getattr(s, "sec", None)
    if sec is None:  # ROS 1 Time
        sec, nsec = s.secs, s.nsecs
    else:
        nsec = s.nanosec
    val = sec + nsec / 1e9
    return val if val > 0 else None


def _bag_paths(path: Path) -> list[Path]:
    if path.is_dir() or path.suffix == ".bag":
        return [path]
    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").exists():
        return [path.parent]
    return [path]


def _read_bag(path: Path, mapping: Mapping[str, str] | None, options: dict) -> _Raw:
    """ROS 1 (.bag) or ROS 2 (folder with metadata.yaml; sqlite3 or MCAP) bag via rosbags.

    Topics by type: nav_msgs/Odometry -> v (twist.linear.x), w (twist.angular.z), x, y,
    heading (yaw of the pose quaternion); geometry_msgs/Twist or TwistStamped -> v_cmd, w_cmd.
    The first Odometry topic and the first Twist topic (preferring one named ``cmd_vel``) are
    used unless ``odom=``/``cmd=`` name them. ``mapping`` adds channels from other topics:
    ``{"throttle": "/pacmod/throttle"}`` reads ``msg.data`` (std_msgs Float32/Float64);
    ``{"steer": "/steer_rpt:output"}`` reads the named (dotted) field.
    Time: the message header stamp where there is one and ``time="header"`` (default), else the
    bag's receive time. Clock: the ``clock=`` topic (default the odometry topic, else the first
    mapped topic); other streams are merged onto it: commands (``COMMAND_CHANNELS``) by
    zero-order hold, states by linear interpolation; clock samples where a stream has no value
    within ``timeout`` (0.5 s) are removed (``dropouts["no_<topic>"]``).
    """
    _check_options("ros-bag", options, ("odom", "cmd", "clock", "time", "timeout"))
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    time_mode = options.get("time", "header")
    if time_mode not in ("header", "bag"):
        raise LogError(f"{path}: time={time_mode!r} must be 'header' or 'bag'")
    timeout = _positive("ros-bag", "timeout", options.get("timeout", 0.5))
    extra = dict(mapping or {})
    try:
        reader = AnyReader(_bag_paths(path), default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:
        why = f"{type(err).__name__}: {_one_line(err)}"
        raise LogError(f"{path}: not a readable ROS bag ({why})") from None
    try:
        conns = reader.connections
        kinds = {c.topic: c.msgtype.replace("/msg/", "/") for c in conns}
        odom = options.get("odom") or next(
            (tp for tp, k in kinds.items() if k == "nav_msgs/Odometry"), None
        )
        twists = [tp for tp, k in kinds.items() if k.startswith("geometry_msgs/Twist")]
        cmd = options.get("cmd") or next(
            (tp for tp in twists if "cmd_vel" in tp), twists[0] if twists else None
        )
        specs: dict[str, list[tuple[str, str]]] = {}
        if odom:
            specs[odom] = [("v", "twist.twist.linear.x"), ("w", "twist.twist.angular.z"),
                           ("x", "pose.pose.position.x"), ("y", "pose.pose.position.y"),
                           ("heading", "_yaw")]  # fmt: skip
        if cmd:
            pre = "twist." if kinds.get(cmd) == "geometry_msgs/TwistStamped" else ""
            specs[cmd] = [("v_cmd", pre + "linear.x"), ("w_cmd", pre + "angular.z")]
        for name, spec in extra.items():
            tp, _, fld = str(spec).partition(":")
            specs.setdefault(tp, []).append((name, fld or "data"))
        missing = [tp for tp in specs if tp not in kinds]
        if missing or not specs:
            raise LogError(f"{path}: topic(s) {missing or '(none mapped)'} not in bag; has {kinds}")
        data: dict[str, tuple[list[float], list[list[float]]]] = {tp: ([], []) for tp in specs}
        use = [c for c in conns if c.topic in specs]
        for conn, ts, rawdata in reader.messages(connections=use):
            msg = reader.deserialize(rawdata, conn.msgtype)
            st = _stamp(msg) if time_mode == "header" else None
            row = []
            for _, fld in specs[conn.topic]:
                if fld == "_yaw":
                    q = msg.pose.pose.orientation
                    row.append(float(_quat_yaw(q.x, q.y, q.z, q.w)))
                else:
                    row.append(_msg_field(msg, fld))
            data[conn.topic][0].append(st if st is not None else ts / 1e9)
            data[conn.topic][1].append(row)
    except LogError:
        raise
    except Exception as err:
        why = f"{type(err).__name__}: {_one_line(err)}"
        raise LogError(f"{path}: failed reading bag ({why})") from None
    finally:
        reader.close()
    clock = options.get("clock") or odom or next(iter(specs))
    if clock not in specs:
        raise LogError(
            f"{path}: clock topic {clock!r} is not among the mapped topics {list(specs)}"
        )
    tb = np.array(data[clock][0], dtype=float)
    if not len(tb):
        raise LogError(f"{path}: clock topic {clock!r} has no messages")
    Vb = np.array(data[clock][1], dtype=float).reshape(len(tb), -1)
    chans = {nm: Vb[:, j] for j, (nm, _) in enumerate(specs[clock])}
    raw = _Raw(
        t=tb, channels=chans, units={k: _unit(k) for k in chans}, brk=np.zeros(len(tb), bool),
        rows_read=len(tb),
        time_source=f"{clock} {'header stamps' if time_mode == 'header' else 'bag time'}",
    )  # fmt: skip
    for tp, spec in specs.items():
        if tp == clock:
            continue
        ts = np.array(data[tp][0], dtype=float)
        if not len(ts):
            raise LogError(f"{path}: topic {tp!r} has no messages")
        V = np.array(data[tp][1], dtype=float).reshape(len(ts), -1)
        order = np.argsort(ts, kind="stable")
        ts, V = ts[order], V[order]
        names = [nm for nm, _ in spec]
        is_cmd = all(nm in COMMAND_CHANNELS for nm in names)
        vals, valid = (_hold if is_cmd else _interp)(ts, V, raw.t, timeout)
        for j, nm in enumerate(names):
            raw.channels[nm] = vals[:, j]
            raw.units[nm] = _unit(nm)
        raw.remove(~valid, f"no_{tp.strip('/').replace('/', '_')}")
        raw.notes.append(f"{tp}: {len(ts)} msgs, {'zero-order hold' if is_cmd else 'linear'}")
    raw.meta.update(topics={tp: kinds[tp] for tp in specs}, clock=clock)
    return raw


# -- nnilqr parquet -----------------------------------------------------------------------------

_PARQUET_KEY = b"nnilqr"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("nnilqr")
    except PackageNotFoundError:
        return "unknown"


def write_parquet(log: Log, path: str | Path) -> Path:
    """Write ``log`` to Parquet: columns t, segment and the channels; units, source and meta in
    the schema metadata under key ``nnilqr``. :func:`read_parquet` reads it back identically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        info = json.dumps(
            {"units": dict(log.units), "source": log.source, "meta": log.meta,
             "channels": list(log.names), "version": _version()},
            allow_nan=True,
        )  # fmt: skip
    except TypeError as err:
        raise LogError(f"{path}: log meta is not JSON-serialisable ({err})") from None
    if "t" in log.channels or "segment" in log.channels:
        raise LogError(f"{path}: channel names 't' and 'segment' are reserved")
    table = pa.table({"t": log.t, "segment": log.segment, **dict(log.channels)})
    table = table.replace_schema_metadata({_PARQUET_KEY: info.encode()})
    pq.write_table(table, path)
    return path


def collected_with(path: str | Path) -> str | None:
    """The vehicle an nnilqr Parquet log (``collect``, ``track``) names in its metadata; None
    for any other file, an unreadable one, or a log that names none."""
    import pyarrow.parquet as pq

    try:
        md = pq.read_schema(Path(path)).metadata or {}
        vehicle = json.loads(md[_PARQUET_KEY]).get("meta", {}).get("vehicle")
    except Exception:  # not Parquet, not nnilqr's, garbled: nothing to say
        return None
    return str(vehicle) if vehicle else None


def read_parquet(path: str | Path) -> Log:
    """Read a Parquet file written by :func:`write_parquet` back into the identical :class:`Log`."""
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        table = pq.read_table(path)
    except Exception as err:
        raise LogError(f"{path}: not a readable Parquet file ({_one_line(err)})") from None
    md = table.schema.metadata or {}
    if _PARQUET_KEY not in md:
        raise LogError(
            f"{path}: Parquet file has no nnilqr metadata; read it with format='parquet'"
        )
    try:
        info = json.loads(md[_PARQUET_KEY])
        names = [str(c) for c in info["channels"]]
        units, source, meta = dict(info["units"]), str(info["source"]), dict(info["meta"])
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as err:
        why = f"{type(err).__name__}: {_one_line(err)}"
        raise LogError(f"{path}: garbled nnilqr metadata ({why})") from None
    missing = [c for c in ("t", "segment", *names) if c not in table.column_names]
    if missing:
        raise LogError(
            f"{path}: missing column(s) {missing} that its nnilqr metadata lists; has "
            f"{table.column_names} ({table.num_rows} rows)"
        )
    cols = {}
    for c in ("t", "segment", *names):
        try:
            cols[c] = np.asarray(table.column(c).to_numpy(zero_copy_only=False), dtype=float)
        except (TypeError, ValueError):
            raise LogError(
                f"{path}: column {c!r} is not numeric ({table.column(c).type}, "
                f"{table.num_rows} rows)"
            ) from None
    seg = cols["segment"]
    if not np.all(np.isfinite(seg) & (seg == np.round(seg))):
        raise LogError(f"{path}: column 'segment' holds non-integer ids ({table.num_rows} rows)")
    return Log(
        t=cols["t"],
        channels={k: cols[k] for k in names},
        units=units,
        segment=seg.astype(np.int64),
        source=source,
        meta=meta,
    )


def _read_nnilqr_parquet(path: Path, mapping: Any, options: dict) -> _Raw:
    """A log written by :func:`write_parquet`: its segments are kept as breaks."""
    _check_options("nnilqr-parquet", options, ())
    log = read_parquet(path)
    brk = np.concatenate([[True], np.diff(log.segment) != 0]) if log.n_rows else np.zeros(0, bool)
    return _Raw(
        t=np.array(log.t), channels={k: np.array(v) for k, v in log.channels.items()},
        units=dict(log.units), brk=brk, rows_read=log.n_rows,
        time_source=log.meta.get("time_source", "column 't'"),
        meta={k: v for k, v in log.meta.items() if k not in ("format", "time_source")},
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Registry, detection, read_log
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Format:
    """A named log layout: its reader and a one-line description."""

    name: str
    reader: Callable[[Path, Mapping[str, str] | None, dict], _Raw]
    description: str


FORMATS: Mapping[str, Format] = MappingProxyType(
    {
        f.name: f
        for f in (
            Format("csv", _read_csv, "generic CSV with mapping={channel: column}"),
            Format("parquet", _read_parquet_generic, "generic Parquet with a column mapping"),
            Format("nnilqr-parquet", _read_nnilqr_parquet, "a Log written by write_parquet"),
            Format("ros-bag", _read_bag, "ROS 1 / ROS 2 (sqlite3, MCAP) bag via rosbags"),
            Format("warthog-paired", _read_warthog_paired, "TAMU Warthog paired v,w + cmd, dt"),
            Format("warthog-streams", _read_warthog_streams, "TAMU Warthog odom + cmd streams"),
            Format("warthog-rellis", _read_warthog_rellis, "RELLIS Warthog UTM poses + commands"),
            Format("gem-tamu", _read_gem_tamu, "TAMU GEM lat/lon, vel, pedal, steer, brake, 30 Hz"),
            Format("gem-tamu-pairs", _read_gem_pairs, "TAMU GEM vx,pedal_c,brake_c,v_out"),
            Format("drive-slip", _read_drive_slip, "norlab DRIVE 40-step windows (_0.._39)"),
            Format("drive-raw", _read_drive_raw, "norlab DRIVE raw 20 Hz dataframe (ros_time ns)"),
            Format("iac", _read_iac, "deep-dynamics IAC CSV ('# time(s),x(m),...')"),
        )
    }
)  # fmt: skip


def detect_format(path: str | Path) -> str:
    """Name of the format of ``path``, decided from its header (or bag / Parquet signature).

    Raises:
        LogError: the file is missing, empty, or matches no known layout.
    """
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ros-bag"
        raise LogError(f"{path}: a directory without metadata.yaml is not a ROS 2 bag")
    if path.suffix in (".db3", ".mcap"):
        return "ros-bag"
    with open(path, "rb") as fh:
        head = fh.read(16)
    if not head:
        raise LogError(f"{path}: empty file")
    if head.startswith(b"#ROSBAG"):
        return "ros-bag"
    if head.startswith(b"PAR1"):
        import pyarrow.parquet as pq

        try:
            md = pq.read_schema(path).metadata or {}
        except Exception as err:
            raise LogError(f"{path}: unreadable Parquet file ({_one_line(err)})") from None
        return "nnilqr-parquet" if _PARQUET_KEY in md else "parquet"
    names, hashed = _csv_header(path)
    h = set(names)
    if {"v_c", "w_c", "v", "w", "v_out", "w_out", "dt"} <= h:
        return "warthog-paired"
    if h in ({"v", "w", "t"}, {"v_c", "w_c", "t_c"}):
        return "warthog-streams"
    if {"x", "y", "th", "vel", "w", "v_cmd", "w_cmd"} <= h:
        return "warthog-rellis"
    if {"x", "y", "theta", "vel", "accel", "steer", "omega", "break"} <= h:
        return "gem-tamu"
    if {"vx", "pedal_c", "brake_c", "v_out"} <= h:
        return "gem-tamu-pairs"
    if "cmd_left_0" in h and ({"icp_vel_x_0", "icp_vx_0"} & h):
        return "drive-slip"
    if {"ros_time", "cmd_vel_x", "cmd_vel_omega"} <= h:
        return "drive-raw"
    if hashed and {"time(s)", "vx(m/s)", "omega(rad/s)"} <= h:
        return "iac"
    shown = sorted(h)[:12]
    raise LogError(
        f"{path}: unknown log layout (header {shown}{'...' if len(h) > 12 else ''}); use "
        f"format='csv' with mapping={{channel: column}} or one of {sorted(FORMATS)}"
    )


def read_log(
    path: str | Path,
    format: str = "auto",
    *,
    mapping: Mapping[str, str] | None = None,
    cleaning: CleaningOptions | None = None,
    **options: Any,
) -> tuple[Log, CleaningReport]:
    """Read and clean one log.

    Args:
        path: a file, or a ROS 2 bag folder.
        format: a name in ``FORMATS`` or ``"auto"`` (see :func:`detect_format`; a generic
            ``csv``/``parquet`` is chosen when detection fails and ``mapping`` is given).
        mapping: canonical channel -> column (generic csv/parquet) or topic[:field] (bags).
        cleaning: :class:`CleaningOptions`; its fields may also be passed as keywords.
        **options: format options (see each format's reader docstring), e.g. ``row_dt``,
            ``steering_ratio``, ``cmd``, ``time``/``time_unit``.

    Returns:
        (log, report): the cleaned :class:`Log` [T samples] and its :class:`CleaningReport`
        (``report.format`` says which format was used).

    Raises:
        LogError: unknown format or option, unreadable/empty file, missing column or channel,
            nothing left after cleaning.
    """
    path = Path(path)
    cl = {k: options.pop(k) for k in list(options) if k in _CLEANING_KEYS}
    try:
        copts = dataclasses.replace(cleaning or CleaningOptions(), **cl)
    except ValueError as err:
        raise LogError(f"{path}: {err}") from None
    if not path.exists():
        raise LogError(f"{path}: no such file or directory")
    fmt = format
    if fmt == "auto":
        try:
            fmt = detect_format(path)
        except LogError:
            if not mapping:
                raise
            fmt = "parquet" if path.suffix == ".parquet" else "csv"
    if fmt not in FORMATS:
        raise LogError(f"{path}: unknown format {fmt!r}; known {sorted(FORMATS)} or 'auto'")
    raw = FORMATS[fmt].reader(path, mapping, dict(options))
    if options:
        raw.meta["options"] = {k: _jsonable(v) for k, v in options.items()}
    return _clean(raw, str(path), fmt, copts)


def _jsonable(v: Any) -> Any:
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return str(v)


# ----------------------------------------------------------------------------------------------
# Resampling and pairing
# ----------------------------------------------------------------------------------------------


#: rows further apart than this many steps, or closer than one in this many, in the median:
#: the time column's unit is most likely wrong (see :func:`check_spacing`)
SPACING_SLOW, SPACING_FAST = 10.0, 200.0


def check_spacing(log: Log, dt: float) -> None:
    """Refuse a log whose median row spacing is far from the model step ``dt`` (s): rows more
    than :data:`SPACING_SLOW` steps apart would be interpolated across (a millisecond column
    read as seconds), rows closer than ``dt /`` :data:`SPACING_FAST` are a time column in a
    smaller unit than declared (microseconds read as milliseconds).

    Raises:
        LogError: naming the file, the median spacing, the step and where time came from.
    """
    steps = [np.diff(s.t) for s in log.segments() if s.n_rows > 1]
    steps = [d[d > 0] for d in steps]
    if not steps or not any(d.size for d in steps):
        return
    med = float(np.median(np.concatenate(steps)))
    if SPACING_FAST * med >= dt and med <= SPACING_SLOW * dt:
        return
    src = log.meta.get("time_source") or "its time column"
    raise LogError(
        f"{log.source}: rows {med:.3g} s apart (median), {med / dt:.3g} x the model step "
        f"{dt:g} s; is the unit of the time ({src}) right? (s, ms, us or ns; a log slower "
        f"than one row per {SPACING_SLOW:g} steps cannot be resampled to the step)"
    )


def resample(
    log: Log,
    dt: float,
    *,
    hold: Sequence[str] = COMMAND_CHANNELS,
    angles: Sequence[str] = ANGLE_CHANNELS,
    min_rows: int = 2,
) -> Log:
    """Put ``log`` on a uniform clock t0 + k dt in each segment, never across a segment break.

    States are linearly interpolated (angles in ``angles`` unwrapped first, wrapped to
    (-pi, pi] after); commands in ``hold`` are zero-order held: the value at grid time tau is
    the last sample at or before tau (the command in force). The grid of a segment starts at
    its first sample and ends at or before its last. Segments giving fewer than ``min_rows``
    grid points are dropped. ``meta["dt"]`` is set; ``meta["resample"]`` counts rows in/out,
    segments dropped and the longest source step bridged by interpolation.

    Args:
        log: [T] input log (cleaned, any spacing).
        dt: grid step, seconds (> 0).

    Returns:
        A new :class:`Log` [T'] on the uniform grid.

    Raises:
        LogError: bad dt, or no segment long enough.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise LogError(f"{log.source}: resample dt must be positive and finite, got {dt}")
    ts, chans, segs = [], {k: [] for k in log.names}, []
    dropped = 0
    max_step = 0.0
    for s in log.segments():
        n = math.floor((s.t[-1] - s.t[0]) / dt + 1e-9) + 1
        if n < min_rows:
            dropped += 1
            continue
        g = s.t[0] + dt * np.arange(n)
        if s.n_rows > 1:
            max_step = max(max_step, float(np.max(np.diff(s.t))))
        idx = np.clip(np.searchsorted(s.t, g + 1e-9 * dt, side="right") - 1, 0, s.n_rows - 1)
        for k in log.names:
            a = s.channels[k]
            if k in hold:
                chans[k].append(a[idx])
            elif k in angles:
                chans[k].append(_wrap(np.interp(g, s.t, np.unwrap(a))))
            else:
                chans[k].append(np.interp(g, s.t, a))
        ts.append(g)
        segs.append(np.full(n, len(segs), dtype=np.int64))
    if not ts:
        raise LogError(
            f"{log.source}: no segment spans {min_rows} samples at dt={dt} "
            f"({log.n_segments} segments, {log.n_rows} rows)"
        )
    meta = dict(log.meta)
    meta["dt"] = float(dt)
    meta["resample"] = {
        "dt": float(dt), "rows_in": log.n_rows, "rows_out": int(sum(len(g) for g in ts)),
        "segments_dropped": dropped, "max_step_interpolated": max_step,
    }  # fmt: skip
    return Log(
        t=np.concatenate(ts),
        channels={k: np.concatenate(v) for k, v in chans.items()},
        units=dict(log.units),
        segment=np.concatenate(segs),
        source=log.source,
        meta=meta,
    )


@dataclass(frozen=True, eq=False)
class Dataset:
    """One-step transition pairs (x_k, u_k) -> x_{k+1} from uniform logs.

    Attributes:
        x: [K, n] states at step k.
        u: [K, m] controls applied during step k (zero-order held commands).
        x_next: [K, n] the next sample of the same segment (time t + dt).
        segment: [K] int segment id of each pair, nondecreasing (a pair never spans a break).
        t: [K] time of x (seconds), increasing within a segment (it may restart across one).
        state_names: n names; control_names: m names.
        dt: step, seconds. source: file(s) the pairs came from.
        units: channel -> unit for every state and control.
        session: [K] int session id of each pair (a driving session, one per log file by
            default; empty means all 0), an index into ``sessions``.
        sessions: the session labels (at least ``max(session) + 1`` of them; default
            ``(source,)``).
    """

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    segment: np.ndarray
    t: np.ndarray
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    dt: float
    source: str = ""
    units: Mapping[str, str] = field(default_factory=dict)
    session: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sessions: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        x, u, xn = _readonly(self.x), _readonly(self.u), _readonly(self.x_next)
        seg, t = _readonly(self.segment, np.int64), _readonly(self.t)
        K = x.shape[0]
        ses = np.asarray(self.session, np.int64)
        if ses.size == 0:
            ses = np.zeros(K, np.int64)
        if ses.shape != (K,) or (K and ses.min() < 0):
            raise ValueError(f"Dataset: session {ses.shape} must be [{K}] ids >= 0")
        labels = tuple(self.sessions) or (self.source,)
        if K and int(ses.max()) >= len(labels):
            raise ValueError(f"Dataset: session ids up to {int(ses.max())}, {len(labels)} labels")
        object.__setattr__(self, "session", _readonly(ses, np.int64))
        object.__setattr__(self, "sessions", tuple(str(v) for v in labels))
        n, m = len(self.state_names), len(self.control_names)
        if x.shape != (K, n) or xn.shape != (K, n) or u.shape != (K, m):
            raise ValueError(
                f"Dataset shapes: x {x.shape}, x_next {xn.shape} must be [K, {n}], u {u.shape} "
                f"[K, {m}]"
            )
        if seg.shape != (K,) or t.shape != (K,):
            raise ValueError(f"Dataset: segment {seg.shape} and t {t.shape} must be [{K}]")
        if K and np.any(np.diff(seg) < 0):
            raise ValueError("Dataset: segment ids must be nondecreasing")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"Dataset: dt must be positive, got {self.dt}")
        for a in (x, u, xn):
            if not np.all(np.isfinite(a)):
                raise ValueError("Dataset: non-finite values")
        for name, a in (("x", x), ("u", u), ("x_next", xn), ("segment", seg), ("t", t)):
            object.__setattr__(self, name, a)
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "control_names", tuple(self.control_names))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "units", MappingProxyType(dict(self.units)))

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def n_segments(self) -> int:
        """Number of distinct segments."""
        return len(np.unique(self.segment))

    def take(self, idx: np.ndarray) -> Dataset:
        """The pairs at ``idx`` [K'] (bool mask or indices, kept in order)."""
        return dataclasses.replace(
            self, x=self.x[idx], u=self.u[idx], x_next=self.x_next[idx],
            segment=self.segment[idx], t=self.t[idx], session=self.session[idx],
        )  # fmt: skip

    def session_of(self, label: str) -> np.ndarray:
        """``[K]`` True for the pairs of the session labelled ``label``."""
        if label not in self.sessions:
            raise LogError(f"no session {label!r}; the dataset has {list(self.sessions)}")
        return self.session == self.sessions.index(label)

    @staticmethod
    def concatenate(parts: Sequence[Dataset]) -> Dataset:
        """Join datasets with the same names and dt; segment ids renumbered to stay distinct."""
        if not parts:
            raise LogError("Dataset.concatenate: no datasets")
        p0 = parts[0]
        for p in parts[1:]:
            if (p.state_names, p.control_names) != (p0.state_names, p0.control_names) or not (
                math.isclose(p.dt, p0.dt, rel_tol=1e-9)
            ):
                raise LogError(
                    f"Dataset.concatenate: {p.source} has names/dt {p.state_names} "
                    f"{p.control_names} {p.dt}, {p0.source} has {p0.state_names} "
                    f"{p0.control_names} {p0.dt}"
                )
        segs, off = [], 0
        labels: list[str] = []
        sess = []
        for p in parts:
            segs.append(p.segment + off)
            off += int(p.segment.max()) + 1 if len(p) else 0
            ids = []
            for lab in p.sessions:
                if lab not in labels:
                    labels.append(lab)
                ids.append(labels.index(lab))
            sess.append(np.asarray(ids, np.int64)[p.session])
        return Dataset(
            x=np.concatenate([p.x for p in parts]), u=np.concatenate([p.u for p in parts]),
            x_next=np.concatenate([p.x_next for p in parts]), segment=np.concatenate(segs),
            t=np.concatenate([p.t for p in parts]), state_names=p0.state_names,
            control_names=p0.control_names, dt=p0.dt,
            source=";".join(p.source for p in parts), units=dict(p0.units),
            session=np.concatenate(sess), sessions=tuple(labels),
        )  # fmt: skip


@dataclass(frozen=True)
class DatasetSpec:
    """Which channels a vehicle's model uses and at what step."""

    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    dt: float

    def __post_init__(self) -> None:
        if not self.state_names or not self.control_names:
            raise ValueError("DatasetSpec: state_names and control_names must be non-empty")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"DatasetSpec: dt must be positive, got {self.dt}")


def to_dataset(
    log: Log,
    state_names: Sequence[str],
    control_names: Sequence[str],
    *,
    dt: float | None = None,
) -> Dataset:
    """Pairs (x_k, u_k) -> x_{k+1} from a uniform log; a pair never spans a segment break.

    Args:
        log: [T] log on a uniform clock (from :func:`resample`; its ``meta["dt"]`` is used
            when ``dt`` is None).
        state_names: n channels forming x; control_names: m channels forming u.

    Returns:
        :class:`Dataset` with K = T - S pairs (S segments), in time order.

    Raises:
        LogError: missing channels (named, with what the log has), unknown dt, a segment not
            uniform at dt, non-finite values.
    """
    missing = [c for c in (*state_names, *control_names) if c not in log.channels]
    if missing:
        raise LogError(
            f"{log.source}: missing channel(s) {missing} for the dataset; log has "
            f"{list(log.names)} ({log.n_rows} rows)"
        )
    dt = dt if dt is not None else log.meta.get("dt")
    if dt is None:
        raise LogError(f"{log.source}: log is not known to be uniform: resample(log, dt) first")
    dt = float(dt)
    same = np.diff(log.segment) == 0
    steps = np.diff(log.t)[same]
    off = np.abs(steps - dt) > 1e-6 * max(dt, 1.0)
    if np.any(off):
        raise LogError(
            f"{log.source}: {int(off.sum())} of {steps.size} steps are not dt={dt} "
            f"(e.g. {steps[off][:3]}); resample(log, dt) first"
        )
    X = np.column_stack([log.channels[c] for c in state_names])
    U = np.column_stack([log.channels[c] for c in control_names])
    bad = ~np.isfinite(np.column_stack([X, U])).all(axis=1)
    if np.any(bad):
        raise LogError(f"{log.source}: {int(bad.sum())} rows with non-finite values")
    k = np.flatnonzero(same)
    return Dataset(
        x=X[k], u=U[k], x_next=X[k + 1], segment=log.segment[k], t=log.t[k],
        state_names=tuple(state_names), control_names=tuple(control_names), dt=dt,
        source=log.source,
        units={c: log.units[c] for c in (*state_names, *control_names)},
    )  # fmt: skip


#: the meta keys of a log read from several files (a reader that finds a companion file)
_COMPANION_KEYS = ("odom_file", "cmd_file")


def _check_read_once(path: Path, meta: Mapping[str, Any], read_from: dict[Path, Path]) -> None:
    """LogError when the log of ``path`` was read from a file an earlier path's log already
    read (e.g. a command stream named beside the odometry file it is paired with): the same
    session twice would weigh it double in training and leak it across a validation split.
    Records the files of this log in ``read_from``."""
    files = {path.resolve()} | {Path(meta[k]).resolve() for k in _COMPANION_KEYS if k in meta}
    for f in sorted(files):
        if f in read_from:
            raise LogError(
                f"{path}: its log reads {f.name}, which {read_from[f]} already read (format "
                f"{meta.get('format', '?')!r} pairs the streams of one session from either "
                "file): name each session once"
            )
    for f in files:
        read_from[f] = path


def load_dataset(
    paths: str | Path | Sequence[str | Path],
    format: str = "auto",
    state_names: Sequence[str] | None = None,
    control_names: Sequence[str] | None = None,
    dt: float | None = None,
    *,
    mapping: Mapping[str, str] | None = None,
    progress: bool = False,
    labels: Sequence[str] | None = None,
    layout: Callable[[Path], tuple[str, Mapping[str, str] | None, dict[str, Any]]] | None = None,
    **options: Any,
) -> tuple[Dataset, list[CleaningReport]]:
    """Read, clean, resample to ``dt`` and pair several files into one :class:`Dataset`.

    Args:
        paths: one path or several (all in ``format``; ``"auto"`` detects each).
        state_names, control_names, dt: the model's channels and step (a vehicle's
            ``VehicleDef.dataset_spec``).
        mapping, **options: passed to :func:`read_log` (cleaning options included).
        progress: show a rich progress bar over the files.
        labels: one session label per path (files with the same label form one session);
            default: each file's name without its suffix.
        layout: per file, ``(format, mapping, reader options)`` to read it with, instead of
            ``format``, ``mapping`` and the reader options among ``options`` (files of several
            layouts in one dataset); the cleaning options among ``options`` still apply.

    Each file's median row spacing is checked against ``dt`` (:func:`check_spacing`).

    Returns:
        (dataset, reports): pairs from all files (segments renumbered, ``source`` lists the
        files, ``session``/``sessions`` the labels) and one :class:`CleaningReport` per file
        with ``resampled`` filled in.
    """
    if state_names is None or control_names is None or dt is None:
        raise LogError(
            "load_dataset: give state_names, control_names and dt (a vehicle's dataset_spec)"
        )
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise LogError("load_dataset: no paths given")
    if labels is None:
        labels = [Path(p).stem for p in paths]
    labels = [str(v) for v in labels]
    if len(labels) != len(paths):
        raise LogError(f"load_dataset: {len(labels)} labels for {len(paths)} paths")
    parts, reports = [], []
    it: Any = paths
    prog = None
    if progress:
        from rich.progress import Progress

        prog = Progress(transient=True)
        prog.start()
        it = prog.track(paths, description="reading logs")
    read_from: dict[Path, Path] = {}  # every file a log was read from -> the path named
    try:
        for p in it:
            if layout is None:
                log, rep = read_log(p, format, mapping=mapping, **options)
            else:
                fmt, mp, opts = layout(Path(p))
                cl = {k: v for k, v in options.items() if k in _CLEANING_KEYS}
                log, rep = read_log(p, fmt, mapping=mp, **opts, **cl)
            _check_read_once(Path(p), log.meta, read_from)
            check_spacing(log, dt)
            sel = list(dict.fromkeys((*state_names, *control_names)))
            u = resample(log.select(sel), dt)
            ds = to_dataset(u, state_names, control_names)
            parts.append(dataclasses.replace(ds, sessions=(labels[len(parts)],)))
            info = u.meta["resample"]
            reports.append(
                dataclasses.replace(
                    rep,
                    resampled={
                        "dt": dt,
                        "rows": info["rows_out"],
                        "pairs": len(ds),
                        "segments": u.n_segments,
                        "segments_dropped": info["segments_dropped"],
                    },
                )
            )
    finally:
        if prog is not None:
            prog.stop()
    return Dataset.concatenate(parts), reports
