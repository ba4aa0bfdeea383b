"""The shipped real-camera model (models/d435-body.onnx) against recordings of a D435 and of a 60 deg camera made
through the RealSense SDK (tests/cameras/conftest.py): `dprl-camera check` passes the one and refuses the other, and
`dprl-fly --policy d435-body` resolves the name."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from dprl_flight.cameras.reproject import Intrinsics
from dprl_flight.policy.runtime import PolicyRuntime, policy_path

from .conftest import D435_SENSOR, record, render_z16

ROOT = Path(__file__).resolve().parents[2]

POSE = (0.0, 0.0, 2.0, 0.0)


def _check(path):
    return subprocess.run([sys.executable, "-m", "dprl_flight.cli.camera", "check", f"realsense-file:{path}",
                           "--policy", "d435-body"], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_the_shipped_d435_model_is_made_for_a_body_fixed_d435():
    cam = PolicyRuntime(policy_path("d435-body")).cfg.camera
    assert (cam.hfov_deg, cam.width, cam.height, cam.mount, cam.max_range) == (87.0, 64, 36, "body", 10.0)


@pytest.mark.parametrize("hfov, code, verdict", [(None, 0, "PASS: the camera satisfies"),
                                                 (60.0, 1, "FAIL: the camera does not satisfy")])
def test_dprl_camera_check_passes_a_d435_recording_and_refuses_a_60_degree_one(tmp_path, hfov, code, verdict):
    sensor = D435_SENSOR if hfov is None else dataclasses.replace(D435_SENSOR, hfov_deg=hfov)
    path = record(tmp_path / "cam.db3", [(i / 30.0, render_z16(POSE, sensor=sensor)) for i in range(15)],
                  Intrinsics.of_contract(sensor))
    r = _check(path)
    assert r.returncode == code, r.stdout + r.stderr
    assert verdict in r.stdout
    fov = next(line for line in r.stdout.splitlines() if line.startswith("field of view"))
    assert ("PASS" if code == 0 else "FAIL") in fov
