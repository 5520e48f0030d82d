"""A small process supervisor behind ``tva launch`` (no ROS import; works without ``launch``).

Each node runs as a subprocess in its own process group. Its stdout and stderr are merged and
passed on line by line with a ``[name] `` prefix. SIGINT/SIGTERM received by
:func:`run_nodes` are forwarded to every group; nodes still running after ``stop_timeout``
seconds are killed. A node that exits on its own is reported with its exit code; then either
the others are shut down (``on_exit='shutdown'``) or it is restarted, up to ``max_restarts``
times (``on_exit='restart'``); the policy may be set per node (``NodeSpec.on_exit``).

Stopping is ordered (``stop_order``): each node gets the signal only once the ones before it
have exited, so that a downstream node (solver, monitor, recorder) can work off what is still
queued from upstream before it is stopped: the end of a run is not lost.

No node outlives the supervisor's process, however it dies (SIGKILL included): every child
inherits the read end of a *watchdog pipe* whose write end only the supervisor's process holds
(``WATCHDOG_FD_ENV``); when that process is gone the pipe reads end-of-file and the node stops
(:func:`watch_parent`, called by every tva node). This works for grandchildren as well (the fd is
inherited down the tree) and does not depend on the supervisor getting to clean up. Started from
the main thread, the children also ask the kernel for SIGTERM when their parent dies
(``prctl(PR_SET_PDEATHSIG)``, ``PDEATHSIG_ENV``).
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


#: Environment variable naming the watchdog pipe's read end in a child (see the module doc).
WATCHDOG_FD_ENV = 'TVA_WATCHDOG_FD'
#: Environment variable asking a child for a parent-death signal: the parent's pid.
PDEATHSIG_ENV = 'TVA_PDEATHSIG_PARENT'
#: Exit code of a node that cannot start (bad parameter, configuration, bag directory): not restarted.
START_ERROR = 2
#: A node whose parent is gone stops cleanly (drain, close the bag); after this long it exits hard.
ORPHAN_GRACE_S = 15.0


@dataclass(frozen=True)
class NodeSpec:
    """One node process: a name (output prefix), its argv, and env vars to add or override.

    ``on_exit`` overrides the supervisor's policy for this node; ``restart_argv(n)`` gives the
    argv of its n-th restart (e.g. a recorder restarted into a new bag directory).
    """

    name: str
    argv: Sequence[str]
    env: Mapping[str, str] = field(default_factory=dict)
    on_exit: Optional['OnExit'] = None
    restart_argv: Optional[Callable[[int], Sequence[str]]] = None


def watch_parent(on_gone: Callable[[], None], grace_s: float = ORPHAN_GRACE_S) -> bool:
    """In a child of the supervisor: call ``on_gone`` when the supervisor's process is gone.

    Reads the watchdog pipe (end-of-file = no process holds the write end any more) in a daemon
    thread and sets up the parent-death signal where asked. ``on_gone`` should start a clean
    stop; if the process still runs ``grace_s`` later it exits with code 1. Returns False when
    not started by a supervisor (nothing to watch).
    """
    watched = False
    parent = os.environ.pop(PDEATHSIG_ENV, None)
    if parent and sys.platform.startswith('linux'):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            if os.getppid() == int(parent):      # a direct child (a grandchild relies on the pipe)
                libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
                if os.getppid() != int(parent):  # the parent died just before the prctl: act now
                    os.kill(os.getpid(), signal.SIGTERM)
                watched = True
        except (OSError, ValueError, AttributeError):
            pass
    fd_text = os.environ.get(WATCHDOG_FD_ENV)
    if fd_text:
        try:
            fd = int(fd_text)
            os.fstat(fd)
        except (ValueError, OSError):
            return watched
        os.environ.pop(WATCHDOG_FD_ENV)       # not for this node's own children

        def watch() -> None:
            try:
                while os.read(fd, 1):
                    pass
            except OSError:
                pass
            LOG.warning('the launcher is gone: stopping')
            on_gone()
            time.sleep(grace_s)
            os._exit(1)
        threading.Thread(target=watch, name='tva-watchdog', daemon=True).start()
        watched = True
    return watched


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
        self.argv: Sequence[str] = spec.argv
        self.restarts = 0
        self.tail: Deque[str] = collections.deque(maxlen=tail)
        self._emit = emit
        self.proc: Optional[subprocess.Popen[bytes]] = None
        self.reader: Optional[threading.Thread] = None

    def start(self, watchdog_fd: Optional[int] = None) -> None:
        env = {**os.environ, 'PYTHONUNBUFFERED': '1', **self.spec.env}
        env.pop(WATCHDOG_FD_ENV, None)
        env.pop(PDEATHSIG_ENV, None)
        if watchdog_fd is not None:
            env[WATCHDOG_FD_ENV] = str(watchdog_fd)
        # the parent-death signal follows the thread that forks: only from the main thread
        if threading.current_thread() is threading.main_thread():
            env[PDEATHSIG_ENV] = str(os.getpid())
        self.proc = subprocess.Popen(
            list(self.argv), env=env, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
            pass_fds=() if watchdog_fd is None else (watchdog_fd,))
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
                 tail_lines: int = 50, stop_order: Optional[Sequence[str]] = None) -> None:
        for policy in (on_exit, *(s.on_exit for s in specs if s.on_exit is not None)):
            if policy not in ('shutdown', 'restart'):
                raise ParameterError(f'on_exit must be shutdown or restart, not {policy!r}')
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ParameterError(f'node names must be unique: {names}')
        order = list(names if stop_order is None else stop_order)
        unknown = [n for n in order if n not in names]
        if unknown:
            raise ParameterError(f'stop_order names unknown nodes {unknown} (nodes: {names})')
        self.stop_order = order + [n for n in names if n not in order]
        self._watchdog: Optional[tuple[int, int]] = None
        self.specs = list(specs)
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

    def _watchdog_fd(self) -> int:
        """Read end of the watchdog pipe (created once; the write end stays in this process only)."""
        if self._watchdog is None:
            self._watchdog = os.pipe()        # both non-inheritable: only pass_fds passes the read end
        return self._watchdog[0]

    def policy(self, name: str) -> OnExit:
        """What happens when node ``name`` exits on its own: 'restart' or 'shutdown'."""
        spec = next(c.spec for c in self._children if c.spec.name == name)
        return spec.on_exit or self.on_exit

    def start(self) -> None:
        """Start every node."""
        for child in self._children:
            child.start(self._watchdog_fd())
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
            # exit code 2 is a start error (bad parameter or configuration): a restart cannot help
            if self.policy(name) == 'restart' and child.restarts < self.max_restarts and status != START_ERROR:
                child.restarts += 1
                self.events.append(ExitEvent(name, status, 'restart'))
                LOG.warning('node %s exited unexpectedly with code %d: restart %d of %d',
                            name, status, child.restarts, self.max_restarts)
                time.sleep(self.restart_delay)
                if child.spec.restart_argv is not None:
                    child.argv = list(child.spec.restart_argv(child.restarts))
                child.start(self._watchdog_fd())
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
        """Stop the nodes in ``stop_order``; the exit code.

        Each node gets ``sig`` once the ones before it have exited (so it can work off what they
        sent), and up to ``timeout`` s to exit before it is SIGKILLed.
        """
        self._stopping = True
        timeout = self.stop_timeout if timeout is None else timeout
        by_name = {c.spec.name: c for c in self._children}
        for child in (by_name[n] for n in self.stop_order):
            if child.proc is None:
                continue
            child.signal(sig)
            try:
                child.proc.wait(timeout)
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

    def kill(self) -> None:
        """SIGKILL every node at once (a second Ctrl-C: do not wait any longer)."""
        for child in self._children:
            child.signal(signal.SIGKILL)

    def __enter__(self) -> 'Supervisor':
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if any(c.running() for c in self._children):
            self.stop()
        self.close()

    def close(self) -> None:
        """Close the watchdog pipe (nodes still running then stop on their own)."""
        if self._watchdog is not None:
            for fd in self._watchdog:
                os.close(fd)
            self._watchdog = None


def run_nodes(specs: Sequence[NodeSpec], *, on_exit: OnExit = 'shutdown', max_restarts: int = 3,
              output: Output = sys.stdout, stop_timeout: float = 10.0,
              restart_delay: float = 0.5, poll_interval: float = 0.1,
              stop_order: Optional[Sequence[str]] = None) -> int:
    """Run ``specs`` until SIGINT/SIGTERM or an unexpected exit; the exit code for the CLI.

    0 after a requested stop; otherwise the exit code of the node whose exit ended the run
    (0 if it finished cleanly, 128 + N if signal N killed it).
    """
    sup = Supervisor(specs, on_exit=on_exit, max_restarts=max_restarts, output=output,
                     stop_timeout=stop_timeout, restart_delay=restart_delay, stop_order=stop_order)
    received: list[int] = []

    def handler(signum: int, _frame: Optional[FrameType]) -> None:
        if received:  # a second signal: do not wait any longer
            sup.kill()
        received.append(signum)

    in_main = threading.current_thread() is threading.main_thread()
    previous = {}
    if in_main:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):   # SIGHUP: a dropped ssh session
            previous[sig] = signal.signal(sig, handler)
    try:
        sup.start()
        while not received and sup.poll():
            time.sleep(poll_interval)
        if received:
            LOG.info('received %s: stopping all nodes', signal.Signals(received[0]).name)
            sup.stop(signal.SIGINT if received[0] == signal.SIGHUP else received[0])
        return sup.returncode if sup.returncode is not None else 0
    finally:
        if any(c.running() for c in sup._children):
            sup.stop(signal.SIGTERM)
        sup.close()
        for sig, old in previous.items():
            signal.signal(sig, old)
