"""Experience collection: several environments (layouts, seeds) feeding the one central buffer.

One worker type, `RolloutWorker`, steps a NavVectorEnv of its envs with a CPU copy of the actor and returns a
`Chunk` of transitions; the three collectors only differ in where workers run:

- `InlineCollector` (default): one worker in the learner's process, stepped between updates.
- `AsyncCollector`: worker processes that collect while the learner updates, sending chunks over pipes and
  receiving actor weights every `weight_sync_interval` updates (pays when an env step is expensive).
- `RayCollector`: the same workers as Ray actors (`train.ray_address` joins a cluster; empty starts a local Ray).

All of them expose `collect(agent, learning) -> CollectResult` and `close()`. Streams (env indices) are global:
worker w's env j is stream `offset_w + j`, so the buffer keeps each env's observations in time order.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import queue
from dataclasses import dataclass, field

import numpy as np

from dprl_flight.config import Config, from_dict, to_dict
from dprl_flight.learn.features import transition_fields
from dprl_flight.sim.env import END_REASONS, NavVectorEnv
from dprl_flight.sim.world import World, generate_worlds, world_from_dict, world_to_dict


def training_worlds(cfg: Config) -> list[World]:
    t = cfg.train
    return generate_worlds(t.world_generator, [t.world_seed + i for i in range(t.num_envs)], cfg.world)


@dataclass
class Chunk:
    """T steps of M envs: arrays (T, M, ...) plus the first observations of episodes that began."""

    offset: int
    begins: list = field(default_factory=list)  # (t, env indices, fields): begin before step t's append
    action: list = field(default_factory=list)
    reward: list = field(default_factory=list)
    terminated: list = field(default_factory=list)
    truncated: list = field(default_factory=list)
    next_fields: list = field(default_factory=list)
    episodes: list = field(default_factory=list)  # (end reason, length, return)

    @property
    def transitions(self) -> int:
        return sum(len(a) for a in self.action)

    def ingest(self, buffer) -> None:
        begins = {}
        for t, idx, fields in self.begins:
            begins.setdefault(t, []).append((idx, fields))
        for t in range(len(self.action)):
            for idx, fields in begins.get(t, []):
                buffer.begin(self.offset + idx, fields)
            m = len(self.action[t])
            buffer.append(self.offset + np.arange(m), self.action[t], self.reward[t], self.terminated[t],
                          self.truncated[t], self.next_fields[t])
        for idx, fields in begins.get(len(self.action), []):
            buffer.begin(self.offset + idx, fields)


class RolloutWorker:
    """Steps its envs with its own actor copy (eval mode, fp32) and returns Chunks."""

    def __init__(self, cfg: Config, worlds: list[World], offset: int, seed: int):
        from dprl_flight.learn.td3 import ActionScale, make_actor

        self.cfg, self.offset = cfg, offset
        self.env = NavVectorEnv(dataclasses.replace(cfg, seed=seed), worlds=worlds)
        self.actor = make_actor(cfg).eval()
        self.scale = ActionScale(cfg)
        self.rng = np.random.default_rng(seed + 7919)
        self.obs = self.priv = None
        self.has_weights = False

    def set_weights(self, weights: dict) -> None:
        self.actor.load_state_dict(weights)
        self.has_weights = True

    def _policy(self, obs, random: bool) -> np.ndarray:
        from dprl_flight.learn.td3 import policy_actions

        if random or not self.has_weights:
            return self.scale.random(self.rng, self.env.num_envs)
        return policy_actions(self.actor, obs["depth"], obs["state"], self.scale, self.cfg.train.exploration_noise,
                              self.rng)

    def run(self, steps: int, random: bool) -> Chunk:
        chunk = Chunk(self.offset)
        if self.obs is None:
            self.obs, info = self.env.reset()
            self.priv = info["privileged"]
            chunk.begins.append((0, np.arange(self.env.num_envs), transition_fields(self.obs, self.priv, self.cfg)))
        for t in range(steps):
            action = self._policy(self.obs, random)
            obs, reward, term, trunc, info = self.env.step(action)
            done = term | trunc
            if done.any():
                final = transition_fields(info["final_obs"], info["final_privileged"], self.cfg)
                now = transition_fields(obs, info["privileged"], self.cfg)
                nxt = {k: np.where(_bcast(done, v), final[k], v) for k, v in now.items()}
                idx = np.flatnonzero(done)
                chunk.begins.append((t + 1, idx, {k: v[idx] for k, v in now.items()}))
                for i in idx:
                    chunk.episodes.append((END_REASONS[int(info["end_reason"][i])], int(info["episode_length"][i]),
                                           float(info["episode_return"][i])))
            else:
                nxt = transition_fields(obs, info["privileged"], self.cfg)
            chunk.action.append(action.astype(np.float32))
            chunk.reward.append(reward)
            chunk.terminated.append(term)
            chunk.truncated.append(trunc)
            chunk.next_fields.append(nxt)
            self.obs, self.priv = obs, info["privileged"]
        return chunk


def _bcast(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape((-1,) + (1,) * (like.ndim - 1))


@dataclass
class CollectResult:
    transitions: int
    episodes: list


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    """Split n envs into `parts` contiguous (offset, count) groups, none empty."""
    parts = max(1, min(parts, n))
    sizes = [n // parts + (i < n % parts) for i in range(parts)]
    return [(sum(sizes[:i]), s) for i, s in enumerate(sizes)]


class Curriculum:
    """Obstacle-density curriculum (the official code): every env starts at the first level's obstacle count and all
    move to the next level when the recent training success rate reaches `curriculum_success`."""

    def __init__(self, cfg: Config, window: int = 50, level: int = 0):
        self.cfg, self.level, self.window = cfg, level, window
        self.recent: list[bool] = []

    def worlds(self) -> list[World]:
        t = self.cfg.train
        world_cfg = dataclasses.replace(self.cfg.world, num_obstacles=t.curriculum_levels[self.level])
        return generate_worlds(t.world_generator, [t.world_seed + i for i in range(t.num_envs)], world_cfg)

    def observe(self, episodes: list) -> bool:
        """Record finished episodes; True when the level went up (the caller swaps the worlds)."""
        self.recent = (self.recent + [e[0] == "success" for e in episodes])[-self.window:]
        t = self.cfg.train
        if (self.level + 1 < len(t.curriculum_levels) and len(self.recent) >= self.window
                and np.mean(self.recent) >= t.curriculum_success):
            self.level += 1
            self.recent = []
            return True
        return False


class InlineCollector:
    """The batch env stepped in the learner's process: one step of every env per `collect` call."""

    def __init__(self, cfg: Config, buffer, seed: int, curriculum_level: int = 0):
        self.buffer = buffer
        self.curriculum = Curriculum(cfg, level=curriculum_level) if cfg.train.curriculum else None
        worlds = self.curriculum.worlds() if self.curriculum else training_worlds(cfg)
        self.worker = RolloutWorker(cfg, worlds, 0, seed)

    def collect(self, agent, learning: bool) -> CollectResult:
        if learning:
            if agent.device.type == "cpu":
                self.worker.actor = agent.actor  # same process: act with the learner's actor, in eval mode
                self.worker.has_weights = True
            else:
                self.worker.set_weights(agent.actor_weights())
            agent.actor.eval()
        chunk = self.worker.run(1, random=not learning)
        agent.actor.train()
        chunk.ingest(self.buffer)
        if self.curriculum is not None and self.curriculum.observe(chunk.episodes):
            for i, world in enumerate(self.curriculum.worlds()):  # takes effect at each env's next episode
                self.worker.env.set_world(i, world)
        return CollectResult(chunk.transitions, chunk.episodes)

    @property
    def level(self) -> int | None:
        return None if self.curriculum is None else self.curriculum.level

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------------- worker processes


