"""acados as optional methods: the same problem as the project's NLP, the same verification, and a clear word
where acados is not installed (those tests run everywhere; the others skip, with the reason, without acados)."""

import numpy as np
import pytest

from hcci_mpc.bench import methods as M
from hcci_mpc.bench.settings import bench_config
from hcci_mpc.control import acados_runtime
from hcci_mpc.control.acados_runtime import acados_status
from hcci_mpc.control.nmpc import NMPCProblem
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.qp import ERROR, SOLVED, Solution
from hcci_mpc.registry import Registry

STATUS = acados_status()
SQP_OPTS = {"max_iter": 100, "tol": 1e-6, "qp_iter_max": 100, "globalization": "FIXED_STEP"}
RTI_OPTS = {"max_iter": 1, "tol": 1e-10, "qp_iter_max": 100, "globalization": "FIXED_STEP"}
needs_acados = pytest.mark.skipif(not STATUS["available"], reason=f"acados is not available here: {STATUS.get('reason')}")


def _states(model, cfg, k=6, seed=3):
    """k (z, u_prev, R) triples: the ELM driven by random inputs in the box, references drawn within the bounds."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(cfg.u_min), np.array(cfg.u_max)
    z, u = model.f(np.array([3.0, -6.0, 10.0, 2.0, 100.0, 3.0]), (lo + hi) / 2), (lo + hi) / 2
    out = []
    for _ in range(k):
        u_next = np.clip(u + rng.uniform(-0.5, 0.5, 3) * np.array(cfg.du_max), lo, hi)
        z, u = model.f(z, u_next), u_next
        R = np.tile([rng.uniform(2.4, 3.4), rng.uniform(-9.0, -4.0)], (cfg.n_y, 1))
        out.append((z, u, R))
    return out


@needs_acados
@pytest.mark.parametrize("horizons", [(3, 3), (5, 2)])
def test_acados_sqp_solves_the_nlp_ipopt_solves(model, horizons):
    """acados' SQP (multiple shooting, its own formulation of bounds and costs) reaches IPOPT's optimum of the
    project's single-shooting NLP: J_NL to 1e-8, the moves to 1e-5, case 2 (the Rmax bound), Nu = Ny and Nu < Ny."""
    from hcci_mpc.control.acados_mpc import AcadosProblem

    cfg = bench_config(2, *horizons)
    nlp, acados = NMPCProblem(model, cfg), AcadosProblem(model, cfg, "sqp", SQP_OPTS)
    for z, u, R in _states(model, cfg):
        ref, sol = nlp.solve(z, u, R), acados.solve(z, u, R)
        assert ref.status == SOLVED and sol.status == SOLVED
        J, J_star = nlp.objective(sol.x[: nlp.n_du], z, u, R), ref.objective
        assert abs(J - J_star) <= 1e-8 * max(1.0, abs(J_star))
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-5)
        assert acados.violation(sol.x, z, u, R) <= 1e-8


@needs_acados
def test_soft_and_offset_free_data_reach_acados_as_in_the_nlp(model):
    """Soft mode's slacks and prices, an output-disturbance estimate d (references and bounds shifted) and a back-off
    margin: acados' optimum equals IPOPT's on the project's NLP with the same d and margin, slacks included."""
    from hcci_mpc.control.acados_mpc import AcadosProblem

    cfg = bench_config(2).replace(mode="soft", disturbance="output", y_min=(3.53, -14.0), y_max=(4.0, -2.0))
    nlp, acados = NMPCProblem(model, cfg), AcadosProblem(model, cfg, "sqp", SQP_OPTS)
    d, margin = np.array([-0.05, 0.3, 0.0, 0.2, 0.0, 0.0]), np.array([0.01, 0.1, 0.0, 0.1, 0.0, 0.0])
    slack_used = 0.0
    for z, u, R in _states(model, cfg, seed=5):
        R[:, 0] = 3.6  # IMEP >= 3.59 bar next cycle cannot be met (3.51 at most from 2.64): the slacks work
        ref, sol = nlp.solve(z, u, R, d=d, margin=margin), acados.solve(z, u, R, d=d, margin=margin)
        assert ref.status == SOLVED and sol.status == SOLVED
        par = nlp.params(z, u, R, d, margin)  # IPOPT's slacks sit just below 0 (its bound relaxation): priced at 0
        J, J_star = float(nlp.cost(sol.x, par)), float(nlp.cost(np.maximum(ref.x, nlp.lbx), par))
        assert abs(J - J_star) <= 1e-8 * max(1.0, abs(J_star))
        assert acados.violation(sol.x, z, u, R, d, margin) <= 1e-8
        slack_used = max(slack_used, float(np.max(sol.x[acados.n_du :])))
    assert slack_used > 1e-3  # the comparison covered active slacks


@needs_acados
def test_the_rti_check_recomputes_the_qp_acados_solved_and_catches_a_bad_move(model):
    """The RTI's verification predicts the bounded signals from the moves through the linearization at the iterate
    the solve started from: equal to the states acados' QP gives (to 1e-9); a move pushed past a bound is caught."""
    from hcci_mpc.control.acados_mpc import AcadosProblem

    cfg = bench_config(2)
    rti = AcadosProblem(model, cfg, "rti", RTI_OPTS)
    lay = rti.lay
    for z, u, R in _states(model, cfg, k=3):
        sol = rti.solve(z, u, R)
        assert sol.status == SOLVED
        X = np.array([rti.solver.get(j, "x") for j in range(1, lay.N + 1)])  # acados' QP solution, its states
        predicted = rti.predicted_signals(sol.x, z, u)
        np.testing.assert_allclose(predicted, X[:, lay.signals], atol=1e-9)
        assert rti.violation(sol.x, z, u, R) <= 1e-8
    bad = sol.x.copy()
    bad[0] = cfg.du_max[0]  # the largest fuel step: IMEP far past its bound within the horizon
    assert rti.violation(bad, z, u, np.tile([3.5, -6.0], (cfg.n_y, 1))) > 1e-3


