"""The ``control`` node: the MPC on a timer at the vehicle's rate, on the node's ROS clock.

``python -m nnilqr.ros2.control --vehicle V --model MODEL.npz (--reference NAME|FILE |
--reference-topic /plan) [--mpc-config mpc.toml] [--ros-args --params-file mpc.yaml -p
name:=value ...]``

Controller settings: every knob of :class:`~nnilqr.control_config.ControllerConfig` is a ROS
parameter under its flat name (``formulation``, ``mpc.horizon``, ``mpc.iterations``,
``mpc.bounds``, ``weights.heading``, ``weights.control``, ``weights.control_rate``, ...), so a
``--params-file`` sets them::

    nnilqr_control:
      ros__parameters:
        mpc: {horizon: 30, iterations: 3}
        weights: {heading: 3.0, control_rate: [0.0, 0.05]}

They are merged by :func:`nnilqr.ros2.core.controller_config`: the vehicle's defaults, then
``--mpc-config`` (the ``mpc.toml`` of ``nnilqr track``), then the ``--formulation``,
``--horizon``, ``--iterations`` and ``--window-points`` options, then the ROS parameters; the
node logs the result. They are read once, at start.

Reference: ``--reference`` (a track name or CSV) and/or a ``nav_msgs/Path`` topic
(``--reference-topic`` or the ``reference_topic`` parameter), poses in the reference's local
frame (the odometry's). Each new path replaces the reference (fitted in the solver thread; the
plan carries over as the warm start; a path equal to the current one is ignored). Speeds: the
``reference_speed`` parameter (m/s) when positive, else the poses' spacing in time (their
header stamps, as a timed plan carries them). Until a reference is there the node publishes the
safe command (status ``no_reference``, a safe stop, not latched).

Time: the tick timer, the odometry's and fixes' ages and the command stamps all use the node's
clock, which with ``use_sim_time:=true`` follows ``/clock`` (e.g. the sim node's
``publish_clock:=true``); without it, the wall clock. (With simulated time the node only runs
while ``/clock`` advances: when the clock's source stops, so does the controller.) A clock
that jumps back (a replay restarted, a second ``/clock`` publisher) is logged as a warning:
what was stamped before the jump then looks stale, and the watchdog holds the vehicle.

Subscriptions:

- ``odom_topic`` (``/odom``, ``nav_msgs/Odometry``): pose (x, y, yaw of the quaternion, in the
  reference's local frame) and twist (``twist.linear.x`` the speed, ``twist.angular.z`` the yaw
  rate, ``twist.linear.y`` the lateral speed of a model with a ``vy`` state);
- ``fix_topic`` (``/fix``, ``sensor_msgs/NavSatFix``) when ``estimator:=fix`` (or ``--fix``);
- a steered car (``steer_rate`` among its states: the GEM) only: ``steer_topic``
  (``/steering_angle``) and ``steer_rate_topic`` (``/steering_rate``), ``std_msgs/Float64``, the
  road-wheel angle (rad, left positive) and its rate (rad/s). With PACMod 3 these come from
  ``/pacmod/steering_rpt`` (``output``, a steering-WHEEL angle: divide by the steering ratio).

Every topic follows from the vehicle's definition (:mod:`nnilqr.ros2.topics`), so a vehicle
file runs here as the built-in vehicles do.

Publications:

- a vehicle that takes a twist (``command_interface`` ``"twist"``, the Warthog):
  ``cmd_topic`` (``/cmd_vel``, ``geometry_msgs/Twist``: ``linear.x`` m/s, ``angular.z``
  rad/s); with ``twist_stamped:=true`` a ``geometry_msgs/TwistStamped`` stamped with the node's
  clock, frame ``cmd_frame_id`` (``base_link``);
- pedals and steering (the GEM): three ``std_msgs/Float64`` topics, ``throttle_topic``
  (``/nnilqr/accel_cmd``, pedal in [0, 1]), ``brake_topic`` (``/nnilqr/brake_cmd``, [0, 1]) and
  ``steer_rate_cmd_topic`` (``/nnilqr/steer_rate_cmd``, road-wheel rate rad/s in [-60, 60] deg/s).
  They correspond to PACMod 3's ``/pacmod/accel_cmd`` (``pacmod3_msgs/SystemCmdFloat.command``),
  ``/pacmod/brake_cmd`` (``SystemCmdFloat.command``) and ``/pacmod/steering_cmd``
  (``pacmod3_msgs/SteeringCmd``: ``rotation_rate`` = |rate| x steering ratio, ``command`` = the
  wheel angle being steered toward); a relay node maps them (pacmod3_msgs is not on PyPI);
- any other vehicle: one ``std_msgs/Float64`` topic per command, in its vehicle file's units
  (``steer`` on ``/nnilqr/steer_cmd``, parameter ``steer_cmd_topic``; :mod:`nnilqr.ros2.topics`);
- ``diagnostics_topic`` (``/diagnostics``, ``diagnostic_msgs/DiagnosticArray``), one status
  ``nnilqr/control`` per tick: level OK / WARN (fallback) / ERROR (safe stop), message the
  status, values ``status, safe_stop, latched, solve_ms, cross_track, odom_age,
  deadline_misses, ticks, fallback, iterations, tick_ms, plan_age, advanced, solves,
  solve_overruns, late_ticks, ood, spread, yaw_gain`` (:class:`~nnilqr.ros2.core.TickReport`;
  ``ood`` is the OOD score against the model's training coverage, NaN without one; ``spread``
  the model ensemble's predictive spread, NaN without an ensemble; ``yaw_gain`` the fitted yaw
  gain the plan used, NaN unless ``mpc.yaw_gain``).

Threads: the MPC runs in its own solver thread (:class:`~nnilqr.ros2.core.SolverThread`, one
solve per fresh odometry message); a ``SingleThreadedExecutor`` runs the subscriptions and the
timer, whose tick only checks the watchdog and publishes the latest plan's command for now, so
the command rate holds even when a solve takes longer than a period (JAX releases the GIL while
the compiled solver runs). ``gil_switch_interval`` (s, default 0.001, ``sys.setswitchinterval``)
bounds how long the executor thread waits for the GIL behind the solver thread.

QoS: ``qos_depth``, ``qos_reliability``, ``qos_durability`` (see :mod:`nnilqr.ros2.qos`).
Watchdog and estimator: :mod:`nnilqr.ros2.core` (``odom_timeout``, ``plan_timeout``,
``estimator``, ``origin_lat``, ``origin_lon`` parameters). With ``estimator:=fix`` each fix is
weighed by the horizontal covariance its ``NavSatFix`` reports (``fix_covariance``, default
true; a fix whose ``position_covariance_type`` is unknown, or ``fix_covariance:=false``, by
``filter.sigma_gps``), and the pose filter's figures are parameters ``filter.sigma_gps``,
``filter.sigma_v``, ``filter.sigma_w``, ``filter.slip``, ``filter.sigma_heading``,
``filter.estimate_lever``, ``filter.initial_lever_sigma``, ``filter.sigma_lever_rate``,
``filter.max_lever`` (:class:`~nnilqr.estimate.FilterConfig`; a bad value stops the node
naming it). The odometry's age is measured from
its header stamp on the node's clock (publisher and controller clocks synchronized, as on one
machine, with chrony, or both on ``/clock``), so messages that queued up in transit do not
count as fresh. The
controller is compiled (two warm-up solves) before the timer starts; the node logs ``ready``
then.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from nnilqr.control_config import ControllerConfig
from nnilqr.ros2.core import (
    DEFAULT_ORIGIN,
    ControlLoop,
    LoopConfig,
    PathMPC,
    SolverThread,
    TickReport,
    controller_config,
    filter_config,
    filter_parameter_defaults,
    fix_sigma,
    load_reference,
    mpc_factory,
    parameter_defaults,
    quaternion_to_yaw,
    reference_from_path,
    vehicle_def,
    warm_up,
)
from nnilqr.ros2.topics import vehicle_topics


def parser() -> argparse.ArgumentParser:
    """The command-line options of the node (ROS arguments follow ``--ros-args``)."""
    p = argparse.ArgumentParser(
        prog="nnilqr ros2 control",
        description="nnilqr MPC as a ROS 2 node: /odom (+ /fix) in, commands and /diagnostics "
        "out. Topic names, QoS and watchdog settings are ROS parameters "
        "(--ros-args -p odom_topic:=/my/odom ...).",
    )
    p.add_argument(
        "--vehicle", required=True, help="a built-in vehicle (gem, warthog) or a PATH.toml"
    )
    p.add_argument("--model", required=True, help="model file (.npz) from `nnilqr train`")
    p.add_argument(
        "--reference", default=None, help="track name or reference CSV (x, y, v) to start with"
    )
    p.add_argument(
        "--reference-topic",
        default=None,
        help="nav_msgs/Path topic to track (e.g. /plan); the latest path replaces the reference",
    )
    p.add_argument("--mpc-config", type=Path, default=None, help="controller settings (mpc.toml)")
    p.add_argument("--formulation", default=None, choices=("frenet", "paper"))
    p.add_argument("--horizon", type=int, default=None, help="MPC steps (default: about 2 s)")
    p.add_argument("--iterations", type=int, default=None, help="iLQR iterations per tick")
    p.add_argument("--window-points", type=int, default=None, help="reference window rows")
    p.add_argument("--fix", action="store_true", help="fuse /fix (estimator:=fix)")
    return p


def cli_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The controller settings given as command-line options, under their ROS 2 parameter
    names (those not given: None)."""
    return {
        "formulation": args.formulation,
        "mpc.horizon": args.horizon,
        "mpc.iterations": args.iterations,
        "mpc.window_points": args.window_points,
    }


