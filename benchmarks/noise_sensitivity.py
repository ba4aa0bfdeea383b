"""How a trained actor's held-out success depends on the depth noise it sees: the training noise, each stage removed,
clean depth, heavier noise. A policy that only works under the exact training noise will not survive a real camera.

    python benchmarks/noise_sensitivity.py runs/fast/seed0/best.pt [...] [--episodes 10] [--json out.json]

Each checkpoint is flown on its run's held-out worlds (`episodes` per world, the trainer's evaluation seed), once per
noise variant; the self-state noise stays as trained. Prints one line per checkpoint and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import torch

from dprl_flight.eval.metrics import evaluate_policy
from dprl_flight.learn.td3 import ActionScale, policy_actions
from dprl_flight.learn.trainer import CheckpointError, eval_seed, eval_worlds
from dprl_flight.policy.export import actor_from_checkpoint


def variants(noise) -> dict:
    """The depth-noise variants, by name, as replacements of the trained NoiseConfig, each at a fixed level
    (a run trained with noise randomisation is measured at its configured noise without the randomisation)."""
    r = dataclasses.replace
    noise = noise.fixed()
    return {
        "training noise": noise,
        "no salt-and-pepper": r(noise, salt_pepper=False),
        "no gaussian": r(noise, gaussian=False),
        "no motion blur": r(noise, motion_blur=False),
        "clean depth": r(noise, salt_pepper=False, gaussian=False, motion_blur=False),
        "gaussian sigma x2": r(noise, gaussian_sigma=2 * noise.gaussian_sigma),
        "salt-and-pepper p x2": r(noise, salt_pepper_p=2 * noise.salt_pepper_p),
    }


def measure(path: Path, episodes: int) -> dict:
    actor, cfg, run_id = actor_from_checkpoint(path)
    scale = ActionScale(cfg)
    worlds = eval_worlds(cfg)["heldout"]
    policy = lambda obs, priv: policy_actions(actor, obs["depth"], obs["state"], scale)
    out = {}
    for name, noise in variants(cfg.noise).items():
        m = evaluate_policy(policy, dataclasses.replace(cfg, noise=noise), worlds, episodes, seed=eval_seed(cfg))
        out[name] = {k: round(m[k], 3) for k in ("sr", "crash_rate", "clearance", "asse")}
    return {"checkpoint": str(path), "run_id": run_id, "episodes": episodes * len(worlds), "variants": out}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=10, help="episodes per held-out world (default 10)")
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    torch.set_num_threads(1)
    results = []
    for path in args.checkpoints:
        try:
            res = measure(path, args.episodes)
        except CheckpointError as exc:
            print(f"noise_sensitivity: {exc}", file=sys.stderr)
            return 2
        results.append(res)
        print(f"{path}: " + " | ".join(f"{k} {v['sr']:.0%}" for k, v in res["variants"].items()), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
