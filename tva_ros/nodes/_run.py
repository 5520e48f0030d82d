"""Common entry point of the tva nodes: init, spin, clean shutdown on Ctrl-C and SIGTERM."""
from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException


def run_node(node_class, args: list[str] | None = None) -> int:
    """Run one node until Ctrl-C / SIGTERM; a SystemExit from its constructor is a clear error."""
    rclpy.init(args=sys.argv if args is None else args)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = None
    try:
        node = node_class()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return 2
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
