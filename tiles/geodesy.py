"""Pure geodesy helpers: CRS parsing, working-CRS choice, map ↔ lon/lat, distances.

Every transform uses ``always_xy=True``: coordinates are (x, y) = (easting, northing) or
(lon, lat), never (lat, lon). Function arguments that are geographic say so in their names.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, overload

import numpy as np
import pyproj
from numpy.typing import NDArray
from pyproj.exceptions import CRSError, ProjError

from tiles.errors import UnknownCRSError

WGS84 = "EPSG:4326"
EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG)
MAX_SCALE_ERROR = 0.01  # a native projected CRS is used as is when its scale error is below this

Array = NDArray[np.float64]


def parse_crs(value: object) -> pyproj.CRS:
    """Any CRS description (EPSG code, WKT, PROJ string, rasterio/pyproj CRS) → ``pyproj.CRS``.

    Raises ``UnknownCRSError`` when it cannot be parsed or cannot be related to the Earth
    (engineering / local CRSs).
    """
    text = value.to_wkt() if hasattr(value, "to_wkt") else value
    try:
        crs = pyproj.CRS.from_user_input(text)
    except (CRSError, TypeError, ValueError) as exc:
        raise UnknownCRSError(f"cannot interpret CRS {str(text)[:120]!r}: {exc}") from exc
    if not (crs.is_geographic or crs.is_projected):
        raise UnknownCRSError(
            f"CRS {crs.name!r} ({crs.type_name}) is not tied to the Earth; "
            "a geographic or projected CRS is required")
    return crs


def crs_string(crs: pyproj.CRS) -> str:
    """Canonical text of a CRS: ``EPSG:xxxx`` when it has one, otherwise WKT2."""
    epsg = crs.to_epsg(min_confidence=90)
    return f"EPSG:{epsg}" if epsg is not None else crs.to_wkt()


def utm_epsg(lon: float, lat: float) -> int:
    """EPSG code of the WGS 84 / UTM zone containing (lon, lat), with the standard exceptions:
    zone 32V widened over south-west Norway (56–64° N, 3–12° E) and zones 31X/33X/35X/37X over
    Svalbard (72–84° N, 0–42° E)."""
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise ValueError(f"not a longitude/latitude: ({lon}, {lat})")
    zone = min(int((lon + 180.0) // 6.0) + 1, 60)
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat <= 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return (32600 if lat >= 0 else 32700) + zone


def is_metric(crs: pyproj.CRS) -> bool:
    """Projected CRS whose horizontal axes are in metres."""
    if not crs.is_projected or not crs.axis_info:
        return False
    return all(abs(a.unit_conversion_factor - 1.0) < 1e-9 for a in crs.axis_info[:2])


def scale_error(crs: pyproj.CRS, lon: float, lat: float) -> float:
    """Largest relative scale distortion of a projected CRS at (lon, lat), e.g. 0.26 for
    Web Mercator at 37.6° N, ≤ 0.001 inside a UTM zone."""
    factors = _proj(_text(crs)).get_factors(lon, lat)
    return max(abs(factors.meridional_scale - 1.0), abs(factors.parallel_scale - 1.0))


def choose_working_crs(source: pyproj.CRS, lon: float, lat: float,
                       max_scale_error: float = MAX_SCALE_ERROR) -> pyproj.CRS:
    """The metric frame to work in for a reference centred at (lon, lat).

    The native CRS when it is projected, in metres and nearly true to scale at the centre;
    otherwise (geographic, feet, Web Mercator away from the equator …) the local UTM zone.
    """
    if is_metric(source):
        try:
            if scale_error(source, lon, lat) <= max_scale_error:
                return source
        except ProjError:
            pass
    return pyproj.CRS.from_epsg(utm_epsg(lon, lat))


def _text(crs: pyproj.CRS | str) -> str:
    """Cheap cache key of a CRS: the text it was made from."""
    return crs if isinstance(crs, str) else (crs.srs or crs.to_wkt())


@lru_cache(maxsize=64)
def _transformer(src: str, dst: str) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(src, dst, always_xy=True)


@lru_cache(maxsize=64)
def _proj(crs: str) -> pyproj.Proj:
    return pyproj.Proj(crs)


def transformer(src: pyproj.CRS | str, dst: pyproj.CRS | str) -> pyproj.Transformer:
    """Cached ``always_xy`` transformer between two CRSs."""
    try:
        return _transformer(_text(src), _text(dst))
    except (ProjError, CRSError) as exc:
        raise UnknownCRSError(f"no transformation from {_text(src)[:80]!r} to "
                              f"{_text(dst)[:80]!r}") from exc


@overload
def map_to_lonlat(crs: pyproj.CRS, x: float, y: float) -> tuple[float, float]: ...
@overload
def map_to_lonlat(crs: pyproj.CRS, x: NDArray[Any], y: NDArray[Any]) -> tuple[Array, Array]: ...
def map_to_lonlat(crs: pyproj.CRS, x: Any, y: Any) -> tuple[Any, Any]:
    """Map coordinates in ``crs`` → (lon, lat) in degrees (WGS 84); floats or arrays."""
    lon, lat = transformer(crs, WGS84).transform(x, y, errcheck=True)
    return lon, lat


@overload
def lonlat_to_map(crs: pyproj.CRS, lon: float, lat: float) -> tuple[float, float]: ...
@overload
def lonlat_to_map(crs: pyproj.CRS, lon: NDArray[Any], lat: NDArray[Any]
                  ) -> tuple[Array, Array]: ...
def lonlat_to_map(crs: pyproj.CRS, lon: Any, lat: Any) -> tuple[Any, Any]:
    """(lon, lat) in degrees (WGS 84) → map coordinates in ``crs``; floats or arrays."""
    x, y = transformer(WGS84, crs).transform(lon, lat, errcheck=True)
    return x, y


@overload
def haversine_m(lat1: float, lon1: float, lat2: float,  # type: ignore[overload-overlap]
                lon2: float) -> float: ...
@overload
def haversine_m(lat1: NDArray[Any] | float, lon1: NDArray[Any] | float,
                lat2: NDArray[Any] | float, lon2: NDArray[Any] | float) -> Array: ...
def haversine_m(lat1: Any, lon1: Any, lat2: Any, lon2: Any) -> Any:
    """Great-circle distance in metres on the mean-radius sphere (error ≤ 0.5 %)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dphi = p2 - p1
    dlmb = np.radians(lon2) - np.radians(lon1)
    a = np.sin(dphi / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dlmb / 2) ** 2
    dist = 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))
    return float(dist) if np.ndim(dist) == 0 else dist


