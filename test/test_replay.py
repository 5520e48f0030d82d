"""``tva replay`` over real DDS (Fast DDS, the session's own ROS_DOMAIN_ID from conftest.py).

* the inputs of bags/sample_runup replayed at rate 4 into a live solver process started with
  use_sim_time: its outputs equal the ones recorded live in the bag ('live == replay'), and
  /clock carries the bag time;
* replay() publishes every message of the selected topics, --start skips, --rate scales the
  wall duration; bad arguments give clear errors (exit code 2).

Every wait is bounded; the solver process is stopped in a ``finally`` (SIGINT, then SIGKILL).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')


from tva_ros.apps import cli  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.ros.messages import decode_pressure  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.bags import open_bag  # noqa: E402
from tva_ros.ros.replay import replay  # noqa: E402

import graph_support  # noqa: E402
from graph_support import SpinningNode, interrupt  # noqa: E402

START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
OUTPUT_QUIET_S = 3.0
RTOL = 1e-9
SAMPLE_CYCLES = 229
VIBRATORY = 2       # /tva/section_torque column of the vibratory peak (max |T - mean| over the cycle)
INPUTS = [T.SPEED.name, T.PRESSURE.name]


@pytest.fixture(scope='module')
def sample_bag() -> Path:
    return Path(__file__).resolve().parents[1] / 'bags' / 'sample_runup'


@pytest.fixture(scope='module')
def recorded(sample_bag):
    """The live recording: per topic the list of (timestamp ns, rosbags message)."""
    out = {}
    with open_bag(sample_bag) as bag:
        for topic in (T.AMPLITUDE.name, T.SECTION_TORQUE.name, T.SUMMARY.name, T.SPEED.name):
            out[topic] = [(t, bag.deserialize(raw, mt)) for _, t, mt, raw in bag.messages([topic])]
        speeds = [bag.deserialize(raw, mt).data for _, _, mt, raw in bag.messages([T.SPEED.name])]
        pressures = [decode_pressure(bag.deserialize(raw, mt), 6) for _, _, mt, raw in bag.messages([T.PRESSURE.name])]
        out['counts'] = dict(bag.message_counts)
        out['times'] = {t: [ts for _, ts, _, _ in bag.messages([t])] for t in bag.topics}
    # the recorded inputs solved by the current code (the recorder pairs speed and pressure in order)
    r = Solver(load_config('rubber')).solve(np.array(speeds), np.stack(pressures))
    out['vibratory'] = {float(n): np.array([r.sections['front_end'].vibratory_peak_Nm[i],
                                            r.sections['rear_end'].vibratory_peak_Nm[i]])
                        for i, n in enumerate(r.speed_rpm)}
    return out


class Probe(SpinningNode):
    """A test node in its own Context, spun in a thread; (monotonic time, msg) per topic, and the
    publisher's send time of each message (DDS source timestamp, s) in ``sent``."""

    def __init__(self, name: str = 'tva_replay_probe'):
        super().__init__(name)
        self.received: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.sent: dict[str, list[float]] = defaultdict(list)

    def listen(self, topic: T.Topic, depth: int | None = None, raw: bool = False) -> list[tuple[float, Any]]:
        """Subscribe with the topic's contract QoS (deeper queue if given); the list it fills."""
        store, sent = self.received[topic.name], self.sent[topic.name]
        profile = T.qos_profile(topic.qos, depth=depth if topic.qos != 'latched' else None)

        def on_message(msg, info) -> None:
            store.append((time.monotonic(), msg))
            sent.append(info['source_timestamp'] * 1e-9)
        self.node.create_subscription(T.message_class(topic.type), topic.name, on_message, profile, raw=raw)
        return store


def wait_for(cond: Callable[[], Any], timeout: float, what: str, proc: subprocess.Popen | None = None) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f'solver exited with code {proc.returncode}:\n{proc.stdout.read()}')
        time.sleep(0.02)
    raise AssertionError(f'timed out after {timeout:.0f} s waiting for {what}')


