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


# ------------------------------------------------------------------------ link fault tests (test_link*.py)

FORWARD_SPEED = 1.5  # m/s, the scripted policy's forward command


def constant_action_onnx(actor_onnx: Path, action, out: Path) -> Path:
    """The random actor with its output replaced by the constant `action` (the policy's own frame), contract and
    inputs unchanged."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load(actor_onnx)
    g = model.graph
    (producer,) = [n for n in g.node if "action" in n.output]
    producer.output[list(producer.output).index("action")] = "action_policy"
    g.initializer.append(helper.make_tensor("action_const", TensorProto.FLOAT, [1, 4], [float(a) for a in action]))
    g.initializer.append(helper.make_tensor("action_zero", TensorProto.FLOAT, [], [0.0]))
    g.node.append(helper.make_node("Mul", ["action_policy", "action_zero"], ["action_zeroed"]))
    g.node.append(helper.make_node("Add", ["action_zeroed", "action_const"], ["action"]))
    onnx.checker.check_model(model)
    onnx.save(model, out)
    return out


def goal_seeking_onnx(actor_onnx: Path, speed: float, out: Path) -> Path:
    """The random actor with its output replaced by `speed` m/s horizontally towards the goal (the state's goal_dx,
    goal_dy: the heading frame, equal goal scales), level, no yaw rate: unlike a constant command it still reaches
    the goal when the vehicle's heading drifts (PX4's SIH, a loaded machine)."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load(actor_onnx)
    g = model.graph
    (producer,) = [n for n in g.node if "action" in n.output]
    producer.output[list(producer.output).index("action")] = "action_policy"
    ints = lambda name, v: helper.make_tensor(name, TensorProto.INT64, [len(v)], v)  # noqa: E731
    g.initializer.extend([ints("gs_0", [0]), ints("gs_2", [2]), ints("gs_4", [4]), ints("gs_axis", [1]),
                          helper.make_tensor("gs_eps", TensorProto.FLOAT, [], [1e-6]),
                          helper.make_tensor("gs_speed", TensorProto.FLOAT, [], [float(speed)]),
                          helper.make_tensor("gs_zero", TensorProto.FLOAT, [], [0.0])])
    g.node.extend([
        helper.make_node("Slice", ["state", "gs_0", "gs_2", "gs_axis"], ["gs_goal"]),  # (N, 2) goal_dx, goal_dy
        helper.make_node("ReduceL2", ["gs_goal"], ["gs_norm"], axes=[1], keepdims=1),
        helper.make_node("Max", ["gs_norm", "gs_eps"], ["gs_norm_safe"]),
        helper.make_node("Div", ["gs_goal", "gs_norm_safe"], ["gs_dir"]),
        helper.make_node("Mul", ["gs_dir", "gs_speed"], ["gs_vxy"]),
        helper.make_node("Slice", ["state", "gs_2", "gs_4", "gs_axis"], ["gs_rest"]),
        helper.make_node("Mul", ["gs_rest", "gs_zero"], ["gs_still"]),  # vz, yaw rate 0
        helper.make_node("Concat", ["gs_vxy", "gs_still"], ["gs_action"], axis=1),
        helper.make_node("Mul", ["action_policy", "gs_zero"], ["action_zeroed"]),
        helper.make_node("Add", ["action_zeroed", "gs_action"], ["action"]),
    ])
    onnx.checker.check_model(model)
    onnx.save(model, out)
    return out


@pytest.fixture(scope="session")
def toward_goal_onnx(actor_onnx, tmp_path_factory) -> Path:
    """FORWARD_SPEED towards the goal, whatever the heading (goal_seeking_onnx)."""
    return goal_seeking_onnx(actor_onnx, FORWARD_SPEED, tmp_path_factory.mktemp("policy") / "goal_seeking.onnx")


@pytest.fixture(scope="session")
def forward_onnx(actor_onnx, tmp_path_factory) -> Path:
    """[FORWARD_SPEED, 0, 0, 0] (heading frame: straight ahead, level, no yaw): after ALIGN it flies to a goal in
    front of it."""
    return constant_action_onnx(actor_onnx, [FORWARD_SPEED, 0, 0, 0],
                                tmp_path_factory.mktemp("policy") / "forward.onnx")


