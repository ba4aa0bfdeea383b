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

Other solid kinds (docs/worlds.md): pass a World to `render_depth` / `BatchCamera` and its boxes, ellipsoids and
raised cylinders are packed per kind (`pack_solids`) and drawn exactly by overlay kernels after the cylinder
casters (`_cast_extra` for the column caster, `_cast_body_extra` per pixel); the range profile includes them. A
world without them takes the cylinder kernels alone, bit for bit as before.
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
    `cfg.mount_pitch_deg` applies to both mounts. per_pixel: always the per-pixel caster (tests).
    `cylinders`: a (K, 4) array [x, y, radius, height], or a World (dprl_flight.sim.world), whose every solid kind
    is drawn; a World holding only cylinders on the ground renders through the cylinder kernels alone. A World with
    a mesh (World.mesh, dprl_flight/sim/mesh.py) is its solids' render and the mesh's, the nearer per pixel."""
    if getattr(cylinders, "mesh", None) is not None:
        return _render_depth_with_mesh(cylinders, pose, cfg, attitude, per_pixel)
    if hasattr(cylinders, "cylinders"):
        cyl, vcyl, box, ell = pack_solids(cylinders)
        if len(vcyl) or len(box) or len(ell):
            return _render_depth_mixed(cyl, vcyl, box, ell, pose, cfg, attitude, per_pixel)
        cylinders = cyl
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


def _render_depth_with_mesh(world, pose, cfg: CameraConfig, attitude, per_pixel: bool) -> np.ndarray:
    """render_depth of a World with a mesh: the solids (and the ground) by the kernels, the mesh by its MeshScene, the
    nearer per pixel (at the capture size, before the resize, with `camera.render = "resize"`)."""
    import dataclasses

    resize = cfg.render == "resize"
    sub = dataclasses.replace(cfg, width=cfg.capture_width, height=cfg.capture_height, render="direct") if resize \
        else cfg
    out = render_depth(dataclasses.replace(world, mesh=None), pose, sub, attitude, per_pixel)
    att = None
    if cfg.mount == "body" and attitude is not None:
        att = np.asarray(attitude, dtype=np.float64).reshape(1, -1)
    mesh = world.mesh_scene.render(np.asarray(pose, dtype=np.float64).reshape(1, 4), sub, att)[0]
    out = np.minimum(out, mesh)
    if resize:
        import cv2

        return cv2.resize(out, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
    return out


def _render_depth_mixed(cyl, vcyl, box, ell, pose, cfg: CameraConfig, attitude, per_pixel: bool) -> np.ndarray:
    """render_depth for packed solids (pack_solids) with at least one box, ellipsoid or raised cylinder."""
    x, y, z, yaw = (float(p) for p in pose)
    roll = pitch = 0.0
    if cfg.mount == "body" and attitude is not None:
        roll, pitch = float(attitude[0]), float(attitude[1])
    mount_pitch = math.radians(cfg.mount_pitch_deg)
    resize = cfg.render == "resize"
    width, height = (cfg.capture_width, cfg.capture_height) if resize else (cfg.width, cfg.height)
    fx, fy = intrinsics(cfg, width, height)
    out = np.empty((height, width), dtype=np.float32)
    k = max(len(cyl), 1)
    _render_one_mixed(cyl, len(cyl), vcyl, len(vcyl), box, len(box), ell, len(ell), x, y, z, yaw, roll, pitch,
                      mount_pitch, fx, fy, cfg.max_range, out, np.empty(width, dtype=np.float32),
                      np.empty((1, width), dtype=np.float32), np.empty(k), np.empty(k, dtype=np.int64), per_pixel)
    if resize:
        import cv2

        return cv2.resize(out, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
    return out


class BatchCamera:
    """Renders N drones, each in its own world, into preallocated buffers (no allocation per step).

    Each world is a (K, 4) cylinder array or a World (every solid kind, docs/worlds.md). `cyl` / `ncyl` hold the
    cylinders standing on the ground; where any world has boxes, ellipsoids or raised cylinders, `has_extra_solids`
    is set, the packed kinds sit in vcyl / box / ell (padded per drone, counts nvcyl / nbox / nell) and every
    render goes through `render_batch_mixed_kernel`; otherwise through the cylinder kernels, as always."""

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

    def set_worlds(self, cylinders_per_drone: list) -> None:
        """One world per drone: a (K, 4) cylinder array or a World (with a mesh: `meshes`)."""
        scenes = [w.mesh_scene if getattr(w, "mesh", None) is not None else None for w in cylinders_per_drone]
        # per drone its world's MeshScene or None; None when no world has a mesh (the renders stay as they were)
        self.meshes = scenes if any(sc is not None for sc in scenes) else None
        packs = [pack_solids(w) for w in cylinders_per_drone]
        kmax = max([len(p[0]) for p in packs] + [1])
        self.cyl = np.zeros((self.num, kmax, 4), dtype=np.float64)
        self.ncyl = np.zeros(self.num, dtype=np.int64)
        for n, p in enumerate(packs):
            self.cyl[n, : len(p[0])] = p[0]
            self.ncyl[n] = len(p[0])
        self._dmin = np.empty((self.num, kmax))
        self._order = np.empty((self.num, kmax), dtype=np.int64)
        self.has_extra_solids = any(len(p[1]) or len(p[2]) or len(p[3]) for p in packs)
        padded = []
        for kind, width in ((1, VCYL_WIDTH), (2, BOX_WIDTH), (3, ELL_WIDTH)):
            m = max([len(p[kind]) for p in packs] + [1])
            arr = np.zeros((self.num, m, width), dtype=np.float64)
            count = np.zeros(self.num, dtype=np.int64)
            for n, p in enumerate(packs):
                arr[n, : len(p[kind])] = p[kind]
                count[n] = len(p[kind])
            padded += [arr, count]
        self.vcyl, self.nvcyl, self.box, self.nbox, self.ell, self.nell = padded

    @property
    def tilted(self) -> bool:
        """Whether render goes through the attitude-aware kernel (mount "body" or a mount pitch, fixed or drawn)."""
        return self.cfg.mount == "body" or self.cfg.mount_pitch_deg != 0.0 or len(self.cfg.mount_pitch_range_deg) > 0

    def render(self, poses: np.ndarray, index: np.ndarray | None = None, attitude: np.ndarray | None = None
               ) -> np.ndarray:
        """poses (N, 4) -> self.depth (N, H, W) metres, for the drones in `index` (default all); self.profile (N, W)
        is the horizontal range per column (planar depth of a level ray at the camera height, for privileged critics).
        attitude (N, >= 2) [roll, pitch, ...] rad: the body's, used with `camera.mount = "body"` (None: level).
        Drones whose world has a mesh get the nearer of the solids' and the mesh's depth (and profile)."""
        if self.meshes is None:
            return self._render_solids(poses, index, attitude)
        depth = self._render_solids(poses, index, attitude)
        self._overlay_meshes(np.ascontiguousarray(poses, dtype=np.float64),
                             np.arange(self.num) if index is None else np.asarray(index, dtype=np.int64), attitude)
        return depth

    def _overlay_meshes(self, poses, index, attitude) -> None:
        """Lower depth and profile of the drones in `index` whose world has a mesh to the mesh's render (one batch
        per MeshScene; with `render = "resize"` at the capture size, on the solids' capture-size render, resized
        again)."""
        cfg = self.cfg
        resize = cfg.render == "resize"
        width, height = (cfg.capture_width, cfg.capture_height) if resize else (cfg.width, cfg.height)
        out, profile = (self._big, self._big_profile) if resize else (self.depth, self.profile)
        att = None
        if cfg.mount == "body" and attitude is not None:
            att = np.asarray(attitude, dtype=np.float64)
        groups: dict[int, tuple] = {}
        for n in index:
            scene = self.meshes[int(n)]
            if scene is not None:
                groups.setdefault(id(scene), (scene, []))[1].append(int(n))
        for scene, drones in groups.values():
            ns = np.asarray(drones, dtype=np.int64)
            mesh = scene.render(poses[ns], cfg, None if att is None else att[ns], self.mount_pitch[ns], width, height)
            out[ns] = np.minimum(out[ns], mesh)
            profile[ns] = np.minimum(profile[ns], scene.level_profile(poses[ns], cfg, width))
            if resize:
                import cv2

                for n in ns:
                    self.depth[n] = cv2.resize(self._big[n], (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
                    self.profile[n] = cv2.resize(self._big_profile[n][None], (cfg.width, 1),
                                                 interpolation=cv2.INTER_AREA)[0]

    def _render_solids(self, poses: np.ndarray, index: np.ndarray | None = None, attitude: np.ndarray | None = None
                       ) -> np.ndarray:
        """render for the analytic solids and the ground (every drone's world's kinds through the kernels)."""
        cfg = self.cfg
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        if self.has_extra_solids:
            return self._render_mixed(poses, index, attitude)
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

    def _render_mixed(self, poses, index, attitude):
        cfg = self.cfg
        att = np.zeros((self.num, 2))
        if cfg.mount == "body" and attitude is not None:
            att = np.ascontiguousarray(np.asarray(attitude, dtype=np.float64)[:, :2])
        resize = cfg.render == "resize"
        width = cfg.capture_width if resize else cfg.width
        fx, fy = intrinsics(cfg, width, cfg.capture_height if resize else cfg.height)
        out, profile = (self._big, self._big_profile) if resize else (self.depth, self.profile)
        render_batch_mixed_kernel(self.cyl, self.ncyl, self.vcyl, self.nvcyl, self.box, self.nbox, self.ell, self.nell,
                                  poses, att, index, self.mount_pitch, fx, fy, cfg.max_range, out, profile,
                                  self._scratch(width), self._dmin, self._order)
        if resize:
            import cv2

            for n in index:
                self.depth[n] = cv2.resize(self._big[n], (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
                self.profile[n] = cv2.resize(self._big_profile[n][None], (cfg.width, 1),
                                             interpolation=cv2.INTER_AREA)[0]
        return self.depth

    def _scratch(self, width: int) -> np.ndarray:
        if getattr(self, "_level_scratch", None) is None or self._level_scratch.shape[2] != width:
            self._level_scratch = np.empty((self.num, 1, width), dtype=np.float32)
        return self._level_scratch


# ------------------------------------------------------------------------------ the other solid kinds
#
# A world's boxes, ellipsoids and raised cylinders (dprl_flight/sim/world.py, docs/worlds.md) are packed into one
# float64 array per kind (`pack_solids`) and drawn by overlay kernels that run after the cylinder casters above and
# keep the nearer of their hit and the pixel's value: a world without them never reaches this code, so it renders
# with the cylinder kernels alone, bit for bit as before. Packed rows:
#   vcyl (M, 5) [x, y, radius, z0, z1]               vertical cylinders solid for z in [z0, z1] (z0 > 0: raised)
#   box  (B, 8) [x, y, sx/2, sy/2, cos, sin, z0, z1]  oriented boxes (cos, sin of the yaw), solid for z in [z0, z1]
#   ell  (E, 6) [x, y, z, rx, ry, rz]                 axis-aligned ellipsoids
# Cylinders standing on the ground (base 0) stay in the (K, 4) array of the cylinder kernels.

VCYL_WIDTH, BOX_WIDTH, ELL_WIDTH = 5, 8, 6
# fastmath without "nnan" / "ninf": these kernels mark "no hit" by inf
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


def pack_solids(world) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(cyl (K, 4), vcyl (M, 5), box (B, 8), ell (E, 6)) float64 C arrays for the kernels, from a World (or
    anything with its attributes) or from a plain (K, 4) cylinder array (then the other kinds are empty)."""
    if not hasattr(world, "cylinders"):
        cyl = np.ascontiguousarray(np.asarray(world, dtype=np.float64).reshape(-1, 4))
        return cyl, np.zeros((0, VCYL_WIDTH)), np.zeros((0, BOX_WIDTH)), np.zeros((0, ELL_WIDTH))
    cyl_all = np.asarray(world.cylinders, dtype=np.float64).reshape(-1, 4)
    base = np.asarray(getattr(world, "cylinder_base", None) if getattr(world, "cylinder_base", None) is not None
                      else np.zeros(len(cyl_all)), dtype=np.float64).reshape(-1)
    raised = base != 0.0
    cyl = np.ascontiguousarray(cyl_all[~raised])
    vcyl = np.ascontiguousarray(np.column_stack([cyl_all[raised, :3], base[raised], cyl_all[raised, 3]])
                                .reshape(-1, VCYL_WIDTH))
    boxes = np.asarray(getattr(world, "boxes", None) if getattr(world, "boxes", None) is not None
                       else np.zeros((0, 7)), dtype=np.float64).reshape(-1, 7)
    yaw = np.radians(boxes[:, 4])
    box = np.ascontiguousarray(np.column_stack([boxes[:, 0], boxes[:, 1], 0.5 * boxes[:, 2], 0.5 * boxes[:, 3],
                                                np.cos(yaw), np.sin(yaw), boxes[:, 5], boxes[:, 6]])
                               .reshape(-1, BOX_WIDTH))
    ell = np.ascontiguousarray(np.asarray(getattr(world, "ellipsoids", None) if getattr(world, "ellipsoids", None)
                                          is not None else np.zeros((0, 6)), dtype=np.float64).reshape(-1, ELL_WIDTH))
    return cyl, vcyl, box, ell


