"""RTI, SQP and the compiled (generated C) controllers: each matches its numpy twin; SQP matches IPOPT."""

import numpy as np
import pytest

from hcci_mpc import codegen, solvers
from hcci_mpc.bench import realtime_methods
from hcci_mpc.constants import U_NOMINAL
from hcci_mpc.control.compiled import CompiledLinearMPC, CompiledRTI, CompiledSQP, library
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.nmpc import NonlinearMPC
from hcci_mpc.control.rti import RTIController
from hcci_mpc.control.sqp import SQPController
from hcci_mpc.exceptions import InputRangeError, ShapeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.problem.trajectory import TrajectoryQP
from hcci_mpc.qp import ERROR, Solution
from hcci_mpc.sim.closed_loop import horizon_windows, run_closed_loop
from hcci_mpc.sim.plants import make_plant

pytestmark = pytest.mark.needs_compiler  # generated C (skipped with the reason where no compiler works)

TWIN = 1e-10
DAQP = solvers.get("daqp-direct")


def _cfg(case):
    return get_case(case).config(disturbance="none", backoff_kappa=0.0)


def _states(model, case, cycles=60):
    """States (z, u_prev, R) of a seeded NMPC closed loop, and the NMPC optimum's J_NL at each."""
    cfg = _cfg(case)
    ref = get_case(case).reference(cycles, seed=0)
    ctrl = NonlinearMPC(model, cfg)
    res = run_closed_loop(make_plant("elm", model, cfg, 0), ctrl, ref)
    states = list(zip(res.z[:cycles], np.vstack([U_NOMINAL, res.u[:-1]]), horizon_windows(ref, cfg.n_y)))
    J = [ctrl.problems[False].objective(i["du_full"], *s) for i, s in zip(res.infos, states)]
    return states, np.array(J), ctrl.problems[False]


@pytest.fixture(scope="module")
def case_states(model):
    return {case: _states(model, case) for case in (1, 2, 3)}


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(1.0, float(np.max(np.abs(b)))))


@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("soft", [False, True])
def test_generated_qp_data_match_the_numpy_twins(model, case_states, case, soft):
    cfg = get_case(case).config()  # with the output-disturbance terms (d2, margin) in the functions
    kind = "soft" if soft else "hard"
    paper = library(model, cfg, "paper").function(f"paper_qp_{kind}")
    ltv = library(model, cfg, "ltv")
    lin, mat, vec = ltv.function("ltv_lin"), ltv.function(f"ltv_mat_{kind}"), ltv.function(f"ltv_vec_{kind}")
    traj = TrajectoryQP(model, cfg)
    num = LinearizedQP(model, cfg.replace(mode="soft") if soft else cfg)
    rng = np.random.default_rng(case)
    worst = 0.0
    for z, u_prev, R in case_states[case][0]:
        d2, margin = rng.normal(0, 0.01, 6), np.abs(rng.normal(0, 0.05, 6))
        qp = num.build(z, u_prev, R, d2, margin)
        for name, v in zip(("z", "u_prev", "R", "d2", "margin"), (z, u_prev, R.ravel(), d2, margin)):
            paper.input[name][:] = v
        paper()
        o = paper.output
        assert o["ok"][0] == 1.0
        worst = max(
            worst,
            _rel(o["P"].reshape(qp.n, qp.n), qp.P),
            _rel(o["Gt"].reshape(qp.m, qp.n), qp.G),
            _rel(o["q"], qp.q),
            _rel(o["h"], qp.h),
            abs(o["const"][0] - qp.const) / max(1.0, qp.const),
        )
        U_bar = u_prev + rng.uniform(-2, 2, (cfg.n_y, 3))
        x_bar0 = z + rng.normal(0, 0.02, 6) * (model.z_max_ - model.z_min_)
        lt = traj.linearize(x_bar0, U_bar, u_prev)
        qt = traj.qp(lt, z, u_prev, R, d2, margin, soft)
        lin.input["x_bar0"][:], lin.input["U_bar"][:], lin.input["u_prev"][:] = x_bar0, U_bar.ravel(), u_prev
        lin()
        mat.input["Su"][:] = lin.output["Su"]
        mat()
        for name in ("free0", "Phi", "Su"):
            vec.input[name][:] = lin.output[name]
        for name, v in zip(("x0", "x_bar0", "u_prev", "R", "d2", "margin"), (z, x_bar0, u_prev, R.ravel(), d2, margin)):
            vec.input[name][:] = v
        vec()
        worst = max(
            worst,
            _rel(mat.output["P"].reshape(qt.n, qt.n), qt.P),
            _rel(mat.output["Gt"].reshape(qt.m, qt.n), qt.G),
            _rel(vec.output["q"], qt.q),
            _rel(vec.output["h"], qt.h),
        )
    assert worst <= TWIN


