"""dprl-eval's engine: policies by file or name, world sets by spec, batched paired episodes, metrics and reports.

Policies (`load_policy`): an ONNX file (run through `dprl_flight.policy.runtime.PolicyRuntime`, the runtime dprl-fly
flies, batched), a dprl-train checkpoint (`averaged`: its averaged actor), or a name: `pretrained` (the shipped
model, models/pretrained.onnx), `planner` (the map-building planner: noisy depth and state only) and `map-planner`
(the full-map planner, privileged: the upper reference). A learned policy brings its config from its contract or
checkpoint (camera, noise, action contract); overrides that would change that contract are refused.

World sets (`load_world_set`): FILE.json, a DIR of them, or GENERATOR:SEEDS for any of the world generators
(`paper:`, `random:`, `forest:`, `urban:`, `mixed:`; generated; SEEDS like `0-9`, `3,5,8` or `0-4,7`); `world_set_size` counts them without building them (dprl-eval's limits).

Episodes are paired: episode (world w, k) has the same goal and noise draws for every policy evaluated with the same
worlds and seed (`run_episodes`), so two policies compare episode by episode (`paired_sr_difference`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from dprl_flight.config import Config, ConfigError, apply_overrides
from dprl_flight.eval.metrics import batch_layout, paired_difference, run_episodes, summarize, wilson_interval
from dprl_flight.policy.runtime import SHIPPED_MODELS  # the shipped models by name (models/)
from dprl_flight.sim.world import GENERATORS, World, generate_worlds, load_world

NAMED = (*SHIPPED_MODELS, "planner", "map-planner")
# the paper's Table 3 (AER, ASSE, SR): training environment and random environments, 30 episodes each
PAPER_TABLE3 = {
    "training world": {"DPRL": (33.685, 191.0, 0.86667), "TD3": (16.205, 202.0, 0.33333),
                       "EGO-Planner-v2": (22.746, 399.625, 0.83333)},
    "random worlds": {"DPRL": (31.617, 190.391, 0.76667), "TD3": (17.033, 196.875, 0.26667),
                      "EGO-Planner-v2": (24.527, 374.0, 0.90)},
}
# config fields a learned policy's contract fixes: an override of one of them is refused
CONTRACT_PREFIXES = ("camera.", "observation.", "dynamics.dt", "dynamics.vxy_max", "dynamics.vz_max",
                     "dynamics.yaw_rate_max", "dynamics.action_frame", "dynamics.action_space", "noise.")


class EvalError(ValueError):
    """A user mistake in a policy, world set or override; the message names it."""


# ------------------------------------------------------------------------------------------------ world sets


def _seed_ranges(text: str) -> list[range]:
    """The seed list's parts as ranges, not yet expanded: 'paper:0-999999999' is counted, not materialised."""
    ranges = []
    try:
        for part in text.split(","):
            part = part.strip()
            lo, hi = (int(x) for x in part.split("-", 1)) if "-" in part else (int(part), int(part))
            if hi < lo or lo < 0:
                raise ValueError
            ranges.append(range(lo, hi + 1))
    except ValueError:  # also a number beyond int()'s 4300 digits
        raise EvalError(f"--worlds: {text[:40]!r} is not a seed list (like 0-9 or 3,5,8)") from None
    return ranges


def parse_seeds(text: str) -> list[int]:
    """'0-9' -> 0..9, '3,5,8' -> [3, 5, 8], '0-2,7' -> [0, 1, 2, 7]."""
    return [seed for r in _seed_ranges(text) for seed in r]


def world_set_size(spec: str) -> int:
    """How many worlds `spec` names, counted without generating or reading them (a limit is checked on this
    before anything is built); 0 for a spec that names none (load_world_set says why)."""
    for generator in GENERATORS:
        if spec.startswith(generator + ":"):
            return sum(len(r) for r in _seed_ranges(spec[len(generator) + 1:]))
    path = Path(spec)
    if path.is_dir():
        return sum(1 for _ in path.glob("*.json"))
    return 1 if path.is_file() else 0


