"""Is the averaged actor (train.actor_ema) poor because of its BatchNorm statistics? Flies, on a run's held-out
worlds, the actor, the averaged actor as saved, and the averaged actor with its statistics re-estimated on
observations of the training layout (flown by the actor; never the held-out test worlds). "As saved" is the online
actor's statistics, copied at each soft update, for runs before the trainer re-estimated them itself (on a sample of
the replay buffer before each evaluation, train.actor_ema_refit); for later runs it is that re-estimate.

    python benchmarks/ema_batchnorm_refit.py runs/fast-ema/seed0/checkpoint.pt [...] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import copy
import json
import sys
from pathlib import Path

import numba
import numpy as np
import torch

from dprl_flight.config import Config, from_dict
from dprl_flight.eval.metrics import evaluate_policy
from dprl_flight.learn.td3 import TD3, policy_actions, refit_batchnorm
from dprl_flight.learn.trainer import CheckpointError, eval_config, eval_seed, eval_worlds, load_checkpoint


def measure(path: str, episodes: int) -> dict:
    state = load_checkpoint(Path(path))
    cfg = from_dict(Config, state["config"]).validate()
    if not cfg.train.actor_ema:
        raise CheckpointError(f"{path}: this run has no averaged actor (train.actor_ema = 0)")
    agent = TD3(cfg)
    agent.load_state_dict(state["agent"])
    # the refit flies the training layout, also for a run that did not evaluate it
    with_train_world = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, eval_train_world=True))
    ev, worlds = eval_config(cfg), eval_worlds(with_train_world)
    seen = []

    def flown_by_the_actor(obs, priv):
        seen.append((obs["depth"].copy(), obs["state"].copy()))
        return policy_actions(agent.actor, obs["depth"], obs["state"], agent.scale)

    evaluate_policy(flown_by_the_actor, ev, worlds["train"], 10, seed=eval_seed(cfg) + 1)
    depth, vec = np.concatenate([d for d, _ in seen]), np.concatenate([s for _, s in seen])
    actors = {"actor": agent.actor, "averaged": agent.actor_ema,
              "averaged_refit": refit_batchnorm(copy.deepcopy(agent.actor_ema), depth, vec)}
    out = {"refit_observations": len(depth)}
    for name, net in actors.items():
        m = evaluate_policy(lambda o, p, net=net: policy_actions(net, o["depth"], o["state"], agent.scale), ev,
                            worlds["heldout"], episodes, seed=eval_seed(cfg))
        out[f"{name}_heldout_sr"] = m["sr"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per held-out world (default 10)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    numba.set_num_threads(1)  # as the trainer: numba's and torch's thread pools fight over 2 cores otherwise
    results = {}
    for path in args.checkpoints:
        try:
            results[path] = measure(path, args.episodes)
        except CheckpointError as exc:
            print(f"ema_batchnorm_refit: {exc}", file=sys.stderr)
            return 2
        print(path, results[path], flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
