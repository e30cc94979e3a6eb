"""The non-condensed QP: the same optimum as the paper's condensed QP (hard and soft, with an output offset and a
back-off), O(N) nonzeros, and its controller verified on its own rows and the hard bounds."""

from __future__ import annotations

import numpy as np
import pytest

from hcci_mpc.bench.settings import bench_config
from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.control.sparse_mpc import SparseLinearMPC
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.problem.sparse import LinearizedSparseQP
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
from hcci_mpc.sim.plants import make_plant
from hcci_mpc.solvers import exact_solve
from hcci_mpc.solvers.sparse_qpsolvers import solve_sparse

Z0 = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2])


@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("mode", ["hard", "soft"])
@pytest.mark.parametrize("n", [3, 12])
def test_the_sparse_qp_has_the_condensed_qps_optimum(model, case, mode, n):
    cfg = bench_config(case, n, max(1, n - 1)).replace(mode=mode)  # Nu < Ny: no move past Nu
    R = horizon_windows(get_case(case).reference(n + 2, 0), n)[0]
    rng = np.random.default_rng(case)
    d2, margin = 0.05 * rng.normal(size=6), 0.01 * np.abs(rng.normal(size=6))
    qc = LinearizedQP(model, cfg).build(Z0, U_NOMINAL, R, d2, margin)
    qs, _ = LinearizedSparseQP(model, cfg).build_timed(Z0, U_NOMINAL, R, d2, margin)
    xc, status = exact_solve(qc)
    sol = solve_sparse(qs, "piqp", None, eps_abs=1e-10, eps_rel=1e-10)
    assert status == "solved" and sol.status == "solved" and sol.primal_residual <= 1e-7
    x = sol.x[: qs.n_cond]
    assert qs.n_cond == qc.n and np.max(np.abs(x[: qc.n_du] - xc[: qc.n_du])) <= 1e-5
    J, J_star = qc.objective(x), qc.objective(xc)
    assert -1e-9 <= (J - J_star) / max(1.0, abs(J_star)) <= 1e-6  # optimal (an interior point leaves slacks ~1e-10, x 1e4)
    assert abs(qs.objective(sol.x) - J) <= 1e-10 * max(1.0, abs(qs.const))  # one objective: its constant too
    assert qc.primal_residual(x) <= 1e-6  # the sparse solution is feasible for the condensed rows


def test_the_sparse_qp_grows_linearly_with_the_horizon(model):
    nnz = {}
    for n in (6, 12, 24, 48):
        qs, _ = LinearizedSparseQP(model, bench_config(2, n)).build_timed(Z0, U_NOMINAL, np.tile([2.9, -7.0], (n, 1)))
        nnz[n] = qs.A.nnz + qs.G.nnz + qs.P.nnz
    assert nnz[48] / nnz[24] == pytest.approx(2.0, rel=0.05) and nnz[12] / nnz[6] == pytest.approx(2.0, rel=0.1)


def test_the_sparse_controller_runs_a_closed_loop_within_the_hard_bounds(model):
    cfg = bench_config(1, 6)
    ctrl = SparseLinearMPC(model, cfg, lambda qp, warm: solve_sparse(qp, "clarabel", warm))
    res = run_closed_loop(make_plant("elm", model, cfg, 0), ctrl, get_case(1).reference(40, 0))
    assert np.all(res.u >= np.asarray(cfg.u_min) - 1e-9) and np.all(res.u <= np.asarray(cfg.u_max) + 1e-9)
    assert res.counters["fallback_hold"] == 0 and all(i["verified"] for i in res.infos if i["status"] == "solved")
    assert sum(i["status"] == "solved" for i in res.infos) >= 38


def test_a_sparse_solver_failure_is_a_status():
    import scipy.sparse as sp

    from hcci_mpc.qp import SparseQP

    bad = SparseQP(
        sp.eye(2, format="csc"),
        np.zeros(2),
        sp.csc_matrix((1, 2)),
        np.ones(1),
        sp.csc_matrix((0, 2)),
        np.zeros(0),
        -np.ones(2),
        np.ones(2),
        2,
    )
    sol = solve_sparse(bad, "clarabel")  # 0 x = 1: infeasible
    assert sol.status != "solved" and sol.x is None
