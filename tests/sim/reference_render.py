"""Brute-force reference depth renderer: the correctness oracle for ``dprl_flight.sim.camera``.

Written independently of the fast renderer, straight from the camera contract:

* World: x, y horizontal, z up (metres); ground plane z = 0; obstacles are vertical solid cylinders
  ``[x, y, radius, height]`` with a side wall for 0 <= z <= height and a top cap disc at z = height.
* Pose ``(x, y, z, yaw)``: level camera (no pitch/roll) looking along yaw (0 = +x, counter-clockwise positive).
* Pinhole: fx = (W/2)/tan(hfov/2), fy = (H/2)/tan(vfov/2). Pixel (row i, col j):
  u = j + 0.5 - W/2 (right), v = i + 0.5 - H/2 (down). Heading-frame ray d = [1, -u/fx, -v/fy] (x fwd, y left,
  z up), not normalised, so the ray parameter t of a hit is its planar depth; the horizontal part is rotated
  by yaw into the world.
* Attitude ``(roll, pitch)`` (optional, rad) and a mount pitch (rad, positive up) for a body-fixed camera: the
  camera's forward / left / up axes start as the heading frame's and are turned, one intrinsic rotation after the
  other (Rodrigues' formula about the current axis), by the pitch (nose up: about "left" by -pitch), the roll
  (right side down: about "forward" by +roll) and the mount pitch (about "left" by -mount). The pixel ray is
  forward - u/fx * left - v/fy * up, so t stays the planar depth along the camera's optical axis.
* Pixel value: the smallest t > 0 over all surfaces hit; no hit or t > max_range -> max_range. float32 (H, W).
* ``render == "resize"``: render at (capture_height, capture_width) with the same FOVs, then
  ``cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)``.

Two implementations live here: ``ray_depth_scalar`` (one ray, plain Python floats, the obviously-correct
definition) and ``render_reference_image`` (the same equations vectorised over pixels with numpy, one cylinder at a
time, float64). The tests check the two agree, then use the vectorised one against the fast renderer.
"""

from __future__ import annotations

import math

import numpy as np

# ---------------------------------------------------------------------------------------------- camera


