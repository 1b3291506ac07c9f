"""Classical baselines (pure pursuit, Stanley, LQR) on the real GEM and Warthog plants.

Closed-loop runs use exact sensors (as tests/test_mpc.py's ``exact_sim``) so that they test the
control laws, not the estimator: a circle through ``sim.run`` and a 40 m straight started 1 m
off the path (driven step by step from the plant's true state). Then signs, bounds, pedals,
NaN observations, safe stops, the LQR gain against a Riccati-iteration oracle, and
configuration errors.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nnilqr import baselines as B
from nnilqr.mpc import Observation
from nnilqr.reference import Reference
from nnilqr.sensors import GpsConfig
from nnilqr.sim import SimConfig, run
from nnilqr.vehicles import gem, warthog

COMBOS = [
    ("pure-pursuit", "gem"),
    ("stanley", "gem"),
    ("lqr", "gem"),
    ("pure-pursuit", "warthog"),
    ("lqr", "warthog"),
]
SPECS = {"gem": gem.SPEC, "warthog": warthog.SPEC}
MODEL_STATES = {"gem": ("v", "steer_rate"), "warthog": ("v", "w")}
SPEED = {"gem": 5.0, "warthog": 2.5}


def circle(radius: float, speed: float) -> Reference:
    th = np.linspace(0, 2 * np.pi, 160, endpoint=False)
    return Reference.from_xy(
        radius * np.sin(th), radius * (1 - np.cos(th)), np.full(th.size, speed), closed=True
    )


def straight(length: float, speed: float) -> Reference:
    x = np.linspace(0.0, length, 41)
    return Reference.from_xy(x, np.zeros_like(x), np.full(x.size, speed))


STRAIGHT = {v: straight(40.0, SPEED[v]) for v in ("gem", "warthog")}
CIRCLE = {"gem": circle(15.0, SPEED["gem"]), "warthog": circle(10.0, SPEED["warthog"])}


def exact_sim() -> SimConfig:
    gps = GpsConfig(
        offset_sigma=0.0, white_sigma=0.0, heading_sigma=0.0, speed_sigma=0.0, fix_rate=None
    )
    return SimConfig(gps=gps, odometry_sigma={}, estimator=False)


def plant_for(vehicle: str) -> gem.GemPlant | warthog.WarthogPlant:
    return gem.GemPlant() if vehicle == "gem" else warthog.WarthogPlant()


def observe(vehicle: str, names: tuple[str, ...], s: np.ndarray, t: float) -> Observation:
    i = {n: k for k, n in enumerate(names)}
    pose = np.array([s[i["x"]], s[i["y"]], s[i["heading"]]])
    xm = np.array([s[i[n]] for n in MODEL_STATES[vehicle]])
    return Observation(t, pose, xm, float(s[i["steer"]]) if vehicle == "gem" else None)


def in_bounds(u: np.ndarray, spec: object) -> bool:
    return bool(
        np.all(np.isfinite(u)) and np.all(u >= spec.lower_array) and np.all(u <= spec.upper_array)
    )


# ---------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize(("name", "vehicle"), COMBOS)
def test_tracks_a_circle_on_the_real_plant(name: str, vehicle: str) -> None:
    ref = CIRCLE[vehicle]
    ctrl = B.make_baseline(name, vehicle, ref)
    result = run(plant_for(vehicle), ctrl, ref, MODEL_STATES[vehicle], config=exact_sim())
    assert result.completed, result.reason
    assert result.out_of_bounds == 0
    log = result.log
    assert set(log["status"]) == {name}
    assert result.metrics.safe_stop_steps == 0
    late = log[log["t"] > 6.0]
    assert np.abs(late["cte_true"]).max() < 0.6
    assert np.abs(late["v_true"] - late["v_ref"]).mean() < 0.4
    if vehicle == "gem":
        pedals = log[["u_throttle", "u_brake"]].to_numpy()
        assert not np.any((pedals[:, 0] > 0) & (pedals[:, 1] > 0)), "pedal and brake at once"
    else:  # a counter-clockwise circle turns left: positive yaw-rate commands
        assert late["u_w_cmd"].median() > 0.0


@pytest.mark.parametrize(("name", "vehicle"), COMBOS)
def test_converges_to_a_straight_line_from_one_metre_left(name: str, vehicle: str) -> None:
    ref = STRAIGHT[vehicle]
    spec = SPECS[vehicle]
    plant = plant_for(vehicle)
    ctrl = B.make_baseline(name, vehicle, ref)
    s = plant.reset(seed=0, state={"x": 0.0, "y": 1.0, "heading": 0.0, "v": SPEED[vehicle]})
    names = plant.state_names
    iy, ix = names.index("y"), names.index("x")
    ys, first_u = [], None
    for k in range(int(30.0 / spec.dt)):
        u, rec = ctrl.step(observe(vehicle, names, s, k * spec.dt))
        assert in_bounds(u, spec) and not rec.safe_stop
        if vehicle == "gem":
            assert u[0] == 0.0 or u[1] == 0.0
        first_u = u if first_u is None else first_u
        s = plant.step(u)
        ys.append(float(s[iy]))
        if s[ix] > 36.0:
            break
    assert s[ix] > 36.0, "did not reach the end of the straight"
    ys = np.asarray(ys)
    assert first_u[-1] < 0.0, "left of the path: the first command must turn right"
    assert abs(ys[-1]) < 0.15
    assert ys.min() > -0.5, "overshoot past the line"
    assert np.abs(ys[-len(ys) // 4 :]).max() < 0.3


# ---------------------------------------------------------------------------- signs
@pytest.mark.parametrize(("name", "vehicle"), COMBOS)
@pytest.mark.parametrize("offset", [1.0, -1.0])
def test_steering_sign(name: str, vehicle: str, offset: float) -> None:
    ctrl = B.make_baseline(name, vehicle, STRAIGHT[vehicle])
    obs = Observation(
        0.0,
        np.array([10.0, offset, 0.0]),
        np.array([3.0, 0.0]),
        0.0 if vehicle == "gem" else None,
    )
    u, rec = ctrl.step(obs)
    assert np.sign(u[-1]) == -np.sign(offset), f"offset {offset} m gave {u}"
    assert rec.cross_track == pytest.approx(offset, abs=1e-6)
    assert rec.status == name and rec.iterations == 0 and math.isnan(rec.cost)
    assert rec.solve_ms >= 0.0 and not rec.fallback and not rec.safe_stop


def test_gem_speed_loop_uses_one_pedal_with_hysteresis() -> None:
    ctrl = B.make_baseline("pure-pursuit", "gem", STRAIGHT["gem"])
    pose = np.array([10.0, 0.0, 0.0])
    u, _ = ctrl.step(Observation(0.0, pose, np.array([2.0, 0.0]), 0.0))
    assert u[0] > B.GemSpeedLoop().throttle_zero and u[1] == 0.0  # slow: throttle
    u, _ = ctrl.step(Observation(0.03, pose, np.array([9.0, 0.0]), 0.0))
    assert u[0] == 0.0 and u[1] > B.GemSpeedLoop().brake_zero  # fast: brake
    # hysteresis (P only, so the demand is kp (v_ref - v)): a small positive demand keeps the
    # brake mode at the brake's dead band (coasting); past the deadband it switches to throttle
    loop = B.GemSpeedLoop(ki=0.0, kd=0.0)
    ctrl2 = B.make_baseline(
        "pure-pursuit", "gem", STRAIGHT["gem"], params=B.GemPurePursuitParams(speed=loop)
    )
    ctrl2.step(Observation(0.0, pose, np.array([9.0, 0.0]), 0.0))
    for frac, mode in [(0.5, "brake"), (2.0, "throttle"), (-0.5, "throttle"), (-2.0, "brake")]:
        v = SPEED["gem"] - frac * loop.deadband / loop.kp
        u, _ = ctrl2.step(Observation(0.06, pose, np.array([v, 0.0]), 0.0))
        a = frac * loop.deadband
        if mode == "brake":
            assert u[0] == 0.0
            assert u[1] == pytest.approx(loop.brake_zero + max(-a, 0.0) / loop.brake_accel)
        else:
            assert u[1] == 0.0
            assert u[0] == pytest.approx(loop.throttle_zero + max(a, 0.0) / loop.throttle_accel)


def test_warthog_pure_pursuit_turn_rate_is_speed_times_curvature() -> None:
    ref = straight(40.0, 3.0)
    params = B.WarthogPurePursuitParams(
        loops=B.WarthogLoops(kp_v=0.0, ki_v=0.0, w_ff_gain=1.0, kp_w=0.0, ki_w=0.0)
    )
    ctrl = B.make_baseline("pure-pursuit", "warthog", ref, params=params)
    v, y0 = 2.0, 0.5
    u, _ = ctrl.step(Observation(0.0, np.array([10.0, y0, 0.0]), np.array([v, 0.0])))
    ld = ctrl.lookahead(v)
    # the goal lies ld of arc ahead on the line: alpha = atan2(-y0, ld), l_d = hypot(ld, y0)
    kappa = 2.0 * math.sin(math.atan2(-y0, ld)) / math.hypot(ld, y0)
    assert u[1] == pytest.approx(v * kappa, rel=1e-3)
    assert u[0] == pytest.approx(3.0)


# ---------------------------------------------------------------------------- LQR
def riccati_iteration(A, B_, Q, R, n: int = 20000) -> np.ndarray:
    P = Q.copy()
    for _ in range(n):
        K = np.linalg.solve(R + B_.T @ P @ B_, B_.T @ P @ A)
        P = Q + A.T @ P @ (A - B_ @ K)
    return np.linalg.solve(R + B_.T @ P @ B_, B_.T @ P @ A)


@pytest.mark.parametrize(("v", "kappa"), [(1.0, 0.0), (8.0, 0.05), (4.0, -0.1)])
def test_gem_lqr_gain_matches_riccati_iteration_and_stabilises(v: float, kappa: float) -> None:
    p = B.GemLQRParams()
    A, B_ = B.gem_error_model(v, kappa, p.geometry.wheelbase, gem.SPEC.dt)
    Q = np.diag([p.q_e, p.q_de, p.q_theta, p.q_dtheta, p.q_v])
    R = np.diag([p.r_steer, p.r_accel])
    K = B.lqr_gain(A, B_, Q, R)
    np.testing.assert_allclose(K, riccati_iteration(A, B_, Q, R), rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(A - B_ @ K))) < 1.0


def test_warthog_lqr_gain_matches_riccati_iteration() -> None:
    A, B_ = B.warthog_error_model(3.0, 0.3, warthog.SPEC.dt)
    Q, R = np.diag([4.0, 1.0, 1.0]), np.eye(2)
    K = B.lqr_gain(A, B_, Q, R)
    np.testing.assert_allclose(K, riccati_iteration(A, B_, Q, R), rtol=1e-6, atol=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(A - B_ @ K))) < 1.0


def test_lqr_is_relinearised_with_speed() -> None:
    ctrl = B.GemLQR(STRAIGHT["gem"])
    assert not np.allclose(ctrl.gain(2.0, 0.0), ctrl.gain(8.0, 0.0))
    np.testing.assert_array_equal(ctrl.gain(0.0, 0.0), ctrl.gain(ctrl.params.v_min, 0.0))


# ---------------------------------------------------------------------------- bad input
finite_or_not = st.one_of(
    st.floats(-50.0, 50.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300]),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    combo=st.sampled_from(COMBOS),
    pose=st.lists(finite_or_not, min_size=3, max_size=3),
    xm=st.lists(finite_or_not, min_size=2, max_size=2),
    steer=st.one_of(st.none(), finite_or_not),
)
def test_any_observation_gives_a_finite_bounded_command(combo, pose, xm, steer) -> None:
    name, vehicle = combo
    spec = SPECS[vehicle]
    ctrl = B.make_baseline(name, vehicle, STRAIGHT[vehicle])
    for k in range(3):
        u, _rec = ctrl.step(Observation(k * spec.dt, np.array(pose), np.array(xm), steer))
        assert in_bounds(u, spec), u
        if vehicle == "gem":
            assert u[0] == 0.0 or u[1] == 0.0


@pytest.mark.parametrize(("name", "vehicle"), COMBOS)
def test_nan_observations_ease_to_a_latched_safe_stop(name: str, vehicle: str) -> None:
    spec = SPECS[vehicle]
    safety = B.SafetyConfig(max_invalid=3)
    ctrl = B.make_baseline(name, vehicle, STRAIGHT[vehicle], safety=safety)
    good = Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([3.0, 0.0]), 0.0)
    if vehicle == "warthog":
        good = Observation(0.0, good.pose, good.model_state, None)
    u_prev, _ = ctrl.step(good)
    bad = Observation(0.1, np.array([np.nan, 0.0, 0.0]), np.array([3.0, np.inf]), good.steer)
    safe = np.asarray(spec.safe_command)
    rates = np.asarray(spec.stop_rates) * spec.dt if spec.stop_rates else np.full(3, np.inf)
    recs = []
    for _ in range(4):
        u, rec = ctrl.step(bad)
        assert in_bounds(u, spec) and rec.safe_stop
        # one safe-stop step: toward the safe command, within the stop rates
        assert np.all(np.abs(u - safe) <= np.abs(u_prev - safe) + 1e-12)
        assert np.all(np.abs(u - u_prev) <= rates + 1e-12)
        recs.append(rec)
        u_prev = u
    assert [r.status for r in recs] == ["invalid_observation"] * 2 + ["safe_stop"] * 2
    u, rec = ctrl.step(good)
    assert rec.safe_stop and rec.status == "safe_stop", "latched until reset"
    ctrl.reset()
    u, rec = ctrl.step(good)
    assert not rec.safe_stop and rec.status == name


def test_gem_observation_without_steer_is_invalid() -> None:
    ctrl = B.make_baseline("stanley", "gem", STRAIGHT["gem"])
    u, rec = ctrl.step(Observation(0.0, np.array([5.0, 0.0, 0.0]), np.array([3.0, 0.0]), None))
    assert rec.status == "invalid_observation" and rec.safe_stop
    assert in_bounds(u, gem.SPEC) and u[0] == 0.0 and u[1] > 0.0  # releases, starts braking


@pytest.mark.parametrize(("name", "vehicle"), COMBOS)
def test_off_path_latches_safe_stop(name: str, vehicle: str) -> None:
    safety = B.SafetyConfig(max_cross_track=2.0)
    ctrl = B.make_baseline(name, vehicle, STRAIGHT[vehicle], safety=safety)
    steer = 0.0 if vehicle == "gem" else None
    spec = SPECS[vehicle]
    u, rec = ctrl.step(Observation(0.0, np.array([5.0, 2.5, 0.0]), np.array([3.0, 0.0]), steer))
    assert rec.safe_stop and rec.status == "safe_stop" and in_bounds(u, spec)
    assert rec.cross_track == pytest.approx(2.5, abs=1e-6)
    u, rec = ctrl.step(Observation(0.1, np.array([5.3, 0.0, 0.0]), np.array([3.0, 0.0]), steer))
    assert rec.safe_stop and in_bounds(u, spec), "stays stopped back on the path"
    # heading error past the limit stops too
    ctrl.reset()
    u, rec = ctrl.step(Observation(0.0, np.array([5.0, 0.0, 2.0]), np.array([3.0, 0.0]), steer))
    assert rec.safe_stop and in_bounds(u, spec)


# ---------------------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: B.GemPurePursuitParams(min_lookahead=-1.0), "min_lookahead"),
        (lambda: B.GemPurePursuitParams(min_lookahead=5.0, max_lookahead=3.0), "max_lookahead"),
        (lambda: B.GemPurePursuitParams(k_lookahead=math.nan), "k_lookahead"),
        (lambda: B.GemStanleyParams(k_soft=0.0), "k_soft"),
        (lambda: B.GemLQRParams(r_steer=0.0), "r_steer"),
        (lambda: B.GemLQRParams(q_de=-1.0), "q_de"),
        (lambda: B.GemSpeedLoop(kp=-0.1), "kp"),
        (lambda: B.GemSpeedLoop(brake_zero=1.0), "brake_zero"),
        (lambda: B.SteerLoop(rate_max=0.0), "rate_max"),
        (lambda: B.GemGeometry(cog_to_front=4.0), "cog_to_front"),
        (lambda: B.WarthogLoops(w_ff_gain=0.0), "w_ff_gain"),
        (lambda: B.WarthogPurePursuitParams(max_lookahead=0.5), "max_lookahead"),
        (lambda: B.WarthogLQRParams(speed_tau=-1.0), "speed_tau"),
        (lambda: B.SafetyConfig(max_invalid=0), "max_invalid"),
        (lambda: B.SafetyConfig(max_cross_track=math.inf), "max_cross_track"),
        (lambda: B.SafetyConfig(max_invalid=True), "max_invalid"),
    ],
)
def test_invalid_parameters_raise_naming_the_field(make, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()


def test_factory_errors() -> None:
    ref = STRAIGHT["gem"]
    with pytest.raises(ValueError, match="Stanley"):
        B.make_baseline("stanley", "warthog", ref)
    assert not B.supports_baseline("stanley", "warthog") and B.supports_baseline("lqr", "gem")
    with pytest.raises(ValueError, match="unknown baseline"):
        B.make_baseline("mpc-ish", "gem", ref)
    with pytest.raises(ValueError, match="unknown vehicle"):
        B.make_baseline("lqr", "truck", ref)
    with pytest.raises(ValueError, match="GemLQRParams"):
        B.make_baseline("lqr", "gem", ref, params=B.GemStanleyParams())
    with pytest.raises(ValueError, match="commands"):
        B.make_baseline("lqr", "gem", ref, spec=warthog.SPEC)
    for name, vehicle in COMBOS:
        ctrl = B.make_baseline(name, vehicle, ref)
        assert ctrl.name == name and ctrl.spec is SPECS[vehicle]
        assert isinstance(B.default_params(name, vehicle), type(ctrl.params))
    assert set(B.BASELINES) == {"pure-pursuit", "stanley", "lqr"}


# ---------------------------------------------------------------------------- Riccati solver
@settings(max_examples=40, deadline=None)
@given(v=st.floats(0.5, 15.0), kappa=st.floats(-0.1, 0.1))
def test_doubling_riccati_solution_equals_scipys(v: float, kappa: float) -> None:
    """solve_dare (structure-preserving doubling) against scipy's QZ solver, on the GEM
    model (a singular A: the steering rate row is zero) and on the Warthog's."""
    import scipy.linalg

    p = B.GemLQRParams()
    Q_gem = np.diag([p.q_e, p.q_de, p.q_theta, p.q_dtheta, p.q_v])
    R_gem = np.diag([p.r_steer, p.r_accel])
    for A, B_, Q, R in (
        (*B.gem_error_model(v, kappa, p.geometry.wheelbase, gem.SPEC.dt), Q_gem, R_gem),
        (*B.warthog_error_model(v / 2.5, 0.3, warthog.SPEC.dt), np.eye(3), np.diag([1.0, 3.0])),
    ):
        P = B.solve_dare(A, B_, Q, R)
        expected = scipy.linalg.solve_discrete_are(A, B_, Q, R)
        scale = np.max(np.abs(expected))
        np.testing.assert_allclose(P, expected, rtol=1e-9, atol=1e-10 * scale)
        np.testing.assert_array_equal(P, P.T)


