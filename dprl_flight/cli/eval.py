"""dprl-eval: how good is a policy? Batched, paired evaluation episodes with the paper's metrics and a figure.

    dprl-eval POLICY --worlds FILE.json|DIR|GENERATOR:SEEDS [--episodes N] [--seed S] --out DIR
              [--averaged] [--set KEY=VALUE ...]
    dprl-eval compare NAME=POLICY [NAME=POLICY ...] [--train-world FILE.json] [--random-worlds SPEC]
              [--episodes N] [--seed S] --out DIR
    dprl-eval logs DIR [--out OUT]          the same metrics over a folder of flight logs (real, SITL, evaluation)
    dprl-eval POLICY --worlds ... --out DIR --live [HOST:]PORT [--live-episode [W:]K] [--live-rate R]
    dprl-eval POLICY --worlds ... --out DIR --through bridge [--autopilot ardupilot|px4] [--jobs N]
    dprl-eval POLICY --worlds FILE.json --out DIR --through ardupilot|px4 [--firmware PATH] [--goals N]
              [--radius R] [--jobs N] [--max-time S] [--noisy-depth]

POLICY: an exported actor (.onnx, run by the same onnxruntime policy runtime as dprl-fly), a dprl-train checkpoint
(.pt; --averaged for its averaged actor), or a name: `pretrained` (the shipped model, models/pretrained.onnx),
`planner` (the map-building planner: it sees only the noisy depth and noisy state, builds its map as it flies),
`map-planner` (the full-map planner, privileged: an upper reference). A learned policy flies in the config it was
trained with (camera, noise, action contract: read from the model or checkpoint), without domain randomisation;
--set may change the world, episode and dynamics backend, not that contract.

Episodes: --episodes per world (compare: per world set, default 30 as in the paper), all in one batch (each
world's episodes spread over copies of it). With the same worlds and --seed, episode (world, k) has the same goal and
noise draws for every policy: `compare` reports paired SR differences.
Writes DIR/<name>.json (metrics with the SR's 95 % Wilson interval, per-episode rows), DIR/<name>.md and
DIR/<name>.png (top-down trajectories of the first world, successes blue, failures red with the failure point;
altitude and speed over time). --log-mcap also writes each episode as an MCAP flight log in dprl-fly's format
(DIR/<name>-episodes/wWW-kKKK.mcap: dprl-replay, `dprl-eval logs` and Foxglove read them as flights). `compare`
also writes DIR/table3.md: the paper's Table 3 layout (AER / ASSE / SR in the training world and in random worlds)
beside the paper's own numbers.

--live serves the evaluation while it runs on a Foxglove WebSocket server (a bare port binds to 127.0.0.1; HOST:PORT
binds there: an unauthenticated server on that network): every episode of the batch on /eval/drones (an arrow per
episode, "world<w>-ep<k>", coloured flying / reached / crashed / out of area / timeout) and one chosen episode
(--live-episode, default the first; K alone is episode K of world 0) with the flight log's channels. The simulation
is held to --live-rate x real time (default 1) while that episode flies, then runs at full speed; --live-rate 0
never waits. The results are those of a run without --live. See dprl_flight/eval/live.py and docs/foxglove.md.

--through bridge flies every episode a second time through the deployment path: dprl-fly's Bridge (take-off, ALIGN,
safety layer, policy runtime, depth at the reported pose, MAVLink both ways) against the dprl-sitl vehicle of
--autopilot, in-process and lock-step (no sockets, no real time; dprl_flight/eval/bridge_eval.py), same world and goal
as the batch episode. DIR/<name>-bridge.json and .md: both SRs, their paired difference with its 95 % interval, the
episodes where they disagree (with --log-mcap, each bridge flight's log in DIR/<name>-bridge-episodes/).

--through ardupilot | px4 flies the policy (an .onnx file or pretrained) in real time through dprl-fly against real
autopilot SITL firmware, a fresh process per flight (dprl_flight/eval/firmware_eval.py): the binary from --firmware
or DPRL_ARDUPILOT_SITL / DPRL_PX4_SITL (dprl_flight/sitl/firmware.py; docs/flying.md builds them). No batch
evaluation: --goals N goals (default 12) on the circle of --radius R metres (default 65) around the start of the one
world file --worlds names, the first due north, every 360/N deg, at the start's height; --max-time S seconds of
policy flight each (default 90); --noisy-depth renders the depth with the training noise (the shipped policy needs
it); --jobs N ArduCopter instances side by side (distinct -I; default 2), PX4 one at a time (its ports are fixed).
A flight reached its goal when dprl-fly ended it "goal reached" with exit 0 and its track never came within the
crash distance (1 m) of an obstacle (the firmware does not see the world's). DIR/<name>-<autopilot>.json and .md:
per flight the goal bearing, exit code and its name, the reason, reached or not, the closest obstacle, the flight
time and the log; reached / total with its 95 % Wilson interval. Each flight's MCAP log, dprl-fly's output and the
firmware's in DIR/<name>-<autopilot>-flights/. ArduCopter's EKF takes ~40 s per flight before take-off.

Limits (a mistyped size must not run for days or fill the memory; --force runs beyond them): at most MAX_WORLDS
(1 000) worlds in a world set, MAX_EPISODES (20 000) episodes in one evaluation (worlds x --episodes: every episode is
kept in memory until the report, ~5-15 kB each; 20 000 take ~7 minutes on two cores), MAX_LOGGED_EPISODES (100) with
--log-mcap (each keeps its depth frames, up to ~20 MB, until its log is written) and MAX_JOBS (64) --jobs. An
evaluation that runs longer than a few seconds shows a progress bar on stderr.

Exit status: 0 done, 2 a user mistake (bad policy, world set, override, flag, a size beyond the limits, a taken
--live port), printed as one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dprl_flight.cli import CliParser, nonneg_int, nonneg_number, positive_int, positive_number

PROG = "dprl-eval"
FIRMWARE_MODES = ("ardupilot", "px4")
FIRMWARE_FLAGS = ("firmware", "goals", "radius", "max_time")
MAX_WORLDS = 1000
MAX_EPISODES = 20_000
MAX_LOGGED_EPISODES = 100
MAX_JOBS = 64
MAX_FLIGHTS = 100  # --through ardupilot|px4: real-time flights, a minute or two each

EXAMPLES = """examples:
  dprl-eval pretrained --worlds paper:3024-3033 --episodes 10 --out eval/pretrained
  dprl-eval runs/fast/checkpoint.pt --averaged --worlds sim/worlds/paper_train.json --episodes 100 --out eval/fast
  dprl-eval planner --worlds random:0-9 --episodes 10 --out eval/planner --set camera.width=50 --set camera.height=40
  dprl-eval compare DPRL=pretrained TD3=runs/td3/checkpoint.pt planner=planner --out eval/table3
  dprl-eval pretrained --worlds paper:3024 --episodes 3 --out eval/logged --log-mcap && dprl-eval logs eval/logged
  dprl-eval pretrained --worlds paper:3024-3025 --episodes 4 --out eval/live --live 8765    # ws://127.0.0.1:8765
  dprl-eval pretrained --worlds sim/worlds/paper_train.json --episodes 100 --out eval/parity --through bridge
  DPRL_ARDUPILOT_SITL=.../arducopter dprl-eval pretrained --worlds sim/worlds/paper_train.json --noisy-depth \\
      --through ardupilot --jobs 3 --out eval/firmware        # 12 goals on the 65 m circle, real time
