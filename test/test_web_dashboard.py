"""The live web dashboard: its state against real solver messages, its server, and the page in Chromium.

1. ``LiveState`` fed with the serialized messages of a real solver cycle (``cycle_messages``)
   must hand the page exactly the published numbers; the monitor's barred-range text is parsed
   back into the ranges ``predict_barred_ranges`` found; the speed map, the history and the
   per-browser cursors are checked on hand-sized cases.
2. The HTTP/WebSocket server: routes, nothing loaded from elsewhere, frames decimated to the
   browser's rate without losing history rows.
3. ``tva dashboard`` as a process finds a graph over DDS by itself.
4. A real headless Chromium (Debian's ``chromium`` through Playwright, installed by
   ``scripts/install_test_deps.sh``; these tests skip LOUDLY without it): the page shows the
   published numbers in its ``data-tva`` elements, two browsers at once see STALE when the graph
   stops and the new values when it comes back, the alarm banner turns WARN before the barred
   range in a fast run-up of the real nodes (screenshot saved), and the update rate and latency
   at 10x the nominal cycle rate are measured (printed, as ``python -m tva_ros.bench.dashboard``).
"""
from __future__ import annotations

import json
import math
import re
import sys
import threading
import time
import urllib.error
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
pytest.importorskip('websockets')

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from tva_ros.apps import web_state as W  # noqa: E402
from tva_ros.apps.live import node_specs  # noqa: E402
from tva_ros.apps.web_dashboard import (config_of_params, dashboard_while, deserialize, parse_address,  # noqa: E402
                                        start_web_dashboard)
from tva_ros.apps.web_server import start_server, static_dir, stop_server  # noqa: E402
from tva_ros.bench import dashboard as B  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.core.limits import Level  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402
from tva_ros.monitoring.alarms import predict_barred_ranges  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.diagnostics import check_status  # noqa: E402
from tva_ros.ros.messages import ResultMessages, cycle_messages  # noqa: E402

from graph_support import NodeGraph, SpinningNode, by_name, write_params  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 30.0
REQUIRED = ('speed_rpm', 'alarm_level', 'alarm_message', 'front_end_torque_Nm', 'rear_end_torque_Nm',
            'damper_power_W', 'pulley_amplitude_deg')


# ----------------------------------------------------------------------------- real messages

class Cycle:
    """One solved cycle of a configuration and every message the graph would publish for it."""

    def __init__(self, variant: str, speed_rpm: float, load: float = 1.0, stamp_s: float = 12.5):
        self.cfg = load_config(variant)
        self.solver = Solver(self.cfg)
        rm = ResultMessages(self.solver)
        self.pressure = np.tile(SyntheticPressure(self.cfg.engine).traces_bar(speed_rpm, load, 720),
                                (self.cfg.engine.cylinders, 1))
        self.r = self.solver.solve(speed_rpm, self.pressure)
        sec = int(stamp_s)
        stamp = Time(sec=sec, nanosec=int(round((stamp_s - sec) * 1e9)))
        self.messages = dict(cycle_messages(rm, self.r, 0.25, stamp))
        self.messages[T.MODES.name] = rm.modes()
        self.messages[T.CRITICAL.name] = rm.critical_speeds()
        self.summary = dict(zip(self.messages[T.SUMMARY.name].name, self.messages[T.SUMMARY.name].position))
        self.meas = self.cfg.index(self.cfg.measurement_station)

    def barred(self):
        e = self.cfg.engine
        return predict_barred_ranges(self.solver, self.pressure, np.arange(e.speed_min_rpm, e.speed_max_rpm + 1e-9, 10.0))

    def alarm(self, level=DiagnosticStatus.WARN, message='approaching') -> DiagnosticStatus:
        """/tva/alarm as the monitor writes it: barred_range[i] = SpeedRange.describe()."""
        ranges = self.barred()
        st = DiagnosticStatus(name='tva_monitor: alarm', hardware_id='tva_ros', level=level, message=message)
        st.values = [KeyValue(key='speed_rpm', value=f'{self.summary["speed_rpm"]:.6g}'),
                     KeyValue(key='barred_ranges', value=str(len(ranges)))]
        st.values += [KeyValue(key=f'barred_range[{i}]', value=r.describe()) for i, r in enumerate(ranges)]
        return st

    def diagnostics(self) -> DiagnosticArray:
        arr = DiagnosticArray()
        for c in self.r.checks:
            arr.status.append(check_status(c.name, Level(int(c.level[0])), float(c.value[0]), float(c.warn[0]),
                                           float(c.error[0]), self.summary['speed_rpm']))
        return arr


