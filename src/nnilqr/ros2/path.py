"""The ``path`` node: a reference published as a ``nav_msgs/Path``, for the control node's
``--reference-topic`` (a stand-in for a planner) and for display (rviz).

``python -m nnilqr.ros2.path --reference NAME|FILE [--vehicle V] [--ros-args -p name:=value ...]``

The reference is sampled every ``spacing`` m (0.5) into poses (position and heading, frame
``frame_id``, ``map``) and published on ``topic`` (``/plan``) every ``period`` s (1.0) on the
node's clock (``/clock`` with ``use_sim_time:=true``), the same message each time. With
``timed:=true`` (the default) each pose's stamp is the time the reference's speed profile
reaches it, counted from the first publication, so the path carries its speeds (the control
node reads them back from the spacing in time); with ``timed:=false`` every pose carries the
path's stamp (a geometric path: the control node then needs its ``reference_speed``).
QoS: :mod:`nnilqr.ros2.qos` (a ``transient_local`` durability keeps the path for late
subscribers).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from nnilqr.reference import Reference
from nnilqr.ros2.core import load_reference, yaw_to_quaternion


def parser() -> argparse.ArgumentParser:
    """The command-line options of the node (ROS arguments follow ``--ros-args``)."""
    p = argparse.ArgumentParser(
        prog="python -m nnilqr.ros2.path",
        description="Publish a reference (track name or CSV) as a nav_msgs/Path.",
    )
    p.add_argument("--reference", required=True, help="track name or reference CSV (x, y, v)")
    p.add_argument(
        "--vehicle", default=None, help="vehicle of a track name's short form (a name or .toml)"
    )
    return p


def path_samples(
    reference: Reference, spacing: float, min_speed: float = 0.05
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``(x, y, heading, t)`` ``[M]`` of poses every ``spacing`` m along ``reference``, ``t``
    (s from the start) the time its speed profile reaches each (speeds below ``min_speed``
    m/s count as ``min_speed``, so a profile that starts at rest still moves on)."""
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"parameter spacing must be positive, got {spacing}")
    s = np.linspace(0.0, reference.length, max(int(np.ceil(reference.length / spacing)), 3) + 1)
    r = reference.sample(s)
    v = np.maximum(np.asarray(r.speed, float), min_speed)
    dt = np.diff(s) / (0.5 * (v[:-1] + v[1:]))
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return np.asarray(r.x, float), np.asarray(r.y, float), np.asarray(r.heading, float), t


def main(argv: Sequence[str] | None = None) -> int:
    """Publish until interrupted; returns the exit code."""
    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args

    from nnilqr.ros2.qos import declare_qos, param
    from nnilqr.ros2.spin import spin

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(remove_ros_args(args=["prog", *argv])[1:])
    rclpy.init(args=["prog", *argv])
    node = Node("nnilqr_path")
    try:
        qos = declare_qos(node)
        topic = str(param(node, "topic", "/plan"))
        frame_id = str(param(node, "frame_id", "map"))
        period = float(param(node, "period", 1.0))
        timed = bool(param(node, "timed", True))
        spacing = float(param(node, "spacing", 0.5))
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f"parameter period must be positive, got {period}")
        x, y, heading, t = path_samples(load_reference(args.reference, args.vehicle), spacing)
        pub = node.create_publisher(PathMsg, topic, qos)
        clock = node.get_clock()
        message: list[PathMsg] = []

        def build(t0_ns: int) -> PathMsg:
            msg = PathMsg()
            msg.header.frame_id = frame_id
            msg.header.stamp = Time(sec=t0_ns // 10**9, nanosec=t0_ns % 10**9)
            for xi, yi, hi, ti in zip(x, y, heading, t, strict=True):
                ps = PoseStamped()
                ps.header.frame_id = frame_id
                ns = t0_ns + (round(ti * 1e9) if timed else 0)
                ps.header.stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
                ps.pose.position.x, ps.pose.position.y = float(xi), float(yi)
                o = ps.pose.orientation
                o.x, o.y, o.z, o.w = yaw_to_quaternion(float(hi))
                msg.poses.append(ps)
            return msg

        def on_timer() -> None:
            if not message:  # stamped from the first publication, then the same message
                message.append(build(max(clock.now().nanoseconds, 1)))
            pub.publish(message[0])

        node.create_timer(period, on_timer)
        on_timer()
        node.get_logger().info(
            f"ready: {args.reference} as a {len(x)}-pose path on {topic} every {period:g} s"
        )
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
