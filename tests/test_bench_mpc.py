"""The MPC, peer and batched benchmarks run in --smoke mode and write valid JSON.

No timing is asserted. What is asserted is what must hold whatever the machine: the JSON's
structure, ordered percentiles, usable solver statuses, the CasADi transcription matching the
JAX problem, and batched solves giving the one-at-a-time costs. The three scripts share one
tiny learned model (trained once, into a temporary cache) and run on the Warthog only.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MACHINE_KEYS = {"cpu", "cores", "python", "jax", "date_utc", "load_average", "xla_flags"}


@pytest.fixture(scope="module")
def model_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("bench_models")


def _run(script: str, out: Path, cache: Path) -> dict:
    # one tiny model and one persistent XLA cache shared by the three scripts (fewer compiles)
    env = dict(
        os.environ,
        NNILQR_BENCH_CACHE=str(cache),
        JAX_COMPILATION_CACHE_DIR=str(cache / "xla"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--smoke", "--vehicles", "warthog",
         "--out", str(out)],
        capture_output=True, text=True, timeout=900, check=False, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["smoke"] is True
    assert MACHINE_KEYS <= set(doc["machine"])
    assert len(doc["machine"]["load_average"]) == 3
    return doc


def _ordered(st: dict) -> bool:
    return st["min"] <= st["p50"] <= st["p90"] <= st["p99"] <= st["max"]


def test_bench_mpc_smoke(tmp_path, model_cache):
    doc = _run("bench_mpc.py", tmp_path / "mpc.json", model_cache)
    assert doc["models"]["warthog"]["path"].startswith(str(model_cache))
    rows = doc["latency"]
    assert sorted(r["backend"] for r in rows) == ["jax", "numba"]  # side by side, one run
    for row in rows:
        assert row["vehicle"] == "warthog" and row["N"] == 5 and row["iterations"] == 3
        assert row["warm_solved_steps"] >= 1
        assert _ordered(row["solve_ms"]) and _ordered(row["cpu_ms"])
        assert row["compile_s"] >= 0 and row["compile_cpu_s"] >= 0
    jax_row, numba_row = sorted(rows, key=lambda r: r["backend"])
    assert math.isclose(numba_row["mean_cost"], jax_row["mean_cost"], rel_tol=1e-6)
    assert {r["bounds"] for r in doc["clamp_vs_box"]} == {"box", "clamp"}
    assert any("speedup_cpu_p50" in e for e in doc["backends"])
    for r in doc["clamp_vs_box"]:
        assert math.isfinite(r["mean_cost"]) and r["mean_cost"] >= 0
    (prof,) = doc["profile"]
    stages = {r["stage"]: r for r in prof["stages"]}
    assert any(s.startswith("fused step") for s in stages)
    assert all(r["wall_ms"] >= 0 and r["cpu_ms"] >= 0 for r in prof["stages"])
    assert prof["status"] in ("CONVERGED", "MAX_ITERATIONS")
    (kprof,) = doc["kernel_profile"]  # the compiled kernel's passes, on its recorded solves
    assert kprof["vehicle"] == "warthog" and kprof["N"] == 5 and kprof["solves"] >= 1
    assert 1 <= kprof["mean_iterations"] <= 3 and kprof["mean_line_search_trials"] >= 0
    kstages = [r["stage"].strip() for r in kprof["stages"]]
    assert kstages[0].startswith("Solver.step") and any("backward" in k for k in kstages)
    assert all(0 <= r["cpu_ms_p50"] <= r["cpu_ms_p90"] for r in kprof["stages"])
    # the step outside its compiled solves: numba rows only, a part of the step
    assert jax_row["outside_kernel_cpu_ms"] is None
    outside = numba_row["outside_kernel_cpu_ms"]
    assert _ordered(outside) and 0 <= outside["p50"] <= numba_row["cpu_ms"]["max"]
    (study,) = doc["line_search"]  # replayed as recorded, then each command held
    held = [c["held"] for c in study["cases"]]
    # every recorded warm solve, and only those (the profiles' replays are not recorded)
    assert held == ["none", "v_cmd", "w_cmd"] and study["solves"] >= kprof["solves"]
    assert study["solves"] == numba_row["recorded_solves"] - numba_row["cold_start_solves"]
    for c in study["cases"]:
        assert len(c["trials_per_iteration"]) == 3
        assert c["trials_per_solve"] == pytest.approx(sum(c["trials_per_iteration"]))
        assert 0 <= c["full_step_share"] <= 1 and 0 <= c["failed_share"] <= 1
        assert math.isfinite(c["mean_cost"]) and c["mean_cost"] >= 0


def test_bench_peers_smoke(tmp_path, model_cache):
    doc = _run("bench_peers.py", tmp_path / "peers.json", model_cache)
    if importlib.util.find_spec("casadi") is None:
        assert "casadi" in doc["skipped"] and doc["rows"] == []
        return
    (check,) = doc["transcription"]
    assert check["max_abs_diff"] < 1e-8  # CasADi's gamma and cost are the JAX ones
    solvers = {s["solver"] for s in doc["summary"]}
    assert {"nnilqr_box", "nnilqr_numba_box", "nnilqr_clamp", "casadi_sqp_qrqp_3it",
            "ipopt_3it"} <= solvers  # fmt: skip
    for r in doc["rows"]:
        assert math.isfinite(r["cost"]) and r["cost"] >= 0
        assert r["wall_ms"] > 0
    for r in doc["rows"]:
        if r["solver"].startswith("nnilqr"):  # a warm solve never ends above its start
            assert r["cost"] <= r["cost_start"] * (1 + 1e-9)


def test_bench_batched_smoke(tmp_path, model_cache):
    doc = _run("bench_batched.py", tmp_path / "batched.json", model_cache)
    modes = [r["mode"] for r in doc["rows"]]
    assert modes[0].startswith("one at a time") and "jit(vmap(solve_pure))" in modes
    assert "one at a time (ilqr_numba.solve)" in modes
    for r in doc["rows"]:
        assert r["solves"] >= 1 and r["solves_per_s_cpu"] > 0
        assert r["max_rel_cost_diff_vs_single"] < 1e-6  # vmap and numba: the same problems
    loops = doc["closed_loops"]
    assert [(r["backend"], r["jobs"]) for r in loops] == [
        ("numba", 1),
        ("numba", 2),
        ("jax", 1),
        ("jax", 2),
    ]
    for r in loops:  # every scenario ran its periods on the plant, none fell back
        assert 0 < r["controller_cpu_s"] <= r["worker_cpu_s"]
        assert r["mpc_steps"] >= r["scenarios"] * (r["steps_per_scenario"] - 1)
        assert r["mpc_steps_per_s_wall"] > 0 and r["fallback_steps"] == 0