def fed_state(cycle: Cycle, **kwargs) -> W.LiveState:
    e = cycle.cfg.engine
    state = W.LiveState(deserialize, speed_range_rpm=(e.speed_min_rpm, e.speed_max_rpm), **kwargs)
    for name, msg in list(cycle.messages.items()) + [(T.ALARM.name, cycle.alarm()),
                                                      (T.DIAGNOSTICS.name, cycle.diagnostics())]:
        state.on_raw(name, serialize_message(msg), 1_000_000_000)
    return state


# ----------------------------------------------------------------------------- 1. the state

@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
def test_state_hands_the_page_exactly_the_published_numbers(variant):
    cycle = Cycle(variant, 2000.0)
    state = fed_state(cycle)
    assert state.tick() is True
    frame = state.frame(W.Cursor())
    assert frame['type'] == 'hello' and not frame['status']['errors'], frame['status']
    json.dumps(frame, allow_nan=False)                                    # valid JSON: no NaN anywhere
    topics = frame['topics']
    # every web topic this solver cycle publishes (no encoder here: the measured ones are in test_measured_web)
    assert set(topics) == {t.name for t in W.WEB_TOPICS if t not in T.NEED_ENCODER}
    assert topics[T.SUMMARY.name]['msg']['values'] == cycle.summary       # exact, every name
    assert topics[T.SUMMARY.name]['msg']['stamp_s'] == 12.5
    amp = topics[T.AMPLITUDE.name]['msg']
    assert amp['axes'][0]['names'] == [f'{k:g}' for k in ORDERS]
    assert amp['axes'][1]['names'] == list(cycle.cfg.station_names)
    assert amp['data'] == cycle.r.amplitude_deg[0].ravel().tolist()
    damper = topics[T.DAMPER.name]['msg']
    expected = np.asarray(cycle.messages[T.DAMPER.name].data)
    assert damper['data'] == [None if math.isnan(v) else v for v in expected]
    assert frame['status']['measurement_station'] == cycle.cfg.measurement_station
    # the history row and the speed map bin of this cycle
    h = frame['history']['columns']
    assert h['t_s'] == [12.5] and h['speed_rpm'] == [cycle.summary['speed_rpm']]
    assert h['front_end_torque_Nm'] == [cycle.r.sections['front_end'].peak_Nm[0]]
    for element in (d.name for d in cycle.cfg.dampers):
        assert h[f'power_W[{element}]'] == [cycle.r.damper_power_W[element][0]]
        assert h[f'permissible_W[{element}]'] == [cycle.r.permissible_power_W[element][0]]
    sm = frame['speedmap']
    assert sm['orders'] == list(ORDERS)
    assert sm['bins'] == [state.speedmap.bin_of(2000.0)]
    assert sm['amplitude_deg'][0] == cycle.r.amplitude_deg[0, :, cycle.meas].tolist()
    assert frame['meta']['speed_grid_rpm'][sm['bins'][0]] == 2000.0
    # the snapshot (GET /api/state) names the page's data-tva quantities
    snap = state.snapshot()
    assert snap['pulley_max_amplitude_deg'] == cycle.messages[T.SCALAR_PULLEY.name].data
    assert snap['front_end_torque_Nm'] == cycle.messages[T.SCALAR_FRONT.name].data
    assert snap['alarm_level'] == 1 and snap['alarm_message'] == 'approaching'


def test_barred_ranges_read_back_from_the_monitor_text():
    cycle = Cycle('rubber', 1800.0, load=1.0)
    ranges = cycle.barred()
    assert ranges, 'the rubber damper at full load has a barred range'
    status = W.decode_status(cycle.alarm())
    got = status['barred_ranges']
    assert [(g['low_rpm'], g['high_rpm']) for g in got] == [(round(r.low_rpm), round(r.high_rpm)) for r in ranges]
    for g, r in zip(got, ranges):
        assert r.check in g['description'] and g['description'].endswith(f'(limit {r.limit:.4g} {r.unit})')
    assert W.barred_ranges({'barred_range[0]': 'not a range', 'speed_rpm': '1800'}) == []


