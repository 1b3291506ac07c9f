"""The MPC in closed loop on a toy skid-steer vehicle whose model is known exactly.

The learned model is replaced by its ground truth (a first-order lag on v and w), so these tests
check the controller itself: tracking, steering signs, bounds, fallback and safe stop.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np
import pytest

from nnilqr.dynamics import MLPModel
from nnilqr.mpc import MPC, MPCConfig, Observation
from nnilqr.reference import Reference
from nnilqr.sim import SimConfig, run
from nnilqr.vehicles.base import VehicleSpec, sanitize_command
from nnilqr.vehicles.tracking import TrackingWeights, unicycle_problem

DT = 0.05
LAG = 0.25  # fraction of the command gap closed per step
SPEC = VehicleSpec(
    name="toy-skid",
    dt=DT,
    state_names=("v", "w"),
    state_units=("m/s", "rad/s"),
    control_names=("v_cmd", "w_cmd"),
    control_units=("m/s", "rad/s"),
    lower=(-4.5, -math.pi),
    upper=(4.5, math.pi),
    safe_command=(0.0, 0.0),
    stop_rates=(1.5, 3.0),
)
CONFIG = MPCConfig(horizon=30, iterations=3, window_points=64)


def warthog_problem(model_step, dt, horizon_points, formulation="frenet"):
    """The unicycle problem with the toy vehicle's commands and bounds."""
    return unicycle_problem(
        model_step,
        vehicle=SPEC.name,
        control_names=SPEC.control_names,
        bounds=(SPEC.lower, SPEC.upper),
        weights=TrackingWeights(control=(0.001, 0.01)),
        dt=dt,
        horizon_points=horizon_points,
        formulation=formulation,
    )


def lag_model(xm: jnp.ndarray, u: jnp.ndarray, p: jnp.ndarray) -> jnp.ndarray:
    """The toy vehicle's true velocity dynamics; ``p`` scales the result (NaN injects faults)."""
    return (xm + LAG * (u - xm)) * p


class ToyPlant:
    """Unicycle with the lag above: the ground truth of ``lag_model``."""

    spec = SPEC
    state_names = ("x", "y", "heading", "v", "w")

    def __init__(self) -> None:
        self.s = np.zeros(5)
        self.clipped_commands = 0

    def reset(
        self, seed: int | None = None, state: Mapping[str, float] | None = None
    ) -> np.ndarray:
        self.s = np.zeros(5)
        for k, v in (state or {}).items():
            self.s[self.state_names.index(k)] = v
        self.clipped_commands = 0
        return self.s.copy()

    def step(self, u: object) -> np.ndarray:
        u, bad = sanitize_command(u, SPEC)
        self.clipped_commands += bad
        x, y, th, v, w = self.s
        x, y, th = x + v * math.cos(th) * DT, y + v * math.sin(th) * DT, th + w * DT
        v, w = v + LAG * (u[0] - v), w + LAG * (u[1] - w)
        self.s = np.array([x, y, th, v, w])
        return self.s.copy()


def circle(radius: float = 15.0, speed: float = 3.0) -> Reference:
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    return Reference.from_xy(
        radius * np.sin(th), radius * (1 - np.cos(th)), np.full(th.size, speed), closed=True
    )


def straight(length: float = 60.0, speed: float = 3.0) -> Reference:
    x = np.linspace(0, length, 60)
    return Reference.from_xy(x, np.zeros_like(x), np.full(x.size, speed))


def make_mpc(ref: Reference, formulation: str = "frenet", config: MPCConfig = CONFIG) -> MPC:
    problem = warthog_problem(lag_model, DT, config.window_points, formulation=formulation)
    return MPC(problem, jnp.asarray(1.0), ref, SPEC, config)


def exact_sim() -> SimConfig:
    from nnilqr.sensors import GpsConfig

    gps = GpsConfig(
        offset_sigma=0.0, white_sigma=0.0, heading_sigma=0.0, speed_sigma=0.0, fix_rate=None
    )
    return SimConfig(gps=gps, odometry_sigma={}, estimator=False)


