"""Every bus message, defined once: MessagePack maps with SI units.

Metres, seconds, radians, newtons; headings are compass headings (clockwise from north); x is
north, y east. Every sample carries its time ``t`` (simulated seconds, or Unix time on hardware).
Node fields (``dst``, ``src``, ``peer``) are node names (``floater``, ``agent3``); the serial
drivers map them to modem addresses.

``decode(cls, data, where)`` validates field presence and types and raises :class:`MessageError`
naming the message, the field and where it came from; services count and drop such samples.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack

M = TypeVar("M", bound="Message")


class MessageError(ValueError):
    """A bus payload that is not the message it should be."""


@dataclass(frozen=True, slots=True)
class Message:
    kind: ClassVar[str] = "message"

    def to_dict(self) -> dict[str, Any]:
        names, values = _getter(type(self))
        # optional fields are absent rather than nil
        return {n: v for n, v in zip(names, values(self), strict=True) if v is not None}

    def encode(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    def canonical(self) -> bool:
        """True when ``decode(type(self), self.encode())`` would give back exactly this object:
        every field already of the type decoding makes (a finite ``float``, an ``int`` that
        MessagePack holds, ``bool``, ``str``, ``bytes``; ``None`` only where that is the
        default), and no mutable field (maps, lists). The in-process bus then hands the object
        itself to subscribers (:func:`take`) instead of encoding and decoding it."""
        return _canon_check(type(self))(self)


_PLAN: dict[type, list[tuple[str, Any, bool]]] = {}


def _plan(cls: type) -> list[tuple[str, Any, bool]]:
    """(name, type hint, required) of each field, computed once per message class."""
    p = _PLAN.get(cls)
    if p is None:
        hints = typing.get_type_hints(cls)
        p = [
            (f.name, hints[f.name],
             f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
            for f in dataclasses.fields(cls)
        ]
        _PLAN[cls] = p
    return p


field_plan = _plan  # public name: the recorder reads the fields' hints from the same cache

_GETTERS: dict[type, tuple[tuple[str, ...], Any]] = {}


def _getter(cls: type) -> tuple[tuple[str, ...], Any]:
    """Field names and one ``attrgetter`` of all of them, per message class (encode hot path)."""
    g = _GETTERS.get(cls)
    if g is None:
        import operator

        names = tuple(name for name, _h, _r in _plan(cls))
        get = operator.attrgetter(*names)
        g = (names, get if len(names) > 1 else (lambda o, get=get: (get(o),)))
        _GETTERS[cls] = g
    return g


_SCALARS = {float: (int, float), int: (int,), bool: (bool,), str: (str,), bytes: (bytes,)}


def _check(cls: type[Message], name: str, hint: Any, v: Any, where: str) -> Any:
    # Fast path: the value already has the declared scalar type.
    ok = _SCALARS.get(hint)
    if ok is not None and type(v) in ok and (hint is bool or type(v) is not bool):
        if hint is float:
            fv = float(v)
            if not math.isfinite(fv):
                raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not finite")
            return fv
        return v
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _check(cls, name, inner[0], v, where)
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not a number")
        fv = float(v)
        if not math.isfinite(fv):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not finite")
        return fv
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not an integer")
        return v
    if hint is bool:
        if not isinstance(v, bool):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not a boolean")
        return v
    if hint is str:
        if not isinstance(v, str):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not a string")
        return v
    if hint is bytes:
        if not isinstance(v, bytes | bytearray):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not bytes")
        return bytes(v)
    if origin is dict or hint is dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not a map")
        return v
    if origin is list or hint is list:
        if not isinstance(v, list | tuple):
            raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not a list")
        return list(v)
    return v


_FAST: dict[type, list[tuple[str, Any, bool, tuple[type, ...], bool, bool]]] = {}


def _fast_plan(cls: type) -> list[tuple[str, Any, bool, tuple[type, ...], bool, bool]]:
    """Per field: (name, hint, required, exact types accepted as they are, float?, None ok?),
    so that the common well-typed sample is checked without :func:`_check` (a hot path)."""
    p = _FAST.get(cls)
    if p is None:
        p = []
        for name, hint, required in _plan(cls):
            inner, optional = hint, False
            if typing.get_origin(hint) in (typing.Union, types.UnionType):
                args = [a for a in typing.get_args(hint) if a is not type(None)]
                optional = len(args) < len(typing.get_args(hint))
                inner = args[0] if len(args) == 1 else None
            ok = _SCALARS.get(inner, ()) if inner is not bytes else (bytes,)
            p.append((name, hint, required, ok, inner is float, optional))
        _FAST[cls] = p
    return p


def from_dict(cls: type[M], d: Any, where: str = "?") -> M:
    if not isinstance(d, dict):
        raise MessageError(f"{where}: {cls.kind} payload is {type(d).__name__}, expected a map")
    kwargs: dict[str, Any] = {}
    for name, hint, required, ok, is_float, optional in _fast_plan(cls):
        if name in d:
            v = d[name]
            tv = type(v)
            if tv in ok:
                if is_float:
                    v = float(v)
                    if not math.isfinite(v):
                        raise MessageError(f"{where}: {cls.kind}.{name} = {v!r} is not finite")
                kwargs[name] = v
            elif v is None and optional:
                kwargs[name] = None
            else:
                kwargs[name] = _check(cls, name, hint, v, where)
        elif required:
            raise MessageError(f"{where}: {cls.kind} lacks required field {name!r}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise MessageError(f"{where}: {cls.kind}: {e}") from e


_CANON: dict[type, Any] = {}


def _canon_check(cls: type) -> Any:
    """The :meth:`Message.canonical` test of ``cls``, one generated function per class (the
    hot path of every in-process message): per field its scalar type, finite floats, ints in
    MessagePack's range, ``None`` where that is the default; always False for a class with a
    field of another type (maps, lists: never handed over as objects)."""
    try:
        return _CANON[cls]
    except KeyError:
        pass
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    lines = ["def check(o):"]
    for name, hint, _required in _plan(cls):
        inner, optional = hint, False
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            optional = len(args) < len(typing.get_args(hint))
            inner = args[0] if len(args) == 1 else None
        if inner not in (float, int, bool, str, bytes):
            lines = ["def check(o):"]
            break
        ok = {float: "(type(v) is float and isfinite(v))",
              int: "(type(v) is int and -9223372036854775808 <= v < 18446744073709551616)",
              bool: "type(v) is bool", str: "type(v) is str",
              bytes: "type(v) is bytes"}[inner]
        if optional and defaults[name] is None:
            ok = f"(v is None or {ok})"
        lines += [f"    v = o.{name}", f"    if not {ok}:", "        return False"]
    else:
        lines.append("    return True")
    if lines[-1] != "    return True":
        lines.append("    return False")
    env: dict[str, Any] = {"isfinite": math.isfinite}
    exec("\n".join(lines), env)  # code generated from the class's own fields, as dataclasses do
    fn = _CANON[cls] = env["check"]
    return fn


def take(cls: type[M], sample: Any, where: str = "?") -> M:
    """The message of class ``cls`` in a bus sample: the object itself when the in-process bus
    handed one over (:meth:`Message.canonical`, so exactly what decoding would give), else
    :func:`decode` of its payload."""
    msg = sample.message
    if msg is not None and type(msg) is cls:
        return msg
    return decode(cls, sample.payload, where)


def decode(cls: type[M], data: bytes, where: str = "?") -> M:
    try:
        d = msgpack.unpackb(data, raw=False)
    except Exception as e:  # msgpack raises several unrelated types
        raise MessageError(
            f"{where}: {cls.kind} is not valid MessagePack ({type(e).__name__}: {e})"
        ) from e
    return from_dict(cls, d, where)


# -- modem requests (host -> modem) -----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PingRequest(Message):
    """``modem/<node>/tx/ping``: start a two-way ranging ping to ``dst``."""

    kind: ClassVar[str] = "tx/ping"
    dst: str
    t: float | None = None
    timeout_s: float | None = None  # listen window for the answer; None: the modem's default


@dataclass(frozen=True, slots=True)
class UnicastRequest(Message):
    kind: ClassVar[str] = "tx/unicast"
    dst: str
    payload: bytes
    t: float | None = None


@dataclass(frozen=True, slots=True)
class BroadcastRequest(Message):
    kind: ClassVar[str] = "tx/broadcast"
    payload: bytes
    t: float | None = None


@dataclass(frozen=True, slots=True)
class PollRequest(Message):
    """``modem/<node>/tx/poll``: ask ``dst`` for its data with an uplink (a Micro-Modem
    ``$CCCYC`` naming ``dst`` as the source): its answer arrives as ``rx/unicast`` from ``dst``.
    Only modems with uplinks serve it (the Floater polls agents' whole status on Micro-Modems)."""

    kind: ClassVar[str] = "tx/poll"
    dst: str
    t: float | None = None
    timeout_s: float | None = None  # how long the answer may take (the scheduler's window)


@dataclass(frozen=True, slots=True)
class ReplyPayload(Message):
    """``modem/<node>/tx/reply``: the short payload this modem attaches to its ping answers."""

    kind: ClassVar[str] = "tx/reply"
    payload: bytes
    t: float | None = None


# -- modem events (modem -> host) -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RangeEvent(Message):
    """``modem/<node>/rx/range``: result of a ping to ``peer``.

    ``t`` is the instant the range refers to (when the peer answered), not when it was reported.
    ``payload`` is the peer's ping-reply payload, where the modem carries one.
    """

    kind: ClassVar[str] = "rx/range"
    peer: str
    t: float
    range_m: float | None = None
    travel_time_s: float | None = None
    timeout: bool | None = None
    payload: bytes | None = None

    def __post_init__(self) -> None:
        if not self.timeout and self.range_m is None:
            raise ValueError("a range event needs range_m or timeout: true")


@dataclass(frozen=True, slots=True)
class PingEvent(Message):
    kind: ClassVar[str] = "rx/ping"
    src: str
    t: float


@dataclass(frozen=True, slots=True)
class UnicastEvent(Message):
    kind: ClassVar[str] = "rx/unicast"
    src: str
    payload: bytes
    t: float
    doppler_mps: float | None = None


@dataclass(frozen=True, slots=True)
class BroadcastEvent(Message):
    kind: ClassVar[str] = "rx/broadcast"
    src: str
    payload: bytes
    t: float
    doppler_mps: float | None = None


MODEM_STATES = ("busy", "idle", "error")


@dataclass(frozen=True, slots=True)
class ModemStatus(Message):
    kind: ClassVar[str] = "status"
    state: str
    t: float
    reason: str = ""

    def __post_init__(self) -> None:
        if self.state not in MODEM_STATES:
            raise ValueError(f"state {self.state!r} not in {MODEM_STATES}")


# -- vehicle link (host <-> low-level controller) ---------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleCommand(Message):
    """Surge force, absolute compass heading and absolute depth (the ESP32's inputs)."""

    kind: ClassVar[str] = "vehicle/cmd"
    t: float
    surge_n: float
    heading_rad: float
    depth_m: float = 0.0


@dataclass(frozen=True, slots=True)
class VehicleState(Message):
    kind: ClassVar[str] = "vehicle/state"
    t: float
    heading_rad: float
    depth_m: float
    thrust_n: float = 0.0
    battery_v: float | None = None
    faults: int = 0


# -- simulation truth -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Truth(Message):
    kind: ClassVar[str] = "sim/truth"
    t: float
    x: float
    y: float
    psi: float
    u: float = 0.0
    v: float = 0.0


# -- telemetry ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AgentTelemetry(Message):
    """What an agent's controller knows and decided, at each range update."""

    kind: ClassVar[str] = "telemetry/controller"
    t: float
    behaviour: str
    state: str
    range_m: float | None = None
    range_rate_mps: float | None = None
    range_age_s: float | None = None
    theta_rad: float | None = None
    heading_cmd_rad: float | None = None
    heading_rad: float | None = None
    outside: bool | None = None
    cmd_seq: int | None = None
    errors: int = 0
    failsafe: str | None = None  # in state "failsafe": why (no_range | abort_radius)


@dataclass(frozen=True, slots=True)
class GpsFix(Message):
    """``telemetry/floater/gps``: the Floater's position, x north / y east metres from the datum.

    ``t`` is when the host received the fix; ``t_fix`` the receiver's UTC time of the fix (Unix
    seconds) where known. ``source`` is ``serial`` (a receiver) or ``sim`` (the World's truth).
    """

    kind: ClassVar[str] = "telemetry/gps"
    t: float
    x: float
    y: float
    lat: float | None = None
    lon: float | None = None
    t_fix: float | None = None
    speed_mps: float | None = None
    course_rad: float | None = None
    hdop: float | None = None
    sats: int | None = None
    source: str = "serial"


@dataclass(frozen=True, slots=True)
class ScheduleTelemetry(Message):
    kind: ClassVar[str] = "telemetry/schedule"
    t: float
    cycle_s: float
    agents: dict[str, Any] = field(default_factory=dict)
    errors: int = 0


@dataclass(frozen=True, slots=True)
class OperatorCommand(Message):
    """An operator's request to the Floater; see ``common.acoustic.Command`` for what rides."""

    kind: ClassVar[str] = "operator/command"
    t: float
    op: str
    target: int = 0
    args: dict[str, Any] = field(default_factory=dict)
    request_id: str = ""


COMMAND_STATES = ("queued", "sent", "applied", "unconfirmed")


@dataclass(frozen=True, slots=True)
class OperatorAck(Message):
    """``operator/ack``: the Floater's answer to an :class:`OperatorCommand` (same ``request_id``).

    Published once when the request is accepted or refused (``reason`` says why, e.g. an
    out-of-range value or an unknown agent; nothing is queued then), and again each time the
    command's state at an agent changes: ``agents`` maps each target node to ``queued`` (waiting
    for the next broadcast), ``sent`` (rode in at least one broadcast), ``applied`` (the agent's
    ping reply confirms it, ``cmd_seq``) or ``unconfirmed`` (the broadcast repeats ran out before
    the agent confirmed; it may still be confirmed later).
    """

    kind: ClassVar[str] = "operator/ack"
    t: float
    request_id: str
    accepted: bool
    reason: str = ""
    op: str = ""
    target: int = 0
    cmd_seq: int | None = None
    agents: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Mission(Message):
    """``telemetry/floater/mission``: what the Floater last told the swarm (for operators' maps).

    ``shape`` is a :func:`common.shapes.parse_shape` spec; ``agents`` maps nodes whose behaviour
    or shape differs from the fleet's to ``{behaviour, shape}``; ``state`` is the last of
    ``running``, ``stopped`` or ``aborted`` commanded to all agents.
    """

    kind: ClassVar[str] = "telemetry/mission"
    t: float
    behaviour: str
    shape: str
    direction: int = 1
    k_deg_per_m: float = 20.0
    k_rate_deg_s: float = 0.0
    dpsi_deg: float = 20.0
    state: str = "running"
    agents: dict[str, Any] = field(default_factory=dict)


# -- lockstep virtual time (common/lockstep.py) -------------------------------------------------


@dataclass(frozen=True, slots=True)
class ClockGrant(Message):
    """``clock/<node>/grant``: the node may run what is due up to ``t``; ``sent``: barrier
    samples the master had sent it before this grant (a check of delivery order); ``end``: the
    run is over. ``clock/progress`` carries the same for observers, and at the end ``truth``:
    the number of ``sim/truth/<node>`` samples published per node (a recorder knows it has
    them all) and ``events``: ``[node, "dropped" | "joined", t]`` of nodes that left the barrier
    (their process died) or came back."""

    kind: ClassVar[str] = "clock/grant"
    t: float
    seq: int
    sent: int = 0
    end: bool = False
    reason: str | None = None
    truth: dict[str, Any] | None = None
    events: list[Any] | None = None


@dataclass(frozen=True, slots=True)
class ClockReport(Message):
    """``clock/report/<node>``: the node is idle at ``t``, its next timer is at ``next_t``
    (absent: none), it has published ``sent`` barrier samples and processed ``received``;
    ``join``: a node (re)starting, asking for the present time. ``incarnation`` tells a
    restarted process from its predecessor."""

    kind: ClassVar[str] = "clock/report"
    node: str
    t: float
    sent: int
    received: int
    incarnation: int
    next_t: float | None = None
    join: bool = False


def _fast_init(cls: type) -> None:
    """Replace the frozen dataclass ``__init__`` of ``cls`` by one with the same signature,
    defaults and ``__post_init__`` that stores each field through its slot directly: the
    dataclass one goes through ``object.__setattr__`` per field (frozen), which makes building
    a message cost about twice as much (tens of thousands of messages per simulated run)."""
    fields = dataclasses.fields(cls)
    env: dict[str, Any] = {"_MISSING": dataclasses.MISSING}
    params, body = ["self"], []
    for f in fields:
        env[f"_s_{f.name}"] = cls.__dict__[f.name].__set__
        if f.default is not dataclasses.MISSING:
            env[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            env[f"_f_{f.name}"] = f.default_factory
            params.append(f"{f.name}=_MISSING")
            body.append(f"    if {f.name} is _MISSING:\n        {f.name} = _f_{f.name}()")
        else:
            params.append(f.name)
        body.append(f"    _s_{f.name}(self, {f.name})")
    if hasattr(cls, "__post_init__"):
        body.append("    self.__post_init__()")
    src = f"def __init__({', '.join(params)}):\n" + "\n".join(body or ["    pass"])
    exec(src, env)  # code generated from the class's own fields, as dataclasses do
    init = env["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__  # type: ignore[misc]
    cls.__init__ = init  # type: ignore[misc]


for _cls in [c for c in list(globals().values())
             if isinstance(c, type) and issubclass(c, Message) and c is not Message]:
    _fast_init(_cls)
