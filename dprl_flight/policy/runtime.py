"""Run an exported actor with onnxruntime, with the simulator's own preprocessing (sim and flight cannot drift).

    rt = PolicyRuntime("actor.onnx", expect={"outputs.action.frame": "heading", "camera.width": 100})
    action, depth_u8, state = rt.step(depth_m, position_enu, velocity_enu, yaw, yaw_rate, goal_enu)

The model's contract (metadata ``dprl_flight.contract``, see policy.export) is checked on load against the
session's inputs and outputs and against `expect`; any difference is a ContractError that names the key, the
model's value and the expected one. Preprocessing calls dprl_flight.observation (encode_depth, build_state,
depth_to_network) with the Config rebuilt from the contract: the very code the simulator runs.

A model file is untrusted input (docs/security.md): before onnxruntime parses it, `checked_model_bytes` refuses
operators outside ONNX's standard domains (a custom op would need a library loaded, and none ever is) and weights
stored in other files; the contract is parsed with jsontext, so a malformed or hostile one is a ContractError.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from dprl_flight import jsontext
from dprl_flight.config import Config, ConfigError, from_dict
from dprl_flight.observation import (action_bounds, action_fields, action_to_command, build_state, command_bounds,
                                     depth_to_network, encode_depth, sensor_depth, state_dim, state_fields,
                                     state_scales)
from dprl_flight.policy.export import CONTRACT_KEY, CONTRACT_VERSION, INPUT_NAMES, OUTPUT_NAME

__all__ = ["ContractError", "PolicyRuntime", "contract_get", "contract_differences", "checked_model_bytes",
           "model_problems"]

_REQUIRED = object()
_MISSING = object()


# The shipped models (models/ in the repository; docs in models/README.md), by name: `--policy pretrained`.
MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
SHIPPED_MODELS = {"pretrained": "pretrained.onnx", "d435-body": "d435-body.onnx"}


def policy_path(spec: str | os.PathLike) -> Path:
    """A shipped model's name (`pretrained`, `d435-body`) -> its file under models/; anything else is a path."""
    name = os.fspath(spec)
    return MODELS_DIR / SHIPPED_MODELS[name] if name in SHIPPED_MODELS else Path(name)


class ContractError(ValueError):
    """The model's contract does not match what the caller needs (or the file is no dprl-flight policy);
    the message names each differing key with the model's and the expected value."""


# ------------------------------------------------------------------------------------- contract helpers


def contract_get(contract: dict, key: str, default: Any = _REQUIRED) -> Any:
    """contract['a']['b'] for key 'a.b'; `default` (or KeyError) when a part is missing."""
    node: Any = contract
    for part in key.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            if default is _REQUIRED:
                raise KeyError(key)
            return default
    return node


