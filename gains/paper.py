"""The paper's published gains (Section 5), made into gain files for any control rate.

`python -m gains.paper --rate 1000 --out gains/` writes the four committed files
gains/paper-<method>-<rate>hz.json. Where the paper leaves a value out, the choice and its
reason are written beside it (the `choices` list of the file).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from gains.ackermann import ackermann
from gains.gainfile import build_gain_file, write_gain_file
from plant_sim.model import PAPER_MODEL, LinearModel

# (31): the Luenberger observer of Methods 1 and 4
L_LUENBERGER = np.array([[3.6917, -0.0172], [1.0646, -0.4201], [-0.0172, 3.2699],
                         [0.3003, 0.8463], [-0.2880, -0.9510]])
# (33): SF-SMC sliding surface sigma = K_smc x_hat
K_SMC = np.array([[-0.0218, 0.0249, -0.0087, -1.5739, -1.2470]])
# (34): low-pass equivalent control: gain 7 V, time constant h = 0.01 s
SMC_ETA_V = 7.0
SMC_TAU_S = 0.01
# (37): SMO gains; (39): LQR gain
L1_SMO = np.array([[-1.5712, 0.3528], [-0.3528, 1.7425], [0.4079, -1.8067]])
R_S = np.array([[1.3, 0.0], [0.0, 1.21]])
K_LQR = np.array([[1.0661, 1.4856, 0.9630, 0.4394, 0.7129]])
# (40): the proposed method
K_AEM = np.array([[5.4412, 7.2827, 0.3289, 17.9521, 1.8720]])
L_AEM = np.array([[128.2573, -98.0199], [208.9008, -198.5837], [-46.1011, 79.4384],
                  [-138.3495, 138.9273], [84.9406, -76.8294]]) * 1e2
MU_AEM = 0.0016
# 5.5: Ackermann poles
POLES_55 = [-149.18, -3.86, -0.87, -0.63 + 0.43j, -0.63 - 0.43j]


def smo_null_space_basis() -> np.ndarray:
    """N_C for Section 5.3: the orientation for which the SMO (37) is stable.

    The null space of C is spanned by the unit vectors of y1', y2', i_a; with N_C =
    [e2, e4, e5] the reduced error dynamics A11 - L1 A21 of the SMO are unstable for the
    published L1, with N_C = [-e2, e4, e5] (what scipy.linalg.null_space returns) they have
    eigenvalues {-1.50, -3.45, -59.6}. tests/test_paper_gains.py checks both.
    """
    N = np.zeros((5, 3))
    N[1, 0] = -1.0
    N[3, 1] = 1.0
    N[4, 2] = 1.0
    return N


def rho_from_mu(K: np.ndarray, L: np.ndarray, mu: float) -> float:
    """rho such that mu = lambda_max(rho (K5 K5^T)^-1 rho) of Proposition 3, K5 = K L."""
    K5 = K @ L
    return math.sqrt(mu * float((K5 @ K5.T)[0, 0]))


def paper_gain_files(rate_hz: float, model: LinearModel = PAPER_MODEL) -> dict[str, dict]:
    """The four methods' gain-file documents at `rate_hz`."""
    K_pp = ackermann(model.A, model.B, POLES_55)
    rho = rho_from_mu(K_AEM, L_AEM, MU_AEM)
    K5 = K_AEM @ L_AEM
    docs = {
        "aem-dsmc": build_gain_file(
            "aem-dsmc", model, {"K": K_AEM, "L": L_AEM, "rho": rho, "mu": MU_AEM}, rate_hz,
            certificate={"alpha": 0.25, "eps1": 0.0006, "eps2": 0.012, "mu": MU_AEM, "c1": 0.012,
                         "bound_printed": 0.00301, "T_printed_s": 8.23,
                         "note": "as published in Section 5.4/5.6; not re-checked here (see `dsmc gains --check`)"},
            choices=[{"field": "continuous.rho", "value": rho,
                      "why": "(13) gives no rho; from mu = 0.0016 of Section 5.4 and Proposition 3, "
                             "mu = rho^2 / ||K5||^2 with K5 = K L (40), so rho = sqrt(mu) ||K5|| "
                             f"= {rho:.1f} V/s. The sliding condition rho > |K5 xi_y| of Proposition 2 "
                             f"holds for |xi_y| <= {rho / float(np.linalg.norm(K5)):.3f} m, i.e. for the "
                             "0.0088 bound printed in 5.4 but not for the 0.23 m sine of (28)."}],
            description="Method 3: DSMC on a full-order observer, gains (40) as published"),
        "sf-smc": build_gain_file(
            "sf-smc", model, {"K_smc": K_SMC, "L": L_LUENBERGER, "eta": SMC_ETA_V, "tau": SMC_TAU_S}, rate_hz,
            choices=[{"field": "continuous.eta", "value": SMC_ETA_V, "why": "(34): u_eq = -K_slid x_hat - 7 psi"},
                     {"field": "continuous.tau", "value": SMC_TAU_S,
                      "why": "(34): psi' = -(psi + sign sigma)/h with h = 0.01 s"},
                     {"field": "K_slid", "value": "(K_smc B)^-1 K_smc A",
                      "why": "(34) is garbled; the equivalent control of sigma = K_smc x_hat"}],
            description="Method 1: SF-SMC (32)-(34) with the Luenberger observer (31)"),
        "lqr-smo": build_gain_file(
            "lqr-smo", model, {"K": K_LQR, "L1": L1_SMO, "R_s": R_S, "N_C": smo_null_space_basis()}, rate_hz,
            choices=[{"field": "continuous.N_C", "value": "[-e2, e4, e5]",
                      "why": "the orientation of the null-space basis for which the SMO with L1 (37) is "
                             "stable; [e2, e4, e5] is unstable"},
                     {"field": "continuous.K", "value": "(39) as printed",
                      "why": "the LQR weights (38) are missing from the paper; the published gain is used"}],
            description="Method 2: LQR (39) with the sliding mode observer (35)-(37)"),
        "pole-placement": build_gain_file(
            "pole-placement", model, {"K": K_pp, "L": L_LUENBERGER,
                                      "poles_real": [p.real for p in POLES_55],
                                      "poles_imag": [p.imag for p in POLES_55]}, rate_hz,
            choices=[{"field": "continuous.K", "value": "Ackermann",
                      "why": "5.5 gives the poles only; K computed by Ackermann's formula"}],
            description="Method 4: linear u = -K x_hat with the Luenberger observer (31)"),
    }
    return docs


def paper_file_name(method: str, rate_hz: float) -> str:
    return f"paper-{method}-{rate_hz:g}hz.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gains.paper", description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz (default 1000)")
    ap.add_argument("--out", default=str(Path(__file__).parent), help="output folder (default: gains/)")
    a = ap.parse_args(argv)
    for method, doc in paper_gain_files(a.rate).items():
        path = write_gain_file(doc, Path(a.out) / paper_file_name(method, a.rate))
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