def intrinsics(width: int, height: int, hfov_deg: float, vfov_deg: float) -> tuple[float, float]:
    """Focal lengths (pixels) of a width x height image with the given horizontal and vertical FOVs."""
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fy = (height / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
    return fx, fy


def pixel_offsets(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """u (H, W): column offset from the centre, + right; v (H, W): row offset, + down."""
    j = np.arange(width, dtype=np.float64)
    i = np.arange(height, dtype=np.float64)
    u = np.broadcast_to(j + 0.5 - width / 2.0, (height, width))
    v = np.broadcast_to((i + 0.5 - height / 2.0)[:, None], (height, width))
    return u, v


def heading_to_world(fwd: float | np.ndarray, left: float | np.ndarray, yaw: float):
    """Rotate a heading-frame horizontal vector (forward, left) by yaw into world (x, y)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * fwd - s * left, s * fwd + c * left


def pixel_ray(i: int, j: int, width: int, height: int, fx: float, fy: float, yaw: float) -> tuple[float, float, float]:
    """World direction (forward component 1 in the heading frame) of pixel (row i, col j)."""
    u = j + 0.5 - width / 2.0
    v = i + 0.5 - height / 2.0
    dx, dy = heading_to_world(1.0, -u / fx, yaw)
    return dx, dy, -v / fy


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: v rotated by `angle` (right-handed) about the unit `axis`."""
    k = np.asarray(axis, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(k, v) * s + k * np.dot(k, v) * (1.0 - c)


def camera_axes(yaw: float, roll: float = 0.0, pitch: float = 0.0, mount_pitch: float = 0.0):
    """World (forward, left, up) unit axes of the camera; see the module docstring for the order and signs."""
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    for axis_name, angle in (("left", -pitch), ("fwd", roll), ("left", -mount_pitch)):
        axis = left if axis_name == "left" else fwd
        fwd, left, up = (rotate_about(a, axis, angle) for a in (fwd, left, up))
    return fwd, left, up


# ------------------------------------------------------------------------------------ one ray, scalars


def ray_depth_scalar(origin, d, cylinders, max_range: float) -> float:
    """Smallest t > 0 at which origin + t*d meets the ground or a solid cylinder; max_range if none or farther."""
    ox, oy, oz = (float(a) for a in origin)
    dx, dy, dz = (float(a) for a in d)
    hits = []
    # Ground plane z = 0.
    if dz < 0.0:
        hits.append(-oz / dz)
    for cx, cy, r, h in np.asarray(cylinders, dtype=np.float64).reshape(-1, 4):
        cx, cy, r, h = float(cx), float(cy), float(r), float(h)
        px, py = ox - cx, oy - cy
        # Side wall: |(px, py) + t (dx, dy)| = r, hit point height within [0, h].
        a = dx * dx + dy * dy
        b = 2.0 * (px * dx + py * dy)
        c = px * px + py * py - r * r
        disc = b * b - 4.0 * a * c
        if a > 0.0 and disc >= 0.0:
            sq = math.sqrt(disc)
            for t in ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)):
                z = oz + t * dz
                if t > 0.0 and 0.0 <= z <= h:
                    hits.append(t)
        # Top cap: plane z = h, hit point inside the disc.
        if dz != 0.0:
            t = (h - oz) / dz
            hx, hy = px + t * dx, py + t * dy
            if t > 0.0 and hx * hx + hy * hy <= r * r:
                hits.append(t)
    best = min(hits) if hits else math.inf
    return max_range if best > max_range else best


def render_reference_scalar(cylinders, pose, width: int, height: int, hfov_deg: float, vfov_deg: float,
                            max_range: float, attitude=None, mount_pitch: float = 0.0) -> np.ndarray:
    """Per-pixel loop over ``ray_depth_scalar`` (slow; for small images). float32 (height, width).
    attitude (roll, pitch) rad and mount_pitch rad: a tilted camera (module docstring); None: level."""
    x, y, z, yaw = (float(a) for a in pose)
    fx, fy = intrinsics(width, height, hfov_deg, vfov_deg)
    tilted = attitude is not None or mount_pitch != 0.0
    if tilted:
        roll, pitch = (0.0, 0.0) if attitude is None else (float(attitude[0]), float(attitude[1]))
        fwd, left, up = camera_axes(yaw, roll, pitch, mount_pitch)
    out = np.empty((height, width), dtype=np.float64)
    for i in range(height):
        for j in range(width):
            if tilted:
                d = fwd - (j + 0.5 - width / 2.0) / fx * left - (i + 0.5 - height / 2.0) / fy * up
            else:
                d = pixel_ray(i, j, width, height, fx, fy, yaw)
            out[i, j] = ray_depth_scalar((x, y, z), d, cylinders, max_range)
    return out.astype(np.float32)


# ------------------------------------------------------------------------- all pixels at once (numpy)


def render_reference_image(cylinders, pose, width: int, height: int, hfov_deg: float, vfov_deg: float,
                           max_range: float, attitude=None, mount_pitch: float = 0.0) -> np.ndarray:
    """The same equations as ``ray_depth_scalar``, vectorised over pixels. float64 (height, width).
    attitude (roll, pitch) rad and mount_pitch rad: a tilted camera (module docstring); None: level."""
    x, y, z, yaw = (float(a) for a in pose)
    fx, fy = intrinsics(width, height, hfov_deg, vfov_deg)
    u, v = pixel_offsets(width, height)
    if attitude is None and mount_pitch == 0.0:
        dx, dy = heading_to_world(np.ones_like(u), -u / fx, yaw)
        dz = -v / fy
    else:
        roll, pitch = (0.0, 0.0) if attitude is None else (float(attitude[0]), float(attitude[1]))
        fwd, left, up = camera_axes(yaw, roll, pitch, mount_pitch)
        dx, dy, dz = (fwd[k] - u / fx * left[k] - v / fy * up[k] for k in range(3))

    best = np.full((height, width), np.inf)

    def take(t: np.ndarray, ok: np.ndarray) -> None:
        np.minimum(best, np.where(ok & (t > 0.0), t, np.inf), out=best)

    with np.errstate(divide="ignore", invalid="ignore"):
        # Ground plane z = 0.
        take(-z / dz, dz < 0.0)
        a = dx * dx + dy * dy
        for cx, cy, r, h in np.asarray(cylinders, dtype=np.float64).reshape(-1, 4):
            px, py = x - cx, y - cy
            # Side wall.
            b = 2.0 * (px * dx + py * dy)
            c = px * px + py * py - r * r
            disc = b * b - 4.0 * a * c
            has = (disc >= 0.0) & (a > 0.0)
            sq = np.sqrt(np.where(has, disc, 0.0))
            for t in ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)):
                zh = z + t * dz
                take(t, has & (zh >= 0.0) & (zh <= h))
            # Top cap.
            t = (h - z) / dz
            hx, hy = px + t * dx, py + t * dy
            take(t, (dz != 0.0) & (hx * hx + hy * hy <= r * r))
    return np.where(best > max_range, max_range, best)