@pytest.mark.parametrize("formulation", ["frenet", "paper"])
def test_tracks_a_circle_with_bounded_finite_commands(formulation: str) -> None:
    ref = circle()
    result = run(ToyPlant(), make_mpc(ref, formulation), ref, ("v", "w"), config=exact_sim())
    assert result.completed, result.reason
    assert result.out_of_bounds == 0
    U = result.log[["u_v_cmd", "u_w_cmd"]].to_numpy()
    assert np.all(np.isfinite(U))
    # after the start from rest, the vehicle holds the circle
    late = result.log[result.log["t"] > 8.0]
    assert np.abs(late["cte_true"]).max() < (0.3 if formulation == "frenet" else 1.0)
    assert np.abs(late["v_true"] - late["v_ref"]).mean() < 0.3
    assert result.metrics.fallback_steps == 0 and result.metrics.safe_stop_steps == 0
    # a left (counter-clockwise) circle needs positive yaw-rate commands
    assert late["u_w_cmd"].median() == pytest.approx(3.0 / 15.0, rel=0.3)


def test_frenet_beats_paper_formulation_on_the_circle() -> None:
    ref = circle(radius=10.0)  # its start projects onto the seam (s = L): progress still counts
    ace = {}
    for f in ("frenet", "paper"):
        r = run(ToyPlant(), make_mpc(ref, f), ref, ("v", "w"), config=exact_sim())
        assert r.completed, r.reason
        assert r.log["t"].iloc[-1] > 0.9 * ref.length / 3.0
        ace[f] = r.metrics.true.ace
    assert ace["frenet"] < ace["paper"]


@pytest.mark.parametrize(("offset", "sign"), [(1.0, -1.0), (-1.0, 1.0)])
def test_left_of_path_steers_right(offset: float, sign: float) -> None:
    ref = straight()
    mpc = make_mpc(ref)
    obs = Observation(t=0.0, pose=np.array([5.0, offset, 0.0]), model_state=np.array([3.0, 0.0]))
    u, rec = mpc.step(obs)
    assert rec.status in ("converged", "max_iterations")
    assert np.sign(u[1]) == sign, f"offset {offset} m gave w_cmd {u[1]}"
    assert rec.cross_track == pytest.approx(offset, abs=1e-6)


def test_slow_vehicle_speeds_up() -> None:
    mpc = make_mpc(straight(speed=3.0))
    u, _ = mpc.step(Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([1.0, 0.0])))
    assert u[0] > 1.0


def test_injected_solver_failure_falls_back_then_stops() -> None:
    ref = straight()
    mpc = make_mpc(ref)
    obs = Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([3.0, 0.0]))
    _, rec = mpc.step(obs)
    assert not rec.fallback
    mpc.model_params = jnp.asarray(np.nan)  # the model now returns NaN: every solve fails
    records = []
    for k in range(1, CONFIG.max_failures + 3):
        u, rec = mpc.step(
            Observation(k * DT, np.array([5.0 + 0.15 * k, 0.0, 0.0]), np.array([3.0, 0.0]))
        )
        assert (
            np.all(np.isfinite(u))
            and np.all(u >= SPEC.lower_array)
            and np.all(u <= SPEC.upper_array)
        )
        records.append(rec)
    assert all(r.fallback for r in records[: CONFIG.max_failures - 1])
    assert records[CONFIG.max_failures - 1].safe_stop
    assert all(r.safe_stop for r in records[CONFIG.max_failures - 1 :])
    # the stop ramps v_cmd down within the rate limit, toward zero
    assert records[-1].status == "safe_stop"
    mpc.model_params = jnp.asarray(1.0)
    u, rec = mpc.step(obs)
    assert rec.safe_stop, "a safe stop stays latched until reset"
    mpc.reset()
    u, rec = mpc.step(obs)
    assert not rec.safe_stop


def test_fallback_applies_the_plan_in_time_order() -> None:
    """After a solve, plan[0] is the command for the next period; a fallback applies it, then
    the one after (never the same command twice)."""
    mpc = make_mpc(straight())
    mpc.step(Observation(0.0, np.array([5.0, 0.3, 0.1]), np.array([2.0, 0.0])))
    plan = mpc.plan.copy()
    assert not np.allclose(plan[0], plan[1]), "the test needs a plan that changes"
    mpc.model_params = jnp.asarray(np.nan)
    for k in (1, 2):
        u, rec = mpc.step(Observation(k * DT, np.array([5.3, 0.3, 0.1]), np.array([2.0, 0.0])))
        assert rec.fallback and not rec.safe_stop
        np.testing.assert_allclose(u, np.clip(plan[k - 1], SPEC.lower_array, SPEC.upper_array))


