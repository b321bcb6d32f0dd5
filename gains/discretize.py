"""Exact zero-order-hold discretization of a controller for a control rate (scipy's expm).

Why exact and not a fixed-step integrator: with the paper's observer gain (40), A - LC has an
eigenvalue near -1.75e4 1/s. RK4 is stable only for |lambda h| < 2.785, i.e. h < 0.16 ms, so
at the 1 ms step the paper reports (Section 5.6) an RK4 observer diverges; the exact update
e^{(A - LC) h} maps that mode to e^{-17.5} and is stable at any rate. See
tests/test_discretize.py for the demonstration.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from firmware_py.realization import Discrete, Realization, discretize as _discretize, realize


def discretize(real: Realization, rate_hz: float) -> Discrete:
    """The firmware's (Phi, Gamma_y, Gamma_s, ...) for `rate_hz`, by one expm of the augmented matrix.

    :raises ValueError: if rate_hz is not a positive finite number
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number of hertz, got {rate_hz!r}")
    return _discretize(real, 1.0 / rate_hz, scipy.linalg.expm)


def rk4_observer_growth(A_obs: np.ndarray, h: float) -> float:
    """Spectral radius of one RK4 step of x' = A_obs x with step h (> 1 means it diverges)."""
    n = A_obs.shape[0]
    Z = A_obs * h
    I = np.eye(n)
    R = I + Z + Z @ Z / 2 + Z @ Z @ Z / 6 + Z @ Z @ Z @ Z / 24
    return float(np.max(np.abs(np.linalg.eigvals(R))))


__all__ = ["discretize", "realize", "rk4_observer_growth"]
