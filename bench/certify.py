"""Certified fixed iteration count of the dual gradient methods in C (a benchmark, not a unit test).

Run: ``python -m hcci_mpc.bench.certify [--cycles 600] [--out results/certified_k.json]``.

On the QPs of the seeded closed loops of cases 1, 2 and 3 (the bench's problem, 600 cycles each), hard
and soft (the soft QP at every state), without the hard QPs that are infeasible: the smallest K such that
``compiled-dual-gradient-fast`` with exactly K iterations, started cold (the worst case) and warm (from
the previous cycle's shifted multipliers, as in the loop), reaches subopt_qp <= 1e-4 and violation <= 1e-5
on every QP; the same for the paper's method (its iterations to the stopping rule); the C solve time
at K (median, p99) beside compiled DAQP's. K is searched by doubling, then bisection, on every QP.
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
from hcci_mpc.io import atomic_write_text  # noqa: E402
from hcci_mpc.model.identify import load_default_model  # noqa: E402
from hcci_mpc.problem.condense import LinearizedQP  # noqa: E402
from hcci_mpc.qp import QP, WarmStart  # noqa: E402
from hcci_mpc.sim.qp_set import QPCase, closed_loop_qps  # noqa: E402
from hcci_mpc.solvers import exact_solve  # noqa: E402

from .run import bench_config  # noqa: E402

SUBOPT, VIOLATION = 1e-4, 1e-5
FAST = "compiled-dual-gradient-fast"


def qp_sets(cycles: int) -> dict[str, list[QPCase]]:
    """Hard and soft QP sets of the three cases (feasible ones with their exact optima)."""
    model = load_default_model()
    daqp = solvers.get("daqp-direct").session_factory()
    out: dict[str, list[QPCase]] = {}
    for case in (1, 2, 3):
        cfg = bench_config(case)
        hard = closed_loop_qps(model, case, cycles, session=daqp, exact=exact_solve, seed=0, config=cfg)
        out[f"case{case}-hard"] = [c for c in hard if c.x_star is not None]
        soft_at = LinearizedQP(model, cfg.replace(mode="soft"))
        soft = []
        for c in hard:
            qp = soft_at.build(c.z, c.u_prev, c.reference)
            x, st = exact_solve(qp)
            soft.append(QPCase(qp, c.z, c.u_prev, c.reference, x, st))
        out[f"case{case}-soft"] = [c for c in soft if c.x_star is not None]
    return out


def _passes(qp: QP, x_star: np.ndarray, x: np.ndarray | None) -> bool:
    if x is None or not np.all(np.isfinite(x)):
        return False
    J_star = qp.objective(x_star) - qp.const
    sub = (qp.objective(x) - qp.const - J_star) / max(abs(J_star), 1e-9)
    return bool(sub <= SUBOPT and qp.primal_residual(x) <= VIOLATION)


def _all_pass(cases: list[QPCase], K: int, warm: bool) -> bool:
    w = None
    for c in cases:
        sol = solvers.solve(c.qp, FAST, warm_start=w, fixed_iterations=K)
        assert c.x_star is not None  # the sets keep QPs with an exact optimum only
        if not _passes(c.qp, c.x_star, sol.x):
            return False
        if warm:
            w = WarmStart(None, None if sol.y is None else c.qp.shift_duals(sol.y))
    return True


def certified_k(cases: list[QPCase], warm: bool, k_max: int = 1 << 16) -> int | None:
    """The smallest K (doubling, then bisection) at which every QP passes; None if not within k_max."""
    lo, hi = 0, 1
    while not _all_pass(cases, hi, warm):
        lo, hi = hi, hi * 2
        if hi > k_max:
            return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if _all_pass(cases, mid, warm) else (mid, hi)
    return hi


def _times(cases: list[QPCase], name: str, **settings: Any) -> dict[str, float]:
    """C solve times [us] of a buffer session on each QP (after a warm-up), gc off."""
    t = []
    gc.disable()
    try:
        for c in cases:
            P, G, q, h = (np.ascontiguousarray(a, dtype=float).copy() for a in (c.qp.P, c.qp.G, c.qp.q, c.qp.h))
            session = solvers.get(name).buffer_session_factory(**settings)(P, G, q, h, blocks=c.qp.blocks, n_du=c.qp.n_du)
            session.solve(None)
            t0 = time.perf_counter_ns()
            session.solve(None)
            t.append((time.perf_counter_ns() - t0) / 1e3)
    finally:
        gc.enable()
    return {"median": float(np.median(t)), "p99": float(np.percentile(t, 99))}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=600)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    sets = qp_sets(args.cycles)
    everything = [c for cs in sets.values() for c in cs]
    doc: dict[str, Any] = {"criteria": {"subopt_qp": SUBOPT, "violation": VIOLATION}, "n_qps": {k: len(v) for k, v in sets.items()}}
    per_set = {k: {"cold": certified_k(v, False), "warm": certified_k(v, True)} for k, v in sets.items()}
    K_cold = max((d["cold"] or 1 << 30) for d in per_set.values())
    K_warm = max((d["warm"] or 1 << 30) for d in per_set.values())
    paper_its = [solvers.solve(c.qp, "compiled-dual-gradient-paper").iterations for c in everything]
    doc.update(
        {
            "per_set": per_set,
            "K_cold": K_cold,
            "K_warm": K_warm,
            "paper_iterations": {"median": float(np.median(paper_its)), "max": int(max(paper_its))},
            "time_us": {
                "fast_at_K_cold": _times(everything, FAST, fixed_iterations=K_cold),
                "fast_at_K_warm_budget": _times(everything, FAST, fixed_iterations=K_warm),
                "daqp_buffers": _times(everything, "daqp-direct"),
            },
        }
    )
    print(json.dumps(doc, indent=1))
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    return doc


if __name__ == "__main__":
    main()