def test_speedmap_interpolates_skipped_bins_and_breaks_at_a_pause():
    sm = W.SpeedMap(1000.0, 1100.0, 5.0, max_fill_rpm=30.0)
    assert sm.speeds_rpm.tolist() == [1000.0 + 5 * i for i in range(21)]
    sm.update(1000.0, [3.0, 6.0], np.array([1.0, 2.0]))
    sm.update(1020.0, [3.0, 6.0], np.array([3.0, 6.0]))          # 4 bins on: 3 in between filled
    a = sm.amplitude_deg
    np.testing.assert_allclose(a[1:4], [[1.5, 3.0], [2.0, 4.0], [2.5, 5.0]])
    seq = sm.seq
    sm.update(1060.0, [3.0, 6.0], np.array([0.0, 0.0]))          # 40 r/min > max_fill: no fill
    assert np.isnan(a[5:12]).all() and a[12].tolist() == [0.0, 0.0]
    sm.break_line()
    sm.update(1050.0, [3.0, 6.0], np.array([9.0, 9.0]))          # after a pause: no line back to 1060
    assert np.isnan(a[11]).all()
    assert sm.since(seq)['bins'] == [10, 12]                      # only what changed after seq
    sm.update(990.0, [3.0, 6.0], np.array([1.0, 1.0]))           # below the grid: ignored
    assert sm.bin_of(990.0) is None and sm.bin_of(1100.0) == 20
    with pytest.raises(W.WebStateError, match='not a range'):
        W.SpeedMap(2000.0, 1000.0)


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def summary_bytes(speed: float, stamp_s: float) -> bytes:
    from sensor_msgs.msg import JointState
    m = JointState(name=['speed_rpm', 'rear_end_torque_Nm'], position=[speed, speed / 2])
    m.header.stamp = Time(sec=int(stamp_s), nanosec=int(round((stamp_s % 1) * 1e9)))
    return serialize_message(m)


def test_history_across_a_stop_and_a_restart_from_zero():
    clock = FakeClock()
    state = W.LiveState(deserialize, speed_range_rpm=(1000.0, 2550.0), clock=clock, stale_after_s=2.0)
    assert state.stale() and state.tick() is False                # nothing yet
    for i, stamp in enumerate((10.0, 10.1, 10.2)):
        state.on_raw(T.SUMMARY.name, summary_bytes(1500.0 + i, stamp))
        clock.t += 0.1
        assert state.tick()
    assert not state.stale()
    clock.t += 5.0                                                # the graph stops
    assert state.stale()
    state.tick()
    state.on_raw(T.SUMMARY.name, summary_bytes(1200.0, 0.0))      # restarted: engine time from 0
    assert state.tick() and not state.stale()
    h = state.history.since(0)['columns']
    assert h['t_s'][:3] == [10.0, 10.1, 10.2]
    assert h['speed_rpm'] == [1500.0, 1501.0, 1502.0, None, 1200.0]   # a gap row, then the new run
    assert h['t_s'][3] == h['t_s'][4] >= 10.2                          # the axis goes on, monotonic
    assert state.snapshot()['engine_time_s'] == 0.0


def test_each_browser_gets_what_changed_since_its_last_frame():
    cycle = Cycle('rubber', 1900.0)
    state = fed_state(cycle)
    state.tick()
    a, b = W.Cursor(), W.Cursor()
    first = state.frame(a)
    assert first['type'] == 'hello' and len(first['topics']) == len([t for t in W.WEB_TOPICS
                                                                     if t not in T.NEED_ENCODER])
    again = state.frame(a)
    assert again['type'] == 'frame' and again['topics'] == {} and 'history' not in again
    for stamp in (13.0, 13.1, 13.2):                              # three more cycles
        state.on_raw(T.SUMMARY.name, summary_bytes(1900.0, stamp))
        state.tick()
    fa = state.frame(a)
    assert set(fa['topics']) == {T.SUMMARY.name}
    assert fa['history']['from_row'] == 1 and fa['history']['columns']['t_s'] == [13.0, 13.1, 13.2]
    fb = state.frame(b)                                           # a new browser: everything
    assert fb['type'] == 'hello' and fb['history']['from_row'] == 0 and len(fb['history']['columns']['t_s']) == 4


def test_history_keeps_its_newest_rows():
    h = W.History(capacity=10)
    for i in range(25):
        h.append(float(i), {'x': float(i)} if i != 3 else {'y': 1.0})
    kept = h.since(0)
    assert kept['to_row'] == 25 and kept['from_row'] == h.first_row > 0
    assert kept['columns']['t_s'] == [float(i) for i in range(h.first_row, 25)]
    assert len(kept['columns']['y']) == len(kept['columns']['t_s'])


def test_diagnostics_of_several_publishers_are_merged_by_name():
    state = W.LiveState(deserialize, speed_range_rpm=(1000.0, 2550.0))
    solver = DiagnosticArray(status=[DiagnosticStatus(name='tva_solver: input', level=DiagnosticStatus.OK, message='solving')])
    monitor = DiagnosticArray(status=[DiagnosticStatus(name='tva_monitor: inputs', level=DiagnosticStatus.STALE,
                                                       message='no results')])
    state.on_raw(T.DIAGNOSTICS.name, serialize_message(solver))
    state.tick()
    state.on_raw(T.DIAGNOSTICS.name, serialize_message(monitor))
    state.tick()
    statuses = state.decoded[T.DIAGNOSTICS.name]['msg']['status']
    assert [(s['name'], s['level'], s['message']) for s in statuses] == [
        ('tva_monitor: inputs', 3, 'no results'), ('tva_solver: input', 0, 'solving')]


