"""The web dashboard's HTTP and WebSocket server: the static page, ``/api/state`` and ``/ws``.

One asyncio event loop in a thread of its own (:class:`LoopThread`) serves, on one port, the
page and its JavaScript from the package data (``tva_ros/data/web``: nothing is loaded from
the internet, the charting library uPlot is vendored there), a JSON snapshot at
``/api/state`` and the live frames at ``/ws``. Library: ``websockets`` (pure Python, no
dependencies of its own, maintained): its handshake hook answers plain HTTP requests, so one
small library covers both; a web framework would add a dozen packages for three routes.

Frames go out at most ``max_rate_hz`` times a second, at once when a new cycle arrives after
a quiet spell, and every ``HEARTBEAT_S`` without one (so that the page sees STALE). Each browser
has its own sender: a slow one is sent fewer, larger frames (everything since its last one),
and never holds back the others or the subscriber.
"""
from __future__ import annotations

import asyncio
import importlib.resources
import json
import logging
import mimetypes
import os
import threading
from pathlib import Path
from typing import Any, Awaitable

from tva_ros.apps.web_state import Cursor, LiveState

LOG = logging.getLogger('tva_ros.apps.web_server')

DEFAULT_HTTP_HOST = '127.0.0.1'
DEFAULT_HTTP_PORT = 8080
MAX_RATE_HZ = 30.0          # frames per second to each browser, at most
HEARTBEAT_S = 0.5           # a frame at least this often (status, STALE)
CONTENT_TYPES = {'.html': 'text/html; charset=utf-8', '.js': 'text/javascript; charset=utf-8',
                 '.css': 'text/css; charset=utf-8', '.png': 'image/png', '.svg': 'image/svg+xml',
                 '.txt': 'text/plain; charset=utf-8', '.LICENSE': 'text/plain; charset=utf-8',
                 '': 'text/plain; charset=utf-8'}


def static_dir() -> Path:
    """The page, its script and style, and the vendored uPlot (package data)."""
    return Path(str(importlib.resources.files('tva_ros') / 'data' / 'web'))


def to_json(obj: Any) -> str:
    """Compact JSON; NaN is not JSON (the decoders have turned it into null already)."""
    return json.dumps(obj, separators=(',', ':'), allow_nan=False)


