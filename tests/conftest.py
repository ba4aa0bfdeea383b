"""Suite-wide scheduling for pytest-xdist (`make test` runs two workers).

Real-time flights (a SITL process and a bridge ticking at wall-clock rates), live viewers and the Ray clusters are
xdist groups: the tests of a group run one after another on one worker, never two of them at once, so that their
timing assertions see the load they were written for. Two groups: the flights against real autopilot firmware
(`firmware`: about 5 minutes when its binaries are there) and the rest (`wall-clock`); each may share the machine
with one test of the other worker (a CPU-bound one, or a flight of the other group), as the flights were written for,
and the CPU-bound tests (training, rendering, export) fill both workers around them. Without xdist (a plain `pytest`)
the markers have no effect."""

from __future__ import annotations

from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
# folders, files or file::test names under tests/
FIRMWARE = ("fly/test_real_autopilots.py", "eval/test_firmware_eval.py")
WALL_CLOCK = ("fly/", "sitl/", "flightlog/test_live.py", "flightlog/test_serve.py", "flightlog/test_foxglove_compat.py",
              "eval/test_eval_live.py", "learn/test_ray_cluster.py", "learn/test_collectors.py::test_ray_collector")


def _matches(item: pytest.Item, paths: tuple[str, ...]) -> bool:
    rel = Path(item.fspath).resolve().relative_to(TESTS).as_posix() + "::" + item.name
    return any(rel.startswith(p if p.endswith("/") or "::" in p else p + "::") for p in paths)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _matches(item, FIRMWARE):
            item.add_marker(pytest.mark.xdist_group("firmware"))
        elif _matches(item, WALL_CLOCK):
            item.add_marker(pytest.mark.xdist_group("wall-clock"))
