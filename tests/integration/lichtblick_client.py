"""The Lichtblick-protocol client of the tests: ``lichtblick/client.js`` on Foxglove's own
``@foxglove/ws-protocol``, unpacked from the vendored npm tarballs (no network)."""

from __future__ import annotations

import asyncio
import json
import shutil
import tarfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent / "lichtblick"
PACKAGES = {"@foxglove/ws-protocol": "foxglove-ws-protocol-0.8.0", "debug": "debug-4.4.3",
            "ms": "ms-2.1.3", "eventemitter3": "eventemitter3-5.0.4", "tslib": "tslib-2.9.1",
            "ws": "ws-8.23.2"}


def install(root: Path) -> Path:
    """client.js beside a node_modules unpacked from ``lichtblick/vendor``; its path."""
    for name, tgz in PACKAGES.items():
        dst = root / "node_modules" / name
        dst.mkdir(parents=True)
        with tarfile.open(HERE / "vendor" / f"{tgz}.tgz") as tf:
            for member in tf.getmembers():
                if "/" not in member.name:
                    continue
                member.name = member.name.split("/", 1)[1]  # strip "package/"
                tf.extract(member, dst, filter="data")
    shutil.copy(HERE / "client.js", root / "client.js")
    return root / "client.js"


async def receive(client_js: Path, url: str, topics: list[str], n: int = 3,
                  timeout: float = 90.0) -> dict[str, Any]:
    """Connect, list the channels, subscribe to ``topics``, ``n`` messages of each."""
    p = await asyncio.create_subprocess_exec(
        "node", str(client_js), url, ",".join(topics), str(n), cwd=client_js.parent,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        out, err = await asyncio.wait_for(p.communicate(), timeout)
    finally:
        if p.returncode is None:
            p.kill()
            await p.wait()
    assert p.returncode == 0, err.decode()
    return dict(json.loads(out))
