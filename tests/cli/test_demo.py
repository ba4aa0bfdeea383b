"""The demo's own logic (the demo itself is `make demo`, the README's main command)."""

from __future__ import annotations

from dprl_flight.cli.demo import smoke_trainer
from tests.learn.conftest import tiny_config


def test_a_demo_run_an_older_version_left_is_replaced_not_a_traceback(tmp_path, capsys):
    run = tmp_path / "smoke-run"
    old = smoke_trainer(tiny_config("dynamics.velocity_time_constant=0.3"), run)
    old.save_checkpoint()
    again = smoke_trainer(tiny_config("dynamics.velocity_time_constant=0.3"), run)  # a killed demo continues
    assert again.resumes == 1
    fresh = smoke_trainer(tiny_config(), run)  # the checkpoint's dynamics differ from this version's
    assert fresh.resumes == 0 and not (run / "checkpoint.pt").exists()
    assert "does not fit this config" in capsys.readouterr().out