"""


def _eval_parser() -> argparse.ArgumentParser:
    p = CliParser(prog=PROG, description=__doc__, epilog=EXAMPLES,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", help="an .onnx file, a .pt checkpoint, a run folder (its selected policy), or "
                                  "pretrained | planner | map-planner")
    p.add_argument("--worlds", required=True, help="FILE.json, a folder of them, or GENERATOR:SEEDS (paper, random, forest, urban, mixed; "
                                                     "SEEDS like 0-9 or 3,5,8)")
    _common(p)
    p.add_argument("--live", metavar="[HOST:]PORT", help="serve the evaluation live to Foxglove (bare port: loopback)")
    p.add_argument("--live-episode", default="0:0", metavar="[W:]K",
                   help="--live: the episode served in full, episode K of world W (default 0:0, the first)")
    p.add_argument("--live-rate", type=nonneg_number, default=1.0, metavar="R",
                   help="--live: x real time while that episode flies (default 1; 0: no waiting)")
    p.add_argument("--through", choices=("bridge", *FIRMWARE_MODES),
                   help="bridge: also fly every episode through the deployment path (dprl-fly's bridge against the "
                        "dprl-sitl vehicle, lock-step in-process) and report both SRs paired; ardupilot | px4: "
                        "instead, real-time flights through dprl-fly against real SITL firmware (an .onnx policy or "
                        "pretrained)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="--through bridge: the vehicle's autopilot dialect (default ardupilot)")
    p.add_argument("--jobs", type=positive_int, help="--through bridge: episodes flown side by side (default 2); "
                   "--through ardupilot: ArduCopter instances side by side (default 2; PX4: one at a time)")
    fwg = p.add_argument_group("--through ardupilot | px4 (real firmware, real time)")
    fwg.add_argument("--firmware", metavar="PATH", help="the SITL binary (default: $DPRL_ARDUPILOT_SITL or "
                     "$DPRL_PX4_SITL)")
    fwg.add_argument("--goals", type=positive_int, help="goals on the circle, the first due north (default 12)")
    fwg.add_argument("--radius", type=positive_number, help="the circle's radius around the start, m (default 65)")
    fwg.add_argument("--max-time", type=positive_number, help="seconds of policy flight per goal (default 90)")
    fwg.add_argument("--noisy-depth", action="store_true", help="the training noise on the rendered depth (the "
                     "shipped policy was trained on it)")
    return p


def _live_episode(text: str) -> tuple[int, int]:
    from dprl_flight.eval.evaluate import EvalError

    w, sep, k = text.partition(":")
    if not sep:
        w, k = "0", w
    try:
        out = int(w), int(k)
    except ValueError:
        raise EvalError(f"--live-episode: {text!r} is not [W:]K (episode K of world W, e.g. 0:3)") from None
    if min(out) < 0:
        raise EvalError(f"--live-episode: {text!r}: world and episode count from 0")
    return out


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=positive_int, default=10, help="episodes per world (default 10)")
    p.add_argument("--seed", type=nonneg_int, default=12345, help="evaluation seed: goals and noise draws (default 12345)")
    p.add_argument("--out", type=Path, required=True, help="folder for the JSON, Markdown and PNG reports")
    p.add_argument("--averaged", action="store_true", help="a checkpoint's averaged actor (train.actor_ema)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override (world, episode, dynamics backend; repeatable)")
    p.add_argument("--no-figure", action="store_true", help="skip the PNG")
    p.add_argument("--log-mcap", action="store_true", help="write every episode as an MCAP flight log")
    p.add_argument("--force", action="store_true", help=f"run sizes beyond the limits ({MAX_WORLDS} worlds, "
                   f"{MAX_EPISODES} episodes, {MAX_LOGGED_EPISODES} with --log-mcap, {MAX_JOBS} --jobs; see above)")


def _compare_parser() -> argparse.ArgumentParser:
    p = CliParser(prog=f"{PROG} compare", description="The paper's Table 3 for several policies: "
                  "each evaluated in the training world and in random worlds, on the same episodes.",
                  formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policies", nargs="+", help="NAME=POLICY (POLICY as for dprl-eval)")
    p.add_argument("--train-world", default="sim/worlds/paper_train.json", help="the training world (default: "
                   "sim/worlds/paper_train.json)")
    p.add_argument("--random-worlds", default="random:0-9", help="the random worlds (default random:0-9)")
    _common(p)
    p.set_defaults(episodes=30)
    for action in p._actions:
        if action.dest == "episodes":
            action.help = "episodes per world set, spread over its worlds (default 30, as the paper)"
    return p


def _meta(args, spec: str, worlds) -> dict:
    return {"worlds": spec, "num_worlds": len(worlds), "episodes_per_world": args.episodes, "seed": args.seed,
            "overrides": list(args.overrides), "command": " ".join([PROG, *sys.argv[1:]])}


def _line(name: str, m: dict) -> str:
    lo, hi = m["sr_95"]
    return (f"{name}: SR {100 * m['sr']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] of {m['episodes']}, crash "
            f"{100 * m['crash_rate']:.1f} %, ASSE {m['asse']:.0f}, AER {m['aer']:.1f}, {m['wall_s']} s")


def _within(size: int, limit: int, what: str, why: str, force: bool) -> None:
    """Refuse `size` beyond `limit` (the module docstring's limits) unless --force, in one line naming the flag."""
    if size > limit and not force:
        from dprl_flight.eval.evaluate import EvalError

        raise EvalError(f"{what}, more than the limit of {limit} ({why}); --force runs it anyway")


def _check_sizes(args, world_specs: list[str], per_set: bool = False) -> None:
    """The limits, checked on counts (world_set_size expands no seed range) before anything is loaded or built.
    per_set: `compare`'s --episodes, spread over each world set's worlds."""
    from dprl_flight.eval.evaluate import world_set_size

    for spec in world_specs:
        worlds = world_set_size(spec)
        flag = "--worlds" if not per_set else ("--train-world" if spec == args.train_world else "--random-worlds")
        _within(worlds, MAX_WORLDS, f"{flag} {spec}: {worlds} worlds", "each is generated or read before the first "
                "episode", args.force)
        if worlds == 0:
            continue  # load_world_set says why
        total = max(1, round(args.episodes / worlds)) * worlds if per_set else args.episodes * worlds
        _within(total, MAX_EPISODES, f"--episodes {args.episodes}: {total} episodes in {worlds} "
                f"world{'s' if worlds > 1 else ''}", "each is kept in memory until the report", args.force)
        if getattr(args, "log_mcap", False):
            _within(total, MAX_LOGGED_EPISODES, f"--log-mcap: {total} episodes to log", "each keeps its depth frames "
                    "in memory until its log is written", args.force)
    if getattr(args, "through", None) == "bridge":
        _within(args.jobs, MAX_JOBS, f"--jobs {args.jobs}", "a process each", args.force)


def run_eval(args) -> int:
    from dprl_flight.eval.evaluate import EvalError, evaluate, load_policy, load_world_set, write_report

    if args.through in FIRMWARE_MODES:
        return run_through_firmware(args)
    given = [f"--{f.replace('_', '-')}" for f in (*FIRMWARE_FLAGS, "noisy_depth") if getattr(args, f)]
    if given:
        raise EvalError(f"{', '.join(given)}: go with --through ardupilot or px4 (real firmware flights)")
    if args.jobs is None:
        args.jobs = 2
    _check_sizes(args, [args.worlds])
    if args.through == "bridge":
        _bridge_policy_file(args.policy)  # refused before the batch evaluation runs

    if args.live is None:
        if args.live_episode != "0:0" or args.live_rate != 1.0:
            raise EvalError("--live-episode and --live-rate go with --live")
        server = None
    else:
        from dprl_flight.flightlog.live import LiveServer, LiveServerError

        episode = _live_episode(args.live_episode)
        if not args.live_rate >= 0:
            raise EvalError(f"--live-rate must be >= 0, got {args.live_rate}")
        try:
            server = LiveServer(args.live, name="dprl-eval")  # before the work: a taken port fails at once
        except LiveServerError as exc:
            raise EvalError(str(exc)) from None
        print(f"live: {server.url} (Foxglove: Open connection -> Foxglove WebSocket)", flush=True)
    try:
        policy, bind = load_policy(args.policy, args.overrides, averaged=args.averaged)
        worlds = load_world_set(args.worlds, policy.cfg)
        live = None
        if server is not None:
            from dprl_flight.eval.live import LiveEvaluation

            try:
                live = LiveEvaluation(server, policy, worlds, args.episodes, episode=episode, rate=args.live_rate)
            except ValueError as exc:
                raise EvalError(str(exc)) from None
        m, episodes = evaluate(policy, bind, worlds, args.episodes, args.seed, record=args.log_mcap, live=live,
                               progress=True)
        if live is not None:
            print(f"live: served {live.scenes} scene updates of {live.n} drones and episode world "
                  f"{live.episode[0]} k {live.episode[1]}", flush=True)
    finally:
        if server is not None:
            server.stop()
    write_report(args.out, policy.name, policy, m, episodes, worlds, _meta(args, args.worlds, worlds),
                 figure=not args.no_figure)
    print(_line(policy.name, m))
    if args.through == "bridge":
        _through_bridge(args, policy, m, episodes, worlds)
    if args.log_mcap:
        from dprl_flight.eval.evaluate import write_episode_logs

        paths = write_episode_logs(args.out, policy, episodes, worlds)
        print(f"wrote {len(paths)} flight logs to {paths[0].parent}")
    print(f"wrote {args.out}/{policy.name}.{{json,md{'' if args.no_figure else ',png'}}}")
    return 0


def _bridge_policy_file(spec: str, mode: str = "bridge") -> Path:
    from dprl_flight.eval.evaluate import EvalError
    from dprl_flight.policy.runtime import SHIPPED_MODELS, policy_path

    if spec in SHIPPED_MODELS:
        return policy_path(spec)
    if spec.endswith(".onnx") and Path(spec).is_file():
        return Path(spec)
    raise EvalError(f"--through {mode}: {spec!r} is not an exported actor; the bridge flies .onnx files (dprl-export "
                    "onnx RUN --out actor.onnx) or a shipped model's name (models/README.md)")


def run_through_firmware(args) -> int:
    """--through ardupilot | px4: real-time flights against real SITL firmware (dprl_flight.eval.firmware_eval)."""
    from dprl_flight.eval import firmware_eval as fe
    from dprl_flight.eval.evaluate import EvalError
    from dprl_flight.policy.runtime import SHIPPED_MODELS
    from dprl_flight.sim.world import GENERATORS

    mode = args.through
    if args.log_mcap or args.live is not None or args.averaged:
        raise EvalError(f"--through {mode}: --log-mcap, --live and --averaged are for the batch evaluation (every "
                        "firmware flight keeps its log)")
    spec = args.worlds
    if any(spec.startswith(g + ":") for g in GENERATORS):
        raise EvalError(f"--through {mode}: --worlds {spec} is a world generator; real-time firmware flights go in "
                        "one world file (--worlds FILE.json)")
    if Path(spec).is_dir():
        raise EvalError(f"--through {mode}: --worlds {spec} is a folder of worlds; real-time firmware flights go in "
                        "one world file (--worlds FILE.json)")
    if not Path(spec).is_file():
        raise EvalError(f"--through {mode}: --worlds {spec}: no such world file")
    policy = _bridge_policy_file(args.policy, mode)
    if not policy.is_file():
        raise EvalError(f"{args.policy}: {policy} is missing from this checkout")
    goals = args.goals or 12
    _within(goals, MAX_FLIGHTS, f"--goals {goals}", "real-time flights, a minute or two each", args.force)
    jobs = args.jobs or (2 if mode == "ardupilot" else 1)
    _within(jobs, MAX_JOBS, f"--jobs {jobs}", "a firmware process each", args.force)
    if mode == "px4" and jobs > 1:
        print(f"{PROG}: note: --through px4 flies one goal at a time (PX4 SITL's UDP ports are fixed); --jobs {jobs} "
              "is not used", file=sys.stderr)
        jobs = 1
    try:
        binary = fe.firmware_binary(mode, args.firmware)
        name = args.policy if args.policy in SHIPPED_MODELS else policy.stem
        report = fe.run_firmware_eval(policy, Path(spec), mode, binary, args.out, name, goals=goals,
                                      radius=args.radius or 65.0, jobs=jobs, max_time=args.max_time or 90.0,
                                      noisy_depth=args.noisy_depth,
                                      meta={"command": " ".join([PROG, *sys.argv[1:]])})
    except (fe.FirmwareEvalError, ValueError) as exc:
        raise EvalError(str(exc)) from None
    lo, hi = report["sr_95"]
    stem = args.out / f"{name}-{mode}"
    print(f"{name} through real {mode} firmware: {report['reached']} / {report['flights']} goals reached "
          f"[{100 * lo:.1f} %, {100 * hi:.1f} %], {report['collisions']} collisions, {report['wall_s']} s")
    for f in report["failures"]:
        print(f"  {f['tag']}: {f['reason']}")
    print(f"wrote {stem}.json, {stem}.md and the flight logs in {stem}-flights/")
    return 0


def _through_bridge(args, policy, batch_metrics: dict, episodes: list, worlds) -> None:
    """Every batch episode again through the bridge; DIR/<name>-bridge.{json,md} with the paired report."""
    import time

    from tqdm import tqdm

    from dprl_flight.eval.bridge_eval import paired_report, run_bridge_episodes

    path = _bridge_policy_file(args.policy)
    log_dir = args.out / f"{policy.name}-bridge-episodes" if args.log_mcap else None
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=len(episodes), desc="through the bridge", unit="episode", disable=None)
    t0 = time.perf_counter()
    rows = run_bridge_episodes(path, worlds, episodes, autopilot=args.autopilot, dynamics=policy.cfg.dynamics,
                               seed=args.seed, jobs=args.jobs, log_dir=log_dir,
                               progress=lambda done, total: bar.update(done - bar.n))
    bar.close()
    report = paired_report(episodes, rows)
    report.update(autopilot=args.autopilot, dynamics=policy.cfg.dynamics.backend, jobs=args.jobs,
                  batch_wall_s=batch_metrics["wall_s"], bridge_wall_s=round(time.perf_counter() - t0, 1),
                  policy=str(path), meta=_meta(args, args.worlds, worlds), episodes=rows)
    out = args.out / f"{policy.name}-bridge.json"
    out.write_text(json.dumps(report, indent=1, default=float))
    d = report["bridge_minus_batch"]
    lo, hi = d["difference_95"]
    lines = [f"# {policy.name} through the bridge ({args.autopilot}, {report['dynamics']} dynamics)", "",
             "| path | SR | episodes | wall-clock |", "|---|---|---|---|",
             f"| batch simulator | {100 * report['batch']['sr']:.1f} % | {report['batch']['episodes']} | "
             f"{report['batch_wall_s']} s |",
             f"| deployment path (bridge + dprl-sitl, lock-step) | {100 * report['bridge']['sr']:.1f} % | "
             f"{report['bridge']['episodes']} | {report['bridge_wall_s']} s ({args.jobs} jobs) |", "",
             f"Bridge - batch: {100 * d['difference']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}] over "
             f"{d['episodes']} paired episodes. Bridge ends: {report['bridge_ends']}.", "",
             "| world | k | batch | bridge | bridge's reason |", "|---|---|---|---|---|",
             *[f"| {e['world']} | {e['k']} | {e['batch']} | {e['bridge']} | {e['reason']} |"
               for e in report["disagreements"]]]
    (args.out / f"{policy.name}-bridge.md").write_text("\n".join(lines) + "\n")
    print(f"{policy.name} through the bridge ({args.autopilot}): SR {100 * report['bridge']['sr']:.1f} % vs batch "
          f"{100 * report['batch']['sr']:.1f} %, difference {100 * d['difference']:+.1f} points [{100 * lo:+.1f}, "
          f"{100 * hi:+.1f}], {len(report['disagreements'])} episodes disagree; {report['bridge_wall_s']} s "
          f"(batch {report['batch_wall_s']} s)")
    print(f"wrote {out} and {out.with_suffix('.md')}")


