"""The Zenoh bus over real sessions: an embedded router, clients in this process and in others.

Every test has its own TCP port on 127.0.0.1 and no multicast scouting; every wait is bounded.
Subscriptions need a moment to reach the router: :func:`sync` publishes probes until one arrives
(then a final probe, so that no stray probe is left behind) instead of sleeping.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Awaitable
from pathlib import Path
from typing import TypeVar

import pytest
import zenoh

from common.bus import BusClosed, InProcessBus, KeyExprError, QueueSubscription, Sample
from common.keys import Keys
from common.zenoh_bus import ALIVE_DOWN, ALIVE_UP, ZenohBus, make_config, qos_for

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[2]
K = Keys("zt")
WAIT = 5.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def within(aw: Awaitable[T], timeout: float = WAIT) -> T:
    return await asyncio.wait_for(aw, timeout)


def probe_key(key_expr: str) -> str:
    """A concrete key matched by ``key_expr``."""
    return "/".join("p" if c in ("*", "**") else c for c in key_expr.split("/"))


async def sync(pub: ZenohBus, sub: QueueSubscription, key: str | None = None) -> None:
    """Return once ``sub`` receives what ``pub`` publishes; leaves no probe in ``sub``."""
    key = key or probe_key(sub.key_expr)

    async def go() -> None:
        n = 0
        while True:
            n += 1
            pub.put(key, b"probe-%d" % n)
            if await sub.get_timeout(0.05) is not None:
                break
        pub.put(key, b"probe-final")
        while (await sub.get()).payload != b"probe-final":
            pass

    await within(go())


def is_probe(s: Sample) -> bool:
    return s.payload.startswith(b"probe")


async def collect(sub: QueueSubscription, n: int) -> list[Sample]:
    """The next ``n`` non-probe samples."""

    async def go() -> list[Sample]:
        out: list[Sample] = []
        while len(out) < n:
            s = await sub.get()
            if not is_probe(s):
                out.append(s)
        return out

    return await within(go())


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


async def wait_exit(proc: subprocess.Popen[str], timeout: float) -> int:
    try:
        return await asyncio.wait_for(asyncio.to_thread(proc.wait), timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture
async def net() -> AsyncIterator[tuple[str, ZenohBus, ZenohBus, ZenohBus]]:
    """(endpoint, router, client a, client b)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    # These tests judge matching and order, not congestion: most keys are DROP, and a DROP put
    # that finds the queue full waits only 1 ms (Zenoh's default) before it is lost, which a
    # starved machine exceeds (a wildcard test lost a sample in CI with both cores busy).
    conf = {"transport/link/tx/queue/congestion_control/drop/wait_before_drop": 1_000_000}
    router = await within(ZenohBus.open(mode="router", listen=[ep], config_json=conf))
    a = await within(ZenohBus.open(mode="client", connect=[ep], config_json=conf))
    b = await within(ZenohBus.open(mode="client", connect=[ep], config_json=conf))
    try:
        yield ep, router, a, b
    finally:
        for bus in (b, a, router):
            await within(bus.close())


PATTERNS = [
    "hsurf/zt/modem/*/tx/*",
    "hsurf/zt/modem/**",
    "hsurf/zt/modem/agent1/**",
    "hsurf/*/telemetry/**",
    "hsurf/zt/vehicle/*/cmd",
    "hsurf/zt/sim/truth/*",
    "hsurf/zt/**/status",
    "**/range",
    "hsurf/**",
    "hsurf/zt/*",
]
KEYS = [
    K.modem_tx("agent1", "ping"),
    K.modem_tx("floater", "broadcast"),
    K.modem_rx("agent2", "range"),
    K.modem_rx("agent1", "unicast"),
    K.modem_status("floater"),
    K.vehicle_cmd("agent1"),
    K.vehicle_state("agent1"),
    K.sim_truth("agent3"),
    K.agent_telemetry("agent2"),
    K.floater_schedule(),
    K.operator_command(),
    "hsurf/other/telemetry/agent1/controller",
    "hsurf/zt/modem/agent1",
    "hsurf/zt/x",
    "elsewhere/range",
]


