"""Performance of the MPC layer (issue 3, section 5): a benchmark, not a unit test.

Run: ``python -m bench.mpc_perf [--out results/mpc_perf.json]``. Measures, single-threaded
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

import numpy as np


def _single_thread_blas() -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def pct(a, q) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), q))


def main(argv: list[str] | None = None) -> int:
    _single_thread_blas()
    from hcci_mpc import solvers
    from hcci_mpc.bench.qp_set import closed_loop_qps
    from hcci_mpc.bench.scenarios import case_reference
    from hcci_mpc.closed_loop import ELMPlant, run_closed_loop
    from hcci_mpc.experiments import atomic_write_text
    from hcci_mpc.identify import load_default_model
    from hcci_mpc.mpc import LinearMPC
    from hcci_mpc.mpc_config import MPCConfig

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=None)
    ap.add_argument("--cycles", type=int, default=1200)
    args = ap.parse_args(argv)
    model = load_default_model()
    out: dict = {"benchmark": "mpc_perf", "cycles": args.cycles}

    # 1-2. controller step along a closed loop (warm-up run first, then the timed one)
    ref = case_reference(2, args.cycles, seed=0)
    run_closed_loop(ELMPlant(model, seed=0), LinearMPC(model, MPCConfig.paper(2)), ref[:200])
    gc.disable()
    try:
        res = run_closed_loop(ELMPlant(model, seed=0), LinearMPC(model, MPCConfig.paper(2), solver="daqp-direct"), ref)
    finally:
        gc.enable()
    lin_build = res.times_us("t_linearize_us") + res.times_us("t_build_us")
    step = res.times_us("t_step_us")
    out["linearize_build_us"] = {"median": float(np.median(lin_build)), "p99": pct(lin_build, 99)}
    out["step_daqp_us"] = {"median": float(np.median(step)), "p99": pct(step, 99), "max": float(step.max())}
    print(f"linearize + build: median {np.median(lin_build):.1f} us, p99 {pct(lin_build, 99):.1f} us (target median <= 100)")
    print(f"controller step with DAQP: median {np.median(step):.1f} us, p99 {pct(step, 99):.1f} us (target p99 <= 300)")

    # 3. iterations to 1e-6 on the exported closed-loop QPs
    cases = closed_loop_qps(model, 2, args.cycles, mode="hard", seed=0)
    active = [c for c in cases if c.x_star is not None and np.max(c.qp.G @ c.x_star - c.qp.h) > -1e-7]
    its: dict = {}
    for label, subset in (("all", cases), ("active", active)):
        for name in ("dual-gradient-paper", "dual-gradient-fast"):
            n_it = [solvers.solve(c.qp, name, eps_primal=1e-6, eps_gap=1e-6).iterations for c in subset]
            its[f"{name}/{label}"] = {"median": float(np.median(n_it)), "p95": pct(n_it, 95), "max": int(max(n_it)),
                                      "n_qps": len(subset)}
    # the fast method as it runs in the loop: warm-started from the previous cycle's shifted multipliers
    warm, n_it = None, []
    for c in cases:
        s = solvers.solve(c.qp, "dual-gradient-fast", warm_start=warm)
        warm = solvers.WarmStart(None, c.qp.shift_duals(s.y))
        if c in active:
            n_it.append(s.iterations)
    its["dual-gradient-fast-warm/active"] = {"median": float(np.median(n_it)), "p95": pct(n_it, 95), "max": int(max(n_it)),
                                             "n_qps": len(n_it)}
    out["iterations_to_1e-6"] = its
    for k, v in its.items():
        print(f"iterations {k:36s} median {v['median']:7.1f} p95 {v['p95']:8.1f} max {v['max']:6d} ({v['n_qps']} QPs)")

    # 4. OSQP direct (update + warm start) against OSQP through qpsolvers, interleaved A B A B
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
            warm = solvers.WarmStart(c.qp.shift_primal(s.x), c.qp.shift_duals(s.y)) if s.x is not None else None
            t0 = time.perf_counter_ns()
            wrapped.solve(c.qp)
            t_wrapped.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    ratio = float(np.median(t_wrapped) / np.median(t_direct))
    out["osqp_per_cycle_us"] = {"direct_median": float(np.median(t_direct)) / 1e3,
                                "qpsolvers_median": float(np.median(t_wrapped)) / 1e3, "speedup_median": ratio}
    print(f"OSQP per cycle: direct {np.median(t_direct) / 1e3:.1f} us, qpsolvers {np.median(t_wrapped) / 1e3:.1f} us, "
          f"speed-up {ratio:.1f}x (target >= 3x)")

    # 5. agreement table on the QPs with active constraints plus a sample of the rest
    sample = active + [c for c in cases if c not in active][::10]
    table = {}
    for name in solvers.available():
        sess = solvers.get(name).session()
        errs, prs, gaps, st = [], [], [], {}
        for c in sample:
            s = sess.solve(c.qp)
            st[s.status] = st.get(s.status, 0) + 1
            if s.x is not None:
                errs.append(float(np.max(np.abs(s.x - c.x_star))))
                prs.append(s.primal_residual)
                if np.isfinite(s.duality_gap):
                    gaps.append(s.duality_gap)
        table[name] = {"max_abs_x_err": max(errs) if errs else None, "max_primal_residual": max(prs) if prs else None,
                       "max_duality_gap": max(gaps) if gaps else None, "status_counts": st, "n_qps": len(sample)}
        print(f"{name:22s} max|x-x*| {table[name]['max_abs_x_err']:.2e} max residual {table[name]['max_primal_residual']:.2e} "
              f"max gap {table[name]['max_duality_gap'] if gaps else float('nan'):.2e} {st}")
    out["agreement_default_settings"] = table
    if args.out:
        atomic_write_text(args.out, json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
