"""Scenario fields of issue 6: range_rate, [floater], waves; the World's moving Floater."""

from __future__ import annotations

import math

import numpy as np
import pytest

from acoustic_channel_emulator.world import World
from agent.plant import Plant, PlantParams
from common.config import ConfigError, load
from hsurf.cli import _overrides, parser
from hsurf.simulation import behaviour_params, floater_motion


def test_doppler_range_rate_needs_a_profile_with_doppler() -> None:
    with pytest.raises(ConfigError, match=r"range_rate = 'doppler'.*'paper' has doppler off"):
        load(None, {"range_rate": "doppler"})
    assert load(None, {"range_rate": "fused", "profile": "pool"}).range_rate == "fused"
    cfg = load(None, {"range_rate": "doppler", "channel.doppler": True})
    p = behaviour_params(cfg)
    assert p.range_rate == "doppler" and p.window == cfg.controller.doppler_window
    assert p.rate_noise.doppler_noise_std_mps == 0.05  # the paper profile's documented default
    assert p.max_theta_std_deg == cfg.controller.max_theta_std_deg
    assert behaviour_params(load(None)).max_theta_std_deg is None  # the paper's estimator
    with pytest.raises(ConfigError, match="uses ranges only"):
        load(None, {"range_rate": "doppler", "profile": "pool", "behaviour": "rvb-milling"})
    with pytest.raises(ConfigError, match=r"range_rate = 'sonar'.*differenced, doppler, fused"):
        load(None, {"range_rate": "sonar"})


def test_floater_section_is_validated() -> None:
    cfg = load(None, {"floater.waypoints": [[100, 10, 0], [200, 10, 10]]})
    assert cfg.floater.waypoints == ((100.0, 10.0, 0.0), (200.0, 10.0, 10.0))
    with pytest.raises(ConfigError, match=r"floater.waypoints\[1\].*times must increase"):
        load(None, {"floater.waypoints": [[100, 10, 0], [50, 10, 10]]})
    with pytest.raises(ConfigError, match=r"floater.waypoints\[0\].*at most 5 m/s"):
        load(None, {"floater.waypoints": [[1, 100, 0]]})
    with pytest.raises(ConfigError, match="not both"):
        load(None, {"floater.waypoints": [[100, 10, 0]], "floater.velocity_mps": [0.1, 0]})
    with pytest.raises(ConfigError, match=r"floater\.velocity_mps"):
        load(None, {"floater.velocity_mps": [0.1]})
    with pytest.raises(ConfigError, match=r"floater.waypoints\[0\].*\[t_s, x_m, y_m\]"):
        load(None, {"floater.waypoints": [[1, 2]]})
    drift = load(None, {"floater.drift": True, "vehicle.current_y_mps": 0.05,
                        "floater.velocity_mps": [0.1, 0.0]})
    assert floater_motion(drift)["floater_velocity"] == (0.1, 0.05)


def test_cli_flags_map_to_scenario_fields() -> None:
    a = parser().parse_args(["run", "--range-rate", "fused", "--floater-velocity", "0.08,-0.01"])
    assert _overrides(a) == {"range_rate": "fused", "floater.velocity_mps": [0.08, -0.01]}
    a = parser().parse_args(["run", "--floater-velocity", "fast"])
    with pytest.raises(ConfigError, match="--floater-velocity"):
        _overrides(a)


def test_world_moves_the_floater_along_waypoints() -> None:
    w = World(PlantParams(), ["agent1"], np.zeros(1), np.zeros(1), np.zeros(1),
              floater_waypoints=[(10.0, 10.0, 0.0), (20.0, 10.0, 20.0)])
    w.advance_to(5.0)
    assert w.position("floater") == pytest.approx((5.0, 0.0))
    assert w.velocity("floater") == pytest.approx((1.0, 0.0))
    w.advance_to(15.0)
    assert w.position("floater") == pytest.approx((10.0, 10.0))
    assert w.velocity("floater") == pytest.approx((0.0, 2.0))
    x, y, psi, u, _v = w.truth("floater")
    assert (x, y, u) == pytest.approx((10.0, 10.0, 2.0)) and psi == pytest.approx(math.pi / 2)
    w.advance_to(30.0)  # holds after the last point
    assert w.position("floater") == pytest.approx((10.0, 20.0))
    assert w.velocity("floater") == (0.0, 0.0)
    with pytest.raises(ValueError, match="increase"):
        World(PlantParams(), ["agent1"], np.zeros(1), np.zeros(1), np.zeros(1),
              floater_waypoints=[(0.0, 1.0, 1.0)])


def test_wave_disturbance_oscillates_with_stokes_drift() -> None:
    calm = Plant(PlantParams(), [0.0], [0.0], [0.0])
    wavy = Plant(PlantParams(wave_velocity_mps=0.13, wave_period_s=3.0,
                             wave_direction_rad=math.pi / 2), [0.0], [0.0], [0.0])
    ys = []
    for _ in range(3000):  # 300 s, idle vehicle: only the wave moves it, east-west
        calm.step(0.01)
        wavy.step(0.01)
        ys.append(float(wavy.y[0]))
    assert calm.y[0] == 0.0 and abs(float(wavy.x[0])) < 1e-9
    omega = 2 * math.pi / 3.0
    t = np.arange(1, 3001) * 0.01
    slope, icpt = np.polyfit(t, ys, 1)
    osc = np.asarray(ys) - (slope * t + icpt)
    assert float(osc.max() - osc.min()) == pytest.approx(2 * 0.13 / omega, rel=0.1)  # 2 U/omega
    stokes = 0.13**2 * (omega**2 / 9.81) / omega  # U^2 k / omega, deep water
    assert 0.0 < slope < stokes  # horizontal orbits only: part of the full Stokes drift
    with pytest.raises(ValueError, match="wave_period_s"):
        PlantParams(wave_period_s=0.0)


def test_example_scenarios_load() -> None:
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "scenarios"
    mf = load(root / "moving-floater.toml")
    assert mf.floater.waypoints[-1] == (1200.0, 48.0, 48.0)
    assert load(root / "doppler-swarm.toml").range_rate == "fused"
