"""TD3 with a privileged critic: it learns, each network gets exactly the inputs its mode names, terminal
transitions do not bootstrap, and target networks stay in eval mode with copied BatchNorm statistics."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from dprl_flight.config import ConfigError
from dprl_flight.eval.metrics import evaluate_policy
from dprl_flight.learn.td3 import TD3, to_tensors
from dprl_flight.learn.trainer import Trainer, eval_seed, eval_worlds
from tests.learn.conftest import hand_batch, tiny_config

# ------------------------------------------------------------------------------------------------ learning


# The learning test's task: conftest's tiny task with the goal 6 m away instead of 12 m and 40-step episodes instead
# of 60, evaluated every 400 env steps. In that empty world, with the state in the heading frame and every start facing
# the goal, all evaluation episodes are the same episode up to the sensor noise: an evaluation's SR is 0 or 1 (does
# the deterministic trajectory pass within 2 m of the goal in time), so a single final evaluation is a coin flip that
# float rounding can tip (the 12 m task at 2 400 steps: 3 of 12 seed x n_step runs at 80 % on an AVX2 CPU). What holds
# on any CPU is that the learner gets there: measured (docs/results/tiny_task_seeds.json), every one of seeds 0-5 x
# n_step 1 and 3, with AVX2 kernels and with ATEN_CPU_CAPABILITY=default, scored 100 % held-out at an evaluation by
# 2 000 steps, while untrained actors score 0 %.
LEARN = ["world.goal_circle_radius=6", "episode.max_steps=40", "train.total_steps=2400", "train.eval_interval=400"]
# The light model's fitted default has a 0.09 s velocity dead time (docs/dynamics.md): an action then acts mostly in
# the next step, and 1-step TD3 credits the wrong action. Measured on this task (AVX2 CPU): with the dead time, 3-step
# returns reach 100 % on 6 of 6 seeds by 2 000 steps while 1-step returns fail on 5 of 6; without it both learn on 6
# of 6 (docs/results/tiny_task_dead_time.json). So the 1-step case runs without the dead time (it tests the learner's
# 1-step path) and the 3-step case on the defaults.
WITHOUT_DEAD_TIME = {1: ["dynamics.velocity_delay=0"], 3: []}


@pytest.mark.parametrize("n_step", [1, 3])
def test_td3_learns_the_tiny_task(tmp_path, n_step):
    """With 1-step and with 3-step returns (the `fast` preset's), within 2 400 env steps (1 000 updates) the actor
    flies to held-out goals it never trained on: the run's best evaluation (best.pt, chosen on the held-out worlds
    here) scores >= 80 % against an untrained actor's <= 20 %, and best.pt's actor scores it again when reloaded.
    Not pinned to a seed's rounding: see LEARN for the measurement over seeds and CPU kernels."""
    from dprl_flight.learn.trainer import load_checkpoint

    cfg = tiny_config(*LEARN, f"train.n_step={n_step}", *WITHOUT_DEAD_TIME[n_step])
    worlds = eval_worlds(cfg)["heldout"]
    per_world = max(1, round(cfg.train.eval_episodes / len(worlds)))  # as Trainer.evaluate
    torch.manual_seed(cfg.seed)
    fresh = TD3(cfg)
    before = evaluate_policy(lambda obs, priv: fresh.act(obs["depth"], obs["state"]), cfg, worlds, per_world,
                             seed=eval_seed(cfg))
    assert before["episodes"] == cfg.train.eval_episodes
    assert before["sr"] <= 0.2, before

    summary = Trainer(cfg, tmp_path / "run", progress=False).run()
    assert summary["status"] == "finished"
    assert summary["env_steps"] >= cfg.train.total_steps
    assert summary["final_eval"]["heldout_episodes"] == before["episodes"]  # the same protocol as `before`
    best = summary["best"]
    assert best["on"] == "heldout" and best["step"] <= cfg.train.total_steps
    assert best["sr"] >= 0.8, summary
    assert best["sr"] - before["sr"] >= 0.6
    assert best["aer"] > before["aer"]

    # the checkpoint kept for that evaluation flies as scored
    learned = TD3(cfg)
    learned.load_state_dict(load_checkpoint(tmp_path / "run" / "best.pt")["agent"])
    again = evaluate_policy(lambda obs, priv: learned.act(obs["depth"], obs["state"]), cfg, worlds, per_world,
                            seed=eval_seed(cfg))
    assert again["sr"] == best["sr"]


