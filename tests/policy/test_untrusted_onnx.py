"""A policy file is untrusted input: PolicyRuntime refuses, before onnxruntime parses it, any model that needs more
than ONNX's standard operators and its own file (a custom-domain operator, also inside a subgraph or only imported;
a model-local function; weights stored as external data at an absolute path, outside its folder or beside it), and
a contract that is malformed or nested too deeply is a ContractError, not a traceback. Every model shipped in the
repository still loads, and no code path of the project registers a custom-op library."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import TensorProto, helper

from dprl_flight.policy.export import CONTRACT_KEY
from dprl_flight.policy.runtime import MODELS_DIR, ContractError, PolicyRuntime

REPO = Path(__file__).resolve().parents[2]
PRETRAINED = MODELS_DIR / "pretrained.onnx"


@pytest.fixture
def no_session(monkeypatch):
    """onnxruntime must never be handed a refused model: creating a session fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("onnxruntime.InferenceSession was called for a model that should have been refused")

    monkeypatch.setattr(onnxruntime, "InferenceSession", refuse)


def _pretrained():
    return onnx.load(str(PRETRAINED))


def _save(model, path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path


def _custom_node(domain="com.evil"):
    return helper.make_node("Evil", ["action"], ["evil_out"], domain=domain, name="payload")


def test_every_shipped_model_loads():
    tracked = subprocess.run(["git", "ls-files", "*.onnx"], cwd=REPO, capture_output=True, text=True).stdout.split()
    paths = [REPO / p for p in tracked] or [PRETRAINED]
    assert PRETRAINED in paths
    for path in paths:
        rt = PolicyRuntime(path)
        action = rt.act(np.zeros((rt.height, rt.width), np.uint8), np.zeros(rt.state_dim, np.float32))
        assert action.shape == (4,), path


def test_a_custom_domain_operator_is_refused_before_onnxruntime(tmp_path, no_session):
    model = _pretrained()
    model.graph.node.append(_custom_node())
    model.opset_import.append(helper.make_opsetid("com.evil", 1))
    path = _save(model, tmp_path / "evil.onnx")
    with pytest.raises(ContractError) as e:
        PolicyRuntime(path)
    msg = str(e.value)
    assert str(path) in msg and "refused" in msg and "com.evil:Evil" in msg and "\n" not in msg


@pytest.mark.parametrize("domain", ["com.microsoft", "ai.onnx.contrib"])
def test_onnxruntime_s_own_extension_domains_are_refused_too(tmp_path, no_session, domain):
    """com.microsoft holds EPContext, whose nodes can name a file to load; an exported actor needs none of it."""
    model = _pretrained()
    model.graph.node.append(_custom_node(domain))
    with pytest.raises(ContractError, match=domain.replace(".", r"\.")):
        PolicyRuntime(_save(model, tmp_path / "ext.onnx"))


def test_a_custom_operator_inside_a_subgraph_is_refused(tmp_path, no_session):
    model = _pretrained()
    inner = helper.make_graph([helper.make_node("Evil", [], ["y"], domain="com.evil")], "then",
                              [], [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    cond = helper.make_node("Constant", [], ["cond"], value=helper.make_tensor("c", TensorProto.BOOL, [], [True]))
    branch = helper.make_node("If", ["cond"], ["branch_out"], then_branch=inner, else_branch=inner)
    model.graph.node.extend([cond, branch])
    with pytest.raises(ContractError, match=r"If\.then_branch.*com\.evil:Evil"):
        PolicyRuntime(_save(model, tmp_path / "nested.onnx"))


def test_an_imported_custom_domain_or_a_local_function_is_refused(tmp_path, no_session):
    model = _pretrained()
    model.opset_import.append(helper.make_opsetid("com.evil", 1))
    with pytest.raises(ContractError, match="imports operator domain 'com.evil'"):
        PolicyRuntime(_save(model, tmp_path / "import.onnx"))
    model = _pretrained()
    model.functions.append(helper.make_function("local.fn", "Fn", ["x"], ["y"],
                                                [helper.make_node("Relu", ["x"], ["y"])],
                                                [helper.make_opsetid("", 17)]))
    with pytest.raises(ContractError, match="defines function local.fn:Fn"):
        PolicyRuntime(_save(model, tmp_path / "function.onnx"))


@pytest.mark.parametrize("where", ["absolute", "parent", "beside"])
def test_weights_in_another_file_are_refused_at_any_path(tmp_path, no_session, where):
    folder = tmp_path / "model"
    folder.mkdir()
    secret = {"absolute": tmp_path / "secret.bin", "parent": tmp_path / "secret.bin",
              "beside": folder / "secret.bin"}[where]
    secret.write_bytes(np.ones(1024, np.float32).tobytes())
    location = {"absolute": str(secret), "parent": "../secret.bin", "beside": "secret.bin"}[where]
    model = _pretrained()
    weight = model.graph.initializer[0]
    weight.ClearField("raw_data")
    del weight.float_data[:]
    weight.data_location = TensorProto.EXTERNAL
    weight.external_data.add(key="location", value=location)
    with pytest.raises(ContractError) as e:
        PolicyRuntime(_save(model, folder / "external.onnx"))
    assert "stored in another file" in str(e.value) and repr(location) in str(e.value)


def _with_contract(tmp_path, text: str) -> Path:
    model = _pretrained()
    for prop in model.metadata_props:
        if prop.key == CONTRACT_KEY:
            prop.value = text
    return _save(model, tmp_path / "contract.onnx")


@pytest.mark.parametrize("text, what", [
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ('{"contract_version": 1, "config": ', "not valid JSON"),
    ("[1, 2, 3]", "not a JSON object"),
    ('{"contract_version": 1, "config": {"camera": 5}}', "camera"),
])
def test_a_malformed_or_hostile_contract_is_a_contract_error(tmp_path, text, what):
    path = _with_contract(tmp_path, text)
    with pytest.raises(ContractError, match=what) as e:
        PolicyRuntime(path)
    assert str(path) in str(e.value)


def test_bytes_that_are_not_onnx_are_a_contract_error(tmp_path, no_session):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\xff" * 64)
    with pytest.raises(ContractError, match="not a loadable ONNX model"):
        PolicyRuntime(junk)
    # messages nested past protobuf's depth limit (subgraph in subgraph in ...)
    # (built as bytes: each level is a GraphProto holding a NodeProto whose AttributeProto holds the next level)
    data = b""
    for _ in range(300):
        attr = _field(1, b"g") + _field(6, data)            # AttributeProto name, g
        node = _field(5, attr)                                # NodeProto attribute
        data = _field(1, node)                                # GraphProto node
    deep = tmp_path / "deep.onnx"
    deep.write_bytes(_field(7, data))                         # ModelProto graph
    with pytest.raises(ContractError, match="not a loadable ONNX model"):
        PolicyRuntime(deep)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    key, size, out = (number << 3) | 2, len(payload), bytearray()
    out.append(key)
    while True:
        byte, size = size & 0x7F, size >> 7
        out.append(byte | (0x80 if size else 0))
        if not size:
            return bytes(out) + payload


def test_the_clis_refuse_an_untrusted_model_in_one_line(tmp_path, capsys):
    from dprl_flight.cli.eval import main as eval_main
    from dprl_flight.cli.export import main as export_main

    model = _pretrained()
    model.graph.node.append(_custom_node())
    path = _save(model, tmp_path / "evil.onnx")
    assert export_main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dprl-export: error:") and "com.evil" in err and "\n" not in err
    assert eval_main([str(path), "--worlds", "random:0", "--episodes", "1", "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dprl-eval: error:") and "com.evil" in err and "\n" not in err


def test_no_code_path_registers_a_custom_op_library():
    """The only way onnxruntime loads native code for an operator is an explicit registration; there is none."""
    sources = list((REPO / "dprl_flight").rglob("*.py"))
    assert sources
    calls = [p for p in sources if "register_custom_ops_library(" in p.read_text()]
    assert calls == []
