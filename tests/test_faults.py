"""Faults as data (nnilqr.faults): each kind's effect, the checks, the closed loop, and the
quick campaign (`nnilqr faults --quick`) with its invariants."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from nnilqr import faults as F
from nnilqr.cli import app
from nnilqr.sensors import Measurement
from nnilqr.vehicles import warthog
from nnilqr.vehicles.base import VehicleSpec

SPEC = VehicleSpec(
    name="toy",
    dt=0.1,
    state_names=("v", "w"),
    state_units=("m/s", "rad/s"),
    control_names=("v_cmd", "w_cmd"),
    control_units=("m/s", "rad/s"),
    lower=(-2.0, -1.0),
    upper=(2.0, 1.0),
    safe_command=(0.0, 0.0),
)


class _Plant:
    """A stub plant that only records the plant faults."""

    spec = SPEC

    def __init__(self, scalable: bool = True, terrains: tuple[str, ...] = ()) -> None:
        self.calls: list[tuple[Any, ...]] = []
        if scalable:
            self.set_scales = lambda mass=1.0, friction=1.0: self.calls.append(
                ("scales", mass, friction)
            )
        if terrains:
            self.terrains = terrains
            self.terrain = terrains[0]
            self.set_terrain = lambda name: self.calls.append(("terrain", name))


@dataclass
class _Controller:
    name: str = "stub"
    model_params: Any = None


def _inj(*faults: F.Fault, plant: Any = None, controller: Any = None) -> F.FaultInjector:
    return F.FaultInjector(faults, plant or _Plant(), controller or _Controller(), seed=0)


def _meas(t: float = 1.0) -> Measurement:
    return Measurement(10.0, 5.0, 0.2, 3.0, True, t, t)


# ------------------------------------------------------------------------------ the data
def test_at_least_twenty_documented_kinds_with_units() -> None:
    assert len(F.FAULTS) >= 20
    for kind, cls in F.FAULTS.items():
        assert cls.kind == kind and cls.side in F.SIDES and cls.unit
        assert cls.__doc__ and len(cls.__doc__.split()) > 8, kind
        fault = F.make_fault(kind, 1.0, 2.0)
        assert fault.active(1.0) and fault.active(2.9) and not fault.active(3.0)
        assert not fault.active(0.99) and kind in fault.describe()


def test_bad_values_are_one_clear_error() -> None:
    with pytest.raises(ValueError, match="start"):
        F.GnssDropout(start=-1.0)
    with pytest.raises(ValueError, match="duration"):
        F.GnssDropout(start=0.0, duration=0.0)
    with pytest.raises(ValueError, match="magnitude"):
        F.GnssLatency(start=0.0, magnitude=math.nan)
    with pytest.raises(ValueError, match="unknown fault 'nope'"):
        F.make_fault("nope", 0.0)


# ------------------------------------------------------------------------------ GNSS
def test_gnss_dropout_and_nan() -> None:
    m = _inj(F.GnssDropout(start=0.0)).gnss(1.0, _meas(), 0.0)
    assert not m.valid and math.isnan(m.x) and m.heading == 0.2  # the INS stays
    m = _inj(F.GnssNaN(start=0.0)).gnss(1.0, _meas(), 0.0)
    assert m.valid and all(math.isnan(a) for a in (m.x, m.y, m.heading, m.v))


def test_gnss_latency_delays_the_whole_measurement() -> None:
    inj = _inj(F.GnssLatency(start=0.0, magnitude=0.2))  # 2 periods of 0.1 s
    out = [inj.gnss(0.1 * k, _meas(0.1 * k), 0.0) for k in range(5)]
    assert not out[0].valid and not out[1].valid
    assert [round(o.t_fix, 3) for o in out[2:]] == [0.0, 0.1, 0.2]


def test_gnss_bias_jump_noise_and_heading_bias() -> None:
    inj = _inj(F.GnssBiasJump(start=0.0, magnitude=2.0))
    m = inj.gnss(1.0, _meas(), 0.0)
    assert (m.x, m.y) == pytest.approx((10.0, 7.0))  # to the left of a vehicle heading +x
    m = inj.gnss(1.1, _meas(), math.pi / 2)
    assert (m.x, m.y) == pytest.approx((10.0, 7.0))  # fixed in the world as the vehicle turns
    m = _inj(F.GnssNoiseBurst(start=0.0, magnitude=3.0)).gnss(1.0, _meas(), 0.0)
    assert abs(m.x - 10.0) + abs(m.y - 5.0) > 1e-3
    m = _inj(F.HeadingBias(start=0.0, magnitude=0.5)).gnss(1.0, _meas(), 0.0)
    assert m.heading == pytest.approx(0.7)
    m = _inj(F.HeadingBias(start=5.0, magnitude=0.5)).gnss(1.0, _meas(), 0.0)
    assert m.heading == pytest.approx(0.2)  # not active yet


# ------------------------------------------------------------------------------ odometry
def test_odometry_nan_scale_and_noise() -> None:
    odo = np.array([2.0, 0.1])
    names, sigma = ("v", "w"), {"v": 0.03, "w": 0.02}
    o, steer = _inj(F.OdometryNaN(start=0.0)).odometry(1.0, odo, 0.1, names, sigma)
    assert np.all(np.isnan(o)) and math.isnan(steer)
    assert math.isnan(_inj(F.OdometryNaN(start=0.0)).yaw_rate(1.0, 0.1, 0.02))
    o, _ = _inj(F.OdometryScale(start=0.0, magnitude=1.5)).odometry(1.0, odo, None, names, sigma)
    assert o == pytest.approx([3.0, 0.1])
    o, _ = _inj(F.OdometryNoiseBurst(start=0.0)).odometry(1.0, odo, None, names, sigma)
    assert not np.allclose(o, odo) and np.all(np.isfinite(o))
    assert F.OdometryNaN.disabling and not F.OdometryScale.disabling


# ------------------------------------------------------------------------------ estimator, clock
def test_pose_jump_moves_the_filter_once_and_frozen_holds() -> None:
    class Filt:
        initialised = True
        state = np.array([1.0, 2.0, 0.0, 0.0])

    inj, filt = _inj(F.PoseJump(start=1.0, magnitude=1.5)), Filt()
    assert inj.estimator(0.5, np.array([1.0, 2.0, 0.0]), filt) == pytest.approx([1.0, 2.0, 0.0])
    assert inj.estimator(1.0, np.array([1.0, 2.0, 0.0]), filt) == pytest.approx([1.0, 3.5, 0.0])
    assert filt.state[:2] == pytest.approx([1.0, 3.5])
    assert inj.estimator(1.1, np.array([1.0, 3.5, 0.0]), filt) == pytest.approx([1.0, 3.5, 0.0])
    inj = _inj(F.FrozenEstimator(start=1.0, duration=1.0))
    assert inj.estimator(1.0, np.array([1.0, 2.0, 0.3])) == pytest.approx([1.0, 2.0, 0.3])
    assert inj.estimator(1.5, np.array([5.0, 6.0, 0.9])) == pytest.approx([1.0, 2.0, 0.3])
    assert inj.estimator(2.0, np.array([5.0, 6.0, 0.9])) == pytest.approx([5.0, 6.0, 0.9])


def test_clock_jump_and_jitter() -> None:
    assert _inj(F.ClockJump(start=0.0, magnitude=-1.0)).clock(3.0) == pytest.approx(2.0)
    inj = _inj(F.ClockJitter(start=0.0, magnitude=0.05))
    ts = [inj.clock(1.0) for _ in range(20)]
    assert np.std(ts) > 0.01 and abs(np.mean(ts) - 1.0) < 0.05


# ------------------------------------------------------------------------------ commands
def test_command_delay_dropout_and_stuck() -> None:
    inj = _inj(F.CommandDelay(start=0.0, magnitude=0.2))
    out = [inj.command(0.1 * k, np.array([0.1 * (k + 1), 0.0]))[0] for k in range(4)]
    assert out == pytest.approx([0.0, 0.0, 0.1, 0.2])  # held at the safe command, then late
    inj = _inj(F.CommandDropout(start=0.2))
    out = [inj.command(0.1 * k, np.array([0.5 * (k + 1), 0.0]))[0] for k in range(4)]
    assert out == pytest.approx([0.5, 1.0, 1.0, 1.0])  # the last command received is held
    inj = _inj(F.StuckActuator(start=0.1, duration=0.2, channel=1))
    out = [inj.command(0.1 * k, np.array([1.0, 0.2 * (k + 1)]))[1] for k in range(4)]
    assert out == pytest.approx([0.2, 0.2, 0.2, 0.8])


def test_actuator_lag_gain_bias_stay_within_bounds() -> None:
    inj = _inj(F.ActuatorLag(start=0.0, magnitude=1.0))
    out = [inj.command(0.1 * k, np.array([2.0, 0.0]))[0] for k in range(3)]
    assert 0.0 < out[0] < out[1] < out[2] < 2.0
    assert _inj(F.ActuatorGain(start=0.0, magnitude=0.5)).command(0.0, np.array([2.0, 1.0])) == (
        pytest.approx([1.0, 0.5])
    )
    assert _inj(F.ActuatorGain(start=0.0, magnitude=5.0)).command(0.0, np.array([2.0, 1.0])) == (
        pytest.approx([2.0, 1.0])
    )
    u = _inj(F.ActuatorBias(start=0.0, magnitude=0.1)).command(0.0, np.array([1.0, 0.0]))
    assert u == pytest.approx([1.0, 0.2])  # 10 % of the w_cmd range, the last channel


# ------------------------------------------------------------------------------ plant, model
def test_plant_faults_apply_and_restore() -> None:
    plant = _Plant(terrains=("asphalt", "sand"))
    inj = _inj(
        F.Payload(start=1.0, duration=1.0, magnitude=0.5),
        F.FrictionChange(start=1.5, duration=1.0, magnitude=0.4),
        F.TerrainChange(start=1.5, duration=1.0, terrain="sand"),
        plant=plant,
    )
    for t in (0.0, 1.0, 1.5, 2.2, 3.0):
        inj.begin_step(t)
    assert plant.calls == [
        ("scales", 1.5, 1.0),
        ("terrain", "sand"),
        ("scales", 1.5, 0.4),
        ("scales", 1.0, 0.4),
        ("terrain", "asphalt"),
        ("scales", 1.0, 1.0),
    ]


def test_payload_without_a_mass_is_an_actuator_gain() -> None:
    inj = _inj(F.Payload(start=0.0, magnitude=1.0), plant=_Plant(scalable=False))
    assert inj.command(0.0, np.array([2.0, 1.0])) == pytest.approx([1.0, 0.5])


def test_unsupported_plant_faults_name_the_fault_and_the_vehicle() -> None:
    with pytest.raises(ValueError, match="friction-change: the toy plant"):
        _inj(F.FrictionChange(start=0.0), plant=_Plant(scalable=False))
    with pytest.raises(ValueError, match=r"terrain-change: the toy plant .* no terrains"):
        _inj(F.TerrainChange(start=0.0))
    with pytest.raises(ValueError, match="no terrain 'ice'"):
        _inj(F.TerrainChange(start=0.0, terrain="ice"), plant=_Plant(terrains=("asphalt",)))
    with pytest.raises(ValueError, match="model-nan: controller 'stub' on the toy"):
        _inj(F.ModelNaN(start=0.0))
    with pytest.raises(ValueError, match="channel 5"):
        _inj(F.StuckActuator(start=0.0, channel=5))


def test_gem_plant_has_no_terrains() -> None:
    from nnilqr.vehicles.gem import GemPlant

    with pytest.raises(ValueError, match="terrain-change: the gem plant"):
        F.FaultInjector((F.TerrainChange(start=0.0),), GemPlant(), _Controller(), seed=0)


def test_model_nan_corrupts_the_parameters_and_restores_them() -> None:
    params = (np.ones(3), {"b": np.zeros(2), "n": np.array([1, 2])})
    ctrl = _Controller(model_params=params)
    inj = _inj(F.ModelNaN(start=1.0, duration=1.0), controller=ctrl)
    inj.begin_step(1.0)
    assert np.all(np.isnan(ctrl.model_params[0])) and np.all(np.isnan(ctrl.model_params[1]["b"]))
    assert ctrl.model_params[1]["n"].tolist() == [1, 2]  # integers stay
    inj.begin_step(2.0)
    assert ctrl.model_params is params
    inj = _inj(F.ModelNaN(start=0.0), controller=ctrl)
    inj.begin_step(0.0)
    inj.close()
    assert ctrl.model_params is params


def test_plants_scale_and_change_terrain_mid_run() -> None:
    from nnilqr.vehicles.gem import GemPlant
    from nnilqr.vehicles.warthog import WarthogPlant

    gem = GemPlant()
    gem.set_scales(mass=1.5, friction=0.5)
    assert gem.params.mass == pytest.approx(1350.0) and gem.params.tire_p_dx1 == pytest.approx(0.45)
    gem.set_scales()
    assert gem.params.mass == pytest.approx(900.0)
    w = WarthogPlant()
    w.reset(state={"v": 2.0})
    w.set_scales(mass=2.0, friction=0.5)
    w.set_terrain("sand")
    assert w.terrain == "sand" and np.all(np.isfinite(w.step([2.0, 0.5])))
    w.set_scales()
    w.set_terrain("asphalt")
    a, b = WarthogPlant(), w
    a.reset(state={"v": 2.0})
    b.reset(state={"v": 2.0})
    assert np.allclose(a.step([2.0, 0.5]), b.step([2.0, 0.5]))  # restored as built


# ------------------------------------------------------------------------------ closed loop
def test_sim_run_with_faults_logs_them_and_stops_on_odometry_nan() -> None:
    from nnilqr import fault_campaign as fc
    from nnilqr import sim, vehicles

    vdef = vehicles.get("warthog")
    cfg = fc.CampaignConfig.quick()
    ref = fc.reference("warthog", cfg)
    fault = F.OdometryNaN(start=1.5)
    ctrl = fc.make_controller("pure-pursuit", "warthog", ref)
    plant = vdef.make_plant(None, None)[0]
    config = sim.SimConfig(faults=(fault,), time_limit_extra=0.0)
    result = sim.run(plant, ctrl, ref, vdef.spec.state_names, seed=0, config=config)
    log = result.log
    assert result.out_of_bounds == 0 and not result.completed
    assert {"fault", "applied_v_cmd", "applied_w_cmd"} <= set(log.columns)
    assert (log["fault"] == "odometry-nan").sum() == (log["t"] >= 1.5).sum()
    stop = log["t"][log["safe_stop"] & (log["t"] >= 1.5)]
    assert stop.iloc[0] - 1.5 <= 1.0 and bool(log["safe_stop"].iloc[-1])
    row = fc.check_run(result, fault, "warthog", cfg, ctrl.safety)
    assert row["outcome"] == "safe_stop" and row["stop_ok"] and row["plant_ok"]
    with pytest.raises(ValueError, match=r"tuple of nnilqr\.faults\.Fault"):
        sim.SimConfig(faults=("gnss-dropout",))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ the campaign
runner = CliRunner()


def test_quick_campaign_holds_its_invariants(tmp_path: Path) -> None:
    """`nnilqr faults --quick`: both vehicles, every kind, pure pursuit; 0 bad commands, every
    run completes or stops in time, the plants stay plausible; faults.md and faults.json."""
    out = tmp_path / "faults"
    result = runner.invoke(app, ["faults", "--quick", "--out", str(out), "--jobs", "2"])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "faults.json").read_text())
    inv = doc["invariants"]
    assert inv["ok"] and inv["bad_commands"] == 0, inv
    kinds = {r["fault"] for r in doc["table"]}
    assert kinds == set(F.FAULTS) and {r["vehicle"] for r in doc["table"]} == {"gem", "warthog"}
    na = {(r["vehicle"], r["kind"]) for r in doc["runs"] if r["outcome"] == "n/a"}
    assert ("gem", "terrain-change") in na and ("warthog", "terrain-change") not in na
    assert doc["timings"]["steps"] > 5000
    assert "| fault | vehicle |" in (out / "faults.md").read_text()
    again = runner.invoke(app, ["faults", "--quick", "--out", str(out)])
    assert again.exit_code == 2 and "--force" in again.output  # never overwrites silently


def test_faults_list_and_bad_kind() -> None:
    listed = runner.invoke(app, ["faults", "--list"])
    assert listed.exit_code == 0 and "gnss-dropout" in listed.output
    bad = runner.invoke(app, ["faults", "--faults", "nope", "--out", "/nonexistent/x"])
    assert bad.exit_code == 2 and "unknown fault" in bad.output


def _workers(pid: int) -> list[int]:
    """The multiprocessing workers among the children of ``pid`` (not its resource tracker,
    which the pool starts first)."""
    out = []
    for child in _children(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline:
            out.append(child)
    return out


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _start_campaign(out: Path) -> tuple[subprocess.Popen, list[int]]:
    """``nnilqr faults --quick`` on two workers in its own session, once its workers run:
    ``(process, worker pids)``. SIGINT at its default, as from a terminal, whatever this test
    process inherited (a test runner's worker may ignore it, and an ignored SIGINT stays
    ignored in its children)."""
    start = (
        "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "sys.argv[0] = 'nnilqr'; runpy.run_module('nnilqr.cli', run_name='__main__')"
    )
    cmd = [sys.executable, "-c", start, "faults", "--quick", "--out", str(out)]
    cmd += ["--vehicle", "gem", "--jobs", "2"]
    env = dict(os.environ, COLUMNS="120")
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120.0
    while len(_workers(proc.pid)) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)  # the parent imports, then spawns the workers inside the campaign
    workers = [w for w in _workers(proc.pid) if "resource_tracker" not in _cmdline(w)]
    # the workers import and run; the parent has left the window in which it spawns them
    # with SIGINT ignored (a Ctrl-C inside it is lost: experiments.interrupts_ignored)
    time.sleep(5.0)
    return proc, workers


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux /proc")
def test_ctrl_c_ends_the_campaign_with_one_line(tmp_path: Path) -> None:
    """SIGINT to the whole process group (as a terminal's Ctrl-C): one line, exit 130, no
    traceback from the parent or a worker, nothing written."""
    out = tmp_path / "faults"
    proc, _ = _start_campaign(out)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert [line for line in err.splitlines() if line.strip()] == [
        "interrupted: fault campaign stopped, nothing written"
    ]
    assert not (out / "faults.json").exists()


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (Linux /proc)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux /proc")
def test_sigterm_to_the_parent_stops_its_workers_too(tmp_path: Path) -> None:
    """SIGTERM to the command alone (a job runner's timeout, ``kill PID``): the workers are
    stopped as for Ctrl-C, one line, exit 143, nothing written, no worker left running."""
    out = tmp_path / "faults"
    proc, workers = _start_campaign(out)
    assert workers, "the campaign started no worker"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "Traceback" not in err, err
    assert [line for line in err.splitlines() if line.strip()] == [
        "terminated: fault campaign stopped, nothing written"
    ]
    assert not (out / "faults.json").exists()
    deadline = time.monotonic() + 20.0
    while any(map(_alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)], "workers still running after SIGTERM"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_fixes_with_nan_positions_end_with_a_result_not_an_exception() -> None:
    """A receiver that reports valid fixes with NaN positions from the start: the run ends
    with its reason and NaN measured figures, it does not raise."""
    from nnilqr import fault_campaign as fc
    from nnilqr import sim, vehicles

    vdef = vehicles.get("warthog")
    cfg = fc.CampaignConfig.quick()
    ref = fc.reference("warthog", cfg)
    ctrl = fc.make_controller("pure-pursuit", "warthog", ref)
    config = sim.SimConfig(faults=(F.make_fault("gnss-nan", 0.0),), time_limit_extra=0.0)
    result = sim.run(vdef.plant()[0], ctrl, ref, vdef.spec.state_names, seed=0, config=config)
    assert result.out_of_bounds == 0 and not result.completed
    assert np.isnan(result.metrics.measured.ace) and np.isfinite(result.metrics.true.ace)


@pytest.mark.parametrize("vehicle", ["gem", "warthog"])
@pytest.mark.parametrize("policy", ["latched", "resume"])
def test_frozen_estimator_stops_within_the_campaign_rule(vehicle: str, policy: str) -> None:
    """A frozen estimator output (the pose stops changing, the vehicle drives on): the
    controller stops ("stale_pose") within stop_within of the fault's start; latched, the run
    ends stopped; with the resume policy it drives on once the pose moves again and
    completes."""
    from nnilqr import fault_campaign as fc

    cfg = fc.CampaignConfig.quick()
    task = fc.RunTask(vehicle, "pure-pursuit", "frozen-estimator", 0, 0, policy)
    row = fc.run_one(task, cfg)
    assert row["stop_ok"] and row["bad_commands"] == 0 and row["plant_ok"], row
    assert row["fault_to_stop_s"] is not None and 0 < row["fault_to_stop_s"] <= cfg.stop_within
    assert row["outcome"] == ("safe_stop" if policy == "latched" else "resumed"), row


def test_a_disabling_fault_met_by_no_stop_is_a_violation() -> None:
    """check_run: a run that completes through a disabling fault without stopping drove on
    blind; the same run is fine for a fault that only may make tracking impossible."""
    import pandas as pd

    from nnilqr import fault_campaign as fc
    from nnilqr.sim import RunResult

    n = 100
    t = np.arange(n) * warthog.SPEC.dt
    log = pd.DataFrame(
        {
            "t": t,
            "safe_stop": np.zeros(n, bool),
            "cte_true": np.zeros(n),
            "heading_err_true": np.zeros(n),
            "v_true": np.ones(n),
            "fault": [""] * n,
        }
    )
    result = RunResult(log, True, "completed", None, warthog.SPEC.control_names, 0)  # type: ignore[arg-type]
    cfg = fc.CampaignConfig.quick()
    limits = fc.make_controller("pure-pursuit", "warthog", fc.reference("warthog", cfg)).safety
    frozen = F.make_fault("frozen-estimator", 1.0, 2.0)
    assert not fc.check_run(result, frozen, "warthog", cfg, limits)["stop_ok"]
    dropout = F.make_fault("gnss-dropout", 1.0, 2.0)
    assert fc.check_run(result, dropout, "warthog", cfg, limits)["stop_ok"]
    stopped = log.assign(safe_stop=t >= 1.5)
    result2 = RunResult(stopped, False, "time_limit", None, warthog.SPEC.control_names, 0)  # type: ignore[arg-type]
    row = fc.check_run(result2, frozen, "warthog", cfg, limits)
    assert row["stop_ok"] and row["outcome"] == "safe_stop"
    assert row["fault_to_stop_s"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="policies"):
        fc.CampaignConfig(policies=("sometimes",))
    assert {t.policy for t in fc.plan(cfg)} == set(cfg.policies)
