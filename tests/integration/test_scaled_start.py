"""The scaled clock's t = 0 waits for every node: a node slow to start delays the mission's
start instead of failing the launch (it did, "not up by t = 0", on a loaded machine)."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from common.config import ConfigError
from hsurf.nodes import wait_epoch_file

ROOT = Path(__file__).resolve().parents[2]
SLOW_S = 20.0  # longer than the old allowance on an idle machine (6 s + 0.6 s per process)

# Imported by every Python process that has this folder on its path: agent2 starts late.
SITECUSTOMIZE = textwrap.dedent(f"""
    import sys, time
    if "agent" in sys.argv and "--id" in sys.argv and sys.argv[sys.argv.index("--id") + 1] == "2":
        time.sleep({SLOW_S})
""")


def test_a_node_slow_to_start_delays_t0_for_everyone(tmp_path: Path) -> None:
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hook), str(ROOT)])}
    p = subprocess.run([sys.executable, "-m", "hsurf.cli", "sim", "--agents", "2",
                        "--duration", "40", "--time-scale", "10", "-q", "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    dist = json.loads((out / "distributed.json").read_text())
    assert dist["complete"] and set(dist["exit_codes"].values()) == {0}, dist
    assert dist["startup_s"] >= SLOW_S, dist  # the launcher waited for agent2
    epoch = float((out / "epoch").read_text())
    assert epoch == dist["epoch_unix_s"]
    # Every node saw the same t = 0, after agent2 was up: agent2's track starts with the others'.
    rows = [r.split(",") for r in (out / "trajectory.csv").read_text().splitlines()[1:]]
    t0 = rows[0][0]
    assert {r[1] for r in rows if r[0] == t0} == {"floater", "agent1", "agent2"}, rows[:4]
    assert "error" not in (out / "logs" / "agent2.log").read_text().lower()


async def test_a_bad_epoch_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "epoch"
    bad.write_text("soon\n")
    with pytest.raises(ConfigError, match=r"--epoch-file.*holds 'soon.*not a Unix time"):
        await wait_epoch_file(bad, asyncio.Event())
    bad.write_text("nan")
    with pytest.raises(ConfigError, match="--epoch-file"):
        await wait_epoch_file(bad, asyncio.Event())
    stopped = asyncio.Event()
    stopped.set()
    assert await wait_epoch_file(tmp_path / "never", stopped) is None  # a stop ends the wait
    p = subprocess.run([sys.executable, "-m", "hsurf.cli", "agent", "--agents", "1", "--id", "1",
                        "--epoch", "5", "--epoch-file", str(bad), "--check"],
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and "--epoch-file" in p.stderr and "not both" in p.stderr, p.stderr
