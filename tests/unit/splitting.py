"""Shared by the protocol codec tests: feed a byte stream in chunks, and check that splitting it
at every offset (and byte by byte) gives the same events and counters as feeding it whole."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def feed(make: Callable[[], Any], chunks: list[bytes], extra: str = "unknown"
         ) -> tuple[list[Any], Any, Any]:
    """(events, ``errors``, the parser's ``extra`` counter) after feeding ``chunks``."""
    p = make()
    out: list[Any] = []
    for c in chunks:
        p.receive_data(c)
        out.extend(p.events())
    return out, p.errors, getattr(p, extra)


def assert_split_invariant(make: Callable[[], Any], stream: bytes, extra: str = "unknown"
                           ) -> list[Any]:
    """Whole, split at every offset, and byte by byte: the same events and counters."""
    whole = feed(make, [stream], extra)
    for k in range(len(stream) + 1):
        assert feed(make, [stream[:k], stream[k:]], extra) == whole, f"split at {k}"
    assert feed(make, [bytes([b]) for b in stream], extra) == whole
    return whole[0]