# ------------------------------------------------------------------------------------------------- routing

NOISY = {"depth": 0.0, "state": -0.5}
EXPECTED_CRITIC = {
    "none": {"depth": 0.0, "state": -0.5},
    "clean": {"clean_depth": 1.0, "clean_state": 0.5},
    "clean+noisy": {"depth": 0.0, "state": -0.5, "clean_depth": 1.0, "clean_state": 0.5},
    "compact": {"clean_state": 0.5, "priv": 0.25},
    "noisy-compact": {"state": -0.5, "noisy_profile": 1.0},  # read from the noisy depth (0 = nothing in range)
}


def _values(t: torch.Tensor) -> list[float]:
    return sorted(set(np.round(t.detach().float().cpu().numpy().ravel(), 6).tolist()))


def _record_critic(monkeypatch, module, name: str, calls: list, tag: str):
    orig = getattr(module, name)

    def wrapper(inputs, action):
        calls.append((tag, {k: _values(v) for k, v in inputs.items()}, tuple(action.shape)))
        return orig(inputs, action)

    monkeypatch.setattr(module, name, wrapper)


def _record_actor(monkeypatch, module, calls: list, tag: str):
    # every forward pass of an actor goes through preactivation (normalized() is its tanh)
    orig = module.preactivation

    def wrapper(depth, state):
        calls.append((tag, {"depth": _values(depth), "state": _values(state)}))
        return orig(depth, state)

    monkeypatch.setattr(module, "preactivation", wrapper)


@pytest.mark.parametrize("mode", ["clean", "none", "compact", "clean+noisy", "noisy-compact"])
def test_update_routes_clean_inputs_to_the_critic_and_noisy_ones_to_the_actor(monkeypatch, mode):
    cfg = tiny_config(f"train.privileged={mode}")
    torch.manual_seed(0)
    agent = TD3(cfg)
    critic_calls, actor_calls = [], []
    _record_critic(monkeypatch, agent.critic, "forward", critic_calls, "critic")
    _record_critic(monkeypatch, agent.critic, "q1", critic_calls, "critic.q1")
    _record_critic(monkeypatch, agent.critic_target, "forward", critic_calls, "critic_target")
    _record_actor(monkeypatch, agent.actor, actor_calls, "actor")
    _record_actor(monkeypatch, agent.actor_target, actor_calls, "actor_target")

    batch = hand_batch(cfg, n=8)  # noisy depth 0 / state -0.5; clean depth 255 / state +0.5; priv 0.25
    assert cfg.train.policy_delay == 2
    for _ in range(2):  # the second update runs the delayed actor update
        out = agent.update(batch)
    assert "actor_loss" in out and np.isfinite(out["actor_loss"]) and np.isfinite(out["critic_loss"])

    tags = [c[0] for c in critic_calls]
    assert sorted(tags) == sorted(["critic", "critic", "critic_target", "critic_target", "critic.q1"])
    want = {k: [v] for k, v in EXPECTED_CRITIC[mode].items()}
    for tag, seen, action_shape in critic_calls:
        assert seen == want, (mode, tag, seen)
        assert action_shape == (8, 4)
    assert sorted(c[0] for c in actor_calls) == ["actor", "actor_target", "actor_target"]
    for tag, seen in actor_calls:
        assert seen == {k: [v] for k, v in NOISY.items()}, (mode, tag, seen)


# --------------------------------------------------------------------------------- terminal vs truncated