class LoopThread:
    """An asyncio event loop running in a daemon thread; coroutines are submitted to it."""

    def __init__(self, name: str = 'tva_web'):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def call(self, coro: Awaitable, timeout: float = 10.0):
        """Run ``coro`` on the loop and wait for its result here."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        if self.loop.is_closed():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout)
        if not self._thread.is_alive():
            self.loop.close()


class DashboardServer:
    """HTTP + WebSocket server of one :class:`LiveState` on ``host:port`` (0: any free port)."""

    def __init__(self, state: LiveState, host: str = DEFAULT_HTTP_HOST, port: int = DEFAULT_HTTP_PORT, *,
                 max_rate_hz: float = MAX_RATE_HZ, root: Path | None = None):
        if not max_rate_hz > 0:
            raise ValueError(f'max_rate_hz must be positive, not {max_rate_hz}')
        self.state = state
        self.host = host
        self.requested_port = port
        self.port: int | None = None
        self.min_interval_s = 1.0 / max_rate_hz
        self.root = (root or static_dir()).resolve()
        self.frames_built = 0
        self.clients_served = 0
        self._clients: set[asyncio.Event] = set()
        self._server = None
        self._ticker: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._new_cycle: asyncio.Event | None = None
        self._armed = False

    @property
    def url(self) -> str:
        host = f'[{self.host}]' if ':' in self.host else self.host
        return f'http://{host}:{self.port}/'

    @property
    def clients(self) -> int:
        return len(self._clients)

    # ------------------------------------------------------------------ lifecycle (on the loop)
    async def start(self) -> None:
        from websockets.asyncio.server import serve
        self._loop = asyncio.get_running_loop()
        self._new_cycle = asyncio.Event()
        try:
            self._server = await serve(self._client, self.host, self.requested_port,
                                       process_request=self._http, compression=None,
                                       max_size=2 ** 16, ping_interval=5, ping_timeout=20)
        except OSError as exc:
            raise OSError(exc.errno, f'cannot serve the web dashboard on {self.host}:{self.requested_port}: '
                                     f'{os.strerror(exc.errno) if exc.errno else exc}') from exc
        self.port = int(next(iter(self._server.sockets)).getsockname()[1])
        self.state.set_wakeup(self._wake_threadsafe)
        self._ticker = asyncio.create_task(self._tick_loop())

    async def stop(self) -> None:
        self.state.set_wakeup(None)
        if self._ticker is not None:
            self._ticker.cancel()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def _wake_threadsafe(self) -> None:
        # called in the subscriber's thread on every new cycle: the loop is woken only when the
        # ticker waits for one (at most once per frame), not 200 times a second at 10x nominal
        if self._armed and self._loop is not None:
            self._armed = False
            try:
                self._loop.call_soon_threadsafe(self._new_cycle.set)
            except RuntimeError:       # the loop is closed: shutting down
                pass

    # ------------------------------------------------------------------ frames
    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        last = 0.0
        while True:
            self._armed = True                  # first armed, then checked: no wake-up is missed
            if not self.state.new_cycle_waiting():
                try:
                    await asyncio.wait_for(self._new_cycle.wait(), timeout=HEARTBEAT_S)
                except asyncio.TimeoutError:
                    pass
            self._armed = False
            wait = last + self.min_interval_s - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            self._new_cycle.clear()
            last = loop.time()
            try:
                self.state.tick()
            except Exception:             # never let the page die with one bad message
                LOG.exception('dashboard state update failed')
            for wake in self._clients:
                wake.set()

    async def _client(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed
        if ws.request.path.split('?')[0] != '/ws':
            await ws.close(1008, 'the live frames are at /ws')
            return
        wake = asyncio.Event()
        cursor = Cursor()
        self._clients.add(wake)
        self.clients_served += 1
        closed = asyncio.ensure_future(ws.wait_closed())   # a browser that leaves (or the server stops)
        try:
            while not closed.done():
                frame = self.state.frame(cursor)
                self.frames_built += 1
                await ws.send(to_json(frame))
                wake.clear()
                woken = asyncio.ensure_future(wake.wait())
                await asyncio.wait((woken, closed), return_when=asyncio.FIRST_COMPLETED)
                woken.cancel()
        except ConnectionClosed:
            pass
        finally:
            closed.cancel()
            self._clients.discard(wake)

    # ------------------------------------------------------------------ plain HTTP
    def _http(self, connection, request):
        """Static files and /api/state; None lets the WebSocket handshake go on (/ws)."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response
        path = request.path.split('?')[0]
        if path == '/ws' and 'upgrade' in request.headers.get('Connection', '').lower():
            return None
        if path == '/api/state':
            body = to_json(self.state.snapshot()).encode()
            ctype = 'application/json'
        else:
            file = self._static_file(path)
            if file is None:
                return connection.respond(404, f'not found: {path}\n')
            body = file.read_bytes()
            ctype = CONTENT_TYPES.get(file.suffix) or mimetypes.guess_type(file.name)[0] or 'application/octet-stream'
        headers = Headers([('Content-Type', ctype), ('Content-Length', str(len(body))),
                           ('Cache-Control', 'no-cache'), ('Connection', 'close'),
                           ('X-Content-Type-Options', 'nosniff')])
        return Response(200, 'OK', headers, body)

    def _static_file(self, path: str) -> Path | None:
        if path in ('/', '/index.html'):
            rel = 'index.html'
        elif path.startswith('/static/'):
            rel = path[len('/static/'):]
        else:
            return None
        file = (self.root / rel).resolve()
        if self.root not in file.parents or not file.is_file():
            return None
        return file


def start_server(state: LiveState, host: str = DEFAULT_HTTP_HOST, port: int = DEFAULT_HTTP_PORT, *,
                 loop_thread: LoopThread | None = None, **kwargs) -> tuple[DashboardServer, LoopThread]:
    """A :class:`DashboardServer` listening on its own (or the given) loop thread."""
    thread = loop_thread or LoopThread()
    server = DashboardServer(state, host, port, **kwargs)
    try:
        thread.call(server.start())
    except BaseException:
        if loop_thread is None:
            thread.stop()
        raise
    return server, thread


def stop_server(server: DashboardServer, thread: LoopThread, stop_loop: bool = True) -> None:
    try:
        thread.call(server.stop())
    finally:
        if stop_loop:
            thread.stop()

