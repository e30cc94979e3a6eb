"""The hcci-mpc command: engine and identify, good and bad input."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from hcci_mpc.cli.main import main
from hcci_mpc.constants import OUTPUT_NAMES


def write_csv(path, rows, header=("FM", "EVC", "SOI")):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_engine_runs_an_input_file(tmp_path):
    inp, out = tmp_path / "in.csv", tmp_path / "out.csv"
    write_csv(inp, [[22, -110, 320]] * 5 + [[24, -105, 300]] * 5)
    assert main(["engine", "--input", str(inp), "--out", str(out), "--process-noise", "off", "--measurement-noise", "off"]) == 0
    rows = read_csv(out)
    assert len(rows) == 10
    assert set(OUTPUT_NAMES) <= rows[0].keys()
    imep = np.array([float(r["IMEP"]) for r in rows])
    assert abs(imep[0] - 2.95) < 0.2 and imep[-1] > imep[0]


def test_engine_builtin_aprbs_is_seeded(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["engine", "--out", str(a), "--cycles", "50", "--seed", "3"]) == 0
    assert main(["engine", "--out", str(b), "--cycles", "50", "--seed", "3"]) == 0
    assert a.read_bytes() == b.read_bytes() and len(read_csv(a)) == 50


@pytest.mark.parametrize(
    "rows, header, message",
    [
        ([[22, -110, 320], [22, "abc", 320]], ("FM", "EVC", "SOI"), "line 3, column EVC: 'abc' is not a number"),
        ([[22, -110, 320], [30, -110, 320]], ("FM", "EVC", "SOI"), r"line 3, column FM: 30 is outside \[19, 25\]"),
        ([[22, -110]], ("FM", "EVC"), "line 1: missing column"),
        ([[22, -110, "nan"]], ("FM", "EVC", "SOI"), "line 2, column SOI"),
    ],
)
def test_engine_bad_file_names_line_and_column_and_keeps_output(tmp_path, capsys, rows, header, message):
    inp, out = tmp_path / "in.csv", tmp_path / "out.csv"
    write_csv(inp, rows, header)
    out.write_text("previous results\n")
    assert main(["engine", "--input", str(inp), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "error" in err and __import__("re").search(message, err), err
    assert "Traceback" not in err
    assert out.read_text() == "previous results\n"  # nothing already written is lost


@pytest.mark.parametrize(
    "argv, message",
    [
        (["identify", "--sizes", "100,200"], "TRAIN,TEST,MSAP"),
        (["identify", "--protocol", "wild"], "invalid choice"),
        (["engine", "--out", "x.csv", "--process-noise", "maybe"], "on or off"),
        (["engine", "--out", "x.csv", "--cycles", "0"], "integer in [1, 200,000]"),
    ],
)
def test_bad_options_give_clear_messages(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_identify_cli_small_run(tmp_path):
    out = tmp_path / "ident"
    cmd = [
        sys.executable,
        "-m",
        "hcci_mpc.cli.main",
        "identify",
        "--out",
        str(out),
        "--sizes",
        "1000,400,400",
        "--horizon",
        "100",
        "--no-plots",
        "--quiet",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "one-step RMSE" in res.stdout
    s = json.loads((out / "identification.json").read_text())
    assert s["sizes"] == {"train": 1000, "test": 400, "msap": 400} and s["horizon"] == 100


def test_qp_export_round_trip(tmp_path):
    from hcci_mpc import solvers
    from hcci_mpc.sim.qp_set import load_qps

    out = tmp_path / "qps.npz"
    assert main(["qp-export", "--case", "2", "--cycles", "40", "--out", str(out)]) == 0
    qps, meta = load_qps(out)
    assert len(qps) == 40 and meta["case"] == 2 and meta["n_y"] == 3
    assert meta["disturbance"] == meta["config"]["disturbance"] == "none"  # the bench's problem by default
    assert meta["config"]["backoff_kappa"] == 0.0
    assert [b.name for b in qps[0].blocks][:4] == ["du_max", "du_min", "u_max", "u_min"]
    for qp, x_star in zip(qps[:10], meta["x_star"][:10]):
        sol = solvers.solve(qp, "qpsolvers-quadprog")
        np.testing.assert_allclose(sol.x, x_star, atol=1e-8)


def test_qp_export_writes_the_offset_free_problem_when_asked(tmp_path):
    from hcci_mpc.sim.qp_set import load_qps

    none, output = tmp_path / "none.npz", tmp_path / "output.npz"
    assert main(["qp-export", "--case", "2", "--cycles", "12", "--out", str(none)]) == 0
    assert main(["qp-export", "--case", "2", "--cycles", "12", "--disturbance", "output", "--out", str(output)]) == 0
    (q0, _m0), (q1, m1) = load_qps(none), load_qps(output)
    assert m1["disturbance"] == m1["config"]["disturbance"] == "output" and m1["config"]["backoff_kappa"] > 0
    # the observer's offset and the back-off move the QPs' vectors: the two problems differ
    assert max(float(np.max(np.abs(a.h - b.h))) for a, b in zip(q0, q1)) > 1e-6


def test_closed_loop_cli_writes_runs_and_figures(tmp_path):
    out = tmp_path / "cl"
    assert main(["closed-loop", "--case", "2", "--plant", "elm", "--cycles", "130", "--out", str(out)]) == 0
    m = json.loads((out / "case2_elm.json").read_text())["metrics"]
    assert m["steps"] == 2 and m["counters"]["cycles"] == 130
    assert (out / "case2_elm_states.png").exists() and (out / "case2_elm_inputs.png").exists()
    assert len(read_csv(out / "case2_elm.csv")) == 131
