"""dprl-train: train a DPRL / TD3 navigation policy, benchmark the learner, plot runs.

    dprl-train --preset dprl --out runs/dprl [--total-steps N] [--seed S] [--device cpu|cuda] [--resume] [--set k=v ...]
    dprl-train --preset fast --out runs/fast --seeds 0 1 2 [--parallel]     (runs/fast/seed0, seed1, seed2)
    dprl-train bench [--batch 128] [--modes none clean clean+noisy compact noisy-compact] [--precision fp32|bf16]
    dprl-train plot runs/fast runs/td3 --out curves.png
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from dprl_flight.cli import CliParser, nonneg_int, positive_int
from dprl_flight.config import ConfigError, load_config
from dprl_flight.learn.presets import PRESETS, preset_overrides

PRESET_HELP = "\n".join(f"  {name:15s} {desc}" for name, (desc, _) in PRESETS.items())

EPILOG = f"""presets:
{PRESET_HELP}

examples:
  dprl-train --preset smoke --out runs/smoke
  dprl-train --preset fast --out runs/fast --seeds 0 1 2
  dprl-train --preset dprl --out runs/dprl --set train.total_steps=100000 --device cuda
  dprl-train --preset fast --out runs/fast --resume        # continue a killed or interrupted run
  dprl-train bench
  dprl-train plot runs/fast runs/td3 --out docs/results/curves.png

A run folder holds config.toml, progress.csv, eval.csv, tb/ (TensorBoard), checkpoint.pt and summary.json.
Exit status: 0 finished, 2 user error (bad preset, flag, config, checkpoint, or a --ray-address nobody answers at),
3 experience collection lost mid-run (a Ray head or worker died, async workers went silent) after writing a
checkpoint (--resume continues), 130/143 interrupted by SIGINT/SIGTERM after writing a checkpoint (with --seeds,
a signal to the launcher reaches every running seed).
"""


def _train_parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dprl-train", description="Train a DPRL navigation policy (asymmetric TD3).", epilog=EPILOG,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="dprl", help="experiment preset (default dprl; see below)")
    p.add_argument("--out", type=Path, required=True, help="run folder (created)")
    p.add_argument("--config", help="config file (TOML/YAML) applied over the preset")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. --set train.num_envs=8 (repeatable, applied last)")
    p.add_argument("--total-steps", type=positive_int, help="environment steps to train (train.total_steps)")
    p.add_argument("--seed", type=nonneg_int, help="master seed (config seed)")
    p.add_argument("--seeds", type=nonneg_int, nargs="+", help="train one run per seed into OUT/seed<S>")
    p.add_argument("--parallel", action="store_true", help="with --seeds: run the seeds as parallel processes")
    p.add_argument("--device", choices=["cpu", "cuda"], help="learner device (train.device)")
    p.add_argument("--collector", choices=["inline", "async", "ray"], help="experience collector (train.collector)")
    p.add_argument("--ray-address", help="join this Ray cluster (train.ray_address; implies --collector ray)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _resolve(args):
    """Defaults <- preset <- --config file <- flags <- --set."""
    if args.preset not in PRESETS:
        raise ConfigError(f"--preset {args.preset!r}: unknown (presets: {', '.join(PRESETS)})")
    flags = {"train.total_steps": args.total_steps, "seed": args.seed, "train.device": args.device,
             "train.collector": "ray" if args.ray_address else args.collector, "train.ray_address": args.ray_address}
    overrides = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None] + args.overrides
    cfg = load_config(args.config, overrides, base_overrides=preset_overrides(args.preset))
    if cfg.train.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ConfigError("--device cuda: no CUDA device visible to torch (this torch build or machine has none)")
    return cfg


def train_main(argv) -> int:
    args = _train_parser().parse_args(argv)
    try:
        if args.seeds:
            return _train_seeds(args, argv)
        cfg = _resolve(args)
        from dprl_flight.learn.trainer import Trainer

        trainer = Trainer(cfg, args.out, resume=args.resume, progress=not args.no_progress)
        summary = trainer.run()
    except (ConfigError, OSError) as exc:
        print(f"dprl-train: error: {exc}", file=sys.stderr)
        # a CollectorLost (an OSError) with a checkpoint: collection was lost mid-run, after checkpointing
        return 3 if getattr(exc, "checkpoint", None) is not None else 2
    except Exception as exc:
        from dprl_flight.learn.trainer import CheckpointError

        if isinstance(exc, CheckpointError):
            print(f"dprl-train: error: {exc}", file=sys.stderr)
            return 2
        raise
    if summary["status"] == "interrupted":
        import signal

        return 128 + int(summary["signal"] or signal.SIGINT)
    return 0


def _strip(argv: list[str], flag: str, nargs_plus: bool = False) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            if a.startswith("-"):
                skip = False
            else:
                continue
        if a == flag:
            skip = nargs_plus
            continue
        out.append(a)
    return out


def _train_seeds(args, argv) -> int:
    """One run per seed, sequentially or as parallel processes (each writes OUT/seed<S>)."""
    _resolve(args)  # fail early on bad flags, before launching anything
    base = _strip(_strip(list(argv), "--seeds", nargs_plus=True), "--parallel")
    out_i = base.index("--out")
    cmds = []
    for s in args.seeds:
        cmd = list(base)
        cmd[out_i + 1] = str(args.out / f"seed{s}")
        cmds.append([sys.executable, "-m", "dprl_flight.cli.train", *cmd, "--seed", str(s)]
                    + (["--no-progress"] if args.parallel else []))
    env = dict(os.environ, NUMBA_NUM_THREADS="1") if args.parallel else None
    return _run_seed_processes(cmds, args.parallel, env)


def _run_seed_processes(cmds: list[list[str]], parallel: bool, env: dict | None) -> int:
    """Runs the per-seed trainings and passes a SIGINT / SIGTERM sent to this launcher on to every seed that is
    running, as the signal each trainer stops on: it checkpoints and exits, and no seed is left training on its own
    (a signal to the launcher alone used to leave them). After a signal no further seed starts. The exit code is the
    highest of the seeds' (at least 128 + the signal after one)."""
    import signal

    procs: list[subprocess.Popen] = []
    stop: list[int] = []

    def forward(signum, frame):
        stop.append(signum)
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signum)

    handled = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.signal(s, forward) for s in handled}
    try:
        if parallel:
            procs += [subprocess.Popen(c, env=env) for c in cmds]
            for proc in procs:
                proc.wait()  # resumed after the handler runs (PEP 475)
        else:
            for cmd in cmds:
                if stop:
                    break
                procs.append(subprocess.Popen(cmd, env=env))
                procs[-1].wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    codes = [proc.returncode for proc in procs]
    return max(codes) if not stop else max(codes + [128 + stop[0]])


