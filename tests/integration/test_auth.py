"""Authenticated acoustic commands (common/auth.py) and a rogue modem (emulator/rogue.py)."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from acoustic_channel_emulator.rogue import RogueService
from common import acoustic, auth
from common import messages as m
from common.clock import VirtualClock, run_on
from common.config import ConfigError, load
from common.keys import Keys, agent_node
from hsurf.simulation import Swarm, in_process, run_scenario

KEY_HEX = "00112233445566778899aabbccddeeff"
KEY = bytes.fromhex(KEY_HEX)


def _entries(n: int) -> tuple[acoustic.BroadcastEntry, ...]:
    return tuple(acoustic.BroadcastEntry(agent_id=i, seq=i % 4, range_m=10.0 + i,
                                         range_rate_mps=0.1, age_s=0.5) for i in range(1, n + 1))


@pytest.mark.parametrize(("op", "plain", "sealed"), [
    (None, 12, 10), ("start", 11, 10), ("set_behaviour", 10, 8), ("set_shape", 10, 8)])
def test_cost_in_entries_per_broadcast(op: str | None, plain: int, sealed: int) -> None:
    cmd = None if op is None else acoustic.Command(seq=1, target=0, op=op,
                                                   behaviour="heb-milling", shape="circle",
                                                   a_m=20.0)
    assert acoustic.broadcast_capacity(cmd) == plain
    assert auth.capacity(cmd, "all") == sealed
    assert auth.capacity(cmd, "commands") == (plain if cmd is None else sealed)
    b = acoustic.Broadcast(seq=7, entries=_entries(sealed), command=cmd)
    data = auth.seal(b, KEY, "sim", 5)
    assert len(data) == len(acoustic.encode_broadcast(b)) + auth.OVERHEAD_BYTES <= 64
    plain = acoustic.decode(acoustic.encode_broadcast(b))
    assert auth.open_packet(data, KEY, "sim", 4) == (plain, 5)
    with pytest.raises(acoustic.AcousticCodecError):
        auth.seal(acoustic.Broadcast(seq=7, entries=_entries(sealed + 1), command=cmd),
                  KEY, "sim", 5)


def test_rejections_bad_mac_replay_other_fleet_and_tamper() -> None:
    b = acoustic.Broadcast(seq=1, entries=_entries(3),
                           command=acoustic.Command(seq=3, target=0, op="stop"))
    data = auth.seal(b, KEY, "sim", 100)
    assert auth.open_packet(data, KEY, "sim", None)[1] == 100
    with pytest.raises(auth.AuthError, match="replay"):
        auth.open_packet(data, KEY, "sim", 100)
    with pytest.raises(auth.AuthError, match="bad_mac"):
        auth.open_packet(data, KEY, "other-fleet", None)
    with pytest.raises(auth.AuthError, match="bad_mac"):
        auth.open_packet(data, b"\x01" * 16, "sim", None)
    for i in range(len(data)):
        t = bytearray(data)
        t[i] ^= 0x04
        with pytest.raises(auth.AuthError):
            auth.open_packet(bytes(t), KEY, "sim", None)
    with pytest.raises(auth.AuthError, match="malformed"):
        auth.open_packet(data[:5], KEY, "sim", None)
    # The plain codec still rejects the new types, and its own are unchanged.
    with pytest.raises(acoustic.AcousticCodecError):
        acoustic.decode(data)
    assert acoustic.encode_broadcast(b)[0] == 0x21


@pytest.mark.parametrize(("over", "field"), [
    ({"security.auth": "maybe"}, "security.auth"),
    ({"security.auth": "all", "security.key_hex": "abcd"}, "security.key_hex"),
    ({"security.auth": "all", "security.key_hex": "zz" * 16}, "security.key_hex"),
])
def test_security_config_is_validated(over: dict, field: str) -> None:
    with pytest.raises(ConfigError) as e:
        load(None, over)
    assert e.value.field == field


def _rogue_run(mode: str, duration: float = 150.0) -> tuple[Swarm, RogueService, dict]:
    cfg = load(None, {"agents": 3, "duration_s": duration, "output.figure": False,
                      "security.auth": mode, "security.key_hex": KEY_HEX})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    keys = Keys(cfg.fleet)
    rogue = RogueService(bus, clock, keys, [agent_node(i) for i in (1, 2, 3)], start_s=30.0,
                         period_s=10.0)
    seen: dict[str, Any] = {}

    async def operator() -> None:
        for t, op in ((40.0, "stop"), (70.0, "start")):  # the legitimate operator
            if t >= duration - 1.0:
                break
            await clock.sleep_until(t)
            bus.put(keys.operator_command(), m.OperatorCommand(t=t, op=op).encode())
        await clock.sleep_until(duration - 1.0)
        seen["states"] = [a.state for a in swarm.agents]
        seen["cmd_seq"] = [a.cmd_seq for a in swarm.agents]

    async def main() -> None:
        tasks = [asyncio.create_task(rogue.run()), asyncio.create_task(operator())]
        await swarm.run(cfg.duration_s)
        rogue.stop()
        await asyncio.wait_for(asyncio.gather(*tasks), 5.0)

    run_on(loop, main())
    return swarm, rogue, seen


def test_rogue_modem_is_obeyed_without_authentication() -> None:
    _swarm, rogue, seen = _rogue_run("off", duration=60.0)
    assert rogue.sent["forged_plain"] > 0
    assert seen["states"] == ["aborted"] * 3  # the threat is real


@pytest.mark.parametrize("mode", ["commands", "all"])
def test_no_agent_obeys_the_rogue_and_rejections_are_counted(mode: str) -> None:
    swarm, rogue, seen = _rogue_run(mode)
    assert all(rogue.sent[k] > 0 for k in rogue.sent), rogue.sent
    # The operator's stop and start were obeyed, nothing of the rogue's.
    assert seen["states"] == ["running"] * 3
    assert seen["cmd_seq"] == [2, 2, 2]
    for a in swarm.agents:
        rej = a.auth_rejected
        assert rej.get("replay", 0) > 0 and rej.get("bad_mac", 0) > 0, rej
        if mode == "commands":
            assert rej.get("unauthenticated_command", 0) > 0
        else:
            assert rej.get("unauthenticated", 0) > 0
        assert a.updates > 30  # kept ranging under attack
        assert a.failsafe_log == []


def test_authentication_costs_no_range_updates_for_three_agents() -> None:
    base = {"agents": 3, "duration_s": 200, "output.figure": False}
    off = run_scenario(load(None, base)).metrics["counters"]
    on = run_scenario(load(None, {**base, "security.auth": "all",
                                  "security.key_hex": KEY_HEX})).metrics["counters"]
    assert on["range_updates_per_agent"] == off["range_updates_per_agent"]
    assert on["broadcasts"] == off["broadcasts"]
