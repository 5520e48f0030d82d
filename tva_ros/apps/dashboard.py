"""``tva dashboard``: the live web page and a Foxglove WebSocket bridge for the tva topics.

One rclpy node finds the running graph over DDS (discovery on this machine unless
``--network``, as ``tva launch``) and subscribes *raw* to the topics of
:mod:`tva_ros.ros.topics`, with each topic's QoS kind. Every message feeds

- the **web dashboard** at ``http://127.0.0.1:8080/`` (:mod:`tva_ros.apps.web_dashboard`: speed,
  alarm, diagnostics, orders, loads; served by the package, no internet needed), and
- the **Foxglove bridge** on ``ws://127.0.0.1:8765``: the CDR bytes relayed untouched through a
  ``foxglove-sdk`` server, one channel per topic, message encoding ``cdr``, schema encoding
  ``ros2msg`` with the concatenated ``.msg`` definitions that rosbag2 writes into MCAP files
  (dependencies after a line of 80 ``=`` and ``MSG: pkg/Type``), log time = receive time on the
  node clock. Latched topics (transient local) are also latched for Foxglove: a client that
  subscribes later gets the last message at once. Its public port is a small proxy
  (:mod:`tva_ros.apps.foxglove_shim`) so that clients of both subprotocol names connect:
  ``foxglove.sdk.v1`` (the Foxglove app) and ``foxglove.websocket.v1`` (Lichtblick, the npm
  ``@foxglove/ws-protocol`` client), which the SDK alone refuses with HTTP 400.

Both servers bind to **localhost** (127.0.0.1) by default: nothing is exposed on the network.
Pass ``--host`` / ``--http-host 0.0.0.0`` (or an interface address) only when a remote machine
must connect; neither has authentication.

In Foxglove or Lichtblick: *Open connection* > *Foxglove WebSocket* > ``ws://127.0.0.1:8765``,
then *Layouts* > *Import* ``tva_ros/data/config/foxglove_layout.json`` (see :func:`layout_path`;
it is the layout of the rubber configuration: ``tva dashboard --layout-out FILE --config X``
writes the one of another configuration).
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

from tva_ros.apps.web_server import DEFAULT_HTTP_HOST, DEFAULT_HTTP_PORT
from tva_ros.core.errors import ParameterError
from tva_ros.core.excitation import RESONANT_ORDERS
from tva_ros.core.shipped import shipped_path
from tva_ros.ros import topics as T

NODE_NAME = 'tva_foxglove_bridge'
DEFAULT_HOST = '127.0.0.1'
DEFAULT_PORT = 8765
MESSAGE_ENCODING = 'cdr'
SCHEMA_ENCODING = 'ros2msg'


def layout_path() -> Path:
    """The Foxglove layout shipped with the package (import it in Foxglove: Layouts > Import)."""
    return shipped_path('config', 'foxglove_layout.json')


LAYOUT_ORDERS = RESONANT_ORDERS     # the order plot: the paper's resonating orders


def foxglove_layout(config) -> dict:
    """The shipped layout adapted to an engine configuration (``EngineConfig``).

    What depends on the configuration: the order plot's indices into the flattened
    /tva/order_amplitude array (row-major, order x station: ``order_index * n_stations +
    station``, at the measurement station) and the torque limits drawn as reference lines.
    """
    import copy
    import json
    import re

    from tva_ros.core.excitation import ORDERS
    layout = copy.deepcopy(json.loads(layout_path().read_text(encoding='utf-8')))
    station = config.measurement_station
    n_st, j = len(config.stations), config.index(station)
    what = f'{station}, {Path(config.source).stem}'
    orders = layout['configById']['Plot!tvaorders']
    for path, k in zip(orders['paths'], LAYOUT_ORDERS):
        path['value'] = f'/tva/order_amplitude.data[{list(ORDERS).index(k) * n_st + j}]'
        path['label'] = f'order {k:g} at {station} [deg]'
    orders['yAxisLabel'] = f'deg ({what})'
    orders['foxglovePanelTitle'] = (f'{station.capitalize()} orders {LAYOUT_ORDERS[0]:g}-{LAYOUT_ORDERS[-1]:g} '
                                    f'[deg] ({what}: data[order_index*{n_st}+{j}])')
    front, rear = config.limits.front_end_torque_Nm.error, config.limits.rear_end_torque_Nm.error
    torque = layout['configById']['Plot!tvatorque']
    for path in torque['paths']:
        if path['value'].endswith('front_end_limit_Nm'):
            path['label'] = f'front end limit {front:g} Nm'
        elif path['value'].endswith('rear_end_limit_Nm'):
            path['label'] = f'rear end limit {rear:g} Nm'
    torque['foxglovePanelTitle'] = f'Front / rear end torque [Nm], limits {front:g} / {rear:g} Nm'
    _add_measured_panels(layout, config)
    for script in layout['userNodes'].values():
        code = script['sourceCode']
        code = re.sub(r'front_end_limit_Nm: [0-9.]+', f'front_end_limit_Nm: {front:.1f}', code)
        code = re.sub(r'rear_end_limit_Nm: [0-9.]+', f'rear_end_limit_Nm: {rear:.1f}', code)
        code = re.sub(r'// Torque limits of the tva configuration \(.*\):',
                      f'// Torque limits of the tva configuration ({Path(config.source).name}):', code)
        script['sourceCode'] = code
    return layout


COLOURS = ('#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd', '#8c564b')
LEVEL_STATES = {'type': 'discrete', 'states': [
    {'value': '0', 'label': 'OK', 'color': '#2e9e44'}, {'value': '1', 'label': 'WARN', 'color': '#e5a50a'},
    {'value': '2', 'label': 'ERROR', 'color': '#d0312d'}, {'value': '3', 'label': 'STALE', 'color': '#808080'}]}
MEASURED_PANELS = ('Plot!tvameasured', 'Plot!tvaresidual', 'Plot!tvacalibration', 'StateTransitions!tvahealth')


def _plot(title: str, y_label: str, paths: list[dict], **extra) -> dict:
    return {'paths': paths, 'showXAxisLabels': True, 'showYAxisLabels': True, 'showLegend': True,
            'legendDisplay': 'floating', 'floatingLegendPosition': 'top-left', 'showPlotValuesInLegend': True,
            'isSynced': True, 'xAxisVal': 'timestamp', 'timeWindowMode': 'sliding', 'followingViewWidth': 120,
            'playbackBarPosition': 'right', 'yAxisLabel': y_label, 'sidebarDimension': 240,
            'foxglovePanelTitle': title, **extra}


def _path(value: str, label: str, colour: str, **extra) -> dict:
    return {'value': value, 'enabled': True, 'timestampMethod': 'receiveTime', 'label': label, 'color': colour,
            **extra}


def _add_measured_panels(layout: dict, config) -> None:
    """The measured channel's panels (issue 11), for the shipped encoder (``/engine/crank_encoder`` at
    the configuration's measurement station, one station): measured beside model orders, the
    amplitude residual, the live calibration estimate, the model_mismatch and damper_health levels.

    Indices into the flattened arrays (``ros.messages.MeasuredMessages``): measured (order, station)
    -> ``k``; residual (order, station, quantity) -> ``4 k + 2`` (amplitude residual); calibration
    (parameter, quantity) -> ``5 p`` (value). Added once; replaced when the layout is adapted again.
    """
    from tva_ros.core.excitation import ORDERS
    from tva_ros.measurement.channel import AUTO, calibration_parameters
    from tva_ros.monitoring.measured import HEALTH_STATUS, MISMATCH_STATUS
    station = config.measurement_station
    n_st, j = len(config.stations), config.index(station)
    measured, residual = [], []
    for c, k in enumerate(LAYOUT_ORDERS):
        i = list(ORDERS).index(k)
        colour = COLOURS[c % len(COLOURS)]
        measured.append(_path(f'/tva/measured_order_amplitude.data[{i}]', f'order {k:g} measured [deg]', colour))
        measured.append(_path(f'/tva/order_amplitude.data[{i * n_st + j}]', f'order {k:g} model [deg]', colour,
                              lineSize=1, lineStyle='dashed'))
        residual.append(_path(f'/tva/order_residual.data[{4 * i + 2}]', f'order {k:g} measured - model [deg]', colour))
    names = calibration_parameters(config, AUTO)
    cal = [_path(f'/tva/calibration.data[{5 * p}]', f'{name} (estimate)', COLOURS[p % len(COLOURS)], showLine=True)
           for p, name in enumerate(names)]
    health = [{'value': f'/diagnostics.status[:]{{name=="{name}"}}.level', 'label': label,
               'timestampMethod': 'receiveTime', 'customStates': LEVEL_STATES}
              for name, label in ((MISMATCH_STATUS.format(station=station), f'model_mismatch[{station}]'),
                                  (HEALTH_STATUS, 'damper_health'))]
    by_id = layout['configById']
    by_id['Plot!tvameasured'] = _plot(f'Measured (solid) and model (dashed) orders at the {station} [deg]',
                                      f'deg ({station})', measured, minYValue=0)
    by_id['Plot!tvaresidual'] = _plot(f'Residual measured - model at the {station} [deg] (/tva/order_residual)',
                                      'deg', residual)
    by_id['Plot!tvacalibration'] = _plot('Live calibration estimate (/tva/calibration, relative / Nms/rad)',
                                         'estimate', cal)
    by_id['StateTransitions!tvahealth'] = {'paths': health, 'isSynced': True, 'showPoints': True,
                                           'timeWindowMode': 'sliding', 'xAxisRange': 120,
                                           'foxglovePanelTitle': 'Model mismatch and damper health (/diagnostics)'}
    if 'Plot!tvameasured' not in json_leaves(layout['layout']):
        layout['layout'] = {'direction': 'column', 'first': layout['layout'], 'splitPercentage': 68, 'second': {
            'direction': 'row', 'splitPercentage': 50,
            'first': {'direction': 'row', 'first': 'Plot!tvameasured', 'second': 'Plot!tvaresidual',
                      'splitPercentage': 55},
            'second': {'direction': 'row', 'first': 'Plot!tvacalibration', 'second': 'StateTransitions!tvahealth',
                       'splitPercentage': 50}}}


def json_leaves(tree) -> list[str]:
    """The panel ids of a Foxglove layout tree (nested {first, second} splits)."""
    if isinstance(tree, str):
        return [tree]
    return json_leaves(tree['first']) + json_leaves(tree['second']) if isinstance(tree, dict) else []


def message_path_problem(path: str, topics: Sequence[T.Topic] = T.ALL, extra_topics: Sequence[str] = ()) -> str:
    """'' if ``path`` (a Foxglove message path: ``/topic.field[3]``, ``.seq[:]{name=="x"}.field``) names a
    topic of the topic table and fields of its message type; else what is wrong. ``extra_topics``:
    names known otherwise (user script outputs), their fields not checked."""
    import re

    from tva_ros.bags.common import typestore
    m = re.match(r'(/[A-Za-z0-9_/]+?)(?=\.|\{|\[|$)', path)
    if m is None:
        return f'{path}: no topic name'
    topic, rest = m.group(1), path[m.end():]
    if topic in extra_topics:
        return ''
    types = {t.name: t.type for t in topics}
    if topic not in types:
        return f'{path}: topic {topic} is not in tva_ros.ros.topics'
    store = typestore()
    node = (2, types[topic])            # (Nodetype, detail): a message
    pos = 0
    token = re.compile(r'\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+|:)\]|\{([A-Za-z_][A-Za-z0-9_]*)==("[^"]*"|-?[0-9.]+)\}')
    while pos < len(rest):
        t = token.match(rest, pos)
        if t is None:
            return f'{path}: cannot read {rest[pos:]!r}'
        pos = t.end()
        kind, detail = int(node[0]), node[1]
        if t.group(1) is not None or t.group(3) is not None:      # a field, or a filter on one
            if kind != 2:
                return f'{path}: {t.group(0)!r} on a value that is not a message'
            fields = dict(store.fielddefs[detail][1])
            name = t.group(1) or t.group(3)
            if name not in fields:
                return f'{path}: {detail} has no field {name!r} (fields: {", ".join(fields)})'
            if t.group(1) is not None:
                node = fields[name]
        else:                                                    # [i] or [:]
            if kind not in (3, 4):
                return f'{path}: {t.group(0)!r} on a field that is not an array'
            node = detail[0]
    return ''


def write_layout(config, out: Path) -> Path:
    """``foxglove_layout(config)`` as a JSON file to import in Foxglove."""
    import json
    out = Path(out)
    out.write_text(json.dumps(foxglove_layout(config), indent=2) + '\n', encoding='utf-8')
    return out


_TYPESTORE = None


def ros2msg_schema(type_name: str) -> str:
    """The ``ros2msg`` schema text of 'pkg/msg/Type' as rosbag2 writes it (from the rosbags typestore)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from tva_ros.bags.common import typestore
        _TYPESTORE = typestore()
    return _TYPESTORE.generate_msgdef(type_name, ros_version=2)[0]


