"""Issue 6 end to end: Doppler and fused range rate, star-shaped shapes, a moving Floater."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import load
from hsurf.cli import main
from hsurf.simulation import run_scenario


def _no_errors(met: dict) -> None:
    assert sum(sum(v.values()) for v in met["counters"]["errors"].values()) == 0


def test_doppler_updates_heb_on_every_broadcast_whatever_the_swarm_size() -> None:
    """Differenced: one HEB update per own slot (1 / N). Doppler: one per broadcast heard."""
    n, duration = 6, 400.0
    cfg = load(None, {"agents": n, "duration_s": duration, "range_rate": "doppler",
                      "channel.doppler": True, "output.figure": False})
    met = run_scenario(cfg).metrics
    c = met["counters"]
    _no_errors(met)
    assert met["range_rate"] == "doppler"
    for node, d in c["doppler_updates_per_agent"].items():
        own = c["range_updates_per_agent"][node]
        assert d >= 0.95 * c["broadcasts"]  # every broadcast, not only its own slot
        assert own <= c["broadcasts"] / n + 2
        assert d > 5 * own
    assert met["run"]["dips"] > 0 and met["run"]["mre_m"] < 3.5  # fenced


def test_fused_range_rate_with_noise_loss_and_waves() -> None:
    cfg = load(None, {"agents": 2, "duration_s": 400, "profile": "field", "range_rate": "fused",
                      "controller.surge_n": 1.0, "vehicle.wave_velocity_mps": 0.1,
                      "vehicle.wave_period_s": 3.0, "output.figure": False})
    res = run_scenario(cfg)
    met = res.metrics
    _no_errors(met)
    assert met["counters"]["ping_timeouts"] > 0  # the field loses packets ...
    for a in res.swarm.agents:
        assert a.doppler_updates > 100 and a.track.innovations > 20  # ... and the filter runs
    assert met["run"]["mre_m"] < 8.0
    for node in ("agent1", "agent2"):
        arr = res.swarm.recorder.arrays(node)
        assert float(np.hypot(arr["x"], arr["y"]).max()) < 30 + 10


POLYGON = "polygon:30,0;10,25;-20,20;-25,-15;5,-30"  # an irregular pentagon around the Floater
U_SHAPE = "polygon:-2,-10;20,-10;20,-6;2,-6;2,6;20,6;20,10;-2,10"  # a U: not star-shaped


def test_polygon_fencing_and_ellipse_milling_from_the_cli(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--shape", POLYGON, "--agents", "2", "--duration", "300", "--out",
                 str(tmp_path / "poly")]) == 0
    assert '"mre_m"' in capsys.readouterr().out
    assert (tmp_path / "poly" / "figure.png").stat().st_size > 10_000
    assert main(["run", "--behaviour", "heb-milling", "--shape", "ellipse:40,20", "--agents",
                 "2", "--duration", "300", "--out", str(tmp_path / "ell")]) == 0
    assert '"agents_reached": 2' in capsys.readouterr().out
    for argv, why in (
        (["--shape", U_SHAPE], "not star-shaped around the Floater"),
        (["--behaviour", "rvb-fencing", "--shape", "ellipse:40,20"], "supports only circle"),
        (["--range-rate", "doppler"], "doppler off"),
    ):
        assert main(["run", *argv, "--out", str(tmp_path / "bad")]) == 2
        assert why in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_three_agents_stay_fenced_around_a_floater_moving_at_8_cm_s_for_20_minutes() -> None:
    """The paper's "extended Fencing" (section 3.3.2), as a real moving beacon."""
    cfg = load(None, {"agents": 3, "duration_s": 1200, "floater.velocity_mps": [0.08, 0.0],
                      "output.figure": False})
    res = run_scenario(cfg)
    met = res.metrics
    _no_errors(met)
    fl = res.swarm.recorder.arrays("floater")
    assert fl["x"][-1] - fl["x"][0] > 0.08 * 1190  # the Floater went about 96 m north
    assert met["run"]["mre_m"] < 4.5  # never far outside the moving 30 m circle
    for node in ("agent1", "agent2", "agent3"):
        a = res.swarm.recorder.arrays(node)
        k = min(len(a["t"]), len(fl["t"]))
        r = np.hypot(a["x"][:k] - fl["x"][:k], a["y"][:k] - fl["y"][:k])
        assert r.max() < 30 + 4.5
        assert a["x"][k - 1] > 50  # it came along


def test_a_cycle_longer_than_the_age_field_does_not_make_phantom_measurements() -> None:
    """14 agents: a 15 s cycle, so re-broadcast entries saturate the 12.7 s age field."""
    cfg = load(None, {"agents": 14, "duration_s": 200, "output.figure": False})
    res = run_scenario(cfg)
    c = res.metrics["counters"]
    cycles = res.swarm.floater.scheduler.cycle
    for node, n in c["range_updates_per_agent"].items():
        assert cycles - 2 <= n <= cycles, node  # one new measurement per cycle, no more
    assert set(c["undated_entries_per_agent"].values()) == {0}
