"""Collectors: async worker processes and Ray actors fill every stream of the central buffer and take weights;
RolloutWorker + Chunk.ingest store each env's transitions in order without crossing episode boundaries."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest

from dprl_flight.learn.buffer import ReplayBuffer
from dprl_flight.learn.collectors import AsyncCollector, CollectorLost, RolloutWorker, training_worlds
from dprl_flight.learn.features import buffer_fields
from dprl_flight.learn.td3 import TD3
from tests.learn.conftest import tiny_config


def _streams_in(buffer: ReplayBuffer) -> set[int]:
    idx = buffer.sample(4096).index
    return set((idx // (buffer.capacity // buffer.num_streams)).tolist())


def _check_batch(buffer: ReplayBuffer, cfg) -> None:
    b = buffer.sample(256)
    assert set(b.obs) == set(buffer_fields(cfg))
    assert b.obs["depth"].dtype == np.uint8 and b.obs["depth"].shape[1:] == (1, 16, 20)
    assert np.isfinite(b.reward).all() and np.abs(b.obs["state"]).max() <= 1.0


def test_async_collector_fills_every_stream_and_takes_weights():
    # A buffer the first worker cannot wrap while the second is still starting (spawn + JIT can take tens of seconds
    # on a loaded machine; a wrapped ring would make `total == len(buffer)` fail although nothing was lost).
    cfg = tiny_config("train.collector=async", "train.workers=2", "train.buffer_size=100000")
    buffer = ReplayBuffer(cfg.train.buffer_size, cfg.train.num_envs, buffer_fields(cfg), seed=0)
    agent = TD3(cfg)
    collector = AsyncCollector(cfg, buffer, seed=0, chunk_steps=8)
    procs = list(collector.procs)
    try:
        assert len(procs) == 2 and all(p.is_alive() for p in procs)
        deadline = time.monotonic() + 90
        total = 0
        while set(collector.chunks_from) != {0, 2} and time.monotonic() < deadline:
            total += collector.collect(agent, learning=False).transitions
        assert set(collector.chunks_from) == {0, 2}, collector.chunks_from
        assert total > 0 and len(buffer) > 0
        filled = buffer.valid.reshape(buffer.num_streams, buffer.ring).sum(axis=1)
        assert filled.max() < buffer.ring - 1, f"a ring wrapped ({filled}); the test's buffer is too small"
        assert total == len(buffer)  # no transition lost between chunks (the rings have not wrapped yet)
        assert _streams_in(buffer) == {0, 1, 2, 3}
        _check_batch(buffer, cfg)
        assert collector.sent_updates == -1
        got = collector.collect(agent, learning=True)
        assert got.transitions > 0
        assert collector.sent_updates == agent.updates  # weights broadcast
    finally:
        collector.close()
    assert not any(p.is_alive() for p in procs)


def test_async_workers_that_die_end_collection_with_collector_lost():
    """Dead workers are a CollectorLost (which the trainer checkpoints and reports in one line), not a RuntimeError
    that ended the run without a checkpoint."""
    cfg = tiny_config("train.collector=async", "train.workers=2")
    buffer = ReplayBuffer(cfg.train.buffer_size, cfg.train.num_envs, buffer_fields(cfg), seed=0)
    collector = AsyncCollector(cfg, buffer, seed=0, chunk_steps=8)
    collector.wait_s = 1.0
    try:
        for p in collector.procs:
            p.kill()
            p.join(timeout=10)
        with pytest.raises(CollectorLost, match=r"no experience from the async workers for 1 s \(dead: dprl-worker-0, "
                                                r"dprl-worker-1\)"):
            collector.collect(TD3(cfg), learning=False)
    finally:
        collector.close()


def test_ray_collector_on_a_local_ray():
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'dprl-flight[ray]')")
    from dprl_flight.learn.collectors import RayCollector

    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    cfg = tiny_config("train.collector=ray", "train.workers=2")
    buffer = ReplayBuffer(cfg.train.buffer_size, cfg.train.num_envs, buffer_fields(cfg), seed=0)
    agent = TD3(cfg)
    t0 = time.monotonic()
    collector = RayCollector(cfg, buffer, seed=0, chunk_steps=8)
    try:
        assert collector.started_ray and ray.is_initialized()
        total = 0
        while (len(buffer) == 0 or _streams_in(buffer) != {0, 1, 2, 3}) and time.monotonic() - t0 < 120:
            total += collector.collect(agent, learning=False).transitions
        assert _streams_in(buffer) == {0, 1, 2, 3}
        assert total == len(buffer) > 0
        _check_batch(buffer, cfg)
        got = collector.collect(agent, learning=True)
        assert got.transitions > 0 and collector.sent_updates == agent.updates and collector.learning
    finally:
        collector.close()
    assert not ray.is_initialized()


# ------------------------------------------------------------------------------------ episode boundaries


def test_rollout_worker_chunks_keep_episode_boundaries():
    """20 steps in two chunks, max_steps 5: the buffer holds exactly the env's transitions, in order, with the final
    observation (not the next episode's first) as the next observation of every ended episode."""
    cfg = tiny_config("episode.max_steps=5", "train.num_envs=3")
    n = cfg.train.num_envs
    worker = RolloutWorker(cfg, training_worlds(cfg), 0, seed=3)
    log = {"reset": None, "steps": []}
    env_reset, env_step = worker.env.reset, worker.env.step

    def reset(**kw):
        out = env_reset(**kw)
        log["reset"] = copy.deepcopy(out)
        return out

    def step(action):
        out = env_step(action)
        log["steps"].append(copy.deepcopy(out))
        return out

    worker.env.reset, worker.env.step = reset, step
    buffer = ReplayBuffer(400, n, buffer_fields(cfg), seed=0)  # 133 slots per stream: no wrap-around
    chunks = [worker.run(10, random=True), worker.run(10, random=True)]
    for c in chunks:
        c.ingest(buffer)
    assert sum(c.transitions for c in chunks) == 20 * n == len(buffer)

    # what the env produced, per stream: (state, clean state, next state, next clean state, terminated, truncated)
    obs0, info0 = log["reset"]
    expected = [[] for _ in range(n)]
    prev_state, prev_clean = obs0["state"].copy(), info0["privileged"]["state"].copy()
    ended = 0
    for obs, reward, term, trunc, info in log["steps"]:
        done = term | trunc
        for i in range(n):
            nxt = info["final_obs"]["state"][i] if done[i] else obs["state"][i]
            nxt_clean = info["final_privileged"]["state"][i] if done[i] else info["privileged"]["state"][i]
            expected[i].append((prev_state[i], prev_clean[i], nxt, nxt_clean, bool(term[i]), bool(trunc[i])))
        ended += int(done.sum())
        prev_state, prev_clean = obs["state"].copy(), info["privileged"]["state"].copy()
    assert ended >= n * 3  # every env ended at least 3 episodes (max_steps 5), so boundaries are exercised
    assert sum(len(c.episodes) for c in chunks) == ended

    ring = buffer.ring
    truncated_seen = 0
    for s in range(n):
        slots = [s * ring + j for j in range(buffer.head[s]) if buffer.valid[s * ring + j]]
        assert len(slots) == 20
        # slots: one per step plus one unsampleable slot per ended episode (its final observation)
        assert buffer.head[s] == 20 + sum(e[4] or e[5] for e in expected[s]) + 1
        for slot, (st, cl, nst, ncl, term, trunc) in zip(slots, expected[s]):
            nxt = buffer.next_index(np.array([slot]))[0]
            np.testing.assert_array_equal(buffer.obs["state"][slot], st)
            np.testing.assert_array_equal(buffer.obs["clean_state"][slot], cl)
            np.testing.assert_array_equal(buffer.obs["state"][nxt], nst)
            np.testing.assert_array_equal(buffer.obs["clean_state"][nxt], ncl)
            assert bool(buffer.terminated[slot]) == term
            if term or trunc:
                assert not buffer.valid[nxt]  # the final observation is never a transition's start
            truncated_seen += trunc and not term
    assert truncated_seen > 0  # timeouts were stored as non-terminal (they bootstrap)
    batch = buffer.sample(512)
    assert set(np.unique(batch.terminated).tolist()) <= {0.0, 1.0}


def test_world_variants_mix_the_training_layouts_and_leave_the_held_out_worlds_alone():
    from dprl_flight.config import ConfigError, load_config
    from dprl_flight.learn.trainer import eval_worlds
    from dprl_flight.sim.world import generate_worlds

    base = load_config(None, ["train.num_envs=4"])
    mixed = load_config(None, ["train.num_envs=4",
                               'train.world_variants=["paper", "random; num_obstacles=30; radius=[1.0, 2.0]"]'])
    plain, mix = training_worlds(base), training_worlds(mixed)
    assert [len(w.cylinders) for w in mix] == [70, 30, 70, 30]
    for i in (0, 2):  # the paper entries are exactly the layouts of a run without variants
        np.testing.assert_array_equal(mix[i].cylinders, plain[i].cylinders)
    want = generate_worlds("random", [mixed.train.world_seed + 1], mixed.world.__class__(num_obstacles=30,
                                                                                       radius=(1.0, 2.0)))[0]
    np.testing.assert_array_equal(mix[1].cylinders, want.cylinders)
    radii = np.concatenate([w.cylinders[:, 2] for w in mix[1::2]])
    assert radii.min() >= 1.0 and radii.max() <= 2.0
    held, held_plain = eval_worlds(mixed)["heldout"], eval_worlds(base)["heldout"]
    assert all(np.array_equal(a.cylinders, b.cylinders) for a, b in zip(held, held_plain))
    for bad, named in (('["desert"]', "generator"), ('["random; num_obstacles=-3"]', "num_obstacles"),
                       ('["random; no_such_field=1"]', "no_such_field")):
        with pytest.raises(ConfigError, match="train.world_variants") as err:
            load_config(None, [f"train.world_variants={bad}"])
        assert named in str(err.value)