def test_warm_start_catches_up_when_measurements_were_skipped(monkeypatch) -> None:
    """An observation three periods after the last solved one warm-starts from the plan
    advanced by three periods (a live loop that skipped odometry), not by one."""
    import nnilqr.mpc as mpc_mod

    seen = []
    real = mpc_mod.fused_step

    def spy(*args):
        seen.append(np.asarray(args[11]))  # U0 (see fused_step's argument list)
        return real(*args)

    mpc = make_mpc(straight())
    mpc.step(Observation(0.0, np.array([5.0, 0.3, 0.1]), np.array([2.0, 0.0])))
    plan = mpc.plan.copy()  # that solve's plan shifted by one period
    monkeypatch.setattr(mpc_mod, "fused_step", spy)
    mpc.step(Observation(3 * DT, np.array([5.4, 0.3, 0.1]), np.array([2.0, 0.0])))
    expect = np.concatenate([plan[2:], np.repeat(plan[-1:], 2, axis=0)])  # shifted by three
    np.testing.assert_allclose(seen[0], expect)


def test_the_regularization_handed_to_the_next_step_is_capped(monkeypatch) -> None:
    """A solve that ends with a huge mu (its line searches kept failing) hands the next step at
    most ``mu_carry_max``: an uncapped mu freezes the plan while the error grows."""
    import nnilqr.mpc as mpc_mod

    real = mpc_mod.fused_step
    seen = []

    def inflated(*args):
        seen.append(float(args[12]))  # mu0 (see fused_step's argument list)
        return real(*args)._replace(mu=jnp.asarray(5e8))

    config = dataclasses.replace(CONFIG, backend="jax", cold_start_solves=1, mu_carry_max=10.0)
    mpc = make_mpc(straight(), config=config)
    monkeypatch.setattr(mpc_mod, "fused_step", inflated)
    for k in range(3):
        _, rec = mpc.step(
            Observation(k * DT, np.array([5.0 + 0.15 * k, 0.3, 0.0]), np.array([3.0, 0.0]))
        )
        assert not rec.fallback
        assert mpc.mu == 10.0
    assert seen == [0.0, 10.0, 10.0]
    with pytest.raises(ValueError, match="mu_carry_max"):
        MPCConfig(mu_carry_max=-1.0)
    with pytest.raises(ValueError, match="mu_carry_max"):
        MPCConfig(mu_carry_max=math.inf)


def test_off_path_start_commands_safe_stop() -> None:
    ref = straight()
    mpc = make_mpc(ref)
    far = CONFIG.max_cross_track + 1.0
    u_prev = np.array([0.0, 0.0])
    for k in range(5):
        u, rec = mpc.step(Observation(k * DT, np.array([5.0, far, 0.0]), np.array([2.0, 0.0])))
        assert rec.safe_stop and rec.status == "safe_stop"
        assert np.all(np.abs(u - u_prev) <= np.array(SPEC.stop_rates) * DT + 1e-12)
        u_prev = u


def test_nonfinite_observation_never_gives_nonfinite_command() -> None:
    ref = straight()
    mpc = make_mpc(ref)
    mpc.step(Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([3.0, 0.0])))
    for k in range(CONFIG.max_failures + 2):
        u, rec = mpc.step(
            Observation(0.05 * k, np.array([np.nan, 0.0, 0.0]), np.array([3.0, np.inf]))
        )
        assert (
            np.all(np.isfinite(u))
            and np.all(u >= SPEC.lower_array)
            and np.all(u <= SPEC.upper_array)
        )
        assert rec.fallback or rec.safe_stop


def test_problem_window_must_match_config() -> None:
    ref = straight()
    problem = warthog_problem(lag_model, DT, 10)
    with pytest.raises(ValueError, match="horizon_points"):
        MPC(problem, jnp.asarray(1.0), ref, SPEC, CONFIG)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="horizon"):
        MPCConfig(horizon=0)
    with pytest.raises(ValueError, match="bounds"):
        MPCConfig(bounds="soft")
    with pytest.raises(ValueError, match="max_cross_track"):
        MPCConfig(max_cross_track=-1.0)


def test_start_hint_keeps_a_run_that_returns_to_its_start_off_its_end() -> None:
    """A recorded two-lap run passes its start twice and ends there: start near s0 = 0."""
    th = np.linspace(0, 4 * np.pi, 400)
    ref = Reference.from_xy(15 * np.sin(th), 15 * (1 - np.cos(th)), np.full(th.size, 3.0))
    mpc = make_mpc(ref)
    obs = Observation(0.0, np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0]))
    mpc.reset(s0=0.0)
    _, rec = mpc.step(obs)
    assert rec.s < 1.0, rec.s
    with pytest.raises(ValueError, match="s0"):
        mpc.reset(s0=float("nan"))


