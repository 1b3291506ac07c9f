"""The command line: --help for a newcomer, train/validate/calibrate/collect/tracks end to end
at tiny sizes, and user errors as exit code 2 with a one-line message naming the file."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nnilqr import __version__
from nnilqr.cli import app

runner = CliRunner()


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert __version__ in result.output


def test_help_lists_commands() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "iLQR" in result.output


@pytest.mark.parametrize(
    "cmd",
    [
        ["train"],
        ["validate"],
        ["calibrate"],
        ["collect"],
        ["tracks"],
        ["tracks", "list"],
        ["tracks", "show"],
        ["track"],
        ["paper"],
        ["ros2"],
        ["config"],
        ["config", "show"],
    ],
)
def test_every_command_has_help_with_an_example(cmd: list[str]) -> None:
    result = runner.invoke(app, [*cmd, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output
    if cmd not in (["tracks"], ["ros2"], ["config"]):
        assert "Example" in result.output
        assert f"nnilqr {' '.join(cmd)}" in result.output


def _paired_csv(path: Path, seconds: float = 90.0, seed: int = 0) -> Path:
    """A warthog-paired CSV of a first-order lag with saturation driven by held random
    commands (20 Hz); a second session follows a repeated header, as in the real file."""
    rng = np.random.default_rng(seed)
    dt = 0.05
    lines = ["v_c,w_c,v,w,v_out,w_out,dt"]
    for session in range(2):
        n = int(seconds / 2 / dt)
        hold = rng.integers(10, 60, size=n)
        cmd = np.zeros((n, 2))
        k = 0
        while k < n:
            h = int(hold[k])
            cmd[k : k + h] = rng.uniform([-3, -1.5], [3, 1.5])
            k += h
        x = np.zeros(2)
        for i in range(n):
            xn = x + dt / np.array([0.4, 0.25]) * (np.clip(cmd[i], -2.5, 2.5) * [1, 0.5] - x)
            xn = xn + rng.normal(0, 0.005, 2)
            lines.append(
                f"{cmd[i, 0]:.6f},{cmd[i, 1]:.6f},{x[0]:.9f},{x[1]:.9f},{xn[0]:.9f},"
                f"{xn[1]:.9f},{dt + rng.normal(0, 1e-4):.6f}"
            )
            x = xn
        if session == 0:
            lines.append(lines[0])
    path.write_text("\n".join(lines) + "\n")
    return path


def test_train_then_validate_writes_model_and_json(tmp_path: Path) -> None:
    csv = _paired_csv(tmp_path / "paired.csv", seconds=40)
    model = tmp_path / "m.npz"
    res = runner.invoke(
        app,
        ["train", "--vehicle", "warthog", "--data", str(csv), "--out", str(model),
         "--epochs", "2", "--seed", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert model.is_file()
    assert "warthog-paired" in res.output  # the cleaning report names the detected format
    assert "one_step_rmse" in res.output and "MLP gain over ARX" in res.output

    from nnilqr.dynamics import load

    mdl = load(model)
    assert mdl.state_names == ("v", "w") and mdl.control_names == ("v_cmd", "w_cmd")
    prov = mdl.metadata["provenance"]
    assert prov["vehicle"] == "warthog" and prov["test_split"]["test_pairs"] > 0
    # provenance: the file with its sha256, the session label, the command; the coverage
    import hashlib

    assert prov["data"][0]["sha256"] == hashlib.sha256(csv.read_bytes()).hexdigest()
    assert prov["sessions"] == ["paired"] and prov["command"][:2] == ["nnilqr", "train"]
    assert "training coverage" in res.output and "v [m/s]" in res.output  # units in tables
    assert mdl.metadata["coverage"]["names"] == ["v", "w", "v_cmd", "w_cmd"]

    out = tmp_path / "table.json"
    fig = tmp_path / "val.png"
    res = runner.invoke(
        app,
        ["validate", "--model", str(model), "--data", str(csv), "--json", str(out),
         "--figure", str(fig)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "coverage of the log" in res.output and fig.stat().st_size > 1000
    doc = json.loads(out.read_text())
    assert doc["units"]["v"] == "m/s"
    assert 0.0 <= doc["coverage"]["log"]["outside_range_fraction"] <= 1.0
    assert [r["channel"] for r in doc["coverage"]["ranges"]] == ["v", "w", "v_cmd", "w_cmd"]
    table = doc["validation"]
    assert set(table) == {"v", "w"}
    for per_output in table.values():
        assert set(per_output) == {"one_step_rmse", "rollout_1s_rmse", "rollout_3s_rmse"}
        for vals in per_output.values():
            assert set(vals) == {"mlp", "arx", "persistence"}
            assert all(v is None or (math.isfinite(v) and v >= 0) for v in vals.values())
    # the persistence baseline is a fixed formula: check it against the data directly
    from nnilqr.logs import load_dataset

    ds, _ = load_dataset(csv, "auto", ("v", "w"), ("v_cmd", "w_cmd"), 0.05)
    persist = np.sqrt(np.mean((ds.x_next - ds.x) ** 2, axis=0))
    got = [table[n]["one_step_rmse"]["persistence"] for n in ("v", "w")]
    np.testing.assert_allclose(got, persist, rtol=1e-9)


def test_validate_warns_in_yellow_on_a_log_outside_the_training_coverage(tmp_path: Path) -> None:
    csv = _paired_csv(tmp_path / "paired.csv", seconds=40)
    model = tmp_path / "m.npz"
    res = runner.invoke(
        app,
        ["train", "-v", "warthog", "-d", str(csv), "-o", str(model), "--epochs", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    fast = tmp_path / "fast.csv"  # the same driving at 3x the speeds: outside the ranges
    rows = csv.read_text().splitlines()
    scaled = [rows[0]] + [
        r if r == rows[0] else ",".join(f"{3 * float(c):.6f}" for c in r.split(",")[:6])
        + "," + r.split(",")[6]
        for r in rows[1:]
    ]  # fmt: skip
    fast.write_text("\n".join(scaled) + "\n")
    res = runner.invoke(app, ["validate", "-m", str(model), "-d", str(fast)])
    assert res.exit_code == 0, res.output
    assert "warning: coverage of the log" in res.output


def test_validate_by_session_leaves_each_labelled_session_out(tmp_path: Path) -> None:
    a = _paired_csv(tmp_path / "a.csv", seconds=40, seed=1)
    b = _paired_csv(tmp_path / "b.csv", seconds=40, seed=2)
    out = tmp_path / "loso.json"
    res = runner.invoke(
        app,
        ["validate", "--by-session", "-v", "warthog", "-d", f"{a}:day1", "-d", f"{b}:day2",
         "--epochs", "1", "--json", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "leave-one-session-out" in res.output and "3s MLP/ARX" in res.output
    doc = json.loads(out.read_text())
    assert [f["session"] for f in doc["by_session"]] == ["day1", "day2"]
    for f in doc["by_session"]:
        assert f["train_pairs"] > 0 and f["test_pairs"] > 0
        assert set(f["table"]) == {"v", "w"} and "ood_fraction" in f["coverage"]
    # one session alone is cut into contiguous parts
    res = runner.invoke(
        app,
        ["validate", "--by-session", "-v", "warthog", "-d", str(a), "--chunks", "2",
         "--epochs", "1", "--json", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert [f["session"] for f in json.loads(out.read_text())["by_session"]] == [
        "a#1/2", "a#2/2",
    ]  # fmt: skip
    res = runner.invoke(app, ["validate", "-d", str(a)])
    assert res.exit_code == 2 and "--model is required" in res.output


@pytest.mark.parametrize("cmd", ["train", "validate"])
def test_missing_data_file_exits_2_and_names_it(tmp_path: Path, cmd: str) -> None:
    missing = tmp_path / "no_such_log.csv"
    if cmd == "train":
        out = str(tmp_path / "m.npz")
        args = ["train", "--vehicle", "gem", "--data", str(missing), "--out", out]
    else:
        model = tmp_path / "m.npz"
        args = ["validate", "--model", str(model), "--data", str(missing)]
        missing = model  # the model is checked first
    res = runner.invoke(app, args)
    assert res.exit_code == 2
    assert str(missing) in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "m.npz").exists()


def test_unusable_log_exits_2_and_names_file(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.csv"
    bad.write_text("a,b,c\n1,2,3\n")
    res = runner.invoke(
        app, ["train", "--vehicle", "warthog", "--data", str(bad), "--out", str(tmp_path / "m.npz")]
    )
    assert res.exit_code == 2
    assert "garbage.csv" in res.output and "unknown log layout" in res.output
    # a log that lacks the vehicle's channels: GEM training on a Warthog log
    csv = _paired_csv(tmp_path / "paired.csv", seconds=20)
    res = runner.invoke(
        app, ["train", "--vehicle", "gem", "--data", str(csv), "--out", str(tmp_path / "m.npz")]
    )
    assert res.exit_code == 2
    assert "paired.csv" in res.output and "throttle" in res.output


def test_collect_then_train_round_trip(tmp_path: Path) -> None:
    log_path = tmp_path / "w.parquet"
    res = runner.invoke(
        app,
        ["collect", "--vehicle", "warthog", "--minutes", "0.2", "--seed", "3",
         "--terrain", "grass", "--out", str(log_path)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    from nnilqr.logs import read_parquet

    log = read_parquet(log_path)
    assert set(log.names) == {"v", "w", "v_cmd", "w_cmd", "x", "y", "heading"}
    assert log.n_rows == round(0.2 * 60 / 0.05) + 1
    assert log.meta["vehicle"] == "warthog" and log.meta["seed"] == 3
    assert log.meta["minutes"] == 0.2 and log.meta["terrain"] == "grass"
    assert "terrain" in log.meta["plant_params"]
    assert np.all(np.abs(log["heading"]) <= np.pi)
    assert np.abs(log["v_cmd"]).max() <= 4.5 and np.abs(log["v_cmd"]).max() > 0.5
    # the log holds measurements (true + noise), not the true states: noise shows at rest
    assert np.std(np.diff(log["v"][:5])) > 0
    model = tmp_path / "w.npz"
    res = runner.invoke(
        app,
        ["train", "--vehicle", "warthog", "--data", str(log_path), "--out", str(model),
         "--epochs", "2"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "nnilqr-parquet" in res.output
    assert model.is_file()


def test_collect_gem_writes_the_real_reader_channels(tmp_path: Path) -> None:
    log_path = tmp_path / "g.parquet"
    res = runner.invoke(
        app, ["collect", "--vehicle", "gem", "--minutes", "0.1", "--seed", "0", "--out",
              str(log_path)]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    from nnilqr.logs import read_parquet
    from nnilqr.vehicles.gem import SPEC

    log = read_parquet(log_path)
    assert set(log.names) == {
        "v", "steer", "steer_rate", "w", "throttle", "brake", "steer_rate_cmd", "x", "y",
        "heading",
    }  # fmt: skip
    for j, name in enumerate(SPEC.control_names):
        assert np.all(log[name] >= SPEC.lower[j]) and np.all(log[name] <= SPEC.upper[j])
    assert log.meta["plant_params"]["pedal_idle"] == pytest.approx(0.209)


def test_collect_bad_terrain_exits_2(tmp_path: Path) -> None:
    res = runner.invoke(
        app, ["collect", "--vehicle", "warthog", "--minutes", "0.05", "--terrain", "lava",
              "--out", str(tmp_path / "x.parquet")]
    )  # fmt: skip
    assert res.exit_code == 2
    assert "lava" in res.output


def test_tracks_list_shows_registered_names() -> None:
    from nnilqr.tracks import list_tracks

    res = runner.invoke(app, ["tracks", "list"])
    assert res.exit_code == 0, res.output
    for name in list_tracks():
        assert name in res.output
    res = runner.invoke(app, ["tracks", "list", "--vehicle", "warthog"])
    assert res.exit_code == 0
    assert "gem-eight" not in res.output and "warthog-combination" in res.output


@pytest.mark.parametrize("vehicle", ["warthog", "gem"])
def test_calibrate_on_a_plant_log_writes_a_loadable_toml(tmp_path: Path, vehicle: str) -> None:
    log_path = tmp_path / "plant.parquet"
    res = runner.invoke(
        app, ["collect", "--vehicle", vehicle, "--minutes", "0.25", "--seed", "2", "--quiet",
              "--out", str(log_path)]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    toml = tmp_path / "plant.toml"
    free = "max_accel" if vehicle == "warthog" else "rolling_resistance"
    res = runner.invoke(
        app,
        ["calibrate", "--vehicle", vehicle, "--data", str(log_path), "--out", str(toml),
         "--free", free, "--window-s", "2", "--max-evals", "2"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "first-order lag" in res.output and "held-out" in res.output
    if vehicle == "warthog":
        from nnilqr.vehicles.warthog import WarthogParams, WarthogPlant

        params = WarthogParams.from_toml(toml)
        plant = WarthogPlant(params)
        default = WarthogParams()
    else:
        from nnilqr.vehicles.gem import GemParams, GemPlant

        params = GemParams.from_toml(toml)
        plant = GemPlant(params)
        default = GemParams()
    assert np.all(np.isfinite(plant.step(np.asarray(plant.spec.safe_command))))
    # only the free parameter may move (the rest is the start point, here the defaults)
    fitted, start = dataclasses.asdict(params), dataclasses.asdict(default)
    assert math.isfinite(fitted.pop(free)) and start.pop(free) > 0
    assert fitted == start


def test_collect_refuses_a_diverged_drive(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import nnilqr.collect as collect_mod

    real_drive = collect_mod.drive

    def diverging(*args, **kwargs):  # the real drive, then a blow-up injected at row 7
        rec = real_drive(*args, **kwargs)
        true = rec.true.copy()
        true[7:, rec.state_names.index("v")] = 80.0
        return dataclasses.replace(rec, true=true)

    monkeypatch.setattr(collect_mod, "drive", diverging)
    out = tmp_path / "w.parquet"
    res = runner.invoke(
        app, ["collect", "--vehicle", "warthog", "--minutes", "0.02", "--out", str(out)]
    )
    assert res.exit_code == 1
    assert "diverged at row 7" in res.output and "nothing written" in res.output
    assert not out.exists()


@pytest.mark.parametrize("node", ["control", "sim", "record"])
def test_ros2_node_help_reaches_the_node_or_says_how_to_install(node: str) -> None:
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "nnilqr.cli", "ros2", node, "--help"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    ros_python = Path(__file__).resolve().parents[1] / ".venv-ros2" / "bin" / "python"
    if ros_python.exists():
        assert proc.returncode == 0, proc.stderr
        assert f"usage: nnilqr ros2 {node}" in proc.stdout, "the command the user typed"
    else:
        assert proc.returncode == 2
        assert "make ros2-env" in proc.stderr


# ---------------------------------------------------------------------------- vehicles, layouts
def test_unknown_vehicle_is_one_line_naming_the_known_ones(tmp_path: Path) -> None:
    csv = _paired_csv(tmp_path / "p.csv", seconds=10)
    res = runner.invoke(
        app, ["train", "--vehicle", "tractor", "--data", str(csv), "--out", str(tmp_path / "m.npz")]
    )
    assert res.exit_code == 2
    assert "unknown vehicle 'tractor'" in res.output and "gem" in res.output
    res = runner.invoke(app, ["config", "show", "--vehicle", str(tmp_path / "nope.toml")])
    assert res.exit_code == 2 and "nope.toml" in res.output


def _generic_csv(path: Path, seconds: float = 40.0) -> Path:
    """The paired log's signals in a layout no reader knows: other column names, quoted
    header, a byte-order mark, and a millisecond time column."""
    paired = _paired_csv(path.with_suffix(".paired.csv"), seconds=seconds)
    rows = [ln.split(",") for ln in paired.read_text().splitlines()[1:] if ln[0] != "v"]
    lines = ['"stamp_ms","speed","yaw_rate","cmd_lin","cmd_ang"']
    for k, r in enumerate(rows):
        lines.append(f"{k * 50},{r[2]},{r[3]},{r[0]},{r[1]}")
    path.write_bytes(b"\xef\xbb\xbf" + ("\n".join(lines) + "\n").encode())
    return path


def test_train_reads_any_layout_through_map_and_time(tmp_path: Path) -> None:
    csv = _generic_csv(tmp_path / "mine.csv")
    model = tmp_path / "m.npz"
    args = ["train", "--vehicle", "warthog", "--data", str(csv), "--out", str(model),
            "--map", "v=speed", "--map", "w=yaw_rate", "--map", "v_cmd=cmd_lin",
            "--map", "w_cmd=cmd_ang", "--time", "stamp_ms:ms", "--epochs", "2"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    from nnilqr.dynamics import load

    prov = load(model).metadata["provenance"]
    assert prov["format"] == "auto"  # as asked; each file's layout as read:
    assert prov["layouts"][0]["format"] == "csv" and prov["layouts"][0]["mapping"]["v"] == "speed"
    assert prov["layouts"][0]["options"] == {"time": "stamp_ms", "time_unit": "ms"}
    # the model file exists now: a second run refuses to overwrite it without --force
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "--force" in res.output
    assert runner.invoke(app, [*args, "--force"]).exit_code == 0
    # a bad mapping or time unit: one line naming the option
    res = runner.invoke(app, [*args[:7], "--map", "v", "--force"])
    assert res.exit_code == 2 and "CHANNEL=COLUMN" in res.output
    res = runner.invoke(app, [*args, "--time", "stamp_ms:weeks", "--force"])
    assert res.exit_code == 2 and "weeks" in res.output


def test_config_show_merges_the_file_over_the_vehicle_defaults(tmp_path: Path) -> None:
    res = runner.invoke(app, ["config", "show", "--vehicle", "gem", "--json"])
    assert res.exit_code == 0, res.output
    base = json.loads(res.output)
    assert base["mpc.horizon"] == 60 and base["weights.control"] == [0.05, 0.01, 0.1]
    toml = tmp_path / "mpc.toml"
    toml.write_text(
        'formulation = "paper"\n[mpc]\nhorizon = 30\n[weights]\nheading = 3.0\n'
        "control_rate = [0.0, 0.0, 0.05]\n"
    )
    res = runner.invoke(app, ["config", "show", "--vehicle", "gem", "--mpc-config", str(toml),
                              "--json"])  # fmt: skip
    got = json.loads(res.output)
    assert got["mpc.horizon"] == 30 and got["weights.heading"] == 3.0
    assert got["formulation"] == "paper" and got["weights.control_rate"] == [0.0, 0.0, 0.05]
    assert got["mpc.iterations"] == base["mpc.iterations"]
    res = runner.invoke(app, ["config", "show", "--vehicle", "gem", "--mpc-config", str(toml)])
    assert res.exit_code == 0 and "1/rad^2" in res.output
    # errors name the file and the key
    toml.write_text("[mpc]\nhorizon_steps = 30\n")
    res = runner.invoke(app, ["config", "show", "--vehicle", "gem", "--mpc-config", str(toml)])
    assert res.exit_code == 2 and "mpc.toml" in res.output and "horizon_steps" in res.output
    toml.write_text("[weights]\ncontrol = [0.1, 0.1]\n")
    res = runner.invoke(app, ["config", "show", "--vehicle", "gem", "--mpc-config", str(toml)])
    assert res.exit_code == 2 and "control" in res.output and "3 commands" in res.output


# ------------------------------------------------------------- logs through the front door
def test_layout_flags_the_vehicle_file_and_detection_in_their_order(tmp_path: Path) -> None:
    """--format named > a log nnilqr wrote > the vehicle file's [log] format > --map/--time
    (a generic log, even where the header looks like a known layout) > detection."""
    from nnilqr import vehicles
    from nnilqr.cli import _layout

    rc = vehicles.get(str(vehicles.EXAMPLES_DIR / "rc_car.toml"))
    own = tmp_path / "own.csv"
    own.write_text("stamp,speed\n0,1\n")
    nn = tmp_path / "sim.parquet"
    import pyarrow as pa
    import pyarrow.parquet as pq

    from nnilqr import logs

    pq.write_table(pa.table({"t": [0.0]}).replace_schema_metadata({logs._PARQUET_KEY: "{}"}), nn)
    fmt, mp, opts = _layout(rc, "auto", None, None)(own)
    assert fmt == "csv" and mp["v"] == "speed" and opts == {"time": "stamp", "time_unit": "ms"}
    assert _layout(rc, "auto", None, None)(nn) == ("nnilqr-parquet", None, {})
    # a Parquet file of the vehicle's columns, though its [log] says csv: read as Parquet
    gp = tmp_path / "own_pq.csv"
    pq.write_table(pa.table({"stamp": [0.0], "speed": [1.0]}), gp)
    assert _layout(rc, "auto", None, None)(gp)[0] == "parquet"
    assert _layout(rc, "csv", None, None)(gp)[0] == "parquet"
    # flags override the file's map and timing; --row-dt replaces its time column
    fmt, mp, opts = _layout(rc, "auto", ["v=spd"], None, 0.05)(own)
    assert (fmt, mp["v"], mp["brake"], opts) == ("csv", "spd", "brake", {"row_dt": 0.05})
    # a named --format takes no [log] options of the vehicle file (they belong to csv/parquet)
    assert _layout(rc, "gem-tamu", None, None)(own) == ("gem-tamu", None, {})
    # a header a known layout would claim, read as the columns the user named
    rellis = tmp_path / "r.csv"
    rellis.write_text("x,y,th,vel,w,v_cmd,w_cmd,t_ms\n0,0,0,1,0,1,0,0\n")
    warthog = vehicles.get("warthog")
    assert _layout(warthog, "auto", None, None)(rellis)[0] == "warthog-rellis"
    fmt, mp, opts = _layout(warthog, "auto", ["v=vel"], "t_ms:ms")(rellis)
    assert fmt == "csv" and mp == {"v": "vel"} and opts["time_unit"] == "ms"
    with pytest.raises(ValueError, match="--time and --row-dt"):
        _layout(warthog, "auto", None, "t", 0.05)
    with pytest.raises(ValueError, match="--row-dt must be a positive"):
        _layout(warthog, "auto", None, None, -1.0)
    # nothing matches and nothing is named: the error says how to name the columns
    from nnilqr.logs import LogError

    with pytest.raises(LogError, match=r"own.csv: unknown log layout .*--map CHANNEL=COLUMN"):
        _layout(warthog, "auto", None, None)(own)


def _rc_logs(tmp_path: Path, deg: bool = False) -> tuple[Path, Path, Path]:
    """A simulated RC-car drive (an nnilqr Parquet log, ``collect``) and the same drive as
    the CSV the vehicle file's [log] table describes (``deg``: a copy of the vehicle whose
    steering-rate command is in deg/s, its log column too). Returns (vehicle, parquet, csv)."""
    from nnilqr import logs, vehicles

    rc = vehicles.EXAMPLES_DIR / "rc_car.toml"
    sim = tmp_path / "sim.parquet"
    res = runner.invoke(
        app, ["collect", "--vehicle", str(rc), "--minutes", "0.3", "--seed", "1", "--quiet",
              "--out", str(sim)]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    log, _ = logs.read_log(sim)
    k = 180.0 / math.pi if deg else 1.0
    cols = {"stamp": np.round(log.t * 1e3), "speed": log["v"], "steer_rate": log["steer_rate"],
            "throttle": log["throttle"], "brake": log["brake"],
            "steer_rate_cmd": log["steer_rate_cmd"] * k, "x": log["x"], "y": log["y"],
            "yaw": log["heading"]}  # fmt: skip
    own = tmp_path / "own.csv"
    rows = [",".join(cols)] + [",".join(f"{c[i]:.9g}" for c in cols.values()) for i in
                               range(len(log.t))]  # fmt: skip
    own.write_text("\n".join(rows) + "\n")
    if not deg:
        return rc, sim, own
    text = rc.read_text()
    sec = text.index('name = "steer_rate_cmd"')
    head, tail = text[:sec], text[sec:]
    unit = tail.index('unit = "rad/s"')
    end = tail.index("[[", unit) if "[[" in tail[unit:] else tail.index("\n[", unit)
    block = tail[unit:end]
    import re

    def to_deg(m: re.Match) -> str:
        return f"{m.group(1)} = {float(m.group(2)) * k:.6f}"

    block = re.sub(r"^(lower|upper|rate_limit) = (-?[0-9.]+)", to_deg, block, flags=re.M)
    block = block.replace('unit = "rad/s"', 'unit = "deg/s"', 1)
    vf = tmp_path / "rc_deg.toml"
    vf.write_text(head + tail[:unit] + block + tail[end:])
    return vf, sim, own


def test_a_vehicle_files_own_csv_and_its_simulated_logs_train_and_calibrate(
    tmp_path: Path,
) -> None:
    rc, sim, own = _rc_logs(tmp_path)
    model = tmp_path / "rc.npz"
    res = runner.invoke(
        app, ["train", "--vehicle", str(rc), "--data", str(sim), "--data", str(own),
              "--out", str(model), "--epochs", "1", "--quiet"]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    from nnilqr.dynamics import load

    layouts = load(model).metadata["provenance"]["layouts"]
    assert [lay["format"] for lay in layouts] == ["nnilqr-parquet", "csv"]
    # validate without --vehicle reads the CSV as the model's vehicle file says
    res = runner.invoke(app, ["validate", "--model", str(model), "--data", str(own)])
    assert res.exit_code == 0, res.output
    assert f"logs read as the model's vehicle file says: {rc}" in res.output
    res = runner.invoke(  # a --vehicle the model was not made for is refused, not ignored
        app, ["validate", "--model", str(model), "--vehicle", "warthog", "--data", str(own)]
    )
    assert res.exit_code == 2 and "--vehicle warthog does not fit" in res.output
    # logged commands beyond the file's bounds are named (and kept)
    tight = tmp_path / "tight.toml"
    tight.write_text(rc.read_text().replace("lower = -3.0 ", "lower = -0.05").replace(
        "upper = 3.0 ", "upper = 0.05"))  # fmt: skip
    res = runner.invoke(
        app, ["train", "--vehicle", str(tight), "--data", str(own), "--out",
              str(tmp_path / "t.npz"), "--epochs", "1"]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "steer_rate_cmd:" in res.output and "outside the rc_car's bounds [-0.05, 0.05]" in (
        " ".join(res.output.split())
    )
    out = tmp_path / "plant.toml"
    args = ["calibrate", "--vehicle", str(rc), "--data", str(own), "--out", str(out),
            "--window-s", "2", "--max-evals", "2"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "format auto -> csv" in res.output
    res = runner.invoke(app, args)  # the plant file exists now: --force to replace it
    assert res.exit_code == 2 and "pass --force" in res.output
    assert runner.invoke(app, [*args, "--force"]).exit_code == 0


def test_a_deg_per_s_command_reaches_the_model_in_rad_per_s(tmp_path: Path) -> None:
    from nnilqr import logs, vehicles
    from nnilqr.cli import _layout

    vf, sim, own = _rc_logs(tmp_path, deg=True)
    deg = vehicles.get(str(vf))
    rc = vehicles.get(str(vehicles.EXAMPLES_DIR / "rc_car.toml"))
    assert deg.spec.upper == pytest.approx(rc.spec.upper)  # bounds converted at load
    s = deg.spec
    ds, reps = logs.load_dataset([own], "auto", s.state_names, s.control_names, s.dt,
                                 layout=_layout(deg, "auto", None, None))  # fmt: skip
    ref, _ = logs.load_dataset([sim], "auto", s.state_names, s.control_names, s.dt)
    j = s.control_names.index("steer_rate_cmd")
    assert np.abs(ref.u[:, j]).max() > 0.5  # the drive steers
    assert reps[0].implausible_rows == 0  # nothing removed as implausible
    np.testing.assert_allclose(ds.u[:, j], ref.u[: len(ds), j], atol=1e-6)


def test_a_wrong_time_unit_or_a_timeless_log(tmp_path: Path) -> None:
    csv = _generic_csv(tmp_path / "mine.csv", seconds=20)
    base = ["train", "--vehicle", "warthog", "--data", str(csv), "--out", str(tmp_path / "m.npz"),
            "--map", "v=speed", "--map", "w=yaw_rate", "--map", "v_cmd=cmd_lin",
            "--map", "w_cmd=cmd_ang", "--epochs", "1", "--quiet", "--force"]  # fmt: skip
    res = runner.invoke(app, [*base, "--time", "stamp_ms"])  # milliseconds read as seconds
    assert res.exit_code == 2
    assert "mine.csv" in res.output and "50 s apart" in res.output and "unit" in res.output
    res = runner.invoke(app, [*base, "--time", "stamp_ms:us"])  # ... and as microseconds
    assert res.exit_code == 2 and "5e-05 s apart" in res.output
    res = runner.invoke(app, [*base, "--row-dt", "0.05"])  # the rows' spacing, no column
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, base)  # neither: the message names both ways
    assert res.exit_code == 2 and "--time" in res.output and "--row-dt" in res.output


def test_track_caps_the_reference_speed_at_what_the_vehicle_may_drive(tmp_path: Path) -> None:
    path = tmp_path / "fast.csv"
    xs = np.linspace(0.0, 40.0, 81)
    path.write_text("x,y,v\n" + "".join(f"{x:.3f},0.0,9.0\n" for x in xs))
    res = runner.invoke(
        app, ["track", "--vehicle", "warthog", "--controller", "pure-pursuit", "--reference",
              str(path), "--out", str(tmp_path / "run")]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    flat = " ".join(res.output.split())
    assert "reference speed capped at" in flat and "the warthog's top speed" in flat
    assert "completed" in flat
    res = runner.invoke(
        app, ["track", "--vehicle", "warthog", "--controller", "pure-pursuit", "--reference",
              str(path), "--coords", "utm", "--out", str(tmp_path / "run2")]
    )  # fmt: skip
    assert res.exit_code == 2 and "--utm-zone" in res.output
    res = runner.invoke(
        app, ["track", "--vehicle", "warthog", "--controller", "pure-pursuit", "--reference",
              str(path), "--utm-zone", "14", "--out", str(tmp_path / "run3")]
    )  # fmt: skip
    assert res.exit_code == 2 and "--utm-zone is for --coords utm" in res.output


def test_track_that_does_not_complete_exits_3_and_says_why(tmp_path: Path) -> None:
    path = tmp_path / "straight.csv"
    xs = np.linspace(0.0, 20.0, 41)
    path.write_text("x,y,v\n" + "".join(f"{x:.3f},0.0,1.0\n" for x in xs))
    tight = tmp_path / "mpc.toml"  # off the path at once: a safe stop, then the time limit
    tight.write_text("[mpc]\nmax_cross_track = 0.001\n")
    out = tmp_path / "run"
    res = runner.invoke(
        app, ["track", "--vehicle", "warthog", "--controller", "ilqr-nominal", "--reference",
              str(path), "--mpc-config", str(tight), "--out", str(out)]
    )  # fmt: skip
    assert res.exit_code == 3, res.output
    flat = " ".join(res.output.split())
    assert "did not complete" in flat and "time limit" in flat and "safe stop" in flat
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["completed"] is False and metrics["reason"] == "time_limit"
    assert "20.0 m" in metrics["detail"], "the detail names how far it got of how far"
    assert (out / "log.parquet").exists(), "the files are written all the same"


def test_a_log_collected_with_another_vehicle_is_named(tmp_path: Path) -> None:
    from nnilqr import vehicles

    sim = tmp_path / "gem.parquet"
    res = runner.invoke(
        app, ["collect", "--vehicle", "gem", "--minutes", "0.2", "--quiet", "--out", str(sim)]
    )
    assert res.exit_code == 0, res.output
    rc = vehicles.EXAMPLES_DIR / "rc_car.toml"  # the same channel names as the GEM's
    res = runner.invoke(
        app, ["train", "--vehicle", str(rc), "--data", str(sim), "--epochs", "1",
              "--out", str(tmp_path / "rc.npz")]
    )  # fmt: skip
    flat = " ".join(res.output.split())
    assert "collected with the gem, not the rc_car" in flat
    res = runner.invoke(  # the log names its channels: a --map is not applied, and said so
        app, ["train", "--vehicle", "gem", "--data", str(sim), "--epochs", "1", "--map",
              "v=speed", "--out", str(tmp_path / "gem.npz")]
    )  # fmt: skip
    flat = " ".join(res.output.split())
    assert res.exit_code == 0, res.output
    assert flat.count("a log nnilqr wrote names its channels") == 1, "once per file"
    assert "not applied" in flat
