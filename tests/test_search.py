"""Specification of gains.search: Algorithm 1, the fast search, rho from Proposition 2."""

import numpy as np
import pytest

from gains.aem_lmi import LmiOptions
from gains.disturbance_bounds import C1_FLOOR, XI_Y_BOUND_M, c2_for_c1, default_bounds
from gains.search import Evaluator, _golden, algorithm1, fast_search, mu_for, rho_for, sweep
from plant_sim.model import PAPER_MODEL as M


def _ev(**kw):
    return Evaluator(M.A, M.B, M.C, LmiOptions(mu=mu_for(), objective="bound", **kw), fallback=None)


def test_algorithm1_coarse_steps_declares_its_last_certified_point():
    ev = _ev()
    res = algorithm1(ev, alpha0=0.1, ratio0=0.3, d_ratio=0.1, d_alpha=0.15)
    assert res.declared is not None and res.declared.certified
    assert res.n_sdp == len(ev.points) <= 12
    assert res.best.bound <= res.declared.bound
    # step (iii) stopped by r reaching 0 or by infeasibility, then (iv) raised alpha
    assert res.declared.alpha >= 0.1


def test_fast_search_matches_a_sweep_with_fewer_sdps():
    fast = fast_search(_ev(free_ratio=True), golden_tol=0.1)
    grid = sweep(_ev(), alphas=np.array([0.1, 0.2, 0.3, 0.4]), ratios=np.array([0.01, 0.05, 0.2]))
    assert fast.best.bound <= grid.best.bound * 1.01
    assert fast.n_sdp < 25


def test_golden_section_finds_a_minimum():
    x, fx = _golden(lambda v: (v - 0.3) ** 2, -2.0, 2.0, 1e-4)
    assert x == pytest.approx(0.3, abs=1e-3)


def test_rho_satisfies_the_sliding_condition_for_the_worst_xi_y():
    K = np.array([[1.0, 2.0, 0.5, 3.0, 0.1]])
    L = np.arange(10.0).reshape(5, 2) / 10
    r = rho_for(K, L, XI_Y_BOUND_M, 0.2, sigma0=2.0)
    worst = float(np.linalg.norm(K @ L)) * XI_Y_BOUND_M                 # max |K5 xi_y| over ||xi_y|| <= bound
    assert r["rho"] > worst and r["kappa"] == pytest.approx(0.2 * worst)
    assert r["mu"] == pytest.approx(mu_for(XI_Y_BOUND_M, 0.2))            # (19) consistent with the SDP's mu
    assert r["t_r_s"] == pytest.approx(2.0 / r["kappa"])                  # sqrt(2)/kappa V1^(1/2)


def test_c1_c2_of_27_are_chosen_together():
    assert default_bounds().c2 == 0.0                                     # c1 = 0.012 covers (27) on ||x|| <= 0.5
    near = c2_for_c1(1.5 * C1_FLOOR, n_random=300).c2
    far = c2_for_c1(3 * C1_FLOOR, n_random=300).c2
    assert near > far >= 0.0
    with pytest.raises(ValueError, match="floor"):
        c2_for_c1(0.5 * C1_FLOOR)
