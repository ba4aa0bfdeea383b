"""`dprl-eval --through bridge`: the real Bridge against the dprl-sitl vehicle in-process, lock-step, over MAVLink
encoded and parsed both ways on an in-memory link; paired with the batch evaluation's episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dprl_flight.cli.eval import main
from dprl_flight.config import FlyConfig
from dprl_flight.eval.bridge_eval import fly_episode, paired_report
from dprl_flight.fly.transport import memory_pair
from dprl_flight.sim.world import load_world
from tests.fly.conftest import WORLD, actor_onnx, dive_onnx, empty_world, forward_onnx  # noqa: F401 - fixtures


def test_memory_pair_carries_mavlink_frames_as_datagrams():
    a, b = memory_pair((255, 191), (1, 1))
    a.mav.heartbeat_send(6, 8, 0, 0, 0)
    b.write(b"\xfe\x03garbage")  # a bad datagram costs only itself
    b.mav.heartbeat_send(2, 3, 0, 0, 0)
    (packet,) = b.receive()
    (msg,) = packet.messages
    assert msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 255 and msg.type == 6
    bad, good = a.receive()
    assert bad.bad and not bad.messages and a.stats["datagrams_dropped"] == 1
    assert good.messages[0].get_srcSystem() == 1


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_lockstep_flight_through_the_bridge_reaches_a_goal_ahead(forward_onnx, empty_world, autopilot, tmp_path):
    from dprl_flight.flightlog.reader import read_flight_log

    world = load_world(empty_world)
    log = tmp_path / "flight.mcap"
    # 15 m north at 5 m; the forward policy flies straight on after ALIGN (3 deg: it passes within the 2 m radius)
    row = fly_episode(forward_onnx, world, [0.0, 15.0, 5.0], autopilot=autopilot, log_path=log,
                      fly=FlyConfig(max_time=30.0, setup_timeout=30.0, land_timeout=30.0, align_tolerance_deg=3.0))
    assert row["end"] == "success" and row["exit_code"] == 0, row
    # 13 m from ~2 m away at 1.5 m/s: ~9 s of FLY at 10 Hz, none of real time
    assert 60 <= row["steps"] <= 120 and row["wall_s"] < 30.0, row
    flight = read_flight_log(log)
    assert [e["phase"] for e in flight.events("phase")] == ["CONNECT", "WAIT_POSITION", "TAKEOFF", "ALIGN", "FLY",
                                                            "LAND"]
    # the MAVLink crossed the link both ways: setpoints out, the vehicle's telemetry in
    types_out = {m["type"] for _, m in flight.messages("/mavlink/out")}
    types_in = {m["type"] for _, m in flight.messages("/mavlink/in")}
    assert "SET_POSITION_TARGET_LOCAL_NED" in types_out and {"LOCAL_POSITION_NED", "ATTITUDE"} <= types_in
    assert any(e["kind"] == "landing" and "landed and disarmed" in e["text"] for e in flight.events())


def test_a_dive_without_the_floor_is_a_crash_on_the_ground(dive_onnx, empty_world):
    row = fly_episode(dive_onnx, load_world(empty_world), [0.0, 30.0, 5.0],
                      fly=FlyConfig(max_time=30.0, setup_timeout=30.0, land_timeout=30.0, floor=False))
    assert row["end"] == "crash" and row["exit_code"] == 3 and "Hit ground" in row["reason"], row
    with_floor = fly_episode(dive_onnx, load_world(empty_world), [0.0, 30.0, 5.0],
                             fly=FlyConfig(max_time=10.0, setup_timeout=30.0, land_timeout=30.0))
    assert with_floor["end"] == "timeout" and with_floor["interventions"]["floor"] > 50, with_floor


def test_obstacles_of_the_world_crash_the_vehicle_through_the_bridge(forward_onnx):
    world = load_world(WORLD)
    # straight north from the start: paper_train.json has a cylinder 20 m north (tests/fly/test_bridge.py's goal
    # stops 4 m short of it); 40 m north lies behind it
    row = fly_episode(forward_onnx, world, [0.0, 40.0, 5.0],
                      fly=FlyConfig(max_time=40.0, setup_timeout=30.0, land_timeout=30.0, align_tolerance_deg=3.0))
    assert row["end"] == "crash" and "obstacle" in row["reason"], row


def test_paired_report_counts_disagreements_both_ways():
    batch = [{"world": 0, "k": k, "end": end} for k, end in enumerate(["success", "success", "crash", "timeout"])]
    bridge = [{"world": 0, "k": k, "end": end, "reason": "", "log": None}
              for k, end in enumerate(["success", "crash", "success", "timeout"])]
    r = paired_report(batch, bridge)
    assert r["batch"]["sr"] == 0.5 and r["bridge"]["sr"] == 0.5 and r["bridge_minus_batch"]["difference"] == 0.0
    assert [(d["k"], d["batch"], d["bridge"]) for d in r["disagreements"]] == [(1, "success", "crash"),
                                                                               (2, "crash", "success")]
    assert r["bridge_ends"] == {"success": 2, "crash": 1, "timeout": 1}


def test_the_cli_pairs_the_batch_and_the_bridge_and_refuses_a_checkpoint(tmp_path, capsys):
    out = tmp_path / "parity"
    code = main(["pretrained", "--worlds", str(WORLD), "--episodes", "3", "--out", str(out), "--through", "bridge",
                 "--jobs", "1", "--no-figure", "--log-mcap"])
    assert code == 0
    report = json.loads((out / "pretrained-bridge.json").read_text())
    assert report["batch"]["episodes"] == report["bridge"]["episodes"] == 3
    assert report["bridge_minus_batch"]["episodes"] == 3
    batch = json.loads((out / "pretrained.json").read_text())
    goals = {(e["world"], e["k"]): e["goal"] for e in batch["episodes"]}
    for e in report["episodes"]:  # the same goal as the batch episode it is paired with
        assert np.allclose(e["goal"], goals[(e["world"], e["k"])]) and e["log"].endswith(".mcap")
    assert "through the bridge (ardupilot)" in capsys.readouterr().out
    assert (out / "pretrained-bridge.md").read_text().startswith("# pretrained through the bridge")
    (tmp_path / "x.pt").write_bytes(b"not read")
    assert main([str(tmp_path / "x.pt"), "--worlds", str(WORLD), "--out", str(out), "--through", "bridge"]) == 2
    assert "not an exported actor" in capsys.readouterr().err
