"""The safety layer between the policy and the autopilot link, independent of the policy.

Each tick, `SafetyLayer.check` takes the policy's action and the ages of the inputs and returns what to send:

    heartbeat lost > heartbeat_timeout   -> STOP: send nothing more; the autopilot's own failsafe acts
                                            (GUID_TIMEOUT / COM_OF_LOSS_T, parameters in deploy/)
    outside the geofence                 -> LAND: brake (zero velocity) and land
    depth older than depth_max_age, or
    vehicle state older than state_max_age -> BRAKE: zero velocity, hold
    NaN or inf in the action             -> BRAKE: zero velocity, hold
    out of the action ranges             -> CLAMP: clipped to the ranges
    otherwise                            -> POLICY: the action as it is

The first matching rule wins, in this order (the most severe first). Mode changes by the operator and signals are
handled by the bridge's state machine, since they end commanding altogether.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class Verdict(enum.Enum):
    POLICY = "policy"
    CLAMP = "clamp"
    BRAKE = "brake"
    LAND = "land"
    STOP = "stop"


@dataclass
class SafetyLimits:
    action_low: np.ndarray
    action_high: np.ndarray
    fence: np.ndarray  # (3, 2) ENU [[xmin, xmax], [ymin, ymax], [zmin, zmax]]
    depth_max_age: float = 0.3
    state_max_age: float = 0.5
    heartbeat_timeout: float = 2.0


@dataclass
class Decision:
    verdict: Verdict
    action: np.ndarray | None  # None: send no setpoint
    reason: str = ""


class SafetyLayer:
    def __init__(self, limits: SafetyLimits):
        self.limits = limits

    def check(self, action, depth_age: float, state_age: float, heartbeat_age: float, position_enu) -> Decision:
        lim = self.limits
        zero = np.zeros(4)
        if heartbeat_age > lim.heartbeat_timeout:
            return Decision(Verdict.STOP, None, f"autopilot heartbeat lost for {heartbeat_age:.1f} s "
                                                f"(> {lim.heartbeat_timeout} s)")
        p = np.asarray(position_enu, dtype=float)
        if np.all(np.isfinite(p)) and ((p < lim.fence[:, 0]) | (p > lim.fence[:, 1])).any():
            return Decision(Verdict.LAND, zero, f"geofence: position {np.round(p, 2).tolist()} outside "
                                                f"{lim.fence.tolist()}")
        if depth_age > lim.depth_max_age:
            return Decision(Verdict.BRAKE, zero, f"depth is {depth_age:.2f} s old (> {lim.depth_max_age} s)")
        if state_age > lim.state_max_age:
            return Decision(Verdict.BRAKE, zero, f"vehicle state is {state_age:.2f} s old (> {lim.state_max_age} s)")
        a = np.asarray(action, dtype=float)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            return Decision(Verdict.BRAKE, zero, f"policy output not finite: {a.tolist()}")
        clipped = np.clip(a, lim.action_low, lim.action_high)
        if not np.array_equal(clipped, a):
            return Decision(Verdict.CLAMP, clipped, f"clamped {np.round(a, 3).tolist()} to the action ranges")
        return Decision(Verdict.POLICY, a)
