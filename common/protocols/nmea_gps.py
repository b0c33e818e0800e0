"""Sans-I/O parser of NMEA 0183 GPS fixes (RMC, GGA) and a local tangent plane.

:class:`GpsParser` turns a receiver's byte stream into :class:`GpsFix` events, one per ``RMC``
or ``GGA`` sentence of any talker (``GP``, ``GN``, ``GL``, ``GA``, ``GB``...). Framing errors
and bad checksums are handled by :mod:`common.protocols.nmea`; this module adds the error kinds
``short_sentence`` and ``bad_field`` (an unparsable time, date, coordinate or number). Other
sentences (``GSV``, ``GSA``, ``VTG``, ``TXT``...) become :class:`UnknownSentence` events counted
in ``unknown`` by address; they are not errors.

Fields
======

* ``RMC``: ``hhmmss.ss,A|V,ddmm.mmmm,N|S,dddmm.mmmm,E|W,knots,course_deg,ddmmyy,magvar,E|W
  [,mode[,navstatus]]``. ``valid`` when the status is ``A`` and the mode (NMEA 2.3+, if present)
  is ``A`` autonomous, ``D`` differential, ``P`` precise, ``R`` RTK or ``F`` float RTK
  (``E`` dead reckoning, ``M`` manual, ``S`` simulator and ``N`` are not valid). Speed over
  ground is converted from knots (1 kn = 1852/3600 m/s), the course over ground from degrees
  true to radians, clockwise from north (our heading convention); both ``None`` when empty.
* ``GGA``: ``hhmmss.ss,lat,N|S,lon,E|W,quality,sats,hdop,alt,M,geoid,M,age,station``.
  ``valid`` when the fix quality is 1 (GPS), 2 (DGPS), 3 (PPS), 4 (RTK) or 5 (float RTK);
  0 (none), 6 (dead reckoning), 7 (manual) and 8 (simulation) are not valid.
* Latitude ``ddmm.mmmm`` and longitude ``dddmm.mmmm`` become signed decimal degrees
  (``4807.038,N`` = 48 + 7.038 / 60 = 48.1173). Empty position fields give ``None``.
* ``t_utc`` is Unix time (seconds). RMC carries the date; GGA only the time of day, so a GGA's
  ``t_utc`` uses the date of the last RMC (crossing midnight correctly) and is ``None`` until
  an RMC with a date has been seen. ``time_of_day_s`` is always the sentence's own time.

Local tangent plane
===================

:class:`LocalTangentPlane` maps WGS84 latitude/longitude (at the ellipsoid surface, height 0)
to x north / y east metres on the plane tangent to the ellipsoid at the datum, through
geocentric (ECEF) coordinates, and back. The transformation itself is exact to floating-point
rounding (better than 1 mm round trip). x/y are plane coordinates: a point at surface distance
d lies at plane distance d - d^3 / (6 R^2), about 0.03 mm short at 2 km and 3 cm at 20 km, so
within the H-SURF working area (2 km modem range) x/y are metres on the sea surface for every
purpose. The Earth's curvature drop (d^2 / 2R, 0.31 m at 2 km) is in the discarded up
component, not in x/y. One arc-minute of latitude is one nautical mile (1852 m) to within
0.5 %: 1842.9 m at the equator, 1853.2 m at 48 deg, 1861.6 m at the poles.
"""

from __future__ import annotations

import calendar
import math
import re
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

from common.protocols.nmea import (
    ErrorEvent,
    LocalProtocolError,
    RemoteProtocolError,
    Sentence,
    SentenceReader,
)

__all__ = [
    "KNOT_MPS",
    "WGS84_A",
    "WGS84_F",
    "ErrorEvent",
    "GpsFix",
    "GpsParser",
    "LocalProtocolError",
    "LocalTangentPlane",
    "RemoteProtocolError",
    "UnknownSentence",
    "meridian_radius_m",
    "parse_gga",
    "parse_rmc",
    "prime_vertical_radius_m",
]

KNOT_MPS = 1852.0 / 3600.0
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

