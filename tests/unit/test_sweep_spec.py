"""hsurf sweep: axes, seeds and sweep files expand into validated runs; bad input exits 2."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from common.config import ConfigError
from hsurf.cli import main
from hsurf.sweep.spec import build_spec, expand, parse_vary


def test_grid_is_the_product_of_the_axes_times_the_seeds() -> None:
    spec = build_spec(base={"agents": 1, "duration_s": 10.0},
                      vary=["controller.surge_n=0.3,0.5", 'shape=["circle:20","star:30,10"]'],
                      seeds=3)
    runs = expand(spec)
    assert len(runs) == 2 * 2 * 3
    assert spec.fields == ("controller.surge_n", "shape")
    assert [r.seed for r in runs[:3]] == [1, 2, 3]
    assert runs[0].point == {"controller.surge_n": 0.3, "shape": "circle:20"}
    assert runs[-1].point == {"controller.surge_n": 0.5, "shape": "star:30,10"}
    assert runs[-1].cfg.controller.surge_n == 0.5 and runs[-1].cfg.agents == 1
    assert len({r.run_id for r in runs}) == len(runs)
    assert all(not r.cfg.output.figure for r in runs)  # no figure unless asked


def test_run_ids_depend_on_the_scenario_content_only() -> None:
    a = expand(build_spec(base={"agents": 2}, vary=["controller.window=5,7"], seeds=2))
    # The same scenarios reached another way: same ids (a resumed sweep reuses them).
    b = expand(build_spec(base={"controller.window": 7, "agents": 2}, seeds=2))
    assert [r.run_id for r in a[2:]] == [r.run_id for r in b]
    c = expand(build_spec(base={"agents": 2, "seed": 2}, vary=["controller.window=5,7"], seeds=1))
    assert c[0].run_id == a[1].run_id


def test_ranges_linspace_and_random() -> None:
    assert parse_vary("controller.k_deg_per_m=10..30:3").grid() == (10, 20, 30)
    spec = build_spec(vary=["controller.surge_n=0.2..0.8", "agents=1,2"], samples=5,
                      random_seed=3, base={"duration_s": 5.0})
    pts = spec.points()
    assert len(pts) == 5 and spec.mode == "random"
    assert all(0.2 <= p["controller.surge_n"] <= 0.8 and p["agents"] in (1, 2) for p in pts)
    assert pts == spec.points()  # seeded: the same draws every time


def test_sweep_file(tmp_path: Path) -> None:
    (tmp_path / "base.toml").write_text('[scenario]\nagents = 2\nduration_s = 20.0\n')
    f = tmp_path / "s.toml"
    f.write_text('scenario = "base.toml"\nseeds = [4, 9]\n[set]\n"controller.window" = 6\n'
                 '[vary]\n"controller.surge_n" = [0.4, 0.6]\n'
                 '"vehicle.heading_rate_deg_s" = { min = 10.0, max = 30.0, num = 2 }\n')
    runs = expand(build_spec(file=f))
    assert len(runs) == 2 * 2 * 2
    assert {r.seed for r in runs} == {4, 9}
    assert all(r.cfg.agents == 2 and r.cfg.controller.window == 6 for r in runs)
    assert {r.cfg.vehicle.heading_rate_deg_s for r in runs} == {10.0, 30.0}


@pytest.mark.parametrize(("args", "named"), [
    (["--vary", "controller.surge_n=0.5,-1"], "controller.surge_n = -1"),
    (["--vary", "controller.nope=1,2"], "controller.nope"),
    (["--vary", "behaviour=heb-fencing,flocking"], "behaviour = 'flocking'"),
    (["--vary", "agents"], "--vary"),
    (["--vary", "agents=1,1"], "given twice"),
    (["--vary", "controller.surge_n=0.2..0.8"], "mode = random"),
    (["--vary", "seed=1,2"], "--seeds"),
    (["--seeds", "0"], "--seeds = 0"),
    (["--samples", "0", "--vary", "agents=1,2"], "--samples = 0"),
])
def test_bad_vary_exits_2_with_one_line(args: list[str], named: str, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", "--out", str(tmp_path / "o"), "--check", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hsurf: error: ") and "\n" not in err and named in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("text", "named"), [
    ("seeds = 3\nwhat = 1\n", "what"),
    ("seeds = 'many'\n", "seeds"),
    ("mode = 'latin'\n", "mode = 'latin'"),
    ("[vary]\nagents = 3\n", "vary.agents"),
    ("[vary]\nagents = { min = 5, max = 2 }\n", "min must be < max"),
    ("[set]\nagents = 500\n", "agents = 500"),
    ("seeds = [\n", "not valid TOML"),
])
def test_bad_sweep_file_exits_2(text: str, named: str, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "s.toml"
    f.write_text(text)
    assert main(["sweep", "--file", str(f), "--out", str(tmp_path / "o"), "--check"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hsurf: error: ") and "\n" not in err and named in err


def test_check_counts_runs(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["sweep", "--agents", "1", "--vary", "agents=1,2,3", "--seeds", "4",
                 "--out", str(tmp_path), "--check"]) == 0
    assert "12 runs (3 points x 4 seeds)" in capsys.readouterr().out


def test_missing_sweep_file() -> None:
    with pytest.raises(ConfigError, match="file not found"):
        build_spec(file="/nonexistent/sweep.toml")


def test_tidy_table_columns_are_unique_when_a_metric_is_an_axis() -> None:
    from hsurf.sweep.results import tidy_rows

    runs = expand(build_spec(base={"duration_s": 5.0}, vary=["agents=1,2"]))
    metrics = {r.run_id: {"run": {"agents": r.cfg.agents, "mre_m": 0.5},
                          "per_agent": {f"agent{i}": {"mre_m": 0.1 * i}
                                        for i in range(1, r.cfg.agents + 1)}} for r in runs}
    header, rows = tidy_rows(runs, ("agents",), metrics)
    assert header == ["run", "agents", "seed", "node", "mre_m"]
    assert [r[1:] for r in rows] == [["1", "1", "run", "0.5"], ["1", "1", "agent1", "0.1"],
                                     ["2", "1", "run", "0.5"], ["2", "1", "agent1", "0.1"],
                                     ["2", "1", "agent2", "0.2"]]


def test_the_sweep_file_of_the_docs_expands(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    text = (root / "docs" / "sweeps.md").read_text()
    block = text.split("## A sweep file", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "s.toml").write_text(block)  # its scenario path is relative to it
    (tmp_path / "scenarios").mkdir()
    (tmp_path / "scenarios" / "paper-heb-fencing.toml").write_bytes(
        (root / "scenarios" / "paper-heb-fencing.toml").read_bytes())
    spec = build_spec(file=tmp_path / "docs" / "s.toml")
    # 2 cases x 3 surge forces x 3 swarm sizes x 4 slew rates, x 10 seeds
    assert len(spec.points()) == 2 * 3 * 3 * 4 and len(spec.seeds) == 10
    assert spec.fields[:2] == ("name", "shape")
    runs = expand(dataclasses.replace(spec, seeds=(1,)))  # every point validates
    assert {r.cfg.shape for r in runs} == {"circle:30", "star:30,10"}
