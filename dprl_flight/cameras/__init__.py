"""Real depth cameras as the flight bridge's depth sources: the reprojection into the policy contract's camera
(reproject), Intel RealSense live and recorded (realsense), ROS 2 recordings (rosbag).

Every source here has the flight bridge's depth-source interface (dprl_flight/fly/depth.py: `latest(pose,
attitude=None) -> DepthFrame | None`, `warm_up()`, `stats_line()`, `close()`) and, for `dprl-camera`, `intrinsics`
(the raw stream's Intrinsics) and `last_raw` (the raw metres of the last frame delivered). With a contract camera
`cam` the frames are reprojected into it (a camera that cannot cover it is refused at construction with
CameraMismatch); with `cam=None` they come raw, at the camera's own size.
"""

from __future__ import annotations

from pathlib import Path

CAMERA_SPECS = "realsense[:SERIAL], realsense-file:FILE.db3|FILE.bag, rosbag:PATH[:TOPIC]"


def is_camera_spec(spec: str) -> bool:
    return spec == "realsense" or spec.startswith(("realsense:", "realsense-file:", "rosbag:"))


def open_camera(spec: str, cam=None, clock=None, pace: str = "recorded", realsense=None):
    """The source a `--depth` spec names (CAMERA_SPECS). `pace`: a recording's frames at their recorded intervals
    ("recorded") or one per call, as fast as the bridge asks ("fast"); `realsense`: the RealSenseConfig (its SDK
    filters; None: the defaults). ValueError (CameraMismatch among them) for a source that cannot be opened."""
    kind, _, rest = spec.partition(":")
    if kind == "realsense":
        from dprl_flight.cameras.realsense import RealSenseDepth

        return RealSenseDepth(rest or None, cam, clock=clock, config=realsense)
    if kind == "realsense-file":
        from dprl_flight.cameras.realsense import RealSenseFileDepth

        if not rest:
            raise ValueError(f"--depth {spec!r}: expected realsense-file:FILE.db3 (or .bag)")
        return RealSenseFileDepth(Path(rest), cam, clock=clock, pace=pace, config=realsense)
    if kind == "rosbag":
        from dprl_flight.cameras.rosbag import RosbagDepth

        path, _, topic = rest.partition(":")
        if not path:
            raise ValueError(f"--depth {spec!r}: expected rosbag:PATH[:TOPIC]")
        return RosbagDepth(Path(path), topic or None, cam, clock=clock, pace=pace)
    raise ValueError(f"--depth {spec!r}: not a camera source ({CAMERA_SPECS})")
