"""``hsurf monitor``: the operators' web dashboard, served from Python (aiohttp), offline.

One process: a Zenoh client session to the Floater's router (``--connect``, with the operator's
or viewer's credentials and TLS settings in ``--zenoh-config``), a :class:`~hsurf.monitor.view.
FleetView` fed by every sample of the fleet, and a web server (``--listen``, default
``127.0.0.1:8080``) with:

* ``GET /``: the dashboard (plain HTML, CSS and JavaScript shipped in ``hsurf/monitor/static``;
  nothing is loaded from the internet);
* ``GET /ws``: a WebSocket that pushes ``{"type": "update", "state": ..., "series": ...}`` a few
  times a second (``state``: the table, map, schedule and commands; ``series``: the track, range,
  error and event points added since the last push) and takes
  ``{"type": "command", "op", "target", "args"}`` from the page;
* ``GET /api/state`` (the same state as JSON) and ``POST /api/command`` (``{op, target, args}``,
  answers ``{request_id}``; the command's fate then shows in the state) for scripts.

A command becomes an :class:`~common.messages.OperatorCommand` on ``operator/command``; the
Floater answers on ``operator/ack``. A dashboard run as ``--role viewer`` refuses commands itself;
the router's access control is what actually stops a viewer's puts (``docs/operators.md``).
``--record FILE.mcap`` records every sample meanwhile (:mod:`hsurf.recording`), ``--foxglove
HOST:PORT`` serves them live to Foxglove as well (``foxglove.sdk.v1``), ``--lichtblick
HOST:PORT`` to Lichtblick and Foxglove Studio 1.x (``foxglove.websocket.v1``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from common.bus import BusClosed
from common.keys import KeyRejected, Keys
from hsurf.monitor.view import FleetView

log = logging.getLogger("hsurf.monitor")
STATIC = Path(__file__).resolve().parent / "static"
PUSH_HZ = 4.0


def _clean(o: Any) -> Any:
    """JSON without NaN/Infinity (the browser's JSON.parse refuses them)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    return o


def _dumps(o: Any) -> str:
    return json.dumps(_clean(o), separators=(",", ":"))


def parse_command(d: Any) -> tuple[str, int, dict[str, Any]]:
    """``{op, target, args}`` from the page, with numbers as numbers; ValueError if malformed.

    Only the form is checked here: the Floater decides what is acceptable."""
    if not isinstance(d, dict) or not isinstance(d.get("op"), str):
        raise ValueError("a command needs an op")
    target = d.get("target", 0)
    try:
        target = int(target)
    except (TypeError, ValueError):
        raise ValueError(f"target {target!r} is not an agent number") from None
    args = d.get("args") or {}
    if not isinstance(args, dict):
        raise ValueError("args must be a map")
    out: dict[str, Any] = {}
    for k, v in args.items():
        if v is None or v == "":
            continue
        if k in ("behaviour", "shape"):
            out[k] = str(v)
        elif k == "direction":
            out[k] = int(v)
        else:
            try:
                out[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{k} = {v!r} is not a number") from None
    return d["op"], target, out


class Monitor:
    """The dashboard on one bus; ``await start()``, ``await stop()``."""

    def __init__(self, bus: Any, keys: Keys, *, role: str = "operator", host: str = "127.0.0.1",
                 port: int = 8080, push_hz: float = PUSH_HZ, stale_cycles: float = 2.5) -> None:
        self.bus, self.keys = bus, keys
        self.view = FleetView(keys.fleet, role=role, stale_cycles=stale_cycles)
        self.host, self.port = host, port
        self.push_hz = push_hz
        self.clients: dict[web.WebSocketResponse, int] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._runner: web.AppRunner | None = None
        self._subs: list[Any] = []
        self.app = web.Application()
        self.app.add_routes([
            web.get("/", self._index),
            web.get("/ws", self._ws),
            web.get("/api/state", self._api_state),
            web.post("/api/command", self._api_command),
            web.static("/static", STATIC),
        ])

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    # -- life cycle ----------------------------------------------------------------------------
    async def start(self) -> None:
        sub = self.bus.subscribe(self.keys.fleet_all(), maxsize=20000)
        self._subs.append(sub)
        self._tasks.append(asyncio.create_task(self._feed(sub), name="monitor-feed"))
        if hasattr(self.bus, "subscribe_alive"):
            alive = self.bus.subscribe_alive(self.keys.alive("*"))
            self._subs.append(alive)
            self._tasks.append(asyncio.create_task(self._feed_alive(alive), name="monitor-alive"))
        self._runner = web.AppRunner(self.app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        if self.port == 0:
            self.port = int(self._runner.addresses[0][1])
        self._tasks.append(asyncio.create_task(self._push(), name="monitor-push"))
        self.view.event(f"dashboard up as {self.view.role}, fleet {self.keys.fleet!r}")

    async def stop(self) -> None:
        for s in self._subs:
            s.close()
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for ws in list(self.clients):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(), 2.0)
        if self._runner is not None:
            await asyncio.wait_for(self._runner.cleanup(), 5.0)

    # -- bus -> view ---------------------------------------------------------------------------
    async def _feed(self, sub: Any) -> None:
        try:
            while True:
                s = await sub.get_timeout(None)
                wall = time.monotonic()
                self.view.on_sample(s.key, s.payload, wall)
                while (s := sub.get_nowait()) is not None:
                    self.view.on_sample(s.key, s.payload, wall)
        except (BusClosed, StopAsyncIteration):
            return

    async def _feed_alive(self, sub: Any) -> None:
        try:
            while True:
                s = await sub.get_timeout(None)
                try:
                    node = self.keys.expect(s.key, "alive").node
                except KeyRejected:
                    self.view.bad_keys += 1  # a wildcard token names no process
                    continue
                assert node is not None
                self.view.on_alive(node, s.payload == b"+", time.monotonic())
        except (BusClosed, StopAsyncIteration):
            return

    # -- view -> browsers ----------------------------------------------------------------------
    async def _push(self) -> None:
        while True:
            await asyncio.sleep(1.0 / self.push_hz)  # the push rate, not a synchronisation
            # Every tick, watched or not: link marks and expired commands go to the event log.
            state = self.view.snapshot(time.monotonic())
            if not self.clients:
                continue
            for ws, seq in list(self.clients.items()):
                series = self.view.series_since(seq)
                self.clients[ws] = series["seq"]
                try:
                    await asyncio.wait_for(
                        ws.send_str(_dumps({"type": "update", "state": state, "series": series})),
                        5.0)
                except (TimeoutError, ConnectionError, RuntimeError):
                    self.clients.pop(ws, None)

    def command(self, d: Any) -> dict[str, Any]:
        op, target, args = parse_command(d)
        c, req = self.view.new_command(op, target, args, time.monotonic())
        if req is not None:
            self.bus.put(self.keys.operator_command(), req.encode())
        return c.to_json()

    # -- HTTP ----------------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _api_state(self, request: web.Request) -> web.Response:
        state = self.view.snapshot(time.monotonic())
        return web.Response(text=_dumps(state), content_type="application/json")

    async def _api_command(self, request: web.Request) -> web.Response:
        try:
            body = await request.json()
            out = self.command(body)
        except (ValueError, json.JSONDecodeError) as e:
            return web.Response(status=400, text=_dumps({"error": str(e)}),
                                content_type="application/json")
        return web.Response(text=_dumps(out), content_type="application/json")

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20.0)
        await ws.prepare(request)
        state = self.view.snapshot(time.monotonic())
        series = self.view.series_since(0)
        await ws.send_str(_dumps({"type": "update", "state": state, "series": series,
                                  "full": True}))
        self.clients[ws] = series["seq"]
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    d = json.loads(msg.data)
                    if d.get("type") == "command":
                        out = self.command(d)
                        await ws.send_str(_dumps({"type": "command", "command": out}))
                except (ValueError, AttributeError) as e:
                    await ws.send_str(_dumps({"type": "error", "error": str(e)}))
        finally:
            self.clients.pop(ws, None)
        return ws


def dashboard_role(creds: dict[str, Any] | None, asked: str | None, path: str | None) -> str:
    """The page's role: the credential file's ``hsurf/role``; ``--role viewer`` may narrow it,
    nothing may widen it (ConfigError). Credentials that do not say: ``--role``, else operator.
    Every role but operator only watches."""
    from common.config import ConfigError
    from hsurf.launcher import ROLE_FIELD  # hsurf sim and hsurf access write it

    declared = (creds or {}).get(ROLE_FIELD)
    if declared is None:
        return asked or "operator"
    if not isinstance(declared, str) or not declared:
        raise ConfigError("--zenoh-config", path, f"{ROLE_FIELD} must be a role name")
    if asked is None or asked == declared or asked == "viewer":
        return asked or declared
    raise ConfigError("--role", asked, f"the credentials in {path} are a {declared}'s, "
                                       "and a page cannot have more than its credentials")


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        raise ValueError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--listen {text!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"--listen {text!r}: port {p} is outside 0..65535")
    return host.strip("[]") or "127.0.0.1", p


async def serve_monitor(*, connect: list[str], fleet: str, listen: str = "127.0.0.1:8080",
                        role: str = "operator", zenoh_config: dict[str, Any] | None = None,
                        record: str | None = None, foxglove: str | None = None,
                        datum: tuple[float, float] | None = None,
                        stop: asyncio.Event | None = None, lichtblick: str | None = None,
                        wait_s: float | None = None,
                        zenoh_reload: Any = None) -> int:
    """Run the dashboard until ``stop`` is set (SIGINT/SIGTERM from the CLI); wait for the
    router first (:func:`~hsurf.monitor.router.open_when_up`, at most ``wait_s``)."""
    from hsurf.monitor.router import open_when_up

    host, port = parse_listen(listen)
    keys = Keys(fleet)
    stop = stop or asyncio.Event()
    bus = await open_when_up(connect, zenoh_reload or zenoh_config, who="hsurf monitor",
                             wait_s=wait_s, stop=stop)
    if bus is None:
        return 0  # stopped while waiting for the router
    recorder = None
    rec_task = None
    mon = Monitor(bus, keys, role=role, host=host, port=port)
    try:
        if record or foxglove or lichtblick:
            from hsurf.recording import McapRecorder

            recorder = McapRecorder(bus, keys, record, foxglove=foxglove, datum=datum,
                                    lichtblick=lichtblick)
            await recorder.start_live()
            rec_task = asyncio.create_task(recorder.run())
        await mon.start()
        print(f"hsurf monitor: dashboard on {mon.url} (fleet {fleet!r}, {role}, connected to "
              f"{', '.join(connect)})" + (f"; recording to {record}" if record else "")
              + (f"; Foxglove on ws://{recorder.foxglove_url}" if recorder and foxglove else "")
              + (f"; Lichtblick on {recorder.lichtblick.url}"
                 if recorder and recorder.lichtblick else ""),
              flush=True)
        await stop.wait()
        return 0
    finally:
        await mon.stop()
        if recorder is not None:
            await recorder.aclose()
            if rec_task is not None:
                await asyncio.gather(rec_task, return_exceptions=True)
        await bus.close()
