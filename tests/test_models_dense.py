"""Dense registration (models.dense): maps, FFT correlation, the hypothesis search, bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from models.dense import (
    MIND_OFFSETS,
    DenseConfig,
    cfog_map,
    correlate,
    mind_map,
    register_dense,
    subpixel,
    window_spectrum,
)
from models.errors import ImageInputError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def texture(h: int, w: int, seed: int = 0) -> NDArray[np.uint8]:
    """Fields, roads and blobs at several scales (no repeating pattern)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (2.0, 6.0, 16.0):
        img += cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), sigma) \
            * sigma
    for _ in range(25):
        p0 = tuple(int(v) for v in rng.integers(0, [w, h]))
        p1 = tuple(int(v) for v in rng.integers(0, [w, h]))
        cv2.line(img, p0, p1, float(img.max()), int(rng.integers(2, 6)))
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def view(world: NDArray[np.uint8], centre: tuple[float, float], size: int, turn_deg: float,
         scale: float) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """A frame of ``world`` around ``centre``, its content turned counter-clockwise by
    ``turn_deg`` and magnified by ``scale``, with contrast inverted (another modality)."""
    m = cv2.getRotationMatrix2D(centre, turn_deg, scale)
    m[:, 2] += [size / 2 - centre[0], size / 2 - centre[1]]
    frame = cv2.warpAffine(world, m, (size, size))
    valid = cv2.warpAffine(np.ones_like(world), m, (size, size)) > 0
    return (255 - frame).astype(np.uint8), valid


def centre_of(matrix: NDArray[np.float64], size: int) -> NDArray[np.float64]:
    c = matrix @ np.array([size / 2, size / 2, 1.0])
    return c[:2] / c[2]


def test_structure_map_is_unit_length_and_ignores_affine_intensity_changes() -> None:
    """MIND describes self-similarity: a contrast flip, gain and offset leave it unchanged."""
    img = texture(96, 128).astype(np.float32) / 255
    a = mind_map(img)
    assert a.shape == (8, 96, 128) and a.dtype == np.float32
    norms = np.sqrt((a ** 2).sum(axis=0))
    np.testing.assert_allclose(norms, 1.0, atol=1e-5)
    np.testing.assert_allclose(a, mind_map(1.0 - img), atol=1e-5)
    np.testing.assert_allclose(a, mind_map(0.4 * img + 0.3), atol=1e-4)


def test_structure_map_follows_the_image() -> None:
    """A shifted image gives the shifted map (away from the border), and an edge makes the
    neighbours across it dissimilar: the channels pointing across are the smallest there."""
    img = texture(80, 90, seed=3).astype(np.float32) / 255
    a, b = mind_map(img), mind_map(np.roll(img, (5, 7), axis=(0, 1)))
    diff = np.abs(a[:, 10:60, 10:70] - b[:, 15:65, 17:77])
    # equal but where the floor (a whole-image percentile, which the wrapped border moves) binds
    assert np.median(diff) < 1e-6 and diff.max() < 0.03
    step = np.zeros((40, 40), np.float32)
    step[:, 20:] = 1.0
    m = mind_map(step)[:, 20, 19]  # just left of a vertical edge
    across = [k for k, (dx, _) in enumerate(MIND_OFFSETS) if dx > 0]
    along = [k for k, (dx, _) in enumerate(MIND_OFFSETS) if dx == 0]
    assert m[across].max() < m[along].min()


def test_cfog_map_is_unit_length_and_ignores_contrast_inversion() -> None:
    img = texture(96, 128).astype(np.float32) / 255
    a, b = cfog_map(img), cfog_map(1.0 - img)
    assert a.shape == (9, 96, 128) and a.dtype == np.float32
    norms = np.sqrt((a ** 2).sum(axis=0))
    assert np.all(norms <= 1.0 + 1e-5) and np.median(norms) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_correlate_finds_a_masked_template_at_its_offset() -> None:
    world = mind_map(texture(160, 200, seed=1).astype(np.float32) / 255)
    template = world[:, 40:90, 70:130].copy()
    mask = np.ones(template.shape[1:], bool)
    mask[:10, :10] = False  # a corner without data: must not matter
    template[:, ~mask] = 5.0
    surface = correlate(template, mask, window_spectrum(world, template.shape[1:]))
    assert surface.shape == (160 - 50 + 1, 200 - 60 + 1)
    iy, ix = np.unravel_index(int(np.argmax(surface)), surface.shape)
    assert (iy, ix) == (40, 70)
    assert surface[iy, ix] == pytest.approx(1.0, abs=0.05)
    assert np.all(surface <= 1.0 + 1e-3)


