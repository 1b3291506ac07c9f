"""The ``control`` node: the MPC on a wall-clock timer at the vehicle's rate.

``python -m nnilqr.ros2.control --vehicle V --model MODEL.npz --reference NAME|FILE
[--ros-args -p name:=value ...]``

Subscriptions:

- ``odom_topic`` (``/odom``, ``nav_msgs/Odometry``): pose (x, y, yaw of the quaternion, in the
  reference's local frame) and twist (``twist.linear.x`` the speed, ``twist.angular.z`` the yaw
  rate);
- ``fix_topic`` (``/fix``, ``sensor_msgs/NavSatFix``) when ``estimator:=fix`` (or ``--fix``);
- GEM only: ``steer_topic`` (``/steering_angle``) and ``steer_rate_topic`` (``/steering_rate``),
  ``std_msgs/Float64``, the road-wheel angle (rad, left positive) and its rate (rad/s). With
  PACMod 3 these come from ``/pacmod/steering_rpt`` (``output``, a steering-WHEEL angle:
  divide by the steering ratio).

Publications:

- Warthog: ``cmd_topic`` (``/cmd_vel``, ``geometry_msgs/Twist``: ``linear.x`` m/s,
  ``angular.z`` rad/s);
- GEM: three ``std_msgs/Float64`` topics, ``throttle_topic`` (``/nnilqr/accel_cmd``, pedal in
  [0, 1]), ``brake_topic`` (``/nnilqr/brake_cmd``, [0, 1]) and ``steer_rate_cmd_topic``
  (``/nnilqr/steer_rate_cmd``, road-wheel rate rad/s in [-60, 60] deg/s). They correspond to
  PACMod 3's ``/pacmod/accel_cmd`` (``pacmod3_msgs/SystemCmdFloat.command``),
  ``/pacmod/brake_cmd`` (``SystemCmdFloat.command``) and ``/pacmod/steering_cmd``
  (``pacmod3_msgs/SteeringCmd``: ``rotation_rate`` = |rate| x steering ratio, ``command`` =
  the wheel angle being steered toward); a relay node maps them (pacmod3_msgs is not on PyPI);
- ``diagnostics_topic`` (``/diagnostics``, ``diagnostic_msgs/DiagnosticArray``), one status
  ``nnilqr/control`` per tick: level OK / WARN (fallback) / ERROR (safe stop), message the
  status, values ``status, safe_stop, latched, solve_ms, cross_track, odom_age,
  deadline_misses, ticks, fallback, iterations, tick_ms, plan_age, advanced, solves,
  solve_overruns, late_ticks`` (:class:`~nnilqr.ros2.core.TickReport`).

Threads: the MPC runs in its own solver thread (:class:`~nnilqr.ros2.core.SolverThread`, one
solve per fresh odometry message); a ``SingleThreadedExecutor`` runs the subscriptions and the
timer, whose tick only checks the watchdog and publishes the latest plan's command for now, so
the command rate holds even when a solve takes longer than a period (JAX releases the GIL while
the compiled solver runs). ``gil_switch_interval`` (s, default 0.001, ``sys.setswitchinterval``)
bounds how long the executor thread waits for the GIL behind the solver thread.

QoS: ``qos_depth``, ``qos_reliability``, ``qos_durability`` (see :mod:`nnilqr.ros2.qos`).
Watchdog and estimator: :mod:`nnilqr.ros2.core` (``odom_timeout``, ``plan_timeout``,
``estimator``, ``origin_lat``, ``origin_lon`` parameters). The odometry's age is measured from
its header stamp on the wall clock (publisher and controller clocks synchronized, as on one
machine or with chrony), so messages that queued up in transit do not count as fresh. The
controller is compiled (two warm-up solves) before the timer starts; the node logs ``ready``
then.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from nnilqr.mpc import MPCConfig
from nnilqr.ros2.core import (
    DEFAULT_ORIGIN,
    VEHICLES,
    ControlLoop,
    LoopConfig,
    SolverThread,
    TickReport,
    build_mpc,
    default_horizon,
    load_reference,
    quaternion_to_yaw,
    warm_up,
)


def parser() -> argparse.ArgumentParser:
    """The command-line options of the node (ROS arguments follow ``--ros-args``)."""
    p = argparse.ArgumentParser(
        prog="python -m nnilqr.ros2.control",
        description="nnilqr MPC as a ROS 2 node: /odom (+ /fix) in, commands and /diagnostics "
        "out. Topic names, QoS and watchdog settings are ROS parameters "
        "(--ros-args -p odom_topic:=/my/odom ...).",
    )
    p.add_argument("--vehicle", required=True, choices=VEHICLES)
    p.add_argument("--model", required=True, help="model file (.npz) from `nnilqr train`")
    p.add_argument("--reference", required=True, help="track name or reference CSV (x, y, v)")
    p.add_argument("--formulation", default="frenet", choices=("frenet", "paper"))
    p.add_argument("--horizon", type=int, default=None, help="MPC steps (default: about 2 s)")
    p.add_argument("--iterations", type=int, default=3, help="iLQR iterations per tick")
    p.add_argument("--window-points", type=int, default=128, help="reference window rows")
    p.add_argument("--fix", action="store_true", help="fuse /fix (estimator:=fix)")
    return p


def message_time(stamp, arrival: float) -> float:
    """The time a message's data was taken, s on the wall clock: its header stamp, or the
    arrival time when the stamp is unset (0) or lies in the future (clock skew). A backlog of
    old messages therefore never looks fresh to the watchdog."""
    t = float(stamp.sec) + 1e-9 * float(stamp.nanosec)
    return arrival if t <= 0.0 else min(t, arrival)


def _percentiles(values: Sequence[float]) -> str:
    """``"median m, p90 a, p99 b, max c"`` of the finite ``values``."""
    import numpy as np

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "none"
    q = np.percentile(v, [50, 90, 99, 100])
    return f"median {q[0]:.2f}, p90 {q[1]:.2f}, p99 {q[2]:.2f}, max {q[3]:.2f}"


def _status_msg(rep: TickReport, stamp):  # -> DiagnosticArray
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    level = (
        DiagnosticStatus.ERROR
        if rep.safe_stop
        else (DiagnosticStatus.WARN if rep.fallback else DiagnosticStatus.OK)
    )
    values = {
        "status": rep.status,
        "safe_stop": str(rep.safe_stop).lower(),
        "latched": str(rep.latched).lower(),
        "solve_ms": f"{rep.solve_ms:.3f}",
        "cross_track": f"{rep.cross_track:.4f}",
        "odom_age": f"{rep.odom_age:.4f}",
        "deadline_misses": str(rep.deadline_misses),
        "ticks": str(rep.ticks),
        "fallback": str(rep.fallback).lower(),
        "iterations": str(rep.iterations),
        "tick_ms": f"{rep.tick_ms:.3f}",
        "plan_age": f"{rep.plan_age:.4f}",
        "advanced": str(rep.advanced),
        "solves": str(rep.solves),
        "solve_overruns": str(rep.solve_overruns),
        "late_ticks": str(rep.late_ticks),
    }
    st = DiagnosticStatus(
        level=level,
        name="nnilqr/control",
        message=rep.status,
        hardware_id="nnilqr",
        values=[KeyValue(key=k, value=v) for k, v in values.items()],
    )
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = [st]
    return arr


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node until interrupted (Ctrl-C / SIGINT / SIGTERM). Returns the exit code."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args
    from sensor_msgs.msg import NavSatFix
    from std_msgs.msg import Float64

    from nnilqr.ros2.qos import declare_qos, param

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(remove_ros_args(args=["prog", *argv])[1:])
    rclpy.init(args=["prog", *argv])
    node = Node("nnilqr_control")
    try:
        qos = declare_qos(node)
        odom_timeout = float(param(node, "odom_timeout", LoopConfig.odom_timeout))
        plan_timeout = float(param(node, "plan_timeout", LoopConfig.plan_timeout))
        estimator = str(param(node, "estimator", "fix" if args.fix else "odom"))
        origin = (
            float(param(node, "origin_lat", DEFAULT_ORIGIN[0])),
            float(param(node, "origin_lon", DEFAULT_ORIGIN[1])),
        )
        reference = load_reference(args.reference, args.vehicle)
        horizon = args.horizon or default_horizon(args.vehicle)
        mpc = build_mpc(
            args.vehicle,
            args.model,
            reference,
            formulation=args.formulation,
            config=MPCConfig(
                horizon=horizon, iterations=args.iterations, window_points=args.window_points
            ),
        )
        clock = time.time  # wall clock: the odometry's age is judged by its header stamp
        loop = ControlLoop(
            mpc,
            LoopConfig(
                odom_timeout=odom_timeout,
                plan_timeout=plan_timeout,
                estimator=estimator,
                origin=origin,
            ),
            clock=clock,
        )
        spent = warm_up(loop, reference)
        node.get_logger().info(f"controller compiled in {spent:.1f} s")

        def on_odom(msg: Odometry) -> None:
            p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
            loop.on_odometry(
                message_time(msg.header.stamp, clock()),
                p.x,
                p.y,
                quaternion_to_yaw(q.x, q.y, q.z, q.w),
                tw.linear.x,
                tw.angular.z,
            )

        odom_topic = param(node, "odom_topic", "/odom")
        node.create_subscription(Odometry, odom_topic, on_odom, qos)
        if estimator == "fix":
            node.create_subscription(
                NavSatFix,
                param(node, "fix_topic", "/fix"),
                lambda m: (
                    loop.on_fix(clock(), m.latitude, m.longitude) if m.status.status >= 0 else None
                ),
                qos,
            )
        spec = loop.spec
        if args.vehicle == "warthog":
            pub = node.create_publisher(Twist, param(node, "cmd_topic", "/cmd_vel"), qos)

            def publish(u) -> None:
                msg = Twist()
                msg.linear.x, msg.angular.z = float(u[0]), float(u[1])
                pub.publish(msg)

        else:
            node.create_subscription(
                Float64,
                param(node, "steer_topic", "/steering_angle"),
                lambda m: loop.on_steering(angle=m.data),
                qos,
            )
            node.create_subscription(
                Float64,
                param(node, "steer_rate_topic", "/steering_rate"),
                lambda m: loop.on_steering(rate=m.data),
                qos,
            )
            defaults = ("/nnilqr/accel_cmd", "/nnilqr/brake_cmd", "/nnilqr/steer_rate_cmd")
            names = ("throttle_topic", "brake_topic", "steer_rate_cmd_topic")
            pubs = [
                node.create_publisher(Float64, param(node, n, d), qos)
                for n, d in zip(names, defaults, strict=True)
            ]

            def publish(u) -> None:
                for p_, val in zip(pubs, u, strict=True):
                    p_.publish(Float64(data=float(val)))

        diag = node.create_publisher(
            DiagnosticArray,
            param(node, "diagnostics_topic", "/diagnostics"),
            qos,
        )
        mode = [""]
        tick_ms: list[float] = []
        solve_ms: list[float] = []
        seen = [0]
        solver = SolverThread(loop)

        def on_tick() -> None:
            u, rep = loop.tick(clock())
            publish(u)
            diag.publish(_status_msg(rep, node.get_clock().now().to_msg()))
            tick_ms.append(rep.tick_ms)
            if rep.solves != seen[0]:  # a new plan since the last tick: its solve time
                seen[0] = rep.solves
                solve_ms.append(rep.solve_ms)
            now_mode = "tracking"
            if rep.safe_stop or rep.fallback:
                now_mode = "safe_stop" if rep.safe_stop else "fallback"
            if now_mode != mode[0]:  # log transitions, not every status change
                node.get_logger().info(f"{now_mode} ({rep.status}, tick {rep.ticks})")
                mode[0] = now_mode
            if solver.error is not None and mode[0] != "solver_error":
                node.get_logger().error(f"solver thread failed: {solver.error!r}")
                mode[0] = "solver_error"

        # the executor thread gives up the GIL in every wait and takes it back for each
        # callback; behind a solver thread that computes in Python/numpy, each take waits up
        # to the switch interval (5 ms by default, the GIL's convoy effect), which stretched
        # ticks and odometry callbacks by 100 ms and more on a loaded 2-core machine
        sys.setswitchinterval(float(param(node, "gil_switch_interval", 0.001)))
        solver.start()
        node.create_timer(spec.dt, on_tick)
        node.get_logger().info(
            f"ready: {args.vehicle} at {1 / spec.dt:.0f} Hz, estimator {estimator}, "
            f"reference {args.reference} ({reference.length:.1f} m)"
        )
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if "solver" in locals():
            solver.stop()
        if "loop" in locals():  # rosout is gone after a signal: plain stderr
            print(
                f"nnilqr_control: stopped after {loop.ticks} ticks and {loop.solves} solves, "
                f"{loop.deadline_misses} deadline misses ({loop.solve_overruns} solves longer "
                f"than a period, {loop.late_ticks} late ticks)",
                file=sys.stderr,
            )
        if "tick_ms" in locals() and tick_ms and solve_ms:
            print(
                f"nnilqr_control: tick work ms {_percentiles(tick_ms)}; "
                f"solve ms {_percentiles(solve_ms)}",
                file=sys.stderr,
            )
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
