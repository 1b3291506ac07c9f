"""Tests for nnilqr.logs: readers of every format, cleaning counts, resampling, pairing."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nnilqr import logs
from nnilqr.logs import (
    DUPLICATE_BLOCK_ROWS,
    FORMATS,
    PLAUSIBLE_BOUNDS,
    CleaningOptions,
    CleaningReport,
    Dataset,
    Log,
    LogError,
    detect_format,
    load_dataset,
    read_log,
    read_parquet,
    reports_table,
    resample,
    to_dataset,
    write_parquet,
)
from nnilqr.vehicles import get as get_vehicle

WARTHOG = get_vehicle("warthog").dataset_spec
GEM = get_vehicle("gem").dataset_spec

# ----------------------------------------------------------------------------------------------
# helpers / synthetic fixtures
# ----------------------------------------------------------------------------------------------


def write_csv(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def fmt_row(*vals: float) -> str:
    return ",".join(repr(float(v)) for v in vals)


def check_accounting(rep: CleaningReport, log: Log) -> None:
    assert rep.rows_kept == log.n_rows
    assert rep.rows_read == rep.rows_kept + sum(rep.removed.values())
    assert rep.segments == log.n_segments


GENERIC_MAP = {"v": "speed", "w": "yaw", "v_cmd": "vc", "w_cmd": "wc"}


def generic_rows(t: np.ndarray) -> list[str]:
    return [fmt_row(tt, 1.0 + 0.1 * tt, 0.01 * tt, 1.0, 0.0) for tt in t]


# ----------------------------------------------------------------------------------------------
# Log and options
# ----------------------------------------------------------------------------------------------


def small_log(n: int = 6, seg: list[int] | None = None) -> Log:
    t = np.arange(n) * 0.1
    return Log(
        t=t,
        channels={"v": t * 2.0, "v_cmd": np.ones(n)},
        units={"v": "m/s", "v_cmd": "m/s"},
        segment=np.array(seg if seg is not None else [0] * n),
        source="mem",
        meta={"k": 1},
    )


def test_log_accessors_and_segments() -> None:
    log = small_log(6, [0, 0, 0, 1, 1, 1])
    assert log.names == ("v", "v_cmd") and log.n_rows == 6 and len(log) == 6
    assert np.array_equal(log["v"], np.arange(6) * 0.2)
    assert np.array_equal(log["t"], log.t)
    segs = list(log.segments())
    assert [s.n_rows for s in segs] == [3, 3]
    assert np.all(segs[1].segment == 0) and segs[1].t[0] == pytest.approx(0.3)
    assert log.select(["v"]).names == ("v",)
    with pytest.raises(LogError, match=r"missing channel\(s\) \['steer'\]"):
        log.select(["v", "steer"])
    with pytest.raises(KeyError, match="no channel 'w'"):
        log["w"]
    with pytest.raises(ValueError, match="read-only"):
        log["v"][0] = 5.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"segment": np.array([0, 0, 2, 2])}, "contiguous"),
        ({"segment": np.array([1, 1, 1, 1])}, "contiguous"),
        ({"t": np.array([0.0, 0.1, 0.1, 0.2])}, "not increasing"),
        ({"units": {}}, "no unit"),
        ({"channels": {"v": np.zeros(3)}}, "shape"),
    ],
)
def test_log_validation(kwargs: dict, match: str) -> None:
    base = {
        "t": np.arange(4) * 0.1,
        "channels": {"v": np.zeros(4)},
        "units": {"v": "m/s"},
        "segment": np.zeros(4, int),
    }
    base.update(kwargs)
    with pytest.raises(LogError, match=match):
        Log(**base)


def test_time_may_restart_across_segments() -> None:
    log = Log(
        t=np.array([0.0, 0.1, 0.0, 0.1]),
        channels={"v": np.zeros(4)},
        units={"v": "m/s"},
        segment=np.array([0, 0, 1, 1]),
    )
    assert log.n_segments == 2


@pytest.mark.parametrize(
    "kwargs", [{"max_gap": -1.0}, {"gap_factor": 1.0}, {"min_rows": 1}, {"reorder_window": -0.1}]
)
def test_cleaning_options_validated(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        CleaningOptions(**kwargs)


def test_report_refuses_lost_rows() -> None:
    with pytest.raises(AssertionError, match="lost track"):
        CleaningReport(file="f", format="csv", rows_read=10, rows_kept=8, duplicates=1)


# ----------------------------------------------------------------------------------------------
# generic CSV: every fault injected and counted exactly
# ----------------------------------------------------------------------------------------------


def test_generic_csv_every_fault_counted(tmp_path: Path) -> None:
    header = "time,speed,yaw,vc,wc"
    t = np.arange(30) * 0.05
    rows = generic_rows(t)
    rows[3] = fmt_row(t[3], math.nan, 0.0, 1.0, 0.0)  # NaN in speed
    rows[5] = fmt_row(t[5], 1.0, math.inf, 1.0, math.nan)  # two bad values, one row
    rows.insert(8, rows[7])  # exact duplicate row
    rows.insert(11, fmt_row(t[9], 9.0, 9.0, 9.0, 9.0))  # same time, other values -> zero_dt
    rows.insert(15, "1.0,2.0,3.0")  # malformed: too few fields (starts a segment)
    rows.insert(16, "0.7,abc,0,1,0")  # malformed: text (starts a segment)
    rows.insert(20, header)  # repeated header: a file restart
    # after the restart time goes backwards, then a 1 s gap, then a 3-row tail (too short)
    rows += generic_rows(0.5 + np.arange(12) * 0.05)
    rows += generic_rows(2.5 + np.arange(3) * 0.05)
    rows += [""]  # a blank line is not a row
    path = write_csv(tmp_path / "faults.csv", header, rows)
    log, rep = read_log(path, "csv", mapping=GENERIC_MAP, time="time")
    check_accounting(rep, log)
    assert rep.rows_read == 30 + 1 + 1 + 2 + 1 + 12 + 3
    assert rep.malformed_lines == 2
    assert rep.repeated_headers == 1
    assert rep.nonfinite_rows == 2
    assert dict(rep.nonfinite) == {"v": 1, "w": 1, "w_cmd": 1}
    assert rep.duplicates == 1
    assert rep.time_faults["zero_dt"] == 1
    assert rep.time_faults["backwards"] == 1
    assert rep.time_faults["gaps"] == 1
    # short: the 3 rows between the malformed lines and the header, and the 3-row tail
    assert rep.short_segments == 2 and rep.short_segment_rows == 6
    assert rep.segments == log.n_segments == 3
    assert rep.time_source == "column 'time'"
    # nothing fabricated: kept v values are the generator's, never the zero_dt row's 9.0
    assert not np.any(log["v"] == 9.0)
    for s in log.segments():
        assert np.all(np.diff(s.t) > 0)
    assert log.units["v"] == "m/s" and log.units["w"] == "rad/s"


def test_backward_time_without_reorder_breaks_segment(tmp_path: Path) -> None:
    t = np.concatenate([np.arange(20) * 0.05, 0.3 + np.arange(20) * 0.05])
    path = write_csv(tmp_path / "back.csv", "time,speed,yaw,vc,wc", generic_rows(t))
    log, rep = read_log(path, "csv", mapping=GENERIC_MAP, time="time")
    assert rep.time_faults["backwards"] == 1 and log.n_segments == 2
    # with a reorder window big enough the same rows are sorted into one segment instead
    log2, rep2 = read_log(path, "csv", mapping=GENERIC_MAP, time="time", reorder_window=1.0)
    assert rep2.time_faults["backwards"] == 0 and rep2.time_faults["reordered"] > 0
    assert np.all(np.diff(log2.t[log2.segment == 0]) > 0)
    check_accounting(rep2, log2)


def test_generic_csv_time_units_scale_and_row_dt(tmp_path: Path) -> None:
    t_ns = (np.arange(20) * 50_000_000).astype(np.int64)
    rows = [f"{tt},{i * 3.6}" for i, tt in enumerate(t_ns)]
    path = write_csv(tmp_path / "ns.csv", "stamp,kmh", rows)
    log, _ = read_log(
        path, mapping={"v": "kmh"}, time="stamp", time_unit="ns", scale={"v": 1 / 3.6}
    )
    assert np.allclose(np.diff(log.t), 0.05)
    assert np.allclose(log["v"], np.arange(20))
    log2, rep2 = read_log(path, "csv", mapping={"v": "kmh"}, row_dt=0.1)
    assert np.allclose(log2.t, np.arange(20) * 0.1) and "row index" in rep2.time_source


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mapping": None}, "needs mapping"),
        ({"mapping": {"v": "nope"}, "time": "time"}, r"missing column\(s\) \['nope'\]"),
        ({"mapping": {"v": "speed"}}, "exactly one of time"),
        ({"mapping": {"v": "speed"}, "time": "time", "time_unit": "h"}, "time_unit"),
        ({"mapping": {"speedo": "speed"}, "time": "time"}, "not canonical"),
        ({"mapping": {"v": "speed"}, "time": "time", "bogus": 1}, r"unknown option\(s\)"),
        ({"mapping": {"v": "speed", "w": "speed"}, "time": "time"},
         r"g.csv: channels \['v', 'w'\] are all mapped to column 'speed'"),
    ],
)  # fmt: skip
def test_generic_csv_bad_arguments(tmp_path: Path, kwargs: dict, match: str) -> None:
    path = write_csv(tmp_path / "g.csv", "time,speed,yaw,vc,wc", generic_rows(np.arange(5) * 0.1))
    with pytest.raises(LogError, match=match):
        read_log(path, "csv", **kwargs)


def test_generic_csv_a_column_named_twice_is_refused(tmp_path: Path) -> None:
    path = write_csv(
        tmp_path / "d.csv", "time,speed,speed,vc,wc", generic_rows(np.arange(40) * 0.1)
    )
    with pytest.raises(LogError, match=r"d.csv: column\(s\) \['speed'\] appear more than once"):
        read_log(path, "csv", mapping={"v": "speed"}, time="time")
    log, _ = read_log(path, "csv", mapping={"v": "vc"}, time="time")  # one not used: fine
    assert len(log.t) == 40


def test_unusable_files_raise_logerror(tmp_path: Path) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(LogError, match="empty"):
        read_log(empty)
    with pytest.raises(LogError, match="no such file"):
        read_log(tmp_path / "missing.csv")
    unknown = write_csv(tmp_path / "u.csv", "a,b", ["1,2"])
    with pytest.raises(LogError, match="unknown log layout"):
        read_log(unknown)
    with pytest.raises(LogError, match="unknown format 'nope'"):
        read_log(unknown, "nope")
    allnan = write_csv(tmp_path / "n.csv", "time,speed", [f"{i},nan" for i in range(20)])
    with pytest.raises(LogError, match=r"nothing left after cleaning.*nonfinite.: 20"):
        read_log(allnan, mapping={"v": "speed"}, time="time")


# ----------------------------------------------------------------------------------------------
# named formats on synthetic files
# ----------------------------------------------------------------------------------------------

PAIRED_HEADER = "v_c,w_c,v,w,v_out,w_out,dt"


def paired_rows(v: np.ndarray, dt: np.ndarray, vc: np.ndarray) -> list[str]:
    return [
        fmt_row(vc[k], 0.1, v[k], 0.01 * v[k], v[k + 1], 0.01 * v[k + 1], dt[k])
        for k in range(len(dt))
    ]


def odom_value(t: np.ndarray) -> np.ndarray:
    """A curved speed profile: linear interpolation between samples would not reproduce it."""
    return 1.0 + t + 0.3 * np.sin(7.0 * t)


def test_warthog_paired_keeps_row_order_and_breaks_at_faults(tmp_path: Path) -> None:
    # odometry samples j at stamps 0.05 j; the synchronizer emits them in the order `js`: sample
    # 10 is skipped (dt 0.1: a real gap), and 20 comes after 21 (dt 0.1, -0.05, 0.15: the real
    # file's pattern); the last in-row stamp steps carry +-0.2 ms jitter (within tolerance)
    js = np.array([*range(10), *range(11, 20), 21, 20, *range(22, 41)])
    ts = 0.05 * js
    rng = np.random.default_rng(3)
    dt = np.diff(ts) + rng.uniform(-2e-4, 2e-4, len(js) - 1)
    v, vc = odom_value(ts), 2.0 + ts  # each command was matched to its row's odometry sample
    rows = paired_rows(v, dt, vc)
    rows.insert(35, rows[34])  # a repeated row
    rows.insert(37, "0.0,0.0,1.0,1.0,1.0" + PAIRED_HEADER)  # data line glued to a header
    rows.insert(38, PAIRED_HEADER)  # file restart
    path = write_csv(tmp_path / "paired.csv", PAIRED_HEADER, rows)
    assert detect_format(path) == "warthog-paired"
    log, rep = read_log(path)
    check_accounting(rep, log)
    assert rep.format == "warthog-paired"
    assert rep.duplicates == 1 and rep.malformed_lines == 1 and rep.repeated_headers == 1
    tf = rep.time_faults
    assert tf["reordered"] == 0 and tf["backwards"] == 0  # nothing re-sorted
    assert tf["dt_negative"] == 1 and tf["dt_gap"] == 3 and tf["dt_off_step"] == 0
    # js[19]=21 -> 20 (dt -0.05) and js[20]=20 -> 22 (0.1) start and end no one-step pair
    assert rep.dropouts == {"outside_step_pairs": 2}
    assert rep.flags["chain_breaks"] == 0
    # chunk ends: the rows of samples 36 (before the glued line) and 39 (end of file)
    assert rep.flags["no_next_row"] == 2
    ds, _ = load_dataset(path, "warthog-paired", *vars(WARTHOG).values())
    # segments (samples): 0..9 | 11..19 | 22..36 | 37..39
    assert ds.n_segments == 4 and len(ds) == 9 + 8 + 14 + 2
    # every pair is the file's own pair (x_k, u_k) -> x_{k+1}: no interpolation, no reordering
    k = np.array([int(np.flatnonzero(v == x)[0]) for x in ds.x[:, 0]])
    assert np.all(js[k + 1] - js[k] == 1)  # one odometry step each
    assert np.array_equal(ds.x_next[:, 0], v[k + 1]) and np.array_equal(ds.u[:, 0], vc[k])
    assert np.array_equal(ds.x[:, 1], 0.01 * v[k]) and np.all(np.diff(k) > 0)  # file order
    assert not np.isin(k, [9, 18, 19, 20]).any()  # rows with dt 0.1, 0.1, -0.05, 0.15
    assert np.all(np.diff(ds.t)[np.diff(ds.segment) == 0] > 0)


def test_warthog_paired_chain_break_and_bad_dt(tmp_path: Path) -> None:
    v = 1.0 + np.arange(31) * 0.01
    rows = paired_rows(v, np.full(30, 0.05), np.ones(31))
    parts = rows[12].split(",")
    parts[4] = "7.0"  # v_out no longer equals the next row's v
    rows[12] = ",".join(parts)
    parts = rows[20].split(",")
    parts[6] = "nan"
    rows[20] = ",".join(parts)
    path = write_csv(tmp_path / "chain.csv", PAIRED_HEADER, rows)
    log, rep = read_log(path, "warthog-paired", min_rows=3)
    check_accounting(rep, log)
    assert rep.flags["chain_breaks"] == 1
    assert rep.nonfinite["dt"] == 1 and rep.nonfinite_rows == 1
    assert rep.flags["no_next_row"] == 2  # row 19 (before the removed row) and the last row
    # rows 0..12 | 13..19 | 21..29: a broken or unknown pair ends its segment at its own row
    assert [s.n_rows for s in log.segments()] == [13, 7, 9]
    assert rep.dropouts == {}


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    steps=st.lists(st.sampled_from([1, 1, 1, 1, 2, 3, -1, 0]), min_size=1, max_size=40),
    jitter=st.floats(-0.005, 0.005),
)
def test_warthog_paired_pairs_are_file_steps(
    tmp_path: Path, steps: list[int], jitter: float
) -> None:
    # odometry sample index advances by `steps` per row (2, 3: skipped samples; -1: an older
    # sample; 0: the same stamp); only +1 rows may become pairs, and only in file order
    js = np.concatenate([[0], np.cumsum(steps)])
    ts = 0.05 * js
    v = 1.0 + np.arange(len(js)) * 0.01  # distinct per row
    dt = np.diff(ts) + jitter * (np.asarray(steps) == 1)
    path = write_csv(tmp_path / "h.csv", PAIRED_HEADER, paired_rows(v, dt, v + 1.0))
    ok = np.asarray(steps) == 1
    ok[-1] = False  # the last row's v_out is no row's v: its pair cannot be kept
    if not ok.any():
        with pytest.raises(LogError, match=r"nothing left|no row of"):
            read_log(path, "warthog-paired")
        return
    log, rep = read_log(path, "warthog-paired")
    check_accounting(rep, log)
    assert rep.time_faults["dt_negative"] == steps.count(-1)
    assert rep.time_faults["dt_zero"] == steps.count(0)
    assert rep.time_faults["dt_gap"] == sum(s > 1 for s in steps)
    ds = to_dataset(resample(log, 0.05), ("v", "w"), ("v_cmd", "w_cmd"))
    k = np.round((ds.x[:, 0] - 1.0) / 0.01).astype(int)
    assert np.array_equal(k, np.flatnonzero(ok))  # exactly the one-step rows, in order
    assert np.array_equal(ds.x_next[:, 0], v[k + 1]) and np.array_equal(ds.u[:, 0], v[k] + 1.0)
    assert np.array_equal(np.diff(ds.segment) == 0, np.diff(k) == 1)


@pytest.mark.parametrize(
    ("opts", "match"),
    [
        ({"step_tol": 0.5}, "step_tol"),
        ({"step": -0.05}, "step"),
        ({"chain_tol": -1.0}, "chain_tol"),
        ({"chain_tol": "x"}, "chain_tol"),
        ({"row_dt": 0.05}, "unknown option"),
    ],
)
def test_warthog_paired_bad_options(tmp_path: Path, opts: dict, match: str) -> None:
    v = 1.0 + np.arange(6) * 0.01
    path = write_csv(tmp_path / "p.csv", PAIRED_HEADER, paired_rows(v, np.full(5, 0.05), v))
    with pytest.raises(LogError, match=match):
        read_log(path, "warthog-paired", **opts)


def test_warthog_paired_other_logger_rate(tmp_path: Path) -> None:
    v = 1.0 + np.arange(21) * 0.01
    path = write_csv(tmp_path / "p10.csv", PAIRED_HEADER, paired_rows(v, np.full(20, 0.1), v))
    with pytest.raises(LogError, match=r"p10.csv: no row of 20 .*\(median dt 0.1 s\).*step=0.1"):
        read_log(path, "warthog-paired")
    log, rep = read_log(path, "warthog-paired", step=0.1)
    check_accounting(rep, log)
    assert log.n_rows == 20 and np.allclose(np.diff(log.t), 0.1)  # the last row has no next


def write_streams(tmp_path: Path, gap: bool = True) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    to = 1_600_000_000.0 + np.arange(100) * 0.05
    tc = 1_600_000_000.02 + np.arange(60) * 0.0625
    vc = np.arange(60) * 0.1
    if gap:  # commands stop for 1 s in the middle
        keep = (tc < to[0] + 1.5) | (tc > to[0] + 2.5)
        tc, vc = tc[keep], vc[keep]
    odom = write_csv(tmp_path / "run_odom__x.csv", "v,w,t", [fmt_row(0.5, 0.1, t) for t in to])
    cmd = write_csv(
        tmp_path / "run_cmd__x.csv",
        "v_c,w_c,t_c",
        [fmt_row(a, -a, t) for a, t in zip(vc, tc, strict=True)],
    )
    return odom, cmd, tc, vc


def test_warthog_streams_zero_order_hold(tmp_path: Path) -> None:
    odom, cmd, tc, vc = write_streams(tmp_path)
    assert detect_format(odom) == detect_format(cmd) == "warthog-streams"
    log, rep = read_log(odom)
    check_accounting(rep, log)
    for t, v in zip(log.t, log["v_cmd"], strict=True):
        i = np.searchsorted(tc, t, side="right") - 1
        assert v == pytest.approx(vc[i])  # the last command at or before the odom stamp
    # first odom sample precedes every command; the 1 s command gap is stale beyond 0.5 s
    stale = rep.dropouts["no_command"]
    assert stale >= 1 + 8
    assert log.n_segments == 2
    # the same pair read from the cmd file, and with cmd= given explicitly
    log2, _ = read_log(cmd)
    assert np.array_equal(log2.t, log.t) and log2.meta["odom_file"] == str(odom)
    assert all(np.array_equal(log2[c], log[c]) for c in log.names)
    log3, _ = read_log(odom, "warthog-streams", cmd=cmd)
    assert np.array_equal(log3["v_cmd"], log["v_cmd"])
    lone = write_csv(tmp_path / "lone_odom.csv", "v,w,t", ["0,0,1", "0,0,2"])
    with pytest.raises(LogError, match="no cmd file found"):
        read_log(lone)


def test_a_session_named_by_both_of_its_stream_files_is_refused(tmp_path: Path) -> None:
    """Either stream file reads the whole session: naming both (or one twice) would weigh it
    double and leak it across a validation split, so load_dataset refuses, naming both."""
    odom, cmd, _, _ = write_streams(tmp_path)
    names, controls, dt = WARTHOG.state_names, WARTHOG.control_names, WARTHOG.dt
    one, _ = load_dataset([odom], "auto", names, controls, dt)
    for paths in ([odom, cmd], [cmd, odom], [odom, odom]):
        with pytest.raises(LogError, match=r"already read .* name each session once") as err:
            load_dataset(paths, "auto", names, controls, dt)
        assert str(paths[0]) in str(err.value) and paths[1].name in str(err.value)
    assert len(one) > 0


RELLIS_HEADER = "x,y,th,vel,w,v_cmd,w_cmd"


def test_warthog_rellis_dropouts_duplicates_time(tmp_path: Path) -> None:
    n = 40
    x = 741000.0 + np.arange(n) * 0.12 + np.sin(np.arange(n)) * 1e-3
    rows = [fmt_row(x[k], 3391000.0 + 0.01 * k, 0.2, 2.0, 0.1, 2.1, 0.5) for k in range(n)]
    rows[10] = fmt_row(166021.4, 0.0, 0.2, 2.0, 0.1, 2.1, 0.5)  # GPS dropout
    rows[20] = fmt_row(x[20] + 30.0, 3391000.2, 0.2, 2.0, 0.1, 2.1, 0.5)  # isolated spike
    rows.insert(30, rows[29])  # re-emitted row
    path = write_csv(tmp_path / "rellis.csv", RELLIS_HEADER, rows)
    assert detect_format(path) == "warthog-rellis"
    log, rep = read_log(path, min_rows=3)
    check_accounting(rep, log)
    assert rep.dropouts["gps_dropout"] == 2 and rep.duplicates == 1
    assert log.n_segments == 3  # a dropout breaks the segment
    steps = np.diff(log.t)[np.diff(log.segment) == 0] / 0.06
    assert np.allclose(steps, np.round(steps)) and set(np.round(steps)) == {1.0, 2.0}
    assert log.t[0] == 0.0 and log.units["x"] == "m"
    log2, _ = read_log(path, row_dt=0.1, min_rows=3)
    assert np.allclose(log2.t, log.t / 0.06 * 0.1)


GEM_HEADER = "x,y,theta,vel,accel,steer,omega,break"


def gem_file(tmp_path: Path, steer: np.ndarray, name: str = "gem.csv") -> Path:
    n = len(steer)
    rows = [
        fmt_row(30.62 + 1e-6 * (k // 6), -96.33, 0, 0.1 * k, 0.3, steer[k], 0.2 + 1e-4 * k, 0.0)
        for k in range(n)
    ]
    return write_csv(tmp_path / name, GEM_HEADER, rows)


def test_gem_tamu_channels_and_steering(tmp_path: Path) -> None:
    n = 60
    dt = 1 / 30
    steer_wheel = 3.0 * np.arange(n) * dt  # a ramp: 3 rad/s at the steering wheel
    path = gem_file(tmp_path, steer_wheel)
    assert detect_format(path) == "gem-tamu"
    for smooth in (1, 7):
        log, rep = read_log(path, steering_ratio=15.0, steer_smooth=smooth)
        check_accounting(rep, log)
        assert rep.dropouts["steer_rate_edge"] == 2  # first and last row have no difference
        assert np.allclose(log["w"], -(0.2 + 1e-4 * np.arange(1, n - 1)))  # sign flipped
        assert np.allclose(log["steer"], steer_wheel[1:-1] / 15.0)  # a ramp survives smoothing
        assert np.allclose(log["steer_rate"], 3.0 / 15.0)
        assert np.allclose(log["steer_rate_cmd"], 3.0 / 15.0)
        assert np.allclose(np.diff(log.t), dt)
        assert log.units["steer_rate"] == "rad/s" and log.units["lat"] == "deg"
    # definition: steer_rate[k+1] == steer_rate_cmd[k] on any signal
    rng = np.random.default_rng(0)
    log, _ = read_log(gem_file(tmp_path, rng.normal(size=n).cumsum(), "g2.csv"))
    assert np.allclose(log["steer_rate"][1:], log["steer_rate_cmd"][:-1])
    s = log["steer"]
    assert np.allclose(log["steer_rate_cmd"][:-1], np.diff(s) / dt)
    with pytest.raises(LogError, match="steer_smooth"):
        read_log(path, steer_smooth=4)
    with pytest.raises(LogError, match="steering_ratio"):
        read_log(path, steering_ratio=-1)
    # a speed column that is NaN throughout: every row removed, said so
    text = path.read_text().splitlines()
    rows = [ln.split(",") for ln in text[1:]]
    for r in rows:
        r[3] = "nan"
    bad = write_csv(tmp_path / "nan_vel.csv", text[0], [",".join(r) for r in rows])
    with pytest.raises(LogError, match=r"nan_vel.csv: nothing left after cleaning .*nonfinite"):
        read_log(bad)


def test_gem_tamu_pairs(tmp_path: Path) -> None:
    v = np.concatenate([np.zeros(10), np.linspace(0, 3, 20)])
    rows = [fmt_row(v[k], 0.209, 0.0, v[k + 1]) for k in range(len(v) - 1)]
    path = write_csv(tmp_path / "mod.csv", "vx,pedal_c,brake_c,v_out", rows)
    assert detect_format(path) == "gem-tamu-pairs"
    log, rep = read_log(path)
    check_accounting(rep, log)
    assert rep.duplicates == 0  # standing still is not a duplicate here
    assert log.n_rows == len(v) - 1 and rep.flags["chain_breaks"] == 0


def slip_file(tmp_path: Path, windows: int = 3, steps: int = 40) -> Path:
    cols = []
    for name in ("cmd_left", "cmd_right", "icp_vel_x", "icp_vel_yaw", "left_wheel_vel"):
        cols += [f"{name}_{i}" for i in range(steps)]
    header = ",".join(["calib_step", *cols])
    rows = []
    for wdw in range(windows):
        vals = [wdw]
        vals += [1.0 + wdw] * steps + [2.0 + wdw] * steps  # wheel speeds rad/s
        vals += [0.4 + 0.001 * i for i in range(steps)] + [0.05] * steps + [1.1] * steps
        rows.append(fmt_row(*vals))
    return write_csv(tmp_path / "x__slip_dataset_all__y.csv", header, rows)


def test_drive_slip_windows(tmp_path: Path) -> None:
    path = slip_file(tmp_path)
    assert detect_format(path) == "drive-slip"
    log, rep = read_log(path)
    check_accounting(rep, log)
    assert rep.rows_read == 120 and rep.samples_per_line == 40
    assert log.n_segments == 3 and log.n_rows == 120
    seg1 = log["v_cmd"][log.segment == 1]
    assert np.allclose(seg1, 0.3 * (2.0 + 3.0) / 2.0)
    assert np.allclose(log["w_cmd"][log.segment == 1], 0.3 * (3.0 - 2.0) / 1.08)
    assert np.allclose(log["v"][log.segment == 0], 0.4 + 0.001 * np.arange(40))
    assert np.allclose(np.diff(log.t[log.segment == 2]), 0.05)
    # a malformed window line counts 40 samples
    text = path.read_text().splitlines()
    text.insert(2, "1,2,3")
    path.write_text("\n".join(text) + "\n")
    log, rep = read_log(path)
    assert rep.malformed_lines == 1 and rep.rows_read == 160 and rep.removed["malformed"] == 40
    check_accounting(rep, log)


def test_drive_raw(tmp_path: Path) -> None:
    header = (
        "ros_time,joy_switch,calib_state,meas_left_vel,meas_right_vel,cmd_vel_x,cmd_vel_omega,"
        "icp_pos_x,icp_pos_y,icp_quat_x,icp_quat_y,icp_quat_z,icp_quat_w,imu_z"
    )
    rows = [",".join(["0.0"] * 14)]
    yaw = 0.3
    for k in range(30):
        rows.append(
            f"{1_721_000_000_000_000_000 + k * 50_000_000},False,,2.0,3.0,0.5,0.1,"
            f"{k * 0.1},0.0,0.0,0.0,{math.sin(yaw / 2)},{math.cos(yaw / 2)},0.2"
        )
    path = write_csv(tmp_path / "w__raw_dataframe__z.csv", header, rows)
    assert detect_format(path) == "drive-raw"
    log, rep = read_log(path)
    check_accounting(rep, log)
    assert rep.dropouts["zero_row"] == 1
    assert np.allclose(np.diff(log.t), 0.05)
    assert np.allclose(log["v"], 0.3 * 2.5) and np.allclose(log["w_wheels"], 0.3 / 1.08)
    assert np.allclose(log["w"], 0.2) and np.allclose(log["heading"], yaw)


def test_iac(tmp_path: Path) -> None:
    header = (
        "# time(s),x(m),y(m),vx(m/s),vy(m/s),phi(rad),delta(rad),omega(rad/s),ax(m/s^2),"
        "deltadelta(rad/s),wheel_fl(kmph),roll(rad),throttle_ped_cmd(%),brake_ped_cmd(kPa)"
    )
    rows = [
        fmt_row(1672875115.412 + 0.04 * k, k, 0, 10.0, 0.1, 4.0, 0.01, 0.2, 0, 0, 36, 0, 50, 0)
        for k in range(20)
    ]
    path = write_csv(tmp_path / "iac.csv", header, rows)
    assert detect_format(path) == "iac"
    log, rep = read_log(path)
    check_accounting(rep, log)
    assert np.allclose(log["throttle"], 0.5) and np.allclose(log["v"], 10.0)
    assert np.allclose(log["heading"], 4.0 - 2 * np.pi)  # wrapped to (-pi, pi]
    assert log.units["brake_pressure"] == "kPa"


# ----------------------------------------------------------------------------------------------
# Parquet
# ----------------------------------------------------------------------------------------------


def test_parquet_round_trip_and_detection(tmp_path: Path) -> None:
    t = np.arange(30) * 0.05
    path = write_csv(tmp_path / "g.csv", "time,speed,yaw,vc,wc", generic_rows(t))
    log, _ = read_log(path, mapping=GENERIC_MAP, time="time", max_gap=1.0)
    log = Log(
        t=log.t, channels={**log.channels, "heading": np.linspace(-3, 3, 30)},
        units={**log.units, "heading": "rad"},
        segment=(np.arange(30) >= 15).astype(int), source=log.source,
        meta={**log.meta, "nested": {"a": [1, 2.5]}},
    )  # fmt: skip
    out = write_parquet(log, tmp_path / "log.parquet")
    back = read_parquet(out)
    assert back.equals(log)
    assert detect_format(out) == "nnilqr-parquet"
    again, rep = read_log(out)
    assert rep.format == "nnilqr-parquet" and again.n_segments == 2
    assert np.array_equal(again.t, log.t) and np.array_equal(again["heading"], log["heading"])
    with pytest.raises(LogError, match="not JSON"):
        write_parquet(Log(log.t, log.channels, log.units, log.segment, meta={"x": object()}),
                      tmp_path / "bad.parquet")  # fmt: skip
    assert logs.collected_with(out) is None, "this log names no vehicle"
    named = write_parquet(
        Log(log.t, log.channels, log.units, log.segment, meta={"vehicle": "gem"}),
        tmp_path / "gem.parquet",
    )
    assert logs.collected_with(named) == "gem"
    assert logs.collected_with(path) is None, "a CSV: not an nnilqr log"


def test_generic_parquet(tmp_path: Path) -> None:
    import pandas as pd

    df = pd.DataFrame({"time": np.arange(20) * 0.1, "speed": np.arange(20.0)})
    df.loc[4, "speed"] = np.nan
    path = tmp_path / "g.parquet"
    df.to_parquet(path)
    assert detect_format(path) == "parquet"
    log, rep = read_log(path, mapping={"v": "speed"}, time="time")
    check_accounting(rep, log)
    assert rep.nonfinite_rows == 1 and rep.format == "parquet"
    with pytest.raises(LogError, match=r"missing column\(s\) \['nope'\]"):
        read_log(path, mapping={"v": "nope"}, time="time")


# ----------------------------------------------------------------------------------------------
# ROS bags
# ----------------------------------------------------------------------------------------------


def _bag_messages(ts: object, ros1: bool) -> dict:
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Twist = T["geometry_msgs/msg/Twist"]

    def header(t: float) -> object:
        stamp = Time(sec=int(t), nanosec=round((t - int(t)) * 1e9))
        if ros1:
            return Header(seq=0, stamp=stamp, frame_id="odom")
        return Header(stamp=stamp, frame_id="odom")

    def odom(t: float, v: float, yaw: float) -> object:
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=v * t, y=1.0, z=0.0),
            orientation=Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        cov = np.zeros(36)
        return T["nav_msgs/msg/Odometry"](
            header=header(t), child_frame_id="base",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=Twist(linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.3)),
                covariance=cov,
            ),
        )  # fmt: skip

    def cmd(v: float) -> object:
        return Twist(linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=-0.2))

    def cmd_stamped(t: float, v: float) -> object:
        return T["geometry_msgs/msg/TwistStamped"](header=header(t), twist=cmd(v))

    return {"odom": odom, "cmd": cmd, "cmd_stamped": cmd_stamped, "f64": T["std_msgs/msg/Float64"]}


def write_bag(path: Path, kind: str) -> Path:
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    mk = _bag_messages(ts, ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        ser = ts.serialize_cdr
    t0 = 1000.0
    with writer:
        c_odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        stamped = kind == "mcap"  # TwistStamped in one bag, Twist in the others
        cmd_type = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
        c_cmd = writer.add_connection("/cmd_vel", cmd_type, typestore=ts)
        c_thr = writer.add_connection("/throttle", "std_msgs/msg/Float64", typestore=ts)
        for k in range(40):  # odometry at 20 Hz; receive time lags the header stamp by 7 ms
            t = t0 + 0.05 * k
            msg = mk["odom"](t, 1.0 + 0.01 * k, 0.1)
            writer.write(c_odom, int((t + 0.007) * 1e9), ser(msg, "nav_msgs/msg/Odometry"))
        for k in range(-1, 25):  # cmd_vel at ~12.5 Hz, starting before the odometry
            t = t0 + 0.08 * k
            msg = mk["cmd_stamped"](t, 0.1 * k) if stamped else mk["cmd"](0.1 * k)
            writer.write(c_cmd, int(t * 1e9), ser(msg, cmd_type))
            m = mk["f64"](data=0.01 * k)
            writer.write(c_thr, int(t * 1e9), ser(m, "std_msgs/msg/Float64"))
    return path


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "ros1"])
def test_ros_bags(tmp_path: Path, kind: str) -> None:
    path = write_bag(tmp_path / ("run.bag" if kind == "ros1" else f"run_{kind}"), kind)
    assert detect_format(path) == "ros-bag"
    log, rep = read_log(path, mapping={"throttle": "/throttle"}, min_rows=5)
    check_accounting(rep, log)
    assert rep.format == "ros-bag"
    assert np.allclose(np.diff(log.t), 0.05)  # header stamps, not the lagging receive times
    assert log.t[0] == pytest.approx(1000.0)
    assert np.allclose(log["v"], 1.0 + 0.01 * np.round((log.t - 1000.0) / 0.05))
    assert np.allclose(log["w"], 0.3) and np.allclose(log["heading"], 0.1)
    assert np.allclose(log["x"], log["v"] * log.t)
    # cmd_vel is zero-order held: the last message at or before each odometry stamp
    k = np.floor((log.t - 1000.0) / 0.08 + 1e-9)
    assert np.allclose(log["v_cmd"], 0.1 * k) and np.allclose(log["w_cmd"], -0.2)
    assert np.allclose(log["throttle"], 0.01 * k)
    # odometry after the last command (t0 + 1.92 s) is stale beyond 0.5 s: removed, counted
    assert rep.dropouts.get("no_cmd_vel", 0) == int(np.sum(1000 + 0.05 * np.arange(40) > 1002.42))
    logb, repb = read_log(path, time="bag", min_rows=5)
    assert np.allclose(logb.t[0], 1000.007) and "bag time" in repb.time_source
    with pytest.raises(LogError, match="not in bag"):
        read_log(path, mapping={"steer": "/nope"})


def test_bad_bag(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\nthis is not a bag")
    with pytest.raises(LogError, match="bag"):
        read_log(bad)


# ----------------------------------------------------------------------------------------------
# resampling and pairing
# ----------------------------------------------------------------------------------------------


def irregular_log() -> Log:
    rng = np.random.default_rng(1)
    t1 = np.cumsum(rng.uniform(0.03, 0.07, 40))
    t2 = 100.0 + np.cumsum(rng.uniform(0.03, 0.07, 30))
    t = np.concatenate([t1, t2])
    return Log(
        t=t,
        channels={
            "v": 2.0 * t + 1.0,
            "v_cmd": np.floor(t * 4.0),
            "heading": _wrapped(3.0 + 0.5 * t),
        },
        units={"v": "m/s", "v_cmd": "m/s", "heading": "rad"},
        segment=np.r_[np.zeros(40, int), np.ones(30, int)],
        source="irregular",
    )


def _wrapped(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def test_resample_interpolation_hold_and_segments() -> None:
    log = irregular_log()
    src = list(log.segments())
    out = resample(log, 0.05)
    assert out.meta["dt"] == 0.05 and out.n_segments == 2
    for seg_in, seg_out in zip(src, out.segments(), strict=True):
        assert seg_out.t[0] == seg_in.t[0] and seg_out.t[-1] <= seg_in.t[-1]
        assert np.allclose(np.diff(seg_out.t), 0.05)
        assert np.allclose(seg_out["v"], 2.0 * seg_out.t + 1.0)  # linear: exact on a line
        idx = np.searchsorted(seg_in.t, seg_out.t, side="right") - 1
        assert np.array_equal(seg_out["v_cmd"], seg_in["v_cmd"][idx])  # zero-order hold
        assert np.allclose(np.angle(np.exp(1j * (seg_out["heading"] - (3.0 + 0.5 * seg_out.t)))),
                           0.0)  # fmt: skip
        assert np.all(seg_out["heading"] <= np.pi) and np.all(seg_out["heading"] > -np.pi)
    with pytest.raises(LogError, match="dt"):
        resample(log, 0.0)


def test_pairs_never_span_segments() -> None:
    out = resample(irregular_log(), 0.05)
    ds = to_dataset(out, ["v", "heading"], ["v_cmd"])
    assert len(ds) == out.n_rows - out.n_segments
    for k in range(len(ds)):
        i = np.flatnonzero(out.t == ds.t[k])[0]
        assert out.segment[i + 1] == out.segment[i] == ds.segment[k]
        assert np.array_equal(ds.x_next[k], [out["v"][i + 1], out["heading"][i + 1]])
        assert np.array_equal(ds.u[k], [out["v_cmd"][i]])
    assert np.all(np.diff(ds.segment) >= 0) and ds.dt == 0.05
    assert ds.units["v"] == "m/s"


def test_to_dataset_errors() -> None:
    log = irregular_log()
    with pytest.raises(LogError, match="not known to be uniform"):
        to_dataset(log, ["v"], ["v_cmd"])
    with pytest.raises(LogError, match=r"not dt=0\.05"):
        to_dataset(log, ["v"], ["v_cmd"], dt=0.05)
    with pytest.raises(LogError, match=r"missing channel\(s\) \['w', 'w_cmd'\]"):
        to_dataset(resample(log, 0.05), ["v", "w"], ["v_cmd", "w_cmd"])
    with pytest.raises(ValueError, match="shapes"):
        Dataset(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 1)), np.zeros(3), np.zeros(3),
                ("a", "b"), ("u",), 0.1)  # fmt: skip


def test_load_dataset_several_files(tmp_path: Path) -> None:
    paths = []
    for i in range(2):
        t = np.arange(40) * 0.05 + 0.013 * i
        paths.append(write_csv(tmp_path / f"g{i}.csv", "time,speed,yaw,vc,wc", generic_rows(t)))
    ds, reps = load_dataset(
        paths, "csv", WARTHOG.state_names, WARTHOG.control_names, WARTHOG.dt,
        mapping=GENERIC_MAP, time="time", progress=True,
    )  # fmt: skip
    assert len(reps) == 2 and all(r.resampled["pairs"] == 39 for r in reps)
    assert len(ds) == 78 and ds.n_segments == 2 and ds.source.count(";") == 1
    assert ds.state_names == ("v", "w") and ds.control_names == ("v_cmd", "w_cmd")
    # one session per file by default, named by the file; the session id follows take()
    assert ds.sessions == ("g0", "g1") and ds.session.tolist() == [0] * 39 + [1] * 39
    assert ds.take(ds.session_of("g1")).session.tolist() == [1] * 39
    same, _ = load_dataset(
        paths, "csv", WARTHOG.state_names, WARTHOG.control_names, WARTHOG.dt,
        mapping=GENERIC_MAP, time="time", labels=["day", "day"],
    )  # fmt: skip
    assert same.sessions == ("day",) and set(same.session.tolist()) == {0}
    with pytest.raises(LogError, match="labels"):
        load_dataset(paths, "csv", WARTHOG.state_names, WARTHOG.control_names, WARTHOG.dt,
                     mapping=GENERIC_MAP, time="time", labels=["one"])  # fmt: skip
    with pytest.raises(LogError, match="no session"):
        ds.session_of("g2")
    with pytest.raises(LogError, match=r"missing channel\(s\) \['steer_rate'"):
        load_dataset(paths, "csv", GEM.state_names, GEM.control_names, GEM.dt,
                     mapping=GENERIC_MAP, time="time")  # fmt: skip


def test_report_rendering(tmp_path: Path) -> None:
    from rich.console import Console

    path = write_csv(tmp_path / "g.csv", "time,speed,yaw,vc,wc", generic_rows(np.arange(20) * 0.1))
    _, rep = read_log(path, mapping=GENERIC_MAP, time="time")
    text = str(rep)
    assert "rows read: 20" in text and "rows kept: 20" in text and "format: csv" in text
    buf = io.StringIO()
    console = Console(file=buf, width=140)
    console.print(rep)
    console.print(reports_table([rep, rep]))
    assert "g.csv" in buf.getvalue() and "rows kept" in buf.getvalue()


def test_formats_registry_documented() -> None:
    for name, f in FORMATS.items():
        assert f.name == name and f.description and f.reader.__doc__


# ----------------------------------------------------------------------------------------------
# fuzzing: bad rows, NaN, reversed time, missing columns
# ----------------------------------------------------------------------------------------------

LINE_KINDS = st.sampled_from(["good", "good", "good", "nan", "text", "short", "header", "back"])


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    kinds=st.lists(LINE_KINDS, min_size=0, max_size=60),
    drop_col=st.booleans(),
    min_rows=st.integers(2, 6),
)
def test_fuzzed_csv_error_or_accounted(
    tmp_path: Path, kinds: list[str], drop_col: bool, min_rows: int
) -> None:
    header = "time,speed,vc" if drop_col else "time,speed,yaw,vc"  # no yaw: a missing column
    ncol = header.count(",") + 1
    lines, t, values = [], 0.0, set()
    for kind in kinds:
        if kind == "back":
            t -= 0.5
            kind = "good"
        t += 0.05
        if kind == "good":
            row = [t, round(t * 3, 6), 0.5, 1.0][:ncol]
            values.add(row[1])
            lines.append(",".join(repr(v) for v in row))
        elif kind == "nan":
            lines.append(",".join([repr(t), "nan"] + ["0"] * (ncol - 2)))
        elif kind == "text":
            lines.append(",".join([repr(t), "oops"] + ["0"] * (ncol - 2)))
        elif kind == "short":
            lines.append(repr(t))
        else:
            lines.append(header)
    path = tmp_path / "fuzz.csv"
    path.write_text("\n".join([header, *lines]) + "\n")
    try:
        log, rep = read_log(
            path, "csv", mapping={"v": "speed", "w": "yaw"}, time="time", min_rows=min_rows
        )
    except LogError as err:
        assert str(path) in str(err)
        if drop_col:
            assert "missing column(s) ['yaw']" in str(err)
        return
    assert not drop_col
    assert rep.rows_read == len(lines)
    check_accounting(rep, log)
    assert set(log["v"].tolist()) <= values  # every kept value came from a good line
    for s in log.segments():
        assert s.n_rows >= min_rows and np.all(np.diff(s.t) > 0)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    lines=st.lists(
        st.text(alphabet=st.sampled_from(list("0123456789.,-+eEinaf #\t")), max_size=25),
        max_size=40,
    )
)
def test_fuzzed_text_never_crashes(tmp_path: Path, lines: list[str]) -> None:
    path = tmp_path / "text.csv"
    path.write_text("\n".join(["time,speed", *lines]) + "\n")
    try:
        log, rep = read_log(path, "csv", mapping={"v": "speed"}, time="time", min_rows=2)
    except LogError as err:
        assert str(path) in str(err)
        return
    assert rep.rows_read == sum(1 for ln in lines if ln.strip())
    check_accounting(rep, log)
    assert np.all(np.isfinite(log["v"])) and np.all(np.isfinite(log.t))


# ----------------------------------------------------------------------------------------------
# hostile inputs: implausible values, clock resets, broken files, duplicated blocks
# ----------------------------------------------------------------------------------------------


def test_implausible_values_removed_counted_and_never_paired(tmp_path: Path) -> None:
    t = np.arange(2000) * 0.05
    rows = generic_rows(t)
    glitch = np.arange(7, 2000, 100)  # 1 % of the rows: v = 1e6 m/s
    for k in glitch:
        rows[k] = fmt_row(t[k], 1e6, 0.01 * t[k], 1.0, 0.0)
    rows[555] = fmt_row(t[555], 1.0, 1e300, 1.0, 0.0)  # one absurd yaw rate
    rows[1234] = fmt_row(t[1234], 1.0, 0.0, 1.0, -25.0)  # a 25 rad/s turn command
    path = write_csv(tmp_path / "glitch.csv", "time,speed,yaw,vc,wc", rows)
    log, rep = read_log(path, "csv", mapping=GENERIC_MAP, time="time")
    check_accounting(rep, log)
    assert dict(rep.implausible) == {"v": 20, "w": 1, "w_cmd": 1}
    assert rep.implausible_rows == rep.removed["implausible"] == 22
    assert np.abs(log["v"]).max() < 100 and np.abs(log["w"]).max() < 20
    assert "implausible rows" in str(rep) and "22" in str(rep)
    assert any("v: 20 of 2000 values outside" in n for n in rep.notes)
    # each removed row leaves a hole: no training pair steps over it
    ds, (rep2,) = load_dataset(
        path, "csv", *vars(WARTHOG).values(), mapping=GENERIC_MAP, time="time"
    )
    assert rep2.implausible_rows == 22
    assert np.all(np.abs(ds.x) < 200) and np.all(np.abs(ds.x_next) < 200)
    assert np.allclose(ds.x_next[:, 0] - ds.x[:, 0], 0.1 * 0.05)  # true neighbours only
    # the table is documented and can be overridden or switched off per channel
    assert PLAUSIBLE_BOUNDS["v"] == (-100.0, 100.0) and PLAUSIBLE_BOUNDS["throttle"][1] == 1.05
    _, rep3 = read_log(
        path, "csv", mapping=GENERIC_MAP, time="time", bounds={"v": None, "w_cmd": (-30, 30)}
    )
    assert dict(rep3.implausible) == {"w": 1} and rep3.implausible_rows == 1
    _, rep4 = read_log(path, "csv", mapping=GENERIC_MAP, time="time", bounds={"v": (0, 5)})
    assert rep4.implausible["v"] > 20  # the ramp passes 5 m/s
    for bad in ({"v": (1.0, -1.0)}, {"v": "fast"}, {"v": (math.nan, 1.0)}):
        with pytest.raises(ValueError, match="bounds"):
            CleaningOptions(bounds=bad)


def test_implausible_pedal_commands(tmp_path: Path) -> None:
    v = np.linspace(0, 3, 40)
    pedal = np.full(len(v) - 1, 0.3)
    pedal[[5, 20]] = [-0.5, 3.0]
    rows = [fmt_row(v[k], pedal[k], 0.0, v[k + 1]) for k in range(len(v) - 1)]
    log, rep = read_log(write_csv(tmp_path / "mod.csv", "vx,pedal_c,brake_c,v_out", rows))
    check_accounting(rep, log)
    assert dict(rep.implausible) == {"throttle": 2} and log["throttle"].max() == 0.3


def write_reset_streams(
    tmp_path: Path, cmd_reset: bool = True
) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    """Two recording periods with the clock set back 30 s in between: the second period's
    stamps overlap the first's. Commands are 1.x m/s in the first period, 3.x in the second."""
    t0 = 1_600_000_000.0
    to = np.concatenate([t0 + np.arange(800) * 0.05, t0 + 10.0 + np.arange(800) * 0.05])
    tc = np.concatenate([t0 + 0.01 + np.arange(640) * 0.0625, t0 + 10.01 + np.arange(640) * 0.0625])
    vc = np.concatenate([1.0 + 0.001 * np.arange(640), 3.0 + 0.001 * np.arange(640)])
    if not cmd_reset:
        tc = np.concatenate([tc[:640], tc[640:] + 40.0])
    odom = write_csv(tmp_path / "r_odom__x.csv", "v,w,t", [fmt_row(0.5, 0.1, t) for t in to])
    cmd = write_csv(
        tmp_path / "r_cmd__x.csv", "v_c,w_c,t_c",
        [fmt_row(a, -a, t) for a, t in zip(vc, tc, strict=True)],
    )  # fmt: skip
    return odom, cmd, to, vc


