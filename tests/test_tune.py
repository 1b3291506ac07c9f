"""The tuner: its search spaces, the config files it writes, a tiny study end to end."""

from __future__ import annotations

import json
import tomllib

import pytest
from typer.testing import CliRunner

from nnilqr import baselines, control_config, tune, vehicles
from nnilqr.cli import app


def test_search_spaces_bracket_the_defaults() -> None:
    for controller, vehicle in (("nnilqr", "gem"), ("pure-pursuit", "gem"), ("stanley", "gem"),
                                ("lqr", "warthog")):  # fmt: skip
        space = tune.search_space(controller, vehicle)
        assert space, controller
        for p in space:
            assert p.low < p.default < p.high, p
    names = {p.name for p in tune.search_space("pure-pursuit", "gem")}
    assert {"k_lookahead", "min_lookahead"} <= names
    nn = {p.name: p for p in tune.search_space("nnilqr", "gem")}
    assert nn["horizon"].integer and nn["horizon"].default == vehicles.get("gem").default_horizon
    assert {"control.0", "control.1", "control.2", "cross_track"} <= set(nn)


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
    with pytest.raises(FileExistsError, match="--force"):
        tune.write(res, tmp_path)


def test_cli_help() -> None:
    r = CliRunner().invoke(app, ["tune", "--help"])
    assert r.exit_code == 0 and "--trials" in r.output