def test_doubling_riccati_raises_without_a_stabilising_solution() -> None:
    """An unstable mode the input cannot reach: no stabilising solution; the doubling
    diverges and the scipy fallback raises instead of returning a non-finite matrix."""
    A, B_ = np.diag([2.0, 0.5]), np.array([[0.0], [1.0]])
    with pytest.raises(np.linalg.LinAlgError):
        B.solve_dare(A, B_, np.eye(2), np.eye(1))


@pytest.mark.parametrize(("name", "vehicle"), COMBOS)
def test_waits_for_the_first_fix_then_drives(name: str, vehicle: str) -> None:
    """A baseline without a pose yet holds the safe command (not an invalid step) until the
    first fix, then drives; past ``startup_timeout`` it stops with its own status."""
    spec = SPECS[vehicle]
    steer = 0.0 if vehicle == "gem" else None
    ctrl = B.make_baseline(name, vehicle, STRAIGHT[vehicle])
    no_fix = np.full(3, np.nan)
    for k in range(12):
        u, rec = ctrl.step(Observation(k * spec.dt, no_fix, np.array([0.0, 0.0]), steer))
        assert rec.status == "waiting_for_fix" and not rec.safe_stop
        np.testing.assert_allclose(u, spec.safe_command)
    u, rec = ctrl.step(Observation(12 * spec.dt, np.array([5.0, 0.0, 0.0]), np.zeros(2), steer))
    assert rec.status == name and not rec.safe_stop
    safety = B.SafetyConfig(startup_timeout=0.2)
    ctrl = B.make_baseline(name, vehicle, STRAIGHT[vehicle], safety=safety)
    recs = [ctrl.step(Observation(k * spec.dt, no_fix, np.zeros(2), steer))[1] for k in range(20)]
    assert recs[-1].status == "no_fix_timeout" and recs[-1].safe_stop
    _, rec = ctrl.step(Observation(1.0, np.array([5.0, 0.0, 0.0]), np.zeros(2), steer))
    assert rec.status == "no_fix_timeout", "latched until reset"


