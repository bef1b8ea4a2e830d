"""Frame decoding from uploaded bytes: 8/16-bit PNG and TIFF, JPEG, DJI R-JPEG; bad input."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.imageio import ImageReadError, decode_image, read_image
from service.rjpeg import decode_rjpeg, jpeg_segments

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def encoded(ext: str, img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize(("ext", "dtype"), [(".png", np.uint8), (".png", np.uint16),
                                            (".tif", np.uint16), (".jpg", np.uint8)])
def test_formats(ext: str, dtype: type) -> None:
    img = (np.arange(64 * 80).reshape(64, 80) % 251).astype(dtype) * (100 if dtype == np.uint16
                                                                       else 1)
    out, how = decode_image(encoded(ext, img), f"x{ext}")
    assert out.shape == (64, 80) and out.dtype == dtype
    assert how == ("rasterio" if ext == ".tif" else "opencv")
    assert ext == ".jpg" or np.array_equal(out, img)  # JPEG is lossy


@pytest.mark.parametrize("bands", [1, 3, 4, 5])
def test_multiband_uint16_tiff_keeps_its_bands(bands: int) -> None:
    from rasterio.io import MemoryFile

    arr = np.random.default_rng(bands).integers(0, 4000, (bands, 64, 80)).astype(np.uint16)
    with MemoryFile() as mem:
        with mem.open(driver="GTiff", width=80, height=64, count=bands, dtype="uint16") as ds:
            ds.write(arr)
        data = mem.read()
    out, how = decode_image(data, "rgbn.tif")
    want = arr[0] if bands == 1 else np.moveaxis(arr[:4], 0, -1)  # at most 4 bands are kept
    assert how == "rasterio" and np.array_equal(out, want)


def test_float_geotiff_goes_through_rasterio() -> None:
    rasterio = pytest.importorskip("rasterio")
    from rasterio.io import MemoryFile

    data = np.random.default_rng(0).random((2, 40, 50)).astype(np.float32)
    with MemoryFile() as mem:
        with mem.open(driver="GTiff", width=50, height=40, count=2, dtype="float32") as ds:
            ds.write(data)
        raw = mem.read()
    assert rasterio is not None
    out, _ = decode_image(raw, "two-band.tif")
    assert out.shape[:2] == (40, 50)


@pytest.mark.parametrize(("data", "words"), [
    (b"", "empty"), (b"GIF89a not really", "not an image"),
    (encoded(".png", np.zeros((40, 40), np.uint8))[:-30], "truncated"),
    (encoded(".jpg", np.zeros((40, 40), np.uint8))[:200], "truncated"),
    (encoded(".png", np.zeros((8, 8), np.uint8)), "16×16"),
])
def test_bad_uploads_name_the_problem(data: bytes, words: str) -> None:
    with pytest.raises(ImageReadError, match=words) as info:
        decode_image(data, "up.bin")
    assert "up.bin" in str(info.value)


def test_read_image_keeps_its_behaviour(tmp_path: Path) -> None:
    path = tmp_path / "f.png"
    path.write_bytes(encoded(".png", np.full((32, 32, 3), 7, np.uint8)))
    assert read_image(path).shape == (32, 32, 3)
    with pytest.raises(ImageReadError, match="no such file"):
        read_image(tmp_path / "missing.png")
    assert issubclass(ImageReadError, ValueError)


def test_real_dji_rjpeg_gives_the_raw_radiometric_frame() -> None:
    folder = SHARED / "uav_thermal" / "h20t_leipzig"
    files = sorted(folder.glob("*_T.JPG")) if folder.is_dir() else []
    if not files:
        pytest.skip(f"real data not present: {folder}")
    data = files[0].read_bytes()
    raw = decode_rjpeg(data)
    assert raw is not None and raw.shape == (512, 640) and raw.dtype == np.uint16
    assert int(np.percentile(raw, 99)) - int(np.percentile(raw, 1)) > 100
    out, how = decode_image(data, files[0].name)
    assert how == "rjpeg" and out.dtype == np.uint16
    palette, how = decode_image(data, files[0].name, radiometric=False)
    assert how == "opencv" and palette.dtype == np.uint8


def test_plain_jpeg_is_not_rjpeg() -> None:
    data = encoded(".jpg", np.zeros((32, 32), np.uint8))
    assert decode_rjpeg(data) is None and jpeg_segments(b"not a jpeg") == []
    assert isinstance(io.BytesIO(data).read(2), bytes)
