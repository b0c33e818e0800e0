"""Our Micro-Modem driver with WHOI's ``acomms`` 3.1.1 at the other end of the water.

The emulated modems are judged by acomms in ``test_micromodem_acomms.py``; here our driver
(``common/drivers/micromodem.py``) runs one node and acomms, unmodified, the others: an acomms
host polls our agent for its status with an uplink and receives its whole status reply (heading,
depth and flags, which the 13-bit mini-packet cannot carry), and our Floater polls, pings and
broadcasts to acomms hosts.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from queue import Queue
from typing import Any

import pytest
from acomms_rig import ADDRESSES, AcommsRig, acomms_rig, set_config

from common import acoustic
from common import messages as m

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")

STATUS = acoustic.StatusReply(behaviour="heb-fencing", state="running", cmd_seq=42,
                              heading_rad=2.0, depth_m=1.2, flags=1)


def _confirmed(rig: AcommsRig, node: str, within_s: float = 30.0) -> None:
    deadline = time.monotonic() + within_s
    while not rig.drivers[node].address_confirmed:
        assert time.monotonic() < deadline, f"{node}'s driver never confirmed its address"
        time.sleep(0.05)


def _put(rig: AcommsRig, node: str, kind: str, msg: m.Message) -> None:
    assert rig.bus is not None
    bus = rig.bus
    rig.call(lambda: bus.put(rig.server.keys.modem_tx(node, kind), msg.encode()))


def _next(rig: AcommsRig, sub: Any, within_s: float = 30.0) -> Any:
    async def get() -> Any:
        return await asyncio.wait_for(sub.get_timeout(None), within_s)
    return asyncio.run_coroutine_threadsafe(get(), rig.loop).result(within_s + 5)


def _subscribe(rig: AcommsRig, node: str, kind: str) -> Any:
    assert rig.bus is not None
    bus = rig.bus
    return rig.call(lambda: bus.subscribe(rig.server.keys.modem_rx(node, kind)))


def _ours(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, node: str
          ) -> Iterator[AcommsRig]:
    """acomms hosts on every modem but ``node``'s, which our driver runs; periodic CAREV off."""
    tmp: Path = tmp_path_factory.mktemp(f"ours-{node}-{request.param}")
    with acomms_rig(tmp, request.param, ours=(node,)) as r:
        for mod in r.modems.values():
            assert set_config(mod, "REV", 0) == {"REV", "0"}
        _confirmed(r, node)
        yield r


@pytest.fixture(scope="module", params=["pty", "tcp"])
def agent_rig(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
              ) -> Iterator[AcommsRig]:
    yield from _ours(request, tmp_path_factory, "agent1")


@pytest.fixture(scope="module", params=["pty", "tcp"])
def floater_rig(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
                ) -> Iterator[AcommsRig]:
    yield from _ours(request, tmp_path_factory, "floater")


def test_an_acomms_host_polls_our_agent_for_its_whole_status(agent_rig: AcommsRig) -> None:
    rig = agent_rig
    _put(rig, "agent1", "reply", m.ReplyPayload(payload=acoustic.encode_status(STATUS)))
    deadline = time.monotonic() + 30.0
    while rig.drivers["agent1"]._reply != acoustic.encode_status(STATUS):  # the bus delivered
        assert time.monotonic() < deadline, "the driver never got its tx/reply"
        time.sleep(0.05)
    fl = rig.modems["floater"]
    fl.send_uplink_request(ADDRESSES["agent1"], rate_num=1)  # $CCCYC,0,2,1,1,0,1
    data = fl.wait_for_data_packet(timeout=20)
    assert data is not None, "acomms got no data from our agent"
    back = acoustic.decode(bytes(data))
    assert isinstance(back, acoustic.StatusReply)
    assert (back.cmd_seq, back.state, back.behaviour, back.depth_m, back.flags) == \
        (42, "running", "heb-fencing", 1.2, 1)
    assert back.heading_rad == pytest.approx(2.0, abs=0.013)
    assert rig.drivers["agent1"].uplinks["answered"] >= 1


def test_our_floater_polls_an_acomms_host(floater_rig: AcommsRig) -> None:
    rig = floater_rig
    a2 = rig.modems["agent2"]
    a2.set_uplink_data_function(lambda drq: bytearray(acoustic.encode_status(STATUS)))
    uni = _subscribe(rig, "floater", "unicast")
    assert rig.call(lambda: rig.drivers["floater"].poll("agent2"))
    ev = m.decode(m.UnicastEvent, _next(rig, uni).payload)
    assert ev.src == "agent2" and ev.payload == acoustic.encode_status(STATUS)


def test_our_floater_pings_and_broadcasts_to_acomms_hosts(floater_rig: AcommsRig) -> None:
    rig = floater_rig
    rng = _subscribe(rig, "floater", "range")
    _put(rig, "floater", "ping", m.PingRequest(dst="agent1", timeout_s=3.0))
    ev = m.decode(m.RangeEvent, _next(rig, rng).payload)
    assert not ev.timeout and ev.range_m is not None
    assert ev.range_m == pytest.approx(rig.true_range("agent1"), abs=1.0)
    payload = bytes(range(64))
    queues: dict[str, Queue[Any]] = {n: Queue() for n in ("agent1", "agent2")}
    for n, q in queues.items():
        rig.modems[n].attach_packetrx_queue(q)
    _put(rig, "floater", "broadcast", m.BroadcastRequest(payload=payload))
    for q in queues.values():
        pkt = q.get(timeout=20)
        assert (pkt.cycleinfo.src, pkt.cycleinfo.dest, pkt.cycleinfo.num_frames) == (1, 0, 1)
        assert b"".join(bytes(f.data) for f in pkt.frames) == payload
    for n, q in queues.items():
        rig.modems[n].detach_packetrx_queue(q)
