"""Specification of plant_sim.integrator.BatchRK4: the true plant x' = A x + B u + xi_x, u held."""
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from plant_sim.disturbances import PAPER_DISTURBANCES, DisturbanceConfig
from plant_sim.integrator import BatchRK4, rhs_reference
from plant_sim.model import PAPER_MODEL

A = np.asarray(PAPER_MODEL.A)
B = np.asarray(PAPER_MODEL.B)
X0 = np.array([0.4, 0.05, 0.2, -0.07, 0.0])
NONE = DisturbanceConfig.none()


def _run(cfg, x0, u, periods, h=1e-3, substeps=10):
    rk = BatchRK4(PAPER_MODEL, cfg, h_s=h, substeps=substeps, batch=len(x0))
    x = np.array(x0, float)
    uu = np.asarray(u, float)
    traj = [x.copy()]
    for _ in range(periods):
        rk.advance(x, uu)
        traj.append(x.copy())
    return np.array(traj)


def test_every_eigenvalue_of_a_has_a_negative_real_part():
    eig = np.linalg.eigvals(A)
    assert np.max(eig.real) == pytest.approx(-0.1211, abs=1e-4)     # slowest mode
    assert np.min(eig.real) == pytest.approx(-59.633, abs=1e-3)


def test_free_plant_decays_monotonically_in_a_lyapunov_norm_over_20_s():
    P = scipy.linalg.solve_continuous_lyapunov(A.T, -np.eye(5))      # A^T P + P A = -I
    traj = _run(NONE, [X0], [0.0], periods=200, h=0.1, substeps=100)[:, 0]
    V = np.einsum("ki,ij,kj->k", traj, P, traj)
    assert np.all(np.diff(V) < 0)
    assert V[-1] / V[0] < 0.05
    assert np.linalg.norm(traj[-1]) / np.linalg.norm(X0) < 0.2


def test_linear_plant_with_held_voltage_equals_the_exact_solution():
    # x(t) = e^{At} x0 + int e^{As} ds B u: exact ZOH over 2 s with u = 1.5 V
    u = 1.5
    M = np.zeros((6, 6))
    M[:5, :5], M[:5, 5] = A, B[:, 0]
    E = scipy.linalg.expm(M * 2.0)
    exact = E[:5, :5] @ X0 + E[:5, 5] * u
    got = _run(NONE, [X0], [u], periods=2000)[-1, 0]
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-11)


def test_equilibrium_at_rest_stays_exactly_zero_with_and_without_xi_x():
    for cfg in (NONE, PAPER_DISTURBANCES):
        traj = _run(cfg, [np.zeros(5)], [0.0], periods=1000)
        assert np.all(traj == 0.0)


def _ivp_endpoint(f, x0, T):
    """solve_ivp's own step endpoint at T (its dense output is far less accurate than rtol)."""
    sol = scipy.integrate.solve_ivp(f, (0, T), x0, method="DOP853", rtol=1e-10, atol=1e-13)
    assert sol.success
    return sol.y[:, -1]


def test_agrees_with_solve_ivp_on_the_smooth_nonlinear_plant():
    # xi_x on (cubic springs, viscous and Coulomb friction); the velocities keep their sign
    # over the interval, so the right-hand side is smooth along the solution
    x0 = np.array([0.05, 0.3, -0.05, 0.4, 0.0])
    u = 2.0
    f = lambda t, x: rhs_reference(PAPER_MODEL, PAPER_DISTURBANCES, x, u)   # noqa: E731
    coarse = scipy.integrate.solve_ivp(f, (0, 0.3), x0, t_eval=np.linspace(0, 0.3, 301), rtol=1e-8)
    assert np.all(coarse.y[[1, 3]] > 0), "the test case must not cross a Coulomb discontinuity"
    got = _run(PAPER_DISTURBANCES, [x0], [u], periods=300)[:, 0]
    for T in (0.05, 0.15, 0.3):
        np.testing.assert_allclose(got[round(T * 1000)], _ivp_endpoint(f, x0, T), rtol=0, atol=1e-8)
    assert np.max(np.abs(got[-1] - x0)) > 0.05          # it did move


def test_agrees_with_solve_ivp_on_the_linear_plant_with_a_voltage_step():
    u = -3.0
    got = _run(NONE, [X0], [u], periods=2000)[:, 0]
    for T in (0.05, 0.5, 2.0):
        want = _ivp_endpoint(lambda t, x: A @ x + B[:, 0] * u, X0, T)
        np.testing.assert_allclose(got[round(T * 1000)], want, rtol=0, atol=1e-8)


def test_one_substep_is_a_textbook_rk4_step_of_the_reference_rhs_with_coulomb_friction():
    x0 = np.array([0.1, -0.02, 0.3, 0.01, 0.5])
    u, dt = 4.0, 1e-3
    f = lambda x: rhs_reference(PAPER_MODEL, PAPER_DISTURBANCES, x, u)   # noqa: E731
    k1 = f(x0); k2 = f(x0 + dt / 2 * k1); k3 = f(x0 + dt / 2 * k2); k4 = f(x0 + dt * k3)   # noqa: E702
    want = x0 + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    got = _run(PAPER_DISTURBANCES, [x0], [u], periods=1, h=dt, substeps=1)[-1, 0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_a_batch_of_three_equals_three_single_runs():
    rng = np.random.default_rng(7)
    xs = rng.normal(scale=0.2, size=(3, 5))
    us = np.array([-2.0, 0.5, 3.0])
    batch = _run(PAPER_DISTURBANCES, xs, us, periods=500)
    for j in range(3):
        single = _run(PAPER_DISTURBANCES, xs[j:j + 1], us[j:j + 1], periods=500)[:, 0]
        np.testing.assert_allclose(batch[:, j], single, rtol=0, atol=1e-12)


def test_substeps_set_the_internal_step():
    rk = BatchRK4(PAPER_MODEL, NONE, h_s=1e-3)
    assert rk.substeps == 10 and rk.dt == pytest.approx(1e-4)


@pytest.mark.parametrize("kw, word", [(dict(h_s=1e-3, substeps=0), "substeps"), (dict(h_s=0.0), "h_s")])
def test_rejects_a_non_positive_step(kw, word):
    with pytest.raises(ValueError, match=word):
        BatchRK4(PAPER_MODEL, NONE, **kw)
