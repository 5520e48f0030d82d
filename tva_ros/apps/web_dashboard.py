"""The live web dashboard: a subscriber on the tva topics and the page that shows them.

:class:`WebDashboard` ties a :class:`~tva_ros.apps.web_state.LiveState` (what the page shows) to
the :class:`~tva_ros.apps.web_server.DashboardServer` (HTTP + WebSocket) and to an rclpy node
(raw subscriptions, each topic with the QoS of :mod:`tva_ros.ros.topics`). The node may be the
Foxglove bridge's (``tva dashboard``: one subscription per topic feeds both) or one of its own
(:func:`start_web_dashboard`, for ``tva launch/demo --dashboard``: a node in its own rclpy
Context, spun in a thread beside the CLI's observer).

The subscriber never waits on the browsers: its callbacks store the newest bytes per topic and
return; decoding, history and JSON happen on the server's thread at the frame rate.
"""
from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from tva_ros.apps.web_server import DEFAULT_HTTP_HOST, DEFAULT_HTTP_PORT, MAX_RATE_HZ, LoopThread, DashboardServer
from tva_ros.apps.web_state import CYCLE_TOPICS, WEB_TOPICS, LiveState
from tva_ros.ros import topics as T

WEB_NODE_NAME = 'tva_web_dashboard'
DEFAULT_CONFIG = 'rubber'


def deserialize(type_name: str, data: bytes):
    """CDR bytes -> rclpy message of 'pkg/msg/Type'."""
    from rclpy.serialization import deserialize_message
    return deserialize_message(data, T.message_class(type_name))


def engine_facts(config: str | None) -> tuple[tuple[float, float], str]:
    """(speed range r/min, measurement station) of a configuration name or YAML path (None: the
    shipped rubber configuration, whose engine the other shipped variants share)."""
    from tva_ros.core.config import load_config
    cfg = load_config(config or DEFAULT_CONFIG)
    return (cfg.engine.speed_min_rpm, cfg.engine.speed_max_rpm), cfg.measurement_station


def config_of_params(params_file: Path) -> str | None:
    """The ``config`` parameter of a ROS parameter file (solver's, else ``/**``), if any."""
    import yaml
    data = yaml.safe_load(Path(params_file).read_text()) or {}
    for key in ('tva_solver', '/**'):
        value = ((data.get(key) or {}).get('ros__parameters') or {}).get('config')
        if isinstance(value, str):
            return value
    return None


def parse_address(text: str, default_host: str = DEFAULT_HTTP_HOST) -> tuple[str, int]:
    """'PORT', 'HOST:PORT' or '[v6]:PORT' -> (host, port), with a clear error for anything else."""
    host, sep, port = text.rpartition(':')
    if not sep:
        host, port = default_host, text
    host = host.strip('[]') or default_host
    try:
        value = int(port)
    except ValueError:
        raise ValueError(f'dashboard address {text!r}: the port {port!r} is not a number') from None
    if not 0 <= value <= 65535:
        raise ValueError(f'dashboard address {text!r}: port {value} is outside 0..65535')
    return host, value


class WebDashboard:
    """The page's state and server; subscriptions on a node given to :meth:`attach` (or fed via :meth:`tap`)."""

    def __init__(self, host: str = DEFAULT_HTTP_HOST, port: int = DEFAULT_HTTP_PORT, *,
                 config: str | None = None, loop_thread: LoopThread | None = None,
                 max_rate_hz: float = MAX_RATE_HZ, **state_kwargs):
        speed_range, station = engine_facts(config)
        self.state = LiveState(deserialize, speed_range_rpm=speed_range, measurement_station=station, **state_kwargs)
        self._own_loop = loop_thread is None
        self.loop_thread = loop_thread or LoopThread()
        self.server = DashboardServer(self.state, host, port, max_rate_hz=max_rate_hz)
        try:
            self.loop_thread.call(self.server.start())
        except BaseException:
            if self._own_loop:
                self.loop_thread.stop()
            raise
        self._subscriptions: list = []
        self._node = None

    @property
    def url(self) -> str:
        return self.server.url

    @property
    def topics(self) -> tuple[T.Topic, ...]:
        return tuple(self.state.topics.values())

    def tap(self, topic: str, data: bytes, pub_ns: int) -> None:
        """Feed one serialized message (from a subscription that exists anyway)."""
        self.state.on_raw(topic, data, pub_ns)

    def attach(self, node, topics: Iterable[T.Topic] | None = None, *, decimate: bool = True) -> None:
        """Raw subscriptions on ``node`` to the topics the page shows (or ``topics`` of them), each with its QoS.

        ``decimate``: the per-cycle topics get a reader queue of one message, so that a node spun
        at the frame rate (:func:`spin_at_frame_rate`) takes only the newest of each, and DDS drops
        the rest in between: the dashboard costs the graph what a browser can show, not the cycle
        rate. /diagnostics keeps its queue (several publishers; every status counts).
        """
        from rclpy.event_handler import SubscriptionEventCallbacks
        self._node = node
        # without rclpy's default QoS-event handlers: the executor walks every handler at each
        # wake-up (a third of this node's CPU at 10x nominal); the publisher side still warns
        # about an incompatible QoS
        quiet = SubscriptionEventCallbacks(use_default_callbacks=False)
        chosen = list(self.topics if topics is None else topics)
        # the cycle's topics before its summary: the executor takes ready messages in this order
        chosen.sort(key=lambda t: (t.name == T.SUMMARY.name, t.name not in {c.name for c in CYCLE_TOPICS}))
        per_cycle = {t.name for t in CYCLE_TOPICS} | {T.SUMMARY.name}
        for topic in chosen:
            def callback(data, info, _name=topic.name):
                self.state.on_raw(_name, data, info.get('source_timestamp', 0))
            depth = 1 if decimate and topic.name in per_cycle else None
            self._subscriptions.append(node.create_subscription(
                T.message_class(topic.type), topic.name, callback, T.qos_profile(topic.qos, depth=depth), raw=True,
                event_callbacks=quiet))

    @property
    def subscriptions(self) -> int:
        return len(self._subscriptions)

    def close(self) -> None:
        if self._node is not None:
            for sub in self._subscriptions:
                self._node.destroy_subscription(sub)
            self._subscriptions = []
            self._node = None
        try:
            self.loop_thread.call(self.server.stop())
        finally:
            if self._own_loop:
                self.loop_thread.stop()


