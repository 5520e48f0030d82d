"""Tests for tva_ros.bags (writing, splitting, reading, errors, recovery) and TopicRecorder."""

from __future__ import annotations

import os
import random
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 100)))  # conftest may set it first
if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.reader import read_ros2_messages  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray, String  # noqa: E402

from tva_ros.bags import BagError, BagWriter, open_bag, qos_yaml, recover_bag  # noqa: E402

ARRAY = 'std_msgs/msg/Float64MultiArray'
FLOAT = 'std_msgs/msg/Float64'
DIAG = 'diagnostic_msgs/msg/DiagnosticArray'
T0 = 1_700_000_000_000_000_000


def array_msg(i: int, n: int = 16) -> bytes:
    msg = Float64MultiArray()
    msg.data = np.arange(n, dtype=np.float64) + i
    return serialize_message(msg)


def float_msg(x: float) -> bytes:
    return serialize_message(Float64(data=x))


def diag_msg(i: int) -> bytes:
    status = DiagnosticStatus(
        level=DiagnosticStatus.WARN, name='tva: monitor', hardware_id='crank',
        message=f'n{i}', values=[KeyValue(key='i', value=str(i))],
    )
    arr = DiagnosticArray(status=[status])
    arr.header.stamp.sec = i
    return serialize_message(arr)


def write_sample(out: Path, n: int = 20, **opts: object) -> BagWriter:
    with BagWriter(out, **opts) as bag:  # type: ignore[arg-type]
        bag.add_topic('/tva/x', ARRAY, 'sensor')
        bag.add_topic('/tva/rpm', FLOAT, 'reliable')
        bag.add_topic('/diagnostics', DIAG, 'latched')
        for i in range(n):
            t = T0 + i * 10_000_000
            bag.write('/tva/x', t, array_msg(i))
            bag.write('/tva/rpm', t + 1, float_msg(1000.0 + i))
            if i % 5 == 0:
                bag.write('/diagnostics', t + 2, diag_msg(i))
    return bag


# ---------------------------------------------------------------- (a) round trip


