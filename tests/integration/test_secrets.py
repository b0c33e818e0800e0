"""No key or password in a file others can read, after real runs with authentication on.

``hsurf sim`` (every process for real, Zenoh user/password, authenticated broadcasts, a
recording), ``hsurf run``, ``hsurf sweep`` and ``hsurf access`` are run with a fleet key; then
every file they produced is scanned, as another user on the machine would: any file whose mode
and folders let others read it must hold neither the fleet key nor any password. The files
that do hold one are 0600 in a 0700 folder. The command lines of the running processes (which
``ps`` shows everyone) are checked too.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

from common.config import load
from hsurf.launcher import Launcher, run_distributed

KEY = "c0ffee00c0ffee00c0ffee00c0ffee00"


def others_can_read(path: Path, root: Path) -> bool:
    """``path`` is readable by others and every folder below ``root`` lets them in (``root``
    itself is the test's temporary folder, private by pytest's choice, not the program's)."""
    if not stat.S_IMODE(path.stat().st_mode) & 0o004:
        return False
    d = path.parent
    while d != root:
        if not stat.S_IMODE(d.stat().st_mode) & 0o001:
            return False
        d = d.parent
    return True


def scan(root: Path, secrets: list[str]) -> tuple[list[str], list[Path]]:
    """(world-readable files that hold a secret, files that hold a secret)."""
    leaks, holders = [], []
    for dirpath, _dirs, names in os.walk(root):
        for n in names:
            p = Path(dirpath) / n
            data = p.read_bytes()
            hits = [s for s in secrets if s.encode() in data]
            if hits:
                holders.append(p)
                if others_can_read(p, root):
                    leaks.append(f"{p.relative_to(root)} holds {hits[0][:6]}...")
    return leaks, holders


def assert_private(holders: list[Path], root: Path) -> None:
    for p in holders:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        assert stat.S_IMODE(p.parent.stat().st_mode) & 0o077 == 0 or p.parent == root, p.parent


def test_hsurf_sim_with_auth_leaves_no_secret_readable_by_others(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    cfg = load(None, {"agents": 1, "duration_s": 20, "fleet": "sec", "security.auth": "all",
                      "security.key_hex": KEY, "output.figure": False})
    cmdlines: list[bytes] = []

    def ready(la: Launcher) -> None:  # what `ps` shows every user, while the swarm runs
        for p in la.procs:
            cmdlines.append(Path(f"/proc/{p.popen.pid}/cmdline").read_bytes())

    # Lockstep (the default): virtual time, the same run on an idle or a loaded machine.
    met = run_distributed(cfg, out, ready=ready, record=out / "run.mcap")
    assert met["distributed"]["nodes"] == ["agent1", "emulator", "floater"]
    assert (out / "run.mcap").stat().st_size > 0
    passwords = [ln.split(":", 1)[1] for ln in
                 (out / "zenoh" / "credentials.txt").read_text().splitlines()]
    assert len(passwords) >= 5 and all(len(pw) >= 12 for pw in passwords)
    secrets = [KEY, *passwords]
    leaks, holders = scan(out, secrets)
    assert leaks == [], leaks
    assert_private(holders, out)
    assert out / "zenoh" / "scenario.json" in holders  # the processes' full scenario
    assert stat.S_IMODE((out / "zenoh").stat().st_mode) == 0o700
    scen = json.loads((out / "scenario.json").read_text())
    assert scen["security"] == {"auth": "all", "key_hex": "<redacted>", "key_file": ""}
    assert len(cmdlines) == 4  # router, emulator, floater, agent1
    for c in cmdlines:
        assert not any(s.encode() in c for s in secrets), c


def test_hsurf_run_and_sweep_with_a_key_write_it_nowhere(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", "")}
    key = ["--set", "security.auth=commands", "--set", f"security.key_hex={KEY}"]
    for argv in (["run", "--duration", "10", "--agents", "1", *key, "--out",
                  str(tmp_path / "run")],
                 ["sweep", "--duration", "10", "--agents", "1", *key, "--vary",
                  "controller.surge_n=0.4,0.5", "--jobs", "1", "-q", "--out",
                  str(tmp_path / "sweep")]):
        r = subprocess.run([sys.executable, "-m", "hsurf.cli", *argv], env=env,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert KEY not in r.stdout + r.stderr
    leaks, holders = scan(tmp_path, [KEY])
    assert leaks == [] and holders == [], (leaks, holders)  # not even private copies
    assert json.loads((tmp_path / "run" / "scenario.json").read_text())["security"][
        "key_hex"] == "<redacted>"


def test_hsurf_access_files_are_private(tmp_path: Path) -> None:
    out = tmp_path / "access"
    r = subprocess.run([sys.executable, "-m", "hsurf.cli", "access", "--out", str(out),
                        "--host", "192.168.4.1", "--operator", "op", "--viewer", "v"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    passwords = [ln.split(":", 1)[1] for ln in (out / "credentials.txt").read_text().splitlines()]
    keys = [p.read_text() for p in out.rglob("*.key")]
    assert len(passwords) == 6 and len(keys) == 2  # floater, agent1..3, op, v; CA and router
    leaks, holders = scan(tmp_path, passwords + keys)
    assert leaks == [], leaks
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for p in holders:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p


def test_hsurf_access_for_docker_compose_is_private(tmp_path: Path) -> None:
    """``hsurf access --sim`` (the compose file's one-shot access service)."""
    out = tmp_path / "access"
    r = subprocess.run([sys.executable, "-m", "hsurf.cli", "access", "--sim", "--out", str(out),
                        "--agents", "2"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    passwords = [ln.split(":", 1)[1] for ln in (out / "credentials.txt").read_text().splitlines()]
    assert len(passwords) == 4  # floater, agent1, agent2, emulator
    leaks, holders = scan(tmp_path, passwords)
    assert leaks == [] and len(holders) >= 5, (leaks, holders)  # dictionary + 4 user files
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for p in holders:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
