"""The safety layer between the policy and the autopilot link, independent of the policy.

Each tick, `SafetyLayer.check` takes the policy's action, the times at which its inputs were taken (on the
layer's clock) and the vehicle state, and returns what to send:

    heartbeat lost > heartbeat_timeout     -> STOP: send nothing more; the autopilot's own failsafe acts
                                              (GUID_TIMEOUT / COM_OF_LOSS_T, parameters in deploy/)
    vehicle state not finite or implausible -> BRAKE: zero velocity, hold; the policy is not fed with it
    outside the geofence                   -> LAND: brake (zero velocity) and land
    depth older than depth_max_age, or
    vehicle state older than state_max_age -> BRAKE: zero velocity, hold
    NaN or inf in the action               -> BRAKE: zero velocity, hold
    descending towards / below the floor   -> FLOOR: the action (clipped to the ranges) with its descent limited to
                                              (height above the floor) / approach_s, none below the floor
    climbing towards / above the ceiling   -> CEILING: likewise under the ceiling
    out of the action ranges               -> CLAMP: clipped to the ranges
    otherwise                              -> POLICY: the action as it is

The first matching rule wins, in this order (the most severe first; an implausible position is checked before the
fence so that one corrupt report brakes rather than ends the flight). Mode changes by the operator and signals are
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

    @classmethod
    def from_config(cls, fly, action_low, action_high, fence) -> "SafetyLimits":
        """From a config.FlyConfig (the `fly` group)."""
        fence = np.asarray(fence, float)
        ceiling_z = fence[2, 1] - fly.ceiling_margin if fly.ceiling else np.inf
        return cls(np.asarray(action_low, float), np.asarray(action_high, float), fence,
                   fly.depth_max_age, fly.state_max_age, fly.heartbeat_timeout, fly.max_plausible_speed,
                   fly.max_plausible_distance, ceiling_z=ceiling_z, approach_s=fly.floor_approach_s)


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

    def state_problem(self, position, velocity, yaw, yaw_rate) -> str | None:
        """Why the reported vehicle state must not be used (not finite, implausible), or None."""
        lim = self.limits
        try:
            p = np.asarray(position, dtype=float).reshape(3)
            v = np.asarray(velocity, dtype=float).reshape(3)
            angles = np.array([yaw, yaw_rate], dtype=float)
        except (TypeError, ValueError):
            return "vehicle state malformed"
        for name, value in (("position", p), ("velocity", v), ("yaw/yaw rate", angles)):
            if not np.all(np.isfinite(value)):
                return f"vehicle {name} not finite: {np.round(value, 3).tolist()}"
        speed = float(np.linalg.norm(v))
        if speed > lim.max_plausible_speed:
            return f"implausible vehicle speed {speed:.1f} m/s (> {lim.max_plausible_speed} m/s)"
        distance = float(np.linalg.norm(p))
        if distance > lim.max_plausible_distance:
            return f"implausible vehicle position, {distance:.0f} m from the origin (> {lim.max_plausible_distance} m)"
        return None

    def check(self, action, *, depth_t, state_t, heartbeat_t, position, velocity, yaw=0.0, yaw_rate=0.0) -> Decision:
        """The decision for this tick; times are on this layer's clock (float('nan') or None: never received)."""
        lim = self.limits
        now = self.clock.monotonic()
        zero = np.zeros(4)
        heartbeat_age = _age(now, heartbeat_t)
        if heartbeat_age > lim.heartbeat_timeout:
            return Decision(Verdict.STOP, None, f"autopilot heartbeat lost for {heartbeat_age:.1f} s "
                                                f"(> {lim.heartbeat_timeout} s)")
        problem = self.state_problem(position, velocity, yaw, yaw_rate)
        if problem is not None:
            return Decision(Verdict.BRAKE, zero, problem)
        p = np.asarray(position, dtype=float).reshape(3)
        if ((p < lim.fence[:, 0]) | (p > lim.fence[:, 1])).any():
            return Decision(Verdict.LAND, zero, f"geofence: position {np.round(p, 2).tolist()} outside "
                                                f"{lim.fence.tolist()}")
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
        clipped = np.clip(a, lim.action_low, lim.action_high)
        # index 2 is the vertical speed in both action frames (the heading frame is gravity-aligned)
        z = float(p[2])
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
