"""A map-building planner: the classical baseline under the policy's own rules (the actor's inputs, its limits).

What it sees, per step and drone: exactly the actor's observation (`obs["depth"]` uint8 (N, 1, H, W), near = 255,
planar depth; `obs["state"]` (N, 8), the noisy normalised self-state, layout `paper8`) plus the episode's goal in
the world frame (`priv["goal"]`; every planner is told its goal) and the configuration (camera intrinsics, state
scales, dt, the action limits). It reads no other privileged field: no position, yaw, obstacle distance or map.

Pose. The state gives the goal offset and the velocity in the heading frame, the yaw rate, and the goal height
offset; the absolute yaw is not in it (the goal offset's bearing equals the yaw deviation: both say the same thing).
So the planner works in a goal-centred map frame whose x axis is the heading at the episode's first step: the yaw
estimate integrates the measured yaw rate (trapezoid), the horizontal position integrates the measured velocity
rotated by that yaw, corrected by the noisy goal offset (p = -R(yaw) offset, about 1 m noise per component at the
paper's noise) with a small constant gain (a steady-state Kalman filter); the height is the goal height minus the
measured offset. A yaw error is a rotation of the whole map about the goal and costs nothing; only its drift does.
A new episode (same-step autoreset) is detected by a changed goal or an offset that jumps away from the estimate;
that drone's map and estimate are cleared.

Map. A 2-D log-odds occupancy grid over the horizontal plane (obstacles are vertical cylinders), `resolution`
cells over +-`half_extent` around the goal. Each step, per image column, the median planar depth of the
`horizon_rows` rows just above the horizon (a level camera: those rays are nearly horizontal and never see the
ground) is one horizontal ray: cells along it up to the hit (less `clear_margin`) get `miss` (ray clearing), the hit
cell gets `hit`, rays beyond `map_range` clear up to it. The paper noise's motion blur averages neighbouring columns,
so at an object's edge a column reads a depth between object and background: such a column marks no hit and no ray
clears beyond its nearer neighbour (else the edges of obstacles are eroded, and at 50x40 a path grazes them).
Numba kernels, all drones in one call.

Planner. Every `replan_steps` steps (<= 0.5 s at the env's 10 Hz), or at once when the path ahead crosses a cell
closer than `block_distance` to an occupied one: a chamfer distance field of the occupied cells, A* (8-connected)
from the estimated position to the goal with a cost per metre of 1 + a clearance penalty (steep inside
`block_distance`, quadratic out to `soft_distance`); unknown space counts as free (optimistic), which is safe
because the vehicle only flies where the camera looks; optionally the last plan's cells cost `hysteresis` less
(against routes that flip between two near-equal ways round an obstacle). The path is shortened by line-of-sight
shortcuts that never go nearer to an obstacle than the A* path did (smoothing). Planning time is recorded per
replan.

Controller. Pure pursuit of a point `lookahead` metres along the path: yaw rate `yaw_gain` times the heading error,
clipped to +-dynamics.yaw_rate_max, so the camera turns toward the direction of travel; horizontal speed up to
dynamics.vxy_max, scaled down with the heading error (full within `full_speed_angle`, a crawl beyond
`max_flight_angle`, where the direction is clamped to that angle, well inside the 120 deg view) and near
obstacles; vz toward the goal height. Actions (N, 4) [vx, vy, vz, yaw_rate] in the heading frame.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping

import numba as nb
import numpy as np

from dprl_flight.config import Config
from dprl_flight.observation import decode_depth, state_fields, state_scales
from dprl_flight.sim.camera import intrinsics


@dataclasses.dataclass
class PlannerParams:
    """The map-building planner's parameters (metres, steps and radians)."""

    resolution: float = 0.5
    """Grid cell size (m)."""
    half_extent: float = 90.0
    """The map covers +-half_extent around the goal in both axes (m); the start is 65 m from the goal."""
    map_range: float = 30.0
    """Depth used for mapping up to this range (m); beyond, a ray only clears up to it."""
    horizon_rows: int = 3
    """Rows just above the horizon whose median per column is that column's ray (robust to salt-and-pepper)."""
    hit: float = 0.9
    """Log-odds added to the cell a ray ends in."""
    miss: float = 0.4
    """Log-odds removed from the cells a ray passes through."""
    clear_margin: float = 1.0
    """A ray clears cells only up to its hit less this (m): depth noise must not erase the obstacle."""
    logodds_min: float = -2.0
    """Lower clamp of the log-odds (how free a cell can get)."""
    logodds_max: float = 3.5
    """Upper clamp of the log-odds (how occupied a cell can get)."""
    occupied: float = 0.5
    """A cell is occupied above this log-odds."""
    block_distance: float = 2.0
    """Cells nearer than this to an occupied cell are (almost) blocked (m): crash distance 1 m + pose and tracking."""
    soft_distance: float = 4.5
    """The clearance penalty falls to 0 here (m)."""
    soft_weight: float = 3.0
    """Extra cost per metre at block_distance (quadratic falloff to soft_distance)."""
    block_weight: float = 60.0
    """Extra cost per metre inside block_distance (finite, so that a drone inside it can plan its way out)."""
    replan_steps: int = 4
    """Replan every this many steps (0.4 s at 10 Hz), and at once when the path ahead is blocked."""
    lookahead: float = 3.5
    """Pure-pursuit look-ahead along the path (m)."""
    yaw_gain: float = 1.5
    """Yaw rate per radian of heading error (1/s), clipped to the yaw-rate limit."""
    yaw_slew: float = 0.1
    """Largest change of the yaw-rate command per step (rad/s): a smooth turn, and an accurate yaw integration."""
    full_speed_angle: float = math.radians(25.0)
    """Full speed while the direction of travel is within this of the heading."""
    max_flight_angle: float = math.radians(50.0)
    """The direction of travel is clamped to within this of the heading (the camera's half FOV is 60 deg)."""
    crawl_speed: float = 0.4
    """Speed while the heading error exceeds max_flight_angle (m/s): turn first, then fly."""
    near_speed: float = 1.5
    """Speed cap when the vehicle is within block_distance of an occupied cell (m/s)."""
    position_gain: float = 0.08
    """Gain of the position correction by the measured goal offset (per step)."""
    reset_jump: float = 4.5
    """A measured position this far from the estimate (m) means a new episode (the autoreset moved the drone)."""
    hysteresis: float = 0.0
    """The last plan's cells (and their neighbours) cost this fraction less, so that a new route must be clearly
    better (0: off). 0.2 cured one timeout from flip-flopping routes but lowered the clearance: no net SR gain."""
    max_expansions: int = 200_000
    """A* gives up after this many expansions (then flies the best partial path)."""


