"""Specification of firmware_py.kernels: allocation-free discrete controller kernels."""
from pathlib import Path

import numpy as np
import pytest

from firmware_py.gainfile import load_gain_file
from firmware_py.kernels import (
    AemDsmcKernel,
    KernelConfigError,
    LqrSmoKernel,
    PolePlacementKernel,
    SfSmcKernel,
    make_kernel,
)
from firmware_py.realization import METHODS
from gains.paper import paper_file_name
from plant_sim.disturbances import DisturbanceConfig
from plant_sim.integrator import BatchRK4
from plant_sim.model import PAPER_MODEL
from tools.offline import simulate_sampled
from tools.timing.kernel_suite import allocated_bytes

GAINS = Path(__file__).resolve().parent.parent / "gains"
CASES = [("aem-dsmc", "sign"), ("aem-dsmc", "projected"), ("sf-smc", "sign"), ("lqr-smo", "sign"),
         ("lqr-smo", "projected"), ("pole-placement", "sign"), ("pole-placement", "projected")]


@pytest.fixture(scope="module")
def files():
    return {m: load_gain_file(GAINS / paper_file_name(m, 1000)) for m in METHODS}


@pytest.mark.parametrize("method, law", CASES)
def test_a_step_allocates_nothing_over_10000_steps(files, method, law):
    k = make_kernel(files[method], switching=law)
    k.reset()
    y = np.array([0.1, -0.05])
    assert allocated_bytes(k.step, y, 10_000) == (0, 0)


def test_the_allocation_measurement_detects_a_small_temporary(files):
    k = make_kernel(files["aem-dsmc"])
    k.reset()

    def leaky(y):
        k.step(y)
        return np.zeros(2)                 # freed again at once: only the peak shows it

    cur, peak = allocated_bytes(leaky, np.array([0.1, -0.05]), 10_000)
    assert cur == 0
    assert peak >= 16


def test_the_allocation_measurement_detects_a_leak(files):
    k = make_kernel(files["aem-dsmc"])
    kept = []

    def leaky(y):
        kept.append(k.step(y).copy())

    cur, peak = allocated_bytes(leaky, np.array([0.1, -0.05]), 1000)
    assert cur > 1000 * 8 and peak >= cur


def _reference_run(gf, ys, *, law, u_max, q, xhat0, u0):
    """The kernel's equations, written plainly (allocating), from the gain file's matrices."""
    d = gf.discrete
    nz = d.Phi.shape[0]
    T = d.T_xhat[:, : nz - 1]
    zeta = np.zeros(nz)
    zeta[: nz - 1] = np.linalg.lstsq(T, xhat0, rcond=None)[0]
    zeta[-1] = u0
    us, sigmas = [], []
    for y in ys:
        sigma = d.S_zeta @ zeta + d.S_y @ y
        if law == "sign":
            s = np.sign(sigma)
        else:
            s = np.clip(sigma / d.switch_width, -1.0, 1.0)
        zeta = d.Phi @ zeta + d.Gamma_y @ y + d.Gamma_s @ s
        u = min(max(zeta[-1], -u_max), u_max)
        if q:
            u = np.round(u / q) * q
        zeta[-1] = u
        us.append(u)
        sigmas.append(sigma)
    return np.array(us), np.array(sigmas).reshape(len(ys), -1)


@pytest.mark.parametrize("method, law", CASES)
def test_the_kernel_equals_a_plain_reference_implementation_over_2000_steps(files, method, law):
    gf = files[method]
    t = np.arange(2000) * gf.h
    ys = np.column_stack([0.4 * np.cos(0.9 * t) + 0.02 * np.sin(37 * t), 0.2 * np.cos(0.6 * t) + 0.01 * np.sin(51 * t)])
    xhat0 = np.array([0.3, 0.0, 0.1, 0.0, 0.0])
    u_max, q = 2.0, 0.001                       # a low limit: four of the seven cases saturate
    k = make_kernel(gf, switching=law, u_max_v=u_max, u_quantum_v=q)
    k.reset(xhat0=xhat0, u0_v=0.5)
    us, sigmas = [], []
    for y in ys:
        us.append(k.step(y)[0])
        sigmas.append(k.sigma.copy())
    ref_u, ref_sigma = _reference_run(gf, ys, law=law, u_max=u_max, q=q, xhat0=xhat0, u0=0.5)
    np.testing.assert_allclose(us, ref_u, rtol=0, atol=1e-12)
    if k.n_s:
        np.testing.assert_allclose(np.array(sigmas), ref_sigma, rtol=0, atol=1e-12)


