"""Tests of the NMEA GPS parser and the local tangent plane (common.protocols.nmea_gps)."""

from __future__ import annotations

import calendar
import itertools
import math
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from splitting import assert_split_invariant, feed

from common.protocols.nmea import checksum, decode_sentence
from common.protocols.nmea_gps import (
    KNOT_MPS,
    ErrorEvent,
    GpsFix,
    GpsParser,
    LocalTangentPlane,
    UnknownSentence,
)

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

GGA = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n"
RMC = b"$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A\r\n"

# WGS84, written out here so that the hand computations do not lean on the module.
A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)


def with_cs(body: str) -> bytes:
    cs = 0
    for ch in body:
        cs ^= ord(ch)
    return f"${body}*{cs:02X}\r\n".encode()




def only_fix(p: GpsParser) -> GpsFix:
    (ev,) = p.events()
    assert isinstance(ev, GpsFix), ev
    return ev


# -- the classic sentences -----------------------------------------------------------------------


def test_the_classic_gga_checksum_by_hand() -> None:
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    # Pairs of equal characters cancel in an XOR. By hand: G P G G A -> G ^ P ^ A =
    # 0x47 ^ 0x50 ^ 0x41 = 0x56; the 14 commas cancel; field by field the XORs are
    # 123519 0D, 4807.038 1E, N 4E, 01131.000 2C, E 45, 1 31, 08 08, 0.9 27, 545.4 2E, M 4D,
    # 46.9 15, M 4D; together 0x11; and 0x56 ^ 0x11 = 0x47.
    assert body.count(",") == 14
    per_field = {"123519": 0x0D, "4807.038": 0x1E, "N": 0x4E, "01131.000": 0x2C, "E": 0x45,
                 "1": 0x31, "08": 0x08, "0.9": 0x27, "545.4": 0x2E, "M": 0x4D, "46.9": 0x15}
    for text, want in per_field.items():
        assert checksum(text) == want, text
    rest = 0
    for text in body.split(",")[1:]:
        rest ^= per_field.get(text, 0)
    assert rest == 0x11
    assert 0x47 ^ 0x50 ^ 0x41 == 0x56
    assert 0x56 ^ rest == 0x47
    assert checksum(body) == 0x47
    assert decode_sentence(GGA.rstrip()).address == "GPGGA"


def test_the_classic_gga_decodes() -> None:
    p = GpsParser()
    p.receive_data(GGA)
    fix = only_fix(p)
    assert fix.sentence == "GGA" and fix.talker == "GP"
    assert fix.time_of_day_s == 12 * 3600 + 35 * 60 + 19
    assert fix.lat == pytest.approx(48 + 7.038 / 60, abs=1e-12)
    assert fix.lon == pytest.approx(11 + 31.000 / 60, abs=1e-12)
    assert (fix.quality, fix.sats, fix.hdop, fix.altitude_m) == (1, 8, 0.9, 545.4)
    assert fix.valid
    assert fix.t_utc is None  # no date has been seen yet
    assert fix.x is None and fix.y is None  # no tangent plane
    assert fix.speed_mps is None and fix.course_rad is None


def test_the_classic_rmc_decodes() -> None:
    p = GpsParser()
    p.receive_data(RMC)
    fix = only_fix(p)
    assert fix.sentence == "RMC" and fix.valid
    assert fix.t_utc == calendar.timegm((1994, 3, 23, 12, 35, 19))
    assert fix.speed_mps == pytest.approx(22.4 * 1852 / 3600)
    assert fix.course_rad == pytest.approx(math.radians(84.4))
    assert fix.quality is None and fix.sats is None


def test_gga_takes_the_date_of_the_last_rmc() -> None:
    p = GpsParser()
    p.receive_data(RMC + GGA)
    rmc, gga = p.events()
    assert isinstance(gga, GpsFix) and isinstance(rmc, GpsFix)
    assert gga.t_utc == rmc.t_utc


def test_gga_just_after_midnight_takes_the_next_day() -> None:
    p = GpsParser()
    p.receive_data(with_cs("GNRMC,235959.50,A,0100.000,S,00200.000,W,0.0,,311299,,,A"))
    p.receive_data(with_cs("GNGGA,000000.50,0100.000,S,00200.000,W,2,12,0.6,1.0,M,,M,,"))
    rmc, gga = p.events()
    assert isinstance(rmc, GpsFix) and isinstance(gga, GpsFix)
    assert rmc.t_utc == calendar.timegm((1999, 12, 31, 23, 59, 59)) + 0.5
    assert gga.t_utc == calendar.timegm((2000, 1, 1, 0, 0, 0)) + 0.5
    assert gga.lat == pytest.approx(-1 - 0 / 60) and gga.lon == pytest.approx(-2.0)
    assert rmc.course_rad is None and rmc.speed_mps == 0.0


