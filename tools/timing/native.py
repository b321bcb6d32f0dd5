"""The C references of the bench: the kernel's step and the sleep-and-spin loop, in C, compiled
at run time with the system's C compiler and called through ctypes.

Why: a figure of our Python kernel or loop means little without the machine's own limit beside
it. Nothing is generated into the tree: the source is here, the shared object goes to a
temporary folder that `Native.close()` removes. Without a compiler every C figure is skipped
with the reason (`compile_native` returns it).
"""
from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass

import numpy as np

C_SOURCE = r"""
#define _GNU_SOURCE
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static const double RINT_MAGIC = 6755399441055744.0;  /* 1.5 * 2**52, as firmware_py/kernels.py */

static inline int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* The step of firmware_py/kernels.py, written plainly: sigma = S [zeta; y]; s = sign(sigma)
   or clip(sigma / w, -1, 1); zeta+ = M [zeta; y; s]; saturate and quantize the command. */
typedef struct {
    int nz, p, ns, law;
    double *M, *S, *inv_w;
    double u_max, inv_q;
    double *w[2];
    int cur;
    double u;
} kernel_t;

void *dsmc_new(int nz, int p, int ns, int law, const double *M, const double *S, const double *inv_w,
               double u_max, double inv_q) {
    kernel_t *k = calloc(1, sizeof(kernel_t));
    int n = nz + p + ns;
    k->nz = nz; k->p = p; k->ns = ns; k->law = law; k->u_max = u_max; k->inv_q = inv_q;
    k->M = malloc(sizeof(double) * nz * n); memcpy(k->M, M, sizeof(double) * nz * n);
    k->S = malloc(sizeof(double) * (ns ? ns : 1) * (nz + p)); memcpy(k->S, S, sizeof(double) * ns * (nz + p));
    k->inv_w = malloc(sizeof(double) * (ns ? ns : 1)); memcpy(k->inv_w, inv_w, sizeof(double) * ns);
    k->w[0] = calloc(n, sizeof(double)); k->w[1] = calloc(n, sizeof(double));
    return k;
}

void dsmc_free(void *h) {
    kernel_t *k = h;
    free(k->M); free(k->S); free(k->inv_w); free(k->w[0]); free(k->w[1]); free(k);
}

double dsmc_step(void *h, const double *y) {
    kernel_t *k = h;
    int nz = k->nz, p = k->p, ns = k->ns, n = nz + p + ns, i, j;
    double *w = k->w[k->cur], *wn = k->w[k->cur ^ 1];
    for (i = 0; i < p; i++) w[nz + i] = y[i];
    for (i = 0; i < ns; i++) {
        double sg = 0.0, s;
        for (j = 0; j < nz + p; j++) sg += k->S[i * (nz + p) + j] * w[j];
        if (k->law == 0) s = (sg > 0.0) - (sg < 0.0);
        else { s = sg * k->inv_w[i]; if (s > 1.0) s = 1.0; else if (s < -1.0) s = -1.0; }
        w[nz + p + i] = s;
    }
    for (i = 0; i < nz; i++) {
        double a = 0.0;
        for (j = 0; j < n; j++) a += k->M[i * n + j] * w[j];
        wn[i] = a;
    }
    double v = wn[nz - 1];
    if (v > k->u_max) v = k->u_max; else if (v < -k->u_max) v = -k->u_max;
    if (k->inv_q > 0.0) v = ((v * k->inv_q + RINT_MAGIC) - RINT_MAGIC) / k->inv_q;
    wn[nz - 1] = v;
    k->cur ^= 1;
    k->u = v;
    return v;
}

/* n steps on the same y, timed inside C: ns for all of them */
int64_t dsmc_run(void *h, const double *y, int64_t n) {
    volatile double sink = 0.0;
    int64_t t0 = now_ns();
    for (int64_t i = 0; i < n; i++) sink += dsmc_step(h, y);
    return now_ns() - t0;
}

/* The bare sleep-and-spin loop of tools/timing/spin.py: sleep to d_k - spin, spin to d_k;
   lateness = wake - d_k; deadlines already passed are skipped, never caught up. */
int64_t spin_loop(double rate_hz, int64_t ticks, int64_t spin_ns, int64_t t0, int64_t *deadline,
                  int64_t *lateness, int64_t *skipped) {
    /* t0: the first deadline, on the firmware's grid (firmware_py/rt/clock.py grid_start) */
    int64_t h = (int64_t)(1e9 / rate_hz + 0.5), k = 0;
    for (int64_t i = 0; i < ticks; i++) {
        int64_t d = t0 + k * h, wake_at = d - spin_ns;
        if (wake_at > now_ns()) {
            struct timespec ts = {wake_at / 1000000000LL, wake_at % 1000000000LL};
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        }
        int64_t t = now_ns();
        while (t < d) t = now_ns();
        deadline[i] = d; lateness[i] = t - d;
        k++;
        int64_t sk = 0;
        if (t >= t0 + k * h) { int64_t kn = (t - t0) / h + 1; sk = kn - k; k = kn; }
        skipped[i] = sk;
    }
    return ticks;
}
"""