def test_the_command_is_quantized_to_1_mv_and_saturated_at_the_limit(files):
    k = make_kernel(files["aem-dsmc"], u_max_v=1.0)
    k.reset(xhat0=np.array([0.4, 0.05, 0.2, -0.07, 0.0]))
    us = np.array([k.step(np.array([0.4, 0.2]))[0] for _ in range(500)])
    np.testing.assert_allclose(us * 1000, np.round(us * 1000), rtol=0, atol=1e-9)
    assert np.max(np.abs(us)) == 1.0 and np.min(np.abs(us)) < 1.0


def test_step_returns_the_same_buffer_every_call(files):
    k = make_kernel(files["lqr-smo"])
    a = k.step(np.zeros(2))
    b = k.step(np.zeros(2))
    assert a is b is k.u


def test_dsmc_sigma_starts_at_zero_and_stays_within_rho_h_on_the_nominal_plant(files):
    gf = files["aem-dsmc"]
    tr = simulate_sampled([gf], duration_s=3.0, disturbances=DisturbanceConfig.none(),
                          switching="projected", quantize=False)[0]
    rho_h = gf.continuous["rho"] * gf.h
    assert tr.sigma[0, 0] == 0.0                       # sigma(0) = K xhat0 + u0 = 0
    assert np.max(np.abs(tr.sigma)) <= rho_h
    assert np.max(np.abs(tr.sigma)) < 1e-12            # the projected law keeps it on zero
    assert np.max(np.abs(tr.u_v)) < 24.0               # no saturation broke the identity


@pytest.mark.parametrize("law", ["sign", "projected"])
def test_dsmc_sigma_reaches_the_band_rho_h_in_finite_time_and_stays(files, law):
    # start off the surface: x_hat0 = x0, u0 = 5 V gives sigma(0) = K x0 + 5 = 6.35
    gf = files["aem-dsmc"]
    x0 = np.array([0.4, 0.05, 0.2, -0.07, 0.0])
    k = make_kernel(gf, switching=law, u_quantum_v=0.0)
    k.reset(xhat0=x0, u0_v=5.0)
    rk = BatchRK4(PAPER_MODEL, DisturbanceConfig.none(), h_s=gf.h)
    x = x0[None].copy()
    u = np.array([5.0])
    C = np.asarray(PAPER_MODEL.C)
    sig = []
    for _ in range(3000):
        un = k.step(C @ x[0])[0]
        sig.append(k.sigma[0])
        rk.advance(x, u)
        u[0] = un
    sig = np.abs(np.array(sig))
    rho_h = gf.continuous["rho"] * gf.h
    assert sig[0] == pytest.approx(float(np.dot(gf.continuous["K"][0], x0)) + 5.0, rel=1e-12)
    np.testing.assert_allclose(np.diff(sig[:4]), -rho_h, rtol=1e-9)   # sigma falls by rho h per step
    reach = int(np.argmax(sig <= rho_h))
    assert reach == int(np.ceil(sig[0] / rho_h)) - 1 == 3              # 3 ms
    assert np.all(sig[reach:] <= rho_h * (1 + 1e-9))
    if law == "projected":
        assert np.all(sig[reach + 1:] < 1e-9)                          # on zero one step later


def test_a_kernel_refuses_a_gain_file_of_another_method(files):
    with pytest.raises(KernelConfigError, match="'sf-smc'"):
        AemDsmcKernel(files["sf-smc"])
    with pytest.raises(KernelConfigError):
        PolePlacementKernel(files["lqr-smo"])


def test_sf_smc_refuses_the_projected_law(files):
    with pytest.raises(KernelConfigError, match="projected.*valid: sign"):
        make_kernel(files["sf-smc"], switching="projected")


def test_an_unknown_switching_law_is_refused(files):
    with pytest.raises(KernelConfigError, match="'tanh'"):
        make_kernel(files["aem-dsmc"], switching="tanh")


def test_bad_limits_are_refused(files):
    with pytest.raises(KernelConfigError, match="u_max_v"):
        make_kernel(files["aem-dsmc"], u_max_v=0.0)
    with pytest.raises(KernelConfigError, match="u_quantum_v"):
        make_kernel(files["aem-dsmc"], u_quantum_v=-0.001)


