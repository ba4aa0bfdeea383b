"""Real autopilot firmware in SITL as a child process on loopback: ArduCopter (its own EKF3, GUIDED mode, land
detector and built-in multicopter physics) and PX4 with its SIH quadrotor (no external simulator).

For the tests (tests/fly/test_real_autopilots.py) and for flying many goals through real firmware
(benchmarks/sitl_flights.py --firmware). Nothing here downloads or builds firmware: give the binary.

    ArduCopter: `./waf configure --board sitl && ./waf copter` in an ArduPilot checkout builds
                build/sitl/bin/arducopter; its defaults file is Tools/autotest/default_params/copter.parm
    PX4:        `make px4_sitl_default` in a PX4-Autopilot checkout builds build/px4_sitl_default/bin/px4, with its
                px4-* command links beside it and the ROMFS in build/px4_sitl_default/etc

Each process runs in a session of its own and `FirmwareProcess.stop()` ends its whole process group.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

ARDUPILOT_ENV, ARDUPILOT_DEFAULTS_ENV, PX4_ENV = "DPRL_ARDUPILOT_SITL", "DPRL_ARDUPILOT_DEFAULTS", "DPRL_PX4_SITL"
ARDUPILOT_HOME = "-35.363261,149.165230,584,0"  # ArduPilot's CMAC test field, its SITL's usual home
PX4_OFFBOARD_URL = "udpin:127.0.0.1:14540"  # PX4 SITL's offboard link sends from 14580 to 14540
PX4_GCS_URL = "udpin:127.0.0.1:14550"  # ... and its GCS link from 18570 to 14550


class FirmwareUnavailable(RuntimeError):
    """The firmware (or a file it needs) is not there: says which and where."""


def arducopter_gcs_port(instance: int) -> int:
    """The TCP port of SERIAL1 (SITL's default tcp:2) of ArduCopter instance `instance`: a second MAVLink link."""
    return 5760 + 10 * instance + 2


@dataclass
class FirmwareProcess:
    """One autopilot process: `mavlink` is the connection string for the bridge; `stop()` by process group."""

    name: str
    proc: subprocess.Popen
    log_path: Path
    mavlink: str
    _log: object = field(repr=False, default=None)

    def output(self, tail: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-tail:]
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        try:
            group = self.proc.pid  # start_new_session: the process leads its own group
            for sig, wait_s in ((signal.SIGTERM, 10), (signal.SIGKILL, 5)):
                try:
                    os.killpg(group, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(timeout=wait_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
            try:  # anything the leader left behind in its group
                os.killpg(group, signal.SIGKILL)
            except ProcessLookupError:
                pass
        finally:
            if self._log is not None:
                self._log.close()


def _executable(binary: Path, run_dir: Path) -> Path:
    """The binary, or a copy of it in `run_dir` with its run bit set (a copied build may have lost it)."""
    if os.access(binary, os.X_OK):
        return binary
    copy = run_dir / binary.name
    shutil.copy(binary, copy)
    copy.chmod(0o755)
    return copy


def _spawn(name: str, args: list[str], run_dir: Path, mavlink: str, env: dict | None = None) -> FirmwareProcess:
    log_path = run_dir / f"{name}.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(args, cwd=run_dir, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, env={**os.environ, **(env or {})})
    return FirmwareProcess(name, proc, log_path, mavlink, log)


def _check_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FirmwareUnavailable(f"{what}: {path} is not a file")
    return path


def start_arducopter(binary: Path, run_dir: Path, instance: int, port: int,
                     defaults: Path | None = None) -> FirmwareProcess:
    """ArduCopter SITL instance `instance` (its ports shift by 10 per instance, so several run side by side), quad
    "+", parameters wiped, MAVLink on SERIAL0 sent to 127.0.0.1:`port` (the bridge listens there: udpin)."""
    binary = _check_file(Path(binary), "ArduCopter SITL binary")
    defaults = _check_file(Path(defaults) if defaults else binary.with_name("copter.parm"), "ArduCopter defaults file")
    run_dir.mkdir(parents=True, exist_ok=True)
    args = [str(_executable(binary, run_dir)), "-I", str(instance), "--model", "+", "--speedup", "1",
            "--defaults", str(defaults), "--home", ARDUPILOT_HOME, "--serial0", f"udpclient:127.0.0.1:{port}", "-w"]
    p = _spawn(f"arducopter-I{instance}", args, run_dir, f"udpin:127.0.0.1:{port}")
    time.sleep(1.0)
    if not p.alive():
        p.stop()
        raise RuntimeError(f"arducopter died on start:\n{p.output()}")
    return p


def start_px4(binary: Path, run_dir: Path, boot_timeout: float = 15.0) -> FirmwareProcess:
    """PX4 SITL with its SIH quadrotor (airframe 10040) in a fresh rootfs under `run_dir`; the bridge connects to
    PX4_OFFBOARD_URL. One at a time: its ports are fixed."""
    binary = _check_file(Path(binary), "PX4 SITL binary")
    etc = binary.parent.parent / "etc"
    if not etc.is_dir():
        raise FirmwareUnavailable(f"PX4 ROMFS: no etc folder at {etc} (beside {binary.parent})")
    run_dir.mkdir(parents=True, exist_ok=True)
    exe = binary
    if not os.access(binary.parent / "px4-param", os.X_OK) or not os.access(binary, os.X_OK):
        # the PX4 shell runs its modules through px4-<name> links beside the binary; a copy of the build may have
        # turned them into plain files: rebuild them from the list
        listing = binary.parent.parent / "px4-commands.txt"
        if not listing.is_file():
            raise FirmwareUnavailable(f"PX4: the px4-* command links beside {binary} are missing")
        bin_dir = run_dir / "bin"
        shutil.rmtree(bin_dir, ignore_errors=True)
        bin_dir.mkdir()
        exe = bin_dir / "px4"
        shutil.copy(binary, exe)
        exe.chmod(0o755)
        for command in listing.read_text().split():
            (bin_dir / command).symlink_to("px4")
        if (binary.parent / "px4-alias.sh").is_file():
            shutil.copy(binary.parent / "px4-alias.sh", bin_dir)
    rootfs = run_dir / "rootfs"
    shutil.rmtree(rootfs, ignore_errors=True)
    rootfs.mkdir()
    env = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
    p = _spawn("px4", [str(exe), "-d", "-w", str(rootfs), str(etc)], run_dir, PX4_OFFBOARD_URL, env)
    end = time.monotonic() + boot_timeout
    while time.monotonic() < end and p.alive() and "Startup script returned successfully" not in p.output(100_000):
        time.sleep(0.2)
    if not p.alive():
        p.stop()
        raise RuntimeError(f"px4 died on start:\n{p.output()}")
    return p
