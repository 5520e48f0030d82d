"""Issue 13: ``tva analyze`` over two processes (``apps.analyze_helper``) writes what one process
writes, never leaves its helper behind, and reports a helper's failure naming the stage.

* one process against two on the same bag: the tables and alarms.csv byte for byte, the summary
  but for its timing line, the results bag message by message (topic, log time, order and the
  decoded message: the CDR padding bytes of rclpy's serializer are not initialised, so the
  raw bytes differ even between two runs of one process), the same valid PNGs;
* a SIGKILL of the parent: the helper process is gone (waited for, no fixed sleep);
* an analysis interrupted in the main process: the helper is gone, the results bag readable;
* a failure in the helper: ``HelperError`` naming the stage, no helper left.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from proc_support import children, gone, wait_until  # noqa: E402

from tva_ros.core.config import load_config

DEADLINE_S = 120.0          # generous: a loaded CI machine; every wait ends on its condition


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    from tva_ros.bench.end_to_end import write_foreign_recording
    return write_foreign_recording(tmp_path_factory.mktemp('proc_bags') / 'run', 900, rpm=(1200.0, 2500.0), seed=3)


def _canon(value):
    """A decoded message as nested tuples in which every float is its 8 bytes (NaN equals NaN)."""
    import array
    import struct
    import numpy as np
    if hasattr(value, 'get_fields_and_field_types'):
        return tuple((name, _canon(getattr(value, name))) for name in value.get_fields_and_field_types())
    if isinstance(value, (array.array, np.ndarray)):
        return bytes(memoryview(value).cast('B'))
    if isinstance(value, (list, tuple)):
        return tuple(_canon(v) for v in value)
    if isinstance(value, float):
        return struct.pack('<d', value)
    return value


def _messages(bag_dir: Path) -> list[tuple]:
    """(topic, log time, decoded message as ``_canon``) of every record in file order."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    def get_message(name: str):
        import importlib
        pkg, kind, cls = name.split('/')
        return getattr(importlib.import_module(f'{pkg}.{kind}'), cls)
    files = sorted(bag_dir.glob('*.mcap'))
    assert files, f'no MCAP file in {bag_dir}'
    out, types = [], {}
    for path in files:
        with open(path, 'rb') as f:
            for schema, channel, m in make_reader(f).iter_messages(log_time_order=False):
                cls = types.setdefault(schema.name, get_message(schema.name))
                out.append((channel.topic, m.log_time, _canon(deserialize_message(bytes(m.data), cls))))
    return out


LAYOUTS = {'default': {}, 'bag here': {'results bag': False},
           'bag writes in the helper': {'results bag': False, 'bag writes': True},
           'bag and tables in the helper': {'results bag': True, 'tables': True}}