@pytest.fixture
def probe():
    p = Probe()
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def solver_proc(tmp_path):
    """The live solver as a child process (inherits the session's ROS_DOMAIN_ID), sim time."""
    log = open(tmp_path / 'solver.log', 'w+')
    proc = subprocess.Popen([sys.executable, '-m', 'tva_ros.ros.nodes.solver', '--ros-args',
                             '-p', 'config:=rubber', '-p', 'use_sim_time:=true'],
                            env=dict(os.environ), stdin=subprocess.DEVNULL, stdout=log,
                            stderr=subprocess.STDOUT, text=True)
    proc.log = log
    try:
        yield proc
    finally:
        interrupt(proc, STOP_TIMEOUT_S)
        log.close()


@pytest.fixture
def discovery(monkeypatch):
    """Records how long each replay() waited for its subscribers to match (and whether they did)."""
    import tva_ros.ros.replay as replay_module
    waits: list[tuple[bool, float, list]] = []
    original = replay_module._wait_for_subscribers

    def wrapped(node, pubs, stop, *timeout):
        t0 = time.monotonic()
        ok = original(node, pubs, stop, *timeout)
        waits.append((ok, time.monotonic() - t0,
                      [(p.topic_name, p.get_subscription_count(), node.count_subscribers(p.topic_name)) for p in pubs]))
        if not ok:
            print(f'\n[discovery] timed out: (topic, matched, known) {waits[-1][2]}')
        return ok
    monkeypatch.setattr(replay_module, '_wait_for_subscribers', wrapped)
    return waits


def solver_output(proc) -> str:
    proc.log.flush()
    proc.log.seek(0)
    return proc.log.read()[-3000:]


def array_of(msg) -> np.ndarray:
    return np.asarray(msg.data, dtype=float)[msg.layout.data_offset:].reshape([d.size for d in msg.layout.dim])


def rel_close(actual, expected, what: str, rtol: float = RTOL) -> None:
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, f'{what}: shape {actual.shape} != {expected.shape}'
    scale = float(np.max(np.abs(expected))) if expected.size else 0.0
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=1e-12 * scale, err_msg=what)


def wait_quiet(received: list, expected: int, timeout_s: float = 60.0) -> None:
    """Until ``expected`` messages arrived, or none arrived for OUTPUT_QUIET_S (or timeout_s)."""
    graph_support.wait_quiet(received, expected, OUTPUT_QUIET_S, timeout_s)


def stamp_ns(t) -> int:
    return t.sec * 1_000_000_000 + t.nanosec


# ------------------------------------------------------------------ a. live == replay

