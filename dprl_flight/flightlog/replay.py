"""Offline replay of a flight log: recompute the flight's metrics, and re-run a policy on the recorded observations."""

from __future__ import annotations

from typing import Any

import numpy as np

from dprl_flight.flightlog.reader import FlightLog

__all__ = ["flight_metrics", "rerun_policy", "end_reason"]


def end_reason(log: FlightLog) -> str | None:
    """The reason of the last /events entry of kind "end" (its `reason` field, else its text), or None."""
    ends = log.events("end")
    if not ends:
        return None
    last = ends[-1]
    reason = last.get("reason")
    return str(reason) if reason is not None else str(last.get("text", "")) or None


def flight_metrics(log: FlightLog, world: Any = None) -> dict:
    """Metrics of one logged flight.

    duration_s: first to last /pose (all messages if there are fewer than two poses); path_length_m: the polyline
    through the /pose positions; mean_speed_mps = path length / duration; max_speed_mps: the largest
    segment length / segment time; min_obstacle_distance_m: the closest approach to a solid cylinder along the
    recorded positions (World.nearest_obstacle), with `world` if given, else the log's /world/obstacles (None
    when neither has obstacles); safety_interventions: /events of kind "safety".
    """
    poses = log.poses()
    pts = poses[:, 1:]
    t_ns = np.array([m[0] for m in log.messages("/pose")], dtype=np.int64)  # exact: no epoch-sized floats
    if len(poses) >= 2:
        t0_ns, t1_ns = log.messages("/pose")[0][0], log.messages("/pose")[-1][0]
    else:
        times = [m[0] for msgs in log.topics.values() for m in msgs]
        t0_ns, t1_ns = (min(times), max(times)) if times else (0, 0)
    duration = (t1_ns - t0_ns) * 1e-9
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1) if len(pts) >= 2 else np.zeros(0)
    dt = np.diff(t_ns) * 1e-9 if len(t_ns) >= 2 else np.zeros(0)
    path_length = float(seg.sum())
    ok = dt > 0
    max_speed = float((seg[ok] / dt[ok]).max()) if ok.any() else 0.0
    if world is None:
        world = log.world()
    min_dist = None
    closest = None
    if world is not None and len(pts) and len(np.asarray(world.cylinders).reshape(-1, 4)):
        dist, idx = world.nearest_obstacle(pts)
        i = int(np.argmin(dist))
        min_dist, closest = float(dist[i]), int(idx[i])
    setpoints = log.messages("/mavlink/setpoint")
    return {
        "file": str(log.path),
        "complete": bool(log.complete),
        "duration_s": float(duration),
        "ticks": len(log.messages("/policy/tick")),
        "poses": int(len(poses)),
        "path_length_m": path_length,
        "mean_speed_mps": path_length / duration if duration > 0 else 0.0,
        "max_speed_mps": max_speed,
        "start": pts[0].tolist() if len(pts) else None,
        "end": pts[-1].tolist() if len(pts) else None,
        "end_reason": end_reason(log),
        "min_obstacle_distance_m": min_dist,
        "closest_obstacle": closest,
        "safety_interventions": len(log.events("safety")),
        "setpoints": len(setpoints),
        "safety_setpoints": sum(1 for _, m in setpoints if m.get("source") == "safety"),
        "align_setpoints": sum(1 for _, m in setpoints if m.get("source") == "align"),
        "events": len(log.messages("/events")),
    }


def rerun_policy(log: FlightLog, policy: Any) -> dict:
    """Feed every recorded tick's (depth_u8, state) to `policy.act(depth_u8, state)` and compare with the recorded
    action. `identical` means bit-for-bit equal float32 actions on every tick (False when the log has no ticks)."""
    ticks = log.ticks()
    max_diff = 0.0
    mismatches = 0
    first = None
    for i, tick in enumerate(ticks):
        recorded = np.asarray(tick["action"], dtype=np.float32).reshape(-1)
        got = np.asarray(policy.act(tick["depth_u8"].copy(), tick["state"].copy()), dtype=np.float32).reshape(-1)
        if got.shape != recorded.shape:
            raise ValueError(f"tick {i}: the policy returned {got.shape[0]} values, the log holds {recorded.shape[0]}")
        same = got.tobytes() == recorded.tobytes()
        if not same:
            mismatches += 1
            if first is None:
                first = i
        diff = np.abs(got.astype(np.float64) - recorded.astype(np.float64))
        if np.isnan(diff).any():
            if not same:  # NaN against a number (or a different NaN payload)
                max_diff = float("inf")
            diff = diff[~np.isnan(diff)]
        if diff.size:
            max_diff = max(max_diff, float(diff.max()))
    return {"ticks": len(ticks), "max_abs_diff": max_diff, "identical": bool(ticks) and mismatches == 0,
            "mismatched_ticks": mismatches, "first_mismatch": first}
