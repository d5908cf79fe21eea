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
    """A depth camera model: its intrinsics ``camera`` at its own (reference) size and its sensor.

    Pixel widths and disparities below are at the reference size (``camera.width`` x
    ``camera.height``: 640 x 480 for most models) and scale with the image.
    kind: "stereo" (active stereo), "structured_light" (projector and one IR camera) or "tof"
    (time of flight: no disparity; noise ``tof_noise`` in depth, holes and flying pixels).
    baseline: metres between the depth camera and its second view (the other imager of a
    stereo camera, the projector of a structured-light one; for a time-of-flight camera whose
    depth is aligned to a colour camera, the depth camera itself, seen from the colour one);
    second_view_side: where that view is ("right": occlusion shadows fall on the left of
    foreground objects).
    disparity_step / disparity_noise: sub-pixel quantisation step and noise std of the
    disparity, in pixels at the reference width, so depth noise and steps grow as z^2.
    tof_noise: (a, b) metres: a time-of-flight camera's depth noise std a + b z.
    left_band: the fraction of the stereo left band (the columns the second imager does not
    see, f b / z wide) that is invalid; less than 1 where depth is aligned to a colour camera
    beside the left imager (0: no band).
    border: fixed invalid bands {"top"|"bottom"|"left"|"right": width in pixels at the
    reference size}.
    min_depth, max_depth: metres; readings outside are lost.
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
    kind: str = "stereo"
    tof_noise: tuple = (0.0, 0.0)

    def intrinsics(self, *, height: int, width: int, rng: Optional[np.random.Generator] = None,
                   focal_scale: float = 1.0) -> Camera:
        """Scaled to height x width; with ``rng``, focal length within 2 % and the principal
        point within 6 px (at 640 wide) of the nominal, as between units of one model."""
        c = self.camera
        f, dc = 1.0, np.zeros(2)
        if rng is not None:
            f = rng.uniform(0.98, 1.02)
            dc = rng.uniform(-6, 6, 2) * (c.width / REF_WIDTH)
        unit = Camera(c.fx * f, c.fy * f, c.cx + dc[0], c.cy + dc[1], c.height, c.width)
        return unit.resized(height, width).zoomed(focal_scale)

    @property
    def size(self) -> tuple:
        """(height, width) of the reference size: the sensor's own image."""
        return int(self.camera.height), int(self.camera.width)


