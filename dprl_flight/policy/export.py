"""Export the actor to ONNX with its observation/action contract, verified against PyTorch before it is kept.

The exported graph has two inputs and one output, all float32 with a dynamic batch axis N:

    depth  (N, 1, H, W)  observation.depth_to_network(encode_depth(depth_m)): uint8 / 255, near = 1
    state  (N, 8)        observation.build_state(...), each entry in [-1, 1] (6 with the `planar6` layout)
    action (N, 4)        [vx, vy, vz, yaw_rate] in m/s and rad/s, in the contract's action frame ((N, 3)
                         [forward_speed, vz, yaw_rate] for the `forward` action space; the runtime expands it)

The contract (``policy_contract``) travels inside the model as the metadata entry ``dprl_flight.contract`` (JSON),
next to a few flat keys for humans (Netron shows them). ``export_onnx`` checks the model with onnx.checker, then
runs onnxruntime and PyTorch on the same observations (by default >= 100 taken from the simulator) and keeps the
file only when they agree to ``atol``: an unverified model is never left on disk.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch

import dprl_flight
from dprl_flight.config import Config, ConfigError, config_hash, from_dict, to_dict
from dprl_flight.observation import (COMMAND_FIELDS, action_bounds, action_fields, state_dim, state_fields,
                                     state_scales)

__all__ = ["CONTRACT_VERSION", "CONTRACT_KEY", "ExportError", "policy_contract", "contract_hash", "export_onnx",
           "actor_from_checkpoint", "simulator_observations", "INPUT_NAMES", "OUTPUT_NAME"]

CONTRACT_VERSION = 1
CONTRACT_KEY = "dprl_flight.contract"
"""Metadata key holding the JSON contract."""
INPUT_NAMES = ("depth", "state")
OUTPUT_NAME = "action"
UNITS = {"vx": "m/s", "vy": "m/s", "vz": "m/s", "forward_speed": "m/s", "yaw_rate": "rad/s"}
DEPTH_ENCODING = "planar depth in metres -> uint8 near=255 (0 m) far=0 (>= max_range), fed as uint8/255"
FRAME_CONVENTION = ("heading: x forward, y left, z up (yaw-rotated, gravity-aligned) = MAV_FRAME_BODY_NED after "
                    "frames.heading_to_body_ned; world: ENU")


class ExportError(RuntimeError):
    """The export failed or the exported model does not reproduce the PyTorch actor; no file was kept."""


# ------------------------------------------------------------------------------------------- contract


def policy_contract(cfg: Config, run_id: str = "", noise_free_inputs: bool = False, opset: int = 17) -> dict:
    """The observation/action contract of a policy trained with `cfg` (JSON-serialisable)."""
    c, d = cfg.camera, cfg.dynamics
    low, high = action_bounds(cfg)
    fields = list(action_fields(cfg))
    return {
        "contract_version": CONTRACT_VERSION,
        "dprl_flight_version": dprl_flight.__version__,
        "inputs": {
            "depth": {"shape": ["N", 1, int(c.height), int(c.width)], "dtype": "float32",
                      "encoding": DEPTH_ENCODING, "max_range_m": float(c.max_range)},
            "state": {"shape": ["N", state_dim(cfg)], "dtype": "float32", "fields": list(state_fields(cfg)),
                      "scales": [float(s) for s in state_scales(cfg)], "frame": d.action_frame, "clip": [-1.0, 1.0]},
        },
        "outputs": {
            "action": {"shape": ["N", len(fields)], "dtype": "float32", "fields": fields,
                       "units": [UNITS[f] for f in fields], "low": low.tolist(), "high": high.tolist(),
                       "frame": d.action_frame, "frame_convention": FRAME_CONVENTION,
                       # what the vehicle receives: observation.action_to_command expands the action to it
                       "command_fields": list(COMMAND_FIELDS), "action_space": d.action_space},
        },
        "camera": {"width": int(c.width), "height": int(c.height), "hfov_deg": float(c.hfov_deg),
                   "vfov_deg": float(c.vfov_deg), "max_range": float(c.max_range), "mounting": mounting(c)},
        "noise_free_inputs": bool(noise_free_inputs),
        "training_noise": to_dict(cfg.noise),
        "config": to_dict(cfg),
        "config_hash": config_hash(cfg),
        "run_id": str(run_id),
        "opset": int(opset),
    }


def mounting(camera) -> str:
    """The camera's mounting in words: "level, forward" (gimballed level, the paper's) or "body, forward" (fixed to the
    body, it rolls and pitches with it), with ", pitch P deg up" for a mount pitch."""
    text = f"{camera.mount}, forward"
    return text + (f", pitch {camera.mount_pitch_deg:g} deg up" if camera.mount_pitch_deg else "")


def _dumps(contract: dict) -> str:
    return json.dumps(contract, sort_keys=True, allow_nan=False)


def contract_hash(contract: dict) -> str:
    """Short stable hash of a contract (canonical JSON)."""
    return hashlib.sha256(_dumps(contract).encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------------- verification data


def simulator_observations(cfg: Config, count: int = 100, num_envs: int = 8, seed: int | None = None) -> dict:
    """At least `count` actor observations from the simulator under random actions, as the network sees them:
    {"depth": (M, 1, H, W) float32 in [0, 1], "state": (M, S) float32}, M = num_envs * ceil(count / num_envs)."""
    from dprl_flight.sim.env import NavVectorEnv
    from dprl_flight.sim.world import generate_worlds

    worlds = generate_worlds(cfg.train.world_generator, range(num_envs), cfg.world)
    env = NavVectorEnv(cfg, worlds=worlds, num_envs=num_envs)
    rng = np.random.default_rng(cfg.seed if seed is None else seed)
    obs, _ = env.reset(seed=cfg.seed if seed is None else seed)
    depth, state = [obs["depth"]], [obs["state"]]
    low, high = env.single_action_space.low, env.single_action_space.high
    while sum(len(s) for s in state) < count:
        obs, *_ = env.step(rng.uniform(low, high, size=(num_envs, len(low))))
        depth.append(obs["depth"])
        state.append(obs["state"])
    env.close()
    return {"depth": np.concatenate(depth).astype(np.float32) / np.float32(255.0),
            "state": np.concatenate(state).astype(np.float32)}


def _check_verification(data: dict, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    c = cfg.camera
    try:
        depth = np.ascontiguousarray(data["depth"], dtype=np.float32)
        state = np.ascontiguousarray(data["state"], dtype=np.float32)
    except (KeyError, TypeError, ValueError) as exc:
        raise ExportError(f"verify_with must be {{'depth': (M, 1, H, W), 'state': (M, {state_dim(cfg)})}} arrays "
                          f"({exc})") from None
    m = depth.shape[0] if depth.ndim else 0
    if depth.shape != (m, 1, c.height, c.width) or m == 0:
        raise ExportError(f"verify_with['depth'] has shape {depth.shape}, expected (M, 1, {c.height}, {c.width}), M >= 1")
    if state.shape != (m, state_dim(cfg)):
        raise ExportError(f"verify_with['state'] has shape {state.shape}, expected ({m}, {state_dim(cfg)})")
    if not (np.isfinite(depth).all() and np.isfinite(state).all()):
        raise ExportError("verify_with holds NaN or inf")
    return depth, state


def _torch_actions(model: torch.nn.Module, depth: np.ndarray, state: np.ndarray, chunk: int = 256) -> np.ndarray:
    out = []
    with torch.no_grad():
        for i in range(0, len(depth), chunk):
            out.append(model(torch.from_numpy(depth[i:i + chunk]), torch.from_numpy(state[i:i + chunk])).numpy())
    return np.concatenate(out).astype(np.float32)


SINGLE_ROWS = 8
"""The first rows are also run one at a time (batch 1, as the flight bridge runs), after the whole batch."""


def _onnx_actions(path: str | os.PathLike, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
    """onnxruntime on the CPU provider with the runtime's settings (1 thread): the outputs of the whole batch,
    followed by those of its first SINGLE_ROWS rows run as batches of 1."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    sess = ort.InferenceSession(os.fspath(path), sess_options=opts, providers=["CPUExecutionProvider"])
    out = [sess.run([OUTPUT_NAME], {"depth": depth, "state": state})[0]]
    out += [sess.run([OUTPUT_NAME], {"depth": depth[i:i + 1], "state": state[i:i + 1]})[0]
            for i in range(min(SINGLE_ROWS, len(depth)))]
    return np.concatenate(out).astype(np.float32)


