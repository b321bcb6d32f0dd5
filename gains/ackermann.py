"""Ackermann's formula for single-input pole placement (Section 5.5's linear controller)."""
from __future__ import annotations

import numpy as np


def ackermann(A: np.ndarray, B: np.ndarray, poles: list[complex]) -> np.ndarray:
    """K (1 x n) with eig(A - B K) = poles, for a controllable single-input pair (A, B).

    :raises ValueError: if B is not a single column, the poles are not n or not closed under
        conjugation, or (A, B) is not controllable
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    n = A.shape[0]
    if B.shape[1] != 1:
        raise ValueError("ackermann: B must have one column (single input)")
    if len(poles) != n:
        raise ValueError(f"ackermann: need {n} poles, got {len(poles)}")
    coeffs = np.poly(poles)
    if np.max(np.abs(coeffs.imag)) > 1e-9 * max(1.0, np.max(np.abs(coeffs))):
        raise ValueError("ackermann: complex poles must come in conjugate pairs")
    coeffs = coeffs.real
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    if np.linalg.matrix_rank(ctrb) < n:
        raise ValueError("ackermann: (A, B) is not controllable")
    phiA = sum(c * np.linalg.matrix_power(A, n - i) for i, c in enumerate(coeffs))
    e_n = np.zeros((1, n))
    e_n[0, -1] = 1.0
    return e_n @ np.linalg.solve(ctrb, phiA)
