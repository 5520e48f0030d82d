"""A small process supervisor behind ``tva launch`` (no ROS import; works without ``launch``).

Each node runs as a subprocess in its own process group. Its stdout and stderr are merged and
passed on line by line with a ``[name] `` prefix. SIGINT/SIGTERM received by
:func:`run_nodes` are forwarded to every group; nodes still running after ``stop_timeout``
seconds are killed. A node that exits on its own is reported with its exit code; then either
the others are shut down (``on_exit='shutdown'``) or it is restarted, up to ``max_restarts``
times (``on_exit='restart'``).
"""
from __future__ import annotations

import collections
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from types import FrameType
from typing import Callable, Deque, Literal, Mapping, Optional, Sequence, TextIO, Union

from tva_ros.core.errors import ParameterError

LOG = logging.getLogger('tva_ros.apps.launcher')

OnExit = Literal['shutdown', 'restart']
#: Where child output goes: a text stream (lines written prefixed), a callable
#: ``(name, line)`` (line without newline), or None to discard it (a tail is kept anyway).
Output = Union[TextIO, Callable[[str, str], None], None]


@dataclass(frozen=True)
class NodeSpec:
    """One node process: a name (output prefix), its argv, and env vars to add or override."""

    name: str
    argv: Sequence[str]
    env: Mapping[str, str] = field(default_factory=dict)


@dataclass
class ExitEvent:
    """An unexpected exit of a node and what the supervisor did about it."""

    name: str
    returncode: int
    action: str  # 'restart' or 'shutdown'


