"""Inputs a test cell gets wrong: two engines on one domain, a wrong message type, odd layouts.

1. Pure: ``PublisherStreams`` (publishers told apart by their sequence numbers), the stride
   and samples-per-cycle checks of ``decode_pressure``.
2. The solver node in-process, fed with the info dicts DDS gives (sequence numbers): two
   engines interleaved at 1500 and 1800 r/min are never paired across; one left: solving again.
3. Over real DDS: two publishers of the inputs (1500 and 1800 r/min) -> no cycle solved, the
   input diagnostics WARN names both publishers; a wrong-type publisher of /engine/speed is
   named as such (not as a stale speed).
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')

from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from graph_support import recording_solver  # noqa: E402
from tva_ros.core.pipeline import MAX_SAMPLES, InputError  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.monitoring.pairing import PublisherStreams  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import decode_pressure, pressure_message  # noqa: E402

N_CYL = 6
MS = 1_000_000


def good_pressure(n: int = 360, speed: float = 1800.0) -> np.ndarray:
    return np.repeat(DigitisedPressure().traces_bar(speed, 1.0, n)[None, :], N_CYL, axis=0)


# =========================================================================== 1. pure
def test_streams_one_publisher_with_losses_and_a_restart():
    st = PublisherStreams(timeout_s=2.0)
    for i, seq in enumerate([1, 2, 3, 5, 9, 10]):          # lost messages: still one stream
        assert st.add(seq, i * 0.01) == 1
    assert st.add(1, 5.0) == 1                              # restarted (numbers from 1) after a pause


def test_streams_two_publishers_interleaved():
    st = PublisherStreams(timeout_s=2.0)
    counts = [st.add(seq, i * 0.01) for i, seq in enumerate([1, 1, 2, 2, 3, 3])]
    assert counts[-1] == 2
    st2 = PublisherStreams(timeout_s=2.0)                   # one started long before the other
    counts = [st2.add(seq, i * 0.01) for i, seq in enumerate([500, 501, 1, 502, 2, 503])]
    assert counts[-1] == 2
    assert st2.add(504, 3.0) == 1                           # the second stopped 2 s ago: one left


def test_column_major_layout_is_rejected_with_the_reason():
    p = good_pressure()
    msg = pressure_message(p)
    msg.layout.dim[0].stride, msg.layout.dim[1].stride = N_CYL * 360, 1        # column-major strides
    msg.data = p.T.ravel().tolist()
    with pytest.raises(InputError) as err:
        decode_pressure(msg, N_CYL)
    assert str(err.value) == (f'pressure layout strides are ({N_CYL * 360}, 1), a row-major {N_CYL} x 360 array has '
                              f'({N_CYL * 360}, 360) (column-major or padded layouts are not accepted)')
    ok = pressure_message(p)
    np.testing.assert_array_equal(decode_pressure(ok, N_CYL), p)


def test_padded_rows_are_rejected():
    msg = pressure_message(good_pressure())
    msg.layout.dim[1].stride = 400                          # rows of 400 with 360 used
    with pytest.raises(InputError, match='strides'):
        decode_pressure(msg, N_CYL)


def test_samples_per_cycle_bound():
    """One huge message (6 x 60 000) is refused before its data is touched; the bound itself passes."""
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    msg = Float64MultiArray(layout=pressure_message(good_pressure(72)).layout)
    msg.layout.dim[1].size, msg.layout.dim[1].stride, msg.layout.dim[0].stride = 60_000, 60_000, 6 * 60_000
    with pytest.raises(InputError) as err:
        decode_pressure(msg, N_CYL)                        # no data at all: the layout alone decides
    assert str(err.value) == f'pressure has 60000 samples per cycle, at most {MAX_SAMPLES} (0.1 deg) are accepted'
    solver = Solver(load_config('rubber'))
    solver.validate_cycle(1800.0, good_pressure(MAX_SAMPLES))
    with pytest.raises(InputError, match=f'at most {MAX_SAMPLES}'):
        solver.validate_cycle(1800.0, good_pressure(MAX_SAMPLES + 2))


# =========================================================================== 2. the node in-process
@pytest.fixture()
def node(rclpy_context):
    with recording_solver(rclpy_context) as node:
        yield node


def test_interleaved_engines_are_never_paired_across(node):
    """Engine A at 1500 and engine B at 1800 r/min, messages interleaved: nothing solved, counted."""
    seq = {'A': 0, 'B': 0}
    t = 0
    for k in range(20):
        for engine, rpm in (('A', 1500.0), ('B', 1800.0)):
            seq[engine] += 1
            t += 2
            node._on_speed(Float64(data=rpm), {'source_timestamp': t * MS, 'publication_sequence_number': seq[engine]})
            node._on_pressure(pressure_message(good_pressure(360, rpm) + 1e-3 * t),
                              {'source_timestamp': (t + 1) * MS, 'publication_sequence_number': seq[engine]})
    assert 1800.0 not in node.solved[1:] and len(node.solved) <= 1     # at most A's very first, alone
    assert node.rejected['several_sources'] >= 70
    assert '2 publishers at once' in node.rejections.first['several_sources']


def test_one_engine_left_is_solved_again(node, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr('tva_ros.ros.nodes.solver.time.monotonic', lambda: clock[0])
    t = 0
    for seq in range(1, 6):                                 # A and B at once
        for rpm, s in ((1500.0, seq), (1800.0, seq + 1000)):
            t += 2
            clock[0] += 0.01
            node._on_speed(Float64(data=rpm), {'source_timestamp': t * MS, 'publication_sequence_number': s})
    clock[0] += 3.0                                         # B gone for longer than the stream timeout
    for seq in range(6, 12):
        t += 20
        clock[0] += 0.02
        node._on_speed(Float64(data=1500.0), {'source_timestamp': t * MS, 'publication_sequence_number': seq})
        node._on_pressure(pressure_message(good_pressure(360) + 1e-3 * t),
                          {'source_timestamp': (t + 1) * MS, 'publication_sequence_number': seq})
    assert node.solved == [1500.0] * 6


# =========================================================================== 3. over DDS
class Graph:
    """The solver node and publisher nodes in one context, spun by one thread."""

    def __init__(self, context):
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from diagnostic_msgs.msg import DiagnosticArray
        from tva_ros.ros.nodes.solver import SolverNode
        self.solver = SolverNode(context=context)
        self.solver.solved = []
        publish = self.solver.publish_results
        self.solver.publish_results = lambda r, ms: (self.solver.solved.append(float(r.speed_rpm[0])), publish(r, ms))
        self.probe = Node('probe', context=context)
        self.diags = []
        self.probe.create_subscription(DiagnosticArray, T.DIAGNOSTICS.name,
                                       lambda m: self.diags.extend(s for s in m.status if s.name == 'tva_solver: input'),
                                       T.qos_profile('reliable', depth=100))
        self.engines = []
        self.ex = SingleThreadedExecutor(context=context)
        for n in (self.solver, self.probe):
            self.ex.add_node(n)
        self.errors = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set():
            try:
                self.ex.spin_once(timeout_sec=0.02)
            except Exception as exc:      # noqa: BLE001 - re-raised by close()
                self.errors.append(exc)

    def engine(self, name):
        from rclpy.node import Node
        node = Node(name, context=self.solver.context)
        pubs = (node.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos)),
                node.create_publisher(Float64MultiArray, T.PRESSURE.name, T.qos_profile(T.PRESSURE.qos)))
        self.engines.append(node)
        return pubs

    def wait(self, cond, timeout, what):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return
            time.sleep(0.02)
        raise AssertionError(f'timed out waiting for {what}; diagnostics: {[d.message for d in self.diags[-3:]]}')

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        for n in self.engines + [self.probe, self.solver]:
            n.destroy_node()
        if self.errors:
            raise self.errors[0]


def test_two_engines_on_one_domain_are_detected_and_not_solved(rclpy_context):
    g = Graph(rclpy_context)
    try:
        a, b = g.engine('cell_a'), g.engine('cell_b')
        g.wait(lambda: g.solver.count_publishers(T.PRESSURE.name) == 2 and a[1].get_subscription_count()
               and b[1].get_subscription_count(), 20.0, 'both engines matched')
        for k in range(60):
            for (speed, pressure), rpm in ((a, 1500.0), (b, 1800.0)):
                speed.publish(Float64(data=rpm))
                time.sleep(0.002)
                pressure.publish(pressure_message(good_pressure(360, rpm) + 1e-3 * k))
            time.sleep(0.01)
        g.wait(lambda: g.solver.rejected['several_sources'] >= 50, 20.0, 'several_sources rejections')
        g.wait(lambda: any('input publishers' in d.message and '/cell_a' in d.message and '/cell_b' in d.message
                           for d in g.diags), 10.0, 'a WARN naming both publisher nodes')
        assert g.solver.solved.count(1800.0) <= 1 and g.solver.solved.count(1500.0) <= 1, g.solver.solved
        status = next(d for d in g.diags if 'input publishers' in d.message)
        assert status.level == b'\x01' or status.level == 1            # WARN
        assert '2 publishers of /engine/cylinder_pressure' in status.message
    finally:
        g.close()


WRONG_TYPE = (
    'import rclpy, time\n'
    'from rclpy.node import Node\n'
    'from std_msgs.msg import String\n'
    'rclpy.init()\n'
    'n = Node("cell_c")\n'
    'p = n.create_publisher(String, "/engine/speed", 5)\n'
    'while rclpy.ok():\n'
    '    p.publish(String(data="1800 rpm")); time.sleep(0.05)\n')


def test_wrong_type_speed_publisher_is_named(rclpy_context):
    """A String on /engine/speed (another process: DDS refuses two types in one): named as such."""
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, '-c', WRONG_TYPE], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    g = Graph(rclpy_context)
    try:
        _, pressure = g.engine('cell_d')
        g.wait(lambda: pressure.get_subscription_count()
               and any(i.topic_type == 'std_msgs/msg/String' and i.node_name == 'cell_c'
                       for i in g.solver.get_publishers_info_by_topic(T.SPEED.name)),
               30.0, 'the pressure matched and the String publisher (with its node name) in the graph')
        g.solver._publish_diagnostics()
        for k in range(5):
            pressure.publish(pressure_message(good_pressure(360) + 1e-3 * k))
            time.sleep(0.05)
        g.wait(lambda: g.solver.rejections.total >= 3, 10.0, 'the pressures rejected')
        first = g.solver.rejections.first.get('no_speed', '')
        assert first.startswith('no usable speed: /cell_c (gid '), first
        assert first.endswith('publishes std_msgs/msg/String on /engine/speed, expected std_msgs/msg/Float64: '
                              'its messages are not received'), first
        g.wait(lambda: any(d.message.startswith('input publishers: /cell_c (gid ') for d in g.diags), 5.0,
               'the WARN naming the wrong-type publisher')
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        g.close()
