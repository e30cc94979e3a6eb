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


# ---------------------------------------------------------------- command-line cases: exit 2, one line, nothing written

FAKE_BENCH = '{"header": {}, "rows": []}'


@pytest.fixture()
def disk(tmp_path):
    """A user's folder: a bench's results, an identification, a folder of other files, notes."""
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "summary.json").write_text(FAKE_BENCH)
    (tmp_path / "bench" / "report.md").write_text("the bench's report")
    (tmp_path / "ident").mkdir()
    (tmp_path / "ident" / "identification.json").write_text("{}")
    (tmp_path / "ident" / "report.md").write_text("identify's report")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("do not lose me")
    return tmp_path


def tree(root):
    """Every file's bytes and every folder: a folder created empty is a change too."""
    return {p.relative_to(root): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


QPB = ["qp-export", "--format", "qpbenchmark", "--cases", "1", "--modes", "hard", "--cycles", "3"]
SW = ["sweep", "--seeds", "1", "--cases", "1", "--plants", "elm", "--cycles", "10", "--out", "{d}/s"]
CLI_CASES = [
    # item 6: flags that were ignored or passed the exclusion
    ([*QPB, "--mode", "soft", "--out", "{d}/q"], "--mode is the npz export's; a qpbenchmark test set takes --modes"),
    (["qp-export", "--case", "1", "--modes", "soft", "--cycles", "3", "--out", "{d}/q.npz"], "--modes is the qpbenchmark test set's"),
    ([*SW, "--workers", "2", "--scheduler", "tcp://127.0.0.1:9"], "argument --scheduler: not allowed with argument --workers"),
    ([*SW, "--scheduler="], "argument --scheduler: expected a Dask scheduler address such as tcp://host:8786, got ''"),
    # items 7 and 18: schedulers that cannot answer, and nothing created for them
    ([*SW, "--scheduler", "tls://127.0.0.1:9"], "--scheduler tls://127.0.0.1:9: no Dask scheduler answered"),
    ([*SW, "--scheduler", "ucx://127.0.0.1:9"], "--scheduler ucx://127.0.0.1:9: no Dask scheduler answered"),
    # item 12: a seed count that grew memory until it ran out
    ([*SW[:2], "99999999999", *SW[3:], "--workers", "0"], "argument --seeds: expected an integer in [1, 10,000]"),
    # item 15: identify and bench in each other's folders
    (["identify", "--out", "{d}/bench", "--sizes", "600,200,600", "--no-plots"], "holds the results of 'hcci-mpc bench'"),
    (["bench", "--quick", "--solvers", "daqp-direct", "--cases", "1", "--out", "{d}/ident"], "holds the results of 'hcci-mpc identify'"),
    # item 16: a test set into a bench's folder or a folder of other files
    ([*QPB, "--out", "{d}/bench"], "holds the results of 'hcci-mpc bench'"),
    ([*QPB, "--out", "{d}/mine"], "mine is not empty and not marked as an 'hcci-mpc qp-export' folder; choose a new or empty folder"),
    # item 18: a bad model folder
    (["closed-loop", "--case", "1", "--plant", "elm", "--cycles", "3", "--model", "{d}/mine", "--out", "{d}/c"], "cannot read ELM model"),
    (["closed-loop", "--case", "1", "--plant", "elm", "--cycles", "3", "--model", "{d}/ident", "--out", "{d}/c"], "cannot read ELM model"),
    # item 19: an empty --out is not the current folder
    (["bench", "--quick", "--out="], "argument --out: expected a path, got ''"),
    (["closed-loop", "--out="], "argument --out: expected a path, got ''"),
    (["identify", "--out="], "argument --out: expected a path, got ''"),
    (["qp-export", "--case", "1", "--cycles", "3", "--out="], "argument --out: expected a path, got ''"),
    ([*QPB, "--out="], "argument --out: expected a path, got ''"),
]


@pytest.mark.parametrize("argv, message", CLI_CASES, ids=[f"#{i} {c[0][0]}: {c[1][:48]}" for i, c in enumerate(CLI_CASES)])
def test_bad_input_exits_2_with_one_named_line_and_creates_nothing(disk, capsys, argv, message, monkeypatch):
    monkeypatch.chdir(disk)
    before = tree(disk)
    assert main([a.format(d=disk) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message.format(d=disk) in err and "Traceback" not in err
    assert tree(disk) == before  # nothing written, nothing created, nothing lost


def test_a_ws_scheduler_address_where_a_web_server_listens_is_one_line(tmp_path, capsys):
    """Item 7: a WebSocket handshake answered by a plain web server raised tornado's WebSocketError."""
    import http.server
    import threading

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        rc = main([a.format(d=tmp_path) for a in SW] + ["--scheduler", f"ws://127.0.0.1:{server.server_address[1]}"])
    finally:
        server.shutdown()
    err = capsys.readouterr().err
    assert rc == 2 and "no Dask scheduler answered" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


@pytest.fixture()
def absent_library(monkeypatch):
    """An optional library that is not installed here, giving one method (as acados gives acados-rti)."""
    from hcci_mpc.bench import methods

    methods.optional_status()  # the real optional modules register first
    status = {"available": False, "reason": "fakelib is not installed; to add it: pip install fakelib", "methods": ["fake-rti"]}
    monkeypatch.setitem(methods.OPTIONAL, "fakelib", lambda: status)


@pytest.mark.parametrize(
    "argv",
    [
        ["closed-loop", "--solver", "fake-rti", "--case", "1", "--plant", "elm", "--cycles", "3", "--out", "{d}/c"],
        [*SW, "--solvers", "fake-rti", "--workers", "0"],
        ["bench", "--quick", "--solvers", "fake-rti", "--out", "{d}/b"],
    ],
    ids=["closed-loop", "sweep", "bench"],
)
def test_a_method_of_a_missing_optional_library_says_what_it_needs(tmp_path, capsys, absent_library, argv):
    """Item 21: closed-loop and sweep said "unknown method" where bench says what the method needs and how to add it."""
    assert main([a.format(d=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert "fake-rti needs fakelib, not available here: fakelib is not installed; to add it: pip install fakelib" in err
    assert "unknown method" not in err and list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- items 3, 16, 20: the qpbenchmark test set's folder


def test_a_test_set_is_never_mixed_with_an_earlier_one(tmp_path, capsys):
    """Item 3: a second export of other settings into an earlier set's folder left the old problems beside the new
    ones (the loader reads them all, test_set.json describes only the new): it is refused, the old set kept."""
    out = tmp_path / "qb"
    assert main([*QPB, "--out", str(out)]) == 0
    before = tree(out)
    assert main([*QPB[:4], "2", *QPB[5:], "--out", str(out)]) == 2
    assert "holds a 'qp-export' run with other settings (cases [1] there, [2] here)" in capsys.readouterr().err
    assert tree(out) == before and [p.name for p in (out / "problems").iterdir()] == ["HCCI_C1_hard_elm.npz"]
    assert main([*QPB, "--out", str(out)]) == 0  # the same export again: the same files
    assert sorted(tree(out)) == sorted(before)


def test_a_full_disk_leaves_no_part_of_a_test_set(tmp_path, capsys, monkeypatch):
    """Item 20: the problems written before the disk filled up stayed (and the folder made for them)."""
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("hcci_mpc.sim.qpbenchmark_set.atomic_write_text", full)  # after the problem files
    assert main([*QPB, "--out", str(tmp_path / "qb")]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_leaves_no_folder_made_for_an_npz_export(tmp_path, capsys, monkeypatch):
    import errno

    def full(path, *args, **kwargs):
        path.parent.mkdir(parents=True, exist_ok=True)  # as the atomic write does, before its first byte
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("hcci_mpc.sim.qp_set.atomic_write_npz", full)
    assert main(["qp-export", "--case", "1", "--cycles", "3", "--out", str(tmp_path / "new" / "sub" / "q.npz")]) == 2
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_during_export_c_is_one_line(tmp_path, capsys, monkeypatch):
    """Item 20: the copy's collected file errors (shutil.Error) printed as a list of tuples."""
    import shutil

    why = "[Errno 28] No space left on device"
    errors = [(f"/src/daqp/{n}.c", f"{tmp_path}/fw/daqp/{n}.c", why) for n in ("api", "daqp", "utils")]

    def full(*args, **kwargs):
        raise shutil.Error(errors)

    monkeypatch.setattr("hcci_mpc.embedded.export.export_c", full)
    assert main(["export-c", "--out", str(tmp_path / "fw")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"hcci-mpc export-c: error: cannot copy /src/daqp/api.c to {tmp_path}/fw/daqp/api.c: {why} (and 2 more file(s))"


# ---------------------------------------------------------------- items 4 and 17: a bench folder tampered with


BENCH2 = ["bench", "--quick", "--solvers", "daqp-direct,osqp-direct", "--cases", "1", "--cycles", "20", "--no-ladder", "--quiet"]


@pytest.fixture(scope="module")
def bench2(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench2") / "b"
    assert main([*BENCH2, "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_a_rows_file_swapped_for_another_methods_is_not_resumed(bench2, tmp_path, capsys):
    """Item 4: a group's rows file replaced by another group's was accepted on resume (its key_hash not checked)."""
    import shutil

    out = tmp_path / "b"
    shutil.copytree(bench2, out)
    daqp, osqp = (next((out / "rows").glob(f"*{m}*.csv")) for m in ("daqp-direct", "osqp-direct"))
    shutil.copyfile(osqp, daqp)
    capsys.readouterr()
    assert main([*BENCH2, "--out", str(out)]) == 0
    assert "not the result of these settings" in capsys.readouterr().err
    assert ",daqp-direct," in daqp.read_text().splitlines()[1]  # computed again: its own rows
    assert (out / "rows" / f"{daqp.name}.damaged").exists()  # the foreign file kept aside, never deleted


@pytest.mark.slow
def test_a_report_on_damaged_results_rewrites_no_figure(bench2, tmp_path, capsys):
    """Item 17: the report redrew plots/frontier.png and accuracy_vs_speed.png before it met the damaged file."""
    import shutil

    out = tmp_path / "b"
    shutil.copytree(bench2, out)
    for name in ("frontier.png", "accuracy_vs_speed.png"):
        (out / "plots" / name).write_bytes(b"the user's figure")
    # every method's closed loop damaged: which one the last figures read depends on which method was faster
    for victim in (out / "closed_loop").glob("*.csv"):
        victim.write_bytes(victim.read_bytes()[:100])
    before = tree(out)
    assert main(["report", str(out)]) == 2
    assert "is damaged" in capsys.readouterr().err
    assert tree(out) == before  # no figure, no report, no staging folder left


# ---------------------------------------------------------------- items 8, 10, 13: the environment, benchmark scripts


@pytest.mark.parametrize("value", ["abc", "nan", "inf", "-1", "0", "1e9"])
def test_a_bad_compile_timeout_is_one_line_naming_the_variable(tmp_path, capsys, monkeypatch, value):
    """Item 8: HCCI_MPC_COMPILE_TIMEOUT=abc was a ValueError at import, before any command."""
    import subprocess
    import sys

    monkeypatch.setenv("HCCI_MPC_COMPILE_TIMEOUT", value)
    imported = subprocess.run([sys.executable, "-c", "import hcci_mpc.codegen"], capture_output=True, text=True)
    assert imported.returncode == 0, imported.stderr  # read where it is used, not at import
    assert main(["solvers"]) == 2
    err = capsys.readouterr().err
    assert f"HCCI_MPC_COMPILE_TIMEOUT={value!r}: expected a number of seconds in (0, 86400]" in err and len(err.splitlines()) == 1
    monkeypatch.setenv("HCCI_MPC_COMPILE_TIMEOUT", "5")
    assert codegen.compile_timeout_s() == 5.0


def test_a_cache_path_that_is_a_file_is_one_line(tmp_path, capsys, monkeypatch):
    (tmp_path / "f").write_text("x")
    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "f"))
    assert main(["qp-export", "--case", "1", "--cycles", "3", "--out", str(tmp_path / "q.npz")]) == 2
    assert f"HCCI_MPC_CACHE='{tmp_path / 'f'}': expected a folder" in capsys.readouterr().err
    assert not (tmp_path / "q.npz").exists()


@pytest.mark.parametrize("value", ["daqp-direct=inf", "daqp-direct=nan", "daqp-direct=1e9", "=2", "nosuch=2"])
def test_an_injected_slowdown_is_bounded_and_named(tmp_path, capsys, monkeypatch, value):
    """Item 13: HCCI_MPC_SLOWDOWN=daqp-direct=inf busy-waited forever in bench --check."""
    monkeypatch.setenv("HCCI_MPC_SLOWDOWN", value)
    baseline = DEFAULT_MODEL_DIR.parents[2] / "results" / "bench_baseline.json"
    assert main(["bench", "--check", str(baseline), "--quiet", "--out", str(tmp_path / "chk")]) == 2
    err = capsys.readouterr().err
    assert "HCCI_MPC_SLOWDOWN: " in err and len(err.splitlines()) == 1 and list(tmp_path.iterdir()) == []


SOAK = ["--controller", "daqp-direct", "--cycles", "450", "--window", "200", "--plant", "elm", "--quiet"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--seed", "-1"], "--seed: expected an integer seed in [0, 4294967295], got -1"),
        (["--out", "{d}"], "--out: {d} is a folder; expected a file name"),
        (["--out", "{d}/file.txt/soak.json"], "is not a writable folder"),
    ],
)
def test_the_soak_checks_its_arguments_before_it_runs(tmp_path, capsys, monkeypatch, extra, message):
    """Item 10: a bad --seed or --out was a traceback after the whole run (a million-cycle soak lost its results)."""
    from hcci_mpc.bench import soak

    monkeypatch.chdir(tmp_path)  # its default --out is relative: never the repository's results/
    (tmp_path / "file.txt").write_text("x")
    ran = []
    monkeypatch.setattr(soak, "soak", lambda *a, **k: ran.append(a))
    with pytest.raises(SystemExit) as exit_:
        soak.main([*SOAK, *[e.format(d=tmp_path) for e in extra]])
    assert exit_.value.code == 2 and message.format(d=tmp_path) in capsys.readouterr().err
    assert ran == []  # refused before any work


@pytest.mark.needs_compiler
def test_a_folder_where_a_cached_library_belongs_is_a_failed_compile(tmp_path, monkeypatch):
    """Item 18: a cached .so replaced by a folder made bench exit 2 with a raw "Is a directory" (after creating its
    rows/ and groups/); it is a failed compile now, which the compiled methods report and fall back from."""
    import casadi as ca

    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "cache"))
    x = ca.SX.sym("x")
    fns = [ca.Function("dir_probe_f", [x], [3 * x])]
    _, lib_path = codegen.generate("dir_probe", fns)
    lib_path.mkdir(parents=True)
    with pytest.raises(CompilerUnavailable, match=r"cannot put dir_probe-\w+\.so into the compile cache .*: Is a directory"):
        codegen.build_library("dir_probe", fns)
    assert lib_path.is_dir() and not list(lib_path.iterdir())  # the folder in the way is left as it was


@pytest.mark.slow
@pytest.mark.needs_compiler
def test_checking_a_new_library_never_maps_the_cache_file(tmp_path):
    """The load check of item 1 loads the private copy a later open uses, not the cache's file: a cached library
    overwritten in place later (another process, a damaged cache) cannot bring this one down (SIGBUS at exit)."""
    import os
    import subprocess
    import sys

    script = (
        "import casadi as ca; from hcci_mpc import codegen; x = ca.SX.sym('x'); "
        "lib = codegen.build_library('map_probe', [ca.Function('map_probe_f', [x], [4 * x])]); "
        "assert not lib.cached; lib.path.write_bytes(b'\\0' * 64); f = lib.function('map_probe_f'); "
        "f.inputs[0][0] = 2.0; f(); print(f.outputs[0][0])"
    )
    env = {**os.environ, "HCCI_MPC_CACHE": str(tmp_path / "cache")}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
    assert done.returncode == 0 and done.stdout.strip() == "8.0", done.stderr