class _Child:
    """A running node process and the thread that pumps its output."""

    def __init__(self, spec: NodeSpec, emit: Callable[[str, str], None], tail: int) -> None:
        self.spec = spec
        self.restarts = 0
        self.tail: Deque[str] = collections.deque(maxlen=tail)
        self._emit = emit
        self.proc: Optional[subprocess.Popen[bytes]] = None
        self.reader: Optional[threading.Thread] = None

    def start(self) -> None:
        env = {**os.environ, 'PYTHONUNBUFFERED': '1', **self.spec.env}
        self.proc = subprocess.Popen(
            list(self.spec.argv), env=env, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        self.reader = threading.Thread(
            target=self._pump, args=(self.proc,), name=f'out-{self.spec.name}', daemon=True)
        self.reader.start()

    def _pump(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        for raw in iter(proc.stdout.readline, b''):
            line = raw.decode(errors='replace').rstrip('\r\n')
            self.tail.append(line)
            self._emit(self.spec.name, line)
        proc.stdout.close()

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child's whole process group, if it still runs."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def _exit_code(returncode: int) -> int:
    """Shell-style exit status: a death by signal N becomes 128 + N."""
    return 128 - returncode if returncode < 0 else returncode


class Supervisor:
    """Start, watch and stop a set of node processes; usable as a context manager.

    Call :meth:`poll` regularly (e.g. from a loop that prints a live status line): it handles
    nodes that exited and returns False once everything has stopped.
    """

    def __init__(self, specs: Sequence[NodeSpec], *, on_exit: OnExit = 'shutdown',
                 max_restarts: int = 3, output: Output = sys.stdout,
                 stop_timeout: float = 10.0, restart_delay: float = 0.5,
                 tail_lines: int = 50) -> None:
        if on_exit not in ('shutdown', 'restart'):
            raise ParameterError(f'on_exit must be shutdown or restart, not {on_exit!r}')
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ParameterError(f'node names must be unique: {names}')
        self.on_exit = on_exit
        self.max_restarts = max_restarts
        self.stop_timeout = stop_timeout
        self.restart_delay = restart_delay
        self.events: list[ExitEvent] = []
        self.returncode: Optional[int] = None
        self._output = output
        self._lock = threading.Lock()
        self._children = [_Child(s, self._emit, tail_lines) for s in specs]
        self._stopping = False

    def _emit(self, name: str, line: str) -> None:
        out = self._output
        if out is None:
            return
        if callable(out) and not hasattr(out, 'write'):
            out(name, line)
            return
        with self._lock:
            out.write(f'[{name}] {line}\n')  # type: ignore[union-attr]
            out.flush()  # type: ignore[union-attr]

    @property
    def pids(self) -> dict[str, int]:
        """Current process id of each started node."""
        return {c.spec.name: c.proc.pid for c in self._children if c.proc is not None}

    def tail(self, name: str) -> list[str]:
        """The last output lines of node ``name`` (kept even when output is discarded)."""
        return next(list(c.tail) for c in self._children if c.spec.name == name)

    def start(self) -> None:
        """Start every node."""
        for child in self._children:
            child.start()
            LOG.info('started %s (pid %d): %s', child.spec.name, child.proc.pid,  # type: ignore
                     ' '.join(child.spec.argv))

    def poll(self) -> bool:
        """Handle nodes that exited on their own; True while the set is still running."""
        if self._stopping:
            return any(c.running() for c in self._children)
        for child in self._children:
            code = None if child.proc is None else child.proc.poll()
            if code is None:
                continue
            name, status = child.spec.name, _exit_code(code)
            if self.on_exit == 'restart' and child.restarts < self.max_restarts:
                child.restarts += 1
                self.events.append(ExitEvent(name, status, 'restart'))
                LOG.warning('node %s exited unexpectedly with code %d: restart %d of %d',
                            name, status, child.restarts, self.max_restarts)
                time.sleep(self.restart_delay)
                child.start()
                continue
            self.events.append(ExitEvent(name, status, 'shutdown'))
            if status == 0:
                LOG.info('node %s finished (exit code 0): shutting down the others', name)
            else:
                LOG.error('node %s exited unexpectedly with code %d: shutting down the others',
                          name, status)
            self.returncode = status
            self.stop()
            return False
        return True

    def stop(self, sig: int = signal.SIGINT, timeout: Optional[float] = None) -> int:
        """Send ``sig`` to all nodes, wait up to ``timeout`` s, then SIGKILL; the exit code."""
        self._stopping = True
        timeout = self.stop_timeout if timeout is None else timeout
        for child in self._children:
            child.signal(sig)
        deadline = time.monotonic() + timeout
        for child in self._children:
            if child.proc is None:
                continue
            try:
                child.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                LOG.warning('node %s did not stop within %.1f s: killing it',
                            child.spec.name, timeout)
                child.signal(signal.SIGKILL)
                child.proc.wait()
        for child in self._children:
            if child.reader is not None:
                child.reader.join(timeout=2.0)
        if self.returncode is None:
            self.returncode = 0
        return self.returncode

    def __enter__(self) -> 'Supervisor':
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if any(c.running() for c in self._children):
            self.stop()


def run_nodes(specs: Sequence[NodeSpec], *, on_exit: OnExit = 'shutdown', max_restarts: int = 3,
              output: Output = sys.stdout, stop_timeout: float = 10.0,
              restart_delay: float = 0.5, poll_interval: float = 0.1) -> int:
    """Run ``specs`` until SIGINT/SIGTERM or an unexpected exit; the exit code for the CLI.

    0 after a requested stop; otherwise the exit code of the node whose exit ended the run
    (0 if it finished cleanly, 128 + N if signal N killed it).
    """
    sup = Supervisor(specs, on_exit=on_exit, max_restarts=max_restarts, output=output,
                     stop_timeout=stop_timeout, restart_delay=restart_delay)
    received: list[int] = []

    def handler(signum: int, _frame: Optional[FrameType]) -> None:
        if received:  # a second signal: do not wait any longer
            for child in sup._children:
                child.signal(signal.SIGKILL)
        received.append(signum)

    in_main = threading.current_thread() is threading.main_thread()
    previous = {}
    if in_main:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    try:
        sup.start()
        while not received and sup.poll():
            time.sleep(poll_interval)
        if received:
            LOG.info('received %s: stopping all nodes', signal.Signals(received[0]).name)
            sup.stop(received[0])
        return sup.returncode if sup.returncode is not None else 0
    finally:
        if any(c.running() for c in sup._children):
            sup.stop(signal.SIGTERM)
        for sig, old in previous.items():
            signal.signal(sig, old)
