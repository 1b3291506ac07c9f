"""Benchmark of the generic iLQR solver on a toy problem (kinematic car tracking a curve).

Measures, single-threaded XLA on CPU: compile time (first call minus the median warm call,
reported separately) and the median / p90 / max
wall time of a warm ``ilqr.solve`` call for horizons N = 30, 60, 100 and exactly 1, 3, 5
iterations (tolerances 0, so no early exit), each repeat with a new initial state and reference
phase (new ``x0`` and ``params``, no recompilation). Prints a rich table and writes JSON.

    python benchmarks/bench_ilqr.py [--smoke] [--out benchmarks/results/bench_ilqr.json]
"""

from __future__ import annotations

import os

# Single thread is faster for these sizes (measured); must be set before jax is imported.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
).strip()

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from nnilqr import ilqr

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info

DT = 0.1
WHEELBASE = 2.5
LOWER = jnp.array([-3.0, -0.5])  # acceleration m/s^2, steering angle rad
UPPER = jnp.array([2.0, 0.5])
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_ilqr.json"


def car(x: jax.Array, u: jax.Array, t: jax.Array, params: jax.Array) -> jax.Array:
    """Kinematic bicycle: x = (px, py, heading, speed) [4], u = (accel, steer) [2]."""
    th, v = x[2], x[3]
    return x + DT * jnp.array(
        [v * jnp.cos(th), v * jnp.sin(th), v * jnp.tan(u[1]) / WHEELBASE, u[0]]
    )


def reference(t: jax.Array, params: jax.Array) -> jax.Array:
    """Point on a sinusoidal road at step t; params = (phase [], speed [])."""
    s = params[1] * DT * t
    return jnp.array([s, 2.0 * jnp.sin(0.15 * s + params[0])])


def stage_cost(x: jax.Array, u: jax.Array, t: jax.Array, params: jax.Array) -> jax.Array:
    """Position tracking, speed tracking and control effort []."""
    e = x[:2] - reference(t, params)
    return e @ e + 0.5 * (x[3] - params[1]) ** 2 + 0.1 * u[0] ** 2 + 1.0 * u[1] ** 2


def terminal_cost(x: jax.Array, params: jax.Array) -> jax.Array:
    """Speed at the end of the horizon [] (the stage cost tracks the path)."""
    return 5.0 * (x[3] - params[1]) ** 2


def bench_one(N: int, iterations: int, repeats: int, rng: np.random.Generator) -> dict:
    """Compile time and warm solve-time statistics for one (N, iterations)."""
    settings = ilqr.Settings(max_iterations=iterations, cost_tolerance=0.0, step_tolerance=0.0)
    x0 = jnp.array([0.0, 0.5, 0.0, 4.0])
    U0 = jnp.zeros((N, 2))
    params = jnp.array([0.0, 5.0])
    # First call = trace + compile + one solve; compile time = first call - median warm call.
    t0, c0 = time.perf_counter(), time.process_time()
    ilqr.solve(
        car, stage_cost, terminal_cost, x0, U0, params, LOWER, UPPER, settings
    ).U.block_until_ready()
    first_call_s = time.perf_counter() - t0
    first_call_cpu_s = time.process_time() - c0
    traces = ilqr.trace_count()
    times, cpu_times, costs, statuses, iters = [], [], [], [], []
    for _ in range(repeats):
        x0_r = x0 + jnp.asarray(rng.normal(0.0, [0.3, 0.3, 0.05, 0.3]))
        p_r = jnp.array([rng.uniform(-0.3, 0.3), rng.uniform(4.0, 6.0)])
        t0, c0 = time.perf_counter(), time.process_time()
        sol = ilqr.solve(car, stage_cost, terminal_cost, x0_r, U0, p_r, LOWER, UPPER, settings)
        sol.U.block_until_ready()
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        costs.append(float(sol.cost))
        statuses.append(sol.status.name)
        iters.append(int(sol.iterations))
    if ilqr.trace_count() != traces:
        raise RuntimeError(
            "solve retraced on new x0/params: the benchmark is not measuring warm calls"
        )
    t = np.asarray(times) * 1e3
    c = np.asarray(cpu_times) * 1e3
    return {
        "N": N,
        "iterations": iterations,
        "repeats": repeats,
        "compile_s": max(first_call_s - float(np.median(times)), 0.0),
        "first_call_s": first_call_s,
        "compile_cpu_s": max(first_call_cpu_s - float(np.median(cpu_times)), 0.0),
        "median_cpu_ms": float(np.median(c)),
        "p90_cpu_ms": float(np.percentile(c, 90)),
        "median_ms": float(np.median(t)),
        "p90_ms": float(np.percentile(t, 90)),
        "max_ms": float(np.max(t)),
        "median_cost": float(np.median(costs)),
        "iterations_run": sorted(set(iters)),
        "statuses": sorted(set(statuses)),
    }


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print the table, write the JSON; returns the JSON document."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny size, for the test suite")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per case")
    args = parser.parse_args(argv)
    horizons = [10] if args.smoke else [30, 60, 100]
    iteration_counts = [1] if args.smoke else [1, 3, 5]
    repeats = args.repeats or (3 if args.smoke else 50)
    if repeats < 1:
        parser.error(f"--repeats must be >= 1, got {repeats}")
    rng = np.random.default_rng(0)
    cases = [(N, it) for N in horizons for it in iteration_counts]
    results = []
    console = Console(width=140)
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("iLQR benchmark", total=len(cases))
        for N, it in cases:
            progress.update(task, description=f"N={N} iterations={it}")
            results.append(bench_one(N, it, repeats, rng))
            progress.advance(task)
    table = Table(title="nnilqr.ilqr.solve: kinematic car (n=4, m=2), box bounds, 1 thread")
    columns = (
        "N",
        "iters",
        "compile s",
        "compile cpu s",
        "median ms",
        "p90 ms",
        "max ms",
        "median cpu ms",
        "cost",
        "status",
    )
    for col in columns:
        table.add_column(col, justify="right", no_wrap=True)
    for r in results:
        table.add_row(
            str(r["N"]),
            str(r["iterations"]),
            f"{r['compile_s']:.2f}",
            f"{r['compile_cpu_s']:.2f}",
            f"{r['median_ms']:.2f}",
            f"{r['p90_ms']:.2f}",
            f"{r['max_ms']:.2f}",
            f"{r['median_cpu_ms']:.2f}",
            f"{r['median_cost']:.2f}",
            ",".join(r["statuses"]),
        )
    console.print(table)
    machine = machine_info()
    machine["load_average_1m"] = os.getloadavg()[0]  # timings are wall clock: note the load
    doc = {"benchmark": "bench_ilqr", "smoke": args.smoke, "machine": machine, "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    console.print(f"wrote {args.out}")
    return doc


if __name__ == "__main__":
    main()
