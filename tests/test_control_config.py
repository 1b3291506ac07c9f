"""The controller's settings file: defaults per vehicle, the file, flat overrides, errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from nnilqr import vehicles
from nnilqr.control_config import defaults, effective


@pytest.mark.parametrize("name", ["gem", "warthog"])
def test_defaults_are_the_vehicles_own(name: str) -> None:
    vdef = vehicles.get(name)
    cfg = defaults(vdef)
    assert cfg.mpc.horizon == vdef.default_horizon and cfg.weights == vdef.default_weights
    assert cfg.formulation == "frenet"


@pytest.mark.parametrize("name", ["gem", "warthog"])
def test_ros_parameters_round_trip(name: str, tmp_path: Path) -> None:
    vdef = vehicles.get(name)
    toml = tmp_path / "mpc.toml"
    toml.write_text('formulation = "paper"\n[mpc]\nhorizon = 25\n[weights]\nspeed = 0.7\n')
    cfg = effective(vdef, toml)
    again = effective(vdef, None, cfg.ros_parameters())
    assert again.mpc == cfg.mpc and again.weights == cfg.weights
    assert again.formulation == "paper" and again.mpc.horizon == 25


def test_overrides_win_over_the_file_and_mpc_weights_is_an_alias(tmp_path: Path) -> None:
    gem = vehicles.get("gem")
    toml = tmp_path / "mpc.toml"
    toml.write_text("[mpc]\nhorizon = 40\n[mpc.weights]\nheading = 4.0\n")
    cfg = effective(gem, toml, {"mpc.horizon": 20, "weights.cross_track": 2.0})
    assert cfg.mpc.horizon == 20 and cfg.weights.heading == 4.0
    assert cfg.weights.cross_track == 2.0 and cfg.source == str(toml)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[mpc]\nhorizon = 0\n", r"mpc.toml.*horizon"),
        ("[mpc]\nhorizn = 30\n", r"mpc.toml \[mpc\]: unknown key\(s\) \['horizn'\]"),
        ("[weightz]\nspeed = 1.0\n", r"mpc.toml: unknown table\(s\) or key\(s\) \['weightz'\]"),
        ("[weights]\nspeed = -1.0\n", r"mpc.toml.*speed"),
        ('formulation = "curvy"\n', r"mpc.toml: formulation"),
        ("[weights]\ncontrol_rate = [0.1]\n", r"control_rate"),
        ("[mpc\nhorizon = 3\n", r"mpc.toml: not valid TOML"),
        ("[mpc]\ncommand_upper = [1.0]\n", r"mpc.toml \[mpc\] MPCConfig.command_upper: 1 entries"),
        ("[mpc]\ncommand_upper = [9.0, 1.0]\n", r"mpc.toml.*v_cmd = 9 lies outside"),
        ("[mpc]\ncommand_lower = [0.5, -1.0]\n", r"mpc.toml.*excludes the warthog's safe"),
        (
            "[mpc]\ncommand_lower = [-1.0, 0.5]\ncommand_upper = [1.0, 0.2]\n",
            r"mpc.toml.*must not exceed",
        ),
        ('[mpc]\ncommand_upper = ["fast", 1.0]\n', r"mpc.toml.*list of numbers"),
        ('[mpc]\nmax_cross_track = "4"\n', r"mpc.toml \[mpc\] max_cross_track: must be a number"),
        ('[mpc]\nmu_carry_max = "big"\n', r"mpc.toml \[mpc\] mu_carry_max: must be a number"),
        ("[mpc]\nwindow_points = 2.5\n", r"mpc.toml \[mpc\] window_points: must be an integer"),
        ('[mpc]\nyaw_gain = "yes"\n', r"mpc.toml \[mpc\] yaw_gain: must be true or false"),
        ("[mpc]\nbackend = 1\n", r"mpc.toml \[mpc\] backend: must be a string"),
        ("[weights]\nheading = true\n", r"mpc.toml \[weights\] heading: must be a number"),
        ("[mpc]\nhorizon = 20000\n", r"mpc.toml.*horizon must be at most 1000 steps"),
        ("mpc = 5\n", r"mpc.toml \[mpc\]: must be a table of keys, got 5"),
        ('weights = "x"\n', r"mpc.toml \[weights\]: must be a table of keys"),
        ("[weights]\ncross_track = 1e300\n", r"mpc.toml.*cross_track = 1e\+300 exceeds 1e\+08"),
        (
            '[mpc]\nadaptation_outputs = ["nope"]\n',
            r"mpc.toml \[mpc\] adaptation_outputs: \['nope'\]",
        ),
        ("[mpc]\nhorizon = 0\n", r"mpc.toml: \[mpc\] horizon must be an integer >= 1"),
    ],
)
def test_bad_files_name_the_file_and_key(tmp_path: Path, text: str, match: str) -> None:
    toml = tmp_path / "mpc.toml"
    toml.write_text(text)
    with pytest.raises(ValueError, match=match):
        effective(vehicles.get("warthog"), toml)


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.toml"):
        effective(vehicles.get("gem"), tmp_path / "nope.toml")


def test_mpc_toml_sets_the_online_adaptation(tmp_path: Path) -> None:
    toml = tmp_path / "mpc.toml"
    toml.write_text("[mpc]\nadaptation = true\nadaptation_forgetting = 0.99\n")
    cfg = effective(vehicles.get("warthog"), toml)
    assert cfg.mpc.adaptation is True and cfg.mpc.adaptation_forgetting == 0.99
    assert cfg.mpc.adaptation_config.forgetting == 0.99
    again = effective(vehicles.get("warthog"), None, cfg.ros_parameters())
    assert again.mpc == cfg.mpc
    toml.write_text("[mpc]\nadaptation_forgetting = 1.5\n")
    with pytest.raises(ValueError, match=r"mpc.toml: \[mpc\] adaptation_forgetting must lie in"):
        effective(vehicles.get("warthog"), toml)
    toml.write_text('[mpc]\nadaptation = "yes"\n')
    with pytest.raises(ValueError, match=r"mpc.toml \[mpc\] adaptation: must be true or false"):
        effective(vehicles.get("warthog"), toml)


def test_a_baseline_parameter_file_is_named_for_what_it_is(tmp_path: Path) -> None:
    toml = tmp_path / "stanley.toml"
    toml.write_text('controller = "stanley"\nvehicle = "gem"\n\n[params]\nk = 1.0\n')
    with pytest.raises(ValueError, match=r"stanley\.toml: this is a parameter file of the "
                       r"stanley baseline.*--params"):  # fmt: skip
        effective(vehicles.get("gem"), toml)
    toml.write_text("[params]\nk = 1.0\n")
    with pytest.raises(ValueError, match=r"stanley\.toml: .*classical baseline"):
        effective(vehicles.get("gem"), toml)


def test_controller_and_vehicle_keys_are_checked(tmp_path: Path) -> None:
    toml = tmp_path / "nnilqr.toml"
    toml.write_text('controller = "nnilqr"\nvehicle = "gem"\n[mpc]\nhorizon = 40\n')
    assert effective(vehicles.get("gem"), toml).mpc.horizon == 40
    with pytest.raises(ValueError, match=r"nnilqr\.toml: vehicle = 'gem'.*not the warthog"):
        effective(vehicles.get("warthog"), toml)


def test_docstring_example_matches_the_gem_defaults() -> None:
    import nnilqr.control_config as cc

    doc = cc.__doc__ or ""
    gem = vehicles.get("gem").default_weights
    assert "control = [" + ", ".join(f"{c:g}" for c in gem.control) + "]" in doc


def test_command_limits_tighten_the_vehicles_bounds(tmp_path: Path) -> None:
    """``[mpc] command_upper`` / ``command_lower``: the MPC's bounds are the tighter of the
    vehicle's and the file's; a bound copied at a few digits counts as the bound itself; the
    limits survive the ROS 2 parameter round trip."""
    import numpy as np

    from nnilqr.mpc import command_limits

    warthog = vehicles.get("warthog")
    spec = warthog.spec
    toml = tmp_path / "mpc.toml"
    toml.write_text(f"[mpc]\ncommand_upper = [1.0, {spec.upper[1]:.4f}]\n")
    cfg = effective(warthog, toml)
    lo, hi = command_limits(cfg.mpc, spec)
    np.testing.assert_array_equal(lo, spec.lower_array)
    np.testing.assert_array_equal(hi, [1.0, spec.upper[1]])
    again = effective(warthog, None, cfg.ros_parameters())
    assert again.mpc == cfg.mpc
    toml.write_text("[mpc]\ncommand_lower = [-0.5, -1]\ncommand_upper = [0.5, 1]\n")
    lo, hi = command_limits(effective(warthog, toml).mpc, spec)
    np.testing.assert_array_equal(lo, [-0.5, -1.0])
    np.testing.assert_array_equal(hi, [0.5, 1.0])
