"""The operators' dashboard in a browser, over a real distributed simulation on real Zenoh.

One secured run for the whole module: ``hsurf router``, ``emulator``, ``floater`` and three
``agent`` processes (the launcher's pieces, per-user credentials and the router's access
control), and three ``hsurf monitor`` processes: an operator's (recording to MCAP and serving
Foxglove), one run with the *viewer's* credentials but claiming the operator role (to show that
the router, not the page, stops a viewer), and a viewer's. Chromium (Debian's ``/usr/bin/chromium``)
is driven by Playwright. Every wait is bounded; nothing sleeps to synchronise.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import pytest_asyncio
from lichtblick_client import install, receive

from common import acoustic
from common import messages as m
from common.config import load
from common.keys import Keys
from common.zenoh_bus import ZenohBus
from hsurf.launcher import (
    ROLE_FIELD,
    Launcher,
    Proc,
    connect_endpoint,
    free_tcp_port,
    write_credentials,
)
from tests.browser import chromium_context, needs_chromium

FLEET = "op"
K = Keys(FLEET)
AGENTS = ("agent1", "agent2", "agent3")

pytestmark = [
    pytest.mark.asyncio(loop_scope="module"),
    needs_chromium,
]


def wait_port(port: int, proc: Proc, timeout: float = 20.0) -> None:
    """Until something accepts on 127.0.0.1:port (or the process dies): each try bounded."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.popen.poll() is not None:
            raise AssertionError(f"{proc.name} exited: {proc.log_path.read_text()[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), 0.2):
                return
        except OSError:
            time.sleep(0.05)  # retry pacing of a connect poll
    raise AssertionError(f"{proc.name}: nothing listens on {port} after {timeout} s")


@dataclass
class Fleet:
    la: Launcher
    endpoint: str
    operator_url: str
    spoof_url: str  # viewer credentials, page claiming the operator role
    viewer_url: str
    foxglove_port: int
    lichtblick_port: int
    mcap: Path
    tmp: Path

    def creds(self, user: str) -> dict[str, Any]:
        return json.loads(self.la.zenoh_files[user].read_text())

    def proc(self, name: str) -> Proc:
        return next(p for p in self.la.procs if p.name == name)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    tmp = tmp_path_factory.mktemp("operators")
    cfg = load(None, {"agents": 3, "duration_s": 100_000, "fleet": FLEET})
    la = Launcher(cfg, tmp, f"tcp/127.0.0.1:{free_tcp_port()}", time_scale=5.0)
    la.zenoh_files = write_credentials(tmp / "zenoh", FLEET, la.node_names())
    scen = tmp / "scenario.json"
    scen.write_text(json.dumps(cfg.to_dict()))
    ep = connect_endpoint(la.listen)
    try:
        la.start_router()
        la.start_services(scen, time.time() + 4.0)
        ports = [free_tcp_port() for _ in range(5)]
        mcap = tmp / "run.mcap"
        monitors = [
            ("monitor-operator", "operator", None,
             ["--record", str(mcap), "--foxglove", f"127.0.0.1:{ports[3]}",
              "--lichtblick", f"127.0.0.1:{ports[4]}"]),
            ("monitor-spoof", "spoof", "operator", []),
            ("monitor-viewer", "viewer", None, []),  # the role from the credential file
        ]
        # The spoofing page: the viewer's user and password in a file that does not say its
        # role (as a hand-written one would), so the page believes --role operator.
        unlabelled = json.loads(la.zenoh_files["viewer"].read_text())
        unlabelled.pop(ROLE_FIELD)
        (tmp / "viewer-unlabelled.json").write_text(json.dumps(unlabelled))
        files = {**la.zenoh_files, "spoof": tmp / "viewer-unlabelled.json"}
        for (name, user, role, extra), port in zip(monitors, ports, strict=False):
            la._spawn(name, ["monitor", "--connect", ep, "--fleet", FLEET, "--zenoh-config",
                             str(files[user]), *(["--role", role] if role else []),
                             "--listen", f"127.0.0.1:{port}", *extra])
        for (name, *_), port in zip(monitors, ports, strict=False):
            wait_port(port, next(p for p in la.procs if p.name == name))
        yield Fleet(la, ep, *(f"http://127.0.0.1:{p}/" for p in ports[:3]), ports[3], ports[4],
                    mcap, tmp)
    finally:
        la.stop_all(timeout_s=3.0)


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def browser() -> AsyncIterator[Any]:
    async with chromium_context() as ctx:
        yield ctx


async def observer(fleet: Fleet) -> ZenohBus:
    return await ZenohBus.open(mode="client", connect=[fleet.endpoint],
                               config_json=fleet.creds("observer"))


async def api(url: str, path: str, body: Any = None) -> Any:
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=10)) as s:
        if body is None:
            async with s.get(url + path) as r:
                return await r.json()
        async with s.post(url + path, json=body) as r:
            return await r.json()