def test_live_equals_replay(sample_bag, recorded, probe, solver_proc, discovery):
    modes = probe.listen(T.MODES)
    amps = probe.listen(T.AMPLITUDE, depth=1000)
    sections = probe.listen(T.SECTION_TORQUE, depth=1000)
    summaries = probe.listen(T.SUMMARY, depth=1000)
    clock = probe.listen(T.CLOCK, depth=1000)
    wait_for(lambda: modes, START_TIMEOUT_S, 'the solver (/tva/natural_frequencies)', solver_proc)
    time.sleep(0.3)                                   # the other endpoints of the solver match too

    t0 = time.monotonic()
    # the solver is there (its latched modes arrived): wait for the replay to match it, however
    # long discovery takes on a busy machine (3 s, the default, was once not enough on a fresh clone)
    counts = replay(sample_bag, rate=4.0, topics=INPUTS, quiet=True, wait_s=30.0)
    wall = time.monotonic() - t0
    assert discovery[0][0], f'the replay did not match the solver in 30 s: {discovery[0][2]}'
    assert counts == {t: SAMPLE_CYCLES for t in INPUTS}
    # the last cycles may still be in the solver's queue: wait for all of them, or until nothing
    # came for OUTPUT_QUIET_S (a busy 2-core machine can stall a process for a second)
    wait_quiet(summaries, SAMPLE_CYCLES)
    assert solver_proc.poll() is None, solver_output(solver_proc)

    # ---- the results: matched by the summary's speed (unique in a run-up)
    live = {}
    for (_, s), (_, a), (_, sec) in zip(recorded[T.SUMMARY.name], recorded[T.AMPLITUDE.name],
                                        recorded[T.SECTION_TORQUE.name]):
        live[float(s.position[0])] = (s, a, sec)
    n = len(summaries)
    assert len(amps) == len(sections) == n, (len(amps), len(sections), n)    # reliable: in step
    matched, mispaired, seen = 0, [], set()
    stamp_err = []
    for i, ((_, s), (_, a), (_, sec)) in enumerate(zip(summaries, amps, sections)):
        speed = float(s.position[0])
        assert speed in live, f'replayed cycle {i}: speed {speed!r} r/min not in the live recording'
        if speed in seen:
            # the speed of the next cycle did not reach the solver (or came after its pressure):
            # by its rule it paired that pressure with the last speed it had, this one
            mispaired.append(speed)
            continue
        seen.add(speed)
        ls, la, lsec = live[speed]
        assert list(s.name) == list(ls.name)
        rel_close(list(s.position[:-1]), list(ls.position[:-1]), f'summary at {speed:.1f} r/min')   # not solve time
        assert [d.label for d in a.layout.dim] == [d.label for d in la.layout.dim]
        rel_close(array_of(a), array_of(la), f'order amplitude at {speed:.1f} r/min')
        assert [d.label for d in sec.layout.dim][1] == 'quantity:peak,mean,vibratory_peak'
        rel_close(array_of(sec), array_of(lsec), f'section torque at {speed:.1f} r/min')
        rel_close(array_of(sec)[:, VIBRATORY], recorded['vibratory'][speed],
                  f'vibratory peak vs Solver.solve at {speed:.1f} r/min')
        stamp_err.append((stamp_ns(s.header.stamp) - stamp_ns(ls.header.stamp)) * 1e-9)
        matched += 1
    speeds = [float(s.position[0]) for _, s in summaries]
    assert speeds == sorted(speeds), 'cycles out of order'
    assert len(mispaired) <= 2, f'{len(mispaired)} cycles paired with the previous speed: {mispaired}'
    stamp_err = np.abs(stamp_err)
    print(f'\n[live == replay] {matched} of {SAMPLE_CYCLES} replayed cycles matched the live recording, '
          f'{len(mispaired)} paired with the previous speed {mispaired} '
          f'(rate 4: {wall:.1f} s wall for {recorded["times"][T.SPEED.name][-1] * 1e-9:.1f} s of bag); '
          f'summary stamps (sim time) vs live: median {np.median(stamp_err) * 1e3:.1f} ms, max {stamp_err.max() * 1e3:.1f} ms; '
          f'discovery wait {discovery[0][1]:.2f} s (all matched: {discovery[0][0]})')
    assert matched >= SAMPLE_CYCLES - 3, f'only {matched} of {SAMPLE_CYCLES} cycles came back'
    # the solver ran on the bag's time: each summary stamped within about a cycle of the live one
    assert np.median(stamp_err) < 0.05 and np.mean(stamp_err < 0.25) > 0.95, stamp_err

    # ---- /clock: the bag time, advancing at 4 x wall time (best effort: the probe, a second
    # participant, may match the replay's /clock later than the solver did and miss the first)
    ck = np.array([stamp_ns(m.clock) for _, m in clock])
    wall_ck = np.array([t for t, _ in clock])
    bag_ns = recorded['times'][T.SPEED.name]
    assert len(clock) >= SAMPLE_CYCLES // 2, f'{len(clock)} /clock messages'
    assert np.all(np.diff(ck) >= 0), 'clock went backwards'
    assert set(ck.tolist()) <= set(bag_ns), 'a /clock value that is not a message time of the bag'
    assert ck[-1] == bag_ns[-1]
    ck = ck * 1e-9
    speedup = (ck[-1] - ck[0]) / (wall_ck[-1] - wall_ck[0])
    print(f'[clock] {len(clock)} of {2 * SAMPLE_CYCLES} /clock messages at the probe, {ck[0]:.3f} .. {ck[-1]:.3f} s '
          f'bag time, {speedup:.2f} x wall time')
    assert 3.2 < speedup < 4.4, speedup


