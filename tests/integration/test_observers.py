"""The default one-process run (``hsurf run``, lockstep order) is independent of its observers.

Observers share the event loop and the bus with the services: an idle task with timers of its
own (at instants near the services' but not on them: ``t += 0.1`` drifts a few ulps), tasks that
wake at random, and subscribers on ``sim/truth/**`` and on every key of the fleet (a recorder, a
dashboard). None of them may change one byte of ``trajectory.csv`` or ``metrics.json``. In
asyncio's order (``--order asyncio``) the tasks did: its timer heap breaks ties by its history,
and it runs timers within 1 ns of each other together, at the earlier one's time.
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from common.bus import BusClosed
from common.clock import VirtualClock, run_on
from common.config import load
from common.keys import Keys
from hsurf.simulation import Swarm, in_process, results, run_scenario

DURATION_S = 120.0
ROOT = Path(__file__).resolve().parents[2]


def _cfg() -> Any:
    # Random loss and noise (field) and Doppler rates: any change of order shows in the draws.
    return load(None, {"behaviour": "heb-fencing", "agents": 3, "duration_s": DURATION_S,
                       "profile": "field", "range_rate": "doppler", "output.figure": False})


def _observed(cfg: Any, out: Path, kind: str) -> None:
    loop, bus = in_process()
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock, truth_on_bus=kind == "subscribers")
    rng = random.Random(7)
    seen: list[int] = []

    async def ticker(step: float) -> None:
        t = 0.0
        while True:
            t += step  # a few ulps off the services' instants, now and then
            await clock.sleep_until(t)

    async def jitter() -> None:
        while True:
            await clock.sleep(rng.choice([0.0, 0.05, 0.25, 1.0, rng.random()]))

    async def drain(expr: str) -> None:
        sub = bus.subscribe(expr)
        try:
            async for _ in sub:
                seen.append(1)
        except BusClosed:
            pass

    async def main() -> None:
        keys = Keys(cfg.fleet)
        if kind == "timers":
            tasks = [asyncio.create_task(ticker(s)) for s in (0.1, 0.3, 0.7)]
        elif kind == "jitter":
            tasks = [asyncio.create_task(jitter()) for _ in range(5)]
        else:  # a recorder on the truth, a dashboard on everything
            tasks = [asyncio.create_task(drain(keys.sim_truth_all())),
                     asyncio.create_task(drain(keys.fleet_all()))]
        await swarm.run(DURATION_S)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    run_on(loop, main())
    if kind == "subscribers":
        assert len(seen) > 1000  # they saw the run go by
    results(cfg, swarm, out, figure=False)


@pytest.mark.parametrize("kind", ["timers", "jitter", "subscribers"])
def test_observers_change_no_byte_of_the_default_run(tmp_path: Path, kind: str) -> None:
    cfg = _cfg()
    run_scenario(cfg, tmp_path / "plain")
    _observed(cfg, tmp_path / "observed", kind)
    a, b = tmp_path / "plain", tmp_path / "observed"
    assert (a / "trajectory.csv").read_bytes() == (b / "trajectory.csv").read_bytes()
    if kind != "subscribers":
        assert (a / "metrics.json").read_bytes() == (b / "metrics.json").read_bytes()
        return
    # Truth on the bus for the subscribers: the bus carried those samples too, and counts them.
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    assert mb["counters"].pop("bus_messages") > ma["counters"].pop("bus_messages")
    assert ma == mb



def test_asyncio_order_stays_selectable_as_the_old_reference(tmp_path: Path) -> None:
    """``hsurf run --order asyncio`` runs asyncio's order; plain ``hsurf run`` is lockstep's,
    the same bytes as ``run_scenario``'s default."""
    base = ["--agents", "2", "--duration", "30", "--set", "output.figure=false"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for name, extra in (("asyncio", ["--order", "asyncio"]), ("plain", [])):
        p = subprocess.run([sys.executable, "-m", "hsurf.cli", "run", *base, *extra, "--out",
                            str(tmp_path / name)], capture_output=True, text=True, timeout=300,
                           cwd=tmp_path, env=env)
        assert p.returncode == 0, p.stderr
    run_scenario(load(None, {"agents": 2, "duration_s": 30, "output.figure": False}),
                 tmp_path / "default")
    traj = {n: (tmp_path / n / "trajectory.csv").read_bytes()
            for n in ("asyncio", "plain", "default")}
    assert traj["plain"] == traj["default"]
    assert traj["asyncio"] != traj["plain"]  # the two orders part from t = 2 s on
    with pytest.raises(ValueError, match="order"):
        in_process("fifo")
