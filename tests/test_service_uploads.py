"""Batch-upload parsing: telemetry CSV/JSON (incl. a real DJI XMP export), timestamps, zips."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import pytest

from service.api.uploads import (
    UploadedFile,
    expand_archives,
    name_timestamp,
    parse_telemetry,
    parse_timestamp,
    split_telemetry,
)
from service.errors import InvalidImageError, InvalidParameterError, PayloadTooLargeError
from service.trajectory import Observation, assemble
from tiles.geodesy import haversine_m

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_timestamps() -> None:
    assert parse_timestamp("2024-01-02T03:04:05Z") == parse_timestamp("2024-01-02 03:04:05")
    assert parse_timestamp("1700000000") == 1_700_000_000.0
    assert parse_timestamp(1_700_000_000_500) == pytest.approx(1_700_000_000.5)
    assert parse_timestamp("20220602143532") == parse_timestamp("2022-06-02T14:35:32+00:00")
    assert name_timestamp("DJI_20220602143532_0191_T.JPG") == parse_timestamp("20220602143532")
    assert name_timestamp("frame_001.png") is None
    with pytest.raises(InvalidParameterError, match="cannot parse"):
        parse_timestamp("yesterday")


def test_json_and_csv_telemetry() -> None:
    rows = parse_telemetry("t.json", json.dumps({"frames": [
        {"file": "a.png", "time": 10, "latitude": 1.5, "longitude": 2.5, "yaw": 30}]}).encode())
    assert rows["a.png"].prior == {"lat": 1.5, "lon": 2.5, "heading_deg": 30.0}
    csv_rows = parse_telemetry("t.csv", b"filename,timestamp,lat,lon\nsub/b.png,5,,\n")
    assert csv_rows["b.png"].timestamp == 5.0 and csv_rows["b.png"].prior == {}
    for bad, words in ((b"file,lat,lon\na.png,91,0\n", "lat"), (b"file,lat\na.png,1\n", "both"),
                       (b"lat,lon\n1,2\n", "file name"), (b"file\na\na\n", "twice"),
                       (b"[1, 2]", "list of objects"), (b"file,lat,lon\na,x,1\n", "number")):
        with pytest.raises(InvalidParameterError, match=words):
            parse_telemetry("t.csv", bad)


def test_zip_expansion_and_limits() -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("dir/a.png", b"A")
        zf.writestr("__MACOSX/._a.png", b"junk")
        zf.writestr("telemetry.csv", b"file\na.png\n")
    files = expand_archives([UploadedFile("f.zip", buf.getvalue()), UploadedFile("b.png", b"B")],
                            1000, 10)
    frames, tele = split_telemetry(files)
    assert [f.name for f in frames] == ["a.png", "b.png"] and [t.name for t in tele] == [
        "telemetry.csv"]
    with pytest.raises(PayloadTooLargeError):
        expand_archives([UploadedFile("f.zip", buf.getvalue())], 5, 10)
    with pytest.raises(InvalidImageError, match="zip"):
        expand_archives([UploadedFile("g.zip", b"PK\x03\x04garbage")], 1000, 10)


def test_real_dji_telemetry_and_gnss_trajectory() -> None:
    """The H20T flight's XMP export is accepted as telemetry; its GNSS track assembles into a
    smooth, plausible trajectory (no reference imagery of the site exists)."""
    path = SHARED / "uav_thermal" / "h20t_leipzig" / "trajectory_from_xmp.csv"
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    rows = parse_telemetry(path.name, path.read_bytes())
    assert len(rows) == 24
    first = rows["DJI_20220602143532_0191_T.JPG"]
    assert first.prior["lat"] == pytest.approx(51.3661299)
    assert first.prior["altitude_m"] == pytest.approx(71.085)  # the laser range, not the AGL
    assert first.timestamp == parse_timestamp("20220602143532")
    obs = [Observation(r.name, float(r.timestamp or 0), "ok", r.prior["lat"], r.prior["lon"],
                       ((4.0, 0.0), (0.0, 4.0))) for r in rows.values()]
    track = assemble(obs, accel_sigma=1.5)
    assert len(track.points) == 24
    for o, p in zip(sorted(obs, key=lambda o: o.t), track.points, strict=True):
        assert o.lat is not None and o.lon is not None
        assert haversine_m(o.lat, o.lon, p.lat, p.lon) < 6.0
    speeds = [p.speed_mps for p in track.points]
    assert 0.5 < sorted(speeds)[12] < 15.0  # a survey flight, not a jet


def test_camera_tilt_telemetry() -> None:
    """pitch/roll columns, DJI's GimbalPitchDegree (−90° is straight down) as the tilt off
    nadir, and tilts beyond 45° refused."""
    rows = parse_telemetry("t.csv", b"file,pitch_deg,roll_deg\na.png,12,-3\n")
    assert rows["a.png"].prior == {"pitch_deg": 12.0, "roll_deg": -3.0}
    dji = parse_telemetry("t.csv", b"SourceFile,GimbalPitchDegree,GimbalRollDegree\n"
                                   b"b.jpg,-70.0,1.5\n")
    assert dji["b.jpg"].prior == {"pitch_deg": pytest.approx(20.0), "roll_deg": 1.5}
    for bad in (b"file,pitch_deg\na.png,50\n", b"file,pitch_deg,roll_deg\na.png,35,35\n"):
        with pytest.raises(InvalidParameterError, match="off nadir"):
            parse_telemetry("t.csv", bad)
