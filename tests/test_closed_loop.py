"""The paper's three cases in closed loop (seeded, exact solver): limits, tracking, Rmax, sinusoid."""

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.problem.cases import get_case, step_starts
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.metrics import settle_cycles
from hcci_mpc.sim.plants import ELMPlant, EnginePlant

K = 1200  # 20 reference steps of 60 cycles

DAQP = solvers.get("daqp-direct").session_factory()


@pytest.fixture(scope="module")
def runs(model):
    out = {}
    for case in (1, 2, 3):
        ref = get_case(case).reference(K, seed=0)
        for plant in ("elm", "engine"):
            p = ELMPlant(model, seed=0) if plant == "elm" else EnginePlant(seed=0)
            out[(case, plant)] = run_closed_loop(p, LinearMPC(model, get_case(case).config(), DAQP), ref)
    return out


@pytest.mark.parametrize("case", [1, 2, 3])
@pytest.mark.parametrize("plant", ["elm", "engine"])
def test_actuator_and_increment_limits_never_violated(runs, case, plant):
    res = runs[(case, plant)]
    cfg = get_case(case).config()
    assert np.all(res.u >= np.array(cfg.u_min)) and np.all(res.u <= np.array(cfg.u_max))
    du = np.diff(np.vstack([np.array([22.0, -110.0, 320.0]), res.u]), axis=0)
    assert np.all(du >= np.array(cfg.du_min) - 1e-9) and np.all(du <= np.array(cfg.du_max) + 1e-9)
    assert res.counters["bound_clips"] == 0 and res.counters["fallback_hold"] == 0


def test_case1_tracks_the_steps(runs):
    res = runs[(1, "elm")]
    starts = step_starts(res.reference)
    settled = [settle_cycles(res.z, res.reference, s) for s in starts]
    assert len(starts) >= 15
    assert sum(s is not None for s in settled) >= 0.9 * len(starts)


def test_case1_on_the_virtual_engine_tracks_most_steps(runs):
    res = runs[(1, "engine")]
    starts = step_starts(res.reference)
    assert sum(settle_cycles(res.z, res.reference, s) is not None for s in starts) >= 0.8 * len(starts)


def test_case2_holds_rmax_by_retarding_combustion(runs):
    r1, r2 = runs[(1, "elm")], runs[(2, "elm")]
    exc1 = np.sum(r1.z[1:, 3] > 3.5)
    exc2 = np.sum(r2.z[1:, 3] > 3.5)
    assert exc1 >= 50  # without the constraint the references drive Rmax above 3.5
    assert exc2 <= 0.5 * exc1  # with it, only excursions driven by the noisy linearization remain
    hot = r1.z[1:, 3] > 3.5
    # the controller moves its inputs to hold Rmax: later EVC (less residual) and later SOI
    # (less NVO heat release) retard combustion, and a little less fuel
    du = (r2.u[hot] - r1.u[hot]).mean(axis=0)
    assert du[1] > 0.5 and du[0] < 0
    assert (r2.z[1:][hot, 1] - r1.z[1:][hot, 1]).mean() < 0  # CA50 later
    assert (r2.z[1:][hot, 3] - r1.z[1:][hot, 3]).mean() < 0  # Rmax lower


@pytest.mark.parametrize("plant", ["elm", "engine"])
def test_case3_tracks_the_sinusoid(runs, plant):
    res = runs[(3, plant)]
    ma = np.array([res.z[k - 4 : k + 1, :2].mean(axis=0) for k in range(5, K + 1)])
    err = ma - res.reference[5 : K + 1]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    assert rmse[0] <= 0.05 and rmse[1] <= 1.5


def test_every_solver_sees_the_same_noise(model):
    ref = get_case(1).reference(120, seed=3)
    a = run_closed_loop(ELMPlant(model, seed=9), LinearMPC(model, get_case(1).config(), DAQP), ref)
    quadprog = solvers.get("qpsolvers-quadprog").session_factory()
    b = run_closed_loop(ELMPlant(model, seed=9), LinearMPC(model, get_case(1).config(), quadprog), ref)
    np.testing.assert_allclose(a.z, b.z, atol=1e-8)  # same noise and same (exact) solutions


