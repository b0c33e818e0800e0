"""Plain ``hsurf run`` and plain ``hsurf sim``, both as a user types them, write the same files.

``hsurf run``'s default order is lockstep's (docs/distributed.md), so one process and seven
(router, emulator, Floater, four agents; real Zenoh sessions) give byte-identical
``trajectory.csv`` and ``metrics.json``, on a scenario no other test uses for this: a square
fence, four agents, Doppler range rates, the pool profile with 15 % random loss. ``hsurf run``
adds only its ``counters``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--behaviour", "heb-fencing", "--shape", "square:50", "--agents", "4",
        "--range-rate", "doppler", "--profile", "pool", "--duration", "40", "--seed", "5",
        "--set", "channel.loss_base=0.15", "--set", "output.figure=false"]


def _hsurf(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HSURF_CLOCK", None)  # plain: the default clock of hsurf sim (lockstep)
    return subprocess.run([sys.executable, "-m", "hsurf.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_plain_hsurf_run_and_hsurf_sim_write_the_same_files(tmp_path: Path) -> None:
    run = _hsurf("run", *ARGS, "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    sim = _hsurf("sim", *ARGS, "--out", str(tmp_path / "sim"), cwd=tmp_path)
    assert sim.returncode == 0, sim.stderr + sim.stdout
    r, s = tmp_path / "run", tmp_path / "sim"
    assert json.loads((s / "distributed.json").read_text())["clock"] == "lockstep"
    assert (r / "trajectory.csv").read_bytes() == (s / "trajectory.csv").read_bytes()
    rows = (r / "trajectory.csv").read_text().splitlines()[1:]
    assert len(rows) == 5 * (40 * 2 + 1)  # Floater + 4 agents, every 0.5 s from 0 to 40 s
    run_m = json.loads((r / "metrics.json").read_text())
    counters = run_m.pop("counters")
    assert counters["channel"]["lost_random"] > 0  # the loss draws were exercised
    assert sum(counters["doppler_updates_per_agent"].values()) > 0  # and the Doppler rates
    # What hsurf sim computes is what hsurf run computes, to the byte (sorted keys, indent 2).
    assert (json.dumps(run_m, indent=2, sort_keys=True) + "\n").encode() == \
        (s / "metrics.json").read_bytes()
