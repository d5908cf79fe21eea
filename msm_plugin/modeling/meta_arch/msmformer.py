"""MSMFormer: backbone -> pixel decoder -> (mean-shift) transformer decoder, with the
input preprocessing and the instance post-processing of the published model."""
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

from msm_plugin.registry import META_ARCH_REGISTRY
from msm_plugin.structures import ImageBatch, batch_inputs, pad_to
from msm_plugin.utils.compile import CompiledForward
from msm_plugin.utils.precision import ResolvedPrecision, check_precision, precision_autocast, resolve_precision

from .instance_inference import batch_instance_inference, instance_inference
from .mask_head import MaskFormerHead

INPUT_FORMATS = ("rgbd", "rgb")


def float_outputs(outputs: Dict[str, object]) -> Dict[str, object]:
    """The decoder's outputs with every logit tensor (aux outputs too) in float32."""
    out = {k: v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in outputs.items()}
    if "aux_outputs" in outputs:
        out["aux_outputs"] = [float_outputs(aux) for aux in outputs["aux_outputs"]]
    return out


@META_ARCH_REGISTRY.register()
class MSMFormer(nn.Module):
    """Mean Shift Mask Transformer for unseen object instance segmentation.

    Input: ``list[dict]`` as in docs/CONTRACTS.md: "image" (3, H, W) uint8 BGR, "xyz"
    (3, H, W) float metres (RGB-D models; a point with a NaN/inf coordinate, i.e. missing
    depth, is set to 0), optional "height"/"width" (output size), "instances" when training.

    Preprocessing (``msm_plugin.structures.batch_inputs``): ``(image - pixel_mean) /
    pixel_std`` per BGR channel, then zero-padding of image and xyz at the bottom/right to a
    multiple of ``size_divisibility``.

    Output: training: dict of weighted scalar losses; inference: per image
    {"instances": {"masks" (N, h, w) bool, "scores" (N,)} sorted by score,
     "label_map" (h, w) int64 (ids 1..N in score order; the most confident mask wins
     each pixel), "confidence" (h, w) float in [0, 1]} at (h, w) = (height, width).

    Post-processing (the authors' instance inference, ``instance_inference.py``): softmax
    over the 3 logits; top-K of the flattened (query, class in {0 background, 1 object})
    probabilities; mask = logit > 0; score = class probability x mean sigmoid inside the
    mask; keep score > ``score_threshold``; optionally drop masks mostly covered by more
    confident ones (``overlap_threshold``). Confidence: per kept mask, ReLU(mask logit)
    divided by its maximum inside the mask, read from the mask that owns each pixel; 0
    elsewhere.

    Args:
        backbone: ``forward(image, xyz=None) -> dict`` of feature maps.
        pixel_decoder: ``forward_features(features) -> (mask_features, multi_scale_features)``.
        transformer_decoder: the predictor (``MSDecoder``, ``MaskedDecoder``).
        criterion: ``SetCriterion`` (training losses).
        input_format: "rgbd" (image + xyz) or "rgb" (image only).
        pixel_mean: per-channel mean in 0..255 units, in the image's BGR channel order.
        pixel_std: per-channel std in 0..255 units.
        size_divisibility: pad H and W up to a multiple of it.
        score_threshold: keep instances whose score exceeds it.
        overlap_threshold: then, in score order, drop a mask whose pixels not already
            taken by more confident kept masks are under this fraction of its area
            (Mask2Former's panoptic rule; 0 = keep all, as published).
        topk: candidates taken from the flattened (query, class) probabilities.
        num_queries: optional, for configs that list it: must equal the decoder's
            ``num_queries`` (the model's query count is the decoder's; see ``num_queries``).
        channels_last: feed the backbone channels_last (NHWC) tensors: faster convolutions
            (oneDNN on CPU, tensor cores on CUDA); outputs equal up to float rounding.
            None (default): at inference only (eval mode), where it was measured faster;
            training keeps NCHW (faster for the small CPU training batches).
        freeze_backbone: train the decoder only (after UCN pre-training): the backbone's
            parameters do not require grad (so autograd records nothing there), and its
            BatchNorm stays in eval mode (the pre-trained running statistics are kept).
        compile_backbone: at inference (eval mode), run the backbone through
            ``torch.compile`` (``msm_plugin.utils.compile.CompiledForward``: eager mode,
            silently, where compiling fails, e.g. without a C compiler). The first call of
            each input size compiles (about 30 s on a 2-core CPU); docs/BENCHMARKS.md.
        precision: of inference (eval mode): "fp32" (exact, the default), "bf16" (the
            backbone and pixel decoder under bfloat16 autocast, the decoder's pixel-sized
            products in bfloat16 and its query-sized math in float32; outputs float32) or
            "auto" (bf16 where the device computes bf16 natively, ``msm_plugin.utils.
            precision``). "bf16" on a CPU without native bf16 runs emulated, slowly, with a
            warning. Training follows the trainer's autocast (``train.amp``) instead.
    """

    def __init__(
        self,
        *,
        backbone: nn.Module,
        pixel_decoder: nn.Module,
        transformer_decoder: nn.Module,
        criterion: nn.Module,
        input_format: str = "rgbd",
        pixel_mean: Sequence[float] = (102.9801, 115.9465, 122.7717),
        pixel_std: Sequence[float] = (255.0, 255.0, 255.0),
        size_divisibility: int = 32,
        score_threshold: float = 0.7,
        overlap_threshold: float = 0.0,
        topk: int = 20,
        num_queries: Optional[int] = None,
        channels_last: Optional[bool] = None,
        freeze_backbone: bool = False,
        compile_backbone: bool = False,
        precision: str = "fp32",
    ):
        super().__init__()
        check_precision(precision, where="MSMFormer: precision")
        if input_format not in INPUT_FORMATS:
            raise ValueError(f"MSMFormer: input_format must be one of {INPUT_FORMATS}, got {input_format!r}")
        if len(pixel_mean) != 3 or len(pixel_std) != 3:
            raise ValueError(f"MSMFormer: pixel_mean/pixel_std need 3 values, got {pixel_mean}, {pixel_std}")
        self.backbone = backbone
        decoder_queries = getattr(transformer_decoder, "num_queries", None)
        if num_queries is not None and decoder_queries is not None and num_queries != decoder_queries:
            raise ValueError(
                f"MSMFormer: num_queries={num_queries} but the transformer decoder has "
                f"num_queries={decoder_queries}; set model.transformer_decoder.num_queries only"
            )
        # sem_seg_head.{pixel_decoder, predictor}: the module names of the published checkpoints
        self.sem_seg_head = MaskFormerHead(pixel_decoder=pixel_decoder, predictor=transformer_decoder)
        self.criterion = criterion
        self.input_format = input_format
        self.size_divisibility = size_divisibility
        self.score_threshold = score_threshold
        if not 0.0 <= overlap_threshold <= 1.0:
            raise ValueError(f"MSMFormer: overlap_threshold must be in [0, 1], got {overlap_threshold!r}")
        self.overlap_threshold = overlap_threshold
        self.topk = topk
        self.channels_last = channels_last
        self.freeze_backbone = freeze_backbone
        self.precision = precision
        if freeze_backbone:
            self.backbone.requires_grad_(False)
        # a plain attribute, not a submodule: state-dict keys stay the backbone's
        self._compiled_backbone = CompiledForward(module=backbone, name="backbone") if compile_backbone else None
        # not saved in checkpoints (the published ones have no such keys)
        self.register_buffer("pixel_mean", torch.tensor(pixel_mean, dtype=torch.float32).view(3, 1, 1), False)
        self.register_buffer("pixel_std", torch.tensor(pixel_std, dtype=torch.float32).view(3, 1, 1), False)

    @property
    def num_queries(self) -> int:
        """The decoder's query count Q."""
        return self.sem_seg_head.predictor.num_queries

    @property
    def device(self) -> torch.device:
        return self.pixel_mean.device

    def train(self, mode: bool = True) -> "MSMFormer":
        super().train(mode)
        if self.freeze_backbone:
            self.backbone.eval()
        return self

    # ---------------------------------------------------------------- preprocessing
    def preprocess(self, batched_inputs: List[dict]) -> ImageBatch:
        """Check, normalise and zero-pad (msm_plugin.structures.batch_inputs). Returns image
        (B, 3, Hp, Wp) float, xyz (B, 3, Hp, Wp) or None, and the unpadded (H, W) of each input."""
        # RGB model: the published weights expect RGB-ordered ImageNet statistics applied
        # to BGR channels (the authors' loaders do this); the config keeps that quirk.
        return batch_inputs(
            batched_inputs,
            pixel_mean=self.pixel_mean,
            pixel_std=self.pixel_std,
            size_divisibility=self.size_divisibility,
            use_xyz=self.input_format == "rgbd",
            where="MSMFormer",
        )

    # ---------------------------------------------------------------- forward
    def raw_outputs(self, batched_inputs: List[dict]) -> Dict[str, object]:
        """The decoder's outputs at the padded resolution (for parity checks and tools):
        {"pred_logits" (B, Q, 3), "pred_masks" (B, Q, H', W'), "aux_outputs": [...]},
        with H' x W' the mask-feature size of the padded input."""
        images, xyz, _ = self.preprocess(batched_inputs)
        return self._decode(images, xyz)

    def resolved_precision(self) -> ResolvedPrecision:
        """What ``precision`` is on this model's device (fp32 or bf16, and why)."""
        return resolve_precision(self.precision, self.device, where="MSMFormer: precision")

    def _decode(self, images: torch.Tensor, xyz: Optional[torch.Tensor]) -> Dict[str, object]:
        if self.training or self.precision == "fp32":
            return self._decode_as_is(images, xyz)
        with precision_autocast(self.resolved_precision(), self.device.type):
            return self._decode_as_is(images, xyz)

    def _decode_as_is(self, images: torch.Tensor, xyz: Optional[torch.Tensor]) -> Dict[str, object]:
        channels_last = (not self.training) if self.channels_last is None else self.channels_last
        if channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
            xyz = None if xyz is None else xyz.contiguous(memory_format=torch.channels_last)
        # a frozen backbone records no graph: none of its parameters requires grad
        backbone = self.backbone
        if self._compiled_backbone is not None and not self.training and not torch.is_grad_enabled():
            backbone = self._compiled_backbone
        features = backbone(images, xyz) if xyz is not None else backbone(images)
        return self.sem_seg_head(features)

    def forward(self, batched_inputs: List[dict]):
        """See the class docstring for inputs and outputs."""
        images, xyz, sizes = self.preprocess(batched_inputs)
        outputs = self._decode(images, xyz)
        if self.training:
            targets = self._prepare_targets(batched_inputs, tuple(images.shape[-2:]))
            # the losses and the matcher in float32, whatever autocast ran the forward in
            with torch.autocast(device_type=self.device.type, enabled=False):
                return self.criterion(float_outputs(outputs), targets)
        return batch_instance_inference(
            outputs["pred_logits"], outputs["pred_masks"], batched_inputs, padded=tuple(images.shape[-2:]),
            image_sizes=sizes, score_threshold=self.score_threshold, topk=self.topk,
            overlap_threshold=self.overlap_threshold,
        )

    def _prepare_targets(self, batched_inputs: List[dict], padded: Tuple[int, int]) -> List[Dict[str, torch.Tensor]]:
        targets = []
        for i, d in enumerate(batched_inputs):
            inst = d.get("instances")
            if inst is None:
                raise ValueError(f"MSMFormer (training): input {i} has no 'instances'")
            masks, classes = inst.get("masks"), inst.get("classes")
            if masks is None or classes is None:
                raise ValueError(f"MSMFormer (training): input {i} 'instances' needs 'masks' and 'classes', got {sorted(inst)}")
            if masks.dim() != 3 or masks.shape[-2:] != d["image"].shape[-2:] or masks.shape[0] != classes.shape[0]:
                raise ValueError(
                    f"MSMFormer (training): input {i} 'instances': masks {tuple(masks.shape)} must be "
                    f"(N, H, W) with N = len(classes) = {classes.shape[0]} and (H, W) = image size "
                    f"{tuple(d['image'].shape[-2:])}"
                )
            padded_masks = pad_to(masks.to(self.device).bool(), padded)
            targets.append({"labels": classes.to(self.device, torch.int64), "masks": padded_masks})
        return targets

    # ---------------------------------------------------------------- post-processing
    def postprocess(
        self,
        logits: torch.Tensor,
        mask_logits: torch.Tensor,
        padded: Tuple[int, int],
        size: Tuple[int, int],
        out_size: Tuple[int, int],
    ) -> dict:
        """One image's instance post-processing with this model's thresholds
        (``instance_inference``, shared with the runners of an exported network).

        Args:
            logits: (Q, 3) class logits.
            mask_logits: (Q, H', W') mask logits at mask-feature resolution.
            padded: (Hp, Wp) padded input size (masks are first resized to it).
            size: (H, W) unpadded input size (masks are cropped to it).
            out_size: (height, width) of the output.
        """
        return instance_inference(
            logits, mask_logits, padded=padded, size=size, out_size=out_size,
            score_threshold=self.score_threshold, topk=self.topk, overlap_threshold=self.overlap_threshold,
        )