def _worker_main(cfg_dict: dict, worlds: list[dict], offset: int, seed: int, chunk_steps: int,
                 weights_q, chunks_q, stop) -> None:
    """Entry point of an async worker process: collect chunks until `stop` is set."""
    import numba
    import torch

    numba.set_num_threads(1)  # the learner owns the cores; a worker is one env batch and one small actor
    torch.set_num_threads(1)
    cfg = from_dict(Config, cfg_dict)
    worker = RolloutWorker(cfg, [world_from_dict(w) for w in worlds], offset, seed)
    learning = False
    while not stop.is_set():
        try:
            while True:  # the newest weights win
                weights = weights_q.get_nowait()
                worker.set_weights(weights)
                learning = True
        except queue.Empty:
            pass
        chunk = worker.run(chunk_steps, random=not learning)
        while not stop.is_set():
            try:
                chunks_q.put(chunk, timeout=0.2)
                break
            except queue.Full:
                continue


class AsyncCollector:
    """Worker processes collecting concurrently; the learner ingests whatever chunks have arrived."""

    def __init__(self, cfg: Config, buffer, seed: int, chunk_steps: int = 16):
        self.cfg, self.buffer = cfg, buffer
        ctx = mp.get_context("spawn")  # fork after torch/numba threads have started can deadlock
        self.stop = ctx.Event()
        self.chunks = ctx.Queue(maxsize=4 * cfg.train.workers)
        self.weight_queues = []
        self.procs = []
        worlds = training_worlds(cfg)
        for w, (offset, count) in enumerate(_split(cfg.train.num_envs, cfg.train.workers)):
            wq = ctx.Queue(maxsize=2)
            p = ctx.Process(target=_worker_main, daemon=True, name=f"dprl-worker-{w}",
                            args=(to_dict(cfg), [world_to_dict(x) for x in worlds[offset:offset + count]], offset,
                                  seed + 1000 * w, chunk_steps, wq, self.chunks, self.stop))
            p.start()
            self.procs.append(p)
            self.weight_queues.append(wq)
        self.sent_updates = -1
        self.chunks_from: dict[int, int] = {}  # chunks received per worker offset (diagnostics, tests)

    def broadcast(self, agent) -> None:
        weights = agent.actor_weights()
        for wq in self.weight_queues:
            try:
                while True:
                    wq.get_nowait()  # drop stale weights
            except queue.Empty:
                pass
            wq.put(weights)
        self.sent_updates = agent.updates

    def collect(self, agent, learning: bool) -> CollectResult:
        if learning and (self.sent_updates < 0 or agent.updates - self.sent_updates >= self.cfg.train.weight_sync_interval):
            self.broadcast(agent)
        n, episodes = 0, []
        block = True  # wait for at least one chunk, then take whatever else is ready
        while True:
            try:
                chunk = self.chunks.get(timeout=60.0 if block else 0.0)
            except queue.Empty:
                if block:
                    dead = [p.name for p in self.procs if not p.is_alive()]
                    raise RuntimeError(f"no experience from the workers for 60 s (dead: {dead or 'none'})")
                break
            block = False
            chunk.ingest(self.buffer)
            self.chunks_from[chunk.offset] = self.chunks_from.get(chunk.offset, 0) + 1
            n += chunk.transitions
            episodes += chunk.episodes
        return CollectResult(n, episodes)

    def close(self) -> None:
        self.stop.set()
        for p in self.procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=2.0)


