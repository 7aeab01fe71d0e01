import csv

import numpy as np
import pytest

from greenhouse_vision.datasets.annotators import agreement, cohen_kappa, main, read_annotations


def _write(path, rows):
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["image", "annotator", "label"])
        writer.writerows(rows)
    return path


def test_agreement_on_a_hand_made_example(tmp_path, capsys):
    # a and b agree on 3 of 4 images; c labelled only two, agreeing with a on both.
    rows = [
        ("1", "a", "pm"),
        ("2", "a", "ok"),
        ("3", "a", "ok"),
        ("4", "a", "pm"),
        ("1", "b", "pm"),
        ("2", "b", "ok"),
        ("3", "b", "pm"),
        ("4", "b", "pm"),
        ("1", "c", "pm"),
        ("2", "c", "ok"),
    ]
    result = agreement(read_annotations(_write(tmp_path / "labels.csv", rows)))
    assert result.annotators == ["a", "b", "c"]
    assert result.fraction[0, 1] == 0.75 and result.fraction[0, 2] == 1.0 and result.fraction[1, 2] == 1.0
    assert result.shared[0, 2] == 2
    assert result.mean_agreement == pytest.approx((0.75 + 1.0 + 1.0) / 3)
    # κ for a vs b: observed 0.75, expected 0.5·0.75 + 0.5·0.25 = 0.5 → 0.5
    assert result.kappa[0, 1] == pytest.approx(0.5)
    assert [image for image, _ in result.consensus] == ["1", "2", "4"]
    assert main([str(tmp_path / "labels.csv"), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "agreement.png").is_file() and (tmp_path / "out" / "consensus.csv").is_file()
    assert "mean off-diagonal agreement 0.917" in capsys.readouterr().out


def test_kappa_edge_cases_and_bad_files(tmp_path):
    assert np.isnan(cohen_kappa(["x", "x"], ["x", "x"]))
    assert cohen_kappa(["x", "y"], ["y", "x"]) == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="missing columns"):
        read_annotations(_write_bad(tmp_path / "bad.csv"))
    with pytest.raises(ValueError, match="at least two annotators"):
        read_annotations(_write(tmp_path / "one.csv", [("1", "a", "pm")]))
    assert main([str(tmp_path / "missing.csv")]) == 2


def _write_bad(path):
    path.write_text("image,label\n1,pm\n")
    return path
