"""The measurement gate: one glitched sample does not derail the controller (issue 15, item 4)."""

import math

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.bench.glitch import GATE_OFF, GlitchedPlant, cost_of
from hcci_mpc.bench.methods import get_method
from hcci_mpc.constants import IMEP, U_NOMINAL
from hcci_mpc.control.estimation import ACCEPTED, IMPLAUSIBLE, INNOVATION, WARMUP, GateRule
from hcci_mpc.control.linear_mpc import LinearMPC
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import MPCConfig
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.plants import make_plant

AT, N = 60, 110


def _loop(model, method, glitch=None, **changes):
    case = get_case(2)
    cfg = case.config(**changes)
    plant = make_plant("elm", model, cfg, 0)
    if glitch is not None:
        plant = GlitchedPlant(plant, AT, value=glitch)
    return run_closed_loop(plant, get_method(method).controller(model, cfg), case.reference(N, 0))


@pytest.mark.parametrize("value", [10.0, 1e3, 1e6, -1e6])
def test_one_glitched_sample_costs_no_cycle_with_the_gate_and_many_without(model, value):
    base = _loop(model, "daqp-direct")
    gated = cost_of(base, _loop(model, "daqp-direct", value), AT)
    assert gated["back_after"] <= 5 and gated["holds_added"] == 0, gated
    assert gated["verdict"] in (IMPLAUSIBLE, INNOVATION)
    base_off = _loop(model, "daqp-direct", **GATE_OFF)
    ungated = cost_of(base_off, _loop(model, "daqp-direct", value, **GATE_OFF), AT)
    assert ungated["back_after"] > 5, ungated  # the behaviour before the gate: many cycles off


def test_a_glitch_inside_the_range_is_caught_by_the_innovation_test(model):
    base = _loop(model, "daqp-direct")
    glitched = _loop(model, "daqp-direct", 4.0)  # inside the plausible range, far from the prediction
    assert glitched.infos[AT]["measurement"] == INNOVATION
    assert glitched.counters["measurement_rejected"] == 1
    assert cost_of(base, glitched, AT)["back_after"] <= 5


def test_a_lasting_change_is_taken_in_after_the_stated_rejections_in_a_row(model):
    cfg = get_case(2).config()
    c = get_method("daqp-direct").controller(model, cfg)
    z = model.f(np.asarray(model.z_min_ + model.z_max_) / 2, U_NOMINAL)
    r = np.tile([2.9, -7.0], (cfg.n_y, 1))
    for _ in range(WARMUP + 5):
        z = model.f(z, U_NOMINAL)
        c.step(z, U_NOMINAL, r)
    verdicts = []
    for _ in range(4):  # the plant moved for good: IMEP 0.8 bar higher from now on
        zz = z.copy()
        zz[IMEP] += 0.8
        verdicts.append(c.step(zz, U_NOMINAL, r)[1]["measurement"])
    assert verdicts[: cfg.gate_max_in_row] == [INNOVATION] * cfg.gate_max_in_row
    assert verdicts[cfg.gate_max_in_row] == ACCEPTED


def test_an_implausible_first_sample_holds_then_the_loop_starts(model):
    cfg = get_case(2).config()
    c = get_method("daqp-direct").controller(model, cfg)
    r = np.tile([2.9, -7.0], (cfg.n_y, 1))
    z = np.asarray((model.z_min_ + model.z_max_) / 2)
    bad = z.copy()
    bad[IMEP] = 1e6
    u, info = c.step(bad, U_NOMINAL, r)
    assert info["fallback"] == "hold" and info["measurement"] == IMPLAUSIBLE and "no plausible measurement" in info["message"]
    np.testing.assert_array_equal(u, U_NOMINAL)
    u, info = c.step(z, U_NOMINAL, r)
    assert info["fallback"] is None and info["measurement"] == ACCEPTED and info["verified"]
    assert c.counters["measurement_rejected"] == 1 and c.counters["fallback_hold"] == 1


def test_without_the_observer_an_implausible_sample_is_replaced_by_the_model_prediction(model):
    cfg = get_case(2).config(disturbance="none")
    c = LinearMPC(model, cfg, solvers.get("daqp-direct").session_factory(), keep_qp=True)
    r = np.tile([2.9, -7.0], (cfg.n_y, 1))
    z = np.asarray((model.z_min_ + model.z_max_) / 2)
    c.step(z, U_NOMINAL, r)
    bad = z.copy()
    bad[IMEP] = -1e6
    _, info = c.step(bad, U_NOMINAL, r)
    expected = LinearMPC(model, cfg, solvers.get("daqp-direct").session_factory(), keep_qp=True)
    _, info_pred = expected.step(model.f(z, U_NOMINAL), U_NOMINAL, r)
    assert info["measurement"] == IMPLAUSIBLE and info["verified"]
    np.testing.assert_allclose(info["qp"].q, info_pred["qp"].q, rtol=1e-12, atol=1e-12)


@pytest.mark.needs_compiler
def test_the_generated_observer_gates_like_the_numpy_one(model):
    numpy_run = _loop(model, "rti-daqp", 1e6)
    compiled = _loop(model, "compiled-rti-daqp", 1e6)
    assert [i["measurement"] for i in compiled.infos] == [i["measurement"] for i in numpy_run.infos]
    np.testing.assert_allclose(compiled.u, numpy_run.u, atol=1e-8)
    glitched = _loop(model, "compiled-rti-daqp", 4.0)
    assert glitched.infos[AT]["measurement"] == INNOVATION


def test_the_rule_follows_the_identification_envelope(model):
    rule = GateRule.of(model, MPCConfig())
    span = model.z_max_ - model.z_min_
    np.testing.assert_allclose(rule.lo, model.z_min_ - 0.5 * span)
    np.testing.assert_allclose(rule.hi, model.z_max_ + 0.5 * span)
    off = GateRule.of(model, MPCConfig(**GATE_OFF))
    assert off.plausible(np.full(6, 1e300)) and not math.isfinite(off.sigmas)


@pytest.mark.parametrize(
    ("field", "value"),
    [("gate_margin", -1.0), ("gate_sigmas", 0.0), ("gate_floor", math.inf), ("gate_max_in_row", -1), ("gate_margin", "wide")],
)
def test_bad_gate_settings_name_the_field(field, value):
    with pytest.raises(InputRangeError, match=field):
        MPCConfig().replace(**{field: value})
