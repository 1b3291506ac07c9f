"""ROS 2 integration: the control loop's watchdog (any environment) and, with a real ROS 2
runtime from the ``ros-kilted-*`` wheels in ``.venv-ros2``, sim and control as separate
processes on loopback, recorded to an MCAP bag that logs.py reads back.

The end-to-end test runs the nodes with ``.venv-ros2/bin/python`` (``make ros2-env`` builds
it) and skips with the reason when that environment is missing. Discovery stays on this
machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in a random ``ROS_DOMAIN_ID``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nnilqr.estimate import FilterConfig
from nnilqr.mpc import Observation, StepRecord
from nnilqr.ros2 import bag as rosbag_node
from nnilqr.ros2.core import (
    NO_FIX,
    NO_ODOMETRY,
    NO_PLAN,
    NO_REFERENCE,
    STALE_ODOMETRY,
    STALE_PLAN,
    ControlLoop,
    LoopConfig,
    PathMPC,
    SolverThread,
    TickReport,
    controller_config,
    filter_config,
    filter_parameter_defaults,
    fix_sigma,
    parameter_defaults,
    path_speeds,
    quaternion_to_yaw,
    reference_from_path,
    vehicle_spec,
    yaw_to_quaternion,
)
from nnilqr.vehicles.base import safe_stop_command

ROOT = Path(__file__).resolve().parents[1]
ROS_PYTHON = ROOT / ".venv-ros2" / "bin" / "python"


# ------------------------------------------------------------------ the loop, without ROS
def _rec(status: str = "converged", safe_stop: bool = False) -> StepRecord:
    return StepRecord(status, 1, 0.0, 0.1, False, safe_stop, 0.0, 0.1, 0.0, 1.0)


class ScriptedController:
    """A controller double that returns a scripted command (NaN / out of bounds allowed) and
    records the observations it was given; for fault injection into :class:`ControlLoop`.
    With ``plan`` ``[K, m]`` it also exposes a shifted plan like ``MPC.plan``."""

    def __init__(self, vehicle: str, u: np.ndarray, plan: np.ndarray | None = None) -> None:
        self.spec = vehicle_spec(vehicle)
        self.name = "scripted"
        self.u = np.asarray(u, dtype=float)
        if plan is not None:
            self.plan = np.asarray(plan, dtype=float)
        self.observations: list[Observation] = []
        self.resets = 0
        self.safe_stop = False

    def reset(self) -> None:
        self.resets += 1

    def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
        self.observations.append(obs)
        status = "safe_stop" if self.safe_stop else "converged"
        return self.u.copy(), _rec(status, self.safe_stop)


class BlockingController(ScriptedController):
    """A controller whose step blocks until the test releases it (a solve that takes as long
    as the test wants, without any wall-clock figure)."""

    def __init__(self, vehicle: str, u: np.ndarray) -> None:
        super().__init__(vehicle, u, plan=np.tile(u, (5, 1)))
        self.entered = threading.Event()
        self.release = threading.Event()

    def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
        self.entered.set()
        assert self.release.wait(30), "the test never released the solve"
        return super().step(obs)


def _cycle(loop: ControlLoop, now: float) -> tuple[np.ndarray, TickReport]:
    """A solve and a tick at the same time (what the two threads do when the solve is fast)."""
    loop.solve(now)
    return loop.tick(now)


def _in_thread(fn, timeout: float = 10.0):
    """Run ``fn()`` in a thread and return its result; fail (instead of hanging) when it does
    not return within ``timeout`` s (it would be waiting for the blocked solve)."""
    out: list = []
    th = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    th.start()
    th.join(timeout)
    assert not th.is_alive() and out, "the call waited for the solve"
    return out[0]


def test_no_odometry_gives_safe_stop_unlatched() -> None:
    ctl = ScriptedController("warthog", np.array([1.0, 0.2]))
    loop = ControlLoop(ctl, LoopConfig())
    u, rep = _cycle(loop, 0.0)
    assert rep.status == NO_ODOMETRY and rep.safe_stop and not rep.latched
    np.testing.assert_array_equal(u, ctl.spec.safe_command)
    assert not ctl.observations  # the controller is not run without odometry
    loop.on_odometry(0.01, 1.0, 2.0, 0.3, 0.5, 0.1)
    _, rep = loop.tick(0.02)  # odometry but no plan yet: still stopped, not latched
    assert rep.status == NO_PLAN and rep.safe_stop and not rep.latched
    u, rep = _cycle(loop, 0.05)
    assert not rep.safe_stop and rep.advanced == 0 and rep.solves == 1
    np.testing.assert_allclose(u, [1.0, 0.2])
    np.testing.assert_allclose(ctl.observations[-1].pose, [1.0, 2.0, 0.3])
    np.testing.assert_allclose(ctl.observations[-1].model_state, [0.5, 0.1])
    assert ctl.observations[-1].t == pytest.approx(0.01)  # the state's time: the stamp


def test_the_diagnostics_carry_the_plans_ood_score_and_ensemble_spread() -> None:
    class Scored(ScriptedController):
        def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
            u, rec = super().step(obs)
            return u, dataclasses.replace(rec, ood=0.4, spread=0.07, yaw_gain=0.93)

    loop = ControlLoop(Scored("warthog", np.array([1.0, 0.0])), LoopConfig())
    _, rep = loop.tick(0.0)
    assert math.isnan(rep.spread) and math.isnan(rep.ood)  # no plan yet
    assert math.isnan(rep.yaw_gain)
    loop.on_odometry(0.01, 0.0, 0.0, 0.0, 0.5, 0.0)
    plan = loop.solve(0.02)
    assert plan is not None and plan.spread == 0.07 and plan.ood == 0.4
    assert plan.yaw_gain == 0.93
    _, rep = loop.tick(0.03)
    assert rep.spread == 0.07 and rep.ood == 0.4 and rep.yaw_gain == 0.93
    # a controller whose records carry no spread (a baseline's): NaN
    loop = ControlLoop(ScriptedController("warthog", np.array([1.0, 0.0])), LoopConfig())
    loop.on_odometry(0.01, 0.0, 0.0, 0.0, 0.5, 0.0)
    _, rep = _cycle(loop, 0.02)
    assert math.isnan(rep.spread) and math.isnan(rep.yaw_gain)


def test_stale_odometry_latches_safe_stop_until_reset() -> None:
    ctl = ScriptedController("warthog", np.array([2.0, -0.5]))
    loop = ControlLoop(ctl, LoopConfig(odom_timeout=0.25))
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    assert not _cycle(loop, 0.2)[1].safe_stop  # 0.2 s old: fresh enough
    n_obs = len(ctl.observations)
    u, rep = _cycle(loop, 0.3)  # 0.3 s old: stale
    assert len(ctl.observations) == n_obs  # no solve on stale odometry
    assert rep.status == STALE_ODOMETRY and rep.safe_stop and rep.latched
    np.testing.assert_array_equal(u, safe_stop_command([2.0, -0.5], ctl.spec))
    for k in range(200):  # the stop reaches the safe command and stays there
        u, _ = loop.tick(0.3 + k * ctl.spec.dt)
    np.testing.assert_array_equal(u, ctl.spec.safe_command)
    loop.on_odometry(0.31, 0.0, 0.0, 0.0, 1.0, 0.0)  # odometry returns: still stopped
    assert _cycle(loop, 0.32)[1].safe_stop
    n_resets = ctl.resets
    loop.reset()
    assert ctl.resets == n_resets + 1
    loop.on_odometry(0.4, 0.0, 0.0, 0.0, 1.0, 0.0)
    assert not _cycle(loop, 0.41)[1].safe_stop


def test_gem_safe_stop_ramps_within_rates_and_reads_steering() -> None:
    ctl = ScriptedController("gem", np.array([0.8, 0.0, 0.5]))
    spec = ctl.spec
    loop = ControlLoop(ctl, LoopConfig())
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 3.0, 0.2)
    loop.on_steering(angle=0.05, rate=-0.1)
    u0, _ = _cycle(loop, 0.01)
    obs = ctl.observations[-1]
    np.testing.assert_allclose(obs.model_state, [3.0, -0.1])
    assert obs.steer == pytest.approx(0.05)
    u, rep = loop.tick(1.0)  # stale
    assert rep.safe_stop
    rates = spec.stop_rates
    if rates is None:
        np.testing.assert_array_equal(u, spec.safe_command)
    else:
        assert np.all(np.abs(u - u0) <= np.asarray(rates) * spec.dt + 1e-12)


def test_plan_is_advanced_by_the_periods_elapsed_since_its_state() -> None:
    spec = vehicle_spec("warthog")
    dt = spec.dt
    rows = np.column_stack([0.1 * np.arange(1, 6), -0.05 * np.arange(1, 6)])  # [5, 2]
    ctl = ScriptedController("warthog", np.array([0.05, 0.0]), plan=rows)
    loop = ControlLoop(ctl, LoopConfig(odom_timeout=0.35, plan_timeout=0.5))
    loop.on_odometry(1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    plan = loop.solve(1.02)
    assert plan is not None and plan.t == pytest.approx(1.0) and plan.commands.shape == (6, 2)
    expected = np.vstack([[0.05, 0.0], rows])
    for k in range(8):  # the solver is silent; odometry keeps coming
        now = 1.0 + k * dt + 0.3 * dt
        loop.on_odometry(now - 0.01, 0.0, 0.0, 0.0, 1.0, 0.0)
        u, rep = loop.tick(now)
        assert not rep.safe_stop and rep.advanced == min(k, 5)
        np.testing.assert_allclose(u, expected[min(k, 5)])  # past its end: the last row held
        assert rep.plan_age == pytest.approx(k * dt + 0.3 * dt)
    # older than plan_timeout: safe stop, not latched; the next plan resumes tracking
    loop.on_odometry(1.54, 0.0, 0.0, 0.0, 1.0, 0.0)
    u_prev = loop.u_last
    u, rep = loop.tick(1.55)
    assert rep.status == STALE_PLAN and rep.safe_stop and not rep.latched
    np.testing.assert_allclose(u, safe_stop_command(u_prev, spec))
    u, rep = _cycle(loop, 1.56)
    assert not rep.safe_stop and rep.advanced == 0
    np.testing.assert_allclose(u, [0.05, 0.0])


def test_controller_safe_stop_is_eased_one_step_per_tick() -> None:
    spec = vehicle_spec("warthog")
    ctl = ScriptedController("warthog", np.array([3.0, 2.0]))
    loop = ControlLoop(ctl, LoopConfig())
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 3.0, 0.0)
    u, _ = _cycle(loop, 0.01)
    np.testing.assert_allclose(u, [3.0, 2.0])
    ctl.safe_stop, ctl.u = True, np.array([0.0, 0.0])  # the MPC stops: it asks for rest at once
    loop.on_odometry(0.05, 0.0, 0.0, 0.0, 3.0, 0.0)
    loop.solve(0.06)
    step = np.asarray(spec.stop_rates) * spec.dt
    prev = u
    for k in range(1, 40):  # a solve every third tick: each tick one rate-limited step
        loop.on_odometry(0.05 * k, 0.0, 0.0, 0.0, 3.0, 0.0)
        if k % 3 == 0:
            loop.solve(0.05 * k)
        u, rep = loop.tick(0.05 * k + 0.01)
        assert rep.safe_stop and rep.status == "safe_stop"
        assert np.all(np.abs(u - prev) <= step + 1e-12)
        assert np.all(np.abs(u) <= np.abs(prev) + 1e-12)  # toward the safe command
        prev = u
    np.testing.assert_allclose(u, spec.safe_command)


def test_tick_never_waits_for_a_solve_and_the_watchdog_still_stops() -> None:
    spec = vehicle_spec("warthog")
    dt = spec.dt
    t = [0.0]
    ctl = BlockingController("warthog", np.array([1.5, 0.3]))
    loop = ControlLoop(ctl, LoopConfig(odom_timeout=0.35), clock=lambda: t[0])
    ctl.release.set()  # the first solve is quick: a plan exists
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    loop.solve(0.0)
    ctl.release.clear()
    ctl.entered.clear()
    worker = SolverThread(loop, idle_timeout=0.05).start()
    try:
        loop.on_odometry(0.05, 0.0, 0.0, 0.0, 1.0, 0.0)  # wakes the worker, whose solve blocks
        assert ctl.entered.wait(10), "the solver thread did not start a solve"
        # the solve hangs; ticks still come every period, from the last plan, until the
        # odometry (last at 0.05 s) is older than odom_timeout: then a latched, eased stop
        reps = []
        for k in range(1, 16):
            t[0] = k * dt + 0.001
            reps.append(_in_thread(loop.tick))
        assert all(not rep.safe_stop for u, rep in reps if rep.odom_age <= 0.35)
        assert [rep.advanced for u, rep in reps[:3]] == [1, 2, 3]
        first = next(i for i, (u, rep) in enumerate(reps) if rep.safe_stop)
        assert reps[first][1].status == STALE_ODOMETRY and reps[first][1].latched
        assert reps[first][1].odom_age <= 0.35 + dt  # within one tick of the timeout
        cmds = np.array([u for u, _ in reps[first - 1 :]])
        assert np.all(np.diff(np.abs(cmds), axis=0) <= 1e-12)
        assert np.all(np.abs(np.diff(cmds, axis=0)) <= np.asarray(spec.stop_rates) * dt + 1e-12)
    finally:
        ctl.release.set()
        worker.stop()
    assert not worker.alive and worker.error is None
    assert loop.solves == 2  # the blocked solve finished once released, on stale-free odometry


def test_deadline_misses_count_slow_solves_and_late_ticks() -> None:
    spec = vehicle_spec("warthog")

    class Slow(ScriptedController):
        def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
            time.sleep(1.5 * spec.dt)  # at least this long: an overrun whatever the machine
            return super().step(obs)

    loop = ControlLoop(Slow("warthog", np.array([1.0, 0.0])), LoopConfig())
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    loop.solve(0.0)
    assert loop.solve_overruns == 1 and loop.deadline_misses == 1
    for now in (0.01, 0.06, 0.11, 0.2):  # the last tick comes 0.09 s after the previous
        _, rep = loop.tick(now)
    assert rep.late_ticks == 1 and rep.solve_overruns == 1 and rep.deadline_misses == 2
    assert rep.ticks == 4 and rep.solves == 1 and rep.solve_ms >= 1.5 * spec.dt * 1e3


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(["warthog", "gem"]),
    st.lists(
        st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(math.nan)),
        min_size=12,
        max_size=12,
    ),
    st.floats(0.0, 2.0),
    st.booleans(),
)
def test_every_command_finite_and_within_bounds(
    vehicle: str, raw: list, age: float, stop: bool
) -> None:
    spec = vehicle_spec(vehicle)
    m = len(spec.control_names)
    ctl = ScriptedController(
        vehicle, np.asarray(raw[:m]), plan=np.asarray(raw[: 3 * m]).reshape(3, m)
    )
    ctl.safe_stop = stop
    loop = ControlLoop(ctl, LoopConfig())
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    loop.on_steering(angle=0.0, rate=0.0)
    loop.solve(0.0)
    for now in (age / 4, age, age + spec.dt):  # plans advanced by 0 .. 40 periods
        u, _ = loop.tick(now)
        assert u.shape == (m,)
        assert np.all(np.isfinite(u))
        assert np.all(u >= spec.lower_array) and np.all(u <= spec.upper_array)


def test_fix_estimator_waits_for_a_fix_then_fuses() -> None:
    ctl = ScriptedController("warthog", np.array([1.0, 0.0]))
    cfg = LoopConfig(estimator="fix")
    loop = ControlLoop(ctl, cfg)
    loop.on_odometry(0.0, 100.0, 100.0, 0.2, 1.0, 0.0)  # odometry pose is ignored
    assert _cycle(loop, 0.01)[1].status == NO_FIX
    from nnilqr.reference import LocalFrame

    lat, lon = LocalFrame(*cfg.origin).to_latlon(np.array([3.0]), np.array([-4.0]))
    loop.on_fix(0.02, float(lat[0]), float(lon[0]))
    _, rep = _cycle(loop, 0.03)
    assert not rep.safe_stop
    np.testing.assert_allclose(ctl.observations[-1].pose, [3.0, -4.0, 0.2], atol=1e-6)
    # odometry keeps coming but the fixes stop: dead reckoning is trusted for fix_timeout only
    n_obs = len(ctl.observations)
    for k in range(1, 60):
        t = 0.03 + 0.05 * k
        loop.on_odometry(t, 0.0, 0.0, 0.2, 1.0, 0.0)
        _, rep = _cycle(loop, t + 0.001)
        assert (rep.status == NO_FIX) == (t + 0.001 - 0.02 > cfg.fix_timeout)
        assert rep.safe_stop == (rep.status == NO_FIX)
    assert len(ctl.observations) > n_obs


def test_fix_sigma_reads_the_horizontal_covariance_a_receiver_reports() -> None:
    diag = [0.0004, 0.0, 0.0, 0.0, 0.0009, 0.0, 0.0, 0.0, 0.01]
    assert fix_sigma(diag, 2) == pytest.approx(math.sqrt(0.5 * (0.0004 + 0.0009)))
    assert fix_sigma(diag, 1) == fix_sigma(diag, 3) == fix_sigma(diag, 2)
    assert fix_sigma(diag, 0) is None  # COVARIANCE_TYPE_UNKNOWN
    for bad in (
        [0.0] * 9,
        [math.nan, 0, 0, 0, 0.01, 0, 0, 0, 0],
        [-1.0, 0, 0, 0, 0.01, 0, 0, 0, 0],
    ):
        assert fix_sigma(bad, 2) is None
    assert fix_sigma([0.01], 2) is None


def test_the_fix_estimator_uses_a_reported_sigma_unless_told_not_to() -> None:
    """The loop hands the fix's own sigma to the filter with ``fix_covariance`` (default), and
    ``filter.sigma_gps`` without it: a 1 cm fix moves the estimate onto it, the same fix
    weighed at 0.25 m only part of the way."""
    from nnilqr.reference import LocalFrame

    poses = {}
    for own in (True, False):
        ctl = ScriptedController("warthog", np.array([1.0, 0.0]))
        cfg = LoopConfig(estimator="fix", fix_covariance=own)
        loop = ControlLoop(ctl, cfg)
        frame = LocalFrame(*cfg.origin)
        loop.on_odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        lat, lon = frame.to_latlon(np.array([0.0]), np.array([0.0]))
        loop.on_fix(0.01, float(lat[0]), float(lon[0]), 0.01)
        _cycle(loop, 0.02)  # the filter starts at the first fix
        lat, lon = frame.to_latlon(np.array([1.0]), np.array([0.0]))
        loop.on_odometry(0.03, 0.0, 0.0, 0.0, 0.0, 0.0)
        loop.on_fix(0.03, float(lat[0]), float(lon[0]), 0.01)
        _cycle(loop, 0.04)
        poses[own] = ctl.observations[-1].pose[0]
    assert poses[True] > 0.95
    assert poses[False] < 0.9


def test_filter_parameters_are_checked_and_named() -> None:
    defaults = filter_parameter_defaults()
    assert all(type(v) in (bool, float) for v in defaults.values())  # what rclpy declares
    assert filter_config(defaults) == FilterConfig()
    cfg = filter_config({"sigma_gps": 0.02, "slip": 0, "estimate_lever": False})
    assert cfg.sigma_gps == 0.02 and cfg.slip == 0.0 and not cfg.estimate_lever
    with pytest.raises(ValueError, match="sigma_gpz"):
        filter_config({"sigma_gpz": 0.02})
    with pytest.raises(ValueError, match="sigma_gps"):
        filter_config({"sigma_gps": -0.1})


@pytest.mark.parametrize(
    "kw",
    [
        {"odom_timeout": 0.0},
        {"odom_timeout": 0.6},
        {"odom_timeout": math.nan},
        {"plan_timeout": 0.0},
        {"plan_timeout": math.inf},
        {"estimator": "kalman"},
        {"fix_timeout": -1.0},
        {"origin": (91.0, 0.0)},
    ],
)
def test_loop_config_rejects_bad_values(kw: dict) -> None:
    with pytest.raises(ValueError):
        LoopConfig(**kw)


@given(st.floats(-math.pi, math.pi, exclude_min=True))
def test_yaw_quaternion_round_trip(yaw: float) -> None:
    q = yaw_to_quaternion(yaw)
    assert math.isclose(sum(c * c for c in q), 1.0)
    back = quaternion_to_yaw(*q)
    assert math.isclose(math.remainder(back - yaw, 2 * math.pi), 0.0, abs_tol=1e-12)


def test_bag_topic_spec() -> None:
    assert rosbag_node.parse_topic("/odom=nav_msgs/msg/Odometry") == (
        "/odom",
        "nav_msgs/msg/Odometry",
    )
    for bad in ("/odom", "odom=nav_msgs/msg/Odometry", "/odom=nav_msgs/Odometry"):
        with pytest.raises(ValueError, match="expected"):
            rosbag_node.parse_topic(bad)


# ------------------------------------------------------------------ settings and references
def test_controller_config_layers_defaults_file_options_and_ros_parameters(tmp_path: Path) -> None:
    from nnilqr import vehicles

    vdef = vehicles.get("warthog")
    toml = tmp_path / "mpc.toml"
    toml.write_text('formulation = "paper"\n[mpc]\niterations = 2\nhorizon = 50\n'
                    "[weights]\nheading = 5.0\nspeed = 0.7\n")  # fmt: skip
    cli = {"formulation": None, "mpc.horizon": 30, "mpc.iterations": None}
    declared = parameter_defaults(controller_config(vdef, toml, cli))
    # what the node declares: every knob, the file and the options already applied
    assert declared["mpc.horizon"] == 30 and declared["mpc.iterations"] == 2
    assert declared["weights.heading"] == 5.0 and declared["formulation"] == "paper"
    assert declared["weights.control_rate"] is None  # declared, unset
    assert declared["weights.control"] == list(vdef.default_weights.control)
    # what a params file gives back, as rclpy types it: ints for floats, floats for ints
    ros = dict(declared)
    ros.update({"mpc.horizon": 24.0, "weights.heading": 3, "weights.control_rate": [0, 0.05]})
    cfg = controller_config(vdef, toml, cli, ros)
    assert cfg.mpc.horizon == 24 and isinstance(cfg.mpc.horizon, int)
    assert cfg.mpc.iterations == 2  # the file's, untouched by the parameters
    assert cfg.weights.heading == 3.0 and cfg.weights.speed == 0.7
    assert cfg.weights.control_rate == (0.0, 0.05) and cfg.formulation == "paper"
    assert cfg.weights.cross_track == vdef.default_weights.cross_track  # the vehicle's default
    assert controller_config(vdef).mpc.horizon == vdef.default_horizon
    with pytest.raises(ValueError, match=r"weights\.headng"):
        controller_config(vdef, None, None, {"weights.headng": 1.0})
    with pytest.raises(ValueError, match="horizon"):
        controller_config(vdef, None, None, {"mpc.horizon": 0})
    with pytest.raises(ValueError, match="control"):
        controller_config(vdef, None, None, {"weights.control": [1.0, 1.0, 1.0]})
    # command limits from a params file (an int where a float is meant, as YAML gives it)
    assert declared["mpc.command_upper"] is None  # declared, unset
    cfg = controller_config(vdef, toml, cli, {**ros, "mpc.command_upper": [1, 1.5]})
    assert cfg.mpc.command_upper == (1.0, 1.5)
    with pytest.raises(ValueError, match=r"command_upper: v_cmd = 9 lies outside"):
        controller_config(vdef, None, None, {"mpc.command_upper": [9.0, 1.0]})


def test_path_speeds_from_a_parameter_or_the_poses_times() -> None:
    x, y = np.array([0.0, 1.0, 3.0, 6.0]), np.zeros(4)
    np.testing.assert_allclose(path_speeds(x, y, speed=1.5), 1.5)
    # 1 m in 1 s, 2 m in 1 s, 3 m in 2 s: segment speeds 1, 2, 1.5
    np.testing.assert_allclose(path_speeds(x, y, t=[10.0, 11.0, 12.0, 14.0]), [1, 1.5, 1.75, 1.5])
    for bad in (None, [0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 1.0, 2.0], [0.0, 1.0, math.nan, 3.0]):
        with pytest.raises(ValueError, match="reference speed"):
            path_speeds(x, y, t=bad)
    with pytest.raises(ValueError, match=">= 0"):
        path_speeds(x, y, speed=-1.0)
    ref = reference_from_path([0, 0, 5, 10, 10, 15], [0, 0, 0, 0, 0, 0], speed=2.0)
    assert ref.length == pytest.approx(15.0, abs=0.05)  # the repeated points dropped
    assert float(ref.sample(7.0).speed) == pytest.approx(2.0)


def test_published_path_carries_the_reference_speeds_in_its_stamps() -> None:
    from nnilqr.reference import Reference
    from nnilqr.ros2.path import path_samples

    s = np.linspace(0.0, 40.0, 81)
    ref = Reference.from_xy(s, 0.05 * s**1.5, 1.0 + 0.05 * s)
    x, y, heading, t = path_samples(ref, 0.5)
    assert np.all(np.diff(t) > 0) and len(x) >= 80
    v = path_speeds(x, y, t=100.0 + t)  # what the control node reads back
    expected = np.asarray(ref.sample(ref.project_many(x, y, heading).s).speed)
    np.testing.assert_allclose(v, expected, rtol=0.02)


class FakeMPC(ScriptedController):
    """The parts of ``MPC`` that :class:`PathMPC` hands from one MPC to the next."""

    def __init__(self, reference) -> None:
        super().__init__("warthog", np.array([1.0, 0.1]), plan=np.full((4, 2), 0.5))
        self.reference = reference
        self.mu, self.started, self.stopping, self.failures = 1.0, False, False, 0
        self.u_last = np.zeros(2)
        self.startup = object()


def test_path_mpc_waits_for_a_path_then_tracks_the_latest() -> None:
    spec = vehicle_spec("warthog")
    made: list[FakeMPC] = []

    def make(reference) -> FakeMPC:
        made.append(FakeMPC(reference))
        return made[-1]

    ctl = PathMPC(make, spec)
    loop = ControlLoop(ctl, LoopConfig())
    loop.on_odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for k in range(3):  # no path yet: the safe command, a stop that is not latched
        u, rep = _cycle(loop, 0.01 + 0.05 * k)
        assert rep.status == NO_REFERENCE and rep.safe_stop and not rep.latched
        np.testing.assert_array_equal(u, spec.safe_command)
        loop.on_odometry(0.05 * (k + 1), 0.0, 0.0, 0.0, 0.0, 0.0)
    assert not made and ctl.plan is None
    x = np.arange(0.0, 20.0, 0.5)
    assert ctl.set_path(x, np.zeros_like(x), t=5.0 + x / 2.0)  # 2 m/s, as stamped
    assert not made  # the fit waits for the solver's step
    u, rep = _cycle(loop, 0.16)
    assert rep.status == "converged" and not rep.safe_stop and len(made) == 1
    np.testing.assert_allclose(u, [1.0, 0.1])
    assert ctl.reference.length == pytest.approx(19.5, abs=0.05)
    assert float(ctl.reference.sample(10.0).speed) == pytest.approx(2.0, rel=1e-3)
    # the same path again (restamped: a planner republishing it) changes nothing
    assert not ctl.set_path(x, np.zeros_like(x), t=9.0 + x / 2.0)
    made[0].plan, made[0].started, made[0].mu = np.full((4, 2), 0.25), True, 7.0
    assert ctl.set_path(x, 0.1 * x, speed=1.0)  # a new path: a new MPC, warm-started
    loop.on_odometry(0.2, 0.0, 0.0, 0.0, 0.0, 0.0)
    loop.solve(0.21)
    assert len(made) == 2 and ctl.references == 2
    np.testing.assert_allclose(made[1].plan, 0.25)
    assert made[1].started and made[1].mu == 7.0 and made[1].startup is made[0].startup
    # a path that cannot be fitted is rejected; the previous one stays
    assert ctl.set_path([0.0, 1.0, 2.0], [0.0, 0.0, 0.0], speed=1.0)
    loop.on_odometry(0.25, 0.0, 0.0, 0.0, 0.0, 0.0)
    _, rep = _cycle(loop, 0.26)
    assert ctl.rejected == 1 and "at least" in ctl.error and ctl.mpc is made[1]
    assert not rep.safe_stop
    with pytest.raises(ValueError, match="reference speed"):  # no speeds: refused at once
        ctl.set_path(x, np.zeros_like(x), t=np.zeros_like(x))


def test_sim_time_source_parameters() -> None:
    from nnilqr.ros2.sim import check_time_source

    check_time_source(False, 1.0, False)
    check_time_source(False, 1.0, True)  # follows someone else's /clock
    check_time_source(True, 0.5, False)
    for bad in ((False, 0.5, False), (True, 1.0, True), (True, 0.0, False)):
        with pytest.raises(ValueError):
            check_time_source(*bad)


# ------------------------------------------------------------------ live ROS 2, end to end
needs_ros = pytest.mark.skipif(
    not ROS_PYTHON.exists(),
    reason=f"{ROS_PYTHON} missing: build the ROS 2 environment with `make ros2-env`",
)

RUN_S = 20.0  # wall (= simulated) seconds of tracking
SPEED = 2.0  # m/s along the reference


def _reference_csv(path: Path) -> Path:
    """A 12 m straight then a 30 m left arc of radius 20 m, at 2 m/s: about 21 s of path."""
    s1 = np.arange(0.0, 12.0, 0.5)
    phi = np.arange(0.0, 30.0 / 20.0, 0.5 / 20.0)
    x = np.concatenate([s1, 12.0 + 20.0 * np.sin(phi)])
    y = np.concatenate([np.zeros_like(s1), 20.0 * (1.0 - np.cos(phi))])
    v = np.full(x.shape, SPEED)
    lines = ["x,y,v", *(f"{a:.6f},{b:.6f},{c:.3f}" for a, b, c in zip(x, y, v, strict=True))]
    path.write_text("\n".join(lines) + "\n")
    return path


def _train_model(path: Path) -> Path:
    """A tiny Warthog model: 1.5 min of simulated joystick driving, a few epochs."""
    from nnilqr import collect, dynamics
    from nnilqr.vehicles.warthog import SPEC, WarthogPlant, joystick_command

    rec = collect.drive(WarthogPlant(), joystick_command, 1.5, seed=3, progress=False)
    cols = [rec.state_names.index(n) for n in SPEC.state_names]
    X = rec.measured[:, cols]
    model, _ = dynamics.fit(
        X[:-1],
        rec.commands[:-1],
        X[1:],
        np.zeros(len(X) - 1, dtype=np.int64),
        state_names=SPEC.state_names,
        control_names=SPEC.control_names,
        dt=SPEC.dt,
        config=dynamics.FitConfig(hidden=(32, 32), epochs=10, rollout_steps=1, patience=5),
        progress=False,
    )
    return dynamics.save(model, path)


def _start(args: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    fh = log.open("w")
    return subprocess.Popen(
        [str(ROS_PYTHON), "-m", *args], stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=ROOT
    )


def _start_recorder_and_sim(
    vehicle: str,
    ref_csv: Path,
    bag_dir: Path,
    logs: dict[str, Path],
    env: dict[str, str],
    procs: dict[str, subprocess.Popen],
) -> None:
    """The recorder of ``vehicle``'s topics into ``bag_dir`` and its sim at ``ref_csv``'s
    start, into ``procs`` (the caller stops them)."""
    procs["bag"] = _start(
        ["nnilqr.ros2.bag", "--vehicle", vehicle, "--out", str(bag_dir)], logs["bag"], env
    )
    procs["sim"] = _start(
        ["nnilqr.ros2.sim", "--vehicle", vehicle, "--reference", str(ref_csv)], logs["sim"], env
    )


def _start_control(
    vehicle: str, model: Path, ref_csv: Path, log: Path, env: dict[str, str]
) -> subprocess.Popen:
    """The control node on ``ref_csv`` with the fix filter and a short horizon."""
    return _start(
        ["nnilqr.ros2.control", "--vehicle", vehicle, "--model", str(model),
         "--reference", str(ref_csv), "--fix", "--horizon", "30", "--window-points", "64"],
        log, env,
    )  # fmt: skip


def _path_publisher(tmp_path: Path, env: dict[str, str], period: float) -> subprocess.Popen:
    """The path node publishing the test reference on ``/plan`` every ``period`` s."""
    return _start(
        ["nnilqr.ros2.path", "--reference", str(_reference_csv(tmp_path / "ref.csv")),
         "--ros-args", "-p", f"period:={period}"],
        tmp_path / "path.log", env,
    )  # fmt: skip


def _wait_for(proc: subprocess.Popen, log: Path, text: str, timeout: float) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    tail = log.read_text(errors="replace")[-3000:]
    # the other nodes' logs of the test (same folder) say why, e.g. a node that never published
    others = "".join(
        f"\n--- {o.name}:\n{o.read_text(errors='replace')[-1500:]}"
        for o in sorted(log.parent.glob("*.log"))
        if o != log
    )
    raise AssertionError(f"{log.name}: no {text!r} (exit {proc.poll()}):\n{tail}{others}")


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def _read_bag(path: Path) -> dict[str, list[tuple[float, object]]]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, list[tuple[float, object]]] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_KILTED)) as reader:
        for conn, ts, raw in reader.messages():
            out.setdefault(conn.topic, []).append((ts / 1e9, reader.deserialize(raw, conn.msgtype)))
    return out


@pytest.fixture(scope="module")
def warthog_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny Warthog model of the live tests, trained once (on first use, so the first test
    overlaps the training with its nodes' start-up)."""
    return _train_model(tmp_path_factory.mktemp("model") / "warthog.npz")