def bench_main(argv) -> int:
    p = CliParser(prog="dprl-train bench",
                  description="Updates/s of the TD3 learner for each critic mode in fp32 and in bf16 "
                              "autocast, which of the two is faster on this machine (and what "
                              "train.bf16 = \"auto\" picks here), and env-steps/s of collection. "
                              "Prints one JSON object.")
    p.add_argument("--batch", type=positive_int, default=128)
    p.add_argument("--modes", nargs="+", default=["compact", "noisy-compact", "none", "clean", "clean+noisy"])
    p.add_argument("--updates", type=positive_int, default=20, help="timed updates per mode and precision")
    p.add_argument("--precision", choices=["both", "fp32", "bf16"], default="both",
                   help="time both precisions (default) or just one")
    p.add_argument("--fp32", action="store_true", help="same as --precision fp32")
    p.add_argument("--preset", help="start from this preset's config (e.g. fast: its 50x40 camera); --modes still "
                                    "sets the critic")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)
    if args.preset is not None and args.preset not in PRESETS:
        print(f"dprl-train bench: error: --preset: unknown preset {args.preset!r} (presets: {', '.join(PRESETS)})",
              file=sys.stderr)
        return 2
    try:
        cfg = load_config(None, args.overrides,
                          base_overrides=preset_overrides(args.preset) if args.preset else ())
    except ConfigError as exc:
        print(f"dprl-train bench: error: {exc}", file=sys.stderr)
        return 2
    from dprl_flight.learn.bench import run_bench

    precision = "fp32" if args.fp32 else args.precision
    result = run_bench(cfg, args.modes, args.batch, args.updates,
                       precisions=("fp32", "bf16") if precision == "both" else (precision,))
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


def plot_main(argv) -> int:
    p = CliParser(prog="dprl-train plot",
                  description="SR and AER against env steps from runs' eval.csv; a run folder with "
                              "seed*/ subfolders is drawn as the mean with a min-max band over seeds.")
    p.add_argument("runs", nargs="+", type=Path, help="run folders (or folders of seed runs)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--which", default="heldout", choices=["heldout", "train"], help="evaluation set to draw")
    p.add_argument("--averaged", action="store_true",
                   help="also draw each run's averaged actor (eval.csv ema_* columns, train.actor_ema), dashed")
    args = p.parse_args(argv)
    from dprl_flight.eval.plots import plot_learning_curves

    try:
        path = plot_learning_curves(args.runs, args.out, which=args.which, averaged=args.averaged)
    except (OSError, ValueError) as exc:
        print(f"dprl-train plot: error: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        return bench_main(argv[1:])
    if argv and argv[0] == "plot":
        return plot_main(argv[1:])
    return train_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
