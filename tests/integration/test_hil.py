"""``hsurf sim --hil``: real processes, real serial drivers, emulated devices on ptys."""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import pytest

from common.config import load
from hsurf.launcher import run_distributed


@pytest.mark.parametrize(("modem", "agents", "duration"), [("s2c", 2, 40), ("micromodem", 1, 30)])
def test_hil_swarm_runs_on_the_serial_drivers(tmp_path: Path, modem: str, agents: int,
                                              duration: float) -> None:
    cfg = load(None, {"agents": agents, "duration_s": duration, "fleet": "h",
                      "output.figure": False})
    # Scale 2: pty and process wake-up latency count in simulated time, and CI's two cores also
    # run the rest of the suite's processes; at 5 a loaded machine lost most pings.
    # The scaled clock needs every process up by t = 0: 20 s of allowance, because on a loaded
    # machine the processes and their ptys came up later than a fixed 5 s ("not alive by the
    # epoch").
    met = run_distributed(cfg, tmp_path, time_scale=2.0, start_delay_s=20.0, hil=modem)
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
    # Path length, not net displacement: random in-boundary turns can bring it back near its start.
    xy = [(float(r[2]), float(r[3])) for r in a]
    path = sum(((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5
               for (x0, y0), (x1, y1) in itertools.pairwise(xy))
    assert path > 5.0  # thrust on through the ESP32 link: ~0.34 m/s once up to speed
