"""MPC step latency in a real closed loop, clamp vs box bounds, and a profile of one step.

For the GEM and the Warthog, on a learned MLP trained on simulated joystick driving (cached, see
:func:`learned_model`), single-threaded XLA on CPU, both solver backends side by side
(``MPCConfig.backend``: ``"jax"``, the fused jitted step, and ``"numba"``, the compiled kernel
of ``nnilqr.ilqr_numba``; ``--backends`` picks them):

1. **Latency**: for N = 30, 60, 100 and 1, 3, 5 iLQR iterations, the MPC drives the plant in
   ``sim.run`` (GNSS, EKF, plant: warm starts come from the real previous step, not a repeated
   solve of one problem). Per step: ``StepRecord.solve_ms`` (the MPC's own wall figure,
   projection and solve included) and, measured by a thin wrapper around ``MPC.step``, the
   process CPU time of the same step. The machine is shared: wall time includes waiting for a
   core, CPU time does not, so both are reported with the load average before and after.
   Compile time is measured separately (first solve minus a warm solve, same shapes), and the
   cold first step (``cold_start_solves`` budgets) is excluded from the percentiles.
2. **Clamp vs box**: the same closed loop at the default N with ``bounds="clamp"`` (the paper)
   and ``"box"`` (default): mean plan cost per step, step time, tracking error.
3. **Profile** of one warm MPC step, stage by stage (the body of ``MPC.step`` replayed with a
   timer around each stage, on observations recorded in the closed loop), plus the jitted
   solve split into its pieces (derivatives, backward pass, one rollout) jitted alone, and the
   pure dispatch cost of a jitted call; and for the compiled kernel, its wrapper and its
   passes on the solves recorded in the closed loop (:func:`profile_kernel`).

    python benchmarks/bench_mpc.py [--smoke] [--out benchmarks/results/bench_mpc.json]
"""

from __future__ import annotations

import os

# Single thread is faster for these sizes (measured); must be set before jax is imported.
if "intra_op_parallelism_threads" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    ).strip()

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numba
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from nnilqr import dynamics, experiments, ilqr, ilqr_numba, sim, tracks
from nnilqr import mpc as mpc_module
from nnilqr.mpc import MPC, MPCConfig, Observation, StepRecord
from nnilqr.vehicles import get as get_vehicle
from nnilqr.vehicles.tracking import PathPoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_mpc.json"
#: learned models are cached here (never in git); override with NNILQR_BENCH_CACHE
CACHE = Path(os.environ.get("NNILQR_BENCH_CACHE", "/tmp/nnilqr_bench/models"))
TRACK = {"gem": "gem-snake", "warthog": "warthog-combination"}
VEHICLES = ("gem", "warthog")
BACKENDS = ("jax", "numba")


# ----------------------------------------------------------------------------- shared helpers


