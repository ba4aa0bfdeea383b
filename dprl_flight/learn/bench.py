"""`dprl-train bench`: TD3 updates/s per critic mode on a buffer filled from the simulator, and collection speed."""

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
from dprl_flight.learn.td3 import TD3, time_updates
from dprl_flight.observation import action_dim


def run_bench(cfg: Config, modes: list[str], batch_size: int, updates: int, bf16: bool = True) -> dict:
    result = {"batch_size": batch_size, "bf16": bf16, "torch_threads": torch.get_num_threads(),
              "image": f"{cfg.camera.width}x{cfg.camera.height}",
              "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "torch": torch.__version__},
              "updates_per_s": {}}
    for mode in modes:
        c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, privileged=mode, bf16=bf16,
                                                               batch_size=batch_size))
        buffer = ReplayBuffer(4 * batch_size + 64, c.train.num_envs, buffer_fields(c), action_dim(c))
        worker = RolloutWorker(c, training_worlds(c), 0, seed=0)
        t0 = time.perf_counter()
        steps = (4 * batch_size) // c.train.num_envs
        worker.run(steps, random=True).ingest(buffer)
        collect_s = time.perf_counter() - t0
        agent = TD3(c)
        result["updates_per_s"][mode] = round(time_updates(agent, buffer.sample(batch_size), n=updates), 2)
        result.setdefault("collection_env_steps_per_s_inline_random", round(steps * c.train.num_envs / collect_s))
    return result
