"""Batched MPC solves: ``jax.vmap`` of ``ilqr.solve_pure`` over scenarios vs one at a time.

For the GEM and the Warthog tracking problems on the learned MLP (``bench_mpc.learned_model``),
N = 60 and the MPC's settings (box bounds, 3 iterations):

1. B scenarios are drawn along the benchmark track: a random arc length (its reference window,
   as the MPC cuts it, in ``params``), a perturbed error state (cross-track, heading and speed
   errors, steering for the GEM); a cold batched solve (30 iterations) gives each a plan;
2. the warm MPC-like problem is the next step: the state advanced one step under the plan's
   first command, the plan shifted by one as warm start;
3. these B warm problems are solved (a) one at a time with ``ilqr.solve`` (what ``MPC.step``
   calls with the JAX backend), (a') one at a time with ``ilqr_numba.solve`` (the compiled CPU
   kernel, the default backend) and (b) at once with ``jit(vmap(solve_pure))`` for several
   batch sizes; the costs are checked against the one-at-a-time JAX costs (max relative
   difference in the JSON).

Throughput is MPC solves per second of wall time and per second of process CPU time (the
machine is shared; CPU time is the figure to compare). One process, one XLA thread: a second
core would at best double the CPU-time figure (two processes, one batch each).

4. Closed loops, where vmap does not fit (the plants are MuJoCo / commonroad, not JAX): S
   scenarios (GNSS noise seeds) of T control periods each, ``sim.run`` with the plant, the
   estimator and the MPC, in a spawn process pool of 1 worker (one at a time) and of 2 (the
   machine's cores), for each solver backend (``--backends``, both by default, in the same
   run); each worker compiles its solver once, before the clock starts. Reported: MPC steps per
   second of wall time and of the workers' CPU time, the share of that CPU time spent inside
   the controller's steps (the rest is the plant, the sensors, the estimator and the run log),
   the solve-time median.

    python benchmarks/bench_batched.py [--smoke] [--backends numba jax]
        [--out benchmarks/results/bench_batched.json]
"""

from __future__ import annotations

import os

if "intra_op_parallelism_threads" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    ).strip()

import argparse
import dataclasses
import functools
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mpc import TRACK, VEHICLES, build_mpc, learned_model, machine_info, sim_config_for_steps
from nnilqr import dynamics, ilqr, ilqr_numba, sim, tracks
from nnilqr.mpc import MPC
from nnilqr.vehicles import get as get_vehicle
from nnilqr.vehicles.tracking import PathPoint

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_batched.json"


def _batched_solver(mpc: MPC, settings: ilqr.Settings, params: dict[str, Any]) -> Any:
    """``jit(vmap(solve_pure))`` over ``(x0 [B, n], U0 [B, N, m], params [B...], mu0 [B])``."""
    p = mpc.problem
    core = functools.partial(ilqr.solve_pure, p.dynamics, p.cost, p.terminal_cost, settings)
    axes = {k: (None if k == "model" else 0) for k in params}

    def solve(x0: Any, U0: Any, prm: Any, lo: Any, hi: Any, mu0: Any) -> Any:
        return jax.vmap(core, in_axes=(0, 0, axes, None, None, 0))(x0, U0, prm, lo, hi, mu0)

    return jax.jit(solve)


def scenarios(
    mpc: MPC, B: int, rng: np.random.Generator, cold_iterations: int = 30
) -> dict[str, Any]:
    """B warm MPC problems (module docstring, items 1-2) as stacked arrays."""
    p, ref = mpc.problem, mpc.reference
    x0s, prms = [], []
    for s in rng.uniform(0.0, 0.8 * ref.length, B):
        r0 = ref.sample(s)
        point = PathPoint(
            s=float(s), x=float(r0.x), y=float(r0.y), heading=float(r0.heading),
            curvature=float(r0.curvature), speed=float(r0.speed),
        )  # fmt: skip
        d, dth = rng.normal(0.0, 0.3), rng.normal(0.0, 0.05)
        pose = np.array(
            [
                r0.x - np.sin(r0.heading) * d,
                r0.y + np.cos(r0.heading) * d,
                r0.heading + dth,
            ]
        )
        v = max(float(r0.speed) + rng.normal(0.0, 0.3), 0.5)
        steer = float(rng.normal(0.0, 0.05)) if mpc._needs_steer else None
        x0s.append(np.asarray(p.error_state(pose, np.array([v, 0.0]), point, steer=steer)))
        prms.append(p.make_params(mpc._window_table(s), mpc.model_params, check=False))
    params = {k: (prms[0][k] if k == "model" else jnp.stack([q[k] for q in prms])) for k in prms[0]}
    N, m = mpc.config.horizon, p.m
    lo = jnp.broadcast_to(jnp.asarray(mpc.lower), (N, m))
    hi = jnp.broadcast_to(jnp.asarray(mpc.upper), (N, m))
    mid = jnp.clip(jnp.zeros((B, N, m)), lo, hi)
    cold = dataclasses.replace(mpc.config.settings, max_iterations=cold_iterations)
    sol = _batched_solver(mpc, cold, params)(
        jnp.asarray(np.stack(x0s)), mid, params, lo, hi, jnp.zeros(B)
    )
    step = jax.vmap(p.dynamics, in_axes=(0, 0, None, {k: (None if k == "model" else 0)
                                                     for k in params}))  # fmt: skip
    x1 = step(jnp.asarray(np.stack(x0s)), sol.U[:, 0], 0, params)
    U0 = jnp.concatenate([sol.U[:, 1:], sol.U[:, -1:]], axis=1)
    return {"x0": x1, "U0": U0, "params": params, "lower": lo, "upper": hi, "mu0": sol.mu}


