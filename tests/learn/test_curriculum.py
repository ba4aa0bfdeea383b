"""The obstacle-density curriculum levels up on recent success, and world swaps wait for each env's next episode."""

import numpy as np

from dprl_flight.config import load_config
from dprl_flight.learn.collectors import Curriculum, EpisodeRecord
from dprl_flight.sim.env import NavVectorEnv
from dprl_flight.sim.world import generate_world


def test_curriculum_levels_up_on_recent_success():
    cfg = load_config(None, ["train.curriculum=true", "train.curriculum_levels=[0, 10, 20]",
                             "train.curriculum_success=0.8", "train.num_envs=2"])
    cur = Curriculum(cfg, window=10)
    assert [len(w.cylinders) for w in cur.worlds()] == [0, 0]
    ok, crash = EpisodeRecord("success", 10, 1.0), EpisodeRecord("crash", 5, -5.0)
    assert not cur.observe([ok] * 7 + [crash] * 3)  # 70 % < 80 %
    assert cur.level == 0
    assert cur.observe([EpisodeRecord("success", 10, 1.0)] * 10)  # the last 10: 100 %
    assert cur.level == 1 and [len(w.cylinders) for w in cur.worlds()] == [10, 10]
    assert not cur.observe([EpisodeRecord("success", 10, 1.0)] * 9)  # a new level starts with an empty window
    assert cur.observe([EpisodeRecord("success", 10, 1.0)])
    assert cur.level == 2
    assert not cur.observe([EpisodeRecord("success", 10, 1.0)] * 20)  # no level beyond the last
    assert cur.level == 2


def test_set_world_takes_effect_at_the_next_reset():
    cfg = load_config(None, ["episode.max_steps=3"])
    empty = generate_world("paper", 1, cfg.world)
    empty.cylinders = np.zeros((0, 4))
    env = NavVectorEnv(cfg, worlds=[empty, empty])
    env.reset(seed=0)
    dense = generate_world("paper", 2, cfg.world)
    env.set_world(0, dense)
    env.step(np.zeros((2, 4)))
    assert env.camera.ncyl[0] == 0  # mid-episode: unchanged
    for _ in range(2):
        env.step(np.zeros((2, 4)))  # the third step truncates and resets
    assert env.camera.ncyl[0] == len(dense.cylinders) and env.camera.ncyl[1] == 0
    assert env.worlds[0] is dense
