"""Fit the light model's lags, limits, dead time and tilt to the JSBSim F450's closed-loop step responses.

    .venv/bin/python benchmarks/fit_light_to_jsbsim.py

Both backends fly the same steps from a hover at the env's action period (dt 0.1 s, world-frame commands) and are
compared at the end of every action, as the policy sees them. The light model is fitted by grid search, each grid
point one drone of a single batch (its parameters are per drone): horizontal (tau_v, a_max, velocity dead time) on
the vx / vy steps, vertical (tau_z, a_z) on the vz steps with the same dead time, yaw (tau_r, yaw acceleration) on
the yaw-rate steps, then the tilt lag on the pitch and roll traces. Writes docs/results/light_fit_to_jsbsim.{json,png}:
the fitted values (now DynamicsConfig's defaults), the RMS error of the model before (the first-order defaults the
project had) and after the fit, settling times, and the figure of the three responses.
"""

import dataclasses
import itertools
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from dprl_flight.config import DynamicsConfig  # noqa: E402
from dprl_flight.sim.dynamics import MultirotorModel, settling_time, step_response  # noqa: E402

SECONDS = 4.0
# (name, command) pairs; world frame, from a hover at 20 m
STEPS = {
    "vx +1": [1.0, 0, 0, 0], "vx +2": [2.0, 0, 0, 0], "vx +3": [3.0, 0, 0, 0], "vy +2": [0, 2.0, 0, 0],
    "vz +1": [0, 0, 1.0, 0], "vz +2": [0, 0, 2.0, 0], "vz -1": [0, 0, -1.0, 0], "vz -2": [0, 0, -2.0, 0],
    "yaw rate +0.15": [0, 0, 0, 0.15], "yaw rate +0.3": [0, 0, 0, 0.3],
}
AXIS = {"vx": 0, "vy": 1, "vz": 2, "yaw": 3}
# the light model the project had before this fit (its first-order defaults), for the "before" figures
BEFORE = dict(velocity_time_constant=0.3, vertical_time_constant=0.3, yaw_rate_time_constant=0.15,
              max_acceleration=4.0, max_vertical_acceleration=4.0, max_yaw_acceleration=2.0, velocity_delay=0.0,
              attitude_model=False)


def axis_of(name):
    return AXIS[name.split()[0]]


def trace(r, axis):
    return r["yaw_rate"] if axis == 3 else r["velocity"][:, axis]


def light_batch(cfg, grid: dict, names):
    """Fly every grid point (one drone each) through each step in `names`; returns {name: (G, T, 4 + 2)} of
    velocity, yaw rate, roll, pitch at the end of each action."""
    g = len(next(iter(grid.values())))
    cfg = dataclasses.replace(cfg, velocity_delay=float(np.max(grid.get("delay_v", 0.0))))  # room for the delays
    out = {}
    for name in names:
        m = MultirotorModel(cfg, g)
        m.reset(np.arange(g), np.tile([0.0, 0.0, 20.0], (g, 1)), np.zeros(g))
        for k, v in grid.items():
            m.params[k][:] = v
        cmd = np.tile(np.array(STEPS[name], dtype=np.float64), (g, 1))
        rows = []
        for _ in range(int(round(SECONDS / cfg.dt))):
            m.step(cmd)
            rows.append(np.concatenate([m.velocity, m.yaw_rate[:, None], m.tilt], axis=1))
        out[name] = np.stack(rows, axis=1)
    return out


def grid_of(**axes):
    keys = list(axes)
    pts = np.array(list(itertools.product(*axes.values())))
    return {k: pts[:, i] for i, k in enumerate(keys)}


def fit(cfg, ref, names, axes, fixed=None, column=None):
    """Grid search: the grid point with the least squared error over `names`; returns (params, rms)."""
    grid = grid_of(**axes)
    for k, v in (fixed or {}).items():
        grid[k] = np.full(len(next(iter(grid.values()))), v)
    if "a_up" in grid:  # one vertical limit, up and down (DynamicsConfig.max_vertical_acceleration)
        grid["a_down"] = grid["a_up"]
    sim = light_batch(cfg, grid, names)
    err = np.zeros(len(next(iter(grid.values()))))
    count = 0
    for name in names:
        col = axis_of(name) if column is None else column(name)
        err += ((sim[name][:, :, col] - ref[name][None, :, col]) ** 2).sum(axis=1)
        count += ref[name].shape[0]
    best = int(np.argmin(err))
    return {k: float(v[best]) for k, v in grid.items() if k != "a_down"}, float(np.sqrt(err[best] / count))


def fit_translation(base, ref, horizontal, vertical, delays, tau, a_xy, a_up):
    """The horizontal (tau_v, a_xy) and vertical (tau_z, a_up) fits with one velocity dead time for both (the same
    autopilot loop), the dead time searched over `delays`: (h, rms_h, v, rms_v) of the best total."""
    best = None
    for lat in delays:
        h, rh = fit(base, ref, horizontal, dict(tau_v=tau, a_xy=a_xy), fixed=dict(delay_v=lat))
        v, rv = fit(base, ref, vertical, dict(tau_z=tau, a_up=a_up), fixed=dict(delay_v=lat))
        total = rh**2 * len(horizontal) + rv**2 * len(vertical)
        if best is None or total < best[0]:
            best = (total, h, rh, v, rv)
    return best[1:]


