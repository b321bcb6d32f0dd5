"""The paper's published gains (gains.paper) and the checks of the foundation issue: each test
documents a finding about the paper, with its numbers."""
import numpy as np
import pytest
import scipy.linalg

from firmware_py.gainfile import validate
from firmware_py.kernels import make_kernel
from gains.ackermann import ackermann
from gains.paper import (K_AEM, K_LQR, K_SMC, L1_SMO, L_AEM, L_LUENBERGER, MU_AEM, POLES_55,
                         paper_gain_files, rho_from_mu, smo_null_space_basis)
from plant_sim.model import PAPER_MODEL
from tools.metrics import error_integrals
from tools.study import PAPER

A = np.asarray(PAPER_MODEL.A)
B = np.asarray(PAPER_MODEL.B)
C = np.asarray(PAPER_MODEL.C)
PRINTED_31 = np.array([-68.8403, -1.5338 + 1.6184j, -1.5338 - 1.6184j, -2.9838 + 0.1920j, -2.9838 - 0.1920j])


def _smo_reduced_eigs(N_C):
    """Eigenvalues of A11 - L1 A21 in the basis x_bar = [N_C^T; C] x (5.3)."""
    G = np.vstack([N_C.T, C])
    Ab = G @ A @ np.linalg.inv(G)
    return np.sort(np.linalg.eigvals(Ab[:3, :3] - L1_SMO @ Ab[3:, :3]).real)


def test_the_observer_eigenvalues_printed_under_31_are_not_those_of_a_minus_l31_c():
    eig = np.linalg.eigvals(A - L_LUENBERGER @ C)
    # ours: -59.633, -3.214, -2.421 +- 0.864j, -0.532
    np.testing.assert_allclose(np.sort(eig.real), [-59.633, -3.2145, -2.4206, -2.4206, -0.5318], atol=1e-3)
    # printed: one real value and two complex pairs; actual: three real values and one pair
    assert np.sum(np.abs(eig.imag) > 1e-9) == 2 and np.sum(np.abs(PRINTED_31.imag) > 0) == 4
    nearest = eig[np.argmin(np.abs(PRINTED_31[:, None] - eig[None, :]), axis=1)]
    assert np.all(np.abs(PRINTED_31 - nearest) / np.abs(nearest) > 0.09)   # none within 9 %
    # the trace settles it without computing eigenvalues: tr(A - LC) = tr A - L11 - L32
    assert np.trace(A - L_LUENBERGER @ C) == pytest.approx(-68.221, abs=1e-3)
    assert PRINTED_31.sum().real == pytest.approx(-77.875, abs=1e-3)


def test_method_3_row_of_table_3_has_itae_above_50_times_iae_which_is_impossible_on_50_s():
    row = PAPER["aem-dsmc"]
    assert row["ITAE"] / row["IAE"] == pytest.approx(177.6, abs=0.1)
    assert row["ITAE"] > 50 * row["IAE"]
    for m in ("sf-smc", "lqr-smo", "pole-placement"):        # the other rows respect the bound
        assert PAPER[m]["ITAE"] <= 50 * PAPER[m]["IAE"]


def test_our_metrics_keep_itae_below_50_times_iae_on_50_s():
    t = np.linspace(0, 50, 50001)
    e = np.zeros((len(t), 5))
    e[:, 0] = 0.1 * np.sin(3 * t) + 0.05 * (t > 45)          # worst case puts the error late
    m = error_integrals(t, e)
    assert m["ITAE"] <= 50 * m["IAE"]


def test_sigma_at_time_zero_is_zero_so_the_printed_reaching_time_cannot_be_from_5_6():
    # sigma = K x_hat + u with x_hat0 = 0, u0 = 0 (5.6): the DSMC starts on its surface
    docs = paper_gain_files(1000.0)
    gf = validate(docs["aem-dsmc"], "<aem>")
    k = make_kernel(gf)
    k.reset()
    k.step(np.array([0.4, 0.2]) + np.array([0.012, 0.017]))  # y_0 = C x0 + xi_y(0)
    assert k.sigma[0] == 0.0
    assert PAPER["aem-dsmc"]["sigma_reach_s"] == 4.201


def test_the_smo_of_5_3_is_stable_with_our_null_space_basis():
    eig = _smo_reduced_eigs(smo_null_space_basis())
    np.testing.assert_allclose(eig, [-59.622, -3.454, -1.497], atol=1e-3)


def test_the_smo_of_5_3_is_unstable_with_the_basis_e2_e4_e5():
    N = np.eye(5)[:, [1, 3, 4]]
    eig = _smo_reduced_eigs(N)
    assert eig[-1] == pytest.approx(0.8168, abs=1e-3)        # one eigenvalue in the right half-plane


def test_our_null_space_basis_spans_the_null_space_of_c_with_orthonormal_columns():
    N = smo_null_space_basis()
    np.testing.assert_array_equal(C @ N, 0.0)
    np.testing.assert_array_equal(N.T @ N, np.eye(3))


def test_rho_comes_from_mu_and_the_norm_of_k_l():
    rho = rho_from_mu(K_AEM, L_AEM, MU_AEM)
    K5 = K_AEM @ L_AEM
    assert rho**2 / float((K5 @ K5.T)[0, 0]) == pytest.approx(MU_AEM, rel=1e-12)
    assert rho == pytest.approx(1658.75, abs=0.01)
    # the sliding condition rho > |K5 xi_y| holds only for |xi_y| below 0.04 m
    assert rho / np.linalg.norm(K5) == pytest.approx(0.04, rel=1e-12)


def test_ackermann_places_the_poles_of_5_5():
    K = ackermann(A, B, POLES_55)
    got = np.sort_complex(np.linalg.eigvals(A - B @ K))
    np.testing.assert_allclose(got, np.sort_complex(np.array(POLES_55)), rtol=1e-6)


def test_the_published_state_feedback_gains_stabilise_the_nominal_plant():
    for K in (K_AEM, K_LQR):
        assert np.max(np.linalg.eigvals(A - B @ K).real) < 0
    assert np.max(np.linalg.eigvals(A - B @ K_AEM).real) == pytest.approx(-0.3463, abs=1e-4)


def test_the_sf_smc_surface_has_control_authority_of_minus_57_2():
    assert float((K_SMC @ B)[0, 0]) == pytest.approx(-57.2018, abs=1e-4)


def test_the_continuous_observer_of_40_is_exactly_discretized_where_rk4_fails():
    eig_exact = np.abs(np.linalg.eigvals(scipy.linalg.expm((A - L_AEM @ C) * 1e-3)))
    assert np.max(eig_exact) < 1
    assert np.min(eig_exact) == pytest.approx(np.exp(-17.534), rel=1e-2)
