"""MCAP recording of every bus sample, read back with the ``mcap`` package, and replay."""

from __future__ import annotations

import asyncio
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from jsonschema import Draft202012Validator

from common import messages as m
from common.bus import InProcessBus
from common.clock import VirtualClock
from common.config import load
from common.keys import Keys
from hsurf.recording import (
    KEY_MESSAGES,
    McapRecorder,
    from_json,
    json_schema,
    mcap_topics,
    message_class,
    range_error_figure,
    read_mcap,
    replay,
    to_json,
)
from hsurf.schemas import FOXGLOVE_SCHEMAS
from hsurf.simulation import Swarm, in_process

EPOCH = 1_765_000_000.0  # Unix time of the run's t = 0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[bytes]]]:
    """A 60 s virtual run of 2 agents with one operator command, recorded; and what the bus
    carried, per key, as an independent subscriber saw it."""
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    cfg = load(None, {"agents": 2, "duration_s": 60})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock, truth_on_bus=True)
    keys = Keys(cfg.fleet)
    rec = McapRecorder(bus, keys, path, chunk_bytes=16 * 1024, epoch=EPOCH, clock=clock)
    seen = bus.subscribe(keys.fleet_all())
    carried: dict[str, list[bytes]] = defaultdict(list)

    async def main() -> None:
        task = asyncio.create_task(rec.run())

        async def command() -> None:
            await clock.sleep(20.0)
            bus.put(keys.operator_command(), m.OperatorCommand(
                t=clock.now(), op="set_behaviour", args={"behaviour": "heb-milling"},
                request_id="r1").encode())

        cmd = asyncio.create_task(command())
        await swarm.run(cfg.duration_s)
        await cmd
        rec.close()
        await task

    asyncio.set_event_loop(loop)
    try:
        loop.run_until_complete(main())
    finally:
        asyncio.set_event_loop(None)
        loop.close()
    while (s := seen.get_nowait()) is not None:
        carried[s.key].append(s.payload)
    return path, dict(carried)


def test_every_key_of_the_run_is_in_the_file_with_a_json_schema(
        recorded: tuple[Path, dict[str, list[bytes]]]) -> None:
    path, carried = recorded
    topics = mcap_topics(path)
    assert set(carried) <= set(topics)
    for key, payloads in carried.items():
        enc, schema, count = topics[key]
        cls = message_class(key)
        assert cls is not None, key
        assert (enc, schema, count) == ("json", f"hsurf.{cls.__name__}", len(payloads)), key
    for must in ("operator/command", "operator/ack", "telemetry/floater/mission",
                 "telemetry/floater/schedule", "sim/truth/agent2", "modem/floater/tx/ping"):
        assert f"hsurf/sim/{must}" in topics, must
    # The map for Foxglove: a LocationFix per node and the scene, under the fleet's prefix too.
    assert topics["hsurf/sim/foxglove/map/agent1"][:2] == ("json", "foxglove.LocationFix")
    assert topics["hsurf/sim/foxglove/map/floater"][2] == len(
        carried["hsurf/sim/sim/truth/floater"])
    assert topics["hsurf/sim/foxglove/scene"][:2] == ("json", "foxglove.SceneUpdate")
    assert all(t.startswith("hsurf/sim/") for t in topics), sorted(topics)


def _messages(path: Path) -> list[tuple[Any, Any, Any]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages())


def test_every_foxglove_message_validates_against_foxglove_s_published_schemas(
        recorded: tuple[Path, dict[str, list[bytes]]]) -> None:
    """The judge: Foxglove's own JSON schemas from the npm package @foxglove/schemas, read from
    the vendored files (not from the recording), with the jsonschema package."""
    path, _ = recorded
    published = {n: json.loads((FOXGLOVE_SCHEMAS / f"{n}.json").read_text())
                 for n in ("LocationFix", "SceneUpdate")}
    validators = {f"foxglove.{n}": Draft202012Validator(sch) for n, sch in published.items()}
    counts: dict[str, int] = defaultdict(int)
    entities: set[str] = set()
    for schema, channel, msg in _messages(path):
        if not schema.name.startswith("foxglove."):
            continue
        assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
        assert json.loads(schema.data) == published[schema.name.removeprefix("foxglove.")]
        d = json.loads(msg.data)
        errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
                  for e in validators[schema.name].iter_errors(d)]
        assert not errors, (channel.topic, errors[:5])
        counts[schema.name] += 1
        if schema.name == "foxglove.SceneUpdate":
            entities |= {e["id"] for e in d["entities"]}
        else:
            assert len(d["position_covariance"]) == 9 and abs(d["latitude"] - 43.7) < 0.01
    assert counts["foxglove.LocationFix"] > 100 and counts["foxglove.SceneUpdate"] > 20, counts
    assert {"boundary", "ring/agent1", "vehicle/agent2", "vehicle/floater"} <= entities


