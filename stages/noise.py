"""Measurement noise at a given SNR (SPEC section 8).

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
