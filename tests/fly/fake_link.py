"""A scripted autopilot behind the MavLink interface, on a ManualClock: the bridge's state machine lock-step.

The vehicle is kinematic (velocity follows the setpoint at once, yaw integrates the yaw rate; it stops on the ground,
armed, and falls when disarmed in the air), reports no landed state, heartbeats arrive at
1 Hz and LOCAL_POSITION_NED / ATTITUDE at 20 Hz of the manual clock. `tamper(state)` lets a test corrupt what the
bridge receives; `heartbeat_gap` drops heartbeats in a time window. Arming, modes (ArduPilot dialect), NAV_TAKEOFF
and NAV_LAND are honoured; every setpoint is recorded in `setpoints` with the vehicle's time and the mode it met.
"""

from __future__ import annotations

import numpy as np

from dprl_flight import frames
from dprl_flight.fly.dialects import MAV, ArduPilotDialect
from dprl_flight.fly.link import VehicleState


class FakeLink:
    def __init__(self, clock, start=(0.0, 0.0, 0.0), yaw: float = np.pi / 2):
        self.clock = clock
        self.dialect = None
        self.target_system, self.target_component = None, 1
        self.state = VehicleState()
        self.acks: dict[int, int] = {}
        self.on_idle = None
        self.setpoints: list[tuple[float, str, np.ndarray]] = []  # (t, mode, world-frame command)
        self.pos = np.array(start, dtype=float)
        self.vel = np.zeros(3)
        self.yaw, self.yaw_rate = float(yaw), 0.0
        self.roll = self.pitch = 0.0  # reported in ATTITUDE (rad; a test may set a tilt)
        self.armed, self.mode = False, "STABILIZE"
        self.climb_to: float | None = None
        self.landing = False
        self.t_sim = self.t_boot = clock.monotonic()
        self.t_hb = self.t_pos = -np.inf
        self.tamper = None  # callable(VehicleState) -> None, applied after each position update
        self.heartbeat_gap: tuple[float, float] | None = None  # (from, to) on the clock: no heartbeats then
        self.closed = False

    # ------------------------------------------------------------------------------- the vehicle

    def _advance(self) -> None:
        now = self.clock.monotonic()
        dt = now - self.t_sim
        self.t_sim = now
        if dt <= 0:
            return
        if self.climb_to is not None:
            self.vel = np.array([0.0, 0.0, 1.0 if self.pos[2] < self.climb_to else 0.0])
            if self.pos[2] >= self.climb_to:
                self.climb_to = None
        if self.landing:
            self.vel = np.array([0.0, 0.0, -1.5])
        if not self.armed and self.pos[2] > 0.0:
            self.vel = np.array([0.0, 0.0, -5.0])  # disarmed in the air: it falls
        self.pos = self.pos + self.vel * dt
        self.yaw = float(frames.wrap_angle(self.yaw + self.yaw_rate * dt))
        if self.pos[2] <= 0.0:  # the ground: armed and commanded down, it stays there, armed (as ArduCopter in GUIDED)
            self.pos[2], self.vel[:] = 0.0, 0.0
            if self.landing:
                self.armed, self.landing = False, False

    def poll(self) -> None:
        self._advance()
        now = self.clock.monotonic()
        s = self.state
        if self.dialect is None:
            self.dialect = ArduPilotDialect()
            self.target_system = 1
        gap = self.heartbeat_gap
        if now - self.t_hb >= 1.0 and not (gap and gap[0] <= now < gap[1]):
            self.t_hb = now
            s.t_heartbeat, s.armed, s.mode = now, self.armed, self.mode
            s.custom_mode = self.dialect.modes.get(self.mode, -1)
            s.system_status = MAV.MAV_STATE_ACTIVE
        if now - self.t_pos >= 0.05:
            self.t_pos = now
            s.position, s.velocity = self.pos.copy(), self.vel.copy()
            s.yaw, s.yaw_rate = self.yaw, self.yaw_rate
            s.roll, s.pitch = self.roll, self.pitch
            s.t_position = s.t_attitude = now
            s.note_attitude(now)
            s.time_boot_ms = int((now - self.t_boot) * 1000)
            if self.tamper is not None:
                self.tamper(s)

    def wait(self, predicate, timeout: float, poll_dt: float = 0.02) -> bool:
        end = self.clock.monotonic() + timeout
        while self.clock.monotonic() < end:
            self.poll()
            if self.on_idle is not None:
                self.on_idle()
            if predicate():
                return True
            self.clock.sleep(poll_dt)
        return False

    def heartbeat(self) -> None:
        pass

    def request_streams(self) -> None:
        pass

    stats = {"frames": 0}  # nothing is ever dropped on this link

    def stats_line(self) -> str:
        return ""

    # ------------------------------------------------------------------------------- commands

    def command(self, command: int, *params: float) -> None:
        result = MAV.MAV_RESULT_ACCEPTED
        if command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            if not params[0] and self.pos[2] > 0.1:
                result = MAV.MAV_RESULT_DENIED  # an unforced disarm in the air, refused as both autopilots do
            else:
                self.armed = bool(params[0])
        elif command == MAV.MAV_CMD_NAV_TAKEOFF:
            if not self.armed or self.mode != "GUIDED":
                result = MAV.MAV_RESULT_DENIED
            else:
                self.climb_to = float(params[6])
        elif command == MAV.MAV_CMD_DO_SET_MODE:
            self.mode = self.dialect.mode_name(int(params[1]))
            self.landing = self.mode == "LAND"
        elif command == MAV.MAV_CMD_NAV_LAND:
            self.mode, self.landing = "LAND", True
        self.acks[command] = result

    def command_ack(self, command: int, timeout: float = 3.0, *params: float):
        self.command(command, *params)
        return self.acks.get(command)

    def set_mode(self, name: str) -> None:
        self.command(MAV.MAV_CMD_DO_SET_MODE, *self.dialect.set_mode_params(name))

    def velocity_setpoint(self, action, frame: str) -> dict:
        self._advance()
        a = np.asarray(action, dtype=float)
        v = frames.heading_to_world(a[:3], self.yaw) if frame == "heading" else a[:3]
        self.setpoints.append((self.clock.monotonic(), self.mode, np.array([*v, a[3]])))
        if self.mode == "GUIDED" and self.climb_to is None and not self.landing:
            self.vel, self.yaw_rate = np.array(v, dtype=float), float(a[3])
        return {"coordinate_frame": 8 if frame == "heading" else 1, "type_mask": 1479, "vx": float(v[0]),
                "vy": float(v[1]), "vz": float(v[2]), "yaw_rate": float(a[3])}

    def close(self) -> None:
        self.closed = True


