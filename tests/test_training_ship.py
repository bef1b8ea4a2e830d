"""The replacement rule as a command (``lab.training.ship``), on small hand-made result files."""

import json
from pathlib import Path

import pytest

from lab.training.ship import SUITES, decide, main


def _cell(mma3: float, hacc3: float, corner: float | None) -> dict[str, object]:
    return {"mma@1": mma3 - 0.1, "mma@3": mma3, "mma@5": mma3, "hacc@3": hacc3, "hacc@5": 1.0,
            "hacc@10": 1.0, "corner_median_px": corner, "matches": 300.0, "pairs": 20.0}


def _evaluation(cand: float, default: float, cand_hacc: float = 0.9) -> dict[str, object]:
    matching = {s: {"new": _cell(cand, cand_hacc, 0.3), "llfe-fast-fr": _cell(default, 0.8, None),
                    "sift": _cell(0.8, 1.0, 0.5)} for s in SUITES}
    matching["srif-vis-thermal"] = {"new": _cell(0.0, 0.0, None)}  # not a rule suite
    return {"matching": matching}


def _bench(f1: dict[str, float]) -> dict[str, object]:
    rows = [{"method": m, "budget": b, "dataset": "all", "viewpoint": vp, "f1": v}
            for m, v in f1.items() for b in (2048, 6144) for vp in (0.0, 30.0, 45.0)]
    return {"benchmark": "matching", "split": "test", "rows": rows}


def _write(tmp_path: Path, evaluation: dict[str, object], bench: dict[str, object],
           ) -> list[str]:
    (tmp_path / "e.json").write_text(json.dumps(evaluation))
    (tmp_path / "b.json").write_text(json.dumps(bench))
    return ["--evaluate", str(tmp_path / "e.json"), "--bench", str(tmp_path / "b.json"),
            "--candidate", "new"]


@pytest.mark.parametrize(("cand", "f1_new", "ship"), [
    (0.76, 0.45, True),  # +0.02 and F1 above SIFT
    (0.745, 0.45, False),  # +0.005: below the 0.01 margin
    (0.80, 0.35, False),  # better features, F1 below SIFT's 0.385
])
def test_rule_needs_the_margin_and_sifts_f1(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           cand: float, f1_new: float, ship: bool) -> None:
    args = _write(tmp_path, _evaluation(cand, 0.74),
                  _bench({"new": f1_new, "llfe-fast-fr": 0.49, "sift": 0.385}))
    assert main(args) == (0 if ship else 1)
    out = capsys.readouterr().out
    assert ("verdict: SHIP new" in out) == ship
    assert "| llfe-fast-fr | 0.7400 | 0.490 | 0.80, inf" in out  # null corner error → inf


def test_homography_losses_are_reported_not_decided() -> None:
    rows = {m: [{"method": m, "budget": b, "dataset": "all", "viewpoint": 0.0, "f1": 0.5}
                for b in (2048, 6144)] for m in ("new", "llfe-fast-fr", "sift")}
    v = decide(_evaluation(0.80, 0.74, cand_hacc=0.7), rows, "new", "llfe-fast-fr")
    assert v.ship and v.homography_losses == list(SUITES)
    assert v.mma3["new"] == pytest.approx(0.80)


def test_missing_model_is_a_clear_error(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    args = _write(tmp_path, _evaluation(0.8, 0.7), _bench({"new": 0.5, "sift": 0.4}))
    assert main(args) == 2
    assert "no rows for 'llfe-fast-fr'" in capsys.readouterr().err
    args = _write(tmp_path, {"matching": {}}, _bench({"new": 0.5}))
    assert main(args) == 2
    assert "no 'naip-rgb' row for 'new'" in capsys.readouterr().err
    (tmp_path / "e.json").write_text("{not json")
    assert main(args) == 2


def test_candidate_may_have_another_name_in_the_benchmark(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An inference setting is named differently by the two commands (``new`` in the
    evaluation, ``new+desc-set3`` in the benchmark): ``--bench-candidate`` maps it."""
    args = _write(tmp_path, _evaluation(0.76, 0.74),
                  _bench({"new+desc": 0.30, "llfe-fast-fr": 0.49, "sift": 0.385}))
    assert main(args) == 2 and "no rows for 'new'" in capsys.readouterr().err
    assert main([*args, "--bench-candidate", "new+desc"]) == 1  # its F1 is below SIFT's
    out = capsys.readouterr().out
    assert "| new | 0.7600 | 0.300 |" in out and "verdict: do not ship new" in out
