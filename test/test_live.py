"""The three tva nodes as real processes over real DDS, observed from an rclpy node in this process.

Every test starts node processes (``python -m tva_ros.ros.nodes.<node> --ros-args --params-file F
-p ...``, under ``tva_ros.apps.launcher.Supervisor``), subscribes to them with the QoS of the topic
contract from a probe node in its own rclpy Context, bounds every wait with a timeout and stops
the processes in a ``finally`` (SIGINT, then SIGKILL after a timeout). conftest.py gives the
session its own ROS_DOMAIN_ID on localhost; children inherit os.environ.

Solver, monitor (and recorder) are started first and the source only once solver and monitor answer
(their latched topics arrived at the probe), so that the first cycles are not lost while processes
import; the source also holds its profile until its pressure subscribers (solver, monitor, recorder
and the probe as the observer) match: node_specs passes wait_for_subscribers.
"""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.apps.launcher import NodeSpec  # noqa: E402
from tva_ros.apps.live import node_specs  # noqa: E402
from tva_ros.ros.messages import decode_labelled  # noqa: E402
from tva_ros.core.units import roman  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402

from graph_support import NodeGraph, SpinningNode, by_name, kv, level_of, write_params  # noqa: E402

START_TIMEOUT_S = 30.0      # node processes import rclpy, numpy, scipy and build the model
STOP_TIMEOUT_S = 10.0
RTOL = 1e-9


# ----------------------------------------------------------------------------- helpers

def level_name(level: bytes) -> str:
    return {DiagnosticStatus.OK: 'OK', DiagnosticStatus.WARN: 'WARN', DiagnosticStatus.ERROR: 'ERROR',
            DiagnosticStatus.STALE: 'STALE'}.get(level, repr(level))


class Probe(SpinningNode):
    """A test node in its own Context, spun in a thread; records (monotonic time, msg) per topic."""

    def __init__(self, name: str = 'tva_live_probe'):
        super().__init__(name)
        self.received: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.on_message: dict[str, Callable[[float, Any], None]] = {}
        self._extra_nodes: list[Node] = []

    def listen(self, topic: T.Topic, node: Node | None = None, key: str | None = None,
               raw: bool = False) -> list[tuple[float, Any]]:
        """Subscribe to ``topic`` with its contract QoS; the list its messages (or CDR bytes) go to."""
        key = key or topic.name
        store = self.received[key]
        hook = self.on_message

        def cb(msg, _key=key, _store=store):
            t = time.monotonic()
            _store.append((t, msg))
            if _key in hook:
                hook[_key](t, msg)
        (node or self.node).create_subscription(T.message_class(topic.type), topic.name, cb,
                                                T.qos_profile(topic.qos), raw=raw)
        return store

    def late_node(self, name: str) -> Node:
        """A second node in the same context, created now (a late joiner), spun by the same executor."""
        node = Node(name, context=self.context)
        self._extra_nodes.append(node)
        self.executor.add_node(node)
        return node





def start_staged(graph: NodeGraph, probe: Probe, specs: list[NodeSpec]) -> float:
    """Every node but the source first (solver, monitor, recorder); the source once solver and monitor
    answer. The probe subscribes to the pressure (raw: cheap) as the observer node_specs counts in the
    source's ``wait_for_subscribers``: the source holds engine time at 0 until the probe matched it too,
    so that the probe sees the run from its first cycle. The monotonic time the source started."""
    if T.PRESSURE.name not in probe.received:
        probe.listen(T.PRESSURE, raw=True)
    modes = probe.listen(T.MODES, key='__ready_modes')
    alarms = probe.listen(T.ALARM, key='__ready_alarm')
    graph.start([s for s in specs if s.name != 'source'])
    graph.wait(lambda: modes and alarms, START_TIMEOUT_S, 'solver (/tva/natural_frequencies) and monitor (/tva/alarm)')
    t0 = time.monotonic()
    graph.start(by_name(specs, 'source'))
    return t0


def rel_close(actual, expected, what: str, rtol: float = RTOL) -> None:
    """Equal to ``rtol`` relative, entries near zero compared against the array's scale."""
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, f'{what}: shape {actual.shape} != {expected.shape}'
    finite = np.isfinite(expected)
    assert np.array_equal(finite, np.isfinite(actual)), f'{what}: NaN pattern differs'
    scale = float(np.max(np.abs(expected[finite]))) if finite.any() else 0.0
    np.testing.assert_allclose(actual[finite], expected[finite], rtol=rtol, atol=rtol * scale, err_msg=what)


