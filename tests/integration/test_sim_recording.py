"""``hsurf sim --record``: a real distributed run recorded, judged by Foxglove's published
schemas (jsonschema) and the ``mcap`` reader: every node online then offline at the end, and
one clock for log times, our ``t`` and Foxglove's timestamps."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from common.config import load
from hsurf.launcher import run_distributed
from hsurf.schemas import FOXGLOVE_SCHEMAS


@pytest.mark.parametrize("clock", ["lockstep", "scaled"])
def test_a_recorded_distributed_run_conforms_and_ends_with_every_node_offline(
        clock: str, tmp_path: Path) -> None:
    cfg = load(None, {"agents": 1, "duration_s": 60, "fleet": "rec", "output.figure": False})
    mcap = tmp_path / "run.mcap"
    run_distributed(cfg, tmp_path, time_scale=20.0 if clock == "scaled" else None, clock=clock,
                    record=mcap)
    judges = {f"foxglove.{n}": Draft202012Validator(json.loads(
        (FOXGLOVE_SCHEMAS / f"{n}.json").read_text())) for n in ("LocationFix", "SceneUpdate")}
    alive: dict[str, list[bool]] = defaultdict(list)
    counts: dict[str, int] = defaultdict(int)
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
        epoch = float(meta["hsurf"]["epoch_unix_s"])
        worst = 0.0
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            assert channel.topic.startswith("hsurf/rec/"), channel.topic
            d = json.loads(msg.data)
            if schema.name in judges:
                errors = [e.message for e in judges[schema.name].iter_errors(d)]
                assert not errors, (channel.topic, errors[:3])
                counts[schema.name] += 1
            if schema.name == "foxglove.LocationFix":
                ts = d["timestamp"]["sec"] + d["timestamp"]["nsec"] / 1e9
                worst = max(worst, abs(ts - msg.log_time / 1e9))
            if "t" in d:
                worst = max(worst, abs(epoch + d["t"] - msg.log_time / 1e9))
            if schema.name == "hsurf.Alive":
                alive[channel.topic.rsplit("/", 1)[-1]].append(d["alive"])
    assert counts["foxglove.LocationFix"] > 50 and counts["foxglove.SceneUpdate"] > 10, counts
    assert worst < 1.0, worst
    # Every node came online and went offline at the end, and that is in the file.
    assert set(alive) == {"agent1", "emulator", "floater"}, dict(alive)
    assert all(v[0] is True and v[-1] is False for v in alive.values()), dict(alive)
