"""TD3 updates/s with the networks' weights in NCHW against channels_last, fp32 and bf16 autocast, as JSON.

    python benchmarks/memory_format_ab.py [--preset fast] [--modes compact clean] [--threads 2] [--updates 40]
                                          [--rounds 4] [--out FILE]

One process, one buffer sample, the same seed for every variant; the variants are timed in turn, `--rounds` times,
and each one's best round is reported (a busy machine slows all of them alike, and the best round is the least
disturbed). To see another kernel path on the same CPU, run it under ATEN_CPU_CAPABILITY=avx2 and
ONEDNN_MAX_CPU_ISA=AVX2 (the convolutions and pools are oneDNN's). The networks build in channels_last
(dprl_flight.learn.networks.DepthEncoder); the NCHW variant converts them back.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import torch

from dprl_flight.config import load_config
from dprl_flight.learn.bench import machine_record, random_batch
from dprl_flight.learn.presets import preset_overrides
from dprl_flight.learn.td3 import TD3

FORMATS = {"nchw": torch.contiguous_format, "channels_last": torch.channels_last}


def _agents(cfg, mode: str) -> dict[str, TD3]:
    agents = {}
    for bf16 in (False, True):
        c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, privileged=mode, bf16=bf16))
        for name, fmt in FORMATS.items():
            torch.manual_seed(0)
            agent = TD3(c, "cpu")
            for net in (agent.actor, agent.critic, agent.actor_target, agent.critic_target):
                net.to(memory_format=fmt)
            agents[f"{'bf16' if bf16 else 'fp32'}_{name}"] = agent
    return agents


def run(preset: str, modes: list[str], updates: int, rounds: int) -> dict:
    cfg = load_config(None, [], base_overrides=preset_overrides(preset))
    bs = cfg.train.batch_size
    out = {"preset": preset, "batch_size": bs, "torch_threads": torch.get_num_threads(),
           "image": f"{cfg.camera.width}x{cfg.camera.height}", "machine": machine_record(),
           "env": {k: os.environ[k] for k in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA") if k in os.environ},
           "updates_per_s": {}, "channels_last_vs_nchw": {}}
    for mode in modes:
        batch, _ = random_batch(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, privileged=mode)), bs)
        agents = _agents(cfg, mode)
        best = dict.fromkeys(agents, 0.0)
        for _ in range(rounds):
            for name, agent in agents.items():
                for _ in range(3):
                    agent.update(batch)
                t0 = time.perf_counter()
                for _ in range(updates):
                    agent.update(batch)
                best[name] = max(best[name], updates / (time.perf_counter() - t0))
        out["updates_per_s"][mode] = {k: round(v, 2) for k, v in best.items()}
        out["channels_last_vs_nchw"][mode] = {p: round(best[f"{p}_channels_last"] / best[f"{p}_nchw"], 2)
                                              for p in ("fp32", "bf16")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--modes", nargs="+", default=["compact", "clean"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--updates", type=int, default=40, help="timed updates per variant and round")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = run(args.preset, args.modes, args.updates, args.rounds)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