async def until_state(url: str, pred: Any, timeout: float, what: str) -> Any:
    """Poll the dashboard's state until ``pred(state)`` (each poll bounded, deadline overall)."""
    end = time.monotonic() + timeout
    while True:
        st = await api(url, "api/state")
        if pred(st):
            return st
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}: {json.dumps(st)[:3000]}")
        await asyncio.sleep(0.25)  # poll pacing


def command(st: dict[str, Any], rid: str) -> dict[str, Any] | None:
    return next((c for c in st["commands"] if c["request_id"] == rid), None)


async def live_page(browser: Any, url: str) -> Any:
    page = await browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.js_errors = errors
    await page.goto(url, timeout=15_000)
    await page.wait_for_selector('#conn[data-live="true"]', timeout=15_000)
    return page


# --------------------------------------------------------------------------------------- tests


async def test_page_goes_live_with_every_agent(fleet: Fleet, browser: Any) -> None:
    page = await live_page(browser, fleet.operator_url)
    try:
        for node in AGENTS:
            await page.wait_for_selector(f'#agents tr[data-node="{node}"][data-link="ok"]',
                                         timeout=40_000)
        # Every cell filled: the Floater's ranges and each agent's status from its ping reply.
        await page.wait_for_function(
            """() => [...document.querySelectorAll('#agents tbody tr')].filter(r =>
                 [2, 7, 9].every(i => r.children[i].textContent !== '—')).length === 3""",
            timeout=30_000)
        for node in AGENTS:
            row = page.locator(f'#agents tr[data-node="{node}"] td')
            cells = await row.all_inner_texts()
            assert float(cells[2]) > 0  # range, m
            assert 0 <= float(cells[9]) < 360  # compass heading in degrees
            assert cells[7] == "heb-fencing" and cells[8] == "running"
        await page.wait_for_function(
            "document.getElementById('mission').textContent.includes('circle:30')",
            timeout=15_000)
        # The map is drawn: boundary, rings, tracks and markers leave many non-white pixels.
        inked = await page.evaluate("""() => {
            const c = document.getElementById('map'), d = c.getContext('2d')
                .getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] < 200) n++; return n; }""")
        assert inked > 2000
        await page.screenshot(path=str(fleet.tmp / "dashboard.png"), full_page=True)
        assert page.js_errors == []
    finally:
        await page.close()


async def test_command_round_trips_to_applied_on_every_agent(fleet: Fleet, browser: Any) -> None:
    page = await live_page(browser, fleet.operator_url)
    try:
        await page.wait_for_selector('#agents tr[data-node="agent3"]', timeout=40_000)
        await page.select_option("#cmd-behaviour", "heb-milling")
        await page.select_option("#cmd-direction", "-1")
        await page.fill("#cmd-k", "15")
        await page.click("#btn-behaviour")
        done = page.locator('.cmd[data-status="accepted"][data-all="applied"]')
        await done.first.wait_for(timeout=40_000)
        chips = await done.first.locator(".chip").all_inner_texts()
        assert sorted(chips) == [f"{n}: applied" for n in AGENTS]
        # The agents' own ping replies say so too (behaviour column, from their status).
        await page.wait_for_function(
            """() => [...document.querySelectorAll('#agents tbody tr')]
                 .map(r => r.children[7].textContent).join() ===
                 'heb-milling,heb-milling,heb-milling'""", timeout=20_000)
        assert page.js_errors == []
    finally:
        await page.close()


