"""The bridge's state machine lock-step and in-process: a FakeLink autopilot on a ManualClock, the real policy
runtime, safety layer and flight log. Each flight takes a second or two of wall time whatever its vehicle time."""

from __future__ import annotations

import io

import numpy as np
import pytest

from dprl_flight.config import FlyConfig
from dprl_flight.flightlog.reader import read_flight_log
from dprl_flight.flightlog.writer import FlightLogWriter
from dprl_flight.fly.bridge import Bridge, ExitCode, FlyOptions, Phase, policy_metadata
from dprl_flight.fly.clock import ManualClock
from dprl_flight.fly.depth import DepthFrame, make_depth_source
from dprl_flight.policy.runtime import PolicyRuntime
from dprl_flight.sim.world import load_world

from .conftest import WORLD
from .fake_link import ConstantPolicy, DepthWrapper, DivePolicy, FakeLink

GOAL_ENU = np.array([0.0, 16.0, 5.0])  # north, 3 m clear of the nearest obstacle


class LockstepFlight:
    def __init__(self, actor, tmp_path, fly: FlyConfig | None = None, wrap_depth=None, wrap_runtime=None):
        self.clock = ManualClock()
        self.link = FakeLink(self.clock)
        self.runtime = PolicyRuntime(actor)
        self.world = load_world(WORLD)
        depth = make_depth_source("sim", self.runtime.cfg, self.world, clock=self.clock)
        self.depth = wrap_depth(depth) if wrap_depth else depth
        self.fly = fly or FlyConfig(max_time=3.0, takeoff_alt=2.0, setup_timeout=30.0, land_timeout=30.0)
        self.log_path = tmp_path / "lockstep.mcap"
        self.log = FlightLogWriter(self.log_path, metadata=policy_metadata(actor, self.runtime.contract, self.fly))
        self.out = io.StringIO()
        opts = FlyOptions(mavlink="fake", policy=actor, goal_enu=GOAL_ENU, world=self.world, fly=self.fly,
                          log_path=self.log_path, out=self.out)
        runtime = wrap_runtime(self.runtime) if wrap_runtime else self.runtime
        self.bridge = Bridge(opts, runtime, self.depth, self.log, link=self.link, clock=self.clock)

    def run(self):
        try:
            summary = self.bridge.run()
        finally:
            self.log.close()
        return summary, read_flight_log(self.log_path)


def _safety(log, verdict):
    return [e for e in log.events("safety") if e.get("verdict") == verdict]