@pytest.mark.parametrize('layout', list(LAYOUTS))
def test_two_processes_write_what_one_writes(bag, tmp_path, monkeypatch, layout):
    """Whatever the helper does (``HELPER_OUTPUTS``), the outputs are those of one process."""
    from PIL import Image

    from tva_ros.apps import analyze_helper
    from tva_ros.apps.analyze import run_analyze
    cfg = load_config('rubber')
    one = run_analyze(bag, tmp_path / 'one', cfg, progress=False, processes=1)
    for key, value in LAYOUTS[layout].items():
        monkeypatch.setitem(analyze_helper.HELPER_OUTPUTS, key, value)
    from tva_ros.apps import analyze as A
    bags = []                      # the results bag writers of this process, and where they wrote
    init = A.ResultsBagWriter.__init__

    def spy(self, *args, **kwargs):
        init(self, *args, **kwargs)
        bags.append(type(self._bag).__name__)
    monkeypatch.setattr(A.ResultsBagWriter, '__init__', spy)
    two = run_analyze(bag, tmp_path / 'two', cfg, progress=False, processes=2)
    assert not any(k.startswith('helper: ') for k in one.cpu_timings)
    assert any(k.startswith('helper: ') for k in two.cpu_timings), 'the helper process did not run'
    expected = {'default': [], 'bag here': ['BagWriter'], 'bag writes in the helper': ['RemoteBag'],
                'bag and tables in the helper': []}[layout]     # the helper's own writer is not seen here
    assert bags == expected, bags
    for name in ('cycles.csv', 'amplitudes.csv', 'alarms.csv', 'events.csv'):
        a, b = (tmp_path / 'one' / name).read_bytes(), (tmp_path / 'two' / name).read_bytes()
        assert a == b, name
        assert a.count(b'\n') > 1 or name == 'events.csv', f'{name} is empty'
    alarms = (tmp_path / 'one' / 'alarms.csv').read_text()
    assert 'approach' in alarms, 'the case must have predictions with an approach warning'

    def summary(d):
        return [ln for ln in (tmp_path / d / 'summary.txt').read_text().splitlines() if not ln.startswith('analysed in')]
    assert summary('one') == summary('two') and len(summary('one')) > 5
    m1, m2 = _messages(tmp_path / 'one' / 'results_bag'), _messages(tmp_path / 'two' / 'results_bag')
    assert len(m1) == len(m2) > 900 * 10
    assert [m[:2] for m in m1] == [m[:2] for m in m2]
    assert all(a[2] == b[2] for a, b in zip(m1, m2))
    assert (tmp_path / 'one' / 'results_bag' / 'metadata.yaml').read_bytes() == \
        (tmp_path / 'two' / 'results_bag' / 'metadata.yaml').read_bytes()
    p1, p2 = sorted(p.name for p in (tmp_path / 'one').glob('*.png')), sorted(p.name for p in (tmp_path / 'two').glob('*.png'))
    assert p1 == p2 and len(p1) == 5
    for name in p1:
        for d in ('one', 'two'):
            with Image.open(tmp_path / d / name) as im:
                im.verify()
        with Image.open(tmp_path / 'one' / name) as a, Image.open(tmp_path / 'two' / name) as b:
            assert a.format == b.format == 'PNG' and a.size == b.size
            # drawn by the helper (and a fork of it) from the same jobs: the same pixels
            assert np.array_equal(np.asarray(a.convert('RGBA')), np.asarray(b.convert('RGBA'))), name


MAIN_IMPORTS = '''
import sys
from pathlib import Path
from tva_ros.apps.analyze import run_analyze
from tva_ros.core.config import load_config
a = run_analyze(Path(sys.argv[1]), Path(sys.argv[2]), load_config('rubber'), progress=False, processes=2)
print('matplotlib' in sys.modules, sorted(p.name for p in Path(sys.argv[2]).glob('*.png')))
'''


SLOW_PREDICTIONS = """
import time
from tva_ros.monitoring.alarms import BarredPrediction
chunk = BarredPrediction.chunk
def slow(self, *args):                   # in the helper: the main process waits for it
    time.sleep(0.3)
    return chunk(self, *args)
BarredPrediction.chunk = slow
"""