def test_a_file_car_gets_its_own_geometry_never_the_gems() -> None:
    """The RC car file gives a wheelbase and the rear-axle CoG only: the car laws use them."""
    from pathlib import Path

    rc = Path(__file__).resolve().parents[1] / "vehicles" / "rc_car.toml"
    ref = STRAIGHT["gem"]
    for name in ("pure-pursuit", "stanley", "lqr"):
        ctrl = B.make_baseline(name, str(rc), ref)
        geo = ctrl.params.geometry
        assert geo.wheelbase == pytest.approx(0.26) and geo.cog_to_front <= geo.wheelbase


# ---------------------------------------------------------------------------- resume, stale pose
RESUME = B.SafetyConfig(resume=True, resume_after=0.5, stale_pose_after=0.25)
KINDS = ("ok", "far", "near", "nan", "frozen")  # what the controller is shown at a step


def _shown(kind: str, truth: Observation, last: np.ndarray | None, k: int) -> np.ndarray:
    """The pose shown for ``kind``: the truth with 0.1 mm of jitter (a live estimator), 5 m
    (beyond the 4 m limit) or 3 m (within it, beyond the 0.5 resume margin) to its left,
    NaN, or the previous pose again."""
    if kind == "frozen" and last is not None:
        return last.copy()
    off = {"far": 5.0, "near": 3.0}.get(kind, 0.0)
    pose = truth.pose + np.array([0.0, off + 1e-4 * math.sin(k), 0.0])
    return np.full(3, np.nan) if kind == "nan" else pose


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(runs=st.lists(st.tuples(st.sampled_from(KINDS), st.integers(1, 25)), min_size=1, max_size=8))
def test_warthog_resumes_only_after_the_cause_is_gone(runs: list[tuple[str, int]]) -> None:
    """Random stretches of good, off-path, near-limit, NaN and frozen observations on the
    Warthog plant: commands always finite and within bounds, within the stop rates while
    stopped and while ramping up; a resume only after resume_after of finite observations
    within the margin with a pose that changed; and after resume_after of good observations
    the vehicle is never still stopped."""
    spec, plant = warthog.SPEC, warthog.WarthogPlant()
    ctrl = B.make_baseline("pure-pursuit", "warthog", STRAIGHT["warthog"], safety=RESUME)
    s = plant.reset(seed=0, state={"x": 1.0, "y": 0.0, "heading": 0.0, "v": 0.0})
    kinds = ["ok"] * 20 + [kind for kind, n in runs for _ in range(n)] + ["ok"] * 20
    n_clear = round(RESUME.resume_after / spec.dt)
    n_fresh = round(RESUME.stale_pose_after / spec.dt)
    rates = np.asarray(spec.stop_rates) * spec.dt + 1e-9
    shown: list[np.ndarray] = []
    within: list[bool] = []  # the step's projection lay within the resume margin
    u_prev, was_stopped, was_ramping = np.asarray(spec.safe_command), False, False
    for k, kind in enumerate(kinds):
        truth = observe("warthog", plant.state_names, s, k * spec.dt)
        pose = _shown(kind, truth, shown[-1] if shown else None, k)
        shown.append(pose)
        u, rec = ctrl.step(Observation(truth.t, pose, truth.model_state, None))
        assert in_bounds(u, spec)
        if rec.safe_stop or was_ramping:
            assert np.all(np.abs(u - u_prev) <= rates), (k, kind, u, u_prev)
        # the step's projection within the resume margin (what the controller saw: a "near"
        # pose 3 m to the left of a vehicle that is itself right of the path can be within it)
        within.append(
            abs(rec.cross_track) <= RESUME.resume_margin * RESUME.max_cross_track
            and abs(rec.heading_error) <= RESUME.resume_margin * RESUME.max_heading_error
        )
        if was_stopped and not ctrl.stopping:  # a resume: the cause gone for resume_after
            recent = kinds[k - n_clear + 1 : k + 1]
            assert all(c != "nan" for c in recent), (k, recent)
            assert all(within[k - n_clear + 1 : k + 1]), (k, recent)
            last = shown[k - n_clear - n_fresh : k + 1]
            assert any(not np.array_equal(a, b) for a, b in itertools.pairwise(last)), k
        if k >= n_clear and all(
            c == "ok" and w
            for c, w in zip(kinds[k - n_clear : k + 1], within[-n_clear - 1 :], strict=True)
        ):  # good observations within the margin for resume_after: not stopped
            assert not ctrl.stopping, (k, kinds[max(k - 30, 0) : k + 1])
        u_prev, was_stopped, was_ramping = u, ctrl.stopping, ctrl.guard.ramping
        s = plant.step(u)