# --------------------------------------------------------- b. counts, --start, --rate, errors

def test_replay_publishes_every_message(sample_bag, recorded, probe, discovery):
    bag_types = {}
    with open_bag(sample_bag) as bag:
        bag_types = dict(bag.topics)
    stores = {t: probe.listen(T.Topic(t, mt, replay_module_contract_qos(t), '', ''), depth=1000, raw=True)
              for t, mt in bag_types.items()}
    clock = probe.listen(T.CLOCK, depth=1000, raw=True)
    time.sleep(0.2)
    counts = replay(sample_bag, rate=8.0, quiet=True)
    expected = {t: n for t, n in recorded['counts'].items() if t != T.CLOCK.name and n}   # topics with messages
    assert counts == expected
    assert sum(counts.values()) == sum(expected.values()) > 3000
    # reliable keep-last-10 topics: every message arrives; latched ones are keep last 1 (a newer
    # alarm may replace one not yet delivered): at least the last; best effort: counted only
    reliable = [t for t in expected if replay_module_contract_qos(t) == 'reliable']
    latched = [t for t in expected if replay_module_contract_qos(t) == 'latched']
    try:
        wait_for(lambda: all(len(stores[t]) >= expected[t] for t in reliable), 10.0, 'the reliable topics at the probe')
    except AssertionError as exc:
        raise AssertionError(f'{exc}: {[(t, len(stores[t]), expected[t]) for t in reliable if len(stores[t]) < expected[t]]}') from None
    time.sleep(0.3)
    received = {t: len(v) for t, v in stores.items()}
    print(f'\n[counts] replay() published {sum(counts.values())} messages on {len(counts)} topics; the probe got '
          f'{len(clock)} /clock and {sum(received.values())} of them '
          f'(best effort and latched: {", ".join(f"{t} {received[t]}/{expected[t]}" for t in expected if t not in reliable)}); '
          f'discovery wait {discovery[0][1]:.2f} s')
    for t in reliable:                  # reliable (and latched) topics: every message arrives
        assert received[t] == expected[t], (t, received[t], expected[t])
    # the raw CDR goes out as recorded: the summaries come back byte for byte, the last alarm too
    with open_bag(sample_bag) as bag:
        recorded_raw = {t: [bytes(raw) for _, _, _, raw in bag.messages([t])] for t in [T.SUMMARY.name] + latched}
    assert [bytes(m) for _, m in stores[T.SUMMARY.name]] == recorded_raw[T.SUMMARY.name]
    for t in latched:
        assert stores[t] and bytes(stores[t][-1][1]) == recorded_raw[t][-1], t


def replay_module_contract_qos(topic: str) -> str:
    from tva_ros.ros.replay import CONTRACT
    return CONTRACT[topic].qos if topic in CONTRACT else 'reliable'


def test_replay_start_skips(sample_bag, recorded, probe):
    times = recorded['times'][T.SPEED.name]
    start = 10.0
    probe.listen(T.SPEED)
    counts = replay(sample_bag, rate=20.0, start_s=start, topics=[T.SPEED.name], quiet=True, clock=False)
    expected = sum(1 for t in times if t >= times[0] + int(start * 1e9))
    assert 0 < expected < SAMPLE_CYCLES
    assert counts == {T.SPEED.name: expected}