def test_warthog_streams_clock_reset_pairs_within_each_period(tmp_path: Path) -> None:
    odom, _, _, vc = write_reset_streams(tmp_path)
    log, rep = read_log(odom)
    check_accounting(rep, log)
    assert rep.time_faults["clock_resets"] == 1 and log.n_segments == 2
    first, second = log.segments()
    # every odometry row holds a command of its own period, the last one at or before it
    assert np.all((first["v_cmd"] >= 1.0) & (first["v_cmd"] < 2.0))
    assert np.all(second["v_cmd"] >= 3.0)
    for seg, tcp, vcp in ((first, 0, vc[:640]), (second, 10.0, vc[640:])):
        tc = 1_600_000_000.0 + tcp + 0.01 + np.arange(640) * 0.0625
        i = np.searchsorted(tc, seg.t, side="right") - 1
        assert np.array_equal(seg["v_cmd"], vcp[i])
    # the report says how many rows a single sorted clock would have mixed, and where
    assert rep.flags["clock_reset_rows"] > 100
    note = next(n for n in rep.notes if n.startswith("clock reset 1"))
    assert "odometry data row 800" in note and "command data row 640" in note
    assert f"{rep.flags['clock_reset_rows']} odometry rows" in note
    assert "clock_resets 1" in str(rep)
    # the second period's first odometry sample precedes its first command: no command yet
    assert rep.dropouts["no_command"] == 2
    # a reset in only one of the two files cannot be paired: a one-line error naming both
    tmp2 = tmp_path / "one"
    tmp2.mkdir()
    odom2, _, _, _ = write_reset_streams(tmp2, cmd_reset=False)
    with pytest.raises(LogError, match=r"r_odom__x\.csv: 1 clock reset.*r_cmd__x\.csv has 0") as e:
        read_log(odom2)
    assert "\n" not in str(e.value)


