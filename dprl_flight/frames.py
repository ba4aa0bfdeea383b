"""Frame conversions: the only place that converts between frames.

Simulator world frame: ENU-like (x east, y north, z up), yaw 0 along +x, counter-clockwise positive.
Heading frame: the world frame rotated by the yaw about z (x forward, y left, z up); gravity-aligned.
MAVLink local frame: NED (x north, y east, z down), yaw 0 north, clockwise positive. Body frames on the
MAVLink side (MAV_FRAME_BODY_NED) are, for velocity setpoints on PX4 and ArduPilot, the NED frame rotated by
the heading only: x forward, y right, z down.

All functions take arrays whose last axis is the vector (..., 3) and broadcast over the leading axes.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def enu_to_ned(v):
    """ENU vector(s) -> NED: (e, n, u) -> (n, e, -u)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v):
    """NED vector(s) -> ENU: (n, e, d) -> (e, n, -d). The swap is its own inverse up to the z sign."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def yaw_enu_to_ned(yaw_enu):
    """ENU yaw (from east, counter-clockwise) -> NED yaw (from north, clockwise), wrapped."""
    return wrap_angle(np.pi / 2 - np.asarray(yaw_enu))


def yaw_ned_to_enu(yaw_ned):
    """NED yaw -> ENU yaw, wrapped (the map is an involution)."""
    return wrap_angle(np.pi / 2 - np.asarray(yaw_ned))


def yaw_rate_enu_to_ned(rate):
    """Yaw rate: counter-clockwise positive (ENU, z up) -> clockwise positive (NED, z down)."""
    return -np.asarray(rate)


yaw_rate_ned_to_enu = yaw_rate_enu_to_ned


def world_to_heading(v, yaw):
    """World-frame vector(s) -> heading frame of a vehicle at `yaw` (rotation by -yaw about z)."""
    v = np.asarray(v, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def heading_to_world(v, yaw):
    """Heading-frame vector(s) -> world frame (rotation by +yaw about z)."""
    v = np.asarray(v, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def heading_to_body_ned(v):
    """Heading frame (forward, left, up) -> MAV_FRAME_BODY_NED as PX4/ArduPilot use it (forward, right, down)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


body_ned_to_heading = heading_to_body_ned  # the map (x, -y, -z) is its own inverse


def attitude_ned_to_enu(att):
    """MAVLink ATTITUDE [roll, pitch, yaw] (NED, FRD body) -> the simulator's [roll, pitch, yaw] (ENU yaw).

    Roll (positive right side down) and pitch (positive nose up) are the aircraft angles in both: they describe the
    same body, so they pass unchanged; only the yaw changes its reference (north, clockwise -> east, counter-clockwise).
    """
    att = np.asarray(att, dtype=np.float64)
    return np.stack([att[..., 0], att[..., 1], yaw_ned_to_enu(att[..., 2])], axis=-1)


def attitude_enu_to_ned(att):
    """The simulator's [roll, pitch, yaw] (ENU yaw) -> MAVLink's [roll, pitch, yaw] (NED yaw)."""
    att = np.asarray(att, dtype=np.float64)
    return np.stack([att[..., 0], att[..., 1], yaw_enu_to_ned(att[..., 2])], axis=-1)


# Geodetic <-> local: a flat earth tangent at a reference point (WGS-84 equatorial radius), good to centimetres
# over the few hundred metres a flight covers; MAVLink's latitudes / longitudes are degrees.
EARTH_RADIUS = 6378137.0


def geodetic_to_ned(lat, lon, ref_lat, ref_lon):
    """(north, east) metres of (lat, lon) degrees from the reference point (ref_lat, ref_lon)."""
    north = np.radians(np.asarray(lat, dtype=np.float64) - ref_lat) * EARTH_RADIUS
    east = np.radians(np.asarray(lon, dtype=np.float64) - ref_lon) * EARTH_RADIUS * np.cos(np.radians(ref_lat))
    return north, east


def ned_to_geodetic(north, east, ref_lat, ref_lon):
    """(lat, lon) degrees of the point (north, east) metres from the reference point; geodetic_to_ned's inverse."""
    lat = ref_lat + np.degrees(np.asarray(north, dtype=np.float64) / EARTH_RADIUS)
    lon = ref_lon + np.degrees(np.asarray(east, dtype=np.float64) / (EARTH_RADIUS * np.cos(np.radians(ref_lat))))
    return lat, lon
