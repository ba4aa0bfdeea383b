"""The reprojection into the contract camera against the simulator's own render of the contract camera (an
independent path: ray casting at the contract's pixel centres, not index arithmetic)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dprl_flight.cameras.reproject import CameraMismatch, Intrinsics, Reprojector
from dprl_flight.config import CAMERA_PRESETS, CameraConfig
from dprl_flight.observation import encode_depth
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import World

WORLD = World(name="poles", cylinders=np.array([[6.0, 1.0, 0.4, 8.0], [9.0, -2.5, 1.0, 3.0], [14.0, 3.0, 2.0, 12.0]]),
              bounds=(-50.0, 50.0, -50.0, 50.0), start=(0.0, 0.0, 2.0))
POSE = (0.0, 0.0, 2.0, 0.1)


def sensor(cam: CameraConfig, width: int, height: int) -> tuple[CameraConfig, Intrinsics]:
    """A sensor camera of `cam`'s field of view at width x height (square pixels), and its intrinsics."""
    big = dataclasses.replace(cam, width=width, height=height, capture_width=width, capture_height=height)
    return big, Intrinsics.of_contract(big)


def test_a_wider_sharper_camera_reprojects_to_the_contract_render():
    contract = dataclasses.replace(CAMERA_PRESETS["realsense_d435"], width=64, height=36, hfov_deg=80.0,
                                   capture_width=848, capture_height=477)
    wide = dataclasses.replace(contract, hfov_deg=87.0)
    big, intr = sensor(wide, 848, 480)
    frame = render_depth(WORLD, POSE, big)
    got = Reprojector(intr, contract)(frame)
    want = render_depth(WORLD, POSE, contract)
    assert got.shape == want.shape == (36, 64)
    # each contract ray lands within half a source pixel of a source pixel centre: equal but at silhouette edges
    same = np.abs(encode_depth(got, contract.max_range).astype(int) - encode_depth(want, contract.max_range)) <= 1
    assert same.mean() > 0.97, same.mean()


def test_the_same_camera_reprojects_to_itself():
    cam = CameraConfig()
    intr = Intrinsics.of_contract(cam)
    frame = render_depth(WORLD, POSE, cam)
    np.testing.assert_array_equal(Reprojector(intr, cam)(frame), frame)


def test_an_off_centre_principal_point_is_followed():
    cam = CameraConfig(width=40, height=30, hfov_deg=60.0, capture_width=40, capture_height=30)
    base = Intrinsics.of_contract(dataclasses.replace(cam, width=400, height=300))
    shifted = dataclasses.replace(base, width=420, cx=base.cx + 20)  # 20 more columns on the left
    frame = np.arange(300 * 420, dtype=np.float32).reshape(300, 420)
    got = Reprojector(shifted, cam)(frame)
    ref = Reprojector(base, cam)(frame[:, 20:])
    np.testing.assert_array_equal(got, ref)


def test_a_narrower_camera_is_refused_naming_both():
    cam = CameraConfig()  # 120 deg
    _, d435 = sensor(CAMERA_PRESETS["realsense_d435"], 848, 480)
    with pytest.raises(CameraMismatch, match=r"87\.\d x .* does not cover .*120\.0 x"):
        Reprojector(d435, cam)
