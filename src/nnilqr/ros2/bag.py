"""Record topics to a ROS 2 bag (MCAP) with rosbags: ``python -m nnilqr.ros2.bag``.

``python -m nnilqr.ros2.bag --out DIR (--vehicle V | --topic NAME=pkg/msg/Type ...)``

The recorder subscribes to each topic in raw (serialized CDR) form and writes the bytes as they
arrive, stamped with the receive time on the node's clock (wall time, or ``/clock`` with
``use_sim_time:=true``), into a rosbag2 folder (``metadata.yaml`` plus
one ``.mcap`` file) through :class:`rosbags.rosbag2.Writer`; the message definitions come from
rosbags' Kilted typestore. ``nnilqr.logs.read_log(DIR, format="ros-bag")`` reads it back into a
``Log`` (odometry -> ``v, w, x, y, heading``, ``/cmd_vel`` -> ``v_cmd, w_cmd``; every other
channel of the vehicle through ``mapping``, :meth:`nnilqr.ros2.topics.VehicleTopics.bag_mapping`,
which ``nnilqr train --vehicle V`` applies itself), so a recording trains a model unchanged.
``--vehicle`` records the vehicle's topics (:meth:`~nnilqr.ros2.topics.VehicleTopics.record`).

With ``twist_stamped:=true`` (the control and sim nodes' parameter of that name) the twist
topics are recorded as ``geometry_msgs/TwistStamped``.

On simulated time the node's clock reads 0 until its first ``/clock`` message; messages that
arrive before it are held and written stamped with the first clock reading (in their order of
arrival), so that a bag on simulated time never has messages at 0 before its clock starts
(rosbag2's recorder drops them instead). The closing line counts them. Past :data:`HOLD_S`
without a ``/clock`` (``use_sim_time`` set and no clock publisher) the recorder warns and
writes at stamp 0 until the clock starts, so nothing waits in memory.

The bag is finalised (metadata written) when the node is interrupted (SIGINT / SIGTERM).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: s: on simulated time, how long messages are held for the first ``/clock`` (module docstring)
HOLD_S = 5.0

#: the message type of the twist topics with ``twist_stamped:=true``
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"


def parse_topic(spec: str) -> tuple[str, str]:
    """``"NAME=pkg/msg/Type"`` -> ``(NAME, "pkg/msg/Type")``; ValueError naming the spec."""
    name, sep, kind = spec.partition("=")
    parts = kind.split("/")
    if not sep or not name.startswith("/") or len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"--topic {spec!r}: expected /name=pkg/msg/Type")
    return name, kind


def parser() -> argparse.ArgumentParser:
    """The command-line options of the recorder."""
    p = argparse.ArgumentParser(
        prog="nnilqr ros2 record",
        description="Record ROS 2 topics to an MCAP bag with rosbags; Ctrl-C (SIGINT) or "
        "SIGTERM finalises it. With --ros-args -p use_sim_time:=true messages are stamped on "
        "/clock (those before its first message held for it, up to 5 s).",
    )
    p.add_argument("--out", type=Path, required=True, help="bag folder to create (must not exist)")
    p.add_argument("--vehicle", help="record the topic set of this vehicle (a name or a PATH.toml)")
    p.add_argument("--topic", action="append", default=[], help="/name=pkg/msg/Type (repeat)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Record until interrupted; returns the exit code."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from nnilqr.ros2.qos import declare_qos
    from nnilqr.ros2.spin import spin

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(remove_ros_args(args=["prog", *argv])[1:])
    topics: dict[str, str] = {}
    if args.vehicle:
        from nnilqr import vehicles
        from nnilqr.ros2.topics import vehicle_topics

        try:
            topics = vehicle_topics(vehicles.get(args.vehicle)).record()
        except (KeyError, ValueError, FileNotFoundError) as err:
            parser().error(f"--vehicle {args.vehicle}: {err}")
    topics.update(parse_topic(s) for s in args.topic)
    if not topics:
        parser().error("give --vehicle or at least one --topic")
    if args.out.exists():
        parser().error(f"--out {args.out} exists; rosbags writes a new folder")
    store = get_typestore(Stores.ROS2_KILTED)
    rclpy.init(args=["prog", *argv])
    node = Node("nnilqr_bag")
    writer = Writer(args.out, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    counts = dict.fromkeys(topics, 0)
    before_clock = 0  # messages received before the first /clock
    at_zero = 0  # of them, written at stamp 0 (no /clock within HOLD_S)
    held: list[tuple[Any, bytes, str]] = []  # waiting for the first /clock
    first_held = math.inf  # monotonic time of the first held message

    def flush(stamp: int) -> None:
        """Write the held messages, in their order of arrival, at ``stamp`` ns."""
        for h_conn, h_data, h_name in held:
            writer.write(h_conn, stamp, h_data)
            counts[h_name] += 1
        held.clear()

    try:
        qos = declare_qos(node)
        if bool(node.declare_parameter("twist_stamped", False).value):
            topics = {
                n: TWIST_STAMPED if k == "geometry_msgs/msg/Twist" else k for n, k in topics.items()
            }
        clock = node.get_clock()  # wall time, or /clock with use_sim_time:=true
        sim_time = bool(node.get_parameter("use_sim_time").value)

        def write(conn: Any, data: bytes, name: str) -> None:
            nonlocal before_clock, at_zero, first_held
            stamp = clock.now().nanoseconds
            if sim_time and stamp == 0:
                before_clock += 1
                if time.monotonic() - first_held <= HOLD_S:  # (none held yet: -inf)
                    if not held:
                        first_held = time.monotonic()
                    held.append((conn, data, name))
                    return
                if held:  # held for HOLD_S and still no /clock: written at 0
                    node.get_logger().warning(
                        f"no /clock {HOLD_S:g} s after the first message on use_sim_time: "
                        "recording at stamp 0 until it comes"
                    )
                at_zero += len(held) + 1
            flush(stamp)
            writer.write(conn, stamp, data)
            counts[name] += 1

        for name, kind in topics.items():
            pkg, _, cls = kind.split("/")
            msg_type = getattr(importlib.import_module(f"{pkg}.msg"), cls)
            conn = writer.add_connection(name, kind, typestore=store)

            def on_msg(data: bytes, conn=conn, name=name) -> None:
                write(conn, data, name)

            node.create_subscription(msg_type, name, on_msg, qos, raw=True)
        node.get_logger().info(f"ready: recording {sorted(topics)} to {args.out}")
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        at_zero += len(held)
        flush(0)  # interrupted before the first /clock: at 0
        writer.close()
        note = ""
        if before_clock:
            note = f"; {before_clock} received before the first /clock, "
            note += f"{at_zero} of them stamped 0" if at_zero else "held until it"
        print(f"nnilqr_bag: closed {args.out}: {counts}{note}", file=sys.stderr)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
