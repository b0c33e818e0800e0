"""Fuzzing of every decoder that takes outside bytes, and of every service's inputs (hypothesis).

The number of examples per decoder is ``HSURF_FUZZ_EXAMPLES`` (default 300; the swarm test runs
a tenth of it, each example a whole swarm under virtual time). ``benchmarks/fuzz.py`` runs the
same tests with a large number and reports the figures of ``docs/reliability.md``.

What is checked: a decoder raises only its own documented error (a ``ValueError`` subclass) and
a stream codec raises nothing at all (it turns bad bytes into error events); a service that gets
any payload on any key it subscribes to counts it and goes on: no exception escapes it.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
from typing import Any

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import acoustic
from common import messages as m
from common.clock import VirtualClock, run_on
from common.config import load
from common.keys import Keys
from common.protocols import esp32, micromodem, nmea, nmea_gps, s2c
from hsurf.simulation import Swarm, in_process

N = int(os.environ.get("HSURF_FUZZ_EXAMPLES", "300"))
FUZZ = settings(max_examples=N, deadline=None, derandomize=True,
                suppress_health_check=list(HealthCheck))
SWARM = settings(max_examples=max(3, N // 30), deadline=None, derandomize=True,
                 suppress_health_check=list(HealthCheck))

TRIED: dict[str, int] = {}  # examples tried per decoder, for benchmarks/fuzz.py


def _tried(name: str) -> None:
    TRIED[name] = TRIED.get(name, 0) + 1


# -- strategies ----------------------------------------------------------------------------------

SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12), st.binary(max_size=70),
)
VALUES = st.recursive(SCALARS, lambda c: st.lists(c, max_size=4) | st.dictionaries(
    st.text(max_size=6), c, max_size=4), max_leaves=12)

ACOUSTIC = st.one_of(
    st.binary(max_size=80),
    st.tuples(st.sampled_from([0x11, 0x21, 0x31, 0x41, 0x01, 0x12]), st.binary(max_size=66)).map(
        lambda p: bytes([p[0]]) + p[1]),
)


def _fields(cls: type[m.Message]) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def message_payload(cls: type[m.Message]) -> st.SearchStrategy[bytes]:
    """Raw bytes, any MessagePack value, or a map of the class's own fields with wild values."""
    names = _fields(cls)
    value = st.one_of(VALUES, ACOUSTIC)
    near = st.dictionaries(st.sampled_from([*names, "zz"]), value, max_size=len(names) + 1)
    return st.one_of(st.binary(max_size=100), VALUES.map(msgpack.packb),
                     near.map(msgpack.packb))


MESSAGES = [c for c in vars(m).values() if isinstance(c, type) and issubclass(c, m.Message)
            and c is not m.Message]


# -- decoders ------------------------------------------------------------------------------------

@FUZZ
@given(ACOUSTIC)
def test_acoustic_codec_raises_only_its_error(data: bytes) -> None:
    _tried("acoustic.decode")
    try:
        pkt = acoustic.decode(data)
    except acoustic.AcousticCodecError:
        return
    # Whatever decodes re-encodes to the same bytes (the codec is canonical).
    enc = acoustic.encode_status(pkt) if isinstance(pkt, acoustic.StatusReply) else (
        acoustic.encode_broadcast(pkt))
    assert enc == data


@FUZZ
@given(st.sampled_from(MESSAGES), st.data())
def test_every_bus_message_raises_only_message_error(cls: type[m.Message], data: Any) -> None:
    _tried("messages.decode")
    payload = data.draw(message_payload(cls))
    with contextlib.suppress(m.MessageError):
        m.decode(cls, payload, "fuzz")


CHUNKS = st.lists(st.one_of(
    st.binary(max_size=40),
    st.sampled_from([b"\r\n", b"\n", b"\x00", b"$GPRMC,", b"$GPGGA,", b"*", b"RECVIM,",
                     b"RECV,", b"SENDEND,", b"DELIVEREDIM,", b"$CAMPR,", b"$CARXD,", b"$CAREV,",
                     b"$CAERR,", b"$CACYC,", b"AT*SENDIM,", b"+++AT", b",", b"9" * 30]),
), max_size=30)


def _drain(codec: Any) -> int:
    n = 0
    while codec.next_event() is not None:
        n += 1
    return n


