"""nnilqr vs CasADi (SQP with qrqp, IPOPT) on the identical MPC problems, in the same run.

For the GEM and the Warthog (learned MLP, cached by ``bench_mpc.learned_model``) and N = 30,
60, 100 at 3 iterations:

1. the MPC drives the plant in ``sim.run`` while every ``ilqr.solve`` call it makes is recorded
   (``x0``, warm start ``U0``, ``params``, bounds, ``mu0``): these are the problems, exactly as
   the closed loop posed them, warm start included;
2. the same error-state problem is written in CasADi symbolics (:func:`casadi_problem`: the same
   MLP weights and normalizer, the same ``gamma`` with its Frenet terms, ``jnp.interp`` of the
   reference window as an exact sum of ramps, the same cost, horizon and bounds), checked
   against the JAX functions on the recorded trajectories (max abs difference in the JSON; the
   run fails above 1e-8), and transcribed by multiple shooting (states and controls as
   variables, ``x_{t+1} = f(x_t, u_t)`` as equality constraints);
3. each recorded problem is solved by: nnilqr box (the MPC's settings, ``ilqr.solve`` in JAX),
   nnilqr numba box (the same solve by the compiled CPU kernel, the MPC's default backend,
   ``ilqr_numba.solve``), nnilqr clamp (the paper's bound handling), CasADi ``sqpmethod`` +
   ``qrqp`` (exact Hessian, ``max_iter`` 3), IPOPT capped at 3 and at 20 iterations. Every solver
   starts from the same warm start (peers: ``U0`` and its rollout). The cost each reaches is the
   cost of its controls *re-simulated* through the JAX dynamics (multiple shooting's iterate can
   violate the dynamics; its own objective and constraint violation are recorded too). Ratio =
   nnilqr time / peer time.

Times are wall and process CPU per solve (median over repeats); the machine is shared, so the
load average is recorded. Each (vehicle, N) case runs in a fresh spawned process (one process
compiling every case's solvers exhausted the kernel's memory maps, ``vm.max_map_count``).
Skips with a message (and writes a JSON saying so) when CasADi is not importable
(``pip install -e '.[bench]'``).

    python benchmarks/bench_peers.py [--smoke] [--out benchmarks/results/bench_peers.json]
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
import math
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
from bench_mpc import (
    TRACK,
    VEHICLES,
    TimedController,
    build_mpc,
    learned_model,
    machine_info,
    sim_config_for_steps,
)
from nnilqr import dynamics, ilqr, ilqr_numba, sim, tracks
from nnilqr import mpc as mpc_module
from nnilqr.vehicles import get as get_vehicle
from nnilqr.vehicles.gem import GemParams
from nnilqr.vehicles.tracking import FRENET_MIN_DENOMINATOR, TrackingProblem
from nnilqr.vehicles.tracking import rollout as tracking_rollout

try:
    import casadi as ca
except ImportError:  # benchmark-only extra
    ca = None

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_peers.json"


# ----------------------------------------------------------------------------- recording


def record_problems(
    vehicle: str, model: dynamics.MLPModel, horizon: int, iterations: int, steps: int
) -> list[dict[str, Any]]:
    """Run the closed loop and return every warm solve's inputs (step >= 1): the MPC's
    ``fused_step`` calls, with the error state and params it builds inside made explicit."""
    vdef = get_vehicle(vehicle)
    ref = tracks.load_reference(TRACK[vehicle], vehicle=vehicle, seed=0)
    mpc = build_mpc(vehicle, model, ref, horizon, iterations)
    timed = TimedController(mpc)
    calls: list[dict[str, Any]] = []
    original = mpc_module.fused_step

    def recorder(*args):  # type: ignore[no-untyped-def]  # fused_step's arguments, in order
        out = original(*args)
        problem, settings, U0, mu0, lower, upper = args[0], args[1], *args[11:]
        x0, params = mpc_module.solve_inputs(problem, *args[2:11])
        calls.append(
            {
                "step": len(timed.records),
                "x0": np.asarray(x0),
                "U0": np.asarray(U0),
                "params": jax.tree_util.tree_map(np.asarray, params),
                "lower": np.asarray(lower)[0],  # [m]: the MPC's bounds are the same each step
                "upper": np.asarray(upper)[0],
                "settings": settings,
                "mu0": float(mu0),
                "mpc_cost": float(out.cost),
                "X_solution": np.asarray(tracking_rollout(problem, x0, out.U, params)),
            }
        )
        return out

    mpc_module.fused_step = recorder
    try:
        sim.run(
            tracks.default_plant(vehicle),
            timed,
            ref,
            vdef.spec.state_names,
            seed=0,
            config=sim_config_for_steps(ref, steps, vdef.spec.dt),
        )
    finally:
        mpc_module.fused_step = original
    return [c for c in calls if c["step"] >= 1]


# ----------------------------------------------------------------------------- CasADi model


def _interp_coefficients(s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``c [K]`` with ``interp(z, s, v) = v_0 + sum_i c_i max(0, z - s_i)`` (clamped ends)."""
    slope = np.diff(v) / np.diff(s)
    c = np.empty_like(s)
    c[:-1] = slope - np.concatenate([[0.0], slope[:-1]])
    c[-1] = -slope[-1]
    return c


