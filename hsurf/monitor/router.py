"""Opening the operators' Zenoh session: wait for the Floater's router, with backoff, and say so.

An operator often starts ``hsurf monitor`` (or ``hsurf record``) before the Floater's router is
up: the Floater is still booting, or ``hsurf sim`` was started in the background a moment ago.
:func:`open_when_up` retries with exponential backoff and jitter (0.25 s doubling to 5 s) while
nothing listens at any endpoint, printing one line per retry, until ``wait_s`` (``None``: until
stopped). A router that is up but refuses the session (wrong password, TLS) is an error after a
second try: waiting would not change it. A ``--zenoh-config`` file that does not exist yet
(``hsurf sim`` writes its credentials as it starts) is waited for the same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import socket
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common.config import ConfigError

BACKOFF_START_S = 0.25
BACKOFF_MAX_S = 5.0


class RouterUnreachable(ConnectionError):
    """No router listened at any endpoint within the wait."""


def _listening(endpoint: str, timeout_s: float = 1.0) -> bool:
    """Something accepts TCP connections at a ``tcp/`` or ``tls/`` endpoint (other kinds: we
    cannot tell, so assume yes and let Zenoh's own error stand)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return True
    host, _, port = rest.split("?", 1)[0].split("#", 1)[0].rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout_s):
            return True
    except (OSError, ValueError):
        return False


async def _pause(delay: float, stop: asyncio.Event | None) -> bool:
    """Sleep ``delay`` (a retry's backoff) unless ``stop`` is set first; True if stopped."""
    if stop is None:
        await asyncio.sleep(delay)
        return False
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), delay)
    return stop.is_set()


def reader(path: str | None) -> Callable[[], dict[str, Any]]:
    """A function that reads a ``--zenoh-config`` file afresh (``{}`` without one)."""
    def read() -> dict[str, Any]:
        if not path:
            return {}
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError("--zenoh-config", path, f"unreadable JSON ({e})") from e
        if not isinstance(d, dict):
            raise ConfigError("--zenoh-config", path,
                              "expected a JSON map of config paths to values")
        return d
    return read


def _backoff(delay: float) -> float:
    return min(BACKOFF_MAX_S, delay * 2) * random.uniform(0.8, 1.0)


async def load_zenoh_config(path: str | None, *, who: str, wait_s: float | None,
                            stop: asyncio.Event | None = None,
                            say: Callable[[str], None] = print) -> dict[str, Any] | None:
    """The JSON map of a ``--zenoh-config`` file, waiting for it to appear; None if stopped."""
    if not path:
        return {}
    p = Path(path)
    loop = asyncio.get_running_loop()
    end = None if wait_s is None else loop.time() + wait_s
    delay = BACKOFF_START_S
    while not p.exists():
        if end is not None and loop.time() + delay > end:
            raise ConfigError("--zenoh-config", path, f"no such file (waited {wait_s:g} s)")
        say(f"{who}: waiting for {path} to appear (hsurf sim writes it as it starts); "
            f"next look in {delay:.1f} s")
        if await _pause(delay, stop):
            return None
        delay = _backoff(delay)
    return reader(path)()


async def open_when_up(connect: Sequence[str],
                       config_json: dict[str, Any] | Callable[[], dict[str, Any]] | None, *,
                       who: str, wait_s: float | None, stop: asyncio.Event | None = None,
                       say: Callable[[str], None] = print) -> Any:
    """A client :class:`~common.zenoh_bus.ZenohBus` to the router at ``connect``, retrying while
    no router is up (at most ``wait_s``, None: until ``stop``); None if stopped first.
    ``config_json`` may be a function, called before every try: a credential file re-read
    (``hsurf sim`` rewrites its credentials when it starts again in the same folder)."""
    from common.zenoh_bus import ZenohBus

    loop = asyncio.get_running_loop()
    end = None if wait_s is None else loop.time() + wait_s
    delay = BACKOFF_START_S
    where = ", ".join(connect)
    waited = refused = False
    while True:
        try:
            conf = config_json() if callable(config_json) else config_json
            bus = await ZenohBus.open(mode="client", connect=list(connect), config_json=conf)
        except Exception as e:
            up = await asyncio.to_thread(lambda: any(_listening(ep) for ep in connect))
            if up and refused:  # a router answers but will not have us, twice: not a matter of time
                raise ConnectionError(f"the router at {where} refused the session "
                                      f"(credentials or TLS settings?): {e}") from e
            refused = up
            if up:
                continue  # it may have come up just now: try again at once
            if end is not None and loop.time() + delay > end:
                raise RouterUnreachable(f"no router at {where} after {wait_s:g} s: {e}") from e
            say(f"{who}: waiting for the router at {where} (not up yet); retrying in "
                f"{delay:.1f} s")
            waited = True
            if await _pause(delay, stop):
                return None
            delay = _backoff(delay)
            continue
        if waited:
            say(f"{who}: connected to the router at {where}")
        return bus


__all__ = ["RouterUnreachable", "load_zenoh_config", "open_when_up", "reader"]
