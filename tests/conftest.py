"""Shared fixtures: the shipped ELM and QP sets sampled from seeded closed loops."""

import numpy as np
import pytest

from hcci_mpc import solvers
from hcci_mpc.model.identify import load_default_model
from hcci_mpc.problem.cases import get_case
from hcci_mpc.problem.condense import LinearizedQP
from hcci_mpc.sim.qp_set import QPCase, closed_loop_qps
from hcci_mpc.solvers import exact_solve


@pytest.fixture(scope="session")
def model():
    return load_default_model()


@pytest.fixture(scope="session")
def hard_qps(model):
    """About 300 hard-mode case-2 QPs: every one with an active constraint, plus every 10th other."""
    cases = closed_loop_qps(
        model,
        2,
        1200,
        session=solvers.get("daqp-direct").session_factory(),
        exact=exact_solve,
        seed=0,
        config=get_case(2).config(disturbance="none"),
    )
    active = [c for c in cases if c.x_star is not None and np.max(c.qp.G @ c.x_star - c.qp.h) > -1e-7]
    rest = [c for c in cases if c not in active][::10]
    return active + rest


@pytest.fixture(scope="session")
def soft_qps(model, hard_qps):
    """Soft-mode QPs at 60 of the same states (some with active Rmax rows)."""
    cfg = get_case(2).config(mode="soft")
    out = []
    for c in hard_qps[::5][:60]:
        qp = LinearizedQP(model, cfg).build(c.z, c.u_prev, c.reference)
        x, st = exact_solve(qp)
        out.append(QPCase(qp, c.z, c.u_prev, c.reference, x, st))
    return out


@pytest.fixture(scope="session")
def infeasible_qps(model, hard_qps):
    """Hard QPs made infeasible: IMEP must reach [3.5, 3.55] bar next cycles while Rmax <= 2 bar/deg."""
    cfg = get_case(2).config(y_min=(3.5, -14.0), x_max=(2.0,))
    out = []
    for c in hard_qps[::15][:20]:
        ref = np.clip(c.reference, [3.5, -14.0], [3.55, -2.0])
        qp = LinearizedQP(model, cfg).build(c.z, c.u_prev, ref)
        x, st = exact_solve(qp)
        out.append(QPCase(qp, c.z, c.u_prev, ref, x, st))
    return out


def pytest_collection_modifyitems(config, items):
    """Tests marked ``needs_compiler`` are skipped, with the reason, where no C compiler works."""
    from hcci_mpc import codegen

    needing = [item for item in items if "needs_compiler" in item.keywords]
    if not needing:
        return
    status = codegen.compiler_status()
    if not status["available"]:
        skip = pytest.mark.skip(reason=f"needs a C compiler: {status.get('reason', 'none found')}")
        for item in needing:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def daqp_csrc():
    """DAQP's C sources of the pinned release (the C step's QP solver), or a skip saying why they cannot be had."""
    from hcci_mpc.codegen import CompilerUnavailable
    from hcci_mpc.embedded.build import daqp_sources

    try:
        return daqp_sources()
    except CompilerUnavailable as exc:
        pytest.skip(f"the C step needs DAQP's sources: {exc}")