@pytest.fixture
def probe():
    p = Probe()
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def graph():
    g = NodeGraph(stop_timeout_s=STOP_TIMEOUT_S)
    try:
        yield g
    finally:
        g.stop()


STEADY_SOURCE = dict(profile='steady', pressure_model='synthetic', load=1.0, time_scale=1.0,
                     cylinder_variation_pct=0.0, cycle_variation_pct=0.0, noise_bar=0.0, misfire_cylinder=0)


# ----------------------------------------------------------------------------- 1. equality

def test_steady_1800_equals_offline_core(tmp_path, probe, graph):
    params = write_params(tmp_path / 'params.yaml', {'config': 'rubber'},
                          tva_source=dict(STEADY_SOURCE, speed_rpm=1800.0))
    specs = node_specs(params)
    amp = probe.listen(T.AMPLITUDE)
    sec = probe.listen(T.SECTION_TORQUE)
    dmp = probe.listen(T.DAMPER)
    summ = probe.listen(T.SUMMARY)
    start_staged(graph, probe, specs)
    graph.wait(lambda: len(summ) >= 3 and amp and sec and dmp, 20.0, 'first solver results')

    # a late subscriber, created long after the solver published its latched topics
    late = probe.late_node('tva_live_late')
    modes = probe.listen(T.MODES, node=late, key='late_modes')
    crit = probe.listen(T.CRITICAL, node=late, key='late_critical')
    graph.wait(lambda: modes and crit, 10.0, 'latched modes / critical speeds at the late subscriber')

    # output rate over a window of about 3 s
    n0, t_start = len(summ), time.monotonic()
    time.sleep(3.0)
    window = summ[n0:]
    assert len(window) >= 10, f'only {len(window)} summaries in 3 s'
    # from the solver's stamps (its clock when it published): arrival times here add the jitter
    # of this process's executor
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in window]
    rate = (len(window) - 1) / (stamps[-1] - stamps[0])
    print(f'\n/tva/summary rate at 1800 r/min: {rate:.2f} /s ({len(window)} messages in '
          f'{time.monotonic() - t_start:.1f} s; expected 1800/120 = 15/s)')
    assert 13.5 <= rate <= 16.5, rate

    cfg = load_config('rubber')
    solver = Solver(cfg)
    pressure = np.tile(SyntheticPressure(cfg.engine).traces_bar(1800.0, 1.0, 720), (6, 1))
    r = solver.solve(1800.0, pressure)
    orders = [f'{k:g}' for k in ORDERS]
    stations = list(cfg.station_names)

    axes, data = decode_labelled(amp[-1][1])
    assert axes == [('order', orders), ('station', stations)]
    rel_close(data, r.amplitude_deg[0], 'order_amplitude')

    axes, data = decode_labelled(sec[-1][1])
    assert axes == [('section', ['front_end', 'rear_end']), ('quantity', ['peak', 'mean', 'vibratory_peak'])]
    expected = [[r.sections[s].peak_Nm[0], r.sections[s].mean_Nm[0], r.sections[s].vibratory_peak_Nm[0]]
                for s in ('front_end', 'rear_end')]
    rel_close(data, expected, 'section_torque')

    axes, data = decode_labelled(dmp[-1][1])
    elements = [d.name for d in cfg.dampers]
    assert elements, 'the rubber configuration has damper elements'
    assert axes == [('element', elements),
                    ('quantity', ['power_W', 'permissible_W', 'shear_stress_MPa', 'deformation_pct'])]
    expected = [[r.damper_power_W[e][0], r.permissible_power_W[e][0],
                 r.shear_stress_Pa[e][0] / 1e6 if e in r.shear_stress_Pa else np.nan,
                 r.deformation_pct[e][0] if e in r.deformation_pct else np.nan] for e in elements]
    rel_close(data, expected, 'damper')

    msg = summ[-1][1]
    values = dict(zip(msg.name, msg.position))
    meas = cfg.index(cfg.measurement_station)
    k = int(np.argmax(r.amplitude_deg[0, :, meas]))
    expected_summary = {
        'speed_rpm': 1800.0,
        'front_end_torque_Nm': r.sections['front_end'].peak_Nm[0],
        'rear_end_torque_Nm': r.sections['rear_end'].peak_Nm[0],
        'damper_power_W': sum(p[0] for p in r.damper_power_W.values()),
        'pulley_max_order': r.orders[k],
        'pulley_max_amplitude_deg': r.amplitude_deg[0, k, meas],
    }
    assert set(values) == set(expected_summary) | {'solve_time_ms'}
    for name, v in expected_summary.items():
        rel_close(values[name], v, f'summary {name}')
    assert 0.0 < values['solve_time_ms'] < 1000.0
    # every cycle of a steady, unperturbed run gives the same results
    for _, m in summ[-10:]:
        rel_close(dict(zip(m.name, m.position))['rear_end_torque_Nm'], expected_summary['rear_end_torque_Nm'],
                  'rear_end_torque of every cycle')

    axes, data = decode_labelled(modes[-1][1])
    assert axes == [('mode', [roman(m.number) for m in solver.modes])]
    rel_close(data, [m.frequency_hz for m in solver.modes], 'natural frequencies')
    axes, data = decode_labelled(crit[-1][1])
    assert axes == [('resonance', [c.label for c in solver.critical_speeds]),
                    ('quantity', ['order', 'mode', 'speed_rpm', 'frequency_hz'])]
    rel_close(data, [[c.order, c.mode, c.speed_rpm, c.frequency_hz] for c in solver.critical_speeds],
              'critical speeds')
    print(f'{len(solver.modes)} modes, {len(solver.critical_speeds)} critical speeds received latched; '
          f'rear-end torque {values["rear_end_torque_Nm"]:.2f} Nm, damper {values["damper_power_W"]:.1f} W')


