"""The second process of ``tva analyze``: the work that does not depend on the sequential state.

The analysis itself (read, pair, solve, condition pipeline, alarm state) is one sequence; three
parts of the command hang off it and need only what they are sent, so they run in a forked
helper process on the spare core (issue 13):

- the barred-range predictions with the envelope's advice (``BarredPrediction``: inputs the
  chunk's times and speeds and the due cycles' pressures, outputs the ranges, small);
- the results bag (``ResultsBagWriter``: the messages' encoding, compression and writes), fed
  per batch with the solved arrays, the input records copied from its own reader of the bag
  (``_InputCopy``), and optionally ``cycles.csv`` / ``amplitudes.csv`` (``CycleTables``);
- the plots at the end, drawn by its two warm plot workers (``apps.plot_workers``, forked at its
  start; ``TVA_HELPER_PLOTS`` names those drawn there if the main process should draw the others).

The same classes do the same work in one process (``TVA_ANALYZE_PROCESSES=1``, one usable core,
a fleet worker): the outputs are byte-identical either way (tested).

Two pipes: predictions (request, reply, in order) and outputs (one way, but for the reply to
``close`` and an error report). The helper serves a prediction first when both wait. It never
outlives the command: the parent's death closes the pipes (end-of-file: the helper closes the
results bag, readable, and exits) and, as in ``apps.launcher``, the kernel sends it SIGTERM
(``prctl(PR_SET_PDEATHSIG)``), after which it has ``ORPHAN_GRACE_S`` to close the bag. Ctrl-C
reaches the whole process group: the helper ignores SIGINT and is stopped by its parent, which
closes the bag as in one process. An error in the helper is raised by the parent as
``HelperError`` naming the stage.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

from tva_ros.apps.plot_workers import PlotWorkers
from tva_ros.core.errors import TvaError

#: Environment variable: the processes ``tva analyze`` may use (1: everything in one process).
PROCESSES_ENV = 'TVA_ANALYZE_PROCESSES'
#: After the parent is gone, the helper has this long to close the results bag, then exits hard.
ORPHAN_GRACE_S = 15.0
#: Environment variable: the plots the helper draws, comma-separated file names (the main
#: process draws the others at the same time, having imported matplotlib in a thread during
#: the analysis); ``all``: every plot, two at a time (the helper's warm plot workers,
#: ``apps.plot_workers``), and the main process never imports matplotlib; unset: ``all``, unless the main
#: process waited for the helper's predictions longer than ``WAIT_FOR_SPLIT_S`` (the helper is
#: the longer of the two: then ``SPLIT_PLOTS``, matplotlib imported here while it waits).
PLOTS_ENV = 'TVA_HELPER_PLOTS'
#: The helper's plots when the main process draws some: about half of the drawing.
SPLIT_PLOTS = ('order_map.png', 'damper.png')
#: Seconds of waiting for predictions after which the main process draws some plots itself.
WAIT_FOR_SPLIT_S = 0.5
#: The streamed outputs the helper writes besides the predictions (the others stay in the main
#: process): measured, README "tva analyze, end to end".
#: ``TVA_HELPER_BAG``: ``1`` (the default) the helper encodes and writes the results bag, fed
#: the solved arrays, and copies the input records from its own reader of the bag
#: (``_InputCopy``: the main process reads no payload for it, and none goes through the pipe);
#: ``writes`` the main process encodes the records and the helper compresses and writes them
#: (``RemoteBag``); ``0`` the main process does both (a thread of its own for the writes).
#: ``TVA_HELPER_TABLES=1``: the helper writes cycles.csv and amplitudes.csv as well.
HELPER_OUTPUTS = {'results bag': os.environ.get('TVA_HELPER_BAG', '1') == '1',
                  'bag writes': os.environ.get('TVA_HELPER_BAG', '1') == 'writes',
                  'tables': os.environ.get('TVA_HELPER_TABLES', '0') == '1'}


#: The stage a request to the helper belongs to (its errors are named by it); others: the request's kind.
STAGES = {'results_bag': 'results bag', 'inputs': 'results bag', 'cycles': 'results bag',
          'bag_open': 'results bag', 'records': 'results bag'}


def stage_of(kind: str) -> str:
    """The stage of a request of this kind (``STAGES``, else the kind itself: 'tables', 'plots')."""
    return STAGES.get(kind, kind)


def helper_plots(names: list[str], split: bool = False) -> set[str]:
    """Of the plot files ``names``, those the helper draws (``TVA_HELPER_PLOTS``; unset: all of
    them, or with ``split`` those of ``SPLIT_PLOTS``)."""
    text = os.environ.get(PLOTS_ENV, '').strip()
    if text == 'all' or (not text and not split):
        return set(names)
    chosen = SPLIT_PLOTS if not text else [n.strip() for n in text.split(',')]
    return set(chosen) & set(names)


class HelperError(TvaError, RuntimeError):
    """A stage of ``tva analyze`` failed in the helper process (its traceback went to stderr)."""


def analyze_processes(processes: int | None = None) -> int:
    """How many processes ``tva analyze`` uses: ``processes`` if given, else
    ``TVA_ANALYZE_PROCESSES``, else 2 when this process may run on two cores or more
    (``os.sched_getaffinity``) and has no other thread yet (the helper is forked: a thread's
    lock taken at the fork would stay taken in the child), else 1. More than 2 is 2: the work
    splits into two streams."""
    if processes is None and threading.active_count() > 1 and not os.environ.get(PROCESSES_ENV, '').strip():
        return 1
    if processes is None:
        text = os.environ.get(PROCESSES_ENV, '').strip()
        if text:
            try:
                processes = int(text)
            except ValueError:
                raise TvaError(f'{PROCESSES_ENV}={text!r}: not a whole number of processes') from None
        else:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else (os.cpu_count() or 1)
            processes = 2 if cores >= 2 else 1
    if processes < 1:
        raise TvaError(f'analysis processes must be at least 1, got {processes}')
    if not hasattr(os, 'fork'):
        return 1
    return min(int(processes), 2)


class Helper:
    """The parent's side of the helper process (started by ``start``, ended by ``close``).

    Requests are sent by a thread per pipe (``OrderedWorker``): a batch's raw messages are megabytes,
    and the analysis must not wait while the helper is busy with the previous batch."""

    def __init__(self, plots: bool = False):
        self.plots = plots
        self.pid: int | None = None
        self.timings: dict[str, float] = {}        # the helper's CPU seconds per stage (after close)
        self.peak_rss_mb: float | None = None      # the helper's peak resident memory (after close)
        self._proc = None
        self._pred = self._out = None
        self._pred_tx = self._out_tx = None
        self._pending = 0                          # prediction requests not yet answered
        self._error: tuple | None = None           # the first failure reported
        self._setup: list = []                     # requests made before start
        self._finishing = self._finished = self._closed = False
        self.has_tables = False
        self.waited_s = 0.0                        # spent waiting for predictions (``advised``)
        self._import: threading.Thread | None = None   # matplotlib imported here (the plots split)

    # -- life cycle
    def start(self, solver, monitor, settings) -> None:
        """Fork the helper with the analysis' solver, condition monitor (static parts: the message
        layouts) and monitor settings: copies of the same objects, so the same outputs."""
        import multiprocessing
        ctx = multiprocessing.get_context('fork')
        self._pred, child_pred = ctx.Pipe()
        self._out, child_out = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, name='tva-analyze-helper', daemon=True,
                                 args=(child_pred, child_out, (self._pred, self._out), os.getpid(), solver,
                                       monitor, settings, self.plots))
        self._proc.start()                       # before any thread of ours: a clean fork
        child_pred.close()
        child_out.close()
        self.pid = self._proc.pid
        self._pred_tx, self._out_tx = (OrderedWorker(c.send, 'tva-helper-send', 3) for c in (self._pred, self._out))
        if self.plots and os.environ.get(PLOTS_ENV, '').strip() not in ('', 'all'):
            self._start_import()   # this process draws some plots: matplotlib imported meanwhile
        for msg in self._setup:
            self._send(msg)
        self._setup = []

    def finish_outputs(self, ok: bool = True) -> None:
        """The analysis is over: the helper closes the results bag (``ok=False``: nothing
        analysed, removed) and the tables once it has written what it was sent (no wait here)."""
        if self._proc is None or self._finishing:
            return
        self._finishing = True
        try:
            self._out_tx.put(('close', ok))
        except (BrokenPipeError, OSError):
            pass                                   # close() reports the helper's end

    def close(self, raise_errors: bool = True) -> None:
        """Wait until the helper's outputs are finished and end the process; raises
        ``HelperError`` if a stage failed there (not yet raised, and ``raise_errors``)."""
        if self._proc is None or self._closed:
            return
        self._closed = True
        raised = self._error is not None
        try:
            while self._pending:                   # answers nobody will read (an interrupted run)
                self._pending -= 1
                self._recv(self._pred, 'barred-range prediction')
            self.finish_outputs(ok=True)
            while not self._finished:
                self._reply('results bag')
            self._out_tx.put(('exit',))
            self._out_tx.join(raise_error=False)
            self._pred_tx.join(raise_error=False)
        except HelperError as exc:
            self._error = self._error or ('error', 'results bag', str(exc).split(': ', 1)[-1])
        finally:
            for conn in (self._pred, self._out):
                conn.close()
            self._proc.join(timeout=ORPHAN_GRACE_S)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
        if self._error is not None and not raised and raise_errors:
            raise HelperError(f'{self._error[1]} failed in the helper process: {self._error[2]}')

    def _reply(self, stage: str) -> tuple:
        """The next reply on the outputs pipe, filed: 'closed' (the helper's CPU per stage),
        'plotted', or an error (kept: the first one is raised)."""
        reply = self._recv(self._out, stage)
        if reply[0] == 'closed':
            self._finished = True
            self.timings, self.peak_rss_mb = reply[1], reply[2]
        elif reply[0] == 'error':
            self._error = self._error or reply
        return reply

    def _recv(self, conn, stage: str):
        try:
            return conn.recv()
        except (EOFError, OSError):
            self._gone(stage)

    def _gone(self, stage: str) -> None:
        """Raise: the helper process ended while ``stage`` needed it (its exit code, once known)."""
        self._proc.join(timeout=5.0)
        error = ('error', stage, f'it ended unexpectedly (exit code {self._proc.exitcode})')
        self._error = self._error or error
        raise HelperError(f'{stage} failed in the helper process: {error[2]}') from None

    def _raise(self, reply) -> None:
        self._error = self._error or reply
        raise HelperError(f'{reply[1]} failed in the helper process: {reply[2]}')

    def _send(self, msg) -> None:
        if self._proc is None:                     # before start: sent by start
            self._setup.append(msg)
            return
        stage = stage_of(msg[0])
        while self._out.poll():                    # a failure the helper reported meanwhile
            if self._reply(stage)[0] == 'error':
                self._raise(self._error)
        try:
            self._out_tx.put(msg)
        except (BrokenPipeError, OSError):
            self._gone(stage)

    # -- predictions
    def predict(self, time_s, speed_rpm, due: list[int], pressure_bar, model_film_C) -> None:
        """Ask for the next chunk's ``BarredPrediction.chunk`` (answered by ``advised``, in order)."""
        films = None if model_film_C is None else {i: float(model_film_C[i]) for i in due}
        try:
            self._pred_tx.put(('predict', time_s, speed_rpm, due, {i: pressure_bar[i] for i in due}, films))
        except (BrokenPipeError, OSError):
            self._gone('barred-range prediction')
        self._pending += 1

    def advised(self) -> dict:
        """The answer to the oldest ``predict`` not yet read. Once this process has waited for
        them longer than ``WAIT_FOR_SPLIT_S`` (the helper is the longer of the two), it imports
        matplotlib in a thread while it waits, and draws some of the plots (``split_plots``)."""
        self._pending -= 1
        t0 = time.perf_counter()
        reply = self._recv(self._pred, 'barred-range prediction')
        self.waited_s += time.perf_counter() - t0
        if self.plots and self.waited_s > WAIT_FOR_SPLIT_S and not os.environ.get(PLOTS_ENV, '').strip():
            self._start_import()
        if reply[0] == 'error':
            self._raise(reply)
        return reply[1]

    def _start_import(self) -> None:
        if self._import is None:
            self._import = threading.Thread(target=_import_plots, name='tva-import-plots', daemon=True)
            self._import.start()

    def split_plots(self) -> bool:
        """Whether this process draws some of the plots: it imported matplotlib (waited for the
        import to finish)."""
        if self._import is None:
            return False
        self._import.join()
        return True

    # -- outputs
    def results_bag(self, path: Path, source: tuple) -> None:
        """The helper writes the results bag at ``path``; ``source`` (input bag path, remap, the
        wanted topics and types): it copies the input records from its own reader of that bag
        (``analyze.input_records``), as ``inputs`` says, so that they do not go through the pipe."""
        self._send(('results_bag', Path(path), source))

    def tables(self, out_dir: Path, config) -> None:
        """Write cycles.csv and amplitudes.csv (``CycleTables``) of the batches sent (``cycles``)."""
        self.has_tables = True
        self._send(('tables', Path(out_dir), config))

    def inputs(self, read: int, skipped: list[int]) -> None:
        """The next batch's input records: the next ``read`` records of the helper's reader but
        the ``skipped`` ones (positions among them: undecodable, left out as ``stream_cycles``
        leaves them out)."""
        self._send(('inputs', read, skipped))

    def bag_writes(self, path: Path) -> 'RemoteBag':
        """The results bag at ``path`` written by the helper from records encoded here: what
        ``analyze.ResultsBagWriter(bag=)`` takes instead of its ``BagWriter``."""
        return RemoteBag(self, Path(path))

    def cycles(self, batch, new_changes: list) -> None:
        """One solved batch (``analyze.SolvedBatch``: results, stamps, levels, condition) and the
        alarm changes made since the previous one."""
        self._send(('cycles', batch.first, batch.time_s, batch.time_ns, batch.results, batch.levels,
                    batch.condition, new_changes))

    def draw(self, jobs: list, out_dir: Path) -> None:
        """Draw these plot jobs (``analyze.plot_jobs``) in the helper; ``drawn`` waits for them."""
        self._send(('plots', jobs, Path(out_dir)))

    def drawn(self) -> None:
        while True:
            reply = self._reply('plots')
            if reply[0] == 'error':
                self._raise(reply)
            if reply[0] == 'plotted':
                return


def picklable_records(records: list) -> list:
    """(topic, log time, payload[, publish time]) records with their payloads as bytes: those read
    from a bag are views of its chunks, which a pipe cannot send."""
    return [(r[0], r[1], bytes(r[2])) + tuple(r[3:]) for r in records]


class RemoteBag:
    """The parent's side of a results bag written by the helper: ``add_topic`` as
    ``bags.BagWriter``'s (sent with the first records), ``put`` the records of ``analyze.write_records``
    (a list of (topic, log time, CDR bytes[, publish time]), or ``RowRecords``), in order.
    The helper closes the bag at ``Helper.finish_outputs`` (with ``ok=False``, removes it)."""

    def __init__(self, helper: Helper, path: Path):
        self.helper, self.path = helper, path
        self._topics: list[tuple] = []
        self._opened = False

    def __enter__(self) -> 'RemoteBag':
        return self

    def __exit__(self, *exc) -> None:
        """Nothing to do here: the helper closes the bag."""

    def add_topic(self, name: str, msgtype: str, qos) -> None:
        if self._opened:
            raise RuntimeError(f'{self.path}: topic {name} added after the first records')
        self._topics.append((name, msgtype, qos))

    def put(self, records: list) -> None:
        if not self._opened:
            self.helper._send(('bag_open', self.path, self._topics))
            self._opened = True
        self.helper._send(('records', picklable_records(records) if isinstance(records, list) else records))

    def join(self, raise_error: bool = True) -> None:
        """The records are sent in order through the helper's pipe: nothing to wait for here."""


def _import_plots() -> None:
    """Import ``apps.plots`` (matplotlib); a failure shows when the plots are drawn."""
    try:
        import tva_ros.apps.plots  # noqa: F401
    except Exception:              # noqa: BLE001 - raised again by the import of write_plots
        pass


class OrderedWorker:
    """``call(item)`` for each ``put`` item, in order, in a thread of its own, from a bounded
    queue (memory flat: a few items); a failure there is raised by the next ``put`` (once) and,
    with ``raise_error``, by ``join``. The results bag's writes (``BagWriter.write_many``: chunk
    compression and file writes release the GIL) and the helper's pipe sends use it."""

    def __init__(self, call, name: str, depth: int):
        import queue
        self._call = call
        self._queue: 'queue.Queue' = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._drain, name=name, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is None:
                try:
                    self._call(item)
                except BaseException as exc:      # noqa: BLE001 - kept for the caller's thread
                    self._error = exc

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def put(self, item) -> None:
        self._raise()
        self._queue.put(item)

    def join(self, raise_error: bool = True) -> None:
        """Wait until every item is handled (then what it writes to can be closed)."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        if raise_error:
            self._raise()


def _die_with_parent(parent: int, on_gone) -> None:
    """SIGTERM from the kernel when the parent dies (Linux), handled as the pipes' end-of-file:
    ``on_gone`` in a thread, then a hard exit after ``ORPHAN_GRACE_S``."""
    def gone(*_):
        def hard_exit():
            time.sleep(ORPHAN_GRACE_S)
            os._exit(1)
        threading.Thread(target=hard_exit, daemon=True).start()
        threading.Thread(target=on_gone, daemon=True).start()
    signal.signal(signal.SIGTERM, gone)
    if sys.platform.startswith('linux'):
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)          # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:                                   # the parent died before the prctl
        os.kill(os.getpid(), signal.SIGTERM)


def _serve(pred, out, parent_ends, parent: int, solver, monitor, settings, plots: bool) -> None:
    """The helper's loop: serve predictions first, then the outputs, until ``close`` or the
    parent's end-of-file (then the results bag is closed as it stands)."""
    from multiprocessing.connection import wait

    from tva_ros.monitoring.alarms import BarredPrediction
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for conn in parent_ends:                     # only the parent holds its ends: its death is our EOF
        conn.close()
    # the warm plot workers, forked before any thread of this process (apps.plot_workers)
    workers = PlotWorkers(2).start() if plots else None
    state = _Outputs(solver, monitor, workers)
    lock = threading.Lock()

    def orphaned():
        with lock:
            state.finish(ok=True)
        os._exit(0)
    _die_with_parent(parent, orphaned)
    advisor = BarredPrediction(solver, settings)
    cpu = {}
    while True:
        try:
            drawing = workers.waiting if workers is not None else []
            ready = wait([pred, out] + drawing)
            if any(c in ready for c in drawing):     # plot workers done: 'plotted' (or the error) once all are
                try:
                    done = workers.collect([c for c in drawing if c in ready])
                    reply = ('plotted',) if done else None
                except RuntimeError as exc:
                    reply = ('error', 'plots', str(exc))
                if reply is not None:
                    _reply(out, reply, orphaned)
                continue
            conn = pred if pred in ready else out
            msg = conn.recv()
        except (EOFError, OSError):              # the parent is gone (or closed without 'close')
            orphaned()
        kind = msg[0]
        c0 = time.process_time()
        if kind == 'predict':
            try:
                _, time_s, speed_rpm, due, pressures, films = msg
                reply = ('ok', advisor.chunk(time_s, speed_rpm, due, pressures, films))
            except Exception as exc:             # noqa: BLE001 - reported to the parent
                traceback.print_exc()
                reply = ('error', 'barred-range prediction', f'{type(exc).__name__}: {exc}')
            _reply(pred, reply, orphaned)
            stage = 'alarms (predictions)'
        elif kind == 'close':
            with lock:
                error = state.finish(ok=msg[1])
            if error is not None:
                _reply(out, error, orphaned)
            stage = 'results bag'
            cpu[stage] = cpu.get(stage, 0.0) + time.process_time() - c0
            import resource
            rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            _reply(out, ('closed', dict(cpu), rss_mb), orphaned)
            continue
        elif kind == 'exit':
            if workers is not None:
                workers.close()
            return
        else:
            with lock:
                stage, error = state.handle(msg)
            if error is not None:
                _reply(out, error, orphaned)
        cpu[stage] = cpu.get(stage, 0.0) + time.process_time() - c0


def _reply(conn, msg, orphaned) -> None:
    try:
        conn.send(msg)
    except (BrokenPipeError, OSError):
        orphaned()


class _Outputs:
    """The helper's results bag, tables and plots; after a failure, the rest of that stage is
    dropped (the parent raises the error) and the bag is still closed."""

    def __init__(self, solver, monitor, plot_workers=None):
        self.solver, self.monitor = solver, monitor
        self.plot_workers = plot_workers          # apps.plot_workers.PlotWorkers, warm
        self.writer = None
        self.source: _InputCopy | None = None     # the input records, from the helper's own reader
        self.bag = None                           # RemoteBag's BagWriter
        self.bag_path = None
        self.tables = None
        self.changes: list = []
        self.failed: set[str] = set()
        self.reported = None                      # an error not yet sent (finish sends it)
        self.done = False

    def handle(self, msg) -> tuple[str, tuple | None]:
        kind = msg[0]
        stage = stage_of(kind)
        if stage in self.failed:
            return stage, None
        try:
            if kind == 'results_bag':
                from tva_ros.apps.analyze import ResultsBagWriter
                self.writer = ResultsBagWriter(msg[1], self.solver, self.monitor)
                self.source = _InputCopy(*msg[2])
            elif kind == 'tables':
                from tva_ros.apps.analyze import CycleTables
                self.tables = CycleTables(msg[1], msg[2])
            elif kind == 'bag_open':                  # RemoteBag: records encoded by the parent
                from tva_ros.bags import BagWriter
                self.bag = BagWriter(msg[1])
                self.bag_path = msg[1]
                self.bag.__enter__()
                for name, msgtype, qos in msg[2]:
                    self.bag.add_topic(name, msgtype, qos)
            elif kind == 'records':
                from tva_ros.apps.analyze import write_records
                write_records(self.bag, msg[1])
            elif kind == 'inputs':
                if self.writer is not None:
                    self.writer.inputs(self.source.take(msg[1], msg[2]))
            elif kind == 'cycles':
                from tva_ros.apps.analyze import SolvedBatch
                _, first, time_s, t_ns, r, levels, cond, new_changes = msg
                self.changes.extend(new_changes)
                if self.writer is not None:
                    self.writer.cycles(r, t_ns, levels, self.changes, cond)
                if self.tables is not None:
                    stage = 'tables'
                    self.tables.add(SolvedBatch(first, time_s, t_ns, r, levels, None, cond, None))
            elif kind == 'plots':                 # two at a time, by the warm plot workers (a helper
                self.plot_workers.send(msg[1], msg[2])    # started with plots): 'plotted' once done (``_serve``)
                return stage, None if self.plot_workers.waiting else ('plotted',)
            else:
                raise ValueError(f'unknown request {kind!r}')
        except Exception as exc:                  # noqa: BLE001 - reported to the parent
            traceback.print_exc()
            self.failed.add(stage)
            return stage, ('error', stage, f'{type(exc).__name__}: {exc}')
        return stage, None

    def finish(self, ok: bool) -> tuple | None:
        """Close the tables and the results bag (once); the first error, if any."""
        if self.done:
            return None
        self.done = True
        error = None
        if self.source is not None:
            self.source.close()
        for stage, part in (('tables', self.tables), ('results bag', self.writer), ('bag', self.bag)):
            if part is None:
                continue
            try:
                if stage == 'bag':
                    stage = 'results bag'
                    part.__exit__(None, None, None)
                    if not ok:
                        import shutil
                        shutil.rmtree(self.bag_path, ignore_errors=True)
                else:
                    part.close(ok=ok) if stage == 'results bag' else part.close()
            except Exception as exc:              # noqa: BLE001 - reported to the parent
                traceback.print_exc()
                error = error or ('error', stage, f'{type(exc).__name__}: {exc}')
        return error


class _InputCopy:
    """The helper's own reader of the input bag: the records ``analyze.stream_cycles`` reads, in
    its order (``analyze.input_records``), taken batch by batch for the results bag."""

    def __init__(self, bag_path: Path, remap: dict | None, wanted: dict[str, str]):
        import warnings

        from tva_ros.apps.analyze import input_records
        from tva_ros.bags import open_bag
        with warnings.catch_warnings():           # the main process has said it (a truncated bag)
            warnings.simplefilter('ignore')
            self.bag = open_bag(bag_path)
        self.bag.__enter__()
        self.records = input_records(self.bag, wanted, remap)

    def take(self, read: int, skipped: list[int]) -> list:
        """The next ``read`` records but those at the ``skipped`` positions, as (topic, log time,
        payload, publish time); fewer where the bag ends (or stops being readable) first, as the
        main process's stream stopped there."""
        from tva_ros.bags import BagError
        out, drop = [], set(skipped)
        for i in range(read):
            try:
                topic, t_ns, pub_ns, _, raw = next(self.records)
            except (StopIteration, BagError):
                break
            if i not in drop:
                out.append((topic, t_ns, raw, pub_ns))
        return out

    def close(self) -> None:
        self.bag.__exit__(None, None, None)