def resolve_topics(selection: Iterable[T.Topic | str] | None = None) -> tuple[T.Topic, ...]:
    """Topics to relay: ``None`` = all of :data:`tva_ros.ros.topics.ALL`; names or Topic objects otherwise."""
    if selection is None:
        return tuple(T.ALL)
    by_name = {t.name: t for t in T.ALL}
    chosen = []
    for item in selection:
        if isinstance(item, T.Topic):
            chosen.append(item)
        elif item in by_name:
            chosen.append(by_name[item])
        else:
            raise ParameterError(f'unknown topic {item!r}; known: {", ".join(sorted(by_name))}')
    return tuple(chosen)


class _LatchListener:
    """foxglove ServerListener: re-sends the last message of a latched channel on subscribe."""

    def __init__(self, bridge: 'FoxgloveBridge'):
        self._bridge = bridge

    def on_subscribe(self, client, channel) -> None:
        self._bridge._on_client_subscribe(channel.id)

    def on_unsubscribe(self, client, channel) -> None:
        return None


class FoxgloveBridge:
    """The relay of one node: a Foxglove server, one channel and one raw subscription per topic.

    Subscription callbacks run in the executor spinning ``node``; the Foxglove server runs its
    own (Rust) threads on a private localhost port, behind the subprotocol proxy on
    ``host:port`` (run by ``loop_thread``'s asyncio loop, its own if None). ``tap(topic, data,
    pub_ns)``, if given, also gets every message of the topics in ``tap_topics`` (the web
    dashboard). :meth:`close` stops the servers and drops the subscriptions.
    """

    # A latched message is re-sent this long after a client subscribes, from a timer thread
    # rather than inside the SDK's callback: a message logged before the subscription takes
    # effect would be lost (foxglove-sdk 0.30.3 registers it first, so 0 also works there).
    LATCH_RESEND_DELAY_S = 0.05

    def __init__(self, node, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 topics: Iterable[T.Topic | str] | None = None, *,
                 tap: Callable[[str, bytes, int], None] | None = None, tap_topics: Iterable[str] = (),
                 loop_thread=None):
        import foxglove

        from tva_ros.apps.foxglove_shim import SubprotocolShim
        from tva_ros.apps.web_server import LoopThread

        self.node = node
        self.topics = resolve_topics(topics)
        self.received = {t.name: 0 for t in self.topics}
        self._context = foxglove.Context()  # channels seen by this server only
        self._lock = threading.Lock()
        self._latched_last: dict[int, tuple[bytes, int]] = {}
        self._latched_ids: set[int] = set()
        self._timers: list[threading.Timer] = []
        self._closed = False
        self.channels = {}
        for topic in self.topics:
            schema = foxglove.Schema(name=topic.type, encoding=SCHEMA_ENCODING,
                                     data=ros2msg_schema(topic.type).encode())
            channel = foxglove.Channel(topic.name, schema=schema, message_encoding=MESSAGE_ENCODING,
                                       context=self._context)
            self.channels[topic.name] = channel
            if topic.qos == 'latched':
                self._latched_ids.add(channel.id())
        # the SDK server on a private localhost port; the public port is the subprotocol proxy
        self._own_loop = loop_thread is None
        self._loop_thread = loop_thread or LoopThread('tva_foxglove_shim')
        self.server = None
        try:
            self.server = foxglove.start_server(name=NODE_NAME, host='127.0.0.1', port=0, context=self._context,
                                                server_listener=_LatchListener(self))
            port_attr = self.server.port  # a property in foxglove-sdk 0.30, a method in its stubs
            self.sdk_port = int(port_attr() if callable(port_attr) else port_attr)
            self.shim = SubprotocolShim(self.sdk_port, host=host, port=port)
            self._loop_thread.call(self.shim.start())
        except (RuntimeError, OSError) as exc:  # FoxgloveError; 'Failed to bind port ...: Address already in use'
            if self.server is not None:
                self.server.stop()
            if self._own_loop:
                self._loop_thread.stop()
            for channel in self.channels.values():
                channel.close()
            raise OSError(f'cannot start the Foxglove server on {host}:{port}: {exc}') from exc
        self._by_id = {c.id(): c for c in self.channels.values()}
        self.host = host
        self.port = self.shim.port
        self._tap = tap
        self._tap_topics = set(tap_topics) if tap is not None else set()
        # without rclpy's default QoS-event handlers (the executor walks them all at every wake-up);
        # an incompatible QoS is still reported on the publisher's side
        from rclpy.event_handler import SubscriptionEventCallbacks
        quiet = SubscriptionEventCallbacks(use_default_callbacks=False)
        self._subscriptions = [
            node.create_subscription(T.message_class(t.type), t.name, self._relay(t), T.qos_profile(t.qos),
                                     raw=True, event_callbacks=quiet)
            for t in self.topics]

    def _relay(self, topic: T.Topic) -> Callable[[bytes], None]:
        channel = self.channels[topic.name]
        channel_id = channel.id()
        latched = channel_id in self._latched_ids
        clock = self.node.get_clock()
        tap = self._tap if topic.name in self._tap_topics else None

        def relay(data: bytes, info) -> None:
            log_time = clock.now().nanoseconds
            self.received[topic.name] += 1
            if latched:
                with self._lock:
                    self._latched_last[channel_id] = (data, log_time)
            channel.log(data, log_time=log_time)
            if tap is not None:
                tap(topic.name, data, info.get('source_timestamp', 0))
        return relay

    def _on_client_subscribe(self, channel_id: int) -> None:
        if channel_id not in self._latched_ids:
            return
        with self._lock:
            if self._closed or channel_id not in self._latched_last:
                return
            timer = threading.Timer(self.LATCH_RESEND_DELAY_S, self._resend_latched, args=(channel_id,))
            timer.daemon = True
            self._timers = [t for t in self._timers if t.is_alive()] + [timer]
        timer.start()

    def _resend_latched(self, channel_id: int) -> None:
        # Every subscriber of the channel gets it again: harmless for latched (state) topics.
        with self._lock:
            if self._closed or channel_id not in self._latched_last:
                return
            data, log_time = self._latched_last[channel_id]
        self._by_id[channel_id].log(data, log_time=log_time)

    @property
    def url(self) -> str:
        return f'ws://{self.host}:{self.port}'

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            timers, self._timers = self._timers, []
        for timer in timers:
            timer.cancel()
        try:
            self._loop_thread.call(self.shim.stop())
        finally:
            if self._own_loop:
                self._loop_thread.stop()
        self.server.stop()
        for sub in self._subscriptions:
            self.node.destroy_subscription(sub)
        self._subscriptions = []
        for channel in self.channels.values():
            channel.close()


