"""Depth and self-state noise: statistics of each stage, clipping, blur against cv2, determinism."""

from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist

import cv2
import numpy as np
import pytest

from dprl_flight.config import NoiseConfig
from dprl_flight.observation import encode_depth
from dprl_flight.sim.noise import NoiseModel, normal_quantile_table

N, H, W = 64, 80, 100
ALL_OFF = NoiseConfig(salt_pepper=False, gaussian=False, motion_blur=False, state=False)


def _run(cfg: NoiseConfig, depth: np.ndarray, max_range: float, seeds=None):
    n = depth.shape[0]
    model = NoiseModel(cfg, n, list(range(100, 100 + n)) if seeds is None else seeds)
    clean = np.zeros(depth.shape, np.uint8)
    noisy = np.zeros(depth.shape, np.uint8)
    model.apply_depth(np.ascontiguousarray(depth, dtype=np.float32), max_range, clean, noisy)
    return clean, noisy


def _const(value: float, n=N):
    return np.full((n, H, W), value, dtype=np.float32)


# ------------------------------------------------------------------------------------------ salt and pepper


def test_salt_and_pepper_rate():
    cfg = dataclasses.replace(ALL_OFF, salt_pepper=True)
    clean, noisy = _run(cfg, _const(25.0), 50.0)
    assert np.all(clean == 128)
    npix = noisy.size
    # an implementation may quantise p (e.g. to round(p * 65536) / 65536): 0.1 sigma here, inside the tolerance
    p = cfg.salt_pepper_p
    salt = int(np.count_nonzero(noisy == 255))
    pepper = int(np.count_nonzero(noisy == 0))
    hits = salt + pepper
    # every other pixel is untouched
    assert np.count_nonzero(noisy == 128) == npix - hits
    assert abs(hits - npix * p) <= 3 * math.sqrt(npix * p * (1 - p))
    # half salt, half pepper (binomial(hits, 1/2))
    assert abs(salt - hits / 2) <= 3 * math.sqrt(hits / 4)