def test_log_times_and_message_times_agree_within_a_second(
        recorded: tuple[Path, dict[str, list[bytes]]]) -> None:
    """Foxglove's timeline (log time) and the times inside the messages (our t, Foxglove's
    timestamps) are one clock: Unix time, the run's epoch (in the file's metadata) plus t."""
    from mcap.reader import make_reader

    path, _ = recorded
    with open(path, "rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    epoch = float(meta["hsurf"]["epoch_unix_s"])
    assert epoch == EPOCH and meta["hsurf"]["fleet"] == "sim"
    worst, n = 0.0, 0
    for schema, channel, msg in _messages(path):
        d = json.loads(msg.data)
        stamps = []
        if "t" in d:
            stamps.append(epoch + float(d["t"]))
        if schema.name == "foxglove.LocationFix":
            stamps.append(d["timestamp"]["sec"] + d["timestamp"]["nsec"] / 1e9)
        if schema.name == "foxglove.SceneUpdate":
            stamps += [e["timestamp"]["sec"] + e["timestamp"]["nsec"] / 1e9 for e in d["entities"]]
        for ts in stamps:
            worst = max(worst, abs(msg.log_time / 1e9 - ts))
            n += 1
        assert EPOCH - 1 <= msg.log_time / 1e9 <= EPOCH + 61, channel.topic  # a 60 s run
    assert n > 1000 and worst < 1.0, (n, worst)


def test_messages_read_back_as_json_that_their_schema_describes(
        recorded: tuple[Path, dict[str, list[bytes]]]) -> None:
    path, _ = recorded
    seen: set[str] = set()
    for schema, channel, msg in _messages(path):
        if channel.message_encoding != "json" or not schema.name.startswith("hsurf."):
            continue
        sch = json.loads(schema.data)
        assert schema.encoding == "jsonschema" and sch["title"] == schema.name
        Draft202012Validator.check_schema(sch)
        errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
                  for e in Draft202012Validator(sch).iter_errors(json.loads(msg.data))]
        assert not errors, (channel.topic, errors[:5])
        seen.add(schema.name)
    assert {"hsurf.ScheduleTelemetry", "hsurf.Mission", "hsurf.OperatorAck",
            "hsurf.OperatorCommand", "hsurf.Truth", "hsurf.RangeEvent"} <= seen


@pytest.mark.parametrize("cls", [c for _, c in KEY_MESSAGES], ids=lambda c: c.__name__)
def test_our_schemas_describe_every_field_with_words_and_type_every_object(cls: Any) -> None:
    sch = json_schema(cls)
    # Words, not the dataclass's signature "PingRequest(dst: str, t: float | None = None, ...)".
    assert not sch["description"].startswith(cls.__name__)
    assert ": float" not in json.dumps(sch) and ": str" not in json.dumps(sch)

    def walk(node: dict[str, Any], where: str) -> None:
        if node.get("type") == "object" or "object" in node.get("type", ()):
            assert "properties" in node or "patternProperties" in node, where  # typed
            for k, sub in {**node.get("properties", {}),
                           **node.get("patternProperties", {})}.items():
                walk(sub, f"{where}.{k}")
        elif where.count("."):
            assert len(node.get("description", "")) > 8 or "enum" in node, where
    walk(sch, sch["title"])
    # Units where the name says one (_m, _s, _rad, ...), and "t" says it is the fleet's time.
    for name, p in sch["properties"].items():
        for suffix, unit in (("_m", "m"), ("_s", "s"), ("_rad", "rad"), ("_mps", "m/s"),
                             ("_deg", "deg"), ("_n", "N"), ("_v", "V")):
            if name.endswith(suffix):
                assert f"{unit}" in p["description"].split(", ")[-1] or f" {unit}" in \
                    p["description"], (cls.__name__, name, p["description"])
    if "t" in sch["properties"]:
        assert "fleet time, s" in sch["properties"]["t"]["description"]


