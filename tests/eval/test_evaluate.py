"""dprl-eval: world sets, policies by file and name, paired batched episodes, the report and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dprl_flight.cli.eval import main
from dprl_flight.config import Config
from dprl_flight.eval.evaluate import (EvalError, evaluate, load_policy, load_world_set, metrics, parse_seeds,
                                      world_set_size,
                                       paired_sr_difference)
from dprl_flight.eval.metrics import wilson_interval

ROOT = Path(__file__).resolve().parents[2]
TRAIN_WORLD = ROOT / "sim" / "worlds" / "paper_train.json"


def test_seed_lists():
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("3,5,8") == [3, 5, 8]
    assert parse_seeds("0-2,7") == [0, 1, 2, 7]
    for bad in ("", "a-b", "5-2", "1,,2", "-3"):
        with pytest.raises(EvalError, match="--worlds"):
            parse_seeds(bad)


def test_world_sets_by_file_folder_and_generator(tmp_path):
    cfg = Config()
    assert [w.name for w in load_world_set(str(TRAIN_WORLD), cfg)] == ["paper-seed2024"]  # the name it holds
    (tmp_path / "a.json").write_text(TRAIN_WORLD.read_text())
    (tmp_path / "b.json").write_text(TRAIN_WORLD.read_text())
    assert len(load_world_set(str(tmp_path), cfg)) == 2
    paper = load_world_set("paper:3024-3026", cfg)
    assert len(paper) == 3 and len(paper[0].cylinders) == cfg.world.num_obstacles
    assert len(load_world_set("random:0,4", cfg)) == 2
    for generator in ("forest", "urban", "mixed"):  # the structure generators (every solid kind), counted the same way
        worlds = load_world_set(f"{generator}:0-1", cfg)
        assert len(worlds) == 2 == world_set_size(f"{generator}:0-1") and len(worlds[0].boxes), generator
    with pytest.raises(EvalError, match="neither a world file"):
        load_world_set("nowhere.json", cfg)
    (tmp_path / "empty").mkdir()
    with pytest.raises(EvalError, match="holds no"):
        load_world_set(str(tmp_path / "empty"), cfg)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(EvalError, match="bad.json"):
        load_world_set(str(tmp_path / "bad.json"), cfg)


@pytest.fixture(scope="module")
def pretrained():
    return load_policy("pretrained")


def test_the_shipped_policy_reaches_held_out_goals(pretrained):
    """The shipped model is a trained actor: it reaches most goals in paper-generator worlds it never saw (it scored
    95 % of 100 there: models/README.md); here 12 episodes, >= 9 must succeed."""
    policy, bind = pretrained
    worlds = load_world_set("paper:3024-3029", policy.cfg)
    m, episodes = evaluate(policy, bind, worlds, 2, seed=7)
    assert m["episodes"] == 12 and m["successes"] >= 9, m
    assert m["sr_95"] == list(wilson_interval(m["successes"], 12))
    assert m["crash_rate"] + m["out_of_area_rate"] + m["timeout_rate"] + m["sr"] == pytest.approx(1.0)
    assert 0 < m["inference_ms_per_decision"] < 50 and 2.0 < m["mean_speed"] <= m["max_speed"]
    ok = [e for e in episodes if e["end"] == "success"]
    # a success ends within the acceptance radius of its goal, and its path is at least the straight distance
    for e in ok:
        assert np.linalg.norm(e["trajectory"][-1] - np.array(e["goal"])) < 2.0 + 0.5
        assert e["path_length"] >= np.linalg.norm(e["trajectory"][-1, :2] - e["trajectory"][0, :2]) - 1e-6


def test_episodes_are_paired_across_policies_and_repeat_exactly(pretrained):
    policy, bind = pretrained
    worlds = load_world_set("paper:3030-3032", policy.cfg)
    _, a = evaluate(policy, bind, worlds, 2, seed=3)
    _, again = evaluate(policy, bind, worlds, 2, seed=3)
    assert [(e["world"], e["k"], e["end"], e["steps"]) for e in a] == \
        [(e["world"], e["k"], e["end"], e["steps"]) for e in again]
    planner, bind_planner = load_policy("map-planner", [f"camera.width={policy.cfg.camera.width}",
                                                        f"camera.height={policy.cfg.camera.height}"])
    _, b = evaluate(planner, bind_planner, worlds, 2, seed=3)
    assert [(e["world"], e["k"], e["goal"]) for e in a] == [(e["world"], e["k"], e["goal"]) for e in b]
    d = paired_sr_difference(a, b)
    assert d["episodes"] == 6 and d["difference"] == pytest.approx(metrics(b)["sr"] - metrics(a)["sr"])
    assert paired_sr_difference(a, a)["difference"] == 0.0


def test_the_onnx_batch_runs_the_same_network_as_the_single_tick_runtime(pretrained):
    from dprl_flight.policy.export import simulator_observations
    from dprl_flight.policy.runtime import PolicyRuntime, policy_path

    runtime = PolicyRuntime(policy_path("pretrained"))
    data = simulator_observations(runtime.cfg, count=16, num_envs=8, seed=1)
    depth_u8 = np.rint(data["depth"] * 255).astype(np.uint8)  # the network's input is uint8 / 255
    batch = runtime.act_batch(depth_u8, data["state"])
    single = np.stack([runtime.act(d[None], s) for d, s in zip(depth_u8, data["state"])])
    np.testing.assert_allclose(batch, single, atol=1e-6)


def test_a_learned_policy_refuses_overrides_of_its_contract():
    with pytest.raises(EvalError, match="camera.width=20"):
        load_policy("pretrained", ["camera.width=20"])
    with pytest.raises(EvalError, match="noise"):
        load_policy("pretrained", ["noise.model=stereo"])
    policy, _ = load_policy("pretrained", ["episode.max_steps=300", "dynamics.backend=jsbsim"])
    assert policy.cfg.episode.max_steps == 300 and policy.cfg.dynamics.backend == "jsbsim"
    assert policy.cfg.camera.width == 50 and not policy.cfg.dynamics.randomized  # its own contract, nominal
    with pytest.raises(EvalError, match="no such policy file"):
        load_policy("missing.onnx")
    with pytest.raises(EvalError, match="--averaged"):
        load_policy("pretrained.onnx", averaged=True)


def test_the_cli_writes_the_report_and_the_table_and_names_bad_input(tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["pretrained", "--worlds", "paper:3024-3025", "--episodes", "1", "--out", str(out)]) == 0
    doc = json.loads((out / "pretrained.json").read_text())
    assert doc["metrics"]["episodes"] == 2 and len(doc["episodes"]) == 2 and (out / "pretrained.png").is_file()
    assert "| pretrained |" in (out / "pretrained.md").read_text()
    assert main(["compare", "DPRL=pretrained", "full-map=map-planner", "--random-worlds", "random:0-1",
                 "--episodes", "2", "--out", str(out), "--no-figure", "--set", "episode.max_steps=400"]) == 0
    table = (out / "table3.md").read_text()
    assert "| training world | DPRL |" in table and "86.7 %" in table and "EGO-Planner-v2" in table
    assert "full-map - DPRL" in table  # the paired difference
    capsys.readouterr()
    assert main(["pretrained", "--worlds", "mars:1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--worlds" in err[0]
    assert main(["compare", "nameless", "--out", str(out)]) == 2
    assert main(["planner", "--worlds", "paper:1", "--out", str(out), "--set", "camera.mount=body"]) == 2


def test_episodes_logged_as_mcap_read_back_as_flights_and_replay_bit_for_bit(tmp_path, capsys):
    """--log-mcap writes dprl-fly's format: dprl-replay re-runs the policy on a logged episode identically, and
    `dprl-eval logs` scores the folder as the evaluation scored its episodes."""
    from dprl_flight.eval.evaluate import log_metrics
    from dprl_flight.flightlog.reader import read_flight_log
    from dprl_flight.flightlog.replay import flight_metrics, rerun_policy
    from dprl_flight.policy.runtime import PolicyRuntime, policy_path

    out = tmp_path / "ev"
    assert main(["pretrained", "--worlds", "paper:3024-3025", "--episodes", "2", "--out", str(out), "--log-mcap",
                 "--no-figure"]) == 0
    doc = json.loads((out / "pretrained.json").read_text())
    logs = sorted((out / "pretrained-episodes").glob("*.mcap"))
    assert len(logs) == 4
    log = read_flight_log(logs[0])
    first = doc["episodes"][0]
    assert len(log.messages("/policy/tick")) == first["steps"]
    assert flight_metrics(log)["end_reason"] == {"success": "goal reached"}.get(first["end"], first["end"])
    assert log.world() is not None and len(log.world().cylinders) > 0
    rerun = rerun_policy(log, PolicyRuntime(policy_path("pretrained")))
    assert rerun["identical"] and rerun["ticks"] == first["steps"]
    m, rows = log_metrics(out)
    assert m["flights"] == 4 and m["sr"] == doc["metrics"]["sr"] and len(rows) == 4
    capsys.readouterr()
    assert main(["logs", str(out), "--out", str(tmp_path / "logs.json")]) == 0
    assert json.loads((tmp_path / "logs.json").read_text())["metrics"]["flights"] == 4
    (tmp_path / "nothing").mkdir()
    assert main(["logs", str(tmp_path / "nothing")]) == 2
    assert "holds no .mcap" in capsys.readouterr().err


def test_a_checkpoint_and_its_averaged_actor_evaluate_and_a_run_without_one_is_named(tmp_path):
    from dprl_flight.learn.trainer import Trainer
    from tests.learn.conftest import tiny_config

    for ema, name in ((0.0, "plain"), (0.01, "ema")):
        cfg = tiny_config("train.total_steps=600", "train.learning_starts=200", f"train.actor_ema={ema}",
                          "train.eval_interval=600", "train.eval_episodes=4")
        Trainer(cfg, tmp_path / name, progress=False).run()
    policy, bind = load_policy(str(tmp_path / "ema" / "checkpoint.pt"), averaged=True)
    assert policy.kind == "checkpoint" and policy.name == "ema-averaged" and policy.cfg.camera.width == 20
    m, episodes = evaluate(policy, bind, load_world_set("paper:3024-3025", policy.cfg), 2, seed=1)
    assert m["episodes"] == 4 and len(episodes) == 4
    plain, _ = load_policy(str(tmp_path / "plain" / "checkpoint.pt"))
    assert plain.name == "plain"
    with pytest.raises(EvalError, match="no averaged actor"):
        load_policy(str(tmp_path / "plain" / "checkpoint.pt"), averaged=True)
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(EvalError, match="broken.pt"):
        load_policy(str(tmp_path / "broken.pt"))