def test_waits_for_the_first_fix_then_tracks() -> None:
    """Observations without a pose before the first fix hold the vehicle at its safe command;
    they are not failures (no safe stop latched), and the first fix starts the tracking."""
    mpc = make_mpc(straight())
    no_fix = np.array([np.nan, np.nan, np.nan])
    for k in range(3 * CONFIG.max_failures):
        u, rec = mpc.step(Observation(k * DT, no_fix, np.array([0.0, 0.0])))
        assert rec.status == "waiting_for_fix" and not rec.safe_stop and not rec.fallback
        np.testing.assert_allclose(u, SPEC.safe_command)
    assert mpc.failures == 0
    k = 3 * CONFIG.max_failures
    u, rec = mpc.step(Observation(k * DT, np.array([5.0, 0.0, 0.0]), np.array([0.0, 0.0])))
    assert rec.status in ("converged", "max_iterations") and not rec.safe_stop
    assert u[0] > 0.0  # it drives off


def test_no_fix_within_the_startup_timeout_is_its_own_status() -> None:
    config = MPCConfig(horizon=30, iterations=3, window_points=64, startup_timeout=0.5)
    mpc = make_mpc(straight(), config=config)
    no_fix = np.array([np.nan, np.nan, np.nan])
    statuses = [
        mpc.step(Observation(k * DT, no_fix, np.array([0.0, 0.0])))[1].status for k in range(15)
    ]
    assert statuses[:11] == ["waiting_for_fix"] * 11  # t = 0 .. 0.5 s
    assert statuses[11:] == ["no_fix_timeout"] * 4
    u, rec = mpc.step(Observation(1.0, np.array([5.0, 0.0, 0.0]), np.array([0.0, 0.0])))
    assert rec.status == "no_fix_timeout" and rec.safe_stop, "latched until reset"
    assert mpc.failures == 0
    np.testing.assert_allclose(u, SPEC.safe_command)
    with pytest.raises(ValueError, match="startup_timeout"):
        MPCConfig(startup_timeout=0.0)


def test_gnss_latency_of_many_periods_still_completes() -> None:
    """A GNSS latency of 8 periods leaves the first 8 observations without a pose: the MPC
    waits, then drives the path to its end."""
    import dataclasses

    ref = straight(length=20.0)
    sim = exact_sim()
    sim = dataclasses.replace(sim, gps=dataclasses.replace(sim.gps, latency_steps=8))
    res = run(ToyPlant(), make_mpc(ref), ref, ("v", "w"), config=sim)
    assert res.completed, (res.reason, res.log["status"].value_counts().to_dict())
    assert (res.log["status"].iloc[:8] == "waiting_for_fix").all()
    assert not res.log["safe_stop"].any() and res.out_of_bounds == 0


def _coverage_near_zero():
    """Training coverage of speeds |v| <~ 2 m/s, |w| <~ 1 rad/s (and the same commands)."""
    from nnilqr.coverage import fit_coverage

    rng = np.random.default_rng(0)
    z = rng.uniform([0.0, -1.0, 0.0, -1.0], [2.0, 1.0, 2.0, 1.0], size=(2000, 4))
    return fit_coverage(z[:, :2], z[:, 2:], names=("v", "w", "v_cmd", "w_cmd"), method="gmm")


def test_ood_score_per_step_and_the_stop_and_slow_policies() -> None:
    ref = straight(speed=1.0)
    problem = warthog_problem(lag_model, DT, CONFIG.window_points)
    cov = _coverage_near_zero()
    inside = Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([1.0, 0.0]))
    outside = Observation(0.05, np.array([5.0, 0.0, 0.0]), np.array([4.0, 0.0]))
    mpc = MPC(problem, jnp.asarray(1.0), ref, SPEC, CONFIG, coverage=cov)
    _, rec = mpc.step(inside)
    assert rec.ood < 1.0
    with pytest.warns(RuntimeWarning, match="outside the model's training coverage"):
        _, rec = mpc.step(outside)
    assert rec.ood > 1.0 and not rec.safe_stop  # "warn": recorded, keeps driving
    assert math.isnan(make_mpc(ref).step(inside)[1].ood)  # no coverage: no score

    stop = MPC(
        problem, jnp.asarray(1.0), ref, SPEC, dataclasses.replace(CONFIG, ood_policy="stop"),
        coverage=cov,
    )  # fmt: skip
    stop.step(inside)
    with pytest.warns(RuntimeWarning):
        _, rec = stop.step(outside)
    assert rec.safe_stop and rec.status == "ood_stop"

    # "slow": the same out-of-distribution step plans toward a lower speed than "warn"
    ref3 = straight(speed=3.0)
    fast = Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([4.0, 0.0]))
    plans = {}
    for policy in ("warn", "slow"):
        cfg = dataclasses.replace(CONFIG, ood_policy=policy, ood_slow_factor=0.3)
        m = MPC(problem, jnp.asarray(1.0), ref3, SPEC, cfg, coverage=cov)
        with pytest.warns(RuntimeWarning):
            plans[policy] = m.step(fast)[0]
    assert plans["slow"][0] < plans["warn"][0] - 0.2
    with pytest.raises(ValueError, match="ood_policy"):
        MPCConfig(ood_policy="panic")
    with pytest.raises(ValueError, match="ood_slow_factor"):
        MPCConfig(ood_slow_factor=0.0)


