"""A tiny CPU training config for the engine and train_net tests (no test set)."""
from msm_plugin.config import LazyCall as L

from ...configs.common.optim import AdamW as optimizer
from ...configs.common.schedule import lr_multiplier
from ...configs.common.train import train
from .toy_engine import ToyLoader, ToyRegressor

model = L(ToyRegressor)(in_dim=4, hidden=8)
dataloader = dict(train=L(ToyLoader)(batch_size=4, seed=0, in_dim=4, nan_at=None))

optimizer.lr = 1e-2
lr_multiplier.warmup_length = 0.1
train.output_dir = "./output/engine_tiny"
train.max_iter = 20
train.device = "cpu"
train.amp = "fp32"
train.checkpointer.period = 5
train.checkpointer.max_to_keep = 2
train.eval_period = 0
train.log_period = 5
train.seed = 0