def agent_with_fixed_target(monkeypatch, C: float) -> tuple:
    """(cfg, agent, seen): a tiny-task agent whose target critic answers (C, C + 5) for every sample, so the TD
    target is known exactly, and whose online critic's (Q1, Q2) of each update are recorded in `seen`."""
    cfg = tiny_config()
    torch.manual_seed(0)
    agent = TD3(cfg)
    monkeypatch.setattr(agent.critic_target, "forward", lambda inputs, action: (
        torch.full((action.shape[0], 1), C), torch.full((action.shape[0], 1), C + 5.0)))
    seen, orig = [], agent.critic.forward

    def record(inputs, action):
        q1, q2 = orig(inputs, action)
        seen.append((q1.detach().clone(), q2.detach().clone()))
        return q1, q2

    monkeypatch.setattr(agent.critic, "forward", record)
    return cfg, agent, seen


@pytest.mark.parametrize("discount", [None, [0.99 ** 3, 0.99, 0.99 ** 2, 0.99 ** 3]])
def test_terminated_transitions_do_not_bootstrap(monkeypatch, discount):
    """target = r + (1 - terminated) * gamma^n * min(Q1', Q2'): with Q' = (C, C + 5) the target is exact. Without a
    `discount` field the batch is 1-step (gamma); with one (n-step samples) each row bootstraps with its own."""
    C = 1000.0
    cfg, agent, seen_q = agent_with_fixed_target(monkeypatch, C)
    reward = np.array([1.0, -2.0, 0.5, 3.0], np.float32)
    terminated = np.array([1.0, 0.0, 1.0, 0.0], np.float32)  # truncation is terminated = 0 in the buffer
    batch = hand_batch(cfg, n=4, reward=reward, terminated=terminated)
    gamma_n = np.full(4, cfg.train.gamma, np.float32)
    if discount is not None:
        gamma_n = batch.discount = np.array(discount, np.float32)
    out = agent.update(batch)

    target = torch.from_numpy(reward + (1.0 - terminated) * gamma_n * C).unsqueeze(1)
    q1, q2 = seen_q[0]
    expected = (((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean()).item()
    assert out["critic_loss"] == pytest.approx(expected, rel=1e-5)
    # without the terminal mask every row would bootstrap: a very different loss
    all_boot = torch.from_numpy(reward + cfg.train.gamma * C).unsqueeze(1)
    wrong = (((q1 - all_boot) ** 2).mean() + ((q2 - all_boot) ** 2).mean()).item()
    assert abs(out["critic_loss"] - wrong) > 1e5


def test_importance_weights_scale_each_samples_squared_error_and_td_errors_are_the_larger_heads(monkeypatch):
    """With batch.weight the critic loss is mean(w (Q1 - y)^2) + mean(w (Q2 - y)^2), and agent.td_error (what a
    prioritised buffer's priorities come from) is max(|Q1 - y|, |Q2 - y|) per sample; target Q' fixed at (C, C + 5)."""
    C = 10.0
    cfg, agent, seen = agent_with_fixed_target(monkeypatch, C)
    reward = np.array([1.0, -2.0, 0.5, 3.0], np.float32)
    batch = hand_batch(cfg, n=4, reward=reward, terminated=np.zeros(4, np.float32))
    batch.weight = np.array([1.0, 0.5, 0.25, 0.0], np.float32)
    out = agent.update(batch)
    q1, q2 = (q.squeeze(1).numpy().astype(np.float64) for q in seen[0])
    y = reward + cfg.train.gamma * C
    w = batch.weight.astype(np.float64)
    assert out["critic_loss"] == pytest.approx(np.mean(w * (q1 - y) ** 2) + np.mean(w * (q2 - y) ** 2), rel=1e-5)
    np.testing.assert_allclose(agent.td_error, np.maximum(abs(q1 - y), abs(q2 - y)), rtol=1e-5)
    # unweighted, the same batch gives the plain TD3 loss
    batch.weight = None
    agent.update(batch)
    q1, q2 = (q.squeeze(1).numpy().astype(np.float64) for q in seen[1])
    assert agent.last["critic_loss"] == pytest.approx(np.mean((q1 - y) ** 2) + np.mean((q2 - y) ** 2), rel=1e-5)


def test_a_prioritised_run_trains_and_refreshes_the_priorities_it_sampled(tmp_path):
    """train.replay_alpha > 0: the trainer draws by priority and writes the sample's TD errors back, so after a
    short run the priorities are no longer all the new-transition value; replay_alpha out of range is refused."""
    cfg = tiny_config("train.total_steps=600", "train.learning_starts=200", "train.eval_interval=600",
                      "train.eval_episodes=4", "train.replay_alpha=0.6")
    tr = Trainer(cfg, tmp_path / "run", progress=False)
    tr.run()
    p = tr.buffer.priority[tr.buffer.valid]
    assert tr.agent.updates > 0 and np.isfinite(p).all() and (p > 0).all()
    assert len(np.unique(p)) > 10, "no TD error was written back"
    with pytest.raises(ConfigError, match="train.replay_alpha"):
        tiny_config("train.replay_alpha=1.5")


# --------------------------------------------------------------------------------------- target networks


def _bn_buffers(module):
    return {k: v.clone() for k, v in module.state_dict().items() if "running" in k or "num_batches" in k}


def test_target_networks_stay_in_eval_mode_and_soft_update_copies_batchnorm_buffers():
    cfg = tiny_config("train.privileged=clean")
    torch.manual_seed(0)
    agent = TD3(cfg)
    rng = np.random.default_rng(1)
    batch = hand_batch(cfg, n=16)
    for part in (batch.obs, batch.next_obs):  # varied inputs so BatchNorm statistics are non-trivial
        for k, v in part.items():
            part[k] = (rng.integers(0, 256, v.shape).astype(np.uint8) if v.dtype == np.uint8
                              else rng.uniform(-1, 1, v.shape).astype(np.float32))

    agent.update(batch)  # critic only (policy_delay 2)
    target_before = {k: v.clone() for k, v in agent.actor_target.state_dict().items()}
    critic_target_before = {k: v.clone() for k, v in agent.critic_target.state_dict().items()}
    agent.update(batch)  # critic + actor + soft updates

    for net in (agent.actor_target, agent.critic_target):
        assert not any(m.training for m in net.modules()), "a target network left eval mode"
    assert agent.actor.training and agent.critic.training

    for online, target, before in ((agent.actor, agent.actor_target, target_before),
                                   (agent.critic, agent.critic_target, critic_target_before)):
        src, dst = _bn_buffers(online), _bn_buffers(target)
        assert src and set(src) == set(dst)
        for k in src:
            assert torch.equal(src[k], dst[k]), k  # copied, not averaged
        assert any(not torch.equal(dst[k], before[k]) for k in dst)  # and they did change
        # parameters: Polyak averaging with tau
        tau = cfg.train.tau
        online_p = dict(online.named_parameters())
        for name, p in target.named_parameters():
            expected = (1 - tau) * before[name] + tau * online_p[name].detach()
            torch.testing.assert_close(p, expected, rtol=1e-5, atol=1e-7)
    running_mean = [k for k in _bn_buffers(agent.actor) if k.endswith("running_mean")]
    assert running_mean and torch.equal(agent.actor_target.state_dict()[running_mean[0]],
                                        agent.actor.state_dict()[running_mean[0]])


# ---------------------------------------------------------------------------------------- averaged actor


def test_averaged_actor_follows_the_actor_at_its_own_rate_and_survives_a_checkpoint():
    cfg = tiny_config("train.actor_ema=0.25")
    torch.manual_seed(0)
    agent = TD3(cfg)
    assert TD3(tiny_config()).actor_ema is None  # off by default
    batch = hand_batch(cfg, n=16)
    before = {k: v.clone() for k, v in agent.actor_ema.state_dict().items()}
    torch.manual_seed(1)  # the target smoothing noise, drawn alike in the run without an average below
    agent.update(batch)  # critic only: the average does not move
    assert all(torch.equal(v, before[k]) for k, v in agent.actor_ema.state_dict().items())
    agent.update(batch)  # actor update, then the average takes a quarter step towards it
    online = dict(agent.actor.named_parameters())
    for name, p in agent.actor_ema.named_parameters():
        torch.testing.assert_close(p, 0.75 * before[name] + 0.25 * online[name].detach(), rtol=1e-5, atol=1e-7)
        assert not p.requires_grad
    # ...its parameters only: the online actor's BatchNorm statistics moved, the average's stay its own
    for name, b in agent.actor_ema.named_buffers():
        assert torch.equal(b, before[name]), name
    assert not torch.equal(dict(agent.actor.named_buffers())["encoder.features.1.running_mean"],
                           before["encoder.features.1.running_mean"])
    assert not agent.actor_ema.training
    assert any(not torch.equal(p, online[n]) for n, p in agent.actor_ema.named_parameters())

    # the average only reads the actor: the same updates without it leave the very same networks
    torch.manual_seed(0)
    plain = TD3(tiny_config())
    torch.manual_seed(1)
    plain.update(batch)
    plain.update(batch)
    for net, ref in ((agent.actor, plain.actor), (agent.critic, plain.critic), (agent.actor_target, plain.actor_target)):
        assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), ref.state_dict().values()))

    state = agent.state_dict()
    restored = TD3(cfg)
    restored.load_state_dict(state)
    assert all(torch.equal(v, state["actor_ema"][k]) for k, v in restored.actor_ema.state_dict().items())
    # a checkpoint from before the average was switched on: the average starts from the saved actor
    del state["actor_ema"]
    restored.load_state_dict(state)
    assert all(torch.equal(v, state["actor"][k]) for k, v in restored.actor_ema.state_dict().items())