def test_roundtrip_rosbags_and_mcap(tmp_path: Path) -> None:
    bag = write_sample(tmp_path / 'run', n=20)
    assert bag.message_counts == {'/tva/x': 20, '/tva/rpm': 20, '/diagnostics': 4}
    assert bag.paths == [tmp_path / 'run' / 'run_0.mcap']
    bag.close()  # idempotent

    meta = yaml.safe_load((tmp_path / 'run' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['relative_file_paths'] == ['run_0.mcap'] and meta['message_count'] == 44
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert counts == bag.message_counts
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles'][0]
           for t in meta['topics_with_message_count']}
    assert qos['/tva/x']['reliability'] == 'best_effort'
    assert qos['/diagnostics']['durability'] == 'transient_local' and qos['/diagnostics']['depth'] == 1

    # rosbags AnyReader
    with AnyReader([tmp_path / 'run'], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        got = {}
        for conn, _t, raw in reader.messages():
            got.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    assert [m.data[0] for m in got['/tva/x']] == list(range(20))
    assert got['/tva/rpm'][-1].data == 1019.0
    assert got['/diagnostics'][1].status[0].values[0].value == '5'

    # independent mcap + mcap_ros2 readers
    path = tmp_path / 'run' / 'run_0.mcap'
    with path.open('rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
        for ch in summary.channels.values():
            assert 'history: keep_last' in ch.metadata['offered_qos_profiles']
        assert summary.statistics.message_count == 44
    msgs = list(read_ros2_messages(str(path)))
    assert len(msgs) == 44
    xs = [m.ros_msg for m in msgs if m.channel.topic == '/tva/x']
    np.testing.assert_array_equal(np.asarray(xs[3].data), np.arange(16) + 3)
    assert [m.ros_msg.data for m in msgs if m.channel.topic == '/tva/rpm'][0] == 1000.0
    assert msgs[0].log_time_ns == T0

    # our reader gives the raw bytes back exactly
    with open_bag(tmp_path / 'run') as r:
        assert r.topics == {'/tva/x': ARRAY, '/tva/rpm': FLOAT, '/diagnostics': DIAG}
        assert not r.truncated
        first = next(r.messages(['/tva/x']))
        assert first[:3] == ('/tva/x', T0, ARRAY)
        assert r.deserialize(first[3], first[2]).data[5] == 5.0


def test_raw_bytes_kept_exactly(tmp_path: Path) -> None:
    raws = [array_msg(i) for i in range(3)]  # rclpy leaves CDR padding bytes unset: compare these
    with BagWriter(tmp_path / 'raw') as bag:
        bag.add_topic('/tva/x', ARRAY, 'sensor')
        for i, raw in enumerate(raws):
            bag.write('/tva/x', T0 + i, raw)
    with open_bag(tmp_path / 'raw') as r:
        assert [m[3] for m in r.messages()] == raws


def test_qos_yaml_string_accepted(tmp_path: Path) -> None:
    text = qos_yaml('latched')
    assert 'durability: transient_local' in text and 'avoid_ros_namespace_conventions' in text
    with BagWriter(tmp_path / 'q') as bag:
        bag.add_topic('/a', FLOAT, text)
        bag.write('/a', 1, float_msg(1.0))
    with AnyReader([tmp_path / 'q']) as reader:
        (qos,) = reader.connections[0].ext.offered_qos_profiles
        assert qos.depth == 1 and qos.durability.name == 'TRANSIENT_LOCAL'


# ---------------------------------------------------------------- (b) splitting


def test_split_by_size(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 's', max_bag_size_bytes=100_000) as bag:
        bag.add_topic('/tva/x', ARRAY, 'sensor')
        for i in range(100):
            bag.write('/tva/x', T0 + i, array_msg(i, n=1000))  # ~8 kB each
    assert len(bag.paths) >= 5
    meta = yaml.safe_load((tmp_path / 's' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == [p.name for p in bag.paths]
    assert [f['path'] for f in meta['files']] == [p.name for p in bag.paths]
    assert sum(f['message_count'] for f in meta['files']) == 100 == meta['message_count']
    for p in bag.paths:
        assert p.stat().st_size < 200_000
        assert len(list(read_ros2_messages(str(p)))) > 0
    with AnyReader([tmp_path / 's']) as reader:
        assert sum(1 for _ in reader.messages()) == 100
    with open_bag(tmp_path / 's') as r:
        values = [r.deserialize(raw, t).data[0] for _, _, t, raw in r.messages()]
    assert values == list(range(100))


@pytest.mark.parametrize('fsync', [True, False])
def test_fsync_on_flush_and_close(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fsync: bool) -> None:
    """With fsync, every flush syncs the open split file, and each closed split syncs the file,
    then metadata.yaml and the directory (so the bag survives a power cut); without it, nothing."""
    import tva_ros.bags.writer as bag_module
    synced: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append(os.readlink(f'/proc/self/fd/{fd}'))
        real_fsync(fd)
    monkeypatch.setattr(bag_module.os, 'fsync', recording_fsync)
    out = tmp_path / 'f'
    bag = BagWriter(out, flush_period_s=0.0, max_bag_size_bytes=30_000, fsync=fsync)
    bag.add_topic('/tva/x', ARRAY, 'sensor')
    bag.write('/tva/x', T0, array_msg(0, n=1000))
    assert bag.flush()
    first = str(bag.paths[0])
    assert synced == ([first] if fsync else [])
    for i in range(1, 8):                                  # ~8 kB each: splits at 30 kB
        bag.write('/tva/x', T0 + i, array_msg(i, n=1000))
    bag.close()
    assert len(bag.paths) >= 2
    if not fsync:
        assert synced == []
        return
    meta_tmp = str(out / 'metadata.yaml.tmp')
    closing = [x for split in bag.paths for x in (str(split), meta_tmp, str(out))]
    assert synced == [first] + closing
    with open_bag(out) as r:
        assert sum(1 for _ in r.messages()) == 8


def test_split_by_duration(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'd', max_bag_duration_s=1.0) as bag:
        bag.add_topic('/a', FLOAT)
        for i in range(50):
            bag.write('/a', T0 + i * 100_000_000, float_msg(i))  # 5 s of data
    assert [p.name for p in bag.paths] == [f'd_{i}.mcap' for i in range(5)]
    with open_bag(tmp_path / 'd') as r:
        assert sum(1 for _ in r.messages()) == 50


# ---------------------------------------------------------------- (c) sqlite3, remap


def test_sqlite3_bag_with_extra_topics_and_remap(tmp_path: Path) -> None:
    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(tmp_path / 'sq', version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c_x = w.add_connection('/old/x', ARRAY, typestore=store)
        c_s = w.add_connection('/chatter', 'std_msgs/msg/String', typestore=store)
        c_r = w.add_connection('/rpm', FLOAT, typestore=store)
        for i in range(7):
            w.write(c_x, T0 + i, array_msg(i))
            w.write(c_s, T0 + i, serialize_message(String(data=f'hi {i}')))
            w.write(c_r, T0 + i, float_msg(i * 2.0))
    for path in (tmp_path / 'sq', tmp_path / 'sq' / 'sq.db3'):
        with open_bag(path) as r:
            assert r.topics['/old/x'] == ARRAY and '/chatter' in r.topics
            out = list(r.messages(['/old/x', '/rpm'], remap={'/old/x': '/tva/x'}))
            assert {t for t, *_ in out} == {'/tva/x', '/rpm'}
            xs = [r.deserialize(raw, t).data[0] for topic, _, t, raw in out if topic == '/tva/x']
            assert xs == list(range(7))
            # the remapped name is accepted as well
            assert len(list(r.messages(['/tva/x'], remap={'/old/x': '/tva/x'}))) == 7


# ---------------------------------------------------------------- (d) errors


def test_error_path_not_found(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r'nope.*no such bag'):
        open_bag(tmp_path / 'nope')


def test_error_not_a_bag(tmp_path: Path) -> None:
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match=r'empty: not a bag'):
        open_bag(tmp_path / 'empty')
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagError, match=r"notes.txt: unknown bag format '.txt'"):
        open_bag(tmp_path / 'notes.txt')
    (tmp_path / 'fake.mcap').write_bytes(b'this is not mcap at all' * 10)
    with pytest.raises(BagError, match=r'fake.mcap: not an MCAP file'):
        open_bag(tmp_path / 'fake.mcap')
    (tmp_path / 'fake.db3').write_bytes(b'garbage' * 100)
    with pytest.raises(BagError, match=r'fake.db3: cannot read bag.*not a database'):
        open_bag(tmp_path / 'fake.db3')


@pytest.mark.parametrize('where', ['zstd', 'index'])
def test_error_corrupt_chunk(tmp_path: Path, where: str) -> None:
    write_sample(tmp_path / 'c', n=20)
    path = tmp_path / 'c' / 'c_0.mcap'
    data = bytearray(path.read_bytes())
    # zstd: break the compressed chunk's frame; index: garble the chunk's layout fields (its
    # uncompressed size and CRC, just before the compression name). A fixed byte offset hit a
    # different record from run to run (zstd output varies with the CDR padding bytes).
    if where == 'zstd':
        off = data.index(b'\x28\xb5\x2f\xfd')
        data[off:off + 64] = b'\xff' * 64
    else:
        off = data.index(b'\x04\x00\x00\x00zstd') - 12
        data[off:off + 12] = b'\xff' * 12
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match=r'c_0.mcap: corrupt bag data'):
        with open_bag(path) as r:
            list(r.messages())


def test_error_missing_topic_lists_present(tmp_path: Path) -> None:
    write_sample(tmp_path / 'm', n=2)
    with open_bag(tmp_path / 'm') as r:
        with pytest.raises(BagError, match=r"\['/tva/y'\] not in bag; topics present: "
                           r'/diagnostics \[diagnostic_msgs/msg/DiagnosticArray\], /tva/rpm'):
            r.messages(['/tva/y'])


def test_error_wrong_type(tmp_path: Path) -> None:
    write_sample(tmp_path / 'w', n=2)
    with open_bag(tmp_path / 'w') as r:
        with pytest.raises(BagError, match=r'/tva/rpm has type std_msgs/msg/Float64, '
                           r'expected std_msgs/msg/Float64MultiArray'):
            r.messages(['/tva/rpm'], types={'/tva/rpm': ARRAY})
        r.require({'/tva/rpm': FLOAT, '/tva/x': None})


def test_error_writer(tmp_path: Path) -> None:
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    with pytest.raises(BagError, match='exists already'):
        BagWriter(tmp_path / 'full')
    with BagWriter(tmp_path / 'ok') as bag:
        with pytest.raises(BagError, match=r'unknown message type'):
            bag.add_topic('/a', 'nope/msg/Nope')
        with pytest.raises(BagError, match=r'/b was not added'):
            bag.write('/b', 0, b'')
    with pytest.raises(BagError, match='closed'):
        bag.write('/a', 0, b'')


# ---------------------------------------------------------------- (e) truncation


def _truncated_bag(tmp_path: Path) -> tuple[Path, int]:
    out = tmp_path / 't'
    with BagWriter(out) as bag:
        bag.add_topic('/tva/x', ARRAY, 'sensor')
        bag.add_topic('/tva/rpm', FLOAT, 'reliable')
        for i in range(60):  # 60 x 69 kB: several 1 MiB chunks
            bag.write('/tva/x', T0 + i, array_msg(i, n=6 * 1440))
            bag.write('/tva/rpm', T0 + i, float_msg(i))
    path = bag.paths[0]
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    (out / 'metadata.yaml').unlink()  # as after kill -9
    return path, 60


def test_truncated_mcap_stream_read_and_recover(tmp_path: Path) -> None:
    path, n = _truncated_bag(tmp_path)
    with pytest.raises(Exception):
        with AnyReader([path]):
            pass
    for target in (path, path.parent):
        with pytest.warns(UserWarning, match='truncated MCAP'):
            reader = open_bag(target)
        with reader:
            assert reader.truncated
            assert reader.topics == {'/tva/x': ARRAY, '/tva/rpm': FLOAT}
            got = [(t, reader.deserialize(raw, m).data) for t, _, m, raw in reader.messages()]
        xs = [d[0] for t, d in got if t == '/tva/x']
        assert 5 < len(xs) < n and xs == list(range(len(xs)))
        assert reader.message_counts['/tva/x'] == len(xs)

    recovered = recover_bag(path, tmp_path / 'fixed')
    assert (recovered / 'metadata.yaml').exists()
    with AnyReader([recovered]) as ar:
        counts = {c.topic: c.msgcount for c in ar.connections}
        assert counts['/tva/x'] == len(xs)
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in ar.connections}
        assert qos['/tva/x'].reliability.name == 'BEST_EFFORT'
        conn = next(c for c in ar.connections if c.topic == '/tva/x')
        last = list(ar.messages([conn]))[-1]
        assert ar.deserialize(last[2], ARRAY).data[0] == len(xs) - 1
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert not open_bag(recovered).truncated


KILLED_RECORDER = """
import os, sys
import numpy as np
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray
from tva_ros.bags import BagWriter

bag = BagWriter(sys.argv[1], max_bag_size_bytes=1_500_000)
bag.add_topic('/tva/x', 'std_msgs/msg/Float64MultiArray', 'sensor')
rng = np.random.default_rng(0)
for i in range(60):
    msg = Float64MultiArray()
    msg.data = np.concatenate([[float(i)], rng.normal(size=6 * 1440 - 1)])
    bag.write('/tva/x', 1_700_000_000_000_000_000 + i, serialize_message(msg))
print(len(bag.paths), flush=True)
os._exit(0)  # like kill -9: no close, unflushed buffers lost
"""


def test_killed_recorder_split_bag(tmp_path: Path) -> None:
    import subprocess

    out = tmp_path / 'k'
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.run([sys.executable, '-c', KILLED_RECORDER, str(out)],
                          capture_output=True, text=True, env=env, timeout=120, check=True)
    n_files = int(proc.stdout.split()[-1])
    assert n_files >= 2  # 60 x 69 kB random data, split at 1.5 MB
    listed = yaml.safe_load((out / 'metadata.yaml').read_text())
    assert f'k_{n_files - 1}.mcap' not in listed['rosbag2_bagfile_information']['relative_file_paths']
    with pytest.warns(UserWarning, match='truncated MCAP'):
        reader = open_bag(out)
    with reader:
        assert reader.truncated
        xs = [reader.deserialize(raw, t).data[0] for _, _, t, raw in reader.messages()]
    assert xs == list(range(len(xs))) and 30 < len(xs) < 60
    with AnyReader([recover_bag(out)]) as ar:
        assert sum(1 for _ in ar.messages()) == len(xs)


def test_truncated_file_with_stale_metadata(tmp_path: Path) -> None:
    out = tmp_path / 'm'
    with BagWriter(out) as bag:
        bag.add_topic('/tva/x', ARRAY, 'sensor')
        for i in range(40):
            bag.write('/tva/x', T0 + i, array_msg(i, n=6 * 1440))
    data = bag.paths[0].read_bytes()
    bag.paths[0].write_bytes(data[: len(data) * 2 // 3])
    with pytest.warns(UserWarning, match='truncated MCAP'):
        reader = open_bag(out)
    assert reader.truncated and 0 < reader.message_counts['/tva/x'] < 40
    reader.close()


# ---------------------------------------------------------------- (f) rclpy recorder


@pytest.fixture
def rclpy_context():
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def _spin_until(executor, cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


def test_topic_recorder_records_raw(tmp_path: Path, rclpy_context) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from tva_ros.ros.recording import TopicRecorder, subscription_qos

    pub_node = Node('bag_test_pub', context=rclpy_context)
    rec_node = Node('bag_test_rec', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(pub_node)
    executor.add_node(rec_node)
    try:
        pub_x = pub_node.create_publisher(Float64MultiArray, '/tva/x', subscription_qos('sensor'))
        pub_d = pub_node.create_publisher(DiagnosticArray, '/diagnostics', subscription_qos('latched'))
        rec = TopicRecorder(rec_node, tmp_path / 'rec', {
            '/tva/x': (Float64MultiArray, 'sensor'),
            '/diagnostics': (DiagnosticArray, 'latched'),
        })
        _spin_until(executor, lambda: pub_x.get_subscription_count() > 0
                    and pub_d.get_subscription_count() > 0)
        n = 25
        for i in range(n):
            msg = Float64MultiArray()
            msg.data = np.full(8, float(i))
            pub_x.publish(msg)
            executor.spin_once(timeout_sec=0.01)
        pub_d.publish(DiagnosticArray(status=[DiagnosticStatus(name='tva', message='ok')]))
        _spin_until(executor, lambda: rec.message_counts['/tva/x'] >= n
                    and rec.message_counts['/diagnostics'] >= 1)
        rec.close()
        rec.close()
        assert rec.error is None and rec.write_errors == 0
        assert rec.message_counts == {'/tva/x': n, '/diagnostics': 1}
    finally:
        executor.shutdown()
        pub_node.destroy_node()
        rec_node.destroy_node()

    with open_bag(tmp_path / 'rec') as r:
        assert r.topics == {'/tva/x': ARRAY, '/diagnostics': DIAG}
        vals = [r.deserialize(raw, t).data[0] for _, _, t, raw in r.messages(['/tva/x'])]
        assert vals == [float(i) for i in range(n)]
        (_, stamp, t, raw), = r.messages(['/diagnostics'])
        assert r.deserialize(raw, t).status[0].message == 'ok'
        assert abs(stamp - time.time_ns()) < 60e9  # node clock (wall time here)
    meta = yaml.safe_load((tmp_path / 'rec' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles'][0]
           for t in meta['topics_with_message_count']}
    assert qos['/tva/x']['reliability'] == 'best_effort'
    assert qos['/diagnostics']['durability'] == 'transient_local'


def test_topic_recorder_unwritable_path_does_not_raise(tmp_path: Path, rclpy_context) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from tva_ros.ros.recording import TopicRecorder

    blocker = tmp_path / 'file'
    blocker.write_text('not a directory')
    pub_node = Node('bag_test_pub2', context=rclpy_context)
    rec_node = Node('bag_test_rec2', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(pub_node)
    executor.add_node(rec_node)
    try:
        pub = pub_node.create_publisher(Float64, '/tva/rpm', 10)
        rec = TopicRecorder(rec_node, blocker / 'bag', {'/tva/rpm': (Float64, 'reliable')})
        assert rec.error is not None and 'cannot create bag' in rec.error
        _spin_until(executor, lambda: pub.get_subscription_count() > 0)
        for i in range(3):
            pub.publish(Float64(data=float(i)))
        _spin_until(executor, lambda: rec.write_errors >= 3)
        assert rec.write_errors == 3 and rec.message_counts['/tva/rpm'] == 0
        rec.close()
    finally:
        executor.shutdown()
        pub_node.destroy_node()
        rec_node.destroy_node()
