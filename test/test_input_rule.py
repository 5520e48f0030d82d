"""Live and offline share one input rule (tva_ros.monitoring.pairing).

The same sequence of good and bad speed and pressure messages, at the same stamps, is fed
(1) to the solver node in-process, through its subscription callbacks with the stamps as the
publisher's timestamps, and (2) written into a bag (the stamps as log times) that ``tva analyze``
reads. Both must accept the same cycles, solved with the same speeds, and reject the same
messages for the same reasons. A bag is paired in publication order (its publish times, the
publishers' source timestamps, when the recorder wrote them; else its log times): messages the
recorder received out of order are put back in that order, as the live solver merges them (one
test below); messages published out of order are covered live in test_bad_input.py.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from std_msgs.msg import Float64  # noqa: E402

from graph_support import recording_solver  # noqa: E402
from tva_ros.apps.analyze import analyze  # noqa: E402
from tva_ros.bags import BagWriter  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import cdr_bytes, pressure_message  # noqa: E402

MS = 1_000_000
CONFIG = 'rubber'


def trace(speed: float, shift: float = 0.0, rows: int = 6) -> np.ndarray:
    p = DigitisedPressure().traces_bar(speed, 1.0, 360)
    return np.repeat(p[None, :], rows, axis=0) + shift


def sequence() -> list[tuple[str, int, object]]:
    """(topic, stamp ns, message) in stamp order: every rule of the pairing exercised once or more."""
    seq: list[tuple[str, int, object]] = []
    t = 0

    def cycle(n: float, p=None, dt_ms: float = 50.0, speed: bool = True) -> None:
        nonlocal t
        if speed:
            seq.append(('speed', t, Float64(data=float(n))))
        pres = trace(n if math.isfinite(n) and n > 0 else 1500.0, 1e-4 * t / MS) if p is None else p
        seq.append(('pressure', t + MS, pressure_message(pres)))
        t += int(dt_ms * MS)

    cycle(1000.0)                               # good
    cycle(2500.0)                               # speed_jump (a glitch) -> its pressure no_speed
    cycle(1000.0)                               # good again
    cycle(1000.0, trace(1000.0, 0.3)[:5])       # pressure: 5 cylinder rows
    bad = trace(1000.0, 0.4)
    bad[2, 100] = math.nan
    cycle(1000.0, bad)                          # pressure: NaN
    cycle(1000.0, trace(1000.0, 0.5) + 500.0)   # pressure: above 400 bar
    cycle(math.nan)                             # speed NaN -> no_speed
    cycle(3000.0)                               # speed above the maximum x 1.1 -> speed, no_speed
    cycle(1010.0)                               # good
    seq.append(('pressure', t, seq[-1][2]))     # the same pressure, same speed message: duplicate
    t += 50 * MS
    cycle(1600.0)                               # a real step (+590): speed_jump, no_speed ...
    cycle(1610.0)                               # ... confirmed
    t += 1500 * MS
    cycle(0.0, trace(1610.0, 0.6), speed=False)  # pressure 1.5 s after the last speed: stale_speed
    cycle(-5.0)                                 # negative speed -> speed, no_speed
    cycle(1620.0)                               # good
    return seq


@pytest.fixture()
def solver_node(rclpy_context):
    with recording_solver(rclpy_context) as node:
        yield node


def test_live_and_offline_accept_and_reject_the_same(solver_node, tmp_path: Path) -> None:
    seq = sequence()
    for topic, stamp, msg in seq:
        callback = solver_node._on_speed if topic == 'speed' else solver_node._on_pressure
        callback(msg, {'source_timestamp': stamp})
    live_rejected = dict(solver_node.rejected)

    bag = tmp_path / 'rule_bag'
    with BagWriter(bag) as w:
        w.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
        w.add_topic(T.PRESSURE.name, T.PRESSURE.type, T.PRESSURE.qos)
        for topic, stamp, msg in seq:
            name = T.SPEED.name if topic == 'speed' else T.PRESSURE.name
            w.write(name, 1_000_000_000 + stamp, cdr_bytes(msg))
    a = analyze(bag, load_config(CONFIG))

    expected = {'speed_jump': 2, 'speed': 3, 'no_speed': 5, 'pressure': 3, 'duplicate': 1, 'stale_speed': 1}
    assert live_rejected == expected, live_rejected
    assert a.inputs.rejected == expected, a.inputs.rejected
    assert solver_node.solved == [1000.0, 1000.0, 1010.0, 1610.0, 1620.0]
    np.testing.assert_array_equal(a.results.speed_rpm, solver_node.solved)
    # the offline notes carry the same problem texts as the live log, with the message time
    for reason, first in a.inputs.rejections.first.items():
        assert first.split(': ', 1)[1] == solver_node.rejections.first[reason], reason


def test_live_and_offline_agree_when_the_recorder_got_them_out_of_order(solver_node, tmp_path: Path) -> None:
    """A recorder's arrival order is not the publication order (one DDS reader per topic): here
    every pressure is logged 55 ms after its publication, after the next cycle's speed. The bag
    keeps the publish times (the stamps the live solver pairs on), and ``tva analyze`` pairs as
    live; the same records without publish times are paired in arrival order (and differ)."""
    seq = sequence()
    for topic, stamp, msg in seq:
        callback = solver_node._on_speed if topic == 'speed' else solver_node._on_pressure
        callback(msg, {'source_timestamp': stamp})
    live_rejected = dict(solver_node.rejected)
    arrivals = sorted(((T.SPEED.name if topic == 'speed' else T.PRESSURE.name,
                        1_000_000_000 + stamp + (55 if topic == 'pressure' else 0) * MS, 1_000_000_000 + stamp, msg)
                       for topic, stamp, msg in seq), key=lambda r: r[1])
    assert [r[2] for r in arrivals] != sorted(r[2] for r in arrivals)     # the arrival order inverts
    analyses = {}
    for publish_times in (True, False):
        bag = tmp_path / f'rule_bag_{publish_times}'
        with BagWriter(bag) as w:
            w.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
            w.add_topic(T.PRESSURE.name, T.PRESSURE.type, T.PRESSURE.qos)
            for name, log_ns, pub_ns, msg in arrivals:
                w.write(name, log_ns, cdr_bytes(msg), pub_ns if publish_times else None)
        analyses[publish_times] = analyze(bag, load_config(CONFIG))
    a = analyses[True]
    assert a.inputs.rejected == live_rejected, (a.inputs.rejected, live_rejected)
    np.testing.assert_array_equal(a.results.speed_rpm, solver_node.solved)
    for reason, first in a.inputs.rejections.first.items():
        assert first.split(': ', 1)[1] == solver_node.rejections.first[reason], reason
    b = analyses[False]
    assert b.inputs.rejected != live_rejected or list(b.results.speed_rpm) != solver_node.solved


def test_live_monitor_and_offline_timeline_give_the_same_alarms(rclpy_context) -> None:
    """The monitor node and ``tva analyze`` (replay_alarms) run one alarm state machine: the same
    checks, cycle by cycle, give the same levels, kinds, subjects and texts."""
    from std_msgs.msg import Float64

    from tva_ros.core.limits import Check
    from tva_ros.core.pipeline import Solver
    from tva_ros.monitoring.alarms import replay_alarms
    from tva_ros.ros.messages import labelled_array
    from tva_ros.ros.nodes.monitor import MonitorNode
    names = ['front_end_torque', 'damper_power[ring1]']
    rng = np.random.default_rng(7)
    power = np.concatenate([np.linspace(100, 300, 40), np.linspace(300, 200, 30)]) + rng.normal(0, 3, 70)
    torque = np.concatenate([np.linspace(1500, 2100, 35), np.full(35, 1700.0)])
    speed = np.linspace(1500, 1900, 70)
    checks = [Check(names[0], 'Nm', torque, np.full(70, 1811.0), np.full(70, 2012.0)),
              Check(names[1], 'W', power, np.full(70, 225.0), np.full(70, 250.0))]
    offline = replay_alarms(Solver(load_config(CONFIG)), np.arange(70) * 0.05, speed, checks)

    node = MonitorNode(context=rclpy_context)
    live = []
    try:
        for i in range(70):
            node._on_solved_speed(Float64(data=float(speed[i])))
            node._on_checks(labelled_array([('check', names), ('quantity', ['value', 'warn', 'error'])],
                                           np.array([[c.value[i], c.warn[i], c.error[i]] for c in checks])))
            alarm = node.alarm()
            if not live or live[-1][1].key != alarm.key:
                live.append((i, alarm))
            assert [int(node.alarms.states[n].level) for n in names] == list(offline.levels[:, i])
    finally:
        node.destroy_node()
    assert [(i, alarm) for i, alarm, _ in offline.changes] == live
    kinds = [alarm.kind for _, alarm in live]
    assert 'overload' in kinds and 'warn' in kinds, kinds        # the sequence exercised both
