"""``irfix-lab bench speed`` end to end on a small synthetic GeoTIFF with SIFT: one row with
every figure the docs table shows, each ``/localize`` paired with its own SIFT unit."""

from __future__ import annotations

from pathlib import Path

from lab.bench import speed
from tests.conftest_tiles import utm_geotiff


def test_one_extractor_row_has_every_figure(tmp_path: Path) -> None:
    tif = utm_geotiff(tmp_path / "ref.tif", height=700, width=900, nodata_corner=False, seed=4)
    row = speed.run_one("sift", tif, requests=3, flight_frames=3, work=tmp_path / "work")
    assert row.extractor == "sift" and row.statuses == {"ok": 3}
    assert row.index_mpx_per_s > 0 and 0 < row.cache_mib_per_km2 < 100
    assert 0 < row.localize_p50_ms <= row.localize_p95_ms
    assert row.sift_extraction_ms > 0
    # the ratios are per request (each over the unit timed just before it), not p50 ÷ unit
    assert 0 < row.p50_ratio <= row.p95_ratio
    assert set(row.batch_fps) == {"2 threads"} and row.batch_fps["2 threads"] > 0
    assert {"extract", "match", "load_tiles"} <= set(row.stage_ms)
    assert "| sift |" in speed.table([row])
