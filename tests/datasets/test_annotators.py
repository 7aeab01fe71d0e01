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


def test_labels_differing_in_case_or_spaces_are_one_label(tmp_path):
    from greenhouse_vision.datasets.annotators import normalise_label

    assert normalise_label("  Powdery   Mildew ") == "powdery mildew"
    assert normalise_label("OK") == normalise_label("ok\t") == "ok"
    rows = [(" 1", "a ", "PM"), ("1", "b", " pm "), ("2", "a", "Ok"), ("2", "b", "pm")]
    labels = read_annotations(_write(tmp_path / "labels.csv", rows))
    assert labels == {"a": {"1": "pm", "2": "ok"}, "b": {"1": "pm", "2": "pm"}}


def test_repeated_rows_warn_and_contradicting_ones_fail_naming_both_rows(tmp_path):
    rows = [("1", "a", "pm"), ("1", "b", "pm"), ("1", "a", "PM"), ("2", "a", "ok"), ("2", "a", "ok"), ("2", "b", "ok")]
    with pytest.warns(UserWarning, match="2 repeated rows"):
        labels = read_annotations(_write(tmp_path / "repeated.csv", rows))
    assert labels["a"] == {"1": "pm", "2": "ok"}
    clash = [("1", "a", "pm"), ("1", "b", "ok"), ("1", "a", "ok")]
    with pytest.raises(ValueError, match=r"'a' labelled '1' twice, differently: 'pm' \(row 2\) and 'ok' \(row 4\)"):
        read_annotations(_write(tmp_path / "clash.csv", clash))
    later = [("1", "a", "ok"), ("1", "b", "ok"), ("1", "a", "pm")]  # the second label sorts after the first
    with pytest.raises(ValueError, match=r"'ok' \(row 2\) and 'pm' \(row 4\)"):
        read_annotations(_write(tmp_path / "later.csv", later))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_annotations(tmp_path / "absent.csv")


def test_extra_columns_are_allowed_and_missing_ones_named(tmp_path):
    path = tmp_path / "extra.csv"
    path.write_text("image,annotator,label,notes\n1,a,pm,edge\n1,b,pm,\n")
    assert read_annotations(path) == {"a": {"1": "pm"}, "b": {"1": "pm"}}
    path.write_text("image,label,notes\n1,pm,x\n")
    with pytest.raises(ValueError, match=r"missing columns \['annotator'\]"):
        read_annotations(path)


def test_disagreement_counts_whichever_label_sorts_first(tmp_path):
    rows = [("1", "a", "pm"), ("1", "b", "ok"), ("2", "a", "ok"), ("2", "b", "ok")]
    result = agreement(read_annotations(_write(tmp_path / "labels.csv", rows)))
    assert result.fraction[0, 1] == 0.5 and result.fraction[1, 0] == 0.5
    assert result.kappa.diagonal().tolist() == [1.0, 1.0]


def test_kappa_with_three_uneven_categories_by_hand():
    a = ["x", "x", "y", "z", "x", "y"]
    b = ["x", "y", "y", "z", "z", "y"]
    # observed 4/6; chance = Σ_c P_a(c)·P_b(c) = (3/6)(1/6) + (2/6)(3/6) + (1/6)(2/6) = (3 + 6 + 2) / 36 = 11/36
    assert cohen_kappa(a, b) == pytest.approx((4 / 6 - 11 / 36) / (1 - 11 / 36))
    assert np.isnan(cohen_kappa([], []))
    assert cohen_kappa(["x", "y", "x"], ["x", "y", "x"]) == pytest.approx(1.0)


def test_pairs_without_shared_images_and_the_consensus_threshold(tmp_path):
    # a and b share images 1–3 (agree on 1, 2); c shares nothing with b and image 4 with a (agreeing)
    rows = [("1", "a", "pm"), ("2", "a", "ok"), ("3", "a", "ok"), ("4", "a", "ok")]
    rows += [("1", "b", "pm"), ("2", "b", "ok"), ("3", "b", "pm"), ("4", "c", "ok"), ("5", "c", "pm")]
    labels = read_annotations(_write(tmp_path / "labels.csv", rows))
    result = agreement(labels)
    assert result.annotators == ["a", "b", "c"]
    assert np.isnan(result.fraction[1, 2]) and np.isnan(result.kappa[2, 1]) and result.shared[1, 2] == 0
    assert result.fraction[0, 1] == pytest.approx(2 / 3) and result.fraction[0, 2] == 1.0
    assert result.shared.diagonal().tolist() == [4, 3, 2] and result.shared[0, 1] == result.shared[1, 0] == 3
    assert result.fraction.diagonal().tolist() == [1.0, 1.0, 1.0]
    # κ(a, b): observed 2/3, chance (1/3)(2/3) + (2/3)(1/3) = 4/9 → (2/3 − 4/9) / (5/9) = 0.4; κ(a, c) on one image:
    # chance 1 → NaN; so the mean κ is over the one defined pair
    assert result.kappa[0, 1] == pytest.approx(0.4) and np.isnan(result.kappa[0, 2])
    assert result.mean_kappa == pytest.approx(0.4)
    assert result.mean_agreement == pytest.approx((2 / 3 + 1.0) / 2)
    assert result.consensus == [("1", "pm"), ("2", "ok"), ("4", "ok")]  # 3 and 5: a split, and a single vote
    assert agreement(labels, min_annotators=1).consensus == [("1", "pm"), ("2", "ok"), ("4", "ok"), ("5", "pm")]
    assert agreement(labels, min_annotators=3).consensus == []
    as_dict = result.to_dict()
    assert as_dict["fraction"][1][2] is None and as_dict["kappa"][0][1] == pytest.approx(0.4)
    assert as_dict["shared"] == [[4, 3, 1], [3, 3, 0], [1, 0, 2]]
    assert as_dict["consensus_size"] == 3 and as_dict["mean_kappa"] == pytest.approx(0.4)
    assert as_dict["annotators"] == ["a", "b", "c"]


