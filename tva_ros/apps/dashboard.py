"""``tva dashboard``: relay the tva topics to Foxglove over its WebSocket protocol, no ROS install.

An rclpy node ``tva_foxglove_bridge`` subscribes *raw* to the topics of :mod:`tva_ros.ros.topics`
(with each topic's QoS kind) and relays the CDR bytes untouched through a Foxglove WebSocket
server (``foxglove-sdk``): one channel per topic, message encoding ``cdr``, schema encoding
``ros2msg`` with the concatenated ``.msg`` definitions that rosbag2 writes into MCAP files
(dependencies after a line of 80 ``=`` and ``MSG: pkg/Type``), log time = receive time on the
node clock. Latched topics (transient local) are also latched for Foxglove: a client that
subscribes later gets the last message at once.

The server binds to **localhost** (127.0.0.1) by default: nothing is exposed on the network.
Pass ``--host 0.0.0.0`` (or a specific interface address) only when a remote machine must
connect; the protocol has no authentication.

In Foxglove: *Open connection* > *Foxglove WebSocket* > ``ws://127.0.0.1:8765``, then
*Layouts* > *Import* ``tva_ros/data/config/foxglove_layout.json`` (see :func:`layout_path`; it is
the layout of the rubber configuration: ``tva dashboard --layout-out FILE --config X`` writes the
one of another configuration).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Callable, Iterable, Sequence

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
    for script in layout['userNodes'].values():
        code = script['sourceCode']
        code = re.sub(r'front_end_limit_Nm: [0-9.]+', f'front_end_limit_Nm: {front:.1f}', code)
        code = re.sub(r'rear_end_limit_Nm: [0-9.]+', f'rear_end_limit_Nm: {rear:.1f}', code)
        code = re.sub(r'// Torque limits of the tva configuration \(.*\):',
                      f'// Torque limits of the tva configuration ({Path(config.source).name}):', code)
        script['sourceCode'] = code
    return layout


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
    own (Rust) threads. :meth:`close` stops the server and drops the subscriptions.
    """

    # A latched message is re-sent this long after a client subscribes, from a timer thread
    # rather than inside the SDK's callback: a message logged before the subscription takes
    # effect would be lost (foxglove-sdk 0.30.3 registers it first, so 0 also works there).
    LATCH_RESEND_DELAY_S = 0.05

    def __init__(self, node, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 topics: Iterable[T.Topic | str] | None = None):
        import foxglove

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
        try:
            self.server = foxglove.start_server(name=NODE_NAME, host=host, port=port, context=self._context,
                                                server_listener=_LatchListener(self))
        except RuntimeError as exc:  # FoxgloveError, e.g. 'Failed to bind port: Address already in use'
            for channel in self.channels.values():
                channel.close()
            raise OSError(f'cannot start the Foxglove server on {host}:{port}: {exc}') from exc
        self._by_id = {c.id(): c for c in self.channels.values()}
        self.host = host
        port_attr = self.server.port  # a property in foxglove-sdk 0.30, a method in its stubs
        self.port = int(port_attr() if callable(port_attr) else port_attr)
        self._subscriptions = [
            node.create_subscription(T.message_class(t.type), t.name, self._relay(t), T.qos_profile(t.qos),
                                     raw=True)
            for t in self.topics]

    def _relay(self, topic: T.Topic) -> Callable[[bytes], None]:
        channel = self.channels[topic.name]
        channel_id = channel.id()
        latched = channel_id in self._latched_ids
        clock = self.node.get_clock()

        def relay(data: bytes) -> None:
            log_time = clock.now().nanoseconds
            self.received[topic.name] += 1
            if latched:
                with self._lock:
                    self._latched_last[channel_id] = (data, log_time)
            channel.log(data, log_time=log_time)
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
        self.server.stop()
        for sub in self._subscriptions:
            self.node.destroy_subscription(sub)
        self._subscriptions = []
        for channel in self.channels.values():
            channel.close()


def run_bridge(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
               topics: Iterable[T.Topic | str] | None = None,
               stop_event: threading.Event | None = None, *,
               on_ready: Callable[[FoxgloveBridge], None] | None = None) -> int:
    """Run the ``tva_foxglove_bridge`` node and its Foxglove WebSocket server until stopped.

    Binds to ``host`` = 127.0.0.1 (localhost only) by default; ``0.0.0.0`` exposes the
    unauthenticated server on every interface, use it only on request. ``port`` 0 picks a free
    port. ``topics`` = names or :class:`tva_ros.ros.topics.Topic` (default: all of ``topics.ALL``).

    The node lives in its own rclpy Context (so this runs in a thread beside other nodes of the
    process) and installs no signal handlers: it stops when ``stop_event`` is set (``main``
    sets it on Ctrl-C / SIGTERM) or the context is shut down. ``on_ready(bridge)`` is called
    once the server listens (``bridge.port`` is the bound port). Returns 0.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    stop_event = stop_event or threading.Event()
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = bridge = executor = None
    try:
        node = Node(NODE_NAME, context=context)
        bridge = FoxgloveBridge(node, host=host, port=port, topics=topics)
        node.get_logger().info(f'relaying {len(bridge.topics)} topics on {bridge.url} '
                               f'(Foxglove: Open connection > Foxglove WebSocket; layout {layout_path()})')
        if on_ready is not None:
            on_ready(bridge)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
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
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog='tva dashboard',
        description='Relay the tva topics to Foxglove (WebSocket, cdr/ros2msg); no ROS install needed. '
                    f'Import the layout {layout_path()} in Foxglove (Layouts > Import).')
    p.add_argument('--host', default=DEFAULT_HOST,
                   help=f'address to bind (default {DEFAULT_HOST}, localhost only; '
                        '0.0.0.0 exposes the unauthenticated server on every interface)')
    p.add_argument('--port', type=int, default=DEFAULT_PORT, help=f'TCP port (default {DEFAULT_PORT}; 0 = any free)')
    p.add_argument('--layout-out', metavar='FILE',
                   help='write the Foxglove layout for --config to FILE and exit (no server)')
    p.add_argument('--config', default='rubber',
                   help='engine configuration of --layout-out: none, viscous, rubber or a YAML path (default rubber)')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.layout_out:
        from tva_ros.core.config import load_config
        config = load_config(args.config)        # a ConfigError: tva prints it (exit code 2)
        try:
            out = write_layout(config, Path(args.layout_out))
        except OSError as exc:
            print(f'tva dashboard: {exc}', file=sys.stderr)
            return 2
        print(f'Foxglove layout for {args.config}: {out} (Foxglove: Layouts > Import)')
        return 0
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return run_bridge(host=args.host, port=args.port, stop_event=stop,
                          on_ready=lambda b: print(f'Foxglove WebSocket server on {b.url}', flush=True))
    except OSError as exc:  # e.g. port in use
        print(f'tva dashboard: {exc}', file=sys.stderr)
        return 2
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == '__main__':
    from tva_ros.apps.cli import main as tva_main
    sys.exit(tva_main(['dashboard'] + sys.argv[1:]))