def run_compare(args) -> int:
    from dprl_flight.eval.evaluate import (MARKDOWN_HEAD, PAPER_TABLE3, EvalError, evaluate, load_policy,
                                           load_world_set, markdown_row, paired_sr_difference, write_report)

    _check_sizes(args, [args.train_world, args.random_worlds], per_set=True)
    specs = []
    for item in args.policies:
        name, sep, spec = item.partition("=")
        if not sep or not name or not spec:
            raise EvalError(f"{item!r}: give NAME=POLICY, e.g. DPRL=pretrained")
        specs.append((name, spec))
    sets = {"training world": args.train_world, "random worlds": args.random_worlds}
    results: dict = {}
    episodes: dict = {}
    for name, spec in specs:
        for label, world_spec in sets.items():
            policy, bind = load_policy(spec, args.overrides, averaged=args.averaged)
            policy.name = name
            worlds = load_world_set(world_spec, policy.cfg)
            per_world = max(1, round(args.episodes / len(worlds)))  # --episodes per world set, as the paper's 30
            m, eps = evaluate(policy, bind, worlds, per_world, args.seed, progress=True)
            tag = f"{name}-{'train' if label == 'training world' else 'random'}"
            meta = dict(_meta(args, world_spec, worlds), episodes_per_world=per_world)
            write_report(args.out, tag, policy, m, eps, worlds, meta, figure=not args.no_figure)
            results.setdefault(label, {})[name] = m
            episodes.setdefault(label, {})[name] = eps
            print(_line(f"{name} ({label})", m), flush=True)
    lines = [f"# Table 3 (the paper's layout): {args.episodes} episodes per world set, seed {args.seed}", "",
             "| environment | method | AER | ASSE | SR [95 %] | paper: AER | ASSE | SR |",
             "|---|---|---|---|---|---|---|---|"]
    paper_names = {"dprl": "DPRL", "td3": "TD3"}
    for label in sets:
        for name, m in results[label].items():
            paper = PAPER_TABLE3[label].get(paper_names.get(name.lower(), name), None)
            ref = (f"{paper[0]:.3f} | {paper[1]:.1f} | {100 * paper[2]:.1f} %" if paper else "- | - | -")
            lines.append(f"| {label} | {name} | {m['aer']:.1f} | {m['asse']:.1f} | {100 * m['sr']:.1f} % "
                         f"[{100 * m['sr_95'][0]:.1f}, {100 * m['sr_95'][1]:.1f}] | {ref} |")
        lines.append(f"| {label} | (paper) EGO-Planner-v2 | | | | {PAPER_TABLE3[label]['EGO-Planner-v2'][0]:.3f} | "
                     f"{PAPER_TABLE3[label]['EGO-Planner-v2'][1]:.1f} | "
                     f"{100 * PAPER_TABLE3[label]['EGO-Planner-v2'][2]:.1f} % |")
    paired = {}
    names = [n for n, _ in specs]
    if len(names) > 1:
        lines += ["", f"Paired SR differences against {names[0]} (same episodes; 95 % interval):", ""]
        for label in sets:
            for other in names[1:]:
                d = paired_sr_difference(episodes[label][names[0]], episodes[label][other])
                paired[f"{label}: {other} - {names[0]}"] = d
                lines.append(f"- {label}: {other} - {names[0]}: {100 * d['difference']:+.1f} points "
                             f"[{100 * d['difference_95'][0]:+.1f}, {100 * d['difference_95'][1]:+.1f}]")
    lines += ["", "All metrics:", "", MARKDOWN_HEAD]
    for label in sets:
        for name, m in results[label].items():
            lines.append(markdown_row(f"{name} ({label})", m))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table3.md").write_text("\n".join(lines) + "\n")
    (args.out / "table3.json").write_text(json.dumps({"results": results, "paired": paired, "paper": PAPER_TABLE3,
                                                      "sets": sets, "episodes_per_world": args.episodes,
                                                      "seed": args.seed}, indent=1) + "\n")
    print("\n".join(lines[:4 + sum(len(v) + 1 for v in results.values())]))
    print(f"wrote {args.out}/table3.{{md,json}}")
    return 0