def render_reference(cylinders, pose, cfg, attitude=None) -> np.ndarray:
    """Reference for ``render_depth(cylinders, pose, cfg, attitude)``: float32 (cfg.height, cfg.width), both render
    modes; the attitude counts with ``cfg.mount == "body"``, the mount pitch ``cfg.mount_pitch_deg`` always."""
    mount = math.radians(getattr(cfg, "mount_pitch_deg", 0.0))
    if getattr(cfg, "mount", "level") != "body":
        attitude = None
    if cfg.render == "direct":
        img = render_reference_image(cylinders, pose, cfg.width, cfg.height, cfg.hfov_deg, cfg.vfov_deg, cfg.max_range,
                                     attitude, mount)
        return img.astype(np.float32)
    if cfg.render == "resize":
        import cv2

        big = render_reference_image(cylinders, pose, cfg.capture_width, cfg.capture_height, cfg.hfov_deg,
                                     cfg.vfov_deg, cfg.max_range, attitude, mount)
        return cv2.resize(big, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA).astype(np.float32)
    raise ValueError(f"unknown render mode {cfg.render!r}")


# ---------------------------------------------------------------------------------------------- poses


def distance_to_cylinders(point, cylinders) -> float:
    """Euclidean distance from a point to the nearest solid cylinder (0 inside); inf with no cylinders."""
    cyl = np.asarray(cylinders, dtype=np.float64).reshape(-1, 4)
    if len(cyl) == 0:
        return math.inf
    x, y, z = (float(a) for a in point)
    radial = np.maximum(np.hypot(x - cyl[:, 0], y - cyl[:, 1]) - cyl[:, 2], 0.0)
    vertical = np.maximum(z - cyl[:, 3], 0.0) + np.maximum(-z, 0.0)
    return float(np.min(np.hypot(radial, vertical)))


# ------------------------------------------------------------------------- the other solid kinds
#
# Boxes, ellipsoids and raised cylinders (docs/worlds.md), written from the world-file contract and not from the
# renderer: a cylinder [x, y, r, height] with a base is solid for base <= z <= height (side wall, top cap and
# bottom cap); a box [x, y, sx, sy, yaw_deg, z0, z1] is intersected face by face (each of its six faces a plane
# crossing checked against the face's rectangle, in the box's own axes); an ellipsoid [x, y, z, rx, ry, rz] by
# scaling it to the unit sphere and solving the textbook quadratic. The functions take arrays of rays (any
# shape, numpy broadcasting), so one ray is the same code as a whole image.