def stats_ms(values: Any) -> dict[str, float]:
    """min / p50 / p90 / p99 / max / mean of a sample in ms (NaN when empty)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {k: math.nan for k in ("min", "p50", "p90", "p99", "max", "mean")}
    return {
        "min": float(v.min()),
        "p50": float(np.percentile(v, 50)),
        "p90": float(np.percentile(v, 90)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


def learned_model(
    vehicle: str, minutes: float, epochs: int, seed: int = 0, cache: Path = CACHE
) -> tuple[dynamics.MLPModel, dict[str, Any]]:
    """The MLP trained on ``minutes`` of simulated joystick driving, cached as an npz file.

    Returns:
        ``(model, info)`` with the cache path and whether it was trained now.
    """
    path = cache / f"{vehicle}_{minutes:g}min_{epochs}ep_seed{seed}.npz"
    if path.exists():
        return dynamics.load(path), {"path": str(path), "trained_now": False}
    t0, c0 = time.perf_counter(), time.process_time()
    model, summary, _ = experiments.train_on_simulated_driving(
        vehicle, minutes, seed, epochs, progress=False
    )
    cache.mkdir(parents=True, exist_ok=True)
    dynamics.save(model, path)
    return model, {
        "path": str(path),
        "trained_now": True,
        "train_wall_s": time.perf_counter() - t0,
        "train_cpu_s": time.process_time() - c0,
        "epochs_run": int(summary.epochs_run),
        "best_val_loss": float(summary.best_val_loss),
    }


def sim_config_for_steps(reference: Any, steps: int, dt: float) -> sim.SimConfig:
    """A SimConfig whose time limit is ``steps`` control periods (sim.run's own formula)."""
    table = reference.table(max(reference.length / 4000, 0.05))
    mean_speed = max(float(np.mean(table.speed)), 0.5)
    factor = steps * dt * mean_speed / reference.length
    return sim.SimConfig(time_limit_factor=factor, time_limit_extra=0.0)


@dataclass
class TimedController:
    """Wraps a controller: records each step's observation, CPU time and wall time."""

    inner: MPC
    cpu_ms: list[float] = field(default_factory=list)
    wall_ms: list[float] = field(default_factory=list)
    observations: list[Observation] = field(default_factory=list)
    records: list[StepRecord] = field(default_factory=list)
    #: the arguments of each compiled-kernel solve (``ilqr_numba.Solver.step``), numba only
    kernel_calls: list[tuple] = field(default_factory=list)
    #: the closed-loop step of each recorded solve (0: the cold start's repeated solves)
    kernel_call_steps: list[int] = field(default_factory=list)
    #: per step, the CPU time of the MPC step outside its compiled solves (numba only)
    outside_ms: list[float] = field(default_factory=list)
    _solve_ms: float = 0.0  # this step's compiled solves, CPU ms
    _copy_ms: float = 0.0  # this step's recording of the solve arguments (not the MPC's)

    def __post_init__(self) -> None:
        kernel = self.inner._numba
        if kernel is None:
            return
        solve = kernel.step

        def recorded(*args: Any) -> Any:
            c0 = time.process_time()
            self.kernel_calls.append(
                tuple(np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in args)
            )
            self.kernel_call_steps.append(len(self.cpu_ms))
            c1 = time.process_time()
            out = solve(*args)
            self._copy_ms += (c1 - c0) * 1e3
            self._solve_ms += (time.process_time() - c1) * 1e3
            return out

        kernel.step = recorded  # type: ignore[method-assign]

    @property
    def warm_kernel_calls(self) -> list[tuple]:
        """The recorded solves of the warm steps (after the cold start's)."""
        return [c for c, k in zip(self.kernel_calls, self.kernel_call_steps, strict=True) if k]

    def stop_recording(self) -> None:
        """The kernel's own ``step`` again: the profiles that replay the recorded solves must
        not add to them."""
        kernel = self.inner._numba
        if kernel is not None and "step" in vars(kernel):
            del kernel.step

    @property
    def spec(self) -> Any:
        return self.inner.spec

    @property
    def name(self) -> str:
        return self.inner.name

    def reset(self, *args: Any, **kwargs: Any) -> None:
        self.inner.reset(*args, **kwargs)

    def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
        self._solve_ms = self._copy_ms = 0.0
        c0, t0 = time.process_time(), time.perf_counter()
        u, rec = self.inner.step(obs)
        cpu = (time.process_time() - c0) * 1e3 - self._copy_ms
        self.cpu_ms.append(cpu)
        self.wall_ms.append((time.perf_counter() - t0) * 1e3 - self._copy_ms)
        if self.inner._numba is not None:
            self.outside_ms.append(cpu - self._solve_ms)
        self.observations.append(obs)
        self.records.append(rec)
        return u, rec


def build_mpc(
    vehicle: str,
    model: dynamics.MLPModel,
    reference: Any,
    horizon: int,
    iterations: int,
    bounds: str = "box",
    formulation: str = "frenet",
    cache: dict | None = None,
    backend: str = "jax",
) -> MPC:
    """The MPC of ``experiments.make_mpc`` with a chosen horizon, budget, bound handling and
    solver backend."""
    vdef = get_vehicle(vehicle)
    config = MPCConfig(horizon=horizon, iterations=iterations, bounds=bounds, backend=backend)
    key = (vehicle, formulation)
    if cache is not None and key in cache:
        problem, params = cache[key]
    else:
        problem, params = vdef.tracking_problem(model, config.window_points, formulation)
        if cache is not None:
            cache[key] = (problem, params)
    return MPC(problem, params, reference, vdef.spec, config)


# ----------------------------------------------------------------------------- 1. latency


def compile_time(mpc: MPC) -> dict[str, float]:
    """Trace+compile time of the MPC's solve: first call minus a warm call, same shapes (JAX:
    ``mpc.fused_step``; Numba: the kernel, loaded from Numba's disk cache when it is there)."""
    window = mpc._window_table(0.0)
    point = window[0].copy()
    m = mpc.problem.m

    def call() -> None:
        if mpc._numba is not None:
            mpc._numba.step(
                np.zeros(3), np.zeros(2), point, 0.0, 0.0, np.zeros(m), 0.0, window,
                mpc.model_params, mpc.plan, 0.0, mpc.lower, mpc.upper,
            )  # fmt: skip
            return
        out = mpc_module.fused_step(
            mpc.problem, mpc._settings, np.zeros(3), np.zeros(2), point, 0.0, 0.0,
            np.zeros(m), 0.0, window, mpc.model_params, mpc.plan, 0.0, mpc._lower_N, mpc._upper_N,
        )  # fmt: skip
        jax.block_until_ready(out)

    traces = ilqr.trace_count()
    t0, c0 = time.perf_counter(), time.process_time()
    call()
    first, first_cpu = time.perf_counter() - t0, time.process_time() - c0
    warm, warm_cpu = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        call()
        warm.append(time.perf_counter() - t0)
        warm_cpu.append(time.process_time() - c0)
    return {
        "compile_s": max(first - float(np.median(warm)), 0.0),
        "compile_cpu_s": max(first_cpu - float(np.median(warm_cpu)), 0.0),
        "traced": ilqr.trace_count() > traces,
    }


def closed_loop(
    vehicle: str,
    model: dynamics.MLPModel,
    horizon: int,
    iterations: int,
    steps: int,
    bounds: str = "box",
    cache: dict | None = None,
    backend: str = "jax",
) -> tuple[dict[str, Any], TimedController]:
    """One closed-loop run of ``steps`` periods; latency statistics of the warm steps."""
    vdef = get_vehicle(vehicle)
    ref = tracks.load_reference(TRACK[vehicle], vehicle=vehicle, seed=0)
    mpc = build_mpc(vehicle, model, ref, horizon, iterations, bounds, cache=cache, backend=backend)
    comp = compile_time(mpc)
    timed = TimedController(mpc)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    result = sim.run(
        tracks.default_plant(vehicle),
        timed,
        ref,
        vdef.spec.state_names,
        seed=0,
        config=sim_config_for_steps(ref, steps, vdef.spec.dt),
    )
    run_s = time.perf_counter() - t0
    timed.stop_recording()
    log = result.log
    solve_ms = log["solve_ms"].to_numpy()
    status = log["status"].to_numpy()
    warm = np.arange(len(log)) > 0  # step 0 is the cold start (cold_start_solves budgets)
    solved = warm & np.isin(status, ["converged", "max_iterations"])
    cost = log["cost"].to_numpy()
    out = {
        "vehicle": vehicle,
        "track": TRACK[vehicle],
        "N": horizon,
        "iterations": iterations,
        "bounds": bounds,
        "backend": mpc.backend,
        "steps": len(log),
        "warm_solved_steps": int(solved.sum()),
        "recorded_solves": len(timed.kernel_calls),  # compiled solves in the loop (numba)
        "cold_start_solves": timed.kernel_call_steps.count(0),
        "fallback_steps": int(log["fallback"].sum()),
        "safe_stop_steps": int(log["safe_stop"].sum()),
        **comp,
        "cold_first_step_ms": float(solve_ms[0]),
        "solve_ms": stats_ms(solve_ms[solved]),
        "cpu_ms": stats_ms(np.asarray(timed.cpu_ms)[solved]),
        # the step's CPU time outside its compiled solves (error state, projection, window,
        # pedal maps, command checks, record); numba only
        "outside_kernel_cpu_ms": (
            stats_ms(np.asarray(timed.outside_ms)[solved]) if timed.outside_ms else None
        ),
        "mean_cost": float(np.nanmean(cost[solved])) if solved.any() else math.nan,
        "ace_true_m": float(result.metrics.to_dict().get("ace", math.nan)),
        "run_wall_s": run_s,
        "load_average_1m": [load0, os.getloadavg()[0]],
    }
    return out, timed


# ----------------------------------------------------------------------------- 3. profile


def _timeit(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """Median wall and CPU ms of ``fn()`` over ``repeats`` calls."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3


def profile_step(
    mpc: MPC, observations: list[Observation], repeats: int, aot: bool = True
) -> dict[str, Any]:
    """Stage-by-stage time of a warm MPC step (module docstring, item 3).

    ``mpc`` has just finished a closed loop (so it is warm: ``started``, a plan, ``s_prev``);
    each stage is timed on a few recorded observations. Stages that depend on the previous one
    get its output as input, so their sum approximates one step.
    """
    p = mpc.problem
    obs = observations[len(observations) // 2]
    pose = np.asarray(obs.pose, float)
    xm = np.asarray(obs.model_state, float)
    s_prev = float(mpc.s_prev if mpc.s_prev is not None else 0.0)
    proj_box: dict[str, Any] = {}

    def project() -> None:
        proj_box["p"] = mpc.reference.project(
            pose[0], pose[1], pose[2], s_prev=s_prev, window=mpc.config.projection_window
        )

    project()
    proj = proj_box["p"]
    point = PathPoint(
        s=float(proj.s),
        x=float(proj.x_ref),
        y=float(proj.y_ref),
        heading=float(proj.heading_ref),
        curvature=float(proj.curvature),
        speed=float(proj.speed),
    )
    steer = obs.steer if mpc._needs_steer else None
    point_arr = np.array([point.s, point.x, point.y, point.heading, point.curvature, point.speed])

    def window() -> Any:  # reference.sample (scipy splines) and the [K, 6] table
        return mpc._window_table(point.s)

    win = window()
    s = mpc._settings
    fused_args = (
        p, s, pose, xm, point_arr, 0.0 if steer is None else float(steer), 0.0, mpc.u_last,
        0.0, win, mpc.model_params, mpc.plan, mpc.mu, mpc._lower_N, mpc._upper_N,
    )  # fmt: skip

    def fused() -> Any:  # what MPC.step calls: one compiled call, one transfer back
        return jax.device_get(mpc_module.fused_step(*fused_args))

    out = fused()

    def post() -> Any:  # what MPC.step does with the result
        U = np.asarray(out.U)
        mpc._emit(U[0])
        return float(out.cost), mpc_module._shift(U, 1)

    # the solver core alone, on the same problem (ilqr's private jitted core, reused)
    x0 = p.error_state(pose, xm, point, steer=steer, accel=0.0)
    prm = p.make_params(win, mpc.model_params, check=False)
    U0 = jnp.asarray(mpc.plan)
    N = U0.shape[0]
    lo_d, hi_d = mpc._lower_N, mpc._upper_N
    mu_d = jnp.asarray(mpc.mu)
    fn = ilqr._solve_jit
    args = (p.dynamics, p.cost, p.terminal_cost, s, x0, U0, prm, lo_d, hi_d, mu_d)
    sol = fn(*args)
    sol.U.block_until_ready()

    def solve_jit() -> Any:  # the jitted core alone, inputs already on the device
        return fn(*args).U.block_until_ready()

    dyn_args = args[4:]
    compiled = fn.lower(*args).compile() if aot else None

    def solve_aot() -> Any:  # AOT-compiled executable: minimum Python dispatch
        return compiled(*dyn_args).U.block_until_ready()

    def error_state_eager() -> Any:  # for comparison: the error state op by op (pre-fusion)
        return p.error_state(pose, xm, point, steer=steer, accel=0.0).block_until_ready()

    # pieces of one iteration, jitted alone (each pays one dispatch)
    X = sol.X
    deriv = jax.jit(
        lambda X, U, pr: ilqr.derivatives(p.dynamics, p.cost, p.terminal_cost, X, U, pr)
    )
    d = deriv(X, sol.U, prm)
    du_lo, du_hi = lo_d - sol.U, hi_d - sol.U
    box = s.bounds == "box"
    bwd = jax.jit(
        lambda d, mu, a, b, k: ilqr.backward_pass(
            d, mu, a, b, k, box, s.qp_max_iterations, s.qp_tolerance
        )
    )
    bp = bwd(d, mu_d, du_lo, du_hi, sol.stats.k)
    roll = jax.jit(
        lambda X, U, k, K, pr: ilqr.rollout(
            p.dynamics, p.cost, p.terminal_cost, x0, X, U, k, K, 0.5, lo_d, hi_d, pr
        )
    )
    roll(X, sol.U, bp.k, bp.K, prm)
    nop = jax.jit(lambda x: x + 1.0)
    nop(x0).block_until_ready()

    stages = {
        "project (reference.project, scipy KD/spline)": project,
        "window (reference.sample, scipy splines; [K, 6] table)": window,
        "fused step (error state + params + iLQR in one jitted call, device_get)": fused,
        "post (emit, numpy shift)": post,
    }
    detail = {
        "jitted solve_pure alone, device inputs": solve_jit,
        **({"AOT-compiled executable call (compiles again)": solve_aot} if aot else {}),
        "error_state eager, op by op (what the fusion removed)": error_state_eager,
        "derivatives (jitted alone)": lambda: jax.block_until_ready(deriv(X, sol.U, prm)),
        "backward pass incl. box QP (jitted alone)": lambda: jax.block_until_ready(
            bwd(d, mu_d, du_lo, du_hi, sol.stats.k)
        ),
        "one rollout (jitted alone)": lambda: jax.block_until_ready(
            roll(X, sol.U, bp.k, bp.K, prm)
        ),
        "empty jitted call (dispatch floor)": lambda: nop(x0).block_until_ready(),
    }
    try:  # the same solve by the compiled kernel (MPCConfig.backend = "numba")
        kernel = ilqr_numba.Solver(p, s)
        nb_args = (
            pose, xm, point_arr, fused_args[5], 0.0, mpc.u_last, 0.0, win, mpc.model_params,
            mpc.plan, mpc.mu, mpc.lower, mpc.upper,
        )  # fmt: skip
        detail["numba kernel: error state + solve (ilqr_numba.Solver.step)"] = lambda: kernel.step(
            *nb_args
        )
    except ValueError:
        pass
    rows = []
    for group, table in (("step", stages), ("detail", detail)):
        for name, f in table.items():
            f()
            w, c = _timeit(f, repeats)
            rows.append({"group": group, "stage": name, "wall_ms": w, "cpu_ms": c})
    total_w = sum(r["wall_ms"] for r in rows if r["group"] == "step")
    total_c = sum(r["cpu_ms"] for r in rows if r["group"] == "step")
    for r in rows:
        r["share_of_step"] = r["cpu_ms"] / total_c if total_c > 0 else math.nan
    ls_steps = [int(v) for v in np.asarray(sol.stats.line_search_steps)]
    return {
        "vehicle": p.vehicle,
        "N": N,
        "iterations": s.max_iterations,
        "bounds": s.bounds,
        "repeats": repeats,
        "stages": rows,
        "sum_of_step_stages_wall_ms": total_w,
        "sum_of_step_stages_cpu_ms": total_c,
        "line_search_rollouts_per_iteration": ls_steps,
        "status": ilqr.Status(int(sol.status)).name,
    }


# ----------------------------------------------------------------------------- 3b. kernel


@numba.njit(cache=True)
def _repeat_simulate(R, x0, U, X, pi, pf, ref, w, mlp, act, mw, Fd, Dx):  # pragma: no cover
    for _ in range(R):
        ilqr_numba._simulate(x0, U, X, pi, pf, ref, w, mlp, act, mw, Fd, Dx)


@numba.njit(cache=True)
def _repeat_derivatives(R, X, U, F, lq, pi, pf, ref, w, mlp, act, mw, Dx):  # pragma: no cover
    for _ in range(R):
        ilqr_numba._derivatives(X, U, F, lq, pi, pf, ref, w, mlp, act, mw, Dx)


@numba.njit(cache=True)
def _repeat_backward(
    R, F, lq, xN, U, lo, hi, k0, mu, box, qp_it, qp_tol, w, pi, pf, kn, Kn, gu, dv, ws
):  # pragma: no cover
    for _ in range(R):
        ilqr_numba._backward(
            F, lq, xN, U, lo, hi, k0, mu, box, qp_it, qp_tol, w, pi, pf, kn, Kn, gu, dv, ws
        )


def _kernel_stages(kernel: ilqr_numba.Solver, args: tuple, inner: int) -> dict[str, Any]:
    """CPU ms of :func:`profile_kernel`'s stages on one recorded solve (``args`` of
    ``Solver.step``), and its iteration and line-search counts."""
    st = kernel.settings
    x0 = kernel.error_state(*args[:7])
    U0 = np.ascontiguousarray(args[9], dtype=np.float64)
    N, m = U0.shape
    n = x0.shape[0]
    lo, hi = ilqr_numba._bounds(args[11], N, m), ilqr_numba._bounds(args[12], N, m)
    win = np.asarray(args[7], dtype=np.float64)
    ref = tuple(np.ascontiguousarray(win[:, c]) for c in (0, 4, 5))
    mlp = kernel.model(args[8])
    w, pi = kernel._default_weights, kernel._pi
    lever, mu0 = float(args[6]), float(args[10])
    pf = np.array([*kernel._geometry, lever, *kernel._pedals])
    sol = kernel._run(x0, U0, lo, hi, mu0, ref, w, lever, mlp)
    mw, Dx, _, Fd, F, lq, _, _, _, _, kn, Kn, gu, dv, ws = ilqr_numba._workspace(N, n, m, mlp[0])
    X = np.empty((N + 1, n))
    U = np.ascontiguousarray(sol.U)
    k0 = np.ascontiguousarray(sol.stats.k)
    act, box, mu = int(pi[4]), st.bounds == "box", max(float(sol.mu), 1e-6)
    qp = (st.qp_max_iterations, st.qp_tolerance)
    stages: dict[str, tuple[Callable[[], Any], int]] = {
        "Solver.step (error state, model lookup, kernel, Solution)": (
            lambda: kernel.step(*args), 1),
        "  error_state (numpy)": (lambda: kernel.error_state(*args[:7]), 1),
        "  model lookup (packed-parameter cache hit)": (lambda: kernel.model(args[8]), 1),
        "  kernel call (Solver._run: outputs, one compiled call)": (
            lambda: kernel._run(x0, U0, lo, hi, mu0, ref, w, lever, mlp), 1),
        "  pass: rollout, one line-search trial (N steps)": (
            lambda: _repeat_simulate(inner, x0, U, X, pi, pf, ref, w, mlp, act, mw, Fd, Dx),
            inner),
        "  pass: derivatives (MLP Jacobians, kinematics, cost; N steps)": (
            lambda: _repeat_derivatives(inner, X, U, F, lq, pi, pf, ref, w, mlp, act, mw, Dx),
            inner),
        "  pass: backward incl. box QP (N steps)": (
            lambda: _repeat_backward(inner, F, lq, X[N], U, lo, hi, k0, mu, box, *qp, w, pi,
                                     pf, kn, Kn, gu, dv, ws),
            inner),
    }  # fmt: skip
    out: dict[str, Any] = {}
    for name, (fn, per) in stages.items():  # in order: the rollout fills X and Dx first
        fn()
        c0 = time.process_time()
        fn()
        out[name] = (time.process_time() - c0) * 1e3 / per
    return {
        "ms": out,
        "iterations": int(sol.iterations),
        "trials": int(np.sum(sol.stats.line_search_steps)),
    }


def profile_kernel(mpc: MPC, calls: list[tuple], repeats: int) -> dict[str, Any]:
    """Stage-by-stage CPU time of the compiled kernel's warm solve (``MPCConfig.backend =
    "numba"``), on the solve arguments recorded in the closed loop.

    On ``repeats`` recorded warm solves spread over the run: the wrapper ``Solver.step``
    whole, its parts (error state, the packed-model lookup, the kernel call alone), and the
    passes of one iteration run in compiled loops (no dispatch counted): the open-loop rollout
    (what one line-search trial costs), the derivatives (MLP Jacobians and kinematics) and the
    backward pass with the box QP. Medians and 90th percentiles over the solves, ms.
    """
    kernel = mpc._numba
    assert kernel is not None
    picks = calls[:: max(len(calls) // max(repeats, 1), 1)][:repeats]
    per = [_kernel_stages(kernel, args, inner=20) for args in picks]
    s = kernel.settings
    names = list(per[0]["ms"]) if per else []
    return {
        "vehicle": mpc.problem.vehicle,
        "N": int(np.asarray(picks[0][9]).shape[0]) if picks else 0,
        "iterations": s.max_iterations,
        "bounds": s.bounds,
        "solves": len(per),
        "mean_iterations": float(np.mean([p["iterations"] for p in per])) if per else math.nan,
        "mean_line_search_trials": float(np.mean([p["trials"] for p in per])) if per else math.nan,
        "stages": [
            {
                "stage": k,
                "cpu_ms_p50": float(np.median([p["ms"][k] for p in per])),
                "cpu_ms_p90": float(np.percentile([p["ms"][k] for p in per], 90)),
            }
            for k in names
        ],
    }


def line_search_study(mpc: MPC, calls: list[tuple]) -> dict[str, Any]:
    """Where the compiled kernel's line-search trials go, on the warm solves ``calls``
    recorded in the closed loop (``TimedController.warm_kernel_calls``; numba backend): each
    solve replayed as recorded, then with each command held at its warm start (its bounds
    pinned to it over the horizon), so that the trials one command's nonlinearity costs
    show. Per case: line-search trials per solve, per iteration, the share of iterations that
    accept the full step (alpha = 1) and that fail their search, and the mean plan cost."""
    kernel = mpc._numba
    assert kernel is not None
    names = mpc.problem.control_names
    cases: list[dict[str, Any]] = []
    for held in (None, *range(len(names))):
        trials, alpha, cost = [], [], []
        for args in calls:
            a = list(args)
            if held is not None:
                U0 = np.asarray(a[9], dtype=np.float64)
                N, m = U0.shape
                lo = np.array(np.broadcast_to(np.asarray(a[11], dtype=np.float64), (N, m)))
                hi = np.array(np.broadcast_to(np.asarray(a[12], dtype=np.float64), (N, m)))
                lo[:, held] = hi[:, held] = np.clip(U0[:, held], lo[:, held], hi[:, held])
                a[11], a[12] = lo, hi
            sol = kernel.step(*a)
            trials.append(np.asarray(sol.stats.line_search_steps, dtype=float))
            alpha.append(np.asarray(sol.stats.alpha_history, dtype=float))
            cost.append(float(sol.cost))
        T, A = np.array(trials), np.array(alpha)
        searched = T > 0
        cases.append({
            "held": "none" if held is None else names[held],
            "trials_per_solve": float(T.sum(axis=1).mean()),
            "trials_per_iteration": [float(v) for v in T.mean(axis=0)],
            "full_step_share": float((A[searched] == 1.0).mean()) if searched.any() else math.nan,
            "failed_share": float((A[searched] == 0.0).mean()) if searched.any() else math.nan,
            "mean_cost": float(np.mean(cost)),
        })  # fmt: skip
    return {"vehicle": mpc.problem.vehicle, "solves": len(calls), "cases": cases}


# ----------------------------------------------------------------------------- main


def _latency_table(rows: list[dict[str, Any]], title: str) -> Table:
    table = Table(title=title)
    cols = "vehicle N iters bounds backend compile_s cold_ms p50_ms p90_ms p99_ms max_ms min_ms "
    cols += "cpu_p50 cpu_p99 cost ACE_m load"
    for c in cols.split():
        table.add_column(c.replace("_", " "), justify="right", no_wrap=True)
    for r in rows:
        w, c = r["solve_ms"], r["cpu_ms"]
        table.add_row(
            r["vehicle"], str(r["N"]), str(r["iterations"]), r["bounds"], r["backend"],
            f"{r['compile_s']:.1f}", f"{r['cold_first_step_ms']:.0f}", f"{w['p50']:.2f}",
            f"{w['p90']:.2f}", f"{w['p99']:.2f}", f"{w['max']:.2f}", f"{w['min']:.2f}",
            f"{c['p50']:.2f}", f"{c['p99']:.2f}", f"{r['mean_cost']:.3g}",
            f"{r['ace_true_m']:.2f}", f"{r['load_average_1m'][0]:.1f}",
        )  # fmt: skip
    return table


def side_by_side(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (vehicle, N, iterations, bounds): each backend's CPU ms per step and the ratio."""
    groups: dict[tuple, dict[str, dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["vehicle"], r["N"], r["iterations"], r["bounds"]), {})[
            r["backend"]
        ] = r
    out = []
    for (vehicle, N, it, bounds), by in groups.items():
        entry: dict[str, Any] = {"vehicle": vehicle, "N": N, "iterations": it, "bounds": bounds}
        for b, r in by.items():
            entry[f"{b}_cpu_ms"] = r["cpu_ms"]
            entry[f"{b}_mean_cost"] = r["mean_cost"]
            entry[f"{b}_ace_true_m"] = r["ace_true_m"]
        if "jax" in by and "numba" in by:
            entry["speedup_cpu_p50"] = by["jax"]["cpu_ms"]["p50"] / by["numba"]["cpu_ms"]["p50"]
        out.append(entry)
    return out