def _wrap(a: Any) -> Any:
    """``jnp.pi - jnp.mod(jnp.pi - a, 2 pi)`` in CasADi (floor-mod, as jnp.mod)."""
    z = math.pi - a
    return math.pi - (z - 2 * math.pi * ca.floor(z / (2 * math.pi)))


def casadi_problem(problem: TrackingProblem, model: dynamics.MLPModel) -> dict[str, Any]:
    """The tracking problem's ``gamma``, stage and terminal cost as CasADi functions.

    Parameters ``p`` (one column): ``[ref_s (K), kappa_0, c_kappa (K), v_0, c_speed (K), q (6),
    q_terminal (6), r (m), lever]``; see :func:`pack_params`. Returns ``{"f", "l", "lf", "np"}``.
    """
    if problem.weights.smooth:
        raise ValueError("casadi_problem: control-rate weights are not transcribed")
    n, m, K, dt = problem.n, problem.m, problem.horizon_points, problem.dt
    frenet = problem.formulation == "frenet"
    gem = problem.vehicle == "gem"
    geo = GemParams()
    act = {"relu": lambda z: ca.fmax(z, 0.0), "tanh": ca.tanh}.get(model.activation)
    if act is None:
        raise ValueError(f"casadi_problem: activation {model.activation!r} not transcribed")
    nz = model.normalizer
    in_mean, in_std = np.asarray(nz.in_mean), np.asarray(nz.in_std)
    out_mean, out_std = np.asarray(nz.out_mean), np.asarray(nz.out_std)
    mask, lin = np.asarray(nz.delta_mask), np.asarray(nz.linear)
    layers = [(np.asarray(W), np.asarray(b)) for W, b in model.weights]

    def mlp(xm: Any, u: Any) -> Any:
        z = (ca.vertcat(xm, u) - in_mean) / in_std
        h = z
        for W, b in layers[:-1]:
            h = act(ca.mtimes(W.T, h) + b)
        W, b = layers[-1]
        y = (ca.mtimes(W.T, h) + b + ca.mtimes(lin.T, z)) * out_std + out_mean
        return mask * xm + y

    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    n_p = K + 1 + K + 1 + K + 6 + 6 + m + 1
    p = ca.SX.sym("p", n_p)
    ref_s = p[0:K]
    k0, ck = p[K], p[K + 1 : 2 * K + 1]
    v0, cv = p[2 * K + 1], p[2 * K + 2 : 3 * K + 2]
    q, qT, r = p[3 * K + 2 : 3 * K + 8], p[3 * K + 8 : 3 * K + 14], p[3 * K + 14 : n_p - 1]
    b = p[n_p - 1]

    def interp(z: Any, base: Any, c: Any) -> Any:
        return base + ca.dot(c, ca.fmax(z - ref_s, 0.0))

    nv = 3 if gem else 2
    d, th, ve, dd, dth = x[0], x[1], x[2], x[3], x[4]
    vs = x[6 : 6 + nv]
    xm_next = mlp(vs[:2], u)
    if gem:
        phi_next = ca.fmin(ca.fmax(vs[2] + vs[1] * dt, -geo.max_steer), geo.max_steer)
        vs_next = ca.vertcat(xm_next, phi_next)

        def yaw(w: Any) -> Any:
            return w[0] * ca.tan(w[2]) / geo.wheelbase
    else:
        vs_next = xm_next

        def yaw(w: Any) -> Any:
            return w[1]

    v, v_next = vs[0], vs_next[0]
    accel = (v_next - v) / dt
    d_next = d + dd * dt
    th_next = _wrap(th + dth * dt)
    dd_next = v_next * ca.sin(th_next) + b * yaw(vs_next) * ca.cos(th_next)
    tail = []
    if frenet:
        s = x[6 + nv]
        kappa = interp(s, k0, ck)
        along = v * ca.cos(th) - b * yaw(vs) * ca.sin(th)
        s_next = s + along / ca.fmax(1.0 - kappa * d, FRENET_MIN_DENOMINATOR) * dt
        dvr = interp(s_next, v0, cv) - interp(s, v0, cv)
        ve_next = ve + (v_next - v) - dvr
        dve_next = accel - dvr / dt
        kappa_next = interp(s_next, k0, ck)
        along_next = v_next * ca.cos(th_next) - b * yaw(vs_next) * ca.sin(th_next)
        s_dot_next = along_next / ca.fmax(1.0 - kappa_next * d_next, FRENET_MIN_DENOMINATOR)
        dth_next = yaw(vs_next) - kappa_next * s_dot_next
        tail.append(s_next)
    else:
        ve_next = ve + accel * dt
        dve_next = accel
        dth_next = yaw(vs_next)
    x_next = ca.vertcat(d_next, th_next, ve_next, dd_next, dth_next, dve_next, vs_next, *tail)
    e = ca.vertcat(x[0], _wrap(x[1]), x[2:6])
    f = ca.Function("f", [x, u, p], [x_next])
    l_ = ca.Function("l", [x, u, p], [ca.dot(q, e * e) + ca.dot(r, u * u)])
    lf = ca.Function("lf", [x, p], [ca.dot(qT, e * e)])
    return {"f": f, "l": l_, "lf": lf, "np": n_p}