@pytest.mark.parametrize(
    "numpy_twin, compiled",
    [
        (lambda m, c: LinearMPC(m, c, DAQP.session_factory()), lambda m, c: CompiledLinearMPC(m, c, DAQP.buffer_session_factory())),
        (lambda m, c: RTIController(m, c, DAQP.session_factory()), lambda m, c: CompiledRTI(m, c, DAQP.buffer_session_factory())),
        (
            lambda m, c: RTIController(m, c, DAQP.session_factory(), embedding="prediction"),
            lambda m, c: CompiledRTI(m, c, DAQP.buffer_session_factory(), embedding="prediction"),
        ),
        (lambda m, c: SQPController(m, c, DAQP.session_factory()), lambda m, c: CompiledSQP(m, c, DAQP.buffer_session_factory())),
        (
            lambda m, c: SQPController(m, c, DAQP.session_factory(), max_iter=1, change_max_iter=3),
            lambda m, c: CompiledSQP(m, c, DAQP.buffer_session_factory(), max_iter=1, change_max_iter=3),
        ),
    ],
    ids=["paper", "rti", "rti-split", "sqp", "sqp-adaptive"],
)
@pytest.mark.parametrize("disturbance", ["none", "output"])
def test_compiled_controllers_match_their_numpy_twins_in_closed_loop(model, numpy_twin, compiled, disturbance):
    cfg = get_case(2).config(disturbance=disturbance)
    ref = get_case(2).reference(80, seed=3)
    a = run_closed_loop(make_plant("engine", model, cfg, 3), numpy_twin(model, cfg), ref)
    b = run_closed_loop(make_plant("engine", model, cfg, 3), compiled(model, cfg), ref)
    assert np.max(np.abs(a.u - b.u)) <= TWIN * 100  # inputs up to 350 deg: 1e-10 relative
    untimed = lambda c: {k: v for k, v in c.items() if k != "overruns"}  # noqa: E731 - overruns are wall-clock time
    assert untimed(a.counters) == untimed(b.counters)
    assert [i["status"] for i in a.infos] == [i["status"] for i in b.infos]


def test_sqp_reproduces_ipopt_on_every_cycle(model, case_states):
    """J_NL of the SQP's moves within 1e-8 (relative) of IPOPT's optimum at every state of cases 1-3."""
    for case in (1, 2, 3):
        states, J_star, prob = case_states[case]
        ctrl = CompiledSQP(model, _cfg(case), DAQP.buffer_session_factory())
        for (z, u_prev, R), J_ref in zip(states, J_star):
            _, info = ctrl.step(z, u_prev, R)
            assert info["status"] == "solved"
            J = prob.objective(info["du_full"], z, u_prev, R)
            assert (J - J_ref) / max(abs(J_ref), 1e-9) <= 1e-8, (case, J, J_ref)
            assert prob.violation(info["du_full"], z, u_prev, R) <= 1e-8


def test_rti_is_close_to_the_nonlinear_optimum_and_linear_mpc_is_not(model, case_states):
    states, J_star, prob = case_states[2]
    sub = {}
    for name, ctrl in (
        ("rti", CompiledRTI(model, _cfg(2), DAQP.buffer_session_factory())),
        ("paper", CompiledLinearMPC(model, _cfg(2), DAQP.buffer_session_factory())),
    ):
        s = [(prob.objective(ctrl.step(z, u, R)[1]["du_full"], z, u, R) - J) / max(abs(J), 1e-9) for (z, u, R), J in zip(states, J_star)]
        sub[name] = float(np.median(s))
    assert sub["rti"] < 1e-4 < sub["paper"] or sub["rti"] < sub["paper"] / 10


