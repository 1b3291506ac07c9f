"""The ``sim`` node: the calibrated plant at the vehicle's rate, driven by a timer.

``python -m nnilqr.ros2.sim --vehicle V [--plant PLANT.toml] [--reference NAME|FILE | --start X
Y HEADING] [--ros-args -p name:=value ...]``

Time: by default simulated time is the node's clock (wall time; ``/clock`` from elsewhere with
``use_sim_time:=true``): every period ``dt`` the timer applies the latest command to the plant
for one step and publishes what the vehicle's sensors see, stamped with that clock. With
``publish_clock:=true`` the node is the clock: it publishes ``/clock``
(``rosgraph_msgs/Clock``, ``k dt`` after ``k`` steps) before each step's messages and stamps
them with it, paced by the steady clock at ``real_time_factor`` (1.0; 0.5 runs simulated time
at half speed, giving the other nodes twice the wall time per step); run the other nodes with
``use_sim_time:=true``. Published:

- ``odom_topic`` (``/odom``, ``nav_msgs/Odometry``, frame ``map``, child ``base_link``): the
  GNSS/INS solution (:class:`nnilqr.sensors.Gps`: Gauss-Markov offset, held fixes, heading and
  speed noise) as the pose, and wheel odometry / IMU (true + white noise,
  :data:`nnilqr.sim.DEFAULT_ODOMETRY_SIGMA`) as the twist;
- ``fix_topic`` (``/fix``, ``sensor_msgs/NavSatFix``) at each fresh GNSS fix (5 Hz), in WGS84
  through the local frame at ``origin_lat``/``origin_lon``
  (:data:`~nnilqr.ros2.core.DEFAULT_ORIGIN`);
- ``truth_topic`` (``/ground_truth/odom``, ``nav_msgs/Odometry``): the true state, for
  evaluation only (what the honest metrics use);
- a steered car: ``steer_topic`` / ``steer_rate_topic`` (``std_msgs/Float64``, measured
  road-wheel angle and rate).

The twist's ``linear.y`` carries the lateral speed of a plant that has one (else 0).
Commands: a vehicle that takes a twist ``cmd_topic`` (``/cmd_vel``, ``geometry_msgs/Twist``,
or ``TwistStamped`` with ``twist_stamped:=true``); any other the ``std_msgs/Float64`` topics of
:mod:`nnilqr.ros2.control`, one per command (:mod:`nnilqr.ros2.topics`). The plant's own
watchdog: without a command for ``cmd_timeout`` s (0.5, simulated time) it applies the
vehicle's safe command (a real base does the same). Non-finite or out-of-bound commands are
clipped by the plant and counted.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nnilqr.ros2.core import DEFAULT_ORIGIN, vehicle_def, yaw_to_quaternion
from nnilqr.ros2.topics import vehicle_topics


def parser() -> argparse.ArgumentParser:
    """The command-line options of the node (ROS arguments follow ``--ros-args``)."""
    p = argparse.ArgumentParser(
        prog="nnilqr ros2 sim",
        description="nnilqr plant as a ROS 2 node: commands in, /odom, /fix, "
        "/ground_truth/odom out at the vehicle's rate (simulated time = wall time).",
    )
    p.add_argument(
        "--vehicle", required=True, help="a built-in vehicle (gem, warthog) or a PATH.toml"
    )
    p.add_argument(
        "--plant", type=Path, default=None, help="plant parameters (TOML) or a model (.npz)"
    )
    p.add_argument("--terrain", default=None, help="ground, for plants with terrains")
    p.add_argument("--reference", default=None, help="start at this reference's start")
    p.add_argument("--start", type=float, nargs=3, default=None, metavar=("X", "Y", "HEADING"))
    p.add_argument("--seed", type=int, default=0, help="seeds plant and sensor noise")
    p.add_argument("--no-noise", action="store_true", help="perfect sensors")
    return p


def make_plant(vehicle: str, plant_file: Path | None, terrain: str | None = None) -> Any:
    """The vehicle's plant with default or file parameters (``VehicleDef.plant``)."""
    vdef = vehicle_def(vehicle)
    return vdef.plant(plant_file, vdef.check_terrain(terrain))[0]


def start_pose(args: argparse.Namespace) -> tuple[float, float, float]:
    """The initial ``(x, y, heading)``: ``--start``, the reference's start, or the origin."""
    if args.start is not None:
        x, y, h = args.start
        return float(x), float(y), float(h)
    if args.reference is not None:
        from nnilqr.ros2.core import load_reference

        r = load_reference(args.reference, args.vehicle).sample(0.0)
        return float(r.x), float(r.y), float(r.heading)
    return 0.0, 0.0, 0.0


