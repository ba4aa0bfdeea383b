"""Partial observability: depth-image and self-state noise, seeded, each stage switchable.

Depth noise works on the uint8 encoding's 0..255 scale in floating point, in the paper's order:
1. salt-and-pepper: a pixel becomes 0 (far) or 255 (near) with probability p (half each);
2. Gaussian: N(mean, sigma) added in float and clipped to 0..255 (not the official code's uint8 wrap-around);
3. motion blur: a horizontal box of k pixels (borders reflected as cv2.blur does);
then rounded to uint8. The clean encoding is produced alongside: it is the privileged copy.

Optional domain randomisation (NoiseConfig.level_range, blur_kernels): each drone's episode draws a level that
scales p, sigma and the state sigma, and a blur length; the draws come from a per-drone numpy stream of their own,
so that the fixed-noise default consumes no extra random numbers and stays bit-identical.

Random numbers are the main cost. Each drone has its own SplitMix64 stream (seeded from numpy's SeedSequence),
stepped inside the numba kernel, in parallel over drones. Gaussian noise: each pixel takes 16 bits, which index a
table of the normal distribution's quantiles at (k + 0.5)/65536 (exact inverse-CDF sampling at 16-bit resolution;
the tails are cut at +-4.2 sigma, which changes the variance by < 0.01 %). Salt-and-pepper: the gaps between
replaced pixels are drawn from the geometric distribution (exact Bernoulli(p) per pixel, ~p*H*W draws a frame).

`noise.model = "stereo"` replaces the three depth stages by a stereo depth camera (docs/depth_sensors.md), in
disparity d = f * B / z (f: focal length in capture pixels, B: camera.stereo_baseline), per pixel:
1. no data (invalid) where z < the minimum range f * B / max_disparity, where nothing is hit (z >= max_range),
   in the occlusion band left of every near edge (the left imager is the reference; the band's width is the
   disparity jump, scaled to the output width), and on a random fraction of the image (geometric gaps);
2. the other pixels: d + N(0, disparity_sigma), rounded to the disparity step, z = f * B / d (a step of 0 or less is
   no data), so that sigma_z = z^2 * disparity_sigma / (f * B);
3. encoded with observation's sensor rule: no data -> 0 (far), the rest as encode_depth.
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist

import numba as nb
import numpy as np

from dprl_flight.config import CameraConfig, NoiseConfig


@functools.lru_cache(maxsize=1)
def normal_quantile_table() -> np.ndarray:
    """(65536,) float32 standard-normal quantiles at the midpoints of 65536 equal-probability bins."""
    inv = NormalDist().inv_cdf
    return np.array([inv((k + 0.5) / 65536.0) for k in range(65536)], dtype=np.float32)


@nb.njit(cache=True, inline="always")
def _next(state):
    """One SplitMix64 step: (output, new state). Only the add is on the dependency chain, so the mixing of
    successive outputs overlaps in the CPU; SplitMix64 passes BigCrush."""
    state = state + np.uint64(0x9E3779B97F4A7C15)
    z = state
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31)), state


@nb.njit(cache=True, nogil=True)
def _encode(flat, scale, tmp, clean_flat):
    """The float encoding (near = 255) and its rounding, exactly as observation.encode_depth (no fastmath:
    reassociating 255 - x + 0.5 would round differently at ties)."""
    for p in range(flat.shape[0]):
        e = np.float32(255.0) - min(max(flat[p], np.float32(0.0)) * scale, np.float32(255.0))
        tmp[p] = e
        clean_flat[p] = np.uint8(np.int32(e + np.float32(0.5)))  # e >= 0: truncation is floor


@nb.njit(cache=True, fastmath=True, nogil=True)
def _noise_one(depth_m, scale, state, table, sp_log1m, g_on, g_mean, g_sigma, blur_k, clean_u8, noisy_u8, tmp):
    height, width = depth_m.shape
    npix = height * width
    flat = depth_m.reshape(npix)
    clean_flat = clean_u8.reshape(npix)
    st = state[0]
    # 1. encode (near = 255) in float; the rounded copy is the clean, privileged image
    _encode(flat, scale, tmp, clean_flat)
    # 2. salt-and-pepper: jump from one replaced pixel to the next by geometric gaps
    if sp_log1m < 0.0:
        p = -1
        while True:
            word, st = _next(st)
            u = (np.float64(word >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)  # (0, 1)
            p += 1 + np.int64(math.log(u) / sp_log1m)
            if p >= npix:
                break
            tmp[p] = np.float32(255.0) if (word & np.uint64(1)) else np.float32(0.0)
    # 3. Gaussian, added in float and clipped; one 64-bit word serves four pixels
    if g_on:
        for p0 in range(0, npix, 4):
            word, st = _next(st)
            for q in range(min(4, npix - p0)):
                v = tmp[p0 + q] + g_mean + g_sigma * table[np.int64((word >> np.uint64(16 * q)) & np.uint64(0xFFFF))]
                tmp[p0 + q] = min(max(v, np.float32(0.0)), np.float32(255.0))
    state[0] = st
    # 4. horizontal box blur (BORDER_REFLECT_101, as cv2.blur), rounded to uint8
    r = blur_k // 2
    inv_k = np.float32(1.0 / blur_k)
    for i in range(height):
        row = tmp[i * width: (i + 1) * width]
        out = noisy_u8[i]
        if r == 0 or width == 1:
            for j in range(width):
                out[j] = np.uint8(np.int32(row[j] + np.float32(0.5)))
            continue
        # interior: a branch-free loop the compiler vectorises (the common k = 3 spelled out)
        if r == 1:
            for j in range(1, width - 1):
                out[j] = np.uint8(np.int32((row[j - 1] + row[j] + row[j + 1]) * inv_k + np.float32(0.5)))
        else:
            for j in range(r, width - r):
                acc = np.float32(0.0)
                for q in range(-r, r + 1):
                    acc += row[j + q]
                out[j] = np.uint8(np.int32(acc * inv_k + np.float32(0.5)))
        # the r border pixels at each end
        for e in range(2 * r):
            j = e if e < r else width - 2 * r + e
            if j < 0 or (e >= r and j < r):
                continue  # images narrower than 2r: each border pixel once
            acc = np.float32(0.0)
            for q in range(j - r, j + r + 1):
                qq = q
                while qq < 0 or qq >= width:  # reflect101: -1 -> 1, W -> W-2
                    qq = -qq if qq < 0 else 2 * (width - 1) - qq
                acc += row[qq]
            out[j] = np.uint8(np.int32(acc * inv_k + np.float32(0.5)))


@nb.njit(cache=True, parallel=True)
def depth_noise_kernel(depth_m, scale, index, states, table, sp_log1m, g_on, g_mean, g_sigma, blur_k, clean_u8,
                       noisy_u8):
    """For drones `index`: depth_m (N, H, W) metres (scale = depth_scale(max_range)), states (N, 1) uint64
    SplitMix64 -> clean_u8, noisy_u8. sp_log1m, g_sigma (float) and blur_k (int) are per drone, (N,)."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        tmp = np.empty(depth_m.shape[1] * depth_m.shape[2], dtype=np.float32)
        _noise_one(depth_m[n], scale, states[n], table, sp_log1m[n], g_on, g_mean, g_sigma[n], blur_k[n],
                   clean_u8[n], noisy_u8[n], tmp)


