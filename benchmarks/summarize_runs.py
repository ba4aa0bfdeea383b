"""Per-seed figures of training runs from their eval.csv, as JSON: final and best SR, and time to a target SR.

    python benchmarks/summarize_runs.py runs/fast runs/fast-noisy [--target 0.85] [--steps 50000 100000 150000]
                                        [--from-step 60000] [--averaged] [--pool NAME]

A run folder with seed*/ subfolders is summarised per seed and as the mean over seeds. "Time to target" is the
first evaluation whose held-out SR reaches the target: its env steps and its wall-clock (training + evaluation time,
as the trainer records it). "Picked on train" is the evaluation with the best training-world SR and the held-out SR
there: the checkpoint one would keep without peeking at the held-out worlds. "Selected" replays best.pt's own rule
(dprl_flight.learn.trainer.selection_candidate: the actor or the averaged actor, whichever scored the better
validation SR, or training-world SR in runs without validation worlds, over all evaluations) and gives the held-out
SR of the actor it picks: the policy a run hands over, against the final averaged actor's `final_sr` under
`--averaged`. "From step" is the late-run steadiness:
the mean held-out SR over the evaluations from that step on, and the mean change between consecutive ones.
`--averaged` reads the averaged actor's columns (ema_*, runs with train.actor_ema) instead of the actor's.
`--pool NAME` adds an entry NAME with the means over every seed of all the given folders (one experiment's seeds
trained in several batches).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from dprl_flight.learn.trainer import beats_selection, selection_candidate


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        rows = [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()} for r in csv.DictReader(f)]
    out, seen = [], set()
    for r in rows:  # the final evaluation repeats the last periodic one when total_steps is a multiple
        if r["step"] not in seen:
            seen.add(r["step"])
            out.append(r)
    return out


def summarize_seed(path: Path, target: float, at_steps: list[int], from_step: int = 60_000,
                   prefix: str = "") -> dict:
    rows = _rows(path / "eval.csv")
    if f"{prefix}heldout_sr" not in rows[0]:
        raise SystemExit(f"summarize_runs: {path / 'eval.csv'} has no {prefix}heldout_sr column"
                         + (" (the run was trained without train.actor_ema)" if prefix else ""))
    which, train = f"{prefix}heldout", f"{prefix}train"
    sr = f"{which}_sr"
    best = max(rows, key=lambda r: (r[sr], r[f"{which}_aer"]))
    hit = next((r for r in rows if r[sr] >= target), None)
    at = {int(s): next((round(r[sr], 3) for r in rows if int(r["step"]) == s), None) for s in at_steps}
    out = {"run": str(path), "evaluations": len(rows), "last_step": int(rows[-1]["step"]),
            "final_sr": round(rows[-1][sr], 3), "final_train_sr": round(rows[-1][f"{train}_sr"], 3)
            if f"{train}_sr" in rows[-1] else None,
            "best_sr": round(best[sr], 3), "best_step": int(best["step"]),
            "best_asse": round(best[f"{which}_asse"], 1), "best_aer": round(best[f"{which}_aer"], 1),
            f"first_step_sr_ge_{target}": int(hit["step"]) if hit else None,
            f"wall_min_to_sr_ge_{target}": round(hit["wall_s"] / 60, 1) if hit else None,
            "sr_at_steps": at, "wall_min_total": round(rows[-1]["wall_s"] / 60, 1)}
    late = [r[sr] for r in rows if r["step"] >= from_step]
    if late:
        out["mean_sr_from_step"] = round(sum(late) / len(late), 3)
        out["mean_abs_change_from_step"] = round(sum(abs(b - a) for a, b in zip(late, late[1:]))
                                                 / max(len(late) - 1, 1), 3)
    if f"{train}_sr" in rows[0]:
        # the best held-out SR above is picked on the held-out worlds themselves, so it is optimistic; picking on the
        # training world (as best.pt now is) and reading the held-out SR there is the unbiased figure
        pick = max(rows, key=lambda r: (r[f"{train}_sr"], r[f"{train}_aer"]))
        out.update({"picked_on_train_step": int(pick["step"]),
                    "picked_on_train_train_sr": round(pick[f"{train}_sr"], 3),
                    "picked_on_train_heldout_sr": round(pick[sr], 3)})
    out.update(replay_selection(rows))
    return out


def replay_selection(rows: list[dict]) -> dict:
    """best.pt's selection replayed over an eval.csv's rows, and the held-out figures of the actor it picks."""
    best, at = None, None
    for r in rows:
        candidate = selection_candidate(r)
        if candidate is not None and beats_selection(candidate, best):
            best, at = candidate, r
    if best is None:
        return {}
    prefix = "ema_" if best["actor"] == "averaged" else ""
    return {"selected_step": best["step"], "selected_actor": best["actor"], "selected_on": best["on"],
            "selected_heldout_sr": round(at[f"{prefix}heldout_sr"], 3),
            "selected_heldout_asse": round(at[f"{prefix}heldout_asse"], 1)}


def _average(values: list) -> float | None:
    return round(sum(values) / len(values), 3) if all(v is not None for v in values) else None


def _means(per: list[dict], args) -> dict:
    """The seeds' figures and their means over seeds (None where a seed lacks the figure)."""
    mean = lambda key: _average([s.get(key) for s in per])
    at_mean = {step: _average([s["sr_at_steps"][step] for s in per]) for step in args.steps}
    return {"seeds": per, "mean_final_sr": mean("final_sr"), "mean_final_train_sr": mean("final_train_sr"),
            "mean_best_sr": mean("best_sr"), "mean_sr_at_steps": at_mean,
            "mean_picked_on_train_heldout_sr": mean("picked_on_train_heldout_sr"),
            "mean_selected_heldout_sr": mean("selected_heldout_sr"),
            "mean_sr_from_step": mean("mean_sr_from_step"),
            "seeds_reaching_target": sum(s[f"first_step_sr_ge_{args.target}"] is not None for s in per)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--target", type=float, default=0.85)
    p.add_argument("--steps", type=int, nargs="*", default=[50_000, 100_000, 150_000])
    p.add_argument("--from-step", type=int, default=60_000,
                   help="late-run steadiness over the evaluations from this step on (default 60000)")
    p.add_argument("--averaged", action="store_true", help="the averaged actor's figures (eval.csv ema_* columns)")
    p.add_argument("--pool", metavar="NAME", help="also an entry NAME: the means over the seeds of all the folders")
    args = p.parse_args(argv)
    if args.pool in {run.name for run in args.runs}:
        p.error(f"--pool {args.pool}: already the name of one of the folders; choose another")
    out = {}
    pooled = []
    for run in args.runs:
        seeds = sorted(d for d in run.glob("seed*") if (d / "eval.csv").exists()) or [run]
        per = [summarize_seed(d, args.target, args.steps, args.from_step, "ema_" if args.averaged else "")
               for d in seeds]
        out[run.name] = _means(per, args)
        pooled += per
    if args.pool:
        out[args.pool] = _means(pooled, args)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
