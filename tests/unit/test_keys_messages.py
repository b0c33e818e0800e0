"""Key expressions and bus messages: defined once, validated, round-tripped."""

from __future__ import annotations

import math

import msgpack
import pytest

from common import messages as m
from common.bus import matches
from common.keys import KeyError_, Keys, agent_id_of, agent_node, parse_modem_key


def test_modem_keys_are_the_briefs_table() -> None:
    k = Keys("fleetA")
    assert k.modem_tx("floater", "ping") == "hsurf/fleetA/modem/floater/tx/ping"
    assert k.modem_tx("agent3", "broadcast") == "hsurf/fleetA/modem/agent3/tx/broadcast"
    assert k.modem_rx("agent1", "range") == "hsurf/fleetA/modem/agent1/rx/range"
    assert k.modem_status("agent12") == "hsurf/fleetA/modem/agent12/status"
    assert matches(k.modem_tx_all(), k.modem_tx("agent7", "unicast"))
    assert not matches(k.modem_tx_all(), k.modem_rx("agent7", "unicast"))
    assert parse_modem_key(k.modem_rx("agent2", "broadcast"), "fleetA") == (
        "agent2", "rx", "broadcast")


@pytest.mark.parametrize("bad", ["agent0", "agent01", "Agent1", "floater2", "agent1000", ""])
def test_bad_nodes_refused(bad: str) -> None:
    with pytest.raises(KeyError_):
        Keys("f").modem_status(bad)


def test_bad_fleet_and_kinds_refused() -> None:
    with pytest.raises(KeyError_):
        Keys("a/b")
    with pytest.raises(KeyError_):
        Keys("f").modem_tx("floater", "shout")
    with pytest.raises(KeyError_):
        parse_modem_key("hsurf/f/modem/floater/rx/shout", "f")
    assert agent_id_of(agent_node(42)) == 42


def test_messages_round_trip_and_omit_none() -> None:
    ev = m.RangeEvent(peer="agent1", t=12.5, range_m=30.2, travel_time_s=0.04)
    d = msgpack.unpackb(ev.encode())
    assert d == {"peer": "agent1", "t": 12.5, "range_m": 30.2, "travel_time_s": 0.04}
    assert m.decode(m.RangeEvent, ev.encode()) == ev
    to = m.RangeEvent(peer="agent1", t=3.0, timeout=True)
    assert m.decode(m.RangeEvent, to.encode()) == to


@pytest.mark.parametrize(
    ("payload", "words"),
    [
        (msgpack.packb({"peer": "agent1"}), "lacks required field 't'"),
        (msgpack.packb({"peer": "agent1", "t": "now", "range_m": 1.0}), "t = 'now'"),
        (msgpack.packb({"peer": "agent1", "t": 1.0}), "range_m or timeout"),
        (msgpack.packb({"peer": "agent1", "t": math.inf, "range_m": 1.0}), "not finite"),
        (msgpack.packb([1, 2]), "expected a map"),
        (b"\xc1", "not valid MessagePack"),
    ],
)
def test_bad_payloads_name_message_field_and_where(payload: bytes, words: str) -> None:
    with pytest.raises(m.MessageError) as e:
        m.decode(m.RangeEvent, payload, "hsurf/f/modem/floater/rx/range")
    assert words in str(e.value)
    assert "hsurf/f/modem/floater/rx/range" in str(e.value)


def test_status_state_validated() -> None:
    with pytest.raises(m.MessageError, match="state"):
        m.decode(m.ModemStatus, msgpack.packb({"state": "sleepy", "t": 0.0}))


def test_canonical_messages_are_what_decoding_gives() -> None:
    """The in-process bus hands a canonical message over as the object (common.messages.take):
    it must be exactly what decoding its bytes gives; anything else goes as bytes."""
    from common.bus import InProcessBus

    ok = [m.VehicleState(t=1.0, heading_rad=0.5, depth_m=1.0, thrust_n=0.5),
          m.VehicleCommand(t=2.0, surge_n=0.5, heading_rad=1.0, depth_m=1.0),
          m.PingRequest(dst="agent1", t=3.0),
          m.BroadcastEvent(src="floater", payload=b"\x01\x02", t=4.0)]
    bad = [m.VehicleState(t=1, heading_rad=0.5, depth_m=1.0),  # an int where decoding gives float
           m.VehicleState(t=1.0, heading_rad=float("nan"), depth_m=1.0),
           m.VehicleState(t=1.0, heading_rad=0.5, depth_m=1.0, faults=True),  # bool for int
           m.ScheduleTelemetry(t=1.0, cycle_s=2.0)]  # a map field: always bytes
    for msg in ok:
        assert msg.canonical(), msg
        back = m.decode(type(msg), msg.encode())
        assert back == msg and [type(getattr(back, f)) for f in back.__dataclass_fields__] == \
            [type(getattr(msg, f)) for f in msg.__dataclass_fields__]
    for msg in bad:
        assert not msg.canonical(), msg
    bus = InProcessBus()
    sub = bus.subscribe("k/**")
    for msg in ok + bad[:1]:
        bus.publish("k/x", msg)
        s = sub.get_nowait()
        assert s is not None and s.payload == msg.encode()
        got = m.take(type(msg), s)
        assert got == m.decode(type(msg), msg.encode())
        assert (got is msg) == msg.canonical()
    bus.publish("k/x", bad[1])
    s = sub.get_nowait()
    assert s is not None
    with pytest.raises(m.MessageError, match="not finite"):
        m.take(m.VehicleState, s, "k/x")