def test_online_and_offline_changes_are_recorded_to_the_end(tmp_path: Path) -> None:
    path = tmp_path / "alive.mcap"
    rec = McapRecorder(InProcessBus(), Keys("sim"), path, epoch=EPOCH)
    key = Keys("sim").alive("agent1")
    rec.record(Keys("sim").sim_truth("agent1"), m.Truth(t=1.0, x=0, y=0, psi=0).encode())
    rec.record_alive(key, True)
    rec.record(Keys("sim").sim_truth("agent1"), m.Truth(t=9.0, x=0, y=0, psi=0).encode())
    rec.record_alive(key, False)
    assert rec.online() == []
    rec.close()
    got = [(r.data["alive"], r.log_time_ns) for r in read_mcap(path) if r.topic == key]
    assert got == [(True, int((EPOCH + 1.0) * 1e9)), (False, int((EPOCH + 9.0) * 1e9))]


def test_replay_puts_back_the_same_bytes_in_the_same_order(
        recorded: tuple[Path, dict[str, list[bytes]]]) -> None:
    path, carried = recorded
    bus = InProcessBus()
    sub = bus.subscribe("hsurf/**")
    n = asyncio.run(replay(bus, path, speed=float("inf")))
    got: dict[str, list[bytes]] = defaultdict(list)
    while (s := sub.get_nowait()) is not None:
        got[s.key].append(s.payload)
    assert n == sum(len(v) for v in carried.values())
    assert dict(got) == carried
    # Joined to a live bus, the keys that act on nodes are left out.
    bus2 = InProcessBus()
    sub2 = bus2.subscribe("hsurf/**")
    asyncio.run(replay(bus2, path, speed=float("inf"), all_keys=False))
    keys2 = set()
    while (s := sub2.get_nowait()) is not None:
        keys2.add(s.key)
    assert "hsurf/sim/operator/command" not in keys2
    assert not any("/tx/" in k or k.endswith("/cmd") for k in keys2)
    assert "hsurf/sim/operator/ack" in keys2


def test_unknown_or_malformed_samples_are_kept_raw() -> None:
    name, d = to_json("hsurf/sim/some/new/key", b"\x81\xa1a\x01")
    assert name == "hsurf.Raw" and from_json("hsurf/sim/some/new/key", name, d) == b"\x81\xa1a\x01"
    name, d = to_json("hsurf/sim/sim/truth/agent1", b"\xc1 garbage")
    assert name == "hsurf.Raw" and from_json("x", name, d) == b"\xc1 garbage"
    assert json_schema(m.RangeEvent)["properties"]["payload"].items() >= {
        "type": "string", "contentEncoding": "base64"}.items()


def test_range_and_error_figure_from_a_recording(
        recorded: tuple[Path, dict[str, list[bytes]]], tmp_path: Path) -> None:
    out = range_error_figure(recorded[0], tmp_path / "fig.png")
    assert out.stat().st_size > 10_000
    assert [r.topic for r in read_mcap(recorded[0], lambda t: t.endswith("/mission"))]