def test_a_pose_in_another_frame_is_an_invalid_observation_not_an_exception() -> None:
    """A pose 1e9 m away (degrees taken for metres, another UTM zone) makes the projection
    raise; the step answers with a fallback, a finite in-bounds command."""
    mpc = make_mpc(straight())
    mpc.step(Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([3.0, 0.0])))
    u, rec = mpc.step(Observation(0.05, np.array([1e9, 1e9, 0.0]), np.array([3.0, 0.0])))
    assert rec.status == "invalid_observation" and rec.fallback
    assert (
        np.all(np.isfinite(u)) and np.all(u >= SPEC.lower_array) and np.all(u <= SPEC.upper_array)
    )


def test_a_coverage_of_another_model_is_refused_at_construction() -> None:
    from nnilqr.coverage import fit_coverage

    rng = np.random.default_rng(1)
    z = rng.uniform(-1.0, 1.0, size=(500, 3))
    cov = fit_coverage(z[:, :2], z[:, 2:], names=("v", "w", "a"), method="gmm")  # 3, not 4
    problem = warthog_problem(lag_model, DT, CONFIG.window_points)
    with pytest.raises(ValueError, match="coverage has 3 channels"):
        MPC(problem, jnp.asarray(1.0), straight(), SPEC, CONFIG, coverage=cov)


# ------------------------------------------------------------------ ensemble spread and risk
def lag_member(bias: tuple[float, float] = (0.0, 0.0), hidden: int = 8) -> MLPModel:
    """An MLP equal to ``lag_model`` (its linear skip is the lag; identity whitening, zero last
    layer) with its output offset moved by ``bias`` m/s and rad/s (a member that disagrees)."""
    from nnilqr.dynamics import Normalizer

    rng = np.random.default_rng(0)
    weights = (
        (jnp.asarray(rng.normal(0, 0.5, (4, hidden))), jnp.zeros(hidden)),
        (jnp.zeros((hidden, 2)), jnp.asarray(bias, dtype=jnp.float64)),
    )
    linear = np.vstack([-LAG * np.eye(2), LAG * np.eye(2)])  # x + LAG (u - x)
    norm = Normalizer(
        jnp.zeros(4), jnp.ones(4), jnp.zeros(2), jnp.ones(2), jnp.ones(2), jnp.asarray(linear)
    )
    return MLPModel(weights, norm, SPEC.state_names, SPEC.control_names, DT)


def test_lag_member_is_the_lag_model() -> None:
    x, u = np.array([1.0, 0.2]), np.array([2.0, -0.1])
    np.testing.assert_allclose(lag_member().predict(x, u), lag_model(x, u, 1.0), rtol=1e-12)


def test_the_ensemble_spread_is_logged_per_solved_step_and_k1_changes_nothing() -> None:
    """Two members that disagree: a finite, positive ``spread`` on every solved step of a short
    closed loop (NaN on the others); one member, or none: NaN, and the same commands."""
    ref = straight(length=10.0)
    problem = warthog_problem(lag_model, DT, CONFIG.window_points)  # one compile for the runs
    logs = {}
    for name, ens in (
        ("none", None),
        ("k1", [lag_member()]),
        ("k2", [lag_member(), lag_member((0.2, 0.0))]),
    ):
        mpc = MPC(problem, jnp.asarray(1.0), ref, SPEC, CONFIG, ensemble=ens)
        res = run(ToyPlant(), mpc, ref, ("v", "w"), config=exact_sim())
        assert res.completed, res.reason
        logs[name] = res.log
    assert logs["none"]["spread"].isna().all() and logs["k1"]["spread"].isna().all()
    solved = logs["k2"]["status"].isin(["converged", "max_iterations"])
    assert solved.sum() > 10
    spread = logs["k2"]["spread"]
    assert np.all(np.isfinite(spread[solved])) and np.all(spread[solved] > 0)
    assert spread[~solved].isna().all()
    # two members 0.2 m/s apart in v, equal in w: sd (0.1, 0), whitened RMS 0.1 / sqrt(2)
    np.testing.assert_allclose(spread[solved], 0.1 / math.sqrt(2), rtol=1e-9)
    cols = ["u_v_cmd", "u_w_cmd"]
    for name in ("k1", "k2"):  # risk_weight 0: the spread is recorded, never acted on
        np.testing.assert_array_equal(logs[name][cols].to_numpy(), logs["none"][cols].to_numpy())