_VALID_RMC_MODES = frozenset("ADPRF")
_VALID_GGA_QUALITY = frozenset((1, 2, 3, 4, 5))
_DAY_S = 86400.0


@dataclass(frozen=True, slots=True)
class GpsFix:
    """One RMC or GGA sentence. Degrees for ``lat``/``lon``; SI otherwise.

    ``x``/``y`` (north/east metres) only when the parser has a :class:`LocalTangentPlane` and
    the sentence a position. Fields the sentence does not carry are ``None``.
    """

    sentence: str  # "RMC" or "GGA"
    talker: str
    t_utc: float | None
    time_of_day_s: float | None
    lat: float | None
    lon: float | None
    valid: bool
    x: float | None = None
    y: float | None = None
    speed_mps: float | None = None
    course_rad: float | None = None
    quality: int | None = None
    sats: int | None = None
    hdop: float | None = None
    altitude_m: float | None = None


@dataclass(frozen=True, slots=True)
class UnknownSentence:
    """A checked sentence this parser does not interpret (counted in ``unknown``)."""

    address: str
    fields: tuple[str, ...]
    line: bytes


Event = GpsFix | UnknownSentence | ErrorEvent

_TIME = re.compile(r"(\d\d)(\d\d)(\d\d(?:\.\d+)?)")
_DATE = re.compile(r"(\d\d)(\d\d)(\d\d)")
_LAT = re.compile(r"(\d\d)(\d\d(?:\.\d*)?)")
_LON = re.compile(r"(\d\d\d)(\d\d(?:\.\d*)?)")
_NUM = re.compile(r"-?(\d+(\.\d*)?|\.\d+)")


def _bad(detail: str) -> RemoteProtocolError:
    return RemoteProtocolError("bad_field", detail)


def _time_of_day(text: str) -> float | None:
    if not text:
        return None
    m = _TIME.fullmatch(text)
    if not m:
        raise _bad(f"time {text!r}")
    h, mi, s = int(m[1]), int(m[2]), float(m[3])
    if h > 23 or mi > 59 or s >= 61.0:
        raise _bad(f"time {text!r} out of range")
    return h * 3600.0 + mi * 60.0 + s


def _date(text: str) -> tuple[int, int, int] | None:
    if not text:
        return None
    m = _DATE.fullmatch(text)
    if not m:
        raise _bad(f"date {text!r}")
    d, mo, yy = int(m[1]), int(m[2]), int(m[3])
    year = 2000 + yy if yy < 80 else 1900 + yy
    if not 1 <= mo <= 12 or not 1 <= d <= calendar.monthrange(year, mo)[1]:
        raise _bad(f"date {text!r} out of range")
    return year, mo, d


def _coord(value: str, hemi: str, pattern: re.Pattern[str], pos: str, neg: str,
           limit: float) -> float | None:
    if not value and not hemi:
        return None
    m = pattern.fullmatch(value)
    if not m or hemi not in (pos, neg):
        raise _bad(f"coordinate {value!r},{hemi!r}")
    deg, minutes = int(m[1]), float(m[2])
    v = deg + minutes / 60.0
    if minutes >= 60.0 or v > limit:
        raise _bad(f"coordinate {value!r},{hemi!r} out of range")
    return -v if hemi == neg else v


def _num(text: str, name: str) -> float | None:
    if not text:
        return None
    if not _NUM.fullmatch(text):
        raise _bad(f"{name} {text!r}")
    return float(text)


def _count(text: str, name: str) -> int | None:
    if not text:
        return None
    if not (text.isascii() and text.isdigit()):
        raise _bad(f"{name} {text!r}")
    return int(text)


def _need(s: Sentence, n: int) -> tuple[str, ...]:
    if len(s.fields) < n:
        raise RemoteProtocolError(
            "short_sentence", f"{s.address} has {len(s.fields)} fields, needs {n}"
        )
    return s.fields


def _unix(date: tuple[int, int, int], tod: float) -> float:
    return calendar.timegm((date[0], date[1], date[2], 0, 0, 0)) + tod


