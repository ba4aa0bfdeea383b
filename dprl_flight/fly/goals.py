"""Goals as users give them: a GPS point (`dprl-fly --goal-gps LAT LON ALT`) or the mission uploaded to the autopilot
(`--mission`, e.g. from QGroundControl), turned into the local ENU goals the policy flies to.

Both go through the autopilot's home position (HOME_POSITION: latitude, longitude, altitude AMSL and the home's
point in the local frame): a latitude / longitude becomes north / east metres from home on a flat earth
(dprl_flight.frames.geodetic_to_ned), then the local point of home is added. Altitudes are metres above home
(QGroundControl's "relative altitude"), except in a mission item's global frame (AMSL).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dprl_flight import frames
from dprl_flight.fly.dialects import MAV

# mission item frames: altitude relative to home, or AMSL; each with float (MISSION_ITEM) or int (_INT) positions
RELATIVE_FRAMES = (MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
AMSL_FRAMES = (MAV.MAV_FRAME_GLOBAL, MAV.MAV_FRAME_GLOBAL_INT)
SKIPPED_COMMANDS = {MAV.MAV_CMD_NAV_TAKEOFF: "take-off (the bridge takes off itself)",
                    MAV.MAV_CMD_DO_CHANGE_SPEED: "speed change (the policy sets the speed)"}


@dataclass
class Leg:
    goal_enu: np.ndarray  # (3,) local ENU metres
    seq: int | None = None  # the mission item it comes from
    label: str = ""


@dataclass
class Route:
    """The goals to fly in turn, and how the flight ends after the last: "land" there, or "rtl"."""

    legs: list[Leg] = field(default_factory=list)
    end: str = "land"
    skipped: list[str] = field(default_factory=list)  # mission items that are not goals, each with why


def gps_to_local(lat: float, lon: float, alt_above_home: float, home) -> np.ndarray:
    """ENU local point of (lat, lon) degrees, `alt_above_home` metres above home; `home` as VehicleState.home."""
    home_lat, home_lon, _, home_enu = home
    north, east = frames.geodetic_to_ned(lat, lon, home_lat, home_lon)
    return np.asarray(home_enu, float) + np.array([float(east), float(north), float(alt_above_home)])


def mission_route(items: list, home) -> Route:
    """The route of a downloaded mission (MISSION_ITEM_INT messages, or objects with their fields): each
    NAV_WAYPOINT a leg; a final NAV_LAND (at its point when it has one) or NAV_RETURN_TO_LAUNCH sets the end.
    ArduPilot's item 0 (home) and take-off / speed items are skipped; any other command, or a waypoint in a frame
    without a global position, is a ValueError naming the item."""
    route = Route()
    _, _, home_alt, _ = home
    for i, it in enumerate(items):
        command, frame, seq = int(it.command), int(it.frame), int(it.seq)
        where = f"mission item {seq}"
        if route.end == "rtl" or (route.legs and route.legs[-1].label == "land"):
            raise ValueError(f"{where}: comes after the mission's end ({route.end.upper()})")
        if seq == 0 and i == 0 and command == MAV.MAV_CMD_NAV_WAYPOINT and frame == MAV.MAV_FRAME_GLOBAL:
            route.skipped.append("item 0: home (ArduPilot keeps home as item 0)")
            continue
        if command in SKIPPED_COMMANDS:
            route.skipped.append(f"item {seq}: {SKIPPED_COMMANDS[command]}")
            continue
        if command == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            route.end = "rtl"
            continue
        if command not in (MAV.MAV_CMD_NAV_WAYPOINT, MAV.MAV_CMD_NAV_LAND):
            raise ValueError(f"{where}: command {command} is not a waypoint, land, return-to-launch, take-off or "
                             "speed change: the bridge cannot fly it")
        lat, lon = _degrees(it.x), _degrees(it.y)
        if command == MAV.MAV_CMD_NAV_LAND and lat == 0.0 and lon == 0.0:  # land where the last leg ended
            route.end = "land"
            if route.legs:
                route.legs[-1].label = "land"
            continue
        if frame in RELATIVE_FRAMES:
            alt = float(it.z)
        elif frame in AMSL_FRAMES:
            alt = float(it.z) - home_alt
        else:
            raise ValueError(f"{where}: frame {frame} is not a global frame (use relative or AMSL altitude)")
        if command == MAV.MAV_CMD_NAV_LAND:
            alt = route.legs[-1].goal_enu[2] - home[3][2] if route.legs else 5.0  # fly there at cruise height
        route.legs.append(Leg(gps_to_local(lat, lon, alt, home), seq,
                              "land" if command == MAV.MAV_CMD_NAV_LAND else "waypoint"))
    if not route.legs:
        raise ValueError("the mission has no waypoint to fly to")
    return route


def _degrees(value) -> float:
    """MISSION_ITEM_INT's latitude / longitude (degrees x 1e7) in degrees."""
    return float(value) / 1e7