# ----------------------------------------------------------------------------------------------------- kernels


@nb.njit(cache=True, nogil=True)
def _update_maps(logodds, drones, px, py, yaw, ranges, slopes, res, half, map_range, max_range, hit, miss, margin,
                 lo, hi):
    """Integrate one frame per drone: ranges (N, W) planar depth of each column's ray, slopes (W,) its lateral slope
    (left positive); px, py, yaw (N,) the estimated pose in the map frame."""
    g = logodds.shape[1]
    width = ranges.shape[1]
    for k in range(len(drones)):
        n = drones[k]
        c, s = math.cos(yaw[n]), math.sin(yaw[n])
        for j in range(width):
            d = ranges[n, j]
            left = ranges[n, j - 1] if j > 0 else d
            right = ranges[n, j + 1] if j < width - 1 else d
            near, far = min(left, right), max(left, right)
            # the motion blur averages neighbouring columns: at an object's edge a column reads a depth between the
            # object and the background. Such a column marks no hit, and no ray clears beyond the nearest of its
            # neighbours, so that an edge is never cleared away.
            jump = max(1.0, 0.1 * d)
            mixed = near + jump < d < far - jump
            a = slopes[j]
            norm = math.sqrt(1.0 + a * a)
            dist = d * norm  # horizontal range along the ray
            ux = (c - s * a) / norm
            uy = (s + c * a) / norm
            is_hit = d < 0.98 * max_range and dist < map_range and not mixed
            clear_to = min(d, near) * norm - margin if min(d, near) < 0.98 * max_range else map_range
            clear_to = min(clear_to, map_range)
            last = -1
            t = 0.0
            step = 0.5 * res
            while t < clear_to:
                ix = int(math.floor((px[n] + t * ux + half) / res))
                iy = int(math.floor((py[n] + t * uy + half) / res))
                if ix < 0 or iy < 0 or ix >= g or iy >= g:
                    break
                cell = ix * g + iy
                if cell != last:
                    v = logodds[n, ix, iy] - miss
                    logodds[n, ix, iy] = v if v > lo else lo
                    last = cell
                t += step
            if is_hit:
                ix = int(math.floor((px[n] + dist * ux + half) / res))
                iy = int(math.floor((py[n] + dist * uy + half) / res))
                if 0 <= ix < g and 0 <= iy < g:
                    v = logodds[n, ix, iy] + hit
                    logodds[n, ix, iy] = v if v < hi else hi


