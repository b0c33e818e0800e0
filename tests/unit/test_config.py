"""Scenario configuration: defaults are the paper's, bad values name field, value and rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import ConfigError, load


def test_defaults_are_the_papers_heb_fencing_scenario() -> None:
    cfg = load(None)
    assert (cfg.behaviour, cfg.shape, cfg.agents, cfg.duration_s, cfg.profile) == (
        "heb-fencing", "circle:30", 3, 1000.0, "paper")
    assert cfg.controller.surge_n == 0.5 and cfg.controller.window == 5  # Table 3
    assert cfg.controller.dpsi_deg == 20.0 and cfg.controller.k_deg_per_m == 20.0


def test_file_then_overrides(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('[scenario]\nagents = 2\nshape = "square:60"\n[vehicle]\nmass_kg = 9.5\n'
                 '[channel]\nrange_noise_std_m = 0.1\n')
    cfg = load(p, {"agents": 5, "controller.k_deg_per_m": 10})
    assert cfg.agents == 5 and cfg.shape == "square:60" and cfg.vehicle.mass_kg == 9.5
    assert cfg.controller.k_deg_per_m == 10 and cfg.channel == {"range_noise_std_m": 0.1}


@pytest.mark.parametrize(
    ("over", "field", "words"),
    [
        ({"agents": 0}, "agents", "1..127"),
        ({"behaviour": "swim"}, "behaviour", "heb-fencing"),
        ({"shape": "hexagon:3"}, "shape", "circle"),
        ({"shape": "square:60", "behaviour": "rvb-fencing"}, "shape", "circle"),
        ({"profile": "moon"}, "profile/channel", "paper"),
        ({"duration_s": -5}, "duration_s", "> 0"),
        ({"controller.direction": 2}, "controller.direction", "-1"),
        ({"vehicle.mass_kg": 0}, "vehicle.mass_kg", ">= 0.1"),
        ({"vehicle.heading_rate_deg_s": "fast"}, "vehicle.heading_rate_deg_s", "number"),
        ({"controller.inside": "dance"}, "controller.inside", "keep-heading"),
        ({"controller.bogus": 1}, "controller.bogus", "unknown field"),
        ({"nonsense": 1}, "nonsense", "unknown field"),
        ({"channel.loss_base": 2.0}, "profile/channel", "loss_base"),
        ({"initial.layout": "explicit"}, "initial.positions", "one [x, y, heading_deg]"),
    ],
)
def test_bad_values_name_the_field_value_and_rule(over: dict, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as e:
        load(None, over)
    assert e.value.field == field
    assert words in str(e.value)


def test_bad_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("agents = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(p)
    with pytest.raises(ConfigError, match="file not found"):
        load(tmp_path / "missing.toml")
