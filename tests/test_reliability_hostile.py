"""Hostile input (docs/RELIABILITY.md §2): every malformed, oversized or malicious request is
answered with a 4xx ``application/problem+json`` whose detail names the problem, in bounded
time and memory, and a refused batch upload writes nothing (no flight, no job).

A small synthetic GeoTIFF reference indexed with SIFT, FastAPI's TestClient (no network).
"""

from __future__ import annotations

import contextlib
import io
import sqlite3
import struct
import time
import tracemalloc
import zipfile
import zlib
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import quote

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.settings import Settings
from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.geodesy import map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.raster import open_reference

FW, FH = 256, 208
MAX_UPLOAD = 2 << 20
MAX_BATCH = 8 << 20
SECONDS = 5.0  # every hostile request is answered within this


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("hostile")
    tif = utm_geotiff(tmp / "ref.tif", height=640, width=800, gsd_m=0.5, nodata_corner=False,
                      seed=7)
    report = build_index(tif, tmp / "cache", SiftExtractor(),
                         IndexSettings(tile_px=256, overlap_px=32))
    with open_reference(tif) as reader:
        pixels = reader.read_bounds(reader.frame.bounds).pixels
    f = report.manifest.grid.frame
    lon, lat = map_to_lonlat(parse_crs(f.crs), f.west + 400 * f.gsd_m, f.north - 320 * f.gsd_m)
    grey = cv2.cvtColor(np.ascontiguousarray(pixels[320 - FH // 2:320 + FH // 2,
                                                    400 - FW // 2:400 + FW // 2]),
                        cv2.COLOR_RGB2GRAY)
    return {"cache": tmp / "cache", "grey": grey, "form": {"lat": str(lat), "lon": str(lon)}}


@pytest.fixture(scope="module")
def client(world: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[TestClient]:
    db = tmp_path_factory.mktemp("hostile-db") / "db.sqlite"
    settings = Settings(caches=(world["cache"],), db=db, model="sift",
                        max_upload_bytes=MAX_UPLOAD, max_batch_bytes=MAX_BATCH,
                        max_batch_frames=50)
    with TestClient(create_app(settings, extractor=SiftExtractor())) as c:
        yield c


def png(world: dict[str, Any]) -> bytes:
    ok, buf = cv2.imencode(".png", world["grey"])
    assert ok
    return buf.tobytes()


def timed(call: Callable[[], Any]) -> Any:
    t0 = time.perf_counter()
    r = call()
    elapsed = time.perf_counter() - t0
    assert elapsed < SECONDS, f"{elapsed:.1f} s to answer"
    return r


def is_problem(r: Any, status: int | None, *words: str) -> dict[str, Any]:
    """A 4xx problem+json (``status`` exactly, when given) whose detail has every word."""
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:500])
    if status is not None:
        assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body: dict[str, Any] = r.json()
    assert body["status"] == r.status_code and body["title"] and body["type"]
    for w in words:
        assert w.lower() in body["detail"].lower(), body["detail"][:500]
    assert len(body["detail"]) < 2000  # hostile values are quoted shortened, not echoed
    return body


def localize(client: TestClient, world: dict[str, Any], data: bytes, name: str = "f.png",
             **fields: str) -> Any:
    return timed(lambda: client.post("/localize", data={**world["form"], **fields},
                                     files={"frame": (name, data, "application/octet-stream")}))


def written(client: TestClient) -> tuple[int, int, int]:
    """(flights, jobs, fixes) rows in the service database."""
    db = client.app.state.ctx.settings.db  # type: ignore[attr-defined]
    with contextlib.closing(sqlite3.connect(db)) as con:
        return tuple(con.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]  # type: ignore[return-value]
                     for t in ("flights", "jobs", "fixes"))


def upload(client: TestClient, world: dict[str, Any], files: list[tuple[str, Any]],
           flight: str = "hostile", **fields: str) -> Any:
    before = written(client)
    r = timed(lambda: client.post(f"/flights/{flight}/frames", files=files,
                                  data={**world["form"], **fields}))
    if r.status_code >= 400:  # nothing half-written
        assert written(client) == before
    return r


