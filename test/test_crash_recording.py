"""Recording survives crashes; a full disk or an unwritable path is reported, not fatal.

Real processes: the recorder node (``python -m tva_ros.ros.nodes.recorder``) is a child process and
this test process publishes known messages (increasing counters, known rates) from its own rclpy
Context. The recorder is killed with SIGKILL at random moments; what it wrote must open
(``open_bag``: streamed, ``truncated``), ``recover_bag`` must give a complete bag for rosbags,
``mcap`` and ``mcap_ros2``, and at most ``MAX_LOSS_S`` of data may be lost (kill time minus the
send time of the last recorded message, per topic). Full disk (a 2 MiB tmpfs, root only) and
unwritable paths: the node reports 'tva_recorder: bag' ERROR on /diagnostics and stays up.
"""
from __future__ import annotations

import errno
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from tva_ros.ros import topics as T
from tva_ros.bags import BagError, BagWriter, open_bag, recover_bag

MAX_LOSS_S = 1.0
TICK_S = 0.02                  # 50 Hz counters on the small topics
PRESSURE_EVERY = 5             # 10 Hz, 69 kB each: 1 MiB chunks would take ~1.5 s to fill
SMALL = (T.SCALAR_SPEED, T.SPEED)          # reliable and sensor Float64
BIG = T.PRESSURE                           # sensor Float64MultiArray
STARTUP_TIMEOUT_S = 30.0
ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ helpers


class Graph:
    """Publishers (and a /diagnostics subscriber) in this process, on their own rclpy Context."""

    def __init__(self, name: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from std_msgs.msg import Float64, Float64MultiArray

        self.Float64, self.Float64MultiArray = Float64, Float64MultiArray
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.pubs = {t.name: self.node.create_publisher(Float64, t.name, T.qos_profile(t.qos)) for t in SMALL}
        self.pubs[BIG.name] = self.node.create_publisher(Float64MultiArray, BIG.name, T.qos_profile(BIG.qos))
        self.diagnostics: list[tuple[float, object]] = []     # (receive time, recorder status)
        self.node.create_subscription(DiagnosticArray, T.DIAGNOSTICS.name, self._on_diag,
                                      T.qos_profile(T.DIAGNOSTICS.qos))
        self.sent: dict[str, list[float]] = {name: [] for name in self.pubs}   # counter -> time.time()
        self._rng = np.random.default_rng(1)
        self._big = self._rng.normal(size=6 * 1440)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name == 'tva_recorder: bag':
                self.diagnostics.append((time.monotonic(), st))

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.02, max(0.0, end - time.monotonic())))

    def wait_matched(self, proc: subprocess.Popen, timeout: float = STARTUP_TIMEOUT_S) -> None:
        end = time.monotonic() + timeout
        while any(p.get_subscription_count() == 0 for p in self.pubs.values()):
            assert proc.poll() is None, f'recorder exited early with {proc.returncode}'
            assert time.monotonic() < end, 'recorder did not subscribe in time'
            self.spin(0.05)

    def publish_tick(self, tick: int) -> None:
        for t in SMALL:
            counter = len(self.sent[t.name])
            self.sent[t.name].append(time.time())
            self.pubs[t.name].publish(self.Float64(data=float(counter)))
        if tick % PRESSURE_EVERY == 0:
            counter = len(self.sent[BIG.name])
            self._big = self._rng.normal(size=self._big.size)    # incompressible, like real data
            self._big[0] = counter
            self.sent[BIG.name].append(time.time())
            self.pubs[BIG.name].publish(self.Float64MultiArray(data=self._big))

    def publish_for(self, seconds: float, until=None) -> None:
        """Publish at the fixed rates for ``seconds`` (or until ``until()``), spinning meanwhile."""
        start = time.monotonic()
        tick = 0
        while time.monotonic() - start < seconds and not (until and until()):
            self.publish_tick(tick)
            tick += 1
            deadline = start + tick * TICK_S
            while (now := time.monotonic()) < deadline:
                self.executor.spin_once(timeout_sec=deadline - now)

    def recorder_status(self, level: int | None = None):
        for when, st in self.diagnostics:
            if level is None or _level(st) == level:
                return when, st
        return None

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _level(status) -> int:
    """DiagnosticStatus.level as an int (rclpy gives a 1-byte bytes object)."""
    return ord(status.level) if isinstance(status.level, bytes) else int(status.level)


def start_recorder(record_dir: Path, log: Path, *params: str) -> subprocess.Popen:
    argv = [sys.executable, '-m', 'tva_ros.ros.nodes.recorder', '--ros-args', '-p', f'record_dir:={record_dir}']
    for p in params:
        argv += ['-p', p]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))
    with log.open('w') as out:
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=ROOT)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


