"""Offline replay of a flight log: recompute the flight's metrics, and re-run a policy on the recorded observations."""

from __future__ import annotations

from typing import Any

import numpy as np

from dprl_flight.flightlog.reader import FlightLog

__all__ = ["flight_metrics", "rerun_policy", "end_reason", "pose_track", "segment_speeds", "MIN_SPEED_SPAN_S"]

# A speed is measured over at least this much time: over shorter spans the 1 ms resolution of the autopilot's
# clock (or a host clock's jitter) would make a centimetre of noise look fast. The logs' 10 Hz poses are 0.1 s
# apart, so each of their speeds is one segment.
MIN_SPEED_SPAN_S = 0.05


def end_reason(log: FlightLog) -> str | None:
    """The reason of the last /events entry of kind "end" (its `reason` field, else its text), or None."""
    ends = log.events("end")
    if not ends:
        return None
    last = ends[-1]
    reason = last.get("reason")
    return str(reason) if reason is not None else str(last.get("text", "")) or None


def pose_track(log: FlightLog) -> tuple[np.ndarray, np.ndarray, str]:
    """The flight's track for speeds: (t_ns int64 (N,), positions (N, 3), clock).

    t_ns is when each pose was measured (FlightLog.pose_stamps: the autopilot's clock where the log has it);
    clock is "autopilot" when some pose's stamp differs from its log time, else "log" (old logs, or poses logged
    without time_boot_ms). The poses are put in measurement order (a late pose goes back where it belongs), and of
    poses with the same stamp (one position logged twice) only the first is kept, so no time step is <= 0.
    """
    msgs = log.messages("/pose")
    pts = log.poses()[:, 1:]
    log_t = np.array([t for t, _ in msgs], dtype=np.int64)
    stamps = log.pose_stamps()
    clock = "autopilot" if len(stamps) and bool(np.any(stamps != log_t)) else "log"
    order = np.argsort(stamps, kind="stable")
    t, pts = stamps[order], pts[order]
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = np.diff(t) > 0
    return t[keep], pts[keep], clock


def segment_speeds(t_ns: np.ndarray, pts: np.ndarray, min_span_s: float = MIN_SPEED_SPAN_S) -> tuple[np.ndarray,
                                                                                                         np.ndarray]:
    """Speeds along a track (strictly increasing t_ns): from each pose to the first one at least `min_span_s`
    later, path length / time. Returns (t_s of each span's start, relative to the first pose; speed m/s). A track
    shorter than `min_span_s` gives its one average speed."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = len(t_ns)
    if n < 2:
        return np.zeros(0), np.zeros(0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    span = max(1, int(round(min_span_s * 1e9)))
    j = np.searchsorted(t_ns, t_ns + span, side="left")
    i = np.flatnonzero(j < n)
    if not len(i):
        i, j = np.array([0]), np.array([n - 1])
    else:
        j = j[i]
    dt = (t_ns[j] - t_ns[i]) * 1e-9
    return (t_ns[i] - t_ns[0]) * 1e-9, (cum[j] - cum[i]) / dt


def flight_metrics(log: FlightLog, world: Any = None) -> dict:
    """Metrics of one logged flight.

    Times are the poses' measurement times (`pose_track`: the autopilot's clock where the log has it, see
    speed_clock, else the log time). duration_s: first to last /pose (all messages' log times if there are fewer
    than two poses); path_length_m: the polyline through the /pose positions in measurement order;
    mean_speed_mps = path length / duration; max_speed_mps: the largest of `segment_speeds` (path length / time
    over spans of at least MIN_SPEED_SPAN_S); speed_clock: "autopilot" or "log"; min_obstacle_distance_m: the
    closest approach to a solid of any kind along the recorded positions (World.nearest_obstacle), with `world` if
    given, else the log's /world/obstacles (None when neither has obstacles); closest_obstacle: that solid's
    nearest_obstacle index (cylinders, then boxes, then ellipsoids: in a cylinder world its row) and
    closest_obstacle_name its entry ("cylinders[3]", "boxes[0]"); safety_interventions: /events of
    kind "safety"; complete / corrupt ([offset, what] of each damaged record) / chunks / chunks_skipped /
    bytes_skipped: as read (FlightLog).
    """
    poses = log.poses()
    t_ns, track, clock = pose_track(log)
    if len(t_ns) >= 2:
        t0_ns, t1_ns = int(t_ns[0]), int(t_ns[-1])  # exact ints: no epoch-sized floats
    else:
        times = [m[0] for msgs in log.topics.values() for m in msgs]
        t0_ns, t1_ns = (min(times), max(times)) if times else (0, 0)
    duration = (t1_ns - t0_ns) * 1e-9
    path_length = float(np.linalg.norm(np.diff(track, axis=0), axis=1).sum()) if len(track) >= 2 else 0.0
    _, speeds = segment_speeds(t_ns, track)
    max_speed = float(speeds.max()) if len(speeds) else 0.0
    pts = poses[:, 1:]
    if world is None:
        world = log.world()
    min_dist = None
    closest = None
    closest_name = None
    if world is not None and len(pts) and _num_solids(world):
        dist, idx = world.nearest_obstacle(pts)  # every solid kind (docs/worlds.md)
        i = int(np.argmin(dist))
        min_dist, closest = float(dist[i]), int(idx[i])
        closest_name = world.solid_name(closest) if hasattr(world, "solid_name") else f"cylinders[{closest}]"
    setpoints = log.messages("/mavlink/setpoint")
    return {
        "file": str(log.path),
        "complete": bool(log.complete),
        "corrupt": [[int(offset), str(what)] for offset, what in log.corrupt],
        "chunks": int(log.chunks),
        "chunks_skipped": int(log.chunks_skipped),
        "bytes_skipped": int(log.bytes_skipped),
        "duration_s": float(duration),
        "ticks": len(log.messages("/policy/tick")),
        "poses": int(len(poses)),
        "path_length_m": path_length,
        "mean_speed_mps": path_length / duration if duration > 0 else 0.0,
        "max_speed_mps": max_speed,
        "speed_clock": clock,
        "start": pts[0].tolist() if len(pts) else None,
        "end": pts[-1].tolist() if len(pts) else None,
        "end_reason": end_reason(log),
        "min_obstacle_distance_m": min_dist,
        "closest_obstacle": closest,
        "closest_obstacle_name": closest_name,
        "safety_interventions": len(log.events("safety")),
        "setpoints": len(setpoints),
        "safety_setpoints": sum(1 for _, m in setpoints if m.get("source") == "safety"),
        "align_setpoints": sum(1 for _, m in setpoints if m.get("source") == "align"),
        "events": len(log.messages("/events")),
    }


def _num_solids(world: Any) -> int:
    if hasattr(world, "num_solids"):
        return int(world.num_solids)
    return len(np.asarray(world.cylinders).reshape(-1, 4))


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
