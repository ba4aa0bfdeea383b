"""Level-mounted pinhole depth camera over a world of vertical cylinders and a ground plane.

Pixel (row i, col j) has the heading-frame ray d = [1, -u/fx, -v/fy] with u = j + 0.5 - W/2 (right) and
v = i + 0.5 - H/2 (down); its value is the planar depth t of the nearest hit (hit = camera + t * d), clipped
to max_range. Because the cylinders are vertical and the camera is level, one 2-D ray/circle test per image
column serves every row of that column: the caster solves the column's quadratic once per cylinder and then
only checks each row's height at the entry point (side wall) or the top-cap crossing.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from dprl_flight.config import CameraConfig


def intrinsics(cfg: CameraConfig, width: int | None = None, height: int | None = None) -> tuple[float, float]:
    """Focal lengths (fx, fy) in pixels for an image of the given size (default: the output size)."""
    width = cfg.width if width is None else width
    height = cfg.height if height is None else height
    fx = (width / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)
    fy = (height / 2) / math.tan(math.radians(cfg.vfov_deg) / 2)
    return fx, fy


def ray_norms(cfg: CameraConfig) -> np.ndarray:
    """(H, W) length of each pixel's ray d (forward component 1): range = planar depth * norm."""
    fx, fy = intrinsics(cfg)
    u = (np.arange(cfg.width) + 0.5 - cfg.width / 2) / fx
    v = (np.arange(cfg.height) + 0.5 - cfg.height / 2) / fy
    return np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).astype(np.float32)


@nb.njit(cache=True, fastmath=True, nogil=True)
def _cast(cyl, ncyl, x, y, z, yaw, fx, fy, max_range, out, profile):
    """Render one frame into out (H, W) and the horizontal range profile (W,) at the camera height."""
    height, width = out.shape
    c, s = math.cos(yaw), math.sin(yaw)
    a_edge = (width / 2) / fx
    horizontal_reach = max_range * math.sqrt(1.0 + a_edge * a_edge)
    # Per-row vertical slope of the ray and the ground's planar depth (rows below the horizon only).
    slope = np.empty(height)
    for i in range(height):
        slope[i] = -(i + 0.5 - height / 2) / fy
        g = max_range
        if slope[i] < 0.0:
            g = min(-z / slope[i], max_range)
        for j in range(width):
            out[i, j] = g
    for j in range(width):
        profile[j] = max_range
    for k in range(ncyl):
        dx = cyl[k, 0] - x
        dy = cyl[k, 1] - y
        r = cyl[k, 2]
        h = cyl[k, 3]
        fwd = c * dx + s * dy  # cylinder centre in the heading frame
        lat = -s * dx + c * dy
        # behind the camera (every ray has forward component 1), or farther than the longest ray of planar
        # depth max_range reaches horizontally (the edge column's, max_range * sqrt(1 + a_edge^2))
        if fwd + r <= 0.0 or math.sqrt(dx * dx + dy * dy) - r >= horizontal_reach:
            continue
        cc = fwd * fwd + lat * lat - r * r
        for j in range(width):
            a = -(j + 0.5 - width / 2) / fx
            aa = 1.0 + a * a
            b = fwd + a * lat
            disc = b * b - aa * cc
            if disc < 0.0:
                continue
            sq = math.sqrt(disc)
            t1 = (b + sq) / aa
            if t1 <= 0.0:
                continue
            t0 = max((b - sq) / aa, 0.0)  # 0 when the camera stands inside the circle (above the top)
            if t0 >= max_range:
                continue
            if 0.0 <= z <= h and t0 < profile[j]:
                profile[j] = t0
            for i in range(height):
                zs = z + t0 * slope[i]
                if zs <= h:
                    # side wall (zs >= 0 is implied whenever the wall is nearer than the ground)
                    if t0 < out[i, j]:
                        out[i, j] = t0
                elif slope[i] < 0.0:
                    tc = (h - z) / slope[i]  # descending onto the top cap, within the disc?
                    if tc <= t1 and tc < out[i, j]:
                        out[i, j] = tc