@pytest.fixture(scope="session")
def dive_onnx(actor_onnx, tmp_path_factory) -> Path:
    """[0, 0, -2, 0]: full descent, what the shipped policy commanded when it flew a real ArduCopter into the
    ground."""
    return constant_action_onnx(actor_onnx, [0, 0, -2, 0], tmp_path_factory.mktemp("policy") / "dive.onnx")


@pytest.fixture(scope="session")
def empty_world(tmp_path_factory) -> Path:
    """paper_train.json's bounds and start without its obstacles (a fault test's flight cannot crash)."""
    import json

    data = json.loads(WORLD.read_text())
    data.update(name="empty", cylinders=[])
    out = tmp_path_factory.mktemp("world") / "empty.json"
    out.write_text(json.dumps(data))
    return out


class UdpProxy:
    """A UDP relay between dprl-fly (which sends to `port`) and a dprl-sitl listening on `sitl_port`, in a thread.

    `to_sitl(data)` / `to_bridge(data)` return the datagrams to forward in place of `data` (default: [data]);
    `inject_bridge(data)` / `inject_sitl(data)` send extra datagrams from the proxy's own sockets (the bridge sees
    them coming from the autopilot's address). Counts what passed in `forwarded`. Stopped by stop() (joins)."""

    def __init__(self, sitl_port: int):
        import threading

        self.sitl_addr = ("127.0.0.1", sitl_port)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.bridge_addr = None
        self.to_sitl = lambda data: [data]
        self.to_bridge = lambda data: [data]
        self.forwarded = {"to_sitl": 0, "to_bridge": 0}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def mavlink(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def inject_bridge(self, data: bytes) -> None:
        if self.bridge_addr is not None:
            with self._lock:
                self.front.sendto(data, self.bridge_addr)

    def inject_sitl(self, data: bytes) -> None:
        with self._lock:
            self.back.sendto(data, self.sitl_addr)

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.front:
                    self.bridge_addr = addr
                    out, dest, key = self.to_sitl(data), self.sitl_addr, "to_sitl"
                else:
                    if self.bridge_addr is None:
                        continue
                    out, dest, key = self.to_bridge(data), self.bridge_addr, "to_bridge"
                with self._lock:
                    for d in out:
                        try:
                            (self.back if key == "to_sitl" else self.front).sendto(d, dest)
                            self.forwarded[key] += 1
                        except OSError:
                            pass

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.front.close()
        self.back.close()


@pytest.fixture
def udp_proxy():
    """make(sitl_port) -> UdpProxy; every proxy is stopped at the end."""
    proxies: list[UdpProxy] = []

    def make(sitl_port: int) -> UdpProxy:
        p = UdpProxy(sitl_port)
        proxies.append(p)
        return p

    try:
        yield make
    finally:
        for p in proxies:
            p.stop()


class FlyProcess:
    """`python -m dprl_flight.cli.fly` as a subprocess, stdout+stderr to a file; stopped by its pid."""

    def __init__(self, tmp_path: Path, args: list[str]):
        self.out_path = tmp_path / f"fly-{time.monotonic_ns()}.log"
        self._out = open(self.out_path, "w")
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "dprl_flight.cli.fly", *args], cwd=ROOT,
                                     stdout=self._out, stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def output(self) -> str:
        self._out.flush()
        return self.out_path.read_text(errors="replace")

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.output():
                return True
            if self.proc.poll() is not None:
                return text in self.output()
            time.sleep(0.02)
        return False

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self.elapsed = time.monotonic() - self.t0

    def stop(self) -> None:
        try:
            if self.proc.poll() is None:
                os.kill(self.proc.pid, signal.SIGTERM)
                try:
                    self.proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.kill(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(timeout=5)
        finally:
            self._out.close()


@pytest.fixture
def fly_factory(tmp_path):
    """start(args) -> FlyProcess (a dprl-fly CLI subprocess); all stopped by pid at the end."""
    started: list[FlyProcess] = []

    def start(args: list[str]) -> FlyProcess:
        f = FlyProcess(tmp_path, [str(a) for a in args])
        started.append(f)
        return f

    try:
        yield start
    finally:
        for f in started:
            f.stop()
