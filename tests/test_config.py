"""Config: the paper's defaults, loading, overrides, validation and round trips."""

from __future__ import annotations

import dataclasses
import math
import time

import pytest

from dprl_flight.config import (
    CAMERA_PRESETS,
    CameraConfig,
    Config,
    ConfigError,
    load_config,
    parse_override,
    save_config,
)

# ------------------------------------------------------------------------------------------ defaults


def test_defaults_world():
    w = Config().world
    assert w.generator == "paper"
    assert w.num_obstacles == 70
    assert w.radius == (2.5, 2.5)
    assert w.height == (15.0, 15.0)
    assert w.area_radius == 60.0
    assert w.bounds_x == (-85.0, 85.0)
    assert w.bounds_y == (-85.0, 85.0)
    assert w.bounds_z == (0.2, 15.0)
    assert w.start == (0.0, 0.0, 5.0)
    assert w.goal_circle_radius == 65.0
    assert w.goal_height == 5.0


def test_defaults_distances_and_episode():
    cfg = Config()
    assert cfg.reward.safe_distance == 4.0
    assert cfg.reward.crash_distance == 1.0
    assert cfg.episode.accept_radius == 2.0
    assert cfg.episode.max_steps == 500


def test_defaults_dynamics():
    d = Config().dynamics
    assert d.dt == 0.1
    assert d.vxy_max == 3.0
    assert d.vz_max == 2.0
    assert d.yaw_rate_max == 0.3
    assert d.latency == 0.0


def test_defaults_camera():
    c = Config().camera
    assert (c.width, c.height) == (100, 80)
    assert (c.capture_width, c.capture_height) == (320, 240)
    assert c.hfov_deg == 120.0
    assert c.max_range == 50.0
    # square sensor pixels: tan(vfov/2) = tan(60 deg) * 240 / 320
    assert c.vfov_deg == pytest.approx(math.degrees(2 * math.atan(math.tan(math.radians(60)) * 0.75)))
    assert c.vfov_deg == pytest.approx(104.8, abs=0.05)


def test_defaults_reward():
    r = Config().reward
    assert (r.eta_r, r.eta_p, r.eta_o) == (5.0, 0.5, 1.0)
    assert r.goal_reward == 10.0
    assert r.crash_reward == -5.0
    assert r.line_scale == 10.0
    assert r.height_scale == 5.0
    assert r.progress_form in ("metres", "per_goal_distance")
    # the divisor follows the progress form (docs/conventions.md, "Reward")
    assert dataclasses.replace(r, progress_form="metres").divisor == 3.0
    assert dataclasses.replace(r, progress_form="per_goal_distance").divisor == 1.0
    assert dataclasses.replace(r, shaped_divisor=2.0).divisor == 2.0


def test_defaults_noise():
    n = Config().noise
    assert n.salt_pepper and n.gaussian and n.motion_blur and n.state
    assert n.salt_pepper_p == 0.005
    assert n.gaussian_mean == 0.0
    assert n.gaussian_sigma == 3.0
    assert n.motion_blur_kernel == 3
    assert n.state_sigma == 0.016
    assert n.state_clip == pytest.approx(5.0 / 127.5)


def test_defaults_observation():
    o = Config().observation
    assert o.goal_scale == (65.0, 65.0, 5.0)
    assert o.yaw_deviation_scale == pytest.approx(math.pi / 2)


def test_defaults_validate():
    assert Config().validate() == Config()
    assert load_config() == Config()


# ------------------------------------------------------------------------------------------ files