@nb.njit(cache=True, nogil=True)
def _distance_field(logodds, threshold, res):
    """Chamfer (1, sqrt 2) distance in metres from every cell to the nearest occupied one (inf: none)."""
    g0, g1 = logodds.shape
    big = 1e9
    d = np.full((g0, g1), big)
    for i in range(g0):
        for j in range(g1):
            if logodds[i, j] > threshold:
                d[i, j] = 0.0
    r2 = math.sqrt(2.0)
    for i in range(g0):
        for j in range(g1):
            v = d[i, j]
            if i > 0:
                v = min(v, d[i - 1, j] + 1.0)
                if j > 0:
                    v = min(v, d[i - 1, j - 1] + r2)
                if j < g1 - 1:
                    v = min(v, d[i - 1, j + 1] + r2)
            if j > 0:
                v = min(v, d[i, j - 1] + 1.0)
            d[i, j] = v
    for i in range(g0 - 1, -1, -1):
        for j in range(g1 - 1, -1, -1):
            v = d[i, j]
            if i < g0 - 1:
                v = min(v, d[i + 1, j] + 1.0)
                if j > 0:
                    v = min(v, d[i + 1, j - 1] + r2)
                if j < g1 - 1:
                    v = min(v, d[i + 1, j + 1] + r2)
            if j < g1 - 1:
                v = min(v, d[i, j + 1] + 1.0)
            d[i, j] = v
    return d * res


@nb.njit(cache=True, nogil=True)
def _penalty(d, block, soft, soft_w, block_w):
    if d >= soft:
        return 0.0
    if d >= block:
        f = (soft - d) / (soft - block)
        return soft_w * f * f
    return soft_w + block_w * (block - d) / block


@nb.njit(cache=True, nogil=True)
def _heap_push(hk, hv, size, key, val):
    i = size
    hk[i] = key
    hv[i] = val
    while i > 0:
        p = (i - 1) // 2
        if hk[p] <= hk[i]:
            break
        hk[p], hk[i] = hk[i], hk[p]
        hv[p], hv[i] = hv[i], hv[p]
        i = p
    return size + 1