def zipped(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


# --- frames ------------------------------------------------------------------------------


def test_zero_byte_file(client: TestClient, world: dict[str, Any]) -> None:
    is_problem(localize(client, world, b"", "empty.png"), 415, "empty.png", "empty")
    is_problem(upload(client, world, [("files", ("a.png", png(world))),
                                      ("files", ("empty.png", b""))]), 415, "empty.png", "empty")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".tif"])
def test_truncated_images(client: TestClient, world: dict[str, Any], ext: str) -> None:
    ok, buf = cv2.imencode(ext, world["grey"])
    assert ok
    data = buf.tobytes()
    for cut in (len(data) // 2, 40):
        body = is_problem(localize(client, world, data[:cut], f"cut{ext}"), 415, f"cut{ext}")
        assert "truncated" in body["detail"] or "corrupt" in body["detail"]


def _png_header(w: int, h: int) -> bytes:
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return (struct.pack(">I", len(payload)) + kind + payload
                + struct.pack(">I", zlib.crc32(kind + payload)))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(bytes(4096))) + chunk(b"IEND", b""))


def _jpeg_header(w: int, h: int) -> bytes:
    sof = struct.pack(">BHHB", 8, h, w, 1) + bytes([1, 0x11, 0])
    return b"\xff\xd8" + b"\xff\xc0" + struct.pack(">H", len(sof) + 2) + sof + bytes(512) \
        + b"\xff\xd9"


def _tiff_header(w: int, h: int) -> bytes:
    entries = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1),
               (273, 4, 1, 8 + 2 + 12 * 8 + 4), (277, 3, 1, 1), (279, 4, 1, w * h % (1 << 32))]
    ifd = struct.pack("<H", len(entries)) + b"".join(
        struct.pack("<HHII", *e) for e in entries) + struct.pack("<I", 0)
    return b"II*\x00" + struct.pack("<I", 8) + ifd + bytes(1024)


def _bmp_header(w: int, h: int) -> bytes:
    info = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 14 + 40 + 1024, 0, 0, 54) + info + bytes(1024)


@pytest.mark.parametrize(("make", "w", "h"), [(_png_header, 100_000, 100_000),
                                              (_jpeg_header, 65_000, 65_000),
                                              (_tiff_header, 100_000, 100_000),
                                              (_bmp_header, 100_000, 100_000)])
def test_huge_declared_size_is_refused_before_decoding(
        client: TestClient, world: dict[str, Any], monkeypatch: pytest.MonkeyPatch,
        make: Callable[[int, int], bytes], w: int, h: int) -> None:
    data = make(w, h)
    assert len(data) < 8192

    def no_decoding(*_: Any) -> None:
        raise AssertionError("the decoder was called on a frame whose header is too large")

    monkeypatch.setattr(cv2, "imdecode", no_decoding)
    tracemalloc.start()
    try:
        r = localize(client, world, data, "huge.img")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    is_problem(r, 415, "huge.img", f"{w}×{h}", "not decoded")
    assert peak < 16 << 20, f"peak {peak / 2**20:.1f} MiB while refusing a header"


def test_float_tiff_with_nan_and_inf(client: TestClient, world: dict[str, Any]) -> None:
    from rasterio.io import MemoryFile

    def tiff(a: np.ndarray) -> bytes:
        with MemoryFile() as mem:
            with mem.open(driver="GTiff", width=a.shape[1], height=a.shape[0], count=1,
                          dtype="float32") as ds:
                ds.write(a[None])
            return bytes(mem.read())

    bad = np.full((64, 64), np.nan, np.float32)
    bad[::2] = np.inf
    bad[1::4] = -np.inf
    is_problem(localize(client, world, tiff(bad), "nan.tif"), 415, "nan.tif", "finite")
    # NaN/±inf in part of the frame are nodata (masked by the preprocessing): a valid fix
    part = world["grey"].astype(np.float32)
    part[:20] = np.nan
    part[:, :12] = np.inf
    part[100, 100] = -np.inf
    r = localize(client, world, tiff(part), "part.tif")
    assert r.status_code == 200, r.text
    fix = r.json()
    assert fix["status"] in ("ok", "low_confidence", "no_match")
    assert fix["diagnostics"]["frame_dtype"] == "float32"


