"""`dprl-sim`: make and inspect worlds, look through the depth camera, and benchmark the batch simulator.

    dprl-sim world  --generator paper --seed 3 --out sim/worlds/paper-3.json --png paper-3.png
    dprl-sim world  --generator forest --seed 1 --out forest-1.json --png forest-1.png
    dprl-sim world  --show sim/worlds/paper-3.json --png paper-3.png
    dprl-sim render --world sim/worlds/paper-3.json --pose 0 0 5 0.3 --noisy --png view.png --npy view.npy
    dprl-sim bench  --envs 64 --steps 300

A user mistake (a bad file, flag value, world or config) prints one line ``dprl-sim: error: <message>`` on stderr
and exits with status 2; no traceback. Every command that writes files writes the resolved config beside them
(``<stem>.config.toml`` next to the output file).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import os
import platform
import shutil
import sys
import textwrap
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from dprl_flight.cli import CliParser, argparse_message, nonneg_int, number, positive_int
from dprl_flight.config import Config, ConfigError, load_config, save_config
from dprl_flight.observation import action_to_command
from dprl_flight.sim.world import GENERATORS, WorldError

PROG = "dprl-sim"


class UsageError(Exception):
    """A user mistake the CLI reports in one line (exit status 2)."""


class _Parser(CliParser):
    """The shared one-line parser, raising UsageError (main prints it under PROG, subcommands included)."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(argparse_message(message))


