"""Real autopilot firmware for the tests (dprl_flight.sitl.firmware), found through the environment.

The tests never depend on where the firmware lies: they take the binary from DPRL_ARDUPILOT_SITL (and optionally
DPRL_ARDUPILOT_DEFAULTS) or DPRL_PX4_SITL, and are reported as skipped ("not run: ...", with the reason) without it.
`.ci/run` sets the variables where its fixtures are present; docs/flying.md says how to build the binaries.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dprl_flight.sitl import firmware as fw


def firmware(env: str) -> Path:
    """The binary named by `env`, or skip the test saying why it did not run."""
    value = os.environ.get(env)
    if not value:
        pytest.skip(f"not run: {env} is not set (a real autopilot SITL binary; see docs/flying.md)")
    if not Path(value).is_file():
        pytest.skip(f"not run: {env}={value} is not a file")
    return Path(value)


def start_arducopter(run_dir: Path, instance: int, port: int) -> fw.FirmwareProcess:
    try:
        return fw.start_arducopter(firmware(fw.ARDUPILOT_ENV), run_dir, instance, port,
                                   os.environ.get(fw.ARDUPILOT_DEFAULTS_ENV) or None)
    except fw.FirmwareUnavailable as exc:
        pytest.skip(f"not run: {exc}")


def start_px4(run_dir: Path) -> fw.FirmwareProcess:
    try:
        return fw.start_px4(firmware(fw.PX4_ENV), run_dir)
    except fw.FirmwareUnavailable as exc:
        pytest.skip(f"not run: {exc}")
