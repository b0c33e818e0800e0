"""``hsurf sim --hil``: real processes, real serial drivers, emulated devices on ptys."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from common.config import load
from hsurf.launcher import run_distributed


@pytest.mark.parametrize(("modem", "agents", "duration"), [("s2c", 2, 60), ("micromodem", 1, 40)])
def test_hil_swarm_runs_on_the_serial_drivers(tmp_path: Path, modem: str, agents: int,
                                              duration: float) -> None:
    cfg = load(None, {"agents": agents, "duration_s": duration, "fleet": "h",
                      "output.figure": False})
    met = run_distributed(cfg, tmp_path, time_scale=5.0, start_delay_s=5.0, hil=modem)
    d = met["distributed"]
    assert d["hil"] == modem
    assert set(d["exit_codes"].values()) == {0}, d["exit_codes"]
    # The drivers really ran on the ptys, from real node configurations.
    conf = tomllib.loads((tmp_path / "hil" / "agent1.toml").read_text())
    assert conf["modem"]["driver"] == modem and conf["vehicle"]["driver"] == "serial"
    logs = {p.stem: p.read_text() for p in (tmp_path / "logs").glob("*.log")}
    assert f"{modem} modem floater: connected to {tmp_path}/dev/floater-modem" in \
        logs["floater"]
    assert "gps: connected" in logs["floater"]
    assert "vehicle link agent1: connected" in logs["agent1"]
    # Every agent was ranged, nearly every time, and its controller drove it through the ESP32.
    for aid, slot in d["schedule"].items():
        assert slot["attempts"] >= 8 / agents and slot["success_rate"] > 0.8, (aid, slot)
    rows = (tmp_path / "trajectory.csv").read_text().splitlines()
    a = [r.split(",") for r in rows[1:] if ",agent1," in r]
    moved = ((float(a[-1][2]) - float(a[0][2])) ** 2
             + (float(a[-1][3]) - float(a[0][3])) ** 2) ** 0.5
    assert moved > 2.0
