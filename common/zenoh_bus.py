"""The :class:`~common.bus.Bus` interface over Eclipse Zenoh (``eclipse-zenoh`` 1.10).

Every service runs unchanged on a :class:`ZenohBus`: ``put(key, payload)``, ``subscribe(key_expr
or list, maxsize=...)`` returning a :class:`~common.bus.QueueSubscription` (``get``,
``get_timeout``, ``get_nowait``, ``close``, ``dropped``, ``async for``) and ``await close()``.
Extra: liveliness (``declare_alive`` / ``subscribe_alive``).

Opening (from a running asyncio loop; the session is opened in a worker thread)::

    router = await ZenohBus.open(mode="router", listen=["tcp/127.0.0.1:7447"])   # no zenohd
    bus = await ZenohBus.open(mode="client", connect=["tcp/127.0.0.1:7447"])
    async with bus:
        bus.put("hsurf/demo/operator/command", payload)

A router is an ordinary session in ``router`` mode embedded in the Python process (it can also
publish and subscribe); clients and peers connect to it with ``connect=["tcp/<host>:<port>"]``.
Multicast scouting is off unless asked for, so a bus only meets the endpoints it is given.

Threading: Zenoh runs subscriber callbacks on its own threads. A callback only converts the
sample to a :class:`~common.bus.Sample`, appends it to one thread-safe deque per bus and, if no
wake-up is pending, schedules one with ``loop.call_soon_threadsafe``; the wake-up (on the loop)
drains the whole deque into the subscriptions' queues. A burst therefore costs one loop wake-up,
not one per sample. Callbacks never call the Zenoh API and never block.

Semantics, compared with :class:`~common.bus.InProcessBus`:

- a subscription receives what is published after its declaration has reached the publisher's
  router (a few milliseconds across processes; at once within one session);
- a list subscription declares one Zenoh subscriber per expression feeding one queue; a key
  matched by several of the expressions is delivered once (as in the in-process bus);
- from one session, samples of one priority arrive in the order they were put, across keys too,
  at one subscriber; samples of different priorities (see the table) may overtake each other,
  and two subscribers of one session get their samples through separate callbacks, in no
  defined order between them (what lockstep needs of order is in ``common/lockstep.py``);
- ``get()`` on a closed subscription ends iteration (``StopAsyncIteration``), ``get_timeout()``
  raises :class:`~common.bus.BusClosed`, exactly as on the in-process bus;
- ``put`` after ``close()`` is ignored; ``subscribe`` after ``close()`` raises ``BusClosed``;
- always ``await bus.close()`` (or ``async with``); a bus still open at interpreter exit is
  closed by an exit hook, since Zenoh's callback threads would otherwise hang the exit.

Quality of service, chosen per key by :func:`qos_for` (first matching row wins; publishers are
declared once per key and cached):

| key expression | congestion control | priority | express |
|---|---|---|---|
| `hsurf/*/modem/**` (modem tx, rx, status) | DROP | REAL_TIME | yes |
| `hsurf/*/operator/**` (operator commands) | BLOCK | INTERACTIVE_HIGH | yes |
| `hsurf/*/vehicle/*/cmd` | DROP | INTERACTIVE_HIGH | yes |
| `hsurf/*/vehicle/*/state` | DROP | DATA | no |
| `hsurf/*/telemetry/**` | DROP | DATA_LOW | no |
| `hsurf/*/sim/**` (simulation truth) | DROP | DATA_LOW | no |
| anything else | DROP | DATA | no |

BLOCK keys are rare and must not be lost: a full transmission queue makes ``put`` wait; sessions
opened here close a transport blocked for 1 s (``wait_before_close``, Zenoh's default is 5 s)
so that one dead link cannot stall the others for long. Modem keys are DROP with the highest
priority: they are what the acoustic channel carries, it loses packets anyway, and a stalled
router would cost every agent its pings. DROP keys are periodic: a newer sample replaces a lost
one, and a slow link never stalls the publisher. Liveliness tokens (``hsurf/<fleet>/alive/<node>``)
are declared, not published.
"""

from __future__ import annotations

import asyncio
import atexit
import collections
import contextlib
import json
import threading
from collections.abc import Callable, Iterable, Mapping
from types import TracebackType
from typing import Any, NamedTuple

import zenoh

from common.bus import (
    BusClosed,
    KeyExprError,
    QueueSubscription,
    Sample,
    intersects,
    matches,
    validate_keyexpr,
)

__all__ = ["QOS_RULES", "AliveToken", "QoS", "ZenohBus", "make_config", "qos_for", "run_router"]

_CC = zenoh.CongestionControl
_PRIO = zenoh.Priority

