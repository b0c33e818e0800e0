"""The distributed simulation: real processes, real Zenoh sessions on loopback."""

from __future__ import annotations

import asyncio
import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common import acoustic
from common import messages as m
from common.config import load
from common.keys import Keys
from common.zenoh_bus import ZenohBus
from hsurf.launcher import (
    Launcher,
    connect_endpoint,
    free_tcp_port,
    run_distributed,
    write_credentials,
)

FLEET = "t"


@pytest.mark.parametrize("behaviour", ["heb-fencing", "rvb-fencing", "heb-milling",
                                       "rvb-milling"])
def test_short_mission_per_behaviour(behaviour: str, tmp_path: Path) -> None:
    cfg = load(None, {"behaviour": behaviour, "agents": 2, "duration_s": 120, "fleet": FLEET,
                      "output.figure": False})
    met = run_distributed(cfg, tmp_path)  # lockstep: the same result on an idle or busy machine
    d = met["distributed"]
    assert d["clock"] == "lockstep"
    assert d["nodes"] == ["agent1", "agent2", "emulator", "floater"]
    assert set(d["exit_codes"].values()) == {0}, d["exit_codes"]  # every process stopped cleanly
    rows = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert len(rows) > 0.95 * 3 * 120 / 0.5  # the Floater and 2 agents every 0.5 s
    for node in ("agent1", "agent2"):
        a = [ln.split(",") for ln in rows[1:] if f",{node}," in ln]
        xs = [(float(r[2]), float(r[3])) for r in a]
        moved = ((xs[-1][0] - xs[0][0]) ** 2 + (xs[-1][1] - xs[0][1]) ** 2) ** 0.5
        assert moved > 2.0  # the controller drove it
    assert met["run"]["agents"] == 2


def _topology(tmp_path: Path, clock: str) -> Iterator[Launcher]:
    cfg = load(None, {"agents": 2, "duration_s": 100_000, "fleet": FLEET})
    listen = f"tcp/127.0.0.1:{free_tcp_port()}"
    la = Launcher(cfg, tmp_path, listen, time_scale=10.0, clock=clock)
    la.zenoh_files = write_credentials(tmp_path / "zenoh", cfg.fleet, la.node_names())
    scen = tmp_path / "scenario.json"
    scen.write_text(json.dumps(cfg.to_dict()))
    la.start_router()
    la.epoch = time.time() + 4.0  # type: ignore[attr-defined]
    la.start_services(scen, la.epoch)  # type: ignore[attr-defined]
    try:
        yield la
    finally:
        la.stop_all(timeout_s=3.0)


@pytest.fixture
def topology(tmp_path: Path) -> Iterator[Launcher]:
    """Router + emulator + floater + 2 agents as processes, secured, running until torn down,
    on lockstep virtual time (what these tests check is behaviour, not timing)."""
    yield from _topology(tmp_path, "lockstep")


@pytest.fixture
def scaled_topology(tmp_path: Path) -> Iterator[Launcher]:
    """The same on the scaled clock (time scale 10), for what lockstep does not model (a router
    restart: every session loses its link at once)."""
    yield from _topology(tmp_path, "scaled")


def creds(la: Launcher, user: str) -> dict[str, object]:
    return json.loads(la.zenoh_files[user].read_text())


