"""The Foxglove bridge (tva_ros.apps.dashboard) over real DDS and a real WebSocket, and the layout file.

A publisher node in this process (own rclpy Context) publishes on the tva topics; the bridge
runs in a thread; a minimal stdlib WebSocket client (foxglove.sdk.v1 = foxglove.websocket.v1 ops) checks
the advertised channels and that a subscribed message's payload is the published CDR. Both
subprotocol names are accepted (the SDK server sits behind tva_ros.apps.foxglove_shim); the npm
reference client @foxglove/ws-protocol (installed into .cache/npm by scripts/install_test_deps.sh)
connects with foxglove.websocket.v1 and receives the published bytes.
"""
from __future__ import annotations

import base64
import json
import os
import random
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 100)))

rclpy = pytest.importorskip('rclpy')
pytest.importorskip('foxglove')

from rclpy.node import Node  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from tva_ros.apps import dashboard  # noqa: E402

from tva_ros.ros import topics  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 20.0
SEPARATOR = '=' * 80
# foxglove-sdk 0.30 accepts only foxglove.sdk.v1[.1] (same ops and binary frames as the older
# foxglove.websocket.v1, which it answers with 400); the shim in front accepts both. Offer them
# all, like the Foxglove app.
PROTOCOLS = ('foxglove.sdk.v1', 'foxglove.websocket.v1')
NPM_MODULES = REPO / '.cache' / 'npm' / 'node_modules'
NPM_CLIENT = REPO / 'test' / 'js' / 'foxglove_client.js'


# -- a minimal RFC 6455 client (text/binary frames, client masking, ping/pong) ---------------------