def test_correlate_is_the_masked_ncc_at_every_valid_offset() -> None:
    """The FFT surface equals the NCC summed directly over the template's mask, offset by
    offset (so no circular wrap reaches the valid offsets, whatever the FFT size)."""
    world = mind_map(texture(70, 90, seed=2).astype(np.float32) / 255)
    template = world[:, 20:45, 30:62].copy() + 0.05
    mask = np.ones(template.shape[1:], bool)
    mask[:6, -8:] = False
    spec = window_spectrum(world, template.shape[1:])
    surface = correlate(template, mask, spec)
    m = mask.astype(np.float32)
    t = (template - (template * m).sum(axis=(1, 2), keepdims=True) / m.sum()) * m
    h, w = template.shape[1:]
    num = np.zeros(surface.shape)
    den = np.zeros(surface.shape)
    for y in range(surface.shape[0]):
        for x in range(surface.shape[1]):
            patch = spec.values[:, y:y + h, x:x + w]
            num[y, x] = float((t * patch).sum())
            den[y, x] = float(((patch ** 2).sum(axis=0) * m).sum())
    floor = 0.05 * float(np.median(den))
    direct = num / (np.sqrt((t ** 2).sum()) * np.sqrt(np.maximum(den, floor)))
    np.testing.assert_allclose(surface, direct, atol=2e-4)


def test_subpixel_recovers_the_vertex_of_a_parabola() -> None:
    y, x = np.mgrid[0:9, 0:9].astype(np.float32)
    surface = -((y - 4.3) ** 2) - (x - 3.8) ** 2
    assert subpixel(surface, 4, 4) == pytest.approx((4.3, 3.8), abs=1e-3)


@pytest.mark.parametrize(("turn_deg", "scale"), [(0.0, 1.0), (7.0, 1.06), (-8.0, 0.93)])
def test_register_dense_places_a_turned_scaled_inverted_frame(turn_deg: float,
                                                              scale: float) -> None:
    world = texture(520, 520, seed=2)
    truth = (270.0, 250.0)
    frame, valid = view(world, truth, 192, turn_deg, scale)
    res = register_dense(frame, world, frame_valid=valid)
    assert res is not None
    err = np.hypot(*(centre_of(res.matrix, 192) - truth))
    assert err < 2.0, (err, res)
    # the frame was turned counter-clockwise; the stage turns it back clockwise
    assert abs(res.rotation_deg - turn_deg) <= 3.0
    assert abs(res.scale - 1.0 / scale) <= 0.04
    assert res.subwindows_agree >= 6 and res.peak > res.second


def test_register_dense_refuses_featureless_and_tiny_frames() -> None:
    world = texture(300, 300)
    assert register_dense(np.full((96, 96), 77, np.uint8), world) is None
    with pytest.raises(ImageInputError, match="smaller than 32"):
        register_dense(np.zeros((20, 90), np.uint8), world)
    res = register_dense(world[:200, :200], world[:150, :150])  # larger than the window
    assert res is None


def test_register_dense_window_without_data_gives_no_placement_there() -> None:
    world = texture(400, 400, seed=4)
    frame = (255 - world[100:228, 150:278]).astype(np.uint8)
    valid = np.ones(world.shape, bool)
    valid[:, 300:] = False  # right strip: no data
    res = register_dense(frame, world, window_valid=valid)
    assert res is not None
    assert np.hypot(*(centre_of(res.matrix, 128) - (214, 164))) < 2.0


@pytest.mark.realdata
def test_stgl_night_thermal_frames_are_placed_within_the_pairs_registration() -> None:
    base = SHARED / "cross_modal" / "stgl_boson"
    if not base.exists():
        pytest.skip(f"real data not present: {base}")
    sat = cv2.cvtColor(cv2.imread(str(base / "satellite_1536.png")), cv2.COLOR_BGR2RGB)
    thermal = cv2.imread(str(base / "thermal_512.png"), cv2.IMREAD_GRAYSCALE)
    errors = []
    for k in range(6):  # north-up frames, prior 50 m off; GT.json is ±8 px
        cx, cy = 150 + 40 * k, 160 + 35 * k
        frame = thermal[cy - 128:cy + 128, cx - 128:cx + 128]
        px, py = 512 + cx + 40, 512 + cy - 30
        x0, y0 = px - 330, py - 330
        res = register_dense(frame, sat[y0:y0 + 660, x0:x0 + 660], config=DenseConfig())
        assert res is not None
        got = centre_of(res.matrix, 256) + np.array([x0, y0])
        errors.append(float(np.hypot(got[0] - 512 - cx, got[1] - 512 - cy)))
    assert np.median(errors) < 10.0, errors
    assert sum(e < 15.0 for e in errors) >= 5, errors


def test_register_dense_keeps_the_map_whose_peak_stands_out_more() -> None:
    """Each configured map is searched; the result is the one with the higher PSR, and says
    which map it came from."""
    world = texture(400, 400, seed=5)
    frame, valid = view(world, (210.0, 190.0), 160, 4.0, 1.03)
    alone = {m: register_dense(frame, world, frame_valid=valid,
                               config=DenseConfig(maps=(m,))) for m in ("mind", "cfog")}
    both = register_dense(frame, world, frame_valid=valid)
    assert all(r is not None for r in alone.values()) and both is not None
    winner = max(alone, key=lambda m: alone[m].psr)  # type: ignore[union-attr]
    assert both.map == winner and both.psr == pytest.approx(alone[winner].psr)  # type: ignore[union-attr]
    for m, r in alone.items():
        assert r is not None and r.map == m
        assert np.hypot(*(centre_of(r.matrix, 160) - (210.0, 190.0))) < 2.0, m
    with pytest.raises(ValueError, match="unknown dense maps"):
        register_dense(frame, world, config=DenseConfig(maps=("hog",)))