@needs_acados
def test_the_acados_controller_keeps_the_contract(model):
    """A hard problem with no feasible move falls back to the soft problem (counted); a solution whose moves break the
    bounds is rejected and never applied; a solver exception is a status, not raised through the loop."""
    from hcci_mpc.control.acados_mpc import AcadosMPC

    cfg = bench_config(2).replace(y_min=(3.53, -14.0))  # IMEP >= 3.53 bar next cycle from 2.64 (3.51 at most): infeasible
    ctrl = AcadosMPC(model, cfg, kind="rti")
    z, u, _ = _states(model, cfg, k=1)[0]
    R = np.tile([3.54, -6.0], (cfg.n_y, 1))
    u1, info = ctrl.step(z, u, R)
    assert info["fallback"] == "soft" and ctrl.counters["fallback_soft"] == 1
    assert np.all(u1 >= np.array(cfg.u_min)) and np.all(u1 <= np.array(cfg.u_max))
    assert np.isfinite(info["t_inner_us"]) and info["t_inner_us"] > 0

    good = AcadosMPC(model, bench_config(2), kind="rti")
    for problem in good.problems.values():
        real = problem.solve

        def broken(*a, _real=real, **k):
            s = _real(*a, **k)
            x = s.x.copy()
            x[0] = 50.0  # far outside the fuel increment bound
            return Solution(x, SOLVED, primal_tol=s.primal_tol)

        problem.solve = broken
    u2, info = good.step(z, u, R)
    assert info["fallback"] == "hold" and good.counters["rejected"] == 1 and np.array_equal(u2, u)

    def raises(*a, **k):
        raise RuntimeError("acados went away")

    good.problems[False].solve = raises
    u3, info = good.step(z, u, R)
    assert info["status"] == ERROR and "acados went away" in info["message"]


@needs_acados
def test_the_solver_io_matches_acados_own_interface(model):
    """The once-bound C interface writes and reads what AcadosOcpSolver.set/get write and read."""
    from hcci_mpc.control.acados_mpc import AcadosProblem, rows

    p = AcadosProblem(model, bench_config(1), "rti", RTI_OPTS)
    x = np.arange(9.0) + 0.5
    p.io.set_iterate(b"x", 2, rows(x)[0])
    np.testing.assert_array_equal(p.solver.get(2, "x"), x)
    p.solver.set(1, "u", np.array([1.0, -2.0, 3.0]))
    out = np.zeros(3)
    p.io.get_iterate(b"u", 1, rows(out)[0])
    np.testing.assert_array_equal(out, [1.0, -2.0, 3.0])
    with pytest.raises(ValueError, match="C-contiguous float64"):
        rows(np.zeros((3, 3))[:, 0])


@needs_acados
def test_a_generated_solver_is_loaded_from_the_cache_and_gives_the_same_bits(model, tmp_path, monkeypatch):
    """Generated once into the compile cache (a new one here), loaded from it the second time, the same solve's bits."""
    from hcci_mpc.control.acados_mpc import AcadosProblem

    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "cache"))
    first, second = AcadosProblem(model, bench_config(3), "sqp", SQP_OPTS), AcadosProblem(model, bench_config(3), "sqp", SQP_OPTS)
    assert first.built["cached"] is False and second.built["cached"] is True
    assert first.built["dir"] == second.built["dir"] and first.built["dir"].startswith(str(tmp_path / "cache" / "acados_ocp"))
    z, u, R = _states(model, bench_config(3), k=1)[0]
    assert np.array_equal(first.solve(z, u, R).x, second.solve(z, u, R).x)


def test_without_acados_nothing_registers_and_the_bench_says_why(tmp_path, monkeypatch):
    """No acados: its methods are not registered, the header's status and a request for them say why and how."""
    from hcci_mpc.bench import acados_methods

    monkeypatch.setenv("HCCI_MPC_ACADOS", str(tmp_path / "none"))
    monkeypatch.setattr(acados_runtime.importlib.util, "find_spec", lambda name, *a: None)
    acados_runtime.load_acados.cache_clear()
    try:
        st = acados_runtime.acados_status()
        assert st["available"] is False and "pip install --no-deps --target" in st["reason"] and str(tmp_path) in st["reason"]
        reg = Registry("method")
        acados_methods.register(reg)
        assert list(reg.names()) == []
        assert M.optional_status()["acados"]["available"] is False
        monkeypatch.setattr(M, "all_methods", lambda quick=False: ["daqp-direct"])
        with pytest.raises(InputRangeError, match="acados-rti needs acados, not available here"):
            M.parse_methods("daqp-direct,acados-rti")
    finally:
        acados_runtime.load_acados.cache_clear()


def test_acados_options_are_checked_with_the_field_named(model):
    from hcci_mpc.control.acados_mpc import _check_options

    with pytest.raises(InputRangeError, match="kind must be one of"):
        _check_options("ddp", None, 1e-8, 10)
    with pytest.raises(InputRangeError, match="max_iter"):
        _check_options("rti", 3, 1e-8, 10)
    with pytest.raises(InputRangeError, match="tol"):
        _check_options("sqp", 5, 2.0, 10)
    assert _check_options("sqp", None, 1e-8, 10)["max_iter"] == 100
