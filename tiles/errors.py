"""Exceptions raised by the ``tiles`` package (one flat hierarchy).

The HTTP layer maps them to status codes; the CLI prints their message and exits with 2.
"""


class TilesError(Exception):
    """Base class of every error raised by ``tiles``."""


class NotGeoreferencedError(TilesError):
    """The raster has no CRS or no geotransform."""


class UnknownCRSError(TilesError):
    """The CRS cannot be interpreted or related to the Earth (e.g. a local engineering CRS)."""


class RasterReadError(TilesError):
    """The raster cannot be opened or read (missing, corrupt, unsupported format)."""


class UnsupportedRasterError(TilesError):
    """The raster opens but its band count, data type or layout is not supported."""


class EmptyRasterError(TilesError):
    """The raster has no valid pixel (all nodata / transparent) or no area."""


class CacheError(TilesError):
    """The cache directory is unusable: unwritable, locked, corrupt or not an irfix cache."""


class StaleCacheError(CacheError):
    """The cache was built for another reference, model or preprocessing."""


class IncompleteCacheError(CacheError):
    """The cache has no finished index yet (a build was interrupted or is running)."""


class ClusterError(TilesError):
    """The distributed runtime (Ray) is missing, cannot be reached, or its workers failed or
    disagree with the driver (another reference file or model on a node)."""
