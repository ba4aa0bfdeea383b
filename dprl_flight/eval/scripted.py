"""A scripted go-to-goal controller for the demo and as a map-based reference in evaluations.

Not a learned policy: it plans on the known map (A* on an inflated occupancy grid) and commands in the heading
frame: speed towards a look-ahead point on the path, vz towards the goal height, and a yaw rate that turns the
camera towards where it flies.
"""

from __future__ import annotations

import math

import numpy as np

from dprl_flight.config import Config


class MapPlanner:
    """A* on an occupancy grid of the known world (obstacles inflated by a clearance), then path following.

    Every solid kind of docs/worlds.md is an obstacle of the map: cylinders on the ground by their footprint at any
    height (as always), raised cylinders, boxes and ellipsoids where they come within the clearance of the heights
    flown (`_grid`), so a beam or a crown high enough above the flight is passed under.

    The classical, map-based reference: it sees the whole map (privileged), so it bounds what a reactive policy
    can reach. `act(privileged)` plans once per new goal and follows the path with a look-ahead point.
    """

    def __init__(self, cfg: Config, worlds, resolution: float = 1.0, clearance: float = 2.5, lookahead: float = 4.0):
        self.cfg, self.worlds = cfg, list(worlds)
        self.resolution, self.clearance, self.lookahead = resolution, clearance, lookahead
        self._paths: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _grid(self, world, heights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell centres xs, ys and the occupied cells. Cylinders standing on the ground block their inflated
        footprint at every height, as they always did. The other kinds (docs/worlds.md: raised cylinders, boxes,
        ellipsoids) block a cell where their exact distance (World.nearest_obstacle) from the cell at one of the
        flight `heights` (z, m) is below the clearance: a drone at those heights passes under a beam or a crown
        that is high enough, and beside a wall only at the clearance. heights None: the world's start height."""
        b = world.bounds
        xs = np.arange(b[0, 0], b[0, 1] + 1e-9, self.resolution)
        ys = np.arange(b[1, 0], b[1, 1] + 1e-9, self.resolution)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        occupied = np.zeros(gx.shape, dtype=bool)
        base = getattr(world, "cylinder_base", None)
        ground = np.ones(len(world.cylinders), dtype=bool) if base is None else np.asarray(base) == 0.0
        for x, y, r, _ in world.cylinders[ground]:
            occupied |= np.hypot(gx - x, gy - y) < r + self.clearance
        if getattr(world, "has_extra_solids", False):
            heights = np.atleast_1d(np.asarray([world.start[2]] if heights is None else heights, dtype=np.float64))
            occupied |= self._extra_occupied(world, ~ground, gx, gy, heights)
        if getattr(world, "mesh", None) is not None:  # a user's site: cells within the clearance of the mesh
            heights = np.atleast_1d(np.asarray([world.start[2]] if heights is None else heights, dtype=np.float64))
            scene = world.mesh_scene
            for z in heights:
                pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
                occupied |= (scene.distance(pts) < self.clearance).reshape(gx.shape)
        return xs, ys, occupied

    def _extra_occupied(self, world, raised, gx, gy, heights) -> np.ndarray:
        """The cells within the clearance of a raised cylinder, a box or an ellipsoid at one of `heights`: only the
        cells inside each solid's inflated horizontal bounding box are measured, by World.nearest_obstacle."""
        from dprl_flight.sim.world import World

        extra = World(cylinders=world.cylinders[raised], cylinder_base=world.cylinder_base[raised],
                      boxes=world.boxes, ellipsoids=world.ellipsoids, bounds=world.bounds, start=world.start)
        c = self.clearance
        cyl, box, ell = extra.cylinders, extra.boxes, extra.ellipsoids
        half_box = 0.5 * np.hypot(box[:, 2], box[:, 3])  # a box lies within the circle of its half diagonal
        rects = ([(x - r, x + r, y - r, y + r) for x, y, r, _ in cyl]
                 + [(x - h, x + h, y - h, y + h) for (x, y), h in zip(box[:, :2], half_box)]
                 + [(x - rx, x + rx, y - ry, y + ry) for x, y, _, rx, ry, _ in ell])
        near = np.zeros(gx.shape, dtype=bool)
        for x0, x1, y0, y1 in rects:
            near |= (gx > x0 - c) & (gx < x1 + c) & (gy > y0 - c) & (gy < y1 + c)
        cells = np.flatnonzero(near)
        out = np.zeros(gx.shape, dtype=bool)
        if not cells.size:
            return out
        hit = np.zeros(cells.size, dtype=bool)
        for z in heights:
            pts = np.column_stack([gx.ravel()[cells], gy.ravel()[cells], np.full(cells.size, z)])
            hit |= extra.nearest_obstacle(pts)[0] < c
        out.ravel()[cells[hit]] = True
        return out

    def plan(self, world, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(M, 2) waypoints from start to goal (a straight line when no path exists). Solids other than ground
        cylinders count at the heights the drone flies between start and goal (every clearance / 2 from the lower
        to the higher, where both are given in 3-D)."""
        import heapq

        heights = None
        if len(start) >= 3 and len(goal) >= 3:
            lo, hi = sorted((float(start[2]), float(goal[2])))
            heights = np.linspace(lo, hi, int(math.ceil((hi - lo) / (0.5 * self.clearance))) + 1)
        xs, ys, occ = self._grid(world, heights)
        to_cell = lambda p: (int(np.argmin(np.abs(xs - p[0]))), int(np.argmin(np.abs(ys - p[1]))))
        s, g = to_cell(start), to_cell(goal)
        occ[s] = occ[g] = False
        steps = [(dx, dy, math.hypot(dx, dy)) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
        cost = {s: 0.0}
        parent = {s: s}
        heap = [(0.0, s)]
        while heap:
            _, c = heapq.heappop(heap)
            if c == g:
                break
            for dx, dy, w in steps:
                nb = (c[0] + dx, c[1] + dy)
                if not (0 <= nb[0] < occ.shape[0] and 0 <= nb[1] < occ.shape[1]) or occ[nb]:
                    continue
                new = cost[c] + w
                if new < cost.get(nb, math.inf):
                    cost[nb], parent[nb] = new, c
                    heapq.heappush(heap, (new + math.hypot(g[0] - nb[0], g[1] - nb[1]), nb))
        if g not in parent:
            return np.array([start[:2], goal[:2]])
        path = [g]
        while path[-1] != s:
            path.append(parent[path[-1]])
        return np.array([[xs[i], ys[j]] for i, j in reversed(path)])

    def act(self, privileged: dict) -> np.ndarray:
        pos, goal, yaw = privileged["position"], privileged["goal"], privileged["yaw"]
        dyn = self.cfg.dynamics
        out = np.zeros((len(pos), 4))
        for i in range(len(pos)):
            key = tuple(np.round(goal[i], 6))
            if i not in self._paths or self._paths[i][0] != key:
                self._paths[i] = (key, self.plan(self.worlds[i], pos[i], goal[i]))
            path = self._paths[i][1]
            # look-ahead point: the first waypoint at least `lookahead` beyond the closest one
            near = int(np.argmin(np.linalg.norm(path - pos[i, :2], axis=1)))
            ahead = near
            while ahead < len(path) - 1 and np.linalg.norm(path[ahead] - pos[i, :2]) < self.lookahead:
                ahead += 1
            delta = path[ahead] - pos[i, :2]
            bearing = (math.atan2(delta[1], delta[0]) - yaw[i] + math.pi) % (2 * math.pi) - math.pi
            speed = min(dyn.vxy_max, 0.8 * np.linalg.norm(goal[i, :2] - pos[i, :2]) + 0.5)
            out[i, 0] = speed * math.cos(bearing)
            out[i, 1] = speed * math.sin(bearing)
            out[i, 2] = np.clip(goal[i, 2] - pos[i, 2], -dyn.vz_max, dyn.vz_max)
            out[i, 3] = np.clip(1.5 * bearing, -dyn.yaw_rate_max, dyn.yaw_rate_max)
        if dyn.action_space == "forward":  # no lateral motion: fly the forward part, turn for the rest
            return np.stack([np.maximum(out[:, 0], 0.0), out[:, 2], out[:, 3]], axis=1)
        return out