def test_a_malformed_message_is_reported_not_fatal():
    state = W.LiveState(deserialize, speed_range_rpm=(1000.0, 2550.0))
    bad = Float64MultiArray(data=[1.0, 2.0, 3.0])
    bad.layout.dim = [MultiArrayDimension(label='order:0.5,1', size=2, stride=4),
                      MultiArrayDimension(label='station:a,b', size=2, stride=2)]
    state.on_raw(T.AMPLITUDE.name, serialize_message(bad))
    state.tick()
    assert 'layout says 2 x 2' in state.status()['errors'][T.AMPLITUDE.name]
    assert T.AMPLITUDE.name not in state.decoded
    with pytest.raises(W.WebStateError, match='no decoder'):
        W.LiveState(deserialize, speed_range_rpm=(1000.0, 2000.0), topics=[T.CLOCK])


def test_addresses_and_parameter_files(tmp_path):
    assert parse_address('9000') == ('127.0.0.1', 9000)
    assert parse_address('0.0.0.0:8081') == ('0.0.0.0', 8081)
    assert parse_address('[::1]:8082') == ('::1', 8082)
    for bad, why in (('localhost:http', 'not a number'), ('70000', 'outside 0..65535')):
        with pytest.raises(ValueError, match=why):
            parse_address(bad)
    p = write_params(tmp_path / 'p.yaml', {'config': 'viscous'}, tva_source={'speed_rpm': 1800.0})
    assert config_of_params(p) == 'viscous'
    assert config_of_params(write_params(tmp_path / 'q.yaml', {}, tva_solver={'config': 'none'})) == 'none'


def test_dashboard_option_with_a_port_in_use_is_a_clear_error():
    import socket
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        with pytest.raises(SystemExit, match='Address already in use'):
            with dashboard_while(f'127.0.0.1:{s.getsockname()[1]}', report=None):
                pass


# ----------------------------------------------------------------------------- 2. the server

@pytest.fixture
def served():
    cycle = Cycle('rubber', 2000.0)
    state = fed_state(cycle)
    server, thread = start_server(state, '127.0.0.1', 0)
    try:
        yield server, cycle
    finally:
        stop_server(server, thread)


def http_get(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.headers.get('Content-Type', ''), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get('Content-Type', ''), exc.read()


def test_http_routes(served):
    server, cycle = served
    status, ctype, body = http_get(server.url)
    assert status == 200 and ctype.startswith('text/html')
    html = body.decode()
    for name in REQUIRED:
        assert f'data-tva="{name}"' in html, name
    for path, kind in (('static/dashboard.js', 'text/javascript'), ('static/dashboard.css', 'text/css'),
                       ('static/vendor/uPlot.iife.min.js', 'text/javascript'), ('static/vendor/uPlot.LICENSE', 'text/plain')):
        status, ctype, body = http_get(server.url + path)
        assert status == 200 and ctype.startswith(kind) and body == (static_dir() / path[len('static/'):]).read_bytes()
    status, ctype, body = http_get(server.url + 'api/state')
    assert status == 200 and ctype == 'application/json'
    assert json.loads(body)['rear_end_torque_Nm'] == cycle.summary['rear_end_torque_Nm']
    for missing in ('nope', 'static/../web_state.py', 'static/%2e%2e/dashboard.py', 'static/vendor'):
        assert http_get(server.url + missing)[0] == 404, missing


def test_the_page_loads_nothing_from_elsewhere():
    html = (static_dir() / 'index.html').read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs and all(r.startswith('/static/') or r.startswith('data:') for r in refs), refs
    script = (static_dir() / 'dashboard.js').read_text()
    assert not re.search(r'https?://', script)
    # the vendored chart library, with its licence
    head = (static_dir() / 'vendor' / 'uPlot.iife.min.js').read_text()[:200]
    assert re.search(r'uPlot \(v1\.6\.\d+\)', head)
    assert 'MIT License' in (static_dir() / 'vendor' / 'uPlot.LICENSE').read_text()


def test_the_page_is_package_data():
    """Every file of the page is matched by setup.py's package_data (a pip install ships it)."""
    import ast
    import fnmatch
    tree = ast.parse((REPO / 'setup.py').read_text())
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, 'id', None) == 'setup')
    globs = ast.literal_eval(next(k.value for k in call.keywords if k.arg == 'package_data').values[0])
    files = [p.relative_to(REPO / 'tva_ros').as_posix() for p in static_dir().rglob('*') if p.is_file()]
    assert {'data/web/index.html', 'data/web/dashboard.js', 'data/web/vendor/uPlot.iife.min.js'} <= set(files)
    unshipped = [f for f in files if not any(fnmatch.fnmatchcase(f, g) and f.count('/') == g.count('/') for g in globs)]
    assert not unshipped, unshipped