@pytest.mark.parametrize(
    ("body", "valid"),
    [
        ("GPRMC,120000,A,4807.038,N,01131.000,E,0.0,0.0,010124,,,A", True),
        ("GPRMC,120000,A,4807.038,N,01131.000,E,0.0,0.0,010124,,,D", True),
        ("GPRMC,120000,A,4807.038,N,01131.000,E,0.0,0.0,010124,,,N", False),
        ("GPRMC,120000,A,4807.038,N,01131.000,E,0.0,0.0,010124,,,E", False),
        ("GPRMC,120000,V,4807.038,N,01131.000,E,0.0,0.0,010124,,,A", False),
        ("GPRMC,120000,V,,,,,,,010124,,,N", False),
        ("GPGGA,120000,4807.038,N,01131.000,E,0,00,99.9,,M,,M,,", False),
        ("GPGGA,120000,4807.038,N,01131.000,E,4,12,0.5,1.0,M,,M,,", True),
        ("GPGGA,120000,4807.038,N,01131.000,E,6,05,2.0,1.0,M,,M,,", False),
        ("GPGGA,120000,,,,,0,00,,,M,,M,,", False),
    ],
)
def test_fix_validity(body: str, valid: bool) -> None:
    p = GpsParser()
    p.receive_data(with_cs(body))
    assert only_fix(p).valid is valid


def test_an_invalid_rmc_without_position_gives_none() -> None:
    p = GpsParser(plane=LocalTangentPlane(48.0, 11.0))
    p.receive_data(with_cs("GPRMC,120000,V,,,,,,,010124,,,N"))
    fix = only_fix(p)
    assert (fix.lat, fix.lon, fix.x, fix.y, fix.speed_mps) == (None, None, None, None, None)


