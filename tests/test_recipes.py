"""CONTRIBUTING's recipes, proven: each toy in ``tests/recipes/`` is one file, loaded by one registration (the line
a contributor adds to the registry's module list, done here with ``Registry.temporary_module``), and then runs
through the quick bench, its report, the closed-loop command and a sweep task with nothing else changed."""

import json
from contextlib import ExitStack

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.bench.methods import OTHER_METHODS, get_method
from hcci_mpc.bench.report import write_report
from hcci_mpc.bench.run import BenchSettings, run_bench
from hcci_mpc.bench.sweep import Task, run_task
from hcci_mpc.cli import main
from hcci_mpc.problem.cases import CASES
from hcci_mpc.sim.metrics import METRICS
from hcci_mpc.sim.plants import PLANTS

#: (registry, the module a contributor names in its module list) for solver, plant, case, metric, controller
RECIPES = (
    (solvers.registry(), "tests.recipes.toy_solver"),
    (PLANTS, "tests.recipes.toy_plant"),
    (CASES, "tests.recipes.toy_case"),
    (METRICS, "tests.recipes.toy_metric"),
    (OTHER_METHODS, "tests.recipes.toy_controller"),
)


def _extended() -> ExitStack:
    stack = ExitStack()
    for registry, module in RECIPES:
        stack.enter_context(registry.temporary_module(module))
    return stack


def test_each_recipe_is_one_file_and_one_registration(model, tmp_path):
    with _extended():
        st = BenchSettings(
            cases=(9,), plants=("toy-noiseless",), methods=("toy-fixed-dual", "toy-first-move", "daqp-direct"), n_cycles=40, quick=True
        )
        summary = run_bench(model, tmp_path / "bench", st, quiet=True)
        report = write_report(tmp_path / "bench").read_text()
        assert get_method("toy-first-move").capabilities.timing == "step"
        assert (
            main(
                [
                    "closed-loop",
                    "--case",
                    "9",
                    "--plant",
                    "toy-noiseless",
                    "--solver",
                    "toy-first-move",
                    "--cycles",
                    "40",
                    "--disturbance",
                    "none",
                    "--backoff",
                    "0",
                    "--out",
                    str(tmp_path / "cl"),
                ]
            )
            == 0
        )
        task = run_task(Task(seed=0, case=9, plant="toy-noiseless", method="toy-fixed-dual", disturbance="none", cycles=40))
    rows = {(r["method"], r["setting"]): r for r in summary["rows"]}
    # the solver's ladder reached it; the controller ran on the bench's states and in its own loop on the toy plant
    assert set(rows) == {
        ("toy-fixed-dual", "default"),
        ("toy-fixed-dual", "k50"),
        ("toy-first-move", "default"),
        ("daqp-direct", "default"),
    }
    assert rows[("toy-fixed-dual", "k50")]["iterations"]["max"] == 50
    toy = rows[("toy-first-move", "default")]
    assert toy["capabilities"]["timing"] == "step" and toy["n_cycles"] == 40
    assert toy["subopt_qp"]["median"] > 0  # it gives up the later moves, so it is worse than the full QP
    assert rows[("daqp-direct", "default")]["subopt_qp"]["max"] <= 1e-9
    # the case's one step was seen, the metric is in every consumer: bench summary, report, closed loop, sweep
    assert toy["steps"] == 1 and toy["fm_move_max"] > 0
    assert "largest FM move [mg]" in report and "| 9 | toy-noiseless | toy-first-move |" in report
    cl = json.loads((tmp_path / "cl" / "case9_toy-noiseless.json").read_text())
    assert cl["metrics"]["fm_move_max"] == toy["fm_move_max"]  # the same loop, the same number
    assert task["fm_move_max"] > 0
    # and nothing stays registered afterwards
    assert "toy-fixed-dual" not in solvers.available() and 9 not in CASES and "toy-noiseless" not in PLANTS
    assert "fm_move" not in METRICS and "toy-first-move" not in OTHER_METHODS


@pytest.mark.slow
@pytest.mark.needs_compiler
@pytest.mark.usefixtures("daqp_csrc")
def test_a_c_qp_solver_and_a_c_step_are_one_file_and_one_row_each(model, tmp_path):
    """The toy C QP solver (its own C file behind hcci_qp_solver.h) and the toy C step that uses it, each one row:
    the step builds, runs the contract (the moves of c-step-daqp: no QP of this loop needs 200 iterations), is a
    bench method, and exports a folder that builds warning-free and replays its moves."""
    import subprocess

    from hcci_mpc.bench.methods import OTHER_METHODS
    from hcci_mpc.bench.realtime_methods import c_step_method
    from hcci_mpc.embedded.export import export_c
    from hcci_mpc.embedded.qp_solvers import QP_SOLVERS
    from hcci_mpc.embedded.steps import STEPS
    from hcci_mpc.sim.closed_loop import run_closed_loop
    from hcci_mpc.sim.plants import make_plant

    cfg, ref = CASES.get(2).config(), CASES.get(2).reference(40, 0)
    get_method("c-step-daqp")  # the bench's methods loaded before the rows (a row named in C_STEP_MODULES is there first)
    with QP_SOLVERS.temporary_module("tests.recipes.toy_c_qp_solver"), STEPS.temporary_module("tests.recipes.toy_c_step"):
        toy = STEPS.get("c-step-toy")
        one = run_closed_loop(make_plant("elm", model, cfg, 0), toy.make(model, cfg), ref)
        daqp = run_closed_loop(make_plant("elm", model, cfg, 0), STEPS.get("c-step-daqp").make(model, cfg), ref)
        with OTHER_METHODS.temporary("c-step-toy", c_step_method(toy)):
            assert get_method("c-step-toy").capabilities.c_step == "c-step-toy"
        export_c(model, cfg, tmp_path / "toy", "double", case=2, cycles=20, step="c-step-toy")
    np.testing.assert_array_equal(one.u, daqp.u)
    assert "toy_qp_solver.c" in (tmp_path / "toy" / "Makefile").read_text()
    subprocess.run(["make", "-s", "host"], cwd=tmp_path / "toy", check=True, capture_output=True, text=True)
    assert subprocess.run(["./replay"], cwd=tmp_path / "toy", capture_output=True).returncode == 0
    assert "c-step-toy" not in STEPS and "toy" not in QP_SOLVERS
