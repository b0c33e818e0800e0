"""A live server speaking Foxglove's WebSocket protocol ``foxglove.websocket.v1`` (aiohttp).

What Lichtblick (the open fork of Foxglove Studio) and Foxglove Studio 1.x connect to; the
``foxglove-sdk`` server speaks only the newer ``foxglove.sdk.v1`` and answers HTTP 400 to them.
The subset served (spec: github.com/foxglove/ws-protocol, docs/spec.md): on connect
``serverInfo``; ``advertise`` of every channel (JSON encoding, JSON schema), then of each new
one; the client's ``subscribe`` / ``unsubscribe``; each message as a binary frame (opcode 1,
subscription id u32 LE, log time ns u64 LE, the JSON bytes). A slow client loses its oldest
queued messages, never stalls the recorder. ``tests/integration/test_lichtblick.py`` connects
with Foxglove's own client library ``@foxglove/ws-protocol``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import struct
import uuid
from typing import Any

from aiohttp import WSMsgType, web

log = logging.getLogger("hsurf.foxglove_ws")
SUBPROTOCOL = "foxglove.websocket.v1"
OP_MESSAGE_DATA = 0x01
CLIENT_QUEUE = 2000  # messages queued per client before the oldest are dropped


def parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: expected HOST:PORT, e.g. 127.0.0.1:8766")
    return host.strip("[]") or "127.0.0.1", int(port)


class _Client:
    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.subs: dict[int, int] = {}  # channel id -> subscription id
        self.queue: asyncio.Queue[bytes | str] = asyncio.Queue(CLIENT_QUEUE)
        self.dropped = 0

    def send(self, frame: bytes | str) -> None:
        while True:
            try:
                self.queue.put_nowait(frame)
                return
            except asyncio.QueueFull:
                with contextlib.suppress(asyncio.QueueEmpty):
                    self.queue.get_nowait()
                    self.dropped += 1


class FoxgloveV1Server:
    """Channels advertised with :meth:`advertise`, messages sent with :meth:`publish` (both
    from the event loop's thread); ``await start()``, ``close()``."""

    def __init__(self, host: str, port: int, *, name: str = "hsurf") -> None:
        self.host, self.port, self.name = host, port, name
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.clients: dict[web.WebSocketResponse, _Client] = {}
        self._runner: web.AppRunner | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._closing: asyncio.Task[None] | None = None
        self.session_id = uuid.uuid4().hex
        self.app = web.Application()
        self.app.add_routes([web.get("/", self._ws)])

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    async def start(self) -> None:
        self._runner = web.AppRunner(self.app, access_log=None)
        await self._runner.setup()
        await web.TCPSite(self._runner, self.host, self.port).start()
        if self.port == 0:
            self.port = int(self._runner.addresses[0][1])

    def advertise(self, topic: str, schema: dict[str, Any]) -> None:
        if topic in self.channels:
            return
        ch = {"id": len(self.channels) + 1, "topic": topic, "encoding": "json",
              "schemaName": str(schema.get("title", "")), "schemaEncoding": "jsonschema",
              "schema": json.dumps(schema)}
        self.channels[topic] = ch
        msg = json.dumps({"op": "advertise", "channels": [ch]})
        for c in self.clients.values():
            c.send(msg)

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            return
        for c in self.clients.values():
            sub = c.subs.get(ch["id"])
            if sub is not None:
                c.send(struct.pack("<BIQ", OP_MESSAGE_DATA, sub, log_time_ns) + data)

    async def _sender(self, c: _Client) -> None:
        with contextlib.suppress(ConnectionError, RuntimeError, asyncio.CancelledError):
            while True:
                frame = await c.queue.get()
                if isinstance(frame, str):
                    await c.ws.send_str(frame)
                else:
                    await c.ws.send_bytes(frame)

    def _status(self, c: _Client, level: int, text: str) -> None:
        c.send(json.dumps({"op": "status", "level": level, "message": text}))

    def _on_text(self, c: _Client, text: str) -> None:
        try:
            d = json.loads(text)
            op = d["op"]
        except (ValueError, KeyError, TypeError):
            self._status(c, 2, "expected a JSON object with an op")
            return
        ids = {ch["id"] for ch in self.channels.values()}
        if op == "subscribe":
            for s in d.get("subscriptions", []):
                if s.get("channelId") in ids:
                    c.subs[int(s["channelId"])] = int(s["id"])
                else:
                    self._status(c, 1, f"no channel {s.get('channelId')!r}")
        elif op == "unsubscribe":
            gone = set(d.get("subscriptionIds", []))
            c.subs = {ch: sub for ch, sub in c.subs.items() if sub not in gone}
        else:
            self._status(c, 1, f"op {op!r} is not supported by this server")

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(protocols=(SUBPROTOCOL,), heartbeat=20.0)
        if not ws.can_prepare(request).ok:
            return web.Response(status=400, text="expected a WebSocket (foxglove.websocket.v1)")
        await ws.prepare(request)
        if ws.ws_protocol != SUBPROTOCOL:
            await ws.close(code=1002, message=b"offer the subprotocol foxglove.websocket.v1")
            return ws
        c = _Client(ws)
        c.send(json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [],
                           "supportedEncodings": [], "metadata": {},
                           "sessionId": self.session_id}))
        if self.channels:
            c.send(json.dumps({"op": "advertise", "channels": list(self.channels.values())}))
        self.clients[ws] = c
        task = asyncio.create_task(self._sender(c), name="foxglove-v1-send")
        self._tasks.add(task)
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_text(c, msg.data)
        finally:
            self.clients.pop(ws, None)
            task.cancel()
            self._tasks.discard(task)
        return ws

    def close(self) -> None:
        """Stop serving, from the loop's thread without waiting (:meth:`aclose` waits)."""
        if self._closing is None:
            with contextlib.suppress(RuntimeError):
                self._closing = asyncio.get_running_loop().create_task(self._shutdown())

    async def aclose(self) -> None:
        self.close()
        if self._closing is not None:
            await asyncio.gather(self._closing, return_exceptions=True)

    async def _shutdown(self) -> None:
        # Clients first (a connected Lichtblick must not hold the shutdown), then the site.
        for t in list(self._tasks):
            t.cancel()
        for ws in list(self.clients):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(code=1001, message=b"server stopping"), 1.0)
        if self._runner is not None:
            runner, self._runner = self._runner, None
            with contextlib.suppress(Exception):
                await asyncio.wait_for(runner.cleanup(), 2.0)


async def serve_v1(host: str, port: int, *, name: str = "hsurf") -> FoxgloveV1Server:
    s = FoxgloveV1Server(host, port, name=name)
    await s.start()
    return s


__all__ = ["SUBPROTOCOL", "FoxgloveV1Server", "parse_host_port", "serve_v1"]