@nb.njit(cache=True, parallel=True)
def render_batch_kernel(cyl, ncyl, poses, index, fx, fy, max_range, out, profile):
    """Render drones `index`: cyl (N, K, 4) padded per-drone worlds, ncyl (N,), poses (N, 4) [x, y, z, yaw]."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        _cast(cyl[n], ncyl[n], poses[n, 0], poses[n, 1], poses[n, 2], poses[n, 3], fx, fy, max_range,
              out[n], profile[n])


def render_depth(cylinders: np.ndarray, pose, cfg: CameraConfig) -> np.ndarray:
    """One depth image (H, W) float32 metres at pose (x, y, z, yaw); see the module docstring for the model."""
    cylinders = np.ascontiguousarray(np.asarray(cylinders, dtype=np.float64).reshape(-1, 4))
    x, y, z, yaw = (float(p) for p in pose)
    if cfg.render == "resize":
        import cv2

        fx, fy = intrinsics(cfg, cfg.capture_width, cfg.capture_height)
        big = np.empty((cfg.capture_height, cfg.capture_width), dtype=np.float32)
        _cast(cylinders, len(cylinders), x, y, z, yaw, fx, fy, cfg.max_range, big,
              np.empty(cfg.capture_width, dtype=np.float32))
        return cv2.resize(big, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
    fx, fy = intrinsics(cfg)
    out = np.empty((cfg.height, cfg.width), dtype=np.float32)
    _cast(cylinders, len(cylinders), x, y, z, yaw, fx, fy, cfg.max_range, out, np.empty(cfg.width, dtype=np.float32))
    return out


class BatchCamera:
    """Renders N drones, each in its own world, into preallocated buffers (no allocation per step)."""

    def __init__(self, cfg: CameraConfig, cylinders_per_drone: list[np.ndarray]):
        self.cfg = cfg
        self.num = len(cylinders_per_drone)
        self.set_worlds(cylinders_per_drone)
        self.depth = np.empty((self.num, cfg.height, cfg.width), dtype=np.float32)
        self.profile = np.empty((self.num, cfg.width), dtype=np.float32)
        if cfg.render == "resize":
            self._big = np.empty((self.num, cfg.capture_height, cfg.capture_width), dtype=np.float32)
            self._big_profile = np.empty((self.num, cfg.capture_width), dtype=np.float32)

    def set_worlds(self, cylinders_per_drone: list[np.ndarray]) -> None:
        kmax = max([len(c) for c in cylinders_per_drone] + [1])
        self.cyl = np.zeros((self.num, kmax, 4), dtype=np.float64)
        self.ncyl = np.zeros(self.num, dtype=np.int64)
        for n, c in enumerate(cylinders_per_drone):
            self.cyl[n, : len(c)] = c
            self.ncyl[n] = len(c)

    def render(self, poses: np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """poses (N, 4) -> self.depth (N, H, W) metres, for the drones in `index` (default all); self.profile (N, W)
        is the horizontal range per column (planar depth of a level ray at the camera height, for privileged critics)."""
        cfg = self.cfg
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        if cfg.render == "resize":
            import cv2

            fx, fy = intrinsics(cfg, cfg.capture_width, cfg.capture_height)
            render_batch_kernel(self.cyl, self.ncyl, poses, index, fx, fy, cfg.max_range, self._big, self._big_profile)
            for n in index:
                self.depth[n] = cv2.resize(self._big[n], (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
                self.profile[n] = cv2.resize(self._big_profile[n][None], (cfg.width, 1),
                                             interpolation=cv2.INTER_AREA)[0]
        else:
            fx, fy = intrinsics(cfg)
            render_batch_kernel(self.cyl, self.ncyl, poses, index, fx, fy, cfg.max_range, self.depth, self.profile)
        return self.depth
