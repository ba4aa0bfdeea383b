"""The training loop around TD3: collection, updates, evaluation, logging and resumable checkpoints.

A run folder holds:
    config.toml        the resolved config, headed by a comment naming the precision train.bf16 resolved to and why
    progress.csv       every `log_interval` env steps: speeds, recent training success and return, losses
    eval.csv           every `eval_interval` env steps: SR / ASSE / AER on held-out worlds (and the training world),
                       with train.actor_ema also the averaged actor's (ema_* columns)
    tb/                the same scalars for TensorBoard
    checkpoint.pt      written atomically every `checkpoint_interval` env steps, at the end, and on SIGINT/SIGTERM
    best.pt            the checkpoint at the evaluation where the actor or the averaged actor scored the best
                       validation SR so far (train.eval_validation_worlds; without them the training-world SR, and
                       the held-out SR when neither is evaluated; ties: the higher AER); summary.json's "best" says
                       which actor and when. TD3's deterministic SR swings between evaluations and can decline late
                       in a run, so this selection, made without the held-out worlds, is the policy the run hands
                       over: dprl-export onnx RUN_FOLDER
    demonstrations.npz with train.demonstrations: the planner's episodes (learn/demonstrations.py), collected once
                       before learning, reloaded on --resume
    buffer.npz         the replay buffer, only with train.save_buffer (otherwise a resumed run refills it with
                       `learning_starts` transitions from the current policy before updating again)
    summary.json       final figures
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import math
import os
import pickle
import re
import signal
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dprl_flight import __version__
from dprl_flight.config import Config, ConfigError, config_hash, from_dict, save_config, to_dict
from dprl_flight.eval.metrics import evaluate_policy
from dprl_flight.learn import demonstrations
from dprl_flight.learn.buffer import Batch, ReplayBuffer
from dprl_flight.learn.collectors import CollectorLost, make_collector, training_worlds
from dprl_flight.learn.features import buffer_fields
from dprl_flight.learn.precision import annotate_config
from dprl_flight.learn.td3 import TD3, policy_actions, refit_batchnorm
from dprl_flight.observation import action_dim
from dprl_flight.sim.world import generate_worlds

CHECKPOINT_VERSION = 1
# Config groups that shape the networks or the meaning of their inputs: a checkpoint only fits a config that agrees.
CONTRACT_KEYS = ("camera", "dynamics", "observation", "train.privileged", "train.critic_shared_encoder",
                 "train.critic_layer_norm", "train.critic_dropout", "train.actor_norm")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not fit the config; the message says which and why."""


def eval_seed(cfg: Config) -> int:
    """The evaluation's env seed: fixed per run, so successive evaluations see the same goals and noise draws."""
    return cfg.seed + 12345


def eval_config(cfg: Config) -> Config:
    """The config evaluations fly: the run's own without its domain randomisation (noise at a fixed level, the
    nominal dynamics and camera mount), so that every run is scored alike."""
    return dataclasses.replace(cfg, noise=cfg.noise.fixed(), dynamics=cfg.dynamics.fixed(), camera=cfg.camera.fixed())