def test_batchnorm_refit_gives_each_layer_the_statistics_of_its_own_features():
    from dprl_flight.learn.td3 import make_actor, refit_batchnorm, to_tensors

    cfg = tiny_config()
    torch.manual_seed(0)
    actor = make_actor(cfg)
    with torch.no_grad():  # weights unlike the initial ones, so that wrong statistics would show
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    rng = np.random.default_rng(0)
    c = cfg.camera
    depth = rng.integers(0, 256, (512, 1, c.height, c.width), dtype=np.uint8)
    state = rng.normal(size=(512, actor.state_dim)).astype(np.float32)
    refit_batchnorm(actor, depth, state, batch=128)
    assert not actor.training
    # reference: every layer's input features over all 512 observations in one pass, normalised in batch mode
    # layer by layer (what the network computes in train mode on the whole set, not on 4 batches)
    x = to_tensors({"depth": depth}, "cpu")["depth"]
    norms = 0
    with torch.no_grad():
        for layer in actor.encoder.features:
            if isinstance(layer, torch.nn.BatchNorm2d):
                norms += 1
                mean, var = x.mean((0, 2, 3)), x.var((0, 2, 3))
                # deeper layers see inputs normalised per batch of 128: equal to the one-pass figures up to ~1e-3 std
                torch.testing.assert_close(layer.running_mean, mean, rtol=0, atol=1e-3 * float(var.sqrt().max()))
                torch.testing.assert_close(layer.running_var, var, rtol=0.02, atol=1e-6)
                assert layer.momentum == 0.1  # restored
                x = (x - mean[None, :, None, None]) / torch.sqrt(var[None, :, None, None] + layer.eps)
                x = x * layer.weight[None, :, None, None] + layer.bias[None, :, None, None]
            else:
                x = layer(x)
    assert norms == 3
    with pytest.raises(ValueError, match="at least 2 observations"):
        refit_batchnorm(actor, depth[:1], state[:1])


