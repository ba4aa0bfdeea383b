"""Level-mounted pinhole depth camera over a world of vertical cylinders and a ground plane.

Pixel (row i, col j) has the heading-frame ray d = [1, -u/fx, -v/fy] with u = j + 0.5 - W/2 (right) and
v = i + 0.5 - H/2 (down); its value is the planar depth t of the nearest hit (hit = camera + t * d), clipped
to max_range. Because the cylinders are vertical and the camera is level, one 2-D ray/circle test per image
column serves every row of that column: the caster solves the column's quadratic once per cylinder and then
only checks each row's height at the entry point (side wall) or the top-cap crossing.

`camera.mount = "body"` (docs/camera.md): the camera turns with the vehicle's roll and pitch, and
`camera.mount_pitch_deg` tilts it on the body (positive up; with mount "level" the camera is gimballed at that
tilt). The camera-frame ray d = [1, -u/fx, -v/fy] (x forward, y left, z up) reaches the world as
D = Rz(yaw) Ry(-pitch) Rx(roll) Ry(-mount_pitch) d (roll positive right side down, pitch positive nose up, the
aircraft convention of the dynamics backends); the per-pixel caster `_cast_body` intersects D with the ground and
the cylinders. Rotations keep d's component along the optical axis at 1, so t stays the planar depth. Where the
camera is level (roll = pitch = mount pitch = 0) the column caster renders instead, bit for bit as the level mount.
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


@nb.njit(cache=True, nogil=True)
def camera_rotation(roll, pitch, yaw, mount_pitch):
    """3x3 rotation: camera frame (x forward, y left, z up) -> world, Rz(yaw) Ry(-pitch) Rx(roll) Ry(-mount)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    cm, sm = math.cos(mount_pitch), math.sin(mount_pitch)
    # Ry(-a) = [[c, 0, -s], [0, 1, 0], [s, 0, c]] (nose up for a > 0); Rx(r) = [[1, 0, 0], [0, c, -s], [0, s, c]]
    ry_m = np.array([[cm, 0.0, -sm], [0.0, 1.0, 0.0], [sm, 0.0, cm]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return _mat3(rz, _mat3(ry, _mat3(rx, ry_m)))


@nb.njit(cache=True, nogil=True)
def _mat3(a, b):
    """a @ b for 3x3 (numba's @ needs scipy's BLAS)."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                out[i, j] += a[i, k] * b[k, j]
    return out


@nb.njit(cache=True, fastmath=True, nogil=True)
def _cast_body(cyl, ncyl, x, y, z, rot, fx, fy, max_range, out, dmin, order):
    """Render one frame of a camera with orientation `rot` (camera_rotation) into out (H, W), one ray per pixel.
    dmin, order: (K,) scratch. Cylinders behind the image plane or out of reach are culled; the rest are sorted by
    their horizontal distance so that each pixel stops at the first cylinder that cannot be nearer than its hit (a
    rising ray also stops where it passes the tallest top)."""
    height, width = out.shape
    f0, f1, f2 = rot[0, 0], rot[1, 0], rot[2, 0]  # optical axis in the world
    a_edge = (width / 2) / fx
    b_edge = (height / 2) / fy
    reach = max_range * math.sqrt(1.0 + a_edge * a_edge + b_edge * b_edge)  # the longest ray's length
    fh = math.sqrt(f0 * f0 + f1 * f1)
    m = 0
    hmax = 0.0  # the tallest kept cylinder: a rising ray cannot hit anything beyond z = hmax
    for k in range(ncyl):
        dx = cyl[k, 0] - x
        dy = cyl[k, 1] - y
        r = cyl[k, 2]
        h = cyl[k, 3]
        # the largest optical-axis coordinate of any point of the solid: <= 0 means behind the camera
        front = f0 * dx + f1 * dy + r * fh + max(-f2 * z, f2 * (h - z))
        dist = math.sqrt(dx * dx + dy * dy) - r
        if front <= 0.0 or dist >= reach:
            continue
        d = max(dist, 0.0)
        hmax = max(hmax, h)
        # insertion sort by d
        p = m
        while p > 0 and dmin[p - 1] > d:
            dmin[p] = dmin[p - 1]
            order[p] = order[p - 1]
            p -= 1
        dmin[p] = d
        order[p] = k
        m += 1
    for i in range(height):
        bv = -(i + 0.5 - height / 2) / fy
        for j in range(width):
            a = -(j + 0.5 - width / 2) / fx
            ddx = rot[0, 0] + a * rot[0, 1] + bv * rot[0, 2]
            ddy = rot[1, 0] + a * rot[1, 1] + bv * rot[1, 2]
            ddz = rot[2, 0] + a * rot[2, 1] + bv * rot[2, 2]
            best = max_range
            if ddz < 0.0:
                best = min(-z / ddz, max_range)
            hn2 = ddx * ddx + ddy * ddy
            hn = math.sqrt(hn2)
            rise = max_range  # a rising ray leaves the height of every top at t = (hmax - z) / ddz
            if ddz > 0.0:
                rise = (hmax - z) / ddz
            for q in range(m):
                if dmin[q] > min(best, rise) * hn:
                    break  # every hit on this and the farther cylinders lies beyond best (or above every top)
                k = order[q]
                dx = cyl[k, 0] - x
                dy = cyl[k, 1] - y
                r = cyl[k, 2]
                h = cyl[k, 3]
                cc = dx * dx + dy * dy - r * r
                if hn2 < 1e-18:  # a vertical ray: only a top cap below it
                    if cc <= 0.0 and z > h and ddz < 0.0:
                        tc = (h - z) / ddz
                        if tc < best:
                            best = tc
                    continue
                b = ddx * dx + ddy * dy
                disc = b * b - hn2 * cc
                if disc < 0.0:
                    continue
                sq = math.sqrt(disc)
                t1 = (b + sq) / hn2
                if t1 <= 0.0:
                    continue
                t0 = max((b - sq) / hn2, 0.0)  # 0 when the camera stands inside the circle
                zs = z + t0 * ddz
                if zs <= h:
                    if zs >= 0.0 and t0 < best:
                        best = t0
                elif ddz < 0.0:
                    tc = (h - z) / ddz  # descending onto the top cap, within the disc?
                    if tc <= t1 and tc < best:
                        best = tc
            out[i, j] = best


@nb.njit(cache=True, nogil=True)
def _render_one(cyl, ncyl, x, y, z, yaw, roll, pitch, mount_pitch, fx, fy, max_range, out, profile, level_scratch,
                dmin, order, per_pixel):
    """One frame at any attitude: the column caster where the camera is level (unless per_pixel), else
    `_cast_body`; profile is the level camera's horizontal range profile at the same yaw in every case."""
    if roll == 0.0 and pitch == 0.0 and mount_pitch == 0.0 and not per_pixel:
        _cast(cyl, ncyl, x, y, z, yaw, fx, fy, max_range, out, profile)
        return
    _cast(cyl, ncyl, x, y, z, yaw, fx, fy, max_range, level_scratch, profile)
    _cast_body(cyl, ncyl, x, y, z, camera_rotation(roll, pitch, yaw, mount_pitch), fx, fy, max_range, out, dmin,
               order)


@nb.njit(cache=True, parallel=True)
def render_batch_body_kernel(cyl, ncyl, poses, attitude, index, mount_pitch, fx, fy, max_range, out, profile,
                             level_scratch, dmin, order):
    """Like render_batch_kernel with attitude (N, >= 2) [roll, pitch, ...] and the mount pitch (N,) (rad) per drone;
    level_scratch (N, 1, W), dmin / order (N, K) scratch."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        _render_one(cyl[n], ncyl[n], poses[n, 0], poses[n, 1], poses[n, 2], poses[n, 3], attitude[n, 0],
                    attitude[n, 1], mount_pitch[n], fx, fy, max_range, out[n], profile[n], level_scratch[n], dmin[n],
                    order[n], False)


@nb.njit(cache=True, parallel=True)
def render_batch_kernel(cyl, ncyl, poses, index, fx, fy, max_range, out, profile):
    """Render drones `index`: cyl (N, K, 4) padded per-drone worlds, ncyl (N,), poses (N, 4) [x, y, z, yaw]."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        _cast(cyl[n], ncyl[n], poses[n, 0], poses[n, 1], poses[n, 2], poses[n, 3], fx, fy, max_range,
              out[n], profile[n])


def _render_tilted(cylinders, x, y, z, yaw, roll, pitch, mount_pitch, fx, fy, max_range, width, height,
                   per_pixel=False):
    out = np.empty((height, width), dtype=np.float32)
    k = max(len(cylinders), 1)
    _render_one(cylinders, len(cylinders), x, y, z, yaw, roll, pitch, mount_pitch, fx, fy, max_range, out,
                np.empty(width, dtype=np.float32), np.empty((1, width), dtype=np.float32), np.empty(k),
                np.empty(k, dtype=np.int64), per_pixel)
    return out


def render_depth(cylinders: np.ndarray, pose, cfg: CameraConfig, attitude=None, per_pixel: bool = False) -> np.ndarray:
    """One depth image (H, W) float32 metres at pose (x, y, z, yaw); see the module docstring for the model.

    attitude (roll, pitch) rad, used with `cfg.mount = "body"` (ignored by the level mount); the camera's tilt
    `cfg.mount_pitch_deg` applies to both mounts. per_pixel: always the per-pixel caster (tests)."""
    cylinders = np.ascontiguousarray(np.asarray(cylinders, dtype=np.float64).reshape(-1, 4))
    x, y, z, yaw = (float(p) for p in pose)
    roll = pitch = 0.0
    if cfg.mount == "body" and attitude is not None:
        roll, pitch = float(attitude[0]), float(attitude[1])
    mount_pitch = math.radians(cfg.mount_pitch_deg)
    if per_pixel or roll != 0.0 or pitch != 0.0 or mount_pitch != 0.0:
        if cfg.render == "resize":
            import cv2

            fx, fy = intrinsics(cfg, cfg.capture_width, cfg.capture_height)
            big = _render_tilted(cylinders, x, y, z, yaw, roll, pitch, mount_pitch, fx, fy, cfg.max_range,
                                 cfg.capture_width, cfg.capture_height, per_pixel)
            return cv2.resize(big, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
        fx, fy = intrinsics(cfg)
        return _render_tilted(cylinders, x, y, z, yaw, roll, pitch, mount_pitch, fx, fy, cfg.max_range, cfg.width,
                              cfg.height, per_pixel)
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
        # per drone: camera.mount_pitch_range_deg redraws it each episode (the env writes it)
        self.mount_pitch = np.full(self.num, math.radians(cfg.mount_pitch_deg))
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
        self._dmin = np.empty((self.num, kmax))
        self._order = np.empty((self.num, kmax), dtype=np.int64)

    @property
    def tilted(self) -> bool:
        """Whether render goes through the attitude-aware kernel (mount "body" or a mount pitch, fixed or drawn)."""
        return self.cfg.mount == "body" or self.cfg.mount_pitch_deg != 0.0 or len(self.cfg.mount_pitch_range_deg) > 0

    def render(self, poses: np.ndarray, index: np.ndarray | None = None, attitude: np.ndarray | None = None
               ) -> np.ndarray:
        """poses (N, 4) -> self.depth (N, H, W) metres, for the drones in `index` (default all); self.profile (N, W)
        is the horizontal range per column (planar depth of a level ray at the camera height, for privileged critics).
        attitude (N, >= 2) [roll, pitch, ...] rad: the body's, used with `camera.mount = "body"` (None: level)."""
        cfg = self.cfg
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        if self.tilted:
            return self._render_tilted(poses, index, attitude)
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

    def _render_tilted(self, poses, index, attitude):
        cfg = self.cfg
        att = np.zeros((self.num, 2))
        if cfg.mount == "body" and attitude is not None:
            att = np.ascontiguousarray(np.asarray(attitude, dtype=np.float64)[:, :2])
        mount_pitch = self.mount_pitch
        if cfg.render == "resize":
            import cv2

            fx, fy = intrinsics(cfg, cfg.capture_width, cfg.capture_height)
            scratch = self._scratch(cfg.capture_width)
            render_batch_body_kernel(self.cyl, self.ncyl, poses, att, index, mount_pitch, fx, fy, cfg.max_range,
                                     self._big, self._big_profile, scratch, self._dmin, self._order)
            for n in index:
                self.depth[n] = cv2.resize(self._big[n], (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
                self.profile[n] = cv2.resize(self._big_profile[n][None], (cfg.width, 1),
                                             interpolation=cv2.INTER_AREA)[0]
        else:
            fx, fy = intrinsics(cfg)
            render_batch_body_kernel(self.cyl, self.ncyl, poses, att, index, mount_pitch, fx, fy, cfg.max_range,
                                     self.depth, self.profile, self._scratch(cfg.width), self._dmin, self._order)
        return self.depth

    def _scratch(self, width: int) -> np.ndarray:
        if getattr(self, "_level_scratch", None) is None or self._level_scratch.shape[2] != width:
            self._level_scratch = np.empty((self.num, 1, width), dtype=np.float32)
        return self._level_scratch