def test_load_toml(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('seed = 7\n[reward]\neta_r = 2.5\nprogress_form = "per_goal_distance"\n'
                 '[world]\nstart = [1.0, 2.0, 3.0]\n[dynamics]\nsubsteps = 20\n')
    cfg = load_config(p)
    assert cfg.seed == 7
    assert cfg.reward.eta_r == 2.5
    assert cfg.reward.progress_form == "per_goal_distance"
    assert cfg.world.start == (1.0, 2.0, 3.0)
    assert isinstance(cfg.world.start, tuple)
    assert cfg.dynamics.substeps == 20
    # untouched fields keep their defaults
    assert cfg.reward.eta_p == 0.5
    assert cfg.camera == CameraConfig()


def test_load_yaml(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("seed: 3\nreward:\n  eta_o: 2.0\ncamera:\n  render: resize\nworld:\n  bounds_z: [0.5, 10]\n")
    cfg = load_config(p)
    assert cfg.seed == 3
    assert cfg.reward.eta_o == 2.0
    assert cfg.camera.render == "resize"
    assert cfg.world.bounds_z == (0.5, 10.0)
    assert isinstance(cfg.world.bounds_z[1], float)  # int -> float is the one allowed conversion


def test_int_to_float_in_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[reward]\neta_r = 3\n")
    cfg = load_config(p)
    assert cfg.reward.eta_r == 3.0 and isinstance(cfg.reward.eta_r, float)


def test_file_then_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[reward]\neta_r = 2.0\neta_p = 0.1\n")
    cfg = load_config(p, ["reward.eta_r=4.0"])
    assert cfg.reward.eta_r == 4.0  # the override wins
    assert cfg.reward.eta_p == 0.1  # the file's other value stays


# ------------------------------------------------------------------------------------------ overrides


def test_override_float():
    assert load_config(overrides=["reward.eta_r=2.5"]).reward.eta_r == 2.5


def test_override_literal_quoted_and_bare():
    assert load_config(overrides=['camera.render="resize"']).camera.render == "resize"
    assert load_config(overrides=["camera.render=resize"]).camera.render == "resize"


def test_override_tuple():
    cfg = load_config(overrides=["world.start=[1, 2, 3.5]", "observation.goal_scale=[60.0, 60.0, 4.0]"])
    assert cfg.world.start == (1.0, 2.0, 3.5)
    assert cfg.observation.goal_scale == (60.0, 60.0, 4.0)


def test_override_top_level_and_bool_and_optional():
    cfg = load_config(overrides=["seed=11", "noise.gaussian=false", "reward.shaped_divisor=2.0"])
    assert cfg.seed == 11
    assert cfg.noise.gaussian is False
    assert cfg.reward.shaped_divisor == 2.0
    assert cfg.reward.divisor == 2.0


def test_parse_override():
    assert parse_override("reward.eta_r=5") == (["reward", "eta_r"], 5)
    assert parse_override("camera.render = resize") == (["camera", "render"], "resize")
    with pytest.raises(ConfigError):
        parse_override("reward.eta_r")
    with pytest.raises(ConfigError):
        parse_override("=3")


# ------------------------------------------------------------------------------------------ unknown keys


def test_unknown_top_level_key_override():
    with pytest.raises(ConfigError, match="bogus"):
        load_config(overrides=["bogus=1"])


def test_unknown_nested_key_override():
    with pytest.raises(ConfigError, match=r"reward\.eta_x"):
        load_config(overrides=["reward.eta_x=1.0"])


def test_unknown_group_override():
    with pytest.raises(ConfigError, match="rewards"):
        load_config(overrides=["rewards.eta_r=1.0"])


def test_unknown_top_level_key_in_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("sed = 3\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert "sed" in str(exc.value)
    assert str(p) in str(exc.value)


def test_unknown_nested_key_in_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("dynamics:\n  dtt: 0.2\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert "dynamics.dtt" in str(exc.value)
    assert str(p) in str(exc.value)


def test_bad_file_syntax_names_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[reward\neta_r = \n")
    with pytest.raises(ConfigError, match="broken.toml"):
        load_config(p)


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml"):
        load_config(tmp_path / "nope.toml")
    p = tmp_path / "c.ini"
    p.write_text("x=1\n")
    with pytest.raises(ConfigError, match="c.ini"):
        load_config(p)


# ------------------------------------------------------------------------------------------ wrong types


@pytest.mark.parametrize(
    "override, key",
    [
        ('reward.eta_r="high"', "reward.eta_r"),  # string for float
        ("reward.eta_r=true", "reward.eta_r"),  # bool for float
        ("episode.max_steps=2.5", "episode.max_steps"),  # float for int
        ("episode.max_steps=true", "episode.max_steps"),  # bool for int
        ("dynamics.substeps=false", "dynamics.substeps"),
        ("world.start=[1.0, 2.0]", "world.start"),  # list length wrong
        ("world.start=[1.0, 2.0, 3.0, 4.0]", "world.start"),
        ("world.start=3.0", "world.start"),  # scalar for tuple
        ('world.start=[1.0, "a", 3.0]', "world.start"),  # wrong element type
        ('camera.render="bilinear"', "camera.render"),  # bad Literal
        ("dynamics.action_frame=body", "dynamics.action_frame"),
        ("noise.gaussian=1", "noise.gaussian"),  # int for bool
        ("reward.eta_r=nan", "reward.eta_r"),  # non-finite
        ('reward.shaped_divisor="x"', "reward.shaped_divisor"),  # optional float
        ("reward=3", "reward"),  # a value for a group
    ],
)
def test_wrong_type_override_names_key(override, key):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=[override])
    assert key in str(exc.value)


@pytest.mark.parametrize(
    "text, key",
    [
        ('[reward]\neta_r = "five"\n', "reward.eta_r"),
        ("[episode]\nmax_steps = 10.0\n", "episode.max_steps"),
        ("[episode]\nmax_steps = true\n", "episode.max_steps"),
        ("[world]\nbounds_x = [1.0]\n", "world.bounds_x"),
        ('[camera]\nrender = "nearest"\n', "camera.render"),
        ("reward = 1\n", "reward"),
    ],
)
def test_wrong_type_in_file_names_key_and_file(tmp_path, text, key):
    p = tmp_path / "wrong.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert key in str(exc.value)
    assert str(p) in str(exc.value)


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


# ------------------------------------------------------------------------------------------ ranges


@pytest.mark.parametrize(
    "override, key",
    [
        ("dynamics.latency=1.5", "dynamics.latency"),  # delays may exceed dt (the light model), not 1 s
        ("dynamics.velocity_delay=-0.1", "dynamics.latency/velocity_delay"),
        ("dynamics.latency=-0.01", "dynamics.latency"),
        ("noise.motion_blur_kernel=4", "noise.motion_blur_kernel"),  # even
        ("noise.motion_blur_kernel=0", "noise.motion_blur_kernel"),
        ("noise.salt_pepper_p=1.5", "noise.salt_pepper_p"),
        ("noise.gaussian_sigma=-1.0", "noise.gaussian_sigma"),
        ("dynamics.dt=0.0", "dynamics.dt"),
        ("dynamics.substeps=0", "dynamics.substeps"),
        ("dynamics.vxy_max=0.0", "dynamics.vxy_max"),
        ("camera.hfov_deg=180.0", "camera.hfov_deg"),
        ("camera.max_range=0.0", "camera.max_range"),
        ("world.bounds_x=[10.0, -10.0]", "world.bounds_x"),
        ("world.radius=[3.0, 2.0]", "world.radius"),
        ("world.num_obstacles=-1", "world.num_obstacles"),
        ("reward.crash_distance=5.0", "reward.safe_distance"),  # crash >= safe
        ("reward.shaped_divisor=0.0", "reward.shaped_divisor"),
        ("episode.max_steps=0", "episode.max_steps"),
        ("episode.accept_radius=0.0", "episode.accept_radius"),
        ("observation.goal_scale=[65.0, 0.0, 5.0]", "observation.goal_scale"),
    ],
)
def test_range_validation_names_key(override, key):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=[override])
    assert key in str(exc.value)


def test_range_validation_accepts_boundaries():
    cfg = load_config(overrides=["dynamics.latency=0.05", "noise.motion_blur_kernel=5", "noise.salt_pepper_p=0.0"])
    assert cfg.dynamics.latency == 0.05
    assert cfg.noise.motion_blur_kernel == 5


def test_validate_on_constructed_config():
    cfg = Config()
    cfg.dynamics.latency = 2.0
    with pytest.raises(ConfigError, match="dynamics.latency"):
        cfg.validate()
    cfg = Config()
    cfg.dynamics.backend = "jsbsim"
    cfg.dynamics.latency = cfg.dynamics.dt  # the jsbsim backend holds only the previous command
    with pytest.raises(ConfigError, match="dynamics.latency"):
        cfg.validate()


# ------------------------------------------------------------------------------------------ save / load


def test_save_load_round_trip_defaults(tmp_path):
    cfg = Config()
    path = save_config(cfg, tmp_path / "run" / "config.toml")
    assert path.exists()
    assert load_config(path) == cfg


def test_save_load_round_trip_modified(tmp_path):
    cfg = load_config(overrides=[
        "seed=42", "reward.eta_r=2.5", "reward.shaped_divisor=4.0", 'camera.render="resize"',
        "world.start=[1.5, -2.0, 4.0]", "dynamics.latency=0.03", "noise.state_clip=0.1234567891234",
        "reward.progress_form=per_goal_distance", "episode.start_yaw=random",
    ])
    path = save_config(cfg, tmp_path / "config.toml")
    back = load_config(path)
    assert back == cfg
    assert back.world.start == (1.5, -2.0, 4.0)
    assert back.reward.shaped_divisor == 4.0


def test_save_omits_none_and_reloads_none(tmp_path):
    cfg = Config()
    assert cfg.reward.shaped_divisor is None
    path = save_config(cfg, tmp_path / "c.toml")
    assert "shaped_divisor" not in path.read_text()
    assert load_config(path).reward.shaped_divisor is None


# ------------------------------------------------------------------------------------------ camera presets


def test_camera_preset_by_name_toml(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('camera = "realsense_d435"\n')
    cfg = load_config(p)
    assert cfg.camera == CAMERA_PRESETS["realsense_d435"]
    assert cfg.camera.hfov_deg == 87.0
    assert cfg.camera.max_range == 10.0
    # a copy, not the shared preset object
    assert cfg.camera is not CAMERA_PRESETS["realsense_d435"]


def test_camera_preset_by_name_yaml_and_override(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("camera: oak_d_pro_w\n")
    assert load_config(p).camera == CAMERA_PRESETS["oak_d_pro_w"]
    assert load_config(overrides=['camera="realsense_d435"']).camera == CAMERA_PRESETS["realsense_d435"]


def test_camera_preset_unknown(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('camera = "kinect"\n')
    with pytest.raises(ConfigError, match="kinect"):
        load_config(p)


def test_camera_preset_saved_round_trip(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('camera = "realsense_d435"\n')
    cfg = load_config(p)
    assert load_config(save_config(cfg, tmp_path / "saved.toml")) == cfg


def test_camera_preset_then_field_override(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('camera = "realsense_d435"\n')
    cfg = load_config(p, ["camera.max_range=8.0"])
    assert cfg.camera.hfov_deg == 87.0
    assert cfg.camera.max_range == 8.0


def test_a_preset_picks_a_camera_by_name_then_sets_its_fields():
    from dprl_flight.learn.presets import preset_overrides

    cfg = load_config(base_overrides=preset_overrides("d435-body"), overrides=["camera.max_range=8.0"])
    assert (cfg.camera.hfov_deg, cfg.camera.width, cfg.camera.height) == (87.0, 64, 36)
    assert cfg.camera.mount == "body" and cfg.camera.stereo_baseline == 0.05 and cfg.camera.max_range == 8.0


@pytest.mark.parametrize("override, key", [("noise.level_range=[2.0, 1.0]", r"noise\.level_range"),
                                           ("noise.level_range=[-0.5, 1.0]", r"noise\.level_range"),
                                           ("noise.blur_kernels=[1, 4]", r"noise\.blur_kernels"),
                                           ("noise.blur_kernels=[0]", r"noise\.blur_kernels")])
def test_bad_noise_randomisation_names_the_field(override, key):
    with pytest.raises(ConfigError, match=key):
        load_config(overrides=[override])


def test_noise_randomisation_override_reads_lists():
    cfg = load_config(overrides=["noise.level_range=[0.5, 2]", "noise.blur_kernels=[1, 3, 5]"])
    assert cfg.noise.level_range == (0.5, 2.0) and cfg.noise.blur_kernels == (1, 3, 5)


@pytest.mark.parametrize("value", ["1.0", "-0.1"])
def test_bad_actor_average_rate_names_the_field(value):
    with pytest.raises(ConfigError, match=r"train\.actor_ema"):
        load_config(overrides=[f"train.actor_ema={value}"])


@pytest.mark.parametrize("value", ["0", "1.5"])
def test_bad_final_learning_rate_fraction_names_the_field(value):
    with pytest.raises(ConfigError, match=r"train\.learning_rate_final"):
        load_config(overrides=[f"train.learning_rate_final={value}"])


# ------------------------------------------------------------------------------------------ YAML aliases


def _laughs(levels: int, width: int = 9) -> str:
    """A "billion laughs" document: a config value whose each level is a list of `width` aliases of the one before,
    width**levels leaves in a few hundred bytes."""
    parts = ["&l0 [lol]"] + [f"&l{i} [{', '.join([f'*l{i - 1}'] * width)}]" for i in range(1, levels + 1)]
    return "seed: 1\nreward:\n  eta_o: [" + ", ".join(parts) + "]\n"


@pytest.mark.parametrize("text, line", [
    (_laughs(3), 3),  # 729 leaves: small enough to have been loaded (then refused as no number)
    (_laughs(9), 3),  # 387 million leaves: refused as fast
    ("reward: &r {eta_o: 2.0}\n", 1),  # an anchor alone
    ("base: &b\n  eta_o: 2.0\nreward:\n  <<: *b\n", 1),  # a merge key is an alias too
])
def test_yaml_anchors_and_aliases_are_refused_naming_the_file(tmp_path, text, line):
    """yaml.safe_load runs no code but expands aliases, so a few hundred bytes can stand for a structure the config
    walk never finishes; config files need no aliases, so the loader refuses every anchor and alias."""
    p = tmp_path / "laughs.yaml"
    p.write_text(text)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert time.perf_counter() - t0 < 1.0
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and "anchors and aliases" in msg and f"line {line}" in msg, msg
    assert "\n" not in msg


def test_yaml_without_aliases_still_loads_with_ampersands_and_stars_in_strings(tmp_path):
    p = tmp_path / "c.yml"
    p.write_text("seed: 4  # &not an anchor, *not an alias\ncamera:\n  render: 'resize'\nreward:\n  eta_o: 2.0\n")
    cfg = load_config(p)
    assert cfg.seed == 4 and cfg.reward.eta_o == 2.0 and cfg.camera.render == "resize"