def test_compiled_step_checks_its_inputs_and_survives_a_failing_solver(model):
    cfg = _cfg(2)
    ctrl = CompiledLinearMPC(model, cfg, DAQP.buffer_session_factory())
    z = model.f(model.z_min_ + 0.5 * (model.z_max_ - model.z_min_), U_NOMINAL)
    R = np.tile([3.0, -6.0], (3, 1))
    with pytest.raises(InputRangeError, match="NaN"):
        ctrl.step(np.full(6, np.nan), U_NOMINAL, R)
    with pytest.raises(ShapeError, match="z must have shape"):
        ctrl.step(z[:5], U_NOMINAL, R)
    with pytest.raises(InputRangeError, match="actuator box"):
        ctrl.step(z, U_NOMINAL + 100.0, R)
    assert ctrl.counters["cycles"] == 0

    class Broken:
        def __init__(self, *buffers):
            pass

        def solve(self, warm_y=None):
            raise RuntimeError("solver crashed")

    broken = solvers.Backend("broken", lambda qp, **kw: None, buffer_session=lambda P, G, q, h, **layout: Broken())
    bad = CompiledLinearMPC(model, cfg, broken.buffer_session_factory())
    u, info = bad.step(z, U_NOMINAL, R)
    assert info["fallback"] == "hold" and np.array_equal(u, U_NOMINAL) and info["status"] == ERROR

    class Liar(Broken):
        def solve(self, warm_y=None):  # claims solved with a move far outside the increment bounds
            return Solution(np.full(9, 50.0), "solved", y=np.zeros(m_rows))

    m_rows = ctrl.sessions[False].h.size
    liar = CompiledLinearMPC(model, cfg, lambda P, G, q, h, **layout: Liar())
    u, info = liar.step(z, U_NOMINAL, R)
    assert not info["verified"] and liar.counters["rejected"] == 1 and np.all(np.abs(u - U_NOMINAL) <= 6.0 + 1e-9)


def test_no_compiler_is_a_clear_error_and_the_bench_runs_the_numpy_twin(model, monkeypatch):
    monkeypatch.setenv("HCCI_MPC_CC", "no-such-compiler-hcci")
    codegen.compiler.cache_clear()
    try:
        assert codegen.compiler_status()["available"] is False
        cfg = _cfg(2).replace(n_y=2, n_u=2)  # a configuration no test has compiled
        with pytest.raises(codegen.CompilerUnavailable, match="no C compiler"):
            CompiledLinearMPC(model, cfg, DAQP.buffer_session_factory())
        ctrl = realtime_methods.MAKERS["compiled-daqp"].make(model, cfg, {})
        assert isinstance(ctrl, LinearMPC)
    finally:
        monkeypatch.delenv("HCCI_MPC_CC")
        codegen.compiler.cache_clear()


def test_libraries_are_cached_by_source_and_reloaded(model, tmp_path, monkeypatch):
    import casadi as ca

    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 2)
    f = ca.Function("twice_plus", [x], [2 * x + 1], ["x"], ["y"])
    first = codegen.build_library("t", [f])
    again = codegen.build_library("t", [f])
    other = codegen.build_library("t", [ca.Function("twice_plus", [x], [2 * x + 2], ["x"], ["y"])])
    assert not first.cached and again.cached and again.path == first.path and other.path != first.path
    fn = again.function("twice_plus")
    fn.input["x"][:] = [1.0, 2.0]
    assert fn() == 0 and fn.output["y"].tolist() == [3.0, 5.0]
    assert again.footprint()["functions"]["twice_plus"]["instructions"] > 0


@pytest.mark.parametrize(
    "name, twin, settings",
    [
        ("compiled-dual-gradient-fast", "dual-gradient-fast", {"max_iter": 2000}),
        ("compiled-dual-gradient-fast", "dual-gradient-fast", {"fixed_iterations": 40}),
        ("compiled-dual-gradient-paper", "dual-gradient-paper", {"max_iter": 1500}),
    ],
    ids=["fast-stopping-test", "fast-fixed-K", "paper"],
)
def test_compiled_dual_methods_match_their_numpy_twins_on_the_qp_sets(hard_qps, soft_qps, name, twin, settings):
    extra = {"polish": False, "detect_infeasible": False} if twin == "dual-gradient-fast" else {}
    worst, warm = 0.0, None
    for c in hard_qps[::3] + soft_qps[::2]:
        a = solvers.solve(c.qp, name, warm_start=warm, **settings)
        b = solvers.solve(c.qp, twin, warm_start=warm, lipschitz="trace16", **extra, **settings)
        assert (a.status, a.iterations) == (b.status, b.iterations)
        if a.x is None or b.x is None:  # a diverging iterate (an infeasible hard QP): both report an error
            assert a.x is None and b.x is None
            continue
        worst = max(worst, _rel(a.x, b.x), _rel(a.y, b.y))
        warm = None if c.qp.n != hard_qps[0].qp.n else c.qp.next_warm_start(a)
    assert worst <= TWIN


