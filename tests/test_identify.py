"""End-to-end identification: reduced sizes, and the shipped default model regenerated bit-for-bit."""

import json

import casadi as ca
import numpy as np
import pytest

from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.model.elm import ELM
from hcci_mpc.model.experiments import run_experiment
from hcci_mpc.model.identify import (
    DEFAULT_MODEL_DIR,
    MODEL_FILES,
    IdentifySettings,
    cross_validate,
    export_model,
    identify,
    load_default_model,
    model_difference,
)

SMALL = IdentifySettings(
    sizes={"train": 1500, "test": 600, "msap": 600},
    horizon=200,
    cv_n_hidden=(10, 20),
    cv_ridge=(1e-3, 1e-1),
    cv_order=(1, 2),
)

REQUIRED_KEYS = {
    "rmse_one_step",
    "rmse_600_step",
    "rmse_arx_one_step",
    "rmse_arx_600_step",
    "noise_floor",
    "n_params",
    "hyperparameters",
    "cv_table",
    "protocol",
    "seeds",
    "z_min",
    "z_max",
    "u_min",
    "u_max",
}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ident")
    s = identify(out, SMALL, quiet=True)
    return out, s


@pytest.mark.slow
def test_small_identify_writes_everything(small_run):
    out, s = small_run
    for name in MODEL_FILES + ("report.md", "plots/msap_1.png", "plots/aprbs_data.png", "data/closed-loop_train.npz"):
        assert (out / name).exists(), name
    summary = json.loads((out / "identification.json").read_text())
    assert REQUIRED_KEYS <= summary.keys()
    assert summary["n_params"] == 320
    assert len(summary["cv_table"]) == 8 and sum(r["best"] for r in summary["cv_table"]) == 1
    assert len(summary["z_min"]) == 6 and len(summary["u_max"]) == 3
    report = (out / "report.md").read_text()
    assert "0.1085" in report and "ARX" in report and "noise floor" in report
    assert len(list((out / "plots").glob("msap_*.png"))) == 3


@pytest.mark.slow
@pytest.mark.bit_for_bit
def test_identify_is_deterministic(small_run, tmp_path):
    out, _ = small_run
    identify(tmp_path, SMALL, quiet=True, plots=False, write_data=False)
    for name in MODEL_FILES:
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name


