"""Virtual engine: calibration targets, sensitivities, noise, determinism, bad input."""

import numpy as np
import pytest

from hcci_mpc.constants import CA50, IMEP, LAMBDA, PAPER_NOISE_STD, PMAX, RMAX, U_MAX, U_MIN, U_NOMINAL
from hcci_mpc.engine.virtual import EngineParams, VirtualEngine, steady_state
from hcci_mpc.exceptions import InputRangeError, ShapeError
from hcci_mpc.model.experiments import aprbs

NOMINAL = np.array([22.0, -110.0, 320.0])


@pytest.fixture(scope="module")
def z_nominal():
    return steady_state(NOMINAL)


def test_nominal_point_calibration(z_nominal):
    z = z_nominal
    assert abs(z[CA50] - (-7.6)) <= 1.5
    assert abs(z[IMEP] - 2.95) <= 0.2
    assert 30.0 <= z[PMAX] <= 40.0
    assert 2.0 <= z[RMAX] <= 3.5
    assert 1.1 <= z[LAMBDA] <= 1.45


def test_steady_state_sensitivity_signs(z_nominal):
    z0 = z_nominal
    z_fm = steady_state(NOMINAL + [1.0, 0, 0])
    z_evc = steady_state(NOMINAL + [0, 3.0, 0])
    z_soi = steady_state(NOMINAL + [0, 0, 20.0])
    assert z_fm[IMEP] > z0[IMEP]  # more fuel: more work
    assert z_fm[CA50] > z0[CA50]  # ... and earlier combustion (CA50 closer to 0)
    assert z_evc[CA50] < z0[CA50]  # later EVC: less residual, later combustion
    assert z_soi[CA50] < z0[CA50]  # later SOI: less NVO heat release, later combustion
    assert z_fm[LAMBDA] < z0[LAMBDA] < z_evc[LAMBDA]


def test_aprbs_over_the_box_covers_the_paper_ranges():
    rng = np.random.default_rng(7)
    B, K = 8, 1000
    U = aprbs(K * B, U_MIN, U_MAX, 5, 25, rng).reshape(K, B, 3)
    eng = VirtualEngine(batch=B, seed=3)
    Z = eng.run(U).reshape(-1, 6)
    p5, p95 = np.percentile(Z, [5, 95], axis=0)
    assert p5[CA50] <= -13.0 and p95[CA50] >= -4.0
    assert p5[IMEP] <= 2.6 and p95[IMEP] >= 3.2
    assert np.mean(Z[:, RMAX] > 3.5) >= 0.05


def test_default_noise_matches_paper_total_variability():
    eng = VirtualEngine(seed=11)
    Z = np.array([eng.step(NOMINAL) for _ in range(3000)])[100:]
    sd = Z.std(axis=0)
    assert 0.7 * PAPER_NOISE_STD["CA50"] <= sd[CA50] <= 1.3 * PAPER_NOISE_STD["CA50"]
    assert 0.7 * PAPER_NOISE_STD["IMEP"] <= sd[IMEP] <= 1.3 * PAPER_NOISE_STD["IMEP"]


def test_noise_sources_switch_separately():
    quiet = VirtualEngine(process_noise=False, measurement_noise=False)
    z_a, z_b = quiet.step(NOMINAL), quiet.step(NOMINAL)
    np.testing.assert_allclose(z_a, z_b, rtol=1e-6)  # starts at the nominal steady state
    meas = VirtualEngine(process_noise=False, measurement_noise=True, seed=1)
    Zm = np.array([meas.step(NOMINAL) for _ in range(400)])
    sigma = np.asarray(EngineParams().sigma_meas)
    np.testing.assert_allclose(Zm.std(axis=0), sigma, rtol=0.2)
    np.testing.assert_allclose(Zm.mean(axis=0), z_a, atol=4 * sigma.max() / np.sqrt(400) * 3)
    proc = VirtualEngine(process_noise=True, measurement_noise=False, seed=1)
    Zp = np.array([proc.step(NOMINAL) for _ in range(400)])
    assert Zp[:, CA50].std() > 0.2  # process noise moves the combustion
    assert Zp[:, CA50].std() < Zm[:, CA50].std() * 1.5


