"""Experience collection: several environments (layouts, seeds) feeding the one central buffer.

One worker type, `RolloutWorker`, steps a NavVectorEnv of its envs with a CPU copy of the actor and returns a
`Chunk` of transitions; the three collectors only differ in where workers run:

- `InlineCollector` (default): one worker in the learner's process, stepped between updates.
- `AsyncCollector`: worker processes that collect while the learner updates, sending chunks over pipes and
  receiving actor weights every `weight_sync_interval` updates (pays when an env step is expensive).
- `RayCollector`: the same workers as Ray actors, spread over the cluster's nodes (`train.ray_address` joins a
  cluster, through a separate Ray driver process; empty starts a local Ray). A lost head raises `CollectorLost`.

All of them expose `collect(agent, learning) -> CollectResult` and `close()`. Streams (env indices) are global:
worker w's env j is stream `offset_w + j`, so the buffer keeps each env's observations in time order.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import queue
import signal
import socket
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from dprl_flight.config import Config, from_dict, to_dict, world_variant
from dprl_flight.learn.features import transition_fields
from dprl_flight.sim.env import END_REASONS, NavVectorEnv
from dprl_flight.sim.world import World, generate_worlds, world_from_dict, world_to_dict


def training_worlds(cfg: Config, world_cfg=None) -> list[World]:
    """Env i's layout: world seed `world_seed + i` from `world_generator` and `world_cfg` (default cfg.world), or
    with train.world_variants from variant i % len (its generator and world fields over `world_cfg`)."""
    t = cfg.train
    world_cfg = cfg.world if world_cfg is None else world_cfg
    if not t.world_variants:
        return generate_worlds(t.world_generator, [t.world_seed + i for i in range(t.num_envs)], world_cfg)
    base = dataclasses.replace(cfg, world=world_cfg)
    variants = [world_variant(base, v) for v in t.world_variants]
    return [generate_worlds(variants[i % len(variants)][0], [t.world_seed + i], variants[i % len(variants)][1])[0]
            for i in range(t.num_envs)]


class EpisodeRecord(NamedTuple):
    """One finished training episode, as collectors report it."""

    end_reason: str
    """success | crash | out_of_area | timeout (dprl_flight.sim.env.END_REASONS)."""
    length: int
    """Steps it took."""
    ret: float
    """Its undiscounted return."""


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
    episodes: list[EpisodeRecord] = field(default_factory=list)

    @property
    def transitions(self) -> int:
        return sum(len(a) for a in self.action)

    def ingest(self, buffer, keep: np.ndarray | None = None) -> None:
        """Into the buffer, in time order; `keep` (M,) bool: only those envs' episodes and steps (the rest unrecorded)."""
        begins = {}
        for t, idx, fields in self.begins:
            if keep is not None:
                mine = keep[idx]
                idx, fields = idx[mine], {k: v[mine] for k, v in fields.items()}
            if len(idx):
                begins.setdefault(t, []).append((idx, fields))
        for t in range(len(self.action)):
            for idx, fields in begins.get(t, []):
                buffer.begin(self.offset + idx, fields)
            envs = np.arange(len(self.action[t])) if keep is None else np.flatnonzero(keep)
            if len(envs):
                buffer.append(self.offset + envs, self.action[t][envs], self.reward[t][envs], self.terminated[t][envs],
                              self.truncated[t][envs], {k: v[envs] for k, v in self.next_fields[t].items()})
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

    def run(self, steps: int, random: bool, act=None) -> Chunk:
        """`steps` steps of every env; `act(obs, privileged) -> physical actions` (a teacher) in place of the actor."""
        chunk = Chunk(self.offset)
        if self.obs is None:
            self.obs, info = self.env.reset()
            self.priv = info["privileged"]
            chunk.begins.append((0, np.arange(self.env.num_envs), transition_fields(self.obs, self.priv, self.cfg)))
        for t in range(steps):
            action = self._policy(self.obs, random) if act is None else np.asarray(act(self.obs, self.priv))
            obs, reward, term, trunc, info = self.env.step(action)
            done = term | trunc
            if done.any():
                final = transition_fields(info["final_obs"], info["final_privileged"], self.cfg)
                now = transition_fields(obs, info["privileged"], self.cfg)
                nxt = {k: np.where(_bcast(done, v), final[k], v) for k, v in now.items()}
                idx = np.flatnonzero(done)
                chunk.begins.append((t + 1, idx, {k: v[idx] for k, v in now.items()}))
                for i in idx:
                    chunk.episodes.append(EpisodeRecord(END_REASONS[int(info["end_reason"][i])],
                                                        int(info["episode_length"][i]),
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
    episodes: list[EpisodeRecord]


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
        return training_worlds(self.cfg, world_cfg)

    def observe(self, episodes: list) -> bool:
        """Record finished episodes; True when the level went up (the caller swaps the worlds)."""
        self.recent = (self.recent + [e.end_reason == "success" for e in episodes])[-self.window:]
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

    wait_s = 60.0  # no chunk for this long: the workers are lost (CollectorLost; the trainer checkpoints)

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
                chunk = self.chunks.get(timeout=self.wait_s if block else 0.0)
            except queue.Empty:
                if block:
                    dead = [p.name for p in self.procs if not p.is_alive()]
                    raise CollectorLost(f"no experience from the async workers for {self.wait_s:.0f} s "
                                        f"(dead: {', '.join(dead) or 'none'})") from None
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


class CollectorLost(ConnectionError):
    """Experience collection cannot go on (the Ray head or a Ray worker was lost, no experience came for
    `RAY_WAIT_S`, or the async workers went silent for 60 s); the message is one line for the user. The trainer
    checkpoints and passes it on with `checkpoint` set (None: raised before the run started, e.g. no head there)."""

    checkpoint = None


RAY_WAIT_S = 120.0  # no chunk (or no placed workers) for this long: the workers are lost
HEAD_GRACE_S = 5.0  # a Ray head (GCS) that refuses connections this long is lost, whatever the workers still send


def _is_host_port(address: str) -> bool:
    """'10.0.0.1:6379', 'head.lan:6379', '[::1]:6379' (not 'auto', 'ray://...', 'localhost')."""
    host, sep, port = address.rpartition(":")
    return bool(sep and host and port.isdigit() and "/" not in host and (":" not in host or host.startswith("[")))


def _gcs_reachable(address: str, timeout: float = 1.0) -> bool:
    """Whether the GCS at `address` ("host:port") accepts a TCP connection (a head whose processes died refuses)."""
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except (OSError, ValueError):
        return False


class _HeadWatch:
    """Probes the Ray head at most once a second; `check` raises CollectorLost once it has been unreachable for
    `HEAD_GRACE_S`. Needed because workers on surviving nodes keep sending chunks for a while after the head died
    (until their raylets give up on the GCS and Ray ends them, and the driver with them)."""

    def __init__(self, address: str | None = None):
        self.address, self.down_since, self.next_probe = address, None, 0.0

    def reachable(self) -> bool:
        return self.address is None or _gcs_reachable(self.address)

    def check(self) -> None:
        now = time.monotonic()
        if self.address is None or now < self.next_probe:
            return
        self.next_probe = now + 1.0
        if self.reachable():
            self.down_since = None
            return
        self.down_since = now if self.down_since is None else self.down_since
        if now - self.down_since >= HEAD_GRACE_S:
            raise CollectorLost(f"the Ray head {self.address} is unreachable")


def _one_line(exc: BaseException) -> str:
    text = (str(exc).strip().splitlines() or [""])[0]
    return f"{type(exc).__name__}: {text[:120]}" if text else type(exc).__name__


class _WorkerError(CollectorLost):
    """A Ray error from worker `worker` (None: not from one worker), as the driver process reports it."""

    def __init__(self, worker: int | None, exc_type: str, text: str):
        super().__init__(f"{exc_type}: {text}")
        self.worker, self.exc_type, self.text = worker, exc_type, text

    @classmethod
    def of(cls, exc: BaseException) -> "_WorkerError":
        return cls(getattr(exc, "dprl_worker", None), type(exc).__name__, _one_line(exc).split(": ", 1)[-1])


def _describe_nodes(placement: list[dict]) -> str:
    """'2 workers on 2 nodes: worker 0 -> node 1a2b3c4d5e6f (10.0.0.1, head), worker 1 -> node ...'"""
    nodes = {p["node"] for p in placement}
    parts = []
    for p in placement:
        tags = [p["ip"]] + (["head"] if p["head"] else []) + p["resources"]
        parts.append(f"worker {p['worker']} -> node {p['node'][:12]} ({', '.join(tags)})")
    return f"{len(placement)} workers on {len(nodes)} node{'s' * (len(nodes) != 1)}: " + ", ".join(parts)


class _RayFleet:
    """The RolloutWorker actors, spread over the cluster's nodes, one pending `run` each. Raises Ray's errors."""

    def __init__(self, ray, cfg: Config, seed: int, chunk_steps: int):
        self.ray, self.chunk_steps = ray, chunk_steps
        remote = ray.remote(num_cpus=0.5, scheduling_strategy="SPREAD")(_RayWorker)
        worlds = training_worlds(cfg)
        self.workers = [remote.remote(to_dict(cfg), [world_to_dict(x) for x in worlds[o:o + c]], o, seed + 1000 * w)
                        for w, (o, c) in enumerate(_split(cfg.train.num_envs, cfg.train.workers))]
        self.where = [w.where.remote() for w in self.workers]  # before the first runs: an actor runs calls in order
        self.pending = {w.run.remote(chunk_steps, True): w for w in self.workers}

    def placement(self, timeout: float) -> list[dict] | None:
        """Per worker: its node id, IP, whether it is the head, the node's custom resources; None while not all
        workers are up after `timeout`."""
        ray = self.ray
        ready, _ = ray.wait(self.where, num_returns=len(self.where), timeout=timeout)
        if len(ready) < len(self.where):
            return None
        nodes = {n["NodeID"]: n for n in ray.nodes()}
        out = []
        for i, (node, ip) in enumerate(ray.get(self.where)):
            res = nodes.get(node, {}).get("Resources", {})
            custom = sorted(k for k in res if k not in ("CPU", "GPU", "memory", "object_store_memory")
                            and not k.startswith(("node:", "accelerator_type:")))
            out.append({"worker": i, "node": node, "ip": ip, "head": "node:__internal_head__" in res,
                        "resources": custom})
        return out

    def cluster_cpus(self) -> float:
        return float(self.ray.cluster_resources().get("CPU", 0.0))

    def set_weights(self, weights: dict) -> None:
        ref = self.ray.put(weights)
        self.ray.get([w.set_weights.remote(ref) for w in self.workers], timeout=RAY_WAIT_S)

    def take(self, timeout: float, random: bool) -> list[Chunk]:
        """The chunks finished within `timeout` (at least one, unless none finished); their workers start anew."""
        ray = self.ray
        ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=timeout)
        if not ready:
            return []
        rest = [r for r in self.pending if r not in ready]
        more, _ = ray.wait(rest, num_returns=len(rest), timeout=0) if rest else ([], [])
        chunks = []
        for ref in ready + more:
            worker = self.pending.pop(ref)
            try:
                chunks.append(ray.get(ref))
            except ray.exceptions.RayError as exc:
                exc.dprl_worker = self.workers.index(worker)  # which one, for the message
                raise
            self.pending[worker.run.remote(self.chunk_steps, random)] = worker
        return chunks

    def close(self) -> None:
        for w in self.workers:
            try:
                self.ray.kill(w)
            except Exception:  # a lost head or node: nothing left to kill there
                pass
        self.workers, self.pending = [], {}


def _send(out, msg) -> None:
    try:
        out.send(msg)
    except OSError:  # the learner is gone: nobody to tell
        pass


def _ray_driver_main(cfg_dict: dict, seed: int, chunk_steps: int, address: str, commands, out) -> None:
    """Entry point of the Ray driver process (`RayCollector` joining a cluster): Ray ends its driver process when the
    head's raylet or GCS goes away, so the driver is not the learner. Sends on the pipe `out` ("gcs", address),
    ("placed", placement), then ("chunk", Chunk)s, and ("lost"/"error", ...) before it gives up. Commands (a queue):
    ("weights", numpy arrays), ("random", bool), ("stop", None)."""
    import logging

    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the learner's: it checkpoints, then stops this process
    parent = os.getppid()
    import ray

    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:
        _send(out, ("error", f"cannot join the Ray cluster at {address!r}: {_one_line(exc)}"))
        return
    # After ray.init, which installs Ray's own handlers: a SIGTERM to the whole process group is the learner's too
    # (it checkpoints, then stops this process), and Ray's handler would print a stack dump for it.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    fleet = None
    try:
        out.send(("gcs", ray.get_runtime_context().gcs_address))
        fleet = _RayFleet(ray, from_dict(Config, cfg_dict), seed, chunk_steps)
        placement = fleet.placement(RAY_WAIT_S)
        if placement is None:
            _send(out, ("error", f"the Ray workers did not start within {RAY_WAIT_S:.0f} s (each needs 0.5 CPU; "
                                 f"the cluster has {fleet.cluster_cpus():g})"))
            return
        out.send(("placed", placement))
        random, weights, stop = True, None, False
        while not stop and os.getppid() == parent:
            try:
                while True:  # the newest weights win
                    kind, value = commands.get_nowait()
                    stop |= kind == "stop"
                    weights = value if kind == "weights" else weights
                    random = value if kind == "random" else random
            except queue.Empty:
                pass
            if weights is not None and not stop:
                fleet.set_weights({k: torch.from_numpy(v) for k, v in weights.items()})
                weights = None
            for chunk in [] if stop else fleet.take(0.5, random):
                out.send(("chunk", chunk))  # blocks while the learner is busy: that paces the workers
    except (BrokenPipeError, EOFError):  # the learner is gone
        pass
    except ray.exceptions.RayError as exc:
        e = _WorkerError.of(exc)
        _send(out, ("lost", (e.worker, e.exc_type, e.text)))
    except Exception as exc:
        _send(out, ("error", f"the Ray driver failed: {_one_line(exc)}"))
    finally:
        if fleet is not None:
            fleet.close()
        ray.shutdown()


class _DriverProcess:
    """The learner's side of `_ray_driver_main`: the same `placement` / `set_weights` / `take` / `close` as
    `_RayFleet`, raising CollectorLost when the driver reports a loss or dies."""

    def __init__(self, cfg: Config, seed: int, chunk_steps: int):
        ctx = mp.get_context("spawn")
        # Chunks come over a pipe whose write end only the driver holds: a driver that Ray ends mid-message gives
        # EOF here, where a multiprocessing queue would wait forever for the message's rest. Commands go over a
        # queue (its feeder thread never blocks the learner), not waited for at exit (a dead driver reads nothing).
        self.commands = ctx.Queue()
        self.commands.cancel_join_thread()
        self.out, writer = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_ray_driver_main, daemon=True, name="dprl-ray-driver",
                                args=(to_dict(cfg), seed, chunk_steps, cfg.train.ray_address, self.commands, writer))
        self.proc.start()
        writer.close()
        self.gcs = None
        self.random = True
        self.lost = False  # a loss was reported: close() need not wait for a graceful shutdown

    def _next(self, timeout: float):
        """The next message, or None after `timeout`; CollectorLost on a reported loss or a dead driver."""
        try:
            if not self.out.poll(timeout):
                return None
            kind, value = self.out.recv()
        except (EOFError, OSError):
            self.lost = True
            self.proc.join(timeout=2.0)
            raise CollectorLost(f"the Ray driver process ended (exit code {self.proc.exitcode})") from None
        if kind in ("lost", "error"):
            self.lost = True
            raise _WorkerError(*value) if kind == "lost" else CollectorLost(value)
        if kind == "gcs":
            self.gcs = value
            return self._next(timeout)
        return kind, value

    def placement(self, timeout: float, watch: _HeadWatch) -> list[dict]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self._next(min(0.5, timeout))
            if self.gcs is not None:
                watch.address = self.gcs  # the GCS address Ray resolved the user's one to
            watch.check()
            if msg is not None:
                return msg[1]  # the driver sends the placement before any chunk
        self.lost = True
        raise CollectorLost(f"the Ray driver did not start its workers within {timeout:.0f} s")

    def set_weights(self, weights: dict) -> None:
        self.commands.put(("weights", {k: v.numpy() for k, v in weights.items()}))  # plain bytes, no shared memory

    def take(self, timeout: float, random: bool) -> list[Chunk]:
        if random != self.random:
            self.commands.put(("random", random))
            self.random = random
        chunks = []
        msg = self._next(timeout)
        while msg is not None:
            chunks.append(msg[1])
            msg = self._next(0.0) if len(chunks) < 64 else None
        return chunks

    def close(self) -> None:
        try:
            self.commands.put(("stop", None))
        except (OSError, ValueError):
            pass
        # a graceful end kills the actors and disconnects (seconds); after a loss there is little left to tidy
        deadline = time.monotonic() + (3.0 if self.lost else 15.0)
        while self.proc.is_alive() and time.monotonic() < deadline:
            try:
                if self.out.poll(0.2):
                    self.out.recv()  # drain, so that a driver blocked on a full pipe can see the stop
            except (OSError, EOFError):
                self.proc.join(timeout=max(0.0, deadline - time.monotonic()))
        self.out.close()
        if self.proc.is_alive():  # it ignores SIGTERM; Ray ends the actors of a driver that is gone
            self.proc.kill()
            self.proc.join(timeout=5.0)