@nb.njit(cache=True, fastmath=_FASTMATH, nogil=True, inline="always")
def _zspan(t0, t1, z, dz, z0, z1):
    """The smallest t in [t0, t1] at which z + t * dz lies in [z0, z1]; inf if none (a vertical solid's hit once the
    ray's horizontal entry and exit t0 <= t1 are known)."""
    if dz == 0.0:
        if z0 <= z <= z1:
            return t0
        return math.inf
    ta = (z0 - z) / dz
    tb = (z1 - z) / dz
    if ta > tb:
        ta, tb = tb, ta
    lo = max(t0, ta)
    if lo <= min(t1, tb):
        return lo
    return math.inf


@nb.njit(cache=True, fastmath=_FASTMATH, nogil=True, inline="always")
def _slab(p, u, h, t0, t1):
    """Narrow [t0, t1] to the t with |p + t u| <= h; returns the new (t0, t1) (t0 > t1: empty)."""
    if abs(u) < 1e-12:
        if abs(p) > h:
            return 1.0, 0.0
        return t0, t1
    ta = (-h - p) / u
    tb = (h - p) / u
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


@nb.njit(cache=True, fastmath=_FASTMATH, nogil=True)
def _cast_extra(vcyl, nv, box, nbox, ell, nell, x, y, z, yaw, fx, fy, max_range, out, profile):
    """The level column caster's overlay for the packed kinds: lowers out (H, W) and profile (W,) where a raised
    cylinder, a box or an ellipsoid is nearer. Vertical solids (raised cylinders, boxes) are solved per column in
    the horizontal plane (entry t0, exit t1) and then per row by the ray's height (`_zspan`); ellipsoids per
    column in the horizontal plane (a cull) and per row by the ray's 3-D quadratic."""
    height, width = out.shape
    c, s = math.cos(yaw), math.sin(yaw)
    a_edge = (width / 2) / fx
    horizontal_reach = max_range * math.sqrt(1.0 + a_edge * a_edge)
    slope = np.empty(height)
    for i in range(height):
        slope[i] = -(i + 0.5 - height / 2) / fy
    for k in range(nv):
        dx = vcyl[k, 0] - x
        dy = vcyl[k, 1] - y
        r = vcyl[k, 2]
        z0 = vcyl[k, 3]
        z1 = vcyl[k, 4]
        fwd = c * dx + s * dy
        lat = -s * dx + c * dy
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
            t0 = max((b - sq) / aa, 0.0)
            if t0 >= max_range:
                continue
            if z0 <= z <= z1 and t0 < profile[j]:
                profile[j] = t0
            for i in range(height):
                th = _zspan(t0, t1, z, slope[i], z0, z1)
                if th < out[i, j]:
                    out[i, j] = th
    for k in range(nbox):
        dx = box[k, 0] - x
        dy = box[k, 1] - y
        hx = box[k, 2]
        hy = box[k, 3]
        cb = box[k, 4]
        sb = box[k, 5]
        z0 = box[k, 6]
        z1 = box[k, 7]
        rb = math.sqrt(hx * hx + hy * hy)  # the footprint's bounding circle, for the culls
        if c * dx + s * dy + rb <= 0.0 or math.sqrt(dx * dx + dy * dy) - rb >= horizontal_reach:
            continue
        px = -(cb * dx + sb * dy)  # the camera in the box's own axes
        py = -(-sb * dx + cb * dy)
        cd = c * cb + s * sb  # the heading in the box's axes: cos, sin of (yaw - box yaw)
        sd = s * cb - c * sb
        for j in range(width):
            a = -(j + 0.5 - width / 2) / fx
            t0, t1 = _slab(px, cd - sd * a, hx, 0.0, math.inf)
            t0, t1 = _slab(py, sd + cd * a, hy, t0, t1)
            if t0 > t1 or t0 >= max_range:
                continue
            if z0 <= z <= z1 and t0 < profile[j]:
                profile[j] = t0
            for i in range(height):
                th = _zspan(t0, t1, z, slope[i], z0, z1)
                if th < out[i, j]:
                    out[i, j] = th
    for k in range(nell):
        dx = ell[k, 0] - x
        dy = ell[k, 1] - y
        rx = ell[k, 3]
        ry = ell[k, 4]
        rz = ell[k, 5]
        rh = max(rx, ry)
        if c * dx + s * dy + rh <= 0.0 or math.sqrt(dx * dx + dy * dy) - rh >= horizontal_reach:
            continue
        qx = -dx / rx  # the camera in the ellipsoid's unit-sphere coordinates
        qy = -dy / ry
        qz = (z - ell[k, 2]) / rz
        cxy = qx * qx + qy * qy - 1.0
        for j in range(width):
            a = -(j + 0.5 - width / 2) / fx
            ex = (c - s * a) / rx
            ey = (s + c * a) / ry
            axy = ex * ex + ey * ey
            bxy = qx * ex + qy * ey
            disc = bxy * bxy - axy * cxy  # the footprint ellipse: no crossing, no hit in any row
            if disc < 0.0 or (-bxy + math.sqrt(disc)) <= 0.0:
                continue
            cq = cxy + qz * qz
            disc = bxy * bxy - axy * cq  # the level ray (slope 0), for the profile
            if disc >= 0.0:
                sq = math.sqrt(disc)
                if -bxy + sq > 0.0:
                    t0 = max((-bxy - sq) / axy, 0.0)
                    if t0 < profile[j]:
                        profile[j] = t0
            for i in range(height):
                ez = slope[i] / rz
                aa = axy + ez * ez
                b = bxy + qz * ez
                disc = b * b - aa * cq
                if disc < 0.0:
                    continue
                sq = math.sqrt(disc)
                if -b + sq <= 0.0:
                    continue
                t0 = max((-b - sq) / aa, 0.0)
                if t0 < out[i, j]:
                    out[i, j] = t0