ALIVE_UP = b"+"
ALIVE_DOWN = b"-"


class QoS(NamedTuple):
    """Zenoh publication settings of one key."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool


QOS_RULES: tuple[tuple[str, QoS], ...] = (
    # DROP, not BLOCK: the acoustic channel loses packets anyway (every consumer has a timeout),
    # and a BLOCK sample towards one dead link stalls the router's forwarding to everyone
    # (seen in tests/integration/test_multihost.py: the whole fleet missed pings for 5 s).
    ("hsurf/*/modem/**", QoS(_CC.DROP, _PRIO.REAL_TIME, True)),
    ("hsurf/*/operator/**", QoS(_CC.BLOCK, _PRIO.INTERACTIVE_HIGH, True)),
    # DROP too: a command is repeated every second anyway (the heartbeat), and BLOCK samples
    # towards a subscriber whose link died (an operator's dashboard) stalled everyone.
    ("hsurf/*/vehicle/*/cmd", QoS(_CC.DROP, _PRIO.INTERACTIVE_HIGH, True)),
    ("hsurf/*/vehicle/*/state", QoS(_CC.DROP, _PRIO.DATA, False)),
    ("hsurf/*/telemetry/**", QoS(_CC.DROP, _PRIO.DATA_LOW, False)),
    ("hsurf/*/sim/**", QoS(_CC.DROP, _PRIO.DATA_LOW, False)),
)
DEFAULT_QOS = QoS(_CC.DROP, _PRIO.DATA, False)


def qos_for(key: str) -> QoS:
    """``(congestion_control, priority, express)`` for the concrete ``key`` (see the table)."""
    for pattern, qos in QOS_RULES:
        if matches(pattern, key):
            return qos
    return DEFAULT_QOS


def make_config(
    *,
    mode: str = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_json: Mapping[str, Any] | None = None,
    multicast_scouting: bool = False,
    user: str | None = None,
    password: str | None = None,
    tls: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config`` from the arguments of :meth:`ZenohBus.open`.

    ``tls`` entries go to ``transport/link/tls/<name>`` (``root_ca_certificate``,
    ``listen_certificate``, ``listen_private_key``, ``connect_certificate``,
    ``connect_private_key``, ``enable_mtls``, ``verify_name_on_connect``); ``user``/``password``
    to ``transport/auth/usrpwd``. ``config_json`` maps further config paths
    (``"transport/auth/usrpwd/dictionary_file"``, ``"timestamping/enabled"`` ...) to JSON values
    and is applied last, so it overrides everything else. Unknown paths raise ``zenoh.ZError``;
    paths under ``hsurf/`` are H-SURF's own (``hsurf/role``) and are left out.
    A router without multicast scouting gets ``scouting/delay`` 0: it has nobody to wait for, and
    ``zenoh.open`` would otherwise take 500 ms.
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode {mode!r}: expected 'peer', 'client' or 'router'")
    if (user is None) != (password is None):
        raise ValueError("zenoh user/password: give both or neither")
    settings: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": bool(multicast_scouting),
        # A BLOCK put towards a dead link holds the queue this long (us) before the transport is
        # closed; Zenoh's 5 s default stalls every other subscriber meanwhile.
        "transport/link/tx/queue/congestion_control/block/wait_before_close": 1_000_000,
    }
    if mode == "router" and not multicast_scouting:
        # A router otherwise waits scouting/delay (500 ms) in open() for peers to scout.
        settings["scouting/delay"] = 0
    connect, listen = list(connect), list(listen)
    if connect:
        settings["connect/endpoints"] = connect
    if listen:
        settings["listen/endpoints"] = listen
    if user is not None:
        settings["transport/auth/usrpwd/user"] = user
        settings["transport/auth/usrpwd/password"] = password
    for name, value in (tls or {}).items():
        settings[f"transport/link/tls/{name}"] = value
    # "hsurf/..." entries are ours, not Zenoh's (a credential file's "hsurf/role").
    settings.update({k: v for k, v in (config_json or {}).items() if not k.startswith("hsurf/")})
    conf = zenoh.Config()
    for path, value in settings.items():
        conf.insert_json5(path, json.dumps(value))
    return conf


class AliveToken:
    """A liveliness token held by a :class:`ZenohBus`; ``undeclare()`` is idempotent."""

    def __init__(self, bus: ZenohBus, key: str, token: zenoh.LivelinessToken) -> None:
        self.key = key
        self._bus = bus
        self._token: zenoh.LivelinessToken | None = token

    def undeclare(self) -> None:
        token, self._token = self._token, None
        if token is None:
            return
        self._bus._tokens.discard(self)
        with contextlib.suppress(zenoh.ZError):
            token.undeclare()


class ZenohBus:
    """One Zenoh session behind the :class:`~common.bus.Bus` interface (see the module doc)."""

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop, mode: str) -> None:
        """Wrap an open ``session``; use :meth:`open` rather than calling this directly."""
        self.session = session
        self.mode = mode
        self.published = 0
        self.wakeups = 0  # loop wake-ups that drained received samples (batching diagnostics)
        self._loop = loop
        self._closed = False
        self._buffer: collections.deque[tuple[QueueSubscription, Sample]] = collections.deque()
        self._wake_pending = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subs: dict[QueueSubscription, list[zenoh.Subscriber[None]]] = {}
        self._tokens: set[AliveToken] = set()
        _OPEN_BUSES.add(self)

    # -- life cycle ----------------------------------------------------------------------------
    @classmethod
    async def open(
        cls,
        *,
        mode: str = "peer",
        connect: Iterable[str] = (),
        listen: Iterable[str] = (),
        config_json: Mapping[str, Any] | None = None,
        multicast_scouting: bool = False,
        user: str | None = None,
        password: str | None = None,
        tls: Mapping[str, Any] | None = None,
    ) -> ZenohBus:
        """Open a session (``mode`` peer, client or router) bound to the running loop.

        Arguments as :func:`make_config`. Opening runs in a worker thread, since a client waits
        for its router; it raises ``zenoh.ZError`` if no endpoint can be reached.
        """
        loop = asyncio.get_running_loop()
        conf = make_config(
            mode=mode,
            connect=connect,
            listen=listen,
            config_json=config_json,
            multicast_scouting=multicast_scouting,
            user=user,
            password=password,
            tls=tls,
        )
        session = await asyncio.to_thread(zenoh.open, conf)
        return cls(session, loop, mode)

    @property
    def closed(self) -> bool:
        return self._closed

    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self.session.zid())

    async def close(self) -> None:
        """Undeclare every subscriber, token and publisher, then close the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            for sub in list(self._subs):
                sub.close()  # wakes its waiters (BusClosed); on_close undeclares zenoh subscribers
        finally:
            self._undeclare_all()
            await asyncio.to_thread(self.session.close)
            _OPEN_BUSES.discard(self)

    def _undeclare_all(self) -> None:
        zsubs = [z for zs in self._subs.values() for z in zs]
        self._subs.clear()
        for zsub in zsubs:
            with contextlib.suppress(zenoh.ZError):
                zsub.undeclare()
        for token in list(self._tokens):
            token.undeclare()
        pubs = list(self._publishers.values())
        self._publishers.clear()
        for pub in pubs:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        self._buffer.clear()

    def _close_at_exit(self) -> None:
        """Close without the loop (it is gone): the safety net of :func:`_close_all_at_exit`."""
        self._closed = True
        with contextlib.suppress(Exception):
            self._undeclare_all()
        with contextlib.suppress(Exception):
            self.session.close()
        _OPEN_BUSES.discard(self)

    async def __aenter__(self) -> ZenohBus:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    # -- publishing ----------------------------------------------------------------------------
    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on the concrete ``key`` with the key's QoS (:func:`qos_for`)."""
        if self._closed:
            return
        pub = self._publishers.get(key)
        if pub is None:
            validate_keyexpr(key)
            if "*" in key:
                raise KeyExprError(f"put on {key!r}: publish on concrete keys only")
            cc, prio, express = qos_for(key)
            pub = self.session.declare_publisher(
                key, congestion_control=cc, priority=prio, express=express
            )
            self._publishers[key] = pub
        pub.put(payload)
        self.published += 1

    def publish(self, key: str, message: Any) -> None:
        """Publish a :class:`common.messages.Message` (its MessagePack bytes) on ``key``."""
        self.put(key, message.encode())

    def publish_lazy(self, key: str, make: Callable[[], Any]) -> None:
        """``publish(key, make())``: a Zenoh publisher cannot know nobody listens."""
        self.publish(key, make())

    # -- subscribing ---------------------------------------------------------------------------
    def subscribe(self, key_expr: str | list[str], *, maxsize: int = 0) -> QueueSubscription:
        """Samples of every key matching ``key_expr`` (or any of a list), into one queue.

        ``maxsize`` bounds the queue (0: unbounded); when full the oldest sample is dropped and
        counted in ``dropped``.
        """
        self._check_open()
        sub = QueueSubscription(key_expr, maxsize, on_close=self._on_sub_close)
        exprs = sub.key_exprs
        zsubs: list[zenoh.Subscriber[None]] = []
        self._subs[sub] = zsubs
        try:
            for i, ke in enumerate(exprs):
                if ke in exprs[:i]:
                    continue
                earlier = [e for e in exprs[:i] if intersects(e, ke)]
                cb = self._data_callback(sub, _first_match_filter(earlier) if earlier else None)
                zsubs.append(self.session.declare_subscriber(ke, cb))
        except BaseException:
            sub.close()
            raise
        return sub

    def declare_alive(self, key: str) -> AliveToken:
        """Declare a liveliness token on ``key``; it disappears on ``undeclare()``/``close()``."""
        self._check_open()
        validate_keyexpr(key)
        token = AliveToken(self, key, self.session.liveliness().declare_token(key))
        self._tokens.add(token)
        return token

    def subscribe_alive(
        self, key_expr: str, *, history: bool = True, maxsize: int = 0
    ) -> QueueSubscription:
        """Liveliness changes under ``key_expr``: ``Sample(token_key, b"+")`` when a token
        appears, ``b"-"`` when it disappears; ``history`` also reports the tokens alive now."""
        self._check_open()
        sub = QueueSubscription(key_expr, maxsize, on_close=self._on_sub_close)
        self._subs[sub] = []
        try:
            zsub = self.session.liveliness().declare_subscriber(
                key_expr, self._alive_callback(sub), history=history
            )
        except BaseException:
            sub.close()
            raise
        self._subs[sub].append(zsub)
        return sub

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosed("zenoh bus is closed")

    def _on_sub_close(self, sub: QueueSubscription) -> None:
        for zsub in self._subs.pop(sub, ()):
            with contextlib.suppress(zenoh.ZError):
                zsub.undeclare()

    # -- Zenoh thread -> loop hand-over --------------------------------------------------------
    # The callbacks below run on Zenoh's threads: no Zenoh API calls, no blocking, no loop calls
    # other than call_soon_threadsafe.
    def _data_callback(
        self, sub: QueueSubscription, accept: Callable[[str], bool] | None
    ) -> Callable[[zenoh.Sample], None]:
        def on_sample(zs: zenoh.Sample) -> None:
            key = str(zs.key_expr)
            if accept is None or accept(key):
                self._hand_over(sub, Sample(key, zs.payload.to_bytes()))

        return on_sample

    def _alive_callback(self, sub: QueueSubscription) -> Callable[[zenoh.Sample], None]:
        def on_change(zs: zenoh.Sample) -> None:
            up = zs.kind == zenoh.SampleKind.PUT
            self._hand_over(sub, Sample(str(zs.key_expr), ALIVE_UP if up else ALIVE_DOWN))

        return on_change

    def _hand_over(self, sub: QueueSubscription, sample: Sample) -> None:
        if self._closed:
            return
        self._buffer.append((sub, sample))
        if not self._wake_pending:
            self._wake_pending = True
            # RuntimeError: the loop is closed, so nobody is listening any more.
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:
        # Clear the flag before draining: a sample appended after this point either is drained
        # below or schedules a new wake-up.
        self._wake_pending = False
        self.wakeups += 1
        buf = self._buffer
        while buf:
            sub, sample = buf.popleft()
            sub.push(sample)


