"""Partial observability: depth-image and self-state noise, seeded, each stage switchable.

Depth noise works on the uint8 encoding's 0..255 scale in floating point, in the paper's order:
1. salt-and-pepper: a pixel becomes 0 (far) or 255 (near) with probability p (half each);
2. Gaussian: N(mean, sigma) added in float and clipped to 0..255 (not the official code's uint8 wrap-around);
3. motion blur: a horizontal box of k pixels (borders reflected as cv2.blur does);
then rounded to uint8. The clean encoding is produced alongside: it is the privileged copy.

Random numbers are the main cost, so each pixel draws one 32-bit word from the drone's own xoshiro256** stream
(generated inside the kernel, in parallel over drones; seeded from numpy's SeedSequence):
the high 16 bits decide salt-and-pepper (p resolved to 1/65536), the low 16 bits index a table of the normal
distribution's quantiles at (k + 0.5)/65536 (exact inverse-CDF sampling at 16-bit resolution; the tails are cut at
+-4.2 sigma, which changes the variance by < 0.01 %).
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist

import numba as nb
import numpy as np

from dprl_flight.config import NoiseConfig


@functools.lru_cache(maxsize=1)
def normal_quantile_table() -> np.ndarray:
    """(65536,) float32 standard-normal quantiles at the midpoints of 65536 equal-probability bins."""
    inv = NormalDist().inv_cdf
    return np.array([inv((k + 0.5) / 65536.0) for k in range(65536)], dtype=np.float32)


@nb.njit(cache=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@nb.njit(cache=True, inline="always")
def _pixel(d, scale, w, table, sp_threshold, half, g_on, g_mean, g_sigma):
    """One pixel: clean encoding and the noisy value (before blur), from one 32-bit random word."""
    e = np.float32(255.0) - min(max(d, np.float32(0.0)) * scale, np.float32(255.0))
    clean = np.uint8(np.int32(e + np.float32(0.5)))  # e >= 0: truncation is round-half-up
    hi = np.int64(w >> np.uint64(16))
    if hi < sp_threshold:
        e = np.float32(0.0) if hi < half else np.float32(255.0)
    if g_on:
        e += g_mean + g_sigma * table[np.int64(w & np.uint64(0xFFFF))]
        e = min(max(e, np.float32(0.0)), np.float32(255.0))
    return clean, e


@nb.njit(cache=True, inline="always")
def _xoshiro_next(st, lane):
    """xoshiro256** step on lane `lane` of st (LANES, 4); independent lanes let the CPU overlap the chains."""
    s0, s1, s2, s3 = st[lane, 0], st[lane, 1], st[lane, 2], st[lane, 3]
    word = _rotl(s1 * np.uint64(5), 7) * np.uint64(9)
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    st[lane, 0], st[lane, 1], st[lane, 2], st[lane, 3] = s0, s1, s2, _rotl(s3, 45)
    return word


@nb.njit(cache=True, fastmath=True, nogil=True)
def _noise_one(depth_m, max_range, state, table, sp_threshold, g_on, g_mean, g_sigma, blur_k, clean_u8, noisy_u8, tmp):
    height, width = depth_m.shape
    npix = height * width
    flat = depth_m.reshape(npix)
    clean_flat = clean_u8.reshape(npix)
    half = sp_threshold // 2
    scale = np.float32(255.0) / max_range
    lanes = state.shape[0]
    for p0 in range(0, npix, 2 * lanes):
        for lane in range(lanes):
            word = _xoshiro_next(state, lane)  # each 64-bit output serves two pixels
            p = p0 + 2 * lane
            if p < npix:
                c, e = _pixel(flat[p], scale, word & np.uint64(0xFFFFFFFF), table, sp_threshold, half, g_on, g_mean, g_sigma)
                clean_flat[p] = c
                tmp[p] = e
            if p + 1 < npix:
                c, e = _pixel(flat[p + 1], scale, word >> np.uint64(32), table, sp_threshold, half, g_on, g_mean, g_sigma)
                clean_flat[p + 1] = c
                tmp[p + 1] = e
    r = blur_k // 2
    inv_k = np.float32(1.0 / blur_k)
    for i in range(height):
        row = tmp[i * width: (i + 1) * width]
        out = noisy_u8[i]
        if r == 0:
            for j in range(width):
                out[j] = np.uint8(np.int32(row[j] + np.float32(0.5)))
            continue
        for j in range(r, width - r):
            acc = np.float32(0.0)
            for q in range(-r, r + 1):
                acc += row[j + q]
            out[j] = np.uint8(np.int32(acc * inv_k + np.float32(0.5)))
        for e_idx in range(2 * r):
            j = e_idx if e_idx < r else width - 2 * r + e_idx  # the r border pixels at each end
            if j < 0 or j >= width or (e_idx >= r and j < r):
                continue
            acc = np.float32(0.0)
            for q in range(j - r, j + r + 1):
                # BORDER_REFLECT_101 (cv2.blur's default): -1 -> 1, W -> W-2
                qq = -q if q < 0 else (2 * (width - 1) - q if q >= width else q)
                acc += row[qq]
            out[j] = np.uint8(np.int32(acc * inv_k + np.float32(0.5)))


@nb.njit(cache=True, parallel=True)
def depth_noise_kernel(depth_m, max_range, index, states, table, sp_threshold, g_on, g_mean, g_sigma, blur_k, clean_u8,
                       noisy_u8):
    """For drones `index`: depth_m (N, H, W) metres, states (N, LANES, 4) uint64 xoshiro256** -> clean_u8, noisy_u8."""
    for m in nb.prange(index.shape[0]):
        n = index[m]
        tmp = np.empty(depth_m.shape[1] * depth_m.shape[2], dtype=np.float32)
        _noise_one(depth_m[n], max_range, states[n], table, sp_threshold, g_on, g_mean, g_sigma, blur_k,
                   clean_u8[n], noisy_u8[n], tmp)


@nb.njit(cache=True)
def standard_normal_kernel(states, index, table, out):
    """out (len(index), D) <- standard normals from the streams of drones `index` (16-bit inverse-CDF table)."""
    for m in range(index.shape[0]):
        n = index[m]
        for d in range(out.shape[1]):
            out[m, d] = table[np.int64(_xoshiro_next(states[n], 0) >> np.uint64(48))]


LANES = 4  # independent xoshiro256** streams per drone


def seed_state(seed) -> np.ndarray:
    """A (LANES, 4) uint64 xoshiro256** state from any SeedSequence-compatible seed (no lane all zero)."""
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    state = seq.generate_state(4 * LANES, np.uint64).reshape(LANES, 4)
    state[~state.any(axis=1), 0] = 1
    return state


class NoiseModel:
    """Applies the noise stages for N drones, each with its own seeded xoshiro256** streams."""

    def __init__(self, cfg: NoiseConfig, num: int, seeds: list):
        self.cfg = cfg
        self.num = num
        self.table = normal_quantile_table()
        self.states = np.stack([seed_state(s) for s in seeds]) if num else np.zeros((0, LANES, 4), np.uint64)
        self.sp_threshold = int(round(cfg.salt_pepper_p * 65536)) if cfg.salt_pepper else 0

    def reseed(self, index: int, seed) -> None:
        self.states[index] = seed_state(seed)

    def apply_depth(self, depth_m: np.ndarray, max_range: float, clean_u8: np.ndarray, noisy_u8: np.ndarray,
                    index: np.ndarray | None = None) -> None:
        """depth_m (N, H, W) float32 metres -> clean_u8 and noisy_u8 (N, H, W), in place, for drones `index`."""
        c = self.cfg
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        depth_noise_kernel(depth_m, np.float32(max_range), index, self.states, self.table, self.sp_threshold,
                           c.gaussian and c.gaussian_sigma > 0, np.float32(c.gaussian_mean), np.float32(c.gaussian_sigma),
                           c.motion_blur_kernel if c.motion_blur else 1, clean_u8, noisy_u8)

    def apply_state(self, clean_state: np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """Clean normalised states of drones `index` (len(index), D) -> noisy copies: + clip(N(0, sigma), +-state_clip),
        then clipped to [-1, 1]."""
        c = self.cfg
        if not c.state or c.state_sigma == 0:
            return clean_state.copy()
        index = np.arange(self.num) if index is None else np.ascontiguousarray(index, dtype=np.int64)
        z = np.empty(clean_state.shape, dtype=np.float32)
        standard_normal_kernel(self.states, index, self.table, z)
        noise = np.clip(c.state_sigma * z, -c.state_clip, c.state_clip)
        return np.clip(clean_state + noise, -1.0, 1.0).astype(np.float32)