def test_no_shared_image_at_all_gives_nan_means(tmp_path):
    result = agreement(read_annotations(_write(tmp_path / "labels.csv", [("1", "a", "pm"), ("2", "b", "ok")])))
    assert np.isnan(result.mean_agreement) and np.isnan(result.mean_kappa) and result.consensus == []


def test_the_cli_writes_what_it_prints(tmp_path, capsys):
    import json

    rows = [("1", "ann", "pm"), ("2", "ann", "ok"), ("3", "ann", "ok"), ("1", "bo", "pm"), ("2", "bo", "pm")]
    rows += [("3", "bo", "ok"), ("4", "bo", "ok")]
    out = tmp_path / "runs" / "nested" / "out"  # folders made as needed
    labels = _write(tmp_path / "labels.csv", rows)
    assert main([str(labels), "--out", str(out)]) == 0  # at least 2 annotators by default: image 4 is left out
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].split() == ["ann", "bo"]
    assert printed[1].split() == ["ann", "1.00", "0.67"] and printed[2].split() == ["bo", "0.67", "1.00"]
    assert "mean off-diagonal agreement 0.667, mean Cohen's κ 0.400, consensus subset 2 images" in printed[3]
    saved = json.loads((out / "agreement.json").read_text())
    assert saved["mean_agreement"] == pytest.approx(2 / 3) and saved["consensus_size"] == 2
    with (out / "consensus.csv").open() as handle:
        assert list(csv.reader(handle)) == [["path", "label"], ["1", "pm"], ["3", "ok"]]
    assert main([str(labels), "--out", str(out), "--min-annotators", "1"]) == 0  # again into the same folder
    assert "consensus subset 3 images" in capsys.readouterr().out
    assert main([str(labels), "--out", str(tmp_path / "o3"), "--min-annotators", "3"]) == 0
    assert "consensus subset 0 images" in capsys.readouterr().out
    import matplotlib.image

    three = _write(tmp_path / "three.csv", rows + [("1", "cy", "pm")])
    assert main([str(three), "--out", str(tmp_path / "o4")]) == 0
    picture = matplotlib.image.imread(tmp_path / "o4" / "agreement.png")  # 120 dpi × (4 + 2·A, 2 + A) inches
    assert picture.shape[:2] == (5 * 120, 10 * 120)


def test_the_heatmap_shows_each_matrix_on_its_own_panel(tmp_path):
    from greenhouse_vision.datasets.annotators import heatmap, heatmap_figure

    rows = [("1", "a", "pm"), ("2", "a", "ok"), ("3", "a", "ok"), ("1", "b", "pm"), ("2", "b", "ok")]
    rows += [("3", "b", "pm"), ("9", "c", "ok")]
    result = agreement(read_annotations(_write(tmp_path / "labels.csv", rows)))
    figure = heatmap_figure(result)
    assert len(figure.axes) == 2
    for axis, matrix, name in zip(figure.axes, (result.fraction, result.kappa), ("agreement", "Cohen's κ")):
        (image,) = axis.get_images()
        np.testing.assert_array_equal(np.ma.filled(image.get_array(), np.nan), matrix)
        assert image.get_clim() == (0, 1)
        texts = [t.get_text() for t in axis.texts]
        assert len(texts) == 9 and texts[0] == "1.00" and texts.count("–") == 4  # c shares nothing with a or b
        assert axis.get_title() == f"{name} (mean off-diagonal {np.nanmean(matrix[~np.eye(3, dtype=bool)]):.2f})"
        assert [t.get_text() for t in axis.get_xticklabels()] == ["a", "b", "c"]
        assert all(t.get_rotation() == 30 for t in axis.get_xticklabels())
    assert figure.axes[0].texts[1].get_text() == f"{result.fraction[0, 1]:.2f}"
    path = heatmap(result, tmp_path / "deep" / "folder" / "agreement.png")
    assert path.is_file()
