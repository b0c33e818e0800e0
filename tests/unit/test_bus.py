"""The in-process bus: Zenoh's key-expression semantics and delivery."""

from __future__ import annotations

import asyncio
import itertools

import pytest
import zenoh

from common.bus import BusClosed, InProcessBus, KeyExprError, intersects, matches
from common.clock import run_virtual

CHUNKS = ["a", "b", "*", "**"]


def _exprs(max_len: int = 4) -> list[str]:
    out = []
    for n in range(1, max_len + 1):
        for combo in itertools.product(CHUNKS, repeat=n):
            if any(x == "**" and y in ("*", "**") for x, y in itertools.pairwise(combo)):
                continue  # not canonical ("**/**", "**/*"); Zenoh refuses them
            out.append("/".join(combo))
    return out


def test_intersects_agrees_with_zenoh_keyexpr() -> None:
    exprs = _exprs(3)
    checked = 0
    for a in exprs:
        za = zenoh.KeyExpr(a)
        for b in exprs:
            assert intersects(a, b) == za.intersects(zenoh.KeyExpr(b)), (a, b)
            checked += 1
    assert checked > 1000


def test_matches_concrete_keys_like_zenoh() -> None:
    keys = ["hsurf/sim/modem/agent1/tx/ping", "hsurf/sim/modem/floater/rx/range",
            "hsurf/sim/vehicle/agent2/cmd", "hsurf/sim/sim/truth/agent3", "hsurf"]
    exprs = ["hsurf/**", "hsurf/*/modem/*/tx/*", "hsurf/sim/modem/**", "**", "hsurf/*",
             "hsurf/sim/**/cmd", "**/range", "hsurf/sim/modem/*/rx/range", "*/*/*/*/*/*"]
    for e in exprs:
        for k in keys:
            assert matches(e, k) == zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(k)), (e, k)


@pytest.mark.parametrize("bad", ["", "/a", "a/", "a//b", "a/b*", "a/**/**", "a/$*"])
def test_invalid_keyexpr_refused(bad: str) -> None:
    with pytest.raises(KeyExprError):
        matches(bad, "a/b")


def test_delivery_order_and_wildcards() -> None:
    async def main() -> list[tuple[str, bytes]]:
        bus = InProcessBus()
        sub = bus.subscribe("x/*/y")
        other = bus.subscribe(["x/**", "z"])
        bus.put("x/1/y", b"1")
        bus.put("x/2/z", b"2")
        bus.put("z", b"3")
        bus.put("x/3/y", b"4")
        got = [await sub.get(), await sub.get()]
        assert [s.payload for s in [other.get_nowait() for _ in range(4)] if s] == [
            b"1", b"2", b"3", b"4"]
        return [(s.key, s.payload) for s in got]

    assert run_virtual(main()) == [("x/1/y", b"1"), ("x/3/y", b"4")]


def test_bounded_queue_drops_oldest_and_counts() -> None:
    bus = InProcessBus()
    sub = bus.subscribe("k", maxsize=2)
    for i in range(5):
        bus.put("k", bytes([i]))
    assert sub.dropped == 3
    assert [sub.get_nowait().payload, sub.get_nowait().payload] == [b"\x03", b"\x04"]  # type: ignore[union-attr]


def test_put_on_wildcard_refused() -> None:
    bus = InProcessBus()
    with pytest.raises(KeyExprError):
        bus.put("a/*", b"")


def test_get_timeout_and_close() -> None:
    async def main() -> tuple[object, float, bool]:
        bus = InProcessBus()
        sub = bus.subscribe("k")
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        r = await sub.get_timeout(2.5)
        waited = loop.time() - t0
        loop.call_later(1.0, sub.close)
        try:
            await sub.get_timeout(None)
            closed = False
        except BusClosed:
            closed = True
        return r, waited, closed

    r, waited, closed = run_virtual(main())
    assert r is None and waited == pytest.approx(2.5) and closed


def test_quiet_keys_are_queued_in_order_without_waking_the_reader() -> None:
    async def main() -> tuple[list[tuple[float, str]], int]:
        bus = InProcessBus()
        sub = bus.subscribe(["a/state", "a/event"])
        sub.set_quiet(["a/state"])
        loop = asyncio.get_running_loop()
        got: list[tuple[float, str]] = []
        wakes = 0

        async def reader() -> None:
            nonlocal wakes
            deadline = 10.0
            while True:
                try:
                    s = await sub.get_timeout(deadline - loop.time())
                except BusClosed:
                    return
                wakes += 1
                got.append((loop.time(), "timeout" if s is None else s.payload.decode()))
                if s is None:
                    deadline += 10.0

        task = asyncio.create_task(reader())
        for i in range(3):
            await asyncio.sleep(1.0)
            bus.put("a/state", f"s{i}".encode())  # queued, nobody woken
        await asyncio.sleep(1.0)
        bus.put("a/event", b"e")  # wakes: the states first, in order
        await asyncio.sleep(1.0)
        bus.put("a/state", b"s3")  # taken at the timeout (t = 10), before it
        await asyncio.sleep(10.0)
        sub.close()
        await task
        return got, wakes

    got, wakes = run_virtual(main())
    assert got == [(4.0, "s0"), (4.0, "s1"), (4.0, "s2"), (4.0, "e"), (10.0, "s3"),
                   (10.0, "timeout")]
    assert wakes == 6


def test_get_timeout_reuses_its_timer_for_the_same_deadline() -> None:
    async def main() -> tuple[int, list[float | None]]:
        bus = InProcessBus()
        sub = bus.subscribe("a/b")
        loop = asyncio.get_running_loop()
        made = 0
        call_at = loop.call_at

        def counting(when, callback, *a, **k):  # type: ignore[no-untyped-def]
            nonlocal made
            made += callback == sub._on_timer  # the sleeps below schedule timers too
            return call_at(when, callback, *a, **k)

        loop.call_at = counting  # type: ignore[method-assign]
        seen: list[float | None] = []

        async def reader() -> None:
            for _ in range(4):
                s = await sub.get_timeout(5.0 - loop.time())
                seen.append(None if s is None else loop.time())

        task = asyncio.create_task(reader())
        for _ in range(3):
            await asyncio.sleep(1.0)
            bus.put("a/b", b"x")
        await task
        return made, seen

    made, seen = run_virtual(main())
    assert seen == [1.0, 2.0, 3.0, None]  # three samples, then the deadline at t = 5
    assert made == 1  # one timer for the four waits on the same deadline


def test_publish_lazy_builds_only_for_a_subscriber_and_always_counts() -> None:
    bus = InProcessBus()
    built: list[int] = []

    class Msg:
        def canonical(self) -> bool:
            return False

        def encode(self) -> bytes:
            return b"m"

    def make() -> Msg:
        built.append(1)
        return Msg()

    bus.publish_lazy("a/b", make)
    assert built == [] and bus.published == 1
    sub = bus.subscribe("a/*")
    bus.publish_lazy("a/b", make)
    s = sub.get_nowait()
    assert built == [1] and bus.published == 2 and s is not None and s.payload == b"m"
