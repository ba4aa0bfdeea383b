"""What each part of the learner gets: the actor's inputs and the critic's privileged inputs, from env outputs.

Buffer fields (numpy, one row per transition):
    depth        uint8 (1, H, W)  noisy depth, the actor's image (every mode)
    state        float32 (S,)     noisy self-state, the actor's vector (every mode; S = 8, or 6 for `planar6`)
    clean_depth  uint8 (1, H, W)  noise-free depth                    (critic: clean, clean+noisy)
    clean_state  float32 (S,)     noise-free self-state               (critic: clean, clean+noisy, compact)
    priv         float32 (W + 3,) map features: the clean range profile / max_range per image column, and the
                                  nearest obstacle as (distance / safe_distance clipped to [0, 2], cos, sin of its
                                  bearing in the heading frame)                       (critic: compact)
    noisy_profile float32 (W,)    per image column, the nearest range in the upper half of the *noisy* depth image
                                  / max_range: what `priv`'s profile says, read from the actor's own sensor
                                  (critic: noisy-compact; no map information)
"""

from __future__ import annotations

import numpy as np

from dprl_flight.config import Config
from dprl_flight.learn.critic_modes import CRITIC_MODES
from dprl_flight.observation import state_dim

ACTOR_FIELDS = ("depth", "state")
VECTOR_FEATURES = ("priv", "noisy_profile")  # the critic-only vector inputs (beside the states)


def priv_dim(cfg: Config) -> int:
    return cfg.camera.width + 3


def critic_vector_dim(cfg: Config) -> int:
    """Width of an `mlp` critic's non-state vector input (`priv` or `noisy_profile`); 0 for a mode without one."""
    shapes = buffer_fields(cfg)
    extra = [k for k in CRITIC_MODES[cfg.train.privileged].inputs if k in VECTOR_FEATURES]
    return sum(shapes[k][0][0] for k in extra)


def buffer_fields(cfg: Config) -> dict[str, tuple[tuple[int, ...], type]]:
    """The fields the buffer stores for the configured critic mode (the clean copies only where needed)."""
    c = cfg.camera
    shapes = {
        "depth": ((1, c.height, c.width), np.uint8),
        "state": ((state_dim(cfg),), np.float32),
        "clean_depth": ((1, c.height, c.width), np.uint8),
        "clean_state": ((state_dim(cfg),), np.float32),
        "priv": ((priv_dim(cfg),), np.float32),
        "noisy_profile": ((c.width,), np.float32),
    }
    names = dict.fromkeys(ACTOR_FIELDS + CRITIC_MODES[cfg.train.privileged].inputs)
    return {name: shapes[name] for name in names}


def privileged_features(privileged: dict, cfg: Config) -> np.ndarray:
    """(N, W + 3) map features from the env's privileged observation (see the module docstring)."""
    profile = np.asarray(privileged["range_profile"], dtype=np.float32) / cfg.camera.max_range
    dist = np.clip(np.asarray(privileged["obstacle_distance"]) / cfg.reward.safe_distance, 0.0, 2.0)
    bearing = np.asarray(privileged["obstacle_bearing"])
    return np.concatenate([profile, np.stack([dist, np.cos(bearing), np.sin(bearing)], axis=1)],
                          axis=1).astype(np.float32)


def noisy_profile(depth_u8: np.ndarray) -> np.ndarray:
    """(N, W) nearest range per column / max_range from (N, 1, H, W) uint8 depth, upper half only (at and above the
    horizon, where the ground is not seen): 1 - max(u8) / 255 (the encoding is near = 255)."""
    h = depth_u8.shape[-2]
    return (1.0 - depth_u8[:, 0, : h // 2].max(axis=1).astype(np.float32) / np.float32(255.0)).astype(np.float32)


def transition_fields(obs: dict, privileged: dict, cfg: Config, index=None) -> dict[str, np.ndarray]:
    """Buffer rows for the configured mode from an env step's actor observation and privileged observation."""
    sel = slice(None) if index is None else index
    wanted = buffer_fields(cfg)
    out = {}
    if "depth" in wanted:
        out["depth"] = obs["depth"][sel]
        out["state"] = obs["state"][sel]
    if "clean_depth" in wanted:
        out["clean_depth"] = privileged["depth"][sel]
    if "clean_state" in wanted:
        out["clean_state"] = privileged["state"][sel]
    if "noisy_profile" in wanted:
        out["noisy_profile"] = noisy_profile(obs["depth"][sel])
    if "priv" in wanted:
        out["priv"] = privileged_features({k: v[sel] for k, v in privileged.items()}, cfg)
    return out
