"""Issue 12: defects found around the paper's cases (one test per defect, each failed on main)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.bus import InProcessBus
from common.config import load
from common.keys import Keys
from common.metrics import fencing_metrics
from common.shapes import parse_shape
from hsurf.cli import _overrides, parser
from hsurf.simulation import TruthRecorder, compute_metrics, paired_by_time


@pytest.mark.parametrize("argv, attr, want", [
    (["run", "--floater-velocity", "-0.05,0.05"], "floater_velocity", "-0.05,0.05"),
    (["run", "--floater-velocity", "-1e-2,-.5"], "floater_velocity", "-1e-2,-.5"),
    (["run", "--duration", "-5"], "duration", -5.0),
    (["monitor", "--datum", "-33.86,151.21"], "datum", "-33.86,151.21"),
    (["run", "--shape", "-3"], "shape", "-3"),
])
def test_negative_values_are_values_for_every_option(argv: list[str], attr: str,
                                                     want: object) -> None:
    a = parser().parse_args(argv)
    assert getattr(a, attr) == want


def test_negative_floater_velocity_reaches_the_scenario() -> None:
    a = parser().parse_args(["run", "--floater-velocity", "-0.05,0.05"])
    assert load(None, _overrides(a)).floater.velocity_mps == (-0.05, 0.05)


def test_an_unknown_dash_option_is_still_an_error() -> None:
    with pytest.raises(SystemExit):
        parser().parse_args(["run", "--floater-velocity", "--nope"])


def _recorder(rows: dict[str, list[tuple[float, ...]]]) -> TruthRecorder:
    rec = TruthRecorder(InProcessBus(), Keys("sim"))
    rec.rows = {k: list(v) for k, v in rows.items()}
    return rec


def test_metrics_pair_agent_and_floater_samples_by_time() -> None:
    # The Floater moves north at 1 m/s; the agent sits 5 m east of it, always inside a 10 m
    # fence. One Floater sample is missing (a sample lost on the bus): paired by index, every
    # later agent sample would be compared with the Floater 0.5 s earlier, and with the
    # Floater's record starting late, with where it was seconds before.
    ts = np.arange(0.0, 60.0, 0.5)
    agent = [(t, t * 1.0, 5.0, 0.0, 0.0, 0.0) for t in ts]
    floater = [(t, t * 1.0, 0.0, 0.0, 0.0, 0.0) for t in ts if not (10.0 <= t < 30.0)]
    cfg = load(None, {"agents": 1, "shape": "circle:5.2"})
    met = compute_metrics(cfg, _recorder({"agent1": agent, "floater": floater}))
    a = met["per_agent"]["agent1"]
    assert a["time_outside_frac"] == 0.0 and a["dips"] == 0
    t, x, y, fx, fy = paired_by_time(_recorder({"agent1": agent}).arrays("agent1"),
                                     _recorder({"floater": floater}).arrays("floater"))
    assert np.allclose(np.hypot(x - fx, y - fy), 5.0)
    assert len(t) == len(ts)
    want = fencing_metrics(t, x, y, parse_shape("circle:5.2"), fx, fy)
    assert want["dips"] == 0


def test_agent_samples_outside_the_floater_record_are_left_out() -> None:
    ts = np.arange(0.0, 20.0, 0.5)
    agent = [(t, t, 5.0, 0.0, 0.0, 0.0) for t in ts]
    floater = [(t, t, 0.0, 0.0, 0.0, 0.0) for t in ts if t >= 4.0]
    t, *_ = paired_by_time(_recorder({"a": agent}).arrays("a"),
                           _recorder({"f": floater}).arrays("f"))
    assert math.isclose(t[0], 4.0) and len(t) == len(ts) - 8


# ----------------------------------------------------------------------------- failsafe cycle


def test_cycle_watch_learns_the_cycle_and_ignores_lost_updates() -> None:
    from agent.failsafe import CycleWatch

    w = CycleWatch(5)
    assert w.timeout_s(30.0, 4.0) == 30.0  # nothing heard: the floor
    t = 0.0
    for k in range(40):  # a 40-agent round robin, 1.1 s slots; agent 5's own range every 44 s
        w.on_broadcast(t, [1 + (k % 40)])
        t += 1.1
    assert w.agents_known == 40
    assert 43.0 < (w.cycle_s() or 0) < 45.0
    for k, lost in enumerate([False, False, True, False, False, False]):
        if not lost:
            w.on_own_range(100.0 + 44.0 * k)
    assert 43.0 < (w.cycle_s() or 0) < 45.0  # the median ignores the doubled interval
    assert w.timeout_s(30.0, 4.0) > 170.0
    assert w.timeout_s(30.0, 0.0) == 30.0  # cycles 0: the fixed timeout
    small = CycleWatch(1)
    for k in range(10):
        small.on_broadcast(1.1 * k, [1, 2])
        small.on_own_range(2.2 * k)
    assert small.timeout_s(30.0, 4.0) == 30.0  # a small swarm keeps the floor


def test_failsafe_cycles_is_validated() -> None:
    from common.config import ConfigError

    with pytest.raises(ConfigError, match=r"controller\.failsafe_cycles"):
        load(None, {"controller.failsafe_cycles": -1})
    assert load(None).controller.failsafe_cycles == 4.0
