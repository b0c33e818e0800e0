"""Lichtblick's protocol: the recorder's live ``foxglove.websocket.v1`` server, judged by
Foxglove's own client library ``@foxglove/ws-protocol`` (npm, vendored) run under node."""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path

import aiohttp
import pytest
from jsonschema import Draft202012Validator
from lichtblick_client import install, receive

from common import messages as m
from common.bus import InProcessBus
from common.keys import Keys
from hsurf.recording import McapRecorder
from hsurf.schemas import foxglove_schema

EPOCH = 1_765_000_000.0
K = Keys("sim")

pytestmark = pytest.mark.skipif(shutil.which("node") is None, reason="needs node")


@pytest.fixture(scope="module")
def client_js(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return install(tmp_path_factory.mktemp("lichtblick"))


async def _feed(bus: InProcessBus, stop: asyncio.Event) -> None:
    """A fleet on the bus: the truth and schedule of agent1 every 50 ms of a 10 Hz fleet time."""
    t = 0.0
    while not stop.is_set():
        t += 0.1
        bus.put(K.sim_truth("agent1"), m.Truth(t=t, x=10.0 + t, y=-5.0, psi=0.5).encode())
        bus.put(K.floater_schedule(), m.ScheduleTelemetry(t=t, cycle_s=4.0, agents={"1": {
            "active": True, "range_m": 11.0, "attempts": 3, "successes": 3,
            "misses": 0}}).encode())
        await asyncio.sleep(0.05)  # the feed's pace, not a synchronisation


async def test_a_lichtblick_client_connects_lists_channels_and_receives_data(
        client_js: Path) -> None:
    bus = InProcessBus()
    rec = McapRecorder(bus, K, None, lichtblick="127.0.0.1:0", epoch=EPOCH)
    await asyncio.wait_for(rec.start_live(), 10.0)  # run() does it too, if not done yet
    task = asyncio.create_task(rec.run())
    stop = asyncio.Event()
    feed = asyncio.create_task(_feed(bus, stop))
    try:
        assert rec.lichtblick is not None
        url = f"ws://127.0.0.1:{rec.lichtblick.port}"
        topics = [K.sim_truth("agent1"), K.foxglove_map("agent1"), K.floater_schedule()]
        got = await receive(client_js, url, topics)
        # A server that answers the old subprotocol, and Foxglove's client takes it.
        assert got["protocol"] == "foxglove.websocket.v1" and got["server"] == "hsurf sim"
        assert set(topics) <= set(got["topics"])
        fixes = got["received"][K.foxglove_map("agent1")]
        validator = Draft202012Validator(foxglove_schema("LocationFix"))
        for f in fixes:
            assert f["schemaName"] == "foxglove.LocationFix" and f["encoding"] == "json"
            assert not list(validator.iter_errors(f["data"]))
            ts = f["data"]["timestamp"]
            assert int(f["timestamp"]) == ts["sec"] * 1_000_000_000 + ts["nsec"]  # one clock
        truth = got["received"][K.sim_truth("agent1")][0]
        assert truth["schemaName"] == "hsurf.Truth" and truth["data"]["x"] > 10.0
        assert abs(int(truth["timestamp"]) / 1e9 - (EPOCH + truth["data"]["t"])) < 1e-3
        sched = got["received"][K.floater_schedule()][0]
        assert json.loads(sched["schema"])["properties"]["agents"]["patternProperties"]
    finally:
        stop.set()
        await feed
        await rec.aclose()
        await asyncio.wait_for(task, 10.0)


async def test_the_v1_server_refuses_a_client_without_its_subprotocol() -> None:
    bus = InProcessBus()
    rec = McapRecorder(bus, K, None, lichtblick="127.0.0.1:0", epoch=EPOCH)
    await rec.start_live()
    try:
        assert rec.lichtblick is not None
        async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=10)) as s, \
                s.ws_connect(f"ws://127.0.0.1:{rec.lichtblick.port}",
                             protocols=["foxglove.sdk.v1"]) as ws:
            msg = await ws.receive(timeout=10.0)
            assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
            assert ws.close_code == 1002
    finally:
        await rec.aclose()


async def test_the_v1_server_stops_with_a_client_still_connected() -> None:
    rec = McapRecorder(InProcessBus(), K, None, lichtblick="127.0.0.1:0", epoch=EPOCH)
    await rec.start_live()
    assert rec.lichtblick is not None
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=10)) as s, \
            s.ws_connect(f"ws://127.0.0.1:{rec.lichtblick.port}",
                         protocols=["foxglove.websocket.v1"]) as ws:
        assert json.loads((await ws.receive(timeout=10.0)).data)["op"] == "serverInfo"
        await asyncio.wait_for(rec.aclose(), 10.0)  # the open socket does not hold it
        msg = await ws.receive(timeout=10.0)
        assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
