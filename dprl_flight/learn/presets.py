"""Named experiments: each preset is a list of config overrides applied over the paper's defaults
(and under the user's own --set). The first four are the paper's 2x2 of privileged x distributed learning."""

from __future__ import annotations

# what `fast` and its control share (they must differ only in what the critic sees). The averaged actor
# (actor_ema) and the validation worlds only ever run in evaluations: training is bit-identical with or without them.
_FAST = ["camera.width=50", "camera.height=40", "train.num_envs=8", "train.updates_per_step=2", "train.n_step=3",
         "train.total_steps=150000", "train.eval_interval=10000", "train.eval_episodes=100", "train.actor_ema=0.001",
         "train.eval_validation_worlds=10"]
# Not in the paper: the view penalty (docs/conventions.md). On the fitted light model one `fast` seed in seven never
# learned, flying outside its camera's view; with the penalty 8 of 8 seeds learned (docs/results.md, issue 18). The
# paper's own pair (`fast-dprl`, `fast-td3`) and `fast-paper` keep the paper's reward.
_VIEW_PENALTY = ["reward.eta_v=1.0"]

# OAK-D Pro W stereo (75 mm baseline, 0.08 px subpixel sigma, 1/8 px steps, 95 px search at its 1280 px capture),
# expressed at the paper camera's 320 px capture (every disparity quantity scales with the focal length: / 4), so that
# the image the policy sees keeps the paper camera's geometry; docs/depth_sensors.md
STEREO_ON_PAPER_CAMERA = ["camera.stereo_baseline=0.075", "camera.disparity_sigma=0.02", "camera.disparity_step=0.03125",
                          "camera.max_disparity=23.75"]
# the dynamics ranges hold the F450 (scale 1) and ArduCopter GUIDED's closed loop as measured on its SITL (time
# constants 2.25-2.5x, dead time 3x, horizontal acceleration 0.58x, climb 0.31x: docs/results/deployment/
# light_fit_to_autopilots.json)
_REAL_VEHICLE = ["dynamics.attitude_model=true", "camera.mount=body", "dynamics.time_constant_scale=[0.7, 2.6]",
                 "dynamics.acceleration_scale=[0.5, 1.2]", "dynamics.thrust_margin_scale=[0.3, 1.1]",
                 "dynamics.latency_range=[0.0, 0.1]", "camera.mount_pitch_range_deg=[-5.0, 5.0]",
                 "noise.level_range=[0.5, 2.0]", "noise.blur_kernels=[1, 3, 5]", "noise.stereo_fraction=0.5"]
_REAL = [*_REAL_VEHICLE, *STEREO_ON_PAPER_CAMERA]
# the RealSense D435 preset's own geometry and stereo model (87 x 58 deg, 10 m, 50 mm baseline at its 848 px capture)
# at 64 x 36 px (its 16:9, ~ the `fast` camera's pixel count); trained on the paper forests and the structure
# generators' worlds (docs/worlds.md)
_D435 = ["camera=realsense_d435", "camera.width=64", "camera.height=36"]
_RICH_WORLDS = ['train.world_variants=["paper", "forest", "paper", "mixed", "paper", "forest", "paper", "mixed"]']