async def test_wildcards_deliver_what_the_in_process_bus_delivers(net) -> None:
    _, _, a, b = net
    ref = InProcessBus()
    ref_subs = [ref.subscribe(p) for p in PATTERNS]
    subs = [b.subscribe(p) for p in PATTERNS]
    for s in subs:
        await sync(a, s)
    for s in subs:  # probes of later subscriptions may match earlier ones
        while (x := s.get_nowait()) is not None:
            assert is_probe(x)
    for k in KEYS:
        ref.put(k, k.encode())
        a.put(k, k.encode())
    for pattern, rs, zs in zip(PATTERNS, ref_subs, subs, strict=True):
        expected = []
        while (x := rs.get_nowait()) is not None:
            expected.append(x)
        got = await collect(zs, len(expected))
        assert sorted(got, key=lambda s: s.key) == sorted(expected, key=lambda s: s.key), pattern
    # nothing more arrives (the only wait here asserts an absence)
    await asyncio.sleep(0.2)
    for pattern, zs in zip(PATTERNS, subs, strict=True):
        extra = [x for x in iter(zs.get_nowait, None) if not is_probe(x)]
        assert extra == [], pattern
    # a session's own publications reach its own subscriptions too
    own = a.subscribe("hsurf/zt/telemetry/**")
    a.put(K.agent_telemetry("agent1"), b"self")
    assert await within(own.get()) == Sample(K.agent_telemetry("agent1"), b"self")


async def test_list_subscription_one_queue_no_duplicates(net) -> None:
    _, _, a, b = net
    exprs = [K.modem_all("agent1"), K.modem_tx_all(), K.vehicle_cmd("agent1"), K.modem_tx_all()]
    sub = b.subscribe(exprs)
    ref = InProcessBus().subscribe(exprs)
    for e in dict.fromkeys(exprs):
        await sync(a, sub, probe_key(e))
    keys = [
        K.modem_tx("agent1", "ping"),
        K.modem_tx("agent2", "ping"),
        K.modem_rx("agent1", "range"),
        K.vehicle_cmd("agent1"),
        K.vehicle_cmd("agent2"),
    ]
    expected = [Sample(k, b"x") for k in keys if ref.matches(k.split("/"))]
    assert len(expected) == 4
    want = {s.key for s in expected}
    seen: set[str] = set()
    for _ in range(5):  # these keys are DROP: a loaded machine may lose one, so send again
        for k in keys:
            a.put(k, b"x")
        got = []
        while (smp := await sub.get_timeout(0.5)) is not None:
            if not is_probe(smp):
                got.append(smp)
        keys_got = [g.key for g in got]
        assert len(keys_got) == len(set(keys_got)), f"duplicate delivery: {keys_got}"
        assert set(keys_got) <= want, f"not subscribed: {set(keys_got) - want}"
        seen |= set(keys_got)
        if seen == want:
            break
    assert seen == want


async def test_bounded_queue_drops_oldest_and_counts(net) -> None:
    _, _, a, b = net
    key = K.operator_command()  # BLOCK: Zenoh itself drops nothing, only the queue does
    sub = b.subscribe(key, maxsize=10)
    await sync(a, sub)
    assert sub.dropped == 0
    for i in range(100):
        a.put(key, b"%d" % i)

    async def until_dropped() -> None:
        while sub.dropped < 90:
            await asyncio.sleep(0.01)

    await within(until_dropped())
    got = [int(x.payload) for x in iter(sub.get_nowait, None)]
    assert got == list(range(90, 100))
    assert sub.dropped == 90


async def test_burst_of_2000_arrives_complete_in_order_in_few_wakeups(net) -> None:
    _, _, a, b = net
    key = K.operator_command()  # a BLOCK key: nothing may be lost
    sub = b.subscribe(key)
    await sync(a, sub)
    w0 = b.wakeups
    n = 2000
    for i in range(n):
        a.put(key, i.to_bytes(4, "big"))
    got = [int.from_bytes(s.payload, "big") for s in await collect(sub, n)]
    assert got == list(range(n))
    assert b.wakeups - w0 < n // 2, "samples must be handed to the loop in batches"


@pytest.mark.parametrize("key", [K.modem_rx("agent1", "range"), K.vehicle_state("agent1")])
async def test_burst_on_a_drop_key_stays_in_order(net, key: str) -> None:
    """DROP keys may lose samples when a queue is full (a busy machine), never reorder them."""
    _, _, a, b = net
    sub = b.subscribe(key)
    await sync(a, sub)
    n = 2000
    for i in range(n):
        a.put(key, i.to_bytes(4, "big"))
    a.put(key, (n).to_bytes(4, "big"))
    got: list[int] = []

    async def until_last() -> None:
        while not got or got[-1] != n:
            got.append(int.from_bytes((await sub.get()).payload, "big"))

    with contextlib.suppress(TimeoutError):  # the last one may be the one dropped
        await within(until_last())
    assert got == sorted(set(got)), "reordered or duplicated"
    assert len(got) >= 50


