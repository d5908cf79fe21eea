"""The two training stages of msm-segment's zoom-in network: the same network and crops, the
second stage at the crop size msm-segment runs it at, starting from the first's weights."""
from pathlib import Path

from msm_plugin.config import LazyConfig

SYNTHETIC = Path(__file__).resolve().parents[3] / "configs" / "synthetic"


def test_zoom_in_stages_share_the_network_and_differ_in_crop_size_and_start():
    one = LazyConfig.load(str(SYNTHETIC / "msmformer_rgbd_real_zoomin.py"))
    two = LazyConfig.load(str(SYNTHETIC / "msmformer_rgbd_real_zoomin_96.py"))
    assert sorted(two.keys()) == ["dataloader", "lr_multiplier", "model", "optimizer", "train"]  # no stray names
    assert str(one.model) == str(two.model)
    test_size = list(two.model.input_size)
    assert test_size == [96, 96]
    for cfg, crop in ((one, 128), (two, 96)):
        for mapper in (cfg.dataloader.train.mapper, cfg.dataloader.test.synthetic_test.mapper):
            assert mapper.zoom_in is True and mapper.crop_size == crop
    assert two.dataloader.train.mapper.crop_size == test_size[0]  # trained at the size it runs at
    assert two.train.init_checkpoint == one.train.output_dir.rstrip("/") + "/model_final.pth"
    assert two.train.output_dir != one.train.output_dir and two.optimizer.lr < one.optimizer.lr
