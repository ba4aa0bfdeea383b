"""TD3 with a privileged critic (the DPRL learner), in one readable file.

The actor maps the noisy observation (depth, state) to an action; the twin critics score (critic inputs, action)
where the critic inputs depend on `train.privileged` (the registry critic_modes.CRITIC_MODES): in `clean` mode the
critic sees only the noise-free depth and state, so value estimates are not corrupted by the sensor noise the actor
must live with. Everything else is Fujimoto et al.'s TD3: clipped double Q, delayed policy updates, target policy
smoothing.

Actions inside the learner are normalised to [-1, 1] (the actor's tanh output); the env gets them mapped onto the
action ranges (ActionScale). BatchNorm: the online networks train in train mode; target networks always run in eval
mode with running statistics copied from the online networks at every soft update. The averaged actor
(train.actor_ema, evaluation only) averages the parameters alone: its statistics are re-estimated for its own
weights (refit_batchnorm).
"""

from __future__ import annotations

import copy
import time
from contextlib import nullcontext

import numpy as np
import torch
import torch.nn.functional as F

from dprl_flight.config import Config
from dprl_flight.learn.buffer import Batch
from dprl_flight.learn.critic_modes import CRITIC_MODES
from dprl_flight.learn.features import critic_vector_dim
from dprl_flight.learn.networks import Actor, TwinCritic, soft_update
from dprl_flight.learn.precision import resolve_precision
from dprl_flight.observation import action_bounds, action_dim, state_dim


