"""A real camera's depth image -> the policy contract's camera, by the two cameras' intrinsics (not a plain resize).

A depth camera reports its pinhole model (fx, fy, principal point; RealSense's stream profile, ROS's CameraInfo K);
the policy was trained on its contract's camera (`camera.width` x `camera.height`, `camera.hfov_deg` and the vertical
field of view its capture aspect gives, the principal point at the image centre, level rows). Both share the optical
centre and axes, so the planar depth z of a ray is the same in both images: each contract pixel takes the z of the
source pixel its ray falls on. Nearest, never interpolated: a bilinear mix of a pole at 3 m and the wall behind it
at 20 m is a phantom surface at 11 m; one sample per output pixel is also what the simulator's `direct` render casts
(one ray per pixel centre), so the policy sees the geometry and the sampling it was trained on.

Pixel coordinates follow OpenCV and ROS (an integer is a pixel's centre: the centre of the image is ((W-1)/2,
(H-1)/2)); librealsense's ppx, ppy are the same. A contract ray that falls outside the source image would be a guess:
a camera whose field of view cannot cover the contract's is refused (`CameraMismatch`, naming both), before arming.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dprl_flight.config import CameraConfig

# a contract ray may fall this far (source pixels) outside the source's outermost pixel centres: the half pixel to
# the sensor's edge, and rounding in a camera's reported intrinsics
EDGE_SLACK_PX = 0.75


class CameraMismatch(ValueError):
    """The camera cannot deliver what the policy's contract needs (field of view, image size)."""


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole depth camera: image size, focal lengths and principal point in pixels (OpenCV convention)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "pinhole"  # the source's distortion model, for messages (only undistorted depth is accepted)

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise CameraMismatch(f"camera intrinsics: {name} = {getattr(self, name)} is not a number")
        if self.width < 1 or self.height < 1 or self.fx <= 0 or self.fy <= 0:
            raise CameraMismatch(f"camera intrinsics: {self.width}x{self.height} px, fx {self.fx}, fy {self.fy}: "
                                 f"sizes and focal lengths must be positive")

    @property
    def fov_deg(self) -> tuple[float, float, float, float]:
        """(left, right, up, down) half-angles, degrees, from the optical axis to the outermost pixels' edges."""
        return (math.degrees(math.atan((self.cx + 0.5) / self.fx)),
                math.degrees(math.atan((self.width - 0.5 - self.cx) / self.fx)),
                math.degrees(math.atan((self.cy + 0.5) / self.fy)),
                math.degrees(math.atan((self.height - 0.5 - self.cy) / self.fy)))

    @property
    def hfov_deg(self) -> float:
        left, right, _, _ = self.fov_deg
        return left + right

    @property
    def vfov_deg(self) -> float:
        _, _, up, down = self.fov_deg
        return up + down

    def describe(self) -> str:
        return (f"{self.width}x{self.height} px, {self.hfov_deg:.1f} x {self.vfov_deg:.1f} deg (fx {self.fx:.1f}, "
                f"fy {self.fy:.1f}, principal point {self.cx:.1f}, {self.cy:.1f})")

    @classmethod
    def of_contract(cls, cam: CameraConfig) -> "Intrinsics":
        """The policy contract's camera at its output size, as the simulator renders it."""
        fx = (cam.width / 2) / math.tan(math.radians(cam.hfov_deg) / 2)
        fy = (cam.height / 2) / math.tan(math.radians(cam.vfov_deg) / 2)
        return cls(cam.width, cam.height, fx, fy, (cam.width - 1) / 2, (cam.height - 1) / 2)


def describe_contract(cam: CameraConfig) -> str:
    return f"{cam.width}x{cam.height} px, {cam.hfov_deg:.1f} x {cam.vfov_deg:.1f} deg"


class Reprojector:
    """Maps depth images of `source` (a real camera's intrinsics) onto the contract camera `cam`.

    Raises CameraMismatch when some contract pixel's ray falls outside the source image (the camera's field of view
    does not cover the contract's, in any of the four directions), naming both cameras."""

    def __init__(self, source: Intrinsics, cam: CameraConfig):
        self.source, self.cam = source, cam
        dst = Intrinsics.of_contract(cam)
        x = (np.arange(cam.width) - dst.cx) / dst.fx
        y = (np.arange(cam.height) - dst.cy) / dst.fy
        u = source.fx * x + source.cx  # source column of each contract column's ray
        v = source.fy * y + source.cy
        worst = max(-u.min(), u.max() - (source.width - 1), -v.min(), v.max() - (source.height - 1))
        if worst > EDGE_SLACK_PX:
            raise CameraMismatch(
                f"the camera ({source.describe()}) does not cover the policy's field of view "
                f"({describe_contract(cam)}): its rays fall up to {worst:.1f} px outside the camera's image")
        self.cols = np.clip(np.rint(u), 0, source.width - 1).astype(np.intp)
        self.rows = np.clip(np.rint(v), 0, source.height - 1).astype(np.intp)

    def __call__(self, depth_m: np.ndarray) -> np.ndarray:
        """(source H, W) metres -> (contract H, W) float32 metres; no-data values (0, NaN) are carried as they are,
        for observation.sensor_depth downstream."""
        depth_m = np.asarray(depth_m)
        if depth_m.shape != (self.source.height, self.source.width):
            raise CameraMismatch(f"a depth frame of {depth_m.shape[1] if depth_m.ndim == 2 else '?'}x"
                                 f"{depth_m.shape[0] if depth_m.ndim else '?'} px from a camera that said "
                                 f"{self.source.width}x{self.source.height}")
        return np.ascontiguousarray(depth_m[self.rows[:, None], self.cols[None, :]], dtype=np.float32)
