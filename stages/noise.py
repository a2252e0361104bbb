"""Measurement noise: added at a given SNR (SPEC section 8), and read off a sequence.

SNR (dB) of a channel = 20 log10(rms(signal) / rms(noise)), rms over the whole sequence.
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.names import NOISE_KINDS


def noise_std(signal: np.ndarray, snr_db: float) -> float:
    """sigma = rms(signal) 10^(-SNR/20)."""
    return float(np.sqrt(np.mean(np.square(signal))) * 10 ** (-snr_db / 20))


def add_noise(signal: np.ndarray, snr_db: float, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Signal plus independent noise of the given kind scaled to the SNR.

    Parameters
    ----------
    kind : {"none", "gaussian", "poisson"}
        Gaussian: N(0, sigma^2). Poisson: sigma (P - 1) with P ~ Poisson(1): zero mean,
        variance sigma^2, skewed and discrete.
    rng : numpy.random.Generator
    """
    signal = np.asarray(signal, dtype=np.float64)
    if kind == "none":
        return signal.copy()
    sigma = noise_std(signal, snr_db)
    if kind == "gaussian":
        return signal + sigma * rng.standard_normal(signal.shape)
    if kind == "poisson":
        return signal + sigma * (rng.poisson(1.0, signal.shape) - 1.0)
    raise ValueError(f"noise kind must be one of {NOISE_KINDS}, got {kind!r}")


def image_noise(magnitude: np.ndarray, away: np.ndarray) -> float:
    """Noise std of one frame: the median absolute difference of consecutive frames over ``away``
    (H, W) bool (pixels far from the wall, background and pool), over 0.6745 sqrt 2."""
    diff = np.abs(np.diff(np.asarray(magnitude, np.float64), axis=0))[:, away]
    return float(np.median(diff)) / 0.6745 / np.sqrt(2.0) if diff.size else 0.0
