"""Autopilot dialects: the flight-mode numbers and the offboard rules of ArduPilot Copter and PX4, in one place.

ArduPilot Copter: HEARTBEAT.custom_mode is the Copter mode number (GUIDED 4, LAND 9, ...). It accepts velocity
setpoints only in GUIDED, arms once its EKF uses GPS, takes off with MAV_CMD_NAV_TAKEOFF, and stops after
GUID_TIMEOUT (3 s) without a setpoint.
PX4: custom_mode packs main_mode << 16 | sub_mode << 24. OFFBOARD (main 6) can only be entered while setpoints
stream at more than 2 Hz, and PX4 fails safe after COM_OF_LOSS_T (1 s) without one.

Each dialect owns its sequence: how it takes off (`take_off`), what it wants streamed during the climb
(`climb_setpoint`) and while the bridge waits on it (`needs_setpoint_stream`), how it lands (`land`). The bridge only
calls these, so a new autopilot is one class here. `take_off` and `land` drive a `pilot` (the bridge), which offers
`link`, `set_mode(name) -> bool`, `arm() -> bool`, `stream_hold(seconds)` and `streaming(on)` (a context manager
keeping a zero-velocity stream up while it waits).
"""

from __future__ import annotations

import numpy as np
from pymavlink import mavutil

MAV = mavutil.mavlink

# SET_POSITION_TARGET_LOCAL_NED.type_mask: use velocity and yaw rate, ignore position, acceleration and yaw.
TYPE_MASK_VELOCITY_YAW_RATE = (
    MAV.POSITION_TARGET_TYPEMASK_X_IGNORE | MAV.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_Z_IGNORE | MAV.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_AY_IGNORE | MAV.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | MAV.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)
assert TYPE_MASK_VELOCITY_YAW_RATE == 1479

ARDUCOPTER_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
    "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16, "BRAKE": 17, "SMART_RTL": 21,
}

PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_MODES = {
    "MANUAL": px4_custom_mode(1), "ALTCTL": px4_custom_mode(2), "POSCTL": px4_custom_mode(3),
    "ACRO": px4_custom_mode(5), "OFFBOARD": px4_custom_mode(6), "STABILIZED": px4_custom_mode(7),
    **{f"AUTO.{name}": px4_custom_mode(4, sub) for name, sub in PX4_AUTO_SUB.items()},
}


class Dialect:
    """What the bridge and the SITL vehicle need to know about one autopilot family."""

    name: str
    autopilot: int
    modes: dict[str, int]
    offboard_mode: str  # the mode in which the autopilot follows external velocity setpoints
    land_mode: str
    hold_mode: str
    rtl_mode: str

    def set_mode_params(self, name: str) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE's params for mode `name` (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, then the
        autopilot's own encoding of the mode)."""
        return (MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.modes[name])

    def mode_name(self, custom_mode: int) -> str:
        for name, number in self.modes.items():
            if number == custom_mode:
                return name
        return f"UNKNOWN({custom_mode})"

    needs_setpoint_stream = False
    """Setpoints must keep streaming while the bridge waits (set-up, landing), or the autopilot fails safe."""

    def take_off(self, pilot, alt: float) -> str | None:
        """Arm and start the climb to `alt` metres; None, or why it failed."""
        raise NotImplementedError

    def climb_setpoint(self, z: float, alt: float) -> np.ndarray | None:
        """[vx, vy, vz, yaw_rate] (world frame) to send during the climb at height z, or None: it climbs itself."""
        return None

    def land(self, pilot) -> None:
        """Switch to the land mode (MAV_CMD_NAV_LAND if the mode is refused)."""
        self._switch(pilot, self.land_mode, MAV.MAV_CMD_NAV_LAND)

    def return_to_launch(self, pilot) -> None:
        """Switch to the return-to-launch mode (MAV_CMD_NAV_RETURN_TO_LAUNCH if the mode is refused)."""
        self._switch(pilot, self.rtl_mode, MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def _switch(self, pilot, mode: str, command: int) -> None:
        with pilot.streaming(self.needs_setpoint_stream):  # until the mode takes over
            if not pilot.set_mode(mode):
                pilot.link.command(command)


class ArduPilotDialect(Dialect):
    name = "ardupilot"
    autopilot = MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes = ARDUCOPTER_MODES
    offboard_mode = "GUIDED"
    land_mode = "LAND"
    hold_mode = "BRAKE"
    rtl_mode = "RTL"
    guided_timeout_s = 3.0  # GUID_TIMEOUT

    def take_off(self, pilot, alt: float) -> str | None:
        # GUIDED, arm (retried while pre-arm checks refuse), NAV_TAKEOFF: the autopilot climbs on its own
        if not pilot.set_mode(self.offboard_mode):
            return f"the autopilot did not switch to {self.offboard_mode}"
        if not pilot.arm():
            return "arming refused"
        result = None
        for _ in range(3):  # a lost COMMAND_ACK (a radio drops packets) is asked again; a refusal is final
            result = pilot.link.command_ack(MAV.MAV_CMD_NAV_TAKEOFF, 3.0, 0, 0, 0, 0, 0, 0, alt)
            if result is not None:
                break
        if result != MAV.MAV_RESULT_ACCEPTED:
            return f"NAV_TAKEOFF refused (result {result})"
        return None


class PX4Dialect(Dialect):
    name = "px4"
    autopilot = MAV.MAV_AUTOPILOT_PX4
    modes = PX4_MODES
    offboard_mode = "OFFBOARD"
    land_mode = "AUTO.LAND"
    hold_mode = "AUTO.LOITER"
    rtl_mode = "AUTO.RTL"
    offboard_min_rate_hz = 2.0  # setpoints must stream faster than this before OFFBOARD is accepted
    offboard_loss_s = 1.0  # COM_OF_LOSS_T
    needs_setpoint_stream = True

    def take_off(self, pilot, alt: float) -> str | None:
        # a > 2 Hz zero-velocity stream first (OFFBOARD is refused without one), then OFFBOARD, arm; the climb is by
        # velocity setpoints (climb_setpoint)
        with pilot.streaming(True):
            pilot.stream_hold(1.5)
            if not pilot.set_mode(self.offboard_mode):
                return f"the autopilot did not switch to {self.offboard_mode}"
            if not pilot.arm():
                return "arming refused"
        return None

    def climb_setpoint(self, z: float, alt: float) -> np.ndarray | None:
        vz = float(np.clip(alt - z, 0.3, 1.5)) if np.isfinite(z) else 0.5
        return np.array([0.0, 0.0, vz, 0.0])

    def set_mode_params(self, name: str) -> tuple[float, ...]:
        # PX4 wants the main mode in param2 and the sub mode in param3, not the packed custom_mode
        number = self.modes[name]
        return (MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (number >> 16) & 0xFF, (number >> 24) & 0xFF)


def dialect_for(autopilot: int) -> Dialect:
    """The dialect of a HEARTBEAT.autopilot value (ArduPilot or PX4); anything else is a ValueError."""
    if autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ArduPilotDialect()
    if autopilot == MAV.MAV_AUTOPILOT_PX4:
        return PX4Dialect()
    raise ValueError(f"unsupported autopilot {autopilot} (HEARTBEAT.autopilot; ArduPilot is "
                     f"{MAV.MAV_AUTOPILOT_ARDUPILOTMEGA}, PX4 is {MAV.MAV_AUTOPILOT_PX4})")


DIALECTS = {"ardupilot": ArduPilotDialect, "px4": PX4Dialect}