def test_make_kernel_picks_the_class_of_the_method(files):
    assert isinstance(make_kernel(files["aem-dsmc"]), AemDsmcKernel)
    assert isinstance(make_kernel(files["sf-smc"]), SfSmcKernel)
    assert isinstance(make_kernel(files["lqr-smo"]), LqrSmoKernel)
    assert isinstance(make_kernel(files["pole-placement"]), PolePlacementKernel)


def test_set_reference_and_step_together_allocate_nothing(files):
    k = make_kernel(files["aem-dsmc"], switching="projected")
    k.reset()
    y = np.array([0.1, 0.05])

    def ramp_step(y):
        k.set_reference(0.1)
        k.step(y)
        k.set_reference(0.2)
        k.step(y)

    assert allocated_bytes(ramp_step, y, 5000) == (0, 0)


def _at_set_point(gf, r=0.1):
    x_eq, u_eq = r * gf.x_r_per_m, r * gf.u_r_per_m
    k = make_kernel(gf, u_quantum_v=0.0)
    k.set_reference(r)
    k.reset(xhat0=x_eq, u0_v=u_eq)
    us = [k.step(gf.C @ x_eq)[0] for _ in range(1000)]
    return k, x_eq, u_eq, np.array(us)


@pytest.mark.parametrize("method", ["aem-dsmc", "pole-placement", "lqr-smo"])
def test_at_the_set_point_equilibrium_the_command_stays_at_u_r(files, method):
    k, x_eq, u_eq, us = _at_set_point(files[method])
    assert u_eq == pytest.approx(0.1 * 0.156441, rel=1e-5)
    np.testing.assert_allclose(us, u_eq, rtol=1e-9)


@pytest.mark.parametrize("method", ["aem-dsmc", "pole-placement", "lqr-smo"])
def test_estimate_is_in_plant_coordinates_also_with_a_set_point(files, method):
    # estimate() documents "x_hat in plant coordinates"; simulate_sampled's e = x - xhat relies on it
    k, x_eq, u_eq, us = _at_set_point(files[method])
    np.testing.assert_allclose(k.estimate(), x_eq, rtol=0, atol=1e-9)


# ---- late measurements: step_predicted, then correct_previous when y_k comes


def _trajectory_ys(gf, n=300, seed=3):
    """Measurements of a closed loop run on the nominal plant, so the states are typical."""
    rng = np.random.default_rng(seed)
    k = make_kernel(gf)
    k.reset()
    x = np.array([0.4, 0.05, 0.2, -0.07, 0.0])
    ys = []
    for i in range(n):
        y = gf.C @ x + rng.normal(scale=2e-4, size=2)
        ys.append(y)
        k.step(y)
        x = x + 0.05 * (rng.normal(size=5) * 0.01)  # a wandering state, not a simulation
    return ys


@pytest.mark.parametrize("method, law", CASES)
def test_a_late_measurement_makes_the_state_what_the_timely_one_would_have(files, method, law):
    """step_predicted at k, then correct_previous(y_k): the state (not the command, which
    was sent) equals that of step(y_k), and with the same command the runs stay equal."""
    gf = files[method]
    ys = _trajectory_ys(gf)
    a, b = make_kernel(gf, switching=law), make_kernel(gf, switching=law)
    a.reset()
    b.reset()
    late = set(range(5, 300, 7)) | {40, 41, 42}
    for i, y in enumerate(ys):
        if i - 1 in late:  # y_(i-1) comes in during tick i, before its step
            assert a.correct_previous(ys[i - 1])
            za, zb = a.zeta.copy(), b.zeta.copy()
            np.testing.assert_allclose(za[:-1], zb[:-1], rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-10, atol=1e-12)
            # the same command from here on: b takes a's (the one the drive applied)
            b.zeta[-1] = za[-1]
        if i in late:
            a.step_predicted()
        else:
            a.step(y)
        b.step(y)
        if i not in late:
            np.testing.assert_allclose(a.u, b.u, atol=1e-9)


def test_a_predicted_step_takes_the_observers_own_output_estimate(files):
    """For the linear method step_predicted equals step(C x_hat(k|k-1)): zero innovation."""
    gf = files["pole-placement"]
    a, b = make_kernel(gf, u_quantum_v=0.0), make_kernel(gf, u_quantum_v=0.0)
    for k in (a, b):
        k.reset(xhat0=np.array([0.3, 0.1, 0.2, 0.0, 0.0]))
    for _ in range(20):
        y_hat = gf.C @ b.estimate()
        np.testing.assert_allclose(a.step_predicted(), b.step(y_hat).copy(), atol=1e-12)


