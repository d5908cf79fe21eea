"""`train_net.py --eval-only` on the real-frames config scores what msm-segment writes: its
"uois+" (the TestTimeWrapper's refined_label_map) equals score_frames' model+refine, and its
"uois" the model's own, on the same tiny generated Tabletop set."""
import json

import pytest

from helpers.shared_data import ROOT, load_file_module
from helpers.tiny_model import save_tiny_model


@pytest.fixture(scope="module")
def tod(tmp_path_factory):
    from msm_plugin.scenegen import generate_dataset

    root = tmp_path_factory.mktemp("tod")
    generate_dataset(str(root), fmt="tod", num_scenes=1, seed=3, height=60, width=80)
    return root


def test_eval_only_reports_the_refined_metrics_score_frames_reports(tod, tmp_path):
    from msm_plugin.checkpoint import Checkpointer
    from msm_plugin.config import LazyCall as L
    from msm_plugin.config import LazyConfig, instantiate
    from msm_plugin.data import build_test_loader
    from msm_plugin.data.datasets.tabletop import load_tabletop
    from msm_plugin.engine import do_test
    from msm_plugin.registry import build_dataset_mapper, build_evaluator

    config, weights = save_tiny_model(tmp_path)
    # score_frames: msm-segment's Predictor on the Tabletop views
    sf = load_file_module(ROOT / "tools" / "score_frames.py", "score_frames_eval_tool")
    out = tmp_path / "scores"
    assert sf.main(["--tabletop", str(tod), "--output", str(out), "--methods", "model",
                    "--config-file", config, "--weights", weights]) == 0
    mean = json.loads((out / "scores.json").read_text())["mean"]

    # --eval-only: the config's model (a TestTimeWrapper), its weights, do_test on the same views
    cfg = LazyConfig.load(config)
    cfg.dataloader = dict(
        test=dict(tod=L(build_test_loader)(dataset=L(load_tabletop)(root=str(tod), split="train"),
                                           mapper=L(build_dataset_mapper)(name="RGBDDatasetMapper", is_train=False))),
        evaluator=L(build_evaluator)(name="UOISEvaluator"))
    model = instantiate(cfg.model)
    Checkpointer(model).load(weights)
    results = do_test(cfg, model.eval())["tod"]
    assert results["uois+"] != results["uois"]  # the refinement changed something: the check has teeth
    assert results["uois+"]["n_images"] == mean["model+refine"]["n_frames"] > 0
    for key in ("overlap_f", "boundary_f", "percent_75", "miou", "overlap_p", "overlap_r"):
        assert results["uois+"][key] == pytest.approx(100 * mean["model+refine"][key], abs=1e-9), key
        assert results["uois"][key] == pytest.approx(100 * mean["model"][key], abs=1e-9), key
    for key in ("n_pred", "n_gt", "n_matched"):
        assert results["uois+"][key] == mean["model+refine"][key]
        assert results["uois"][key] == mean["model"][key]
