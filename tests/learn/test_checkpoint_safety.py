"""A checkpoint is data, never code: a .pt whose pickle would run a command (the classic `__reduce__` payload) is
refused by the loader and by every command that reads checkpoints (dprl-export onnx, dprl-eval, dprl-train
--resume), in one line naming the file, exit 2, and the payload never runs (the tests look for the file it would
create). The project's own checkpoints hold nothing a weights-only load refuses, and still load and resume."""

from __future__ import annotations

import os
import pickle

import pytest
import torch

from dprl_flight.learn.trainer import CheckpointError, Trainer, load_checkpoint
from tests.learn.conftest import tiny_config


class _Payload:
    """Unpickling this calls os.system(command): what a hostile checkpoint carries."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def _hostile_checkpoint(path, marker, raw_pickle: bool = False):
    """A file shaped like a dprl-flight checkpoint whose unpickling would create `marker`."""
    state = {"format": "dprl-flight-checkpoint", "version": 1, "config": {}, "agent": {},
             "counters": {"best": _Payload(f"touch {marker}")}}
    if raw_pickle:  # a plain pickle (not torch's zip layout) takes another path through torch.load
        with open(path, "wb") as f:
            pickle.dump(state, f)
    else:
        torch.save(state, path)
    return path


@pytest.fixture
def hostile(tmp_path):
    marker = tmp_path / "payload-ran"
    return _hostile_checkpoint(tmp_path / "evil.pt", marker), marker


def test_the_payload_is_live_when_unpickled_unsafely(tmp_path):
    """The control: the file really would run its command under the old weights_only=False load."""
    marker = tmp_path / "payload-ran"
    path = _hostile_checkpoint(tmp_path / "evil.pt", marker)
    torch.load(path, weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("raw_pickle", [False, True], ids=["torch-zip", "raw-pickle"])
def test_the_loader_refuses_a_hostile_checkpoint_without_running_it(tmp_path, raw_pickle):
    marker = tmp_path / "payload-ran"
    path = _hostile_checkpoint(tmp_path / "evil.pt", marker, raw_pickle=raw_pickle)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg
    if not raw_pickle:  # the zip layout's pickle names the call it would make
        assert "refused" in msg and "posix.system" in msg
    assert not marker.exists()


def _one_error_line(err: str, path) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert str(path) in lines[0] and "Traceback" not in err
    return lines[0]


def test_dprl_export_refuses_a_hostile_checkpoint_file_and_run_folder(hostile, tmp_path, capsys):
    from dprl_flight.cli.export import main

    path, marker = hostile
    assert main(["onnx", str(path), "--out", str(tmp_path / "a.onnx")]) == 2
    line = _one_error_line(capsys.readouterr().err, path)
    assert line.startswith("dprl-export: error:") and "refused" in line
    run = tmp_path / "run"
    run.mkdir()
    _hostile_checkpoint(run / "best.pt", marker)  # a run folder exports its best.pt
    assert main(["onnx", str(run), "--out", str(tmp_path / "b.onnx")]) == 2
    _one_error_line(capsys.readouterr().err, run / "best.pt")
    assert not marker.exists() and not (tmp_path / "a.onnx").exists() and not (tmp_path / "b.onnx").exists()


def test_dprl_eval_refuses_a_hostile_checkpoint(hostile, tmp_path, capsys):
    from dprl_flight.cli.eval import main

    path, marker = hostile
    assert main([str(path), "--worlds", "random:0", "--episodes", "1", "--out", str(tmp_path / "ev")]) == 2
    line = _one_error_line(capsys.readouterr().err, path)
    assert line.startswith("dprl-eval: error:") and "refused" in line
    assert not marker.exists()


def test_dprl_train_resume_refuses_a_hostile_checkpoint(tmp_path, capsys):
    from dprl_flight.cli.train import main

    out = tmp_path / "run"
    out.mkdir()
    marker = tmp_path / "payload-ran"
    path = _hostile_checkpoint(out / "checkpoint.pt", marker)
    assert main(["--preset", "smoke", "--out", str(out), "--resume", "--no-progress"]) == 2
    line = _one_error_line(capsys.readouterr().err, path)
    assert line.startswith("dprl-train: error:") and "refused" in line
    assert not marker.exists()


def test_plain_data_of_the_wrong_shape_is_a_one_line_resume_error(tmp_path):
    """A checkpoint of tensors and plain data passes the safe load; one not shaped like ours still fails cleanly."""
    out = tmp_path / "run"
    Trainer(tiny_config(), out, progress=False).save_checkpoint()
    state = load_checkpoint(out / "checkpoint.pt")
    state["agent"]["actor"] = {"nope": torch.zeros(1)}
    torch.save(state, out / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="cannot resume from it") as e:
        Trainer(tiny_config(), out, resume=True, progress=False)
    assert str(out / "checkpoint.pt") in str(e.value) and "\n" not in str(e.value)


def test_a_real_checkpoint_holds_only_safe_data_and_resumes(tmp_path):
    """Everything save_checkpoint writes (an evaluation's best.pt selection, the averaged actor, the optimisers'
    state, the RNG state, the saved replay buffer) loads with weights_only and needs no allow-listed class."""
    from torch.serialization import get_unsafe_globals_in_checkpoint

    out = tmp_path / "run"
    cfg = tiny_config("train.total_steps=800", "train.eval_interval=400", "train.eval_episodes=4",
                      "train.actor_ema=0.99", "train.save_buffer=true")
    first = Trainer(cfg, out, progress=False).run()
    assert first["status"] == "finished" and first["best"] is not None
    for name in ("checkpoint.pt", "best.pt"):
        assert get_unsafe_globals_in_checkpoint(out / name) == [], name
        state = load_checkpoint(out / name)
        assert state["counters"]["env_steps"] > 0 and "actor_ema" in state["agent"]
    again = Trainer(tiny_config("train.total_steps=1200", "train.eval_interval=400", "train.eval_episodes=4",
                                "train.actor_ema=0.99", "train.save_buffer=true"), out, resume=True, progress=False)
    assert again.env_steps == 800 and again.resumes == 1 and len(again.buffer) > 0
    assert again.best == first["best"] and again.agent.updates == first["updates"]


def test_a_resumed_run_refuses_a_buffer_file_of_another_config(tmp_path):
    out = tmp_path / "run"
    cfg = tiny_config("train.save_buffer=true")
    Trainer(cfg, out, progress=False).save_checkpoint()
    assert (out / "buffer.npz").exists()
    with pytest.raises(CheckpointError, match="another run's buffer") as e:
        Trainer(tiny_config("train.save_buffer=true", "train.buffer_size=2000"), out, resume=True, progress=False)
    assert "buffer.npz" in str(e.value) and "capacity" in str(e.value)
    (out / "buffer.npz").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="not a valid replay buffer file"):
        Trainer(cfg, out, resume=True, progress=False)


def test_a_buffer_file_s_metadata_cannot_declare_objects_or_nest_too_deeply(tmp_path):
    """buffer.npz is read with allow_pickle=False and its metadata JSON through jsontext: an object-dtype field or
    a too-deep document is 'not a valid replay buffer file', never an unpickled object or a RecursionError."""
    import json

    import numpy as np

    from dprl_flight.learn.buffer import ReplayBuffer

    fields = {"depth": ((1, 4, 4), np.uint8)}
    good = tmp_path / "good.npz"
    ReplayBuffer(8, 2, fields, action_dim=4).save(good)
    with np.load(good) as z:
        arrays = dict(z)
    meta = json.loads(str(arrays["meta"]))
    for name, text in (("object", json.dumps(dict(meta, fields={"depth": [[1, 4, 4], "|O"]}))),
                       ("deep", "[" * 100_000 + "]" * 100_000)):
        bad = tmp_path / f"{name}.npz"
        np.savez(bad, **dict(arrays, meta=np.array(text)))
        with pytest.raises(ValueError, match="not a valid replay buffer file") as e:
            ReplayBuffer.load(bad)
        assert str(bad) in str(e.value)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **dict(arrays, reward=np.array([_Payload(f"touch {tmp_path / 'ran'}")], dtype=object)))
    with pytest.raises(ValueError, match="not a valid replay buffer file"):
        ReplayBuffer.load(pickled)
    assert not (tmp_path / "ran").exists()
