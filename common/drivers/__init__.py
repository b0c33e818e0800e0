"""Drivers: the boundary between the bus and the hardware (serial ports), one small interface each.

=============  =============================  ===========================================
interface      module                         implementations (``kind``)
=============  =============================  ===========================================
modem          :mod:`common.drivers.modem`    ``sim`` (the acoustic channel emulator serves
                                              the node's modem keys itself), ``s2c``
                                              (:mod:`~common.drivers.s2c`), ``micromodem``
                                              (:mod:`~common.drivers.micromodem`)
vehicle link   :mod:`common.drivers.vehicle`  ``sim`` (the emulator's simulated vehicles),
                                              ``serial`` (the ESP32, ``docs/esp32-protocol.md``)
GPS            :mod:`common.drivers.gps`      ``sim`` (the World's Floater position),
                                              ``serial`` (NMEA 0183), ``none``
=============  =============================  ===========================================

Every serial driver is a thin asyncio transport (:mod:`common.drivers.serial_link`: open,
read, write, reconnect with exponential backoff and jitter) around a sans-I/O codec of
:mod:`common.protocols`; the fake devices that the tests and ``hsurf sim --hil`` run on ptys
(:mod:`acoustic_channel_emulator.devices`) use the device halves of the same codecs. Each driver
is a service (``async run()``, ``stop()``) for ONE node, on a :class:`~common.bus.Bus`.

:func:`modem_driver_class` picks a modem driver by kind lazily, as python-can picks its
backends, so that a missing optional dependency fails only when that kind is chosen.
"""

from __future__ import annotations

import importlib
from typing import Any

MODEM_DRIVERS: dict[str, tuple[str, str]] = {
    "s2c": ("common.drivers.s2c", "S2CDriver"),
    "micromodem": ("common.drivers.micromodem", "MicroModemDriver"),
}
MODEM_KINDS = ("sim", *MODEM_DRIVERS)
VEHICLE_KINDS = ("sim", "serial")
GPS_KINDS = ("none", "sim", "serial")


def modem_driver_class(kind: str) -> Any:
    """The serial modem driver class for ``kind`` (``s2c`` or ``micromodem``)."""
    try:
        module, name = MODEM_DRIVERS[kind]
    except KeyError:
        raise ValueError(f"modem driver {kind!r} unknown: allowed {', '.join(MODEM_DRIVERS)}"
                         ) from None
    return getattr(importlib.import_module(module), name)
