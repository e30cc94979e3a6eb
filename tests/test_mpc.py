"""LinearMPC.step: inputs checked, failures handled by the documented fallback, never raised."""

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.nmpc import NonlinearMPC
from hcci_mpc.exceptions import InputRangeError, ShapeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.qp import SOLVED, Solution
from hcci_mpc.solvers import Backend

DAQP = solvers.get("daqp-direct").session_factory()
Z = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2])
U = np.array([22.0, -110.0, 320.0])
R = np.array([3.0, -6.5])


def test_step_applies_first_move_within_limits(model):
    ctrl = LinearMPC(model, get_case(1).config(), DAQP)
    u, info = ctrl.step(Z, U, R)
    assert info["status"] == SOLVED and info["fallback"] is None
    np.testing.assert_allclose(u, U + info["du"])
    assert np.all(np.abs(info["du"]) <= np.array(ctrl.config.du_max) + 1e-9)
    assert np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max)
    assert u[0] > U[0]  # more IMEP wanted: more fuel
    for key in ("t_linearize_us", "t_build_us", "t_solve_us", "t_step_us"):
        assert info[key] > 0


@pytest.mark.parametrize(
    "z, u_prev, ref, error, field",
    [
        (Z[:5], U, R, ShapeError, "z must have shape"),
        (np.where(np.arange(6) == 1, np.nan, Z), U, R, InputRangeError, "NaN"),
        (Z, U[:2], R, ShapeError, "u_prev"),
        (Z, U + [10, 0, 0], R, InputRangeError, "u_prev"),
        (Z, U, [4.0, -6.5], InputRangeError, "reference"),
        (Z, U, [3.0, -20.0], InputRangeError, "reference"),
        (Z, U, np.ones((2, 2)), ShapeError, "reference"),
    ],
)
def test_bad_inputs_raise_clear_errors_and_keep_state(model, z, u_prev, ref, error, field):
    ctrl = LinearMPC(model, get_case(1).config(), DAQP)
    ctrl.step(Z, U, R)
    warm, counters = ctrl.warm_start(), dict(ctrl.counters)
    with pytest.raises(error, match=field):
        ctrl.step(z, u_prev, ref)
    assert ctrl.warm_start() is warm and ctrl.counters == counters  # nothing already done is lost


def test_infeasible_hard_qp_falls_back_to_the_soft_resolve(model):
    cfg = get_case(2).config(y_min=(3.5, -14.0), x_max=(2.0,))
    ctrl = LinearMPC(model, cfg, DAQP)
    u, info = ctrl.step(Z, U, [3.52, -6.5])
    assert info["status"] == "infeasible" and info["fallback"] == "soft"
    assert ctrl.counters["fallback_soft"] == 1
    assert np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max)


def test_solver_error_is_a_status_and_holds_the_input(model):
    broken = Backend("broken", lambda qp, **kw: (_ for _ in ()).throw(ValueError("singular")))
    ctrl = LinearMPC(model, get_case(1).config(), broken.session_factory())
    u, info = ctrl.step(Z, U, R)
    assert info["status"] == "error" and "singular" in info["message"]
    assert info["fallback"] == "hold" and np.array_equal(u, U)
    assert ctrl.counters["fallback_hold"] == 1


def test_a_false_solved_claim_is_rejected_and_never_applied(model):
    """A solver that says solved with dFM = +100 mg (far outside the increment bound) is not trusted."""

    def overshoot(qp, **kw):
        x = np.zeros(qp.n)
        x[0] = 100.0
        return Solution(x, SOLVED)

    ctrl = LinearMPC(model, get_case(1).config(), Backend("overshoot", overshoot).session_factory())
    u, info = ctrl.step(Z, U, R)
    assert info["status"] == SOLVED and not info["verified"] and info["violation"] >= 94.0
    assert info["fallback"] == "hold" and np.array_equal(u, U)  # the soft re-solve lies too: hold
    assert ctrl.counters["rejected"] == 1 and ctrl.counters["fallback_hold"] == 1


