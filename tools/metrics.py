"""Performance figures of a run, computed the same way from an offline study or a HIL log.

Footnote 3 of the paper: ||e||^2 = e^T e and ||e|| = (e^T e)^(1/2). Integrals are the
trapezoidal rule over the samples given (at the control rate).
"""
from __future__ import annotations

import numpy as np


def _trapz(f: np.ndarray, t: np.ndarray) -> float:
    return float(np.trapezoid(f, t)) if hasattr(np, "trapezoid") else float(np.trapz(f, t))


def error_integrals(t_s: np.ndarray, err: np.ndarray) -> dict[str, float]:
    """ISE, IAE, ITAE, ITSE of an error signal err (N, n) sampled at t_s (N,) seconds."""
    sq = np.einsum("ij,ij->i", err, err)
    ab = np.sqrt(sq)
    return {"ISE": _trapz(sq, t_s), "IAE": _trapz(ab, t_s), "ITAE": _trapz(t_s * ab, t_s),
            "ITSE": _trapz(t_s * sq, t_s)}


def energy(t_s: np.ndarray, u_v: np.ndarray) -> float:
    """E_T of (43), V^2 s: the integral of u^T u. `u_v` is the voltage held on each period, so
    the integral is the exact sum of u_k^2 h for a zero-order hold."""
    u = np.asarray(u_v, float).reshape(len(t_s), -1)
    h = np.diff(t_s)
    return float(np.sum(np.einsum("ij,ij->i", u[:-1], u[:-1]) * h))


def chattering(t_s: np.ndarray, u_v: np.ndarray) -> float:
    """Total variation of u per second, V/s: sum |u_(k+1) - u_k| over the run, divided by its length."""
    u = np.asarray(u_v, float).reshape(len(t_s), -1)
    span = float(t_s[-1] - t_s[0])
    return float(np.sum(np.abs(np.diff(u, axis=0))) / span) if span > 0 else 0.0


def sigma_reach_time(t_s: np.ndarray, sigma: np.ndarray, width: np.ndarray | float | None = None) -> float | None:
    """First time the sliding variable reaches zero: it changes sign, or |sigma| <= width
    (the one-step decrement rho h: within it a sampled sliding mode is reached). For a vector
    sigma (the SMO's two surfaces) the time the last component gets there. None if never."""
    s = np.asarray(sigma, float).reshape(len(t_s), -1)
    if s.shape[1] == 0:
        return None
    w = np.zeros(s.shape[1]) if width is None else np.broadcast_to(np.asarray(width, float), (s.shape[1],))
    times = []
    for j in range(s.shape[1]):
        c = s[:, j]
        hit = np.abs(c) <= w[j]
        hit[1:] |= (np.sign(c[1:]) != np.sign(c[:-1])) | (c[1:] == 0.0)
        if not hit.any():
            return None
        times.append(float(t_s[int(np.argmax(hit))]))
    return max(times)


def control_metrics(t_s: np.ndarray, x: np.ndarray, xhat: np.ndarray, u_v: np.ndarray,
                    sigma: np.ndarray | None = None, width=None, x_ref: np.ndarray | None = None) -> dict:
    """The study's per-method figures: estimation-error integrals (Table 3), regulation-error
    integrals, energy, chattering and sigma's reaching time."""
    e = np.asarray(x) - np.asarray(xhat)
    reg = np.asarray(x) - (0.0 if x_ref is None else np.asarray(x_ref))
    out = error_integrals(t_s, e)
    out["regulation"] = error_integrals(t_s, reg)
    out["energy"] = energy(t_s, u_v)
    out["chattering"] = chattering(t_s, u_v)
    out["sigma_reach_s"] = sigma_reach_time(t_s, sigma, width) if sigma is not None else None
    out["u_max_abs_v"] = float(np.max(np.abs(u_v)))
    out["x_final_norm"] = float(np.linalg.norm(reg[-1]))
    return out