# -------------------------------------------------------------------------------------------- export


def export_onnx(actor: torch.nn.Module, cfg: Config, path: str | os.PathLike, run_id: str = "",
                verify_with: dict | None = None, opset: int = 17, atol: float = 1e-4, observations: int = 100,
                noise_free_inputs: bool = False) -> dict:
    """Export `actor` (depth, state) -> physical action to `path` with the contract; verify; write atomically.

    verify_with: {"depth": (M, 1, H, W) float32 in [0, 1], "state": (M, 8)}; None: `observations` (>= 100)
    simulator observations (simulator_observations). Raises ExportError (and keeps no file) when onnx.checker
    fails or max |onnxruntime - torch| > atol. Returns {path, max_abs_diff, observations, opset, contract_hash, bytes}.
    """
    import onnx

    if not (isinstance(atol, (int, float)) and atol >= 0 and math.isfinite(atol)):
        raise ExportError(f"atol must be a finite number >= 0, got {atol!r}")
    if verify_with is None and observations < 100:
        raise ExportError(f"observations must be >= 100 for a simulator verification, got {observations}")
    cfg.validate()
    c = cfg.camera
    path = Path(path)
    if path.is_dir():
        raise ExportError(f"{path}: is a directory; give the .onnx file to write")

    model = copy.deepcopy(actor).to("cpu", dtype=torch.float32).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    expected_low, expected_high = (b.astype(np.float32) for b in action_bounds(cfg))
    n_state, n_action = state_dim(cfg), len(expected_high)
    dummy_depth = torch.zeros(2, 1, c.height, c.width)
    dummy_state = torch.zeros(2, n_state)
    try:
        with torch.no_grad():
            probe = model(dummy_depth, dummy_state)
    except Exception as exc:
        raise ExportError(f"the actor does not run on depth (N, 1, {c.height}, {c.width}) and state (N, {n_state}): "
                          f"{type(exc).__name__}: {exc}") from None
    if tuple(probe.shape) != (2, n_action):
        raise ExportError(f"the actor outputs shape {tuple(probe.shape)[1:]} per observation, the contract needs "
                          f"({n_action},) ({', '.join(action_fields(cfg))})")
    for name, expected in (("action_high", expected_high), ("action_low", expected_low)):
        bound = getattr(model, name, None)
        if bound is not None and not np.allclose(np.asarray(bound, dtype=np.float32), expected, rtol=1e-6):
            raise ExportError(f"the actor's {name} {np.asarray(bound).tolist()} does not match the config's "
                              f"action ranges {expected.tolist()}")

    if verify_with is None:
        depth, state = _check_verification(simulator_observations(cfg, observations), cfg)
    else:
        depth, state = _check_verification(verify_with, cfg)
    reference = _torch_actions(model, depth, state)
    if not np.isfinite(reference).all():
        raise ExportError("the PyTorch actor outputs NaN or inf on the verification observations; not exported")

    contract = policy_contract(cfg, run_id=run_id, noise_free_inputs=noise_free_inputs, opset=opset)
    chash = contract_hash(contract)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    model, (dummy_depth, dummy_state), os.fspath(tmp), dynamo=False, opset_version=opset,
                    input_names=list(INPUT_NAMES), output_names=[OUTPUT_NAME],
                    dynamic_axes={"depth": {0: "N"}, "state": {0: "N"}, OUTPUT_NAME: {0: "N"}},
                    do_constant_folding=True, training=torch.onnx.TrainingMode.EVAL)
            proto = onnx.load(os.fspath(tmp))
        except Exception as exc:
            raise ExportError(f"torch.onnx.export failed: {type(exc).__name__}: {exc}") from None
        proto.producer_name = "dprl-flight"
        proto.producer_version = dprl_flight.__version__
        proto.doc_string = ("dprl-flight actor: depth (N,1,H,W) uint8/255 + state (N,8) -> action (N,4) "
                            f"[vx, vy, vz, yaw_rate] in the {cfg.dynamics.action_frame} frame; contract in "
                            f"metadata '{CONTRACT_KEY}'")
        meta = {
            CONTRACT_KEY: _dumps(contract),
            "dprl_flight.contract_version": str(CONTRACT_VERSION),
            "dprl_flight.contract_hash": chash,
            "dprl_flight.depth_encoding": DEPTH_ENCODING,
            "dprl_flight.action_frame": cfg.dynamics.action_frame,
            "dprl_flight.config_hash": contract["config_hash"],
            "dprl_flight.run_id": str(run_id),
            "dprl_flight.opset": str(opset),
            "dprl_flight.version": dprl_flight.__version__,
        }
        del proto.metadata_props[:]
        for key, value in meta.items():
            proto.metadata_props.add(key=key, value=value)
        try:
            onnx.checker.check_model(proto, full_check=True)
        except Exception as exc:
            raise ExportError(f"onnx.checker rejects the exported model: {exc}") from None
        from dprl_flight.policy.runtime import model_problems

        problems = model_problems(proto)  # what the runtime would refuse (say, a newer exporter's custom domains)
        if problems:
            raise ExportError(f"the exported model would be refused by the policy runtime: {'; '.join(problems)}; "
                              f"{path} not written")
        onnx.save(proto, os.fspath(tmp))

        try:
            got = _onnx_actions(tmp, depth, state)
        except Exception as exc:
            raise ExportError(f"onnxruntime cannot run the exported model: {type(exc).__name__}: {exc}") from None
        reference = np.concatenate([reference, reference[:SINGLE_ROWS]])
        if got.shape != reference.shape:
            raise ExportError(f"onnxruntime output shape {got.shape} != PyTorch {reference.shape}; {path} not written")
        diff = np.abs(got.astype(np.float64) - reference.astype(np.float64))
        max_diff = float(np.max(diff)) if np.isfinite(diff).all() else math.inf
        if not max_diff <= atol:
            worst = int(np.argmax(np.where(np.isnan(diff), np.inf, diff).max(axis=1)))
            which = f"{worst}" if worst < len(depth) else f"{worst - len(depth)} run alone"
            raise ExportError(
                f"onnxruntime and PyTorch disagree: max |difference| {max_diff:.3g} > atol {atol:g} over "
                f"{len(depth)} observations (worst observation {which}: onnx {got[worst].tolist()} vs torch "
                f"{reference[worst].tolist()}); {path} not written")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"path": str(path), "max_abs_diff": max_diff, "observations": int(len(depth)), "opset": int(opset),
            "contract_hash": chash, "bytes": path.stat().st_size}


