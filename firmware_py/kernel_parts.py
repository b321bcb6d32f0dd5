"""The parts of a controller kernel around its one fused matvec (`kernels.SampledKernel`): the
switching law, the set-point and the exact correction for a late measurement.

Each is allocation-free after construction (every operand a preallocated buffer, every ufunc
`out=` into a buffer that is not among its inputs) and is held by the kernel, which owns the
state; they are apart so that each idea is written once and can be read on its own.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from firmware_py.gainfile import GainFile
from firmware_py.realization import Discrete


class SwitchingLaw:
    """s = sign(sigma) (the paper), or its projection s = clip(sigma / w, -1, 1) with w the
    one-step decrement of sigma (rho h for the DSMC): the implicit discretization of sign,
    which puts sigma exactly on zero in one step once |sigma| <= w."""

    __slots__ = ("law", "inverse_width", "_scaled", "_lo", "_ones", "_minus_ones")

    def __init__(self, law: str, width: np.ndarray) -> None:
        """`width`: the one-step decrement of each switching variable, shaped as sigma
        ((ns,) for one kernel, (ns, B) for a batch of B)."""
        width = np.ascontiguousarray(width, dtype=float)
        self.law = law
        if law == "projected" and not np.all(width > 0):
            raise ValueError(f"projected switching needs a positive one-step width, got {width}")
        self.inverse_width = 1.0 / width if law == "projected" else np.zeros_like(width)
        self._scaled = np.zeros_like(width)
        self._lo = np.zeros_like(width)
        self._ones = np.ones_like(width)  # arrays, not Python floats: a scalar operand is
        self._minus_ones = -np.ones_like(width)  # converted to a fresh 0-d array on every call

    def __call__(self, sigma: np.ndarray, out: np.ndarray) -> None:
        if self.law == "sign":
            np.sign(sigma, out=out)
        else:
            np.multiply(sigma, self.inverse_width, out=self._scaled)
            np.maximum(self._scaled, self._minus_ones, out=self._lo)
            np.minimum(self._lo, self._ones, out=out)


class SetPoint:
    """The set-point r (m) of the second mass (Section 5.1) and the equilibrium it implies:
    x_r = r x_r_per_m, u_r = r u_r_per_m, y_r = C x_r. The kernel works in deviations from
    (x_r, u_r); moving r shifts the controller state by the equilibrium's change."""

    __slots__ = (
        "r_m",
        "y_r",
        "x_r",
        "u_r",
        "moved",
        "_u_r_per_m",
        "_x_r_per_m",
        "_y_r_per_m",
        "_shift_per_m",
        "_shift",
        "_dr",
        "_r_y",
        "_r_x",
    )

    def __init__(self, gf: GainFile, T_xhat: np.ndarray, n_zeta: int) -> None:
        self.r_m = 0.0
        self._x_r_per_m = gf.x_r_per_m.copy()
        self._u_r_per_m = gf.u_r_per_m
        self._y_r_per_m = gf.C @ self._x_r_per_m
        # the state shift of one metre of set-point: x_r in the controller's coordinates, u_r
        T = T_xhat[:, : n_zeta - 1]
        self._shift_per_m = np.append(np.linalg.lstsq(T, self._x_r_per_m, rcond=None)[0], gf.u_r_per_m)
        self.y_r = np.zeros(len(self._y_r_per_m))
        self.x_r = np.zeros(len(self._x_r_per_m))
        self.u_r = 0.0
        self.moved = False
        """the set-point moved since the last step (a late correction is then refused)"""
        self._shift = np.zeros(n_zeta)
        self._dr = np.zeros(n_zeta)
        self._r_y = np.zeros(len(self.y_r))
        self._r_x = np.zeros(len(self.x_r))

    def x_r_of(self, r_m: float) -> np.ndarray:
        """x_r for a set-point r (allocates; not for the loop)."""
        return self._x_r_per_m * r_m

    def move(self, r_m: float, zeta: np.ndarray, zeta_tmp: np.ndarray) -> None:
        """Move to r metres, shifting `zeta` in place (zeta_tmp is scratch of its shape)."""
        dr = float(r_m) - self.r_m
        if dr == 0.0:
            return
        # same-shape operands only: a broadcast (6,) * (1,) leaves numpy's fast path and
        # allocates an iterator
        self._dr.fill(dr)
        np.multiply(self._shift_per_m, self._dr, out=self._shift)
        np.subtract(zeta, self._shift, out=zeta_tmp)
        np.copyto(zeta, zeta_tmp)
        self.r_m = float(r_m)
        self._r_y.fill(self.r_m)
        np.multiply(self._y_r_per_m, self._r_y, out=self.y_r)
        self._r_x.fill(self.r_m)
        np.multiply(self._x_r_per_m, self._r_x, out=self.x_r)
        self.u_r = self._u_r_per_m * self.r_m
        self.moved = True


