"""Bad input through a real process (``python -m hsurf.cli``): the exit code the shell sees is 2,
stderr is one line, no traceback, and nothing was started or written. The in-process cases
and the generated ones are in ``tests/unit/test_bad_input.py``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ENV = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", "")}


@pytest.fixture
def place(tmp_path: Path) -> Path:
    (tmp_path / "file").write_text("x\n")
    (tmp_path / "latin1.toml").write_bytes(b'[node]\nkind = "agent"\nname = "caf\xe9"\n')
    (tmp_path / "s.toml").write_text("scenario = 5\n")
    return tmp_path


@pytest.mark.parametrize(("argv", "words"), [
    (["run", "s.toml"], ["scenario = 5"]),
    (["run", "."], ["SCENARIO", "folder"]),
    (["run", "--out", "file/out", "--duration", "5"], ["--out", "which is a file"]),
    (["sim", "--listen", "garbage"], ["--listen = 'garbage'"]),
    (["agent", "--config", "latin1.toml", "--check"], ["--config", "UTF-8"]),
    (["access", "--out", "file/acc", "--no-tls"], ["--out", "which is a file"]),
    (["floater", "--epoch", "nan", "--check"], ["--epoch", "nan"]),
    (["run", "--duration"], ["--duration", "expected one argument"]),
])
def test_a_real_process_exits_2_with_one_line(place: Path, argv: list[str],
                                              words: list[str]) -> None:
    before = sorted(p.name for p in place.iterdir())
    r = subprocess.run([sys.executable, "-m", "hsurf.cli", *argv], cwd=place, env=ENV,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert all(w in lines[0] for w in words), lines[0]
    assert r.stdout == ""
    assert sorted(p.name for p in place.iterdir()) == before  # nothing made