# --- requests ----------------------------------------------------------------------------


def test_wrong_content_type(client: TestClient, world: dict[str, Any]) -> None:
    for path in ("/localize", "/flights/ct/frames"):
        is_problem(timed(lambda p=path: client.post(p, json={"lat": 1.0, "lon": 2.0})), 415,
                   "application/json", "multipart/form-data")
        is_problem(timed(lambda p=path: client.post(p, content=png(world),
                                                    headers={"content-type": "image/png"})),
                   415, "image/png")


def test_multipart_without_the_frame(client: TestClient, world: dict[str, Any]) -> None:
    r = timed(lambda: client.post("/localize", data=world["form"],
                                  files={"other": ("f.png", png(world))}))
    is_problem(r, 422, "frame", "required")
    is_problem(upload(client, world, [("other", ("f.png", png(world)))]), 422, "no frame")


def test_oversized_form_fields(client: TestClient, world: dict[str, Any]) -> None:
    frame = png(world)
    is_problem(localize(client, world, frame, frame_id="x" * (1_500_000)), 400,
               "maximum size")  # the multipart parser's 1 MiB per field
    is_problem(localize(client, world, frame, frame_id="x" * 10_000), 422, "frame_id",
               "10000 characters")
    is_problem(localize(client, world, frame, lat="1" * 100_000), 422, "lat")
    is_problem(localize(client, world, frame, timestamp="9" * 100_000), 422, "timestamp")
    big = {"frame": ("big.png", frame + bytes(MAX_UPLOAD))}
    is_problem(timed(lambda: client.post("/localize", data=world["form"], files=big)), 413,
               "limit")


@pytest.mark.parametrize("lat_lon", [("nan", "16.3"), ("48.2", "nan"), ("inf", "16.3"),
                                     ("-inf", "16.3"), ("48.2", "inf"), ("91", "16.3"),
                                     ("-90.5", "16.3"), ("48.2", "180.01"), ("1e309", "0")])
def test_lat_lon_nan_inf_or_out_of_range(client: TestClient, world: dict[str, Any],
                                         lat_lon: tuple[str, str]) -> None:
    lat, lon = lat_lon
    which = "lat" if lat not in ("48.2",) else "lon"
    is_problem(localize(client, world, png(world), lat=lat, lon=lon), 422, which)
    is_problem(upload(client, world, [("files", ("a.png", png(world)))], lat=lat, lon=lon),
               422, which)
    tele = f"file,lat,lon\na.png,{lat},{lon}\n".encode()
    is_problem(upload(client, world, [("files", ("a.png", png(world))),
                                      ("telemetry", ("t.csv", tele))]), 422, "t.csv row 1",
               which)


@pytest.mark.parametrize("stamp", ["9999-12-31T23:59:59Z", "99991231235959", "-1", "-1e9",
                                   "nan", "inf", "1e300", "1e11", "0001-01-01T00:00:00",
                                   "2024-13-45T99:00:00", "20221399999999"])
def test_absurd_timestamps(client: TestClient, world: dict[str, Any], stamp: str) -> None:
    is_problem(localize(client, world, png(world), timestamp=stamp), 422, "timestamp")
    tele = f"file,timestamp\na.png,{stamp}\n".encode()
    is_problem(upload(client, world, [("files", ("a.png", png(world))),
                                      ("telemetry", ("t.csv", tele))]), 422, "t.csv row 1",
               "timestamp")


BAD_IDS = ["a/b", "../etc", "a\\b", "a\x00b", "a\nb", "ab\n", "\x1b[31mred", "x" * 10_000,
           ".", "..", ".hidden", "-dash", "spa ce", "ünï", ""]


