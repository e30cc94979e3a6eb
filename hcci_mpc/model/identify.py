"""System identification pipeline: experiments -> data sets -> CV -> fit -> validation -> export.

``identify(out_dir)`` is what ``hcci-mpc identify`` runs. Every random draw comes
from the seeds in :class:`IdentifySettings`, so the same settings give the same
bits (model JSON, CasADi files and data sets).
"""

from __future__ import annotations

import itertools
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hcci_mpc import __version__
from hcci_mpc.constants import INPUT_NAMES, OUTPUT_NAMES
from hcci_mpc.engine.virtual import EngineParams
from hcci_mpc.exceptions import InputRangeError
from hcci_mpc.io import atomic_write_text
from hcci_mpc.model.elm import ARX, ELM, rmse_scaled
from hcci_mpc.model.experiments import DEFAULT_PROTOCOL, PAPER_SIZES, PROTOCOLS, Dataset, make_datasets, save_dataset

PAPER_RMSE = {"one_step": 0.1085, "600_step": 0.1092}
PAPER_HYPERPARAMETERS = {"n_hidden": 20, "ridge": 1e-3, "order": 1}
DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[1] / "data" / "default_model"
MODEL_FILES = ("elm.json", "elm.casadi", "elm_jacobian.casadi", "identification.json")


MAX_EXPERIMENT_CYCLES = 1_000_000  # per data set (the paper's training set is 16,000)


@dataclass(frozen=True)
class IdentifySettings:
    """Everything that determines an identification run."""

    protocol: str = DEFAULT_PROTOCOL
    seed: int = 0  # data-set seeds: seed, seed+1, seed+2 (other protocol: seed+10 ...)
    elm_seed: int = 0  # random_state of the ELM input weights
    sizes: dict = field(default_factory=lambda: dict(PAPER_SIZES))
    horizon: int = 600  # cycles of each multi-step prediction
    cv_folds: int = 4
    cv_n_hidden: tuple[int, ...] = (5, 10, 20, 40, 80, 160)
    cv_ridge: tuple[float, ...] = (1e-6, 1e-3, 1e-1, 1.0)
    cv_order: tuple[int, ...] = (1, 2, 3)
    select: str = "paper"  # "paper": fit (20, 1e-3, 1); "cv": fit the CV winner
    compare_protocols: bool = True

    def validate(self) -> None:
        """Raise InputRangeError naming the bad field."""
        if self.protocol not in PROTOCOLS:
            raise InputRangeError(f"protocol must be one of {list(PROTOCOLS)}, got {self.protocol!r}")
        if self.select not in ("paper", "cv"):
            raise InputRangeError(f"select must be 'paper' or 'cv', got {self.select!r}")
        for k in ("train", "test", "msap"):
            if k not in self.sizes or not (50 <= int(self.sizes[k]) <= MAX_EXPERIMENT_CYCLES):
                raise InputRangeError(f"sizes[{k!r}] must be in [50, {MAX_EXPERIMENT_CYCLES:,}] cycles, got {self.sizes.get(k)!r}")
        if not (2 <= self.horizon <= int(self.sizes["msap"])):
            raise InputRangeError(f"horizon must be in [2, sizes['msap']={self.sizes['msap']}], got {self.horizon}")
        if self.cv_folds < 2:
            raise InputRangeError(f"cv_folds must be >= 2, got {self.cv_folds}")
        if (20, 1e-3, 1) not in set(itertools.product(self.cv_n_hidden, self.cv_ridge, self.cv_order)):
            raise InputRangeError("the CV grid must contain the paper's optimum (20, 1e-3, 1)")


def multistep_rmse(model, ds: Dataset, horizon: int, z_min=None, z_max=None) -> tuple[float, list]:
    """RMSE of ``horizon``-step parallel predictions over consecutive windows of ``ds``.

    Returns the pooled RMSE and the list of (measured, predicted) windows.
    """
    z_min = model.z_min_ if z_min is None else z_min
    z_max = model.z_max_ if z_max is None else z_max
    o = model.order
    windows = []
    for start in range(0, len(ds) - horizon - o + 1, horizon):
        seg = ds.segment(start, start + horizon + o)
        windows.append((seg.z[o:], model.simulate(seg.u, seg.z[:o])))
    zt = np.vstack([a for a, _ in windows])
    zp = np.vstack([b for _, b in windows])
    return rmse_scaled(zt, zp, z_min, z_max), windows