def _side_by_side_table(entries: list[dict[str, Any]]) -> Table:
    table = Table(title="Backends side by side: CPU ms per warm MPC step (same loop)")
    for c in "vehicle N iters bounds jax_p50 jax_p99 numba_p50 numba_p99 speedup".split():
        table.add_column(c.replace("_", " "), justify="right", no_wrap=True)

    def f(e: dict[str, Any], b: str, q: str) -> str:
        return f"{e[f'{b}_cpu_ms'][q]:.2f}" if f"{b}_cpu_ms" in e else "-"

    for e in entries:
        table.add_row(
            e["vehicle"], str(e["N"]), str(e["iterations"]), e["bounds"], f(e, "jax", "p50"),
            f(e, "jax", "p99"), f(e, "numba", "p50"), f(e, "numba", "p99"),
            f"{e['speedup_cpu_p50']:.1f}x" if "speedup_cpu_p50" in e else "-",
        )  # fmt: skip
    return table


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print the tables, write the JSON; returns the JSON document."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny size, for the test suite")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    parser.add_argument("--steps", type=int, default=None, help="closed-loop steps per run")
    parser.add_argument("--minutes", type=float, default=None, help="simulated driving, min")
    parser.add_argument("--epochs", type=int, default=None, help="training epochs")
    parser.add_argument("--vehicles", nargs="+", default=list(VEHICLES), choices=VEHICLES)
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument(
        "--horizons", nargs="+", type=int, default=None, help="horizons N (default 30 60 100)"
    )
    parser.add_argument(
        "--iterations",
        nargs="+",
        type=int,
        default=None,
        help="iLQR iterations per step (default 1 3 5); the middle N and count are profiled",
    )
    args = parser.parse_args(argv)
    horizons = args.horizons or ([5] if args.smoke else [30, 60, 100])
    iteration_counts = args.iterations or ([3] if args.smoke else [1, 3, 5])
    steps = args.steps or (8 if args.smoke else 300)
    minutes = args.minutes or (0.5 if args.smoke else 5.0)
    epochs = args.epochs or (2 if args.smoke else 40)
    repeats = 3 if args.smoke else 30
    console = Console(width=160)
    machine = machine_info()
    latency, clamp_box, profiles, models = [], [], [], {}
    kernel_profiles: list[dict[str, Any]] = []
    searches: list[dict[str, Any]] = []
    cases = [(v, N, it) for v in args.vehicles for N in horizons for it in iteration_counts]
    with Progress(console=console, transient=True) as progress:
        n_runs = len(args.backends) * (len(cases) + len(args.vehicles))
        task = progress.add_task("MPC benchmark", total=n_runs + len(args.vehicles))
        for vehicle in args.vehicles:
            model, info = learned_model(vehicle, minutes, epochs)
            models[vehicle] = info
            cache: dict = {}
            default_N = horizons[len(horizons) // 2]
            default_it = iteration_counts[len(iteration_counts) // 2]
            for N in horizons:
                for it in iteration_counts:
                    for backend in args.backends:
                        progress.update(
                            task, description=f"{vehicle} N={N} iterations={it} {backend}"
                        )
                        row, timed = closed_loop(
                            vehicle, model, N, it, steps, cache=cache, backend=backend
                        )
                        latency.append(row)
                        if N == default_N and it == default_it:
                            if backend == args.backends[0]:
                                profiles.append(
                                    profile_step(
                                        timed.inner, timed.observations, repeats,
                                        aot=not args.smoke,
                                    )
                                )  # fmt: skip
                            if timed.kernel_calls:
                                kernel_profiles.append(
                                    profile_kernel(timed.inner, timed.warm_kernel_calls, repeats)
                                )
                                searches.append(
                                    line_search_study(timed.inner, timed.warm_kernel_calls)
                                )
                            clamp_box.append(row)
                        progress.advance(task)
            for backend in args.backends:
                progress.update(task, description=f"{vehicle} clamp {backend}")
                row, _ = closed_loop(
                    vehicle, model, default_N, default_it, steps, bounds="clamp", cache=cache,
                    backend=backend,
                )  # fmt: skip
                clamp_box.append(row)
                progress.advance(task)
    console.print(_latency_table(latency, "MPC step in closed loop (sim.run), 1 XLA thread"))
    console.print(_latency_table(clamp_box, "Clamp vs box bounds (same loop, same N/iters)"))
    backends = side_by_side(latency + [r for r in clamp_box if r["bounds"] == "clamp"])
    console.print(_side_by_side_table(backends))
    for prof in profiles:
        t = Table(
            title=f"One warm MPC step, {prof['vehicle']} N={prof['N']} "
            f"iters={prof['iterations']} ({prof['bounds']}): median of {prof['repeats']}"
        )
        for c in ("group", "stage", "wall ms", "cpu ms", "share of step (cpu)"):
            t.add_column(c, justify="right" if c != "stage" else "left", no_wrap=True)
        for r in prof["stages"]:
            t.add_row(
                r["group"], r["stage"], f"{r['wall_ms']:.3f}", f"{r['cpu_ms']:.3f}",
                f"{100 * r['share_of_step']:.0f} %",
            )  # fmt: skip
        console.print(t)
    for prof in kernel_profiles:
        t = Table(
            title=f"Compiled kernel (numba), {prof['vehicle']} N={prof['N']} "
            f"iters={prof['iterations']} ({prof['bounds']}): median over {prof['solves']} "
            f"recorded solves ({prof['mean_iterations']:.2f} iterations, "
            f"{prof['mean_line_search_trials']:.2f} line-search trials per solve)"
        )
        for c in ("stage", "cpu ms p50", "cpu ms p90"):
            t.add_column(c, justify="right" if c != "stage" else "left", no_wrap=True)
        for r in prof["stages"]:
            t.add_row(r["stage"], f"{r['cpu_ms_p50']:.3f}", f"{r['cpu_ms_p90']:.3f}")
        console.print(t)
    for study in searches:
        t = Table(
            title=f"Line search of the compiled kernel, {study['vehicle']}: {study['solves']} "
            "recorded solves replayed, each command held in turn"
        )
        for c in ("held", "trials / solve", "per iteration", "full step", "failed", "cost"):
            t.add_column(c, justify="right", no_wrap=True)
        for r in study["cases"]:
            t.add_row(
                r["held"], f"{r['trials_per_solve']:.2f}",
                " / ".join(f"{v:.2f}" for v in r["trials_per_iteration"]),
                f"{100 * r['full_step_share']:.0f} %", f"{100 * r['failed_share']:.1f} %",
                f"{r['mean_cost']:.4g}",
            )  # fmt: skip
        console.print(t)
    for r in latency:
        if r["outside_kernel_cpu_ms"] is not None:
            o = r["outside_kernel_cpu_ms"]
            console.print(
                f"{r['vehicle']} N={r['N']} iterations={r['iterations']} numba: outside the "
                f"compiled solves p50 {o['p50']:.3f} ms, p90 {o['p90']:.3f} ms per step"
            )
    machine["load_average_end"] = list(os.getloadavg())
    doc = {
        "benchmark": "bench_mpc",
        "smoke": args.smoke,
        "machine": machine,
        "models": models,
        "steps_per_run": steps,
        "latency": latency,
        "clamp_vs_box": clamp_box,
        "backends": backends,
        "profile": profiles,
        "kernel_profile": kernel_profiles,
        "line_search": searches,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    console.print(f"wrote {args.out}")
    return doc


if __name__ == "__main__":
    main()
