"""The code stays ruff- and mypy-clean (the project's rules in pyproject.toml): a lint or type
error fails the suite with the checker's own report, instead of piling up between sessions
(mypy had 23 errors when this test was added). Both checkers are pinned in the test extras, so
a new release cannot change the verdict under us. Both are test dependencies: missing, they
fail here (pip install -e '.[test]'), they are not skipped."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ["common", "agent", "floater", "acoustic_channel_emulator", "hsurf"]


def _run(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_ruff_clean() -> None:
    r = _run([sys.executable, "-m", "ruff", "check", "."])
    assert r.returncode == 0, r.stdout + r.stderr


def test_mypy_clean() -> None:
    # No cache: a clean verdict every time, nothing written into the tree.
    r = _run([sys.executable, "-m", "mypy", "--cache-dir", "/dev/null", *PACKAGES])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Success" in r.stdout
