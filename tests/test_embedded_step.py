"""The one-call C step (issue 16, item 1): the whole controller policy in one C function, the twin of the compiled
linear MPC with DAQP; nothing allocated, nothing from libc beyond libm and the memory builtins."""

import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from hcci_mpc.bench.glitch import GlitchedPlant
from hcci_mpc.bench.methods import get_method
from hcci_mpc.constants import IMEP, U_NOMINAL
from hcci_mpc.embedded.controller import EmbeddedLinearMPC
from hcci_mpc.embedded.steps import STEPS
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.problem.cases import get_case
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.plants import make_plant

pytestmark = [pytest.mark.needs_compiler, pytest.mark.usefixtures("daqp_csrc")]

CONFIGS = {
    "paper": (2, {"disturbance": "none", "backoff_kappa": 0.0}),
    "offset-free": (2, {}),
    "soft mode": (1, {"mode": "soft"}),
    "infeasible hard rows": (2, {"x_max": (0.3,)}),  # the soft re-solve on every cycle
    "sinusoids": (3, {}),
}


#: Every C step of the table (each with the multi-call compiled controller it is the twin of: CStep.twin).
TWINS = list(STEPS)


#: The numpy controller each DAQP C step computes (the Python package's own QP and DAQP; the dual method's numpy twin
#: polishes and steps by the exact Lipschitz constant, so it agrees only to the tolerance: its twin is compiled-dual-fast).
NUMPY_TWINS = {"c-step-daqp": "daqp-direct", "c-step-rti-daqp": "rti-daqp", "c-step-sqp-daqp": "sqp-daqp"}


def _pair(model, case, changes, plant=None, n=120, kind="c-step-daqp"):
    step = STEPS.get(kind)
    cfg = get_case(case).config(**changes)
    ref = get_case(case).reference(n, 0)
    twin = run_closed_loop(plant() if plant else make_plant("elm", model, cfg, 0), get_method(step.twin).controller(model, cfg), ref)
    one = run_closed_loop(plant() if plant else make_plant("elm", model, cfg, 0), step.make(model, cfg), ref)
    return twin, one


@pytest.mark.parametrize("kind", TWINS)
@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_c_step_is_the_twin_of_the_compiled_controller(model, name, kind):
    twin, one = _pair(model, *CONFIGS[name], kind=kind)
    np.testing.assert_allclose(one.u, twin.u, rtol=0, atol=1e-10)
    for key in ("status", "fallback", "measurement", "verified"):
        assert [i[key] for i in one.infos] == [i[key] for i in twin.infos], key
    # a move exactly at its bound is clipped by round-off in one build of DAQP and not in the other: the clip
    # counter may differ there, by clips of round-off size only
    differ = [k for k, (a, b) in enumerate(zip(one.infos, twin.infos)) if (a["bound_clip"] > 0) != (b["bound_clip"] > 0)]
    assert all(max(one.infos[k]["bound_clip"], twin.infos[k]["bound_clip"]) < 1e-9 for k in differ)
    # overruns count steps over the 48 ms budget: wall-clock time, not behaviour (a loaded machine makes them)
    untimed = ("bound_clips", "overruns")
    assert {k: v for k, v in one.counters.items() if k not in untimed} == {k: v for k, v in twin.counters.items() if k not in untimed}
    if name == "infeasible hard rows":
        assert one.counters["fallback_soft"] + one.counters["fallback_hold"] == one.counters["cycles"]


def _arena(c):
    h = c.lib.handle
    h.hcci_arena_peak_bytes.restype = h.hcci_arena_bytes.restype = ctypes.c_size_t
    return h.hcci_arena_peak_bytes(c._ws), h.hcci_arena_bytes()  # noqa: SLF001 - the controller's workspace


@pytest.mark.parametrize("kind", list(NUMPY_TWINS))
@pytest.mark.parametrize(("n", "changes"), [(1, {}), (12, {}), (12, {"x_max": (0.3,)}), (24, {"mode": "soft"})])
def test_the_step_at_other_horizons_equals_the_numpy_controller_and_its_arena_holds(model, kind, n, changes):
    """The QP's loops at Ny = Nu = N against the numpy controller (the Python package's own QP and DAQP); with an
    unreachable Rmax bound every cycle takes the soft re-solve, DAQP's largest allocations (checked in the arena)."""
    cfg = get_case(2).config(n_y=n, n_u=n, **changes)
    ref = get_case(2).reference(60, 0)
    step = STEPS.get(kind).make(model, cfg)
    one = run_closed_loop(make_plant("elm", model, cfg, 0), step, ref)
    other = run_closed_loop(make_plant("elm", model, cfg, 0), get_method(NUMPY_TWINS[kind]).controller(model, cfg), ref)
    np.testing.assert_allclose(one.u, other.u, rtol=0, atol=1e-9)
    assert [i["fallback"] for i in one.infos] == [i["fallback"] for i in other.infos]
    peak, size = _arena(step)
    assert 0 < peak <= size


@pytest.mark.parametrize("kind", TWINS)
def test_a_glitched_sample_is_gated_inside_the_c_step(model, kind):
    cfg = get_case(2).config()

    def plant():
        return GlitchedPlant(make_plant("elm", model, cfg, 0), 60, value=1e6)

    twin, one = _pair(model, 2, {}, plant=plant, kind=kind)
    assert one.infos[60]["measurement"] == "implausible" and one.counters["measurement_rejected"] == 1
    np.testing.assert_allclose(one.u, twin.u, rtol=0, atol=1e-10)


