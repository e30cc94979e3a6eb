"""The horizon ladder (``hcci-mpc bench --horizon``) and the report's plots: growth exponents with known answers,
the budget rule, panels of a readable size, the CLI's checks; one small run end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hcci_mpc.bench import horizons as H
from hcci_mpc.bench.report_plots import MAX_SERIES, family_style, panels_of
from hcci_mpc.cli.main import main


def _rows(method: str, times: dict[int, float], family: str = "linear-mpc") -> list[dict]:
    return [
        {"case": c, "plant": "elm", "method": method, "family": family, "n_y": n, "n_u": n, "clean_median_us": t * f, "clean_p99_us": 2 * t}
        for n, t in times.items()
        for c, f in ((1, 1.0), (2, 4.0))  # cases 4x apart: the geometric mean keeps the slope
    ]


def test_the_growth_exponent_is_the_log_log_slope_between_6_and_48():
    rows = _rows("cubic", {n: 2.0 * n**3 for n in (3, 6, 12, 24, 48)}) + _rows("linear", {3: 1e4, 6: 6.0, 12: 12.0, 48: 48.0})
    rows += _rows("one-point", {3: 5.0, 6: 7.0})
    g = H.growth(rows)
    assert g["cubic"] == pytest.approx(3.0) and g["linear"] == pytest.approx(1.0)  # N = 3 is outside the fit
    assert g["one-point"] is None


def test_the_report_sets_a_solvers_own_time_beside_its_step(tmp_path):
    """A method whose solver reports its own time (acados): the report's table gives it beside the clean step."""
    rows = _rows("own", {6: 100.0, 12: 200.0}, family="rti") + _rows("plain", {6: 10.0, 12: 20.0})
    for r in rows:
        r["inner_median_us"] = 0.25 * r["clean_median_us"] if r["method"] == "own" else None
    doc = {"horizons": [6, 12], "control_horizon": None, "rows": rows, "growth": H.growth(rows), "dropped": {}}
    text = H.write_horizon_report(tmp_path, doc).read_text()
    assert "| own | 50 of 200 | 100 of 400 |" in text  # geometric means over the cases (1x and 4x)
    assert "| plain |" in text.split("Solver's own time")[0] and "| plain |" not in text.split("Solver's own time")[1]


def test_a_method_over_the_cycle_budget_at_one_horizon_is_flagged():
    rows = _rows("slow", {12: 30_000.0})  # case 2 at 120 ms
    assert H.over_budget(rows, "slow", 12) == pytest.approx(120_000.0)
    assert H.over_budget(_rows("fast", {12: 100.0}), "fast", 12) is None


def test_panels_hold_at_most_ten_methods_family_by_family_and_colours_are_the_familys():
    rows = [{"method": f"qp{i:02d}", "capabilities": {"family": "linear-mpc"}} for i in range(13)]
    rows += [{"method": "rti", "capabilities": {"family": "rti"}}, {"method": "nmpc", "capabilities": {"family": "nmpc"}}]
    panels = panels_of(rows)
    assert [len(p) for p in panels] == [MAX_SERIES, 5] and sum(panels, []) == [f"qp{i:02d}" for i in range(13)] + ["rti", "nmpc"]
    style = family_style(rows)
    assert style["qp00"]["color"] == style["qp12"]["color"] != style["rti"]["color"]
    assert len({style[f"qp{i:02d}"]["marker"] for i in range(13)}) > 10


@pytest.mark.parametrize("argv", [["--horizon", "6,3"], ["--horizon", "0,3"], ["--horizon", "3,x"], ["--control-horizon", "2"]])
def test_bad_horizons_are_clear_errors(argv, capsys):
    assert main(["bench", "--quick", *argv]) == 2
    err = capsys.readouterr().err
    assert "horizon" in err and "Traceback" not in err


def test_a_two_horizon_run_writes_rows_per_n_and_its_report(tmp_path):
    out = tmp_path / "h"
    rc = main(
        [
            "bench",
            "--quick",
            "--horizon",
            "3,6",
            "--control-horizon",
            "2",
            "--cases",
            "2",
            "--cycles",
            "20",
            "--solvers",
            "daqp-direct,c-step-daqp",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    doc = json.loads((out / "horizons.json").read_text())
    assert {(r["method"], r["n_y"], r["n_u"]) for r in doc["rows"]} == {(m, n, 2) for m in ("daqp-direct", "c-step-daqp") for n in (3, 6)}
    assert all(np.isfinite(r["clean_median_us"]) and r["clean_median_us"] > 0 for r in doc["rows"])
    summary = json.loads((out / "N6" / "summary.json").read_text())
    assert summary["header"]["horizons"] == {"n_y": 6, "n_u": 2}  # the N = 6 bench ran at its own horizon
    assert (out / "horizons.md").read_text().count("| daqp-direct |") == 1 and (out / "plots" / "horizon_growth.png").exists()
