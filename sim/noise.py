"""Random processes the simulator draws its errors and vibrations from."""
from __future__ import annotations

import numpy as np


def gauss_markov(rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float, axes: int = 3) -> np.ndarray:
    """First-order Gauss-Markov process: stationary ``sigma``, correlation time ``tau``."""
    phi = np.exp(-dt / tau)
    drive = rng.standard_normal((n, axes)) * sigma * np.sqrt(1 - phi**2)
    drive[0] = rng.standard_normal(axes) * sigma
    # x_k = phi x_{k-1} + e_k, as exponentially weighted cumulative sums over blocks
    out = np.empty_like(drive)
    state = np.zeros(axes)
    block = 4096
    powers = phi ** np.arange(block)
    for start in range(0, n, block):
        e = drive[start : start + block]
        weights = powers[: len(e)]
        out[start : start + len(e)] = np.cumsum(e / weights[:, None], axis=0) * weights[:, None] + state * (phi * weights)[:, None]
        state = out[start + len(e) - 1]
    return out


def band_noise(rng: np.random.Generator, n: int, rate_hz: float, band_hz: tuple[float, float], axes: int = 3) -> np.ndarray:
    """Unit-rms noise confined to a frequency band (shaped in the frequency domain)."""
    white = rng.standard_normal((axes, n))
    spectrum = np.fft.rfft(white, axis=1)
    freq = np.fft.rfftfreq(n, 1.0 / rate_hz)
    spectrum[:, (freq < band_hz[0]) | (freq > band_hz[1])] = 0.0
    shaped = np.fft.irfft(spectrum, n=n, axis=1).T
    return shaped / max(float(shaped.std()), 1e-12)
