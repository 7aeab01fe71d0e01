import json

import pytest

from greenhouse_vision.bench import Profile, bench, format_markdown, format_table, load_profile
from greenhouse_vision.export_cli import main

from .conftest import ROOT

pytestmark = pytest.mark.slow  # trains, exports or times models

PROFILE = ROOT / "configs" / "profiles" / "robot_laptop.yaml"
TIMING_KEYS = {"batch", "runs", "p50_ms", "p95_ms", "p99_ms", "mean_ms", "items_per_s", "preprocess_ms"}


def test_profile_file():
    profile = load_profile(PROFILE)
    assert profile.threads == 6 and "i5-11400H" in profile.host["cpu"]
    assert profile.budgets["mildew"]["batch"] == 3 and profile.budgets["volume"]["crops_per_frame"] == 14


def test_bench_fills_every_field(volume_onnx, mildew_onnx, volume_checkpoint, mildew_checkpoint):
    profile = load_profile(PROFILE)
    report = bench(
        [volume_onnx[1].path, mildew_onnx[1].path],
        profile,
        ckpts=[volume_checkpoint, mildew_checkpoint],
        threads=2,
        provider="cpu",
        warmup=1,
        runs=4,
        progress=lambda message: None,
    )
    assert report["threads"] == 2 and report["host"]["cpu"] and report["host"]["usable_cpus"] >= 1
    # the regressor averages 3 rolls (the fixture's export): the same checkpoint with one roll is timed beside it
    volume, one_roll, mildew = report["models"]
    assert volume["task"] == "volume" and mildew["task"] == "mildew"
    assert volume["test_rotations"] == 3 and one_roll["test_rotations"] == 1 and one_roll["name"] == "volume (1 roll)"
    assert set(volume["timings"]) == {"1", "14"} and set(mildew["timings"]) == {"1", "3"}
    for entry in report["models"]:
        assert entry["provider"] == "CPUExecutionProvider" and entry["peak_rss_mib"] > 10
        for timing in entry["timings"].values():
            assert set(timing) == TIMING_KEYS | {"breakdown"} and timing["runs"] == 4
            assert 0 < timing["p50_ms"] <= timing["p95_ms"] <= timing["p99_ms"]
            split = timing["breakdown"]  # onnxruntime's profiler: the MLPs and the rest, within one call's time
            assert split["mlp_ms"] > 0 and split["other_ms"] > 0
            assert split["mlp_ms"] + split["other_ms"] == pytest.approx(split["nodes_ms"])
        if entry is not one_roll:
            assert set(entry["torch"]["timings"]) == set(entry["timings"]) and entry["torch"]["threads"] == 2
    (verdict,) = volume["verdicts"]
    assert verdict["verdict"].startswith(("PASS", "FAIL")) and "depth frames/s" in verdict["budget"]
    # the classifier runs at 64 px, so the 1056 px budget does not apply to it
    assert mildew["verdicts"][0]["verdict"] == "n/a (model runs at 64 px)"
    json.dumps(report)
    markdown = format_markdown(report)
    assert markdown.count("| volume | onnxruntime CPU |") == 2 and "torch eager CPU" in markdown
    assert "| volume (1 roll) | onnxruntime CPU |" in markdown and "Where the time goes" in markdown
    table = format_table(report)
    assert "p99 ms" in table and "sampling, grouping and other ops" in table


def test_cli_writes_reports_and_warns_about_missing_cuda(volume_onnx, tmp_path, capsys):
    out_json, out_md = tmp_path / "bench.json", tmp_path / "bench.md"
    args = [str(volume_onnx[1].path), "--profile", str(PROFILE), "--threads", "1", "--warmup", "2", "--runs", "12"]
    code = main(["bench", *args, "--provider", "cuda", "--json", str(out_json), "--markdown", str(out_md)])
    assert code == 0
    report = json.loads(out_json.read_text())
    (entry,) = report["models"]
    if "CUDAExecutionProvider" not in report["host"]["onnxruntime_providers"]:
        assert entry["provider"] == "CPUExecutionProvider"
        assert any("CUDA was asked for" in w for w in entry["warnings"])
    assert "CPU" in entry["verdicts"][0]["verdict"] or "CUDA" in entry["verdicts"][0]["verdict"]
    assert out_md.read_text().startswith("### Benchmark")
    assert "p50 ms" in capsys.readouterr().out


def test_bench_bad_input(volume_onnx, tmp_path, capsys):
    profile = Profile("p", {}, 2)
    with pytest.raises(ValueError, match="one --ckpt per model"):
        bench([volume_onnx[1].path], profile, ckpts=["a", "b"])
    with pytest.raises(ValueError, match="valid providers"):
        bench([volume_onnx[1].path], profile, provider="tpu")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nthread: 4\n")
    with pytest.raises(ValueError, match="unknown profile keys"):
        load_profile(bad)
    assert main(["bench", str(tmp_path / "missing.onnx"), "--profile", str(PROFILE)]) == 2
    assert "does not exist" in capsys.readouterr().err
