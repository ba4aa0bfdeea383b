"""`dprl-sim` in-process: outputs match the library, bad inputs give exit code 2 and one line, no traceback."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from dprl_flight.cli.sim import main
from dprl_flight.config import Config, load_config
from dprl_flight.sim.camera import render_depth
from dprl_flight.sim.world import generate_world, load_world

POSE = ["0", "0", "5", "0.3"]


@pytest.fixture(scope="module")
def world_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("world") / "paper-3.json"
    assert main(["world", "--generator", "paper", "--seed", "3", "--out", str(out)]) == 0
    return out


def _valid_png(path, min_side: int = 300) -> None:
    assert path.stat().st_size > 5_000
    img = cv2.imread(str(path))
    assert img is not None and min(img.shape[:2]) >= min_side


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dprl-sim: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, err)
    return lines[0]


# --------------------------------------------------------------------------------------------------- world


def test_world_generate_matches_library(tmp_path, capsys):
    out = tmp_path / "w" / "r7.json"
    png = tmp_path / "w" / "r7.png"
    rc = main(["world", "--generator", "random", "--seed", "7", "--out", str(out), "--png", str(png),
               "--set", "world.num_obstacles=30"])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert str(out) in stdout and "30 cylinders" in stdout and "random-seed7" in stdout
    cfg = load_config(None, ["world.num_obstacles=30"])
    assert load_world(out) == generate_world("random", 7, cfg.world)
    _valid_png(png)
    saved = load_config(tmp_path / "w" / "r7.config.toml")
    assert saved.world.num_obstacles == 30 and saved.world.generator == "random" and saved.seed == 7


def test_world_defaults_and_show(world_file, tmp_path, capsys):
    assert load_world(world_file) == generate_world("paper", 3, Config().world)
    png = tmp_path / "top.png"
    assert main(["world", "--show", str(world_file), "--png", str(png)]) == 0
    assert str(png) in capsys.readouterr().out
    _valid_png(png)
    assert (tmp_path / "top.config.toml").exists()


# -------------------------------------------------------------------------------------------------- render


def test_render_matches_render_depth(world_file, tmp_path, capsys):
    npy, png = tmp_path / "view.npy", tmp_path / "view.png"
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--npy", str(npy), "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "median" in out
    got = np.load(npy)
    assert got.dtype == np.float32 and got.shape == (80, 100)
    expected = render_depth(load_world(world_file).cylinders, [float(v) for v in POSE], Config().camera)
    np.testing.assert_array_equal(got, expected)
    _valid_png(png)
    assert (tmp_path / "view.config.toml").exists()


def test_render_negative_yaw_and_set(world_file, tmp_path):
    npy = tmp_path / "v.npy"
    assert main(["render", "--world", str(world_file), "--pose", "3", "-2", "4", "-1.2", "--npy", str(npy),
                 "--set", "camera.max_range=30"]) == 0
    cfg = load_config(None, ["camera.max_range=30"])
    expected = render_depth(load_world(world_file).cylinders, (3, -2, 4, -1.2), cfg.camera)
    np.testing.assert_array_equal(np.load(npy), expected)
    assert np.load(npy).max() <= 30.0


def test_render_at_an_attitude_tilts_a_body_fixed_camera(world_file, tmp_path, capsys):
    npy = tmp_path / "tilted.npy"
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--attitude", "0.1", "-0.3",
                 "--npy", str(npy)]) == 0
    cam = dataclasses.replace(Config().camera, mount="body")
    expected = render_depth(load_world(world_file).cylinders, [float(v) for v in POSE], cam, attitude=(0.1, -0.3))
    np.testing.assert_array_equal(np.load(npy), expected)
    level = render_depth(load_world(world_file).cylinders, [float(v) for v in POSE], Config().camera)
    assert not np.array_equal(expected, level)  # pitched down 0.3 rad: more ground, nearer
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--attitude", "nan", "0"]) == 2
    assert "--attitude" in capsys.readouterr().err


def test_render_noisy(world_file, tmp_path, capsys):
    clean_npy, noisy_npy, png = tmp_path / "c.npy", tmp_path / "n.npy", tmp_path / "pair.png"
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--npy", str(clean_npy)]) == 0
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--noisy", "--seed", "5",
                 "--npy", str(noisy_npy), "--png", str(png)]) == 0
    assert "noisy depth" in capsys.readouterr().out
    clean, noisy = np.load(clean_npy), np.load(noisy_npy)
    assert noisy.dtype == np.float32 and noisy.shape == clean.shape
    assert np.mean(np.abs(noisy - clean) > 0.5) > 0.05  # the noise is there
    assert abs(float(np.median(noisy)) - float(np.median(clean))) < 1.0  # but it is noise, not another image
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > 1.6 * img.shape[0]  # clean | noisy side by side
    # seeded: the same seed gives the same noisy image
    again = tmp_path / "n2.npy"
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--noisy", "--seed", "5",
                 "--npy", str(again)]) == 0
    np.testing.assert_array_equal(np.load(again), noisy)


# --------------------------------------------------------------------------------------------------- bench


def test_bench_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--envs", "4", "--steps", "20", "--warmup", "3", "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("envs", "steps", "env_steps_per_s", "batch_step_ms", "parts_ms", "resets_per_1000_steps",
                "memory_per_drone_bytes", "numba_threads", "machine"):
        assert key in result, key
    assert result["envs"] == 4 and result["steps"] == 20
    assert set(result["parts_ms"]) >= {"render", "noise", "dynamics", "reward_and_end"}
    assert result["env_steps_per_s"] > 0 and result["batch_step_ms"] > 0
    # two uint8 depth images per drone alone are 16 000 bytes; the float32 render buffer another 32 000
    assert 40_000 < result["memory_per_drone_bytes"] < 1_000_000
    assert json.loads(out.read_text()) == result
    assert (tmp_path / "bench.config.toml").exists()


# ---------------------------------------------------------------------------------------------- user errors


def test_missing_world_file(tmp_path, capsys):
    missing = tmp_path / "nope.json"
    assert main(["render", "--world", str(missing), "--pose", *POSE]) == 2
    _one_line_error(capsys, "nope.json", "no such world file")
    assert main(["world", "--show", str(missing), "--png", str(tmp_path / "x.png")]) == 2
    _one_line_error(capsys, "nope.json")


def test_malformed_world_json(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"cylinders": [[1, 2, 3]], ')
    assert main(["render", "--world", str(bad), "--pose", *POSE]) == 2
    _one_line_error(capsys, "bad.json", "JSON")
    bad.write_text('{"cylinders": [[1, 2, 3]], "bounds": {"x": [-5, 5], "y": [-5, 5], "z": [0, 5]}, '
                   '"start": [0, 0, 1]}')
    assert main(["render", "--world", str(bad), "--pose", *POSE]) == 2
    _one_line_error(capsys, "bad.json", "cylinders[0]")


def test_unknown_set_key(tmp_path, capsys):
    assert main(["world", "--out", str(tmp_path / "w.json"), "--set", "world.no_such_key=1"]) == 2
    _one_line_error(capsys, "world.no_such_key")
    assert not (tmp_path / "w.json").exists()
    assert main(["bench", "--envs", "2", "--set", "reward.eta_r=abc"]) == 2
    _one_line_error(capsys, "reward.eta_r")


def test_bad_pose_count(world_file, capsys):
    assert main(["render", "--world", str(world_file), "--pose", "0", "0", "5"]) == 2
    _one_line_error(capsys, "--pose", "4", "got 3")
    assert main(["render", "--world", str(world_file), "--pose", "0", "0", "5", "x"]) == 2
    _one_line_error(capsys, "--pose", "'x'")


def test_unknown_generator(tmp_path, capsys):
    assert main(["world", "--generator", "desert", "--out", str(tmp_path / "w.json")]) == 2
    _one_line_error(capsys, "--generator", "desert", "paper", "forest")
    assert main(["bench", "--world-generator", "desert"]) == 2
    _one_line_error(capsys, "desert")
    assert main(["bench", "--compare-generator", "desert"]) == 2
    _one_line_error(capsys, "desert")


# ---------------------------------------------------------------------------- structure generators (issue 35)


@pytest.mark.parametrize("generator", ["forest", "urban", "mixed"])
def test_world_structure_generator_png_and_summary(generator, tmp_path, capsys):
    out, png = tmp_path / f"{generator}.json", tmp_path / f"{generator}.png"
    assert main(["world", "--generator", generator, "--seed", "2", "--out", str(out), "--png", str(png)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    world = load_world(out)
    assert world == generate_world(generator, 2, Config().world)
    n_raised = int(np.sum(world.cylinder_base > 0))
    assert line.startswith(f"{generator}-seed2: {len(world.cylinders)} cylinders ({n_raised} raised), "
                           f"{len(world.boxes)} boxes ("), line
    assert f"{len(world.ellipsoids)} ellipsoids, {world.num_solids} solids" in line
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 1.25 * img.shape[1]  # the side view under the map
    assert img.std() > 5
    # --show draws the same file again
    shown = tmp_path / "shown.png"
    assert main(["world", "--show", str(out), "--png", str(shown)]) == 0
    assert cv2.imread(str(shown)).shape == img.shape


def test_world_summary_of_a_cylinder_world_is_unchanged(world_file, tmp_path, capsys):
    assert main(["world", "--show", str(world_file), "--png", str(tmp_path / "p.png")]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line == "paper-seed3: 70 cylinders, start [0.0, 0.0, 5.0], goal sampled on the 65 m circle"
    img = cv2.imread(str(tmp_path / "p.png"))
    assert img.shape[0] == img.shape[1]  # top-down only, as before


def test_render_draws_every_kind(tmp_path, capsys):
    out = tmp_path / "u.json"
    assert main(["world", "--generator", "urban", "--seed", "1", "--out", str(out)]) == 0
    world = load_world(out)
    assert world.has_extra_solids
    npy = tmp_path / "u.npy"
    assert main(["render", "--world", str(out), "--pose", *POSE, "--npy", str(npy)]) == 0
    pose = [float(v) for v in POSE]
    expected = render_depth(world, pose, Config().camera)
    np.testing.assert_array_equal(np.load(npy), expected)
    assert not np.array_equal(expected, render_depth(world.cylinders, pose, Config().camera))  # boxes drawn
    capsys.readouterr()
    box = world.boxes[0]
    inside = [str(box[0]), str(box[1]), str(0.5 * (box[5] + box[6])), "0"]
    assert main(["render", "--world", str(out), "--pose", *inside]) == 0
    assert "inside boxes[0]" in capsys.readouterr().err


def test_bench_compares_a_generator_in_the_same_run(capsys):
    assert main(["bench", "--envs", "2", "--steps", "5", "--warmup", "1", "--compare-generator", "mixed"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["world_generator"] == "paper"
    assert result["solids_per_world"] == {"cylinders": 70, "raised_cylinders": 0, "boxes": 0, "raised_boxes": 0,
                                          "ellipsoids": 0}
    cmp = result["compare"]
    assert cmp["world_generator"] == "mixed" and cmp["env_steps_per_s"] > 0
    assert set(cmp["parts_ms"]) == set(cmp["ratio_parts"]) == {"render", "nearest_obstacles"}
    assert all(cmp["solids_per_world"][k] > 0 for k in ("cylinders", "raised_cylinders", "boxes", "raised_boxes",
                                                         "ellipsoids"))


def test_other_mistakes(world_file, tmp_path, capsys):
    cases = [
        (["world"], "--out"),
        (["world", "--show", str(world_file)], "--png"),
        (["world", "--out", str(tmp_path / "w.txt")], ".json"),
        (["world", "--seed", "-1", "--out", str(tmp_path / "w.json")], "--seed"),
        (["world", "--out", str(tmp_path / "w.json"), "--config", str(tmp_path / "missing.toml")], "missing.toml"),
        (["render", "--world", str(world_file), "--pose", *POSE, "--png", str(tmp_path / "x.jpg")], ".png"),
        (["bench", "--envs", "0"], "--envs"),
        (["bench", "--steps", "many"], "--steps"),
        (["frobnicate"], "frobnicate"),
        ([], "command"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        _one_line_error(capsys, needle)


def test_unwritable_output(world_file, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["render", "--world", str(world_file), "--pose", *POSE, "--npy", str(blocker / "v.npy")]) == 2
    _one_line_error(capsys, "file")


def test_help(capsys):
    assert main(["--help"]) == 0
    assert "examples" in capsys.readouterr().out
    for cmd in ("world", "render", "bench"):
        assert main([cmd, "--help"]) == 0
        text = capsys.readouterr().out
        assert "examples:" in text and f"dprl-sim {cmd}" in text
