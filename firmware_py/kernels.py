"""Discrete controller kernels: one class per method, one stacked matvec per step.

Every method's step has the same shape (see firmware_py/realization.py for the semantics):

    sigma = S [zeta; y]                        (the switching variable(s); none for the linear method)
    s     = sign(sigma)  or  clip(sigma / w, -1, 1)   (w: one-step decrement, rho h for the DSMC)
    zeta <- M [zeta; y; s]                     (M = [Phi | Gamma_y | Gamma_s], fused)
    u     = quantize(saturate(zeta[-1] + u_r))  and zeta[-1] = u - u_r   (the observer uses the applied u)

so the hot loop is written once, in `SampledKernel.step`, and the method classes differ in how
they are built, in what they log and in which switching laws they allow. For one switching
variable the law is folded into the matvec (`kernel_parts.StepLayout`). A step allocates
nothing: every operand is a preallocated buffer, every ufunc writes with `out=` either in place
(the very same array: numpy's fast path) or into a buffer that does not overlap its inputs (a
partly overlapping `out=` makes numpy copy, and malloc, per call).

Set-point regulation (Section 5.1): the kernel works in deviations from the equilibrium
(x_r, u_r) = r (x_r_per_m, u_r_per_m) of the gain file; y enters as y - C x_r.
"""

from __future__ import annotations

import numpy as np

from firmware_py.gainfile import GainFile
from firmware_py.kernel_parts import (
    GENERIC,
    NEXT,
    OUT,
    PROJECTED_ONE,
    SIGMA,
    SIGMA_OUT,
    SIGN_ONE,
    W_IN,
    W_S,
    W_Y,
    W_ZY,
    ZETA,
    LateCorrection,
    SetPoint,
    StepLayout,
    SwitchingLaw,
)

SWITCHING_LAWS = ("sign", "projected")
DEFAULT_U_QUANTUM_V = 0.001
"""the voltage command's resolution on the bus (1 mV), see firmware_py.bus.quantize"""


_RINT_MAGIC = 6755399441055744.0
_add, _subtract = np.add, np.subtract
"""ufuncs take `out` positionally on the hot path: the keyword costs ~40 ns a call here"""


class KernelConfigError(ValueError):
    """A kernel option that does not fit the gain file."""


