"""docs/figures/dashboard.png: the dashboard during a 3-agent ``hsurf sim``, HEB Fencing switched
to HEB Milling by an operator's command, photographed in Chromium.

    PYTHONPATH=. python3 benchmarks/dashboard_figure.py [--out docs/figures/dashboard.png]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import aiohttp

from hsurf.launcher import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]


async def state(url: str) -> dict[str, Any]:
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=5)) as s, \
            s.get(url + "api/state") as r:
        return dict(await r.json())


async def until(url: str, pred: Any, timeout: float) -> dict[str, Any]:
    end = time.monotonic() + timeout
    while True:
        try:
            st = await state(url)
            if pred(st):
                return st
        except (aiohttp.ClientError, TimeoutError):
            pass
        if time.monotonic() > end:
            raise TimeoutError("the dashboard did not get there")
        await asyncio.sleep(0.5)


async def main(out: Path) -> None:
    from playwright.async_api import async_playwright

    tmp = Path(tempfile.mkdtemp(prefix="hsurf-figure-"))
    router, page_port = free_tcp_port(), free_tcp_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    sim = subprocess.Popen([sys.executable, "-m", "hsurf.cli", "sim", "--agents", "3",
                            "--listen", f"tcp/127.0.0.1:{router}", "--time-scale", "5",
                            "--duration", "3000", "--out", str(tmp / "sim"), "-q"],
                           cwd=tmp, env=env, stdout=subprocess.DEVNULL, start_new_session=True)
    mon = subprocess.Popen([sys.executable, "-m", "hsurf.cli", "monitor", "--connect",
                            f"tcp/127.0.0.1:{router}", "--zenoh-config",
                            str(tmp / "sim" / "zenoh" / "operator.json"), "--listen",
                            f"127.0.0.1:{page_port}"], cwd=tmp, env=env,
                           stdout=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{page_port}/"
    try:
        await until(url, lambda s: len(s["agents"]) == 3 and s["t"] and s["t"] > 60, 180)
        async with aiohttp.ClientSession() as s, s.post(url + "api/command", json={
                "op": "set_behaviour", "target": 0,
                "args": {"behaviour": "heb-milling", "direction": 1, "k_deg_per_m": 20}}) as r:
            rid = (await r.json())["request_id"]
        await until(url, lambda s: any(c["request_id"] == rid and c["all"] == "applied"
                                       for c in s["commands"]), 120)
        t0 = (await state(url))["t"]
        await until(url, lambda s: s["t"] > t0 + 120, 120)
        async with async_playwright() as pw:
            ctx = await pw.chromium.launch_persistent_context(
                tempfile.mkdtemp(prefix="hsurf-chromium-"), executable_path="/usr/bin/chromium",
                headless=True, args=CHROMIUM_FLAGS, viewport={"width": 1500, "height": 1000})
            page = await ctx.new_page()
            await page.goto(url)
            await page.wait_for_selector('#conn[data-live="true"]')
            await page.wait_for_function("window.hsurfMap && window.hsurfMap.ticks.length > 0")
            await page.wait_for_timeout(1500)  # let a few pushes fill the plots
            out.parent.mkdir(parents=True, exist_ok=True)
            await page.screenshot(path=str(out), full_page=True)
            await ctx.close()
        print(json.dumps({"figure": str(out), "t": (await state(url))["t"]}))
    finally:
        for p in (mon, sim):
            os.killpg(p.pid, signal.SIGTERM)
        for p in (mon, sim):
            p.wait(timeout=30)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "dashboard.png")
    asyncio.run(main(ap.parse_args().out))
