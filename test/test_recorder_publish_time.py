"""Publish times over real DDS (issue 11): what the recorder writes, what ``tva replay`` sends.

* the recorder node, as its own process (``python -m tva_ros.ros.nodes.recorder``), records
  messages of three input topics published by another participant: the MCAP publish time of
  every message, read back with the mcap library (an independent reader) and decoded with
  mcap_ros2, equals the publisher's source timestamp as a third participant (a probe) received
  it, and the log time is the recorder's clock at arrival (at or after the publication);
* ``tva replay`` of a bag whose log (arrival) order inverts pressure and the next cycle's
  speed and encoder publishes in publication order: sorted by the replay's own source
  timestamps (the order the live solver pairs in) the messages come out in the order of the
  bag's publish times; the same bag without publish times replays the inversion (so the test
  can fail).

Every wait is bounded and waits on a condition; the recorder process is always stopped.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip('rclpy')

from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

import graph_support  # noqa: E402
from graph_support import SpinningNode, interrupt  # noqa: E402
from tva_ros.bags import BagWriter, open_bag  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import cdr_bytes  # noqa: E402
from tva_ros.ros.replay import replay  # noqa: E402

START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 20.0
QUIET_S = 2.0
ROUNDS = 40
INPUTS = (T.SPEED, T.ENCODER, T.PRESSURE)
MS = 1_000_000


def message(topic: T.Topic, value: float):
    """A message of ``topic``'s type carrying ``value`` (the identity of the message in the test)."""
    return Float64(data=value) if topic.type == 'std_msgs/msg/Float64' else Float64MultiArray(data=[value])


def value_of(msg) -> float:
    data = msg.data
    return float(data) if isinstance(data, float) else float(data[0])


class Probe(SpinningNode):
    """Subscribes to the inputs with their contract QoS (deep queues); per message (topic, value,
    the publisher's source timestamp ns)."""

    def __init__(self, name: str):
        super().__init__(name)
        self.got: list[tuple[str, float, int]] = []
        for topic in INPUTS:
            self.node.create_subscription(T.message_class(topic.type), topic.name, self._on(topic.name),
                                          T.qos_profile(topic.qos, depth=1000))

    def _on(self, name: str):
        def on_message(msg, info) -> None:
            self.got.append((name, value_of(msg), info['source_timestamp']))
        return on_message


