"""``tva analyze``'s bag reading and results-bag writing on their own, as CPU seconds.

Reading: ``open_bag`` and ``stream_cycles`` (publication order, decoding, pairing) of a foreign
recording (``end_to_end.write_foreign_recording``: rosbags' writer, a 6 x 720 pressure per cycle).
Writing: the calls one analysis makes to ``ResultsBagWriter`` (its constructor, ``inputs``,
``cycles``, ``close``) captured once, then replayed into a new results bag per round: the main
thread's CPU (encoding), the writer thread's (records, chunk compression, writes: the process's
CPU less the main thread's), the close (summary, metadata) and the file size. Variants of the
writer (``--variants``) are the plain paths the faster ones replace, alternated round by round in
this one process: ``zstd3`` (rosbags' own chunk compression level), ``records`` (``write_many`` of
``RowRecords.records()`` instead of ``write_rows``), ``rosbags_yaml`` (rosbags' own
``add_connection`` and ``close``); and ``zstd-1`` (zstd's fast level -1: time against size). Prints, never asserts; give the load average with the figures.

    .venv/bin/python -m tva_ros.bench.bag_io --cycles 5000 --rounds 3
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = ('new', 'zstd3', 'records', 'rosbags_yaml', 'zstd-1')


def capture(bag: Path) -> list[tuple[str, tuple]]:
    """The ``ResultsBagWriter`` calls of one analysis of ``bag`` (one process, nothing written)."""
    import tva_ros.apps.analyze as A
    from tva_ros.core.config import load_config
    calls: list[tuple[str, tuple]] = []

    class Capture(A.ResultsBagWriter):
        def __init__(self, path, solver, monitor=None, *args, **kwargs):
            pass

        def inputs(self, raw):
            calls.append(('inputs', (list(raw),)))

        def cycles(self, r, t_ns, levels, changes, cond=None, measured=None):
            calls.append(('cycles', (r, t_ns.copy(), levels.copy(), list(changes), cond)))

        def close(self, ok=True):
            pass
    real, A.ResultsBagWriter = A.ResultsBagWriter, Capture
    try:
        with tempfile.TemporaryDirectory() as tmp:
            A.analyze(bag, load_config('rubber'), results_bag=Path(tmp) / 'unused', keep_cycles=False)
    finally:
        A.ResultsBagWriter = real
    return calls


@contextlib.contextmanager
def variant(name: str):
    """The writer with one faster path switched back to the plain one it replaces."""
    from tva_ros.bags import writer as W
    saved = {}

    def patch(attr, value):
        saved[attr] = getattr(W, attr)
        setattr(W, attr, value)
    if name == 'zstd3' and hasattr(W, '_install_close_chunk'):
        def rosbags_level(storage, level=3):
            return None                              # rosbags' close_chunk with its zstd.compress (level 3)
        patch('_install_close_chunk', rosbags_level)
    elif name == 'records' and hasattr(W, 'RowRecords'):
        original = W.BagWriter.write_rows
        W.BagWriter.write_rows = lambda self, rows: self.write_many(rows.records())
    elif name == 'zstd-1' and hasattr(W, 'CHUNK_ZSTD_LEVEL'):
        patch('CHUNK_ZSTD_LEVEL', -1)                  # not a plain path: the next faster level, for its size
    elif name == 'rosbags_yaml' and hasattr(W, '_rosbags_internals'):
        patch('_rosbags_internals', lambda writer: False)
    try:
        yield
    finally:
        for attr, value in saved.items():
            setattr(W, attr, value)
        if name == 'records' and hasattr(W, 'RowRecords'):
            W.BagWriter.write_rows = original


def replay(calls: list[tuple[str, tuple]], out: Path) -> dict[str, float]:
    """The captured calls into a new results bag at ``out``: CPU seconds per part, size in MB."""
    import tva_ros.apps.analyze as A
    from tva_ros.condition.pipeline import ConditionMonitor, ConditionSettings
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_config('rubber')
    solver, monitor = Solver(cfg), ConditionMonitor(cfg, ConditionSettings())
    t0, p0 = time.thread_time(), time.process_time()
    w = A.ResultsBagWriter(out, solver, monitor)
    t1, p1 = time.thread_time(), time.process_time()
    for kind, args in calls:
        getattr(w, kind)(*args)
    w._w.join()
    t2, p2 = time.thread_time(), time.process_time()
    w.close()
    t3, p3 = time.thread_time(), time.process_time()
    return {'init_s': t1 - t0, 'main_s': t2 - t1, 'writer_thread_s': (p2 - p1) - (t2 - t1), 'close_s': t3 - t2,
            'total_s': p3 - p0, 'size_mb': sum(f.stat().st_size for f in out.iterdir()) / 1e6}


def read_cpu(bag: Path) -> dict[str, float]:
    """CPU seconds of ``open_bag`` and of ``stream_cycles`` over the whole bag (raw messages kept,
    as for the results bag)."""
    from tva_ros.apps.analyze import CycleInputs, stream_cycles
    from tva_ros.bags import open_bag
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    solver = Solver(load_config('rubber'))
    c0 = time.process_time()
    b = open_bag(bag)
    c1 = time.process_time()
    inputs = CycleInputs(keep_cycles=False)
    for _ in stream_cycles(b, solver, inputs, keep_raw=True, encoder_topics=['/engine/crank_encoder']):
        pass
    c2 = time.process_time()
    b.close()
    return {'open_s': c1 - c0, 'stream_s': c2 - c1, 'cycles': inputs.count}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog='python -m tva_ros.bench.bag_io', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cycles', type=int, default=5000)
    p.add_argument('--bag', type=Path, help='an existing recording instead of a new one')
    p.add_argument('--rounds', type=int, default=3)
    p.add_argument('--variants', nargs='+', default=list(VARIANTS), choices=VARIANTS)
    args = p.parse_args(argv)
    from tva_ros.bench.end_to_end import write_foreign_recording
    with tempfile.TemporaryDirectory() as tmp:
        bag = args.bag or write_foreign_recording(Path(tmp) / 'foreign', args.cycles)
        reads = [read_cpu(bag) for _ in range(args.rounds)]
        print(f'load average {", ".join(f"{x:.2f}" for x in os.getloadavg())}')
        print(f'read {reads[0]["cycles"]} cycles (CPU s, median of {args.rounds}): open '
              f'{statistics.median(r["open_s"] for r in reads):.3f}, stream_cycles '
              f'{statistics.median(r["stream_s"] for r in reads):.3f}')
        calls = capture(bag)
        replay(calls, Path(tmp) / 'results')             # warm-up: first-use imports and templates
        got: dict[str, list[dict]] = {v: [] for v in args.variants}
        for _ in range(args.rounds):
            for v in args.variants:
                with variant(v):
                    got[v].append(replay(calls, Path(tmp) / 'results'))
        print(f'results bag, {len(calls)} calls (CPU s, median of {args.rounds}, variants alternated; '
              f'load average now {os.getloadavg()[0]:.2f}):')
        for v, runs in got.items():
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            print(f'  {v:13s} init {med["init_s"]:.3f}  main thread {med["main_s"]:.3f}  writer thread '
                  f'{med["writer_thread_s"]:.3f}  close {med["close_s"]:.3f}  total {med["total_s"]:.3f}  '
                  f'{med["size_mb"]:.1f} MB')
    return 0


if __name__ == '__main__':
    sys.exit(main())