def find_compiler() -> str | None:
    """The system C compiler: $CC, else cc, gcc or clang on PATH."""
    cands = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for c in cands:
        path = shutil.which(c)
        if path:
            return path
    return None


@dataclass
class Native:
    """A compiled copy of `C_SOURCE` (ctypes handle, library path, compiler used)."""

    lib: ctypes.CDLL
    path: str
    compiler: str
    _dir: str

    def close(self) -> None:
        shutil.rmtree(self._dir, ignore_errors=True)


def compile_native() -> Native | str:
    """Compile `C_SOURCE` with -O2 into a temporary folder; the library, or why not (a string)."""
    cc = find_compiler()
    if cc is None:
        return "no C compiler on this machine (set CC, or install cc/gcc/clang)"
    d = tempfile.mkdtemp(prefix="dsmc-bench-c-")
    src, so = os.path.join(d, "ref.c"), os.path.join(d, "ref.so")
    with open(src, "w") as f:
        f.write(C_SOURCE)
    # -O2 without -ffast-math: the quantization's rounding trick needs IEEE arithmetic
    r = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", so, src], capture_output=True, text=True)
    if r.returncode != 0:
        shutil.rmtree(d, ignore_errors=True)
        return f"{cc} failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}"
    return Native(declare(ctypes.CDLL(so)), so, cc, d)


def declare(lib: ctypes.CDLL) -> ctypes.CDLL:
    """The C signatures, declared once for every loader of the library (the bench, spin.py)."""
    p, i64, dbl = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
    lib.dsmc_new.restype = p
    lib.dsmc_new.argtypes = [ctypes.c_int] * 4 + [p, p, p, dbl, dbl]
    lib.dsmc_free.argtypes = [p]
    lib.dsmc_step.restype = dbl
    lib.dsmc_step.argtypes = [p, p]
    lib.dsmc_run.restype = i64
    lib.dsmc_run.argtypes = [p, p, i64]
    lib.spin_loop.restype = i64
    lib.spin_loop.argtypes = [dbl, i64, i64, i64, p, p, p]
    return lib


class CKernel:
    """The C step for a kernel's matrices (regulation to the origin, as the bench runs it).

    :param kernel: a `firmware_py.kernels.SampledKernel` (its M, S, law, limits are read)."""

    def __init__(self, native: Native, kernel) -> None:
        self._lib = native.lib
        self._keep = [np.ascontiguousarray(kernel._M), np.ascontiguousarray(kernel._S if kernel.n_s else np.zeros(1)),
                      np.ascontiguousarray(kernel._switch.inverse_width if kernel.n_s else np.zeros(1))]
        M, S, inv_w = self._keep
        law = 0 if kernel.switching == "sign" else 1
        self._h = self._lib.dsmc_new(kernel.n_zeta, kernel.n_y, kernel.n_s, law, M.ctypes.data, S.ctypes.data,
                                     inv_w.ctypes.data, kernel.u_max_v, kernel._u_inv_quantum)

    def step(self, y: np.ndarray) -> float:
        """One step through ctypes (the call costs more than the step: for equality tests)."""
        ya = np.ascontiguousarray(y, float)  # kept alive across the call
        return self._lib.dsmc_step(self._h, ya.ctypes.data)

    def run_ns(self, y: np.ndarray, n: int) -> int:
        """ns that n steps on y take, timed inside C."""
        ya = np.ascontiguousarray(y, float)
        return int(self._lib.dsmc_run(self._h, ya.ctypes.data, n))

    def close(self) -> None:
        if self._h:
            self._lib.dsmc_free(self._h)
            self._h = None
