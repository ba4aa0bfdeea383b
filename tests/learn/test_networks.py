"""The paper's networks: layer structure, shapes, routing, encoder sharing, soft update,
eval-mode determinism and an ONNX export preview."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from dprl_flight.learn.networks import CRITIC_INPUTS, Actor, DepthEncoder, TwinCritic, soft_update

H, W, N = 80, 100, 5
STATE_DIM, PRIV_DIM = 8, W + 3  # priv: the clean range profile per column + nearest-obstacle (d, cos, sin)
ACTION_HIGH = (3.0, 3.0, 2.0, 0.3)  # the paper's vx, vy, vz, yaw rate ranges


def _inputs(n: int = N, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "depth": torch.rand(n, 1, H, W, generator=g),
        "state": torch.rand(n, STATE_DIM, generator=g) * 2 - 1,
        "clean_depth": torch.rand(n, 1, H, W, generator=g),
        "clean_state": torch.rand(n, STATE_DIM, generator=g) * 2 - 1,
        "priv": torch.rand(n, PRIV_DIM, generator=g),
        "noisy_profile": torch.rand(n, PRIV_DIM, generator=g),
    }


def _critic(mode: str, shared: bool = False) -> TwinCritic:
    return TwinCritic(mode, action_dim=4, state_dim=STATE_DIM, priv_dim=PRIV_DIM, shared_encoder=shared)


def _n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


# ------------------------------------------------------------------------------------------------ encoder


def test_encoder_layer_structure_matches_the_table():
    enc = DepthEncoder()
    convs = [m for m in enc.modules() if isinstance(m, nn.Conv2d)]
    bns = [m for m in enc.modules() if isinstance(m, nn.BatchNorm2d)]
    pools = [m for m in enc.modules() if isinstance(m, nn.MaxPool2d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(1, 8), (8, 16), (16, 25)]
    for c in convs:
        assert c.kernel_size == (3, 3) and c.padding == (1, 1) and c.stride == (1, 1)
    assert [b.num_features for b in bns] == [8, 16, 25]
    assert [p.kernel_size for p in pools] == [2, 2, 2]
    # Order within each block: Conv -> BatchNorm -> ReLU -> MaxPool.
    kinds = [type(m) for m in enc.features]
    assert kinds == [nn.Conv2d, nn.BatchNorm2d, nn.ReLU, nn.MaxPool2d] * 3
    # conv: (9 * c_in + 1) * c_out; BN: 2 * c_out
    expected = sum((9 * ci + 1) * co + 2 * co for ci, co in [(1, 8), (8, 16), (16, 25)])
    assert _n_params(enc) == expected == 80 + 16 + 1168 + 32 + 3625 + 50


def test_encoder_intermediate_shapes_match_the_table():
    enc = DepthEncoder().eval()
    shapes: list[tuple[int, ...]] = []
    hooks = [m.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape[1:])))
             for m in enc.modules() if isinstance(m, (nn.Conv2d, nn.MaxPool2d))]
    with torch.no_grad():
        out = enc(torch.rand(2, 1, H, W))
    for h in hooks:
        h.remove()
    assert shapes == [(8, 80, 100), (8, 40, 50), (16, 40, 50), (16, 20, 25), (25, 20, 25), (25, 10, 12)]
    assert out.shape == (2, 25)


# -------------------------------------------------------------------------------------------------- actor


def test_actor_shapes_range_and_normalized():
    torch.manual_seed(0)
    actor = Actor(ACTION_HIGH)
    with torch.no_grad():
        # Push the last layer out so that tanh saturates somewhere: the bound must still hold.
        actor.head[-1].weight.mul_(1000.0)
        x = _inputs(64)
        a = actor(x["depth"], x["state"])
        u = actor.normalized(x["depth"], x["state"])
    high = torch.tensor(ACTION_HIGH)
    assert a.shape == (64, 4) and u.shape == (64, 4)
    assert bool((u.abs() <= 1).all())
    assert bool((a.abs() <= high).all())
    torch.testing.assert_close(a, u * high)
    assert float(u.abs().max()) > 0.9  # the saturated case really was exercised


def test_actor_initial_outputs_are_small():
    # Final layer uniform +-3e-3 (DDPG/TD3 practice): the first policy's tanh is far from saturation.
    torch.manual_seed(0)
    actor = Actor(ACTION_HIGH).eval()
    assert float(actor.head[-1].weight.detach().abs().max()) <= 3e-3
    with torch.no_grad():
        x = _inputs(16)
        assert float(actor.normalized(x["depth"], x["state"]).abs().max()) < 0.1


def test_actor_action_high_is_a_buffer_and_validated():
    actor = Actor(ACTION_HIGH)
    assert "action_high" in dict(actor.named_buffers())
    assert "action_high" in actor.state_dict()
    with pytest.raises(ValueError):
        Actor([3.0, 0.0])


def test_actor_maps_tanh_onto_asymmetric_ranges():
    # the 3-D ablation: forward speed in [0, 3], vz in [-2, 2], yaw rate in [-0.3, 0.3]
    actor = Actor([3.0, 2.0, 0.3], action_low=[0.0, -2.0, -0.3]).eval()
    x = _inputs(16)
    with torch.no_grad():
        u = actor.normalized(x["depth"], x["state"])
        a = actor(x["depth"], x["state"])
    np.testing.assert_allclose(a.numpy(), (u * torch.tensor([1.5, 2.0, 0.3]) + torch.tensor([1.5, 0.0, 0.0])).numpy(),
                               rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="action_low < action_high"):
        Actor([3.0, 2.0], action_low=[3.0, -2.0])


def test_actor_loads_a_state_dict_without_action_low():
    # checkpoints written before asymmetric ranges existed: their ranges were symmetric
    old = Actor(ACTION_HIGH)
    state = {k: v for k, v in old.state_dict().items() if k != "action_low"}
    new = Actor(ACTION_HIGH)
    new.load_state_dict(state)
    torch.testing.assert_close(new.action_low, -torch.tensor(ACTION_HIGH))


def test_actor_parameter_count():
    actor = Actor(ACTION_HIGH)
    head = (33 * 128 + 128) + (128 * 128 + 128) + (128 * 4 + 4)
    assert _n_params(actor) == _n_params(DepthEncoder()) + head
    print(f"actor parameters: {_n_params(actor)} (encoder {_n_params(actor.encoder)}, head {head})")


# ------------------------------------------------------------------------------------------------ critics


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("mode", list(CRITIC_INPUTS))
def test_critic_output_shapes(mode, shared):
    critic = _critic(mode, shared)
    a = torch.rand(N, 4) * 2 - 1
    q1, q2 = critic(_inputs(), a)
    assert q1.shape == (N, 1) and q2.shape == (N, 1)
    assert critic.q1(_inputs(), a).shape == (N, 1)
    print(f"critic {mode} shared={shared}: {_n_params(critic)} parameters")


def test_critic_parameter_counts():
    mlp = lambda i, h: (i * h + h) + (h * h + h) + (h + 1)  # noqa: E731
    enc = _n_params(DepthEncoder())
    expected = {
        ("none", False): 2 * enc + 2 * mlp(25 + 8 + 4, 128),
        ("none", True): enc + 2 * mlp(25 + 8 + 4, 128),
        ("clean", False): 2 * enc + 2 * mlp(25 + 8 + 4, 128),
        ("clean", True): enc + 2 * mlp(25 + 8 + 4, 128),
        ("clean+noisy", False): 4 * enc + 2 * mlp(25 + 25 + 8 + 8 + 4, 128),
        ("clean+noisy", True): 2 * enc + 2 * mlp(25 + 25 + 8 + 8 + 4, 128),
        ("compact", False): 2 * mlp(8 + PRIV_DIM + 4, 256),
    }
    for (mode, shared), n in expected.items():
        assert _n_params(_critic(mode, shared)) == n, (mode, shared)


def test_compact_has_no_cnn_and_needs_priv_dim():
    critic = _critic("compact")
    assert not any(isinstance(m, nn.Conv2d) for m in critic.modules())
    with pytest.raises(ValueError, match="priv_dim"):
        TwinCritic("compact", priv_dim=0)


def test_unknown_mode_names_it_and_the_choices():
    with pytest.raises(ValueError, match="bogus") as e:
        TwinCritic("bogus")
    for m in CRITIC_INPUTS:
        assert m in str(e.value)


class _OnlyKeys(dict):
    """A dict that fails on any key outside `allowed` (and on bulk access that could read them)."""

    def __init__(self, data, allowed):
        super().__init__(data)
        self.allowed = set(allowed)
        self.read: set[str] = set()

    def __getitem__(self, k):
        if k not in self.allowed:
            raise KeyError(f"critic read {k!r}, outside {sorted(self.allowed)}")
        self.read.add(k)
        return super().__getitem__(k)

    def get(self, k, default=None):
        return self[k]

    def _bulk(self, *a, **kw):
        raise AssertionError("critic iterated over its input dict")

    items = values = keys = __iter__ = _bulk


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("mode", list(CRITIC_INPUTS))
def test_critic_reads_only_its_inputs(mode, shared):
    critic = _critic(mode, shared)
    a = torch.zeros(N, 4)
    x = _OnlyKeys(_inputs(), CRITIC_INPUTS[mode])
    critic(x, a)
    critic.q1(x, a)
    assert x.read == set(CRITIC_INPUTS[mode])  # and it does use all of them
    # And what it reads is what it is told: a dict with only those keys works.
    critic({k: v for k, v in _inputs().items() if k in CRITIC_INPUTS[mode]}, a)


@pytest.mark.parametrize("mode", list(CRITIC_INPUTS))
def test_critic_outputs_depend_on_each_input(mode):
    # Routing the other way round: every declared input (and the action) changes Q.
    torch.manual_seed(0)
    critic = _critic(mode).eval()
    base = _inputs(seed=1)
    a = torch.rand(N, 4) * 2 - 1
    with torch.no_grad():
        q = critic(base, a)[0]
        for k in CRITIC_INPUTS[mode]:
            changed = dict(base)
            changed[k] = _inputs(seed=2)[k]
            assert not torch.allclose(critic(changed, a)[0], q), k
        assert not torch.allclose(critic(base, -a)[0], q)


@pytest.mark.parametrize("mode", ["none", "clean", "clean+noisy"])
def test_shared_encoder_really_shares(mode):
    shared = _critic(mode, shared=True)
    assert len(shared.encoders) == 1
    n_enc = len(CRITIC_INPUTS[mode]) // 2
    assert sum(isinstance(m, DepthEncoder) for m in shared.modules()) == n_enc

    own = _critic(mode, shared=False)
    assert len(own.encoders) == 2
    ids = [{id(p) for p in e.parameters()} for e in own.encoders]
    assert own.encoders[0] is not own.encoders[1] and not (ids[0] & ids[1])
    assert sum(isinstance(m, DepthEncoder) for m in own.modules()) == 2 * n_enc

    # Shared: both heads' Q gradients land in the one encoder; unshared: head 2's loss leaves encoder 0 untouched.
    x, a = _inputs(), torch.rand(N, 4)
    q1, q2 = shared(x, a)
    g1 = torch.autograd.grad(q1.sum(), list(shared.encoders[0].parameters()), retain_graph=True)
    g2 = torch.autograd.grad(q2.sum(), list(shared.encoders[0].parameters()))
    assert any(g.abs().sum() > 0 for g in g1) and any(g.abs().sum() > 0 for g in g2)
    _, q2 = own(x, a)
    g = torch.autograd.grad(q2.sum(), list(own.encoders[0].parameters()), allow_unused=True)
    assert all(t is None for t in g)
    # No duplicated state_dict entries from sharing.
    assert len(shared.state_dict()) < len(own.state_dict())


def test_q1_matches_forward():
    torch.manual_seed(0)
    for mode in CRITIC_INPUTS:
        critic = _critic(mode).eval()
        x, a = _inputs(), torch.rand(N, 4) * 2 - 1
        with torch.no_grad():
            torch.testing.assert_close(critic.q1(x, a), critic(x, a)[0])


# ------------------------------------------------------------------------------------------- soft update


class _Tiny(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(2, 2)
        self.bn = nn.BatchNorm1d(2)


def _fill(m: _Tiny, v: float) -> _Tiny:
    with torch.no_grad():
        m.lin.weight.copy_(torch.tensor([[1.0, 2.0], [3.0, 4.0]]) * v)
        m.lin.bias.copy_(torch.tensor([0.5, -0.5]) * v)
        m.bn.weight.fill_(v)
        m.bn.bias.fill_(-v)
        m.bn.running_mean.fill_(10 * v)
        m.bn.running_var.fill_(20 * v)
        m.bn.num_batches_tracked.fill_(int(7 * v))
    return m


def test_soft_update_arithmetic_against_hand_computation():
    target, source = _fill(_Tiny(), 1.0), _fill(_Tiny(), 3.0)
    soft_update(target, source, 0.25)
    # 0.25 * 3x + 0.75 * 1x = 1.5x
    torch.testing.assert_close(target.lin.weight, torch.tensor([[1.5, 3.0], [4.5, 6.0]]))
    torch.testing.assert_close(target.lin.bias, torch.tensor([0.75, -0.75]))
    torch.testing.assert_close(target.bn.weight, torch.full((2,), 1.5))
    torch.testing.assert_close(target.bn.bias, torch.full((2,), -1.5))
    # Buffers are copied, not averaged.
    torch.testing.assert_close(target.bn.running_mean, torch.full((2,), 30.0))
    torch.testing.assert_close(target.bn.running_var, torch.full((2,), 60.0))
    assert int(target.bn.num_batches_tracked) == 21
    # The source is untouched.
    torch.testing.assert_close(source.lin.weight, torch.tensor([[3.0, 6.0], [9.0, 12.0]]))


def test_soft_update_tau_one_copies_and_zero_keeps():
    torch.manual_seed(0)
    source = Actor(ACTION_HIGH)
    target = Actor(ACTION_HIGH)
    before = copy.deepcopy(target.state_dict())
    soft_update(target, source, 0.0)
    for k, v in target.named_parameters():
        assert torch.equal(v, before[k])
    soft_update(target, source, 1.0)
    for (k, t), s in zip(target.state_dict().items(), source.state_dict().values()):
        assert torch.equal(t, s), k


def test_soft_update_no_grad_and_validation():
    target, source = _Tiny(), _Tiny()
    soft_update(target, source, 0.5)
    assert all(p.grad is None and p.grad_fn is None for p in target.parameters())
    with pytest.raises(ValueError):
        soft_update(target, source, 1.5)
    with pytest.raises(ValueError):
        soft_update(target, nn.Linear(2, 2), 0.5)


def test_soft_update_on_shared_critic():
    torch.manual_seed(0)
    source, target = _critic("clean", True), _critic("clean", True)
    soft_update(target, source, 1.0)
    for t, s in zip(target.state_dict().values(), source.state_dict().values()):
        assert torch.equal(t, s)


# ---------------------------------------------------------------------------------------------- eval mode


def test_eval_mode_is_deterministic_and_batch_of_one_works():
    torch.manual_seed(0)
    actor = Actor(ACTION_HIGH)
    critic = _critic("clean+noisy")
    # A few train-mode passes so the running statistics are not the initial ones.
    for s in range(3):
        x = _inputs(8, seed=s)
        actor(x["depth"], x["state"])
        critic(x, torch.rand(8, 4))
    actor.eval()
    critic.eval()
    x = _inputs(1, seed=9)
    a = torch.rand(1, 4)
    with torch.no_grad():
        assert torch.equal(actor(x["depth"], x["state"]), actor(x["depth"], x["state"]))
        assert torch.equal(critic(x, a)[0], critic(x, a)[0])
        # Running statistics, not batch statistics: a sample's output does not depend on its batch mates.
        xb = _inputs(6, seed=10)
        xb = {k: torch.cat([x[k], v[1:]]) for k, v in xb.items()}
        torch.testing.assert_close(actor(xb["depth"], xb["state"])[:1], actor(x["depth"], x["state"]),
                                   rtol=1e-5, atol=1e-6)
    bn = next(m for m in actor.modules() if isinstance(m, nn.BatchNorm2d))
    mean = bn.running_mean.clone()
    with torch.no_grad():
        actor(x["depth"], x["state"])
    assert torch.equal(bn.running_mean, mean)  # eval does not update them


def test_train_mode_batch_of_one_works():
    # BatchNorm in train mode fails only on a single value per channel; the last BN sees 25x20x25 maps, so even a
    # batch of one runs in train mode (the learner never trains on one sample, but it must not crash).
    actor = Actor(ACTION_HIGH).train()
    x = _inputs(1)
    assert actor(x["depth"], x["state"]).shape == (1, 4)


# ------------------------------------------------------------------------------------------ ONNX preview


def test_actor_exports_to_onnx_and_onnxruntime_matches(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    actor = Actor(ACTION_HIGH)
    for s in range(2):  # non-trivial running statistics
        x = _inputs(8, seed=s)
        actor(x["depth"], x["state"])
    actor.eval()
    path = tmp_path / "actor.onnx"
    x = _inputs(2)
    with warnings.catch_warnings():
        # dynamo=False: the torch.export-based exporter (default since torch 2.9) needs `onnxscript`, which is not
        # a dependency; the TorchScript exporter warns that it is deprecated.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(actor, (x["depth"], x["state"]), str(path), opset_version=17, dynamo=False,
                          input_names=["depth", "state"], output_names=["action"],
                          dynamic_axes={"depth": {0: "batch"}, "state": {0: "batch"}, "action": {0: "batch"}})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["depth", "state"]
    assert [o.name for o in sess.get_outputs()] == ["action"]
    rng = np.random.default_rng(0)
    worst = 0.0
    for i in range(20):
        n = int(rng.integers(1, 9))  # the batch axis is dynamic
        d = rng.random((n, 1, H, W), dtype=np.float32)
        s = (rng.random((n, STATE_DIM), dtype=np.float32) * 2 - 1).astype(np.float32)
        (out,) = sess.run(["action"], {"depth": d, "state": s})
        with torch.no_grad():
            ref = actor(torch.from_numpy(d), torch.from_numpy(s)).numpy()
        assert out.shape == (n, 4)
        worst = max(worst, float(np.abs(out - ref).max()))
    assert worst < 1e-5
    print(f"onnxruntime vs torch max abs diff over 20 inputs: {worst:.2e}")


def test_channels_last_weights_compute_what_nchw_weights_compute():
    """The encoders build in channels_last (for speed, benchmarks/memory_format_ab.py); the layout must not change
    the function: same actions and critic values, same gradients, and checkpoints load across the two layouts."""
    torch.manual_seed(0)
    actor = Actor(ACTION_HIGH).train()
    assert actor.encoder.features[4].weight.is_contiguous(memory_format=torch.channels_last)
    nchw = copy.deepcopy(actor).to(memory_format=torch.contiguous_format)
    assert not nchw.encoder.features[4].weight.is_contiguous(memory_format=torch.channels_last)
    x = _inputs(16)
    for net in (actor, nchw):
        net.zero_grad()
        net.normalized(x["depth"], x["state"]).square().sum().backward()
    torch.testing.assert_close(actor.normalized(x["depth"], x["state"]), nchw.normalized(x["depth"], x["state"]),
                               rtol=1e-5, atol=1e-6)
    for (name, p), q in zip(actor.named_parameters(), nchw.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-6, msg=name)

    fresh = Actor(ACTION_HIGH).eval()
    fresh.load_state_dict(nchw.state_dict())  # an NCHW checkpoint (older code) into a channels_last actor
    assert fresh.encoder.features[4].weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        torch.testing.assert_close(fresh(x["depth"], x["state"]), nchw.eval()(x["depth"], x["state"]),
                                   rtol=1e-5, atol=1e-6)

    critic = TwinCritic("clean").train()
    critic_nchw = copy.deepcopy(critic).to(memory_format=torch.contiguous_format)
    a = torch.rand(16, 4) * 2 - 1
    for q_cl, q_nchw in zip(critic(x, a), critic_nchw(x, a)):
        torch.testing.assert_close(q_cl, q_nchw, rtol=1e-5, atol=1e-6)