class LateCorrection:
    """What a late y_k would have changed in the state after a step that went without it:

        zeta(k+1) += Gamma_y (y_k - y_used) + Gamma_s (s(sigma_k) - s_used),
        sigma_k = sigma_used + S_y (y_k - y_used)

    exact, because the update is linear in (y, s) for a given zeta(k). The command element
    of the state is left alone: it has been sent, and the observer must integrate the voltage
    actually applied."""

    __slots__ = (
        "_Gamma_y",
        "_Gamma_s",
        "_S_y",
        "_u_index",
        "_wy",
        "_dy",
        "_delta",
        "_delta_s",
        "_sum",
        "_sig_d",
        "_sigma",
        "_s",
        "_ds",
        "_n_s",
    )

    def __init__(self, d: Discrete, n_zeta: int, n_y: int, n_s: int) -> None:
        self._Gamma_y = np.ascontiguousarray(d.Gamma_y)
        self._Gamma_s = np.ascontiguousarray(d.Gamma_s)
        self._S_y = np.ascontiguousarray(d.S_y) if n_s else np.zeros((0, n_y))
        self._u_index = n_zeta - 1
        self._n_s = n_s
        self._wy, self._dy = np.zeros(n_y), np.zeros(n_y)
        self._delta, self._delta_s, self._sum = np.zeros(n_zeta), np.zeros(n_zeta), np.zeros(n_zeta)
        self._sig_d, self._sigma, self._s, self._ds = (np.zeros(n_s) for _ in range(4))

    def apply(
        self,
        y: np.ndarray,
        y_r: np.ndarray,
        w_y_used: np.ndarray,
        s_used: np.ndarray,
        sigma: np.ndarray,
        switch: SwitchingLaw,
        zeta: np.ndarray,
        zeta_tmp: np.ndarray,
    ) -> None:
        """Fold the late `y` (m) into `zeta` in place; the step's record of what it used (its
        y deviation `w_y_used`, its `s_used` and `sigma`) becomes what y_k gives."""
        np.subtract(y, y_r, out=self._wy)
        np.subtract(self._wy, w_y_used, out=self._dy)
        np.dot(self._Gamma_y, self._dy, out=self._delta)
        if self._n_s:
            np.dot(self._S_y, self._dy, out=self._sig_d)
            np.add(sigma, self._sig_d, out=self._sigma)
            switch(self._sigma, self._s)
            np.subtract(self._s, s_used, out=self._ds)
            np.dot(self._Gamma_s, self._ds, out=self._delta_s)
            np.add(self._delta, self._delta_s, out=self._sum)
            np.copyto(self._delta, self._sum)
            np.copyto(sigma, self._sigma)
            np.copyto(s_used, self._s)
        self._delta[self._u_index] = 0.0
        np.add(zeta, self._delta, out=zeta_tmp)
        np.copyto(zeta, zeta_tmp)
        np.copyto(w_y_used, self._wy)


LINEAR, SIGN_ONE, PROJECTED_ONE, GENERIC = range(4)
"""how a kernel's step is laid out (`StepLayout.kind`)"""

W_IN, ZETA, W_Y, OUT, SIGMA_OUT, NEXT, SIGMA, W_ZY, W_S = range(9)
"""the fields of a step state (`StepLayout.states`): what the matvec reads (W_IN), the state
zeta and the y slot in it, what the matvec writes (OUT: the other buffer) and the sigma it
writes there, the states it can lead to (NEXT), the sigma of the step that made this state
(SIGMA), and, for the generic layout only, [zeta; y] and the s slot"""


