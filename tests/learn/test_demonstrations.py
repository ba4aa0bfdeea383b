"""The map-building planner as a teacher (train.demonstrations): its episodes stored as ordinary transitions, drawn
in each batch at demo_ratio, the behaviour-cloning term and its schedule, and a resumed run keeping them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dprl_flight.config import ConfigError
from dprl_flight.eval.planner import MapBuildingPlanner
from dprl_flight.learn import demonstrations
from dprl_flight.learn.buffer import Batch
from dprl_flight.learn.collectors import RolloutWorker, training_worlds
from dprl_flight.learn.features import buffer_fields
from dprl_flight.learn.td3 import TD3
from dprl_flight.learn.trainer import Trainer

from .conftest import hand_batch, tiny_config

DEMO = ["train.demonstrations=6"]


def test_demonstrations_are_the_planners_episodes_as_ordinary_transitions():
    cfg = tiny_config(*DEMO)
    buf, info = demonstrations.collect_demonstrations(cfg, seed=3)
    # 6 episodes over 4 envs: each env flies its share (2), all of them recorded whole
    assert info["episodes"] == 8 and info["success_rate"] == 1.0, info
    assert set(buf.fields) == set(buffer_fields(cfg))  # the actor's and the critic's fields, as the run's buffer
    assert len(buf) == info["transitions"] and info["transitions"] >= 8 * 10
    # each episode ends in its buffer: the terminated flags are the successes, one per episode
    assert int(buf.terminated[buf.valid].sum()) == 8
    # the stored actions are the planner's on the stored observations: replay the first env's steps through a
    # fresh planner (it is deterministic given its inputs) and compare
    ring = buf.ring
    slots = [j for j in range(ring) if buf.valid[j]][:10]
    replayed = MapBuildingPlanner(cfg)
    worker = RolloutWorker(cfg, training_worlds(cfg), 0, 3)
    obs, info0 = worker.env.reset()
    first = replayed({"depth": obs["depth"], "state": obs["state"]}, {"goal": info0["privileged"]["goal"]})
    np.testing.assert_array_equal(buf.obs["depth"][slots[0]], obs["depth"][0])
    np.testing.assert_allclose(buf.action[slots[0]], first[0], atol=1e-6)


def test_each_batch_draws_its_share_from_the_demonstrations(tmp_path):
    cfg = tiny_config(*DEMO, "train.batch_size=64", "train.demo_ratio=0.25")
    tr = Trainer(cfg, tmp_path / "run", progress=False)
    tr.demos, _ = demonstrations.collect_demonstrations(cfg, seed=1)
    tr.collector = None
    # an online buffer of other actions (a constant the planner never flies)
    rng = np.random.default_rng(0)
    b = hand_batch(cfg, n=4)
    fields = {k: b.obs[k] for k in tr.buffer.fields}
    tr.buffer.begin(np.arange(4), fields)
    for _ in range(20):
        tr.buffer.append(np.arange(4), np.full((4, 4), -0.123, np.float32), rng.normal(size=4), np.zeros(4),
                         np.zeros(4), fields)
    batch = tr.sample()
    assert len(batch) == 64 and batch.demo.sum() == 16
    assert np.all(batch.action[~batch.demo] == -0.123) and not np.any(batch.action[batch.demo] == -0.123)
    assert batch.discount is not None and batch.weight is None


def test_the_bc_weight_decays_linearly_from_learning_starts():
    cfg = tiny_config(*DEMO, "train.bc_weight=0.4", "train.bc_decay_steps=1000", "train.learning_starts=400")
    tr = Trainer.__new__(Trainer)
    tr.cfg = cfg
    assert [tr.bc_weight_at(s) for s in (0, 400, 900, 1400, 5000)] == pytest.approx([0.4, 0.4, 0.2, 0.0, 0.0])
    tr.cfg = tiny_config(*DEMO, "train.bc_weight=0.4")
    assert tr.bc_weight_at(10**6) == 0.4  # bc_decay_steps = 0: constant


def test_the_bc_term_pulls_the_actor_to_the_demonstrated_actions():
    """On demonstration rows only: the same critic and batch, the actor moves towards a = +0.5 with the term and
    not without it."""
    cfg = tiny_config(*DEMO, "train.policy_delay=1")
    moved = {}
    for weight in (0.0, 5.0):
        torch.manual_seed(0)
        agent = TD3(cfg)
        agent.bc_weight = weight
        b = hand_batch(cfg, n=32)
        taught = agent.scale.to_physical(np.full((32, 4), 0.5, np.float32)).astype(np.float32)
        batch = Batch(b.obs, b.next_obs, taught, b.reward, b.terminated, demo=np.arange(32) < 16)
        for _ in range(60):
            out = agent.update(batch)
        assert ("bc_loss" in out) == (weight > 0)
        pi = agent.scale.to_normalized(agent.act(b.obs["depth"], b.obs["state"]))
        moved[weight] = float(((pi - 0.5) ** 2).mean())
    assert moved[5.0] < 0.5 * moved[0.0], moved


def test_a_resumed_run_keeps_its_demonstrations(tmp_path, capsys):
    out = tmp_path / "run"
    cfg = tiny_config(*DEMO, "train.total_steps=500", "train.learning_starts=200", "train.checkpoint_interval=500")
    summary = Trainer(cfg, out, progress=False).run()
    assert summary["demonstrations"]["episodes"] == 8
    saved = (out / "demonstrations.npz").read_bytes()
    assert "flying 6 demonstrations" in capsys.readouterr().out
    more = tiny_config(*DEMO, "train.total_steps=700", "train.learning_starts=200", "train.checkpoint_interval=500")
    tr = Trainer(more, out, resume=True, progress=False)
    assert tr.demos is not None and len(tr.demos) == summary["demonstrations"]["transitions"]
    tr.run()
    assert "flying" not in capsys.readouterr().out  # reloaded, not flown again
    assert (out / "demonstrations.npz").read_bytes() == saved


def test_demonstrations_need_what_the_planner_reads():
    with pytest.raises(ConfigError, match="train.demonstrations: the planner needs"):
        tiny_config(*DEMO, "camera.mount=body")
    with pytest.raises(ConfigError, match="prioritised replay"):
        tiny_config(*DEMO, "train.replay_alpha=0.6")
    with pytest.raises(ConfigError, match="train.demo_ratio"):
        tiny_config(*DEMO, "train.demo_ratio=1.0")