@pytest.mark.parametrize("vehicle", ["gem", "warthog"])
def test_stale_pose_stops_the_pure_pursuit(vehicle: str) -> None:
    """A pose that stops changing while the vehicle moves: "stale_pose" after
    stale_pose_after, latched by default."""
    spec, plant = SPECS[vehicle], plant_for(vehicle)
    ctrl = B.make_baseline("pure-pursuit", vehicle, STRAIGHT[vehicle])
    s = plant.reset(seed=0, state={"x": 1.0, "y": 0.0, "heading": 0.0, "v": SPEED[vehicle]})
    n_after = round(ctrl.safety.stale_pose_after / spec.dt)
    frozen = None
    statuses = []
    for k in range(40 + 3 * n_after):
        obs = observe(vehicle, plant.state_names, s, k * spec.dt)
        if k >= 40:
            frozen = obs.pose if frozen is None else frozen
            obs = Observation(obs.t, frozen, obs.model_state, obs.steer)
        u, rec = ctrl.step(obs)
        assert in_bounds(u, spec)
        statuses.append(rec.status)
        s = plant.step(u)
    assert "stale_pose" not in statuses[: 40 + n_after]
    assert set(statuses[40 + n_after + 1 :]) == {"stale_pose"}, statuses[40:]
    with pytest.raises(ValueError, match="must exceed"):
        B.SafetyConfig(resume_after=0.2, stale_pose_after=0.5)
    with pytest.raises(ValueError, match="resume_margin"):
        B.SafetyConfig(resume_margin=2.0)


