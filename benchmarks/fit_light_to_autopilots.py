"""Fit the light model to real autopilots' closed loops: ArduCopter GUIDED and PX4 OFFBOARD velocity / yaw-rate steps.

    DPRL_ARDUPILOT_SITL=... python benchmarks/fit_light_to_autopilots.py record ardupilot --out runs/steps
    DPRL_PX4_SITL=...       python benchmarks/fit_light_to_autopilots.py record px4 --out runs/steps
    python benchmarks/fit_light_to_autopilots.py fit runs/steps [--out docs/results/deployment]

`record` flies the steps of benchmarks/fit_light_to_jsbsim.py (vx +1/+2/+3, vy +2, vz +-1/+-2, yaw rate +0.15/+0.3,
world frame) through the whole deployment path: real firmware in SITL (dprl_flight.sitl.firmware), dprl-fly's
Bridge with a scripted "policy" that commands each step for 4 s from a hover at 20 m and then holds 5 s, the
setpoints in BODY_NED as a heading-frame policy sends them. The response is read at the bridge's 10 Hz ticks (what
a policy sees): STEP_<name>.json per autopilot. `fit` grid-searches the light model's lags, limits and dead time to
each autopilot's traces (as the JSBSim fit does), writes light_fit_to_autopilots.{json,png} with the F450's fit
beside them, and the least domain-randomisation ranges that hold the F450 and every autopilot the model fits.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fit_light_to_jsbsim import SECONDS, STEPS, fit, fit_translation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HOLD_S = 5.0  # hover between steps
ALT = 20.0


class StepScript:
    """A PolicyRuntime stand-in: the shipped actor's inputs, but the action is the step schedule's world-frame command
    at the time since FLY began, turned into the heading frame."""

    def __init__(self, inner, clock):
        self._inner, self.clock, self.t0 = inner, clock, None
        self.schedule = []
        t = 2.0  # settle first
        for name, cmd in STEPS.items():
            self.schedule.append((t, t + SECONDS, name, np.array(cmd, float)))
            t += SECONDS + HOLD_S
        self.total = t

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def command(self, t: float) -> np.ndarray:
        for start, end, _, cmd in self.schedule:
            if start <= t < end:
                return cmd
        return np.zeros(4)

    def step(self, depth_m, position, velocity, yaw, yaw_rate, goal):
        from dprl_flight import frames

        now = self.clock.monotonic()
        self.t0 = now if self.t0 is None else self.t0
        _, depth_u8, state = self._inner.step(depth_m, position, velocity, yaw, yaw_rate, goal)
        cmd = self.command(now - self.t0)
        v = frames.world_to_heading(cmd[:3], yaw)
        return np.array([*v, cmd[3]], dtype=np.float32), depth_u8, state


def record(autopilot: str, out: Path) -> None:
    from dprl_flight.config import FlyConfig
    from dprl_flight.flightlog.reader import read_flight_log
    from dprl_flight.flightlog.writer import FlightLogWriter
    from dprl_flight.fly.bridge import Bridge, FlyOptions, policy_metadata
    from dprl_flight.fly.clock import SystemClock
    from dprl_flight.fly.depth import make_depth_source
    from dprl_flight.policy.runtime import PolicyRuntime, policy_path
    from dprl_flight.sitl import firmware as fw
    from dprl_flight.sim.world import World

    out.mkdir(parents=True, exist_ok=True)
    env = fw.ARDUPILOT_ENV if autopilot == "ardupilot" else fw.PX4_ENV
    if not os.environ.get(env):
        raise SystemExit(f"set {env} to the SITL binary (docs/flying.md)")
    run_dir = Path(tempfile.mkdtemp(prefix=f"steps-{autopilot}-"))
    if autopilot == "ardupilot":
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        proc = fw.start_arducopter(Path(os.environ[env]), run_dir, 20, port,
                                   os.environ.get(fw.ARDUPILOT_DEFAULTS_ENV) or None)
    else:
        proc = fw.start_px4(Path(os.environ[env]), run_dir)
    try:
        actor = policy_path("pretrained")  # its inputs only: StepScript replaces the actions
        clock = SystemClock()
        runtime = PolicyRuntime(actor)
        script = StepScript(runtime, clock)
        world = World(cylinders=np.zeros((0, 4)), bounds=np.array([[-150, 150], [-150, 150], [0.2, 40.0]]),
                      start=np.array([0.0, 0.0, ALT]), goal=None, name="open")
        fly = FlyConfig(max_time=script.total, takeoff_alt=ALT, setup_timeout=120.0, align=False)
        log_path = out / f"steps-{autopilot}.mcap"
        log = FlightLogWriter(log_path, metadata=policy_metadata(actor, runtime.contract, fly))
        opts = FlyOptions(mavlink=proc.mavlink, policy=actor, goal_enu=np.array([0.0, 140.0, ALT]), world=world,
                          fly=fly, log_path=log_path, out=sys.stdout)
        bridge = Bridge(opts, script, make_depth_source("sim", runtime.cfg, world), log)
        try:
            summary = bridge.run()
        finally:
            bridge.link.close()
            log.close()
        print(summary.line())
    finally:
        proc.stop()
    flight = read_flight_log(log_path)
    fly_from = next(e["t_ns"] for e in flight.events("phase") if e["phase"] == "FLY")
    states = [(t, s) for t, s in flight.messages("/vehicle/state") if t >= fly_from and s.get("phase", "FLY") == "FLY"]
    t = np.array([(ts - states[0][0]) / 1e9 for ts, _ in states])
    v = np.array([s["velocity_enu"] for _, s in states])
    r = np.array([s["yaw_rate"] for _, s in states])
    traces = {}
    n = int(round(SECONDS / 0.1))
    for start, _, name, _ in script.schedule:
        k0 = int(np.searchsorted(t, start + 1e-6))  # the first tick after the command began
        rows = np.concatenate([v[k0 + 1:k0 + 1 + n], r[k0 + 1:k0 + 1 + n, None]], axis=1)
        traces[name] = rows.tolist()
    (out / f"STEP_{autopilot}.json").write_text(json.dumps({"autopilot": autopilot, "dt": 0.1, "traces": traces}))
    print(f"wrote {out / f'STEP_{autopilot}.json'}")


def fit_one(ref: dict) -> dict:
    from dprl_flight.config import DynamicsConfig

    base = DynamicsConfig(action_frame="world")
    names = list(STEPS)
    ref = {k: np.concatenate([np.asarray(v), np.zeros((len(v), 2))], axis=1) for k, v in ref.items()}
    horizontal = [n for n in names if n.startswith(("vx", "vy"))]
    vertical = [n for n in names if n.startswith("vz")]
    yaw = [n for n in names if n.startswith("yaw")]
    h, rh, v, rv = fit_translation(base, ref, horizontal, vertical, np.arange(0.0, 0.51, 0.025),
                                   np.arange(0.05, 1.51, 0.05), np.arange(1.0, 8.01, 0.25), np.arange(0.5, 6.01, 0.25))
    y, ry = fit(base, ref, yaw, dict(tau_r=np.arange(0.01, 1.01, 0.02), yaw_acc=np.arange(0.25, 6.01, 0.25)),
                fixed=dict(delay_v=h["delay_v"]))
    return {"fitted": dict(velocity_time_constant=round(h["tau_v"], 3), vertical_time_constant=round(v["tau_z"], 3),
                           yaw_rate_time_constant=round(y["tau_r"], 3), max_acceleration=round(h["a_xy"], 2),
                           max_vertical_acceleration=round(v["a_up"], 2), max_yaw_acceleration=round(y["yaw_acc"], 2),
                           velocity_delay=round(h["delay_v"], 3)),
            "fit_rms": {"horizontal velocity (m/s)": round(rh, 4), "vertical velocity (m/s)": round(rv, 4),
                        "yaw rate (rad/s)": round(ry, 4)}}


def fit_all(folder: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dprl_flight.config import DynamicsConfig
    from dprl_flight.sim.dynamics import step_response

    refs = {}
    for path in sorted(folder.glob("STEP_*.json")):
        data = json.loads(path.read_text())
        refs[data["autopilot"]] = data["traces"]
    if not refs:
        raise SystemExit(f"{folder}: no STEP_*.json (run `record` first)")
    result = {"seconds": SECONDS, "dt": 0.1, "autopilots": {}}
    default = DynamicsConfig()
    keys = ("velocity_time_constant", "vertical_time_constant", "yaw_rate_time_constant")
    for name, ref in refs.items():
        r = fit_one(ref)
        r["time_constant_ratio_to_default"] = {k: round(r["fitted"][k] / getattr(default, k), 2) for k in keys}
        result["autopilots"][name] = r
        print(name, json.dumps(r))
    # the domain-randomisation ranges that hold the F450 (every scale 1) and each autopilot the light model fits
    # (horizontal RMS under 0.1 m/s): one time-constant scale (it scales the dead time too), the latency that tops
    # the dead time up, the horizontal and the climb acceleration scales
    held = {k: r for k, r in result["autopilots"].items() if r["fit_rms"]["horizontal velocity (m/s)"] < 0.1}
    scale = {k: max(r["time_constant_ratio_to_default"].values()) for k, r in held.items()}
    latency = {k: max(0.0, r["fitted"]["velocity_delay"] - scale[k] * default.velocity_delay) for k, r in held.items()}
    acc = [r["fitted"]["max_acceleration"] / default.max_acceleration for r in held.values()]
    climb = [r["fitted"]["max_vertical_acceleration"] / default.max_vertical_acceleration for r in held.values()]
    result["cover"] = {"held": sorted(held), "not_held": sorted(set(result["autopilots"]) - set(held)),
                       "time_constant_scale": [1.0, round(max(scale.values(), default=1.0), 2)],
                       "latency_range": [0.0, round(max(latency.values(), default=0.0), 3)],
                       "acceleration_scale": [round(min(acc + [1.0]), 2), 1.0],
                       "thrust_margin_scale": [round(min(climb + [1.0]), 2), 1.0],
                       "note": "the least ranges holding the F450 (every scale 1) and each autopilot in `held`; "
                               "fast-real's (learn/presets.py) add a margin"}
    # figure: the vx +2, vz +1 and yaw-rate +0.3 steps of each autopilot, with its fit and the default (F450) model
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    t = np.arange(1, int(round(SECONDS / 0.1)) + 1) * 0.1
    colors = {"ardupilot": "tab:red", "px4": "tab:green"}
    for ax, (step, col, title) in zip(axes, [("vx +2", 0, "vx step to 2 m/s (m/s)"), ("vz +1", 2, "vz step to 1 m/s (m/s)"),
                                             ("yaw rate +0.3", 3, "yaw-rate step to 0.3 rad/s (rad/s)")]):
        d = step_response(dataclasses.replace(default, action_frame="world"), STEPS[step], SECONDS)
        y = d["yaw_rate"] if col == 3 else d["velocity"][:, col]
        ax.plot(t, y, "k-", lw=2, label="light default (F450 fit)")
        for name, ref in refs.items():
            ax.plot(t, np.asarray(ref[step])[:, col], color=colors.get(name), lw=1.5, label=f"{name} SITL (measured)")
            fitted = dataclasses.replace(default, action_frame="world", **result["autopilots"][name]["fitted"])
            d = step_response(fitted, STEPS[step], SECONDS)
            y = d["yaw_rate"] if col == 3 else d["velocity"][:, col]
            ax.plot(t, y, color=colors.get(name), ls="--", label=f"light fitted to {name}")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("t (s) after the step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "light_fit_to_autopilots.png", dpi=110)
    (out / "light_fit_to_autopilots.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result["cover"]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("autopilot", choices=("ardupilot", "px4"))
    r.add_argument("--out", type=Path, default=Path("runs/steps"))
    f = sub.add_parser("fit")
    f.add_argument("folder", type=Path)
    f.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "deployment")
    args = p.parse_args(argv)
    if args.cmd == "record":
        record(args.autopilot, args.out)
    else:
        fit_all(args.folder, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