def test_learning_rate_schedule_is_linear_from_learning_starts_to_total_steps():
    cfg = tiny_config("train.learning_rate=1e-3", "train.learning_rate_final=0.1", "train.learning_starts=400",
                      "train.total_steps=2400")
    agent = TD3(cfg)
    at = agent.learning_rate_at
    assert at(0) == at(400) == pytest.approx(1e-3)
    assert at(1400) == pytest.approx(0.55e-3)  # half way: 1 - 0.5 * 0.9
    assert at(2400) == at(10_000) == pytest.approx(1e-4)  # held at the final rate past total_steps
    agent.set_learning_rate(at(1400))
    assert {g["lr"] for opt in (agent.actor_opt, agent.critic_opt) for g in opt.param_groups} == {at(1400)}
    assert TD3(tiny_config()).learning_rate_at(2400) == pytest.approx(3e-4)  # constant by default


# ----------------------------------------------------------------------------------------------- critic modes


def test_a_new_critic_mode_is_one_registry_entry(monkeypatch):
    """Registered alone (no other edit), a mode's fields are stored, routed to its critic, and it trains."""
    from dprl_flight.learn.critic_modes import CRITIC_MODES, CriticMode
    from dprl_flight.learn.features import buffer_fields

    monkeypatch.setitem(CRITIC_MODES, "clean-depth-only", CriticMode(("clean_depth",), "cnn", True, "test mode"))
    cfg = tiny_config()
    cfg.train.privileged = "clean-depth-only"  # the config's choices are read from the registry at import
    assert set(buffer_fields(cfg)) == {"depth", "state", "clean_depth"}
    torch.manual_seed(0)
    agent = TD3(cfg)
    seen = []
    orig = agent.critic.forward
    monkeypatch.setattr(agent.critic, "forward", lambda inputs, a: seen.append(set(inputs)) or orig(inputs, a))
    out = agent.update(hand_batch(cfg))
    assert seen and all(keys == {"clean_depth"} for keys in seen)
    assert np.isfinite(out["critic_loss"])


