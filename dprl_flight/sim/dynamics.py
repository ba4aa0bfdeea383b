"""Light multirotor model: the autopilot's velocity / yaw-rate loop as a first-order lag under acceleration limits.

Per drone the state is position (3), velocity (3), yaw and yaw rate, in the world frame (z up). A command is
[vx, vy, vz, yaw_rate]; in the `heading` action frame its velocity is rotated to the world by the yaw at the start
of the action (as PX4 and ArduPilot do with a BODY_NED velocity setpoint when it arrives) and then held.
Within one action of `dt` seconds the model integrates `substeps` semi-implicit Euler steps of

    a_xy = clip_norm((v_xy_cmd - v_xy) / tau_v, a_max),    a_z = clip((vz_cmd - vz) / tau_z, +-a_z_max),
    yaw_acc = clip((r_cmd - r) / tau_r, +-yaw_acc_max)

A command acts `latency` seconds (the link's) after its action starts, and `velocity_delay` more seconds later on the
velocity axes (the dead time of a multirotor's velocity loop, which must tilt before it accelerates; the yaw rate
has none); until then the commands before it stay in force (delays may exceed one action). With
`attitude_model` roll and pitch follow, with a first-order lag, the tilt whose thrust gives that acceleration.
Parameters: DynamicsConfig; their defaults are fitted to the JSBSim F450 (benchmarks/fit_light_to_jsbsim.py,
docs/dynamics.md). Domain randomisation redraws them per drone and episode (`randomize`).

The backend seam: every vehicle model is a `DynamicsBackend` (reset a batch, step a batch of commands over one
action, read position, velocity, attitude, body rates and ground contact), chosen by `dynamics.backend` through
`BACKENDS` and built with `make_dynamics`. `MultirotorModel` is the `light` backend; the JSBSim F450 is in
dprl_flight/sim/jsbsim_backend.py. Adding a backend is one module plus one entry in `BACKENDS`.
"""

from __future__ import annotations

import dataclasses
import importlib
import math

import numba as nb
import numpy as np

from dprl_flight.config import DynamicsConfig

G = 9.80665  # m/s^2


