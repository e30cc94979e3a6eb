"""Every bad input exits 2 with one line naming the flag, no traceback, and changes nothing on disk."""

import json

import pytest

from hcci_mpc.cli.main import main
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.config import MPCConfig


@pytest.fixture()
def disk(tmp_path):
    """A folder with a user's files: results, a baseline, input CSVs, a binary file."""
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "summary.json").write_text('{"header": {}, "rows": []}')
    (tmp_path / "results" / "my_notes.txt").write_text("do not lose me")
    (tmp_path / "baseline.json").write_text(json.dumps({"format": "hcci-mpc/bench-baseline", "timing_ratio": {}, "counters": {}}))
    (tmp_path / "in.csv").write_text("FM,EVC,SOI\n22,-110,320\n")
    (tmp_path / "dup.csv").write_text("FM,EVC,SOI,FM\n22,-110,320,22\n")
    (tmp_path / "binary.csv").write_bytes(bytes(range(256)) * 4)
    for name, text in (("garbage", "not json {"), ("list", "[]"), ("empty", "{}")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(text)
        (tmp_path / f"{name}.json").write_text(text)
    (tmp_path / "string.json").write_text('"baseline"')
    return tmp_path


def snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


CASES = [
    (["bench", "--check", "{d}/baseline.json", "--out", "{d}/results"], "not empty"),
    (["engine", "--out", "{d}"], "is a folder; expected a file"),
    (["qp-export", "--case", "1", "--cycles", "5", "--out", "{d}"], "is a folder; expected a file"),
    (["bench", "--out", "{d}/in.csv/sub"], "not a writable folder"),
    (["bench", "--out", "{d}/in.csv"], "is a file; expected a folder"),
    (["bench", "--budget-ms", "inf"], "--budget-ms: expected a finite deadline > 0 ms"),
    (["bench", "--budget-ms", "nan"], "--budget-ms: expected a finite deadline > 0 ms"),
    (["bench", "--budget-ms", "48"], "--budget-ms: 48 ms is the cycle budget"),
    (["bench", "--seed", "-1"], "--seed: expected an integer seed in [0, 4294967295]"),
    (["bench", "--seed", str(2**32)], "--seed: expected an integer seed in [0, 4294967295]"),
    (["engine", "--out", "{d}/o.csv", "--seed", "-1"], "--seed: expected an integer seed"),
    (["identify", "--out", "{d}/i", "--seed", "-1"], "--seed: expected an integer seed"),
    (["identify", "--out", "{d}/i", "--elm-seed", "x"], "--elm-seed: expected an integer seed"),
    (["closed-loop", "--out", "{d}/c", "--seed", "-1"], "--seed: expected an integer seed"),
    (["qp-export", "--case", "1", "--cycles", "5", "--out", "{d}/q.npz", "--seed", "-1"], "--seed: expected an integer seed"),
    (["report", "{d}/garbage"], "is not a bench summary (not valid JSON"),
    (["report", "{d}/list"], "is not an hcci-mpc bench summary"),
    (["report", "{d}/empty"], "is not an hcci-mpc bench summary"),
    (["report", "{d}/results"], "is not an hcci-mpc bench summary"),
    (["report", "{d}/nowhere"], "no such folder"),
    (["bench", "--check", "{d}/empty.json"], "is not an hcci-mpc bench baseline"),
    (["bench", "--check", "{d}/list.json"], "is not an hcci-mpc bench baseline"),
    (["bench", "--check", "{d}/string.json"], "is not an hcci-mpc bench baseline"),
    (["bench", "--check", "{d}/garbage.json"], "cannot read baseline"),
    (["bench", "--check", "{d}/missing.json"], "--check: {d}/missing.json: no such file"),
    (["bench", "--check", "{d}/baseline.json", "--update-baseline", "{d}/b2.json"], "exclude each other"),
    (["bench", "--solvers", ""], "--solvers must name at least one method"),
    (["bench", "--solvers", " , "], "--solvers must name at least one method"),
    (["bench", "--solvers", "daqp-direct,cplex"], "unknown method(s) ['cplex']"),
    (["bench", "--cases", "1,4"], "--cases must be a comma-separated list from 1,2,3"),
    (["bench", "--cases", "1,1"], "--cases: 1 is given more than once"),
    (["bench", "--solvers", "daqp-direct,osqp-direct,daqp-direct"], "--solvers: daqp-direct is given more than once"),
    (["sweep", "--cases", "2,2", "--out", "{d}/s"], "--cases: 2 is given more than once"),
    (["sweep", "--plants", "elm,elm", "--out", "{d}/s"], "--plants: elm is given more than once"),
    (["sweep", "--solvers", "daqp-direct,daqp-direct", "--out", "{d}/s"], "--solvers: daqp-direct is given more than once"),
    (["sweep", "--disturbance", "none,none", "--out", "{d}/s"], "--disturbance: none is given more than once"),
    (["sweep", "--workers", "1000", "--out", "{d}/s"], "--workers: expected 0 (serial) to"),
    (["bench", "--cycles", "1"], "--cycles: expected an integer in [10, 200,000]"),
    (["bench", "--plant", "dyno"], "--plant: invalid choice"),
    (["engine", "--input", "{d}/binary.csv", "--out", "{d}/o.csv"], "not a text CSV file"),
    (["engine", "--input", "{d}/dup.csv", "--out", "{d}/o.csv"], "appear more than once"),
    (["engine", "--input", "{d}/in.csv", "--out", "{d}/o.csv", "--cycles", "5"], "with --input the file sets it"),
    (["engine", "--input", "{d}/in.csv", "--out", "{d}/in.csv"], "is the --input file"),
    (["engine", "--input", "{d}/nope.csv", "--out", "{d}/o.csv"], "--input: {d}/nope.csv: no such file"),
    (["closed-loop", "--solver", "magic", "--out", "{d}/c"], "unknown method 'magic'; available:"),
    (["closed-loop", "--cycles", "1", "--out", "{d}/c"], "--cycles: expected an integer in [2, 200,000]"),
    (["identify", "--out", "{d}/i", "--sizes", "10,400,400"], "sizes['train'] must be in [50, 1,000,000]"),
    (["identify", "--out", "{d}/i", "--sizes", "100000000000,400,400"], "sizes['train'] must be in [50, 1,000,000]"),
    (["closed-loop", "--cycles", "100000000000", "--out", "{d}/c"], "--cycles: expected an integer in [2, 200,000]"),
    (["sweep", "--cycles", "10000000000000", "--out", "{d}/s"], "--cycles: expected an integer in [10, 200,000]"),
    (["bench", "--cycles", "100000000000", "--out", "{d}/b"], "--cycles: expected an integer in [10, 200,000]"),
    (["qp-export", "--case", "2", "--cycles", "100000000000", "--out", "{d}/q.npz"], "--cycles: expected an integer in [2, 200,000]"),
    (["engine", "--cycles", "10000000000", "--out", "{d}/o.csv"], "--cycles: expected an integer in [1, 200,000]"),
    (["closed-loop", "--case", "2", "--plant", "elm", "--cycles", "5", "--out", "{d}/results"], "holds the results of 'hcci-mpc bench'"),
    (["sweep", "--cases", "1", "--plants", "elm", "--cycles", "10", "--out", "{d}/results"], "holds the results of 'hcci-mpc bench'"),
    (["identify", "--out", "{d}/i", "--sizes", "1,2"], "--sizes: expected three integers"),
    (["closed-loop", "--backoff", "-1", "--out", "{d}/c"], "--backoff: expected a finite number >= 0"),
]


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(c[0][:3]) + f" #{i}" for i, c in enumerate(CASES)])
def test_bad_input_exits_2_with_a_named_message_and_changes_nothing(disk, capsys, argv, message):
    before = snapshot(disk)
    assert main([a.format(d=disk) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message.format(d=disk) in err and "Traceback" not in err
    assert snapshot(disk) == before  # nothing written, nothing lost


def test_a_bom_header_is_read(tmp_path):
    (tmp_path / "in.csv").write_bytes("\ufeffFM,EVC,SOI\n22,-110,320\n23,-108,330\n".encode())
    assert main(["engine", "--input", str(tmp_path / "in.csv"), "--out", str(tmp_path / "o.csv")]) == 0
    assert len((tmp_path / "o.csv").read_text().splitlines()) == 3


def test_nan_in_a_toml_bound_names_that_bound(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("constrained_states = [3]\nx_min = [-1e9]\nx_max = [nan]\n")
    with pytest.raises(InputRangeError, match=r"MPCConfig\.x_max: must be numbers, not NaN"):
        MPCConfig.from_toml(p)


def test_debug_shows_the_traceback():
    with pytest.raises(InputRangeError, match="unknown method"):  # raised, not turned into exit 2
        main(["--debug", "bench", "--solvers", "cplex"])
