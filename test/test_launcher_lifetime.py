"""No node outlives the launcher, the end of a run is worked off, a crashed node is restarted alone.

Tiny Python child scripts, no ROS (the real nodes: test_live_lifetime.py). The supervisor runs in
its own process here, so that it can be killed the way a test cell kills it: SIGKILL, SIGHUP.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tva_ros.apps.launcher import START_ERROR, NodeSpec, Supervisor

# A node that watches its launcher (as every tva node does in _run.py) and waits; stopped
# (by a signal or by the launcher's death) it writes 'stopped <how>' to its file and exits 0.
NODE = textwrap.dedent('''
    import os, signal, sys, threading, time
    from tva_ros.apps.launcher import watch_parent
    out = sys.argv[1]
    stop = threading.Event()
    how = []
    def on(signum, frame):
        how.append(signal.Signals(signum).name); stop.set()
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, on)
    watched = watch_parent(lambda: (how.append('launcher gone'), stop.set()))
    open(out, 'w').write(f'ready {os.getpid()} {watched}\\n')
    while not stop.is_set():
        time.sleep(0.02)
    open(out, 'a').write(f'stopped {how[0]}\\n')
''')

SUPERVISOR = textwrap.dedent('''
    import shlex, sys
    from tva_ros.apps.launcher import NodeSpec, run_nodes
    node, files, wrap = sys.argv[1], sys.argv[2:-1], sys.argv[-1] == 'wrap'
    def argv(f):
        cmd = [sys.executable, '-c', node, f]
        # through a shell that stays (no exec): the node is a grandchild of the supervisor
        return ['bash', '-c', shlex.join(cmd) + '; true'] if wrap else cmd
    specs = [NodeSpec(f'n{i}', argv(f)) for i, f in enumerate(files)]
    print('supervising', flush=True)
    sys.exit(run_nodes(specs, stop_timeout=5))
''')


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:     # a zombie (not yet reaped by its new parent) is gone as well
        return Path(f'/proc/{pid}/stat').read_text().split()[2] != 'Z'
    except OSError:
        return False


def wait_for(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f'timed out after {timeout} s waiting for {what}')


def start_supervisor(tmp_path: Path, n: int = 2, wrap: bool = False):
    files = [tmp_path / f'node{i}.txt' for i in range(n)]
    proc = subprocess.Popen([sys.executable, '-c', SUPERVISOR, NODE, *map(str, files), 'wrap' if wrap else 'direct'],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True)
    pids = []
    for f in files:
        line = wait_for(lambda: f.exists() and f.read_text().startswith('ready') and f.read_text(), 30.0,
                        f'{f.name} ready')
        _, pid, watched = line.split()
        assert watched == 'True'
        pids.append(int(pid))
    return proc, files, pids


@pytest.mark.parametrize('sig', [signal.SIGKILL, signal.SIGHUP, signal.SIGTERM], ids=lambda s: s.name)
def test_no_node_outlives_the_launcher(tmp_path, sig):
    """Whatever kills the launcher (SIGKILL: no chance to clean up), its nodes stop, cleanly."""
    proc, files, pids = start_supervisor(tmp_path)
    os.kill(proc.pid, sig)
    proc.wait(timeout=20)
    for pid, f in zip(pids, files):
        wait_for(lambda: not alive(pid), 10.0, f'node {pid} to stop after {sig.name} of the launcher')
        text = f.read_text()
        assert 'stopped ' in text, text
        if sig == signal.SIGKILL:     # told by the OS, not by the launcher
            assert text.splitlines()[-1] in ('stopped launcher gone', 'stopped SIGTERM'), text
        else:                         # the launcher forwards SIGINT (a SIGHUP too: a clean stop)
            assert text.splitlines()[-1] == f'stopped {"SIGINT" if sig == signal.SIGHUP else sig.name}', text
    assert proc.returncode == (-signal.SIGKILL if sig == signal.SIGKILL else 0)


def test_grandchild_stops_when_the_launcher_is_killed(tmp_path):
    """A node started through a shell (its parent is not the launcher) still sees the launcher die."""
    proc, files, pids = start_supervisor(tmp_path, n=1, wrap=True)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=20)
    wait_for(lambda: not alive(pids[0]), 10.0, 'the grandchild to stop')
    assert files[0].read_text().splitlines()[-1] == 'stopped launcher gone'


# ------------------------------------------------------------------ the end of a run, restarts
def py(code: str, *args: str) -> list[str]:
    return [sys.executable, '-c', code, *args]


# on SIGINT it keeps "working off its queue" for WORK_S, then writes when it stopped
DRAINER = textwrap.dedent('''
    import signal, sys, time
    out, work = sys.argv[1], float(sys.argv[2])
    got = []
    signal.signal(signal.SIGINT, lambda *a: got.append(time.monotonic()))
    open(out, 'w').write('ready\\n')
    while not got:
        time.sleep(0.01)
    time.sleep(work)
    open(out, 'a').write(f'sigint {got[0]:.6f} exit {time.monotonic():.6f}\\n')
''')


def test_stop_is_ordered_so_downstream_works_off_its_queue(tmp_path):
    """The source finishes: the solver gets SIGINT first, the monitor only once the solver is done."""
    files = {n: tmp_path / f'{n}.txt' for n in ('solver', 'monitor', 'recorder')}
    specs = [NodeSpec('recorder', py(DRAINER, str(files['recorder']), '0.2')),
             NodeSpec('solver', py(DRAINER, str(files['solver']), '1.0')),
             NodeSpec('monitor', py(DRAINER, str(files['monitor']), '0.3')),
             NodeSpec('source', py('import time; time.sleep(1.5)'))]
    sup = Supervisor(specs, output=None, stop_timeout=10, stop_order=['source', 'solver', 'monitor', 'recorder'])
    with sup:
        wait_for(lambda: not sup.poll(), 30.0, 'the run to end with the source')
    times = {n: [float(x) for x in f.read_text().split()[2::2]] for n, f in files.items()}   # (sigint, exit)
    assert sup.returncode == 0 and [e.name for e in sup.events] == ['source']
    assert times['solver'][1] - times['solver'][0] >= 1.0          # it was let finish its work
    assert times['monitor'][0] >= times['solver'][1]                 # signalled after the solver exited
    assert times['recorder'][0] >= times['monitor'][1]


def test_per_node_policy_restarts_the_crashed_node_alone(tmp_path):
    """A node with on_exit='restart' (the recorder) is restarted with its restart argv; the rest carry on."""
    runs = tmp_path / 'runs.txt'
    crash = 'import sys; open(sys.argv[1], "a").write(sys.argv[2] + "\\n"); raise SystemExit(1)'
    steady = tmp_path / 'steady.txt'
    specs = [NodeSpec('steady', py(DRAINER, str(steady), '0')),
             NodeSpec('recorder', py(crash, str(runs), 'first'), on_exit='restart',
                      restart_argv=lambda n: py(crash, str(runs), f'restart{n}'))]
    sup = Supervisor(specs, output=None, max_restarts=2, restart_delay=0.0, stop_timeout=5)
    with sup:
        wait_for(lambda: not sup.poll(), 30.0, 'the restarts to be used up')
    assert runs.read_text().split() == ['first', 'restart1', 'restart2']
    assert [(e.name, e.returncode, e.action) for e in sup.events] == [
        ('recorder', 1, 'restart'), ('recorder', 1, 'restart'), ('recorder', 1, 'shutdown')]
    assert 'sigint' in steady.read_text()         # only then were the others stopped


def test_start_error_is_not_restarted():
    """Exit code 2 (bad parameter or configuration at start) ends the run: a restart cannot help."""
    specs = [NodeSpec('bad', py(f'raise SystemExit({START_ERROR})'), on_exit='restart')]
    sup = Supervisor(specs, output=None, max_restarts=3, restart_delay=0.0)
    with sup:
        wait_for(lambda: not sup.poll(), 30.0, 'the run to end')
    assert sup.returncode == 2
    assert [(e.returncode, e.action) for e in sup.events] == [(2, 'shutdown')]
