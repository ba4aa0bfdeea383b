"""Demonstrations (train.demonstrations): the map-building planner as a teacher, recorded as ordinary transitions.

The planner (dprl_flight/eval/planner.py) flies the run's own envs (the training worlds, the training noise) on
exactly what the actor sees (noisy depth and state) plus the goal, at ~100 % success in the paper's forests. Every
step is stored with all the fields the run's buffer stores (the actor's noisy observations and the critic's
privileged ones), so a demonstration is a transition like any other; they live in a ReplayBuffer of their own, sized
so that nothing is overwritten, and the learner draws `train.demo_ratio` of each batch from it (RLPD's symmetric
sampling), optionally with a behaviour-cloning term on those rows (train.bc_weight, TD3+BC). The learned actor never
needs the planner: it still flies on depth + state alone.

Each env flies ceil(N / num_envs) episodes (an env that is done with its share steps on, unrecorded, until the
others are), so every stream's ring holds its episodes whole.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from pathlib import Path

import numpy as np

from dprl_flight.config import Config
from dprl_flight.learn.buffer import ReplayBuffer
from dprl_flight.learn.collectors import RolloutWorker, training_worlds
from dprl_flight.learn.features import buffer_fields
from dprl_flight.observation import action_dim

FILE_NAME = "demonstrations.npz"


def _share(cfg: Config) -> int:
    """Episodes each env flies."""
    return math.ceil(cfg.train.demonstrations / cfg.train.num_envs)


def empty_buffer(cfg: Config, seed: int = 0) -> ReplayBuffer:
    """The demonstration buffer a run of `cfg` fills: per stream, room for its share of episodes at their longest
    (an episode of L steps takes L + 1 slots, its first observation to its final one) and the first observation of
    the episode after its last, so that nothing is overwritten."""
    t = cfg.train
    ring = _share(cfg) * (cfg.episode.max_steps + 1) + 2
    return ReplayBuffer(ring * t.num_envs, t.num_envs, buffer_fields(cfg), action_dim(cfg), seed=seed)


def collect_demonstrations(cfg: Config, seed: int, progress: bool = False) -> tuple[ReplayBuffer, dict]:
    """train.demonstrations planner episodes in the training worlds; returns the buffer and what was flown
    (episodes, transitions, success rate, end reasons, seconds)."""
    from dprl_flight.eval.planner import MapBuildingPlanner

    t0 = time.perf_counter()
    t = cfg.train
    planner = MapBuildingPlanner(cfg)
    worker = RolloutWorker(cfg, training_worlds(cfg), 0, seed)
    buffer = empty_buffer(cfg, seed)
    share = _share(cfg)
    flown = np.zeros(t.num_envs, np.int64)  # finished episodes per env
    ends: Counter = Counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=share * t.num_envs, unit="demo", desc="demonstrations", dynamic_ncols=True)
    teacher = lambda obs, priv: planner(obs, {"goal": priv["goal"]})
    steps = 0
    while (flown < share).any():
        recording = flown < share  # at this step's start: an env past its share steps on unrecorded
        chunk = worker.run(1, random=False, act=teacher)
        steps += 1
        chunk.ingest(buffer, keep=recording)
        for idx, record in _finished(chunk):
            if recording[idx]:
                flown[idx] += 1
                ends[record.end_reason] += 1
                if bar is not None:
                    bar.update(1)
        if steps > 10 * share * (cfg.episode.max_steps + 1):
            raise RuntimeError("demonstrations: the planner's episodes never end (episode.max_steps not enforced?)")
    if bar is not None:
        bar.close()
    episodes = int(flown.sum())
    info = {"episodes": episodes, "transitions": int(len(buffer)), "steps": steps,
            "success_rate": ends.get("success", 0) / episodes, "end_reasons": dict(ends),
            "seconds": round(time.perf_counter() - t0, 2)}
    return buffer, info


def _finished(chunk):
    """(env index, EpisodeRecord) of the episodes a one-step chunk finished, in env order."""
    done = np.flatnonzero(np.asarray(chunk.terminated[0]) | np.asarray(chunk.truncated[0]))
    return list(zip(done.tolist(), chunk.episodes))


def save(buffer: ReplayBuffer, run_dir: Path) -> Path:
    path = Path(run_dir) / FILE_NAME
    buffer.save(path)
    return path


def load(cfg: Config, run_dir: Path, seed: int = 0) -> ReplayBuffer | None:
    """The run's saved demonstrations, checked against the buffer `cfg` would fill; None when there is no file."""
    path = Path(run_dir) / FILE_NAME
    if not path.exists():
        return None
    return ReplayBuffer.load(path, expect=empty_buffer(cfg, seed))
