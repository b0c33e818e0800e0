"""A node process imports only what it runs: no plotting, web server, Foxglove or progress bar.

Start-up is paid by every one of N + 3 processes of ``hsurf sim`` (issue: 10 agents up in 5 s
on two cores), so what ``hsurf emulator|floater|agent`` import is checked in a fresh
interpreter, the way such a process starts.
"""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("matplotlib", "aiohttp", "foxglove", "mcap", "tqdm", "playwright", "dask", "scipy",
             "pandas", "hsurf.monitor", "hsurf.recording", "hsurf.figures")

# What hsurf.cli's node command and hsurf.nodes' lockstep serve import, services included.
PROBE = """
import json, sys
import hsurf.cli
import hsurf.nodes
from hsurf.simulation import agent_service, build_world, emulator_services, floater_service
import common.lockstep, common.zenoh_bus, common.drivers.gps
print(json.dumps(sorted(sys.modules)))
"""


def test_a_node_imports_no_plotting_web_or_recording_library() -> None:
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                       timeout=120, check=True)
    mods = json.loads(p.stdout)
    assert "zenoh" in mods and "numpy" in mods  # the probe did import a node's stack
    bad = sorted(m for m in mods if any(m == f or m.startswith(f + ".") for f in FORBIDDEN))
    assert bad == [], bad


ROUTER_PROBE = """
import json, sys
import hsurf.cli
code = hsurf.cli.main(["router", "--listen", "tcp/127.0.0.1:7447", "--check"])
print(json.dumps([code, sorted(sys.modules)]))
"""


def test_a_router_imports_no_scenario_stack() -> None:
    # It runs no scenario: no numpy, no channel profiles, shapes or services (each costs the
    # CPU that the nodes starting beside it need).
    p = subprocess.run([sys.executable, "-c", ROUTER_PROBE], capture_output=True, text=True,
                       timeout=120, check=True)
    code, mods = json.loads(p.stdout.strip().splitlines()[-1])
    assert code == 0
    heavy = ("numpy", "acoustic_channel_emulator", "agent", "floater", "hsurf.simulation",
             "common.shapes", *FORBIDDEN)
    bad = sorted(m for m in mods if any(m == f or m.startswith(f + ".") for f in heavy))
    assert bad == [], bad
