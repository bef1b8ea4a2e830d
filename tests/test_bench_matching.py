"""Matching benchmark on synthetic pairs with known homographies (SIFT must get TP/TN)."""

from __future__ import annotations

import numpy as np
import pytest

from lab.bench import geometry as geo
from lab.bench.datasets import ImageSource, LoadedPair, PairSpec
from lab.bench.matching import (
    MatchingConfig,
    evaluate_negative,
    evaluate_positive,
    make_sample,
    negative_partners,
    run_matching,
    summarize,
    tilt_axis,
)
from lab.bench.methods import OpenCVMethod, binary_to_float
from tests.test_bench_helpers import texture


def toy_pair(pid: str, seed: int, h_frame_to_ref: geo.Matrix, side: int = 320,
             frame_side: int = 200) -> LoadedPair:
    """The frame is the reference seen through H⁻¹ (rendered from the reference)."""
    ref = texture(side, side, seed)
    frame = geo.warp(ref, geo.inv(h_frame_to_ref), (frame_side, frame_side))
    m = tuple(tuple(float(v) for v in row) for row in geo.normalized(h_frame_to_ref))
    spec = PairSpec(pid, "toy", pid, ImageSource(("mem",)), ImageSource(("mem",)), m)
    poly = geo.overlap_polygon((frame_side, frame_side), (side, side), h_frame_to_ref)
    return LoadedPair(spec, frame, ref, None, poly)


H_TOY = geo.similarity(1.1, 0.2, 70.0, 30.0)


def test_sample_ground_truth_composition() -> None:
    pair = toy_pair("a", 1, H_TOY)
    for vp in (0.0, 30.0, 45.0):
        s = make_sample(pair, vp, seed=0)
        # the tilted frame's centre point is the original frame centre, mapped by the truth
        c_ref, _ = geo.apply(s.h_true, s.centre[None])
        c_true, _ = geo.apply(H_TOY, np.array([[100.0, 100.0]]))
        np.testing.assert_allclose(c_ref, c_true, atol=1e-9)
        # the oracle estimate is a TP with zero error; a 20 px shift is not
        iou, outcome, ce, co = evaluate_positive(s, s.h_true)
        assert (iou, outcome.value, ce, co) == (pytest.approx(1.0), "TP", pytest.approx(0),
                                                 pytest.approx(0))
        iou, outcome, ce, _ = evaluate_positive(s, geo.translation(80, 0) @ s.h_true)
        assert outcome.value == "FN" and ce == pytest.approx(80) and iou < 0.6
        # the tilted frame really is the reference seen through the composed truth
        if vp:
            back = geo.warp(pair.reference, geo.inv(s.h_true), (s.image.shape[1],
                                                                  s.image.shape[0]))
            mask = s.valid if s.valid is not None else np.ones(back.shape, bool)
            diff = np.abs(back.astype(float) - s.image.astype(float))[mask]
            assert np.median(diff) < 6


def test_tilt_axes_are_seeded_and_differ_between_pairs() -> None:
    assert tilt_axis(0, "a", 30) == tilt_axis(0, "a", 30)
    assert tilt_axis(0, "a", 30) != tilt_axis(0, "b", 30)
    assert tilt_axis(0, "a", 30) != tilt_axis(1, "a", 30)


def test_negative_rule_uses_overlap_with_the_reference() -> None:
    s = make_sample(toy_pair("a", 1, H_TOY), 0.0, seed=0)
    assert evaluate_negative(s, None, (320, 320))[1].value == "TN"
    assert evaluate_negative(s, H_TOY, (320, 320))[1].value == "FP"
    far = geo.translation(5000, 0) @ H_TOY
    assert evaluate_negative(s, far, (320, 320))[1].value == "TN"


def test_negative_partners_are_other_scenes() -> None:
    specs = [toy_pair(f"p{k}", k, H_TOY).spec for k in range(5)]
    partners = negative_partners(specs)
    assert set(partners) == {s.pair_id for s in specs}
    assert all(partners[k] != k for k in partners)
    assert negative_partners(specs) == partners  # deterministic


def test_binary_descriptors_cosine_equals_hamming() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 256, (2, 32), dtype=np.uint8)
    fa, fb = binary_to_float(np.stack([a, b]), 256)
    hamming = int(np.unpackbits(a ^ b).sum())
    assert float(fa @ fb) == pytest.approx(1 - 2 * hamming / 256, abs=1e-6)
    assert float(fa @ fa) == pytest.approx(1.0, abs=1e-6)


def test_sift_scores_tp_on_known_homography_and_tn_on_another_scene() -> None:
    pairs = [toy_pair("a", 1, H_TOY), toy_pair("b", 2, geo.similarity(0.9, -0.3, 90, 80))]
    records = run_matching(pairs, [OpenCVMethod("sift")],
                           MatchingConfig(viewpoints=(0.0, 30.0), budgets=(1024,), seed=0))
    pos = [r for r in records if r.kind == "positive"]
    neg = [r for r in records if r.kind == "negative"]
    assert len(pos) == 4 and len(neg) == 4
    assert all(r.outcome == "TP" for r in pos), [(r.pair_id, r.viewpoint, r.reason, r.iou)
                                                  for r in pos]
    assert all(r.corner_error_px < 2.0 for r in pos)
    assert all(r.outcome == "TN" for r in neg)
    rows = {(r.dataset, r.viewpoint): r for r in summarize(records)}
    assert rows[("all", 0.0)].f1 == pytest.approx(1.0)
    assert rows[("toy", 30.0)].counts.tn == 2
    # deterministic: a second run gives the same decisions and estimates
    again = run_matching(pairs, [OpenCVMethod("sift")],
                         MatchingConfig(viewpoints=(0.0, 30.0), budgets=(1024,), seed=0))
    assert [(r.outcome, r.n_inliers, r.iou) for r in again] == \
        [(r.outcome, r.n_inliers, r.iou) for r in records]


def test_unrelated_texture_is_not_localized() -> None:
    """A frame of a scene that is not in the reference must not become a TP."""
    pair = toy_pair("a", 1, H_TOY)
    other = texture(200, 200, seed=77)
    fake = LoadedPair(pair.spec, other, pair.reference, None, pair.footprint)
    records = run_matching([fake], [OpenCVMethod("sift")],
                           MatchingConfig(viewpoints=(0.0,), budgets=(1024,), negatives=False))
    assert [r.outcome for r in records] == ["FN"]


def test_matcher_variants_share_one_extraction() -> None:
    from lab.bench.methods import with_ratios
    from models.match import MatchConfig

    calls = []

    class Counting(OpenCVMethod):
        def extract(self, image, valid, max_keypoints):  # type: ignore[no-untyped-def]
            calls.append(image.shape)
            return super().extract(image, valid, max_keypoints)

    methods = with_ratios([Counting("sift")], [MatchConfig(ratio=0.95), MatchConfig(ratio=1.0)])
    assert [m.name for m in methods] == ["sift r=0.95", "sift r=1"]
    records = run_matching([toy_pair("a", 1, H_TOY)], methods,
                           MatchingConfig(viewpoints=(0.0,), budgets=(512,), negatives=False))
    assert len(calls) == 2  # one frame + one reference, not two of each
    assert [r.method for r in records] == ["sift r=0.95", "sift r=1"]
    assert records[0].n_matches <= records[1].n_matches  # the ratio test only removes
