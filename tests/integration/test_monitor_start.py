"""``hsurf record`` and ``hsurf monitor`` started before the router: they wait with backoff and
say so; ``--wait`` bounds it. The dashboard's role comes from the credential file."""

from __future__ import annotations

import asyncio
import json
import os
import sys
from pathlib import Path

import pytest

from common.config import ConfigError
from common.zenoh_bus import ZenohBus
from hsurf.launcher import ROLE_FIELD, free_tcp_port, write_credentials
from hsurf.monitor.server import dashboard_role
from hsurf.monitor.view import FleetView

ROOT = Path(__file__).resolve().parents[2]


async def _hsurf(*args: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "hsurf.cli", *args, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(ROOT)})


async def _line_with(p: asyncio.subprocess.Process, text: str, timeout: float) -> str:
    assert p.stdout is not None
    async def scan() -> str:
        while True:
            line = (await p.stdout.readline()).decode()  # type: ignore[union-attr]
            assert line, f"exited before saying {text!r}"
            if text in line:
                return line
    return await asyncio.wait_for(scan(), timeout)


async def test_record_waits_for_the_router_then_records(tmp_path: Path) -> None:
    port = free_tcp_port()
    out = tmp_path / "late.mcap"
    p = await _hsurf("record", "--connect", f"tcp/127.0.0.1:{port}", "--out", str(out),
                     "--duration", "2")
    router = None
    try:
        line = await _line_with(p, "waiting for the router", 30.0)
        assert line.startswith("hsurf record: waiting for the router at tcp/127.0.0.1:")
        router = await ZenohBus.open(mode="router", listen=[f"tcp/127.0.0.1:{port}"])
        await _line_with(p, "connected to the router", 30.0)
        await _line_with(p, "recording fleet 'sim'", 30.0)
        assert await asyncio.wait_for(p.wait(), 30.0) == 0
        assert out.stat().st_size > 0
    finally:
        if p.returncode is None:
            p.kill()
            await p.wait()
        if router is not None:
            await router.close()


async def test_wait_bounds_the_wait_and_a_missing_credential_file_is_bad_input(
        tmp_path: Path) -> None:
    port = free_tcp_port()
    p = await _hsurf("monitor", "--connect", f"tcp/127.0.0.1:{port}", "--listen",
                     f"127.0.0.1:{free_tcp_port()}", "--wait", "1")
    _out, err = await asyncio.wait_for(p.communicate(), 60.0)
    assert p.returncode == 1 and b"no router at tcp/127.0.0.1:" in err, err
    p = await _hsurf("record", "--connect", f"tcp/127.0.0.1:{port}", "--out",
                     str(tmp_path / "x.mcap"), "--zenoh-config", str(tmp_path / "none.json"),
                     "--wait", "0.5")
    out, err = await asyncio.wait_for(p.communicate(), 60.0)
    assert p.returncode == 2 and b"--zenoh-config" in err and b"no such file" in err, err
    assert b"waiting for" in out


async def test_the_role_comes_from_the_credentials_and_cannot_be_widened(
        tmp_path: Path) -> None:
    assert dashboard_role({ROLE_FIELD: "viewer"}, None, "v.json") == "viewer"
    assert dashboard_role({ROLE_FIELD: "observer"}, None, "o.json") == "observer"
    assert dashboard_role({ROLE_FIELD: "operator"}, "viewer", "o.json") == "viewer"
    assert dashboard_role({}, None, None) == "operator"  # no credentials: an open router
    files = write_credentials(tmp_path / "zenoh", "x", ["floater", "agent1", "emulator"])
    roles = {u: json.loads(f.read_text()).get(ROLE_FIELD) for u, f in files.items()}
    assert roles == {"floater": "floater", "agent1": "agent", "emulator": "emulator",
                     "recorder": "recorder", "observer": "observer", "operator": "operator",
                     "viewer": "viewer", "faults": "faults", "router": None}
    watching = {u for u, r in roles.items() if r and not FleetView("x", role=r).can_command}
    assert watching == set(roles) - {"operator", "router"}  # only an operator's page commands
    with pytest.raises(ConfigError, match="a viewer's"):
        dashboard_role({ROLE_FIELD: "viewer"}, "operator", "v.json")
    creds = tmp_path / "viewer.json"
    creds.write_text(json.dumps({"transport/auth/usrpwd/user": "viewer",
                                 "transport/auth/usrpwd/password": "x", ROLE_FIELD: "viewer"}))
    p = await _hsurf("monitor", "--zenoh-config", str(creds), "--role", "operator")
    _out, err = await asyncio.wait_for(p.communicate(), 60.0)
    assert p.returncode == 2 and b"--role" in err and b"viewer's" in err, err
