"""Replay buffer for TD3 fed by several environment streams, storing every observation once.

Layout. Stream ``s`` owns the ring of slots ``[s*L, (s+1)*L)``, ``L = capacity // num_streams``, and writes it in
time order. A slot holds one observation and, once the stream has stepped from it, the action / reward /
terminated of that step; its next observation is the slot after it in the ring. An episode's final observation
takes its own slot with no action (never sampled), and the next episode starts in the slot after it. The stream's
current observation (its "pending" slot) is written as soon as it is observed, so a transition is complete the
moment ``append`` returns and nothing is held outside the arrays.

Validity. A slot is sampleable iff ``valid[slot]``: set when an action is recorded there, cleared whenever an
observation is written there. That alone is exact, because a ring is written strictly in order: slot ``j`` is
rewritten exactly ``L`` writes after its previous write, and its predecessor ``j-1`` (whose transition pointed at
``j``) was rewritten one write earlier, which cleared ``valid[j-1]``; ``j-1`` then holds the stream's pending
observation (or a final one), so the stale pair ``j-1 -> j`` can never be drawn. With ``L = 2`` the pending
observation's successor is the oldest slot itself: the next append writes its next observation there, clearing the
oldest transition in the same call, while the pending slot becomes valid and points at it. ``L >= 2`` is required
because with ``L = 1`` the next observation would overwrite its own predecessor.

Priorities. ``sample`` draws uniformly unless given ``priority_beta``; then it draws proportionally to
``priority`` (Schaul et al. 2016, proportional prioritised replay), which ``update_priorities`` sets from the
learner's TD errors and which a transition gets at its largest value so far when it becomes sampleable. A cumulative
sum over the slots per draw (0.2 ms at 50 000 slots, measured) costs far less than the update it feeds, so there is
no sum tree. Priorities are not saved: a loaded buffer starts every transition at priority 1.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dprl_flight import jsontext

Fields = dict[str, tuple[tuple[int, ...], Any]]


@dataclass
class Batch:
    """A minibatch of transitions (numpy, one row each), as ReplayBuffer.sample draws it and TD3.update takes it."""

    obs: dict[str, np.ndarray]
    """The stored fields at the sampled slots (features.py: depth uint8 (N, 1, H, W), state (N, S), ...)."""
    next_obs: dict[str, np.ndarray]
    """The same fields at the observation to bootstrap from (after the last of the n steps)."""
    action: np.ndarray
    """(N, A) physical actions taken."""
    reward: np.ndarray
    """(N,) float32: the (n-step, discounted) reward."""
    terminated: np.ndarray
    """(N,) float32: 1.0 where the episode terminated within the steps (no bootstrap; truncation bootstraps)."""
    discount: np.ndarray | None = None
    """(N,) float32 gamma^steps to bootstrap with; None: train.gamma for every row (1-step batches)."""
    index: np.ndarray | None = None
    """(N,) the sampled slots."""
    weight: np.ndarray | None = None
    """(N,) float32 importance-sampling weights of a prioritised sample (max 1 in the batch); None: uniform."""
    demo: np.ndarray | None = None
    """(N,) bool: the rows drawn from the demonstrations (train.demonstrations); None: none are."""

    def __len__(self) -> int:
        return len(self.reward)

    @staticmethod
    def mixed(online: "Batch", demo: "Batch") -> "Batch":
        """One batch of an online and a demonstration sample (uniform ones), `demo` marking the latter's rows;
        `index` is the online sample's slots followed by the demonstrations' (slots of another buffer)."""
        if online.weight is not None or demo.weight is not None:
            raise ValueError("a prioritised sample cannot be mixed with demonstrations")
        cat = lambda a, b: np.concatenate([a, b])
        fields = lambda a, b: {k: cat(a[k], b[k]) for k in a}
        if (online.discount is None) != (demo.discount is None):
            raise ValueError("both samples need their discounts (ReplayBuffer.sample gives them), or neither")
        discount = None if online.discount is None else cat(online.discount, demo.discount)
        return Batch(obs=fields(online.obs, demo.obs), next_obs=fields(online.next_obs, demo.next_obs),
                     action=cat(online.action, demo.action), reward=cat(online.reward, demo.reward),
                     terminated=cat(online.terminated, demo.terminated), discount=discount,
                     index=cat(online.index, demo.index) if online.index is not None else None,
                     demo=cat(np.zeros(len(online), bool), np.ones(len(demo), bool)))


class ReplayBuffer:
    def __init__(self, capacity: int, num_streams: int, fields: Fields, action_dim: int = 4, seed: int = 0):
        if num_streams < 1:
            raise ValueError(f"num_streams must be >= 1, got {num_streams}")
        if capacity < 2 * num_streams:
            raise ValueError(f"capacity {capacity} < 2 * num_streams ({2 * num_streams}): each stream's ring needs "
                             f"at least 2 slots (an observation and its next one)")
        if not fields:
            raise ValueError("fields must name at least one observation field")
        self.capacity, self.num_streams, self.action_dim = int(capacity), int(num_streams), int(action_dim)
        self.ring = self.capacity // self.num_streams          # L: slots per stream
        n = self.ring * self.num_streams                        # slots actually used (<= capacity)
        self.fields = {k: (tuple(int(d) for d in shape), np.dtype(dt)) for k, (shape, dt) in fields.items()}
        # np.zeros maps untouched pages lazily, so a 50 000-slot buffer costs memory only as it fills.
        self.obs = {k: np.zeros((n, *shape), dt) for k, (shape, dt) in self.fields.items()}
        self.action = np.zeros((n, self.action_dim), np.float32)
        self.reward = np.zeros(n, np.float32)
        self.terminated = np.zeros(n, bool)
        self.valid = np.zeros(n, bool)
        self.priority = np.zeros(n, np.float64)                 # > 0 exactly where valid
        self.max_priority = 1.0
        # Per stream: next ring position to write, slot of the current observation (-1: never began), episode ended.
        self.head = np.zeros(self.num_streams, np.int64)
        self.cur = np.full(self.num_streams, -1, np.int64)
        self.done = np.zeros(self.num_streams, bool)
        self.count = 0                                          # == valid.sum(), kept incrementally
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------------------------------- writing

    def begin(self, streams, obs: dict[str, np.ndarray]) -> None:
        streams = self._streams(streams)
        self._check_obs(obs, len(streams), "obs")
        self.cur[streams] = self._write(streams, obs)
        self.done[streams] = False

    def append(self, streams, action, reward, terminated, truncated, next_obs: dict) -> None:
        streams = self._streams(streams)
        k = len(streams)
        for s in streams[self.cur[streams] < 0]:
            raise RuntimeError(f"stream {s}: append before begin (the stream never began an episode)")
        for s in streams[self.done[streams]]:
            raise RuntimeError(f"stream {s}: append after its episode ended; call begin with the new first observation")
        action = np.asarray(action, np.float32)
        if action.shape != (k, self.action_dim):
            raise ValueError(f"action has shape {action.shape}, expected {(k, self.action_dim)}")
        reward, terminated, truncated = (np.asarray(a).reshape(-1) for a in (reward, terminated, truncated))
        for name, a in (("reward", reward), ("terminated", terminated), ("truncated", truncated)):
            if a.shape != (k,):
                raise ValueError(f"{name} has shape {a.shape}, expected ({k},)")
        self._check_obs(next_obs, k, "next_obs")
        # All checks passed: mutate. The pending slots get their step; the next observations go in the following
        # slots (distinct from the pending ones since L >= 2, and disjoint across streams).
        slot = self.cur[streams]
        self.action[slot], self.reward[slot] = action, reward
        self.terminated[slot] = terminated.astype(bool)
        self.cur[streams] = self._write(streams, next_obs)
        self.count += k - int(self.valid[slot].sum())           # a pending slot is never valid; stay exact anyway
        self.valid[slot] = True
        self.priority[slot] = self.max_priority                 # new transitions are drawn soon (Schaul et al.)
        self.done[streams] = terminated.astype(bool) | truncated.astype(bool)

    def _write(self, streams: np.ndarray, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Write one observation per stream at its ring head; returns the slots. Invalidates what they held."""
        slot = streams * self.ring + self.head[streams]
        for name in self.fields:
            self.obs[name][slot] = obs[name]
        self.count -= int(self.valid[slot].sum())
        self.valid[slot] = False                                 # a fresh observation has no action yet
        self.priority[slot] = 0.0
        self.head[streams] = (self.head[streams] + 1) % self.ring
        return slot

    def _streams(self, streams) -> np.ndarray:
        s = np.atleast_1d(np.asarray(streams)).reshape(-1)
        if s.size and not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"streams must be integers, got dtype {s.dtype}")
        s = s.astype(np.int64)
        bad = s[(s < 0) | (s >= self.num_streams)]
        if bad.size:
            raise ValueError(f"stream {bad[0]} out of range [0, {self.num_streams})")
        if np.unique(s).size != s.size:
            raise ValueError(f"streams {s.tolist()} lists a stream twice")
        return s

    def _check_obs(self, obs: dict, k: int, what: str) -> None:
        for name in self.fields:
            if name not in obs:
                raise KeyError(f"{what} is missing field {name!r}")
        for name in obs:
            if name not in self.fields:
                raise ValueError(f"{what} has unknown field {name!r} (buffer fields: {list(self.fields)})")
        for name, (shape, dt) in self.fields.items():
            a = np.asarray(obs[name])
            if a.shape != (k, *shape):
                raise ValueError(f"{what}[{name!r}] has shape {a.shape}, expected {(k, *shape)}")
            if a.dtype.kind in "fc" and dt.kind in "biu":    # e.g. float depth into uint8 would silently truncate
                raise ValueError(f"{what}[{name!r}] has dtype {a.dtype}, field is {dt}")

    # ------------------------------------------------------------------------------------------- sampling

    def next_index(self, index: np.ndarray) -> np.ndarray:
        """Slot holding the next observation of each slot in `index`: the following slot of the same ring."""
        base = (index // self.ring) * self.ring
        return base + (index - base + 1) % self.ring

    def sample(self, batch_size: int, n_step: int = 1, gamma: float = 0.99,
               priority_beta: float | None = None) -> Batch:
        """A uniform batch of transitions. With `n_step` > 1 each is the n-step return from the sampled slot:
        ``reward`` = sum of gamma^k r_k over up to n steps of the same episode (fewer when it ends first),
        ``next_obs`` the observation after the last of them, ``discount`` = gamma^steps to bootstrap from it, and
        ``terminated`` whether the episode terminated within them (truncation still bootstraps).

        With `priority_beta` the batch is drawn with probability P(i) proportional to ``priority[i]`` instead, and
        ``weight`` holds the importance-sampling weights (count * P(i))^-beta divided by the batch's largest."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        if self.count < 1:
            raise RuntimeError("replay buffer has no sampleable transition yet")
        n = self.valid.size
        frac = self.count / n
        weight = None
        if priority_beta is not None:
            if not 0.0 <= priority_beta <= 1.0:
                raise ValueError(f"priority_beta must be in [0, 1], got {priority_beta}")
            cum = np.cumsum(self.priority)
            # searchsorted "right" never lands on a zero-priority slot: those add nothing to the running sum
            idx = np.minimum(np.searchsorted(cum, self.rng.uniform(0.0, cum[-1], batch_size), side="right"), n - 1)
            prob = self.priority[idx] / cum[-1]
            w = (self.count * prob) ** -priority_beta
            weight = (w / w.max()).astype(np.float32)
        elif frac < 0.05:
            # Nearly empty buffer: rejection would need ~batch/frac draws; draw among the valid slots directly
            # (still uniform over sampleable transitions).
            valid = np.flatnonzero(self.valid)
            idx = valid[self.rng.integers(valid.size, size=batch_size)]
        else:
            # Rejection sampling: uniform candidates over all slots, keep the valid ones, redraw the shortfall.
            parts, got = [], 0
            while got < batch_size:
                cand = self.rng.integers(n, size=int((batch_size - got) / frac * 1.2) + 8)
                cand = cand[self.valid[cand]]
                parts.append(cand)
                got += cand.size
            idx = np.concatenate(parts)[:batch_size]
        idx = idx.astype(np.int64)
        reward, terminated, steps, last = self._returns(idx, n_step, gamma)
        nxt = self.next_index(last)
        return Batch(obs={k: v[idx] for k, v in self.obs.items()}, next_obs={k: v[nxt] for k, v in self.obs.items()},
                     action=self.action[idx], reward=reward, terminated=terminated.astype(np.float32),
                     discount=(gamma ** steps).astype(np.float32), index=idx, weight=weight)

    def update_priorities(self, index: np.ndarray, td_error: np.ndarray, alpha: float, eps: float = 1e-3) -> None:
        """Sets the sampled slots' priorities to (|td_error| + eps)^alpha (the same slot twice: its last value).
        Slots no longer sampleable keep priority 0."""
        index = np.asarray(index, np.int64)
        p = (np.abs(np.asarray(td_error, np.float64)) + eps) ** alpha
        if p.shape != index.shape or not np.isfinite(p).all():
            raise ValueError(f"td_error must be {index.shape} finite values, got {p.shape}")
        self.priority[index] = np.where(self.valid[index], p, 0.0)
        self.max_priority = max(self.max_priority, float(p.max(initial=0.0)))

    def sample_observations(self, count: int, rng: np.random.Generator, fields=None) -> dict[str, np.ndarray]:
        """Up to `count` distinct stored observations (of sampleable transitions), uniformly, with the caller's
        `rng` (so that training's own sampling stream is not disturbed); `fields` selects which (default all)."""
        valid = np.flatnonzero(self.valid)
        idx = np.sort(rng.choice(valid, size=min(int(count), valid.size), replace=False))
        return {k: self.obs[k][idx] for k in (fields or self.obs)}

    def _returns(self, idx: np.ndarray, n_step: int, gamma: float):
        """(discounted reward sum, terminated, steps taken, last slot) of up to n_step transitions from `idx`.

        The walk follows the ring and stops at the end of an episode: after a terminated step, or where the next
        slot holds no action (the episode's final observation, or the stream's pending one). A valid successor is
        always the same episode's next step, since a ring is written in time order."""
        reward = self.reward[idx].astype(np.float64)
        terminated = self.terminated[idx].copy()
        steps = np.ones(idx.size, np.int64)
        last = idx.copy()
        for k in range(1, n_step):
            nxt = self.next_index(last)
            go = ~terminated & self.valid[nxt]
            if not go.any():
                break
            last = np.where(go, nxt, last)
            reward += np.where(go, gamma ** k * self.reward[nxt], 0.0)
            terminated |= go & self.terminated[nxt]
            steps += go
        return reward.astype(np.float32), terminated, steps, last

    def __len__(self) -> int:
        return self.count

    # ------------------------------------------------------------------------------------------- reporting

    def _arrays(self) -> dict[str, np.ndarray]:
        """Every array of the buffer's state, by the name it is saved under."""
        arrays = {f"obs.{k}": v for k, v in self.obs.items()}
        arrays.update(action=self.action, reward=self.reward, terminated=self.terminated, valid=self.valid,
                      head=self.head, cur=self.cur, done=self.done)
        return arrays

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._arrays().values())

    def describe(self) -> str:
        f = ", ".join(f"{k} {dt.name}{shape}" for k, (shape, dt) in self.fields.items())
        b = self.nbytes
        mem = f"{b / 1e9:.2f} GB" if b >= 1e9 else f"{b / 1e6:.1f} MB"
        return (f"ReplayBuffer capacity {self.capacity} ({self.num_streams} streams x {self.ring} slots), "
                f"fields: {f}, action float32({self.action_dim},); {mem}")

    # ------------------------------------------------------------------------------------------- persistence

    def _meta(self) -> dict:
        return {"capacity": self.capacity, "num_streams": self.num_streams, "action_dim": self.action_dim,
                "fields": {k: [list(shape), dt.str] for k, (shape, dt) in self.fields.items()}}

    def save(self, path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        meta = dict(self._meta(), rng=self.rng.bit_generator.state)
        # Through a file object so numpy does not append ".npz"; os.replace makes the save atomic.
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **self._arrays())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path, expect: "ReplayBuffer | None" = None) -> "ReplayBuffer":
        """The buffer saved at `path` (ValueError naming the file for anything else). With `expect`, the file must
        hold a buffer of the same capacity, streams, fields and action size, checked before anything is allocated,
        so that a foreign or hostile file's metadata cannot size the allocation."""
        path = Path(path)
        try:
            # allow_pickle=False: an object array in the file is an error, never an unpickled object
            with np.load(path, allow_pickle=False) as z:
                meta = jsontext.loads(str(z["meta"]))
                fields = _meta_fields(meta)
                if expect is not None:
                    theirs = {"capacity": meta["capacity"], "num_streams": meta["num_streams"],
                              "action_dim": meta["action_dim"], "fields": meta["fields"]}
                    diffs = [f"{k} {theirs[k]!r}, this run's {v!r}" for k, v in expect._meta().items()
                             if theirs[k] != v]
                    if diffs:
                        raise _Mismatch("it holds another run's buffer: " + "; ".join(diffs))
                buf = cls(meta["capacity"], meta["num_streams"], fields, meta["action_dim"])
                for name, a in buf._arrays().items():
                    saved = z[name]
                    if saved.shape != a.shape or saved.dtype != a.dtype:
                        raise ValueError(f"array {name!r} is {saved.dtype}{saved.shape}, expected {a.dtype}{a.shape}")
                    a[...] = saved
                if set(z.files) != set(buf._arrays()) | {"meta"}:
                    raise ValueError(f"unexpected arrays {sorted(set(z.files) - set(buf._arrays()) - {'meta'})}")
                ok = (buf.head >= 0) & (buf.head < buf.ring) & (buf.cur >= -1) & (buf.cur < buf.valid.size)
                if not ok.all():
                    raise ValueError("stream counters out of range")
                buf.rng.bit_generator.state = meta["rng"]
        except _Mismatch as e:
            raise ValueError(f"{path}: {e}") from None
        except Exception as e:  # zip, npy, json, key and type errors all mean the same thing: not our buffer file
            raise ValueError(f"{path}: not a valid replay buffer file ({type(e).__name__}: {e})") from None
        buf.count = int(buf.valid.sum())
        buf.priority[:] = buf.valid
        return buf


class _Mismatch(Exception):
    """A well-formed buffer file of another configuration."""


def _meta_fields(meta: Any) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The observation fields a buffer file's metadata declares, each a shape of non-negative ints and a numeric
    dtype (bool, int, float: what buffers store); ValueError for anything else."""
    if not isinstance(meta, dict) or not isinstance(meta.get("fields"), dict):
        raise ValueError("its metadata is not a buffer's")
    fields = {}
    for name, spec in meta["fields"].items():
        shape, dt = spec
        dtype = np.dtype(str(dt))
        if dtype.kind not in "biuf" or dtype.hasobject or dtype.subdtype is not None:
            raise ValueError(f"field {name!r}: dtype {dt!r} is not a number type")
        if not (isinstance(shape, list) and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                                                for d in shape)):
            raise ValueError(f"field {name!r}: shape {shape!r} is not a list of sizes")
        fields[name] = (tuple(shape), dtype)
    return fields
