"""The long fuzzing run: the hypothesis tests of tests/unit/test_fuzz.py with many examples.

    python benchmarks/fuzz.py --examples 20000

Runs pytest on ``tests/unit/test_fuzz.py`` with ``HSURF_FUZZ_EXAMPLES`` set (the swarm test
runs a thirtieth of it, each example a whole 60 s swarm under virtual time), and prints
hypothesis's statistics: examples tried per test, and the outcome. Any exception that escapes a
decoder's documented error, or any service, fails the run and is shrunk to a minimal example.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=20000)
    a = ap.parse_args()
    env = {**os.environ, "HSURF_FUZZ_EXAMPLES": str(a.examples), "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "--hypothesis-show-statistics", str(ROOT / "tests/unit/test_fuzz.py")],
                         cwd=ROOT, env=env)
    print(f"{a.examples} examples per decoder: exit {rc} in {time.perf_counter() - t0:.0f} s")
    return rc


if __name__ == "__main__":
    sys.exit(main())