def test_salt_and_pepper_rate_spread_over_drones_and_image():
    cfg = dataclasses.replace(ALL_OFF, salt_pepper=True, salt_pepper_p=0.05)
    _, noisy = _run(cfg, _const(25.0), 50.0)
    hit = noisy != 128
    p = 0.05
    # per drone and per image half, the rate is p (no drone, row block or column block left clean)
    per_drone = hit.reshape(N, -1).mean(axis=1)
    sigma_drone = math.sqrt(p * (1 - p) / (H * W))
    assert np.all(np.abs(per_drone - p) < 5 * sigma_drone)
    for block in (hit[:, : H // 2], hit[:, H // 2:], hit[:, :, : W // 2], hit[:, :, W // 2:]):
        assert abs(block.mean() - p) < 5 * math.sqrt(p * (1 - p) / block.size)


# ------------------------------------------------------------------------------------------ gaussian


def test_gaussian_std_and_mean():
    cfg = dataclasses.replace(ALL_OFF, gaussian=True)
    # max_range 255: the encoding of depth d is exactly 255 - d, so 127 m -> 128 exactly (interior integer)
    clean, noisy = _run(cfg, _const(127.0), 255.0)
    assert np.all(clean == 128)
    diff = noisy.astype(np.float64) - 128.0
    # rounding to uint8 adds a uniform(-1/2, 1/2) error: variance sigma^2 + 1/12
    expected_std = math.sqrt(cfg.gaussian_sigma**2 + 1.0 / 12.0)
    assert diff.std() == pytest.approx(expected_std, rel=0.02)
    assert abs(diff.mean()) < 0.03
    # roughly normal: ~68 % within one sigma (|diff| <= 3 means within [-3.5, 3.5] before rounding)
    frac = np.mean(np.abs(diff) <= 3)
    assert frac == pytest.approx(2 * NormalDist().cdf(3.5 / 3.0) - 1, abs=0.01)


def test_gaussian_mean_shift():
    cfg = dataclasses.replace(ALL_OFF, gaussian=True, gaussian_mean=5.0, gaussian_sigma=1.0)
    _, noisy = _run(cfg, _const(127.0, n=8), 255.0)
    assert noisy.astype(np.float64).mean() - 128.0 == pytest.approx(5.0, abs=0.05)


def test_gaussian_clips_at_near_end_no_wraparound():
    cfg = dataclasses.replace(ALL_OFF, gaussian=True)
    clean, noisy = _run(cfg, _const(0.0), 50.0)  # 0 m -> 255
    assert np.all(clean == 255)
    # negative noise must not wrap to small values (the official code's bug), positive noise clips at 255
    assert noisy.min() >= 200
    assert noisy.max() == 255
    # positive noise is clipped to 255, and values in (254.5, 255) round to it: P(N(0, 3) > -0.5)
    assert np.mean(noisy == 255) == pytest.approx(NormalDist(0, 3).cdf(0.5), abs=0.01)
    # a near-255 image (254, 253): still no wrap-around
    for v in (1.0, 2.0):
        _, noisy = _run(cfg, _const(v, n=16), 255.0)
        assert noisy.min() >= 200


def test_gaussian_clips_at_far_end():
    cfg = dataclasses.replace(ALL_OFF, gaussian=True)
    clean, noisy = _run(cfg, _const(80.0), 50.0)  # beyond max_range -> 0
    assert np.all(clean == 0)
    assert noisy.max() <= 55  # no wrap-around to ~255
    assert np.mean(noisy == 0) == pytest.approx(NormalDist(0, 3).cdf(0.5), abs=0.01)


def test_gaussian_sigma_zero_is_off():
    cfg = dataclasses.replace(ALL_OFF, gaussian=True, gaussian_sigma=0.0)
    depth = np.random.default_rng(0).uniform(0, 60, (4, H, W)).astype(np.float32)
    clean, noisy = _run(cfg, depth, 50.0)
    np.testing.assert_array_equal(noisy, clean)


# ------------------------------------------------------------------------------------------ motion blur


@pytest.mark.parametrize("k", [3, 5, 7])
def test_motion_blur_matches_cv2_integer_image(k):
    cfg = dataclasses.replace(ALL_OFF, motion_blur=True, motion_blur_kernel=k)
    rng = np.random.default_rng(k)
    values = rng.integers(0, 256, size=(4, H, W)).astype(np.float32)
    # max_range 255: the float image before blur is exactly `values`; an odd box mean of integers never ends in .5
    clean, noisy = _run(cfg, 255.0 - values, 255.0)
    np.testing.assert_array_equal(clean, values.astype(np.uint8))
    for n in range(4):
        ref = np.floor(cv2.blur(values[n], (k, 1)) + 0.5)  # BORDER_REFLECT_101, horizontal box
        np.testing.assert_array_equal(noisy[n], ref.astype(np.uint8))


def test_motion_blur_matches_cv2_float_image():
    cfg = dataclasses.replace(ALL_OFF, motion_blur=True, motion_blur_kernel=3)
    depth = np.random.default_rng(5).uniform(0, 50, (4, H, W)).astype(np.float32)
    _, noisy = _run(cfg, depth, 50.0)
    for n in range(4):
        img = 255.0 - np.minimum(depth[n] * np.float32(255.0 / 50.0), 255.0)
        ref = np.floor(cv2.blur(img.astype(np.float32), (3, 1)) + 0.5).astype(np.int64)
        diff = np.abs(noisy[n].astype(np.int64) - ref)
        assert diff.max() <= 1
        assert np.mean(diff == 0) > 0.999  # only float ties may differ


def test_motion_blur_is_horizontal_only():
    cfg = dataclasses.replace(ALL_OFF, motion_blur=True, motion_blur_kernel=3)
    values = np.zeros((1, H, W), np.float32)
    values[0, 40, 50] = 255.0  # one bright pixel
    _, noisy = _run(cfg, 255.0 - values, 255.0)
    nz = np.argwhere(noisy[0] > 0)
    assert set(map(tuple, nz)) == {(40, 49), (40, 50), (40, 51)}
    assert noisy[0, 40, 49] == 85


def test_motion_blur_kernel_one_is_identity():
    cfg = dataclasses.replace(ALL_OFF, motion_blur=True, motion_blur_kernel=1)
    depth = np.random.default_rng(9).uniform(0, 60, (2, H, W)).astype(np.float32)
    clean, noisy = _run(cfg, depth, 50.0)
    np.testing.assert_array_equal(noisy, clean)


# ------------------------------------------------------------------------------------------ clean copy, off, seeds


def test_all_off_noisy_equals_clean():
    depth = np.random.default_rng(2).uniform(-1, 70, (8, H, W)).astype(np.float32)
    clean, noisy = _run(ALL_OFF, depth, 50.0)
    np.testing.assert_array_equal(noisy, clean)


def test_clean_equals_encode_depth_special_values():
    depth = np.array([0.0, 50.0, 60.0, 25.0, -1.0, 12.5, 37.5], np.float32)
    img = np.zeros((1, H, W), np.float32)
    img[0, 0, : len(depth)] = depth
    clean, _ = _run(dataclasses.replace(NoiseConfig()), img, 50.0)
    np.testing.assert_array_equal(clean[0, 0, : len(depth)], encode_depth(depth, 50.0))


def test_clean_close_to_encode_depth_random():
    depth = np.random.default_rng(4).uniform(-2, 60, (N, H, W)).astype(np.float32)
    clean, _ = _run(NoiseConfig(), depth, 50.0)
    ref = encode_depth(depth, 50.0)
    assert np.abs(clean.astype(int) - ref.astype(int)).max() <= 1
    assert np.mean(clean == ref) > 0.9999


def test_clean_equals_encode_depth_random():
    # the privileged copy must be the observation contract's encoding, pixel for pixel
    depth = np.random.default_rng(4).uniform(-2, 60, (N, H, W)).astype(np.float32)
    clean, _ = _run(NoiseConfig(), depth, 50.0)
    ref = encode_depth(depth, 50.0)
    mismatch = np.count_nonzero(clean != ref)
    assert np.abs(clean.astype(int) - ref.astype(int)).max() <= 1
    assert mismatch == 0, f"{mismatch} pixels of {depth.size} differ from observation.encode_depth"


def test_determinism_same_seed_identical():
    depth = np.random.default_rng(6).uniform(0, 60, (8, H, W)).astype(np.float32)
    a = _run(NoiseConfig(), depth, 50.0, seeds=list(range(8)))
    b = _run(NoiseConfig(), depth, 50.0, seeds=list(range(8)))
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])