@dataclass
class RunningDashboard:
    """A web dashboard node spinning in a thread (:func:`start_web_dashboard`)."""
    dashboard: WebDashboard
    thread: threading.Thread
    stop_event: threading.Event

    @property
    def url(self) -> str:
        return self.dashboard.url

    def close(self, timeout: float = 5.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)


def start_web_dashboard(host: str = DEFAULT_HTTP_HOST, port: int = DEFAULT_HTTP_PORT, *,
                        config: str | None = None, node_name: str = WEB_NODE_NAME,
                        timeout_s: float = 20.0, **kwargs) -> RunningDashboard:
    """Start the page and its own node (own rclpy Context, no signal handlers) in a thread.

    Returns once the server listens; raises the server's OSError (port in use) or the
    configuration error. ``close()`` stops both.
    """
    ready = threading.Event()
    stop = threading.Event()
    holder: dict = {}

    def run() -> None:
        try:
            _spin_web_node(host, port, config, node_name, stop, lambda d: (holder.update(dashboard=d), ready.set()),
                           **kwargs)
        except BaseException as exc:   # reported to the caller below
            holder['error'] = exc
            ready.set()

    thread = threading.Thread(target=run, name='tva_web_dashboard', daemon=True)
    thread.start()
    if not ready.wait(timeout_s):
        stop.set()
        raise TimeoutError(f'the web dashboard did not start within {timeout_s:g} s')
    if 'error' in holder:
        thread.join(timeout_s)
        raise holder['error']
    return RunningDashboard(holder['dashboard'], thread, stop)


def spin_at_frame_rate(executor, context, stop: threading.Event, period_s: float, entities: int) -> None:
    """Spin in bursts, one per frame period: take what is ready (one message per decimated
    queue), then sleep. The subscriber's callbacks run at the frame rate, not the cycle rate."""
    while context.ok() and not stop.is_set():
        t0 = time.monotonic()
        executor.spin_once(timeout_sec=0.1)       # the first ready message (or 0.1 s)
        for _ in range(entities + 2):             # the others ready by now
            executor.spin_once(timeout_sec=0.0)
        rest = period_s - (time.monotonic() - t0)
        if rest > 0:
            stop.wait(rest)


def _spin_web_node(host: str, port: int, config: str | None, node_name: str, stop: threading.Event,
                   on_ready: Callable[[WebDashboard], None], **kwargs) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = dashboard = executor = None
    try:
        node = Node(node_name, context=context)
        dashboard = WebDashboard(host, port, config=config, **kwargs)
        dashboard.attach(node)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        on_ready(dashboard)
        spin_at_frame_rate(executor, context, stop, dashboard.server.min_interval_s, dashboard.subscriptions)
    except ExternalShutdownException:
        pass
    finally:
        if dashboard is not None:
            dashboard.close()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


__all__ = ['WEB_TOPICS', 'WebDashboard', 'RunningDashboard', 'start_web_dashboard', 'dashboard_while',
           'parse_address', 'config_of_params', 'engine_facts']


@contextlib.contextmanager
def dashboard_while(address: str | None, params_file: Path | None = None, report=print):
    """``tva launch/demo --dashboard [[HOST:]PORT]``: the web page for the duration of a ``with``.

    ``address`` None: nothing. The page's configuration is the ``config`` of ``params_file``.
    A port in use or a bad address is a SystemExit with the reason (before any node starts).
    """
    if address is None:
        yield None
        return
    try:
        host, port = parse_address(address)
        config = config_of_params(params_file) if params_file is not None else None
        running = start_web_dashboard(host, port, config=config)
    except (OSError, ValueError) as exc:      # ConfigError is a ValueError
        raise SystemExit(f'tva: web dashboard: {exc}') from None
    if report is not None:
        report(f'web dashboard on {running.url} (open it in a browser)')
    try:
        yield running
    finally:
        running.close()