def test_round_off_outside_the_box_is_clipped_and_counted(model):
    """A verified move a hair outside the input box (within the stated tolerance) is clipped, and counted."""
    qp = LinearizedQP(model, get_case(1).config()).build(Z, np.array([25.0, -110.0, 320.0]), np.tile(R, (3, 1)))

    def edge(qp, **kw):
        x = np.zeros(qp.n)
        x[0] = 1e-7  # FM 25 + 1e-7 mg: over u_max by less than the 1e-6 tolerance
        return Solution(x, SOLVED)

    ctrl = LinearMPC(model, get_case(1).config(), Backend("edge", edge).session_factory())
    u, info = ctrl.step(Z, [25.0, -110.0, 320.0], R)
    assert qp.primal_residual(np.eye(qp.n)[0] * 1e-7) > 0 and info["verified"] and info["fallback"] is None
    assert u[0] == ctrl.u_max[0] and info["bound_clip"] == pytest.approx(1e-7)
    assert ctrl.counters["bound_clips"] == 1


def test_unknown_solver_name_lists_available():
    with pytest.raises(solvers.SolverNotFound, match="available: dual-gradient-paper"):
        solvers.get("nope")


def test_warm_start_is_shifted_between_cycles(model):
    ctrl = LinearMPC(model, get_case(2).config(), solvers.get("dual-gradient-fast").session_factory())
    ctrl.step(Z, U, R)
    warm = ctrl.warm_start()
    assert warm is not None and warm.y is not None
    assert warm.y.shape == (ctrl.qp_at[False].builder.n_rows,)


# ------------------------------------------------------------------ one contract for every controller
def _controllers(model, cfg):
    return [LinearMPC(model, cfg, DAQP), NonlinearMPC(model, cfg)]


def test_every_controller_checks_the_reference_against_the_output_bounds(model):
    for ctrl in _controllers(model, get_case(1).config()):
        with pytest.raises(InputRangeError, match="reference"):
            ctrl.step(Z, U, [4.0, -6.5])  # IMEP above its 3.55 bar bound
        assert ctrl.counters["cycles"] == 0, type(ctrl).__name__


def test_every_controller_falls_back_the_same_way_and_restarts_cold(model):
    """Infeasible hard problem: soft re-solve applied, counted; the primary's next warm start is cold,
    the soft problem's is the shifted soft solution."""
    cfg = get_case(2).config(y_min=(3.5, -14.0), x_max=(2.0,))
    for ctrl in _controllers(model, cfg):
        u, info = ctrl.step(Z, U, [3.52, -6.5])
        name = type(ctrl).__name__
        assert info["status"] == "infeasible" and info["fallback"] == "soft", name
        assert ctrl.counters["fallback_soft"] == 1 and ctrl.counters["cycles"] == 1, name
        assert ctrl.warm_start(soft=False) is None and ctrl.warm_start(soft=True) is not None, name
        assert np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max), name
        assert set(info) >= {
            "status",
            "fallback",
            "du",
            "du_full",
            "u_raw",
            "bound_clip",
            "iterations",
            "t_linearize_us",
            "t_build_us",
            "t_solve_us",
            "t_step_us",
        }, name


def test_every_controller_counts_an_inexact_solution(model):
    def budget_out(qp, **kw):
        return Solution(np.zeros(qp.n), "max_iterations")

    linear = LinearMPC(model, get_case(1).config(), Backend("budget-out", budget_out).session_factory())
    nonlinear = NonlinearMPC(model, get_case(1).config(), max_iter=1)  # IPOPT stops after one iteration
    for ctrl in (linear, nonlinear):
        _, info = ctrl.step(Z, U, R)
        assert info["status"] == "max_iterations" and info["fallback"] is None, type(ctrl).__name__
        assert ctrl.counters["inexact"] == 1, type(ctrl).__name__
