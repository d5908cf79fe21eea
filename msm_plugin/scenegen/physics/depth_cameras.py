"""Real depth cameras for the physics generator: each a Camera at 640 x 480 (scaled to the
asked size) with the stereo geometry the sensor model needs, poses around the objects, and
the OpenGL view / projection matrices pybullet renders with."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ...structures import Camera
from ..cameras import CameraPose, look_at

REF_WIDTH, REF_HEIGHT = 640, 480


@dataclass(frozen=True)
class DepthCamera:
    """A depth camera model: its intrinsics ``camera`` at 640 x 480 and its sensor.

    baseline: metres between the depth camera and its second view (the other imager of a
    stereo camera, the projector of a structured-light one); second_view_side: where that
    view is ("right": occlusion shadows fall on the left of foreground objects).
    disparity_step / disparity_noise: sub-pixel quantisation step and noise std of the
    disparity, in pixels at 640 px wide, so depth noise and steps grow as z^2.
    left_band: the fraction of the stereo left band (the columns the second imager does not
    see, f b / z wide) that is invalid; less than 1 where depth is aligned to a colour camera
    beside the left imager (0: no band).
    border: fixed invalid band {"top"|"bottom"|"left"|"right": width in pixels at 640 x 480}.
    """

    name: str
    camera: Camera
    baseline: float
    second_view_side: str
    disparity_step: float
    disparity_noise: float
    left_band: float
    border: tuple
    min_depth: float
    max_depth: float

    def intrinsics(self, *, height: int, width: int, rng: Optional[np.random.Generator] = None,
                   focal_scale: float = 1.0) -> Camera:
        """Scaled to height x width; with ``rng``, focal length within 2 % and the principal
        point within 6 px (at 640) of the nominal, as between units of one model."""
        c = self.camera
        f, dc = 1.0, np.zeros(2)
        if rng is not None:
            f = rng.uniform(0.98, 1.02)
            dc = rng.uniform(-6, 6, 2)
        unit = Camera(c.fx * f, c.fy * f, c.cx + dc[0], c.cy + dc[1], c.height, c.width)
        return unit.resized(height, width).zoomed(focal_scale)


# Intel RealSense D435 depth (aligned to the left imager; 50 mm stereo baseline) and Kinect v1
# (structured light, 75 mm projector baseline, 1/8 px disparity steps: about 3 mm at 1 m).
CAMERAS = {
    "realsense": DepthCamera("realsense", Camera(615.0, 615.0, 320.0, 244.0, REF_HEIGHT, REF_WIDTH), 0.050, "right",
                             1.0 / 16, 0.08, 0.75, (("top", 2),), 0.2, 8.0),
    "kinect": DepthCamera("kinect", Camera(525.0, 525.0, 319.5, 239.5, REF_HEIGHT, REF_WIDTH), 0.075, "right",
                          1.0 / 8, 0.05, 0.0, (("right", 8),), 0.45, 8.0),
}
CAMERA_CHOICES = ("mixed",) + tuple(CAMERAS)


def pick_camera(kind: str, rng: np.random.Generator) -> DepthCamera:
    """``kind``: a name of CAMERAS, or "mixed" (each scene draws one, half and half)."""
    if kind == "mixed":
        return CAMERAS["realsense" if rng.uniform() < 0.5 else "kinect"]
    if kind not in CAMERAS:
        raise ValueError(f"unknown camera {kind!r}; expected one of {CAMERA_CHOICES}")
    return CAMERAS[kind]


def sample_view(
    rng: np.random.Generator,
    target: np.ndarray,
    *,
    distance_range: tuple = (0.4, 1.5),
    elevation_deg: tuple = (20.0, 80.0),
    roll_deg: float = 4.0,
    target_jitter: float = 0.08,
    azimuth: float = 0.0,
    azimuth_range_deg: float = 180.0,
) -> CameraPose:
    """A camera ``distance_range`` metres from a jittered ``target``, looking down at
    ``elevation_deg`` degrees, from an azimuth within ``azimuth_range_deg`` of ``azimuth``
    (radians; 180: any yaw), rolled by N(0, ``roll_deg``) degrees (clipped at 3 sigma)."""
    dist = rng.uniform(*distance_range)
    elev = np.deg2rad(rng.uniform(*elevation_deg))
    az = azimuth + np.deg2rad(rng.uniform(-azimuth_range_deg, azimuth_range_deg))
    tgt = np.asarray(target, dtype=np.float64) + np.r_[rng.uniform(-target_jitter, target_jitter, 2), 0.0]
    pos = tgt + dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    pose = look_at(pos, tgt)
    roll = np.deg2rad(np.clip(rng.normal(0, roll_deg), -3 * roll_deg, 3 * roll_deg))
    c, s = np.cos(roll), np.sin(roll)
    r = pose.rotation
    right, down = c * r[:, 0] + s * r[:, 1], -s * r[:, 0] + c * r[:, 1]
    return CameraPose(pose.position, np.stack([right, down, r[:, 2]], axis=1))


def view_matrix(pose: CameraPose) -> list:
    """pybullet's view matrix (16 floats, column-major): world -> OpenGL camera (x right, y up, z back)."""
    r_gl = pose.rotation * np.array([1.0, -1.0, -1.0])[None, :]
    m = np.eye(4)
    m[:3, :3] = r_gl.T
    m[:3, 3] = -r_gl.T @ pose.position
    return m.T.reshape(-1).tolist()


def projection_matrix(intr: Camera, near: float, far: float) -> list:
    """pybullet's projection matrix (16 floats, column-major) of a pinhole camera whose integer
    pixel (u, v) centre sees x = (u - cx) z / fx, y = (v - cy) z / fy; image row 0 at the top."""
    w, h = intr.width, intr.height
    p = np.zeros((4, 4))
    p[0, 0] = 2 * intr.fx / w
    p[1, 1] = 2 * intr.fy / h
    # pybullet's TinyRenderer samples half a pixel off the usual OpenGL pixel centres; with these
    # two offsets its depth and masks match ray casting through (u - cx) / fx exactly
    p[0, 2] = 1 - 2 * intr.cx / w
    p[1, 2] = 2 * (intr.cy + 1.0) / h - 1
    p[2, 2] = -(far + near) / (far - near)
    p[2, 3] = -2 * far * near / (far - near)
    p[3, 2] = -1
    return p.T.reshape(-1).tolist()


def linearize_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer values in [0, 1] -> camera z in metres (0 where nothing was drawn)."""
    b = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * b)
    return np.where(b < 1.0 - 1e-7, z, 0.0).astype(np.float32)
