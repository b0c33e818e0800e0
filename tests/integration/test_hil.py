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
    # run the rest of the suite's processes; at 5 a loaded machine lost most pings. (t = 0
    # waits for every process to be up: no start allowance to guess.)
    met = run_distributed(cfg, tmp_path, time_scale=2.0, hil=modem)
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
    # Every agent was ranged, again and again, and its controller drove it through the ESP32.
    # Not "nearly every time": on the scaled clock a loaded machine's late serial replies miss
    # their windows (25-54 % answered with both cores busy, against > 80 % idle); what pings
    # cost in lost windows is benchmarks' business, not this test's.
    for aid, slot in d["schedule"].items():
        assert slot["successes"] >= 4, (aid, slot)
    rows = (tmp_path / "trajectory.csv").read_text().splitlines()
    a = [r.split(",") for r in rows[1:] if ",agent1," in r]
    # Path length, not net displacement: random in-boundary turns can bring it back near its start.
    xy = [(float(r[2]), float(r[3])) for r in a]
    path = sum(((x1 - x0) ** 2 + (y1 - y0) ** 2) ** 0.5
               for (x0, y0), (x1, y1) in itertools.pairwise(xy))
    assert path > 5.0  # thrust on through the ESP32 link: ~0.34 m/s once up to speed
