"""The thin asyncio transport of every serial driver: open, read, write, and reconnect.

:class:`SerialLink` opens ``url`` with pyserial-asyncio (a device path such as ``/dev/ttyUSB0``
or a pty, or ``socket://HOST:PORT`` for a device served over TCP, as the emulated devices are
in containers), hands every chunk of bytes read to ``on_data`` and, when the port disappears
(a USB adapter unplugged, the far end of a pty closed, a TCP peer gone), reports it and
reopens the same ``url`` after a delay from :class:`Backoff`: exponential, capped, with
jitter, reset after a successful open. pyserial's ``loop://`` has no file descriptor and does
not work with the asyncio serial transport; use a pty or ``socket://``.

Reports go to ``on_state(state, reason)``: ``("error", "port lost: ...")`` when an open port
fails, ``("error", "reconnecting")`` for every failed attempt to reopen (with the delay before the
next), ``("connected", "")`` after every successful open. The drivers turn them into their
status keys.

The backoff delays are real (wall-clock) seconds, whatever the simulation's time scale: they
are about the hardware, not the simulated world.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("hsurf.drivers")


@dataclass
class Backoff:
    """Delays ``initial_s * factor**n``, capped at ``max_s``, each scaled by a random factor in
    ``[1 - jitter, 1 + jitter]`` (so that many drivers do not retry in lockstep)."""

    initial_s: float = 0.1
    max_s: float = 5.0
    factor: float = 2.0
    jitter: float = 0.25
    rng: random.Random | None = None

    def __post_init__(self) -> None:
        if not 0 < self.initial_s <= self.max_s or self.factor < 1 or not 0 <= self.jitter < 1:
            raise ValueError(f"backoff {self!r}: need 0 < initial_s <= max_s, factor >= 1, "
                             "0 <= jitter < 1")
        self._n = 0
        self._rng = self.rng or random.Random()

    def next(self) -> float:
        base = min(self.max_s, self.initial_s * self.factor ** self._n)
        self._n += 1
        return base * (1.0 + self.jitter * (2.0 * self._rng.random() - 1.0))

    def reset(self) -> None:
        self._n = 0

    @property
    def attempts(self) -> int:
        return self._n


class SerialLink:
    """One serial port, kept open: ``await run()`` until :meth:`stop`.

    ``on_connect()`` is called after each open (drivers send their set-up commands there),
    ``on_data(bytes)`` for every chunk read, ``on_state(state, reason)`` as described in the
    module docstring. :meth:`write` drops the bytes (returns False) while the port is closed.
    """

    def __init__(
        self,
        url: str,
        baudrate: int,
        *,
        on_data: Callable[[bytes], None],
        on_state: Callable[[str, str], None],
        on_connect: Callable[[], None] | None = None,
        backoff: Backoff | None = None,
        name: str = "serial",
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.name = name
        self.backoff = backoff or Backoff()
        self._on_data = on_data
        self._on_state = on_state
        self._on_connect = on_connect
        self._writer: asyncio.StreamWriter | None = None
        self._stopped = asyncio.Event()
        self.connects = 0
        self.losses = 0
        self.bytes_in = 0
        self.bytes_out = 0

    @property
    def connected(self) -> bool:
        return self._writer is not None

    def write(self, data: bytes) -> bool:
        w = self._writer
        if w is None or w.is_closing():
            return False
        w.write(data)
        self.bytes_out += len(data)
        return True

    async def drain(self, timeout_s: float = 1.0) -> None:
        w = self._writer
        if w is not None and not w.is_closing():
            with contextlib.suppress(Exception):
                await asyncio.wait_for(w.drain(), timeout_s)

    def stop(self) -> None:
        self._stopped.set()

    def reopen(self) -> None:
        """Close the open port; :meth:`run` reports it lost and opens it again (a driver whose
        device has gone silent)."""
        w = self._writer
        if w is not None:
            w.close()

    async def _open(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        import serial_asyncio  # pyserial-asyncio; imported here so that sim-only nodes need none

        return await serial_asyncio.open_serial_connection(url=self.url, baudrate=self.baudrate)

    async def _wait_stop(self, delay_s: float) -> bool:
        """Sleep ``delay_s`` wall seconds; True if stopped meanwhile."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._stopped.wait(), delay_s)
        return self._stopped.is_set()

    async def run(self) -> None:
        first = True
        while not self._stopped.is_set():
            try:
                reader, writer = await asyncio.wait_for(self._open(), 5.0)
            except Exception as e:
                delay = self.backoff.next()
                if first or self.backoff.attempts <= 3 or self.backoff.attempts % 20 == 0:
                    log.warning("%s: cannot open %s (%s); retry in %.2f s", self.name, self.url,
                                e, delay)
                self._on_state("error", "reconnecting")
                if await self._wait_stop(delay):
                    return
                continue
            first = False
            self.backoff.reset()
            self.connects += 1
            self._writer = writer
            log.info("%s: connected to %s", self.name, self.url)
            self._on_state("connected", "")
            if self._on_connect is not None:
                self._on_connect()
            reason = await self._pump(reader)
            self._writer = None
            with contextlib.suppress(Exception):
                writer.close()
            if self._stopped.is_set():
                return
            self.losses += 1
            log.warning("%s: port %s lost (%s)", self.name, self.url, reason)
            self._on_state("error", f"port lost: {reason}")
            if await self._wait_stop(self.backoff.next()):
                return

    async def _pump(self, reader: asyncio.StreamReader) -> str:
        stop = asyncio.ensure_future(self._stopped.wait())
        try:
            while True:
                read = asyncio.ensure_future(reader.read(4096))
                done, _ = await asyncio.wait({read, stop}, return_when=asyncio.FIRST_COMPLETED)
                if read not in done:
                    read.cancel()
                    with contextlib.suppress(BaseException):
                        await read
                    return "stopped"
                try:
                    data = read.result()
                except Exception as e:
                    return f"{type(e).__name__}: {e}"
                if not data:
                    return "end of file"
                self.bytes_in += len(data)
                self._on_data(data)
        finally:
            stop.cancel()
