"""Condensing identity and the QP's cost and constraints, against step-by-step simulation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hcci_mpc.exceptions import InputRangeError, ShapeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import QPBuilder, prediction_matrices
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.qp import QP


def simulate(A, B, C, d1, d2, z, u_prev, du, n_y, n_u):
    """Step-by-step linear prediction: returns stacked y(k+1..k+Ny) and z(k+1..k+Ny)."""
    m = B.shape[1]
    u = u_prev.copy()
    ys, zs = [], []
    for j in range(n_y):
        if j < n_u:
            u = u + du[j * m : (j + 1) * m]
        z = A @ z + B @ u + d1
        zs.append(z)
        ys.append(C @ z + d2)
    return np.concatenate(ys), np.concatenate(zs)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 7),
    m=st.integers(1, 4),
    p=st.integers(1, 4),
    n_y=st.integers(1, 8),
    data=st.data(),
)
def test_condensed_prediction_equals_simulation(seed, n, m, p, n_y, data):
    n_u = data.draw(st.integers(1, n_y))
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
    d1, d2 = rng.normal(size=n), rng.normal(size=p)
    z, u_prev, du = rng.normal(size=n), rng.normal(size=m), rng.normal(size=n_u * m)
    pred = prediction_matrices(A, B, C, n_y, n_u)
    y_ref, _ = simulate(A, B, C, d1, d2, z, u_prev, du, n_y, n_u)
    y = pred.outputs(z, du, u_prev, d1, d2)
    assert np.max(np.abs(y - y_ref)) <= 1e-10 * max(1.0, np.max(np.abs(y_ref)))
    assert pred.U.shape == (n_y * p, n_u * m) and pred.V.shape == (n_y * p, m)


def random_linear_model(rng, n=6, m=3):
    A = 0.6 * rng.normal(size=(n, n)) / np.sqrt(n)
    B = rng.normal(size=(n, m)) * 0.05
    return A, B, rng.normal(size=n) * 0.1


@pytest.mark.parametrize("mode", ["hard", "soft"])
@pytest.mark.parametrize("case", [1, 2])
def test_builder_qp_cost_and_rows_equal_the_paper_on_the_linear_prediction(mode, case):
    cfg = get_case(case).config(mode=mode, n_y=4, n_u=2)
    rng = np.random.default_rng(case)
    A, B, d1 = random_linear_model(rng)
    z = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2])
    u_prev = np.array([22.0, -110.0, 320.0])
    R = np.tile([3.0, -6.0], (cfg.n_y, 1))
    qp = QPBuilder(cfg).build(A, B, d1, z, u_prev, R)
    C = np.eye(6)[list(cfg.tracked)]
    for _ in range(5):
        du = rng.normal(size=cfg.n_u * 3) * np.tile([1.0, 3.0, 10.0], cfg.n_u)
        y, zs = simulate(A, B, C, d1, np.zeros(2), z, u_prev, du, cfg.n_y, cfg.n_u)
        J = np.sum(np.tile(cfg.q1, cfg.n_y) * (R.ravel() - y) ** 2) + np.sum(np.tile(cfg.q2, cfg.n_u) * du**2)
        x = np.concatenate([du, np.zeros(qp.n - qp.n_du)])
        assert math.isclose(qp.objective(x) - (qp.q[qp.n_du :] @ x[qp.n_du :]), J, rel_tol=1e-10)
        r = qp.G @ x - qp.h
        blk = qp.block("y_max")
        np.testing.assert_allclose(r[blk.rows], y - np.tile(cfg.y_max, cfg.n_y), atol=1e-9)
        blk = qp.block("u_min")
        u_traj = u_prev + np.cumsum(du.reshape(cfg.n_u, 3), axis=0)
        np.testing.assert_allclose(r[blk.rows], (np.tile(cfg.u_min, cfg.n_u) - u_traj.ravel()), atol=1e-9)
        if case == 2:
            blk = qp.block("x_max")
            assert blk.stop - blk.start == cfg.n_y  # Rmax has an upper bound only
            np.testing.assert_allclose(r[blk.rows], zs.reshape(cfg.n_y, 6)[:, 3] - 3.5, atol=1e-9)
            assert qp.block("x_min").stop == qp.block("x_min").start
    if mode == "soft":
        assert qp.n == cfg.n_u * 3 + cfg.n_y * (2 + (case == 2))
        assert np.all(np.linalg.eigvalsh(qp.P) > 0)


def test_soft_mode_is_feasible_where_hard_mode_is_not():
    cfg = get_case(2).config(y_min=(3.4, -14.0))  # impossible: IMEP must jump above 3.4 bar
    rng = np.random.default_rng(0)
    A, B, d1 = random_linear_model(rng)
    z = np.array([2.6, -7.0, 35.0, 2.8, 31.0, 1.2])
    u_prev = np.array([22.0, -110.0, 320.0])
    R = np.tile([3.45, -6.0], (cfg.n_y, 1))
    soft = QPBuilder(cfg.replace(mode="soft")).build(A, B, d1, z, u_prev, R)
    x = np.zeros(soft.n)
    x[soft.n_du :] = 1e3  # any moves within the box plus large slacks satisfy every row
    assert soft.primal_residual(x) == 0.0


def test_qp_validation_names_the_problem():
    P, q, G, h = np.eye(2), np.zeros(2), np.ones((3, 2)), np.ones(3)
    QP(P, q, G, h)
    with pytest.raises(ShapeError, match="QP.P"):
        QP(np.eye(3), q, G, h)
    with pytest.raises(ShapeError, match="QP.h"):
        QP(P, q, G, np.ones(2))
    with pytest.raises(InputRangeError, match="QP.G contains NaN"):
        QP(P, q, np.full((3, 2), np.nan), h)
    with pytest.raises(InputRangeError, match="symmetric"):
        QP(np.array([[1.0, 2.0], [0.0, 1.0]]), q, G, h)


def test_dual_shift_moves_stages_forward():
    cfg = get_case(1).config()
    rng = np.random.default_rng(1)
    qp = QPBuilder(cfg).build(*random_linear_model(rng), np.zeros(6) + 1, np.array([22.0, -110, 320]), np.tile([3.0, -6.0], (3, 1)))
    y = np.arange(qp.m, dtype=float)
    ys = qp.shift_duals(y)
    b = qp.block("y_max")
    np.testing.assert_array_equal(ys[b.rows], np.concatenate([y[b.start + 2 : b.stop], y[b.stop - 2 : b.stop]]))
    x = np.arange(9.0)
    np.testing.assert_array_equal(qp.shift_primal(x), [3, 4, 5, 6, 7, 8, 0, 0, 0])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(n_y=0), "n_y"),
        (dict(n_u=4), "n_u"),
        (dict(q1=(500.0, -1.0)), "q1"),
        (dict(q2=(20.0, 0.0, 1.0)), "q2"),
        (dict(u_min=(26.0, -121.0, 272.0)), "u_min"),
        (dict(du_min=(1.0, -22.0, -103.0)), "du_min"),
        (dict(y_min=(2.1,)), "y_min"),
        (dict(mode="elastic"), "mode"),
        (dict(constrained_states=(3,)), "x_min"),
        (dict(tracked=(0, 9)), "tracked"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(InputRangeError, match=f"MPCConfig.{field}"):
        MPCConfig(**kwargs)


def test_config_from_toml_and_replace(tmp_path):
    p = tmp_path / "mpc.toml"
    p.write_text('n_y = 5\nn_u = 2\nq1 = [400, 2]\nx_min = ["-inf"]\nx_max = [3.2]\nconstrained_states = [3]\n')
    cfg = MPCConfig.from_toml(p)
    assert cfg.n_y == 5 and cfg.q1 == (400, 2) and cfg.x_max == (3.2,) and cfg.x_min == (-math.inf,)
    p.write_text("n_y = 5\nweights = 3\n")
    with pytest.raises(InputRangeError, match="unknown MPCConfig field"):
        MPCConfig.from_toml(p)
    p.write_text("n_y = [\n")
    with pytest.raises(InputRangeError, match="not valid TOML"):
        MPCConfig.from_toml(p)
    assert get_case(2).config().x_max == (3.5,)


def test_qp_refuses_an_indefinite_hessian():
    from hcci_mpc.qp import QP

    with pytest.raises(InputRangeError, match="positive definite"):
        QP(np.diag([1.0, -1.0, 1.0]), np.zeros(3), np.eye(3), np.ones(3))
