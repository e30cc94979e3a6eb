"""The controller contract under faults: random states on the box edges, bad sensors, lying and broken solvers."""

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hcci_mpc import solvers
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.nmpc import NonlinearMPC
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.qp import ERROR, SOLVED, STATUSES, Solution
from hcci_mpc.solvers import Backend

CFG = get_case(2).config()
DU_MAX, U_MIN, U_MAX = np.array(CFG.du_max), np.array(CFG.u_min), np.array(CFG.u_max)
FACTORIES = {
    "daqp-direct": solvers.get("daqp-direct").session_factory(),
    "dual-gradient-fast/5": solvers.get("dual-gradient-fast").session_factory(fixed_iterations=5),
    "dual-gradient-paper/50": solvers.get("dual-gradient-paper").session_factory(max_iter=50),
    "osqp-direct": solvers.get("osqp-direct").session_factory(),
}


def assert_safe(u, u_prev, info, ctrl):
    """The applied input respects the hard bounds; a clean 'solved' was verified; statuses are known ones."""
    assert np.all(u >= U_MIN) and np.all(u <= U_MAX)
    assert np.all(np.abs(u - u_prev) <= DU_MAX)
    assert info["status"] in STATUSES
    if info["fallback"] is None:
        assert info["verified"], info
    assert sum(ctrl.counters[k] for k in ("fallback_soft", "fallback_hold")) <= ctrl.counters["cycles"]


def _state(model, data, scale):
    lo, hi = model.z_min_, model.z_max_
    w = data.draw(st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6))
    return lo + (hi - lo) * (0.5 + scale * (np.array(w) - 0.5))


@settings(max_examples=80, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_states_references_and_box_edges(model, data):
    """States over and beyond the training range (outliers up to 3x), u_prev on the box's corners and faces."""
    name = data.draw(st.sampled_from(sorted(FACTORIES)))
    ctrl = LinearMPC(model, CFG, FACTORIES[name])
    corner = np.array(data.draw(st.lists(st.sampled_from([0.0, 0.5, 1.0]), min_size=3, max_size=3)))
    u_prev = U_MIN + (U_MAX - U_MIN) * corner
    ref = np.array([data.draw(st.floats(CFG.y_min[0], CFG.y_max[0])), data.draw(st.floats(CFG.y_min[1], CFG.y_max[1]))])
    z = _state(model, data, data.draw(st.sampled_from([1.0, 3.0])))
    for _ in range(3):  # a stuck sensor repeats its value
        u, info = ctrl.step(z, u_prev, ref)
        assert_safe(u, u_prev, info, ctrl)
        u_prev = u


def test_a_dropped_sensor_is_an_error_that_changes_nothing(model):
    ctrl = LinearMPC(model, CFG, FACTORIES["daqp-direct"])
    z = (model.z_min_ + model.z_max_) / 2
    ctrl.step(z, U_MIN + 1, [2.9, -7.0])
    before = dict(ctrl.counters)
    with pytest.raises(InputRangeError, match="NaN"):
        ctrl.step(np.where(np.arange(6) == 3, np.nan, z), U_MIN + 1, [2.9, -7.0])
    assert ctrl.counters == before


def _fault(kind):
    def solve(qp, **kw):
        if kind == "raise":
            raise RuntimeError("solver crashed")
        if kind == "none":
            return None
        if kind == "nan":
            return Solution(np.full(qp.n, np.nan), SOLVED)
        if kind == "shape":
            return Solution(np.zeros(qp.n + 2), SOLVED)
        if kind == "false-solved":
            x = np.zeros(qp.n)
            x[0] = 50.0  # dFM = +50 mg against a 6 mg increment bound
            return Solution(x, SOLVED)
        if kind == "stall":
            time.sleep(0.06)  # past the 48 ms cycle budget
            return solvers.get("daqp-direct").solve(qp)
        raise AssertionError(kind)

    return Backend(f"fault-{kind}", solve).session_factory()


@pytest.mark.parametrize("kind", ["raise", "none", "nan", "shape", "false-solved", "stall"])
def test_every_solver_fault_is_a_status_and_never_applied(model, kind):
    ctrl = LinearMPC(model, CFG, _fault(kind))
    z, u_prev = (model.z_min_ + model.z_max_) / 2, np.array([22.0, -110.0, 320.0])
    u, info = ctrl.step(z, u_prev, [2.9, -7.0])
    assert_safe(u, u_prev, info, ctrl)
    if kind == "stall":
        assert info["overrun"] and ctrl.counters["overruns"] == 1 and info["t_solve_us"] >= 60e3
        assert info["verified"] and info["fallback"] is None
    else:
        assert info["fallback"] == "hold" and np.array_equal(u, u_prev)
        assert info["status"] == (SOLVED if kind == "false-solved" else ERROR)


@pytest.mark.parametrize("kind", ["raise", "nan", "false-solved"])
def test_nmpc_under_the_same_faults(model, kind, monkeypatch):
    ctrl = NonlinearMPC(model, CFG)
    fake = _fault(kind)().solve  # the same faults, at the NLP's solve

    def broken(z, u_prev, R, warm_start=None, x0=None):
        return fake(solvers_qp(ctrl, z, u_prev, R))

    monkeypatch.setattr(ctrl.problems[False], "solve", broken)
    monkeypatch.setattr(ctrl.problems[True], "solve", broken)
    z, u_prev = (model.z_min_ + model.z_max_) / 2, np.array([22.0, -110.0, 320.0])
    u, info = ctrl.step(z, u_prev, [2.9, -7.0])
    assert_safe(u, u_prev, info, ctrl)
    assert info["fallback"] == "hold" and np.array_equal(u, u_prev)


def solvers_qp(ctrl, z, u_prev, R):
    """A stand-in QP of the NLP's size, for the fault functions (they only read its size)."""
    from hcci_mpc.qp import QP

    n = ctrl.problems[False].n_du + ctrl.problems[False].n_slack
    return QP(np.eye(n), np.zeros(n), np.zeros((1, n)), np.ones(1))
