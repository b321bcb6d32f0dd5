"""The comparison methods of Section 5, designed here from stated choices rather than copied.

* Luenberger observer of 5.2 (also 5.5): L by pole placement on the dual pair (A^T, C^T)
  (scipy.signal.place_poles, robust 'YT' method). The eigenvalues printed under (31),
  {-68.8403, -1.5338 +- 1.6184j, -2.9838 +- 0.1920j}, are NOT those of A - L31 C for Table 1's A
  (those are {-59.63, -0.53, -3.21, -2.42 +- 0.86j}). Placing them exactly moves the electrical
  pole -59.63 to -68.84, which needs |L| ~ 2e4 (i_a is seen only through A21 = -2.9e-3 1/s) and
  multiplies xi_y of (28) accordingly: in the offline study both observer-based baselines then
  diverge. Default OBS_POLES: the four slow printed eigenvalues plus the electrical pole left
  where it is (as L31 does); |L| = 4.7, comparable to L31's 3.7. EIGS_31 stays available.
* Pole placement of 5.5: K by Ackermann's formula (gains.ackermann) for the poles
  {-149.18, -3.86, -0.87, -0.63 +- 0.43j}, cross-checked against place_poles.
* LQR of 5.3: K = R^-1 B^T P from the continuous Riccati equation (scipy). The weights (38) are
  missing from the paper; LQR_Q_DIAG, LQR_R are a least-squares fit on log(diag Q), R = 1, to the
  printed gain (39), rounded. A diagonal Q cannot reproduce (39) exactly: we get
  K = [1.086, 1.481, 0.496, 0.827, 0.658] against (39) [1.066, 1.486, 0.963, 0.439, 0.713].
* SMO of 5.3, Sanchez et al. form (35)-(36) in the basis x_bar = Gamma x, Gamma = [N_C^T; C]:
  L1 places the eigenvalues of the reduced error dynamics A_bar11 - L1 A_bar21 (dual placement
  on (A_bar11^T, A_bar21^T)). N_C = [-e2, e4, e5] (gains.paper.smo_null_space_basis, the
  orientation in which the published L1 is stable); with a designed L1 either orientation can
  be made stable, the choice is kept for comparability. Default poles: those of the published
  (37) in that basis, {-1.497, -3.454, -59.62}; R_s = diag(1.3, 1.21) of (37).
* SF-SMC of 5.2, (32)-(34): the sliding surface sigma = K_smc x by the Ackermann-Utkin formula
  K_smc = e_n^T ctrb^-1 p1(A), p1 of degree n - 1 with the desired sliding-mode poles, scaled so
  that K_smc B = -57.2 (the value of the printed (33); the sign makes -eta psi a reaching law,
  see firmware_py.realization._sfsmc). Default sliding poles: those of (33) on Table 1's model,
  {-0.5346 +- 1.3634j, -0.4213, -0.1059}. eta = 7 V, tau = 0.01 s of (34).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal

from gains.ackermann import ackermann
from gains.gainfile import build_gain_file
from gains.paper import POLES_55, R_S, smo_null_space_basis
from plant_sim.model import PAPER_MODEL, LinearModel

EIGS_31 = [-68.8403, -1.5338 + 1.6184j, -1.5338 - 1.6184j, -2.9838 + 0.1920j, -2.9838 - 0.1920j]
"""observer eigenvalues printed under (31), 1/s"""
OBS_POLES = [float(np.linalg.eigvals(PAPER_MODEL.A).real.min()), -1.5338 + 1.6184j, -1.5338 - 1.6184j,
             -2.9838 + 0.1920j, -2.9838 - 0.1920j]
"""default Luenberger eigenvalues, 1/s: (31)'s slow four and the open-loop electrical pole -59.63"""
LQR_Q_DIAG = (2.08, 0.44, 1.17, 0.0, 2.05)
"""state weights (m^-2, (m/s)^-2, m^-2, (m/s)^-2, A^-2): fitted to (39), see the module docstring"""
LQR_R = 1.0
"""input weight, V^-2"""
SMO_POLES = [-1.497, -3.454, -59.62]
"""reduced SMO error eigenvalues, 1/s (those of (37) in the N_C = [-e2, e4, e5] basis)"""
SLIDING_POLES = [-0.5346 + 1.3634j, -0.5346 - 1.3634j, -0.4213, -0.1059]
"""SF-SMC sliding-mode eigenvalues, 1/s (those of (33) on Table 1's model)"""
K_SMC_B = -57.2
"""K_smc B of the printed (33): fixes the scale and sign of the sliding surface"""
SMC_ETA_V = 7.0
SMC_TAU_S = 0.01


