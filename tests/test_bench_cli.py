"""``irfix-lab bench`` end to end: outputs, exit codes, and a --limit'ed real-data smoke run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lab.cli import main
from tests.test_bench_helpers import SHARED_DATA, write_pairs


def test_custom_pairs_writes_tables_json_and_plots(tmp_path: Path, capsys) -> None:
    folder = write_pairs(tmp_path / "pairs", n_scenes=2)
    out = tmp_path / "out"
    rc = main(["bench", "custom", "--pairs", str(folder), "--methods", "sift", "orb",
               "--keypoints", "512", "--viewpoints", "0", "30", "--out", str(out),
               "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| sift |" in printed and "F1 0°/30°" in printed
    doc = json.loads((out / "matching.json").read_text())
    assert doc["split"] == "custom"
    assert {r["method"] for r in doc["records"]} == {"sift", "orb"}
    assert len(doc["records"]) == 2 * 2 * 2 * 2  # methods × pairs × viewpoints × {+, −}
    assert (out / "matching.md").read_text().startswith("### Matching — custom")
    pytest.importorskip("matplotlib")
    assert (out / "f1_vs_viewpoint.png").stat().st_size > 1000
    assert (out / "corner_error_cdf.png").stat().st_size > 1000


def test_refine_passes_refine_accepted_estimates(tmp_path: Path, capsys) -> None:
    folder = write_pairs(tmp_path / "pairs", n_scenes=2, invert=False)
    docs = {}
    for passes in ("0", "1"):
        out = tmp_path / f"out{passes}"
        assert main(["bench", "custom", "--pairs", str(folder), "--methods", "sift",
                     "--keypoints", "512", "--viewpoints", "0", "--out", str(out),
                     "--no-progress", "--refine-passes", passes]) == 0
        docs[passes] = json.loads((out / "matching.json").read_text())
    assert docs["1"]["config"]["refine_passes"] == 1
    pos = {k: [r for r in d["records"] if r["kind"] == "positive"] for k, d in docs.items()}
    assert all(r["accepted"] for r in pos["1"]) and len(pos["1"]) == len(pos["0"]) == 2
    # the refined homographies are at least as close to the truth at the corners
    for plain, refined in zip(pos["0"], pos["1"], strict=True):
        assert refined["corner_error_px"] <= plain["corner_error_px"] + 0.5
    assert main(["bench", "custom", "--pairs", str(folder), "--methods", "sift",
                 "--refine-passes", "-1"]) == 2
    assert "--refine-passes" in capsys.readouterr().err


def test_bad_input_exits_2_with_a_message(tmp_path: Path, capsys) -> None:
    folder = write_pairs(tmp_path / "pairs", n_scenes=1)
    (folder / "pairs.json").write_text('{"format": "irfix-bench-pairs/1", "pairs": [{}]}')
    assert main(["bench", "custom", "--pairs", str(folder), "--methods", "sift"]) == 2
    assert "missing 'frame'" in capsys.readouterr().err
    assert main(["bench", "custom", "--pairs", str(tmp_path / "nope")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["bench", "matching", "--data", str(tmp_path / "nodata")]) == 2
    assert "cross_modal" in capsys.readouterr().err
    assert main(["bench", "custom", "--pairs", str(folder), "--methods", "surf"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_missing_weights_are_skipped_not_fatal(tmp_path: Path, capsys) -> None:
    folder = write_pairs(tmp_path / "pairs", n_scenes=2)
    rc = main(["bench", "custom", "--pairs", str(folder), "--methods", "llfe", "sift",
               "--model", str(tmp_path / "missing.onnx"), "--keypoints", "256",
               "--viewpoints", "0", "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 0
    assert "missing.onnx" in capsys.readouterr().out  # listed under "Methods skipped"


@pytest.mark.slow
def test_real_data_smoke(tmp_path: Path, capsys) -> None:
    if not (SHARED_DATA / "cross_modal").is_dir():
        pytest.skip(f"real data not present: {SHARED_DATA}")
    rc = main(["bench", "matching", "--data", str(SHARED_DATA), "--limit", "1",
               "--datasets", "nirvis_rs", "stgl_boson", "--methods", "sift",
               "--keypoints", "1024", "--out", str(tmp_path / "m"), "--no-progress"])
    assert rc == 0
    doc = json.loads((tmp_path / "m" / "matching.json").read_text())
    by = {(r["dataset"], r["viewpoint"]): r for r in doc["rows"]}
    assert by[("nirvis_rs", 0.0)]["counts"]["tp"] == 1  # NIR↔VIS: SIFT finds it
    assert by[("stgl_boson", 0.0)]["counts"]["tp"] == 0  # night thermal ↔ satellite: not
    assert "TEST split" in doc["title"]
    rc = main(["bench", "localization", "--data", str(SHARED_DATA), "--limit", "2",
               "--methods", "sift", "--keypoints", "1024", "--out", str(tmp_path / "l"),
               "--no-progress"])
    assert rc == 0
    doc = json.loads((tmp_path / "l" / "localization.json").read_text())
    assert {r["flight"] for r in doc["rows"]} == {"stgl", "landsat8"}
    assert all(r["frames"] == 2 for r in doc["rows"])
