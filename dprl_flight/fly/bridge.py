"""The flight bridge: depth + vehicle state -> policy -> safety layer -> MAVLink velocity / yaw-rate setpoints.

An explicit, logged state machine in the manner of the PX4 offboard examples:

    CONNECT -> WAIT_POSITION -> TAKEOFF -> ALIGN -> FLY -> LAND -> DONE

    CONNECT        wait for an autopilot HEARTBEAT; tell ArduPilot from PX4 by HEARTBEAT.autopilot
    WAIT_POSITION  ask for LOCAL_POSITION_NED and ATTITUDE, wait until both arrive (ArduCopter sends no local
                   position until its EKF uses GPS, ~40 s after boot)
    TAKEOFF        the dialect's own sequence (dprl_flight.fly.dialects): ArduPilot Copter: GUIDED, arm (retried
                   while pre-arm checks refuse), NAV_TAKEOFF; PX4: a > 2 Hz zero-velocity stream, OFFBOARD, arm,
                   climb by velocity setpoints
    ALIGN          yaw in place until the vehicle faces the goal (fly.align_tolerance_deg, fly.align_timeout), with
                   the same safety checks: training episodes start facing it (episode.start_yaw = "goal"), and the
                   camera sees 120 deg, so a policy started facing away would fly sideways into what it cannot see
                   (skipped for policies trained from random headings, and with fly.align = false)
    FLY            the policy at fly.rate_hz; every setpoint passes the safety layer (dprl_flight.fly.safety)
    LAND           the dialect's land mode; wait for the disarm on touchdown

Every transition and every safety intervention is printed and written to the flight log as an event. Bad input
(a NaN or absurd vehicle state, a refused depth frame, a policy that cannot run on its input) is a safety verdict,
never an exception; an unexpected error anywhere brakes and lands the vehicle, goes to the log's /events, and ends
the run with ExitCode.INTERNAL_ERROR. The clock (dprl_flight.fly.clock) and the link are injectable, so the whole
state machine also runs lock-step in-process.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import json
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dprl_flight import __version__, frames
from dprl_flight.config import FlyConfig, to_dict
from dprl_flight.fly.clock import Clock, SystemClock
from dprl_flight.fly.dialects import MAV
from dprl_flight.fly.depth import ReplayDepth
from dprl_flight.fly.safety import SafetyLayer, SafetyLimits, Verdict

DEFAULT_FENCE = ((-100.0, 100.0), (-100.0, 100.0), (0.2, 30.0))  # ENU, without a world file or fly.geofence


class ExitCode(enum.IntEnum):
    """dprl-fly's exit status: 0 when the flight ended under control, a distinct code per cause otherwise."""

    OK = 0  # goal reached, or --max-time reached, and landed
    USAGE = 2  # bad flag, file, world, config or goal (refused before connecting: nothing armed)
    CRASH = 3  # a crash: reported by the vehicle (text, emergency state), or on the ground / disarmed there in FLY
    LINK_LOST = 4  # autopilot heartbeat lost > fly.heartbeat_timeout: commanding stopped, the autopilot's failsafe acts
    FAILSAFE = 5  # the autopilot left the offboard mode on its own failsafe
    POLICY_REFUSED = 6  # the ONNX model's contract does not fit (shape, frame, version)
    OPERATOR = 7  # an operator changed the mode away from GUIDED/OFFBOARD: the bridge stopped commanding
    SETUP_FAILED = 8  # before take-off completed: no heartbeat / position / arming / take-off within the set-up timeout
    GEOFENCE = 9  # left the geofence: braked and landed
    INTERRUPTED = 10  # SIGINT/SIGTERM: braked, landed, log closed
    INTERNAL_ERROR = 11  # an unexpected error in the bridge: braked and landed, the traceback in the log's /events
    DISARMED = 12  # disarmed in the air by someone else (a GCS, the RC, the autopilot): the bridge stopped commanding
    LAND_TIMEOUT = 13  # flew, then no touchdown (disarm) within fly.land_timeout after the land mode was commanded


class Phase(enum.Enum):
    CONNECT = "CONNECT"
    WAIT_POSITION = "WAIT_POSITION"
    TAKEOFF = "TAKEOFF"
    ALIGN = "ALIGN"  # yaw in place to face the goal, as every training episode starts (episode.start_yaw = "goal")
    FLY = "FLY"
    LAND = "LAND"
    DONE = "DONE"


@dataclass
class FlyOptions:
    mavlink: str
    policy: Path
    goal_enu: np.ndarray | None  # (3,) local metres, world frame (ENU, z up); None: goal_gps or mission
    world: object | None = None  # World: geofence from its bounds, obstacles for --depth sim and the log
    fly: FlyConfig = field(default_factory=FlyConfig)  # rates, timeouts, safety limits, geofence
    depth: str = "sim"
    noisy_depth: bool = False
    log_path: Path | None = None
    accept_radius: float = 2.0  # the policy's episode.accept_radius
    out: object = sys.stdout
    goal_gps: tuple[float, float, float] | None = None  # (lat deg, lon deg, metres above home): --goal-gps
    mission: bool = False  # fly the mission uploaded to the autopilot: --mission


def flight_fence(fly: FlyConfig, world=None) -> np.ndarray:
    """(3, 2) ENU geofence: fly.geofence, else the world's bounds, else DEFAULT_FENCE."""
    if fly.geofence:
        return np.asarray(fly.geofence, dtype=float).reshape(3, 2)
    return np.asarray(world.bounds if world is not None else DEFAULT_FENCE, dtype=float).copy()