def load_world_set(spec: str, cfg: Config) -> list[World]:
    """The worlds a spec names (see the module docstring); a clear EvalError for a missing or bad one."""
    for generator in GENERATORS:
        if spec.startswith(generator + ":"):
            return generate_worlds(generator, parse_seeds(spec[len(generator) + 1:]), cfg.world)
    path = Path(spec)
    if path.is_dir():
        files = sorted(path.glob("*.json"))
        if not files:
            raise EvalError(f"--worlds: {path} holds no *.json world file")
    elif path.is_file():
        files = [path]
    else:
        raise EvalError(f"--worlds: {spec!r} is neither a world file, a folder of them nor GENERATOR:SEEDS "
                        f"({', '.join(GENERATORS)})")
    worlds = []
    for f in files:
        try:
            worlds.append(load_world(f))
        except (ValueError, OSError) as exc:
            raise EvalError(f"--worlds: {f}: {exc}") from None
    return worlds


# --------------------------------------------------------------------------------------------------- policies


@dataclasses.dataclass
class Policy:
    """A batch policy for the env: `act(obs, privileged) -> (N, 4) actions`; `cfg` the config it flies in."""

    name: str
    kind: str  # "onnx", "checkpoint", "planner", "map-planner"
    cfg: Config
    act_fn: Callable
    source: str = ""
    stats: Callable | None = None  # extra figures for the report (the planner's planning times)
    inference_s: float = 0.0
    calls: int = 0
    decisions: int = 0

    def __call__(self, obs: dict, privileged: dict) -> np.ndarray:
        t = time.perf_counter()
        out = self.act_fn(obs, privileged)
        self.inference_s += time.perf_counter() - t
        self.calls += 1
        self.decisions += len(out)
        return out


def _contract_overrides(overrides) -> list[str]:
    return [o for o in overrides if o.split("=", 1)[0].strip().startswith(CONTRACT_PREFIXES)]


def load_policy(spec: str, overrides=(), averaged: bool = False) -> tuple[Policy, Callable | None]:
    """(policy, bind) for a file or a name. `bind(worlds)` completes a policy that needs the worlds (the
    full-map planner) and is None for the others."""
    from dprl_flight.learn.trainer import eval_config

    overrides = list(overrides)
    if spec in NAMED:
        if spec in SHIPPED_MODELS:
            from dprl_flight.policy.runtime import policy_path

            path = policy_path(spec)
            if not path.is_file():
                raise EvalError(f"{spec}: {path} is missing from this checkout")
            policy, bind = load_policy(str(path), overrides)
            policy.name, policy.kind = spec, "onnx"
            return policy, bind
        cfg = _config(Config(), overrides)
        if spec == "planner":
            from dprl_flight.eval.planner import MapBuildingPlanner

            try:
                planner = MapBuildingPlanner(cfg)
            except ValueError as exc:
                raise EvalError(f"planner: {exc}") from None
            # the goal is all it is given of the privileged dict
            return Policy("planner", "planner", cfg, lambda obs, priv: planner(obs, {"goal": priv["goal"]}),
                          "map-building planner (noisy depth and state)", stats=planner.planning_stats), None
        from dprl_flight.eval.scripted import MapPlanner

        policy = Policy("map-planner", "map-planner", cfg, None, "full-map planner (privileged)")

        def bind(worlds):
            planner = MapPlanner(cfg, worlds)
            policy.act_fn = lambda obs, priv: planner.act(priv)

        return policy, bind
    if averaged and not spec.endswith(".pt"):
        raise EvalError("--averaged: only a checkpoint (.pt) has an averaged actor")
    bad = _contract_overrides(overrides)
    if bad:
        raise EvalError(f"--set {bad[0]}: a learned policy brings its own camera, noise, observation and action "
                        f"contract; this override would contradict it")
    path = Path(spec)
    if path.is_dir():  # a run folder: the policy its training selected (best.pt, the actor or the averaged one)
        from dprl_flight.learn.trainer import CheckpointError
        from dprl_flight.policy.export import selected_checkpoint

        if averaged:
            raise EvalError("--averaged: a run folder flies the actor its training selected; give a checkpoint "
                            "file to choose the averaged actor yourself")
        try:
            best_path, best_averaged, _ = selected_checkpoint(path)
        except CheckpointError as exc:
            raise EvalError(str(exc)) from None
        policy, bind = load_policy(str(best_path), overrides, averaged=best_averaged)
        policy.name = path.name + "-selected"
        return policy, bind
    if not path.is_file():
        raise EvalError(f"{spec}: no such policy file (or name: {', '.join(NAMED)})")
    if path.suffix == ".onnx":
        from dprl_flight.policy.runtime import ContractError, PolicyRuntime

        try:
            runtime = PolicyRuntime(path)
        except ContractError as exc:
            raise EvalError(str(exc)) from None
        cfg = _config(eval_config(runtime.cfg), overrides)
        return Policy(path.stem, "onnx", cfg, lambda obs, priv: runtime.act_batch(obs["depth"], obs["state"]),
                      str(path)), None
    if path.suffix == ".pt":
        from dprl_flight.learn.td3 import ActionScale, policy_actions
        from dprl_flight.learn.trainer import CheckpointError
        from dprl_flight.policy.export import actor_from_checkpoint

        try:
            actor, trained, run_id = actor_from_checkpoint(path, averaged=averaged)
        except CheckpointError as exc:
            raise EvalError(str(exc)) from None
        cfg = _config(eval_config(trained), overrides)
        scale = ActionScale(trained)
        return Policy(path.parent.name + ("-averaged" if averaged else ""), "checkpoint", cfg,
                      lambda obs, priv: policy_actions(actor, obs["depth"], obs["state"], scale), str(path)), None
    raise EvalError(f"{spec}: a policy is an .onnx file, a .pt checkpoint or one of {', '.join(NAMED)}")