class WsClient:
    def __init__(self, host: str, port: int, protocol: str = ', '.join(PROTOCOLS), timeout: float = 10.0):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f'GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n'
                           f'Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n'
                           f'Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocol}\r\n\r\n').encode())
        head = b''
        while b'\r\n\r\n' not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError('closed during handshake')
            head += chunk
        head, self._buf = head.split(b'\r\n\r\n', 1)
        lines = head.decode().split('\r\n')
        assert ' 101 ' in lines[0], lines[0]
        headers = {k.strip().lower(): v.strip() for k, v in (ln.split(':', 1) for ln in lines[1:])}
        self.protocol = headers.get('sec-websocket-protocol')

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError('connection closed')
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def send(self, payload: bytes | str, opcode: int | None = None) -> None:
        if isinstance(payload, str):
            payload, opcode = payload.encode(), opcode or 0x1
        opcode = opcode or 0x2
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack('!H', n)
        else:
            head += bytes([0x80 | 127]) + struct.pack('!Q', n)
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def recv(self) -> str | bytes:
        """The next text (str) or binary (bytes) message; answers pings."""
        parts, first_op = [], None
        while True:
            b0, b1 = self._read(2)
            op, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack('!H', self._read(2))[0]
            elif n == 127:
                n = struct.unpack('!Q', self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask:
                data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
            if op == 0x9:
                self.send(data, 0xA)
                continue
            if op == 0xA:
                continue
            if op == 0x8:
                raise ConnectionError('server closed the connection')
            if op != 0x0:
                first_op = op
            parts.append(data)
            if b0 & 0x80:
                data = b''.join(parts)
                return data.decode() if first_op == 0x1 else data

    def recv_until(self, predicate, timeout: float = TIMEOUT_S):
        """Messages until predicate(msg) is true; returns that message (JSON decoded if text)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.05, deadline - time.monotonic()))
            try:
                msg = self.recv()
            except socket.timeout:
                break
            msg = json.loads(msg) if isinstance(msg, str) else msg
            if predicate(msg):
                return msg
        raise TimeoutError('expected message not received')

    def close(self) -> None:
        try:
            self.send(struct.pack('!H', 1000), 0x8)
        except OSError:
            pass
        self.sock.close()


def message_data(frame: bytes) -> tuple[int, int, bytes]:
    """(subscription id, log time ns, payload) of a foxglove.websocket.v1 MessageData frame."""
    assert frame[0] == 0x01, f'opcode {frame[0]}'
    sub_id, log_time = struct.unpack_from('<IQ', frame, 1)
    return sub_id, log_time, frame[13:]


# -- fixtures ----------------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def bridge():
    ready, stop, holder = threading.Event(), threading.Event(), {}

    def on_ready(b):
        holder['bridge'] = b
        ready.set()

    # default host: the bridge must bind to localhost only
    thread = threading.Thread(target=dashboard.run_bridge, kwargs=dict(port=0, stop_event=stop, on_ready=on_ready),
                              daemon=True)
    thread.start()
    deadline = time.monotonic() + TIMEOUT_S
    while not ready.wait(0.05):
        assert thread.is_alive(), 'run_bridge failed (see the thread exception above)'
        assert time.monotonic() < deadline, 'bridge did not start'
    yield holder['bridge']
    stop.set()
    thread.join(TIMEOUT_S)
    assert not thread.is_alive(), 'bridge did not stop'


@pytest.fixture(scope='module')
def publisher(rclpy_context):
    node = Node('test_dashboard_pub', context=rclpy_context)
    pubs = {t.name: node.create_publisher(topics.message_class(t.type), t.name, topics.qos_profile(t.qos))
            for t in (topics.SCALAR_SPEED, topics.AMPLITUDE, topics.ALARM)}
    yield node, pubs  # publishing needs no spinning
    node.destroy_node()


def wait_matched(bridge, pub, timeout: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while pub.get_subscription_count() < 1:
        assert time.monotonic() < deadline, f'bridge never subscribed to {pub.topic_name}'
        time.sleep(0.05)


def advertised(client: WsClient) -> dict[str, dict]:
    channels: dict[str, dict] = {}
    want = {t.name for t in topics.ALL}

    def collect(msg):
        if isinstance(msg, dict) and msg.get('op') == 'advertise':
            channels.update({c['topic']: c for c in msg['channels']})
        return want <= set(channels)
    client.recv_until(collect)
    return channels


# -- tests -------------------------------------------------------------------------------------------

def test_defaults_bind_localhost():
    import inspect
    assert inspect.signature(dashboard.run_bridge).parameters['host'].default == '127.0.0.1'
    args = dashboard.build_parser().parse_args([])
    assert (args.host, args.port) == ('127.0.0.1', 8765)
    assert dashboard.build_parser().parse_args(['--host', '0.0.0.0', '--port', '9000']).port == 9000


def listening_addresses(port: int) -> set[str]:
    """Local addresses of LISTEN sockets on ``port`` from /proc/net/tcp{,6} (Linux)."""
    out = set()
    for name in ('tcp', 'tcp6'):
        path = Path('/proc/net') / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(':')
            if int(p, 16) == port and state == '0A':
                out.add(addr)
    return out


def test_bridge_listens_on_localhost_only(bridge):
    assert bridge.host == '127.0.0.1' and bridge.port > 0
    addrs = listening_addresses(bridge.port)
    if not Path('/proc/net/tcp').exists():
        pytest.skip('no /proc/net/tcp to inspect')
    assert addrs == {'0100007F'}, addrs  # 127.0.0.1 little-endian hex, and nothing else


def test_advertise_and_relay(bridge, publisher):
    node, pubs = publisher
    client = WsClient('127.0.0.1', bridge.port)
    try:
        assert client.protocol in PROTOCOLS + ('foxglove.sdk.v1.1',)
        channels = advertised(client)
        for t in topics.ALL:
            c = channels[t.name]
            assert c['encoding'] == 'cdr' and c['schemaEncoding'] == 'ros2msg', c
            assert c['schemaName'] == t.type
        speed = channels[topics.SCALAR_SPEED.name]
        assert speed['schema'].strip() == 'float64 data'
        amp_schema = channels[topics.AMPLITUDE.name]['schema']
        assert amp_schema.startswith('std_msgs/MultiArrayLayout layout\nfloat64[] data\n')
        assert f'{SEPARATOR}\nMSG: std_msgs/MultiArrayDimension\n' in amp_schema
        assert 'MSG: diagnostic_msgs/KeyValue' in channels[topics.DIAGNOSTICS.name]['schema']

        client.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': 1, 'channelId': speed['id']},
            {'id': 2, 'channelId': channels[topics.AMPLITUDE.name]['id']}]}))
        wait_matched(bridge, pubs[topics.SCALAR_SPEED.name])
        wait_matched(bridge, pubs[topics.AMPLITUDE.name])
        time.sleep(0.3)  # the subscribe op is processed asynchronously by the server

        got: dict[int, list] = {1: [], 2: []}
        latencies = []
        values = [1200.0 + 10 * i for i in range(5)]
        for v in values:
            amp = Float64MultiArray(data=[v / 1000.0 * k for k in range(24 * 11)])
            t_pub = time.monotonic()
            pubs[topics.SCALAR_SPEED.name].publish(Float64(data=v))
            pubs[topics.AMPLITUDE.name].publish(amp)

            def frame_for_speed(msg):
                if isinstance(msg, bytes):
                    sub_id, log_time, payload = message_data(msg)
                    got[sub_id].append((log_time, payload))
                    return sub_id == 1
                return False
            client.recv_until(frame_for_speed)
            latencies.append(time.monotonic() - t_pub)

        def collect(msg):
            if isinstance(msg, bytes):
                sub_id, log_time, payload = message_data(msg)
                got[sub_id].append((log_time, payload))
            return len(got[2]) >= len(values)
        if len(got[2]) < len(values):  # the array frames may trail the last speed frame
            client.recv_until(collect, timeout=5.0)
        speeds = [deserialize_message(p, Float64).data for _, p in got[1]]
        assert speeds == values
        amps = [deserialize_message(p, Float64MultiArray) for _, p in got[2]]
        assert len(amps) == len(values)
        assert list(amps[-1].data)[:3] == pytest.approx([0.0, values[-1] / 1000.0, 2 * values[-1] / 1000.0])
        # log time = receive time on the node clock (system time), close to now
        log_time = got[1][-1][0]
        assert abs(log_time / 1e9 - time.time()) < 10.0
        assert bridge.received[topics.SCALAR_SPEED.name] >= len(values)
        median = sorted(latencies)[len(latencies) // 2]
        print(f'relay latency publish -> WebSocket frame: median {median * 1e3:.1f} ms, '
              f'max {max(latencies) * 1e3:.1f} ms')
    finally:
        client.close()


@pytest.mark.parametrize('offered, answered', [
    ('foxglove.websocket.v1', 'foxglove.websocket.v1'),          # Lichtblick, @foxglove/ws-protocol
    ('foxglove.sdk.v1', 'foxglove.sdk.v1'),                      # the Foxglove app
    ('foxglove.sdk.v1, foxglove.websocket.v1', 'foxglove.sdk.v1'),
])
def test_both_subprotocols_accepted(bridge, offered, answered):
    client = WsClient('127.0.0.1', bridge.port, protocol=offered)
    try:
        assert client.protocol == answered
        info = client.recv_until(lambda m: isinstance(m, dict) and m.get('op') == 'serverInfo')
        assert info['name'] == dashboard.NODE_NAME
        assert set(advertised(client)) >= {t.name for t in topics.ALL}
    finally:
        client.close()


def handshake_status(port: int, protocol: str | None) -> str:
    """The status line the server answers a WebSocket upgrade offering ``protocol`` with."""
    with socket.create_connection(('127.0.0.1', port), timeout=10) as s:
        key = base64.b64encode(os.urandom(16)).decode()
        extra = f'Sec-WebSocket-Protocol: {protocol}\r\n' if protocol else ''
        s.sendall((f'GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n'
                   f'Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n').encode())
        head = b''
        while b'\r\n' not in head:
            chunk = s.recv(4096)
            if not chunk:
                break
            head += chunk
    return head.split(b'\r\n')[0].decode()


def test_other_subprotocols_still_refused(bridge):
    """The shim renames only foxglove.websocket.v1: anything else gets the SDK's own answer."""
    assert ' 400 ' in handshake_status(bridge.port, 'some.other.v1')
    assert ' 400 ' in handshake_status(bridge.port, None)
    # why the shim is there: the SDK server itself refuses the older name (foxglove-sdk 0.30)
    assert ' 400 ' in handshake_status(bridge.sdk_port, 'foxglove.websocket.v1')
    assert ' 101 ' in handshake_status(bridge.port, 'foxglove.websocket.v1')
    assert bridge.shim.connections['legacy'] >= 1 and bridge.shim.connections['passed'] >= 2


def npm_client_missing() -> str | None:
    import shutil
    if shutil.which('node') is None:
        return 'node is not installed'
    if not (NPM_MODULES / '@foxglove' / 'ws-protocol').is_dir() or not (NPM_MODULES / 'ws').is_dir():
        return f'@foxglove/ws-protocol / ws are not installed in {NPM_MODULES}'
    return None


def test_npm_ws_protocol_client_receives_the_published_bytes(bridge, publisher):
    """The reference client (foxglove.websocket.v1 only) subscribes and gets the CDR as published."""
    missing = npm_client_missing()
    if missing:
        import warnings
        text = f'NPM FOXGLOVE CLIENT TEST SKIPPED: {missing}; run bash scripts/install_test_deps.sh'
        warnings.warn(text)
        pytest.skip(text)
    node, pubs = publisher
    env = dict(os.environ, NODE_PATH=str(NPM_MODULES))
    proc = subprocess.Popen(['node', str(NPM_CLIENT), f'ws://127.0.0.1:{bridge.port}', topics.SCALAR_SPEED.name, '3'],
                            env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[dict] = []
    reader = threading.Thread(target=lambda: [lines.append(json.loads(ln)) for ln in proc.stdout if ln.startswith('{')],
                              daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not any(e['event'] == 'subscribed' for e in lines):
            assert proc.poll() is None and time.monotonic() < deadline, lines
            time.sleep(0.05)
        wait_matched(bridge, pubs[topics.SCALAR_SPEED.name])
        time.sleep(0.3)                       # the subscribe op is processed asynchronously by the server
        values = [1234.5 + i for i in range(20)]
        for v in values:                      # until the client has its 3 messages and exits
            if proc.poll() is not None:
                break
            pubs[topics.SCALAR_SPEED.name].publish(Float64(data=v))
            time.sleep(0.1)
        proc.wait(TIMEOUT_S)
        reader.join(5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    events = [e['event'] for e in lines]
    assert proc.returncode == 0, lines
    upgrade = next(e for e in lines if e['event'] == 'upgrade')
    assert upgrade['status'] == 101 and upgrade['protocol'] == 'foxglove.websocket.v1', upgrade
    info = next(e for e in lines if e['event'] == 'serverInfo')
    assert info['name'] == dashboard.NODE_NAME
    channels = {c['topic']: c for e in lines if e['event'] == 'advertise' for c in e['channels']}
    assert set(channels) >= {t.name for t in topics.ALL}
    assert channels[topics.SCALAR_SPEED.name]['encoding'] == 'cdr'
    assert channels[topics.SCALAR_SPEED.name]['schemaEncoding'] == 'ros2msg'
    got = [deserialize_message(bytes.fromhex(e['hex']), Float64).data for e in lines if e['event'] == 'message']
    assert len(got) == 3 and 'error' not in events, lines
    assert got == values[values.index(got[0]):values.index(got[0]) + 3], got   # consecutive, as published
    print(f'\n@foxglove/ws-protocol client (foxglove.websocket.v1) received {got}')


def test_latched_topic_resent_to_late_subscriber(bridge, publisher):
    node, pubs = publisher
    pub = pubs[topics.ALARM.name]
    wait_matched(bridge, pub)
    pub.publish(DiagnosticStatus(level=DiagnosticStatus.WARN, name='tva_monitor: alarm', message='approaching'))
    deadline = time.monotonic() + TIMEOUT_S
    while bridge.received[topics.ALARM.name] < 1:
        assert time.monotonic() < deadline, 'bridge did not receive the alarm'
        time.sleep(0.02)
    client = WsClient('127.0.0.1', bridge.port)  # connects after the message was relayed
    try:
        channels = advertised(client)
        client.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': 7, 'channelId': channels[topics.ALARM.name]['id']}]}))
        frame = client.recv_until(lambda m: isinstance(m, bytes) and message_data(m)[0] == 7, timeout=5.0)
        status = deserialize_message(message_data(frame)[2], DiagnosticStatus)
        assert status.level == DiagnosticStatus.WARN and status.message == 'approaching'
    finally:
        client.close()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_main_process_clean_shutdown(sig):
    path = [str(REPO)] + ([os.environ['PYTHONPATH']] if os.environ.get('PYTHONPATH') else [])
    env = dict(os.environ, PYTHONUNBUFFERED='1', PYTHONPATH=os.pathsep.join(path))
    proc = subprocess.Popen([sys.executable, '-m', 'tva_ros.apps.dashboard', '--port', '0', '--http-port', '0'], env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + TIMEOUT_S
        port = None
        while port is None and time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            lines.append(line)
            m = re.search(r'server on ws://127\.0\.0\.1:(\d+)', line)
            port = int(m.group(1)) if m else None
        assert port, ''.join(lines)
        client = WsClient('127.0.0.1', port)
        assert client.recv_until(lambda m: isinstance(m, dict) and m.get('op') == 'serverInfo')['name'] == \
            dashboard.NODE_NAME
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=TIMEOUT_S)
        client.close()
        assert proc.returncode == 0, ''.join(lines) + out
        assert 'stopped; relayed' in out, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_port_in_use_is_a_clear_error(capsys):
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        assert dashboard.main(['--port', str(s.getsockname()[1]), '--no-web']) == 2
    assert 'Address already in use' in capsys.readouterr().err


def test_unknown_topic_rejected():
    with pytest.raises(ValueError, match='unknown topic'):
        dashboard.resolve_topics(['/no/such'])
    assert dashboard.resolve_topics(None) == topics.ALL
    assert dashboard.resolve_topics(['/tva/speed_rpm']) == (topics.SCALAR_SPEED,)


# -- the layout file ---------------------------------------------------------------------------------

def layout_panels(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return layout_panels(node['first']) + layout_panels(node['second'])


def referenced_paths(obj) -> list[str]:
    """Every string in the layout config that looks like a message path ('/topic...')."""
    if isinstance(obj, dict):
        return [p for v in obj.values() for p in referenced_paths(v)]
    if isinstance(obj, list):
        return [p for v in obj for p in referenced_paths(v)]
    if isinstance(obj, str) and obj.startswith('/'):
        return [obj]
    return []


def test_layout_file():
    path = dashboard.layout_path()
    assert path.is_file()
    assert (REPO / 'config' / 'foxglove_layout.json').resolve() == path.resolve()
    layout = json.loads(path.read_text())
    assert set(layout) >= {'configById', 'layout', 'globalVariables', 'userNodes', 'playbackConfig'}
    panels = layout_panels(layout['layout'])
    assert sorted(panels) == sorted(layout['configById']), 'every panel in the tree has a config and vice versa'
    kinds = {p.split('!')[0] for p in panels}
    assert kinds >= {'Plot', 'DiagnosticSummary', 'RawMessages', 'Indicator', 'StateTransitions'}
    known = {t.name for t in topics.ALL}
    script_outputs = {m.group(1) for n in layout['userNodes'].values()
                      for m in [re.search(r'output\s*=\s*"([^"]+)"', n['sourceCode'])] if m}
    paths = referenced_paths(layout['configById'])
    assert paths
    for p in paths:
        topic = re.match(r'(/[A-Za-z0-9_/]+?)(?=\.|\{|\[|$)', p).group(1)
        assert topic in known or topic in script_outputs, f'{p}: topic {topic} not in tva_ros.ros.topics.ALL'
        # and a field path valid for the topic's message type (the rosbags typestore's definitions)
        assert dashboard.message_path_problem(p, extra_topics=sorted(script_outputs)) == ''
    # the measured channel's panels (issue 11): every measured topic, beside the model's
    measured = {re.match(r'(/[A-Za-z0-9_/]+?)(?=\.|\{|\[|$)', p).group(1)
                for k in dashboard.MEASURED_PANELS for p in referenced_paths(layout['configById'][k])}
    assert measured == {topics.MEASURED_AMPLITUDE.name, topics.AMPLITUDE.name, topics.ORDER_RESIDUAL.name,
                        topics.CALIBRATION.name, topics.DIAGNOSTICS.name}
    # the shipped file is the layout of the rubber configuration, as `tva dashboard --layout-out` writes it
    from tva_ros.core.config import load_config
    assert layout == dashboard.foxglove_layout(load_config('rubber'))


@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
def test_layout_for_each_configuration_plots_the_right_numbers(variant, tmp_path):
    """The order plot's data[i] of a real /tva/order_amplitude message is the amplitude of that
    order at the measurement station; the torque limits are the configuration's."""
    import numpy as np

    from builtin_interfaces.msg import Time
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.config import load_config
    from tva_ros.ros.messages import ResultMessages, cycle_messages
    from tva_ros.core.pressure import SyntheticPressure
    cfg = load_config(variant)
    out = tmp_path / 'layout.json'
    assert dashboard.main(['--layout-out', str(out), '--config', variant]) == 0
    layout = json.loads(out.read_text())
    solver = Solver(cfg)
    r = solver.solve(2000.0, np.tile(SyntheticPressure(cfg.engine).traces_bar(2000.0), (cfg.engine.cylinders, 1)))
    msgs = dict(cycle_messages(ResultMessages(solver), r, 0.0, Time()))
    data = np.asarray(msgs[topics.AMPLITUDE.name].data)
    station = cfg.index(cfg.measurement_station)
    paths = layout['configById']['Plot!tvaorders']['paths']
    assert len(paths) == len(dashboard.LAYOUT_ORDERS)
    for path, order in zip(paths, dashboard.LAYOUT_ORDERS):
        i = int(re.fullmatch(r'/tva/order_amplitude\.data\[(\d+)\]', path['value']).group(1))
        k = list(r.orders).index(order)
        assert data[i] == pytest.approx(r.amplitude_deg[0, k, station], rel=1e-12), (variant, order)
        assert f'order {order:g} at {cfg.measurement_station}' in path['label']
    script = next(iter(layout['userNodes'].values()))['sourceCode']
    assert f'front_end_limit_Nm: {cfg.limits.front_end_torque_Nm.error:.1f}' in script
    assert f'rear_end_limit_Nm: {cfg.limits.rear_end_torque_Nm.error:.1f}' in script


def test_layout_for_a_broken_configuration_is_a_clear_error(tmp_path, capsys):
    from tva_ros.apps.cli import main as tva_main
    argv = ['dashboard', '--layout-out', str(tmp_path / 'l.json'), '--config', str(tmp_path / 'missing.yaml')]
    assert tva_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith('tva dashboard: ') and 'missing.yaml' in err and not (tmp_path / 'l.json').exists()


@pytest.mark.parametrize('path, words', [
    ('/tva/nope.data[0]', 'topic /tva/nope is not in'),
    ('/tva/calibration.datum[0]', "has no field 'datum'"),
    ('/tva/speed_rpm.data[0]', 'not an array'),
    ('/diagnostics.status[:]{nam=="x"}.level', "DiagnosticStatus has no field 'nam'"),
    ('/tva/alarm.level.value', 'not a message'),
    ('/tva/alarm.values[0]..key', 'cannot read'),
])
def test_layout_path_check_finds_bad_paths(path, words):
    assert words in dashboard.message_path_problem(path)


@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
def test_measured_panels_plot_the_right_numbers(variant):
    """The measured panels' data[i] of real measured-channel messages: the measured and the model
    amplitude of the labelled order at the encoder's station, the residual of that order, the
    estimate of the labelled calibration parameter; the status names those the monitor publishes."""
    import numpy as np

    from builtin_interfaces.msg import Time
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import SyntheticPressure
    from tva_ros.measurement.calibration import fit_cycles
    from tva_ros.measurement.channel import MeasuredChannel, calibration_parameters
    from tva_ros.monitoring.alarms import AlarmState
    from tva_ros.monitoring.measured import MeasuredMonitor, calibration_table
    from tva_ros.ros.messages import MeasuredMessages, ResultMessages, cycle_messages, encoder_decoder, encoder_message
    from tva_ros.sim.measured_run import measured_ramp
    cfg = load_config(variant)
    layout = dashboard.foxglove_layout(cfg)
    run = measured_ramp(cfg, {}, 1990.0, 2010.0, 50.0, seed=2)
    solver = Solver(cfg)
    r = solver.solve(run.speed_rpm, run.pressure_bar)
    enc = [{topics.ENCODER.name: encoder_decoder(encoder_message(e))()} for e in run.edges]
    m, _ = MeasuredChannel(cfg).process_batch(enc, r)
    b = len(enc) - 1
    msgs = dict(MeasuredMessages([cfg.measurement_station]).messages(m.cycle(b)))
    msgs.update(cycle_messages(ResultMessages(solver), r.cycle(b), 0.0, Time()))
    data = {t: np.asarray(msg.data) for t, msg in msgs.items() if hasattr(msg, "data")}
    k_of = {f'{k:g}': i for i, k in enumerate(r.orders)}
    for path in layout['configById']['Plot!tvameasured']['paths'] + layout['configById']['Plot!tvaresidual']['paths']:
        topic, i = re.fullmatch(r'(/[a-z_/]+)\.data\[(\d+)\]', path['value']).groups()
        k = k_of[re.match(r'order ([0-9.]+) ', path['label']).group(1)]
        want = {'measured': m.amplitude_deg[b, 0, k], 'model': m.model_amplitude_deg[b, 0, k],
                'measured - model': m.residual_amplitude_deg[b, 0, k]}[re.search(r'(measured - model|measured|model)',
                                                                                  path['label']).group(1)]
        assert data[topic][int(i)] == pytest.approx(want, rel=1e-12), (variant, path)
    # calibration: data[5 p] is the value of the labelled parameter
    names = calibration_parameters(cfg)
    amp = np.degrees(np.abs(Solver(run.true_config).solve(run.speed_rpm, run.pressure_bar).theta[:, :, 0]))
    cal = fit_cycles(cfg, run.speed_rpm, run.pressure_bar, amp, names) if len(names) == 1 else None
    paths = layout['configById']['Plot!tvacalibration']['paths']
    assert [p['label'].split(' ')[0] for p in paths] == names
    if cal is not None:
        msg = np.asarray(MeasuredMessages(['pulley']).calibration(cal).data)
        for p in paths:
            i = int(re.fullmatch(r'/tva/calibration\.data\[(\d+)\]', p['value']).group(1))
            assert msg[i] == calibration_table(cal)[p['label'].split(' ')[0]]['value']
    # the state panel's filters name the statuses the monitor publishes
    mon = MeasuredMonitor(AlarmState())
    mon.residual([cfg.measurement_station], m.model_amplitude_deg[b].T, m.residual_amplitude_deg[b].T)
    mon.calibrated({names[0]: {'value': 1.0, 'std': 0.01}})
    published = {st.name for st in mon.statuses()}
    wanted = {re.search(r'name=="([^"]+)"', p['value']).group(1)
              for p in layout['configById']['StateTransitions!tvahealth']['paths']}
    assert wanted == published