@pytest.mark.parametrize('case', ['all plots in the helper', 'the helper is the longer', 'an explicit split'])
def test_who_draws_the_plots(bag, tmp_path, case):
    """``TVA_HELPER_PLOTS=all``: the helper draws every plot, the main process imports no
    matplotlib; unset, with a helper slower than the main process (its predictions): the main
    process imports matplotlib while it waits and draws the plots the helper does not; a list:
    those in the helper. All five plots are written in every case."""
    env = {k: v for k, v in os.environ.items() if k != 'TVA_HELPER_PLOTS'}
    code = MAIN_IMPORTS
    if case == 'all plots in the helper':
        env['TVA_HELPER_PLOTS'] = 'all'
    elif case == 'the helper is the longer':
        code = SLOW_PREDICTIONS + MAIN_IMPORTS
    else:
        env['TVA_HELPER_PLOTS'] = 'order_map.png'
    out = subprocess.run([sys.executable, '-c', code, str(bag), str(tmp_path / 'out')], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    imported, pngs = out.stdout.strip().splitlines()[-1].split(' ', 1)
    assert imported == ('False' if case == 'all plots in the helper' else 'True'), (case, imported)
    assert pngs.count('.png') == 5, pngs


CHILD = '''
import sys
from pathlib import Path
from tva_ros.apps import analyze as A
from tva_ros.core.config import load_config
add = A.CycleTables.add
def slow_add(self, batch):                 # report progress; slow enough to be killed mid-run
    add(self, batch)
    print('batch', batch.first, flush=True)
    import time; time.sleep(0.2)
A.CycleTables.add = slow_add
A.run_analyze(Path(sys.argv[1]), Path(sys.argv[2]), load_config('rubber'), progress=False, processes=2)
print('done', flush=True)
'''


def test_sigkill_of_the_parent_leaves_no_helper(bag, tmp_path):
    proc = subprocess.Popen([sys.executable, '-c', CHILD, str(bag), str(tmp_path / 'out')], stdout=subprocess.PIPE,
                            text=True)
    try:
        line = proc.stdout.readline()        # the first batch went through: the helper runs
        assert line.startswith('batch'), line
        helpers = children(proc.pid)
        assert len(helpers) == 1, f'expected one helper process, found {helpers}'
        workers = children(helpers[0])           # its plot workers (the first one forked at its start)
        workers += [c for w in workers for c in children(w)]
        assert workers, 'the helper has no plot worker'
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        for pid in helpers + workers:
            wait_until(lambda: gone(pid), f'helper or plot worker {pid} to exit after the parent was killed', DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture
def started(monkeypatch) -> list:
    """The helpers ``Helper.start`` started during the test, in order."""
    from tva_ros.apps.analyze_helper import Helper
    got: list[Helper] = []
    start = Helper.start

    def remember(self, *args):
        got.append(self)
        start(self, *args)
    monkeypatch.setattr(Helper, 'start', remember)
    return got


@pytest.mark.parametrize('writes', [False, True], ids=['bag here', 'bag writes in the helper'])
def test_interrupted_analysis_closes_the_bag_and_the_helper(bag, tmp_path, monkeypatch, started, writes):
    from tva_ros.apps import analyze as A
    from tva_ros.apps import analyze_helper
    monkeypatch.setitem(analyze_helper.HELPER_OUTPUTS, 'bag writes', writes)
    add = A.CycleTables.add
    calls = []

    def interrupt(self, batch):
        calls.append(batch.first)
        if len(calls) == 2:
            raise KeyboardInterrupt
        add(self, batch)
    monkeypatch.setattr(A.CycleTables, 'add', interrupt)
    with pytest.raises(KeyboardInterrupt):
        A.run_analyze(bag, tmp_path / 'out', load_config('rubber'), progress=False, processes=2)
    assert len(started) == 1
    wait_until(lambda: gone(started[0].pid), 'the helper to exit', DEADLINE_S)
    got = _messages(tmp_path / 'out' / 'results_bag')
    assert any(topic == '/tva/order_amplitude' for topic, _, _ in got), 'the bag kept nothing of the run'


def test_a_failure_in_the_helper_names_the_stage(bag, tmp_path, monkeypatch, started):
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.apps.analyze_helper import HelperError
    from tva_ros.monitoring.alarms import BarredPrediction
    chunk = BarredPrediction.chunk
    calls = []

    def fail(self, *args):                   # runs in the (forked) helper
        calls.append(1)
        if len(calls) == 2:
            raise ValueError('broken on purpose')
        return chunk(self, *args)
    monkeypatch.setattr(BarredPrediction, 'chunk', fail)
    with pytest.raises(HelperError, match='barred-range prediction failed in the helper process: '
                                          'ValueError: broken on purpose'):
        run_analyze(bag, tmp_path / 'out', load_config('rubber'), progress=False, plots=False, processes=2)
    wait_until(lambda: gone(started[0].pid), 'the helper to exit', DEADLINE_S)


def test_a_failing_plot_in_a_plot_worker_names_the_plot(bag, tmp_path, monkeypatch, started):
    """A plot that fails in one of the helper's plot workers: ``tva analyze`` stops with an error
    naming the plots stage and the plot; the other outputs are written; no process is left."""
    from tva_ros.apps import plots
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.apps.analyze_helper import HelperError

    def broken(*args, **kwargs):             # inherited by the forked helper and its workers
        raise ValueError('damper plot broken on purpose')
    monkeypatch.setattr(plots, 'plot_damper', broken)
    with pytest.raises(HelperError, match=r'plots failed in the helper process: drawing [a-z_.png, ]*damper\.png'
                                          r'[a-z_.png, ]* failed: ValueError: damper plot broken on purpose'):
        run_analyze(bag, tmp_path / 'out', load_config('rubber'), progress=False, processes=2)
    assert (tmp_path / 'out' / 'summary.txt').is_file() and (tmp_path / 'out' / 'alarms.csv').is_file()
    assert (tmp_path / 'out' / 'order_map.png').is_file()          # the other worker's plots are there
    wait_until(lambda: gone(started[0].pid), 'the helper to exit', DEADLINE_S)


def test_a_failure_of_the_helper_s_bag_writes_names_the_stage(bag, tmp_path, monkeypatch, started):
    from tva_ros.apps import analyze_helper
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.apps.analyze_helper import HelperError
    from tva_ros.bags import BagWriter
    monkeypatch.setitem(analyze_helper.HELPER_OUTPUTS, 'bag writes', True)
    write_many = BagWriter.write_many
    calls = []

    def fail(self, records):                 # runs in the (forked) helper
        calls.append(1)
        if len(calls) == 3:
            raise OSError('disk full on purpose')
        return write_many(self, records)
    monkeypatch.setattr(BagWriter, 'write_many', fail)
    with pytest.raises(HelperError, match='results bag failed in the helper process: OSError: disk full on purpose'):
        run_analyze(bag, tmp_path / 'out', load_config('rubber'), progress=False, plots=False, processes=2)
    wait_until(lambda: gone(started[0].pid), 'the helper to exit', DEADLINE_S)


def test_process_count(monkeypatch):
    from tva_ros.apps.analyze_helper import PROCESSES_ENV, analyze_processes
    from tva_ros.core.errors import TvaError
    monkeypatch.setenv(PROCESSES_ENV, '1')
    assert analyze_processes() == 1
    monkeypatch.setenv(PROCESSES_ENV, '4')
    assert analyze_processes() == 2
    monkeypatch.setenv(PROCESSES_ENV, 'two')
    with pytest.raises(TvaError, match=PROCESSES_ENV):
        analyze_processes()
    monkeypatch.delenv(PROCESSES_ENV)
    import threading
    if threading.active_count() == 1:
        assert analyze_processes() == (2 if len(os.sched_getaffinity(0)) >= 2 else 1)
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:                                   # another thread: no fork by default
        assert analyze_processes() == 1
        monkeypatch.setenv(PROCESSES_ENV, '2')
        assert analyze_processes() == 2    # unless asked for
    finally:
        stop.set()
        other.join()
    with pytest.raises(TvaError, match='at least 1'):
        analyze_processes(0)


@pytest.mark.parametrize('bag_here', [True, False], ids=['bag here', 'bag in the helper'])
def test_a_helper_killed_mid_run_is_a_clear_error(bag, tmp_path, monkeypatch, bag_here):
    """The helper dies (SIGKILL, as the OOM killer would): ``tva analyze`` stops with an error
    naming the stage that noticed and the exit code; a results bag of the main process is closed
    readable (the helper's own results bag holds what it had flushed when it died: the run failed)."""
    from tva_ros.apps import analyze_helper
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.apps.analyze_helper import HelperError
    from tva_ros.monitoring.alarms import BarredPrediction
    monkeypatch.setitem(analyze_helper.HELPER_OUTPUTS, 'results bag', not bag_here)
    chunk = BarredPrediction.chunk
    calls = []

    def die(self, *args):                    # runs in the (forked) helper
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return chunk(self, *args)
    monkeypatch.setattr(BarredPrediction, 'chunk', die)
    stage = 'barred-range prediction' if bag_here else '(barred-range prediction|results bag)'
    with pytest.raises(HelperError, match=rf'{stage} failed in the helper process: it ended '
                                          r'unexpectedly \(exit code -9\)'):
        run_analyze(bag, tmp_path / 'out', load_config('rubber'), progress=False, processes=2)
    if bag_here:
        got = _messages(tmp_path / 'out' / 'results_bag')
        assert any(topic == '/tva/order_amplitude' for topic, _, _ in got)

