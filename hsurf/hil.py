"""``hsurf sim --hil``: the whole swarm with the real serial drivers against emulated devices.

The processes are those of ``hsurf sim`` with two changes:

* the emulator runs ``--devices SPEC.json``: instead of serving the modem and vehicle keys it
  serves every node's modem as an emulated S2C or Micro-Modem device, every agent's ESP32 and the
  Floater's GPS, each on a pty (``OUT/dev/<node>-modem``, ``<node>-esp32``, ``floater-gps``),
  backed by the same channel model and World
  (:class:`acoustic_channel_emulator.devices.DeviceServer`);
* the Floater and every agent run ``--config OUT/hil/<node>.toml``, the deployment configuration
  of a real node (``docs/deploy.md``) whose ports are those ptys: their modem, vehicle-link and
  GPS drivers are the real serial drivers, exactly as on hardware.

Everything else (the clock, the router, the credentials, the recorded truth and the metrics) is
``hsurf sim``'s, so the two runs of one scenario can be compared (``docs/benchmarks.md``).

One scenario change, :func:`modem_scenario`: with Micro-Modems the channel's Doppler resolution
is at least the one the modem prints in ``$CACST`` (0.1 m/s), so that the emulated modems, the
driver and the agents' noise model (``agent/range_rate.py``, ``RateNoise``) all hold what the
real modem gives, the status reply's mini-packet has its airtime (``status_airtime_s``) and a
reception reaches the host after the modem's decoding and serial lines (``rx_latency_s``,
``rx_latency_per_byte_s``); ``hsurf run`` of the returned scenario (its ``[channel]`` overrides
as ``--set``) is the same scenario in one process.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from acoustic_channel_emulator.channel import get_profile
from acoustic_channel_emulator.devices import MicroModemModemDevice
from common.config import ScenarioConfig
from common.drivers.micromodem import MicroModemDriver
from common.keys import FLOATER, agent_node
from common.protocols import micromodem as mm
from hsurf.deploy import MODEM_BROADCAST, to_toml

HIL_MODEMS = tuple(MODEM_BROADCAST)
GPS_DATUM = (43.7, 10.4)
HIL_BAUDRATE = 19200  # the emulated modems' and the drivers' serial line


def modem_scenario(cfg: ScenarioConfig, modem: str) -> ScenarioConfig:
    """``cfg`` as the modems of ``--hil-modem modem`` run it, so that ``hsurf run`` of the
    returned scenario models the same modem. For Micro-Modems:

    * the Doppler resolution is at least the 0.1 m/s the modem prints in ``$CACST``
      (:data:`common.protocols.micromodem.DOPPLER_RESOLUTION_MPS`; the Doppler off: unchanged);
    * ``status_airtime_s`` is its mini-packet's airtime (the profile's ping airtime): the agent's
      status follows the ping answer as a 13-bit mini-packet (``common/drivers/micromodem.py``),
      which the in-process channel then charges as well;
    * ``rx_latency_s`` / ``rx_latency_per_byte_s``: a received packet reaches the host after the
      modem's decoding and its ``$CACYC``, ``$CARXD`` and ``$CACST`` lines at 19200 baud
      (:meth:`~acoustic_channel_emulator.devices.MicroModemModemDevice.rx_latency`), as it does
      over the serial drivers;
    * ``tx_latency_s`` / ``tx_latency_per_byte_s`` / ``ping_latency_s``: a packet starts in the
      water after the host's lines to its modem and the modem's requests for them
      (:meth:`~acoustic_channel_emulator.devices.MicroModemModemDevice.tx_latency`: a 64-byte
      broadcast 0.115 s after its request at 19200 baud, a ping 8 ms);
    * ``status_gap_s`` / ``status_rx_latency_s``: the status mini-packet leaves after the
      pinged host read ``$CAMPA``, waited ``MicroModemDriver.status_write_margin_s`` and wrote
      ``$CCMUC``, and reaches the pinger's host after ``$CARXP`` and ``$CAMUA``
      (:meth:`~acoustic_channel_emulator.devices.MicroModemModemDevice.status_lines`);
    * ``scheduler.poll_every``: the Floater polls agents' whole status as it does on
      Micro-Modems (``MicroModemDriver.status_poll_every``, 10 cycles), which the in-process
      emulator serves too; the HIL Floater's configuration says the same (:func:`prepare`).

    Other modems, and fields already set coarser or longer (or polls already set), are left as
    they are."""
    if modem != "micromodem":
        return cfg
    p = get_profile(cfg.profile, **cfg.channel)
    channel = dict(cfg.channel)
    if p.doppler and p.doppler_resolution_mps < mm.DOPPLER_RESOLUTION_MPS:
        channel["doppler_resolution_mps"] = mm.DOPPLER_RESOLUTION_MPS
    if p.status_airtime_s < p.ping_airtime_s:
        channel["status_airtime_s"] = p.ping_airtime_s
    fixed, per_byte = MicroModemModemDevice.rx_latency(HIL_BAUDRATE)
    if p.rx_latency_s < fixed:
        channel["rx_latency_s"] = round(fixed, 6)
        channel["rx_latency_per_byte_s"] = round(per_byte, 6)
    fixed, per_byte, ping = MicroModemModemDevice.tx_latency(HIL_BAUDRATE)
    if p.tx_latency_s < fixed:
        channel["tx_latency_s"] = round(fixed, 6)
        channel["tx_latency_per_byte_s"] = round(per_byte, 6)
    if p.ping_latency_s < ping:
        channel["ping_latency_s"] = round(ping, 6)
    before, after = MicroModemModemDevice.status_lines(HIL_BAUDRATE)
    gap = before + MicroModemDriver.status_write_margin_s
    if p.status_gap_s < gap:
        channel["status_gap_s"] = round(gap, 6)
    if p.status_rx_latency_s < after:
        channel["status_rx_latency_s"] = round(after, 6)
    out = cfg if channel == cfg.channel else dataclasses.replace(cfg, channel=channel)
    if not cfg.scheduler.poll_every:
        out = dataclasses.replace(out, scheduler=dataclasses.replace(
            cfg.scheduler, poll_every=MicroModemDriver.status_poll_every))
    return out


def addresses(cfg: ScenarioConfig) -> dict[str, int]:
    """Modem addresses of the simulated swarm: the Floater 1, agent N N + 1."""
    return {FLOATER: 1, **{agent_node(i): i + 1 for i in range(1, cfg.agents + 1)}}


def prepare(cfg: ScenarioConfig, out: Path, listen: str, modem: str) -> dict[str, list[str]]:
    """Write the device spec and every node's config; return the extra arguments per process."""
    if modem not in HIL_MODEMS:
        raise ValueError(f"--hil-modem {modem!r}: allowed {', '.join(HIL_MODEMS)}")
    from hsurf.launcher import connect_endpoint

    profile = get_profile(cfg.profile, **cfg.channel)
    dev, conf = out / "dev", out / "hil"
    dev.mkdir(parents=True, exist_ok=True)
    conf.mkdir(parents=True, exist_ok=True)
    book = addresses(cfg)
    nodes = list(book)
    devices: list[dict[str, Any]] = []
    for n in nodes:
        devices.append({"node": n, "kind": modem, "path": str(dev / f"{n}-modem")})
        devices.append({"node": n, "kind": "gps" if n == FLOATER else "esp32",
                        "path": str(dev / (f"{n}-gps" if n == FLOATER else f"{n}-esp32"))})
    spec = {"addresses": book, "devices": devices, "gps_datum": list(GPS_DATUM),
            "gps_rate_hz": 1.0}
    (conf / "devices.json").write_text(json.dumps(spec, indent=1) + "\n")
    args: dict[str, list[str]] = {"emulator": ["--devices", str(conf / "devices.json")]}
    for n in nodes:
        agent = n != FLOATER
        d: dict[str, Any] = {
            "node": {"kind": "agent" if agent else "floater", "fleet": cfg.fleet,
                     "agents": cfg.agents, **({"id": int(n[5:])} if agent else {})},
            "router": {"connect": [connect_endpoint(listen)]},
            "modem": {"driver": modem, "port": str(dev / f"{n}-modem"),
                      "baudrate": HIL_BAUDRATE, "sound_speed_mps": profile.sound_speed_mps,
                      "ping_timeout_s": profile.ping_timeout_s,
                      "airtime_s": profile.data_airtime_s,
                      "airtime_per_byte_s": profile.data_airtime_per_byte_s,
                      "reply_airtime_s": profile.ping_airtime_s,
                      "doppler": profile.doppler, "addresses": book,
                      **({} if agent else {"status_poll_every": cfg.scheduler.poll_every})},
            "reconnect": {"initial_s": 0.05, "max_s": 1.0},
        }
        if agent:
            d["vehicle"] = {"driver": "serial", "port": str(dev / f"{n}-esp32"),
                            "baudrate": 115200, "state_rate_hz": cfg.vehicle.state_rate_hz}
        else:
            d["gps"] = {"driver": "serial", "port": str(dev / f"{n}-gps"), "baudrate": 9600,
                        "datum": list(GPS_DATUM)}
        path = conf / f"{n}.toml"
        path.write_text(f"# hsurf sim --hil: {n} on emulated devices\n" + to_toml(d))
        args[n] = ["--config", str(path)]
    return args
