"""The observation contract, shared by the simulator and the flight bridge so that sim and flight cannot drift.

Depth: float32 metres (planar depth) -> uint8 with near = 255 and max_range (or beyond) = 0, the official
code's encoding; the network sees uint8 / 255. Self-state (8, float32, each in [-1, 1]):
[dx, dy, dz] to the goal divided by goal_scale, [vx, vy, vz] divided by the action ranges, the yaw deviation
to the goal bearing divided by yaw_deviation_scale (saturating), the yaw rate divided by its range. Vectors are
in the action frame (`heading`: yaw-rotated; `world`: world axes), z up.
"""

from __future__ import annotations

import numpy as np

from dprl_flight import frames
from dprl_flight.config import Config

STATE_DIM = 8
STATE_FIELDS = ("goal_dx", "goal_dy", "goal_dz", "vx", "vy", "vz", "yaw_deviation", "yaw_rate")


def encode_depth(depth_m, max_range: float) -> np.ndarray:
    """Planar depth in metres -> uint8, 0 m -> 255, >= max_range -> 0 (round half up).

    float32 throughout, in this order, so that the simulator's numba kernel (noise._encode) rounds identically.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    scale = np.float32(255.0 / max_range)
    e = np.float32(255.0) - np.minimum(np.maximum(d, np.float32(0.0)) * scale, np.float32(255.0))
    return (e + np.float32(0.5)).astype(np.int32).astype(np.uint8)


def decode_depth(depth_u8, max_range: float) -> np.ndarray:
    """uint8 depth -> float32 metres (the inverse of encode_depth up to its 0.2 m quantisation at 50 m)."""
    return ((1.0 - np.asarray(depth_u8, dtype=np.float32) / 255.0) * max_range).astype(np.float32)


def depth_to_network(depth_u8) -> np.ndarray:
    """uint8 depth -> the network's float input in [0, 1] (near = 1)."""
    return np.asarray(depth_u8, dtype=np.float32) / 255.0


def state_scales(cfg: Config) -> np.ndarray:
    """Divisors that map the physical self-state to [-1, 1] (before saturation)."""
    d, o = cfg.dynamics, cfg.observation
    vxy, _, vz, yaw_rate = d.action_high
    return np.array([*o.goal_scale, vxy, vxy, vz, o.yaw_deviation_scale, yaw_rate],
                    dtype=np.float64)


def build_state(position, velocity, yaw, yaw_rate, goal, cfg: Config) -> np.ndarray:
    """Normalised self-state (N, 8) float32 from world-frame (ENU, z up) vehicle state and goal; no noise.

    position, velocity, goal: (N, 3) or (3,); yaw, yaw_rate: (N,) or scalars (radians, counter-clockwise).
    """
    position = np.atleast_2d(np.asarray(position, dtype=np.float64))
    velocity = np.atleast_2d(np.asarray(velocity, dtype=np.float64))
    goal = np.atleast_2d(np.asarray(goal, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    yaw_rate = np.atleast_1d(np.asarray(yaw_rate, dtype=np.float64))
    offset = goal - position
    if cfg.dynamics.action_frame == "heading":
        offset = frames.world_to_heading(offset, yaw)
        velocity = frames.world_to_heading(velocity, yaw)
    bearing = np.arctan2(goal[:, 1] - position[:, 1], goal[:, 0] - position[:, 0])
    yaw_dev = frames.wrap_angle(bearing - yaw)
    raw = np.concatenate([offset, velocity, yaw_dev[:, None], yaw_rate[:, None]], axis=1)
    return np.clip(raw / state_scales(cfg), -1.0, 1.0).astype(np.float32)
