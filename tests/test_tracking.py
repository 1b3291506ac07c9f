"""Tests of the error-state tracking problems (src/nnilqr/vehicles/tracking.py).

Toy learned models stand in for the MLP: first-order lags towards saturated targets, with a
closed-form steady state, so that "on the path at the reference speed" has an exact command.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nnilqr  # noqa: F401  (enables float64)
from nnilqr.vehicles import gem as gem_vehicle
from nnilqr.vehicles import warthog as warthog_vehicle
from nnilqr.vehicles.tracking import (
    PathPoint,
    TrackingWeights,
    bicycle_problem,
    rollout,
    unicycle_problem,
    wrap_angle,
)

GEM_WEIGHTS = gem_vehicle.DEFAULT_WEIGHTS
WARTHOG_WEIGHTS = warthog_vehicle.DEFAULT_WEIGHTS
GEM_SPEC, WARTHOG_SPEC = gem_vehicle.SPEC, warthog_vehicle.SPEC


def gem_problem(
    model_step,
    wheelbase,
    dt,
    horizon_points,
    formulation="frenet",
    weights=None,
    bounds=(GEM_SPEC.lower, GEM_SPEC.upper),
    max_steer=0.61,
):
    """The bicycle problem with the GEM's commands and defaults (positional, for brevity)."""
    return bicycle_problem(
        model_step,
        vehicle="gem",
        control_names=GEM_SPEC.control_names,
        bounds=bounds,
        weights=GEM_WEIGHTS if weights is None else weights,
        wheelbase=wheelbase,
        max_steer=max_steer,
        dt=dt,
        horizon_points=horizon_points,
        formulation=formulation,
    )


def warthog_problem(
    model_step,
    dt,
    horizon_points,
    formulation="frenet",
    weights=None,
    bounds=(WARTHOG_SPEC.lower, WARTHOG_SPEC.upper),
):
    """The unicycle problem with the Warthog's commands and defaults (positional)."""
    return unicycle_problem(
        model_step,
        vehicle="warthog",
        control_names=WARTHOG_SPEC.control_names,
        bounds=bounds,
        weights=WARTHOG_WEIGHTS if weights is None else weights,
        dt=dt,
        horizon_points=horizon_points,
        formulation=formulation,
    )


DT_GEM = 1.0 / 30.0
DT_WARTHOG = 1.0 / 20.0
L = 2.5  # wheelbase, m
K = 64  # reference window rows
N = 60  # horizon steps

GEM_TOY = {
    "k_throttle": jnp.asarray(3.0),
    "k_brake": jnp.asarray(6.0),
    "drag": jnp.asarray(0.2),
    "a_max": jnp.asarray(4.0),
    "tau": jnp.asarray(0.15),
    "rate_max": jnp.asarray(1.2),
}
WARTHOG_TOY = {
    "tau_v": jnp.asarray(0.3),
    "tau_w": jnp.asarray(0.2),
    "slip": jnp.asarray(0.3),
    "w_max": jnp.asarray(2.5),
}


def gem_toy(xm, u, p):
    """(v, phi_dot) <- (throttle, brake, steer_rate_cmd): saturated drive and steering lag."""
    v, pd = xm[0], xm[1]
    force = p["k_throttle"] * u[0] - p["k_brake"] * u[1] - p["drag"] * v
    acc = p["a_max"] * jnp.tanh(force / p["a_max"])
    target = p["rate_max"] * jnp.tanh(u[2] / p["rate_max"])
    return jnp.stack([v + DT_GEM * acc, pd + DT_GEM / p["tau"] * (target - pd)])


def gem_hold(v):
    """Throttle that holds speed v in the toy GEM model (brake 0, steering rate 0)."""
    return float(GEM_TOY["drag"]) * v / float(GEM_TOY["k_throttle"])


def warthog_toy(xm, u, p):
    """(v, w) <- (v_cmd, w_cmd): first-order lags, the turn slipping to 30 % and saturating."""
    v, w = xm[0], xm[1]
    w_target = p["w_max"] * jnp.tanh(p["slip"] * u[1] / p["w_max"])
    return jnp.stack(
        [v + DT_WARTHOG / p["tau_v"] * (u[0] - v), w + DT_WARTHOG / p["tau_w"] * (w_target - w)]
    )


def warthog_hold_w(w):
    """w_cmd that holds yaw rate w in the toy Warthog model."""
    w_max, slip = float(WARTHOG_TOY["w_max"]), float(WARTHOG_TOY["slip"])
    return w_max * math.atanh(w / w_max) / slip


@functools.cache
def make(vehicle, formulation, weights=None):
    """One problem per case (cached: the jitted functions below compile once per problem)."""
    if vehicle == "gem":
        return gem_problem(gem_toy, L, DT_GEM, K, formulation=formulation, weights=weights)
    return warthog_problem(warthog_toy, DT_WARTHOG, K, formulation=formulation, weights=weights)