def test_parquet_missing_channel_is_a_logerror(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    t = np.arange(50) * 0.05
    log = Log(
        t=t, channels={"v": t, "w": 0 * t, "v_cmd": 1 + 0 * t, "w_cmd": 0 * t},
        units={"v": "m/s", "w": "rad/s", "v_cmd": "m/s", "w_cmd": "rad/s"},
        segment=np.zeros(50, int), source="mem",
    )  # fmt: skip
    full = write_parquet(log, tmp_path / "full.parquet")
    table = pq.read_table(full)
    cut = tmp_path / "cut.parquet"
    pq.write_table(table.drop(["w"]), cut)
    for call in (
        lambda: read_log(cut),
        lambda: load_dataset(cut, "auto", *vars(WARTHOG).values()),
        lambda: read_parquet(cut),
    ):
        with pytest.raises(LogError, match=r"cut\.parquet: missing column\(s\) \['w'\].*50 rows"):
            call()
    generic = tmp_path / "generic.parquet"
    pq.write_table(table.replace_schema_metadata(None).drop(["w_cmd"]), generic)
    with pytest.raises(LogError, match=r"generic\.parquet: missing column\(s\) \['w_cmd'\]"):
        read_log(generic, mapping={"v": "v", "w": "w", "w_cmd": "w_cmd"}, time="t")
    garbled = tmp_path / "garbled.parquet"
    pq.write_table(table.replace_schema_metadata({b"nnilqr": b"{not json"}), garbled)
    with pytest.raises(LogError, match=r"garbled\.parquet: garbled nnilqr metadata"):
        read_log(garbled)


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ([], r"0 row\(s\) after the header"),
        (["a,b,c,d,e,f,g", "x,y,z,q,r,s,t"], r"2 row\(s\) after the header.*2 with text"),
        (["1,2,3"], r"1 row\(s\) after the header, 1 with a field count other than .* 7"),
        ([f"nan,0,{k},0,{k + 1},0,0.05" for k in range(3)], r"3 read, 3 with a non-finite"),
    ],
)
def test_paired_file_without_usable_rows(tmp_path: Path, body: list[str], match: str) -> None:
    path = write_csv(tmp_path / "paired.csv", PAIRED_HEADER, body)
    for call in (
        lambda: read_log(path),
        lambda: load_dataset(path, "warthog-paired", *vars(WARTHOG).values()),
    ):
        with pytest.raises(LogError, match=rf"paired\.csv: no usable .*{match}") as err:
            call()
        assert "\n" not in str(err.value)


