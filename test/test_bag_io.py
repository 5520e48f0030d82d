"""The cheaper bag writing and reading of issue 13 against the plain paths they replace.

* ``_close_chunk`` (the message index packed by numpy, zstd at ``CHUNK_ZSTD_LEVEL``): the same file
  bytes as rosbags' own ``McapWriter.close_chunk`` given the same compressor, over several chunks,
  channels, a flush of a chunk without messages and the close; both rosbags and the mcap library
  read every record back;
* ``write_many`` (records packed per batch, chunk boundaries computed): the same bytes as ``write``
  with chunks closed in the middle of a batch.
"""
from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader

from tva_ros.bags import BagError, BagWriter, RowRecords, open_bag
from tva_ros.bags import writer as bagwriter
from tva_ros.ros import topics as T

from bag_support import assert_same_bag_files, input_bag  # noqa: E402

T0_NS = 1_700_000_000_000_000_000


def _records(n: int, seed: int = 1) -> list[tuple]:
    """(topic, log ns, bytes, publish ns or None): three topics, sizes 10 B .. 40 kB (several chunks)."""
    rng = np.random.default_rng(seed)
    topics = [t.name for t in T.INPUTS]
    out = []
    for i in range(n):
        size = int(rng.choice([10, 300, 40_000]))
        data = np.repeat(rng.integers(0, 255, max(size // 8, 1), dtype=np.uint8), 8)[:size].tobytes()
        out.append((topics[i % len(topics)], T0_NS + 1000 * i, data, None if i % 4 else T0_NS + 1000 * i - 77))
    return out


def _write(path: Path, records: list[tuple], how: str) -> Path:
    with BagWriter(path, flush_period_s=None) as w:
        for t in T.INPUTS:
            w.add_topic(t.name, t.type, t.qos)
        if how == 'write':
            for i, rec in enumerate(records):
                w.write(*rec)
                if i == 5:
                    w.flush()                  # a small chunk, then on
        else:
            w.write_many(records[:6])
            w.flush()
            w.write_many(records[6:150])
            w.write_many(records[150:])
    return path


def test_close_chunk_bytes_equal_rosbags_close_chunk(tmp_path, monkeypatch):
    from backports import zstd
    records = _records(300)
    with BagWriter(tmp_path / 'probe') as w:                 # ours is the one installed
        assert w._split.writer.storage.close_chunk.func is bagwriter._close_chunk
    ours = _write(tmp_path / 'ours' / 'bag', records, 'write')

    def rosbags_own(storage, level=bagwriter.CHUNK_ZSTD_LEVEL):
        # rosbags' close_chunk left in place, only its compressor at the same level
        storage.compressor = functools.partial(zstd.compress, level=level)
    monkeypatch.setattr(bagwriter, '_install_close_chunk', rosbags_own)
    theirs = _write(tmp_path / 'theirs' / 'bag', records, 'write')
    a, b = (next(p.glob('*.mcap')).read_bytes() for p in (ours, theirs))
    assert a == b, 'the MCAP files differ'
    chunks = [c for c in make_reader(open(next(ours.glob('*.mcap')), 'rb')).get_summary().chunk_indexes]
    assert len(chunks) >= 4 and {c.compression for c in chunks} == {'zstd'}


def test_written_bag_read_back_by_rosbags_and_mcap(tmp_path):
    records = _records(300, seed=2)
    bag = _write(tmp_path / 'bag', records, 'write_many')
    with Reader(bag) as reader:
        back = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert back == [r[:3] for r in records]                      # log times strictly increasing here
    with open(next(bag.glob('*.mcap')), 'rb') as f:
        got = [(ch.topic, m.log_time, m.publish_time, m.data)
               for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == [(t, log, log if pub is None else pub, data) for t, log, data, pub in records]


@pytest.mark.parametrize('cut', [1, 7, 100])
def test_write_many_bytes_equal_write(tmp_path, cut):
    records = _records(260, seed=3)
    def one_by_one(w):
        for rec in records:
            w.write(*rec)
        assert w.message_counts == {t.name: sum(r[0] == t.name for r in records) for t in T.INPUTS}

    def in_parts(w):
        for start in range(0, len(records), cut):
            w.write_many(records[start:start + cut])
        assert w.message_counts == {t.name: sum(r[0] == t.name for r in records) for t in T.INPUTS}
    paths = [input_bag(tmp_path / how / 'bag', feed) for how, feed in (('write', one_by_one), ('write_many', in_parts))]
    assert_same_bag_files(*paths)
    with open_bag(paths[1]) as bag:
        assert [r[3] for r in bag.messages()] == [r[2] for r in records]


def _rows(s: int, seed: int = 4, extras_at=(0, 3, 17)) -> RowRecords:
    """Three fixed-size topics (8, 120, 20 000 B) over ``s`` cycles and extras of two sizes."""
    rng = np.random.default_rng(seed)
    topics = [t.name for t in T.INPUTS]
    data = [rng.integers(0, 255, (s, n), dtype=np.uint8) for n in (8, 120, 20_000)]
    extras = {j: [(topics[j % 3], bytes(rng.integers(0, 255, 50 + j, dtype=np.uint8))),
                  (topics[0], b'x' * 4000)] for j in extras_at if j < s}
    return RowRecords(T0_NS + 7919 * np.arange(s, dtype=np.int64), topics, data, extras)


@pytest.mark.parametrize('extras_at', [(), (0, 3, 17), (59,), tuple(range(60))])
def test_write_rows_bytes_equal_write_many(tmp_path, extras_at):
    """Rows with extras before, between and after them, chunks closed inside the row matrix."""
    batches = [_rows(60, seed, extras_at) for seed in (4, 5)]
    def feed(how):
        def write(w):
            w.write_many(_records(5))
            for rows in batches:
                if how == 'write_rows':
                    w.write_rows(rows)
                else:
                    w.write_many(rows.records())
        return write
    paths = [input_bag(tmp_path / how / 'bag', feed(how)) for how in ('write_many', 'write_rows')]
    with open(next(paths[1].glob('*.mcap')), 'rb') as f:
        assert len(make_reader(f).get_summary().chunk_indexes) >= 3
    assert_same_bag_files(*paths)
    expected = [r[:3] for r in _records(5)] + [r for rows in batches for r in rows.records()]
    with open(next(paths[1].glob('*.mcap')), 'rb') as f:
        got = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == expected


def test_write_rows_plain_path_and_bad_rows(tmp_path):
    rows = _rows(30)
    with BagWriter(tmp_path / 'split', max_bag_size_bytes=200_000, flush_period_s=None) as w:   # write_many's loop
        for t in T.INPUTS:
            w.add_topic(t.name, t.type, t.qos)
        w.write_rows(rows)
    with open_bag(tmp_path / 'split') as bag:
        assert sorted((t, ns, raw) for t, ns, _, raw in bag.messages()) == sorted(rows.records())
    with BagWriter(tmp_path / 'bad', flush_period_s=None) as w:
        w.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
        with pytest.raises(BagError, match='was not added'):
            w.write_rows(rows)
        with pytest.raises(BagError, match=r'rows of shape \(3, 8\), expected \(30, n\)'):
            w.write_rows(RowRecords(rows.log_ns, [T.SPEED.name], [np.zeros((3, 8), np.uint8)]))
        with pytest.raises(BagError, match=r'extras of cycles \[30\] outside the 30 rows'):
            w.write_rows(RowRecords(rows.log_ns, [T.SPEED.name], [np.zeros((30, 8), np.uint8)],
                                    {30: [(T.SPEED.name, b'12345678')]}))


def test_connections_and_close_bytes_equal_rosbags(tmp_path, monkeypatch):
    """``_add_connection`` (the QoS YAML dumped once per QoS kind) and ``_close_writer`` (the bag
    metadata dumped once): the files rosbags' own ``add_connection`` and ``close`` write, splits included."""
    records = _records(120, seed=6)

    def write(path: Path) -> Path:
        with BagWriter(path, max_bag_size_bytes=300_000, flush_period_s=None) as w:
            for t in T.INPUTS + (T.DIAGNOSTICS, T.ALARM, T.AMPLITUDE):
                w.add_topic(t.name, t.type, t.qos)
            w.write_many(records)
        return path
    ours = write(tmp_path / 'ours' / 'bag')
    monkeypatch.setattr(bagwriter, '_rosbags_internals', lambda writer: False)
    theirs = write(tmp_path / 'theirs' / 'bag')
    files = sorted(p.name for p in ours.iterdir())
    assert files == sorted(p.name for p in theirs.iterdir()) and len(files) >= 3       # splits, metadata.yaml
    for name in files:
        assert (ours / name).read_bytes() == (theirs / name).read_bytes(), name
    assert len({t.qos for t in T.INPUTS + (T.DIAGNOSTICS, T.ALARM, T.AMPLITUDE)}) >= 2
    with Reader(ours) as reader:          # rosbags reads the QoS back per topic
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert qos[T.ALARM.name] != qos[T.SPEED.name]


@pytest.mark.parametrize('compressed', [False, True])
def test_stamped_messages_of_a_rosbags_bag_equal_rosbags_reading(tmp_path, compressed):
    """A bag without publish times (rosbags' writer) is now read by ``_mcap_stamped`` as well: the same
    messages, bytes and order as rosbags' own ``Reader.messages`` (log-time ties, log times out of
    order within a chunk, several chunks), every publish time None."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    rng = np.random.default_rng(7)
    path2 = tmp_path / 'foreign'
    w = Writer(path2, version=9, storage_plugin=StoragePlugin.MCAP)
    if compressed:
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        conns = [w.add_connection(t.name, t.type, typestore=store) for t in T.INPUTS]
        for i in range(3000):
            t_ns = T0_NS + (i // 5) * 1000 - int(rng.integers(0, 2500))        # ties, and back in time
            size = int(rng.choice([12, 900, 30_000]))
            w.write(conns[i % 3], t_ns, bytes(rng.integers(0, 255, size, dtype=np.uint8)))
    with Reader(path2) as reader:
        plain = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    with open_bag(path2) as bag:
        stamped = list(bag.stamped_messages())
    assert [(topic, t, bytes(raw)) for topic, t, _, _, raw in stamped] == plain
    assert {pub for _, _, pub, _, _ in stamped} == {None}
    assert len(make_reader(open(next(path2.glob('*.mcap')), 'rb')).get_summary().chunk_indexes) >= 3


def test_results_bag_records_in_the_plain_order(tmp_path):
    """The results bag of ``tva analyze`` (``ResultsBagWriter``: rows and extras per batch), its outputs
    in the order of the plain per-cycle rules: per cycle the solver topics (``cycle_messages``), the
    condition arrays, a fatigue report where the run has one, /diagnostics when a level changed from
    the cycle before or a second after the last one (across batches), /tva/alarm at each change;
    the inputs copied with their times and bytes; rosbags opens it too."""
    from tva_ros.apps.analyze import BATCH, analyze
    from tva_ros.bench.end_to_end import write_foreign_recording
    from tva_ros.core.config import load_config
    from tva_ros.ros.messages import ResultMessages, cycle_messages
    n = BATCH + 300
    bag = write_foreign_recording(tmp_path / 'run', n, rpm=(1200.0, 2500.0), seed=3)
    a = analyze(bag, load_config('rubber'), results_bag=tmp_path / 'results')
    t_ns = a.inputs.time_ns
    assert len(t_ns) == n
    solver_topics = [topic for topic, _ in cycle_messages(ResultMessages(a.solver), a.results.cycle(0), 0.0, None)]
    fatigue = [k for k, _ in a.condition.fatigue]
    changes = [i for i, _, _ in a.timeline.changes]
    expected, next_diag, last, diag = [], -float('inf'), None, 0
    for j, t in enumerate(t_ns):
        expected += [(topic, t) for topic in solver_topics + [T.CYLINDER_IMEP.name, T.DAMPER_TEMPERATURE.name]]
        expected += [(T.FATIGUE.name, t)] * fatigue.count(j)
        lv = a.levels[:, j]
        if t >= next_diag or (last is not None and (lv != last).any()):
            expected.append((T.DIAGNOSTICS.name, t))
            next_diag, diag = t + 1_000_000_000, diag + 1
        last = lv
        expected += [(T.ALARM.name, t)] * changes.count(j)
    assert diag > (t_ns[-1] - t_ns[0]) / 1e9 + 1, 'no /diagnostics for a level change: the test would not tell'
    inputs = {T.SPEED.name, T.PRESSURE.name}
    with open(next((tmp_path / 'results').glob('*.mcap')), 'rb') as f:
        got = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [(topic, t) for topic, t, _ in got if topic not in inputs | {T.MODES.name, T.CRITICAL.name}] == expected
    with Reader(bag) as reader:
        recorded = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert [r for r in got if r[0] in inputs] == recorded
    with Reader(tmp_path / 'results') as reader:
        assert sum(c.msgcount for c in reader.connections) == len(got)


@pytest.mark.parametrize('where', ['zstd frame', 'record length'])
def test_corrupt_chunk_read_with_publish_times_is_a_clear_error(tmp_path, where):
    """``stamped_messages`` (now the reading of every MCAP bag) on a damaged chunk: BagError naming
    the bag. A zstd chunk of ``BagWriter`` with its frame broken; an uncompressed chunk of rosbags'
    writer (no CRC) with a message record's length garbled (fewer messages than the summary counts)."""
    if where == 'zstd frame':
        bag = _write(tmp_path / 'bag', _records(60, seed=8), 'write_many')
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
        store = get_typestore(Stores.ROS2_JAZZY)
        bag = tmp_path / 'bag'
        with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conn = w.add_connection(T.SPEED.name, T.SPEED.type, typestore=store)
            for i in range(50):
                w.write(conn, T0_NS + i, store.serialize_cdr(store.types[T.SPEED.type](data=float(i)), T.SPEED.type))
    path = next(bag.glob('*.mcap'))
    data = bytearray(path.read_bytes())
    if where == 'zstd frame':
        off = data.index(b'\x28\xb5\x2f\xfd')
        data[off:off + 64] = b'\xff' * 64
    else:
        off = data.index(b'\x05\x22' + bytes(7))        # a message record of 34 bytes: a speed
        data[off + 1:off + 9] = (10 ** 6).to_bytes(8, 'little')
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match=re.escape(f'{bag}: corrupt bag data')):
        with open_bag(bag) as b:
            list(b.stamped_messages())


def test_array_decode_of_a_repeated_layout_equals_rosbags(tmp_path):
    """``BagReader.deserialize`` of Float64MultiArray messages after one of the same layout (the bytes
    before the data reused): what rosbags decodes, message by message, through layout and length
    changes, a data_offset, NaN and a big-endian message; data writable or not as rosbags gives it."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    arr, lay, dim = (store.types[f'std_msgs/msg/{n}'] for n in ('Float64MultiArray', 'MultiArrayLayout',
                                                                 'MultiArrayDimension'))
    rng = np.random.default_rng(9)

    def message(rows, cols, label='cylinder', offset=0, little=True):
        data = rng.normal(size=offset + rows * cols)
        data[rng.integers(0, data.size)] = np.nan
        layout = lay(dim=[dim(label=label, size=rows, stride=rows * cols), dim(label='crank_angle', size=cols,
                                                                             stride=cols)], data_offset=offset)
        raw = bytes(store.serialize_cdr(arr(layout=layout, data=data), arr.__msgtype__,
                                        little_endian=little))
        return raw
    raws = [message(6, 720) for _ in range(3)] + [message(6, 719), message(6, 720, 'cylindex'), message(6, 720),
                                                   message(6, 720, offset=2), message(6, 720, offset=2),
                                                   message(6, 720, little=False), message(6, 720)]
    raws += [message(6, 720), message(2, 40, 'quantity'), message(6, 720), message(2, 40, 'quantity')]  # two topics
    assert len(raws[4]) == len(raws[5])               # same length, another layout: decoded by rosbags
    bag = _write(tmp_path / 'bag', _records(3), 'write_many')
    hits, seen = 0, []
    with open_bag(bag) as reader:
        for raw in raws:
            for data in (raw, memoryview(raw)):
                got = reader.deserialize(data, arr.__msgtype__)
                hits += any(got.layout is layout for layout in seen)       # a layout reused: the fast path
                seen.append(got.layout)
                want = store.deserialize_cdr(data, arr.__msgtype__)
                assert got.layout == want.layout
                assert got.data.dtype == want.data.dtype and got.data.flags.writeable == want.data.flags.writeable
                np.testing.assert_array_equal(got.data, want.data)
        with pytest.raises(BagError, match='cannot decode a std_msgs/msg/Float64MultiArray message'):
            reader.deserialize(raws[0][:-9], arr.__msgtype__)
    assert 11 <= hits < 2 * len(raws) - 1


def test_results_bag_written_by_the_helper_process_equals_one_process(tmp_path, monkeypatch):
    """``TVA_HELPER_BAG=1`` (the default: the results bag in the helper process, which copies the
    input records from its own reader of the bag): the bag has the records of one process, the
    inputs byte for byte, the outputs decoded equal."""
    from rosbags.typesys import Stores, get_typestore

    from tva_ros.apps import analyze_helper
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.bench.end_to_end import write_foreign_recording
    from tva_ros.core.config import load_config
    bag = write_foreign_recording(tmp_path / 'run', 300, rpm=(1200.0, 2500.0), seed=5)
    cfg = load_config('rubber')
    run_analyze(bag, tmp_path / 'one', cfg, plots=False, progress=False, processes=1)
    monkeypatch.setitem(analyze_helper.HELPER_OUTPUTS, 'results bag', True)
    two = run_analyze(bag, tmp_path / 'two', cfg, plots=False, progress=False, processes=2)
    assert 'helper: results bag' in two.cpu_timings
    store = get_typestore(Stores.ROS2_JAZZY)

    def records(d):
        with open(next((tmp_path / d / 'results_bag').glob('*.mcap')), 'rb') as f:
            reader = make_reader(f)
            return [(ch.topic, reader.get_summary().schemas[ch.schema_id].name, m.log_time, m.publish_time, m.data)
                    for _, ch, m in reader.iter_messages(log_time_order=False)]
    one, helper = records('one'), records('two')
    assert [r[:4] for r in one] == [r[:4] for r in helper] and len(one) > 300 * 14
    for a, b in zip(one, helper):
        if a[0] in (T.SPEED.name, T.PRESSURE.name):
            assert a[4] == b[4]
        elif a[4] != b[4]:                      # rclpy's template padding may differ between processes
            assert repr(store.deserialize_cdr(a[4], a[1])) == repr(store.deserialize_cdr(b[4], b[1]))
