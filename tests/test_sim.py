"""sim.run: the closed loop's bookkeeping, with scripted controllers (no solver to compile).

What is checked: the run log has its documented columns and one row per period; a run is
reproducible from its seed; the controller sees the estimator's pose, or the raw GNSS pose
with ``estimator=False``; a vehicle that never moves ends at the time limit, not completed;
commands outside the bounds or non-finite are counted (and clipped by the plant); a plant that
lacks a needed state, and bad configuration values, raise naming them. The closed-loop control
laws themselves are tested in test_baselines.py and test_mpc.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nnilqr import baselines
from nnilqr.estimate import FilterConfig
from nnilqr.mpc import Observation, StepRecord
from nnilqr.reference import Reference
from nnilqr.sensors import GpsConfig
from nnilqr.sim import SimConfig, run
from nnilqr.vehicles import warthog

SPEC = warthog.SPEC
MODEL_STATES = warthog.SPEC.state_names


def straight(length: float = 20.0, speed: float = 2.0) -> Reference:
    x = np.linspace(0.0, length, 21)
    return Reference.from_xy(x, np.zeros_like(x), np.full(x.size, speed))


class Scripted:
    """A controller that sends ``command(k)`` at step k and keeps every observation."""

    def __init__(self, command) -> None:
        self.spec = SPEC
        self.name = "scripted"
        self.command = command
        self.observations: list[Observation] = []

    def reset(self, s0: float | None = None) -> None:
        self.observations = []

    def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
        k = len(self.observations)
        self.observations.append(obs)
        rec = StepRecord(
            status="scripted", iterations=0, cost=math.nan, solve_ms=0.0, fallback=False,
            safe_stop=False, s=math.nan, cross_track=math.nan, heading_error=math.nan,
            v_ref=math.nan,
        )  # fmt: skip
        return np.asarray(self.command(k), dtype=float), rec


def short(**kw) -> SimConfig:
    return SimConfig(time_limit_factor=0.05, time_limit_extra=1.0, **kw)


LOG_COLUMNS = {
    "t", "x_true", "y_true", "heading_true", "v_true", "x_meas", "y_meas", "heading_meas",
    "v_meas", "gps_valid", "x_est", "y_est", "heading_est", "s_true", "cte_true",
    "heading_err_true", "v_ref", "cte_meas", "v_ref_meas", "s_ctrl", "cte_ctrl", "status",
    "iterations", "cost", "solve_ms", "fallback", "safe_stop", "step_ms", "u_v_cmd", "u_w_cmd",
    "ood", "spread", "yaw_gain",
}  # fmt: skip


def test_a_run_tracks_its_path_and_logs_every_period() -> None:
    ref = straight()
    ctrl = baselines.make_baseline("pure-pursuit", "warthog", ref)
    res = run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, seed=3)
    log = res.log
    assert res.completed and res.reason == "completed" and res.out_of_bounds == 0
    assert LOG_COLUMNS <= set(log.columns)
    np.testing.assert_allclose(np.diff(log["t"]), SPEC.dt)
    assert log["s_true"].is_monotonic_increasing  # it drives forward along the path
    assert log["s_true"].iloc[-1] >= ref.length - 2.0
    assert np.abs(log["cte_true"]).max() < 0.5
    assert res.metrics.to_dict()["ace"] == pytest.approx(np.abs(log["cte_true"]).mean())


def test_same_seed_same_run_other_seed_other_noise() -> None:
    ref = straight()

    def once(seed: int):
        ctrl = baselines.make_baseline("pure-pursuit", "warthog", ref)
        return run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, seed=seed, config=short())

    a, b, c = once(1), once(1), once(2)
    cols = ["x_true", "y_true", "x_meas", "y_meas", "u_v_cmd", "u_w_cmd"]
    np.testing.assert_array_equal(a.log[cols].to_numpy(), b.log[cols].to_numpy())
    assert not np.allclose(a.log["x_meas"], c.log["x_meas"])


def test_controller_sees_the_estimate_or_the_raw_gnss_pose() -> None:
    ref = straight()
    for estimator in (True, False):
        ctrl = Scripted(lambda k: [1.0, 0.0])
        res = run(
            warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, seed=0,
            config=short(estimator=estimator),
        )  # fmt: skip
        log = res.log
        poses = np.array([o.pose for o in ctrl.observations])
        assert len(ctrl.observations) == len(log)
        cols = ["x_est", "y_est"] if estimator else ["x_meas", "y_meas"]
        valid = np.isfinite(poses[:, 0])
        np.testing.assert_allclose(poses[valid, :2], log.loc[valid, cols].to_numpy())
        if estimator:  # the filter smooths the GNSS noise: its pose is not the raw fix
            assert not np.allclose(log["x_est"], log["x_meas"], equal_nan=True)
        # the odometry the model reads: (v, w) of the true state plus small noise
        xm = np.array([o.model_state for o in ctrl.observations])
        assert np.abs(xm[:, 0] - log["v_true"]).max() < 0.2


def test_the_default_filter_trusts_the_fixes_as_their_receiver_grade_allows(monkeypatch) -> None:
    """``SimConfig.pose_filter``: the receiver's total position sigma unless a filter is given;
    the run builds its filter from it."""
    import nnilqr.sim as sim_module

    rtk = GpsConfig(offset_sigma=0.02, white_sigma=0.01)
    assert SimConfig().pose_filter.sigma_gps == pytest.approx(GpsConfig().position_sigma)
    assert SimConfig(gps=rtk).pose_filter.sigma_gps == pytest.approx(math.hypot(0.02, 0.01))
    assert SimConfig(gps=GpsConfig(offset_sigma=0.0, white_sigma=0.0)).pose_filter.sigma_gps > 0
    given = FilterConfig(sigma_gps=0.5)
    assert SimConfig(gps=rtk, filter=given).pose_filter is given
    built: list[FilterConfig] = []

    class Spy(sim_module.PoseFilter):
        def __init__(self, config: FilterConfig = FilterConfig()) -> None:
            built.append(config)
            super().__init__(config)

    monkeypatch.setattr(sim_module, "PoseFilter", Spy)
    for filt, want in ((None, math.hypot(0.02, 0.01)), (given, 0.5)):
        run(warthog.WarthogPlant(), Scripted(lambda k: [1.0, 0.0]), straight(), MODEL_STATES,
            seed=0, config=short(gps=rtk, filter=filt))  # fmt: skip
        assert built[-1].sigma_gps == pytest.approx(want)


def test_a_vehicle_that_never_moves_ends_at_the_time_limit() -> None:
    ref = straight()
    ctrl = Scripted(lambda k: [0.0, 0.0])
    cfg = SimConfig(time_limit_factor=0.1, time_limit_extra=0.5)
    res = run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, seed=0, config=cfg)
    assert not res.completed and res.reason == "time_limit"
    limit = 0.1 * ref.length / 2.0 + 0.5
    assert len(res.log) == math.ceil(limit / SPEC.dt)
    assert res.log["s_true"].max() < 0.5


def test_out_of_bound_and_nonfinite_commands_are_counted() -> None:
    ref = straight()
    bad = {3: [1e3, 0.0], 5: [math.nan, 0.0], 8: [0.5, -1e3]}
    ctrl = Scripted(lambda k: bad.get(k, [0.5, 0.0]))
    res = run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, seed=0, config=short())
    assert res.out_of_bounds == len(bad)
    assert np.all(np.isfinite(res.log[["x_true", "y_true", "v_true"]].to_numpy()))
    assert res.log["v_true"].max() <= SPEC.upper_array[0] + 1e-9  # the plant clipped 1e3


class _NoYawPlant:
    """A Warthog plant that hides its yaw rate (a misconfigured simulator)."""

    def __init__(self) -> None:
        self._p = warthog.WarthogPlant()
        self.spec = self._p.spec
        self.state_names = tuple(n for n in self._p.state_names if n != "w")

    def reset(self, **kw):
        return self._p.reset(**kw)

    def step(self, u):
        return self._p.step(u)


def test_missing_plant_state_and_bad_config_are_named() -> None:
    ref = straight()
    with pytest.raises(ValueError, match=r"has no state\(s\) \['w'\]"):
        run(_NoYawPlant(), Scripted(lambda k: [0.0, 0.0]), ref, MODEL_STATES)
    for field, value in (
        ("laps", 0),
        ("time_limit_factor", -1.0),
        ("end_tolerance", math.nan),
        ("projection_window", 0.0),
        ("time_limit_extra", -2.0),
    ):
        with pytest.raises(ValueError, match=f"SimConfig.{field}"):
            SimConfig(**{field: value})
    with pytest.raises(ValueError, match=r"odometry_sigma\['v'\]"):
        SimConfig(odometry_sigma={"v": -0.1})


def test_gnss_dropouts_reach_the_log_and_the_filter_carries_on() -> None:
    ref = straight()
    gps = GpsConfig(dropout_prob=0.5, dropout_burst=3.0)
    ctrl = Scripted(lambda k: [1.0, 0.0])
    res = run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, seed=4, config=short(gps=gps))
    log = res.log
    lost = ~log["gps_valid"].to_numpy()
    assert lost.any() and not lost.all()
    assert np.all(np.isnan(log.loc[lost, "cte_meas"]))
    started = np.isfinite(log["x_est"].to_numpy())
    # once initialised, the estimate continues through the dropouts
    first = int(np.argmax(started))
    assert np.all(started[first:])


def test_a_late_first_fix_is_waited_for_and_a_missing_one_ends_the_run() -> None:
    """GNSS latency of 8 periods (the first 8 observations have no position): pure pursuit
    waits and completes. A receiver that never gets a fix ends the run as no_fix_timeout."""
    ref = straight()
    ctrl = baselines.make_baseline("pure-pursuit", "warthog", ref)
    res = run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, config=SimConfig(
        gps=GpsConfig(latency_steps=8)))  # fmt: skip
    assert res.completed, res.log["status"].value_counts().to_dict()
    assert (res.log["status"].iloc[:8] == "waiting_for_fix").all()
    assert not res.log["safe_stop"].any()
    safety = baselines.SafetyConfig(startup_timeout=1.0)
    ctrl = baselines.make_baseline("pure-pursuit", "warthog", ref, safety=safety)
    res = run(warthog.WarthogPlant(), ctrl, ref, MODEL_STATES, config=SimConfig(
        gps=GpsConfig(latency_steps=100_000)))  # fmt: skip
    assert not res.completed and res.reason == "no_fix_timeout", res.reason
    assert "fix" in res.detail
    assert res.log["t"].iloc[-1] == pytest.approx(1.0 + SPEC.dt, abs=1e-9)


class Runaway:
    """A broken plant whose speed grows 50 % every period whatever the command."""

    spec = SPEC
    state_names = ("x", "y", "heading", "v", "w")

    def __init__(self) -> None:
        self.s = np.zeros(5)
        self.clipped_commands = 0

    def reset(self, seed=None, state=None) -> np.ndarray:
        self.s = np.zeros(5)
        for k, v in (state or {}).items():
            self.s[self.state_names.index(k)] = v
        self.s[3] = 1.0
        return self.s.copy()

    def step(self, u) -> np.ndarray:
        self.s[0] += self.s[3] * SPEC.dt
        self.s[3] *= 1.5
        return self.s.copy()


def test_a_diverging_plant_ends_the_run_with_its_reason() -> None:
    ref = straight(length=200.0)
    res = run(Runaway(), Scripted(lambda k: [1.0, 0.0]), ref, MODEL_STATES, config=short())
    assert not res.completed and res.reason == "diverged", res.reason
    assert "diverged" in res.detail and res.log["v_true"].max() <= 2 * 4.5 + 1e-9
    res = run(Runaway(), Scripted(lambda k: [1.0, 0.0]), ref, MODEL_STATES,
              config=short(max_speed=3.0))  # fmt: skip
    assert res.reason == "diverged" and res.log["v_true"].max() <= 3.0
    with pytest.raises(ValueError, match="max_speed"):
        SimConfig(max_speed=-1.0)
