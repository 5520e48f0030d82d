"""Common entry point of the tva nodes: init, spin, clean shutdown on Ctrl-C and SIGTERM.

The signals are handled here, not by rclpy, so that a node can finish its work before the
context goes down (the recorder drains its queues and closes the bag: nothing recorded is lost;
the solver and the monitor work off what is still queued: the end of a run is not lost).

Started by ``tva launch`` / ``tva demo``, a node stops the same clean way when the launcher's
process is gone, however it died (``launcher.watch_parent``: watchdog pipe + parent-death signal).
"""
from __future__ import annotations

import heapq
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, ParameterException
from rclpy.executors import (ConditionReachedException, ExternalShutdownException, MultiThreadedExecutor,
                             ShutdownException, SingleThreadedExecutor, TimeoutException)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription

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


#: ``TVA_EXECUTOR``: how a single-threaded node process spins. ``batched`` (the default for a node
#: with ``input_subscriptions``, the solver): :class:`BatchedInputs`; ``single``: rclpy's
#: SingleThreadedExecutor for everything; ``events``: rclpy's EventsExecutor (experimental in
#: Jazzy; with rclpy 7.1.6 it fails on any subscription whose callback takes the message info,
#: which the solver's input rule needs). ``tva bench --executor`` measures them.
EXECUTOR_ENV = 'TVA_EXECUTOR'
EXECUTORS = ('batched', 'single', 'events')
SERVICE_PERIOD_S = 0.1      # BatchedInputs: the executor's turn (timers, parameters, events) at least this often


MAX_WAKE_INTERVAL_S = 0.1   # coalescing at most this long: a cycle's added latency stays below it


