"""models.odometry: frame-to-frame motion and its ground displacement (synthetic + H20T)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from models.errors import ImageInputError
from models.homography import corner_to_index
from models.odometry import (
    FrameMotion,
    OdometryConfig,
    Stretch,
    frame_features,
    frame_motion,
    ground_displacement,
    gsd_from_range,
    joint_stretch,
    motion_between,
    stretch_of,
)

SIZE = (640, 512)  # frame width, height


@pytest.fixture(scope="module")
def texture() -> NDArray[np.float32]:
    """A 1400² multi-scale random texture in [0, 1]."""
    rng = np.random.default_rng(3)
    noise = rng.normal(size=(1400, 1400)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 2.0) + 2.0 * cv2.GaussianBlur(noise, (0, 0), 6.0)
    tex -= tex.min()
    return np.asarray(tex / tex.max(), np.float32)


def render(tex: NDArray[np.float32], centre: tuple[float, float], rotation_deg: float = 0.0,
           scale: float = 1.0) -> NDArray[np.float32]:
    """A frame centred on ``centre`` (texture px), turned clockwise on screen by
    ``rotation_deg``, ``scale`` texture px per frame px."""
    w, h = SIZE
    t = math.radians(rotation_deg)
    lin = scale * np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    m = np.eye(3)
    m[:2, :2] = lin
    m[:2, 2] = np.array(centre) - lin @ np.array([w / 2, h / 2])  # frame px → texture px
    out = cv2.warpAffine(tex, corner_to_index(m)[:2], SIZE,
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return np.asarray(out, np.float32)


def as_uint8(x: NDArray[np.float32]) -> NDArray[np.uint8]:
    return (x * 255).astype(np.uint8)


def ok(result: FrameMotion | str) -> FrameMotion:
    assert not isinstance(result, str), result
    return result


def test_translation_uint8(texture: NDArray[np.float32]) -> None:
    a = as_uint8(render(texture, (700, 700)))
    b = as_uint8(render(texture, (712.5, 660)))
    m = ok(frame_motion(a, b))
    np.testing.assert_allclose(m.shift_px, [12.5, -40.0], atol=0.3)
    assert abs(m.rotation_deg) < 0.2 and abs(m.scale - 1) < 0.005
    assert m.inliers >= 50 and m.rmse_px < 1.5


def test_rotation_sign_and_scale(texture: NDArray[np.float32]) -> None:
    a = as_uint8(render(texture, (700, 700)))
    b = as_uint8(render(texture, (680, 730), rotation_deg=8.0, scale=1.05))
    m = ok(frame_motion(a, b))
    assert m.rotation_deg == pytest.approx(8.0, abs=0.2)  # clockwise positive
    assert m.scale == pytest.approx(1.05, abs=0.01)
    np.testing.assert_allclose(m.shift_px, [-20.0, 30.0], atol=0.5)
    w, h = SIZE
    centre = m.matrix @ np.array([w / 2, h / 2, 1.0])
    np.testing.assert_allclose(centre[:2] / centre[2] - [w / 2, h / 2], m.shift_px, atol=1e-9)


def test_uint16_frames_share_one_stretch(texture: NDArray[np.float32]) -> None:
    def raw(x: NDArray[np.float32]) -> NDArray[np.uint16]:  # a 16-bit radiometric range
        return (15000 + 1500 * x).astype(np.uint16)

    a, b = raw(render(texture, (700, 700))), raw(render(texture, (690, 650), rotation_deg=-3))
    m = ok(frame_motion(a, b))
    np.testing.assert_allclose(m.shift_px, [-10.0, -50.0], atol=0.4)
    assert m.rotation_deg == pytest.approx(-3.0, abs=0.2)
    sa, sb = joint_stretch(a, np.asarray(a + 100, np.uint16))
    assert float(sb.mean()) > float(sa.mean()) + 0.02  # warmer stays brighter: no re-stretch


def test_float_input(texture: NDArray[np.float32]) -> None:
    a, b = render(texture, (700, 700)) * 40.0 - 5.0, render(texture, (705, 690)) * 40.0 - 5.0
    np.testing.assert_allclose(ok(frame_motion(a, b)).shift_px, [5.0, -10.0], atol=0.3)


def test_featureless_pair_gives_a_reason() -> None:
    flat = np.full(SIZE[::-1], 15500, np.uint16)
    ramp = np.tile(np.linspace(0, 255, SIZE[0]).astype(np.uint8), (SIZE[1], 1))
    assert isinstance(frame_motion(flat, flat), str)
    assert isinstance(frame_motion(ramp, ramp), str)


def test_unrelated_frames_give_a_reason(texture: NDArray[np.float32]) -> None:
    noise = np.random.default_rng(4).normal(size=texture.shape).astype(np.float32)
    other = cv2.GaussianBlur(noise, (0, 0), 2.0) + 2.0 * cv2.GaussianBlur(noise, (0, 0), 6.0)
    other = (other - other.min()) / (other.max() - other.min())  # same statistics, other ground
    result = frame_motion(as_uint8(render(texture, (700, 700))),
                          as_uint8(render(other, (700, 700))))
    assert isinstance(result, str) and "featureless" not in result


def test_too_small_or_not_2d_raises() -> None:
    with pytest.raises(ImageInputError, match="sides"):
        frame_motion(np.zeros((20, 20), np.uint8), np.zeros((20, 20), np.uint8))
    with pytest.raises(ImageInputError, match="2-D"):
        frame_motion(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64), np.uint8))


def test_shift_covariance_follows_the_residuals(texture: NDArray[np.float32]) -> None:
    rng = np.random.default_rng(1)
    a, b = render(texture, (700, 700)), render(texture, (710, 680))
    noisy_b = np.clip(b + rng.normal(0, 0.08, b.shape).astype(np.float32), 0, 1)
    clean = ok(frame_motion(as_uint8(a), as_uint8(b)))
    noisy = ok(frame_motion(as_uint8(a), as_uint8(noisy_b)))
    for m in (clean, noisy):
        assert np.all(np.linalg.eigvalsh(m.shift_cov_px2) > 0)
    assert np.trace(noisy.shift_cov_px2) > 2 * np.trace(clean.shift_cov_px2)
    assert noisy.rmse_px > clean.rmse_px


def _motion(shift_px: tuple[float, float], cov_px2: float = 0.0) -> FrameMotion:
    m = np.eye(3)
    m[:2, 2] = shift_px
    return FrameMotion(m, np.array(shift_px), 0.0, 1.0, cov_px2 * np.eye(2), 100, 0.5)


@pytest.mark.parametrize(("heading_deg", "shift_px", "east_north_m"), [
    (0.0, (0.0, -100.0), (0.0, 10.0)),  # up is north
    (0.0, (100.0, 0.0), (10.0, 0.0)),  # right is east
    (90.0, (0.0, -100.0), (10.0, 0.0)),  # up is east
    (90.0, (100.0, 0.0), (0.0, -10.0)),  # right is south
    (180.0, (0.0, -100.0), (0.0, -10.0)),
    (30.0, (0.0, -100.0), (5.0, 10 * math.cos(math.radians(30)))),
])
def test_ground_displacement_conventions(heading_deg: float, shift_px: tuple[float, float],
                                         east_north_m: tuple[float, float]) -> None:
    g = ground_displacement(_motion(shift_px), heading_deg, 0.1, heading_sigma_deg=0.0,
                            gsd_rel_sigma=0.0)
    assert (g.d_east_m, g.d_north_m) == pytest.approx(east_north_m, abs=1e-9)


def test_ground_covariance_grows_with_distance() -> None:
    def cov(shift_y: float, heading_sigma: float, gsd_sigma: float) -> NDArray[np.float64]:
        return ground_displacement(_motion((0.0, shift_y), cov_px2=1.0), 0.0, 0.1,
                                   heading_sigma_deg=heading_sigma,
                                   gsd_rel_sigma=gsd_sigma).cov_m2

    base = 0.1 ** 2  # 1 px² of shift at 0.1 m/px
    near, far = cov(-50.0, 2.0, 0.0), cov(-100.0, 2.0, 0.0)  # moving north: east is across
    assert near[0, 0] - base == pytest.approx((5 * math.radians(2)) ** 2)
    assert far[0, 0] - base == pytest.approx(4 * (near[0, 0] - base))
    assert far[1, 1] == pytest.approx(base)  # the heading adds nothing along the step
    along = cov(-100.0, 0.0, 0.1)
    assert along[1, 1] - base == pytest.approx(1.0) and along[0, 0] == pytest.approx(base)


def test_gsd_from_range_matches_the_service_formula() -> None:
    from service.engine import frame_gsd_m

    assert gsd_from_range(640, 95.0, 31.76) == pytest.approx(frame_gsd_m(640, 95.0, 31.76))
    assert gsd_from_range(640, 95.0, 31.76) == pytest.approx(0.0845, abs=2e-4)


def test_h20t_consecutive_frames(shared_data: Path) -> None:
    from service.rjpeg import decode_rjpeg

    base = shared_data / "uav_thermal" / "h20t_leipzig"
    table = base / "trajectory_from_xmp.csv"
    if not table.is_file():
        pytest.skip(f"H20T sequence not present: {table}")
    with table.open(newline="") as fh:
        rows = list(csv.DictReader(fh))[:3]
    frames = [decode_rjpeg((base / r["file"]).read_bytes()) for r in rows]
    assert all(f is not None and f.dtype == np.uint16 for f in frames)
    k = math.pi / 180 * 6_371_008.8
    lat0 = math.radians(float(rows[0]["GpsLatitude"]))
    for i in range(2):
        m = ok(frame_motion(frames[i], frames[i + 1], OdometryConfig()))  # type: ignore[arg-type]
        assert m.inliers >= 30 and abs(m.rotation_deg) < 2 and abs(m.scale - 1) < 0.05
        assert -115 < m.shift_px[1] < -80 and abs(m.shift_px[0]) < 20  # flying up the image
        gsd = gsd_from_range(640, float(rows[i]["LRFTargetDistance"]), 31.76)
        g = ground_displacement(m, float(rows[i]["GimbalYawDegree"]), gsd,
                                heading_sigma_deg=2.0, gsd_rel_sigma=0.1)
        east = (float(rows[i + 1]["GpsLongitude"]) - float(rows[i]["GpsLongitude"])) * k * \
            math.cos(lat0)
        north = (float(rows[i + 1]["GpsLatitude"]) - float(rows[i]["GpsLatitude"])) * k
        assert math.hypot(g.d_east_m - east, g.d_north_m - north) < 1.0


def test_a_sequence_reuses_features_under_one_stretch(texture: NDArray[np.float32]) -> None:
    """Three raw 16-bit frames: the first pair's joint stretch covers the third frame, so the
    middle frame's features serve both pairs and the steps are those of frame_motion."""
    raw = [(1000 + 3000 * render(texture, (700 + 10 * k, 700 - 30 * k))).astype(np.uint16)
           for k in range(3)]
    s01 = stretch_of(raw[0], raw[1])
    assert s01.covers(stretch_of(raw[2]))
    assert not Stretch(0.0, 100.0).covers(Stretch(-40.0, 100.0))
    f0, f1 = frame_features(raw[0], s01), frame_features(raw[1], s01)
    f2 = frame_features(raw[2], f1.stretch)
    for fa, fb, (a, b) in ((f0, f1, raw[:2]), (f1, f2, raw[1:])):
        step = ok(motion_between(fa, fb))
        np.testing.assert_allclose(step.shift_px, [10.0, -30.0], atol=0.3)
        np.testing.assert_allclose(step.shift_px, ok(frame_motion(a, b)).shift_px, atol=0.3)


