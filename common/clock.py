"""Three clocks, one code path.

* :class:`WallClock`: real hardware; simulated time is Unix time.
* :class:`ScaledClock`: distributed simulation faster than real time. Every process is handed the
  same ``epoch`` (a Unix time) and ``scale``; simulated time is ``(time.time() - epoch) * scale``,
  so all processes agree on it without talking.
* :class:`VirtualClock`: everything in one process on a :class:`VirtualTimeLoop`, an asyncio event
  loop whose time jumps straight to the next timer instead of sleeping. ``asyncio.sleep``,
  ``wait_for`` and every timeout then run in simulated seconds, deterministically and as fast as
  the CPU allows.

Services only ever call ``clock.now()``, ``await clock.sleep(dt)``, ``await clock.sleep_until(t)``
and ``clock.loop_seconds(dt)`` (the loop's seconds for ``dt`` simulated seconds, for timeouts).
"""

from __future__ import annotations

import asyncio
import asyncio.base_events
import collections
import contextvars
import heapq
import selectors
import time
from collections.abc import Coroutine
from typing import Any, Protocol, TypeVar

T = TypeVar("T")
# asyncio's own thresholds (private; typeshed does not declare them).
_base: Any = asyncio.base_events
_MIN_SCHEDULED: int = _base._MIN_SCHEDULED_TIMER_HANDLES
_MIN_CANCELLED_FRACTION: float = _base._MIN_CANCELLED_TIMER_HANDLES_FRACTION
_MAX_TIMEOUT: float = _base.MAXIMUM_SELECT_TIMEOUT


class Clock(Protocol):
    def now(self) -> float: ...

    async def sleep(self, dt: float) -> None: ...

    async def sleep_until(self, t: float) -> None: ...

    def loop_seconds(self, dt: float) -> float: ...


class ScaledClock:
    """Simulated time ``(wall - epoch) * scale``; ``scale`` 1 and ``epoch`` 0 is the wall clock."""

    def __init__(self, *, epoch: float = 0.0, scale: float = 1.0) -> None:
        if not scale > 0:
            raise ValueError(f"time scale {scale!r} invalid: must be > 0")
        self.epoch = float(epoch)
        self.scale = float(scale)

    def now(self) -> float:
        return (time.time() - self.epoch) * self.scale

    def loop_seconds(self, dt: float) -> float:
        return max(0.0, dt) / self.scale

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(self.loop_seconds(dt))

    async def sleep_until(self, t: float) -> None:
        # Re-check after waking: the wall clock may have been stepped while we slept.
        while True:
            dt = t - self.now()
            if dt <= 0:
                return
            await asyncio.sleep(dt / self.scale)


class WallClock(ScaledClock):
    def __init__(self) -> None:
        super().__init__(epoch=0.0, scale=1.0)


class _VirtualSelector(selectors.DefaultSelector):
    """Never blocks: a wait of ``timeout`` seconds advances the loop's virtual time instead."""

    def __init__(self) -> None:
        super().__init__()
        self.loop: VirtualTimeLoop | None = None

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        if ready or self.loop is None:
            return ready
        if timeout is None:
            if self.loop.allow_real_wait:
                return super().select(None)
            raise RuntimeError(
                "virtual time deadlock: no timer is scheduled and nothing is ready to run"
            )
        if timeout > 0:
            self.loop.advance(timeout)
        return ready


class _Handle(asyncio.Handle):
    """``asyncio.Handle`` without the debug-mode bookkeeping (used only when not in debug)."""

    __slots__ = ()

    def __init__(self, callback: Any, args: tuple[Any, ...], loop: asyncio.AbstractEventLoop,
                 context: contextvars.Context | None) -> None:
        self._context = contextvars.copy_context() if context is None else context
        self._loop = loop
        self._callback = callback
        self._args = args
        self._cancelled = False
        self._repr = None
        self._source_traceback = None


class _TimerHandle(asyncio.TimerHandle):
    """``asyncio.TimerHandle`` likewise; ordered by ``when`` alone, as asyncio's (``heapq``
    compares with ``<`` only, so the heap, and the order of timers due together, is asyncio's)."""

    __slots__ = ()

    def __init__(self, when: float, callback: Any, args: tuple[Any, ...],
                 loop: asyncio.AbstractEventLoop, context: contextvars.Context | None) -> None:
        self._context = contextvars.copy_context() if context is None else context
        self._loop = loop
        self._callback = callback
        self._args = args
        self._cancelled = False
        self._repr = None
        self._source_traceback = None
        self._when = when
        self._scheduled = False

    def __lt__(self, other: Any) -> bool:
        return self._when < other._when


