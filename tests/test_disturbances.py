"""Specification of plant_sim.disturbances: xi_x of (27) and xi_y of (28)."""
import math

import numpy as np
import pytest

from plant_sim.disturbances import DisturbanceConfig, XiX, xi_y
from plant_sim.parameters import PAPER_PARAMETERS


def _smooth(t):
    return np.array([0.012 + 0.12 * math.sin(12 * t), 0.017 + 0.23 * math.sin(22 * t)])


@pytest.mark.parametrize("t", [0.0, 1.234, 9.999])
def test_xi_y_away_from_the_pulses_is_the_offset_plus_sines(t):
    np.testing.assert_allclose(xi_y(t), _smooth(t), rtol=0, atol=1e-15)


def test_xi_y_at_zero_is_the_offsets():
    np.testing.assert_allclose(xi_y(0.0), [0.012, 0.017], atol=1e-15)


@pytest.mark.parametrize("t, pulse", [
    (9.9999, [0.0, 0.0]),
    (10.0, [0.05, 0.0]),          # H(0) = 1: the pulse is on at its first instant
    (10.2, [0.05, 0.0]),
    (10.4 - 1e-9, [0.05, 0.0]),
    (10.4, [0.0, 0.0]),           # H(0) = 1 on the off-step too: off at 10.4 s
    (13.9999, [0.0, 0.0]),
    (14.0, [0.0, 0.066]),
    (14.4 - 1e-9, [0.0, 0.066]),
    (14.4, [0.0, 0.001]),         # 0.066 on, 0.065 off, as printed: 1 mm stays
    (30.0, [0.0, 0.001]),
])
def test_xi_y_pulses_and_their_edges(t, pulse):
    np.testing.assert_allclose(xi_y(t) - _smooth(t), pulse, rtol=0, atol=1e-13)


def test_xi_y_on_an_array_of_times_equals_the_scalar_evaluations():
    t = np.linspace(0, 20, 2001)
    Y = xi_y(t)
    assert Y.shape == (2001, 2)
    np.testing.assert_array_equal(Y, np.array([xi_y(tk) for tk in t]))


def test_xi_y_switched_off_is_zero_and_pulses_can_be_switched_off_alone():
    assert np.all(xi_y(np.linspace(0, 20, 50), DisturbanceConfig(xi_y_enabled=False)) == 0.0)
    np.testing.assert_allclose(xi_y(10.2, DisturbanceConfig(pulses_enabled=False)), _smooth(10.2), atol=1e-15)
    np.testing.assert_allclose(xi_y(14.2, DisturbanceConfig(pulses_enabled=False)), _smooth(14.2), atol=1e-15)


def test_xi_y_scale_multiplies_everything_including_the_pulses():
    t = np.array([3.0, 10.2, 14.2, 20.0])
    np.testing.assert_allclose(xi_y(t, DisturbanceConfig(xi_y_scale=2.5)), 2.5 * xi_y(t), rtol=1e-15)


def test_none_switches_off_both_disturbances():
    cfg = DisturbanceConfig.none()
    assert not cfg.xi_x_enabled and not cfg.xi_y_enabled
    assert np.all(xi_y(10.2, cfg) == 0.0)
    assert np.all(XiX(cfg=cfg)(0.0, np.array([0.4, 0.05, 0.2, -0.07, 0.0])) == 0.0)


def test_xi_x_of_a_batch_equals_the_per_state_evaluation():
    rng = np.random.default_rng(1)
    X = rng.normal(scale=0.3, size=(64, 5))
    f = XiX()
    got = f(0.0, X)
    assert got.shape == (64, 5)
    np.testing.assert_array_equal(got, np.array([f(0.0, x) for x in X]))


def test_xi_x_acts_only_on_the_two_accelerations():
    out = XiX()(0.0, np.array([0.4, 0.05, 0.2, -0.07, 1.0]))
    assert out[0] == out[2] == out[4] == 0.0
    assert out[1] != 0.0 and out[3] != 0.0


def test_xi_x_viscous_and_coulomb_terms_of_27():
    f = XiX()
    out = f(0.0, np.array([0.0, 0.01, 0.0, -0.02, 0.0]))      # positions 0: no spring force
    assert out[1] == pytest.approx(-0.002 * 0.01 - 0.00041, rel=1e-14)
    assert out[3] == pytest.approx(-0.0021 * -0.02 + 0.00241, rel=1e-14)


def test_xi_x_cubic_spring_1_acts_on_mass_1_only():
    y1 = 0.3
    out = XiX()(0.0, np.array([y1, 0.0, y1, 0.0, 0.0]))     # no elongation of spring 2
    assert out[1] == pytest.approx(-0.2**2 * PAPER_PARAMETERS.k1 * y1**3, rel=1e-14)
    assert out[3] == 0.0


def test_xi_x_cubic_spring_2_terms_are_equal_and_opposite_on_the_positions():
    # the physical reading of (27): spring 2's elongation is y1 - y2 (states 1 and 3)
    y2 = 0.1
    out = XiX()(0.0, np.array([0.0, 0.0, y2, 0.0, 0.0]))
    expected = -0.18**2 * PAPER_PARAMETERS.k2 * (0.0 - y2) ** 3
    assert out[1] == pytest.approx(expected, rel=1e-14)
    assert expected == pytest.approx(3.33720e-6, rel=1e-5)
    assert out[3] == -out[1]


def test_xi_x_does_not_depend_on_the_velocities_through_the_springs():
    # the literal (27) would use "x1 - x2" = y1 - y1' in the spring term; ours does not
    f = XiX()
    a = f(0.0, np.array([0.2, 0.5, 0.1, 0.5, 0.0]))
    b = f(0.0, np.array([0.2, 0.7, 0.1, 0.7, 0.0]))
    lin = np.array([0, -0.002 * 0.2, 0, -0.0021 * 0.2, 0])    # only the viscous part differs
    np.testing.assert_allclose(b - a, lin, atol=1e-17)


def test_xi_x_scale_and_switch():
    x = np.array([0.4, 0.05, 0.2, -0.07, 0.0])
    full = XiX()(0.0, x)
    np.testing.assert_allclose(XiX(cfg=DisturbanceConfig(xi_x_scale=0.5))(0.0, x), 0.5 * full, rtol=1e-15)
    assert np.all(XiX(cfg=DisturbanceConfig(xi_x_enabled=False))(0.0, x) == 0.0)
    assert np.all(XiX(cfg=DisturbanceConfig(xi_x_scale=0.0))(0.0, x) == 0.0)


def test_xi_x_scalar_form_equals_the_array_form():
    """`XiX.into` (the drive's per-cycle form) gives the values of `__call__`."""
    rng = np.random.default_rng(7)
    for cfg in (DisturbanceConfig(), DisturbanceConfig(xi_x_scale=0.3), DisturbanceConfig(xi_x_enabled=False)):
        xi = XiX(cfg=cfg)
        out = np.full(5, np.nan)
        for x in list(rng.normal(scale=0.5, size=(200, 5))) + [np.zeros(5)]:
            xi.into(x, out)
            np.testing.assert_allclose(out, xi(0.0, x), rtol=1e-15, atol=1e-18)