# -- errors and unknown sentences ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("bad", "kind"),
    [
        (GGA.replace(b"*47", b"*48"), "bad_checksum"),
        (GGA.replace(b"4807.038", b"4807.039"), "bad_checksum"),
        (GGA[:40], "truncated"),  # cut off: the next '$' starts a new sentence
        (b"\xb5\x62\x01\x07binary UBX\r\n", "garbage"),
        (with_cs("GPGGA,123519,4861.000,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (with_cs("GPGGA,123519,9100.000,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (with_cs("GPGGA,123519,4807.038,X,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (with_cs("GPGGA,123519,4807.038,N,1131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (with_cs("GPGGA,256199,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "bad_field"),
        (with_cs("GPGGA,123519,4807.038,N,01131.000,E,one,08,0.9,545.4,M,,M,,"), "bad_field"),
        (with_cs("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,320394,,"), "bad_field"),
        (with_cs("GPRMC,123519,Q,4807.038,N,01131.000,E,022.4,084.4,230394,,"), "bad_field"),
        (with_cs("GPRMC,123519,A,4807.038,N"), "short_sentence"),
        (with_cs("GPGGA,123519,4807.038,N,01131.000,E,1"), "short_sentence"),
    ],
)
def test_each_error_is_counted_and_parsing_goes_on(bad: bytes, kind: str) -> None:
    stream = GGA + bad + GGA
    events = assert_split_invariant(GpsParser, stream)
    assert [e.kind for e in events if isinstance(e, ErrorEvent)] == [kind]
    assert isinstance(events[0], GpsFix) and events[0] == events[-1]
    p = GpsParser()
    p.receive_data(stream)
    assert p.errors == Counter({kind: 1})


def test_other_sentences_are_unknown_not_errors() -> None:
    gsv = with_cs("GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00")
    vtg = with_cs("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K")
    p = GpsParser()
    p.receive_data(gsv + vtg + gsv)
    assert [type(e) for e in p.events()] == [UnknownSentence] * 3
    assert p.unknown == Counter(GPGSV=2, GPVTG=1)
    assert not p.errors


def test_checksumless_sentences_only_when_allowed() -> None:
    line = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,\r\n"
    strict, lax = GpsParser(), GpsParser(require_checksum=False)
    strict.receive_data(line)
    lax.receive_data(line)
    assert strict.errors == Counter(missing_checksum=1)
    assert isinstance(only_fix(lax), GpsFix)


# -- the local tangent plane ---------------------------------------------------------------------


def meridian_radius(lat_deg: float) -> float:
    s = math.sin(math.radians(lat_deg))
    return A * (1 - E2) / (1 - E2 * s * s) ** 1.5


def normal_radius(lat_deg: float) -> float:
    s = math.sin(math.radians(lat_deg))
    return A / math.sqrt(1 - E2 * s * s)


def test_one_arc_minute_of_latitude_is_a_nautical_mile() -> None:
    lat0, lon0 = 48.1173, 11.516667
    plane = LocalTangentPlane(lat0, lon0)
    x, y = plane.to_xy(lat0 + 1 / 60, lon0)
    # Hand computation: arc = M(mid latitude) * 1' in radians = 1853.21 m at 48 deg; the plane
    # coordinate is shorter than the arc by d^3 / (6 R^2) = 0.03 mm.
    arc = meridian_radius(lat0 + 1 / 120) * math.radians(1 / 60)
    assert x == pytest.approx(arc, abs=0.01)
    assert x == pytest.approx(1852.0, rel=0.005)
    assert abs(y) < 1e-6


def test_one_arc_minute_at_the_equator() -> None:
    plane = LocalTangentPlane(0.0, 0.0)
    x, _y = plane.to_xy(1 / 60, 0.0)
    assert x == pytest.approx(1842.90, abs=0.01)  # M(0) = a (1 - e^2) = 6335439 m
    _x, y = plane.to_xy(0.0, 1 / 60)
    assert y == pytest.approx(A * math.radians(1 / 60), abs=0.01)  # 1855.32 m


def test_one_arc_minute_of_longitude_shrinks_with_cos_latitude() -> None:
    lat0 = 48.1173
    plane = LocalTangentPlane(lat0, 11.5)
    x, y = plane.to_xy(lat0, 11.5 + 1 / 60)
    expected = normal_radius(lat0) * math.cos(math.radians(lat0)) * math.radians(1 / 60)
    assert y == pytest.approx(expected, abs=0.01)  # 1241.3 m
    assert 0 < x < 0.2  # the parallel curves north of the tangent plane's east axis


def test_the_datum_is_the_origin_and_directions_are_north_east() -> None:
    plane = LocalTangentPlane(-33.9, 18.4)
    assert plane.to_xy(-33.9, 18.4) == pytest.approx((0.0, 0.0), abs=1e-9)
    x, y = plane.to_xy(-33.89, 18.41)
    assert x > 0 and y > 0
    x, y = plane.to_xy(-33.91, 18.39)
    assert x < 0 and y < 0


@settings(max_examples=200, deadline=None)
@given(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-70, 70), st.floats(-179, 179))
def test_plane_round_trip(x: float, y: float, lat0: float, lon0: float) -> None:
    plane = LocalTangentPlane(lat0, lon0)
    lat, lon = plane.to_latlon(x, y)
    x2, y2 = plane.to_xy(lat, lon)
    assert x2 == pytest.approx(x, abs=1e-6) and y2 == pytest.approx(y, abs=1e-6)


def test_bad_datums_are_refused() -> None:
    for lat0, lon0 in ((91.0, 0.0), (89.5, 0.0), (0.0, 181.0), (math.nan, 0.0)):
        with pytest.raises(ValueError):
            LocalTangentPlane(lat0, lon0)


def test_the_parser_fills_x_y_with_a_plane() -> None:
    lat0, lon0 = 48 + 7.038 / 60, 11 + 31.0 / 60
    p = GpsParser(plane=LocalTangentPlane(lat0, lon0))
    p.receive_data(GGA + with_cs("GPGGA,123520,4808.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"))
    first, second = p.events()
    assert isinstance(first, GpsFix) and isinstance(second, GpsFix)
    assert first.x == pytest.approx(0.0, abs=1e-6) and first.y == pytest.approx(0.0, abs=1e-6)
    assert second.x == pytest.approx(1853.2, abs=0.1) and abs(second.y or 0.0) < 1e-6


def test_knot() -> None:
    assert abs(KNOT_MPS - 0.514444) < 1e-6


# -- properties ---------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes_never_raise(data: bytes) -> None:
    p = GpsParser(plane=LocalTangentPlane(48.0, 11.0))
    p.receive_data(data)
    p.receive_data(b"\r\n" + GGA)
    events = list(p.events())
    assert isinstance(events[-1], GpsFix) and events[-1].valid
    assert sum(isinstance(e, ErrorEvent) for e in events) == sum(p.errors.values())


@FUZZ
@given(st.text(alphabet="0123456789.,NSEWAV-", max_size=80))
def test_random_fields_in_a_well_checked_sentence_never_raise(fields: str) -> None:
    p = GpsParser()
    p.receive_data(with_cs("GPRMC," + fields) + with_cs("GNGGA," + fields))
    assert len(list(p.events())) == 2


_PIECES = st.sampled_from([GGA, RMC, GGA[:30], b"\xff\x00junk", b"\r\n", b"$", b"\n",
                           with_cs("GPGSV,1,1,00"), GGA.replace(b"*47", b"*00")])


@FUZZ
@given(st.lists(_PIECES, max_size=12), st.lists(st.integers(0, 2000), max_size=6))
def test_events_do_not_depend_on_how_the_stream_is_split(pieces: list[bytes],
                                                         cuts: list[int]) -> None:
    stream = b"".join(pieces)
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    assert feed(GpsParser, chunks) == feed(GpsParser, [stream])