def check_wake_interval_s(value: float) -> float:
    """``min_wake_interval_s`` as a float; a ValueError naming the problem unless 0 .. MAX_WAKE_INTERVAL_S."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'min_wake_interval: expected a number of seconds, got {value!r}') from None
    if math.isnan(v) or not 0.0 <= v <= MAX_WAKE_INTERVAL_S:
        raise ValueError(f'min_wake_interval {v * 1e3:g} ms outside 0 .. {MAX_WAKE_INTERVAL_S * 1e3:g} ms '
                         f'(0: no coalescing)')
    return v


def coalesced_hold_s(interval_s: float, done: int, since_s: float | None, limit: int | None) -> float:
    """How long the inputs are not waited on after a wake-up that did ``done`` units of work
    (cycles), ``since_s`` after the previous such wake-up: ``interval_s``, shortened so that at the
    rate they came (``done / since_s``) at most ``limit`` units queue meanwhile (None: no limit)."""
    if limit is None or since_s is None or done <= 0 or since_s <= 0:
        return interval_s
    return min(interval_s, max(1, int(limit)) * since_s / done)


class _ExecutorWithoutSubscriptions(SingleThreadedExecutor):
    """A SingleThreadedExecutor that leaves the subscriptions alone (BatchedInputs takes them)."""

    def can_execute(self, entity) -> bool:
        return not isinstance(entity, Subscription) and super().can_execute(entity)


class BatchedInputs:
    """Spins a node whose subscriptions are taken in batches, not one message per wake-up.

    rclpy's executor rebuilds its wait set over every entity of the node at each wake-up and
    takes one message per ready subscription, then wakes again for its own guard condition: at
    two input messages per engine cycle that is most of the solver's CPU. Here one wait set holds
    only the node's subscriptions (its inputs, and /clock with ``use_sim_time``); each wake-up
    takes every message waiting on them (the last-created subscription first, so that a pressure's
    own speed, published before it, is taken in the same pass) and hands them to their callbacks
    in publication order: a merge by source timestamp that keeps each topic's arrival order (equal
    stamps: the earlier-created subscription first), so the input rule sees what the executor
    would give it, one message at a time, and the clock is where it was when the message came.
    Everything else of the node (timers, parameter services, QoS events) stays with a
    SingleThreadedExecutor that gets a zero-timeout turn at least every ``service_period_s``
    (while input keeps coming, between two messages).

    Coalescing (``min_wake_interval_s`` > 0): on this kind of machine every wake-up costs more
    CPU than the work of a cycle (``tva_ros.bench.publish_cost``), so after a wake-up that did
    work (a node's ``flush_inputs`` returned non-zero: the solver solved a cycle) the next wait
    on the inputs starts no earlier than ``min_wake_interval_s`` after it. Meanwhile the inputs
    queue in the readers' history (their depth must hold what arrives in that time); the next
    wake-up takes them all and the node handles them as one batch (the solver: one batched
    solve, the outputs published back to back). A node's ``hold_limit()`` (the solver: what
    ``HELD_INPUT_BYTES`` of its inputs hold) shortens the hold at high rates
    (``coalesced_hold_s``). A cycle waits at most the interval; when cycles come further apart
    than it (the nominal rate) nothing waits at all. A node with
    ``flush_inputs`` is told to defer (``deferring = True``): its callbacks queue what they
    complete and ``flush_inputs`` handles it at the end of each wake-up's messages (and before
    the executor's turn, so that timers and parameter changes see every earlier cycle done).
    """

    def __init__(self, service_period_s: float = SERVICE_PERIOD_S, context=None, min_wake_interval_s: float = 0.0):
        self.executor = _ExecutorWithoutSubscriptions(context=context)
        self._context = self.executor.context
        self._nodes: list = []
        self._wait_set = None
        self._wait_size = -1
        self.service_period_s = float(service_period_s)
        self.min_wake_interval_s = check_wake_interval_s(min_wake_interval_s)
        self._next_service = 0.0
        self._hold_until = -math.inf    # coalescing: no wait on the inputs before this (monotonic s)
        self._last_work: float | None = None    # the last wake-up that did work (monotonic s)
        self.wake_ups = 0          # waits that returned messages
        self.taken = 0             # messages taken
        self.held = 0              # coalescing holds (sleeps of at most min_wake_interval_s)

    def add_node(self, node) -> bool:
        if node not in self._nodes:
            self._nodes.append(node)
            if hasattr(node, 'flush_inputs'):
                node.deferring = True
        return self.executor.add_node(node)

    def subscriptions(self) -> list:
        """The subscriptions taken here, in creation order (a node may add one, e.g. /clock)."""
        return [sub for node in self._nodes for sub in node.subscriptions]

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """Wait up to ``timeout_sec`` for messages, handle all of them, and give the executor its turn if due."""
        if time.monotonic() >= self._next_service:
            self._service()
        if not self._context.ok():
            raise ExternalShutdownException()
        start = time.monotonic()
        wait_s = self._next_service - start
        if timeout_sec is not None and timeout_sec >= 0:
            wait_s = min(wait_s, timeout_sec)
        hold_s = min(self._hold_until - start, wait_s)
        if hold_s > 0:                  # coalescing: the inputs queue in the readers' history meanwhile
            self.held += 1
            time.sleep(hold_s)
            wait_s = max(0.0, wait_s - (time.monotonic() - start))
        subs = self.subscriptions()
        if not subs:
            time.sleep(max(0.0, wait_s))
            return
        if len(subs) != self._wait_size:
            self._wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, self._context.handle)
            self._wait_size = len(subs)
        ws = self._wait_set
        with ExitStack() as handles:             # none destroyed while waited on (as rclpy's executor)
            handles.enter_context(self._context.handle)
            ws.clear_entities()
            for sub in subs:
                handles.enter_context(sub.handle)
                ws.add_subscription(sub.handle)
            ws.wait(max(0, int(wait_s * 1e9)))
        woke = time.monotonic()
        taken = self._take(subs)
        for sub, msg, info in taken:
            if sub._callback_type is Subscription.CallbackType.WithMessageInfo:
                sub.callback(msg, info)
            else:
                sub.callback(msg)
            if time.monotonic() >= self._next_service:
                self._flush()           # what the callbacks deferred, before timers and parameters
                self._service()
        if taken:
            done = self._flush()
            if self.min_wake_interval_s > 0 and done:
                since = None if self._last_work is None else woke - self._last_work
                self._hold_until = woke + coalesced_hold_s(self.min_wake_interval_s, done, since, self._hold_limit())
                self._last_work = woke

    def _hold_limit(self) -> int | None:
        """The fewest units of work the nodes let queue during a hold (``hold_limit()``; None: any)."""
        limits = [limit() for node in self._nodes if (limit := getattr(node, 'hold_limit', None)) is not None]
        limits = [x for x in limits if x is not None]
        return min(limits) if limits else None

    def _flush(self) -> int:
        """Hand the nodes' deferred work its turn (``flush_inputs``, e.g. the solver's batched
        solve of the cycles these messages completed); how much was done (a node without the
        hook: 1, every batch of messages counts)."""
        done = 0
        for node in self._nodes:
            flush = getattr(node, 'flush_inputs', None)
            done += 1 if flush is None else int(flush())
        return done

    def _take(self, subs: list) -> list:
        """Every message waiting on ``subs``, in publication order (see the class)."""
        batches = []
        for rank in range(len(subs) - 1, -1, -1):
            sub = subs[rank]
            got = []
            with sub.handle:
                while True:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                    if taken is None:
                        break
                    got.append((taken[1]['source_timestamp'], rank, sub, taken[0], taken[1]))
            if got:
                batches.append(got)
        if not batches:
            return []
        self.wake_ups += 1
        self.taken += sum(len(b) for b in batches)
        if len(batches) == 1:
            return [m[2:] for m in batches[0]]
        batches.reverse()                        # creation order: on equal stamps the earlier first
        return [m[2:] for m in heapq.merge(*batches, key=lambda m: (m[0], m[1]))]

    def _service(self, max_callbacks: int = 100) -> None:
        """The executor's turn: what is ready now (no waiting), at most ``max_callbacks`` of it."""
        self._next_service = time.monotonic() + self.service_period_s
        for _ in range(max_callbacks):
            try:
                handler, _, _ = self.executor.wait_for_ready_callbacks(timeout_sec=0)
            except (TimeoutException, ShutdownException, ConditionReachedException):
                return
            handler()
            if handler.exception() is not None:
                raise handler.exception()

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        return self.executor.shutdown(timeout_sec)


def make_executor(threads: int = 1, inputs: Sequence | None = None, min_wake_interval_s: float = 0.0):
    """The executor of a node process: multi-threaded for ``threads`` > 1; else, by ``TVA_EXECUTOR``,
    :class:`BatchedInputs` (the default for a node with input subscriptions, ``inputs``; coalescing
    wake-ups ``min_wake_interval_s`` apart), rclpy's SingleThreadedExecutor, or the EventsExecutor."""
    if threads > 1:
        return MultiThreadedExecutor(num_threads=threads)
    kind = os.environ.get(EXECUTOR_ENV, 'batched')
    if kind not in EXECUTORS:
        raise SystemExit(f'{EXECUTOR_ENV}={kind!r}: expected one of {", ".join(EXECUTORS)}')
    if kind == 'events':
        from rclpy.experimental.events_executor import EventsExecutor
        return EventsExecutor()
    if kind == 'batched' and inputs:
        return BatchedInputs(min_wake_interval_s=min_wake_interval_s)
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
        executor = make_executor(threads, getattr(node, 'input_subscriptions', None),
                                 getattr(node, 'min_wake_interval_s', 0.0))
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