def test_replay_rate_changes_wall_duration(sample_bag, recorded, probe, discovery):
    times = np.array(recorded['times'][T.SPEED.name]) * 1e-9
    start = 12.0
    span = times[-1] - times[times >= times[0] + start][0]          # bag seconds replayed
    speeds = probe.listen(T.SPEED, depth=500)
    probe.listen(T.CLOCK)                    # a subscriber on every topic: replay starts at once
    durations = {}
    for rate in (1.0, 4.0):
        time.sleep(0.5)                      # messages of the previous run still in flight arrive first
        speeds.clear()
        sent = probe.sent[T.SPEED.name]
        sent.clear()
        t0 = time.monotonic()
        counts = replay(sample_bag, rate=rate, start_s=start, topics=[T.SPEED.name], quiet=True)
        durations[rate] = time.monotonic() - t0
        assert counts[T.SPEED.name] > 10
        wait_quiet(speeds, counts[T.SPEED.name], timeout_s=5.0)
        # best effort, in-process: the probe nearly always gets them all
        assert len(speeds) >= counts[T.SPEED.name] - 2
        # the pacing, from the publisher's send times (arrival times add the transport's jitter)
        published = max(sent) - min(sent)
        received = speeds[-1][0] - speeds[0][0]
        print(f'\n[rate {rate:g}] {span:.2f} s of bag: replay() took {durations[rate]:.2f} s, '
              f'messages sent over {published:.3f} s, received over {received:.3f} s (expected {span / rate:.3f} s)')
        assert abs(published - span / rate) < 0.05 + 0.02 * span / rate, (rate, published, span / rate)
    # the whole call: playback plus a fixed overhead (node, discovery wait, shutdown)
    waits = [w for _, w, _ in discovery]
    playback = {r: durations[r] - w for r, w in zip((1.0, 4.0), waits)}
    print(f'[rate] replay() minus the discovery wait ({waits[0]:.2f} s, {waits[1]:.2f} s): '
          f'{playback[1.0]:.2f} s at rate 1, {playback[4.0]:.2f} s at rate 4')
    assert playback[1.0] - playback[4.0] == pytest.approx(span * 0.75, abs=0.5)


def test_replay_errors(tmp_path, sample_bag, capsys):
    assert cli.main(['replay', str(sample_bag), '--remap', '/engine/speed=/x']) == 2
    err = capsys.readouterr().err
    assert err.startswith('tva replay: ') and "'/engine/speed=/x'" in err and '/old/topic:=/new/topic' in err, err
    assert cli.main(['replay', str(sample_bag), '--remap', 'engine/speed:=/x']) == 2
    assert '/old/topic:=/new/topic' in capsys.readouterr().err
    missing = tmp_path / 'no_such_bag'
    assert cli.main(['replay', str(missing)]) == 2
    err = capsys.readouterr().err
    assert 'no_such_bag' in err and 'no such bag' in err, err
    assert cli.main(['replay', str(sample_bag), '--topics', '/not/a/topic']) == 2
    err = capsys.readouterr().err
    assert '/not/a/topic' in err and 'topics present' in err, err
    with pytest.raises(SystemExit) as exc:              # argparse: a rate must be positive
        cli.main(['replay', str(sample_bag), '--rate', '0'])
    assert exc.value.code == 2
    assert 'must be a positive number' in capsys.readouterr().err
    assert cli.main(['replay', str(sample_bag), '--wait', '-1']) == 2
    assert '--wait must be >= 0 s, got -1' in capsys.readouterr().err


def test_replay_without_subscribers_says_so(sample_bag, capsys):
    """Nobody subscribes to this remapped topic: after --wait the replay plays anyway and says why."""
    t0 = time.monotonic()
    counts = replay(sample_bag, rate=50.0, start_s=14.0, topics=[T.SPEED.name], clock=False,
                    remap={T.SPEED.name: '/tva_test/nobody_listens'}, wait_s=0.5)
    took = time.monotonic() - t0
    assert counts and list(counts) == ['/tva_test/nobody_listens'] and counts['/tva_test/nobody_listens'] > 0
    assert 'not every topic has a matched subscriber after 0.5 s: playing anyway' in capsys.readouterr().err
    assert took < 5.0
