"""The CI's fault injection lives in the bench, not in the solvers: it slows only the named solver, only inside
its ``with`` block, and rejects a malformed request clearly."""

import pytest

from hcci_mpc import solvers
from hcci_mpc.bench import slowdown
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.qp import ERROR, Solution


def _fixed_time(qp, *, warm_start=None):
    """A stand-in solver that reports 1 ms per solve."""
    return Solution(None, ERROR, solve_time=1e-3)


def test_the_injected_slowdown_scales_the_named_solver_only_inside_its_block(hard_qps, monkeypatch):
    qp = hard_qps[0].qp
    fake = solvers.Backend("fixed-time", _fixed_time)
    monkeypatch.setenv(slowdown.VARIABLE, "fixed-time=3")
    with solvers.registry().temporary(fake.name, fake):
        with slowdown.from_environment() as factors:
            slowed = solvers.get("fixed-time")
            assert factors == {"fixed-time": 3.0} and slowed is not fake
            assert slowed.solve(qp).solve_time == pytest.approx(3e-3)  # the report scaled (and the wait made)
            assert solvers.get("daqp-direct").solve(qp).status == "solved"  # others untouched
        assert solvers.get("fixed-time") is fake and fake.solve(qp).solve_time == pytest.approx(1e-3)


@pytest.mark.parametrize("text", ["dual-gradient-fast=x", "dual-gradient-fast=0.5", "daqp-direct"])
def test_a_malformed_slowdown_is_a_clear_error(text):
    with pytest.raises(InputRangeError, match="HCCI_MPC_SLOWDOWN: expected name=factor"):
        slowdown.parse(text)
