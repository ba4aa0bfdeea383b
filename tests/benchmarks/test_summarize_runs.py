"""benchmarks/summarize_runs.py: the README's per-seed figures, checked against a hand-written eval.csv."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("summarize_runs",
                                               Path(__file__).parents[2] / "benchmarks" / "summarize_runs.py")
summarize_runs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(summarize_runs)

# step, wall_s, heldout_sr, heldout_aer, train_sr, train_aer, ema_heldout_sr, ema_heldout_aer, ema_train_sr, ema_train_aer
ROWS = [(20000, 600, 0.40, 10, 0.50, 11, 0.30, 9, 0.40, 9),
        (60000, 1800, 0.86, 70, 0.80, 60, 0.70, 50, 0.90, 40),
        (100000, 3000, 0.70, 60, 0.95, 75, 0.90, 80, 0.85, 70),
        (150000, 4500, 0.80, 65, 0.95, 70, 0.80, 75, 0.70, 60),
        (150000, 4500, 0.80, 65, 0.95, 70, 0.80, 75, 0.70, 60)]  # the final evaluation repeats the last one


def _write(folder: Path, with_ema: bool = True, rows=ROWS) -> None:
    folder.mkdir(parents=True)
    cols = ["step", "wall_s", "heldout_sr", "heldout_aer", "heldout_asse", "train_sr", "train_aer"]
    cols += ["ema_heldout_sr", "ema_heldout_aer", "ema_heldout_asse", "ema_train_sr", "ema_train_aer"] if with_ema else []
    with (folder / "eval.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for s, t, h, ha, tr, ta, eh, eha, et, eta in rows:
            w.writerow([s, t, h, ha, 100, tr, ta] + ([eh, eha, 100, et, eta] if with_ema else []))


def test_actor_and_averaged_actor_figures(tmp_path, capsys):
    _write(tmp_path / "run" / "seed0")
    assert summarize_runs.main([str(tmp_path / "run"), "--from-step", "60000"]) == 0
    actor = json.loads(capsys.readouterr().out)["run"]["seeds"][0]
    assert actor["evaluations"] == 4 and actor["final_sr"] == 0.80 and actor["best_sr"] == 0.86
    assert actor["final_train_sr"] == 0.95
    assert actor["first_step_sr_ge_0.85"] == 60000 and actor["wall_min_to_sr_ge_0.85"] == 30.0
    assert actor["mean_sr_from_step"] == pytest.approx((0.86 + 0.70 + 0.80) / 3, abs=1e-3)
    assert actor["mean_abs_change_from_step"] == pytest.approx((0.16 + 0.10) / 2, abs=1e-3)
    # picked on the training world: 0.95 twice, the higher training AER (75, at 100 k) wins; held-out SR there
    assert actor["picked_on_train_step"] == 100000 and actor["picked_on_train_heldout_sr"] == 0.70

    assert summarize_runs.main([str(tmp_path / "run"), "--averaged"]) == 0
    averaged = json.loads(capsys.readouterr().out)["run"]["seeds"][0]
    assert averaged["final_sr"] == 0.80 and averaged["best_sr"] == 0.90 and averaged["best_step"] == 100000
    assert averaged["final_train_sr"] == 0.70
    assert averaged["mean_sr_from_step"] == pytest.approx(0.80, abs=1e-3)
    assert averaged["picked_on_train_step"] == 60000 and averaged["picked_on_train_heldout_sr"] == 0.70

    # best.pt's rule, whichever columns are summarised: the better actor on the training world per evaluation, kept
    # until strictly beaten: averaged 0.90 at 60 k, then the actor's 0.95 (AER 75) at 100 k, not its 0.95 (70) later
    for figures in (actor, averaged):
        selected = (figures["selected_step"], figures["selected_actor"], figures["selected_on"])
        assert selected == (100000, "actor", "train")
        assert figures["selected_heldout_sr"] == 0.70


def test_averaged_on_a_run_without_one_names_the_file(tmp_path):
    _write(tmp_path / "plain", with_ema=False)
    with pytest.raises(SystemExit, match=r"plain/eval.csv has no ema_heldout_sr column .*train.actor_ema"):
        summarize_runs.main([str(tmp_path / "plain"), "--averaged"])


def test_pool_means_over_the_seeds_of_several_folders(tmp_path, capsys):
    _write(tmp_path / "batch1" / "seed0")
    _write(tmp_path / "batch2" / "seed3", with_ema=False)
    # a third seed whose final training-world SR is 0.85 instead of 0.95
    rows = [r[:4] + (0.85,) + r[5:] if r[0] == 150000 else r for r in ROWS]
    _write(tmp_path / "batch2" / "seed4", with_ema=False, rows=rows)
    args = [str(tmp_path / "batch1"), str(tmp_path / "batch2"), "--pool", "all"]
    assert summarize_runs.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert [len(out[k]["seeds"]) for k in ("batch1", "batch2", "all")] == [1, 2, 3]
    assert out["batch2"]["mean_final_train_sr"] == pytest.approx(0.90, abs=1e-3)
    assert out["all"]["mean_final_train_sr"] == pytest.approx((0.95 + 0.95 + 0.85) / 3, abs=1e-3)
    assert out["all"]["mean_final_sr"] == pytest.approx(0.80, abs=1e-3)
    with pytest.raises(SystemExit):
        summarize_runs.main([str(tmp_path / "batch1"), "--pool", "batch1"])
    assert "already the name of one of the folders" in capsys.readouterr().err