def main():
    f450 = DynamicsConfig(backend="jsbsim", action_frame="world")
    ref = {}
    for name, cmd in STEPS.items():
        r = step_response(f450, cmd, SECONDS)
        ref[name] = np.concatenate([r["velocity"], r["yaw_rate"][:, None], r["attitude"][:, :2]], axis=1)
    t = np.arange(1, int(round(SECONDS / f450.dt)) + 1) * f450.dt

    base = DynamicsConfig(action_frame="world")
    horizontal = [n for n in STEPS if n.startswith(("vx", "vy"))]
    vertical = [n for n in STEPS if n.startswith("vz")]
    yaw = [n for n in STEPS if n.startswith("yaw")]
    h, rh, v, rv = fit_translation(base, ref, horizontal, vertical, np.arange(0.0, 0.201, 0.01),
                                   np.arange(0.05, 0.61, 0.025), np.arange(2.0, 10.01, 0.25), np.arange(1.0, 8.01, 0.25))
    y, ry = fit(base, ref, yaw, dict(tau_r=np.arange(0.01, 0.31, 0.01), yaw_acc=np.arange(0.5, 10.01, 0.25)),
                fixed=dict(delay_v=h["delay_v"]))
    tilted = dataclasses.replace(base, attitude_model=True)
    tilt_col = lambda name: 5 if name.startswith("vx") else 4  # noqa: E731  pitch for vx, roll for vy
    tl, rt = fit(tilted, ref, horizontal, dict(tau_t=np.arange(0.005, 0.41, 0.005)),
                 fixed=dict(tau_v=h["tau_v"], a_xy=h["a_xy"], delay_v=h["delay_v"]), column=tilt_col)

    fitted = dict(velocity_time_constant=round(h["tau_v"], 3), vertical_time_constant=round(v["tau_z"], 3),
                  yaw_rate_time_constant=round(y["tau_r"], 3), max_acceleration=round(h["a_xy"], 2),
                  max_vertical_acceleration=round(v["a_up"], 2), max_yaw_acceleration=round(y["yaw_acc"], 2),
                  velocity_delay=round(h["delay_v"], 3), tilt_time_constant=round(tl["tau_t"], 3))
    configs = {"light before the fit": dataclasses.replace(base, **BEFORE),
               "light fitted": dataclasses.replace(base, attitude_model=True, **fitted)}
    out = {"seconds": SECONDS, "dt": f450.dt, "command_frame": "world", "fitted": fitted,
           "fit_rms": {"horizontal velocity (m/s)": round(rh, 4), "vertical velocity (m/s)": round(rv, 4),
                       "yaw rate (rad/s)": round(ry, 4), "tilt (deg)": round(float(np.degrees(rt)), 2)},
           "rms_error_vs_f450": {}, "settling_s": {}, "peak_tilt_deg": {}}
    sims = {}
    for label, cfg in configs.items():
        sims[label] = {}
        for name, cmd in STEPS.items():
            r = step_response(cfg, cmd, SECONDS)
            sims[label][name] = np.concatenate([r["velocity"], r["yaw_rate"][:, None], r["attitude"][:, :2]], axis=1)
    for name in STEPS:
        ax, value = axis_of(name), STEPS[name][axis_of(name)]
        for label, data in [("F450 (JSBSim)", ref)] + [(k, v) for k, v in sims.items()]:
            y_ = data[name][:, ax]
            out["settling_s"][f"{label}: {name}"] = round(settling_time(t, y_, value), 2)
            out["peak_tilt_deg"][f"{label}: {name}"] = round(float(np.degrees(np.abs(data[name][:, 4:6]).max())), 1)
            if label != "F450 (JSBSim)":
                out["rms_error_vs_f450"][f"{label}: {name}"] = round(
                    float(np.sqrt(((y_ - ref[name][:, ax]) ** 2).mean())), 4)

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    panels = [("vx +2", 0, "vx step to 2 m/s (m/s)"), ("vz +1", 2, "vz step to 1 m/s (m/s)"),
              ("yaw rate +0.3", 3, "yaw-rate step to 0.3 rad/s (rad/s)"), ("vx +2", 5, "pitch during the vx step (deg)")]
    styles = {"F450 (JSBSim)": dict(color="k", lw=2), "light before the fit": dict(color="tab:red", ls=":"),
              "light fitted": dict(color="tab:blue", ls="--")}
    tt = np.r_[0.0, t]
    for axp, (name, col, title) in zip(axes, panels):
        for label, data in [("F450 (JSBSim)", ref)] + list(sims.items()):
            y_ = data[name][:, col]
            y_ = np.degrees(y_) if col == 5 else y_
            axp.plot(tt, np.r_[0.0, y_], label=label, **styles[label])
        axp.set_title(title, fontsize=10)
        axp.set_xlabel("t (s)")
        axp.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig("docs/results/light_fit_to_jsbsim.png", dpi=110)
    with open("docs/results/light_fit_to_jsbsim.json", "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: out[k] for k in ("fitted", "fit_rms")}, indent=1))


if __name__ == "__main__":
    main()
