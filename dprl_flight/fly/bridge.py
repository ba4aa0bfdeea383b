"""The flight bridge: depth + vehicle state -> policy -> safety layer -> MAVLink velocity / yaw-rate setpoints.

An explicit, logged state machine in the manner of the PX4 offboard examples:

    CONNECT -> WAIT_POSITION -> TAKEOFF -> ALIGN -> FLY -> LAND -> DONE

    CONNECT        wait for an autopilot HEARTBEAT; tell ArduPilot from PX4 by HEARTBEAT.autopilot
    WAIT_POSITION  ask for LOCAL_POSITION_NED and ATTITUDE, wait until both arrive (ArduCopter sends no local
                   position until its EKF uses GPS, ~40 s after boot)
    TAKEOFF        ArduPilot Copter: GUIDED, arm (retried while pre-arm checks refuse), NAV_TAKEOFF to the start
                   height; PX4: stream zero-velocity setpoints above 2 Hz, then OFFBOARD, arm, climb by velocity
    ALIGN          yaw in place until the vehicle faces the goal (10 deg, 30 s at most), with the same safety checks:
                   training episodes start facing it (episode.start_yaw = "goal"), and the camera sees 120 deg, so a
                   policy started facing away would fly sideways into what it cannot see (skipped for policies
                   trained from random headings, and with --no-align)
    FLY            the policy at 10 Hz; every setpoint passes the safety layer (dprl_flight.fly.safety)
    LAND           the dialect's land mode; wait for the disarm on touchdown

Every transition and every safety intervention is printed and written to the flight log as an event.
"""

from __future__ import annotations

import enum
import hashlib
import json
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dprl_flight import __version__, frames
from dprl_flight.fly.dialects import MAV
from dprl_flight.fly.link import MavLink
from dprl_flight.fly.safety import SafetyLayer, SafetyLimits, Verdict


class ExitCode(enum.IntEnum):
    """dprl-fly's exit status: 0 when the flight ended under control, a distinct code per cause otherwise."""

    OK = 0  # goal reached, or --max-time reached, and landed
    USAGE = 2  # bad flag, file or world
    CRASH = 3  # the vehicle reported a crash (or an emergency state)
    LINK_LOST = 4  # autopilot heartbeat lost > 2 s: commanding stopped, the autopilot's failsafe acts
    FAILSAFE = 5  # the autopilot left the offboard mode on its own failsafe
    POLICY_REFUSED = 6  # the ONNX model's contract does not fit (shape, frame, version)
    OPERATOR = 7  # an operator changed the mode away from GUIDED/OFFBOARD: the bridge stopped commanding
    SETUP_FAILED = 8  # no heartbeat / position / arming / takeoff within the set-up timeout
    GEOFENCE = 9  # left the geofence: braked and landed
    INTERRUPTED = 10  # SIGINT/SIGTERM: braked, landed, log closed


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
    goal_enu: np.ndarray  # (3,) local metres, world frame (ENU, z up)
    world: object | None = None  # World: geofence from its bounds, obstacles for --depth sim and the log
    depth: str = "sim"
    noisy_depth: bool = False
    log_path: Path | None = None
    max_time: float = 120.0  # seconds of FLY before landing anyway
    align: bool = True  # ALIGN before FLY (skipped for policies trained from random headings)
    align_tolerance_deg: float = 10.0  # heading error at which the policy takes over
    align_timeout: float = 30.0  # seconds of ALIGN before the policy takes over anyway
    rate_hz: float = 10.0
    takeoff_alt: float | None = None  # None: the world's start height (5 m in the paper)
    setup_timeout: float = 90.0
    fence: np.ndarray | None = None  # (3, 2) ENU; None: the world's bounds (or +-100 m, 0.2..30 m)
    accept_radius: float = 2.0
    land_timeout: float = 60.0
    out: object = sys.stdout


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

    def line(self) -> str:
        inter = ", ".join(f"{k} {v}" for k, v in sorted(self.interventions.items())) or "none"
        return (f"dprl-fly: {self.exit_code.name} ({int(self.exit_code)}): {self.reason} | {self.autopilot}, "
                f"{self.fly_time_s:.1f} s flown, {self.ticks} ticks, {self.path_length_m:.1f} m, goal distance "
                f"{self.final_goal_distance_m:.1f} m, safety interventions: {inter}"
                + (f" | log {self.log}" if self.log else ""))