class SampledKernel:
    """The shared allocation-free step; use the per-method subclasses.

    :param switching: "sign" (the paper's discontinuous law) or "projected"
        (s = clip(sigma / (rho h), -1, 1): the implicit discretization of sign, which puts sigma
        exactly on zero in one step once |sigma| <= rho h and removes discretization chattering)
    :param u_max_v: voltage limit, volts (default: the gain file's `limits.u_max_v`)
    :param u_quantum_v: command resolution, volts; 0 disables quantization
    """

    method = ""
    allowed_switching: tuple[str, ...] = ("sign",)

    def __init__(
        self,
        gf: GainFile,
        *,
        switching: str = "sign",
        u_max_v: float | None = None,
        u_quantum_v: float = DEFAULT_U_QUANTUM_V,
    ) -> None:
        if gf.method != self.method:
            raise KernelConfigError(
                f"{type(self).__name__} runs method {self.method!r}, the gain file is {gf.method!r}"
            )
        if switching not in self.allowed_switching:
            raise KernelConfigError(
                f"switching {switching!r} is not available for {self.method}; "
                f"valid: {', '.join(self.allowed_switching)}"
            )
        d = gf.discrete
        self.gain_file = gf
        self.h = gf.h
        self.switching = switching
        self.u_max_v = float(gf.u_max_v if u_max_v is None else u_max_v)
        if not self.u_max_v > 0:
            raise KernelConfigError(f"u_max_v must be > 0 volts, got {u_max_v}")
        self.u_quantum_v = float(u_quantum_v)
        if self.u_quantum_v < 0:
            raise KernelConfigError(f"u_quantum_v must be >= 0 volts, got {u_quantum_v}")
        # the bus codec computes raw = round(v * (1/q)), v = raw / (1/q) with 1/q an integer
        # (firmware_py.bus.codec): the kernel does the same operations, bit for bit
        self._u_inv_quantum = float(round(1.0 / self.u_quantum_v)) if self.u_quantum_v > 0 else 0.0
        nz = d.Phi.shape[0]
        p = d.Gamma_y.shape[1]
        ns = d.Gamma_s.shape[1]
        self.n_zeta, self.n_y, self.n_s = nz, p, ns
        try:
            self._switch = SwitchingLaw(switching, np.asarray(d.switch_width, float))
        except ValueError as e:
            raise KernelConfigError(str(e)) from None
        self._M = np.ascontiguousarray(np.hstack([d.Phi, d.Gamma_y, d.Gamma_s]))
        self._S = np.ascontiguousarray(np.hstack([d.S_zeta, d.S_y])) if ns else np.zeros((0, nz + p))
        self.u = np.zeros(1)
        """the command to send (volts), shape (1,): written in place by every step"""
        self._T_xhat = np.ascontiguousarray(d.T_xhat)
        self.xhat = np.zeros(d.T_xhat.shape[0])
        self._xhat_dev = np.zeros(d.T_xhat.shape[0])
        self._zeta_tmp = np.zeros(nz)
        self._sp = SetPoint(gf, self._T_xhat, nz)
        # late measurements (`step_predicted`, `correct_previous`): y = C T zeta predicts y_k
        # in deviations; the correction carries a late y_k into the state
        self._CT = np.ascontiguousarray(gf.C @ self._T_xhat)
        self._late = LateCorrection(d, nz, p, ns)
        self._s_used = np.zeros(ns)
        self._lay_out()

    def _lay_out(self, zeta: np.ndarray | None = None) -> None:
        """The step's layout for the current switching law (`StepLayout`), its states (holding
        the state `zeta` if given) and the tuple the hot path reads (`_hot`)."""
        self._layout = lay = StepLayout(self._M, self._S, self.n_zeta, self.n_y, self.n_s, self.switching, self._switch)
        self._states = lay.states()
        self._at = self._states[0]
        """the state the next step reads (`kernel_parts.W_IN` ... `W_S`)"""
        self._prev = self._states[-1]
        """the state the last step read: the y it used (`correct_previous`, `last_y`)"""
        if zeta is not None:
            self._at[ZETA][:] = zeta
        # bound `ndarray.dot`, not `np.dot`: the function goes through numpy's
        # __array_function__ dispatch, ~0.24 us a call here (0.42 us against 0.65)
        self._hot = (
            lay.Q.dot,
            lay.kind,
            lay.inv_w,
            self.n_zeta - 1,
            self.u_max_v,
            self._u_inv_quantum,
            self.u,
            self._sp,
        )

    # -- state handling (not on the hot path) -------------------------------------------------
    def reset(self, xhat0: np.ndarray | None = None, u0_v: float = 0.0) -> None:
        """Initial state (5.6: x_hat0 = 0, u0 = 0); x_hat0 in plant coordinates."""
        StepLayout.clear(self._states)
        zeta = self.zeta
        if xhat0 is not None:
            T = self._T_xhat[:, : self.n_zeta - 1]
            zeta[: self.n_zeta - 1] = np.linalg.lstsq(
                T, np.asarray(xhat0, float) - self._sp.x_r_of(self.reference_m), rcond=None
            )[0]
        zeta[-1] = u0_v - self._sp.u_r
        self.u[0] = u0_v

    def set_reference(self, r_m: float) -> None:
        """Move the second mass's set-point to r metres; the state is shifted, not reset.

        Allocation-free, so a ramp may call it every tick.
        """
        self._sp.move(r_m, self.zeta, self._zeta_tmp)

    def set_switching(self, switching: str) -> None:
        """Change the switching law between steps (not on the hot path: a ground station's
        parameter write while disarmed). :raises KernelConfigError: as the constructor does."""
        if switching not in self.allowed_switching:
            raise KernelConfigError(
                f"switching {switching!r} is not available for {self.method}; "
                f"valid: {', '.join(self.allowed_switching)}"
            )
        try:
            self._switch = SwitchingLaw(switching, np.asarray(self.gain_file.discrete.switch_width, float))
        except ValueError as e:
            raise KernelConfigError(str(e)) from None
        self.switching = switching
        self._lay_out(self.zeta.copy())  # the fused step is laid out for one law

    def hold_output(self, u_v: float) -> None:
        """The actuator is off: the drive applies `u_v` (0 V without ENABLE) whatever the law
        says, so after a step the command in the state is pinned to it. The observer then
        integrates the voltage actually applied, and when the law takes over again it starts
        from that voltage on the current estimate (bumpless). Allocation-free."""
        self._at[ZETA][self.n_zeta - 1] = u_v - self._sp.u_r
        self.u[0] = u_v

    @property
    def reference_m(self) -> float:
        """The set-point of the second mass, m."""
        return self._sp.r_m

    @property
    def zeta(self) -> np.ndarray:
        """The controller state [states; u - u_r] (a view; do not write)."""
        return self._at[ZETA]

    @property
    def sigma(self) -> np.ndarray:
        """The switching variable(s) of the last step, shape (n_s,) (a view; do not write)."""
        return self._at[SIGMA]

    # -- the hot path ---------------------------------------------------------------------------
    def step(self, y: np.ndarray | None) -> np.ndarray:
        """One control period: y (2,) in metres, sampled at t_k -> the command (volts) for t_(k+1);
        None when y_k has not come (`step_predicted`).

        Returns `self.u`, the same (1,) buffer every call. Allocates nothing: two numpy calls
        on preallocated buffers (the y deviation into the state's y slot, the matvec of
        `StepLayout`), a choice of the next state by sigma, and the saturation and quantization
        of the one scalar in Python floats (from CPython's float free list, never the
        allocator). What it reads is bound once in `_hot`: an attribute lookup costs as much
        as a numpy store."""
        Q_dot, kind, inv_w, i, u_max, inv_q, u, sp = self._hot
        at = self._at
        if y is None:  # the observer's own output estimate, in deviations: zero innovation
            self._CT.dot(at[ZETA], at[W_Y])
        else:
            _subtract(y, sp.y_r, at[W_Y])
        sp.moved = False
        self._prev = at
        if kind == SIGN_ONE:
            Q_dot(at[W_IN], at[OUT])
            sv = at[SIGMA_OUT].item(0)
            nxt = at[NEXT][2] if sv > 0.0 else at[NEXT][0] if sv < 0.0 else at[NEXT][1]
        elif kind == PROJECTED_ONE:
            Q_dot(at[W_IN], at[OUT])
            x = at[SIGMA_OUT].item(0) * inv_w
            nxt = at[NEXT][2] if x > 1.0 else at[NEXT][0] if x < -1.0 else at[NEXT][1]
        elif kind == GENERIC:
            sigma = at[SIGMA]
            self._S.dot(at[W_ZY], sigma)
            self._switch(sigma, at[W_S])
            Q_dot(at[W_IN], at[OUT])
            nxt = at[NEXT][0]
        else:
            Q_dot(at[W_IN], at[OUT])
            nxt = at[NEXT][0]
        self._at = nxt
        # the actuator: saturate to the drive's limit and quantize to the bus resolution, so
        # that the observer integrates exactly the voltage the drive applies
        zeta_next = nxt[ZETA]
        u_r = sp.u_r
        v = zeta_next.item(i) + u_r
        if v > u_max:
            v = u_max
        elif v < -u_max:
            v = -u_max
        if inv_q > 0.0:
            # round half to even without creating an int (round() would allocate one):
            # adding 1.5 * 2**52 leaves no fraction bits, so IEEE arithmetic rounds for us
            v = ((v * inv_q + _RINT_MAGIC) - _RINT_MAGIC) / inv_q
        u[0] = v
        zeta_next[i] = v - u_r
        return u

    def step_predicted(self) -> np.ndarray:
        """One control period without y_k (it has not arrived): the observer's own
        prediction C x_hat(k|k-1) stands in for it, so the innovation is zero and the
        observer runs open loop for this period instead of taking an old y for a new one.
        If y_k comes later, `correct_previous(y_k)` makes the state what `step(y_k)` would
        have made it. Returns `self.u`; allocation-free."""
        return self.step(None)

    def correct_previous(self, y: np.ndarray) -> bool:
        """The late y_k (2,) m of the last step, which was `step_predicted` (or took a y
        that turned out wrong): add to the state what y_k would have changed,

            zeta(k+1) += Gamma_y (y_k - y_used) + Gamma_s (s(sigma_k) - s_used),
            sigma_k = sigma_used + S_y (y_k - y_used)

        which is exact, because the update is linear in (y, s) for a given zeta(k). The
        command u(k+1) in the state is left alone: it has been sent, and the observer must
        integrate the voltage actually applied. Must come before the next `set_reference`
        (returns False and changes nothing if the set-point moved since the step) and before
        the next step (after it the correction would have to pass through a sign).
        Allocation-free."""
        if self._sp.moved:
            return False
        prev = self._prev
        sigma = self.sigma
        s_used = prev[W_S]
        if s_used is None:  # fused step: s is not stored, it is the law of the sigma it used
            s_used = self._s_used
            self._switch(sigma, s_used)
        self._late.apply(y, self._sp.y_r, prev[W_Y], s_used, sigma, self._switch, self._at[ZETA], self._zeta_tmp)
        return True

    def last_y(self, out: np.ndarray) -> np.ndarray:
        """The y (2,) m the last step used (measured, or predicted, or corrected) into `out`."""
        _add(self._prev[W_Y], self._sp.y_r, out)
        return out

    def estimate(self) -> np.ndarray:
        """x_hat (5,) in plant coordinates (deviation + the set-point's x_r), into `self.xhat`.

        For a kernel stepped at t_(k-1) this is the estimate for t_k (the observers are
        one-step predictors). Allocation-free; used by the logs, not by the control law.
        """
        self._T_xhat.dot(self._at[ZETA], self._xhat_dev)
        _add(self._xhat_dev, self._sp.x_r, self.xhat)
        return self.xhat


