"""The autopilot rules of the SITL vehicle, one class per autopilot: what differs between ArduCopter and PX4.

Mode numbers (shared with the bridge's dialects in dprl_flight.fly.dialects), which modes can arm, which honour
SET_POSITION_TARGET_LOCAL_NED, what the refusals answer, the setpoint timeouts and the default streams. The vehicle
(dprl_flight.sitl.vehicle) asks them; a new autopilot is one class here and one entry in RULES.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from dprl_flight.fly.dialects import ARDUCOPTER_MODES, MAV, PX4_MODES, px4_custom_mode

if TYPE_CHECKING:
    from dprl_flight.sitl.vehicle import SitlVehicle

class AutopilotRules:
    """What differs between the autopilots. Subclasses fill in the tables and the few rules."""

    name = ""
    autopilot = 0
    modes: dict[str, int] = {}  # mode name -> custom_mode as it appears in HEARTBEAT.custom_mode
    initial_mode = ""
    behaviours: dict[str, str] = {}  # mode -> hold | guided | offboard | takeoff | land | rtl
    armable_modes: frozenset = frozenset()
    position_modes: frozenset = frozenset()  # modes that need a position estimate (EKF ready) to enter
    setpoint_modes: frozenset = frozenset()  # modes that honour SET_POSITION_TARGET_LOCAL_NED
    setpoint_frames: frozenset = frozenset()
    default_streams: dict[int, float] = {}  # message id -> Hz, besides HEARTBEAT and SYS_STATUS at 1 Hz
    set_mode_ack_command = MAV.MAV_CMD_DO_SET_MODE  # the `command` of the COMMAND_ACK that answers a SET_MODE message
    rejected = MAV.MAV_RESULT_FAILED  # result of a refused arm / mode change / takeoff
    params: dict[str, float] = {}
    takeoff_climb_rate = 1.0

    def __init__(self) -> None:
        self.params = dict(type(self).params)  # per-vehicle copy: PARAM_SET changes it
        self._mode_by_number = {v: k for k, v in self.modes.items()}

    # modes
    def custom_mode(self, mode: str) -> int:
        return self.modes[mode]

    def mode_from_custom(self, custom_mode: int) -> str | None:
        return self._mode_by_number.get(int(custom_mode))

    def mode_from_do_set_mode(self, p1: float, p2: float, p3: float) -> str | None:
        raise NotImplementedError

    def base_mode_flags(self, mode: str) -> int:
        return MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def check_mode(self, v: "SitlVehicle", mode: str) -> tuple[int, str | None]:
        """(MAV_RESULT, STATUSTEXT or None) for a request to enter `mode`."""
        if v.state.crashed:
            return self.rejected, None
        if mode in self.position_modes and not v.state.ekf_ready:
            return self.rejected, f"Mode change to {mode} failed: requires position"
        return MAV.MAV_RESULT_ACCEPTED, None

    def check_arm(self, v: "SitlVehicle") -> tuple[int, str | None]:
        raise NotImplementedError

    def takeoff(self, v: "SitlVehicle", param7: float) -> tuple[int, str | None]:
        raise NotImplementedError

    def can_lift_off(self, v: "SitlVehicle") -> bool:
        """May the current control lift a landed, armed vehicle off the ground?"""
        return v.control == "takeoff"

    def on_takeoff_complete(self, v: "SitlVehicle") -> None:
        v.start_hold()

    def supervise(self, v: "SitlVehicle") -> None:
        """Called every physics step: setpoint timeouts and failsafes."""

    def auto_disarm_delay(self, v: "SitlVehicle") -> float | None:
        return None

    def land_speed(self, height: float) -> float:
        raise NotImplementedError

    rtl_speed = 3.0
    ekf_ready_text: str | None = None
    ground_hit_text: str | None = None  # STATUSTEXT on touching the ground from the air ({speed}: m/s down)
    disarm_text = "Disarming motors"


class ArduCopterRules(AutopilotRules):
    """ArduCopter 4.x as it behaves on SITL, for the messages the bridge uses.

    - Modes (HEARTBEAT.custom_mode = the mode number): STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6,
      LAND 9, POSHOLD 16, BRAKE 17. Without RC input the manual modes hold position. AUTO is refused (no mission).
      GUIDED, LOITER, RTL, POSHOLD and BRAKE need the EKF (a position estimate) to be entered.
    - Arming (ARM_DISARM param1=1): refused with MAV_RESULT_FAILED and STATUSTEXT "PreArm: ..." before the EKF is ready,
      "Arm: Mode not armable" outside STABILIZE / ALT_HOLD / GUIDED / LOITER / POSHOLD. param2=21196 forces.
    - NAV_TAKEOFF param7 = metres above home; only in GUIDED, armed and landed (else FAILED); climbs at ~1 m/s and
      holds. Velocity / position setpoints do not lift a landed vehicle (like ArduCopter: take off first).
    - SET_POSITION_TARGET_LOCAL_NED honoured only in GUIDED, silently ignored otherwise; frames LOCAL_NED (1),
      LOCAL_OFFSET_NED (7), BODY_NED (8), BODY_OFFSET_NED (9) (both body frames rotated by the heading only).
    - GUID_TIMEOUT (3 s): a velocity setpoint older than that is replaced by zero velocity (the vehicle stops).
    - No telemetry stream beyond HEARTBEAT and SYS_STATUS until requested (SET_MESSAGE_INTERVAL or
      REQUEST_DATA_STREAM); LOCAL_POSITION_NED / GLOBAL_POSITION_INT / HOME_POSITION only once the EKF is ready.
    - SET_MODE messages are answered by a COMMAND_ACK whose command is 11 (the message id), as ArduPilot does.
    - LAND: 1 m/s above LAND_ALT_LOW, LAND_SPEED 0.5 m/s below; disarms on touchdown. DISARM_DELAY 10 s auto disarm
      when landed and armed. Every touchdown from the air says "SIM Hit ground at X m/s", as ArduPilot's SITL
      physics does; EXTENDED_SYS_STATE (landed state) when requested.
    """

    name = "ardupilot"
    autopilot = MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    # the numbers come from the bridge's table (fly/dialects.py); these are the modes this vehicle simulates
    modes = {m: ARDUCOPTER_MODES[m] for m in ("STABILIZE", "ALT_HOLD", "AUTO", "GUIDED", "LOITER", "RTL", "LAND",
                                             "POSHOLD", "BRAKE")}
    initial_mode = "STABILIZE"
    behaviours = {"STABILIZE": "hold", "ALT_HOLD": "hold", "AUTO": "hold", "GUIDED": "guided", "LOITER": "hold",
                  "RTL": "rtl", "LAND": "land", "POSHOLD": "hold", "BRAKE": "hold"}
    armable_modes = frozenset({"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"})
    position_modes = frozenset({"GUIDED", "LOITER", "RTL", "POSHOLD", "BRAKE", "AUTO"})
    setpoint_modes = frozenset({"GUIDED"})
    setpoint_frames = frozenset({MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_LOCAL_OFFSET_NED, MAV.MAV_FRAME_BODY_NED,
                                 MAV.MAV_FRAME_BODY_OFFSET_NED})
    default_streams: dict[int, float] = {}
    set_mode_ack_command = MAV.MAVLINK_MSG_ID_SET_MODE
    rejected = MAV.MAV_RESULT_FAILED
    params = {"GUID_TIMEOUT": 3.0, "DISARM_DELAY": 10.0, "LAND_SPEED": 50.0, "LAND_SPEED_HIGH": 100.0,
              "LAND_ALT_LOW": 1000.0, "WPNAV_SPEED_UP": 100.0, "RTL_SPEED": 300.0}
    ekf_ready_text = "EKF3 IMU0 is using GPS"
    ground_hit_text = "SIM Hit ground at {speed:.2f} m/s"  # ArduPilot's SITL physics (SIM_Aircraft)

    @property
    def takeoff_climb_rate(self) -> float:  # type: ignore[override]
        return self.params["WPNAV_SPEED_UP"] / 100.0

    @property
    def rtl_speed(self) -> float:  # type: ignore[override]
        return self.params["RTL_SPEED"] / 100.0

    def base_mode_flags(self, mode: str) -> int:
        flags = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode in ("GUIDED", "AUTO", "RTL"):
            flags |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
        return flags

    def mode_from_do_set_mode(self, p1, p2, p3):
        if not int(p1) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return self.mode_from_custom(int(p2))

    def check_mode(self, v, mode):
        if mode == "AUTO":
            return MAV.MAV_RESULT_FAILED, "Mode change to AUTO failed: no mission"
        return super().check_mode(v, mode)

    def check_arm(self, v):
        if v.state.crashed:
            return MAV.MAV_RESULT_FAILED, "PreArm: vehicle crashed (restart the SITL)"
        if not v.state.ekf_ready:
            return MAV.MAV_RESULT_FAILED, "PreArm: EKF3 still initialising (no position estimate)"
        if v.state.mode not in self.armable_modes:
            return MAV.MAV_RESULT_FAILED, "Arm: Mode not armable"
        return MAV.MAV_RESULT_ACCEPTED, None

    def takeoff(self, v, param7):
        if v.state.mode != "GUIDED":
            return MAV.MAV_RESULT_FAILED, None
        if not v.state.armed or not v.state.landed:
            return MAV.MAV_RESULT_FAILED, None
        if not math.isfinite(param7) or param7 <= 0:
            return MAV.MAV_RESULT_FAILED, None
        v.start_takeoff(v.home[2] + float(param7))
        return MAV.MAV_RESULT_ACCEPTED, None

    def supervise(self, v):
        timeout = self.params["GUID_TIMEOUT"]
        if (v.state.mode == "GUIDED" and v.control == "velocity" and not v.setpoint_timed_out
                and v.time - v.last_velocity_setpoint_time > timeout):
            v.setpoint_timed_out = True
            v.velocity_command[:] = 0.0
            v.yaw_target = None
            v.log(f"GUID_TIMEOUT: no velocity setpoint for {timeout:g} s, stopping")

    def auto_disarm_delay(self, v):
        d = self.params["DISARM_DELAY"]
        return d if d > 0 else None

    def land_speed(self, height):
        if height > self.params["LAND_ALT_LOW"] / 100.0:
            return self.params["LAND_SPEED_HIGH"] / 100.0
        return self.params["LAND_SPEED"] / 100.0


_px4 = px4_custom_mode  # main mode in bits 16-23, sub mode in bits 24-31


class PX4Rules(AutopilotRules):
    """PX4 (v1.13-1.15) as it behaves on SITL, for the messages the bridge uses.

    - Modes: custom_mode = main << 16 | sub << 24; MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4 (TAKEOFF 2, LOITER 3, MISSION 4,
      RTL 5, LAND 6), ACRO 5, OFFBOARD 6, STABILIZED 7. DO_SET_MODE: param1 base mode (CUSTOM_MODE_ENABLED),
      param2 main mode, param3 sub mode (what pymavlink's set_mode sends). Starts in AUTO.LOITER (Hold).
    - OFFBOARD can only be entered (and armed in) while setpoints arrive at > 2 Hz (>= 3 in the last second, the
      newest < 0.5 s old); otherwise COMMAND_ACK TEMPORARILY_REJECTED (PX4's answer to any denied transition).
    - Arming: refused (TEMPORARILY_REJECTED + STATUSTEXT "Arming denied: ...") before the position estimate is valid
      and in AUTO.LAND / AUTO.RTL / AUTO.MISSION.
    - NAV_TAKEOFF: param7 is an AMSL altitude (NaN, or not above home: MIS_TAKEOFF_ALT 2.5 m above home); switches
      to AUTO.TAKEOFF (armed: climbs at MPC_TKO_SPEED; disarmed: climbs once armed), then AUTO.LOITER.
    - SET_POSITION_TARGET_LOCAL_NED: counted for the stream in any mode, honoured only in OFFBOARD; frames 1, 8, 9.
      A climbing setpoint lifts a landed vehicle in OFFBOARD.
    - COM_OF_LOSS_T (1 s) without a setpoint in OFFBOARD while armed: failsafe to AUTO.LOITER, STATUSTEXT
      "Failsafe: offboard lost", system_status CRITICAL until the next commanded mode change.
    - Streams ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT at 10 Hz and EXTENDED_SYS_STATE at 1 Hz from boot
      (the position messages once the estimate is valid); SET_MESSAGE_INTERVAL changes them.
    - AUTO.LAND at MPC_LAND_SPEED 0.7 m/s, disarms on touchdown; auto disarm COM_DISARM_PRELAND 10 s after arming
      if it never took off, COM_DISARM_LAND 2 s after landing.
    """

    name = "px4"
    autopilot = MAV.MAV_AUTOPILOT_PX4
    modes = {m: PX4_MODES[m] for m in ("MANUAL", "ALTCTL", "POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION",
                                       "AUTO.RTL", "AUTO.LAND", "ACRO", "OFFBOARD", "STABILIZED")}
    initial_mode = "AUTO.LOITER"
    behaviours = {"MANUAL": "hold", "ALTCTL": "hold", "POSCTL": "hold", "AUTO.TAKEOFF": "takeoff",
                  "AUTO.LOITER": "hold", "AUTO.MISSION": "hold", "AUTO.RTL": "rtl", "AUTO.LAND": "land",
                  "ACRO": "hold", "OFFBOARD": "offboard", "STABILIZED": "hold"}
    armable_modes = frozenset({"MANUAL", "ALTCTL", "POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "ACRO", "OFFBOARD",
                               "STABILIZED"})
    position_modes = frozenset({"POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION", "AUTO.RTL", "OFFBOARD"})
    setpoint_modes = frozenset({"OFFBOARD"})
    setpoint_frames = frozenset({MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_NED, MAV.MAV_FRAME_BODY_OFFSET_NED})
    default_streams = {MAV.MAVLINK_MSG_ID_ATTITUDE: 10.0, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
                       MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0, MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0}
    set_mode_ack_command = MAV.MAV_CMD_DO_SET_MODE
    rejected = MAV.MAV_RESULT_TEMPORARILY_REJECTED
    params = {"COM_OF_LOSS_T": 1.0, "MIS_TAKEOFF_ALT": 2.5, "MPC_TKO_SPEED": 1.5, "MPC_LAND_SPEED": 0.7,
              "COM_DISARM_LAND": 2.0, "COM_DISARM_PRELAND": 10.0, "RTL_SPEED": 3.0}
    disarm_text = "Disarmed by auto disarm"
    stream_min_count = 3  # setpoints within the last second: "> 2 Hz"
    stream_max_age = 0.5

    @property
    def takeoff_climb_rate(self) -> float:  # type: ignore[override]
        return self.params["MPC_TKO_SPEED"]

    @property
    def rtl_speed(self) -> float:  # type: ignore[override]
        return self.params["RTL_SPEED"]

    def base_mode_flags(self, mode):
        flags = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode.startswith("AUTO.") or mode == "OFFBOARD":
            flags |= MAV.MAV_MODE_FLAG_AUTO_ENABLED | MAV.MAV_MODE_FLAG_GUIDED_ENABLED
        return flags

    def mode_from_do_set_mode(self, p1, p2, p3):
        if not int(p1) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = int(p2), int(p3)
        if main != 4:
            sub = 0
        return self.mode_from_custom(_px4(main, sub))

    def stream_ok(self, v: "SitlVehicle") -> bool:
        t = v.time
        recent = sum(1 for s in v.setpoint_times if t - s <= 1.0)
        return recent >= self.stream_min_count and t - v.last_setpoint_time <= self.stream_max_age

    def check_mode(self, v, mode):
        if mode == "AUTO.MISSION":
            return self.rejected, "Mode change rejected: no valid mission"
        result, text = super().check_mode(v, mode)
        if result != MAV.MAV_RESULT_ACCEPTED:
            return result, text
        if mode == "OFFBOARD" and not self.stream_ok(v):
            return self.rejected, "Offboard rejected: no setpoint stream (> 2 Hz)"
        return MAV.MAV_RESULT_ACCEPTED, None

    def check_arm(self, v):
        if v.state.crashed:
            return self.rejected, "Arming denied: vehicle crashed"
        if not v.state.ekf_ready:
            return self.rejected, "Arming denied: no valid position estimate"
        if v.state.mode not in self.armable_modes:
            return self.rejected, f"Arming denied: not possible in {v.state.mode}"
        if v.state.mode == "OFFBOARD" and not self.stream_ok(v):
            return self.rejected, "Arming denied: offboard signal lost"
        return MAV.MAV_RESULT_ACCEPTED, None

    def takeoff(self, v, param7):
        if v.state.crashed or not v.state.ekf_ready:
            return self.rejected, "Takeoff denied: no valid position estimate"
        rel = float(param7) - v.home_alt if math.isfinite(param7) else float("nan")
        if not math.isfinite(rel) or rel <= 0.5:
            rel = self.params["MIS_TAKEOFF_ALT"]
        v.takeoff_altitude = v.home[2] + rel
        v.set_mode("AUTO.TAKEOFF", "NAV_TAKEOFF")
        return MAV.MAV_RESULT_ACCEPTED, None

    def can_lift_off(self, v):
        if v.control == "takeoff":
            return True
        return v.state.mode == "OFFBOARD" and v.control in ("velocity", "position")

    def on_takeoff_complete(self, v):
        v.set_mode("AUTO.LOITER", "takeoff complete")

    def supervise(self, v):
        timeout = self.params["COM_OF_LOSS_T"]
        if v.state.mode == "OFFBOARD" and v.state.armed and v.time - v.last_setpoint_time > timeout:
            v.set_mode("AUTO.LOITER", "offboard lost")
            v.set_state(failsafe=True)
            v.statustext(MAV.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost")

    def auto_disarm_delay(self, v):
        d = self.params["COM_DISARM_LAND"] if v.flown_since_arm else self.params["COM_DISARM_PRELAND"]
        return d if d > 0 else None

    def land_speed(self, height):
        return self.params["MPC_LAND_SPEED"]


RULES: dict[str, type[AutopilotRules]] = {"ardupilot": ArduCopterRules, "px4": PX4Rules}

# ArduPilot REQUEST_DATA_STREAM groups -> the messages this SITL has in them.
STREAM_GROUPS = {
    0: (MAV.MAVLINK_MSG_ID_SYS_STATUS, MAV.MAVLINK_MSG_ID_ATTITUDE, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, MAV.MAVLINK_MSG_ID_VFR_HUD),  # ALL
    2: (MAV.MAVLINK_MSG_ID_SYS_STATUS,),  # EXTENDED_STATUS
    6: (MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),  # POSITION
    10: (MAV.MAVLINK_MSG_ID_ATTITUDE,),  # EXTRA1
    11: (MAV.MAVLINK_MSG_ID_VFR_HUD,),  # EXTRA2
}


