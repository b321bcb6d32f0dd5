"""Specification of plant_sim.parameters and plant_sim.model: A, B, C of (26) from Table 1."""
import math

import numpy as np
import pytest

from plant_sim.model import PAPER_MODEL, build_model
from plant_sim.parameters import PAPER_PARAMETERS, UNITS, PlantParameters

A = np.asarray(PAPER_MODEL.A)
B = np.asarray(PAPER_MODEL.B)
C = np.asarray(PAPER_MODEL.C)


def test_inductance_is_in_henries_so_the_electrical_pole_is_minus_59_6_per_second():
    assert PAPER_PARAMETERS.L_a == 0.0218
    assert UNITS["L_a"] == "H"
    assert A[4, 4] == pytest.approx(-1.3 / 0.0218, rel=1e-15)
    assert A[4, 4] == pytest.approx(-59.633, abs=5e-4)


def test_input_matrix_is_one_over_the_inductance_on_the_current_only():
    assert B.shape == (5, 1)
    assert B[4, 0] == pytest.approx(1 / 0.0218, rel=1e-15)
    assert B[4, 0] == pytest.approx(45.8716, abs=1e-4)
    assert np.all(B[:4, 0] == 0.0)


def test_back_emf_row_is_as_printed_on_the_second_mass_velocity():
    # A21 = [0 0 0 -(k_a/L_a) pi r^2], kept as (26) prints it
    assert A[4, 3] == pytest.approx(-(0.767 / 0.0218) * math.pi * 0.0051**2, rel=1e-15)
    assert A[4, 3] == pytest.approx(-2.8749e-3, abs=1e-7)
    assert A[4, 0] == A[4, 1] == A[4, 2] == 0.0


def test_mechanical_block_a11_and_motor_force_a12_follow_table_1():
    m1, m2, k1, k2, b1, b2 = 0.52, 0.23, 0.0923, 0.103, 0.203, 0.197
    A11 = np.array([[0, 1, 0, 0],
                    [-(k1 + k2) / m1, -(b1 + b2) / m1, k2 / m1, b2 / m1],
                    [0, 0, 0, 1],
                    [k2 / m2, b2 / m2, -k2 / m2, -b2 / m2]])
    np.testing.assert_allclose(A[:4, :4], A11, rtol=1e-15)
    np.testing.assert_allclose(A[:4, 4], [0, 0.767 / 0.52, 0, 0], rtol=1e-15)   # k_b / m1


def test_outputs_are_the_two_positions():
    np.testing.assert_array_equal(C, [[1, 0, 0, 0, 0], [0, 0, 1, 0, 0]])


def test_pair_a_b_is_controllable_and_pair_c_a_is_observable():
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(5)])
    obsv = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(5)])
    assert np.linalg.matrix_rank(ctrb) == 5
    assert np.linalg.matrix_rank(obsv) == 5


def test_model_matrices_are_read_only():
    with pytest.raises(ValueError):
        PAPER_MODEL.A[0, 0] = 1.0


def test_changed_parameters_change_the_model_and_non_positive_ones_are_refused():
    m = build_model(PAPER_PARAMETERS.with_changes(L_a=0.01))
    assert m.A[4, 4] == pytest.approx(-130.0)
    with pytest.raises(ValueError, match="L_a"):
        PlantParameters(L_a=0.0)
