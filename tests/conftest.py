"""Suite-wide scheduling for pytest-xdist (`make test` runs two workers).

Real-time flights (a SITL process and a bridge ticking at wall-clock rates), live viewers and the Ray clusters are one
xdist group: they run one after another on one worker, never two at once, so that their timing assertions see the
load they were written for, while the CPU-bound tests (training, rendering, export) run on the other worker in the
time the flights spend waiting. Without xdist (a plain `pytest`) the marker has no effect."""

from __future__ import annotations

from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
# folders, files or file::test names under tests/
WALL_CLOCK = ("fly/", "sitl/", "flightlog/test_live.py", "flightlog/test_serve.py", "flightlog/test_foxglove_compat.py",
              "eval/test_eval_live.py", "eval/test_firmware_eval.py", "learn/test_ray_cluster.py",
              "learn/test_collectors.py::test_ray_collector")


def _wall_clock(item: pytest.Item) -> bool:
    rel = Path(item.fspath).resolve().relative_to(TESTS).as_posix() + "::" + item.name
    return any(rel.startswith(p if p.endswith("/") or "::" in p else p + "::") for p in WALL_CLOCK)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _wall_clock(item):
            item.add_marker(pytest.mark.xdist_group("wall-clock"))
