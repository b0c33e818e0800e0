"""What carrying the agents' status replies costs the TDMA cycle, per modem.

A ping's slot ends when the Floater's driver publishes its range (the scheduler then broadcasts).
In virtual time, over an in-memory serial line whose emulated modems pace their lines at 19200
baud (``tests/drivers/memory_rig.py``), the Floater pings one agent 20 times, and the time from
the ping request to the range event is measured:

* Micro-Modem, no ``tx/reply``: the driver holds the range for a status that never comes (the
  whole window: mini-packet airtime + 2 tt + 0.3 s margin);
* Micro-Modem with ``tx/reply``: the agent's mini-packet follows its answer; the range goes out
  when it arrives;
* the same ping without any status hold (the range published at ``$CAMPR``): the reference;
* the whole status (heading, depth and flags too) by an uplink poll after that ping
  (``MicroModemDriver.poll``: the Floater's cycle init, the agent's data packet): the ping
  without hold plus the time from the poll to the status's ``rx/unicast``.

Then the cost on the whole TDMA cycle of the status polls the Floater's scheduler gives a slot
of their own (``SchedulerConfig.poll_every``): the real Floater service pings agent1 (50 m) and
agent2 (40 m) over the same rig for ``--duration`` simulated seconds, polling one agent every
``poll_every`` cycles (0: never), and the mean cycle is printed side by side.

    python benchmarks/bench_status_reply.py [--pings 20] [--duration 300]   (the pool profile)
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "drivers"))

from memory_rig import Bench, next_sample, run_bench
from test_floater_polls import run_floater

from common import acoustic
from common import messages as m
from common.clock import VirtualTimeLoop


def measure(pings: int, *, reply: bool, hold: bool) -> list[float]:
    out: list[float] = []

    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        fl = b.modem("floater")
        if not hold:
            fl._reply_expected = lambda: False  # type: ignore[method-assign]
        b.modem("agent1")
        rng = b.bus.subscribe(b.keys.modem_rx("floater", "range"))
        await asyncio.sleep(1.0)
        if reply:
            st = acoustic.StatusReply(behaviour=acoustic.BEHAVIOURS[0],
                                      state=acoustic.AGENT_STATES[1], cmd_seq=7,
                                      heading_rad=0.0, depth_m=0.0, flags=0)
            b.put("agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
            await asyncio.sleep(0.1)
        for _ in range(pings):
            t0 = b.clock.now()
            b.put("floater", "ping", m.PingRequest(dst="agent1", timeout_s=2.0))
            ev = m.decode(m.RangeEvent, (await next_sample(rng)).payload)
            assert not ev.timeout
            assert (ev.payload is not None) == (reply and hold)
            out.append(b.clock.now() - t0)
            await asyncio.sleep(1.5)
        await b.close()

    run_bench(main)
    return out


def measure_poll(pings: int) -> list[float]:
    """Uplink polls of agent1's whole status: the poll -> the status's rx/unicast, each."""
    out: list[float] = []

    async def main(loop: VirtualTimeLoop) -> None:
        b = Bench(loop)
        fl = b.modem("floater")
        b.modem("agent1")
        uni = b.bus.subscribe(b.keys.modem_rx("floater", "unicast"))
        await asyncio.sleep(1.0)
        st = acoustic.StatusReply(behaviour=acoustic.BEHAVIOURS[0],
                                  state=acoustic.AGENT_STATES[1], cmd_seq=7,
                                  heading_rad=1.0, depth_m=1.5, flags=1)
        b.put("agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(st)))
        await asyncio.sleep(0.1)
        for _ in range(pings):
            t0 = b.clock.now()
            assert fl.poll("agent1")
            ev = m.decode(m.UnicastEvent, (await next_sample(uni)).payload)
            assert ev.payload == acoustic.encode_status(st)
            out.append(b.clock.now() - t0)
            await asyncio.sleep(1.5)
        await b.close()

    run_bench(main)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pings", type=int, default=20)
    ap.add_argument("--duration", type=float, default=300.0)
    a = ap.parse_args()
    rows: list[tuple[str, Any]] = []
    ref = statistics.median(measure(a.pings, reply=False, hold=False))
    for name, reply, hold in (("no status hold (reference)", False, False),
                              ("status by mini-packet", True, True),
                              ("hold, agent sends no status", False, True)):
        med = statistics.median(measure(a.pings, reply=reply, hold=hold))
        rows.append((name, med))
    rows.append(("whole status by uplink poll after the ping",
                 ref + statistics.median(measure_poll(a.pings))))
    print("| Micro-Modem, pool profile, agent at 50 m | ping -> range, median (s) "
          "| cost on the slot (s) |")
    print("|---|---|---|")
    for name, med in rows:
        print(f"| {name} | {med:.3f} | {med - ref:+.3f} |")
    print()
    print(f"| Floater service, 2 agents, {a.duration:.0f} s | mean cycle (s) | vs no polls "
          "| polls answered / sent | whole statuses a minute |")
    print("|---|---|---|---|---|")
    base = None
    for every in (0, 10, 3, 1):
        r = run_floater(every, a.duration)
        cyc = r["mean_cycle_s"]
        base = cyc if base is None else base
        rate = 60.0 * r["answered"] / a.duration
        print(f"| poll_every = {every} | {cyc:.3f} | {cyc / base - 1:+.1%} "
              f"| {r['answered']} / {r['polls']} | {rate:.1f} |")


if __name__ == "__main__":
    main()
