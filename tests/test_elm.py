"""ELM: estimator contract, ridge solve, Jacobian, CasADi export, JSON save/load."""

import json
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcci_mpc.exceptions import InputRangeError, ModelFormatError, NotFittedError, ShapeError
from hcci_mpc.model.elm import ARX, ELM, features, ridge_solve, rmse_scaled


def toy_system(K=3000, seed=0):
    """A small nonlinear 2-output, 3-input system with noise, row convention of the data sets."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, size=(K, 3)) * [1.0, 2.0, 0.5] + [0.0, 1.0, 3.0]
    z = np.zeros((K, 2))
    for k in range(K - 1):
        z[k + 1, 0] = 0.6 * np.tanh(z[k, 0] + u[k, 0]) + 0.2 * u[k, 1]
        z[k + 1, 1] = 0.5 * z[k, 1] + 0.3 * np.sin(u[k, 2]) * z[k, 0] + 0.1 * u[k, 0] ** 2
    return u, z + 0.001 * rng.standard_normal(z.shape)


@pytest.fixture(scope="module")
def fitted():
    u, z = toy_system()
    return ELM(n_hidden=30, ridge=1e-6, random_state=1).fit(u, z), u, z


def test_fit_returns_self_and_sets_learned_attributes(fitted):
    m, u, z = fitted
    for attr in ("Wr_", "br_", "W_", "z_min_", "z_max_", "u_min_", "u_max_"):
        assert hasattr(m, attr)
    assert m.Wr_.shape == (5, 30) and m.W_.shape == (30, 2)
    assert ELM().get_params() == {"n_hidden": 20, "ridge": 1e-3, "order": 1, "activation": "sigmoid", "random_state": 0}


def test_unfitted_model_raises_clear_error():
    with pytest.raises(NotFittedError, match="not fitted"):
        ELM().predict(np.zeros((5, 3)), np.zeros((5, 6)))
    with pytest.raises(NotFittedError):
        ELM().to_casadi()


def test_paper_structure_has_320_parameters():
    u, z = toy_system(500)
    z6 = np.hstack([z, z**2, z + 1, z * 3])[:, :6]
    u3 = u
    m = ELM().fit(u3, z6 + np.random.default_rng(0).normal(0, 1e-3, z6.shape))
    assert m.n_params_ == (6 + 3) * 20 + 20 + 20 * 6 == 320


def test_learns_toy_system_better_than_arx(fitted):
    m, _, _ = fitted
    u, z = toy_system(2000, seed=5)
    r_elm = m.score(u, z)
    r_arx = ARX().fit(*toy_system()).score(u, z)
    assert r_elm < 0.5 * r_arx
    sim = m.simulate(u, z[:1])
    assert rmse_scaled(z[1:], sim, m.z_min_, m.z_max_) < 2.5 * r_elm


def test_simulate_first_step_equals_one_step_prediction(fitted):
    m, u, z = fitted
    np.testing.assert_allclose(m.simulate(u[:50], z[:1])[0], m.predict(u[:50], z[:50])[0], rtol=1e-13)


def test_ridge_solve_matches_normal_equations():
    rng = np.random.default_rng(3)
    H, Y = rng.normal(size=(200, 15)), rng.normal(size=(200, 4))
    lam = 0.7
    W_ne = np.linalg.solve(H.T @ H + lam * np.eye(15), H.T @ Y)
    np.testing.assert_allclose(ridge_solve(H, Y, lam), W_ne, rtol=1e-10, atol=1e-12)


def test_features_order_two_layout():
    u = np.arange(12.0).reshape(4, 3)
    z = 100 + np.arange(8.0).reshape(4, 2)
    X = features(u, z, 2)
    assert X.shape == (3, 10)
    np.testing.assert_array_equal(X[0], np.concatenate([u[1], u[0], z[1], z[0]]))


def test_higher_order_model_fits_and_simulates():
    u, z = toy_system(1500)
    m = ELM(n_hidden=25, order=2, random_state=0).fit(u, z)
    assert m.predict(u, z).shape == (1498, 2)
    assert m.simulate(u[:100], z[:2]).shape == (98, 2)
    with pytest.raises(ShapeError):
        m.jacobian(z[0], u[0])


@pytest.mark.parametrize(
    "kwargs, field",
    [({"n_hidden": 0}, "n_hidden"), ({"ridge": -1.0}, "ridge"), ({"order": 0}, "order"), ({"activation": "relu"}, "activation")],
)
def test_bad_hyperparameters_name_the_field(kwargs, field):
    u, z = toy_system(100)
    with pytest.raises(InputRangeError, match=field):
        ELM(**kwargs).fit(u, z)


def test_bad_training_data():
    u, z = toy_system(100)
    with pytest.raises(ShapeError):
        ELM().fit(u[:50], z)
    z_nan = z.copy()
    z_nan[3, 1] = np.nan
    with pytest.raises(InputRangeError, match="finite"):
        ELM().fit(u, z_nan)
    with pytest.raises(InputRangeError, match="vary"):
        ELM().fit(u, np.ones_like(z))


@pytest.mark.parametrize("activation", ["sigmoid", "tanh"])
def test_jacobian_matches_casadi_and_finite_differences(activation):
    u, z = toy_system()
    m = ELM(n_hidden=20, ridge=1e-3, activation=activation, random_state=2).fit(u, z)
    _, jac = m.to_casadi()
    rng = np.random.default_rng(9)
    for _ in range(10):
        k = rng.integers(len(u))
        zk = z[k] + rng.normal(0, 0.05, 2)
        uk = u[k] + rng.normal(0, 0.05, 3)
        A, B = m.jacobian(zk, uk)
        A_ca, B_ca = (np.array(v) for v in jac(zk, uk))
        J = np.hstack([A, B])
        J_ca = np.hstack([A_ca, B_ca])
        assert np.max(np.abs(J - J_ca)) / np.max(np.abs(J_ca)) < 1e-6
        # central differences, step scaled to each variable's range
        x0 = np.concatenate([zk, uk])
        J_fd = np.empty_like(J)
        for j in range(5):
            h = 1e-6 * (np.concatenate([m.z_max_ - m.z_min_, m.u_max_ - m.u_min_]))[j]
            xp, xm = x0.copy(), x0.copy()
            xp[j] += h
            xm[j] -= h
            J_fd[:, j] = (m.f(xp[:2], xp[2:]) - m.f(xm[:2], xm[2:])) / (2 * h)
        assert np.max(np.abs(J - J_fd)) / np.max(np.abs(J)) < 1e-6


def test_casadi_function_equals_numpy_model(fitted):
    m, u, z = fitted
    f, _ = m.to_casadi()
    for k in range(0, 2000, 97):
        np.testing.assert_allclose(np.array(f(z[k], u[k])).ravel(), m.f(z[k], u[k]), rtol=1e-12, atol=1e-12)


def test_casadi_files_load_in_fresh_python_with_casadi_only(fitted, tmp_path):
    m, u, z = fitted
    f, jac = m.to_casadi()
    f.save(str(tmp_path / "elm.casadi"))
    jac.save(str(tmp_path / "elm_jacobian.casadi"))
    expected = m.f(z[10], u[10])
    code = (
        "import sys, casadi\n"
        "assert 'hcci_mpc' not in sys.modules\n"
        f"f = casadi.Function.load({str(tmp_path / 'elm.casadi')!r})\n"
        f"j = casadi.Function.load({str(tmp_path / 'elm_jacobian.casadi')!r})\n"
        f"print(f({z[10].tolist()}, {u[10].tolist()}).full().ravel().tolist(), j.n_out())\n"
    )
    out = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True, check=True).stdout
    values, n_out = out.rsplit(" ", 1)
    np.testing.assert_allclose(json.loads(values), expected, rtol=1e-12)
    assert int(n_out) == 2


def test_json_round_trip_is_exact(fitted, tmp_path):
    m, u, z = fitted
    m.save(tmp_path / "m.json", note="x")
    m2 = ELM.load(tmp_path / "m.json")
    np.testing.assert_array_equal(m2.predict(u, z), m.predict(u, z))
    assert m2.get_params() == m.get_params()


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda d: d.update(format="something-else"), "not an hcci-mpc ELM"),
        (lambda d: d.update(format_version=99), "format_version"),
        (lambda d: d["weights"].pop("W"), "incomplete"),
        (lambda d: d["weights"].update(W=[[1.0, 2.0]]), "'W' has shape"),
        (lambda d: d["scaling"].update(z_min=d["scaling"]["z_max"]), "max <= min"),
        (lambda d: d["weights"]["br"].__setitem__(0, float("nan")), "non-finite"),
    ],
)
def test_corrupt_model_files_say_what_is_wrong(fitted, tmp_path, corrupt, message):
    m, _, _ = fitted
    d = m.to_dict()
    corrupt(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ModelFormatError, match=message):
        ELM.load(p)


def test_truncated_or_missing_file(tmp_path):
    p = tmp_path / "t.json"
    p.write_text('{"format": "hcci-mpc/elm", "weig')
    with pytest.raises(ModelFormatError, match="not valid JSON"):
        ELM.load(p)
    with pytest.raises(ModelFormatError, match="cannot read"):
        ELM.load(tmp_path / "missing.json")


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40))
def test_seeded_fit_is_deterministic(seed, n_hidden):
    u, z = toy_system(300)
    a = ELM(n_hidden=n_hidden, random_state=seed).fit(u, z)
    b = ELM(n_hidden=n_hidden, random_state=seed).fit(u, z)
    assert a.W_.tobytes() == b.W_.tobytes() and a.Wr_.tobytes() == b.Wr_.tobytes()


def test_arx_recovers_a_linear_system():
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (500, 1))
    z = np.zeros((500, 1))
    for k in range(499):
        z[k + 1] = 0.8 * z[k] + 0.5 * u[k] + 0.1
    m = ARX(ridge=0.0).fit(u, z)
    np.testing.assert_allclose(m.simulate(u, z[:1]), z[1:], atol=1e-9)
    assert isinstance(ca.__version__, str)