class RayCollector:
    """The same RolloutWorkers as Ray actors, one pending `run` each; finished chunks are ingested as they come."""

    def __init__(self, cfg: Config, buffer, seed: int, chunk_steps: int = 16):
        try:
            import ray
        except ImportError:
            raise RuntimeError("train.collector = 'ray' needs Ray: pip install 'dprl-flight[ray]'") from None
        self.ray, self.cfg, self.buffer, self.chunk_steps = ray, cfg, buffer, chunk_steps
        self.started_ray = False
        if not ray.is_initialized():
            if cfg.train.ray_address:
                ray.init(address=cfg.train.ray_address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(2, cfg.train.workers), include_dashboard=False, log_to_driver=False)
            self.started_ray = True
        remote = ray.remote(num_cpus=0.5)(_RayWorker)
        worlds = training_worlds(cfg)
        self.workers = [remote.remote(to_dict(cfg), [world_to_dict(x) for x in worlds[o:o + c]], o, seed + 1000 * w)
                        for w, (o, c) in enumerate(_split(cfg.train.num_envs, cfg.train.workers))]
        self.pending = {w.run.remote(chunk_steps, True): w for w in self.workers}
        self.sent_updates = -1
        self.learning = False

    def collect(self, agent, learning: bool) -> CollectResult:
        ray = self.ray
        if learning and (self.sent_updates < 0 or agent.updates - self.sent_updates >= self.cfg.train.weight_sync_interval):
            ref = ray.put(agent.actor_weights())
            ray.get([w.set_weights.remote(ref) for w in self.workers])
            self.sent_updates = agent.updates
        self.learning = learning
        ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=120.0)
        if not ready:
            raise RuntimeError("no experience from the Ray workers for 120 s")
        more, _ = ray.wait([r for r in self.pending if r not in ready], num_returns=len(self.pending) - 1, timeout=0)
        n, episodes = 0, []
        for ref in ready + more:
            worker = self.pending.pop(ref)
            chunk = ray.get(ref)
            chunk.ingest(self.buffer)
            n += chunk.transitions
            episodes += chunk.episodes
            self.pending[worker.run.remote(self.chunk_steps, not self.learning)] = worker
        return CollectResult(n, episodes)

    def close(self) -> None:
        for w in self.workers:
            self.ray.kill(w)
        self.workers, self.pending = [], {}
        if self.started_ray:
            self.ray.shutdown()


class _RayWorker:
    def __init__(self, cfg_dict: dict, worlds: list[dict], offset: int, seed: int):
        import numba
        import torch

        numba.set_num_threads(1)
        torch.set_num_threads(1)
        self.worker = RolloutWorker(from_dict(Config, cfg_dict), [world_from_dict(w) for w in worlds], offset, seed)

    def set_weights(self, weights: dict) -> None:
        self.worker.set_weights(weights)

    def run(self, steps: int, random: bool) -> Chunk:
        return self.worker.run(steps, random)


def make_collector(cfg: Config, buffer, seed: int, curriculum_level: int = 0):
    kind = cfg.train.collector
    if kind == "inline":
        return InlineCollector(cfg, buffer, seed, curriculum_level)
    if kind == "async":
        return AsyncCollector(cfg, buffer, seed)
    return RayCollector(cfg, buffer, seed)