@pytest.fixture
def graph(request):
    g = Graph('crash_test_' + re.sub(r'[^A-Za-z0-9_]', '_', request.node.name[-24:]))
    yield g
    g.close()


def _values(reader, topic: str) -> list[tuple[int, float]]:
    out = []
    for _, stamp, msgtype, raw in reader.messages([topic]):
        data = reader.deserialize(raw, msgtype).data
        out.append((stamp, float(data if np.isscalar(data) else data[0])))
    return out


def _check_complete_bag(bag: Path, counts: dict[str, int]) -> None:
    """``bag`` (from recover_bag) opens in rosbags, mcap and mcap_ros2 with ``counts`` messages."""
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ours = set(counts)
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    meta_counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert {k: meta_counts[k] for k in ours} == counts
    assert meta['message_count'] == sum(meta_counts.values())
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles'][0]
           for t in meta['topics_with_message_count']}
    assert qos[T.SPEED.name]['reliability'] == 'best_effort'
    assert qos[T.SCALAR_SPEED.name]['reliability'] == 'reliable'
    assert qos[T.ALARM.name]['durability'] == 'transient_local'

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        assert {c.topic: c.msgcount for c in ar.connections if c.topic in ours} == counts
        conns = [c for c in ar.connections if c.topic in ours]
        n = sum(1 for _ in ar.messages(conns))
        assert n == sum(counts.values())
        assert ar.connections[0].ext.offered_qos_profiles
    (file,) = sorted(bag.glob('*.mcap'))
    with file.open('rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        by_id = {cid: ch.topic for cid, ch in summary.channels.items()}
        stats = {by_id[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert {k: stats.get(k, 0) for k in ours} == counts
        assert all('offered_qos_profiles' in ch.metadata for ch in summary.channels.values())
        assert sum(1 for _ in reader.iter_messages(topics=sorted(ours))) == sum(counts.values())
    with file.open('rb') as f:
        decoded = [m.ros_msg for m in read_ros2_messages(f, topics=[T.SCALAR_SPEED.name])]
        assert [m.data for m in decoded] == [float(i) for i in range(counts[T.SCALAR_SPEED.name])]


# ------------------------------------------------------------------ kill -9 at random moments


TRIALS = [('single file', ()), ('single file', ()), ('split every 1 MB', ('max_size_mb:=1.0',))]


@pytest.mark.parametrize('trial', range(len(TRIALS)))
def test_kill_9_loses_at_most_one_second(tmp_path: Path, graph: Graph, trial: int) -> None:
    kind, params = TRIALS[trial]
    kill_after = random.SystemRandom().uniform(1.0, 4.0)
    out = tmp_path / 'bag'
    proc = start_recorder(out, tmp_path / 'recorder.log', *params)
    try:
        graph.wait_matched(proc)
        graph.spin(0.2)                      # let discovery settle both ways
        graph.publish_for(kill_after)
        assert proc.poll() is None, (tmp_path / 'recorder.log').read_text()
        os.kill(proc.pid, signal.SIGKILL)
        killed_at = time.time()
        proc.wait(timeout=10)
    finally:
        stop(proc)
    assert proc.returncode == -signal.SIGKILL

    files = sorted(p.name for p in out.iterdir())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        reader = open_bag(out)
    with reader:
        assert reader.truncated
        assert any('truncated MCAP' in str(w.message) for w in caught)
        losses = {}
        for name, sent in graph.sent.items():
            values = _values(reader, name)
            counters = [int(v) for _, v in values]
            assert counters == sorted(set(counters)), f'{name}: counters not increasing'
            if name == T.SCALAR_SPEED.name:      # reliable: nothing missing up to the cut
                assert counters == list(range(len(counters)))
            assert counters, f'{name}: nothing recorded in {kill_after:.2f} s'
            losses[name] = killed_at - sent[counters[-1]]
            assert reader.message_counts[name] == len(counters)
        counts = {name: reader.message_counts[name] for name in graph.sent}
        all_counts = dict(reader.message_counts)

    sent = {name: len(s) for name, s in graph.sent.items()}
    print(f'\ntrial {trial} ({kind}): killed after {kill_after:.2f} s of publishing; files {files}; '
          f'recorded/sent {counts} / {sent}; loss per topic (s) '
          + ', '.join(f'{k} {v:.3f}' for k, v in losses.items()) + f'; max {max(losses.values()):.3f} s')
    assert max(losses.values()) <= MAX_LOSS_S, losses

    recovered = recover_bag(out, tmp_path / 'recovered')
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        with open_bag(recovered) as fixed:
            assert not fixed.truncated
            assert dict(fixed.message_counts) == all_counts
    _check_complete_bag(recovered, counts)


def test_kill_9_before_any_message_still_opens(tmp_path: Path, graph: Graph) -> None:
    """Killed as soon as it subscribed: the channels were flushed at start, the bag opens empty."""
    out = tmp_path / 'bag'
    proc = start_recorder(out, tmp_path / 'recorder.log', 'flush_period_s:=0.5')
    try:
        graph.wait_matched(proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        stop(proc)
    with pytest.warns(UserWarning, match='truncated MCAP'):
        reader = open_bag(out)
    with reader:
        assert reader.truncated and T.PRESSURE.name in reader.topics
    recovered = recover_bag(out, tmp_path / 'recovered')
    with open_bag(recovered) as fixed:
        assert set(fixed.topics) == {t.name for t in T.ALL}


# ------------------------------------------------------------------ in-process: what is on disk


ARRAY = 'std_msgs/msg/Float64MultiArray'
FLOAT = 'std_msgs/msg/Float64'
T0 = 1_700_000_000_000_000_000


def _float(i: float) -> bytes:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64
    return serialize_message(Float64(data=float(i)))


def _on_disk(bag: Path, dest: Path) -> Path:
    """Copy of the bag files as they are now: what a kill -9 of the writer would leave."""
    shutil.copytree(bag, dest)
    return dest


def _read_floats(bag: Path) -> list[float]:
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        with open_bag(bag) as r:
            return [r.deserialize(raw, t).data for _, _, t, raw in r.messages(['/f'])]


@pytest.mark.parametrize('mode', ['chunk', 'split'])
def test_flush_puts_everything_on_disk(tmp_path: Path, monkeypatch, mode: str) -> None:
    import tva_ros.bags.writer as bagmod
    if mode == 'split':       # rosbags internals not as expected: fallback, public API only
        monkeypatch.setattr(bagmod, '_chunk_api', lambda storage: False)
        with pytest.warns(UserWarning, match='closing a split file'):
            w = BagWriter(tmp_path / 'b', flush_period_s=0.2)
    else:
        w = BagWriter(tmp_path / 'b', flush_period_s=0.2)
    assert w.flush_mode == mode
    w.add_topic('/f', FLOAT, 'sensor')
    assert w.flush()
    assert _read_floats(_on_disk(w.out_dir, tmp_path / 'c0')) == []
    for i in range(5):
        w.write('/f', T0 + i, _float(i))
    assert _read_floats(_on_disk(w.out_dir, tmp_path / 'c1')) == []     # still in memory
    assert not w.flush_due()                                              # not old enough
    time.sleep(0.25)
    assert w.flush_due()
    assert _read_floats(_on_disk(w.out_dir, tmp_path / 'c2')) == [0, 1, 2, 3, 4]
    w.write('/f', T0 + 5, _float(5))
    time.sleep(0.25)
    w.write('/f', T0 + 6, _float(6))                                      # a write flushes too
    assert _read_floats(_on_disk(w.out_dir, tmp_path / 'c3')) == [0, 1, 2, 3, 4, 5, 6]
    assert not w.flush()                                                  # nothing pending
    w.close()
    with open_bag(w.out_dir) as r:
        assert not r.truncated and r.message_counts == {'/f': 7}
    if mode == 'split':
        assert len(w.paths) >= 3


def test_enospc_fails_cleanly(tmp_path: Path) -> None:
    """A write error (full disk) fails the writer; what was flushed stays readable; close works."""
    w = BagWriter(tmp_path / 'b', flush_period_s=None)
    w.add_topic('/f', FLOAT, 'reliable')
    for i in range(10):
        w.write('/f', T0 + i, _float(i))
    w.flush()
    bio = w._split.writer.storage.bio

    def full(_data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    bio.write = full
    for i in range(10, 20):
        w.write('/f', T0 + i, _float(i))
    with pytest.raises(BagError, match='No space left'):
        w.flush()
    assert w.failed and 'No space left' in w.failed
    with pytest.raises(BagError, match='failed earlier'):
        w.write('/f', T0 + 99, _float(99))
    assert not w.flush_due()
    w.close()
    meta = yaml.safe_load((w.out_dir / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == [] and meta['message_count'] == 0
    with pytest.warns(UserWarning, match='truncated MCAP'):
        reader = open_bag(w.out_dir)
    with reader:
        assert reader.truncated
        assert [reader.deserialize(raw, t).data for _, _, t, raw in reader.messages()] == list(range(10))
    with open_bag(recover_bag(w.out_dir, tmp_path / 'r')) as r:
        assert r.message_counts == {'/f': 10}


# ------------------------------------------------------------------ full disk / unwritable path (processes)


def _wait_error(graph: Graph, proc: subprocess.Popen, timeout: float):
    end = time.monotonic() + timeout
    while (hit := graph.recorder_status(2)) is None and time.monotonic() < end:
        assert proc.poll() is None, f'recorder exited with {proc.returncode}'
        graph.spin(0.05)
    return hit


@pytest.mark.parametrize('where', ['under a file', 'in /proc'])
def test_unwritable_path_reports_error_and_keeps_running(tmp_path: Path, graph: Graph, where: str) -> None:
    if where == 'under a file':
        (tmp_path / 'file.txt').write_text('not a directory')
        out = tmp_path / 'file.txt' / 'bag'
    else:
        out = Path(f'/proc/tva_bag_{os.getpid()}')
    proc = start_recorder(out, tmp_path / 'recorder.log')
    try:
        graph.wait_matched(proc)
        end = time.monotonic() + STARTUP_TIMEOUT_S   # its /diagnostics publisher matched ...
        while graph.node.count_publishers(T.DIAGNOSTICS.name) == 0 and time.monotonic() < end:
            graph.spin(0.05)
        matched = time.monotonic()
        hit = _wait_error(graph, proc, 2.5)           # ... then ERROR within ~2 s
        assert hit is not None, (tmp_path / 'recorder.log').read_text()
        when, st = hit
        print(f'\n{where}: ERROR {when - matched:.2f} s after matching: {st.message}')
        assert 'cannot create bag' in st.message
        graph.publish_for(1.5)
        graph.spin(1.2)
        assert proc.poll() is None
        last = graph.diagnostics[-1][1]
        values = {kv.key: kv.value for kv in last.values}
        assert _level(last) == 2 and int(values['write_errors']) > 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        stop(proc)


def test_full_disk_reports_error_and_keeps_running(tmp_path: Path, graph: Graph) -> None:
    small = tmp_path / 'small'
    small.mkdir()
    mount = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=2m', 'tmpfs', str(small)],
                           capture_output=True, text=True)
    if mount.returncode != 0:
        pytest.skip(f'cannot mount a 2 MiB tmpfs (needs root / CAP_SYS_ADMIN): {mount.stderr.strip()}')
    proc = None
    try:
        out = small / 'bag'
        proc = start_recorder(out, tmp_path / 'recorder.log')
        graph.wait_matched(proc)
        graph.spin(0.2)
        full_at: list[float] = []

        def disk_full() -> bool:
            if not full_at and os.statvfs(small).f_bavail == 0:
                full_at.append(time.monotonic())
            return graph.recorder_status(2) is not None
        graph.publish_for(15.0, until=disk_full)     # 0.7 MB/s: full after ~3 s
        assert full_at, 'tmpfs did not fill up'
        hit = _wait_error(graph, proc, 2.5)
        assert hit is not None, (tmp_path / 'recorder.log').read_text()
        when, st = hit
        print(f'\nfull disk: ERROR {when - full_at[0]:.2f} s after the tmpfs was full: {st.message}')
        assert when - full_at[0] <= 2.0
        assert 'No space left' in st.message
        errors_before = int({kv.key: kv.value for kv in st.values}['write_errors'])
        graph.publish_for(1.5)
        graph.spin(1.2)
        assert proc.poll() is None
        last = graph.diagnostics[-1][1]
        assert _level(last) == 2
        assert int({kv.key: kv.value for kv in last.values}['write_errors']) > errors_before
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        # what was flushed before the disk filled is readable
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            with open_bag(out) as reader:
                assert reader.truncated
                counters = [int(v) for _, v in _values(reader, T.SCALAR_SPEED.name)]
                readable = sum(1 for _ in reader.messages())
        assert counters and counters == list(range(len(counters)))
        # the recorder's last word gives that count (read back), not what it took, and is not throttled away
        log = (tmp_path / 'recorder.log').read_text()
        closed = re.search(r'bag closed after an error: (\d+) of (\d+) messages readable in .*\((\d+) write errors; ',
                           log)
        assert closed, log[-3000:]
        assert int(closed[1]) == readable and int(closed[2]) > readable and int(closed[3]) > 0, closed[0]
    finally:
        if proc is not None:
            stop(proc)
        if subprocess.run(['umount', str(small)], capture_output=True).returncode != 0:
            subprocess.run(['umount', '-l', str(small)], capture_output=True)