async def test_out_of_range_command_is_refused_with_its_reason_and_changes_nothing(
        fleet: Fleet, browser: Any) -> None:
    before = await until_state(fleet.operator_url, lambda s: s["mission"] and all(
        a["cmd_seq"] is not None for a in s["agents"]), 40, "the agents' status")
    seqs = {a["node"]: a["cmd_seq"] for a in before["agents"]}
    obs = await observer(fleet)
    page = await live_page(browser, fleet.operator_url)
    try:
        bcast = obs.subscribe(K.modem_tx("floater", "broadcast"))
        await page.fill("#cmd-a", "5000")
        await page.select_option("#cmd-shape", "circle")
        await page.click("#btn-shape")
        refused = page.locator('.cmd[data-status="refused"]')
        await refused.first.wait_for(timeout=20_000)
        assert "a_m = 5000 m is out of range: allowed 2..1000 m" in (
            await refused.first.locator(".reason").inner_text())
        out = await api(fleet.operator_url, "api/command", {"op": "start", "target": 9})
        st = await until_state(fleet.operator_url, lambda s: (command(s, out["request_id"]) or {})
                               .get("status") == "refused", 20, "the unknown-agent refusal")
        assert command(st, out["request_id"])["reason"].startswith("unknown agent 9")  # type: ignore[index]
        # Nothing changed: the next two cycles of broadcasts carry no new command...
        newest = max(seqs.values())
        for _ in range(6):
            s = await bcast.get_timeout(20.0)
            assert s is not None, "no broadcast"
            pkt = acoustic.decode(m.decode(m.BroadcastRequest, s.payload).payload)
            assert isinstance(pkt, acoustic.Broadcast)
            assert pkt.command is None or pkt.command.seq <= newest, pkt.command
        # ... and the mission and every agent's last applied command are as they were.
        after = await api(fleet.operator_url, "api/state")
        assert after["mission"]["shape"] == before["mission"]["shape"]
        assert {a["node"]: a["cmd_seq"] for a in after["agents"]} == seqs
        assert page.js_errors == []
    finally:
        await page.close()
        await obs.close()


async def test_a_viewer_cannot_command(fleet: Fleet, browser: Any) -> None:
    # The viewer's page (its role read from its credential file) offers no command at all...
    page = await live_page(browser, fleet.viewer_url)
    try:
        assert not await page.is_visible("#command-panel")
        assert not await page.is_visible("#btn-abort")
        assert await page.inner_text("#role") == "viewer: watching only"
    finally:
        await page.close()
    # ... and a page that claims to be an operator with a viewer's credentials gets nowhere:
    # the router drops its puts, so the Floater never answers and nothing reaches the agents.
    obs = await observer(fleet)
    op_bus = await ZenohBus.open(mode="client", connect=[fleet.endpoint],
                                 config_json=fleet.creds("operator"))
    viewer_bus = await ZenohBus.open(mode="client", connect=[fleet.endpoint],
                                     config_json=fleet.creds("viewer"))
    try:
        cmds = obs.subscribe(K.operator_command())
        acks = obs.subscribe(K.operator_ack())
        out = await api(fleet.spoof_url, "api/command", {"op": "abort", "target": 0})
        viewer_bus.put(K.operator_command(), m.OperatorCommand(
            t=0.0, op="abort", request_id="viewer-direct").encode())
        # An operator's put of a harmless command does arrive (the control of the experiment).
        probe = m.OperatorCommand(t=0.0, op="start", request_id="operator-probe")

        async def probe_acked() -> None:
            while True:
                op_bus.put(K.operator_command(), probe.encode())
                a = await acks.get_timeout(1.0)
                while a is not None:
                    if m.decode(m.OperatorAck, a.payload).request_id == "operator-probe":
                        return
                    a = acks.get_nowait()

        await asyncio.wait_for(probe_acked(), 20.0)
        st = await until_state(fleet.spoof_url, lambda s: (command(s, out["request_id"]) or {})
                               .get("status") == "unanswered", 20, "the unanswered command")
        assert "not permitted" in command(st, out["request_id"])["reason"]  # type: ignore[index]
        seen = set()
        while (s := cmds.get_nowait()) is not None:
            seen.add(m.decode(m.OperatorCommand, s.payload).request_id)
        assert "operator-probe" in seen
        assert out["request_id"] not in seen and "viewer-direct" not in seen
        after = await api(fleet.operator_url, "api/state")
        assert all(a["state"] == "running" for a in after["agents"]), after["agents"]
    finally:
        await viewer_bus.close()
        await op_bus.close()
        await obs.close()


