"""End to end, quick: collect -> train -> track one short paper track per vehicle with our
controller and baselines -> Table I and the comparison table; plus the ablations' nominal
models, the real-log ablation's data path and the comparison arithmetic."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnilqr import experiments, logs, report, sim
from nnilqr.vehicles import gem as gem_vehicle
from nnilqr.vehicles import get as get_vehicle
from nnilqr.vehicles import warthog as warthog_vehicle

QUICK_CONTROLLERS = ("nnilqr", "pure-pursuit")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("paper")
    cfg = experiments.PaperConfig.quick(
        minutes=3.0,
        epochs=25,
        formulations=("frenet",),
        controllers=QUICK_CONTROLLERS,
        progress=False,
    )
    return out, experiments.paper(out, cfg)


def test_every_run_completes_within_bounds_and_a_loose_error(quick_run: tuple[Path, dict]) -> None:
    out, results = quick_run
    runs = results["runs"]
    assert {(r["vehicle"], r["track"], r["controller"]) for r in runs} == {
        ("gem", "gem-snake", "nnilqr"),
        ("gem", "gem-snake", "pure-pursuit"),
        ("warthog", "warthog-combination", "nnilqr"),
        ("warthog", "warthog-combination", "pure-pursuit"),
    }
    for r in runs:
        assert r["completed"], r
        assert r["out_of_bounds_commands"] == 0
        assert r["safe_stop_steps"] == 0 and r["fallback_steps"] < 0.02 * r["steps"]
        assert r["ace"] < 1.0 and r["mce"] < 3.0, r  # loose: a tiny model, a few epochs
        assert r["ave"] < 1.0
        assert r["formulation"] == ("frenet" if r["controller"] == "nnilqr" else "-")
        folder = experiments.run_dir(
            out, r["vehicle"], r["track"], r["controller"], r["formulation"]
        )
        log = pd.read_parquet(folder / "log.parquet")
        spec = get_vehicle(r["vehicle"]).spec
        U = log[[f"u_{n}" for n in spec.control_names]].to_numpy()
        assert np.all(np.isfinite(U))
        assert np.all(U >= spec.lower_array) and np.all(U <= spec.upper_array)


def test_report_files_schema_and_comparison_table(quick_run: tuple[Path, dict]) -> None:
    out, _ = quick_run
    results = json.loads((out / "results.json").read_text())
    keys = {
        "vehicle",
        "track",
        "formulation",
        "completed",
        "ace",
        "mce",
        "ave",
        "mve",
        "ace_measured",
        "solve_ms_p50",
        "solve_ms_p99",
        "fallback_steps",
        "safe_stop_steps",
        "controller",
    }
    for r in results["runs"]:
        assert keys <= set(r)
    assert {(p["vehicle"], p["track"]) for p in results["paper"]} >= {("warthog", "combination")}
    table = (out / "table.md").read_text()
    assert "| warthog | warthog-combination |" in table
    compare = table.split("## Controllers compared", 1)[1]
    header = next(line for line in compare.splitlines() if line.startswith("| vehicle"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols[2] == "controller" and "ACE (GPS)" in cols and "solve p99 ms" in cols
    assert "| gem | gem-snake | pure-pursuit | - |" in compare
    assert "| warthog | warthog-combination | pure-pursuit | - |" in compare
    assert "| gem | gem-snake | nnilqr | frenet |" in compare
    # one verdict per nnilqr run against the best completed baseline of its track
    comp = {(c["vehicle"], c["track"]): c for c in results["comparison"]}
    assert set(comp) == {("gem", "gem-snake"), ("warthog", "warthog-combination")}
    for (vehicle, track), c in comp.items():
        base = [
            r["ace"]
            for r in results["runs"]
            if r["vehicle"] == vehicle and r["track"] == track and r["formulation"] == "-"
        ]
        ours = next(
            r["ace"]
            for r in results["runs"]
            if r["vehicle"] == vehicle and r["track"] == track and r["controller"] == "nnilqr"
        )
        assert math.isclose(c["best_baseline_ace"], min(base))
        assert math.isclose(c["ace_reduction"], 1 - ours / min(base))
    html = (out / "report.html").read_text()
    assert "path.png" in html and "Controllers compared" in html
    for vehicle, track in (("gem", "gem-snake"), ("warthog", "warthog-combination")):
        overlay = out / vehicle / track / "paths.png"
        assert overlay.is_file() and f"{vehicle}/{track}/paths.png" in html
        assert (out / vehicle / "model.npz").is_file()


# ---------------------------------------------------------------------------- comparison maths
def _row(controller: str, formulation: str, ace: float, completed: bool = True) -> dict:
    return {
        "vehicle": "gem",
        "track": "gem-oval",
        "controller": controller,
        "formulation": formulation,
        "completed": completed,
        "ace": ace,
        "mce": 2 * ace,
        "ave": 0.3,
        "mve": 1.0,
        **{f"{k}_measured": 0.5 for k in ("ace", "mce", "ave", "mve")},
        "solve_ms_p50": 5.0,
        "solve_ms_p99": 9.0,
        "fallback_steps": 0,
        "safe_stop_steps": 0,
    }


def test_comparison_takes_the_best_completed_baseline() -> None:
    runs = [
        _row("nnilqr", "frenet", 0.20),
        _row("nnilqr", "paper", 0.40),
        _row("pure-pursuit", "-", 0.50),
        _row("lqr", "-", 0.10, completed=False),  # not completed: not a valid best
        _row("stanley", "-", 0.25),
        _row("ilqr-nominal", "frenet", 0.05),  # an ablation, not a baseline
    ]
    comp = {c["formulation"]: c for c in report.comparison(runs)}
    assert set(comp) == {"frenet", "paper"}
    assert comp["frenet"]["best_baseline"] == "stanley"
    assert math.isclose(comp["frenet"]["ace_reduction"], 1 - 0.20 / 0.25)  # 20 %
    assert not comp["frenet"]["target_met"]
    assert math.isclose(comp["paper"]["ace_reduction"], 1 - 0.40 / 0.25)  # negative: worse
    text = report.comparison_markdown(runs)
    assert "| gem | gem-oval | stanley | - | yes |" in text and "best baseline" in text
    assert "+60%" in text  # nnilqr (paper) 0.40 vs 0.25
    assert "20% lower" in text and "60% higher" in text and "NOT met" in text


def test_sim_to_real_table_pairs_the_two_models() -> None:
    runs = [_row("nnilqr", "frenet", 0.2), _row("ilqr-real", "frenet", 0.6)]
    for r in runs:
        r["vehicle"], r["track"] = "warthog", "warthog-combination"
    text = report.sim_to_real_markdown(runs)
    assert "| warthog | warthog-combination | frenet | 0.20 / 0.60 |" in text
    assert report.sim_to_real_markdown(runs[:1]) == ""


# ---------------------------------------------------------------------------- configuration
def test_controller_selection_is_validated() -> None:
    assert experiments.parse_controllers("all") == experiments.CONTROLLERS
    assert experiments.parse_controllers(" nnilqr, lqr ") == ("nnilqr", "lqr")
    with pytest.raises(ValueError, match=r"unknown controller.*'mpc'"):
        experiments.parse_controllers("nnilqr,mpc")
    with pytest.raises(ValueError, match="named twice"):
        experiments.parse_controllers("lqr,lqr")
    with pytest.raises(ValueError, match=r"PaperConfig.controllers"):
        experiments.PaperConfig(controllers=())
    cfg = experiments.PaperConfig(controllers=("stanley", "ilqr-real", "nnilqr"))
    assert cfg.controllers_for("warthog") == ("ilqr-real", "nnilqr")
    assert cfg.controllers_for("gem") == ("stanley", "nnilqr")
    assert "ilqr-nominal" not in experiments.DEFAULT_CONTROLLERS
    with pytest.raises(ValueError, match="not available for the warthog"):
        experiments.make_controller("stanley", "warthog", None)  # type: ignore[arg-type]


def test_unavailable_controllers_are_skipped_with_a_note(tmp_path: Path) -> None:
    """ilqr-real without the real logs, and Stanley (a front-axle law for a car) on the
    skid-steer Warthog: nothing runs, and the notes say why."""
    cfg = experiments.PaperConfig(
        vehicles=("warthog",),
        controllers=("ilqr-real", "stanley"),
        real_data=tmp_path / "absent",
        progress=False,
    )
    results = experiments.paper(tmp_path / "out", cfg)
    assert results["runs"] == []
    assert any("ilqr-real skipped" in n and "absent" in n for n in results["notes"])
    assert any("warthog" in n and "stanley" in n for n in results["notes"])
    assert "ilqr-real skipped" in (tmp_path / "out" / "table.md").read_text()


def test_real_warthog_log_is_found_and_pairs(real_data: Path) -> None:
    from nnilqr import logs

    path = experiments.real_log("warthog", real_data)
    assert path.name.startswith("warthog_dynamics_data__")
    ds, reports = logs.load_dataset([path], "warthog-paired", ("v", "w"), ("v_cmd", "w_cmd"), 0.05)
    assert ds.state_names == ("v", "w") and len(ds) > 10_000
    assert reports[0].rows_kept <= reports[0].rows_read


# ---------------------------------------------------------------------------- nominal models
def test_nominal_warthog_is_an_exact_first_order_lag_per_channel() -> None:
    nom = warthog_vehicle.WarthogNominal(v_tau=0.3, w_tau=0.2, w_gain=0.5)
    step = warthog_vehicle.nominal_model_step(nom)
    dt = get_vehicle("warthog").spec.dt
    x = jnp.zeros(2)
    u = jnp.array([2.0, 1.0])
    for k in range(1, 41):
        x = step(x, u, None)
        t = k * dt
        assert math.isclose(float(x[0]), 2.0 * (1 - math.exp(-t / 0.3)), rel_tol=1e-12)
        assert math.isclose(float(x[1]), 0.5 * (1 - math.exp(-t / 0.2)), rel_tol=1e-12)


def test_nominal_gem_channels_and_signs() -> None:
    g = gem_vehicle.GemNominal()
    step = gem_vehicle.nominal_model_step(g)
    dt = get_vehicle("gem").spec.dt
    # steering rate: exact first-order lag toward the command
    x = jnp.array([5.0, 0.0])
    for k in range(1, 11):
        x = step(x, jnp.array([0.0, 0.0, 0.5]), None)
        assert math.isclose(float(x[1]), 0.5 * (1 - math.exp(-k * dt / g.steer_tau)), rel_tol=1e-9)
    # throttle accelerates, capped by the motor power at speed; brake decelerates; released
    # pedals coast down (resistance, plus the smoothed dead bands' small creep)

    def hinge(x: float) -> float:  # the documented smoothed max(x, 0)
        w = g.deadband_width
        return w * math.log1p(math.exp(x / w))

    creep = g.drive_accel * hinge(-g.pedal_zero) / (1 - g.pedal_zero)  # released throttle
    drag_brake = g.brake_accel * hinge(-g.brake_zero) / (1 - g.brake_zero)  # released brake
    v = 6.0
    resist = g.resist_accel * math.tanh(v / 0.2) + g.drag * v * v

    def accel(u: list[float]) -> float:
        return (float(step(jnp.array([v, 0.0]), jnp.array(u), None)[0]) - v) / dt

    a_full = accel([1.0, 0.0, 0.0])  # capped by the motor power at 6 m/s
    assert math.isclose(a_full, g.power_accel / v - drag_brake - resist, rel_tol=1e-9)
    a_coast = accel([0.0, 0.0, 0.0])  # released pedals: resistance and the hinges' creep
    assert math.isclose(a_coast, creep - drag_brake - resist, rel_tol=1e-9) and a_coast < 0.0
    a_brake = accel([0.0, 1.0, 0.0])
    full_brake = g.brake_accel * hinge(1 - g.brake_zero) / (1 - g.brake_zero)
    assert math.isclose(a_brake, creep - full_brake - resist, rel_tol=1e-9)
    assert a_brake < -0.9 * g.brake_accel < 0.0 < a_full
    # at rest, a brake cannot reverse the car
    assert float(step(jnp.array([0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]), None)[0]) == 0.0


def test_nominal_gem_jacobian_matches_central_differences() -> None:
    step = gem_vehicle.nominal_model_step()
    f = jax.jit(lambda z: step(z[:2], z[2:], None))
    J = np.asarray(jax.jacfwd(f)(jnp.array([3.0, 0.1, 0.45, 0.0, 0.3])))
    z0 = np.array([3.0, 0.1, 0.45, 0.0, 0.3])
    h = 1e-6
    fd = np.column_stack(
        [
            (np.asarray(f(jnp.asarray(z0 + h * e))) - np.asarray(f(jnp.asarray(z0 - h * e))))
            / (2 * h)
            for e in np.eye(5)
        ]
    )
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-8)
    assert J[0, 2] > 0 and J[0, 3] <= 0  # throttle speeds up, brake slows down (~0 in dead band)
    # below the pedal's dead band the throttle still has a (small) positive derivative
    J0 = np.asarray(jax.jacfwd(f)(jnp.array([0.0, 0.0, 0.0, 0.0, 0.0])))
    assert J0[0, 2] > 0


@settings(max_examples=40, deadline=None)
@given(
    v=st.floats(0.0, 12.0),
    rate=st.floats(-1.2, 1.2),
    throttle=st.floats(0.0, 1.0),
    brake=st.floats(0.0, 1.0),
    rate_cmd=st.floats(-math.radians(60), math.radians(60)),
)
def test_nominal_gem_is_finite_and_never_reverses(
    v: float, rate: float, throttle: float, brake: float, rate_cmd: float
) -> None:
    step = gem_vehicle.nominal_model_step()
    out = np.asarray(step(jnp.array([v, rate]), jnp.array([throttle, brake, rate_cmd]), None))
    assert np.all(np.isfinite(out)) and out[0] >= 0.0
    assert min(rate, rate_cmd) - 1e-12 <= out[1] <= max(rate, rate_cmd) + 1e-12


def test_nominal_models_reject_bad_parameters() -> None:
    with pytest.raises(ValueError, match=r"GemNominal.steer_tau"):
        gem_vehicle.GemNominal(steer_tau=0.0)
    with pytest.raises(ValueError, match=r"GemNominal.pedal_zero"):
        gem_vehicle.GemNominal(pedal_zero=1.2)
    with pytest.raises(ValueError, match=r"WarthogNominal.w_gain"):
        warthog_vehicle.WarthogNominal(w_gain=float("nan"))
    with pytest.raises(ValueError, match="need a WarthogNominal"):
        warthog_vehicle.nominal_model_step(gem_vehicle.GemNominal())
    with pytest.raises(ValueError, match="unknown vehicle"):
        experiments.make_controller("ilqr-nominal", "truck", None)


def test_nominal_ilqr_warthog_left_offset_turns_right() -> None:
    """The ablation's MPC on the Warthog's nominal model: left of a straight path -> w_cmd < 0,
    right of it -> w_cmd > 0; commands within bounds."""
    from nnilqr.mpc import Observation
    from nnilqr.reference import Reference

    x = np.linspace(0, 60, 40)
    ref = Reference.from_xy(x, np.zeros_like(x), np.full(x.size, 2.0))
    mpc = experiments.make_controller("ilqr-nominal", "warthog", ref)
    spec = get_vehicle("warthog").spec
    for offset, sign in ((1.0, -1.0), (-1.0, 1.0)):
        mpc.reset()
        u, rec = mpc.step(Observation(0.0, np.array([10.0, offset, 0.0]), np.array([2.0, 0.0])))
        assert rec.status in ("converged", "max_iterations")
        assert np.sign(u[1]) == sign, (offset, u)
        assert np.all(u >= spec.lower_array) and np.all(u <= spec.upper_array)


def test_gem_left_offset_steers_right() -> None:
    """Sign check on the GEM problem with a learned-free toy model: left of the path -> right."""
    from nnilqr.mpc import MPC, MPCConfig, Observation
    from nnilqr.reference import Reference
    from nnilqr.vehicles import gem
    from nnilqr.vehicles.tracking import bicycle_problem

    def lag(xm: jnp.ndarray, u: jnp.ndarray, p: object) -> jnp.ndarray:
        accel = 3.0 * u[0] - 0.6 - 4.0 * u[1]
        return jnp.stack([xm[0] + accel * gem.SPEC.dt, xm[1] + 0.5 * (u[2] - xm[1])])

    cfg = MPCConfig(horizon=30, window_points=64)
    problem = bicycle_problem(
        lag,
        vehicle="gem",
        control_names=gem.SPEC.control_names,
        bounds=(gem.SPEC.lower, gem.SPEC.upper),
        weights=gem.DEFAULT_WEIGHTS,
        wheelbase=3.5,
        max_steer=0.37,
        dt=gem.SPEC.dt,
        horizon_points=cfg.window_points,
    )
    x = np.linspace(0, 80, 40)
    ref = Reference.from_xy(x, np.zeros_like(x), np.full(x.size, 6.0))
    mpc = MPC(problem, None, ref, gem.SPEC, cfg)
    for offset, sign in ((1.0, -1.0), (-1.0, 1.0)):
        mpc.reset()
        u, rec = mpc.step(
            Observation(0.0, np.array([10.0, offset, 0.0]), np.array([6.0, 0.0]), steer=0.0)
        )
        assert rec.status in ("converged", "max_iterations")
        assert np.sign(u[2]) == sign, (offset, u)
        assert not (u[0] > gem.GemParams().pedal_idle + 0.05 and u[1] > 0.05)


def test_cli_rejects_a_missing_model_and_unknown_controllers(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from nnilqr.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["track", "-v", "gem", "-r", "gem-oval", "-o", str(tmp_path / "t")])
    assert res.exit_code == 2 and "--model is required" in res.output
    res = runner.invoke(app, ["paper", "--controllers", "nnilqr,mpc", "-o", str(tmp_path / "p")])
    assert res.exit_code == 2 and "unknown controller" in res.output
    assert not (tmp_path / "p" / "results.json").exists()


# ---------------------------------------------------------------------------- parallel runs
def _tiny(jobs: int) -> experiments.PaperConfig:
    """Half a minute of Warthog data, 2 epochs, ours and a baseline on a run cut to ~6 s."""
    return experiments.PaperConfig(
        vehicles=("warthog",),
        minutes=0.5,
        epochs=2,
        formulations=("frenet",),
        controllers=("nnilqr", "pure-pursuit"),
        jobs=jobs,
        progress=False,
        sim=sim.SimConfig(time_limit_factor=0.05, time_limit_extra=3.0),
    )


def test_results_do_not_depend_on_the_number_of_workers(tmp_path: Path) -> None:
    """jobs=1 and jobs=2 (the two runs on two workers at once): the same model and the same
    numbers, but for the measured times; runs in the serial order; every phase timed. (About
    a minute of CPU: two spawned workers' imports, two trainings' and two solvers'
    compilations.)"""
    results, rows = {}, {}
    for jobs in (1, 2):
        results[jobs] = experiments.paper(tmp_path / f"j{jobs}", _tiny(jobs))
        rows[jobs] = [
            {k: v for k, v in r.items() if k not in experiments.TIMING_FIELDS}
            for r in results[jobs]["runs"]
        ]
    assert [r["controller"] for r in rows[1]] == ["nnilqr", "pure-pursuit"]
    assert rows[1][0]["steps"] > 50  # the runs did drive (cut by the time limit)
    assert rows[1] == rows[2]
    m1 = np.load(tmp_path / "j1" / "warthog" / "model.npz")
    m2 = np.load(tmp_path / "j2" / "warthog" / "model.npz")
    assert sorted(m1.files) == sorted(m2.files)
    for k in m1.files:  # the weights and normalizer (the metadata holds training times)
        if m1[k].dtype.kind == "f":
            np.testing.assert_array_equal(m1[k], m2[k])
    assert sum(m1[k].dtype.kind == "f" for k in m1.files) >= 6
    t = results[2]["timings"]
    assert t["jobs"] == 2 and results[1]["timings"]["jobs"] == 1
    for key in ("warthog_collect_s", "warthog_train_s", "collect_s", "train_s", "runs_s"):
        assert t[key] > 0, key
    for key in ("workers_start_s", "models_s", "runs_wall_s", "report_s"):
        assert 0 <= t[key] <= t["total_s"], key
    assert all(r["cpu_s"] > 0 and r["wall_s"] > 0 for r in results[2]["runs"])


def _spec(controller: str, formulation: str, index: int) -> experiments.RunSpec:
    return experiments.RunSpec("gem", "gem-oval", controller, formulation, index)


def test_a_worker_gets_runs_of_the_solver_it_compiled() -> None:
    frenet = ("gem", "nnilqr", "frenet")
    paper_ = ("gem", "nnilqr", "paper")
    ready = [
        _spec("nnilqr", "frenet", 0),
        _spec("nnilqr", "paper", 1),
        _spec("lqr", "-", 2),
        _spec("nnilqr", "frenet", 5),
    ]
    pick = experiments.pick_run
    assert pick(ready, set(), set()) == ready[0]  # iLQR first, serial order
    # the other worker compiled frenet: this one starts the paper solver
    assert pick(ready, set(), {frenet}) == ready[1]
    assert pick(ready, {paper_}, {frenet, paper_}) == ready[1]
    assert pick(ready[2:], {paper_}, {frenet, paper_}) == ready[2]  # a baseline, not a recompile
    # only runs of another worker's solver left: compile it a second time rather than idle
    assert pick(ready[3:], {paper_}, {frenet, paper_}) == ready[3]
    with pytest.raises(ValueError, match="no run"):
        pick([], set(), set())


def test_plan_lists_runs_in_the_serial_order() -> None:
    cfg = experiments.PaperConfig(tracks={"gem": ("gem-oval", "gem-eight"), "warthog": ()})
    specs = experiments.plan_runs(cfg, {"gem": ("nnilqr", "lqr")})
    assert [(s.track, s.controller, s.formulation) for s in specs] == [
        ("gem-oval", "nnilqr", "frenet"),
        ("gem-oval", "nnilqr", "paper"),
        ("gem-oval", "lqr", "-"),
        ("gem-eight", "nnilqr", "frenet"),
        ("gem-eight", "nnilqr", "paper"),
        ("gem-eight", "lqr", "-"),
    ]
    assert [s.index for s in specs] == list(range(6))
    assert specs[0].problem == ("gem", "nnilqr", "frenet") and specs[2].problem is None
    assert specs[3].label == "gem-eight: nnilqr (frenet)"


def test_worker_environment_is_single_threaded_and_restored(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with experiments._worker_environment():
        assert os.environ["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {experiments.WORKER_XLA_FLAGS}"
        assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"
    assert "OPENBLAS_NUM_THREADS" not in os.environ


@pytest.mark.parametrize("jobs", [0, -1, 1.5, True])
def test_jobs_is_validated(jobs: object) -> None:
    with pytest.raises(ValueError, match=r"PaperConfig\.jobs"):
        experiments.PaperConfig(jobs=jobs)  # type: ignore[arg-type]
    assert experiments.PaperConfig(jobs=3).workers == 3
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert experiments.PaperConfig().workers == cores


def test_models_trained_on_simulated_driving_carry_their_coverage() -> None:
    """`paper`, `stress` and `tune` train here: the model file keeps the training coverage,
    so the MPC scores every step (StepRecord.ood) and the stress table reports the share of
    steps outside it."""
    from nnilqr.coverage import Coverage

    model, _, log = experiments.train_on_simulated_driving("warthog", 0.3, 0, 2, progress=False)
    cov = Coverage.from_dict(model.metadata["coverage"])
    assert cov.names == (*model.state_names, *model.control_names)
    ds = logs.to_dataset(log, model.state_names, model.control_names)
    scores = cov.score(ds.x, ds.u)
    assert np.mean(scores <= 1.0) > 0.9  # the training data lies inside its own coverage
    far = cov.score(ds.x[:5] + 50.0, ds.u[:5])
    assert np.all(far > 1.0)


def _warthog_model(seed: int):  # -> dynamics.MLPModel
    """A random Warthog-shaped MLP (v, w) <- (v_cmd, w_cmd): what a cache must not confuse."""
    from nnilqr import dynamics

    spec = get_vehicle("warthog").spec
    layers = dynamics.init_weights(jax.random.PRNGKey(seed), (4, 8, 2))
    norm = dynamics.Normalizer(
        jnp.zeros(4), jnp.ones(4), jnp.zeros(2), jnp.ones(2), jnp.ones(2), jnp.zeros((4, 2))
    )
    return dynamics.MLPModel(layers, norm, spec.state_names, spec.control_names, dt=spec.dt)


def test_problem_cache_reuses_only_the_same_problem() -> None:
    """A cached problem serves a controller only when weights, window and model are the ones it
    was built from: other weights, another window or another model build another problem."""
    from nnilqr.mpc import MPCConfig
    from nnilqr.reference import Reference

    vdef = get_vehicle("warthog")
    x = np.linspace(0.0, 40.0, 40)
    ref = Reference.from_xy(x, np.zeros_like(x), np.full(x.size, 2.0))
    a, b = _warthog_model(0), _warthog_model(1)
    heavy = dataclasses.replace(vdef.default_weights, speed=5.0 * vdef.default_weights.speed)
    cache: dict = {}

    def problem(model, weights=None, points=128):
        mpc = experiments.make_mpc(
            "warthog", model, ref, cache=cache, weights=weights,
            config=MPCConfig(horizon=20, window_points=points),
        )  # fmt: skip
        return mpc.problem, mpc.trained_params

    p0, params0 = problem(a)
    assert problem(a)[0] is p0  # the same inputs: reused
    p_heavy = problem(a, heavy)[0]
    assert p_heavy is not p0 and p_heavy.weights == heavy
    assert problem(a, points=64)[0] is not p0
    p_b, params_b = problem(b)
    assert p_b is not p0
    got = jax.tree_util.tree_leaves(params_b)
    want = jax.tree_util.tree_leaves(params0)
    assert any(not np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert problem(a)[0] is p0 and problem(b)[0] is p_b  # both kept
