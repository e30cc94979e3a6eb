"""The ``hcci-mpc`` command: a thin dispatcher over the package's functions.

Subcommands: ``identify`` (experiments, CV, fit, validation, export), ``engine`` (run the
virtual engine on an input CSV or a built-in A-PRBS), ``closed-loop`` (the paper's cases and
figures), ``qp-export`` (the QPs of a closed loop as a test set), ``solvers`` (list them),
``bench`` (accuracy and timing of every method, the CI timing check) and ``report``. The CLI is
the one place that composes the layers: it looks solvers up by name and dispatches to the bench.
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import sys
import time
from pathlib import Path
from typing import Any

# single-threaded BLAS for timing (set before numpy loads; the bench measures tiny problems)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

import hcci_mpc.cli.args as A  # noqa: E402
from hcci_mpc.cli import ecu_cmds  # noqa: E402
from hcci_mpc.constants import CA50, EVC, FM, IMEP, INPUT_NAMES, OUTPUT_NAMES, RMAX, RMAX_LIMIT, SOI, U_MAX, U_MIN  # noqa: E402
from hcci_mpc.exceptions import DataFileError, HcciMpcError, InputRangeError  # noqa: E402
from hcci_mpc.problem.cases import case_numbers, get_case  # noqa: E402
from hcci_mpc.problem.config import CONSTRAINT_MODES, DISTURBANCE_MODELS, MPCConfig  # noqa: E402
from hcci_mpc.sim.plants import plant_names  # noqa: E402


def _add_identify(sub: Any) -> None:
    from hcci_mpc.model.experiments import DEFAULT_PROTOCOL, PAPER_SIZES, PROTOCOLS

    q = sub.add_parser("identify", help="identify the ELM engine model from A-PRBS experiments")
    q.add_argument("--out", type=A.out_dir, default=Path("identification"), help="output folder (default: ./identification)")
    q.add_argument("--protocol", choices=PROTOCOLS, default=DEFAULT_PROTOCOL, help=f"default {DEFAULT_PROTOCOL}")
    q.add_argument("--seed", type=A.seed, default=0, help="data-set seed (default 0)")
    q.add_argument("--elm-seed", type=A.seed, default=0, help="ELM random_state (default 0)")
    q.add_argument("--sizes", type=A.sizes, default=dict(PAPER_SIZES), help="TRAIN,TEST,MSAP cycles (default: the paper's 16000,7000,2400)")
    q.add_argument("--horizon", type=A.positive_int, default=600, help="multi-step prediction horizon (default 600)")
    q.add_argument("--select", choices=("paper", "cv"), default="paper", help="the paper's (20, 1e-3, 1) or the CV winner (default paper)")
    q.add_argument("--no-data", action="store_true", help="do not write the data sets")
    q.add_argument("--no-plots", action="store_true", help="do not draw the figures")
    q.add_argument("--install-default", action="store_true", help="also copy the model files into the package as its default model")
    q.add_argument("--quiet", action="store_true")


def _add_engine(sub: Any) -> None:
    e = sub.add_parser("engine", help="run the virtual engine on an input sequence")
    e.add_argument("--input", type=A.in_file, help="CSV with columns FM, EVC, SOI (default: a built-in A-PRBS)")
    e.add_argument("--out", type=A.out_file, required=True, help="output CSV")
    e.add_argument("--seed", type=A.seed, default=0, help="noise seed (default 0)")
    e.add_argument("--cycles", type=A.cycles(1), default=None, help="length of the built-in A-PRBS (default 2000; not with --input)")
    e.add_argument("--process-noise", type=A.on_off, default=True, metavar="on|off", help="default on")
    e.add_argument("--measurement-noise", type=A.on_off, default=True, metavar="on|off", help="default on")


def _add_closed_loop(sub: Any) -> None:
    cases, plants = [str(c) for c in case_numbers()], plant_names()
    c = sub.add_parser("closed-loop", help="run the paper's closed-loop cases and draw the paper's figures")
    c.add_argument("--case", choices=cases + ["all"], default="all", help="default all")
    c.add_argument("--plant", choices=plants + ["all"], default="all", help="default all (= elm and engine)")
    c.add_argument(
        "--solver",
        default="daqp-direct",
        help="any registered method: a QP solver or a controller (see 'hcci-mpc solvers'; default daqp-direct)",
    )
    c.add_argument("--cycles", type=A.cycles(2), default=1200, help="default 1200")
    c.add_argument("--seed", type=A.seed, default=0, help="default 0")
    c.add_argument("--out", type=A.out_dir, default=Path("closed_loop"), help="default ./closed_loop")
    c.add_argument("--model", type=A.in_dir, default=None, help="model folder (default: the shipped model)")
    c.add_argument(
        "--disturbance",
        choices=DISTURBANCE_MODELS,
        default=MPCConfig().disturbance,
        help=f"output (offset-free prediction) or none (the paper's); default {MPCConfig().disturbance}",
    )
    c.add_argument(
        "--backoff",
        type=A.non_negative,
        default=MPCConfig().backoff_kappa,
        metavar="KAPPA",
        help=f"with --disturbance output: tighten the state bounds by KAPPA innovation spreads (default {MPCConfig().backoff_kappa:g})",
    )


def _add_export_c(sub: Any) -> None:
    from hcci_mpc.embedded.steps import STEPS

    e = sub.add_parser("export-c", help="write the one-call C step of a controller for firmware (sources, Makefile, replay test)")
    exported = [name for name, step in STEPS.items() if step.exported]
    e.add_argument("--controller", choices=exported, default="c-step-daqp", help="a C step (hcci_mpc.embedded.steps); default c-step-daqp")
    e.add_argument("--case", choices=[str(c) for c in case_numbers()], default="2", help="its configuration and trace (default 2)")
    e.add_argument("--precision", choices=("double", "single"), default="double", help="default double")
    e.add_argument("--disturbance", choices=DISTURBANCE_MODELS, default=MPCConfig().disturbance, help="default output")
    e.add_argument("--cycles", type=A.int_at_least(2, 5000), default=120, help="cycles of the recorded trace (default 120)")
    e.add_argument("--model", type=A.in_dir, default=None, help="model folder (default: the shipped model)")
    e.add_argument("--out", type=Path, required=True, help="a new or empty folder (never overwritten)")
    e.add_argument("--no-analysis", action="store_true", help="skip the worst-case stack and MISRA report of its README (some 15 s)")


def cmd_export_c(args: argparse.Namespace) -> int:
    from hcci_mpc.embedded.export import export_c
    from hcci_mpc.model.identify import load_default_model

    cfg = get_case(int(args.case)).config(disturbance=args.disturbance)
    model = load_default_model(args.model)
    analyse = not args.no_analysis
    done = export_c(model, cfg, args.out, args.precision, case=int(args.case), cycles=args.cycles, step=args.controller, analyse=analyse)
    print(f"{args.controller}, case {args.case}, {args.precision}: {done['out']} (make host && ./replay; make m7; make m4)")
    return 0


def _add_qp_export(sub: Any) -> None:
    x = sub.add_parser("qp-export", help="write the QPs met along a closed-loop run (NPZ test set, or a qpbenchmark test set)")
    x.add_argument(
        "--format", choices=("npz", "qpbenchmark"), default="npz", help="npz (default): one file; qpbenchmark: a test-set folder"
    )
    x.add_argument("--case", choices=[str(c) for c in case_numbers()], default=None, help="the case (npz)")
    x.add_argument("--cases", default=None, help="qpbenchmark: comma-separated cases (default all)")
    x.add_argument("--modes", default=None, help="qpbenchmark: comma-separated constraint modes (default hard,soft)")
    x.add_argument("--cycles", type=A.cycles(2), required=True)
    x.add_argument(
        "--out",
        type=A.given_path,
        required=True,
        help="npz: the file to write; qpbenchmark: a new or empty folder (or its earlier set)",
    )
    x.add_argument("--mode", choices=CONSTRAINT_MODES, default=None, help="npz: the constraint mode (default hard)")
    x.add_argument(
        "--disturbance",
        choices=DISTURBANCE_MODELS,
        default="none",
        help="none (default): the bench's problem, the paper's (linearized at the measurement, no back-off); "
        "output: the offset-free controller's (observer and back-off)",
    )
    x.add_argument("--plant", choices=plant_names(), default="elm", help="default elm")
    x.add_argument("--seed", type=A.seed, default=0, help="default 0")
    x.add_argument("--model", type=A.in_dir, default=None, help="model folder (default: the shipped model)")


def _add_bench(sub: Any) -> None:
    b = sub.add_parser("bench", help="compare every method on the paper's cases: accuracy and timing")
    b.add_argument("--quick", action="store_true", help="short scenarios and a subset of the ladder (< 60 s)")
    b.add_argument("--solvers", default=None, help="comma-separated methods (default: all available)")
    b.add_argument("--cases", default=",".join(str(c) for c in case_numbers()), help="comma-separated case numbers (default all)")
    b.add_argument(
        "--plant", choices=plant_names() + ["all"], default=None, help="plant (default: elm with --quick, all = elm and engine otherwise)"
    )
    b.add_argument("--seed", type=A.seed, default=0, help="reference and noise seed (default 0)")
    b.add_argument("--out", type=A.out_dir, default=None, help="results folder (default: bench_results or bench_quick)")
    b.add_argument("--budget-ms", type=A.budget_ms, default=1.0, help="embedded deadline [ms], besides the 48 ms cycle (default 1)")
    b.add_argument("--cycles", type=A.cycles(10), default=None, help="cycles per case (default 180 quick, 600 full)")
    b.add_argument("--no-ladder", action="store_true", help="default settings only")
    b.add_argument("--horizon", type=A.horizons, default=None, metavar="N,N,...", help="the bench at each horizon Ny = Nu = N")
    b.add_argument(
        "--control-horizon", type=A.int_at_least(1, A.MAX_HORIZON), default=None, metavar="NU", help="with --horizon: Nu = min(NU, N)"
    )
    b.add_argument("--check", type=A.in_file, default=None, metavar="BASELINE", help="rerun the quick bench and compare")
    b.add_argument("--update-baseline", type=A.out_file, default=None, metavar="BASELINE", help="write a new baseline")
    b.add_argument("--quiet", action="store_true")


def _add_sweep(sub: Any) -> None:
    w = sub.add_parser("sweep", help="Monte Carlo closed loops over seeds x cases x plants x methods, on Dask")
    w.add_argument(
        "--seeds", type=A.int_at_least(1, A.MAX_SEEDS), default=8, help=f"noise seeds 0..N-1, at most {A.MAX_SEEDS:,} (default 8)"
    )
    w.add_argument("--cases", default=",".join(str(c) for c in case_numbers()), help="comma-separated (default all)")
    w.add_argument("--plants", default="elm,engine", help="comma-separated registered plants (default elm,engine)")
    w.add_argument("--solvers", default="daqp-direct", help="comma-separated methods (default daqp-direct; NMPC always)")
    w.add_argument(
        "--disturbance", default=MPCConfig().disturbance, help=f"comma-separated from none,output (default {MPCConfig().disturbance})"
    )
    w.add_argument("--cycles", type=A.cycles(10), default=600, help="cycles per loop (default 600)")
    w.add_argument("--out", type=A.out_dir, default=Path("sweep_results"), help="default ./sweep_results")
    g = w.add_mutually_exclusive_group()
    # default None (2 when not given): argparse sees a value equal to its default as absent, so "--workers 2
    # --scheduler X" would pass the exclusion
    g.add_argument(
        "--workers", type=A.workers, default=None, help=f"LocalCluster processes, 0: serial, at most {A.MAX_WORKERS} (default 2)"
    )
    g.add_argument(
        "--scheduler", type=A.scheduler_address, default=None, metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786"
    )
    w.add_argument("--quiet", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hcci-mpc", description="MPC bench for a gasoline HCCI engine")
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)
    _add_identify(sub)
    _add_engine(sub)
    _add_closed_loop(sub)
    _add_qp_export(sub)
    _add_export_c(sub)
    ecu_cmds.add_pil(sub)
    sub.add_parser("solvers", help="list the QP solvers available here")
    _add_bench(sub)
    _add_sweep(sub)
    r = sub.add_parser("report", help="build the Markdown report and plots from saved bench results")
    r.add_argument("dir", type=A.in_dir, help="a bench results folder")
    return p


def read_input_csv(path: Path) -> np.ndarray:
    """Read FM, EVC, SOI columns; errors name the line and column."""
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark (spreadsheet export) is fine
    except UnicodeDecodeError:
        raise DataFileError(f"{path}: not a text CSV file (it does not decode as UTF-8)") from None
    except OSError as exc:
        raise DataFileError(f"cannot read {path}: {exc.strerror}") from exc
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataFileError(f"{path}: the file is empty; expected a header with {', '.join(INPUT_NAMES)}") from None
    twice = sorted({h for h in header if header.count(h) > 1})
    if twice:
        raise DataFileError(f"{path} line 1: column(s) {', '.join(twice)} appear more than once; header is {header}")
    missing = [n for n in INPUT_NAMES if n not in header]
    if missing:
        raise DataFileError(f"{path} line 1: missing column(s) {', '.join(missing)}; header is {header}")
    cols = [header.index(n) for n in INPUT_NAMES]
    rows = [
        _input_row(path, lineno, row, cols) for lineno, row in enumerate(reader, start=2) if row and not all(not c.strip() for c in row)
    ]
    if not rows:
        raise DataFileError(f"{path}: no data rows after the header")
    return np.array(rows)


def _input_row(path: Path, lineno: int, row: list[str], cols: list[int]) -> list[float]:
    """One data row's FM, EVC, SOI, each a number inside the actuator box; errors name the line and column."""
    values = []
    for k, (j, name) in enumerate(zip(cols, INPUT_NAMES)):
        if j >= len(row):
            raise DataFileError(f"{path} line {lineno}, column {name}: value missing")
        try:
            v = float(row[j])
        except ValueError:
            raise DataFileError(f"{path} line {lineno}, column {name}: {row[j]!r} is not a number") from None
        if not np.isfinite(v) or not (U_MIN[k] <= v <= U_MAX[k]):
            raise DataFileError(f"{path} line {lineno}, column {name}: {row[j].strip()} is outside [{U_MIN[k]:g}, {U_MAX[k]:g}]")
        values.append(v)
    return values