# ---------------------------------------------------------------------------------------- checkpoints


def selected_checkpoint(run: str | os.PathLike) -> tuple[Path, bool, dict]:
    """The policy a run hands over: (its best.pt, whether that is the averaged actor, the selection record
    {"step", "sr", "aer", "on", "actor"}) as the trainer chose it without the held-out worlds (trainer.py best.pt).

    Raises trainer.CheckpointError when the folder holds no best.pt (a run that never evaluated)."""
    from dprl_flight.learn.trainer import CheckpointError, load_checkpoint

    path = Path(run) / "best.pt"
    if not path.is_file():
        raise CheckpointError(f"{run}: no best.pt in this run folder (a run writes it at its first evaluation); give "
                              f"a checkpoint file instead")
    best = (load_checkpoint(path).get("counters") or {}).get("best") or {}
    return path, best.get("actor", "actor") == "averaged", best


def actor_from_checkpoint(path: str | os.PathLike, averaged: bool = False):
    """(actor in eval mode, cfg, run_id) from a dprl-train checkpoint; run_id = '<run folder>-<config hash>'.
    With `averaged`, the averaged actor of a run with train.actor_ema (its BatchNorm statistics those of its latest
    evaluation) and run_id '<run folder>-<config hash>-averaged'.

    Raises trainer.CheckpointError for a missing, corrupt or foreign file, or one without an averaged actor."""
    from dprl_flight.learn.td3 import make_actor
    from dprl_flight.learn.trainer import CheckpointError, load_checkpoint

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint here" + (" (a directory; give its checkpoint.pt)"
                                                              if path.is_dir() else ""))
    state = load_checkpoint(path)
    try:
        cfg = from_dict(Config, state["config"]).validate()
    except (KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: checkpoint holds no usable config ({type(exc).__name__}: {exc})") from None
    except ConfigError as exc:
        raise CheckpointError(f"{path}: its config does not load in this dprl-flight: {exc}") from None
    actor = make_actor(cfg)
    key = "actor_ema" if averaged else "actor"
    if averaged and key not in (state.get("agent") or {}):
        raise CheckpointError(f"{path}: holds no averaged actor (the run was trained without train.actor_ema); "
                              f"drop --averaged to export its actor")
    try:
        actor.load_state_dict(state["agent"][key])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: actor weights missing or do not fit the config "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    actor.eval()
    chash = state.get("config_hash") or config_hash(cfg)
    folder = path.resolve().parent.name
    run_id = (f"{folder}-{chash}" if folder else chash) + ("-averaged" if averaged else "")
    return actor, cfg, run_id
