"""NMPC (IPOPT on the nonlinear ELM): against brute force and multistart, statuses, closed loop."""

import itertools

import numpy as np
import pytest

from hcci_mpc.control.nmpc import NMPCProblem, NonlinearMPC, multistart
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.plants import ELMPlant

Z = np.array([2.9, -7.0, 35.0, 3.4, 31.0, 1.2])
U = np.array([22.0, -110.0, 320.0])


def brute_force(problem, z, u_prev, R, n=21):
    """Grid over the increment box (Nu = 1), keeping only points that satisfy every constraint."""
    lo, hi = problem.lbx[:3], problem.ubx[:3]
    best, arg = np.inf, None
    for du in itertools.product(*(np.linspace(a, b, n) for a, b in zip(lo, hi))):
        du = np.array(du)
        if problem.violation(du, z, u_prev, R) > 0:
            continue
        J = problem.objective(du, z, u_prev, R)
        if J < best:
            best, arg = J, du
    return best, arg


@pytest.mark.parametrize("case", [1, 2])
def test_nmpc_is_at_least_as_good_as_brute_force(model, case):
    cfg = get_case(case).config(n_y=2, n_u=1)
    prob = NMPCProblem(model, cfg)
    R = np.tile([3.1, -5.0], (2, 1))
    sol = prob.solve(Z, U, R)
    assert sol.status == "solved"
    J_bf, _ = brute_force(prob, Z, U, R)
    assert sol.objective <= J_bf + 1e-9 * abs(J_bf)
    assert prob.violation(sol.x[:3], Z, U, R) <= 1e-8
    assert abs(prob.objective(sol.x[:3], Z, U, R) - sol.objective) <= 1e-9 * max(1, abs(sol.objective))


def test_multistart_finds_no_better_local_minimum(model):
    prob = NMPCProblem(model, get_case(2).config())
    R = np.tile([3.15, -4.5], (3, 1))
    ms = multistart(prob, Z, U, R, n_starts=6, seed=1)
    assert ms["base_status"] == "solved"
    assert ms["best_objective"] >= ms["base_objective"] - 1e-6 * abs(ms["base_objective"])


def test_infeasible_hard_nmpc_reports_a_status_and_the_controller_falls_back(model):
    cfg = get_case(2).config(y_min=(3.5, -14.0), x_max=(2.0,))
    prob = NMPCProblem(model, cfg)
    sol = prob.solve(Z, U, np.tile([3.52, -6.0], (3, 1)))
    assert sol.status in ("infeasible", "error", "max_iterations") and sol.status != "solved"
    ctrl = NonlinearMPC(model, cfg)
    u, info = ctrl.step(Z, U, [3.52, -6.0])
    assert info["fallback"] in ("soft", "hold") and np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max)


def test_nmpc_controller_in_closed_loop_respects_limits(model):
    ref = get_case(2).reference(120, seed=0)
    res = run_closed_loop(ELMPlant(model, seed=0), NonlinearMPC(model, get_case(2).config()), ref)
    cfg = get_case(2).config()
    assert res.statuses() == {"solved": 120}
    assert np.all(res.u >= np.array(cfg.u_min)) and np.all(res.u <= np.array(cfg.u_max))
    du = np.diff(np.vstack([U, res.u]), axis=0)
    assert np.all(np.abs(du) <= np.array(cfg.du_max) + 1e-7)