def test_a_correction_after_the_set_point_moved_is_refused(files):
    k = make_kernel(files["aem-dsmc"])
    k.reset()
    k.step_predicted()
    k.set_reference(0.1)
    z = k.zeta.copy()
    assert not k.correct_previous(np.array([0.1, 0.2]))
    np.testing.assert_array_equal(k.zeta, z)


@pytest.mark.parametrize("method, law", CASES)
def test_predicted_steps_and_corrections_allocate_nothing(files, method, law):
    k = make_kernel(files[method], switching=law)
    k.reset()
    y = np.array([0.1, -0.05])

    def late_step(y):
        k.step_predicted()
        k.correct_previous(y)
        k.step(y)

    assert allocated_bytes(late_step, y, 5000) == (0, 0)


# --------------------------------------------------------------------------- disarmed (MAVLink)
def test_hold_output_pins_the_command_and_the_observer_integrates_it_bumplessly(files):
    """Disarmed, the drive applies 0 V: after `hold_output(0)` the kernel is a kernel whose
    state is the same estimate with u = 0, and its next step is that kernel's step."""
    gf = files["aem-dsmc"]
    a, b = make_kernel(gf), make_kernel(gf)
    a.reset()
    y1, y2 = np.array([2e-3, -1e-3]), np.array([2.1e-3, -0.9e-3])
    a.step(y1)
    assert a.u[0] != 0.0
    a.hold_output(0.0)
    assert a.u[0] == 0.0 and a.zeta[-1] == 0.0  # u_r = 0 at a zero set-point
    b.reset(xhat0=a.estimate().copy(), u0_v=0.0)
    np.testing.assert_allclose(b.zeta, a.zeta, atol=1e-12)
    a.step(y2)
    b.step(y2)
    np.testing.assert_allclose(a.estimate(), b.estimate(), atol=1e-9)
    assert a.u[0] == b.u[0]


def test_hold_output_at_a_set_point_pins_the_applied_voltage_not_the_deviation(files):
    k = make_kernel(files["aem-dsmc"])
    k.reset()
    k.set_reference(0.05)
    k.step(np.array([0.0, 0.0]))
    k.hold_output(0.0)
    assert k.u[0] == 0.0 and k.zeta[-1] == pytest.approx(-0.05 * files["aem-dsmc"].u_r_per_m)


@pytest.mark.parametrize("method, law", CASES)
def test_a_disarmed_step_allocates_nothing(files, method, law):
    """What the loop does each disarmed tick: the step, then the command pinned to 0 V."""
    k = make_kernel(files[method], switching=law)
    k.reset()
    y = np.array([0.1, -0.05])

    def disarmed_step(y):
        k.step(y)
        k.hold_output(0.0)

    assert allocated_bytes(disarmed_step, y, 5000) == (0, 0)


def test_set_switching_changes_the_law_between_steps_and_refuses_what_the_method_lacks(files):
    a, b = make_kernel(files["aem-dsmc"], switching="sign"), make_kernel(files["aem-dsmc"], switching="projected")
    a.set_switching("projected")
    for k in (a, b):
        k.reset()
    y = np.array([1e-3, 2e-3])
    for _ in range(50):
        assert a.step(y)[0] == b.step(y)[0]
    assert allocated_bytes(a.step, y, 5000) == (0, 0)  # the new law's step is as allocation-free
    sf = make_kernel(files["sf-smc"])
    with pytest.raises(KernelConfigError, match="not available for sf-smc"):
        sf.set_switching("projected")
    assert sf.switching == "sign"


def test_set_switching_between_steps_keeps_the_state_and_steps_the_new_law(files):
    """The fused step is laid out for one law: switching rebuilds it around the same state, so
    a kernel switched to projected and back steps as one that never left the sign law."""
    a, b = make_kernel(files["aem-dsmc"], switching="sign"), make_kernel(files["aem-dsmc"], switching="sign")
    for k in (a, b):
        k.reset()
    ys = [np.array([1e-3 * np.sin(0.3 * i), 2e-3 * np.cos(0.2 * i)]) for i in range(40)]
    for y in ys[:20]:
        a.step(y)
        b.step(y)
    zeta = a.zeta.copy()
    a.set_switching("projected")
    assert np.array_equal(a.zeta, zeta) and a.switching == "projected"
    a.set_switching("sign")
    assert np.array_equal(a.zeta, zeta)
    for y in ys[20:]:
        assert a.step(y)[0] == b.step(y)[0]
    assert np.array_equal(a.sigma, b.sigma)
