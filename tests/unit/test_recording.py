"""MCAP recording of every bus sample, read back with the ``mcap`` package, and replay."""

from __future__ import annotations

import asyncio
import json
from collections import defaultdict
from pathlib import Path

import pytest

from common import messages as m
from common.bus import InProcessBus
from common.clock import VirtualClock, VirtualTimeLoop
from common.config import load
from common.keys import Keys
from hsurf.recording import (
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
from hsurf.simulation import Swarm


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[bytes]]]:
    """A 60 s virtual run of 2 agents with one operator command, recorded; and what the bus
    carried, per key, as an independent subscriber saw it."""
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    cfg = load(None, {"agents": 2, "duration_s": 60})
    loop = VirtualTimeLoop()
    clock = VirtualClock(loop)
    bus = InProcessBus()
    swarm = Swarm.build(cfg, bus, clock)
    keys = Keys(cfg.fleet)
    rec = McapRecorder(bus, keys, path, chunk_bytes=16 * 1024)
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
    # The map for Foxglove: a LocationFix per node and the scene.
    assert topics["/map/agent1"][:2] == ("protobuf", "foxglove.LocationFix")
    assert topics["/map/floater"][2] == len(carried["hsurf/sim/sim/truth/floater"])
    assert topics["/scene"][:2] == ("protobuf", "foxglove.SceneUpdate")


def test_messages_read_back_as_json_that_their_schema_describes(
        recorded: tuple[Path, dict[str, list[bytes]]]) -> None:
    path, _ = recorded
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            sch = json.loads(schema.data)
            assert schema.encoding == "jsonschema" and sch["title"] == schema.name
            d = json.loads(msg.data)
            assert set(sch["required"]) <= set(d), channel.topic
            types = {"number": (int, float), "integer": int, "string": str, "boolean": bool,
                     "object": dict, "array": list}
            for k, v in d.items():
                want = sch["properties"][k].get("type")
                if want is not None and v is not None:
                    assert isinstance(v, types[want]), (channel.topic, k, v)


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
    assert json_schema(m.RangeEvent)["properties"]["payload"] == {
        "type": "string", "contentEncoding": "base64"}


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
