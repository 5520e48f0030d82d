"""Offline pairing in publication order (issue 11): publish times in the bag, a bounded reorder.

A recorder stamps each message with its arrival (log time); across topics the arrival order is
not the publication order, and the live solver pairs by the publishers' timestamps. Here:

* ``BagWriter`` records a publish time beside the log time (``write`` and ``write_many`` give
  the same bytes); the mcap library (an independent reader) reads back the times written,
  rosbags still reads the file;
* a hand-made bag whose log order inverts encoder and pressure across cycles: with publish
  times ``tva analyze`` pairs every cycle with its own speed and encoder (the run's truth),
  no rejection; the same records without publish times show the rejections (the test can fail);
* ``PublicationOrder``: sorted output within the window, a message later than the window passed
  on as read and counted (never waited for), memory bounded by the window and by bytes, a bag
  without publish times passed on exactly as read.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from mcap.reader import make_reader  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from tva_ros.apps.analyze import analyze  # noqa: E402
from tva_ros.bags import REORDER_WINDOW_S, BagWriter, PublicationOrder, open_bag  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import cdr_bytes, encoder_message, pressure_message  # noqa: E402
from tva_ros.sim.measured_run import measured_ramp  # noqa: E402

from bag_support import assert_same_bag_files, input_bag  # noqa: E402

US = 1_000
MS = 1_000_000
T0_NS = 1_700_000_000_000_000_000
INVERT_EVERY = 4          # every 4th cycle's pressure arrives after the next cycle's speed and encoder


@functools.lru_cache(maxsize=1)
def run():
    """A short run-up (1000 -> 1100 r/min, about 35 cycles) of the shipped rubber engine, with its encoder."""
    return measured_ramp(load_config('rubber'), {}, 1000.0, 1100.0, 25.0, seed=3)


def interleaved(late_cycle: int | None = None, late_s: float = 0.0) -> tuple[list[tuple], int]:
    """(topic, log ns, publish ns, CDR) of ``run()`` in log (arrival) order, and the inverted cycles.

    Published as the source does: speed, encoder, pressure at the end of each cycle. Arrivals
    0.2 - 0.3 ms later, except that the pressure of every INVERT_EVERY-th cycle arrives after
    the next cycle's speed and encoder (about a cycle late), and ``late_cycle``'s pressure
    ``late_s`` late.
    """
    r = run()
    ends = (T0_NS + np.round(np.cumsum(r.duration_s) * 1e9).astype(np.int64)).tolist()
    records, inverted = [], 0
    for k, p_ns in enumerate(ends):
        pressure_lat = 300 * US
        if k % INVERT_EVERY == 1 and k + 1 < len(ends):
            # after the next cycle's speed and encoder (logged 180 and 190 us after it ends),
            # before its pressure (300 us): one topic's messages keep their order
            pressure_lat = ends[k + 1] - p_ns + 250 * US
            inverted += 1
        if k == late_cycle:
            pressure_lat = int(late_s * 1e9)
        speed = cdr_bytes(Float64(data=float(r.speed_rpm[k])))
        records += [(T.SPEED.name, p_ns - 20 * US + 200 * US, p_ns - 20 * US, speed),
                    (T.ENCODER.name, p_ns - 10 * US + 200 * US, p_ns - 10 * US, cdr_bytes(encoder_message(r.edges[k]))),
                    (T.PRESSURE.name, p_ns + pressure_lat, p_ns, cdr_bytes(pressure_message(r.pressure_bar[k])))]
    records.sort(key=lambda rec: rec[1])                 # a recorder writes in arrival order
    return records, inverted


def write_bag(path: Path, records, publish_times: bool = True, topics=(T.SPEED, T.ENCODER, T.PRESSURE)) -> Path:
    with BagWriter(path, flush_period_s=None) as w:
        for t in topics:
            w.add_topic(t.name, t.type, t.qos)
        for topic, log_ns, pub_ns, raw in records:
            w.write(topic, log_ns, raw, pub_ns if publish_times else None)
    return path


def mcap_times(path: Path) -> list[tuple[str, int, int]]:
    """(topic, log_time, publish_time) of every message, read with the mcap library in file order."""
    out = []
    for f in sorted(path.glob('*.mcap')):
        with f.open('rb') as bio:
            messages = make_reader(bio).iter_messages(log_time_order=False)
            out += [(ch.topic, m.log_time, m.publish_time) for _, ch, m in messages]
    return out


# --------------------------------------------------------------------------- writer

def test_writer_records_publish_times_readable_by_mcap_and_rosbags(tmp_path):
    records, _ = interleaved()
    bag = write_bag(tmp_path / 'bag', records)
    # the mcap library: every record's own log and publish time, in the order written
    assert mcap_times(bag) == [(topic, log_ns, pub_ns) for topic, log_ns, pub_ns, _ in records]
    # rosbags: the bag opens, every message is there with its log time and bytes
    with Reader(bag) as reader:
        back = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert sorted(back, key=lambda b: b[1]) == [(topic, log_ns, raw) for topic, log_ns, _, raw in records]
    # BagReader.stamped_messages: the publish times, None for a bag written without them
    with open_bag(bag) as b:
        got = [(topic, log_ns, pub_ns) for topic, log_ns, pub_ns, _, _ in b.stamped_messages()]
    assert sorted(got, key=lambda g: g[1]) == [(topic, log_ns, pub_ns) for topic, log_ns, pub_ns, _ in records]
    plain = write_bag(tmp_path / 'plain', records, publish_times=False)
    assert all(pub == log for _, log, pub in mcap_times(plain))       # as rosbags writes: publish = log time
    with open_bag(plain) as b:
        assert {pub for _, _, pub, _, _ in b.stamped_messages()} == {None}


def test_write_many_with_publish_times_equals_write(tmp_path):
    rng = np.random.default_rng(4)
    records = [(T.SPEED.name if i % 3 else T.PRESSURE.name, 1000 * i + 7,
                bytes(rng.integers(0, 255, 20 + 997 * (i % 3 == 0), dtype=np.uint8)),
                None if i % 5 == 0 else 1000 * i + 7 - int(rng.integers(1, 900))) for i in range(3000)]
    def one_by_one(w):
        for rec in records:
            w.write(*rec)

    def in_two(w):
        w.write_many(records[:1000])
        w.write_many(records[1000:])
    # the same name: the file name is in the metadata
    paths = [input_bag(tmp_path / how / 'bag', feed) for how, feed in (('write', one_by_one), ('write_many', in_two))]
    assert_same_bag_files(*paths)
    written = [(t, t if p is None else p) for _, t, _, p in records]
    assert [(log, pub) for _, log, pub in mcap_times(paths[0])] == written
    with open_bag(paths[1]) as bag:
        back = [(topic, t, bytes(raw)) for topic, t, _, raw in bag.messages([T.SPEED.name, T.PRESSURE.name])]
    assert sorted(back, key=lambda r: r[1]) == [r[:3] for r in records]


def test_stamped_messages_read_in_rosbags_order(tmp_path):
    """The publish-time read (``_mcap_stamped``: the MCAP records parsed for the wanted topics) gives
    rosbags' own order, log-time ties (7 messages per stamp) and several chunks included, and the same bytes."""
    rng = np.random.default_rng(5)
    topics = [t.name for t in T.INPUTS]
    with BagWriter(tmp_path / 'bag', flush_period_s=None) as w:
        for t in T.INPUTS:
            w.add_topic(t.name, t.type, t.qos)
        for i in range(4000):
            w.write(topics[int(rng.integers(0, len(topics)))], T0_NS + (i // 7) * 1000 + int(rng.integers(0, 3)),
                    bytes(rng.integers(0, 255, int(rng.integers(10, 2000)), dtype=np.uint8)), T0_NS - 10**6 + i)
    with open_bag(tmp_path / 'bag') as bag:
        assert len(list((tmp_path / 'bag').glob('*.mcap'))) == 1
        for wanted in (topics, topics[:1]):
            plain = [(topic, t, bytes(raw)) for topic, t, _, raw in bag.messages(wanted)]
            stamped = [(topic, t, bytes(raw)) for topic, t, _, _, raw in bag.stamped_messages(wanted)]
            assert stamped == plain
        assert len(plain) > 1000
    chunks = sum(1 for kind, _ in _chunks(next((tmp_path / 'bag').glob('*.mcap'))))
    assert chunks >= 3


def _chunks(path: Path):
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    with path.open('rb') as bio:
        for rec in StreamReader(bio, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                yield 'chunk', rec


def test_recover_keeps_publish_times(tmp_path):
    from tva_ros.bags import recover_bag
    records, _ = interleaved()
    bag = write_bag(tmp_path / 'bag', records)
    out = recover_bag(next(bag.glob('*.mcap')), tmp_path / 'recovered')
    assert mcap_times(out) == mcap_times(bag)


# --------------------------------------------------------------------------- pairing a recorded run

def test_interleaved_bag_pairs_in_publication_order(tmp_path):
    """Publish times: each pressure with its own speed and encoder (the run's truth), nothing rejected;
    without them the same arrival order costs an encoder and a mispaired speed per inverted cycle."""
    records, inverted = interleaved()
    r = run()
    cycles = len(r.speed_rpm)
    assert inverted >= 8
    cfg = load_config('rubber')
    a = analyze(write_bag(tmp_path / 'published', records), cfg, results_bag=tmp_path / 'results')
    assert a.inputs.rejected == {}, a.inputs.rejections.first
    inputs = {t.name for t in (T.SPEED, T.ENCODER, T.PRESSURE)}
    kept = sorted(m for m in mcap_times(tmp_path / 'results') if m[0] in inputs)     # the results bag's inputs
    assert kept == sorted((topic, log_ns, pub_ns) for topic, log_ns, pub_ns, _ in records)
    assert a.inputs.count == cycles
    assert a.inputs.speed_rpm == r.speed_rpm.tolist()            # each pressure with its own cycle's speed
    assert all(T.ENCODER.name in enc for enc in a.inputs.encoders)
    assert int(a.measured.present.all(axis=1).sum()) == cycles
    assert a.inputs.reordered == inverted          # one pressure per inverted cycle read after a later message
    logged = sorted(log for topic, log, _, _ in records if topic == T.PRESSURE.name)
    assert a.inputs.time_ns == logged              # the cycles are stamped with their pressure's log time
    assert not a.inputs.problems, a.inputs.problems

    b = analyze(write_bag(tmp_path / 'log_times_only', records, publish_times=False), cfg)
    assert b.inputs.rejected.get('encoder_cycle', 0) >= inverted, b.inputs.rejected
    mispaired = sum(s != t for s, t in zip(b.inputs.speed_rpm, r.speed_rpm.tolist()))
    assert mispaired >= inverted                   # pressure k paired with speed k+1
    assert 'two encoder messages before one pressure' in b.inputs.rejections.first['encoder_cycle']
    assert '(log time)' in b.inputs.rejections.first['encoder_cycle']


def test_results_bag_without_encoder_keeps_the_publish_times(tmp_path):
    """Speed and pressure only: the streamed results bag (``write_many`` of the inputs read) too."""
    records = [r for r in interleaved()[0] if r[0] != T.ENCODER.name]
    bag = write_bag(tmp_path / 'bag', records, topics=(T.SPEED, T.PRESSURE))
    a = analyze(bag, load_config('rubber'), results_bag=tmp_path / 'results')
    assert a.measured is None and a.inputs.rejected == {} and a.inputs.count == len(run().speed_rpm)
    kept = sorted(m for m in mcap_times(tmp_path / 'results') if m[0] in (T.SPEED.name, T.PRESSURE.name))
    assert kept == sorted((topic, log_ns, pub_ns) for topic, log_ns, pub_ns, _ in records)


def test_a_message_later_than_the_window_is_paired_as_read(tmp_path):
    """A pressure 1.5 s late (beyond REORDER_WINDOW_S): not waited for; the pairing handles it as
    the live solver would a late message (dropped as out of order, its encoder with it), and the
    analysis says so."""
    late = 1.5
    assert late > REORDER_WINDOW_S
    records, _ = interleaved(late_cycle=10, late_s=late)
    a = analyze(write_bag(tmp_path / 'late', records), load_config('rubber'))
    assert a.inputs.rejected.get('out_of_order') == 1, a.inputs.rejected
    assert a.inputs.rejected.get('encoder_cycle') == 1, a.inputs.rejected
    assert a.inputs.count == len(run().speed_rpm) - 1
    notes = [p for p in a.inputs.problems if 'paired in the order read' in p]
    assert len(notes) == 1, a.inputs.problems
    assert notes[0].startswith('1 message(s) arrived more than 1 s') and T.PRESSURE.name in notes[0], \
        a.inputs.problems


# --------------------------------------------------------------------------- the reorder itself

def stamped(topic: str, log_ns: int, pub_ns: int | None, size: int = 8) -> tuple:
    return (topic, log_ns, pub_ns, 'std_msgs/msg/Float64', bytes(size))


def test_reorder_sorts_within_the_window_and_stays_flat():
    """20 000 messages over 200 s of log time, arrival latencies 0 .. 300 ms (random): out in
    publish order, all of them, never more held than about a window's worth."""
    rng = np.random.default_rng(7)
    n, period_ns = 20_000, 10 * MS
    pub = np.arange(n, dtype=np.int64) * period_ns + T0_NS
    log = pub + rng.integers(0, 300 * MS, n)
    recs = [stamped(f'/t{i % 3}', int(lo), int(p)) for i, (lo, p) in enumerate(zip(log, pub))]
    recs.sort(key=lambda rec: rec[1])
    order = PublicationOrder()
    out = list(order(recs))
    assert [rec[2] for rec in out] == pub.tolist()
    assert order.late == 0 and order.forced == 0
    assert order.inverted > 1000
    per_window = (REORDER_WINDOW_S * 1e9 + 300 * MS) / period_ns
    assert order.max_pending <= per_window + 2, (order.max_pending, per_window)


def test_reorder_passes_a_late_message_on_and_counts_it():
    recs = [stamped('/a', k * 100 * MS, k * 100 * MS - MS) for k in range(40)]
    late = stamped('/b', 35 * 100 * MS, 5 * 100 * MS)      # published at 0.5 s, logged 3 s later
    recs.insert(36, late)
    order = PublicationOrder()
    out = list(order(recs))
    # passed on when read: the 26 messages logged up to 1 s before it (0 .. 2.5 s) have gone
    # out, the 10 logged within the last second (2.6 .. 3.5 s) are still held and follow it
    assert out == recs[:26] + [late] + recs[26:36] + recs[37:]
    assert order.late == 1 and 'log time t=3.500 s' in order.first_late
    assert order.problems() and order.problems()[0].startswith('1 message(s) arrived more than 1 s')


def test_reorder_bounded_by_bytes_when_log_time_stands_still():
    """A sim-time recorder without /clock logs everything at 0: the byte bound passes messages on."""
    size = 1000
    recs = [stamped('/a', 0, T0_NS + k * MS, size) for k in range(5000)]
    order = PublicationOrder(max_pending_bytes=100 * size)
    out = list(order(recs))
    assert out == recs                      # already in publication order: the bound only releases
    assert order.max_pending <= 101 and order.forced == len(recs) - 100
    assert any('the log time did not advance' in p for p in order.problems())


def test_reorder_without_publish_times_is_the_read_order():
    """No publish times (rosbags, sqlite3): exactly as read, a log time going backwards included."""
    rng = np.random.default_rng(2)
    recs = [stamped(f'/t{i % 2}', int(t), None) for i, t in enumerate(rng.integers(0, 10**10, 500))]
    order = PublicationOrder()
    assert list(order(recs)) == recs
    assert order.max_pending == 0 and order.inverted == 0


def test_reorder_after_a_clock_set_back():
    """A replay loop sets the log clock back: what is held goes out, the window starts again."""
    first = [stamped('/a', k * 100 * MS, T0_NS + k * 100 * MS) for k in range(30)]
    second = [stamped('/a', k * 100 * MS, T0_NS + 10**10 + k * 100 * MS) for k in range(30)]
    order = PublicationOrder()
    out = list(order(first + second))
    assert out == first + second and order.late == 0


def test_bad_reorder_settings():
    with pytest.raises(ValueError, match='window_s must be >= 0'):
        PublicationOrder(window_s=-1.0)
    with pytest.raises(ValueError, match='max_pending_bytes must be > 0'):
        PublicationOrder(max_pending_bytes=0)
