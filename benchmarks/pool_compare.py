"""Pool a `dprl-eval compare` report over seeds: each method's SR per seed and on the mean, and its paired
difference from the first method, seed i against seed i on the same episodes.

    python benchmarks/pool_compare.py docs/results/cnn/table3 DPRL-CNN=DPRL-CNN-s0,DPRL-CNN-s1 \
        TD3-CNN=TD3-CNN-s0,TD3-CNN-s1 [--json out.json]

Every name is a policy of the report (its <name>-train.json and <name>-random.json); every method lists the same
number of seeds, in the same order. The pooled interval is over the (seed, episode) pairs: it holds the episodes'
noise, not the spread between seeds, which the per-seed figures show.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dprl_flight.eval.evaluate import EvalError, paired_sr_difference

# the file-name tags dprl_flight/cli/eval.py's compare gives its two world sets
SETS = {"train": "training world", "random": "random worlds"}


def _episodes(path: Path, seed: int) -> list[dict]:
    """A report's episodes, their world keyed by the seed too, so that seeds pool without pairing across them."""
    if not path.is_file():
        sys.exit(f"pool_compare: {path}: no such report (a policy name of the compare run?)")
    return [{**e, "world": (seed, e["world"])} for e in json.loads(path.read_text())["episodes"]]


def pool(report: Path, methods: dict[str, list[str]]) -> dict:
    seeds = {len(v) for v in methods.values()}
    if len(seeds) != 1:
        sys.exit(f"pool_compare: the methods list different numbers of seeds: {methods}")
    first = next(iter(methods))
    out = {}
    for tag, label in SETS.items():
        runs = {m: [_episodes(report / f"{n}-{tag}.json", i) for i, n in enumerate(names)]
                for m, names in methods.items()}
        rows = {}
        for m, per_seed in runs.items():
            sr = [sum(e["end"] == "success" for e in eps) / len(eps) for eps in per_seed]
            row = {"sr_per_seed": sr, "sr_mean": sum(sr) / len(sr)}
            if m != first:
                try:
                    d = paired_sr_difference(sum(runs[first], []), sum(per_seed, []))
                except EvalError as e:
                    sys.exit(f"pool_compare: {label}: {m} against {first}: {e}")
                row[f"minus_{first}"] = {"pairs": d["episodes"], "difference": d["difference"],
                                         "difference_95": d["difference_95"]}
            rows[m] = row
        out[label] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("report", type=Path, help="a dprl-eval compare --out folder")
    p.add_argument("methods", nargs="+", help="METHOD=NAME,NAME,... (policy names of the report, one per seed)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args(argv)
    methods = {}
    for spec in args.methods:
        method, sep, names = spec.partition("=")
        if not sep or not names:
            sys.exit(f"pool_compare: {spec!r}: expected METHOD=NAME,NAME,...")
        methods[method] = names.split(",")
    out = pool(args.report, methods)
    first = next(iter(methods))
    for label, rows in out.items():
        for m, r in rows.items():
            seeds = " / ".join(f"{100 * s:.0f}" for s in r["sr_per_seed"])
            line = f"{label}: {m}: SR {100 * r['sr_mean']:.1f} % (seeds {seeds})"
            if f"minus_{first}" in r:
                d = r[f"minus_{first}"]
                line += (f", {m} - {first}: {100 * d['difference']:+.1f} points "
                         f"[{100 * d['difference_95'][0]:+.1f}, {100 * d['difference_95'][1]:+.1f}] "
                         f"over {d['pairs']} pairs")
            print(line)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
