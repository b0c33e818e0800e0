"""The launcher's supervision core (hsurf.launcher.Supervision): process exits and liveliness
tokens in, died/rejoined events and downtime out; explicit time, no I/O."""

from __future__ import annotations

import pytest

from hsurf.launcher import Supervision


def _events(sup: Supervision) -> list[tuple[float, str, str, int | None]]:
    return [(e.t, e.node, e.event, e.exit_code) for e in sup.events]


def test_a_death_and_a_restart_by_hand() -> None:
    sup = Supervision(["floater", "agent1"])
    for n in ("floater", "agent1"):
        assert sup.token(n, True, 0.0, process_running=True) is None  # up, no event
    assert sup.exited("floater", -9, 10.0) is not None
    assert sup.token("floater", False, 10.0, process_running=False) is None  # already down
    assert sup.down() == ["floater"]
    assert sup.token("floater", True, 25.0, process_running=False) is not None  # rejoined
    assert sup.by_hand == {"floater"}
    # the hand-started one dies: no process of ours, so its token says so (exit code unknown)
    assert sup.token("floater", False, 40.0, process_running=False) is not None
    assert _events(sup) == [(10.0, "floater", "died", -9), (25.0, "floater", "rejoined", None),
                            (40.0, "floater", "died", None)]
    assert sup.close(50.0) == {"floater": pytest.approx(25.0), "agent1": 0.0}


def test_a_token_lost_while_the_process_runs_is_a_flap_not_a_death() -> None:
    sup = Supervision(["agent1"])
    sup.token("agent1", True, 0.0, process_running=True)
    assert sup.token("agent1", False, 5.0, process_running=True) is None
    assert sup.token("agent1", True, 6.0, process_running=True) is None
    assert sup.events == [] and sup.token_flaps["agent1"] == 1 and sup.down() == []


def test_a_relaunched_process_rejoins_but_not_by_hand() -> None:
    sup = Supervision(["agent2"])
    sup.token("agent2", True, 0.0, process_running=True)
    sup.exited("agent2", -9, 30.0)
    sup.token("agent2", True, 31.0, process_running=True)  # the launcher's own new process
    assert [e.event for e in sup.events] == ["died", "rejoined"] and sup.by_hand == set()


def test_unknown_nodes_and_repeated_exits_are_ignored() -> None:
    sup = Supervision(["agent1"])
    assert sup.token("stranger", True, 0.0, process_running=False) is None
    sup.token("agent1", True, 0.0, process_running=True)
    assert sup.exited("agent1", 1, 3.0) is not None
    assert sup.exited("agent1", 1, 4.0) is None
    assert len(sup.events) == 1
