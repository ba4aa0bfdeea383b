"""The paper's networks (its table of architectures): depth CNN, actor, twin critics, and the soft target update.

Conventions shared by the learner, the exporter and the tests:

* depth images enter as float tensors (N, 1, 80, 100) in [0, 1] (the buffer's uint8 / 255); the self-state as
  (N, 8) in [-1, 1]. The networks do no conversion themselves, so that the exported ONNX graph has exactly the
  inputs the flight bridge computes.
* the actor's ``normalized`` output (tanh, in [-1, 1]) is the scale TD3 works on: exploration noise, target
  smoothing and the critics' action input are all on it; ``forward`` maps it affinely onto
  [``action_low``, ``action_high``] to give the physical action (m/s and rad/s) and is what is exported.
* the critics read only the entries of their input dict that their mode names (the registry
  ``dprl_flight.learn.critic_modes.CRITIC_MODES``), so the buffer can leave the others out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from dprl_flight.learn.critic_modes import CRITIC_MODES

__all__ = ["DepthEncoder", "Actor", "TwinCritic", "CRITIC_INPUTS", "soft_update"]

FEATURE_DIM = 25
"""Width of the CNN feature vector (the paper's last conv layer has 25 channels, then global average pooling)."""

CRITIC_INPUTS: dict[str, tuple[str, ...]] = {name: mode.inputs for name, mode in CRITIC_MODES.items()}
"""Input keys each critic mode reads (TrainConfig.privileged), from the registry dprl_flight.learn.critic_modes:
`none` is plain TD3 (the critic sees what the actor sees), `clean` the paper's DPRL critic, `clean+noisy` the
official code's critic, `compact` an MLP on the clean state and map features (no CNN; the fast option on a CPU,
docs/results.md), `noisy-compact` the same MLP on the actor's noisy state and a range profile read from the noisy
depth (the non-privileged control for `compact`)."""


class DepthEncoder(nn.Module):
    """The paper's feature CNN: 3 x (Conv 3x3 same -> BatchNorm -> ReLU -> MaxPool 2), 1 -> 8 -> 16 -> 25 channels,
    then global average pooling to a 25-vector.

    Shapes for the 80x100 image: 8x80x100 -> 8x40x50 -> 16x40x50 -> 16x20x25 -> 25x20x25 -> 25x10x12 -> 25.
    Global average pooling (not flatten) keeps the feature size independent of the image size, so a different
    camera preset needs no change here.
    """

    def __init__(self, in_channels: int = 1, channels: Sequence[int] = (8, 16, 25), norm: str = "batch"):
        super().__init__()
        if norm not in ("batch", "layer"):
            raise ValueError(f"norm must be 'batch' or 'layer', got {norm!r}")
        layers: list[nn.Module] = []
        c_in = in_channels
        for c_out in channels:
            # bias=True as in the paper's code; BatchNorm makes it redundant but it costs 25 parameters at most.
            # `layer`: GroupNorm with one group normalises each sample over (C, H, W): no batch statistics.
            layers += [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1),
                       nn.BatchNorm2d(c_out) if norm == "batch" else nn.GroupNorm(1, c_out),
                       nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            c_in = c_out
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = c_in
        # channels_last weights make every layer run in NHWC: with so few channels the NCHW max-pool is ~6x slower.
        # TD3 updates/s of the `fast` preset, compact / CNN critic: 1.50x / 1.33x in fp32 and 1.36x / 1.26x in
        # bf16 on an AVX-512 AMD EPYC; 1.38x / 1.29x in fp32 on its AVX2 kernels (benchmarks/memory_format_ab.py,
        # docs/results/memory_format_ab*.json). A 1-channel input image is both layouts at once: no conversion.
        self.to(memory_format=torch.channels_last)

    def forward(self, depth: Tensor) -> Tensor:
        return torch.flatten(self.pool(self.features(depth)), 1)


def _mlp(in_dim: int, hidden: int, out_dim: int, layer_norm: bool = False, dropout: float = 0.0) -> nn.Sequential:
    """in -> hidden -> hidden -> out with LeakyReLU (the paper's heads); optionally Dropout then LayerNorm after
    each hidden Linear (DroQ's order)."""
    layers: list[nn.Module] = []
    for d_in in (in_dim, hidden):
        layers.append(nn.Linear(d_in, hidden))
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        if layer_norm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(nn.LeakyReLU())
    return nn.Sequential(*layers, nn.Linear(hidden, out_dim))


class Actor(nn.Module):
    """Deterministic policy: DepthEncoder(depth) ++ state -> 128 -> 128 -> action_dim, tanh, mapped onto
    [action_low, action_high] (action_low defaults to -action_high, the paper's symmetric ranges)."""

    def __init__(self, action_high: Sequence[float], state_dim: int = 8, hidden: int = 128,
                 action_low: Sequence[float] | None = None, norm: str = "batch"):
        super().__init__()
        high = torch.as_tensor(action_high, dtype=torch.float32).flatten()
        low = -high if action_low is None else torch.as_tensor(action_low, dtype=torch.float32).flatten()
        if high.numel() == 0 or low.shape != high.shape or bool((high <= low).any()):
            raise ValueError(f"need action_low < action_high, non-empty and of one length, got "
                             f"{low.tolist()} and {high.tolist()}")
        self.action_dim = high.numel()
        self.state_dim = state_dim
        self.encoder = DepthEncoder(norm=norm)
        self.head = _mlp(self.encoder.out_dim + state_dim, hidden, self.action_dim)
        # DDPG/TD3 practice (Lillicrap et al. 2016; Fujimoto's reference TD3 keeps it for the actor too): a small
        # final layer keeps the initial tanh outputs near 0, i.e. unsaturated, so early policy gradients are not
        # killed by tanh' ~ 0 and the first policy hovers instead of slamming every command to its limit.
        nn.init.uniform_(self.head[-1].weight, -3e-3, 3e-3)
        nn.init.uniform_(self.head[-1].bias, -3e-3, 3e-3)
        # Buffers, not constants: they go into state_dict/checkpoints and into the exported ONNX graph, and
        # follow .to(device) with the module.
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before asymmetric ranges existed have no action_low: their ranges were symmetric
        if prefix + "action_low" not in state_dict and prefix + "action_high" in state_dict:
            state_dict[prefix + "action_low"] = -state_dict[prefix + "action_high"]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def preactivation(self, depth: Tensor, state: Tensor) -> Tensor:
        """(N, action_dim): the head's output before the tanh."""
        return self.head(torch.cat([self.encoder(depth), state], dim=1))

    def normalized(self, depth: Tensor, state: Tensor) -> Tensor:
        """(N, action_dim) in [-1, 1]: the tanh output before scaling (the scale TD3's noise and critics use)."""
        return torch.tanh(self.preactivation(depth, state))

    def forward(self, depth: Tensor, state: Tensor) -> Tensor:
        """(N, action_dim) physical action (m/s, m/s, m/s, rad/s for the paper's action space)."""
        half = (self.action_high - self.action_low) / 2
        return self.normalized(depth, state) * half + (self.action_high + self.action_low) / 2


class TwinCritic(nn.Module):
    """TD3's two Q heads Q(inputs, a) on the normalized action; what they see is `mode` (see CRITIC_INPUTS).

    * `none` / `clean`: a DepthEncoder on the mode's depth, ++ state ++ action -> 128 -> 128 -> 1, twice.
    * `clean+noisy`: an encoder on the noisy depth and one on the clean depth, ++ state ++ clean_state ++ action.
    * `compact`: no CNN: clean_state ++ priv ++ action -> 256 -> 256 -> 1, twice (priv_dim > 0 required);
      `noisy-compact`: the same on state ++ noisy_profile (priv_dim = its width).

    `shared_encoder=True` gives both heads the same encoder(s) (the official code); False gives each head its own,
    which keeps the two Q estimates more independent (the point of TD3's twin minimum) at twice the CNN cost.
    """

    def __init__(self, mode: str, action_dim: int = 4, state_dim: int = 8, priv_dim: int = 0,
                 shared_encoder: bool = False, hidden: int = 128, compact_hidden: int = 256,
                 layer_norm: bool = False, dropout: float = 0.0):
        super().__init__()
        if mode not in CRITIC_MODES:
            raise ValueError(f"unknown critic mode {mode!r}; choose one of {sorted(CRITIC_MODES)}")
        self.mode = mode
        self.input_keys = CRITIC_MODES[mode].inputs
        self.shared_encoder = bool(shared_encoder)
        self.action_dim = action_dim
        # Image inputs go through encoders, vector inputs are concatenated as they are, in the order of input_keys.
        self.depth_keys = tuple(k for k in self.input_keys if k.endswith("depth"))
        self.vector_keys = tuple(k for k in self.input_keys if not k.endswith("depth"))
        # vector inputs: the states (state_dim wide) and a critic-only feature vector (priv_dim wide)
        vector_dim = sum(state_dim if k.endswith("state") else priv_dim for k in self.vector_keys)
        if any(not k.endswith("state") for k in self.vector_keys) and priv_dim <= 0:
            raise ValueError(f"critic mode {mode!r} needs priv_dim > 0, got {priv_dim}")
        in_dim = len(self.depth_keys) * FEATURE_DIM + vector_dim + action_dim
        width = compact_hidden if CRITIC_MODES[mode].network == "mlp" else hidden
        # encoders[i] serves head i; shared: one set for both heads. A ModuleList of ModuleDicts (keyed by the
        # depth input) rather than one module registered twice, so state_dict has no duplicated keys.
        n_sets = 0 if not self.depth_keys else (1 if self.shared_encoder else 2)
        self.encoders = nn.ModuleList(
            nn.ModuleDict({k: DepthEncoder() for k in self.depth_keys}) for _ in range(n_sets))
        self.heads = nn.ModuleList([_mlp(in_dim, width, 1, layer_norm, dropout) for _ in range(2)])

    def _head_input(self, i: int, inputs: Mapping[str, Tensor], action: Tensor,
                    cache: dict[int, list[Tensor]]) -> Tensor:
        parts: list[Tensor] = []
        if self.depth_keys:
            s = 0 if self.shared_encoder else i
            if s not in cache:  # a shared encoder runs once for both heads
                enc = self.encoders[s]
                cache[s] = [enc[k](inputs[k]) for k in self.depth_keys]
            parts += cache[s]
        parts += [inputs[k] for k in self.vector_keys]
        parts.append(action)
        return torch.cat(parts, dim=1)

    def forward(self, inputs: Mapping[str, Tensor], action_normalized: Tensor) -> tuple[Tensor, Tensor]:
        """(Q1, Q2), each (N, 1). Reads only inputs[k] for k in CRITIC_INPUTS[mode]."""
        cache: dict[int, list[Tensor]] = {}
        return tuple(self.heads[i](self._head_input(i, inputs, action_normalized, cache)) for i in (0, 1))

    def q1(self, inputs: Mapping[str, Tensor], action_normalized: Tensor) -> Tensor:
        """Q1 only (N, 1): TD3's actor loss; head 2 (and, unshared, its encoder) is not computed."""
        return self.heads[0](self._head_input(0, inputs, action_normalized, {}))


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float, copy_buffers: bool = True) -> None:
    """Polyak update of the parameters, target = tau * source + (1 - tau) * target; buffers are copied (left alone
    with copy_buffers=False: the averaged actor, whose BatchNorm statistics are re-estimated for its own weights).

    Buffers (BatchNorm running mean/var, num_batches_tracked) are copied rather than averaged: the target networks
    only ever run in eval mode, where BatchNorm normalises with the running statistics, and those must describe
    the current feature distribution of the (slowly moving) weights. Averaging them with tau would leave the target
    normalising with statistics ~1/tau = 200 updates stale, and num_batches_tracked is an integer count.
    One fused _foreach pass per update: a critic has ~40 parameter tensors and this runs every policy_delay updates.
    """
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must be in [0, 1], got {tau}")
    t_params, s_params = list(target.parameters()), list(source.parameters())
    t_bufs, s_bufs = list(target.buffers()), list(source.buffers())
    if len(t_params) != len(s_params) or len(t_bufs) != len(s_bufs):
        raise ValueError("soft_update: target and source have different parameter/buffer structure")
    if t_params:
        if tau == 1.0:
            torch._foreach_copy_(t_params, s_params)  # exact copy, also where target holds inf/nan
        else:
            torch._foreach_mul_(t_params, 1.0 - tau)
            torch._foreach_add_(t_params, s_params, alpha=tau)
    if copy_buffers:
        for tb, sb in zip(t_bufs, s_bufs):
            tb.copy_(sb)
