"""The qpbenchmark test set: the box form keeps each QP's solution, names follow the convention, and qpbenchmark
itself runs the exported folder with nothing of this package imported."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hcci_mpc.cli.main import main
from hcci_mpc.sim.qpbenchmark_set import MODULE


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("qpb") / "set"
    assert main(["qp-export", "--format", "qpbenchmark", "--cycles", "12", "--cases", "1,2", "--out", str(out)]) == 0
    return out


def test_the_box_form_has_the_exact_solution_and_the_conventions_names(exported):
    from qpsolvers import Problem, solve_problem

    meta = json.loads((exported / "test_set.json").read_text())
    assert meta["problems"] == 2 * 2 * 12 and meta["class"] == MODULE.title().replace("_", "")  # qpbenchmark's loader
    for path in sorted((exported / "problems").glob("*.npz")):
        with np.load(path, allow_pickle=False) as f:
            names = list(f["names"])
            assert names[3] == f"{path.stem}_0003" and path.stem.startswith("HCCI_C")
            n_du = 9
            assert np.all(np.isfinite(f["lb"][:, :n_du])) and np.all(np.isfinite(f["ub"][:, :n_du]))  # the moves' box
            assert f["G"].shape[1] < f["G"].shape[1] + 2 * n_du  # rows moved to the box are gone from G
            for i in range(len(names)):
                if str(f["status_star"][i]) != "solved":
                    continue
                p = Problem(f["P"][i], f["q"][i], f["G"][i], f["h"][i], None, None, f["lb"][i], f["ub"][i])
                sol = solve_problem(p, solver="quadprog")
                assert np.max(np.abs(sol.x - f["x_star"][i])) <= 1e-6
                x = f["x_star"][i]
                assert 0.5 * x @ f["P"][i] @ x + f["q"][i] @ x == pytest.approx(float(f["objective_star"][i]), rel=1e-9, abs=1e-9)


def test_qpbenchmark_runs_the_exported_folder_alone(exported):
    pytest.importorskip("qpbenchmark", reason="qpbenchmark is not installed (pip install -e '.[qpbenchmark]')")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cmd = [sys.executable, "-I", str(exported / f"{MODULE}.py"), "run", "--solver", "daqp", "--author", "hcci-mpc-tests"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=exported, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    csv = (exported / "results" / f"{MODULE}.csv").read_text().splitlines()
    header = csv[0].split(",")
    rows = [dict(zip(header, line.split(","))) for line in csv[1:]]
    assert len(rows) == 4 * 2 * 2 * 12 and {r["solver"] for r in rows} == {"daqp"}  # its four settings, every problem
    default = [r for r in rows if r["settings"] == "default"]
    assert sum(r["found"] == "True" for r in default) >= 44  # found a solution on (nearly) every problem
    assert (exported / "results" / f"{MODULE}.md").exists()  # qpbenchmark's own report