def parse_rmc(s: Sentence) -> tuple[GpsFix, tuple[int, int, int] | None]:
    """An RMC sentence as a fix (without x/y) and its date; raises RemoteProtocolError."""
    f = _need(s, 9)
    tod = _time_of_day(f[0])
    if f[1] not in ("A", "V"):
        raise _bad(f"RMC status {f[1]!r}")
    lat = _coord(f[2], f[3], _LAT, "N", "S", 90.0)
    lon = _coord(f[4], f[5], _LON, "E", "W", 180.0)
    knots = _num(f[6], "speed")
    course = _num(f[7], "course")
    date = _date(f[8])
    mode = f[11] if len(f) > 11 and f[11] else None
    has_position = lat is not None and lon is not None
    valid = f[1] == "A" and (mode is None or mode in _VALID_RMC_MODES) and has_position
    fix = GpsFix(
        sentence="RMC", talker=s.talker,
        t_utc=_unix(date, tod) if date is not None and tod is not None else None,
        time_of_day_s=tod, lat=lat, lon=lon, valid=valid,
        speed_mps=None if knots is None else knots * KNOT_MPS,
        course_rad=None if course is None else math.radians(course) % math.tau,
    )
    return fix, date


def parse_gga(s: Sentence) -> GpsFix:
    """A GGA sentence as a fix (without x/y, ``t_utc`` None); raises RemoteProtocolError."""
    f = _need(s, 9)
    tod = _time_of_day(f[0])
    lat = _coord(f[1], f[2], _LAT, "N", "S", 90.0)
    lon = _coord(f[3], f[4], _LON, "E", "W", 180.0)
    quality = _count(f[5], "quality")
    sats = _count(f[6], "satellites")
    hdop = _num(f[7], "hdop")
    alt = _num(f[8], "altitude")
    valid = quality in _VALID_GGA_QUALITY and lat is not None and lon is not None
    return GpsFix(
        sentence="GGA", talker=s.talker, t_utc=None, time_of_day_s=tod, lat=lat, lon=lon,
        valid=valid, quality=quality, sats=sats, hdop=hdop, altitude_m=alt,
    )


class GpsParser:
    """Receiver bytes in, :class:`GpsFix` / :class:`UnknownSentence` / ErrorEvent out."""

    def __init__(
        self,
        *,
        plane: LocalTangentPlane | None = None,
        max_line: int = 256,
        require_checksum: bool = True,
    ) -> None:
        self.plane = plane
        self.errors: Counter[str] = Counter()
        self.unknown: Counter[str] = Counter()
        self._reader = SentenceReader(
            max_line=max_line, require_checksum=require_checksum, errors=self.errors
        )
        self._date: tuple[int, int, int] | None = None
        self._date_tod: float = 0.0
        self._out: deque[Any] = deque()

    def receive_data(self, data: bytes) -> None:
        self._reader.receive_data(data)
        for item in self._reader.events():
            if isinstance(item, ErrorEvent):
                self._out.append(item)
                continue
            try:
                ev = self._sentence(item)
            except RemoteProtocolError as e:
                self.errors[e.kind] += 1
                self._out.append(ErrorEvent(e.kind, item.raw, e.detail))
                continue
            self._out.append(ev)

    def next_event(self) -> Event | None:
        return self._out.popleft() if self._out else None

    def events(self) -> Iterator[Event]:
        while self._out:
            yield self._out.popleft()

    def _sentence(self, s: Sentence) -> Event:
        if s.type == "RMC" and s.talker != "P":
            fix, date = parse_rmc(s)
            if date is not None and fix.time_of_day_s is not None:
                self._date, self._date_tod = date, fix.time_of_day_s
        elif s.type == "GGA" and s.talker != "P":
            fix = parse_gga(s)
            if self._date is not None and fix.time_of_day_s is not None:
                t = _unix(self._date, fix.time_of_day_s)
                # A GGA just after midnight following an RMC just before it (or vice versa).
                dt = fix.time_of_day_s - self._date_tod
                if dt < -_DAY_S / 2:
                    t += _DAY_S
                elif dt > _DAY_S / 2:
                    t -= _DAY_S
                fix = replace(fix, t_utc=t)
        else:
            self.unknown[s.address] += 1
            return UnknownSentence(s.address, s.fields, s.raw)
        if self.plane is not None and fix.lat is not None and fix.lon is not None:
            x, y = self.plane.to_xy(fix.lat, fix.lon)
            fix = replace(fix, x=x, y=y)
        return fix