def _ros_env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        ROS_DOMAIN_ID=str(random.SystemRandom().randint(1, 100)),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_LOG_DIR=str(tmp_path / "ros_log"),
        PYTHONUNBUFFERED="1",
        XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    )
    return env


@pytest.mark.live
@needs_ros
def test_live_an_interrupt_at_any_moment_ends_a_node_cleanly(tmp_path: Path) -> None:
    """SIGINT (and SIGTERM) a few milliseconds to half a second after the node is ready, while
    messages arrive: the recorder exits 0 within a few seconds and its bag is finalised (the
    rclpy handler's races once left it hung, or exited 1 from an invalid context)."""
    env = _ros_env(tmp_path)
    pub = _path_publisher(tmp_path, env, period=0.01)
    try:
        _wait_for(pub, tmp_path / "path.log", "ready", 60)
        for k, (delay, sig) in enumerate(
            [(0.0, signal.SIGINT), (0.013, signal.SIGINT), (0.05, signal.SIGTERM),
             (0.1, signal.SIGINT), (0.27, signal.SIGINT), (0.5, signal.SIGTERM)]
        ):  # fmt: skip
            out, log = tmp_path / f"bag{k}", tmp_path / f"bag{k}.log"
            proc = _start(
                ["nnilqr.ros2.bag", "--topic", "/plan=nav_msgs/msg/Path", "--out", str(out)],
                log, env,
            )  # fmt: skip
            try:
                _wait_for(proc, log, "ready", 60)
                time.sleep(delay)
                proc.send_signal(sig)
                code = proc.wait(10.0)
            finally:
                if proc.poll() is None:
                    proc.kill()
            assert code == 0, log.read_text()[-3000:]
            assert (out / "metadata.yaml").exists(), log.read_text()[-3000:]
    finally:
        _stop(pub)


