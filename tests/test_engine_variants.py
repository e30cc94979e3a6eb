"""Model-mismatch plants: registered, outside '--plant all', each perturbing the engine the stated way."""

import numpy as np
import pytest

from hcci_mpc.constants import CA50, IMEP, U_NOMINAL
from hcci_mpc.engine import variants as V
from hcci_mpc.engine.virtual import VirtualEngine, steady_state
from hcci_mpc.sim.plants import plant_names

NOMINAL = steady_state(U_NOMINAL)


def test_every_variant_is_a_plant_outside_all():
    names = plant_names()
    assert all(f"engine-{v}" in names for v in V.VARIANTS)
    assert plant_names(all_only=True) == ["elm", "engine"]


@pytest.mark.slow
def test_variants_move_the_nominal_point_the_physical_way():
    z = {v: V.steady_state_at_nominal(v) for v in V.VARIANTS}
    assert z["lhv+5"][IMEP] > NOMINAL[IMEP] > z["lhv-5"][IMEP]  # more heat per mg of fuel: more work
    assert z["heat-transfer+10"][IMEP] < NOMINAL[IMEP] < z["heat-transfer-10"][IMEP]  # more loss to the wall
    assert z["intake+10K"][CA50] > NOMINAL[CA50] > z["intake-10K"][CA50]  # hotter charge ignites earlier
    np.testing.assert_allclose(z["slow-wall"], NOMINAL, rtol=1e-3)  # same steady state (to its slower settling)


def test_the_slow_wall_variant_responds_more_slowly():
    def wall_after(params, cycles=60):
        eng = VirtualEngine(params, process_noise=False, measurement_noise=False)
        for _ in range(cycles):
            eng.step(U_NOMINAL + [2.0, 0.0, 0.0])
        return eng.state[0, 4]

    t_nominal, t_slow = wall_after(V.NOMINAL), wall_after(V.params("slow-wall"))
    t0 = VirtualEngine(V.NOMINAL).state[0, 4]
    assert 0 < t_slow - t0 < t_nominal - t0  # more fuel heats the wall, the slow wall less in 60 cycles
