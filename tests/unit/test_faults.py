"""Fault injection in the channel model (acoustic_channel_emulator/faults.py): pure, explicit
time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from acoustic_channel_emulator.channel import ChannelProfile, Medium
from acoustic_channel_emulator.faults import FaultError, FaultPlan, parse_fault, parse_faults
from common.config import ConfigError, load
from common.messages import RangeEvent


def ideal() -> ChannelProfile:
    return ChannelProfile(name="test", ping_airtime_s=0.15, data_airtime_s=1.0, turnaround_s=0.1,
                          loss_base=0.0, loss_per_km=0.0, max_range_m=2000.0,
                          range_quantum_m=0.0, range_noise_std_m=0.0, doppler=False,
                          doppler_noise_std_mps=0.0, doppler_resolution_mps=0.0,
                          ping_timeout_s=4.0)

STILL = (0.0, 0.0)


def _medium(plan: FaultPlan | None, d: float = 150.0) -> tuple[Medium, list]:
    pos = {"floater": (0.0, 0.0), "agent1": (d, 0.0)}
    med = Medium(ideal(), list(pos), np.random.default_rng(0), lambda n: pos[n],
                 lambda n: STILL, faults=plan)
    return med, []


def _ping(med: Medium, t: float) -> RangeEvent:
    out = med.request(t, "floater", "ping", dst="agent1")
    while (nt := med.next_time()) is not None:
        out += med.advance(nt)
    rs = [o.message for o in out if o.kind == "range"]
    assert len(rs) == 1
    return rs[0]


def test_no_active_fault_changes_nothing() -> None:
    plan = FaultPlan([{"kind": "blackout", "start_s": 100.0, "end_s": 200.0}])
    a, _ = _medium(None)
    b, _ = _medium(plan)
    for t in (0.0, 10.0, 50.0):
        assert _ping(a, t) == _ping(b, t)


def test_blackout_loses_every_packet_in_its_window_only() -> None:
    plan = FaultPlan([{"kind": "blackout", "start_s": 10.0, "end_s": 20.0}])
    med, _ = _medium(plan)
    assert not _ping(med, 0.0).timeout
    assert _ping(med, 12.0).timeout
    assert plan.counters["fault_lost"] == 1
    assert not _ping(med, 25.0).timeout


def test_mute_modem_stops_answering() -> None:
    plan = FaultPlan([{"kind": "mute", "nodes": ["agent1"], "start_s": 5.0, "end_s": 15.0}])
    med, _ = _medium(plan)
    assert _ping(med, 6.0).timeout
    assert plan.counters["fault_muted"] == 1
    assert not _ping(med, 20.0).timeout


def test_loss_burst_rate() -> None:
    plan = FaultPlan([{"kind": "loss", "p": 0.5, "start_s": 0.0}])
    med, _ = _medium(plan)
    lost = sum(bool(_ping(med, 10.0 * i).timeout) for i in range(400))
    # A range needs two receptions: 1 - 0.5**2 = 0.75 of the pings time out.
    assert 0.68 < lost / 400 < 0.82


def test_range_outlier_offset() -> None:
    plan = FaultPlan([{"kind": "outlier", "nodes": ["agent1"], "offset_m": 50.0, "p": 1.0,
                       "start_s": 5.0, "end_s": 6.0}])
    med, _ = _medium(plan)
    assert _ping(med, 0.0).range_m == pytest.approx(150.0)
    assert _ping(med, 5.0).range_m == pytest.approx(200.0)
    assert _ping(med, 10.0).range_m == pytest.approx(150.0)
    assert plan.counters["fault_outliers"] == 1


def test_clock_offset_and_run_time_add() -> None:
    plan = FaultPlan()
    assert plan.clock_offset(3.0, "agent1") == 0.0
    plan.add({"kind": "clock_jump", "jump_s": 4.5, "nodes": ["agent1"], "start_s": 2.0})
    assert plan.clock_offset(3.0, "agent1") == 4.5
    assert plan.clock_offset(3.0, "agent2") == 0.0
    assert plan.clock_offset(1.0, "agent1") == 0.0


@pytest.mark.parametrize(("fault", "field"), [
    ({"kind": "flood"}, "faults[0].kind"),
    ({"kind": "loss", "p": 1.5}, "faults[0].p"),
    ({"kind": "loss", "start_s": 10.0, "end_s": 5.0}, "faults[0].end_s"),
    ({"kind": "mute", "nodes": "agent1"}, "faults[0].nodes"),
    ({"kind": "loss", "when": 3}, "faults[0].when"),
    ({"kind": "outlier", "offset_m": math.nan}, "faults[0].offset_m"),
])
def test_bad_faults_name_the_field(fault: dict, field: str) -> None:
    with pytest.raises(FaultError) as e:
        parse_faults([fault])
    assert e.value.field == field
    with pytest.raises(ConfigError) as c:
        load(None, {"faults": [fault]})
    assert field in str(c.value)


def test_scenario_faults_round_trip() -> None:
    cfg = load(None, {"faults": [{"kind": "blackout", "start_s": 1.0, "end_s": 2.0}]})
    f = parse_fault(cfg.faults[0])
    assert (f.kind, f.start_s, f.end_s, f.p) == ("blackout", 1.0, 2.0, 1.0)
    assert load(None, {}).faults == ()


def test_example_scenario_with_faults_loads() -> None:
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scenarios" / "faults-blackout-rogue-proof.toml"
    cfg = load(path)
    assert [f["kind"] for f in cfg.faults] == ["blackout", "mute", "outlier"]
    assert cfg.security.auth == "all" and cfg.controller.abort_radius_m == 60.0
