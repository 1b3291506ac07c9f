"""A vehicle's ROS 2 topics from its definition (no ROS needed): the built-in vehicles keep
their topics, a vehicle file gets one per command and state, the control loop observes every
state of the model, and a bag recorded on those topics trains a model without --map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nnilqr import vehicles
from nnilqr.cli import app
from nnilqr.mpc import Observation, StepRecord
from nnilqr.ros2.core import ControlLoop, LoopConfig
from nnilqr.ros2.topics import vehicle_topics

IAC = str(vehicles.EXAMPLES_DIR / "iac.toml")
RC = str(vehicles.EXAMPLES_DIR / "rc_car.toml")


def test_the_built_in_vehicles_keep_their_topics() -> None:
    gem = vehicle_topics(vehicles.get("gem"))
    assert not gem.twist and gem.steered
    assert [(c.name, c.param, c.default) for c in gem.commands] == [
        ("throttle", "throttle_topic", "/nnilqr/accel_cmd"),
        ("brake", "brake_topic", "/nnilqr/brake_cmd"),
        ("steer_rate_cmd", "steer_rate_cmd_topic", "/nnilqr/steer_rate_cmd"),
    ]
    assert gem.steering == {
        "steer": ("steer_topic", "/steering_angle"),
        "steer_rate": ("steer_rate_topic", "/steering_rate"),
    }
    assert gem.bag_mapping() == {
        "steer": "/steering_angle", "steer_rate": "/steering_rate",
        "throttle": "/nnilqr/accel_cmd", "brake": "/nnilqr/brake_cmd",
        "steer_rate_cmd": "/nnilqr/steer_rate_cmd",
    }  # fmt: skip
    warthog = vehicle_topics(vehicles.get("warthog"))
    assert warthog.twist and not warthog.commands and not warthog.steered
    assert warthog.bag_mapping() == {}, "odometry and /cmd_vel are read without a mapping"
    assert warthog.record()["/cmd_vel"] == "geometry_msgs/msg/Twist"
    assert "/nnilqr/accel_cmd" in gem.record() and "/cmd_vel" not in gem.record()


def test_a_vehicle_file_gets_a_topic_per_command_and_state() -> None:
    iac = vehicle_topics(vehicles.get(IAC))
    assert not iac.twist and not iac.steered, "its steering angle is a command, not a state"
    assert [(c.name, c.default, c.unit) for c in iac.commands] == [
        ("throttle", "/nnilqr/accel_cmd", "1"),
        ("brake_pressure", "/nnilqr/brake_pressure_cmd", "kPa"),
        ("steer", "/nnilqr/steer_cmd", "rad"),
    ]
    assert iac.commands[2].param == "steer_cmd_topic", "not the steering report's steer_topic"
    assert iac.odometry == {
        "v": "twist.twist.linear.x", "vy": "twist.twist.linear.y", "w": "twist.twist.angular.z"
    }  # fmt: skip
    assert iac.bag_mapping()["vy"] == "/odom:twist.twist.linear.y"
    rec = iac.record()
    assert all(rec[c.default] == "std_msgs/msg/Float64" for c in iac.commands)
    rc = vehicle_topics(vehicles.get(RC))
    assert rc.steered and [c.name for c in rc.commands] == ["throttle", "brake", "steer_rate_cmd"]


def test_a_state_no_topic_measures_is_named() -> None:
    from types import SimpleNamespace

    spec = vehicles.get("warthog").spec
    odd = SimpleNamespace(
        spec=SimpleNamespace(
            name="hover", state_names=("v", "lift"), control_names=spec.control_names,
            control_units=spec.control_units,
        ),
        command_interface="twist",
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"hover: the ROS 2 nodes measure v, vy, w, steer, "
                       r"steer_rate; the model's state 'lift' has no topic"):  # fmt: skip
        vehicle_topics(odd)


class _Recording:
    """A controller double that keeps the observations it is given."""

    def __init__(self, vehicle: str) -> None:
        self.spec = vehicles.get(vehicle).spec
        self.name = "recording"
        self.observations: list[Observation] = []

    def reset(self) -> None:
        pass

    def step(self, obs: Observation) -> tuple[np.ndarray, StepRecord]:
        self.observations.append(obs)
        rec = StepRecord("converged", 1, 0.0, 0.1, False, False, 0.0, 0.1, 0.0, 1.0)
        return np.asarray(self.spec.safe_command, float), rec


@pytest.mark.parametrize(
    ("vehicle", "want", "steer"),
    [(IAC, [12.0, 0.4, 0.1], None), ("gem", [12.0, -0.05], 0.02), ("warthog", [12.0, 0.1], None)],
)
def test_the_control_loop_observes_every_state_of_the_model(
    vehicle: str, want: list[float], steer: float | None
) -> None:
    ctl = _Recording(vehicle)
    loop = ControlLoop(ctl, LoopConfig())
    loop.on_odometry(0.0, 1.0, 2.0, 0.3, 12.0, 0.1, vy=0.4)
    loop.on_steering(angle=0.02, rate=-0.05)
    loop.solve(0.01)
    obs = ctl.observations[-1]
    np.testing.assert_allclose(obs.model_state, want)
    assert obs.steer == steer


def _bag(path: Path, vehicle: str, seconds: float = 40.0) -> Path:
    """A recording on ``vehicle``'s default topics, as ``nnilqr ros2 record --vehicle`` makes
    it: odometry at the vehicle's rate and every command and steering topic beside it."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    vdef = vehicles.get(vehicle)
    topics = vehicle_topics(vdef)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    V3, Q, P = (
        T["geometry_msgs/msg/Vector3"],
        T["geometry_msgs/msg/Quaternion"],
        T["geometry_msgs/msg/Point"],
    )
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    rng = np.random.default_rng(0)
    dt = vdef.spec.dt
    n = int(seconds / dt)
    lo, hi = vdef.spec.lower_array, vdef.spec.upper_array
    u = np.clip(np.cumsum(rng.normal(0.0, 0.05, (n, len(lo))), axis=0), lo, hi)
    v = np.clip(2.0 + np.cumsum(rng.normal(0.0, 0.02, n)), 0.5, None)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        f64 = {
            name: writer.add_connection(topic, "std_msgs/msg/Float64", typestore=ts)
            for name, topic in [
                *((c.name, c.default) for c in topics.commands),
                *((k, tp) for k, (_, tp) in topics.steering.items()),
            ]
        }
        for k in range(n):
            t = 1000.0 + k * dt
            ns = round(t * 1e9)
            stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            twist = T["geometry_msgs/msg/Twist"](
                linear=V3(x=float(v[k]), y=0.05 * np.sin(k * dt), z=0.0),
                angular=V3(x=0.0, y=0.0, z=0.1 * np.cos(k * dt)),
            )
            pose = T["geometry_msgs/msg/Pose"](
                position=P(x=float(k * dt * 2.0), y=0.0, z=0.0), orientation=Q(x=0, y=0, z=0, w=1)
            )
            msg = T["nav_msgs/msg/Odometry"](
                header=Header(stamp=stamp, frame_id="map"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=twist, covariance=np.zeros(36)
                ),
            )  # fmt: skip
            writer.write(c_odom, ns, ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))
            values = {c.name: u[k, i] for i, c in enumerate(topics.commands)}
            values.update(steer=0.01 * np.sin(k * dt), steer_rate=0.01 * np.cos(k * dt))
            for name, conn in f64.items():
                data = T["std_msgs/msg/Float64"](data=float(values[name]))
                writer.write(conn, ns, ts.serialize_cdr(data, "std_msgs/msg/Float64"))
    return path


