"""The real Floater's set-up on loopback: TLS, users and passwords, roles (``hsurf access``)."""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common import messages as m
from common.keys import Keys
from common.zenoh_bus import ZenohBus
from hsurf.access import make_certificates, write_access
from hsurf.launcher import free_tcp_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
K = Keys("f1")


def conf(files: dict[str, Path], user: str) -> dict[str, object]:
    return json.loads(files[user].read_text())


async def test_tls_users_and_roles_on_loopback(tmp_path: Path) -> None:
    tls = make_certificates(tmp_path / "tls", ["localhost", "127.0.0.1"])
    port = free_tcp_port()
    files = write_access(tmp_path / "access", "f1",
                         {"floater": "floater", "agent1": "agent", "alice": "operator",
                          "deck": "viewer"}, listen=[f"tls/127.0.0.1:{port}"], tls=tls)
    router = await ZenohBus.open(mode="router", config_json=conf(files, "router"))
    ep = [f"tls/localhost:{port}"]
    buses: list[ZenohBus] = []
    try:
        floater = await ZenohBus.open(mode="client", connect=ep, config_json=conf(files, "floater"))
        alice = await ZenohBus.open(mode="client", connect=ep, config_json=conf(files, "alice"))
        deck = await ZenohBus.open(mode="client", connect=ep, config_json=conf(files, "deck"))
        buses += [floater, alice, deck]
        cmds = floater.subscribe(K.operator_command())
        tel = deck.subscribe(K.floater_schedule())  # a viewer watches...

        async def arrives(pub: ZenohBus, key: str, sub: object, payload: bytes) -> None:
            while True:
                pub.put(key, payload)
                s = await sub.get_timeout(0.2)  # type: ignore[attr-defined]
                if s is not None and s.payload == payload:
                    return

        sched = m.ScheduleTelemetry(t=1.0, cycle_s=3.0).encode()
        await asyncio.wait_for(arrives(floater, K.floater_schedule(), tel, sched), 10.0)
        # ... but cannot command, while the operator can.
        deck.put(K.operator_command(), m.OperatorCommand(t=1.0, op="abort",
                                                          request_id="deck").encode())
        ok = m.OperatorCommand(t=1.0, op="stop", request_id="alice").encode()
        await asyncio.wait_for(arrives(alice, K.operator_command(), cmds, ok), 10.0)
        # Nor may the operator forge the Floater's answers.
        acks = deck.subscribe(K.operator_ack())
        forged = m.OperatorAck(t=1.0, request_id="x", accepted=True).encode()
        real = m.OperatorAck(t=1.0, request_id="y", accepted=True).encode()
        alice.put(K.operator_ack(), forged)
        await asyncio.wait_for(arrives(floater, K.operator_ack(), acks, real), 10.0)
        got = set()
        while (s := cmds.get_nowait()) is not None:
            got.add(m.decode(m.OperatorCommand, s.payload).request_id)
        assert "deck" not in got
        while (s := acks.get_nowait()) is not None:
            assert s.payload != forged
        # Without the CA, without credentials, over plain TCP, or with a wrong password: no.
        no_ca = {k: v for k, v in conf(files, "alice").items() if "tls" not in k}
        for bad, where in ((no_ca, ep), ({"transport/link/tls/root_ca_certificate":
                                          str(tls.ca_cert)}, ep),
                           (conf(files, "alice"), [f"tcp/127.0.0.1:{port}"]),
                           ({**conf(files, "alice"), "transport/auth/usrpwd/password": "x"}, ep)):
            with pytest.raises(Exception, match="connect"):
                buses.append(await ZenohBus.open(mode="client", connect=where, config_json=bad))
    finally:
        for b in buses:
            await b.close()
        await router.close()


def test_hsurf_access_writes_the_floater_set_up(tmp_path: Path) -> None:
    out = tmp_path / "fa"
    p = subprocess.run([sys.executable, "-m", "hsurf.cli", "access", "--out", str(out),
                        "--fleet", "f1", "--host", "192.168.4.1", "--agents", "2",
                        "--operator", "alice", "--viewer", "deck"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    router = json.loads((out / "router.json").read_text())
    assert router["listen/endpoints"] == ["tls/0.0.0.0:7447"]
    acl = router["access_control"]
    assert acl["default_permission"] == "deny"
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects == {u: [u] for u in ("floater", "agent1", "agent2", "alice", "deck")}
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].endswith("/put")}
    assert puts["alice/put"] == ["hsurf/f1/operator/command"] and "deck/put" not in puts
    # The real vehicles run their own drivers: agent1 publishes its own modem and vehicle state.
    assert "hsurf/f1/vehicle/agent1/state" in puts["agent1/put"]
    users = (out / "credentials.txt").read_text().split()
    assert [u.split(":")[0] for u in users] == ["floater", "agent1", "agent2", "alice", "deck"]
    alice = json.loads((out / "alice.json").read_text())
    assert Path(alice["transport/link/tls/root_ca_certificate"]).name == "ca.crt"
    assert alice["hsurf/role"] == "operator"  # what hsurf monitor's page offers
    assert (out / "alice.json").stat().st_mode & 0o077 == 0
    san = subprocess.run(["openssl", "x509", "-in", str(out / "tls" / "router.crt"), "-noout",
                          "-ext", "subjectAltName"], capture_output=True, text=True, timeout=30)
    assert "IP Address:192.168.4.1" in san.stdout
    bad = subprocess.run([sys.executable, "-m", "hsurf.cli", "access", "--out", str(out / "x"),
                          "--operator", "a"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--host" in bad.stderr
