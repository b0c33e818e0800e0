"""Clocks: virtual time jumps, scaled time agrees across 'processes'."""

from __future__ import annotations

import asyncio
import time

import pytest

from common.clock import ScaledClock, VirtualClock, VirtualTimeLoop, run_virtual


def test_virtual_time_runs_a_long_sleep_instantly_and_in_order() -> None:
    order: list[tuple[str, float]] = []

    async def sleeper(name: str, dt: float, clock: VirtualClock) -> None:
        await clock.sleep(dt)
        order.append((name, clock.now()))

    async def main() -> float:
        loop = asyncio.get_running_loop()
        assert isinstance(loop, VirtualTimeLoop)
        clock = VirtualClock(loop)
        await asyncio.gather(sleeper("b", 3600.0, clock), sleeper("a", 10.0, clock),
                             sleeper("c", 7200.0, clock))
        return clock.now()

    end = run_virtual(main())  # two hours of simulated time: that it returns at all is the point
    assert end == pytest.approx(7200.0)
    assert [n for n, _ in order] == ["a", "b", "c"]
    assert order[0][1] == pytest.approx(10.0)


def test_virtual_wait_for_timeout_is_virtual() -> None:
    async def main() -> float:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(fut, 30.0)
        return loop.time()

    assert run_virtual(main(), start=100.0) == pytest.approx(130.0)


def test_virtual_deadlock_is_an_error_not_a_hang() -> None:
    async def main() -> None:
        await asyncio.get_running_loop().create_future()

    with pytest.raises(RuntimeError, match="deadlock"):
        run_virtual(main())


def test_scaled_clocks_with_the_same_epoch_agree() -> None:
    epoch = time.time() - 5.0
    a, b = ScaledClock(epoch=epoch, scale=10.0), ScaledClock(epoch=epoch, scale=10.0)
    # Bracketed by the wall clock read around them, however long the host made us wait.
    w0 = time.time()
    ta, tb = a.now(), b.now()
    w1 = time.time()
    assert 10.0 * (w0 - epoch) <= ta <= tb <= 10.0 * (w1 - epoch)
    assert ta >= 50.0
    assert a.loop_seconds(10.0) == pytest.approx(1.0)


def test_scaled_clock_refuses_bad_scale() -> None:
    with pytest.raises(ValueError, match="scale"):
        ScaledClock(scale=0)


async def test_scaled_sleep_until_reaches_target() -> None:
    c = ScaledClock(epoch=time.time(), scale=50.0)
    target = c.now() + 5.0  # 0.1 s of wall time
    await c.sleep_until(target)
    assert c.now() >= target
