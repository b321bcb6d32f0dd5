"""Specification of gains.certificate: a numpy check that can fail, and what it says about (40)."""
import math

import numpy as np
import pytest

from gains.aem_lmi import AemProblem, LmiOptions
from gains.certificate import check_certificate, check_from_certificate_dict, ultimate_bound_lower
from gains.paper import K_AEM, L_AEM, MU_AEM
from gains.search import mu_for
from plant_sim.model import PAPER_MODEL as M

OPTS = LmiOptions(mu=mu_for())


@pytest.fixture(scope="module")
def sol():
    s = AemProblem(M.A, M.B, M.C, OPTS).solve(0.25, 0.1, 1.0)
    assert s.status == "optimal"
    return s


def _rep(s, K=None, L=None, **kw):
    return check_certificate(M.A, M.B, M.C, s.K if K is None else K, s.L if L is None else L, s.vars["P2"],
                             s.vars["P3"], alpha=s.alpha, eps1=s.eps1, eps2=s.eps2, c1=OPTS.c1, c2=OPTS.c2,
                             mu=OPTS.mu, **kw)


def test_solved_certificate_passes(sol):
    assert _rep(sol).ok


def test_rejects_a_perturbed_K(sol):
    K = sol.K * np.array([[1.01, 1, 1, 1, 1]])
    rep = _rep(sol, K=K)
    assert not rep.ok and rep.lambda_max_W > 0
    assert any("W(18)" in r for r in rep.reasons)


def test_rejects_a_perturbed_L(sol):
    L = sol.L.copy()
    L[0, 0] *= 1.01
    rep = _rep(sol, L=L)
    assert not rep.ok and rep.lambda_max_W > 0


def test_bound_has_the_square_root(sol):
    rep = _rep(sol)
    assert rep.bound == pytest.approx(math.sqrt(rep.beta_over_alpha * rep.lambda_max_Pinv))
    assert rep.beta == pytest.approx(sol.eps1 * OPTS.mu + OPTS.c1 * sol.eps2)     # (19), proof's roles


def test_T_inverts_A13(sol):
    z0 = np.concatenate([np.zeros(5), [4.0, 0.5, 2.0, -0.7, 0.0]])     # far outside the ellipsoid
    rep = _rep(sol, z0=z0, eta=0.05, t_r=1.5)
    boa = rep.beta_over_alpha
    V_T = boa + (rep.V0 - boa) * math.exp(-sol.alpha * (rep.T_s - 1.5))
    assert V_T == pytest.approx(1.05 * boa)


def test_paper_file_has_no_checkable_certificate():
    import json
    doc = json.loads(open("gains/paper-aem-dsmc-1000hz.json").read())
    with pytest.raises(KeyError, match="P2"):
        check_from_certificate_dict(M.A, M.B, M.C, doc["continuous"], doc["certificate"])


def test_paper_gains_40_cannot_have_the_printed_bound():
    # a constant xi_y with ||xi_y||^2 = mu = 0.0016 (5.4) is admissible, and its steady state already
    # exceeds both the printed 0.00301 and its square root 0.0549
    lower = ultimate_bound_lower(M.A, M.B, M.C, K_AEM, L_AEM, math.sqrt(MU_AEM))
    assert lower > math.sqrt(0.00301) > 0.00301


def test_check_rejects_a_control_bound_the_gains_do_not_meet(sol):
    ok = _rep(sol, u_max=1.0)
    assert ok.ok and ok.extra["u_peak_v"] <= 1.0 + 1e-6
    assert not _rep(sol, u_max=0.5).ok


def test_a_certificate_needs_c2_below_the_bounded_real_limit():
    from gains.certificate import c2_limit
    opts = LmiOptions(c1=1e-5, c2=2.8e-5, mu=mu_for())
    s = AemProblem(M.A, M.B, M.C, opts).solve(0.25, 0.01, 1.0)
    assert check_certificate(M.A, M.B, M.C, s.K, s.L, s.vars["P2"], s.vars["P3"], alpha=0.25, eps1=0.01, eps2=1.0,
                             c1=opts.c1, c2=opts.c2, mu=opts.mu).ok
    assert opts.c2 < c2_limit(M.A, M.B, M.C, s.K, s.L, 0.25, n_freq=400)["c2_max"]


def test_paper_gains_40_are_not_ruled_out_by_a_realistic_c2():
    from gains.certificate import c2_limit
    # ||xi_x -> x||_inf = 14.5: only c2 >= 4.7e-3 (alpha -> 0) or >= 5.6e-4 (alpha = 0.25) excludes a
    # certificate; (27) on ||x|| <= 0.5 gives c2 = 0 (c1 = 0.012) or 2.8e-5 (c1 = 1e-5)
    assert c2_limit(M.A, M.B, M.C, K_AEM, L_AEM, 0.0, n_freq=400)["c2_max"] == pytest.approx(4.74e-3, rel=0.03)
    assert c2_limit(M.A, M.B, M.C, K_AEM, L_AEM, 0.25, n_freq=400)["c2_max"] == pytest.approx(5.63e-4, rel=0.03)