def test_frames_are_decimated_and_lose_no_history(served):
    from websockets.sync.client import connect
    server, cycle = served
    state = server.state
    frames, rows = [], 0
    stop = threading.Event()

    def feed():                       # 200 cycles/s (into the state, as the subscriber would)
        i = 0
        while not stop.is_set():
            state.on_raw(T.SUMMARY.name, summary_bytes(1500.0 + (i % 500), 20.0 + i * 0.005))
            i += 1
            time.sleep(0.005)
    feeder = threading.Thread(target=feed, daemon=True)
    with connect(server.url.replace('http', 'ws') + 'ws', open_timeout=10) as ws:
        feeder.start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            frame = json.loads(ws.recv(timeout=5))
            frames.append(frame)
            if 'history' in frame:
                assert frame['history']['from_row'] == rows, 'a browser must get every history row once'
                rows = frame['history']['to_row']
        stop.set()
        feeder.join()
    fed = state.cycles_received
    print(f'\n{fed} cycles fed in 2 s, {len(frames)} frames sent, {state.cycles_shown} cycles shown')
    assert frames[0]['type'] == 'hello'
    assert len(frames) < fed / 3, 'frames must be decimated to the browser rate, not one per cycle'
    assert len(frames) >= 10 and rows >= 10


# ----------------------------------------------------------------------------- publishers

class Publisher(SpinningNode):
    """Publishes messages on the tva topics (own rclpy Context: a process of the graph)."""

    def __init__(self, name: str = 'test_web_pub'):
        super().__init__(name)
        self.pubs = {t.name: self.node.create_publisher(T.message_class(t.type), t.name, T.qos_profile(t.qos))
                     for t in T.ALL if t not in (T.PRESSURE, T.CLOCK)}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def publish(self, messages: dict) -> None:
        for name, msg in messages.items():
            self.pubs[name].publish(msg)

    def repeat(self, messages: dict, period_s: float = 0.1) -> None:
        """Publish ``messages`` every ``period_s`` in a thread (latched ones once)."""
        self.publish(messages)
        per_cycle = {k: v for k, v in messages.items() if k not in (T.MODES.name, T.CRITICAL.name, T.ALARM.name)}

        def run():
            while not self._stop.wait(period_s):
                self.publish(per_cycle)
        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        super().close()


def all_messages(cycle: Cycle, alarm: DiagnosticStatus) -> dict:
    msgs = dict(cycle.messages)
    msgs[T.ALARM.name] = alarm
    msgs[T.DIAGNOSTICS.name] = cycle.diagnostics()
    return msgs


# ----------------------------------------------------------------------------- 3. tva dashboard

def test_tva_dashboard_process_finds_the_graph():
    """``tva dashboard`` as its own process discovers the publishers over DDS and shows their numbers."""
    cycle = Cycle('rubber', 2100.0)
    pub = Publisher()
    proc, url = B.start_dashboard_process(0, ['--config', 'rubber'])
    try:
        assert url.startswith('http://127.0.0.1:'), url          # localhost unless asked
        pub.repeat(all_messages(cycle, cycle.alarm()))
        deadline = time.monotonic() + TIMEOUT_S
        snap = {}
        while time.monotonic() < deadline:
            snap = json.loads(http_get(url + 'api/state')[2])
            if snap.get('speed_rpm') == 2100.0 and 'alarm_level' in snap:
                break
            time.sleep(0.2)
        assert snap.get('speed_rpm') == 2100.0, snap
        for key in ('front_end_torque_Nm', 'rear_end_torque_Nm', 'damper_power_W', 'pulley_max_amplitude_deg'):
            assert snap[key] == cycle.summary[key], key
        assert snap['alarm_level'] == 1 and snap['barred_ranges']
    finally:
        pub.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert 'web dashboard stopped' in out