def test_determinism_different_seed_differs():
    depth = np.random.default_rng(6).uniform(0, 60, (8, H, W)).astype(np.float32)
    a = _run(NoiseConfig(), depth, 50.0, seeds=list(range(8)))
    b = _run(NoiseConfig(), depth, 50.0, seeds=list(range(1, 9)))
    np.testing.assert_array_equal(a[0], b[0])  # the clean copy does not depend on the seed
    for n in range(8):
        assert not np.array_equal(a[1][n], b[1][n])
    # drones with different seeds draw different noise from each other
    c = _run(dataclasses.replace(ALL_OFF, gaussian=True), _const(127.0, n=2), 255.0, seeds=[1, 2])[1]
    assert not np.array_equal(c[0], c[1])


def test_streams_advance_between_calls():
    cfg = dataclasses.replace(ALL_OFF, gaussian=True)
    model = NoiseModel(cfg, 2, [1, 2])
    depth = _const(127.0, n=2)
    clean = np.zeros(depth.shape, np.uint8)
    first, second = np.zeros_like(clean), np.zeros_like(clean)
    model.apply_depth(depth, 255.0, clean, first)
    model.apply_depth(depth, 255.0, clean, second)
    assert not np.array_equal(first, second)
    model.reseed(0, 1)
    third = np.zeros_like(clean)
    model.apply_depth(depth, 255.0, clean, third, index=np.array([0]))
    np.testing.assert_array_equal(third[0], first[0])  # reseeding restarts drone 0's stream
    assert np.all(third[1] == 0)  # drones not in `index` are untouched


# ------------------------------------------------------------------------------------------ state noise


def _clamped_std(sigma: float, clip: float) -> float:
    """Std of clip(N(0, sigma), -clip, clip)."""
    c = clip / sigma
    nd = NormalDist()
    q = 1 - nd.cdf(c)
    second = (1 - 2 * q) - 2 * c * nd.pdf(c) + 2 * c * c * q
    return sigma * math.sqrt(second)