def cross_validate(ds: Dataset, settings: IdentifySettings, progress: Callable[[str], None] | None = None) -> list[dict]:
    """Blocked k-fold CV on the training set: one-step scaled RMSE per hyper-parameter triple."""
    K = len(ds)
    edges = np.linspace(0, K, settings.cv_folds + 1).astype(int)
    rows = []
    grid = list(itertools.product(settings.cv_order, settings.cv_n_hidden, settings.cv_ridge))
    for i, (order, nh, lam) in enumerate(grid):
        scores = []
        for f in range(settings.cv_folds):
            a, b = int(edges[f]), int(edges[f + 1])
            train_segments = [(int(edges[g]), int(edges[g + 1])) for g in range(settings.cv_folds) if g != f]
            m = ELM(nh, lam, order, random_state=settings.elm_seed).fit(ds.u, ds.z, segments=train_segments)
            held = ds.segment(a, b)
            scores.append(rmse_scaled(held.z[order:], m.predict(held.u, held.z), m.z_min_, m.z_max_))
        rows.append(
            {
                "n_hidden": nh,
                "ridge": lam,
                "order": order,
                "rmse_cv": float(np.mean(scores)),
                "rmse_cv_std": float(np.std(scores)),
                "n_params": (6 + 3) * order * nh + nh + nh * 6,
            }
        )
        if progress and (i + 1) % 10 == 0:
            progress(f"cross-validation {i + 1}/{len(grid)}")
    best = min(rows, key=lambda r: r["rmse_cv"])
    for r in rows:
        r["best"] = r is best
    return rows


def noise_floor(sigma: np.ndarray, z_min: np.ndarray, z_max: np.ndarray) -> float:
    """Scaled RMSE of the measurement noise alone (what a perfect model of the noise-free output scores)."""
    return float(np.sqrt(np.sum((2.0 * np.asarray(sigma) / (z_max - z_min)) ** 2)))


