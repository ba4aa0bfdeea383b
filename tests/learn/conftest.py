"""Shared tiny training config for the learner tests: an obstacle-free task with a 20x16 camera that the compact
critic learns to 100 % held-out success in ~2 400 env steps (~10 s on an idle 2-core machine) at seed 0 with one
torch thread, which makes the run deterministic. TD3 on so small a budget is seed-sensitive (measured: about half of
the seeds reach 100 % by 3 000 steps, some collapse again), so the learning test pins the seed rather than
pretending the method learns this in 1 000 updates every time."""

from __future__ import annotations

import numpy as np
import pytest

from dprl_flight.config import load_config

TINY = [
    "world.num_obstacles=0", "world.goal_circle_radius=12", "episode.max_steps=60",
    "camera.width=20", "camera.height=16", "camera.capture_width=40", "camera.capture_height=32",
    "train.privileged=compact", "train.num_envs=4", "train.total_steps=2400", "train.learning_starts=400",
    "train.batch_size=64", "train.buffer_size=4000", "train.eval_interval=100000", "train.eval_episodes=20",
    "train.eval_worlds=4", "train.eval_train_world=false", "train.checkpoint_interval=100000",
    "train.log_interval=400", "train.updates_per_step=2", "train.bf16=false",
    # One learner thread: the verified numbers (and speed) are with one thread, and on a 2-core machine shared with
    # another job two torch threads oversubscribe the cores (~10x slower) and change the float reductions.
    "train.torch_threads=1",
]


def tiny_config(*extra: str):
    """The tiny config with `extra` overrides applied last."""
    return load_config(None, [*TINY, *extra])


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """Trainer(cfg) sets torch's process-wide thread count; give each test the count it started with."""
    import torch

    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture
def tiny():
    return tiny_config


def hand_batch(cfg, n: int = 8, depth: int = 0, clean_depth: int = 255, state: float = -0.5,
               clean_state: float = 0.5, priv: float = 0.25, reward=None, terminated=None, seed: int = 0):
    """A ReplayBuffer.sample-shaped batch holding every field (whatever the mode stores), each a constant."""
    c = cfg.camera
    rng = np.random.default_rng(seed)

    def obs():
        return {
            "depth": np.full((n, 1, c.height, c.width), depth, np.uint8),
            "state": np.full((n, 8), state, np.float32),
            "clean_depth": np.full((n, 1, c.height, c.width), clean_depth, np.uint8),
            "clean_state": np.full((n, 8), clean_state, np.float32),
            "priv": np.full((n, c.width + 3), priv, np.float32),
            "noisy_profile": np.full((n, c.width), 1.0 - depth / 255.0, np.float32),
        }

    from dprl_flight.learn.buffer import Batch
    from dprl_flight.learn.td3 import ActionScale

    action = ActionScale(cfg).random(rng, n).astype(np.float32)
    return Batch(obs=obs(), next_obs=obs(), action=action,
                 reward=np.asarray(reward if reward is not None else rng.normal(size=n), np.float32),
                 terminated=np.asarray(terminated if terminated is not None else np.zeros(n), np.float32),
                 index=np.arange(n))


@pytest.fixture
def make_batch():
    return hand_batch
