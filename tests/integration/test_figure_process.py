"""hsurf run's figure drawn by a forked process (hsurf/figure_process.py): the PNG of the
in-process drawing, byte for byte; a child that fails or dies leaves the figure to the parent;
a child never given a figure is reaped. In a fresh interpreter each, as ``hsurf run`` forks it
(not the test runner with its threads)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork: Linux only")

SETUP = """
import os, signal, sys
from pathlib import Path
from common.config import load
from hsurf.figure_process import FigureProcess, tracks_of
from hsurf.simulation import run_scenario
out = Path(sys.argv[1])
cfg = load(None, {"agents": 2, "duration_s": 60.0, "shape": "star:30,10"})
fp = FigureProcess.start(cfg)
assert fp is not None
res = run_scenario(cfg, None, figure=False)
rec, run = res.swarm.recorder, res.metrics["run"]
"""


def _script(tmp_path: Path, body: str) -> None:
    code = textwrap.dedent(SETUP) + textwrap.dedent(body)
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "figure process failed" not in p.stderr or "FALLBACK" in body, p.stderr


def test_the_figure_process_draws_the_png_of_the_in_process_figure(tmp_path: Path) -> None:
    _script(tmp_path, """
        import hsurf.figures as F
        real = F.draw_figure
        def refuse(*a, **k):  # the parent must not draw: the child does
            raise AssertionError("drawn in the parent")
        F.draw_figure = refuse
        fp.draw(tracks_of(rec), run, out / "child.png")
        fp.wait()
        F.draw_figure = real
        F.run_figure(cfg, rec, res.metrics, out / "parent.png")
    """)
    child = (tmp_path / "child.png").read_bytes()
    assert child.startswith(b"\x89PNG\r\n\x1a\n")
    assert child == (tmp_path / "parent.png").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["child.png", "parent.png"]


def test_a_dead_figure_process_leaves_the_figure_to_the_parent(tmp_path: Path) -> None:
    _script(tmp_path, """
        # FALLBACK
        os.kill(fp.pid, signal.SIGKILL)
        fp.draw(tracks_of(rec), run, out / "child.png")
        fp.wait()
        from hsurf.figures import run_figure
        run_figure(cfg, rec, res.metrics, out / "parent.png")
    """)
    assert (tmp_path / "child.png").read_bytes() == (tmp_path / "parent.png").read_bytes()


def test_a_figure_process_never_given_a_figure_is_reaped(tmp_path: Path) -> None:
    _script(tmp_path, """
        pid = fp.pid
        fp.close()
        try:
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            pass
        else:
            raise AssertionError("the child was not reaped")
        fp.close()  # twice is harmless
    """)
    assert list(tmp_path.iterdir()) == []