class StepLayout:
    """How one step is computed, with as few numpy calls as the switching law allows.

    The step is zeta+ = Phi zeta + Gamma_y y + Gamma_s s, sigma = S [zeta; y]. Every numpy call
    costs ~0.4-0.7 us of CPython dispatch here, far more than its arithmetic, so for one
    switching variable (every method but the SMO's two) the law is written as the piecewise
    linear map it is, and every piece is computed by one stacked matvec over w = [zeta; y; 1]:

        sign       Q = [S 0; L -Gs; L 0; L +Gs]          -> sigma, and zeta+ for s = -1, 0, +1
        projected  Q = [S 0; L -Gs; L + Gs S / w 0; L +Gs] -> sigma, and zeta+ saturated low,
                                                             unsaturated, saturated high
        none       Q = [L 0]                             -> zeta+

    with L = [Phi | Gamma_y]. The step then only picks, by sigma, which piece is the next state:
    one matvec and no add. Each piece lands in the other buffer as a region [zeta+ | y | 1]
    (Q writes 0 into the y slot and exactly 1 into the constant), so the next step's w is that
    region, contiguous, with no copy; its y slot is filled by the next step. The matvec is
    28 x 9 for sign and projected, against 7 x 8 for sigma and one piece, and costs 60 ns more
    (0.47 against 0.41 us here): its dispatch, not its 252 multiplies, is the price.
    `SwitchingLaw` stays the declaration of the law (the batch kernel, the late correction and
    the SMO's two variables use it as arrays); the piecewise form is its exact equivalent, up
    to the rounding of a different summation order (tests/test_kernels.py compares with a plain
    implementation of the law to 1e-12).

    The SMO's two switching variables (GENERIC) are computed as written: sigma = S [zeta; y],
    s = law(sigma), zeta+ = M [zeta; y; s].
    """

    __slots__ = ("kind", "Q", "inv_w", "_nz", "_p", "_ns", "_regions")

    def __init__(self, M: np.ndarray, S: np.ndarray, nz: int, p: int, ns: int, law: str, switch: SwitchingLaw) -> None:
        L = M[:, : nz + p]
        self._nz, self._p, self._ns = nz, p, ns
        self.inv_w = 0.0
        if ns > 1:
            self.kind, self._regions = GENERIC, 1
            self.Q = np.ascontiguousarray(M)
            return
        gs = M[:, nz + p :].sum(axis=1) if ns == 1 else np.zeros(nz)
        if ns == 0:
            self.kind, pieces = LINEAR, [(L, 0.0)]
        elif law == "sign":
            self.kind, pieces = SIGN_ONE, [(L, -1.0), (L, 0.0), (L, 1.0)]
        else:
            self.inv_w = float(switch.inverse_width[0])
            self.kind = PROJECTED_ONE
            pieces = [(L, -1.0), (L + np.outer(gs, S[0]) * self.inv_w, 0.0), (L, 1.0)]
        n = nz + p + 1
        rows = [np.hstack([S, np.zeros((ns, 1))])] if ns else []
        for Lr, s in pieces:
            region = np.zeros((n, n))
            region[:nz, : nz + p] = Lr
            region[:nz, -1] = s * gs
            region[-1, -1] = 1.0  # the constant: 0 * w + 1 * 1, exactly 1
            rows.append(region)
        self._regions = len(pieces)
        self.Q = np.ascontiguousarray(np.vstack(rows))

    def states(self) -> list[list[Any]]:
        """The step states of two buffers used in turn, the first state of buffer 0 first.

        A state is a list indexed by W_IN ... W_S. A step reads one state's W_IN and writes
        the whole other buffer, whose states are the state's NEXT (by region: s = -1, the
        middle piece, s = +1; one for the linear and generic layouts), so no output of the
        matvec is ever one of its inputs."""
        nz, p, ns, R = self._nz, self._p, self._ns, self._regions
        by_buffer: list[tuple[np.ndarray, list[list[Any]]]] = []
        sigma = np.zeros(ns)  # the generic layout's sigma: not in its buffers, one for both
        for _ in range(2):
            if self.kind == GENERIC:
                b = np.zeros(nz + p + ns)
                by_buffer.append((b, [[b, b[:nz], b[nz : nz + p], None, None, None, sigma, b[: nz + p], b[nz + p :]]]))
                continue
            n = nz + p + 1
            b = np.zeros(ns + R * n)
            sts: list[list[Any]] = []
            for r in range(R):
                o = ns + r * n
                b[o + n - 1] = 1.0
                sts.append([b[o : o + n], b[o : o + nz], b[o + nz : o + nz + p], None, None, None, b[:ns], None, None])
            by_buffer.append((b, sts))
        for i, (_, sts) in enumerate(by_buffer):
            other, other_sts = by_buffer[i ^ 1]
            for st in sts:
                st[OUT] = other_sts[0][ZETA] if self.kind == GENERIC else other
                st[SIGMA_OUT] = other_sts[0][SIGMA]  # the next states' sigma, bound for the hot path
                st[NEXT] = other_sts
        return by_buffer[0][1] + by_buffer[1][1]

    @staticmethod
    def clear(states: list[list[Any]]) -> None:
        """Every buffer to zero, the constants of the fused layout to one."""
        for st in states:
            st[ZETA][:] = 0.0
            st[W_Y][:] = 0.0
            st[SIGMA][:] = 0.0
            if st[W_S] is not None:
                st[W_S][:] = 0.0
