"""Held-out SR of the learner tests' tiny task over seeds x n_step x env-step budgets, on this machine's kernels.

One run per (variant, seed, n_step) to the largest budget, evaluated every `--every` env steps with the test's own
protocol (20 episodes on 4 held-out worlds, deterministic actor): an evaluation reads the actor only, so the SR at
step B of a long run is the final SR of a run of B steps (checked by `--check`, which also runs the test's exact
2 400-step config for seed 0). The learning rate is constant (learning_rate_final 1), so the budget changes nothing
before it. Writes one JSON line per run.

    PYTHONPATH=. .venv/bin/python benchmarks/tiny_task_seeds.py --out /tmp/seeds_avx2.jsonl
    PYTHONPATH=. ATEN_CPU_CAPABILITY=default .venv/bin/python benchmarks/tiny_task_seeds.py --out /tmp/seeds_default.jsonl
    PYTHONPATH=. .venv/bin/python benchmarks/tiny_task_seeds.py --variants tiny --steps 2400 --every 400 --n-steps 3 \
        --seeds 0 1 2 3 4 5 6 7 --learners base drq critic-ln actor-ln batch256 droq --out runs/tiny_learners.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch

from dprl_flight.eval.metrics import evaluate_policy
from dprl_flight.learn.td3 import TD3
from dprl_flight.learn.trainer import Trainer, eval_seed, eval_worlds
from tests.learn.conftest import tiny_config

VARIANTS = {
    "tiny": [],  # the task as tests/learn/conftest.py defines it: goal on a 12 m circle, 60-step episodes
    "near": ["world.goal_circle_radius=6", "episode.max_steps=40"],  # the goal half as far, episodes 2/3 as long
    # `near` with a random initial heading: the state is in the heading frame and the world is empty, so with the
    # default start (facing the goal) every episode is the same episode up to noise and an evaluation's SR is one
    # trial (0 or 1: a trajectory passing 1.9 or 2.1 m from the goal, which float rounding can tip); with a random
    # heading each episode asks the policy for another direction of flight
    "spread": ["world.goal_circle_radius=6", "episode.max_steps=40", "episode.start_yaw=random"],
}


# Learner changes to compare on a task (issue 18's candidates for run-to-run variance), one change each.
LEARNERS = {
    "base": [],
    "drq": ["train.augment_shift=2"],  # DrQ shifts: 2 px of the 20x16 image (DrQ: 4 px of 84)
    "critic-ln": ["train.critic_layer_norm=true"],
    "actor-ln": ["train.actor_norm=layer"],
    "batch256": ["train.batch_size=256"],
    "droq": ["train.critic_layer_norm=true", "train.critic_dropout=0.01", "train.updates_per_step=4"],
    "ln-both": ["train.critic_layer_norm=true", "train.actor_norm=layer"],
    # more exploration: the failing seeds' small Q and TD error say they have not yet found the goal's reward
    "noise-0.2": ["train.exploration_noise=0.2"],
    "noise-0.3": ["train.exploration_noise=0.3"],
    "noise-0.5": ["train.exploration_noise=0.5"],
    "ln-noise-0.3": ["train.critic_layer_norm=true", "train.actor_norm=layer", "train.exploration_noise=0.3"],
    # keeps the actor's tanh out of saturation, where it passes no gradient (benchmarks/seed_diagnosis.py)
    "preact-1e-3": ["train.actor_preact_penalty=0.001"],
    "preact-1e-2": ["train.actor_preact_penalty=0.01"],
    # prioritised replay: the failing seeds have not found the goal's reward; PER replays its rare transitions more
    "per": ["train.replay_alpha=0.6", "train.replay_beta=0.4"],
    # the map-building planner as a teacher (issue 33): 8 demonstration episodes (~300 transitions, < 1 s), half of
    # each batch from them (RLPD's symmetric sampling) ...
    "demo": ["train.demonstrations=8"],
    # ... with TD3+BC's behaviour-cloning term (alpha 2.5) on those rows, annealed away over the run
    "demo-bc": ["train.demonstrations=8", "train.bc_weight=0.4", "train.bc_decay_steps=2000"],
    # ... and learning from the start (RLPD: demonstrations replace the random warm-up)
    "demo-early": ["train.demonstrations=8", "train.learning_starts=100"],
    "demo-bc-early": ["train.demonstrations=8", "train.bc_weight=0.4", "train.bc_decay_steps=2000",
                      "train.learning_starts=100"],
    # exploration alone: a longer random warm-up, or a noisier one
    "warmup-1000": ["train.learning_starts=1000"],
}


def untrained_sr(cfg) -> dict:
    worlds = eval_worlds(cfg)["heldout"]
    per_world = max(1, round(cfg.train.eval_episodes / len(worlds)))
    torch.manual_seed(cfg.seed)
    fresh = TD3(cfg)
    m = evaluate_policy(lambda obs, priv: fresh.act(obs["depth"], obs["state"]), cfg, worlds, per_world,
                        seed=eval_seed(cfg))
    return {"sr": m["sr"], "aer": m["aer"]}


def one_run(variant: str, seed: int, n_step: int, steps: int, every: int, learner: str = "base") -> dict:
    cfg = tiny_config(*VARIANTS[variant], f"train.n_step={n_step}", f"seed={seed}", f"train.total_steps={steps}",
                      f"train.eval_interval={every}", *LEARNERS[learner])
    before = untrained_sr(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        Trainer(cfg, f"{tmp}/run", progress=False).run()
        wall = time.perf_counter() - t0
        rows = [l.split(",") for l in open(f"{tmp}/run/eval.csv").read().splitlines()]
        progress = [l.split(",") for l in open(f"{tmp}/run/progress.csv").read().splitlines()]
    # the critic's state over the run: its TD loss and mean Q at each progress row
    ph = progress[0]
    trace = {name: {int(r[ph.index("step")]): round(float(r[ph.index(name)]), 4) for r in progress[1:]
                    if r[ph.index(name)] not in ("", "nan")} for name in ("critic_loss", "q")}
    head = rows[0]
    col = lambda r, name: float(r[head.index(name)]) if name in head and r[head.index(name)] else None
    at = lambda name: {int(r[head.index("step")]): col(r, name) for r in rows[1:]}
    return {"variant": variant, "learner": learner, "seed": seed, "n_step": n_step, "untrained_sr": before["sr"],
            "heldout_sr": at("heldout_sr"), "heldout_crash": at("heldout_crash_rate"),
            "heldout_out_of_area": at("heldout_out_of_area_rate"), "heldout_timeout": at("heldout_timeout_rate"),
            "critic_loss": trace["critic_loss"], "q": trace["q"], "wall_s": round(wall, 1)}


def summarize(paths: list[str]) -> dict:
    """Per (kernels, variant, n_step) and budget: the final SR of each seed (a run of that many steps) and its best
    SR at any evaluation up to it (what the learning test asserts), with how many seeds reach 80 %."""
    runs = [json.loads(line) for path in paths for line in open(path) if line.strip()]
    table = {}
    for r in runs:
        if r.get("check"):
            continue
        key = f"{r['kernels']} {r['variant']} {r.get('learner', 'base')} n_step={r['n_step']}"
        for step, sr in r["heldout_sr"].items():
            best = max(x for t, x in r["heldout_sr"].items() if int(t) <= int(step))
            cell = table.setdefault(key, {}).setdefault(step, {"seeds": [], "final_sr": [], "best_sr": []})
            cell["seeds"].append(r["seed"]), cell["final_sr"].append(sr), cell["best_sr"].append(best)
    for cells in table.values():
        for cell in cells.values():
            n = len(cell["seeds"])
            cell["final_at_least_80"] = f"{sum(x >= 0.8 for x in cell['final_sr'])} of {n}"
            cell["best_at_least_80"] = f"{sum(x >= 0.8 for x in cell['best_sr'])} of {n}"
    return {"table": table, "runs": runs}


def markdown(paths: list[str], threshold: float = 0.8) -> str:
    """A table per (variant, n_step) of each learner: how many seeds reach `threshold` held-out at an evaluation
    within the budget ("learned"), how many end there, the median env step of the first such evaluation, the seeds
    that never get there, and the mean wall clock (demonstrations included)."""
    runs = [json.loads(line) for path in paths for line in open(path) if line.strip()]
    groups: dict = {}
    for r in runs:
        if not r.get("check"):
            groups.setdefault((r["variant"], r["n_step"], r.get("learner", "base")), []).append(r)
    lines = [f"| task | learner | seeds | learned (>= {threshold:.0%} at an evaluation) | final >= {threshold:.0%} | "
             "median first step | never | wall s |", "|---|---|---|---|---|---|---|---|"]
    for (variant, n_step, learner), rs in sorted(groups.items()):
        firsts = [min((int(t) for t, x in r["heldout_sr"].items() if x >= threshold), default=None) for r in rs]
        final = [r["heldout_sr"][max(r["heldout_sr"], key=int)] >= threshold for r in rs]
        reached = sorted(f for f in firsts if f is not None)
        never = sorted(r["seed"] for r, f in zip(rs, firsts) if f is None)
        median = reached[len(reached) // 2] if reached else "-"
        wall = sum(r["wall_s"] for r in rs) / len(rs)
        lines.append(f"| {variant} n={n_step} | {learner} | {len(rs)} | {len(reached)} | {sum(final)} | {median} | "
                     f"{' '.join(map(str, never)) or '-'} | {wall:.1f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out")
    p.add_argument("--summarize", nargs="+", metavar="JSONL", help="write the summary of these runs to --out")
    p.add_argument("--markdown", nargs="+", metavar="JSONL", help="print a table per learner of these runs")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(6)))
    p.add_argument("--n-steps", type=int, nargs="+", default=[1, 3])
    p.add_argument("--steps", type=int, nargs="+", default=[8000, 4000], help="per variant")
    p.add_argument("--every", type=int, nargs="+", default=[800, 400], help="per variant")
    p.add_argument("--learners", nargs="+", default=["base"], choices=list(LEARNERS), help="learner changes")
    p.add_argument("--check", action="store_true", help="also the test's exact 2 400-step runs at seed 0")
    args = p.parse_args()
    if args.markdown:
        print(markdown(args.markdown))
        return
    if not args.out:
        p.error("--out is required (except with --markdown)")
    if args.summarize:
        with open(args.out, "w") as f:
            json.dump(summarize(args.summarize), f, indent=1)
        return
    kernels = os.environ.get("ATEN_CPU_CAPABILITY", "") or torch.backends.cpu.get_cpu_capability()
    done = set()
    if os.path.exists(args.out):
        for line in open(args.out):
            if line.strip() and not (r := json.loads(line)).get("check"):
                done.add((r["variant"], r.get("learner", "base"), r["seed"], r["n_step"], r["kernels"]))
    with open(args.out, "a") as f:
        if args.check:
            for n in args.n_steps:
                row = one_run("tiny", 0, n, 2400, 2400) | {"kernels": kernels, "check": True}
                f.write(json.dumps(row) + "\n"), f.flush()
        for variant, steps, every in zip(args.variants, args.steps, args.every):
            for seed in args.seeds:
                for learner in args.learners:
                    for n in args.n_steps:
                        if (variant, learner, seed, n, kernels) in done:  # resumable: --out keeps what ran
                            continue
                        row = one_run(variant, seed, n, steps, every, learner) | {"kernels": kernels}
                        print(json.dumps(row), flush=True)
                        f.write(json.dumps(row) + "\n"), f.flush()


if __name__ == "__main__":
    main()
