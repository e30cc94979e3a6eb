"""Bench: metrics with known answers, a small run with report and resume, the regression check, CLI errors."""

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.bench import check as check_mod
from hcci_mpc.bench import run as run_mod
from hcci_mpc.bench import settings as settings_mod
from hcci_mpc.bench.report import write_report
from hcci_mpc.bench.results import shifted_geomean
from hcci_mpc.bench.run import BenchSettings, GroupKey, run_bench
from hcci_mpc.bench.scoring import cycle_row
from hcci_mpc.cli.main import main
from hcci_mpc.control.nmpc import NMPCProblem
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.qp import SOLVED, Solution

Z = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2])
U = np.array([22.0, -110.0, 320.0])
R = np.tile([2.95, -7.2], (3, 1))  # close to the state: the QP optimum is interior
KEY = GroupKey(1, "elm", "m", "s")

SMALL = dict(cases=(1,), plants=("elm",), methods=("daqp-direct", "dual-gradient-fast"), n_cycles=70, ladder=False, quick=True)


@pytest.fixture(scope="module")
def state(model):
    cfg = get_case(1).config()
    qp = LinearizedQP(model, cfg).build(Z, U, R)
    x_star = solvers.solve(qp, "daqp-direct").x
    nl = NMPCProblem(model, cfg)
    nl_sol = nl.solve(Z, U, R)
    ref = {
        "z": Z[None, :],
        "u_prev": U[None, :],
        "R": R[None, :, :],
        "J_qp": np.array([qp.objective(x_star) - qp.const]),
        "J_nl": np.array([nl_sol.objective]),
        "J_nl_qp": np.array([nl.objective(x_star, Z, U, R)]),
        "du_nl": nl_sol.x[None, :9],
    }
    return qp, x_star, nl, nl_sol, ref


def test_exact_optimum_has_zero_suboptimality(state):
    qp, x_star, nl, nl_sol, ref = state
    assert qp.primal_residual(x_star) == 0 and np.max(qp.G @ x_star - qp.h) < -1e-6  # interior optimum
    row = cycle_row(KEY, 0, ref, qp, Solution(x_star, SOLVED), nl, 1.0, 1.0)
    assert abs(row["subopt_qp"]) < 1e-12 and row["violation"] == 0 and row["truthful"] == 1
    assert row["solver_inexactness"] == pytest.approx(0.0, abs=1e-12)
    assert row["subopt_nl"] == pytest.approx(row["lin_loss"], rel=1e-12)
    nrow = cycle_row(GroupKey(1, "elm", "nmpc-ipopt", "s"), 0, ref, qp, nl_sol, nl, 1.0, 1.0, judged_on_nlp=True)
    assert abs(nrow["subopt_nl"]) < 1e-12 and max(nrow[f"first_move_err_{a}"] for a in ("FM", "EVC", "SOI")) < 1e-12


def test_known_perturbation_gives_the_known_gap(state):
    qp, x_star, nl, _, ref = state
    delta = np.zeros(qp.n)
    delta[0], delta[4] = 0.01, -0.2  # small moves of FM and EVC, still inside every bound
    expected = 0.5 * delta @ qp.P @ delta / abs(ref["J_qp"][0])  # the gradient vanishes at an interior optimum
    row = cycle_row(KEY, 0, ref, qp, Solution(x_star + delta, SOLVED), nl, 1.0, 1.0)
    assert row["subopt_qp"] == pytest.approx(expected, rel=1e-8)
    assert row["first_move_err_FM"] == pytest.approx(abs(x_star[0] + 0.01 - ref["du_nl"][0][0]), rel=1e-9)
    # a false "solved" claim is untruthful once the gap exceeds the truth threshold
    big = cycle_row(KEY, 0, ref, qp, Solution(x_star + 30 * delta, SOLVED), nl, 1.0, 1.0)
    assert big["subopt_qp"] > settings_mod.TRUTH_SUBOPT and big["truthful"] == 0
    honest = cycle_row(KEY, 0, ref, qp, Solution(x_star + 30 * delta, "max_iterations"), nl, 1.0, 1.0)
    assert honest["truthful"] == 1