@functools.cache
def jitted(problem):
    """Compiled values and derivatives, two compilations per problem (2 shared cores)."""
    d, c, T = problem.dynamics, problem.cost, problem.terminal_cost

    def values(x, u, params):
        return {
            "f": d(x, u, 0, params),
            "l": c(x, u, 0, params),
            "lx": jax.grad(c, 0)(x, u, 0, params),
            "T": T(x, params),
        }

    def derivatives(x, u, params):
        return {
            "fx": jax.jacfwd(d, 0)(x, u, 0, params),
            "fu": jax.jacfwd(d, 1)(x, u, 0, params),
            "lx": jax.grad(c, 0)(x, u, 0, params),
            "lu": jax.grad(c, 1)(x, u, 0, params),
            "lxx": jax.hessian(c, 0)(x, u, 0, params),
            "Tx": jax.grad(T)(x, params),
        }

    return {
        "values": jax.jit(values),
        "derivatives": jax.jit(derivatives),
        "rollout": jax.jit(functools.partial(rollout, problem)),
    }


def toy_params(vehicle):
    return GEM_TOY if vehicle == "gem" else WARTHOG_TOY


def window(kappa, speed, ds=1.0, s0=0.0):
    """[K, 6] table (s, x, y, heading, curvature, speed); kappa/speed: scalars or callables."""
    s = s0 + ds * np.arange(K)
    k = kappa(s) if callable(kappa) else np.full(K, kappa)
    v = speed(s) if callable(speed) else np.full(K, speed)
    zeros = np.zeros(K)
    return np.stack([s, zeros, zeros, zeros, k, v], axis=1)


def central_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


VEHICLES = ["gem", "warthog"]
FORMULATIONS = ["paper", "frenet"]
CASES = [(v, f) for v in VEHICLES for f in FORMULATIONS]
# every case without, and one per vehicle with, the control-rate state (compilations are slow)
DERIVATIVE_CASES = [(*c, False) for c in CASES] + [
    ("gem", "frenet", True),
    ("warthog", "paper", True),
]


def random_state(problem, rng):
    """A generic psi away from clip, wrap and interpolation corners."""
    x = np.zeros(problem.n)
    x[:6] = [0.4, 0.15, -0.8, 0.3, -0.05, 0.2] + 0.05 * rng.standard_normal(6)
    x[problem.index("v")] = 6.0 + rng.uniform()
    if problem.vehicle == "gem":
        x[problem.index("phi_dot")] = 0.2 * rng.standard_normal()
        x[problem.index("phi")] = 0.1 * rng.standard_normal()
    else:
        x[problem.index("w")] = 0.3 * rng.standard_normal()
    if problem.formulation == "frenet":
        x[problem.index("s")] = 10.37 + 0.1 * rng.uniform()
    for i, name in enumerate(problem.state_names):
        if name.startswith("u_prev_"):
            x[i] = 0.1 + 0.2 * rng.uniform()
    return x


def random_control(problem, rng):
    return problem.lower + (0.2 + 0.6 * rng.uniform(size=problem.m)) * (
        problem.upper - problem.lower
    )


def curvy_window():
    return window(lambda s: 0.05 * np.sin(0.1 * s), lambda s: 7.0 + 0.5 * np.cos(0.2 * s))


