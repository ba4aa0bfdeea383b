"""Obstacle worlds: solids in a bounded flight area, their JSON files, and their generators.

A world file is one JSON object (docs/conventions.md, "World files"; the solid kinds in docs/worlds.md)::

    {"cylinders": [[x, y, radius, height], [x, y, radius, height, base], ...],
     "boxes": [[x, y, sx, sy, yaw_deg, z0, z1], ...],
     "ellipsoids": [[x, y, z, rx, ry, rz], ...],
     "bounds": {"x": [lo, hi], "y": [lo, hi], "z": [lo, hi]},
     "start": [x, y, z], "goal": [x, y, z] or null, "name": "optional"}

Cylinders are vertical, solid for z in [base, height] (base 0 when left out: standing on the ground, as they always
were); boxes are oriented (centre x, y; size sx, sy along their own axes, turned by yaw_deg counter-clockwise from
+x; solid for z in [z0, z1]); ellipsoids have axes along x, y, z (a sphere: rx = ry = rz). "boxes" and
"ellipsoids" are optional and written only when non-empty, so a cylinder world's file is unchanged.

Every number is finite and at most MAX_COORDINATE (1e6 m) in magnitude (radii, sizes and heights: positive and at
most that): a world is a flight area, and the bound keeps the geometry's squares and sums far from float overflow.
Every error is a WorldError whose message names the source (file path or "<memory>") and the entry.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from dprl_flight import jsontext
from dprl_flight.config import WorldConfig

__all__ = [
    "WorldError",
    "World",
    "world_from_dict",
    "world_to_dict",
    "load_world",
    "save_world",
    "validate_world",
    "sample_goal",
    "generate_world",
    "generate_worlds",
    "GENERATORS",
    "MAX_COORDINATE",
]

GENERATORS = ("paper", "random", "forest", "urban", "mixed")
"""World families: `paper` and `random` make ground-standing cylinders; `forest`, `urban` and `mixed` build
structures of every solid kind (docs/worlds.md, "Generators")."""
_STRUCTURE_GENERATORS = ("forest", "urban", "mixed")

_TOP_KEYS = ("name", "cylinders", "boxes", "ellipsoids", "mesh", "bounds", "start", "goal")
_AXES = ("x", "y", "z")
_CYL_FIELDS = ("x", "y", "radius", "height")
_CYL_FIELDS5 = _CYL_FIELDS + ("base",)
_BOX_FIELDS = ("x", "y", "sx", "sy", "yaw_deg", "z0", "z1")
_ELL_FIELDS = ("x", "y", "z", "rx", "ry", "rz")
_KINDS = ("cylinders", "boxes", "ellipsoids")  # the order of World.nearest_obstacle's solid index
# Candidates drawn per cylinder before giving up; the paper's forest fills ~25 % of its disc, so this is ample.
_BATCH = 128
_MAX_TRIES_PER_CYLINDER = 80 * _BATCH
_MAX_GOAL_TRIES = 1000
MESH_CLEARANCE = 1.0
"""The start and a fixed goal must lie at least this far (m) from a world's mesh (the default reward.crash_distance:
nearer, a drone would crash at once) and outside its closed parts."""
MAX_COORDINATE = 1e6
"""The largest magnitude (m) of any coordinate, bound, radius or height in a world: 1000 km is far beyond any flight
area, and squares of it (the distance computations) stay ~1e12, where 1e308 overflowed to inf with a warning."""


class WorldError(ValueError):
    """A world file, dict or generator request is wrong; the message names the source and the entry."""


@dataclass(eq=False)  # arrays make the generated __eq__ ambiguous; ours compares values exactly
class World:
    """Solids (module docstring), the flight-area box, the start and an optional fixed goal.

    cylinders (K, 4) [x, y, radius, height] with cylinder_base (K,) (the bottom's z, default 0: on the ground);
    boxes (B, 7) [x, y, sx, sy, yaw_deg, z0, z1]; ellipsoids (E, 6) [x, y, z, rx, ry, rz]. `cylinders` keeps its
    (K, 4) shape so that code reading only it still sees every cylinder (a raised one as if it stood on the
    ground: conservative for a map, wrong for a picture); `has_extra_solids` says whether anything beyond ground
    standing cylinders is there."""

    cylinders: np.ndarray
    bounds: np.ndarray
    start: np.ndarray
    goal: np.ndarray | None = None
    name: str = ""
    boxes: np.ndarray | None = None
    ellipsoids: np.ndarray | None = None
    cylinder_base: np.ndarray | None = None
    mesh: str | None = None
    """A triangle mesh file (a user's own site, dprl_flight/sim/mesh.py), an absolute path (a world file's relative
    "mesh" is resolved against the file's folder); its MeshScene is loaded lazily (`mesh_scene`), once per
    process, and only the path is written to JSON."""

    def __post_init__(self) -> None:
        # Copies, so a World never aliases the caller's (or another World's) arrays.
        self.cylinders = np.array(self.cylinders, dtype=np.float64)
        if self.cylinders.size == 0:
            self.cylinders = self.cylinders.reshape(0, 4)
        self.boxes = _rows(self.boxes, len(_BOX_FIELDS))
        self.ellipsoids = _rows(self.ellipsoids, len(_ELL_FIELDS))
        if self.cylinder_base is None:
            self.cylinder_base = np.zeros(len(self.cylinders) if self.cylinders.ndim == 2 else 0)
        else:
            self.cylinder_base = np.array(self.cylinder_base, dtype=np.float64)
        self.bounds = np.array(self.bounds, dtype=np.float64)
        self.start = np.array(self.start, dtype=np.float64)
        if self.goal is not None:
            self.goal = np.array(self.goal, dtype=np.float64)

    @property
    def mesh_scene(self):
        """The MeshScene of `mesh` (None without one), loaded on first use and shared by every World naming the same
        file (mesh.scene_for)."""
        if self.mesh is None:
            return None
        from dprl_flight.sim.mesh import scene_for

        return scene_for(self.mesh)

    @property
    def has_extra_solids(self) -> bool:
        """True when the world holds boxes, ellipsoids or a cylinder above the ground (base > 0)."""
        return bool(len(self.boxes) or len(self.ellipsoids) or np.any(np.asarray(self.cylinder_base) != 0.0))

    def solid_name(self, index: int) -> str:
        """The entry ("cylinders[3]", "boxes[0]", ...) of a nearest_obstacle index (kinds in that order)."""
        index = int(index)
        for kind in _KINDS:
            n = len(getattr(self, kind))
            if index < n:
                return f"{kind}[{index}]"
            index -= n
        if index == 0 and self.mesh is not None:
            return "mesh"
        raise IndexError(f"solid index beyond the world's {self.num_solids} solids")

    @property
    def num_solids(self) -> int:
        return sum(len(getattr(self, kind)) for kind in _KINDS)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, World):
            return NotImplemented
        if (self.goal is None) != (other.goal is None):
            return False
        return (
            self.name == other.name
            and self.mesh == other.mesh
            and np.array_equal(self.cylinders, other.cylinders)
            and np.array_equal(self.cylinder_base, other.cylinder_base)
            and np.array_equal(self.boxes, other.boxes)
            and np.array_equal(self.ellipsoids, other.ellipsoids)
            and np.array_equal(self.bounds, other.bounds)
            and np.array_equal(self.start, other.start)
            and (self.goal is None or np.array_equal(self.goal, other.goal))
        )

    __hash__ = None  # mutable arrays

    def nearest_obstacle(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) from each point (N, 3) to the nearest solid (0 inside one), and its index (N,); -1/inf if
        none. The index counts the cylinders, then the boxes, then the ellipsoids (`solid_name` names it); in a
        cylinder-only world it is the cylinder's row, as it always was. Every distance is the exact Euclidean one
        (the ellipsoid's by bisection on its closest-point equation, to ~1e-9 m). A world with a mesh has one more
        index, num_solids ("mesh"): the unsigned distance to its nearest triangle (float32, ~1e-6 relative)."""
        pts = _as_points(points)
        n = pts.shape[0]
        if self.num_solids == 0 and self.mesh is None:
            return np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
        parts = []
        if len(self.cylinders):
            base = np.asarray(self.cylinder_base, dtype=np.float64)
            parts.append(_solid_distance(pts, self.cylinders) if not np.any(base != 0.0)
                         else _solid_distance(pts, self.cylinders, base))
        if len(self.boxes):
            parts.append(_box_distance(pts, self.boxes))
        if len(self.ellipsoids):
            parts.append(_ellipsoid_distance(pts, self.ellipsoids))
        if self.mesh is not None:  # the mesh's unsigned distance, index num_solids ("mesh")
            parts.append(self.mesh_scene.distance(pts)[:, None])
        dist = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)  # (N, solids)
        index = np.argmin(dist, axis=1)
        return dist[np.arange(n), index], index.astype(np.int64)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Bool (N,): each point (N, 3) lies inside the bounds box, boundary included (the flight area; whether a
        point is inside a solid is nearest_obstacle's distance <= 0)."""
        pts = _as_points(points)
        return np.all((pts >= self.bounds[:, 0]) & (pts <= self.bounds[:, 1]), axis=1)


def _as_points(points: Any) -> np.ndarray:
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {np.shape(points)}")
    return pts


def _rows(value: Any, width: int) -> np.ndarray:
    """A (M, width) float64 copy of `value` (None or empty: (0, width)); another shape is kept for validate_world
    to name."""
    if value is None:
        return np.zeros((0, width))
    out = np.array(value, dtype=np.float64)
    return out.reshape(0, width) if out.size == 0 else out


def _solid_distance(pts: np.ndarray, cyl: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """(N, K) Euclidean distance from points to the finite solid cylinders [x, y, r, h], solid for z in [base, h]
    (base None: on the ground, z in [0, h], computed as it always was)."""
    dxy = np.hypot(pts[:, None, 0] - cyl[None, :, 0], pts[:, None, 1] - cyl[None, :, 1])
    radial = np.maximum(dxy - cyl[None, :, 2], 0.0)
    z = pts[:, None, 2]
    above = np.maximum(z - cyl[None, :, 3], 0.0)
    if base is None:
        below = np.maximum(-z, 0.0)  # the solid is z in [0, h]; the ground itself is not an obstacle here
    else:
        below = np.maximum(base[None, :] - z, 0.0)
    return np.sqrt(radial**2 + above**2 + below**2)


def _box_distance(pts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, B) exact Euclidean distance from points to the solid oriented boxes [x, y, sx, sy, yaw_deg, z0, z1]."""
    yaw = np.radians(boxes[:, 4])
    c, s = np.cos(yaw), np.sin(yaw)
    dx = pts[:, None, 0] - boxes[None, :, 0]
    dy = pts[:, None, 1] - boxes[None, :, 1]
    lx = c * dx + s * dy  # the point in the box's own axes
    ly = -s * dx + c * dy
    qx = np.maximum(np.abs(lx) - 0.5 * boxes[None, :, 2], 0.0)
    qy = np.maximum(np.abs(ly) - 0.5 * boxes[None, :, 3], 0.0)
    z = pts[:, None, 2]
    qz = np.maximum(boxes[None, :, 5] - z, 0.0) + np.maximum(z - boxes[None, :, 6], 0.0)
    return np.sqrt(qx**2 + qy**2 + qz**2)


def _ellipsoid_distance(pts: np.ndarray, ell: np.ndarray, iterations: int = 80) -> np.ndarray:
    """(N, E) Euclidean distance from points to the solid axis-aligned ellipsoids [x, y, z, rx, ry, rz].

    Outside, the closest surface point is x_i = r_i^2 y_i / (t + r_i^2) (y: the point relative to the centre)
    with the one root t > 0 of F(t) = sum (r_i y_i / (t + r_i^2))^2 - 1, which decreases monotonically from
    F(0) > 0 to F(r_max |y|) <= 0: bisection on that bracket converges to float precision (Eberly, "Distance from a
    point to an ellipse, an ellipsoid, or a hyperellipsoid"). Inside (F(0) <= 0): 0."""
    y = np.abs(pts[:, None, :] - ell[None, :, :3])  # (N, E, 3); the distance is symmetric in each axis
    r = np.broadcast_to(ell[None, :, 3:6], y.shape)
    r2 = r * r
    outside = np.sum((y / r) ** 2, axis=2) > 1.0
    lo = np.zeros(y.shape[:2])
    hi = np.max(r, axis=2) * np.linalg.norm(y, axis=2)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        f = np.sum((r * y / (mid[..., None] + r2)) ** 2, axis=2) - 1.0
        pos = f > 0.0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
    t = 0.5 * (lo + hi)
    closest = r2 * y / (t[..., None] + r2)
    return np.where(outside, np.linalg.norm(y - closest, axis=2), 0.0)


# ------------------------------------------------------------------------------------------ validation


def _fail(source: str, entry: str, msg: str) -> WorldError:
    return WorldError(f"{source}: {entry}: {msg}")


def _number(value: Any, source: str, entry: str) -> float:
    # bool is an int subclass in Python; `true` as a coordinate is always a mistake.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(source, entry, f"expected a number, got {value!r}")
    try:
        out = float(value)
    except OverflowError:  # a JSON integer with hundreds of digits
        out = math.inf
    if not math.isfinite(out):
        raise _fail(source, entry, f"expected a finite number, got {_short(value)}")
    if abs(out) > MAX_COORDINATE:
        raise _fail(source, entry, f"{out:g} m is beyond the limit of {MAX_COORDINATE:g} m in magnitude")
    return out


def _short(value: Any) -> str:
    # an integer of thousands of digits would make the one-line error thousands of characters long
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:20]}...({len(text)} characters)"


def _vector(value: Any, n: int, source: str, entry: str, what: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise _fail(source, entry, f"expected {what} ({n} numbers), got {value!r}")
    return [_number(v, source, f"{entry}[{i}]") for i, v in enumerate(value)]


def world_from_dict(data: dict, source: str = "<memory>", base_dir: str | os.PathLike | None = None) -> World:
    """Build and validate a World from the JSON form; errors name `source` and the entry. A relative "mesh" path is
    resolved against `base_dir` (load_world: the world file's folder; default the working directory)."""
    if not isinstance(data, dict):
        raise WorldError(f"{source}: the top level must be an object, got {type(data).__name__}")
    for key in data:
        if key not in _TOP_KEYS:
            raise _fail(source, str(key), f"unknown key (known: {', '.join(_TOP_KEYS)})")

    name = data.get("name", "")
    if not isinstance(name, str):
        raise _fail(source, "name", f"expected a string, got {name!r}")

    raw_cyl = data.get("cylinders", [])
    if not isinstance(raw_cyl, list):
        raise _fail(source, "cylinders", f"expected a list of [x, y, radius, height], got {raw_cyl!r}")
    rows, bases = [], []
    for i, row in enumerate(raw_cyl):
        entry = f"cylinders[{i}]"
        if not isinstance(row, (list, tuple)) or len(row) not in (4, 5):
            raise _fail(source, entry, f"expected [x, y, radius, height] or [x, y, radius, height, base], got {row!r}")
        values = [_number(v, source, f"{entry}.{f}") for f, v in zip(_CYL_FIELDS5, row)]
        rows.append(values[:4])
        bases.append(values[4] if len(values) == 5 else 0.0)
    boxes = _kind_rows(data, "boxes", _BOX_FIELDS, source)
    ellipsoids = _kind_rows(data, "ellipsoids", _ELL_FIELDS, source)
    mesh = data.get("mesh")
    if mesh is not None:
        if not isinstance(mesh, str) or not mesh.strip():
            raise _fail(source, "mesh", f"expected the path of a mesh file (OBJ, PLY, STL, glTF), got {_short(mesh)}")
        mesh = os.path.abspath((Path(base_dir) if base_dir is not None else Path.cwd()) / Path(mesh).expanduser())

    if "bounds" not in data:
        raise _fail(source, "bounds", 'missing (expected {"x": [lo, hi], "y": [lo, hi], "z": [lo, hi]})')
    raw_b = data["bounds"]
    if not isinstance(raw_b, dict):
        raise _fail(source, "bounds", f'expected {{"x": [lo, hi], "y": [lo, hi], "z": [lo, hi]}}, got {raw_b!r}')
    for key in raw_b:
        if key not in _AXES:
            raise _fail(source, f"bounds.{key}", "unknown axis (known: x, y, z)")
    bounds = []
    for axis in _AXES:
        if axis not in raw_b:
            raise _fail(source, f"bounds.{axis}", "missing")
        bounds.append(_vector(raw_b[axis], 2, source, f"bounds.{axis}", "[lo, hi]"))

    if "start" not in data:
        raise _fail(source, "start", "missing (expected [x, y, z])")
    start = _vector(data["start"], 3, source, "start", "[x, y, z]")
    goal = data.get("goal")
    if goal is not None:
        goal = _vector(goal, 3, source, "goal", "[x, y, z] or null")

    world = World(
        cylinders=np.array(rows, dtype=np.float64).reshape(-1, 4),
        bounds=np.array(bounds),
        start=np.array(start),
        goal=None if goal is None else np.array(goal),
        name=name,
        boxes=boxes,
        ellipsoids=ellipsoids,
        cylinder_base=np.array(bases, dtype=np.float64),
        mesh=mesh,
    )
    return validate_world(world, source)


def _kind_rows(data: dict, kind: str, fields: tuple[str, ...], source: str) -> np.ndarray:
    """The optional list `kind` of rows of len(fields) numbers, each named in an error."""
    form = "[" + ", ".join(fields) + "]"
    raw = data.get(kind, [])
    if not isinstance(raw, list):
        raise _fail(source, kind, f"expected a list of {form}, got {_short(raw)}")
    rows = []
    for i, row in enumerate(raw):
        entry = f"{kind}[{i}]"
        if not isinstance(row, (list, tuple)) or len(row) != len(fields):
            raise _fail(source, entry, f"expected {form}, got {_short(row)}")
        rows.append([_number(v, source, f"{entry}.{f}") for f, v in zip(fields, row)])
    return np.array(rows, dtype=np.float64).reshape(-1, len(fields))


def _check_rows(arr: Any, kind: str, fields: tuple[str, ...], source: str) -> np.ndarray:
    """Shape (M, len(fields)), every value finite and within MAX_COORDINATE; errors name kind[i] and the field."""
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.shape[1] != len(fields):
        raise _fail(source, kind, f"expected shape (K, {len(fields)}), got {arr.shape}")
    for j, field in enumerate(fields):
        bad = np.flatnonzero(~np.isfinite(arr[:, j]))
        if bad.size:
            i = int(bad[0])
            raise _fail(source, f"{kind}[{i}]", f"{field} must be finite, got {arr[i, j]!r}")
        bad = np.flatnonzero(np.abs(arr[:, j]) > MAX_COORDINATE)
        if bad.size:
            i = int(bad[0])
            raise _fail(source, f"{kind}[{i}]", f"{field} {float(arr[i, j]):g} m is beyond the limit of "
                                                f"{MAX_COORDINATE:g} m in magnitude")
    return arr


def _check_positive(arr: np.ndarray, kind: str, fields: tuple[str, ...], names: tuple[str, ...], source: str) -> None:
    for name in names:
        j = fields.index(name)
        bad = np.flatnonzero(arr[:, j] <= 0)
        if bad.size:
            i = int(bad[0])
            raise _fail(source, f"{kind}[{i}]", f"{name} must be > 0, got {float(arr[i, j])!r}")


def validate_world(world: World, source: str = "<memory>") -> World:
    """Check shapes, finiteness, magnitudes (MAX_COORDINATE) and geometry; return `world` unchanged or raise
    WorldError."""
    cyl = _check_rows(world.cylinders, "cylinders", _CYL_FIELDS, source)
    _check_positive(cyl, "cylinders", _CYL_FIELDS, ("radius", "height"), source)
    base = np.asarray(world.cylinder_base)
    if base.shape != (len(cyl),):
        raise _fail(source, "cylinder_base", f"expected shape ({len(cyl)},) (one per cylinder), got {base.shape}")
    _check_rows(base[:, None], "cylinders", ("base",), source)
    bad = np.flatnonzero((base < 0.0) | (base >= cyl[:, 3]))
    if bad.size:
        i = int(bad[0])
        raise _fail(source, f"cylinders[{i}]", f"base must be in [0, height) (the bottom below the top), got base "
                                               f"{float(base[i])!r} with height {float(cyl[i, 3])!r}")
    boxes = _check_rows(world.boxes, "boxes", _BOX_FIELDS, source)
    _check_positive(boxes, "boxes", _BOX_FIELDS, ("sx", "sy"), source)
    bad = np.flatnonzero(boxes[:, 5] >= boxes[:, 6])
    if bad.size:
        i = int(bad[0])
        raise _fail(source, f"boxes[{i}]", f"need z0 < z1, got [{float(boxes[i, 5])!r}, {float(boxes[i, 6])!r}]")
    ell = _check_rows(world.ellipsoids, "ellipsoids", _ELL_FIELDS, source)
    _check_positive(ell, "ellipsoids", _ELL_FIELDS, ("rx", "ry", "rz"), source)
    scene = None
    if world.mesh is not None:
        if not isinstance(world.mesh, str):
            raise _fail(source, "mesh", f"expected a path string, got {_short(world.mesh)}")
        from dprl_flight.sim.mesh import MeshError

        try:
            scene = world.mesh_scene
        except MeshError as exc:
            raise _fail(source, "mesh", str(exc)) from None

    b = np.asarray(world.bounds)
    if b.shape != (3, 2):
        raise _fail(source, "bounds", f"expected shape (3, 2), got {b.shape}")
    for k, axis in enumerate(_AXES):
        lo, hi = float(b[k, 0]), float(b[k, 1])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise _fail(source, f"bounds.{axis}", f"must be finite, got [{lo!r}, {hi!r}]")
        if max(abs(lo), abs(hi)) > MAX_COORDINATE:
            raise _fail(source, f"bounds.{axis}", f"[{lo:g}, {hi:g}] m is beyond the limit of {MAX_COORDINATE:g} m "
                                                  "in magnitude")
        if lo >= hi:
            raise _fail(source, f"bounds.{axis}", f"need lo < hi, got [{lo!r}, {hi!r}]")

    for entry, point in (("start", world.start), ("goal", world.goal)):
        if point is None:
            if entry == "start":
                raise _fail(source, "start", "missing")
            continue
        p = np.asarray(point)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise _fail(source, entry, f"expected 3 finite numbers [x, y, z], got {p.tolist()!r}")
        if np.any(np.abs(p) > MAX_COORDINATE):
            raise _fail(source, entry, f"{p.tolist()} m is beyond the limit of {MAX_COORDINATE:g} m in magnitude")
        if not world.contains(p)[0]:
            raise _fail(source, entry, f"{p.tolist()} lies outside the bounds {b.tolist()}")
        if scene is not None:
            if scene.inside(p[None])[0]:
                raise _fail(source, entry, f"{p.tolist()} lies inside the mesh {world.mesh}")
            dm = float(scene.distance(p[None])[0])
            if dm < MESH_CLEARANCE:
                raise _fail(source, entry, f"{p.tolist()} is {dm:.2f} m from the mesh {world.mesh} (at least "
                                           f"{MESH_CLEARANCE:g} m needed: a drone there would crash at once)")
        dist, idx = world.nearest_obstacle(p)
        if dist[0] <= 0 and int(idx[0]) < world.num_solids:
            name = world.solid_name(int(idx[0]))
            kind, i = name.split("[")[0], int(name.split("[")[1][:-1])
            row = getattr(world, kind)[i].tolist()
            if kind == "cylinders" and base[i] != 0.0:
                row = row + [float(base[i])]
            raise _fail(source, entry, f"{p.tolist()} lies inside {name} {row}")
    if not isinstance(world.name, str):
        raise _fail(source, "name", f"expected a string, got {world.name!r}")
    return world


# -------------------------------------------------------------------------------------------- file I/O


def world_to_dict(world: World) -> dict:
    """The JSON form of a world file (docs/conventions.md; plain lists and floats); "name" only when set."""
    out: dict[str, Any] = {}
    if world.name:
        out["name"] = world.name
    base = np.asarray(world.cylinder_base, dtype=np.float64).reshape(-1)
    out["cylinders"] = [[float(v) for v in row] + ([float(b)] if b != 0.0 else [])
                        for row, b in zip(np.asarray(world.cylinders).reshape(-1, 4), base)]
    for kind, width in (("boxes", len(_BOX_FIELDS)), ("ellipsoids", len(_ELL_FIELDS))):
        rows = np.asarray(getattr(world, kind)).reshape(-1, width)
        if len(rows):  # written only when present: a cylinder world's file is what it always was
            out[kind] = [[float(v) for v in row] for row in rows]
    if world.mesh is not None:
        out["mesh"] = str(world.mesh)
    out["bounds"] = {axis: [float(v) for v in row] for axis, row in zip(_AXES, np.asarray(world.bounds))}
    out["start"] = [float(v) for v in world.start]
    out["goal"] = None if world.goal is None else [float(v) for v in world.goal]
    return out


def _dumps(data: dict) -> str:
    # One cylinder per line: readable and diffable, where indent=2 would spend 6 lines per cylinder.
    # allow_nan=False: a non-finite number must fail here, before any file is touched.
    def dump(v: Any) -> str:
        return json.dumps(v, allow_nan=False)

    parts = []
    for key, value in data.items():
        if key in _KINDS and value:
            rows = ",\n".join("    " + dump(row) for row in value)
            parts.append(f'  {dump(key)}: [\n{rows}\n  ]')
        elif key == "bounds":
            axes = ",\n".join(f"    {dump(a)}: {dump(v)}" for a, v in value.items())
            parts.append(f'  "bounds": {{\n{axes}\n  }}')
        else:
            parts.append(f"  {dump(key)}: {dump(value)}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def load_world(path: str | os.PathLike) -> World:
    """Read and validate a JSON world file; the name defaults to the file stem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise WorldError(f"{path}: no such world file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise WorldError(f"{path}: cannot read ({exc})") from None
    try:
        data = jsontext.loads(text)  # a file nested 100 000 deep is a decode error, not a RecursionError
    except ValueError as exc:  # JSONDecodeError, and an integer beyond Python's 4300-digit conversion limit
        raise WorldError(f"{path}: not valid JSON: {exc}") from None
    world = world_from_dict(data, source=str(path), base_dir=path.parent)
    if not world.name:
        world.name = path.stem
    return world


def save_world(world: World, path: str | os.PathLike) -> Path:
    """Validate, then write pretty JSON atomically (temp file + os.replace); returns the path."""
    path = Path(path)
    validate_world(world, source=str(path))
    text = _dumps(world_to_dict(world))  # serialise fully before touching the filesystem
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; give it the mode a plain open() would (or the replaced file's).
        os.chmod(tmp, path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_umask())
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ------------------------------------------------------------------------------------------ sampling


def sample_goal(
    world: World, rng: np.random.Generator, circle_radius: float, height: float, clearance: float = 0.0
) -> np.ndarray:
    """world.goal if fixed, else a point on the circle of `circle_radius` around the origin at a uniform bearing.

    Bearings whose goal lies within `clearance` of a cylinder (by default: inside one) are redrawn, since the
    "random" family may put cylinders on the circle; in the paper's world the circle is free and one draw is used.
    """
    if world.goal is not None:
        return world.goal.copy()
    for _ in range(_MAX_GOAL_TRIES):
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        goal = np.array([circle_radius * math.cos(bearing), circle_radius * math.sin(bearing), float(height)])
        if world.nearest_obstacle(goal)[0][0] > clearance:
            return goal
    raise WorldError(
        f"{world.name or '<memory>'}: goal: no free point on the {circle_radius} m circle at height {height} "
        f"(clearance {clearance}) after {_MAX_GOAL_TRIES} bearings"
    )


def generate_world(generator: str, seed: int, cfg: WorldConfig) -> World:
    """A seeded world, goal None: "paper" (cylinder centres in a disc), "random" (cylinder centres in a square), or
    the structure families "forest", "urban" and "mixed" (every solid kind; `_generate_structures`)."""
    if generator not in GENERATORS:
        raise WorldError(f"generator: unknown {generator!r} (choices: {', '.join(GENERATORS)})")
    name = f"{generator}-seed{seed}"
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise _fail(name, "seed", f"expected an integer >= 0, got {seed!r}")
    n = cfg.num_obstacles
    if n < 0:
        raise _fail(name, "num_obstacles", f"must be >= 0, got {n}")
    for key, (lo, hi) in (("radius", cfg.radius), ("height", cfg.height)):
        if not 0 < lo <= hi:
            raise _fail(name, key, f"need 0 < min <= max, got ({lo}, {hi})")

    if getattr(cfg, "mesh", None):  # world.mesh: the user's site joins the generated solids
        world = _generate(generator, seed, cfg, name, n)
        world.mesh = str(Path(cfg.mesh).expanduser().resolve())
        return validate_world(world, source=name)
    return _generate(generator, seed, cfg, name, n)


def _generate(generator: str, seed: int, cfg: WorldConfig, name: str, n: int) -> World:
    if generator in _STRUCTURE_GENERATORS:
        return _generate_structures(generator, seed, cfg, name)

    rng = np.random.default_rng(seed)
    a = float(cfg.area_radius)
    start = np.asarray(cfg.start, dtype=np.float64)
    placed = np.empty((0, 4))
    for i in range(n):
        for _ in range(_MAX_TRIES_PER_CYLINDER // _BATCH):
            if generator == "paper":
                # sqrt of a uniform radius: uniform density over the disc's area, not crowded at the centre.
                rho = a * np.sqrt(rng.uniform(0.0, 1.0, _BATCH))
                phi = rng.uniform(0.0, 2.0 * math.pi, _BATCH)
                xy = np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=1)
            else:
                xy = rng.uniform(-a, a, (_BATCH, 2))
            r = rng.uniform(cfg.radius[0], cfg.radius[1], _BATCH)
            h = rng.uniform(cfg.height[0], cfg.height[1], _BATCH)
            cand = np.column_stack([xy, r, h])
            ok = _solid_distance(start[None, :], cand)[0] >= cfg.start_keepout
            if len(placed):
                centre = np.hypot(cand[:, None, 0] - placed[None, :, 0], cand[:, None, 1] - placed[None, :, 1])
                gap = centre - cand[:, None, 2] - placed[None, :, 2]
                ok &= np.all(gap >= cfg.min_spacing, axis=1)
            good = np.flatnonzero(ok)
            if good.size:
                placed = np.vstack([placed, cand[good[0]]])
                break
        else:
            raise WorldError(
                f"{name}: could place only {i} of {n} cylinders: no free spot for cylinders[{i}] after "
                f"{_MAX_TRIES_PER_CYLINDER} tries (area_radius={a}, min_spacing={cfg.min_spacing}, "
                f"start_keepout={cfg.start_keepout}, radius={cfg.radius})"
            )
    world = World(
        cylinders=placed,
        bounds=np.array([cfg.bounds_x, cfg.bounds_y, cfg.bounds_z], dtype=np.float64),
        start=start,
        goal=None,
        name=name,
    )
    return validate_world(world, source=name)


# ------------------------------------------------------------------------------- structure generators
#
# forest, urban and mixed place whole structures (a tree: trunk, crown and maybe a branch; a wall with its openings;
# a bridge: pillars and deck) with the paper's rules applied to each structure's footprint: the footprint is covered
# by discs (a cylinder or an ellipsoid: its own circle; a box: discs along its long axis that together contain it),
# every disc lies inside the `area_radius` disc (so the goal circle, `goal_circle_radius` > `area_radius`, stays
# clear), no disc comes within `start_keepout` of the start (horizontally, so the 3-D distance is at least that), and
# the discs of two structures keep `min_spacing` between them. The covering over-estimates a box's footprint, so the
# real gaps are at least `min_spacing`. Inside one structure the flyable gaps (a wall's openings, the space under a
# bridge) are at least max(3 m, min_spacing) wide.

_MAX_TRIES_PER_STRUCTURE = 4000
_URBAN = ("bridge", "building", "wall", "pole")  # the order structures are placed in: the largest first
_MIXED = ("bridge", "building", "wall", "tree", "cylinder", "pole")
_PLACE_ORDER = {kind: i for i, kind in enumerate(("bridge", "building", "wall", "tree", "cylinder", "pole", "bush"))}


class _Parts:
    """The solids of one structure, in world coordinates, and the discs (x, y, r) covering its footprint."""

    def __init__(self) -> None:
        self.cylinders: list[list[float]] = []
        self.bases: list[float] = []
        self.boxes: list[list[float]] = []
        self.ellipsoids: list[list[float]] = []
        self.discs: list[list[float]] = []

    def cylinder(self, x: float, y: float, r: float, top: float, base: float = 0.0) -> None:
        self.cylinders.append([x, y, r, top])
        self.bases.append(base)
        self.discs.append([x, y, r])

    def box(self, x: float, y: float, sx: float, sy: float, yaw: float, z0: float, z1: float) -> None:
        """yaw in radians here (stored in degrees, as in the file)."""
        self.boxes.append([x, y, sx, sy, math.degrees(yaw), z0, z1])
        along = (math.cos(yaw), math.sin(yaw)) if sx >= sy else (-math.sin(yaw), math.cos(yaw))
        long, short = max(sx, sy), min(sx, sy)
        n = max(1, math.ceil(long / max(short, 1.0)))
        radius = math.hypot(0.5 * short, 0.5 * long / n)  # the half-diagonal of each of the n pieces
        for k in range(n):
            u = -0.5 * long + (k + 0.5) * long / n
            self.discs.append([x + u * along[0], y + u * along[1], radius])

    def ellipsoid(self, x: float, y: float, z: float, rx: float, ry: float, rz: float) -> None:
        self.ellipsoids.append([x, y, z, rx, ry, rz])
        self.discs.append([x, y, max(rx, ry)])


@dataclass
class _Site:
    """What the structure builders need to know of the world: heights scale with the flight ceiling."""

    rng: np.random.Generator
    cfg: WorldConfig
    ceiling: float  # bounds_z's top
    flight: float  # the height the task flies at (the start's and the goals')
    opening: float  # the narrowest flyable gap inside a structure

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))


def _at(cx: float, cy: float, theta: float, u: float, v: float = 0.0) -> tuple[float, float]:
    """The world (x, y) of the point (u, v) in a structure's frame (centre cx, cy; turned by theta)."""
    c, s = math.cos(theta), math.sin(theta)
    return cx + c * u - s * v, cy + s * u + c * v


def _tree(site: _Site, cx: float, cy: float, branch: str | None) -> _Parts:
    """A trunk of varied radius and height, an ellipsoid crown around its top and, for some, one low branch: a thin
    horizontal box from the trunk, or a short raised cylinder hanging beside it ("box" / "cyl"; None: drawn)."""
    p = _Parts()
    r = site.u(0.25, 0.8)
    top = site.u(0.5, 1.0) * site.ceiling
    rz = site.u(0.1, 0.2) * site.ceiling
    rx, ry = site.u(1.5, 3.0), site.u(1.5, 3.0)
    zc = top - 0.5 * rz
    p.cylinder(cx, cy, r, top)
    p.ellipsoid(cx, cy, zc, rx, ry, rz)
    if branch is None:
        draw = site.u(0.0, 1.0)
        branch = "box" if draw < 0.25 else "cyl" if draw < 0.5 else ""
    lo = min(1.5, 0.1 * site.ceiling)
    hi = max(lo + 0.5, zc - rz - 0.5)  # below the crown
    phi = site.u(0.0, 2.0 * math.pi)
    if branch == "box":
        length, thick = site.u(1.5, 3.0), site.u(0.15, 0.3)
        z0 = site.u(lo, hi)
        x, y = _at(cx, cy, phi, r + 0.5 * length - 0.1)  # 0.1 m into the trunk
        p.box(x, y, length, thick, phi, z0, z0 + thick)
    elif branch == "cyl":
        rb, base = site.u(0.1, 0.25), site.u(lo, hi)
        x, y = _at(cx, cy, phi, r + site.u(0.6, 1.5))
        p.cylinder(x, y, rb, base + site.u(1.0, 2.5), base)
    return p


def _bush(site: _Site, cx: float, cy: float, _: str | None = None) -> _Parts:
    """Undergrowth: a small ellipsoid (a third of them spheres) sunk partly into the ground."""
    p = _Parts()
    r = site.u(0.5, 1.5)
    if site.u(0.0, 1.0) < 1.0 / 3.0:
        rx = ry = rz = 0.8 * r
    else:
        rx, ry, rz = r * site.u(0.8, 1.2), r * site.u(0.8, 1.2), site.u(0.4, 1.0)
    p.ellipsoid(cx, cy, site.u(0.2, 0.6) * rz, rx, ry, rz)
    return p


def _building(site: _Site, cx: float, cy: float, _: str | None = None) -> _Parts:
    """A box of 4-10 m by 4-10 m at any yaw, 0.4-1.3 times the ceiling tall (some cannot be flown over)."""
    p = _Parts()
    p.box(cx, cy, site.u(4.0, 10.0), site.u(4.0, 10.0), site.u(0.0, math.pi), 0.0, site.u(0.4, 1.3) * site.ceiling)
    return p


def _wall(site: _Site, cx: float, cy: float, _: str | None = None) -> _Parts:
    """A thin wall 10-20 m long, 0.2-0.6 times the ceiling tall, with one or two openings: box segments with gaps
    of at least `opening`; half the openings of a wall taller than the flight height have a lintel (a raised box
    from 1-3 m above the flight height up to the wall's top): a doorway to fly through."""
    p = _Parts()
    theta = site.u(0.0, math.pi)
    length, thick, top = site.u(10.0, 20.0), site.u(0.2, 0.4), site.u(0.2, 0.6) * site.ceiling
    k = 1 if site.u(0.0, 1.0) < 0.5 else 2
    gaps = [site.u(site.opening, site.opening + 1.5) for _ in range(k)]
    length = max(length, sum(gaps) + (k + 1) * 1.0)
    pieces = 1.0 + (length - sum(gaps) - (k + 1) * 1.0) * site.rng.dirichlet(np.ones(k + 1))
    u = -0.5 * length
    for j, piece in enumerate(pieces):
        x, y = _at(cx, cy, theta, u + 0.5 * piece)
        p.box(x, y, float(piece), thick, theta, 0.0, top)
        u += float(piece)
        if j < k:
            door = site.u(site.flight + 1.0, site.flight + 3.0)
            if site.u(0.0, 1.0) < 0.5 and top > door + 0.5:
                x, y = _at(cx, cy, theta, u + 0.5 * gaps[j])
                p.box(x, y, gaps[j], thick, theta, door, top)
            u += gaps[j]
    return p


def _pole(site: _Site, cx: float, cy: float, _: str | None = None) -> _Parts:
    """A thin cylinder (radius 0.1-0.3 m), 0.4-0.8 times the ceiling tall."""
    p = _Parts()
    p.cylinder(cx, cy, site.u(0.1, 0.3), site.u(0.4, 0.8) * site.ceiling)
    return p


def _bridge(site: _Site, cx: float, cy: float, _: str | None = None) -> _Parts:
    """Something to fly under, its underside 1.5-4 m above the flight height (below the ceiling): half of them a
    bridge (a raised deck box 3-5 m wide on two box pillars), half a gantry (a raised box beam on two poles); the
    span between the supports is 8-14 m."""
    p = _Parts()
    theta = site.u(0.0, math.pi)
    span = site.u(max(8.0, site.opening), max(14.0, site.opening + 6.0))
    under = min(site.u(site.flight + 1.5, site.flight + 4.0), site.ceiling - 1.0)
    thick = site.u(0.6, 1.0)
    if site.u(0.0, 1.0) < 0.5:
        width, pier = site.u(3.0, 5.0), site.u(0.8, 1.5)
        p.box(cx, cy, span + 2.0 * pier, width, theta, under, under + thick)
        for side in (-1.0, 1.0):
            x, y = _at(cx, cy, theta, side * 0.5 * (span + pier))
            p.box(x, y, pier, width, theta, 0.0, under)
    else:
        r = site.u(0.15, 0.3)
        for side in (-1.0, 1.0):
            x, y = _at(cx, cy, theta, side * (0.5 * span + r))
            p.cylinder(x, y, r, under + thick)
        p.box(cx, cy, span + 4.0 * r, site.u(0.3, 0.6), theta, under, under + thick)
    return p


def _cylinder(site: _Site, cx: float, cy: float, _: str | None = None) -> _Parts:
    """The paper's obstacle: a cylinder of the config's radius and height ranges, on the ground."""
    p = _Parts()
    cfg = site.cfg
    p.cylinder(cx, cy, site.u(cfg.radius[0], cfg.radius[1]), site.u(cfg.height[0], cfg.height[1]))
    return p


_BUILDERS = {"tree": _tree, "bush": _bush, "building": _building, "wall": _wall, "pole": _pole, "bridge": _bridge,
             "cylinder": _cylinder}


def _structure_plan(generator: str, n: int, rng: np.random.Generator) -> list[tuple[str, str | None]]:
    """The structures to place, (kind, option), largest kinds first. `num_obstacles` counts the trees (forest) or
    the structures (urban, mixed); the undergrowth comes on top (a third as many bushes in forest, a sixth in mixed).
    The first structures are one of each kind the generator promises (so every world with enough of them holds
    each solid kind), the rest drawn."""
    if generator == "forest":
        plan = [("tree", "cyl"), ("tree", "box")][:n] + [("tree", None)] * max(0, n - 2)
        return plan + [("bush", None)] * (n // 3)
    kinds, weights = (_URBAN, (0.1, 0.35, 0.25, 0.3)) if generator == "urban" else \
        (_MIXED, (0.05, 0.15, 0.1, 0.3, 0.25, 0.15))
    chosen = list(kinds[:n]) + [str(k) for k in rng.choice(kinds, size=max(0, n - len(kinds)), p=weights)]
    chosen.sort(key=_PLACE_ORDER.__getitem__)
    plan: list[tuple[str, str | None]] = []
    for kind in chosen:
        plan.append((kind, "cyl" if kind == "tree" and not any(k == "tree" for k, _ in plan) else None))
    return plan + ([("bush", None)] * (n // 6) if generator == "mixed" else [])


def _generate_structures(generator: str, seed: int, cfg: WorldConfig, name: str) -> World:
    """forest, urban or mixed (docs/worlds.md, "Generators"): structures placed one by one, each redrawn (place,
    size, yaw) until its footprint keeps the rules of the comment above."""
    ceiling = float(cfg.bounds_z[1])
    if ceiling < 4.0:
        raise _fail(name, "bounds_z", f"the {generator} generator needs a flight ceiling of at least 4 m, got "
                                      f"{ceiling:g}")
    rng = np.random.default_rng(seed)
    a = float(cfg.area_radius)
    start = np.asarray(cfg.start, dtype=np.float64)
    site = _Site(rng, cfg, ceiling, flight=max(float(start[2]), float(cfg.goal_height)),
                 opening=max(3.0, float(cfg.min_spacing)))
    plan = _structure_plan(generator, cfg.num_obstacles, rng)
    placed = np.empty((0, 3))
    parts: list[_Parts] = []
    for i, (kind, option) in enumerate(plan):
        for _ in range(_MAX_TRIES_PER_STRUCTURE):
            rho, phi = a * math.sqrt(site.u(0.0, 1.0)), site.u(0.0, 2.0 * math.pi)
            cand = _BUILDERS[kind](site, rho * math.cos(phi), rho * math.sin(phi), option)
            d = np.array(cand.discs)
            if np.any(np.hypot(d[:, 0], d[:, 1]) + d[:, 2] > a):
                continue
            if np.any(np.hypot(d[:, 0] - start[0], d[:, 1] - start[1]) - d[:, 2] < cfg.start_keepout):
                continue
            if len(placed):
                gap = np.hypot(d[:, None, 0] - placed[None, :, 0], d[:, None, 1] - placed[None, :, 1])
                if np.min(gap - d[:, None, 2] - placed[None, :, 2]) < cfg.min_spacing:
                    continue
            placed = np.vstack([placed, d])
            parts.append(cand)
            break
        else:
            raise WorldError(
                f"{name}: could place only {i} of {len(plan)} structures: no free spot for the {kind} after "
                f"{_MAX_TRIES_PER_STRUCTURE} tries (area_radius={a}, min_spacing={cfg.min_spacing}, "
                f"start_keepout={cfg.start_keepout}, num_obstacles={cfg.num_obstacles})"
            )

    def rows(attr: str, width: int) -> np.ndarray:
        return np.array([row for p in parts for row in getattr(p, attr)], dtype=np.float64).reshape(-1, width)

    world = World(
        cylinders=rows("cylinders", 4),
        cylinder_base=np.array([b for p in parts for b in p.bases], dtype=np.float64),
        boxes=rows("boxes", len(_BOX_FIELDS)),
        ellipsoids=rows("ellipsoids", len(_ELL_FIELDS)),
        bounds=np.array([cfg.bounds_x, cfg.bounds_y, cfg.bounds_z], dtype=np.float64),
        start=start,
        goal=None,
        name=name,
    )
    return validate_world(world, source=name)


def generate_worlds(generator: str, seeds: Iterable[int], cfg: WorldConfig) -> list[World]:
    """One generated world per seed (distinct layouts for the distributed collectors)."""
    return [generate_world(generator, seed, cfg) for seed in seeds]
