"""Benchmark of the AEM synthesis: bound vs (alpha, eps1/eps2), Algorithm 1, the fast search.

    python -m tools.gains_bench [OUT_DIR]        (default bench-out/)

Prints a table and writes OUT_DIR/gains_bench.json and OUT_DIR/gains_bench_bound.png. Every
bound reported is the independent check's b (gains.certificate), never the solver's objective;
a point the check rejects counts as an SDP solved but carries no bound. Timings are wall-clock
on this machine and belong here, not in tests. `run_benchmark(out_dir) -> dict` is the entry
point for `dsmc bench`.
"""
from __future__ import annotations

import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from plant_sim.model import PAPER_MODEL as M

SWEEP_ALPHAS = np.round(np.linspace(0.04, 0.8, 20), 4)
SWEEP_RATIOS = np.logspace(-3, 0.5, 15)


def _pt(p) -> dict | None:
    if p is None:
        return None
    return {"alpha": p.alpha, "eps1_over_eps2": p.ratio, "bound": p.bound, "status": p.status}


def _setting(name: str, c1: float, c2: float, mu: float, u_max: float = 1.0, objective: str = "bound", **kw):
    from gains.aem_lmi import LmiOptions
    return {"name": name, "c1": c1, "c2": c2, "mu": mu, "u_max": u_max, "objective": objective,
            "opts": lambda free=False: LmiOptions(c1=c1, c2=c2, mu=mu, u_max=u_max, objective=objective,
                                                  free_ratio=free and c2 == 0, **kw)}


def _run_searches(st: dict, with_sweep: bool) -> dict:
    from gains.search import Evaluator, algorithm1, fast_search, polish, sweep
    out: dict = {k: v for k, v in st.items() if k != "opts"}
    t0 = time.perf_counter()
    ev = Evaluator(M.A, M.B, M.C, st["opts"](), fallback=None)
    a1 = algorithm1(ev)
    out["alg1"] = {"n_sdp": a1.n_sdp, "wall_s": time.perf_counter() - t0, "declared": _pt(a1.declared),
                   "best_visited": _pt(a1.best), "steps": a1.extra}
    t0 = time.perf_counter()
    evf = Evaluator(M.A, M.B, M.C, st["opts"](free=True), fallback=None)
    fs = fast_search(evf)
    out["fast"] = {"n_sdp": fs.n_sdp, "wall_s": time.perf_counter() - t0, "best": _pt(fs.best),
                   "alpha_max": fs.extra.get("alpha_max"), "ratio_free_in_sdp": st["c2"] == 0}
    out["_fast_solution"] = fs.best
    if fs.best is not None:
        t0 = time.perf_counter()
        pol = polish(M.A, M.B, M.C, fs.best.solution.K, fs.best.solution.L, st["opts"](), fs.best.alpha)
        out["fast_polish"] = {"n_sdp_extra": pol["n_sdp"] if pol else 7, "wall_s": time.perf_counter() - t0,
                              "bound": pol["bound"] if pol else None, "alpha": pol["alpha"] if pol else None}
    if with_sweep:
        t0 = time.perf_counter()
        evs = Evaluator(M.A, M.B, M.C, st["opts"](), fallback=None)
        sw = sweep(evs, SWEEP_ALPHAS, SWEEP_RATIOS)
        out["sweep"] = {"n_sdp": sw.n_sdp, "wall_s": time.perf_counter() - t0, "best": _pt(sw.best),
                        "alphas": SWEEP_ALPHAS.tolist(), "ratios": SWEEP_RATIOS.tolist(),
                        "bound_grid": [[p.bound for p in sw.points[i * len(SWEEP_RATIOS):(i + 1) * len(SWEEP_RATIOS)]]
                                       for i in range(len(SWEEP_ALPHAS))],
                        "n_rejected_by_check": sum(1 for p in sw.points if p.status == "optimal" and not p.certified)}
    return out


