"""A rogue modem in the emulated water: it records broadcasts, replays them and forges commands.

For the authentication tests and ``docs/reliability.md``. It hears what a modem near
``listen_at`` hears (``modem/<listen_at>/rx/broadcast``) and delivers its packets straight to
the agents' modems (``modem/agent<N>/rx/broadcast``) as a foreign modem in range would (without
airtime or collisions: the attacker's best case). Every ``period_s`` it sends, to each agent:

* ``replay``: every packet it recorded, again;
* ``forged_plain``: a plain broadcast (type 2) carrying an ``abort`` command with a fresh seq;
* ``forged_mac``: an authenticated broadcast (type 5) with ``abort``, a counter far ahead and a
  random MAC;
* ``tampered``: the newest recorded authenticated packet with its command op changed to
  ``abort`` and its counter raised, MAC kept.

``sent`` counts what it sent, by kind. No agent should obey any of it (``AgentService
.auth_rejected`` counts the rejections).
"""

from __future__ import annotations

import contextlib

import numpy as np

from common import acoustic, auth
from common import messages as m
from common.bus import Bus, BusClosed
from common.clock import Clock
from common.keys import Keys
from common.service import Stopper, next_sample


class RogueService:
    def __init__(self, bus: Bus, clock: Clock, keys: Keys, agents: list[str], *,
                 listen_at: str = "agent1", start_s: float = 30.0, period_s: float = 10.0,
                 seed: int = 0) -> None:
        self.bus, self.clock, self.keys = bus, clock, keys
        self.agents = agents
        self.start_s, self.period_s = start_s, period_s
        self.rng = np.random.default_rng([seed, 666])
        self.recorded: list[bytes] = []
        self.sent: dict[str, int] = {"replay": 0, "forged_plain": 0, "forged_mac": 0,
                                     "tampered": 0}
        self.stopper = Stopper()
        self._k_listen = keys.modem_rx(listen_at, "broadcast")
        self._seq = 0

    def _send(self, kind: str, payload: bytes) -> None:
        now = self.clock.now()
        for a in self.agents:
            ev = m.BroadcastEvent(src="floater", payload=payload, t=now)
            self.bus.put(self.keys.modem_rx(a, "broadcast"), ev.encode())
            self.sent[kind] += 1

    def attack(self) -> None:
        for p in list(self.recorded[-20:]):
            self._send("replay", p)
        self._seq = self._seq % 255 + 1
        abort = acoustic.Command(seq=(200 + self._seq) % 255 + 1, target=0, op="abort")
        b = acoustic.Broadcast(seq=self._seq, entries=(), command=abort)
        self._send("forged_plain", acoustic.encode_broadcast(b))
        fake = bytearray(auth.seal(b, b"\x00" * 16, self.keys.fleet, 2**31 + self._seq))
        fake[-auth.MAC_BYTES:] = self.rng.bytes(auth.MAC_BYTES)
        self._send("forged_mac", bytes(fake))
        sealed = [p for p in self.recorded if p[0] >> 4 == auth.TYPE_AUTH_BROADCAST_COMMAND]
        if sealed:
            t = bytearray(sealed[-1])
            t[2:6] = (int.from_bytes(t[2:6], "big") + 1000).to_bytes(4, "big")
            t[8] = acoustic.COMMAND_OPS.index("abort")  # command section op byte
            self._send("tampered", bytes(t))

    async def run(self) -> None:
        sub = self.stopper.track(self.bus.subscribe(self._k_listen))
        next_attack = self.start_s
        try:
            while True:
                try:
                    s = await next_sample(sub, self.clock, next_attack)
                except BusClosed:
                    return
                if s is None:
                    self.attack()
                    next_attack += self.period_s
                    continue
                if s.key != self._k_listen:  # a wildcard or foreign key: not a broadcast heard
                    continue
                with contextlib.suppress(m.MessageError):
                    self.recorded.append(m.decode(m.BroadcastEvent, s.payload).payload)
        finally:
            sub.close()

    def stop(self) -> None:
        self.stopper.stop()
