"""NavVectorEnv with boxes, ellipsoids and raised cylinders (issue 35, docs/worlds.md): collisions and the privileged
nearest-obstacle distance agree with World.nearest_obstacle (the exact reference) for every kind, a drone flying
into a wall, a beam or a crown crashes where that distance says and one flying under them does not, the camera gets
the World, and a mixed-world episode runs; a cylinder-only world keeps the cylinder path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dprl_flight.config import Config
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.env import CRASH, RUNNING, SUCCESS, NavVectorEnv
from dprl_flight.sim.world import World, validate_world

BOUNDS = [[-20.0, 60.0], [-30.0, 30.0], [0.2, 15.0]]
START = np.array([0.0, 0.0, 2.0])
GOAL = np.array([40.0, 0.0, 2.0])


def yard() -> World:
    """Two walls with a 4 m gap at x = 20, a beam over the gap (z 3.5..4), a yawed shed, a crown over the line
    beyond the walls (z 4.5..7.5), a raised cylinder (a branch) and a trunk."""
    return validate_world(World(
        cylinders=np.array([[30.0, 8.0, 0.3, 5.0], [28.0, -8.0, 0.2, 4.0]]),
        cylinder_base=np.array([0.0, 3.0]),
        boxes=np.array([[20.0, -7.0, 0.3, 10.0, 0.0, 0.0, 3.0],
                        [20.0, 7.0, 0.3, 10.0, 0.0, 0.0, 3.0],
                        [20.0, 0.0, 0.5, 4.0, 0.0, 3.5, 4.0],
                        [8.0, 12.0, 4.0, 2.0, 30.0, 0.0, 2.5]]),
        ellipsoids=np.array([[30.0, 0.0, 6.0, 2.0, 3.0, 1.5], [10.0, -10.0, 2.0, 1.5, 1.5, 1.5]]),
        bounds=BOUNDS, start=START, goal=GOAL, name="yard"))


def _cfg(**kw) -> Config:
    cfg = Config()
    for key, value in kw.items():
        group, name = key.split("__")
        setattr(getattr(cfg, group), name, value)
    return cfg


def test_the_camera_gets_the_world_and_a_cylinder_world_keeps_the_cylinder_path():
    w = yard()
    env = NavVectorEnv(Config(), worlds=[w])
    assert env.camera.has_extra_solids and env.camera.nbox[0] == 4 and env.camera.nell[0] == 2
    assert env.camera.nvcyl[0] == 1 and env.camera.ncyl[0] == 1
    obs, info = env.reset(seed=0)
    pose = np.concatenate([info["privileged"]["position"][0], info["privileged"]["yaw"][:1]])
    np.testing.assert_array_equal(env.camera.depth[0], render_depth(w, pose, env.cfg.camera))
    plain = World(cylinders=w.cylinders, bounds=BOUNDS, start=START, goal=GOAL)
    env2 = NavVectorEnv(Config(), worlds=[plain])
    assert not env2.camera.has_extra_solids and env2.camera.ncyl[0] == 2


def test_flying_into_the_wall_crashes_where_the_world_distance_says():
    # at y = 3 the drone meets the wall at y in [2, 12] face on
    w = yard()
    pos, (dist, idx), reasons, _ = _fly_from(w, [0.0, 3.0, 2.0])
    assert reasons[-1] == CRASH and np.all(reasons[:-1] == RUNNING)
    assert dist[-1] < 1.0 and np.all(dist[:-1] >= 1.0)
    assert w.solid_name(idx[-1]) == "boxes[1]"
    assert pos[-1, 0] == pytest.approx(20.0 - 0.15 - 1.0, abs=0.25)  # within a step (0.2 m) of the 1 m contact


def _fly_from(world: World, start, speed: float = 2.0, max_steps: int = 400):
    """One drone from `start` straight along +x (the goal's heading) at `speed`, checking the privileged distance
    against the world's at every step; returns the positions after each step, (World.nearest_obstacle there) and
    each step's end reason."""
    start = np.asarray(start, dtype=np.float64)
    w = World(cylinders=world.cylinders, cylinder_base=world.cylinder_base, boxes=world.boxes,
              ellipsoids=world.ellipsoids, bounds=world.bounds, start=start,
              goal=np.array([45.0, start[1], start[2]]), name=world.name)
    env = NavVectorEnv(_cfg(episode__max_steps=max_steps), worlds=[w], autoreset=False)
    env.reset(seed=0)
    positions, reasons = [], []
    for _ in range(max_steps):
        _, _, term, trunc, info = env.step(np.array([[speed, 0.0, 0.0, 0.0]]))
        positions.append(info["privileged"]["position"][0].copy())
        reasons.append(int(info["end_reason"][0]))
        np.testing.assert_allclose(info["privileged"]["obstacle_distance"][0],
                                   w.nearest_obstacle(positions[-1])[0][0], rtol=0, atol=1e-9)
        if term[0] or trunc[0]:
            break
    positions = np.array(positions)
    return positions, w.nearest_obstacle(positions), np.array(reasons), env


def test_flying_under_the_beam_passes_and_into_it_crashes():
    w = yard()
    # z 2: 1.5 m under the beam (z0 3.5), 2 m from each wall: through the gap, then under the crown (z0 4.5)
    pos, (dist, _), reasons, _ = _fly_from(w, [0.0, 0.0, 2.0])
    assert np.all(reasons[:-1] == RUNNING) and reasons[-1] == SUCCESS
    assert np.all(dist >= 1.0) and pos[:, 0].max() > 38.0
    assert dist.min() < 2.6  # it did pass close under the beam and the crown
    # z 3: 0.5 m under the beam: a crash at the beam, where the world distance first drops below 1 m
    pos, (dist, idx), reasons, _ = _fly_from(w, [0.0, 0.0, 3.0])
    assert reasons[-1] == CRASH and np.all(reasons[:-1] == RUNNING)
    assert dist[-1] < 1.0 and np.all(dist[:-1] >= 1.0)
    assert w.solid_name(idx[-1]) == "boxes[2]"


def test_flying_into_the_crown_crashes_and_under_it_passes():
    w = yard()
    w.boxes = w.boxes[:2]  # no beam: the crown is the first thing on the line at z 6
    pos, (dist, idx), reasons, _ = _fly_from(w, [0.0, 0.0, 6.0])
    assert reasons[-1] == CRASH and np.all(reasons[:-1] == RUNNING)
    assert dist[-1] < 1.0 and np.all(dist[:-1] >= 1.0)
    assert w.solid_name(idx[-1]) == "ellipsoids[0]"
    assert pos[-1, 0] == pytest.approx(30.0 - 2.0 - 1.0, abs=0.25)
    pos, (dist, _), reasons, _ = _fly_from(w, [0.0, 0.0, 3.2])  # crown bottom at 4.5: 1.3 m over the drone
    assert reasons[-1] == SUCCESS and np.all(dist >= 1.0)


def test_the_raised_cylinder_is_flown_under_and_the_bush_is_hit():
    w = yard()
    # along y = -8 beyond the wall's end: the branch (base 3) at x = 28 is 1.5 m above a drone at z 1.5
    pos, (dist, _), reasons, _ = _fly_from(w, [22.0, -8.0, 1.5])
    assert reasons[-1] == SUCCESS and np.all(dist >= 1.0) and pos[:, 0].max() > 28.5
    assert dist.min() == pytest.approx(1.5, abs=1e-6)
    pos, (dist, idx), reasons, _ = _fly_from(w, [22.0, -8.0, 2.5])  # 0.5 m under it
    assert reasons[-1] == CRASH and w.solid_name(idx[-1]) == "cylinders[1]" and np.all(dist[:-1] >= 1.0)
    # along y = -10 at z 2: into the bush (a 1.5 m sphere at x = 10)
    pos, (dist, idx), reasons, _ = _fly_from(w, [0.0, -10.0, 2.0])
    assert reasons[-1] == CRASH and w.solid_name(idx[-1]) == "ellipsoids[1]" and np.all(dist[:-1] >= 1.0)
    assert pos[-1, 0] == pytest.approx(10.0 - 1.5 - 1.0, abs=0.25)


def test_crash_and_privileged_distance_match_the_world_at_edges_and_corners():
    """Drones hovering at random points near every solid (corners and edges of the yawed shed and the walls,
    around the crown, under the branch): crash exactly where World.nearest_obstacle's distance is < 1 m, and the
    privileged distance is that distance."""
    w = yard()
    rng = np.random.default_rng(5)
    centres = np.concatenate([w.boxes[:, [0, 1]], w.ellipsoids[:, [0, 1]], w.cylinders[:, :2]])
    m, n = 8000, 256
    c = centres[rng.integers(0, len(centres), m)]
    cand = np.column_stack([c + rng.uniform(-6, 6, (m, 2)), rng.uniform(0.5, 8.0, m)])
    pts = cand[w.nearest_obstacle(cand)[0] < 2.0][:n]  # within 2 m of a solid: both sides of the 1 m contact
    assert len(pts) == n
    env = NavVectorEnv(Config(), worlds=[w], num_envs=n)
    env.reset(seed=0)
    env.model.position[:] = pts
    env.model.velocity[:] = 0.0
    _, _, term, _, info = env.step(np.zeros((n, 4)))
    final = np.where(term[:, None], info["final_privileged"]["position"], info["privileged"]["position"])
    d_env = np.where(term, info["final_privileged"]["obstacle_distance"], info["privileged"]["obstacle_distance"])
    d_world, _ = w.nearest_obstacle(final)
    np.testing.assert_allclose(d_env, d_world, rtol=0, atol=1e-9)
    crash = info["end_reason"] == CRASH
    np.testing.assert_array_equal(crash, d_world < 1.0)
    assert 20 < crash.sum() < n - 20  # both sides were exercised
    near = np.abs(d_world - 1.0) < 0.2
    assert near.sum() > 10  # and many close to the 1 m boundary


def test_privileged_distance_and_bearing_every_kind_hand_cases():
    w = yard()
    env = NavVectorEnv(Config(), worlds=[w], num_envs=5)
    env.reset(seed=0)
    pts = np.array([
        [18.0, 5.0, 2.0],    # 1.85 m in front of the wall's face (x 19.85): bearing along +x
        [8.0, 12.0, 4.0],    # 1.5 m over the shed's roof: straight above, bearing to the centre
        [30.0, 0.0, 2.0],    # 2.5 m under the crown (z 6 - 1.5 = 4.5)
        [34.0, 0.0, 6.0],    # 2 m beside the crown along +x
        [28.0, -8.0, 1.0],   # 2 m under the branch (base 3)
    ])
    env.model.position[:] = pts
    env.model.yaw[:] = 0.0
    env._sense(np.arange(5))
    d, _ = w.nearest_obstacle(pts)
    np.testing.assert_allclose(env.obstacle_distance, d, rtol=0, atol=1e-9)
    np.testing.assert_allclose(d, [1.85, 1.5, 2.5, 2.0, 2.0], atol=1e-9)
    assert env.obstacle_bearing[0] == pytest.approx(0.0, abs=1e-12)   # towards the wall's face, not its centre
    assert abs(env.obstacle_bearing[3]) == pytest.approx(math.pi, abs=1e-9)  # the crown is behind (-x)
    assert np.all(np.isfinite(env.obstacle_bearing)) and np.all(np.abs(env.obstacle_bearing) <= math.pi)
    env.model.yaw[:] = 0.5
    env._sense(np.arange(5))
    assert env.obstacle_bearing[0] == pytest.approx(-0.5, abs=1e-12)


def test_a_mixed_world_episode_runs_with_resets_and_no_nan():
    w = yard()
    n = 8
    cfg = _cfg(episode__max_steps=120)
    env = NavVectorEnv(cfg, worlds=[w], num_envs=n)
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    ends = {CRASH: 0, SUCCESS: 0}
    for _ in range(300):
        act = rng.uniform(-1, 1, (n, 4)) * np.array([3.0, 3.0, 1.0, 1.0])
        act[:, 0] = np.abs(act[:, 0]) + 1.0
        obs, reward, term, trunc, info = env.step(act)
        assert np.all(np.isfinite(reward)) and np.all(np.isfinite(info["privileged"]["obstacle_distance"]))
        assert np.all(np.isfinite(info["privileged"]["range_profile"]))
        for r in (CRASH, SUCCESS):
            ends[r] += int(np.count_nonzero(info["end_reason"] == r))
    assert ends[CRASH] > 0
    p = info["privileged"]
    np.testing.assert_allclose(p["obstacle_distance"], w.nearest_obstacle(p["position"])[0], rtol=0, atol=1e-9)
    for i in range(n):
        pose = np.concatenate([p["position"][i], p["yaw"][i:i + 1]])
        np.testing.assert_array_equal(env.camera.depth[i], render_depth(w, pose, cfg.camera))


def test_set_world_swaps_in_a_mixed_world_at_the_next_reset():
    plain = World(cylinders=np.array([[30.0, 8.0, 0.3, 5.0]]), bounds=BOUNDS, start=START, goal=GOAL)
    env = NavVectorEnv(_cfg(episode__max_steps=2), worlds=[plain, plain])
    env.reset(seed=0)
    assert not env.camera.has_extra_solids
    env.set_world(1, yard())
    env.step(np.zeros((2, 4)))
    assert not env.camera.has_extra_solids
    env.step(np.zeros((2, 4)))  # truncates and resets
    assert env.camera.has_extra_solids and env.camera.nbox[1] == 4 and env.camera.nbox[0] == 0
    env.model.position[:] = [[19.0, 5.0, 2.0], [19.0, 5.0, 2.0]]
    env._sense(np.arange(2))
    np.testing.assert_allclose(env.obstacle_distance, [plain.nearest_obstacle([19.0, 5.0, 2.0])[0][0],
                                                       yard().nearest_obstacle([19.0, 5.0, 2.0])[0][0]], atol=1e-9)
