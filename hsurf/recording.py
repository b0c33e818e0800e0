"""Recording every bus sample of a run to MCAP, playing it back, and figures from a recording.

Recording (:class:`McapRecorder`; ``hsurf record``, ``hsurf sim --record``, ``hsurf monitor
--record``) writes with the ``foxglove-sdk`` MCAP writer, every channel JSON-encoded with a JSON
schema, every topic under ``hsurf/<fleet>/``:

* one channel per bus key, the topic being the key itself (``hsurf/sim/telemetry/floater/
  schedule``), with the message's schema (``hsurf.ScheduleTelemetry``; :mod:`hsurf.schemas`:
  every field described with its unit); MessagePack ``bytes`` fields (acoustic payloads) become
  base64 strings; a key with no known message is kept as ``{"msgpack": <base64>}``
  (``hsurf.Raw``);
* every online/offline change of a node's process on ``hsurf/<fleet>/alive/<node>`` as
  ``{"alive": true|false}`` (``hsurf.Alive``), going offline at the end included when the
  recorder outlives the nodes;
* for Foxglove's panels, on Foxglove's own published JSON schemas (vendored in
  ``hsurf/foxglove_schemas``): ``hsurf/<fleet>/foxglove/map/<node>`` ``foxglove.LocationFix``
  (latitude/longitude from the local x north / y east metres around ``datum``: the one given,
  else the datum of the Floater's first ``telemetry/floater/gps`` fix, else ``DEFAULT_DATUM``;
  heading clockwise from north; the truth in simulation, the Floater's GPS on hardware) and
  ``hsurf/<fleet>/foxglove/scene`` ``foxglove.SceneUpdate`` (frame ``map``, x east, y north: the
  boundary, each agent's range ring and an arrow per vehicle), at most twice a second.

Times: a message's log time, and the timestamp of every Foxglove message, is the Unix time of
its fleet time ``t``: the run's epoch (Unix time of t = 0) plus ``t``; a sample without ``t``
(liveliness, raw) is logged at the fleet's time when it arrived. The epoch is in the file's
``hsurf`` metadata record (``epoch_unix_s``), so Foxglove's timeline, its plots and the ``t``
inside every message agree. ``foxglove=HOST:PORT`` also serves every channel live over the
``foxglove-sdk`` server (subprotocol ``foxglove.sdk.v1``, Foxglove 2.x), ``lichtblick=HOST:PORT``
over ``foxglove.websocket.v1`` (Lichtblick, Foxglove Studio 1.x; :mod:`hsurf.foxglove_ws`).

Replay (:func:`replay`; ``hsurf replay FILE.mcap``) reads a recording with the ``mcap`` package and
puts every recorded bus sample back on a bus, re-encoded as the original MessagePack, with the
recorded spacing (fleet time) divided by ``speed``; liveliness is replayed as tokens; the
Foxglove views are not bus samples and are left out. On a bus of its own (``--listen``, the
default: an embedded router the dashboard connects to) everything is replayed; joined to a live
bus (``--connect``) the keys that would act on live nodes (``operator/command``, ``modem/*/tx/*``,
``vehicle/*/cmd``) are skipped unless ``all_keys``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import functools
import json
import logging
import math
import struct
import time
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack

from common import messages as m
from common.bus import BusClosed, matches
from common.keys import FLOATER, KeyRejected, Keys
from hsurf.schemas import ALIVE_SCHEMA, RAW_SCHEMA, foxglove_schema, json_schema

log = logging.getLogger("hsurf.recording")

# Which message each key carries ("<fleet>" is any one chunk); the first match wins.
KEY_MESSAGES: tuple[tuple[str, type[m.Message]], ...] = (
    ("hsurf/*/modem/*/tx/ping", m.PingRequest),
    ("hsurf/*/modem/*/tx/unicast", m.UnicastRequest),
    ("hsurf/*/modem/*/tx/broadcast", m.BroadcastRequest),
    ("hsurf/*/modem/*/tx/reply", m.ReplyPayload),
    ("hsurf/*/modem/*/tx/poll", m.PollRequest),
    ("hsurf/*/modem/*/rx/range", m.RangeEvent),
    ("hsurf/*/modem/*/rx/ping", m.PingEvent),
    ("hsurf/*/modem/*/rx/unicast", m.UnicastEvent),
    ("hsurf/*/modem/*/rx/broadcast", m.BroadcastEvent),
    ("hsurf/*/modem/*/status", m.ModemStatus),
    ("hsurf/*/vehicle/*/cmd", m.VehicleCommand),
    ("hsurf/*/vehicle/*/state", m.VehicleState),
    ("hsurf/*/sim/truth/*", m.Truth),
    ("hsurf/*/telemetry/floater/schedule", m.ScheduleTelemetry),
    ("hsurf/*/telemetry/floater/mission", m.Mission),
    ("hsurf/*/telemetry/floater/gps", m.GpsFix),
    ("hsurf/*/telemetry/*/controller", m.AgentTelemetry),
    ("hsurf/*/operator/command", m.OperatorCommand),
    ("hsurf/*/operator/ack", m.OperatorAck),
)
ACTING_KEYS = ("hsurf/*/operator/command", "hsurf/*/modem/*/tx/*", "hsurf/*/vehicle/*/cmd")
DEFAULT_DATUM = (43.7, 10.3)  # degrees; on hardware use the Floater's GPS datum
UNIX_FLEET_TIME_S = 1e9  # a fleet time beyond this is Unix time already (hardware, wall clock)
GPS_UERE_M = 2.5  # GPS 1-sigma range error: horizontal sigma ~ HDOP x this
# foxglove.PositionCovarianceType
COV_UNKNOWN, COV_APPROXIMATED, COV_DIAGONAL_KNOWN, COV_KNOWN = 0, 1, 2, 3
LINE_LOOP = 1  # foxglove.LineType
DRAIN_BATCH = 256  # samples recorded between two yields to the event loop
ENTITY_LIFETIME_S = 5.0  # a ring or a vehicle not refreshed for this long leaves the 3D panel


@functools.lru_cache(maxsize=4096)
def message_class(key: str) -> type[m.Message] | None:
    # Cached: a run has a few hundred keys, and matching each sample against the whole table
    # was a third of the recorder's time (it fell behind a lockstep run and held its stop).
    for pattern, cls in KEY_MESSAGES:
        if matches(pattern, key):
            return cls
    return None


def is_alive_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) == 4 and parts[0] == "hsurf" and parts[2] == "alive"


_BYTES_FIELDS: dict[type[m.Message], tuple[str, ...]] = {}


def _bytes_fields(cls: type[m.Message]) -> tuple[str, ...]:
    got = _BYTES_FIELDS.get(cls)  # cached: get_type_hints per sample was a fifth of a recording
    if got is None:
        got = _BYTES_FIELDS[cls] = tuple(
            name for name, hint, _ in m.field_plan(cls) if bytes in (hint, *typing.get_args(hint)))
    return got


def to_json(key: str, payload: bytes) -> tuple[str, dict[str, Any]]:
    """(schema title, JSON-able dict) of a bus sample."""
    name, d, _ = _encode(key, payload)
    return name, d


def _json(d: dict[str, Any]) -> bytes:
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def _encode(key: str, payload: bytes) -> tuple[str, dict[str, Any], bytes]:
    """:func:`to_json` and the JSON bytes the file holds (encoded once: the check that it is
    JSON at all is the encoding)."""
    cls = message_class(key)
    if cls is not None:
        try:
            d = msgpack.unpackb(payload, raw=False)
            if isinstance(d, dict):
                m.from_dict(cls, d, key)  # it is the message it should be
                out = dict(d)
                for name in _bytes_fields(cls):
                    if isinstance(out.get(name), bytes | bytearray):
                        out[name] = base64.b64encode(out[name]).decode()
                return f"hsurf.{cls.__name__}", out, _json(out)
        except (ValueError, TypeError, m.MessageError, msgpack.UnpackException):
            pass
    raw = {"msgpack": base64.b64encode(payload).decode()}
    return "hsurf.Raw", raw, _json(raw)


def from_json(key: str, schema: str, d: dict[str, Any]) -> bytes:
    """The MessagePack payload a recorded sample had."""
    if schema == "hsurf.Raw" or ("msgpack" in d and len(d) == 1):
        return base64.b64decode(d["msgpack"])
    cls = message_class(key)
    out = dict(d)
    if cls is not None:
        for name in _bytes_fields(cls):
            if isinstance(out.get(name), str):
                out[name] = base64.b64decode(out[name])
    return msgpack.packb(out, use_bin_type=True)


def stamp(unix_s: float) -> dict[str, int]:
    """A Foxglove ``time`` / ``duration`` ({sec, nsec}) from seconds."""
    ns = round(unix_s * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


# ---------------------------------------------------------------------------------- recording


class McapRecorder:
    """Every sample of one fleet (and its liveliness) to an MCAP file and/or live Foxglove
    servers. ``await run()`` until ``close()``.

    ``epoch``: Unix time of the fleet's t = 0 (``hsurf sim`` and in-process runs know it). Without
    it, a fleet time beyond 1e9 s is taken as Unix time already (hardware), else the epoch is the
    wall time of the first timed sample minus its ``t`` (a recorder joining a simulation).
    ``clock``: the fleet's clock, for the log time of samples that carry no ``t``; without it,
    the newest ``t`` seen."""

    queue_size = 100_000  # samples waiting to be recorded; beyond, the oldest are dropped

    def __init__(self, bus: Any, keys: Keys, path: str | Path | None, *,
                 foxglove: str | None = None, lichtblick: str | None = None,
                 datum: tuple[float, float] | None = None, epoch: float | None = None,
                 clock: Any = None, scene_hz: float = 2.0,
                 chunk_bytes: int = 256 * 1024) -> None:
        import foxglove as fg

        from common.protocols.nmea_gps import LocalTangentPlane

        self.bus, self.keys = bus, keys
        self.path = None if path is None else Path(path)
        self.ctx = fg.Context()
        self._fg = fg
        self.writer = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Small chunks: a recorder that loses power keeps all but its last chunk.
            opts = fg.mcap.MCAPWriteOptions(chunk_size=chunk_bytes, compression_threads=0)
            self.writer = fg.open_mcap(str(self.path), allow_overwrite=True, context=self.ctx,
                                       writer_options=opts)
        self.server = None
        self.foxglove_url = ""
        if foxglove:
            host, _, port = foxglove.rpartition(":")
            self.server = fg.start_server(name=f"hsurf {keys.fleet}", host=host or "127.0.0.1",
                                          port=int(port), context=self.ctx)
            self.foxglove_url = f"{host or '127.0.0.1'}:{self.server.port}"
        self.lichtblick: Any = None
        self._lichtblick_addr = lichtblick
        self.epoch = epoch
        self.epoch_source = "given" if epoch is not None else ""
        self.clock = clock
        self.plane = LocalTangentPlane(*(datum or DEFAULT_DATUM))
        self._datum_given = datum is not None
        self.scene_dt_ns = int(1e9 / scene_hz)
        self._channels: dict[str, Any] = {}
        self._schemas: dict[str, dict[str, Any]] = {}
        self._last_scene = 0
        self.counts: dict[str, int] = {}
        self.refused: dict[str, int] = {}  # samples not recorded, by reason (KeyRejected)
        self._subs: list[Any] = []
        self._closed = False
        self._t_newest: float | None = None
        # What the scene draws: newest truth, ranges, mission shape, the Floater's position.
        self._truth: dict[str, m.Truth] = {}
        self._ranges: dict[str, float] = {}
        self._shape: str | None = None
        self._floater_xy: tuple[float, float] | None = None
        self._alive: dict[str, bool] = {}
        self._alive_changed = asyncio.Event()

    # -- times ---------------------------------------------------------------------------------
    def _fleet_t(self, d: dict[str, Any]) -> float | None:
        t = d.get("t")
        if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
            if self.epoch is None:
                self.epoch = 0.0 if t > UNIX_FLEET_TIME_S else time.time() - t
                self.epoch_source = ("fleet time is Unix time" if t > UNIX_FLEET_TIME_S
                                     else "wall time of the first sample minus its t")
            if self._t_newest is None or t > self._t_newest:
                self._t_newest = float(t)
            return float(t)
        return None

    def _now_ns(self) -> int:
        """Log time of a sample with no ``t``: the fleet's time now, as Unix time."""
        if self.epoch is None:
            return time.time_ns()
        if self.clock is not None:
            return self._unix_ns(self.clock.now())
        if self._t_newest is not None:
            return self._unix_ns(self._t_newest)
        return time.time_ns()

    def _unix_ns(self, t: float) -> int:
        return max(0, round(((self.epoch or 0.0) + t) * 1e9))

    def unix(self, t: float) -> float:
        """Unix time of fleet time ``t``."""
        return (self.epoch or 0.0) + t

    # -- writing -------------------------------------------------------------------------------
    def _log(self, topic: str, schema: dict[str, Any], d: dict[str, Any], ns: int,
             data: bytes | None = None) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            sch = fg.Schema(name=schema["title"], encoding="jsonschema",
                            data=json.dumps(schema).encode())
            ch = fg.Channel(topic, schema=sch, message_encoding="json", context=self.ctx)
            self._channels[topic] = ch
            self._schemas[topic] = schema
            if self.lichtblick is not None:
                self.lichtblick.advertise(topic, schema)
        if data is None:
            data = json.dumps(d, separators=(",", ":")).encode()
        ch.log(data, log_time=ns)
        if self.lichtblick is not None:
            self.lichtblick.publish(topic, data, ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _refuse(self, key: str) -> bool:
        """True (and counted in ``refused``) for a key this fleet's recording must not hold: a
        wildcard or another fleet's (a forged sample, :meth:`common.keys.Keys.expect`)."""
        try:
            self.keys.expect(key)
        except KeyRejected as e:
            self.refused[e.reason] = self.refused.get(e.reason, 0) + 1
            return True
        return False

    def record(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        if self._closed or self._refuse(key):
            return
        name, d, data = _encode(key, payload)
        cls = message_class(key)
        schema = json_schema(cls) if name != "hsurf.Raw" and cls is not None else RAW_SCHEMA
        t = self._fleet_t(d) if name != "hsurf.Raw" else None
        ns = log_time_ns or (self._unix_ns(t) if t is not None else self._now_ns())
        self._log(key, schema, d, ns, data)
        self._map(key, name, d, t)

    def record_alive(self, key: str, up: bool, log_time_ns: int | None = None) -> None:
        if self._closed or self._refuse(key):
            return
        self._alive[key] = up
        self._alive_changed.set()
        self._log(key, ALIVE_SCHEMA, {"alive": up}, log_time_ns or self._now_ns())

    def online(self) -> list[str]:
        """Liveliness keys online at the newest recorded change."""
        return sorted(k for k, up in self._alive.items() if up)

    async def wait_offline(self, timeout_s: float) -> list[str]:
        """Until every node seen online has gone offline (the end of a run), at most
        ``timeout_s``; the keys still online."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while self.online() and (left := end - loop.time()) > 0:
            self._alive_changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._alive_changed.wait(), left)
        return self.online()

    # -- Foxglove map and scene ----------------------------------------------------------------
    def _map(self, key: str, name: str, d: dict[str, Any], t: float | None) -> None:
        if t is None:
            return
        if name == "hsurf.Truth":
            node = key.rsplit("/", 1)[-1]
            tr = m.from_dict(m.Truth, d, key)
            self._truth[node] = tr
            if node == FLOATER:
                self._floater_xy = (tr.x, tr.y)
            lat, lon = self.plane.to_latlon(tr.x, tr.y)
            # Simulation truth is exact: a known, zero covariance.
            self._fix(node, t, lat, lon, tr.psi, [0.0] * 9, COV_KNOWN)
        elif name == "hsurf.ScheduleTelemetry":
            for k, e in d.get("agents", {}).items():
                if isinstance(e, dict) and e.get("range_m") is not None:
                    self._ranges[f"agent{k}"] = float(e["range_m"])
        elif name == "hsurf.Mission":
            self._shape = d.get("shape")
        elif name == "hsurf.GpsFix":
            self._gps(m.from_dict(m.GpsFix, d, key), t)
            return
        else:
            return
        ns = self._unix_ns(t)
        if ns - self._last_scene >= self.scene_dt_ns or ns < self._last_scene:  # or time went back
            self._last_scene = ns
            self._scene_update(t)

    def _gps(self, fix: m.GpsFix, t: float) -> None:
        if fix.lat is None or fix.lon is None:
            return
        if not self._datum_given:
            # The GPS driver's own datum, near enough: one fix and its local x/y.
            from common.protocols.nmea_gps import LocalTangentPlane

            lat = fix.lat - fix.x / 111_320.0
            lon = fix.lon - fix.y / (111_320.0 * math.cos(math.radians(lat)))
            self.plane = LocalTangentPlane(lat, lon)
            self._datum_given = True
        if fix.source != "serial":
            return  # in simulation the Floater's fix on the map is its truth
        self._floater_xy = (fix.x, fix.y)
        if fix.hdop is not None:
            var = (fix.hdop * GPS_UERE_M) ** 2
            cov, kind = [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 4 * var], COV_APPROXIMATED
        else:
            cov, kind = [0.0] * 9, COV_UNKNOWN
        self._fix(FLOATER, t, fix.lat, fix.lon, fix.course_rad, cov, kind)

    def _fix(self, node: str, t: float, lat: float, lon: float, heading: float | None,
             cov: list[float], cov_type: int) -> None:
        d: dict[str, Any] = {
            "timestamp": stamp(self.unix(t)), "frame_id": node, "latitude": lat,
            "longitude": lon, "altitude": 0.0, "position_covariance": cov,
            "position_covariance_type": cov_type}
        if heading is not None:
            d["heading"] = heading % (2 * math.pi)  # clockwise from north, as ours
        self._log(self.keys.foxglove_map(node), foxglove_schema("LocationFix"), d,
                  self._unix_ns(t))

    def _scene_update(self, t: float) -> None:
        from common.shapes import ShapeError, parse_shape

        ts = stamp(self.unix(t))
        fx, fy = self._floater_xy or (0.0, 0.0)
        identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}

        def color(r: float, g: float, b: float, a: float) -> dict[str, float]:
            return {"r": r, "g": g, "b": b, "a": a}

        def entity(eid: str, lifetime_s: float, what: str, **prims: list[Any]) -> dict[str, Any]:
            e: dict[str, Any] = {
                "timestamp": ts, "frame_id": "map", "id": eid, "lifetime": stamp(lifetime_s),
                "frame_locked": False, "metadata": [{"key": "what", "value": what}]}
            for k in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                      "models"):
                e[k] = prims.get(k, [])
            return e

        def loop(xs: Any, ys: Any, col: dict[str, float], width: float) -> dict[str, Any]:
            # x north, y east -> the map frame's ENU (x east, y north)
            return {"type": LINE_LOOP, "pose": identity, "thickness": width,
                    "scale_invariant": False,
                    "points": [{"x": fy + float(y), "y": fx + float(x), "z": 0.0}
                               for x, y in zip(xs, ys, strict=True)],
                    "color": col, "colors": [], "indices": []}

        entities = []
        if self._shape:
            with contextlib.suppress(ShapeError):
                xs, ys = parse_shape(self._shape).outline(120)
                entities.append(entity("boundary", 0.0, f"boundary {self._shape}", lines=[
                    loop(xs, ys, color(1.0, 1.0, 1.0, 0.8), 0.3)]))
        th = [2 * math.pi * i / 90 for i in range(90)]
        for node, r in self._ranges.items():
            entities.append(entity(f"ring/{node}", ENTITY_LIFETIME_S,
                                   f"range ring of {node}, {r:.1f} m", lines=[loop(
                                       [r * math.cos(a) for a in th], [r * math.sin(a) for a in th],
                                       color(0.2, 0.6, 1.0, 0.5), 0.15)]))
        for node, tr in self._truth.items():
            yaw = math.pi / 2 - tr.psi  # compass heading -> ENU yaw
            pose = {"position": {"x": tr.y, "y": tr.x, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2),
                                    "w": math.cos(yaw / 2)}}
            entities.append(entity(f"vehicle/{node}", ENTITY_LIFETIME_S, f"{node} (truth)", arrows=[
                {"pose": pose, "shaft_length": 1.5, "shaft_diameter": 0.3, "head_length": 0.8,
                 "head_diameter": 0.7,
                 "color": color(1.0, 0.8 if node == FLOATER else 0.3, 0.1, 1.0)}]))
        self._log(self.keys.foxglove_scene(), foxglove_schema("SceneUpdate"),
                  {"deletions": [], "entities": entities}, self._unix_ns(t))

    # -- life cycle ----------------------------------------------------------------------------
    async def start_live(self) -> None:
        """Start the ``foxglove.websocket.v1`` server (``lichtblick=HOST:PORT``), if asked."""
        if self._lichtblick_addr and self.lichtblick is None:
            from hsurf.foxglove_ws import parse_host_port, serve_v1

            host, port = parse_host_port(self._lichtblick_addr)
            self.lichtblick = await serve_v1(host, port, name=f"hsurf {self.keys.fleet}")
            for topic, schema in self._schemas.items():
                self.lichtblick.advertise(topic, schema)

    async def run(self) -> None:
        await self.start_live()
        sub = self.bus.subscribe(self.keys.fleet_all(), maxsize=self.queue_size)
        self._subs.append(sub)
        tasks = [asyncio.create_task(self._drain(sub))]
        if hasattr(self.bus, "subscribe_alive"):
            alive = self.bus.subscribe_alive(self.keys.alive("*"))
            self._subs.append(alive)
            tasks.append(asyncio.create_task(self._drain(alive, alive=True)))
        try:
            await asyncio.gather(*tasks)
        finally:
            for t in tasks:
                t.cancel()

    async def _drain(self, sub: Any, alive: bool = False) -> None:
        try:
            while True:
                s = await sub.get_timeout(None)
                n = 0
                while s is not None:
                    if alive:
                        self.record_alive(s.key, s.payload == b"+")
                    else:
                        self.record(s.key, s.payload)
                    n += 1
                    if n % DRAIN_BATCH == 0:
                        # A queue that a fast run keeps full must not hold the loop: the stop
                        # signal, the live servers and the supervision run between batches.
                        await asyncio.sleep(0)
                    s = sub.get_nowait()
        except (BusClosed, StopAsyncIteration):
            return

    @property
    def dropped(self) -> int:
        """Samples the bus dropped because the recorder's queue was full (it fell behind)."""
        return sum(getattr(sub, "dropped", 0) for sub in self._subs)

    def close(self) -> None:
        """Stop listening, record what already arrived, finish the file (idempotent)."""
        if self._closed:
            return
        for sub in self._subs:
            while (s := sub.get_nowait()) is not None:
                if s.payload in (b"+", b"-") and is_alive_key(s.key):
                    self.record_alive(s.key, s.payload == b"+")
                else:
                    self.record(s.key, s.payload)
            sub.close()
        self._closed = True
        if self.writer is not None:
            self.writer.write_metadata("hsurf", {
                "fleet": self.keys.fleet,
                "epoch_unix_s": "" if self.epoch is None else f"{self.epoch:.6f}",
                "epoch_source": self.epoch_source,
                "time": "log times and Foxglove message timestamps are epoch_unix_s + the "
                        "fleet time t of each message (t: simulated s, or Unix s on hardware)",
                "datum": f"{self.plane.lat0:.7f},{self.plane.lon0:.7f}",
                "dropped_samples": str(self.dropped)})
            self.writer.close()
        if self.server is not None:
            self.server.stop()
        if self.lichtblick is not None:
            self.lichtblick.close()

    async def aclose(self) -> None:
        """:meth:`close`, then wait until the live ``foxglove.websocket.v1`` server is down."""
        self.close()
        if self.lichtblick is not None:
            await self.lichtblick.aclose()


# ---------------------------------------------------------------------------------- reading


@dataclasses.dataclass(frozen=True)
class Recorded:
    topic: str
    schema: str
    log_time_ns: int
    data: dict[str, Any]


def read_mcap(path: str | Path, topics: Callable[[str], bool] | None = None) -> Iterator[Recorded]:
    """Every JSON message of a recording in log-time order (``mcap`` package).

    A file whose recorder died before finishing it (no summary) is read front to back, in file
    order, up to its last complete chunk."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader

    def keep(schema: Any, channel: Any, msg: Any) -> Recorded | None:
        if channel.message_encoding != "json":
            return None
        if topics is not None and not topics(channel.topic):
            return None
        return Recorded(channel.topic, schema.name if schema else "", msg.log_time,
                        json.loads(msg.data))

    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            finished = reader.get_summary() is not None
        except (McapError, EOFError, struct.error, ValueError):
            finished = False
        if finished:
            for schema, channel, msg in reader.iter_messages(log_time_order=True):
                if (r := keep(schema, channel, msg)) is not None:
                    yield r
            return
        f.seek(0)
        try:
            for schema, channel, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                if (r := keep(schema, channel, msg)) is not None:
                    yield r
        except (McapError, EOFError, struct.error, ValueError) as e:
            log.warning("%s: unfinished recording, read up to its last complete record (%s)",
                        path, e)


def mcap_topics(path: str | Path) -> dict[str, tuple[str, str, int]]:
    """``topic -> (message encoding, schema name, message count)`` of a recording."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = summary.statistics.channel_message_counts
        out = {}
        for cid, ch in summary.channels.items():
            sch = summary.schemas.get(ch.schema_id)
            out[ch.topic] = (ch.message_encoding, sch.name if sch else "", counts.get(cid, 0))
        return out


# ---------------------------------------------------------------------------------- replay


async def replay(bus: Any, path: str | Path, *, speed: float = 1.0, all_keys: bool = True,
                 progress: Callable[[int], None] | None = None,
                 stop: asyncio.Event | None = None) -> int:
    """Put every recorded sample of ``path`` on ``bus``, paced by the recorded log times divided
    by ``speed`` (``inf``: as fast as possible; the log times are the fleet's time, so ``speed``
    1 replays a simulation at its simulated pace); returns how many samples were put."""
    if not speed > 0:
        raise ValueError(f"replay speed {speed!r}: must be > 0")
    tokens: dict[str, Any] = {}
    n = 0
    t0_log: int | None = None
    t0_wall = time.monotonic()
    try:
        for rec in read_mcap(path, lambda t: t.startswith("hsurf/")):
            if stop is not None and stop.is_set():
                break
            if rec.schema.startswith("foxglove."):
                continue  # a view drawn from the samples, not a bus sample
            if t0_log is None:
                t0_log = rec.log_time_ns
            if math.isfinite(speed):
                due = t0_wall + (rec.log_time_ns - t0_log) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)  # pacing the replay, not a synchronisation
            if rec.schema == "hsurf.Alive" or is_alive_key(rec.topic):
                if not hasattr(bus, "declare_alive"):
                    continue
                if rec.data.get("alive") and rec.topic not in tokens:
                    tokens[rec.topic] = bus.declare_alive(rec.topic)
                elif not rec.data.get("alive") and rec.topic in tokens:
                    tokens.pop(rec.topic).undeclare()
                continue
            if not all_keys and any(matches(p, rec.topic) for p in ACTING_KEYS):
                continue
            bus.put(rec.topic, from_json(rec.topic, rec.schema, rec.data))
            n += 1
            if progress is not None and n % 500 == 0:
                progress(n)
    finally:
        for tok in tokens.values():
            tok.undeclare()
    return n


# ---------------------------------------------------------------------------------- figures


def range_error_figure(path: str | Path, out: str | Path) -> Path:
    """Per agent over time: the Floater's measured range, the true range and the range error
    ``r - R_d(theta)`` (truth, simulation only), from a recording; written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.shapes import parse_shape

    meas: dict[str, list[tuple[float, float]]] = {}
    truth: dict[str, list[tuple[float, float, float]]] = {}
    shape_spec = None
    for rec in read_mcap(path):
        topic = rec.topic
        if topic.endswith("/telemetry/floater/schedule"):
            t = float(rec.data["t"])
            for k, e in rec.data.get("agents", {}).items():
                if e.get("range_m") is not None and e.get("age_s") is not None:
                    pts = meas.setdefault(f"agent{k}", [])
                    tm = t - float(e["age_s"])
                    if not pts or tm > pts[-1][0] + 1e-6:
                        pts.append((tm, float(e["range_m"])))
        elif topic.endswith("/telemetry/floater/mission") and shape_spec is None:
            shape_spec = rec.data.get("shape")
        elif "/sim/truth/" in topic:
            truth.setdefault(topic.rsplit("/", 1)[-1], []).append(
                (float(rec.data["t"]), float(rec.data["x"]), float(rec.data["y"])))
    agents = sorted(set(meas) | {n for n in truth if n != FLOATER},
                    key=lambda n: (len(n), n))
    if not agents:
        raise ValueError(f"{path}: no agent ranges or truth recorded")
    shape = parse_shape(shape_spec) if shape_spec else None
    fl = truth.get(FLOATER, [])
    fig, axes = plt.subplots(len(agents), 2, figsize=(11, 2.6 * len(agents)), squeeze=False)
    for row, node in zip(axes, agents, strict=True):
        ax_r, ax_e = row
        if node in meas:
            tt, rr = zip(*meas[node], strict=True)
            ax_r.plot(tt, rr, ".", ms=2, label="measured by the Floater")
        tr = truth.get(node, [])
        if tr:
            fxy = {round(t, 1): (x, y) for t, x, y in fl}
            ts, rs, es = [], [], []
            for t, x, y in tr:
                fx, fy = fxy.get(round(t, 1), (0.0, 0.0))
                dx, dy = x - fx, y - fy
                r = math.hypot(dx, dy)
                ts.append(t)
                rs.append(r)
                if shape is not None:
                    es.append(r - shape.r_d(math.atan2(dy, dx) % (2 * math.pi)))
            ax_r.plot(ts, rs, "-", lw=0.8, label="true")
            if es:
                ax_e.plot(ts, es, "-", lw=0.8, color="C3")
                ax_e.axhline(0.0, color="k", lw=0.5)
        ax_r.set_ylabel(f"{node}\nrange (m)")
        ax_e.set_ylabel("r - R_d(theta) (m)")
        ax_r.legend(loc="lower right", fontsize=7)
        ax_r.grid(alpha=0.3)
        ax_e.grid(alpha=0.3)
    axes[-1][0].set_xlabel("t (s)")
    axes[-1][1].set_xlabel("t (s)")
    fig.suptitle(f"Range and range error per agent ({Path(path).name}"
                 + (f", boundary {shape_spec}" if shape_spec else "") + ")")
    fig.tight_layout()
    outp = Path(out)
    outp.parent.mkdir(parents=True, exist_ok=True)
    from common.files import save_with

    try:  # whole or not at all
        save_with(outp, lambda tmp: fig.savefig(tmp, dpi=110,
                                                format=outp.suffix.lstrip(".") or "png"))
    finally:
        plt.close(fig)
    return outp


__all__ = ["ACTING_KEYS", "KEY_MESSAGES", "McapRecorder", "Recorded", "from_json", "json_schema",
           "mcap_topics", "message_class", "range_error_figure", "read_mcap", "replay", "to_json"]
