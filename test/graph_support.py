"""Shared support for the tests that run node processes over real DDS.

``SpinningNode``: a test node in its own rclpy Context, spun in a thread. ``NodeGraph``: node
processes under Supervisors, their output collected, always stopped. ``write_params``: a ROS 2
parameter file. Diagnostics helpers ``level_of`` and ``kv``.
"""
from __future__ import annotations

import signal
import subprocess
import threading
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from tva_ros.apps.launcher import NodeSpec, Supervisor


class SpinningNode:
    """A node in its own Context, spun by a daemon thread until ``close()``.

    An exception in a callback is not swallowed: it is kept, spinning goes on, and the test fails
    with its traceback at the next ``check()``, ``NodeGraph.wait`` or ``close()`` (a broken
    callback must not show up only as a timeout, or not at all).
    """

    _alive: list['SpinningNode'] = []

    def __init__(self, name: str):
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._spin, name=f'{name}-spin', daemon=True)
        self._thread.start()
        SpinningNode._alive.append(self)

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:                                   # noqa: BLE001 - kept for the test
                if not self.context.ok():                       # shut down while spinning: the end
                    return
                self.errors.append(traceback.format_exc())

    def check(self) -> None:
        """AssertionError with the traceback of the first callback exception, if there was one."""
        if self.errors:
            raise AssertionError(f'{len(self.errors)} exception(s) in callbacks of {self.node.get_name()}:\n'
                                 f'{self.errors[0]}')

    @classmethod
    def check_all(cls) -> None:
        for n in list(cls._alive):
            n.check()

    def close(self) -> None:
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=5.0)
        if self in SpinningNode._alive:
            SpinningNode._alive.remove(self)
        self.check()


class NodeGraph:
    """Node processes under Supervisors; output of every node collected; stopped by ``stop()``.

    While waiting, ``wait`` either polls the supervisors (``poll_supervisors``: a node that exits
    is handled as configured, e.g. restarted) or fails at once when a node exits.
    """

    def __init__(self, *, poll_supervisors: bool = False, stop_timeout_s: float = 10.0) -> None:
        self.sups: list[Supervisor] = []
        self.lines: list[str] = []
        self.poll_supervisors = poll_supervisors
        self.stop_timeout_s = stop_timeout_s
        self._lock = threading.Lock()

    def _out(self, name: str, line: str) -> None:
        with self._lock:
            self.lines.append(f'[{name}] {line}')

    def start(self, specs: list[NodeSpec], **kw: Any) -> Supervisor:
        sup = Supervisor(specs, output=self._out, stop_timeout=self.stop_timeout_s, **kw)
        self.sups.append(sup)
        sup.start()
        return sup

    def output(self, last: int = 80) -> str:
        with self._lock:
            return '\n'.join(self.lines[-last:])

    def text(self) -> str:
        with self._lock:
            return '\n'.join(self.lines)

    def check_running(self) -> None:
        for sup in self.sups:
            for child in sup._children:
                code = None if child.proc is None else child.proc.poll()
                if code is not None:
                    raise AssertionError(f'node {child.spec.name} exited with code {code}:\n{self.output()}')

    def wait(self, cond: Callable[[], Any], timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.poll_supervisors:
                for sup in self.sups:
                    sup.poll()
            SpinningNode.check_all()
            value = cond()
            if value:
                return value
            if not self.poll_supervisors:
                self.check_running()
            time.sleep(0.01)
        raise AssertionError(f'timed out after {timeout:.0f} s waiting for {what}\n--- node output ---\n'
                             f'{self.output()}')

    def stop(self, sig: int = signal.SIGINT) -> list[int]:
        """Stop in reverse start order (the source, started last, first); the exit codes."""
        return [sup.stop(sig) for sup in reversed(self.sups)]

    def exit_codes(self) -> dict[str, int | None]:
        return {c.spec.name: (None if c.proc is None else c.proc.returncode) for s in self.sups for c in s._children}


def wait_quiet(items: list, expected: int, quiet_s: float, timeout_s: float) -> None:
    """Until ``expected`` items arrived, or none arrived for ``quiet_s`` (best effort may lose
    some: the caller checks what came), or ``timeout_s`` passed."""
    deadline = time.monotonic() + timeout_s
    last, t_last = len(items), time.monotonic()
    while len(items) < expected and time.monotonic() < deadline:
        time.sleep(0.05)
        if len(items) != last:
            last, t_last = len(items), time.monotonic()
        elif time.monotonic() - t_last > quiet_s:
            return


def by_name(specs: list[NodeSpec], *names: str) -> list[NodeSpec]:
    return [s for s in specs if s.name in names]


def _yaml_value(v: Any) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)                        # always with a decimal point: ROS types floats strictly
    if isinstance(v, int):
        return str(v)
    return f"'{v}'"


def write_params(path: Path, common: dict[str, Any], **nodes: dict[str, Any]) -> Path:
    """A ROS 2 parameter file: ``/**`` (common) and one section per node (tva_source, ...)."""
    lines = ['/**:', '  ros__parameters:'] + [f'    {k}: {_yaml_value(v)}' for k, v in common.items()]
    for node, params in nodes.items():
        lines += [f'{node}:', '  ros__parameters:'] + [f'    {k}: {_yaml_value(v)}' for k, v in params.items()]
    path.write_text('\n'.join(lines) + '\n')
    return path


def level_of(status) -> bytes:
    """DiagnosticStatus.level as bytes (comparable with DiagnosticStatus.OK etc.)."""
    return status.level if isinstance(status.level, bytes) else bytes([status.level])


def kv(status) -> dict[str, str]:
    return {v.key: v.value for v in status.values}


@contextmanager
def recording_solver(context) -> Iterator[Any]:
    """A SolverNode in ``context``, in-process, whose ``solved`` lists the speed of every cycle it
    published (the input rules are driven through its subscription callbacks)."""
    from tva_ros.ros.nodes.solver import SolverNode
    node = SolverNode(context=context)
    node.solved = []
    publish = node.publish_results
    node.publish_results = lambda r, ms: (node.solved.append(float(r.speed_rpm[0])), publish(r, ms))
    try:
        yield node
    finally:
        node.destroy_node()


def wait_matched(pubs, timeout_s: float = 20.0) -> None:
    """Until every publisher has a subscriber, then the discovery settle time."""
    from tva_ros.ros import topics as T
    deadline = time.monotonic() + timeout_s
    while not all(p.get_subscription_count() for p in pubs):
        if time.monotonic() > deadline:
            raise AssertionError('publishers not matched')
        time.sleep(0.02)
    time.sleep(T.DISCOVERY_SETTLE_S)


def interrupt(proc, timeout_s: float) -> None:
    """Ctrl-C to a child process still running (it drains and closes what it writes), then a kill
    if it has not ended within ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
