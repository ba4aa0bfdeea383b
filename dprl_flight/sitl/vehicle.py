"""A software-in-the-loop MAVLink vehicle: the project's vehicle dynamics (the light multirotor model or the JSBSim
F450) behind an ArduCopter- or PX4-like MAVLink interface, so that the flight bridge (and any standard GCS library) can
be tested without a real autopilot.

Frames. Inside, everything is the simulator's world frame (ENU, z up, yaw from +x counter-clockwise). On the wire
everything is MAVLink NED. The conversions are the ones in `dprl_flight.frames` and nowhere else. The local NED frame's
origin is the world origin (so NED = frames.enu_to_ned(world position)); home is the start point on the ground.

Time. Every timing rule (EKF delay, GUID_TIMEOUT, COM_OF_LOSS_T, the PX4 > 2 Hz setpoint check, stream intervals, auto
disarm) runs on *simulated* time, which advances `speedup` times faster than the wall clock.

The autopilot rules live in two small strategy classes, `ArduCopterRules` and `PX4Rules`: mode numbers, which modes
can arm, which honour SET_POSITION_TARGET_LOCAL_NED, what the refusals answer, the setpoint timeouts and the default
streams. `SitlVehicle` holds the explicit state (mode, armed, landed, crashed, ekf_ready, failsafe), logs every change
on stdout, and turns the current mode's behaviour into a world-frame [vx, vy, vz, yaw_rate] command for its dynamics.

The MAVLink side (the connection, message dispatch, COMMAND_ACK, PARAM, stream scheduling, the real-time loop) is
`dprl_flight.sitl.server.MavlinkServer`; the telemetry messages are built by `dprl_flight.sitl.telemetry`. The server
drives the vehicle through `arm`, `disarm`, `request_mode`, `request_takeoff`, `note_setpoint` / `accept_setpoint`
(world frame) and `advance`; the vehicle sends only STATUSTEXTs, through its server. `SitlVehicle` constructs its
server and delegates `handle`, `poll`, `run`, `stop` and `close` to it, so it is still the one object to start.

Dynamics. The vehicle flies the configured backend (`dynamics.backend`: the light model, or the JSBSim F450), built
with make_dynamics(..., ground="land") at the SITL's physics rate, and only through its interface: `step`, `stop` (at
rest, motors idle), `settle_on_ground` and `set_dt`. Home is the start point on the ground at the backend's
`rest_height` (light: 0; the F450's CG stands 0.15 m above the ground on its gear).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from dprl_flight import frames
from dprl_flight.config import Config
from dprl_flight.fly.dialects import MAV, TYPE_MASK_VELOCITY_YAW_RATE
from dprl_flight.sitl.rules import RULES, AutopilotRules
from dprl_flight.sitl.server import TYPE_MASK_POSITION, MavlinkServer
from dprl_flight.sitl.telemetry import HOME_LAT, HOME_LON
from dprl_flight.sim.dynamics import make_dynamics
from dprl_flight.sim.world import World

__all__ = [
    "SitlVehicle",
    "SitlState",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "TYPE_MASK_POSITION",
    "HOME_LAT",
    "HOME_LON",
]

# Limits of the simulated vehicle (not of the policy): a setpoint is clipped to these, then the model's lag and
# acceleration limit (cfg.dynamics) shape the response.
MAX_SPEED_XY = 10.0
MAX_SPEED_Z = 3.0
MAX_YAW_RATE = 1.5
POSITION_GAIN = 1.0  # (m/s) per metre of position error in hold / position control
HOLD_MAX_SPEED = 3.0
YAW_GAIN = 2.0  # (rad/s) per radian of heading error
FALL_SPEED = 10.0  # disarmed in the air: the command the model gets (it falls under its acceleration limit)


# ------------------------------------------------------------------------------------------------ state


@dataclass
class SitlState:
    """The SITL vehicle's explicit state (mode, armed, landed, ...); SitlVehicle logs every change of it. Not the
    bridge's dprl_flight.fly.link.VehicleState, which is what the bridge last heard from an autopilot."""

    mode: str
    armed: bool = False
    landed: bool = True
    crashed: bool = False
    ekf_ready: bool = False
    failsafe: bool = False


# ------------------------------------------------------------------------------------------------ vehicle


