"""Spinning a node until it is interrupted, so that an interrupt ends it cleanly.

rclpy's SIGINT / SIGTERM handler shuts the context down and wakes the executor; the nodes'
``finally`` blocks then close what they hold (a bag is finalised, a plant's statistics are
printed) and the process exits 0. The signal can land while the executor builds its wait
set; ``spin`` then raises ``RCLError: ... the given context is not valid`` instead of
``ExternalShutdownException`` (seen in this project's live runs: the sim exited 1). So
:func:`spin` treats an error raised once the context is shut down as the shutdown it is; an
error while the context is still valid is raised.
"""

from __future__ import annotations

from typing import Any

__all__ = ["spin"]


def spin(node: Any) -> None:
    """``rclpy.spin(node)`` until the node's context is shut down (by a signal, or by another
    thread). Returns normally on shutdown; raises what the callbacks raise while the context
    is valid."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        return
    except Exception:
        if node.context.ok():  # a real error, not the shutdown racing the executor's wait
            raise
