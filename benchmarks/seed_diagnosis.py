"""Why one `fast` seed learns and another does not: the learner's state in each run's checkpoint (issue 18).

For each run, its checkpoint's actor flies its own training worlds with the training's exploration noise (fresh
data, none of it in the run's buffer), and on that data the script measures what TD3's failure modes would show:

* the critic's TD error (the training loss, on data it was not fitted on) and its mean Q;
* per action dimension: mean and spread of the actor's command, the fraction saturated (|tanh| > 0.99), the mean
  |pre-tanh| value, the critic's dQ/da at the actor's action (signed and absolute), and what reaches the actor's
  last layer, |dQ/da| * (1 - tanh^2): a saturated dimension gets no gradient however much the critic disagrees;
* where it flies against where its camera looks: the fraction of steps (at over 0.5 m/s) whose horizontal flight
  direction lies outside the camera's field of view, and the fraction flown backwards (over 90 deg off the heading);
  the mean |yaw deviation| from the goal bearing (as the state holds it: saturating at 90 deg);
* the actor's BatchNorm gap: |pi(s)| in training mode (batch statistics, what the actor step optimises) against
  eval mode (running statistics, what acts), on the normalised scale.

    PYTHONPATH=. .venv/bin/python benchmarks/seed_diagnosis.py runs/fast-now/seed{0,1,2,3,4,5} \
        --out docs/results/seed_diagnosis.json

Prints one table per metric (a row per run) and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dprl_flight.config import Config, from_dict
from dprl_flight.learn.bench import machine_record
from dprl_flight.learn.buffer import ReplayBuffer
from dprl_flight.learn.collectors import make_collector
from dprl_flight.learn.features import buffer_fields
from dprl_flight.learn.td3 import TD3
from dprl_flight.learn.trainer import load_checkpoint
from dprl_flight.observation import action_dim

PER_DIM = ("action_mean", "action_std", "saturated", "pre_tanh_abs", "dq_da", "dq_da_abs", "actor_signal")


def flight_direction(state: np.ndarray, vxy_max: float, hfov_deg: float, min_speed: float = 0.5) -> dict:
    """From 8-dim heading-frame states (N, 8): the fraction of those flying faster than `min_speed` (m/s) whose
    horizontal flight direction lies outside the camera's horizontal field of view, the fraction flown backwards
    (over 90 deg off the heading), and the mean |yaw deviation| from the goal bearing in degrees (as the state
    holds it, saturating at 90)."""
    v = state[:, 3:5] * vxy_max  # both horizontal axes are divided by vxy_max: the angle is the flight direction's
    off = np.abs(np.arctan2(v[:, 1], v[:, 0]))[np.linalg.norm(v, axis=1) > min_speed]
    return {"outside_view": float((off > np.radians(hfov_deg / 2)).mean()) if off.size else 0.0,
            "backwards": float((off > np.pi / 2).mean()) if off.size else 0.0,
            "yaw_deviation_deg": float(np.degrees(np.abs(state[:, 6]) * np.pi / 2).mean())}


def fresh_buffer(agent: TD3, cfg, steps: int, seed: int) -> ReplayBuffer:
    """`steps` steps of every training env, acted by the agent's actor with the training's exploration noise."""
    t = cfg.train
    buffer = ReplayBuffer(t.num_envs * (steps + 64), t.num_envs, buffer_fields(cfg), action_dim(cfg), seed=seed)
    collector = make_collector(cfg, buffer, seed=seed)
    try:
        for _ in range(steps):
            collector.collect(agent, True)
    finally:
        collector.close()
    return buffer


def diagnose(run: Path, steps: int, batches: int, batch_size: int, seed: int) -> dict:
    state = load_checkpoint(run / "checkpoint.pt")
    cfg = from_dict(Config, state["config"]).validate()
    cfg.train.collector = "inline"
    if cfg.observation.state_layout != "paper8" or cfg.dynamics.action_frame != "heading":
        raise SystemExit(f"{run}: the flight-direction figures read the 8-dim heading-frame state; this run has "
                         f"{cfg.observation.state_layout!r} in the {cfg.dynamics.action_frame!r} frame")
    torch.manual_seed(seed)
    agent = TD3(cfg)
    agent.load_state_dict(state["agent"])
    buffer = fresh_buffer(agent, cfg, steps, seed)
    t = cfg.train
    fields = agent.critic_fields
    scalars = ("td_error", "q", "bn_gap", "outside_view", "backwards", "yaw_deviation_deg")
    rows: dict[str, list] = {k: [] for k in (*scalars, *PER_DIM)}
    for _ in range(batches):
        b = buffer.sample(batch_size, t.n_step, t.gamma)
        figures = flight_direction(b.obs.get("clean_state", b.obs["state"]), cfg.dynamics.vxy_max,
                                   cfg.camera.hfov_deg)
        for k, v in figures.items():
            rows[k].append(v)
        with torch.no_grad():
            loss, q1, obs = agent.critic_loss(b)  # the training's own loss, on data it was not fitted on
            rows["td_error"].append(loss.item())
            rows["q"].append(q1.mean().item())
            agent.actor.train()
            a_train = agent.actor.normalized(obs["depth"], obs["state"])
            agent.actor.eval()
            pre = agent.actor.preactivation(obs["depth"], obs["state"])
        a = torch.tanh(pre).requires_grad_(True)
        dq = torch.autograd.grad(agent.critic.q1({k: obs[k] for k in fields}, a).sum(), a)[0]
        a = a.detach()
        rows["bn_gap"].append((a_train - a).abs().mean().item())
        for name, v in (("action_mean", a.mean(0)), ("action_std", a.std(0)), ("saturated", (a.abs() > 0.99).float()
                        .mean(0)), ("pre_tanh_abs", pre.abs().mean(0)), ("dq_da", dq.mean(0)),
                        ("dq_da_abs", dq.abs().mean(0)), ("actor_signal", (dq.abs() * (1 - a ** 2)).mean(0))):
            rows[name].append(v.tolist())
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    final = summary.get("final_eval") or {}
    return {"run": str(run), "env_steps": state["counters"]["env_steps"],
            "heldout_sr": final.get("heldout_sr"), "ema_heldout_sr": final.get("ema_heldout_sr"),
            **{k: float(np.mean(v)) for k, v in rows.items() if k not in PER_DIM},
            **{k: np.mean(v, axis=0).round(4).tolist() for k, v in rows.items() if k in PER_DIM}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders (each with checkpoint.pt)")
    p.add_argument("--steps", type=int, default=300, help="steps of every env to collect per run")
    p.add_argument("--batches", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--seed", type=int, default=12345, help="env and sampling seed (not the run's)")
    p.add_argument("--out", type=Path, help="JSON file to write")
    args = p.parse_args()
    torch.set_num_threads(1)
    results = [diagnose(r, args.steps, args.batches, args.batch_size, args.seed) for r in args.runs]
    names = [Path(r["run"]).name for r in results]
    width = max(map(len, names))
    for r, n in zip(results, names):
        print(f"{n:>{width}}  held-out {r['heldout_sr']} / averaged {r['ema_heldout_sr']}  TD error {r['td_error']:.2f}"
              f"  Q {r['q']:.1f}  BatchNorm gap {r['bn_gap']:.3f}  outside the view {r['outside_view']:.2f}"
              f"  backwards {r['backwards']:.2f}  |yaw deviation| {r['yaw_deviation_deg']:.0f} deg")
    for k in PER_DIM:
        print(f"\n{k} (per action dimension)")
        for r, n in zip(results, names):
            print(f"{n:>{width}}  " + "  ".join(f"{x:+8.3f}" for x in r[k]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": machine_record(), "steps": args.steps, "batches": args.batches,
                                        "batch_size": args.batch_size, "runs": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
