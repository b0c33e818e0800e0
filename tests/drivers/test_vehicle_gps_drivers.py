"""The ESP32 vehicle link and the Floater's GPS against emulated devices on ptys."""

from __future__ import annotations

import math

import pytest
from driver_rig import Rig, until, wait_for

from common import messages as m
from common.protocols import esp32


def _cmd(rig: Rig, surge: float, heading: float, depth: float = 1.0, node: str = "agent1") -> None:
    rig.bus.put(rig.keys.vehicle_cmd(node), m.VehicleCommand(
        t=rig.clock.now(), surge_n=surge, heading_rad=heading, depth_m=depth).encode())


def _surge(rig: Rig, node: str = "agent1") -> float:
    return float(rig.world.plant.surge_n[rig.world.index[node]])


async def test_commands_reach_the_plant_and_telemetry_comes_back(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, drv = await rig.vehicle()
    states = rig.bus.subscribe(rig.keys.vehicle_state("agent1"))
    await until(lambda: drv.acked_config is not None)
    assert drv.acked_config.telemetry_period_ms == 200  # 5 Hz state, set by CONFIG
    _cmd(rig, 0.5, math.pi / 2, 1.5)
    st = m.decode(m.VehicleState, (await wait_for(
        states, lambda s: m.decode(m.VehicleState, s.payload).thrust_n > 0)).payload)
    assert st.thrust_n == pytest.approx(0.5)
    assert st.depth_m == pytest.approx(1.5)
    assert st.battery_v == pytest.approx(15.5)
    assert st.faults == 0
    assert _surge(rig) == pytest.approx(0.5)
    # The heading slews towards the command (20 deg/s): east within a few simulated seconds.
    await wait_for(states, lambda s: abs(m.decode(m.VehicleState, s.payload).heading_rad
                                         - math.pi / 2) < 0.01, timeout_s=3.0)
    # Heartbeats keep it alive between commands (200 ms); the ESP32's failsafe never fires.
    await until(lambda: drv.counts["heartbeats"] >= 5)
    assert dev.failsafes == 0 and not dev.timed_out
    # The ESP32 resets (BOOT): the driver answers with zero thrust and its CONFIG again.
    acked = drv.acked_config
    dev.boot()
    await until(lambda: drv.boot is not None and drv.acked_config is not acked)
    assert drv.boot.protocol_version == esp32.PROTOCOL_VERSION
    await until(lambda: not dev.timed_out)  # its zero-thrust COMMAND arrived
    assert _surge(rig) == 0.0


async def test_thrust_goes_to_zero_when_the_link_is_lost(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, drv = await rig.vehicle()
    states = rig.bus.subscribe(rig.keys.vehicle_state("agent1"))
    await until(lambda: drv.acked_config is not None)
    _cmd(rig, 0.5, 0.0)
    await until(lambda: _surge(rig) == 0.5)
    dev.cut()  # the host's TX wire breaks: no COMMAND nor HEARTBEAT reaches the ESP32
    st = m.decode(m.VehicleState, (await wait_for(
        states, lambda s: m.decode(m.VehicleState, s.payload).faults & 1, timeout_s=3.0)).payload)
    assert st.faults & esp32.Fault.COMMAND_TIMEOUT
    assert st.thrust_n == 0.0 and _surge(rig) == 0.0
    assert dev.failsafes == 1
    # Commands still sent meanwhile go nowhere: thrust stays zero until the wire is back.
    _cmd(rig, 0.5, 0.0)
    dev.cut(False)
    _cmd(rig, 0.5, 0.0)
    await until(lambda: _surge(rig) == 0.5)


async def test_port_lost_then_back_starts_with_zero_thrust(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, drv = await rig.vehicle()
    await until(lambda: drv.acked_config is not None)
    _cmd(rig, 0.5, 0.0)
    await until(lambda: _surge(rig) == 0.5)
    dev.endpoint.unplug()
    await until(lambda: _surge(rig) == 0.0, timeout_s=3.0)  # the ESP32's failsafe
    dev.endpoint.replug()
    await until(lambda: drv.link.connects == 2)
    await until(lambda: dev.commands >= 2 and not dev.timed_out)
    assert _surge(rig) == 0.0  # the first command after the reconnection is zero thrust
    _cmd(rig, 0.5, 0.0)
    await until(lambda: _surge(rig) == 0.5)


async def test_stop_commands_zero_thrust_first(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, drv = await rig.vehicle()
    await until(lambda: drv.acked_config is not None)
    _cmd(rig, 0.5, 1.0)
    await until(lambda: _surge(rig) == 0.5)
    n = dev.commands
    drv.stop()
    await until(lambda: dev.commands == n + 1)
    assert _surge(rig) == 0.0 and not dev.timed_out  # commanded, not the failsafe
    assert dev.depth_cmd == 0.0  # and surfacing


async def test_bus_watchdog_stops_the_vehicle(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, drv = await rig.vehicle(cmd_timeout_s=1.0)
    await until(lambda: drv.acked_config is not None)
    _cmd(rig, 0.5, 1.0)
    await until(lambda: _surge(rig) == 0.5)
    # The controller goes silent: after 1 s (simulated) the driver itself commands zero.
    await until(lambda: drv.counts["watchdog"] == 1, timeout_s=2.0)
    await until(lambda: _surge(rig) == 0.0)
    assert not dev.timed_out  # the link stays alive: telemetry keeps coming


async def test_garbled_frames_are_counted_and_survived(rig_factory) -> None:
    rig: Rig = await rig_factory()
    dev, drv = await rig.vehicle()
    await until(lambda: drv.acked_config is not None)
    good = dev.codec.send(dev.telemetry())
    body = bytes((esp32.MsgType.TELEMETRY, 9)) + bytes(31)
    bad_crc = b"\x00" + esp32.cobs_encode(body + b"\x12\x34") + b"\x00"
    dev.endpoint.write(b"\x00\x01\x02\x03\x00" + bad_crc + b"\x11" * 80 + b"\x00" + good)
    await until(lambda: {"device_bad_crc", "device_too_long"} <= set(drv.errors.counts))
    n = drv.counts["telemetry"]
    await until(lambda: drv.counts["telemetry"] > n + 2)


async def test_serial_gps_gives_local_xy_of_the_floater(rig_factory) -> None:
    rig: Rig = await rig_factory(floater_velocity=(0.3, -0.4))
    datum = (43.7, 10.4)
    dev, drv = await rig.gps(datum)
    gps = rig.bus.subscribe(rig.keys.floater_gps())
    await until(lambda: drv.link.connected)
    dev.endpoint.write(b"$GPRMC,120000.00,A,4342.0000,N*00\r\n\xff\xfe junk\n$GPGSV,1,1,00*79\r\n")
    fixes = [m.decode(m.GpsFix, (await wait_for(gps)).payload) for _ in range(3)]
    assert drv.errors.counts["device_bad_checksum"] == 1  # counted, and the fixes go on
    for f in fixes:
        t = f.t_fix - 1_704_067_200.0  # the emulated receiver's clock starts at t = 0
        assert f.x == pytest.approx(0.3 * t, abs=0.01)
        assert f.y == pytest.approx(-0.4 * t, abs=0.01)
        assert f.speed_mps == pytest.approx(0.5, abs=0.01)
        assert f.source == "serial"
    assert fixes[2].sats == 10 and fixes[2].hdop == pytest.approx(0.8)  # of the latest GGA
    # One fix per epoch (2 Hz), dated at the epoch as a receiver does: what the sentences say,
    # not when the host got to send them (a loaded machine delays those, not these).
    epochs = [(f.t_fix - 1_704_067_200.0) / 0.5 for f in fixes]
    assert epochs == pytest.approx([round(e) for e in epochs], abs=1e-6)
    assert [round(e) for e in epochs] == list(range(round(epochs[0]), round(epochs[0]) + 3))