def test_same_seed_same_bits_and_other_seed_differs():
    e1, e2, e3 = VirtualEngine(seed=5), VirtualEngine(seed=5), VirtualEngine(seed=6)
    z1 = np.array([e1.step(NOMINAL) for _ in range(50)])
    z2 = np.array([e2.step(NOMINAL) for _ in range(50)])
    z3 = np.array([e3.step(NOMINAL) for _ in range(50)])
    assert z1.tobytes() == z2.tobytes()
    assert not np.array_equal(z1, z3)


def test_batch_equals_independent_single_engines():
    u = np.array([[20.0, -115.0, 300.0], [24.0, -105.0, 350.0], [22.0, -110.0, 320.0]])
    batch = VirtualEngine(batch=3, process_noise=False, measurement_noise=False)
    Zb = np.array([batch.step(u) for _ in range(20)])
    for i in range(3):
        single = VirtualEngine(process_noise=False, measurement_noise=False)
        Zs = np.array([single.step(u[i]) for _ in range(20)])
        np.testing.assert_allclose(Zb[:, i], Zs, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "u, field",
    [
        ([18.9, -110, 320], "FM"),
        ([25.1, -110, 320], "FM"),
        ([22, -122, 320], "EVC"),
        ([22, -99, 320], "EVC"),
        ([22, -110, 271], "SOI"),
        ([22, -110, 376], "SOI"),
        ([np.nan, -110, 320], "FM"),
        ([22, np.inf, 320], "EVC"),
    ],
)
def test_inputs_outside_box_raise_and_leave_state(u, field):
    eng = VirtualEngine(seed=2)
    eng.step(NOMINAL)
    before = eng.state.copy()
    with pytest.raises(InputRangeError, match=field):
        eng.step(u)
    assert np.array_equal(eng.state, before)


def test_bad_shapes_and_types_raise():
    eng = VirtualEngine(batch=2)
    with pytest.raises(ShapeError, match="shape"):
        eng.step([22, -110])
    with pytest.raises(ShapeError):
        eng.step(np.zeros((3, 3)) + NOMINAL)
    with pytest.raises(InputRangeError):
        eng.step(["a", "b", "c"])
    with pytest.raises(InputRangeError, match="batch"):
        VirtualEngine(batch=0)


def test_run_names_the_bad_cycle():
    eng = VirtualEngine()
    U = np.tile(NOMINAL, (10, 1))
    U[7, 2] = 400.0
    with pytest.raises(InputRangeError, match="SOI at cycle 7"):
        eng.run(U)


def test_cold_misfired_engine_recovers():
    eng = VirtualEngine(process_noise=False, measurement_noise=False)
    eng.reset(np.array([350.0, 0.0, 0.23, 4e-4, 360.0]))  # cold residual, cold walls
    first = eng.step(NOMINAL)
    assert eng.last_info["partial"][0] and eng.last_info["guard"][0]
    assert first[IMEP] < 1.0  # a misfire
    partial = []
    Z = []
    for _ in range(1000):
        Z.append(eng.step(NOMINAL))
        partial.append(eng.last_info["partial"][0])
    Z = np.array(Z)
    z_ss = steady_state(NOMINAL)
    assert not any(partial[-500:])  # firing normally again
    assert abs(Z[-1, IMEP] - z_ss[IMEP]) < 0.05
    assert abs(Z[-1, CA50] - z_ss[CA50]) < 1.0  # walls warmed up (150-cycle time constant)


@pytest.mark.slow
def test_symmetric_nvo_switch_lowers_lambda_faster():
    p_sym = EngineParams(symmetric_nvo=True)
    lo, hi = np.array([22.0, -116.0, 320.0]), np.array([22.0, -104.0, 320.0])
    d_fixed = steady_state(hi)[LAMBDA] - steady_state(lo)[LAMBDA]
    d_sym = steady_state(hi, p_sym)[LAMBDA] - steady_state(lo, p_sym)[LAMBDA]
    assert d_sym > d_fixed > 0
    assert np.all(U_NOMINAL == NOMINAL)
