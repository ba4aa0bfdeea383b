"""A whole flight against dprl-sitl with its depth from a RealSense SDK recording (`--depth realsense-file:`), played
back through the SDK at its recorded pace, reprojected into the policy's camera."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dprl_flight.cameras.reproject import Intrinsics
from dprl_flight.fly.bridge import ExitCode
from dprl_flight.fly.depth import make_depth_source
from dprl_flight.observation import encode_depth
from dprl_flight.policy.runtime import PolicyRuntime
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import load_world

from .conftest import WORLD
from .test_bridge import InProcessFlight

pytest.importorskip("pyrealsense2")

POSE = (0.0, 0.0, 2.0, 0.0)  # the vehicle's take-off height, facing east


def test_a_sitl_flight_on_a_realsense_recording(sitl, actor_onnx, tmp_path):
    from tests.cameras.conftest import record, z16_of

    world = load_world(WORLD)
    contract = PolicyRuntime(actor_onnx).cfg.camera
    # a camera a little wider than the policy's (the random actor's contract: the paper camera's 120 deg, 4:3)
    sensor = dataclasses.replace(contract, hfov_deg=contract.hfov_deg + 4.0, width=960, height=720,
                                 capture_width=960, capture_height=720)
    z16 = z16_of(render_depth(world, POSE, sensor), sensor.max_range)
    frames = [(n / 10.0, z16) for n in range(200)]  # 20 s at 10 fps
    path = record(tmp_path / "flight.db3", frames, Intrinsics.of_contract(sensor), fps=10)

    sources = []

    def recording(_sim):
        src = make_depth_source(f"realsense-file:{path}", PolicyRuntime(actor_onnx).cfg, None, pace="recorded")
        sources.append(src)
        return src

    f = InProcessFlight(sitl, actor_onnx, tmp_path, max_time=3.0, wrap_depth=recording, align=False)
    try:
        summary, log = f.run()
    finally:
        for src in sources:
            src.close()
    assert summary.exit_code is ExitCode.OK, f.text()
    assert summary.ticks >= 20, summary
    # fresh frames all along: the recording's 0.1 s intervals are inside fly.depth_max_age
    assert summary.interventions.get("brake", 0) <= 2, (summary, f.text())
    assert sources[0].stats_line() == ""
    logged = log.messages("/camera/depth")
    assert len(logged) >= 20
    want = encode_depth(render_depth(world, POSE, contract), contract.max_range).astype(int)
    for _, msg in logged[:: max(1, len(logged) // 10)]:  # what the policy saw is the render of the recorded pose
        got = encode_depth(np.asarray(msg["data"], np.float32), contract.max_range).astype(int)
        assert got.shape == want.shape
        assert (np.abs(got - want) <= 1).mean() > 0.97  # silhouette edges and the grazing ground aside
