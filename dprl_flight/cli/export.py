"""dprl-export: export a trained actor to ONNX (verified against PyTorch) and inspect exported models.

    dprl-export onnx runs/fast --out actor.onnx       (a run folder: the policy its training selected, best.pt)
    dprl-export onnx runs/fast/checkpoint.pt --out actor.onnx [--averaged] [--opset 17] [--observations 100]
    dprl-export onnx --random --out actor.onnx [--config cfg.toml] [--set k=v ...] [--seed S]
    dprl-export inspect actor.onnx
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dprl_flight.cli import CliParser, nonneg_int, nonneg_number, positive_int
from dprl_flight.config import ConfigError

EPILOG = """examples:
  dprl-export onnx runs/fast --out actor.onnx                 # the run's selected policy (best.pt; see below)
  dprl-export onnx runs/fast/checkpoint.pt --out actor.onnx
  dprl-export onnx runs/fast/checkpoint.pt --averaged --out averaged.onnx
  dprl-export onnx --random --out untrained.onnx --set camera.width=64
  dprl-export inspect actor.onnx

A run folder exports the policy the run selected: the actor or averaged actor whose training-world SR was the best
at any evaluation (held-out worlds unused, so their SR of it stays unbiased; summary.json "best").
The model is written only after onnxruntime reproduces the PyTorch actor to --atol on --observations simulator
observations. Exit status: 0 done, 2 user error (missing or corrupt checkpoint, bad config, failed verification,
not a dprl-flight model).
"""


def _seed(text: str) -> int:
    """A torch seed: an integer 0 .. 2**64 - 1 (torch.manual_seed raises ValueError beyond)."""
    value = nonneg_int(text)
    if value >= 2**64:
        raise argparse.ArgumentTypeError(f"expected an integer below 2**64, got {text[:20]}{'...' * (len(text) > 20)}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = CliParser(prog="dprl-export", description="Export dprl-flight actors to ONNX; inspect them.",
                  epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, metavar="{onnx,inspect}")
    o = sub.add_parser("onnx", help="export a checkpoint's actor (or an untrained one) to ONNX")
    o.add_argument("checkpoint", nargs="?", type=Path,
                   help="a dprl-train run folder (its selected policy) or checkpoint file (.pt)")
    o.add_argument("--random", action="store_true", help="export an untrained actor built from the config instead")
    o.add_argument("--averaged", action="store_true",
                   help="export the checkpoint's averaged actor (runs trained with train.actor_ema; eval.csv's ema_* "
                        "columns score it) instead of its actor")
    o.add_argument("--out", type=Path, required=True, help="ONNX file to write (atomically, after verification)")
    o.add_argument("--opset", type=positive_int, default=17, help="ONNX opset (default 17)")
    o.add_argument("--observations", type=positive_int, default=100,
                   help="simulator observations to verify onnxruntime against PyTorch on (default 100, minimum 100)")
    o.add_argument("--atol", type=nonneg_number, default=1e-4,
                   help="largest allowed |onnx - torch| in m/s or rad/s (default 1e-4, 0.003 %% of the 3 m/s range: "
                        "the two runtimes' fp32 kernels sum in different orders, ~1e-5 on trained actors)")
    o.add_argument("--config", help="with --random: config file (TOML/YAML/JSON)")
    o.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="with --random: override a config field (repeatable)")
    o.add_argument("--seed", type=_seed, default=0, help="with --random: torch seed of the untrained weights")
    i = sub.add_parser("inspect", help="print an exported model's contract (JSON)")
    i.add_argument("model", type=Path, help="ONNX file written by dprl-export onnx")
    return p


def _onnx(args) -> int:
    from dprl_flight.config import config_hash, load_config
    from dprl_flight.policy.export import actor_from_checkpoint, export_onnx, selected_checkpoint

    if args.random:
        if args.checkpoint is not None or args.averaged:
            raise ConfigError("--random exports an untrained actor: it takes no CHECKPOINT and no --averaged")
        import torch

        from dprl_flight.learn.td3 import make_actor

        cfg = load_config(args.config, args.overrides)
        torch.manual_seed(args.seed)
        actor = make_actor(cfg)
        run_id = f"random-seed{args.seed}-{config_hash(cfg)}"
    else:
        if args.checkpoint is None:
            raise ConfigError("give a CHECKPOINT to export, or --random for an untrained actor")
        if args.config or args.overrides:
            raise ConfigError("--config/--set apply to --random only; a checkpoint's actor uses the checkpoint's "
                              "config")
        checkpoint, averaged = args.checkpoint, args.averaged
        if checkpoint.is_dir():  # a run folder: the actor its training selected (best.pt)
            if args.averaged:
                raise ConfigError("--averaged: a run folder exports the actor its training selected; give a "
                                  "checkpoint file to choose the averaged actor yourself")
            checkpoint, averaged, best = selected_checkpoint(checkpoint)
            print(f"{args.checkpoint}: the selected policy: the {'averaged actor' if averaged else 'actor'} at "
                  f"{best.get('step')} steps ({best.get('on')} world SR {best.get('sr', float('nan')):.1%}), "
                  f"{checkpoint}")
        actor, cfg, run_id = actor_from_checkpoint(checkpoint, averaged=averaged)
    report = export_onnx(actor, cfg, args.out, run_id=run_id, opset=args.opset, atol=args.atol,
                         observations=args.observations)
    print(f"wrote {report['path']}: max |onnx - torch| {report['max_abs_diff']:.2e} over {report['observations']} "
          f"observations, {report['bytes']} bytes, opset {report['opset']}, contract {report['contract_hash']}, "
          f"run {run_id}")
    return 0


def _inspect(args) -> int:
    from dprl_flight.policy.runtime import PolicyRuntime

    rt = PolicyRuntime(args.model)
    print(json.dumps(rt.contract, indent=2, sort_keys=False))
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from dprl_flight.learn.trainer import CheckpointError
    from dprl_flight.policy.export import ExportError
    from dprl_flight.policy.runtime import ContractError

    try:
        return _onnx(args) if args.command == "onnx" else _inspect(args)
    except (CheckpointError, ConfigError, ExportError, ContractError, OSError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"dprl-export: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