@dataclass
class Dashboard:
    """What :func:`run_dashboard` runs: the Foxglove bridge and/or the web page (None if off)."""
    bridge: FoxgloveBridge | None
    web: object | None      # tva_ros.apps.web_dashboard.WebDashboard


def run_dashboard(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                  http_host: str = DEFAULT_HTTP_HOST, http_port: int | None = DEFAULT_HTTP_PORT,
                  foxglove: bool = True, config: str | None = None,
                  topics: Iterable[T.Topic | str] | None = None,
                  stop_event: threading.Event | None = None,
                  on_ready: Callable[[Dashboard], None] | None = None) -> int:
    """Run the dashboard node (``tva_foxglove_bridge``) until stopped: Foxglove bridge and web page.

    Binds both servers to 127.0.0.1 (localhost only) by default; ``0.0.0.0`` exposes the
    unauthenticated servers on every interface, use it only on request. Port 0 picks a free
    port; ``http_port=None`` runs no web page, ``foxglove=False`` no bridge. ``topics`` = what
    the bridge relays (names or :class:`tva_ros.ros.topics.Topic`, default all of
    ``topics.ALL``); the page subscribes to what it shows (sharing the bridge's subscriptions).
    ``config`` (name or YAML path) gives the page its speed axis and measurement station.

    The node lives in its own rclpy Context (so this runs in a thread beside other nodes of the
    process) and installs no signal handlers: it stops when ``stop_event`` is set (``main``
    sets it on Ctrl-C / SIGTERM) or the context is shut down. ``on_ready(dashboard)`` is called
    once the servers listen (``dashboard.bridge.port``, ``dashboard.web.url``). Returns 0.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    from tva_ros.apps.web_server import LoopThread

    if not foxglove and http_port is None:
        raise ValueError('nothing to run: neither the Foxglove bridge nor the web page')
    stop_event = stop_event or threading.Event()
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = bridge = web = executor = None
    loop_thread = LoopThread('tva_dashboard')
    try:
        node = Node(NODE_NAME, context=context)
        if http_port is not None:
            from tva_ros.apps.web_dashboard import WebDashboard
            web = WebDashboard(http_host, http_port, config=config, loop_thread=loop_thread)
        if foxglove:
            relayed = resolve_topics(topics)
            tap_topics = {t.name for t in web.topics} & {t.name for t in relayed} if web is not None else set()
            bridge = FoxgloveBridge(node, host=host, port=port, topics=relayed, loop_thread=loop_thread,
                                    tap=web.tap if web is not None else None, tap_topics=tap_topics)
            node.get_logger().info(f'relaying {len(bridge.topics)} topics on {bridge.url} '
                                   f'(Foxglove: Open connection > Foxglove WebSocket; layout {layout_path()})')
            if web is not None:        # what the bridge does not relay, the page subscribes itself
                missing = [t for t in web.topics if t.name not in tap_topics]
                if missing:
                    web.attach(node, missing, decimate=False)   # the bridge spins at the cycle rate
        elif web is not None:
            web.attach(node)             # decimated: spun at the frame rate below
        if web is not None:
            node.get_logger().info(f'web dashboard on {web.url}')
        if on_ready is not None:
            on_ready(Dashboard(bridge, web))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        if bridge is None:                # the page alone: the subscriber runs at the browser's rate
            from tva_ros.apps.web_dashboard import spin_at_frame_rate
            spin_at_frame_rate(executor, context, stop_event, web.server.min_interval_s, web.subscriptions)
        while context.ok() and not stop_event.is_set():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if bridge is not None:
            bridge.close()
            counts = ', '.join(f'{k} {v}' for k, v in bridge.received.items() if v)
            node.get_logger().info(f'stopped; relayed {sum(bridge.received.values())} messages'
                                   + (f' ({counts})' if counts else ''))
        if web is not None:
            web.close()
            node.get_logger().info(f'web dashboard stopped; {web.state.cycles_received} cycles received, '
                                   f'{web.server.clients_served} browser connection(s)')
        loop_thread.stop()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0


def run_bridge(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
               topics: Iterable[T.Topic | str] | None = None,
               stop_event: threading.Event | None = None, *,
               on_ready: Callable[[FoxgloveBridge], None] | None = None) -> int:
    """The Foxglove bridge alone (:func:`run_dashboard` without the web page); ``on_ready(bridge)``."""
    return run_dashboard(host, port, http_port=None, topics=topics, stop_event=stop_event,
                         on_ready=None if on_ready is None else (lambda d: on_ready(d.bridge)))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='tva dashboard',
        description='The live web dashboard (http://127.0.0.1:8080/) and a Foxglove WebSocket bridge '
                    '(ws://127.0.0.1:8765, cdr/ros2msg) for the running tva graph; no ROS install needed. '
                    f'For Foxglove or Lichtblick, import the layout {layout_path()} (Layouts > Import).')
    p.add_argument('--host', default=DEFAULT_HOST,
                   help=f'address of the Foxglove WebSocket (default {DEFAULT_HOST}, localhost only; '
                        '0.0.0.0 exposes the unauthenticated server on every interface)')
    p.add_argument('--port', type=int, default=DEFAULT_PORT, help=f'its TCP port (default {DEFAULT_PORT}; 0 = any free)')
    p.add_argument('--http-host', default=DEFAULT_HTTP_HOST,
                   help=f'address of the web page (default {DEFAULT_HTTP_HOST}, localhost only; '
                        '0.0.0.0 serves every interface, for other browsers on the test-cell network)')
    p.add_argument('--http-port', type=int, default=DEFAULT_HTTP_PORT,
                   help=f'its TCP port (default {DEFAULT_HTTP_PORT}; 0 = any free)')
    p.add_argument('--no-foxglove', action='store_true', help='the web page only, no Foxglove bridge')
    p.add_argument('--no-web', action='store_true', help='the Foxglove bridge only, no web page')
    p.add_argument('--network', action='store_true',
                   help='DDS discovery beyond this machine (as tva launch --network); default: '
                        'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless already set')
    p.add_argument('--layout-out', metavar='FILE',
                   help='write the Foxglove layout for --config to FILE and exit (no server)')
    p.add_argument('--config', default=None,
                   help='engine configuration: none, viscous, rubber or a YAML path (the web page\'s speed axis; '
                        'the layout of --layout-out; default rubber)')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from tva_ros.core.config import ConfigError, load_config
    if args.layout_out:
        config = load_config(args.config or 'rubber')   # a ConfigError: tva prints it (exit code 2)
        try:
            out = write_layout(config, Path(args.layout_out))
        except OSError as exc:
            print(f'tva dashboard: {exc}', file=sys.stderr)
            return 2
        print(f'Foxglove layout for {args.config or "rubber"}: {out} (Foxglove: Layouts > Import)')
        return 0
    if args.no_foxglove and args.no_web:
        print('tva dashboard: --no-foxglove and --no-web leave nothing to run', file=sys.stderr)
        return 2
    if not args.network:                      # find the graph as tva launch / tva demo run it
        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}

    def ready(d: Dashboard) -> None:
        if d.bridge is not None:
            print(f'Foxglove WebSocket server on {d.bridge.url}', flush=True)
        if d.web is not None:
            print(f'web dashboard on {d.web.url}', flush=True)
    try:
        return run_dashboard(host=args.host, port=args.port, http_host=args.http_host,
                             http_port=None if args.no_web else args.http_port, foxglove=not args.no_foxglove,
                             config=args.config, stop_event=stop, on_ready=ready)
    except (OSError, ConfigError) as exc:  # e.g. port in use
        print(f'tva dashboard: {exc}', file=sys.stderr)
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == '__main__':
    from tva_ros.apps.cli import main as tva_main
    sys.exit(tva_main(['dashboard'] + sys.argv[1:]))
