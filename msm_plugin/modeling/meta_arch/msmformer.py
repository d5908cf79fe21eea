"""MSMFormer: backbone -> pixel decoder -> (mean-shift) transformer decoder, with the
input preprocessing and the instance post-processing of the published model."""
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from msm_plugin.registry import META_ARCH_REGISTRY

from .mask_head import MaskFormerHead

INPUT_FORMATS = ("rgbd", "rgb")


@META_ARCH_REGISTRY.register()
class MSMFormer(nn.Module):
    """Mean Shift Mask Transformer for unseen object instance segmentation.

    Input: ``list[dict]`` as in docs/CONTRACTS.md: "image" (3, H, W) uint8 BGR, "xyz"
    (3, H, W) float metres (RGB-D models; NaN/inf, i.e. missing depth, is set to 0),
    optional "height"/"width" (output size), "instances" when training.

    Preprocessing: ``(image - pixel_mean) / pixel_std`` per BGR channel, then zero-padding
    of image and xyz at the bottom/right to a multiple of ``size_divisibility``.

    Output: training: dict of weighted scalar losses; inference: per image
    {"instances": {"masks" (N, h, w) bool, "scores" (N,)} sorted by score,
     "label_map" (h, w) int64 (ids 1..N in score order; the most confident mask wins
     each pixel), "confidence" (h, w) float in [0, 1]} at (h, w) = (height, width).

    Post-processing (the authors' instance inference): softmax over the 3 logits; top-K
    of the flattened (query, class in {0 background, 1 object}) probabilities; mask =
    logit > 0; score = class probability x mean sigmoid inside the mask; keep score >
    ``score_threshold``; optionally drop masks mostly covered by more confident ones
    (``overlap_threshold``). Confidence: per kept mask, ReLU(mask logit) divided by its
    maximum inside the mask, read from the mask that owns each pixel; 0 elsewhere.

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
        num_queries: the decoder's query count (checked against its output).
        channels_last: feed the backbone channels_last (NHWC) tensors: faster convolutions
            (oneDNN on CPU, tensor cores on CUDA); outputs equal up to float rounding.
            None (default): at inference only (eval mode), where it was measured faster;
            training keeps NCHW (faster for the small CPU training batches).
        freeze_backbone: train the decoder only (after UCN pre-training): the backbone's
            parameters do not require grad (so autograd records nothing there), and its
            BatchNorm stays in eval mode (the pre-trained running statistics are kept).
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
        num_queries: int = 100,
        channels_last: Optional[bool] = None,
        freeze_backbone: bool = False,
    ):
        super().__init__()
        if input_format not in INPUT_FORMATS:
            raise ValueError(f"MSMFormer: input_format must be one of {INPUT_FORMATS}, got {input_format!r}")
        if len(pixel_mean) != 3 or len(pixel_std) != 3:
            raise ValueError(f"MSMFormer: pixel_mean/pixel_std need 3 values, got {pixel_mean}, {pixel_std}")
        self.backbone = backbone
        self.sem_seg_head = MaskFormerHead(pixel_decoder=pixel_decoder, predictor=transformer_decoder)
        self.criterion = criterion
        self.input_format = input_format
        self.size_divisibility = size_divisibility
        self.score_threshold = score_threshold
        if not 0.0 <= overlap_threshold <= 1.0:
            raise ValueError(f"MSMFormer: overlap_threshold must be in [0, 1], got {overlap_threshold!r}")
        self.overlap_threshold = overlap_threshold
        self.topk = topk
        self.num_queries = num_queries
        self.channels_last = channels_last
        self.freeze_backbone = freeze_backbone
        if freeze_backbone:
            self.backbone.requires_grad_(False)
        # not saved in checkpoints (the published ones have no such keys)
        self.register_buffer("pixel_mean", torch.tensor(pixel_mean, dtype=torch.float32).view(3, 1, 1), False)
        self.register_buffer("pixel_std", torch.tensor(pixel_std, dtype=torch.float32).view(3, 1, 1), False)

    @property
    def device(self) -> torch.device:
        return self.pixel_mean.device

    def train(self, mode: bool = True) -> "MSMFormer":
        super().train(mode)
        if self.freeze_backbone:
            self.backbone.eval()
        return self

    # ---------------------------------------------------------------- preprocessing
    def _check_inputs(self, batched_inputs: List[dict]) -> None:
        if not isinstance(batched_inputs, (list, tuple)) or len(batched_inputs) == 0:
            raise ValueError("MSMFormer: expected a non-empty list of input dicts")
        for i, d in enumerate(batched_inputs):
            image = d.get("image") if isinstance(d, dict) else None
            if not isinstance(image, torch.Tensor):
                raise ValueError(f"MSMFormer: input {i} has no 'image' tensor (keys: {sorted(d) if isinstance(d, dict) else type(d)})")
            if image.dtype != torch.uint8:
                raise TypeError(f"MSMFormer: input {i} 'image' must be uint8 BGR, got {image.dtype}")
            if image.dim() != 3 or image.shape[0] != 3:
                raise ValueError(f"MSMFormer: input {i} 'image' must be (3, H, W), got shape {tuple(image.shape)}")
            if self.input_format != "rgbd":
                continue
            xyz = d.get("xyz")
            if xyz is None:
                raise ValueError(f"MSMFormer(input_format='rgbd'): input {i} has no 'xyz' (keys: {sorted(d)})")
            if not isinstance(xyz, torch.Tensor) or not xyz.is_floating_point():
                raise TypeError(
                    f"MSMFormer: input {i} 'xyz' must be a float tensor in metres, got "
                    f"{xyz.dtype if isinstance(xyz, torch.Tensor) else type(xyz)}"
                )
            if xyz.dim() != 3 or xyz.shape[0] != 3:
                raise ValueError(f"MSMFormer: input {i} 'xyz' must be (3, H, W), got shape {tuple(xyz.shape)}")
            if xyz.shape[-2:] != image.shape[-2:]:
                raise ValueError(
                    f"MSMFormer: input {i} 'image' {tuple(image.shape[-2:])} and 'xyz' "
                    f"{tuple(xyz.shape[-2:])} differ in size"
                )

    def _padded_size(self, sizes: List[Tuple[int, int]]) -> Tuple[int, int]:
        h = max(s[0] for s in sizes)
        w = max(s[1] for s in sizes)
        d = self.size_divisibility
        if d > 1:
            h, w = (h + d - 1) // d * d, (w + d - 1) // d * d
        return h, w

    def preprocess(self, batched_inputs: List[dict]) -> Tuple[torch.Tensor, Optional[torch.Tensor], List[Tuple[int, int]]]:
        """Normalise and zero-pad. Returns image (B, 3, Hp, Wp) float, xyz (B, 3, Hp, Wp)
        or None, and the unpadded (H, W) of each input."""
        self._check_inputs(batched_inputs)
        sizes = [tuple(d["image"].shape[-2:]) for d in batched_inputs]
        hp, wp = self._padded_size(sizes)
        b = len(batched_inputs)
        images = torch.zeros((b, 3, hp, wp), dtype=torch.float32, device=self.device)
        xyz = torch.zeros_like(images) if self.input_format == "rgbd" else None
        for i, d in enumerate(batched_inputs):
            h, w = sizes[i]
            # RGB model: the published weights expect RGB-ordered ImageNet statistics applied
            # to BGR channels (the authors' loaders do this); the config keeps that quirk.
            images[i, :, :h, :w] = (d["image"].to(self.device, torch.float32) - self.pixel_mean) / self.pixel_std
            if xyz is not None:
                p = d["xyz"].to(self.device, torch.float32)
                xyz[i, :, :h, :w] = torch.where(torch.isfinite(p), p, torch.zeros_like(p))
        return images, xyz, sizes

    # ---------------------------------------------------------------- forward
    def raw_outputs(self, batched_inputs: List[dict]) -> Dict[str, object]:
        """The decoder's outputs at the padded resolution (for parity checks and tools):
        {"pred_logits" (B, Q, 3), "pred_masks" (B, Q, H', W'), "aux_outputs": [...]},
        with H' x W' the mask-feature size of the padded input."""
        images, xyz, _ = self.preprocess(batched_inputs)
        return self._decode(images, xyz)

    def _decode(self, images: torch.Tensor, xyz: Optional[torch.Tensor]) -> Dict[str, object]:
        channels_last = (not self.training) if self.channels_last is None else self.channels_last
        if channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
            xyz = None if xyz is None else xyz.contiguous(memory_format=torch.channels_last)
        # a frozen backbone records no graph: none of its parameters requires grad
        features = self.backbone(images, xyz) if xyz is not None else self.backbone(images)
        return self.sem_seg_head(features)

    def forward(self, batched_inputs: List[dict]):
        """See the class docstring for inputs and outputs."""
        images, xyz, sizes = self.preprocess(batched_inputs)
        outputs = self._decode(images, xyz)
        if outputs["pred_logits"].shape[1] != self.num_queries:
            raise ValueError(
                f"MSMFormer: num_queries={self.num_queries} but the decoder returned "
                f"{outputs['pred_logits'].shape[1]} queries"
            )
        if self.training:
            targets = self._prepare_targets(batched_inputs, tuple(images.shape[-2:]))
            return self.criterion(outputs, targets)
        results = []
        for i, d in enumerate(batched_inputs):
            out_size = (int(d.get("height", sizes[i][0])), int(d.get("width", sizes[i][1])))
            results.append(
                self.postprocess(
                    outputs["pred_logits"][i], outputs["pred_masks"][i], tuple(images.shape[-2:]), sizes[i], out_size
                )
            )
        return results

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
            padded_masks = torch.zeros((masks.shape[0],) + padded, dtype=torch.bool, device=self.device)
            padded_masks[:, : masks.shape[1], : masks.shape[2]] = masks.to(self.device).bool()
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
        """One image's instance post-processing (see the class docstring).

        Args:
            logits: (Q, 3) class logits.
            mask_logits: (Q, H', W') mask logits at mask-feature resolution.
            padded: (Hp, Wp) padded input size (masks are first resized to it).
            size: (H, W) unpadded input size (masks are cropped to it).
            out_size: (height, width) of the output.
        """
        probs = logits.float().softmax(-1)[:, :-1]  # (Q, 2): background, object
        num_cls = probs.shape[1]
        k = min(self.topk, probs.numel())
        top_scores, top_idx = probs.flatten().topk(k, sorted=True)
        query_idx = torch.div(top_idx, num_cls, rounding_mode="floor")
        # resizing is per channel, so the K chosen queries can be resized alone
        m = mask_logits[query_idx][None].float()
        m = F.interpolate(m, size=padded, mode="bilinear", align_corners=False)
        m = m[:, :, : size[0], : size[1]]
        if tuple(out_size) != tuple(size):
            m = F.interpolate(m, size=out_size, mode="bilinear", align_corners=False)
        m = m[0]
        masks = m > 0
        maskf = masks.flatten(1).float()
        mask_scores = (m.sigmoid().flatten(1) * maskf).sum(1) / (maskf.sum(1) + 1e-6)
        scores = top_scores * mask_scores
        keep = scores > self.score_threshold
        scores, masks, m = scores[keep], masks[keep], m[keep]
        # stable descending order (ties broken by top-K rank): deterministic
        order = torch.sort(scores, descending=True, stable=True)[1]
        scores, masks, m = scores[order], masks[order], m[order]
        if self.overlap_threshold > 0 and masks.shape[0] > 0:
            # Mask2Former's overlap rule: drop a mask that more confident kept masks mostly
            # cover (duplicates, fragments), so the next ones may claim its pixels
            taken = torch.zeros_like(masks[0])
            kept = []
            for j in range(masks.shape[0]):
                area = masks[j].sum()
                visible = (masks[j] & ~taken).sum()
                if area > 0 and visible >= self.overlap_threshold * area:
                    kept.append(j)
                    taken |= masks[j]
            kept = torch.tensor(kept, dtype=torch.long, device=masks.device)
            scores, masks, m = scores[kept], masks[kept], m[kept]

        h, w = out_size
        label_map = torch.zeros((h, w), dtype=torch.int64, device=m.device)
        confidence = torch.zeros((h, w), dtype=torch.float32, device=m.device)
        # paint the least confident first so the most confident mask wins each pixel
        for j in range(masks.shape[0] - 1, -1, -1):
            mj = masks[j]
            label_map[mj] = j + 1
            sim = F.relu(m[j]) * mj
            peak = sim.max()
            confidence[mj] = (sim / peak)[mj] if peak > 0 else 0.0
        return {
            "instances": {"masks": masks, "scores": scores},
            "label_map": label_map,
            "confidence": confidence.clamp_(0.0, 1.0),
        }
