"""Where a policy fails on held-out worlds, and how far it generalises beyond the paper's generator (issue 18).

Part 1 (failures): every episode on held-out paper-generator worlds (the trainer's held-out seeds world_seed + 1000 +
i), with its outcome (success / crash / out_of_area / timeout) against what the episode asked: the goal bearing
from the start, the obstacles on the straight start -> goal line (cylinders whose surface is within `--corridor` m
of the segment, and the blocked fraction of it), the speed at the end, where it ended along and across that line.
Part 2 (generalisation): the same policy on worlds of other obstacle counts, radii and heights (`random` generator:
the paper's rules in a square), each cell against the paper-generator baseline with paired-free 95 % intervals.

    PYTHONPATH=. .venv/bin/python benchmarks/failure_analysis.py --policy pretrained --out docs/results/failures
    PYTHONPATH=. .venv/bin/python benchmarks/failure_analysis.py --policy runs/x/checkpoint.pt --averaged --out /tmp/f

Writes failures.json (per-episode rows and the tables), generalisation.json and failures.png. `--compare` draws
the generalisation cells of earlier outputs side by side (generalisation_compare.png) and prints them as a table:

    PYTHONPATH=. .venv/bin/python benchmarks/failure_analysis.py --compare fast=docs/results/failures/fast-seed0 \
        fast-mix=docs/results/failures/fast-mix-seed0 --out docs/results/failures
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
from pathlib import Path

import numpy as np

from dprl_flight.eval.evaluate import evaluate, load_policy
from dprl_flight.eval.metrics import wilson_interval
from dprl_flight.sim.world import generate_worlds

OUTCOMES = ("success", "crash", "out_of_area", "timeout")
# generalisation cells: (name, generator, world overrides); the paper's own forest first (the baseline)
CELLS = [
    ("paper (70 x r 2.5 x h 15)", "paper", {}),
    ("random (70 x r 2.5 x h 15)", "random", {}),
    ("random 40 obstacles", "random", {"num_obstacles": 40}),
    ("random 100 obstacles", "random", {"num_obstacles": 100}),
    ("random 130 obstacles", "random", {"num_obstacles": 130}),
    ("random r 1.0-1.5", "random", {"radius": (1.0, 1.5)}),
    ("random r 1.0-4.0", "random", {"radius": (1.0, 4.0)}),
    ("random h 3-15 (some below flight altitude)", "random", {"height": (3.0, 15.0)}),
    ("random 100 x r 1.0-4.0 x h 3-15", "random", {"num_obstacles": 100, "radius": (1.0, 4.0), "height": (3.0, 15.0)}),
]


def segment_features(world, start: np.ndarray, goal: np.ndarray, corridor: float) -> tuple[int, float]:
    """(cylinders whose surface comes within `corridor` of the start -> goal segment (x, y), fraction of the
    segment's length that lies inside some cylinder grown by `corridor`)."""
    a, b = np.asarray(start[:2], float), np.asarray(goal[:2], float)
    d = b - a
    length = float(np.linalg.norm(d))
    cyl = np.asarray(world.cylinders, float).reshape(-1, 4)
    if len(cyl) == 0 or length == 0:
        return 0, 0.0
    t = np.clip(((cyl[:, :2] - a) @ d) / length ** 2, 0.0, 1.0)
    nearest = a + t[:, None] * d
    gap = np.linalg.norm(cyl[:, :2] - nearest, axis=1) - cyl[:, 2]
    near = gap <= corridor
    # blocked fraction on a fine sampling of the segment
    s = np.linspace(0.0, 1.0, 400)
    pts = a + s[:, None] * d
    inside = (np.linalg.norm(pts[:, None, :] - cyl[None, :, :2], axis=2) <= cyl[None, :, 2] + corridor).any(axis=1)
    return int(near.sum()), float(inside.mean())


def episode_rows(episodes: list[dict], worlds, start: np.ndarray, corridor: float) -> list[dict]:
    rows = []
    for e in episodes:
        world = worlds[e["world"]]
        goal = np.asarray(e["goal"], float)
        traj = np.asarray(e["trajectory"], float)
        d = goal[:2] - start[:2]
        length = float(np.linalg.norm(d))
        u = d / length
        rel = traj[-1, :2] - start[:2]
        blocking, blocked = segment_features(world, start, goal, corridor)
        speeds = np.asarray(e["speeds"], float)
        rows.append({"world": e["world"], "k": e["k"], "end": e["end"],
                     "goal_bearing_deg": round(math.degrees(math.atan2(d[1], d[0])) % 360.0, 1),
                     "blocking_obstacles": blocking, "blocked_fraction": round(blocked, 3),
                     "end_speed": round(float(speeds[-1]) if len(speeds) else 0.0, 2),
                     "mean_speed": round(e["mean_speed"], 2), "steps": e["steps"],
                     "end_along": round(float(rel @ u) / length, 3),  # 1.0 = at the goal's distance
                     "end_across_m": round(float(u[0] * rel[1] - u[1] * rel[0]), 2),
                     "end_altitude_m": round(float(traj[-1, 2]), 2), "closest_m": round(e["closest"], 2)})
    return rows


def table(rows: list[dict], key, bins: list) -> list[dict]:
    out = []
    for label, test in bins:
        sel = [r for r in rows if test(key(r))]
        n = len(sel)
        cell = {"bin": label, "episodes": n}
        for o in OUTCOMES:
            cell[o] = round(sum(r["end"] == o for r in sel) / n, 3) if n else None
        out.append(cell)
    return out


def figure(rows: list[dict], gen: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"success": "#4c72b0", "crash": "#c44e52", "out_of_area": "#dd8452", "timeout": "#8172b2"}
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    # (a) outcome by obstacles on the straight line
    counts = sorted({min(r["blocking_obstacles"], 6) for r in rows})
    bottom = np.zeros(len(counts))
    for o in OUTCOMES:
        frac = [np.mean([r["end"] == o for r in rows if min(r["blocking_obstacles"], 6) == c]) for c in counts]
        n = [sum(min(r["blocking_obstacles"], 6) == c for r in rows) for c in counts]
        ax[0, 0].bar([str(c) if c < 6 else "6+" for c in counts], frac, bottom=bottom, color=colours[o], label=o)
        bottom += np.array(frac)
    for i, c in enumerate(counts):
        ax[0, 0].text(i, 1.01, f"n={sum(min(r['blocking_obstacles'], 6) == c for r in rows)}", ha="center",
                      fontsize=8)
    ax[0, 0].set(xlabel="obstacles on the straight start-goal line", ylabel="fraction of episodes", ylim=(0, 1.08),
                 title="(a) outcome by obstacle density on the line")
    ax[0, 0].legend(loc="lower left", fontsize=8)
    # (b) outcome by goal bearing (8 sectors)
    sectors = np.arange(8)
    sr = [np.mean([r["end"] == "success" for r in rows if int(((r["goal_bearing_deg"] + 22.5) % 360) // 45) == s])
          if any(int(((r["goal_bearing_deg"] + 22.5) % 360) // 45) == s for r in rows) else np.nan for s in sectors]
    ax[0, 1].bar([f"{45 * s}" for s in sectors], sr, color=colours["success"])
    ax[0, 1].set(xlabel="goal bearing from the start (deg, world frame, 0 = +x east, CCW)", ylabel="SR",
                 ylim=(0, 1.05), title="(b) success by goal bearing")
    # (c) where failures end, in the path frame (x along start -> goal, y across)
    for o in OUTCOMES[1:]:
        sel = [r for r in rows if r["end"] == o]
        if sel:
            ax[1, 0].scatter([r["end_along"] for r in sel], [r["end_across_m"] for r in sel], s=14,
                             color=colours[o], label=f"{o} ({len(sel)})")
    ax[1, 0].axvline(1.0, color="k", lw=0.8, ls=":")
    ax[1, 0].set(xlabel="progress along the start-goal line (1 = goal distance)", ylabel="across the line (m)",
                 title="(c) where the failures end")
    ax[1, 0].legend(fontsize=8)
    # (d) generalisation
    names = [g["cell"] for g in gen]
    srs = np.array([g["sr"] for g in gen])
    lo = srs - np.array([g["sr_95"][0] for g in gen])
    hi = np.array([g["sr_95"][1] for g in gen]) - srs
    ax[1, 1].barh(range(len(gen)), srs, xerr=[lo, hi], color=["#55a868"] + ["#8c8c8c"] * (len(gen) - 1))
    ax[1, 1].set_yticks(range(len(gen)), names, fontsize=8)
    ax[1, 1].invert_yaxis()
    ax[1, 1].set(xlabel="SR (95 % interval)", xlim=(0, 1), title="(d) other obstacle counts, radii, heights")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compare(entries: list[str], out: Path) -> None:
    """Grouped bars (SR and 95 % interval per generalisation cell) of several outputs, NAME=DIR each, and a table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for entry in entries:
        name, sep, folder = entry.partition("=")
        path = Path(folder) / "generalisation.json"
        if not sep or not path.is_file():
            raise SystemExit(f"failure_analysis: --compare {entry}: expected NAME=DIR with DIR/generalisation.json")
        runs.append((name, json.loads(path.read_text())["cells"]))
    cells = [c["cell"] for c in runs[0][1]]
    if any([c["cell"] for c in r] != cells for _, r in runs):
        raise SystemExit("failure_analysis: --compare: the outputs do not have the same cells")
    fig, ax = plt.subplots(figsize=(11, 4.5))
    width = 0.8 / len(runs)
    x = np.arange(len(cells))
    for k, (name, rs) in enumerate(runs):
        sr = np.array([c["sr"] for c in rs]) * 100
        lo, hi = (np.array([c["sr_95"][i] for c in rs]) * 100 for i in (0, 1))
        ax.bar(x + (k - (len(runs) - 1) / 2) * width, sr, width, yerr=[sr - lo, hi - sr], capsize=3, label=name)
    ax.set_xticks(x, [c.replace(" (", "\n(") for c in cells], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("SR % (95 % interval)")
    ax.set_ylim(0, 100)
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(runs), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "generalisation_compare.png", dpi=110)
    plt.close(fig)
    print("| worlds | " + " | ".join(name for name, _ in runs) + " |")
    print("|---|" + "---|" * len(runs))
    for i, cell in enumerate(cells):
        print(f"| {cell} | " + " | ".join(f"{r[i]['sr']:.0%}" for _, r in runs) + " |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="pretrained", help="as for dprl-eval (default: the shipped policy)")
    p.add_argument("--averaged", action="store_true", help="a checkpoint's averaged actor")
    p.add_argument("--worlds", type=int, default=20, help="held-out worlds in part 1 (default 20)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per world (default 10)")
    p.add_argument("--gen-worlds", type=int, default=10, help="worlds per generalisation cell (default 10)")
    p.add_argument("--corridor", type=float, default=1.0, help="margin around the straight line (m)")
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--compare", nargs="+", metavar="NAME=DIR", help="draw earlier outputs' cells side by side")
    args = p.parse_args()
    if args.compare:
        return compare(args.compare, args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    policy, bind = load_policy(args.policy, averaged=args.averaged)
    cfg = policy.cfg
    start = np.asarray(cfg.world.start, float)
    seeds = [cfg.train.world_seed + 1000 + i for i in range(args.worlds)]
    worlds = generate_worlds("paper", seeds, cfg.world)
    m, episodes = evaluate(policy, bind, worlds, args.episodes, args.seed)
    rows = episode_rows(episodes, worlds, start, args.corridor)
    tables = {
        "by_blocking_obstacles": table(rows, lambda r: r["blocking_obstacles"],
                                       [("0", lambda v: v == 0), ("1", lambda v: v == 1), ("2", lambda v: v == 2),
                                        ("3-4", lambda v: 3 <= v <= 4), ("5+", lambda v: v >= 5)]),
        "by_goal_bearing": table(rows, lambda r: r["goal_bearing_deg"],
                                 [(f"{a}-{a + 45}", lambda v, a=a: a <= v < a + 45) for a in range(0, 360, 45)]),
        "by_blocked_fraction": table(rows, lambda r: r["blocked_fraction"],
                                     [("< 0.1", lambda v: v < 0.1), ("0.1-0.2", lambda v: 0.1 <= v < 0.2),
                                      ("0.2-0.3", lambda v: 0.2 <= v < 0.3), (">= 0.3", lambda v: v >= 0.3)]),
    }
    crashes = [r for r in rows if r["end"] == "crash"]
    summary = {"episodes": len(rows), "sr": m["sr"],
               "outcomes": {o: sum(r["end"] == o for r in rows) for o in OUTCOMES},
               "crash_speed_mean": round(float(np.mean([r["end_speed"] for r in crashes])), 2) if crashes else None,
               "success_mean_speed": round(float(np.mean([r["mean_speed"] for r in rows if r["end"] == "success"])),
                                           2) if m["sr"] else None,
               "crash_progress_median": round(float(np.median([r["end_along"] for r in crashes])), 3) if crashes
               else None}
    gen = []
    for name, generator, over in CELLS:
        wcfg = dataclasses.replace(cfg.world, **over)
        cell_worlds = generate_worlds(generator, list(range(5000, 5000 + args.gen_worlds)), wcfg)
        gm, _ = evaluate(policy, bind, cell_worlds, args.episodes, args.seed)
        n, s = gm["episodes"], int(round(gm["sr"] * gm["episodes"]))
        gen.append({"cell": name, "generator": generator, "world": {k: list(v) if isinstance(v, tuple) else v
                                                                     for k, v in over.items()},
                    "episodes": n, "sr": gm["sr"], "sr_95": [round(x, 3) for x in wilson_interval(s, n)],
                    "crash_rate": gm.get("crash_rate"), "timeout_rate": gm.get("timeout_rate")})
        print(f"{name}: SR {gm['sr']:.1%} ({n} episodes)", flush=True)
    machine = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}
    meta = {"policy": args.policy, "averaged": args.averaged, "seed": args.seed, "held_out_world_seeds": seeds,
            "corridor_m": args.corridor, "machine": machine}
    (args.out / "failures.json").write_text(json.dumps({"meta": meta, "summary": summary, "tables": tables,
                                                        "episodes": rows}, indent=1) + "\n")
    (args.out / "generalisation.json").write_text(json.dumps({"meta": meta, "cells": gen}, indent=1) + "\n")
    figure(rows, gen, args.out / "failures.png", f"{args.policy}: {len(rows)} held-out episodes, SR {m['sr']:.1%}")
    print(json.dumps(summary, indent=1))
    for name, t in tables.items():
        print(name, json.dumps(t))


if __name__ == "__main__":
    main()
