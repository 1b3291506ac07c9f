"""The stress suite: its scenario table, the statistics and verdicts, a quick end-to-end run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps
from typer.testing import CliRunner

from nnilqr import faults, stress
from nnilqr.cli import app


def test_scenario_table_builds_on_each_vehicle() -> None:
    names = [s.name for s in stress.SCENARIOS]
    assert len(set(names)) == len(names)
    assert {s.family for s in stress.SCENARIOS} == {"speed", "friction", "actuation", "sensing"}
    for s in stress.SCENARIOS:
        for v in ("gem", "warthog"):
            if not s.applies(v):
                continue
            cfg = s.sim_config(v)
            assert cfg.gps is stress.SENSORS[s.sensors]
            if s.fault is None:
                assert cfg.faults == ()
            else:
                (f,) = cfg.faults
                assert f.kind == s.fault and f.start == 0.0 and math.isinf(f.duration)
    # the per-vehicle lag is each plant's own, the payload +50 %, the latency 100 ms
    lag = stress.scenario("lag-2x")
    assert lag.sim_config("warthog").faults[0].magnitude == 0.25
    assert lag.sim_config("gem").faults[0].magnitude == 0.1
    assert isinstance(stress.scenario("payload+50%").sim_config("gem").faults[0], faults.Payload)
    assert stress.scenario("gnss-latency").sim_config("gem").faults[0].magnitude == 0.1


def test_sensor_grades_and_terrains() -> None:
    assert stress.RTK.position_sigma < 0.03 < stress.VN300.position_sigma
    assert stress.scenario("nominal-vn300").sim_config("gem").gps == stress.VN300
    # terrains apply to the vehicle whose plant knows them only
    assert stress.scenario("sand").applies("warthog")
    assert not stress.scenario("sand").applies("gem")
    tasks = stress.plan(
        stress.StressConfig(vehicles=("gem", "warthog"), scenarios=("sand",), seeds=2)
    )
    assert {t.vehicle for t in tasks} == {"warthog"}
    # Stanley has no law for a skid-steer robot
    assert "stanley" not in {t.controller for t in tasks}


def test_bad_configuration_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown stress scenario 'mud'"):
        stress.StressConfig(scenarios=("mud",))
    with pytest.raises(ValueError, match="seeds must be an integer >= 2"):
        stress.StressConfig(seeds=1)
    with pytest.raises(ValueError, match="controllers must be from"):
        stress.StressConfig(controllers=("mpc",))
    with pytest.raises(ValueError, match="model file"):
        stress.StressConfig(models={"gem": "/nonexistent/gem.npz"})
    with pytest.raises(ValueError, match="sensors must be one of"):
        stress.Scenario("x", "sensing", "x", sensors="dgps")
    with pytest.raises(ValueError, match="speed_scale"):
        stress.Scenario("x", "speed", "x", speed_scale=-1.0)
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="grip must be positive"):
            stress.Scenario("x", "friction", "x", grip=bad)


_REF = stress.short_reference("gem", 8.0)


@settings(max_examples=30, deadline=None)
@given(scale=st.floats(1.0, 4.0), top=st.floats(2.0, 15.0))
def test_scaled_speed_respects_its_caps(scale: float, top: float) -> None:
    v0 = _REF.speed
    v = stress.scaled_speed(_REF, scale, top)
    assert v.shape == v0.shape and np.all(np.isfinite(v))
    assert np.all(v >= v0 - 1e-12)  # never below the paper's own speed
    assert np.all(v <= np.maximum(scale * v0, v0) + 1e-12)
    raised = v > v0 + 1e-12  # where it was raised it keeps the lateral and top-speed caps
    assert np.all(v[raised] ** 2 * np.abs(_REF.curvature[raised]) <= stress.LATERAL_LIMIT + 1e-9)
    assert np.all(v[raised] <= 0.95 * top + 1e-12)


def test_speed_scenario_raises_the_reference_speed() -> None:
    ref2 = stress.scenario("speed-2x").reference(_REF, 11.0)
    assert ref2.speed.max() > 1.5 * _REF.speed.max()
    np.testing.assert_array_equal(ref2.x, _REF.x)
    assert stress.scenario("nominal-rtk").reference(_REF, 11.0) is _REF


def test_ice_slow_reference_keeps_to_the_grip() -> None:
    """The slowed ice reference: the same path, never faster than the paper's, and within
    0.1 g in its bends and along it (speeding up and braking), where the paper's is not."""
    ref = stress.base_reference("gem", stress.StressConfig(vehicles=("gem",), seeds=2))
    sc = stress.scenario("ice-slow")
    assert sc.fault == "friction-change" and sc.magnitude == 0.2
    slow = sc.reference(ref, 11.0)
    np.testing.assert_array_equal(slow.x, ref.x)
    np.testing.assert_array_equal(slow.y, ref.y)
    assert np.all(slow.speed <= ref.speed + 1e-12)
    a = 0.1 * stress.G
    lateral = slow.speed**2 * np.abs(slow.curvature)
    assert lateral.max() <= a * (1 + 1e-9) < (ref.speed**2 * np.abs(ref.curvature)).max()
    along = np.abs(np.diff(slow.speed**2)) / (2.0 * np.diff(slow.s))
    assert along.max() <= a * (1 + 1e-9)
    assert slow.speed.max() > 0.5 * ref.speed.max()  # slowed where the ground needs it only
    assert stress.scenario("ice").reference(ref, 11.0) is ref