def run_logs(argv) -> int:
    from dprl_flight.eval.evaluate import log_metrics

    p = CliParser(prog=f"{PROG} logs", description="SR, end rates, duration, path length, speeds and "
                  "clearance over a folder of MCAP flight logs (dprl-fly's or dprl-eval --log-mcap's).")
    p.add_argument("folder", type=Path, help="a folder of .mcap flight logs (searched recursively)")
    p.add_argument("--out", type=Path, help="write the metrics and per-flight rows as JSON here")
    args = p.parse_args(argv)
    m, rows = log_metrics(args.folder)
    lo, hi = m["sr_95"]
    print(f"{args.folder}: {m['flights']} flights, SR {100 * m['sr']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}], crash "
          f"{100 * m['crash_rate']:.1f} %, timeout {100 * m['timeout_rate']:.1f} %, other "
          f"{100 * m['other_rate']:.1f} %; "
          f"successes: {m['duration_s']:.1f} s, {m['path_length_m']:.1f} m, clearance {m['clearance_m']:.2f} m")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"metrics": m, "flights": rows}, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


def main(argv=None) -> int:
    from dprl_flight.eval.evaluate import EvalError

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "logs":
        try:
            return run_logs(argv[1:])
        except EvalError as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 2
    compare = bool(argv) and argv[0] == "compare"
    parser = _compare_parser() if compare else _eval_parser()
    args = parser.parse_args(argv[1:] if compare else argv)  # a mistake: one line, exit 2 (dprl_flight.cli)
    try:
        return run_compare(args) if compare else run_eval(args)
    except EvalError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
