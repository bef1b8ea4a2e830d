"""NMEA 0183 sentence builders and the published position's accuracy (pure functions)."""

from __future__ import annotations

import math
from datetime import UTC, datetime

import pytest

from service.stream import nmea
from service.stream.position import Position, ellipse
from service.trajectory import TrackPoint

T0 = datetime(2024, 5, 1, 10, 0, 0, tzinfo=UTC).timestamp()
COV = ((4.0, 0.0), (0.0, 1.0))
VEL_COV = ((0.01, 0.0), (0.0, 0.01))


def fields(s: str) -> list[str]:
    assert s.startswith("$") and s.endswith("\r\n"), s
    body, cs = s[1:-2].split("*")
    assert cs == nmea.checksum(body)
    assert len(s) <= 82, f"longer than NMEA's 82 characters: {s!r}"
    return body.split(",")


def fix(**kw: object) -> Position:
    base: dict[str, object] = {"frame_id": "f", "t": T0, "lat": 48.1173, "lon": 11.516666667,
                               "source": "fix", "velocity_mps": (3.0, 4.0),
                               "position_cov_m2": COV, "velocity_cov": VEL_COV}
    return Position(**{**base, **kw})  # type: ignore[arg-type]


def test_checksum_of_the_textbook_gga() -> None:
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert nmea.checksum(body) == "47"
    assert nmea.sentence(body) == f"${body}*47\r\n"


@pytest.mark.parametrize(("lat", "text", "hemi"), [
    (48.1173, "4807.03800", "N"), (-3.75, "0345.00000", "S"), (0.0, "0000.00000", "N"),
    (-1e-12, "0000.00000", "N"),  # rounds to zero: no "south of the equator by nothing"
    (10.99999999999, "1100.00000", "N"),  # 59.999999… minutes carry into the degrees
    (-89.999999, "8959.99994", "S"), (90.0, "9000.00000", "N"), (-90.0, "9000.00000", "S"),
])
def test_latitude_ddmm_mmmmm(lat: float, text: str, hemi: str) -> None:
    assert nmea.latitude(lat) == (text, hemi)


@pytest.mark.parametrize(("lon", "text", "hemi"), [
    (11.516666667, "01131.00000", "E"), (-49.89, "04953.40000", "W"),
    (180.0, "18000.00000", "E"), (-180.0, "18000.00000", "W"),
    (190.0, "17000.00000", "W"), (-0.5, "00030.00000", "W"), (359.5, "00030.00000", "W"),
])
def test_longitude_dddmm_mmmmm_wrapped(lon: float, text: str, hemi: str) -> None:
    assert nmea.longitude(lon) == (text, hemi)


def test_out_of_range_coordinates_raise() -> None:
    with pytest.raises(ValueError, match="latitude"):
        nmea.latitude(90.5)
    with pytest.raises(ValueError, match="longitude"):
        nmea.longitude(math.nan)


def test_coordinates_resolve_a_millionth_of_a_degree() -> None:
    for lat in (-3.7512345, 47.000001, 0.999999):
        text, hemi = nmea.latitude(lat)
        back = (int(text[:2]) + float(text[2:]) / 60) * (1 if hemi == "N" else -1)
        assert abs(back - lat) < 2e-7


def test_utc_time_and_date_round_together_over_midnight() -> None:
    assert nmea.utc_time(T0 + 0.126) == "100000.13"
    assert nmea.utc_date(T0) == "010524"
    before_midnight = datetime(2024, 12, 31, 23, 59, 59, tzinfo=UTC).timestamp() + 0.996
    assert nmea.utc_time(before_midnight) == "000000.00"
    assert nmea.utc_date(before_midnight) == "010125"


def test_gga_of_a_fix_has_quality_1_and_no_altitude() -> None:
    f = fields(nmea.gga(fix()))
    assert f[:7] == ["GPGGA", "100000.00", "4807.03800", "N", "01131.00000", "E", "1"]
    assert f[7:] == ["", "", "", "", "", "", "", ""]  # no satellites, DOP, altitude, DGPS


def test_gga_carries_an_altitude_when_given() -> None:
    f = fields(nmea.gga(fix(alt_msl_m=545.44, alt_sigma_m=3.0)))
    assert f[9:11] == ["545.4", "M"]
    g = fields(nmea.gst(fix(alt_msl_m=545.44, alt_sigma_m=3.0)))
    assert g[8] == "3.00"


@pytest.mark.parametrize(("source", "quality", "status", "mode"), [
    ("fix", "1", "A", "A"), ("odometry", "6", "V", "E"), ("predicted", "6", "V", "E"),
    ("prior", "6", "V", "E")])
def test_fix_quality_follows_what_placed_the_position(source: str, quality: str, status: str,
                                                      mode: str) -> None:
    p = fix(source=source)
    assert fields(nmea.gga(p))[6] == quality
    rmc = fields(nmea.rmc(p))
    assert (rmc[2], rmc[12]) == (status, mode)
    assert rmc[3:7] == ["4807.03800", "N", "01131.00000", "E"]  # the estimate is still given
    assert fields(nmea.vtg(p))[9] == mode


