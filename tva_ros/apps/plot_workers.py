"""Warm plot processes: ``tva analyze``'s plots drawn after the last cycle by processes that
imported matplotlib and paid its first-figure costs while the analysis ran (issue 13).

The helper process (``apps.analyze_helper``) starts them before it starts any thread. The first
worker imports ``apps.plots`` and draws ``plots.warm_up`` in a thread of lower priority
(``NICE``, per thread on Linux: it takes a core only when the analysis leaves one idle), then
forks the second from itself, so both are warm. At the end ``draw`` splits the plot jobs between
them by their measured cost (``PLOT_COST``), and both draw at the same time, one per core, at the
priority of the command (an unprivileged process could not raise its priority again). A worker
never outlives its parent: the kernel kills it when its parent dies (``prctl(PR_SET_PDEATHSIG)``)
and it leaves when its pipe reaches end-of-file; it only writes PNG files, so there is nothing
to close.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import traceback
from pathlib import Path

#: The warm-up's niceness above the command's: the analysis and the helper come first.
NICE = 10
#: Seconds ``close`` waits for a worker still busy before it kills it.
CLOSE_GRACE_S = 2.0
#: Drawing cost of a plot relative to the damper plot's (CPU, warm, 5000-cycle run-up, one
#: process: order map 0.19 s, order amplitudes 0.17 s, damper and alarm timeline 0.14 s, end
#: torques 0.12 s; the measured orders taken as the order amplitudes), for ``split_jobs``.
PLOT_COST = {'order_map.png': 1.35, 'order_amplitudes.png': 1.2, 'measured_orders.png': 1.2,
             'end_torques.png': 0.9}


def split_jobs(jobs: list, parts: int) -> list[list]:
    """The plot jobs (``analyze.plot_jobs``, a handful) in ``parts`` groups whose largest cost
    (``PLOT_COST``, 1 for another plot) is the least possible, every assignment tried; each
    group in the given order."""
    import itertools
    parts = max(1, parts)
    cost = [PLOT_COST.get(j[0], 1.0) for j in jobs]
    best, best_load = None, float('inf')
    for owner in itertools.product(range(parts), repeat=len(jobs)):
        load = max((sum(c for c, o in zip(cost, owner) if o == g) for g in range(parts)), default=0.0)
        if load < best_load - 1e-9:
            best, best_load = owner, load
    return [[j for j, o in zip(jobs, best or ()) if o == g] for g in range(parts)]


class PlotWorkers:
    """``count`` warm plot processes (``start``), drawing with ``draw``, ended by ``close``."""

    def __init__(self, count: int = 2):
        self.count = max(1, int(count))
        self.pid: int | None = None               # the first worker (the others are its children)
        self.warm_nice: int | None = None         # the niceness the warm-up ran at (after a draw)
        self._conns: list = []
        self._sent: list = []                     # (pipe, plot jobs) of the workers still drawing
        self._errors: list[str] = []

    def start(self) -> 'PlotWorkers':
        """Fork the first worker; call it with no other thread running (a clean fork)."""
        from multiprocessing import Pipe
        pairs = [Pipe() for _ in range(self.count)]
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:
            for mine, _ in pairs:
                mine.close()
            _run([theirs for _, theirs in pairs], parent)      # never returns
        for _, theirs in pairs:
            theirs.close()
        self.pid, self._conns = pid, [mine for mine, _ in pairs]
        return self

    def draw(self, jobs: list, out_dir: Path) -> None:
        """Draw the plot jobs into ``out_dir``, split between the workers, and wait for them;
        raises ``RuntimeError`` naming the plots of a worker that failed (its traceback went to
        stderr)."""
        self.send(jobs, out_dir)
        self.collect()

    def send(self, jobs: list, out_dir: Path) -> None:
        """Start drawing (``draw`` without the wait: ``waiting`` are the pipes to watch, ``collect``
        the end)."""
        self._sent = []
        for conn, part in zip(self._conns, split_jobs(jobs, len(self._conns))):
            if part:
                conn.send((part, Path(out_dir)))
                self._sent.append((conn, part))

    @property
    def waiting(self) -> list:
        """The pipes of the workers still drawing (for ``multiprocessing.connection.wait``)."""
        return [conn for conn, _ in self._sent]

    def collect(self, ready: list | None = None) -> bool:
        """Read the replies of the workers done (``ready``: of ``waiting``; None: wait for all);
        True once all have replied, then ``RuntimeError`` if one failed."""
        for conn, part in list(self._sent):
            if ready is not None and conn not in ready:
                continue
            try:
                reply = conn.recv()
            except (EOFError, OSError):
                reply = ('error', 'the plot worker ended unexpectedly')
            self._sent.remove((conn, part))
            if reply[0] != 'plotted':
                self._errors.append(f'drawing {", ".join(j[0] for j in part)} failed: {reply[1]}')
            else:
                self.warm_nice = reply[1]
        if self._sent:
            return False
        if self._errors:
            errors, self._errors = self._errors, []
            raise RuntimeError('; '.join(errors))
        return True

    def close(self, grace_s: float = CLOSE_GRACE_S) -> None:
        """End the workers (they leave at their pipe's end) and reap the first one; one still busy
        after ``grace_s`` (an interrupted run: warming up or drawing) is killed, and the second
        with it (its parent-death signal): they only write PNG files."""
        for conn in self._conns:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            conn.close()
        self._conns = []
        if self.pid is None:
            return
        import time
        deadline = time.monotonic() + grace_s
        try:
            while os.waitpid(self.pid, os.WNOHANG) == (0, 0):
                if time.monotonic() > deadline:
                    os.kill(self.pid, signal.SIGKILL)
                    os.waitpid(self.pid, 0)
                    break
                time.sleep(0.01)
        except ChildProcessError:
            pass
        self.pid = None


def _die_with(parent: int) -> None:
    """SIGKILL from the kernel when ``parent`` dies (Linux); now, if it is gone already."""
    if sys.platform.startswith('linux'):
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)   # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:
        os._exit(1)


def _run(conns: list, parent: int) -> None:
    """A worker: warm up, fork the next worker (a warm copy), draw what arrives on its pipe
    until ``None`` or end-of-file, reap its child, exit."""
    code = 0
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C reaches the group: the parent ends us
        _die_with(parent)
        warm_nice: list[int] = []
        warm = threading.Thread(target=_warm_up, args=(warm_nice,), name='tva-plot-warm-up')
        warm.start()
        warm.join()                                      # no thread left: the fork below is clean
        index, child = 0, None
        while index + 1 < len(conns):
            me = os.getpid()
            pid = os.fork()
            if pid != 0:
                child = pid
                break
            conns[index].close()                         # the next worker: its own pipe only
            index += 1
            _die_with(me)
        for i, conn in enumerate(conns):
            if i != index:
                conn.close()
        _serve(conns[index], warm_nice[0] if warm_nice else None)
        if child is not None:
            os.waitpid(child, 0)
    except BaseException:                                # noqa: BLE001 - reported by the exit code
        traceback.print_exc()
        code = 1
    finally:
        os._exit(code)


def _warm_up(nice: list) -> None:
    """In a thread of lower priority (``NICE`` more: Linux sets it per thread): import the plots
    and draw ``plots.warm_up``; ``nice`` gets the niceness it ran at. A failure shows when drawing."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + NICE))
        nice.append(os.getpriority(os.PRIO_PROCESS, tid))
    except (OSError, AttributeError):                    # no per-thread priority here: at the same
        pass
    try:
        from tva_ros.apps import plots
        plots.warm_up()
    except Exception:                                    # noqa: BLE001 - raised again when drawing
        pass


def _serve(conn, warm_nice: int | None) -> None:
    from tva_ros.apps.analyze import draw_plot
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        jobs, out_dir = msg
        try:
            for job in jobs:
                draw_plot(job, out_dir)
            reply = ('plotted', warm_nice)
        except Exception as exc:                         # noqa: BLE001 - reported to the parent
            traceback.print_exc()
            reply = ('error', f'{type(exc).__name__}: {exc}')
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return