def test_state_noise_statistics():
    cfg = NoiseConfig()
    n = 4096
    model = NoiseModel(cfg, n, list(range(n)))
    clean = np.zeros((n, 8), np.float32)
    noisy = model.apply_state(clean)
    assert noisy.dtype == np.float32 and noisy.shape == (n, 8)
    assert np.abs(noisy).max() <= cfg.state_clip + 1e-7
    assert noisy.std() == pytest.approx(_clamped_std(cfg.state_sigma, cfg.state_clip), rel=0.03)
    assert noisy.std() == pytest.approx(0.016, rel=0.05)
    assert abs(noisy.mean()) < 3e-4
    # the clip is reached (the tails beyond 2.45 sigma are clamped onto it)
    assert np.mean(np.abs(noisy) > cfg.state_clip - 1e-6) == pytest.approx(2 * (1 - NormalDist().cdf(
        cfg.state_clip / cfg.state_sigma)), abs=0.004)
    # different entries of one state are independent draws
    assert np.abs(np.corrcoef(noisy[:, 0], noisy[:, 1])[0, 1]) < 0.05


def test_state_noise_clipped_to_unit_range():
    cfg = NoiseConfig()
    n = 512
    model = NoiseModel(cfg, n, list(range(n)))
    clean = np.tile(np.array([1, -1, 1, -1, 0.99, -0.99, 0.5, 0], np.float32), (n, 1))
    noisy = model.apply_state(clean)
    assert noisy.max() <= 1.0 and noisy.min() >= -1.0
    assert np.all(np.abs(noisy - clean) <= cfg.state_clip + 1e-6)


def test_state_noise_off_and_index():
    clean = np.random.default_rng(0).uniform(-1, 1, (4, 8)).astype(np.float32)
    off = NoiseModel(dataclasses.replace(NoiseConfig(), state=False), 4, [0, 1, 2, 3])
    np.testing.assert_array_equal(off.apply_state(clean), clean)
    a = NoiseModel(NoiseConfig(), 4, [0, 1, 2, 3])
    b = NoiseModel(NoiseConfig(), 4, [0, 1, 2, 3])
    full = a.apply_state(clean)
    part = b.apply_state(clean[[2]], index=np.array([2]))
    np.testing.assert_array_equal(part[0], full[2])  # drone 2's noise comes from drone 2's stream


def test_normal_quantile_table():
    t = normal_quantile_table()
    assert t.shape == (65536,) and t.dtype == np.float32
    assert np.all(np.diff(t) > 0)
    assert abs(float(t.mean())) < 1e-6
    assert float(t.astype(np.float64).std()) == pytest.approx(1.0, abs=1e-3)


# ------------------------------------------------------------------------------------------ domain randomisation


def test_default_noise_is_not_randomised_and_draws_nothing():
    depth = np.random.default_rng(4).uniform(0, 60, (4, H, W)).astype(np.float32)
    plain = NoiseModel(NoiseConfig(), 4, [0, 1, 2, 3])
    redrawn = NoiseModel(NoiseConfig(), 4, [0, 1, 2, 3])
    assert not plain.randomized and np.all(plain.level == 1.0) and np.all(plain.blur_k == 3)
    redrawn.new_episode(np.arange(4))  # a no-op at fixed noise: the same images as never calling it
    outs = []
    for model in (plain, redrawn):
        clean, noisy = np.zeros((4, H, W), np.uint8), np.zeros((4, H, W), np.uint8)
        model.apply_depth(depth, 50.0, clean, noisy)
        outs.append((noisy.copy(), model.apply_state(np.zeros((4, 8), np.float32))))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_level_zero_and_blur_one_give_the_clean_image_and_state():
    cfg = dataclasses.replace(NoiseConfig(), level_range=(0.0, 0.0), blur_kernels=(1,))
    depth = np.random.default_rng(6).uniform(0, 60, (4, H, W)).astype(np.float32)
    clean, noisy = _run(cfg, depth, 50.0)
    np.testing.assert_array_equal(noisy, clean)
    state = np.random.default_rng(0).uniform(-1, 1, (4, 8)).astype(np.float32)
    np.testing.assert_array_equal(NoiseModel(cfg, 4, [0, 1, 2, 3]).apply_state(state), state)