def place(A: np.ndarray, B: np.ndarray, poles) -> np.ndarray:
    """K with eig(A - B K) = poles (scipy.signal.place_poles, 'YT').

    :raises ValueError: if the poles cannot be placed (uncontrollable pair, bad multiplicity)
    """
    res = scipy.signal.place_poles(np.asarray(A, float), np.asarray(B, float), np.asarray(poles), method="YT")
    return np.asarray(res.gain_matrix, float)


def luenberger(model: LinearModel = PAPER_MODEL, poles=OBS_POLES) -> np.ndarray:
    """L (n x p) with eig(A - L C) = poles, by placement on the dual (A^T, C^T)."""
    return place(model.A.T, model.C.T, poles).T


def pole_placement_K(model: LinearModel = PAPER_MODEL, poles=POLES_55) -> np.ndarray:
    """K of 5.5 by Ackermann's formula (single input)."""
    return ackermann(model.A, model.B, list(poles))


def lqr(model: LinearModel = PAPER_MODEL, q_diag=LQR_Q_DIAG, r: float = LQR_R) -> np.ndarray:
    """K = R^-1 B^T P, P the stabilising solution of A^T P + P A - P B R^-1 B^T P + Q = 0."""
    Q = np.diag(np.asarray(q_diag, float))
    R = np.array([[float(r)]])
    P = scipy.linalg.solve_continuous_are(model.A, model.B, Q, R)
    return np.linalg.solve(R, model.B.T @ P)