def _config(cfg: Config, overrides) -> Config:
    try:
        return apply_overrides(cfg, list(overrides)).validate()
    except ConfigError as exc:
        raise EvalError(str(exc)) from None


# --------------------------------------------------------------------------------------------------- episodes


def metrics(episodes: list[dict], policy: Policy | None = None) -> dict:
    """SR with its 95 % Wilson interval, ASSE, AER, the end rates, clearance, path length and speeds (successes),
    and the policy's inference time per decision."""
    n = len(episodes)
    if n == 0:
        raise EvalError("no episodes to score")
    ok = [e for e in episodes if e["end"] == "success"]
    mean = lambda xs: float(np.mean(xs)) if len(xs) else float("nan")  # noqa: E731
    # the paper's metrics, the end rates and the clearance as the trainer computes them
    out = summarize([(e["end"], e["steps"], e["return"], e["closest"]) for e in episodes])
    out.update(successes=len(ok), sr_95=list(wilson_interval(len(ok), n)))
    out["path_length"] = mean([e["path_length"] for e in ok])
    out["mean_speed"] = mean([e["mean_speed"] for e in ok])
    out["max_speed"] = max([e["max_speed"] for e in ok], default=float("nan"))
    if policy is not None and policy.decisions:
        out["inference_ms_per_decision"] = 1000.0 * policy.inference_s / policy.decisions
        out["inference_ms_per_batch"] = 1000.0 * policy.inference_s / policy.calls
    return out


def paired_sr_difference(a: list[dict], b: list[dict]) -> dict:
    """SR(b) - SR(a) over the episodes both have (keyed by world, k), with its 95 % interval."""
    key = lambda e: (e["world"], e["k"])  # noqa: E731
    common = sorted(set(map(key, a)) & set(map(key, b)))
    if not common:
        raise EvalError("the two evaluations share no episode (different worlds or episode counts)")
    ea, eb = {key(e): e for e in a}, {key(e): e for e in b}
    d, lo, hi = paired_difference([float(ea[k]["end"] == "success") for k in common],
                                  [float(eb[k]["end"] == "success") for k in common])
    return {"episodes": len(common), "difference": d, "difference_95": [lo, hi]}


PROGRESS_DELAY_S = 2.0
"""An evaluation shows a progress bar once it has run this long (a short one stays quiet)."""


