"""Fixtures for the flight-bridge tests: a random actor, free loopback UDP ports, dprl-sitl subprocesses.

Everything runs on 127.0.0.1. Each SITL is started with its own --max-time (a last-resort bound) and is stopped by
its pid in a finally block, whatever the test did to it (a test may have killed it already).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import pytest

ROOT = Path(__file__).resolve().parents[2]
WORLD = ROOT / "sim" / "worlds" / "paper_train.json"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def actor_onnx(tmp_path_factory) -> Path:
    """An untrained actor (outputs ~zero velocity: the vehicle hovers), exported once per session."""
    out = tmp_path_factory.mktemp("policy") / "actor.onnx"
    r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.export", "onnx", "--random", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and out.is_file(), f"export failed:\n{r.stdout}\n{r.stderr}"
    return out


@dataclass
class SitlProcess:
    port: int
    proc: subprocess.Popen
    log_path: Path
    _log: IO

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def mavlink(self) -> str:
        """The connection string for the bridge (the SITL listens with udpin)."""
        return f"udpout:127.0.0.1:{self.port}"

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        try:
            if self.proc.poll() is None:
                os.kill(self.proc.pid, signal.SIGTERM)
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.kill(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(timeout=5)
        finally:
            self._log.close()


def _start_sitl(tmp_path: Path, autopilot: str, speedup: float, max_time: float, world: Path | None,
                extra: tuple[str, ...]) -> SitlProcess:
    port = free_udp_port()
    log_path = tmp_path / f"sitl-{autopilot}-{port}.log"
    log = open(log_path, "w")
    args = [sys.executable, "-m", "dprl_flight.cli.sitl", "--mavlink", f"udpin:127.0.0.1:{port}",
            "--autopilot", autopilot, "--ekf-delay", "1", "--speedup", str(speedup), "--max-time", str(max_time)]
    if world is not None:
        args += ["--world", str(world)]
    proc = subprocess.Popen([*args, *extra], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    s = SitlProcess(port, proc, log_path, log)
    try:
        deadline = time.monotonic() + 30
        while "SITL sysid" not in s.output():  # its first line: printed once the UDP port is bound
            assert proc.poll() is None, f"dprl-sitl exited early:\n{s.output()}"
            assert time.monotonic() < deadline, f"dprl-sitl did not start:\n{s.output()}"
            time.sleep(0.05)
    except BaseException:
        s.stop()
        raise
    return s


@pytest.fixture
def sitl_factory(tmp_path):
    """start(autopilot="ardupilot", speedup=1.0, max_time=150, world=WORLD) -> SitlProcess; all stopped by pid."""
    started: list[SitlProcess] = []

    def start(autopilot: str = "ardupilot", speedup: float = 1.0, max_time: float = 150.0,
              world: Path | None = WORLD, extra: tuple[str, ...] = ()) -> SitlProcess:
        s = _start_sitl(tmp_path, autopilot, speedup, max_time, world, extra)
        started.append(s)
        return s

    try:
        yield start
    finally:
        for s in started:
            s.stop()


@pytest.fixture
def sitl(sitl_factory) -> SitlProcess:
    """An ArduCopter-like SITL at 2x speed on the paper world (port: .port, pid: .pid)."""
    return sitl_factory("ardupilot", speedup=2.0, max_time=90.0)