# Every bus not yet closed. Zenoh runs Python callbacks on non-daemon threads that live until
# their subscriber is undeclared, so a bus never closed (an exception escaping asyncio.run, say)
# would hang interpreter exit forever. threading's exit hooks run before those threads are joined:
# there, close whatever is still open.
_OPEN_BUSES: set[ZenohBus] = set()


def _close_all_at_exit() -> None:
    for bus in list(_OPEN_BUSES):
        bus._close_at_exit()


_register = getattr(threading, "_register_atexit", None)  # CPython >= 3.9, used by concurrent
if _register is not None:
    _register(_close_all_at_exit)
atexit.register(_close_all_at_exit)


def _first_match_filter(earlier: list[str]) -> Callable[[str], bool]:
    """Accept a key only if none of the ``earlier`` expressions of the list matches it."""
    cache: dict[str, bool] = {}

    def accept(key: str) -> bool:
        ok = cache.get(key)
        if ok is None:
            ok = not any(matches(e, key) for e in earlier)
            if len(cache) < 4096:
                cache[key] = ok
        return ok

    return accept


async def run_router(
    listen: Iterable[str], *, config_json: Mapping[str, Any] | None = None
) -> ZenohBus:
    """A Zenoh router embedded in this process, listening on ``listen``
    (e.g. ``["tcp/0.0.0.0:7447"]``); clients use ``connect=["tcp/<host>:7447"]``."""
    return await ZenohBus.open(mode="router", listen=listen, config_json=config_json)