# --------------------------------------------------------------------------------------- learner options


def test_random_shift_is_a_whole_pixel_shift_with_edges_repeated():
    """Against numpy's edge padding: every output image is the input padded by `pad` (edge mode) and cropped at
    one offset in [0, 2 pad] per axis; offsets differ between images."""
    from dprl_flight.learn.td3 import random_shift

    pad = 2
    x = torch.rand(32, 1, 6, 7)
    out = random_shift(x, pad, generator=torch.Generator().manual_seed(0)).numpy()
    offsets = set()
    for i in range(len(x)):
        padded = np.pad(x[i, 0].numpy(), pad, mode="edge")
        hits = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                if np.array_equal(padded[dy:dy + 6, dx:dx + 7], out[i, 0])]
        assert hits, i
        offsets.add(hits[0])
    assert len(offsets) > 5


@pytest.mark.parametrize("options", [["train.augment_shift=2"], ["train.critic_layer_norm=true",
                                                                  "train.critic_dropout=0.01"],
                                     ["train.actor_norm=layer"]])
def test_learner_options_build_and_update(options):
    cfg = tiny_config("train.privileged=clean", *options)
    torch.manual_seed(0)
    agent = TD3(cfg)
    for _ in range(2):
        out = agent.update(hand_batch(cfg, n=16))
    assert np.isfinite(out["critic_loss"]) and np.isfinite(out["actor_loss"])
    names = {type(m).__name__ for m in agent.critic.modules()}
    assert ("LayerNorm" in names) == cfg.train.critic_layer_norm
    assert ("Dropout" in names) == (cfg.train.critic_dropout > 0)
    actor_norms = {type(m).__name__ for m in agent.actor.modules()} & {"BatchNorm2d", "GroupNorm"}
    assert actor_norms == ({"GroupNorm"} if cfg.train.actor_norm == "layer" else {"BatchNorm2d"})


