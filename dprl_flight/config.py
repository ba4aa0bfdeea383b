"""One typed configuration with the paper's defaults in one place.

Every parameter of the paper (its tables; docs/conventions.md) is a field below, grouped as the paper groups them.
A config is loaded from TOML or YAML, overridden with ``group.key=value`` strings (the CLI's ``--set``), validated
(an unknown key or a wrong type is an error naming the key), and saved beside every run's outputs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dprl_flight.learn.critic_modes import CRITIC_MODE_NAMES


class ConfigError(ValueError):
    """A config file, override or value is wrong; the message names the key (and the file)."""


# --------------------------------------------------------------------------------------------- groups


@dataclass
class WorldConfig:
    """Obstacle world and task geometry (paper: 70 cylinders r 2.5 m h 15 m inside a 60 m circle)."""

    generator: Literal["paper", "random", "forest", "urban", "mixed"] = "paper"
    """World generator used when no world file is given: `paper` (the paper's forest), `random`, or one of every
    solid kind: `forest`, `urban`, `mixed` (docs/worlds.md, "Generators")."""
    num_obstacles: int = 70
    """Number of vertical cylinders."""
    radius: tuple[float, float] = (2.5, 2.5)
    """Cylinder radius range in metres (min, max); the paper uses a fixed 2.5 m."""
    height: tuple[float, float] = (15.0, 15.0)
    """Cylinder height range in metres (min, max); the paper uses a fixed 15 m."""
    area_radius: float = 60.0
    """Cylinder centres lie inside this circle around the origin (metres)."""
    min_spacing: float = 2.0
    """Minimum free gap between two cylinder surfaces (metres), so that the forest is flyable."""
    start_keepout: float = 6.0
    """No cylinder surface closer than this to the start position (metres)."""
    bounds_x: tuple[float, float] = (-85.0, 85.0)
    """Flight area along x (metres); leaving it ends the episode."""
    bounds_y: tuple[float, float] = (-85.0, 85.0)
    """Flight area along y (metres)."""
    bounds_z: tuple[float, float] = (0.2, 15.0)
    """Flight area along z (metres); below the lower bound counts as a ground crash."""
    start: tuple[float, float, float] = (0.0, 0.0, 5.0)
    """Start position (metres, world frame, z up)."""
    goal_circle_radius: float = 65.0
    """When a world has no fixed goal, each episode samples it on this circle at a random bearing."""
    goal_height: float = 5.0
    """Height of sampled goals (metres)."""
    mesh: str | None = None
    """A triangle mesh file (OBJ, PLY, STL, glTF via trimesh) of a real site added to every generated world (metres,
    the world's frame, ground at z = 0; docs/worlds.md, "A user's own site: mesh worlds"); a world file names its
    own with its "mesh" entry. None: no mesh."""


@dataclass
class CameraConfig:
    """Level-mounted pinhole depth camera (paper/official code: HFOV 120 deg, 320x240 captured, 100x80 used)."""

    width: int = 100
    """Image width the policy sees (pixels)."""
    height: int = 80
    """Image height the policy sees (pixels)."""
    hfov_deg: float = 120.0
    """Horizontal field of view (degrees)."""
    capture_width: int = 320
    """Width of the simulated sensor; with `capture_height` it fixes the vertical FOV (square sensor pixels)."""
    capture_height: int = 240
    """Height of the simulated sensor (pixels)."""
    render: Literal["direct", "resize"] = "direct"
    """`direct`: cast one ray per output pixel (fast); `resize`: render at the capture size and resize
    with area interpolation (the paper's pipeline, ~10x slower)."""
    max_range: float = 50.0
    """Depth beyond this is clipped to it (metres); the uint8 encoding maps 0 m -> 255, max_range -> 0."""
    stereo_baseline: float = 0.0
    """Stereo baseline B (metres) for `noise.model = "stereo"`; 0: not a stereo camera (the paper's)."""
    disparity_sigma: float = 0.08
    """Stereo: standard deviation of the matched disparity (pixels of the capture width); depth error
    sigma_z = z^2 * disparity_sigma / (f * B), f the focal length in capture pixels (docs/depth_sensors.md)."""
    disparity_step: float = 1.0 / 32.0
    """Stereo: the disparity quantum (subpixel resolution, capture pixels; 0: unquantised)."""
    max_disparity: float = 126.0
    """Stereo: the largest disparity searched (capture pixels); it sets the minimum range f * B / max_disparity."""
    mount: Literal["level", "body"] = "level"
    """`level`: the camera stays level whatever the vehicle's roll and pitch (the paper's); `body`: fixed to the
    body, it rolls and pitches with the vehicle (docs/camera.md)."""
    mount_pitch_deg: float = 0.0
    """The camera's fixed tilt on its mount (degrees, positive up); with `level` a gimbal holds that tilt."""
    mount_pitch_range_deg: tuple[float, ...] = ()
    """Domain randomisation: each episode draws the mount pitch uniformly from [lo, hi] (degrees) instead of
    mount_pitch_deg, as mounts are never exactly where the CAD says; empty: always mount_pitch_deg."""

    def fixed(self) -> "CameraConfig":
        """This camera without the mount randomisation (what evaluations fly)."""
        return dataclasses.replace(self, mount_pitch_range_deg=())

    @property
    def vfov_deg(self) -> float:
        """Vertical FOV: the capture sensor's aspect with square pixels (104.8 deg for the defaults)."""
        half = math.tan(math.radians(self.hfov_deg) / 2) * self.capture_height / self.capture_width
        return math.degrees(2 * math.atan(half))


@dataclass
class NoiseConfig:
    """Partial observability: depth and self-state noise (paper section 3.2, table 2)."""

    salt_pepper: bool = True
    """Depth stage 1: salt-and-pepper noise on."""
    salt_pepper_p: float = 0.005
    """Probability that a pixel is replaced by 0 or 255 (half each)."""
    gaussian: bool = True
    """Depth stage 2: additive Gaussian noise on (added in floating point, then clipped to 0..255)."""
    gaussian_mean: float = 0.0
    """Mean of the depth Gaussian noise (0..255 scale)."""
    gaussian_sigma: float = 3.0
    """Standard deviation of the depth Gaussian noise (0..255 scale)."""
    motion_blur: bool = True
    """Depth stage 3: horizontal box motion blur on."""
    motion_blur_kernel: int = 3
    """Motion-blur kernel length k_mb (pixels, odd)."""
    state: bool = True
    """Gaussian noise on every entry of the normalised self-state."""
    state_sigma: float = 0.016
    """Standard deviation of the self-state noise (on the [-1, 1] normalised scale)."""
    state_clip: float = 5.0 / 127.5
    """The self-state noise is clipped to +-this before it is added (official code: 5 on its 0..255 scale)."""
    level_range: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation: each episode draws a noise level uniformly from [lo, hi] that multiplies
    salt_pepper_p, gaussian_sigma and state_sigma, so that a policy cannot rely on one noise texture
    ((1, 1): the paper's fixed noise)."""
    blur_kernels: tuple[int, ...] = ()
    """Domain randomisation: each episode draws its motion-blur kernel length from these odd values (1 = no blur);
    empty: always motion_blur_kernel."""
    model: Literal["paper", "stereo"] = "paper"
    """Depth noise model: `paper` (the stages above) or `stereo` (a stereo depth camera from the camera's
    stereo_baseline, disparity_sigma, disparity_step and max_disparity: range-squared error, minimum range,
    quantised disparity, invalid pixels; docs/depth_sensors.md). The self-state noise is the same for both."""
    invalid_fraction: float = 0.01
    """Stereo: fraction of pixels with no data at random (texture-less patches, glare); level_range scales it."""
    occlusion: bool = True
    """Stereo: no data in the band the right imager cannot see, left of every near edge (its width in capture
    pixels is the disparity jump)."""
    occlusion_threshold: float = 1.0
    """Stereo: the smallest disparity jump (capture pixels) between horizontal neighbours that makes an occlusion."""

    stereo_fraction: float = 0.0
    """Domain randomisation of the sensor model (with model `paper`): each episode draws the stereo model with this
    probability (needs camera.stereo_baseline > 0), so that one policy meets both noise textures; 0: never."""

    def fixed(self) -> "NoiseConfig":
        """This noise without the randomisation: what evaluations use, so that every run is scored alike."""
        return dataclasses.replace(self, level_range=(1.0, 1.0), blur_kernels=(), stereo_fraction=0.0)


@dataclass
class DynamicsConfig:
    """Vehicle dynamics: command ranges and action frame (every backend), the light model's lags and limits (their
    defaults fitted to the JSBSim F450's closed loop: benchmarks/fit_light_to_jsbsim.py), its optional attitude model
    and domain randomisation, and the backend choice with the JSBSim aircraft and its controller gains
    (docs/dynamics.md)."""

    dt: float = 0.1
    """One action is held for this long (seconds)."""
    substeps: int = 10
    """Integration substeps per action."""
    vxy_max: float = 3.0
    """Horizontal velocity command range +-vxy_max (m/s)."""
    vz_max: float = 2.0
    """Vertical velocity command range +-vz_max (m/s)."""
    yaw_rate_max: float = 0.3
    """Yaw-rate command range +-yaw_rate_max (rad/s)."""
    action_frame: Literal["heading", "world"] = "heading"
    """`heading`: velocities in the yaw-rotated, gravity-aligned frame (x forward, y left, z up), rotated to the
    world at the start of each action like an autopilot's BODY_NED setpoint; `world`: world-frame velocities."""
    velocity_time_constant: float = 0.2
    """Light model: first-order lag of the horizontal velocity response (seconds)."""
    vertical_time_constant: float = 0.175
    """Light model: first-order lag of the vertical velocity response (seconds)."""
    yaw_rate_time_constant: float = 0.06
    """Light model: first-order lag of the yaw-rate response (seconds)."""
    max_acceleration: float = 4.75
    """Light model: limit on the norm of the horizontal tracking acceleration (m/s^2)."""
    max_vertical_acceleration: float = 4.0
    """Light model: limit on the vertical tracking acceleration, up and down (m/s^2)."""
    max_yaw_acceleration: float = 5.0
    """Light model: limit on the yaw acceleration (rad/s^2)."""
    latency: float = 0.0
    """Light model: command latency (seconds, <= 1): a command acts this long after its action starts, the previous
    ones holding until then (a link's and companion computer's delay; 0: the simulator's commands arrive at once)."""
    velocity_delay: float = 0.09
    """Light model: dead time of the velocity response on top of `latency` (seconds): a multirotor tilts before it
    accelerates; the yaw rate has none."""
    attitude_model: bool = False
    """Light model: model roll and pitch, as the tilt that produces the tracking acceleration (a multirotor
    accelerates by tilting its thrust), followed with a first-order lag; a body-fixed camera then tilts with it.
    Off: roll = pitch = 0 (the paper's level world)."""
    tilt_time_constant: float = 0.025
    """Light model with attitude_model: first-order lag of roll and pitch behind their set-points (seconds)."""
    max_tilt_deg: float = 35.0
    """Light model with attitude_model: the largest roll / pitch (degrees)."""
    time_constant_scale: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation (light model): each episode multiplies every time constant above by one factor drawn
    uniformly from [lo, hi]; (1, 1): off."""
    acceleration_scale: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation (light model): each episode multiplies the horizontal and yaw acceleration limits by a
    factor drawn from [lo, hi]; (1, 1): off."""
    thrust_margin_scale: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation (light model): each episode multiplies the upward acceleration limit by a factor from
    [lo, hi] (a heavier vehicle, or weaker batteries, climb less hard); (1, 1): off."""
    latency_range: tuple[float, ...] = ()
    """Domain randomisation (light model): each episode draws its latency uniformly from [lo, hi] seconds instead of
    `latency`; empty: always `latency`."""
    action_space: Literal["velocity", "forward"] = "velocity"
    """The policy's action: `velocity` is the paper's 4-D [vx, vy, vz, yaw_rate]; `forward` its 3-D ablation
    [forward speed along the heading in [0, vxy_max], vz, yaw_rate] (no lateral motion; needs action_frame
    `heading`). Either way the vehicle receives a 4-D velocity + yaw-rate command (observation.action_to_command)."""
    backend: Literal["light", "jsbsim"] = "light"
    """Vehicle dynamics (dprl_flight.sim.dynamics.BACKENDS): `light` is the first-order model above; `jsbsim` a
    six-degree-of-freedom JSBSim aircraft (`jsbsim_aircraft`) under the project's cascaded controller
    (docs/dynamics.md). The `jsbsim_*` fields below apply to `jsbsim` only."""
    jsbsim_aircraft: str = "F450"
    """JSBSim aircraft directory name under `<jsbsim_root>/aircraft/`."""
    jsbsim_root: str = ""
    """JSBSim data directory (with aircraft/, engine/, systems/); empty: the one shipped with the jsbsim package."""
    jsbsim_rate_hz: float = 250.0
    """FDM and controller rate (Hz, >= 200); dt * jsbsim_rate_hz must be a whole number."""
    jsbsim_vel_p: tuple[float, float] = (3.0, 4.0)
    """Velocity loop proportional gains (horizontal, vertical): acceleration per m/s of error (1/s)."""
    jsbsim_vel_i: tuple[float, float] = (0.1, 0.8)
    """Velocity loop integral gains (horizontal, vertical) (1/s^2); the vertical one absorbs the hover-trim error."""
    jsbsim_max_tilt_deg: float = 35.0
    """Largest roll / pitch the velocity loop asks for (degrees)."""
    jsbsim_max_accel: tuple[float, float] = (6.0, 4.0)
    """Acceleration command limits (horizontal norm, vertical) (m/s^2)."""
    jsbsim_att_p: float = 8.0
    """Attitude loop: body-rate command per radian of roll / pitch error (1/s)."""
    jsbsim_max_rate: float = 3.5
    """Roll / pitch rate command limit (rad/s)."""
    jsbsim_rate_p: tuple[float, float] = (0.12, 0.3)
    """Rate loop proportional gains (roll and pitch, yaw): normalised motor differential per rad/s."""
    jsbsim_rate_i: tuple[float, float] = (0.1, 0.2)
    """Rate loop integral gains (roll and pitch, yaw) (per rad)."""
    jsbsim_rate_d: float = 0.002
    """Rate loop derivative gain on the measured roll / pitch rates (s per rad/s)."""

    @property
    def randomized(self) -> bool:
        """Whether any light-model randomisation field is on."""
        return (self.time_constant_scale != (1.0, 1.0) or self.acceleration_scale != (1.0, 1.0)
                or self.thrust_margin_scale != (1.0, 1.0) or len(self.latency_range) > 0)

    def fixed(self) -> "DynamicsConfig":
        """These dynamics without the randomisation (what evaluations fly)."""
        return dataclasses.replace(self, time_constant_scale=(1.0, 1.0), acceleration_scale=(1.0, 1.0),
                                   thrust_margin_scale=(1.0, 1.0), latency_range=())

    @property
    def action_high(self) -> tuple[float, float, float, float]:
        """Upper bounds of [vx, vy, vz, yaw_rate]; the ranges are symmetric."""
        return (self.vxy_max, self.vxy_max, self.vz_max, self.yaw_rate_max)


@dataclass
class RewardConfig:
    """Equation 1 of the paper plus the sparse terminal rewards."""

    eta_r: float = 5.0
    """Weight of the progress reward r_e."""
    eta_p: float = 0.5
    """Weight of the path penalty p_p (distance to the start-goal line and height error)."""
    eta_o: float = 1.0
    """Weight of the obstacle penalty p_o."""
    eta_v: float = 0.0
    """Weight of the view penalty p_v, not in the paper (0: none): the horizontal speed as a fraction of vxy_max
    (at most 1) times how far outside the view cone the vehicle flies, clip((|b| - c) / (pi - c), 0, 1), b the
    angle of the horizontal velocity from the heading and c `view_half_angle_deg`. The paper's action space flies
    any way regardless of where the camera looks, and the privileged critic sees obstacles all round, so nothing
    in the paper's reward tells the actor that it is blind flying sideways or backwards; a `fast` seed that never
    learned flew backwards (|b| > 90 deg) in 30 % of its steps (benchmarks/seed_diagnosis.py)."""
    view_half_angle_deg: float | None = None
    """Half-angle c of the view cone of p_v (degrees); None: half the camera's horizontal field of view."""
    progress_form: Literal["metres", "per_goal_distance"] = "metres"
    """`metres`: progress in metres clipped to +-1 per step (the official code; learns); `per_goal_distance`:
    equation 1 as printed, progress divided by the start-goal distance d_g (hovering is a trap: docs/conventions.md,
    "Reward")."""
    shaped_divisor: float | None = None
    """The shaped sum is divided by this before clipping to [-1, 1]; None: 3 for `metres` (official code), 1 for
    `per_goal_distance` (as printed)."""
    line_scale: float = 10.0
    """d_l is divided by this in p_p (metres)."""
    height_scale: float = 5.0
    """(z - z_g) is divided by this in p_p (metres)."""
    safe_distance: float = 4.0
    """d_s: the obstacle penalty starts below this distance to an obstacle surface (metres)."""
    crash_distance: float = 1.0
    """d_c: closer than this to an obstacle surface is a crash (metres)."""
    obstacle_distance_source: Literal["map", "depth"] = "map"
    """Where d_o comes from: `map` (privileged, exact) or `depth` (the noisy image the actor sees)."""
    goal_reward: float = 10.0
    """Reward of the step that reaches the goal (replaces the shaped reward)."""
    crash_reward: float = -5.0
    """Reward of the step that crashes or leaves the flight area (replaces the shaped reward)."""

    @property
    def divisor(self) -> float:
        if self.shaped_divisor is not None:
            return self.shaped_divisor
        return 3.0 if self.progress_form == "metres" else 1.0


@dataclass
class EpisodeConfig:
    """Episode ends."""

    max_steps: int = 500
    """Steps before truncation (a time limit: learners bootstrap through it)."""
    accept_radius: float = 2.0
    """Within this distance of the goal is a success (metres)."""
    start_yaw: Literal["goal", "random"] = "goal"
    """Initial heading: facing the goal, or uniform at random."""


@dataclass
class ObservationConfig:
    """The self-state the policy sees and its normalisation to [-1, 1]."""

    goal_scale: tuple[float, float, float] = (65.0, 65.0, 5.0)
    """The goal offset (dx, dy, dz) is divided by these (metres); velocities by the action ranges."""
    yaw_deviation_scale: float = math.pi / 2
    """The yaw deviation to the goal bearing is divided by this and saturates at +-1 (radians)."""
    state_layout: Literal["paper8", "planar6"] = "paper8"
    """`paper8`: the paper's 8-dim self-state [dx, dy, dz, vx, vy, vz, yaw deviation, yaw rate]; `planar6`: its
    ablation's 6-dim state [horizontal goal distance, dz, horizontal speed, vz, yaw deviation, yaw rate] (the
    "31-dim" state: 25 CNN features + 6)."""


@dataclass
class TrainConfig:
    """DPRL training: asymmetric TD3 (paper table 2) and the multi-environment exploration."""

    privileged: Literal[CRITIC_MODE_NAMES] = "clean"
    """What the critic sees: `none` (the actor's noisy inputs; the TD3 baseline), `clean` (its own CNN on the clean
    depth + the clean state: the paper's DPRL), `clean+noisy` (both branches, the official code), `compact` (an MLP
    on the clean state + map features: clean range profile and nearest-obstacle vector; fast on a CPU),
    `noisy-compact` (the same MLP on the actor's noisy inputs: noisy state + per-column nearest range read from the
    noisy depth image; `compact` without privileged information, at the same cost)."""
    critic_shared_encoder: bool = False
    """The twin Q heads share one depth encoder (the official code) instead of one each."""
    critic_layer_norm: bool = False
    """LayerNorm after each hidden layer of the critics' heads (as in DroQ / RLPD): bounds the features the Q values
    are read from, against the critic's over-estimation blow-ups."""
    critic_dropout: float = 0.0
    """Dropout rate in the critics' heads (DroQ; with critic_layer_norm); 0: none. Target values use the target
    critic in eval mode (no dropout)."""
    actor_norm: Literal["batch", "layer"] = "batch"
    """Normalisation in the actor's depth CNN: `batch` (the paper's BatchNorm) or `layer` (GroupNorm with one group:
    per-sample, no running statistics, so training and evaluation behave alike and an averaged actor needs no
    re-estimated statistics)."""
    augment_shift: int = 0
    """DrQ image augmentation: each update shifts every sampled depth image (the actor's, and a CNN critic's) by a
    random whole number of pixels up to this many in each direction (edge pixels repeated); 0: none."""
    num_envs: int = 3
    """Environments (obstacle layouts and seeds) feeding the one buffer; 1 vs 3 is the paper's distributed ablation."""
    world_generator: Literal["paper", "random", "forest", "urban", "mixed"] = "paper"
    """Generator of the training layouts; env i uses world seed `world_seed + i`."""
    world_variants: tuple[str, ...] = ()
    """A mix of training layouts: env i's layout comes from entry i % len, each `GENERATOR` or `GENERATOR; KEY=VALUE;
    ...` with `world` fields, e.g. `random; num_obstacles=110; radius=[1.0, 4.0]`; () = every env from
    `world_generator` and `world`. Evaluations keep `world_generator` and `world` (the held-out test set)."""
    world_seed: int = 2024
    """World seed of env 0 (2024 = sim/worlds/paper_train.json)."""
    total_steps: int = 330_000
    """Environment steps (transitions) to collect."""
    learning_starts: int = 2000
    """Transitions collected with uniform random actions before learning starts."""
    buffer_size: int = 50_000
    """Replay buffer capacity (transitions)."""
    batch_size: int = 128
    """Minibatch size of each update."""
    replay_alpha: float = 0.0
    """Prioritised replay (Schaul et al. 2016, proportional): a transition is drawn with probability proportional to
    (|TD error| + 1e-3)^replay_alpha, a new one at the largest priority so far, and the critic loss is weighted by
    importance-sampling weights; 0: uniform replay (TD3). 0.6 is the paper's value."""
    replay_beta: float = 0.4
    """Exponent of the importance-sampling weights (N P(i))^-beta at the start of a run, annealed linearly to 1 at
    `total_steps` (with replay_alpha > 0)."""
    demonstrations: int = 0
    """Episodes flown by the map-building planner (`dprl-eval planner`: the actor's own noisy depth and state, plus
    the goal) in the training worlds before learning starts, on the run's envs, with everything the buffer stores
    recorded (the actor's noisy observations, the critic's privileged ones): ordinary transitions, kept in a buffer of
    their own (the run folder's demonstrations.npz, which a resumed run reloads). 0: none. Their collection time counts
    in the run's wall clock. Needs observation.state_layout = paper8, action_frame heading and a level camera (what
    the planner reads)."""
    demo_ratio: float = 0.5
    """With demonstrations: the fraction of each batch drawn from them, the rest from the online buffer (RLPD's
    symmetric sampling, Ball et al. 2023: 0.5)."""
    bc_weight: float = 0.0
    """With demonstrations: a behaviour-cloning term on the batch's demonstration rows added to the actor's loss,
    bc_weight * mean|Q| * mean ||pi(s) - a||^2 on normalised actions (TD3+BC, Fujimoto & Gu 2021, with its
    alpha = 1 / bc_weight: 0.4 is its 2.5); 0: none."""
    bc_decay_steps: int = 0
    """The BC weight falls linearly from bc_weight to 0 over this many env steps after learning_starts (0: constant),
    so the critic, not the teacher, has the last word."""
    gamma: float = 0.99
    """Discount factor."""
    n_step: int = 1
    """Steps of reward summed before bootstrapping (1 = TD3 as in the paper; 3 as in DrQ-v2 passes crash penalties
    back faster). Stops at episode ends; a truncated episode bootstraps from its final observation."""
    learning_rate: float = 3e-4
    """Adam learning rate of actor and critics."""
    learning_rate_final: float = 1.0
    """Fraction of `learning_rate` reached at `total_steps`, linearly in env steps from `learning_starts` (1: a
    constant rate, as in TD3). Below 1 the policy moves less late in the run, where the deterministic SR swings
    (measured at 0.1 on 3 seeds: no steadier)."""
    tau: float = 0.005
    """Soft target update coefficient."""
    actor_ema: float = 0.0
    """Polyak rate of a slowly averaged copy of the actor, updated with every actor update (0: none). Evaluations
    then also score the averaged actor (eval.csv columns `ema_*`): TD3's deterministic SR swings 10-20 points
    between evaluations, and a weight average over ~1/actor_ema actor updates is the usual remedy. Its BatchNorm
    statistics are its own, re-estimated before each evaluation (`actor_ema_refit`): with the online actor's copied
    statistics it measured worse than the actor (benchmarks/ema_batchnorm_refit.py)."""
    actor_ema_refit: int = 20000
    """Replay-buffer observations (a uniform sample) on which the averaged actor's BatchNorm statistics are
    re-estimated before each evaluation; checkpoints hold the statistics of the latest one."""
    policy_delay: int = 2
    """Actor and target updates every `policy_delay` critic updates."""
    exploration_noise: float = 0.1
    """Gaussian exploration noise std, as a fraction of each action's range."""
    actor_preact_penalty: float = 0.0
    """Weight of mean(u^2), u the actor's pre-tanh outputs, added to its loss (the SAC reference code's
    pre-activation regulariser); 0: none. A tanh deep in saturation passes the actor almost no gradient, however
    much the critic asks for another action: trained `fast` actors sit at |u| ~ 6-9 on vx and 3-8 on vy
    (benchmarks/seed_diagnosis.py)."""
    target_noise: float = 0.2
    """Target policy smoothing noise std (fraction of the action range)."""
    target_noise_clip: float = 0.5
    """Clip of the target smoothing noise (fraction of the action range)."""
    updates_per_step: float = 1.0
    """Gradient updates per batch step of all envs (the paper's train_freq 1 with 3 envs: 1 update per 3 transitions)."""
    collector: Literal["inline", "async", "ray"] = "inline"
    """How experience is collected: in the learner's process, in worker processes, or in Ray actors."""
    workers: int = 2
    """Worker processes / Ray actors for the `async` and `ray` collectors (envs are split among them)."""
    weight_sync_interval: int = 50
    """Updates between actor-weight broadcasts to async/ray workers."""
    ray_address: str = ""
    """Ray cluster to join (`auto`, `ray://host:port`); empty: start a local Ray."""
    eval_interval: int = 10_000
    """Environment steps between evaluations of the deterministic policy."""
    eval_episodes: int = 30
    """Episodes per evaluation (spread over the held-out worlds)."""
    eval_worlds: int = 10
    """Held-out evaluation layouts (generator `world_generator`, seeds never used for training)."""
    eval_validation_worlds: int = 0
    """Validation layouts (generator `world_generator`, seeds apart from the training and held-out ones), scored
    like the held-out worlds (eval.csv columns validation_*); 0: none. With them best.pt is selected on them instead
    of on the training world: one layout the policy trained in is a noisy, optimistic proxy of the held-out SR
    (replayed over 8 `fast` seeds, the training-world selection scored 1.5 points under the final averaged actor,
    docs/results.md), while fresh layouts from the same generator estimate it without touching the test set."""
    eval_train_world: bool = True
    """Also evaluate in env 0's training layout (the paper's 'training world' figure)."""
    checkpoint_interval: int = 10_000
    """Environment steps between checkpoints (also written on SIGINT/SIGTERM and at the end)."""
    save_buffer: bool = False
    """Also save the replay buffer with each checkpoint (large: ~0.4-0.8 GB at 50 000 transitions)."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Learner device."""
    bf16: bool | str = "auto"
    """bfloat16 autocast for the learner's forward passes: `"auto"` (on only where the hardware has native bf16: a
    CPU with AMX or AVX512-BF16, ~30 % faster there; a CUDA GPU with bf16 support), `true` or `false` to force it (on
    a CPU without native bf16, bf16 is several times slower than fp32). The run's first line and config.toml say
    which precision "auto" chose and why."""
    torch_threads: int = 0
    """torch intra-op threads for the learner (0: all cores)."""
    curriculum: bool = False
    """Obstacle-density curriculum (official code): start with few obstacles, level up at `curriculum_success`."""
    curriculum_levels: tuple[int, ...] = (0, 10, 15, 20, 25, 70)
    """Obstacle counts of the curriculum levels."""
    curriculum_success: float = 0.8
    """Recent training success rate that advances a level."""
    log_interval: int = 1000
    """Environment steps between progress-log rows (CSV and TensorBoard)."""


@dataclass
class Config:
    """Everything a simulation run needs; later groups (training, flight) are added by their issues."""

    seed: int = 0
    """Master seed: worlds, goals, noise and exploration derive from it."""
    world: WorldConfig = field(default_factory=WorldConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> "Config":
        _check_values(self)
        return self


@dataclass
class FlyConfig:
    """The flight bridge (dprl-fly): its rates, timeouts, safety limits and geofence. Every flight log records it."""

    rate_hz: float = 10.0
    """Policy ticks per second (the simulator's 0.1 s action)."""
    max_time: float = 120.0
    """Seconds of policy flight (FLY) before landing anyway."""
    setup_timeout: float = 90.0
    """Seconds allowed for each of heartbeat, local position, arming and take-off."""
    land_timeout: float = 60.0
    """Seconds to wait for the touchdown (disarm) after commanding the land mode."""
    takeoff_alt: float | None = None
    """Take-off height in metres; unset: the world's start height (5 m in the paper), else 5 m."""
    align: bool = True
    """Yaw in place to face the goal before the policy flies (every training episode starts facing it)."""
    align_tolerance_deg: float = 10.0
    """Heading error at which ALIGN hands over to the policy."""
    align_timeout: float = 30.0
    """Seconds of ALIGN after which the policy takes over anyway."""
    geofence: tuple[float, ...] = ()
    """[xmin, xmax, ymin, ymax, zmin, zmax] ENU metres; empty: the world's bounds (without a world: +-100 m, 0.2-30 m).
    The ground is never a fence (take-off and landing happen below the lower bound)."""
    min_goal_height: float = 1.0
    """A goal lower than this (metres above the local origin) is refused at start."""
    goal_clearance: float = 1.0
    """A goal closer than this to an obstacle surface of the world (the crash distance) is refused at start."""
    depth_max_age: float = 0.3
    """Depth older than this (seconds, by its capture stamp or by its arrival, whichever is older) brakes."""
    depth_future_tolerance: float = 0.05
    """A depth frame stamped further than this ahead of the receiver's clock is rejected (a wrong clock would
    otherwise defeat depth_max_age)."""
    state_max_age: float = 0.5
    """Vehicle state (LOCAL_POSITION_NED, ATTITUDE) older than this brakes."""
    heartbeat_timeout: float = 5.0
    """Seconds without an autopilot heartbeat after which the bridge stops commanding (the autopilot's own failsafe
    acts). MAVLink's guidance is to declare a link lost after ~3-5 missed 1 Hz heartbeats; state freshness is
    guarded separately by state_max_age."""
    max_plausible_speed: float = 30.0
    """A reported speed above this (m/s) is implausible for a multirotor: brake and hold, do not feed the policy."""
    max_plausible_distance: float = 10_000.0
    """A reported position further than this (metres) from the local origin is implausible: brake and hold."""
    floor: bool = True
    """A floor under ALIGN and FLY at fly.min_height: no command may descend below it (the safety layer's `floor`
    verdict removes the descending part). false: none (the ground rule still ends a flight that meets the ground)."""
    min_height: float = 1.0
    """The floor's height, metres above the take-off point."""
    ceiling: bool = True
    """A ceiling fly.ceiling_margin below the geofence's top: above it no command may climb (the `ceiling` verdict)."""
    ceiling_margin: float = 1.0
    """Metres below the geofence's top."""
    floor_approach_s: float = 2.0
    """Near the floor (or ceiling) the vertical speed towards it is limited to the distance left / this many seconds:
    the autopilot's ~1 s velocity lag then brings the vehicle to rest near the floor, not through it."""
    ground_height: float = 0.5
    """The ground rule: in FLY, a vehicle lower than this (metres above the take-off point) ..."""
    ground_speed: float = 0.3
    """... with a vertical speed under this (m/s; the horizontal one is not asked: a vehicle can slide on the
    ground) ..."""
    ground_time: float = 1.0
    """... for this many seconds is on the ground (for an autopilot that reports neither a landed state nor a crash):
    commanding ends, the vehicle is landed / disarmed, exit 3 CRASH. A landed state ON_GROUND (EXTENDED_SYS_STATE) or
    a crash / "Hit ground" STATUSTEXT ends the flight the same way at once."""
    ground_impact_speed: float = 1.0
    """... or at once when a descent at least this fast (m/s) stops to under ground_speed from one position sample
    to the next down there: a touchdown (no autopilot brakes 1 m/s in a tenth of a second in the air), which ends
    the flight without waiting ground_time; on a loaded machine a real-time simulator's estimate settles slowly."""
    max_position_jump: float = 1.5
    """A reported position further than this (metres, plus what 1 g could add over the gap) from where the last
    plausible position and the reported velocities put the vehicle is a jump (a glitch, a spoofed or corrupt report):
    verdict `jump`, brake, not fed to the policy, left out of the log's /pose and the flight's metrics."""
    position_jump_reset_s: float = 1.0
    """A jump that persists this many seconds is taken as the estimator's reset: the new position becomes the
    reference (braking until then)."""
    below_ground_margin: float = 1.0
    """Armed in ALIGN / FLY, a reported height more than this below the take-off point is implausible (the vehicle
    cannot be under the ground): verdict `below_ground`, brake, not fed to the policy; the low-and-still ground rule
    ignores it."""
    below_floor_margin: float = 0.3
    """Armed in ALIGN / FLY with the floor on, a vehicle more than this below the floor (it sank or was pushed there):
    verdict `below_floor`, horizontal motion and yaw stopped and a climb back at (depth under the floor) /
    floor_approach_s, at least 0.2 m/s."""
    max_tilt_deg: float = 60.0
    """A roll or pitch beyond this (degrees; no multirotor flies there on purpose, and a body-fixed camera then looks
    at the sky or the ground) ..."""
    max_tilt_time: float = 0.5
    """... for longer than this many seconds: verdict `tilt`, brake (the autopilot levels the vehicle), the policy not
    fed."""
    recording_pace: Literal["recorded", "fast"] = "recorded"
    """A recorded camera (`--depth realsense-file:`, `rosbag:`): its frames at their recorded intervals on the
    bridge's clock ("recorded": a gap in the recording ages the frame and brakes, as a live camera's would), or one
    new frame per request, as fast as the bridge asks ("fast")."""


@dataclass
class RealSenseConfig:
    """An Intel RealSense camera as dprl-fly's depth source (`--depth realsense[:SERIAL]`, `realsense-file:`): the
    live stream's mode and the SDK's post-processing filters, run in the order Intel recommends (threshold,
    decimation, depth to disparity, spatial, temporal, disparity to depth, hole filling). Every filter is off by
    default: the raw z16, sampled nearest into the contract camera, is what the policy's training sensor model
    (noise.model = "stereo") imitates, and no filter brought it closer (benchmarks/realsense_filters.py,
    docs/results/cameras/realsense_filters.json: a D435 through the stereo model, flying at 3 m/s). Unfiltered,
    fill 0.976 and mean input error 2.9 uint8 steps against the model's own 0.963 and 3.6; spatial smoothing
    changes nothing the 100 x 80 contract sees (1.50 against 1.53 steps on filled pixels) for ~11 ms more a frame
    on 2 cores; temporal smoothing lags a moving camera (25x the phantom near surfaces, error 4.6); hole filling
    "farthest" paints the no-return sky with the ground (22 % phantom pixels), "nearest" fills the model's holes
    (error 1.9) but the policy was trained to read holes as far; decimation 2 lowers the error (2.0) with 12x the
    phantom pixels at silhouettes. Each stays selectable."""

    width: int = 848
    """Live depth stream width, pixels (848 x 480 is the D4xx depth's native, most accurate mode)."""
    height: int = 480
    """Live depth stream height, pixels."""
    fps: int = 30
    """Live depth stream rate, frames per second."""
    threshold: bool = False
    """The threshold filter: depth outside [threshold_min, threshold_max] becomes no data (z16 0), read as far."""
    threshold_min: float = 0.1
    """Metres; nearer is no data."""
    threshold_max: float = 16.0
    """Metres, at most 16 (the SDK's limit); further is no data. Refused when below the policy's camera.max_range
    (the paper camera's is 50 m): obstacles the policy was trained to see would vanish."""
    decimation: bool = False
    """The decimation filter (median of magnitude x magnitude blocks; the intrinsics scale with it)."""
    decimation_magnitude: int = 2
    """Its block size, 2-8."""
    spatial: bool = False
    """The spatial edge-preserving filter (in disparity)."""
    spatial_alpha: float = 0.5
    """Its smoothing weight, (0.25, 1]: 1 is no filter."""
    spatial_delta: int = 20
    """Its edge threshold, disparity units x 32 (1-50): a step larger than this is an edge, not smoothed across."""
    spatial_magnitude: int = 2
    """Its iterations, 1-5."""
    spatial_holes_fill: int = 0
    """Its own hole filling, 0 (none) to 5 (unlimited), in pixels 0, 2, 4, 8, 16, unlimited."""
    temporal: bool = False
    """The temporal filter (in disparity): each pixel a running average over frames."""
    temporal_alpha: float = 0.4
    """Its weight of the newest frame, (0, 1]."""
    temporal_delta: int = 20
    """Its step threshold, disparity units x 32 (1-100): a larger change restarts the average."""
    temporal_persistence: int = 3
    """Its persistence mode, 0-8 (librealsense's: 0 off, 3 'valid in 2 of last 4', 8 always)."""
    hole_filling: bool = False
    """The hole-filling filter: every no-data pixel takes a neighbour's depth."""
    hole_filling_mode: Literal["fill_from_left", "farthest_from_around", "nearest_from_around"] = "farthest_from_around"
    """Which neighbour."""


@dataclass
class FlightConfig:
    """Everything `dprl-fly --config/--set` sets: the `fly` group, and the `realsense` group for a RealSense camera
    (the policy's own config comes from its model)."""

    fly: FlyConfig = field(default_factory=FlyConfig)
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)

    def validate(self) -> "FlightConfig":
        _check_fly(self.fly)
        _check_realsense(self.realsense)
        return self


# Hardware-named camera presets (Aerial Gym style): `camera = "realsense_d435"` in a config file picks one.
CAMERA_PRESETS: dict[str, CameraConfig] = {
    "paper": CameraConfig(),
    # Intel RealSense D435 depth stream: 87 x 58 deg, reliable to ~10 m; 50 mm baseline, subpixel RMS ~0.08 px,
    # 1/32 px disparity steps, 126 px disparity search (min range ~0.18 m at 848 px); docs/depth_sensors.md.
    "realsense_d435": CameraConfig(hfov_deg=87.0, capture_width=848, capture_height=480, max_range=10.0,
                                   stereo_baseline=0.050, disparity_sigma=0.08, disparity_step=1.0 / 32.0,
                                   max_disparity=126.0),
    # OAK-D Pro W: 127 x 80 deg wide stereo, reliable to ~15 m; 75 mm baseline, 1/8 px subpixel steps (3 fractional
    # bits), 95 px disparity search (min range ~0.25 m at 1280 px); disparity sigma 0.08 px assumed.
    "oak_d_pro_w": CameraConfig(hfov_deg=127.0, capture_width=1280, capture_height=800, max_range=15.0,
                                stereo_baseline=0.075, disparity_sigma=0.08, disparity_step=1.0 / 8.0,
                                max_disparity=95.0),
}


# --------------------------------------------------------------------------------- typed (de)serialising


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Return `value` as type `tp`, or raise ConfigError naming `key`. No silent conversions beyond int->float."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: got {value!r}")
    if origin is Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{key}: {value!r} is not one of {choices}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list of {len(args)} values, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table of fields, got {value!r}")
        return from_dict(tp, value, prefix=key + ".")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {_type_name(tp)}")


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build dataclass `cls` from a nested dict; unknown keys and wrong types raise ConfigError naming the key."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"unknown key {prefix}{key!s} (known here: {known})")
        if cls is Config and key == "camera" and isinstance(value, str):
            if value not in CAMERA_PRESETS:
                raise ConfigError(f"camera: unknown preset {value!r} (presets: {', '.join(CAMERA_PRESETS)})")
            kwargs[key] = dataclasses.replace(CAMERA_PRESETS[value])
            continue
        kwargs[key] = _coerce(value, hints[key], prefix + key)
    return cls(**kwargs)


def to_dict(obj: Any) -> dict:
    """Plain nested dict of a dataclass (tuples as lists), for TOML/JSON."""
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def world_variant(cfg: Config, entry: str) -> tuple[str, WorldConfig]:
    """(generator, world config) of one train.world_variants entry; a ConfigError names the entry."""
    generator, *fields = [part.strip() for part in str(entry).split(";")]
    if generator not in ("paper", "random", "forest", "urban", "mixed"):
        raise ConfigError(f"train.world_variants: {entry!r}: the generator must be paper, random, forest, urban or "
                          f"mixed, got {generator!r}")
    try:
        varied = apply_overrides(cfg, ["train.world_variants=[]", *(f"world.{f}" for f in fields if f)])
    except ConfigError as exc:
        raise ConfigError(f"train.world_variants: {entry!r}: {exc}") from None
    return generator, varied.world


def _check_values(cfg: Config) -> None:
    """Range checks that types alone cannot express."""

    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            raise ConfigError(f"{key}: {msg}")

    w, c, n, d, r, e = cfg.world, cfg.camera, cfg.noise, cfg.dynamics, cfg.reward, cfg.episode
    for entry in cfg.train.world_variants:
        world_variant(cfg, entry)
    need(w.num_obstacles >= 0, "world.num_obstacles", "must be >= 0")
    for key, (lo, hi) in (("world.radius", w.radius), ("world.height", w.height)):
        need(0 < lo <= hi, key, f"need 0 < min <= max, got {lo}, {hi}")
    for key, (lo, hi) in (("world.bounds_x", w.bounds_x), ("world.bounds_y", w.bounds_y), ("world.bounds_z", w.bounds_z)):
        need(lo < hi, key, f"need min < max, got {lo}, {hi}")
    need(c.width > 0 and c.height > 0, "camera.width/height", "must be positive")
    need(0 < c.hfov_deg < 180, "camera.hfov_deg", "must be in (0, 180)")
    need(c.max_range > 0, "camera.max_range", "must be positive")
    need(c.capture_width >= c.width and c.capture_height >= c.height, "camera.capture_width/height",
         "the capture size must be at least the output size")
    need(0 <= n.salt_pepper_p <= 1, "noise.salt_pepper_p", "must be in [0, 1]")
    need(n.gaussian_sigma >= 0, "noise.gaussian_sigma", "must be >= 0")
    need(n.motion_blur_kernel >= 1 and n.motion_blur_kernel % 2 == 1, "noise.motion_blur_kernel", "must be odd and >= 1")
    need(n.state_sigma >= 0 and n.state_clip >= 0, "noise.state_sigma/state_clip", "must be >= 0")
    need(0 <= n.level_range[0] <= n.level_range[1], "noise.level_range", "must be [lo, hi] with 0 <= lo <= hi")
    need(all(k >= 1 and k % 2 == 1 for k in n.blur_kernels), "noise.blur_kernels", "every length must be odd and >= 1")
    need(c.stereo_baseline >= 0, "camera.stereo_baseline", "must be >= 0")
    need(c.disparity_sigma >= 0 and c.disparity_step >= 0, "camera.disparity_sigma/disparity_step", "must be >= 0")
    need(c.max_disparity > 0, "camera.max_disparity", "must be positive")
    need(c.mount in ("level", "body"), "camera.mount", "must be 'level' or 'body'")
    need(-90.0 < c.mount_pitch_deg < 90.0, "camera.mount_pitch_deg", "must be in (-90, 90)")
    need(n.model != "stereo" or c.stereo_baseline > 0, "noise.model",
         "'stereo' needs a stereo camera: camera.stereo_baseline > 0 (e.g. camera = \"realsense_d435\")")
    need(0 <= n.invalid_fraction <= 1, "noise.invalid_fraction", "must be in [0, 1]")
    need(n.occlusion_threshold >= 0, "noise.occlusion_threshold", "must be >= 0")
    need(d.dt > 0, "dynamics.dt", "must be positive")
    need(d.substeps >= 1, "dynamics.substeps", "must be >= 1")
    for key in ("vxy_max", "vz_max", "yaw_rate_max", "velocity_time_constant", "vertical_time_constant",
                "yaw_rate_time_constant", "tilt_time_constant", "max_acceleration", "max_vertical_acceleration",
                "max_yaw_acceleration"):
        need(getattr(d, key) > 0, f"dynamics.{key}", "must be positive")
    need(0 <= d.latency <= 1.0 and 0 <= d.velocity_delay <= 1.0, "dynamics.latency/velocity_delay",
         "must be in [0, 1] seconds")
    need(d.backend != "jsbsim" or d.latency < d.dt, "dynamics.latency",
         f"the jsbsim backend holds at most the previous command: must be < dt={d.dt}")
    need(0 < d.max_tilt_deg < 80, "dynamics.max_tilt_deg", "must be in (0, 80)")
    for key in ("time_constant_scale", "acceleration_scale", "thrust_margin_scale"):
        lo, hi = getattr(d, key)
        need(0 < lo <= hi, f"dynamics.{key}", f"must be [lo, hi] with 0 < lo <= hi, got {lo}, {hi}")
    need(len(d.latency_range) in (0, 2) and (not d.latency_range or 0 <= d.latency_range[0] <= d.latency_range[1] <= 1),
         "dynamics.latency_range", "must be empty or [lo, hi] seconds with 0 <= lo <= hi <= 1")
    need(d.backend == "light" or not d.randomized, "dynamics.backend",
         "the dynamics randomisation fields (time_constant_scale, acceleration_scale, thrust_margin_scale, "
         "latency_range) apply to the light backend only")
    need(len(c.mount_pitch_range_deg) in (0, 2) and (not c.mount_pitch_range_deg or -90.0 < c.mount_pitch_range_deg[0]
                                                      <= c.mount_pitch_range_deg[1] < 90.0),
         "camera.mount_pitch_range_deg", "must be empty or [lo, hi] with -90 < lo <= hi < 90")
    need(0 <= n.stereo_fraction <= 1, "noise.stereo_fraction", "must be in [0, 1]")
    need(n.stereo_fraction == 0 or (n.model == "paper" and c.stereo_baseline > 0), "noise.stereo_fraction",
         "needs noise.model = 'paper' and a stereo camera (camera.stereo_baseline > 0)")
    need(bool(d.jsbsim_aircraft.strip()), "dynamics.jsbsim_aircraft", "must name an aircraft")
    need(d.jsbsim_rate_hz >= 200, "dynamics.jsbsim_rate_hz", "must be >= 200 (Hz)")
    need(abs(d.dt * d.jsbsim_rate_hz - round(d.dt * d.jsbsim_rate_hz)) < 1e-6, "dynamics.jsbsim_rate_hz",
         f"dt * jsbsim_rate_hz must be a whole number (dt={d.dt})")
    need(0 < d.jsbsim_max_tilt_deg < 80, "dynamics.jsbsim_max_tilt_deg", "must be in (0, 80)")
    for key in ("jsbsim_vel_p", "jsbsim_vel_i", "jsbsim_max_accel", "jsbsim_rate_p", "jsbsim_rate_i"):
        need(all(v >= 0 for v in getattr(d, key)), f"dynamics.{key}", "must be >= 0")
    for key in ("jsbsim_att_p", "jsbsim_max_rate", "jsbsim_rate_d"):
        need(getattr(d, key) >= 0, f"dynamics.{key}", "must be >= 0")
    need(r.safe_distance > r.crash_distance >= 0, "reward.safe_distance", "need safe_distance > crash_distance >= 0")
    need(r.shaped_divisor is None or r.shaped_divisor > 0, "reward.shaped_divisor", "must be positive")
    need(r.eta_v >= 0, "reward.eta_v", "must be >= 0")
    need(r.view_half_angle_deg is None or 0 < r.view_half_angle_deg < 180, "reward.view_half_angle_deg",
         "must be in (0, 180) degrees, or unset (half the camera's field of view)")
    need(e.max_steps >= 1, "episode.max_steps", "must be >= 1")
    need(e.accept_radius > 0, "episode.accept_radius", "must be positive")
    need(all(s > 0 for s in cfg.observation.goal_scale), "observation.goal_scale", "must be positive")
    need(d.action_space != "forward" or d.action_frame == "heading", "dynamics.action_space",
         "'forward' (speed along the heading) needs dynamics.action_frame = 'heading'")
    t = cfg.train
    for key in ("num_envs", "total_steps", "buffer_size", "batch_size", "policy_delay", "workers",
                "weight_sync_interval", "eval_interval", "eval_episodes", "checkpoint_interval", "log_interval"):
        need(getattr(t, key) >= 1, f"train.{key}", "must be >= 1")
    need(t.learning_starts >= 0 and t.eval_worlds >= 0 and t.torch_threads >= 0, "train.learning_starts/eval_worlds",
         "must be >= 0")
    for key in ("eval_worlds", "eval_validation_worlds"):  # held-out seeds start 1000, validation 2000 after env 0's
        need(0 <= getattr(t, key) <= 1000, f"train.{key}", "must be in [0, 1000]")
    need(t.buffer_size >= 2 * t.num_envs, "train.buffer_size", f"must be at least 2 * num_envs = {2 * t.num_envs}")
    need(t.bf16 is True or t.bf16 is False or t.bf16 == "auto", "train.bf16",
         f'must be "auto", true or false, got {t.bf16!r}')
    need(0 < t.gamma <= 1, "train.gamma", "must be in (0, 1]")
    need(1 <= t.n_step <= 20, "train.n_step", "must be in [1, 20]")
    need(0 < t.tau <= 1, "train.tau", "must be in (0, 1]")
    need(0 < t.learning_rate_final <= 1, "train.learning_rate_final", "must be in (0, 1] (1: a constant rate)")
    need(0 <= t.actor_ema < 1, "train.actor_ema", "must be in [0, 1) (0: no averaged actor)")
    need(t.actor_ema_refit >= 2, "train.actor_ema_refit", "must be >= 2 (observations to estimate BatchNorm on)")
    need(t.learning_rate > 0 and t.updates_per_step > 0, "train.learning_rate/updates_per_step", "must be positive")
    need(min(t.exploration_noise, t.target_noise, t.target_noise_clip) >= 0, "train.*_noise", "must be >= 0")
    need(t.actor_preact_penalty >= 0, "train.actor_preact_penalty", "must be >= 0")
    need(0 <= t.replay_alpha <= 1, "train.replay_alpha", "must be in [0, 1] (0: uniform replay)")
    need(0 <= t.replay_beta <= 1, "train.replay_beta", "must be in [0, 1]")
    need(t.demonstrations >= 0 and t.bc_decay_steps >= 0, "train.demonstrations/bc_decay_steps", "must be >= 0")
    need(0 <= t.demo_ratio < 1, "train.demo_ratio", "must be in [0, 1) (the online buffer keeps a share)")
    need(t.bc_weight >= 0, "train.bc_weight", "must be >= 0")
    need(t.demonstrations == 0 or t.replay_alpha == 0, "train.demonstrations",
         "prioritised replay (train.replay_alpha > 0) and demonstrations do not go together")
    need(t.demonstrations == 0 or (cfg.observation.state_layout == "paper8" and cfg.dynamics.action_frame == "heading"
                                   and cfg.camera.mount == "level" and cfg.camera.mount_pitch_deg == 0.0),
         "train.demonstrations", "the planner needs observation.state_layout = paper8, dynamics.action_frame = "
                                 "heading and a level camera (camera.mount = level, mount_pitch_deg = 0)")
    need(len(t.curriculum_levels) >= 1 and all(n >= 0 for n in t.curriculum_levels), "train.curriculum_levels",
         "need at least one level, counts >= 0")
    need(0 < t.curriculum_success <= 1, "train.curriculum_success", "must be in (0, 1]")
    need(not t.curriculum or t.collector == "inline", "train.curriculum", "needs train.collector = 'inline'")


def _check_fly(f: FlyConfig) -> None:
    for key in ("rate_hz", "max_time", "setup_timeout", "land_timeout", "align_timeout", "depth_max_age",
                "state_max_age", "heartbeat_timeout", "max_plausible_speed", "max_plausible_distance",
                "floor_approach_s", "ground_time", "ground_impact_speed", "max_position_jump", "position_jump_reset_s",
                "max_tilt_deg", "max_tilt_time"):
        if not getattr(f, key) > 0:
            raise ConfigError(f"fly.{key}: must be positive, got {getattr(f, key)}")
    for key in ("align_tolerance_deg", "min_goal_height", "min_height", "ceiling_margin", "goal_clearance",
                "depth_future_tolerance", "ground_height", "ground_speed", "below_ground_margin", "below_floor_margin"):
        if getattr(f, key) < 0:
            raise ConfigError(f"fly.{key}: must be >= 0, got {getattr(f, key)}")
    if f.takeoff_alt is not None and f.takeoff_alt <= 0:
        raise ConfigError(f"fly.takeoff_alt: must be positive, got {f.takeoff_alt}")
    g = f.geofence
    if g and (len(g) != 6 or not all(lo < hi for lo, hi in zip(g[::2], g[1::2]))):
        raise ConfigError(f"fly.geofence: need [xmin, xmax, ymin, ymax, zmin, zmax] with each min < max, got {list(g)}")


def _check_realsense(r: RealSenseConfig) -> None:
    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            raise ConfigError(f"realsense.{key}: {msg}, got {getattr(r, key)}")

    need(r.width > 0, "width", "must be positive")
    need(r.height > 0, "height", "must be positive")
    need(r.fps > 0, "fps", "must be positive")
    need(r.threshold_min >= 0, "threshold_min", "must be >= 0")
    need(r.threshold_min < r.threshold_max <= 16, "threshold_max", "must be above threshold_min and at most 16 "
         "(metres, the SDK's threshold filter's range)")
    need(2 <= r.decimation_magnitude <= 8, "decimation_magnitude", "must be in 2-8")
    need(0.25 <= r.spatial_alpha <= 1, "spatial_alpha", "must be in [0.25, 1]")
    need(1 <= r.spatial_delta <= 50, "spatial_delta", "must be in 1-50")
    need(1 <= r.spatial_magnitude <= 5, "spatial_magnitude", "must be in 1-5")
    need(0 <= r.spatial_holes_fill <= 5, "spatial_holes_fill", "must be in 0-5")
    need(0 < r.temporal_alpha <= 1, "temporal_alpha", "must be in (0, 1]")
    need(1 <= r.temporal_delta <= 100, "temporal_delta", "must be in 1-100")
    need(0 <= r.temporal_persistence <= 8, "temporal_persistence", "must be in 0-8")


# ------------------------------------------------------------------------------------------ file I/O


class _YamlAlias(Exception):
    """An anchor or alias in a YAML config file (see _load_yaml); its text is the ConfigError's, after the path."""


def _load_yaml(text: str) -> Any:
    """yaml.safe_load, refusing every anchor (&name) and alias (*name, merge keys included). safe_load runs no code,
    but it expands aliases: a few hundred bytes of nested aliases ("billion laughs") stand for billions of values,
    which the config walk (and an error message showing the value) never finishes. A config file needs none."""
    import yaml

    class _NoAliasLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            event = self.peek_event()
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                what = f"alias *{event.anchor}" if isinstance(event, yaml.AliasEvent) else f"anchor &{event.anchor}"
                raise _YamlAlias(f"YAML anchors and aliases are not allowed in a config file (an {what} at line "
                                 f"{event.start_mark.line + 1}, column {event.start_mark.column + 1}); write the "
                                 f"values out")
            return super().compose_node(parent, index)

    loader = _NoAliasLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _read_mapping(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = _load_yaml(text) or {}
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"{path}: unknown config format {suffix!r} (use .toml, .yaml or .json)")
    except ConfigError:
        raise
    except _YamlAlias as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except Exception as exc:  # parser errors differ per format; all are the user's file
        raise ConfigError(f"{path}: not valid {suffix[1:].upper()}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a table of groups")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """`reward.eta_r=5` -> (['reward', 'eta_r'], 5); the value is read as TOML, else taken as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value, e.g. reward.eta_r=5")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key:
        raise ConfigError(f"--set {text!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.split("."), value


def _merge(base: dict, path: list[str], value: Any) -> None:
    node = base
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{'.'.join(path)}: {part} is a value, not a group")
    node[path[-1]] = value


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = (), cls: type = Config,
                base_overrides: typing.Sequence[str] = ()) -> Any:
    """Defaults <- `base_overrides` (a preset) <- the file (TOML/YAML/JSON) <- `overrides`; validated.
    Errors name the key and the file."""
    data: dict = to_dict(cls())
    for text in base_overrides:
        keys, value = parse_override(text)
        _merge(data, keys, value)
        data = _expand_presets(data)  # `camera = "realsense_d435"` then `camera.width = 64`, as with --set
    if path is not None:
        path = Path(path)
        file_data = _read_mapping(path)
        try:
            from_dict(cls, file_data)  # names unknown keys / wrong types against the file
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
        data = _deep_update(data, _expand_presets(file_data))
    data = _apply_overrides(data, overrides, cls)
    cfg = from_dict(cls, data)
    cfg.validate()
    return cfg


def _apply_overrides(data: dict, overrides: typing.Sequence[str], cls: type) -> dict:
    for text in overrides:
        keys, value = parse_override(text)
        _merge(data, keys, value)
        data = _expand_presets(data)
        try:
            from_dict(cls, data)
        except ConfigError as exc:
            raise ConfigError(f"--set {text}: {exc}") from None
    return data


def apply_overrides(cfg: Any, overrides: typing.Sequence[str]) -> Any:
    """A copy of `cfg` with `--set`-style overrides applied, validated; errors name the override."""
    cfg_out = from_dict(type(cfg), _apply_overrides(to_dict(cfg), overrides, type(cfg)))
    cfg_out.validate()
    return cfg_out


def _expand_presets(data: dict) -> dict:
    """A camera preset given by name becomes its table of fields, so that later keys can refine it."""
    camera = data.get("camera")
    if isinstance(camera, str) and camera in CAMERA_PRESETS:
        data = dict(data, camera=to_dict(CAMERA_PRESETS[camera]))
    return data


def _deep_update(base: dict, new: dict) -> dict:
    out = dict(base)
    for key, value in new.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_update(out[key], value)
        else:
            out[key] = value
    return out


def _drop_none(d: dict) -> dict:
    return {k: (_drop_none(v) if isinstance(v, dict) else v) for k, v in d.items() if v is not None}


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write the resolved config as TOML (None fields, which mean 'derived', are omitted)."""
    import tomli_w

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(tomli_w.dumps(_drop_none(to_dict(cfg))))
    tmp.replace(path)
    return path


def config_hash(cfg: Any) -> str:
    """Short stable hash of the resolved config (for run ids and the ONNX contract)."""
    import hashlib

    blob = json.dumps(to_dict(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]