def _log(msg: str, t0: float) -> None:
    print(f"[identify {time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)


def _experiments(
    st: IdentifySettings, params: EngineParams, out: Path, write_data: bool, log: Callable[[str], None]
) -> dict[str, dict[str, Dataset]]:
    """The data sets of the chosen protocol (and of the other one, for the comparison), written if asked."""
    protocols = [st.protocol] + ([p for p in PROTOCOLS if p != st.protocol] if st.compare_protocols else [])
    data: dict[str, dict[str, Dataset]] = {}
    for i, prot in enumerate(protocols):
        log(f"experiments: {prot} protocol, sizes {st.sizes}")
        # each MSAP window of `horizon` predictions starts from the measured output(s) that end
        # the window before it, so the MSAP run has max(order) more rows than predicted cycles
        sizes = {**st.sizes, "msap": int(st.sizes["msap"]) + max(st.cv_order)}
        data[prot] = make_datasets(prot, st.seed + 10 * i, sizes, params=params)
    if write_data:
        for prot, sets in data.items():
            for name, ds in sets.items():
                save_dataset(ds, out / "data" / f"{prot}_{name}")
        log(f"data sets written to {out / 'data'}")
    return data


def _validate(model: ELM, arx: ARX, d: dict[str, Dataset], horizon: int, sigma: np.ndarray) -> dict[str, Any]:
    """One-step and multi-step RMSE of the ELM and the ARX baseline, and the measurement-noise floor."""
    test, msap = d["test"], d["msap"]
    r600, windows = multistep_rmse(model, msap, horizon)
    return {
        "rmse_one_step": model.score(test.u, test.z),
        "rmse_600_step": r600,
        "rmse_arx_one_step": rmse_scaled(test.z[arx.order :], arx.predict(test.u, test.z), model.z_min_, model.z_max_),
        "rmse_arx_600_step": multistep_rmse(arx, msap, horizon, model.z_min_, model.z_max_)[0],
        "noise_floor": noise_floor(sigma, model.z_min_, model.z_max_),
        "windows": windows,
    }


def _protocol_comparison(model: ELM, hp: dict[str, Any], data: dict[str, dict[str, Dataset]], st: IdentifySettings) -> list[dict[str, Any]]:
    """Each protocol's model on each protocol's test and MSAP sets (scaled like the chosen model)."""
    out = []
    for prot in data:
        m = model if prot == st.protocol else ELM(**hp, random_state=st.elm_seed).fit(data[prot]["train"].u, data[prot]["train"].z)
        for tp in data:
            te, ms = data[tp]["test"], data[tp]["msap"]
            out.append(
                {
                    "trained_on": prot,
                    "tested_on": tp,
                    "rmse_one_step": rmse_scaled(te.z[m.order :], m.predict(te.u, te.z), model.z_min_, model.z_max_),
                    "rmse_600_step": multistep_rmse(m, ms, st.horizon, model.z_min_, model.z_max_)[0],
                }
            )
    return out


def export_model(model: ELM, out: Path | str, seeds: dict[str, Any], train_data_sha256: str, protocol: str) -> None:
    """elm.json (with the seeds and the training-data hash) and the two CasADi files (CasADi's serialization)."""
    out = Path(out)
    model.save(out / "elm.json", seeds=seeds, train_data_sha256=train_data_sha256, protocol=protocol)
    f, jac = model.to_casadi()
    f.save(str(out / "elm.casadi"))
    jac.save(str(out / "elm_jacobian.casadi"))


def _export(model: ELM, out: Path, data: dict[str, dict[str, Dataset]], st: IdentifySettings) -> dict[str, Any]:
    """Export the model with the seeds of every data set; returns the seeds."""
    seeds = {
        "datasets": {prot: {name: ds.meta["seed"] for name, ds in sets.items()} for prot, sets in data.items()},
        "elm_random_state": st.elm_seed,
    }
    export_model(model, out, seeds, data[st.protocol]["train"].content_hash(), st.protocol)
    return seeds


def identify(
    out_dir: Path | str,
    settings: IdentifySettings | None = None,
    *,
    params: EngineParams | None = None,
    write_data: bool = True,
    plots: bool = True,
    quiet: bool = False,
) -> dict[str, Any]:
    """Run the whole identification and write its files into ``out_dir``; returns the summary dict."""
    st = settings or IdentifySettings()
    st.validate()
    params = params or EngineParams()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log: Callable[[str], None] = (lambda m: None) if quiet else (lambda m: _log(m, t0))
    data = _experiments(st, params, out, write_data, log)
    train = data[st.protocol]["train"]
    log("cross-validation")
    cv = cross_validate(train, st, log)
    best = next(r for r in cv if r["best"])
    hp: dict[str, Any] = dict(PAPER_HYPERPARAMETERS) if st.select == "paper" else {k: best[k] for k in ("n_hidden", "ridge", "order")}
    log(f"final fit {hp}")
    model = ELM(**hp, random_state=st.elm_seed).fit(train.u, train.z)
    arx = ARX(order=hp["order"]).fit(train.u, train.z)
    v = _validate(model, arx, data[st.protocol], st.horizon, np.asarray(params.sigma_meas))
    windows = v.pop("windows")
    comparison = []
    if st.compare_protocols:
        log("protocol comparison")
        comparison = _protocol_comparison(model, hp, data, st)
    log("export: JSON model and CasADi functions")
    seeds = _export(model, out, data, st)
    summary = _summary(st, params, model, hp, cv, best, v, comparison, seeds, train.content_hash())
    atomic_write_text(out / "identification.json", json.dumps(summary, indent=1))
    if plots:
        log("plots and report")
        from hcci_mpc.sim.plots import plot_identification_data, plot_multistep

        plot_multistep(windows, out / "plots", model.order)
        plot_identification_data(train, out / "plots" / "aprbs_data.png")
    from hcci_mpc.model.report import write_report

    write_report(summary, out / "report.md", with_plots=plots)
    summary["wall_time_s"] = time.perf_counter() - t0
    log(f"done in {summary['wall_time_s']:.1f} s: {out}")
    return summary


def _summary(
    st: IdentifySettings,
    params: EngineParams,
    model: ELM,
    hp: dict[str, Any],
    cv: list[dict[str, Any]],
    best: dict[str, Any],
    v: dict[str, Any],
    comparison: list[dict[str, Any]],
    seeds: dict[str, Any],
    data_hash: str,
) -> dict[str, Any]:
    """identification.json: figures, CV table, seeds, scaling bounds, files (key order is the file's)."""
    return {
        "package_version": __version__,
        "protocol": st.protocol,
        "seeds": seeds,
        "sizes": {k: int(x) for k, x in st.sizes.items()},
        "horizon": st.horizon,
        "hyperparameters": {**hp, "activation": "sigmoid", "selected_by": st.select},
        "cv_best": {k: best[k] for k in ("n_hidden", "ridge", "order", "rmse_cv")},
        "cv_table": cv,
        "rmse_one_step": v["rmse_one_step"],
        "rmse_600_step": v["rmse_600_step"],
        "rmse_ratio_600_to_one_step": v["rmse_600_step"] / v["rmse_one_step"],
        "rmse_arx_one_step": v["rmse_arx_one_step"],
        "rmse_arx_600_step": v["rmse_arx_600_step"],
        "noise_floor": v["noise_floor"],
        "paper": {"rmse_one_step": PAPER_RMSE["one_step"], "rmse_600_step": PAPER_RMSE["600_step"], "n_params": 320},
        "n_params": model.n_params_,
        "protocol_comparison": comparison,
        "z_min": model.z_min_.tolist(),
        "z_max": model.z_max_.tolist(),
        "u_min": model.u_min_.tolist(),
        "u_max": model.u_max_.tolist(),
        "output_names": list(OUTPUT_NAMES),
        "input_names": list(INPUT_NAMES),
        "train_data_sha256": data_hash,
        "files": {"model": "elm.json", "casadi": "elm.casadi", "casadi_jacobian": "elm_jacobian.casadi"},
        "casadi_signature": {"elm.casadi": "z_next = f(z, u)", "elm_jacobian.casadi": "(A, B) = (df/dz, df/du)"},
        "engine_params": params.to_dict(),
        "settings": _settings_json(st),
    }


def _settings_json(st: IdentifySettings) -> dict:
    d = asdict(st)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def install_default_model(src_dir: Path | str, dest_dir: Path | str = DEFAULT_MODEL_DIR) -> None:
    """Copy the model files of an identification run into the package's default-model folder."""
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    for name in MODEL_FILES:
        shutil.copyfile(Path(src_dir) / name, dest / name)


def load_default_model(model_dir: Path | str | None = None) -> ELM:
    """The identified ELM shipped with the package (or the one in ``model_dir``)."""
    return ELM.load(Path(model_dir or DEFAULT_MODEL_DIR) / "elm.json")


def model_difference(dir_a: Path | str, dir_b: Path | str) -> float:
    """The largest difference between two model folders' ELMs (weights and scaling), relative to each array's
    largest magnitude: 0.0 for the same numbers. Used where regenerated files cannot be the same bytes (a CPU
    whose float64 exp/log round differently from the machine that wrote them)."""
    a, b = (json.loads((Path(d) / "elm.json").read_text()) for d in (dir_a, dir_b))
    worst = 0.0
    for group in ("weights", "scaling"):
        for k in b[group]:
            x, y = np.asarray(a[group][k], float), np.asarray(b[group][k], float)
            if x.shape != y.shape:
                return float("inf")
            worst = max(worst, float(np.max(np.abs(x - y)) / max(float(np.max(np.abs(y))), 1e-300)))
    return worst