class FifoTimerHandle(_TimerHandle):
    """A timer ordered by ``(when, seq)``: timers due at one instant run in the order they were
    scheduled, whatever else is in the heap. asyncio's heap breaks such ties by its own history,
    so an idle task's timers, or a timer more anywhere, reorder the others' (an observer would
    change the run). ``seq`` is the loop's count of timers scheduled."""

    __slots__ = ("_seq",)

    def __init__(self, when: float, callback: Any, args: tuple[Any, ...],
                 loop: asyncio.AbstractEventLoop, context: contextvars.Context | None,
                 seq: int) -> None:
        self._context = contextvars.copy_context() if context is None else context
        self._loop = loop
        self._callback = callback
        self._args = args
        self._cancelled = False
        self._repr = None
        self._source_traceback = None
        self._when = when
        self._scheduled = False
        self._seq = seq  # (_TimerHandle.__init__ inline: one frame less per timer)

    def __lt__(self, other: Any) -> bool:
        w, o = self._when, other._when
        return w < o or (w == o and self._seq < other._seq)


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop on virtual time, starting at ``start``."""

    # asyncio's private state that this loop reads (declared for the type checker only).
    _debug: bool
    _stopping: bool
    _selector: selectors.BaseSelector
    _ready: collections.deque[asyncio.Handle]
    _scheduled: list[Any]
    _timer_cancelled_count: int

    def __init__(self, start: float = 0.0) -> None:
        sel = _VirtualSelector()
        super().__init__(sel)
        sel.loop = self
        self._vt = float(start)
        self.allow_real_wait = False
        # Timers due within this much are run together; keep it tiny so ordering stays exact.
        self._clock_resolution = 1e-9

    def time(self) -> float:
        return self._vt

    # call_soon and call_at as asyncio's (same handles, same heap), minus the checks that only
    # matter in debug mode or on a closed loop, which take asyncio's own path.
    def call_soon(self, callback: Any, *args: Any,  # type: ignore[override]
                  context: contextvars.Context | None = None) -> asyncio.Handle:
        if self._debug or self._closed:  # type: ignore[attr-defined]
            return super().call_soon(callback, *args, context=context)
        h = _Handle(callback, args, self, context)
        self._ready.append(h)
        return h

    def call_at(self, when: float, callback: Any, *args: Any,  # type: ignore[override]
                context: contextvars.Context | None = None) -> asyncio.TimerHandle:
        if self._debug or self._closed or when is None:  # type: ignore[attr-defined]
            return super().call_at(when, callback, *args, context=context)
        h = _TimerHandle(when, callback, args, self, context)
        heapq.heappush(self._scheduled, h)
        h._scheduled = True
        return h

    def _drop_cancelled(self) -> list[Any]:
        """asyncio's clean-up of cancelled timers at the start of an iteration (the same
        thresholds, so the heap, and the order of ties in it, stays asyncio's); the heap."""
        sched = self._scheduled
        n = len(sched)
        if n > _MIN_SCHEDULED and self._timer_cancelled_count / n > _MIN_CANCELLED_FRACTION:
            kept = []
            for h in sched:
                if h._cancelled:
                    h._scheduled = False
                else:
                    kept.append(h)
            heapq.heapify(kept)
            self._scheduled = sched = kept
            self._timer_cancelled_count = 0
        else:
            while sched and sched[0]._cancelled:
                self._timer_cancelled_count -= 1
                heapq.heappop(sched)._scheduled = False
        return sched

    @staticmethod
    def _run_due(sched: list[Any], ready: collections.deque[asyncio.Handle],
                 end_time: float) -> None:
        """asyncio's tail of an iteration: the timers due before ``end_time`` join the ready
        callbacks, which then run in order (what is scheduled meanwhile waits for the next)."""
        while sched and sched[0]._when < end_time:
            h = heapq.heappop(sched)
            h._scheduled = False
            ready.append(h)
        for _ in range(len(ready)):
            h = ready.popleft()
            if not h._cancelled:
                h._run()

    def _run_once(self) -> None:
        """asyncio's iteration without the selector when only timers can wake us (the common
        case: no file descriptor but the loop's own). Same order of callbacks, same clock
        arithmetic as the selector path; it saves an ``epoll`` call and the event processing per
        iteration, a large share of a virtual-time run's overhead."""
        if self._debug or self.allow_real_wait or len(self._selector.get_map()) > 1:
            super()._run_once()  # type: ignore[misc]
            return
        sched, ready = self._drop_cancelled(), self._ready
        if not ready and not self._stopping:
            if not sched:
                raise RuntimeError(
                    "virtual time deadlock: no timer is scheduled and nothing is ready to run"
                )
            timeout = min(max(0, sched[0]._when - self._vt), _MAX_TIMEOUT)
            if timeout > 0:
                self._vt += timeout
        self._run_due(sched, ready, self._vt + self._clock_resolution)

    def advance(self, dt: float) -> None:
        self._vt += dt


class VirtualClock:
    """Simulated time is the running :class:`VirtualTimeLoop`'s time."""

    def __init__(self, loop: VirtualTimeLoop) -> None:
        self._loop = loop

    def now(self) -> float:
        return self._loop._vt  # = self._loop.time(), one call less (the hottest call of a run)

    def loop_seconds(self, dt: float) -> float:
        return dt if dt > 0.0 else 0.0

    async def sleep(self, dt: float) -> None:
        await asyncio.sleep(max(0.0, dt))

    async def sleep_until(self, t: float) -> None:
        dt = t - self._loop.time()
        if dt > 0:
            await asyncio.sleep(dt)


def run_on(loop: VirtualTimeLoop, main: Coroutine[Any, Any, T]) -> T:
    """Run ``main`` to completion on ``loop`` (made beforehand, so that services can be built
    with a :class:`VirtualClock` of it), then close the loop."""
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main)
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


def run_virtual(main: Coroutine[Any, Any, T], *, start: float = 0.0) -> T:
    """Run ``main`` on a fresh virtual-time loop and close it."""
    return run_on(VirtualTimeLoop(start), main)
