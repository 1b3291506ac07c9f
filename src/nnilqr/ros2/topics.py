"""The ROS 2 topics of a vehicle, from its definition alone (no ROS import).

The control node, the sim node, the recorder and the reading of a recorded bag all take their
topic names from :func:`vehicle_topics`, so that a vehicle defined in a file runs through ROS 2
as the built-in ones do:

- measured states, from ``nav_msgs/Odometry`` on ``/odom``: ``v`` (``twist.linear.x``, m/s),
  ``vy`` (``twist.linear.y``, m/s, the lateral speed of a car at the limit of grip) and ``w``
  (``twist.angular.z``, rad/s); a steered car's road-wheel angle ``steer`` (rad) and rate
  ``steer_rate`` (rad/s) on two ``std_msgs/Float64`` topics, ``/steering_angle`` and
  ``/steering_rate`` (:data:`STEERING`).
- commands: a vehicle that takes a twist, ``geometry_msgs/Twist`` on ``/cmd_vel``; any other,
  one ``std_msgs/Float64`` topic per command, in the units of its vehicle file. The GEM's keep
  their names (``/nnilqr/accel_cmd``, ``/nnilqr/brake_cmd``, ``/nnilqr/steer_rate_cmd``,
  ROS parameters ``throttle_topic``, ``brake_topic``, ``steer_rate_cmd_topic``); another command
  ``c`` is ``/nnilqr/c`` when its name ends in ``_cmd``, else ``/nnilqr/c_cmd``, its parameter
  that name's last part plus ``_topic`` (``steer`` -> ``/nnilqr/steer_cmd``, ``steer_cmd_topic``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = [
    "ODOMETRY", "STEERING", "CommandTopic", "VehicleTopics", "state_sources", "vehicle_topics",
]  # fmt: skip

#: states measured by odometry: name -> the ``nav_msgs/Odometry`` field
ODOMETRY: dict[str, str] = {
    "v": "twist.twist.linear.x",
    "vy": "twist.twist.linear.y",
    "w": "twist.twist.angular.z",
}

#: a steered car's steering report: name -> (ROS parameter of the topic, default topic)
STEERING: dict[str, tuple[str, str]] = {
    "steer": ("steer_topic", "/steering_angle"),
    "steer_rate": ("steer_rate_topic", "/steering_rate"),
}

#: commands whose topic names are fixed by the GEM's PACMod relay (module docstring)
_NAMED: dict[str, tuple[str, str]] = {
    "throttle": ("throttle_topic", "/nnilqr/accel_cmd"),
    "brake": ("brake_topic", "/nnilqr/brake_cmd"),
    "steer_rate_cmd": ("steer_rate_cmd_topic", "/nnilqr/steer_rate_cmd"),
}


@dataclass(frozen=True)
class CommandTopic:
    """One command's ``std_msgs/Float64`` topic.

    Attributes:
        name: the command (``VehicleSpec.control_names`` entry).
        param: the ROS parameter that renames the topic.
        default: the topic's default name.
        unit: the command's unit (its vehicle file's).
    """

    name: str
    param: str
    default: str
    unit: str


@dataclass(frozen=True)
class VehicleTopics:
    """Where a vehicle's measurements and commands travel (module docstring).

    Attributes:
        twist: the vehicle takes a ``geometry_msgs/Twist`` on ``/cmd_vel``.
        commands: ``[m]`` the Float64 command topics (empty for a twist).
        odometry: the model's states read from odometry, in state order, ``name -> field``.
        steering: the steering topics, ``name -> (param, default)``: ``steer`` when the
            controller needs the road-wheel angle (a steered car: ``steer_rate`` among the
            states), and ``steer_rate`` when it is a state.
    """

    twist: bool
    commands: tuple[CommandTopic, ...]
    odometry: dict[str, str]
    steering: dict[str, tuple[str, str]]

    @property
    def steered(self) -> bool:
        """The controller needs the steering report (the road-wheel angle)."""
        return "steer" in self.steering

    def record(self) -> dict[str, str]:
        """The topics a run is recorded with: ``topic -> message type`` (rosbags' names)."""
        out = {
            "/odom": "nav_msgs/msg/Odometry",
            "/ground_truth/odom": "nav_msgs/msg/Odometry",
            "/fix": "sensor_msgs/msg/NavSatFix",
        }
        out.update({topic: "std_msgs/msg/Float64" for _, topic in self.steering.values()})
        if self.twist:
            out["/cmd_vel"] = "geometry_msgs/msg/Twist"
        out.update({c.default: "std_msgs/msg/Float64" for c in self.commands})
        out["/diagnostics"] = "diagnostic_msgs/msg/DiagnosticArray"
        return out

    def bag_mapping(self) -> dict[str, str]:
        """``mapping`` of ``logs.read_log(format="ros-bag")`` for a recording with the default
        topics: the channels beyond what the bag reader takes from odometry and a twist
        (``v, w, x, y, heading, v_cmd, w_cmd``), ``channel -> "topic[:field]"``."""
        out = {n: f"/odom:{f}" for n, f in self.odometry.items() if n not in ("v", "w")}
        out.update({n: topic for n, (_, topic) in self.steering.items()})
        out.update({c.name: c.default for c in self.commands})
        return out


def _command(name: str, unit: str) -> CommandTopic:
    if name in _NAMED:
        param, default = _NAMED[name]
    else:
        base = name if name.endswith("_cmd") else f"{name}_cmd"
        param, default = f"{base}_topic", f"/nnilqr/{base}"
    return CommandTopic(name, param, default, unit)


def state_sources(spec: Any) -> tuple[dict[str, str], dict[str, tuple[str, str]]]:
    """Where each state of ``spec`` (a ``VehicleSpec``) is measured: ``(odometry, steering)``
    as in :class:`VehicleTopics`.

    Raises:
        ValueError: a state that no topic measures (naming it and those that are measured).
    """
    odometry: dict[str, str] = {}
    steering: dict[str, tuple[str, str]] = {}
    for name in spec.state_names:
        if name in ODOMETRY:
            odometry[name] = ODOMETRY[name]
        elif name in STEERING:
            steering[name] = STEERING[name]
        else:
            known = ", ".join([*ODOMETRY, *STEERING])
            raise ValueError(
                f"{spec.name}: the ROS 2 nodes measure {known}; the model's state {name!r} "
                f"has no topic"
            )
    if "steer_rate" in steering:  # a steered car: its problem needs the road-wheel angle too
        steering = {"steer": STEERING["steer"], **steering}
    return odometry, steering


def vehicle_topics(vdef: Any) -> VehicleTopics:
    """The topics of ``vdef`` (a :class:`~nnilqr.vehicles.definition.VehicleDef`).

    Raises:
        ValueError: a state of the vehicle's model that no topic measures (naming it and the
            states that are measured), or a twist vehicle whose commands are not two.
    """
    spec = vdef.spec
    twist = vdef.command_interface == "twist"
    if twist and len(spec.control_names) != 2:
        raise ValueError(
            f"{spec.name}: a twist vehicle takes two commands (speed, yaw rate), "
            f"not {spec.control_names}"
        )
    odometry, steering = state_sources(spec)
    commands = (
        ()
        if twist
        else tuple(
            _command(n, u) for n, u in zip(spec.control_names, spec.control_units, strict=True)
        )
    )
    params = [c.param for c in commands] + [p for p, _ in steering.values()]
    topics = [c.default for c in commands] + [t for _, t in steering.values()]
    if len(set(params)) != len(params) or len(set(topics)) != len(topics):
        raise ValueError(f"{spec.name}: two of its commands would share a topic: {topics}")
    return VehicleTopics(twist, commands, odometry, steering)
