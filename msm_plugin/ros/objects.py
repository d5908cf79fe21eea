"""The per-object summary the node publishes as JSON, and its centroid markers."""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np

__all__ = ["object_summaries"]


def object_summaries(label_map: np.ndarray, scores: Dict[int, float], xyz: Optional[np.ndarray] = None) -> List[dict]:
    """One dict per id > 0 present in ``label_map``, in id order: "id", "score", "bbox"
    [x, y, w, h] in pixels (as msm-segment's instances JSON), "area" in pixels, and "centroid"
    [x, y, z] in metres in the camera frame: the mean of the mask's points with depth (None
    when it has none, or without ``xyz``).

    Args:
        label_map: (H, W) integer ids, 0 background.
        scores: {id: score}; a missing id gets 0.
        xyz: (H, W, 3) float32 camera-frame points, z = 0 where depth is missing.
    """
    out = []
    for i in np.unique(label_map):
        if i <= 0:
            continue
        ys, xs = np.nonzero(label_map == i)
        x0, y0 = int(xs.min()), int(ys.min())
        entry = {"id": int(i), "score": float(scores.get(int(i), 0.0)),
                 "bbox": [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1], "area": int(xs.size),
                 "centroid": None}
        if xyz is not None:
            points = xyz[ys, xs]
            points = points[points[:, 2] > 0]
            if len(points):
                entry["centroid"] = [float(v) for v in points.astype(np.float64).mean(axis=0)]
        out.append(entry)
    return out