def settings_line(config: ControllerConfig) -> str:
    """One log line of the controller's main settings."""
    w = config.weights
    return (
        f"controller ({config.source}): {config.formulation}, horizon {config.mpc.horizon}, "
        f"{config.mpc.iterations} iterations, bounds {config.mpc.bounds}, window "
        f"{config.mpc.window_points} rows; weights cross_track {w.cross_track:g}, heading "
        f"{w.heading:g}, speed {w.speed:g}, control {list(w.control)}, control_rate "
        f"{None if w.control_rate is None else list(w.control_rate)}"
    )


def path_poses(msg: Any) -> tuple[list[float], list[float], list[float]]:
    """``(x, y, t)`` of the poses of a ``nav_msgs/Path`` (``t`` from the poses' stamps, s)."""
    xs, ys, ts = [], [], []
    for p in msg.poses:
        xs.append(float(p.pose.position.x))
        ys.append(float(p.pose.position.y))
        ts.append(float(p.header.stamp.sec) + 1e-9 * float(p.header.stamp.nanosec))
    return xs, ys, ts


def message_time(stamp: Any, arrival: float) -> float:
    """The time a message's data was taken, s on the node's clock: its header stamp, or the
    arrival time when the stamp is unset (0) or lies in the future (clock skew). A backlog of
    old messages therefore never looks fresh to the watchdog."""
    t = float(stamp.sec) + 1e-9 * float(stamp.nanosec)
    return arrival if t <= 0.0 else min(t, arrival)


