"""``hsurf sim --hil``'s scenario: what the emulated modems can report."""

from __future__ import annotations

import pytest

from acoustic_channel_emulator.channel import get_profile
from acoustic_channel_emulator.devices import MicroModemModemDevice
from common.config import load
from common.protocols import micromodem as mm
from hsurf.hil import modem_scenario
from hsurf.simulation import rate_noise


def test_micromodems_report_doppler_to_a_tenth_and_the_agents_know_it() -> None:
    cfg = load(None, {"profile": "pool", "range_rate": "doppler"})
    assert get_profile("pool").doppler_resolution_mps == 0.01
    hil = modem_scenario(cfg, "micromodem")
    # The channel, hence the emulated modems, and the agents' noise model: both 0.1 m/s.
    assert get_profile(hil.profile, **hil.channel).doppler_resolution_mps == \
        mm.DOPPLER_RESOLUTION_MPS
    assert rate_noise(hil).doppler_resolution_mps == mm.DOPPLER_RESOLUTION_MPS
    # The status mini-packet's airtime is charged in one process too.
    assert get_profile(hil.profile, **hil.channel).status_airtime_s == 0.15
    # A reception reaches the host after the modem's decoding and serial lines.
    fixed, per_byte = MicroModemModemDevice.rx_latency(19200)
    assert hil.channel["rx_latency_s"] == round(fixed, 6)
    assert hil.channel["rx_latency_per_byte_s"] == round(per_byte, 6)
    assert 0.25 < fixed < 0.35 and per_byte == pytest.approx(2 * 10 / 19200)
    # A packet leaves after the host's lines to its modem (tests/drivers: as the driver's).
    fixed, per_byte, ping = MicroModemModemDevice.tx_latency(19200)
    assert (hil.channel["tx_latency_s"], hil.channel["ping_latency_s"]) == (
        round(fixed, 6), round(ping, 6))
    assert 0.04 < fixed < 0.06 and 0.005 < ping < 0.01
    # The Floater polls agents' whole status as on Micro-Modems.
    assert hil.scheduler.poll_every == 10
    # The same scenario as `hsurf run` with those fields as --set.
    assert hil == load(None, {"profile": "pool", "range_rate": "doppler",
                              "scheduler.poll_every": 10,
                              **{f"channel.{k}": v for k, v in hil.channel.items()}})


def test_other_modems_and_coarser_or_no_doppler_are_left_as_they_are() -> None:
    pool = load(None, {"profile": "pool"})
    assert modem_scenario(pool, "s2c") is pool
    coarse = load(None, {"profile": "pool", "channel.doppler_resolution_mps": 0.2,
                         "channel.status_airtime_s": 0.3, "channel.rx_latency_s": 0.5,
                         "channel.tx_latency_s": 0.1, "channel.ping_latency_s": 0.01,
                         "channel.status_gap_s": 0.05, "channel.status_rx_latency_s": 0.02,
                         "scheduler.poll_every": 3})
    assert modem_scenario(coarse, "micromodem") is coarse
    paper = load(None, {})  # Doppler off, pings of no airtime: only the serial lines
    assert set(modem_scenario(paper, "micromodem").channel) == {
        "rx_latency_s", "rx_latency_per_byte_s", "tx_latency_s", "tx_latency_per_byte_s",
        "ping_latency_s", "status_gap_s", "status_rx_latency_s"}