LONG_RUN = 50_000  # cycles: an engine run this long (about 13 s and more) reports its progress


def cmd_engine(args: argparse.Namespace) -> int:
    from hcci_mpc.engine.virtual import VirtualEngine
    from hcci_mpc.io import atomic_write_text
    from hcci_mpc.model.experiments import aprbs

    if args.input is not None and args.cycles is not None:
        raise A.UsageError("--cycles sets the length of the built-in A-PRBS; with --input the file sets it")
    if args.input is not None and args.input.resolve() == args.out.resolve():
        raise A.UsageError(f"--out {args.out} is the --input file; choose another output file")
    if args.input is not None:
        U = read_input_csv(args.input)
    else:
        rng = np.random.default_rng(np.random.SeedSequence(args.seed).spawn(2)[1])
        U = aprbs(args.cycles or 2000, U_MIN, U_MAX, 5, 25, rng)
    eng = VirtualEngine(process_noise=args.process_noise, measurement_noise=args.measurement_noise, seed=args.seed)
    Z = np.empty((len(U), len(OUTPUT_NAMES)))
    tenth = max(1, len(U) // 10)
    for k, u in enumerate(U):
        Z[k] = eng.step(u)
        if len(U) >= LONG_RUN and (k + 1) % tenth == 0:
            print(f"engine: {k + 1} of {len(U)} cycles", file=sys.stderr, flush=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(INPUT_NAMES) + list(OUTPUT_NAMES))
    for u, z in zip(U, Z):
        w.writerow([f"{v:.6g}" for v in u] + [f"{v:.6g}" for v in z])
    atomic_write_text(args.out, buf.getvalue())
    print(f"wrote {len(U)} cycles to {args.out}", file=sys.stderr)
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    from hcci_mpc.bench.store import claim
    from hcci_mpc.model.identify import IdentifySettings, identify, install_default_model

    st = IdentifySettings(
        protocol=args.protocol,
        seed=args.seed,
        elm_seed=args.elm_seed,
        sizes=args.sizes,
        horizon=args.horizon,
        select=args.select,
    )
    st.validate()
    # marked as identify's, as the other commands mark theirs: never into a bench's or a sweep's folder (its
    # report.md), and a bench never into this one
    claim(args.out, "identify")
    s = identify(args.out, st, write_data=not args.no_data, plots=not args.no_plots, quiet=args.quiet)
    if args.install_default:
        install_default_model(args.out)
    print(
        f"one-step RMSE {s['rmse_one_step']:.4f} (paper 0.1085), {st.horizon}-step {s['rmse_600_step']:.4f} "
        f"(paper 0.1092), ARX {s['rmse_arx_one_step']:.4f} / {s['rmse_arx_600_step']:.4f}, "
        f"noise floor {s['noise_floor']:.4f}, {s['n_params']} parameters, "
        f"wall time {s['wall_time_s']:.1f} s; report: {Path(args.out) / 'report.md'}"
    )
    return 0


def _print_case2_moves(runs: dict[tuple[int, str], Any], plants: tuple[str, ...]) -> None:
    """How case 2 moves the inputs, where case 1 (no constraint) exceeded the Rmax limit."""
    for plant in plants:
        if (1, plant) not in runs or (2, plant) not in runs:
            continue
        r1, r2 = runs[(1, plant)], runs[(2, plant)]
        hot = r1.z[1:, RMAX] > RMAX_LIMIT
        if hot.any():
            du = (r2.u[hot] - r1.u[hot]).mean(axis=0)
            dz = (r2.z[1:][hot] - r1.z[1:][hot]).mean(axis=0)
            print(
                f"case 2 vs case 1 ({plant}) over the {int(hot.sum())} cycles where case 1 had Rmax > {RMAX_LIMIT:g}: "
                f"dFM {du[FM]:+.2f} mg, dEVC {du[EVC]:+.2f} deg, dSOI {du[SOI]:+.2f} deg -> "
                f"CA50 {dz[CA50]:+.2f} deg, Rmax {dz[RMAX]:+.2f} bar/deg, IMEP {dz[IMEP]:+.3f} bar"
            )


def _closed_loop_changes(args: argparse.Namespace) -> tuple[dict[str, Any], Any]:
    """The configuration changes of a closed-loop run and its model, checked, and its --out claimed (before anything
    runs; nothing is created before the inputs are read)."""
    from hcci_mpc.bench.methods import get_method
    from hcci_mpc.bench.store import claim
    from hcci_mpc.model.identify import load_default_model

    get_method(args.solver)  # unknown names fail first
    changes = {"disturbance": args.disturbance, "backoff_kappa": args.backoff}
    MPCConfig(**changes)  # a bad combination fails before anything runs
    model = load_default_model(args.model)
    settings = {"solver": args.solver, "cycles": args.cycles, "seed": args.seed, "model": str(args.model), **changes}
    claim(args.out, "closed-loop", settings)  # never replaces another command's files or another run's
    return changes, model


def never_moved(res: Any) -> str | None:
    """Why a closed loop never applied a computed move (it held the input on every cycle), or None if it did."""
    held = [str(i.get("message") or i["status"]) for i in res.infos if i["fallback"] == "hold"]
    if len(held) < len(res.infos):
        return None
    return f"held the input on all {len(held)} cycles, never applying a computed move (cycle 0: {' '.join(held[0].split())[:300]})"


def cmd_closed_loop(args: argparse.Namespace) -> int:
    from hcci_mpc.bench.closed_loop_run import run_case, write_run
    from hcci_mpc.sim.metrics import closed_loop_metrics, solver_metrics
    from hcci_mpc.sim.plots import plot_closed_loop

    changes, model = _closed_loop_changes(args)
    failed: dict[str, str] = {}
    cases = tuple(case_numbers()) if args.case == "all" else (int(args.case),)
    plants = tuple(plant_names(all_only=True)) if args.plant == "all" else (args.plant,)
    print(
        f"{'run':16s} {'RMSE IMEP':>9s} {'RMSE CA50':>9s} {'settled':>8s} {'Rmax>' + format(RMAX_LIMIT, 'g'):>8s} "
        f"{'true':>5s} {'fallbacks':>9s} {'step p99 us':>11s}"
    )
    runs = {}
    for case in cases:
        cfg = get_case(case).config(**changes)
        for plant in plants:
            res, ran_as = run_case(model, case, plant, args.solver, args.cycles, args.seed, **changes)
            if ran_as.startswith("numpy twin"):
                print(f"{args.solver} ran as its {ran_as.removeprefix('numpy ')}", file=sys.stderr)
            runs[(case, plant)] = res
            if (why := never_moved(res)) is not None:
                failed[f"case{case}_{plant}"] = why
            m = {**closed_loop_metrics(res.z, res.u, res.reference, cfg, get_case(case).stepwise, res.z_true), **solver_metrics(res)}
            name = f"case{case}_{plant}"
            write_run(
                args.out,
                name,
                res,
                {
                    "case": case,
                    "plant": plant,
                    "solver": args.solver,
                    "ran_as": ran_as,
                    "seed": args.seed,
                    "cycles": args.cycles,
                    "metrics": m,
                    "config": cfg.to_dict(),
                },
            )
            plot_closed_loop(
                {args.solver: (res.z, res.u)},
                res.reference,
                args.out / f"{name}_states.png",
                args.out / f"{name}_inputs.png",
                f"Case {case}, plant: {plant}, solver: {args.solver}",
                u_min=cfg.u_min,
                u_max=cfg.u_max,
            )
            print(
                f"{name:16s} {m['rmse_imep']:9.3f} {m['rmse_ca50']:9.2f} {m['steps_settled']:>3d}/{m['steps']:<4d} "
                f"{m['rmax_excursions']:8d} {m['rmax_excursions_true']:5d} {m['fallbacks']:9d} {m['step_us_p99']:11.0f}"
            )
    _print_case2_moves(runs, plants)
    print(f"trajectories, metrics and figures in {args.out}")
    for name, why in failed.items():
        print(f"hcci-mpc closed-loop: error: {name} with {args.solver} {why}", file=sys.stderr)
    return 1 if failed else 0


def _checked(check: Any, value: Path, flag: str) -> None:
    """An argument whose check depends on another (``--format``): its error as the parser's would be."""
    try:
        check(str(value))
    except argparse.ArgumentTypeError as exc:
        raise A.UsageError(f"argument {flag}: {exc}") from None


def _export_config(case: int, mode: str, disturbance: str) -> Any:
    """The exported problem: ``none`` is what bench.settings.bench_config compares on; ``output`` the offset-free one."""
    problem = {"disturbance": "none", "backoff_kappa": 0.0} if disturbance == "none" else {"disturbance": "output"}
    return get_case(case).config(mode=mode, **problem)


def _qpbenchmark_export(args: argparse.Namespace) -> int:
    from hcci_mpc import solvers
    from hcci_mpc.bench.store import claim
    from hcci_mpc.io import undone_on_failure
    from hcci_mpc.model.identify import load_default_model
    from hcci_mpc.sim.qp_set import closed_loop_qps
    from hcci_mpc.sim.qpbenchmark_set import write_test_set

    for flag, value, instead in (("--case", args.case, "--cases"), ("--mode", args.mode, "--modes")):
        if value is not None:  # the npz export's flag would be ignored here: refused, not silently dropped
            raise A.UsageError(f"{flag} is the npz export's; a qpbenchmark test set takes {instead} (comma-separated)")
    cases = _names(args.cases or ",".join(map(str, case_numbers())), [str(c) for c in case_numbers()], "--cases")
    modes = _names(args.modes or ",".join(CONSTRAINT_MODES), list(CONSTRAINT_MODES), "--modes")
    _checked(A.out_dir, args.out, "--out")
    model = load_default_model(args.model)
    meta = {"cases": list(map(int, cases)), "modes": list(modes), "plant": args.plant, "seed": args.seed, "cycles": args.cycles}
    meta["disturbance"] = args.disturbance
    with undone_on_failure(args.out):  # a full disk or an interrupt leaves no part of a test set
        # a new or empty folder, or this command's earlier set of the same settings (rewritten to the same files):
        # never a folder of other files, whose problems the generated loader would read as its own
        claim(args.out, "qp-export", {**meta, "model": str(args.model)}, fresh=True)
        sets, configs = {}, {}
        for c in map(int, cases):
            for mode in modes:
                cfg = _export_config(c, mode, args.disturbance)
                configs[f"{c}-{mode}"] = cfg.to_dict()
                session = solvers.get("daqp-direct").session_factory()
                sets[(c, mode)] = closed_loop_qps(
                    model, c, args.cycles, session=session, exact=solvers.exact_solve, plant=args.plant, seed=args.seed, config=cfg
                )
        n = write_test_set(sets, args.out, args.plant, {**meta, "configs": configs})
    print(f"wrote {n} QPs as a qpbenchmark test set to {args.out} (python {args.out / 'hcci_mpc_qps.py'} run)")
    return 0


def cmd_qp_export(args: argparse.Namespace) -> int:
    from hcci_mpc import solvers
    from hcci_mpc.io import undone_on_failure
    from hcci_mpc.model.identify import load_default_model
    from hcci_mpc.sim.qp_set import closed_loop_qps, export_qps

    if args.format == "qpbenchmark":
        return _qpbenchmark_export(args)
    if args.case is None:
        raise A.UsageError("qp-export --format npz needs --case")
    for flag, value in (("--cases", args.cases), ("--modes", args.modes)):
        if value is not None:
            raise A.UsageError(f"{flag} is the qpbenchmark test set's; the npz export takes one --case and --mode")
    args.mode = args.mode or "hard"
    _checked(A.out_file, args.out, "--out")
    model = load_default_model(args.model)
    case = int(args.case)
    cfg = _export_config(case, args.mode, args.disturbance)
    cases = closed_loop_qps(
        model,
        case,
        args.cycles,
        session=solvers.get("daqp-direct").session_factory(),
        exact=solvers.exact_solve,
        plant=args.plant,
        seed=args.seed,
        config=cfg,
    )
    meta = {
        "case": case,
        "mode": args.mode,
        "disturbance": cfg.disturbance,
        "plant": args.plant,
        "seed": args.seed,
        "cycles": args.cycles,
        "n_y": cfg.n_y,
        "n_u": cfg.n_u,
        "config": cfg.to_dict(),
    }
    with undone_on_failure(args.out):  # a full disk leaves neither the file nor a folder made for it
        export_qps(cases, args.out, meta)
    statuses: dict[str, int] = {}
    for c in cases:
        statuses[c.status_star] = statuses.get(c.status_star, 0) + 1
    print(f"wrote {len(cases)} QPs (n={cases[0].qp.n}, m={cases[0].qp.m}; exact solver: {statuses}) to {args.out}")
    return 0


def cmd_solvers(args: argparse.Namespace) -> int:
    """Every registered method: the QP solvers (each one the paper's linear MPC), then the other controllers, each
    with its declared family, timing and needs."""
    from hcci_mpc.bench.methods import all_methods, get_method

    methods = [get_method(n) for n in all_methods()]
    width = max(len(m.name) for m in methods)
    for m in methods:
        c = m.capabilities
        tags = f"{c.family}, timed by {c.timing}" + (", needs a C compiler" if c.needs_compiler else "")
        tags += "" if c.quick else ", full bench only"
        print(f"{m.name:{width}s}  {m.description} [{tags}]")
    return 0


def _bench_settings(args: argparse.Namespace) -> Any:
    from hcci_mpc.bench.methods import parse_methods
    from hcci_mpc.bench.run import BenchSettings

    if args.check is not None and args.update_baseline is not None:
        raise A.UsageError("--check and --update-baseline exclude each other: check against a baseline, or write one")
    if args.control_horizon is not None and args.horizon is None:
        raise A.UsageError("--control-horizon needs --horizon (the paper's problem has Ny = Nu = 3)")
    if args.horizon is not None and (args.check is not None or args.update_baseline is not None):
        raise A.UsageError("--horizon runs the bench at other horizons; the timing check runs at the paper's (omit one)")
    if args.solvers is not None and not [t for t in args.solvers.split(",") if t.strip()]:
        raise A.UsageError("--solvers must name at least one method (omit it for all)")
    known = case_numbers()
    try:
        cases = tuple(int(c) for c in args.cases.split(","))
    except ValueError:
        cases = ()
    if not cases or any(c not in known for c in cases):
        raise InputRangeError(f"--cases must be a comma-separated list from {','.join(map(str, known))}; got {args.cases!r}")
    A.distinct(cases, "--cases")
    if not (args.budget_ms > 0):
        raise InputRangeError(f"--budget-ms must be > 0, got {args.budget_ms}")
    quick = args.quick or args.check is not None or args.update_baseline is not None
    plant = args.plant or ("elm" if quick else "all")
    plants = tuple(plant_names(all_only=True)) if plant == "all" else (plant,)
    return BenchSettings(
        cases=cases,
        plants=plants,
        methods=A.distinct(parse_methods(args.solvers), "--solvers") if args.solvers is not None else (),  # () = the quick or full set
        quick=quick,
        seed=args.seed,
        budget_ms=args.budget_ms,
        n_cycles=args.cycles,
        ladder=not args.no_ladder,
    )


def cmd_bench(args: argparse.Namespace) -> int:
    from hcci_mpc.bench.report import write_report
    from hcci_mpc.bench.run import run_bench
    from hcci_mpc.bench.slowdown import from_environment
    from hcci_mpc.model.identify import load_default_model

    st = _bench_settings(args)
    if args.check is not None or args.update_baseline is not None:
        from hcci_mpc.bench.check import run_check

        with from_environment():  # the CI's injected slowdown, if it asks for one
            return run_check(st, baseline=args.check, update=args.update_baseline, out=args.out, quiet=args.quiet)
    if args.horizon is not None:
        return _bench_horizons(args, st)
    out = args.out or Path("bench_quick" if st.quick else "bench_results")
    t0 = time.perf_counter()
    summary = run_bench(load_default_model(), out, st, quiet=args.quiet)
    report = write_report(out)
    print(f"{len(summary['rows'])} summary rows in {out / 'summary.json'}; report {report}; wall time {time.perf_counter() - t0:.1f} s")
    return 0


def _bench_horizons(args: argparse.Namespace, st: Any) -> int:
    from hcci_mpc.bench.horizons import run_horizons
    from hcci_mpc.model.identify import load_default_model

    out = args.out or Path("bench_horizons")
    t0 = time.perf_counter()
    doc = run_horizons(load_default_model(), out, st, args.horizon, args.control_horizon, quiet=args.quiet)
    where = f"{out / 'horizons.json'}; report {out / 'horizons.md'}"
    print(f"{len(doc['rows'])} rows at N = {args.horizon} in {where}; wall time {time.perf_counter() - t0:.1f} s")
    return 0


def _names(text: str, known: list[str], flag: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in known]
    if not names or bad:
        raise A.UsageError(f"{flag} must be a comma-separated list from {', '.join(known)}; got {text!r}")
    return A.distinct(names, flag)


def cmd_sweep(args: argparse.Namespace) -> int:
    from hcci_mpc.bench.methods import all_methods, needs_optional
    from hcci_mpc.bench.report import write_report
    from hcci_mpc.bench.sweep import plan, run_sweep

    cases = tuple(int(c) for c in _names(args.cases, [str(c) for c in case_numbers()], "--cases"))
    plants = _names(args.plants, plant_names(), "--plants")
    missing = needs_optional([t.strip() for t in args.solvers.split(",")])
    if missing:  # a method of an optional library missing here: what it needs and how to add it, as bench says
        raise A.UsageError(f"--solvers: {missing}")
    methods = _names(args.solvers, all_methods(), "--solvers")
    disturbances = _names(args.disturbance, list(DISTURBANCE_MODELS), "--disturbance")
    workers = 2 if args.workers is None else args.workers
    if args.scheduler is None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            if workers:
                raise A.UsageError("--workers needs Dask: pip install -e '.[sweep]' (or --workers 0)") from None
    tasks = plan(args.seeds, cases, plants, methods, disturbances, args.cycles)
    t0 = time.perf_counter()
    show = None if args.quiet else (lambda i, n: print(f"\rsweep: {i}/{n} closed loops", end="", file=sys.stderr))
    summary = run_sweep(args.out, tasks, workers=workers, scheduler=args.scheduler, progress=show)
    if not args.quiet:
        print(file=sys.stderr)
    report = write_report(args.out)
    print(
        f"{len(summary['rows'])} closed loops in {args.out / 'summary.json'}; report {report}; wall time {time.perf_counter() - t0:.1f} s"
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from hcci_mpc.bench.report import write_report

    print(f"report: {write_report(args.dir)}")
    return 0


COMMANDS = {
    "bench": cmd_bench,
    "report": cmd_report,
    "sweep": cmd_sweep,
    "identify": cmd_identify,
    "engine": cmd_engine,
    "closed-loop": cmd_closed_loop,
    "qp-export": cmd_qp_export,
    "export-c": cmd_export_c,
    "pil": ecu_cmds.cmd_pil,
    "solvers": cmd_solvers,
}


def check_environment() -> None:
    """Every environment variable the project reads, checked before any command does anything (each is checked again
    where it is read): a bad value is one line naming the variable and its allowed values."""
    from hcci_mpc import codegen

    codegen.compile_timeout_s()  # HCCI_MPC_COMPILE_TIMEOUT
    codegen.cache_dir()  # HCCI_MPC_CACHE
    if os.environ.get("HCCI_MPC_SLOWDOWN"):
        from hcci_mpc.bench.slowdown import environment_factors

        environment_factors()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hcci-mpc`` console script."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse has printed the usage line and the error naming the flag
        return int(exc.code or 0)
    try:
        check_environment()
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        if args.debug:
            raise
        resume = "; rerun the same command to resume" if args.command == "bench" else ""
        print(f"hcci-mpc {args.command}: interrupted; what was finished is saved{resume}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of our output went away (e.g. `| head`): stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except (HcciMpcError, OSError) as exc:
        if args.debug:
            raise
        print(f"hcci-mpc {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2


def one_line(exc: BaseException) -> str:
    """An error as one line: a copy's collected file errors (``shutil.Error``: a list of (source, target, why)) as
    its first and their count; any other message with its line breaks folded."""
    import shutil

    errors = exc.args[0] if isinstance(exc, shutil.Error) and exc.args and isinstance(exc.args[0], list) else None
    if errors and all(isinstance(e, tuple) and len(e) == 3 for e in errors):
        src, dst, why = errors[0]
        more = f" (and {len(errors) - 1} more file(s))" if len(errors) > 1 else ""
        return f"cannot copy {src} to {dst}: {' '.join(str(why).split())}{more}"
    return " ".join(str(exc).split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
