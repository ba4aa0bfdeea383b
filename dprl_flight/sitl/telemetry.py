"""The SITL vehicle's telemetry: each MAVLink message it streams, built from the vehicle's state as of now.

Frames: the vehicle is ENU inside, the messages NED (dprl_flight.frames converts); positions are also given as
flat-earth latitude / longitude around HOME_LAT, HOME_LON (PX4 SITL's default location).
"""

from __future__ import annotations

import math

from dprl_flight import frames
from dprl_flight.fly.dialects import MAV

# The local NED origin (= the world origin); PX4 SITL's default location.
HOME_LAT, HOME_LON = 47.397742, 8.545594
GRAVITY = 9.80665


def system_status(state) -> int:
    """MAV_STATE of the SITL state."""
    if state.crashed:
        return MAV.MAV_STATE_EMERGENCY
    if state.failsafe:
        return MAV.MAV_STATE_CRITICAL
    return MAV.MAV_STATE_ACTIVE if state.armed else MAV.MAV_STATE_STANDBY


def build(v, mid: int, mav=None):
    """The message `mid` of vehicle `v` (a SitlVehicle) as of now, encoded with `mav` (default: the encoder of the
    vehicle's server), or None when it is not available (a position before the EKF is ready)."""
    mav, s = (v.mav if mav is None else mav), v.state
    boot_ms = int(v.time * 1000) & 0xFFFFFFFF
    ned = frames.enu_to_ned(v.position)
    vned = frames.enu_to_ned(v.velocity)
    yaw_ned = float(frames.yaw_enu_to_ned(v.yaw))
    if mid == MAV.MAVLINK_MSG_ID_HEARTBEAT:
        base = v.rules.base_mode_flags(s.mode) | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0)
        return mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, v.rules.autopilot, base, v.custom_mode,
                                    system_status(s), 3)
    if mid == MAV.MAVLINK_MSG_ID_SYS_STATUS:
        present = 1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 4096 | 8192 | 16384 | 32768
        health = present if s.ekf_ready else present & ~32 & ~16384
        return mav.sys_status_encode(present, present, health, 100, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
    if mid == MAV.MAVLINK_MSG_ID_ATTITUDE:
        model = getattr(v, "model", None)
        if getattr(model, "has_attitude", False):  # the backend's own roll / pitch (same signs as MAVLink's)
            roll, pitch = (float(x) for x in model.attitude[0, :2])
            p, q, _ = (float(x) for x in model.body_rates[0])
            return mav.attitude_encode(boot_ms, roll, pitch, yaw_ned, p, q,
                                       float(frames.yaw_rate_enu_to_ned(v.yaw_rate)))
        # no attitude model (light): the tilt that would produce the filtered acceleration
        a_h = frames.world_to_heading(v.acc_filtered, v.yaw)
        pitch = math.atan2(-a_h[0], GRAVITY)
        roll = math.atan2(-a_h[1], GRAVITY)
        return mav.attitude_encode(boot_ms, roll, pitch, yaw_ned, 0.0, 0.0,
                                   float(frames.yaw_rate_enu_to_ned(v.yaw_rate)))
    if mid == MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        if s.landed:
            landed_state = MAV.MAV_LANDED_STATE_ON_GROUND
        elif v.control == "land":
            landed_state = MAV.MAV_LANDED_STATE_LANDING
        elif v.control == "takeoff":
            landed_state = MAV.MAV_LANDED_STATE_TAKEOFF
        else:
            landed_state = MAV.MAV_LANDED_STATE_IN_AIR
        return mav.extended_sys_state_encode(0, landed_state)
    if mid == MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        caps = 2 | 8 | 128 | 256 | 8192  # PARAM_FLOAT, COMMAND_INT, SET_POSITION_TARGET_LOCAL_NED, ..., MAVLINK2
        return mav.autopilot_version_encode(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, v.sysid)
    if not s.ekf_ready:
        return None  # no position estimate yet
    lat, lon = latlon(ned)
    if mid == MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        return mav.local_position_ned_encode(boot_ms, *map(float, ned), *map(float, vned))
    if mid == MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        hdg = int(round(math.degrees(yaw_ned) % 360.0 * 100)) % 36000
        return mav.global_position_int_encode(
            boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((v.home_alt + v.position[2]) * 1000)),
            int(round((v.position[2] - v.home[2]) * 1000)),
            *(int(round(x * 100)) for x in vned), hdg)
    if mid == MAV.MAVLINK_MSG_ID_VFR_HUD:
        hdg = int(round(math.degrees(yaw_ned) % 360.0)) % 360
        speed = float(math.hypot(vned[0], vned[1]))
        return mav.vfr_hud_encode(speed, speed, hdg, 50 if s.armed and not s.landed else 0,
                                  float(v.home_alt + v.position[2]), float(-vned[2]))
    if mid == MAV.MAVLINK_MSG_ID_HOME_POSITION:
        h_ned = frames.enu_to_ned(v.home)
        hlat, hlon = latlon(h_ned)
        return mav.home_position_encode(int(round(hlat * 1e7)), int(round(hlon * 1e7)),
                                        int(round(v.home_alt * 1000)), *map(float, h_ned),
                                        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
    return None


def latlon(ned) -> tuple[float, float]:
    """Flat-earth latitude / longitude (degrees) of a local NED point; the origin is (HOME_LAT, HOME_LON)."""
    lat, lon = frames.ned_to_geodetic(float(ned[0]), float(ned[1]), HOME_LAT, HOME_LON)
    return float(lat), float(lon)