def pack_params(params: dict[str, Any]) -> np.ndarray:
    """The CasADi parameter column of :func:`casadi_problem` from a nnilqr ``params`` dict."""
    s = np.asarray(params["ref_s"], float)
    kap, spd = np.asarray(params["ref_curvature"], float), np.asarray(params["ref_speed"], float)
    return np.concatenate(
        [
            s,
            [kap[0]],
            _interp_coefficients(s, kap),
            [spd[0]],
            _interp_coefficients(s, spd),
            np.asarray(params["q"], float),
            np.asarray(params["q_terminal"], float),
            np.asarray(params["r"], float),
            [float(params.get("lever", 0.0))],
        ]
    )


def check_transcription(
    problem: TrackingProblem, cp: dict[str, Any], calls: list[dict[str, Any]]
) -> float:
    """Max abs difference of CasADi vs JAX dynamics and costs on the recorded trajectories."""
    worst = 0.0
    dyn = jax.jit(jax.vmap(problem.dynamics, in_axes=(0, 0, None, None)))
    cst = jax.jit(jax.vmap(problem.cost, in_axes=(0, 0, None, None)))
    for c in calls:
        X, U, pr = c["X_solution"][:-1], c["U0"], c["params"]
        pc = pack_params(pr)
        jx = np.asarray(dyn(X, U, 0, pr))
        jl = np.asarray(cst(X, U, 0, pr))
        cx = np.asarray(cp["f"].map(X.shape[0])(X.T, U.T, pc)).T
        cl = np.asarray(cp["l"].map(X.shape[0])(X.T, U.T, pc)).ravel()
        jt = float(problem.terminal_cost(c["X_solution"][-1], pr))
        ct = float(cp["lf"](c["X_solution"][-1], pc))
        worst = max(worst, float(np.max(np.abs(jx - cx))), float(np.max(np.abs(jl - cl))))
        worst = max(worst, abs(jt - ct))
    return worst


