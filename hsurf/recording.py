"""Recording every bus sample of a run to MCAP, playing it back, and figures from a recording.

Recording (:class:`McapRecorder`; ``hsurf record``, ``hsurf sim --record``, ``hsurf monitor
--record``) writes with the ``foxglove-sdk`` MCAP writer:

* one channel per bus key, the topic being the key itself (``hsurf/sim/telemetry/floater/
  schedule``), JSON-encoded with a JSON schema named after the message (``hsurf.ScheduleTelemetry``,
  schemas from :func:`json_schema`); MessagePack ``bytes`` fields (acoustic payloads) become
  base64 strings (``contentEncoding: base64``); a key with no known message is kept as
  ``{"msgpack": <base64>}`` (schema ``hsurf.Raw``);
* liveliness changes on ``hsurf/<fleet>/alive/<node>`` as ``{"alive": true|false}``
  (schema ``hsurf.Alive``);
* the map for Foxglove's panels: ``/map/<node>`` ``foxglove.LocationFix`` (latitude/longitude
  from the local x north / y east metres around ``datum``: the one given, else the datum of the
  Floater's first ``telemetry/floater/gps`` fix, else ``DEFAULT_DATUM``; heading clockwise from
  north) and ``/scene`` ``foxglove.SceneUpdate`` (frame ``map``, x east,
  y north: the boundary, each agent's range ring and an arrow per vehicle), at most twice a second.

The log time of each message is the wall time it was received (Unix nanoseconds); the ``t`` inside
is the fleet's time. ``foxglove=HOST:PORT`` also serves the same channels live to Foxglove over
its WebSocket protocol (subprotocol ``foxglove.sdk.v1``).

Replay (:func:`replay`; ``hsurf replay FILE.mcap``) reads a recording with the ``mcap`` package and
puts every recorded bus sample back on a bus, re-encoded as the original MessagePack, with the
recorded spacing divided by ``speed``; liveliness is replayed as tokens. On a bus of its own
(``--listen``, the default: an embedded router the dashboard connects to) everything is replayed;
joined to a live bus (``--connect``) the keys that would act on live nodes (``operator/command``,
``modem/*/tx/*``, ``vehicle/*/cmd``) are skipped unless ``all_keys``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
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
from common.keys import FLOATER, Keys

log = logging.getLogger("hsurf.recording")

# Which message each key carries ("<fleet>" is any one chunk); the first match wins.
KEY_MESSAGES: tuple[tuple[str, type[m.Message]], ...] = (
    ("hsurf/*/modem/*/tx/ping", m.PingRequest),
    ("hsurf/*/modem/*/tx/unicast", m.UnicastRequest),
    ("hsurf/*/modem/*/tx/broadcast", m.BroadcastRequest),
    ("hsurf/*/modem/*/tx/reply", m.ReplyPayload),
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
RAW_SCHEMA = {"type": "object", "title": "hsurf.Raw",
              "description": "A bus sample of no known message: its MessagePack bytes",
              "properties": {"msgpack": {"type": "string", "contentEncoding": "base64"}},
              "required": ["msgpack"]}
ALIVE_SCHEMA = {"type": "object", "title": "hsurf.Alive",
                "description": "A liveliness token appeared (true) or vanished (false)",
                "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
DEFAULT_DATUM = (43.7, 10.3)  # degrees; on hardware use the Floater's GPS datum


def message_class(key: str) -> type[m.Message] | None:
    for pattern, cls in KEY_MESSAGES:
        if matches(pattern, key):
            return cls
    return None


def is_alive_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) == 4 and parts[0] == "hsurf" and parts[2] == "alive"


def _json_type(hint: Any) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if args and origin is not dict and origin is not list:
        return _json_type(args[0])
    if hint is float:
        return {"type": "number"}
    if hint is int:
        return {"type": "integer"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if hint is dict or origin is dict:
        return {"type": "object"}
    if hint is list or origin is list:
        return {"type": "array"}
    return {}


def json_schema(cls: type[m.Message]) -> dict[str, Any]:
    """JSON schema of a bus message (optional fields are absent rather than null)."""
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    required = []
    for f in dataclasses.fields(cls):
        props[f.name] = _json_type(hints[f.name])
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
    return {"type": "object", "title": f"hsurf.{cls.__name__}", "description": doc,
            "properties": props, "required": required}


def _bytes_fields(cls: type[m.Message]) -> tuple[str, ...]:
    hints = typing.get_type_hints(cls)
    return tuple(f.name for f in dataclasses.fields(cls)
                 if bytes in (hints[f.name], *typing.get_args(hints[f.name])))


def to_json(key: str, payload: bytes) -> tuple[str, dict[str, Any]]:
    """(schema title, JSON-able dict) of a bus sample."""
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
                json.dumps(out, allow_nan=False)
                return f"hsurf.{cls.__name__}", out
        except (ValueError, TypeError, m.MessageError, msgpack.UnpackException):
            pass
    return "hsurf.Raw", {"msgpack": base64.b64encode(payload).decode()}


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


# ---------------------------------------------------------------------------------- recording


class McapRecorder:
    """Every sample of one fleet (and its liveliness) to an MCAP file and/or a live Foxglove
    server. ``await run()`` until ``close()``."""

    def __init__(self, bus: Any, keys: Keys, path: str | Path | None, *,
                 foxglove: str | None = None, datum: tuple[float, float] | None = None,
                 scene_hz: float = 2.0, chunk_bytes: int = 256 * 1024) -> None:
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
        self.plane = LocalTangentPlane(*(datum or DEFAULT_DATUM))
        self._datum_given = datum is not None
        self.scene_dt_ns = int(1e9 / scene_hz)
        self._channels: dict[str, Any] = {}
        self._fixes: dict[str, Any] = {}
        self._scene: Any = None
        self._last_scene = 0
        self.counts: dict[str, int] = {}
        self._subs: list[Any] = []
        self._closed = False
        # What the scene draws: newest truth, ranges, mission shape.
        self._truth: dict[str, m.Truth] = {}
        self._ranges: dict[str, float] = {}
        self._shape: str | None = None

    def _channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            sch = fg.Schema(name=schema_name, encoding="jsonschema",
                            data=json.dumps(schema).encode())
            ch = fg.Channel(topic, schema=sch, message_encoding="json", context=self.ctx)
            self._channels[topic] = ch
        return ch

    def record(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        if self._closed:
            return
        ns = log_time_ns or time.time_ns()
        name, d = to_json(key, payload)
        cls = message_class(key)
        schema = json_schema(cls) if name != "hsurf.Raw" and cls is not None else RAW_SCHEMA
        self._channel(key, name, schema).log(json.dumps(d).encode(), log_time=ns)
        self.counts[key] = self.counts.get(key, 0) + 1
        self._map(key, name, d, ns)

    def record_alive(self, key: str, up: bool, log_time_ns: int | None = None) -> None:
        if self._closed:
            return
        self._channel(key, "hsurf.Alive", ALIVE_SCHEMA).log(
            json.dumps({"alive": up}).encode(), log_time=log_time_ns or time.time_ns())
        self.counts[key] = self.counts.get(key, 0) + 1

    # -- Foxglove map and scene ----------------------------------------------------------------
    def _map(self, key: str, name: str, d: dict[str, Any], ns: int) -> None:
        if name == "hsurf.Truth":
            node = key.rsplit("/", 1)[-1]
            tr = m.from_dict(m.Truth, d, key)
            self._truth[node] = tr
            self._fix(node, tr, ns)
        elif name == "hsurf.ScheduleTelemetry":
            for k, e in d.get("agents", {}).items():
                if isinstance(e, dict) and e.get("range_m") is not None:
                    self._ranges[f"agent{k}"] = float(e["range_m"])
        elif name == "hsurf.Mission":
            self._shape = d.get("shape")
        elif name == "hsurf.GpsFix":
            if not self._datum_given and d.get("lat") is not None and d.get("lon") is not None:
                # The GPS driver's own datum, near enough: one fix and its local x/y.
                from common.protocols.nmea_gps import LocalTangentPlane

                lat = float(d["lat"]) - float(d["x"]) / 111_320.0
                lon = float(d["lon"]) - float(d["y"]) / (111_320.0 * math.cos(math.radians(lat)))
                self.plane = LocalTangentPlane(lat, lon)
                self._datum_given = True
            return
        else:
            return
        if ns - self._last_scene >= self.scene_dt_ns:
            self._last_scene = ns
            self._scene_update(ns)

    def _fix(self, node: str, tr: m.Truth, ns: int) -> None:
        from foxglove.channels import LocationFixChannel
        from foxglove.messages import LocationFix, Timestamp

        ch = self._fixes.get(node)
        if ch is None:
            ch = LocationFixChannel(f"/map/{node}", context=self.ctx)
            self._fixes[node] = ch
        lat, lon = self.plane.to_latlon(tr.x, tr.y)
        sec = math.floor(tr.t)
        ch.log(LocationFix(timestamp=Timestamp(sec=max(0, sec), nsec=int((tr.t - sec) * 1e9)),
                           frame_id=node, latitude=lat, longitude=lon, altitude=0.0,
                           heading=tr.psi % (2 * math.pi)), log_time=ns)

    def _scene_update(self, ns: int) -> None:
        from foxglove.channels import SceneUpdateChannel
        from foxglove.messages import (
            ArrowPrimitive,
            Color,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            Vector3,
        )

        from common.shapes import ShapeError, parse_shape

        if self._scene is None:
            self._scene = SceneUpdateChannel("/scene", context=self.ctx)
        fx, fy = 0.0, 0.0
        if FLOATER in self._truth:
            fx, fy = self._truth[FLOATER].x, self._truth[FLOATER].y

        def pt(x: float, y: float) -> Point3:  # x north, y east -> ENU (x east, y north)
            return Point3(x=y, y=x, z=0.0)

        def loop(xs: Any, ys: Any, color: Color, eid: str, width: float) -> SceneEntity:
            return SceneEntity(id=eid, frame_id="map", lines=[LinePrimitive(
                type=LinePrimitiveLineType.LineLoop, thickness=width, color=color,
                points=[pt(fx + x, fy + y) for x, y in zip(xs, ys, strict=True)])])

        entities = []
        if self._shape:
            with contextlib.suppress(ShapeError):
                xs, ys = parse_shape(self._shape).outline(120)
                entities.append(loop(xs, ys, Color(r=1.0, g=1.0, b=1.0, a=0.8), "boundary", 0.3))
        for node, r in self._ranges.items():
            th = [2 * math.pi * i / 90 for i in range(90)]
            entities.append(loop([r * math.cos(a) for a in th], [r * math.sin(a) for a in th],
                                 Color(r=0.2, g=0.6, b=1.0, a=0.5), f"ring/{node}", 0.15))
        for node, tr in self._truth.items():
            yaw = math.pi / 2 - tr.psi  # compass heading -> ENU yaw
            entities.append(SceneEntity(id=f"vehicle/{node}", frame_id="map", arrows=[
                ArrowPrimitive(pose=Pose(position=Vector3(x=tr.y, y=tr.x, z=0.0),
                                         orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2),
                                                                w=math.cos(yaw / 2))),
                               shaft_length=1.5, shaft_diameter=0.3, head_length=0.8,
                               head_diameter=0.7,
                               color=Color(r=1.0, g=0.8 if node == FLOATER else 0.3, b=0.1,
                                           a=1.0))]))
        self._scene.log(SceneUpdate(entities=entities), log_time=ns)

    # -- life cycle ----------------------------------------------------------------------------
    async def run(self) -> None:
        sub = self.bus.subscribe(self.keys.fleet_all(), maxsize=100_000)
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
                while s is not None:
                    if alive:
                        self.record_alive(s.key, s.payload == b"+")
                    else:
                        self.record(s.key, s.payload)
                    s = sub.get_nowait()
        except (BusClosed, StopAsyncIteration):
            return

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
            self.writer.close()
        if self.server is not None:
            self.server.stop()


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
    by ``speed`` (``inf``: as fast as possible); returns how many samples were put."""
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
    fig.savefig(outp, dpi=110)
    plt.close(fig)
    return outp


__all__ = ["ACTING_KEYS", "KEY_MESSAGES", "McapRecorder", "Recorded", "from_json", "json_schema",
           "mcap_topics", "message_class", "range_error_figure", "read_mcap", "replay", "to_json"]
