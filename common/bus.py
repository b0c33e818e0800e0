"""The bus interface and its in-process implementation.

Services talk only through a :class:`Bus`: ``put`` a payload (bytes, normally a MessagePack map
from :mod:`common.messages`) on a concrete key, ``subscribe`` to a key expression and read
:class:`Sample` s from an async iterator. The in-process bus is a first-class implementation (as
python-can's VirtualBus): it runs every service of a swarm in one event loop, under virtual time,
deterministically; the Zenoh bus (``common.zenoh_bus``) runs them as separate processes. Key
expressions follow Zenoh's rules: ``*`` is exactly one non-empty chunk, ``**`` any number of
chunks (zero included).
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any, Protocol


class KeyExprError(ValueError):
    """A key expression that Zenoh would refuse."""


class Sample:
    """One received sample: its key and its payload bytes.

    On the in-process bus a sample may carry the published message object instead of bytes
    (``message``, see :meth:`InProcessBus.publish`): ``payload`` is then encoded on first use,
    and :func:`common.messages.take` hands the object itself to a subscriber that wants that
    class, so a message that never leaves the process is never encoded nor decoded.
    """

    __slots__ = ("_payload", "key", "message")

    def __init__(self, key: str, payload: bytes | None = None, message: Any = None) -> None:
        if payload is None and message is None:
            raise ValueError("a sample needs a payload or a message")
        self.key = key
        self._payload = payload
        self.message = message

    @property
    def payload(self) -> bytes:
        p = self._payload
        if p is None:
            p = self._payload = self.message.encode()
        return p

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sample):
            return NotImplemented
        return self.key == other.key and self.payload == other.payload

    def __hash__(self) -> int:
        return hash((self.key, self.payload))

    def __repr__(self) -> str:
        return f"Sample(key={self.key!r}, payload={self.payload!r})"


def validate_keyexpr(ke: str) -> list[str]:
    if not ke or ke.startswith("/") or ke.endswith("/"):
        raise KeyExprError(f"key expression {ke!r}: must be non-empty, no leading/trailing '/'")
    chunks = ke.split("/")
    for i, c in enumerate(chunks):
        if c == "":
            raise KeyExprError(f"key expression {ke!r}: empty chunk")
        if ("*" in c or "?" in c or "#" in c or "$" in c) and c not in ("*", "**"):
            raise KeyExprError(f"key expression {ke!r}: chunk {c!r} has a reserved character")
        if c == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
            raise KeyExprError(f"key expression {ke!r}: '**/{chunks[i + 1]}' is not canonical")
    return chunks


def _match(pat: list[str], key: list[str]) -> bool:
    # Memoised two-pointer match; ``**`` may swallow zero or more chunks.
    memo: dict[tuple[int, int], bool] = {}

    def go(i: int, j: int) -> bool:
        r = memo.get((i, j))
        if r is not None:
            return r
        if i == len(pat):
            r = j == len(key)
        elif pat[i] == "**":
            r = go(i + 1, j) or (j < len(key) and go(i, j + 1))
        elif j == len(key):
            r = False
        elif pat[i] == "*" or pat[i] == key[j]:
            r = go(i + 1, j + 1)
        else:
            r = False
        memo[(i, j)] = r
        return r

    return go(0, 0)


def _match_both(a: list[str], b: list[str]) -> bool:
    """Intersection of two key expressions, each possibly with wildcards."""
    memo: dict[tuple[int, int], bool] = {}

    def go(i: int, j: int) -> bool:
        r = memo.get((i, j))
        if r is not None:
            return r
        if i == len(a) and j == len(b):
            r = True
        elif i < len(a) and a[i] == "**":
            r = go(i + 1, j) or (j < len(b) and go(i, j + 1))
        elif j < len(b) and b[j] == "**":
            r = go(i, j + 1) or (i < len(a) and go(i + 1, j))
        elif i == len(a) or j == len(b):
            r = False
        elif a[i] == "*" or b[j] == "*" or a[i] == b[j]:
            r = go(i + 1, j + 1)
        else:
            r = False
        memo[(i, j)] = r
        return r

    return go(0, 0)


def intersects(a: str, b: str) -> bool:
    """True when some concrete key matches both key expressions (Zenoh ``KeyExpr.intersects``)."""
    return _match_both(validate_keyexpr(a), validate_keyexpr(b))


def matches(keyexpr: str, key: str) -> bool:
    """True when the concrete ``key`` is matched by ``keyexpr``."""
    return _match(validate_keyexpr(keyexpr), validate_keyexpr(key))


class Subscription(Protocol):
    key_expr: str
    dropped: int

    def __aiter__(self) -> AsyncIterator[Sample]: ...

    async def get(self) -> Sample: ...

    def get_nowait(self) -> Sample | None: ...

    async def get_timeout(self, timeout: float | None) -> Sample | None: ...

    def close(self) -> None: ...

    def set_quiet(self, keys: Iterable[str]) -> None: ...


class Bus(Protocol):
    """What every service needs from a bus."""

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on the concrete ``key``; never blocks the caller."""
        ...

    def publish(self, key: str, message: Any) -> None:
        """Publish a :class:`common.messages.Message` on ``key``: ``put(key, message.encode())``
        (the in-process bus may hand the object itself to its subscribers)."""
        ...

    def publish_lazy(self, key: str, make: Callable[[], Any]) -> None:
        """``publish(key, make())``, where ``make`` builds the message; a bus that knows nobody
        subscribes to ``key`` (the in-process bus) counts the message and does not build it."""
        ...

    def subscribe(self, key_expr: str | list[str], *, maxsize: int = 0) -> Subscription:
        """Samples of every key matching ``key_expr`` (or any of a list) published from now on.

        ``maxsize`` bounds the queue (0: unbounded); when full the oldest sample is dropped and
        counted in ``Subscription.dropped``.
        """
        ...

    async def close(self) -> None: ...


