"""The serial drivers on an open bus: a put on ``hsurf/<fleet>/modem/*/tx/ping`` once crashed the
Floater and both agents under ``hsurf sim --hil`` (the modem driver looked the key up outside its
error handling). Now every wildcard or foreign key is counted (``bad_key``) and ignored: no
transmission, no thrust, no crash, and the driver still serves its own keys afterwards."""

from __future__ import annotations

import math

import pytest
from driver_rig import Rig, until, wait_for

from common import messages as m
from tests.attacks import inject, wildcard_forms


@pytest.mark.parametrize("kind", ["s2c", "micromodem"])
async def test_modem_driver_counts_and_ignores_wildcard_requests(rig_factory, kind: str) -> None:
    rig: Rig = await rig_factory()
    _, fl = await rig.modem("floater", kind)
    _, a1 = await rig.modem("agent1", kind)
    await until(lambda: fl.link.connected and a1.link.connected)
    ping = m.PingRequest(dst="agent1", t=rig.clock.now(), timeout_s=2.0).encode()
    bcast = m.BroadcastRequest(payload=b"forged").encode()
    reached = 0
    for key, payload in ((rig.keys.modem_tx("floater", "ping"), ping),
                         (rig.keys.modem_tx("floater", "broadcast"), bcast)):
        for form in wildcard_forms(key):
            reached += inject(rig.bus, form, payload)  # only the drivers subscribe yet
    # Subscribed before the drivers run again: whatever they would transmit, these hear.
    heard = rig.bus.subscribe(rig.keys.modem_rx("agent1", "broadcast"))
    rng = rig.bus.subscribe(rig.keys.modem_rx("floater", "range"))
    assert reached > 0
    await until(lambda: fl.errors.counts["bad_key"] + a1.errors.counts["bad_key"] >= reached)
    assert fl.errors.counts["bad_key"] + a1.errors.counts["bad_key"] == reached
    # The driver is alive and serves its own, concrete keys; what the air carried first is
    # the real ping and the real broadcast (a forged one would have gone out before them).
    rig.bus.put(rig.keys.modem_tx("floater", "ping"), ping)
    ev = m.decode(m.RangeEvent, (await wait_for(rng)).payload)
    assert ev.peer == "agent1" and not ev.timeout and ev.range_m is not None
    rig.bus.put(rig.keys.modem_tx("floater", "broadcast"), m.BroadcastRequest(
        payload=b"real").encode())
    assert m.decode(m.BroadcastEvent, (await wait_for(heard)).payload).payload == b"real"


async def test_vehicle_link_never_drives_on_a_wildcard_command(rig_factory) -> None:
    rig: Rig = await rig_factory()
    _dev, drv = await rig.vehicle()
    await until(lambda: drv.acked_config is not None)
    full = m.VehicleCommand(t=rig.clock.now(), surge_n=1.0, heading_rad=math.pi,
                            depth_m=0.0).encode()
    reached = sum(inject(rig.bus, f, full) for f in wildcard_forms(rig.keys.vehicle_cmd("agent1")))
    assert reached > 0
    await until(lambda: drv.errors.counts["bad_key"] >= reached)
    assert float(rig.world.plant.surge_n[rig.world.index["agent1"]]) == 0.0
    assert drv.errors.counts["bad_key"] == reached
    # Its own key still drives it.
    rig.bus.put(rig.keys.vehicle_cmd("agent1"), m.VehicleCommand(
        t=rig.clock.now(), surge_n=0.5, heading_rad=0.0, depth_m=1.0).encode())
    await until(lambda: float(rig.world.plant.surge_n[rig.world.index["agent1"]]) == 0.5)