def eval_worlds(cfg: Config) -> dict[str, list]:
    """Held-out layouts (seeds never used for training, from `world_generator` and `world` even when training mixes
    train.world_variants), optionally validation layouts (the same generator, other seeds) and env 0's training
    layout."""
    t = cfg.train
    fresh = lambda first, n: generate_worlds(t.world_generator, [t.world_seed + first + i for i in range(n)], cfg.world)
    sets = {"heldout": fresh(1000, t.eval_worlds), "validation": fresh(2000, t.eval_validation_worlds)}
    if t.eval_train_world:
        # copies of env 0's layout, so that its episodes run in parallel (each copy draws its own goals)
        train0 = training_worlds(dataclasses.replace(cfg, train=dataclasses.replace(t, num_envs=1)))
        sets["train"] = train0 * max(1, min(10, t.eval_episodes))
    return {k: v for k, v in sets.items() if v}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _with_defaults(saved: dict, path: Path) -> dict:
    """A checkpoint's config with the fields added since it was written at their defaults (which is what they
    were, implicitly, when it was written)."""
    try:
        return to_dict(from_dict(Config, saved))
    except (ConfigError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: its config does not load in this dprl-flight: {exc}") from None


def contract_differences(a: dict, b: dict) -> list[str]:
    fa, fb = _flat(a), _flat(b)
    keys = sorted(k for k in set(fa) | set(fb) if any(k == c or k.startswith(c + ".") for c in CONTRACT_KEYS))
    return [f"{k}: checkpoint {fa.get(k)!r} vs config {fb.get(k)!r}" for k in keys if fa.get(k) != fb.get(k)]


# Checkpoints are read by torch's weights-only unpickler: it builds tensors, dicts, lists, tuples, strings, numbers,
# booleans and None, and refuses anything else a pickle can name (a function to call is how a hostile .pt runs code).
# save_checkpoint writes only those kinds (the config as a plain dict, the counters as numbers and strings, the RNG
# state as a uint8 tensor, the optimisers' state dicts), and so did every earlier version of the format: no class
# is allow-listed (torch.serialization.add_safe_globals), and a file that needs one was not written by dprl-flight.
# tests/learn/test_checkpoint_safety.py holds save_checkpoint to this.


def load_checkpoint(path: Path) -> dict:
    """A dprl-flight checkpoint's state dict, read without running anything the file names (weights_only).
    CheckpointError for a missing, unreadable, foreign or refused file: one line naming the file and why."""
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint here (train first, or drop --resume)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's pickle-protocol notes: the error below says all there is
            state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(_refusal(path, exc)) from None
    except Exception as exc:  # torch raises several types for a damaged zip/pickle
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: "
                              f"{_one_line(str(exc))})") from None
    if not isinstance(state, dict) or state.get("format") != "dprl-flight-checkpoint":
        raise CheckpointError(f"{path}: not a dprl-flight checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {state.get('version')} (this dprl-flight reads "
                              f"{CHECKPOINT_VERSION})")
    return state


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _refusal(path: Path, exc: pickle.UnpicklingError) -> str:
    """The weights-only unpickler's refusal in one line: what the file names that is not data, when it names
    something (a hostile or foreign pickle), else the damage it stopped at."""
    text = str(exc)
    named = re.findall(r"GLOBAL ([\w.]+)", text)
    if named:
        return (f"{path}: refused: its pickle would call {', '.join(dict.fromkeys(named))} when loaded (how a hostile "
                f"file runs code); dprl-flight checkpoints hold only tensors and plain data, so this is not one, or "
                f"it was altered; nothing in it was run")
    detail = next((line.strip() for line in text.splitlines()[1:] if line.strip() and not line.startswith(
        ("Please file", "Check the documentation", "WeightsUnpickler error"))), "")
    return f"{path}: not a readable checkpoint (not a torch file of tensors and plain data: {_one_line(detail)})"


class _Logger:
    """CSV files plus TensorBoard (when installed); rows are flushed as written so a killed run keeps them."""

    def __init__(self, out: Path):
        self.out = out
        self.files = {}
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"))
        except ImportError:
            self.tb = None

    def row(self, name: str, row: dict, step: int) -> None:
        path = self.out / f"{name}.csv"
        if name not in self.files:
            header = None
            if path.exists() and path.stat().st_size > 0:
                with path.open(newline="") as f:
                    header = next(csv.reader(f), None)
            f = path.open("a", newline="")
            # A resumed run keeps the file's columns (a newer version's extra metrics go to TensorBoard only), so
            # that no row of an older run is shifted under the wrong header.
            writer = csv.DictWriter(f, fieldnames=header or list(row), extrasaction="ignore")
            if header is None:
                writer.writeheader()
            self.files[name] = (f, writer)
        f, writer = self.files[name]
        writer.writerow({k: row.get(k) for k in writer.fieldnames})
        f.flush()
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(f"{name}/{k}", v, step)

    def close(self) -> None:
        for f, _ in self.files.values():
            f.close()
        if self.tb is not None:
            self.tb.close()


