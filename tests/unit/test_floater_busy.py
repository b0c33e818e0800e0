"""A modem that refuses pings as busy (still in an earlier exchange whose answer came after the
Floater's deadline: a slow serial line, a loaded host) must not make the Floater spend its
cycle in a burst of refused pings. Seen under ``hsurf sim --hil s2c`` on a loaded machine: 451
ping attempts to one agent in 40 simulated s, 3 % answered."""

from __future__ import annotations

import asyncio
import itertools

import pytest

from acoustic_channel_emulator.channel import get_profile
from common import messages as m
from common.bus import InProcessBus
from common.clock import VirtualClock, VirtualTimeLoop, run_on
from common.config import load
from common.keys import Keys
from floater.scheduler import SchedulerConfig
from hsurf.simulation import floater_service

BUSY_RETRY_S = SchedulerConfig(agents=(1,)).busy_retry_s

K = Keys("fb")


async def _run(refuse_until: float, until: float,
               reason: str = "busy: ping pending") -> tuple[list[float], int]:
    cfg = load(None, {"agents": 2, "fleet": "fb"})
    bus = InProcessBus()
    clock = VirtualClock(asyncio.get_running_loop())
    floater = floater_service(cfg, bus, clock, K, get_profile(cfg.profile, **cfg.channel))
    pings = bus.subscribe(K.modem_tx("floater", "ping"))
    sent: list[float] = []

    async def modem() -> None:
        """Refuses every ping as busy until ``refuse_until``, then answers none (timeouts)."""
        while True:
            s = await pings.get()
            now = clock.now()
            sent.append(now)
            req = m.decode(m.PingRequest, s.payload)
            if len(sent) > 2000:  # a burst at one instant (virtual time would stand still)
                continue
            if now < refuse_until:
                bus.put(K.modem_status("floater"), m.ModemStatus(
                    state="error", t=now, reason=reason).encode())
                bus.put(K.modem_rx("floater", "range"),
                        m.RangeEvent(peer=req.dst, t=now, timeout=True).encode())

    tasks = [asyncio.create_task(floater.run()), asyncio.create_task(modem())]
    while clock.now() < until and len(sent) < 10_000:
        await asyncio.sleep(0.5)
    floater.stop()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return sent, floater.busy_retries


@pytest.mark.parametrize("reason", ["busy: ping pending", "not connected"])
def test_busy_refusals_hold_the_next_ping_back(reason: str) -> None:
    """``not connected``: the modem driver without its port (a HIL start-up before the pty
    exists, a serial link reconnecting) refuses at once; before, the Floater pinged again at
    once (60 refused pings in 0.7 s at the start of a Micro-Modem HIL run)."""
    sent, retries = run_on(VirtualTimeLoop(0.0), _run(refuse_until=10.0, until=20.0,
                                                      reason=reason))
    refused = [t for t in sent if t < 10.0]
    # One ping per BUSY_RETRY_S while the modem is busy, not a burst at one instant.
    assert len(refused) <= 10.0 / BUSY_RETRY_S + 1, refused[:20]
    assert all(b - a >= BUSY_RETRY_S - 1e-9 for a, b in itertools.pairwise(refused))
    assert retries == len(refused)
    assert any(t >= 10.0 for t in sent)  # and it goes on pinging once the modem is free
