"""The dashboard page in a real Chromium, fed a fleet we control on an in-process bus: the legend,
compass labels (never negative), a scale bar clear of every label, time marks along the tracks,
the re-fit on a new boundary and the view lock, the viewer's page without command controls, and
the operator's refused value highlighted and not resent. The test plays the Floater."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import pytest
import pytest_asyncio

from common import messages as m
from common.bus import InProcessBus
from common.keys import Keys
from hsurf.monitor.server import Monitor
from tests.browser import chromium_context, needs_chromium

K = Keys("pg")

pytestmark = [
    pytest.mark.asyncio(loop_scope="module"),
    needs_chromium,
]


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def browser() -> AsyncIterator[Any]:
    async with chromium_context() as ctx:
        yield ctx


def mission(t: float, shape: str) -> bytes:
    return m.Mission(t=t, behaviour="heb-fencing", shape=shape).encode()


def fleet_on(bus: InProcessBus, t0: float = 0.0) -> None:
    """Two agents south-west and south-east of the Floater for 300 s, on a 30 m circle."""
    for i in range(301):
        t = t0 + i
        bus.put(K.sim_truth("floater"), m.Truth(t=t, x=0.0, y=0.0, psi=0.0).encode())
        bus.put(K.sim_truth("agent1"), m.Truth(t=t, x=-20.0 + 0.02 * i, y=-22.0, psi=1.0).encode())
        bus.put(K.sim_truth("agent2"), m.Truth(t=t, x=-25.0, y=18.0 - 0.02 * i, psi=4.0).encode())
        if i % 4 == 0:
            bus.put(K.floater_schedule(), m.ScheduleTelemetry(t=t, cycle_s=4.0, agents={
                str(a): {"active": True, "range_m": 30.0, "range_rate_mps": 0.0, "age_s": 0.5,
                         "success_rate": 1.0, "attempts": i + 1, "successes": i + 1,
                         "misses": 0} for a in (1, 2)}).encode())
    bus.put(K.floater_mission(), mission(t0 + 300.0, "circle:30"))


@pytest_asyncio.fixture(loop_scope="module")
async def dashboard(request: pytest.FixtureRequest) -> AsyncIterator[tuple[Monitor, InProcessBus]]:
    role, t0 = getattr(request, "param", ("operator", 0.0))
    bus = InProcessBus()
    mon = Monitor(bus, K, role=role, port=0, push_hz=8.0)
    await mon.start()
    fleet_on(bus, t0)
    try:
        yield mon, bus
    finally:
        await mon.stop()


async def live(browser: Any, url: str) -> Any:
    page = await browser.new_page()
    page.js_errors = []
    page.on("pageerror", lambda e: page.js_errors.append(str(e)))
    await page.goto(url, timeout=30_000)
    await page.wait_for_selector('#conn[data-live="true"]', timeout=30_000)
    await page.wait_for_function("window.hsurfMap && window.hsurfMap.ticks.length > 0",
                                 timeout=30_000)
    return page


async def test_legend_compass_labels_scale_bar_and_time_marks(
        dashboard: tuple[Monitor, InProcessBus], browser: Any) -> None:
    mon, _ = dashboard
    page = await live(browser, mon.url)
    try:
        legend = await page.inner_text("#legend")
        for item in ("boundary", "range ring", "true track", "Floater", "agent1", "agent2"):
            assert item in legend, legend
        layout = await page.evaluate("window.hsurfMap")
        texts = [lb["text"] for lb in layout["labels"]]
        # The fleet is south of the Floater, west and east: "20 S", "20 W", never "-20 N".
        assert any(t.endswith(" S") for t in texts) and any(t.endswith(" W") for t in texts)
        assert any(t.endswith(" E") for t in texts), texts
        assert not [t for t in texts if "-" in t], texts
        bar = layout["scaleBar"]
        for lb in layout["labels"]:
            clear = (lb["x"] + lb["w"] <= bar["x"] or bar["x"] + bar["w"] <= lb["x"]
                     or lb["y"] + lb["h"] <= bar["y"] or bar["y"] + bar["h"] <= lb["y"])
            assert clear, (lb, bar)
        # Time marks along each track, at round times, in order.
        for node in ("agent1", "agent2"):
            ts = [tk["t"] for tk in layout["ticks"] if tk["node"] == node]
            assert len(ts) >= 3 and ts == sorted(ts), layout["ticks"]
        # Compass angles read 0..359: a heading of 359.6 degrees is "0", never "360" (the
        # operator's table showed 360 for an agent heading just west of north).
        got = await page.evaluate("[359.6, 359.4, 0.4, -0.4, 720.2, null].map(fmtDeg)")
        assert got == ["0", "359", "0", "0", "0", "—"], got
        assert page.js_errors == []
    finally:
        await page.close()


async def test_the_map_refits_to_a_new_boundary_unless_locked(
        dashboard: tuple[Monitor, InProcessBus], browser: Any) -> None:
    mon, bus = dashboard
    page = await live(browser, mon.url)
    try:
        fits = (await page.evaluate("window.hsurfMap"))["fits"]
        bus.put(K.floater_mission(), mission(301.0, "circle:100"))
        await page.wait_for_function(f"window.hsurfMap.fits > {fits}", timeout=30_000)
        big = (await page.evaluate("window.hsurfMap"))["bounds"]  # [minN, maxN, minE, maxE]
        assert big[0] <= -100 and big[1] >= 100 and big[2] <= -100 and big[3] >= 100, big
        await page.click("#lock")
        assert await page.get_attribute("#lock", "aria-pressed") == "true"
        locked = await page.evaluate("window.hsurfMap")
        bus.put(K.floater_mission(), mission(302.0, "circle:12"))
        await page.wait_for_function(
            "document.getElementById('mission').textContent.includes('circle:12')",
            timeout=30_000)
        await page.wait_for_function(  # a few frames later, still the same view
            f"window.hsurfMap.frame > {locked['frame']} + 3", timeout=30_000)
        now = await page.evaluate("window.hsurfMap")
        assert now["bounds"] == locked["bounds"] and now["fits"] == locked["fits"]
        await page.click("#lock")  # unlocked: the view fits the new, smaller boundary
        await page.wait_for_function(f"window.hsurfMap.fits > {locked['fits']}", timeout=30_000)
        small = (await page.evaluate("window.hsurfMap"))["bounds"]
        assert small[1] - small[0] < (big[1] - big[0]) / 2, (small, big)
        assert page.js_errors == []
    finally:
        await page.close()


@pytest.mark.parametrize("dashboard", [("viewer", 0.0)], indirect=True)
async def test_a_viewer_page_offers_no_command_at_all(
        dashboard: tuple[Monitor, InProcessBus], browser: Any) -> None:
    mon, _ = dashboard
    page = await live(browser, mon.url)
    try:
        assert not await page.is_visible("#command-panel")
        for button in ("#btn-start", "#btn-stop", "#btn-abort", "#btn-behaviour", "#btn-shape"):
            assert not await page.is_visible(button), button
        assert await page.inner_text("#role") == "viewer: watching only"
        assert page.js_errors == []
    finally:
        await page.close()


async def test_a_refused_value_is_highlighted_not_resent_and_not_a_bad_input(
        dashboard: tuple[Monitor, InProcessBus], browser: Any) -> None:
    mon, bus = dashboard
    commands = bus.subscribe(K.operator_command())
    page = await live(browser, mon.url)
    try:
        assert await page.is_visible("#command-panel")

        async def next_command() -> m.OperatorCommand:
            s = await commands.get_timeout(30.0)
            assert s is not None, "no command reached the bus"
            return m.decode(m.OperatorCommand, s.payload)

        await page.fill("#cmd-a", "5000")
        await page.click("#btn-shape")
        req = await next_command()
        assert req.args["a_m"] == 5000.0
        bus.put(K.operator_ack(), m.OperatorAck(  # the Floater refuses it, with the reason
            t=303.0, request_id=req.request_id, accepted=False, op=req.op,
            reason="a_m = 5000 m is out of range: allowed 2..1000 m").encode())
        await page.wait_for_selector("#cmd-a.refused", timeout=30_000)
        assert "out of range" in (await page.get_attribute("#cmd-a", "title") or "")
        await page.click("#btn-shape")  # the same refused value: not sent again
        await page.wait_for_function(
            "document.getElementById('form-note').textContent.startsWith('not sent')",
            timeout=30_000)
        assert commands.get_nowait() is None
        await page.fill("#cmd-a", "50")  # changed: sent, the mark gone
        assert not await page.locator("#cmd-a.refused").count()
        await page.click("#btn-shape")
        assert (await next_command()).args["a_m"] == 50.0
        # The refusal shows as a refusal, and the header counts no bad input for it.
        await page.locator('.cmd[data-status="refused"]').first.wait_for(timeout=30_000)
        assert "bad input" not in await page.inner_text("#floater")
        assert page.js_errors == []
    finally:
        commands.close()
        await page.close()


@pytest.mark.parametrize("dashboard", [("observer", 1_765_000_000.0)], indirect=True)
async def test_on_hardware_the_fleet_time_reads_as_utc_clock_time(
        dashboard: tuple[Monitor, InProcessBus], browser: Any) -> None:
    """On hardware t is Unix time: the header, the track marks and the plots say 05:46:40, not
    1765000000 s. An observer's page watches only, as a viewer's."""
    mon, _ = dashboard
    page = await live(browser, mon.url)
    try:
        assert await page.inner_text("#time") == "05:51:40"  # t0 + 300 s, UTC
        assert (await page.inner_text("#time-unit")).strip() == "UTC"
        ticks = [tk["text"] for tk in (await page.evaluate("window.hsurfMap"))["ticks"]]
        assert ticks and all(len(t) == 8 and t[2] == ":" and t[5] == ":" for t in ticks), ticks
        assert not await page.is_visible("#command-panel")
        assert await page.inner_text("#role") == "observer: watching only"
        assert page.js_errors == []
    finally:
        await page.close()
