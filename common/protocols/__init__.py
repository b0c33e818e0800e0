"""Sans-I/O codecs of the serial devices: bytes in, events out; commands in, bytes out.

One module per protocol, none of them doing I/O (no asyncio, serial or Zenoh imports, standard
library only), in the style of h11:

* :mod:`common.protocols.s2c`: EvoLogics S2C acoustic modems (AT command set).
* :mod:`common.protocols.nmea`: NMEA 0183 sentences, checksums and stream framing.
* :mod:`common.protocols.micromodem`: WHOI Micro-Modem (NMEA 0183 interface).
* :mod:`common.protocols.nmea_gps`: GPS fixes (RMC, GGA) and the local tangent plane.
* :mod:`common.protocols.esp32`: the Raspberry Pi <-> ESP32 low-level controller link
  (specified in ``docs/esp32-protocol.md``).

Every stream parser has ``receive_data(data)`` and ``next_event()`` / ``events()``. Garbage from
the device never raises: it becomes an ``ErrorEvent(kind, line, detail)``, is counted in the
parser's ``errors`` counter (``collections.Counter`` keyed by ``kind``), and parsing goes on
with the next line or frame. A command the host should not send raises ``LocalProtocolError``.
The serial drivers are thin asyncio loops around these codecs; the fake devices of the tests
and of the emulator reuse the device-side halves.
"""
