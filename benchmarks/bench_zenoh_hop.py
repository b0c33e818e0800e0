"""Latency of one Zenoh hop between two services in separate processes, over a router.

Three processes on loopback: this one runs the embedded router, a child ``echo`` service answers
every ping, a child ``ping`` service publishes its clock, waits for the echo and records
``round trip / 2`` (one hop = service -> router -> service, asyncio hand-over included, since
that is what a service sees). Sequential ping-pong, ``--n`` samples after ``--warmup``, for two
QoS classes of :func:`common.zenoh_bus.qos_for`: a modem key (BLOCK, REAL_TIME, express) and a
telemetry key (DROP, DATA_LOW, batched). Prints a markdown table.
Usage: ``python benchmarks/bench_zenoh_hop.py [--n 2000] [--warmup 200] [--port 0]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

from common.keys import Keys
from common.zenoh_bus import ZenohBus, qos_for

K = Keys("bench")
CLASSES = {
    "modem (BLOCK, REAL_TIME, express)": (
        K.modem_tx("agent1", "unicast"),
        K.modem_rx("agent1", "unicast"),
    ),
    "telemetry (DROP, DATA_LOW, batched)": (
        K.agent_telemetry("agent1"),
        K.agent_telemetry("agent2"),
    ),
}
PAD = b"\0" * 48  # about one 64-byte acoustic packet in all


async def echo(ep: str) -> None:
    async with await ZenohBus.open(mode="client", connect=[ep]) as bus:
        pairs = list(CLASSES.values())
        sub = bus.subscribe([ping for ping, _ in pairs])
        pong_of = dict(pairs)
        async for s in sub:
            if s.payload == b"stop":
                return
            bus.put(pong_of[s.key], s.payload)


async def ping(ep: str, n: int, warmup: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    async with await ZenohBus.open(mode="client", connect=[ep]) as bus:
        for name, (ping_key, pong_key) in CLASSES.items():
            sub = bus.subscribe(pong_key)
            # until the echo service answers (its subscription has reached the router)
            while True:
                bus.put(ping_key, b"hello")
                if await sub.get_timeout(0.1) is not None:
                    break
            await asyncio.sleep(0.2)
            while sub.get_nowait() is not None:
                pass
            hops: list[float] = []
            for i in range(warmup + n):
                t0 = time.perf_counter_ns()
                bus.put(ping_key, i.to_bytes(4, "big") + t0.to_bytes(8, "big") + PAD)
                while True:
                    s = await asyncio.wait_for(sub.get(), 5.0)
                    if int.from_bytes(s.payload[:4], "big") == i:
                        break
                t1 = time.perf_counter_ns()
                sent = int.from_bytes(s.payload[4:12], "big")
                if i >= warmup:
                    hops.append((t1 - sent) / 2e3)  # microseconds
            out[name] = hops
            sub.close()
        bus.put(next(iter(CLASSES.values()))[0], b"stop")
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def orchestrate(n: int, warmup: int, port: int) -> dict[str, list[float]]:
    ep = f"tcp/127.0.0.1:{port or free_port()}"
    me = [sys.executable, str(Path(__file__).resolve())]
    async with await ZenohBus.open(mode="router", listen=[ep]):
        echoer = subprocess.Popen([*me, "--role", "echo", "--endpoint", ep])
        try:
            pinger = subprocess.Popen(
                [*me, "--role", "ping", "--endpoint", ep, "--n", str(n), "--warmup", str(warmup)],
                stdout=subprocess.PIPE,
                text=True,
            )
            stdout, _ = await asyncio.to_thread(pinger.communicate, timeout=300)
            if pinger.returncode != 0:
                raise SystemExit(f"ping service failed with code {pinger.returncode}")
            await asyncio.to_thread(echoer.wait, 10)
        finally:
            if echoer.poll() is None:
                echoer.kill()
    return json.loads(stdout)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--role", choices=["orchestrate", "echo", "ping"], default="orchestrate")
    ap.add_argument("--endpoint", default="")
    a = ap.parse_args()
    if a.role == "echo":
        asyncio.run(echo(a.endpoint))
        return
    if a.role == "ping":
        print(json.dumps(asyncio.run(ping(a.endpoint, a.n, a.warmup))))
        return
    res = asyncio.run(orchestrate(a.n, a.warmup, a.port))
    print(
        f"# one hop over an embedded router on loopback: "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, eclipse-zenoh {version('eclipse-zenoh')}, "
        f"N={a.n} ping-pongs (round trip / 2)"
    )
    print("| key class | median (us) | p99 (us) | min (us) | max (us) |")
    print("|---|---|---|---|---|")
    for name, hops in res.items():
        qos = qos_for(CLASSES[name][0])
        assert qos == qos_for(CLASSES[name][1])
        p99 = statistics.quantiles(hops, n=100)[98]
        print(
            f"| {name} | {statistics.median(hops):.0f} | {p99:.0f} | {min(hops):.0f} "
            f"| {max(hops):.0f} |"
        )


if __name__ == "__main__":
    main()
