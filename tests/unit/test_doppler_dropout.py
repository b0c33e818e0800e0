"""A Doppler the channel drops is missing, not 0.0, for the agents' Doppler and fused range rates.

The serial path (the emulated modems' ``nan`` -> the drivers' ``rx/broadcast`` without
``doppler_mps``) is ``tests/drivers/test_micromodem_driver.py``; here the in-process swarm: with
every Doppler dropped an agent makes no Doppler update at all (a 0.0 taken for a measurement
would make one per broadcast) and still ranges and fences on its differenced pairs (fused)."""

from __future__ import annotations

import math

import pytest

from common import messages as m
from common.config import load
from hsurf.simulation import run_scenario


@pytest.mark.parametrize("range_rate", ["doppler", "fused"])
def test_dropped_dopplers_make_no_doppler_updates(range_rate: str) -> None:
    cfg = load(None, {"agents": 2, "duration_s": 200.0, "range_rate": range_rate,
                      "channel.doppler": True, "channel.doppler_dropout_prob": 1.0,
                      "output.figure": False})
    met = run_scenario(cfg).metrics
    c = met["counters"]
    assert c["channel"]["doppler_dropouts"] > 50
    assert c["doppler_updates_per_agent"] == {"agent1": 0, "agent2": 0}
    assert all(n > 10 for n in c["range_updates_per_agent"].values())



def test_a_nan_doppler_never_reaches_the_bus() -> None:
    """A modem's ``nan`` stops at its driver: the messages refuse a non-finite Doppler."""
    ev = m.BroadcastEvent(src="floater", payload=b"\x11\x00", t=1.0, doppler_mps=math.nan)
    with pytest.raises(m.MessageError):
        m.decode(m.BroadcastEvent, ev.encode())
