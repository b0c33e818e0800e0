"""Services of the simulated world: the acoustic channel emulator and the simulated vehicles.

* :class:`EmulatorService` stands in for the water and every modem: it takes every node's modem
  requests (``modem/*/tx/*``) and publishes the modem events (``modem/<node>/rx/*``, ``status``)
  at the times the channel model (:class:`~acoustic_channel_emulator.channel.Medium`) gives, from
  the world's true positions at those times.
* :class:`VehicleSimService` is every agent's simulated vehicle link: it applies
  ``vehicle/<node>/cmd`` to the world's plants, publishes ``vehicle/<node>/state`` (heading and
  depth, what the real ESP32 reports) and the ground truth ``sim/truth/<node>``.

Both share one :class:`~acoustic_channel_emulator.world.World`, in one process.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import msgpack
import numpy as np

from acoustic_channel_emulator.channel import ChannelProfile, Medium, Output
from acoustic_channel_emulator.faults import FaultPlan
from acoustic_channel_emulator.world import World
from common import messages as m
from common.bus import Bus, BusClosed, Sample
from common.clock import Clock
from common.keys import FLOATER, KeyError_, KeyRejected, Keys, parse_modem_key, parse_node_key
from common.service import ErrorLog, Stopper, next_sample

log = logging.getLogger("hsurf.emulator")

_REQUESTS: dict[str, type[m.Message]] = {
    "ping": m.PingRequest,
    "unicast": m.UnicastRequest,
    "broadcast": m.BroadcastRequest,
    "reply": m.ReplyPayload,
    "poll": m.PollRequest,
}
_EPS = 1e-9
# The payload of a poll's cycle init on the medium (never published): the polled modem answers
# it with its host's reply payload, as a Micro-Modem's host answers an uplink's $CADRQ.
POLL_MARK = b"\xc1poll"


class EmulatorService:
    def __init__(
        self,
        bus: Bus,
        clock: Clock,
        keys: Keys,
        world: World,
        profile: ChannelProfile,
        rng: np.random.Generator,
        faults: FaultPlan | None = None,
    ) -> None:
        self.bus, self.clock, self.keys, self.world = bus, clock, keys, world
        self.faults = faults if faults is not None else FaultPlan()
        self.medium = Medium(profile, world.nodes, rng, world.position, world.velocity,
                             faults=self.faults, positions=world.positions)
        self._k_fault = keys.sim_fault()
        self._k_out: dict[tuple[str, str], str] = {}  # (node, kind) -> the output's key
        self.errors = ErrorLog("emulator")
        self.stopper = Stopper()
        self.requests = 0
        self.polls = 0  # poll cycle inits delivered

    def _publish(self, outputs: list) -> None:
        for o in outputs:
            if o.kind == "unicast" and o.message.payload == POLL_MARK:
                self._polled(o)
                continue
            jump = self.faults.clock_offset(self.medium.now, o.node) if self.faults.faults else 0.0
            if jump and getattr(o.message, "t", None) is not None:
                o = dataclasses.replace(o, message=dataclasses.replace(
                    o.message, t=o.message.t + jump))
            key = self._k_out.get((o.node, o.kind))
            if key is None:
                key = self._k_out[(o.node, o.kind)] = (
                    self.keys.modem_status(o.node) if o.kind == "status"
                    else self.keys.modem_rx(o.node, o.kind))
            self.bus.publish(key, o.message)

    def _polled(self, o: Output) -> None:
        """A poll's cycle init reached ``o.node``: its modem sends its host's reply payload
        (an agent's whole status) back to the poller at once, as a unicast of its own airtime;
        a node with no reply payload does not answer."""
        if not isinstance(o.message, m.UnicastEvent):  # only unicasts carry POLL_MARK
            return
        reply = self.medium.reply_of(o.node)
        self.polls += 1
        if not reply:
            return
        now = max(self.clock.now(), self.medium.now)
        self._publish(self.medium.request(now, o.node, "unicast", dst=o.message.src,
                                          payload=reply))

    def _on_fault(self, payload: bytes) -> None:
        try:
            d = msgpack.unpackb(payload, raw=False)
            f = self.faults.add(d)
        except Exception as e:  # msgpack raises several unrelated types; FaultError
            self.errors.record("bad_fault", self._k_fault, e)
            return
        log.warning("emulator: fault injected at run time: %s", f)

    def _handle(self, sample: Sample) -> None:
        key = sample.key
        if key == self._k_fault:
            self._on_fault(sample.payload)
            return
        try:
            node, direction, kind = parse_modem_key(key, self.keys.fleet)
            if direction != "tx":
                raise KeyRejected(key, "unexpected", "not a modem request")
        except KeyRejected as e:
            self.errors.record("bad_key", key, e)
            return
        try:
            if node not in self.medium_nodes:
                raise KeyError_(f"node {node!r} is not in this simulation")
            msg = m.take(_REQUESTS[kind], sample, key)
        except (KeyError_, m.MessageError) as e:
            self.errors.record("bad_request", key, e)
            return
        now = max(self.clock.now(), self.medium.now)
        self.world.advance_to(now)
        dst = getattr(msg, "dst", None)
        if dst is not None and dst not in self.medium_nodes:
            self.errors.record("unknown_dst", key, f"dst {dst!r} unknown")
            return
        self.requests += 1
        if kind == "poll":  # an uplink: the cycle init (a ping's airtime), then the answer
            self._publish(self.medium.request(now, node, "unicast", dst=dst, payload=POLL_MARK,
                                              airtime_s=self.medium.profile.ping_airtime_s))
            return
        self._publish(self.medium.request(now, node, kind, dst=dst,
                                          payload=getattr(msg, "payload", b""),
                                          timeout_s=getattr(msg, "timeout_s", None)))

    @property
    def medium_nodes(self) -> list[str]:
        return self.world.nodes

    async def run(self) -> None:
        sub = self.stopper.track(self.bus.subscribe([self.keys.modem_tx_all(), self._k_fault]))
        try:
            while True:
                nt = self.medium.next_time()
                try:
                    sample = await next_sample(sub, self.clock, nt)
                except BusClosed:
                    return
                if sample is not None:
                    self._handle(sample)
                nt = self.medium.next_time()
                now = self.clock.now()
                if nt is not None and now >= nt - _EPS:
                    t = max(now, nt, self.medium.now)
                    self.world.advance_to(t)
                    self._publish(self.medium.advance(t))
        finally:
            sub.close()

    def stop(self) -> None:
        self.stopper.stop()


class VehicleSimService:
    """Simulated vehicle links of every agent, over the shared world."""

    def __init__(
        self,
        bus: Bus,
        clock: Clock,
        keys: Keys,
        world: World,
        *,
        state_rate_hz: float = 5.0,
        truth_dt_s: float = 0.5,
        depth_m: float = 1.0,
        cmd_timeout_s: float = 3.0,
        state_heartbeat_s: float | None = None,
    ) -> None:
        self.bus, self.clock, self.keys, self.world = bus, clock, keys, world
        self.state_dt = 1.0 / state_rate_hz
        self.truth_dt = truth_dt_s
        self.depth_m = depth_m
        self.cmd_timeout_s = cmd_timeout_s
        self.errors = ErrorLog("vehicle-sim")
        self.stopper = Stopper()
        self._state_keys = {n: keys.vehicle_state(n) for n in world.agents}
        self._state_order = [(n, k, world.index[n]) for n, k in self._state_keys.items()]
        self._truth_keys = {n: keys.sim_truth(n) for n in world.nodes}
        # State on change: a sample equal to the previous one (a steady heading) is sent only
        # as a heartbeat every ``state_heartbeat_s``; the last sample of a steady run is sent
        # late, just before the first changed one. The agent's heading history is piecewise
        # linear between samples (agent/heading_history.py), so the interior samples of a
        # constant run carry nothing: it sees the same headings at the same times with a
        # fraction of the messages. The heartbeat stays within the history's 1 s hold.
        # None: every sample at ``state_rate_hz`` (what the ESP32 link does).
        self.state_heartbeat_s = state_heartbeat_s
        # The ground truth goes to ``sim/truth/<node>``, or, when the recorder runs in this
        # process, to ``truth_sink(t, nodes, floater, xs, ys, psis, us, vs)``: the whole swarm
        # at once (World.truth_columns; no message, no bus, no row per node).
        self.truth_sink: Callable[..., None] | None = None
        self._truth_nodes = list(world.nodes)
        self._sent: dict[str, tuple[float, float, float]] = {}  # node -> (t, heading, thrust)
        self._held: dict[str, tuple[float, float, float]] = {}  # the last sample not sent
        self.states_skipped = 0
        self._cmd_nodes: dict[str, str] = {}  # command key -> its node, once checked

    def _apply(self, sample: Sample) -> None:
        key = sample.key
        node = self._cmd_nodes.get(key)
        if node is None:
            try:
                node = parse_node_key(key, "vehicle", self.keys.fleet)
                if key != self.keys.vehicle_cmd(node):
                    raise KeyRejected(key, "unexpected", "not a vehicle command")
            except KeyRejected as e:
                self.errors.record("bad_key", key, e)
                return
            self._cmd_nodes[key] = node  # a valid command key: checked once
        try:
            if node not in self.world.index:
                raise KeyError_(f"no simulated vehicle {node!r}")
            cmd = m.take(m.VehicleCommand, sample, key)
        except (KeyError_, m.MessageError) as e:
            self.errors.record("bad_command", key, e)
            return
        self.world.advance_to(self.clock.now())
        self.world.set_command(node, cmd.surge_n, cmd.heading_rad)

    def _publish_state(self, t: float) -> None:
        plant, hb = self.world.plant, self.state_heartbeat_s
        psis, thrusts = plant.values("psi"), plant.surge_n.tolist()  # Python floats, as float()
        if hb is None:
            for _n, key, i in self._state_order:
                self._put_state(key, (t, psis[i], thrusts[i]))
            return
        sent_of, held_of, due = self._sent, self._held, hb - _EPS
        for n, key, i in self._state_order:
            psi, thrust = psis[i], thrusts[i]
            sent = sent_of.get(n)
            # (the plant's headings and thrusts are finite: == is the tuples' comparison)
            if sent is not None and psi == sent[1] and thrust == sent[2] and t - sent[0] < due:
                held_of[n] = (t, psi, thrust)
                self.states_skipped += 1
                continue
            sample = (t, psi, thrust)
            held = held_of.pop(n, None)
            if held is not None and (psi != held[1] or thrust != held[2]):
                self._put_state(key, held)  # the end of the steady run, late
            sent_of[n] = sample
            self._put_state(key, sample)

    def _put_state(self, key: str, sample: tuple[float, float, float]) -> None:
        t, heading, thrust = sample
        st = m.VehicleState(t=t, heading_rad=heading, depth_m=self.depth_m, thrust_n=thrust)
        self.bus.publish(key, st)

    def _publish_truth(self, t: float) -> None:
        if self.truth_sink is not None:  # in-process run: straight to its recorder
            self.truth_sink(t, self._truth_nodes, *self.world.truth_columns())
            return
        for n, key in self._truth_keys.items():
            x, y, psi, u, v = self.world.truth(n)
            self.bus.publish(key, m.Truth(t=t, x=x, y=y, psi=psi, u=u, v=v))

    async def run(self) -> None:
        sub = self.stopper.track(self.bus.subscribe(self.keys.vehicle_cmd_all()))
        # Integer counters on a grid aligned to multiples of the periods from t = 0.
        now0 = max(0.0, self.clock.now())
        k_state = math.ceil(now0 / self.state_dt - 1e-9)
        k_truth = math.ceil(now0 / self.truth_dt - 1e-9)
        t0 = 0.0
        try:
            while True:
                t_state = t0 + k_state * self.state_dt
                t_truth = t0 + k_truth * self.truth_dt
                deadline = min(t_state, t_truth)
                try:
                    sample = await next_sample(sub, self.clock, deadline)
                except BusClosed:
                    return
                if sample is not None:
                    while sample is not None:  # and whatever else is queued, in order
                        self._apply(sample)
                        sample = sub.get_nowait()
                    continue
                now = max(self.clock.now(), deadline)
                self.world.advance_to(now)
                self.world.cut_stale_thrust(self.cmd_timeout_s)
                if t_truth <= deadline + _EPS:
                    self._publish_truth(t_truth)
                    k_truth += 1
                if t_state <= deadline + _EPS:
                    self._publish_state(t_state)
                    k_state += 1
        finally:
            sub.close()

    def stop(self) -> None:
        self.stopper.stop()


__all__ = ["FLOATER", "EmulatorService", "VehicleSimService"]