def test_bridge_and_page_share_the_subscriptions():
    """``tva dashboard`` with the Foxglove bridge: the page is fed by the bridge's own subscriptions."""
    from tva_ros.apps.dashboard import run_dashboard
    cycle = Cycle('viscous', 1700.0)
    ready, stop, holder = threading.Event(), threading.Event(), {}
    thread = threading.Thread(target=run_dashboard, kwargs=dict(
        port=0, http_port=0, config='viscous', stop_event=stop,
        on_ready=lambda d: (holder.update(d=d), ready.set())), daemon=True)
    thread.start()
    pub = Publisher()
    try:
        assert ready.wait(TIMEOUT_S), 'run_dashboard did not start'
        d = holder['d']
        assert d.bridge is not None and d.web is not None
        assert d.web.subscriptions == 0, 'the page subscribes to nothing of its own beside the bridge'
        pub.repeat(all_messages(cycle, cycle.alarm(DiagnosticStatus.OK, 'all checks within limits')))
        deadline = time.monotonic() + TIMEOUT_S
        snap = {}
        while time.monotonic() < deadline and (snap.get('speed_rpm') != 1700.0 or 'alarm_level' not in snap):
            time.sleep(0.2)                 # the summary and the alarm come on their own topics
            snap = json.loads(http_get(d.web.url + 'api/state')[2])
        assert snap.get('speed_rpm') == 1700.0, snap
        assert snap['damper_power_W'] == cycle.summary['damper_power_W'] and snap.get('alarm_level') == 0, snap
        assert d.bridge.received[T.SUMMARY.name] >= 1
    finally:
        pub.close()
        stop.set()
        thread.join(TIMEOUT_S)
    assert not thread.is_alive()


# ----------------------------------------------------------------------------- 4. the browser

def need_browser() -> None:
    missing = B.browser_missing()
    if missing:
        text = f'BROWSER TESTS SKIPPED: {missing}. Install with: bash scripts/install_test_deps.sh'
        sys.__stderr__.write('\n' + '!' * 90 + f'\n!!! {text}\n' + '!' * 90 + '\n')
        warnings.warn(text)
        pytest.skip(text)


@pytest.fixture(scope='module')
def pw():
    need_browser()
    from playwright.sync_api import sync_playwright
    manager = sync_playwright()
    playwright = manager.start()
    try:
        yield playwright
    finally:
        playwright.stop()


@pytest.fixture
def web():
    running = start_web_dashboard('127.0.0.1', 0, config='rubber')
    try:
        yield running
    finally:
        running.close()


def open_page(context, url: str):
    page = context.new_page()
    page.requests = []
    page.errors = []
    page.on('request', lambda r: page.requests.append(r.url))
    page.on('pageerror', lambda e: page.errors.append(str(e)))
    page.goto(url)
    return page


def wait_value(page, name: str, predicate_js: str, timeout_s: float = TIMEOUT_S) -> None:
    """Wait until ``[data-tva=name]`` satisfies ``predicate_js`` (a JS expression of ``v``, its data-value,
    and ``t``, its text)."""
    page.wait_for_function(
        f"() => {{ const e = document.querySelector('[data-tva=\"{name}\"]'); if (!e) return false;"
        f" const v = e.dataset.value, t = e.textContent.trim(); return {predicate_js}; }}", timeout=timeout_s * 1000)


