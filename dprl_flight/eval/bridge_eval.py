"""Evaluation through the whole deployment path, lock-step: `dprl-eval POLICY --through bridge`.

Each episode is one flight of the real `Bridge` (the dialect's take-off, ALIGN, the safety layer, the policy runtime,
the `sim` depth source rendering at the reported pose and attitude, MAVLink encoding and parsing both ways) against
the `dprl-sitl` vehicle (dprl_flight.sitl.SitlVehicle: the ArduCopter or PX4 rules, the light or the JSBSim
dynamics) in the same process, over an in-memory datagram link (dprl_flight.fly.transport.memory_pair), with no
socket and no real time: the bridge's clock (`VehicleClock`) steps the vehicle as it sleeps.

The episodes are the batch evaluation's (dprl_flight.eval.evaluate): the same world and goal for episode (world, k),
so the two are paired episode by episode. What differs is everything the batch simulator leaves out: take-off and
ALIGN, the autopilot's closed loop and its telemetry timing, the setpoint's frame, the floor and the other safety
rules, the noise-free state the autopilot reports (the batch adds the training's state noise), and the depth noise
draws (the bridge's own depth source, seeded per episode).
"""

from __future__ import annotations

import dataclasses
import io
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from dprl_flight.config import FlyConfig
from dprl_flight.fly.clock import ManualClock


class VehicleClock(ManualClock):
    """The bridge's clock in a lock-step run: time passes only when the bridge sleeps, and as it passes the vehicle
    receives what was sent, steps its rules and physics at its own rate and sends the telemetry that is due."""

    def __init__(self, vehicle, start: float = 1000.0):
        super().__init__(start)
        self.vehicle = vehicle
        self.offset = start - vehicle.time

    def advance(self, seconds: float) -> None:
        super().advance(seconds)
        v = self.vehicle
        while v.time + 0.5 * v.dt <= self.now - self.offset:
            v.server.poll()
            v.advance(v.dt)
            v.server.send_due()


def outcome(summary, vehicle) -> str:
    """The batch evaluation's end reason (success, crash, out_of_area, timeout) of a bridge flight, or
    `bridge:<EXIT NAME>` for an end the batch simulator has no counterpart of."""
    from dprl_flight.fly.bridge import ExitCode

    code, reason = summary.exit_code, summary.reason
    if code is ExitCode.OK:
        return "success" if reason.startswith("goal reached") else "timeout"
    if code is ExitCode.GEOFENCE or "left the flight area" in reason:
        return "out_of_area"
    if code is ExitCode.CRASH or vehicle.state.crashed:
        return "crash"
    return f"bridge:{code.name}"


def fly_episode(policy: Path, world, goal_enu, *, autopilot: str = "ardupilot", dynamics=None,
                noisy_depth: bool = True, seed: int = 0, log_path: Path | None = None,
                fly: FlyConfig | None = None, goal_gps=None, mission: bool = False, prepare=None) -> dict:
    """One lock-step flight of `policy` (an ONNX file) in `world` to `goal_enu` (ENU; None: `goal_gps` or
    `mission`, as dprl-fly's); a row for the report. `dynamics`: the vehicle's DynamicsConfig (default: the policy's
    own); `prepare(vehicle)` runs before the flight (a mission upload)."""
    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.fly.bridge import Bridge, FlyOptions, policy_metadata
    from dprl_flight.fly.depth import make_depth_source
    from dprl_flight.fly.link import BRIDGE_COMPID, BRIDGE_SYSID, MavLink
    from dprl_flight.fly.transport import memory_pair
    from dprl_flight.policy.runtime import PolicyRuntime
    from dprl_flight.sitl import SitlVehicle

    t0 = time.perf_counter()
    runtime = PolicyRuntime(policy)
    cfg = runtime.cfg
    vehicle_cfg = cfg if dynamics is None else dataclasses.replace(cfg, dynamics=dynamics)
    bridge_end, vehicle_end = memory_pair((BRIDGE_SYSID, BRIDGE_COMPID), (1, 1))
    vehicle = SitlVehicle(vehicle_cfg, world, autopilot, None, connection=vehicle_end, ekf_delay=1.0,
                          out=lambda _line: None)
    if prepare is not None:
        prepare(vehicle)
    clock = VehicleClock(vehicle)
    episode_s = cfg.episode.max_steps * cfg.dynamics.dt
    fly = fly or FlyConfig(max_time=episode_s, setup_timeout=30.0, land_timeout=30.0)
    depth = make_depth_source("sim", cfg, world, noisy=noisy_depth, seed=seed, clock=clock)
    log = (FlightLogWriter(log_path, metadata=policy_metadata(policy, runtime.contract, fly))
           if log_path is not None else None)
    if log is not None:
        log.obstacles(0, world)
    goal_enu = None if goal_enu is None else np.asarray(goal_enu, float)
    opts = FlyOptions(mavlink="memory", policy=policy, goal_enu=goal_enu, world=world, fly=fly,
                      noisy_depth=noisy_depth, log_path=log_path, accept_radius=cfg.episode.accept_radius,
                      out=io.StringIO(), goal_gps=goal_gps, mission=mission)
    link = MavLink("memory", log, clock=clock.monotonic, sleep=clock.sleep, transport=bridge_end)
    bridge = Bridge(opts, runtime, depth, log, link=link, clock=clock)
    try:
        summary = bridge.run()
    finally:
        link.close()
        if log is not None:
            log.close()
    return {"end": outcome(summary, vehicle), "exit_code": int(summary.exit_code), "reason": summary.reason,
            "steps": bridge.policy_ticks, "ticks": summary.ticks,
            "path_length": summary.path_length_m, "interventions": summary.interventions,
            "final_goal_distance": summary.final_goal_distance_m,
            "final_position": [round(float(c), 3) for c in vehicle.position], "sim_s": round(vehicle.time, 1),
            "wall_s": round(time.perf_counter() - t0, 2), "log": str(log_path) if log_path else None,
            "output": opts.out.getvalue()}


