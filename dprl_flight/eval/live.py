"""A live view of a running evaluation (`dprl-eval ... --live [HOST:]PORT`) on a Foxglove WebSocket server.

Two things are served while the batch of drones flies:

- `/eval/drones` (foxglove.SceneUpdate): every episode of the batch as its own entity, id "world<w>-ep<k>" (the
  episode's world and index, as in the report), an arrow at the drone's pose coloured by its state: flying (blue),
  reached (green), crashed (red), out of area (orange), timeout (grey); metadata: world, episode, state, steps.
  A finished episode stays where it ended in its colour. At most `scene_hz` updates a second, and one whenever
  an episode ends. All drones share the world frame: drones of other worlds
  than the chosen episode's fly through obstacles of their own, which are not drawn.
- One chosen episode (`episode` = (world, k), by default the first) in full, with the flight log's channels
  (`FlightLogWriter(None, live=server)`: /pose, /tf, /trajectory, /camera/depth, /vehicle/state, /policy/tick,
  /mavlink/setpoint, /events and its world's /world/obstacles with the goal, from the episode's start: at once for
  an episode its drone flies first, later for one it flies after others), the same per-decision records as
  `dprl-eval --log-mcap` writes (dprl_flight.eval.evaluate.log_episode_tick).

Pacing: the batch is one simulation, so it is paced as a whole. While the chosen episode flies, the simulation is
held to `rate` x real time (the episode's dt per step: 1.0 = as it would fly, so it can be watched); once it has
ended the rest of the batch runs at full speed, its drones still shown on /eval/drones (at most `scene_hz`
updates a second). `rate=0` never waits. Log times are the simulated time of the batch from the wall clock at its
start (t = start + step * dt), so all channels share one clock, and at rate 1 it is the wall clock.

How it watches: it is `run_episodes`' observer (dprl_flight.eval.metrics), told of the reset and of every step
before and after it runs; it reads the simulator's state only, so the episodes, their order and their metrics are
those of a run without it (tests/eval/test_eval_live.py checks this). `close()` ends its log.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from dprl_flight.eval.metrics import batch_layout

__all__ = ["LiveEvaluation", "DRONES_TOPIC", "STATE_COLOURS"]

DRONES_TOPIC = "/eval/drones"
STATE_COLOURS = {"flying": (0.13, 0.47, 0.87, 1.0), "reached": (0.10, 0.70, 0.25, 1.0),
                 "crashed": (0.90, 0.15, 0.12, 1.0), "out_of_area": (0.95, 0.55, 0.10, 1.0),
                 "timeout": (0.55, 0.55, 0.55, 1.0)}
_END_STATE = {"success": "reached", "crash": "crashed", "out_of_area": "out_of_area", "timeout": "timeout"}


class LiveEvaluation:
    """See the module docstring. `server`: a dprl_flight.flightlog.live.LiveServer (or any LiveSink with a
    `channel` and a `log`); `episodes_per_world` and `batch` as given to run_episodes."""

    def __init__(self, server, policy, worlds, episodes_per_world: int, episode: tuple[int, int] = (0, 0),
                 rate: float = 1.0, scene_hz: float = 10.0, batch: int = 20) -> None:
        w, k = episode
        if not (0 <= w < len(worlds) and 0 <= k < episodes_per_world):
            raise ValueError(f"--live-episode: world {w} episode {k} is not in this evaluation "
                             f"({len(worlds)} worlds x {episodes_per_world} episodes)")
        if not rate >= 0:
            raise ValueError(f"--live-rate must be >= 0, got {rate}")
        self.server, self.policy, self.worlds = server, policy, worlds
        self.episode = (int(w), int(k))
        self.rate = float(rate)
        self.scene_period = 1.0 / scene_hz if scene_hz > 0 else 0.0
        drones, self.copies = batch_layout(worlds, episodes_per_world, batch)
        self.n = len(drones)
        self.share = -(-episodes_per_world // self.copies)
        self.wanted = np.array([min(self.share, episodes_per_world - (i % self.copies) * self.share)
                                for i in range(self.n)])
        self.chosen_drone = w * self.copies + k // self.share
        self.chosen_index = k % self.share  # the chosen episode is this drone's chosen_index-th
        self.dt = float(policy.cfg.dynamics.dt)
        self.dt_ns = int(round(self.dt * 1e9))
        self.done = np.zeros(self.n, dtype=np.int64)
        self.finished: dict[str, tuple] = {}  # entity id -> (position, yaw, state, steps)
        self.chosen_state = "waiting"  # waiting -> flying -> ended
        self.log = None
        self.step = 0
        self.scenes = 0
        self._t0_ns = 0
        self._wall0 = 0.0
        self._last_scene = -1e9
        self._ticks_in_episode = np.zeros(self.n, dtype=np.int64)
        self._lock = threading.Lock()
        self._scene_channel = False

    # ------------------------------------------------------- the observer hooks run_episodes calls

    def _now_ns(self) -> int:
        return self._t0_ns + self.step * self.dt_ns

    def _key(self, i: int) -> tuple[int, int]:
        return int(i // self.copies), int((i % self.copies) * self.share + self.done[i])

    def started(self, env) -> None:
        self._t0_ns = time.time_ns()
        self._wall0 = time.monotonic()
        self.step = 0
        self._publish_scene(env, force=True)

    def before_step(self, env, actions) -> None:
        """The state the policy decided on (pose, depth, observation) and its actions, before the step runs."""
        i = self.chosen_drone
        if self.done[i] == self.chosen_index and self.chosen_state != "ended":
            from dprl_flight.eval.evaluate import log_episode_start, log_episode_tick

            t = self._now_ns()
            if self.log is None:
                from dprl_flight.flightlog.writer import FlightLogWriter

                self.log = FlightLogWriter(None, live=self.server)
                log_episode_start(self.log, t, self.policy, self.worlds[self.episode[0]], env.goal[i].copy())
                self.log.event(t, "info", f"evaluation episode world {self.episode[0]} k {self.episode[1]} "
                                          f"({self.policy.name})")
                self.chosen_state = "flying"
            m = env.model
            tick = {"position": m.position[i].copy(), "velocity": m.velocity[i].copy(), "yaw": float(m.yaw[i]),
                    "yaw_rate": float(m.yaw_rate[i]), "depth_m": env.camera.depth[i].copy(),
                    "depth_u8": env.depth_u8[i:i + 1].copy(), "state": env.state[i:i + 1].copy(),
                    "action": np.asarray(actions[i], dtype=np.float32).copy()}
            log_episode_tick(self.log, t, self.policy, tick)

    def after_step(self, env, result) -> None:
        from dprl_flight.sim.env import END_REASONS

        _, _, term, trunc, info = result
        self.step += 1
        self._ticks_in_episode += 1
        now = info.get("final_privileged", info["privileged"])
        changed = False
        for i in np.flatnonzero(term | trunc):
            if self.done[i] < self.wanted[i]:
                end = END_REASONS[int(info["end_reason"][i])]
                w, k = self._key(i)
                self.finished[f"world{w}-ep{k}"] = (now["position"][i].copy(), float(now["yaw"][i]),
                                                    _END_STATE.get(end, end), int(self._ticks_in_episode[i]))
                changed = True
                if i == self.chosen_drone and self.done[i] == self.chosen_index and self.log is not None:
                    from dprl_flight.eval.evaluate import log_episode_end

                    log_episode_end(self.log, self._now_ns(), end, now["position"][i], float(now["yaw"][i]))
                    self.log.close()
                    self.chosen_state = "ended"
            self.done[i] += 1
            self._ticks_in_episode[i] = 0
        self._publish_scene(env, force=changed)  # an episode's end always goes out (the last one too)
        if self.rate > 0 and self.chosen_state != "ended":
            due = self._wall0 + self.step * self.dt / self.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    # ---------------------------------------------------------------------------------------------- scene

    def _publish_scene(self, env, force: bool = False) -> None:
        wall = time.monotonic()
        if not force and wall - self._last_scene < self.scene_period:
            return
        self._last_scene = wall
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        t = self._now_ns()
        entities = [self._entity(eid, pos, yaw, state, steps, t) for eid, (pos, yaw, state, steps)
                    in self.finished.items()]
        m = env.model
        for i in range(self.n):
            if self.done[i] < self.wanted[i]:
                w, k = self._key(i)
                entities.append(self._entity(f"world{w}-ep{k}", m.position[i], float(m.yaw[i]), "flying",
                                             int(self._ticks_in_episode[i]), t))
        self._send(SceneUpdate(entities=entities), t)

    def _entity(self, eid: str, position, yaw: float, state: str, steps: int, t: int):
        from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

        from dprl_flight.flightlog.writer import WORLD_FRAME

        x, y, z = (float(v) for v in position)
        r, g, b, a = STATE_COLOURS.get(state, STATE_COLOURS["timeout"])
        arrow = ArrowPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z),
                                         orientation=Quaternion(x=0.0, y=0.0, z=float(np.sin(yaw / 2)),
                                                                w=float(np.cos(yaw / 2)))),
                               shaft_length=0.8, shaft_diameter=0.25, head_length=0.6, head_diameter=0.6,
                               color=Color(r=r, g=g, b=b, a=a))
        w, _, k = eid[len("world"):].partition("-ep")
        entity = SceneEntity(frame_id=WORLD_FRAME, id=eid, arrows=[arrow], metadata=[
            KeyValuePair(key="world", value=w), KeyValuePair(key="episode", value=k),
            KeyValuePair(key="state", value=state), KeyValuePair(key="steps", value=str(steps))])
        entity.timestamp.FromNanoseconds(t)
        return entity

    def _send(self, msg, t: int) -> None:
        if not self._scene_channel:
            from mcap_protobuf.schema import build_file_descriptor_set

            self.server.channel(DRONES_TOPIC, msg.DESCRIPTOR.full_name, "protobuf",
                                build_file_descriptor_set(message_class=type(msg)).SerializeToString(), "protobuf")
            self._scene_channel = True
        self.server.log(DRONES_TOPIC, msg.SerializeToString(), t)
        self.scenes += 1

    def close(self) -> None:
        if self.log is not None and not self.log.closed:
            self.log.close()
