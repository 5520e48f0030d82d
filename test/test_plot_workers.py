"""Issue 13: the warm plot workers of ``tva analyze``'s helper (``apps.plot_workers``).

* the jobs split by their cost, every plot once, each group in the given order;
* two workers draw the same PNG files, byte for byte, as one process drawing them in turn;
* they warm up at a lower priority and draw at the command's; a worker's failure names its plots;
* none outlives its parent, killed or closed (waited for, no fixed sleep).

Each case runs in a fresh interpreter: the workers are forked, which wants a process with no
other thread (pytest's may have some).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from proc_support import descendants, gone, wait_until  # noqa: E402

from tva_ros.apps.plot_workers import NICE, PLOT_COST, split_jobs

DEADLINE_S = 120.0

NAMES = ['order_amplitudes.png', 'order_map.png', 'end_torques.png', 'damper.png', 'alarm_timeline.png']


def test_split_jobs_by_cost():
    jobs = [(n, 'plot_x', (), {}) for n in NAMES]
    groups = split_jobs(jobs, 2)
    assert sorted(j[0] for g in groups for j in g) == sorted(NAMES)        # every plot once
    cost = [sum(PLOT_COST.get(j[0], 1.0) for j in g) for g in groups]
    assert abs(cost[0] - cost[1]) <= max(PLOT_COST.values()), cost
    for g in groups:                                                       # in the given order
        assert [NAMES.index(j[0]) for j in g] == sorted(NAMES.index(j[0]) for j in g)
    assert split_jobs(jobs, 1) == [jobs]
    assert [len(g) for g in split_jobs(jobs[:1], 2)] == [1, 0]


@pytest.fixture(scope='module')
def jobs(tmp_path_factory):
    """The plot jobs of a short run-up's analysis, pickled for the child interpreters."""
    import pickle
    from tva_ros.apps.analyze import analyze, plot_jobs
    from tva_ros.bench.end_to_end import write_foreign_recording
    from tva_ros.core.config import load_config
    d = tmp_path_factory.mktemp('plot_workers')
    bag = write_foreign_recording(d / 'run', 400, rpm=(1200.0, 2500.0), seed=5)
    path = d / 'jobs.pkl'
    path.write_bytes(pickle.dumps(plot_jobs(analyze(bag, load_config('rubber')))))
    return path


def _child(code: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-c', code, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


DRAW = '''
import os, pickle, sys
from pathlib import Path
from tva_ros.apps.analyze import draw_plots
from tva_ros.apps.plot_workers import PlotWorkers
jobs = pickle.loads(Path(sys.argv[1]).read_bytes())
one, two = Path(sys.argv[2]) / 'one', Path(sys.argv[2]) / 'two'
one.mkdir(); two.mkdir()
def children(pid):
    out = []
    for e in os.listdir('/proc'):
        if e.isdigit():
            try:
                fields = open(f'/proc/{e}/stat').read().rsplit(')', 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(e))
    return out
workers = PlotWorkers(2).start()
draw_plots(jobs, one)                        # one process, in turn (meanwhile the workers warm up)
workers.draw(jobs, two)
pids = [workers.pid] + children(workers.pid)
nice = [os.getpriority(os.PRIO_PROCESS, p) for p in pids]
workers.close()
print(' '.join(map(str, pids)), '|', ' '.join(map(str, nice)), '|', os.getpriority(os.PRIO_PROCESS, 0),
      '|', workers.warm_nice)
'''


def test_two_warm_workers_draw_what_one_process_draws(jobs, tmp_path):
    proc = _child(DRAW, jobs, tmp_path)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    pids, nice, own, warm = out.strip().splitlines()[-1].split(' | ')
    pids = [int(p) for p in pids.split()]
    assert len(pids) == 2, pids                              # the first worker and the one it forked
    # they draw at the command's priority; the warm-up ran in a thread of lower priority
    assert [int(n) for n in nice.split()] == [int(own)] * 2
    assert int(warm) == min(19, int(own) + NICE)
    for p in pids:                                           # closed: none left
        wait_until(lambda: gone(p), f'plot worker {p} to exit after close', DEADLINE_S)
    one = sorted(p.name for p in (tmp_path / 'one').iterdir())
    assert len(one) == 5 and one == sorted(p.name for p in (tmp_path / 'two').iterdir())
    for name in one:
        assert (tmp_path / 'one' / name).read_bytes() == (tmp_path / 'two' / name).read_bytes(), name


FAIL = '''
import pickle, sys
from pathlib import Path
from tva_ros.apps.plot_workers import PlotWorkers
jobs = pickle.loads(Path(sys.argv[1]).read_bytes())
bad = [('bad.png', 'plot_nothing', (), {})] + jobs[:1]
workers = PlotWorkers(2).start()
try:
    workers.draw(bad, Path(sys.argv[2]))
except RuntimeError as exc:
    print('raised', exc)
print('pid', workers.pid, flush=True)
workers.close()
'''


def test_a_failing_plot_is_named(jobs, tmp_path):
    proc = _child(FAIL, jobs, tmp_path)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    raised = [l for l in out.splitlines() if l.startswith('raised')]
    assert raised and 'drawing bad.png failed: AttributeError' in raised[0] and 'plot_nothing' in raised[0], out
    assert 'order_amplitudes.png' not in raised[0], raised          # the other worker's plot was drawn
    assert (tmp_path / 'order_amplitudes.png').stat().st_size > 0
    pid = int(out.split('pid ')[1].split()[0])
    wait_until(lambda: gone(pid), 'the plot worker to exit', DEADLINE_S)


KILLED = '''
import os, sys, time
from tva_ros.apps.plot_workers import PlotWorkers
workers = PlotWorkers(2).start()
print(os.getpid(), flush=True)
time.sleep(600)
'''


def test_no_worker_outlives_its_killed_parent():
    proc = _child(KILLED)
    try:
        assert proc.stdout.readline().strip() == str(proc.pid)
        wait_until(lambda: len(descendants(proc.pid)) == 2, 'the two plot workers', DEADLINE_S)    # the second is forked when warm
        workers = descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        for p in workers:
            wait_until(lambda: gone(p), f'plot worker {p} to exit after its parent was killed', DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


BUSY = """
import os, sys, time
from tva_ros.apps import plot_workers
from tva_ros.apps.plot_workers import PlotWorkers
def stuck(nice):                               # a warm-up that does not end (an interrupted run)
    time.sleep(600)
plot_workers._warm_up = stuck
workers = PlotWorkers(2).start()
print(workers.pid, flush=True)
t = time.monotonic()
workers.close(grace_s=0.5)
print(f'closed in {time.monotonic() - t:.2f} s', flush=True)
"""


def test_close_kills_a_worker_still_busy():
    proc = _child(BUSY)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    pid, closed = out.strip().splitlines()
    assert closed.startswith('closed in ') and float(closed.split()[2]) < 60.0, closed   # not the 600 s
    wait_until(lambda: gone(int(pid)), 'the busy plot worker to be killed', DEADLINE_S)
