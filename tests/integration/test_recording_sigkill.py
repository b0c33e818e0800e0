"""An MCAP recording killed with SIGKILL reads back up to its last complete chunk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from hsurf.recording import read_mcap

CHILD = """
import sys, time
from common import messages as m
from common.bus import InProcessBus
from common.keys import Keys
from hsurf.recording import McapRecorder
path, n = sys.argv[1], int(sys.argv[2])
rec = McapRecorder(InProcessBus(), Keys("sim"), path, chunk_bytes=4096)
for i in range(n):
    rec.record("hsurf/sim/sim/truth/agent1",
               m.Truth(t=float(i), x=1.0, y=2.0, psi=0.0, u=0.0, v=0.0).encode(),
               log_time_ns=i + 1)
print("written", flush=True)
time.sleep(120)
"""

ROOT = Path(__file__).resolve().parents[2]


def test_sigkilled_recorder_keeps_everything_but_its_open_chunk(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    n = 3000
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(n)],
                         stdout=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert p.stdout is not None
        assert p.stdout.readline().strip() == "written"
        p.send_signal(signal.SIGKILL)
        assert p.wait(timeout=20) == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=20)
    ts = [r.data["t"] for r in read_mcap(path, lambda t: t.endswith("/sim/truth/agent1"))]
    # In order, no gap, and only the open chunk (4 KiB here, ~100 samples at most) is lost.
    assert ts == [float(i) for i in range(len(ts))]
    assert n - 100 <= len(ts) < n