def test_byte_order_mark_and_quoted_fields(tmp_path: Path) -> None:
    v = np.linspace(0.0, 1.0, 30)
    rows = [fmt_row(1.0, 0.0, v[k], 0.0, v[k + 1], 0.0, 0.05) for k in range(29)]
    plain = write_csv(tmp_path / "plain.csv", PAIRED_HEADER, rows)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    assert detect_format(bom) == "warthog-paired"
    ref, _ = read_log(plain)
    log, rep = read_log(bom)
    assert rep.malformed_lines == 0 and np.array_equal(log["v"], ref["v"])
    quoted = tmp_path / "quoted.csv"
    head = ",".join(f'"{c}"' for c in PAIRED_HEADER.split(","))
    quoted.write_text(
        "\n".join([head, *(",".join(f'"{x}"' for x in r.split(",")) for r in rows)]) + "\n",
        encoding="utf-8-sig",
    )
    assert detect_format(quoted) == "warthog-paired"
    log, rep = read_log(quoted)
    assert rep.malformed_lines == 0 and np.array_equal(log["v"], ref["v"])
    # a quoted field holding the separator is one field
    g = tmp_path / "g.csv"
    g.write_text('time,speed,note\n0.0,1.0,"a, b"\n0.1,2.0,"c"\n0.2,3.0,x\n')
    log, rep = read_log(g, mapping={"v": "speed"}, time="time", min_rows=2)
    assert rep.malformed_lines == 0 and log["v"].tolist() == [1.0, 2.0, 3.0]
    unterminated = tmp_path / "u.csv"
    unterminated.write_text('time,speed\n0.0,"1.0\n0.1,2.0\n')
    with pytest.raises(LogError, match=r"u\.csv"):
        read_log(unterminated, mapping={"v": "speed"}, time="time")