class DepthWrapper:
    """Wraps a depth source: every call goes to it; tests override `latest` to fault it."""

    def __init__(self, inner):
        self.inner = inner

    def latest(self, pose, attitude=None):
        return self.inner.latest(pose, attitude=attitude)

    def stats_line(self):
        return self.inner.stats_line()

    def warm_up(self):
        self.inner.warm_up()

    def close(self):
        self.inner.close()


class ConstantPolicy:
    """Wraps a PolicyRuntime: every attribute is the runtime's, but step() returns `ACTION` (world frame [vx, vy, vz,
    yaw_rate], turned into the policy's own action frame) beside the runtime's real depth and state inputs."""

    ACTION = np.zeros(4)

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, depth_m, position, velocity, yaw, yaw_rate, goal):
        _, depth_u8, state = self._inner.step(depth_m, position, velocity, yaw, yaw_rate, goal)
        v = np.asarray(self.ACTION[:3], dtype=float)
        if self._inner.action_frame == "heading":
            v = frames.world_to_heading(v, yaw)
        return np.array([*v, self.ACTION[3]], dtype=np.float32), depth_u8, state


class DivePolicy(ConstantPolicy):
    """Full descent, as the shipped policy commanded when it drove a real ArduCopter into the ground."""

    ACTION = np.array([0.0, 0.0, -2.0, 0.0])
