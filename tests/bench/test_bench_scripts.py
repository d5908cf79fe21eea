"""bench/bench_inference.py runs end to end on a tiny ROI and reports equal outputs."""
import importlib.util
import json
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_inference", ROOT / "bench" / "bench_inference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_compares_impls_in_subprocesses(tmp_path, capsys):
    out = tmp_path / "bench.json"
    _bench().main(["--models", "zoom_in", "--crop", "64", "--warmup", "0", "--repeats", "1", "--threads", "1",
                   "--devices", "cpu", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    assert [r["impl"] for r in results] == ["sparse", "reference"]
    for r in results:
        assert "error" not in r, r.get("error")
        assert r["peak_rss_mb"] > 0 and r["median_s"]["total"] > 0
        assert set(r["median_s"]) >= {"backbone", "pixel_decoder", "transformer_decoder", "postprocess"}
    diff = results[0]["max_abs_diff_vs_reference"]
    assert diff["pred_logits"] < 1e-3 and diff["pred_masks"] < 1e-3
    assert 0 < results[0]["scored_fraction"] <= 1 and results[1]["scored_fraction"] is None
    assert results[0]["cpu_speedup_vs_reference"] > 0
    printed = capsys.readouterr().out
    assert "speedup" in printed and "authors' implementation" in printed


def test_bench_runs_the_shipped_model(tmp_path):
    out = tmp_path / "zoo.json"
    _bench().main(["--models", "first_stage", "--weights", "zoo", "--size", "64x128", "--impls", "sparse",
                   "--warmup", "0", "--repeats", "1", "--threads", "1", "--devices", "cpu", "--json", str(out)])
    (r,) = json.loads(out.read_text())["results"]
    assert "error" not in r, r.get("error")
    assert r["weights"].endswith(".pth") and 0 < r["scored_fraction"] <= 1


def test_bench_inference_options_run_on_cpu(tmp_path):
    # the CUDA options (autocast, channels_last) share the code path; bf16 autocast runs on CPU
    spec = dict(model="zoom_in", device="cpu", impl="sparse", size=[32, 32], threads=1, warmup=0, repeats=1,
                amp="bf16", channels_last=True, compile=False, save=str(tmp_path / "o.pt"))
    r = _bench().run_child(spec)
    saved = torch.load(str(tmp_path / "o.pt"))
    assert torch.isfinite(saved["pred_logits"]).all() and saved["pred_masks"].shape[-2:] == (32, 32)
    assert r["compile_error"] is None


def test_bench_rejects_bad_arguments():
    with pytest.raises(SystemExit):
        _bench().main(["--models", "nope"])


def test_bench_inference_compares_bf16_with_fp32_and_names_the_cpu(tmp_path, capsys):
    out = tmp_path / "prec.json"
    _bench().main(["--models", "zoom_in", "--crop", "64", "--warmup", "0", "--repeats", "1", "--threads", "1",
                   "--devices", "cpu", "--precision", "fp32,bf16", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    assert [(r["impl"], r["precision"], r["precision_ran"]) for r in results] == [
        ("sparse", "fp32", "fp32"), ("sparse", "bf16", "bf16")]
    fp32, bf16 = results
    assert fp32["max_abs_diff_vs_reference"] == {"pred_logits": 0.0, "pred_masks": 0.0}  # fp32 is the baseline
    assert 0 < bf16["max_abs_diff_vs_reference"]["pred_masks"] < 1.0 and bf16["baseline"] == "sparse fp32"
    printed = capsys.readouterr().out
    assert printed.startswith("CPU: ") and "bf16" in printed.splitlines()[0]


def _bench_train():
    spec = importlib.util.spec_from_file_location("bench_train", ROOT / "bench" / "bench_train.py")
    bench_train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_train)
    return bench_train


TINY_TRAIN = ["model.backbone.width=4", "model.backbone.embedding_dim=8", "model.pixel_decoder.in_channels=8",
              "model.pixel_decoder.mask_dim=16", "model.transformer_decoder.in_channels=8",
              "model.transformer_decoder.hidden_dim=16", "model.transformer_decoder.mask_dim=16",
              "model.transformer_decoder.nheads=2", "model.transformer_decoder.dim_feedforward=16",
              "model.criterion.num_points=64", "model.criterion.matcher.num_points=64"]


def test_bench_train_profiles_both_precisions(tmp_path, capsys):
    out = tmp_path / "prof.json"
    _bench_train().main(["--impls", "sdpa", "--warmup", "0", "--iters", "1", "--threads", "1", "--batch", "1",
                         "--size", "32x48", "--json", str(out), "--precision", "fp32,bf16", "--profile", *TINY_TRAIN])
    results = json.loads(out.read_text())["results"]
    assert [r["precision_ran"] for r in results] == ["fp32", "bf16"]
    for r in results:
        assert "error" not in r, r.get("error")
        prof = r["profile_cpu_s"]
        assert prof["backbone"] > 0 and prof["decoder"] > 0 and prof["criterion"] >= prof["matcher"] > 0
        assert prof["backward"] > 0 and prof["total"] >= prof["backward"]
    assert results[0]["speedup_vs_baseline"] == 1.0
    printed = capsys.readouterr().out
    assert "ratios vs the fp32" in printed and "CPU s per step" in printed and "goal: training bf16" in printed


def test_bench_train_compares_override_variants(tmp_path, capsys):
    bench_train = _bench_train()
    out = tmp_path / "train.json"
    tiny = TINY_TRAIN
    bench_train.main(["--impls", "sdpa", "--warmup", "0", "--iters", "1", "--threads", "1", "--batch", "1",
                      "--size", "32x48", "--json", str(out), "--variants", ";model.pixel_decoder.memory_stride=2",
                      *tiny])
    results = json.loads(out.read_text())["results"]
    assert [r["variant_overrides"] for r in results] == ["(as configured)", "model.pixel_decoder.memory_stride=2"]
    for r in results:
        assert "error" not in r, r.get("error")
        assert r["median_iter_s"] > 0 and r["speedup_vs_baseline"] > 0
    assert results[0]["speedup_vs_baseline"] == 1.0
    assert "ratios vs the 1st variant" in capsys.readouterr().out


def test_bench_bf16_ops_prints_every_form_against_fp32(capsys):
    spec = importlib.util.spec_from_file_location("bench_bf16_ops", ROOT / "bench" / "bench_bf16_ops.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--quick", "--threads", "1", "--repeats", "1"])
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("CPU: ") and "bf16" in printed[0]
    body = [ln for ln in printed if ln.startswith(("matmul", "conv", "mask product", "sdpa"))]
    assert len(body) == 16 and all(ln.rstrip().endswith(("x", "GFLOP/s")) for ln in body)
    assert any("oneDNN off" in ln for ln in body) and any("mask_product" in ln for ln in body)