def test_interval_is_the_student_t_interval() -> None:
    a = [0.2, 0.25, 0.31, 0.22, 0.28]
    mean, lo, hi = stress.interval(a)
    half = sps.t.ppf(0.975, len(a) - 1) * np.std(a, ddof=1) / math.sqrt(len(a))
    assert mean == pytest.approx(np.mean(a))
    assert (lo, hi) == pytest.approx((mean - half, mean + half))
    assert math.isnan(stress.interval([0.3])[1]) and stress.interval([0.3])[0] == 0.3
    assert all(math.isnan(x) for x in stress.interval([]))
    assert stress.interval([0.5, 0.5, 0.5]) == (0.5, 0.5, 0.5)


def _row(controller: str, seed: int, ace: float, completed: bool = True) -> dict:
    return dict(
        vehicle="gem", scenario="ice", controller=controller, seed=seed, completed=completed,
        safe_stop=not completed, bad_commands=0, ace=ace, ace_measured=ace, mce=2 * ace,
        mve=0.5, solve_ms=1.0,
    )  # fmt: skip


def test_a_controller_that_does_not_complete_is_never_averaged_in() -> None:
    runs = [_row("lqr", 0, 0.2), _row("lqr", 1, 0.4), _row("lqr", 2, 9.0, completed=False)]
    runs += [_row("stanley", s, 5.0, completed=False) for s in range(3)]
    table = {r["controller"]: r for r in stress.summarize(runs)}
    assert table["lqr"]["status"] == "done 2/3"
    assert table["lqr"]["ace"] == pytest.approx(0.3)  # the failed seed's 9 m is left out
    assert table["lqr"]["safe_stops"] == 1
    assert table["stanley"]["status"] == "did not complete"
    assert math.isnan(table["stanley"]["ace"])


def test_verdicts_need_a_large_gap_with_intervals_apart() -> None:
    base = [_row("lqr", s, a) for s, a in enumerate((0.30, 0.31, 0.29, 0.30, 0.30))]
    win = [_row("nnilqr", s, a) for s, a in enumerate((0.10, 0.11, 0.09, 0.10, 0.10))]
    (v,) = stress.verdicts(stress.summarize(base + win))
    assert (v["verdict"], v["best_baseline"]) == ("win", "lqr")
    assert v["ace_change"] == pytest.approx(-2 / 3)
    # 40 % lower on average, but the seeds scatter so much that the intervals overlap: a tie
    wide = [_row("nnilqr", s, a) for s, a in enumerate((0.01, 0.5, 0.02, 0.3, 0.07))]
    assert stress.verdicts(stress.summarize(base + wide))[0]["verdict"] == "tie"
    worse = [_row("nnilqr", s, 0.33 + 0.001 * s) for s in range(5)]
    assert stress.verdicts(stress.summarize(base + worse))[0]["verdict"] == "loss"
    # no baseline completed every seed, nnilqr did: a win by completion, said as such
    (v,) = stress.verdicts(stress.summarize([*base[:4], _row("lqr", 4, 9.0, False), *win]))
    assert (v["verdict"], v["best_baseline"], v["note"]) == (
        "win",
        None,
        "no baseline completed every seed",
    )
    # nnilqr alone (no baseline ran): nothing to compare with
    assert stress.verdicts(stress.summarize(win))[0]["verdict"] == "no baseline"
    failed = [_row("nnilqr", 0, 0.1, completed=False), *win[1:]]
    assert stress.verdicts(stress.summarize(base + failed))[0]["verdict"] == "did not complete"


