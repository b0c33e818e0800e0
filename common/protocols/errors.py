"""The errors and error event shared by the line-based protocol codecs (NMEA, S2C).

Named by whose fault they are, as in h11: :class:`LocalProtocolError` when this host tries to
send something the protocol does not allow (our bug, raised), :class:`RemoteProtocolError` when
the device sent something that is not the protocol (its fault or the line's: stream parsers
never let it escape, they count ``kind`` and report an :class:`ErrorEvent`, and go on).
"""

from __future__ import annotations

from dataclasses import dataclass


class LocalProtocolError(ValueError):
    """This host tried to send something the protocol does not allow (our bug)."""


class RemoteProtocolError(ValueError):
    """The device sent something that is not the protocol; parsers count it and go on."""

    def __init__(self, kind: str, detail: str = "") -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind
        self.detail = detail


@dataclass(frozen=True, slots=True)
class ErrorEvent:
    """A line or frame from the device that was dropped; ``line`` is its raw bytes."""

    kind: str
    line: bytes
    detail: str = ""