def test_the_jackknife_is_the_delete_one_cell_refit() -> None:
    """_jackknife_cov's Gauss-Newton steps give the covariance of refitting the homography
    without each cell (the brute-force jackknife), on spatially correlated residuals."""
    from models.odometry import _jackknife_cov

    rng = np.random.default_rng(3)
    truth = np.array([[0.99, -0.05, 12.0], [0.05, 1.01, -7.0], [1e-5, -2e-5, 1.0]])
    pb = rng.uniform(0, [640, 512], size=(300, 2))
    mapped = np.c_[pb, np.ones(len(pb))] @ truth.T
    pa = mapped[:, :2] / mapped[:, 2:] + rng.normal(0, 0.7, pb.shape) + 0.8 * np.sin(pb / 90)
    fit, _ = cv2.findHomography(pb, pa, 0)
    centre = np.array([320.0, 256.0])
    cell = np.clip((pb / [640, 512] * 4).astype(int), 0, 3) @ [1, 4]
    centres = []
    for c in np.unique(cell):
        h, _ = cv2.findHomography(pb[cell != c], pa[cell != c], 0)
        p = h @ [*centre, 1.0]
        centres.append(p[:2] / p[2])
    d = np.array(centres) - np.mean(centres, axis=0)
    brute = (len(d) - 1) / len(d) * d.T @ d
    fast = _jackknife_cov(np.asarray(fit, np.float64), pb, pa, centre, (640, 512), 4)
    assert fast is not None
    np.testing.assert_allclose(fast, brute, rtol=0.05, atol=1e-4)