PRESETS: dict[str, tuple[str, list[str]]] = {
    "dprl": ("the paper's DPRL: privileged critic (own CNN on clean depth + clean state), 3 envs",
             ["train.privileged=clean", "train.num_envs=3"]),
    "privileged-rl": ("ablation: privileged critic, 1 env", ["train.privileged=clean", "train.num_envs=1"]),
    "distributed-rl": ("ablation: critic on the actor's noisy inputs, 3 envs",
                       ["train.privileged=none", "train.num_envs=3", "reward.obstacle_distance_source=depth"]),
    "td3": ("the paper's TD3 baseline: critic on the noisy inputs, 1 env",
            ["train.privileged=none", "train.num_envs=1", "reward.obstacle_distance_source=depth"]),
    "action3d": ("ablation: DPRL with the 3-D action (forward speed along the heading, vz, yaw rate) and the 6-dim "
                 "state (the paper's 31-dim input)",
                 ["train.privileged=clean", "train.num_envs=3", "dynamics.action_space=forward",
                  "observation.state_layout=planar6"]),
    "fast": ("DPRL tuned for a 2-core CPU: compact privileged MLP critic, 50x40 depth (the paper's camera, half "
             "the pixels each way), 8 envs, 1 update per 4 transitions, 3-step returns, an averaged actor scored "
             "beside the actor (export it with dprl-export onnx --averaged), and a view penalty in the reward "
             "(reward.eta_v = 1: flying outside the camera's field of view costs up to 1 per step)",
             ["train.privileged=compact", *_FAST, *_VIEW_PENALTY]),
    "fast-noisy": ("control for `fast`: the same compact critic on the actor's noisy inputs (no privileged "
                   "information), d_o from the noisy depth",
                   ["train.privileged=noisy-compact", "reward.obstacle_distance_source=depth", *_FAST,
                    *_VIEW_PENALTY]),
    "fast-paper": ("`fast` on the paper's reward (no view penalty): `fast` as it was until the view penalty became its "
                   "default, for the figures trained before (docs/results.md)",
                   ["train.privileged=compact", *_FAST]),
    "fast-dprl": ("the paper's DPRL in its own form at the `fast` budget: the critic's own CNN on the clean depth + "
                  "the clean state (privileged), otherwise exactly `fast-paper` (50x40 depth, 8 envs, 3-step returns, "
                  "averaged actor, the paper's reward); the paper's comparison with `fast-td3`",
                  ["train.privileged=clean", *_FAST]),
    "fast-td3": ("the paper's TD3 baseline in its own form at the `fast` budget: the critic's own CNN on the actor's "
                 "noisy depth + noisy state, d_o from the noisy depth; otherwise exactly `fast-dprl`",
                 ["train.privileged=none", "reward.obstacle_distance_source=depth", *_FAST]),
    "fast-mix": ("`fast` trained on a mix of layouts for worlds beyond the paper's generator (seed 0, on the paper's "
                 "reward: the densest mixed worlds 67 -> 85 %, docs/results.md): of the 8 envs, 4 paper forests and "
                 "4 random-generator worlds of 100-130 obstacles, radii 1-4 m, heights 3-15 m; evaluated on the paper "
                 "generator's held-out worlds as every run",
                 ["train.privileged=compact", *_FAST, *_VIEW_PENALTY,
                  'train.world_variants=["paper", "random; num_obstacles=100; radius=[1.0, 4.0]", "paper", '
                  '"random; num_obstacles=130", "paper", "random; height=[3.0, 15.0]; num_obstacles=100", "paper", '
                  '"random; num_obstacles=110; radius=[1.0, 4.0]; height=[3.0, 15.0]"]']),
    "fast-dr": ("`fast` with depth-noise domain randomisation (per episode: noise level 0.5-2x, blur 1/3/5 px), for "
                "actors meant for a real camera: they keep their SR on clean or unblurred depth",
                ["train.privileged=compact", *_FAST, *_VIEW_PENALTY, "noise.level_range=[0.5, 2.0]",
                 "noise.blur_kernels=[1, 3, 5]"]),
    "fast-real": ("`fast` for actors meant for a real drone (docs/dynamics.md): the light model's attitude model with a "
                  "body-fixed camera, and domain randomisation per episode of the dynamics (time constants 0.7-2.6x, "
                  "acceleration limits 0.5-1.2x, thrust margin 0.3-1.1x, link latency 0-100 ms: the F450 and "
                  "ArduCopter's measured closed loop), the camera mount "
                  "pitch (-5 to +5 deg), the depth noise (level 0.5-2x, blur 1/3/5 px) and the sensor model (half "
                  "of the episodes a stereo camera: OAK-D Pro W parameters on the paper camera's geometry)",
                  ["train.privileged=compact", *_FAST, *_VIEW_PENALTY, *_REAL]),
    "d435-body": ("`fast-real` for an Intel RealSense D435 fixed to the body (models/d435-body.onnx): the camera "
                  "preset's 87 x 58 deg field of view at 64 x 36 px, its 10 m range and its stereo error model in half "
                  "of the episodes, the mount pitch (-5 to +5 deg), the depth noise and the dynamics randomisation of "
                  "fast-real; half of the envs paper forests, a quarter each the forest and mixed generators",
                  ["train.privileged=compact", *_FAST, *_VIEW_PENALTY, *_D435, *_REAL_VEHICLE, *_RICH_WORLDS]),
    "fast-teacher": ("`fast` with the map-building planner as a teacher (issue 33): 40 demonstration episodes flown "
                     "before learning (a few minutes), half of every batch drawn from them (RLPD's symmetric "
                     "sampling); on the tiny task this learned on 32 of 32 seeds and kept it (docs/results.md)",
                     ["train.privileged=compact", *_FAST, *_VIEW_PENALTY, "train.demonstrations=40"]),
    "smoke": ("a one-minute run for tests and the demo (compact critic, 2 000 steps)",
              ["train.privileged=compact", "train.num_envs=4", "train.updates_per_step=1", "train.total_steps=2000",
               "train.learning_starts=500", "train.batch_size=64", "train.eval_interval=2000",
               "train.eval_episodes=4", "train.eval_worlds=2", "train.checkpoint_interval=1000",
               "train.log_interval=500", "train.buffer_size=5000"]),
}


def preset_overrides(name: str) -> list[str]:
    if name not in PRESETS:
        raise KeyError(name)
    return list(PRESETS[name][1])