def _one_thread() -> None:
    """A worker of the episode pool: one numba thread (the renderer and noise), so the workers share the cores."""
    import numba

    numba.set_num_threads(1)


def _fly_job(job: dict) -> dict:
    row = fly_episode(**job)
    row.pop("output")  # the bridge's printed lines: in the flight log's /events already
    return row


def run_bridge_episodes(policy: Path, worlds: list, batch_episodes: list[dict], *, autopilot: str = "ardupilot",
                        dynamics=None, noisy_depth: bool = True, seed: int = 0, jobs: int = 1,
                        log_dir: Path | None = None, progress=None) -> list[dict]:
    """The batch episodes (world, k, goal) flown through the bridge, the vehicle on `dynamics` (the batch's, so that
    both fly the same model); rows with world, k and the bridge's outcome.
    `jobs` processes fly episodes side by side; `progress(done, total)` is called as they finish."""
    from dprl_flight.sitl.rules import RULES

    if autopilot not in RULES:
        raise ValueError(f"--autopilot: {autopilot!r} is not one of {', '.join(RULES)}")
    todo = []
    for e in batch_episodes:
        w, k = e["world"], e["k"]
        log_path = (log_dir / f"w{w:02d}-k{k:03d}.mcap") if log_dir is not None else None
        todo.append(dict(policy=Path(policy), world=worlds[w], goal_enu=e["goal"], autopilot=autopilot,
                         dynamics=dynamics, noisy_depth=noisy_depth, seed=seed * 100_003 + w * 1009 + k,
                         log_path=log_path))
    rows: list[dict] = []
    if jobs <= 1:
        for i, job in enumerate(todo):
            rows.append(_fly_job(job))
            if progress:
                progress(i + 1, len(todo))
    else:
        import multiprocessing

        spawn = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(jobs, mp_context=spawn, initializer=_one_thread) as pool:
            for i, row in enumerate(pool.map(_fly_job, todo)):
                rows.append(row)
                if progress:
                    progress(i + 1, len(todo))
    for e, row in zip(batch_episodes, rows):
        row.update(world=e["world"], k=e["k"], goal=e["goal"])
    return rows


def paired_report(batch: list[dict], bridge: list[dict]) -> dict:
    """Both SRs, the paired difference bridge - batch with its 95 % interval, and the episodes where they disagree."""
    from dprl_flight.eval.evaluate import paired_sr_difference
    from dprl_flight.eval.metrics import wilson_interval

    def sr(rows):
        n, s = len(rows), sum(r["end"] == "success" for r in rows)
        return {"sr": s / n if n else math.nan, "successes": s, "episodes": n, "sr_95": list(wilson_interval(s, n))}

    by_key = {(e["world"], e["k"]): e for e in batch}
    disagree = [{"world": r["world"], "k": r["k"], "batch": by_key[(r["world"], r["k"])]["end"], "bridge": r["end"],
                 "reason": r["reason"], "log": r["log"]}
                for r in bridge if (by_key[(r["world"], r["k"])]["end"] == "success") != (r["end"] == "success")]
    ends: dict[str, int] = {}
    for r in bridge:
        ends[r["end"]] = ends.get(r["end"], 0) + 1
    return {"batch": sr(batch), "bridge": sr(bridge), "bridge_ends": ends,
            "bridge_minus_batch": paired_sr_difference(batch, bridge), "disagreements": disagree}
