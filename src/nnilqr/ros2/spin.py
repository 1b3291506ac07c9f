"""Spinning a node until it is interrupted, so that an interrupt always ends it cleanly.

rclpy's SIGINT / SIGTERM handler shuts the context down and wakes the executor. The nodes'
``finally`` blocks then close what they hold (a bag is finalised, a plant's statistics are
printed) and the process exits 0. Two races of that handler were seen in this project's live
runs: the signal landing while the executor built its wait set raised ``RCLError: ... the
given context is not valid`` out of ``spin`` (the node exited with status 1), and a recorder
whose wait was never woken (it had to be killed, its bag not finalised). So :func:`spin`
waits in bounded slices (a missed wake-up costs at most one slice) and treats an error raised
once the context is shut down as the shutdown it is; an error while the context is still
valid is raised.
"""

from __future__ import annotations

from typing import Any

__all__ = ["POLL_S", "spin"]

#: s, the longest single wait of the executor (the latest an interrupt is noticed)
POLL_S = 0.1


def spin(node: Any, poll_s: float = POLL_S) -> None:
    """Spin ``node`` (an rclpy node) on a single-threaded executor until its context is shut
    down: by a signal, or by another thread.

    Returns normally on shutdown; raises what the callbacks raise while the context is valid.
    """
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    context = node.context
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        while context.ok():
            executor.spin_once(timeout_sec=poll_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        return
    except Exception:
        if context.ok():  # a real error, not the shutdown racing the executor's wait
            raise
