"""Env-step speed of the solid kinds (issue 35): NavVectorEnv env-steps/s on the paper's cylinder forests and on the
same forests turned into a mix of kinds, measured in the same run, interleaved.

    .venv/bin/python benchmarks/env_kinds_bench.py [--envs 64] [--steps 300] [--rounds 3] [--threads 2] [--out F.json]

Worlds: per drone i, `generate_world("paper", i)` (70 cylinders, what `dprl-sim bench` steps) and its "mixed" twin
of benchmarks/obstacle_kinds_bench.py (a quarter of the footprints each as ground cylinders, boxes, ellipsoids and
raised cylinders). Actions as `dprl-sim bench`'s (forward-biased, random). Each round steps every world `--steps`
times (after a warm-up), in turn, so both see the same machine load; the figure per world is the best round's
env-steps/s and the median `_nearest_obstacles` time (ms per batch, the part this change adds to); the ratio is
mixed / cylinders. On a shared 2-core machine single rounds scatter: compare the figures of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numba
import numpy as np

from dprl_flight.config import Config
from dprl_flight.sim.env import NavVectorEnv

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from obstacle_kinds_bench import kind_worlds  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    cfg = Config()
    n = args.envs
    per_seed = [kind_worlds(seed) for seed in range(n)]
    envs = {name: NavVectorEnv(cfg, worlds=[w[name] for w in per_seed]) for name in ("cylinders", "mixed")}
    d = cfg.dynamics
    rng = np.random.default_rng(cfg.seed)

    def actions() -> np.ndarray:
        a = np.empty((n, 4))
        a[:, 0] = rng.uniform(0.3, 1.0, n) * d.vxy_max
        a[:, 1] = rng.uniform(-0.3, 0.3, n) * d.vxy_max
        a[:, 2] = rng.uniform(-0.2, 0.2, n) * d.vz_max
        a[:, 3] = rng.uniform(-1.0, 1.0, n) * d.yaw_rate_max
        return a

    batch = [actions() for _ in range(args.steps)]
    for env in envs.values():
        env.reset(seed=cfg.seed)
        for a in batch[: args.warmup]:
            env.step(a)
    best = {name: 0.0 for name in envs}
    nearest = {name: [] for name in envs}
    resets = {name: 0 for name in envs}
    for _ in range(args.rounds):
        for name, env in envs.items():
            t0 = time.perf_counter()
            for a in batch:
                _, _, term, trunc, _ = env.step(a)
                resets[name] += int(np.count_nonzero(term | trunc))
            best[name] = max(best[name], n * args.steps / (time.perf_counter() - t0))
            for _ in range(20):
                t1 = time.perf_counter()
                env._nearest_obstacles()
                nearest[name].append(time.perf_counter() - t1)
    result = {
        "envs": n, "steps": args.steps, "rounds": args.rounds, "threads": numba.get_num_threads(),
        "solids_per_world": {name: int(np.mean([w[name].num_solids for w in per_seed])) for name in envs},
        "env_steps_per_s": {name: round(v, 1) for name, v in best.items()},
        "nearest_obstacles_ms": {name: round(1e3 * float(np.median(v)), 4) for name, v in nearest.items()},
        "resets": resets,
        "ratio_mixed_to_cylinders": round(best["mixed"] / best["cylinders"], 3),
    }
    print(json.dumps(result))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