def smo_basis(model: LinearModel, N_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Gamma, A_bar) of Section 2: Gamma = [N_C^T; C], A_bar = Gamma A Gamma^-1."""
    G = np.vstack([N_C.T, model.C])
    return G, G @ model.A @ np.linalg.inv(G)


def smo_L1(model: LinearModel = PAPER_MODEL, poles=SMO_POLES, N_C: np.ndarray | None = None) -> np.ndarray:
    """L1 ((n-p) x p) with eig(A_bar11 - L1 A_bar21) = poles, (35)-(36)."""
    N_C = smo_null_space_basis() if N_C is None else N_C
    n, p = model.A.shape[0], model.C.shape[0]
    _, Ab = smo_basis(model, N_C)
    return place(Ab[: n - p, : n - p].T, Ab[n - p:, : n - p].T, poles).T


def sliding_surface(model: LinearModel = PAPER_MODEL, poles=SLIDING_POLES, KB: float = K_SMC_B) -> np.ndarray:
    """K_smc (1 x n) whose sliding mode has eigenvalues `poles` (+ 0), scaled to K_smc B = KB."""
    A, B = model.A, model.B
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    coeffs = np.real(np.poly(poles))
    p1A = sum(c * np.linalg.matrix_power(A, len(coeffs) - 1 - i) for i, c in enumerate(coeffs))
    e_n = np.zeros((1, n))
    e_n[0, -1] = 1.0
    k = e_n @ np.linalg.solve(ctrb, np.eye(n)) @ p1A
    return k * (KB / float((k @ B)[0, 0]))


def _poles_choice(field: str, poles, why: str) -> dict:
    return {"field": field, "value": {"real": [float(np.real(p)) for p in poles],
                                      "imag": [float(np.imag(p)) for p in poles]}, "why": why}


def design(method: str, rate_hz: float, model: LinearModel = PAPER_MODEL, **kw) -> dict:
    """A baseline's gain-file document at rate_hz. kw overrides the default poles/weights.

    :raises ValueError: if the method is not a baseline
    """
    obs_poles = kw.get("obs_poles", OBS_POLES)
    if method == "pole-placement":
        ctrl = kw.get("ctrl_poles", POLES_55)
        K = pole_placement_K(model, ctrl)
        L = luenberger(model, obs_poles)
        return build_gain_file("pole-placement", model, {"K": K, "L": L}, rate_hz, choices=[
            _poles_choice("continuous.K", ctrl, "5.5: Ackermann's formula for the printed poles"),
            _poles_choice("continuous.L", obs_poles, "5.2: dual pole placement; the slow four eigenvalues printed "
                          "under (31), the electrical pole -59.63 left in place (placing -68.84 needs |L| ~ 2e4)")],
            inputs={"method": method, "ctrl_poles": [str(p) for p in ctrl], "obs_poles": [str(p) for p in obs_poles],
                    "rate_hz": rate_hz}, solver="scipy", description="Method 4 designed: Ackermann + Luenberger")
    if method == "lqr-smo":
        q, r = kw.get("q_diag", LQR_Q_DIAG), kw.get("r", LQR_R)
        K = lqr(model, q, r)
        N_C = smo_null_space_basis()
        sp = kw.get("smo_poles", SMO_POLES)
        L1 = smo_L1(model, sp, N_C)
        return build_gain_file("lqr-smo", model, {"K": K, "L1": L1, "R_s": R_S, "N_C": N_C}, rate_hz, choices=[
            {"field": "continuous.K", "value": {"Q_diag": list(q), "R": r},
             "why": "(38) missing: diagonal weights fitted to (39) by least squares on log diag(Q), R = 1"},
            _poles_choice("continuous.L1", sp, "reduced SMO error eig(A_bar11 - L1 A_bar21), those of (37)"),
            {"field": "continuous.N_C", "value": "[-e2, e4, e5]", "why": "orientation of 5.3 (see gains.paper)"},
            {"field": "continuous.R_s", "value": "diag(1.3, 1.21)", "why": "(37) as printed"}],
            inputs={"method": method, "q": list(q), "r": r, "smo_poles": [str(p) for p in sp], "rate_hz": rate_hz},
            solver="scipy", description="Method 2 designed: LQR (Riccati) + SMO (35)-(36)")
    if method == "sf-smc":
        sp = kw.get("sliding_poles", SLIDING_POLES)
        K_smc = sliding_surface(model, sp)
        L = luenberger(model, obs_poles)
        return build_gain_file("sf-smc", model, {"K_smc": K_smc, "L": L, "eta": SMC_ETA_V, "tau": SMC_TAU_S},
                               rate_hz, choices=[
            _poles_choice("continuous.K_smc", sp, "Ackermann-Utkin sliding surface; scaled to K_smc B = -57.2 of (33)"),
            _poles_choice("continuous.L", obs_poles, "5.2: dual pole placement; the slow four eigenvalues printed "
                          "under (31), the electrical pole -59.63 left in place (placing -68.84 needs |L| ~ 2e4)"),
            {"field": "continuous.eta", "value": SMC_ETA_V, "why": "(34)"},
            {"field": "continuous.tau", "value": SMC_TAU_S, "why": "(34): h = 0.01 s"}],
            inputs={"method": method, "sliding_poles": [str(p) for p in sp], "obs_poles": [str(p) for p in obs_poles],
                    "rate_hz": rate_hz}, solver="scipy", description="Method 1 designed: SF-SMC + Luenberger")
    raise ValueError(f"method {method!r} is not a baseline; valid: pole-placement, lqr-smo, sf-smc")