@nb.njit(cache=True, nogil=True)
def _heap_pop(hk, hv, size):
    key, val = hk[0], hv[0]
    size -= 1
    hk[0], hv[0] = hk[size], hv[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        m = left
        if left + 1 < size and hk[left + 1] < hk[left]:
            m = left + 1
        if hk[i] <= hk[m]:
            break
        hk[m], hk[i] = hk[i], hk[m]
        hv[m], hv[i] = hv[i], hv[m]
        i = m
    return key, val, size


@nb.njit(cache=True, nogil=True)
def _astar(dist, res, si, sj, gi, gj, block, soft, soft_w, block_w, max_expansions, previous, discount):
    """8-connected A* on the clearance cost; (K, 2) cells from start to goal (to the expanded cell nearest the goal
    when the search gives up) and whether the goal was reached. previous (M, 2): the last plan's cells, whose
    neighbourhood (1 cell) costs `discount` less (hysteresis: no flip-flop between two near-equal routes)."""
    g0, g1 = dist.shape
    n = g0 * g1
    cost = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    cap = 8 * max_expansions + 16
    hk = np.empty(cap)
    hv = np.empty(cap, dtype=np.int64)
    start, goal = si * g1 + sj, gi * g1 + gj
    factor = np.ones(n)
    for k in range(len(previous)):
        for a in range(max(0, previous[k, 0] - 1), min(g0, previous[k, 0] + 2)):
            for b in range(max(0, previous[k, 1] - 1), min(g1, previous[k, 1] + 2)):
                factor[a * g1 + b] = 1.0 - discount
    cost[start] = 0.0
    size = _heap_push(hk, hv, 0, 0.0, start)
    di = np.array([-1, -1, -1, 0, 0, 1, 1, 1])
    dj = np.array([-1, 0, 1, -1, 1, -1, 0, 1])
    r2 = math.sqrt(2.0)
    best, best_h = start, np.inf
    expansions = 0
    reached = False
    while size > 0:
        _, c, size = _heap_pop(hk, hv, size)
        if closed[c]:
            continue
        closed[c] = True
        ci, cj = c // g1, c % g1
        ai, aj = abs(ci - gi), abs(cj - gj)
        h = (max(ai, aj) + (r2 - 1.0) * min(ai, aj)) * res
        if h < best_h:
            best, best_h = c, h
        if c == goal:
            reached = True
            break
        expansions += 1
        if expansions > max_expansions:
            break
        for k in range(8):
            ni, nj = ci + di[k], cj + dj[k]
            if ni < 0 or nj < 0 or ni >= g0 or nj >= g1:
                continue
            nc = ni * g1 + nj
            if closed[nc]:
                continue
            step = (r2 if di[k] != 0 and dj[k] != 0 else 1.0) * res
            new = cost[c] + step * factor[nc] * (1.0 + _penalty(dist[ni, nj], block, soft, soft_w, block_w))
            if new < cost[nc] and size < cap:
                cost[nc] = new
                parent[nc] = c
                bi, bj = abs(ni - gi), abs(nj - gj)
                size = _heap_push(hk, hv, size, new + (max(bi, bj) + (r2 - 1.0) * min(bi, bj)) * res, nc)
    end = goal if reached else best
    length = 1
    c = end
    while c != start:
        c = parent[c]
        length += 1
    path = np.empty((length, 2), dtype=np.int64)
    c = end
    for k in range(length - 1, -1, -1):
        path[k, 0], path[k, 1] = c // g1, c % g1
        if k > 0:
            c = parent[c]
    return path, reached


@nb.njit(cache=True, nogil=True)
def _segment_clearance(dist, a0, a1, b0, b1):
    """The smallest distance-field value on the cells of the segment between cells a and b."""
    steps = int(2 * max(abs(b0 - a0), abs(b1 - a1))) + 1
    m = np.inf
    for k in range(steps + 1):
        f = k / steps
        i = int(round(a0 + f * (b0 - a0)))
        j = int(round(a1 + f * (b1 - a1)))
        m = min(m, dist[i, j])
    return m


@nb.njit(cache=True, nogil=True)
def _shortcut(path, dist):
    """Greedy line-of-sight shortcuts: from each kept cell, the farthest later cell whose segment keeps at least the
    clearance of the A* path between them (capped at 1e9). Returns the indices of the kept cells."""
    n = len(path)
    keep = np.empty(n, dtype=np.int64)
    m = 0
    i = 0
    keep[m] = 0
    m += 1
    while i < n - 1:
        j_best = i + 1
        sub = dist[path[i + 1, 0], path[i + 1, 1]]
        for j in range(i + 2, min(n, i + 80)):
            sub = min(sub, dist[path[j, 0], path[j, 1]])
            if _segment_clearance(dist, path[i, 0], path[i, 1], path[j, 0], path[j, 1]) >= min(sub, 1e9) - 1e-9:
                j_best = j
        keep[m] = j_best
        m += 1
        i = j_best
    return keep[:m]


@nb.njit(cache=True, nogil=True)
def _path_blocked(logodds, cells, threshold, radius, si, sj, reach):
    """Whether an occupied cell lies within `radius` cells of a path cell that is within `reach` cells of (si, sj)."""
    g0, g1 = logodds.shape
    r2 = radius * radius
    for k in range(len(cells)):
        ci, cj = cells[k, 0], cells[k, 1]
        if abs(ci - si) > reach or abs(cj - sj) > reach:
            continue
        for i in range(max(0, ci - radius), min(g0, ci + radius + 1)):
            for j in range(max(0, cj - radius), min(g1, cj + radius + 1)):
                if (i - ci) * (i - ci) + (j - cj) * (j - cj) <= r2 and logodds[i, j] > threshold:
                    return True
    return False


# ---------------------------------------------------------------------------------------------------- planner


class MapBuildingPlanner:
    """The map-building planner as a policy for evaluate_policy: `planner(obs, priv) -> actions` (N, 4).

    Reads `obs["depth"]`, `obs["state"]` and `priv["goal"]` only (see the module docstring). `planning_times`:
    the seconds of every replan (distance field + A* + smoothing); `map_times`: of every batch map update.
    """

    def __init__(self, cfg: Config, params: PlannerParams | None = None):
        if cfg.observation.state_layout != "paper8" or cfg.dynamics.action_frame != "heading":
            raise ValueError("MapBuildingPlanner needs observation.state_layout=paper8 and action_frame=heading")
        if cfg.camera.mount != "level" or cfg.camera.mount_pitch_deg != 0.0:
            raise ValueError("MapBuildingPlanner reads the horizon rows of a level camera (camera.mount=level)")
        self.cfg = cfg
        self.p = params or PlannerParams()
        self.scales = state_scales(cfg)
        assert state_fields(cfg)[:6] == ("goal_dx", "goal_dy", "goal_dz", "vx", "vy", "vz")
        cam = cfg.camera
        fx, _ = intrinsics(cam)
        self.slopes = (-(np.arange(cam.width) + 0.5 - cam.width / 2) / fx).astype(np.float64)
        h2 = cam.height // 2
        self.rows = slice(max(0, h2 - self.p.horizon_rows), h2)
        self.grid = int(round(2 * self.p.half_extent / self.p.resolution))
        self.planning_times: list[float] = []
        self.map_times: list[float] = []
        self.n = 0

    # -------------------------------------------------------------------------------------------- state

    def _allocate(self, n: int) -> None:
        g = self.grid
        self.n = n
        self.logodds = np.zeros((n, g, g), dtype=np.float64)
        self.dist = np.full((n, g, g), np.inf)
        self.pos = np.zeros((n, 2))
        self.yaw = np.zeros(n)
        self.prev_vw = np.zeros((n, 2))
        self.prev_rate = np.zeros(n)
        self.prev_cmd_rate = np.zeros(n)
        self.goal = np.full((n, 3), np.nan)
        self.paths: list[np.ndarray | None] = [None] * n
        self.path_cells: list[np.ndarray | None] = [None] * n
        self.plan_cells = [np.zeros((0, 2), dtype=np.int64) for _ in range(n)]
        self.since_plan = np.zeros(n, dtype=np.int64)
        self.steps = np.zeros(n, dtype=np.int64)

    def reset_drone(self, i: int) -> None:
        """Forget drone i's map, path and pose (a new episode)."""
        self.logodds[i] = 0.0
        self.dist[i] = np.inf
        self.paths[i] = self.path_cells[i] = None
        self.plan_cells[i] = np.zeros((0, 2), dtype=np.int64)
        self.since_plan[i] = 0
        self.steps[i] = 0

    @staticmethod
    def _rot(yaw, v):
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)

    def _estimate(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Update the pose estimates from the state; returns which drones started a new episode."""
        p, dt = self.p, self.cfg.dynamics.dt
        raw = state.astype(np.float64) * self.scales
        offset, vel, rate = raw[:, :2], raw[:, 3:5], raw[:, 7]
        saturated = (np.abs(state[:, :2]) > 0.97).any(axis=1)
        new = ~np.all(np.isclose(goal, self.goal, atol=1e-6), axis=1)
        # the yaw rate's state field saturates at the limit (clipped noise reads low): there, trust the command
        rate = np.where(np.abs(state[:, 7]) > 0.97, self.prev_cmd_rate, rate)
        # prediction: the yaw rate is a first-order lag (yaw_rate_time_constant), so the step's yaw increment is
        # r1 dt + tau (r0 - r1); the velocity by trapezoids
        tau = self.cfg.dynamics.yaw_rate_time_constant
        yaw = self.yaw + rate * dt + tau * (self.prev_rate - rate)
        vw = self._rot(yaw, vel)
        pred = self.pos + 0.5 * (self.prev_vw + vw) * dt
        meas = -self._rot(yaw, offset)
        jump = (np.linalg.norm(meas - pred, axis=1) > p.reset_jump) & ~saturated & (self.steps > 0)
        new |= jump
        k = np.where(saturated, 0.0, p.position_gain)[:, None]
        self.pos = pred + k * (meas - pred)
        self.yaw = yaw
        self.prev_vw, self.prev_rate = vw, rate
        for i in np.flatnonzero(new):  # a new episode: the map frame's x axis is this first heading
            self.reset_drone(i)
            self.yaw[i] = 0.0
            self.pos[i] = -offset[i]
            self.prev_vw[i] = vel[i]
            self.prev_rate[i] = rate[i]
            self.prev_cmd_rate[i] = rate[i]
            self.goal[i] = goal[i]
        self.z = goal[:, 2] - raw[:, 2]
        return new

    def _cell(self, xy) -> tuple[int, int]:
        p = self.p
        i = int(np.clip(np.floor((xy[0] + p.half_extent) / p.resolution), 0, self.grid - 1))
        j = int(np.clip(np.floor((xy[1] + p.half_extent) / p.resolution), 0, self.grid - 1))
        return i, j

    def _centre(self, cells: np.ndarray) -> np.ndarray:
        return (cells + 0.5) * self.p.resolution - self.p.half_extent

    def _plan(self, i: int) -> None:
        p = self.p
        t0 = time.perf_counter()
        self.dist[i] = _distance_field(self.logodds[i], p.occupied, p.resolution)
        si, sj = self._cell(self.pos[i])
        gi, gj = self._cell((0.0, 0.0))
        cells, _ = _astar(self.dist[i], p.resolution, si, sj, gi, gj, p.block_distance, p.soft_distance,
                          p.soft_weight, p.block_weight, p.max_expansions, self.plan_cells[i], p.hysteresis)
        self.plan_cells[i] = cells
        keep = _shortcut(cells, self.dist[i]) if len(cells) > 2 else np.arange(len(cells))
        pts = self._centre(cells[keep].astype(np.float64))
        pts[0] = self.pos[i]
        if len(pts) == 1:
            pts = np.vstack([pts, [0.0, 0.0]])
        self.paths[i] = pts
        # the blocked check watches the cells that were clear at planning (a path out of a tight spot starts inside)
        self.path_cells[i] = cells[self.dist[i][cells[:, 0], cells[:, 1]] >= p.block_distance]
        self.since_plan[i] = 0
        self.planning_times.append(time.perf_counter() - t0)

    def _blocked(self, i: int) -> bool:
        """Whether the path's cells within the camera's reach now lie nearer than block_distance to an occupied
        cell (the distance field is only rebuilt at a replan, so this looks at the log-odds directly)."""
        cells = self.path_cells[i]
        if cells is None:
            return True
        p = self.p
        si, sj = self._cell(self.pos[i])
        return _path_blocked(self.logodds[i], cells, p.occupied, int(p.block_distance / p.resolution), si, sj,
                             int((p.map_range + 2.0) / p.resolution))

    def _track(self, i: int) -> np.ndarray:
        p, dyn = self.p, self.cfg.dynamics
        path, pos = self.paths[i], self.pos[i]
        seg = np.diff(path, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        # closest point on the polyline
        rel = pos - path[:-1]
        t = np.clip((rel * seg).sum(axis=1) / np.maximum(seg_len ** 2, 1e-12), 0.0, 1.0)
        closest = path[:-1] + t[:, None] * seg
        k = int(np.argmin(np.linalg.norm(closest - pos, axis=1)))
        s = t[k] * seg_len[k] + p.lookahead
        target = path[-1]
        while k < len(seg):
            if s <= seg_len[k]:
                target = path[k] + seg[k] * (s / max(seg_len[k], 1e-12))
                break
            s -= seg_len[k]
            k += 1
        delta = target - pos
        if np.linalg.norm(delta) < 1e-6:
            delta = -pos
        err = math.remainder(math.atan2(delta[1], delta[0]) - self.yaw[i], 2 * math.pi)
        speed = dyn.vxy_max
        if abs(err) > p.full_speed_angle:
            f = (p.max_flight_angle - abs(err)) / (p.max_flight_angle - p.full_speed_angle)
            speed = max(p.crawl_speed, dyn.vxy_max * min(max(f, 0.0), 1.0))
        ci, cj = self._cell(pos)
        if self.dist[i][ci, cj] < p.block_distance:
            speed = min(speed, p.near_speed)
        direction = float(np.clip(err, -p.max_flight_angle, p.max_flight_angle))
        out = np.empty(4)
        out[0] = speed * math.cos(direction)
        out[1] = speed * math.sin(direction)
        out[2] = np.clip(self.goal[i, 2] - self.z[i], -dyn.vz_max, dyn.vz_max)
        rate = np.clip(p.yaw_gain * err, -dyn.yaw_rate_max, dyn.yaw_rate_max)
        last = self.prev_cmd_rate[i]
        out[3] = self.prev_cmd_rate[i] = np.clip(rate, last - p.yaw_slew, last + p.yaw_slew)
        return out

    # ------------------------------------------------------------------------------------------- policy

    def __call__(self, obs: Mapping, priv: Mapping) -> np.ndarray:
        state = np.asarray(obs["state"])
        goal = np.asarray(priv["goal"], dtype=np.float64)
        n = len(state)
        if n != self.n:
            self._allocate(n)
        self._estimate(state, goal)
        cam = self.cfg.camera
        t0 = time.perf_counter()
        depth = decode_depth(np.asarray(obs["depth"])[:, 0, self.rows], cam.max_range)
        ranges = np.median(depth, axis=1).astype(np.float64)  # (N, W)
        p = self.p
        _update_maps(self.logodds, np.arange(n), self.pos[:, 0].copy(), self.pos[:, 1].copy(), self.yaw, ranges,
                     self.slopes, p.resolution, p.half_extent, p.map_range, cam.max_range, p.hit, p.miss,
                     p.clear_margin, p.logodds_min, p.logodds_max)
        self.map_times.append(time.perf_counter() - t0)
        out = np.zeros((n, 4))
        for i in range(n):
            self.since_plan[i] += 1
            if self.paths[i] is None or self.since_plan[i] >= p.replan_steps or self._blocked(i):
                self._plan(i)
            out[i] = self._track(i)
            self.steps[i] += 1
        if self.cfg.dynamics.action_space == "forward":
            return np.stack([np.maximum(out[:, 0], 0.0), out[:, 2], out[:, 3]], axis=1)
        return out

    def planning_stats(self) -> dict:
        """Mean and p95 of the planning time per replan (ms), the replan count, and the mean time of one map update
        of the whole batch (ms, `map_update_ms`: depth decoding, column medians and the grid update)."""
        t = np.asarray(self.planning_times) * 1e3
        m = np.asarray(self.map_times[1:]) * 1e3  # the first call may compile
        out = {"replans": int(len(t)), "mean_ms": float("nan"), "p95_ms": float("nan"),
               "map_update_ms": float(m.mean()) if len(m) else float("nan")}
        if len(t):
            out.update(mean_ms=float(t.mean()), p95_ms=float(np.percentile(t, 95)))
        return out
