"""The safety layer between the policy and the autopilot link, independent of the policy.

Each tick, `SafetyLayer.check` takes the policy's action, the times at which its inputs were taken (on the
layer's clock) and the vehicle state, and returns what to send:

    heartbeat lost > heartbeat_timeout     -> STOP: send nothing more; the autopilot's own failsafe acts
                                              (GUID_TIMEOUT / COM_OF_LOSS_T, parameters in deploy/)
    vehicle state not finite or implausible -> BRAKE: zero velocity, hold; the policy is not fed with it
    armed in flight, height below the take-off
    point by more than below_ground_margin -> BELOW_GROUND: zero velocity, hold; not fed
    position inconsistent with the velocity
    (further than max_position_jump)        -> JUMP: zero velocity, hold; not fed (a glitch or corrupt report)
    outside the geofence                   -> LAND: brake (zero velocity) and land
    roll or pitch beyond max_tilt_deg for
    longer than max_tilt_time              -> TILT: zero velocity, hold; not fed
    depth older than depth_max_age, or
    vehicle state older than state_max_age -> BRAKE: zero velocity, hold
    NaN or inf in the action               -> BRAKE: zero velocity, hold
    more than below_floor_margin under the
    floor                                  -> BELOW_FLOOR: no horizontal motion or yaw, climb back to the floor
    descending towards / below the floor   -> FLOOR: the action (clipped to the ranges) with its descent limited to
                                              (height above the floor) / approach_s, none below the floor
    climbing towards / above the ceiling   -> CEILING: likewise under the ceiling
    out of the action ranges               -> CLAMP: clipped to the ranges
    otherwise                              -> POLICY: the action as it is

The first matching rule wins, in this order (the most severe first; an implausible position is checked before the
fence so that one corrupt report brakes rather than ends the flight). The jump, below-ground and tilt rules compare
the state with its own past and with the take-off point, so `state_problem` keeps a little memory: the last plausible
position sample (`position_t` tells one sample from the next) and since when the vehicle has been tilted. Mode changes by the operator and signals are
handled by the bridge's state machine, since they end commanding altogether. Nothing here raises on bad input: every
input problem is a verdict.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from dprl_flight.fly.clock import Clock, SystemClock


class Verdict(enum.Enum):
    POLICY = "policy"
    CLAMP = "clamp"
    BRAKE = "brake"
    FLOOR = "floor"
    CEILING = "ceiling"
    LAND = "land"
    STOP = "stop"
    JUMP = "jump"
    BELOW_GROUND = "below_ground"
    BELOW_FLOOR = "below_floor"
    TILT = "tilt"


GRAVITY = 9.81
MIN_RECOVERY_CLIMB = 0.2  # m/s: a vehicle just under the floor still climbs back in a few seconds


@dataclass
class SafetyLimits:
    action_low: np.ndarray
    action_high: np.ndarray
    fence: np.ndarray  # (3, 2) ENU [[xmin, xmax], [ymin, ymax], [zmin, zmax]]
    depth_max_age: float = 0.3
    state_max_age: float = 0.5
    heartbeat_timeout: float = 5.0
    max_plausible_speed: float = 30.0
    max_plausible_distance: float = 10_000.0
    floor_z: float = -np.inf  # ENU height under which nothing descends (the bridge sets it from the take-off point)
    ceiling_z: float = np.inf  # ENU height above which nothing climbs
    approach_s: float = 2.0  # vertical speed towards the floor / ceiling <= the distance left / approach_s
    ground_z: float = -np.inf  # ENU height of the take-off point (the bridge sets it)
    max_position_jump: float = 1.5
    position_jump_reset_s: float = 1.0
    below_ground_margin: float = 1.0
    below_floor_margin: float = 0.3
    max_tilt_deg: float = 60.0
    max_tilt_time: float = 0.5

    @classmethod
    def from_config(cls, fly, action_low, action_high, fence) -> "SafetyLimits":
        """From a config.FlyConfig (the `fly` group)."""
        fence = np.asarray(fence, float)
        ceiling_z = fence[2, 1] - fly.ceiling_margin if fly.ceiling else np.inf
        return cls(np.asarray(action_low, float), np.asarray(action_high, float), fence,
                   fly.depth_max_age, fly.state_max_age, fly.heartbeat_timeout, fly.max_plausible_speed,
                   fly.max_plausible_distance, ceiling_z=ceiling_z, approach_s=fly.floor_approach_s,
                   max_position_jump=fly.max_position_jump, position_jump_reset_s=fly.position_jump_reset_s,
                   below_ground_margin=fly.below_ground_margin, below_floor_margin=fly.below_floor_margin,
                   max_tilt_deg=fly.max_tilt_deg, max_tilt_time=fly.max_tilt_time)


@dataclass
class Decision:
    verdict: Verdict
    action: np.ndarray | None  # None: send no setpoint
    reason: str = ""


def _age(now: float, t) -> float:
    """now - t; a time that is not a finite number (never received) is infinitely old."""
    try:
        t = float(t)
    except (TypeError, ValueError):
        return float("inf")
    return now - t if np.isfinite(t) else float("inf")


class SafetyLayer:
    def __init__(self, limits: SafetyLimits, clock: Clock | None = None):
        self.limits = limits
        self.clock = clock or SystemClock()
        self._reference = None  # (t, position, velocity) of the last plausible position sample
        self._jump_since = None  # sample time of the first sample of the current jump
        self._judged = (None, None)  # (position_t, reason): a sample is judged once, however often it is asked about
        self._tilt_since = None  # clock time since which roll or pitch has been beyond max_tilt_deg

    def state_problem(self, position, velocity, yaw, yaw_rate, *, position_t=None, roll=None, pitch=None,
                      flying: bool = False) -> Decision | None:
        """Why the reported vehicle state must not be used, as a braking Decision (BRAKE: not finite or implausible
        on its own; JUMP: inconsistent with the last plausible sample and the velocities, when `position_t` is given;
        BELOW_GROUND: `flying` and under the take-off point; TILT: roll / pitch given and beyond the limit for too
        long), or None."""
        lim = self.limits
        zero = np.zeros(4)
        try:
            p = np.asarray(position, dtype=float).reshape(3)
            v = np.asarray(velocity, dtype=float).reshape(3)
            angles = np.array([yaw, yaw_rate], dtype=float)
        except (TypeError, ValueError):
            return Decision(Verdict.BRAKE, zero, "vehicle state malformed")
        for name, value in (("position", p), ("velocity", v), ("yaw/yaw rate", angles)):
            if not np.all(np.isfinite(value)):
                return Decision(Verdict.BRAKE, zero, f"vehicle {name} not finite: {np.round(value, 3).tolist()}")
        speed = float(np.linalg.norm(v))
        if speed > lim.max_plausible_speed:
            return Decision(Verdict.BRAKE, zero,
                            f"implausible vehicle speed {speed:.1f} m/s (> {lim.max_plausible_speed} m/s)")
        distance = float(np.linalg.norm(p))
        if distance > lim.max_plausible_distance:
            return Decision(Verdict.BRAKE, zero, f"implausible vehicle position, {distance:.0f} m from the origin "
                                                 f"(> {lim.max_plausible_distance} m)")
        # before the jump rule: a report under the ground never becomes the jump rule's reference, so the vehicle's
        # true position is plausible again the moment it is reported again
        depth = lim.ground_z - float(p[2])
        if flying and depth > lim.below_ground_margin:
            return Decision(Verdict.BELOW_GROUND, zero, f"reported height {-depth:.2f} m is below the take-off point "
                                                        f"by more than {lim.below_ground_margin} m")
        jump = self._position_jump(p, v, position_t)
        if jump is not None:
            return Decision(Verdict.JUMP, zero, jump)
        tilt = self._tilt(roll, pitch)
        if tilt is not None:
            return Decision(Verdict.TILT, zero, tilt)
        return None

    def _position_jump(self, p: np.ndarray, v: np.ndarray, t) -> str | None:
        """The jump rule on one position sample (time `t`), judged once per sample."""
        if t is None or not np.isfinite(t):
            return None
        if self._judged[0] == t:
            return self._judged[1]
        lim, reason = self.limits, None
        if self._reference is not None and t > self._reference[0]:
            t0, p0, v0 = self._reference
            dt = t - t0
            # where the trapezoid of the two reported velocities puts it; 1 g more over the gap is still possible
            error = float(np.linalg.norm(p - (p0 + 0.5 * (v0 + v) * dt)))
            allowed = lim.max_position_jump + 0.5 * GRAVITY * dt * dt
            if error > allowed:
                self._jump_since = t if self._jump_since is None else self._jump_since
                if t - self._jump_since < lim.position_jump_reset_s:
                    reason = (f"position jump: {error:.1f} m from where the reported velocity puts the vehicle, "
                              f"{dt:.2f} s after the last plausible position (> {allowed:.1f} m)")
        if reason is None:  # plausible, or a jump that persisted: the estimator's reset, the new reference
            self._reference, self._jump_since = (t, p.copy(), v.copy()), None
        self._judged = (t, reason)
        return reason

    def _tilt(self, roll, pitch) -> str | None:
        try:
            tilt = np.degrees(max(abs(float(roll)), abs(float(pitch))))
        except (TypeError, ValueError):
            return None
        if not np.isfinite(tilt) or tilt <= self.limits.max_tilt_deg:
            self._tilt_since = None
            return None
        now = self.clock.monotonic()
        self._tilt_since = now if self._tilt_since is None else self._tilt_since
        held = now - self._tilt_since
        if held <= self.limits.max_tilt_time:
            return None
        return (f"attitude {tilt:.0f} deg from level for {held:.1f} s (> {self.limits.max_tilt_deg:.0f} deg for "
                f"{self.limits.max_tilt_time} s)")

    def check(self, action, *, depth_t, state_t, heartbeat_t, position, velocity, yaw=0.0, yaw_rate=0.0,
              position_t=None, roll=None, pitch=None, flying: bool = False) -> Decision:
        """The decision for this tick; times are on this layer's clock (float('nan') or None: never received).
        position_t, roll, pitch and flying arm the jump, tilt and below-ground rules (state_problem)."""
        lim = self.limits
        now = self.clock.monotonic()
        zero = np.zeros(4)
        heartbeat_age = _age(now, heartbeat_t)
        if heartbeat_age > lim.heartbeat_timeout:
            return Decision(Verdict.STOP, None, f"autopilot heartbeat lost for {heartbeat_age:.1f} s "
                                                f"(> {lim.heartbeat_timeout} s)")
        problem = self.state_problem(position, velocity, yaw, yaw_rate, position_t=position_t, roll=roll,
                                     pitch=pitch, flying=flying)
        if problem is not None and problem.verdict is not Verdict.TILT:
            return problem
        p = np.asarray(position, dtype=float).reshape(3)
        if ((p < lim.fence[:, 0]) | (p > lim.fence[:, 1])).any():
            return Decision(Verdict.LAND, zero, f"geofence: position {np.round(p, 2).tolist()} outside "
                                                f"{lim.fence.tolist()}")
        if problem is not None:  # a tilt: the cause, before the stale depth it leads to (no frame is taken then)
            return problem
        depth_age = _age(now, depth_t)
        if depth_age > lim.depth_max_age:
            return Decision(Verdict.BRAKE, zero, f"depth is {depth_age:.2f} s old (> {lim.depth_max_age} s)")
        state_age = _age(now, state_t)
        if state_age > lim.state_max_age:
            return Decision(Verdict.BRAKE, zero, f"vehicle state is {state_age:.2f} s old (> {lim.state_max_age} s)")
        try:
            a = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            return Decision(Verdict.BRAKE, zero, f"policy output malformed: {action!r}")
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            return Decision(Verdict.BRAKE, zero, f"policy output not finite: {a.tolist()}")
        z = float(p[2])
        if flying and lim.floor_z - z > lim.below_floor_margin:
            climb = min(max((lim.floor_z - z) / lim.approach_s, MIN_RECOVERY_CLIMB), float(lim.action_high[2]))
            return Decision(Verdict.BELOW_FLOOR, np.array([0.0, 0.0, climb, 0.0]),
                            f"{lim.floor_z - z:.2f} m under the floor ({lim.floor_z:.2f} m): climbing back at "
                            f"{climb:.2f} m/s")
        clipped = np.clip(a, lim.action_low, lim.action_high)
        # index 2 is the vertical speed in both action frames (the heading frame is gravity-aligned)
        vz_min = -max(0.0, z - lim.floor_z) / lim.approach_s
        vz_max = max(0.0, lim.ceiling_z - z) / lim.approach_s
        if clipped[2] < vz_min or clipped[2] > vz_max:
            limited = clipped.copy()
            limited[2] = min(max(clipped[2], vz_min), vz_max)
            verdict, (name, bound) = ((Verdict.FLOOR, ("floor", lim.floor_z)) if clipped[2] < vz_min else
                                      (Verdict.CEILING, ("ceiling", lim.ceiling_z)))
            return Decision(verdict, limited, f"vz {a[2]:.2f} m/s limited to {limited[2]:.2f} m/s at {z:.2f} m "
                                              f"({name} {bound:.2f} m)")
        if not np.array_equal(clipped, a):
            return Decision(Verdict.CLAMP, clipped, f"clamped {np.round(a, 3).tolist()} to the action ranges")
        return Decision(Verdict.POLICY, a)
