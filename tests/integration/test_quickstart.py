"""docs/operators.md's quick start, pasted as one block into bash: the simulation in the
background, the monitor started at once (often before the router or its credentials exist), and the
page goes live in a real Chromium. Only the ports are swapped for free ones."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import aiohttp
import pytest

from hsurf.launcher import free_tcp_port

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]


def quick_start() -> str:
    text = (ROOT / "docs" / "operators.md").read_text()
    section = text[text.index("## Quick start in simulation"):]
    return re.search(r"```sh\n(.*?)```", section, re.S).group(1)  # type: ignore[union-attr]


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium")
async def test_the_quick_start_works_pasted_as_one_block(tmp_path: Path) -> None:
    block = quick_start()
    assert "hsurf sim" in block and "&\n" in block and "hsurf monitor" in block
    router, page = free_tcp_port(), free_tcp_port()
    script = block.replace("7447", str(router)).replace("8080", str(page))
    log = (tmp_path / "terminal.txt").open("w")
    p = subprocess.Popen(["bash", "-c", script], cwd=tmp_path, stdout=log,
                         stderr=subprocess.STDOUT, start_new_session=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    url = f"http://127.0.0.1:{page}/"
    try:
        from playwright.async_api import async_playwright

        # The page comes up once the monitor got its credentials and the router (bounded).
        deadline = time.monotonic() + 90
        async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=5)) as s:
            while True:
                assert p.poll() is None, (tmp_path / "terminal.txt").read_text()
                try:
                    async with s.get(url + "api/state") as r:
                        if r.status == 200:
                            break
                except aiohttp.ClientError:
                    pass
                assert time.monotonic() < deadline, (tmp_path / "terminal.txt").read_text()
                await asyncio.sleep(0.25)  # poll pacing
        async with async_playwright() as pw:
            browser = await pw.chromium.launch_persistent_context(
                tempfile.mkdtemp(prefix="hsurf-chromium-"), executable_path=CHROMIUM,
                headless=True, args=CHROMIUM_FLAGS)
            try:
                tab = await browser.new_page()
                await tab.goto(url, timeout=30_000)
                await tab.wait_for_selector('#conn[data-live="true"]', timeout=30_000)
                await tab.wait_for_selector('#agents tr[data-node="agent1"][data-link="ok"]',
                                            timeout=60_000)
                t1 = float(await tab.inner_text("#time"))
                await tab.wait_for_function(
                    f"Number(document.getElementById('time').textContent) > {t1}",
                    timeout=20_000)  # live, not a still
                assert await tab.is_visible("#command-panel")  # operator.json is an operator's
            finally:
                await browser.close()
        out = (tmp_path / "terminal.txt").read_text()
        # It said where its page is (after what it waited for, if the sim was not up yet: which
        # of the two starts first depends on the machine's load, test_monitor_start.py has the
        # wait itself), and the backgrounded sim kept its progress bar quiet.
        assert "hsurf monitor: dashboard on" in out, out
        if "hsurf monitor: waiting for" in out:
            assert out.index("hsurf monitor: waiting for") < out.index("dashboard on"), out
        assert "sim s/s" not in out and "it/s" not in out, out
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
        log.close()
