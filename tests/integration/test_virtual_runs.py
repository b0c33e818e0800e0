"""End-to-end runs of every behaviour, all services in one process under virtual time."""

from __future__ import annotations

import asyncio
import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest

from common import messages as m
from common.clock import VirtualClock, run_on
from common.config import load
from common.keys import Keys
from hsurf.simulation import Swarm, compute_metrics, in_process, run_scenario


@pytest.mark.parametrize(
    ("behaviour", "shape"),
    [("heb-fencing", "circle:30"), ("rvb-fencing", "circle:30"),
     ("heb-milling", "circle:30"), ("rvb-milling", "circle:30"),
     ("heb-fencing", "star:30,10"), ("heb-milling", "square:60")],
)
def test_each_behaviour_end_to_end(behaviour: str, shape: str) -> None:
    cfg = load(None, {"behaviour": behaviour, "shape": shape, "agents": 2, "duration_s": 400,
                      "output.figure": False})
    res = run_scenario(cfg)
    met = res.metrics
    c = met["counters"]
    # The TDMA loop ran: about one range per agent slot of ~1 s, no timeouts in `paper`.
    assert c["ranges"] > 300 and c["ping_timeouts"] == 0
    assert all(n > 100 for n in c["range_updates_per_agent"].values())
    assert sum(sum(v.values()) for v in c["errors"].values()) == 0
    run = met["run"]
    if behaviour.endswith("fencing"):
        assert run["mre_m"] < 6.0  # fenced: never far outside
        for node in ("agent1", "agent2"):
            a = res.swarm.recorder.arrays(node)
            r = (a["x"] ** 2 + a["y"] ** 2) ** 0.5
            assert r.max() < 30 * 1.5 + 6
    else:
        assert run["agents_reached"] == 2
        assert abs(run["mu_m"]) < 3.0


def test_same_seed_same_files_byte_for_byte(tmp_path: Path) -> None:
    cfg = load(None, {"agents": 2, "duration_s": 150})
    run_scenario(cfg, tmp_path / "a")
    run_scenario(cfg, tmp_path / "b")
    for f in ("metrics.json", "trajectory.csv", "figure.png"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    other = load(None, {"agents": 2, "duration_s": 150, "seed": 2})
    run_scenario(other, tmp_path / "c", figure=False)
    assert (tmp_path / "c" / "trajectory.csv").read_bytes() != (
        tmp_path / "a" / "trajectory.csv").read_bytes()


def test_trajectory_has_every_node_every_half_second(tmp_path: Path) -> None:
    cfg = load(None, {"agents": 3, "duration_s": 60})
    run_scenario(cfg, tmp_path, figure=False)
    lines = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert lines[0] == "t,node,x,y,psi,u,v"
    rows = [ln.split(",") for ln in lines[1:]]
    nodes = {r[1] for r in rows}
    assert nodes == {"floater", "agent1", "agent2", "agent3"}
    t_agent1 = [float(r[0]) for r in rows if r[1] == "agent1"]
    steps = {round(b - a, 3) for a, b in itertools.pairwise(t_agent1)}
    assert steps == {0.5}
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["per_agent"]) == {"agent1", "agent2", "agent3"}
    for k in ("mre_m", "mpe_m", "art_s", "dips"):
        assert k in metrics["run"] and k in metrics["per_agent"]["agent1"]


def test_malformed_packets_are_counted_and_dropped() -> None:
    cfg = load(None, {"agents": 2, "duration_s": 200})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    keys = Keys(cfg.fleet)

    async def inject() -> None:
        await clock.sleep(50.0)
        bad_acoustic = m.BroadcastEvent(src="floater", payload=b"\xff\x00garbage", t=clock.now())
        bus.put(keys.modem_rx("agent1", "broadcast"), bad_acoustic.encode())
        bus.put(keys.modem_rx("agent1", "broadcast"), b"\xc1 not msgpack")
        bus.put(keys.modem_tx("floater", "ping"), m.BroadcastRequest(payload=b"x").encode())
        bus.put(keys.vehicle_cmd("agent2"), b"\x93\x01\x02\x03")
        bus.put(keys.operator_command(), b"\xc1 not msgpack")  # bad input
        bus.put(keys.operator_command(), m.OperatorCommand(t=1.0, op="fly").encode())  # refused

    async def main() -> None:
        task = asyncio.create_task(inject())
        await swarm.run(cfg.duration_s)
        await task

    run_on(loop, main())
    errs = swarm.error_counts()
    assert errs["agent1"] == {"bad_broadcast": 2}
    assert errs["emulator"] == {"bad_request": 1}
    assert errs["vehicles"] == {"bad_command": 1}
    assert errs["floater"] == {"bad_operator_command": 1}  # the refusal is not bad input
    assert swarm.floater.warnings.counts["refused_operator_command"] == 1
    # ... and nothing else was lost: agent1 kept ranging after the garbage.
    assert swarm.agents[0].updates > 80  # one range per 2-agent cycle of ~2.1 s
    met = compute_metrics(cfg, swarm.recorder)
    assert met["run"]["mre_m"] < 6.0


