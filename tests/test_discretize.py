"""Specification of the exact zero-order-hold discretization (firmware_py.realization,
gains.discretize), and the demonstration of why it replaces a fixed-step integrator."""
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from firmware_py.gainfile import load_gain_file
from firmware_py.realization import METHODS, discretize as discretize_with, expm_numpy
from gains.discretize import discretize, rk4_observer_growth
from gains.paper import L_AEM, L_LUENBERGER, paper_file_name
from plant_sim.model import PAPER_MODEL

A = np.asarray(PAPER_MODEL.A)
B = np.asarray(PAPER_MODEL.B)
C = np.asarray(PAPER_MODEL.C)
A_OBS = A - L_AEM @ C           # the observer of (40)
GAINS = Path(__file__).resolve().parent.parent / "gains"


@pytest.fixture(scope="module")
def files():
    return {m: load_gain_file(GAINS / paper_file_name(m, 1000)) for m in METHODS}


def _rk4_step_matrix(M, h):
    Z = M * h
    I = np.eye(M.shape[0])
    return I + Z + Z @ Z / 2 + Z @ Z @ Z / 6 + Z @ Z @ Z @ Z / 24


@pytest.mark.parametrize("name, M", [("A", A), ("A - L31 C", A - L_LUENBERGER @ C), ("A - L40 C", A_OBS)])
@pytest.mark.parametrize("h", [1e-3, 1e-2])
def test_numpy_expm_equals_scipy_on_the_paper_matrices(name, M, h):
    want = scipy.linalg.expm(M * h)
    np.testing.assert_allclose(expm_numpy(M * h), want, rtol=0, atol=1e-10 * np.max(np.abs(want)))


@pytest.mark.parametrize("method", METHODS)
def test_numpy_and_scipy_discretizations_of_each_controller_agree(files, method):
    real = files[method].realization
    a = discretize_with(real, 1e-3, expm_numpy)
    b = discretize_with(real, 1e-3, scipy.linalg.expm)
    for name in ("Phi", "Gamma_y", "Gamma_s"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-10 * max(1.0, np.max(np.abs(y), initial=0)), err_msg=name)


def test_the_paper_observer_has_an_eigenvalue_near_minus_1_75e4_per_second():
    eig = np.sort(np.linalg.eigvals(A_OBS).real)
    assert eig[0] == pytest.approx(-1.7534e4, rel=1e-3)
    assert eig[1] == pytest.approx(-3.233e3, rel=1e-3)
    assert np.all(eig < 0)


def test_rk4_growth_of_a_scalar_is_the_rk4_stability_polynomial():
    assert rk4_observer_growth(np.array([[-1.0]]), 1.0) == pytest.approx(0.375, rel=1e-15)   # 1-1+1/2-1/6+1/24
    assert rk4_observer_growth(np.array([[-2.785]]), 1.0) == pytest.approx(1.0, abs=1e-3)   # edge of stability


def test_rk4_on_the_paper_observer_diverges_at_1_ms():
    g = rk4_observer_growth(A_OBS, 1e-3)
    assert g > 1
    assert g == pytest.approx(3177.45, rel=1e-4)   # |1 + z + z^2/2 + z^3/6 + z^4/24| at z = -17.53


def test_rk4_on_the_paper_observer_is_stable_only_below_0_16_ms():
    assert rk4_observer_growth(A_OBS, 1.5e-4) < 1
    assert rk4_observer_growth(A_OBS, 1.7e-4) > 1


def test_iterating_rk4_at_1_ms_on_the_observer_error_explodes():
    R = _rk4_step_matrix(A_OBS, 1e-3)
    e = np.array([0.4, 0.05, 0.2, -0.07, 0.0])
    for _ in range(50):
        e = R @ e
    assert np.max(np.abs(e)) > 1e150


def test_the_exact_update_of_the_observer_error_is_a_contraction_and_decays():
    Phi = scipy.linalg.expm(A_OBS * 1e-3)
    assert np.max(np.abs(np.linalg.eigvals(Phi))) == pytest.approx(np.exp(-0.3791 * 1e-3), rel=1e-5)
    e0 = np.array([0.4, 0.05, 0.2, -0.07, 0.0])
    e = e0.copy()
    norms = []
    for _ in range(5000):
        e = Phi @ e
        norms.append(np.linalg.norm(e))
    assert max(norms[:50]) < 10 * np.linalg.norm(e0)            # no blow-up in the first 50 steps
    assert norms[-1] < 0.2 * np.linalg.norm(e0)                 # and after 5 s it has decayed


def test_phi_block_of_the_observer_is_the_exact_exponential(files):
    gf = files["pole-placement"]
    Phi = gf.discrete.Phi
    np.testing.assert_allclose(Phi[:5, :5], scipy.linalg.expm((A - L_LUENBERGER @ C) * 1e-3), rtol=0, atol=1e-12)


def test_dsmc_sigma_obeys_sigma_next_equals_sigma_minus_rho_h_s_exactly(files):
    # sigma_k = S zeta_k; zeta_(k+1) = Phi zeta_k + Gamma_y y_k + Gamma_s s_k (no saturation)
    gf = files["aem-dsmc"]
    d = gf.discrete
    rho, h = gf.continuous["rho"], gf.h
    S = d.S_zeta
    np.testing.assert_allclose(S @ d.Phi, S, rtol=0, atol=1e-11)          # sigma carries over
    np.testing.assert_allclose(S @ d.Gamma_y, 0.0, rtol=0, atol=1e-11)    # y does not enter
    assert (S @ d.Gamma_s)[0, 0] == pytest.approx(-rho * h, rel=1e-12)  # one step of -rho h s
    assert d.switch_width[0] == pytest.approx(rho * h, rel=1e-12)
    rng = np.random.default_rng(3)
    zeta = rng.normal(size=6)
    for _ in range(200):
        sigma = float(S[0] @ zeta)
        s = np.sign(sigma)
        zeta = d.Phi @ zeta + d.Gamma_y @ rng.normal(scale=0.3, size=2) + d.Gamma_s[:, 0] * s
        assert float(S[0] @ zeta) == pytest.approx(sigma - rho * h * s, abs=1e-9)


def test_discretize_rejects_a_rate_that_is_not_positive(files):
    for bad in (0.0, -1000.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rate_hz"):
            discretize(files["aem-dsmc"].realization, bad)


def test_a_slower_rate_changes_phi_and_keeps_the_dsmc_identity(files):
    real = files["aem-dsmc"].realization
    d = discretize(real, 200.0)
    rho = files["aem-dsmc"].continuous["rho"]
    assert (d.S_zeta @ d.Gamma_s)[0, 0] == pytest.approx(-rho / 200.0, rel=1e-12)
    assert not np.allclose(d.Phi, files["aem-dsmc"].discrete.Phi)