def casadi_solvers(
    cp: dict[str, Any], n: int, m: int, N: int, ipopt_caps: tuple[int, ...]
) -> dict[str, Any]:
    """Multiple-shooting NLP of horizon N; SQP (qrqp, 3 iterations) and capped IPOPTs."""
    X = ca.MX.sym("X", n, N + 1)
    U = ca.MX.sym("U", m, N)
    P = ca.MX.sym("P", cp["np"] + n)  # problem parameters, then x0
    p, x0 = P[: cp["np"]], P[cp["np"] :]
    fm = cp["f"].map(N)
    lm = cp["l"].map(N)
    J = ca.sum2(lm(X[:, :N], U, p)) + cp["lf"](X[:, N], p)
    g = ca.vertcat(X[:, 0] - x0, ca.vec(X[:, 1:] - fm(X[:, :N], U, p)))
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    nlp = {"x": w, "f": J, "g": g, "p": P}
    quiet_qp = {"print_iter": False, "print_header": False, "print_info": False}
    quiet_qp["error_on_fail"] = False
    sqp_opts = {
        "qpsol": "qrqp",
        "max_iter": 3,
        "qpsol_options": quiet_qp,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "print_time": False,
        "error_on_fail": False,
        "convexify_strategy": "regularize",
    }
    out = {"casadi_sqp_qrqp_3it": ca.nlpsol("sqp", "sqpmethod", nlp, sqp_opts)}
    for cap in ipopt_caps:
        opts = {
            "ipopt": {
                "max_iter": cap,
                "print_level": 0,
                "sb": "yes",
                "warm_start_init_point": "yes",
            },
            "print_time": False,
            "error_on_fail": False,
        }
        out[f"ipopt_{cap}it"] = ca.nlpsol(f"ipopt{cap}", "ipopt", nlp, opts)
    return out


# ----------------------------------------------------------------------------- solving


def _timed(fn: Any, repeats: int) -> tuple[Any, float, float]:
    wall, cpu, res = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return res, float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3


def resimulated_cost(problem: TrackingProblem, x0: Any, U: Any, params: Any) -> float:
    """Single-shooting cost of ``U`` from ``x0`` through the JAX dynamics."""
    X = np.asarray(_rollout_jit(problem)(jnp.asarray(x0), jnp.asarray(U), params))
    c = _cost_jit(problem)(jnp.asarray(X), jnp.asarray(U), params)
    return float(c)


_JITS: dict[Any, Any] = {}


def _rollout_jit(problem: TrackingProblem) -> Any:
    key = ("roll", id(problem))
    if key not in _JITS:
        from nnilqr.vehicles.tracking import rollout

        _JITS[key] = jax.jit(lambda x0, U, p: rollout(problem, x0, U, p))
    return _JITS[key]


def _cost_jit(problem: TrackingProblem) -> Any:
    key = ("cost", id(problem))
    if key not in _JITS:

        def total(X: Any, U: Any, p: Any) -> Any:
            t = jnp.arange(U.shape[0])
            stage = jax.vmap(problem.cost, in_axes=(0, 0, 0, None))(X[:-1], U, t, p)
            return jnp.sum(stage) + problem.terminal_cost(X[-1], p)

        _JITS[key] = jax.jit(total)
    return _JITS[key]


def _nnilqr_solve(problem: TrackingProblem, c: dict[str, Any], st: ilqr.Settings) -> Any:
    sol = ilqr.solve(
        problem.dynamics,
        problem.cost,
        problem.terminal_cost,
        c["x0"],
        c["U0"],
        c["params"],
        c["lower"],
        c["upper"],
        st,
        mu0=c["mu0"],
    )
    sol.U.block_until_ready()
    return sol