def declare_controller(node: Any, defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Declare the controller's parameters on ``node`` with ``defaults`` (dynamically typed:
    a YAML ``3`` for a weight is as good as ``3.0``); returns their values (None: unset)."""
    from rcl_interfaces.msg import ParameterDescriptor

    out = {}
    for name, default in defaults.items():
        desc = ParameterDescriptor(dynamic_typing=True, description=f"controller: {name}")
        out[name] = node.declare_parameter(name, default, desc).value
    return out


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
        "ood": f"{rep.ood:.3f}",
        "spread": f"{rep.spread:.4f}",
        "yaw_gain": f"{rep.yaw_gain:.4f}",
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
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.clock import JumpThreshold
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args
    from sensor_msgs.msg import NavSatFix
    from std_msgs.msg import Float64

    from nnilqr.ros2.qos import declare_qos, param
    from nnilqr.ros2.spin import spin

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
        fix_covariance = bool(param(node, "fix_covariance", LoopConfig.fix_covariance))
        try:
            filt = filter_config(
                {k: param(node, f"filter.{k}", v) for k, v in filter_parameter_defaults().items()}
            )
        except ValueError as err:
            raise SystemExit(f"nnilqr_control: {err}") from err
        reference_topic = str(param(node, "reference_topic", args.reference_topic or ""))
        reference_speed = float(param(node, "reference_speed", 0.0))
        twist_stamped = bool(param(node, "twist_stamped", False))
        if not args.reference and not reference_topic:
            raise SystemExit("nnilqr_control: give --reference, --reference-topic, or both")
        vdef = vehicle_def(args.vehicle)
        cli = cli_overrides(args)
        declared = parameter_defaults(controller_config(vdef, args.mpc_config, cli))
        settings = controller_config(vdef, args.mpc_config, cli, declare_controller(node, declared))
        node.get_logger().info(settings_line(settings))
        make = mpc_factory(args.vehicle, args.model, settings)
        reference = load_reference(args.reference, args.vehicle) if args.reference else None
        controller = PathMPC(make, vdef.spec, reference)
        ros_clock = node.get_clock()  # follows /clock with use_sim_time:=true

        def on_jump(jump: Any) -> None:  # a replay restarted, or a second /clock publisher
            node.get_logger().warning(
                f"clock jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s: odometry and "
                "plans stamped before it look stale (is another node publishing /clock?)",
                throttle_duration_sec=5.0,
            )

        back = JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1_000_000),
                             on_clock_change=False)  # fmt: skip
        _jumps = ros_clock.create_jump_callback(back, post_callback=on_jump)  # kept while it runs

        def clock() -> float:
            return ros_clock.now().nanoseconds * 1e-9

        loop_cfg = LoopConfig(
            odom_timeout=odom_timeout,
            plan_timeout=plan_timeout,
            estimator=estimator,
            origin=origin,
            filter=filt,
            fix_covariance=fix_covariance,
        )
        # compile before going live, on the first reference or a stand-in of the same shape
        warm_ref = reference or reference_from_path(
            np.arange(0.0, 40.0, 0.5), np.zeros(80), speed=1.0
        )
        spent = warm_up(ControlLoop(make(warm_ref), loop_cfg, clock=clock), warm_ref)
        loop = ControlLoop(controller, loop_cfg, clock=clock)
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
                tw.linear.y,
            )

        def on_path(msg: PathMsg) -> None:
            xs, ys, ts = path_poses(msg)
            try:
                speed = reference_speed if reference_speed > 0 else None
                fresh = controller.set_path(xs, ys, None if speed else ts, speed)
            except ValueError as err:
                node.get_logger().warning(f"{reference_topic}: path ignored: {err}")
                return
            if fresh:
                node.get_logger().info(f"{reference_topic}: new path of {len(xs)} poses")

        odom_topic = param(node, "odom_topic", "/odom")
        node.create_subscription(Odometry, odom_topic, on_odom, qos)
        if reference_topic:
            node.create_subscription(PathMsg, reference_topic, on_path, qos)

        def on_fix(m: NavSatFix) -> None:
            if m.status.status >= 0:  # a fix (STATUS_NO_FIX is -1)
                sigma = fix_sigma(m.position_covariance, m.position_covariance_type)
                loop.on_fix(clock(), m.latitude, m.longitude, sigma)

        if estimator == "fix":
            node.create_subscription(NavSatFix, param(node, "fix_topic", "/fix"), on_fix, qos)
        spec = loop.spec
        topics = vehicle_topics(vdef)
        for name, (pname, default) in topics.steering.items():  # a steered car's report
            node.create_subscription(
                Float64,
                param(node, pname, default),
                (lambda m: loop.on_steering(angle=m.data))
                if name == "steer"
                else (lambda m: loop.on_steering(rate=m.data)),
                qos,
            )
        if topics.twist and twist_stamped:
            pub = node.create_publisher(TwistStamped, param(node, "cmd_topic", "/cmd_vel"), qos)
            frame_id = str(param(node, "cmd_frame_id", "base_link"))

            def publish(u) -> None:
                msg = TwistStamped()
                msg.header.stamp = ros_clock.now().to_msg()
                msg.header.frame_id = frame_id
                msg.twist.linear.x, msg.twist.angular.z = float(u[0]), float(u[1])
                pub.publish(msg)

        elif topics.twist:
            pub = node.create_publisher(Twist, param(node, "cmd_topic", "/cmd_vel"), qos)

            def publish(u) -> None:
                msg = Twist()
                msg.linear.x, msg.angular.z = float(u[0]), float(u[1])
                pub.publish(msg)

        else:
            pubs = [
                node.create_publisher(Float64, param(node, c.param, c.default), qos)
                for c in topics.commands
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
        refs = [controller.references, controller.rejected]
        solver = SolverThread(loop)

        def on_tick() -> None:
            u, rep = loop.tick(clock())
            publish(u)
            diag.publish(_status_msg(rep, ros_clock.now().to_msg()))
            if refs != [controller.references, controller.rejected]:
                refs[:] = [controller.references, controller.rejected]
                if controller.error is not None:
                    node.get_logger().warning(f"reference rejected: {controller.error}")
                else:
                    ref = controller.reference
                    length = 0.0 if ref is None else ref.length
                    node.get_logger().info(f"tracking reference {refs[0]} ({length:.1f} m)")
            tick_ms.append(rep.tick_ms)
            if rep.solves != seen[0]:  # a new plan since the last tick: its solve time
                seen[0] = rep.solves
                solve_ms.append(rep.solve_ms)
            now_mode = "tracking"
            if rep.safe_stop or rep.fallback:
                now_mode = "safe_stop" if rep.safe_stop else "fallback"
            # log transitions, not every status change; while stopped, also the reason's
            # changes (no odometry -> no reference says the odometry has arrived)
            now = now_mode if now_mode != "safe_stop" else f"{now_mode} {rep.status}"
            if now != mode[0]:
                node.get_logger().info(f"{now_mode} ({rep.status}, tick {rep.ticks})")
                mode[0] = now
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
        source = (
            f"reference {args.reference} ({reference.length:.1f} m)"
            if reference is not None
            else f"waiting for a path on {reference_topic}"
        )
        node.get_logger().info(
            f"ready: {vdef.name} at {1 / spec.dt:.0f} Hz, estimator {estimator}, {source}"
        )
        spin(node)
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