class _Progress:
    """run_episodes' observer that counts the episodes that count (a drone's first `wanted`, as run_episodes keeps
    them) on a tqdm bar on stderr, shown after PROGRESS_DELAY_S; it passes every call on to `inner` (--live's
    observer, or None) and, like it, only reads."""

    def __init__(self, worlds: list[World], episodes_per_world: int, inner, desc: str, batch: int = 20) -> None:
        import sys

        from tqdm import tqdm

        drones, copies = batch_layout(worlds, episodes_per_world, batch)
        share = -(-episodes_per_world // copies)
        # as run_episodes: the last copies of a world may fly fewer episodes (or none: clipped at 0)
        self.wanted = np.clip([episodes_per_world - (i % copies) * share for i in range(len(drones))], 0, share)
        self.done = np.zeros(len(drones), dtype=np.int64)
        self.inner = inner
        tty = sys.stderr.isatty()
        # off a terminal (a log file, a pipe) a refresh every 10 s, not a stream of carriage returns
        self.bar = tqdm(total=len(worlds) * episodes_per_world, desc=desc, unit="episode", delay=PROGRESS_DELAY_S,
                        mininterval=0.5 if tty else 10.0, dynamic_ncols=tty, file=sys.stderr, leave=False)

    def started(self, env) -> None:
        if self.inner is not None:
            self.inner.started(env)

    def before_step(self, env, actions) -> None:
        if self.inner is not None:
            self.inner.before_step(env, actions)

    def after_step(self, env, result) -> None:
        if self.inner is not None:
            self.inner.after_step(env, result)
        ended = np.asarray(result[2]) | np.asarray(result[3])
        if ended.any():
            self.done[ended] += 1
            self.bar.update(int(np.minimum(self.done, self.wanted).sum()) - self.bar.n)

    def close(self) -> None:
        self.bar.close()
        if self.inner is not None:
            self.inner.close()


def evaluate(policy: Policy, bind, worlds: list[World], episodes_per_world: int, seed: int,
             record: bool = False, live=None, progress: bool = False) -> tuple[dict, list]:
    """Run the episodes and score them. `live`: a dprl_flight.eval.live.LiveEvaluation that watches the batch as it
    runs (it only reads the simulator's state: the episodes and metrics are those of a run without it).
    `progress`: a progress bar of the episodes on stderr, once the evaluation has run PROGRESS_DELAY_S."""
    if bind is not None:
        bind(batch_layout(worlds, episodes_per_world)[0])  # a planner on the map needs each drone's world
    observer = _Progress(worlds, episodes_per_world, live, policy.name) if progress else live
    t0 = time.perf_counter()
    try:
        episodes = run_episodes(policy, policy.cfg, worlds, episodes_per_world, seed, record=record,
                                observer=observer)
    finally:
        if observer is not None:
            observer.close()
    m = metrics(episodes, policy)
    if policy.stats is not None:
        m["planner"] = policy.stats()
    m["wall_s"] = round(time.perf_counter() - t0, 2)
    return m, episodes


# ---------------------------------------------------------------------------------------------------- reports


def episodes_json(episodes: list[dict]) -> list[dict]:
    """Episodes without their arrays (for JSON)."""
    return [{k: v for k, v in e.items() if k not in ("trajectory", "speeds", "ticks")} for e in episodes]


def _fmt(v, pct: bool = False, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{100 * v:.{digits}f} %" if pct else f"{v:.{digits}f}"


def markdown_row(name: str, m: dict) -> str:
    return (f"| {name} | {_fmt(m['sr'], True)} [{_fmt(m['sr_95'][0], True)}, {_fmt(m['sr_95'][1], True)}] | "
            f"{_fmt(m['asse'])} | {_fmt(m['aer'])} | {_fmt(m['crash_rate'], True)} | "
            f"{_fmt(m['out_of_area_rate'], True)} | {_fmt(m['timeout_rate'], True)} | "
            f"{_fmt(m['clearance'], digits=2)} | "
            f"{_fmt(m['path_length'])} | {_fmt(m['mean_speed'], digits=2)} / {_fmt(m['max_speed'], digits=2)} | "
            f"{_fmt(m.get('inference_ms_per_decision'), digits=3)} |")


MARKDOWN_HEAD = ("| policy | SR [95 %] | ASSE | AER | crash | out of area | timeout | clearance (m) | path (m) | "
                 "speed mean / max (m/s) | inference (ms / decision) |\n|---|---|---|---|---|---|---|---|---|---|---|")


def write_report(out: Path, name: str, policy: Policy, m: dict, episodes: list, worlds: list[World], meta: dict,
                 figure: bool = True) -> dict:
    """OUT/<name>.json (metrics, meta, per-episode rows), OUT/<name>.md and OUT/<name>.png."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {"policy": policy.name, "kind": policy.kind, "source": policy.source, "meta": meta, "metrics": m,
           "episodes": episodes_json(episodes)}
    (out / f"{name}.json").write_text(json.dumps(doc, indent=1, allow_nan=True) + "\n")
    md = (f"# {policy.name} on {meta['worlds']}\n\n{m['episodes']} episodes ({meta['episodes_per_world']} per world, "
          f"{meta['num_worlds']} worlds), seed {meta['seed']}; intervals 95 % (Wilson).\n\n{MARKDOWN_HEAD}\n"
          f"{markdown_row(policy.name, m)}\n")
    (out / f"{name}.md").write_text(md)
    if figure:
        from dprl_flight.eval.plots import plot_evaluation

        plot_evaluation(worlds, episodes, out / f"{name}.png", title=f"{policy.name} on {meta['worlds']}: SR "
                        f"{100 * m['sr']:.1f} % of {m['episodes']}", dt=policy.cfg.dynamics.dt)
    return doc


# ------------------------------------------------------------------------------------------------ flight logs

END_TEXT = {"success": "goal reached", "crash": "crash", "out_of_area": "out of area", "timeout": "timeout"}


def setpoint_fields(action, cfg: Config) -> dict:
    """The /mavlink/setpoint a flight bridge would log for this policy action: [vx, vy, vz, yaw_rate] in the
    policy's action frame (ENU) turned into the MAVLink frame dprl-fly's link sends it in
    (dprl_flight.fly.link.MavLink.velocity_setpoint: `heading` -> MAV_FRAME_BODY_NED, `world` ->
    MAV_FRAME_LOCAL_NED; yaw rate clockwise positive), with the velocity + yaw-rate type mask."""
    from dprl_flight import frames
    from dprl_flight.fly.dialects import MAV, TYPE_MASK_VELOCITY_YAW_RATE
    from dprl_flight.observation import action_to_command

    command = action_to_command(np.asarray(action, dtype=np.float64).reshape(1, -1), cfg)[0]
    if cfg.dynamics.action_frame == "heading":
        v, mav_frame = frames.heading_to_body_ned(command[:3]), int(MAV.MAV_FRAME_BODY_NED)
    else:
        v, mav_frame = frames.enu_to_ned(command[:3]), int(MAV.MAV_FRAME_LOCAL_NED)
    return {"coordinate_frame": mav_frame, "type_mask": int(TYPE_MASK_VELOCITY_YAW_RATE), "vx": float(v[0]),
            "vy": float(v[1]), "vz": float(v[2]), "yaw_rate": float(frames.yaw_rate_enu_to_ned(command[3])),
            "source": "policy"}


def commanded_velocity_enu(action, yaw: float, cfg: Config) -> list[float]:
    """The world-frame (ENU) velocity a policy action commands at `yaw`."""
    from dprl_flight import frames
    from dprl_flight.observation import action_to_command

    command = action_to_command(np.asarray(action, dtype=np.float64).reshape(1, -1), cfg)[0]
    v = frames.heading_to_world(command[:3], yaw) if cfg.dynamics.action_frame == "heading" else command[:3]
    return [float(x) for x in v]


def _setpoint_keys() -> tuple[str, ...] | None:
    """The keys the flight log's setpoint schema allows (None: any)."""
    from dprl_flight.flightlog import writer

    return getattr(writer, "SETPOINT_KEYS", None)


def log_episode_start(log, t: int, policy: Policy, world: World, goal) -> None:
    """An evaluation episode's flight log opens with the obstacles and goal (and the camera, where the writer
    records it: /tf_static and /camera/calibration, so that Foxglove places the depth image)."""
    log.obstacles(t, world, goal=goal, goal_radius=policy.cfg.episode.accept_radius)
    if hasattr(log, "camera"):
        log.camera(t, policy.cfg.camera)


def log_episode_tick(log, t: int, policy: Policy, tick: dict) -> None:
    """One decision of an evaluation episode in dprl-fly's channels: /pose (/tf, /trajectory), /vehicle/state,
    /camera/depth, /policy/tick and the setpoint (`tick`: run_episodes(record=True)'s per-decision record)."""
    cfg = policy.cfg
    a = tick["action"]
    log.pose(t, tick["position"], tick["yaw"])
    log.vehicle_state(t, {"position_enu": np.asarray(tick["position"]).tolist(),
                          "velocity_enu": np.asarray(tick["velocity"]).tolist(), "yaw": tick["yaw"],
                          "yaw_rate": tick["yaw_rate"],
                          "commanded_velocity_enu": commanded_velocity_enu(a, tick["yaw"], cfg)})
    log.depth(t, tick["depth_m"])
    log.policy_tick(t, tick["depth_u8"], tick["state"], a)
    fields = setpoint_fields(a, cfg)
    keys = _setpoint_keys()
    if keys is None or "action_frame" in keys:  # the policy's own frame, where the schema has room for it
        fields["action_frame"] = cfg.dynamics.action_frame
    log.setpoint(t, fields)


def log_episode_end(log, t: int, end: str, position, yaw: float) -> None:
    log.pose(t, position, yaw)
    log.event(t, "end", f"evaluation episode: {END_TEXT[end]}", reason=END_TEXT[end])


def write_episode_logs(out: Path, policy: Policy, episodes: list[dict], worlds: list[World]) -> list[Path]:
    """One MCAP flight log per episode (run_episodes(record=True)), in dprl-fly's format: the obstacles and goal,
    per decision /pose, /vehicle/state, /camera/depth, /policy/tick and the setpoint, and an /events "end" entry
    with the episode's outcome, so that dprl-replay, `dprl-eval logs` and Foxglove read them as flights."""
    from dprl_flight.flightlog.writer import FlightLogWriter

    folder = out / f"{policy.name}-episodes"
    folder.mkdir(parents=True, exist_ok=True)
    dt_ns = int(round(policy.cfg.dynamics.dt * 1e9))
    t0 = 1_000_000_000  # one second: nothing in a log is stamped at 0
    paths = []
    for e in episodes:
        path = folder / f"w{e['world']:02d}-k{e['k']:03d}.mcap"
        meta = {"evaluation": episode_metadata(policy, e["world"], e["k"], e["end"])}
        with FlightLogWriter(path, metadata=meta) as log:
            log_episode_start(log, t0, policy, worlds[e["world"]], e["goal"])
            for j, tick in enumerate(e["ticks"]):
                log_episode_tick(log, t0 + j * dt_ns, policy, tick)
            log_episode_end(log, t0 + len(e["ticks"]) * dt_ns, e["end"], e["trajectory"][-1],
                            e["ticks"][-1]["yaw"] if e["ticks"] else 0.0)
        paths.append(path)
    return paths


def episode_metadata(policy: Policy, world: int, k: int, end: str | None) -> dict[str, str]:
    """The "evaluation" metadata record of an episode's flight log."""
    meta = {"policy": policy.name, "source": policy.source, "world": str(world), "episode": str(k),
            "action_frame": policy.cfg.dynamics.action_frame}
    if end is not None:
        meta["end"] = end
    return meta


def outcome_of(reason: str | None) -> str:
    """A flight log's end reason (dprl-fly's or an evaluation episode's) as an episode outcome."""
    text = (reason or "").lower()
    if text.startswith("goal reached"):
        return "success"
    if "crash" in text:
        return "crash"
    if "out of area" in text or "geofence" in text:
        return "out_of_area"
    if "timeout" in text or "max-time" in text:
        return "timeout"
    return "other"


def log_metrics(folder: Path) -> tuple[dict, list[dict]]:
    """The evaluation metrics over a folder of flight logs (real, SITL or evaluation flights): SR with its Wilson
    interval, the end rates, duration, path length, speeds and the closest approach to an obstacle."""
    from dprl_flight.flightlog.reader import read_flight_log
    from dprl_flight.flightlog.replay import flight_metrics

    files = sorted(Path(folder).rglob("*.mcap"))
    if not files:
        raise EvalError(f"{folder}: holds no .mcap flight log")
    rows = []
    for f in files:
        try:
            m = flight_metrics(read_flight_log(f))
        except Exception as exc:  # noqa: BLE001 - a damaged or foreign file is named, not a traceback
            raise EvalError(f"{f}: not a readable flight log ({type(exc).__name__}: {exc})") from None
        rows.append({"file": str(f), "end": outcome_of(m["end_reason"]), "end_reason": m["end_reason"],
                     "duration_s": m["duration_s"], "path_length_m": m["path_length_m"],
                     "mean_speed_mps": m["mean_speed_mps"], "max_speed_mps": m["max_speed_mps"],
                     "min_obstacle_distance_m": m["min_obstacle_distance_m"], "ticks": m["ticks"]})
    n = len(rows)
    ok = [r for r in rows if r["end"] == "success"]
    mean = lambda xs: float(np.mean(xs)) if len(xs) else float("nan")  # noqa: E731
    out = {"flights": n, "successes": len(ok), "sr": len(ok) / n, "sr_95": list(wilson_interval(len(ok), n))}
    for reason in ("crash", "out_of_area", "timeout", "other"):
        out[f"{reason}_rate"] = sum(r["end"] == reason for r in rows) / n
    out["duration_s"] = mean([r["duration_s"] for r in ok])
    out["path_length_m"] = mean([r["path_length_m"] for r in ok])
    out["mean_speed_mps"] = mean([r["mean_speed_mps"] for r in ok])
    out["max_speed_mps"] = max([r["max_speed_mps"] for r in ok], default=float("nan"))
    out["clearance_m"] = mean([r["min_obstacle_distance_m"] for r in ok if r["min_obstacle_distance_m"] is not None])
    return out, rows