def goal_problem(goal_enu, fly: FlyConfig, world=None) -> str | None:
    """Why `goal_enu` cannot be flown to (not finite, outside the geofence, too low, inside an obstacle), or None."""
    g = np.asarray(goal_enu, dtype=float).reshape(-1)
    if g.shape != (3,):
        return f"--goal {g.tolist()}: not three numbers"
    neu = f"--goal {g[1]:g} {g[0]:g} {g[2]:g} (N E U)"
    if not np.all(np.isfinite(g)):
        return f"{neu}: not three finite numbers"
    fence = flight_fence(fly, world)
    outside = (g < fence[:, 0]) | (g > fence[:, 1])
    if outside.any():
        return f"{neu}: outside the geofence (ENU {fence.tolist()}, from " + (
            "fly.geofence" if fly.geofence else "the world's bounds" if world is not None else "the default") + ")"
    if g[2] < fly.min_goal_height:
        return f"{neu}: below the minimum goal height fly.min_goal_height = {fly.min_goal_height} m"
    if world is not None and len(world.cylinders):
        c = np.asarray(world.cylinders, dtype=float)
        base = np.asarray(getattr(world, "cylinder_base", None) if getattr(world, "cylinder_base", None) is not None
                          else np.zeros(len(c)), dtype=float)
        surface = np.hypot(c[:, 0] - g[0], c[:, 1] - g[1]) - c[:, 2]
        hit = (surface < fly.goal_clearance) & (g[2] < c[:, 3] + fly.goal_clearance)
        hit &= (base == 0.0) | (g[2] > base - fly.goal_clearance)  # under a raised cylinder (a branch) is free
        if hit.any():
            i = int(np.flatnonzero(hit)[0])
            raised = f", base {base[i]:g} m" if base[i] != 0.0 else ""
            return (f"{neu}: inside obstacle {i} of the world (cylinder at ENU ({c[i, 0]:g}, {c[i, 1]:g}), radius "
                    f"{c[i, 2]:g} m, height {c[i, 3]:g} m{raised}; fly.goal_clearance = {fly.goal_clearance} m)")
    if world is not None and (len(getattr(world, "boxes", ())) or len(getattr(world, "ellipsoids", ()))):
        # the other kinds (docs/worlds.md): the exact distance; a cylinder this near was named above (its test is
        # wider than the distance), so a nearest solid within the clearance here is a box or an ellipsoid
        d, idx = world.nearest_obstacle(g)
        if d[0] < fly.goal_clearance and int(idx[0]) < world.num_solids:  # the mesh: below
            name = world.solid_name(int(idx[0]))
            kind, row = name.split("[")[0], int(name.split("[")[1][:-1])
            r = getattr(world, kind)[row]
            what = (f"box at ENU ({r[0]:g}, {r[1]:g}), size {r[2]:g} x {r[3]:g} m, yaw {r[4]:g} deg, z {r[5]:g} to "
                    f"{r[6]:g} m" if kind == "boxes" else
                    f"ellipsoid at ENU ({r[0]:g}, {r[1]:g}, {r[2]:g}), radii {r[3]:g}, {r[4]:g}, {r[5]:g} m")
            return (f"{neu}: inside obstacle {name} of the world ({what}; {d[0]:.2f} m from it, fly.goal_clearance = "
                    f"{fly.goal_clearance} m)")
    if world is not None and getattr(world, "mesh", None) is not None:  # a user's site (dprl_flight/sim/mesh.py)
        scene = world.mesh_scene
        d = float(scene.distance(g[None])[0])
        if scene.inside(g[None])[0] or d < fly.goal_clearance:
            return (f"{neu}: inside the world's mesh {world.mesh} ({d:.2f} m from its surface, fly.goal_clearance = "
                    f"{fly.goal_clearance} m)")
    return None


@dataclass
class FlightSummary:
    exit_code: ExitCode
    reason: str
    fly_time_s: float = 0.0
    ticks: int = 0
    path_length_m: float = 0.0
    final_goal_distance_m: float = float("nan")
    interventions: dict = field(default_factory=dict)
    autopilot: str = "?"
    log: str | None = None
    faults: str = ""  # link and depth-input counters, when any input was dropped

    def line(self) -> str:
        inter = ", ".join(f"{k} {v}" for k, v in sorted(self.interventions.items())) or "none"
        return (f"dprl-fly: {self.exit_code.name} ({int(self.exit_code)}): {self.reason} | {self.autopilot}, "
                f"{self.fly_time_s:.1f} s flown, {self.ticks} ticks, {self.path_length_m:.1f} m, goal distance "
                f"{self.final_goal_distance_m:.1f} m, safety interventions: {inter}"
                + (f" | {self.faults}" if self.faults else "") + (f" | log {self.log}" if self.log else ""))


