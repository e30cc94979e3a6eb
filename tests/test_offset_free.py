"""Offset-free prediction: the output-disturbance observer, its QP terms and offset-free tracking under mismatch."""

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.constants import IMEP, RMAX, U_NOMINAL
from hcci_mpc.control.estimation import GateRule, OutputDisturbanceObserver
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.control.nmpc import NonlinearMPC
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import run_closed_loop

DAQP = solvers.get("daqp-direct").session_factory()
BIAS = np.array([0.08, 0.0, 0.0, 0.3, 0.0, 0.0])  # the plant's IMEP is 0.08 bar and its Rmax 0.3 bar/deg above the model


class BiasedELMPlant:
    """The ELM with a constant output bias: a model mismatch the controller's model does not know."""

    def __init__(self, model):
        self.model = model
        self.x = None

    @property
    def z_true(self):
        return self.x + BIAS

    def reset(self, u0=U_NOMINAL, n_settle=300):
        self.x = np.array(self.model.z_min_ + self.model.z_max_) / 2
        for _ in range(n_settle):
            self.x = self.model.f(self.x, u0)
        return self.z_true

    def step(self, u):
        self.x = self.model.f(self.x, u)
        return self.z_true


def test_the_observer_learns_a_constant_output_bias(model):
    plant, obs = BiasedELMPlant(model), OutputDisturbanceObserver(model, 0.5, 0.1, GateRule.of(model, MPCConfig()))
    z, u = plant.reset(), U_NOMINAL
    obs.update(z - BIAS, u)  # it starts from an unbiased guess
    for _ in range(200):
        z = plant.step(u)
        obs.update(z, u)
        x, d = obs.x, obs.d
    np.testing.assert_allclose(x + d, z, atol=1e-9)  # the estimate explains the measurement
    np.testing.assert_allclose(d, BIAS, atol=1e-6)
    assert np.all(obs.innovation_std < 0.01)  # the start-up transient has faded from the running spread


def test_the_qp_predicts_with_the_offset_and_backs_off_the_bound(model):
    cfg = get_case(2).config()
    z, u, r = (model.z_min_ + model.z_max_) / 2, U_NOMINAL, np.tile([2.9, -7.0], (3, 1))
    qp_at = LinearizedQP(model, cfg)
    base = qp_at.build(z, u, r)
    d2, margin = np.zeros(6), np.zeros(6)
    d2[RMAX], margin[RMAX] = 0.2, 0.05
    shifted = qp_at.build(z, u, r, d2=d2, margin=margin)
    rows = base.block("x_max").rows
    np.testing.assert_allclose(shifted.h[rows], base.h[rows] - 0.2 - 0.05, atol=1e-12)
    np.testing.assert_array_equal(shifted.P, base.P)  # an offset moves the data, not the curvature
    imep_only = np.zeros(6)
    imep_only[IMEP] = 0.1
    assert not np.allclose(qp_at.build(z, u, r, d2=imep_only).q, base.q)  # a tracked offset moves the cost


def _tail_error(res):
    """Mean |IMEP error| over the last 30 cycles of each reference step [bar]."""
    starts = list(range(60, res.z.shape[0], 60))
    return np.mean([abs(res.z[b - 30 : b, IMEP].mean() - res.reference[b - 1, IMEP]) for b in starts])


@pytest.mark.parametrize("controller", ["linear", "nonlinear"])
def test_offset_free_tracking_under_mismatch(model, controller):
    ref = get_case(1).reference(360 if controller == "linear" else 150, seed=2)
    results = {}
    for mode in ("none", "output"):
        cfg = get_case(1).config(disturbance=mode)
        ctrl = LinearMPC(model, cfg, DAQP) if controller == "linear" else NonlinearMPC(model, cfg)
        results[mode] = _tail_error(run_closed_loop(BiasedELMPlant(model), ctrl, ref))
    assert results["output"] <= 0.005 < results["none"]


@pytest.mark.parametrize("controller", ["linear", "nonlinear"])
def test_backoff_holds_the_rmax_limit_on_the_biased_plant(model, controller):
    ref = get_case(2).reference(360 if controller == "linear" else 150, seed=0)
    over = {}
    for name, changes in (("none", {"disturbance": "none"}), ("output+backoff", {"disturbance": "output", "backoff_kappa": 1.0})):
        cfg = get_case(2).config(**changes)
        ctrl = LinearMPC(model, cfg, DAQP) if controller == "linear" else NonlinearMPC(model, cfg)
        res = run_closed_loop(BiasedELMPlant(model), ctrl, ref)
        over[name] = float(np.mean(res.z_true[1:, RMAX] > 3.5 + 1e-6))
    assert over["output+backoff"] <= 0.02 and over["output+backoff"] < over["none"]


def test_the_options_are_validated(model):
    with pytest.raises(InputRangeError, match="MPCConfig.disturbance: must be one of"):
        MPCConfig(disturbance="kalman")
    with pytest.raises(InputRangeError, match="MPCConfig.backoff_kappa: must be finite and >= 0"):
        MPCConfig(backoff_kappa=-1.0)
    with pytest.raises(InputRangeError, match="MPCConfig.observer_state_gain: must be a gain in"):
        MPCConfig(disturbance="output", observer_state_gain=1.5)
