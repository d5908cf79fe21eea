"""The shipped pipeline's config is its training configs' composition, and names its networks'
weights wherever the package is installed (model_zoo://NAME)."""
import os
from pathlib import Path

import pytest
import yaml

from msm_plugin.checkpoint import resolve_model_zoo_path
from msm_plugin.config import LazyConfig
from msm_plugin.engine.run_checks import check_eval_weights
from msm_plugin.model_zoo import DEFAULT_CONFIG, FIRST_STAGE_WEIGHTS, MODEL_ZOO_DIR, ZOOM_IN_WEIGHTS, export_config
from msm_plugin.utils.errors import UserFacingError, UserInputError

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "configs" / "synthetic" / "msmformer_rgbd_real_pipeline.py"


def test_model_zoo_paths_name_files_of_the_model_zoo_only():
    assert resolve_model_zoo_path("model_zoo://real_msmformer_rgbd.pth") == FIRST_STAGE_WEIGHTS
    assert resolve_model_zoo_path("out/model_final.pth") == "out/model_final.pth"
    for bad in ("model_zoo://", "model_zoo://../setup.py", "model_zoo:///etc/passwd"):
        with pytest.raises(UserFacingError, match="name a file of msm_plugin/model_zoo"):
            resolve_model_zoo_path(bad)


@pytest.mark.skipif(not os.path.isfile(DEFAULT_CONFIG), reason="no shipped model in msm_plugin/model_zoo")
def test_the_shipped_config_is_the_pipeline_config_exported(tmp_path):
    export_config(str(PIPELINE), str(tmp_path / "pipeline.yaml"))
    assert yaml.safe_load((tmp_path / "pipeline.yaml").read_text()) == yaml.safe_load(open(DEFAULT_CONFIG))
    model = yaml.safe_load(open(DEFAULT_CONFIG))["model"]
    zoom = model["model"]
    assert zoom["_target_"].endswith("ZoomInRefiner")
    weights = [zoom[stage]["weights"] for stage in ("first_stage", "second_stage")]
    assert [resolve_model_zoo_path(w) for w in weights] == [FIRST_STAGE_WEIGHTS, ZOOM_IN_WEIGHTS]
    assert all(os.path.dirname(resolve_model_zoo_path(w)) == MODEL_ZOO_DIR for w in weights)


def test_eval_only_of_the_pipeline_config_needs_no_weights_but_each_network_its_own():
    cfg = LazyConfig.load(str(PIPELINE))
    check_eval_weights(cfg)  # each network names its weights: no --weights needed
    cfg.model.model.second_stage.weights = ""
    with pytest.raises(UserInputError, match="model.model.second_stage.weights is empty"):
        check_eval_weights(cfg)