class Bridge:
    """One flight. `link` (default: a MavLink on opts.mavlink) and `clock` (default: the system clock) are injectable
    for lock-step tests; the link must stamp its vehicle state on the same clock."""

    def __init__(self, opts: FlyOptions, runtime, depth_source, log=None, *, link=None, clock: Clock | None = None):
        self.o, self.runtime, self.depth_source, self.log = opts, runtime, depth_source, log
        self.fly = opts.fly
        self.clock = clock or SystemClock()
        if sum((opts.goal_enu is not None, opts.goal_gps is not None, opts.mission)) != 1:
            raise ValueError("give one of --goal, --goal-gps and --mission")
        if opts.goal_enu is not None:
            problem = goal_problem(opts.goal_enu, opts.fly, opts.world)
            if problem is not None:  # before the link is opened: nothing is sent, nothing arms
                raise ValueError(problem)
        self.route = None  # dprl_flight.fly.goals.Route: the goals in turn (resolved once the autopilot is heard)
        fence = flight_fence(opts.fly, opts.world)
        # the ground is not a fence: take-off and landing happen below the flight area's lower bound
        fence[2, 0] = -np.inf
        self.safety = SafetyLayer(SafetyLimits.from_config(opts.fly, runtime.action_low, runtime.action_high, fence),
                                  self.clock)
        if link is None:
            from dprl_flight.fly.link import MavLink

            link = MavLink(opts.mavlink, log, clock=self.clock.monotonic, sleep=self.clock.sleep)
        self.link = link
        self.phase = Phase.CONNECT
        self.stop_signal = None
        self.interventions: dict[str, int] = {}
        self.commanded_mode: str | None = None
        self.t0 = self.clock.monotonic()
        self.path_length = 0.0
        self.ticks = 0  # setpoints sent in ALIGN and FLY
        self.policy_ticks = 0  # ... of them in FLY (the policy's decisions, or the safety layer's in their place)
        self.fly_started = None  # ALIGN + FLY
        self.align_started = None  # this leg's ALIGN
        self.policy_started = None  # FLY
        self.fly_time = 0.0
        self._last_hold = -np.inf
        self._input_errors: dict[str, int] = {}  # policy-input problems seen (message -> count), each logged once
        self._last_depth_faults = ""
        self.ground_z = np.nan  # ENU height of the take-off point (the floor and the ground rule are relative to it)
        self._low_since: float | None = None  # the ground rule: since when the vehicle is low and still
        self._last_vz: tuple[float, float] = (-np.inf, 0.0)  # ... and the last position sample's (t, vertical speed)
        self._streaming = False  # inside streaming(True): every wait keeps a zero-velocity stream up
        self._recorded_t = 0.0  # outside ALIGN / FLY: the last position sample recorded, and when (bridge clock)
        self._last_record = -np.inf
        self._recorded_depth_t = None
        link.on_idle = self._idle

    # ----------------------------------------------------------------------------------------- reporting

    def say(self, text: str) -> None:
        print(f"[{self.clock.monotonic() - self.t0:6.1f} s] {self.phase.value:13s} {text}", file=self.o.out,
              flush=True)

    def event(self, kind: str, text: str, **data) -> None:
        self.say(text)
        if self.log is not None:
            self.log.event(time.time_ns(), kind, text, phase=self.phase.value, **data)

    def enter(self, phase: Phase, why: str = "") -> None:
        self.phase = phase
        self.event("phase", f"-> {phase.value}" + (f": {why}" if why else ""))

    def faults(self) -> str:
        """What the link and the depth source dropped so far ("" when nothing was)."""
        dropped = any(v for k, v in self.link.stats.items() if k != "frames")
        return "; ".join(p for p in (self.link.stats_line() if dropped else "", self.depth_source.stats_line()) if p)

    def _log_depth_faults(self) -> None:
        """An /events entry whenever the depth source's reject counters changed (the link logs its own)."""
        text = self.depth_source.stats_line()
        if text and text != self._last_depth_faults:
            self._last_depth_faults = text
            if self.log is not None:
                self.log.event(time.time_ns(), "input", text, phase=self.phase.value)

    # ------------------------------------------------------------------------------------------ the run

    def run(self) -> FlightSummary:
        # signal handlers can only be installed from the main thread; elsewhere callers set `stop_signal`
        in_main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
        try:
            try:
                code, reason = self._run()
            except Exception as exc:  # anything unexpected: never leave the vehicle flying without a command
                code, reason = self._on_error(exc)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        st = self.link.state
        goal_dist = (float(np.linalg.norm(st.position - self.o.goal_enu))
                     if self.o.goal_enu is not None and np.all(np.isfinite(st.position)) else np.nan)
        summary = FlightSummary(code, reason, self.fly_time,
                                self.ticks, self.path_length, goal_dist, dict(self.interventions),
                                self.link.dialect.name if self.link.dialect else "?",
                                str(self.o.log_path) if self.o.log_path else None, self.faults())
        self.phase = Phase.DONE
        self.event("end", summary.line(), exit_code=int(code), reason=reason)
        return summary

    def _on_error(self, exc: Exception) -> tuple[ExitCode, str]:
        """Log the error, then brake and land if the vehicle may be in the air; ExitCode.INTERNAL_ERROR."""
        reason = f"internal error in {self.phase.value}: {type(exc).__name__}: {exc}"
        self.event("error", reason, traceback="".join(traceback.format_exception(exc)))
        if self.fly_started is not None and self.fly_time == 0.0:
            self.fly_time = self.clock.monotonic() - self.fly_started
        if self.phase in (Phase.TAKEOFF, Phase.ALIGN, Phase.FLY) and self.link.dialect is not None:
            try:
                self._hold()
                self._land("braking and landing after the error")
            except Exception as again:  # the link itself may be what failed: the autopilot's own failsafe acts
                self.event("error", f"could not land after the error: {type(again).__name__}: {again}")
        return ExitCode.INTERNAL_ERROR, reason

    def _on_signal(self, signum, frame) -> None:
        self.stop_signal = signum

    def _warm_up(self) -> None:
        """First calls of the renderer and the ONNX session cost up to a second on a loaded CPU: pay it before the
        autopilot expects a setpoint stream (PX4 fails safe 1 s after the last one)."""
        self.depth_source.warm_up()
        h, w = self.runtime.cfg.camera.height, self.runtime.cfg.camera.width
        goal = self.o.goal_enu if self.o.goal_enu is not None else np.array([10.0, 0.0, 5.0])
        depth_u8, state = self.runtime.observe(np.full((h, w), np.inf, np.float32), np.zeros(3), np.zeros(3), 0.0, 0.0,
                                               goal)
        self.runtime.act(depth_u8, state)

    def _run(self) -> tuple[ExitCode, str]:
        link, o, fly = self.link, self.o, self.fly
        if self.log is not None:  # the camera mount (/tf_static) and calibration, once, at the flight's start
            self.log.camera(time.time_ns(), self.runtime.cfg.camera)
        self._warm_up()
        self.enter(Phase.CONNECT, f"waiting for an autopilot heartbeat on {o.mavlink}")
        if not link.wait(lambda: link.dialect is not None and link.state.t_heartbeat > 0 or self.stop_signal,
                         fly.setup_timeout):
            return ExitCode.SETUP_FAILED, f"no autopilot heartbeat within {fly.setup_timeout:.0f} s"
        if self.stop_signal:
            return ExitCode.INTERRUPTED, "interrupted before take-off"
        self.event("autopilot", f"{link.dialect.name} (system {link.target_system}, mode {link.state.mode}, "
                                f"{'armed' if link.state.armed else 'disarmed'})")

        self.enter(Phase.WAIT_POSITION, "requesting LOCAL_POSITION_NED and ATTITUDE at 20 Hz")
        failed = self._wait_position() or self._resolve_route() or self._takeoff()
        if failed is not None:
            return failed
        legs = self.route.legs
        for n, leg in enumerate(legs):
            self.o.goal_enu = leg.goal_enu
            if leg.seq is not None:
                self.link.mission_progress(leg.seq, reached=False)
            if len(legs) > 1:
                self.event("mission", f"leg {n + 1} of {len(legs)}: {leg.label} (item {leg.seq}) at "
                                      f"{np.round(leg.goal_enu, 1).tolist()} ENU", seq=leg.seq)
            if fly.align and self.runtime.cfg.episode.start_yaw == "goal":
                self.align_started = self.clock.monotonic()
                if self.fly_started is None:
                    self.fly_started = self.align_started
                self.enter(Phase.ALIGN, f"yawing to face the goal (within {fly.align_tolerance_deg:.0f} deg): the "
                                        "policy was trained from that start")
            else:
                self._enter_fly()
            code, reason = self._fly()
            reached = code is ExitCode.OK and reason.startswith("goal reached")
            if reached and leg.seq is not None:
                self.link.mission_progress(leg.seq, reached=True)
            if not reached or n == len(legs) - 1:
                break
            self.event("mission", f"item {leg.seq} reached ({reason})", seq=leg.seq)
        self.fly_time = self.clock.monotonic() - self.fly_started
        if code is ExitCode.OK and self.route.end == "rtl":
            if not self._return_home(reason):
                return ExitCode.LAND_TIMEOUT, reason + "; no touchdown after RTL within its timeout"
            return code, reason + "; returned home"
        if code in (ExitCode.OK, ExitCode.GEOFENCE, ExitCode.INTERRUPTED):
            if not self._land(reason):
                reason += f"; no touchdown within the land timeout ({self.fly.land_timeout:.0f} s)"
                if code == ExitCode.OK:
                    return ExitCode.LAND_TIMEOUT, reason
        return code, reason

    def _enter_fly(self, why: str = "") -> None:
        self.policy_started = self.clock.monotonic()
        if self.fly_started is None:
            self.fly_started = self.policy_started
        self.enter(Phase.FLY, (why + "; " if why else "") + f"policy at {self.fly.rate_hz:.0f} Hz towards goal "
                   f"{np.round(self.o.goal_enu, 1).tolist()} (ENU)")

    def _align_command(self, st) -> np.ndarray | None:
        """Zero velocity and a proportional yaw rate towards the goal's bearing, or None once facing it (or on timeout:
        the policy then takes over, as it would have to from any heading)."""
        fly = self.fly
        to_goal = self.o.goal_enu[:2] - st.position[:2]
        error = float(frames.wrap_angle(np.arctan2(to_goal[1], to_goal[0]) - st.yaw))
        took = self.clock.monotonic() - self.align_started
        if abs(error) <= np.radians(fly.align_tolerance_deg) or took >= fly.align_timeout:
            self._enter_fly(f"heading error {np.degrees(error):.0f} deg after {took:.1f} s")
            return None
        rate_max = float(self.safety.limits.action_high[3])
        return np.array([0.0, 0.0, 0.0, np.clip(1.5 * error, -rate_max, rate_max)])

    def _resolve_route(self) -> tuple[ExitCode, str] | None:
        """The goals to fly: --goal as given; --goal-gps and --mission through the autopilot's home position (and
        its mission). Each goal passes goal_problem; a problem is ExitCode.USAGE, before anything arms."""
        from dprl_flight.fly.goals import Leg, Route, gps_to_local, mission_route

        o, link = self.o, self.link
        if o.goal_enu is not None:
            self.route = Route([Leg(np.asarray(o.goal_enu, float))])
            return None
        flag = "--mission" if o.mission else "--goal-gps " + " ".join(f"{v:g}" for v in o.goal_gps)
        link.state.home = None
        for _ in range(3):  # HOME_POSITION on request (ArduPilot and PX4 both answer MAV_CMD_REQUEST_MESSAGE)
            link.request_message(MAV.MAVLINK_MSG_ID_HOME_POSITION)
            if link.wait(lambda: link.state.home is not None, 2.0):
                break
        home = link.state.home
        if home is None:
            return ExitCode.USAGE, f"{flag}: the autopilot's home position is unknown (no HOME_POSITION in 6 s)"
        self.event("home", f"home {home[0]:.7f} {home[1]:.7f} at {home[2]:.1f} m AMSL, local "
                           f"{np.round(home[3], 2).tolist()} ENU")
        try:
            if o.mission:
                self.route = mission_route(link.download_mission(), home)
            else:
                self.route = Route([Leg(gps_to_local(*o.goal_gps, home), label="GPS goal")])
        except ValueError as exc:
            return ExitCode.USAGE, f"{flag}: {exc}"
        for text in self.route.skipped:
            self.event("mission", f"skipped {text}")
        for leg in self.route.legs:
            problem = goal_problem(leg.goal_enu, self.fly, o.world)
            if problem is not None:
                where = f"mission item {leg.seq}" if leg.seq is not None else flag
                return ExitCode.USAGE, f"{where} -> ENU {np.round(leg.goal_enu, 2).tolist()}: {problem}"
        self.event("route", f"{len(self.route.legs)} goal(s), then {self.route.end.upper()}: "
                            + "; ".join(f"{np.round(leg.goal_enu, 1).tolist()}" for leg in self.route.legs))
        return None

    def _wait_position(self) -> tuple[ExitCode, str] | None:
        link, clock = self.link, self.clock
        end = clock.monotonic() + self.fly.setup_timeout
        last_say, last_request = -np.inf, -np.inf
        while clock.monotonic() < end:
            if self.stop_signal:
                return ExitCode.INTERRUPTED, "interrupted while waiting for a position"
            now = clock.monotonic()
            if now - last_request > 5.0:
                link.request_streams()  # repeated: a request can be lost, or sent before the EKF is up
                last_request = now
            link.poll()
            link.heartbeat()
            self._record()
            st = link.state
            if st.t_position > 0 and st.t_attitude > 0 and st.pose() is not None:
                self.ground_z = float(st.position[2])
                self.safety.limits.ground_z = self.ground_z
                if self.fly.floor:
                    self.safety.limits.floor_z = self.ground_z + self.fly.min_height
                self.event("position", f"local position valid: {np.round(st.position, 2).tolist()} ENU, "
                                       f"yaw {st.yaw:.2f} rad; floor "
                                       + (f"{self.safety.limits.floor_z:.2f} m" if self.fly.floor else "off")
                                       + f", ceiling {self.safety.limits.ceiling_z:.2f} m",
                           take_off_point=[float(c) for c in st.position])
                return None
            if now - last_say >= 1.0:
                waiting = [n for n, t in (("LOCAL_POSITION_NED", st.t_position), ("ATTITUDE", st.t_attitude)) if not t]
                self.say(f"waiting for {', '.join(waiting) or 'a finite position'} (an ArduCopter EKF needs ~40 s "
                         "after boot)")
                last_say = now
            clock.sleep(0.02)
        return ExitCode.SETUP_FAILED, f"no valid local position within {self.fly.setup_timeout:.0f} s"

    # ------------------------------------------------------ what the dialects' sequences call (the `pilot`)

    def set_mode(self, name: str, timeout: float = 5.0) -> bool:
        link, clock = self.link, self.clock
        self.commanded_mode = name
        end = clock.monotonic() + timeout
        while clock.monotonic() < end:
            link.set_mode(name)
            if link.wait(lambda: link.state.mode == name, 1.0):
                self.event("mode", f"mode {name}")
                return True
        return False

    def arm(self) -> bool:
        link, clock = self.link, self.clock
        end = clock.monotonic() + self.fly.setup_timeout
        while clock.monotonic() < end and not self.stop_signal:
            result = link.command_ack(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 2.0, 1)
            if link.wait(lambda: link.state.armed, 1.0):
                self.event("arming", "armed")
                return True
            texts = list(dict.fromkeys(t for _, _, t in link.state.statustext[-3:]))
            self.say(f"arming refused (result {result}; {'; '.join(texts) or 'no reason given'}), retrying")
            link.wait(lambda: False, 1.0)
        return False

    def stream_hold(self, seconds: float) -> None:
        """Wait `seconds` while the link polls (and streams, inside `streaming(True)`)."""
        self.link.wait(lambda: False, seconds)

    @contextlib.contextmanager
    def streaming(self, on: bool = True):
        """While inside, every wait of the link keeps a 10 Hz zero-velocity stream (PX4: OFFBOARD needs > 2 Hz
        setpoints before it is accepted and fails safe COM_OF_LOSS_T after the last one)."""
        previous = self._streaming
        self._streaming = on or previous
        try:
            yield
        finally:
            self._streaming = previous

    def _idle(self) -> None:
        """What every wait of the link does between polls: keep the hold stream up (inside streaming(True)) and
        record the vehicle (outside ALIGN / FLY)."""
        if self._streaming:
            self._stream_hold()
        self._record()

    def _record(self, final: bool = False) -> None:
        """Outside ALIGN and FLY, whose ticks log themselves with their setpoints: the vehicle state, its pose and the
        depth source's newest frame at most fly.rate_hz, from the first position to the disarm, so that the record
        covers connecting, take-off and landing too. A state the safety layer finds implausible is logged with its
        verdict, and left out of /pose (and so of the flight's metrics). `final`: the state the flight ends in (the
        disarm), whatever the phase and the rate."""
        st, now = self.link.state, self.clock.monotonic()
        if self.log is None or not st.t_position:
            return
        if not final and (self.phase in (Phase.ALIGN, Phase.FLY) or st.t_position == self._recorded_t
                          or now - self._last_record < 1.0 / self.fly.rate_hz):
            return
        self._recorded_t, self._last_record = st.t_position, now
        problem = self.safety.state_problem(st.position, st.velocity, st.yaw, st.yaw_rate, position_t=st.t_position)
        pose = st.pose() if problem is None else None
        t_ns = time.time_ns()
        if pose is not None and not isinstance(self.depth_source, ReplayDepth):  # a replay's frames are for FLY
            frame = self.depth_source.latest(pose, attitude=st.attitude())
            if frame is not None and frame.t != self._recorded_depth_t:
                self._recorded_depth_t = frame.t
                self.log.depth(t_ns, frame.depth_m.astype(np.float32),
                               capture_ns=t_ns - int(max(0.0, now - frame.t) * 1e9))
        self._log_vehicle(t_ns, st, pose, problem, commanded=None)

    def _log_vehicle(self, t_ns: int, st, pose, problem, commanded) -> None:
        """/pose (a plausible state only), /vehicle/state (every state, with the safety layer's word on it)."""
        if pose is not None:  # a body-mounted camera tilts with base_link: its /tf carries roll and pitch
            attitude = st.attitude() if self.runtime.cfg.camera.mount == "body" else None
            self.log.pose(t_ns, st.position, st.yaw, time_boot_ms=st.time_boot_ms, attitude=attitude)
        record = {"position_enu": st.position.tolist(), "velocity_enu": st.velocity.tolist(),
                  "speed": float(np.linalg.norm(st.velocity)),
                  "goal_distance": float(np.linalg.norm(st.position - self.o.goal_enu)) if self.o.goal_enu is not None
                  else None,
                  "yaw": st.yaw, "yaw_rate": st.yaw_rate, "roll": st.roll, "pitch": st.pitch, "mode": st.mode,
                  "armed": st.armed, "phase": self.phase.value, "time_boot_ms": st.time_boot_ms,
                  "plausible": problem is None, "state_problem": problem.reason if problem is not None else None}
        if commanded is not None:
            record["commanded_velocity_enu"] = commanded
        self.log.vehicle_state(t_ns, record)

    def _hold(self) -> None:
        """A zero-velocity setpoint."""
        fields = self.link.velocity_setpoint(np.zeros(4), "world")
        if self.log is not None:
            self.log.setpoint(time.time_ns(), {**_setpoint_log(fields), "source": "safety"})

    def _stream_hold(self) -> None:
        now = self.clock.monotonic()
        if now - self._last_hold >= 0.1:
            self._hold()
            self._last_hold = now

    def _takeoff(self) -> tuple[ExitCode, str] | None:
        link, clock, fly = self.link, self.clock, self.fly
        self.enter(Phase.TAKEOFF)
        alt = fly.takeoff_alt if fly.takeoff_alt is not None else (
            float(self.o.world.start[2]) if self.o.world is not None else 5.0)
        failed = link.dialect.take_off(self, alt)
        if failed is not None:
            self.event("takeoff", failed)
            return ExitCode.SETUP_FAILED, failed
        self.event("takeoff", f"climbing to {alt:.1f} m")
        end = clock.monotonic() + max(30.0, 4 * alt)
        next_tick = clock.monotonic()
        while clock.monotonic() < end:
            if self.stop_signal:
                return ExitCode.INTERRUPTED, "interrupted during take-off"
            link.poll()
            link.heartbeat()
            self._record()
            z = link.state.position[2]
            if np.isfinite(z) and z >= alt - 0.3:
                self.event("takeoff", f"at {z:.1f} m")
                return None
            if clock.monotonic() >= next_tick:
                climb = link.dialect.climb_setpoint(z, alt)
                if climb is not None:
                    link.velocity_setpoint(climb, "world")
                next_tick += 1.0 / fly.rate_hz
            clock.sleep(0.01)
        self.event("takeoff", f"did not reach {alt:.1f} m in time")
        return ExitCode.SETUP_FAILED, f"take-off did not reach {alt:.1f} m"

    # ------------------------------------------------------------------------------------------- flying

    def _policy_action(self, depth_m, st):
        """(action, depth_u8, state) from the policy, or (NaN action, None, None) with the problem logged once: a
        state or depth the policy cannot run on is the safety layer's to brake on, never an exception."""
        try:
            return self.runtime.step(depth_m, st.position, st.velocity, st.yaw, st.yaw_rate, self.o.goal_enu)
        except ValueError as exc:  # ContractError (a wrong depth shape) included
            text = f"policy input refused: {exc}"
            self._input_errors[text] = self._input_errors.get(text, 0) + 1
            if self._input_errors[text] == 1:
                self.event("input", text)
            return np.full(4, np.nan), None, None

    def _fly(self) -> tuple[ExitCode, str]:
        link, o, fly, clock = self.link, self.o, self.fly, self.clock
        period = 1.0 / fly.rate_hz
        next_tick = clock.monotonic()
        last_status = -np.inf
        last_pos = None
        depth_frame = None
        offboard = link.dialect.offboard_mode
        seen_text = len(link.state.statustext)
        last_verdict = None
        while True:
            if self.stop_signal:
                self.event("signal", f"signal {self.stop_signal}: braking and landing")
                self._hold()
                return ExitCode.INTERRUPTED, f"interrupted by signal {self.stop_signal}"
            link.poll()
            link.heartbeat()
            now = clock.monotonic()
            st = link.state
            new_texts = st.statustext[seen_text:]
            seen_text = len(st.statustext)
            for _, sev, text in new_texts:
                self.event("statustext", f"autopilot: {text}", severity=sev)
            hb_age = now - st.t_heartbeat
            ground = self._ground_problem(st, new_texts, hb_age <= fly.heartbeat_timeout, now)
            if ground is not None:
                return self._stop_on_ground(*ground)
            if hb_age <= fly.heartbeat_timeout and st.mode != offboard:
                failsafe = any("failsafe" in t.lower() for _, _, t in st.statustext[-5:])
                self.event("mode", f"mode changed to {st.mode} (not by the bridge): stopped commanding")
                return ((ExitCode.FAILSAFE, f"autopilot failsafe switched to {st.mode}") if failsafe else
                        (ExitCode.OPERATOR, f"operator switched to {st.mode}"))
            if now < next_tick:
                clock.sleep(min(0.005, next_tick - now))
                continue
            next_tick += period
            if next_tick < now:
                next_tick = now + period  # fell behind: skip the missed ticks rather than burst-send them

            # ALIGN and FLY are flight: the below-ground rule applies while armed
            judged = dict(position_t=st.t_position, roll=st.roll, pitch=st.pitch, flying=st.armed)
            state_problem = self.safety.state_problem(st.position, st.velocity, st.yaw, st.yaw_rate, **judged)
            pose = st.pose() if state_problem is None else None
            frame = self.depth_source.latest(pose, attitude=st.attitude() if pose is not None else None)
            if frame is not None:
                depth_frame = frame
            action, depth_u8, state = np.full(4, np.nan), None, None
            align = self._align_command(st) if self.phase is Phase.ALIGN and pose is not None else None
            aligning = align is not None
            if aligning:
                action = align
            elif pose is not None and depth_frame is not None:
                action, depth_u8, state = self._policy_action(depth_frame.depth_m, st)
            # a frame is as old as the older of its capture stamp and its arrival
            depth_t = min(depth_frame.t, depth_frame.t_arrival) if depth_frame is not None else None
            decision = self.safety.check(action, depth_t=depth_t, state_t=st.t_state, heartbeat_t=st.t_heartbeat,
                                         position=st.position, velocity=st.velocity, yaw=st.yaw, yaw_rate=st.yaw_rate,
                                         **judged)
            t_ns = time.time_ns()
            if decision.verdict is not Verdict.POLICY:
                self.interventions[decision.verdict.value] = self.interventions.get(decision.verdict.value, 0) + 1
                # a clamp is logged once, a verdict that lasts (floor, jump, ...) once per stretch of ticks under
                # it, the rest every time
                if (decision.verdict is Verdict.CLAMP and self.interventions["clamp"] == 1
                        or decision.verdict in STRETCH_VERDICTS and decision.verdict is not last_verdict
                        or decision.verdict not in (Verdict.CLAMP, *STRETCH_VERDICTS)):
                    self.event("safety", f"{decision.verdict.value}: {decision.reason}", verdict=decision.verdict.value)
            last_verdict = decision.verdict
            if decision.verdict is Verdict.STOP:
                return ExitCode.LINK_LOST, decision.reason
            fields = link.velocity_setpoint(decision.action, self.runtime.action_frame)
            self.ticks += 1
            self.policy_ticks += self.phase is Phase.FLY
            if self.log is not None:
                source = ("safety" if decision.verdict not in (Verdict.POLICY, Verdict.CLAMP) else
                          "align" if aligning else "policy")
                self.log.setpoint(t_ns, {**_setpoint_log(fields), "source": source})
                if depth_u8 is not None:
                    # the frame's capture instant on the log clock, and (a body-fixed camera) the attitude then
                    age = max(0.0, now - depth_frame.t)
                    self.log.depth(t_ns, depth_frame.depth_m.astype(np.float32), capture_ns=t_ns - int(age * 1e9))
                    extra = {"verdict": decision.verdict.value, "depth_age_s": round(age, 4)}
                    if self.runtime.cfg.camera.mount == "body":
                        seen = st.attitude_at(depth_frame.t)
                        if seen is not None:
                            extra["camera_attitude"] = [round(float(a), 5) for a in seen]
                    self.log.policy_tick(t_ns, depth_u8, state, np.asarray(action, dtype=np.float32), extra)
                self._log_vehicle(t_ns, st, pose, state_problem, self._commanded_world(decision.action, st))
            dist = float(np.linalg.norm(st.position - o.goal_enu)) if pose is not None else np.nan
            if pose is not None:
                if last_pos is not None:
                    self.path_length += float(np.linalg.norm(st.position - last_pos))
                last_pos = st.position.copy()
            if decision.verdict is Verdict.LAND:
                return ExitCode.GEOFENCE, decision.reason
            if dist < o.accept_radius:
                return ExitCode.OK, f"goal reached ({dist:.1f} m)"
            if self.phase is Phase.FLY and now - self.policy_started >= fly.max_time:
                return ExitCode.OK, f"max-time {fly.max_time:.0f} s reached"
            if now - last_status >= 1.0:
                verdict = 'align' if aligning and decision.verdict is Verdict.POLICY else decision.verdict.value
                faults = self.faults()
                self.say(f"{st.mode} {'armed' if st.armed else 'disarmed'} pos {np.round(st.position, 1).tolist()} "
                         f"goal {dist:.1f} m cmd {np.round(decision.action, 2).tolist()} [{verdict}]"
                         + (f" | {faults}" if faults else ""))
                self._log_depth_faults()
                last_status = now

    def _ground_problem(self, st, new_texts, heartbeat_fresh: bool, now: float) -> tuple[ExitCode, str] | None:
        """Why the vehicle must no longer be commanded although it should be flying (ALIGN, FLY), or None: a crash or
        "Hit ground" text, the emergency state, disarmed (by whom the height tells), the landed state ON_GROUND, or
        (for an autopilot that says nothing) low and a fast descent stopped at once (fly.ground_impact_speed), or low
        and vertically still for fly.ground_time."""
        fly = self.fly
        hit = [t for _, _, t in new_texts if "crash" in t.lower() or "hit ground" in t.lower()]
        if hit:
            return ExitCode.CRASH, f"the vehicle reported a crash: {hit[0]!r}"
        if st.system_status == MAV.MAV_STATE_EMERGENCY:
            return ExitCode.CRASH, "the vehicle reported a crash (system status EMERGENCY)"
        height = float(st.position[2] - self.ground_z)  # NaN without a position: no rule below fires on it
        if heartbeat_fresh and not st.armed:
            if height < fly.ground_height:
                return ExitCode.CRASH, f"disarmed on the ground ({height:.2f} m above the take-off point)"
            return ExitCode.DISARMED, f"disarmed in flight at {height:.1f} m (not by the bridge)"
        # a landed state from before ALIGN may still say where the climb began
        if st.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND and st.t_landed_state > self.fly_started:
            return ExitCode.CRASH, f"the autopilot reports the vehicle on the ground ({height:.2f} m)"
        # vertically still, not still: PX4's SIH slides on the ground at ~0.5 m/s after a hard touchdown; a height
        # under the ground is a bad report (the below_ground verdict), not ground contact
        vz = float(st.velocity[2])
        climb = abs(vz)
        t_prev, vz_prev = self._last_vz
        new_sample = st.t_position > t_prev
        if new_sample:
            self._last_vz = (st.t_position, vz)
        low = -fly.below_ground_margin <= height < fly.ground_height
        if low and climb < fly.ground_speed:
            # a touchdown: a fast descent stopped from one sample to the next (within 0.5 s)
            if new_sample and vz_prev <= -fly.ground_impact_speed and st.t_position - t_prev <= 0.5:
                return ExitCode.CRASH, (f"touched down: {height:.2f} m above the take-off point, descending at "
                                        f"{-vz_prev:.1f} m/s, then {climb:.2f} m/s")
            if self._low_since is None:
                self._low_since = now
            elif now - self._low_since >= fly.ground_time:
                return ExitCode.CRASH, (f"on the ground: {height:.2f} m above the take-off point, vertical speed "
                                        f"{climb:.2f} m/s for {now - self._low_since:.1f} s")
        else:
            self._low_since = None
        return None

    def _stop_on_ground(self, code: ExitCode, reason: str) -> tuple[ExitCode, str]:
        """No more setpoints: a grounded or disarmed vehicle is never commanded. Disarm (unforced: an autopilot
        refuses it in the air), else the land mode, each asked once; the flight ends with `code` at once."""
        link = self.link
        self.event("ground", f"{reason}: stopped commanding", exit_code=int(code))
        if link.state.armed:
            link.command_ack(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0)
            if not link.wait(lambda: not link.state.armed, 1.0):
                link.set_mode(link.dialect.land_mode)
                link.wait(lambda: link.state.mode == link.dialect.land_mode, 1.0)
            self.event("ground", "disarmed" if not link.state.armed else f"still armed, mode {link.state.mode}")
        self._record(final=True)
        return code, reason

    def _commanded_world(self, action, st) -> list[float]:
        """The world-frame (ENU) velocity a setpoint of `action` commands: the policy's heading-frame action turned by
        the vehicle's yaw (the autopilot applies MAV_FRAME_BODY_NED at its own yaw), a world-frame one as it is."""
        v = np.asarray(action, dtype=np.float64)[:3]
        if self.runtime.action_frame == "heading":
            v = frames.heading_to_world(v, st.yaw)
        return [float(c) for c in v]

    def _return_home(self, why: str) -> bool:
        """The dialect's return-to-launch mode (a mission ending in RTL); wait for the disarm at home."""
        link = self.link
        self.enter(Phase.LAND, f"{why}; returning to launch ({link.dialect.rtl_mode})")
        self._hold()
        link.dialect.return_to_launch(self)
        home = link.state.home[3] if link.state.home is not None else np.zeros(3)
        timeout = self.fly.land_timeout + float(np.linalg.norm(link.state.position[:2] - home[:2]))  # 1 m/s or more
        landed = link.wait(lambda: not link.state.armed, timeout)
        self.event("landing", "home, landed and disarmed" if landed else f"no touchdown within {timeout:.0f} s of RTL")
        self._record(final=True)
        return landed

    def _land(self, why: str) -> bool:
        link = self.link
        self.enter(Phase.LAND, why)
        self._hold()
        link.dialect.land(self)
        landed = link.wait(lambda: not link.state.armed, self.fly.land_timeout)
        self.event("landing", "landed and disarmed" if landed else "no touchdown within the land timeout")
        self._record(final=True)
        return landed


# verdicts logged once per stretch of ticks under them (they last while the vehicle is where it is)
STRETCH_VERDICTS = (Verdict.FLOOR, Verdict.CEILING, Verdict.BELOW_FLOOR, Verdict.BELOW_GROUND, Verdict.JUMP,
                    Verdict.TILT)


def _setpoint_log(fields: dict) -> dict:
    return {k: fields[k] for k in ("coordinate_frame", "type_mask", "vx", "vy", "vz", "yaw_rate")}


def policy_metadata(path: Path, contract: dict, fly: FlyConfig | None = None,
                    realsense=None) -> dict[str, dict[str, str]]:
    """MCAP metadata records: the policy (file hash, contract), its config, the flight config (and the RealSense
    group, its SDK filters, when given), the software version."""
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    meta = {"policy": {"path": str(path), "sha256": digest, "contract": json.dumps(contract)},
            "config": {"config": json.dumps(contract.get("config", {}))},
            "fly": {"config": json.dumps(to_dict(fly if fly is not None else FlyConfig()))},
            "software": {"dprl_flight": __version__}}
    if realsense is not None:
        meta["realsense"] = {"config": json.dumps(to_dict(realsense))}
    return meta