def _paper_gains(c2_values: list[float]) -> dict:
    from gains.aem_lmi import analyse_fixed_gains
    from gains.certificate import c2_limit, check_certificate, ultimate_bound_lower
    from gains.disturbance_bounds import XI_Y_BOUND_M
    from gains.paper import K_AEM, L_AEM, MU_AEM
    res = {"eig_ctrl_max_re": float(np.linalg.eigvals(M.A - M.B @ K_AEM).real.max()),
           "eig_obs_min_re": float(np.linalg.eigvals(M.A - L_AEM @ M.C).real.min()),
           "printed_b": 0.00301, "printed_b_with_sqrt": math.sqrt(0.00301),
           "lower_bound_mu_0.0016": ultimate_bound_lower(M.A, M.B, M.C, K_AEM, L_AEM, math.sqrt(MU_AEM)),
           "lower_bound_xi_0.0088": ultimate_bound_lower(M.A, M.B, M.C, K_AEM, L_AEM, 0.0088),
           "lower_bound_28": ultimate_bound_lower(M.A, M.B, M.C, K_AEM, L_AEM, XI_Y_BOUND_M), "analysis": [],
           "c2_max_alpha_0": c2_limit(M.A, M.B, M.C, K_AEM, L_AEM, 0.0)["c2_max"],
           "c2_max_alpha_0.25": c2_limit(M.A, M.B, M.C, K_AEM, L_AEM, 0.25)["c2_max"]}
    for c2 in c2_values:
        for mu in (MU_AEM,):
            for alpha in (0.01, 0.25):
                a = analyse_fixed_gains(M.A, M.B, M.C, K_AEM, L_AEM, alpha, c1=0.012, c2=c2, mu=mu)
                row = {"alpha": alpha, "c2": c2, "mu": mu, "statuses": a["statuses"]}
                if "P2" in a:
                    rep = check_certificate(M.A, M.B, M.C, K_AEM, L_AEM, a["P2"], a["P3"], alpha=alpha, eps1=a["eps1"],
                                            eps2=a["eps2"], c1=0.012, c2=c2, mu=mu)
                    row.update(check_ok=rep.ok, lambda_max_W=rep.lambda_max_W, check_bound=rep.bound,
                               solver_bound=a.get("bound_solver"))
                res["analysis"].append(row)
    return res