@pytest.mark.parametrize(("argv", "message"), [
    (["monitor", "--listen", "nowhere"], "--listen"),
    (["monitor", "--datum", "95,10"], "--datum"),
    (["monitor", "--fleet", "no/slash"], "--fleet"),
    (["replay", "/nonexistent.mcap"], "no such recording"),
    (["record", "--out", "x.mcap", "--duration", "-1"], "--duration"),
])
def test_operator_commands_refuse_bad_options_with_exit_code_2(
        argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    from hsurf.cli import main

    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_replay_refuses_a_bad_speed(recorded: tuple[Path, dict[str, list[bytes]]],
                                    capsys: pytest.CaptureFixture[str]) -> None:
    from hsurf.cli import main

    assert main(["replay", str(recorded[0]), "--speed", "-2"]) == 2
    assert "--speed" in capsys.readouterr().err


def test_an_unfinished_recording_reads_up_to_its_last_complete_chunk(
        recorded: tuple[Path, dict[str, list[bytes]]], tmp_path: Path) -> None:
    data = recorded[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # the recorder lost power half way
    n = sum(1 for _ in read_mcap(cut))
    assert 0 < n < sum(1 for _ in read_mcap(recorded[0]))


def test_on_hardware_the_floater_s_gps_fix_is_its_location_with_a_covariance(
        tmp_path: Path) -> None:
    """Hardware: no truth, t is Unix time already; the Floater's receiver fix goes to the map
    with a covariance from its HDOP, on Foxglove's schema, at its own time."""
    path = tmp_path / "gps.mcap"
    keys = Keys("f1")
    rec = McapRecorder(InProcessBus(), keys, path)  # no epoch given: t is Unix time
    t = 1_765_000_000.25
    rec.record(keys.floater_gps(), m.GpsFix(t=t, x=0.0, y=0.0, lat=43.71, lon=10.31, hdop=1.2,
                                            course_rad=0.5, source="serial").encode())
    rec.record(keys.floater_gps(), m.GpsFix(t=t + 1, x=1.0, y=0.0, lat=43.71001, lon=10.31,
                                            source="serial").encode())
    rec.close()
    fixes = [r for r in read_mcap(path) if r.topic == keys.foxglove_map("floater")]
    judge = Draft202012Validator(json.loads((FOXGLOVE_SCHEMAS / "LocationFix.json").read_text()))
    assert len(fixes) == 2 and all(not list(judge.iter_errors(f.data)) for f in fixes)
    first, second = (f.data for f in fixes)
    assert first["position_covariance_type"] == 1  # APPROXIMATED, from the HDOP
    assert first["position_covariance"][0] == pytest.approx((1.2 * 2.5) ** 2)
    assert second["position_covariance_type"] == 0  # no HDOP: UNKNOWN
    assert (first["latitude"], first["longitude"]) == (43.71, 10.31)
    assert fixes[0].log_time_ns == first["timestamp"]["sec"] * 10**9 + first["timestamp"]["nsec"]
    assert abs(fixes[0].log_time_ns / 1e9 - t) < 1e-6


def test_a_recorder_behind_a_full_queue_lets_the_loop_run_and_counts_what_it_lost(
        tmp_path: Path) -> None:
    """A run faster than the recorder (lockstep, as fast as the nodes go) keeps its queue
    full: the recorder must still yield between batches (a stop signal waited minutes behind
    it), and what the bus dropped for it is counted and in the file's metadata."""
    from mcap.reader import make_reader

    keys = Keys("sim")

    def burst(bus: InProcessBus, node: str, n: int) -> None:
        for i in range(n):
            bus.put(keys.sim_truth(node), m.Truth(t=i * 0.2, x=0, y=0, psi=0).encode())

    async def main(rec: McapRecorder, bus: InProcessBus, n: int) -> list[int]:
        task = asyncio.create_task(rec.run())
        await asyncio.sleep(0)  # subscribed
        burst(bus, "agent1", n)
        ran_between: list[int] = []

        async def other() -> None:  # e.g. the launcher's signal handler and supervision
            ran_between.append(rec.counts.get(keys.sim_truth("agent1"), 0))

        await asyncio.gather(other(), asyncio.sleep(0.2))
        rec.close()
        await task
        return ran_between

    bus = InProcessBus()
    rec = McapRecorder(bus, keys, tmp_path / "busy.mcap", epoch=EPOCH)
    ran = asyncio.run(main(rec, bus, 3000))
    assert 0 < ran[0] < 3000, ran  # it ran while the burst was being recorded
    assert rec.dropped == 0 and rec.counts[keys.sim_truth("agent1")] == 3000

    bus = InProcessBus()
    rec = McapRecorder(bus, keys, tmp_path / "full.mcap", epoch=EPOCH)
    rec.queue_size = 10
    asyncio.run(main(rec, bus, 100))
    assert rec.dropped == 90
    with open(tmp_path / "full.mcap", "rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    assert meta["hsurf"]["dropped_samples"] == "90"
