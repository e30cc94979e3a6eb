"""The compiled controllers do not trust their library alone (issue 15, item 1): it reports what it was generated
for, checked at load, and the fast path's moves are audited in numpy on a sample of cycles (all, here)."""

import numpy as np
import pytest

from hcci_mpc.bench.methods import get_method
from hcci_mpc.codegen import CompilerUnavailable
from hcci_mpc.control import compiled
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.config import HardBounds
from hcci_mpc.sim.closed_loop import run_closed_loop
from hcci_mpc.sim.plants import make_plant

pytestmark = pytest.mark.needs_compiler


def _loop(model, controller, cfg, n=80):
    return run_closed_loop(make_plant("elm", model, cfg, 0), controller, get_case(2).reference(n, 0))


@pytest.mark.parametrize("method", ["compiled-daqp", "compiled-rti-daqp", "compiled-sqp-daqp"])
def test_every_fast_move_passes_the_numpy_audit(model, method):
    cfg = get_case(2).config()
    c = get_method(method).controller(model, cfg)
    c.audit_every = 1
    res = _loop(model, c, cfg)
    assert c.ran_as == "generated C" and res.counters["audit_failed"] == 0 and res.counters["rejected"] == 0


def test_a_library_that_writes_a_wrong_qp_is_caught_by_the_audit_and_no_bad_move_is_applied(model, monkeypatch):
    cfg = get_case(2).config()
    c = get_method("compiled-daqp").controller(model, cfg)
    c.audit_every = 1
    write = c._write  # noqa: SLF001 - the library's QP writer, replaced by a faulty one
    out_rows = [b for b in c.sessions[False].builder.blocks if b.name in ("y_max", "y_min", "x_max")]

    def faulty(soft, z, u_prev, r):  # a library whose QP lost its output and Rmax rows (its own check agrees)
        t = write(soft, z, u_prev, r)
        buf = c.sessions[soft]
        for b in out_rows:
            buf.h[b.start : b.stop] += 1e3
        return t

    monkeypatch.setattr(c, "_write", faulty)
    res = _loop(model, c, cfg, n=240)  # case 2's references drive Rmax into its (lost) limit
    assert res.counters["audit_failed"] >= 1  # the numpy rebuild of the QP saw the violated rows
    assert res.counters["rejected"] >= 1  # and the shared path judged the library's moves by the numpy rows
    clean = get_method("compiled-daqp").controller(model, cfg)
    clean_res = _loop(model, clean, cfg, n=240)
    assert np.max(res.z_true[:, 3]) <= np.max(clean_res.z_true[:, 3]) + 0.05  # Rmax no higher than the true QP allows
    b = HardBounds.of(cfg)
    assert np.all(res.u >= b.u_lo - 1e-9) and np.all(res.u <= b.u_hi + 1e-9)


def test_a_library_reporting_another_key_is_refused(model, monkeypatch):
    cfg = get_case(2).config(q2=(21.0, 1.0, 1.0))  # a configuration of its own (its own cache entry)
    real = compiled._built_for  # noqa: SLF001 - the generator of the key function, made to report another key
    monkeypatch.setattr(compiled, "_built_for", lambda key: real("0" * 16))
    monkeypatch.setattr(compiled, "_LIBRARIES", {})
    with pytest.raises(CompilerUnavailable, match="generated for another model or configuration"):
        compiled.library(model, cfg, "paper")
