"""A TCP front for the foxglove-sdk WebSocket server that also accepts ``foxglove.websocket.v1``.

foxglove-sdk (0.30) accepts only the subprotocol ``foxglove.sdk.v1`` in the WebSocket
handshake and answers anything else with HTTP 400 ("Missing expected sec-websocket-protocol
header"); it has no option to change that. Lichtblick (the open-source Foxglove fork) and the
npm ``@foxglove/ws-protocol`` client offer only ``foxglove.websocket.v1``, whose operations and
binary frames the SDK server speaks (it is the same protocol under its older name).

So the public port is this small proxy: it reads the client's HTTP upgrade request; when the
client offers ``foxglove.websocket.v1`` and no ``foxglove.sdk.*``, the request goes on to the
SDK server (on a private localhost port) as ``foxglove.sdk.v1`` and the 101 answer comes back
with the client's name for it. Any other request passes unchanged (an SDK client is answered
by the SDK as before). After the handshake the bytes are copied both ways untouched.
"""
from __future__ import annotations

import asyncio
import logging
import os

LOG = logging.getLogger('tva_ros.apps.foxglove_shim')

SDK_SUBPROTOCOL = 'foxglove.sdk.v1'
LEGACY_SUBPROTOCOL = 'foxglove.websocket.v1'
HEADER = b'sec-websocket-protocol'
MAX_HEAD_BYTES = 65536
CHUNK = 1 << 16


def offered_protocols(head: bytes) -> list[str]:
    """The subprotocols an HTTP request head offers (every Sec-WebSocket-Protocol header)."""
    out = []
    for line in head.split(b'\r\n')[1:]:
        name, sep, value = line.partition(b':')
        if sep and name.strip().lower() == HEADER:
            out += [p.strip() for p in value.decode('latin-1').split(',') if p.strip()]
    return out


def replace_protocol_header(head: bytes, protocol: str) -> bytes:
    """``head`` with its Sec-WebSocket-Protocol header(s) replaced by one naming ``protocol``."""
    lines = head.split(b'\r\n')
    kept = [lines[0]] + [ln for ln in lines[1:] if ln.partition(b':')[0].strip().lower() != HEADER]
    # the head ends with an empty line: insert before it
    end = len(kept)
    while end > 1 and kept[end - 1] == b'':
        end -= 1
    kept.insert(end, b'Sec-WebSocket-Protocol: ' + protocol.encode('latin-1'))
    return b'\r\n'.join(kept)


def legacy_request(head: bytes) -> bool:
    """True if the client offers foxglove.websocket.v1 and no foxglove.sdk.* subprotocol."""
    offered = offered_protocols(head)
    return LEGACY_SUBPROTOCOL in offered and not any(p.startswith('foxglove.sdk.') for p in offered)


class SubprotocolShim:
    """Listens on ``host:port`` (0: any free port) in front of the SDK server at ``backend``."""

    def __init__(self, backend_port: int, host: str = '127.0.0.1', port: int = 8765,
                 backend_host: str = '127.0.0.1'):
        self.backend = (backend_host, int(backend_port))
        self.host = host
        self.requested_port = port
        self.port: int | None = None
        self.connections = {'legacy': 0, 'passed': 0}
        self._server: asyncio.base_events.Server | None = None
        self._tasks: set[asyncio.Task] = set()

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(self._handle, self.host, self.requested_port,
                                                      limit=MAX_HEAD_BYTES)
        except OSError as exc:
            raise OSError(exc.errno, f'Failed to bind port {self.requested_port} on {self.host}: '
                          f'{os.strerror(exc.errno) if exc.errno else exc}') from exc
        self.port = int(self._server.sockets[0].getsockname()[1])

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        back_writer = None
        try:
            try:
                head = await reader.readuntil(b'\r\n\r\n')
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError):
                return
            rename = legacy_request(head)
            if rename:
                head = replace_protocol_header(head, SDK_SUBPROTOCOL)
            self.connections['legacy' if rename else 'passed'] += 1
            try:
                back_reader, back_writer = await asyncio.open_connection(*self.backend, limit=MAX_HEAD_BYTES)
            except OSError as exc:
                LOG.warning('Foxglove server at %s:%d unreachable: %s', *self.backend, exc)
                writer.write(b'HTTP/1.1 502 Bad Gateway\r\nContent-Length: 0\r\nConnection: close\r\n\r\n')
                await writer.drain()
                return
            back_writer.write(head)
            await back_writer.drain()
            try:
                answer = await back_reader.readuntil(b'\r\n\r\n')
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError) as exc:
                partial = getattr(exc, 'partial', b'')
                if partial:
                    writer.write(partial)
                return
            if rename and answer.startswith(b'HTTP/1.1 101') and SDK_SUBPROTOCOL in offered_protocols(answer):
                answer = replace_protocol_header(answer, LEGACY_SUBPROTOCOL)
            writer.write(answer)
            await writer.drain()
            await asyncio.gather(self._pipe(reader, back_writer), self._pipe(back_reader, writer))
        except asyncio.CancelledError:
            pass
        finally:
            for w in (writer, back_writer):
                if w is not None:
                    w.close()
            self._tasks.discard(task)

    @staticmethod
    async def _pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        try:
            while True:
                data = await src.read(CHUNK)
                if not data:
                    break
                dst.write(data)
                await dst.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            dst.close()