# -- local tangent plane ---------------------------------------------------------------------


def prime_vertical_radius_m(lat: float) -> float:
    """WGS84 radius of curvature in the prime vertical, N(lat), lat in degrees."""
    s = math.sin(math.radians(lat))
    return WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)


def meridian_radius_m(lat: float) -> float:
    """WGS84 meridional radius of curvature, M(lat), lat in degrees."""
    s = math.sin(math.radians(lat))
    return WGS84_A * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s * s) ** 1.5


def _ecef(lat: float, lon: float, h: float = 0.0) -> tuple[float, float, float]:
    phi, lam = math.radians(lat), math.radians(lon)
    n = prime_vertical_radius_m(lat)
    cp = math.cos(phi)
    return ((n + h) * cp * math.cos(lam), (n + h) * cp * math.sin(lam),
            (n * (1.0 - WGS84_E2) + h) * math.sin(phi))


def _geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF to (lat deg, lon deg, h m); fixed-point iteration, sub-mm near the surface."""
    p = math.hypot(x, y)
    lon = math.atan2(y, x)
    phi = math.atan2(z, p * (1.0 - WGS84_E2))
    h = 0.0
    for _ in range(8):
        s = math.sin(phi)
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
        h = p / math.cos(phi) - n if abs(phi) < math.radians(89.0) else z / s - n * (1 - WGS84_E2)
        phi = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    return math.degrees(phi), math.degrees(lon), h


class LocalTangentPlane:
    """x north / y east metres on the WGS84 tangent plane at (``lat0``, ``lon0``), degrees.

    See the module docstring for the accuracy. Not meant for use within 1 deg of a pole.
    """

    def __init__(self, lat0: float, lon0: float) -> None:
        usable = math.isfinite(lat0) and math.isfinite(lon0) and abs(lat0) <= 89.0
        if not usable or abs(lon0) > 180.0:
            raise ValueError(f"datum ({lat0}, {lon0}) is not a usable latitude/longitude")
        self.lat0 = lat0
        self.lon0 = lon0
        self._o = _ecef(lat0, lon0)
        phi, lam = math.radians(lat0), math.radians(lon0)
        sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
        self._east = (-sl, cl, 0.0)
        self._north = (-sp * cl, -sp * sl, cp)
        self._up = (cp * cl, cp * sl, sp)

    def __repr__(self) -> str:
        return f"LocalTangentPlane({self.lat0!r}, {self.lon0!r})"

    def to_xy(self, lat: float, lon: float) -> tuple[float, float]:
        """(x north, y east) in metres of a point on the ellipsoid surface."""
        e, n, _u = self._enu(lat, lon)
        return n, e

    def _enu(self, lat: float, lon: float) -> tuple[float, float, float]:
        px, py, pz = _ecef(lat, lon)
        d = (px - self._o[0], py - self._o[1], pz - self._o[2])
        return (
            sum(a * b for a, b in zip(self._east, d, strict=True)),
            sum(a * b for a, b in zip(self._north, d, strict=True)),
            sum(a * b for a, b in zip(self._up, d, strict=True)),
        )

    def to_latlon(self, x: float, y: float) -> tuple[float, float]:
        """(lat, lon) in degrees of the surface point whose plane coordinates are (x, y)."""
        r = WGS84_A
        u = -(x * x + y * y) / (2.0 * r)  # the surface drops below the plane
        lat = lon = 0.0
        for _ in range(6):
            px = self._o[0] + self._east[0] * y + self._north[0] * x + self._up[0] * u
            py = self._o[1] + self._east[1] * y + self._north[1] * x + self._up[1] * u
            pz = self._o[2] + self._east[2] * y + self._north[2] * x + self._up[2] * u
            lat, lon, h = _geodetic(px, py, pz)
            if abs(h) < 1e-6:
                break
            u -= h
        return lat, lon