def test_page_shows_the_published_numbers(pw, web):
    cycle = Cycle('rubber', 2000.0)
    alarm = cycle.alarm(DiagnosticStatus.WARN, 'approaching barred speed range (test)')
    pub = Publisher()
    try:
        pub.repeat(all_messages(cycle, alarm))
        with B.browser(pw) as context:
            page = open_page(context, web.url)
            wait_value(page, 'speed_rpm', 'Number(v) === 2000')
            wait_value(page, 'alarm_level', "t === 'WARN'")
            page.wait_for_function("() => document.querySelectorAll('[data-tva=diagnostic]').length > 0"
                                   " && document.querySelectorAll('[data-tva=critical_speed]').length > 0"
                                   " && document.querySelectorAll('.uplot').length === 4", timeout=TIMEOUT_S * 1000)
            values = B.page_values(page)
            rows = page.evaluate("() => [...document.querySelectorAll('[data-tva=diagnostic]')].map(r => [r.dataset.name, Number(r.dataset.level)])")
            barred = page.evaluate("() => [...document.querySelectorAll('[data-tva=barred_range]')].map(r => [Number(r.dataset.lowRpm), Number(r.dataset.highRpm)])")
            critical = page.evaluate("() => [...document.querySelectorAll('[data-tva=critical_speed]')].map(r => r.dataset.label)")
            panels = page.evaluate("() => tvaPanels.map(p => p.topics)")
            has_uplot = page.evaluate("() => typeof uPlot === 'function'")
            if (REPO / 'out').is_dir():
                page.screenshot(path=str(REPO / 'out' / 'test_web_dashboard_page.png'), full_page=True)
    finally:
        pub.close()
    print(f'\npage values: { {k: values[k]["text"] for k in REQUIRED} }')
    for name in REQUIRED:
        assert name in values, name
    exact = {'speed_rpm': cycle.summary['speed_rpm'], 'front_end_torque_Nm': cycle.messages[T.SCALAR_FRONT.name].data,
             'rear_end_torque_Nm': cycle.messages[T.SCALAR_REAR.name].data,
             'damper_power_W': cycle.messages[T.SCALAR_DAMPER.name].data,
             'pulley_amplitude_deg': cycle.messages[T.SCALAR_PULLEY.name].data,
             'pulley_max_order': cycle.summary['pulley_max_order'], 'engine_time_s': 12.5}
    for name, expected in exact.items():
        assert float(values[name]['value']) == expected, (name, values[name], expected)     # the exact number
    assert values['speed_rpm']['text'] == '2000' and values['front_end_torque_Nm']['text'] == f'{exact["front_end_torque_Nm"]:.0f}'
    assert values['alarm_level']['text'] == 'WARN' and values['alarm_level']['value'] == '1'
    assert values['alarm_message']['text'] == alarm.message
    assert values['connection']['text'] == 'LIVE'
    ranges = cycle.barred()
    assert barred == [[round(r.low_rpm), round(r.high_rpm)] for r in ranges]
    assert sorted(rows) == sorted([st.name, int.from_bytes(st.level, 'little')] for st in cycle.diagnostics().status)
    e = cycle.cfg.engine
    assert sorted(critical) == sorted(c.label for c in cycle.solver.critical_speeds
                                      if c.order in W.MAIN_ORDERS and e.speed_min_rpm <= c.speed_rpm <= e.speed_max_rpm)
    # offline: everything came from the dashboard itself, uPlot included
    assert has_uplot and page.errors == []
    assert page.requests and all(u.startswith(web.url) for u in page.requests), page.requests
    # the panel registry listens to topics the server subscribes to (or its derived streams)
    listened = {t for p in panels for t in p}
    assert listened - {'history', 'speedmap', 'status'} <= {t.name for t in W.WEB_TOPICS}
    assert {T.SUMMARY.name, T.ALARM.name, T.DIAGNOSTICS.name, 'history', 'speedmap'} <= listened


def test_two_browsers_see_stale_then_the_restarted_graph(pw, web):
    first = Cycle('rubber', 1500.0)
    second = Cycle('rubber', 1600.0, stamp_s=0.5)
    pub = Publisher('test_web_pub_a')
    try:
        pub.repeat(all_messages(first, first.alarm(DiagnosticStatus.OK, 'all checks within limits')))
        with B.browser(pw) as ctx_a, B.browser(pw) as ctx_b:    # two browser processes
            pages = [open_page(ctx_a, web.url), open_page(ctx_b, web.url)]
            for page in pages:
                wait_value(page, 'speed_rpm', 'Number(v) === 1500')
                wait_value(page, 'connection', "t === 'LIVE'")
            assert web.dashboard.server.clients == 2
            pub.close()                                           # the graph stops
            t_stop = time.monotonic()
            for page in pages:
                wait_value(page, 'alarm_level', "t === 'STALE'", timeout_s=W.STALE_AFTER_S + 10)
                wait_value(page, 'connection', "t === 'STALE'")
            stale_after = time.monotonic() - t_stop
            texts = [B.page_values(p)['alarm_message']['text'] for p in pages]
            pub = Publisher('test_web_pub_b')                      # a new graph (new DDS participant)
            pub.repeat(all_messages(second, second.alarm(DiagnosticStatus.OK, 'all checks within limits')))
            for page in pages:
                wait_value(page, 'speed_rpm', 'Number(v) === 1600')
                wait_value(page, 'alarm_level', "t === 'OK'")
                wait_value(page, 'connection', "t === 'LIVE'")
            resumed = [B.page_values(p) for p in pages]
    finally:
        pub.close()
    print(f'\nSTALE shown {stale_after:.1f} s after the graph stopped: {texts[0]!r}')
    assert all(t.startswith('no results from the solver for') for t in texts), texts
    for values in resumed:
        assert float(values['rear_end_torque_Nm']['value']) == second.summary['rear_end_torque_Nm']
    h = web.dashboard.state.history.since(0)['columns']
    assert None in h['speed_rpm'] and h['speed_rpm'][-1] == 1600.0       # a gap between the two runs


