"""The code stays ruff- and mypy-clean (the project's rules in pyproject.toml): a lint or type
error fails the suite with the checker's own report, instead of piling up between sessions
(mypy had 23 errors when this test was added). Both checkers are pinned in the test extras, so
a new release cannot change the verdict under us."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ["common", "agent", "floater", "acoustic_channel_emulator", "hsurf"]


def _run(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_ruff_clean() -> None:
    if shutil.which("ruff") is None:
        pytest.skip("ruff not installed (pip install -e '.[test]')")
    r = _run(["ruff", "check", "."])
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_clean() -> None:
    pytest.importorskip("mypy")
    # No cache: a clean verdict every time, nothing written into the tree.
    r = _run([sys.executable, "-m", "mypy", "--cache-dir", "/dev/null", *PACKAGES])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Success" in r.stdout