async def _until(pred, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


async def _alive_watch(bus: ZenohBus, state: dict[str, bool]) -> None:
    sub = bus.subscribe_alive(Keys(FLEET).alive("**"))
    async for s in sub:
        state[s.key.rsplit("/", 1)[-1]] = s.payload == b"+"


async def test_agent_killed_and_restarted_is_seen_and_readmitted(topology: Launcher) -> None:
    la = topology
    ep = connect_endpoint(la.listen)
    bus = await ZenohBus.open(mode="client", connect=[ep], config_json=creds(la, "observer"))
    try:
        alive: dict[str, bool] = {}
        watch = asyncio.create_task(_alive_watch(bus, alive))
        await _until(lambda: all(alive.get(n) for n in la.node_names()), 20, "every token")
        sched = bus.subscribe(Keys(FLEET).floater_schedule())
        active: dict[str, bool] = {}

        async def read_sched() -> None:
            async for s in sched:
                tel = m.decode(m.ScheduleTelemetry, s.payload)
                for k, v in tel.agents.items():
                    active[k] = bool(v["active"]) and v["range_m"] is not None

        reader = asyncio.create_task(read_sched())
        await _until(lambda: active.get("1") and active.get("2"), 30, "both agents ranged")
        victim = next(p for p in la.procs if p.name == "agent2")
        victim.popen.send_signal(signal.SIGKILL)
        await _until(lambda: alive.get("agent2") is False, 15, "agent2's token to vanish")
        # On lockstep the master dropped agent2 from the barrier and muted its modem (a dead
        # vehicle in the water); the others go on. Restart it: it rejoins at the present.
        args = victim.popen.args[3:]  # type: ignore[index]
        la.procs.remove(victim)
        la._spawn("agent2", list(args))
        await _until(lambda: alive.get("agent2") is True, 20, "agent2's token to come back")
        assert alive.get("agent1") is True  # nobody else was disturbed
        reader.cancel()
        watch.cancel()
    finally:
        await bus.close()


async def test_independent_client_sees_every_modem_message(topology: Launcher) -> None:
    la = topology
    keys = Keys(FLEET)
    bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(la.listen)],
                              config_json=creds(la, "observer"))
    try:
        sub = bus.subscribe(f"hsurf/{FLEET}/modem/**")
        seen: dict[str, int] = {}
        decoders = {"tx/ping": m.PingRequest, "tx/broadcast": m.BroadcastRequest,
                    "tx/reply": m.ReplyPayload, "rx/range": m.RangeEvent, "rx/ping": m.PingEvent,
                    "rx/broadcast": m.BroadcastEvent, "status": m.ModemStatus}
        want = {*decoders, "status-reply"}
        end = time.monotonic() + 40
        while not want <= set(seen) and time.monotonic() < end:
            s = await sub.get_timeout(1.0)
            if s is None:
                continue
            parts = s.key.split("/")
            kind = parts[-1] if parts[-1] == "status" else "/".join(parts[-2:])
            msg = m.decode(decoders[kind], s.payload, s.key)  # the documented payload
            if kind == "rx/range" and not msg.timeout:  # type: ignore[attr-defined]
                assert 0 < msg.range_m < 100  # type: ignore[attr-defined]
                if msg.payload:  # type: ignore[attr-defined]  # the agent's status, once set
                    reply = acoustic.decode(msg.payload)  # type: ignore[attr-defined]
                    assert isinstance(reply, acoustic.StatusReply)
                    seen["status-reply"] = 1
            if kind == "rx/broadcast":
                pkt = acoustic.decode(msg.payload)  # type: ignore[attr-defined]
                assert isinstance(pkt, acoustic.Broadcast)
            seen[kind] = seen.get(kind, 0) + 1
        assert want <= set(seen), f"missing {want - set(seen)}"
        assert keys.modem_rx("floater", "range").startswith(f"hsurf/{FLEET}/modem/floater")
    finally:
        await bus.close()


async def test_agents_cannot_read_ground_truth_and_strangers_cannot_connect(
    topology: Launcher,
) -> None:
    la = topology
    ep = connect_endpoint(la.listen)
    truth = Keys(FLEET).sim_truth_all()
    spy = await ZenohBus.open(mode="client", connect=[ep], config_json=creds(la, "agent1"))
    obs = await ZenohBus.open(mode="client", connect=[ep], config_json=creds(la, "observer"))
    try:
        spy_sub = spy.subscribe(truth)
        spy_modem = spy.subscribe(Keys(FLEET).modem_rx("agent1", "broadcast"))
        obs_sub = obs.subscribe(truth)
        got = 0
        end = time.monotonic() + 30
        while got < 20 and time.monotonic() < end:
            if await obs_sub.get_timeout(1.0) is not None:
                got += 1
        assert got >= 20  # the truth is flowing...
        assert spy_sub.get_nowait() is None  # ...but not to an agent's credentials
        assert await spy_modem.get_timeout(10.0) is not None  # which still get their modem's
        # broadcasts (and nothing else: tests/integration/test_acl_matrix.py)
    finally:
        await spy.close()
        await obs.close()
    with pytest.raises(Exception, match="connect"):
        await ZenohBus.open(mode="client", connect=[ep])  # no credentials
    wrong = dict(creds(la, "observer"))
    wrong["transport/auth/usrpwd/password"] = "guess"
    with pytest.raises(Exception, match="connect"):
        await ZenohBus.open(mode="client", connect=[ep], config_json=wrong)


async def test_processes_stop_cleanly_on_sigterm(tmp_path: Path) -> None:
    """Each node, up and past t = 0, exits 0 on SIGTERM (how long it takes is measured, not
    asserted: a loaded machine may be slow; hsurf sim's own deadline is in test_supervision)."""
    cfg = load(None, {"agents": 1, "duration_s": 10_000, "fleet": FLEET})
    la = Launcher(cfg, tmp_path, f"tcp/127.0.0.1:{free_tcp_port()}", time_scale=10.0)
    scen = tmp_path / "scenario.json"
    scen.write_text(json.dumps(cfg.to_dict()))
    la.start_router()
    epoch = time.time() + 2.0
    la.start_services(scen, epoch)
    try:
        bus = await ZenohBus.open(mode="client", connect=[connect_endpoint(la.listen)])
        try:
            alive: dict[str, bool] = {}
            watch = asyncio.create_task(_alive_watch(bus, alive))
            await _until(lambda: all(alive.get(n) for n in la.node_names()), 120, "every token")
            await _until(lambda: time.time() > epoch + 0.5, 120, "t = 0 passed")
            watch.cancel()
        finally:
            await bus.close()
        for p in la.procs:
            assert p.popen.poll() is None, p.log_path.read_text()
        for p in [p for p in la.procs if p.name != "router"]:
            t0 = time.monotonic()
            p.popen.send_signal(signal.SIGTERM)
            code = await asyncio.to_thread(p.popen.wait, 60.0)
            assert code == 0, (p.name, p.log_path.read_text())
            print(f"{p.name}: exit 0 {time.monotonic() - t0:.2f} s after SIGTERM")
    finally:
        la.stop_all(timeout_s=3.0)