def test_no_position_is_quality_0_with_empty_fields() -> None:
    p = Position("f", T0)
    gga = fields(nmea.gga(p))
    assert gga[1] == "100000.00" and gga[2:7] == ["", "", "", "", "0"]
    rmc = fields(nmea.rmc(p))
    assert rmc[2] == "V" and rmc[3:9] == ["", "", "", "", "", ""] and rmc[9] == "010524"
    assert rmc[12] == "N"
    vtg = fields(nmea.vtg(p))
    assert vtg[1] == vtg[5] == vtg[7] == "" and vtg[9] == "N"
    gst = fields(nmea.gst(p))
    assert gst[1] == "100000.00" and gst[2:] == ["", "", "", "", "", "", ""]


def test_speed_in_knots_and_kmh_and_course_from_the_velocity() -> None:
    p = fix(velocity_mps=(3.0, 4.0))  # 5 m/s towards 36.87°
    rmc = fields(nmea.rmc(p))
    assert rmc[7] == "9.72" and rmc[8] == "36.9"
    vtg = fields(nmea.vtg(p))
    assert vtg[1:9] == ["36.9", "T", "", "M", "9.72", "N", "18.00", "K"]
    west = fields(nmea.rmc(fix(velocity_mps=(-10.0, 0.0))))
    assert west[7] == "19.44" and west[8] == "270.0"


def test_course_is_empty_when_the_speed_is_noise() -> None:
    slow = fields(nmea.rmc(fix(velocity_mps=(0.1, 0.1))))
    assert slow[7] == "0.27" and slow[8] == ""
    noisy = fields(nmea.rmc(fix(velocity_mps=(3.0, 4.0), velocity_cov=((9.0, 0), (0, 9.0)))))
    assert noisy[7] == "9.72" and noisy[8] == ""  # 5 m/s ± 3 m/s: no course
    assert fields(nmea.vtg(fix(velocity_mps=None)))[1:9] == ["", "T", "", "M", "", "N", "",
                                                            "K"]


def test_gst_is_the_error_ellipse_and_the_sigmas_in_metres() -> None:
    g = fields(nmea.gst(fix(position_cov_m2=((4.0, 0.0), (0.0, 1.0)))))
    assert g == ["GPGST", "100000.00", "", "2.00", "1.00", "90.0", "1.00", "2.00", ""]


@pytest.mark.parametrize(("cov", "major", "minor", "orient"), [
    (((4.0, 0.0), (0.0, 1.0)), 2.0, 1.0, 90.0),  # long east–west
    (((1.0, 0.0), (0.0, 9.0)), 3.0, 1.0, 0.0),  # long north–south
    (((2.5, 1.5), (1.5, 2.5)), 2.0, 1.0, 45.0),  # long north-east
    (((2.5, -1.5), (-1.5, 2.5)), 2.0, 1.0, 135.0),  # long north-west
    (((1.0, 0.0), (0.0, 1.0)), 1.0, 1.0, 90.0),  # a circle: any orientation, this one
])
def test_ellipse_axes_and_orientation_from_north(cov: tuple[tuple[float, float], ...],
                                                 major: float, minor: float,
                                                 orient: float) -> None:
    e = ellipse(cov)  # type: ignore[arg-type]
    assert e.major_m == pytest.approx(major) and e.minor_m == pytest.approx(minor)
    assert e.orientation_deg == pytest.approx(orient)
    assert e.sigma_east_m == pytest.approx(math.sqrt(cov[0][0]))
    assert e.sigma_north_m == pytest.approx(math.sqrt(cov[1][1]))


def test_an_epoch_is_gga_rmc_vtg_gst_and_each_line_checks() -> None:
    out = nmea.sentences(fix(lat=-33.8688, lon=151.2093))
    assert [fields(s)[0] for s in out] == ["GPGGA", "GPRMC", "GPVTG", "GPGST"]
    assert fields(out[0])[2:6] == ["3352.12800", "S", "15112.55800", "E"]


def test_position_of_a_track_point() -> None:
    point = TrackPoint("f7", T0, -3.75, -49.89, (1.0, -2.0), ((2.0, 0.5), (0.5, 3.0)),
                       ((0.04, 0.0), (0.0, 0.09)), True, False, "fix")
    p = Position.of_point(point)
    assert (p.frame_id, p.t, p.lat, p.lon, p.quality) == ("f7", T0, -3.75, -49.89, "fix")
    assert p.speed_mps == pytest.approx(math.sqrt(5))
    assert p.course_deg == pytest.approx(math.degrees(math.atan2(1.0, -2.0)))
    assert p.sigma_m == pytest.approx(point.sigma_m)
    assert p.speed_sigma_mps == pytest.approx(0.3)
    assert p.alt_msl_m is None
    assert Position.of_point(TrackPoint("g", T0, 1, 2, (0, 0), COV, VEL_COV, False, False,
                                        "predicted")).quality == "estimated"
