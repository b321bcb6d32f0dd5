"""Specification of gains.baselines: the comparison methods designed from stated choices."""
import numpy as np
import pytest

from firmware_py.gainfile import validate
from gains.baselines import (EIGS_31, OBS_POLES, SLIDING_POLES, SMO_POLES, design, lqr, luenberger, place,
                             pole_placement_K, sliding_surface, smo_basis, smo_L1)
from gains.paper import K_SMC, L_LUENBERGER, POLES_55, smo_null_space_basis
from plant_sim.model import PAPER_MODEL as M


def _same(a, b, tol=1e-6):
    return np.allclose(np.sort_complex(np.asarray(a)), np.sort_complex(np.asarray(b)), atol=tol * max(1, np.abs(b).max()))


def test_luenberger_places_the_chosen_eigenvalues_with_a_moderate_gain():
    L = luenberger()
    assert _same(np.linalg.eigvals(M.A - L @ M.C), OBS_POLES)
    assert np.abs(L).max() < 5.0


def test_placing_the_printed_31_eigenvalues_exactly_needs_a_huge_gain():
    L = luenberger(M, EIGS_31)
    assert _same(np.linalg.eigvals(M.A - L @ M.C), EIGS_31)
    assert np.abs(L).max() > 1e4         # -59.63 -> -68.84 through A21 = -2.9e-3


def test_printed_L31_does_not_have_the_printed_eigenvalues_on_table1_model():
    assert not _same(np.linalg.eigvals(M.A - L_LUENBERGER @ M.C), EIGS_31, tol=1e-2)


def test_pole_placement_K_agrees_with_place_poles():
    K = pole_placement_K()
    assert _same(np.linalg.eigvals(M.A - M.B @ K), POLES_55)
    assert np.allclose(K, place(M.A, M.B, POLES_55), rtol=1e-6)


def test_lqr_is_stabilising_and_near_39():
    K = lqr()
    assert np.linalg.eigvals(M.A - M.B @ K).real.max() < 0
    assert np.abs(K - np.array([[1.0661, 1.4856, 0.9630, 0.4394, 0.7129]])).max() < 0.5


def test_smo_L1_places_the_reduced_error_dynamics():
    N = smo_null_space_basis()
    _, Ab = smo_basis(M, N)
    L1 = smo_L1(M, SMO_POLES, N)
    assert _same(np.linalg.eigvals(Ab[:3, :3] - L1 @ Ab[3:, :3]), SMO_POLES)


def test_sliding_surface_reproduces_33_from_its_poles():
    Ks = sliding_surface(M, SLIDING_POLES)
    assert np.allclose(Ks, K_SMC, atol=2e-4)
    KB = float((Ks @ M.B)[0, 0])
    eq = np.linalg.eigvals(M.A - M.B @ (Ks @ M.A) / KB)
    assert _same(eq, list(SLIDING_POLES) + [0.0], tol=1e-6)


@pytest.mark.parametrize("method", ["pole-placement", "lqr-smo", "sf-smc"])
def test_each_design_writes_a_file_the_firmware_loads(method):
    import json
    doc = design(method, 500.0)
    gf = validate(json.loads(json.dumps(doc)), f"<{method}>", expected_rate_hz=500.0)
    assert gf.method == method and gf.rate_hz == 500.0