class SitlVehicle:
    """One simulated multirotor behind a MAVLink endpoint (its `server`, a MavlinkServer).

    `advance(dt)` advances the simulation (rules, control, physics, collisions); `step(dt)` advances it and sends
    the telemetry that is due. `handle(msg)`, `poll()`, `run(max_time)`, `stop()` and `close()` are the server's
    (applying one received pymavlink message, receiving everything pending, the real-time loop). With
    `connection_string=None` there is no link: outgoing messages are appended to `self.sent` (tests).
    """

    def __init__(self, cfg: Config, world: World | None = None, autopilot: str = "ardupilot",
                 connection_string: str | None = None, *, home_alt: float = 0.0, rate: float = 100.0,
                 ekf_delay: float = 3.0, speedup: float = 1.0, sysid: int = 1, heading_deg: float = 0.0,
                 verbose: bool = False, out: Callable[[str], None] | None = None, connection=None):
        if autopilot not in RULES:
            raise ValueError(f"autopilot: unknown {autopilot!r} (choices: {', '.join(RULES)})")
        if not rate > 0:
            raise ValueError(f"rate: must be > 0, got {rate}")
        if not speedup > 0:
            raise ValueError(f"speedup: must be > 0, got {speedup}")
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid: must be in 1..255, got {sysid}")
        self.cfg = cfg
        self.world = world
        self.rules: AutopilotRules = RULES[autopilot]()
        self.rate = float(rate)
        self.dt = 1.0 / self.rate
        self.ekf_delay = float(ekf_delay)
        self.speedup = float(speedup)
        self.sysid = int(sysid)
        self.home_alt = float(home_alt)
        self.verbose = verbose
        self._out = out or (lambda line: print(line, flush=True))
        self.crash_distance = float(cfg.reward.crash_distance)

        dyn = dataclasses.replace(cfg.dynamics, action_frame="world", dt=self.dt,
                                  substeps=max(1, math.ceil(self.dt / 0.01 - 1e-9)), latency=0.0)
        self.model = make_dynamics(dyn, 1, ground="land")
        start_xy = (0.0, 0.0) if world is None else (float(world.start[0]), float(world.start[1]))
        self.home = np.array([start_xy[0], start_xy[1], float(self.model.rest_height)])
        yaw0 = float(frames.yaw_ned_to_enu(math.radians(heading_deg)))
        self.model.reset(slice(0, 1), self.home[None, :], np.array([yaw0]))
        self.model.stop(0)  # standing on the ground, motors idle

        self.time = 0.0
        self.state = SitlState(mode=self.rules.initial_mode)
        # control
        self.control = "idle"  # idle | hold | velocity | position | takeoff | land | rtl
        self.hold_position = self.home.copy()
        self.hold_yaw: float | None = None
        self.velocity_command = np.zeros(4)  # world frame ENU [vx, vy, vz, yaw_rate]
        self.position_target = self.home.copy()
        self.position_feedforward = np.zeros(3)
        self.yaw_target: float | None = None
        self.takeoff_altitude = 0.0
        self.setpoint_times: deque[float] = deque(maxlen=64)
        self.last_setpoint_time = -math.inf
        self.last_velocity_setpoint_time = -math.inf
        self.setpoint_timed_out = False
        self.flown_since_arm = False
        self._landed_since = 0.0
        self.acc_filtered = np.zeros(3)
        self._ignored_setpoints = 0
        self._next_status_line = 1.0
        self.mission: list[dict] = []  # the uploaded mission's items (the server's mission protocol keeps it)
        self.live = None  # a dprl_flight.sitl.live.LiveFeed (dprl-sitl --live): told of every step and state change
        self.server: MavlinkServer = MavlinkServer(self, connection_string, connection=connection)  # attaches itself
        self.log(f"{self.rules.name} SITL sysid {self.sysid} on {connection_string or '<no link>'}; "
                 f"start ENU {self.position.round(2).tolist()} heading {heading_deg:g} deg; "
                 f"rate {self.rate:g} Hz, speedup {self.speedup:g}, EKF ready after {self.ekf_delay:g} s"
                 + (f"; world {world.name!r} ({_solids_text(world)})" if world is not None else ""))
        self.log(f"state: {self.state_text()}")

    # ---------------------------------------------------------------------------------------------- views
    @property
    def position(self) -> np.ndarray:
        return self.model.position[0]

    @property
    def velocity(self) -> np.ndarray:
        return self.model.velocity[0]

    @property
    def yaw(self) -> float:
        return float(self.model.yaw[0])

    @property
    def yaw_rate(self) -> float:
        return float(self.model.yaw_rate[0])

    @property
    def custom_mode(self) -> int:
        return self.rules.custom_mode(self.state.mode)

    # ---------------------------------------------------------------------------------------------- logging
    def log(self, text: str) -> None:
        self._out(f"[sitl {self.time:8.2f}] {text}")

    def state_text(self) -> str:
        s = self.state
        return (f"mode={s.mode} armed={s.armed} landed={s.landed} crashed={s.crashed} ekf_ready={s.ekf_ready}"
                f" failsafe={s.failsafe}")

    def set_state(self, **changes) -> None:
        """Change fields of the explicit state, logging each change."""
        for key, value in changes.items():
            old = getattr(self.state, key)
            if old != value:
                setattr(self.state, key, value)
                self.log(f"state: {key} {old} -> {value}")
                if self.live is not None:
                    self.live.state_changed(key, old, value)

    def statustext(self, severity: int, text: str) -> None:
        self.log(f"STATUSTEXT[{severity}] {text}")
        self.server.send_statustext(severity, text)
        if self.live is not None:
            self.live.statustext(severity, text)

    # ---------------------------------------------------------------------------------------------- control
    def start_hold(self, position: np.ndarray | None = None) -> None:
        self.control = "hold"
        self.hold_position = (self.position if position is None else np.asarray(position, float)).copy()
        self.hold_yaw = self.yaw

    def start_takeoff(self, altitude: float) -> None:
        self.takeoff_altitude = float(altitude)
        self.control = "takeoff"
        self.hold_position = self.position.copy()
        self.hold_yaw = self.yaw

    def set_mode(self, mode: str, reason: str) -> None:
        """Enter `mode` (already checked) and start its behaviour."""
        if mode != self.state.mode:
            self.log(f"mode {self.state.mode} -> {mode} ({reason})")
        self.set_state(mode=mode)
        behaviour = self.rules.behaviours[mode]
        if behaviour in ("hold", "guided"):
            self.start_hold()
        elif behaviour == "offboard":
            if self.control not in ("velocity", "position"):
                self.start_hold()
        elif behaviour == "takeoff":
            if self.takeoff_altitude <= self.position[2] and self.state.landed:
                self.takeoff_altitude = self.home[2] + self.rules.params.get("MIS_TAKEOFF_ALT", 2.5)
            self.start_takeoff(self.takeoff_altitude)
        elif behaviour == "land":
            self.control = "land"
            self.hold_position = self.position.copy()
            self.hold_yaw = self.yaw
        elif behaviour == "rtl":
            self.control = "rtl"
            self.hold_position = self.position.copy()
            self.hold_yaw = self.yaw

    def request_mode(self, mode: str | None, reason: str) -> int:
        """A mode change asked over the link (SET_MODE, DO_SET_MODE, NAV_LAND, ...): checked by the rules, then
        entered; returns the MAV_RESULT. `mode` None: a mode number this dialect does not have."""
        if mode is None:  # a mode number this dialect does not have
            self.log(f"mode change refused: unknown mode ({reason})")
            return self.rules.rejected
        result, text = self.rules.check_mode(self, mode)
        if text:
            self.statustext(MAV.MAV_SEVERITY_WARNING if result else MAV.MAV_SEVERITY_INFO, text)
        if result == MAV.MAV_RESULT_ACCEPTED:
            self.set_mode(mode, reason)
            self.set_state(failsafe=False)
        else:
            self.log(f"mode change to {mode} refused ({reason})")
        return result

    def request_takeoff(self, param7: float) -> int:
        """NAV_TAKEOFF (param7: the altitude as the dialect reads it); returns the MAV_RESULT."""
        result, text = self.rules.takeoff(self, param7)
        if text:
            self.statustext(MAV.MAV_SEVERITY_CRITICAL, text)
        if result == MAV.MAV_RESULT_ACCEPTED:
            self._landed_since = self.time
            self.log(f"takeoff to {self.takeoff_altitude:.2f} m")
        else:
            self.log("takeoff refused")
        return result

    def note_setpoint(self) -> bool:
        """A setpoint arrived: counted for the setpoint-stream rules (PX4's > 2 Hz) in every mode. Returns whether
        the current mode honours setpoints (otherwise it is ignored, and the ignored ones are logged now and then)."""
        t = self.time
        self.setpoint_times.append(t)
        self.last_setpoint_time = t
        s = self.state
        if s.mode not in self.rules.setpoint_modes or s.crashed:
            self._ignored_setpoints += 1
            if self._ignored_setpoints in (1, 10, 100) or self._ignored_setpoints % 1000 == 0:
                self.log(f"setpoint ignored in {s.mode} ({self._ignored_setpoints} so far)")
            return False
        return True

    def accept_setpoint(self, velocity, yaw_rate: float = 0.0, *, yaw: float | None = None,
                        position=None, use_velocity: bool = True) -> None:
        """Fly a setpoint already in the world frame (ENU): `velocity` [vx, vy, vz] (m/s, zeros when unused),
        `yaw_rate` (rad/s, counter-clockwise), `yaw` the heading to hold (None: none), `position` the point to fly
        to (None: a velocity setpoint), with `velocity` as its feed-forward when `use_velocity`. Clipped to the
        vehicle's limits; a non-finite position is dropped, the velocity and yaw parts kept (as before the split)."""
        vel = np.asarray(velocity, float)
        rate = float(yaw_rate)
        self.yaw_target = yaw
        self.velocity_command[:] = [vel[0], vel[1], vel[2], rate]
        n = math.hypot(vel[0], vel[1])
        if n > MAX_SPEED_XY:
            self.velocity_command[:2] *= MAX_SPEED_XY / n
        self.velocity_command[2] = min(max(vel[2], -MAX_SPEED_Z), MAX_SPEED_Z)
        self.velocity_command[3] = min(max(rate, -MAX_YAW_RATE), MAX_YAW_RATE)
        if position is not None:
            target = np.asarray(position, float)
            if not np.all(np.isfinite(target)):
                return
            self.position_target = target
            self.position_feedforward = self.velocity_command[:3].copy() if use_velocity else np.zeros(3)
            self.control = "position"
        else:
            self.control = "velocity"
            self.last_velocity_setpoint_time = self.time
            self.setpoint_timed_out = False

    def arm(self, force: bool = False) -> int:
        if self.state.armed:
            return MAV.MAV_RESULT_ACCEPTED
        if not force:
            result, text = self.rules.check_arm(self)
            if result != MAV.MAV_RESULT_ACCEPTED:
                if text:
                    self.statustext(MAV.MAV_SEVERITY_CRITICAL, text)
                self.log("arming refused")
                return result
        self.set_state(armed=True)
        self.flown_since_arm = not self.state.landed
        self._landed_since = self.time
        self.set_mode(self.state.mode, "armed")  # restart the mode's behaviour from here
        return MAV.MAV_RESULT_ACCEPTED

    def disarm(self, reason: str, force: bool = False) -> int:
        if not self.state.armed:
            return MAV.MAV_RESULT_ACCEPTED
        if not self.state.landed and not force:
            self.statustext(MAV.MAV_SEVERITY_CRITICAL, "Disarm refused: vehicle is flying")
            return self.rules.rejected
        self.set_state(armed=False)
        self.log(f"disarmed ({reason})")
        return MAV.MAV_RESULT_ACCEPTED

    def _goto(self, target: np.ndarray, max_xy: float, max_z: float) -> np.ndarray:
        err = np.asarray(target, float) - self.position
        v = POSITION_GAIN * err
        n = math.hypot(v[0], v[1])
        if n > max_xy:
            v[:2] *= max_xy / n
        v[2] = min(max(v[2], -max_z), max_z)
        return v

    def _yaw_rate_to(self, target: float | None) -> float:
        if target is None:
            return 0.0
        err = float(frames.wrap_angle(target - self.yaw))
        return min(max(YAW_GAIN * err, -MAX_YAW_RATE), MAX_YAW_RATE)

    def _command(self) -> np.ndarray:
        """The world-frame [vx, vy, vz, yaw_rate] the current state asks of the model."""
        cmd = np.zeros(4)
        if not self.state.armed:
            if not self.state.landed:
                cmd[2] = -FALL_SPEED
            return cmd
        if self.control == "hold":
            cmd[:3] = self._goto(self.hold_position, HOLD_MAX_SPEED, MAX_SPEED_Z)
            cmd[3] = self._yaw_rate_to(self.hold_yaw)
        elif self.control == "velocity":
            cmd[:] = self.velocity_command
            if self.yaw_target is not None:
                cmd[3] = self._yaw_rate_to(self.yaw_target)
        elif self.control == "position":
            cmd[:3] = self._goto(self.position_target, MAX_SPEED_XY, MAX_SPEED_Z) + self.position_feedforward
            cmd[3] = self._yaw_rate_to(self.yaw_target) if self.yaw_target is not None else self.velocity_command[3]
        elif self.control == "takeoff":
            target = np.array([self.hold_position[0], self.hold_position[1], self.takeoff_altitude])
            climb = self.rules.takeoff_climb_rate
            cmd[:3] = self._goto(target, HOLD_MAX_SPEED, climb)
            cmd[3] = self._yaw_rate_to(self.hold_yaw)
            if abs(self.takeoff_altitude - self.position[2]) < 0.05 and not self.state.landed:
                self.log(f"takeoff complete at {self.position[2]:.2f} m")
                self.rules.on_takeoff_complete(self)
                if self.control == "hold":  # hold the commanded altitude, not where the check fired
                    self.hold_position[2] = self.takeoff_altitude
        elif self.control == "land":
            cmd[:2] = self._goto(self.hold_position, HOLD_MAX_SPEED, 0.0)[:2]
            cmd[2] = -self.rules.land_speed(self.position[2] - self.home[2])
            cmd[3] = self._yaw_rate_to(self.hold_yaw)
        elif self.control == "rtl":
            target = np.array([self.home[0], self.home[1], self.hold_position[2]])
            cmd[:3] = self._goto(target, self.rules.rtl_speed, MAX_SPEED_Z)
            cmd[3] = self._yaw_rate_to(self.hold_yaw)
            if math.hypot(*(self.position[:2] - self.home[:2])) < 0.3:
                self.log("RTL: home reached, landing")
                self.control = "land"
                self.hold_position = np.array([self.home[0], self.home[1], self.position[2]])
        n = math.hypot(cmd[0], cmd[1])
        if n > MAX_SPEED_XY:
            cmd[:2] *= MAX_SPEED_XY / n
        cmd[2] = min(max(cmd[2], -MAX_SPEED_Z), MAX_SPEED_Z)
        cmd[3] = min(max(cmd[3], -MAX_YAW_RATE), MAX_YAW_RATE)
        return cmd

    # ---------------------------------------------------------------------------------------------- stepping
    def step(self, dt: float | None = None) -> None:
        """Advance the simulation by `dt` seconds (default: one physics period) and send what is due."""
        self.advance(dt)
        self.server.send_due()

    def advance(self, dt: float | None = None) -> None:
        """Advance the simulation by `dt` seconds (default: one physics period): EKF, rules, control, physics,
        collisions. Sends nothing but the STATUSTEXTs of what happens."""
        dt = self.dt if dt is None else float(dt)
        if dt != self.model.cfg.dt:
            self.model.set_dt(dt, substeps=max(1, math.ceil(dt / 0.01 - 1e-9)))
        self.time += dt
        if not self.state.ekf_ready and self.time >= self.ekf_delay:
            self.set_state(ekf_ready=True)
            if self.rules.ekf_ready_text:
                self.statustext(MAV.MAV_SEVERITY_INFO, self.rules.ekf_ready_text)
        if not self.state.crashed:
            self.rules.supervise(self)
            self._physics(dt)
        if self.verbose and self.time >= self._next_status_line:
            self._next_status_line += 1.0
            p, v = self.position, self.velocity
            self.log(f"{self.state.mode:<12} armed={int(self.state.armed)} pos ENU [{p[0]:7.2f} {p[1]:7.2f} "
                     f"{p[2]:6.2f}] vel [{v[0]:5.2f} {v[1]:5.2f} {v[2]:5.2f}] "
                     f"heading {math.degrees(frames.yaw_enu_to_ned(self.yaw)) % 360:5.1f} deg")
        if self.live is not None:
            self.live.step()

    def _physics(self, dt: float) -> None:
        s = self.state
        cmd = self._command()
        if s.landed:
            if s.armed and self.control == "land":  # LAND (or RTL's final descent) on the ground: done
                self._touchdown(on_land=True)
                return
            lifting = s.armed and cmd[2] > 0.05 and self.rules.can_lift_off(self)
            if not lifting:
                self.model.stop(0)
                self._auto_disarm()
                return
            self.set_state(landed=False)
            self.flown_since_arm = True
            self.log("lift-off")
        v_before = self.velocity.copy()
        self.model.step(cmd[None, :])
        if self.model.settle_on_ground(0, self.home[2]) and cmd[2] <= 0.0:
            self.model.stop(0)
            if self.rules.ground_hit_text:  # what ArduPilot's own SITL physics says on every ground contact
                self.statustext(MAV.MAV_SEVERITY_INFO, self.rules.ground_hit_text.format(speed=-float(v_before[2])))
            self._touchdown(on_land=self.control == "land")
        acc = (self.velocity - v_before) / dt
        alpha = min(1.0, dt / 0.1)
        self.acc_filtered += alpha * (acc - self.acc_filtered)
        self._check_crash()

    def _touchdown(self, on_land: bool) -> None:
        if not self.state.landed:
            self.set_state(landed=True)
            self._landed_since = self.time
        if on_land and self.state.armed:
            self.statustext(MAV.MAV_SEVERITY_INFO, "Landed")
            self.disarm("landed")

    def _auto_disarm(self) -> None:
        if not self.state.armed:
            return
        delay = self.rules.auto_disarm_delay(self)
        if delay is not None and self.time - self._landed_since >= delay:
            self.statustext(MAV.MAV_SEVERITY_INFO, self.rules.disarm_text)
            self.disarm("auto disarm on the ground")

    def _check_crash(self) -> None:
        if self.world is None:
            return
        p = self.position
        dist, idx = self.world.nearest_obstacle(p[None, :])
        b = self.world.bounds
        reason = None
        if dist[0] < self.crash_distance:  # every solid kind (World.nearest_obstacle, docs/worlds.md)
            i = int(idx[0])
            name = self.world.solid_name(i)
            kind, row = (name, 0) if name == "mesh" else (name.split("[")[0], int(name.split("[")[1][:-1]))
            if kind == "mesh":  # a user's site (World.mesh)
                reason = f"obstacle mesh at {dist[0]:.2f} m"
                detail = f"mesh {self.world.mesh} surface {dist[0]:.2f} m < {self.crash_distance:g} m"
            elif kind == "cylinders":  # a cylinder's index is its row, named as it always was
                c = self.world.cylinders[row].tolist()
                base = float(self.world.cylinder_base[row])
                reason = f"obstacle {row} at {dist[0]:.2f} m"
                detail = (f"cylinder {row} {c + ([base] if base != 0.0 else [])} surface {dist[0]:.2f} m < "
                          f"{self.crash_distance:g} m")
            else:
                c = getattr(self.world, kind)[row].tolist()
                reason = f"obstacle {name} at {dist[0]:.2f} m"
                detail = (f"{'box' if kind == 'boxes' else 'ellipsoid'} {name} {c} surface {dist[0]:.2f} m < "
                          f"{self.crash_distance:g} m")
        elif not (b[0, 0] <= p[0] <= b[0, 1] and b[1, 0] <= p[1] <= b[1, 1] and p[2] <= b[2, 1]):
            reason = "left the flight area"
            detail = f"bounds {b.tolist()}"
        if reason is None:
            return
        self.statustext(MAV.MAV_SEVERITY_CRITICAL, f"Crash: {reason}")
        self._out(f"CRASH at t={self.time:.2f} s ENU {p.round(2).tolist()}: {reason} ({detail})")
        if self.live is not None:
            self.live.crash(reason, detail)
        self.model.stop(0)
        self.control = "idle"
        self.set_state(crashed=True, armed=False)

    # ---------------------------------------------------------------------------------------------- the server's
    # SitlVehicle starts its own MavlinkServer; these keep the one-object interface (tests, dprl-sitl).
    def handle(self, msg) -> None:
        """Apply one received pymavlink message (MavlinkServer.handle)."""
        self.server.handle(msg)

    def poll(self, max_messages: int = 500) -> int:
        """Receive and handle every pending message (MavlinkServer.poll)."""
        return self.server.poll(max_messages)

    def stop(self) -> None:
        """Ask run() to return after the current step (signal-handler safe)."""
        self.server.stop()

    def run(self, max_time: float | None = None) -> None:
        """The real-time loop (MavlinkServer.run): `max_time` wall-clock seconds, or until stop()."""
        self.server.run(max_time)

    def close(self) -> None:
        self.server.close()

    @property
    def sent(self) -> list:
        """What the server sent while it has no link."""
        return self.server.sent

    @property
    def mav(self):
        """The server's MAVLink encoder."""
        return self.server.mav

    @property
    def conn(self):
        return self.server.conn

    @property
    def streams(self) -> dict[int, float]:
        return self.server.streams

    @property
    def gcs_sysid(self) -> int | None:
        return self.server.gcs_sysid


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `python -m dprl_flight.cli.sitl`")


def _solids_text(world) -> str:
    """"70 cylinders", or with the other kinds "12 cylinders, 4 boxes, 3 ellipsoids" (docs/worlds.md)."""
    text = f"{len(world.cylinders)} cylinders"
    boxes, ell = len(world.boxes), len(world.ellipsoids)
    if boxes or ell:
        text += f", {boxes} boxes, {ell} ellipsoids"
    return text