@nb.njit(cache=True)
def _in_force(history, n, delay, k, substeps):
    """Row of `history` (N, H, 4; row j: the command issued j actions ago) in force at substep k of this action
    when commands take `delay` substeps to act: the latest one issued at or before k - delay."""
    if delay <= k:
        return 0
    return min((delay - k + substeps - 1) // substeps, history.shape[1] - 1)


@nb.njit(cache=True)
def _integrate(pos, vel, yaw, yaw_rate, tilt, tilt_rate, history, n_latency, n_delay_v, substeps, h,
               tau_v, tau_z, tau_r, tau_t, a_xy, a_up, a_down, yaw_acc_max, tilt_max, attitude_on):
    """Per-drone parameters are arrays (N,): each drone may have its own (domain randomisation). Commands act
    n_latency substeps late (yaw rate) or n_latency + n_delay_v substeps late (velocity)."""
    for n in range(pos.shape[0]):
        # a lag integrated with a step longer than its time constant would overshoot: cap the step
        hv = min(h, tau_v[n])
        hz = min(h, tau_z[n])
        hr = min(h, tau_r[n])
        kt = min(h / tau_t[n], 1.0)
        for k in range(substeps):
            cmd = history[n, _in_force(history, n, n_latency[n] + n_delay_v[n], k, substeps)]
            ax = (cmd[0] - vel[n, 0]) / tau_v[n]
            ay = (cmd[1] - vel[n, 1]) / tau_v[n]
            norm = math.sqrt(ax * ax + ay * ay)
            if norm > a_xy[n]:
                f = a_xy[n] / norm
                ax *= f
                ay *= f
            az = max(-a_down[n], min(a_up[n], (cmd[2] - vel[n, 2]) / tau_z[n]))
            vel[n, 0] += ax * hv
            vel[n, 1] += ay * hv
            vel[n, 2] += az * hz
            r_cmd = history[n, _in_force(history, n, n_latency[n], k, substeps), 3]
            racc = (r_cmd - yaw_rate[n]) / tau_r[n]
            racc = max(-yaw_acc_max[n], min(yaw_acc_max[n], racc))
            yaw_rate[n] += racc * hr
            pos[n, 0] += vel[n, 0] * h
            pos[n, 1] += vel[n, 1] * h
            pos[n, 2] += vel[n, 2] * h
            yaw[n] += yaw_rate[n] * h
            if attitude_on:
                # the tilt whose thrust gives this acceleration (as the F450's controller asks for it), lagged
                c, s = math.cos(yaw[n]), math.sin(yaw[n])
                a_f = c * ax + s * ay
                a_r = s * ax - c * ay  # rightward (the heading frame's -y)
                fz = max(G + az, 0.2 * G)
                pitch_d = max(-tilt_max, min(tilt_max, math.atan2(-a_f, fz)))
                roll_d = max(-tilt_max, min(tilt_max, math.atan2(a_r, math.sqrt(a_f * a_f + fz * fz))))
                d_roll = (roll_d - tilt[n, 0]) * kt
                d_pitch = (pitch_d - tilt[n, 1]) * kt
                tilt[n, 0] += d_roll
                tilt[n, 1] += d_pitch
                tilt_rate[n, 0] = d_roll / h
                tilt_rate[n, 1] = d_pitch / h
        yaw[n] = (yaw[n] + math.pi) % (2 * math.pi) - math.pi


class DynamicsBackend:
    """The interface of a batch of N vehicles (world frame ENU-like, z up; see docs/dynamics.md).

    State, read by the environment after `reset` / `step` (arrays of the backend; only the backend writes them):
    `position` (N, 3) m, `velocity` (N, 3) m/s, `yaw` (N,) rad (0 = +x, counter-clockwise), `yaw_rate` (N,) rad/s
    (about world z), `attitude` (N, 3) [roll, pitch, yaw] rad (roll positive right side down, pitch positive nose
    up, as aircraft do), `body_rates` (N, 3) [p, q, r] rad/s in the FRD body frame, `ground_contact` (N,) bool.

    For a vehicle that stands on the ground and takes off again (the SITL), a backend is built with
    `ground="land"` (make_dynamics) and offers `stop`, `settle_on_ground`, `set_dt` and `rest_height`; with the
    default `ground="end"` a touch-down ends the flight (the environments). `has_attitude`: whether `attitude`
    carries a modelled roll and pitch (False: they are always 0).
    """

    cfg: DynamicsConfig
    has_attitude: bool = False
    rest_height: float = 0.0  # height of the reported position above the ground when standing on it (m)
    position: np.ndarray
    velocity: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray
    command_world: np.ndarray

    def reset(self, index, position, yaw) -> None:
        """Put drones `index` at rest (hovering) at `position` (k, 3) with heading `yaw` (k,)."""
        raise NotImplementedError

    def step(self, action: np.ndarray) -> None:
        """Advance all drones by one action of `cfg.dt` seconds; `action` (N, 4) [vx, vy, vz, yaw_rate] in the
        configured action frame, already inside the ranges."""
        raise NotImplementedError

    @property
    def attitude(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def body_rates(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def ground_contact(self) -> np.ndarray:
        raise NotImplementedError

    def stop(self, index: int) -> None:
        """Put drone `index` at rest where it is (no velocity, no yaw rate, no command in force, motors idle)."""
        raise NotImplementedError

    def settle_on_ground(self, index: int, z_ground: float) -> bool:
        """Apply the ground at height `z_ground` (of the reported position) to drone `index` after a step; True
        when it is on the ground. The drone is not stopped: a climb command may lift it off again."""
        raise NotImplementedError

    def set_dt(self, dt: float, substeps: int | None = None) -> None:
        """Make every following `step` last `dt` seconds (`substeps` integration steps where the backend has them)."""
        changes: dict = {"dt": float(dt)}
        if substeps is not None:
            changes["substeps"] = int(substeps)
        self.cfg = dataclasses.replace(self.cfg, **changes)

    def randomize(self, index, rng: np.random.Generator) -> None:
        """Draw the model parameters of drones `index` for their next episode (domain randomisation); backends
        without randomisation do nothing (the config refuses randomisation fields for them)."""

    def command_to_world(self, action: np.ndarray) -> np.ndarray:
        """(N, 4) command in the configured action frame -> velocities in the world frame (yaw rate unchanged)."""
        if self.cfg.action_frame == "world":
            return np.array(action, dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        out = np.array(action, dtype=np.float64)
        out[:, 0] = c * action[:, 0] - s * action[:, 1]
        out[:, 1] = s * action[:, 0] + c * action[:, 1]
        return out


class MultirotorModel(DynamicsBackend):
    """The `light` backend: a batch of N light multirotors; arrays are public and updated in place by `step`.
    Without `attitude_model`: roll = pitch = 0, body rates [0, 0, -yaw_rate] (FRD). With it: roll and pitch follow
    the tilt of the tracking acceleration (first order), body rates [roll rate, pitch rate, -yaw_rate] (small-angle).
    Ground contact where z <= 0. Each drone has its own copy of the lags and limits (`params`), which `randomize`
    redraws per episode from the config's domain-randomisation ranges."""

    PARAMS = ("tau_v", "tau_z", "tau_r", "tau_t", "a_xy", "a_up", "a_down", "yaw_acc", "latency", "delay_v")

    def __init__(self, cfg: DynamicsConfig, num: int, ground: str = "end"):
        self.cfg = cfg
        self.ground = ground  # the light model never applies the ground itself: settle_on_ground does
        self.has_attitude = bool(cfg.attitude_model)
        self.position = np.zeros((num, 3))
        self.velocity = np.zeros((num, 3))
        self.yaw = np.zeros(num)
        self.yaw_rate = np.zeros(num)
        self.tilt = np.zeros((num, 2))  # [roll, pitch] rad
        self.tilt_rate = np.zeros((num, 2))
        self.params = {k: np.full(num, v, dtype=np.float64) for k, v in self.nominal_params(cfg).items()}
        # the last commands (row 0: this action's), velocities in the world frame, for the latency and dead time
        self.history = np.zeros((num, self.history_length(cfg), 4))

    @staticmethod
    def history_length(cfg: DynamicsConfig) -> int:
        """Commands to keep: enough for the longest delay the config can draw (latency + velocity dead time)."""
        longest = max([cfg.latency, *cfg.latency_range]) + cfg.velocity_delay * cfg.time_constant_scale[1]
        return int(math.ceil(longest / cfg.dt - 1e-9)) + 1

    @property
    def command_world(self) -> np.ndarray:
        """The latest command, velocities in the world frame (N, 4)."""
        return self.history[:, 0]

    def set_dt(self, dt: float, substeps: int | None = None) -> None:
        super().set_dt(dt, substeps)
        rows = self.history_length(self.cfg)  # a shorter action needs more of them for the same delay
        kept = self.history[:, :rows]
        self.history = np.concatenate([kept, np.repeat(kept[:, -1:], rows - kept.shape[1], axis=1)], axis=1)

    @staticmethod
    def nominal_params(cfg: DynamicsConfig) -> dict[str, float]:
        return {"tau_v": cfg.velocity_time_constant, "tau_z": cfg.vertical_time_constant,
                "tau_r": cfg.yaw_rate_time_constant, "tau_t": cfg.tilt_time_constant, "a_xy": cfg.max_acceleration,
                "a_up": cfg.max_vertical_acceleration, "a_down": cfg.max_vertical_acceleration,
                "yaw_acc": cfg.max_yaw_acceleration, "latency": cfg.latency, "delay_v": cfg.velocity_delay}

    def randomize(self, index, rng: np.random.Generator) -> None:
        """Draw the lags and limits of drones `index` for their next episode from the randomisation ranges (no
        draws, and the nominal values, where randomisation is off)."""
        c = self.cfg
        if not c.randomized:
            return
        nominal = self.nominal_params(c)
        p = self.params
        for i in np.atleast_1d(index):
            tc, acc, thrust = (rng.uniform(*c.time_constant_scale), rng.uniform(*c.acceleration_scale),
                               rng.uniform(*c.thrust_margin_scale))
            for k in ("tau_v", "tau_z", "tau_r", "tau_t", "delay_v"):
                p[k][i] = nominal[k] * tc
            p["a_xy"][i] = nominal["a_xy"] * acc
            p["yaw_acc"][i] = nominal["yaw_acc"] * acc
            p["a_up"][i] = nominal["a_up"] * thrust
            p["latency"][i] = rng.uniform(*c.latency_range) if c.latency_range else nominal["latency"]

    @property
    def attitude(self) -> np.ndarray:
        out = np.zeros((len(self.yaw), 3))
        out[:, :2] = self.tilt
        out[:, 2] = self.yaw
        return out

    @property
    def body_rates(self) -> np.ndarray:
        out = np.zeros((len(self.yaw), 3))
        out[:, :2] = self.tilt_rate
        out[:, 2] = -self.yaw_rate  # FRD body z points down: counter-clockwise seen from above is negative r
        return out

    @property
    def ground_contact(self) -> np.ndarray:
        return self.position[:, 2] <= 0.0

    def reset(self, index, position, yaw) -> None:
        """Put drones `index` at rest at `position` (k, 3) with heading `yaw` (k,)."""
        self.position[index] = position
        self.velocity[index] = 0.0
        self.yaw[index] = yaw
        self.yaw_rate[index] = 0.0
        self.history[index] = 0.0
        self.tilt[index] = 0.0
        self.tilt_rate[index] = 0.0

    def stop(self, index: int) -> None:
        self.velocity[index] = 0.0
        self.yaw_rate[index] = 0.0
        self.history[index] = 0.0
        self.tilt[index] = 0.0
        self.tilt_rate[index] = 0.0

    def settle_on_ground(self, index: int, z_ground: float) -> bool:
        """Below `z_ground`: put it back on the ground, keep only an upward vertical velocity."""
        if self.position[index, 2] < z_ground:
            self.position[index, 2] = z_ground
            self.velocity[index, 2] = max(0.0, self.velocity[index, 2])
            return True
        return False

    def step(self, action: np.ndarray) -> None:
        """Advance all drones by one action period; `action` (N, 4) must already be inside the ranges."""
        c, p = self.cfg, self.params
        cmd_world = self.command_to_world(action)
        h = c.dt / c.substeps
        n_latency = np.rint(p["latency"] / h).astype(np.int64)
        n_delay_v = np.rint(p["delay_v"] / h).astype(np.int64)
        self.history[:, 1:] = self.history[:, :-1]
        self.history[:, 0] = cmd_world
        _integrate(self.position, self.velocity, self.yaw, self.yaw_rate, self.tilt, self.tilt_rate, self.history,
                   n_latency, n_delay_v, c.substeps, h, p["tau_v"], p["tau_z"], p["tau_r"], p["tau_t"],
                   p["a_xy"], p["a_up"], p["a_down"], p["yaw_acc"], math.radians(c.max_tilt_deg), self.has_attitude)


# name -> "module:class" (imported on first use, so that the light backend never imports jsbsim)
BACKENDS: dict[str, str] = {
    "light": "dprl_flight.sim.dynamics:MultirotorModel",
    "jsbsim": "dprl_flight.sim.jsbsim_backend:JsbsimModel",
}


def backend_class(name: str) -> type[DynamicsBackend]:
    """The class registered as `name` in BACKENDS; an unknown name is a ValueError naming dynamics.backend."""
    if name not in BACKENDS:
        raise ValueError(f"dynamics.backend: unknown backend {name!r} (known: {', '.join(sorted(BACKENDS))})")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make_dynamics(cfg: DynamicsConfig, num: int, ground: str = "end") -> DynamicsBackend:
    """Build the configured backend (`cfg.backend`) for `num` drones. `ground`: "end" (a touch-down ends the
    flight: the environments) or "land" (the drone may stand on the ground and lift off again: the SITL)."""
    if ground not in ("end", "land"):
        raise ValueError(f"ground: must be 'end' or 'land', got {ground!r}")
    cls = backend_class(getattr(cfg, "backend", "light"))
    return cls(cfg, num) if ground == "end" else cls(cfg, num, ground=ground)


def step_response(cfg: DynamicsConfig, command, seconds: float, start=(0.0, 0.0, 20.0), yaw: float = 0.0) -> dict:
    """Fly one drone of the configured backend from rest on a constant `command` [vx, vy, vz, yaw_rate] for
    `seconds`; returns arrays `t` (s, the end of each action), `velocity` (k, 3), `yaw_rate` (k,), `attitude` (k, 3).
    Used for the step-response figures of docs/dynamics.md and for fitting one backend to another."""
    m = make_dynamics(cfg, 1)
    m.reset(np.arange(1), np.array([start], dtype=np.float64), np.array([yaw]))
    a = np.array([command], dtype=np.float64)
    rows: dict[str, list] = {"t": [], "velocity": [], "yaw_rate": [], "attitude": []}
    for k in range(int(round(seconds / cfg.dt))):
        m.step(a)
        rows["t"].append((k + 1) * cfg.dt)
        rows["velocity"].append(m.velocity[0].copy())
        rows["yaw_rate"].append(float(m.yaw_rate[0]))
        rows["attitude"].append(m.attitude[0].copy())
    return {k: np.array(v) for k, v in rows.items()}


def settling_time(t: np.ndarray, y: np.ndarray, target: float, band: float = 0.1) -> float:
    """The first sample time `t` from which on `y` stays within `band` * |target| of `target` (inf if the last
    sample is outside; 0 if none is)."""
    outside = np.flatnonzero(np.abs(np.asarray(y) - target) > band * abs(target))
    if len(outside) == 0:
        return 0.0
    return math.inf if outside[-1] == len(t) - 1 else float(t[outside[-1] + 1])