class AemDsmcKernel(SampledKernel):
    """Method 3, the proposed controller: observer (3) + DSMC (12)-(13), gains from the AEM."""

    method = "aem-dsmc"
    allowed_switching = SWITCHING_LAWS


class SfSmcKernel(SampledKernel):
    """Method 1: SF-SMC (32)-(34) on the Luenberger observer (31); sign only (the low-pass
    filter of (34) is itself the paper's remedy for chattering)."""

    method = "sf-smc"


class LqrSmoKernel(SampledKernel):
    """Method 2: LQR (39) on the sliding mode observer (35)-(37); s = sign(y - x_bar2), or its
    projection with width R_s h."""

    method = "lqr-smo"
    allowed_switching = SWITCHING_LAWS


class PolePlacementKernel(SampledKernel):
    """Method 4: linear u = -K x_hat on the Luenberger observer (31); nothing switches."""

    method = "pole-placement"
    allowed_switching = ("sign", "projected")  # accepted and meaningless: there is no sigma


KERNELS: dict[str, type[SampledKernel]] = {
    k.method: k for k in (AemDsmcKernel, SfSmcKernel, LqrSmoKernel, PolePlacementKernel)
}


def make_kernel(gf: GainFile, **options) -> SampledKernel:
    """The kernel for the gain file's method."""
    return KERNELS[gf.method](gf, **options)