def test_each_drone_gets_its_own_level_and_its_noise_scales_with_it():
    n, sigma, p = 32, 8.0, 0.01
    cfg = dataclasses.replace(ALL_OFF, gaussian=True, gaussian_sigma=sigma, salt_pepper=True, salt_pepper_p=p,
                              state=True, level_range=(0.5, 2.0))
    model = NoiseModel(cfg, n, list(range(n)))
    assert model.randomized
    assert np.all((model.level >= 0.5) & (model.level <= 2.0)) and model.level.std() > 0.2
    clean = np.zeros((n, H, W), np.uint8)
    noisy = np.zeros((n, H, W), np.uint8)
    model.apply_depth(_const(25.0, n), 50.0, clean, noisy)  # mid-grey 128: no clipping at 2 * 8 sigma
    resid = noisy.reshape(n, -1).astype(np.float64) - 128.0
    salt = np.abs(resid) > 100  # salt/pepper pixels land at 0 or 255, Gaussian ones within 6 sigma of 128
    npix = H * W
    for i in range(n):
        s = sigma * model.level[i]
        g = resid[i][~salt[i]]
        # rounding to uint8 adds 1/12 to the variance
        assert g.std() == pytest.approx(math.sqrt(s * s + 1 / 12), rel=0.05), i
        q = p * model.level[i]
        assert abs(salt[i].sum() - npix * q) <= 4 * math.sqrt(npix * q), i
    # the self-state noise scales with the same level (still clipped at state_clip)
    z = model.apply_state(np.zeros((n, 2000), np.float32))
    for i in range(n):
        expected = _clamped_std(cfg.state_sigma * model.level[i], cfg.state_clip)
        assert z[i].std() == pytest.approx(expected, rel=0.06), i


def test_blur_length_is_drawn_per_drone_from_the_list_and_applied():
    n = 24
    cfg = dataclasses.replace(ALL_OFF, motion_blur=True, motion_blur_kernel=3, blur_kernels=(1, 5))
    model = NoiseModel(cfg, n, list(range(n)))
    assert set(model.blur_k.tolist()) == {1, 5}
    values = np.random.default_rng(1).integers(0, 256, size=(n, H, W)).astype(np.float32)
    clean = np.zeros((n, H, W), np.uint8)
    noisy = np.zeros((n, H, W), np.uint8)
    model.apply_depth(255.0 - values, 255.0, clean, noisy)
    for i in range(n):
        k = int(model.blur_k[i])
        ref = np.floor(cv2.blur(values[i], (k, 1)) + 0.5) if k > 1 else values[i]
        np.testing.assert_array_equal(noisy[i], ref.astype(np.uint8), err_msg=f"drone {i}, k={k}")


def test_new_episode_redraws_only_the_named_drones_and_is_seeded():
    cfg = dataclasses.replace(NoiseConfig(), level_range=(0.0, 3.0), blur_kernels=(1, 3, 5, 7))
    a = NoiseModel(cfg, 4, [0, 1, 2, 3])
    b = NoiseModel(cfg, 4, [0, 1, 2, 3])
    before = a.level.copy()
    a.new_episode([2])
    assert a.level[2] != before[2]
    np.testing.assert_array_equal(np.delete(a.level, 2), np.delete(before, 2))
    b.new_episode([2])
    np.testing.assert_array_equal(a.level, b.level)  # the same seeds draw the same levels
    np.testing.assert_array_equal(a.blur_k, b.blur_k)
    a.reseed(2, 99)
    b.reseed(2, 99)
    a.new_episode([2])
    b.new_episode([2])
    assert a.level[2] == b.level[2]


def test_blur_randomisation_leaves_a_switched_off_blur_off():
    cfg = dataclasses.replace(ALL_OFF, motion_blur=False, blur_kernels=(3, 5))
    depth = np.random.default_rng(3).uniform(0, 60, (6, H, W)).astype(np.float32)
    clean, noisy = _run(cfg, depth, 50.0)
    np.testing.assert_array_equal(noisy, clean)
