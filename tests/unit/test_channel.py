"""The acoustic channel model: timing, loss, ranging, Doppler, profiles."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from acoustic_channel_emulator.channel import (
    MAX_PAYLOAD_BYTES,
    PROFILE_FIELDS,
    PROFILES,
    ChannelConfigError,
    ChannelProfile,
    Medium,
    Output,
    get_profile,
)
from common.messages import BroadcastEvent, ModemStatus, PingEvent, RangeEvent, UnicastEvent

C = 1500.0
US = 1e-6  # one microsecond


def ideal(**kw: Any) -> ChannelProfile:
    """No loss, no noise, no quantum: every number is computable by hand."""
    base: dict[str, Any] = {
        "ping_airtime_s": 0.15,
        "data_airtime_s": 1.0,
        "turnaround_s": 0.1,
        "loss_base": 0.0,
        "loss_per_km": 0.0,
        "max_range_m": 2000.0,
        "range_quantum_m": 0.0,
        "range_noise_std_m": 0.0,
        "doppler": False,
        "doppler_noise_std_mps": 0.0,
        "doppler_resolution_mps": 0.0,
        "ping_timeout_s": 4.0,
    }
    base.update(kw)
    return ChannelProfile(name="test", **base)


class Sim:
    """Nodes moving at constant velocity; drives the medium the way the emulator service does."""

    def __init__(
        self,
        profile: ChannelProfile,
        nodes: dict[str, tuple[tuple[float, float], tuple[float, float]]],
        seed: int = 0,
    ) -> None:
        self.now = 0.0
        self.nodes = nodes
        self.medium = Medium(
            profile, list(nodes), np.random.default_rng(seed), self.position, self.velocity
        )
        self.log: list[tuple[float, Output]] = []

    def position(self, node: str) -> tuple[float, float]:
        (x, y), (vx, vy) = self.nodes[node]
        return (x + vx * self.now, y + vy * self.now)

    def velocity(self, node: str) -> tuple[float, float]:
        return self.nodes[node][1]

    def run_until(self, t: float) -> None:
        while (nt := self.medium.next_time()) is not None and nt <= t:
            self.now = nt
            self.log.extend((nt, o) for o in self.medium.advance(nt))
        self.now = t

    def run(self) -> None:
        self.run_until(math.inf)

    def request(
        self, t: float, node: str, kind: str, dst: str | None = None, payload: bytes = b""
    ) -> list[Output]:
        self.run_until(t)
        outs = self.medium.request(t, node, kind, dst, payload)
        self.log.extend((t, o) for o in outs)
        return outs

    def got(self, node: str | None = None, kind: str | None = None) -> list[tuple[float, Output]]:
        return [
            (t, o)
            for t, o in self.log
            if (node is None or o.node == node) and (kind is None or o.kind == kind)
        ]


def ranges(sim: Sim, node: str = "floater") -> list[RangeEvent]:
    out = []
    for _, o in sim.got(node, "range"):
        assert isinstance(o.message, RangeEvent)
        out.append(o.message)
    return out


def statuses(sim: Sim, node: str) -> list[tuple[float, str, str]]:
    out = []
    for t, o in sim.got(node, "status"):
        assert isinstance(o.message, ModemStatus)
        out.append((t, o.message.state, o.message.reason))
    return out


STILL = (0.0, 0.0)


# -- timing ------------------------------------------------------------------------------------


def test_ping_exchange_timing_to_the_microsecond() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((300.0, 400.0), STILL)})
    sim.request(0.0, "agent1", "reply", payload=b"\x07")
    ts = 10.0
    outs = sim.request(ts, "floater", "ping", "agent1")
    assert [(o.kind, o.message.state) for o in outs] == [("status", "busy")]  # type: ignore[attr-defined]
    sim.run()
    d = 500.0
    t_rx_ping = ts + 0.15 + d / C  # ping airtime + propagation
    t_answer = t_rx_ping + 0.1  # turnaround
    t_range = t_answer + 0.15 + d / C
    ((tp, ping),) = sim.got("agent1", "ping")
    assert ping.message == PingEvent(src="floater", t=tp)
    assert tp == pytest.approx(t_rx_ping, abs=US)
    ((tr, rng_out),) = sim.got("floater", "range")
    assert tr == pytest.approx(t_range, abs=US)
    r = rng_out.message
    assert isinstance(r, RangeEvent)
    assert r.peer == "agent1" and not r.timeout and r.payload == b"\x07"
    assert r.t == pytest.approx(t_answer, abs=US)  # the range refers to when agent1 answered
    assert r.range_m == pytest.approx(d, abs=1e-9)
    assert r.travel_time_s == pytest.approx(2 * d / C, abs=US)
    assert [(round(t, 6), s) for t, s, _ in statuses(sim, "floater")] == [
        (ts, "busy"),
        (round(ts + 0.15, 6), "idle"),
    ]
    assert [(round(t, 6), s) for t, s, _ in statuses(sim, "agent1")] == [
        (round(t_answer, 6), "busy"),
        (round(t_answer + 0.15, 6), "idle"),
    ]
    # nothing after the range: the pending timeout was cancelled
    assert len(ranges(sim)) == 1
    assert sim.medium.counters["timeouts"] == 0
    assert sim.medium.counters["delivered"] == 2


@pytest.mark.parametrize("reply", [b"\x07", b""])
def test_a_status_sent_after_the_answer_costs_its_airtime_not_the_ranges_date(
        reply: bytes) -> None:
    # status_airtime_s: the answering modem sends the status as a packet of its own after the
    # answer (a Micro-Modem's mini-packet); only an answer with a reply payload is longer.
    sim = Sim(ideal(status_airtime_s=0.15),
              {"floater": ((0.0, 0.0), STILL), "agent1": ((300.0, 400.0), STILL)})
    if reply:
        sim.request(0.0, "agent1", "reply", payload=reply)
    sim.request(10.0, "floater", "ping", "agent1")
    sim.run()
    t_answer = 10.0 + 0.15 + 500.0 / C + 0.1
    ((tr, out),) = sim.got("floater", "range")
    assert tr == pytest.approx(t_answer + 0.15 + (0.15 if reply else 0.0) + 500.0 / C, abs=US)
    assert isinstance(out.message, RangeEvent)
    assert out.message.t == pytest.approx(t_answer, abs=US)
    assert out.message.range_m == pytest.approx(500.0, abs=1e-9)
    assert statuses(sim, "agent1")[-1][:2] == (
        pytest.approx(t_answer + 0.15 + (0.15 if reply else 0.0), abs=US), "idle")


def test_a_reception_reaches_the_host_after_the_modems_latency_dated_at_its_end() -> None:
    prof = ideal(rx_latency_s=0.28, rx_latency_per_byte_s=0.001)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((300.0, 400.0), STILL)})
    sim.request(2.0, "floater", "broadcast", payload=bytes(20))
    sim.run()
    end = 2.0 + 1.0 + 500.0 / C
    ((t, o),) = sim.got("agent1", "broadcast")
    assert t == pytest.approx(end + 0.28 + 0.02, abs=US)
    assert o.message.t == pytest.approx(end, abs=US)


def test_broadcast_timing_to_the_microsecond_and_per_byte_airtime() -> None:
    prof = ideal(data_airtime_s=0.5, data_airtime_per_byte_s=0.01)
    sim = Sim(
        prof,
        {
            "floater": ((0.0, 0.0), STILL),
            "agent1": ((300.0, 400.0), STILL),
            "agent2": ((0.0, -1000.0), STILL),
        },
    )
    payload = bytes(range(40))
    sim.request(2.0, "floater", "broadcast", payload=payload)
    sim.run()
    air = 0.5 + 0.01 * 40
    for node, d in (("agent1", 500.0), ("agent2", 1000.0)):
        ((t, o),) = sim.got(node, "broadcast")
        assert t == pytest.approx(2.0 + air + d / C, abs=US)
        assert o.message == BroadcastEvent(src="floater", payload=payload, t=t)
    assert statuses(sim, "floater")[-1][:2] == (pytest.approx(2.0 + air, abs=US), "idle")
    assert sim.got("floater", "broadcast") == []  # no echo to the sender


def test_paper_profile_ping_plus_broadcast_cycle_is_one_second_plus_2r_over_c() -> None:
    r = 30.0
    sim = Sim(PROFILES["paper"], {"floater": ((0.0, 0.0), STILL), "agent1": ((r, 0.0), STILL)})
    t0 = 5.0
    sim.request(t0, "floater", "ping", "agent1")
    sim.run()
    ((t_range, o),) = sim.got("floater", "range")
    assert t_range == pytest.approx(t0 + 2 * r / C, abs=US)
    assert o.message.range_m == pytest.approx(r, abs=1e-9)  # type: ignore[attr-defined]
    sim.request(t_range, "floater", "broadcast", payload=b"cycle")
    sim.run_until(t_range + 1.0)
    t_idle, state, _ = statuses(sim, "floater")[-1]
    assert state == "idle"
    # the next cycle can start when the broadcast has left: cycle = 1 s + 2r/c
    assert t_idle - t0 == pytest.approx(1.0 + 2 * r / C, abs=US)
    assert sim.request(t_idle, "floater", "ping", "agent1")[0].message.state == "busy"  # type: ignore[attr-defined]
    sim.run()
    ((t_b, _),) = sim.got("agent1", "broadcast")
    assert t_b == pytest.approx(t_range + 1.0 + r / C, abs=US)
    assert len(ranges(sim)) == 2


def test_moving_agent_range_uses_positions_at_the_signal_times() -> None:
    v = 10.0
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((300.0, 0.0), (v, 0.0))})
    sim.request(0.0, "floater", "ping", "agent1")
    sim.run()
    t1 = 0.15 + 300.0 / C  # arrival event timed with the distance at ts
    d_fwd = 300.0 + v * t1  # floater at ts, agent1 when it received
    ta = t1 + 0.1
    d_back = 300.0 + v * ta  # agent1 when it answered, floater (still) when it received
    (r,) = ranges(sim)
    assert r.range_m == pytest.approx((d_fwd + d_back) / 2, abs=1e-9)
    assert r.t == pytest.approx(ta, abs=US)


# -- ranging quality ---------------------------------------------------------------------------


def test_range_quantum_without_noise() -> None:
    sim = Sim(
        ideal(range_quantum_m=0.047),
        {"floater": ((0.0, 0.0), STILL), "agent1": ((100.0, 0.0), STILL)},
    )
    sim.request(0.0, "floater", "ping", "agent1")
    sim.run()
    (r,) = ranges(sim)
    assert r.range_m is not None
    assert r.range_m == pytest.approx(2128 * 0.047, abs=1e-9)  # 100 / 0.047 = 2127.66
    assert r.travel_time_s == pytest.approx(2 * r.range_m / C, abs=1e-12)


def run_pings(sim: Sim, n: int, dst: str = "agent1", period: float = 2.0) -> None:
    for k in range(n):
        sim.request(k * period, "floater", "ping", dst)
    sim.run()


def test_range_noise_statistics_and_quantum() -> None:
    prof = ideal(range_quantum_m=0.047, range_noise_std_m=0.2)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((60.0, 80.0), STILL)}, seed=3)
    n = 3000
    run_pings(sim, n)
    rs = np.array([r.range_m for r in ranges(sim)])
    assert len(rs) == n
    steps = rs / 0.047
    assert np.allclose(steps, np.round(steps), atol=1e-6)  # every range on the 4.7 cm grid
    expected_std = math.sqrt(0.2**2 + 0.047**2 / 12)
    assert abs(rs.std() - expected_std) < 0.1 * expected_std
    assert abs(rs.mean() - 100.0) < 4 * expected_std / math.sqrt(n) + 0.005


def test_range_clipped_at_zero() -> None:
    prof = ideal(range_noise_std_m=5.0)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((0.5, 0.0), STILL)}, seed=1)
    run_pings(sim, 200)
    rs = [r.range_m for r in ranges(sim) if r.range_m is not None]
    assert len(rs) == 200
    assert min(rs) == 0.0  # noise often pushes it below 0; the modem reports 0, never negative


# -- loss --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("base", "per_km", "d", "p"), [(0.2, 0.0, 500.0, 0.2), (0.1, 0.1, 1000.0, 0.2)]
)
def test_loss_rate_matches_profile(base: float, per_km: float, d: float, p: float) -> None:
    sim = Sim(
        ideal(loss_base=base, loss_per_km=per_km),
        {"floater": ((0.0, 0.0), STILL), "agent1": ((d, 0.0), STILL)},
        seed=11,
    )
    n = 4000
    for k in range(n):
        sim.request(k * 2.0, "floater", "broadcast", payload=b"x")
    sim.run()
    got = len(sim.got("agent1", "broadcast"))
    sigma = math.sqrt(p * (1 - p) / n)
    assert abs((1 - got / n) - p) < 4 * sigma
    assert sim.medium.counters["lost_random"] == n - got
    assert sim.medium.counters["delivered"] == got


def test_loss_probability_is_capped_at_one() -> None:
    prof = ideal(loss_base=0.5, loss_per_km=1.0)
    assert prof.loss_probability(1000.0) == 1.0
    assert prof.loss_probability(0.0) == 0.5


def test_max_range_receives_nothing_and_does_not_interfere() -> None:
    sim = Sim(
        ideal(max_range_m=1000.0),
        {
            "floater": ((0.0, 0.0), STILL),
            "agent1": ((900.0, 0.0), STILL),
            "agent2": ((1100.0, 0.0), STILL),  # beyond range from the floater
            "agent3": ((2000.0, 0.0), STILL),  # beyond range from the floater and agent1
        },
    )
    sim.request(0.0, "floater", "broadcast", payload=b"a")
    sim.request(0.0, "agent3", "broadcast", payload=b"b")  # overlaps, but agent1 is 1100 m away
    sim.run()
    assert [o.message.src for _, o in sim.got("agent1", "broadcast")] == ["floater"]  # type: ignore[attr-defined]
    assert [o.message.src for _, o in sim.got("agent2", "broadcast")] == ["agent3"]  # type: ignore[attr-defined]
    assert sim.got("floater", "broadcast") == []
    assert sim.medium.counters["collisions"] == 0
    # out of range: floater->agent2, floater->agent3, agent3->floater, agent3->agent1
    assert sim.medium.counters["lost_range"] == 4


def test_ping_timeout_when_dst_out_of_range() -> None:
    prof = ideal(max_range_m=1000.0, ping_timeout_s=3.0)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((1500.0, 0.0), STILL)})
    sim.request(1.0, "floater", "ping", "agent1")
    sim.run()
    assert sim.got("agent1", "ping") == []
    ((t, o),) = sim.got("floater", "range")
    assert t == pytest.approx(4.0, abs=US)
    assert o.message == RangeEvent(peer="agent1", t=t, timeout=True)
    assert sim.medium.counters["timeouts"] == 1
    # once it resolved, the next ping is accepted
    assert sim.request(4.0, "floater", "ping", "agent1")[0].message.state == "busy"  # type: ignore[attr-defined]


def test_ping_to_unknown_node_times_out() -> None:
    sim = Sim(ideal(ping_timeout_s=2.0), {"floater": ((0.0, 0.0), STILL)})
    sim.request(0.0, "floater", "ping", "agent9")
    sim.run()
    (r,) = ranges(sim)
    assert r.timeout and r.peer == "agent9" and r.t == pytest.approx(2.0)


def test_lost_answer_reports_timeout_only_at_the_deadline() -> None:
    # the floater broadcasts while agent1's answer arrives: the answer is lost to half duplex
    prof = ideal(ping_timeout_s=3.0)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((150.0, 0.0), STILL)})
    sim.request(0.0, "floater", "ping", "agent1")
    sim.request(0.2, "floater", "broadcast", payload=b"meanwhile")  # [0.2, 1.2] covers the answer
    sim.run()
    assert len(sim.got("agent1", "ping")) == 1
    ((t, o),) = sim.got("floater", "range")
    assert t == pytest.approx(3.0, abs=US) and o.message.timeout  # type: ignore[attr-defined]
    # the answer at the floater, and the broadcast at agent1 (which was answering [0.35, 0.5])
    assert sim.medium.counters["half_duplex"] == 2


def test_answer_after_modem_timeout_is_ignored() -> None:
    prof = ideal(ping_airtime_s=0.1, turnaround_s=0.1, ping_timeout_s=1.0)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((1000.0, 0.0), STILL)})
    sim.request(0.0, "floater", "ping", "agent1")
    sim.run()
    (r,) = ranges(sim)
    assert r.timeout and r.t == pytest.approx(1.0)
    assert sim.medium.counters["late_answers"] == 1


def test_half_duplex_loss() -> None:
    sim = Sim(
        ideal(),
        {"floater": ((0.0, 0.0), STILL), "agent1": ((750.0, 0.0), STILL)},
    )
    sim.request(0.0, "agent1", "broadcast", payload=b"agent1")  # agent1 busy [0, 1]
    sim.request(0.0, "floater", "broadcast", payload=b"floater")  # reaches agent1 [0.5, 1.5]
    sim.run()
    assert sim.got("agent1", "broadcast") == []
    assert sim.got("floater", "broadcast") == []  # symmetric: the floater was transmitting too
    assert sim.medium.counters["half_duplex"] == 2
    # a reception that starts just after the receiver's own transmission ended is fine
    sim.request(10.0, "agent1", "broadcast", payload=b"agent1")  # busy [10, 11]
    sim.request(10.5 + US, "floater", "broadcast", payload=b"ok")  # reaches agent1 from 11.0+1us
    sim.run()
    assert [o.message.payload for _, o in sim.got("agent1", "broadcast")] == [b"ok"]  # type: ignore[attr-defined]


def test_collision_of_two_broadcasts_at_a_third_node() -> None:
    nodes = {
        "floater": ((0.0, 0.0), STILL),
        "agent1": ((300.0, 0.0), STILL),
        "agent2": ((-300.0, 0.0), STILL),
    }
    sim = Sim(ideal(), nodes)
    sim.request(0.0, "agent1", "broadcast", payload=b"1")
    sim.request(0.5, "agent2", "broadcast", payload=b"2")  # overlaps at the floater by 0.5 s
    sim.run()
    assert sim.got("floater", "broadcast") == []
    assert sim.medium.counters["collisions"] == 2  # both lost at the floater
    # control: the same two, not overlapping, both arrive
    sim2 = Sim(ideal(), nodes)
    sim2.request(0.0, "agent1", "broadcast", payload=b"1")
    sim2.request(1.0 + US, "agent2", "broadcast", payload=b"2")
    sim2.run()
    assert sorted(o.message.payload for _, o in sim2.got("floater", "broadcast")) == [b"1", b"2"]  # type: ignore[attr-defined]
    assert sim2.medium.counters["collisions"] == 0


def test_unicast_reaches_only_dst_but_occupies_every_channel() -> None:
    nodes = {
        "floater": ((0.0, 0.0), STILL),
        "agent1": ((300.0, 0.0), STILL),
        "agent2": ((0.0, 300.0), STILL),
        "agent3": ((0.0, 600.0), STILL),
    }
    sim = Sim(ideal(max_range_m=500.0), nodes)  # agent3 reaches only agent2
    sim.request(0.0, "floater", "unicast", "agent1", b"for agent1")
    sim.run()
    ((t, o),) = sim.got("agent1", "unicast")
    assert o.message == UnicastEvent(src="floater", payload=b"for agent1", t=t)
    assert sim.got(kind="unicast") == [(t, o)]
    # the floater's unicast to agent1 still collides with agent3's broadcast at agent2
    sim.request(10.0, "floater", "unicast", "agent1", b"again")
    sim.request(10.0, "agent3", "broadcast", payload=b"from 3")
    sim.run()
    assert sim.got("agent2", "broadcast") == []
    assert len(sim.got("agent1", "unicast")) == 2
    assert sim.medium.counters["collisions"] == 1


# -- busy --------------------------------------------------------------------------------------


def test_busy_reject_while_transmitting() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((100.0, 0.0), STILL)})
    sim.request(0.0, "floater", "broadcast", payload=b"a")
    (o,) = sim.request(0.5, "floater", "broadcast", payload=b"b")
    assert o.node == "floater" and o.kind == "status"
    assert o.message == ModemStatus(state="error", t=0.5, reason="busy: transmitting")
    assert sim.medium.counters["busy_rejects"] == 1
    # at the end of the airtime the modem reports idle, then accepts again; a request processes
    # what was due first
    sim.now = 1.0
    outs = sim.medium.request(1.0, "floater", "broadcast", payload=b"c")
    assert [o.message.state for o in outs] == ["idle", "busy"]  # type: ignore[attr-defined]
    sim.run()
    assert [o.message.payload for _, o in sim.got("agent1", "broadcast")] == [b"a", b"c"]  # type: ignore[attr-defined]


def test_second_ping_rejected_until_the_first_resolved() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((150.0, 0.0), STILL)})
    sim.request(0.0, "floater", "ping", "agent1")
    (o,) = sim.request(0.3, "floater", "ping", "agent1")
    assert o.message.reason == "busy: ping pending"  # type: ignore[attr-defined]
    sim.run()
    assert len(ranges(sim)) == 1
    t_range = sim.got("floater", "range")[0][0]
    assert sim.request(t_range, "floater", "ping", "agent1")[-1].message.state == "busy"  # type: ignore[attr-defined]


def test_an_abandoned_ping_makes_way_for_the_next() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((150.0, 0.0), STILL)})
    sim.request(0.0, "floater", "ping", "agent1")
    sim.run_until(0.05)
    sim.log.extend((0.05, o) for o in sim.medium.abandon_ping(0.05, "floater"))
    (o,) = sim.request(1.0, "floater", "ping", "agent1")  # accepted, long before 4 s
    assert o.message.state == "busy"  # type: ignore[attr-defined]
    sim.run()
    # One range, the second ping's; the first one's answer is late, and no timeout is reported.
    (r,) = ranges(sim)
    assert not r.timeout and r.t > 1.0
    assert sim.medium.counters["late_answers"] == 1


def test_modem_committed_to_its_answer_rejects_host_transmits() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((150.0, 0.0), STILL)})
    sim.request(0.0, "floater", "ping", "agent1")
    sim.run_until(0.25 + 0.01)  # agent1 received the ping at 0.25, answers at 0.35
    (o,) = sim.request(0.26, "agent1", "broadcast", payload=b"x")
    assert o.message.reason == "busy: answering ping"  # type: ignore[attr-defined]
    (o,) = sim.request(0.40, "agent1", "broadcast", payload=b"x")
    assert o.message.reason == "busy: transmitting"  # type: ignore[attr-defined]
    sim.run()
    assert len([r for r in ranges(sim) if not r.timeout]) == 1


def test_bad_requests_are_errors_not_crashes() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((150.0, 0.0), STILL)})
    too_long = bytes(MAX_PAYLOAD_BYTES + 1)
    for kind, dst, payload in (
        ("broadcast", None, too_long),
        ("reply", None, too_long),
        ("unicast", None, b"x"),
        ("ping", "floater", b""),
    ):
        (o,) = sim.request(0.0, "floater", kind, dst, payload)
        assert o.message.state == "error" and o.message.reason.startswith("bad request")  # type: ignore[attr-defined]
    assert sim.medium.counters["bad_requests"] == 4
    assert sim.medium.next_time() is None  # nothing went on the water
    with pytest.raises(ValueError, match="unknown"):
        sim.medium.request(0.0, "agent7", "broadcast", payload=b"x")
    with pytest.raises(ValueError, match="unknown"):
        sim.medium.request(0.0, "floater", "shout", payload=b"x")
    sim.medium.advance(5.0)
    with pytest.raises(ValueError, match="backwards"):
        sim.medium.advance(4.0)


# -- doppler -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("agent_v", "floater_v", "expected"),
    [((2.0, 0.0), STILL, 2.0), ((-2.0, 0.0), STILL, -2.0), ((2.0, 0.0), (1.0, 0.0), 1.0)],
)
def test_doppler_sign_and_value(
    agent_v: tuple[float, float], floater_v: tuple[float, float], expected: float
) -> None:
    prof = ideal(doppler=True, doppler_resolution_mps=0.01)
    sim = Sim(prof, {"floater": ((0.0, 0.0), floater_v), "agent1": ((100.0, 0.0), agent_v)})
    sim.request(0.0, "floater", "broadcast", payload=b"d")
    sim.request(5.0, "agent1", "unicast", "floater", b"u")
    sim.run()
    ((_, b),) = sim.got("agent1", "broadcast")
    ((_, u),) = sim.got("floater", "unicast")
    # the radial speed is symmetric: both ends see the same separation rate
    assert b.message.doppler_mps == pytest.approx(expected, abs=1e-9)  # type: ignore[attr-defined]
    assert u.message.doppler_mps == pytest.approx(expected, abs=1e-9)  # type: ignore[attr-defined]


def test_doppler_of_tangential_motion_uses_geometry_at_reception() -> None:
    prof = ideal(doppler=True)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((100.0, 0.0), (0.0, 3.0))})
    sim.request(0.0, "floater", "broadcast", payload=b"d")
    sim.run()
    ((t, o),) = sim.got("agent1", "broadcast")
    assert t == pytest.approx(1.0 + 100.0 / C, abs=US)
    y = 3.0 * t  # agent1 has moved sideways; the line of sight now has a radial component
    assert o.message.doppler_mps == pytest.approx(3.0 * y / math.hypot(100.0, y), abs=1e-12)  # type: ignore[attr-defined]


def test_doppler_noise_and_resolution() -> None:
    prof = ideal(doppler=True, doppler_noise_std_mps=0.08, doppler_resolution_mps=0.01)
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((100.0, 0.0), (0.5, 0.0))}, seed=5)
    n = 2000
    for k in range(n):
        sim.request(k * 1.5, "floater", "broadcast", payload=b"d")
    sim.run()
    ds = np.array([o.message.doppler_mps for _, o in sim.got("agent1", "broadcast")])  # type: ignore[attr-defined]
    assert len(ds) == n
    assert np.allclose(ds / 0.01, np.round(ds / 0.01), atol=1e-6)
    assert abs(ds.mean() - 0.5) < 0.01
    assert abs(ds.std() - 0.08) < 0.008


def test_no_doppler_field_when_profile_has_none() -> None:
    sim = Sim(ideal(), {"floater": ((0.0, 0.0), STILL), "agent1": ((100.0, 0.0), (1.0, 0.0))})
    sim.request(0.0, "floater", "broadcast", payload=b"d")
    sim.run()
    ((_, o),) = sim.got("agent1", "broadcast")
    assert o.message.doppler_mps is None  # type: ignore[attr-defined]
    assert "doppler_mps" not in o.message.to_dict()


# -- determinism -------------------------------------------------------------------------------


def tdma(seed: int, cycles: int = 150) -> list[tuple[float, Output]]:
    """A small polled TDMA like the floater scheduler, on the lossy, noisy field profile."""
    nodes = {
        "floater": ((0.0, 0.0), (0.1, 0.0)),
        "agent1": ((30.0, 0.0), (0.0, 0.4)),
        "agent2": ((0.0, -40.0), (0.3, 0.0)),
        "agent3": ((-20.0, 25.0), (-0.2, 0.2)),
    }
    sim = Sim(PROFILES["field"], nodes, seed=seed)
    t = 0.0
    for k in range(cycles):
        dst = f"agent{k % 3 + 1}"
        sim.request(t, "floater", "ping", dst)
        while not [r for r in ranges(sim) if r.peer == dst and r.t >= t]:
            nt = sim.medium.next_time()
            assert nt is not None
            sim.run_until(nt)
        t = sim.got("floater", "range")[-1][0] + 0.2
        sim.request(t, "floater", "broadcast", payload=f"cycle{k}".encode())
        t += 1.0 + 0.2
    sim.run()
    return sim.log


def test_same_seed_same_outputs() -> None:
    a, b = tdma(7), tdma(7)
    assert a == b
    assert any(o.kind == "range" and o.message.timeout for _, o in a)  # type: ignore[attr-defined]
    assert any(o.kind == "range" and not o.message.timeout for _, o in a)  # type: ignore[attr-defined]
    assert tdma(8) != a


# -- profiles ----------------------------------------------------------------------------------


def test_every_profile_validates() -> None:
    assert set(PROFILES) == {"paper", "pool", "field", "paper-modem-doppler",
                             "field-modem-doppler"}
    for name, prof in PROFILES.items():
        prof.validate()
        assert prof.name == name
        assert get_profile(name) == prof


def test_preset_values_follow_the_paper() -> None:
    paper, pool, field = PROFILES["paper"], PROFILES["pool"], PROFILES["field"]
    assert (paper.data_airtime_s, paper.ping_airtime_s, paper.turnaround_s) == (1.0, 0.0, 0.0)
    assert paper.loss_base == paper.range_noise_std_m == paper.range_quantum_m == 0.0
    assert paper.ping_timeout_s == pytest.approx(2 * 2000 / 1500 + 0.5)
    for p in (pool, field):  # one-agent TDMA cycle: ping + turnaround + answer + broadcast + guard
        cycle = 2 * p.ping_airtime_s + p.turnaround_s + p.data_airtime(64) + 0.2
        assert 1 / cycle == pytest.approx(0.625)
        assert p.range_quantum_m == 0.047 and p.doppler
    assert pool.range_noise_std_m == 0.2 and pool.loss_base == 0.0
    assert (1 - field.loss_base) ** 3 == pytest.approx(0.455 / 0.625, abs=0.005)
    assert field.range_noise_std_m > pool.range_noise_std_m


def test_get_profile_overrides_without_touching_the_preset() -> None:
    p = get_profile("pool", max_range_m=500, loss_base=0.05)
    assert p.max_range_m == 500.0 and isinstance(p.max_range_m, float)
    assert p.loss_base == 0.05 and p.name == "pool"
    assert PROFILES["pool"].max_range_m == 300.0


def test_get_profile_rejects_unknown_name() -> None:
    with pytest.raises(ChannelConfigError,
                       match=r"'sea'.*allowed field, field-modem-doppler, paper"):
        get_profile("sea")


def test_get_profile_rejects_unknown_field() -> None:
    with pytest.raises(ChannelConfigError, match="loss_rate") as e:
        get_profile("paper", loss_rate=0.1)
    assert all(f in str(e.value) for f in PROFILE_FIELDS)


@pytest.mark.parametrize(
    ("field_name", "value", "allowed"),
    [
        ("loss_base", 1.5, r"\[0, 1\]"),
        ("loss_base", -0.1, r"\[0, 1\]"),
        ("sound_speed_mps", 0.0, "> 0"),
        ("max_range_m", -1.0, "> 0"),
        ("range_noise_std_m", -0.2, ">= 0"),
        ("data_airtime_s", math.nan, ">= 0"),
        ("turnaround_s", math.inf, ">= 0"),
        ("ping_airtime_s", True, ">= 0"),
        ("range_quantum_m", "0.047", ">= 0"),
        ("doppler", 1, "true or false"),
        ("ping_timeout_s", 0.3, "2 \\* ping_airtime_s \\+ turnaround_s"),
    ],
)
def test_bad_values_name_field_value_and_what_is_allowed(
    field_name: str, value: Any, allowed: str
) -> None:
    with pytest.raises(ChannelConfigError, match=allowed) as e:
        get_profile("pool", **{field_name: value})
    assert field_name in str(e.value) and repr(value) in str(e.value)
    with pytest.raises(ChannelConfigError):
        kwargs: dict[str, Any] = {field_name: value}
        dataclasses.replace(PROFILES["field"], **kwargs)


def test_modem_doppler_errors_as_documented() -> None:
    # The paper-modem-doppler profile: 0.1 m/s resolution (Micro-Modem $CACST), 1.1 % scale
    # error (Medwin's sound speed at 10 degC), a fixed bias per link, correlated noise, outliers,
    # dropouts, the Floater's wave motion. The agent recedes at 0.3 m/s.
    from acoustic_channel_emulator.channel import MODEM_DOPPLER

    prof = get_profile("paper-modem-doppler")
    assert prof.doppler and prof.doppler_resolution_mps == 0.1
    sim = Sim(prof, {"floater": ((0.0, 0.0), STILL), "agent1": ((100.0, 0.0), (0.3, 0.0))},
              seed=3)
    n = 1500
    for k in range(n):
        sim.request(k * 1.5, "floater", "broadcast", payload=b"d")
    sim.run()
    got = [o.message.doppler_mps for _, o in sim.got("agent1", "broadcast")]  # type: ignore[attr-defined]
    assert len(got) == n
    missing = sum(d is None for d in got)
    assert 0.03 * n < missing < 0.07 * n  # dropouts 5 %
    vals = np.array([d for d in got if d is not None])
    assert np.allclose(vals / 0.1, np.round(vals / 0.1))  # the modem's resolution
    outliers = np.abs(vals - 0.3) > 0.6
    drawn = sim.medium.counters["doppler_outliers"]
    assert 0.01 * n < drawn < 0.04 * n  # 2 %, uniform in +-3 m/s (some land near the truth)
    assert 0.5 * drawn < outliers.sum() <= drawn
    good = vals[~outliers]
    # errors that do not average out: a link bias, slow correlated noise, the scale error
    assert good.std() > 0.05
    off = get_profile("paper", doppler=True)
    assert off.doppler_bias_std_mps == 0 and off.floater_wave_mps == 0
    assert MODEM_DOPPLER["water_sound_speed_mps"] < off.sound_speed_mps
