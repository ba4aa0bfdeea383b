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


def batch_layout(worlds: list[World], episodes_per_world: int, batch: int = 20) -> tuple[list[World], int]:
    """(the world of each drone of the batch, copies per world): about `batch` drones in all."""
    copies = max(1, min(episodes_per_world, batch // len(worlds)))
    return [w for w in worlds for _ in range(copies)], copies


def run_episodes(policy: Callable, cfg: Config, worlds: list[World], episodes_per_world: int, seed: int,
                 batch: int = 20, record: bool = False, observer=None) -> list[dict]:
    """All episodes in one batch; per episode: world, k, end, steps, return, closest obstacle distance, goal,
    trajectory (T, 3) and speeds (T-1,), path length, mean / max speed; sorted by (world, k). `record`: also
    `ticks`, per policy decision the pose it was made at, the clean depth (metres), the actor's uint8 depth and
    state, and the action (for flight-log MCAP files: dprl_flight/eval/evaluate.py write_episode_logs).

    Each world gets `copies` drones (so that the batch has about `batch` drones: one world's 100 episodes run 20 at a
    time), each flying its share of the world's episodes in a row; episode k of a world is always flown by the same
    copy in the same place of its sequence, so the same worlds, counts and seed give every policy the same goals.

    `observer` (e.g. dprl_flight.eval.live.LiveEvaluation) is told of the batch as it runs: `started(env)` after the
    reset, `before_step(env, actions)` and `after_step(env, step_output)` around every step. It only reads."""
    drones, copies = batch_layout(worlds, episodes_per_world, batch)
    share = -(-episodes_per_world // copies)  # episodes per copy (the last copies may fly fewer)
    env = NavVectorEnv(dataclasses.replace(cfg, seed=seed), worlds=drones)
    obs, info = env.reset()
    if observer is not None:
        observer.started(env)
    n = len(drones)
    wanted = np.array([min(share, episodes_per_world - (i % copies) * share) for i in range(n)])
    done_count = np.zeros(n, dtype=np.int64)
    closest = np.full(n, np.inf)
    tracks: list[list] = [[env.model.position[i].copy()] for i in range(n)]
    speeds: list[list] = [[] for _ in range(n)]
    ticks: list[list] = [[] for _ in range(n)]
    episodes = []
    while (done_count < wanted).any():
        actions = policy(obs, info["privileged"])
        if record:
            priv = info["privileged"]
            for i in range(n):
                ticks[i].append({"position": priv["position"][i].copy(), "velocity": priv["velocity"][i].copy(),
                                 "yaw": float(priv["yaw"][i]), "yaw_rate": float(priv["yaw_rate"][i]),
                                 "depth_m": env.camera.depth[i].copy(), "depth_u8": obs["depth"][i:i + 1].copy(),
                                 "state": obs["state"][i:i + 1].copy(),
                                 "action": np.asarray(actions[i], dtype=np.float32).copy()})
        if observer is not None:
            observer.before_step(env, actions)
        out = env.step(actions)
        if observer is not None:
            observer.after_step(env, out)
        obs, _, term, trunc, info = out
        now = info.get("final_privileged", info["privileged"])  # before the autoreset of those that finished
        closest = np.minimum(closest, now["obstacle_distance"])
        for i in range(n):
            tracks[i].append(now["position"][i].copy())
            speeds[i].append(float(np.linalg.norm(now["velocity"][i])))
        for i in np.flatnonzero(term | trunc):
            if done_count[i] < wanted[i]:  # later episodes of fast drones would bias the mix
                traj = np.array(tracks[i])
                sp = np.array(speeds[i])
                episodes.append({
                    "world": int(i // copies), "k": int((i % copies) * share + done_count[i]),
                    "end": END_REASONS[int(info["end_reason"][i])], "steps": int(info["episode_length"][i]),
                    "return": float(info["episode_return"][i]), "closest": float(closest[i]),
                    "goal": now["goal"][i].tolist(),
                    "path_length": float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum()),
                    "mean_speed": float(sp.mean()), "max_speed": float(sp.max()), "trajectory": traj, "speeds": sp})
                if record:
                    episodes[-1]["ticks"] = ticks[i]
            ticks[i] = []
            done_count[i] += 1
            closest[i] = np.inf
            tracks[i] = [env.model.position[i].copy()]
            speeds[i] = []
    return sorted(episodes, key=lambda e: (e["world"], e["k"]))


def evaluate_policy(policy: Callable[[dict, dict], np.ndarray], cfg: Config, worlds: list[World],
                    episodes_per_world: int, seed: int, keep_episodes: bool = False, batch: int = 100) -> dict:
    """Run `policy(obs, privileged) -> actions` for `episodes_per_world` episodes in each world, up to `batch`
    episodes at once (run_episodes: each world's episodes spread over copies of it; the trainer's 100-episode
    evaluations run in one batch). keep_episodes: also return `per_episode`, one dict per episode keyed by
    (world, k) (the k-th episode in that world: with the same worlds and seed, the same goal in every evaluation)."""
    episodes = run_episodes(policy, cfg, worlds, episodes_per_world, seed, batch=batch)
    out = summarize([(e["end"], e["steps"], e["return"], e["closest"]) for e in episodes])
    if keep_episodes:
        out["per_episode"] = [{k: e[k] for k in ("world", "k", "end", "steps", "return", "closest")} for e in episodes]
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
