"""A tiny whole pipeline in the layout of the shipped one: the real-frames TestTimeWrapper around
a ZoomInRefiner of two tiny seeded MSMFormers, with its paste rule, saved as YAML + ONE weights
file holding both networks (keys first_stage.*, second_stage.*)."""
import copy
from pathlib import Path
from typing import Tuple

import torch

from helpers.tiny_model import REAL_CONFIG, tiny_config


def save_tiny_pipeline(folder: Path, *, crop_size: int = 64, keep_unrefined: bool = True, min_inside: float = 0.45,
                       edges: bool = False, seed: int = 0, name: str = "pipeline.yaml") -> Tuple[str, str]:
    """(config YAML, weights) of the pipeline; its rule differs from the shipped one's
    (crop 96, min_inside 0.3) so that a rule taken from elsewhere shows."""
    from msm_plugin.config import LazyCall as L
    from msm_plugin.config import LazyConfig, instantiate
    from msm_plugin.modeling.zoom_in import ZoomInRefiner

    cfg = tiny_config(edges=edges)
    net = cfg.model.model
    cfg.model.model = L(ZoomInRefiner)(first_stage=net, second_stage=copy.deepcopy(net), crop_size=crop_size,
                                       keep_unrefined=keep_unrefined, min_inside=min_inside)
    torch.manual_seed(seed)
    model = instantiate(cfg.model)
    weights = folder / f"{Path(name).stem}.pth"
    torch.save({"model": model.model.state_dict()}, weights)
    keep = LazyConfig.load(str(REAL_CONFIG), keys=["model"])
    keep.model = cfg.model
    LazyConfig.save(keep, str(folder / name))
    return str(folder / name), str(weights)