def world_kinds(world):
    """(cylinders (K, 5) [x, y, r, height, base], boxes (B, 7), ellipsoids (E, 6)) of a World or a (K, 4) array."""
    if not hasattr(world, "cylinders"):
        cyl = np.asarray(world, dtype=np.float64).reshape(-1, 4)
        return np.column_stack([cyl, np.zeros(len(cyl))]), np.zeros((0, 7)), np.zeros((0, 6))
    cyl = np.asarray(world.cylinders, dtype=np.float64).reshape(-1, 4)
    base = getattr(world, "cylinder_base", None)
    base = np.zeros(len(cyl)) if base is None else np.asarray(base, dtype=np.float64).reshape(-1)
    boxes = getattr(world, "boxes", None)
    ell = getattr(world, "ellipsoids", None)
    return (np.column_stack([cyl, base]),
            np.zeros((0, 7)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
            np.zeros((0, 6)) if ell is None else np.asarray(ell, dtype=np.float64).reshape(-1, 6))


def solid_hits(ox, oy, oz, dx, dy, dz, world, ground: bool = True) -> np.ndarray:
    """Smallest t > 0 at which origin + t * d meets the ground (if `ground`) or any solid of `world`; inf if none.
    o* floats, d* arrays of one shape (the rays)."""
    dx, dy, dz = (np.asarray(a, dtype=np.float64) for a in (dx, dy, dz))
    best = np.full(np.broadcast(dx, dy, dz).shape, np.inf)

    def take(t, ok):
        np.minimum(best, np.where(ok & (t > 0.0), t, np.inf), out=best)

    cyl, boxes, ell = world_kinds(world)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if ground:
            take(-oz / dz, dz < 0.0)
        a = dx * dx + dy * dy
        for cx, cy, r, h, base in cyl:
            px, py = ox - cx, oy - cy
            b = 2.0 * (px * dx + py * dy)
            c = px * px + py * py - r * r
            disc = b * b - 4.0 * a * c
            has = (disc >= 0.0) & (a > 0.0)
            sq = np.sqrt(np.where(has, disc, 0.0))
            for t in ((-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)):
                zh = oz + t * dz
                take(t, has & (zh >= base) & (zh <= h))
            for cap in (h, base):  # top and bottom caps
                t = (cap - oz) / dz
                hx, hy = px + t * dx, py + t * dy
                take(t, (dz != 0.0) & (hx * hx + hy * hy <= r * r))
        for cx, cy, sx, sy, yaw_deg, z0, z1 in boxes:
            yaw = math.radians(yaw_deg)
            c, s = math.cos(yaw), math.sin(yaw)
            # origin and direction in the box's axes (e1 = (c, s), e2 = (-s, c)), the centre at 0
            lx, ly = c * (ox - cx) + s * (oy - cy), -s * (ox - cx) + c * (oy - cy)
            ux, uy = c * dx + s * dy, -s * dx + c * dy
            hx, hy = sx / 2.0, sy / 2.0
            for face in (-hx, hx):  # the two faces across the box's x axis
                t = (face - lx) / ux
                take(t, (ux != 0.0) & (np.abs(ly + t * uy) <= hy) & (oz + t * dz >= z0) & (oz + t * dz <= z1))
            for face in (-hy, hy):
                t = (face - ly) / uy
                take(t, (uy != 0.0) & (np.abs(lx + t * ux) <= hx) & (oz + t * dz >= z0) & (oz + t * dz <= z1))
            for face in (z0, z1):
                t = (face - oz) / dz
                take(t, (dz != 0.0) & (np.abs(lx + t * ux) <= hx) & (np.abs(ly + t * uy) <= hy))
        for cx, cy, cz, rx, ry, rz in ell:
            px, py, pz = (ox - cx) / rx, (oy - cy) / ry, (oz - cz) / rz
            ex, ey, ez = dx / rx, dy / ry, dz / rz
            qa = ex * ex + ey * ey + ez * ez
            qb = 2.0 * (px * ex + py * ey + pz * ez)
            qc = px * px + py * py + pz * pz - 1.0
            disc = qb * qb - 4.0 * qa * qc
            has = disc >= 0.0
            sq = np.sqrt(np.where(has, disc, 0.0))
            for t in ((-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)):
                take(t, has)
    return best


def ray_depth_world(origin, d, world, max_range: float) -> float:
    """One ray: `ray_depth_scalar` for a World of any solid kinds."""
    t = float(solid_hits(*(float(a) for a in origin), *(float(a) for a in d), world))
    return max_range if t > max_range else t


def render_reference_world_image(world, pose, width: int, height: int, hfov_deg: float, vfov_deg: float,
                                 max_range: float, attitude=None, mount_pitch: float = 0.0) -> np.ndarray:
    """`render_reference_image` for a World of any solid kinds (or a (K, 4) cylinder array). float64."""
    x, y, z, yaw = (float(a) for a in pose)
    fx, fy = intrinsics(width, height, hfov_deg, vfov_deg)
    u, v = pixel_offsets(width, height)
    roll, pitch = (0.0, 0.0) if attitude is None else (float(attitude[0]), float(attitude[1]))
    fwd, left, up = camera_axes(yaw, roll, pitch, mount_pitch)
    dx, dy, dz = (fwd[k] - u / fx * left[k] - v / fy * up[k] for k in range(3))
    if attitude is None and mount_pitch == 0.0:
        dz = -v / fy  # exactly level
    best = solid_hits(x, y, z, dx, dy, dz, world)
    return np.where(best > max_range, max_range, best)


def render_reference_world(world, pose, cfg, attitude=None) -> np.ndarray:
    """`render_reference` for a World of any solid kinds: float32 (cfg.height, cfg.width), direct and resize."""
    mount = math.radians(getattr(cfg, "mount_pitch_deg", 0.0))
    if getattr(cfg, "mount", "level") != "body":
        attitude = None
    if cfg.render == "direct":
        return render_reference_world_image(world, pose, cfg.width, cfg.height, cfg.hfov_deg, cfg.vfov_deg,
                                            cfg.max_range, attitude, mount).astype(np.float32)
    import cv2

    big = render_reference_world_image(world, pose, cfg.capture_width, cfg.capture_height, cfg.hfov_deg,
                                       cfg.vfov_deg, cfg.max_range, attitude, mount)
    return cv2.resize(big, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA).astype(np.float32)


def range_profile_world(world, pose, width: int, hfov_deg: float, max_range: float) -> np.ndarray:
    """The level ray's planar depth per column at the camera height, solids only (no ground), clipped: the
    reference for BatchCamera.profile."""
    x, y, z, yaw = (float(a) for a in pose)
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    u = np.arange(width) + 0.5 - width / 2.0
    dx, dy = heading_to_world(np.ones(width), -u / fx, yaw)
    best = solid_hits(x, y, z, dx, dy, np.zeros(width), world, ground=False)
    return np.minimum(best, max_range)
