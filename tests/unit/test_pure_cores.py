"""The pure cores do no I/O: no asyncio, Zenoh, serial or socket import anywhere in them."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CORES = [
    "agent/plant.py", "agent/estimator.py", "agent/controllers.py", "agent/heading_history.py",
    "agent/failsafe.py", "agent/range_rate.py",
    "common/shapes.py", "common/metrics.py", "common/acoustic.py", "common/angles.py",
    "floater/scheduler.py", "acoustic_channel_emulator/channel.py",
    "acoustic_channel_emulator/world.py",
    "common/protocols/s2c.py", "common/protocols/micromodem.py", "common/protocols/nmea.py",
    "common/protocols/nmea_gps.py", "common/protocols/esp32.py",
]
FORBIDDEN = {"asyncio", "zenoh", "serial", "serial_asyncio", "socket", "selectors", "threading",
             "subprocess"}


@pytest.mark.parametrize("path", CORES)
def test_core_imports_no_io(path: str) -> None:
    tree = ast.parse((ROOT / path).read_text())
    imported: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            imported.add(node.module.split(".")[0])
    assert not imported & FORBIDDEN, f"{path} imports {sorted(imported & FORBIDDEN)}"
