"""Throttle and brake as one net pedal (vehicles/tracking.py, "Pedals").

The learned model only saw one pedal at a time, so the tracking problems of pedal vehicles feed
it ``Pedals.project(u)``. Properties (hypothesis): the projection keeps the bounds, never
presses both pedals, keeps the net pedal, is idempotent, and its JAX and numpy forms agree; the
overlap cost is zero on the pedal line and positive off it, and its derivatives match central
differences. The command sent (``Pedals.command``) brakes past the dead band and reads back
(``Pedals.planned``) as the plan's projection. The GEM's problem is blind to moves along the
net pedal (the model sees only the command) and plans the throttle from its idle value; in a
closed loop the MPC never emits both pedals, nor a brake inside the dead band. Bad
definitions raise naming the parameter.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nnilqr  # noqa: F401  (enables float64)
from nnilqr import experiments, sim, stress, vehicles
from nnilqr.vehicles import gem
from nnilqr.vehicles.tracking import Pedals

GEM = gem.PEDALS
_unit = st.floats(0.0, 1.0, allow_nan=False)


def net(p: Pedals, u: np.ndarray) -> float:
    """The net pedal ``a`` in [-1, 1] of ``u`` (the module docstring of tracking.py)."""
    return max(u[p.throttle] - p.idle, 0.0) / (p.throttle_max - p.idle) - (
        u[p.brake] - p.brake_min
    ) / (p.brake_max - p.brake_min)


def assert_one_pedal(q: np.ndarray, steer: float) -> None:
    """``q [3]`` within the pedals' bounds, at most one pedal off its released value, the
    steering command untouched."""
    assert GEM.idle <= q[0] <= GEM.throttle_max and GEM.brake_min <= q[1] <= GEM.brake_max
    assert q[0] == GEM.idle or q[1] == GEM.brake_min  # never both pressed
    assert q[2] == steer


@settings(max_examples=200, deadline=None)
@given(throttle=_unit, brake=_unit, steer=st.floats(-1.0, 1.0))
def test_projection_keeps_bounds_one_pedal_the_net_pedal_and_is_idempotent(
    throttle, brake, steer
) -> None:
    u = np.array([throttle, brake, steer])
    q = GEM.project_numpy(u)
    assert_one_pedal(q, steer)
    if throttle >= GEM.idle:  # within the problem's bounds the net pedal is kept
        assert math.isclose(net(GEM, q), net(GEM, u), abs_tol=1e-12)
    np.testing.assert_allclose(GEM.project_numpy(q), q, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(GEM.project(jnp.asarray(u))), q, rtol=0, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(throttle=st.floats(0.209, 1.0), brake=_unit, steer=st.floats(-1.0, 1.0))
def test_the_command_sent_brakes_past_the_dead_band_and_inverts_on_the_pedal_line(
    throttle, brake, steer
) -> None:
    u = np.array([throttle, brake, steer])
    c = GEM.command_numpy(u)
    assert_one_pedal(c, steer)
    assert c[1] == GEM.brake_min or c[1] >= GEM.brake_start  # never inside the dead band
    a = net(GEM, u)
    if a > 1e-9:
        assert c[0] > GEM.idle
    elif a < -1e-9:
        assert c[1] >= GEM.brake_start
    np.testing.assert_allclose(np.asarray(GEM.command(jnp.asarray(u))), c, rtol=0, atol=1e-15)
    if abs(a) > 1e-9:  # (at the switch the brake sits at brake_start: no braking yet)
        # the sent command read back as a plan is the plan's projection, and sends the same
        np.testing.assert_allclose(GEM.planned(c), GEM.project_numpy(u), rtol=0, atol=1e-12)
        np.testing.assert_allclose(GEM.command_numpy(GEM.planned(c)), c, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(throttle=st.floats(0.209, 1.0), brake=_unit)
def test_overlap_cost_is_zero_on_the_pedal_line_and_its_derivatives_match_differences(
    throttle, brake
) -> None:
    u = np.array([throttle, brake, 0.0])
    q = GEM.project_numpy(u)
    assert float(GEM.overlap_cost(q)) == pytest.approx(0.0, abs=1e-24)
    both = min(throttle - GEM.idle, brake)
    assert float(GEM.overlap_cost(u)) >= 0.0
    if both > 1e-3:  # pressing both: off the line, a positive cost
        assert float(GEM.overlap_cost(u)) > 0.0
    a = net(GEM, u)
    if abs(a) > 1e-4 and throttle - GEM.idle > 1e-4:  # away from the projection's kinks
        g = np.asarray(jax.grad(GEM.overlap_cost)(jnp.asarray(u)))
        h = 1e-6
        for c in range(2):
            e = np.zeros(3)
            e[c] = h
            fd = (float(GEM.overlap_cost(u + e)) - float(GEM.overlap_cost(u - e))) / (2 * h)
            assert g[c] == pytest.approx(fd, rel=1e-5, abs=1e-7)


# any float, and the maps' edges: the idle throttle, the brake's start, a hair beside them
_edges = (GEM.idle, GEM.brake_min, GEM.braking_from, GEM.throttle_max, GEM.brake_max)
_any = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([e + d for e in _edges for d in (0.0, 1e-12, -1e-12, 1e-8)]),
)


@settings(max_examples=300, deadline=None)
@given(rows=st.lists(st.tuples(_any, _any, _any), min_size=1, max_size=4))
def test_one_command_takes_the_same_values_as_a_batch_of_them(rows) -> None:
    # the maps of one command [m] run on floats, of a batch [k, m] on arrays: the same numbers
    # for any input, NaN and infinities included
    U = np.array(rows, dtype=np.float64)
    for f in (GEM.command_numpy, GEM.planned, GEM.project_numpy):
        batch = f(U)
        for row, expect in zip(U, batch, strict=True):
            np.testing.assert_array_equal(f(row), expect)
            assert f(row).dtype == np.float64 and f(row) is not row


def test_the_gem_problem_sees_only_the_net_pedal_and_plans_the_throttle_from_idle() -> None:
    vdef = vehicles.get("gem")
    problem, _ = vdef.nominal_problem(vdef.default_horizon + 2, "frenet")
    assert problem.pedals == GEM
    assert problem.lower[0] == GEM.idle and problem.upper[0] == 1.0
    window = np.column_stack(
        [np.linspace(0, 30, problem.horizon_points), *np.zeros((3, problem.horizon_points)),
         np.full(problem.horizon_points, 0.02), np.full(problem.horizon_points, 5.0)]
    )  # fmt: skip
    params = problem.make_params(window, None)
    x = np.zeros(problem.n)
    x[problem.index("v")] = 4.0
    both = jnp.array([0.6, 0.3, 0.1])  # net pedal 0.494 - 0.3 = 0.194
    single = jnp.asarray(GEM.project_numpy(np.asarray(both)))
    assert single[1] == 0.0 and single[0] < both[0]
    a = np.asarray(problem.dynamics(x, both, 0, params))
    b = np.asarray(problem.dynamics(x, single, 0, params))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_bad_pedal_definitions_name_the_parameter() -> None:
    names, lo, hi = ("throttle", "brake", "steer"), (0.0, 0.0, -1.0), (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="no command 'gas'"):
        Pedals.of(names, lo, hi, throttle="gas")
    with pytest.raises(ValueError, match=r"idle 1\.5"):
        Pedals.of(names, lo, hi, idle=1.5)
    with pytest.raises(ValueError, match="two command indices"):
        Pedals(0, 0, 0.0, 1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="throttle_max"):
        Pedals(0, 1, 0.5, 0.5, 0.0, 1.0)
    with pytest.raises(ValueError, match="brake_max"):
        Pedals(0, 1, 0.0, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="overlap_weight"):
        Pedals(0, 1, 0.0, 1.0, 0.0, 1.0, overlap_weight=-1.0)
    with pytest.raises(ValueError, match="finite"):
        Pedals(0, 1, math.nan, 1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="brake_start"):
        Pedals(0, 1, 0.0, 1.0, 0.0, 1.0, brake_start=1.0)


def test_the_gem_mpc_never_presses_both_pedals_in_a_closed_loop() -> None:
    """A short S-curve with speed changes (stress.short_reference) on the nominal model: every
    solved command has at most one pedal off its released value, and the car tracks the path
    (cross-track error bounded, the run completes)."""
    vdef = vehicles.get("gem")
    ref = stress.short_reference("gem", 6.0)
    ctrl = experiments.make_controller(experiments.NOMINAL, vdef, ref)
    plant = vdef.plant()[0]
    result = sim.run(plant, ctrl, ref, vdef.spec.state_names, seed=0)
    log = result.log
    solved = log[~log.safe_stop.astype(bool)]
    assert result.completed and result.out_of_bounds == 0
    assert len(solved) > 50
    pressed = (solved.u_throttle > GEM.idle + 1e-9) & (solved.u_brake > 1e-9)
    assert not pressed.any(), f"{int(pressed.sum())} commands press both pedals"
    dead = (solved.u_brake > 1e-9) & (solved.u_brake < GEM.brake_start - 1e-9)
    assert not dead.any(), f"{int(dead.sum())} brake commands inside the dead band"
    assert (solved.u_throttle > GEM.idle + 0.05).any()  # it does drive, and
    assert np.abs(log.cte_true).max() < 1.0