def test_lockstep_flight_takes_off_flies_and_lands_on_the_manual_clock(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK, f.out.getvalue()
    phases = [e["phase"] for e in log.events("phase")]
    assert phases == ["CONNECT", "WAIT_POSITION", "TAKEOFF", "ALIGN", "FLY", "LAND"], phases
    assert 28 <= summary.ticks <= 40  # 3 s of FLY at 10 Hz (plus ALIGN's ticks), on the manual clock
    assert not f.link.armed and f.link.mode == "LAND"
    fly_cfg = log.metadata["fly"]["config"]
    assert '"max_time": 3.0' in fly_cfg and '"heartbeat_timeout": 5.0' in fly_cfg  # the flight config is recorded


def test_nan_velocity_from_the_vehicle_brakes_and_never_raises(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path)
    t_bad = []

    def nan_velocity(state):
        if f.bridge.phase is Phase.FLY:
            t_bad.append(f.clock.monotonic())
            state.velocity = np.array([np.nan, 0.0, 0.0])

    f.link.tamper = nan_velocity
    summary, log = f.run()
    assert t_bad, f.out.getvalue()
    assert summary.exit_code is ExitCode.OK, f.out.getvalue()  # under control to the end: max time, landed
    brakes = _safety(log, "brake")
    assert brakes and all("velocity not finite" in e["text"] for e in brakes), brakes[:3]
    assert summary.interventions.get("brake", 0) >= 25
    # what was sent while the state was bad: zero velocity, in the offboard mode
    late = [cmd for t, mode, cmd in f.link.setpoints if t > t_bad[0] and mode == "GUIDED"]
    assert late and all(np.array_equal(cmd, np.zeros(4)) for cmd in late)
    assert not f.link.armed


@pytest.mark.parametrize("speed", [45.0, 1e9])
def test_an_implausible_vehicle_state_brakes(actor_onnx, tmp_path, speed):
    f = LockstepFlight(actor_onnx, tmp_path)

    def absurd(state):
        if f.bridge.phase is Phase.FLY:
            state.velocity = np.array([speed, 0.0, 0.0])

    f.link.tamper = absurd
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK
    assert _safety(log, "brake") and all("implausible" in e["text"] for e in _safety(log, "brake"))


def _fly_samples(f, first: int, last: int, change):
    """A tamper that applies change(state) to the FLY position samples first..last (20 Hz) and records when."""
    seen, changed = [0], []

    def tamper(state):
        if f.bridge.phase is Phase.FLY:
            seen[0] += 1
            if first <= seen[0] <= last:
                changed.append(f.clock.monotonic())
                change(state)

    return tamper, changed


def test_a_position_jump_and_back_brakes_and_stays_out_of_the_record(actor_onnx, tmp_path):
    """The probe: a 50 m jump and back was fed to the policy and made a 116 m path of a flight under 1 m."""
    from dprl_flight.flightlog.replay import flight_metrics

    f = LockstepFlight(actor_onnx, tmp_path)
    jumped = []

    def jump(state):
        state.position = state.position + np.array([50.0, 0.0, 0.0])
        jumped.append(state.position.copy())

    f.link.tamper, changed = _fly_samples(f, 10, 11, jump)  # 0.1 s of 50 m east, then the truth again
    summary, log = f.run()
    assert len(changed) == 2 and summary.exit_code is ExitCode.OK, f.out.getvalue()
    jumps = _safety(log, "jump")
    assert len(jumps) == 1 and "position jump: 50.0 m" in jumps[0]["text"], jumps  # once per stretch
    assert summary.interventions["jump"] in (1, 2)
    # braked on it: zero velocity while the report was off
    assert all(np.array_equal(cmd, np.zeros(4)) for t, _, cmd in f.link.setpoints if changed[0] <= t <= changed[-1])
    # the path (the bridge's and the log's) has no 100 m detour in it; /vehicle/state keeps the report, marked
    assert summary.path_length_m < 15.0
    assert flight_metrics(log)["path_length_m"] < 25.0
    poses = np.array([[p["pose"]["position"][k] for k in "xyz"] for _, p in log.messages("/pose")])
    assert np.abs(poses[:, 0]).max() < 10.0
    bad = [s for _, s in log.messages("/vehicle/state") if not s["plausible"]]
    assert bad and all("position jump" in s["state_problem"] for s in bad)
    assert all(s["position_enu"][0] > 40.0 for s in bad)


def test_a_height_under_the_ground_brakes_as_below_ground_and_is_no_crash(actor_onnx, tmp_path):
    """The probe: LOCAL_POSITION_NED z = +3 m for 1.5 s went to the policy with no verdict."""
    f = LockstepFlight(actor_onnx, tmp_path, fly=FlyConfig(max_time=5.0, takeoff_alt=2.0, setup_timeout=30.0,
                                                           land_timeout=30.0))

    def underground(state):
        state.position = np.array([state.position[0], state.position[1], -3.0])

    f.link.tamper, changed = _fly_samples(f, 10, 39, underground)  # 1.5 s at 20 Hz
    summary, log = f.run()
    assert len(changed) == 30
    assert summary.exit_code is ExitCode.OK and "max-time" in summary.reason, f.out.getvalue()  # not a crash
    assert not log.events("ground")
    below = _safety(log, "below_ground")
    assert len(below) == 1 and "-3.00 m is below the take-off point" in below[0]["text"]
    assert 13 <= summary.interventions["below_ground"] <= 16 and "jump" not in summary.interventions
    # not fed to the policy: no policy tick while the report was under the ground
    ticks = [t for t, _ in log.messages("/policy/tick")]
    assert len(ticks) <= summary.ticks - 13


def test_a_vehicle_tilted_past_the_limit_brakes_after_a_moment(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path)

    def tilted(state):
        state.roll = np.radians(75.0)

    f.link.tamper, changed = _fly_samples(f, 10, 29, tilted)  # 1 s at 75 deg
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK, f.out.getvalue()
    tilts = _safety(log, "tilt")
    assert len(tilts) == 1 and "75 deg from level" in tilts[0]["text"]
    assert 3 <= summary.interventions["tilt"] <= 6  # the 1 s less the 0.5 s tolerated


def test_the_record_spans_the_whole_flight_from_the_first_position_to_the_disarm(actor_onnx, tmp_path):
    """Lichtblick showed /pose and /vehicle/state only in FLY: take-off and landing were not in the record."""
    f = LockstepFlight(actor_onnx, tmp_path)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK
    states = log.messages("/vehicle/state")
    phases = [s["phase"] for _, s in states]
    assert phases[0] in ("CONNECT", "WAIT_POSITION") and phases[-1] == "LAND"
    assert {"TAKEOFF", "FLY", "LAND"} <= set(phases)  # (the fake reports a position at once, and faces the goal)
    assert not states[-1][1]["armed"] and states[-1][1]["position_enu"][2] < 0.1  # down to the disarm
    pose_t = [t for t, _ in log.messages("/pose")]
    landing = [e["t_ns"] for e in log.events("phase") if e["phase"] == "LAND"][0]
    takeoff = [e["t_ns"] for e in log.events("phase") if e["phase"] == "TAKEOFF"][0]
    assert pose_t[0] <= takeoff and pose_t[-1] > landing
    # outside ALIGN / FLY at most fly.rate_hz: one record per 0.1 s of the manual clock, not per poll
    outside = [s for _, s in states if s["phase"] in ("TAKEOFF", "LAND")]
    assert len(outside) < 25 * 10
    # depth from the first position on (the sim source renders at every recorded pose)
    depth_t = [t for t, _ in log.messages("/camera/depth")]
    assert depth_t[0] <= takeoff and depth_t[-1] > landing


class ExplodingDepth(DepthWrapper):
    """A depth source that fails with an unexpected error on its sixth frame (in FLY)."""

    calls = 0

    def latest(self, pose, attitude=None):
        self.calls += 1
        if self.calls > 5:
            raise RuntimeError("camera driver crashed")
        return self.inner.latest(pose, attitude=attitude)


def test_an_unexpected_error_brakes_lands_logs_and_exits_with_its_own_code(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path, wrap_depth=ExplodingDepth)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.INTERNAL_ERROR and int(summary.exit_code) == 11
    assert "camera driver crashed" in summary.reason
    errors = log.events("error")
    assert errors and "RuntimeError: camera driver crashed" in errors[0]["text"]
    assert "Traceback" in errors[0]["traceback"] and "latest" in errors[0]["traceback"]
    # after the error: a zero-velocity setpoint, then the land mode, touchdown, disarm
    t_err = errors[0]["t_ns"]
    assert [e["phase"] for e in log.events("phase")][-1] == "LAND"
    assert any(sp["source"] == "safety" and (sp["vx"], sp["vy"], sp["vz"]) == (0.0, 0.0, 0.0)
               for t, sp in log.messages("/mavlink/setpoint") if t >= t_err)
    assert not f.link.armed and f.link.mode == "LAND"
    assert log.events("end")[0]["exit_code"] == 11 and log.complete


class ShapeMismatchRuntime:
    """A runtime whose input checks refuse every step (a depth source delivering the wrong size)."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, depth_m, *args):
        return self._inner.step(np.zeros((3, 3), np.float32), *args)


def test_a_policy_refusing_its_input_is_a_brake_logged_once(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path, wrap_runtime=ShapeMismatchRuntime)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK
    inputs = [e for e in log.events("input") if "policy input refused" in e["text"]]
    assert len(inputs) == 1 and "shape" in inputs[0]["text"]
    assert summary.interventions.get("brake", 0) >= 25


@pytest.mark.parametrize("gap_s, code", [(2.5, ExitCode.OK), (6.5, ExitCode.LINK_LOST)])
def test_two_lost_heartbeats_do_not_end_a_flight_five_do(actor_onnx, tmp_path, gap_s, code):
    f = LockstepFlight(actor_onnx, tmp_path, fly=FlyConfig(max_time=10.0, takeoff_alt=2.0, setup_timeout=30.0,
                                                           land_timeout=30.0))
    armed = []

    def gap_in_fly(state):
        if f.bridge.phase is Phase.FLY and not armed:
            now = f.clock.monotonic()
            armed.append(now)
            f.link.heartbeat_gap = (now + 1.0, now + 1.0 + gap_s)

    f.link.tamper = gap_in_fly
    summary, log = f.run()
    assert summary.exit_code is code, f.out.getvalue()
    assert bool(_safety(log, "stop")) == (code is ExitCode.LINK_LOST)


def test_the_shipped_fly_config_loads_and_reaches_the_safety_layer(actor_onnx, tmp_path):
    from dprl_flight.config import FlightConfig, load_config

    from .conftest import ROOT

    fly = load_config(ROOT / "deploy" / "fly.toml", ["fly.takeoff_alt=2.0"], cls=FlightConfig).fly
    assert fly.max_time == 60.0 and fly.max_plausible_speed == 15.0
    f = LockstepFlight(actor_onnx, tmp_path, fly=fly)
    assert f.bridge.safety.limits.max_plausible_speed == 15.0 and f.bridge.safety.limits.heartbeat_timeout == 5.0
    f.log.close()


class BodyCameraDepth(DepthWrapper):
    """A SimDepth of the policy's config with camera.mount = "body"; records what the bridge passes."""

    def __init__(self, inner):
        import dataclasses

        from dprl_flight.fly.depth import SimDepth

        cfg = dataclasses.replace(inner.cfg, camera=dataclasses.replace(inner.cfg.camera, mount="body"))
        super().__init__(SimDepth(cfg, inner.world, clock=inner.clock))
        self.calls = []

    def latest(self, pose, attitude=None):
        frame = self.inner.latest(pose, attitude=attitude)
        self.calls.append((pose, attitude, frame))
        return frame


def test_sim_depth_of_a_body_camera_renders_at_the_reported_attitude(actor_onnx, tmp_path):
    from dprl_flight.sim.camera import render_depth

    f = LockstepFlight(actor_onnx, tmp_path, wrap_depth=BodyCameraDepth)
    f.link.roll, f.link.pitch = 0.08, -0.12  # the autopilot reports a tilted vehicle
    f.run()
    calls = [c for c in f.depth.calls if c[0] is not None]
    assert calls and all(att == (0.08, -0.12) for _, att, _ in calls)
    cam = f.depth.inner.cfg.camera
    # the depth is recorded from the first position on; on the ground a tilted camera sees the ground at 0 m, which
    # the source delivers as 1 mm (near): compare a frame taken in the air
    pose, att, frame = [c for c in calls if c[0][2] > 1.0][-1]
    np.testing.assert_array_equal(frame.depth_m, render_depth(f.world.cylinders, pose, cam, attitude=att))
    assert not np.array_equal(frame.depth_m, render_depth(f.world.cylinders, pose, f.runtime.cfg.camera))


def test_sim_depth_body_camera_without_an_attitude_gives_no_frame(actor_onnx):
    import dataclasses

    from dprl_flight.fly.depth import SimDepth

    runtime = PolicyRuntime(actor_onnx)
    cfg = dataclasses.replace(runtime.cfg, camera=dataclasses.replace(runtime.cfg.camera, mount="body"))
    world = load_world(WORLD)
    body, level = SimDepth(cfg, world, clock=ManualClock()), SimDepth(runtime.cfg, world, clock=ManualClock())
    assert body.uses_attitude and not level.uses_attitude
    pose = (0.0, 0.0, 2.0, 1.0)
    assert body.latest(pose) is None
    np.testing.assert_array_equal(body.latest(pose, attitude=(0.0, 0.0)).depth_m, level.latest(pose).depth_m)


# ------------------------------------------------------------------------------- the floor and the ground rule


def _heights_in_fly(log):
    return np.array([s["position_enu"][2] for _, s in log.messages("/vehicle/state") if s["phase"] == "FLY"])


def test_the_floor_holds_a_diving_policy_above_the_ground(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path, fly=FlyConfig(max_time=8.0, takeoff_alt=3.0, setup_timeout=30.0,
                                                           land_timeout=30.0), wrap_runtime=DivePolicy)
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK and "max-time" in summary.reason, f.out.getvalue()
    heights = _heights_in_fly(log)
    # from 3 m the descent is limited to (z - 1 m) / 2 s: it approaches the 1 m floor and never passes it
    assert heights.min() >= 1.0 and heights[-1] < 1.2, heights
    floors = _safety(log, "floor")
    assert floors and summary.interventions["floor"] >= 60 and "floor 1.00 m" in floors[0]["text"]
    # what the floor let through (the fake link logs ENU): at most (3 m - 1 m) / 2 s down, never the policy's 2 m/s
    vz = [sp["vz"] for _, sp in log.messages("/mavlink/setpoint") if sp["source"] == "safety"]
    assert vz and -1.01 <= min(vz) and max(vz) <= 0.0
    assert not f.link.armed and f.link.mode == "LAND"


class SinkPolicy(ConstantPolicy):
    """A slow descent (0.5 m/s): its stop on the ground is no impact, the low-and-still rule has to find it."""

    ACTION = np.array([0.0, 0.0, -0.5, 0.0])


@pytest.mark.parametrize("policy, rule, after", [(DivePolicy, "touched down", (-0.1, 0.3)),
                                                 (SinkPolicy, "on the ground", (0.9, 1.3))])
def test_without_the_floor_the_ground_rule_ends_the_flight_with_a_crash(actor_onnx, tmp_path, policy, rule, after):
    f = LockstepFlight(actor_onnx, tmp_path, fly=FlyConfig(max_time=30.0, takeoff_alt=3.0, setup_timeout=30.0,
                                                           land_timeout=30.0, floor=False), wrap_runtime=policy)
    touchdown = []

    def note_touchdown(state):
        if f.bridge.phase is Phase.FLY and state.position[2] <= 0.0 and not touchdown:
            touchdown.append(f.clock.monotonic())

    f.link.tamper = note_touchdown
    summary, log = f.run()
    assert summary.exit_code is ExitCode.CRASH and int(summary.exit_code) == 3, f.out.getvalue()
    assert rule in summary.reason and touchdown, summary.reason
    # the fake autopilot says nothing: a 2 m/s dive stopping at once is a touchdown on the next sample; a slow
    # sink is found by the height-and-speed rule fly.ground_time after the touchdown ...
    t_touch = touchdown[0]
    t_last_sp = max(t for t, _, _ in f.link.setpoints)
    assert t_touch + after[0] <= t_last_sp <= t_touch + after[1], (t_touch, t_last_sp)
    # ... and nothing more is commanded: the vehicle is disarmed (unforced, on the ground), never put in LAND
    assert not f.link.armed and f.link.mode == "GUIDED"
    assert [e["phase"] for e in log.events("phase")][-1] == "FLY"
    assert any(e["text"] == "disarmed" for e in log.events("ground"))


def test_a_disarm_by_someone_else_in_flight_stops_commanding_with_its_own_exit_code(actor_onnx, tmp_path):
    f = LockstepFlight(actor_onnx, tmp_path, fly=FlyConfig(max_time=30.0, takeoff_alt=5.0, setup_timeout=30.0,
                                                           land_timeout=30.0))
    disarmed = []

    def gcs_disarm(state):
        if f.bridge.phase is Phase.FLY and not disarmed and f.clock.monotonic() - f.bridge.policy_started > 2.0:
            disarmed.append(f.clock.monotonic())
            f.link.armed = False  # a GCS's forced disarm: the vehicle falls

    f.link.tamper = gcs_disarm
    summary, log = f.run()
    assert summary.exit_code is ExitCode.DISARMED and int(summary.exit_code) == 12, f.out.getvalue()
    assert "disarmed in flight at" in summary.reason
    # the next heartbeat (1 Hz) tells it: no setpoint later than that
    assert max(t for t, _, _ in f.link.setpoints) <= disarmed[0] + 1.1


@pytest.fixture(scope="module")
def body_actor_onnx(tmp_path_factory):
    """An untrained actor whose contract has a body-fixed camera."""
    import subprocess
    import sys

    from .conftest import ROOT

    out = tmp_path_factory.mktemp("policy") / "body.onnx"
    r = subprocess.run([sys.executable, "-m", "dprl_flight.cli.export", "onnx", "--random", "--set",
                        "camera.mount=body", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    return out


class LaggedDepth(DepthWrapper):
    """A camera whose frames arrive LAG seconds after their capture (a real camera's pipeline and USB); notes the
    capture time of each frame it delivers in ALIGN and FLY (`captures`; the last ones are the policy ticks': the
    tick that ends ALIGN is FLY's first)."""

    LAG = 0.15

    def __init__(self, inner, bridge_phase):
        super().__init__(inner)
        self.bridge_phase, self.captures = bridge_phase, []

    def latest(self, pose, attitude=None):
        frame = self.inner.latest(pose, attitude)
        if frame is None:
            return None
        if self.bridge_phase() in (Phase.ALIGN, Phase.FLY):
            self.captures.append(frame.t - self.LAG)
        return DepthFrame(frame.t - self.LAG, frame.depth_m, t_arrival=frame.t, no_data_pixels=frame.no_data_pixels)


class TurnPolicy(ConstantPolicy):
    ACTION = np.array([0.0, 0.0, 0.0, 0.4])  # yaw at 0.4 rad/s: the attitude 0.15 s ago differs by 0.06 rad


def test_a_lagging_body_camera_is_logged_with_its_capture_time_and_the_attitude_then(body_actor_onnx, tmp_path):
    holder = {}
    f = LockstepFlight(body_actor_onnx, tmp_path, wrap_runtime=TurnPolicy,
                       wrap_depth=lambda d: holder.setdefault("d", LaggedDepth(d, lambda: f.bridge.phase)),
                       fly=FlyConfig(max_time=3.0, takeoff_alt=2.0, setup_timeout=30.0, land_timeout=30.0))
    truth = []  # (clock t, yaw) of every state the fake vehicle reports
    f.link.tamper = lambda s: truth.append((f.clock.monotonic(), s.yaw))
    summary, log = f.run()
    assert summary.exit_code is ExitCode.OK, f.out.getvalue()
    ticks = [m for _, m in log.messages("/policy/tick")]
    captures = holder["d"].captures[-len(ticks):]
    assert len(ticks) > 20
    assert all(m["extra"]["depth_age_s"] == pytest.approx(LaggedDepth.LAG, abs=1e-3) for m in ticks)
    # the depth messages carry the capture instant (log clock): LAG before their log time
    assert all(t - m["timestamp"] == pytest.approx(LaggedDepth.LAG * 1e9, abs=1e6)
               for t, m in log.messages("/camera/depth"))
    # the yaw logged with each frame is the vehicle's at the capture (from the ATTITUDE history), not the newest
    t_truth, yaw_truth = np.array(truth).T
    yaw_then = np.unwrap(np.interp(captures, t_truth, np.unwrap(yaw_truth)))
    yaw_now = np.interp(np.array(captures) + LaggedDepth.LAG, t_truth, np.unwrap(yaw_truth))
    seen = np.unwrap([m["extra"]["camera_attitude"][2] for m in ticks])
    late = slice(5, None)  # once the turn is under way
    assert np.abs(seen[late] - yaw_then[late]).max() < 0.025, np.c_[seen, yaw_then, yaw_now][:10]
    assert np.abs(seen[late] - yaw_now[late]).min() > 0.03


def test_the_attitude_history_interpolates_and_refuses_what_is_too_old():
    from dprl_flight.fly.link import VehicleState

    s = VehicleState()
    assert s.attitude_at(1.0) is None  # nothing known
    for t, yaw in ((1.0, 3.0), (1.1, -3.0), (1.2, -2.9)):  # across +-pi
        s.roll, s.pitch, s.yaw = 0.1 * t, -0.2 * t, yaw
        s.note_attitude(t)
    r, p, y = s.attitude_at(1.05)
    assert r == pytest.approx(0.105) and p == pytest.approx(-0.21)
    assert abs(y) == pytest.approx(np.pi, abs=1e-6)  # the short way round, not through 0
    assert s.attitude_at(1.15)[2] == pytest.approx(-2.95)
    assert s.attitude_at(5.0) == (s.roll, s.pitch, s.yaw)  # after the newest: the newest
    assert s.attitude_at(0.95)[2] == 3.0 and s.attitude_at(0.8) is None  # before the oldest: within 0.1 s only