@pytest.mark.parametrize("kind", TWINS)
def test_a_bad_input_is_refused_and_changes_nothing(model, kind):
    cfg = get_case(2).config()
    c = STEPS.get(kind).make(model, cfg)
    z = model.f(np.asarray((model.z_min_ + model.z_max_) / 2), U_NOMINAL)
    r = np.tile([2.9, -7.0], (cfg.n_y, 1))
    c.step(z, U_NOMINAL, r)
    before = c.counters
    bad = z.copy()
    bad[IMEP] = np.nan
    with pytest.raises(InputRangeError, match="z"):
        c.step(bad, U_NOMINAL, r)
    with pytest.raises(InputRangeError, match="u_prev"):
        c.step(z, U_NOMINAL + 100.0, r)
    assert c.counters == before
    other = STEPS.get(kind).make(model, cfg)
    other.step(z, U_NOMINAL, r)
    u1, _ = c.step(z, U_NOMINAL, r)
    u2, _ = other.step(z, U_NOMINAL, r)
    np.testing.assert_array_equal(u1, u2)  # the refused calls left the workspace as it was


def test_a_workspace_not_initialized_for_this_configuration_is_refused(model):
    c = EmbeddedLinearMPC(model, get_case(2).config())
    ws = ctypes.create_string_buffer(len(c._ws))  # noqa: SLF001 - a foreign (zeroed) workspace of the right size
    z, u = np.asarray((model.z_min_ + model.z_max_) / 2), np.array(U_NOMINAL, float)
    r, out = np.tile([2.9, -7.0], 3), np.zeros(3)
    info = ctypes.create_string_buffer(512)
    rc = c.lib.handle.hcci_step(ws, z.ctypes.data, u.ctypes.data, r.ctypes.data, out.ctypes.data, info)
    assert rc == -1 and not out.any()


@pytest.mark.skipif(shutil.which("nm") is None, reason="needs nm (binutils) to list the library's imports")
@pytest.mark.parametrize("kind", TWINS)
def test_the_step_library_imports_nothing_beyond_libm_and_the_memory_builtins(model, kind):
    lib = STEPS.get(kind).make(model, get_case(2).config()).lib
    out = subprocess.run(["nm", "-D", "--undefined-only", str(lib.path)], capture_output=True, text=True, check=True).stdout
    imported = {line.split()[-1].split("@")[0] for line in out.splitlines() if line.strip()}
    loader = {"_ITM_deregisterTMCloneTable", "_ITM_registerTMCloneTable", "__cxa_finalize", "__gmon_start__"}
    loader |= {"clock_gettime"}  # the host library's timing loop around the step (hcci_time_steps; not in firmware)
    allowed = {"exp", "log", "sqrt", "fmax", "fmin", "fabs", "pow", "tanh", "memcpy", "memmove", "memset"} | loader
    assert imported <= allowed, imported - allowed
    assert not imported & {"malloc", "calloc", "realloc", "free", "printf", "fopen"}


@pytest.mark.slow
def test_the_bench_measures_each_c_step_in_c_from_python_and_on_the_emulated_core(model):
    from hcci_mpc.bench.c_step_figures import c_step_figures
    from hcci_mpc.bench.ecu import toolchain

    figs = c_step_figures(model, ["c-step-daqp", "daqp-direct"], cycles=20, seed=0)
    assert list(figs) == ["c-step-daqp"]  # only the methods that declare a C step
    f = figs["c-step-daqp"]
    assert f["in_c_us"]["median_us"] > 0 and f["from_python_us"]["median_us"] > 0 and f["states"] == 20
    assert f["workspace_bytes"] > 1000 and f["library_bytes"] > 10_000
    if toolchain() is None:
        assert f["emulated"]["instructions"]["median"] > 1000 and f["emulated"]["flash_bytes"] > 10_000
    else:
        assert f["emulated"]["not_measured"].startswith("not measured")


@pytest.mark.parametrize("kind", ["c-step-daqp", "c-step-rti-daqp"])
def test_a_qp_cap_reached_gives_the_contracts_status_and_only_verified_moves(model, kind):
    """DAQP capped at 2 iterations per QP (issue 27 item 3): cycles that reach the cap say max_iterations, and what
    is applied is a verified candidate, the verified soft re-solve or the hold; never an unchecked move."""
    cfg = get_case(2).config()
    ref = get_case(2).reference(200, 0)
    capped = run_closed_loop(make_plant("elm", model, cfg, 0), STEPS.get(kind).make(model, cfg, qp_max_iter=2), ref)
    free = run_closed_loop(make_plant("elm", model, cfg, 0), STEPS.get(kind).make(model, cfg), ref)
    statuses = [i["status"] for i in capped.infos]
    assert "max_iterations" in statuses and "max_iterations" not in [i["status"] for i in free.infos]
    for info in capped.infos:
        assert info["verified"] or info["fallback"] in ("soft", "hold"), info
        assert info["iterations"] <= 2 or info["fallback"] is not None
    assert capped.counters["inexact"] + capped.counters["rejected"] > 0
    with pytest.raises(InputRangeError, match="qp_max_iter"):
        STEPS.get(kind).make(model, cfg, qp_max_iter=0)