def test_duplicated_block_removed_and_counted(tmp_path: Path) -> None:
    t = np.arange(3000) * 0.05
    rows = generic_rows(t)
    block = rows[500:1700]  # 1,200 rows repeated later in the file, stamps and values
    path = write_csv(
        tmp_path / "dup.csv", "time,speed,yaw,vc,wc", rows[:2000] + block + rows[2000:]
    )
    log, rep = read_log(path, "csv", mapping=GENERIC_MAP, time="time")
    check_accounting(rep, log)
    assert rep.duplicate_blocks == 1 and rep.duplicate_block_rows == 1200
    assert rep.removed["duplicate_block"] == 1200
    assert log.n_rows == 3000 and np.array_equal(log.t, t)
    assert "duplicate blocks" in str(rep) and any("duplicated block" in n for n in rep.notes)
    # a shorter repeat is not a duplicated block (the time step back still breaks the segment)
    short = rows[500 : 500 + DUPLICATE_BLOCK_ROWS - 1]
    p2 = write_csv(tmp_path / "short.csv", "time,speed,yaw,vc,wc", rows[:2000] + short)
    _, rep2 = read_log(p2, "csv", mapping=GENERIC_MAP, time="time")
    assert rep2.duplicate_block_rows == 0 and rep2.time_faults["backwards"] == 1
    # without time stamps (row-index time) the repeated values are found the same way
    n = 2600
    rng = np.random.default_rng(1)
    lat = 30.62 + 1e-6 * np.cumsum(rng.random(n))
    gem = [fmt_row(lat[k], -96.33, 0, 2.0 + np.sin(k / 50), 0.3, 0.1, 0.2, 0.0) for k in range(n)]
    p3 = write_csv(tmp_path / "gem.csv", GEM_HEADER, gem[:1500] + gem[100:1300] + gem[1500:])
    log3, rep3 = read_log(p3)
    check_accounting(rep3, log3)
    assert rep3.duplicate_block_rows == 1200 and log3.n_segments == 2