class Bridge:
    def __init__(self, opts: FlyOptions, runtime, depth_source, log=None):
        self.o, self.runtime, self.depth_source, self.log = opts, runtime, depth_source, log
        self.link = MavLink(opts.mavlink, log)
        self.phase = Phase.CONNECT
        self.stop_signal = None
        self.interventions: dict[str, int] = {}
        self.commanded_mode: str | None = None
        self.t0 = time.monotonic()
        fence = opts.fence
        if fence is None:
            fence = (np.asarray(opts.world.bounds, dtype=float) if opts.world is not None
                     else np.array([[-100.0, 100.0], [-100.0, 100.0], [0.2, 30.0]]))
        # the ground is not a fence: take-off and landing happen below the flight area's lower bound
        fence = fence.copy()
        fence[2, 0] = -np.inf
        self.safety = SafetyLayer(SafetyLimits(runtime.action_low, runtime.action_high, fence))
        self.path_length = 0.0
        self.ticks = 0
        self.fly_started = None  # ALIGN + FLY
        self.policy_started = None  # FLY
        self.fly_time = 0.0
        self._last_hold = 0.0

    # ----------------------------------------------------------------------------------------- reporting

    def say(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t0:6.1f} s] {self.phase.value:13s} {text}", file=self.o.out, flush=True)

    def event(self, kind: str, text: str, **data) -> None:
        self.say(text)
        if self.log is not None:
            self.log.event(time.time_ns(), kind, text, phase=self.phase.value, **data)

    def enter(self, phase: Phase, why: str = "") -> None:
        self.phase = phase
        self.event("phase", f"-> {phase.value}" + (f": {why}" if why else ""))

    # ------------------------------------------------------------------------------------------ the run

    def run(self) -> FlightSummary:
        # signal handlers can only be installed from the main thread; elsewhere callers set `stop_signal`
        in_main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
        try:
            code, reason = self._run()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        st = self.link.state
        goal_dist = float(np.linalg.norm(st.position - self.o.goal_enu)) if np.all(np.isfinite(st.position)) else np.nan
        summary = FlightSummary(code, reason, self.fly_time,
                                self.ticks, self.path_length, goal_dist, dict(self.interventions),
                                self.link.dialect.name if self.link.dialect else "?",
                                str(self.o.log_path) if self.o.log_path else None)
        self.phase = Phase.DONE
        self.event("end", summary.line(), exit_code=int(code), reason=reason)
        return summary

    def _on_signal(self, signum, frame) -> None:
        self.stop_signal = signum

    def _run(self) -> tuple[ExitCode, str]:
        link, o = self.link, self.o
        self.enter(Phase.CONNECT, f"waiting for an autopilot heartbeat on {o.mavlink}")
        if not link.wait(lambda: link.dialect is not None and link.state.t_heartbeat > 0 or self.stop_signal,
                         o.setup_timeout):
            return ExitCode.SETUP_FAILED, f"no autopilot heartbeat within {o.setup_timeout:.0f} s"
        if self.stop_signal:
            return ExitCode.INTERRUPTED, "interrupted before take-off"
        self.event("autopilot", f"{link.dialect.name} (system {link.target_system}, mode {link.state.mode}, "
                                f"{'armed' if link.state.armed else 'disarmed'})")

        self.enter(Phase.WAIT_POSITION, "requesting LOCAL_POSITION_NED and ATTITUDE at 20 Hz")
        failed = self._wait_position() or self._takeoff()
        if failed is not None:
            return failed
        if o.align and self.runtime.cfg.episode.start_yaw == "goal":
            self.enter(Phase.ALIGN, f"yawing to face the goal (within {o.align_tolerance_deg:.0f} deg): the policy "
                                    "was trained from that start")
        else:
            self._enter_fly()
        code, reason = self._fly()
        self.fly_time = time.monotonic() - self.fly_started
        if code in (ExitCode.OK, ExitCode.GEOFENCE, ExitCode.INTERRUPTED):
            landed = self._land(reason)
            if not landed and code == ExitCode.OK:
                return ExitCode.SETUP_FAILED, reason + "; but no touchdown within the land timeout"
        return code, reason

    def _enter_fly(self, why: str = "") -> None:
        self.policy_started = time.monotonic()
        self.enter(Phase.FLY, (why + "; " if why else "") + f"policy at {self.o.rate_hz:.0f} Hz towards goal "
                   f"{np.round(self.o.goal_enu, 1).tolist()} (ENU)")

    def _align_command(self, st) -> np.ndarray | None:
        """Zero velocity and a proportional yaw rate towards the goal's bearing, or None once facing it (or on timeout:
        the policy then takes over, as it would have to from any heading)."""
        o = self.o
        to_goal = o.goal_enu[:2] - st.position[:2]
        error = float(frames.wrap_angle(np.arctan2(to_goal[1], to_goal[0]) - st.yaw))
        took = time.monotonic() - self.fly_started
        if abs(error) <= np.radians(o.align_tolerance_deg) or took >= o.align_timeout:
            self._enter_fly(f"heading error {np.degrees(error):.0f} deg after {took:.1f} s")
            return None
        rate_max = float(self.safety.limits.action_high[3])
        return np.array([0.0, 0.0, 0.0, np.clip(1.5 * error, -rate_max, rate_max)])

    def _wait_position(self) -> tuple[ExitCode, str] | None:
        link, o = self.link, self.o
        end = time.monotonic() + o.setup_timeout
        last_say, last_request = 0.0, -10.0
        while time.monotonic() < end:
            if self.stop_signal:
                return ExitCode.INTERRUPTED, "interrupted while waiting for a position"
            now = time.monotonic()
            if now - last_request > 5.0:
                link.request_streams()  # repeated: a request can be lost, or sent before the EKF is up
                last_request = now
            link.poll()
            link.heartbeat()
            st = link.state
            if st.t_position > 0 and st.t_attitude > 0 and st.pose() is not None:
                self.event("position", f"local position valid: {np.round(st.position, 2).tolist()} ENU, "
                                       f"yaw {st.yaw:.2f} rad")
                return None
            if now - last_say >= 1.0:
                waiting = [n for n, t in (("LOCAL_POSITION_NED", st.t_position), ("ATTITUDE", st.t_attitude)) if not t]
                self.say(f"waiting for {', '.join(waiting)} (an ArduCopter EKF needs ~40 s after boot)")
                last_say = now
            time.sleep(0.02)
        return ExitCode.SETUP_FAILED, f"no valid local position within {o.setup_timeout:.0f} s"

    def _set_mode(self, name: str, timeout: float = 5.0) -> bool:
        link = self.link
        self.commanded_mode = name
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            link.set_mode(name)
            if link.wait(lambda: link.state.mode == name, 1.0):
                self.event("mode", f"mode {name}")
                return True
        return False

    def _hold(self) -> None:
        """A zero-velocity setpoint (also the PX4 pre-OFFBOARD stream)."""
        fields = self.link.velocity_setpoint(np.zeros(4), "world")
        if self.log is not None:
            self.log.setpoint(time.time_ns(), {**_setpoint_log(fields), "source": "safety"})

    def _stream_hold(self) -> None:
        """While the bridge waits on PX4 before FLY, keep a 10 Hz zero-velocity stream: OFFBOARD needs > 2 Hz
        setpoints before it is accepted and fails safe COM_OF_LOSS_T after the last one."""
        now = time.monotonic()
        if now - self._last_hold >= 0.1:
            self._hold()
            self._last_hold = now

    def _arm(self, timeout: float) -> bool:
        link = self.link
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.stop_signal:
            result = link.command_ack(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 2.0, 1)
            if link.wait(lambda: link.state.armed, 1.0):
                self.event("arming", "armed")
                return True
            texts = list(dict.fromkeys(t for _, _, t in link.state.statustext[-3:]))
            self.say(f"arming refused (result {result}; {'; '.join(texts) or 'no reason given'}), retrying")
            link.wait(lambda: False, 1.0)
        return False

    def _takeoff(self) -> tuple[ExitCode, str] | None:
        link, o = self.link, self.o
        self.enter(Phase.TAKEOFF)
        alt = o.takeoff_alt if o.takeoff_alt is not None else (
            float(o.world.start[2]) if o.world is not None else 5.0)
        if link.dialect.name == "ardupilot":
            if not self._set_mode("GUIDED"):
                return ExitCode.SETUP_FAILED, "the autopilot did not switch to GUIDED"
            if not self._arm(o.setup_timeout):
                return ExitCode.SETUP_FAILED, "arming refused"
            result = link.command_ack(MAV.MAV_CMD_NAV_TAKEOFF, 3.0, 0, 0, 0, 0, 0, 0, alt)
            if result != MAV.MAV_RESULT_ACCEPTED:
                self.event("takeoff", f"NAV_TAKEOFF refused (result {result})")
                return ExitCode.SETUP_FAILED, f"NAV_TAKEOFF refused (result {result})"
        else:
            link.on_idle = self._stream_hold
            link.wait(lambda: False, 1.5)  # PX4: > 2 Hz setpoints before OFFBOARD is accepted
            if not self._set_mode("OFFBOARD"):
                return ExitCode.SETUP_FAILED, "the autopilot did not switch to OFFBOARD"
            if not self._arm(o.setup_timeout):
                return ExitCode.SETUP_FAILED, "arming refused"
            link.on_idle = None
        self.event("takeoff", f"climbing to {alt:.1f} m")
        end = time.monotonic() + max(30.0, 4 * alt)
        next_tick = time.monotonic()
        while time.monotonic() < end:
            if self.stop_signal:
                return ExitCode.INTERRUPTED, "interrupted during take-off"
            link.poll()
            link.heartbeat()
            z = link.state.position[2]
            if np.isfinite(z) and z >= alt - 0.3:
                self.event("takeoff", f"at {z:.1f} m")
                return None
            if link.dialect.name == "px4" and time.monotonic() >= next_tick:
                climb = np.array([0.0, 0.0, min(1.5, max(0.3, alt - z)) if np.isfinite(z) else 0.5, 0.0])
                link.velocity_setpoint(climb, "world")
                next_tick += 1.0 / o.rate_hz
            time.sleep(0.01)
        self.event("takeoff", f"did not reach {alt:.1f} m in time")
        return ExitCode.SETUP_FAILED, f"take-off did not reach {alt:.1f} m"

    # ------------------------------------------------------------------------------------------- flying

    def _fly(self) -> tuple[ExitCode, str]:
        link, o, rt = self.link, self.o, self.runtime
        period = 1.0 / o.rate_hz
        self.fly_started = time.monotonic()
        next_tick = self.fly_started
        last_status = 0.0
        last_pos = None
        depth_frame = None
        offboard = link.dialect.offboard_mode
        seen_text = len(link.state.statustext)
        while True:
            if self.stop_signal:
                self.event("signal", f"signal {self.stop_signal}: braking and landing")
                self._hold()
                return ExitCode.INTERRUPTED, f"interrupted by signal {self.stop_signal}"
            link.poll()
            link.heartbeat()
            now = time.monotonic()
            st = link.state
            new_texts = st.statustext[seen_text:]
            seen_text = len(st.statustext)
            for _, sev, text in new_texts:
                self.event("statustext", f"autopilot: {text}", severity=sev)
            if any("crash" in t.lower() for _, _, t in new_texts) or st.system_status == MAV.MAV_STATE_EMERGENCY:
                return ExitCode.CRASH, "the vehicle reported a crash"
            hb_age = now - st.t_heartbeat
            if hb_age <= self.safety.limits.heartbeat_timeout and st.mode != offboard:
                failsafe = any("failsafe" in t.lower() for _, _, t in st.statustext[-5:])
                self.event("mode", f"mode changed to {st.mode} (not by the bridge): stopped commanding")
                return ((ExitCode.FAILSAFE, f"autopilot failsafe switched to {st.mode}") if failsafe else
                        (ExitCode.OPERATOR, f"operator switched to {st.mode}"))
            if now < next_tick:
                time.sleep(min(0.005, next_tick - now))
                continue
            next_tick += period
            if next_tick < now:
                next_tick = now + period  # fell behind: skip the missed ticks rather than burst-send them

            pose = st.pose()
            frame = self.depth_source.latest(pose)
            if frame is not None:
                depth_frame = frame
            action, depth_u8, state = np.full(4, np.nan), None, None
            align = self._align_command(st) if self.phase is Phase.ALIGN and pose is not None else None
            aligning = align is not None
            if aligning:
                action = align
            elif pose is not None and depth_frame is not None:
                action, depth_u8, state = rt.step(depth_frame.depth_m, st.position, st.velocity, st.yaw, st.yaw_rate,
                                                  o.goal_enu)
            depth_age = now - depth_frame.t if depth_frame is not None else np.inf
            decision = self.safety.check(action, depth_age, now - st.t_state, hb_age, st.position)
            t_ns = time.time_ns()
            if decision.verdict is not Verdict.POLICY:
                self.interventions[decision.verdict.value] = self.interventions.get(decision.verdict.value, 0) + 1
                if decision.verdict is not Verdict.CLAMP or self.interventions["clamp"] == 1:
                    self.event("safety", f"{decision.verdict.value}: {decision.reason}", verdict=decision.verdict.value)
            if decision.verdict is Verdict.STOP:
                return ExitCode.LINK_LOST, decision.reason
            fields = link.velocity_setpoint(decision.action, rt.action_frame)
            self.ticks += 1
            if self.log is not None:
                source = ("safety" if decision.verdict not in (Verdict.POLICY, Verdict.CLAMP) else
                          "align" if aligning else "policy")
                self.log.setpoint(t_ns, {**_setpoint_log(fields), "source": source})
                if depth_u8 is not None:
                    self.log.depth(t_ns, depth_frame.depth_m.astype(np.float32))
                    self.log.policy_tick(t_ns, depth_u8, state, np.asarray(action, dtype=np.float32),
                                         {"verdict": decision.verdict.value})
                if pose is not None:
                    self.log.pose(t_ns, st.position, st.yaw)
                self.log.vehicle_state(t_ns, {"position_enu": st.position.tolist(), "velocity_enu": st.velocity.tolist(),
                                              "yaw": st.yaw, "yaw_rate": st.yaw_rate, "mode": st.mode,
                                              "armed": st.armed})
            if pose is not None:
                if last_pos is not None:
                    self.path_length += float(np.linalg.norm(st.position - last_pos))
                last_pos = st.position.copy()
            if decision.verdict is Verdict.LAND:
                return ExitCode.GEOFENCE, decision.reason
            dist = float(np.linalg.norm(st.position - o.goal_enu)) if pose is not None else np.nan
            if dist < o.accept_radius:
                return ExitCode.OK, f"goal reached ({dist:.1f} m)"
            if self.phase is Phase.FLY and now - self.policy_started >= o.max_time:
                return ExitCode.OK, f"--max-time {o.max_time:.0f} s reached"
            if now - last_status >= 1.0:
                self.say(f"{st.mode} {'armed' if st.armed else 'disarmed'} pos {np.round(st.position, 1).tolist()} "
                         f"goal {dist:.1f} m cmd {np.round(decision.action, 2).tolist()} "
                         f"[{'align' if aligning and decision.verdict is Verdict.POLICY else decision.verdict.value}]")
                last_status = now

    def _land(self, why: str) -> bool:
        link = self.link
        self.enter(Phase.LAND, why)
        self._hold()
        link.on_idle = self._stream_hold if link.dialect.name == "px4" else None  # until AUTO.LAND takes over
        if not self._set_mode(link.dialect.land_mode):
            link.command(MAV.MAV_CMD_NAV_LAND)
        link.on_idle = None
        landed = link.wait(lambda: not link.state.armed, self.o.land_timeout)
        self.event("landing", "landed and disarmed" if landed else "no touchdown within the land timeout")
        return landed


def _setpoint_log(fields: dict) -> dict:
    return {k: fields[k] for k in ("coordinate_frame", "type_mask", "vx", "vy", "vz", "yaw_rate")}


def policy_metadata(path: Path, contract: dict) -> dict[str, dict[str, str]]:
    """MCAP metadata records: the policy (file hash, contract), its config, the software version."""
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return {"policy": {"path": str(path), "sha256": digest, "contract": json.dumps(contract)},
            "config": {"config": json.dumps(contract.get("config", {}))},
            "software": {"dprl_flight": __version__}}