@dataclass
class Hook:
    """Something the trainer does every `interval` env steps, after the updates of the step that crosses it: the
    progress row, the evaluation and the checkpoint are hooks (in that order), and a caller may add its own
    (`Trainer(..., hooks=[...])`). When it is next due is part of the checkpoint (by `name`)."""

    name: str
    interval: int
    run: Callable[["Trainer"], None]
    next_at: int = 0
    """Env steps at which it runs next (0: after its first interval)."""

    def __post_init__(self) -> None:
        if self.interval < 1:
            raise ValueError(f"hook {self.name!r}: interval must be >= 1 env step, got {self.interval}")
        self.next_at = self.next_at or self.interval


# checkpoints written before hooks existed name these counters
_LEGACY_COUNTERS = {"progress": "next_log", "eval": "next_eval", "checkpoint": "next_ckpt"}


def selection_candidate(row: dict) -> dict | None:
    """The better of an evaluation's actors (the actor, or with train.actor_ema the averaged actor) by SR, then AER,
    as best.pt's {"step", "sr", "aer", "on", "actor"}; None when neither was scored. Chosen on the validation
    worlds (train.eval_validation_worlds) or else the training world where they are evaluated, so that the held-out
    SR of the selected actor stays an unbiased figure (the held-out worlds are the test set); on the held-out worlds
    otherwise. This is the policy a run hands over (dprl-export onnx RUN_FOLDER): a late decline of the final actors
    does not reach it. benchmarks/summarize_runs.py replays the same rule on an eval.csv."""
    which = "validation" if "validation_sr" in row else "train" if "train_sr" in row else "heldout"
    candidates = []
    for actor, prefix in (("actor", ""), ("averaged", "ema_")):
        sr, aer = row.get(f"{prefix}{which}_sr"), row.get(f"{prefix}{which}_aer")
        if not _finite(sr):
            continue
        candidates.append({"step": int(row.get("step", 0)), "sr": sr, "aer": aer if _finite(aer) else None,
                           "on": which, "actor": actor})
    return max(candidates, key=_selection_key) if candidates else None


def beats_selection(candidate: dict, best: dict | None) -> bool:
    """Whether `candidate` replaces the selection `best` (strictly better; a change of world always replaces)."""
    return best is None or best["on"] != candidate["on"] or _selection_key(candidate) > _selection_key(best)


def _selection_key(b: dict) -> tuple[float, float]:
    return b["sr"], -math.inf if b["aer"] is None else b["aer"]


def _finite(x) -> bool:
    try:
        return x is not None and math.isfinite(x)
    except TypeError:
        return False


