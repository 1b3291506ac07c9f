"""VehicleSpec validation and command sanitizing (vehicles/base.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nnilqr.vehicles.base import VehicleSpec, safe_stop_command, sanitize_command


def make_spec(**over: object) -> VehicleSpec:
    kw: dict[str, object] = dict(
        name="toy",
        dt=0.05,
        state_names=("v", "w"),
        state_units=("m/s", "rad/s"),
        control_names=("v_cmd", "w_cmd"),
        control_units=("m/s", "rad/s"),
        lower=(-2.0, -1.0),
        upper=(2.0, 1.0),
        safe_command=(0.0, 0.0),
    )
    kw.update(over)
    return VehicleSpec(**kw)  # type: ignore[arg-type]


def test_valid_spec_builds() -> None:
    spec = make_spec()
    np.testing.assert_array_equal(spec.lower_array, [-2.0, -1.0])
    np.testing.assert_array_equal(spec.upper_array, [2.0, 1.0])


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"dt": 0.0}, "dt must be positive"),
        ({"dt": math.nan}, "dt must be positive"),
        ({"lower": (3.0, -1.0)}, "lower > upper for 'v_cmd'"),
        ({"upper": (2.0,)}, "upper has 1 entries"),
        ({"state_units": ("m/s",)}, "state_names and state_units"),
        ({"safe_command": (5.0, 0.0)}, "safe_command lies outside"),
        ({"lower": (-math.inf, -1.0)}, "bounds must be finite"),
    ],
)
def test_invalid_spec_raises_with_reason(over: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_spec(**over)


def test_sanitize_counts_and_replaces_nonfinite() -> None:
    spec = make_spec(safe_command=(0.5, 0.0))
    u, changed = sanitize_command([math.nan, 0.3], spec)
    assert changed
    np.testing.assert_array_equal(u, [0.5, 0.3])
    u, changed = sanitize_command([1.0, 0.3], spec)
    assert not changed
    np.testing.assert_array_equal(u, [1.0, 0.3])


def test_sanitize_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        sanitize_command([1.0, 2.0, 3.0], make_spec())


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=2, max_size=2))
def test_sanitized_command_is_finite_and_in_bounds(raw: list[float]) -> None:
    spec = make_spec()
    u, changed = sanitize_command(raw, spec)
    assert np.all(np.isfinite(u))
    assert np.all(u >= spec.lower_array) and np.all(u <= spec.upper_array)
    inside = all(
        math.isfinite(r) and lo <= r <= hi
        for r, lo, hi in zip(raw, spec.lower, spec.upper, strict=True)
    )
    assert changed == (not inside)


def test_safe_stop_ramps_at_the_rate_limits() -> None:
    spec = make_spec(stop_rates=(1.0, 10.0))
    u = np.array([2.0, 0.8])
    seen = []
    for _ in range(60):
        u = safe_stop_command(u, spec)
        seen.append(u.copy())
    steps = np.abs(np.diff(np.array([[2.0, 0.8], *seen]), axis=0))
    assert np.all(steps[:, 0] <= 1.0 * spec.dt + 1e-12)
    assert np.all(steps[:, 1] <= 10.0 * spec.dt + 1e-12)
    np.testing.assert_array_equal(seen[-1], spec.safe_command)
    np.testing.assert_array_equal(safe_stop_command([np.nan, 0.3], make_spec()), [0.0, 0.0])


def test_stop_rates_validated() -> None:
    with pytest.raises(ValueError, match="stop_rates"):
        make_spec(stop_rates=(1.0, 0.0))


def test_learned_model_step_refuses_a_model_of_another_vehicle() -> None:
    from types import SimpleNamespace

    from nnilqr.vehicles.base import learned_model_step

    other = SimpleNamespace(
        state_names=("v", "steer_rate"), control_names=("throttle",), activation="relu"
    )
    with pytest.raises(ValueError, match=r"toy: the model maps \('v', 'steer_rate'\)"):
        learned_model_step(other, make_spec())


def test_learned_model_step_refuses_a_model_of_another_rate() -> None:
    """Same channels, another step: a GEM model (30 Hz) on a 20 Hz car of the same names."""
    from types import SimpleNamespace

    from nnilqr.vehicles.base import learned_model_step

    fast = SimpleNamespace(
        state_names=("v", "w"), control_names=("v_cmd", "w_cmd"), activation="relu", dt=1 / 30,
        state_units=("m/s", "rad/s"), control_units=(),
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"toy: the model steps 0.0333333 s \(30 Hz\), the "):
        learned_model_step(fast, make_spec())
    same = SimpleNamespace(**{**vars(fast), "dt": 0.05, "weights": (), "normalizer": None})
    learned_model_step(same, make_spec())


def test_learned_model_step_refuses_a_model_in_other_units() -> None:
    """A model trained on km/h predicts km/h: on a vehicle in m/s it is refused, by name;
    a model that stores no units (the paper's) is taken as the vehicle's."""
    from types import SimpleNamespace

    from nnilqr.vehicles.base import learned_model_step

    base = dict(
        state_names=("v", "w"), control_names=("v_cmd", "w_cmd"), activation="relu", dt=0.05,
        weights=(), normalizer=None, control_units=("m/s", "rad/s"),
    )  # fmt: skip
    kmh = SimpleNamespace(**base, state_units=("km/h", "rad/s"))
    with pytest.raises(ValueError, match=r"toy: the model's states are in other units than "
                       r"the vehicle's: v in km/h \(the vehicle's: m/s\)"):  # fmt: skip
        learned_model_step(kmh, make_spec())
    deg = SimpleNamespace(**{**base, "control_units": ("m/s", "deg/s")}, state_units=())
    with pytest.raises(ValueError, match=r"commands are in other units.*w_cmd in deg/s"):
        learned_model_step(deg, make_spec())
    learned_model_step(SimpleNamespace(**{**base, "control_units": ()}, state_units=()),
                       make_spec())  # fmt: skip