def test_risk_weight_plans_slower_where_the_members_disagree() -> None:
    ref = straight(speed=3.0)
    problem = warthog_problem(lag_model, DT, CONFIG.window_points)
    obs = Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([2.0, 0.0]))

    def first(risk: float, ens: list | None) -> float:
        cfg = dataclasses.replace(CONFIG, risk_weight=risk)
        u, rec = MPC(problem, jnp.asarray(1.0), ref, SPEC, cfg, ensemble=ens).step(obs)
        assert rec.status in ("converged", "max_iterations")
        return float(u[0])

    small = [lag_member(), lag_member((0.2, 0.0))]  # spread 0.07
    large = [lag_member(), lag_member((2.0, 0.0))]  # spread 0.7
    plain = first(0.0, None)
    assert first(0.0, large) == plain  # off by default: nothing changes
    assert first(5.0, [lag_member()]) == plain  # one member: no spread to act on
    assert first(5.0, small) < plain
    assert first(5.0, large) < first(5.0, small) - 0.1  # more spread, lower planned speed
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="risk_weight"):
            MPCConfig(risk_weight=bad)


def test_an_ensemble_of_another_model_is_refused_at_construction() -> None:
    m = lag_member()
    three = MLPModel(
        ((jnp.zeros((5, 4)), jnp.zeros(4)), (jnp.zeros((4, 2)), jnp.zeros(2))),
        dataclasses.replace(
            m.normalizer, in_mean=jnp.zeros(5), in_std=jnp.ones(5), linear=jnp.zeros((5, 2))
        ),
        SPEC.state_names, ("v_cmd", "w_cmd", "x"), DT,
    )  # fmt: skip
    problem = warthog_problem(lag_model, DT, CONFIG.window_points)
    with pytest.raises(ValueError, match="ensemble maps 2 states x 3 commands"):
        MPC(problem, jnp.asarray(1.0), straight(), SPEC, CONFIG, ensemble=[three, three])


# ------------------------------------------------------------------ safe stop: resume, stale pose
RESUME = dataclasses.replace(CONFIG, resume=True, resume_after=1.0)


def _drive(mpc: MPC, offsets: list[float], v_obs: float | None = None) -> list[tuple]:
    """A closed loop of ``len(offsets)`` steps of the toy plant along ``straight()``; at step
    k the observed pose is the true one moved ``offsets[k]`` m to the left (NaN: a non-finite
    observation; None: the previous pose again, a frozen estimator), plus 0.1 mm of jitter
    (a live estimator's output changes every period, at standstill too). Returns ``(u,
    record, ramping)`` per step."""
    plant = ToyPlant()
    s = plant.reset(state={"x": 2.0})
    out, pose = [], None
    for k, off in enumerate(offsets):
        if off is None and pose is not None:
            pose = pose.copy()
        else:
            jitter = 1e-4 * math.sin(k)
            pose = np.array([s[0], s[1] + (0.0 if off is None else off) + jitter, s[2]])
        v = s[3] if v_obs is None else v_obs
        u, rec = mpc.step(Observation(k * DT, pose, np.array([v, s[4]])))
        out.append((u, rec, mpc.guard.ramping))
        s = plant.step(u)
    return out


def _in_bounds(u: np.ndarray) -> bool:
    return bool(
        np.all(np.isfinite(u)) and np.all(u >= SPEC.lower_array) and np.all(u <= SPEC.upper_array)
    )


def _rate_ok(u: np.ndarray, u_prev: np.ndarray) -> bool:
    return bool(np.all(np.abs(u - u_prev) <= np.asarray(SPEC.stop_rates) * DT + 1e-9))