def _take(sc: dict[str, Any], idx: Any) -> dict[str, Any]:
    prm = {k: (v if k == "model" else v[idx]) for k, v in sc["params"].items()}
    return {"x0": sc["x0"][idx], "U0": sc["U0"][idx], "params": prm, "mu0": sc["mu0"][idx]}


def bench_vehicle(
    vehicle: str,
    N: int,
    B_max: int,
    batch_sizes: list[int],
    minutes: float,
    epochs: int,
    cold_iterations: int = 30,
) -> list[dict[str, Any]]:
    """Rows for one vehicle: the one-at-a-time loop, then each batch size."""
    model, _ = learned_model(vehicle, minutes, epochs)
    ref = tracks.load_reference(TRACK[vehicle], vehicle=vehicle, seed=0)
    mpc = build_mpc(vehicle, model, ref, N, 3)
    p, s = mpc.problem, mpc.config.settings
    sc = scenarios(mpc, B_max, np.random.default_rng(0), cold_iterations)
    rows = []
    # (a) one at a time, as MPC.step calls it
    one = _take(sc, 0)
    ilqr.solve(p.dynamics, p.cost, p.terminal_cost, one["x0"], one["U0"], one["params"],
               mpc.lower, mpc.upper, s, mu0=one["mu0"]).U.block_until_ready()  # fmt: skip
    costs_single = []
    t0, c0 = time.perf_counter(), time.process_time()
    for b in range(B_max):
        q = _take(sc, b)
        sol = ilqr.solve(p.dynamics, p.cost, p.terminal_cost, q["x0"], q["U0"], q["params"],
                         mpc.lower, mpc.upper, s, mu0=q["mu0"])  # fmt: skip
        costs_single.append(float(sol.cost))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rows.append(
        {"vehicle": vehicle, "N": N, "mode": "one at a time (ilqr.solve)", "batch": 1,
         "solves": B_max, "compile_s": 0.0, "wall_s": wall, "cpu_s": cpu,
         "solves_per_s_wall": B_max / wall, "solves_per_s_cpu": B_max / cpu,
         "max_rel_cost_diff_vs_single": 0.0}
    )  # fmt: skip
    costs_single = np.asarray(costs_single)
    # (a') one at a time with the compiled kernel (what MPC.step calls with backend "numba")
    ilqr_numba.solve(p, np.asarray(one["x0"]), np.asarray(one["U0"]), one["params"],
                     mpc.lower, mpc.upper, s, mu0=float(one["mu0"]))  # fmt: skip
    costs_numba = []
    t0, c0 = time.perf_counter(), time.process_time()
    for b in range(B_max):
        q = _take(sc, b)
        sol = ilqr_numba.solve(p, np.asarray(q["x0"]), np.asarray(q["U0"]), q["params"],
                               mpc.lower, mpc.upper, s, mu0=float(q["mu0"]))  # fmt: skip
        costs_numba.append(float(sol.cost))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    diff = np.abs(np.asarray(costs_numba) - costs_single) / np.maximum(np.abs(costs_single), 1e-12)
    rows.append(
        {"vehicle": vehicle, "N": N, "mode": "one at a time (ilqr_numba.solve)", "batch": 1,
         "solves": B_max, "compile_s": 0.0, "wall_s": wall, "cpu_s": cpu,
         "solves_per_s_wall": B_max / wall, "solves_per_s_cpu": B_max / cpu,
         "max_rel_cost_diff_vs_single": float(np.max(diff))}
    )  # fmt: skip
    # (b) batched
    for B in batch_sizes:
        fn = _batched_solver(mpc, s, sc["params"])
        reps = max(1, B_max // B)
        parts = [_take(sc, np.arange(i * B, (i + 1) * B)) for i in range(reps)]
        t0 = time.perf_counter()
        q = parts[0]
        fn(q["x0"], q["U0"], q["params"], sc["lower"], sc["upper"], q["mu0"]).U.block_until_ready()
        first = time.perf_counter() - t0
        out_costs = []
        t0, c0 = time.perf_counter(), time.process_time()
        for q in parts:
            sol = fn(q["x0"], q["U0"], q["params"], sc["lower"], sc["upper"], q["mu0"])
            sol.U.block_until_ready()
            out_costs.append(np.asarray(sol.cost))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = reps * B
        got = np.concatenate(out_costs)
        diff = np.abs(got - costs_single[:n]) / np.maximum(np.abs(costs_single[:n]), 1e-12)
        rows.append(
            {"vehicle": vehicle, "N": N, "mode": "jit(vmap(solve_pure))", "batch": B,
             "solves": n, "compile_s": max(first - wall / reps, 0.0), "wall_s": wall,
             "cpu_s": cpu, "solves_per_s_wall": n / wall, "solves_per_s_cpu": n / cpu,
             "max_rel_cost_diff_vs_single": float(np.max(diff))}
        )  # fmt: skip
    return rows


#: tracking problems built in this (worker) process, so its solver compiles once
_PROBLEMS: dict[Any, Any] = {}


def closed_loop_task(
    vehicle: str, model_path: str, seed: int, steps: int, N: int, backend: str
) -> dict:
    """Worker task: one closed loop of ``steps`` periods (``sim.run``: plant, GNSS, EKF, MPC
    with N and 3 iterations on ``backend``) with GNSS noise ``seed``; its MPC steps, wall and
    CPU seconds, and the CPU seconds inside the controller's steps."""
    vdef = get_vehicle(vehicle)
    model = dynamics.load(model_path)
    ref = tracks.load_reference(TRACK[vehicle], vehicle=vehicle, seed=0)
    mpc = build_mpc(vehicle, model, ref, N, 3, cache=_PROBLEMS, backend=backend)
    if mpc.backend != backend:
        raise RuntimeError(
            f"{vehicle}: the MPC runs {mpc.backend}, not {backend}: {mpc.backend_note}"
        )
    timed = CpuTimed(mpc)
    t0, c0 = time.perf_counter(), time.process_time()
    result = sim.run(
        tracks.default_plant(vehicle),
        timed,
        ref,
        vdef.spec.state_names,
        seed=seed,
        config=sim_config_for_steps(ref, steps, vdef.spec.dt),
    )
    log = result.log
    return {
        "steps": len(log),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
        "controller_cpu_s": timed.cpu_s,
        "solve_ms": [float(v) for v in log["solve_ms"].to_numpy()[1:]],
        "fallback_steps": int(log["fallback"].sum()),
    }


class CpuTimed:
    """A controller that counts the process CPU time spent in its steps (``cpu_s``)."""

    def __init__(self, inner: MPC) -> None:
        self.inner, self.cpu_s = inner, 0.0

    def reset(self, *args: Any, **kw: Any) -> Any:
        return self.inner.reset(*args, **kw)

    def step(self, obs: Any) -> Any:
        c0 = time.process_time()
        out = self.inner.step(obs)
        self.cpu_s += time.process_time() - c0
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def closed_loop_pool(
    vehicle: str,
    model_path: str,
    scenarios: int,
    steps: int,
    N: int,
    jobs_list: list[int],
    backend: str,
) -> list[dict[str, Any]]:
    """Section 4 (module docstring): rows for each worker count in ``jobs_list``."""
    ctx = multiprocessing.get_context("spawn")  # JAX is not fork-safe
    pools = [ProcessPoolExecutor(1, mp_context=ctx) for _ in range(max(jobs_list))]
    rows = []
    try:
        t0 = time.perf_counter()  # start and compile every worker: a short loop each
        warm = [p.submit(closed_loop_task, vehicle, model_path, 10_000 + i, 3, N, backend)
                for i, p in enumerate(pools)]  # fmt: skip
        for f in warm:
            f.result()
        warm_s = time.perf_counter() - t0
        for jobs in jobs_list:
            t0 = time.perf_counter()
            futures = [pools[i % jobs].submit(closed_loop_task, vehicle, model_path, i, steps, N,
                                              backend)
                       for i in range(scenarios)]  # fmt: skip
            out = [f.result() for f in futures]
            wall = time.perf_counter() - t0
            n = sum(r["steps"] for r in out)
            solve = np.concatenate([r["solve_ms"] for r in out]) if n else np.zeros(0)
            rows.append(
                {"vehicle": vehicle, "N": N, "mode": f"closed loops, {jobs}-process pool",
                 "backend": backend, "jobs": jobs, "scenarios": scenarios,
                 "steps_per_scenario": steps, "mpc_steps": n, "wall_s": wall,
                 "worker_cpu_s": sum(r["cpu_s"] for r in out),
                 "controller_cpu_s": sum(r["controller_cpu_s"] for r in out),
                 "mpc_steps_per_s_wall": n / wall,
                 "mpc_steps_per_worker_cpu_s": n / max(sum(r["cpu_s"] for r in out), 1e-9),
                 "solve_ms_p50": float(np.median(solve)) if solve.size else float("nan"),
                 "fallback_steps": sum(r["fallback_steps"] for r in out),
                 "workers_start_and_compile_s": warm_s}
            )  # fmt: skip
    finally:
        for p in pools:
            p.shutdown()
    return rows


def _table(title: str, columns: str, cells: list[tuple[str, ...]]) -> Table:
    """A right-aligned rich table; ``columns`` space-separated (``_`` shown as a space)."""
    table = Table(title=title)
    for c in columns.split():
        table.add_column(c.replace("_", " "), justify="right", no_wrap=True)
    for row in cells:
        table.add_row(*row)
    return table


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print the table, write the JSON; returns the JSON document."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny size, for the test suite")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    parser.add_argument("--vehicles", nargs="+", default=list(VEHICLES), choices=VEHICLES)
    parser.add_argument(
        "--backends",
        nargs="+",
        default=["numba", "jax"],
        choices=["numba", "jax"],
        help="MPC solver backends of the closed loops (section 4), side by side",
    )
    args = parser.parse_args(argv)
    N = 5 if args.smoke else 60
    batch_sizes = [2] if args.smoke else [8, 64, 256]
    B_max = 4 if args.smoke else 256
    minutes, epochs = (0.5, 2) if args.smoke else (5.0, 40)
    console = Console(width=160)
    machine = machine_info()
    rows = []
    for vehicle in args.vehicles:
        console.print(f"{vehicle}: {B_max} scenarios, N={N}")
        cold = 3 if args.smoke else 30  # smoke: the warm settings, one compilation less
        rows += bench_vehicle(vehicle, N, B_max, batch_sizes, minutes, epochs, cold)
    console.print(
        _table(
            "MPC solves per second, box bounds, 3 iterations, 1 process, 1 XLA thread",
            "vehicle N mode batch solves compile_s solves/s_wall solves/s_cpu max_rel_cost_diff",
            [(r["vehicle"], str(r["N"]), r["mode"], str(r["batch"]), str(r["solves"]),
              f"{r['compile_s']:.1f}", f"{r['solves_per_s_wall']:.0f}",
              f"{r['solves_per_s_cpu']:.0f}", f"{r['max_rel_cost_diff_vs_single']:.1e}")
             for r in rows],
        )
    )  # fmt: skip
    loops = []
    scen, steps = (2, 5) if args.smoke else (8, 200)
    for vehicle in args.vehicles:
        _, info = learned_model(vehicle, minutes, epochs)
        for backend in args.backends:
            console.print(
                f"{vehicle}: {scen} closed loops of {steps} steps, {backend}, process pools"
            )
            loops += closed_loop_pool(vehicle, info["path"], scen, steps, N, [1, 2], backend)
    console.print(
        _table(
            "Closed loops (plant, GNSS, EKF, MPC) in a process pool, N, 3 iterations",
            "vehicle N backend workers scenarios mpc_steps wall_s steps/s_wall steps/s_cpu "
            "worker_cpu_s controller_share solve_p50_ms",
            [(r["vehicle"], str(r["N"]), r["backend"], str(r["jobs"]), str(r["scenarios"]),
              str(r["mpc_steps"]), f"{r['wall_s']:.1f}", f"{r['mpc_steps_per_s_wall']:.0f}",
              f"{r['mpc_steps_per_worker_cpu_s']:.0f}", f"{r['worker_cpu_s']:.1f}",
              f"{r['controller_cpu_s'] / max(r['worker_cpu_s'], 1e-9):.0%}",
              f"{r['solve_ms_p50']:.2f}")
             for r in loops],
        )
    )  # fmt: skip
    machine["load_average_end"] = list(os.getloadavg())
    doc = {
        "benchmark": "bench_batched",
        "smoke": args.smoke,
        "machine": machine,
        "rows": rows,
        "closed_loops": loops,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    console.print(f"wrote {args.out}")
    return doc


if __name__ == "__main__":
    main()