@FUZZ
@given(CHUNKS)
def test_stream_codecs_never_raise(chunks: list[bytes]) -> None:
    codecs = {
        "s2c.S2CCodec": s2c.S2CCodec(), "s2c.S2CDevice": s2c.S2CDevice(),
        "micromodem.MicroModemParser": micromodem.MicroModemParser(),
        "micromodem.MicroModemDevice": micromodem.MicroModemDevice(),
        "esp32.HostCodec": esp32.HostCodec(), "esp32.DeviceCodec": esp32.DeviceCodec(),
        "nmea_gps.GpsParser": nmea_gps.GpsParser(plane=nmea_gps.LocalTangentPlane(43.7, 10.4)),
    }
    for name, codec in codecs.items():
        _tried(name)
        for c in chunks:
            codec.receive_data(c)
            _drain(codec)
        codec.receive_data(b"\r\n\x00")
        _drain(codec)


@FUZZ
@given(st.binary(max_size=120))
def test_frame_and_sentence_decoders_raise_only_their_errors(line: bytes) -> None:
    _tried("esp32.decode_frame")
    with contextlib.suppress(esp32.RemoteProtocolError):
        esp32.decode_frame(line)
    _tried("nmea.decode_sentence")
    try:
        s = nmea.decode_sentence(line, require_checksum=False)
    except nmea.RemoteProtocolError:
        return
    for parse in (nmea_gps.parse_rmc, nmea_gps.parse_gga):
        with contextlib.suppress(ValueError):  # nmea.RemoteProtocolError and its kin
            parse(s)


# -- services ------------------------------------------------------------------------------------

def _input_keys(k: Keys) -> dict[str, type[m.Message] | None]:
    """Every key a service of the swarm subscribes to, with the message it expects there."""
    keys: dict[str, type[m.Message] | None] = {
        k.modem_rx("agent1", "broadcast"): m.BroadcastEvent,
        k.vehicle_state("agent1"): m.VehicleState,
        k.modem_rx("floater", "range"): m.RangeEvent,
        k.modem_status("floater"): m.ModemStatus,
        k.operator_command(): m.OperatorCommand,
        k.modem_tx("agent1", "ping"): m.PingRequest,
        k.modem_tx("floater", "unicast"): m.UnicastRequest,
        k.modem_tx("floater", "broadcast"): m.BroadcastRequest,
        k.modem_tx("agent2", "reply"): m.ReplyPayload,
        k.modem_tx("agent9", "ping"): m.PingRequest,  # a node that is not in the simulation
        k.vehicle_cmd("agent2"): m.VehicleCommand,
        k.vehicle_cmd("agent7"): m.VehicleCommand,
        k.sim_fault(): None,
        k.sim_truth("agent1"): m.Truth,  # the recorder's
    }
    return keys


def _injections(k: Keys) -> st.SearchStrategy[list[tuple[float, str, bytes]]]:
    keys = _input_keys(k)
    one = st.sampled_from(sorted(keys)).flatmap(lambda key: st.tuples(
        st.floats(1.0, 55.0), st.just(key),
        message_payload(keys[key]) if keys[key] is not None else VALUES.map(msgpack.packb)))
    return st.lists(one, min_size=1, max_size=60)


@SWARM
@given(_injections(Keys("sim")))
def test_no_exception_escapes_any_service(inj: list[tuple[float, str, bytes]]) -> None:
    _tried("swarm services")
    cfg = load(None, {"agents": 2, "duration_s": 60, "output.figure": False})
    loop, bus = in_process()  # the default order, that of hsurf run and hsurf sim
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock)
    from hsurf.monitor.view import FleetView

    view = FleetView(cfg.fleet)
    mon = bus.subscribe(Keys(cfg.fleet).fleet_all())

    async def inject() -> None:
        for t, key, payload in sorted(inj, key=lambda x: x[0]):
            await clock.sleep_until(t)
            bus.put(key, payload)

    async def main() -> None:
        task = asyncio.create_task(inject())
        await swarm.run(cfg.duration_s)  # re-raises the exception of any service task
        await asyncio.wait_for(task, 5.0)

    run_on(loop, main())
    while (s := mon.get_nowait()) is not None:
        view.on_sample(s.key, s.payload, 0.0)  # the dashboard's decoder, on everything
    mon.close()
    assert swarm.floater.ranges > 10  # and the swarm kept working
