"""Real-time flights of an exported policy through `dprl-fly` against real autopilot SITL firmware:
`dprl-eval POLICY --through ardupilot|px4` (and benchmarks/sitl_flights.py, which also flies `dprl-sitl`).

Each flight: a fresh vehicle (an ArduCopter or PX4 SITL process, dprl_flight.sitl.firmware: the binary from
--firmware or DPRL_ARDUPILOT_SITL / DPRL_PX4_SITL), `dprl-fly` with the policy to one goal in the world (depth
rendered at the reported pose, --noisy-depth for actors trained on noisy depth), an MCAP log, the vehicle stopped by
its process group; then the log's metrics (dprl_flight.flightlog.replay.flight_metrics). Goals lie on a circle
around the world's start, the first due north, then clockwise (`circle_goals`).

Real firmware knows nothing of the world's obstacles: the bridge flies on through a cylinder it touched. A flight
counts as having reached its goal when dprl-fly ended it with exit 0 and "goal reached" and its logged track never
came closer to an obstacle than the crash distance (reward.crash_distance, 1 m: what the simulators count as a
hit); otherwise its row says why (the exit code's name, dprl-fly's end reason, the closest obstacle).

ArduCopter instances run side by side (`-I N`: their ports shift by 10 per instance); PX4's ports are fixed, so its
flights go one at a time. ArduCopter's EKF needs ~40 s of simulated GPS before it has a position: each of its
flights takes ~40 s + take-off + the policy's flight; PX4 boots in seconds.
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from dprl_flight.sitl import firmware as fw

ROOT = Path(__file__).resolve().parents[2]
AUTOPILOTS = ("ardupilot", "px4")
FIRMWARE_ENV = {"ardupilot": fw.ARDUPILOT_ENV, "px4": fw.PX4_ENV}
CRASH_DISTANCE = 1.0  # reward.crash_distance: what the simulators count as hitting an obstacle
FIRST_INSTANCE = 10  # ArduCopter -I numbers from here: clear of a developer's instance 0 and the tests' 7
PX4_PORTS = (14540, 14580, 18570)  # UDP ports a PX4 SITL and its offboard link bind (fixed)


class FirmwareEvalError(ValueError):
    """A usage problem (no firmware, a bad world): one line naming the flag or variable to fix."""


def exit_name(code: int | None, started: bool = True) -> str:
    """dprl-fly's exit code by its ExitCode name ("OK", "CRASH", ...); "STOPPED" when it ran past its time and was
    stopped, "VEHICLE_FAILED" when the vehicle did not start (dprl-fly never ran)."""
    from dprl_flight.fly.bridge import ExitCode

    if code is None:
        return "STOPPED" if started else "VEHICLE_FAILED"
    try:
        return ExitCode(code).name
    except ValueError:
        return f"signal {-code}" if code < 0 else str(code)


def firmware_binary(autopilot: str, path: str | os.PathLike | None = None, flag: str | None = "--firmware",
                    context: str | None = None) -> Path:
    """The SITL binary for `autopilot`: `path` (given with `flag`) or the environment variable; FirmwareEvalError
    naming both when neither is set, or when the file, its defaults or its ROMFS is missing or it is not executable.
    `context` starts the message (default "--through AUTOPILOT"); flag None: the variable alone is asked for."""
    env = FIRMWARE_ENV[autopilot]
    context = context or f"--through {autopilot}"
    value = str(path) if path else os.environ.get(env)
    source = f"{flag} {value}" if path else f"{env}={value}"
    fix = f"give {flag} PATH or set {env}" if flag else f"set {env}"
    if not value:
        raise FirmwareEvalError(f"{context}: no firmware: {fix} to the "
                                f"{'ArduCopter' if autopilot == 'ardupilot' else 'PX4'} SITL binary (docs/flying.md)")
    p = Path(value)
    if not p.is_file():
        raise FirmwareEvalError(f"{context}: {source} is not a file ({fix})")
    if not os.access(p, os.X_OK) or not p.stat().st_mode & 0o111:
        raise FirmwareEvalError(f"{context}: {source} is not executable (chmod +x it, or {fix} to an executable "
                                "build)")
    if autopilot == "ardupilot":
        defaults = Path(os.environ.get(fw.ARDUPILOT_DEFAULTS_ENV) or p.with_name("copter.parm"))
        if not defaults.is_file():
            raise FirmwareEvalError(f"{context}: no defaults file {defaults} (copter.parm beside the binary, "
                                    f"or set {fw.ARDUPILOT_DEFAULTS_ENV})")
    elif not (p.parent.parent / "etc").is_dir():
        raise FirmwareEvalError(f"{context}: no ROMFS at {p.parent.parent / 'etc'} (a px4_sitl_default build's "
                                f"bin/px4 has etc/ beside bin/)")
    return p


def circle_goals(centre, n: int, radius: float, height: float) -> list[tuple[float, list[float]]]:
    """(bearing in degrees clockwise from north, goal ENU) for `n` goals on the circle of `radius` metres around
    `centre` (x east, y north), the first due north, every 360/n degrees, at `height`."""
    goals = []
    for k in range(n):
        bearing = 360.0 * k / n
        b = math.radians(bearing)
        goals.append((bearing, [float(centre[0]) + radius * math.sin(b), float(centre[1]) + radius * math.cos(b),
                                float(height)]))
    return goals


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bindable(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_arducopter_instances(n: int, first: int = FIRST_INSTANCE) -> list[int]:
    """`n` ArduCopter -I numbers from `first` whose TCP ports (5760 + 10 I .. + 3) nothing holds now."""
    found, i = [], first
    while len(found) < n and i < first + 200:
        if all(_bindable(5760 + 10 * i + k, socket.SOCK_STREAM) for k in range(4)):
            found.append(i)
        i += 1
    return found


def stop_process(proc: subprocess.Popen, term_wait: float = 30.0) -> None:
    """SIGTERM by pid (dprl-fly brakes, lands and closes its log on it), SIGKILL after `term_wait` seconds."""
    if proc.poll() is not None:
        return
    try:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=term_wait)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@dataclass
class Flight:
    """One flight to fly: `tag` names its files; `start_vehicle(run_dir, slot)` starts the vehicle (an object with
    .mavlink, .stop(), optionally .output()) on the worker's `slot` (an ArduCopter instance number)."""

    tag: str
    bearing_deg: float
    goal_enu: list[float]
    extra: dict = field(default_factory=dict)