class BusClosed(Exception):
    """The subscription (or its bus) was closed while waiting."""


class QueueSubscription:
    """A subscription backed by a deque, filled from the event loop's thread.

    One subscription may cover several key expressions, so that a service waits on one inbox.
    """

    def __init__(self, key_expr: str | list[str], maxsize: int, on_close: object = None) -> None:
        exprs = [key_expr] if isinstance(key_expr, str) else list(key_expr)
        self.key_expr = exprs[0]
        self.key_exprs = exprs
        self._patterns = [validate_keyexpr(k) for k in exprs]
        # Concrete keys match by string equality (most subscriptions): no chunk matching.
        self._exact = frozenset(k for k in exprs if "*" not in k)
        self._wild = [p for k, p in zip(exprs, self._patterns, strict=True) if "*" in k]
        self._q: collections.deque[Sample] = collections.deque()
        self._maxsize = maxsize
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self._on_close = on_close
        self.dropped = 0
        # Keys whose samples are queued without waking the waiting reader (set_quiet).
        self._quiet: frozenset[str] = frozenset()
        self._timer: asyncio.TimerHandle | None = None  # get_timeout's, kept for reuse

    def set_quiet(self, keys: Iterable[str]) -> None:
        """Samples of these concrete keys are queued, in order with the others, but do not wake
        a reader waiting in ``get`` / ``get_timeout``: it takes them the next time it wakes for
        anything else (a sample of another key, its timeout, a close). For inputs a service only
        records for later (an agent's vehicle state): the reader sees the same samples in the
        same order, and is not woken, and does not wait again, for each."""
        self._quiet = frozenset(keys)

    def matches(self, key_chunks: list[str]) -> bool:
        return any(_match(p, key_chunks) for p in self._patterns)

    def matches_key(self, key: str, key_chunks: list[str]) -> bool:
        return key in self._exact or any(_match(p, key_chunks) for p in self._wild)

    def push(self, sample: Sample) -> None:
        if self._closed:
            return
        if self._maxsize and len(self._q) >= self._maxsize:
            self._q.popleft()
            self.dropped += 1
        self._q.append(sample)
        if sample.key in self._quiet:
            return
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def push_many(self, samples: list[Sample]) -> None:
        for s in samples:
            self.push(s)

    async def get(self) -> Sample:
        while not self._q:
            if self._closed:
                raise StopAsyncIteration
            self._cancel_timer()
            loop = asyncio.get_running_loop()
            self._waiter = loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._q.popleft()

    def get_nowait(self) -> Sample | None:
        return self._q.popleft() if self._q else None

    async def get_timeout(self, timeout: float | None) -> Sample | None:
        """The next sample, or None after ``timeout`` loop seconds; raises BusClosed if closed.

        Uses one future and one timer handle (no task), which keeps virtual-time runs fast. The
        timer outlives a wait that a sample ended: the next wait for the same deadline (within
        the virtual loop's 1 ns resolution) reuses it instead of cancelling and scheduling
        another, the common case of a service that waits for its next tick.
        """
        if self._q:
            return self._q.popleft()
        if self._closed:
            raise BusClosed(self.key_expr)
        if timeout is not None and timeout <= 0:
            return None
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        self._waiter = fut
        if timeout is None:
            self._cancel_timer()
        else:
            when = loop.time() + timeout
            h = self._timer
            if h is None or not -_SAME_WHEN_S <= h.when() - when <= _SAME_WHEN_S:
                if h is not None:
                    h.cancel()
                self._timer = loop.call_at(when, self._on_timer)  # = call_later
        try:
            await fut
        finally:
            self._waiter = None
        if self._q:
            return self._q.popleft()
        if self._closed:
            raise BusClosed(self.key_expr)
        return None

    def _on_timer(self) -> None:
        self._timer = None
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def __aiter__(self) -> AsyncIterator[Sample]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[Sample]:
        while True:
            try:
                yield await self.get()
            except StopAsyncIteration:
                return

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._cancel_timer()
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)
        if callable(self._on_close):
            self._on_close(self)