def test_the_certified_step_bound_is_an_upper_bound(hard_qps):
    from hcci_mpc.solvers.lipschitz import trace_power_bound

    for c in hard_qps[::10]:
        X = np.linalg.solve(c.qp.P, c.qp.G.T)
        L = np.linalg.eigvalsh(c.qp.G @ X)[-1]
        assert L <= trace_power_bound(X @ c.qp.G) * (1 + 1e-12) <= L * 9 ** (1 / 16) * (1 + 1e-9)


def test_the_report_names_the_cycles_where_sqp_and_ipopt_disagree(tmp_path):
    from hcci_mpc.bench.report import _sqp_cross_check

    (tmp_path / "rows").mkdir()
    (tmp_path / "rows" / "a.csv").write_text("cycle,subopt_nl,status\n0,1e-12,solved\n1,3e-6,solved\n2,nan,error\n")
    row = {"setting": "default", "method": "compiled-sqp-daqp", "case": 2, "plant": "elm", "files": {"rows": "rows/a.csv"}}
    text = "\n".join(_sqp_cross_check(tmp_path, [row, {**row, "method": "compiled-daqp"}]))
    assert "1 of 3 cycles agree" in text and "cycle 1 (+3.0e-06, solved)" in text and "cycle 2" in text
    assert "compiled-daqp" not in text


def test_compile_ahead_builds_in_parallel_once(tmp_path, monkeypatch):
    import casadi as ca

    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 3)
    specs = [(f"ahead{k}", [ca.Function(f"f{k}", [x], [x * k], ["x"], ["y"])], "") for k in (1, 2, 3)]
    first = codegen.compile_ahead(specs, jobs=2)
    again = codegen.compile_ahead(specs, jobs=2)
    assert (first["compiled"], again["compiled"]) == (3, 0) and len(list(tmp_path.glob("ahead*.so"))) == 3
    lib = codegen.build_library(*specs[2])
    assert lib.cached


def test_sqp_options_are_checked_and_the_adaptive_budget_follows_the_reference(model):
    with pytest.raises(InputRangeError, match="unknown SQP option"):
        SQPController(model, _cfg(2), DAQP.session_factory(), max_iters=3)
    with pytest.raises(InputRangeError, match="change_max_iter must be an integer >= 1"):
        CompiledSQP(model, _cfg(2), DAQP.buffer_session_factory(), change_max_iter=0)
    ctrl = CompiledSQP(model, _cfg(2), DAQP.buffer_session_factory(), max_iter=1, change_max_iter=4)
    z = model.f(model.z_min_ + 0.5 * (model.z_max_ - model.z_min_), U_NOMINAL)
    R = np.tile([3.0, -6.0], (3, 1))
    budgets = []
    for k in range(4):
        ref = R if k < 3 else R + np.array([0.3, 0.0])  # the setpoint moves at cycle 3
        _, info = ctrl.step(z, U_NOMINAL, ref)
        budgets.append(ctrl.cycle_options.max_iter)
        assert info["iterations"] <= budgets[-1]
    assert budgets == [4, 1, 1, 4]


@pytest.mark.parametrize("case", [1, 3])
@pytest.mark.parametrize("soft", [False, True])
def test_compiled_dual_methods_match_their_twins_in_cases_1_and_3(model, case_states, case, soft):
    cfg = _cfg(case).replace(mode="soft") if soft else _cfg(case)
    qp_at, worst = LinearizedQP(model, cfg), 0.0
    for z, u_prev, R in case_states[case][0][::3]:
        qp = qp_at.build(z, u_prev, R)
        for name, twin, kw in (
            ("compiled-dual-gradient-fast", "dual-gradient-fast", {"fixed_iterations": 60}),
            ("compiled-dual-gradient-paper", "dual-gradient-paper", {"max_iter": 1000}),
        ):
            extra = {"polish": False, "detect_infeasible": False} if twin == "dual-gradient-fast" else {}
            a, b = solvers.solve(qp, name, **kw), solvers.solve(qp, twin, lipschitz="trace16", **extra, **kw)
            assert (a.status, a.iterations) == (b.status, b.iterations)
            worst = max(worst, _rel(a.x, b.x), _rel(a.y, b.y))
    assert worst <= TWIN
