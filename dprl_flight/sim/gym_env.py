"""A single-drone gymnasium.Env over NavVectorEnv, registered as ``dprl_flight/Nav-v0``.

For Stable-Baselines3 or CleanRL users: ``gymnasium.make("dprl_flight/Nav-v0")`` after ``import dprl_flight``.
Keyword arguments: ``config`` (a Config, or a path to a TOML/YAML file), ``world`` (a World or a world file path;
default: the paper generator at the config's seed) and ``overrides`` (``["reward.eta_r=5", ...]``).
The info dict carries the reward terms, ``end_reason`` and the privileged observation of the one drone.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from dprl_flight.config import Config, load_config
from dprl_flight.sim.env import END_REASONS, NavVectorEnv, action_space, observation_space
from dprl_flight.sim.world import World, load_world


def _single(value):
    if isinstance(value, dict):
        return {k: _single(v) for k, v in value.items()}
    if isinstance(value, np.ndarray) and value.ndim >= 1:
        return value[0]
    return value


class NavEnv(gym.Env):
    """One drone, one world; the batch env's arrays with the batch axis removed."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: Config | str | Path | None = None, world: World | str | Path | None = None,
                 overrides=(), render_mode: str | None = None):
        if config is None or isinstance(config, (str, Path)):
            config = load_config(config, overrides)
        elif overrides:
            raise ValueError("overrides apply to a config file; pass a Config already overridden instead")
        if isinstance(world, (str, Path)):
            world = load_world(world)
        self._vec = NavVectorEnv(config, worlds=None if world is None else [world], num_envs=1, autoreset=False)
        self.config = config
        self.observation_space = observation_space(config)
        self.action_space = action_space(config)
        self.render_mode = render_mode
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self._vec.reset(seed=seed)
        self._done = False
        return _single(obs), _single(info)

    def step(self, action):
        if self._done:
            raise RuntimeError("the episode has ended: call reset()")
        obs, reward, terminated, truncated, info = self._vec.step(np.asarray(action, dtype=np.float64)[None])
        self._done = bool(terminated[0] or truncated[0])
        info = _single(info)
        info["end_reason"] = END_REASONS[int(info["end_reason"])]
        return _single(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def render(self):
        """The clean depth image as an RGB array (near = bright)."""
        depth = self._vec.clean_u8[0, 0]
        return np.repeat(depth[:, :, None], 3, axis=2)
