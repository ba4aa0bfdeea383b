"""`dprl-sitl --live`: the SITL vehicle as it flies, on the flight log's channels (normally a live-only
FlightLogWriter feeding a dprl_flight.flightlog.live.LiveServer), so Foxglove shows the simulated vehicle itself,
with or without a bridge flying it.

    /world/obstacles   the world (with --world), once, stamped when the feed starts (latched by the server)
    /tf, /pose         world -> base_link at the vehicle's true position and yaw; timestamp from the SITL's
                       time_boot_ms (its simulated clock, as its telemetry stamps it)
    /trajectory        the path so far (the writer publishes it once per second of log time)
    /vehicle/state     position / velocity (ENU, NED), yaw, yaw rate, speed, mode, armed, landed, crashed, ...
    /events            the vehicle's state changes: "mode", "arming", "crash" (with the reason), "state" (landed,
                       ekf_ready, failsafe) and every STATUSTEXT it sends ("statustext")

`LiveFeed.step()` runs in the vehicle's own thread (SitlVehicle.advance calls it) and publishes at `rate_hz` of
simulated time (20 Hz: a fifth of the default physics rate), so its cost is a few writer calls every few steps;
log times are the host's clock (what Foxglove plays by). The writer hands the bytes to the server, which never
blocks on a client. A failure of the feed is reported once and the feed turns itself off: it never stops the
vehicle.
"""

from __future__ import annotations

import math
import time
from typing import Callable

__all__ = ["LiveFeed", "DEFAULT_RATE_HZ"]

DEFAULT_RATE_HZ = 20.0
_EVENT_KINDS = {"mode": "mode", "armed": "arming", "crashed": "crash"}


class LiveFeed:
    """Publishes one SitlVehicle to `writer` (a FlightLogWriter) at `rate_hz` of simulated time. Attach it with
    `vehicle.live = LiveFeed(vehicle, writer)`; `clock` gives the log time in int ns (default: time.time_ns)."""

    def __init__(self, vehicle, writer, rate_hz: float = DEFAULT_RATE_HZ,
                 clock: Callable[[], int] = time.time_ns) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.vehicle, self.writer, self.clock = vehicle, writer, clock
        self.period = 1.0 / float(rate_hz)
        self.published = 0
        self.enabled = True
        self._next = vehicle.time
        self._guard(self._start)

    def _guard(self, fn, *args) -> None:
        if not self.enabled:
            return
        try:
            fn(*args)
        except Exception as exc:  # the vehicle keeps flying without its live view
            self.enabled = False
            self.vehicle.log(f"live view stopped: {type(exc).__name__}: {exc}")

    def _start(self) -> None:
        if self.vehicle.world is not None:  # at the start, not at log time 0 (Foxglove's timeline starts there)
            self.writer.obstacles(self.clock(), self.vehicle.world)
        self._publish()

    # ------------------------------------------------------------------ what SitlVehicle calls
    def step(self) -> None:
        """After each simulation step: publish the pose and state when `period` of simulated time has passed."""
        now = self.vehicle.time
        if not self.enabled or now + 1e-9 < self._next:
            return
        self._next += self.period
        if self._next <= now:  # stepped by more than a period: no burst of catch-up messages
            self._next = now + self.period
        self._guard(self._publish)

    def state_changed(self, key: str, old, new) -> None:
        if key == "crashed" and new:  # crash() has said it, with the reason
            return
        kind = _EVENT_KINDS.get(key, "state")
        text = (f"mode {new}" if key == "mode" else ("armed" if new else "disarmed") if key == "armed"
                else f"{key} {old} -> {new}")
        self._guard(self._event, kind, text, {"field": key, "old": old, "new": new})

    def statustext(self, severity: int, text: str) -> None:
        self._guard(self._event, "statustext", f"vehicle: {text}", {"severity": int(severity)})

    def crash(self, reason: str, detail: str) -> None:
        self._guard(self._event, "crash", f"crash: {reason}", {"detail": detail})

    # ------------------------------------------------------------------ publishing
    def _event(self, kind: str, text: str, data: dict) -> None:
        v = self.vehicle
        self.writer.event(self.clock(), kind, text, sim_time=round(v.time, 4), mode=v.state.mode, **data)

    def _publish(self) -> None:
        v, t = self.vehicle, self.clock()
        boot_ms = int(v.time * 1000) & 0xFFFFFFFF  # as the SITL's telemetry stamps it
        p, vel = v.position, v.velocity
        self.writer.pose(t, p, v.yaw, time_boot_ms=boot_ms)
        s = v.state
        self.writer.vehicle_state(t, {
            "position_enu": p.tolist(), "velocity_enu": vel.tolist(), "yaw": v.yaw, "yaw_rate": v.yaw_rate,
            "speed": math.sqrt(float(vel @ vel)), "height": float(p[2] - v.home[2]), "mode": s.mode,
            "armed": s.armed, "landed": s.landed, "crashed": s.crashed, "ekf_ready": s.ekf_ready,
            "failsafe": s.failsafe, "control": v.control, "sim_time": round(v.time, 4), "time_boot_ms": boot_ms})
        self.published += 1
