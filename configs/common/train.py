"""Training defaults (the MSMFormer recipe); later configs import and override them."""
import torch

train = dict(
    output_dir="./output",
    init_checkpoint="",
    # True: init_checkpoint must fit the model tensor for tensor. False (--weights-non-strict):
    # load the tensors that fit, leave the rest at initialisation (fine-tuning with a new head).
    init_strict=True,
    # About one epoch of the Tabletop Object Dataset (40k scenes x 7 views) at batch 4.
    max_iter=71000,
    # Mixed precision of the forward: "fp32", "bf16", "fp16" (CUDA, with a GradScaler) or "auto"
    # (bf16 where the device computes it natively, else fp32); losses and optimizer stay fp32.
    amp="fp16" if torch.cuda.is_available() else "fp32",
    # Full-model gradient-norm clipping (Mask2Former's "full_model" clip).
    clip_grad=dict(enabled=True, max_norm=0.01),
    ddp=dict(find_unused_parameters=False),
    checkpointer=dict(period=5000, max_to_keep=3),
    eval_period=5000,
    log_period=20,
    device="cuda" if torch.cuda.is_available() else "cpu",
    # >= 0: every RNG is reseeded from (seed, rank, iteration) each step, so a resumed run
    # is the same as an uninterrupted one. < 0: a random seed, no per-step reseeding.
    seed=0,
)