class Trainer:
    """`Trainer(cfg, out).run()` trains to `train.total_steps`; `resume=True` continues from out/checkpoint.pt."""

    def __init__(self, cfg: Config, out: str | Path, resume: bool = False, progress: bool = True,
                 hooks: list[Hook] | tuple[Hook, ...] = ()):
        self.out = Path(out)
        self.ckpt_path = self.out / "checkpoint.pt"
        state = None
        if resume:
            state = load_checkpoint(self.ckpt_path)
            if not isinstance(state.get("config"), dict):
                raise CheckpointError(f"{self.ckpt_path}: holds no config to resume with")
            diffs = contract_differences(_with_defaults(state["config"], self.ckpt_path), to_dict(cfg))
            if diffs:
                raise CheckpointError(f"{self.ckpt_path}: does not fit this config: " + "; ".join(diffs))
        elif self.ckpt_path.exists():
            raise ConfigError(f"{self.out}: already holds a run (checkpoint.pt); use --resume, or another --out")
        self.cfg = cfg
        self.out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, self.out / "config.toml")
        t = cfg.train
        if t.torch_threads:
            torch.set_num_threads(t.torch_threads)
        if t.collector == "inline":
            import numba

            # A handful of envs gain nothing from numba's threads, and their OpenMP spin-waiting steals the cores
            # from torch's own thread pool between the two libraries' parallel regions.
            numba.set_num_threads(1)
        torch.manual_seed(cfg.seed)
        self.agent = TD3(cfg, t.device)
        annotate_config(self.out / "config.toml", self.agent.precision)  # what train.bf16 resolved to, and why
        self.buffer = ReplayBuffer(t.buffer_size, t.num_envs, buffer_fields(cfg), action_dim(cfg), seed=cfg.seed)
        self.env_steps = 0
        self.episodes = 0
        self.resumes = 0
        self.refill_until = 0
        self.hooks = [Hook("progress", t.log_interval, Trainer._progress_row),
                      Hook("eval", t.eval_interval, Trainer._evaluation),
                      Hook("checkpoint", t.checkpoint_interval, lambda tr: tr.save_checkpoint()), *hooks]
        self.last_eval: dict | None = None
        self.wall_before = 0.0
        self.curriculum_level = 0
        self.best = None  # {"step", "sr", "aer", "on"} of the evaluation behind best.pt
        self.collector = None
        self.demos: ReplayBuffer | None = None  # train.demonstrations, once collected or reloaded
        self.demo_info: dict | None = None
        if state is not None:
            self._restore(state)
        self.progress = progress
        self.recent = collections.deque(maxlen=50)
        self.stop_signal = None

    # ---------------------------------------------------------------------------------------- checkpoints

    def _restore(self, state: dict) -> None:
        try:
            self._restore_state(state)
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            # a checkpoint of plain data that is not shaped like ours (weights of another network, missing counters)
            raise CheckpointError(f"{self.ckpt_path}: cannot resume from it ({type(exc).__name__}: "
                                  f"{_one_line(str(exc))[:300]})") from None
        buffer_path = self.out / "buffer.npz"
        if self.cfg.train.save_buffer and buffer_path.exists():
            try:
                # the buffer this config builds is what the file must hold, checked before it allocates anything
                self.buffer = ReplayBuffer.load(buffer_path, expect=self.buffer)
            except ValueError as exc:
                raise CheckpointError(f"{exc}; delete it to resume with a refilled buffer") from None
        else:
            self.refill_until = self.env_steps + self.cfg.train.learning_starts
        if self.cfg.train.demonstrations:
            try:
                self.demos = demonstrations.load(self.cfg, self.out, seed=self.cfg.seed)
            except ValueError as exc:
                raise CheckpointError(f"{exc}; delete it to resume with demonstrations flown again") from None

    def _restore_state(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        c = state["counters"]
        self.env_steps, self.episodes, self.wall_before = c["env_steps"], c["episodes"], c["wall_s"]
        self.resumes = c.get("resumes", 0) + 1
        self.curriculum_level = c.get("curriculum_level") or 0
        self.best = c.get("best")
        due = c.get("next") or {name: c[key] for name, key in _LEGACY_COUNTERS.items() if key in c}
        for hook in self.hooks:  # a hook the checkpoint does not know runs at its next multiple from here
            hook.next_at = due.get(hook.name, (self.env_steps // hook.interval + 1) * hook.interval)
        torch.set_rng_state(state["torch_rng"])

    def save_checkpoint(self, path: Path | None = None) -> Path:
        path = self.ckpt_path if path is None else path
        state = {
            "format": "dprl-flight-checkpoint", "version": CHECKPOINT_VERSION, "software": __version__,
            "config": to_dict(self.cfg), "config_hash": config_hash(self.cfg), "agent": self.agent.state_dict(),
            "counters": {"env_steps": self.env_steps, "episodes": self.episodes, "wall_s": self.wall_s,
                         "resumes": self.resumes, "next": {h.name: h.next_at for h in self.hooks},
                         "curriculum_level": getattr(self.collector, "level", None), "best": self.best},
            "torch_rng": torch.get_rng_state(), "saved_at": time.time(),
        }
        tmp = path.with_suffix(".pt.tmp")
        torch.save(state, tmp)
        os.replace(tmp, path)  # atomic: a kill mid-write leaves the previous checkpoint intact
        if self.cfg.train.save_buffer and path == self.ckpt_path:
            self.buffer.save(self.out / "buffer.npz")
        return path

    def _keep_if_best(self, row: dict) -> None:
        """best.pt <- this state when one of its actors beats the best evaluation so far (`selection_candidate`)."""
        candidate = selection_candidate(row)
        if candidate is None:
            return
        candidate["step"] = self.env_steps
        if beats_selection(candidate, self.best):
            self.best = candidate
            self.save_checkpoint(self.out / "best.pt")

    # ------------------------------------------------------------------------------------------- the loop

    @property
    def wall_s(self) -> float:
        return self.wall_before + (time.perf_counter() - self._t0 if hasattr(self, "_t0") else 0.0)

    def _on_signal(self, signum, frame) -> None:
        self.stop_signal = signum

    def _refit_averaged(self) -> None:
        """The averaged actor's own BatchNorm statistics, on a sample of the training layouts' observations (never
        the test worlds)."""
        a = self.agent
        if a.actor_ema is not None and len(self.buffer) >= 2:
            rng = np.random.default_rng([self.cfg.seed, self.env_steps])
            seen = self.buffer.sample_observations(self.cfg.train.actor_ema_refit, rng, ("depth", "state"))
            refit_batchnorm(a.actor_ema, seen["depth"], seen["state"])

    def evaluate(self) -> dict:
        """Scores the actor (columns heldout_*, train_*) and, when there is one, the averaged actor (ema_*) on the
        same worlds, goals and noise draws."""
        t = self.cfg.train
        a = self.agent
        actors = {"": a.actor} | ({"ema_": a.actor_ema} if a.actor_ema is not None else {})
        self._refit_averaged()
        row = {"step": self.env_steps, "wall_s": round(self.wall_s, 1), "updates": a.updates}
        for prefix, actor in actors.items():
            policy = lambda obs, priv, actor=actor: policy_actions(actor, obs["depth"], obs["state"], a.scale)
            for name, worlds in self._eval_worlds.items():
                per_world = max(1, round(t.eval_episodes / len(worlds)))
                m = evaluate_policy(policy, eval_config(self.cfg), worlds, per_world, seed=eval_seed(self.cfg))
                row.update({f"{prefix}{name}_{k}": v for k, v in m.items()})
        return row

    def run(self) -> dict:
        cfg, t = self.cfg, self.cfg.train
        print(f"dprl-train: {self.out}: precision: {self.agent.precision.describe()}; critic '{t.privileged}', "
              f"{t.num_envs} envs, collector '{t.collector}', "
              f"buffer {self.buffer.describe()}" + (f", resumed at {self.env_steps} steps" if self.resumes else ""))
        self._eval_worlds = eval_worlds(cfg)
        self._logger = logger = _Logger(self.out)
        # Env states are not checkpointed: fresh seeds per resume keep a resumed run from replaying its first episodes.
        collector = make_collector(dataclasses.replace(cfg, seed=cfg.seed + 100 * self.resumes), self.buffer,
                                   seed=cfg.seed + 100 * self.resumes, curriculum_level=self.curriculum_level)
        self.collector = collector
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self._bar = bar = None
        if self.progress:
            from tqdm import tqdm

            self._bar = bar = tqdm(total=t.total_steps, initial=self.env_steps, unit="step", dynamic_ncols=True,
                                   smoothing=0.05)
        self._t0 = time.perf_counter()
        if t.demonstrations and self.demos is None:
            self._collect_demonstrations()  # in the run's wall clock: every time-to-threshold figure pays for it
        owed = 0.0
        self._speed_mark = (time.perf_counter(), self.env_steps, self.agent.updates)
        status = "finished"
        lost = None  # the CollectorLost that ended the run
        self.last_eval = None
        try:
            while self.env_steps < t.total_steps:
                if self.stop_signal is not None:
                    status = "interrupted"
                    break
                learning = self.env_steps >= t.learning_starts and self.env_steps >= self.refill_until
                acting = self.env_steps >= t.learning_starts  # after a resume, refill with the policy, not at random
                try:
                    got = collector.collect(self.agent, acting)
                except CollectorLost as exc:  # e.g. the Ray head died: checkpoint what was learned, then say so
                    # (a SIGTERM to the whole process group can end the Ray driver first: that is the signal's end)
                    status, lost = ("interrupted", None) if self.stop_signal is not None else ("collector-lost", exc)
                    break
                self.env_steps += got.transitions
                self.episodes += len(got.episodes)
                self.recent.extend(got.episodes)
                if learning and len(self.buffer) >= t.batch_size:
                    self.agent.set_learning_rate(self.agent.learning_rate_at(self.env_steps))
                    owed += got.transitions / t.num_envs * t.updates_per_step
                    while owed >= 1.0:
                        self._update()
                        owed -= 1.0
                if bar is not None:
                    bar.update(got.transitions)
                for hook in self.hooks:
                    if self.env_steps >= hook.next_at:
                        hook.run(self)
                        while hook.next_at <= self.env_steps:  # once per crossing, never a burst to catch up
                            hook.next_at += hook.interval
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            collector.close()
            if bar is not None:
                bar.close()
        last_eval = self.last_eval
        final = None
        if status == "finished" and last_eval is not None and last_eval["step"] == self.env_steps:
            final = last_eval  # the interval evaluation just ran on this very state: no second, duplicate row
        elif status == "finished":
            final = self.evaluate()
            logger.row("eval", final, self.env_steps)
            self._keep_if_best(final)
            print(_eval_line(final))
        if final is None:
            # stopped between evaluations: the averaged weights have moved on since the last refit, and `dprl-export
            # --averaged` takes the statistics the checkpoint holds
            self._refit_averaged()
        # after the final evaluation, so that it holds the averaged actor's statistics that were scored; a kill during
        # that evaluation still loses at most one checkpoint interval
        path = self.save_checkpoint()
        logger.close()
        summary = {"status": status, "env_steps": self.env_steps, "updates": self.agent.updates,
                   "episodes": self.episodes, "wall_s": round(self.wall_s, 1), "checkpoint": str(path),
                   "final_eval": final, "best": self.best, "signal": self.stop_signal,
                   "demonstrations": self.demo_info,
                   "precision": self.agent.precision.record()}
        if lost is not None:
            summary["error"] = str(lost)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
        if status == "interrupted":
            print(f"dprl-train: interrupted at {self.env_steps} steps; checkpoint {path}; continue with --resume")
        if lost is not None:
            # after the checkpoint and summary.json; one line (the CLI prints it and exits 3)
            err = CollectorLost(f"experience collection lost at {self.env_steps} steps: {lost}; checkpoint {path} "
                                f"written; continue with --resume (on a new Ray cluster, or --collector inline)")
            err.checkpoint = path
            raise err
        return summary

    def _collect_demonstrations(self) -> None:
        t = self.cfg.train
        print(f"dprl-train: flying {t.demonstrations} demonstrations with the map-building planner")
        self.demos, self.demo_info = demonstrations.collect_demonstrations(self.cfg, seed=self.cfg.seed + 4242,
                                                                           progress=self.progress)
        demonstrations.save(self.demos, self.out)
        (self.out / "demonstrations.json").write_text(json.dumps(self.demo_info, indent=2) + "\n")
        i = self.demo_info
        print(f"dprl-train: demonstrations: {i['episodes']} episodes, {i['transitions']} transitions, SR "
              f"{100 * i['success_rate']:.0f} %, {i['seconds']:.1f} s")

    def bc_weight_at(self, env_steps: int) -> float:
        """The behaviour-cloning weight: train.bc_weight until learning_starts, then linear to 0 over bc_decay_steps
        (constant with bc_decay_steps = 0)."""
        t = self.cfg.train
        if t.bc_decay_steps == 0:
            return t.bc_weight
        return t.bc_weight * max(0.0, 1.0 - max(0, env_steps - t.learning_starts) / t.bc_decay_steps)

    def sample(self) -> Batch:
        """A training batch: with demonstrations, round(batch_size * demo_ratio) of its rows from them (marked in
        `demo`) and the rest from the online buffer; otherwise all online (by priority with train.replay_alpha)."""
        t = self.cfg.train
        k = int(round(t.batch_size * t.demo_ratio)) if self.demos is not None else 0
        if k:
            return Batch.mixed(self.buffer.sample(t.batch_size - k, t.n_step, t.gamma),
                               self.demos.sample(k, t.n_step, t.gamma))
        done = min(self.env_steps / t.total_steps, 1.0)
        beta = None if t.replay_alpha == 0 else t.replay_beta + done * (1.0 - t.replay_beta)
        return self.buffer.sample(t.batch_size, t.n_step, t.gamma, priority_beta=beta)

    def _update(self) -> None:
        """One TD3 update on a fresh sample (`sample`); with prioritised replay (train.replay_alpha > 0) the sample is
        drawn by priority, beta annealed from train.replay_beta to 1 over the run, and its TD errors become its
        priorities."""
        t = self.cfg.train
        batch = self.sample()
        self.agent.bc_weight = self.bc_weight_at(self.env_steps) if batch.demo is not None else 0.0
        self.agent.update(batch)
        if batch.weight is not None:  # a prioritised sample: its TD errors become its priorities
            self.buffer.update_priorities(batch.index, self.agent.td_error, t.replay_alpha)

    def _progress_row(self) -> None:
        """The `progress` hook: a progress.csv row (speeds since the last row, recent episodes, losses)."""
        now = time.perf_counter()
        mark_t, mark_steps, mark_updates = self._speed_mark
        dt = max(now - mark_t, 1e-9)
        row = {"step": self.env_steps, "wall_s": round(self.wall_s, 1), "updates": self.agent.updates,
               "env_steps_per_s": round((self.env_steps - mark_steps) / dt, 1),
               "updates_per_s": round((self.agent.updates - mark_updates) / dt, 2),
               "episodes": self.episodes, **self._recent_stats(),
               **{k: self.agent.last.get(k, float("nan")) for k in ("critic_loss", "actor_loss", "q")},
               "curriculum_level": getattr(self.collector, "level", None),
               "learning_rate": self.agent.actor_opt.param_groups[0]["lr"]}
        if self.cfg.train.demonstrations:
            row.update(bc_weight=self.bc_weight_at(self.env_steps), bc_loss=self.agent.last.get("bc_loss", float("nan")))
        self._speed_mark = (now, self.env_steps, self.agent.updates)
        self._logger.row("progress", row, self.env_steps)
        if self._bar is not None:
            self._bar.set_postfix(sps=row["env_steps_per_s"], ups=row["updates_per_s"], sr=f"{row['train_sr']:.2f}",
                                  ret=f"{row['train_return']:.1f}")

    def _evaluation(self) -> None:
        """The `eval` hook: an eval.csv row, best.pt when it is the best so far."""
        row = self.last_eval = self.evaluate()
        self._logger.row("eval", row, self.env_steps)
        self._keep_if_best(row)
        if self._bar is not None:
            self._bar.write(_eval_line(row))

    def _recent_stats(self) -> dict:
        if not self.recent:
            return {"train_sr": float("nan"), "train_return": float("nan"), "train_length": float("nan")}
        return {"train_sr": sum(e.end_reason == "success" for e in self.recent) / len(self.recent),
                "train_return": float(np.mean([e.ret for e in self.recent])),
                "train_length": float(np.mean([e.length for e in self.recent]))}


def _eval_line(row: dict) -> str:
    parts = [f"eval @ {row['step']} steps ({row['wall_s']} s)"]
    for name in ("heldout", "validation", "train"):
        if f"{name}_sr" in row:
            parts.append(f"{name}: SR {row[f'{name}_sr']:.1%} ASSE {row[f'{name}_asse']:.0f} "
                         f"AER {row[f'{name}_aer']:.1f} clearance {row.get(f'{name}_clearance', float('nan')):.2f} m "
                         f"({row[f'{name}_episodes']} ep)")
    averaged = [f"{name} SR {row[f'ema_{name}_sr']:.1%}" for name in ("heldout", "validation", "train")
                if f"ema_{name}_sr" in row]
    if averaged:
        parts.append("averaged actor: " + ", ".join(averaged))
    return " | ".join(parts)