# --------------------------------------------------------------------------------------------
# Derivatives against central finite differences (float64)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("vehicle", "formulation", "smooth"), DERIVATIVE_CASES)
def test_dynamics_jacobians_match_finite_differences(vehicle, formulation, smooth):
    m = 3 if vehicle == "gem" else 2
    base = GEM_WEIGHTS if vehicle == "gem" else WARTHOG_WEIGHTS
    weights = TrackingWeights(control=base.control, control_rate=(0.5,) * m) if smooth else None
    problem = make(vehicle, formulation, weights)
    # a lateral lever (estimate.py) makes every kinematic term depend on the yaw rate too
    params = problem.make_params(curvy_window(), toy_params(vehicle), lever=0.9)
    J = jitted(problem)
    rng = np.random.default_rng(1)
    for _ in range(3):
        x, u = random_state(problem, rng), random_control(problem, rng)
        D = J["derivatives"](x, u, params)
        fx, fu = D["fx"], D["fu"]
        fx_fd = central_jacobian(lambda z, u=u: J["values"](z, u, params)["f"], x)
        fu_fd = central_jacobian(lambda z, x=x: J["values"](x, z, params)["f"], u)
        assert fx.shape == (problem.n, problem.n) and fu.shape == (problem.n, problem.m)
        np.testing.assert_allclose(fx, fx_fd, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(fu, fu_fd, rtol=1e-6, atol=1e-7)
    if formulation == "frenet":  # the curvature and the speed profile enter through s
        assert abs(fx[problem.index("theta_e_dot"), problem.index("s")]) > 1e-4
        assert abs(fx[problem.index("v_e"), problem.index("theta_e")]) > 1e-4


@pytest.mark.parametrize(("vehicle", "formulation", "smooth"), DERIVATIVE_CASES)
def test_cost_derivatives_match_finite_differences(vehicle, formulation, smooth):
    m = 3 if vehicle == "gem" else 2
    base = GEM_WEIGHTS if vehicle == "gem" else WARTHOG_WEIGHTS
    weights = TrackingWeights(control=base.control, control_rate=(0.5,) * m) if smooth else None
    problem = make(vehicle, formulation, weights)
    params = problem.make_params(curvy_window(), toy_params(vehicle))
    J = jitted(problem)
    rng = np.random.default_rng(2)
    x, u = random_state(problem, rng), random_control(problem, rng)
    D = J["derivatives"](x, u, params)

    def value(key, xx, uu):
        return J["values"](xx, uu, params)[key]

    lxx = D["lxx"]
    np.testing.assert_allclose(
        D["lx"], central_jacobian(lambda z: value("l", z, u), x), rtol=1e-7, atol=1e-8
    )
    np.testing.assert_allclose(
        D["lu"], central_jacobian(lambda z: value("l", x, z), u), rtol=1e-7, atol=1e-8
    )
    np.testing.assert_allclose(
        lxx, central_jacobian(lambda z: value("lx", z, u), x), rtol=1e-6, atol=1e-7
    )
    np.testing.assert_allclose(
        D["Tx"], central_jacobian(lambda z: value("T", z, u), x), rtol=1e-7, atol=1e-8
    )
    # A is diagonal and zero on everything after the six errors (v, phi_dot, phi / v, w; s)
    q = np.diag(lxx)[:6] / 2
    np.testing.assert_allclose(q, base.error_diagonal, rtol=1e-12)
    off = lxx - np.diag(np.diag(lxx))
    if not smooth:
        assert np.all(np.diag(lxx)[6:] == 0) and np.all(off == 0)


def test_mlp_model_plugs_in():
    """The real MLP (dynamics.mlp_apply) as model_step, its weights in params."""
    from nnilqr.dynamics import Normalizer, init_weights, mlp_apply

    weights = init_weights(jax.random.PRNGKey(0), (5, 16, 16, 2))
    norm = Normalizer(
        in_mean=jnp.array([5.0, 0.0, 0.4, 0.1, 0.0]),
        in_std=jnp.array([2.0, 0.3, 0.2, 0.2, 0.5]),
        out_mean=jnp.zeros(2),
        out_std=jnp.array([0.1, 0.05]),
        delta_mask=jnp.ones(2),
        linear=jnp.zeros((5, 2)),
    )
    problem = gem_problem(lambda xm, u, p: mlp_apply(p[0], p[1], xm, u), L, DT_GEM, K)
    params = problem.make_params(curvy_window(), (weights, norm))
    x, u = random_state(problem, np.random.default_rng(3)), np.array([0.4, 0.05, 0.2])
    J = jitted(problem)
    fx = J["derivatives"](x, u, params)["fx"]
    np.testing.assert_allclose(
        fx, central_jacobian(lambda z: J["values"](z, u, params)["f"], x), rtol=1e-6, atol=1e-7
    )


# --------------------------------------------------------------------------------------------
# On the path: zero error, zero cost, and it stays so
# --------------------------------------------------------------------------------------------


def on_path(problem, v, radius=None, offset=0.0):
    """psi_0, hold command U [N, m] for driving the path (or a concentric circle) at speed v."""
    curvature = 0.0 if radius is None else 1.0 / radius
    proj = PathPoint(s=0.0, x=0.0, y=0.0, heading=0.0, curvature=curvature, speed=v)
    pose = (0.0, offset, 0.0)  # offset > 0: left of the path
    yaw = 0.0 if radius is None else v / (radius - offset)
    if problem.vehicle == "gem":
        x0 = problem.error_state(pose, (v, 0.0), proj, steer=math.atan(L * yaw / v))
        u = [gem_hold(v), 0.0, 0.0]
    else:
        x0 = problem.error_state(pose, (v, yaw), proj)
        u = [v, warthog_hold_w(yaw)]
    return x0, np.tile(u, (N, 1))


@pytest.mark.parametrize(("vehicle", "formulation"), CASES)
def test_on_a_straight_at_reference_speed_error_and_cost_stay_zero(vehicle, formulation):
    problem = make(vehicle, formulation)
    params = problem.make_params(window(0.0, 3.5), toy_params(vehicle))
    x0, U = on_path(problem, 3.5)
    X = jitted(problem)["rollout"](x0, U, params)
    np.testing.assert_allclose(X[:, :6], 0.0, atol=1e-12)
    zero_u = np.zeros(problem.m)
    assert float(problem.cost(x0, zero_u, 0, params)) == 0.0
    assert float(problem.terminal_cost(X[-1], params)) < 1e-20
    # a state cost on the path is zero, a step off it is not
    assert float(problem.cost(X[-1], zero_u, 0, params)) < 1e-20
    assert float(problem.cost(X[-1].at[0].add(0.1), zero_u, 0, params)) > 0
    if formulation == "frenet":  # it makes progress along the path
        np.testing.assert_allclose(X[-1, problem.index("s")], 3.5 * N * problem.dt, rtol=1e-12)


@pytest.mark.parametrize("vehicle", VEHICLES)
@pytest.mark.parametrize("offset", [0.0, 1.5, -2.0])
def test_frenet_on_a_circle_error_stays_constant(vehicle, offset):
    """Driving the circle (or a concentric one, offset m to its left) exactly: no drift."""
    problem = make(vehicle, "frenet")
    radius, v = 25.0, 6.0
    params = problem.make_params(window(1.0 / radius, v, ds=0.5), toy_params(vehicle))
    x0, U = on_path(problem, v, radius, offset)
    X = np.asarray(jitted(problem)["rollout"](x0, U, params))
    np.testing.assert_allclose(X[:, 0], offset, atol=1e-9)  # d_e
    np.testing.assert_allclose(X[:, 1:3], 0.0, atol=1e-9)  # theta_e, v_e
    np.testing.assert_allclose(X[:, 4], 0.0, atol=1e-9)  # theta_e_dot
    if offset == 0.0:
        assert float(problem.cost(x0, np.zeros(problem.m), 0, params)) < 1e-20
        assert float(problem.terminal_cost(X[-1], params)) < 1e-20


@pytest.mark.parametrize("lever", [1.2, -0.8])
def test_frenet_with_a_lever_tracks_a_sliding_point_without_drift(lever):
    """A point ``b`` ahead of the no-slip point of a body turning at ``w`` slides sideways at
    ``b w``: on a circle of radius R its heading lags the tangent by ``atan(b / R0)``,
    ``R0 = sqrt(R^2 - b^2)``, and its odometry speed is ``w R0``. With the lever the model
    holds that circle exactly; without it, it believes the point drifts off."""
    problem = make("warthog", "frenet")
    radius = 25.0
    r0 = math.sqrt(radius**2 - lever**2)
    v = 6.0
    w = v / r0
    beta = math.atan(lever / r0)
    proj = PathPoint(s=0.0, x=0.0, y=0.0, heading=0.0, curvature=1.0 / radius, speed=w * radius)
    U = np.tile([v, warthog_hold_w(w)], (N, 1))
    drift = {}
    for b in (lever, 0.0):
        params = problem.make_params(window(1.0 / radius, w * radius, ds=0.5), WARTHOG_TOY, lever=b)
        x0 = problem.error_state((0.0, 0.0, -beta), (v, w), proj, lever=b)
        X = np.asarray(jitted(problem)["rollout"](x0, U, params))
        drift[b] = np.max(np.abs(X[:, 0]))
        if b == lever:
            np.testing.assert_allclose(X[:, 0], 0.0, atol=1e-9)  # d_e
            np.testing.assert_allclose(X[:, 1], -beta, atol=1e-9)  # theta_e constant
            np.testing.assert_allclose(X[:, 3:5], 0.0, atol=1e-9)  # d_e_dot, theta_e_dot
            # it advances along the circle at the point's speed w R
            np.testing.assert_allclose(X[-1, problem.index("s")], w * radius * N * problem.dt)
    assert drift[0.0] > 100 * max(drift[lever], 1e-9) and drift[0.0] > 0.05


@pytest.mark.parametrize("vehicle", VEHICLES)
def test_paper_drifts_on_a_circle_where_frenet_does_not(vehicle):
    """The paper's gamma ignores the curvature: theta_e grows by v/R per second on the path."""
    radius, v = 25.0, 6.0
    drift = {}
    for formulation in FORMULATIONS:
        problem = make(vehicle, formulation)
        params = problem.make_params(window(1.0 / radius, v, ds=0.5), toy_params(vehicle))
        x0, U = on_path(problem, v, radius)
        X = np.asarray(jitted(problem)["rollout"](x0, U, params))
        drift[formulation] = X[-1, 1]
    expected = v / radius * N * (DT_GEM if vehicle == "gem" else DT_WARTHOG)
    assert abs(drift["frenet"]) < 1e-9
    np.testing.assert_allclose(drift["paper"], expected, rtol=0.02)


# --------------------------------------------------------------------------------------------
# Signs: one LQR step on the linearization (an iLQR iteration without line search)
# --------------------------------------------------------------------------------------------


@functools.cache
def linearizer(problem):
    """Compiled rollout + linearization + quadratization along it."""
    d, c, T = problem.dynamics, problem.cost, problem.terminal_cost
    ax = (0, 0, 0, None)

    def lin(x0, U, params):
        X = rollout(problem, x0, U, params)
        t = jnp.arange(U.shape[0])
        a = (X[:-1], U, t, params)
        return (
            X,
            jax.vmap(jax.jacfwd(d, 0), ax)(*a),
            jax.vmap(jax.jacfwd(d, 1), ax)(*a),
            jax.vmap(jax.grad(c, 0), ax)(*a),
            jax.vmap(jax.grad(c, 1), ax)(*a),
            jax.vmap(jax.hessian(c, 0), ax)(*a),
            jax.vmap(jax.hessian(c, 1), ax)(*a),
            jax.vmap(jax.jacfwd(jax.grad(c, 1), 0), ax)(*a),
            jax.grad(T)(X[-1], params),
            jax.hessian(T)(X[-1], params),
        )

    return jax.jit(lin)


def lqr_step(problem, x0, U, params):
    """First control of one Riccati pass about the rollout of U (no regularization)."""
    _, fx, fu, lx, lu, lxx, luu, lux, Vx, Vxx = (
        np.asarray(a) for a in linearizer(problem)(x0, jnp.asarray(U), params)
    )
    k = None
    for i in reversed(range(U.shape[0])):
        Qx = lx[i] + fx[i].T @ Vx
        Qu = lu[i] + fu[i].T @ Vx
        Qxx = lxx[i] + fx[i].T @ Vxx @ fx[i]
        Quu = luu[i] + fu[i].T @ Vxx @ fu[i]
        Qux = lux[i] + fu[i].T @ Vxx @ fx[i]
        k = -np.linalg.solve(Quu, Qu)
        Kt = -np.linalg.solve(Quu, Qux)
        Vx = Qx + Kt.T @ Quu @ k + Kt.T @ Qu + Qux.T @ k
        Vxx = Qxx + Kt.T @ Quu @ Kt + Kt.T @ Qux + Qux.T @ Kt
        Vxx = 0.5 * (Vxx + Vxx.T)
    return np.asarray(U[0]) + k


VREF = {"gem": 7.0, "warthog": 3.0}  # within each vehicle's speed range


def offset_start(problem, offset=0.0, speed_error=0.0):
    v_ref = VREF[problem.vehicle]
    proj = PathPoint(s=0.0, x=0.0, y=0.0, heading=0.0, curvature=0.0, speed=v_ref)
    v = v_ref + speed_error
    if problem.vehicle == "gem":
        x0 = problem.error_state((0.0, offset, 0.0), (v, 0.0), proj, steer=0.0)
        U = np.tile([gem_hold(v), 0.0, 0.0], (N, 1))
    else:
        x0 = problem.error_state((0.0, offset, 0.0), (v, 0.0), proj)
        U = np.tile([v, 0.0], (N, 1))
    return x0, U


STEER = {"gem": 2, "warthog": 1}


@pytest.mark.parametrize(("vehicle", "formulation"), CASES)
def test_left_of_path_steers_right_and_right_steers_left(vehicle, formulation):
    problem = make(vehicle, formulation)
    params = problem.make_params(window(0.0, VREF[vehicle]), toy_params(vehicle))
    x_left, U = offset_start(problem, offset=0.8)
    x_right, _ = offset_start(problem, offset=-0.8)
    assert float(x_left[0]) > 0 > float(x_right[0])
    u_left = lqr_step(problem, x_left, U, params)
    u_right = lqr_step(problem, x_right, U, params)
    assert u_left[STEER[vehicle]] < -1e-3
    assert u_right[STEER[vehicle]] > 1e-3
    np.testing.assert_allclose(u_left[STEER[vehicle]], -u_right[STEER[vehicle]], rtol=1e-6)


@pytest.mark.parametrize(("vehicle", "formulation"), CASES)
def test_slower_than_reference_speeds_up_faster_slows_down(vehicle, formulation):
    problem = make(vehicle, formulation)
    params = problem.make_params(window(0.0, VREF[vehicle]), toy_params(vehicle))
    for speed_error in (-1.0, 1.0):
        x0, U = offset_start(problem, speed_error=speed_error)
        u0 = lqr_step(problem, x0, U, params)
        v = VREF[vehicle] + speed_error
        if vehicle == "gem":
            drive = u0[0] - gem_hold(v) - 2.0 * u0[1]  # pedal above hold, brake counts against
            assert (drive > 1e-3) if speed_error < 0 else (drive < -1e-3)
            if speed_error < 0:
                assert u0[0] > 0
        else:
            assert (u0[0] > v + 1e-3) if speed_error < 0 else (u0[0] < v - 1e-3)


@pytest.mark.parametrize(("vehicle", "formulation"), [("gem", "frenet"), ("warthog", "paper")])
def test_signs_with_the_ilqr_solver(vehicle, formulation):
    """The same sign checks through nnilqr.ilqr.solve (one formulation per vehicle: compiles)."""
    ilqr = pytest.importorskip("nnilqr.ilqr", reason="nnilqr.ilqr not written yet")
    problem = make(vehicle, formulation)
    params = problem.make_params(window(0.0, VREF[vehicle], ds=0.5), toy_params(vehicle))
    for offset, sign in ((0.8, -1.0), (-0.8, 1.0)):
        x0, U = offset_start(problem, offset=offset, speed_error=-1.0)
        sol = ilqr.solve(
            problem.dynamics,
            problem.cost,
            problem.terminal_cost,
            x0,
            U,
            params,
            problem.lower,
            problem.upper,
        )
        u0 = np.asarray(sol.U[0])
        assert np.all(np.isfinite(sol.U))
        assert np.all(sol.U >= problem.lower - 1e-12) and np.all(sol.U <= problem.upper + 1e-12)
        assert sign * u0[STEER[vehicle]] > 0
        v = VREF[vehicle] - 1.0
        assert u0[0] > (gem_hold(v) if vehicle == "gem" else v)


# --------------------------------------------------------------------------------------------
# Error state, wrapping, params
# --------------------------------------------------------------------------------------------


def test_error_state_geometry_and_wrapping():
    problem = make("gem", "frenet")
    # path heading north (pi/2) through (10, 5); vehicle 2 m west of it is LEFT of the path
    proj = PathPoint(s=42.0, x=10.0, y=5.0, heading=math.pi / 2, curvature=0.02, speed=8.0)
    x0 = problem.error_state(
        (8.0, 6.0, math.pi / 2 + 3 * math.pi / 2), (7.0, 0.1), proj, steer=0.05
    )
    assert x0.shape == (problem.n,)
    np.testing.assert_allclose(x0[0], 2.0, atol=1e-12)  # d_e
    np.testing.assert_allclose(x0[1], -math.pi / 2, atol=1e-12)  # 3pi/2 wraps to -pi/2
    np.testing.assert_allclose(x0[2], -1.0)  # v_e
    np.testing.assert_allclose(x0[3], 7.0 * math.sin(-math.pi / 2))
    np.testing.assert_allclose(
        x0[4], 7.0 * math.tan(0.05) / L - 0.02 * 7.0 * math.cos(-math.pi / 2) / (1 - 0.04)
    )
    np.testing.assert_allclose(x0[problem.index("s")], 42.0)
    np.testing.assert_allclose(x0[6:9], [7.0, 0.1, 0.05])
    # heading error exactly -pi maps to +pi; wrap lands in (-pi, pi]
    x_pi = problem.error_state((10.0, 5.0, -math.pi / 2), (7.0, 0.0), proj, steer=0.0)
    assert float(x_pi[1]) == pytest.approx(math.pi)
    a = np.linspace(-7 * math.pi, 7 * math.pi, 1001)
    w = np.asarray(wrap_angle(a))
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


@pytest.mark.parametrize(("vehicle", "formulation"), CASES)
def test_propagation_wraps_heading_error(vehicle, formulation):
    problem = make(vehicle, formulation)
    params = problem.make_params(window(0.0, 3.0), toy_params(vehicle))
    x = np.zeros(problem.n)
    x[1], x[4], x[problem.index("v")] = math.pi - 0.01, 1.0, 3.0  # turning left past pi
    u = problem.lower + 0.5 * (problem.upper - problem.lower)
    th_next = float(problem.dynamics(x, u, 0, params)[1])
    np.testing.assert_allclose(th_next, math.pi - 0.01 + problem.dt - 2 * math.pi, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    d=st.floats(-20, 20),
    th=st.floats(-10, 10),
    v=st.floats(-1, 12),
    rate=st.floats(-1, 1),
    s=st.floats(-10, 80),
    frac=st.lists(st.floats(0, 1), min_size=3, max_size=3),
)
def test_dynamics_finite_and_wrapped_for_any_bounded_input(d, th, v, rate, s, frac):
    x = jnp.array([d, th, v - 7.0, v * math.sin(th), rate, 0.0, v, rate, 0.3 * rate, s])
    u = GEM_PROBLEM.lower + np.asarray(frac) * (GEM_PROBLEM.upper - GEM_PROBLEM.lower)
    x_next, c = GEM_STEP(x, u, GEM_PARAMS)
    assert np.all(np.isfinite(x_next)) and np.isfinite(c) and c >= 0
    assert -math.pi < float(x_next[1]) <= math.pi
    assert abs(float(x_next[8])) <= 0.61 + 1e-12  # steering angle stays clipped


GEM_PROBLEM = make("gem", "frenet")
GEM_PARAMS = GEM_PROBLEM.make_params(window(0.08, 7.0), GEM_TOY)
GEM_STEP = jax.jit(lambda x, u, p: (GEM_PROBLEM.dynamics(x, u, 0, p), GEM_PROBLEM.cost(x, u, 0, p)))


def test_new_params_do_not_retrace():
    problem = make("warthog", "frenet")
    traces = []

    def step(x, u, params):
        traces.append(1)
        return problem.dynamics(x, u, 0, params)

    f = jax.jit(step)
    x = jnp.zeros(problem.n).at[problem.index("v")].set(3.0).at[0].set(0.5)
    u = jnp.array([3.0, 0.2])
    a = f(x, u, problem.make_params(window(0.0, 3.0), WARTHOG_TOY))
    b = f(x, u, problem.make_params(window(0.1, 4.0, s0=-2.0), dict(WARTHOG_TOY, slip=0.5)))
    assert len(traces) == 1
    assert not np.allclose(a, b)


def test_smooth_weights_add_previous_command_and_penalize_its_change():
    w = TrackingWeights(control=(0.001, 0.01), control_rate=(1.0, 2.0))
    problem = warthog_problem(warthog_toy, DT_WARTHOG, K, weights=w)
    assert problem.state_names[-2:] == ("u_prev_v_cmd", "u_prev_w_cmd") and problem.n == 11
    params = problem.make_params(window(0.0, 3.0), WARTHOG_TOY)
    proj = PathPoint(0.0, 0.0, 0.0, 0.0, 0.0, 3.0)
    with pytest.raises(ValueError, match="u_prev"):
        problem.error_state((0.0, 0.0, 0.0), (3.0, 0.0), proj)
    x0 = problem.error_state((0.0, 0.0, 0.0), (3.0, 0.0), proj, u_prev=(3.0, 0.0))
    u = jnp.array([3.5, 0.5])
    np.testing.assert_allclose(problem.dynamics(x0, u, 0, params)[-2:], u)
    c = float(problem.cost(x0, u, 0, params))
    np.testing.assert_allclose(c, 0.001 * 3.5**2 + 0.01 * 0.25 + 1.0 * 0.25 + 2.0 * 0.25)
    with pytest.raises(ValueError, match="control_rate"):
        problem.make_params(window(0.0, 3.0), WARTHOG_TOY, weights=WARTHOG_WEIGHTS)


def test_weights_travel_in_params():
    problem = make("gem", "paper")
    x = np.zeros(problem.n)
    x[0] = 1.0
    u = np.zeros(3)
    heavy = TrackingWeights(control=(0.01, 0.01, 0.1), cross_track=5.0, terminal_scale=3.0)
    p1 = problem.make_params(window(0.0, 3.0), GEM_TOY)
    p2 = problem.make_params(window(0.0, 3.0), GEM_TOY, weights=heavy)
    assert float(problem.cost(x, u, 0, p1)) == pytest.approx(1.0)
    assert float(problem.cost(x, u, 0, p2)) == pytest.approx(5.0)
    assert float(problem.terminal_cost(x, p2)) == pytest.approx(15.0)


# --------------------------------------------------------------------------------------------
# Bad input: clear errors naming the parameter
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"control": (0.1,), "cross_track": -1.0}, "cross_track"),
        ({"control": (0.1,), "heading": float("nan")}, "heading"),
        ({"control": (0.1,), "speed_rate": float("inf")}, "speed_rate"),
        ({"control": (0.1,), "terminal_scale": -0.5}, "terminal_scale"),
        ({"control": (0.1, 0.0)}, r"control\[1\]"),
        ({"control": (0.1, -2.0)}, r"control\[1\]"),
        ({"control": ()}, "control"),
        ({"control": "abc"}, "control"),
        ({"control": (0.1, 0.2), "control_rate": (1.0,)}, "control_rate"),
        ({"control": (0.1,), "control_rate": (-1.0,)}, r"control_rate\[0\]"),
        ({"control": (0.1,), "speed": "fast"}, "speed"),
    ],
)
def test_weights_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrackingWeights(**kwargs)


