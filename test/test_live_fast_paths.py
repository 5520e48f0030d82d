"""The live solver's cheaper paths, each against the plain path it replaces.

1. ``SummaryBytes``: the /tva/summary bytes of a batch are, byte for byte, what rclpy serializes
   for ``cycle_messages``'s summary of each cycle (so a raw publication is the same message), and
   ``summary_rows`` are ``summary_values`` of every cycle, exactly.
2. ``MeasuredChannel.skip``: a cycle without any encoder leaves the channel as ``process`` with
   no encoder does: the later cycles' measured orders are the same, and so are the trackers.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip('rclpy')

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rclpy.time import Time  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402
from tva_ros.measurement.channel import MeasuredChannel  # noqa: E402
from tva_ros.measurement.encoder import EncoderCycle  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import ResultMessages, SummaryBytes, cycle_messages  # noqa: E402
from tva_ros.sim.measured_run import measured_ramp  # noqa: E402


@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
def test_summary_bytes_are_rclpys_bytes_of_the_summary_message(variant):
    cfg = load_config(variant)
    solver = Solver(cfg)
    m = ResultMessages(solver)
    speeds = np.linspace(800.0, 2500.0, 9)
    r = solver.sweep(speeds, SyntheticPressure(cfg.engine), load=0.8)
    rng = np.random.default_rng(5)
    stamps = [int(x) for x in rng.integers(0, (2 ** 31 - 1) * 10 ** 9, size=speeds.size)]   # int32 seconds
    stamps[0] = 0                                                   # the epoch, and a whole second
    stamps[1] = 1_700_000_000 * 10 ** 9
    got = SummaryBytes(m).encode(r, 0.4375, stamps)
    rows = m.summary_rows(r, 0.4375)
    assert rows.shape == (speeds.size, len(m.summary_names))
    for i in range(speeds.size):
        values = m.summary_values(r.cycle(i), 0.4375)
        assert tuple(values) == m.summary_names
        np.testing.assert_array_equal(rows[i], list(values.values()))
        msgs = dict(cycle_messages(m, r.cycle(i), 0.4375, Time(nanoseconds=stamps[i]).to_msg()))
        assert got[i] == bytes(serialize_message(msgs[T.SUMMARY.name])), f'cycle {i}'
        back = deserialize_message(got[i], JointState)
        assert list(back.name) == list(m.summary_names) and list(back.position) == list(values.values())
        assert back.header.stamp.sec * 10 ** 9 + back.header.stamp.nanosec == stamps[i]


def test_summary_bytes_want_one_stamp_per_cycle():
    solver = Solver(load_config('rubber'))
    r = solver.sweep([1500.0, 1600.0], SyntheticPressure(solver.config.engine))
    with pytest.raises(ValueError, match='1 stamp'):
        SummaryBytes(ResultMessages(solver)).encode(r, 0.1, [5])


def test_skip_is_process_without_encoders():
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {}, 1000.0, 1400.0, 25.0, pitch_rms_deg=0.0, seed=1)
    res = Solver(cfg).solve(run.speed_rpm, run.pressure_bar)
    topic = T.ENCODER.name
    without = {5, 6, 7, 20, 33}                  # cycles that came without an encoder message
    gaps = {6: 2, 21: 1, 33: 3}                  # pressures rejected before these cycles
    plain, fast = MeasuredChannel(cfg), MeasuredChannel(cfg)
    measured = 0
    for i in range(min(len(run.edges), 40)):
        encoders = {} if i in without else {topic: EncoderCycle.from_array(run.edges[i])}
        gap = gaps.get(i, 0)
        m_plain, rej_plain = plain.process(encoders, res.cycle(i), gap)
        if encoders:
            m_fast, rej_fast = fast.process(encoders, res.cycle(i), gap)
            assert rej_fast == rej_plain
            np.testing.assert_array_equal(m_fast.amplitude_deg, m_plain.amplitude_deg)
            np.testing.assert_array_equal(m_fast.phase_deg, m_plain.phase_deg)
            measured += int(m_fast.present.any())
        else:
            assert not rej_plain and not m_plain.present.any()
            fast.skip(gap)
        assert {t: vars(k) for t, k in fast.trackers.items()} == {t: vars(k) for t, k in plain.trackers.items()}
    assert measured > 20