@pytest.mark.parametrize("vehicle", ["gem", IAC])
def test_a_bag_on_the_vehicles_topics_trains_without_a_map(tmp_path: Path, vehicle: str) -> None:
    bag = _bag(tmp_path / "run_bag", vehicle)
    out = tmp_path / "model.npz"
    res = CliRunner().invoke(
        app, ["train", "--vehicle", vehicle, "--data", str(bag), "--epochs", "1", "--quiet",
              "--out", str(out)]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert out.exists()


def test_the_topics_command_lists_a_vehicles_topics_with_units_and_parameters() -> None:
    res = CliRunner().invoke(app, ["ros2", "topics", "--vehicle", IAC])
    assert res.exit_code == 0, res.output
    rows = [" ".join(line.split()) for line in res.output.splitlines()]
    assert any("/nnilqr/brake_pressure_cmd" in r and "kPa" in r and "brake_pressure_cmd_topic" in r
               for r in rows)  # fmt: skip
    assert any("vy (twist.twist.linear.y)" in r for r in rows)
    res = CliRunner().invoke(app, ["ros2", "topics", "--vehicle", "warthog"])
    assert res.exit_code == 0 and "/cmd_vel" in res.output and "/steering" not in res.output
    res = CliRunner().invoke(app, ["ros2", "topics", "--vehicle", "no_such_car"])
    assert res.exit_code == 2
