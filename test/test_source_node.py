"""The tva_source node, started in its own process, received over real DDS in this process."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

# test/conftest.py gives each session its own domain; without it, still stay off domain 0.
os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 100)))

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from tva_ros.ros import topics  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402
from tva_ros.sim.clock import CycleClock  # noqa: E402
from tva_ros.sim.schedule import Ramp, Schedule  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 20.0


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(REPO)] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('ROS_DOMAIN_ID', os.environ['ROS_DOMAIN_ID'])
    return env


def source_cmd(*params: str) -> list[str]:
    argv = [sys.executable, '-m', 'tva_ros.ros.nodes.source', '--ros-args']
    for p in params:
        argv += ['-p', p]
    return argv


class Source:
    """The node process; stopped with SIGINT (Ctrl-C) or SIGTERM, its output kept."""

    def __init__(self, *params: str):
        self.proc = subprocess.Popen(source_cmd(*params), env=child_env(), stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.output = ''

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.output, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.output, _ = self.proc.communicate()
            raise AssertionError(f'source did not stop within {timeout} s:\n{self.output}')
        return self.proc.returncode


class Listener:
    """Subscribes to speed, pressure and clock with the topic contract's QoS; records, per message,
    when the source sent it (DDS source timestamp, s): the source's pacing, without the jitter
    of this process's executor (a busy moment here bunches arrivals, not sends)."""

    def __init__(self, context, which: tuple[str, ...] = ('pressure', 'speed', 'clock')):
        self.node = Node('tva_source_test_listener', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.pressure: list[tuple[float, Float64MultiArray]] = []
        self.speed: list[tuple[float, float]] = []
        self.clock: list[tuple[float, float]] = []
        q = topics.qos_profile

        def sent(info) -> float:
            return info['source_timestamp'] * 1e-9
        if 'pressure' in which:
            self.node.create_subscription(Float64MultiArray, topics.PRESSURE.name,
                                          lambda m, info: self.pressure.append((sent(info), m)),
                                          q(topics.PRESSURE.qos))
        if 'speed' in which:
            self.node.create_subscription(Float64, topics.SPEED.name,
                                          lambda m, info: self.speed.append((sent(info), m.data)),
                                          q(topics.SPEED.qos))
        if 'clock' in which:
            self.node.create_subscription(
                Clock, topics.CLOCK.name,
                lambda m, info: self.clock.append((sent(info), m.clock.sec + 1e-9 * m.clock.nanosec)),
                q(topics.CLOCK.qos))

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def received(self) -> int:
        return len(self.pressure) + len(self.speed) + len(self.clock)

    def wait_first(self, source: Source, timeout: float = START_TIMEOUT_S) -> None:
        end = time.monotonic() + timeout
        while not self.received() and time.monotonic() < end:
            if source.proc.poll() is not None:
                break
            self.executor.spin_once(timeout_sec=0.05)
        if not self.received():
            source.stop()
            raise AssertionError(f'no message within {timeout} s:\n{source.output}')
        # a foreign source in the same ROS domain (another session) would spoil every count
        others = self.node.count_publishers(topics.SPEED.name) - 1
        if others:
            source.stop()
            raise AssertionError(f'{others} other publisher(s) of {topics.SPEED.name} in ROS domain '
                                 f"{os.environ['ROS_DOMAIN_ID']}: set TVA_TEST_DOMAIN_ID to a free domain")

    def clear(self) -> None:
        self.pressure.clear()
        self.speed.clear()
        self.clock.clear()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture()
def listener(rclpy_context):
    lis = Listener(rclpy_context)
    yield lis
    lis.close()


def send_rate(samples: list) -> float:
    """Messages per second, from the send times of the first and the last."""
    t = [s[0] for s in samples]
    return (len(t) - 1) / (t[-1] - t[0])


def engine():
    return load_config('rubber').engine


# ------------------------------------------------------------------------------------------

def test_steady_layout_values_and_rate(listener):
    src = Source('profile:=steady', 'speed_rpm:=1800.0', 'samples_per_cycle:=720', 'noise_bar:=0.0',
                 'cylinder_variation_pct:=0.0')
    try:
        listener.wait_first(src)
        listener.clear()
        listener.spin_for(2.0)
    finally:
        rc = src.stop(signal.SIGINT)
    assert rc == 0, src.output
    assert 'published' in src.output and 'cycles' in src.output

    msgs = listener.pressure
    assert len(msgs) >= 20, f'{len(msgs)} messages in 2 s'
    rate = send_rate(msgs)
    assert rate == pytest.approx(1800.0 / 120.0, rel=0.10), f'pressure rate {rate:.2f}/s'
    assert send_rate(listener.speed) == pytest.approx(15.0, rel=0.10)
    assert {v for _, v in listener.speed} == {1800.0}

    msg = msgs[-1][1]
    dims = msg.layout.dim
    assert [d.label.partition(':')[0] for d in dims] == ['cylinder', 'crank_angle']
    assert [d.size for d in dims] == [6, 720]
    data = np.asarray(msg.data).reshape(6, 720)
    expected = SyntheticPressure(engine()).traces_bar(1800.0)
    np.testing.assert_allclose(data, np.broadcast_to(expected, (6, 720)), rtol=1e-12, atol=1e-9)
    assert data[:, 0].max() > 100.0        # near firing TDC: combustion pressure, bar abs


def test_time_scale_publishes_clock(rclpy_context):
    listener = Listener(rclpy_context, which=('pressure', 'clock'))
    src = Source('profile:=steady', 'speed_rpm:=1800.0', 'time_scale:=10.0')
    try:
        listener.wait_first(src)
        listener.clear()
        listener.spin_for(2.0)
    finally:
        rc = src.stop(signal.SIGTERM)
        listener.close()
    assert rc == 0, src.output
    clock = listener.clock
    assert len(clock) > 100
    wall = clock[-1][0] - clock[0][0]
    engine_dt = clock[-1][1] - clock[0][1]
    assert engine_dt / wall == pytest.approx(10.0, rel=0.10)
    assert all(b[1] > a[1] for a, b in zip(clock, clock[1:]))      # engine time advances
    steps = np.diff([c[1] for c in clock])
    assert np.median(steps) == pytest.approx(120.0 / 1800.0, rel=1e-6)   # one cycle per tick
    assert send_rate(clock) == pytest.approx(150.0, rel=0.10)         # 10 x 15 cycles/s
    assert len(listener.pressure) >= 0.8 * 150.0 * 2.0                     # best effort: nearly all


def test_keeps_up_at_20x_max_speed(rclpy_context):
    """2550 r/min x 20 = 425 cycles/s (6 x 720 pressure, speed, clock) without falling behind.

    The listener takes /clock only: a Python executor in this process cannot take all three
    topics at 425/s (best effort: it would drop), which says nothing about the source.
    """
    listener = Listener(rclpy_context, which=('clock',))
    src = Source('profile:=steady', 'speed_rpm:=2550.0', 'time_scale:=20.0')
    try:
        listener.wait_first(src)
        listener.spin_for(0.5)
        listener.clear()
        listener.spin_for(2.0)
    finally:
        rc = src.stop()
        listener.close()
    assert rc == 0, src.output
    clock = listener.clock
    rate = send_rate(clock)
    assert rate == pytest.approx(425.0, rel=0.10), f'clock rate {rate:.1f}/s'
    engine_rate = (clock[-1][1] - clock[0][1]) / (clock[-1][0] - clock[0][0])
    assert engine_rate == pytest.approx(20.0, rel=0.10)
    sent = float(src.output.rsplit('cycles in', 1)[1].split('(')[1].split('/s')[0])
    assert sent == pytest.approx(425.0, rel=0.05), src.output


def test_ramp_speeds_and_stop_at_end(listener):
    # wait_for_subscribers: the profile starts once this listener is matched, so all cycles arrive
    src = Source('profile:=ramp', 'ramp_from_rpm:=1000.0', 'ramp_to_rpm:=1300.0',
                 'ramp_rate_rpm_per_s:=100.0', 'time_scale:=2.0', 'stop_at_end:=true',
                 'wait_for_subscribers:=1')
    try:
        t0 = time.monotonic()
        while src.proc.poll() is None and time.monotonic() - t0 < 30.0:
            listener.spin_for(0.05)
        listener.spin_for(0.2)
    finally:
        rc = src.stop()
    assert rc == 0, src.output
    assert 'profile ended' in src.output
    speeds = [v for _, v in listener.speed]
    expected = [c.speed_rpm for c in CycleClock(Schedule([Ramp(1000.0, 1300.0, 100.0)]))]
    assert len(expected) == 29                                     # 3 s at 1000 .. 1300 r/min
    assert speeds == pytest.approx(expected, rel=1e-12)            # every cycle, in order
    assert f'published {len(expected)} cycles' in src.output
    assert len(listener.pressure) == len(expected)


def test_schedule_file_shipped(listener):
    src = Source('profile:=schedule', 'schedule_file:=schedule_runup.yaml')
    try:
        listener.wait_first(src)
        listener.spin_for(1.0)
    finally:
        rc = src.stop()
    assert rc == 0, src.output
    assert {v for _, v in listener.speed} == {1000.0}     # the first 5 s steady at 1000 r/min
    assert '3 segment(s)' in src.output


@pytest.mark.parametrize('param, words', [
    ('samples_per_cycle:=10', ('samples_per_cycle', 'out of range')),
    ('load:=-1.0', ('load', 'out of range')),
    ('speed_rpm:=1800', ('speed_rpm', 'wrong type')),
    ('speed_rpm:=3000.0', ('speed_rpm', 'outside the engine speed range')),
    ('profile:=sine', ('profile', 'steady, ramp, schedule')),
    ('misfire_cylinder:=7', ('misfire_cylinder', '1..6')),
])
def test_invalid_parameter_exits_nonzero(param, words):
    proc = subprocess.run(source_cmd(param), env=child_env(), stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    assert 'ERROR' in out and all(w in out for w in words), out


def test_runtime_parameters_in_process(rclpy_context):
    """Mutable parameters are validated and applied; read-only ones are refused."""
    from rclpy.parameter import Parameter

    from tva_ros.ros.nodes.source import SourceNode

    node = SourceNode(context=rclpy_context)
    try:
        ok = node.set_parameters([Parameter('speed_rpm', value=2000.0)])[0]
        assert ok.successful, ok.reason
        assert node.cycle_clock.next_cycle().speed_rpm == 2000.0
        bad = node.set_parameters([Parameter('speed_rpm', value=3000.0)])[0]
        assert not bad.successful and 'outside the engine speed range' in bad.reason
        ro = node.set_parameters([Parameter('samples_per_cycle', value=1440)])[0]
        assert not ro.successful and 'read-only' in ro.reason
        assert node.set_parameters([Parameter('misfire_cylinder', value=2)])[0].successful
        out = node.pressure.cycle(2000.0, 1.0)
        assert out[1].max() < 0.8 * out[0].max()                    # cylinder 2 misfires
        assert not node.set_parameters([Parameter('misfire_cylinder', value=9)])[0].successful
    finally:
        node.destroy_node()