# Deadlines this close are the same timer (VirtualTimeLoop runs timers within 1 ns together).
_SAME_WHEN_S = 1e-9


class InProcessBus:
    """All services in one event loop; delivery is synchronous into each subscriber's queue.

    Delivery order is the order of ``put`` calls and of subscription, so a run is deterministic.
    """

    def __init__(self) -> None:
        self._subs: list[QueueSubscription] = []
        self._cache: dict[str, list[QueueSubscription]] = {}
        self.published = 0

    def _subscribers(self, key: str) -> list[QueueSubscription]:
        subs = self._cache.get(key)
        if subs is None:
            chunks = validate_keyexpr(key)
            if "*" in key:
                raise KeyExprError(f"put on {key!r}: publish on concrete keys only")
            subs = [s for s in self._subs if s.matches_key(key, chunks)]
            self._cache[key] = subs
        return subs

    def put(self, key: str, payload: bytes) -> None:
        subs = self._subscribers(key)
        self.published += 1
        sample = Sample(key, payload)
        for s in subs:
            s.push(sample)

    def publish(self, key: str, message: Any) -> None:
        """``put(key, message.encode())`` without the encoding where it can be skipped: nobody
        subscribes (nothing is encoded), or the message holds exactly what decoding its bytes
        would give (``message.canonical()``: then every subscriber gets the object, immutable,
        and :func:`common.messages.take` returns it; ``payload`` encodes it if asked)."""
        subs = self._subscribers(key)
        self.published += 1
        if not subs:
            return
        sample = (Sample(key, None, message) if message.canonical()
                  else Sample(key, message.encode()))
        for s in subs:
            s.push(sample)

    def publish_lazy(self, key: str, make: Callable[[], Any]) -> None:
        """``publish(key, make())``; with no subscriber on ``key`` the message is counted but
        not even built (telemetry that nothing in this process reads: a run's outputs do not
        depend on it)."""
        if not self._subscribers(key):
            self.published += 1
            return
        self.publish(key, make())

    def deliver(self, sample: Sample) -> None:
        """Deliver a sample made earlier (``LockstepOrderBus`` holds samples, then delivers)."""
        for s in self._subscribers(sample.key):
            s.push(sample)

    def subscribe(self, key_expr: str | list[str], *, maxsize: int = 0) -> QueueSubscription:
        sub = QueueSubscription(key_expr, maxsize, on_close=self._remove)
        self._subs.append(sub)
        # Keep the cache: the new subscription is the last to be delivered to on every key.
        for key, subs in self._cache.items():
            if sub.matches_key(key, key.split("/")):
                subs.append(sub)
        return sub

    def _remove(self, sub: QueueSubscription) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
            for subs in self._cache.values():
                if sub in subs:
                    subs.remove(sub)

    async def close(self) -> None:
        for s in list(self._subs):
            s.close()
