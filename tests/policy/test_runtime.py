"""PolicyRuntime: the simulator's preprocessing bit for bit ("sim and flight cannot drift"), onnxruntime actions,
input checks, and refusal of models whose contract does not fit."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from dprl_flight.config import Config, load_config
from dprl_flight.learn.td3 import make_actor
from dprl_flight.policy.export import CONTRACT_KEY, export_onnx
from dprl_flight.policy.runtime import ContractError, PolicyRuntime
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.env import NavVectorEnv
from dprl_flight.sim.world import generate_worlds

SMALL = ["camera.width=20", "camera.height=16", "camera.capture_width=40", "camera.capture_height=32",
         "world.num_obstacles=30"]


def _actor(cfg, seed=0):
    torch.manual_seed(seed)
    actor = make_actor(cfg)
    with torch.no_grad():
        torch.nn.init.uniform_(actor.head[-1].weight, -0.3, 0.3)
    return actor.eval()


def _export(path, cfg, seed=0, **kw):
    actor = _actor(cfg, seed)
    export_onnx(actor, cfg, path, run_id="test", **kw)
    return actor


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    small = load_config(None, SMALL)
    out = {"small_cfg": small, "small": d / "small.onnx", "paper_cfg": Config(), "paper": d / "paper.onnx",
           "w64": d / "w64.onnx", "dir": d}
    out["small_actor"] = _export(out["small"], small)
    out["paper_actor"] = _export(out["paper"], Config(), seed=1)
    _export(out["w64"], load_config(None, ["camera.width=64", "camera.height=16", "camera.capture_width=128",
                                           "camera.capture_height=32", "world.num_obstacles=10"]))
    return out


def _rewrite_contract(src, dst, edit):
    model = onnx.load(str(src))
    for p in model.metadata_props:
        if p.key == CONTRACT_KEY:
            c = json.loads(p.value)
            edit(c)
            p.value = json.dumps(c)
    onnx.save(model, str(dst))
    return dst


# ------------------------------------------------------------------------- sim and flight cannot drift


@pytest.mark.parametrize("which,extra", [("small", []), ("paper", []), ("small", ["camera.render=resize"]),
                                         ("small", ["dynamics.action_frame=world"])])
def test_observe_equals_the_simulators_clean_observation(models, tmp_path, which, extra):
    base = [] if which == "paper" else SMALL
    cfg = load_config(None, [*base, *extra])
    path = models[which]
    if extra:  # a model whose contract carries this config
        path = tmp_path / "m.onnx"
        _export(path, cfg)
    rt = PolicyRuntime(path)
    assert rt.cfg == cfg
    worlds = generate_worlds(cfg.train.world_generator, range(3), cfg.world)
    env = NavVectorEnv(cfg, worlds=worlds, num_envs=3)
    _, infos = env.reset(seed=5)
    rng = np.random.default_rng(0)
    low, high = env.single_action_space.low, env.single_action_space.high
    compared = 0
    for step in range(12):
        if step:
            _, _, _, _, infos = env.step(rng.uniform(low, high, (3, 4)))
        p = infos["privileged"]
        for i in range(3):
            pose = (*p["position"][i], p["yaw"][i])
            depth_m = render_depth(env.worlds[i].cylinders, pose, cfg.camera)
            depth_u8, state = rt.observe(depth_m, p["position"][i], p["velocity"][i], p["yaw"][i], p["yaw_rate"][i],
                                         p["goal"][i])
            assert depth_u8.dtype == np.uint8 and depth_u8.shape == (1, 1, cfg.camera.height, cfg.camera.width)
            assert state.dtype == np.float32 and state.shape == (1, 8)
            np.testing.assert_array_equal(depth_u8[0], p["depth"][i])
            np.testing.assert_array_equal(state[0], p["state"][i])
            compared += 1
    assert compared == 36
    # the scene is not trivial: obstacles or ground are in view
    assert p["depth"].max() > 0


def test_act_matches_pytorch_and_step_is_observe_plus_act(models):
    cfg = models["small_cfg"]
    rt = PolicyRuntime(models["small"])
    actor = models["small_actor"]
    rng = np.random.default_rng(2)
    for _ in range(5):
        depth_m = rng.uniform(0.5, 70.0, (16, 20)).astype(np.float32)
        args = (depth_m, rng.uniform(-20, 20, 3), rng.uniform(-2, 2, 3), rng.uniform(-3, 3), rng.uniform(-0.3, 0.3),
                np.array([30.0, -40.0, 5.0]))
        action, depth_u8, state = rt.step(*args)
        d2, s2 = rt.observe(*args)
        np.testing.assert_array_equal(depth_u8, d2)
        np.testing.assert_array_equal(state, s2)
        np.testing.assert_array_equal(action, rt.act(d2, s2))
        np.testing.assert_array_equal(action, rt.act(d2[0, 0], s2[0]))  # (H, W) and (8,) accepted too
        with torch.no_grad():
            want = actor(torch.from_numpy(depth_u8.astype(np.float32) / 255.0), torch.from_numpy(state)).numpy()[0]
        assert action.shape == (4,) and action.dtype == np.float32
        np.testing.assert_allclose(action, want, atol=1e-5, rtol=0)
        assert np.all(action >= rt.action_low) and np.all(action <= rt.action_high)
    assert rt.action_frame == "heading"
    np.testing.assert_array_equal(rt.action_high, np.float32([3, 3, 2, 0.3]))
    np.testing.assert_array_equal(rt.action_low, -np.float32([3, 3, 2, 0.3]))
    assert rt.contract["camera"]["width"] == 20 and "small.onnx" in repr(rt)


def test_forward_action_model_returns_the_simulators_command(tmp_path):
    # the 3-D action ablation: the ONNX graph outputs [forward speed, vz, yaw rate]; act() expands it to the
    # vehicle command with the simulator's own function, and the safety bounds are the command's
    cfg = load_config(None, [*SMALL, "dynamics.action_space=forward", "observation.state_layout=planar6"])
    path = tmp_path / "fwd.onnx"
    actor = _export(path, cfg)
    rt = PolicyRuntime(path)
    action_c = rt.contract["outputs"]["action"]
    assert action_c["fields"] == ["forward_speed", "vz", "yaw_rate"] and action_c["low"] == [0.0, -2.0, -0.3]
    assert rt.contract["inputs"]["state"]["shape"] == ["N", 6]
    np.testing.assert_array_equal(rt.action_low, np.float32([0, 0, -2, -0.3]))
    np.testing.assert_array_equal(rt.action_high, np.float32([3, 0, 2, 0.3]))
    rng = np.random.default_rng(4)
    for _ in range(5):
        depth_m = rng.uniform(0.5, 70.0, (16, 20)).astype(np.float32)
        command, depth_u8, state = rt.step(depth_m, rng.uniform(-20, 20, 3), rng.uniform(-2, 2, 3),
                                           rng.uniform(-3, 3), 0.1, np.array([30.0, -40.0, 5.0]))
        assert state.shape == (1, 6) and command.shape == (4,)
        with torch.no_grad():
            want = actor(torch.from_numpy(depth_u8.astype(np.float32) / 255.0), torch.from_numpy(state)).numpy()[0]
        np.testing.assert_allclose(rt.last_action, want, atol=1e-5, rtol=0)
        assert command[1] == 0.0 and command[0] >= 0.0
        np.testing.assert_array_equal(command, np.float32([rt.last_action[0], 0.0, *rt.last_action[1:]]))


def test_nan_depth_is_no_return_and_counted(models):
    rt = PolicyRuntime(models["small"])
    pose = (np.zeros(3), np.zeros(3), 0.0, 0.0, np.array([10.0, 0, 5]))
    depth = np.full((16, 20), 10.0, np.float32)
    depth[0, :5] = np.nan
    depth_u8, _ = rt.observe(depth, *pose)
    assert rt.nan_pixels == 5 and rt.nan_pixels_total == 5
    assert (depth_u8[0, 0, 0, :5] == 0).all()  # max range -> 0 (far)
    ref = depth.copy()
    ref[0, :5] = 50.0
    np.testing.assert_array_equal(depth_u8, rt.observe(ref, *pose)[0])
    assert rt.nan_pixels == 0 and rt.nan_pixels_total == 5
    assert np.isfinite(rt.act(depth_u8, rt.observe(ref, *pose)[1])).all()
    # float64 input and +inf (beyond range) are accepted
    d64 = np.full((16, 20), np.inf)
    assert (rt.observe(d64, *pose)[0] == 0).all()


@pytest.mark.parametrize("field,value", [("position_enu", [np.nan, 0, 0]), ("velocity_enu", [0, np.inf, 0]),
                                         ("yaw", np.nan), ("yaw_rate", np.inf), ("goal_enu", [0, 0, np.nan])])
def test_nan_vehicle_state_is_an_error(models, field, value):
    rt = PolicyRuntime(models["small"])
    kw = dict(depth_m=np.full((16, 20), 10.0, np.float32), position_enu=np.zeros(3), velocity_enu=np.zeros(3),
              yaw=0.0, yaw_rate=0.0, goal_enu=np.array([10.0, 0, 5]))
    kw[field] = value
    with pytest.raises(ValueError, match=field):
        rt.observe(**kw)


def test_input_shape_errors_name_the_shape(models):
    rt = PolicyRuntime(models["small"])
    with pytest.raises(ContractError, match=r"\(80, 100\).*\(16, 20\)"):
        rt.observe(np.zeros((80, 100), np.float32), np.zeros(3), np.zeros(3), 0.0, 0.0, np.ones(3))
    with pytest.raises(ValueError, match="3-vector"):
        rt.observe(np.zeros((16, 20), np.float32), np.zeros(2), np.zeros(3), 0.0, 0.0, np.ones(3))
    with pytest.raises(ValueError, match="uint8"):
        rt.act(np.zeros((1, 1, 16, 20), np.float32), np.zeros((1, 8), np.float32))
    with pytest.raises(ContractError, match="state has shape"):
        rt.act(np.zeros((1, 1, 16, 20), np.uint8), np.zeros((1, 7), np.float32))


def test_non_finite_outputs_are_returned_as_is(models, tmp_path):
    model = onnx.load(str(models["small"]))
    init = next(i for i in model.graph.initializer if onnx.numpy_helper.to_array(i).ndim == 2)
    arr = onnx.numpy_helper.to_array(init).copy()
    arr[:] = np.nan
    init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))
    onnx.save(model, str(tmp_path / "nan.onnx"))
    rt = PolicyRuntime(tmp_path / "nan.onnx")
    action, _, _ = rt.step(np.full((16, 20), 10.0, np.float32), np.zeros(3), np.zeros(3), 0.0, 0.0, np.ones(3))
    assert action.shape == (4,) and np.isnan(action).all()


# ------------------------------------------------------------------------------------- contract refusal


def test_expect_matching_entries_pass(models):
    rt = PolicyRuntime(models["paper"], expect={"outputs.action.frame": "heading", "camera.width": 100,
                                                "inputs.depth.shape": [1, 1, 80, 100], "inputs.state.shape": ["N", 8],
                                                "camera.max_range": 50, "outputs.action.high": (3, 3, 2, 0.3),
                                                "noise_free_inputs": False}, threads=2)
    assert rt.cfg == Config()


def test_expect_world_frame_on_heading_model(models):
    with pytest.raises(ContractError) as info:
        PolicyRuntime(models["small"], expect={"outputs.action.frame": "world"})
    msg = str(info.value)
    assert "outputs.action.frame" in msg and "'heading'" in msg and "'world'" in msg


def test_every_difference_is_listed(models):
    with pytest.raises(ContractError) as info:
        PolicyRuntime(models["small"], expect={"outputs.action.frame": "world", "camera.height": 80,
                                               "inputs.nope": 1, "noise_free_inputs": True})
    msg = str(info.value)
    for part in ("outputs.action.frame", "camera.height: model has 16, expected 80", "inputs.nope",
                 "noise_free_inputs: model has False, expected True"):
        assert part in msg


def test_wrong_input_size_is_refused(models):
    with pytest.raises(ContractError, match="camera.width: model has 64, expected 100"):
        PolicyRuntime(models["w64"], expect={"camera.width": 100})
    with pytest.raises(ContractError, match=r"inputs.depth.shape: model has \['N', 1, 16, 64\]"):
        PolicyRuntime(models["w64"], expect={"inputs.depth.shape": ["N", 1, 80, 100]})


def test_contract_that_lies_about_the_graph_is_refused(models, tmp_path):
    def edit(c):
        c["inputs"]["depth"]["shape"] = ["N", 1, 80, 100]
        c["camera"]["width"], c["camera"]["height"] = 100, 80
        c["config"]["camera"].update(width=100, height=80, capture_width=320, capture_height=240)
        c["camera"]["vfov_deg"] = 104.8
    path = _rewrite_contract(models["small"], tmp_path / "lie.onnx", edit)
    with pytest.raises(ContractError, match=r"graph depth shape: model has \['N', 1, 16, 20\]"):
        PolicyRuntime(path)

    def edit_frame(c):
        c["outputs"]["action"]["frame"] = "world"  # the config still says heading
    path = _rewrite_contract(models["small"], tmp_path / "frame.onnx", edit_frame)
    with pytest.raises(ContractError, match="outputs.action.frame: model has 'world', expected 'heading'"):
        PolicyRuntime(path)


def test_contract_version_and_config_checked(models, tmp_path):
    path = _rewrite_contract(models["small"], tmp_path / "v.onnx", lambda c: c.update(contract_version=99))
    with pytest.raises(ContractError, match="contract_version: model has 99, expected 1"):
        PolicyRuntime(path)
    path = _rewrite_contract(models["small"], tmp_path / "c.onnx", lambda c: c["config"].update(future_group={}))
    with pytest.raises(ContractError, match="future_group"):
        PolicyRuntime(path)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_plain_onnx_model_is_not_a_policy(tmp_path):
    lin = torch.nn.Linear(8, 4).eval()
    torch.onnx.export(lin, (torch.zeros(1, 8),), str(tmp_path / "plain.onnx"), dynamo=False,
                      input_names=["state"], output_names=["action"])
    with pytest.raises(ContractError, match="not a dprl-flight policy"):
        PolicyRuntime(tmp_path / "plain.onnx")


def test_unreadable_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        PolicyRuntime(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x01garbage" * 20)
    with pytest.raises(ContractError, match="not a loadable ONNX model"):
        PolicyRuntime(tmp_path / "junk.onnx")
