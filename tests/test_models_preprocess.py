import numpy as np
import pytest

from models.errors import ImageInputError
from models.preprocess import normalize, to_grey


def test_rgb_becomes_luma_grey() -> None:
    img = np.zeros((4, 4, 3), np.uint8)
    img[..., 1] = 200
    assert np.allclose(to_grey(img), 0.587 * 200, atol=1e-3)


def test_rgba_ignores_alpha() -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    rgba = np.dstack([rgb, np.zeros((8, 8), np.uint8)])
    assert np.array_equal(to_grey(rgb), to_grey(rgba))


@pytest.mark.parametrize("dtype,scale", [(np.uint8, 255), (np.uint16, 65535), (np.float32, 1e3)])
def test_stretch_is_dtype_independent(dtype: type, scale: float) -> None:
    base = np.linspace(0, 1, 64 * 64).reshape(64, 64)
    out = normalize((base * scale).astype(dtype))
    ref = normalize((base * 255).astype(np.uint8))
    assert out.dtype == np.float32
    assert out.min() >= 0.0 and out.max() <= 1.0
    assert np.abs(out - ref).max() < 0.02


def test_16bit_radiometric_narrow_range_is_stretched() -> None:
    # real radiometric frames occupy a few hundred DN of the 16-bit range
    rng = np.random.default_rng(1)
    img = (22000 + rng.normal(0, 80, (64, 80))).astype(np.uint16)
    out = normalize(img)
    assert out.std() > 0.15


def test_invalid_pixels_are_zero_and_ignored() -> None:
    img = np.full((10, 10), 100.0, np.float32)
    img[:5] = np.linspace(0, 50, 50).reshape(5, 10)
    img[0, 0] = np.nan
    valid = np.ones((10, 10), bool)
    valid[5:] = False
    out = normalize(img, valid)
    assert np.all(out[5:] == 0) and out[0, 0] == 0
    assert out[:5].max() == pytest.approx(1.0)


def test_constant_image_is_all_zero() -> None:
    assert not normalize(np.full((8, 8), 7, np.uint16)).any()


def test_bad_shapes_raise() -> None:
    with pytest.raises(ImageInputError):
        to_grey(np.zeros((2, 2, 2, 2)))
    with pytest.raises(ImageInputError):
        normalize(np.zeros((4, 4)), np.ones((3, 3), bool))


@pytest.mark.parametrize("dtype,high", [(np.uint8, 256), (np.uint16, 65536), (np.int16, 3000),
                                        (np.int16, -1), (np.float32, 1)])
def test_percentiles_from_a_histogram_equal_numpys(dtype: type, high: int) -> None:
    """8/16-bit integers go through a histogram; the result is ``np.percentile``'s (linear
    interpolation), for any size, negative integers and floats included."""
    from models.preprocess import percentiles_of

    rng = np.random.default_rng(1)
    for n in (1, 2, 7, 1000, 200_001):
        if high == -1:
            v = rng.integers(-500, 500, n).astype(dtype)
        elif high == 1:
            v = rng.random(n).astype(dtype)
        else:
            v = rng.integers(0, high, n).astype(dtype)
        got = percentiles_of(v, (1.0, 99.0))
        np.testing.assert_allclose(got, np.percentile(v, (1.0, 99.0)), rtol=1e-6, atol=1e-6)


def test_an_8_bit_frame_normalizes_as_its_float_copy() -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (120, 90)).astype(np.uint8)
    valid = rng.random((120, 90)) > 0.1
    for mask in (None, valid):
        np.testing.assert_allclose(normalize(img, mask), normalize(img.astype(np.float64), mask),
                                   atol=1e-6)
