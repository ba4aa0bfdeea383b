"""The vectorized navigation environment: N drones, each in its own world, stepped as one batch.

Follows gymnasium's VectorEnv with same-step autoreset: when a drone's episode ends, `step` returns the first
observation of its next episode, and the last observation of the ended one is in ``infos["final_obs"]``
(valid where ``infos["_final_obs"]``), with its privileged part in ``infos["final_privileged"]``.

Actor observation (noisy): ``depth`` uint8 (N, 1, H, W), near = 255; ``state`` float32 (N, 8) in [-1, 1]
(6 with the `planar6` layout; see dprl_flight.observation). Privileged observation (``infos["privileged"]``,
noise-free): ``depth`` (clean uint8), ``state`` (clean), ``position``, ``velocity``, ``yaw``, ``yaw_rate``, ``goal``,
``obstacle_distance`` (to the nearest solid's surface, from the map: every kind of docs/worlds.md, the exact
distance of World.nearest_obstacle), ``obstacle_bearing`` (heading frame, radians: towards the nearest solid's
closest point, or its centre's axis where that lies straight above, below or inside), ``range_profile`` (W,
metres: the level ray per image column at the drone's height).

Actions: (N, 4) [vx, vy, vz, yaw_rate] in physical units in the configured action frame, or (N, 3) [forward
speed, vz, yaw_rate] with ``dynamics.action_space = "forward"``; out-of-range values are clipped
(``infos["action_clipped"]``), NaN or inf is a ValueError naming the drone.
"""

from __future__ import annotations

import math
from typing import Sequence

import gymnasium as gym
import numba as nb
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dprl_flight import frames
from dprl_flight.config import Config
from dprl_flight.observation import action_bounds, action_to_command, build_state, state_dim
from dprl_flight.sim.camera import BatchCamera, camera_rotation, intrinsics, ray_norms
from dprl_flight.sim.dynamics import make_dynamics
from dprl_flight.sim.noise import NoiseModel
from dprl_flight.sim.world import World, generate_worlds, sample_goal

# Episode end causes, as stored in infos["end_reason"] (0 while running).
RUNNING, SUCCESS, CRASH, OUT_OF_AREA, TIMEOUT = 0, 1, 2, 3, 4
END_REASONS = {RUNNING: "running", SUCCESS: "success", CRASH: "crash", OUT_OF_AREA: "out_of_area", TIMEOUT: "timeout"}


def observation_space(cfg: Config) -> gym.spaces.Dict:
    """The single-drone actor observation space."""
    c = cfg.camera
    return gym.spaces.Dict({
        "depth": gym.spaces.Box(0, 255, (1, c.height, c.width), np.uint8),
        "state": gym.spaces.Box(-1.0, 1.0, (state_dim(cfg),), np.float32),
    })


def action_space(cfg: Config) -> gym.spaces.Box:
    """The single-drone action space in physical units (observation.action_fields: m/s and rad/s)."""
    low, high = action_bounds(cfg)
    return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


