"""Specification of gains.aem_lmi: the corrected LMIs (22)-(24) imply W(18) < 0; the printed ones do not."""
import numpy as np
import pytest

from gains.aem_lmi import AemProblem, LmiOptions, PrintedProblem, Region
from gains.certificate import build_W, build_W_printed, check_certificate
from gains.search import mu_for
from plant_sim.model import PAPER_MODEL as M

MU = mu_for()
TIGHT = dict(c1=1e-5, c2=2.8e-5, mu=MU)   # c2 of (27) on ||x|| <= 0.5 for c1 = 1e-5 (gains.disturbance_bounds)


def _check(sol, opts):
    return check_certificate(M.A, M.B, M.C, sol.K, sol.L, sol.vars["P2"], sol.vars["P3"], alpha=sol.alpha,
                             eps1=sol.eps1, eps2=sol.eps2, c1=opts.c1, c2=opts.c2, mu=opts.mu)


@pytest.fixture(scope="module")
def tight_solution():
    opts = LmiOptions(**TIGHT)
    return AemProblem(M.A, M.B, M.C, opts).solve(0.25, 0.01, 1.0), opts


def test_section5_example_is_feasible_and_certified():
    opts = LmiOptions(mu=MU)
    sol = AemProblem(M.A, M.B, M.C, opts).solve(0.25, 0.1, 1.0)
    assert sol.status == "optimal"
    rep = _check(sol, opts)
    assert rep.ok, rep.reasons
    assert rep.eig_ctrl.real.max() < -0.25 / 2 and rep.eig_obs.real.max() < -0.25 / 2


def test_corrected_lmis_with_c2_imply_W18_negative(tight_solution):
    sol, opts = tight_solution
    assert sol.status == "optimal"
    W = build_W(M.A, M.B, M.C, sol.K, sol.L, sol.vars["P2"], sol.vars["P3"], sol.alpha, sol.eps1, sol.eps2, opts.c2)
    assert np.linalg.eigvalsh(W).max() < 0
    assert _check(sol, opts).ok


def test_printed_lmis_solved_as_printed_do_not_imply_W18():
    opts = LmiOptions(**TIGHT)
    sol = PrintedProblem(M.A, M.B, M.C, opts).solve(0.25, 0.01, 1.0)
    assert sol.status == "optimal"
    args = (M.A, M.B, M.C, sol.K, sol.L, sol.vars["P2"], sol.vars["P3"], sol.alpha, sol.eps1, sol.eps2, opts.c2)
    # neither the proof's W nor even the printed (18) itself is negative definite
    assert np.linalg.eigvalsh(build_W(*args)).max() > 1.0
    assert np.linalg.eigvalsh(build_W_printed(*args)).max() > 1.0
    # because R is only bounded below by 2 P3 - Q: the solver lets it grow
    assert np.linalg.eigvalsh(sol.vars["R"]).max() > 1e3 * np.linalg.eigvalsh(2 * sol.vars["P3"]).max()


def test_only_the_ratio_eps1_over_eps2_matters():
    pr = AemProblem(M.A, M.B, M.C, LmiOptions(mu=MU))
    b = [_check(pr.solve(0.25, 0.1 * s, s), pr.opts).bound for s in (1.0, 3.0)]
    assert b[0] == pytest.approx(b[1], rel=2e-3)


def test_control_bound_holds_on_the_ultimate_ellipsoid(tight_solution):
    sol, opts = tight_solution
    beta = sol.eps1 * opts.mu + opts.c1 * sol.eps2
    u_peak = np.sqrt(beta / sol.alpha * (sol.K @ sol.vars["X"] @ sol.K.T).item())
    assert u_peak <= opts.u_max * (1 + 1e-4)


def test_objective_25_is_unbounded_without_the_control_bound():
    free = AemProblem(M.A, M.B, M.C, LmiOptions(mu=MU, u_max=None)).solve(0.25, 0.1, 1.0)
    bounded = AemProblem(M.A, M.B, M.C, LmiOptions(mu=MU, u_max=1.0)).solve(0.25, 0.1, 1.0)
    assert np.linalg.norm(free.K) > 1e3 * np.linalg.norm(bounded.K)


def test_observer_region_and_gain_bounds_are_respected():
    reg = Region("strip", 0.3, 1000.0)
    sol = AemProblem(M.A, M.B, M.C, LmiOptions(mu=MU, obs_region=reg, l_max=0.5, k_max=5.0)).solve(0.2, 0.1, 1.0)
    assert sol.status == "optimal"
    assert reg.contains(np.linalg.eigvals(M.A - sol.L @ M.C))
    assert np.linalg.norm(sol.L, 2) <= 0.5 * (1 + 1e-6)
    assert np.linalg.norm(sol.K, 2) <= 5.0 * (1 + 1e-6)


def test_free_ratio_needs_c2_zero():
    with pytest.raises(ValueError, match="c2 = 0"):
        LmiOptions(c2=1e-5, free_ratio=True)
