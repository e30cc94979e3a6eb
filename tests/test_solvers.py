"""Every solver against an exact one on closed-loop QPs; the dual methods on random QPs; failure statuses."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcci_mpc import solvers
from hcci_mpc.qp import ERROR, INFEASIBLE, MAX_ITER, QP, SOLVED, Solution, WarmStart
from hcci_mpc.solvers import Backend

# accurate settings for the agreement test (each solver's own names), and the x tolerance
# (relative to max(1, |x*|_inf)) that those settings promise
ACCURATE = {
    "dual-gradient-fast": dict(eps_primal=1e-7, eps_gap=1e-7),  # the gap has a roundoff floor ~ rho * 1e-12
    "osqp-direct": dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000),
    "qpsolvers-osqp": dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000),
    "qpsolvers-proxqp": dict(eps_abs=1e-10),
}
TOL_X = {"daqp-direct": 1e-9, "qpsolvers-daqp": 1e-9, "qpsolvers-quadprog": 1e-9, "casadi-qpoases": 1e-9, "casadi-daqp": 1e-9}
DEFAULT_TOL_X = 1e-4  # interior-point and first-order methods at the settings above
CAN_CERTIFY_INFEASIBILITY = {
    "dual-gradient-fast",
    "daqp-direct",
    "osqp-direct",
    "qpsolvers-osqp",
    "qpsolvers-clarabel",
    "qpsolvers-proxqp",
    "qpsolvers-piqp",
    "casadi-qpoases",
    "casadi-daqp",
}
ALL = solvers.available()
PAPER_METHODS = ("dual-gradient-paper", "compiled-dual-gradient-paper")  # slow by design: judged on truthfulness


def rel_err(x, x_star):
    return np.max(np.abs(x - x_star)) / max(1.0, np.max(np.abs(x_star)))


def test_qp_sets_have_active_constraints_and_exact_solutions(hard_qps, soft_qps):
    assert len(hard_qps) >= 200
    assert all(c.status_star == SOLVED for c in hard_qps + soft_qps)
    n_rmax = sum(c.qp.active(c.x_star).get("x_max", 0) > 0 for c in hard_qps)
    assert n_rmax >= 50  # the Rmax rows of case 2 are active in many of them


@pytest.mark.parametrize("name", [s for s in ALL if s not in PAPER_METHODS])
def test_solver_agrees_with_exact_on_hard_closed_loop_qps(name, hard_qps):
    sess = solvers.get(name).session(**ACCURATE.get(name, {}))
    tol = TOL_X.get(name, DEFAULT_TOL_X)
    worst, solved = 0.0, 0
    for c in hard_qps:
        sol = sess.solve(c.qp)
        assert sol.status in (SOLVED, MAX_ITER), (name, sol.status, sol.message)
        if sol.status == SOLVED:
            solved += 1
            worst = max(worst, rel_err(sol.x, c.x_star))
            assert sol.primal_residual <= 1e-5, (name, sol.primal_residual)
    assert solved >= 0.98 * len(hard_qps), (name, solved)
    assert worst <= tol, (name, worst)


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_METHODS)
def test_paper_method_is_truthful_on_hard_closed_loop_qps(hard_qps, name):
    """The baseline is slow (sublinear); where it says solved it must be right, else say max_iterations."""
    for c in hard_qps[::6]:
        sol = solvers.solve(c.qp, name, eps_primal=1e-7, eps_gap=1e-7, max_iter=20000)
        assert sol.status in (SOLVED, MAX_ITER)
        if sol.status == SOLVED:
            assert sol.primal_residual <= 1e-7 and rel_err(sol.x, c.x_star) <= 1e-3
        else:
            assert sol.iterations == 20000
        if np.max(c.qp.G @ c.x_star - c.qp.h) < -1e-7:  # no constraint active: zero multipliers are optimal
            assert sol.status == SOLVED


@pytest.mark.parametrize("name", [s for s in ALL if s not in PAPER_METHODS])
def test_solver_agrees_with_exact_on_soft_qps(name, soft_qps):
    sess = solvers.get(name).session(**ACCURATE.get(name, {}))
    tol = TOL_X.get(name, DEFAULT_TOL_X)
    for c in soft_qps:
        sol = sess.solve(c.qp)
        assert sol.status == SOLVED, (name, sol.status, sol.message)
        assert rel_err(sol.x, c.x_star) <= tol, (name, rel_err(sol.x, c.x_star))


def test_paper_method_reports_its_budget_truthfully_on_soft_qps(soft_qps):
    for c in soft_qps[:5]:
        sol = solvers.solve(c.qp, "dual-gradient-paper", max_iter=2000)
        if sol.status == SOLVED:
            assert sol.primal_residual <= 1e-6 and rel_err(sol.x, c.x_star) < 1e-3
        else:
            assert sol.status == MAX_ITER and sol.iterations == 2000


def test_infeasible_qps_are_flagged(infeasible_qps):
    labelled = [c for c in infeasible_qps if c.status_star == INFEASIBLE]
    assert len(labelled) >= 10
    for name in ALL:
        for c in labelled:
            sol = solvers.get(name).solve(c.qp, **({"max_iter": 3000} if name == "dual-gradient-paper" else {}))
            assert sol.status != SOLVED, name
            if name in CAN_CERTIFY_INFEASIBILITY:
                assert sol.status == INFEASIBLE, (name, sol.status, sol.message)


def random_feasible_qp(seed, n, m, active):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    P = M @ M.T + 0.1 * np.eye(n)
    G = rng.normal(size=(m, n))
    x0 = rng.normal(size=n)
    slack = np.where(rng.random(m) < active, 0.0, rng.exponential(1.0, m))
    q = rng.normal(size=n) * 5
    return QP(P, q, G, G @ x0 + slack)


@settings(max_examples=60, deadline=None, derandomize=True)  # the same examples on every run
@given(st.integers(0, 2**31 - 1), st.integers(1, 12), st.integers(1, 40), st.floats(0.0, 0.6))
def test_dual_methods_on_random_strictly_convex_qps(seed, n, m, active):
    qp = random_feasible_qp(seed, n, m, active)
    ref = solvers.solve(qp, "daqp-direct")
    assert ref.status == SOLVED
    for name, cap in (("dual-gradient-fast", 200000), ("dual-gradient-paper", 3000)):  # the paper's when it converges
        sol = solvers.solve(qp, name, eps_primal=1e-9, eps_gap=1e-9, max_iter=cap)
        assert sol.status in (SOLVED, MAX_ITER)
        if name == "dual-gradient-fast":
            assert sol.status == SOLVED  # the improved method always gets there
        if sol.status == SOLVED:
            assert sol.primal_residual <= 1e-9 * 10
            assert abs(sol.objective - ref.objective) <= 1e-6 * max(1.0, abs(ref.objective))
            assert np.all(sol.y >= 0)


def test_fixed_iteration_mode_runs_exactly_k(hard_qps):
    c = next(c for c in hard_qps if c.qp.active(c.x_star).get("x_max", 0))
    for k in (1, 5, 50):
        sol = solvers.solve(c.qp, "dual-gradient-fast", fixed_iterations=k)
        assert sol.iterations == k and sol.status in (SOLVED, MAX_ITER)
    errs = [rel_err(solvers.solve(c.qp, "dual-gradient-fast", fixed_iterations=k).x, c.x_star) for k in (5, 50, 500)]
    assert errs[2] <= errs[0]


@pytest.mark.slow
def test_fast_method_needs_far_fewer_iterations_than_the_paper_on_active_qps(hard_qps):
    act = [c for c in hard_qps if sum(v for v in c.qp.active(c.x_star).values()) > 0][:40]
    paper = [solvers.solve(c.qp, "dual-gradient-paper").iterations for c in act]
    fast = [solvers.solve(c.qp, "dual-gradient-fast").iterations for c in act]
    gpad = [solvers.solve(c.qp, "dual-gradient-fast", polish=False).iterations for c in act]
    assert np.median(paper) >= 5 * np.median(fast)
    assert np.median(paper) > np.median(gpad) > np.median(fast)  # each ingredient helps


def test_warm_start_from_shifted_duals_helps_the_fast_method(hard_qps):
    seq = [c for c in hard_qps if c.qp.active(c.x_star).get("x_max", 0)][:60]
    cold = [solvers.solve(c.qp, "dual-gradient-fast", polish=False).iterations for c in seq]
    warm = []
    for prev, c in zip(seq, seq[1:]):
        y0 = prev.qp.shift_duals(solvers.solve(prev.qp, "daqp-direct").y)
        warm.append(solvers.solve(c.qp, "dual-gradient-fast", warm_start=WarmStart(None, y0), polish=False).iterations)
    assert np.median(warm) < np.median(cold[1:])


def test_osqp_session_update_matches_cold_solve(hard_qps):
    sess = solvers.get("osqp-direct").session(eps_abs=1e-9, eps_rel=1e-9)
    for c in hard_qps[:30]:
        a = sess.solve(c.qp)
        b = solvers.solve(c.qp, "osqp-direct", eps_abs=1e-9, eps_rel=1e-9)
        assert a.status == b.status == SOLVED
        assert rel_err(a.x, b.x) < 1e-5


def test_unknown_solver_lists_the_available_ones():
    with pytest.raises(solvers.SolverNotFound) as exc:
        solvers.get("gurobi-by-hand")
    for name in ("dual-gradient-paper", "dual-gradient-fast", "daqp-direct"):
        assert name in str(exc.value)


@pytest.mark.parametrize(
    "behaviour, message",
    [
        (lambda qp, **kw: (_ for _ in ()).throw(RuntimeError("boom")), "RuntimeError: boom"),
        (lambda qp, **kw: None, "returned None"),
        (lambda qp, **kw: Solution(np.full(qp.n, np.nan), SOLVED), "non-finite"),
        (lambda qp, **kw: Solution(np.zeros(qp.n + 1), SOLVED), "misshaped"),
    ],
)
def test_solver_failures_become_an_error_status(behaviour, message):
    qp = random_feasible_qp(0, 3, 4, 0.2)
    sol = Backend("broken", behaviour).solve(qp)
    assert sol.status == ERROR and message in sol.message and sol.x is None
