"""Index builder and tile store: build, resume, staleness, bad input, reads, lookup, CLI."""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import threading
from pathlib import Path

import numpy as np
import pytest
from affine import Affine

from service.cli import main as cli_main
from tests.conftest_tiles import textured, utm_geotiff, write_geotiff
from tiles.errors import (
    CacheError,
    EmptyRasterError,
    IncompleteCacheError,
    NotGeoreferencedError,
    StaleCacheError,
)
from tiles.extract import FeatureExtractor, SiftExtractor, erode_mask
from tiles.geodesy import map_to_lonlat, parse_crs
from tiles.grid import TileKey, pixel_to_map
from tiles.index import IndexProgress, IndexSettings, build_index
from tiles.raster import open_reference
from tiles.store import TileWriter, describe_cache, locked, open_store, read_manifest

SETTINGS = IndexSettings(tile_px=256, overlap_px=32)


def snapshot(directory: Path) -> dict[str, bytes]:
    """Names and contents of every file under ``directory``."""
    return {str(p.relative_to(directory)): p.read_bytes()
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return utm_geotiff(tmp_path_factory.mktemp("ref") / "utm.tif", height=600, width=700)


@pytest.fixture(scope="module")
def built(reference: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    cache = tmp_path_factory.mktemp("cache") / "c"
    report = build_index(reference, cache, SiftExtractor(), SETTINGS)
    assert report.status == "built"
    return cache


def test_build_writes_manifest_and_tiles(built: Path, reference: Path) -> None:
    m = read_manifest(built)
    assert m is not None and m.complete and m.stats is not None
    assert m.grid.tile_px == 256 and m.grid.overlap_px == 32
    assert (m.grid.cols, m.grid.rows) == (3, 3)
    assert m.model.name == "sift" and m.model.descriptor_dim == 128
    assert m.reference.path == str(reference.resolve())
    assert m.stats.tiles_done == 9 and m.stats.keypoints > 500
    assert m.preprocessing["bands"] == [1, 2, 3]
    names = sorted(p.name for p in built.iterdir())
    assert names == ["manifest.json", m.tiles_file]  # no WAL side files once finished
    data = json.loads((built / "manifest.json").read_text())
    assert data["cache_key"] == m.cache_key and data["schema_version"] == 2


def test_stored_keypoints_are_georeferenced_and_off_nodata(built: Path,
                                                           reference: Path) -> None:
    with open_store(built) as store, open_reference(reference) as ref:
        grid = store.grid
        assert sorted(store.tile_keys()) == sorted(grid.tile_keys())
        for key in store.tile_keys():
            tile = store.get(key)
            assert tile is not None and len(tile) > 0
            assert tile.descriptors.dtype == np.int8 and tile.descriptors.shape[1] == 128
            assert (np.abs(tile.descriptors).max(axis=1) == 127).all()  # each row's scale
            norms = np.linalg.norm(tile.to_features(grid.tile_px).descriptors, axis=1)
            assert np.allclose(norms, 1.0, atol=1e-5)
            x, y = pixel_to_map(grid.transform(key), tile.xy[:, 0], tile.xy[:, 1])
            assert np.allclose(tile.map_xy[:, 0], x) and np.allclose(tile.map_xy[:, 1], y)
            assert tile.bounds == grid.bounds(key)
            assert np.all(np.diff(tile.scores) <= 0)
            valid = erode_mask(ref.read_tile(grid, key).valid, 4)
            cols, rows = np.floor(tile.xy).astype(int).T
            assert valid[rows, cols].all()  # no keypoint on or next to nodata
        # the nodata top-left corner (175 × 150 px) holds no keypoint at all
        tile = store.get(TileKey(0, 0))
        assert tile is not None
        in_corner = (tile.xy[:, 0] < 175) & (tile.xy[:, 1] < 150)
        assert not in_corner.any()
        features = tile.to_features(grid.tile_px)
        assert features.descriptors.dtype == np.float32 and features.image_size == (256, 256)


def test_rebuild_is_up_to_date(built: Path, reference: Path) -> None:
    before = snapshot(built)
    report = build_index(reference, built, SiftExtractor(), SETTINGS)
    assert report.status == "up-to-date" and report.tiles_computed == 0
    assert snapshot(built) == before


def test_interrupted_build_resumes(reference: Path, built: Path, tmp_path: Path) -> None:
    cache = tmp_path / "c"

    def interrupt(p: IndexProgress) -> None:
        if p.done == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_index(reference, cache, SiftExtractor(), SETTINGS, on_progress=interrupt)
    assert read_manifest(cache) is None
    info = describe_cache(cache)
    assert not info.complete and info.stats.tiles_done == 4 and info.tiles_total == 9
    with pytest.raises(IncompleteCacheError), open_store(cache):
        pass
    seen: list[IndexProgress] = []
    report = build_index(reference, cache, SiftExtractor(), SETTINGS, on_progress=seen.append)
    assert report.status == "resumed"
    assert (report.tiles_skipped, report.tiles_computed) == (4, 5)
    assert seen[0].skipped == 4 and seen[-1].done == 9
    fresh, resumed = read_manifest(built), read_manifest(cache)
    assert fresh is not None and resumed is not None
    assert resumed.cache_key == fresh.cache_key and resumed.stats == fresh.stats


class OtherSift(SiftExtractor):
    """Another 'model' (different sha256) for staleness tests."""

    def __init__(self) -> None:
        super().__init__(contrast_threshold=0.03)


def test_model_change_makes_cache_stale_and_rebuilds(reference: Path, tmp_path: Path) -> None:
    cache = tmp_path / "c"
    build_index(reference, cache, SiftExtractor(), SETTINGS)
    old = read_manifest(cache)
    assert old is not None
    other: FeatureExtractor = OtherSift()
    with pytest.raises(StaleCacheError, match="model"), \
            open_store(cache, model_sha256=other.sha256):
        pass
    with pytest.raises(StaleCacheError, match="preprocessing"), \
            open_store(cache, preprocessing={"something": "else"}):
        pass
    report = build_index(reference, cache, other, SETTINGS)
    assert report.status == "rebuilt"
    new = read_manifest(cache)
    assert new is not None and new.cache_key != old.cache_key
    assert not (cache / old.tiles_file).exists()  # never mixed with the stale tiles
    with open_store(cache, model_sha256=other.sha256, preprocessing=other.preprocessing):
        pass


def test_settings_change_gives_a_new_key(reference: Path, tmp_path: Path) -> None:
    cache = tmp_path / "c"
    build_index(reference, cache, SiftExtractor(), SETTINGS)
    key = read_manifest(cache).cache_key  # type: ignore[union-attr]
    coarser = IndexSettings(tile_px=256, overlap_px=32, gsd_m=1.0)
    assert build_index(reference, cache, SiftExtractor(), coarser).status == "rebuilt"
    m = read_manifest(cache)
    assert m is not None and m.cache_key != key and m.grid.frame.gsd_m == 1.0
    assert (m.grid.frame.width, m.grid.frame.height) == (350, 300)


def test_reference_change_makes_cache_stale(tmp_path: Path) -> None:
    ref = utm_geotiff(tmp_path / "r.tif", height=300, width=300)
    cache = tmp_path / "c"
    build_index(ref, cache, SiftExtractor(), SETTINGS)
    st = ref.stat()
    os.utime(ref, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    with pytest.raises(StaleCacheError, match="changed"), open_store(cache):
        pass
    with open_store(cache, check_reference=False):
        pass
    assert build_index(ref, cache, SiftExtractor(), SETTINGS).status == "rebuilt"
    # content-addressed identity survives a touch
    hashed = IndexSettings(tile_px=256, overlap_px=32, checksum=True)
    assert build_index(ref, cache, SiftExtractor(), hashed).status == "rebuilt"
    os.utime(ref, ns=(st.st_atime_ns, st.st_mtime_ns + 9_000_000_000))
    assert build_index(ref, cache, SiftExtractor(), hashed).status == "up-to-date"
    with open_store(cache):
        pass


def test_all_nodata_fails_and_leaves_cache_untouched(built: Path, tmp_path: Path) -> None:
    data = np.zeros((3, 300, 300), np.uint16)
    empty = write_geotiff(tmp_path / "nodata.tif", data, crs="EPSG:32628",
                          transform=Affine(3, 0, 300_000, 0, -3, 1_600_000), nodata=0)
    fresh = tmp_path / "new-cache"
    with pytest.raises(EmptyRasterError, match="no valid pixel"):
        build_index(empty, fresh, SiftExtractor(), SETTINGS)
    assert not fresh.exists()
    before = snapshot(built)
    with pytest.raises(EmptyRasterError):
        build_index(empty, built, SiftExtractor(), SETTINGS)
    assert snapshot(built) == before


def test_bad_cache_directories(reference: Path, tmp_path: Path,
                               monkeypatch: pytest.MonkeyPatch) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(CacheError, match="not a directory"):
        build_index(reference, a_file, SiftExtractor(), SETTINGS)
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"jpeg")
    with pytest.raises(CacheError, match="not an irfix cache"):
        build_index(reference, foreign, SiftExtractor(), SETTINGS)
    assert sorted(p.name for p in foreign.iterdir()) == ["holiday.jpg"]
    monkeypatch.setattr(os, "access", lambda *a, **k: False)
    with pytest.raises(CacheError, match="not writable"):
        build_index(reference, tmp_path / "ro" / "cache", SiftExtractor(), SETTINGS)
    assert not (tmp_path / "ro").exists()


def test_concurrent_build_is_refused(reference: Path, tmp_path: Path) -> None:
    cache = tmp_path / "c"
    cache.mkdir()
    with locked(cache), pytest.raises(CacheError, match="another irfix index"):
        build_index(reference, cache, SiftExtractor(), SETTINGS)


def test_bad_reference_leaves_cache_untouched(built: Path, tmp_path: Path) -> None:
    no_crs = write_geotiff(tmp_path / "plain.tif", textured(64, 64, 1), crs=None,
                           transform=None)
    before = snapshot(built)
    with pytest.raises(NotGeoreferencedError):
        build_index(no_crs, built, SiftExtractor(), SETTINGS)
    assert snapshot(built) == before


def test_store_reads_are_lru_bounded(built: Path) -> None:
    with open_store(built, cache_bytes=200_000) as store:
        sizes = []
        for key in store.tile_keys():
            tile = store.get(key)
            assert tile is not None
            sizes.append(tile.nbytes)
            assert store.cached_bytes <= max(200_000, tile.nbytes)
        assert store.get(TileKey(99, 99)) is None
        again = store.get(store.tile_keys()[-1])
        assert again is not None and again is store.get(store.tile_keys()[-1])  # LRU hit


def test_store_spatial_lookup(built: Path) -> None:
    with open_store(built) as store:
        grid = store.grid
        crs = parse_crs(grid.frame.crs)
        b = grid.bounds(TileKey(1, 1))
        lon, lat = map_to_lonlat(crs, (b.west + b.east) / 2, (b.south + b.north) / 2)
        keys = store.tiles_in_circle(lat, lon, 10.0)
        assert keys[0] == TileKey(1, 1)
        assert set(store.tiles_in_circle(lat, lon, 1000.0)) == set(grid.tile_keys())
        square = [(lon - 1e-4, lat - 1e-4), (lon + 1e-4, lat - 1e-4), (lon + 1e-4, lat + 1e-4),
                  (lon - 1e-4, lat + 1e-4)]
        assert TileKey(1, 1) in store.tiles_in_polygon(square)
        assert len(store.neighbours(TileKey(1, 1))) == 8


# --- CLI --------------------------------------------------------------------------------------


def test_cli_index_and_info(reference: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    rc = cli_main(["index", str(reference), "--cache", str(cache), "--model", "sift",
                   "--tile", "256", "--overlap", "32"])
    out = capsys.readouterr().out
    assert rc == 0 and "built; 9 tiles" in out
    assert cli_main(["index", "--info", str(cache)]) == 0
    info = capsys.readouterr().out
    for text in ("complete", "EPSG:32633", "extent:", "keypoints:", "size:", "model:      sift",
                 "3×3 = 9"):
        assert text in info
    m = read_manifest(cache)
    assert m is not None
    west, _south, _east, north = m.lonlat_bounds
    assert f"{west:.4f}"[:-1] in info and f"{north:.4f}"[:-1] in info


@pytest.mark.parametrize("case", ["no_crs", "missing", "unwritable", "bad_overlap", "no_args",
                                  "bad_model", "not_a_cache"])
def test_cli_errors_exit_2_with_message(case: str, reference: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    args = ["index", str(reference), "--cache", str(cache), "--model", "sift"]
    if case == "no_crs":
        plain = write_geotiff(tmp_path / "p.tif", textured(64, 64, 1), crs=None, transform=None)
        args[1] = str(plain)
    elif case == "missing":
        args[1] = str(tmp_path / "nope.tif")
    elif case == "unwritable":
        (tmp_path / "f").write_text("")
        args[3] = str(tmp_path / "f" / "cache")
    elif case == "bad_overlap":
        args += ["--overlap", "400"]
    elif case == "no_args":
        args = ["index", str(reference)]
    elif case == "bad_model":
        args[-1] = str(tmp_path / "missing.onnx")
    elif case == "not_a_cache":
        args = ["index", "--info", str(tmp_path)]
    rc = cli_main(args)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("irfix index: error: ") and len(err.strip().splitlines()) == 1
    assert not cache.exists()


def test_deleted_tile_file_is_rebuilt(reference: Path, tmp_path: Path) -> None:
    cache = tmp_path / "c"
    build_index(reference, cache, SiftExtractor(), SETTINGS)
    m = read_manifest(cache)
    assert m is not None
    (cache / m.tiles_file).unlink()
    with pytest.raises(CacheError), open_store(cache):
        pass
    assert build_index(reference, cache, SiftExtractor(), SETTINGS).status == "rebuilt"
    with open_store(cache) as store:
        assert len(store.tile_keys()) == 9


def test_finalize_waits_for_a_reader_of_the_partial_file(built: Path, tmp_path: Path) -> None:
    """A reader of a partial tile file (``irfix info``, a monitor) only delays finalizing;
    one that never closes makes it fail with a message, the file still a valid WAL database."""
    manifest = read_manifest(built)
    assert manifest is not None
    path = tmp_path / "tiles.sqlite"
    with TileWriter(path, manifest) as writer:
        reader = sqlite3.connect(path, check_same_thread=False)
        assert reader.execute("SELECT COUNT(*) FROM tiles").fetchone() == (0,)
        with pytest.raises(CacheError, match="another connection holds the tile file open"):
            writer.finalize(wait_s=0.2)
        closer = threading.Timer(0.3, reader.close)
        closer.start()
        writer.finalize(wait_s=10.0)
        closer.join()
    with contextlib.closing(sqlite3.connect(path)) as db:
        assert db.execute("PRAGMA journal_mode").fetchone() == ("delete",)
    assert not path.with_name(path.name + "-wal").exists()


def test_int8_descriptors_keep_their_directions() -> None:
    """Quantized descriptors give the float32 cosines to within 5e-3 and the same nearest
    neighbours (SIFT-like non-negative and LLFE-like signed unit vectors)."""
    from tiles.store import quantize_descriptors, unit_descriptors

    rng = np.random.default_rng(0)
    for signed in (False, True):
        d = rng.normal(size=(400, 128)).astype(np.float32)
        d = d if signed else np.abs(d) ** 2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        q = quantize_descriptors(d)
        assert q.dtype == np.int8 and q.nbytes == 400 * 128
        back = unit_descriptors(q)
        queries = d[:100] + 0.3 * rng.normal(size=(100, 128)).astype(np.float32)
        queries /= np.linalg.norm(queries, axis=1, keepdims=True)
        exact, approx = queries @ d.T, queries @ back.T
        assert np.abs(exact - approx).max() < 5e-3
        top2 = np.sort(exact, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-2  # a nearest neighbour not tied within 1e-2
        assert clear.sum() > 20
        assert (exact.argmax(axis=1) == approx.argmax(axis=1))[clear].all()


def test_a_schema_1_cache_with_float16_descriptors_still_serves(reference: Path,
                                                                tmp_path: Path) -> None:
    """A cache written before the int8 layout (schema 1, float16 descriptors) opens and gives
    the same descriptor directions; ``irfix index`` then sees it as stale and rebuilds."""
    import sqlite3

    cache = tmp_path / "c"
    build_index(reference, cache, SiftExtractor(), SETTINGS)
    m = read_manifest(cache)
    assert m is not None
    with open_store(cache) as store:
        new = {k: store.get(k) for k in store.tile_keys()}
    with contextlib.closing(sqlite3.connect(cache / m.tiles_file)) as db, db:
        for key, tile in new.items():
            assert tile is not None
            f16 = tile.to_features(256).descriptors.astype(np.float16)
            db.execute("UPDATE tiles SET descriptors=? WHERE col=? AND row=?",
                       (f16.tobytes(), key.col, key.row))
        db.execute("UPDATE meta SET value=? WHERE name='cache_key'", ("0" * 64,))
    manifest = json.loads((cache / "manifest.json").read_text())
    # an old schema's key (the version is part of it) and so its own file name
    manifest.update(schema_version=1, cache_key="0" * 64,
                    tiles_file="tiles-" + "0" * 16 + ".sqlite")
    (cache / m.tiles_file).rename(cache / manifest["tiles_file"])
    (cache / "manifest.json").write_text(json.dumps(manifest))
    with open_store(cache) as store:
        for key, tile in new.items():
            old = store.get(key)
            assert old is not None and tile is not None and old.descriptors.dtype == np.float16
            cos = (old.to_features(256).descriptors * tile.to_features(256).descriptors).sum(1)
            assert cos.min() > 0.999
    assert build_index(reference, cache, SiftExtractor(), SETTINGS).status == "rebuilt"


class _Recorder:
    """A SIFT extractor that records the shape of every image it is given."""

    def __init__(self) -> None:
        self.inner = SiftExtractor()
        self.shapes: list[tuple[int, ...]] = []
        self.name, self.sha256 = self.inner.name, self.inner.sha256
        self.descriptor_dim, self.preprocessing = 128, self.inner.preprocessing

    def extract(self, image: np.ndarray, **kw: object) -> object:
        self.shapes.append(image.shape)
        return self.inner.extract(image, **kw)  # type: ignore[arg-type]


def test_data_window_is_the_bounding_box_of_valid_pixels() -> None:
    from tiles.extract import data_window

    valid = np.zeros((100, 120), bool)
    valid[10:60, 70:120] = True
    assert data_window(valid) == (10, 60, 70, 120)
    valid[:] = False
    valid[50, 3:8] = True  # a sliver is widened to the minimum side, inside the array
    r0, r1, c0, c1 = data_window(valid, 32)
    assert (r1 - r0, c1 - c0) == (32, 32) and 0 <= r0 <= 50 < r1 <= 100 and c0 == 0
    assert data_window(np.zeros((20, 20), bool)) == (0, 20, 0, 20)


def test_an_edge_tile_is_extracted_on_its_data_only() -> None:
    """The extractor sees only the data's bounding box; keypoints come back in the tile's
    pixels, on data, where the same texture has its keypoints."""
    from tiles.extract import ExtractionSettings, extract_patch
    from tiles.raster import RasterPatch

    pixels = np.asarray(textured(256, 256, 3, "uint8", 1), np.float32)[0]
    valid = np.zeros((256, 256), bool)
    valid[40:, 166:] = True  # a corner tile: the raster ends above and left of it
    patch = RasterPatch(np.where(valid, pixels, 0).astype(np.float32), valid,
                        Affine.identity(), "EPSG:32633")
    recorder = _Recorder()
    f = extract_patch(recorder, patch, ExtractionSettings())  # type: ignore[arg-type]
    assert recorder.shapes == [(216, 90)]
    assert len(f) > 20 and f.image_size == (256, 256)
    assert f.xy[:, 0].min() >= 166 + 4 and f.xy[:, 1].min() >= 40 + 4
    whole = SiftExtractor().extract(pixels, max_keypoints=4096)
    nearest = np.hypot(*(f.xy[:, None, :] - whole.xy[None]).transpose(2, 0, 1)).min(axis=1)
    assert np.median(nearest) < 0.5  # the same texture's keypoints, not shifted
