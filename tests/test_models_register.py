"""models.register: the one registration entry point (hypotheses → verify → check → refine)."""

from __future__ import annotations

import numpy as np
import pytest

from lab.bench.synthetic import texture
from models.homography import HomographyConfig
from models.match import Matches, match_features
from models.refine import RefineConfig
from models.register import RegisterConfig, register_frame, verify
from models.rotation import ROTATIONS_45, rotate_image, scale_hypotheses
from models.runtime import load_model
from models.types import Features


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return load_model("llfe-fast")


def _extractor(model):  # type: ignore[no-untyped-def]
    def extract(image: np.ndarray, valid: np.ndarray | None) -> Features:
        return model.extract(image, valid=valid, max_keypoints=1024)
    return extract


def test_rotation_search_finds_the_turn_the_model_cannot_absorb(model) -> None:  # type: ignore[no-untyped-def]
    grey = texture(224, 224, bands=1, seed=3)[0].astype(np.float32)
    reference = model.extract(grey, max_keypoints=1024)
    turned = rotate_image(grey, 135.0)  # far beyond the model's ±30° tolerance
    extract = _extractor(model)
    plain = register_frame(extract, turned.image, reference, RegisterConfig(refine=None))
    best = register_frame(extract, turned.image, reference,
                          RegisterConfig(refine=None, rotations_deg=ROTATIONS_45))
    assert best.ok and best.rotation_deg == 225.0  # 135° + 225° = a full turn
    assert [h.rotation_deg for h in best.tried] == list(ROTATIONS_45)
    assert best.homography.n_inliers > 5 * max(plain.homography.n_inliers, 4)
    # keypoints come back in the turned image's own pixels; H maps them onto the reference
    h = best.homography.matrix
    assert h is not None
    probe = np.array([[112.0, 112.0, 1.0], [60.0, 150.0, 1.0]]).T  # reference px
    got = h @ (turned.from_original @ probe)
    assert np.allclose(got[:2] / got[2], probe[:2], atol=1.5)
    # early acceptance stops at the first clear match
    early = register_frame(extract, turned.image, reference,
                           RegisterConfig(refine=None, rotations_deg=ROTATIONS_45,
                                          early_accept_inliers=30))
    assert early.tried[-1].inliers >= 30 and len(early.tried) < len(ROTATIONS_45)
    assert all(t.inliers < 30 for t in early.tried[:-1])


def test_scale_search_finds_the_zoom_the_model_cannot_absorb(model) -> None:  # type: ignore[no-untyped-def]
    grey = texture(240, 240, bands=1, seed=5)[0].astype(np.float32)
    reference = model.extract(grey, max_keypoints=1024)
    zoomed = rotate_image(grey, 0.0, 2.0).image  # the frame sees the ground at twice the GSD
    extract = _extractor(model)
    plain = register_frame(extract, zoomed, reference, RegisterConfig(refine=None))
    best = register_frame(extract, zoomed, reference,
                          RegisterConfig(refine=None, scales=scale_hypotheses(2.0)))
    assert best.scale == 0.5 and best.rotation_deg == 0.0
    assert [t.scale for t in best.tried] == pytest.approx(scale_hypotheses(2.0))
    assert best.homography.n_inliers > 3 * max(plain.homography.n_inliers, 5)
    h = best.homography.matrix
    assert h is not None  # zoomed px → reference px: halves coordinates
    got = h @ np.array([200.0, 120.0, 1.0])
    assert np.allclose(got[:2] / got[2], [100.0, 60.0], atol=1.5)


def _shifted_pair(model):  # type: ignore[no-untyped-def]
    grey = texture(256, 256, bands=1, seed=7)[0].astype(np.float32)
    frame = np.ascontiguousarray(grey[10:210, 14:214])  # frame px + (14, 10) = reference px
    return frame, model.extract(grey, max_keypoints=1024)


ALWAYS = RegisterConfig(refine=RefineConfig(min_distortion=0.0))
"""A pure shift is within ``min_distortion`` of a translation: these tests force the pass."""


def test_refinement_keeps_the_right_answer_and_reports_itself(model) -> None:  # type: ignore[no-untyped-def]
    frame, reference = _shifted_pair(model)
    reg = register_frame(_extractor(model), frame, reference, ALWAYS)
    assert reg.ok and reg.refined is not None and reg.refined.accepted
    assert reg.first.ok and reg.first_matches >= reg.first.n_inliers
    h = reg.homography.matrix
    assert h is not None
    got = h @ np.array([100.0, 50.0, 1.0])
    assert np.allclose(got[:2] / got[2], [114.0, 60.0], atol=0.5)
    assert reg.points0.shape == reg.points1.shape and reg.matches == len(reg.points0)
    # by default a shift needs no pass: the first estimate stands, and says why
    plain = register_frame(_extractor(model), frame, reference)
    assert plain.ok and plain.refined is not None and not plain.refined.accepted
    assert plain.homography is plain.first and "not needed" in plain.refined.reason


def test_an_implausible_winner_is_a_rejection_with_the_check_s_reason(model) -> None:  # type: ignore[no-untyped-def]
    frame, reference = _shifted_pair(model)
    reg = register_frame(_extractor(model), frame, reference, check=lambda m: "too far")
    assert not reg.ok and reg.reason == "too far" and reg.refined is None
    assert reg.rotation_deg is None


def test_an_implausible_refinement_falls_back_to_the_first_estimate(model) -> None:  # type: ignore[no-untyped-def]
    frame, reference = _shifted_pair(model)
    calls: list[int] = []

    def check(matrix: np.ndarray) -> str:
        calls.append(1)
        return "" if len(calls) == 1 else "refined estimate implausible"

    reg = register_frame(_extractor(model), frame, reference, ALWAYS, check=check)
    assert reg.ok and reg.refined is not None and not reg.refined.accepted
    assert reg.refined.reason == "refined estimate implausible"
    assert reg.homography is reg.first


def test_precomputed_features_and_a_custom_matcher_are_used(model) -> None:  # type: ignore[no-untyped-def]
    frame, reference = _shifted_pair(model)
    feats = model.extract(frame, max_keypoints=1024)
    used: list[int] = []

    def matcher(a: Features, b: Features) -> Matches:
        used.append(len(a))
        return match_features(a, b)

    def no_extract(image: np.ndarray, valid: np.ndarray | None) -> Features:
        raise AssertionError("the identity hypothesis must use the given features")

    reg = register_frame(no_extract, frame, reference, RegisterConfig(refine=None),
                         features=feats, matcher=matcher)
    assert reg.ok and used == [len(feats)]
    direct = verify(feats, reference, homography_config=HomographyConfig())
    assert reg.first_matches == len(direct.matches)


def test_registration_needs_a_hypothesis(model) -> None:  # type: ignore[no-untyped-def]
    frame, reference = _shifted_pair(model)
    with pytest.raises(ValueError, match="at least one rotation"):
        register_frame(_extractor(model), frame, reference, RegisterConfig(rotations_deg=()))
