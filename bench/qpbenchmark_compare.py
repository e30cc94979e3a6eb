"""qpbenchmark's success rates on the exported test set beside the bench's own on the same problems (a benchmark).

``python -m hcci_mpc.bench.qpbenchmark_compare DIR [--out FILE.json]``: DIR is a folder written by ``hcci-mpc
qp-export --format qpbenchmark`` in which qpbenchmark has run (``DIR/results/hcci_mpc_qps.csv``). For each solver
both know, at its default settings: qpbenchmark's success rate per settings group (``found`` and within that
group's primal / dual / gap tolerances, read from its CSV with its own tolerance definitions), and the bench's
truth test on the same problems (status ``solved``, violation <= 1e-5, subopt_qp <= 1e-4 against the stored exact
solution), once cold (each problem alone, as qpbenchmark runs them) and once warm-started, cycle after cycle of each
closed loop, from the previous cycle's solution (as the bench runs them, though unshifted: the exported problems
carry no row blocks to shift by).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc import solvers
from hcci_mpc.io import write_json
from hcci_mpc.qp import QP, SOLVED, WarmStart

from .settings import TRUTH_SUBOPT, TRUTH_VIOLATION

#: qpbenchmark's solver name -> the bench's backend for it.
BACKENDS = {"daqp": "daqp-direct", "osqp": "osqp-direct", "clarabel": "qpsolvers-clarabel", "proxqp": "qpsolvers-proxqp",
            "piqp": "qpsolvers-piqp", "quadprog": "qpsolvers-quadprog"}  # fmt: skip
#: qpbenchmark 2.7's validation tolerances per settings group (primal, dual, gap), from its TestSet.define_tolerances.
TOLERANCES = {"default": 1.0, "low_accuracy": 1e-3, "mid_accuracy": 1e-6, "high_accuracy": 1e-9}


def _problems(folder: Path) -> list[tuple[str, QP, np.ndarray, float]]:
    """(name, the QP as the bench holds it (box rows back in G), x*, J*) of every solved problem, in cycle order."""
    out = []
    for path in sorted((folder / "problems").glob("*.npz")):
        with np.load(path, allow_pickle=False) as f:
            for i, name in enumerate(f["names"]):
                if str(f["status_star"][i]) != "solved":
                    continue
                n = f["q"][i].shape[0]
                eye = np.eye(n)
                lb, ub = f["lb"][i], f["ub"][i]
                rows = [f["G"][i], eye[np.isfinite(ub)], -eye[np.isfinite(lb)]]
                h = [f["h"][i], ub[np.isfinite(ub)], -lb[np.isfinite(lb)]]
                qp = QP(f["P"][i], f["q"][i], np.vstack(rows), np.concatenate(h), n_du=9)
                out.append((str(name), qp, f["x_star"][i], float(f["objective_star"][i])))
    return out


def _bench_success(probs: list[tuple[str, QP, np.ndarray, float]], backend: str, warm: bool) -> float:
    session: Any = None
    ok, prev, start = 0, "", None
    for name, qp, _x_star, J_star in probs:
        series = name.rsplit("_", 1)[0]
        if series != prev:  # a new closed loop: no warm start across loops
            session, start, prev = solvers.get(backend).session_factory()(), None, series
        sol = session.solve(qp, start if warm else None)
        if sol.x is not None:
            sub = (qp.objective(sol.x) - J_star) / max(abs(J_star), 1e-9)
            ok += int(sol.status == SOLVED and qp.primal_residual(sol.x) <= TRUTH_VIOLATION and sub <= TRUTH_SUBOPT)
            start = WarmStart(x=sol.x, y=sol.y)
    return ok / len(probs)


def _qpbenchmark_success(folder: Path) -> dict[str, dict[str, float]]:
    with open(folder / "results" / "hcci_mpc_qps.csv") as fh:
        rows = list(csv.DictReader(fh))
    out: dict[str, dict[str, float]] = {}
    for settings, tol in TOLERANCES.items():
        for solver in sorted({r["solver"] for r in rows}):
            rs = [r for r in rows if r["solver"] == solver and r["settings"] == settings]
            if rs:
                good = [
                    r["found"] == "True" and all(float(r[k] or "inf") <= tol for k in ("primal_residual", "dual_residual", "duality_gap"))
                    for r in rs
                ]
                out.setdefault(solver, {})[settings] = float(np.mean(good))
    return out


def compare(folder: Path) -> dict[str, Any]:
    probs = _problems(folder)
    theirs = _qpbenchmark_success(folder)
    rows = {}
    for solver, backend in BACKENDS.items():
        if solver in theirs and backend in solvers.registry():
            rows[solver] = {
                "qpbenchmark": theirs[solver],
                "bench_cold": _bench_success(probs, backend, False),
                "bench_warm": _bench_success(probs, backend, True),
            }
    return {
        "problems_with_an_exact_solution": len(probs),
        "truth": {"violation": TRUTH_VIOLATION, "subopt_qp": TRUTH_SUBOPT},
        "solvers": rows,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    doc = compare(a.dir)
    write_json(a.out or a.dir / "success_compared.json", doc)
    for s, r in doc["solvers"].items():
        q = r["qpbenchmark"]
        print(f"{s:9s} qpbenchmark default {q.get('default', float('nan')):.3f} high {q.get('high_accuracy', float('nan')):.3f} | "
              f"bench truth cold {r['bench_cold']:.3f} warm {r['bench_warm']:.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
