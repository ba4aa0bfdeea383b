"""benchmarks/seed_diagnosis.py: the flight-direction figures on hand states, and a diagnosis of a checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.seed_diagnosis import PER_DIM, diagnose, flight_direction
from dprl_flight.learn.trainer import Trainer
from tests.learn.conftest import tiny_config


def _state(vx, vy, yaw_dev=0.0):
    s = np.zeros(8, np.float32)
    s[3], s[4], s[6] = vx / 3.0, vy / 3.0, yaw_dev
    return s


def test_flight_direction_on_hand_states():
    states = np.stack([_state(3, 0), _state(2, 2), _state(0, 3), _state(-3, 0.5), _state(-0.1, 0.1, yaw_dev=-1.0)])
    f = flight_direction(states, vxy_max=3.0, hfov_deg=120.0)
    # the last one is slower than 0.5 m/s: left out of the direction figures, kept in the yaw deviation
    assert f["outside_view"] == pytest.approx(2 / 4)  # sideways (90 deg) and backwards
    assert f["backwards"] == pytest.approx(1 / 4)
    assert f["yaw_deviation_deg"] == pytest.approx(90.0 / 5)
    assert flight_direction(states[:1], 3.0, 120.0) == {"outside_view": 0.0, "backwards": 0.0,
                                                          "yaw_deviation_deg": 0.0}


def test_an_untrained_actor_is_diagnosed_unsaturated(tmp_path):
    """A fresh actor's last layer is initialised small (networks.Actor), so nothing is saturated and |u| is small."""
    cfg = tiny_config("train.privileged=compact")
    Trainer(cfg, tmp_path / "run", progress=False).save_checkpoint()
    r = diagnose(tmp_path / "run", steps=20, batches=2, batch_size=32, seed=0)
    assert r["env_steps"] == 0
    assert np.isfinite(r["td_error"]) and np.isfinite(r["q"])
    for k in PER_DIM:
        assert len(r[k]) == 4, k
    assert r["saturated"] == [0.0] * 4
    assert max(r["pre_tanh_abs"]) < 0.1
    assert 0.0 <= r["outside_view"] <= 1.0 and 0.0 <= r["backwards"] <= r["outside_view"]