def test_a_layer_norm_actor_behaves_alike_in_train_and_eval_mode():
    """No batch statistics: a sample's action does not depend on the rest of the batch or on the mode."""
    cfg = tiny_config("train.actor_norm=layer")
    torch.manual_seed(0)
    actor = TD3(cfg).actor
    depth, state = torch.rand(8, 1, cfg.camera.height, cfg.camera.width), torch.rand(8, 8) * 2 - 1
    with torch.no_grad():
        train_mode = actor.train().normalized(depth, state)
        alone = actor.eval().normalized(depth[:1], state[:1])
    torch.testing.assert_close(train_mode[:1], alone, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", ["clean", "compact"])
def test_the_actor_step_takes_the_gradient_loss_backward_would_give_the_actor(mode):
    """actor_gradients skips the critic's weight gradients and its encoder's backward pass; the actor's own
    gradients must be those of the textbook -Q1(s, pi(s)).mean().backward(), and the critic must be left as it was
    (weights, BatchNorm statistics and .grad)."""
    cfg = tiny_config(f"train.privileged={mode}")
    torch.manual_seed(0)
    agent = TD3(cfg)
    agent.update(hand_batch(cfg, n=16))  # one critic step, so the critic is not at its initialisation
    batch = hand_batch(cfg, n=16)
    obs = to_tensors(batch.obs, agent.device)
    obs["depth"] = obs["depth"] + torch.rand_like(obs["depth"]) * 0.5  # not a constant image: BatchNorm has work
    actor_in, critic_in = (obs["depth"], obs["state"]), {k: obs[k] for k in agent.critic_fields}

    ref_actor, ref_critic = copy.deepcopy(agent.actor), copy.deepcopy(agent.critic)
    ref_loss = -ref_critic.q1(critic_in, ref_actor.normalized(*actor_in)).mean()
    ref_loss.backward()
    critic_before = copy.deepcopy(agent.critic.state_dict())
    critic_grads = [p.grad.clone() for p in agent.critic.parameters()]  # from the critic step

    loss, grads = agent.actor_gradients(actor_in, critic_in)
    assert loss.item() == pytest.approx(ref_loss.item(), rel=1e-6)
    for (name, p), g in zip(ref_actor.named_parameters(), grads):
        assert g is not None, name
        torch.testing.assert_close(g, p.grad, rtol=1e-5, atol=1e-7, msg=name)
    assert any(g.abs().sum() > 0 for g in grads)
    for name, value in agent.critic.state_dict().items():
        if not name.endswith("num_batches_tracked"):
            torch.testing.assert_close(value, ref_critic.state_dict()[name], msg=name)  # same BatchNorm update
            assert torch.equal(critic_before[name], value) or "running" in name, name
    assert all(torch.equal(p.grad, g) for p, g in zip(agent.critic.parameters(), critic_grads))


def test_the_preactivation_penalty_adds_its_own_gradient_and_nothing_else():
    """actor_preact_penalty = w adds w * mean(u^2) to the actor's loss, u the pre-tanh outputs: its gradients are
    those of the plain loss plus w times the gradient of mean(u^2), and w = 0 is the plain TD3 loss."""
    torch.manual_seed(0)
    w = 0.05
    agents = {}
    for penalty in (0.0, w):
        torch.manual_seed(0)
        agents[penalty] = TD3(tiny_config("train.privileged=compact", f"train.actor_preact_penalty={penalty}"))
    plain, penalised = agents[0.0], agents[w]
    batch = hand_batch(plain.cfg, n=16)
    obs = to_tensors(batch.obs, plain.device)
    obs["depth"] = obs["depth"] + torch.rand_like(obs["depth"]) * 0.5  # not a constant image: BatchNorm has work
    actor_in, critic_in = (obs["depth"], obs["state"]), {k: obs[k] for k in plain.critic_fields}
    loss0, g0 = plain.actor_gradients(actor_in, critic_in)
    loss1, g1 = penalised.actor_gradients(actor_in, critic_in)

    ref = copy.deepcopy(plain.actor)
    u = ref.preactivation(*actor_in)
    (u.pow(2).mean()).backward()
    assert loss1.item() == pytest.approx(loss0.item() + w * u.pow(2).mean().item(), rel=1e-5)
    for (name, p), a, b in zip(ref.named_parameters(), g0, g1):
        torch.testing.assert_close(b, a + w * p.grad, rtol=1e-4, atol=1e-6, msg=name)
    with torch.no_grad():  # normalized() is the tanh of preactivation()
        torch.testing.assert_close(plain.actor.normalized(*actor_in), torch.tanh(plain.actor.preactivation(*actor_in)))


def test_a_negative_preactivation_penalty_is_refused_by_name():
    with pytest.raises(ConfigError, match="train.actor_preact_penalty"):
        tiny_config("train.actor_preact_penalty=-0.1")