def distance_to_lonlat_bounds_m(lat: float, lon: float, west: float, south: float,
                                east: float, north: float) -> float:
    """Ground distance (m) from (lat, lon) to the nearest point of a lon/lat box (0 inside);
    a box with ``west > east`` crosses the antimeridian."""
    lat_c = min(max(lat, south), north)
    spans = [(west, east)] if west <= east else [(west, 180.0), (-180.0, east)]
    best = math.inf
    for w, e in spans:
        if w <= lon <= e:
            return float(haversine_m(lat, lon, lat_c, lon))
        for edge in (w, e):
            best = min(best, float(haversine_m(lat, lon, lat_c, edge)))
    return best


def metres_to_map_units(crs: pyproj.CRS, lon: float, lat: float, distance_m: float) -> float:
    """A ground distance around (lon, lat) expressed in map units of ``crs`` (scale-corrected)."""
    if crs.is_geographic:  # degrees of longitude are the longer ones
        return math.degrees(distance_m / EARTH_RADIUS_M) / max(math.cos(math.radians(lat)), 1e-6)
    factors = _proj(_text(crs)).get_factors(lon, lat)
    scale = max(factors.meridional_scale, factors.parallel_scale)
    unit = crs.axis_info[0].unit_conversion_factor if crs.axis_info else 1.0
    return distance_m * scale / unit


_GEOD = pyproj.Geod(ellps="WGS84")


def ground_to_map(crs: pyproj.CRS, lon: float, lat: float) -> NDArray[np.float64]:
    """(2, 2) Jacobian taking a small displacement in metres true east/north at (lon, lat) to
    map units of a projected ``crs`` (x, y): the meridian convergence and the scale factor,
    e.g. ~2° of rotation at 2.7° of longitude from a UTM zone's central meridian at 51°N."""
    x0, y0 = lonlat_to_map(crs, lon, lat)
    cols = []
    for azimuth in (90.0, 0.0):  # 1 m true east, 1 m true north
        lon1, lat1, _ = _GEOD.fwd(lon, lat, azimuth, 1.0)
        x1, y1 = lonlat_to_map(crs, lon1, lat1)
        cols.append((x1 - x0, y1 - y0))
    return np.array(cols, np.float64).T
