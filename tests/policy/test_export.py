"""ONNX export: the contract in the metadata, onnx.checker, onnxruntime == PyTorch on simulator observations,
loud failure without a file left behind, checkpoints, and the dprl-export CLI."""

from __future__ import annotations

import dataclasses

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from dprl_flight import __version__
from dprl_flight.cli.export import main
from dprl_flight.config import Config, config_hash, from_dict, load_config, to_dict
from dprl_flight.learn.td3 import make_actor
from dprl_flight.observation import STATE_FIELDS, state_scales
from dprl_flight.policy import export as export_mod
from dprl_flight.policy.export import (CONTRACT_KEY, CONTRACT_VERSION, ExportError, actor_from_checkpoint,
                                       export_onnx, policy_contract)

SMALL = ["camera.width=20", "camera.height=16", "camera.capture_width=40", "camera.capture_height=32"]


def small_cfg(*extra: str) -> Config:
    return load_config(None, [*SMALL, "world.num_obstacles=20", *extra])


def lively_actor(cfg: Config, seed: int = 0) -> torch.nn.Module:
    """A random actor whose outputs are not ~0 (the real init keeps them tiny) and whose BatchNorm running
    statistics are not the identity, so that the comparison exercises the whole graph, BN folding included."""
    torch.manual_seed(seed)
    actor = make_actor(cfg)
    with torch.no_grad():
        torch.nn.init.uniform_(actor.head[-1].weight, -0.3, 0.3)
        for m in actor.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    return actor


def metadata(path) -> dict:
    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


def ort_run(path, depth, state):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(["action"], {"depth": depth, "state": state})[0]


# ----------------------------------------------------------------------------------------------- export