@pytest.mark.live
@needs_ros
def test_live_a_recorder_on_sim_time_without_a_clock_keeps_every_message(tmp_path: Path) -> None:
    """``use_sim_time`` and no ``/clock`` publisher: the recorder holds what arrives for
    ``HOLD_S``, then warns and writes at stamp 0; nothing is lost, nothing waits in memory."""
    from nnilqr.ros2.bag import HOLD_S

    env = _ros_env(tmp_path)
    pub = _path_publisher(tmp_path, env, period=0.05)
    out, log = tmp_path / "bag", tmp_path / "bag.log"
    proc = _start(
        ["nnilqr.ros2.bag", "--topic", "/plan=nav_msgs/msg/Path", "--out", str(out),
         "--ros-args", "-p", "use_sim_time:=true"],
        log, env,
    )  # fmt: skip
    try:
        _wait_for(pub, tmp_path / "path.log", "ready", 60)
        _wait_for(proc, log, "ready", 60)
        _wait_for(proc, log, "no /clock", HOLD_S + 30)
        time.sleep(1.0)
    finally:
        code = _stop(proc)
        _stop(pub)
    text = log.read_text()
    assert code == 0, text[-3000:]
    stamps = [t for t, _ in _read_bag(out)["/plan"]]
    closed = next(line for line in text.splitlines() if "closed" in line)
    assert f"'/plan': {len(stamps)}" in closed
    assert f"{len(stamps)} received before the first /clock, {len(stamps)} of them" in closed
    assert len(stamps) >= 20 and all(t == 0.0 for t in stamps)


