"""The role table of the router's access control (hsurf/access.py), read as Zenoh reads it.

A rule applies to a request only when the rule's key expression includes the requested one
(Zenoh's own ``KeyExpr.includes`` decides here); default deny. The router-level proof, with real
sessions, is tests/integration/test_acl_matrix.py."""

from __future__ import annotations

import pytest
import zenoh

from common.keys import Keys, is_concrete
from hsurf.access import MESSAGES, ROLES, access_control, grant, sim_users

K = Keys("f")
NODES = ["emulator", "floater", "agent1", "agent2"]


def allowed(acl: dict, user: str, message: str, flow: str, key: str) -> bool:
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    mine = [rid for p in acl["policies"] if user in p["subjects"] for rid in p["rules"]]
    return any(message in rules[r]["messages"] and flow in rules[r]["flows"]
               and any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key))
                       for e in rules[r]["key_exprs"]) for r in mine)


@pytest.mark.parametrize("drivers", [False, True])
def test_every_put_is_a_concrete_key_of_the_fleet(drivers: bool) -> None:
    acl = access_control("f", sim_users(NODES), drivers=drivers)
    for r in acl["rules"]:
        assert r["permission"] == "allow" and set(r["messages"]) <= set(MESSAGES)
        for e in r["key_exprs"]:
            assert e.startswith("hsurf/f/"), (r["id"], e)
            if r["messages"] == ["put"] and r["flows"] == ["ingress"]:
                assert is_concrete(e), (r["id"], e)
    # Nobody deletes, queries, replies to a query of data or declares a queryable.
    for r in acl["rules"]:
        assert not {"delete", "query", "declare_queryable"} & set(r["messages"]), r["id"]


def test_agents_hold_only_their_own_keys_and_never_see_the_truth() -> None:
    acl = access_control("f", sim_users(NODES))
    own_put = [K.modem_tx("agent1", "reply"), K.vehicle_cmd("agent1"),
               K.agent_telemetry("agent1")]
    for k in own_put:
        assert allowed(acl, "agent1", "put", "ingress", k)
    for k in (K.vehicle_cmd("agent2"), K.modem_tx("agent2", "reply"), K.modem_tx("agent1", "ping"),
              K.modem_rx("agent1", "broadcast"), K.vehicle_state("agent1"),
              K.operator_command(), K.operator_ack(), K.sim_fault(), K.sim_truth("agent1"),
              "hsurf/*/vehicle/agent1/cmd", "hsurf/f/vehicle/*/cmd", "hsurf/f/**",
              "hsurf/f/vehicle/agent$*/cmd"):
        assert not allowed(acl, "agent1", "put", "ingress", k), k
    assert allowed(acl, "agent1", "declare_subscriber", "ingress",
                   K.modem_rx("agent1", "broadcast"))
    assert allowed(acl, "agent1", "put", "egress", K.vehicle_state("agent1"))
    for k in (K.sim_truth("agent1"), K.sim_truth_all(), K.vehicle_state("agent2"),
              K.modem_rx("agent2", "broadcast"), K.fleet_all(), K.operator_command()):
        assert not allowed(acl, "agent1", "declare_subscriber", "ingress", k), k
        assert not allowed(acl, "agent1", "put", "egress", k), k
    assert allowed(acl, "agent1", "liveliness_token", "ingress", K.alive("agent1"))
    assert not allowed(acl, "agent1", "liveliness_token", "ingress", K.alive("agent2"))
    assert not allowed(acl, "agent1", "liveliness_token", "ingress", K.alive("*"))


def test_watchers_put_nothing_but_their_one_key() -> None:
    acl = access_control("f", sim_users(NODES))
    probe = [K.operator_command(), K.sim_fault(), K.vehicle_cmd("agent1"),
             K.modem_rx("agent1", "broadcast"), K.operator_ack(), K.alive("agent1")]
    for user, may in (("viewer", set()), ("observer", set()), ("recorder", set()),
                      ("operator", {K.operator_command()}), ("faults", {K.sim_fault()})):
        for k in probe:
            assert allowed(acl, user, "put", "ingress", k) == (k in may), (user, k)
            assert not allowed(acl, user, "liveliness_token", "ingress", k)
        assert allowed(acl, user, "declare_subscriber", "ingress", K.fleet_all())
        assert allowed(acl, user, "put", "egress", K.sim_truth("agent1"))
        assert allowed(acl, user, "declare_liveliness_subscriber", "ingress", K.alive("*"))
        assert not allowed(acl, user, "declare_subscriber", "ingress", "hsurf/**")
        assert not allowed(acl, user, "declare_subscriber", "ingress", "hsurf/g/**")


def test_drivers_widen_only_the_own_node() -> None:
    sim = grant(K, "agent", "agent1", nodes=NODES)
    hw = grant(K, "agent", "agent1", nodes=NODES, drivers=True)
    assert set(hw.put) - set(sim.put) and set(hw.receive) - set(sim.receive)
    for k in (*hw.put, *hw.receive, *hw.token):
        assert "/agent1/" in k or k.endswith("/agent1"), k
    # Lockstep is simulation only: the real vehicle has no clock keys, no inbox, no master.
    assert set(sim.put) - set(hw.put) == {K.clock_report("agent1")}
    assert not hw.declare and not hw.watch_alive and K.clock_grant("agent1") not in hw.receive
    emu = grant(K, "emulator", nodes=["floater", "agent1"], drivers=True)
    assert set(emu.put) == {K.sim_truth("floater"), K.sim_truth("agent1")} and not emu.receive


def test_roles_are_checked() -> None:
    with pytest.raises(ValueError, match="role"):
        grant(K, "admin")
    with pytest.raises(ValueError):
        grant(K, "agent", "floater")
    with pytest.raises(ValueError):
        grant(K, "floater", "agent1")
    assert set(sim_users(NODES).values()) <= set(ROLES)


def test_zenoh_accepts_the_config() -> None:
    import json

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("access_control", json.dumps(access_control("f", sim_users(NODES))))
    s = zenoh.open(conf)
    s.close()
