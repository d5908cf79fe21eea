"""The main job (configs/synthetic): configs instantiate; a few-iteration run with tiny
overrides writes a checkpoint, the metrics JSON and overlay PNGs; the cached synthetic sets
are generated once, atomically, and keyed by their parameters."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from msm_plugin.config import LazyConfig, instantiate
from msm_plugin.engine import check_backbone_fits, do_pretrain
from msm_plugin.scenegen import SyntheticSetSpec, cache, synthetic_tabletop_dicts


ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs" / "synthetic"
TINY_MODEL = ["model.backbone.width=4", "model.backbone.embedding_dim=8", "model.pixel_decoder.in_channels=8",
              "model.pixel_decoder.mask_dim=16", "model.transformer_decoder.in_channels=8",
              "model.transformer_decoder.hidden_dim=16", "model.transformer_decoder.mask_dim=16",
              "model.transformer_decoder.nheads=2", "model.transformer_decoder.dim_feedforward=16",
              "model.transformer_decoder.num_layers=1", "model.criterion.num_points=64",
              "model.criterion.matcher.num_points=64"]
TINY_DATA = ["dataloader.train.dataset.num_scenes=1", "dataloader.train.dataset.height=32",
             "dataloader.train.dataset.width=48", "dataloader.test.synthetic_test.dataset.num_scenes=1",
             "dataloader.test.synthetic_test.dataset.height=32", "dataloader.test.synthetic_test.dataset.width=48",
             "dataloader.train.total_batch_size=2", "dataloader.train.num_workers=0",
             "dataloader.evaluator.num_overlays=2"]


@pytest.mark.parametrize("name,arch,decoder", [("msmformer_rgbd.py", "MSMFormer", "MSDecoder"),
                                                ("masked_rgbd.py", "MSMFormer", "MaskedDecoder"),
                                                ("ucn_rgbd.py", "UCN", None)])
def test_synthetic_configs_instantiate_with_the_same_budget(name, arch, decoder):
    cfg = LazyConfig.load(str(CONFIGS / name))
    main = LazyConfig.load(str(CONFIGS / "msmformer_rgbd.py"))
    model = instantiate(cfg.model)
    assert type(model).__name__ == arch
    if decoder:
        assert type(model.sem_seg_head.predictor).__name__ == decoder
    assert cfg.train.seed == main.train.seed
    if arch == "UCN":  # UCN alone gets the iterations of both stages of the main job
        assert cfg.train.pretrain is None
        assert cfg.train.max_iter == main.train.pretrain.max_iter + main.train.max_iter
    else:  # the same stage 1 (UCN pre-training) and stage 2
        assert cfg.train.pretrain == main.train.pretrain and cfg.train.max_iter == main.train.max_iter
        assert os.path.isfile(cfg.train.pretrain.config_file)
    assert cfg.dataloader.train.total_batch_size == main.dataloader.train.total_batch_size
    assert cfg.dataloader.train.dataset == main.dataloader.train.dataset
    assert cfg.optimizer.lr == main.optimizer.lr
    assert "synthetic_test" in cfg.dataloader.test


def test_the_full_size_config_is_the_published_model_on_the_synthetic_scenes():
    from omegaconf import OmegaConf

    full = LazyConfig.load(str(CONFIGS / "msmformer_rgbd_full.py"))
    published = LazyConfig.load(str(ROOT / "configs" / "tabletop" / "msmformer_rgbd.py"))
    assert OmegaConf.to_container(full.model, resolve=True) == OmegaConf.to_container(published.model, resolve=True)
    assert full.optimizer.lr == published.optimizer.lr and full.train.max_iter == published.train.max_iter
    assert full.train.pretrain.max_iter == 200000 and os.path.isfile(full.train.pretrain.config_file)
    assert full.dataloader.train.dataset.height == 480 and full.demo.input_size == [480, 640]
    # the test set follows the training set's size and camera
    full = LazyConfig.apply_overrides(full, ["dataloader.train.dataset.height=240", "dataloader.train.dataset.width=320"])
    test_set = full.dataloader.test.synthetic_test.dataset
    assert (test_set.height, test_set.width, test_set.focal_scale) == (240, 320, 1.0)
    # the main job is that config made smaller
    main = LazyConfig.load(str(CONFIGS / "msmformer_rgbd.py"))
    assert main.dataloader.test.synthetic_test.dataset.height == main.dataloader.train.dataset.height == 96
    assert main.demo.input_size == [96, 128] and main.train.pretrain.overrides == []


def test_the_main_job_writes_checkpoint_metrics_and_overlays(tmp_path):
    env = dict(os.environ, MSM_DATASETS=str(tmp_path / "datasets"), OMP_NUM_THREADS="2")
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "tools" / "train_net.py"), "--config-file", str(CONFIGS / "msmformer_rgbd.py"),
           f"train.output_dir={out}", "train.max_iter=2", "train.pretrain.max_iter=3", "train.device=cpu",
           *TINY_MODEL, *TINY_DATA]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "model_final.pth").is_file()
    # stage 1, UCN embedding pre-training, ran first with stage 2's (tiny) backbone and data
    stage1 = torch.load(out / "pretrain" / "model_final.pth", weights_only=True)
    assert stage1["iteration"] == 2  # 3 iterations: 0..2
    stage2 = torch.load(out / "model_final.pth", weights_only=True)["model"]
    assert stage1["model"].keys() <= stage2.keys()
    assert stage1["model"]["backbone.fcn.resnet34_8s.conv1.weight"].shape[0] == 4  # width=4
    log = (out / "log.txt").read_text()
    assert "Stage 1 done: stage 2 starts from" in log
    metrics = json.loads((out / "synthetic_test_uois_metrics.json").read_text())
    assert {"overlap_f", "boundary_f", "percent_75"} <= set(metrics["uois"])
    assert metrics["uois"]["n_images"] == 5
    overlays = sorted((out / "overlays").glob("*.png"))
    assert len(overlays) == 2
    img = cv2.imread(str(overlays[0]))
    assert img.shape[0] == 32 and img.shape[1] > 3 * 48  # image | truth | prediction | confidence
    # the sets were cached under $MSM_DATASETS/synthetic_tabletop/
    cached = sorted(p.name for p in (tmp_path / "datasets" / "synthetic_tabletop").iterdir())
    assert len(cached) == 2 and cached[0].startswith("test_") and cached[1].startswith("train_")


def test_stage_1_is_not_trained_again_and_must_fit_stage_2(tmp_path):
    cfg = LazyConfig.apply_overrides(LazyConfig.load(str(CONFIGS / "msmformer_rgbd.py")),
                                     [f"train.output_dir={tmp_path}", *TINY_MODEL])
    model = instantiate(cfg.model)
    final = tmp_path / "pretrain" / "model_final.pth"
    final.parent.mkdir()
    # a stage-1 checkpoint of another backbone width is there already: reused, then refused
    other = LazyConfig.apply_overrides(LazyConfig.load(str(CONFIGS / "ucn_rgbd.py")), [*TINY_MODEL[:1], "model.backbone.width=8"])
    torch.save({"model": instantiate(other.model).state_dict()}, final)
    assert do_pretrain(cfg) == str(final)
    with pytest.raises(ValueError, match="does not fit stage 2's backbone: missing \\[\\], wrong shape \\['backbone.fcn"):
        check_backbone_fits(str(final), model)
    torch.save({"model": {k: v for k, v in model.state_dict().items() if k.startswith("backbone.")}}, final)
    check_backbone_fits(str(final), model)  # fits
    cfg.train.pretrain.config_file = str(CONFIGS / "msmformer_rgbd.py")  # has a pretrain of its own
    final.unlink()
    with pytest.raises(ValueError, match="has a train.pretrain of its own"):
        do_pretrain(cfg)


def test_cache_is_keyed_by_parameters_and_reused(tmp_path, monkeypatch):
    kw = dict(split="test", num_scenes=1, seed=5, height=24, width=32, root=str(tmp_path), progress=False)
    first = synthetic_tabletop_dicts(**kw)
    assert len(first) == 5 and first[0]["height"] == 24 and first[0]["background_labels"] == [1]
    assert os.path.isfile(first[0]["depth_file_name"])
    calls = []
    monkeypatch.setattr(cache, "_generate", lambda *a: calls.append(a))
    assert synthetic_tabletop_dicts(**kw) == first and not calls  # cached: not generated again
    spec = {k: v for k, v in kw.items() if k not in ("progress", "root")}
    root = kw["root"]
    assert SyntheticSetSpec(**{**spec, "seed": 6}).cache_dir(root) != SyntheticSetSpec(**spec).cache_dir(root)
    with pytest.raises(ValueError, match="split"):
        SyntheticSetSpec(**{**spec, "split": "val"})


def test_an_interrupted_generation_is_redone_not_used(tmp_path, monkeypatch):
    kw = dict(split="train", num_scenes=1, seed=0, height=24, width=32, root=str(tmp_path), progress=False)
    final = SyntheticSetSpec(split="train", num_scenes=1, seed=0, height=24, width=32).cache_dir(str(tmp_path))
    import msm_plugin.scenegen.cache as synth

    real = synth.generate_dataset

    def crash(out, **k):
        real(out, **{**k, "num_scenes": 1})
        raise KeyboardInterrupt

    monkeypatch.setattr(synth, "generate_dataset", crash)
    with pytest.raises(KeyboardInterrupt):
        synthetic_tabletop_dicts(**kw)
    assert not os.path.exists(final)  # only a partial folder was left
    monkeypatch.setattr(synth, "generate_dataset", real)
    # a partial folder of a dead process is removed; the set is generated in full
    stale = f"{final}.partial-999999999"
    os.makedirs(stale)
    dicts = synthetic_tabletop_dicts(**kw)
    assert len(dicts) == 5 and os.path.isfile(os.path.join(final, "COMPLETE.json"))
    assert not os.path.exists(stale)
