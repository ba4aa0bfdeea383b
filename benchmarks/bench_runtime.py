"""Latency per tick of PolicyRuntime.step (encode_depth + build_state + onnxruntime) and print JSON (milliseconds).

    python benchmarks/bench_runtime.py [--ticks 2000] [--warmup 200] [--threads 1] [--width 100 --height 80]

An untrained actor (torch seed 0) at the given camera size is exported with dprl_flight.policy.export (verified on
simulator observations) into a temporary folder; the ticks feed depth images rendered beforehand in the paper's
forest (rendering is the camera's job, not the runtime's, and is not timed). Also reported: the preprocessing alone
(observe) and the onnxruntime call alone (act), and the load average, since a busy machine inflates the tail.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np


def _stats(ns: list[int]) -> dict:
    a = np.asarray(ns, dtype=np.float64) / 1e6
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p90_ms": round(float(np.percentile(a, 90)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4), "max_ms": round(float(a.max()), 4),
            "mean_ms": round(float(a.mean()), 4), "n": len(ns)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    p.add_argument("--width", type=int, default=100)
    p.add_argument("--height", type=int, default=80)
    p.add_argument("--frames", type=int, default=64, help="distinct pre-rendered depth frames cycled through")
    args = p.parse_args(argv)

    import onnxruntime as ort
    import torch

    from dprl_flight.config import load_config
    from dprl_flight.learn.td3 import make_actor
    from dprl_flight.policy.export import export_onnx
    from dprl_flight.policy.runtime import PolicyRuntime
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.world import generate_world

    overrides = [] if (args.width, args.height) == (100, 80) else [
        f"camera.width={args.width}", f"camera.height={args.height}",
        f"camera.capture_width={max(320, args.width)}", f"camera.capture_height={max(240, args.height)}"]
    cfg = load_config(None, overrides)
    torch.manual_seed(0)
    actor = make_actor(cfg)
    rng = np.random.default_rng(0)
    world = generate_world(cfg.world.generator, cfg.train.world_seed, cfg.world)
    frames, states = [], []
    for _ in range(args.frames):
        pos = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(2, 8)])
        yaw = rng.uniform(-np.pi, np.pi)
        frames.append(render_depth(world.cylinders, (*pos, yaw), cfg.camera))
        states.append((pos, rng.uniform(-2, 2, 3), yaw, rng.uniform(-0.3, 0.3), np.array([45.0, 45.0, 5.0])))

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "actor.onnx")
        report = export_onnx(actor, cfg, path, run_id="bench")
        rt = PolicyRuntime(path, threads=args.threads)

        def tick(i):
            s = states[i % len(states)]
            return rt.step(frames[i % len(frames)], *s)

        for i in range(args.warmup):
            tick(i)
        step_ns, obs_ns, act_ns = [], [], []
        clock = time.perf_counter_ns
        for i in range(args.ticks):
            t0 = clock()
            tick(i)
            step_ns.append(clock() - t0)
        for i in range(args.ticks):
            s = states[i % len(states)]
            t0 = clock()
            depth_u8, state = rt.observe(frames[i % len(frames)], *s)
            t1 = clock()
            rt.act(depth_u8, state)
            t2 = clock()
            obs_ns.append(t1 - t0)
            act_ns.append(t2 - t1)

    out = {
        "what": "PolicyRuntime.step latency per tick (encode_depth + build_state + onnxruntime run)",
        "camera": f"{cfg.camera.width}x{cfg.camera.height}", "threads": args.threads, "ticks": args.ticks,
        "step": _stats(step_ns), "observe_only": _stats(obs_ns), "act_only": _stats(act_ns),
        "goal_p99_ms": 1.0, "meets_goal": _stats(step_ns)["p99_ms"] <= 1.0,
        "export": {"max_abs_diff": report["max_abs_diff"], "observations": report["observations"],
                   "bytes": report["bytes"]},
        "onnxruntime": ort.__version__, "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