def test_casadi_export_of_identification_matches_json_model(small_run):
    out, _ = small_run
    m = ELM.load(out / "elm.json")
    f = ca.Function.load(str(out / "elm.casadi"))
    jac = ca.Function.load(str(out / "elm_jacobian.casadi"))
    z = np.array([2.9, -7.0, 35.0, 2.8, 31.0, 1.2])
    u = np.array([22.0, -110.0, 320.0])
    np.testing.assert_allclose(np.array(f(z, u)).ravel(), m.f(z, u), rtol=1e-12)
    A, B = m.jacobian(z, u)
    np.testing.assert_allclose(np.array(jac(z, u)[0]), A, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.array(jac(z, u)[1]), B, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(protocol="x"), "protocol"),
        (dict(select="best"), "select"),
        (dict(sizes={"train": 10, "test": 600, "msap": 600}), "sizes"),
        (dict(horizon=5000), "horizon"),
        (dict(cv_n_hidden=(10,)), "paper's optimum"),
    ],
)
def test_bad_settings_name_the_field(change, field, tmp_path):
    from dataclasses import replace

    with pytest.raises(InputRangeError, match=field):
        identify(tmp_path, replace(SMALL, **change), quiet=True)
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
@pytest.mark.bit_for_bit
def test_shipped_default_model_is_regenerated_bit_for_bit_stage_by_stage(tmp_path):
    """The shipped model files come back exactly from the code and the seeds, stage by stage (about 8 s).

    Stage 1, data: the training set regenerated from its recorded seed has the recorded SHA-256.
    Stage 2, fit and export: the ELM fitted on it exports to the same bytes (JSON and both CasADi files).
    Stage 3, validation: the regenerated test set gives the recorded one-step RMSE exactly, and the CV of
    the paper's triple gives its recorded row exactly. (The whole pipeline, CV table and protocol
    comparison included, is regenerated and compared byte by byte by ``.ci/run``.)
    """
    shipped = json.loads((DEFAULT_MODEL_DIR / "identification.json").read_text())
    st = IdentifySettings()
    assert shipped["sizes"] == st.sizes and shipped["protocol"] == st.protocol  # made with the defaults
    seeds = shipped["seeds"]["datasets"][st.protocol]
    train = run_experiment(st.protocol, st.sizes["train"], seeds["train"])
    if train.content_hash() != shipped["train_data_sha256"]:
        pytest.skip(
            "this CPU's float64 exp/log/pow round differently in the last bit from the machine that wrote the shipped "
            "model (numpy SIMD: " + _simd() + "), so its data cannot be the same bytes; "
            "test_shipped_default_model_is_regenerated_to_round_off checks the numbers instead"
        )
    hp = {k: shipped["hyperparameters"][k] for k in ("n_hidden", "ridge", "order")}
    model = ELM(**hp, random_state=shipped["seeds"]["elm_random_state"]).fit(train.u, train.z)
    export_model(model, tmp_path, shipped["seeds"], train.content_hash(), st.protocol)
    for name in ("elm.json", "elm.casadi", "elm_jacobian.casadi"):
        assert (tmp_path / name).read_bytes() == (DEFAULT_MODEL_DIR / name).read_bytes(), name
    test = run_experiment(st.protocol, st.sizes["test"], seeds["test"])
    assert model.score(test.u, test.z) == shipped["rmse_one_step"]
    paper_cv = IdentifySettings(cv_n_hidden=(20,), cv_ridge=(1e-3,), cv_order=(1,))
    row = cross_validate(train, paper_cv)[0]
    stored = next(r for r in shipped["cv_table"] if (r["n_hidden"], r["ridge"], r["order"]) == (20, 1e-3, 1))
    assert (row["rmse_cv"], row["rmse_cv_std"]) == (stored["rmse_cv"], stored["rmse_cv_std"])
    # the requirements of the identification, on the shipped numbers
    assert shipped["rmse_600_step"] <= 1.2 * shipped["rmse_one_step"]
    assert shipped["rmse_one_step"] < shipped["rmse_arx_one_step"]
    assert shipped["rmse_600_step"] < shipped["rmse_arx_600_step"]
    assert shipped["rmse_one_step"] > shipped["noise_floor"]
    m = load_default_model()
    assert m.n_params_ == 320 and m.get_params()["n_hidden"] == 20


def _simd() -> str:
    from numpy._core._multiarray_umath import __cpu_features__ as features

    return ", ".join(k for k in ("AVX512F", "AVX2", "FMA3", "ASIMD") if features.get(k)) or "none of AVX512F, AVX2, FMA3, ASIMD"


@pytest.mark.slow
def test_shipped_default_model_is_regenerated_to_round_off(tmp_path):
    """On any CPU: the ELM fitted on the regenerated training set equals the shipped one to round-off (measured
    4.4e-14 relative on an AVX2-only AMD EPYC, where the bytes differ; 0 where they are the same)."""
    shipped = json.loads((DEFAULT_MODEL_DIR / "identification.json").read_text())
    st = IdentifySettings()
    seeds = shipped["seeds"]["datasets"][st.protocol]
    train = run_experiment(st.protocol, st.sizes["train"], seeds["train"])
    hp = {k: shipped["hyperparameters"][k] for k in ("n_hidden", "ridge", "order")}
    model = ELM(**hp, random_state=shipped["seeds"]["elm_random_state"]).fit(train.u, train.z)
    export_model(model, tmp_path, shipped["seeds"], train.content_hash(), st.protocol)
    assert model_difference(tmp_path, DEFAULT_MODEL_DIR) <= 1e-10
    broken = json.loads((tmp_path / "elm.json").read_text())
    broken["weights"]["W"][0][0] *= 1 + 1e-6
    (tmp_path / "elm.json").write_text(json.dumps(broken))
    assert model_difference(tmp_path, DEFAULT_MODEL_DIR) > 1e-10  # the comparison sees a real change
