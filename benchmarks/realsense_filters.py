"""The RealSense SDK's post-processing filters against the policy's training sensor model: which to turn on by default
(config.RealSenseConfig).

A known scene (poles on the ground, 2-10 m) is flown through at the policy's top speed (3 m/s forward, 0.3 rad/s
yaw) for 30 frames at 30 fps. Each frame is rendered at a D435's 848 x 480 (87 deg, the realsense_d435 preset) and
passed through the training stereo model (noise.model = "stereo": disparity noise, the disparity step, the minimum
range, occlusion bands, 1 % random holes; docs/depth_sensors.md) to get what the camera would send: z16 millimetres,
0 = no data. The frames are recorded with the SDK (a software_device and rs.recorder, as tests/cameras do) and played
back through `--depth realsense-file:`'s own source (RealSenseFileDepth) with each candidate filter setting, into
the contract camera (100 x 80). Against the clean render of the contract camera at the same pose, over frames 10-29
(the temporal filter warmed up):

- fill: the share of pixels with a surface in range that are delivered with data;
- mae_u8: the mean |policy input - clean input| (uint8 steps) over all pixels (holes included, as far);
- mae_u8_filled: the same over the filled surface pixels only (the noise);
- phantom: the share of all pixels delivered nearer than the truth by more than max(0.3 m, 10 %) (an obstacle that
  is not there: hole filling's and smoothing's failure);
- hidden: the share of surface pixels delivered (with data) further than the truth by as much (an obstacle moved
  away: the temporal filter's lag when moving);
- ms: the source's time per frame on this machine (decode, filters, reprojection).

The same figures of the training sensor model itself (the stereo model applied at the contract's 100 x 80, as in
training) are the reference: the policy is trained on that noise and those holes.

    .venv/bin/python benchmarks/realsense_filters.py > docs/results/cameras/realsense_filters.json
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dprl_flight.cameras.realsense import RealSenseFileDepth  # noqa: E402
from dprl_flight.cameras.reproject import Intrinsics  # noqa: E402
from dprl_flight.config import CAMERA_PRESETS, NoiseConfig, RealSenseConfig, to_dict  # noqa: E402
from dprl_flight.observation import encode_depth  # noqa: E402
from dprl_flight.sim.camera import render_depth  # noqa: E402
from dprl_flight.sim.noise import NoiseModel  # noqa: E402
from dprl_flight.sim.world import World  # noqa: E402
from tests.cameras.conftest import record  # noqa: E402

CONTRACT = CAMERA_PRESETS["realsense_d435"]  # 100 x 80, 87 deg, 10 m
SENSOR = dataclasses.replace(CONTRACT, width=848, height=480, capture_width=848, capture_height=480)
WORLD = World(name="poles", cylinders=np.array([[3.0, 1.2, 0.15, 6.0], [4.5, -1.0, 0.3, 3.0], [6.0, 0.4, 0.5, 8.0],
                                                [7.5, 2.5, 0.2, 8.0], [8.5, -2.5, 1.0, 12.0], [10.5, 0.5, 1.5, 12.0]]),
              bounds=(-50.0, 50.0, -50.0, 50.0), start=(0.0, 0.0, 1.5))
FPS, FRAMES, WARM = 30, 30, 10
POSES = [(3.0 * n / FPS, 0.0, 1.5, 0.3 * n / FPS - 0.15) for n in range(FRAMES)]

SETTINGS = {
    "none": RealSenseConfig(),
    "threshold 0.1-16 m": RealSenseConfig(threshold=True),
    "decimation 2": RealSenseConfig(decimation=True),
    "spatial (a 0.5, d 20, x2)": RealSenseConfig(spatial=True),
    "temporal (a 0.4, d 20, p 3)": RealSenseConfig(temporal=True),
    "spatial + temporal": RealSenseConfig(spatial=True, temporal=True),
    "hole filling (farthest)": RealSenseConfig(hole_filling=True),
    "hole filling (nearest)": RealSenseConfig(hole_filling=True, hole_filling_mode="nearest_from_around"),
    "Intel's chain (decimation 2, spatial, temporal, hole filling)": RealSenseConfig(
        decimation=True, spatial=True, temporal=True, hole_filling=True),
}


def stereo(depth: np.ndarray, cam, seed: int) -> np.ndarray:
    """The training stereo model: metres as the camera reports them (0 = no data)."""
    model = NoiseModel(NoiseConfig(model="stereo"), 1, [seed], camera=cam)
    clean = np.empty((1, *depth.shape), np.uint8)
    noisy = np.empty_like(clean)
    metres = np.empty((1, *depth.shape), np.float32)
    model.apply_depth(depth[None].astype(np.float32), cam.max_range, clean, noisy, noisy_m=metres)
    return metres[0]


def figures(delivered: list[np.ndarray], truth: list[np.ndarray]) -> dict:
    r = CONTRACT.max_range
    fill, mae, mae_f, phantom, hidden = [], [], [], [], []
    for d, c in zip(delivered, truth):
        d = np.where((d > 0) & np.isfinite(d), np.minimum(d, r), r).astype(np.float32)  # the no-data rule
        surface = c < r
        has = d < r
        tol = np.maximum(0.3, 0.1 * c)
        ed, ec = encode_depth(d, r).astype(int), encode_depth(c, r).astype(int)
        fill.append((has & surface).sum() / max(1, surface.sum()))
        mae.append(np.abs(ed - ec).mean())
        mae_f.append(np.abs(ed - ec)[has & surface].mean())
        phantom.append((d < c - tol).mean())
        hidden.append((has & surface & (d > c + tol)).sum() / max(1, surface.sum()))
    return {"fill": round(float(np.mean(fill)), 4), "mae_u8": round(float(np.mean(mae)), 3),
            "mae_u8_filled": round(float(np.mean(mae_f)), 3), "phantom": round(float(np.mean(phantom)), 5),
            "hidden": round(float(np.mean(hidden)), 5)}


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except Exception:  # noqa: BLE001
        return platform.processor() or platform.machine()


def main() -> None:
    t_start = time.monotonic()
    truth = [render_depth(WORLD, p, CONTRACT) for p in POSES]
    sensor_m = [stereo(render_depth(WORLD, p, SENSOR), SENSOR, seed=n) for n, p in enumerate(POSES)]
    z16 = [np.clip(np.rint(m * 1000.0), 0, 65535).astype(np.uint16) for m in sensor_m]
    trained = [stereo(render_depth(WORLD, p, CONTRACT), CONTRACT, seed=100 + n) for n, p in enumerate(POSES)]
    out = {"cpu": cpu_name(), "cpus": os.cpu_count(),
           "scene": f"{len(WORLD.cylinders)} poles 3-10.5 m ahead, {FRAMES} frames at {FPS} fps, 3 m/s forward and "
                    f"0.3 rad/s yaw; D435 848x480 87 deg through the training stereo model -> z16; contract "
                    f"{CONTRACT.width}x{CONTRACT.height} {CONTRACT.hfov_deg:g} deg, {CONTRACT.max_range:g} m; "
                    f"figures over frames {WARM}-{FRAMES - 1}",
           "training_sensor_model": figures(trained[WARM:], truth[WARM:]), "settings": {}}
    with tempfile.TemporaryDirectory() as tmp:
        path = record(Path(tmp) / "stereo.db3", [(n / FPS, z) for n, z in enumerate(z16)],
                      Intrinsics.of_contract(SENSOR), fps=FPS)
        for name, cfg in SETTINGS.items():
            src = RealSenseFileDepth(path, CONTRACT, pace="fast", config=cfg)
            delivered, t0 = [], time.perf_counter()
            try:
                for _ in range(FRAMES):
                    delivered.append(src.latest(None).depth_m.copy())
            finally:
                src.close()
            ms = (time.perf_counter() - t0) * 1000 / FRAMES
            out["settings"][name] = {**figures(delivered[WARM:], truth[WARM:]), "ms": round(ms, 2)}
    filters = ("threshold", "decimation", "spatial", "temporal", "hole_filling")
    out["defaults"] = {k: v for k, v in to_dict(RealSenseConfig()).items() if k in filters}
    out["seconds"] = round(time.monotonic() - t_start, 1)
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
