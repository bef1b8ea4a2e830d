"""A cache given as a relative path opens (regression: sqlite URI from a relative path)."""

import os
from pathlib import Path

from tests.conftest_tiles import utm_geotiff
from tiles.extract import SiftExtractor
from tiles.index import build_index
from tiles.store import describe_cache, open_store


def test_relative_cache_path(tmp_path: Path) -> None:
    ref = utm_geotiff(tmp_path / "ref.tif", height=300, width=300)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        build_index(ref, Path("cache"), SiftExtractor())
        with open_store("cache") as store:
            assert len(list(store.tile_keys())) >= 1
        assert describe_cache("cache").complete
    finally:
        os.chdir(cwd)
