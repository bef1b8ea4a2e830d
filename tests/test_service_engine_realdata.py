"""The engine on real imagery with exact truth: a tilted flight over the NIR-VIS-RS Desert/1
visible image, frames cut from that image itself (the same-modality control of the NIR flight
in ``test_service_e2e.py``, whose truth carries the dataset's ~1 m registration error)."""

from __future__ import annotations

import statistics
from pathlib import Path

import cv2
import numpy as np
import pytest
from affine import Affine

from service.engine import EngineConfig, Prior, Reference, localize
from tests.conftest_tiles import write_geotiff
from tiles.extract import load_extractor
from tiles.geodesy import haversine_m, map_to_lonlat, parse_crs
from tiles.index import IndexSettings, build_index
from tiles.store import open_store

pytestmark = [pytest.mark.slow, pytest.mark.realdata]

CRS = "EPSG:32611"
WEST, NORTH = 400_000.0, 3_800_000.0
FRAME_W, FRAME_H = 224, 180
TILT = np.array([[1.45, 0.045, 0], [-0.0225, 0.73, 0], [6.75e-4, 9e-4, 1.0]])  # oblique view
CORNER = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # index px → corner px


def latlon(col: float, row: float) -> tuple[float, float]:
    lon, lat = map_to_lonlat(parse_crs(CRS), WEST + col, NORTH - row)  # 1 m/px
    return float(lat), float(lon)


def tilted_frames(grey: np.ndarray, n: int = 10) -> list[tuple[np.ndarray, float, float]]:
    """(frame, true lat, true lon of its centre) along the NIR flight's diagonal path."""
    out = []
    for i in range(n):
        cx, cy = 150 + 22 * i, 160 + 18 * i
        centre = np.array([[1, 0, -FRAME_W / 2], [0, 1, -FRAME_H / 2], [0, 0, 1.0]])
        to_ref = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1.0]]) @ TILT @ centre  # corner px
        frame = cv2.warpPerspective(grey, np.linalg.inv(CORNER) @ to_ref @ CORNER,
                                    (FRAME_W, FRAME_H),
                                    flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
        c = to_ref @ np.array([FRAME_W / 2, FRAME_H / 2, 1.0])
        out.append((frame, *latlon(c[0] / c[2], c[1] / c[2])))
    return out


# median / max fix error bounds (m) without refinement and after it; measured with
# models.homography's least-squares refit: llfe-fast-fr 0.042/0.070 and 0.020/0.063;
# llfe-fast 0.070/0.237 and 0.088/0.125; SIFT 0.131/0.254 and 0.023/0.057
# (docs/BENCHMARKS.md). Without the refit "off" was 0.18/0.47, 0.20/0.43 and 0.12/0.32 m.
BOUNDS_M = {"llfe-fast-fr": {"off": (0.1, 0.2), "refined": (0.06, 0.15)},
            "llfe-fast": {"off": (0.12, 0.35), "refined": (0.15, 0.3)},
            "sift": {"off": (0.2, 0.4), "refined": (0.08, 0.15)}}


@pytest.mark.parametrize("model", ["llfe-fast-fr", "llfe-fast", "sift"])
def test_refinement_sharpens_a_tilted_flight_with_exact_truth(
        model: str, shared_data: Path, tmp_path: Path) -> None:
    vis_path = shared_data / "cross_modal" / "nirvis_rs" / "Desert" / "VIS_1.png"
    if not vis_path.is_file():
        pytest.skip(f"real data not present: {vis_path}")
    rgb = cv2.cvtColor(cv2.imread(str(vis_path)), cv2.COLOR_BGR2RGB)
    tif = write_geotiff(tmp_path / "ref.tif", np.moveaxis(rgb, -1, 0).copy(), crs=CRS,
                        transform=Affine(1.0, 0, WEST, 0, -1.0, NORTH))
    extractor = load_extractor(model)
    build_index(tif, tmp_path / "cache", extractor, IndexSettings(tile_px=256, overlap_px=32))
    frames = tilted_frames(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    modes = {"off": EngineConfig(refine_passes=0),
             "refined": EngineConfig(refine_passes=1)}
    errors: dict[str, list[float]] = {mode: [] for mode in modes}
    with open_store(tmp_path / "cache") as store:
        ref = Reference("desert", store)
        for frame, lat, lon in frames:
            for mode, config in modes.items():
                fix = localize(frame, Prior(lat, lon, 40.0, heading_deg=0.0), [ref], extractor,
                               config)
                assert fix.status == "ok" and fix.lat is not None and fix.lon is not None, \
                    (model, mode, fix.reason)
                errors[mode].append(haversine_m(lat, lon, fix.lat, fix.lon))
    med = {mode: statistics.median(e) for mode, e in errors.items()}
    print(f"\n{model}: fix error median / max (m): " + ", ".join(
        f"{mode} {med[mode]:.3f} / {max(errors[mode]):.3f}" for mode in modes))
    for mode in modes:
        limit_med, limit_max = BOUNDS_M[model][mode]
        assert med[mode] < limit_med and max(errors[mode]) < limit_max, (mode, errors)
    # the refinement never makes the flight worse (llfe-fast: the median within 0.02 m, the
    # worst frame 0.24 → 0.13 m)
    assert med["refined"] <= med["off"] + 0.02, errors
    assert max(errors["refined"]) <= max(errors["off"]), errors
