"""``irfix-lab evaluate``'s held-out pairs and rotation rows, on the real shared data."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.training.evaluate import (
    SUITES,
    SearchRow,
    TwoSided,
    eval_pairs,
    evaluate,
    onnx_extractor,
    onnx_masked_extractor,
    rotation_pairs,
    rotation_sweep,
    score_rotation_search,
    sift_extractor,
    sift_masked_extractor,
    stretch_breakdown,
    stretch_markdown,
    validation_pairs,
)
from models.homography import HomographyConfig
from models.rotation import SCALES_SQRT2
from models.types import Features

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "weights" / "llfe-fast.onnx"
pytestmark = pytest.mark.skipif(not (DATA / "train" / "naip_ca").is_dir(),
                                reason=f"real training data not found under {DATA}")


def test_rotation_pairs_carry_the_true_homography() -> None:
    for angle, pair in rotation_pairs(DATA, 1, (0.0, 30.0, 135.0)):
        assert pair.img1.shape == pair.img2.shape == (180, 180)
        # the true H warps the first image onto the second (interior, away from the border)
        t = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # H is pixel-corner based
        h_index = np.linalg.inv(t) @ pair.H @ t
        warped = cv2.warpPerspective(pair.img1, h_index, (180, 180), flags=cv2.INTER_LINEAR)
        inner = (slice(60, 120), slice(60, 120))
        err = np.abs(warped[inner] - pair.img2[inner]).mean()
        assert err < 0.03, (angle, err)
        assert np.abs(pair.img1[inner] - pair.img2[inner]).mean() > err or angle == 0.0


def test_rotation_search_row_recovers_what_rotation_costs_the_plain_model() -> None:
    plain = {"llfe": onnx_extractor(WEIGHTS, 512), "sift": sift_extractor(512)}
    sweep = rotation_sweep(DATA, plain, 2, (0.0, 90.0))
    assert sweep["llfe"]["0"]["mma@3"] > 0.8 and sweep["llfe"]["90"]["mma@3"] < 0.2
    assert sweep["sift"]["90"]["mma@3"] > 0.8  # SIFT is rotation invariant by construction
    masked = onnx_masked_extractor(WEIGHTS, 512)
    # the rotation-search score of the 90° pairs the plain model loses
    for angle, pair in rotation_pairs(DATA, 2, (90.0,)):
        f2 = plain["llfe"](pair.img2)
        res = score_rotation_search(masked, pair.img1, f2, pair.H, 180, HomographyConfig())
        assert res.mma[1] > 0.8 and res.corner_error_px < 5.0, (angle, res)
    rot = {"llfe + rotation search": SearchRow("llfe", masked),
           "llfe + scale search": SearchRow("llfe", masked, (0.0,), SCALES_SQRT2)}
    rows = evaluate(DATA, {"llfe": plain["llfe"]}, 1, rotation_methods=rot,
                    suites=["naip-rgb"])
    assert set(rows) == {"naip-rgb"}
    assert set(rows["naip-rgb"]) == {"llfe", "llfe + rotation search", "llfe + scale search"}
    for suite in rows.values():
        assert suite["llfe + rotation search"]["pairs"] == suite["llfe"]["pairs"]
        assert suite["llfe + scale search"]["pairs"] == suite["llfe"]["pairs"]


def test_refinement_row_localises_matches_better_than_the_first_pass() -> None:
    """The warp-and-rematch row on held-out RGB pairs: at least as many matches within 1 px
    as the plain model, by a clear margin over the suite (the detector is not covariant)."""
    masked = onnx_masked_extractor(WEIGHTS, 512)
    plain = onnx_extractor(WEIGHTS, 512)
    rot = {"llfe + refinement": SearchRow("llfe", masked, (0.0,), refine=True),
           "sift + refinement": SearchRow("sift", sift_masked_extractor(512), (0.0,),
                                          refine=True)}
    rows = evaluate(DATA, {"llfe": plain, "sift": sift_extractor(512)}, 3,
                    rotation_methods=rot, suites=["naip-rgb"])["naip-rgb"]
    assert rows["llfe + refinement"]["mma@1"] > rows["llfe"]["mma@1"] + 0.1, rows
    assert rows["llfe + refinement"]["hacc@5"] >= rows["llfe"]["hacc@5"]
    assert rows["sift + refinement"]["mma@3"] >= rows["sift"]["mma@3"] - 0.02



def test_validation_split_is_drawn_from_the_training_cities() -> None:
    pairs = list(validation_pairs(DATA, 3))
    assert [p.suite for p in pairs] == ["naip-rgb", "naip-rgb-nir"] * 3
    held = list(eval_pairs(DATA, 3))
    held_rgb = [p.img1 for p in held if p.suite == "naip-rgb"]
    for p in pairs:  # no validation crop is a held-out crop
        assert all(p.img1.shape != h.shape or not np.allclose(p.img1, h) for h in held_rgb)
    with pytest.raises(ValueError, match="split"):
        evaluate(DATA, {}, 1, split="test")


def test_stretch_breakdown_separates_detection_from_description() -> None:
    """Four validation pairs: three bins as asked; at low stretch both methods match most
    repeatable keypoints; the shares are shares."""
    fr = Path(__file__).resolve().parents[1] / "models" / "weights" / "llfe-fast-fr.onnx"
    methods = {"fr": onnx_extractor(fr, 1024), "sift": sift_extractor(1024)}
    table = stretch_breakdown(DATA, methods, 4, edges=(1.0, 1.3, 1.7, float("inf")))
    for name, bins in table.items():
        assert list(bins) == ["1–1.3", "1.3–1.7", "≥ 1.7"]
        for v in bins.values():
            for key in ("repeatable", "matched", "matched_given_repeatable",
                        "nn_correct_given_repeatable", "true_similarity"):
                assert 0.0 <= v[key] <= 1.0, (name, v)
        low, high = bins["1–1.3"], bins["≥ 1.7"]
        assert low["visible"] > 1000 and low["matched_given_repeatable"] > 0.7, (name, low)
        assert low["true_similarity"] > high["true_similarity"], (name, bins)
    # 4 pairs of 1,024 keypoints each: about half of them land inside the other view
    assert 1000 < sum(v["visible"] for v in table["fr"].values()) < 4 * 1024
    assert "| fr | ≥ 1.7 |" in stretch_markdown(table)


def test_two_sided_row_extracts_the_second_image_with_its_own_extractor() -> None:
    sift = sift_extractor(512)

    def nothing(img: np.ndarray) -> Features:
        return Features.empty(128, (img.shape[1], img.shape[0]))

    rows = evaluate(DATA, {"sift": sift, "same": TwoSided(sift, sift),
                           "blind": TwoSided(sift, nothing)}, 2, split="validation")
    got = rows["naip-rgb"]
    assert got["same"] == got["sift"] and got["sift"]["mma@3"] > 0.5
    assert got["blind"]["matches"] == 0 and got["blind"]["hacc@10"] == 0.0


@pytest.mark.slow
def test_evaluate_cli_writes_strict_json_with_the_new_rows(tmp_path: Path) -> None:
    """One validation pair a suite through ``irfix-lab evaluate``: the refined rows, the
    comparison with SIFT, the stretch breakdown and the corner-error medians land in strict
    JSON (failed pairs' infinite medians as null)."""
    from lab.cli import main

    out = tmp_path / "eval.json"
    assert main(["evaluate", "--data", str(DATA), "--split", "validation", "--pairs", "1",
                 "--models", "llfe-fast-fr", "--refine", "--suites", "naip-rgb",
                 "--no-timing", "--stretch-breakdown", "--json", str(out)]) == 0

    def no_constants(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    doc = json.loads(out.read_text(), parse_constant=no_constants)
    rows = doc["matching"]["naip-rgb"]
    assert {"llfe-fast-fr", "sift"} <= set(rows)
    assert all("corner_median_px" in r for r in rows.values())
    assert {"llfe-fast-fr + refinement", "sift + refinement"} <= set(rows)
    assert set(doc["stretch_breakdown"]) == {"llfe-fast-fr", "sift"}
    versus = doc["compare"]
    assert versus["baseline"] == "sift" and "sift" not in versus["rows"]["naip-rgb"]
    assert versus["rows"]["naip-rgb"]["llfe-fast-fr"]["pairs"] == 1


def test_draws_add_pairs_and_draw_zero_is_every_earlier_run() -> None:
    """One draw from 0 is the default pairs; a later draw is new crops and homographies of
    the same held-out images; two draws are both, in order."""
    def key(pairs: list) -> list[tuple[str, float]]:
        return [(p.suite, float(p.H.sum())) for p in pairs]

    default = key(list(eval_pairs(DATA, 2)))
    assert list(dict.fromkeys(s for s, _ in default)) == list(SUITES)
    assert key(list(eval_pairs(DATA, 2, draws=1, first_draw=0))) == default
    later = key(list(eval_pairs(DATA, 2, first_draw=1)))
    assert [s for s, _ in later] == [s for s, _ in default]
    assert all(a != b for (_, a), (_, b) in zip(later, default, strict=True))
    assert key(list(eval_pairs(DATA, 2, draws=2))) == default + later
    val = [float(p.H.sum()) for p in validation_pairs(DATA, 2, draws=2)]
    assert len(val) == 8 and val[:4] == [float(p.H.sum()) for p in validation_pairs(DATA, 2)]
    with pytest.raises(ValueError, match="draws"):
        list(eval_pairs(DATA, 2, draws=0))


def test_suites_keep_only_the_named_suites() -> None:
    sift = sift_extractor(256)
    rows = evaluate(DATA, {"sift": sift}, 1, suites=("geotiff-rgb",), first_draw=1)
    assert list(rows) == ["geotiff-rgb"] and rows["geotiff-rgb"]["sift"]["pairs"] == 4


def test_compare_to_must_name_a_row(capsys: pytest.CaptureFixture[str]) -> None:
    from lab.cli import main

    assert main(["evaluate", "--data", str(DATA), "--models", "llfe-fast-fr",
                 "--compare-to", "sfit"]) == 2
    err = capsys.readouterr().err
    assert "--compare-to 'sfit' is not a row" in err and "'sift'" in err