def compare(
    problem: TrackingProblem,
    calls: list[dict[str, Any]],
    solvers: dict[str, Any],
    repeats: int,
) -> list[dict[str, Any]]:
    """Solve every recorded problem with every solver; one row per (problem, solver)."""
    rows = []
    n, m = problem.n, problem.m
    for c in calls:
        x0, U0, pr = c["x0"], c["U0"], c["params"]
        lo, hi = c["lower"], c["upper"]
        N = U0.shape[0]
        box = c["settings"]
        clamp = dataclasses.replace(box, bounds="clamp")
        J0 = resimulated_cost(problem, x0, np.clip(U0, lo, hi), pr)
        for name, st in (("nnilqr_box", box), ("nnilqr_clamp", clamp)):
            run = functools.partial(_nnilqr_solve, problem, c, st)
            run()  # compile (clamp) / warm
            sol, w, cpu = _timed(run, repeats)
            rows.append(
                {"step": c["step"], "solver": name, "wall_ms": w, "cpu_ms": cpu,
                 "cost": resimulated_cost(problem, x0, sol.U, pr), "cost_start": J0,
                 "status": sol.status.name, "constraint_violation": 0.0}
            )  # fmt: skip
        # the compiled CPU kernel (the MPC's default backend) on the same problem
        run_nb = functools.partial(
            ilqr_numba.solve, problem, np.asarray(x0), np.asarray(U0), pr, np.asarray(lo),
            np.asarray(hi), box, mu0=float(c["mu0"]),
        )  # fmt: skip
        run_nb()  # compile or load from the disk cache
        sol, w, cpu = _timed(run_nb, repeats)
        rows.append(
            {"step": c["step"], "solver": "nnilqr_numba_box", "wall_ms": w, "cpu_ms": cpu,
             "cost": resimulated_cost(problem, x0, sol.U, pr), "cost_start": J0,
             "status": sol.status.name, "constraint_violation": 0.0}
        )  # fmt: skip
        X0 = np.asarray(_rollout_jit(problem)(jnp.asarray(x0), jnp.asarray(U0), pr))
        w0 = np.concatenate([X0.reshape(-1), np.clip(U0, lo, hi).reshape(-1)])
        lbx = np.concatenate([np.full(n * (N + 1), -np.inf), np.tile(lo, N)])
        ubx = np.concatenate([np.full(n * (N + 1), np.inf), np.tile(hi, N)])
        P = np.concatenate([pack_params(pr), x0])
        for name, solver in solvers.items():
            run_peer = functools.partial(solver, x0=w0, p=P, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
            res, w, cpu = _timed(run_peer, repeats)
            wopt = np.asarray(res["x"]).ravel()
            U = np.clip(wopt[n * (N + 1) :].reshape(N, m), lo, hi)
            stats = solver.stats()
            rows.append(
                {"step": c["step"], "solver": name, "wall_ms": w, "cpu_ms": cpu,
                 "cost": resimulated_cost(problem, x0, U, pr), "cost_start": J0,
                 "nlp_objective": float(res["f"]),
                 "constraint_violation": float(np.max(np.abs(np.asarray(res["g"])))),
                 "status": str(stats.get("return_status", "")),
                 "iterations": int(stats.get("iter_count", -1))}
            )  # fmt: skip
    return rows


def summarize(rows: list[dict[str, Any]], vehicle: str, N: int) -> list[dict[str, Any]]:
    """Per solver: median time, median cost, ratio to nnilqr box (time and cost)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["solver"], []).append(r)
    ref = by["nnilqr_box"]
    ref_ms = float(np.median([r["wall_ms"] for r in ref]))
    ref_cpu = float(np.median([r["cpu_ms"] for r in ref]))
    out = []
    for name, rs in by.items():
        cost_ratio = [a["cost"] / b["cost"] for a, b in zip(ref, rs, strict=True) if b["cost"] > 0]
        wall = float(np.median([r["wall_ms"] for r in rs]))
        cpu = float(np.median([r["cpu_ms"] for r in rs]))
        out.append(
            {
                "vehicle": vehicle,
                "N": N,
                "solver": name,
                "problems": len(rs),
                "median_wall_ms": wall,
                "median_cpu_ms": cpu,
                "median_cost": float(np.median([r["cost"] for r in rs])),
                "median_cost_start": float(np.median([r["cost_start"] for r in rs])),
                "median_cost_ratio_nnilqr_over_solver": float(np.median(cost_ratio)),
                "time_ratio_nnilqr_over_solver_wall": ref_ms / wall,
                "time_ratio_nnilqr_over_solver_cpu": ref_cpu / cpu,
                "max_constraint_violation": float(
                    np.max([r.get("constraint_violation", 0.0) for r in rs])
                ),
                "statuses": sorted({r["status"] for r in rs}),
            }
        )
    return out


def run_case(
    vehicle: str,
    N: int,
    n_problems: int,
    steps: int,
    repeats: int,
    minutes: float,
    epochs: int,
    ipopt_caps: tuple[int, ...],
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """One (vehicle, N) case (run in its own process): record ``n_problems`` warm MPC problems
    in a closed loop of ``steps``, check the CasADi transcription, solve them with every
    solver. Returns ``(rows, transcription check)``.

    Raises:
        RuntimeError: the CasADi transcription differs from the JAX problem.
    """
    model, _ = learned_model(vehicle, minutes, epochs)
    calls = record_problems(vehicle, model, N, 3, steps)
    pick = np.unique(np.linspace(0, len(calls) - 1, n_problems).round().astype(int))
    calls = [calls[i] for i in pick]
    vdef = get_vehicle(vehicle)
    problem, _ = vdef.tracking_problem(model, 128, "frenet")
    t0 = time.perf_counter()
    cp = casadi_problem(problem, model)
    err = check_transcription(problem, cp, calls)
    if not err < 1e-8:
        raise RuntimeError(f"CasADi transcription differs from JAX by {err:.3g}")
    solvers = casadi_solvers(cp, problem.n, problem.m, N, ipopt_caps)
    build_s = time.perf_counter() - t0
    rows = compare(problem, calls, solvers, repeats)
    for r in rows:
        r.update(vehicle=vehicle, N=N)
    check = {"vehicle": vehicle, "N": N, "max_abs_diff": err, "casadi_build_s": build_s}
    return rows, check


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print the table, write the JSON; returns the JSON document."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny size, for the test suite")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    parser.add_argument("--problems", type=int, default=None, help="recorded problems per case")
    parser.add_argument("--vehicles", nargs="+", default=list(VEHICLES), choices=VEHICLES)
    parser.add_argument("--horizons", nargs="+", type=int, default=None)
    args = parser.parse_args(argv)
    console = Console(width=200)
    machine = machine_info()
    doc: dict[str, Any] = {"benchmark": "bench_peers", "smoke": args.smoke, "machine": machine}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if ca is None:
        msg = (
            "casadi is not importable: pip install -e '.[bench]' (casadi>=3.6,<3.8; make bench "
            "installs it); skipped"
        )
        console.print(msg, style="yellow", markup=False)
        doc.update(skipped=msg, summary=[], rows=[])
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
        return doc
    machine["casadi"] = ca.__version__
    horizons = args.horizons or ([5] if args.smoke else [30, 60, 100])
    n_problems = args.problems or (1 if args.smoke else 8)
    steps = 6 if args.smoke else 120
    repeats = 1 if args.smoke else 3
    minutes, epochs = (0.5, 2) if args.smoke else (5.0, 40)
    ipopt_caps = (3,) if args.smoke else (3, 20)
    summary, all_rows, checks = [], [], []
    # every (vehicle, N) case in a fresh process: one process compiling every case's XLA
    # solvers and CasADi functions ran out of memory maps (vm.max_map_count) on N = 100
    ctx = multiprocessing.get_context("spawn")
    for vehicle in args.vehicles:
        learned_model(vehicle, minutes, epochs)  # train (or find) the model once, here
        for N in horizons:
            console.print(f"{vehicle} N={N}: closed loop, recording the solves")
            with ProcessPoolExecutor(1, mp_context=ctx) as pool:
                rows, check = pool.submit(
                    run_case, vehicle, N, n_problems, steps, repeats, minutes, epochs, ipopt_caps
                ).result()
            console.print(f"  transcription max |casadi - jax| = {check['max_abs_diff']:.2e}")
            checks.append(check)
            all_rows += rows
            summary += summarize(rows, vehicle, N)
    table = Table(title="Identical recorded MPC problems (warm start from the loop), 3 iterations")
    cols = "vehicle N solver problems wall_ms cpu_ms cost cost_start nnilqr/solver_time(cpu) "
    cols += "nnilqr/solver_cost max_|g| status"
    for c in cols.split():
        table.add_column(c.replace("_", " "), justify="right", no_wrap=True)
    for s in summary:
        table.add_row(
            s["vehicle"], str(s["N"]), s["solver"], str(s["problems"]),
            f"{s['median_wall_ms']:.2f}", f"{s['median_cpu_ms']:.2f}", f"{s['median_cost']:.4g}",
            f"{s['median_cost_start']:.4g}", f"{s['time_ratio_nnilqr_over_solver_cpu']:.3f}",
            f"{s['median_cost_ratio_nnilqr_over_solver']:.3f}",
            f"{s['max_constraint_violation']:.1e}", ",".join(s["statuses"])[:30],
        )  # fmt: skip
    console.print(table)
    machine["load_average_end"] = list(os.getloadavg())
    doc.update(transcription=checks, summary=summary, rows=all_rows)
    args.out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    console.print(f"wrote {args.out}")
    return doc


if __name__ == "__main__":
    main()