def wait_until(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out after {timeout_s:.0f} s waiting for {what}')
        time.sleep(0.02)


def wait_quiet(items: list, expected: int, timeout_s: float = 30.0) -> None:
    """Until ``expected`` items arrived, or none for QUIET_S (best effort may lose one)."""
    graph_support.wait_quiet(items, expected, QUIET_S, timeout_s)


def mcap_messages(bag: Path) -> list[tuple[str, float, int, int]]:
    """(topic, value, log_time, publish_time) of the input messages, read and decoded without tva_ros."""
    out = []
    names = {t.name for t in INPUTS}
    for f in sorted(bag.glob('*.mcap')):
        with f.open('rb') as bio:
            reader = make_reader(bio, decoder_factories=[DecoderFactory()])
            for _, channel, rec, msg in reader.iter_decoded_messages(topics=sorted(names)):
                out.append((channel.topic, value_of(msg), rec.log_time, rec.publish_time))
    return out


def test_recorder_writes_the_publishers_source_timestamps(tmp_path):
    out = tmp_path / 'bag'
    log = open(tmp_path / 'recorder.log', 'w+')
    proc = subprocess.Popen([sys.executable, '-m', 'tva_ros.ros.nodes.recorder', '--ros-args',
                             '-p', f'record_dir:={out}', '-p', 'fsync:=false'],
                            env=dict(os.environ), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    source, probe = SpinningNode('tva_test_publisher'), Probe('tva_test_probe')
    try:
        pubs = {t.name: source.node.create_publisher(T.message_class(t.type), t.name, T.qos_profile(t.qos))
                for t in INPUTS}
        # the recorder and the probe both matched every publisher (two subscriptions each)
        wait_until(lambda: proc.poll() is not None or all(p.get_subscription_count() >= 2 for p in pubs.values()),
                   START_TIMEOUT_S, 'the recorder and the probe to match the publishers')
        assert proc.poll() is None, 'the recorder exited'
        time.sleep(T.DISCOVERY_SETTLE_S)      # the readers matched the writers as well (as tva replay does)
        for k in range(ROUNDS):
            for topic in INPUTS:
                pubs[topic.name].publish(message(topic, float(k)))
            time.sleep(0.005)
        wait_quiet(probe.got, ROUNDS * len(INPUTS))
    finally:
        interrupt(proc, STOP_TIMEOUT_S)   # drains what DDS holds (until quiet), closes the bag
        source.close()
        probe.close()
        log.seek(0)
        text = log.read()
        log.close()
    assert proc.returncode == 0, text
    sent = {(topic, value): stamp for topic, value, stamp in probe.got}
    recorded = mcap_messages(out)
    print(f'\n[publish time] the recorder wrote {len(recorded)} of {ROUNDS * len(INPUTS)} messages, '
          f'the probe received {len(sent)}')
    assert len(recorded) >= 0.9 * ROUNDS * len(INPUTS), text     # best effort: nearly all on one host
    matched = 0
    for topic, value, log_time, publish_time in recorded:
        if (topic, value) not in sent:
            continue                          # lost by the probe (best effort)
        matched += 1
        assert publish_time == sent[topic, value], (topic, value, publish_time, sent[topic, value])
        # the recorder's clock (system time, no sim time here) when the message came
        assert publish_time <= log_time < publish_time + 5_000 * MS, (topic, value, log_time, publish_time)
    assert matched >= 0.9 * ROUNDS * len(INPUTS)
    with open_bag(out) as bag:               # rosbags still reads the recorder's bag
        assert not bag.truncated
        assert sum(1 for _ in bag.messages([t.name for t in INPUTS])) == len(recorded)
        assert {pub for _, _, pub, _, _ in bag.stamped_messages([t.name for t in INPUTS])} != {None}


def inverted_records(cycles: int = 30, period_ms: int = 20) -> list[tuple[str, float, int, int]]:
    """(topic, value, log ns, publish ns) in log order: speed, encoder, pressure published each
    cycle; every third cycle's pressure arrives after the next cycle's speed and encoder."""
    t0 = 1_700_000_000 * 10**9
    out = []
    for k in range(cycles):
        p = t0 + k * period_ms * MS
        lat = (period_ms * MS + MS // 2) if k % 3 == 1 else MS // 5
        out += [(T.SPEED.name, float(k), p - 20_000 + MS // 10, p - 20_000),
                (T.ENCODER.name, float(k), p - 10_000 + MS // 10, p - 10_000),
                (T.PRESSURE.name, float(k), p + lat, p)]
    out.sort(key=lambda r: r[2])
    return out


#: replay's lead-in before the records under test: messages (negative values, in order) that a
#: probe may lose while it matches the replay's new writers (the writer counts a reader as matched
#: before the reader has matched it: on a loaded machine that took longer than the whole run)
LEAD_IN_S = 3.0
LEAD_IN_STEP_MS = 250


def lead_in(records) -> list[tuple[str, float, int, int]]:
    """Warm-up messages on every input over LEAD_IN_S before the first record."""
    t_first = min(r[2] for r in records)
    steps = int(LEAD_IN_S * 1000 / LEAD_IN_STEP_MS)
    return [(t.name, -1.0 - i, t_first - (steps - i) * LEAD_IN_STEP_MS * MS + j * MS,
             t_first - (steps - i) * LEAD_IN_STEP_MS * MS + j * MS)
            for i in range(steps) for j, t in enumerate(INPUTS)]


def write_inverted(path: Path, records, publish_times: bool, warm_up: bool = False) -> Path:
    topics = {t.name: t for t in INPUTS}
    with BagWriter(path, flush_period_s=None) as w:
        for t in INPUTS:
            w.add_topic(t.name, t.type, t.qos)
        for topic, value, log_ns, pub_ns in (lead_in(records) if warm_up else []) + records:
            w.write(topic, log_ns, cdr_bytes(message(topics[topic], value)), pub_ns if publish_times else None)
    return path


def test_replay_publishes_in_publication_order(tmp_path):
    records = inverted_records()
    published = [(topic, value) for topic, value, _, _ in sorted(records, key=lambda r: r[3])]
    arrived = [(topic, value) for topic, value, _, _ in records]
    assert published != arrived
    probe = Probe('tva_test_replay_probe')
    sent_order = {}
    try:
        for publish_times in (True, False):
            bag = write_inverted(tmp_path / f'bag_{publish_times}', records, publish_times, warm_up=True)
            probe.got.clear()
            counts = replay(bag, rate=1.0, clock=False, quiet=True, wait_s=START_TIMEOUT_S)
            assert counts == {t.name: 30 + len(lead_in(records)) // len(INPUTS) for t in INPUTS}
            wait_quiet(probe.got, len(records) + len(lead_in(records)))
            got = sorted(probe.got, key=lambda g: g[2])          # the replay's source timestamps
            sent_order[publish_times] = [(topic, value) for topic, value, _ in got if value >= 0]
    finally:
        probe.close()
    for publish_times, order in sent_order.items():
        assert len(order) >= len(records) - 3, (publish_times, len(order))    # best effort
    received = set(sent_order[True])
    # with publish times: exactly the publication order (of what the probe received)
    assert sent_order[True] == [m for m in published if m in received]
    # without: the arrival order, inversions included
    received = set(sent_order[False])
    assert sent_order[False] == [m for m in arrived if m in received]
    assert sent_order[False] != [m for m in published if m in received]