async def test_a_client_without_credentials_cannot_connect(fleet: Fleet) -> None:
    with pytest.raises(Exception, match="connect"):
        await ZenohBus.open(mode="client", connect=[fleet.endpoint])
    wrong = {**fleet.creds("operator"), "transport/auth/usrpwd/password": "guess"}
    with pytest.raises(Exception, match="connect"):
        await ZenohBus.open(mode="client", connect=[fleet.endpoint], config_json=wrong)
    p = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "hsurf.cli", "monitor", "--connect", fleet.endpoint, "--fleet",
        FLEET, "--listen", f"127.0.0.1:{free_tcp_port()}", stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)
    _out, err = await asyncio.wait_for(p.communicate(), 60.0)
    assert p.returncode == 1 and b"hsurf monitor: error" in err and b"connect" in err


async def test_agent_is_marked_stale_when_its_process_is_killed(
        fleet: Fleet, browser: Any) -> None:
    page = await live_page(browser, fleet.operator_url)
    try:
        await page.wait_for_selector('#agents tr[data-node="agent2"][data-stale="false"]',
                                     timeout=40_000)
        fleet.proc("agent2").popen.send_signal(signal.SIGKILL)
        row = page.locator('#agents tr[data-node="agent2"][data-stale="true"]')
        await row.wait_for(timeout=20_000)
        text = await row.locator('td[data-field="link"]').inner_text()
        assert "OFFLINE" in text or "STALE" in text, text
        assert await page.locator('#agents tr[data-node="agent1"]').get_attribute(
            "data-link") != "offline"
        await page.wait_for_function(
            "document.getElementById('events').textContent.includes('agent2 process is gone')",
            timeout=10_000)
    finally:
        await page.close()