def test_export_small_camera_checker_metadata_and_verification(tmp_path):
    cfg = small_cfg()
    actor = lively_actor(cfg)
    out = tmp_path / "actor.onnx"
    report = export_onnx(actor, cfg, out, run_id="unit-run")
    assert out.is_file() and report["path"] == str(out)
    assert report["observations"] >= 100
    assert report["max_abs_diff"] <= 1e-5
    assert report["opset"] == 17 and report["bytes"] == out.stat().st_size
    assert [p.name for p in tmp_path.iterdir()] == ["actor.onnx"]  # no temporary file left

    model = onnx.load(str(out))
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == ["depth", "state"]
    assert [o.name for o in model.graph.output] == ["action"]
    dims = [d.dim_param or d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["N", 1, 16, 20]

    meta = metadata(out)
    contract = json.loads(meta[CONTRACT_KEY])
    assert contract == policy_contract(cfg, run_id="unit-run", opset=17)
    assert contract["contract_version"] == CONTRACT_VERSION and contract["dprl_flight_version"] == __version__
    assert contract["inputs"]["depth"]["shape"] == ["N", 1, 16, 20]
    assert contract["inputs"]["depth"]["dtype"] == "float32"
    assert contract["inputs"]["depth"]["max_range_m"] == 50.0
    assert "near=255" in contract["inputs"]["depth"]["encoding"]
    st = contract["inputs"]["state"]
    assert st["shape"] == ["N", 8] and st["fields"] == list(STATE_FIELDS)
    assert st["scales"] == state_scales(cfg).tolist() and st["frame"] == "heading" and st["clip"] == [-1, 1]
    act = contract["outputs"]["action"]
    assert act["fields"] == ["vx", "vy", "vz", "yaw_rate"] and act["units"] == ["m/s", "m/s", "m/s", "rad/s"]
    assert act["high"] == [3.0, 3.0, 2.0, 0.3] and act["low"] == [-3.0, -3.0, -2.0, -0.3]
    assert act["frame"] == "heading" and "MAV_FRAME_BODY_NED" in act["frame_convention"]
    cam = contract["camera"]
    assert (cam["width"], cam["height"], cam["hfov_deg"], cam["max_range"]) == (20, 16, 120.0, 50.0)
    assert cam["vfov_deg"] == pytest.approx(cfg.camera.vfov_deg) and cam["mounting"] == "level, forward"
    from dprl_flight.policy.export import mounting

    body = dataclasses.replace(cfg.camera, mount="body", mount_pitch_deg=-5.0)
    assert mounting(body) == "body, forward, pitch -5 deg up"  # what a body-fixed, tilted camera's policy expects
    assert contract["noise_free_inputs"] is False
    assert contract["training_noise"] == to_dict(cfg.noise)
    assert contract["config_hash"] == config_hash(cfg) and contract["run_id"] == "unit-run"
    assert from_dict(Config, contract["config"]) == cfg  # the config round-trips through the JSON
    assert meta["dprl_flight.action_frame"] == "heading"
    assert meta["dprl_flight.config_hash"] == config_hash(cfg)
    assert meta["dprl_flight.run_id"] == "unit-run" and meta["dprl_flight.opset"] == "17"
    assert meta["dprl_flight.version"] == __version__ and meta["dprl_flight.contract_hash"] == report["contract_hash"]
    assert "near=255" in meta["dprl_flight.depth_encoding"]

    # dynamic batch axis, and onnxruntime == torch on fresh inputs
    rng = np.random.default_rng(1)
    for n in (1, 5):
        depth = rng.random((n, 1, 16, 20), dtype=np.float32)
        state = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
        got = ort_run(out, depth, state)
        with torch.no_grad():
            want = actor.eval()(torch.from_numpy(depth), torch.from_numpy(state)).numpy()
        assert got.shape == (n, 4)
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
        assert np.all(np.abs(got) <= np.array([3, 3, 2, 0.3]) + 1e-6)
        assert np.abs(got).max() > 1e-3  # the comparison is not trivially between zeros


def test_export_default_camera_on_simulator_observations(tmp_path):
    cfg = Config()
    report = export_onnx(lively_actor(cfg, seed=3), cfg, tmp_path / "paper.onnx", observations=100)
    assert report["observations"] >= 100 and report["max_abs_diff"] <= 1e-5
    contract = json.loads(metadata(tmp_path / "paper.onnx")[CONTRACT_KEY])
    assert contract["inputs"]["depth"]["shape"] == ["N", 1, 80, 100]
    assert contract["camera"]["width"] == 100 and contract["camera"]["height"] == 80


def test_simulator_observations_are_network_inputs():
    cfg = small_cfg()
    obs = export_mod.simulator_observations(cfg, 100)
    assert obs["depth"].shape[0] >= 100 and obs["depth"].shape[1:] == (1, 16, 20)
    assert obs["depth"].dtype == np.float32 and 0 <= obs["depth"].min() and obs["depth"].max() <= 1
    assert obs["state"].shape == (obs["depth"].shape[0], 8) and np.abs(obs["state"]).max() <= 1
    assert len(np.unique(obs["state"], axis=0)) > 50  # the drones moved: distinct observations
    # near = 1: some obstacle or ground pixel is closer than max range
    assert obs["depth"].max() > 0.1


def test_export_with_given_observations_and_world_frame(tmp_path):
    cfg = small_cfg("dynamics.action_frame=world")
    rng = np.random.default_rng(0)
    data = {"depth": rng.random((7, 1, 16, 20), dtype=np.float32), "state": rng.uniform(-1, 1, (7, 8))}
    report = export_onnx(lively_actor(cfg), cfg, tmp_path / "w.onnx", verify_with=data, opset=18)
    assert report["observations"] == 7 and report["opset"] == 18
    contract = json.loads(metadata(tmp_path / "w.onnx")[CONTRACT_KEY])
    assert contract["outputs"]["action"]["frame"] == "world" and contract["inputs"]["state"]["frame"] == "world"
    assert contract["opset"] == 18


def test_contract_is_json_and_hash_stable():
    cfg = Config()
    a, b = policy_contract(cfg, "r"), policy_contract(cfg, "r")
    json.dumps(a, allow_nan=False)
    assert export_mod.contract_hash(a) == export_mod.contract_hash(b)
    assert export_mod.contract_hash(a) != export_mod.contract_hash(policy_contract(cfg, "other"))
    assert policy_contract(cfg, noise_free_inputs=True)["noise_free_inputs"] is True


@pytest.mark.parametrize("bad", [
    {"depth": np.zeros((3, 1, 16, 21), np.float32), "state": np.zeros((3, 8), np.float32)},
    {"depth": np.zeros((3, 1, 16, 20), np.float32), "state": np.zeros((2, 8), np.float32)},
    {"depth": np.full((3, 1, 16, 20), np.nan, np.float32), "state": np.zeros((3, 8), np.float32)},
    {"state": np.zeros((3, 8), np.float32)},
])
def test_bad_verification_data_is_refused(tmp_path, bad):
    cfg = small_cfg()
    with pytest.raises(ExportError):
        export_onnx(make_actor(cfg), cfg, tmp_path / "a.onnx", verify_with=bad)
    assert list(tmp_path.iterdir()) == []


def test_onnxruntime_disagreeing_fails_loudly_and_leaves_no_file(tmp_path, monkeypatch):
    cfg = small_cfg()
    real = export_mod._onnx_actions
    monkeypatch.setattr(export_mod, "_onnx_actions", lambda *a: real(*a) + np.float32(1e-3))
    with pytest.raises(ExportError, match=r"disagree.*1e-03|disagree.*0\.001"):
        export_onnx(lively_actor(cfg), cfg, tmp_path / "a.onnx")
    assert list(tmp_path.iterdir()) == []


class _ExportsDifferently(torch.nn.Module):
    """A deliberately broken model: the traced (exported) graph is not what PyTorch computes."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor
        self.register_buffer("action_high", actor.action_high.clone())

    def forward(self, depth, state):
        out = self.actor(depth, state)
        return out + 1e-4 if torch.onnx.is_in_onnx_export() else out


def test_perturbed_model_fails_verification(tmp_path):
    cfg = small_cfg()
    with pytest.raises(ExportError, match="disagree"):
        export_onnx(_ExportsDifferently(lively_actor(cfg)), cfg, tmp_path / "a.onnx")
    assert list(tmp_path.iterdir()) == []
    # atol=0 refuses it as well (and is a valid tolerance: an exact match would pass)
    with pytest.raises(ExportError):
        export_onnx(_ExportsDifferently(lively_actor(cfg)), cfg, tmp_path / "b.onnx", atol=0.0)
    assert list(tmp_path.iterdir()) == []


def test_failed_export_keeps_a_previous_verified_model(tmp_path, monkeypatch):
    cfg = small_cfg()
    out = tmp_path / "a.onnx"
    export_onnx(lively_actor(cfg), cfg, out, run_id="good")
    before = out.read_bytes()
    real = export_mod._onnx_actions
    monkeypatch.setattr(export_mod, "_onnx_actions", lambda *a: real(*a) * np.float32(np.nan))
    with pytest.raises(ExportError):
        export_onnx(lively_actor(cfg, seed=1), cfg, out, run_id="bad")
    assert out.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["a.onnx"]


def test_nan_actor_and_wrong_action_range_are_refused(tmp_path):
    cfg = small_cfg()
    actor = make_actor(cfg)
    with torch.no_grad():
        actor.head[0].weight.fill_(float("nan"))
    with pytest.raises(ExportError, match="NaN"):
        export_onnx(actor, cfg, tmp_path / "a.onnx")
    other = small_cfg("dynamics.vxy_max=5")
    with pytest.raises(ExportError, match="action_high"):
        export_onnx(make_actor(cfg), other, tmp_path / "a.onnx")
    with pytest.raises(ExportError, match="observations"):
        export_onnx(make_actor(cfg), cfg, tmp_path / "a.onnx", observations=10)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------ checkpoints


def _checkpoint(tmp_path: Path, cfg: Config) -> Path:
    """A real dprl-train checkpoint (Trainer.save_checkpoint, no training: the format is what matters here)."""
    from dprl_flight.learn.trainer import Trainer

    trainer = Trainer(cfg, tmp_path / "tinyrun", progress=False)
    with torch.no_grad():  # weights that differ from a fresh make_actor
        trainer.agent.actor.head[-1].weight.uniform_(-0.3, 0.3)
    return trainer.save_checkpoint()


TINY_TRAIN = ["world.num_obstacles=0", "episode.max_steps=60", "train.privileged=compact", "train.num_envs=2",
              "train.total_steps=600", "train.learning_starts=300", "train.batch_size=32", "train.buffer_size=2000",
              "train.eval_interval=100000", "train.eval_episodes=2", "train.eval_worlds=1",
              "train.eval_train_world=false", "train.checkpoint_interval=100000", "train.log_interval=300",
              "train.bf16=false"]


@pytest.fixture
def checkpoint(tmp_path):
    cfg = load_config(None, [*SMALL, *TINY_TRAIN])
    return _checkpoint(tmp_path, cfg), cfg


def test_actor_from_checkpoint(checkpoint):
    path, cfg = checkpoint
    actor, got_cfg, run_id = actor_from_checkpoint(path)
    assert got_cfg == cfg and not actor.training
    state = torch.load(path, weights_only=False)["agent"]["actor"]
    for k, v in actor.state_dict().items():
        assert torch.equal(v, state[k])
    assert run_id == f"tinyrun-{config_hash(cfg)}"


def test_actor_from_bad_checkpoints(tmp_path):
    from dprl_flight.learn.trainer import CheckpointError

    with pytest.raises(CheckpointError, match="no checkpoint"):
        actor_from_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        actor_from_checkpoint(tmp_path / "garbage.pt")
    cfg = small_cfg()
    torch.save({"format": "dprl-flight-checkpoint", "version": 1, "config": to_dict(cfg),
                "config_hash": config_hash(cfg), "agent": {"actor": {"nope": torch.zeros(1)}}}, tmp_path / "w.pt")
    with pytest.raises(CheckpointError, match="actor weights"):
        actor_from_checkpoint(tmp_path / "w.pt")
    torch.save({"format": "dprl-flight-checkpoint", "version": 1, "config": {"bogus": 1},
                "agent": {"actor": {}}}, tmp_path / "c.pt")
    with pytest.raises(CheckpointError, match="bogus"):
        actor_from_checkpoint(tmp_path / "c.pt")


# -------------------------------------------------------------------------------------------------- CLI


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("dprl-export: error: "), err
    return err


def test_cli_export_checkpoint_and_inspect(checkpoint, tmp_path, capsys):
    path, cfg = checkpoint
    out = tmp_path / "exp" / "actor.onnx"
    assert main(["onnx", str(path), "--out", str(out), "--observations", "100"]) == 0
    line = capsys.readouterr().out.strip()
    assert len(line.splitlines()) == 1 and "max |onnx - torch|" in line and "observations" in line and "bytes" in line
    contract = json.loads(metadata(out)[CONTRACT_KEY])
    assert contract["run_id"] == f"tinyrun-{config_hash(cfg)}" and contract["config_hash"] == config_hash(cfg)
    # the exported model is the checkpoint's actor
    actor, _, _ = actor_from_checkpoint(path)
    rng = np.random.default_rng(0)
    depth, state = rng.random((3, 1, 16, 20), dtype=np.float32), rng.uniform(-1, 1, (3, 8)).astype(np.float32)
    with torch.no_grad():
        want = actor(torch.from_numpy(depth), torch.from_numpy(state)).numpy()
    np.testing.assert_allclose(ort_run(out, depth, state), want, atol=1e-5, rtol=0)

    assert main(["inspect", str(out)]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown == contract


def test_cli_exports_the_averaged_actor_on_request_and_refuses_a_run_without_one(tmp_path, capsys, checkpoint):
    from dprl_flight.learn.trainer import Trainer

    cfg = load_config(None, [*SMALL, *TINY_TRAIN, "train.actor_ema=0.01"])
    trainer = Trainer(cfg, tmp_path / "emarun", progress=False)
    with torch.no_grad():  # an average that differs from the actor
        trainer.agent.actor_ema.head[-1].weight.uniform_(-0.3, 0.3)
    path = trainer.save_checkpoint()
    averaged, _, run_id = actor_from_checkpoint(path, averaged=True)
    assert run_id == f"emarun-{config_hash(cfg)}-averaged" and not averaged.training
    assert torch.equal(averaged.head[-1].weight, trainer.agent.actor_ema.head[-1].weight)
    assert not torch.equal(averaged.head[-1].weight, trainer.agent.actor.head[-1].weight)

    out = tmp_path / "averaged.onnx"
    assert main(["onnx", str(path), "--averaged", "--out", str(out)]) == 0
    capsys.readouterr()
    assert json.loads(metadata(out)[CONTRACT_KEY])["run_id"] == run_id
    rng = np.random.default_rng(0)
    depth, state = rng.random((3, 1, 16, 20), dtype=np.float32), rng.uniform(-1, 1, (3, 8)).astype(np.float32)
    with torch.no_grad():
        want = averaged(torch.from_numpy(depth), torch.from_numpy(state)).numpy()
    np.testing.assert_allclose(ort_run(out, depth, state), want, atol=1e-5, rtol=0)

    plain, _ = checkpoint  # trained without train.actor_ema
    assert main(["onnx", str(plain), "--averaged", "--out", str(tmp_path / "none.onnx")]) == 2
    assert "no averaged actor" in _one_line_error(capsys) and not (tmp_path / "none.onnx").exists()


def test_cli_random(tmp_path, capsys):
    out = tmp_path / "r.onnx"
    args = ["onnx", "--random", "--out", str(out), "--seed", "4", *sum([["--set", s] for s in SMALL], [])]
    assert main(args) == 0
    assert "wrote" in capsys.readouterr().out
    contract = json.loads(metadata(out)[CONTRACT_KEY])
    assert contract["camera"]["width"] == 20 and contract["run_id"].startswith("random-seed4-")
    # same seed -> same weights
    out2 = tmp_path / "r2.onnx"
    assert main([*args[:3], str(out2), *args[4:]]) == 0
    m1, m2 = onnx.load(str(out)), onnx.load(str(out2))
    assert [i.raw_data for i in m1.graph.initializer] == [i.raw_data for i in m2.graph.initializer]


@pytest.mark.parametrize("make_args", [
    lambda d: ["onnx", str(d / "missing.pt"), "--out", str(d / "a.onnx")],
    lambda d: ["onnx", str(d / "garbage.pt"), "--out", str(d / "a.onnx")],
    lambda d: ["onnx", "--out", str(d / "a.onnx")],
    lambda d: ["onnx", str(d / "garbage.pt"), "--random", "--out", str(d / "a.onnx")],
    lambda d: ["onnx", "--random", "--averaged", "--out", str(d / "a.onnx")],
    lambda d: ["onnx", "--random", "--set", "camera.nope=1", "--out", str(d / "a.onnx")],
    lambda d: ["onnx", "--random", "--set", "camera.width=20", "--observations", "5", "--out", str(d / "a.onnx")],
    lambda d: ["inspect", str(d / "missing.onnx")],
    lambda d: ["inspect", str(d / "garbage.pt")],
])
def test_cli_user_errors_exit_2_with_one_line(tmp_path, capsys, make_args):
    (tmp_path / "garbage.pt").write_bytes(b"\x00garbage\xff" * 10)
    assert main(make_args(tmp_path)) == 2
    _one_line_error(capsys)
    assert not (tmp_path / "a.onnx").exists()


def test_export_of_a_layer_norm_actor_matches_torch_and_onnxruntime(tmp_path):
    """train.actor_norm = layer (GroupNorm) exports and runs in onnxruntime as in torch."""
    cfg = small_cfg("train.actor_norm=layer")
    actor = lively_actor(cfg)
    assert any(isinstance(m, torch.nn.GroupNorm) for m in actor.modules())
    report = export_onnx(actor, cfg, tmp_path / "actor.onnx", run_id="unit-run")
    assert report["max_abs_diff"] <= 1e-5
    rng = np.random.default_rng(3)
    depth = rng.random((5, 1, 16, 20), dtype=np.float32)
    state = rng.uniform(-1, 1, (5, 8)).astype(np.float32)
    with torch.no_grad():
        want = actor.eval()(torch.from_numpy(depth), torch.from_numpy(state)).numpy()
    got = ort.InferenceSession(str(tmp_path / "actor.onnx")).run(["action"], {"depth": depth, "state": state})[0]
    np.testing.assert_allclose(got, want, atol=1e-5)