# ----------------------------------------------------------------------------- 2. predictive alarm

RAMP_LOAD = 0.55    # at full load the engine at 1800 r/min is already inside the 1710-2550 barred range
RAMP_TIME_SCALE = 2.0   # 80 r/min per wall second: a 1 s stall of a busy machine costs 80 r/min of lead


def test_rubber_runup_predictive_warning_then_overload(tmp_path, probe, graph):
    params = write_params(tmp_path / 'params.yaml', {'config': 'rubber'},
                          tva_source=dict(STEADY_SOURCE, profile='ramp', ramp_from_rpm=1800.0, ramp_to_rpm=2200.0,
                                          ramp_rate_rpm_per_s=40.0, time_scale=RAMP_TIME_SCALE, load=RAMP_LOAD),
                          tva_solver={'use_sim_time': True}, tva_monitor={'use_sim_time': True})
    specs = node_specs(params)
    speed: list[float] = []                  # /engine/speed as received (best effort, may start late)
    solved: list[tuple[float, float]] = []   # (engine s stamp, speed_rpm) of each /tva/summary
    # (wall s, engine s, engine speed, speed of the last solved cycle, level, message, values)
    events: list[tuple[float, float, float, float, bytes, str, dict]] = []
    probe.on_message[T.SPEED.name] = lambda t, m: speed.append(m.data)
    probe.on_message[T.SUMMARY.name] = lambda t, m: solved.append(
        (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, dict(zip(m.name, m.position))['speed_rpm']))
    probe.listen(T.SPEED)
    probe.listen(T.SUMMARY)

    def on_alarm(t, m):
        eng, n_solved = solved[-1] if solved else (math.nan, math.nan)
        events.append((t, eng, speed[-1] if speed else math.nan, n_solved, level_of(m), m.message, kv(m)))
    probe.on_message[T.ALARM.name] = on_alarm
    probe.listen(T.ALARM)
    envelopes = probe.listen(T.ENVELOPE)
    t_source = start_staged(graph, probe, specs)

    def overload():
        return next((e for e in events if e[4] == DiagnosticStatus.ERROR and e[5].startswith('overload')), None)
    graph.wait(overload, 40.0, 'an ERROR overload alarm')
    graph.wait(lambda: solved and solved[-1][1] >= 2150.0, 20.0, 'the ramp to pass 2150 r/min')

    events = [(e[0] - t_source,) + e[1:] for e in list(events)]   # wall time since the source started
    print(f'\nalarms during the 1800 -> 2200 r/min run-up (40 r/min/s, x{RAMP_TIME_SCALE:g}, load {RAMP_LOAD:g}):')
    print('  wall s  engine s  engine r/min  solved r/min  level  message')
    for wall, eng, n, n_solved, level, message, _ in events:
        print(f'  {wall:6.2f}  {eng:8.2f}  {n:12.1f}  {n_solved:12.1f}  {level_name(level):5s}  {message}')

    def engine_speed(e) -> float:
        """The engine speed when the alarm arrived: the most advanced of what the probe and the monitor saw."""
        return float(np.nanmax([e[2], e[3], float(e[6].get('speed_rpm', 'nan'))]))

    approach = [e for e in events if e[4] == DiagnosticStatus.WARN
                and e[5].startswith('approaching barred speed range')]
    assert approach, f'no approach warning\n--- node output ---\n{graph.output()}'
    first = approach[0]
    m = re.match(r'approaching barred speed range (\d+)-(\d+) r/min', first[5])
    assert m, first[5]
    low, high = float(m.group(1)), float(m.group(2))
    assert 1800.0 < low < high, (low, high)
    n_warn = engine_speed(first)
    assert n_warn < low, f'approach warning at {n_warn:.0f} r/min, not before the range {low:g}-{high:g}'
    # the monitor's safe operating envelope of the range approached (/tva/envelope, issue 12): its
    # speeds inside the barred range, and there a safe load below the current one (which fails)
    from tva_ros.ros.messages import decode_labelled
    assert envelopes, 'no /tva/envelope with the approach warning'
    axes, env = decode_labelled(envelopes[0][1])
    assert axes[1] == ('quantity', ['speed_rpm', 'safe_load']) and env.shape[0] >= 1
    inside = (env[:, 0] >= low - 10.0) & (env[:, 0] <= high + 10.0)
    assert inside.any() and np.all((env[inside, 1] >= 0.0) & (env[inside, 1] < 1.0)), env
    err = next(e for e in events if e[4] == DiagnosticStatus.ERROR and e[5].startswith('overload'))
    n_err = engine_speed(err)
    assert err[0] > first[0], 'the overload error came before the approach warning'
    # raised on the cycle that crossed the limit (the speed in its message): inside the range,
    # within the predictor's resolution at its lower end
    n_msg = float(re.search(r'at (\d+) r/min$', err[5]).group(1))
    assert low - 20.0 <= n_msg <= high, f'overload raised at {n_msg:.0f} r/min (barred range {low:g}-{high:g})'
    # and it reached the probe soon after: the engine went on by at most ~2 s of wall time
    assert n_err - n_msg <= 2.0 * 40.0 * RAMP_TIME_SCALE, f'overload raised at {n_msg:.0f}, received at {n_err:.0f} r/min'
    print(f'first approach warning at {n_warn:.0f} r/min (wall {first[0]:.2f} s) for {low:g}-{high:g} r/min, '
          f'{low - n_warn:.0f} r/min / {(low - n_warn) / 40.0:.1f} engine s ahead; '
          f'first overload error at {n_err:.0f} r/min (wall {err[0]:.2f} s): {err[5]}')


