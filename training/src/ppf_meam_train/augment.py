"""Photometric darkening and geometric augmentation of 8-bit gray training images.

Darkening imitates a darker exposure of a well-lit 8-bit image, treating ``gray / 255`` as
linear intensity:

1. exposure: multiply by a factor drawn log-uniformly from ``exposure``;
2. uneven illumination: multiply by a linear ramp across the image in a random direction
   (``1 - g`` at one side to ``1 + g`` at the other, ``g`` uniform in ``[0, gradient]``);
3. sensor noise as in Brooks et al., "Unprocessing Images for Learned Raw Denoising" (CVPR 2019):
   shot-noise variance factor ``s`` log-uniform in ``shot_noise``, read-noise variance
   ``r = exp(2.18 log s + 1.20 + N(0, 0.26))``, and ``y = x + N(0, sqrt(s x + r))``;
4. 8-bit quantisation: ``round(255 y)`` clipped to [0, 255].

Every function takes a ``numpy.random.Generator`` and has no other state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DarkenConfig", "darken", "random_crop", "random_flip"]


@dataclass(frozen=True)
class DarkenConfig:
    """Ranges of the darkening augmentation (see the module docstring).

    exposure:
        Range of the exposure factor (log-uniform); 1 keeps the brightness.
    gradient:
        Largest relative illumination change from the image centre to a side (0 = none).
    shot_noise:
        Range of the Brooks et al. shot-noise variance factor (log-uniform), intensities in [0, 1].
    """

    exposure: tuple[float, float] = (1.0 / 40.0, 1.0)
    gradient: float = 0.5
    shot_noise: tuple[float, float] = (1e-4, 1.2e-2)

    def __post_init__(self) -> None:
        lo, hi = self.exposure
        if not (0 < lo <= hi < float("inf")):
            raise ValueError(f"`exposure` must be 0 < low <= high, finite, got {self.exposure}")
        if not (0 <= self.gradient < 1):
            raise ValueError(f"`gradient` must be in [0, 1), got {self.gradient}")
        s0, s1 = self.shot_noise
        if not (0 < s0 <= s1 < float("inf")):
            raise ValueError(f"`shot_noise` must be 0 < low <= high, got {self.shot_noise}")


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def darken(gray: np.ndarray, rng: np.random.Generator, config: DarkenConfig = DarkenConfig()) -> np.ndarray:
    """A darker, noisy 8-bit exposure of ``gray`` (2-D uint8); returns uint8 of the same shape."""
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"`gray` must be a 2-D uint8 image, got {gray.shape} {gray.dtype}")
    h, w = gray.shape
    x = gray.astype(np.float32) * np.float32(_log_uniform(rng, *config.exposure) / 255.0)
    g = rng.uniform(0.0, config.gradient)
    if g > 0:
        theta = rng.uniform(0.0, 2.0 * np.pi)
        u = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / max(w, h) * 2
        v = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / max(w, h) * 2
        ramp = 1.0 + g * (np.cos(theta) * u[None, :] + np.sin(theta) * v[:, None])
        x *= ramp.astype(np.float32)
    shot = _log_uniform(rng, *config.shot_noise)
    read = float(np.exp(2.18 * np.log(shot) + 1.20 + rng.normal(0.0, 0.26)))
    std = np.sqrt(np.maximum(x, 0.0) * np.float32(shot) + np.float32(read))
    y = x + std * rng.standard_normal((h, w), dtype=np.float32)
    return np.clip(np.rint(y * 255.0), 0, 255).astype(np.uint8)


def random_crop(images: tuple[np.ndarray, ...], size: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """The same random ``size x size`` window of every 2-D image (all of one shape); images
    smaller than ``size`` are first padded by edge replication."""
    h, w = images[0].shape
    ph, pw = max(0, size - h), max(0, size - w)
    if ph or pw:
        images = tuple(np.pad(im, ((0, ph), (0, pw)), mode="edge") for im in images)
        h, w = images[0].shape
    y = int(rng.integers(0, h - size + 1))
    x = int(rng.integers(0, w - size + 1))
    return tuple(im[y : y + size, x : x + size] for im in images)


def random_flip(images: tuple[np.ndarray, ...], rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """The same random horizontal and vertical flips of every image (each with probability 1/2)."""
    if rng.random() < 0.5:
        images = tuple(im[:, ::-1] for im in images)
    if rng.random() < 0.5:
        images = tuple(im[::-1, :] for im in images)
    return tuple(np.ascontiguousarray(im) for im in images)