def start_firmware(autopilot: str, binary: Path) -> Callable:
    """A `start_vehicle(run_dir, slot)` for real firmware: ArduCopter instance `slot`, or PX4 (after waiting up to
    60 s for its fixed ports to be free: another PX4 SITL may be stopping)."""

    def start(run_dir: Path, slot: int):
        if autopilot == "ardupilot":
            return fw.start_arducopter(binary, run_dir, slot, free_udp_port(),
                                       os.environ.get(fw.ARDUPILOT_DEFAULTS_ENV) or None)
        end = time.monotonic() + 60.0
        while not all(_bindable(p, socket.SOCK_DGRAM) for p in PX4_PORTS):
            if time.monotonic() > end:
                raise RuntimeError(f"PX4's fixed UDP ports {PX4_PORTS} are taken (another PX4 SITL or bridge?)")
            time.sleep(1.0)
        return fw.start_px4(binary, run_dir)

    return start


def _run(cmd: list[str], timeout: float) -> tuple[int | None, str]:
    """(returncode, output) of a child process, stopped by its pid when it runs past `timeout` (None) or when this
    thread is interrupted."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            stdin=subprocess.DEVNULL)
    try:
        out, _ = proc.communicate(timeout=timeout)
        return proc.returncode, out
    except subprocess.TimeoutExpired:
        stop_process(proc)
        out, _ = proc.communicate()
        return None, out + f"\n(stopped after {timeout:.0f} s)"
    finally:
        stop_process(proc)


def fly_once(policy: Path, world: Path, flight: Flight, start_vehicle: Callable, out: Path, slot: int = 0,
             max_time: float = 90.0, noisy_depth: bool = False, fly_args: tuple[str, ...] = (),
             keep_run_dir: bool = False) -> dict:
    """One flight (module docstring); its files in `out`: <tag>.mcap (the log), <tag>.fly.log (dprl-fly's output),
    <tag>.vehicle.log (the vehicle's). The vehicle's run folder is removed unless `keep_run_dir` (ArduCopter and
    PX4 write their own binary logs there, megabytes a flight). The row: goal, exit code and name, reason, reached,
    closest obstacle, flight time, the log path (relative to `out`'s parent)."""
    from dprl_flight.flightlog.reader import read_flight_log
    from dprl_flight.flightlog.replay import end_reason, flight_metrics

    # absolute: dprl-fly runs in the checkout, the firmware in its run folder
    out, policy, world = Path(out).resolve(), Path(policy).resolve(), Path(world).resolve()
    out.mkdir(parents=True, exist_ok=True)
    mcap, run_dir = out / f"{flight.tag}.mcap", out / f"{flight.tag}-run"
    mcap.unlink(missing_ok=True)  # an earlier run's log in the same folder is not this flight's
    t0 = time.monotonic()
    code, text, vehicle_text = None, "", ""
    vehicle = None
    started = False
    try:
        vehicle = start_vehicle(run_dir, slot)
        started = True
        # --goal is North East Up; the world is ENU (x east, y north)
        g = flight.goal_enu
        cmd = [sys.executable, "-m", "dprl_flight.cli.fly", "--mavlink", vehicle.mavlink, "--policy", str(policy),
               "--goal", f"{g[1]:.2f}", f"{g[0]:.2f}", f"{g[2]:.2f}", "--world", str(world), "--log", str(mcap),
               "--max-time", str(max_time), *(["--noisy-depth"] if noisy_depth else []), *fly_args]
        code, text = _run(cmd, timeout=max_time + 400)
    except (RuntimeError, fw.FirmwareUnavailable, OSError) as exc:
        text = f"the vehicle did not start: {exc}" if not started else f"dprl-fly did not run: {exc}"
    finally:
        if vehicle is not None:
            vehicle.stop()
            vehicle_text = vehicle.output(1_000_000) if hasattr(vehicle, "output") else ""
        if not keep_run_dir:
            shutil.rmtree(run_dir, ignore_errors=True)
    wall = time.monotonic() - t0
    (out / f"{flight.tag}.fly.log").write_text(text)
    if vehicle_text:
        (out / f"{flight.tag}.vehicle.log").write_text(vehicle_text)
    m, why, flown = {}, None, None
    if mcap.is_file():
        try:
            log = read_flight_log(mcap)
            m = flight_metrics(log, world=_load_world(world))
            why, flown = end_reason(log), policy_flight_s(log)
        except Exception as exc:  # noqa: BLE001 - a damaged log is reported in the row, not a traceback
            why = f"unreadable flight log ({type(exc).__name__}: {exc})"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    reason = why or (lines[-1] if lines else "no output")
    closest = m.get("min_obstacle_distance_m")
    collided = closest is not None and closest < CRASH_DISTANCE
    goal_reached = code == 0 and reason.startswith("goal reached")
    if collided:
        reason = (f"collision: passed {closest:.2f} m from {m.get('closest_obstacle_name')} (under the crash "
                  f"distance {CRASH_DISTANCE:g} m; the firmware does not see the world's obstacles); dprl-fly: "
                  f"{reason}")
    end = m.get("end")
    rnd = lambda v, d=2: None if v is None or not math.isfinite(v) else round(float(v), d)  # noqa: E731
    return {"tag": flight.tag, "bearing_deg": round(flight.bearing_deg, 1),
            "goal_enu": [round(v, 2) for v in flight.goal_enu], **flight.extra,
            "exit": code, "exit_name": exit_name(code, started), "reason": reason,
            "reached": goal_reached and not collided,
            "goal_reached_by_bridge": goal_reached, "collided": collided,
            "min_obstacle_distance_m": rnd(closest), "closest_obstacle": m.get("closest_obstacle_name"),
            "end_distance_to_goal_m": rnd(math.dist(end[:2], flight.goal_enu[:2])) if end else None,
            "flight_time_s": rnd(flown, 1), "path_length_m": rnd(m.get("path_length_m"), 1),
            "safety_interventions": m.get("safety_interventions"), "wall_s": round(wall, 1),
            "log": str(mcap.relative_to(out.parent)) if mcap.is_file() else None}


def policy_flight_s(log) -> float | None:
    """Seconds from the first ALIGN or FLY (the goal's leg) to the landing or the end: the log's own duration also
    counts the wait for the autopilot's position and the take-off."""
    phases = [(e["t_ns"], e["phase"]) for e in log.events("phase")]
    start = next((t for t, ph in phases if ph in ("ALIGN", "FLY")), None)
    if start is None:
        return None
    ends = [t for t, ph in phases if t > start and ph == "LAND"] + [e["t_ns"] for e in log.events("end")]
    return (min(ends) - start) / 1e9 if ends else None


def _shown(path: Path) -> str:
    """`path` relative to the checkout when it lies inside it."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _load_world(path: Path):
    from dprl_flight.sim.world import load_world

    return load_world(path)


def fly_all(flights: list[Flight], fly: Callable, jobs: int = 1, slots: list[int] | None = None,
            progress: Callable | None = None) -> list[dict]:
    """`fly(flight, slot)` for every flight, `jobs` at once, each worker holding one slot of `slots` (ArduCopter
    instance numbers) while it flies; rows in the flights' order. `progress(row)` after each flight."""
    slots = list(slots or range(jobs))[:jobs]
    free: queue.Queue = queue.Queue()
    for s in slots:
        free.put(s)

    def one(flight: Flight) -> dict:
        slot = free.get()
        try:
            row = fly(flight, slot)
        finally:
            free.put(slot)
        if progress is not None:
            progress(row)
        return row

    with ThreadPoolExecutor(max(1, len(slots))) as pool:
        return list(pool.map(one, flights))


def summary(rows: list[dict]) -> dict:
    """reached / total with its 95 % Wilson interval, and the flights that did not reach their goal."""
    from dprl_flight.eval.metrics import wilson_interval

    n, ok = len(rows), sum(r["reached"] for r in rows)
    ends: dict = {}
    for r in rows:
        ends[r["exit_name"]] = ends.get(r["exit_name"], 0) + 1
    return {"reached": ok, "flights": n, "sr": ok / n if n else float("nan"),
            "sr_95": [round(v, 4) for v in wilson_interval(ok, n)], "collisions": sum(r["collided"] for r in rows),
            "exit_codes": ends, "failures": [{"tag": r["tag"], "bearing_deg": r["bearing_deg"], "reason": r["reason"]}
                                             for r in rows if not r["reached"]]}


def run_firmware_eval(policy: Path, world: Path, autopilot: str, binary: Path, out: Path, name: str,
                      goals: int = 12, radius: float = 65.0, jobs: int = 1, max_time: float = 90.0,
                      noisy_depth: bool = False, fly_args: tuple[str, ...] = (), meta: dict | None = None,
                      progress: bool = True) -> dict:
    """`goals` real-time flights of `policy` in `world` through `autopilot`'s firmware (module docstring); writes
    out/<name>-<autopilot>.json and .md and keeps each flight's log in out/<name>-<autopilot>-flights/."""
    from tqdm import tqdm

    from dprl_flight.sim.world import load_world

    w = load_world(world)
    if abs(w.start[0]) > 1e-6 or abs(w.start[1]) > 1e-6:
        raise FirmwareEvalError(f"--worlds {world}: starts at ({w.start[0]:g}, {w.start[1]:g}); real firmware takes "
                                "off at its local origin, the world's (0, 0): give a world that starts there")
    if autopilot == "px4":
        jobs = 1
    slots = free_arducopter_instances(jobs) if autopilot == "ardupilot" else [0]
    if not slots:
        raise FirmwareEvalError("--through ardupilot: no free ArduCopter instance (TCP 5760 + 10 I) from "
                                f"-I {FIRST_INSTANCE}")
    stem = f"{name}-{autopilot}"
    flights_dir = out / f"{stem}-flights"
    flights = [Flight(f"goal-{round(b) % 360:03d}", b, g) for b, g in circle_goals(w.start, goals, radius, w.start[2])]
    start = start_firmware(autopilot, binary)
    if autopilot == "ardupilot":  # its EKF waits ~40 s for the simulated GPS; more with several instances on a load
        fly_args = ("--set", "fly.setup_timeout=180", *fly_args)
    bar = tqdm(total=len(flights), desc=f"flights through {autopilot}", unit="flight", disable=None if progress
               else True)

    def done(row: dict) -> None:
        bar.update(1)
        tqdm.write(f"  {row['tag']}: {'reached' if row['reached'] else 'NOT reached'} (exit {row['exit']} "
                   f"{row['exit_name']}): {row['reason']}; closest obstacle {row['min_obstacle_distance_m']} m, "
                   f"{row['wall_s']} s", file=sys.stderr)

    t0 = time.monotonic()
    try:
        rows = fly_all(flights, lambda f, slot: fly_once(policy, world, f, start, flights_dir, slot, max_time,
                                                         noisy_depth, fly_args), jobs=len(slots), slots=slots,
                       progress=done)
    finally:
        bar.close()
    report = {"policy": _shown(policy), "world": _shown(world), "autopilot": autopilot, "firmware": str(binary),
              "goals": goals, "radius_m": radius, "centre_enu": [float(v) for v in w.start], "jobs": len(slots),
              "max_time_s": max_time, "noisy_depth": noisy_depth, "crash_distance_m": CRASH_DISTANCE,
              "wall_s": round(time.monotonic() - t0, 1), "meta": meta or {}, **summary(rows), "per_flight": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / f"{stem}.md").write_text(markdown(report, name) + "\n")
    return report


def markdown(report: dict, name: str) -> str:
    lo, hi = report["sr_95"]
    lines = [f"# {name} through real {report['autopilot']} SITL firmware", "",
             f"{report['reached']} / {report['flights']} goals reached (95 % Wilson interval [{100 * lo:.1f} %, "
             f"{100 * hi:.1f} %]); {report['collisions']} flights passed closer than {report['crash_distance_m']:g} "
             f"m to an obstacle. Goals on the {report['radius_m']:g} m circle around the start, every "
             f"{360 / max(1, report['goals']):g} deg from north; {report['jobs']} at once; world {report['world']}; "
             f"policy {report['policy']}{' with --noisy-depth' if report['noisy_depth'] else ''}; firmware "
             f"{report['firmware']}; {report['wall_s']} s in all.", "",
             "| goal bearing | exit | reached | closest obstacle | flight time | wall-clock | reason | log |",
             "|---|---|---|---|---|---|---|---|"]
    for r in report["per_flight"]:
        d = r["min_obstacle_distance_m"]
        lines.append(f"| {r['bearing_deg']:g} deg | {r['exit']} {r['exit_name']} | {'yes' if r['reached'] else 'no'} "
                     f"| {'-' if d is None else f'{d:.2f} m'} ({r['closest_obstacle'] or '-'}) | "
                     f"{r['flight_time_s']} s | {r['wall_s']} s | {r['reason'].replace('|', '/')} | "
                     f"{r['log'] or '-'} |")
    if report.get("meta", {}).get("command"):
        lines += ["", f"Command: `{report['meta']['command']}`"]
    return "\n".join(lines)