# ---------------------------------------------------------------------------- parameter files
def test_parameter_file_updates_the_defaults_and_keeps_the_rest(tmp_path) -> None:
    path = tmp_path / "pure-pursuit.toml"
    path.write_text(
        'controller = "pure-pursuit"\nvehicle = "gem"\n\n[params]\nmin_lookahead = 5\n\n'
        "[params.speed]\nkp = 2.5\n"
    )
    p = B.load_params("pure-pursuit", "gem", path)
    d = B.default_params("pure-pursuit", "gem")
    assert p.min_lookahead == 5.0 and isinstance(p.min_lookahead, float)
    assert p.speed.kp == 2.5 and p.speed.ki == d.speed.ki
    assert p.k_lookahead == d.k_lookahead and p.geometry == d.geometry
    path.write_text("[params]\nr_w = 2.0\n")  # controller and vehicle keys are optional
    assert B.load_params("lqr", "warthog", path).r_w == 2.0
    ctrl = B.make_baseline("lqr", "warthog", STRAIGHT["warthog"],
                           params=B.load_params("lqr", "warthog", path))  # fmt: skip
    assert ctrl.params.r_w == 2.0


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[params]\nk_lookahed = 0.4\n", r"p\.toml \[params\]: unknown key 'k_lookahed'"),
        ('[params]\nk_lookahead = "0.4"\n', r"p\.toml \[params\] k_lookahead: must be a number"),
        ("[params]\nk_lookahead = true\n", r"p\.toml \[params\] k_lookahead: must be a number"),
        ("[params]\nmin_lookahead = nan\n", r"p\.toml \[params\] min_lookahead: must be finite"),
        ("[params]\nmax_lookahead = inf\n", r"p\.toml \[params\] max_lookahead: must be finite"),
        ("[params]\nmin_lookahead = -1.0\n", r"p\.toml \[params\]: .*min_lookahead must be"),
        ("[params]\nk_lookahead = -0.1\n", r"p\.toml \[params\]: .*k_lookahead must be"),
        ("[params.speed]\nkp = -1.0\n", r"p\.toml \[params\.speed\]: GemSpeedLoop\.kp must"),
        ("[params.speed]\nkq = 1.0\n", r"p\.toml \[params\.speed\]: unknown key 'kq'"),
        ("[params.geometry]\nwheelbase = 3.0\n", r"p\.toml \[params\] geometry: comes from"),
        ("[params]\nmin_lookahead = 9.0\nmax_lookahead = 8.0\n", r"p\.toml.*max_lookahead"),
        ('controller = "stanley"\n[params]\nk = 1.0\n', r"p\.toml: controller = 'stanley'"),
        ('vehicle = "warthog"\n[params]\n', r"p\.toml: vehicle = 'warthog'"),
        ("[parms]\nk = 1.0\n", r"p\.toml: unknown table\(s\) or key\(s\) \['parms'\]"),
        ("[mpc]\nhorizon = 30\n", r"p\.toml: this is an iLQR-MPC settings file"),
        ("params = 3\n", r"p\.toml \[params\]: must be a table"),
        ("[params\n", r"p\.toml: not valid TOML"),
    ],
)
def test_bad_parameter_files_name_the_file_and_key(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        B.load_params("pure-pursuit", "gem", path)


def test_parameter_file_errors_for_a_missing_file_or_controller(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.toml"):
        B.load_params("stanley", "gem", tmp_path / "nope.toml")
    (tmp_path / "s.toml").write_text("[params]\nk = 1.0\n")
    with pytest.raises(ValueError, match="no control law"):
        B.load_params("stanley", "warthog", tmp_path / "s.toml")
