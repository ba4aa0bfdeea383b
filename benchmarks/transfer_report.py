"""The sim-to-real transfer report: the same trained actors on the same worlds, goals and seeds in three settings.

    .venv/bin/python benchmarks/transfer_report.py fast=runs/transfer/fast/checkpoint.pt \
        fast-real=runs/transfer/fast-real/checkpoint.pt --averaged --worlds 20 --episodes 10 \
        --out docs/results/transfer

Settings (only what the setting names changes; the actor's image, state and action contract stay as trained):
  a  light model (the fitted defaults, no attitude), level camera, the paper's depth noise
  a+ light model with its tilt model, body-fixed camera, the paper's depth noise (the cheap stand-in for b)
  b  JSBSim F450 under the project's cascaded controller, body-fixed camera, the paper's depth noise
  c  JSBSim F450, body-fixed camera, a stereo depth sensor: the trained camera's own stereo parameters (a camera
     preset's, e.g. the D435's), else OAK-D Pro W parameters on the paper camera's geometry (learn/presets.py
     STEREO_ON_PAPER_CAMERA)
Worlds: the paper generator's held-out layouts (the trainer's: seeds world_seed + 1000 + i), `--episodes` per world,
one evaluation seed for every actor and setting, so that episode (world, k) has the same goal everywhere. Per setting:
SR and crash rate with 95 % Wilson intervals, ASSE, clearance of the successes (mean, 95 % interval), and the paired
SR difference to setting a (95 % interval over the paired episodes). Writes OUT/transfer.{json,md,png}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from dprl_flight.config import Config, DynamicsConfig, load_config  # noqa: E402
from dprl_flight.eval.metrics import evaluate_policy, paired_difference, wilson_interval  # noqa: E402
from dprl_flight.learn.presets import STEREO_ON_PAPER_CAMERA  # noqa: E402
from dprl_flight.learn.td3 import ActionScale, policy_actions  # noqa: E402
from dprl_flight.learn.trainer import CheckpointError, eval_config  # noqa: E402
from dprl_flight.policy.export import actor_from_checkpoint  # noqa: E402
from dprl_flight.sim.world import generate_worlds  # noqa: E402

SETTINGS = {
    "a": "light, level camera, paper noise",
    "a+": "light with its tilt model, body-fixed camera, paper noise",
    "b": "JSBSim F450, body-fixed camera, paper noise",
    "c": "JSBSim F450, body-fixed camera, stereo sensor",
}
# the fields of the action contract a setting keeps from the trained config
CONTRACT = ("dt", "vxy_max", "vz_max", "yaw_rate_max", "action_frame", "action_space")


def setting_config(trained: Config, setting: str) -> Config:
    """The trained config (its camera geometry, noise levels, observation and action contract) in `setting`."""
    cfg = eval_config(trained)
    dyn = DynamicsConfig(**{k: getattr(cfg.dynamics, k) for k in CONTRACT})
    cam = dataclasses.replace(cfg.camera, mount="level", mount_pitch_deg=0.0)
    noise = dataclasses.replace(cfg.noise, model="paper")
    if setting == "a+":
        dyn = dataclasses.replace(dyn, attitude_model=True)
        cam = dataclasses.replace(cam, mount="body")
    if setting in ("b", "c"):
        dyn = dataclasses.replace(dyn, backend="jsbsim")
        cam = dataclasses.replace(cam, mount="body")
    if setting == "c":
        if cam.stereo_baseline <= 0:  # a camera trained without a stereo model of its own: the OAK-D Pro W one
            stereo = load_config(None, STEREO_ON_PAPER_CAMERA).camera
            cam = dataclasses.replace(cam, **{k: getattr(stereo, k) for k in (
                "stereo_baseline", "disparity_sigma", "disparity_step", "max_disparity")})
        noise = dataclasses.replace(noise, model="stereo")
    return dataclasses.replace(cfg, dynamics=dyn, camera=cam, noise=noise).validate()


def interval_of_mean(x) -> list[float]:
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return [float("nan"), float("nan")]
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))
    return [float(x.mean() - half), float(x.mean() + half)]


def measure(name: str, path: Path, averaged: bool, n_worlds: int, episodes: int, seed: int) -> dict:
    actor, trained, run_id = actor_from_checkpoint(path, averaged=averaged)
    scale = ActionScale(trained)
    policy = lambda obs, priv: policy_actions(actor, obs["depth"], obs["state"], scale)  # noqa: E731
    worlds = generate_worlds(trained.train.world_generator,
                             [trained.train.world_seed + 1000 + i for i in range(n_worlds)], trained.world)
    out = {"checkpoint": str(path), "averaged": averaged, "run_id": run_id, "settings": {}}
    per = {}
    for key in SETTINGS:
        t0 = time.perf_counter()
        # one drone per world, each flying its episodes in a row: the protocol the committed report was made with
        m = evaluate_policy(policy, setting_config(trained, key), worlds, episodes, seed=seed, keep_episodes=True,
                            batch=len(worlds))
        eps = sorted(m.pop("per_episode"), key=lambda e: (e["world"], e["k"]))
        per[key] = eps
        n = len(eps)
        wins = sum(e["end"] == "success" for e in eps)
        crashes = sum(e["end"] == "crash" for e in eps)
        row = {"episodes": n, "sr": wins / n, "sr_95": list(wilson_interval(wins, n)),
               "crash_rate": crashes / n, "crash_95": list(wilson_interval(crashes, n)),
               "out_of_area_rate": m["out_of_area_rate"], "timeout_rate": m["timeout_rate"], "asse": m["asse"],
               "aer": m["aer"], "clearance": m["clearance"],
               "clearance_95": interval_of_mean([e["closest"] for e in eps if e["end"] == "success"]),
               "wall_s": round(time.perf_counter() - t0, 1)}
        if key != "a":
            a_ok = [float(e["end"] == "success") for e in per["a"]]
            ok = [float(e["end"] == "success") for e in eps]
            assert [(e["world"], e["k"]) for e in eps] == [(e["world"], e["k"]) for e in per["a"]]
            d, lo, hi = paired_difference(a_ok, ok)
            row["sr_minus_a"] = d
            row["sr_minus_a_95"] = [lo, hi]
        out["settings"][key] = row
        print(f"{name} {key} ({SETTINGS[key]}): SR {row['sr']:.1%} [{row['sr_95'][0]:.1%}, {row['sr_95'][1]:.1%}], "
              f"crash {row['crash_rate']:.1%}, ASSE {row['asse']:.0f}, clearance {row['clearance']:.2f} m, "
              f"{row['wall_s']} s", flush=True)
    out["per_episode_end"] = {k: [e["end"] for e in v] for k, v in per.items()}
    return out


def markdown(results: dict, args) -> str:
    lines = [f"Held-out paper-generator worlds: {args.worlds} x {args.episodes} episodes per actor and setting, "
             f"evaluation seed {args.seed}; {'averaged actors' if args.averaged else 'actors'}. Intervals: 95 %.", "",
             "| actor | setting | SR | SR - SR(a), paired | crash rate | ASSE | clearance (m) |",
             "|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        for key, row in res["settings"].items():
            diff = (f"{100 * row['sr_minus_a']:+.1f} [{100 * row['sr_minus_a_95'][0]:+.1f}, "
                    f"{100 * row['sr_minus_a_95'][1]:+.1f}] points" if "sr_minus_a" in row else "")
            lines.append(f"| {name} | ({key}) {SETTINGS[key]} | {row['sr']:.1%} [{row['sr_95'][0]:.1%}, "
                         f"{row['sr_95'][1]:.1%}] | {diff} | {row['crash_rate']:.1%} [{row['crash_95'][0]:.1%}, "
                         f"{row['crash_95'][1]:.1%}] | {row['asse']:.0f} | {row['clearance']:.2f} "
                         f"[{row['clearance_95'][0]:.2f}, {row['clearance_95'][1]:.2f}] |")
    return "\n".join(lines) + "\n"


def figure(results: dict, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    keys = list(SETTINGS)
    width = 0.8 / max(1, len(results))
    for j, (name, res) in enumerate(results.items()):
        x = np.arange(len(keys)) + (j - (len(results) - 1) / 2) * width
        for ax, field in zip(axes, ("sr", "crash_rate")):
            ci = "sr_95" if field == "sr" else "crash_95"
            v = np.array([res["settings"][k][field] for k in keys]) * 100
            lo = v - np.array([res["settings"][k][ci][0] for k in keys]) * 100
            hi = np.array([res["settings"][k][ci][1] for k in keys]) * 100 - v
            ax.bar(x, v, width, yerr=[lo, hi], capsize=3, label=name)
    for ax, title in zip(axes, ("success rate (%), 95 % Wilson", "crash rate (%), 95 % Wilson")):
        ax.set_xticks(np.arange(len(keys)), [f"({k}) {SETTINGS[k]}".replace(", ", ",\n") for k in keys], fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("actors", nargs="+", help="NAME=CHECKPOINT")
    p.add_argument("--averaged", action="store_true", help="the checkpoints' averaged actors")
    p.add_argument("--worlds", type=int, default=20, help="held-out worlds (default 20)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per world (default 10)")
    p.add_argument("--seed", type=int, default=12345, help="evaluation seed, the same for every actor and setting")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.worlds < 1 or args.episodes < 1:
        p.error("--worlds and --episodes must be at least 1")
    torch.set_num_threads(1)
    results = {}
    for spec in args.actors:
        name, sep, path = spec.partition("=")
        if not sep:
            p.error(f"{spec!r}: give NAME=CHECKPOINT")
        try:
            results[name] = measure(name, Path(path), args.averaged, args.worlds, args.episodes, args.seed)
        except CheckpointError as exc:
            print(f"transfer_report: {exc}", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"worlds": args.worlds, "episodes_per_world": args.episodes, "seed": args.seed, "averaged": args.averaged,
            "settings": SETTINGS, "command": "python benchmarks/transfer_report.py " + " ".join(argv or sys.argv[1:])}
    (args.out / "transfer.json").write_text(json.dumps({"meta": meta, "actors": results}, indent=1) + "\n")
    (args.out / "transfer.md").write_text(markdown(results, args))
    figure(results, args.out / "transfer.png")
    print(f"wrote {args.out}/transfer.{{json,md,png}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