def _plot(sw: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    grid = np.array([[np.nan if b is None else b for b in row] for row in sw["bound_grid"]], float)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    A, R = np.meshgrid(sw["alphas"], sw["ratios"], indexing="ij")
    pc = ax1.pcolormesh(R, A, np.log10(grid), shading="nearest", cmap="viridis")
    ax1.set_xscale("log")
    ax1.set_xlabel("eps1/eps2")
    ax1.set_ylabel("alpha (1/s)")
    ax1.set_title("log10 certified b (blank: infeasible or rejected)")
    fig.colorbar(pc, ax=ax1)
    for i, a in enumerate(sw["alphas"]):
        if i % 4 == 0:
            ax2.loglog(sw["ratios"], grid[i], marker="o", ms=3, label=f"alpha = {a:g}")
    ax2.set_xlabel("eps1/eps2")
    ax2.set_ylabel("certified b")
    ax2.set_title("u_max = 1 V, c1 = 0.012, c2 = 0, mu from (28)")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_benchmark(out_dir: str | Path = "bench-out") -> dict:
    """Run the gains benchmark, print a table, write JSON and PNG into out_dir; returns the results."""
    from gains.certificate import ultimate_bound_lower
    from gains.disturbance_bounds import c2_for_c1
    from gains.search import mu_for
    warnings.filterwarnings("ignore")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mu = mu_for()
    tight = c2_for_c1(1e-5)
    settings = [
        (_setting("paper c1, bound objective", 0.012, 0.0, mu, objective="bound"), True),
        (_setting("paper c1, trace objective (25)", 0.012, 0.0, mu, objective="trace"), False),
        (_setting(f"tight c1 = 1e-5, c2 = {tight.c2:.3g}", 1e-5, tight.c2, mu, objective="bound"), False),
    ]
    results: dict = {"mu": mu, "u_max_v": 1.0, "settings": []}
    for st, with_sweep in settings:
        print(f"... {st['name']}", file=sys.stderr, flush=True)
        r = _run_searches(st, with_sweep)
        best = r.pop("_fast_solution")
        if best is not None:
            r["fast"]["lower_bound_any_certificate"] = ultimate_bound_lower(
                M.A, M.B, M.C, best.solution.K, best.solution.L, math.sqrt(mu))
            r["fast"]["K"] = best.solution.K.tolist()
            r["fast"]["L_norm"] = float(np.linalg.norm(best.solution.L, 2))
        results["settings"].append(r)
    print("... paper gains (40)", file=sys.stderr, flush=True)
    results["paper_40"] = _paper_gains([0.0, tight.c2])
    s0 = results["settings"][0]
    if "sweep" in s0 and s0["fast"]["best"] and s0["sweep"]["best"]:
        results["fast_vs_sweep"] = {"sdp_ratio": s0["sweep"]["n_sdp"] / s0["fast"]["n_sdp"],
                                    "fast_b": s0["fast"]["best"]["bound"], "sweep_b": s0["sweep"]["best"]["bound"],
                                    "fast_at_least_as_good": s0["fast"]["best"]["bound"] <= s0["sweep"]["best"]["bound"] * 1.001}
        _plot(s0["sweep"], out_dir / "gains_bench_bound.png")
    (out_dir / "gains_bench.json").write_text(json.dumps(results, indent=1, default=float) + "\n")
    _print_table(results)
    return results


def _b(p):
    return "-" if not p or p.get("bound") is None else f"{p['bound']:.4g} (a={p['alpha']:.3g}, r={p['eps1_over_eps2']:.3g})"


def _print_table(res: dict) -> None:
    print(f"{'setting':38s} | {'search':6s} | {'SDPs':>5s} | {'wall s':>6s} | certified b (alpha, eps1/eps2)")
    print("-" * 110)
    for s in res["settings"]:
        a1 = s["alg1"]
        print(f"{s['name']:38s} | alg1   | {a1['n_sdp']:5d} | {a1['wall_s']:6.2f} | declared {_b(a1['declared'])}; "
              f"best visited {_b(a1['best_visited'])}")
        f = s["fast"]
        print(f"{'':38s} | fast   | {f['n_sdp']:5d} | {f['wall_s']:6.2f} | {_b(f['best'])}")
        if s.get("fast_polish"):
            fp = s["fast_polish"]
            bb = "-" if fp["bound"] is None else f"{fp['bound']:.4g} (a={fp['alpha']:.3g})"
            print(f"{'':38s} | +polish| {fp['n_sdp_extra']:5d} | {fp['wall_s']:6.2f} | {bb}  (same K, L re-certified)")
        if "sweep" in s:
            w = s["sweep"]
            print(f"{'':38s} | sweep  | {w['n_sdp']:5d} | {w['wall_s']:6.2f} | {_b(w['best'])} "
                  f"({w['n_rejected_by_check']} optimal but rejected by the check)")
    if "fast_vs_sweep" in res:
        fv = res["fast_vs_sweep"]
        print(f"fast vs sweep: {fv['sdp_ratio']:.1f}x fewer SDPs, b {fv['fast_b']:.4g} vs {fv['sweep_b']:.4g}")
    p = res["paper_40"]
    print(f"paper (40): any ultimate bound >= {p['lower_bound_mu_0.0016']:.4g} at mu = 0.0016 "
          f"(printed 0.00301, sqrt 0.0549); >= {p['lower_bound_28']:.4g} with xi_y of (28)")
    print(f"  a certificate (18) for (40) is impossible for c2 >= {p['c2_max_alpha_0']:.3g} (any alpha) and for "
          f"c2 >= {p['c2_max_alpha_0.25']:.3g} at alpha = 0.25 of 5.4")
    for row in p["analysis"]:
        v = "no values" if "check_ok" not in row else \
            f"check {'CERTIFIED' if row['check_ok'] else 'REJECTED'} (lambda_max W = {row['lambda_max_W']:.2e})"
        print(f"  analysis SDP alpha={row['alpha']}, c2={row['c2']:.3g}: {row['statuses']} -> {v}")


if __name__ == "__main__":
    run_benchmark(sys.argv[1] if len(sys.argv) > 1 else "bench-out")