async def test_recording_has_every_key_and_replay_drives_the_dashboard(
        fleet: Fleet, browser: Any) -> None:
    # ``hsurf record`` alongside, with the recorder's credentials, for a few seconds.
    rec_file = fleet.tmp / "record.mcap"
    recorder = fleet.la._spawn("record", [
        "record", "--connect", fleet.endpoint, "--fleet", FLEET, "--zenoh-config",
        str(fleet.la.zenoh_files["recorder"]), "--out", str(rec_file), "--duration", "4"])
    # Foxglove's live WebSocket (subprotocol foxglove.sdk.v1) advertises the bus's channels.
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=20)) as s, \
            s.ws_connect(f"ws://127.0.0.1:{fleet.foxglove_port}",
                         protocols=["foxglove.sdk.v1"]) as ws:
        assert ws.protocol == "foxglove.sdk.v1"
        topics: set[str] = set()
        while K.floater_schedule() not in topics:
            msg = await ws.receive(timeout=15.0)
            if msg.type == aiohttp.WSMsgType.TEXT:
                d = json.loads(msg.data)
                if d.get("op") == "advertise":
                    topics |= {c["topic"] for c in d["channels"]}
        assert K.foxglove_map("agent1") in topics
    # Lichtblick's protocol (foxglove.websocket.v1) on the same monitor, with Foxglove's own
    # client library: the live fleet's channels and data.
    got = await receive(install(fleet.tmp / "lichtblick"),
                        f"ws://127.0.0.1:{fleet.lichtblick_port}",
                        [K.foxglove_map("agent2"), K.floater_schedule()], n=2)
    assert got["protocol"] == "foxglove.websocket.v1"
    fix = got["received"][K.foxglove_map("agent2")][0]
    assert fix["schemaName"] == "foxglove.LocationFix"
    assert abs(fix["data"]["latitude"] - 43.7) < 0.01
    obs = await observer(fleet)
    try:
        everything = obs.subscribe(K.fleet_all())
        out = await api(fleet.operator_url, "api/command", {"op": "start", "target": 0})
        await until_state(fleet.operator_url, lambda st: (command(st, out["request_id"]) or {})
                          .get("status") == "accepted", 20, "the command's acceptance")
        mon = fleet.proc("monitor-operator")
        mon.popen.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(asyncio.to_thread(mon.popen.wait), 20.0) == 0
        seen = set()
        while (s := everything.get_nowait()) is not None:
            seen.add(s.key)
    finally:
        await obs.close()
    from hsurf.recording import mcap_topics

    topics = mcap_topics(fleet.mcap)
    p = f"hsurf/{FLEET}/"
    want = {p + k for k in (
        "telemetry/floater/schedule", "telemetry/floater/mission", "operator/command",
        "operator/ack", "modem/floater/tx/ping", "modem/floater/tx/broadcast",
        "modem/floater/rx/range", "modem/floater/status", "sim/truth/floater",
        *(f"alive/{n}" for n in ("emulator", "floater", *AGENTS)),
        *(f"{k}" for n in AGENTS for k in (
            f"modem/{n}/rx/broadcast", f"modem/{n}/rx/ping", f"modem/{n}/tx/reply",
            f"modem/{n}/status", f"vehicle/{n}/cmd", f"vehicle/{n}/state", f"sim/truth/{n}",
            f"telemetry/{n}/controller")))}
    assert want <= set(topics), sorted(want - set(topics))
    assert seen <= set(topics), sorted(seen - set(topics))  # every key the bus carried
    assert all(topics[k][0] == "json" and topics[k][1].startswith("hsurf.") for k in want)
    assert topics[K.foxglove_map("agent1")][1] == "foxglove.LocationFix"
    assert await asyncio.wait_for(asyncio.to_thread(recorder.popen.wait), 30.0) == 0
    recorded = mcap_topics(rec_file)
    assert {p + "telemetry/floater/schedule", p + "sim/truth/agent1"} <= set(recorded)
    # Replay it on a router of its own; a fresh dashboard shows the run again.
    rport, hport = free_tcp_port(), free_tcp_port()
    la = fleet.la
    rep = la._spawn("replay", ["replay", str(fleet.mcap), "--listen", f"tcp/127.0.0.1:{rport}",
                               "--speed", "3", "--loop"])
    wait_port(rport, rep)
    mon2 = la._spawn("monitor-replay", ["monitor", "--connect", f"tcp/127.0.0.1:{rport}",
                                        "--fleet", FLEET, "--listen", f"127.0.0.1:{hport}"])
    wait_port(hport, mon2)
    page = await live_page(browser, f"http://127.0.0.1:{hport}/")
    try:
        for node in AGENTS:
            await page.wait_for_selector(f'#agents tr[data-node="{node}"]', timeout=30_000)
        await page.wait_for_function(
            """() => { const t = document.querySelector(
                '#agents tr[data-node="agent1"]').children[2].textContent;
              return t !== '—' && Number(t) > 0; }""", timeout=30_000)
        t1 = float(await page.inner_text("#time"))
        await page.wait_for_function(f"Number(document.getElementById('time').textContent) > {t1}",
                                     timeout=20_000)  # the replay is live, not a still
        assert page.js_errors == []
    finally:
        await page.close()
        for proc in (mon2, rep):
            proc.popen.send_signal(signal.SIGTERM)
            await asyncio.wait_for(asyncio.to_thread(proc.popen.wait), 20.0)
