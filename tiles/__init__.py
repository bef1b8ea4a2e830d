"""Reference tile store: GeoTIFF indexing, cached LLFE features, spatial lookup.

Stages (one module each): ``raster`` (validated windowed reads in a metric working frame) →
``extract`` (features per tile through any ``FeatureExtractor``) → ``store`` (SQLite tile file
+ ``manifest``) → ``lookup`` (R-tree queries); ``index`` drives a build, ``geodesy`` and
``grid`` hold the pure coordinate arithmetic.
"""

from tiles.errors import (
    CacheError,
    ClusterError,
    EmptyRasterError,
    IncompleteCacheError,
    NotGeoreferencedError,
    RasterReadError,
    StaleCacheError,
    TilesError,
    UnknownCRSError,
    UnsupportedRasterError,
)
from tiles.extract import ExtractionSettings, FeatureExtractor, SiftExtractor
from tiles.grid import Bounds, TileGrid, TileKey, WorkingFrame
from tiles.index import IndexReport, IndexSettings, build_index
from tiles.lookup import SpatialIndex
from tiles.manifest import Manifest
from tiles.raster import RasterPatch, ReferenceReader, open_reference
from tiles.store import TileFeatures, TileStore, describe_cache, open_store

__all__ = [
    "Bounds", "CacheError", "ClusterError", "EmptyRasterError", "ExtractionSettings",
    "FeatureExtractor",
    "IncompleteCacheError", "IndexReport", "IndexSettings", "Manifest", "NotGeoreferencedError",
    "RasterPatch", "RasterReadError", "ReferenceReader", "SiftExtractor", "SpatialIndex",
    "StaleCacheError", "TileFeatures", "TileGrid", "TileKey", "TileStore", "TilesError",
    "UnknownCRSError", "UnsupportedRasterError", "WorkingFrame", "build_index",
    "describe_cache", "open_reference", "open_store",
]