@pytest.mark.parametrize("flight", BAD_IDS, ids=lambda s: repr(s[:12]))
def test_hostile_flight_ids(client: TestClient, world: dict[str, Any], flight: str) -> None:
    path = quote(flight, safe="").replace(".", "%2E")  # no dot-segment normalisation
    if flight:  # with a '/' the route does not match at all: 404 problem
        status, words = (None, ()) if "/" in flight else (422, ("flight id",))
        is_problem(timed(lambda: client.get(f"/trajectory/{path}")), status, *words)
        files = [("files", ("a.png", png(world)))]
        is_problem(upload(client, world, files, flight=path), status, *words)
    r = localize(client, world, png(world), flight_id=flight)
    if flight:  # an empty form field is no flight id at all (not recorded)
        is_problem(r, 422, "flight id")
    assert written(client)[0] == 0


def raw_multipart(filename: str, data: bytes, fields: dict[str, str]) -> tuple[bytes, str]:
    """A multipart body with ``filename`` as is (httpx would percent-escape it)."""
    b = "hostile-boundary-7f3a"
    parts = [f'--{b}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
             for k, v in fields.items()]
    parts.append(f'--{b}\r\nContent-Disposition: form-data; name="files"; '
                 f'filename="{filename}"\r\nContent-Type: image/png\r\n\r\n'.encode()
                 + data + b"\r\n")
    return b"".join(parts) + f"--{b}--\r\n".encode(), f"multipart/form-data; boundary={b}"


@pytest.mark.parametrize("name", ["../../evil.png", "a\x00.png", "x" * 300 + ".png", "a\\b.png",
                                  "\u202eevil.png"], ids=lambda s: repr(s[:12]))
def test_hostile_frame_names(client: TestClient, world: dict[str, Any], name: str) -> None:
    is_problem(localize(client, world, png(world), frame_id=name), 422, "frame_id")
    body, ctype = raw_multipart(name, png(world), world["form"])
    before = written(client)
    r = timed(lambda: client.post("/flights/names/frames", content=body,
                                  headers={"content-type": ctype}))
    is_problem(r, 422, "file", repr(name)[1:12])
    assert written(client) == before


# --- batch uploads -----------------------------------------------------------------------


@pytest.mark.parametrize("member", ["../../evil.png", "frames/../../evil.png", "/etc/evil.png",
                                    "..\\..\\evil.png", "C:/evil.png", "C:\\evil.png"])
def test_zip_slip_is_refused(client: TestClient, world: dict[str, Any], member: str) -> None:
    archive = zipped({"ok.png": png(world), member: png(world)})
    r = upload(client, world, [("files", ("flight.zip", archive, "application/zip"))])
    is_problem(r, 422, "flight.zip", "unsafe path")


