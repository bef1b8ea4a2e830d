"""Benchmark pairs: the real cross-modal datasets, the declared split, and user folders.

Every pair is a *frame* (the infrared / NIR / thermal image, the one a UAV would take) and a
*reference* (the optical / RGB satellite image), with the true homography H mapping frame
pixels to reference pixels in the corner convention of ``geometry``. The ground truths of the
sources are converted here (see ``docs/BENCH_DATA_FORMAT.md``):

- SRIF optical–infrared: ``gt_N.txt`` is a 2×3 affine A for ``cv2.warpAffine(pair_1, A)``
  (OpenCV index convention, optical → infrared) ⇒ H = to_corner(A)⁻¹.
- NIR-VIS-RS: ``GT_i.txt`` G maps VIS → NIR_TF (``warpPerspective(NIR_TF, G⁻¹)`` aligns to
  VIS, index convention) ⇒ H = to_corner(G)⁻¹.
- STGL: thermal_512 == satellite[512:1024, 512:1024]. The reference is the 1024² centre window
  satellite[256:1280, 256:1280] (a search window around a prior, as the paper cuts its 8000×6000
  reference into sub-images), so H = translation(256, 256). The source's registration is ±8 px.
- Landsat-8 / Landsat-5: all bands share one grid. Frames are fixed windows of the thermal band
  (B10 / B6), the reference is the full RGB composite, H = translation(window origin).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lab.bench import geometry as geo
from service.imageio import ImageReadError, decode_image

log = logging.getLogger(__name__)

SPLITS_FILE = Path(__file__).resolve().parent / "splits.json"


def _default_data_root() -> Path:
    """``$IRFIX_BENCH_DATA``, else ``../shared/data`` next to the source checkout, else
    ``../shared/data`` relative to the working directory."""
    env = os.environ.get("IRFIX_BENCH_DATA")
    if env:
        return Path(env)
    beside_checkout = Path(__file__).resolve().parents[3] / "shared" / "data"
    return beside_checkout if beside_checkout.is_dir() else Path("../shared/data")


DEFAULT_DATA_ROOT = _default_data_root()
CUSTOM_FORMAT = "irfix-bench-pairs/1"

STGL_WINDOW = (256, 256, 1024, 1024)  # x, y, w, h of the satellite search window
LANDSAT8_WINDOWS = ((32, 32), (339, 32), (32, 315), (339, 315))
LANDSAT8_FRAME = 256
LANDSAT5_WINDOWS = ((16, 16), (143, 16), (16, 166), (143, 166))
LANDSAT5_FRAME = 128
LANDSAT5_PREFIX = "LT52240631988227CUB02_"


class BenchDataError(ValueError):
    """A dataset folder or ground-truth file is missing or malformed (message says which)."""


@dataclass(frozen=True)
class ImageSource:
    """An image on disk: one file, or one single-band file per channel (stacked), optionally a
    window (x, y, width, height) of it."""

    paths: tuple[str, ...]
    window: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class PairSpec:
    """One frame/reference pair with its true homography (corner convention).

    ``frame_valid`` is "all" (the frame has data everywhere) or "overlap" (only the part the
    reference covers has data, e.g. the black borders of a warped image); ``nodata`` marks a
    frame pixel value that means no data (custom pairs)."""

    pair_id: str
    dataset: str
    scene: str
    frame: ImageSource
    reference: ImageSource
    h_frame_to_ref: tuple[tuple[float, float, float], ...]
    frame_valid: str = "all"
    nodata: float | None = None

    @property
    def h(self) -> geo.Matrix:
        return np.array(self.h_frame_to_ref, dtype=np.float64)


@dataclass(frozen=True)
class LoadedPair:
    spec: PairSpec
    frame: NDArray[np.generic]
    reference: NDArray[np.generic]
    frame_valid: NDArray[np.bool_] | None
    footprint: geo.Polygon = field(repr=False)  # frame polygon evaluated, frame coords

    @property
    def frame_size(self) -> tuple[int, int]:
        return int(self.frame.shape[1]), int(self.frame.shape[0])

    @property
    def ref_size(self) -> tuple[int, int]:
        return int(self.reference.shape[1]), int(self.reference.shape[0])


def _as_tuple(m: geo.Matrix) -> tuple[tuple[float, float, float], ...]:
    n = geo.normalized(m)
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in n)


# ---------------------------------------------------------------- image I/O


@lru_cache(maxsize=64)
def _read_file(path: str) -> NDArray[np.generic]:
    p = Path(path)
    if not p.is_file():
        raise BenchDataError(f"image not found: {p}")
    if p.suffix.lower() in (".tif", ".tiff"):
        import rasterio

        with rasterio.open(p) as ds:
            arr = ds.read()
        out = arr[0] if arr.shape[0] == 1 else np.moveaxis(arr, 0, -1)
    else:
        try:
            out = decode_image(p.read_bytes(), str(p), radiometric=False)[0]
        except ImageReadError as exc:
            raise BenchDataError(f"cannot decode image: {exc}") from exc
    out.setflags(write=False)
    return out


def read_image(src: ImageSource) -> NDArray[np.generic]:
    """Pixels of an image source, (H, W) or (H, W, C)."""
    if len(src.paths) == 1:
        arr = _read_file(src.paths[0])
    else:
        bands = [_read_file(p) for p in src.paths]
        if any(b.ndim != 2 or b.shape != bands[0].shape for b in bands):
            raise BenchDataError(f"band files must be single-band and equal-sized: {src.paths}")
        arr = np.stack(bands, axis=-1)
    if src.window is not None:
        x, y, w, h = src.window
        if x < 0 or y < 0 or y + h > arr.shape[0] or x + w > arr.shape[1]:
            raise BenchDataError(f"window {src.window} outside image {arr.shape} {src.paths}")
        arr = arr[y:y + h, x:x + w]
    return arr


def load_pair(spec: PairSpec) -> LoadedPair:
    frame = read_image(spec.frame)
    ref = read_image(spec.reference)
    fsize = (int(frame.shape[1]), int(frame.shape[0]))
    rsize = (int(ref.shape[1]), int(ref.shape[0]))
    footprint = geo.overlap_polygon(fsize, rsize, spec.h)
    if geo.polygon_area(footprint) <= 0:
        raise BenchDataError(f"{spec.pair_id}: the ground truth puts the frame entirely outside "
                             "the reference")
    valid: NDArray[np.bool_] | None = None
    if spec.frame_valid == "overlap":
        valid = geo.rasterize(footprint, fsize, erode_px=2)
    if spec.nodata is not None:
        grey = frame if frame.ndim == 2 else frame[..., 0]
        nod = grey != spec.nodata
        valid = nod if valid is None else valid & nod
    return LoadedPair(spec, frame, ref, valid, footprint)


# ---------------------------------------------------------------- split


def load_split(path: Path = SPLITS_FILE) -> dict[str, dict[str, dict[str, Any]]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BenchDataError(f"cannot read split file {path}: {exc}") from exc
    return {k: v for k, v in data.items() if not k.startswith("_")}


def _read_matrix(path: Path, shape: tuple[int, int]) -> geo.Matrix:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise BenchDataError(f"bad ground-truth file {path}: {exc}") from exc
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise BenchDataError(f"bad ground-truth file {path}: expected {shape}, got {m.shape}")
    return m


def _srif(folder: Path, first: int, last: int) -> list[PairSpec]:
    pairs = []
    for i in range(first, last + 1):
        a = _read_matrix(folder / f"gt_{i}.txt", (2, 3))
        h = geo.inv(geo.to_corner(geo.affine_to_h(a)))
        pairs.append(PairSpec(
            f"srif/{i:03d}", "srif_optical_infrared", f"srif/{i}",
            ImageSource((str(folder / f"pair{i}_2.jpg"),)),
            ImageSource((str(folder / f"pair{i}_1.jpg"),)),
            _as_tuple(h), frame_valid="overlap"))
    return pairs


def _nirvis(folder: Path, scenes: Sequence[str]) -> list[PairSpec]:
    pairs = []
    for scene in scenes:
        sub = folder / scene
        if not sub.is_dir():
            raise BenchDataError(f"NIR-VIS-RS scene folder missing: {sub}")
        ids = sorted(int(p.stem.split("_")[1]) for p in sub.glob("GT_*.txt"))
        for i in ids:
            g = _read_matrix(sub / f"GT_{i}.txt", (3, 3))
            h = geo.inv(geo.to_corner(g))
            pairs.append(PairSpec(
                f"nirvis/{scene}/{i:02d}", "nirvis_rs", f"nirvis/{scene}/{i}",
                ImageSource((str(sub / f"NIR_TF_{i}.png"),)),
                ImageSource((str(sub / f"VIS_{i}.png"),)), _as_tuple(h)))
    return pairs


def _stgl(folder: Path) -> list[PairSpec]:
    gt_file = folder / "GT.json"
    try:
        gt = np.array(json.loads(gt_file.read_text())["homography_query_to_reference"], float)
    except (OSError, KeyError, ValueError) as exc:
        raise BenchDataError(f"bad STGL ground truth {gt_file}: {exc}") from exc
    x, y, _, _ = STGL_WINDOW
    h_ref = geo.translation(-x, -y) @ gt
    return [PairSpec("stgl/0", "stgl_boson", "stgl",
                     ImageSource((str(folder / "thermal_512.png"),)),
                     ImageSource((str(folder / "satellite_1536.png"),), STGL_WINDOW),
                     _as_tuple(h_ref))]


def _landsat(folder: Path, dataset: str, thermal: str, rgb: Sequence[str],
             windows: Sequence[tuple[int, int]], side: int) -> list[PairSpec]:
    ref = ImageSource(tuple(str(folder / b) for b in rgb))
    return [PairSpec(f"{dataset.split('_')[0]}/w{k}", dataset, dataset,
                     ImageSource((str(folder / thermal),), (x, y, side, side)), ref,
                     _as_tuple(geo.translation(x, y)))
            for k, (x, y) in enumerate(windows)]


DATASETS = ("srif_optical_infrared", "nirvis_rs", "stgl_boson", "landsat8_tir", "landsat5_tm")


def dataset_pairs(root: Path, dataset: str, selection: dict[str, Any]) -> list[PairSpec]:
    """Pairs of one built-in dataset under ``root / "cross_modal"`` (raises if absent)."""
    folder = root / "cross_modal" / dataset
    if not folder.is_dir():
        raise BenchDataError(f"dataset folder missing: {folder}")
    if dataset == "srif_optical_infrared":
        first, last = selection.get("pairs", [1, 100])
        return _srif(folder, int(first), int(last))
    if dataset == "nirvis_rs":
        return _nirvis(folder, selection.get("scenes", ["City", "Coast", "Desert"]))
    if dataset == "stgl_boson":
        return _stgl(folder)
    if dataset == "landsat8_tir":
        return _landsat(folder, dataset, "l8_B10.tif", ["l8_B4.tif", "l8_B3.tif", "l8_B2.tif"],
                        LANDSAT8_WINDOWS, LANDSAT8_FRAME)
    if dataset == "landsat5_tm":
        return _landsat(folder, dataset, f"{LANDSAT5_PREFIX}B6.TIF",
                        [f"{LANDSAT5_PREFIX}B{b}.TIF" for b in (3, 2, 1)],
                        LANDSAT5_WINDOWS, LANDSAT5_FRAME)
    raise BenchDataError(f"unknown dataset {dataset!r} (known: {', '.join(DATASETS)})")


@dataclass(frozen=True)
class PairSet:
    pairs: tuple[PairSpec, ...]
    missing: tuple[str, ...]  # human-readable reasons for skipped datasets
    split: str


def split_pairs(root: Path, split: str = "test", datasets: Sequence[str] | None = None,
                split_file: Path = SPLITS_FILE) -> PairSet:
    """Pairs of a split ("train", "test" or "all"); absent datasets are reported, not fatal."""
    table = load_split(split_file)
    unknown = sorted(set(datasets or ()) - set(DATASETS))
    if unknown:
        raise BenchDataError(f"unknown dataset(s) {unknown} (known: {', '.join(DATASETS)})")
    names = ("train", "test") if split == "all" else (split,)
    for n in names:
        if n not in table:
            raise BenchDataError(f"split {n!r} not in {split_file} (has {sorted(table)})")
    pairs: list[PairSpec] = []
    missing: list[str] = []
    for n in names:
        for dataset, selection in table[n].items():
            if datasets and dataset not in datasets:
                continue
            if not (root / "cross_modal" / dataset).is_dir():
                missing.append(f"{dataset}: folder {root / 'cross_modal' / dataset} not found")
                continue
            pairs.extend(dataset_pairs(root, dataset, selection))
    return PairSet(tuple(pairs), tuple(dict.fromkeys(missing)), split)


# ---------------------------------------------------------------- bring your own pairs


def _matrix_field(value: Any, where: str) -> geo.Matrix:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BenchDataError(f"{where}: not a numeric matrix") from exc
    if m.shape == (2, 3):
        m = geo.affine_to_h(m)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)) or abs(np.linalg.det(m)) < 1e-12:
        raise BenchDataError(f"{where}: expected an invertible 3×3 (or 2×3) matrix, "
                             f"got shape {m.shape}")
    return m


def custom_pairs(folder: Path) -> PairSet:
    """Pairs of a user folder with a ``pairs.json`` (format in docs/BENCH_DATA_FORMAT.md)."""
    gt_file = folder / "pairs.json"
    if not folder.is_dir():
        raise BenchDataError(f"pairs folder not found: {folder}")
    if not gt_file.is_file():
        raise BenchDataError(f"no ground-truth file {gt_file} (see docs/BENCH_DATA_FORMAT.md)")
    try:
        doc = json.loads(gt_file.read_text())
    except json.JSONDecodeError as exc:
        raise BenchDataError(f"{gt_file}: invalid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != CUSTOM_FORMAT:
        raise BenchDataError(f"{gt_file}: 'format' must be {CUSTOM_FORMAT!r}")
    convention = doc.get("convention", "corner")
    if convention not in ("corner", "opencv"):
        raise BenchDataError(f"{gt_file}: 'convention' must be 'corner' or 'opencv'")
    items = doc.get("pairs")
    if not isinstance(items, list) or not items:
        raise BenchDataError(f"{gt_file}: 'pairs' must be a non-empty list")
    pairs = []
    seen: set[str] = set()
    for k, item in enumerate(items):
        where = f"{gt_file}: pairs[{k}]"
        if not isinstance(item, dict):
            raise BenchDataError(f"{where}: must be an object")
        for key in ("frame", "reference", "H_frame_to_reference"):
            if key not in item:
                raise BenchDataError(f"{where}: missing {key!r}")
        pid = str(item.get("id", k))
        if pid in seen:
            raise BenchDataError(f"{where}: duplicate id {pid!r}")
        seen.add(pid)
        h = _matrix_field(item["H_frame_to_reference"], f"{where}.H_frame_to_reference")
        if convention == "opencv":
            h = geo.to_corner(h)
        srcs = []
        for key in ("frame", "reference"):
            rel = item[key]
            paths = tuple(str(folder / r) for r in (rel if isinstance(rel, list) else [rel]))
            for p in paths:
                if not Path(p).is_file():
                    raise BenchDataError(f"{where}: {key} file not found: {p}")
            srcs.append(ImageSource(paths))
        nodata = item.get("frame_nodata")
        if nodata is not None and not isinstance(nodata, int | float):
            raise BenchDataError(f"{where}: 'frame_nodata' must be a number")
        pairs.append(PairSpec(f"custom/{pid}", "custom", str(item.get("scene", pid)),
                              srcs[0], srcs[1], _as_tuple(h),
                              frame_valid="overlap" if item.get("frame_valid") == "overlap"
                              else "all",
                              nodata=None if nodata is None else float(nodata)))
    return PairSet(tuple(pairs), (), "custom")