@nb.njit(cache=True, fastmath=_FASTMATH, nogil=True)
def _cast_body_extra(vcyl, nv, box, nbox, ell, nell, x, y, z, rot, fx, fy, max_range, out):
    """The per-pixel caster's overlay for the packed kinds (after `_cast_body` has drawn the ground and the
    cylinders into out). Per frame the solids behind the image plane or out of reach are culled (bounding circle
    and z range) and the rest sorted by their horizontal distance; each pixel stops at the first solid whose
    footprint lies horizontally beyond its current hit, and skips those wholly below a rising ray or above a
    descending one."""
    height, width = out.shape
    f0, f1, f2 = rot[0, 0], rot[1, 0], rot[2, 0]
    a_edge = (width / 2) / fx
    b_edge = (height / 2) / fy
    reach = max_range * math.sqrt(1.0 + a_edge * a_edge + b_edge * b_edge)
    fh = math.sqrt(f0 * f0 + f1 * f1)
    ntot = nv + nbox + nell
    kind = np.empty(ntot, dtype=np.int64)
    row = np.empty(ntot, dtype=np.int64)
    dlow = np.empty(ntot)
    zlo = np.empty(ntot)
    zhi = np.empty(ntot)
    m = 0
    for k in range(ntot):
        if k < nv:
            kk, q = 0, k
            dx = vcyl[q, 0] - x
            dy = vcyl[q, 1] - y
            rh = vcyl[q, 2]
            z0 = vcyl[q, 3]
            z1 = vcyl[q, 4]
        elif k < nv + nbox:
            kk, q = 1, k - nv
            dx = box[q, 0] - x
            dy = box[q, 1] - y
            rh = math.sqrt(box[q, 2] * box[q, 2] + box[q, 3] * box[q, 3])
            z0 = box[q, 6]
            z1 = box[q, 7]
        else:
            kk, q = 2, k - nv - nbox
            dx = ell[q, 0] - x
            dy = ell[q, 1] - y
            rh = max(ell[q, 3], ell[q, 4])
            z0 = ell[q, 2] - ell[q, 5]
            z1 = ell[q, 2] + ell[q, 5]
        front = f0 * dx + f1 * dy + rh * fh + max(f2 * (z0 - z), f2 * (z1 - z))
        dist = math.sqrt(dx * dx + dy * dy) - rh
        if front <= 0.0 or dist >= reach:
            continue
        d = max(dist, 0.0)
        p = m  # insertion sort by the horizontal lower bound d, so that each pixel stops at the first too far
        while p > 0 and dlow[p - 1] > d:
            kind[p] = kind[p - 1]
            row[p] = row[p - 1]
            dlow[p] = dlow[p - 1]
            zlo[p] = zlo[p - 1]
            zhi[p] = zhi[p - 1]
            p -= 1
        kind[p] = kk
        row[p] = q
        dlow[p] = d
        zlo[p] = z0
        zhi[p] = z1
        m += 1
    for i in range(height):
        bv = -(i + 0.5 - height / 2) / fy
        for j in range(width):
            a = -(j + 0.5 - width / 2) / fx
            ddx = rot[0, 0] + a * rot[0, 1] + bv * rot[0, 2]
            ddy = rot[1, 0] + a * rot[1, 1] + bv * rot[1, 2]
            ddz = rot[2, 0] + a * rot[2, 1] + bv * rot[2, 2]
            best = float(out[i, j])
            hn2 = ddx * ddx + ddy * ddy
            hn = math.sqrt(hn2)
            for p in range(m):
                if dlow[p] > best * hn:
                    break  # this and every farther solid lie horizontally beyond the current hit
                if (ddz >= 0.0 and zhi[p] < z) or (ddz <= 0.0 and zlo[p] > z):
                    continue  # entirely below a rising (or level) ray, or above a descending one
                q = row[p]
                th = math.inf
                if kind[p] == 0:
                    dx = vcyl[q, 0] - x
                    dy = vcyl[q, 1] - y
                    r = vcyl[q, 2]
                    cc = dx * dx + dy * dy - r * r
                    if hn2 < 1e-18:  # a vertical ray: inside the disc or not at all
                        if cc <= 0.0:
                            th = _zspan(0.0, math.inf, z, ddz, vcyl[q, 3], vcyl[q, 4])
                    else:
                        b = ddx * dx + ddy * dy
                        disc = b * b - hn2 * cc
                        if disc >= 0.0:
                            sq = math.sqrt(disc)
                            t1 = (b + sq) / hn2
                            if t1 > 0.0:
                                th = _zspan(max((b - sq) / hn2, 0.0), t1, z, ddz, vcyl[q, 3], vcyl[q, 4])
                elif kind[p] == 1:
                    dx = x - box[q, 0]
                    dy = y - box[q, 1]
                    cb = box[q, 4]
                    sb = box[q, 5]
                    t0, t1 = _slab(cb * dx + sb * dy, cb * ddx + sb * ddy, box[q, 2], 0.0, math.inf)
                    t0, t1 = _slab(-sb * dx + cb * dy, -sb * ddx + cb * ddy, box[q, 3], t0, t1)
                    if t0 <= t1:
                        th = _zspan(t0, t1, z, ddz, box[q, 6], box[q, 7])
                else:
                    qx = (x - ell[q, 0]) / ell[q, 3]
                    qy = (y - ell[q, 1]) / ell[q, 4]
                    qz = (z - ell[q, 2]) / ell[q, 5]
                    ex = ddx / ell[q, 3]
                    ey = ddy / ell[q, 4]
                    ez = ddz / ell[q, 5]
                    aa = ex * ex + ey * ey + ez * ez
                    b = qx * ex + qy * ey + qz * ez
                    disc = b * b - aa * (qx * qx + qy * qy + qz * qz - 1.0)
                    if disc >= 0.0:
                        sq = math.sqrt(disc)
                        if -b + sq > 0.0:
                            th = max((-b - sq) / aa, 0.0)
                if th < best:
                    best = th
            out[i, j] = best


