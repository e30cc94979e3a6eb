"""The ECU profiles (issue 27 item 2): the deadline from the engine's speed, the fit of a worst case, bad values."""

import json

import pytest

from hcci_mpc.bench.ecu_fit import fit_section, worst_by_target
from hcci_mpc.embedded.profiles import PROFILES_FILE, cycle_ms, fit_table, get_profile, load_profiles
from hcci_mpc.exceptions import InputRangeError


def test_one_engine_cycle_is_720_degrees():
    assert cycle_ms(1800) == pytest.approx(66.6667, abs=1e-4)
    assert cycle_ms(2500) == pytest.approx(48.0) and cycle_ms(6000) == pytest.approx(20.0)


@pytest.mark.parametrize("rpm", [0, -100, float("nan"), float("inf")])
def test_a_speed_that_is_not_one_is_refused_by_name(rpm):
    with pytest.raises(InputRangeError, match="rpm"):
        cycle_ms(rpm)


def test_the_three_profiles_are_data_and_a_bad_one_is_named():
    profiles = load_profiles()
    assert {"m7-480", "m7-240", "m4-168"} <= set(profiles)
    assert [profiles[n].clock_mhz for n in ("m7-480", "m7-240", "m4-168")] == [480.0, 240.0, 168.0]
    assert json.loads(PROFILES_FILE.read_text())["profiles"][0]["name"] == "m7-480"  # the file is the source
    with pytest.raises(InputRangeError, match="known: m7-480"):
        get_profile("m3-72")
    with pytest.raises(InputRangeError, match=r"share must be in \(0, 1\]"):
        profiles["m7-480"].deadline_us(1800, share=1.5)


def test_the_fit_is_the_worst_case_at_the_worst_cpi_within_the_share():
    p = get_profile("m7-480")  # 480 MHz, CPI up to 1.5, a quarter of the cycle
    assert p.deadline_us(2500) == pytest.approx(12_000.0)
    n = 12_000.0 * 480 / 1.5  # exactly the deadline at 2500 rpm
    assert p.fits(n, 2500) and not p.fits(n + 10, 2500) and p.fits(n + 10, 2400)
    assert p.max_rpm(n) == pytest.approx(2500.0)
    slow = get_profile("m4-168")
    assert slow.max_rpm(n) < p.max_rpm(n)  # the same count on a slower core fits lower speeds only


def test_the_fit_table_and_the_report_answer_read_the_emulated_worst_case():
    figs = {
        "c-step-small": {"emulated_by_target": {"m7": {"instructions": {"max": 50_000}}, "m4": {"instructions": {"max": 52_000}}}},
        "c-step-huge": {"emulated_by_target": {"m7": {"instructions": {"max": 50_000_000}}}},
        "daqp-direct": {"not_measured": "no C step"},
    }
    worst = worst_by_target(figs)
    assert worst == {"c-step-small": {"m7": 50_000, "m4": 52_000}, "c-step-huge": {"m7": 50_000_000}}
    rows = {(r["method"], r["profile"]): r for r in fit_table(worst)}
    assert rows[("c-step-small", "m4-168")]["fits_6000_rpm"] and not rows[("c-step-huge", "m7-480")]["fits_1800_rpm"]
    assert ("c-step-huge", "m4-168") not in rows  # not emulated on the M4
    text = "\n".join(fit_section(figs, {"c-step-small": 0.01, "c-step-huge": 0.0}))
    assert "**m7-480**" in text and "**c-step-small** fits up to >= 6,000 rpm" in text  # the huge one is too slow
    assert "| c-step-huge | < 1,000 | < 1,000 | not emulated |" in text
    assert fit_section({"daqp-direct": {"not_measured": "x"}}, {}) == []


def _pil_row(step, target, n_max):
    stats = {"rmse_imep": 0.04, "rmse_ca50": 1.5, "closed_loop_cost": 10.0, "statuses": {"solved": 5}}
    return {
        "request": {"controller": step, "case": 2, "target": target, "precision": "single", "cycles": 5},
        "instructions": {"median": n_max / 2, "p99": n_max, "max": n_max},
        "largest_move_difference_vs_host_build": 3e-5,
        "loops_stay_together": True,
        "largest_move_difference_pil_loop_vs_host_loop": 3e-5,
        "pil": stats,
        "host": stats,
        "loss_vs_nmpc": {"pil": 0.01, "host": 0.01},
        "toolchain": "test",
    }


def test_the_ecu_answer_is_built_from_the_saved_runs_alone(tmp_path):
    """The answer's fit table reads each core's worst case: the M7 rows from the M7 runs and the stress set, the M4
    profile from the M4 runs; a damaged input is a clear error and nothing is written."""
    from hcci_mpc.bench.ecu_answer import write_answer
    from hcci_mpc.bench.ecu_profile import part_of
    from hcci_mpc.exceptions import DataFileError

    (tmp_path / "pil.json").write_text(json.dumps({"rows": [_pil_row("c-step-a", "m7", 60_000)]}))
    (tmp_path / "pil_m4.json").write_text(json.dumps({"rows": [_pil_row("c-step-a", "m4", 61_000)]}))
    stress = {"controller": "c-step-a", "host_cold": {"iterations": {"median": 2, "p99": 5, "max": 9}}, "states_at_the_cap": 0}
    stress["emulated_m7_single_O2"] = {
        "stress_set_cold": {"median": 1, "p99": 2, "max": 10_000_000, "states": 4},
        "closed_loop": {"max": 5},
    }
    (tmp_path / "stress.json").write_text(json.dumps({"rows": [stress]}))
    text = write_answer(tmp_path).read_text()
    m7_480 = get_profile("m7-480").max_rpm(10_000_000)  # the stress set's worst case: 31 ms, under 1,000 rpm there
    assert m7_480 < 1000 and "| c-step-a | 60,000; 10,000,000 | 61,000 | >= 6,000; < 1,000 |" in text
    assert (tmp_path / "ecu_fit.png").stat().st_size > 1000
    (tmp_path / "stress.json").write_text("{not json")
    before = (tmp_path / "README.md").read_text()
    with pytest.raises(DataFileError, match="stress.json"):
        write_answer(tmp_path)
    assert (tmp_path / "README.md").read_text() == before
    assert part_of("hcci_predict_ltv") == "linearization and prediction" and part_of("daqp_ldp") == "QP solver"
    assert part_of("elm_lin").startswith("model") and part_of("step_policy").startswith("the step's own logic")


def test_the_highest_speed_stated_is_one_the_step_fits_at():
    """The hostile pass found "fits up to 1,800 rpm" for a step that overran at 1800 (the rpm rounded up) and
    fits(n, max_rpm(n)) false for a third of n (the division's rounding): neither may happen."""
    from hcci_mpc.embedded.profiles import speed_text

    for p in load_profiles().values():
        for n in range(1000, 2_000_000, 997):
            r = p.max_rpm(n)
            assert p.fits(n, r) and not p.fits(n, r * (1 + 1e-9))
    assert speed_text(5999.6) == "5,999" and speed_text(1799.73) == "1,799" and speed_text(6000.0) == ">= 6,000"
