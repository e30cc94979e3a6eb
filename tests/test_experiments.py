"""A-PRBS generator, the two protocols, data-set files."""

import json

import numpy as np
import pytest

from hcci_mpc.constants import U_MAX, U_MIN
from hcci_mpc.exceptions import DataFileError, InputRangeError
from hcci_mpc.model.experiments import PROTOCOLS, aprbs, load_dataset, make_datasets, run_experiment, save_dataset


def hold_lengths(x):
    change = np.flatnonzero(np.diff(x) != 0)
    return np.diff(np.concatenate([[-1], change, [len(x) - 1]]))


def test_aprbs_levels_and_holds_within_bounds():
    rng = np.random.default_rng(0)
    X = aprbs(5000, U_MIN, U_MAX, 5, 25, rng)
    assert X.shape == (5000, 3)
    assert np.all(X >= U_MIN) and np.all(X <= U_MAX)
    for j in range(3):
        h = hold_lengths(X[:, j])[:-1]  # the last hold may be cut by the end
        assert h.min() >= 5 and h.max() <= 25
        assert len(np.unique(X[:, j])) > 100  # amplitude-modulated, not binary


def test_aprbs_seeded():
    a = aprbs(300, [0], [1], 2, 9, np.random.default_rng(4))
    b = aprbs(300, [0], [1], 2, 9, np.random.default_rng(4))
    c = aprbs(300, [0], [1], 2, 9, np.random.default_rng(5))
    assert a.tobytes() == b.tobytes() and not np.array_equal(a, c)


@pytest.mark.parametrize("kwargs", [dict(hold_min=0, hold_max=3), dict(hold_min=5, hold_max=3)])
def test_aprbs_bad_holds(kwargs):
    with pytest.raises(InputRangeError, match="hold_min"):
        aprbs(10, [0], [1], rng=np.random.default_rng(0), **kwargs)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_protocols_stay_in_the_box_and_are_seeded(protocol):
    a = run_experiment(protocol, 600, seed=3)
    b = run_experiment(protocol, 600, seed=3)
    assert a.u.shape == (600, 3) and a.z.shape == (600, 6)
    assert np.all(a.u >= U_MIN) and np.all(a.u <= U_MAX)
    assert a.content_hash() == b.content_hash()
    assert a.content_hash() != run_experiment(protocol, 600, seed=4).content_hash()
    assert a.u[:, 2].std() > 10  # SOI is excited in both protocols


def test_closed_loop_protocol_tracks_its_references():
    ds = run_experiment("closed-loop", 3000, seed=1)
    assert ds.reference.shape == (3000, 2)
    err = np.abs(ds.reference - ds.z[:, :2])
    # PI loops follow the A-PRBS references: median error well inside the reference spans
    assert np.median(err[:, 0]) < 0.08  # bar
    assert np.median(err[:, 1]) < 2.0  # deg
    assert np.corrcoef(ds.reference[:, 0], ds.z[:, 0])[0, 1] > 0.8


def test_make_datasets_uses_separate_seeds():
    sets = make_datasets("open-loop", 10, {"train": 200, "test": 100, "msap": 150})
    assert [len(s) for s in sets.values()] == [200, 100, 150]
    assert [s.meta["seed"] for s in sets.values()] == [10, 11, 12]


def test_dataset_round_trip_and_hash_check(tmp_path):
    ds = run_experiment("closed-loop", 200, seed=2)
    npz, side = save_dataset(ds, tmp_path / "cl_train")
    meta = json.loads(side.read_text())
    assert meta["sha256"] == ds.content_hash() and meta["seed"] == 2 and meta["protocol"] == "closed-loop"
    assert meta["columns"]["z"][0] == "IMEP [bar]"
    back = load_dataset(tmp_path / "cl_train")
    assert back.u.tobytes() == ds.u.tobytes() and back.z.tobytes() == ds.z.tobytes()
    np.testing.assert_array_equal(back.reference, ds.reference)
    meta["sha256"] = "0" * 64
    side.write_text(json.dumps(meta))
    with pytest.raises(DataFileError, match="hash"):
        load_dataset(tmp_path / "cl_train")


def test_unknown_protocol():
    with pytest.raises(InputRangeError, match="protocol must be one of"):
        run_experiment("random-walk", 10, 0)