RUNUP = dict(profile='ramp', ramp_from_rpm=1800.0, ramp_to_rpm=2200.0, ramp_rate_rpm_per_s=40.0, time_scale=2.0,
             load=0.55, pressure_model='synthetic', cylinder_variation_pct=0.0, cycle_variation_pct=0.0, noise_bar=0.0,
             misfire_cylinder=0)
ALARM_LOG_JS = """() => {
  window.alarmLog = [];
  const q = (n) => document.querySelector(`[data-tva="${n}"]`);
  new MutationObserver(() => alarmLog.push({t: Date.now(), level: q('alarm_level').textContent,
      message: q('alarm_message').textContent, speed: Number(q('speed_rpm').dataset.value),
      barred: [...document.querySelectorAll('[data-tva=barred_range]')].map(r => [Number(r.dataset.lowRpm), Number(r.dataset.highRpm)])}))
    .observe(q('alarm_level'), {childList: true, characterData: true, subtree: true});
}"""


def test_runup_banner_warns_before_the_barred_range(pw, web, tmp_path):
    """The real nodes in a fast run-up (as test_live): the page's banner is WARN, with the barred
    range drawn on the speed axis, while the speed it shows is still below that range."""
    params = write_params(tmp_path / 'params.yaml', {'config': 'rubber'}, tva_source=RUNUP,
                          tva_solver={'use_sim_time': True}, tva_monitor={'use_sim_time': True})
    specs = node_specs(params, observer=False)
    graph = NodeGraph()
    shot = tmp_path / 'runup.png'
    try:
        with B.browser(pw) as context:
            page = open_page(context, web.url)
            page.evaluate(ALARM_LOG_JS)
            graph.start([s for s in specs if s.name != 'source'])
            page.wait_for_function("() => document.querySelectorAll('[data-tva=critical_speed]').length > 0"
                                   " && tvaState.topics['/tva/alarm']", timeout=60_000)
            graph.start(by_name(specs, 'source'))
            page.wait_for_function("() => alarmLog.some(e => e.level === 'ERROR')", timeout=60_000)
            page.screenshot(path=str(shot), full_page=True)
            log = page.evaluate('() => alarmLog')
    finally:
        graph.stop()
    changes = [e for i, e in enumerate(log) if i == 0 or (e['level'], e['message']) != (log[i - 1]['level'], log[i - 1]['message'])]
    print('\nbanner changes during the 1800 -> 2200 r/min run-up (speed as shown on the page):')
    for e in changes:
        print(f"  {e['speed']:7.1f} r/min  {e['level']:5s} {e['message']}")
    warn = next((e for e in log if e['level'] == 'WARN' and e['message'].startswith('approaching barred speed range')),
                None)
    assert warn is not None, changes
    m = re.match(r'approaching barred speed range (\d+)-(\d+) r/min', warn['message'])
    low, high = float(m.group(1)), float(m.group(2))
    assert warn['speed'] < low, f"WARN shown at {warn['speed']:.0f} r/min, not before the range {low:g}-{high:g}"
    assert any(lo <= low and high <= hi + 10 for lo, hi in warn['barred']), warn['barred']   # drawn on the axis
    error = next(e for e in log if e['level'] == 'ERROR')
    assert error['t'] > warn['t'] and error['speed'] >= low - 20.0, error
    assert shot.stat().st_size > 10_000
    out = REPO / 'out'
    if out.is_dir():
        (out / 'test_web_dashboard_runup.png').write_bytes(shot.read_bytes())
    print(f"WARN at {warn['speed']:.0f} r/min, {low - warn['speed']:.0f} r/min before {low:g}-{high:g}; "
          f"ERROR at {error['speed']:.0f} r/min; screenshot {shot}")


def test_update_rate_and_latency_at_10x_nominal(pw):
    """Measured as ``python -m tva_ros.bench.dashboard`` does (numbers printed, no timing bound)."""
    r = B.run_rate(seconds=4.0, factor=10.0, playwright=pw)
    print(f"\npage at 10x nominal ({r['cycles_per_s']:.1f} cycles/s): {r['updates_per_s']:.1f} updates/s, "
          f"latency median {r['latency_p50_ms']:.0f} ms, p95 {r['latency_p95_ms']:.0f} ms, max {r['latency_max_ms']:.0f} ms; "
          f"tva dashboard {r['dashboard_cpu_pct']:.1f} % CPU, solver {r['solver_cpu_pct']:.1f} %")
    assert r['renders'] > 0 and math.isfinite(r['latency_p50_ms']) and r['latency_p50_ms'] > 0
    assert r['updates_per_s'] < r['cycles_per_s'], 'the page is decimated, not one render per cycle'
