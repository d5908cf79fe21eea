"""A user's camera intrinsics as the dataset dict's ``camera`` dict: reading a camera JSON and
checking the values, on :class:`msm_plugin.structures.Camera` (which does the work).

A camera JSON holds fx, fy and the principal point as x_offset / y_offset (the authors'
camera_params.json) or cx / cy, in pixels; img_width / img_height (optional) give the image
size the intrinsics are for. A file giving both names of one value (x_offset and cx) with
different values is refused, naming both keys.
"""
from __future__ import annotations

from typing import Mapping, Optional, Union

from ..structures import Camera


def read_camera_json(path: str) -> dict:
    """{"fx", "fy", "cx", "cy"} floats, plus "width" and "height" ints when the file gives the
    image size. Raises FileNotFoundError or CameraError naming the file and the key."""
    camera = Camera.from_json(path)
    out = camera.as_dict()
    if camera.width is not None:
        out["width"] = camera.width
    if camera.height is not None:
        out["height"] = camera.height
    return out


def check_intrinsics(camera: Union[Camera, Mapping[str, float]], where: str, *, height: Optional[int] = None,
                     width: Optional[int] = None) -> Camera:
    """The :class:`Camera` of ``camera`` (a Camera or a dict); raises CameraError (naming
    ``where`` and the key) unless fx, fy are finite and > 0 and cx, cy finite; with the image
    size, also unless the camera suits it (Camera.check_image)."""
    cam = Camera.from_dict(camera, where)
    if height is not None and width is not None:
        cam.check_image(int(height), int(width), where)
    return cam