@nb.njit(cache=True, fastmath=True, nogil=True)
def _stereo_one(depth_m, scale, state, table, fb, ratio, min_range, max_range, sigma_d, step, inv_log1m, occl_thr,
                clean_u8, noisy_u8, metres, tmp, disp, bad):
    height, width = depth_m.shape
    npix = height * width
    flat = depth_m.reshape(npix)
    clean_flat = clean_u8.reshape(npix)
    noisy_flat = noisy_u8.reshape(npix)
    st = state[0]
    _encode(flat, scale, tmp, clean_flat)
    # 1. disparity, and no data below the minimum range or without a hit
    for p in range(npix):
        z = flat[p]
        bad[p] = 1 if (z < min_range or z >= max_range or not z > 0.0) else 0
        disp[p] = fb / max(z, np.float32(1e-6))
    # occlusion: left of a near edge (disparity rising from j-1 to j) the right imager sees the near surface
    if occl_thr >= 0.0:
        for i in range(height):
            base = i * width
            for j in range(1, width):
                jump = disp[base + j] - disp[base + j - 1]
                if jump > occl_thr:
                    n = min(np.int64(math.ceil(jump * ratio)), j)
                    for q in range(j - n, j):
                        bad[base + q] = 1
    # random dropout by geometric gaps, as salt-and-pepper
    if inv_log1m < 0.0:
        p = -1
        while True:
            word, st = _next(st)
            u = (np.float64(word >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)
            p += 1 + np.int64(math.log(u) / inv_log1m)
            if p >= npix:
                break
            bad[p] = 1
    # 2. disparity noise and quantisation (one 64-bit word serves four pixels), 3. the sensor encoding
    for p0 in range(0, npix, 4):
        word, st = _next(st)
        for q in range(min(4, npix - p0)):
            p = p0 + q
            if bad[p]:
                noisy_flat[p] = np.uint8(0)  # no data reaches the policy as far (observation.sensor_depth)
                metres[p] = np.float32(0.0)  # what a real camera reports
                continue
            d = disp[p] + sigma_d * table[np.int64((word >> np.uint64(16 * q)) & np.uint64(0xFFFF))]
            if step > 0.0:
                d = np.float32(math.floor(d / step + np.float32(0.5))) * step
            if not d > 0.0:
                noisy_flat[p] = np.uint8(0)
                metres[p] = np.float32(0.0)
                continue
            z = fb / d
            metres[p] = z
            e = np.float32(255.0) - min(z * scale, np.float32(255.0))
            noisy_flat[p] = np.uint8(np.int32(e + np.float32(0.5)))
    state[0] = st


@nb.njit(cache=True, parallel=True)
def stereo_noise_kernel(depth_m, scale, index, states, table, fb, ratio, min_range, max_range, sigma_d, step,
                        inv_log1m, occl_thr, clean_u8, noisy_u8, noisy_m):
    """The stereo model for drones `index` (module docstring); sigma_d (float32) and inv_log1m are per drone, (N,);
    occl_thr < 0 switches the occlusion bands off. noisy_m (N, H, W) float32 gets the sensor's metres (0: no data)."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        npix = depth_m.shape[1] * depth_m.shape[2]
        tmp = np.empty(npix, dtype=np.float32)
        disp = np.empty(npix, dtype=np.float32)
        bad = np.empty(npix, dtype=np.uint8)
        _stereo_one(depth_m[n], scale, states[n], table, fb, ratio, min_range, max_range, sigma_d[n], step,
                    inv_log1m[n], occl_thr, clean_u8[n], noisy_u8[n], noisy_m[n].reshape(npix), tmp, disp, bad)


@nb.njit(cache=True)
def standard_normal_kernel(states, index, table, out):
    """out (len(index), D) <- standard normals from the streams of drones `index` (16-bit inverse-CDF table)."""
    for m in range(index.shape[0]):
        n = index[m]
        st = states[n, 0]
        for d in range(out.shape[1]):
            word, st = _next(st)
            out[m, d] = table[np.int64(word >> np.uint64(48))]
        states[n, 0] = st


def depth_scale(max_range: float) -> np.float32:
    """255 / max_range as float32: the one scale factor of the uint8 depth encoding."""
    return np.float32(255.0 / max_range)


def seed_state(seed) -> np.ndarray:
    """A (1,) uint64 SplitMix64 state from any SeedSequence-compatible seed."""
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return seq.generate_state(1, np.uint64)


def stereo_focal_baseline(camera: CameraConfig) -> float:
    """f * B (pixel-metres): the focal length in capture pixels (from hfov_deg and capture_width) times the baseline."""
    return (camera.capture_width / 2) / math.tan(math.radians(camera.hfov_deg) / 2) * camera.stereo_baseline


def stereo_min_range(camera: CameraConfig) -> float:
    """The nearest measurable depth (metres): f * B / max_disparity."""
    return stereo_focal_baseline(camera) / camera.max_disparity


def stereo_sigma(z, camera: CameraConfig):
    """The model's depth standard deviation at depth z (metres): z^2 * disparity_sigma / (f * B)."""
    return np.asarray(z, dtype=np.float64) ** 2 * camera.disparity_sigma / stereo_focal_baseline(camera)


def _log1m(p: float) -> float:
    """log(1 - p) for geometric gaps; 0 switches salt-and-pepper off, -inf (p = 1) replaces every pixel."""
    return math.log1p(-p) if p < 1.0 else -math.inf


class NoiseModel:
    """Applies the noise stages for N drones, each with its own seeded SplitMix64 streams."""

    def __init__(self, cfg: NoiseConfig, num: int, seeds: list, camera: CameraConfig | None = None):
        """`camera`: the stereo camera's parameters, needed by `cfg.model = "stereo"` only."""
        if (cfg.model == "stereo" or cfg.stereo_fraction > 0) and (camera is None or camera.stereo_baseline <= 0):
            raise ValueError('noise.model = "stereo" (or a stereo_fraction) needs the stereo camera: '
                             "NoiseModel(..., camera=cfg.camera) with camera.stereo_baseline > 0")
        self.cfg = cfg
        self.camera = camera
        self.num = num
        self.table = normal_quantile_table()
        self.states = np.stack([seed_state(s) for s in seeds]) if num else np.zeros((0, 1), np.uint64)
        self.randomized = cfg.level_range != (1.0, 1.0) or len(cfg.blur_kernels) > 0 or cfg.stereo_fraction > 0
        self.stereo = np.full(num, cfg.model == "stereo")  # this episode's sensor model per drone
        self.level = np.ones(num, np.float32)  # this episode's noise level per drone (1 without randomisation)
        self.blur_k = np.full(num, cfg.motion_blur_kernel if cfg.motion_blur else 1, np.int64)
        self._sp_log1m = np.zeros(num)
        self._g_sigma = np.zeros(num, np.float32)
        self._inv_log1m = np.zeros(num)
        self._d_sigma = np.zeros(num, np.float32)
        self._level_rngs = [self._level_rng(st) for st in self.states]
        if self.randomized:
            self.new_episode(np.arange(num))  # draws each drone's first level, then sets its stages from it
        else:
            self._set_levels(np.arange(num))

    @staticmethod
    def _level_rng(state: np.ndarray) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(int(state[0]), spawn_key=(1,)))

    def reseed(self, index: int, seed) -> None:
        self.states[index] = seed_state(seed)
        self._level_rngs[index] = self._level_rng(self.states[index])

    def new_episode(self, index) -> None:
        """Draw the noise level and blur length of drones `index` for their next episode (randomisation only)."""
        if not self.randomized:
            return
        c = self.cfg
        for i in np.atleast_1d(index):
            rng = self._level_rngs[i]
            self.level[i] = rng.uniform(*c.level_range)
            if c.blur_kernels and c.motion_blur:  # a stage switched off stays off
                self.blur_k[i] = c.blur_kernels[int(rng.integers(len(c.blur_kernels)))]
            if c.stereo_fraction > 0:
                self.stereo[i] = rng.random() < c.stereo_fraction
        self._set_levels(np.atleast_1d(index))

    def _set_levels(self, index: np.ndarray) -> None:
        c = self.cfg
        for i in index:
            self._sp_log1m[i] = _log1m(min(c.salt_pepper_p * self.level[i], 1.0)) if c.salt_pepper else 0.0
            self._g_sigma[i] = c.gaussian_sigma * self.level[i]
            if c.model == "stereo" or c.stereo_fraction > 0:
                self._inv_log1m[i] = _log1m(min(c.invalid_fraction * self.level[i], 1.0))
                self._d_sigma[i] = self.camera.disparity_sigma * self.level[i]

    def apply_depth(self, depth_m: np.ndarray, max_range: float, clean_u8: np.ndarray, noisy_u8: np.ndarray,
                    index: np.ndarray | None = None, noisy_m: np.ndarray | None = None) -> None:
        """depth_m (N, H, W) float32 metres -> clean_u8 and noisy_u8 (N, H, W), in place, for drones `index`.

        Stereo model only: `noisy_m` (N, H, W) float32, if given, receives the sensor's depth in metres as a real
        camera reports it (0: no data); noisy_u8 is its encoding by the sensor rule (observation.sensor_depth)."""
        c = self.cfg
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        if c.stereo_fraction > 0:  # sensor-model randomisation: each drone's episode has drawn its model
            stereo = self.stereo[index]
            self._apply_stereo(depth_m, max_range, clean_u8, noisy_u8, index[stereo], noisy_m)
            self._apply_paper(depth_m, max_range, clean_u8, noisy_u8, index[~stereo])
        elif c.model == "stereo":
            self._apply_stereo(depth_m, max_range, clean_u8, noisy_u8, index, noisy_m)
        else:
            self._apply_paper(depth_m, max_range, clean_u8, noisy_u8, index)

    def _apply_stereo(self, depth_m, max_range, clean_u8, noisy_u8, index, noisy_m) -> None:
        c, cam = self.cfg, self.camera
        fb = stereo_focal_baseline(cam)
        if noisy_m is None:
            noisy_m = np.empty(depth_m.shape, np.float32)
        stereo_noise_kernel(depth_m, depth_scale(max_range), index, self.states, self.table, np.float32(fb),
                            np.float32(depth_m.shape[2] / cam.capture_width), np.float32(fb / cam.max_disparity),
                            np.float32(max_range), self._d_sigma, np.float32(cam.disparity_step),
                            self._inv_log1m, np.float32(c.occlusion_threshold if c.occlusion else -1.0),
                            clean_u8, noisy_u8, noisy_m)

    def _apply_paper(self, depth_m, max_range, clean_u8, noisy_u8, index) -> None:
        c = self.cfg
        depth_noise_kernel(depth_m, depth_scale(max_range), index, self.states, self.table, self._sp_log1m,
                           c.gaussian and c.gaussian_sigma > 0, np.float32(c.gaussian_mean), self._g_sigma,
                           self.blur_k, clean_u8, noisy_u8)

    def apply_state(self, clean_state: np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """Clean normalised states of drones `index` (len(index), D) -> noisy copies: + clip(N(0, sigma), +-state_clip),
        then clipped to [-1, 1]."""
        c = self.cfg
        if not c.state or c.state_sigma == 0:
            return clean_state.copy()
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        z = np.empty(clean_state.shape, dtype=np.float32)
        standard_normal_kernel(self.states, index, self.table, z)
        sigma = np.float32(c.state_sigma) * self.level[index, None]  # float32 already: no per-step cast
        noise = np.clip(sigma * z, -c.state_clip, c.state_clip)
        return np.clip(clean_state + noise, -1.0, 1.0).astype(np.float32)