class NavVectorEnv(VectorEnv):
    """N drones navigating obstacle worlds (cylinder forests, or every solid kind of docs/worlds.md); see the module
    docstring for observations, actions and infos."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, cfg: Config, worlds: Sequence[World] | None = None, num_envs: int | None = None,
                 autoreset: bool = True):
        cfg.validate()
        if worlds is None:
            num_envs = 1 if num_envs is None else num_envs
            worlds = generate_worlds(cfg.world.generator, [cfg.seed + i for i in range(num_envs)], cfg.world)
        elif num_envs is not None and num_envs != len(worlds):
            if len(worlds) != 1:
                raise ValueError(f"num_envs={num_envs} but {len(worlds)} worlds were given (give 1 or {num_envs})")
            worlds = list(worlds) * num_envs
        if len(worlds) == 0:
            raise ValueError("NavVectorEnv needs at least one world")
        self.cfg = cfg
        self.worlds = list(worlds)
        self.num_envs = n = len(self.worlds)
        self.autoreset = autoreset
        self.single_observation_space = observation_space(cfg)
        self.single_action_space = action_space(cfg)
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)

        cam = cfg.camera
        self.camera = BatchCamera(cam, [_camera_world(w) for w in self.worlds])
        self.model = make_dynamics(cfg.dynamics, n)
        self._low, self._high = action_bounds(cfg)
        self.goal = np.zeros((n, 3))
        self.start = np.stack([w.start for w in self.worlds])
        self.bounds = np.stack([w.bounds for w in self.worlds])  # (N, 3, 2)
        self.steps = np.zeros(n, dtype=np.int64)
        self.prev_goal_distance = np.zeros(n)
        self.start_goal_distance = np.ones(n)
        self.episode_return = np.zeros(n)
        self.depth_u8 = np.zeros((n, 1, cam.height, cam.width), dtype=np.uint8)
        self.clean_u8 = np.zeros_like(self.depth_u8)
        self.state = np.zeros((n, state_dim(cfg)), dtype=np.float32)
        self.clean_state = np.zeros_like(self.state)
        self.obstacle_distance = np.zeros(n)
        self.obstacle_bearing = np.zeros(n)
        # rays at or above the horizon cannot see the ground: the non-privileged d_o looks only there
        self._ray_norms = ray_norms(cam)
        self._upper_norms = self._ray_norms[: cam.height // 2]
        fx, fy = intrinsics(cam)  # pixel (i, j)'s ray is (1, -u[j], -v[i]) in the camera frame (a tilted camera's d_o)
        self._ray_u = (np.arange(cam.width) + 0.5 - cam.width / 2) / fx
        self._ray_v = (np.arange(cam.height) + 0.5 - cam.height / 2) / fy
        self._pending_worlds: dict[int, World] = {}
        self._seed_all(cfg.seed)
        self._needs_reset = True

    # ------------------------------------------------------------------------------------------ seeding

    def _seed_all(self, seed: int) -> None:
        children = np.random.SeedSequence(seed).spawn(self.num_envs)
        self._episode_rngs = [np.random.default_rng(c.spawn(1)[0]) for c in children]
        self.noise = NoiseModel(self.cfg.noise, self.num_envs, [c.spawn(2)[1] for c in children],
                                camera=self.cfg.camera)
        # domain randomisation of dynamics and mount: streams of their own, so that goals stay those of a fixed run
        self._randomisation_rngs = [np.random.default_rng(c.spawn(1)[0]) for c in children]

    # --------------------------------------------------------------------------------------- gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset every drone (a new goal per drone when its world has none); `seed` re-seeds everything."""
        if seed is not None:
            self._seed_all(int(seed))
        self._reset_drones(np.arange(self.num_envs))
        self._sense(np.arange(self.num_envs))
        self._needs_reset = False
        infos = {"privileged": self._privileged(np.arange(self.num_envs))}
        return self._obs(), infos

    def step(self, actions):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, len(self._low)):
            raise ValueError(f"actions must have shape ({self.num_envs}, {len(self._low)}), got {actions.shape}")
        bad = ~np.isfinite(actions).all(axis=1)
        if bad.any():
            raise ValueError(f"action for drone {int(np.flatnonzero(bad)[0])} is not finite: "
                             f"{actions[bad][0].tolist()} (NaN or inf)")
        clipped = np.clip(actions, self._low, self._high)
        action_clipped = (clipped != actions).any(axis=1)

        self.model.step(action_to_command(clipped, self.cfg))
        self.steps += 1
        every = np.arange(self.num_envs)
        self._sense(every)
        rewards, terms, info = self._reward_and_end()
        terminated = info["end_reason"] != RUNNING
        truncated = (self.steps >= self.cfg.episode.max_steps) & ~terminated
        info["end_reason"] = np.where(truncated, TIMEOUT, info["end_reason"])
        self.episode_return += rewards
        done = terminated | truncated
        info.update(terms)
        info["action_clipped"] = action_clipped
        info["episode_return"] = self.episode_return.copy()
        info["episode_length"] = self.steps.copy()
        info["privileged"] = self._privileged(every)
        obs = self._obs()
        if self.autoreset and done.any():
            idx = np.flatnonzero(done)
            info["final_obs"] = {k: v.copy() for k, v in obs.items()}
            info["_final_obs"] = done
            info["final_privileged"] = info["privileged"]
            self._reset_drones(idx)
            self._sense(idx)
            obs = self._obs()
            info["privileged"] = self._privileged(every)
        elif done.any():
            self._needs_reset = bool(done.all())
        return obs, rewards.astype(np.float32), terminated, truncated, info

    def reset_drones(self, index) -> None:
        """Start new episodes for drones `index` (used by single-drone wrappers without autoreset)."""
        idx = np.atleast_1d(np.asarray(index, dtype=np.int64))
        self._reset_drones(idx)
        self._sense(idx)
        self._needs_reset = False

    def set_world(self, index: int, world: World) -> None:
        """Give drone `index` another world (curricula); takes effect at its next reset, so that no episode
        changes its obstacles halfway."""
        self._pending_worlds[index] = world

    # ------------------------------------------------------------------------------------------ internals

    def _reset_drones(self, idx: np.ndarray) -> None:
        cfg = self.cfg
        swapped = [i for i in idx if i in self._pending_worlds]
        for i in swapped:
            world = self._pending_worlds.pop(i)
            self.worlds[i] = world
            self.start[i] = world.start
            self.bounds[i] = world.bounds
        if swapped:
            self.camera.set_worlds([_camera_world(w) for w in self.worlds])
        for i in idx:
            rng = self._episode_rngs[i]
            self.goal[i] = sample_goal(self.worlds[i], rng, cfg.world.goal_circle_radius, cfg.world.goal_height,
                                       clearance=cfg.reward.safe_distance)
            if cfg.episode.start_yaw == "goal":
                delta = self.goal[i] - self.start[i]
                yaw = float(np.arctan2(delta[1], delta[0]))
            else:
                yaw = float(rng.uniform(-np.pi, np.pi))
            self.model.reset(i, self.start[i], yaw)
            self.model.randomize(i, self._randomisation_rngs[i])
            if cfg.camera.mount_pitch_range_deg:
                self.camera.mount_pitch[i] = np.radians(self._randomisation_rngs[i].uniform(
                    *cfg.camera.mount_pitch_range_deg))
        dist = np.linalg.norm(self.goal[idx] - self.start[idx], axis=1)
        self.prev_goal_distance[idx] = dist
        self.start_goal_distance[idx] = np.maximum(dist, 1e-6)
        self.steps[idx] = 0
        self.episode_return[idx] = 0.0
        self.noise.new_episode(idx)

    def _sense(self, idx: np.ndarray) -> None:
        """Render, add noise and build the states of drones `idx` (every drone each step, then the reset ones)."""
        m, cam = self.model, self.cfg.camera
        poses = np.concatenate([m.position, m.yaw[:, None]], axis=1)
        attitude = m.attitude if cam.mount == "body" else None  # a body-fixed camera rolls and pitches with it
        depth = self.camera.render(poses, idx, attitude=attitude)
        self.noise.apply_depth(depth, cam.max_range, self.clean_u8[:, 0], self.depth_u8[:, 0], idx)
        state = build_state(m.position[idx], m.velocity[idx], m.yaw[idx], m.yaw_rate[idx], self.goal[idx], self.cfg)
        self.clean_state[idx] = state
        self.state[idx] = self.noise.apply_state(state, idx)
        sel = slice(None) if len(idx) == self.num_envs else idx  # every step: no fancy-index copies
        self.obstacle_distance[sel], self.obstacle_bearing[sel] = self._nearest_obstacles(sel)

    def _nearest_obstacles(self, sel=slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """`_nearest_solids`, and where a drone's world has a mesh (World.mesh) the nearer of that and the mesh's
        unsigned distance, its bearing towards the mesh's closest point."""
        d, bearing = self._nearest_solids(sel)
        meshes = self.camera.meshes
        if meshes is None:
            return d, bearing
        drones = np.arange(self.num_envs)[sel]
        groups: dict[int, tuple] = {}
        for k, n in enumerate(drones):
            scene = meshes[int(n)]
            if scene is not None:
                groups.setdefault(id(scene), (scene, []))[1].append(k)
        for scene, rows in groups.values():
            rows = np.asarray(rows, dtype=np.int64)
            pos = self.model.position[drones[rows]]
            closest = scene.closest(pos)
            dm = np.linalg.norm(closest - pos, axis=1)
            near = dm < d[rows]
            if near.any():
                r = rows[near]
                delta = closest[near] - pos[near]
                d[r] = dm[near]
                bearing[r] = frames.wrap_angle(np.arctan2(delta[:, 1], delta[:, 0]) - self.model.yaw[drones[r]])
        return d, bearing

    def _nearest_solids(self, sel=slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the nearest solid's surface (finite solids; 0 inside) and its bearing in the heading frame, for
        the drones `sel` (an index array or a slice; default all). Cylinder-only worlds: numpy over the camera's
        padded cylinders, as always; worlds with boxes, ellipsoids or raised cylinders: `nearest_solids_kernel` over
        the camera's packed kinds (the same exact distances as World.nearest_obstacle)."""
        cam = self.camera
        if cam.has_extra_solids:
            index = np.ascontiguousarray(np.arange(self.num_envs)[sel], dtype=np.int64)
            d = np.empty(len(index))
            bearing = np.empty(len(index))
            nearest_solids_kernel(cam.cyl, cam.ncyl, cam.vcyl, cam.nvcyl, cam.box, cam.nbox, cam.ell, cam.nell,
                                  np.ascontiguousarray(self.model.position), np.ascontiguousarray(self.model.yaw),
                                  index, d, bearing)
            ok = np.isfinite(d)
            return np.where(ok, d, self.cfg.camera.max_range), np.where(ok, bearing, 0.0)
        cyl, ncyl = cam.cyl[sel], cam.ncyl[sel]
        pos = self.model.position[sel]
        dx = cyl[:, :, 0] - pos[:, None, 0]
        dy = cyl[:, :, 1] - pos[:, None, 1]
        dxy = np.maximum(np.hypot(dx, dy) - cyl[:, :, 2], 0.0)
        z = pos[:, None, 2]
        dz = np.maximum(z - cyl[:, :, 3], 0.0) + np.maximum(-z, 0.0)
        dist = np.sqrt(dxy**2 + dz**2)
        dist[np.arange(cyl.shape[1])[None, :] >= ncyl[:, None]] = np.inf
        k = np.argmin(dist, axis=1)
        rows = np.arange(len(pos))
        d = dist[rows, k]
        bearing = np.arctan2(dy[rows, k], dx[rows, k]) - self.model.yaw[sel]
        bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
        return np.where(np.isfinite(d), d, self.cfg.camera.max_range), np.where(np.isfinite(d), bearing, 0.0)

    def _depth_obstacle_distance(self) -> np.ndarray:
        """Non-privileged d_o: the smallest range among the noisy image's pixels at or above the horizon (decoded from
        uint8). For a level camera that is the upper half; a tilted one (a body-fixed camera, a mount pitch) moves
        the horizon through the image, so there each pixel's ray is turned to the world and its elevation tested."""
        cam = self.cfg.camera
        if not self.camera.tilted:
            upper = self.depth_u8[:, 0, : cam.height // 2].astype(np.float32)
            ranges = (1.0 - upper / 255.0) * cam.max_range * self._upper_norms
            return ranges.reshape(self.num_envs, -1).min(axis=1)
        ranges = (1.0 - self.depth_u8[:, 0].astype(np.float32) / 255.0) * cam.max_range * self._ray_norms
        u, v = self._ray_u, self._ray_v
        att = self.model.attitude if cam.mount == "body" else np.zeros((self.num_envs, 3))
        out = np.empty(self.num_envs)
        for n in range(self.num_envs):
            rot = camera_rotation(float(att[n, 0]), float(att[n, 1]), 0.0, float(self.camera.mount_pitch[n]))  # yaw does not tilt a ray
            up = rot[2, 0] - rot[2, 1] * u[None, :] - rot[2, 2] * v[:, None]
            above = ranges[n][up >= 0.0]
            out[n] = above.min() if above.size else cam.max_range  # looking at the ground only: nothing above
        return out

    def _view_penalty(self) -> np.ndarray:
        """p_v (reward.eta_v): horizontal speed / vxy_max (at most 1) times how far outside the view cone it flies."""
        r = self.cfg.reward
        half = math.radians(r.view_half_angle_deg if r.view_half_angle_deg is not None
                            else self.cfg.camera.hfov_deg / 2)
        v = self.model.velocity[:, :2]
        off = np.abs(frames.wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - self.model.yaw))
        speed = np.minimum(np.linalg.norm(v, axis=1) / self.cfg.dynamics.vxy_max, 1.0)
        return speed * np.clip((off - half) / (np.pi - half), 0.0, 1.0)

    def _reward_and_end(self):
        cfg, r = self.cfg, self.cfg.reward
        pos = self.model.position
        goal_distance = np.linalg.norm(self.goal - pos, axis=1)
        progress = self.prev_goal_distance - goal_distance
        if r.progress_form == "metres":
            r_e = np.clip(progress, -1.0, 1.0)
        else:
            r_e = progress / self.start_goal_distance
        self.prev_goal_distance = goal_distance.copy()  # infos keep their own copy
        # d_l: horizontal distance to the straight start-goal line (the height error has its own term)
        line = self.goal[:, :2] - self.start[:, :2]
        rel = pos[:, :2] - self.start[:, :2]
        length = np.linalg.norm(line, axis=1)
        cross = np.abs(line[:, 0] * rel[:, 1] - line[:, 1] * rel[:, 0])
        d_line = np.where(length > 1e-9, cross / np.maximum(length, 1e-9), np.linalg.norm(rel, axis=1))
        p_p = np.clip(d_line / r.line_scale, 0.0, 1.0) + 2.0 * np.abs(
            np.clip((pos[:, 2] - self.goal[:, 2]) / r.height_scale, -1.0, 1.0))
        d_o = self.obstacle_distance if r.obstacle_distance_source == "map" else self._depth_obstacle_distance()
        p_o = np.where(d_o < r.safe_distance,
                       1.0 - np.clip((d_o - r.crash_distance) / (r.safe_distance - r.crash_distance), 0.0, 1.0), 0.0)
        p_v = self._view_penalty()
        shaped = np.clip((r.eta_r * r_e - r.eta_p * p_p - r.eta_o * p_o - r.eta_v * p_v) / r.divisor, -1.0, 1.0)

        b = self.bounds
        crash = (self.obstacle_distance < r.crash_distance) | (pos[:, 2] < b[:, 2, 0])
        outside = ((pos[:, 0] < b[:, 0, 0]) | (pos[:, 0] > b[:, 0, 1]) | (pos[:, 1] < b[:, 1, 0])
                   | (pos[:, 1] > b[:, 1, 1]) | (pos[:, 2] > b[:, 2, 1]))
        success = goal_distance < cfg.episode.accept_radius
        reason = np.select([crash, outside, success], [CRASH, OUT_OF_AREA, SUCCESS], RUNNING)
        reward = np.select([reason == SUCCESS, (reason == CRASH) | (reason == OUT_OF_AREA)],
                           [r.goal_reward, r.crash_reward], shaped)
        terms = {"reward_progress": r_e, "penalty_path": p_p, "penalty_obstacle": p_o, "penalty_view": p_v,
                 "reward_shaped": shaped,
                 "obstacle_distance_used": d_o, "goal_distance": goal_distance, "line_distance": d_line}
        return reward, terms, {"end_reason": reason, "success": reason == SUCCESS}

    def _obs(self) -> dict:
        return {"depth": self.depth_u8.copy(), "state": self.state.copy()}

    def _privileged(self, idx: np.ndarray) -> dict:
        m = self.model
        return {
            "depth": self.clean_u8[idx].copy(),
            "state": self.clean_state[idx].copy(),
            "position": m.position[idx].copy(),
            "velocity": m.velocity[idx].copy(),
            "yaw": m.yaw[idx].copy(),
            "yaw_rate": m.yaw_rate[idx].copy(),
            "goal": self.goal[idx].copy(),
            "obstacle_distance": self.obstacle_distance[idx].copy(),
            "obstacle_bearing": self.obstacle_bearing[idx].copy(),
            "range_profile": self.camera.profile[idx].copy(),
        }


def _camera_world(world: World):
    """What the camera (and so `_nearest_obstacles`) gets for a world: its (K, 4) cylinder array when it holds only
    cylinders on the ground (the cylinder kernels alone, bit for bit as they always were), else the World itself
    (every kind packed by camera.pack_solids; a world with a mesh too, so that the camera finds its MeshScene)."""
    return world if world.has_extra_solids or world.mesh is not None else world.cylinders


# ------------------------------------------------------------------- nearest solid of every kind (numba)
#
# The packed kinds are those of BatchCamera (camera.pack_solids): cyl (K, 4) [x, y, r, h] on the ground, vcyl (M, 5)
# [x, y, r, z0, z1], box (B, 8) [x, y, sx/2, sy/2, cos, sin, z0, z1], ell (E, 6) [x, y, z, rx, ry, rz], padded per
# drone with counts. The formulas are World.nearest_obstacle's (dprl_flight/sim/world.py), one drone per outer
# iteration and no fastmath, so the distances agree with it to rounding (the ellipsoid's bisection runs to the
# float fixed point, where World's stops after 80 halvings: the same root).


@nb.njit(cache=True, nogil=True)
def _ellipsoid_distance(px, py, pz, e):
    """(distance, closest point x, y) from a point to the solid axis-aligned ellipsoid e [x, y, z, rx, ry, rz]."""
    cx, cy, cz = e[0], e[1], e[2]
    y0, y1, y2 = abs(px - cx), abs(py - cy), abs(pz - cz)
    r0, r1, r2 = e[3], e[4], e[5]
    if (y0 / r0) ** 2 + (y1 / r1) ** 2 + (y2 / r2) ** 2 <= 1.0:
        return 0.0, px, py
    q0, q1, q2 = r0 * r0, r1 * r1, r2 * r2
    lo = 0.0
    hi = max(r0, max(r1, r2)) * math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        f = (r0 * y0 / (mid + q0)) ** 2 + (r1 * y1 / (mid + q1)) ** 2 + (r2 * y2 / (mid + q2)) ** 2 - 1.0
        if f > 0.0:
            lo = mid
        else:
            hi = mid
    t = 0.5 * (lo + hi)
    x0, x1, x2 = q0 * y0 / (t + q0), q1 * y1 / (t + q1), q2 * y2 / (t + q2)
    d = math.sqrt((y0 - x0) ** 2 + (y1 - x1) ** 2 + (y2 - x2) ** 2)
    return d, cx + math.copysign(x0, px - cx), cy + math.copysign(x1, py - cy)


@nb.njit(cache=True, nogil=True)
def nearest_solids_kernel(cyl, ncyl, vcyl, nv, box, nbox, ell, nell, position, yaw, index, out_d, out_bearing):
    """For each drone index[i]: out_d[i] the distance from position (N, 3) to its nearest solid of any kind (inf if
    it has none), out_bearing[i] the heading-frame bearing (yaw (N,)) to that solid: towards its closest point, or
    towards its centre where the closest point lies straight above, below or at the drone (as the cylinder path
    does for every cylinder)."""
    for i in range(len(index)):
        n = index[i]
        px, py, pz = position[n, 0], position[n, 1], position[n, 2]
        best = math.inf
        bx, by = 0.0, 0.0  # the horizontal direction to the nearest solid
        for k in range(ncyl[n]):
            c = cyl[n, k]
            dx, dy = c[0] - px, c[1] - py
            dxy = max(math.sqrt(dx * dx + dy * dy) - c[2], 0.0)
            dz = max(pz - c[3], 0.0) + max(-pz, 0.0)
            d = math.sqrt(dxy * dxy + dz * dz)
            if d < best:
                best, bx, by = d, dx, dy
        for k in range(nv[n]):
            c = vcyl[n, k]
            dx, dy = c[0] - px, c[1] - py
            dxy = max(math.sqrt(dx * dx + dy * dy) - c[2], 0.0)
            dz = max(c[3] - pz, 0.0) + max(pz - c[4], 0.0)
            d = math.sqrt(dxy * dxy + dz * dz)
            if d < best:
                best, bx, by = d, dx, dy
        for k in range(nbox[n]):
            b = box[n, k]
            dx, dy = px - b[0], py - b[1]
            cs, sn = b[4], b[5]
            lx = cs * dx + sn * dy  # the drone in the box's own axes
            ly = -sn * dx + cs * dy
            qx = max(abs(lx) - b[2], 0.0)
            qy = max(abs(ly) - b[3], 0.0)
            qz = max(b[6] - pz, 0.0) + max(pz - b[7], 0.0)
            d = math.sqrt(qx * qx + qy * qy + qz * qz)
            if d < best:
                best = d
                ux = min(max(lx, -b[2]), b[2]) - lx  # to the closest point, in the box's axes
                uy = min(max(ly, -b[3]), b[3]) - ly
                if ux == 0.0 and uy == 0.0:  # above, below or inside the footprint: towards the centre
                    bx, by = -dx, -dy
                else:
                    bx, by = cs * ux - sn * uy, sn * ux + cs * uy
        for k in range(nell[n]):
            e = ell[n, k]
            ex, ey, ez = px - e[0], py - e[1], pz - e[2]
            # the ellipsoid lies within the sphere of its largest radius: no closer than that sphere
            if math.sqrt(ex * ex + ey * ey + ez * ez) - max(e[3], max(e[4], e[5])) >= best:
                continue
            d, qx, qy = _ellipsoid_distance(px, py, pz, e)
            if d < best:
                best = d
                ux, uy = qx - px, qy - py
                if abs(ux) <= 1e-12 and abs(uy) <= 1e-12:
                    bx, by = -ex, -ey
                else:
                    bx, by = ux, uy
        out_d[i] = best
        b = math.atan2(by, bx) - yaw[n]
        out_bearing[i] = (b + math.pi) % (2.0 * math.pi) - math.pi