def _normalise(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, list)):
        return [_normalise(v) for v in value]
    if isinstance(value, dict):
        return {k: _normalise(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _dynamic(dim: Any) -> bool:
    """A dynamic dimension as onnxruntime reports it (a symbolic name, None or -1)."""
    return dim is None or isinstance(dim, str) or (isinstance(dim, int) and not isinstance(dim, bool) and dim < 0)


def _batch_dim(dim: Any) -> bool:
    """The contract's dynamic batch dimension."""
    return dim == "N" or dim is None


def _same(model: Any, expected: Any) -> bool:
    """Equality for contract values: lists element-wise, numbers by value (1 == 1.0, float32 round-off allowed),
    and a dynamic model dimension ('N') matches any expected dimension."""
    if isinstance(model, list) and isinstance(expected, list):
        return len(model) == len(expected) and all(
            _batch_dim(m) or _same(m, e) for m, e in zip(model, expected))
    if isinstance(model, dict) and isinstance(expected, dict):
        return model.keys() == expected.keys() and all(_same(model[k], expected[k]) for k in model)
    if isinstance(model, bool) or isinstance(expected, bool):
        return model is expected or (isinstance(model, bool) and isinstance(expected, bool) and model == expected)
    if isinstance(model, (int, float)) and isinstance(expected, (int, float)):
        return math.isclose(model, expected, rel_tol=1e-6, abs_tol=1e-12)
    return model == expected


def contract_differences(contract: dict, expect: dict) -> list[str]:
    """One line per `expect` entry (dotted key -> value) that the contract does not satisfy."""
    out = []
    for key, expected in expect.items():
        model = contract_get(contract, key, _MISSING)
        expected = _normalise(expected)
        if model is _MISSING:
            out.append(f"{key}: the model's contract has no such entry, expected {expected!r}")
        elif not _same(model, expected):
            out.append(f"{key}: model has {model!r}, expected {expected!r}")
    return out


# ------------------------------------------------------------------------------------- untrusted files

STANDARD_DOMAINS = ("", "ai.onnx")
"""The operator domains a policy may use: ONNX's own operators (all an exported actor needs). Anything else
(com.microsoft's contrib and EPContext nodes, which can name files to load, or a custom domain that would need a
custom-op library) is refused before onnxruntime sees the model. No custom-op library is ever registered: the
session options never call register_custom_ops_library, whatever the model or its metadata says."""

MAX_MODEL_BYTES = 2**31 - 1
"""protobuf's limit on one message: an ONNX file past it cannot be a model without external data."""


def checked_model_bytes(path: str | os.PathLike) -> bytes:
    """The bytes of the ONNX file at `path`, after checking that running it needs nothing but ONNX's standard
    operators and the file itself; ContractError (naming the file and the problem) otherwise.

    Refused: operators of any other domain (also in subgraphs and in the opset imports), model-local functions
    (their own domains), and tensors stored as external data (weights read from other files, at any path: a
    dprl-flight export keeps every weight inside the .onnx file)."""
    import onnx
    from google.protobuf.message import DecodeError

    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_MODEL_BYTES:
            raise ContractError(f"{path}: {size} bytes, more than an ONNX model file can hold "
                                f"({MAX_MODEL_BYTES}); not a dprl-flight policy")
        data = path.read_bytes()
    except OSError as exc:
        raise ContractError(f"{path}: cannot read ({exc.strerror or exc})") from None
    model = onnx.ModelProto()
    try:
        model.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:  # RecursionError (too-deep nesting) is a RuntimeError
        raise ContractError(f"{path}: not a loadable ONNX model (not ONNX protobuf: {exc})") from None
    problems = model_problems(model)
    if problems:
        raise ContractError(f"{path}: refused: " + "; ".join(problems[:5])
                            + (f"; and {len(problems) - 5} more" if len(problems) > 5 else ""))
    return data


def model_problems(model) -> list[str]:
    """Why an onnx.ModelProto needs more than ONNX's standard operators and its own file to run (empty: it does
    not). Walks the main graph and every subgraph (If, Loop, Scan bodies) without recursion."""
    import onnx

    problems = []
    for opset in model.opset_import:
        if opset.domain not in STANDARD_DOMAINS:
            problems.append(f"it imports operator domain {opset.domain!r} (only ONNX's standard operators run here)")
    for function in model.functions:
        problems.append(f"it defines function {function.domain}:{function.name} (only ONNX's standard operators "
                        f"run here)")

    def external(tensor, where: str) -> None:
        if tensor.data_location == onnx.TensorProto.EXTERNAL or len(tensor.external_data):
            location = next((e.value for e in tensor.external_data if e.key == "location"), "?")
            problems.append(f"{where} {tensor.name!r} is stored in another file ({location!r}); a policy keeps every "
                            f"weight inside its .onnx file")

    graphs = [(model.graph, "graph")]
    while graphs:
        graph, where = graphs.pop()
        for tensor in graph.initializer:
            external(tensor, f"{where} initializer")
        for sparse in graph.sparse_initializer:
            external(sparse.values, f"{where} sparse initializer")
            external(sparse.indices, f"{where} sparse initializer")
        for node in graph.node:
            if node.domain not in STANDARD_DOMAINS:
                problems.append(f"{where} node {node.name or node.op_type!r} is operator {node.domain}:{node.op_type}, "
                                f"not an ONNX standard operator (custom operators are never loaded)")
            for attr in node.attribute:
                for tensor in [attr.t] if attr.HasField("t") else []:
                    external(tensor, f"{where} node {node.name or node.op_type!r} constant")
                for tensor in attr.tensors:
                    external(tensor, f"{where} node {node.name or node.op_type!r} constant")
                for sparse in ([attr.sparse_tensor] if attr.HasField("sparse_tensor") else []) + list(
                        attr.sparse_tensors):
                    external(sparse.values, f"{where} node {node.name or node.op_type!r} constant")
                    external(sparse.indices, f"{where} node {node.name or node.op_type!r} constant")
                if attr.HasField("g"):
                    graphs.append((attr.g, f"{where} > {node.op_type}.{attr.name}"))
                graphs.extend((g, f"{where} > {node.op_type}.{attr.name}") for g in attr.graphs)
    return problems


# ------------------------------------------------------------------------------------------- runtime


class PolicyRuntime:
    """An exported dprl-flight actor on onnxruntime (CPU), with the contract's preprocessing."""

    def __init__(self, path: str | os.PathLike, expect: dict | None = None, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such policy file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        # the bytes that were checked are the bytes onnxruntime parses (no second read of a file that may have
        # changed), as ONNX protobuf only
        opts.add_session_config_entry("session.load_model_format", "ONNX")
        model_bytes = checked_model_bytes(self.path)
        try:
            self.session = ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own pybind types for a damaged or foreign file
            raise ContractError(f"{self.path}: not a loadable ONNX model ({type(exc).__name__}: "
                                f"{str(exc).strip().splitlines()[0] if str(exc).strip() else ''})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if CONTRACT_KEY not in meta:
            raise ContractError(f"{self.path}: not a dprl-flight policy (no '{CONTRACT_KEY}' metadata; export it "
                                f"with dprl-export onnx)")
        try:
            contract = jsontext.loads(meta[CONTRACT_KEY])
        except json.JSONDecodeError as exc:
            raise ContractError(f"{self.path}: the '{CONTRACT_KEY}' metadata is not valid JSON ({exc})") from None
        if not isinstance(contract, dict):
            raise ContractError(f"{self.path}: the '{CONTRACT_KEY}' metadata is not a JSON object")
        version = contract.get("contract_version")
        if version != CONTRACT_VERSION:
            raise ContractError(f"{self.path}: contract_version: model has {version!r}, expected {CONTRACT_VERSION} "
                                f"(this dprl-flight reads contract version {CONTRACT_VERSION})")
        self._contract = contract
        self._cfg = self._config_from_contract()
        diffs = self._session_differences() + self._consistency_differences()
        if diffs:
            raise ContractError(f"{self.path}: the model does not match its own contract: " + "; ".join(diffs))
        if expect:
            diffs = contract_differences(contract, dict(expect))
            if diffs:
                raise ContractError(f"{self.path}: the model's contract differs from what is expected: "
                                    + "; ".join(diffs))
        c = self._cfg.camera
        self.height, self.width, self.max_range = int(c.height), int(c.width), float(c.max_range)
        # the bounds of the command act() returns (the policy's action expanded), which the safety layer enforces
        self._low, self._high = (b.astype(np.float32) for b in command_bounds(self._cfg))
        self.state_dim = state_dim(self._cfg)
        self.last_action = np.zeros(len(action_bounds(self._cfg)[0]), dtype=np.float32)
        """The policy's own output of the last act() call, before its expansion to a command."""
        self._output = [OUTPUT_NAME]
        self.nan_pixels = 0
        """NaN (invalid) depth pixels of the last observe() call, mapped to max_range (no return)."""
        self.nan_pixels_total = 0
        """NaN depth pixels over every observe() call."""
        self.invalid_pixels = 0
        """No-data depth pixels (0 or less, NaN, +-inf: observation.sensor_depth) of the last observe() call, fed
        to the policy as far."""
        self.invalid_pixels_total = 0
        """No-data depth pixels over every observe() call."""

    # ------------------------------------------------------------------------------------- checks

    def _config_from_contract(self) -> Config:
        data = self._contract.get("config")
        if not isinstance(data, dict):
            raise ContractError(f"{self.path}: the contract has no 'config' table")
        try:
            return from_dict(Config, data).validate()
        except ConfigError as exc:
            raise ContractError(f"{self.path}: the contract's config does not load in this dprl-flight: {exc}") from None

    def _session_differences(self) -> list[str]:
        """The session's input/output names, types and shapes against the contract."""
        c = self._contract
        diffs = []
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if sorted(inputs) != sorted(INPUT_NAMES):
            diffs.append(f"graph inputs: model has {sorted(inputs)}, expected {sorted(INPUT_NAMES)}")
        if OUTPUT_NAME not in outputs:
            diffs.append(f"graph outputs: model has {sorted(outputs)}, expected [{OUTPUT_NAME!r}]")
        for name, node, key in [(n, inputs.get(n), f"inputs.{n}.shape") for n in INPUT_NAMES] + [
                (OUTPUT_NAME, outputs.get(OUTPUT_NAME), f"outputs.{OUTPUT_NAME}.shape")]:
            if node is None:
                continue
            if node.type != "tensor(float)":
                diffs.append(f"graph {name} type: model has {node.type}, expected tensor(float)")
            want = contract_get(c, key, None)
            if not isinstance(want, list):
                diffs.append(f"{key}: missing from the contract")
                continue
            shape = list(node.shape)
            if len(shape) != len(want) or any(
                    not (_dynamic(s) or _dynamic(w) or s == w) for s, w in zip(shape, want)):
                diffs.append(f"graph {name} shape: model has {shape}, contract {key} says {want}")
        return diffs

    def _consistency_differences(self) -> list[str]:
        """The contract's summary entries against its own config (the runtime preprocesses with the config)."""
        cfg, c = self._cfg, self._contract
        cam, d = cfg.camera, cfg.dynamics
        low, high = action_bounds(cfg)
        wanted = {
            "inputs.depth.shape": ["N", 1, cam.height, cam.width],
            "inputs.depth.max_range_m": cam.max_range,
            "inputs.state.shape": ["N", state_dim(cfg)],
            "inputs.state.fields": list(state_fields(cfg)),
            "inputs.state.scales": state_scales(cfg).tolist(),
            "inputs.state.frame": d.action_frame,
            "outputs.action.shape": ["N", len(high)],
            "outputs.action.fields": list(action_fields(cfg)),
            "outputs.action.frame": d.action_frame,
            "outputs.action.high": high.tolist(),
            "outputs.action.low": low.tolist(),
            "camera.width": cam.width,
            "camera.height": cam.height,
            "camera.max_range": cam.max_range,
            "camera.hfov_deg": cam.hfov_deg,
        }
        return contract_differences(c, wanted)

    # ------------------------------------------------------------------------------------ properties

    @property
    def contract(self) -> dict:
        return self._contract

    @property
    def cfg(self) -> Config:
        return self._cfg

    @property
    def action_frame(self) -> str:
        return self._contract["outputs"]["action"]["frame"]

    @property
    def action_low(self) -> np.ndarray:
        return self._low.copy()

    @property
    def action_high(self) -> np.ndarray:
        return self._high.copy()

    def __repr__(self) -> str:
        return (f"PolicyRuntime({str(self.path)!r}, {self.width}x{self.height}, frame={self.action_frame!r}, "
                f"run_id={self._contract.get('run_id', '')!r})")

    # ---------------------------------------------------------------------------------------- ticks

    def observe(self, depth_m, position_enu, velocity_enu, yaw, yaw_rate, goal_enu) -> tuple[np.ndarray, np.ndarray]:
        """(depth_u8 (1, 1, H, W) uint8, state (1, S) float32) exactly as the simulator builds its clean observation.

        depth_m: (H, W) planar depth in metres as a camera reports it; no-data pixels (0 or less, NaN, +-inf:
        observation.sensor_depth) reach the policy as far (uint8 0, like max_range) and are counted in
        `invalid_pixels` (the NaN ones also in `nan_pixels`), never as an obstacle at 0 m. Vehicle state in the world frame (ENU, z up, radians, counter-clockwise yaw);
        NaN or inf there is a ValueError."""
        depth = np.asarray(depth_m)
        if depth.shape != (self.height, self.width):
            raise ContractError(f"depth image has shape {depth.shape}, the model needs (H, W) = "
                                f"({self.height}, {self.width})")
        if depth.dtype != np.float32:
            depth = depth.astype(np.float32)
        n_nan = int(np.count_nonzero(np.isnan(depth)))
        depth, invalid = sensor_depth(depth)
        n_invalid = int(np.count_nonzero(invalid))
        self.nan_pixels = n_nan
        self.nan_pixels_total += n_nan
        self.invalid_pixels = n_invalid
        self.invalid_pixels_total += n_invalid
        position = self._vector(position_enu, "position_enu")
        velocity = self._vector(velocity_enu, "velocity_enu")
        goal = self._vector(goal_enu, "goal_enu")
        yaw = self._scalar(yaw, "yaw")
        yaw_rate = self._scalar(yaw_rate, "yaw_rate")
        depth_u8 = encode_depth(depth, self.max_range).reshape(1, 1, self.height, self.width)
        state = build_state(position, velocity, yaw, yaw_rate, goal, self._cfg)
        return depth_u8, state

    def act(self, depth_u8, state) -> np.ndarray:
        """Command (4,) float32 [vx, vy, vz, yaw_rate] in `action_frame` for one observation: the policy's action
        expanded by observation.action_to_command, the simulator's own expansion (the identity for the paper's
        4-D action space; the policy's own output is kept in `last_action`).

        depth_u8: (1, 1, H, W) or (H, W) uint8; state: (1, S) or (S,). Non-finite outputs are returned as they
        are: the safety layer downstream decides what to do with them."""
        depth_u8 = np.asarray(depth_u8)
        if depth_u8.dtype != np.uint8:
            raise ValueError(f"depth_u8 must be uint8 (observe()'s output), got {depth_u8.dtype}")
        if depth_u8.shape == (self.height, self.width):
            depth_u8 = depth_u8.reshape(1, 1, self.height, self.width)
        elif depth_u8.shape != (1, 1, self.height, self.width):
            raise ContractError(f"depth_u8 has shape {depth_u8.shape}, the model needs (1, 1, {self.height}, "
                                f"{self.width})")
        state = np.asarray(state, dtype=np.float32)
        n = self.state_dim
        if state.shape == (n,):
            state = state.reshape(1, n)
        elif state.shape != (1, n):
            raise ContractError(f"state has shape {state.shape}, the model needs (1, {n})")
        out = self.session.run(self._output, {"depth": depth_to_network(depth_u8), "state": state})[0]
        self.last_action = np.asarray(out[0], dtype=np.float32)
        return action_to_command(self.last_action[None], self._cfg)[0].astype(np.float32)

    def act_batch(self, depth_u8, state) -> np.ndarray:
        """Commands (N, 4) float32 for a batch of observations (dprl-eval): depth_u8 (N, 1, H, W) uint8, state (N, S);
        the same network and expansion as `act`."""
        depth_u8, state = np.asarray(depth_u8), np.asarray(state, dtype=np.float32)
        if depth_u8.dtype != np.uint8 or depth_u8.shape[1:] != (1, self.height, self.width):
            raise ContractError(f"depth_u8 has shape {depth_u8.shape} / {depth_u8.dtype}, the model needs uint8 (N, 1, "
                                f"{self.height}, {self.width})")
        if state.shape != (len(depth_u8), self.state_dim):
            raise ContractError(f"state has shape {state.shape}, the model needs ({len(depth_u8)}, {self.state_dim})")
        out = self.session.run(self._output, {"depth": depth_to_network(depth_u8), "state": state})[0]
        return action_to_command(np.asarray(out, dtype=np.float32), self._cfg).astype(np.float32)

    def step(self, depth_m, position_enu, velocity_enu, yaw, yaw_rate, goal_enu):
        """observe + act: (command (4,), depth_u8 (1, 1, H, W), state (1, S))."""
        depth_u8, state = self.observe(depth_m, position_enu, velocity_enu, yaw, yaw_rate, goal_enu)
        return self.act(depth_u8, state), depth_u8, state

    # --------------------------------------------------------------------------------------- inputs

    @staticmethod
    def _vector(value, name: str) -> np.ndarray:
        v = np.asarray(value, dtype=np.float64)
        if v.shape != (3,):
            raise ValueError(f"{name} must be a 3-vector (x, y, z), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"{name} is not finite: {v.tolist()} (NaN or inf in the vehicle state)")
        return v

    @staticmethod
    def _scalar(value, name: str) -> float:
        v = np.asarray(value, dtype=np.float64)
        if v.size != 1:
            raise ValueError(f"{name} must be a scalar, got shape {v.shape}")
        v = float(v.reshape(()))
        if not math.isfinite(v):
            raise ValueError(f"{name} is not finite: {v} (NaN or inf in the vehicle state)")
        return v
