"""benchmarks/transfer_report.py: each setting changes only what it names; the actor's contract stays as trained."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from dprl_flight.config import load_config
from dprl_flight.learn.presets import preset_overrides

_spec = importlib.util.spec_from_file_location("transfer_report",
                                               Path(__file__).resolve().parents[2] / "benchmarks" / "transfer_report.py")
transfer_report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(transfer_report)


@pytest.mark.parametrize("preset", ["fast", "fast-real"])
def test_the_settings_change_dynamics_camera_mount_and_sensor_only(preset):
    trained = load_config(None, preset_overrides(preset))
    cfgs = {k: transfer_report.setting_config(trained, k) for k in transfer_report.SETTINGS}
    for cfg in cfgs.values():
        # the actor's contract: image, state, action ranges and frame, observation; no randomisation anywhere
        assert (cfg.camera.width, cfg.camera.height, cfg.camera.hfov_deg, cfg.camera.max_range) == (50, 40, 120.0, 50.0)
        assert cfg.observation == trained.observation and cfg.episode == trained.episode
        assert all(getattr(cfg.dynamics, k) == getattr(trained.dynamics, k) for k in transfer_report.CONTRACT)
        assert not cfg.dynamics.randomized and cfg.camera.mount_pitch_range_deg == () and cfg.noise.stereo_fraction == 0
        assert cfg.noise.level_range == (1.0, 1.0) and cfg.camera.mount_pitch_deg == 0.0
    a, a_tilt, b, c = (cfgs[k] for k in ("a", "a+", "b", "c"))
    assert a.dynamics.backend == "light" and not a.dynamics.attitude_model and a.camera.mount == "level"
    assert a.dynamics.velocity_time_constant == 0.2  # the fitted light model, whatever the actor trained on
    assert a_tilt.dynamics.attitude_model and a_tilt.camera.mount == "body" and a_tilt.noise.model == "paper"
    assert b.dynamics.backend == "jsbsim" and b.camera.mount == "body" and b.noise.model == "paper"
    assert c.dynamics.backend == "jsbsim" and c.noise.model == "stereo" and c.camera.stereo_baseline == 0.075
    assert c.camera.disparity_sigma == 0.02 and c.camera.max_disparity == 23.75
    # the paper noise levels stay the trained ones
    assert a.noise.gaussian_sigma == trained.noise.gaussian_sigma and c.noise.state_sigma == trained.noise.state_sigma