def test_safe_stop_is_latched_by_default_and_resumes_when_enabled() -> None:
    """Off the path for 0.5 s, then back on it: latched by default; with resume the stop is
    released once the path has been within the margin for resume_after, the restart re-plans
    cold and ramps the commands at the stop rates, and the vehicle drives on."""
    far = CONFIG.max_cross_track + 1.0
    offsets = [0.0] * 40 + [far] * 10 + [0.0] * 120
    latched = _drive(make_mpc(straight()), offsets)
    assert all(rec.safe_stop for _, rec, _ in latched[40:]), "latched until reset"
    mpc = make_mpc(straight(), config=RESUME)
    steps = _drive(mpc, offsets)
    stopped = [k for k, (_, rec, _) in enumerate(steps) if rec.safe_stop]
    assert stopped[0] == 40
    # back on the path at step 50: clear for resume_after / DT periods, then it resumes
    first_free = next(k for k in range(41, len(steps)) if not steps[k][1].safe_stop)
    assert first_free == 50 + round(RESUME.resume_after / DT) - 1
    assert not any(rec.safe_stop for _, rec, _ in steps[first_free:])
    assert mpc.guard.resumes == 1 and steps[first_free][1].iterations > RESUME.iterations  # cold
    for k in range(1, len(steps)):
        u, rec, ramping = steps[k]
        assert _in_bounds(u)
        if rec.safe_stop or ramping or steps[k - 1][2]:  # stopping, or ramping up after it
            assert _rate_ok(u, steps[k - 1][0]), k
    assert any(r for _, _, r in steps[first_free:]), "the restart ramps"
    assert steps[-1][0][0] > 1.0, "it drives on"


def test_never_resumes_while_the_cause_persists() -> None:
    """Within the cross-track limit but outside the resume margin, non-finite observations
    every few steps, a pose that stays frozen: none of these lets the stop go."""
    far = CONFIG.max_cross_track + 1.0
    near = 0.8 * CONFIG.max_cross_track  # within the limit, beyond 0.5 of it
    for tail in ([near] * 60, ([0.0] * 6 + [math.nan]) * 9):
        steps = _drive(make_mpc(straight(), config=RESUME), [0.0] * 30 + [far] * 5 + tail)
        assert all(rec.safe_stop for _, rec, _ in steps[30:]), tail[:8]
        assert all(_in_bounds(u) for u, _, _ in steps)
    # a frozen pose: at standstill nothing says it is stale, but it never resumes either
    mpc = make_mpc(straight(), config=RESUME)
    steps = _drive(mpc, [0.0] * 30 + [far] * 5 + [0.0] + [None] * 60)  # frozen on the path
    assert all(rec.safe_stop for _, rec, _ in steps[30:])
    assert abs(steps[-1][0][0]) < 1e-9, "stopped"