@nb.njit(cache=True, nogil=True)
def _render_one_mixed(cyl, ncyl, vcyl, nv, box, nbox, ell, nell, x, y, z, yaw, roll, pitch, mount_pitch, fx, fy,
                      max_range, out, profile, level_scratch, dmin, order, per_pixel):
    """`_render_one` and then the overlays of the packed kinds (same dispatch, same profile)."""
    if roll == 0.0 and pitch == 0.0 and mount_pitch == 0.0 and not per_pixel:
        _cast(cyl, ncyl, x, y, z, yaw, fx, fy, max_range, out, profile)
        _cast_extra(vcyl, nv, box, nbox, ell, nell, x, y, z, yaw, fx, fy, max_range, out, profile)
        return
    _cast(cyl, ncyl, x, y, z, yaw, fx, fy, max_range, level_scratch, profile)
    _cast_extra(vcyl, nv, box, nbox, ell, nell, x, y, z, yaw, fx, fy, max_range, level_scratch, profile)
    rot = camera_rotation(roll, pitch, yaw, mount_pitch)
    _cast_body(cyl, ncyl, x, y, z, rot, fx, fy, max_range, out, dmin, order)
    _cast_body_extra(vcyl, nv, box, nbox, ell, nell, x, y, z, rot, fx, fy, max_range, out)


@nb.njit(cache=True, parallel=True)
def render_batch_mixed_kernel(cyl, ncyl, vcyl, nv, box, nbox, ell, nell, poses, attitude, index, mount_pitch, fx, fy,
                              max_range, out, profile, level_scratch, dmin, order):
    """render_batch_body_kernel with the packed kinds (N, M_kind, width) and their counts (N,) per drone; a level
    drone (zero attitude and mount pitch) takes the column casters."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        _render_one_mixed(cyl[n], ncyl[n], vcyl[n], nv[n], box[n], nbox[n], ell[n], nell[n], poses[n, 0], poses[n, 1],
                          poses[n, 2], poses[n, 3], attitude[n, 0], attitude[n, 1], mount_pitch[n], fx, fy, max_range,
                          out[n], profile[n], level_scratch[n], dmin[n], order[n], False)
