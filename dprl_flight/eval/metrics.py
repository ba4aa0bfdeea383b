"""The paper's metrics over evaluation episodes: SR (success rate), ASSE (average steps of successful episodes),
AER (average episode reward), plus the crash / out-of-area / timeout rates and the clearance of the successful
flights (their closest approach to an obstacle surface, averaged: a policy that succeeds by skimming obstacles at 1.1 m
is one gust away from a crash, which SR alone does not show).

`evaluate_policy` runs a policy on a fixed set of worlds with a fixed seed, so successive evaluations of a training
run see the same goals and noise draws and their figures are comparable.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from dprl_flight.config import Config
from dprl_flight.sim.env import END_REASONS, NavVectorEnv
from dprl_flight.sim.world import World


def summarize(episodes: list[tuple]) -> dict:
    """episodes: (end reason, length, return[, closest obstacle distance]) -> SR, ASSE, AER, the rates of the other
    endings and, when the distances are given, `clearance`: the mean closest approach of the successful episodes."""
    n = len(episodes)
    if n == 0:
        return {"episodes": 0, "sr": float("nan"), "asse": float("nan"), "aer": float("nan")}
    reasons = [e[0] for e in episodes]
    success_steps = [e[1] for e in episodes if e[0] == "success"]
    out = {
        "episodes": n,
        "sr": reasons.count("success") / n,
        "asse": float(np.mean(success_steps)) if success_steps else float("nan"),
        "aer": float(np.mean([e[2] for e in episodes])),
    }
    for reason in ("crash", "out_of_area", "timeout"):
        out[f"{reason}_rate"] = reasons.count(reason) / n
    if all(len(e) > 3 for e in episodes):
        closest = [e[3] for e in episodes if e[0] == "success"]
        out["clearance"] = float(np.mean(closest)) if closest else float("nan")
    return out


def evaluate_policy(policy: Callable[[dict, dict], np.ndarray], cfg: Config, worlds: list[World],
                    episodes_per_world: int, seed: int, keep_episodes: bool = False) -> dict:
    """Run `policy(obs, privileged) -> actions` for `episodes_per_world` episodes in each world (in parallel).
    keep_episodes: also return `per_episode`, one dict per episode keyed by (world, k) (the k-th episode in that
    world: with the same worlds and seed, the same goal in every evaluation), for paired comparisons."""
    env = NavVectorEnv(dataclasses.replace(cfg, seed=seed), worlds=worlds)
    obs, info = env.reset()
    done_count = np.zeros(len(worlds), dtype=np.int64)
    closest = np.full(len(worlds), np.inf)
    episodes, keys = [], []
    while (done_count < episodes_per_world).any():
        obs, _, term, trunc, info = env.step(policy(obs, info["privileged"]))
        # the distances of this step, before the autoreset of the drones that just finished
        closest = np.minimum(closest, info.get("final_privileged", info["privileged"])["obstacle_distance"])
        for i in np.flatnonzero(term | trunc):
            if done_count[i] < episodes_per_world:  # later episodes of fast worlds would bias the mix
                episodes.append((END_REASONS[int(info["end_reason"][i])], int(info["episode_length"][i]),
                                 float(info["episode_return"][i]), float(closest[i])))
                keys.append((int(i), int(done_count[i])))
            done_count[i] += 1
            closest[i] = np.inf
    out = summarize(episodes)
    if keep_episodes:
        out["per_episode"] = [{"world": w, "k": k, "end": e[0], "steps": e[1], "return": e[2], "closest": e[3]}
                              for (w, k), e in zip(keys, episodes)]
    return out


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95 % for z = 1.96): unlike the normal approximation it stays
    inside [0, 1] and is honest at rates near 0 or 1 and small n."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(a: list[float], b: list[float], z: float = 1.96) -> tuple[float, float, float]:
    """Mean of b - a over paired episodes with its normal-approximation interval: (mean, lo, hi)."""
    d = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
    if len(d) < 2:
        return float("nan"), float("nan"), float("nan")
    half = z * d.std(ddof=1) / math.sqrt(len(d))
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)