def test_broken_zips(client: TestClient, world: dict[str, Any]) -> None:
    archive = bytearray(zipped({"a.png": png(world)}))
    archive[archive.find(b"PK\x03\x04") + 6] |= 1  # the "encrypted" flag, local and central
    archive[archive.find(b"PK\x01\x02") + 8] |= 1
    is_problem(upload(client, world, [("files", ("enc.zip", bytes(archive)))]), 415,
               "enc.zip", "encrypted")
    cut = zipped({"a.png": png(world)})
    is_problem(upload(client, world, [("files", ("cut.zip", cut[: len(cut) // 2]))]), 415,
               "cut.zip", "not a valid zip")
    method = bytearray(zipped({"a.png": png(world)}))  # an unknown compression method
    for sig, at in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):
        method[method.find(sig) + at] = 99
    is_problem(upload(client, world, [("files", ("m.zip", bytes(method)))]), 415, "m.zip")


def _zip_bomb(inflated_gib: float) -> tuple[bytes, int]:
    """A deflated member of ``inflated_gib`` GiB of zeros, built from a periodic deflate
    stream in well under a second (the CRC is not computed: the server must refuse the
    member from the zip directory without inflating a byte)."""
    chunk = 1 << 24
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head, body = c.compress(bytes(chunk)), c.compress(bytes(chunk))
    c.compress(bytes(chunk))
    c.compress(bytes(chunk))
    tail = c.flush()
    per_body = 16_907_256  # bytes one repeat of ``body`` inflates to (measured, checked below)
    k = int(inflated_gib * (1 << 30) // per_body) + 3
    size = 4 * chunk + (k - 3) * per_body
    stream = head + body * k + tail
    assert len(zlib.decompress(head + body * 4 + tail, -15)) == 4 * chunk + per_body
    name = b"bomb.png"
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, 0, len(stream), size,
                        len(name), 0) + name
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0, 0,
                          len(stream), size, len(name), 0, 0, 0, 0, 0, 0) + name
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central),
                      len(local) + len(stream), 0)
    return local + stream + central + end, size


def test_zip_bomb_is_refused_without_inflating(client: TestClient,
                                               world: dict[str, Any]) -> None:
    bomb, size = _zip_bomb(2.0)
    assert len(bomb) < 4 << 20 and size > 2 << 30
    with zipfile.ZipFile(io.BytesIO(bomb)) as zf:  # a well-formed archive
        assert zf.infolist()[0].file_size == size
    tracemalloc.start()
    try:
        r = upload(client, world, [("files", ("bomb.zip", bomb, "application/zip"))])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    is_problem(r, 413, "bomb.zip", "bomb.png", "zip bomb")
    assert peak < 64 << 20, f"peak {peak / 2**20:.1f} MiB while refusing a zip bomb"
    # a member within the ratio but over the per-file limit, and too many members
    noisy = np.random.default_rng(0).integers(0, 256, MAX_UPLOAD + 1000, np.uint8).tobytes()
    is_problem(upload(client, world, [("files", ("big.zip", zipped({"big.png": noisy})))]),
               413, "big.png", "per file")
    many = zipped({f"f{i:03d}.png": b"x" for i in range(200)})
    is_problem(upload(client, world, [("files", ("many.zip", many))]), 413, "many.zip")


@pytest.mark.parametrize(("tele", "words"), [
    (b"\xff\xfe\x00garbage\x80\x81", ("not utf-8",)),
    (b"file,lat,lon\na.png,1\x00,2\n", ("nul",)),
    (b"file,lat,lon\na.png,48.2,16.3\n\x01\x02\x03,,\n", ("row 2", "control character")),
    (b"file,lat,lon\na.png,forty,16.3\n", ("row 1", "lat", "not a number")),
    (b"file,lat\n" + b"a.png," + b"9" * 200_000 + b"\n", ("malformed csv",)),
    (b'file,lat\n"a.png,1\n', ("telemetry names no uploaded frame",)),  # csv is lenient
    (b"[" * 100_000, ("nested",)),
    (b'[{"file": "a.png", "lat": 1' + b"0" * 400 + b', "lon": 1}]', ("lat",)),
    (b'{"frames": 5}', ("list of objects",)),
    (b"file\n" + b"a.png\n" * 3, ("twice",)),
])
def test_telemetry_with_garbage_rows(client: TestClient, world: dict[str, Any], tele: bytes,
                                     words: tuple[str, ...]) -> None:
    name = "t.json" if tele[:1] in (b"[", b"{") else "t.csv"
    r = upload(client, world, [("files", ("a.png", png(world))),
                               ("telemetry", (name, tele, "text/csv"))])
    is_problem(r, None, *words)
    if "no uploaded frame" not in words[0]:
        is_problem(r, None, name)


def test_rejected_uploads_write_nothing_then_a_good_one_does(client: TestClient,
                                                             world: dict[str, Any]) -> None:
    """After every refusal above (the database is shared by this module) nothing is stored;
    the same upload without the hostile part is accepted."""
    good = [("files", ("a.png", png(world)))]
    is_problem(upload(client, world, [*good, ("files", ("z.zip", zipped(
        {"../x.png": png(world)})))], flight="clean"), 422, "unsafe")
    assert written(client) == (0, 0, 0)
    r = timed(lambda: client.post("/flights/clean/frames", files=good, data=world["form"]))
    assert r.status_code == 202, r.text
    flights, jobs, _ = written(client)
    assert (flights, jobs) == (1, 1)