# ----------------------------------------------------------------------------------------------
# real logs (skipped when ../shared/data/real is absent)
# ----------------------------------------------------------------------------------------------

REAL = {
    "warthog_tamu/warthog_dynamics_data__2019-09-20_da1521c.csv": "warthog-paired",
    "warthog_tamu/warthog_dynamics_data_odom__2020-01-21_448ae3e.csv": "warthog-paired",
    "warthog_tamu/warthog_odom__2020-01-20_1a6d055.csv": "warthog-streams",
    "warthog_tamu/low_warthog_odom__2020-01-20_1a6d055.csv": "warthog-streams",
    "warthog_tamu/warthog_odom_2__2020-01-21_9bdc4f3.csv": "warthog-streams",
    "warthog_tamu/warthog_odom_3__2020-01-21_5a689d7.csv": "warthog-streams",
    "warthog_tamu/warthog_odom_4__2020-01-21_e25e1f4.csv": "warthog-streams",
    "warthog_tamu/warthog_twist_3__2020-01-21_5a689d7.csv": "warthog-streams",
    "warthog_rellis/env_ranger__rellis_train_gps1.csv": "warthog-rellis",
    "warthog_rellis/env_ranger__real_remote_poses_ext_war_gps_rellis_train.csv": "warthog-rellis",
    "warthog_rellis/warthog_real__temp_grass.csv": "warthog-rellis",
    "gem_tamu/dynamics_data__2020-01-03_65b7cc5.csv": "gem-tamu",
    "gem_tamu/mod_dynamics_data__2020-01-03_65b7cc5.csv": "gem-tamu-pairs",
    "warthog_drive_norlab/warthog_wheels_asphalt__slip_dataset_all__a68a8f3.csv": "drive-slip",
    "warthog_drive_norlab/warthog_wheels_gravel_2024_8_6_11h37s32__slip_dataset_all__b680b83.csv": (
        "drive-slip"
    ),
    "warthog_drive_norlab/warthog_wheels_sand_2024_9_25_14h13s47__slip_dataset_all__ef9175f.csv": (
        "drive-slip"
    ),
    "warthog_drive_norlab/warthog_wheels_grass__raw_dataframe__eb4ce4f.csv": "drive-raw",
    "warthog_drive_norlab/warthog_wheels_grass_2024_7_18_16h59s20__raw_dataframe__7ae35b0.csv": (
        "drive-raw"
    ),
    "car_iac_deepdynamics/LVMS_23_01_04_B.csv": "iac",
}

