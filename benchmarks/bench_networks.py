"""Time the paper's networks on this CPU and print JSON (milliseconds per call, batch 128 unless stated).

    python benchmarks/bench_networks.py [--threads 2] [--iters 30] [--warmup 10] [--no-compile] [--compile-timeout 60]

Figures: actor forward (fp32, channels_last, bf16 autocast), actor forward+backward (fp32, bf16), TwinCritic
forward+backward for every mode (fp32, bf16), actor inference batch 1 (torch; onnxruntime 1 thread if installed),
and torch.compile of the actor (run in a child process with a time limit, since inductor may need minutes or a
working C++ toolchain; its compile time, speed or error is reported).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import torch

from dprl_flight.learn.networks import CRITIC_INPUTS, Actor, TwinCritic

ACTION_HIGH = (3.0, 3.0, 2.0, 0.3)
H, W, STATE_DIM, PRIV_DIM, BATCH = 80, 100, 8, 103, 128


def _time(fn, warmup: int, iters: int) -> dict:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": round(statistics.median(ts), 3), "mean_ms": round(statistics.fmean(ts), 3),
            "min_ms": round(min(ts), 3)}


def _inputs(n: int, channels_last: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    d = {
        "depth": torch.rand(n, 1, H, W, generator=g),
        "state": torch.rand(n, STATE_DIM, generator=g) * 2 - 1,
        "clean_depth": torch.rand(n, 1, H, W, generator=g),
        "clean_state": torch.rand(n, STATE_DIM, generator=g) * 2 - 1,
        "priv": torch.rand(n, PRIV_DIM, generator=g),
    }
    if channels_last:
        for k in ("depth", "clean_depth"):
            d[k] = d[k].contiguous(memory_format=torch.channels_last)
    return d


def _autocast(bf16: bool):
    return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def bench_actor(warmup: int, iters: int) -> dict:
    out = {}
    # the learner's forward passes run in train mode (BatchNorm batch stats); the networks build in channels_last,
    # so the NCHW figures convert a copy back
    actor = Actor(ACTION_HIGH).train().to(memory_format=torch.contiguous_format)
    x = _inputs(BATCH)
    xc = _inputs(BATCH, channels_last=True)
    actor_cl = Actor(ACTION_HIGH).train()

    def fwd(m, inp, bf16):
        def f():
            with torch.no_grad(), _autocast(bf16):
                m(inp["depth"], inp["state"])
        return f

    out["actor_forward_b128_fp32"] = _time(fwd(actor, x, False), warmup, iters)
    out["actor_forward_b128_channels_last_fp32"] = _time(fwd(actor_cl, xc, False), warmup, iters)
    out["actor_forward_b128_bf16"] = _time(fwd(actor, x, True), warmup, iters)
    out["actor_forward_b128_channels_last_bf16"] = _time(fwd(actor_cl, xc, True), warmup, iters)

    def fwd_bwd(m, inp, bf16):
        def f():
            m.zero_grad(set_to_none=True)
            with _autocast(bf16):
                loss = m.normalized(inp["depth"], inp["state"]).float().square().mean()
            loss.backward()
        return f

    out["actor_forward_backward_b128_fp32"] = _time(fwd_bwd(actor, x, False), warmup, iters)
    out["actor_forward_backward_b128_bf16"] = _time(fwd_bwd(actor, x, True), warmup, iters)
    out["actor_forward_backward_b128_channels_last_bf16"] = _time(fwd_bwd(actor_cl, xc, True), warmup, iters)

    actor.eval()
    x1 = _inputs(1)
    with torch.inference_mode():
        out["actor_inference_b1_torch_fp32"] = _time(lambda: actor(x1["depth"], x1["state"]), warmup * 5, iters * 5)
    out["actor_inference_b1_onnxruntime_1thread"] = _bench_ort(actor, x1, warmup * 5, iters * 5)
    return out


def _bench_ort(actor: Actor, x1: dict, warmup: int, iters: int):
    try:
        import onnxruntime as ort
    except ImportError as e:
        return {"error": repr(e)}
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        path = os.path.join(tmp, "actor.onnx")
        # dynamo=False: the default torch.export-based exporter needs the `onnxscript` package.
        torch.onnx.export(actor, (x1["depth"], x1["state"]), path, opset_version=17, dynamo=False,
                          input_names=["depth", "state"], output_names=["action"],
                          dynamic_axes={"depth": {0: "batch"}, "state": {0: "batch"}, "action": {0: "batch"}})
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    feed = {"depth": x1["depth"].numpy(), "state": x1["state"].numpy()}
    return _time(lambda: sess.run(["action"], feed), warmup, iters)


def bench_critics(warmup: int, iters: int) -> dict:
    out = {}
    x = _inputs(BATCH)
    a = torch.rand(BATCH, 4) * 2 - 1
    cases = [(m, False) for m in CRITIC_INPUTS] + [("clean", True), ("clean+noisy", True)]
    for mode, shared in cases:
        critic = TwinCritic(mode, priv_dim=PRIV_DIM, shared_encoder=shared).train()
        target = torch.zeros(BATCH, 1)

        def f(bf16, critic=critic):
            critic.zero_grad(set_to_none=True)
            with _autocast(bf16):
                q1, q2 = critic(x, a)
                loss = (q1.float() - target).square().mean() + (q2.float() - target).square().mean()
            loss.backward()

        tag = f"critic_{mode}{'_shared' if shared else ''}_forward_backward_b128"
        out[tag + "_fp32"] = _time(lambda: f(False), warmup, iters)
        out[tag + "_bf16"] = _time(lambda: f(True), warmup, iters)
    return out


def _compile_child(threads: int, warmup: int, iters: int) -> None:
    """Runs in a child process: compile the actor, time it, print one JSON line."""
    torch.set_num_threads(threads)
    res: dict = {}
    actor = Actor(ACTION_HIGH).eval()
    x = _inputs(BATCH)
    x1 = _inputs(1)
    for mode in ("default", "max-autotune-no-cudagraphs"):
        try:
            torch._dynamo.reset()
            cm = torch.compile(actor, mode=None if mode == "default" else mode, dynamic=False)
            t0 = time.perf_counter()
            with torch.no_grad():
                cm(x["depth"], x["state"])
            compile_s = time.perf_counter() - t0
            with torch.no_grad():
                ref = actor(x["depth"], x["state"])
                diff = float((cm(x["depth"], x["state"]) - ref).abs().max())
                b128 = _time(lambda: cm(x["depth"], x["state"]), warmup, iters)
                t0 = time.perf_counter()
                cm(x1["depth"], x1["state"])  # batch 1 triggers a recompile with dynamic=False
                compile1_s = time.perf_counter() - t0
                b1 = _time(lambda: cm(x1["depth"], x1["state"]), warmup * 5, iters * 5)
            res[mode] = {"compile_s_b128": round(compile_s, 1), "compile_s_b1": round(compile1_s, 1),
                         "max_abs_diff_vs_eager": diff, "actor_forward_b128_eval_fp32": b128,
                         "actor_inference_b1_fp32": b1}
        except Exception as e:  # noqa: BLE001 - the point is to report whatever goes wrong
            res[mode] = {"error": f"{type(e).__name__}: {str(e)[:500]}"}
        print("COMPILE_JSON " + json.dumps(res), flush=True)  # partial results survive a timeout


def bench_compile(threads: int, warmup: int, iters: int, timeout: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--compile-child", "--threads", str(threads),
           "--warmup", str(warmup), "--iters", str(iters)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        stdout, note = p.stdout, (None if p.returncode == 0 else f"child exited {p.returncode}: {p.stderr[-800:]}")
    except subprocess.TimeoutExpired as e:
        stdout = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        note = f"timed out after {timeout:.0f} s (partial results, if any, above)"
    lines = [ln for ln in stdout.splitlines() if ln.startswith("COMPILE_JSON ")]
    res = json.loads(lines[-1][len("COMPILE_JSON "):]) if lines else {}
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    if note:
        res["note"] = note
    # eager eval baseline for the same comparison (eval mode, no_grad)
    torch.set_num_threads(threads)
    actor = Actor(ACTION_HIGH).eval()
    x = _inputs(BATCH)
    with torch.no_grad():
        res["eager_actor_forward_b128_eval_fp32"] = _time(lambda: actor(x["depth"], x["state"]), warmup, iters)
    return res


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--compile-timeout", type=float, default=60.0)
    ap.add_argument("--compile-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.compile_child:
        _compile_child(args.threads, args.warmup, args.iters)
        return
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    report = {
        "torch": torch.__version__, "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(), "warmup": args.warmup, "iters": args.iters,
    }
    t0 = time.perf_counter()
    report.update(bench_actor(args.warmup, args.iters))
    report.update(bench_critics(args.warmup, args.iters))
    if not args.no_compile:
        report["torch_compile_actor"] = bench_compile(args.threads, args.warmup, args.iters, args.compile_timeout)
    report["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
