"""The one check of every received key (``Keys.expect``): concrete, this fleet, the node
expected. Judged against Zenoh's own key-expression parser: whatever Zenoh calls a wildcard
(``*``, ``**``, ``$*``) or a verbatim chunk, the check refuses."""

from __future__ import annotations

import pytest
import zenoh

from common.keys import KeyRejected, Keys, is_concrete, parse_modem_key, parse_node_key

K = Keys("f")
CONCRETE = [K.modem_tx("agent1", "ping"), K.modem_rx("floater", "range"),
            K.modem_rx("agent1", "broadcast"), K.vehicle_cmd("agent1"), K.modem_status("agent2"),
            K.vehicle_cmd("agent3"), K.vehicle_state("agent1"), K.sim_truth("floater"),
            K.sim_fault(), K.agent_telemetry("agent1"), K.floater_schedule(), K.floater_gps(),
            K.operator_command(), K.operator_ack(), K.floater_mission(), K.alive("agent7"),
            K.alive("emulator"), K.alive("floater")]

# Forms an attacker writes: a wildcard in the fleet chunk, the node chunk, the last chunk, `**`
# anywhere, Zenoh's sub-chunk wildcard `$*`, and a verbatim `@` chunk.
ATTACKS = {
    "hsurf/*/vehicle/agent1/cmd": "wildcard", "hsurf/f/vehicle/*/cmd": "wildcard",
    "hsurf/f/vehicle/agent1/*": "wildcard", "hsurf/**": "wildcard",
    "hsurf/f/**/cmd": "wildcard", "hsurf/f/modem/*/tx/ping": "wildcard",
    "hsurf/f/modem/agent$*/rx/broadcast": "wildcard", "hsurf/f$*/operator/command": "wildcard",
    "hsurf/f/vehicle/@agent1/cmd": "wildcard", "hsurf/f/**/rx/broadcast": "wildcard",
    "hsurf/g/vehicle/agent1/cmd": "fleet", "hsurf/ff/operator/command": "fleet",
    "hsurf/f/vehicle/agent0/cmd": "node", "hsurf/f/modem/agent1x/rx/broadcast": "node",
    "other/f/vehicle/agent1/cmd": "malformed", "hsurf/f/vehicle": "malformed",
}


@pytest.mark.parametrize("key", CONCRETE)
def test_every_key_the_system_builds_passes(key: str) -> None:
    assert is_concrete(key)
    assert K.expect(key).key == key
    # Zenoh agrees: a concrete key includes only itself.
    assert zenoh.KeyExpr(key).includes(zenoh.KeyExpr(key))


@pytest.mark.parametrize(("key", "reason"), sorted(ATTACKS.items()))
def test_attack_keys_refused_with_their_reason(key: str, reason: str) -> None:
    with pytest.raises(KeyRejected) as e:
        K.expect(key)
    assert e.value.reason == reason


@pytest.mark.parametrize("key", [k for k, r in ATTACKS.items() if r == "wildcard"
                                 and "@" not in k])
def test_what_zenoh_calls_a_wildcard_is_not_concrete(key: str) -> None:
    # Zenoh accepts it as a key expression that stands for keys other than itself: a put on it
    # reaches the subscribers of those keys, under this key.
    ke = zenoh.KeyExpr(key)
    assert any(ke.includes(zenoh.KeyExpr(c)) and c != key for c in CONCRETE)
    assert not is_concrete(key)


def test_section_node_and_allowed_lists() -> None:
    assert K.expect(K.vehicle_cmd("agent2"), "vehicle", nodes=("agent2",)).node == "agent2"
    with pytest.raises(KeyRejected, match="node"):
        K.expect(K.vehicle_cmd("agent2"), "vehicle", nodes=("agent1",))
    with pytest.raises(KeyRejected, match="unexpected"):
        K.expect(K.vehicle_cmd("agent2"), "modem")
    with pytest.raises(KeyRejected, match="unexpected"):
        K.expect(K.vehicle_cmd("agent2"), allowed=(K.vehicle_cmd("agent1"),))
    # The reason a service counts for a key outside its inbox: the first failed check.
    assert K.refusal("hsurf/*/vehicle/agent1/cmd", (K.vehicle_cmd("agent1"),)).reason == "wildcard"
    assert K.refusal("hsurf/g/vehicle/agent1/cmd", (K.vehicle_cmd("agent1"),)).reason == "fleet"
    assert K.refusal(K.vehicle_cmd("agent1"), (K.vehicle_cmd("agent2"),)).reason == "unexpected"


def test_parsers_check_fleet_and_wildcards() -> None:
    assert parse_modem_key(K.modem_tx("agent1", "ping"), "f") == ("agent1", "tx", "ping")
    assert parse_node_key(K.vehicle_cmd("agent4"), "vehicle", "f") == "agent4"
    for bad in ("hsurf/*/modem/agent1/tx/ping", "hsurf/f/modem/*/tx/ping",
                "hsurf/g/modem/agent1/tx/ping", "hsurf/f/modem/agent1/tx/$*"):
        with pytest.raises(KeyRejected):
            parse_modem_key(bad, "f")
    for bad in ("hsurf/*/vehicle/agent1/cmd", "hsurf/g/vehicle/agent1/cmd", "hsurf/f/vehicle/**"):
        with pytest.raises(KeyRejected):
            parse_node_key(bad, "vehicle", "f")


def test_dashboard_and_recorder_ignore_forged_keys(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from common import messages as m
    from common.bus import InProcessBus
    from hsurf.monitor.view import FleetView
    from hsurf.recording import McapRecorder, mcap_topics

    tel = m.AgentTelemetry(t=1.0, behaviour="heb-fencing", state="aborted").encode()
    view = FleetView("f")
    for key in ("hsurf/f/telemetry/*/controller", "hsurf/*/telemetry/agent1/controller",
                "hsurf/f/telemetry/ag$*/controller", "hsurf/f/**"):
        view.on_sample(key, tel, 0.0)
    assert view.bad_keys == 4 and view.agents == {}  # no phantom agent, no forged state
    view.on_sample(K.agent_telemetry("agent1"), tel, 0.0)
    assert list(view.agents) == ["agent1"] and view.bad_keys == 4
    rec = McapRecorder(InProcessBus(), K, tmp_path / "r.mcap")
    rec.record("hsurf/f/telemetry/*/controller", tel)
    rec.record_alive("hsurf/f/alive/*", True)
    rec.record(K.agent_telemetry("agent1"), tel)
    rec.close()
    assert rec.refused == {"wildcard": 2}
    assert K.agent_telemetry("agent1") in mcap_topics(tmp_path / "r.mcap")
    assert not any("*" in t for t in mcap_topics(tmp_path / "r.mcap"))