# plausible ranges per format: channel -> (low, high) that the data must stay within
RANGES = {
    "warthog-paired": {"v": (-4.5, 5.0), "w": (-5.0, 5.0), "v_cmd": (-5.0, 5.5)},
    "warthog-streams": {"v": (-4.5, 5.0), "w": (-5.0, 5.0), "v_cmd": (-5.0, 5.5)},
    "warthog-rellis": {"v": (-2.5, 4.5), "w": (-3, 3), "x": (7.3e5, 7.6e5), "y": (3.38e6, 3.4e6)},
    "gem-tamu": {"v": (0.0, 10.0), "throttle": (0.2, 0.82), "brake": (0, 1), "lat": (30, 31)},
    "gem-tamu-pairs": {"v": (0.0, 10.0), "throttle": (0.2, 0.82), "brake": (0, 1)},
    # wheels up to ~14 rad/s x 0.3 m; ICP speed has a -7.3 m/s transient on asphalt
    "drive-slip": {"v": (-8, 8), "w": (-4, 4), "v_cmd": (-5, 5), "w_cmd": (-10, 10)},
    "drive-raw": {"v": (-6, 6), "w": (-3, 3)},
    "iac": {"v": (-1.0, 25.0), "throttle": (0, 1), "w": (-2, 2)},
}


