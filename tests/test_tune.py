"""The tuner: its search spaces, the config files it writes, a tiny study end to end."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nnilqr import baselines, control_config, experiments, sim, tune, vehicles
from nnilqr.cli import app


def test_search_spaces_bracket_the_defaults() -> None:
    for controller, vehicle in (("nnilqr", "gem"), ("pure-pursuit", "gem"), ("stanley", "gem"),
                                ("lqr", "warthog")):  # fmt: skip
        space = tune.search_space(controller, vehicle)
        assert space, controller
        for p in space:
            if p.name.startswith("control_rate."):  # off by default: the floor of its range
                assert p.default == p.low == tune.RATE_OFF < p.high, p
            else:
                assert p.low < p.default < p.high, p
    names = {p.name for p in tune.search_space("pure-pursuit", "gem")}
    assert {"k_lookahead", "min_lookahead"} <= names
    nn = {p.name: p for p in tune.search_space("nnilqr", "gem")}
    assert nn["horizon"].integer and nn["horizon"].default == vehicles.get("gem").default_horizon
    assert {"control.0", "control.1", "control.2", "cross_track"} <= set(nn)


def test_command_rate_weights_are_searched_and_off_at_their_floor(tmp_path) -> None:
    nn = {p.name for p in tune.search_space("nnilqr", "warthog")}
    assert {"control_rate.0", "control_rate.1"} <= nn
    off = tune.build("nnilqr", "warthog", {"control_rate.0": tune.RATE_OFF,
                                             "control_rate.1": tune.RATE_OFF})  # fmt: skip
    assert off["weights"].control_rate is None  # the defaults: no rate penalty
    on = tune.build("nnilqr", "warthog", {"control_rate.0": 0.2, "control_rate.1": tune.RATE_OFF})
    assert on["weights"].control_rate == (0.2, 0.0)
    path = tmp_path / "nnilqr.toml"
    path.write_text(tune.config_toml("nnilqr", "warthog", {"control_rate.0": 0.2}))
    cc = control_config.effective(vehicles.get("warthog"), path)
    assert cc.weights.control_rate == pytest.approx((0.2, 0.0))


def test_build_applies_values_and_rejects_what_the_dataclass_rejects() -> None:
    s = tune.build("nnilqr", "gem", {"cross_track": 3.0, "control.0": 0.2, "horizon": 40})
    assert s["horizon"] == 40 and s["weights"].cross_track == 3.0
    assert s["weights"].control[0] == 0.2
    p = tune.build("stanley", "gem", {"k": 1.5})["params"]
    assert p.k == 1.5 and p.k_soft == baselines.default_params("stanley", "gem").k_soft
    with pytest.raises(ValueError, match="max_lookahead"):
        tune.build("pure-pursuit", "gem", {"min_lookahead": 10.0, "max_lookahead": 5.0})


def test_nnilqr_file_is_read_back_by_control_config(tmp_path) -> None:
    values = {"cross_track": 2.5, "heading": 1.5, "control.0": 0.07, "horizon": 45}
    path = tmp_path / "nnilqr.toml"
    path.write_text(tune.config_toml("nnilqr", "gem", values))
    cc = control_config.effective(vehicles.get("gem"), path)
    assert cc.mpc.horizon == 45
    assert cc.weights.cross_track == 2.5 and cc.weights.heading == 1.5
    assert cc.weights.control[0] == pytest.approx(0.07)
    # fixed MPC settings of every trial (TuneConfig.mpc_options) are kept in the file
    path.write_text(tune.config_toml("nnilqr", "gem", values, {"yaw_gain": True}))
    cc = control_config.effective(vehicles.get("gem"), path)
    assert cc.mpc.yaw_gain is True and cc.mpc.horizon == 45
    assert tune.values_from_file("nnilqr", "gem", path)["horizon"] == 45


def test_fixed_mpc_options_are_checked(tmp_path) -> None:
    model = tmp_path / "m.npz"
    model.write_bytes(b"")
    with pytest.raises(ValueError, match="only nnilqr"):
        tune.TuneConfig("gem", "lqr", mpc_options={"yaw_gain": True})
    with pytest.raises(ValueError, match="horizon is searched"):
        tune.TuneConfig("gem", "nnilqr", model=model, mpc_options={"horizon": 40})
    with pytest.raises(ValueError, match="mpc_options"):
        tune.TuneConfig("gem", "nnilqr", model=model, mpc_options={"no_such_knob": 1})
    with pytest.raises(ValueError, match=r"mpc_options.*yaw_gain"):
        tune.TuneConfig("gem", "nnilqr", model=model, mpc_options={"yaw_gain": "yes"})
    cfg = tune.TuneConfig("gem", "nnilqr", model=model, mpc_options={"yaw_gain": True})
    assert cfg.mpc_options == {"yaw_gain": True}
    with pytest.raises(ValueError, match="kinematic bicycle"):
        tune.TuneConfig("warthog", "nnilqr", model=model, mpc_options={"yaw_gain": True})
    # a start file's fixed settings are kept by a re-tune that names none, and must agree
    values = {"cross_track": 2.5, "horizon": 45}
    start = tmp_path / "nnilqr.toml"
    start.write_text(tune.config_toml("nnilqr", "gem", values, {"yaw_gain": True}))
    assert tune.mpc_options_from_file("gem", start) == {"yaw_gain": True}
    cfg = tune.TuneConfig("gem", "nnilqr", model=model, trials=3, start=start)
    assert cfg.mpc_options == {"yaw_gain": True}
    with pytest.raises(ValueError, match="fixes"):
        tune.TuneConfig("gem", "nnilqr", model=model, trials=3, start=start,
                        mpc_options={"yaw_gain": False})  # fmt: skip
    # what the settings loader refuses, the options refuse: another vehicle, a baseline's file
    with pytest.raises(ValueError, match="gem"):
        tune.mpc_options_from_file("warthog", start)
    other = tmp_path / "stanley.toml"
    other.write_text(tune.config_toml("stanley", "gem", {}))
    with pytest.raises(ValueError):
        tune.mpc_options_from_file("gem", other)
    paper = tmp_path / "paper.toml"
    paper.write_text('formulation = "paper"\n[mpc]\nyaw_gain = true\n')
    with pytest.raises(ValueError, match="frenet"):
        tune.mpc_options_from_file("gem", paper)


def test_bad_configuration_is_one_clear_error(tmp_path) -> None:
    with pytest.raises(ValueError, match="both training and evaluation"):
        tune.TuneConfig("gem", "lqr", train_tracks=("gem-oval",), eval_tracks=("gem-oval",))
    with pytest.raises(ValueError, match="cannot drive"):
        tune.TuneConfig("warthog", "stanley")
    with pytest.raises(ValueError, match="needs a model file"):
        tune.TuneConfig("gem", "nnilqr", model=tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="trials"):
        tune.TuneConfig("gem", "lqr", trials=0)
    cfg = tune.TuneConfig("gem", "lqr")
    assert not set(cfg.training) & set(cfg.evaluation)


def test_tiny_study_end_to_end(tmp_path) -> None:
    cfg = tune.TuneConfig(
        "gem", "pure-pursuit", trials=2, train_tracks=("s-curve:3",),
        eval_tracks=("s-curve:4",), progress=False,
    )  # fmt: skip
    res = tune.tune(cfg)
    assert len(res["trials"]) == 2
    defaults = {p.name: p.default for p in tune.search_space("pure-pursuit", "gem")}
    assert res["trials"][0]["values"] == pytest.approx(defaults)  # the defaults come first
    assert res["best"]["objective"] <= res["trials"][0]["objective"]
    for which in ("default", "tuned"):
        (run,) = res["evaluation"][which]["runs"]
        assert run["track"] == "s-curve:4" and run["completed"]
        assert 0.0 <= run["ace"] < 1.0
    paths = tune.write(res, tmp_path)
    data = tomllib.loads(paths["toml"].read_text())
    assert data["controller"] == "pure-pursuit"
    assert data["params"]["k_lookahead"] == pytest.approx(res["best"]["values"]["k_lookahead"])
    assert json.loads(paths["json"].read_text())["config"]["trials"] == 2
    back = baselines.load_params("pure-pursuit", "gem", paths["toml"])
    assert back == tune.build("pure-pursuit", "gem", res["best"]["values"])["params"]
    with pytest.raises(FileExistsError, match="--force"):
        tune.write(res, tmp_path)


def test_a_trials_runs_side_by_side_make_the_same_study() -> None:
    """``jobs``: each trial's runs (here two scenarios) in two worker processes; the trials,
    their runs, the best set and the evaluation are those of one process."""
    kw = dict(
        trials=3, train_tracks=("s-curve:3",), eval_tracks=("s-curve:4",),
        scenarios=("nominal-rtk", "speed-1.5x"), progress=False,
    )  # fmt: skip
    one = tune.tune(tune.TuneConfig("gem", "pure-pursuit", jobs=1, **kw))
    two = tune.tune(tune.TuneConfig("gem", "pure-pursuit", jobs=2, **kw))
    assert (one["workers"], two["workers"]) == (1, 2)
    assert len(two["trials"]) == 3 and two["trials"] == one["trials"]
    assert [r["scenario"] for r in two["trials"][0]["runs"]] == ["nominal-rtk", "speed-1.5x"]
    assert two["best"] == one["best"] and two["evaluation"] == one["evaluation"]
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match=r"TuneConfig\.jobs"):
            tune.TuneConfig("gem", "pure-pursuit", jobs=bad)


def test_scenarios_are_validated() -> None:
    with pytest.raises(ValueError, match="unknown stress scenario 'fog'"):
        tune.TuneConfig("gem", "lqr", scenarios=("fog",))
    with pytest.raises(ValueError, match="sand cannot run on the gem"):  # a Warthog terrain
        tune.TuneConfig("gem", "lqr", scenarios=("sand",))
    with pytest.raises(ValueError, match="each once"):
        tune.TuneConfig("gem", "lqr", scenarios=("speed-2x", "speed-2x"))
    with pytest.raises(ValueError, match="name one or more"):
        tune.TuneConfig("gem", "lqr", scenarios=())
    assert tune.TuneConfig("gem", "lqr").scenarios == ("nominal-rtk",)


def test_every_track_runs_under_every_scenario() -> None:
    cfg = tune.TuneConfig(
        "gem", "lqr", trials=1, train_tracks=("s-curve:3",), eval_tracks=("s-curve:4",),
        scenarios=("nominal-rtk", "speed-2x", "nominal-vn300"), progress=False,
    )  # fmt: skip
    settings = tune.build("lqr", "gem", {})
    res = tune.evaluate(cfg, settings, cfg.training, {}, {}, None)
    runs = {r["scenario"]: r for r in res["runs"]}
    assert list(runs) == ["nominal-rtk", "speed-2x", "nominal-vn300"]
    assert all(r["track"] == "s-curve:3" and r["completed"] for r in runs.values())
    # the conditions are the stress suite's: a faster reference, a coarser receiver
    assert runs["speed-2x"]["mve"] != runs["nominal-rtk"]["mve"]
    assert runs["nominal-vn300"]["ace"] > runs["nominal-rtk"]["ace"]
    mean = sum(r["ace"] + tune.MVE_WEIGHT * r["mve"] for r in runs.values()) / 3
    assert res["objective"] == pytest.approx(mean)
    # the speed error's weight is the config's: the same runs, scored with another
    heavy = dataclasses.replace(cfg, mve_weight=1.0)
    res2 = tune.evaluate(heavy, settings, heavy.training, {}, {}, None)
    assert res2["objective"] == pytest.approx(sum(r["ace"] + r["mve"] for r in runs.values()) / 3)
    for bad in (-0.1, float("nan"), True):
        with pytest.raises(ValueError, match=r"TuneConfig\.mve_weight must be >= 0"):
            dataclasses.replace(cfg, mve_weight=bad)


def test_the_shipped_tuned_files_load_for_their_vehicle_and_controller() -> None:
    root = Path(__file__).resolve().parents[1] / "tuned"
    files = sorted(root.glob("*/*.toml"))
    assert len(files) >= 12, files
    for path in files:
        data = tomllib.loads(path.read_text())
        vehicle, controller = data["vehicle"], data["controller"]
        assert path.stem == controller and path.parent.name.split("-")[0] == vehicle, path
        if controller == "nnilqr":
            cc = control_config.effective(vehicles.get(vehicle), path)
            assert cc.mpc.horizon >= 2, path
        else:
            assert baselines.load_params(controller, vehicle, path) is not None, path


def test_cli_help() -> None:
    r = CliRunner().invoke(app, ["tune", "--help"])
    assert r.exit_code == 0 and "--trials" in r.output


@pytest.mark.parametrize(
    ("controller", "vehicle"),
    [("pure-pursuit", "gem"), ("stanley", "gem"), ("lqr", "gem"), ("pure-pursuit", "warthog"),
     ("lqr", "warthog")],
)  # fmt: skip
def test_baseline_file_round_trips_through_load_params(tmp_path, controller, vehicle) -> None:
    space = tune.search_space(controller, vehicle)
    values = {p.name: p.low + 0.37 * (p.high - p.low) for p in space}  # not the defaults
    path = tmp_path / f"{controller}.toml"
    path.write_text(tune.config_toml(controller, vehicle, values))
    data = tomllib.loads(path.read_text())
    assert data["controller"] == controller and data["vehicle"] == vehicle
    built = tune.build(controller, vehicle, values)["params"]
    assert baselines.load_params(controller, vehicle, path) == built
    assert built != baselines.default_params(controller, vehicle)
    with pytest.raises(ValueError, match=r"this is a parameter file of the"):
        control_config.effective(vehicles.get(vehicle), path)


def test_tuned_files_are_found_per_vehicle(tmp_path) -> None:
    (tmp_path / "lqr.toml").write_text(tune.config_toml("lqr", "gem", {"q_e": 0.9}))
    (tmp_path / "warthog").mkdir()
    (tmp_path / "warthog" / "lqr.toml").write_text(tune.config_toml("lqr", "warthog", {"r_w": 2.0}))
    (tmp_path / "nnilqr.toml").write_text(tune.config_toml("nnilqr", "gem", {"horizon": 40}))
    assert experiments.tuned_file(tmp_path, "gem", "lqr") == tmp_path / "lqr.toml"
    assert experiments.tuned_file(tmp_path, "warthog", "lqr") == tmp_path / "warthog" / "lqr.toml"
    assert experiments.tuned_file(tmp_path, "gem", "stanley") is None
    assert experiments.tuned_file(tmp_path, "warthog", "nnilqr") is None  # the gem's file
    p, src = experiments.tuned_settings(tmp_path, "gem", "lqr")
    assert p.q_e == 0.9 and src == str(tmp_path / "lqr.toml")
    p, src = experiments.tuned_settings(tmp_path, "warthog", "lqr")
    assert p.r_w == 2.0 and src.endswith("warthog/lqr.toml")
    cc, _ = experiments.tuned_settings(tmp_path, "gem", "nnilqr")
    assert cc.mpc.horizon == 40
    assert experiments.tuned_settings(tmp_path, "gem", "ilqr-nominal") == (None, "defaults")
    assert experiments.tuned_settings(None, "gem", "lqr") == (None, "defaults")
    (tmp_path / "warthog" / "lqr.toml").write_text(tune.config_toml("lqr", "gem", {}))
    with pytest.raises(ValueError, match=r"warthog/lqr\.toml: vehicle = 'gem'"):
        experiments.tuned_settings(tmp_path, "warthog", "lqr")


def test_paper_runs_a_baseline_on_its_tuned_file(tmp_path, monkeypatch) -> None:
    tuned = tmp_path / "tuned"
    tuned.mkdir()
    (tuned / "pure-pursuit.toml").write_text(
        tune.config_toml("pure-pursuit", "warthog", {"min_lookahead": 3.25, "max_lookahead": 9.0})
    )
    built = []
    make = experiments.make_controller

    def spy(*args, **kw):
        ctrl = make(*args, **kw)
        built.append(ctrl)
        return ctrl

    monkeypatch.setattr(experiments, "make_controller", spy)
    monkeypatch.setattr(experiments, "_WORKER", experiments._WorkerState())
    cfg = experiments.PaperConfig(
        vehicles=("warthog",), controllers=("pure-pursuit", "lqr"), formulations=("frenet",),
        jobs=1, progress=False, params=tuned,
        sim=sim.SimConfig(time_limit_factor=0.05, time_limit_extra=3.0),
    )  # fmt: skip
    notes = []
    for c in cfg.controllers:
        settings, source = experiments.tuned_settings(cfg.params, "warthog", c)
        notes.append(source)
        spec = experiments.plan_runs(cfg, {"warthog": (c,)})[0]
        ref = tune.load_track("s-curve:3", "warthog")
        row, _, _ = experiments._run_job(spec, ref, None, cfg, tmp_path / "out", settings)
        assert row["controller"] == c
    assert notes == [str(tuned / "pure-pursuit.toml"), "defaults"]
    pp, lqr = built
    assert pp.params.min_lookahead == 3.25 and pp.params.max_lookahead == 9.0
    assert lqr.params == baselines.default_params("lqr", "warthog")
    with pytest.raises(ValueError, match=r"PaperConfig.params: .* is not a folder"):
        experiments.PaperConfig(params=tmp_path / "missing")
    # end to end, in a worker: the files used are notes of results.json and table.md
    cfg = experiments.PaperConfig(
        vehicles=("warthog",), controllers=("pure-pursuit",), formulations=("frenet",),
        jobs=1, progress=False, params=tuned, tracks={"warthog": ("warthog-combination",)},
        sim=sim.SimConfig(time_limit_factor=0.02, time_limit_extra=2.0),
    )  # fmt: skip
    res = experiments.paper(tmp_path / "paper", cfg)
    note = f"warthog: pure-pursuit parameters: {tuned / 'pure-pursuit.toml'}"
    assert note in res["notes"] and note in (tmp_path / "paper" / "table.md").read_text()
    (tuned / "nnilqr.toml").write_text(tune.config_toml("nnilqr", "warthog", {"horizon": 30}))
    both = dataclasses.replace(cfg, controllers=("nnilqr",), mpc_config=tuned / "nnilqr.toml")
    with pytest.raises(ValueError, match=r"both --mpc-config .* and .*nnilqr\.toml"):
        experiments.paper(tmp_path / "paper2", both)


def test_track_cli_runs_a_baseline_on_its_tuned_file(tmp_path, monkeypatch) -> None:
    folder = tmp_path / "tuned"
    folder.mkdir()
    (folder / "stanley.toml").write_text(tune.config_toml("stanley", "gem", {"k": 0.8}))
    ref = tune.load_track("s-curve:3", "gem")
    csv = tmp_path / "path.csv"
    csv.write_text("x,y,v\n" + "".join(f"{x},{y},{v}\n" for x, y, v in
                                       zip(ref.x, ref.y, ref.speed, strict=True)))  # fmt: skip
    built = []
    make = experiments.make_controller

    def spy(*args, **kw):
        built.append(make(*args, **kw))
        return built[-1]

    monkeypatch.setattr(experiments, "make_controller", spy)
    runner = CliRunner()
    args = ["track", "--vehicle", "gem", "--controller", "stanley", "--reference", str(csv)]
    r = runner.invoke(app, [*args, "--params", str(folder), "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert built[0].params.k == 0.8
    assert built[0].params.k_soft == baselines.default_params("stanley", "gem").k_soft
    assert f"stanley parameters: {folder / 'stanley.toml'}" in " ".join(r.output.split())
    r = runner.invoke(app, [*args, "--params", str(tmp_path), "--out", str(tmp_path / "r2")])
    assert r.exit_code == 2 and "no stanley.toml" in r.output
    r = runner.invoke(app, ["track", "--vehicle", "gem", "--controller", "ilqr-nominal",
                            "--reference", str(csv), "--params", str(folder),
                            "--out", str(tmp_path / "r3")])  # fmt: skip
    assert r.exit_code == 2 and "--mpc-config" in r.output


@pytest.mark.parametrize(
    ("controller", "vehicle"),
    [("nnilqr", "gem"), ("nnilqr", "warthog"), ("stanley", "gem"), ("lqr", "warthog")],
)
def test_values_from_file_inverts_the_file_written(tmp_path, controller, vehicle) -> None:
    space = tune.search_space(controller, vehicle)
    values = {p.name: p.low + 0.37 * (p.high - p.low) for p in space}  # not the defaults
    values = {p.name: round(values[p.name]) if p.integer else values[p.name] for p in space}
    path = tmp_path / f"{controller}.toml"
    path.write_text(tune.config_toml(controller, vehicle, values))
    back = tune.values_from_file(controller, vehicle, path)
    assert back.keys() == values.keys()
    assert back == pytest.approx(values, rel=1e-12)
    # the same settings again, through the controller's own build
    assert tune.build(controller, vehicle, back) == tune.build(controller, vehicle, values)


def test_values_from_file_clips_into_the_search_space(tmp_path) -> None:
    p = {q.name: q for q in tune.search_space("lqr", "gem")}["q_e"]
    path = tmp_path / "lqr.toml"
    path.write_text(tune.config_toml("lqr", "gem", {"q_e": 100.0 * p.high}))
    assert tune.values_from_file("lqr", "gem", path)["q_e"] == p.high
    # a rate penalty that is off reads as the range's floor (off)
    path = tmp_path / "nnilqr.toml"
    path.write_text(tune.config_toml("nnilqr", "warthog", {"control_rate.0": tune.RATE_OFF}))
    got = tune.values_from_file("nnilqr", "warthog", path)
    assert got["control_rate.0"] == tune.RATE_OFF


def test_start_is_the_second_trial_and_a_bad_start_is_refused(tmp_path) -> None:
    space = tune.search_space("pure-pursuit", "gem")
    values = {p.name: p.low + 0.6 * (p.high - p.low) for p in space}
    start = tmp_path / "pure-pursuit.toml"
    start.write_text(tune.config_toml("pure-pursuit", "gem", values))
    cfg = tune.TuneConfig(
        "gem", "pure-pursuit", trials=2, train_tracks=("s-curve:3",),
        eval_tracks=("s-curve:4",), start=start, progress=False,
    )  # fmt: skip
    res = tune.tune(cfg)
    assert res["trials"][1]["values"] == pytest.approx(values)
    assert res["config"]["start_values"] == pytest.approx(values)
    with pytest.raises(ValueError, match="trials must be >= 2"):
        tune.TuneConfig("gem", "pure-pursuit", trials=1, start=start)
    with pytest.raises(ValueError, match="stanley"):  # another controller's file
        tune.TuneConfig("gem", "stanley", trials=3, start=start)
    with pytest.raises(FileNotFoundError):
        tune.TuneConfig("gem", "pure-pursuit", trials=3, start=tmp_path / "none.toml")
    out = CliRunner().invoke(
        app, ["tune", "--vehicle", "warthog", "--controller", "lqr", "--start", str(start)]
    )
    assert out.exit_code != 0 and "pure-pursuit.toml" in out.output


def test_a_vehicle_file_without_tracks_is_told_to_name_them(tmp_path) -> None:
    """A user's vehicle has no built-in tracks: the error says how to name theirs."""
    rc = str(vehicles.EXAMPLES_DIR / "rc_car.toml")
    with pytest.raises(ValueError, match=r"no built-in tuning tracks: name them with --train"):
        tune.TuneConfig(rc, "pure-pursuit")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    for path, r in ((a, 6.0), (b, 8.0)):
        th = np.linspace(0.0, 2 * np.pi, 100)
        path.write_text(
            "x,y,v\n" + "".join(f"{r * math.cos(t):.3f},{r * math.sin(t):.3f},1.5\n" for t in th)
        )
    cfg = tune.TuneConfig(rc, "pure-pursuit", train_tracks=(str(a),), eval_tracks=(str(b),))
    assert cfg.train_tracks == (str(a),) and cfg.eval_tracks == (str(b),)
