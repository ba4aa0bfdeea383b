"""`dprl-eval POLICY --through ardupilot|px4`: real-time flights through dprl-fly against real autopilot SITL firmware
(dprl_flight/eval/firmware_eval.py), on loopback, every process stopped by its pid or process group.

The usage errors and the goal layout cost nothing. The one flight (PX4 SITL with SIH, which boots in seconds: a
goal-seeking test policy to a goal 8 m north in an empty world) needs DPRL_PX4_SITL (tests/fly/real_autopilot.py)
and is reported as skipped, "not run", without it. ArduCopter (its EKF takes ~40 s a flight) is exercised by the
documented 12-goal run (docs/results/deployment/firmware-12/), not here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from dprl_flight.cli.eval import main
from dprl_flight.eval import firmware_eval as fe
from dprl_flight.sitl.firmware import ARDUPILOT_ENV, PX4_ENV
from tests.fly.conftest import WORLD, actor_onnx, empty_world, goal_seeking_onnx  # noqa: F401 - fixtures
from tests.fly.real_autopilot import firmware


def test_goals_lie_on_the_circle_the_first_due_north_then_clockwise():
    goals = fe.circle_goals([10.0, -5.0, 5.0], 12, 65.0, 5.0)
    assert [b for b, _ in goals] == [30.0 * k for k in range(12)]
    assert goals[0][1] == pytest.approx([10.0, 60.0, 5.0])  # ENU: north is +y
    assert goals[3][1] == pytest.approx([75.0, -5.0, 5.0])  # 90 deg: east
    assert all(math.dist(g[:2], [10.0, -5.0]) == pytest.approx(65.0) for _, g in goals)


def test_the_summary_counts_reached_goals_with_a_wilson_interval():
    rows = [{"tag": f"goal-{k:03d}", "bearing_deg": k, "reached": k != 2, "collided": k == 2,
             "exit_name": "OK", "reason": "goal reached" if k != 2 else "collision: ..."} for k in range(4)]
    s = fe.summary(rows)
    assert (s["reached"], s["flights"], s["collisions"], s["exit_codes"]) == (3, 4, 1, {"OK": 4})
    assert 0 < s["sr_95"][0] < 0.75 < s["sr_95"][1] <= 1
    assert s["failures"] == [{"tag": "goal-002", "bearing_deg": 2, "reason": "collision: ..."}]


def test_a_vehicle_that_does_not_start_is_a_failed_flight_that_says_why(tmp_path):
    def start(run_dir, slot):
        raise RuntimeError(f"arducopter died on start (instance {slot})")

    (tmp_path / "goal-000.mcap").write_bytes(b"an earlier run's log")
    row = fe.fly_once(Path("models/pretrained.onnx"), WORLD, fe.Flight("goal-000", 0.0, [0.0, 65.0, 5.0]), start,
                      tmp_path, slot=11)
    assert (row["exit"], row["exit_name"], row["reached"], row["log"]) == (None, "VEHICLE_FAILED", False, None)
    assert row["reason"] == "the vehicle did not start: arducopter died on start (instance 11)"
    assert (tmp_path / "goal-000.fly.log").read_text() == row["reason"]
    assert not (tmp_path / "goal-000.mcap").exists()


@pytest.mark.parametrize("autopilot,env", [("px4", PX4_ENV), ("ardupilot", ARDUPILOT_ENV)])
def test_without_firmware_the_error_names_the_flag_and_the_variable(autopilot, env, monkeypatch, tmp_path, capsys):
    monkeypatch.delenv(env, raising=False)
    assert main(["pretrained", "--worlds", str(WORLD), "--out", str(tmp_path), "--through", autopilot]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and env in err and "--firmware" in err, err
    assert not list(tmp_path.iterdir())


def test_a_firmware_file_that_is_not_executable_is_refused(tmp_path, capsys):
    binary = tmp_path / "px4"
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o644)
    assert main(["pretrained", "--worlds", str(WORLD), "--out", str(tmp_path / "out"), "--through", "px4",
                 "--firmware", str(binary)]) == 2
    err = capsys.readouterr().err
    assert "not executable" in err and "--firmware" in err and PX4_ENV in err, err


@pytest.mark.parametrize("worlds,what", [("random:0-3", "world generator"), ("sim/worlds", "folder of worlds")])
def test_generator_worlds_and_folders_are_refused_for_firmware_flights(worlds, what, tmp_path, capsys):
    assert main(["pretrained", "--worlds", worlds, "--out", str(tmp_path), "--through", "px4", "--firmware",
                 "/bin/true"]) == 2
    err = capsys.readouterr().err
    assert what in err and "one world file" in err, err


def test_firmware_flags_without_a_firmware_mode_are_refused(tmp_path, capsys):
    assert main(["pretrained", "--worlds", str(WORLD), "--out", str(tmp_path), "--goals", "3"]) == 2
    assert "--goals" in capsys.readouterr().err


def test_px4_flight_to_a_goal_through_dprl_eval(actor_onnx, empty_world, tmp_path, capsys,  # noqa: F811
                                                monkeypatch):
    firmware(PX4_ENV)
    policy = goal_seeking_onnx(actor_onnx, 1.5, tmp_path / "seek.onnx")
    monkeypatch.chdir(tmp_path)  # a relative --out, somewhere else than the checkout dprl-fly runs in
    out = tmp_path / "out"
    code = main([str(policy), "--worlds", str(empty_world), "--out", "out", "--through", "px4", "--goals", "1",
                 "--radius", "8", "--jobs", "2", "--max-time", "30"])
    text = capsys.readouterr()
    flights = out / "seek-px4-flights"
    logs = {p.name: p.read_text()[-3000:] for p in flights.glob("*.log")} if flights.is_dir() else {}
    assert code == 0, (text.err[-3000:], logs)
    assert "one goal at a time" in text.err  # --jobs 2 is not used for PX4, and it says so
    report = json.loads((out / "seek-px4.json").read_text())
    assert (report["reached"], report["flights"], report["autopilot"], report["jobs"]) == (1, 1, "px4", 1), logs
    (row,) = report["per_flight"]
    assert row["bearing_deg"] == 0 and row["goal_enu"][:2] == pytest.approx([0.0, 8.0])
    assert (row["exit"], row["exit_name"], row["reached"]) == (0, "OK", True), (row, logs)
    assert row["reason"].startswith("goal reached") and row["min_obstacle_distance_m"] is None  # no obstacles
    assert 0 < row["flight_time_s"] < 60 and row["end_distance_to_goal_m"] < 3.0, row
    assert (out / row["log"]).is_file() and (out / row["log"]).parent == flights
    assert (flights / "goal-000.fly.log").is_file() and (flights / "goal-000.vehicle.log").is_file()
    assert not (flights / "goal-000-run").exists()  # the firmware's own files are not kept
    md = (out / "seek-px4.md").read_text()
    assert "1 / 1 goals reached" in md and "| 0 deg | 0 OK | yes |" in md and row["log"] in md
    assert "seek through real px4 firmware: 1 / 1 goals reached" in text.out
