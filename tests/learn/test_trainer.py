"""The training loop: resumable checkpoints (round trip, counters, logs), checkpoint errors, the run folder's
config.toml, a SIGTERM'd `dprl-train` process that checkpoints, exits 143 and resumes, and a seed's run repeating bit
for bit."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dprl_flight.config import ConfigError, load_config
from dprl_flight.learn.trainer import CheckpointError, Trainer
from tests.learn.conftest import TINY, tiny_config

REPO = Path(__file__).resolve().parents[2]
SHORT = ("train.eval_episodes=4", "train.checkpoint_interval=400")


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------------------- resume round trip


def test_checkpoint_round_trip_and_resume_continue_the_run(tmp_path):
    out = tmp_path / "run"
    cfg800 = tiny_config(*SHORT, "train.total_steps=800")
    first = Trainer(cfg800, out, progress=False).run()
    assert first["status"] == "finished" and first["env_steps"] == 800
    # learning from step 400: 100 batch steps of 4 envs x updates_per_step 2
    assert first["updates"] == 200
    ckpt = out / "checkpoint.pt"
    assert ckpt.exists() and not (out / "checkpoint.pt.tmp").exists()

    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert saved["counters"]["env_steps"] == 800
    assert saved["agent"]["updates"] == 200

    # a resumed Trainer holds exactly the saved weights, optimiser step counts and counters
    again = Trainer(cfg800, out, resume=True, progress=False)
    assert again.env_steps == 800 and again.agent.updates == 200 and again.resumes == 1
    for name in ("actor", "critic", "actor_target", "critic_target"):
        live = getattr(again.agent, name).state_dict()
        assert set(live) == set(saved["agent"][name])
        for k, v in saved["agent"][name].items():
            assert torch.equal(live[k], v), (name, k)
    assert again.agent.actor_opt.state_dict()["state"][0]["step"] == saved["agent"]["actor_opt"]["state"][0]["step"]
    del again

    # continue to 1600: the resumed run refills learning_starts=400 transitions with the policy (no updates), then
    # learns from 1200; the updates counter continues from 200 instead of restarting at 0
    cfg1600 = tiny_config(*SHORT, "train.total_steps=1600")
    second = Trainer(cfg1600, out, resume=True, progress=False).run()
    assert second["status"] == "finished"
    assert second["env_steps"] >= 1600
    assert second["updates"] == 200 + 200

    progress = _rows(out / "progress.csv")
    assert [int(r["step"]) for r in progress] == [400, 800, 1200, 1600]  # one header, rows appended in order
    upd = {int(r["step"]): int(r["updates"]) for r in progress}
    assert upd[400] == 0 and upd[800] == 200 and upd[1200] == 200 and upd[1600] == 400
    evals = _rows(out / "eval.csv")
    assert [int(r["step"]) for r in evals] == [800, 1600]
    assert all(0.0 <= float(r["heldout_sr"]) <= 1.0 for r in evals)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == second["env_steps"] and summary["status"] == "finished"


# --------------------------------------------------------------------------------------------- errors


def test_corrupt_checkpoint_is_a_checkpoint_error_naming_the_path(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pt").write_bytes(b"\x00garbage, not a torch zip\xff" * 10)
    with pytest.raises(CheckpointError) as e:
        Trainer(tiny_config(), out, resume=True, progress=False)
    assert str(out / "checkpoint.pt") in str(e.value)
    assert "not a readable checkpoint" in str(e.value)


def test_foreign_and_wrong_version_checkpoints_are_rejected(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    torch.save({"weights": torch.zeros(3)}, out / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="not a dprl-flight checkpoint"):
        Trainer(tiny_config(), out, resume=True, progress=False)
    torch.save({"format": "dprl-flight-checkpoint", "version": 999}, out / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="version 999"):
        Trainer(tiny_config(), out, resume=True, progress=False)


def test_incompatible_checkpoint_names_the_differing_key(tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(tiny_config(), out, progress=False)  # compact critic
    trainer.save_checkpoint()
    with pytest.raises(CheckpointError) as e:
        Trainer(tiny_config("train.privileged=clean"), out, resume=True, progress=False)
    msg = str(e.value)
    assert "train.privileged" in msg and "'compact'" in msg and "'clean'" in msg
    with pytest.raises(CheckpointError, match="camera.width"):
        Trainer(tiny_config("camera.width=24"), out, resume=True, progress=False)
    # non-contract keys may change on resume
    resumed = Trainer(tiny_config("train.total_steps=5000", "train.learning_rate=1e-4"), out, resume=True,
                      progress=False)
    assert resumed.resumes == 1


def test_resume_without_checkpoint_and_fresh_run_over_a_checkpoint(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Trainer(tiny_config(), out, resume=True, progress=False)
    Trainer(tiny_config(), out, progress=False).save_checkpoint()
    with pytest.raises(ConfigError, match="already holds a run"):
        Trainer(tiny_config(), out, progress=False)


def test_config_toml_in_the_run_folder_loads_back_equal(tmp_path):
    cfg = tiny_config("seed=7", "reward.eta_r=3.5")
    out = tmp_path / "run"
    Trainer(cfg, out, progress=False)
    assert (out / "config.toml").exists()
    assert load_config(out / "config.toml") == cfg


# ------------------------------------------------------------------------------------------------ SIGTERM


def _cli(out: Path, *extra: str) -> list[str]:
    sets = [a for o in [*TINY, "train.eval_episodes=4", *extra] for a in ("--set", o)]
    return [sys.executable, "-m", "dprl_flight.cli.train", "--preset", "smoke", "--out", str(out), "--no-progress",
            *sets]


def _wait(proc: subprocess.Popen, timeout: float) -> int:
    try:
        return proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_sigterm_checkpoints_exits_143_and_resumes(tmp_path):
    out = tmp_path / "run"
    log = (tmp_path / "train.log").open("w")
    proc = subprocess.Popen(_cli(out, "train.total_steps=100000"), cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 90
        learned = False
        while time.monotonic() < deadline and proc.poll() is None:
            progress = out / "progress.csv"
            if progress.exists():
                rows = _rows(progress)
                if any(int(r["updates"] or 0) > 0 for r in rows):  # a row after learning started
                    learned = True
                    break
            time.sleep(0.5)
        assert proc.poll() is None, (tmp_path / "train.log").read_text()
        assert learned, "no progress row with updates within 90 s"
        proc.send_signal(signal.SIGTERM)
        code = _wait(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
    text = (tmp_path / "train.log").read_text()
    assert code == 128 + signal.SIGTERM == 143, text
    assert "interrupted at" in text and "Traceback" not in text
    assert (out / "checkpoint.pt").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == signal.SIGTERM
    assert summary["final_eval"] is None
    saved_steps = summary["env_steps"]
    assert 800 <= saved_steps < 100000

    with (tmp_path / "resume.log").open("w") as log2:
        proc2 = subprocess.Popen(_cli(out, f"train.total_steps={saved_steps + 40}") + ["--resume"], cwd=REPO,
                                 stdout=log2, stderr=subprocess.STDOUT)
        code2 = _wait(proc2, 120)
    text2 = (tmp_path / "resume.log").read_text()
    assert code2 == 0, text2
    assert f"resumed at {saved_steps} steps" in text2
    summary2 = json.loads((out / "summary.json").read_text())
    assert summary2["status"] == "finished" and summary2["env_steps"] >= saved_steps + 40
    assert summary2["updates"] >= summary["updates"]


def _processes_naming(text: str) -> list[int]:
    """pids of the processes whose command line contains `text` (Linux /proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text in (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def test_sigterm_to_the_seed_launcher_stops_every_parallel_seed_with_a_checkpoint(tmp_path):
    """`dprl-train --seeds 0 1 --parallel` signalled alone (not its process group: a `kill PID`, a job scheduler):
    each seed checkpoints and stops, the launcher exits 143, and no seed is left training on its own."""
    out = tmp_path / "runs"
    cmd = _cli(out, "train.total_steps=100000") + ["--seeds", "0", "1", "--parallel"]
    log = (tmp_path / "train.log").open("w")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        progress = [out / f"seed{s}" / "progress.csv" for s in (0, 1)]
        while time.monotonic() < deadline and proc.poll() is None:
            if all(p.exists() and any(int(r["updates"] or 0) > 0 for r in _rows(p)) for p in progress):
                break
            time.sleep(0.5)
        assert proc.poll() is None, (tmp_path / "train.log").read_text()
        assert len(_processes_naming(str(out / "seed"))) == 2
        proc.send_signal(signal.SIGTERM)
        code = _wait(proc, 90)
    finally:
        for pid in _processes_naming(str(out)):  # whatever is left of this test's processes
            os.kill(pid, signal.SIGKILL)
        log.close()
    text = (tmp_path / "train.log").read_text()
    assert code == 143, text
    assert _processes_naming(str(out)) == []
    for s in (0, 1):
        summary = json.loads((out / f"seed{s}" / "summary.json").read_text())
        assert summary["status"] == "interrupted" and summary["signal"] == signal.SIGTERM, (s, text)
        assert (out / f"seed{s}" / "checkpoint.pt").exists()
    assert "Traceback" not in text


def test_a_seed_repeats_bit_for_bit_in_fresh_processes(tmp_path):
    """What the README promises: the same seed, config and CPU, one torch thread, the inline collector -> the same
    run, in the precision `train.bf16 = "auto"` picks there (bf16 autocast on AMX / AVX512-BF16 CPUs, fp32 elsewhere:
    forced bf16 on an AVX2 CPU only made this test 8x slower). In fresh processes, as dprl-train runs: inside one process the
    first run's numbers depend on how torch's thread pool was first started (measured: after a
    torch.get_num_threads() at 2 threads the first run differs, later ones do not)."""
    timing = {"wall_s", "env_steps_per_s", "updates_per_s"}

    def train(name: str):
        out = tmp_path / name
        cmd = _cli(out, "train.total_steps=800", "train.bf16=auto", "seed=3")
        done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stdout + done.stderr
        rows = [{k: v for k, v in r.items() if k not in timing} for r in _rows(out / "progress.csv")]
        return rows, torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)["agent"]["actor"]

    rows_a, actor_a = train("a")
    rows_b, actor_b = train("b")
    assert int(rows_a[-1]["updates"]) > 0 and float(rows_a[-1]["critic_loss"]) > 0  # it did learn
    assert rows_a == rows_b
    assert all(torch.equal(actor_a[k], actor_b[k]) for k in actor_a)


# ------------------------------------------------------------------------------------------------ best.pt


def test_best_pt_follows_the_best_evaluation_and_survives_a_resume(tmp_path):
    from dprl_flight.policy.export import actor_from_checkpoint

    out = tmp_path / "run"
    tr = Trainer(tiny_config(*SHORT), out, progress=False)
    saved_step = lambda: torch.load(out / "best.pt", map_location="cpu", weights_only=False)["counters"]["env_steps"]
    for step, sr, aer, kept in [(100, 0.5, 10.0, 100), (200, 0.4, 50.0, 100), (300, 0.5, 20.0, 300),
                                (400, float("nan"), 99.0, 300), (500, 0.5, float("nan"), 300), (600, 0.9, 1.0, 600)]:
        tr.env_steps = step
        # chosen on the training world; the held-out SR (here the opposite ranking) plays no part
        tr._keep_if_best({"train_sr": sr, "train_aer": aer, "heldout_sr": 1.0 - sr if sr == sr else 1.0})
        assert saved_step() == kept, step
    assert tr.best == {"step": 600, "sr": 0.9, "aer": 1.0, "on": "train", "actor": "actor"}
    assert not (out / "best.pt.tmp").exists()
    tr.env_steps = 700  # a run without a training-world evaluation chooses on the held-out worlds
    tr._keep_if_best({"heldout_sr": 0.2, "heldout_aer": 0.0})
    assert tr.best == {"step": 700, "sr": 0.2, "aer": 0.0, "on": "heldout", "actor": "actor"} and saved_step() == 700
    tr.env_steps = 800
    tr._keep_if_best({"heldout_sr": 0.1, "heldout_aer": 5.0})
    assert saved_step() == 700
    tr.save_checkpoint()
    again = Trainer(tiny_config(*SHORT), out, resume=True, progress=False)
    assert again.best == tr.best
    actor, cfg, _ = actor_from_checkpoint(out / "best.pt")  # exportable like checkpoint.pt
    assert cfg == tr.cfg and not actor.training


def test_the_selected_policy_is_the_better_of_actor_and_averaged_actor_on_the_training_world(tmp_path):
    """With an averaged actor, best.pt follows whichever of the two scored the best training-world SR (the held-out
    SR plays no part); a run folder exports and evaluates as that selection."""
    from dprl_flight.eval.evaluate import load_policy
    from dprl_flight.policy.export import selected_checkpoint

    out = tmp_path / "run"
    tr = Trainer(tiny_config(*SHORT, "train.actor_ema=0.01"), out, progress=False)
    tr.env_steps = 100
    tr._keep_if_best({"train_sr": 0.5, "train_aer": 1.0, "ema_train_sr": 0.7, "ema_train_aer": 0.0,
                      "heldout_sr": 0.9, "ema_heldout_sr": 0.1})
    assert tr.best == {"step": 100, "sr": 0.7, "aer": 0.0, "on": "train", "actor": "averaged"}
    tr.env_steps = 200  # the late decline of the averaged actor does not replace it; the actor's 0.6 does not either
    tr._keep_if_best({"train_sr": 0.6, "train_aer": 9.0, "ema_train_sr": 0.4, "ema_train_aer": 9.0})
    assert tr.best["step"] == 100
    tr.env_steps = 300
    tr._keep_if_best({"train_sr": 0.8, "train_aer": 2.0, "ema_train_sr": 0.75, "ema_train_aer": 9.0})
    assert tr.best == {"step": 300, "sr": 0.8, "aer": 2.0, "on": "train", "actor": "actor"}
    path, averaged, best = selected_checkpoint(out)
    assert path == out / "best.pt" and not averaged and best == tr.best
    policy, _ = load_policy(str(out))
    assert policy.kind == "checkpoint" and policy.name == "run-selected"


def test_validation_worlds_are_fresh_layouts_and_take_over_the_selection(tmp_path):
    """train.eval_validation_worlds: layouts of the held-out generator that neither training nor the held-out test
    set uses, and where they are scored, best.pt is chosen on them; the training world and held-out SR play no part."""
    from dprl_flight.learn.collectors import training_worlds
    from dprl_flight.learn.trainer import eval_worlds

    cfg = tiny_config("world.num_obstacles=30", "train.eval_worlds=3", "train.eval_validation_worlds=2",
                      "train.eval_train_world=true")
    sets = eval_worlds(cfg)
    assert [len(sets[k]) for k in ("heldout", "validation")] == [3, 2]
    layout = lambda w: w.cylinders.tobytes()
    seen = {layout(w) for w in training_worlds(cfg)} | {layout(w) for w in sets["heldout"]}
    assert not {layout(w) for w in sets["validation"]} & seen
    assert "validation" not in eval_worlds(tiny_config("train.eval_validation_worlds=0"))

    out = tmp_path / "run"
    tr = Trainer(tiny_config(*SHORT, "train.actor_ema=0.01", "train.eval_validation_worlds=2"), out, progress=False)
    tr._eval_worlds = eval_worlds(tr.cfg)
    row = tr.evaluate()  # both actors scored on the validation worlds too, with the held-out protocol
    assert row["validation_episodes"] == row["ema_validation_episodes"] == row["heldout_episodes"] == 4
    tr.env_steps = 100
    tr._keep_if_best({"validation_sr": 0.6, "validation_aer": 1.0, "ema_validation_sr": 0.5, "train_sr": 1.0,
                      "ema_train_sr": 1.0, "heldout_sr": 1.0})
    assert tr.best == {"step": 100, "sr": 0.6, "aer": 1.0, "on": "validation", "actor": "actor"}
    tr.env_steps = 200
    tr._keep_if_best({"validation_sr": 0.5, "ema_validation_sr": 0.7, "ema_validation_aer": 3.0, "train_sr": 0.0})
    assert tr.best == {"step": 200, "sr": 0.7, "aer": 3.0, "on": "validation", "actor": "averaged"}
    with pytest.raises(ConfigError, match="train.eval_validation_worlds"):
        tiny_config("train.eval_validation_worlds=1001")


def test_what_only_evaluations_see_leaves_the_training_unchanged(tmp_path):
    """The averaged actor and the validation worlds (the `fast` presets' evaluation-only options) do not touch the
    training: the same seed trains the same actor with or without them. (Both after a first run: inside one process
    the first run's numbers depend on how torch's thread pool was started, see the bit-for-bit test above.)"""
    base = ("train.eval_episodes=4", "train.total_steps=800", "train.eval_interval=400")
    Trainer(tiny_config("train.total_steps=440"), tmp_path / "warm-up", progress=False).run()
    plain = Trainer(tiny_config(*base), tmp_path / "plain", progress=False)
    plain.run()
    scored = Trainer(tiny_config(*base, "train.actor_ema=0.01", "train.eval_validation_worlds=2"), tmp_path / "scored",
                     progress=False)
    scored.run()
    assert "validation_sr" in _rows(tmp_path / "scored" / "eval.csv")[-1]
    for name, w in plain.agent.actor.state_dict().items():
        assert torch.equal(w, scored.agent.actor.state_dict()[name]), name


def test_export_of_a_run_folder_takes_its_selected_policy(tmp_path, capsys):
    from dprl_flight.cli.export import main as export_main

    out = tmp_path / "run"
    tr = Trainer(tiny_config(*SHORT, "train.actor_ema=0.01"), out, progress=False)
    assert export_main(["onnx", str(out), "--out", str(tmp_path / "a.onnx")]) == 2  # no evaluation yet: no best.pt
    assert "no best.pt" in capsys.readouterr().err
    tr.env_steps = 100
    tr._keep_if_best({"train_sr": 0.5, "train_aer": 1.0, "ema_train_sr": 0.7, "ema_train_aer": 0.0})
    assert export_main(["onnx", str(out), "--out", str(tmp_path / "a.onnx")]) == 0
    said = capsys.readouterr().out
    assert "the averaged actor at 100 steps" in said and "-averaged" in said  # the run id names the averaged actor


def test_interval_evaluation_at_the_last_step_is_the_final_one_not_a_duplicate(tmp_path):
    out = tmp_path / "run"
    summary = Trainer(tiny_config("train.eval_episodes=4", "train.total_steps=800", "train.eval_interval=400"), out,
                      progress=False).run()
    evals = _rows(out / "eval.csv")
    assert [int(r["step"]) for r in evals] == [400, 800]  # one row per evaluated state
    assert summary["final_eval"]["step"] == 800
    assert summary["final_eval"]["heldout_sr"] == pytest.approx(float(evals[-1]["heldout_sr"]))


def test_checkpoint_from_before_a_new_config_field_resumes(tmp_path):
    # a field added since the checkpoint was written held its default then; resuming must not call that a mismatch
    out = tmp_path / "run"
    cfg = tiny_config(*SHORT, "train.total_steps=400")
    Trainer(cfg, out, progress=False).run()
    state = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    del state["config"]["dynamics"]["action_space"], state["config"]["observation"]["state_layout"]
    torch.save(state, out / "checkpoint.pt")
    again = Trainer(tiny_config(*SHORT, "train.total_steps=800"), out, resume=True, progress=False)
    assert again.env_steps == 400
    other = tiny_config(*SHORT, "train.total_steps=800", "dynamics.action_space=forward")
    with pytest.raises(CheckpointError, match="dynamics.action_space"):
        Trainer(other, out, resume=True, progress=False)


def test_csv_log_appended_by_a_newer_version_keeps_the_files_columns(tmp_path):
    from dprl_flight.learn.trainer import _Logger

    (tmp_path / "eval.csv").write_text("step,heldout_sr\n10,0.5\n")
    log = _Logger(tmp_path)
    log.row("eval", {"step": 20, "heldout_clearance": 2.0, "heldout_sr": 0.75}, step=20)
    log.row("fresh", {"b": 1, "a": 2}, step=0)
    log.close()
    assert (tmp_path / "eval.csv").read_text().splitlines() == ["step,heldout_sr", "10,0.5", "20,0.75"]
    assert (tmp_path / "fresh.csv").read_text().splitlines() == ["b,a", "1,2"]


def test_evaluations_score_a_randomised_noise_run_at_its_fixed_noise():
    from dprl_flight.learn.trainer import eval_config

    cfg = tiny_config("noise.level_range=[0.5, 2.0]", "noise.blur_kernels=[1, 5]", "noise.gaussian_sigma=4")
    ev = eval_config(cfg)
    assert (ev.noise.level_range, ev.noise.blur_kernels) == ((1.0, 1.0), ())
    assert ev.noise.gaussian_sigma == 4 and ev.noise.motion_blur_kernel == cfg.noise.motion_blur_kernel
    assert dataclasses.replace(ev, noise=cfg.noise) == cfg  # nothing else changes
    assert cfg.noise.level_range == (0.5, 2.0)  # the run's own config is left alone


def test_averaged_actor_is_scored_beside_the_actor_on_the_same_episodes(tmp_path):
    from dprl_flight.eval.metrics import evaluate_policy
    from dprl_flight.learn.td3 import TD3, policy_actions
    from dprl_flight.learn.trainer import eval_config, eval_seed, eval_worlds

    cfg = tiny_config("train.eval_episodes=4", "train.total_steps=800", "train.eval_interval=800",
                      "train.actor_ema=0.01", "train.save_buffer=true")
    Trainer(cfg, tmp_path / "ema", progress=False).run()
    row = _rows(tmp_path / "ema" / "eval.csv")[-1]
    assert {"heldout_sr", "ema_heldout_sr", "ema_heldout_aer"} <= set(row)
    # the ema_ columns are the averaged weights of the checkpoint, flown on the evaluation's worlds and seed
    agent = TD3(cfg)
    agent.load_state_dict(torch.load(tmp_path / "ema" / "checkpoint.pt", weights_only=False)["agent"])
    worlds = eval_worlds(cfg)["heldout"]
    fly = lambda actor: evaluate_policy(lambda obs, priv: policy_actions(actor, obs["depth"], obs["state"],
                                                                         agent.scale),
                                        eval_config(cfg), worlds, max(1, round(4 / len(worlds))), seed=eval_seed(cfg))
    averaged, online = fly(agent.actor_ema), fly(agent.actor)
    assert averaged["sr"] == pytest.approx(float(row["ema_heldout_sr"]))
    assert averaged["aer"] == pytest.approx(float(row["ema_heldout_aer"]))
    assert online["aer"] == pytest.approx(float(row["heldout_aer"]))
    assert averaged["aer"] != pytest.approx(online["aer"])  # two different policies were scored
    # the averaged actor normalised with its own statistics: those of a refit on the final buffer's observations
    import numpy as np

    from dprl_flight.learn.buffer import ReplayBuffer
    from dprl_flight.learn.td3 import refit_batchnorm

    seen = ReplayBuffer.load(tmp_path / "ema" / "buffer.npz").sample_observations(
        cfg.train.actor_ema_refit, np.random.default_rng([cfg.seed, 800]), ("depth", "state"))
    saved = {k: v.clone() for k, v in agent.actor_ema.state_dict().items()}
    refit_batchnorm(agent.actor_ema, seen["depth"], seen["state"])
    for name, b in agent.actor_ema.state_dict().items():
        torch.testing.assert_close(b, saved[name], rtol=1e-5, atol=1e-6)
    key = "encoder.features.1.running_mean"
    assert not torch.allclose(saved[key], agent.actor.state_dict()[key])  # not the online actor's


def test_scheduled_learning_rate_reaches_its_final_value_and_is_logged(tmp_path):
    out = tmp_path / "run"
    cfg = tiny_config("train.total_steps=800", "train.learning_rate_final=0.25", "train.eval_interval=100000",
                      "train.log_interval=100")
    tr = Trainer(cfg, out, progress=False)
    tr.run()
    lr = [float(r["learning_rate"]) for r in _rows(out / "progress.csv")]
    assert lr[0] == pytest.approx(3e-4) and all(b <= a for a, b in zip(lr, lr[1:]))
    # the last updates (after the collection that reached step 800) ran at the final rate
    assert tr.agent.actor_opt.param_groups[0]["lr"] == lr[-1] == pytest.approx(0.25 * 3e-4)
    assert len(set(lr)) > 2  # and it got there in steps, not at once


def test_a_caller_hook_runs_at_its_interval_and_when_it_is_due_survives_a_resume(tmp_path):
    """Trainer hooks: the built-in progress/eval/checkpoint cadence plus a caller's own, every `interval` env steps;
    the step each is next due at is part of the checkpoint."""
    from dprl_flight.learn.trainer import Hook

    cfg = tiny_config("train.total_steps=600", "train.learning_starts=200", "train.eval_interval=100000",
                      "train.checkpoint_interval=300", "train.log_interval=100000")
    seen: list[int] = []
    hook = Hook("mine", 150, lambda tr: seen.append(tr.env_steps))
    Trainer(cfg, tmp_path / "run", progress=False, hooks=[hook]).run()
    assert [h.name for h in Trainer(cfg, tmp_path / "other", progress=False).hooks] == ["progress", "eval",
                                                                                         "checkpoint"]
    # each run at the first collection to reach the next multiple of 150 env steps
    assert len(seen) == 4 and all(150 * (i + 1) <= s < 150 * (i + 2) for i, s in enumerate(seen)), seen
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["counters"]["next"]["mine"] == hook.next_at == 750

    # a checkpoint from before hooks (counters next_log / next_eval / next_ckpt) resumes on its schedule
    counters = state["counters"]
    due = counters.pop("next")
    counters.update(next_log=due["progress"], next_eval=due["eval"], next_ckpt=due["checkpoint"])
    torch.save(state, tmp_path / "run" / "checkpoint.pt")

    more = tiny_config("train.total_steps=900", "train.learning_starts=200", "train.eval_interval=100000",
                       "train.checkpoint_interval=300", "train.log_interval=100000")
    again: list[int] = []
    resumed = Trainer(more, tmp_path / "run", resume=True, progress=False,
                      hooks=[Hook("mine", 150, lambda tr: again.append(tr.env_steps))])
    # a hook the checkpoint does not know is due at its next multiple from the resumed step
    assert [h.next_at for h in resumed.hooks] == [due["progress"], due["eval"], due["checkpoint"], 750]
    resumed.run()
    assert len(again) == 2 and 750 <= again[0] < 900 <= again[1], again


def test_a_run_stopped_between_evaluations_saves_its_averaged_actor_with_statistics_of_its_weights(tmp_path):
    """The averaged actor's weights move on after an evaluation's BatchNorm refit; a run stopped before the next
    evaluation refits them once more before the checkpoint, so `dprl-export --averaged` gets statistics that belong
    to the exported weights."""
    import copy

    import numpy as np

    from dprl_flight.learn.td3 import refit_batchnorm
    from dprl_flight.learn.trainer import Hook, load_checkpoint

    cfg = tiny_config("train.total_steps=2000", "train.learning_starts=200", "train.actor_ema=0.01",
                      "train.eval_interval=400", "train.actor_ema_refit=200")

    def stop(tr):
        tr.stop_signal = signal.SIGTERM

    tr = Trainer(cfg, tmp_path / "run", progress=False, hooks=[Hook("stop", 600, stop)])
    summary = tr.run()
    assert summary["status"] == "interrupted" and summary["env_steps"] < 800  # after the 400-step evaluation only
    saved = load_checkpoint(tmp_path / "run" / "checkpoint.pt")["agent"]
    ref = copy.deepcopy(tr.agent.actor_ema)
    rng = np.random.default_rng([cfg.seed, tr.env_steps])
    seen = tr.buffer.sample_observations(cfg.train.actor_ema_refit, rng, ("depth", "state"))
    refit_batchnorm(ref, seen["depth"], seen["state"])
    stats = {k: v for k, v in ref.state_dict().items() if "running" in k}
    assert stats
    ema_key = next(k for k in saved if "ema" in k)
    for name, value in stats.items():
        torch.testing.assert_close(saved[ema_key][name], value, msg=name)
