"""Issue 26, "Reliability, round 3": each case of the hostile pass, as it was reproduced, held to what it must do now."""

import json
import stat

import pytest

from hcci_mpc import codegen
from hcci_mpc.cli.main import main
from hcci_mpc.codegen import CompilerUnavailable
from hcci_mpc.exceptions import InputRangeError, ModelFormatError
from hcci_mpc.model.elm import ELM
from hcci_mpc.model.identify import DEFAULT_MODEL_DIR
from hcci_mpc.problem.config import MPCConfig

JUNK_CC = (
    "#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'junkcc 1.0'; exit 0; fi\n"
    'while [ $# -gt 0 ]; do if [ "$1" = -o ]; then echo garbage > "$2"; fi; shift; done\nexit 0\n'
)


def snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def model_dir(tmp_path, name, change):
    """A copy of the shipped model folder's elm.json with ``change`` applied to its JSON."""
    d = json.loads((DEFAULT_MODEL_DIR / "elm.json").read_text())
    change(d)
    (tmp_path / name).mkdir()
    (tmp_path / name / "elm.json").write_text(json.dumps(d))
    return tmp_path / name


@pytest.fixture()
def junk_cc(tmp_path, monkeypatch):
    cc = tmp_path / "junkcc"
    cc.write_text(JUNK_CC)
    cc.chmod(cc.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("HCCI_MPC_CC", str(cc))
    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("hcci_mpc.solvers.compiled_dual._LIBS", {})
    codegen.compiler.cache_clear()
    yield cc
    codegen.compiler.cache_clear()


# ---------------------------------------------------------------- item 1: a compiler that writes junk, a 1e300 model


def test_a_compiler_that_exits_0_with_junk_is_a_failed_compile_and_leaves_nothing_in_the_cache(junk_cc, tmp_path):
    import casadi as ca

    x = ca.SX.sym("x")
    with pytest.raises(CompilerUnavailable, match="exited 0 but wrote no loadable shared library"):
        codegen.build_library("junk_probe", [ca.Function("junk_probe_f", [x], [2 * x])])
    assert not list((tmp_path / "cache").glob("*.so")) and not list((tmp_path / "cache").glob("*.json"))


@pytest.mark.slow
def test_closed_loop_that_never_applies_a_move_fails_and_says_why(junk_cc, tmp_path, capsys):
    argv = ["closed-loop", "--solver", "compiled-dual-gradient-fast", "--case", "2", "--plant", "elm", "--cycles", "3"]
    assert main([*argv, "--out", str(tmp_path / "cl")]) == 1
    err = capsys.readouterr().err
    assert "case2_elm with compiled-dual-gradient-fast held the input on all 3 cycles, never applying a computed move" in err
    assert "no loadable shared library" in err and "Traceback" not in err


def test_never_moved_names_the_first_reason_and_passes_a_loop_that_moved_once():
    from hcci_mpc.cli.main import never_moved

    class Res:
        infos = [{"fallback": "hold", "status": "error", "message": "CompilerUnavailable:\n  no library"}] * 4

    assert never_moved(Res()) == "held the input on all 4 cycles, never applying a computed move (cycle 0: CompilerUnavailable: no library)"
    Res.infos = [*Res.infos, {"fallback": None, "status": "solved", "message": ""}]
    assert never_moved(Res()) is None


def test_zero_solved_claims_are_not_reported_as_truthful():
    from hcci_mpc.bench.methods import Capabilities
    from hcci_mpc.bench.report import _verdict_line
    from hcci_mpc.bench.results import truthful_rate

    rows = [{"truthful": 1, "status": "error"}] * 20
    assert truthful_rate(rows, claims=0) is None
    assert truthful_rate([*rows, {"truthful": 0, "status": "solved"}], claims=1) == pytest.approx(20 / 21)
    t = {"median": 10.0, "p95": 12.0, "p99": 15.0, "max": 20.0}
    row = {
        "capabilities": Capabilities().to_dict(),
        "subopt_qp": {"median": None, "max": None},
        "subopt_nl": {"median": None, "max": None},
        "truthful_rate": None,
        "step_us": t,
        "clean_us": t,
        "status_counts": {"error": 20},
        "n_cycles": 20,
        "fallbacks": 20,
    }
    line = _verdict_line("compiled-dual-gradient-fast", [row], 1.0)
    assert "| n/a (0 claims) |" in line and "100.0 %" not in line


@pytest.mark.parametrize(
    "argv",
    [
        ["closed-loop", "--case", "2", "--plant", "elm", "--cycles", "5", "--out", "{d}/cl"],
        ["qp-export", "--case", "2", "--cycles", "5", "--out", "{d}/q.npz"],  # item 9: was an AttributeError
        ["qp-export", "--format", "qpbenchmark", "--cases", "2", "--cycles", "5", "--out", "{d}/qb"],
        ["export-c", "--out", "{d}/fw"],
    ],
    ids=["closed-loop", "qp-export", "qp-export qpbenchmark", "export-c"],
)
def test_a_model_with_overflowing_weights_is_refused_before_anything_is_written(tmp_path, capsys, argv):
    m = model_dir(tmp_path, "M", lambda d: d["weights"].update(W=[[1e300] * len(r) for r in d["weights"]["W"]]))
    before = snapshot(tmp_path)
    assert main([a.format(d=tmp_path) for a in argv] + ["--model", str(m)]) == 2
    err = capsys.readouterr().err
    assert "ELM model field 'W' holds 1e+300; every weight and bound must be within +-1e+06" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and snapshot(tmp_path) == before


# ---------------------------------------------------------------- item 6: unchecked magnitudes and types


def test_a_weight_that_overflows_the_hessian_is_refused():
    with pytest.raises(InputRangeError, match=r"MPCConfig\.q2: weights must be in \(0, 1e\+08\]"):
        MPCConfig(q2=(1e308, 1.0, 1.0))
    with pytest.raises(InputRangeError, match=r"MPCConfig\.soft_l1: must be in \(0, 1e\+08\]"):
        MPCConfig(soft_l1=1e300)


@pytest.mark.parametrize("value", ["3", 3.0, True, 0])
def test_a_model_count_that_is_not_an_integer_is_refused(tmp_path, value):
    m = model_dir(tmp_path, "S", lambda d: d.update(n_inputs=value))
    with pytest.raises(ModelFormatError, match=rf"elm.json: ELM model field 'n_inputs' must be an integer >= 1, got {value!r}"):
        ELM.load(m / "elm.json")


# ---------------------------------------------------------------- item 9: a loop that built no QP


def test_a_closed_loop_that_built_no_qp_is_a_named_error_not_an_attribute_error():
    from hcci_mpc import solvers
    from hcci_mpc.sim.qp_set import closed_loop_qps

    model = ELM.load(DEFAULT_MODEL_DIR / "elm.json")
    model.W_ = model.W_ * 1e300  # past the load check: the problem data overflow
    with pytest.raises(InputRangeError, match=r"cycle 0 of case 2 built no QP \(.+\); nothing exported"):
        closed_loop_qps(model, 2, 3, session=solvers.get("daqp-direct").session_factory(), exact=solvers.exact_solve)


# ---------------------------------------------------------------- item 2: a Ctrl-C that CasADi's IPOPT swallows


def test_a_ctrl_c_during_an_ipopt_solve_interrupts_the_loop(model):
    """CasADi's IPOPT catches a KeyboardInterrupt raised during its solve and returns a failed solve: the solver
    here does the same (it calls the real IPOPT, the signal lands inside it); the NMPC step must still interrupt."""
    import os
    import signal

    import numpy as np

    from hcci_mpc.constants import U_NOMINAL
    from hcci_mpc.control.nmpc import NMPCProblem
    from hcci_mpc.problem.cases import get_case

    prob = NMPCProblem(model, get_case(2).config())
    ipopt = prob.solver

    def swallowing(**args):
        try:
            os.kill(os.getpid(), signal.SIGINT)  # Python's handler runs at the next bytecode: inside this try
            for _ in range(100):
                pass
        except KeyboardInterrupt:
            pass  # CasADi: "KeyboardInterruptException", NonIpopt_Exception_Thrown
        return ipopt(**args)

    z, R = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2]), np.tile([3.1, -5.0], (3, 1))
    prob.solver = swallowing
    with pytest.raises(KeyboardInterrupt):
        prob.solve(z, U_NOMINAL, R)
    prob.solver = ipopt
    assert prob.solve(z, U_NOMINAL, R).status == "solved"  # the handler is restored: the next solve is untouched
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
