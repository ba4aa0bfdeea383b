"""A ROS 2 recording replayed through the policy offline: `dprl-fly --depth rosbag:BAG` against a dprl-sitl vehicle
(the bag's depth through the real policy, safety layer and bridge; the flight log written), then `dprl-replay`
scoring that log and re-running the policy on it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from dprl_flight.cameras.reproject import Intrinsics, Reprojector
from dprl_flight.cameras.rosbag import RosbagDepth
from dprl_flight.cli.replay import main as replay_main
from dprl_flight.fly.bridge import ExitCode
from dprl_flight.fly.depth import conventional_depth, make_depth_source
from dprl_flight.policy.runtime import PolicyRuntime
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import load_world

from ..cameras.rosbag_fixtures import depth_bag, pixels
from .conftest import WORLD
from .test_bridge import GOAL_ENU, InProcessFlight

RATE_HZ = 10.0
SECONDS = 40.0  # longer than connect + take-off + align + 3 s of FLY: the recording outlasts the flight


def test_a_rosbag_recording_flies_through_the_policy_and_dprl_replay_scores_it(sitl, actor_onnx, tmp_path):
    cfg = PolicyRuntime(actor_onnx).cfg
    contract = cfg.camera
    # the recording camera: a little wider than the contract's 120 deg, at 128 x 96 (small, for the test)
    sensor = dataclasses.replace(contract, hfov_deg=124.0, width=128, height=96, capture_width=128,
                                 capture_height=96)
    intr = Intrinsics.of_contract(sensor)
    world = load_world(WORLD)
    start, goal = np.array(world.start, dtype=float), np.asarray(GOAL_ENU, dtype=float)
    heading = float(np.arctan2(goal[1] - start[1], goal[0] - start[0]))
    n = int(SECONDS * RATE_HZ)
    # a recorded flight from the start towards the goal at 2 m or higher
    poses = [(*(start[:2] + (goal[:2] - start[:2]) * i / n), max(2.0, float(start[2])), heading) for i in range(n)]
    depths = [render_depth(world, p, sensor) for p in poses]
    path = depth_bag(depths, "16UC1", stamps_s=[i / RATE_HZ for i in range(n)], intr=intr).write(
        tmp_path / "recording", "mcap")

    # what the policy must have seen: each recorded frame reprojected into the contract, in the depth convention
    reproject = Reprojector(intr, contract)
    expected = {conventional_depth(reproject(pixels(d, "16UC1").astype(np.float32) / np.float32(1000.0)),
                                   contract.max_range)[0].tobytes() for d in depths}

    sources = []

    def rosbag_source(_sim):  # what dprl-fly --depth rosbag:PATH opens
        sources.append(make_depth_source(f"rosbag:{path}", cfg, None, pace="recorded"))
        return sources[-1]

    flight = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=3.0, wrap_depth=rosbag_source)
    try:
        summary, log = flight.run()
    finally:
        for src in sources:
            src.close()
    (src,) = sources
    assert isinstance(src, RosbagDepth) and src.pace == "recorded"
    assert summary.exit_code is ExitCode.OK, flight.text()
    assert summary.ticks >= 20, summary
    policy_ticks = [t for t in log.ticks() if t["extra"]["verdict"] == "policy"]
    # the recording's frames are fresh on the bridge's clock: the policy flies (a stall of a loaded test machine
    # may brake a tick or two)
    assert len(policy_ticks) >= 0.8 * len(log.ticks()), (summary.interventions, flight.text())
    assert not src.finished and src.stats_line() == ""
    frames = log.messages("/camera/depth")
    assert len(frames) >= summary.ticks
    assert all(np.asarray(m["data"], dtype=np.float32).tobytes() in expected for _, m in frames)

    out = tmp_path / "replay.json"
    assert replay_main([str(flight.log_path), "--policy", str(actor_onnx), "--json", str(out)]) == 0
    scored = json.loads(out.read_text())
    assert scored["metrics"]["ticks"] == len(log.ticks()) and scored["metrics"]["complete"]
    assert "max-time" in scored["metrics"]["end_reason"]
    assert scored["rerun"]["identical"] and scored["rerun"]["ticks"] == len(log.ticks()), scored["rerun"]
