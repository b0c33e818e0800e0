"""Debian's Chromium under Playwright for the page tests (no browser download; see .ci/run)."""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = "/usr/bin/chromium"
# Without the background-networking flags Chromium keeps trying hosts this closed network refuses.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]
needs_chromium = pytest.mark.skipif(not Path(CHROMIUM).exists(),
                                    reason="needs Debian's chromium (.ci/run installs it)")


@contextlib.asynccontextmanager
async def chromium_context() -> AsyncIterator[Any]:
    """A Playwright browser context in headless Chromium, its profile in a folder removed after."""
    from playwright.async_api import async_playwright

    with tempfile.TemporaryDirectory(prefix="hsurf-chromium-") as profile:
        async with async_playwright() as pw:
            ctx = await pw.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
                viewport={"width": 1500, "height": 1000})
            try:
                yield ctx
            finally:
                await ctx.close()