class ActionScale:
    """The affine map between the normalised [-1, 1] actions TD3 works on and the env's physical actions."""

    def __init__(self, cfg: Config):
        low, high = action_bounds(cfg)
        self.low, self.high = low.astype(np.float32), high.astype(np.float32)
        self.mid, self.half = (self.high + self.low) / 2, (self.high - self.low) / 2

    def to_physical(self, normalized: np.ndarray) -> np.ndarray:
        return normalized * self.half + self.mid

    def to_normalized(self, physical: np.ndarray) -> np.ndarray:
        return ((physical - self.mid) / self.half).astype(np.float32)

    def random(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n uniformly random physical actions (the warm-up policy)."""
        return self.to_physical(rng.uniform(-1.0, 1.0, (n, len(self.low))))


def make_actor(cfg: Config) -> Actor:
    low, high = action_bounds(cfg)
    return Actor(high.tolist(), state_dim=state_dim(cfg), action_low=low.tolist(), norm=cfg.train.actor_norm)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's augmentation: each (C, H, W) image moved by its own random whole-pixel offset in [-pad, pad] along each
    axis, the edge pixels repeated into the gap (replicate padding, then a crop at the offset)."""
    n, c, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dy, dx = (torch.randint(0, 2 * pad + 1, (2, n), generator=generator, device=images.device))
    rows = (torch.arange(h, device=images.device)[None, :] + dy[:, None])  # (N, H) rows of the padded image
    cols = (torch.arange(w, device=images.device)[None, :] + dx[:, None])  # (N, W)
    batch = torch.arange(n, device=images.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[batch, rows[:, :, None], cols[:, None, :]]  # (N, H, W, C)
    return out.permute(0, 3, 1, 2).contiguous()


def to_tensors(fields: dict[str, np.ndarray], device) -> dict[str, torch.Tensor]:
    """Numpy buffer fields -> float tensors; uint8 depth becomes the network's [0, 1] input (depth_to_network)."""
    out = {}
    for name, value in fields.items():
        t = torch.from_numpy(np.ascontiguousarray(value)).to(device, non_blocking=True)
        out[name] = t.float().div_(255.0) if t.dtype == torch.uint8 else t.float()
    return out


@torch.no_grad()
def policy_actions(actor: Actor, depth_u8: np.ndarray, state: np.ndarray, scale: ActionScale, noise: float = 0.0,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """Physical actions (N, action_dim) of `actor` (run in eval mode) for the actor's observation, plus Gaussian
    exploration noise of std `noise` on the normalised scale; the one acting path of training, collection and
    evaluation."""
    was_training = actor.training
    actor.eval()
    device = next(actor.parameters()).device
    x = to_tensors({"depth": depth_u8, "state": state}, device)
    a = actor.normalized(x["depth"], x["state"]).float().cpu().numpy()
    actor.train(was_training)
    if noise > 0:
        a = np.clip(a + (rng or np.random.default_rng()).normal(0.0, noise, a.shape), -1.0, 1.0)
    return scale.to_physical(a)


@torch.no_grad()
def refit_batchnorm(net: Actor, depth_u8: np.ndarray, state: np.ndarray, batch: int = 256) -> Actor:
    """Re-estimates `net`'s BatchNorm running statistics, in place, as the average over these observations of
    the statistics its training-mode forward pass computes (equal-size batches, equally weighted); returns it in
    eval mode. The averaged actor needs this: its weights are not the online actor's, so neither are the
    statistics of its features (SWA's update_bn, for a network with two inputs)."""
    norms = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if len(depth_u8) < 2:
        raise ValueError(f"refit_batchnorm: needs at least 2 observations, got {len(depth_u8)}")
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches instead of an exponential one
    net.train()
    device = next(net.parameters()).device
    try:
        for part in np.array_split(np.arange(len(depth_u8)), max(1, len(depth_u8) // batch)):
            x = to_tensors({"depth": depth_u8[part], "state": state[part]}, device)
            net.normalized(x["depth"], x["state"])
    finally:
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
    return net.eval()


class TD3:
    """Networks, optimisers and the update step; `act` for collection, `state_dict` for checkpoints."""

    def __init__(self, cfg: Config, device: str = "cpu"):
        t = cfg.train
        self.cfg, self.device = cfg, torch.device(device)
        self.mode = t.privileged
        self.actor = make_actor(cfg).to(self.device)
        self.scale = ActionScale(cfg)
        self.critic = TwinCritic(self.mode, action_dim=action_dim(cfg), state_dim=state_dim(cfg),
                                 priv_dim=critic_vector_dim(cfg), shared_encoder=t.critic_shared_encoder,
                                 layer_norm=t.critic_layer_norm, dropout=t.critic_dropout)
        self.critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).eval()
        self.critic_target = copy.deepcopy(self.critic).eval()
        # the averaged actor only ever runs forward (evaluation), like the target actor
        self.actor_ema = copy.deepcopy(self.actor).eval() if t.actor_ema > 0 else None
        frozen = [self.actor_target, self.critic_target] + ([self.actor_ema] if self.actor_ema is not None else [])
        for p in (p for net in frozen for p in net.parameters()):
            p.requires_grad_(False)
        self._actor_params = list(self.actor.parameters())
        self.actor_opt = torch.optim.Adam(self._actor_params, lr=t.learning_rate)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=t.learning_rate)
        self.updates = 0
        self.critic_fields = CRITIC_MODES[self.mode].inputs
        # bf16 autocast pays only on hardware with native bf16 (CPUs with AMX/AVX512-BF16, most CUDA GPUs); elsewhere
        # it is several times slower. train.bf16 = "auto" decides per machine (precision.py); the losses and the
        # optimiser state stay fp32 either way.
        self.precision = resolve_precision(t.bf16, self.device.type)
        kind = self.device.type
        self._autocast = ((lambda: torch.autocast(kind, dtype=torch.bfloat16)) if self.precision.bf16
                          else nullcontext)
        self.last = {}
        self.td_error = np.zeros(0, np.float32)
        self.bc_weight = 0.0  # the behaviour-cloning term's weight on demonstration rows (the trainer schedules it)

    # ------------------------------------------------------------------------------------------- acting

    def act(self, depth_u8: np.ndarray, state: np.ndarray, noise: float = 0.0, rng: np.random.Generator | None = None):
        """Physical actions (N, action_dim) for the actor's observation; Gaussian exploration noise as a fraction of
        the half range."""
        return policy_actions(self.actor, depth_u8, state, self.scale, noise, rng)

    # ------------------------------------------------------------------------------------------ learning

    def learning_rate_at(self, env_steps: int) -> float:
        """The scheduled rate: `learning_rate` until `learning_starts`, then linear to learning_rate *
        learning_rate_final at `total_steps` (and held there if a run is continued past it)."""
        t = self.cfg.train
        span = max(t.total_steps - t.learning_starts, 1)
        done = min(max(env_steps - t.learning_starts, 0) / span, 1.0)
        return t.learning_rate * (1.0 - done * (1.0 - t.learning_rate_final))

    def set_learning_rate(self, lr: float) -> None:
        for opt in (self.actor_opt, self.critic_opt):
            for group in opt.param_groups:
                group["lr"] = lr

    def critic_loss(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """TD3's critic loss on a buffer sample (numpy): MSE of both Q heads against r + (1 - terminated) * gamma^n *
        min(Q1', Q2') at the target actor's smoothed next action, each sample weighted by `batch.weight` when it
        has one. Returns the loss, Q1 and the observation tensors (augmented as the loss saw them); a weighted batch
        leaves each sample's TD error in `self.td_error` (numpy)."""
        t = self.cfg.train
        dev = self.device
        obs = to_tensors(batch.obs, dev)
        next_obs = to_tensors(batch.next_obs, dev)
        if t.augment_shift > 0:
            for fields in (obs, next_obs):
                for k in [k for k in fields if k.endswith("depth")]:
                    fields[k] = random_shift(fields[k], t.augment_shift)
        action = torch.from_numpy(self.scale.to_normalized(batch.action)).to(dev)
        reward = torch.from_numpy(batch.reward).to(dev).unsqueeze(1)
        not_done = 1.0 - torch.from_numpy(batch.terminated).to(dev).unsqueeze(1)
        # gamma^n for n-step samples (the buffer says how many steps each one took); plain gamma for 1-step batches
        discount = (torch.from_numpy(batch.discount).to(dev).unsqueeze(1) if batch.discount is not None
                    else torch.full_like(reward, t.gamma))
        critic_in = lambda o: {k: o[k] for k in self.critic_fields}

        with torch.no_grad(), self._autocast():
            noise = (torch.randn_like(action) * t.target_noise).clamp(-t.target_noise_clip, t.target_noise_clip)
            next_action = (self.actor_target.normalized(next_obs["depth"], next_obs["state"]).float()
                           + noise).clamp(-1, 1)
            q1_t, q2_t = self.critic_target(critic_in(next_obs), next_action)
            target = reward + not_done * discount * torch.min(q1_t, q2_t).float()

        with self._autocast():
            q1, q2 = self.critic(critic_in(obs), action)
        q1, q2 = q1.float(), q2.float()
        if batch.weight is None:
            return F.mse_loss(q1, target) + F.mse_loss(q2, target), q1, obs
        # a prioritised sample: each sample's TD error, the larger of the two heads' (as LAP does), becomes its
        # priority, and importance sampling undoes the priorities' bias
        self.td_error = torch.maximum((q1 - target).abs(), (q2 - target).abs()).detach().squeeze(1).cpu().numpy()
        w = torch.from_numpy(batch.weight).to(dev).unsqueeze(1)
        return (w * (q1 - target).pow(2)).mean() + (w * (q2 - target).pow(2)).mean(), q1, obs

    def update(self, batch: Batch) -> dict:
        """One TD3 update from a buffer sample (numpy); returns scalar diagnostics."""
        t = self.cfg.train
        critic_loss, q1, obs = self.critic_loss(batch)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.updates += 1
        out = {"critic_loss": critic_loss.item(), "q": q1.detach().float().mean().item()}

        if self.updates % t.policy_delay == 0:
            bc = None
            if self.bc_weight > 0 and batch.demo is not None and batch.demo.any():
                mask = torch.from_numpy(batch.demo).to(self.device)
                taught = torch.from_numpy(self.scale.to_normalized(batch.action[batch.demo])).to(self.device)
                bc = (mask, taught)
            actor_loss = self.actor_step((obs["depth"], obs["state"]), {k: obs[k] for k in self.critic_fields}, bc)
            if bc is not None:
                out["bc_loss"] = self.last_bc_loss
            soft_update(self.actor_target, self.actor, t.tau)
            soft_update(self.critic_target, self.critic, t.tau)
            if self.actor_ema is not None:
                # parameters only: its BatchNorm statistics are re-estimated for its own weights (refit_batchnorm)
                soft_update(self.actor_ema, self.actor, t.actor_ema, copy_buffers=False)
            out["actor_loss"] = actor_loss.item()
        self.last.update(out)
        return out

    def actor_gradients(self, actor_in: tuple[torch.Tensor, torch.Tensor], critic_in: dict[str, torch.Tensor],
                        bc: tuple[torch.Tensor, torch.Tensor] | None = None,
                        ) -> tuple[torch.Tensor, list[torch.Tensor | None]]:
        """TD3's actor loss -Q1(s, pi(s)) (+ train.actor_preact_penalty * mean(u^2) on the pre-tanh outputs u) and its
        gradient for each actor parameter, nothing else. With `bc` = (demonstration row mask, their normalised
        actions): + bc_weight * mean|Q1| * mean (pi(s) - a)^2 over those rows (TD3+BC: the Q term's scale set by
        |Q| so that bc_weight means the same whatever the rewards' size; |Q| is not differentiated).

        autograd.grad on the actor's parameters (rather than loss.backward()) leaves out what the step does not
        use: the critic's weight gradients and, for a CNN critic, the whole backward pass of its encoder, whose
        input is the observation and not the action. Same gradients as loss.backward() gives the actor
        (tests/learn/test_td3.py); it saves 2-3 % of an update with a CNN critic, nothing with the compact one."""
        penalty = self.cfg.train.actor_preact_penalty
        with self._autocast():
            u = self.actor.preactivation(*actor_in).float()
            q = self.critic.q1(critic_in, torch.tanh(u)).float()
            actor_loss = -q.mean()
            if penalty > 0:
                actor_loss = actor_loss + penalty * u.pow(2).mean()
            if bc is not None:
                mask, taught = bc
                bc_loss = (torch.tanh(u[mask]) - taught).pow(2).mean()
                self.last_bc_loss = float(bc_loss.detach())
                actor_loss = actor_loss + self.bc_weight * q.abs().mean().detach() * bc_loss
        grads = torch.autograd.grad(actor_loss, self._actor_params, allow_unused=True)
        return actor_loss, list(grads)

    def actor_step(self, actor_in: tuple[torch.Tensor, torch.Tensor], critic_in: dict[str, torch.Tensor],
                   bc: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """One Adam step of the actor on its loss (with `bc`, the behaviour-cloning term); returns the loss."""
        actor_loss, grads = self.actor_gradients(actor_in, critic_in, bc)
        for p, g in zip(self._actor_params, grads):
            p.grad = g
        self.actor_opt.step()
        return actor_loss

    # --------------------------------------------------------------------------------------- checkpoints

    def state_dict(self) -> dict:
        state = {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }
        if self.actor_ema is not None:
            state["actor_ema"] = self.actor_ema.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])
        if self.actor_ema is not None:
            # a checkpoint written before the average was switched on starts it from the current actor
            self.actor_ema.load_state_dict(state.get("actor_ema", state["actor"]))

    def actor_weights(self) -> dict:
        """CPU copy of the actor's weights, for collectors."""
        return {k: v.detach().to("cpu", copy=True) for k, v in self.actor.state_dict().items()}


def time_updates(agent: TD3, batch: Batch, n: int = 20, warmup: int = 3) -> float:
    """Updates per second on a fixed batch (for `dprl-train bench`)."""
    for _ in range(warmup):
        agent.update(batch)
    t0 = time.perf_counter()
    for _ in range(n):
        agent.update(batch)
    return n / (time.perf_counter() - t0)