def test_stale_pose_stops_within_its_time_and_resumes_once_the_pose_moves() -> None:
    """A pose unchanged while odometry says the vehicle moves: a safe stop "stale_pose" after
    stale_pose_after (not before); a pose unchanged at standstill is no stop."""
    n_free = 40
    n_after = round(CONFIG.stale_pose_after / DT)  # periods the freeze is tolerated
    steps = _drive(make_mpc(straight(), config=RESUME), [0.0] * n_free + [None] * 40 + [0.0] * 60)
    status = [rec.status for _, rec, _ in steps]
    assert not any(rec.safe_stop for _, rec, _ in steps[: n_free + n_after])
    assert status[n_free + n_after] == "stale_pose"
    assert all(s == "stale_pose" for s in status[n_free + n_after : n_free + 40])
    assert not steps[-1][1].safe_stop, "resumed once the pose was fresh for resume_after"
    assert all(_in_bounds(u) for u, _, _ in steps)
    # at standstill an unchanged pose is normal
    mpc = make_mpc(straight())
    pose = np.array([5.0, 0.0, 0.0])
    for k in range(3 * n_after):
        _, rec = mpc.step(Observation(k * DT, pose, np.array([0.0, 0.0])))
    assert not rec.safe_stop
    with pytest.raises(ValueError, match="stale_pose_after"):
        MPCConfig(stale_pose_after=0.0)
    with pytest.raises(ValueError, match="resume_margin"):
        MPCConfig(resume_margin=1.5)
    with pytest.raises(ValueError, match="resume"):
        MPCConfig(resume="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="must exceed stale_pose_after"):
        MPCConfig(resume_after=0.5, stale_pose_after=0.5)


def test_launch_floor_raises_only_the_rising_part_of_the_window() -> None:
    from nnilqr.mpc import launch_floor

    rising = np.zeros((6, 6))
    rising[:, 5] = [0.05, 0.3, 0.8, 2.0, 1.5, 0.2]
    point = rising[0].copy()
    launch_floor(point, rising, 1.0)
    np.testing.assert_allclose(rising[:, 5], [1.0, 1.0, 1.0, 2.0, 1.5, 0.2])
    assert point[5] == 1.0
    slow = rising.copy()
    slow[:, 5] = [0.05, 0.2, 0.4, 0.6, 0.5, 0.1]  # the path's fastest is below the floor
    launch_floor(slow[0].copy(), slow, 1.0)
    np.testing.assert_allclose(slow[:, 5], [0.6, 0.6, 0.6, 0.6, 0.5, 0.1])
    falling = rising.copy()
    falling[:, 5] = [0.9, 0.7, 0.5, 0.3, 0.1, 0.0]  # a stop ahead is never raised
    before = falling.copy()
    launch_floor(falling[0].copy(), falling, 1.0)
    np.testing.assert_array_equal(falling, before)


def test_a_car_with_a_pedal_dead_band_leaves_rest_on_a_reference_from_rest() -> None:
    """A reference from rest has ~0 m/s at its start; with exact sensing nothing moves the GEM's
    projection ahead, and its nominal model's pedal dead band hides small pedal commands: the
    launch floor must get it moving and through the path."""
    from nnilqr import experiments, tracks
    from nnilqr.sensors import GpsConfig

    s = np.linspace(0.0, 25.0, 126)
    v = tracks.speed_profile(s, np.zeros_like(s), 4.0, 2.0, 1.0, 1.5, v_start=0.0)
    ref = Reference.from_xy(s, np.zeros_like(s), v)
    assert float(ref.sample(0.0).speed) < 0.3
    gps = GpsConfig(
        offset_sigma=0.0, white_sigma=0.0, heading_sigma=0.0, speed_sigma=0.0, fix_rate=None
    )
    sim_config = SimConfig(gps=gps, odometry_sigma={}, estimator=False)
    ctrl = experiments.make_controller(
        "ilqr-nominal", "gem", ref, config=MPCConfig(launch_speed=1.0)
    )
    res, _ = experiments.run_track("gem", ctrl, ref, seed=0, sim_config=sim_config)
    assert res.completed, res.reason
    moving = res.log.t[res.log.v_true > 0.3]
    assert len(moving) and float(moving.iloc[0]) < 2.0
    assert res.out_of_bounds == 0


def test_the_yaw_gain_is_fitted_from_the_observations_and_planned_with() -> None:
    """``MPCConfig.yaw_gain``: a GEM that turns at 0.8 times its kinematic yaw rate (observed
    along a circle it follows exactly); the MPC's records carry the fitted gain, which reaches
    0.8, and its commands stay in bounds; off, the records carry NaN; on a vehicle whose yaw
    rate is learned, the option is refused."""
    from nnilqr import experiments, vehicles

    gem = vehicles.get("gem")
    L = gem.geometry["wheelbase"]
    v, steer, ratio = 5.0, 0.12, 0.8
    w = ratio * v * math.tan(steer) / L
    radius = v / w
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ref = Reference.from_xy(
        radius * np.sin(th), radius * (1 - np.cos(th)), np.full(th.size, v), closed=True
    )
    dt = gem.spec.dt

    def records(config: MPCConfig) -> list:
        ctrl = experiments.make_controller("ilqr-nominal", "gem", ref, config=config)
        out = []
        for k in range(round(4.0 / dt)):
            t = k * dt
            pose = np.array([radius * math.sin(w * t), radius * (1 - math.cos(w * t)), w * t])
            obs = Observation(t, pose, np.array([v, 0.0]), steer=steer)
            u, rec = ctrl.step(obs)
            assert np.all(np.isfinite(u)) and _in_bounds_of(u, gem.spec)
            out.append(rec)
        return out

    on = records(MPCConfig(yaw_gain=True))
    gains = np.array([r.yaw_gain for r in on if r.iterations > 0])
    assert gains.size > 60 and np.all((gains >= 0.7) & (gains <= 1.3))
    assert gains[-1] == pytest.approx(ratio, abs=0.02)
    assert not any(r.safe_stop for r in on)
    off = records(MPCConfig())
    assert all(math.isnan(r.yaw_gain) for r in off)
    with pytest.raises(ValueError, match="yaw_gain"):
        make_mpc(circle(), config=dataclasses.replace(CONFIG, yaw_gain=True))
    with pytest.raises(ValueError, match="yaw_gain_memory"):
        MPCConfig(yaw_gain=True, yaw_gain_memory=0.0)


def _in_bounds_of(u: np.ndarray, spec: VehicleSpec) -> bool:
    return bool(np.all(u >= spec.lower_array - 1e-12) and np.all(u <= spec.upper_array + 1e-12))
