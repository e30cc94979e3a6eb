"""Performance of the MPC layer (issue 3, section 5): a benchmark, not a unit test.

Run: ``python -m hcci_mpc.bench.mpc_perf [--out results/mpc_perf.json]``. Measures, single-threaded
BLAS, garbage collector off, after a warm-up:

* linearize + build the QP (median, p99) along a case-2 closed loop;
* the whole controller step with DAQP (median, p99);
* iterations of dual-gradient-paper against dual-gradient-fast to 1e-6 primal residual and
  relative gap on the exported closed-loop QPs (all, and those with an active constraint);
* OSQP per cycle: the direct fast path (setup once, update + warm start) against OSQP
  through qpsolvers, timed interleaved on the same QP sequence, as a ratio;
* the per-solver agreement table (max |x - x*|, residuals) against the exact solver.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from hcci_mpc import solvers  # noqa: E402
from hcci_mpc.control.linear_mpc import LinearMPC  # noqa: E402
from hcci_mpc.io import atomic_write_text  # noqa: E402
from hcci_mpc.model.elm import ELM  # noqa: E402
from hcci_mpc.model.identify import load_default_model  # noqa: E402
from hcci_mpc.problem.cases import get_case  # noqa: E402
from hcci_mpc.qp import WarmStart  # noqa: E402
from hcci_mpc.sim.closed_loop import run_closed_loop  # noqa: E402
from hcci_mpc.sim.plants import make_plant  # noqa: E402
from hcci_mpc.sim.qp_set import QPCase, closed_loop_qps  # noqa: E402


def pct(a: Any, q: float) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), q))


def controller_step(model: ELM, cycles: int) -> dict[str, Any]:
    """1-2. Linearize + build and the whole step with DAQP along a case-2 closed loop (after a warm-up run)."""
    case = get_case(2)
    cfg, ref = case.config(), case.reference(cycles, seed=0)
    daqp = solvers.get("daqp-direct").session_factory()
    run_closed_loop(make_plant("elm", model, cfg, 0), LinearMPC(model, cfg, daqp), ref[:200])
    gc.disable()
    try:
        res = run_closed_loop(make_plant("elm", model, cfg, 0), LinearMPC(model, cfg, daqp), ref)
    finally:
        gc.enable()
    lin_build = res.times_us("t_linearize_us") + res.times_us("t_build_us")
    step = res.times_us("t_step_us")
    print(f"linearize + build: median {np.median(lin_build):.1f} us, p99 {pct(lin_build, 99):.1f} us (target median <= 100)")
    print(f"controller step with DAQP: median {np.median(step):.1f} us, p99 {pct(step, 99):.1f} us (target p99 <= 300)")
    return {
        "linearize_build_us": {"median": float(np.median(lin_build)), "p99": pct(lin_build, 99)},
        "step_daqp_us": {"median": float(np.median(step)), "p99": pct(step, 99), "max": float(step.max())},
    }


def _iteration_stats(n_it: list[int]) -> dict[str, Any]:
    return {"median": float(np.median(n_it)), "p95": pct(n_it, 95), "max": int(max(n_it)), "n_qps": len(n_it)}


def iterations_to_tolerance(cases: list[QPCase], active: list[QPCase]) -> dict[str, Any]:
    """3. Iterations of the two dual methods to 1e-6 on the exported QPs (cold, and the fast one warm)."""
    its: dict[str, Any] = {}
    for label, subset in (("all", cases), ("active", active)):
        for name in ("dual-gradient-paper", "dual-gradient-fast"):
            its[f"{name}/{label}"] = _iteration_stats([solvers.solve(c.qp, name, eps_primal=1e-6, eps_gap=1e-6).iterations for c in subset])
    # the fast method as it runs in the loop: warm-started from the previous cycle's shifted multipliers
    warm, n_it = None, []
    for c in cases:
        s = solvers.solve(c.qp, "dual-gradient-fast", warm_start=warm)
        warm = WarmStart(None, None if s.y is None else c.qp.shift_duals(s.y))
        if c in active:
            n_it.append(s.iterations)
    its["dual-gradient-fast-warm/active"] = _iteration_stats(n_it)
    for k, v in its.items():
        print(f"iterations {k:36s} median {v['median']:7.1f} p95 {v['p95']:8.1f} max {v['max']:6d} ({v['n_qps']} QPs)")
    return its


def osqp_direct_vs_qpsolvers(cases: list[QPCase]) -> dict[str, float]:
    """4. OSQP direct (update + warm start) against OSQP through qpsolvers, interleaved A B A B."""
    direct = solvers.get("osqp-direct").session()
    wrapped = solvers.get("qpsolvers-osqp")
    t_direct, t_wrapped = [], []
    warm = None
    gc.disable()
    try:
        for c in cases:
            t0 = time.perf_counter_ns()
            s = direct.solve(c.qp, warm)
            t_direct.append(time.perf_counter_ns() - t0)
            warm = c.qp.next_warm_start(s)
            t0 = time.perf_counter_ns()
            wrapped.solve(c.qp)
            t_wrapped.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    ratio = float(np.median(t_wrapped) / np.median(t_direct))
    print(
        f"OSQP per cycle: direct {np.median(t_direct) / 1e3:.1f} us, qpsolvers {np.median(t_wrapped) / 1e3:.1f} us, "
        f"speed-up {ratio:.1f}x (target >= 3x)"
    )
    return {
        "direct_median": float(np.median(t_direct)) / 1e3,
        "qpsolvers_median": float(np.median(t_wrapped)) / 1e3,
        "speedup_median": ratio,
    }


def agreement(sample: list[QPCase]) -> dict[str, Any]:
    """5. Every solver at its defaults against the exact solution: max |x - x*|, residual, gap, statuses."""
    table = {}
    for name in solvers.available():
        sess = solvers.get(name).session()
        errs, prs, gaps = [], [], []
        st: dict[str, int] = {}
        for c in sample:
            s = sess.solve(c.qp)
            st[s.status] = st.get(s.status, 0) + 1
            if s.x is not None and c.x_star is not None:
                errs.append(float(np.max(np.abs(s.x - c.x_star))))
                prs.append(s.primal_residual)
                if np.isfinite(s.duality_gap):
                    gaps.append(s.duality_gap)
        table[name] = {
            "max_abs_x_err": max(errs) if errs else None,
            "max_primal_residual": max(prs) if prs else None,
            "max_duality_gap": max(gaps) if gaps else None,
            "status_counts": st,
            "n_qps": len(sample),
        }
        print(
            f"{name:22s} max|x-x*| {max(errs, default=float('nan')):.2e} max residual {max(prs, default=float('nan')):.2e} "
            f"max gap {max(gaps, default=float('nan')):.2e} {st}"
        )
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=None)
    ap.add_argument("--cycles", type=int, default=1200)
    args = ap.parse_args(argv)
    model = load_default_model()
    out: dict[str, Any] = {"benchmark": "mpc_perf", "cycles": args.cycles, **controller_step(model, args.cycles)}
    cases = closed_loop_qps(model, 2, args.cycles, session=solvers.get("daqp-direct").session_factory(), exact=solvers.exact_solve, seed=0)
    active = [c for c in cases if c.x_star is not None and np.max(c.qp.G @ c.x_star - c.qp.h) > -1e-7]
    out["iterations_to_1e-6"] = iterations_to_tolerance(cases, active)
    out["osqp_per_cycle_us"] = osqp_direct_vs_qpsolvers(cases)
    out["agreement_default_settings"] = agreement(active + [c for c in cases if c not in active][::10])
    if args.out:
        atomic_write_text(args.out, json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
