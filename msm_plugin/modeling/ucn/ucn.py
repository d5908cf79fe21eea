"""UCN: a pixel-embedding network trained with a metric-learning loss and clustered by vMF
mean shift (Xiang et al., "Learning RGB-D Feature Embeddings for Unseen Object Instance
Segmentation", CoRL 2020), the pre-training of MSMFormer's backbone and a baseline."""
from typing import Any, Dict, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from msm_plugin.registry import META_ARCH_REGISTRY
from msm_plugin.structures import (
    batch_inputs,
    filter_labels_by_depth,
    label_map_to_masks,
    masks_to_label_map,
    pad_to,
    renumber_labels,
    resize_nearest,
)

from .embedding_loss import EmbeddingLoss, sample_pixels_per_cluster
from .mean_shift import vmf_mean_shift


@META_ARCH_REGISTRY.register()
class UCN(nn.Module):
    """Embedding backbone + EmbeddingLoss (training) / vMF mean shift (inference).

    Input: the model input dicts of docs/CONTRACTS.md ("image" (3, H, W) uint8 BGR, "xyz"
    (3, H, W) metres, training "instances" {"masks": (N, H, W) bool}). Preprocessing is
    MSMFormer's (``msm_plugin.structures.batch_inputs``): (BGR - pixel_mean) / pixel_std,
    XYZ with missing depth as 0, images of a batch zero-padded (bottom, right) to a common
    size.

    Training returns {"loss_intra", "loss_inter"}: clusters are the instances (1..N, a later
    mask wins an overlap) and the background (0, every pixel of no instance, table included),
    each subsampled to ``max_pixels_per_cluster`` random pixels.

    Inference returns, per image, {"instances": {"masks": (N, H, W) bool, "scores": (N,)
    ones}, "label_map": (H, W) int64, "confidence": (H, W)}: the mean shift clusters, the
    largest one background; objects failing the depth filter dropped, ids 1..N by decreasing
    size. ``confidence`` is max(0, cos) between a pixel's embedding and its cluster's centre,
    0 on background. Only an input's "image_size" region is clustered (the rest is padding);
    outputs are resized to the input's "height"/"width" when given.

    Args:
        backbone: module with forward(image (B, 3, H, W), xyz (B, 3, H, W) or None) ->
            {name: (B, D, H, W) unit embeddings}, e.g. "UCNRGBDBackbone".
        embedding_key: which backbone output to use; None when it returns exactly one.
        criterion: the loss; EmbeddingLoss() with the published settings when None.
        pixel_mean: BGR mean in 0..255 units.
        pixel_std: BGR std in 0..255 units (255: the published "/ 255, no std").
        max_pixels_per_cluster: training pixel sampling per cluster (1000), None for all.
        kappa, num_seeds, max_iters, epsilon: mean shift settings (20, 100, 10, 0.04).
        max_pixels: mean shift runs its iterations on at most this many random pixels per
            image (None: all, as published).
        depth_filter_threshold: drop clusters whose valid-depth fraction is below it (0.5
            OCID, 0.8 OSD), None to skip.
        seed: seed of the mean shift's random choices (deterministic inference).
    """

    def __init__(
        self,
        *,
        backbone: nn.Module,
        embedding_key: Optional[str] = None,
        criterion: Optional[nn.Module] = None,
        pixel_mean: Sequence[float] = (102.9801, 115.9465, 122.7717),
        pixel_std: Sequence[float] = (255.0, 255.0, 255.0),
        max_pixels_per_cluster: Optional[int] = 1000,
        kappa: float = 20.0,
        num_seeds: int = 100,
        max_iters: int = 10,
        epsilon: float = 0.04,
        max_pixels: Optional[int] = None,
        depth_filter_threshold: Optional[float] = None,
        seed: int = 0,
    ):
        super().__init__()
        self.backbone = backbone
        self.embedding_key = embedding_key
        self.criterion = criterion if criterion is not None else EmbeddingLoss()
        self.register_buffer(
            "pixel_mean", torch.tensor(pixel_mean, dtype=torch.float32).view(3, 1, 1), False
        )
        self.register_buffer(
            "pixel_std", torch.tensor(pixel_std, dtype=torch.float32).view(3, 1, 1), False
        )
        self.max_pixels_per_cluster = max_pixels_per_cluster
        self.kappa = kappa
        self.num_seeds = num_seeds
        self.max_iters = max_iters
        self.epsilon = epsilon
        self.max_pixels = max_pixels
        self.depth_filter_threshold = depth_filter_threshold
        self.seed = seed

    @property
    def device(self) -> torch.device:
        return self.pixel_mean.device

    def forward(self, batched_inputs: List[Dict[str, Any]]):
        images, xyz, sizes = self._batch(batched_inputs)
        embeddings = self._embed(images, xyz)
        if self.training:
            labels = self._training_labels(batched_inputs, embeddings.shape[-2:])
            # the metric-learning loss in float32, whatever autocast ran the backbone in
            with torch.autocast(device_type=embeddings.device.type, enabled=False):
                return self.criterion(embeddings.float(), labels)
        return [
            self._inference_single(emb[:, :h, :w], item)
            for emb, item, (h, w) in zip(embeddings.detach(), batched_inputs, sizes)
        ]

    def _batch(self, batched_inputs):
        return batch_inputs(
            batched_inputs, pixel_mean=self.pixel_mean, pixel_std=self.pixel_std, use_xyz=None, where="UCN"
        )

    def _embed(self, images: Tensor, xyz: Optional[Tensor]) -> Tensor:
        features = self.backbone(images, xyz)
        if self.embedding_key is not None:
            embeddings = features[self.embedding_key]
        elif len(features) == 1:
            embeddings = next(iter(features.values()))
        else:
            raise KeyError(
                f"UCN: the backbone returns {sorted(features)}; set embedding_key to one of them"
            )
        if embeddings.shape[-2:] != images.shape[-2:]:
            embeddings = F.interpolate(
                embeddings, size=images.shape[-2:], mode="bilinear", align_corners=True
            )
            embeddings = F.normalize(embeddings, p=2, dim=1)
        return embeddings

    def _training_labels(self, batched_inputs, size) -> Tensor:
        labels = []
        for i, x in enumerate(batched_inputs):
            if "instances" not in x:
                raise KeyError(f"UCN training input {i} has no 'instances'")
            masks = x["instances"]["masks"].to(self.device).bool()
            h, w = x["image"].shape[-2:]
            if masks.shape[-2:] != (h, w):
                raise ValueError(
                    f"UCN training input {i}: instance masks {tuple(masks.shape)} do not match "
                    f"the image size {(h, w)}"
                )
            label = masks_to_label_map(masks)  # a later mask wins an overlap
            if self.max_pixels_per_cluster is not None:
                label = sample_pixels_per_cluster(label, self.max_pixels_per_cluster)
            labels.append(pad_to(label, tuple(size), value=-1))  # -1: padding, ignored
        return torch.stack(labels)

    def _inference_single(self, embedding: Tensor, item: Dict[str, Any]) -> Dict[str, Any]:
        d, h, w = embedding.shape
        x = embedding.reshape(d, h * w).T
        result = vmf_mean_shift(
            x,
            kappa=self.kappa,
            num_seeds=self.num_seeds,
            max_iters=self.max_iters,
            epsilon=self.epsilon,
            max_pixels=self.max_pixels,
            seed=self.seed,
        )
        labels = result.labels
        cos = (x.float() * result.centers[labels]).sum(dim=1).clamp(min=0, max=1)
        label_map = labels.view(h, w)
        if self.depth_filter_threshold is not None and "xyz" in item:
            # the input's content region (its "image_size"; the embedding is cropped to it)
            label_map = filter_labels_by_depth(
                label_map, item["xyz"][:, :h, :w].to(label_map.device), self.depth_filter_threshold
            )
        label_map = renumber_labels(label_map)
        confidence = torch.where(label_map > 0, cos.view(h, w), torch.zeros_like(cos.view(h, w)))
        out_h, out_w = int(item.get("height", h)), int(item.get("width", w))
        if (out_h, out_w) != (h, w):
            label_map = renumber_labels(resize_nearest(label_map, height=out_h, width=out_w))
            confidence = F.interpolate(
                confidence[None, None], size=(out_h, out_w), mode="bilinear", align_corners=False
            )[0, 0] * (label_map > 0)
        masks = label_map_to_masks(label_map)
        return {
            "instances": {"masks": masks, "scores": torch.ones(masks.shape[0], device=masks.device)},
            "label_map": label_map,
            "confidence": confidence,
        }