async def test_one_priority_keeps_order_across_keys(net) -> None:
    _, _, a, b = net
    keys = [K.modem_tx("agent1", "ping"), K.modem_rx("agent2", "range"), K.modem_status("floater")]
    sub = b.subscribe(K.modem_all())
    await sync(a, sub, keys[0])
    for i in range(600):
        a.put(keys[i % 3], b"%d" % i)
    got = []
    while len(got) < 600 and (s := await sub.get_timeout(1.0)) is not None:
        got.append(s)
    # Modem keys are DROP: a busy machine may lose some of a burst, never reorder it.
    seq = [int(s.payload) for s in got]
    assert seq == sorted(set(seq)) and len(seq) >= 50  # (a 600-put burst is not modem traffic)
    assert all(s.key == keys[int(s.payload) % 3] for s in got)


async def test_close_is_idempotent_and_closed_subscriptions_raise(net) -> None:
    ep, _, a, _ = net
    sub = a.subscribe(K.telemetry_all())
    sub.close()
    sub.close()
    with pytest.raises(BusClosed):
        await within(sub.get_timeout(1.0))
    with pytest.raises(StopAsyncIteration):  # get() ends iteration, as on the in-process bus
        await within(sub.get())
    with pytest.raises(KeyExprError):
        a.put(K.modem_tx_all(), b"x")

    async with await within(ZenohBus.open(mode="client", connect=[ep])) as c:
        waiting = c.subscribe(K.modem_all())
        idle = c.subscribe(K.vehicle_cmd_all(), maxsize=3)
        token = c.declare_alive(K.alive("agent9"))
        c.put(K.modem_status("agent9"), b"busy")
        assert await within(waiting.get()) == Sample(K.modem_status("agent9"), b"busy")
        blocked = asyncio.create_task(waiting.get_timeout(30.0))
        await asyncio.sleep(0)
        await within(c.close())
        await within(c.close())
        with pytest.raises(BusClosed):
            await within(blocked)
        with pytest.raises(BusClosed):
            await within(idle.get_timeout(None))
        assert c.closed and c.session.is_closed()
        c.put(K.modem_status("agent9"), b"ignored")  # put after close is a no-op
        token.undeclare()  # already gone; still fine
        with pytest.raises(BusClosed):
            c.subscribe(K.modem_all())
        with pytest.raises(BusClosed):
            c.declare_alive(K.alive("agent9"))
    await within(c.close())  # after __aexit__


async def test_liveliness_appears_and_disappears(net) -> None:
    ep, _, a, b = net
    before = a.declare_alive(K.alive("floater"))
    alive = b.subscribe_alive(K.alive("*"), history=True)
    assert await within(alive.get()) == Sample(K.alive("floater"), ALIVE_UP)
    c = await within(ZenohBus.open(mode="client", connect=[ep]))
    c.declare_alive(K.alive("agent1"))
    assert await within(alive.get()) == Sample(K.alive("agent1"), ALIVE_UP)
    await within(c.close())
    assert await within(alive.get()) == Sample(K.alive("agent1"), ALIVE_DOWN)
    before.undeclare()
    before.undeclare()
    assert await within(alive.get()) == Sample(K.alive("floater"), ALIVE_DOWN)
    late = b.subscribe_alive(K.alive("*"), history=True)  # nothing alive: no history
    a.declare_alive(K.alive("agent2"))
    assert await within(late.get()) == Sample(K.alive("agent2"), ALIVE_UP)
    assert alive.get_nowait() in (None, Sample(K.alive("agent2"), ALIVE_UP))


CHILD_PUBLISHER = r"""
import asyncio, sys
from common.zenoh_bus import ZenohBus

async def main() -> int:
    ep, key, ack_key = sys.argv[1:4]
    bus = await ZenohBus.open(mode="client", connect=[ep])
    try:
        acks = bus.subscribe(ack_key)
        for i in range(200):
            bus.put(key, b"hello %d" % i)
            if await acks.get_timeout(0.05) is not None:
                return 0
        return 3
    finally:
        await bus.close()

sys.exit(asyncio.run(main()))
"""


