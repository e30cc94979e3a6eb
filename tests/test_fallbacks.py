"""Honest fallbacks: where generated C cannot run (no compiler, or one that fails to compile), a compiled method runs
as its numpy twin and every output says so; a C-only method is not run and says so; nothing reports success for
something other than what was asked."""

import json
import stat

import pytest

from hcci_mpc import codegen
from hcci_mpc.bench.report import write_report
from hcci_mpc.bench.run import BenchSettings, run_bench
from hcci_mpc.cli import main

FAILING_CC = "#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'failcc 1.0'; exit 0; fi\necho 'no space left on device' >&2\nexit 1\n"
# exits 0 but writes junk to its -o file (issue 26 item 1: the junk must never pass for a library)
JUNK_CC = (
    "#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'junkcc 1.0'; exit 0; fi\n"
    'while [ $# -gt 0 ]; do if [ "$1" = -o ]; then echo garbage > "$2"; fi; shift; done\nexit 0\n'
)


@pytest.fixture(params=["no compiler", "a compiler that fails", "a compiler that writes junk"])
def no_c(request, tmp_path, monkeypatch):
    if request.param == "no compiler":
        monkeypatch.setenv("HCCI_MPC_CC", "no-such-compiler-hcci")
    else:
        cc = tmp_path / "failcc"
        cc.write_text(FAILING_CC if request.param == "a compiler that fails" else JUNK_CC)
        cc.chmod(cc.stat().st_mode | stat.S_IEXEC)
        monkeypatch.setenv("HCCI_MPC_CC", str(cc))
    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "cache"))  # nothing compiled earlier is found
    monkeypatch.setattr("hcci_mpc.control.compiled._LIBRARIES", {})  # nor loaded earlier in this process
    monkeypatch.setattr("hcci_mpc.solvers.compiled_dual._LIBS", {})
    codegen.compiler.cache_clear()
    yield request.param
    codegen.compiler.cache_clear()


@pytest.mark.slow
def test_the_bench_says_what_ran_as_a_twin_and_what_did_not_run(model, tmp_path, no_c):
    st = BenchSettings(
        cases=(1,),
        plants=("elm",),
        methods=("compiled-daqp", "compiled-dual-gradient-fast", "daqp-direct"),
        n_cycles=20,
        quick=True,
        ladder=False,
    )
    summary = run_bench(model, tmp_path / "b", st, quiet=True)
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"compiled-daqp", "daqp-direct"}  # the C-only solver did not run as anything else
    assert rows["compiled-daqp"]["ran_as"].startswith("numpy twin (generated C unavailable")
    assert rows["daqp-direct"]["ran_as"] == "numpy"
    hdr = summary["header"]
    assert list(hdr["not_run"]) == ["compiled-dual-gradient-fast"] and hdr["compiled"]["available"] is False
    if no_c == "a compiler that fails":
        assert "compiling the generated C failed" in hdr["compiled"]["reason"]
    if no_c == "a compiler that writes junk":
        assert "exited 0 but wrote no loadable shared library" in hdr["compiled"]["reason"]
        assert not list((tmp_path / "cache").glob("*.so"))  # the junk never entered the cache
    text = write_report(tmp_path / "b").read_text()
    assert "## Methods that did not run as declared" in text and "compiled-dual-gradient-fast: **not run**" in text
    assert "- compiled-daqp: ran as its twin (generated C unavailable" in text


def test_closed_loop_with_a_compiled_method_says_it_ran_its_twin(tmp_path, no_c, capsys):
    out = tmp_path / "cl"
    assert main(["closed-loop", "--case", "1", "--plant", "elm", "--solver", "compiled-daqp", "--cycles", "20", "--out", str(out)]) == 0
    assert "compiled-daqp ran as its twin (generated C unavailable" in capsys.readouterr().err
    assert json.loads((out / "case1_elm.json").read_text())["ran_as"].startswith("numpy twin")


def test_a_horizon_too_long_for_generated_c_runs_the_twin_and_says_why(model):
    from hcci_mpc.bench.realtime_methods import MAKERS
    from hcci_mpc.problem.cases import get_case

    cfg = get_case(2).config(n_y=20, n_u=2, disturbance="none")
    ctrl = MAKERS["compiled-rti-daqp"].make(model, cfg, {})
    assert ctrl.ran_as.startswith("numpy twin") and "n_y = 20 is over the 12 stages" in ctrl.ran_as
    u, info = ctrl.step(
        model.f(model.z_min_ + 0.5 * (model.z_max_ - model.z_min_), [22.0, -110.0, 320.0]), [22.0, -110.0, 320.0], [2.9, -7.0]
    )
    assert info["verified"] and u.shape == (3,)


def test_a_compile_that_never_ends_is_stopped_and_the_twin_runs(model, tmp_path, monkeypatch):
    cc = tmp_path / "slowcc"
    cc.write_text("#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'slowcc 1.0'; exit 0; fi\nsleep 60\n")
    cc.chmod(cc.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("HCCI_MPC_CC", str(cc))
    monkeypatch.setenv("HCCI_MPC_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("hcci_mpc.codegen.COMPILE_TIMEOUT_S", 1.0)
    monkeypatch.setattr("hcci_mpc.control.compiled._LIBRARIES", {})
    codegen.compiler.cache_clear()
    try:
        from hcci_mpc.bench.methods import get_method
        from hcci_mpc.problem.cases import get_case

        ctrl = get_method("compiled-daqp").controller(model, get_case(1).config(disturbance="none"))
        assert "took over 1 s (stopped)" in ctrl.ran_as
    finally:
        codegen.compiler.cache_clear()
