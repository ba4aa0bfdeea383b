"""Plots: each writes a valid, reasonably small PNG; bad inputs are rejected with a clear error."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dprl_flight.config import WorldConfig
from dprl_flight.eval.plots import plot_world, save_depth_pair_png, save_depth_png
from dprl_flight.sim.world import World, generate_world


def _png(path, min_w: int, min_h: int) -> np.ndarray:
    assert path.exists()
    assert 2_000 < path.stat().st_size < 300_000
    img = cv2.imread(str(path))
    assert img is not None, f"{path} is not a readable image"
    assert img.shape[1] >= min_w and img.shape[0] >= min_h
    assert img.std() > 5  # not a blank canvas
    return img


@pytest.fixture(scope="module")
def world():
    return generate_world("paper", 1, WorldConfig())


def test_plot_world_plain(tmp_path, world):
    out = plot_world(world, tmp_path / "sub" / "top.png")
    assert out == tmp_path / "sub" / "top.png"
    _png(out, 600, 600)


def test_plot_world_with_trajectories_goal_and_fixed_goal(tmp_path, world):
    t = np.linspace(0.0, 1.0, 40)[:, None]
    trajs = [
        (np.hstack([60 * t, 5 * np.sin(6 * t), 5 + 0 * t]), "success"),
        (np.hstack([-30 * t, 20 * t, 5 + 0 * t]), "crash"),
        (np.hstack([-90 * t, -20 * t, 5 + 0 * t]), "out_of_area"),
        (np.hstack([10 * t, -10 * t, 5 + 0 * t]), "timeout"),
        (np.hstack([3 * t, 30 * t, 5 + 0 * t]), "something_else"),
        np.hstack([5 * t, -40 * t, 5 + 0 * t]),  # plain array: no end marker
    ]
    _png(plot_world(world, tmp_path / "a.png", trajectories=trajs, goal=[60.0, 0.0, 5.0], title="t"), 600, 600)
    fixed = World(world.cylinders, world.bounds, world.start, goal=np.array([0.0, 64.0, 5.0]), name="fixed")
    _png(plot_world(fixed, tmp_path / "b.png", trajectories=[trajs[0][0]]), 600, 600)
    empty = World(np.zeros((0, 4)), world.bounds, world.start)
    _png(plot_world(empty, tmp_path / "c.png"), 600, 600)


def test_plot_world_every_kind_with_a_side_view(tmp_path, world):
    mixed = World(np.array([[10.0, 0.0, 1.0, 8.0], [20.0, 5.0, 0.3, 6.0]]), world.bounds, world.start,
                  cylinder_base=[0.0, 3.0],
                  boxes=[[30.0, -10.0, 8.0, 4.0, 30.0, 0.0, 12.0], [-20.0, 10.0, 10.0, 3.0, -45.0, 6.0, 7.0]],
                  ellipsoids=[[10.0, 0.0, 9.0, 3.0, 2.0, 2.0], [-30.0, -30.0, 0.5, 1.0, 1.0, 1.0]])
    top_side = _png(plot_world(mixed, tmp_path / "m.png"), 600, 800)
    assert top_side.shape[0] > 1.25 * top_side.shape[1]  # the x-z panel under the map
    top = _png(plot_world(mixed, tmp_path / "t.png", side_view=False), 600, 600)
    assert top.shape[0] == top.shape[1]
    # a cylinder-only world: the picture it always was (no side view unless asked for)
    assert cv2.imread(str(plot_world(world, tmp_path / "c.png"))).shape == top.shape
    _png(plot_world(world, tmp_path / "cs.png", side_view=True), 600, 800)


def test_plot_world_rejects_bad_trajectory(tmp_path, world):
    with pytest.raises(ValueError, match="shape"):
        plot_world(world, tmp_path / "x.png", trajectories=[np.zeros(5)])


def test_depth_png_upscaled(tmp_path):
    depth = np.linspace(0.5, 60.0, 80 * 100, dtype=np.float32).reshape(80, 100)
    out = save_depth_png(depth, tmp_path / "d.png", max_range=50.0, upscale=4)
    _png(out, 400, 320)


def test_depth_pair_png(tmp_path):
    rng = np.random.default_rng(0)
    clean = np.full((80, 100), 20.0, dtype=np.float32)
    clean[40:] = np.linspace(2.0, 15.0, 40, dtype=np.float32)[::-1, None]
    noisy = np.clip(clean + rng.normal(0.0, 0.5, clean.shape), 0, 50).astype(np.float32)
    out = save_depth_pair_png(clean, noisy, tmp_path / "pair.png", max_range=50.0)
    _png(out, 800, 320)


def test_depth_png_rejects_bad_shape(tmp_path):
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        save_depth_png(np.zeros((2, 3, 4)), tmp_path / "x.png")
    with pytest.raises(ValueError, match="upscale"):
        save_depth_png(np.zeros((8, 10)), tmp_path / "x.png", upscale=0)


def _eval_csv(folder, rows, with_ema=True):
    folder.mkdir(parents=True)
    cols = ["step", "heldout_sr", "heldout_aer"] + (["ema_heldout_sr", "ema_heldout_aer"] if with_ema else [])
    lines = [",".join(cols)] + [",".join(str(v) for v in r[:len(cols)]) for r in rows]
    (folder / "eval.csv").write_text("\n".join(lines) + "\n")


def test_learning_curves_are_the_mean_and_range_over_seeds_for_the_actor_and_its_average(tmp_path):
    from dprl_flight.eval.plots import learning_curves, plot_learning_curves

    # step, heldout_sr, heldout_aer, ema_heldout_sr, ema_heldout_aer
    _eval_csv(tmp_path / "run" / "seed0", [(10000, 0.2, 10, 0.1, 5), (20000, 0.6, 30, 0.8, 40)])
    _eval_csv(tmp_path / "run" / "seed1", [(10000, 0.4, 20, 0.3, 15), (20000, 0.8, 50, 0.9, 60),
                                           (30000, 0.9, 60, 0.9, 70)])  # drawn up to the shortest seed
    actor, averaged = learning_curves([tmp_path / "run"], averaged=True)
    assert (actor["label"], averaged["label"]) == ("run (2 seeds)", "run (2 seeds), averaged actor")
    assert (actor["style"], averaged["style"]) == ("-", "--")
    np.testing.assert_array_equal(actor["step"], [10000, 20000])
    np.testing.assert_allclose(actor["sr"]["mean"], [30, 70])
    np.testing.assert_allclose(actor["sr"]["min"], [20, 60])
    np.testing.assert_allclose(actor["aer"]["max"], [20, 50])
    np.testing.assert_allclose(averaged["sr"]["mean"], [20, 85])
    np.testing.assert_allclose(averaged["aer"]["mean"], [10, 50])
    assert len(learning_curves([tmp_path / "run"])) == 1  # the average only on request
    _png(plot_learning_curves([tmp_path / "run"], tmp_path / "c.png", averaged=True), 800, 300)

    _eval_csv(tmp_path / "plain", [(10000, 0.2, 10)], with_ema=False)
    with pytest.raises(ValueError, match=r"no column ema_heldout_sr \(trained without train.actor_ema\)"):
        plot_learning_curves([tmp_path / "plain"], tmp_path / "p.png", averaged=True)
    assert not (tmp_path / "p.png").exists()
