"""A user's own site: a triangle mesh (OBJ, PLY, STL, glTF / GLB, OFF, ...) of a real place as a world's obstacle
(docs/worlds.md, "A user's own site: mesh worlds").

The mesh is loaded by trimesh (`load_mesh`: one clear line naming the file when it cannot be read, holds no
triangles, has coordinates beyond world.MAX_COORDINATE or more than MAX_TRIANGLES triangles) and put into a
`MeshScene`, which answers with Open3D's `RaycastingScene` (Intel Embree inside, threaded; the choice was measured,
benchmarks/mesh_raycast.py):

- `render(poses, cam, attitude, mount_pitch)`: planar depth images of a batch of cameras, the pixel rays of
  camera.py (d = [1, -u/fx, -v/fy] in the camera frame, u = j + 0.5 - W/2, v = i + 0.5 - H/2, row 0 at the top,
  turned to the world by camera.camera_rotation): since d's component along the optical axis is 1, Embree's hit
  parameter t is the planar depth itself (range * cos to the optical axis); no hit or beyond max_range: max_range.
- `distance(points)`: the unsigned distance to the nearest triangle (collisions and the privileged
  nearest-obstacle distance), with `closest(points)` the closest points (the bearing); `inside(points)`: a ray
  parity vote (meaningful for closed surfaces; a scan's open surface is "inside" nowhere).

A World may hold solids and a mesh at once: its depth is the smaller of both renders, its distance the smaller of
both (World.nearest_obstacle, camera.render_depth, BatchCamera and the env do the combination). The ground plane
z = 0 is always there, as in every world: a scan's terrain should be shifted so that its ground lies at z = 0.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numba as nb
import numpy as np

from dprl_flight.config import CameraConfig

MAX_TRIANGLES = 5_000_000
"""The most triangles a mesh world may hold (~200 MB of BVH and float32 vertices; a photogrammetry scan of a site is
decimated to well below it, and the render slows with the BVH's depth)."""


class MeshError(ValueError):
    """A mesh file cannot be used; the message names the file."""


@nb.njit(cache=True, parallel=True)
def _fill_rays(poses, rots, a, b, out):
    """out (N, H, W, 6) float32 [origin, direction]: direction = rot[:, 0] + a[j] rot[:, 1] + b[i] rot[:, 2]."""
    n, height, width = out.shape[0], out.shape[1], out.shape[2]
    for k in nb.prange(n * height):
        m = k // height
        i = k % height
        r = rots[m]
        for j in range(width):
            for c in range(3):
                out[m, i, j, c] = poses[m, c]
                out[m, i, j, 3 + c] = r[c, 0] + a[j] * r[c, 1] + b[i] * r[c, 2]


def camera_ray_array(poses: np.ndarray, cam: CameraConfig, attitude: np.ndarray | None = None,
                     mount_pitch: np.ndarray | float | None = None, width: int | None = None,
                     height: int | None = None) -> np.ndarray:
    """(N, H, W, 6) float32 [origin, direction] of the pixel rays of N cameras at poses (N, 4) [x, y, z, yaw]
    (camera.py's rays: forward component 1 along the optical axis), in the layout Open3D casts. attitude (N, >= 2)
    [roll, pitch] rad is used with cam.mount = "body"; mount_pitch (N,) or a float rad (default
    cam.mount_pitch_deg)."""
    from dprl_flight.sim.camera import camera_rotation, intrinsics

    poses = np.ascontiguousarray(np.asarray(poses, dtype=np.float64).reshape(-1, 4))
    n = len(poses)
    width = cam.width if width is None else width
    height = cam.height if height is None else height
    fx, fy = intrinsics(cam, width, height)
    a = -(np.arange(width) + 0.5 - width / 2) / fx  # left
    b = -(np.arange(height) + 0.5 - height / 2) / fy  # up
    if mount_pitch is None:
        mount_pitch = math.radians(cam.mount_pitch_deg)
    mp = np.broadcast_to(np.asarray(mount_pitch, dtype=np.float64), (n,))
    att = np.zeros((n, 2))
    if cam.mount == "body" and attitude is not None:
        att = np.asarray(attitude, dtype=np.float64)[:, :2]
    rots = np.stack([camera_rotation(float(att[k, 0]), float(att[k, 1]), float(poses[k, 3]), float(mp[k]))
                     for k in range(n)]) if n else np.zeros((0, 3, 3))
    out = np.empty((n, height, width, 6), dtype=np.float32)
    _fill_rays(poses, rots, a, b, out)
    return out


def camera_rays(poses: np.ndarray, cam: CameraConfig, attitude: np.ndarray | None = None,
                mount_pitch: np.ndarray | float | None = None, width: int | None = None,
                height: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Origins (N, H, W, 3) and directions (N, H, W, 3) float32 of camera_ray_array's rays."""
    rays = camera_ray_array(poses, cam, attitude, mount_pitch, width, height)
    return rays[..., :3], rays[..., 3:]


def solids_mesh(world, sections: int = 64, subdivisions: int = 4):
    """The World's analytic solids as one trimesh.Trimesh (cylinders with `sections` sides, ellipsoids as
    icospheres of `subdivisions`, boxes as 12 triangles): benchmarks and tests (a mesh of known shapes), or a
    generated world written as a mesh file."""
    import trimesh

    parts = []
    base = np.asarray(world.cylinder_base, dtype=np.float64)
    for (x, y, r, h), b in zip(np.asarray(world.cylinders).reshape(-1, 4), base):
        m = trimesh.creation.cylinder(radius=r, height=h - b, sections=sections)
        m.apply_translation([x, y, 0.5 * (b + h)])
        parts.append(m)
    for x, y, sx, sy, yaw, z0, z1 in np.asarray(world.boxes).reshape(-1, 7):
        m = trimesh.creation.box(extents=[sx, sy, z1 - z0])
        m.apply_transform(trimesh.transformations.rotation_matrix(math.radians(yaw), [0, 0, 1]))
        m.apply_translation([x, y, 0.5 * (z0 + z1)])
        parts.append(m)
    for x, y, z, rx, ry, rz in np.asarray(world.ellipsoids).reshape(-1, 6):
        m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        m.apply_scale([rx, ry, rz])
        m.apply_translation([x, y, z])
        parts.append(m)
    if not parts:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    return trimesh.util.concatenate(parts)


MAX_FILE_BYTES = 2 * 1024**3
"""A mesh file larger than this (2 GiB) is refused before it is read."""


def load_mesh(path: str | os.PathLike):
    """Read a mesh file with trimesh into one trimesh.Trimesh (a glTF's or an OBJ's several parts concatenated, in
    the file's own frame: metres, z up as the world); MeshError naming the file when it cannot be read or used."""
    from dprl_flight.sim.world import MAX_COORDINATE

    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise MeshError(f"{path}: no such mesh file") from None
    except OSError as exc:
        raise MeshError(f"{path}: cannot read the mesh ({exc})") from None
    if not path.is_file():
        raise MeshError(f"{path}: not a file")
    if size > MAX_FILE_BYTES:
        raise MeshError(f"{path}: the mesh file is {size / 1024**3:.1f} GiB, beyond the limit of "
                        f"{MAX_FILE_BYTES / 1024**3:g} GiB (decimate it)")
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for a bad file (ValueError, KeyError, struct.error, ...)
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise MeshError(f"{path}: not a readable mesh ({type(exc).__name__}: {text[:200]})") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshError(f"{path}: no triangles in the file (got {type(mesh).__name__})")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    check_mesh(vertices, faces, str(path), MAX_COORDINATE)
    return mesh


def check_mesh(vertices: np.ndarray, faces: np.ndarray, source: str, max_coordinate: float | None = None) -> None:
    """MeshError naming `source` for an empty mesh, too many triangles, non-finite or absurd coordinates, or face
    indices beyond the vertices."""
    if max_coordinate is None:
        from dprl_flight.sim.world import MAX_COORDINATE as max_coordinate
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError(f"{source}: no triangles in the mesh")
    if len(faces) > MAX_TRIANGLES:
        raise MeshError(f"{source}: {len(faces)} triangles, beyond the limit of {MAX_TRIANGLES} (decimate the mesh)")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(f"{source}: vertices must have shape (V, 3), got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        i = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
        raise MeshError(f"{source}: vertex {i} is not finite: {vertices[i].tolist()}")
    big = np.abs(vertices).max(axis=1) > max_coordinate
    if big.any():
        i = int(np.flatnonzero(big)[0])
        raise MeshError(f"{source}: vertex {i} {vertices[i].tolist()} is beyond the limit of {max_coordinate:g} m in "
                        "magnitude (a mesh in metres, in the world's frame, is expected)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{source}: a face refers to a vertex beyond the {len(vertices)} vertices")


class MeshScene:
    """A triangle mesh in Open3D's RaycastingScene (Embree): batch depth renders, distances, closest points and an
    inside test (module docstring). Build it with `MeshScene.from_file(path)` or from arrays."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, name: str = "<memory>"):
        import warnings

        # Open3D loads its own TBB, older than numba wants: numba then says so once and uses its other threading
        # layers (omp / workqueue), as it does without Open3D; the warning is noise here
        warnings.filterwarnings("ignore", message="The TBB threading layer requires TBB")
        import open3d as o3d

        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        check_mesh(vertices, faces, name)
        self.name = name
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self.bounds = np.stack([vertices.min(axis=0), vertices.max(axis=0)])  # (2, 3) the bounding box
        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    @classmethod
    def from_trimesh(cls, mesh, name: str = "<memory>") -> "MeshScene":
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), name)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "MeshScene":
        return cls.from_trimesh(load_mesh(path), str(path))

    @property
    def num_triangles(self) -> int:
        return len(self.faces)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Hit parameter t (float32, shape of origins[..., 0]) of the first hit of each ray (origin + t * direction);
        inf where none. With camera.py's rays (forward component 1) t is the planar depth."""
        o = np.asarray(origins, dtype=np.float32)
        d = np.asarray(directions, dtype=np.float32)
        shape = np.broadcast_shapes(o.shape, d.shape)
        rays = np.empty(shape[:-1] + (6,), dtype=np.float32)
        rays[..., :3] = o
        rays[..., 3:] = d
        if rays.size == 0:
            return np.zeros(shape[:-1], dtype=np.float32)
        return self._scene.cast_rays(self._o3c.Tensor(rays.reshape(-1, 6)))["t_hit"].numpy().reshape(shape[:-1])

    def cast_array(self, rays: np.ndarray) -> np.ndarray:
        """cast for rays (..., 6) float32 [origin, direction] (camera_ray_array's layout): t (...) float32."""
        if rays.size == 0:
            return np.zeros(rays.shape[:-1], dtype=np.float32)
        t = self._scene.cast_rays(self._o3c.Tensor.from_numpy(np.ascontiguousarray(rays.reshape(-1, 6))))["t_hit"]
        return t.numpy().reshape(rays.shape[:-1])

    def render(self, poses: np.ndarray, cam: CameraConfig, attitude: np.ndarray | None = None,
               mount_pitch: np.ndarray | float | None = None, width: int | None = None,
               height: int | None = None) -> np.ndarray:
        """(N, H, W) float32 planar depth of the mesh alone (no ground) seen by N cameras at poses (N, 4), clipped to
        cam.max_range (no hit: max_range); attitude and mount_pitch as camera_rays."""
        rays = camera_ray_array(poses, cam, attitude, mount_pitch, width, height)
        t = self.cast_array(rays)
        return np.minimum(t, np.float32(cam.max_range), out=t)

    def level_profile(self, poses: np.ndarray, cam: CameraConfig, width: int | None = None) -> np.ndarray:
        """(N, W) float32: per image column the planar depth of the level ray at the camera height (the range
        profile of BatchCamera), clipped to max_range."""
        from dprl_flight.sim.camera import intrinsics

        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
        width = cam.width if width is None else width
        fx, _ = intrinsics(cam, width)  # fx depends on the width (and the HFOV) alone
        a = -(np.arange(width) + 0.5 - width / 2) / fx
        c, s = np.cos(poses[:, 3])[:, None], np.sin(poses[:, 3])[:, None]
        d = np.stack([c - s * a[None, :], s + c * a[None, :], np.zeros((len(poses), width))], axis=-1)
        o = np.broadcast_to(poses[:, None, :3], d.shape)
        return np.minimum(self.cast(o, d), np.float32(cam.max_range))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 unsigned distance from each point (N, 3) to the nearest triangle."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        if len(p) == 0:
            return np.zeros(0)
        return self._scene.compute_distance(self._o3c.Tensor(p)).numpy().astype(np.float64)

    def closest(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 the closest point of the mesh to each point (N, 3)."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        if len(p) == 0:
            return np.zeros((0, 3))
        return self._scene.compute_closest_points(self._o3c.Tensor(p))["points"].numpy().astype(np.float64)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the point lies inside a closed part of the mesh (Open3D's occupancy: the parity of the
        crossings of 3 rays, by vote). An open surface (a scan's terrain or facade) encloses nothing."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        if len(p) == 0:
            return np.zeros(0, dtype=bool)
        return self._scene.compute_occupancy(self._o3c.Tensor(p), nsamples=3).numpy() > 0.5


_SCENES: dict[tuple, MeshScene] = {}


def scene_for(path: str | os.PathLike) -> MeshScene:
    """The MeshScene of a mesh file, loaded once per process (keyed by the absolute path, its size and mtime), so
    that every drone's copy of a world shares one scene."""
    p = Path(path).resolve()
    try:
        st = p.stat()
        key = (str(p), st.st_size, st.st_mtime_ns)
    except OSError:
        key = (str(p), None, None)
    scene = _SCENES.get(key)
    if scene is None:
        scene = MeshScene.from_file(path)
        _SCENES[key] = scene
    return scene