def test_ood_share_counts_scored_steps_above_the_threshold() -> None:
    import pandas as pd

    log = pd.DataFrame({"ood": [math.nan, 0.5, 1.5, 2.0, 0.9]})
    assert stress.ood_share(log) == pytest.approx(2 / 4)
    assert stress.ood_share(log, threshold=1.8) == pytest.approx(1 / 4)
    assert math.isnan(stress.ood_share(pd.DataFrame({"ood": [math.nan] * 3})))
    assert math.isnan(stress.ood_share(pd.DataFrame({"x": [1.0]})))


def test_quick_suite_end_to_end(tmp_path) -> None:
    config = stress.StressConfig.quick(jobs=2, progress=False)
    res = stress.run_suite(config)
    assert len(res["runs"]) == 2 * 2 * config.seeds
    assert [(r["scenario"], r["controller"]) for r in res["table"]] == [
        (s, c) for s in config.scenarios for c in config.controllers
    ]
    for r in res["runs"]:
        assert r["completed"], r
        assert r["bad_commands"] == 0
        assert math.isnan(r["ood"])  # baselines have no learned model to score
    nominal = [r for r in res["runs"] if r["scenario"] == "nominal-rtk"]
    fast = [r for r in res["runs"] if r["scenario"] == "speed-1.5x"]
    assert min(r["max_ref_speed"] for r in fast) > max(r["max_ref_speed"] for r in nominal)
    for r in res["table"]:
        assert r["status"] == "ok" and r["completed"] == config.seeds
        assert r["ace"] < 0.5, r  # closed-loop error bound with RTK-class sensing
        assert r["ace_lo"] <= r["ace"] <= r["ace_hi"]
    seeds = {r["seed"] for r in res["runs"]}
    assert seeds == set(range(config.seeds))
    written = stress.write(res, tmp_path)
    assert set(written) == {"json", "markdown", "sensing", "speed"}
    assert all(p.stat().st_size > 0 for p in written.values())
    back = json.loads(written["json"].read_text())
    assert len(back["runs"]) == len(res["runs"])
    assert "nominal-rtk" in written["markdown"].read_text()
    with pytest.raises(FileExistsError, match="--force"):
        stress.write(res, tmp_path)


def test_cli_help_list_and_bad_model() -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["stress", "--help"])
    assert r.exit_code == 0 and "--quick" in r.output
    r = runner.invoke(app, ["stress", "--list"])
    assert r.exit_code == 0
    for s in stress.SCENARIOS:
        assert s.name in r.output
    r = runner.invoke(app, ["stress", "--model", "gem", "--out", "/tmp/nnilqr-stress-unused"])
    assert r.exit_code == 2