def test_runtime_behaviour_switch_by_operator_command() -> None:
    cfg = load(None, {"agents": 2, "duration_s": 400})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    keys = Keys(cfg.fleet)

    async def command() -> None:
        await clock.sleep(100.0)
        req = m.OperatorCommand(t=clock.now(), op="set_behaviour",
                                args={"behaviour": "heb-milling", "direction": -1})
        bus.put(keys.operator_command(), req.encode())

    async def main() -> None:
        task = asyncio.create_task(command())
        await swarm.run(cfg.duration_s)
        await task

    run_on(loop, main())
    for a in swarm.agents:
        assert a.params.behaviour == "heb-milling" and a.params.direction == -1
        assert a.cmd_seq == 1
    # After the switch both agents mill near the 30 m path.
    for node in ("agent1", "agent2"):
        arr = swarm.recorder.arrays(node)
        late = arr["t"] > 350
        r = (arr["x"][late] ** 2 + arr["y"][late] ** 2) ** 0.5
        assert abs(r.mean() - 30.0) < 3.0


def _hsurf(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hsurf.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


def test_cli_run_and_exit_codes(tmp_path: Path) -> None:
    p = _hsurf("run", "--agents", "1", "--duration", "60", "--out", str(tmp_path / "o"),
               cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "o" / "metrics.json").exists()
    assert (tmp_path / "o" / "figure.png").stat().st_size > 10_000
    bad = _hsurf("run", "--shape", "circle:-3", cwd=tmp_path)
    assert bad.returncode == 2 and "shape" in bad.stderr and "circle:-3" in bad.stderr
    bad = _hsurf("run", "--agents", "500", cwd=tmp_path)
    assert bad.returncode == 2 and "agents = 500" in bad.stderr and "1..127" in bad.stderr
    bad = _hsurf("run", "--frobnicate", cwd=tmp_path)
    assert bad.returncode == 2 and "unrecognized arguments" in bad.stderr
    bad = _hsurf("run", "--set", "vehicle.mass_kg=-1", cwd=tmp_path)
    assert bad.returncode == 2 and "vehicle.mass_kg" in bad.stderr
    (tmp_path / "s.toml").write_text('[scenario]\nprofile = "ocean"\n')
    bad = _hsurf("run", str(tmp_path / "s.toml"), cwd=tmp_path)
    assert bad.returncode == 2 and "ocean" in bad.stderr


@pytest.mark.parametrize("agents, radius, seed, loss", [
    (2, 25.0, 7, 0.0),  # Alg. 1 as written: left at 248 s, 32.8 m out, 552 s outside
    (2, 25.0, 3, 0.0),  # Alg. 1: 23.3 m out, 654 s outside
    (3, 30.0, 2, 0.1),  # Alg. 1: 80 m out, 381 s outside
])
def test_rvb_fencing_never_loses_an_agent(agents: int, radius: float, seed: int,
                                          loss: float) -> None:
    # Issue 12: the default rvb-fencing turns back (agent/controllers.RvbFencingTurnBack);
    # no agent outside for more than 60 s, unfinished excursions included.
    cfg = load(None, {"behaviour": "rvb-fencing", "agents": agents, "shape": f"circle:{radius}",
                      "duration_s": 800.0 if loss == 0 else 600.0, "seed": seed,
                      "channel.loss_base": loss, "output.figure": False})
    run = run_scenario(cfg).metrics["run"]
    assert run["longest_outside_s"] < 60.0, run
    assert run["worst_excursion_m"] < 8.0, run


@pytest.mark.parametrize("shape, agents", [("circle:20", 4), ("circle:10", 4)])
def test_heb_milling_tight_on_small_circles(shape: str, agents: int) -> None:
    # Issue 12: circle 20 m, 4 agents gave MRE 2.76 m, mu 0.66, sigma 0.39 (Eq. 11 on the last
    # measurement, updated once a cycle). The tracker (agent/estimator.PolarTracker) carries
    # range and bearing between updates and Eq. 11 acts on the present every tick.
    cfg = load(None, {"behaviour": "heb-milling", "shape": shape, "agents": agents,
                      "duration_s": 400.0, "output.figure": False})
    run = run_scenario(cfg).metrics["run"]
    assert run["agents_reached"] == agents
    assert run["mre_m"] <= 0.5 and abs(run["mu_m"]) <= 0.2 and run["sigma_m"] <= 0.2, run


@pytest.mark.parametrize("behaviour, shape, agents, loss, seed", [
    ("heb-fencing", "circle:30", 30, 0.0, 1),  # main: 64.5 s outside, 9.6 m (one range / 32 s)
    ("rvb-fencing", "circle:30", 30, 0.1, 1),  # main: 166 s outside, 24 m
    ("rvb-fencing", "circle:10", 10, 0.0, 5),  # main: 126 s outside, 8.8 m
    ("heb-fencing", "circle:10", 10, 0.1, 4),  # main: 85 s outside, 13 m
])
def test_fencing_holds_between_sparse_ranges(behaviour: str, shape: str, agents: int,
                                             loss: float, seed: int) -> None:
    # Issue 12: no agent outside for more than 60 s up to 10 % loss. With N agents a range
    # comes once a TDMA cycle (1.08 N s); Algs. 1 and 3 learn of a crossing up to a cycle late
    # and need as long to come back. The guard (agent/controllers._FencingBase, dead reckoning
    # between ranges) turns the agent back at the fence it predicts.
    cfg = load(None, {"behaviour": behaviour, "shape": shape, "agents": agents, "seed": seed,
                      "duration_s": 300.0, "channel.loss_base": loss, "output.figure": False})
    res = run_scenario(cfg)
    run = res.metrics["run"]
    assert run["longest_outside_s"] < 40.0, run
    assert run["worst_excursion_m"] < 4.0, run
    assert sum(a.controller.guard_turns for a in res.swarm.agents) > 0


def test_no_failsafe_while_the_floater_is_heard() -> None:
    # Issue 12, 10 agents at 10 % loss (seed 5): three lost updates in a row make the Floater
    # probe an agent only every 5 cycles (floater/scheduler.py), longer than the 4-cycle
    # failsafe: on main agents surfaced with thrust off for 61 s of the run, outside the fence
    # too. While the Floater's broadcasts are heard the agent waits 16 cycles (agent/failsafe.py).
    cfg = load(None, {"behaviour": "rvb-fencing", "shape": "circle:30", "agents": 10,
                      "seed": 5, "duration_s": 300.0, "channel.loss_base": 0.1,
                      "output.figure": False})
    met = run_scenario(cfg).metrics
    c = met["counters"]
    assert sum(c["failsafe_time_s_per_agent"].values()) == 0.0, c["failsafe_time_s_per_agent"]
    assert met["run"]["longest_outside_s"] < 60.0


@pytest.mark.parametrize("shape, agents, extra, targets", [
    # main: MRE 1.05 m (600 s: 3.22 m): the agents crossed the path before the tracker had a
    # bearing, and the tracker took its first rate from a loiter-free straight run
    ("circle:20", 10, {}, (0.5, 0.2, 0.2)),
    # main (the loiter start at cruise): seed 1 MRE 0.63 m, sigma 0.24 m; seed 4 1.41 / 0.31 m:
    # agents launched within 1.5 m of the path crossed it on their loiter before a bearing;
    # the slow start (controller.milling_start = "slow") stays within ~0.6 m of the launch
    ("circle:10", 10, {}, (0.5, 0.2, 0.2)),
    ("circle:10", 10, {"seed": 4}, (0.5, 0.2, 0.2)),
    # Doppler, 30 agents (one own range every 32 s): 8.1 m before the loiter start, 1.49 m with
    # it, 0.62 m with the slow start alone (the approach overshot: the track's range lagged
    # 0.5 m between own ranges); Eq. 11 on the range plus one standard deviation meets it
    ("circle:10", 30, {"channel.doppler": True, "range_rate": "doppler"}, (0.5, 0.2, 0.2)),
    # fused, 30 agents: 0.69 m (seeds 1-2: 0.73): the fused differenced pair over the start's
    # loiter was taken (8-22 deg of bearing error at the start), and the same overshoot
    ("circle:30", 30, {"channel.doppler": True, "range_rate": "fused"}, (0.5, 0.2, 0.2)),
])
def test_heb_milling_starts_without_crossing_the_path(shape: str, agents: int,
                                                      extra: dict[str, object],
                                                      targets: tuple[float, float, float]
                                                      ) -> None:
    # Issue 12: until its tracker has a bearing the agent loiters (controller.milling_start),
    # and the bearing also comes from the dead reckoning of its ranges (agent/estimator.py).
    cfg = load(None, {"behaviour": "heb-milling", "shape": shape, "agents": agents,
                      "duration_s": 300.0, "seed": 1, "output.figure": False, **extra})
    run = run_scenario(cfg, order="lockstep").metrics["run"]
    mre, mu, sigma = targets
    assert run["agents_reached"] == agents
    assert run["mre_m"] <= mre and abs(run["mu_m"]) <= mu and run["sigma_m"] <= sigma, run


@pytest.mark.parametrize("behaviour, source, agents, duration, targets", [
    # HEB Fencing, guard on, 10 agents, 1000 s (docs/scaling.md): MRE 1.75 m (Doppler) and
    # 2.09 m (fused) when the guard's dead reckoning took each Doppler-carried range as a
    # measurement; 1.45 / 1.40 m with the guard off
    ("heb-fencing", "doppler", 10, 1000.0, (1.3, None, None)),
    ("heb-fencing", "fused", 10, 1000.0, (1.3, None, None)),
    # HEB Milling, 30 agents, circle 30 m: MRE 0.83 m, sigma 0.205 m when the tracker took each
    # carried range as a measurement (the Doppler target: 0.5 / 0.2 / 0.2 m)
    ("heb-milling", "doppler", 30, 300.0, (0.5, 0.2, 0.2)),
])
def test_doppler_carried_ranges_are_not_measurements(behaviour: str, source: str, agents: int,
                                                     duration: float,
                                                     targets: tuple[float, float | None,
                                                                    float | None]) -> None:
    # Issue 12: with a Doppler range rate the agent acts on every broadcast, with its own range
    # carried there by the integrated Doppler. The estimators that take ranges as measurements
    # (the fencing guard's dead reckoning, the milling tracker) now take only the own ranges
    # (RangeUpdate.own_range), not the carried ones: their errors grow between own ranges and
    # repeat the Doppler the estimators already get as pairs.
    cfg = load(None, {"behaviour": behaviour, "shape": "circle:30", "agents": agents,
                      "duration_s": duration, "seed": 1, "channel.doppler": True,
                      "range_rate": source, "output.figure": False})
    run = run_scenario(cfg, order="lockstep").metrics["run"]
    mre, mu, sigma = targets
    assert run["mre_m"] <= mre, run
    if mu is not None:
        assert abs(run["mu_m"]) <= mu and run["sigma_m"] <= sigma, run


@pytest.mark.parametrize("shape, loss, seed", [
    ("circle:10", 0.0, 2),  # before: 225 s outside, 12.6 m: drifted out before its first range
    ("circle:30", 0.1, 3),  # before: 230 s, 38.6 m: one agent got its first range at 172 s
])
def test_fencing_before_the_first_range(shape: str, loss: float, seed: int) -> None:
    # Issue 12, 30 agents: the first own range comes up to 32 s after the launch, much later if
    # the Floater dropped the agent after three lost pings (it then probes every 5 cycles).
    # Until then the guard keeps the agent circling where it was launched (inside), and with a
    # single range it heads back to the launch point.
    cfg = load(None, {"behaviour": "heb-fencing", "shape": shape, "agents": 30, "seed": seed,
                      "duration_s": 300.0, "channel.loss_base": loss, "output.figure": False})
    run = run_scenario(cfg).metrics["run"]
    assert run["longest_outside_s"] < 60.0, run
    assert run["worst_excursion_m"] < 8.0, run