@pytest.mark.live
@needs_ros
def test_live_sim_and_control_over_ros2(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    from nnilqr.logs import read_log
    from nnilqr.reference import Reference

    ref_csv = _reference_csv(tmp_path / "ref.csv")
    env = _ros_env(tmp_path)
    bag_dir = tmp_path / "run_bag"
    logs = {n: tmp_path / f"{n}.log" for n in ("control", "sim", "bag")}
    procs: dict[str, subprocess.Popen] = {}
    try:
        # recorder and sim start first and the model trains while they come up; the sim idles
        # (its own command timeout holds it at rest) while the controller compiles; the run is
        # timed from the controller's first tracking tick
        _start_recorder_and_sim("warthog", ref_csv, bag_dir, logs, env, procs)
        t_train = time.monotonic()
        model = request.getfixturevalue("warthog_model")
        t_train = time.monotonic() - t_train
        procs["control"] = _start_control("warthog", model, ref_csv, logs["control"], env)
        for name in ("bag", "sim", "control"):
            _wait_for(procs[name], logs[name], "ready", 150)
        time.sleep(RUN_S)
        assert procs["control"].poll() is None, logs["control"].read_text()[-3000:]
        assert _stop(procs["sim"]) == 0, logs["sim"].read_text()[-3000:]
        time.sleep(1.5)  # the controller keeps publishing: safe stop
    finally:
        for name in ("sim", "control", "bag"):
            if name in procs:
                _stop(procs[name])
    assert procs["bag"].returncode == 0, logs["bag"].read_text()[-3000:]
    assert (bag_dir / "metadata.yaml").is_file()

    msgs = _read_bag(bag_dir)
    spec = vehicle_spec("warthog")
    diag = []
    for t, m in msgs["/diagnostics"]:
        vals = {kv.key: kv.value for kv in m.status[0].values}
        diag.append((t, vals["status"], vals["safe_stop"] == "true", int(vals["deadline_misses"])))
    t_start = next(d[0] for d in diag if not d[2])  # the controller started tracking
    truth = [(t, m) for t, m in msgs["/ground_truth/odom"] if t >= t_start]
    t_stop = msgs["/ground_truth/odom"][-1][0]  # the sim's last message
    assert t_stop - t_start > 0.8 * RUN_S, "the controller tracked for less time than asked"
    cmds = np.array([(t, m.linear.x, m.angular.z) for t, m in msgs["/cmd_vel"]])
    # every command finite and within bounds, before and after the stop
    assert np.all(np.isfinite(cmds[:, 1:]))
    assert np.all(cmds[:, 1:] >= spec.lower_array) and np.all(cmds[:, 1:] <= spec.upper_array)
    # command rate while the sim ran (>= 90 % of 20 Hz)
    live = cmds[(cmds[:, 0] >= t_start) & (cmds[:, 0] <= t_stop)]
    rate = len(live) / (t_stop - t_start)
    assert rate >= 0.9 / spec.dt, f"commands at {rate:.1f} Hz"

    # tracking, against the TRUE position: the vehicle advanced along the path and stayed close
    ref = Reference.from_xy(*np.loadtxt(ref_csv, delimiter=",", skiprows=1).T)
    s_prev, cte, s_end = None, [], 0.0
    for _, m in truth:
        p = m.pose.pose
        yaw = quaternion_to_yaw(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
        pr = ref.project(p.position.x, p.position.y, yaw, s_prev=s_prev, window=10.0)
        s_prev = float(pr.s)
        cte.append(float(pr.cross_track))
        s_end = max(s_end, s_prev)
    assert s_end > 0.5 * SPEED * RUN_S, f"the vehicle only reached s = {s_end:.1f} m"
    assert np.max(np.abs(cte)) < 1.5, f"max |cross-track| {np.max(np.abs(cte)):.2f} m"

    # diagnostics: live tracking before the stop, safe stop within 0.5 s after it
    during = [d for d in diag if t_start <= d[0] <= t_stop]
    assert during and np.mean([not d[2] for d in during]) > 0.9, "safe stops while tracking"
    after = [d for d in diag if d[0] > t_stop]
    first_stop = next(d for d in after if d[2])
    assert first_stop[1] == STALE_ODOMETRY
    assert first_stop[0] - t_stop <= 0.5, f"safe stop {first_stop[0] - t_stop:.2f} s after"
    assert all(d[2] for d in after if d[0] >= first_stop[0])
    after_cmds = cmds[cmds[:, 0] > first_stop[0]]
    assert len(after_cmds) > 5
    # the stop eases every command toward the safe one, never away from it
    gap = np.abs(after_cmds[:, 1:] - np.asarray(spec.safe_command))
    assert np.all(np.diff(gap, axis=0) <= 1e-9)
    np.testing.assert_allclose(after_cmds[-1, 1:], spec.safe_command, atol=1e-9)
    print(f"rate {rate:.1f} Hz, max |cte| {np.max(np.abs(cte)):.2f} m, s_end {s_end:.1f} m, "
          f"stop after {first_stop[0] - t_stop:.2f} s, deadline misses {diag[-1][3]}, "
          f"training {t_train:.0f} s")  # fmt: skip

    # the bag reads back through logs.py
    log, report = read_log(bag_dir, format="ros-bag", odom="/odom", cmd="/cmd_vel")
    assert report.format == "ros-bag"
    assert {"v", "w", "x", "y", "heading", "v_cmd", "w_cmd"} <= set(log.names)
    assert len(log.t) > 0.5 * RUN_S / spec.dt
    assert np.all(np.isfinite(log.channels["v_cmd"]))


RUN_CAR_S = 12.0  # wall (= simulated) seconds of the vehicle file's run


def _arc_csv(path: Path, straight: float, radius: float, arc: float, speed: float) -> Path:
    """A straight of ``straight`` m, then a left arc of ``arc`` m at ``radius``, at ``speed``."""
    step = max(0.5, speed / 10.0)
    s1 = np.arange(0.0, straight, step)
    phi = np.arange(0.0, arc / radius, step / radius)
    x = np.concatenate([s1, straight + radius * np.sin(phi)])
    y = np.concatenate([np.zeros_like(s1), radius * (1.0 - np.cos(phi))])
    rows = "".join(f"{a:.6f},{b:.6f},{speed:.3f}\n" for a, b in zip(x, y, strict=True))
    path.write_text("x,y,v\n" + rows)
    return path


@pytest.mark.live
@needs_ros
@pytest.mark.parametrize(
    ("vehicle", "speed"),
    [("rc_car", SPEED), ("iac", 10.0)],
    ids=["rc_car-pedals-and-steering-rate", "iac-lateral-speed-and-steering-angle"],
)
def test_live_a_vehicle_file_over_ros2(tmp_path: Path, vehicle: str, speed: float) -> None:
    """A car defined by a file alone runs through the sim, control and recorder nodes on the
    topics its definition gives: the example RC car (throttle, brake and a steering-rate
    command, a steering report) and the IAC car (throttle, brake pressure in kPa, a steering
    angle command; its model's lateral speed from the odometry's twist). The recording trains
    a model without a --map."""
    from typer.testing import CliRunner

    from nnilqr import dynamics, experiments, vehicles
    from nnilqr.cli import app
    from nnilqr.reference import Reference
    from nnilqr.ros2.topics import vehicle_topics

    rc = str(vehicles.EXAMPLES_DIR / f"{vehicle}.toml")
    vdef = vehicles.get(rc)
    topics = vehicle_topics(vdef)
    if speed == SPEED:
        ref_csv = _reference_csv(tmp_path / "ref.csv")
    else:  # a car at speed: bends of 100 m radius
        ref_csv = _arc_csv(tmp_path / "ref.csv", 60.0, 100.0, 150.0, speed)
    env = _ros_env(tmp_path)
    bag_dir = tmp_path / "run_bag"
    logs = {n: tmp_path / f"{n}.log" for n in ("control", "sim", "bag")}
    procs: dict[str, subprocess.Popen] = {}
    try:
        _start_recorder_and_sim(rc, ref_csv, bag_dir, logs, env, procs)
        model, _, _ = experiments.train_on_simulated_driving(rc, 1.5, 3, 10, progress=False)
        model_path = dynamics.save(model, tmp_path / "rc.npz")
        procs["control"] = _start_control(rc, model_path, ref_csv, logs["control"], env)
        for name in ("bag", "sim", "control"):
            _wait_for(procs[name], logs[name], "ready", 150)
        time.sleep(RUN_CAR_S)
        assert procs["control"].poll() is None, logs["control"].read_text()[-3000:]
    finally:
        for name in ("sim", "control", "bag"):
            if name in procs:
                _stop(procs[name])
    assert procs["bag"].returncode == 0, logs["bag"].read_text()[-3000:]
    msgs = _read_bag(bag_dir)
    spec = vdef.spec
    for k, c in enumerate(topics.commands):  # every command on its own topic, finite, in bounds
        vals = np.array([m.data for _, m in msgs[c.default]])
        assert len(vals) > 0.9 * RUN_CAR_S / spec.dt, f"{c.default}: {len(vals)} messages"
        assert np.all(np.isfinite(vals))
        assert np.all((vals >= spec.lower_array[k]) & (vals <= spec.upper_array[k])), c.name
    for _, topic in topics.steering.values():
        assert len(msgs[topic]) > 0.9 * RUN_CAR_S / spec.dt, f"no steering report on {topic}"
    ref = Reference.from_xy(*np.loadtxt(ref_csv, delimiter=",", skiprows=1).T)
    s_prev, s_end, cte = None, 0.0, []
    for _, m in msgs["/ground_truth/odom"]:
        p = m.pose.pose
        yaw = quaternion_to_yaw(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
        pr = ref.project(p.position.x, p.position.y, yaw, s_prev=s_prev, window=10.0)
        s_prev = float(pr.s)
        s_end = max(s_end, s_prev)
        cte.append(float(pr.cross_track))
    assert s_end > 0.3 * speed * RUN_CAR_S, f"the car only reached s = {s_end:.1f} m"
    assert np.max(np.abs(cte)) < 1.5, f"max |cross-track| {np.max(np.abs(cte)):.2f} m"
    res = CliRunner().invoke(
        app, ["train", "--vehicle", rc, "--data", str(bag_dir), "--epochs", "1", "--quiet",
              "--out", str(tmp_path / "from_bag.npz")]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    if "vy" in spec.state_names:  # the sim publishes the lateral speed the model needs
        vy = np.array([m.twist.twist.linear.y for _, m in msgs["/odom"]])
        assert np.all(np.isfinite(vy)) and np.any(vy != 0.0)
    print(f"{vehicle}: s_end {s_end:.1f} m, max |cte| {np.max(np.abs(cte)):.2f} m")


RUN_SIM_S = 8.0  # simulated seconds of tracking on /clock


@pytest.mark.live
@needs_ros
def test_live_on_sim_time_with_a_path_topic_and_a_params_file(
    tmp_path: Path, warthog_model: Path
) -> None:
    """The sim publishes /clock and the others follow it; the control node takes its settings
    from a params file and an mpc.toml, waits for a nav_msgs/Path, and publishes TwistStamped."""
    from nnilqr.reference import Reference

    ref_csv = _reference_csv(tmp_path / "ref.csv")
    params = tmp_path / "mpc.yaml"
    params.write_text(
        "nnilqr_control:\n  ros__parameters:\n    use_sim_time: true\n"
        "    twist_stamped: true\n    mpc:\n      horizon: 30\n      window_points: 64\n"
        "    weights:\n      heading: 3\n"
    )
    toml = tmp_path / "mpc.toml"
    toml.write_text("[weights]\nspeed = 0.6\n")
    env = _ros_env(tmp_path)
    bag_dir = tmp_path / "run_bag"
    logs = {n: tmp_path / f"{n}.log" for n in ("control", "sim", "bag", "path")}
    follow = ["--ros-args", "-p", "use_sim_time:=true"]
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["bag"] = _start(
            ["nnilqr.ros2.bag", "--vehicle", "warthog", "--out", str(bag_dir), "--topic",
             "/plan=nav_msgs/msg/Path", *follow, "-p", "twist_stamped:=true"],
            logs["bag"],
            env,
        )  # fmt: skip
        procs["sim"] = _start(
            ["nnilqr.ros2.sim", "--vehicle", "warthog", "--reference", str(ref_csv),
             "--ros-args", "-p", "publish_clock:=true", "-p", "twist_stamped:=true"],
            logs["sim"],
            env,
        )  # fmt: skip
        procs["control"] = _start(
            ["nnilqr.ros2.control", "--vehicle", "warthog", "--model", str(warthog_model),
             "--reference-topic", "/plan", "--mpc-config", str(toml),
             "--ros-args", "--params-file", str(params)],
            logs["control"],
            env,
        )  # fmt: skip
        for name in ("bag", "sim", "control"):
            _wait_for(procs[name], logs[name], "ready", 150)
        time.sleep(2.0)  # no path yet: the controller holds the vehicle
        procs["path"] = _start(
            ["nnilqr.ros2.path", "--reference", str(ref_csv), *follow], logs["path"], env
        )
        # the first path's fit and MPC build run in the solver thread, behind the odometry
        # (on a loaded 2-core machine, seconds): a generous limit, the logs say why on expiry
        _wait_for(procs["control"], logs["control"], "tracking reference 1", 120)
        time.sleep(RUN_SIM_S)
        assert procs["control"].poll() is None, logs["control"].read_text()[-3000:]
    finally:
        for name in ("path", "sim", "control", "bag"):
            if name in procs:
                _stop(procs[name])
    assert procs["bag"].returncode == 0, logs["bag"].read_text()[-3000:]
    control_log = logs["control"].read_text()
    # the params file over the mpc.toml over the vehicle's defaults
    for text in ("horizon 30", "window 64 rows", "heading 3", "speed 0.6", "/plan: new path"):
        assert text in control_log, f"no {text!r} in the control log:\n{control_log[-3000:]}"

    msgs = _read_bag(bag_dir)
    spec = vehicle_spec("warthog")
    diag = []
    for t, m in msgs["/diagnostics"]:
        vals = {kv.key: kv.value for kv in m.status[0].values}
        diag.append((t, vals["status"], vals["safe_stop"] == "true"))
    assert diag[0][0] < 1e5, "the bag is not on simulated time"  # /clock starts at 0
    t_start = next(d[0] for d in diag if not d[2])
    waiting = [d for d in diag if d[0] < t_start]
    assert waiting and all(d[1] == NO_REFERENCE and d[2] for d in waiting[-10:])
    # TwistStamped commands, stamped on the controller's (simulated) clock
    cmds = [(t, m) for t, m in msgs["/cmd_vel"]]
    stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in cmds])
    recv = np.array([t for t, _ in cmds])
    # the recorder's own clock reads 0 until its first /clock message; what arrives before it
    # is held and stamped with the first reading, so no command sits at 0 before the clock
    assert np.all(recv > 0.0), f"{int((recv <= 0.0).sum())} commands at 0 in the bag"
    # (the recorder's first /clock can come seconds after the controller's, a matter of
    # discovery: 1-30 % of the commands here; the rest are on its running clock)
    held = recv == recv.min()
    assert (~held).sum() >= 50, f"{int(held.sum())} of {held.size} commands before the clock"
    assert np.all(np.abs(stamps[~held] - recv[~held]) < 0.5)
    assert np.all(np.diff(stamps) >= 0)
    u = np.array([(m.twist.linear.x, m.twist.angular.z) for _, m in cmds])
    assert (
        np.all(np.isfinite(u)) and np.all(u >= spec.lower_array) and np.all(u <= spec.upper_array)
    )
    t_stop = msgs["/ground_truth/odom"][-1][0]
    live = recv[(recv >= t_start) & (recv <= t_stop)]
    assert t_stop - t_start > 0.8 * RUN_SIM_S
    rate = len(live) / (t_stop - t_start)  # per simulated second
    assert rate >= 0.9 / spec.dt, f"commands at {rate:.1f} Hz of simulated time"
    # tracked the published path, against the true position
    ref = Reference.from_xy(*np.loadtxt(ref_csv, delimiter=",", skiprows=1).T)
    s_prev, cte, s_end = None, [], 0.0
    for t, m in msgs["/ground_truth/odom"]:
        if t < t_start:
            continue
        p = m.pose.pose
        yaw = quaternion_to_yaw(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
        pr = ref.project(p.position.x, p.position.y, yaw, s_prev=s_prev, window=10.0)
        s_prev = float(pr.s)
        cte.append(float(pr.cross_track))
        s_end = max(s_end, s_prev)
    assert s_end > 0.3 * SPEED * RUN_SIM_S, f"the vehicle only reached s = {s_end:.1f} m"
    assert np.max(np.abs(cte)) < 1.5, f"max |cross-track| {np.max(np.abs(cte)):.2f} m"
    print(f"sim time: rate {rate:.1f} Hz, max |cte| {np.max(np.abs(cte)):.2f} m, "
          f"s_end {s_end:.1f} m, waited {len(waiting)} ticks for the path")  # fmt: skip


_CLOCK_SCRIPT = """
import pathlib, signal, sys, time
import rclpy
from builtin_interfaces.msg import Time
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
flag = pathlib.Path(sys.argv[1])
rclpy.init()
pub = Node("test_clock").create_publisher(Clock, "/clock", 10)
print("publishing", flush=True)
k = 0
while True:  # 20 Hz from 100 s on; from 10 s on once the flag file exists
    ns = (10 if flag.exists() else 100) * 10**9 + k * 50_000_000
    pub.publish(Clock(clock=Time(sec=ns // 10**9, nanosec=ns % 10**9)))
    k += 1
    time.sleep(0.05)
"""


@pytest.mark.live
@needs_ros
def test_live_a_clock_that_jumps_back_is_reported(tmp_path: Path, warthog_model: Path) -> None:
    """On simulated time, a clock that jumps back (a replay restarted, a second /clock
    publisher) makes everything stamped before it look stale: the control node says so."""
    env = _ros_env(tmp_path)
    script, flag = tmp_path / "clock.py", tmp_path / "jump"
    script.write_text(_CLOCK_SCRIPT)
    logs = {n: tmp_path / f"{n}.log" for n in ("clock", "control")}
    procs: dict[str, subprocess.Popen] = {}
    try:
        fh = logs["clock"].open("w")
        procs["clock"] = subprocess.Popen(
            [str(ROS_PYTHON), str(script), str(flag)], stdout=fh, stderr=subprocess.STDOUT, env=env
        )
        procs["control"] = _start(
            ["nnilqr.ros2.control", "--vehicle", "warthog", "--model", str(warthog_model),
             "--reference-topic", "/plan", "--ros-args", "-p", "use_sim_time:=true"],
            logs["control"],
            env,
        )  # fmt: skip
        _wait_for(procs["control"], logs["control"], "ready", 150)
        time.sleep(1.0)
        assert "clock jumped back" not in logs["control"].read_text()  # a running clock: quiet
        flag.touch()
        _wait_for(procs["control"], logs["control"], "clock jumped back by", 30)
        text = logs["control"].read_text()
        back = float(text.split("clock jumped back by ")[1].split(" s")[0])
        assert 85.0 < back <= 90.0, text[-2000:]  # 100 s + k periods -> 10 s + (k + 1) periods
    finally:
        for p in procs.values():
            _stop(p)


@pytest.mark.parametrize("module", ["control", "sim", "bag", "path"])
def test_node_command_lines(module: str) -> None:
    """The nodes' argparse front ends (importable without ROS; the live test runs them)."""
    import importlib

    mod = importlib.import_module(f"nnilqr.ros2.{module}")
    text = mod.parser().format_help()
    prog = {"path": "python -m nnilqr.ros2.path", "bag": "nnilqr ros2 record"}.get(
        module, f"nnilqr ros2 {module}"
    )
    assert "--vehicle" in text and f"usage: {prog}" in text
    with pytest.raises(SystemExit):
        mod.parser().parse_args(["--vehicle", "gem", "--no-such-option"])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