KEPT_FRACTION = {"warthog-paired": 0.8}


@pytest.mark.real_data
@pytest.mark.parametrize(("rel", "fmt"), sorted(REAL.items()))
def test_real_files(real_data: Path, rel: str, fmt: str) -> None:
    path = real_data / rel
    assert detect_format(path) == fmt
    log, rep = read_log(path, fmt)
    check_accounting(rep, log)
    auto, rep_auto = read_log(path)
    assert rep_auto.format == fmt and auto.equals(log)
    for ch, (lo, hi) in RANGES[fmt].items():
        assert lo <= log[ch].min() and log[ch].max() <= hi, (ch, log[ch].min(), log[ch].max())
    # warthog-paired: 23 % of the rows' dt is not one 0.05 s step; rows in no one-step pair go
    assert rep.rows_kept > KEPT_FRACTION.get(fmt, 0.9) * rep.rows_read


def parse_paired_rows(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The file's data rows [N, 7] in file order and their chunk ids [N] (a header or a line
    that is not 7 numbers starts a new chunk), by plain parsing independent of nnilqr.logs."""
    rows, chunk, c = [], [], 0
    for line in path.read_text().splitlines()[1:]:
        try:
            vals = [float(a) for a in line.split(",")]
        except ValueError:
            vals = []
        if len(vals) != 7:
            c += 1
            continue
        rows.append(vals)
        chunk.append(c)
    return np.array(rows), np.array(chunk)


@pytest.mark.real_data
def test_real_warthog_paired_dataset(real_data: Path) -> None:
    path = real_data / "warthog_tamu/warthog_dynamics_data__2019-09-20_da1521c.csv"
    ds, (rep,) = load_dataset(path, "warthog-paired", *vars(WARTHOG).values())
    assert rep.rows_read == 24_844 and rep.repeated_headers == 6 and rep.malformed_lines == 1
    assert rep.duplicates == 0 and rep.nonfinite_rows == 0
    tf = rep.time_faults
    assert tf["reordered"] == 0 and tf["dt_negative"] == 1044 and tf["dt_zero"] == 0
    assert tf["dt_gap"] == 4738 and tf["dt_off_step"] == 1  # 0.1 / 0.15 s ... and a 0.03 s step
    assert rep.flags["chain_breaks"] == 0 and rep.flags["no_next_row"] == 7  # 7 file chunks
    assert rep.dropouts == {"outside_step_pairs": 3540} and rep.short_segments == 0
    # the dataset is exactly the file's in-row one-step pairs, in file order: row k is used iff
    # |dt_k - 0.05| <= 0.0125 s and (v_out, w_out)_k is (v, w) of row k+1 of the same chunk
    a, chunk = parse_paired_rows(path)
    vc, wc, v, w, vo, wo, dt = a.T
    nxt = np.zeros(len(a), bool)
    nxt[:-1] = (chunk[1:] == chunk[:-1]) & (vo[:-1] == v[1:]) & (wo[:-1] == w[1:])
    k = np.flatnonzero((np.abs(dt - 0.05) <= 0.0125) & nxt)
    assert len(ds) == len(k) == 19_048 and ds.dt == 0.05 and rep.resampled["pairs"] == len(ds)
    assert np.array_equal(ds.x, np.column_stack([v, w])[k])
    assert np.array_equal(ds.u, np.column_stack([vc, wc])[k])
    assert np.array_equal(ds.x_next, np.column_stack([vo, wo])[k])
    # a segment is a run of consecutive rows; every gap between used rows is a segment break
    assert np.array_equal(np.diff(ds.segment) == 0, np.diff(k) == 1)
    # the paper's slip: the robot turns much less than commanded
    moving = np.abs(ds.u[:, 1]) > 0.2
    ratio = np.median(ds.x[moving, 1] / ds.u[moving, 1])
    assert 0.1 < ratio < 0.6


@pytest.mark.real_data
def test_real_gem_dataset(real_data: Path) -> None:
    path = real_data / "gem_tamu/dynamics_data__2020-01-03_65b7cc5.csv"
    ds, (rep,) = load_dataset(path, "gem-tamu", GEM.state_names, GEM.control_names, GEM.dt)
    assert len(ds) > 15_000 and ds.dt == pytest.approx(1 / 30)
    assert 0.0 <= ds.x[:, 0].min() and 9.0 < ds.x[:, 0].max() <= 10.0
    assert np.allclose(ds.x_next[:, 1], ds.u[:, 2])  # steer_rate[k+1] == steer_rate_cmd[k]
    assert rep.flags["gps_repeat"] > 0.75 * rep.rows_read