class RayCollector:
    """RolloutWorkers as Ray actors, spread over the cluster's nodes (SPREAD), one pending `run` each; finished
    chunks are ingested as they come. With `train.ray_address` the Ray driver is a separate process, so a Ray that
    ends its driver (a lost head does) cannot take the learner with it; otherwise (a local Ray started here, or
    one this process already joined) Ray runs in this process. A lost head or worker raises CollectorLost."""

    def __init__(self, cfg: Config, buffer, seed: int, chunk_steps: int = 16):
        try:
            import ray
        except ImportError:
            raise RuntimeError("train.collector = 'ray' needs Ray: pip install 'dprl-flight[ray]'") from None
        self.ray, self.cfg, self.buffer, self.chunk_steps = ray, cfg, buffer, chunk_steps
        self.started_ray = False
        self.watch = _HeadWatch()
        if cfg.train.ray_address and not ray.is_initialized():
            where = cfg.train.ray_address
            if _is_host_port(where):  # Ray itself retries an address nobody answers at for minutes
                if not _gcs_reachable(where, timeout=5.0):
                    raise CollectorLost(f"cannot reach the Ray head at {where} (is `ray start --head` running there, "
                                        f"with that port open to this machine?)")
                self.watch.address = where
            self.fleet = _DriverProcess(cfg, seed, chunk_steps)
        else:
            if not ray.is_initialized():
                ray.init(num_cpus=max(2, cfg.train.workers), include_dashboard=False, log_to_driver=False)
                self.started_ray = True
            self.watch.address = ray.get_runtime_context().gcs_address
            self.fleet = _RayFleet(ray, cfg, seed, chunk_steps)
            where = "local" if self.started_ray else self.watch.address
        self.placement: list[dict] = []  # per worker: node id, IP, head or not, the node's custom resources
        try:
            self.placement = self._placement()
        except BaseException:
            self.close()
            raise
        self.nodes = sorted({p["node"] for p in self.placement})
        print(f"dprl-train: Ray {where} (head {self.watch.address}): {_describe_nodes(self.placement)}", flush=True)
        self.sent_updates = -1
        self.learning = False

    @property
    def workers(self) -> list:
        return getattr(self.fleet, "workers", [])

    def _placement(self) -> list[dict]:
        if isinstance(self.fleet, _DriverProcess):
            try:
                return self.fleet.placement(RAY_WAIT_S, self.watch)
            except CollectorLost as exc:
                raise self._lost(exc) from None
        deadline = time.monotonic() + RAY_WAIT_S
        while time.monotonic() < deadline:
            self.watch.check()
            try:
                placement = self.fleet.placement(1.0)
            except self.ray.exceptions.RayError as exc:
                raise self._lost(_WorkerError.of(exc)) from None
            if placement is not None:
                return placement
        raise CollectorLost(f"the Ray workers did not start within {RAY_WAIT_S:.0f} s (each needs 0.5 CPU; the "
                            f"cluster has {self.fleet.cluster_cpus():g})")

    def _lost(self, e: CollectorLost) -> CollectorLost:
        """A loss as one line, naming the head when the head is unreachable (its workers' errors then only say
        how the learner noticed)."""
        if isinstance(e, _WorkerError):
            node = self.placement[e.worker]["node"][:12] if e.worker is not None and self.placement else None
            where = "" if e.worker is None else f"worker {e.worker}" + (f" on node {node}" if node else "") + ": "
            if not self.watch.reachable():
                return CollectorLost(f"the Ray head {self.watch.address} is unreachable ({where}{e.exc_type})")
            return CollectorLost(f"a Ray worker was lost ({where}{e.exc_type}: {e.text})")
        if "Ray head" not in str(e) and self.watch.address and not self.watch.reachable():
            return CollectorLost(f"the Ray head {self.watch.address} is unreachable ({e})")
        return e

    def _take(self, timeout: float) -> list[Chunk]:
        try:
            return self.fleet.take(timeout, not self.learning)
        except self.ray.exceptions.RayError as exc:
            raise self._lost(_WorkerError.of(exc)) from None
        except CollectorLost as exc:
            raise self._lost(exc) from None

    def collect(self, agent, learning: bool) -> CollectResult:
        try:
            return self._collect(agent, learning)
        except CollectorLost:
            if isinstance(self.fleet, _DriverProcess):
                self.fleet.lost = True  # close() need not wait for a graceful shutdown
            raise

    def _collect(self, agent, learning: bool) -> CollectResult:
        if learning and (self.sent_updates < 0 or agent.updates - self.sent_updates >= self.cfg.train.weight_sync_interval):
            self.watch.check()  # before ray.put: a driver whose head is gone can be ended by Ray in the call
            try:
                self.fleet.set_weights(agent.actor_weights())
            except self.ray.exceptions.RayError as exc:
                raise self._lost(_WorkerError.of(exc)) from None
            self.sent_updates = agent.updates
        self.learning = learning
        deadline = time.monotonic() + RAY_WAIT_S
        chunks = []
        while not chunks:
            self.watch.check()
            left = deadline - time.monotonic()
            if left <= 0:
                raise CollectorLost(f"no experience from the Ray workers for {RAY_WAIT_S:.0f} s")
            chunks = self._take(min(1.0, left))
        n, episodes = 0, []
        for chunk in chunks:
            chunk.ingest(self.buffer)
            n += chunk.transitions
            episodes += chunk.episodes
        return CollectResult(n, episodes)

    def close(self) -> None:
        fleet, self.fleet = getattr(self, "fleet", None), None
        if fleet is not None:
            fleet.close()
        if self.started_ray:
            self.ray.shutdown()
            self.started_ray = False


class _RayWorker:
    def __init__(self, cfg_dict: dict, worlds: list[dict], offset: int, seed: int):
        import numba
        import torch

        numba.set_num_threads(1)
        torch.set_num_threads(1)
        self.worker = RolloutWorker(from_dict(Config, cfg_dict), [world_from_dict(w) for w in worlds], offset, seed)

    def where(self) -> tuple[str, str]:
        """(node id, node IP) of the node this actor runs on."""
        import ray

        return ray.get_runtime_context().get_node_id(), ray.util.get_node_ip_address()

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