async def test_a_separate_process_reaches_a_subscriber_here(net) -> None:
    ep, _, _, b = net
    key, ack = K.modem_rx("agent4", "broadcast"), K.operator_command()
    sub = b.subscribe(key)
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD_PUBLISHER, ep, key, ack], env=child_env(), cwd=ROOT, text=True
    )
    try:
        s = await within(sub.get(), 15.0)
        assert s.key == key and s.payload.startswith(b"hello ")

        async def ack_until_exit() -> None:
            while proc.poll() is None:
                b.put(ack, b"ack")
                await asyncio.sleep(0.05)

        await within(ack_until_exit(), 10.0)
    finally:
        rc = await wait_exit(proc, 10.0)
    assert rc == 0


CHILD_OPEN_CLOSE = r"""
import asyncio, sys
from common.zenoh_bus import ZenohBus

async def main() -> None:
    bus = await ZenohBus.open(mode="client", connect=[sys.argv[1]])
    sub = bus.subscribe(["hsurf/zt/**", "hsurf/zt/modem/*/tx/*"], maxsize=5)
    alive = bus.subscribe_alive("hsurf/zt/alive/*")
    bus.declare_alive("hsurf/zt/alive/agent7")
    bus.put("hsurf/zt/modem/agent7/tx/ping", b"1")
    bus.put("hsurf/zt/telemetry/agent7/controller", b"2")
    assert (await asyncio.wait_for(sub.get(), 5)).payload == b"1"
    await asyncio.wait_for(alive.get(), 5)
    await bus.close()
    await bus.close()
    print("closed")

asyncio.run(main())
"""


async def test_the_interpreter_exits_cleanly_after_close(net) -> None:
    ep = net[0]
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD_OPEN_CLOSE, ep],
        env=child_env(),
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
    )
    rc = await wait_exit(proc, 10.0)
    assert proc.stdout is not None
    assert rc == 0 and proc.stdout.read().strip() == "closed"


CHILD_NEVER_CLOSES = r"""
import asyncio, sys
from common.zenoh_bus import ZenohBus

async def main() -> None:
    bus = await ZenohBus.open(mode="client", connect=[sys.argv[1]])
    sub = bus.subscribe("hsurf/zt/**")
    bus.subscribe_alive("hsurf/zt/alive/*")
    bus.declare_alive("hsurf/zt/alive/agent8")
    bus.put("hsurf/zt/modem/agent8/tx/ping", b"1")
    await asyncio.wait_for(sub.get(), 5)
    raise SystemExit(7)  # escapes asyncio.run without closing the bus

asyncio.run(main())
"""


async def test_a_bus_left_open_does_not_hang_interpreter_exit(net) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD_NEVER_CLOSES, net[0]], env=child_env(), cwd=ROOT, text=True
    )
    assert await wait_exit(proc, 10.0) == 7


def test_qos_table() -> None:
    cc, prio = zenoh.CongestionControl, zenoh.Priority
    for key in [
        K.modem_tx("agent1", "ping"),
        K.modem_rx("floater", "range"),
        K.modem_status("agent2"),
    ]:
        assert qos_for(key) == (cc.DROP, prio.REAL_TIME, True)
    assert qos_for(K.operator_command()) == (cc.BLOCK, prio.INTERACTIVE_HIGH, True)
    assert qos_for(K.vehicle_cmd("agent1")) == (cc.DROP, prio.INTERACTIVE_HIGH, True)
    assert qos_for(K.vehicle_state("agent1")) == (cc.DROP, prio.DATA, False)
    for key in [K.agent_telemetry("agent1"), K.floater_schedule(), K.sim_truth("agent1")]:
        assert qos_for(key) == (cc.DROP, prio.DATA_LOW, False)
    assert qos_for("somewhere/else") == (cc.DROP, prio.DATA, False)


def test_make_config_checks_its_arguments() -> None:
    conf = make_config(
        mode="client",
        connect=["tcp/127.0.0.1:7447"],
        user="u",
        password="p",
        config_json={"timestamping/enabled": True},
    )
    assert "tcp/127.0.0.1:7447" in conf.get_json("connect/endpoints")
    assert "false" in conf.get_json("scouting/multicast/enabled")
    with pytest.raises(ValueError):
        make_config(mode="server")
    with pytest.raises(ValueError):
        make_config(user="u")
    with pytest.raises(zenoh.ZError):
        make_config(config_json={"no/such/setting": 1})
