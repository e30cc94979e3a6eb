"""Damaged result files, one-loop sweeps, foreign folders and mistyped configurations (issue 15, item 5)."""

import json

import pytest

from hcci_mpc.cli.main import main
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.config import MPCConfig

SWEEP = ["sweep", "--seeds", "1", "--cases", "1", "--plants", "elm", "--cycles", "20", "--workers", "0", "--quiet"]
BENCH = ["bench", "--quick", "--solvers", "daqp-direct", "--cases", "2", "--cycles", "30", "--quiet"]


def test_a_one_seed_sweep_reports_means_without_intervals(tmp_path, capsys):
    assert main([*SWEEP, "--out", str(tmp_path / "s")]) == 0
    assert "(n = 1, no interval)" in (tmp_path / "s" / "report.md").read_text()
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("damage", [lambda b: b[:50], lambda b: b"garbage {", lambda b: b"[]"])
def test_a_damaged_sweep_row_is_computed_again_and_kept_aside(tmp_path, capsys, damage):
    out = tmp_path / "s"
    assert main([*SWEEP, "--out", str(out)]) == 0
    row = sorted((out / "sweep").glob("*.json"))[0]
    whole = json.loads(row.read_text())
    row.write_bytes(damage(row.read_bytes()))
    assert main([*SWEEP, "--out", str(out)]) == 0
    assert json.loads(row.read_text())["key"] == whole["key"]  # recomputed: the same loop, whole again
    assert (out / "sweep" / f"{row.name}.damaged").exists()  # never deleted
    assert "is damaged" in capsys.readouterr().err


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "b"
    assert main([*BENCH, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("pattern", ["reference/*.npz", "closed_loop/*.csv", "groups/*.json", "reference/*.multistart.json", "rows/*.csv"])
def test_a_damaged_bench_file_is_a_clear_report_error_and_computed_again_on_resume(bench_dir, tmp_path, capsys, pattern):
    import shutil

    out = tmp_path / "b"
    shutil.copytree(bench_dir, out)
    victim = sorted(out.glob(pattern))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    code = main(["report", str(out)])
    err = capsys.readouterr().err
    assert code in (0, 2) and "Traceback" not in err  # what the report reads is an error, the rest is unused
    if code == 2:
        assert "is damaged" in err
    assert main([*BENCH, "--out", str(out)]) == 0
    assert "is damaged" in capsys.readouterr().err
    assert main(["report", str(out)]) == 0
    assert list(out.rglob("*.damaged"))  # kept aside, never deleted


def test_a_second_closed_loop_with_other_settings_is_refused(tmp_path, capsys):
    out = str(tmp_path / "c")
    base = ["closed-loop", "--case", "2", "--plant", "elm", "--out", out]
    assert main([*base, "--cycles", "10"]) == 0
    before = (tmp_path / "c" / "case2_elm.csv").read_bytes()
    assert main([*base, "--cycles", "12"]) == 2
    assert "other settings (cycles 10 there, 12 here)" in capsys.readouterr().err
    assert (tmp_path / "c" / "case2_elm.csv").read_bytes() == before
    assert main([*base, "--cycles", "10"]) == 0  # the same run again is allowed (the same files)


def test_bench_and_sweep_refuse_each_others_folders(tmp_path, capsys):
    assert main([*SWEEP, "--out", str(tmp_path / "s")]) == 0
    before = (tmp_path / "s" / "summary.json").read_bytes()
    assert main([*BENCH, "--out", str(tmp_path / "s")]) == 2
    assert "holds the results of 'hcci-mpc sweep'" in capsys.readouterr().err
    assert (tmp_path / "s" / "summary.json").read_bytes() == before


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('n_y = "three"', "MPCConfig.n_y: must be an integer, got a string"),
        ("q1 = 5", "MPCConfig.q1: must be a list of numbers, got an integer"),
        ('u_min = ["a", 1, 2]', "MPCConfig.u_min: 'a' is not a number"),
        ("tracked = [0.5, 1]", "MPCConfig.tracked: must be a list of integers"),
        ("mode = 3", "MPCConfig.mode: must be a string, got an integer"),
        ('disturbance = ["output"]', "MPCConfig.disturbance: must be a string"),
        ('soft_l1 = "x"', "MPCConfig.soft_l1: must be a number, got a string"),
        ("gate_max_in_row = 2.5", "MPCConfig.gate_max_in_row: must be an integer, got a number"),
    ],
)
def test_wrong_types_in_a_toml_configuration_name_the_field(tmp_path, text, message):
    p = tmp_path / "c.toml"
    p.write_text(text + "\n")
    with pytest.raises(InputRangeError) as err:
        MPCConfig.from_toml(p)
    assert message in str(err.value)


def test_qp_export_with_non_finite_model_weights_is_a_clear_error(tmp_path, capsys):
    import shutil

    from hcci_mpc.model.identify import DEFAULT_MODEL_DIR

    bad = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, bad)
    doc = json.loads((bad / "elm.json").read_text())
    doc["weights"]["W"][0][0] = float("nan")
    (bad / "elm.json").write_text(json.dumps(doc))
    out = tmp_path / "q.npz"
    assert main(["qp-export", "--case", "2", "--cycles", "5", "--model", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "non-finite" in err and "Traceback" not in err and not out.exists()