def test_a_vehicle_file_is_stressed_on_the_track_it_is_given(tmp_path) -> None:
    """A user's vehicle has no built-in track: the error says how to name one, and --track
    takes the vehicle's name or the --vehicle text as its key."""
    from nnilqr import vehicles

    runner = CliRunner()
    rc = str(vehicles.EXAMPLES_DIR / "rc_car.toml")
    base = ["stress", "--vehicle", rc, "--controllers", "pure-pursuit", "--scenarios",
            "nominal-rtk", "--seeds", "2", "--jobs", "1"]  # fmt: skip
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and f"--track {rc}=PATH.csv" in " ".join(r.output.split())
    path = tmp_path / "loop.csv"
    th = np.linspace(0.0, 2 * np.pi, 120)
    path.write_text(
        "x,y,v\n" + "".join(f"{9 * math.cos(t):.3f},{6 * math.sin(t):.3f},1.5\n" for t in th)
    )
    r = runner.invoke(app, [*base, "--track", f"rc_car={path}", "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    runs = json.loads((tmp_path / "b" / "stress.json").read_text())["runs"]
    assert len(runs) == 2 and all(x["completed"] and x["vehicle"] == rc for x in runs)


def _tuned_dir(tmp_path):
    from nnilqr import tune

    folder = tmp_path / "tuned"
    folder.mkdir()
    (folder / "pure-pursuit.toml").write_text(
        tune.config_toml("pure-pursuit", "gem", {"min_lookahead": 4.5, "k_lookahead": 0.4})
    )
    return folder


def test_tuned_files_reach_the_built_controllers(tmp_path, monkeypatch) -> None:
    from nnilqr import baselines, experiments

    folder = _tuned_dir(tmp_path)
    config = stress.StressConfig.quick(scenarios=("nominal-rtk",), params=folder, seeds=2)
    settings, sources = stress.tuned(config)
    assert sources == {"gem": {"pure-pursuit": str(folder / "pure-pursuit.toml"),
                               "lqr": "defaults"}}  # fmt: skip
    built = []
    make = experiments.make_controller

    def spy(*args, **kw):
        built.append(make(*args, **kw))
        return built[-1]

    monkeypatch.setattr(experiments, "make_controller", spy)
    for task in stress.plan(config)[:: config.seeds]:  # one seed per controller
        row = stress.run_one(task, config, None, settings[(task.vehicle, task.controller)])
        assert row["completed"], row
    pp, lqr = built
    assert pp.params.min_lookahead == 4.5 and pp.params.k_lookahead == 0.4
    assert pp.params.max_lookahead == baselines.default_params("pure-pursuit", "gem").max_lookahead
    assert lqr.params == baselines.default_params("lqr", "gem")
    with pytest.raises(ValueError, match=r"StressConfig.params: .* is not a folder"):
        stress.StressConfig.quick(params=tmp_path / "missing")


def test_cli_params_folder_is_used_and_reported(tmp_path) -> None:
    folder = _tuned_dir(tmp_path)
    out = tmp_path / "out"
    args = ["stress", "--quick", "--scenarios", "nominal-rtk", "--controllers", "pure-pursuit",
            "--jobs", "1", "--params", str(folder), "--out", str(out)]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert f"gem pure-pursuit parameters: {folder / 'pure-pursuit.toml'}" in " ".join(
        r.output.split()
    )
    back = json.loads((out / "stress.json").read_text())
    assert back["params"] == {"gem": {"pure-pursuit": str(folder / "pure-pursuit.toml")}}
    assert back["config"]["params"] == str(folder)
    assert "Parameters: gem pure-pursuit:" in (out / "stress.md").read_text()
    (folder / "pure-pursuit.toml").write_text("[params]\nmin_lookahead = -2.0\n")
    r = CliRunner().invoke(app, [*args, "--force"])
    assert r.exit_code != 0
    assert "pure-pursuit.toml [params]" in r.output and "min_lookahead" in r.output


def test_tuned_nnilqr_file_sets_the_mpc_of_the_suite(tmp_path, monkeypatch) -> None:
    from nnilqr import experiments, tune

    folder = tmp_path / "tuned"
    folder.mkdir()
    (folder / "nnilqr.toml").write_text(
        tune.config_toml("nnilqr", "gem", {"horizon": 33, "cross_track": 2.75})
    )
    config = stress.StressConfig.quick(
        scenarios=("nominal-rtk",), controllers=("nnilqr",), params=folder
    )
    settings, sources = stress.tuned(config)
    assert sources == {"gem": {"nnilqr": str(folder / "nnilqr.toml")}}
    seen = {}

    class Built(Exception):
        pass

    def spy(*args, **kw):
        seen.update(kw)
        raise Built

    monkeypatch.setattr(stress.dynamics, "load_ensemble", lambda path: ("a model", "another"))
    monkeypatch.setattr(experiments, "make_controller", spy)
    task = stress.plan(config)[0]
    with pytest.raises(Built):
        stress.run_one(task, config, tmp_path / "m.npz", settings[("gem", "nnilqr")])
    assert seen["config"].horizon == 33 and seen["weights"].cross_track == 2.75
    assert seen["formulation"] == "frenet" and seen["model"] == "a model"
    assert seen["ensemble"] == ("a model", "another")  # every member: the step's spread


def test_baseline_params_add_each_baselines_other_file_as_its_own_row(tmp_path) -> None:
    """A second folder: each baseline with a file there runs again on it, as the row
    'name (label)', with the same seeds; the MPC is not repeated, a baseline without a file
    there is not either, and the verdict takes the best over every file."""
    from nnilqr import tune

    main = _tuned_dir(tmp_path)  # pure pursuit's file; LQR keeps its defaults
    other = tmp_path / "other"
    other.mkdir()
    (other / "pure-pursuit.toml").write_text(
        tune.config_toml("pure-pursuit", "gem", {"min_lookahead": 2.0, "k_lookahead": 0.25})
    )
    config = stress.StressConfig.quick(
        scenarios=("nominal-rtk",), params=main, baseline_params=(("alt", other),), seeds=2,
    )  # fmt: skip
    tasks = stress.plan(config)
    assert [t.label for t in tasks] == ["pure-pursuit"] * 2 + ["lqr"] * 2 + [
        "pure-pursuit (alt)"
    ] * 2
    assert [t.seed for t in tasks[-2:]] == [0, 1] and [t.index for t in tasks] == list(range(6))
    settings, sources = stress.tuned(config)
    assert sources["gem"]["pure-pursuit (alt)"] == str(other / "pure-pursuit.toml")
    assert settings[("gem", "pure-pursuit (alt)")].min_lookahead == 2.0
    assert settings[("gem", "pure-pursuit")].min_lookahead == 4.5
    row = stress.run_one(tasks[-1], config, None, settings[("gem", "pure-pursuit (alt)")])
    assert row["controller"] == "pure-pursuit (alt)" and row["variant"] == "alt"
    assert row["completed"]
    # the verdict picks the best baseline over both files
    base = {"vehicle": "gem", "scenario": "nominal-rtk", "status": "ok", "mve": 0.5}
    table = [
        {**base, "controller": "nnilqr", "ace": 0.05, "ace_lo": 0.04, "ace_hi": 0.06},
        {**base, "controller": "pure-pursuit", "ace": 0.20, "ace_lo": 0.19, "ace_hi": 0.21},
        {**base, "controller": "pure-pursuit (alt)", "ace": 0.06, "ace_lo": 0.055, "ace_hi": 0.07},
    ]
    (v,) = stress.verdicts(table)
    assert v["best_baseline"] == "pure-pursuit (alt)" and v["verdict"] == "tie"
    for bad in ((("", other),), (("a(b", other),), (("a", tmp_path / "none"),),
                (("a", other), ("a", main)), ("x",)):  # fmt: skip
        with pytest.raises(ValueError, match="baseline_params"):
            stress.StressConfig.quick(baseline_params=bad)
    only_mpc = tmp_path / "only-mpc"  # no baseline's file: a mistake, said so
    only_mpc.mkdir()
    (only_mpc / "nnilqr.toml").write_text(tune.config_toml("nnilqr", "gem", {"horizon": 40}))
    with pytest.raises(ValueError, match="holds no file of a selected baseline"):
        stress.StressConfig.quick(baseline_params=(("mpc", only_mpc),))
    padded = stress.StressConfig.quick(baseline_params=((" alt ", other),))
    assert padded.baseline_params == (("alt", other),)


def test_cli_baseline_params(tmp_path) -> None:
    from nnilqr import tune

    main, other = _tuned_dir(tmp_path), tmp_path / "other"
    other.mkdir()
    (other / "lqr.toml").write_text(tune.config_toml("lqr", "gem", {"q_e": 0.9}))
    out = tmp_path / "out"
    args = ["stress", "--quick", "--scenarios", "nominal-rtk", "--jobs", "1",
            "--params", str(main), "--baseline-params", f"speed-tuned={other}",
            "--out", str(out)]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    back = json.loads((out / "stress.json").read_text())
    assert [row["controller"] for row in back["table"]] == [
        "pure-pursuit",
        "lqr",
        "lqr (speed-tuned)",
    ]
    assert back["params"]["gem"]["lqr (speed-tuned)"] == str(other / "lqr.toml")
    assert back["config"]["baseline_params"] == [["speed-tuned", str(other)]]
    r = CliRunner().invoke(app, [*args[:-2], "--baseline-params", "x", "--out", str(out)])
    assert r.exit_code != 0 and "LABEL=DIR" in r.output
    twice = [*args[:-2], "--baseline-params", f"speed-tuned={main}", "--out", str(out)]
    r = CliRunner().invoke(app, twice)
    assert r.exit_code != 0 and "speed-tuned given twice" in " ".join(r.output.split())
