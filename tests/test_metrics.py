"""Specification of tools.metrics: the figures of Table 3, (43), chattering and reaching time."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tools.metrics import chattering, control_metrics, energy, error_integrals, sigma_reach_time

T = 5.0
t = np.linspace(0.0, T, 5001)           # 1 ms, as the study samples


def _one_component(f):
    e = np.zeros((len(t), 5))
    e[:, 2] = f
    return e


def test_error_integrals_of_exp_minus_t_equal_the_closed_forms():
    m = error_integrals(t, _one_component(np.exp(-t)))
    eT, e2T = np.exp(-T), np.exp(-2 * T)
    assert m["ISE"] == pytest.approx((1 - e2T) / 2, rel=1e-6)                 # int e^-2t
    assert m["IAE"] == pytest.approx(1 - eT, rel=1e-6)                        # int e^-t
    assert m["ITAE"] == pytest.approx(1 - (1 + T) * eT, rel=1e-6)             # int t e^-t
    assert m["ITSE"] == pytest.approx(0.25 - (T / 2 + 0.25) * e2T, rel=1e-6)  # int t e^-2t


def test_error_integrals_use_the_euclidean_norm_of_footnote_3():
    f = np.exp(-t)
    e = np.zeros((len(t), 5))
    e[:, 0], e[:, 3] = 3 * f, 4 * f          # ||e|| = 5 f, not 7 f
    m = error_integrals(t, e)
    assert m["IAE"] == pytest.approx(5 * (1 - np.exp(-T)), rel=1e-6)
    assert m["ISE"] == pytest.approx(25 * (1 - np.exp(-2 * T)) / 2, rel=1e-6)


def test_error_integrals_of_a_constant_error():
    m = error_integrals(t, _one_component(np.full(len(t), -0.2)))
    assert m["ISE"] == pytest.approx(0.04 * T, rel=1e-12)
    assert m["IAE"] == pytest.approx(0.2 * T, rel=1e-12)
    assert m["ITAE"] == pytest.approx(0.2 * T**2 / 2, rel=1e-12)
    assert m["ITSE"] == pytest.approx(0.04 * T**2 / 2, rel=1e-12)


def test_energy_of_a_constant_voltage_is_u_squared_times_the_duration():
    assert energy(t, np.full(len(t), 2.0)) == pytest.approx(4.0 * T, rel=1e-12)


def test_energy_is_the_exact_zero_order_hold_sum_and_ignores_the_last_sample():
    u = np.full(len(t), 2.0)
    u[-1] = 100.0                        # held after the run ends: not part of E_T
    assert energy(t, u) == pytest.approx(20.0, rel=1e-12)
    u = np.where(np.arange(len(t)) < 2500, 1.0, 3.0)     # 2.5 s at 1 V, 2.5 s at 3 V
    assert energy(t, u) == pytest.approx(2.5 * 1 + 2.5 * 9, rel=1e-12)


def test_chattering_of_a_square_wave_is_its_total_variation_per_second():
    tt = np.arange(1001) * 1e-3                          # 1 s
    u = np.where((np.arange(1001) // 100) % 2 == 0, 1.0, -1.0)   # flips every 0.1 s: 10 flips of 2 V
    assert chattering(tt, u) == pytest.approx(20.0, rel=1e-12)
    assert chattering(tt, np.full(1001, 3.0)) == 0.0
    assert chattering(tt, 5 * u) == pytest.approx(100.0, rel=1e-12)


def test_sigma_reach_time_is_the_first_sign_change_or_entry_into_the_band():
    tt = np.arange(11) * 0.1
    sigma = np.array([5.0, 4, 3, 2, 1, 0.5, -0.4, 0.3, -0.2, 0.1, -0.1])
    assert sigma_reach_time(tt, sigma) == pytest.approx(0.6)
    assert sigma_reach_time(tt, sigma, width=1.0) == pytest.approx(0.4)
    assert sigma_reach_time(tt, np.linspace(5, 1, 11)) is None
    assert sigma_reach_time(tt, np.zeros((11, 0))) is None


def test_control_metrics_reports_every_field_of_the_study():
    x = _one_component(np.exp(-t))
    m = control_metrics(t, x, np.zeros_like(x), np.full(len(t), 1.0), np.linspace(1, -1, len(t))[:, None])
    assert {"ISE", "IAE", "ITAE", "ITSE", "regulation", "energy", "chattering", "sigma_reach_s"} <= set(m)
    assert m["regulation"]["IAE"] == pytest.approx(m["IAE"], rel=1e-15)
    assert m["energy"] == pytest.approx(T, rel=1e-12)
    assert m["sigma_reach_s"] == pytest.approx(2.5, abs=1e-3)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=2, max_size=40), st.floats(1.0, 60.0))
def test_itae_never_exceeds_the_duration_times_iae(values, duration):
    # t <= T on [0, T], so ITAE = int t |e| <= T int |e| = T IAE (and likewise ITSE <= T ISE)
    tt = np.linspace(0.0, duration, len(values))
    m = error_integrals(tt, _one_component_of(values))
    assert m["ITAE"] <= duration * m["IAE"] * (1 + 1e-12) + 1e-300
    assert m["ITSE"] <= duration * m["ISE"] * (1 + 1e-12) + 1e-300


def _one_component_of(values):
    e = np.zeros((len(values), 2))
    e[:, 1] = values
    return e


def test_sigma_reach_time_of_a_vector_sigma_is_when_the_last_component_has_reached_zero():
    # lqr-smo has two switching variables; each may cross zero at its own instant and then stay
    tt = np.arange(11) * 0.1
    s = np.ones((11, 2))
    s[2:, 0] = -0.01          # component 1 crosses at 0.2 s and stays just below zero
    s[5:, 1] = -0.01          # component 2 crosses at 0.5 s and stays
    assert sigma_reach_time(tt, s) == pytest.approx(0.5)