def test_shifted_geometric_mean():
    assert shifted_geomean([1.0, 100.0], 0.0) == pytest.approx(10.0)
    assert shifted_geomean([1.0, 100.0], 1e9) == pytest.approx(50.5, rel=1e-6)
    assert shifted_geomean([5.0, 5.0, 5.0], 480.0) == pytest.approx(5.0)


@pytest.fixture(scope="module")
def small_run(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    summary = run_bench(model, out, BenchSettings(**SMALL), quiet=True)
    return out, summary


def test_small_run_writes_summary_with_documented_fields(small_run):
    out, summary = small_run
    doc = json.loads((out / "summary.json").read_text())
    assert {"machine", "versions", "commit", "budget_ms", "shift_us", "multistart"} <= doc["header"].keys()
    ms = doc["header"]["multistart"][0]
    assert ms["starts_per_cycle"] == 8 and len(ms["sampled_cycles"]) == 4
    assert 0 <= ms["cycles_with_a_better_start"] <= 4
    assert len(doc["rows"]) == 2
    need = {
        "case",
        "plant",
        "method",
        "setting",
        "subopt_qp",
        "subopt_nl",
        "violation_max",
        "truthful_rate",
        "iterations",
        "solve_us",
        "step_us",
        "budget_share",
        "deadline_misses",
        "closed_loop_loss_vs_nmpc",
        "rmse_imep",
        "rmse_ca50",
        "status_counts",
    }
    for r in doc["rows"]:
        assert need <= r.keys()
        assert {"median", "p95", "max"} <= r["subopt_qp"].keys() and {"median", "p95", "p99", "max"} <= r["step_us"].keys()
        assert r["n_cycles"] == 70 and sum(r["status_counts"].values()) == 70
        # the clean timing pass: a time for every state, from a pass with nothing between the steps
        assert all(r["clean_us"][k] is not None and r["clean_us"][k] > 0 for k in ("median", "p99"))
    daqp = next(r for r in doc["rows"] if r["method"] == "daqp-direct")
    assert daqp["subopt_qp"]["max"] <= 1e-9 and daqp["truthful_rate"] == 1.0
    rows = (out / daqp["files"]["rows"]).read_text().splitlines()
    assert len(rows) == 71 and rows[0].startswith("case,plant,method,setting,cycle,IMEP")
    col = rows[0].split(",").index("clean_us")
    assert all(float(line.split(",")[col]) > 0 for line in rows[1:])


def test_report_is_built_from_saved_results_only(small_run):
    out, _ = small_run
    path = write_report(out)
    text = path.read_text()
    assert "| daqp-direct | default |" in text and "accuracy vs speed" in text
    for name in ("accuracy_vs_speed.png", "time_distributions.png", "case1-elm_states.png", "case1-elm_inputs.png"):
        assert (out / "plots" / name).exists(), name


def test_interrupted_run_resumes_without_redoing_finished_groups(model, tmp_path, monkeypatch):
    calls = []
    real = run_mod.accuracy_pass
    two_cases = {**SMALL, "cases": (1, 2)}

    def flaky(*args, **kw):
        calls.append((args[1].case, args[1].method))
        if len(calls) == 3:
            raise KeyboardInterrupt  # the run is interrupted in the second (case, plant) block's first group
        return real(*args, **kw)

    monkeypatch.setattr(run_mod, "accuracy_pass", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_bench(model, tmp_path, BenchSettings(**two_cases), quiet=True)
    done = sorted((tmp_path / "groups").glob("*.json"))
    assert len(done) == 2 and all(p.name.startswith("case1-") for p in done)  # the finished block is on disk
    mtimes = [p.stat().st_mtime_ns for p in done]
    calls.clear()
    monkeypatch.setattr(run_mod, "accuracy_pass", real)
    counted = []
    monkeypatch.setattr(run_mod, "accuracy_pass", lambda *a, **kw: counted.append(a[1].case) or real(*a, **kw))
    summary = run_bench(model, tmp_path, BenchSettings(**two_cases), quiet=True)
    assert len(summary["rows"]) == 4 and [p.stat().st_mtime_ns for p in done] == mtimes
    assert counted == [2, 2]  # only the interrupted block's groups ran again


def test_the_clean_timing_pass_is_apart_from_the_per_state_pass_and_interleaved(model, monkeypatch):
    """The clean pass is its own loop (no metrics or kernel between its steps) after every accuracy pass of the
    block, its repeats interleaved across the block's groups, and the rows' ``clean_us`` is one of its repeats."""
    events = []
    real_acc, real_clean = run_mod.accuracy_pass, run_mod.clean_once
    monkeypatch.setattr(run_mod, "accuracy_pass", lambda *a, **kw: events.append(("accuracy", a[1].method)) or real_acc(*a, **kw))

    def clean(solver, ref):
        t = real_clean(solver, ref)
        events.append(("clean", type(solver).__name__, t))
        return t

    monkeypatch.setattr(run_mod, "clean_once", clean)
    monkeypatch.setattr(run_mod, "CLEAN_SLOW_US", float("inf"))  # every method repeated, however slow the machine
    monkeypatch.setattr(run_mod, "kernel", lambda *a: events.append(("kernel",)) or 1.0)
    settings = BenchSettings(**{**SMALL, "n_cycles": 20})
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_bench(model, Path(tmp), settings, quiet=True)
        kinds = [e[0] for e in events]
        first_clean = kinds.index("clean")
        assert "kernel" not in kinds[first_clean:] and kinds[:first_clean].count("accuracy") == 2  # after both accuracy passes
        cleans = [e for e in events if e[0] == "clean"]
        assert len(cleans) == 2 * run_mod.CLEAN_REPEATS and cleans[0][1] == cleans[1][1] == "QPStateSolver"
        rows = {r["method"]: r for r in summary["rows"]}
        for i, name in enumerate(SMALL["methods"]):
            repeats = [c[2] for c in cleans[i::2]]  # interleaved: A B, A B, A B
            best = min(repeats, key=lambda t: float(np.median(t)))
            assert rows[name]["clean_us"]["median"] == pytest.approx(float(np.median(best)))
            assert rows[name]["step_us"]["median"] != rows[name]["clean_us"]["median"]  # another pass


def _doc(ratio, iterations=10.0):
    return {
        "timing_ratio": {"m|default": ratio},
        "counters": {
            "case1|elm|m|default": {
                "iterations_median": iterations,
                "status_counts": {"solved": 100},
                "subopt_qp_median": 0.0,
                "n_cycles": 100,
            }
        },
    }


def test_check_compares_timing_ratios_against_the_tolerance():
    """The decision logic on known numbers (the real timing check, both directions, runs in .ci/run)."""
    moved, t_fail, c_fail = check_mod.compare(_doc(1.0), _doc(1.2))
    assert not t_fail and not c_fail and [m["kind"] for m in moved] == ["timing ratio"]  # moved > 15 %, within 1.5x
    _, t_fail, c_fail = check_mod.compare(_doc(1.0), _doc(2.0))
    assert t_fail and not c_fail
    _, t_fail, c_fail = check_mod.compare(_doc(1.0), _doc(1.0, iterations=20.0))
    assert c_fail and not t_fail
    assert check_mod.compare(_doc(1.0), _doc(1.0)) == ([], False, False)


def test_counter_change_fails_the_check(tmp_path, capsys):
    st = BenchSettings(**SMALL)
    base = tmp_path / "baseline.json"
    assert check_mod.run_check(st, None, base, quiet=True) == 0
    doc = json.loads(base.read_text())
    key = next(k for k in doc["counters"] if "dual-gradient-fast" in k)
    doc["counters"][key]["iterations_median"] += 50
    base.write_text(json.dumps(doc))
    assert check_mod.run_check(st, base, None, quiet=True) == check_mod.COUNTER_FAIL
    assert "iterations" in capsys.readouterr().out


def test_report_cli_on_a_folder_without_results(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no bench results" in capsys.readouterr().err


def test_the_verdict_judges_each_method_on_its_own_problem_and_counts_a_budget_apart():
    from hcci_mpc.bench.methods import Capabilities
    from hcci_mpc.bench.report import _verdict_line

    def row(caps, subopt_qp, subopt_nl, counts):
        t = {"median": 10.0, "p95": 12.0, "p99": 15.0, "max": 20.0}
        return {
            "capabilities": caps.to_dict(),
            "subopt_qp": {"median": subopt_qp, "max": subopt_qp},
            "subopt_nl": {"median": subopt_nl, "max": subopt_nl},
            "truthful_rate": 1.0,
            "step_us": t,
            "clean_us": t,
            "status_counts": counts,
            "n_cycles": sum(counts.values()),
            "closed_loop_loss_vs_nmpc": 0.0,
            "fallbacks": 0,
        }

    sqp = Capabilities(family="sqp", judged_on="nlp", timing="step", budget="1 QP per cycle")
    line = _verdict_line("an-sqp", [row(sqp, 0.3, 1e-9, {"solved": 30, "max_iterations": 510})], 1.0)
    assert "| yes (NLP, vs IPOPT) |" in line  # not "no (max 3.0e-01)" against the paper's QP it does not solve
    assert "| 0 of 540 | 510 |" in line  # the budget reached is its own column, not a failure
    plain = _verdict_line("a-qp", [row(Capabilities(), 0.3, 1e-9, {"solved": 30, "max_iterations": 10})], 1.0)
    assert "| no (max 3.0e-01) |" in plain and "| 10 of 40 | - |" in plain


def test_the_frontier_and_the_best_method_within_each_budget():
    from hcci_mpc.bench.frontier import Point, budget_sentences, ordered, pareto

    pts = [
        Point("slow-exact", "nmpc", 0.0, 5_000.0, 0),
        Point("nmpc-ipopt", "nmpc", 0.0, 6_000.0, 0),
        Point("fast-good", "linear-mpc", 0.002, 40.0, 0),
        Point("fast-worse", "linear-mpc", 0.004, 50.0, 0),  # beaten on both by fast-good
        Point("rti", "rti", 0.001, 300.0, 0),
        Point("fails-fast", "linear-mpc", 0.0, 1.0, 12, 12),  # fastest and "exact", but it held the input: never the answer
        Point("rti-twin", "rti", 0.001 - 1e-12, 900.0, 0),  # the same loss to round-off, slower: not on the frontier
    ]
    assert pareto(pts) == {"slow-exact", "fast-good", "rti"}  # NMPC here: as exact as slow-exact, slower
    assert [p.method for p in ordered(pts)][:2] == ["fast-good", "fast-worse"]  # by family, the frontier first
    text = "\n".join(budget_sentences(pts))
    assert "Within 48 ms (one cycle at 2500 rpm): **slow-exact**" in text  # the lowest loss that fits, NMPC aside
    assert "Within 1 ms: **rti**" in text and "Within 100 us: **fast-good**" in text


def test_an_rti_is_judged_on_its_own_qp_kept_by_its_twin(model):
    """The RTI's moves scored on the QP along its own trajectory: its own solution is exact there (to round-off), a
    perturbed move is not; a cycle it fell back on is not scored."""
    from hcci_mpc.bench.methods import own_qp_subopt
    from hcci_mpc.bench.realtime_methods import c_step_entry
    from hcci_mpc.constants import U_NOMINAL
    from hcci_mpc.sim.closed_loop import horizon_windows

    cfg = settings_mod.bench_config(2)
    from hcci_mpc.embedded.steps import STEPS

    twin = c_step_entry(STEPS.get("c-step-rti-daqp")).own_qp(model, cfg, {})
    R = horizon_windows(get_case(2).reference(10, 0), cfg.n_y)
    z = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2])
    info = twin.step(z, U_NOMINAL, R[0])[1]
    assert info["qp"] is not None and abs(own_qp_subopt(info, info)) <= 1e-12
    worse = {**info, "du_full": info["du_full"] + 0.05}
    assert own_qp_subopt(info, worse) > 1e-4
    assert np.isnan(own_qp_subopt(info, {**info, "fallback": "soft"}))