def test_builder_validation():
    with pytest.raises(ValueError, match="formulation"):
        gem_problem(gem_toy, L, DT_GEM, K, formulation="curvy")
    with pytest.raises(ValueError, match="wheelbase"):
        gem_problem(gem_toy, 0.0, DT_GEM, K)
    with pytest.raises(ValueError, match="dt"):
        warthog_problem(warthog_toy, -0.05, K)
    with pytest.raises(ValueError, match="horizon_points"):
        warthog_problem(warthog_toy, DT_WARTHOG, 1)
    with pytest.raises(ValueError, match="horizon_points"):
        warthog_problem(warthog_toy, DT_WARTHOG, 10.5)
    with pytest.raises(ValueError, match="max_steer"):
        gem_problem(gem_toy, L, DT_GEM, K, max_steer=-1.0)
    with pytest.raises(ValueError, match="model_step"):
        warthog_problem("not a function", DT_WARTHOG, K)
    with pytest.raises(ValueError, match=r"weights.control has 2 entries.*3 commands"):
        gem_problem(gem_toy, L, DT_GEM, K, weights=WARTHOG_WEIGHTS)
    with pytest.raises(ValueError, match="lower > upper"):
        warthog_problem(warthog_toy, DT_WARTHOG, K, bounds=((1.0, -1.0), (-1.0, 1.0)))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        gem_problem(gem_toy, L, DT_GEM, K, bounds=((0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(ValueError, match="finite"):
        warthog_problem(warthog_toy, DT_WARTHOG, K, bounds=((-np.inf, -1.0), (1.0, 1.0)))
    p = warthog_problem(warthog_toy, DT_WARTHOG, K, bounds=((-2.0, -1.0), (2.0, 1.0)))
    np.testing.assert_array_equal(p.lower, [-2.0, -1.0])
    assert p.formulation == "frenet"  # the default
    with pytest.raises(ValueError, match="no state 'phi'"):
        p.index("phi")


def test_make_params_and_error_state_validation():
    problem = make("gem", "frenet")
    good = window(0.0, 5.0)
    with pytest.raises(ValueError, match="horizon_points=64"):
        problem.make_params(good[:10], GEM_TOY)
    bad_s = good.copy()
    bad_s[5, 0] = bad_s[4, 0]
    with pytest.raises(ValueError, match="row 5"):
        problem.make_params(bad_s, GEM_TOY)
    bad_v = good.copy()
    bad_v[7, 5] = -1.0
    with pytest.raises(ValueError, match=r"'speed'.*row 7"):
        problem.make_params(bad_v, GEM_TOY)
    bad_k = good.copy()
    bad_k[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"'curvature'.*row 3"):
        problem.make_params(bad_k, GEM_TOY)
    with pytest.raises(ValueError, match=r"\[K, 6\]"):
        problem.make_params(good[:, :3], GEM_TOY)
    with pytest.raises(ValueError, match="model_step fails"):
        problem.make_params(good, GEM_TOY | {"k_throttle": jnp.ones(3)})
    wrong = gem_problem(lambda xm, u, p: jnp.zeros(3), L, DT_GEM, K)
    with pytest.raises(ValueError, match=r"model_step must return.*got shape \(3,\)"):
        wrong.make_params(good, GEM_TOY)
    # a mapping window works as the table does
    cols = {"s": good[:, 0], "curvature": good[:, 4], "speed": good[:, 5]}
    p = problem.make_params(cols, GEM_TOY)
    np.testing.assert_array_equal(p["ref_speed"], good[:, 5])
    proj = PathPoint(0.0, 0.0, 0.0, 0.0, 0.0, 5.0)
    with pytest.raises(ValueError, match="steer"):
        problem.error_state((0.0, 0.0, 0.0), (5.0, 0.0), proj)
    with pytest.raises(ValueError, match="pose"):
        problem.error_state((0.0, 0.0), (5.0, 0.0), proj, steer=0.0)
    with pytest.raises(ValueError, match="model_state"):
        problem.error_state((0.0, 0.0, 0.0), (5.0,), proj, steer=0.0)
    with pytest.raises(ValueError, match="'curvature'"):  # names the missing field
        problem.error_state(
            (0.0, 0.0, 0.0), (5.0, 0.0), {"x": 0, "y": 0, "heading": 0, "speed": 5}, steer=0.0
        )
    with pytest.raises(ValueError, match="no steering angle"):
        make("warthog", "paper").error_state((0.0, 0.0, 0.0), (5.0, 0.0), proj, steer=0.1)


def test_with_the_reference_module_on_a_circle():
    """A fitted circular Reference: its Projection and table feed error_state / make_params."""
    from nnilqr.reference import Reference

    radius, v = 20.0, 5.0
    a = np.linspace(0.0, 2 * np.pi, 200, endpoint=False)
    ref = Reference.from_xy(radius * np.cos(a), radius * np.sin(a), np.full(a.size, v), closed=True)
    table = ref.table(0.25)
    pose = (0.0, radius - 1.0, math.pi + 0.1)  # 1 m inside a counter-clockwise circle
    proj = ref.project(*pose)
    problem = make("gem", "frenet")
    psi = problem.error_state(pose, (v, 0.0), proj, steer=math.atan(L / radius))
    np.testing.assert_allclose(psi[0], proj.cross_track, atol=1e-9)  # left of the path: > 0
    np.testing.assert_allclose(psi[1], proj.heading_error, atol=1e-9)
    assert float(psi[0]) > 0.9
    # the window from the projection on, unwrapped across the lap seam as the MPC builds it
    n = table.s.size
    i0 = int(proj.s // table.ds)
    idx = i0 + np.arange(K)
    cols = {
        "s": table.s[idx % n] + (idx // n) * table.length,
        "curvature": table.curvature[idx % n],
        "speed": table.speed[idx % n],
    }
    params = problem.make_params(cols, GEM_TOY)
    np.testing.assert_allclose(params["ref_curvature"], 1.0 / radius, rtol=0.01)
    # on the path with the steady-state steering: theta_e stays ~0 (spline curvature ~1/R)
    on = ref.project(0.0, radius, math.pi)
    x0 = problem.error_state((0.0, radius, math.pi), (v, 0.0), on, steer=math.atan(L / radius))
    X = np.asarray(jitted(problem)["rollout"](x0, np.tile([gem_hold(v), 0.0, 0.0], (N, 1)), params))
    assert np.max(np.abs(X[:, 1])) < 0.01 and np.max(np.abs(X[:, 0])) < 0.01
