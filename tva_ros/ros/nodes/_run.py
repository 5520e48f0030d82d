"""Common entry point of the tva nodes: init, spin, clean shutdown on Ctrl-C and SIGTERM.

The signals are handled here, not by rclpy, so that a node can finish its work before the
context goes down (the recorder drains its queues and closes the bag: nothing recorded is lost;
the solver and the monitor work off what is still queued: the end of a run is not lost).

Started by ``tva launch`` / ``tva demo``, a node stops the same clean way when the launcher's
process is gone, however it died (``launcher.watch_parent``: watchdog pipe + parent-death signal).
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from tva_ros.apps.launcher import watch_parent

DRAIN_QUIET_S = 0.3          # drain until nothing was handled for this long ...
DRAIN_MAX_S = 10.0           # ... but no longer than this


@dataclass(frozen=True)
class Param:
    """One row of a node's parameter table: name, default, what it means, its range."""
    name: str
    default: Any
    description: str
    range: tuple[float, float] | None = None     # inclusive; a float or integer range by the default's type
    read_only: bool = False

    def descriptor(self):
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
        d = ParameterDescriptor(description=self.description, read_only=self.read_only)
        if self.range is not None:
            lo, hi = self.range
            if isinstance(self.default, bool) or not isinstance(self.default, (int, float)):
                raise TypeError(f'parameter {self.name}: a range needs a numeric default')
            if isinstance(self.default, int):
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
            else:
                d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi))]
        return d


def declare_table(node, table: tuple[Param, ...]) -> None:
    """Declare every parameter of a node's table (``declare_checked`` each: bad values exit 2)."""
    for p in table:
        declare_checked(node, p.name, p.default, p.descriptor())


def declare_checked(node, name: str, default, descriptor):
    """declare_parameter; a wrong type or value at start exits (code 2) with the parameter named."""
    label = node.get_name()
    try:
        return node.declare_parameter(name, default, descriptor)
    except InvalidParameterTypeException as exc:
        kind = 'a float, written with a decimal point (e.g. 1.0)' if isinstance(default, float) \
            else type(default).__name__
        raise SystemExit(f'{label}: parameter {name}: wrong type ({exc}); expected {kind}') from None
    except InvalidParameterValueException as exc:
        raise SystemExit(f'{label}: parameter {name}: invalid value: {exc}') from None
    except ParameterException as exc:
        raise SystemExit(f'{label}: parameter {name}: {exc}') from None


def drain_until_quiet(executor, progress: Callable[[], int], quiet_s: float = DRAIN_QUIET_S,
                      max_s: float = DRAIN_MAX_S) -> int:
    """Spin until ``progress()`` (a count of handled messages) stayed the same for ``quiet_s``.

    What the reader queues still hold when the stop comes is handled, not dropped. Returns how
    many messages were handled while draining.
    """
    start = progress()
    deadline = time.monotonic() + max_s
    last, quiet_since = start, time.monotonic()
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        now_count = progress()
        if now_count != last:
            last, quiet_since = now_count, time.monotonic()
        elif time.monotonic() - quiet_since > quiet_s:
            break
    return last - start


#: ``TVA_EXECUTOR=events``: single-threaded nodes spin rclpy's EventsExecutor (experimental in
#: Jazzy: events from the middleware's callbacks instead of a wait set rebuilt on every wake-up);
#: ``tva bench`` measures both.
EXECUTOR_ENV = 'TVA_EXECUTOR'


def make_executor(threads: int = 1):
    """The executor of a node process: multi-threaded for ``threads`` > 1, else single-threaded
    or, with ``TVA_EXECUTOR=events``, the EventsExecutor."""
    if threads > 1:
        return MultiThreadedExecutor(num_threads=threads)
    kind = os.environ.get(EXECUTOR_ENV, 'single')
    if kind == 'events':
        from rclpy.experimental.events_executor import EventsExecutor
        return EventsExecutor()
    if kind != 'single':
        raise SystemExit(f'{EXECUTOR_ENV}={kind!r}: expected single or events')
    return SingleThreadedExecutor()


def run_node(node_class, args: list[str] | None = None, threads: int = 1) -> int:
    """Run one node until Ctrl-C / SIGTERM; a SystemExit from its constructor is a clear error.

    ``threads`` > 1 spins a multi-threaded executor, so that callback groups run concurrently.
    Before shutting down, ``node.drain(executor)`` runs if the node has it (else, for a node with
    ``progress()``, :func:`drain_until_quiet`), then ``node.close()``.
    Exit code: 2 for a start error (logged), else the node's ``exit_code`` (0 if it has none).
    """
    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    watch_parent(stop.set)
    node = None
    try:
        node = node_class()
        executor = make_executor(threads)
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok() and not getattr(node, 'finished', threading.Event()).is_set():
            executor.spin_once(timeout_sec=0.1)
        drain = getattr(node, 'drain', None)
        progress = getattr(node, 'progress', None)
        if drain is not None:
            drain(executor)
        elif progress is not None:
            drain_until_quiet(executor, progress)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        if exc.code not in (None, 0):
            rclpy.logging.get_logger('tva').error(str(exc))     # the message names node and problem
            return 2
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return int(getattr(node, 'exit_code', 0))         # a node may fail after its start (source: 1)