# ----------------------------------------------------------------------------- 3. no damper at 6/I

def test_no_damper_at_6th_order_critical_speed(tmp_path, probe, graph):
    params = write_params(tmp_path / 'params.yaml', {'config': 'none'},
                          tva_source=dict(STEADY_SOURCE, speed_rpm=2166.0))
    diags = probe.listen(T.DIAGNOSTICS)
    start_staged(graph, probe, node_specs(params))

    def rear_error():
        for _, arr in list(diags):
            for st in arr.status:
                if st.name == 'tva_monitor: rear_end_torque' and level_of(st) == DiagnosticStatus.ERROR:
                    return st
        return None
    st = graph.wait(rear_error, 30.0, "'tva_monitor: rear_end_torque' at ERROR on /diagnostics")
    values = kv(st)
    print(f"\nno damper at 2166 r/min: {st.name} {level_name(level_of(st))}: {st.message}; values {values}")
    assert float(values['value']) > 5413.0
    assert float(values['error']) == pytest.approx(5413.0)
    assert abs(float(values['speed_rpm']) - 2166.0) < 1e-6
    assert st.hardware_id == 'tva_ros'


# ----------------------------------------------------------------------------- 4. recording

def test_recording_to_bag(tmp_path, probe, graph):
    record = tmp_path / 'bag'
    params = write_params(tmp_path / 'params.yaml', {'config': 'rubber'},
                          tva_source=dict(STEADY_SOURCE, speed_rpm=1800.0))
    specs = node_specs(params, record_dir=record)
    summ = probe.listen(T.SUMMARY)
    start_staged(graph, probe, specs)
    graph.wait(lambda: len(summ) >= 1, 20.0, 'first /tva/summary')
    # at least one /diagnostics period from the monitor and some 45 cycles
    graph.wait(lambda: len(summ) >= 45, 15.0, '45 summaries')
    codes = graph.stop(signal.SIGINT)
    time.sleep(0.3)                                   # nothing more can arrive
    received = len(summ)
    assert all(c == 0 for c in codes), (codes, graph.exit_codes(), graph.output())
    assert all(c == 0 for c in graph.exit_codes().values()), graph.exit_codes()

    assert (record / 'metadata.yaml').is_file(), list(record.iterdir())
    mcaps = sorted(record.glob('*.mcap'))
    assert mcaps, list(record.iterdir())

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    counts_rb: Counter[str] = Counter()
    pressure_rb = None
    with AnyReader([record], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        declared = {c.topic: c.msgtype for c in reader.connections}
        for conn, _, raw in reader.messages():
            counts_rb[conn.topic] += 1
            if conn.topic == T.PRESSURE.name and pressure_rb is None:
                pressure_rb = reader.deserialize(raw, conn.msgtype)

    from mcap_ros2.reader import read_ros2_messages
    counts_mcap: Counter[str] = Counter()
    pressure_mcap = None
    for path in mcaps:
        for m in read_ros2_messages(str(path)):
            topic = m.channel.topic
            counts_mcap[topic] += 1
            if topic == T.PRESSURE.name and pressure_mcap is None:
                pressure_mcap = m.ros_msg

    # time_scale 1: no /clock; no encoder in these params: no measured channel
    produced = [t for t in T.ALL if t is not T.CLOCK and t not in T.NEED_ENCODER]
    print(f'\nbag {record.name}: {sum(counts_rb.values())} messages in {", ".join(p.name for p in mcaps)}')
    for t in T.ALL:
        print(f'  {t.name:32s} rosbags {counts_rb[t.name]:5d}  mcap {counts_mcap[t.name]:5d}')
    for t in produced:
        assert declared.get(t.name) == t.type, (t.name, declared.get(t.name))
        assert counts_rb[t.name] > 0, f'{t.name} not in the bag'
    assert counts_rb == counts_mcap
    print(f'/tva/summary: {counts_rb[T.SUMMARY.name]} in the bag, {received} received by the test subscriber')
    assert abs(counts_rb[T.SUMMARY.name] - received) <= 5
    assert counts_rb[T.SPEED.name] >= counts_rb[T.SUMMARY.name] - 5

    cfg = load_config('rubber')
    expected = np.tile(SyntheticPressure(cfg.engine).traces_bar(1800.0, 1.0, 720), (6, 1))
    for name, msg in (('rosbags', pressure_rb), ('mcap', pressure_mcap)):
        dims = msg.layout.dim
        assert [(d.label, d.size, d.stride) for d in dims] == [('cylinder', 6, 4320), ('crank_angle', 720, 720)], name
        assert msg.layout.data_offset == 0
        data = np.asarray(msg.data, dtype=float)
        assert data.size == 4320, name
        rel_close(data.reshape(6, 720), expected, f'pressure from {name}')


# ----------------------------------------------------------------------------- 5. parameters

def _node_argv(node: str, *params: str) -> list[str]:
    argv = [sys.executable, '-m', f'tva_ros.ros.nodes.{node}', '--ros-args']
    for p in params:
        argv += ['-p', p]
    return argv


def test_invalid_parameters_exit_nonzero():
    procs = {
        'solver': subprocess.Popen(_node_argv('solver', 'config:=/nonexistent.yaml'), env=dict(os.environ),
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True),
        'source': subprocess.Popen(_node_argv('source', 'samples_per_cycle:=10'), env=dict(os.environ),
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True),
    }
    out = {}
    try:
        for name, proc in procs.items():
            out[name], _ = proc.communicate(timeout=START_TIMEOUT_S)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    print(f"\nsolver exit {procs['solver'].returncode}: {out['solver'].strip()}")
    print(f"source exit {procs['source'].returncode}: {out['source'].strip()}")
    # the README: a node that cannot start exits with code 2 and logs `<node>: <file>: <key>: <problem>`
    assert procs['solver'].returncode == 2
    assert re.search(r'^\[ERROR\] \[[0-9.]+\] \[tva\]: tva_solver: /nonexistent.yaml: file not found$',
                     out['solver'], re.M), out['solver']
    assert procs['source'].returncode == 2
    assert re.search(r'^\[ERROR\] \[[0-9.]+\] \[tva\]: tva_source: parameter samples_per_cycle: invalid value: '
                     r'.*out of range\. Min: 50, Max: 7200, value: 10', out['source'], re.M), out['source']


def test_broken_configuration_exits_2_with_file_key_problem(tmp_path):
    """`file: key: problem` at node start, exactly, and exit code 2 (the README's bad-input table)."""
    bad = tmp_path / 'engine.yaml'
    bad.write_text('engine: {cylinders: 0}\n')
    proc = subprocess.run(_node_argv('monitor', f'config:={bad}'), env=dict(os.environ), stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=START_TIMEOUT_S)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    assert re.search(rf'^\[ERROR\] \[[0-9.]+\] \[tva\]: tva_monitor: {re.escape(str(bad))}: engine.cylinders: '
                     rf'expected a positive integer, got 0$', text, re.M), text


def _set_film(probe: Probe, graph: NodeGraph, value: float):
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(probe.node, 'tva_solver')
    assert client.wait_for_services(timeout_sec=START_TIMEOUT_S), 'tva_solver parameter services'
    future = client.set_parameters([Parameter('film_temperature_C', Parameter.Type.DOUBLE, value)])
    graph.wait(future.done, 10.0, 'the SetParameters response')
    return future.result().results[0]


def test_film_temperature_at_run_time(tmp_path, probe, graph):
    # rubber: no viscous damper, the parameter is refused with a reason
    graph.start(_specs_solver(tmp_path, 'rubber'))
    result = _set_film(probe, graph, 80.0)
    print(f'\nrubber: film_temperature_C := 80.0 -> successful={result.successful}, reason {result.reason!r}')
    assert not result.successful
    assert 'viscous' in result.reason
    graph.stop()
    graph.sups.clear()

    # viscous: accepted, the latched natural frequencies are republished
    modes = probe.listen(T.MODES)
    graph.start(_specs_solver(tmp_path, 'viscous'))
    graph.wait(lambda: modes, START_TIMEOUT_S, 'latched natural frequencies at 115 C')
    _, at115 = decode_labelled(modes[-1][1])
    n_before = len(modes)
    result = _set_film(probe, graph, 80.0)
    print(f'viscous: film_temperature_C := 80.0 -> successful={result.successful}, reason {result.reason!r}')
    assert result.successful, result.reason
    graph.wait(lambda: len(modes) > n_before, 10.0, 'natural frequencies republished')
    _, at80 = decode_labelled(modes[-1][1])
    cfg = load_config('viscous')
    rel_close(at115, [m.frequency_hz for m in Solver(cfg).modes], 'modes at 115 C')
    rel_close(at80, [m.frequency_hz for m in Solver(cfg.with_film_temperature(80.0)).modes], 'modes at 80 C')
    assert not np.allclose(at115, at80)
    print(f'natural frequencies (Hz) at 115 C: {np.round(at115[:4], 3)}, at 80 C: {np.round(at80[:4], 3)}')
    graph.check_running()
    # out-of-range values are refused too, and the node stays up
    result = _set_film(probe, graph, 300.0)
    assert not result.successful and '300' in result.reason
    graph.check_running()


def _specs_solver(tmp_path: Path, config: str) -> list[NodeSpec]:
    params = write_params(tmp_path / f'params_{config}.yaml', {'config': config})
    return by_name(node_specs(params), 'solver')