def check_time_source(publish_clock: bool, real_time_factor: float, use_sim_time: bool) -> None:
    """Check the sim node's time parameters together (ValueError naming the parameter): a
    ``real_time_factor`` other than 1 needs ``publish_clock`` (simulated time then runs at
    that factor of wall time), and a node that publishes ``/clock`` cannot also follow it."""
    if not (math.isfinite(real_time_factor) and real_time_factor > 0):
        raise ValueError(f"parameter real_time_factor must be positive, got {real_time_factor}")
    if real_time_factor != 1.0 and not publish_clock:
        raise ValueError("parameter real_time_factor other than 1 needs publish_clock:=true")
    if publish_clock and use_sim_time:
        raise ValueError("publish_clock:=true: this node is the clock; leave use_sim_time false")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node until interrupted. Returns the exit code."""
    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from rclpy.clock import Clock as SteadyClock
    from rclpy.clock import ClockType
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import NavSatFix, NavSatStatus
    from std_msgs.msg import Float64

    from nnilqr.reference import LocalFrame
    from nnilqr.ros2.qos import declare_qos, param
    from nnilqr.ros2.spin import spin
    from nnilqr.sensors import Gps, GpsConfig
    from nnilqr.sim import DEFAULT_ODOMETRY_SIGMA

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(remove_ros_args(args=["prog", *argv])[1:])
    rclpy.init(args=["prog", *argv])
    node = Node("nnilqr_sim")
    try:
        qos = declare_qos(node)
        vdef = vehicle_def(args.vehicle)
        spec = vdef.spec
        plant = make_plant(args.vehicle, args.plant, args.terrain)
        names = tuple(plant.state_names)
        ix = {n: i for i, n in enumerate(names)}
        w_name = "w" if "w" in ix else "yaw_rate"
        x0, y0, h0 = start_pose(args)
        state = np.asarray(
            plant.reset(seed=args.seed, state={"x": x0, "y": y0, "heading": h0, "v": 0.0}), float
        )
        gcfg = (
            GpsConfig(offset_sigma=0, white_sigma=0, heading_sigma=0, speed_sigma=0)
            if args.no_noise
            else GpsConfig()
        )
        gps = Gps(gcfg, seed=args.seed)
        sigma = {} if args.no_noise else dict(DEFAULT_ODOMETRY_SIGMA)
        rng = np.random.default_rng([args.seed, 2])
        frame = LocalFrame(
            float(param(node, "origin_lat", DEFAULT_ORIGIN[0])),
            float(param(node, "origin_lon", DEFAULT_ORIGIN[1])),
        )
        cmd_timeout = float(param(node, "cmd_timeout", 0.5))
        odom_pub = node.create_publisher(Odometry, param(node, "odom_topic", "/odom"), qos)
        truth_pub = node.create_publisher(
            Odometry, param(node, "truth_topic", "/ground_truth/odom"), qos
        )
        fix_pub = node.create_publisher(NavSatFix, param(node, "fix_topic", "/fix"), qos)
        safe = np.asarray(spec.safe_command, float)
        cmd = {"u": safe.copy(), "t": -math.inf}
        publish_clock = bool(param(node, "publish_clock", False))
        factor = float(param(node, "real_time_factor", 1.0))
        twist_stamped = bool(param(node, "twist_stamped", False))
        check_time_source(publish_clock, factor, bool(node.get_parameter("use_sim_time").value))
        sim = {"k": 0, "t_fix": -math.inf, "clipped": 0}
        step_ns = round(spec.dt * 1e9)
        ros_clock = node.get_clock()
        clock_pub = node.create_publisher(Clock, "/clock", 10) if publish_clock else None

        def clock() -> float:
            """Now, s: the simulated time when this node is the clock, else the node's."""
            if publish_clock:
                return sim["k"] * spec.dt
            return ros_clock.now().nanoseconds * 1e-9

        def now_msg() -> Any:
            if publish_clock:
                ns = sim["k"] * step_ns
                return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            return ros_clock.now().to_msg()

        def set_cmd(i: int | None, val: Any) -> None:
            if i is None:
                cmd["u"] = np.asarray(val, float)
            else:
                cmd["u"] = cmd["u"].copy()
                cmd["u"][i] = float(val)
            cmd["t"] = clock()

        topics = vehicle_topics(vdef)
        if topics.twist and twist_stamped:
            node.create_subscription(
                TwistStamped,
                param(node, "cmd_topic", "/cmd_vel"),
                lambda m: set_cmd(None, (m.twist.linear.x, m.twist.angular.z)),
                qos,
            )
        elif topics.twist:
            node.create_subscription(
                Twist,
                param(node, "cmd_topic", "/cmd_vel"),
                lambda m: set_cmd(None, (m.linear.x, m.angular.z)),
                qos,
            )
        else:
            for i, c in enumerate(topics.commands):
                node.create_subscription(
                    Float64,
                    param(node, c.param, c.default),
                    lambda m, i=i: set_cmd(i, m.data),
                    qos,
                )
        steer_pubs = {  # the steering report a steered car's controller reads
            name: node.create_publisher(Float64, param(node, pname, default), qos)
            for name, (pname, default) in topics.steering.items()
        }
        vy_name = "vy" if "vy" in ix else None

        def odom_msg(
            stamp: Any, x: float, y: float, h: float, v: float, w: float, vy: float
        ) -> Odometry:
            msg = Odometry()
            msg.header.stamp = stamp
            msg.header.frame_id = "map"
            msg.child_frame_id = "base_link"
            msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
            q = yaw_to_quaternion(float(h))
            o = msg.pose.pose.orientation
            o.x, o.y, o.z, o.w = q
            msg.twist.twist.linear.x, msg.twist.twist.angular.z = float(v), float(w)
            msg.twist.twist.linear.y = float(vy)
            return msg

        def noisy(name: str) -> float:
            return float(state[ix[name]]) + sigma.get(name, 0.0) * float(rng.standard_normal())

        def publish(stamp: Any) -> None:
            t = sim["k"] * spec.dt
            x, y, h, v = (float(state[ix[n]]) for n in ("x", "y", "heading", "v"))
            w = float(state[ix[w_name]])
            h = math.atan2(math.sin(h), math.cos(h))
            vy = float(state[ix[vy_name]]) if vy_name else 0.0
            truth_pub.publish(odom_msg(stamp, x, y, h, v, w, vy))
            m = gps.measure(t, x, y, h, v)
            vy_meas = noisy(vy_name) if vy_name else 0.0
            odom_pub.publish(
                odom_msg(stamp, m.x, m.y, m.heading, noisy("v"), noisy(w_name), vy_meas)
            )
            if m.valid and m.t_fix > sim["t_fix"]:
                sim["t_fix"] = m.t_fix
                lat, lon = frame.to_latlon(np.array([m.x]), np.array([m.y]))
                fix = NavSatFix()
                fix.header.stamp = stamp
                fix.header.frame_id = "gps"
                fix.status.status = NavSatStatus.STATUS_FIX
                fix.status.service = NavSatStatus.SERVICE_GPS
                fix.latitude, fix.longitude, fix.altitude = float(lat[0]), float(lon[0]), 0.0
                var = gcfg.position_sigma**2
                fix.position_covariance = [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 4 * var]
                fix.position_covariance_type = NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN
                fix_pub.publish(fix)
            for name, pub in steer_pubs.items():
                pub.publish(Float64(data=noisy(name)))

        def on_tick() -> None:
            nonlocal state
            stamp = now_msg()
            if clock_pub is not None:
                clock_pub.publish(Clock(clock=stamp))
            publish(stamp)
            u = cmd["u"] if clock() - cmd["t"] <= cmd_timeout else safe
            state = np.asarray(plant.step(u), float)
            sim["k"] += 1
            if not np.all(np.isfinite(state)):
                node.get_logger().error("plant state turned non-finite; stopping")
                raise SystemExit(1)

        # with publish_clock the simulation is the clock: paced by the steady clock (scaled);
        # otherwise its timer runs on the node's clock (wall time, or /clock with use_sim_time)
        pace = SteadyClock(clock_type=ClockType.STEADY_TIME) if publish_clock else None
        node.create_timer(spec.dt / factor, on_tick, clock=pace)
        node.get_logger().info(
            f"ready: {vdef.name} plant at {1 / spec.dt:.0f} Hz from "
            f"({x0:.2f}, {y0:.2f}, {h0:.3f})"
            + (f", publishing /clock at {factor:g} x real time" if publish_clock else "")
        )
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if "plant" in locals():  # rosout is gone after a signal: plain stderr
            print(
                f"nnilqr_sim: stopped after {sim['k'] if 'sim' in locals() else 0} steps, "
                f"clipped commands {plant.clipped_commands}",
                file=sys.stderr,
            )
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