class _FMT(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilog's example lines as written (descriptions are pre-wrapped) and shows --pose's four values."""

    def _format_args(self, action, default_metavar):
        if action.dest == "pose":
            return "X Y Z YAW"
        return super()._format_args(action, default_metavar)


def _wrap(text: str) -> str:
    return textwrap.fill(" ".join(text.split()), width=min(100, shutil.get_terminal_size((100, 20)).columns - 2))


@contextlib.contextmanager
def _writing(path: Path):
    """Report an OSError while writing an output file as one line naming the output."""
    try:
        yield
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {_os_message(exc)}") from None


def _add_config_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("configuration")
    g.add_argument("--config", metavar="CFG", help="config file (.toml, .yaml or .json); defaults: the paper's")
    g.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config field, e.g. --set world.num_obstacles=40 (repeatable)")


_WORLD_HELP = """
Generate a seeded world and save it as JSON (and optionally a PNG: top-down, plus a side view when the world holds
boxes, ellipsoids or raised cylinders), or draw an existing world file with --show. Generators: paper and random
(cylinders), forest (trunks, crowns, low branches, undergrowth), urban (buildings, walls with openings, poles, a
bridge or gantry to fly under) and mixed (a blend); docs/worlds.md describes them. The summary line counts each
solid kind. The resolved config is written beside the JSON (or the PNG with --show) as <stem>.config.toml.
"""

_RENDER_HELP = """
Render the depth image (metres, planar depth, clipped at camera.max_range) that the camera sees at one pose in a
world. Pose: X Y Z in metres (world frame, z up) and YAW in radians (0 = +x, counter-clockwise). Prints the min and
median depth. With --noisy the noise pipeline is applied (salt-and-pepper, Gaussian, motion blur on the uint8
encoding, decoded back to metres); the .npy then holds the noisy image and the PNG shows clean | noisy.
"""

_BENCH_HELP = """
Build NavVectorEnv with ENVS drones, warm up (numba compiles; not timed), then time STEPS batch steps with random
forward-biased actions. batch_step_ms is the mean over the timed steps (env_steps_per_s = ENVS / it). The parts
(render, noise, dynamics, reward_and_end, nearest_obstacles) are timed by calling them directly on a second env
instance for the same number of iterations and reported as per-call medians; 'rest' is batch_step_ms_median minus
the parts (action checks, state building, observation copies, autoreset). Prints one JSON object on stdout.
resets_per_1000_steps counts episode ends per 1000 drone steps; memory_per_drone_bytes sums the env's per-drone
arrays (not the worlds' cylinders, reported as world_bytes_per_drone); solids_per_world counts each solid kind
(the mean over the drones' worlds). --compare-generator GEN builds a second env on GEN's worlds and steps it
interleaved with the first on the same actions, so that both see the same machine load; its figures (steps/s, render
and nearest_obstacles medians, solids per kind) and the ratio to the first are under "compare". On a shared or
2-core machine the numbers jitter by tens of percent between runs; --threads 1 is steadier.
"""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        formatter_class=_FMT,
        description=_wrap("Simulator tools: generate and draw obstacle worlds, render the depth camera, benchmark the "
                    "batch environment."),
        epilog="examples:\n"
               "  dprl-sim world --generator paper --seed 3 --out sim/worlds/paper-3.json --png paper-3.png\n"
               "  dprl-sim world --show sim/worlds/paper-3.json --png paper-3.png\n"
               "  dprl-sim render --world sim/worlds/paper-3.json --pose 0 0 5 0 --noisy --png view.png\n"
               "  dprl-sim bench --envs 64 --steps 300\n\n"
               "'dprl-sim COMMAND --help' explains each command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    w = sub.add_parser(
        "world", formatter_class=_FMT, help="generate a world file (or draw an existing one)",
        description=_wrap(_WORLD_HELP),
        epilog="examples:\n"
               "  dprl-sim world --generator paper --seed 3 --out worlds/paper-3.json\n"
               "  dprl-sim world --generator random --seed 7 --out worlds/r7.json --png r7.png "
               "--set world.num_obstacles=40\n"
               "  dprl-sim world --generator urban --seed 2 --out worlds/u2.json --png u2.png\n"
               "  dprl-sim world --show worlds/paper-3.json --png paper-3.png",
    )
    w.add_argument("--generator", choices=GENERATORS, help="world family (default: the config's world.generator, "
                                                           "'paper')")
    w.add_argument("--seed", type=nonneg_int, help="world seed, an integer >= 0 (default: the config's seed, 0)")
    w.add_argument("--out", metavar="FILE.json", help="where to write the generated world (required unless --show)")
    w.add_argument("--show", metavar="FILE.json", help="draw this existing world file instead of generating one "
                                                       "(needs --png)")
    w.add_argument("--png", metavar="TOP.png", help="also draw the world into this PNG (from above; and from the side "
                                                    "when it holds more than ground cylinders)")
    _add_config_args(w)
    w.set_defaults(func=cmd_world)

    r = sub.add_parser(
        "render", formatter_class=_FMT, help="what the depth camera sees at one pose",
        description=_wrap(_RENDER_HELP),
        epilog="examples:\n"
               "  dprl-sim render --world worlds/paper-3.json --pose 0 0 5 0 --png view.png\n"
               "  dprl-sim render --world worlds/paper-3.json --pose 10 -4 5 1.57 --noisy --seed 1 "
               "--png pair.png --npy noisy.npy",
    )
    r.add_argument("--world", metavar="FILE.json", required=True, help="world file to render")
    r.add_argument("--pose", nargs="+", type=number, required=True,
                   help="camera pose: X Y Z YAW (metres, metres, metres, radians)")
    r.add_argument("--attitude", nargs=2, type=number, metavar=("ROLL", "PITCH"),
                   help="vehicle roll and pitch in radians (aircraft signs: roll right side down, pitch nose up) for "
                        "a body-fixed camera (camera.mount = \"body\"; implies it)")
    r.add_argument("--noisy", action="store_true", help="apply the depth noise pipeline of the config")
    r.add_argument("--seed", type=nonneg_int, help="noise seed (default: the config's seed)")
    r.add_argument("--png", metavar="OUT.png", help="write a colour-mapped picture (clean | noisy with --noisy)")
    r.add_argument("--npy", metavar="OUT.npy", help="write the image as float32 metres, shape (H, W)")
    _add_config_args(r)
    r.set_defaults(func=cmd_render)

    b = sub.add_parser(
        "bench", formatter_class=_FMT, help="time the batch environment and its parts",
        description=_wrap(_BENCH_HELP),
        epilog="examples:\n"
               "  dprl-sim bench --envs 64 --steps 300\n"
               "  dprl-sim bench --envs 8 --steps 1000 --world-generator random --threads 2 --out bench.json\n"
               "  dprl-sim bench --envs 64 --steps 300 --compare-generator mixed",
    )
    b.add_argument("--envs", type=positive_int, default=64, help="number of drones stepped as one batch (default 64)")
    b.add_argument("--steps", type=positive_int, default=300, help="timed batch steps (default 300)")
    b.add_argument("--warmup", type=nonneg_int, default=20, help="untimed warm-up steps (default 20)")
    b.add_argument("--world-generator", choices=GENERATORS, help="world family (default: the config's)")
    b.add_argument("--compare-generator", choices=GENERATORS, metavar="GEN",
                   help="also bench GEN's worlds in the same run, interleaved step by step (choices: "
                        + ", ".join(GENERATORS) + ")")
    b.add_argument("--threads", type=positive_int, help="numba threads (default: numba's, usually the core count)")
    b.add_argument("--out", metavar="FILE.json", help="also write the JSON result here")
    _add_config_args(b)
    b.set_defaults(func=cmd_bench)
    return parser


# ------------------------------------------------------------------------------------------------ helpers


def _config(args) -> Config:
    return load_config(args.config, args.overrides)


def _check_suffix(path: str | None, suffix: str, flag: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if p.suffix.lower() != suffix:
        raise UsageError(f"{flag} {path}: expected a file name ending in {suffix}")
    return p


def _config_beside(cfg: Config, out: Path) -> Path:
    path = out.with_name(out.stem + ".config.toml")
    with _writing(path):
        return save_config(cfg, path)


def _nonneg_seed(seed: int, flag: str) -> int:
    if seed < 0:
        raise UsageError(f"{flag}: expected an integer >= 0, got {seed}")
    return seed


# ----------------------------------------------------------------------------------------------- commands


def cmd_world(args) -> int:
    from dprl_flight.eval.plots import plot_world
    from dprl_flight.sim.world import generate_world, load_world, save_world

    png = _check_suffix(args.png, ".png", "--png")
    cfg = _config(args)
    if args.show is not None:
        if args.out is not None or args.generator is not None or args.seed is not None:
            raise UsageError("--show draws an existing world: it takes no --out, --generator or --seed")
        if png is None:
            raise UsageError("--show needs --png TOP.png (where to draw the world)")
        world = load_world(args.show)
        with _writing(png):
            plot_world(world, png, goal_circle_radius=cfg.world.goal_circle_radius)
        _config_beside(cfg, png)
        print(png)
        print(_summary(world, cfg))
        return 0

    out = _check_suffix(args.out, ".json", "--out")
    if out is None:
        raise UsageError("world: give --out FILE.json to generate a world, or --show FILE.json --png TOP.png")
    if args.generator is not None:
        cfg.world.generator = args.generator
    if args.seed is not None:
        cfg.seed = _nonneg_seed(args.seed, "--seed")
    world = generate_world(cfg.world.generator, cfg.seed, cfg.world)
    with _writing(out):
        save_world(world, out)
    _config_beside(cfg, out)
    print(out)
    if png is not None:
        with _writing(png):
            plot_world(world, png, goal_circle_radius=cfg.world.goal_circle_radius)
        print(png)
    print(_summary(world, cfg))
    return 0


def _kind_counts(world) -> dict[str, int]:
    """Solids per kind: every cylinder (raised ones too), the raised cylinders, boxes, raised boxes, ellipsoids."""
    return {"cylinders": len(world.cylinders), "raised_cylinders": int(np.count_nonzero(world.cylinder_base > 0.0)),
            "boxes": len(world.boxes), "raised_boxes": int(np.count_nonzero(world.boxes[:, 5] > 0.0)),
            "ellipsoids": len(world.ellipsoids)}


def _summary(world, cfg: Config) -> str:
    goal = (f"goal fixed at {[round(float(v), 2) for v in world.goal]}" if world.goal is not None
            else f"goal sampled on the {cfg.world.goal_circle_radius:g} m circle")
    n = _kind_counts(world)
    kinds = f"{n['cylinders']} cylinders"
    if world.has_extra_solids:  # a cylinder world's line is what it always was
        kinds += (f" ({n['raised_cylinders']} raised), {n['boxes']} boxes ({n['raised_boxes']} raised), "
                  f"{n['ellipsoids']} ellipsoids, {world.num_solids} solids")
    if world.mesh is not None:  # a user's site (docs/worlds.md, "mesh worlds")
        kinds += f", mesh {world.mesh} ({world.mesh_scene.num_triangles} triangles)"
    return f"{world.name or 'world'}: {kinds}, start {world.start.tolist()}, {goal}"


def cmd_render(args) -> int:
    from dprl_flight.observation import decode_depth
    from dprl_flight.sim.camera import render_depth
    from dprl_flight.sim.noise import NoiseModel
    from dprl_flight.sim.world import load_world

    if len(args.pose) != 4:
        given = " ".join(f"{v:g}" for v in args.pose)
        raise UsageError(f"--pose: expected 4 numbers X Y Z YAW, got {len(args.pose)} ({given})")
    if not np.all(np.isfinite(args.pose)):
        raise UsageError(f"--pose: expected finite numbers, got {' '.join(f'{v:g}' for v in args.pose)}")
    png = _check_suffix(args.png, ".png", "--png")
    npy = _check_suffix(args.npy, ".npy", "--npy")
    cfg = _config(args)
    world = load_world(args.world)
    x, y, z, yaw = args.pose
    inside, which = world.nearest_obstacle(np.array([x, y, z]))
    if inside[0] <= 0.0:
        solid = world.solid_name(int(which[0])) if world.has_extra_solids or world.mesh else "a cylinder"
        print(f"{PROG}: warning: the pose lies inside {solid}; the image is all zero depth", file=sys.stderr)
    elif not world.contains(np.array([x, y, z]))[0]:
        print(f"{PROG}: warning: the pose lies outside the world's flight area", file=sys.stderr)

    cam = cfg.camera
    attitude = None
    if args.attitude is not None:
        if not np.all(np.isfinite(args.attitude)):
            raise UsageError(f"--attitude: expected finite numbers, got {' '.join(f'{v:g}' for v in args.attitude)}")
        cam = dataclasses.replace(cam, mount="body")  # an attitude means a camera that tilts with the vehicle
        attitude = tuple(args.attitude)
    # every solid kind; a cylinder-only world through the cylinder kernels, as always
    clean = render_depth(world if world.has_extra_solids or world.mesh else world.cylinders, (x, y, z, yaw), cam,
                         attitude=attitude)
    image = clean
    noisy = None
    if args.noisy:
        seed = _nonneg_seed(cfg.seed if args.seed is None else args.seed, "--seed")
        noise = NoiseModel(cfg.noise, 1, [seed], camera=cfg.camera)
        clean_u8 = np.empty((1, cam.height, cam.width), dtype=np.uint8)
        noisy_u8 = np.empty_like(clean_u8)
        noise.apply_depth(np.ascontiguousarray(clean[None], dtype=np.float32), cam.max_range, clean_u8, noisy_u8)
        noisy = decode_depth(noisy_u8[0], cam.max_range)
        image = noisy

    written = []
    if npy is not None:
        with _writing(npy):
            npy.parent.mkdir(parents=True, exist_ok=True)
            np.save(npy, image.astype(np.float32))
        written.append(npy)
    if png is not None:
        from dprl_flight.eval.plots import save_depth_pair_png, save_depth_png

        with _writing(png):
            if noisy is None:
                save_depth_png(clean, png, max_range=cam.max_range, title=_pose_title(args.pose))
            else:
                save_depth_pair_png(clean, noisy, png, max_range=cam.max_range)
        written.append(png)
    stems = []
    for p in written:
        key = p.with_name(p.stem)
        if key not in stems:
            stems.append(key)
            _config_beside(cfg, p)
    for p in written:
        print(p)
    print(f"clean depth (m): min {float(clean.min()):.3f}, median {float(np.median(clean)):.3f} "
          f"({cam.height}x{cam.width}, max_range {cam.max_range:g})")
    if noisy is not None:
        print(f"noisy depth (m): min {float(noisy.min()):.3f}, median {float(np.median(noisy)):.3f}")
    return 0


def _pose_title(pose) -> str:
    x, y, z, yaw = pose
    return f"pose ({x:g}, {y:g}, {z:g}) m, yaw {yaw:g} rad"


def _per_drone_bytes(env) -> tuple[int, int]:
    """(bytes of the env's per-drone arrays, bytes of the worlds' padded cylinder arrays)."""
    groups = {
        env: ("goal", "start", "bounds", "steps", "prev_goal_distance", "start_goal_distance", "episode_return",
              "depth_u8", "clean_u8", "state", "clean_state", "obstacle_distance", "obstacle_bearing"),
        env.camera: ("depth", "profile", "ncyl", "_big", "_big_profile"),
        env.model: ("position", "velocity", "yaw", "yaw_rate", "command_world"),
        env.noise: ("states",),
    }
    total = 0
    for obj, names in groups.items():
        for name in names:
            arr = getattr(obj, name, None)
            if isinstance(arr, np.ndarray):
                total += arr.nbytes
    return total, int(env.camera.cyl.nbytes)


def _mean_kinds(worlds) -> dict[str, float]:
    counts = [_kind_counts(w) for w in worlds]
    return {k: round(float(np.mean([c[k] for c in counts])), 2) for k in counts[0]}


def cmd_bench(args) -> int:
    import numba

    from dprl_flight.sim.env import NavVectorEnv

    if args.envs < 1:
        raise UsageError(f"--envs: expected an integer >= 1, got {args.envs}")
    if args.steps < 1:
        raise UsageError(f"--steps: expected an integer >= 1, got {args.steps}")
    if args.warmup < 0:
        raise UsageError(f"--warmup: expected an integer >= 0, got {args.warmup}")
    out = _check_suffix(args.out, ".json", "--out")
    if args.threads is not None:
        if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
            raise UsageError(f"--threads: expected 1..{numba.config.NUMBA_NUM_THREADS}, got {args.threads}")
        numba.set_num_threads(args.threads)
    cfg = _config(args)
    if args.world_generator is not None:
        cfg.world.generator = args.world_generator
    n, steps = args.envs, args.steps
    d = cfg.dynamics
    rng = np.random.default_rng(cfg.seed)

    def actions() -> np.ndarray:
        a = np.empty((n, 4))
        a[:, 0] = rng.uniform(0.3, 1.0, n) * d.vxy_max  # forward-biased
        a[:, 1] = rng.uniform(-0.3, 0.3, n) * d.vxy_max
        a[:, 2] = rng.uniform(-0.2, 0.2, n) * d.vz_max
        a[:, 3] = rng.uniform(-1.0, 1.0, n) * d.yaw_rate_max
        return a[:, [0, 2, 3]] if d.action_space == "forward" else a

    env = NavVectorEnv(cfg, num_envs=n)
    env.reset(seed=cfg.seed)
    other = None
    if args.compare_generator is not None:
        other_cfg = copy.deepcopy(cfg)
        other_cfg.world.generator = args.compare_generator
        other = NavVectorEnv(other_cfg, num_envs=n)
        other.reset(seed=cfg.seed)
    for _ in range(args.warmup):
        a = actions()
        env.step(a)
        if other is not None:
            other.step(a)
    batch = [actions() for _ in range(steps)]
    resets = other_resets = 0
    step_s = np.empty(steps)
    other_s = np.zeros(steps)
    clock = time.perf_counter
    t0 = clock()
    for k, a in enumerate(batch):
        t1 = clock()
        _, _, term, trunc, _ = env.step(a)
        step_s[k] = clock() - t1
        resets += int(np.count_nonzero(term | trunc))
        if other is not None:  # interleaved: both envs see the same machine load
            t1 = clock()
            _, _, term, trunc, _ = other.step(a)
            other_s[k] = clock() - t1
            other_resets += int(np.count_nonzero(term | trunc))
    total = clock() - t0 - float(np.sum(other_s))

    # The parts, on a second instance so that the first one's episodes are not disturbed; interleaved per
    # iteration so that every part sees the same machine load, and reported as medians (robust to jitter).
    env2 = NavVectorEnv(cfg, num_envs=n)
    env2.reset(seed=cfg.seed + 1)
    max_range = cfg.camera.max_range
    poses = np.concatenate([env2.model.position, env2.model.yaw[:, None]], axis=1)
    clipped = action_to_command(np.clip(batch[0], env2._low, env2._high), cfg)

    def render():
        env2.camera.render(poses)

    def noise():
        env2.noise.apply_depth(env2.camera.depth, max_range, env2.clean_u8[:, 0], env2.depth_u8[:, 0])
        env2.noise.apply_state(env2.clean_state)

    def dynamics():
        env2.model.step(clipped)

    def reward():
        env2._reward_and_end()

    def nearest():
        env2._nearest_obstacles()

    fns = {"render": render, "noise": noise, "dynamics": dynamics, "reward_and_end": reward,
           "nearest_obstacles": nearest}
    other_fns = {}
    if other is not None:
        other2 = NavVectorEnv(other.cfg, num_envs=n)
        other2.reset(seed=cfg.seed + 1)
        other_poses = np.concatenate([other2.model.position, other2.model.yaw[:, None]], axis=1)
        other_fns = {"render": lambda: other2.camera.render(other_poses),
                     "nearest_obstacles": other2._nearest_obstacles}
    for fn in [*fns.values(), *other_fns.values()]:
        fn()  # compile / warm caches
    part_s = {name: np.empty(steps) for name in fns}
    other_part_s = {name: np.empty(steps) for name in other_fns}
    for k in range(steps):
        for name, fn in fns.items():
            t1 = clock()
            fn()
            part_s[name][k] = clock() - t1
        for name, fn in other_fns.items():
            t1 = clock()
            fn()
            other_part_s[name][k] = clock() - t1
    parts = {name: float(np.median(v)) * 1e3 for name, v in part_s.items()}
    step_median_ms = float(np.median(step_s)) * 1e3
    parts["rest"] = step_median_ms - sum(parts.values())
    batch_ms = total / steps * 1e3
    per_drone, worlds = _per_drone_bytes(env)
    result = {
        "envs": n,
        "steps": steps,
        "env_steps_per_s": round(n * steps / total, 1),
        "batch_step_ms": round(batch_ms, 4),
        "batch_step_ms_median": round(step_median_ms, 4),
        "parts_ms": {k: round(v, 4) for k, v in parts.items()},
        "resets_per_1000_steps": round(1000.0 * resets / (n * steps), 3),
        "memory_per_drone_bytes": int(round(per_drone / n)),
        "world_bytes_per_drone": int(round(worlds / n)),
        "numba_threads": int(numba.get_num_threads()),
        "world_generator": cfg.world.generator,
        "solids_per_world": _mean_kinds(env.worlds),
        "render_mode": cfg.camera.render,
        "dynamics_backend": cfg.dynamics.backend,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version(),
                    "numpy": np.__version__, "numba": numba.__version__},
    }
    if other is not None:
        other_rate = n * steps / float(np.sum(other_s))
        other_parts = {name: float(np.median(v)) * 1e3 for name, v in other_part_s.items()}
        result["compare"] = {
            "world_generator": other.cfg.world.generator,
            "env_steps_per_s": round(other_rate, 1),
            "ratio_env_steps_per_s": round(other_rate / result["env_steps_per_s"], 3),
            "batch_step_ms_median": round(float(np.median(other_s)) * 1e3, 4),
            "parts_ms": {k: round(v, 4) for k, v in other_parts.items()},
            "ratio_parts": {k: round(v / parts[k], 3) for k, v in other_parts.items()},
            "resets_per_1000_steps": round(1000.0 * other_resets / (n * steps), 3),
            "solids_per_world": _mean_kinds(other.worlds),
        }
    text = json.dumps(result)
    if out is not None:
        with _writing(out):
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(result, indent=2) + "\n")
        _config_beside(cfg, out)
    print(text)
    return 0


# --------------------------------------------------------------------------------------------------- main


def _fail(message: str) -> int:
    message = " ".join(str(message).split())  # one line, always
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def _os_message(exc: OSError) -> str:
    where = exc.filename if exc.filename is not None else ""
    what = exc.strerror or str(exc)
    return f"{where}: {what}" if where else what


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        return _fail(exc)
    except SystemExit as exc:  # --help, --version: argparse printed and wants to exit
        return exc.code if isinstance(exc.code, int) else 0
    if args.command is None:
        return _fail("choose a command: world, render or bench (see dprl-sim --help)")
    try:
        return int(args.func(args))
    except (UsageError, WorldError, ConfigError) as exc:
        return _fail(exc)
    except OSError as exc:
        return _fail(_os_message(exc))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
