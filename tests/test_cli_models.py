"""`irfix extract` / `irfix match` end to end through the console entry point."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from models.registry import DEFAULT_MODEL, MODELS


def irfix(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def weights() -> str:
    if not MODELS[DEFAULT_MODEL].path.exists():
        pytest.skip("default model weights not shipped yet")
    return DEFAULT_MODEL


@pytest.fixture(scope="module")
def aerial_pair(tmp_path_factory: pytest.TempPathFactory, shared_data: Path,
                ) -> tuple[Path, Path, np.ndarray]:
    """A real aerial image (16-bit PNG) and a rotated, tilted copy with the truth."""
    import rasterio

    with rasterio.open(shared_data / "geotiff" / "rasterio" / "cogeo.tif") as src:
        rgb = np.transpose(src.read([1, 2, 3], window=((200, 712), (200, 712))), (1, 2, 0))
    H = np.array([[0.92, -0.18, 40.0], [0.2, 0.95, 10.0], [1e-4, 5e-5, 1.0]])
    frame = cv2.warpPerspective(rgb, np.linalg.inv(H), (512, 512))  # frame px → ref px = H
    grey16 = (cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257)
    out = tmp_path_factory.mktemp("pair")
    ref_path, frame_path = out / "ref.png", out / "frame16.png"
    cv2.imwrite(str(ref_path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(frame_path), grey16)
    return ref_path, frame_path, H


def test_extract_writes_npz(weights: str, aerial_pair: tuple[Path, Path, np.ndarray],
                            tmp_path: Path) -> None:
    out = tmp_path / "f.npz"
    r = irfix("extract", str(aerial_pair[1]), "--max-keypoints", "300", "--out", str(out))
    assert r.returncode == 0, r.stderr
    data = np.load(out)
    assert data["x"].shape == (300,) and data["descriptors"].shape == (300, 128)
    assert data["descriptors"].dtype == np.float32


def test_match_recovers_known_homography(weights: str,
                                         aerial_pair: tuple[Path, Path, np.ndarray]) -> None:
    ref, frame, H = aerial_pair
    r = irfix("match", str(ref), str(frame), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"homography", "inliers", "matches", "time_ms", "refined"}
    assert out["homography"] is not None, out
    est = np.array(out["homography"])
    # OpenCV warps use pixel centres; both conventions agree to < 1 px here
    c = np.array([[[0, 0], [512, 0], [512, 512], [0, 512]]], np.float64)
    err = np.linalg.norm(cv2.perspectiveTransform(c, est) - cv2.perspectiveTransform(c, H),
                         axis=2)
    assert err.mean() < 4.0, (err, out)


def test_match_rotation_step_finds_a_frame_turned_upside_down(
        weights: str, aerial_pair: tuple[Path, Path, np.ndarray], tmp_path: Path) -> None:
    ref, frame, H = aerial_pair
    upside_down = tmp_path / "frame180.png"
    cv2.imwrite(str(upside_down), cv2.rotate(cv2.imread(str(frame), cv2.IMREAD_UNCHANGED),
                                             cv2.ROTATE_180))
    flip = np.array([[-1.0, 0, 512], [0, -1, 512], [0, 0, 1]])  # turned px → frame px
    plain = json.loads(irfix("match", str(ref), str(upside_down), "--json").stdout)
    assert plain["homography"] is None and "rotation_deg" not in plain
    r = irfix("match", str(ref), str(upside_down), "--json", "--rotation-step", "90")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["rotation_deg"] == 180.0 and out["homography"] is not None, out
    c = np.array([[[0, 0], [512, 0], [512, 512], [0, 512]]], np.float64)
    err = np.linalg.norm(cv2.perspectiveTransform(c, np.array(out["homography"]))
                         - cv2.perspectiveTransform(c, H @ flip), axis=2)
    assert err.mean() < 4.0, (err, out)
    bad = irfix("match", str(ref), str(upside_down), "--rotation-step", "50")
    assert bad.returncode == 2 and "does not divide" in bad.stderr


def test_match_max_scale_finds_a_frame_at_half_the_resolution(
        weights: str, aerial_pair: tuple[Path, Path, np.ndarray], tmp_path: Path) -> None:
    ref, frame, H = aerial_pair
    half = tmp_path / "frame-half.png"  # the frame seen from twice the altitude
    cv2.imwrite(str(half), cv2.resize(cv2.imread(str(frame), cv2.IMREAD_UNCHANGED), (256, 256),
                                      interpolation=cv2.INTER_AREA))
    grow = np.diag([2.0, 2.0, 1.0])  # half-size px → frame px
    r = irfix("match", str(ref), str(half), "--json", "--max-scale", "2")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["scale"] in (2 ** 0.5, 2.0) and out["homography"] is not None, out
    c = np.array([[[0, 0], [256, 0], [256, 256], [0, 256]]], np.float64)
    err = np.linalg.norm(cv2.perspectiveTransform(c, np.array(out["homography"]))
                         - cv2.perspectiveTransform(c, H @ grow), axis=2)
    assert err.mean() < 6.0, (err, out)
    bad = irfix("match", str(ref), str(half), "--max-scale", "0.5")
    assert bad.returncode == 2 and "--max-scale" in bad.stderr


@pytest.mark.parametrize("flag, value", [("--threshold-px", "0"), ("--refit-px", "-1"),
                                         ("--min-inliers", "3")])
def test_match_rejects_out_of_range_geometry_options(flag: str, value: str,
                                                     tmp_path: Path) -> None:
    img = tmp_path / "img.png"
    cv2.imwrite(str(img), np.zeros((64, 64), np.uint8))
    r = irfix("match", str(img), str(img), "--json", flag, value)
    assert r.returncode == 2 and flag in r.stderr and not r.stdout


def test_unreadable_input_fails_cleanly(tmp_path: Path) -> None:
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    r = irfix("match", str(bad), str(bad), "--json")
    assert r.returncode == 2 and "error" in r.stderr and str(bad) in r.stderr
    empty = tmp_path / "empty.tif"
    empty.write_bytes(b"")
    r = irfix("extract", str(empty), "--out", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and "empty" in r.stderr
    assert not (tmp_path / "x.npz").exists()
    r = irfix("extract", str(tmp_path / "missing.png"), "--out", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and "no such file" in r.stderr
