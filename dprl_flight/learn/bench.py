"""`dprl-train bench`: TD3 updates/s per critic mode and precision (fp32, bf16 autocast) on a buffer filled from the
simulator, which precision is faster on this machine, what `train.bf16 = "auto"` picks here, and collection speed."""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import torch

from dprl_flight.config import Config
from dprl_flight.learn.buffer import ReplayBuffer
from dprl_flight.learn.collectors import RolloutWorker, training_worlds
from dprl_flight.learn.features import buffer_fields
from dprl_flight.learn.precision import cpu_flags, resolve_precision
from dprl_flight.learn.td3 import TD3, time_updates
from dprl_flight.observation import action_dim

PRECISIONS = {"fp32": False, "bf16": True}


def _cpu_model() -> str | None:
    try:
        for line in open("/proc/cpuinfo", errors="replace"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def machine_record() -> dict:
    """What a timing was measured on: CPU, cores, platform, torch and its kernel path, native bf16 flags."""
    flags = cpu_flags()
    return {"cpu_count": os.cpu_count(), "cpu": _cpu_model(), "platform": platform.platform(),
            "torch": torch.__version__, "aten_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "native_bf16_flags": None if flags is None else sorted(flags & {"amx_bf16", "avx512_bf16"})}


def random_batch(cfg: Config, batch_size: int):
    """A buffer sample of `batch_size` transitions of the random warm-up policy in the training world (4x as many
    collected, seed 0), and the batch steps that took: the fixed batch the learner benchmarks time updates on."""
    buffer = ReplayBuffer(4 * batch_size + 64, cfg.train.num_envs, buffer_fields(cfg), action_dim(cfg))
    steps = (4 * batch_size) // cfg.train.num_envs
    RolloutWorker(cfg, training_worlds(cfg), 0, seed=0).run(steps, random=True).ingest(buffer)
    return buffer.sample(batch_size), steps


def run_bench(cfg: Config, modes: list[str], batch_size: int, updates: int,
              precisions: tuple[str, ...] = ("fp32", "bf16")) -> dict:
    """updates_per_s[mode][precision]; with both precisions also `faster` (per mode) and `bf16_vs_fp32` (bf16
    updates/s over fp32's). Both precisions time the same networks (same seed) on the same batch."""
    unknown = [p for p in precisions if p not in PRECISIONS]
    if unknown or not precisions:
        raise ValueError(f"precisions: {unknown or precisions} (choices: {', '.join(PRECISIONS)})")
    auto = resolve_precision("auto", cfg.train.device)
    result = {"batch_size": batch_size, "precisions": list(precisions), "torch_threads": torch.get_num_threads(),
              "image": f"{cfg.camera.width}x{cfg.camera.height}", "machine": machine_record(),
              "auto": auto.record(), "updates_per_s": {}}
    for mode in modes:
        c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, privileged=mode, batch_size=batch_size))
        t0 = time.perf_counter()
        batch, steps = random_batch(c, batch_size)
        collect_s = time.perf_counter() - t0
        result["updates_per_s"][mode] = {}
        for name in precisions:
            torch.manual_seed(0)
            agent = TD3(dataclasses.replace(c, train=dataclasses.replace(c.train, bf16=PRECISIONS[name])),
                        c.train.device)
            result["updates_per_s"][mode][name] = round(time_updates(agent, batch, n=updates), 2)
        result.setdefault("collection_env_steps_per_s_inline_random", round(steps * c.train.num_envs / collect_s))
    if len(precisions) == 2:
        ups = result["updates_per_s"]
        result["faster"] = {m: max(precisions, key=lambda p: ups[m][p]) for m in modes}
        result["bf16_vs_fp32"] = {m: round(ups[m]["bf16"] / ups[m]["fp32"], 2) for m in modes}
        winners = set(result["faster"].values())
        result["verdict"] = (f"{winners.pop()} faster in every mode" if len(winners) == 1 else "mixed: see faster") + \
            f"; train.bf16 = \"auto\" picks {auto.describe()}"
    return result