# Camera facts (depth aligned to each camera's colour image, as the frames users save):
# - Intel RealSense D435, active stereo, 50 mm between its imagers, depth aligned to the left
#   imager; colour intrinsics fx = fy ~ 615 at 640 x 480 (a 4:3 crop of the colour sensor) and
#   ~ 922 at 1280 x 720 (the 1920 x 1080 sensor's ~ 1383, scaled); its depth field of view (87 x
#   58 degrees) covers the colour one (69 x 42), so aligned depth has no side bands. Sub-pixel
#   disparity noise ~ 0.08 px, steps 1/16 px at 640 x 480; the 1280 x 720 model has the same
#   depth noise in metres (its values are in its own 1.5 x larger pixels).
# - Microsoft Kinect v1 and Asus Xtion (Pro Live): the same PrimeSense structured light
#   design (projector 75 mm from the IR camera, disparity in 1/8 px steps: about 3 mm at 1 m),
#   640 x 480. Kinect registered to its colour camera: fx ~ 525; Xtion: fx = fy = 570.3 (the
#   PrimeSense default at 640 x 480); Xtion's specified range is 0.8-3.5 m (readings from about
#   0.5 m in practice), Kinect's from about 0.45 m. Both lose a band of columns on one border.
# - Microsoft Azure Kinect (DK), time of flight, NFOV unbinned mode (75 x 65 degrees, 0.5-3.86
#   m) aligned to its 1280 x 720 colour camera (16:9, about 90 x 59 degrees; units' calibrations
#   give fx = fy ~ 600-615, principal point near (638, 366)). No stereo shadows or disparity
#   steps: noise in depth, growing about linearly with distance (specified random error <= 17
#   mm std; 1-2 mm at 1 m measured on bright surfaces), mixed ("flying") pixels on both sides of
#   depth edges, holes on dark and shiny surfaces. The depth camera sits about 32 mm beside the
#   colour camera (on its left, seen from behind), so the alignment leaves occlusion gaps on the
#   right of nearer objects; its narrower horizontal field of view leaves about 173 columns
#   without depth at each side of the colour image, and its 6-degree downward tilt about 63 rows
#   at the top (the octagonal corners of the NFOV mode are not modelled).
CAMERAS = {
    "realsense": DepthCamera(name="realsense", camera=Camera(615.0, 615.0, 320.0, 244.0, REF_HEIGHT, REF_WIDTH),
                             baseline=0.050, second_view_side="right", disparity_step=1.0 / 16,
                             disparity_noise=0.08, left_band=0.75, border=(("top", 2),), min_depth=0.2,
                             max_depth=8.0),
    "kinect": DepthCamera(name="kinect", camera=Camera(525.0, 525.0, 319.5, 239.5, REF_HEIGHT, REF_WIDTH),
                          baseline=0.075, second_view_side="right", disparity_step=1.0 / 8, disparity_noise=0.05,
                          left_band=0.0, border=(("right", 8),), min_depth=0.45, max_depth=8.0,
                          kind="structured_light"),
    "realsense_hd": DepthCamera(name="realsense_hd", camera=Camera(922.0, 922.0, 640.0, 366.0, 720, 1280),
                                baseline=0.050, second_view_side="right", disparity_step=1.5 / 16,
                                disparity_noise=1.5 * 0.08, left_band=0.75, border=(("top", 3),), min_depth=0.2,
                                max_depth=8.0),
    "xtion": DepthCamera(name="xtion", camera=Camera(570.3, 570.3, 319.5, 239.5, REF_HEIGHT, REF_WIDTH),
                         baseline=0.075, second_view_side="right", disparity_step=1.0 / 8, disparity_noise=0.05,
                         left_band=0.0, border=(("right", 8),), min_depth=0.5, max_depth=3.5,
                         kind="structured_light"),
    "azure_kinect": DepthCamera(name="azure_kinect", camera=Camera(608.0, 608.0, 638.0, 366.0, 720, 1280),
                                baseline=0.032, second_view_side="left", disparity_step=0.0, disparity_noise=0.0,
                                left_band=0.0, border=(("left", 173), ("right", 173), ("top", 63)), min_depth=0.5,
                                max_depth=3.86, kind="tof", tof_noise=(0.0008, 0.0012)),
}
# "mixed" draws between the first two, as before the other models were added (caches keep their names)
MIXED = ("realsense", "kinect")
CAMERA_CHOICES = ("mixed",) + tuple(CAMERAS)
# the models whose own image is 16:9 (1280 x 720); the others are 4:3 (640 x 480)
WIDE_CAMERAS = tuple(k for k, c in CAMERAS.items() if c.camera.width * 9 == c.camera.height * 16)


def pick_camera(kind: str, rng: np.random.Generator) -> DepthCamera:
    """``kind``: a name of CAMERAS, or "mixed" (each scene draws RealSense or Kinect v1, half
    and half)."""
    if kind == "mixed":
        return CAMERAS[MIXED[0] if rng.uniform() < 0.5 else MIXED[1]]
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
    top_down_p: float = 0.0,
) -> CameraPose:
    """A camera ``distance_range`` metres from a jittered ``target``, looking down at
    ``elevation_deg`` degrees (with probability ``top_down_p``: 90, straight down), from an
    azimuth within ``azimuth_range_deg`` of ``azimuth`` (radians; 180: any yaw), rolled by
    N(0, ``roll_deg``) degrees (clipped at 3 sigma)."""
    dist = rng.uniform(*distance_range)
    elev = np.deg2rad(rng.uniform(*elevation_deg))
    if top_down_p > 0 and rng.uniform() < top_down_p:  # drawn only when asked: other sets keep their views
        elev = np.pi / 2
    az = azimuth + np.deg2rad(rng.uniform(-azimuth_range_deg, azimuth_range_deg))
    tgt = np.asarray(target, dtype=np.float64) + np.r_[rng.uniform(-target_jitter, target_jitter, 2), 0.0]
    pos = tgt + dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    if np.cos(elev) < 1e-3:
        # (nearly) straight down: look_at cannot tell the yaw; take its limit from the azimuth
        right = np.array([-np.sin(az), np.cos(az), 0.0])
        forward = (tgt - pos) / np.linalg.norm(tgt - pos)
        pose = CameraPose(pos, np.stack([right, np.cross(forward, right), forward], axis=1))
    else:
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
