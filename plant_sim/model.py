"""The nominal linear model (26) of the paper: x = [y1, y1', y2, y2', i_a], u = v_a (volts).

State units: y1, y2 in metres, y1', y2' in m/s, i_a in amperes; input v_a in volts;
outputs y = [y1, y2] in metres. This is the one place A, B, C are built.

A21 is implemented as (26) prints it, [0 0 0 -(k_a/L_a) pi r^2 0]: the back-EMF enters
the current equation through the *second* mass's velocity y2' (state 4). Physically the
motor drives the first mass, so the back-EMF would sit on y1' (state 2); we keep the
paper's matrix so that its published gains are evaluated on the model they were made for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant_sim.parameters import PAPER_PARAMETERS, PlantParameters

N_STATES = 5
N_INPUTS = 1
N_OUTPUTS = 2
STATE_NAMES = ("y1", "y1_dot", "y2", "y2_dot", "i_a")
STATE_UNITS = ("m", "m/s", "m", "m/s", "A")


@dataclass(frozen=True)
class LinearModel:
    """x' = A x + B u, y = C x; arrays are read-only float64."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    parameters: PlantParameters
    name: str = "double-mass-spring-damper-dc-motor"

    def as_dict(self) -> dict:
        """JSON-ready description, as the gain file's `plant` object."""
        return {
            "name": self.name,
            "parameters": self.parameters.as_dict(),
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
        }


def build_model(p: PlantParameters = PAPER_PARAMETERS) -> LinearModel:
    """A, B, C of (26) from Table 1 parameters."""
    A = np.zeros((N_STATES, N_STATES))
    # A11: the two masses (rows 1-4)
    A[0, 1] = 1.0
    A[1, 0] = -(p.k1 + p.k2) / p.m1
    A[1, 1] = -(p.b1 + p.b2) / p.m1
    A[1, 2] = p.k2 / p.m1
    A[1, 3] = p.b2 / p.m1
    A[2, 3] = 1.0
    A[3, 0] = p.k2 / p.m2
    A[3, 1] = p.b2 / p.m2
    A[3, 2] = -p.k2 / p.m2
    A[3, 3] = -p.b2 / p.m2
    # A12: motor force on mass 1 (as printed: k_b/m1)
    A[1, 4] = p.k_b / p.m1
    # A21 as printed: back-EMF on y2' (see module docstring)
    A[4, 3] = -(p.k_a / p.L_a) * math.pi * p.r**2
    # A22
    A[4, 4] = -p.R_a / p.L_a
    B = np.zeros((N_STATES, N_INPUTS))
    B[4, 0] = 1.0 / p.L_a
    C = np.zeros((N_OUTPUTS, N_STATES))
    C[0, 0] = 1.0
    C[1, 2] = 1.0
    for M in (A, B, C):
        M.setflags(write=False)
    return LinearModel(A=A, B=B, C=C, parameters=p)


PAPER_MODEL = build_model()