def test_noise_in_state_switch_changes_the_plant(model):
    ref = get_case(3).reference(100, seed=0)
    off = run_closed_loop(ELMPlant(model, seed=1), LinearMPC(model, MPCConfig(), DAQP), ref)
    on = run_closed_loop(ELMPlant(model, seed=1, noise_in_state=True), LinearMPC(model, MPCConfig(), DAQP), ref)
    assert not np.allclose(off.z, on.z)


def test_the_quick_case_2_has_its_rmax_constraint_active(model):
    """The quick bench's 180-cycle references (seed 0) drive case 1 over the limit, so case 2 is not case 1."""
    ref = get_case(1).reference(180, seed=0)
    free = run_closed_loop(ELMPlant(model, seed=0), LinearMPC(model, get_case(1).config(), DAQP), ref)
    held = run_closed_loop(ELMPlant(model, seed=0), LinearMPC(model, get_case(2).config(), DAQP, report_active=True), ref)
    assert free.z[1:, 3].max() > 3.5
    assert sum(i["active"].get("x_max", 0) > 0 for i in held.infos) >= 10  # cycles with an active Rmax row
    assert held.z[1:, 3].max() < free.z[1:, 3].max()


def test_a_short_reference_is_a_prefix_of_a_long_one():
    for case in (1, 2, 3):
        short, long = get_case(case).reference(100, seed=4), get_case(case).reference(600, seed=4)
        np.testing.assert_array_equal(short[:100], long[:100])


def test_the_plant_reports_its_truth_beside_the_measurement(model):
    ref = get_case(2).reference(200, seed=1)
    res = run_closed_loop(EnginePlant(seed=1), LinearMPC(model, get_case(2).config(), DAQP), ref)
    noise = (res.z - res.z_true)[1:]
    sigma = np.array(EnginePlant(seed=1).engine.params.sigma_meas)
    assert np.all(np.abs(noise.std(axis=0) / sigma - 1.0) < 0.3)  # the difference is the measurement noise
    elm = run_closed_loop(ELMPlant(model, seed=1), LinearMPC(model, get_case(2).config(), DAQP), ref)
    assert np.all(elm.z[:, 2:] == elm.z_true[:, 2:]) and np.all(elm.z[1:, :2] != elm.z_true[1:, :2])


def test_rmax_figures_on_a_known_trajectory():
    from hcci_mpc.sim.metrics import rmax_figures

    z = np.zeros((41, 6))
    z[1:, 3] = 3.0
    z[11:31, 3] = 4.0  # 20 cycles at 4 bar/deg: exactly one 20-cycle window has mean 4 > 3.5, neighbours above too
    f = rmax_figures(z, "_true")
    assert f["rmax_excursions_true"] == 20 and f["rmax_share_true"] == 0.5 and f["rmax_excursion_max_true"] == 0.5
    windows = np.convolve(z[1:, 3], np.ones(20) / 20, mode="valid")
    assert f["rmax_window_share_true"] == np.mean(windows > 3.5) and 0 < f["rmax_window_share_true"] < 1


def test_tail_errors_on_a_known_trajectory():
    from hcci_mpc.sim.metrics import tail_errors

    z, ref = np.zeros((121, 6)), np.zeros((121, 2))
    ref[60:] = [1.0, 2.0]
    z[30:60, 0] = 0.1  # cycles 31-59 of the first step's last 30 (31-60) at 0.1 bar
    z[90:121, 0], z[90:121, 1] = 0.95, 2.2  # the second step's last 30 cycles 0.05 bar and 0.2 deg off
    imep, ca50 = tail_errors(z, ref, [60])
    assert imep == pytest.approx((29 * 0.1 / 30 + 0.05) / 2) and ca50 == pytest.approx(0.1)
