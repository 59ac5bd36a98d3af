"""The ``bsf-robust`` command line (SPEC section 5).

Exit codes: 0 success, 2 bad input (one line on stderr, no traceback), 1 numerical failure.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from .control import MODES
from .errors import InputError, NumericalError
from .io import atomic_outputs, atomic_write_text
from .model import DYNAMIC_PARAMETER_NAMES, LIGHT_BOUNDS_H, LOGAN_CURVES, TEMPERATURE_BOUNDS_C
from .parameters import FEEDS, Cage, ParameterSet, paper_parameters
from .schedule import Schedule
from .simulate import DEFAULT_INTEGRATOR, TABLEAUS, Integrator, Simulator, Trajectory

PROG = "bsf-robust"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Plan black soldier fly egg production under uncertainty, with the adult "
                    "life-cycle model of Kobelski et al. (daily temperature and light schedules).",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="COMMAND")
    sim = sub.add_parser(
        "simulate",
        help="simulate one cage under a daily schedule",
        description="Simulate one breeding cage (N0 female and N0 male pupae) under a daily "
                    "temperature/light schedule and report live flies, life stages and "
                    "cumulative egg mass per day. Without --schedule the climate is constant "
                    "(default: the paper's benchmark, 25 C and 16 h light for 14 days).",
        epilog="Examples:\n"
               "  bsf-robust simulate --temperature 25 --light 16 --days 14\n"
               "  bsf-robust simulate --schedule plan.csv --feed milk --out run.csv "
               "--plot run.png\n\n"
               "A schedule CSV has the header day,temperature_c,light_h with days 0..N-1;\n"
               "temperature 15-40 C and light 2-24 h apply from that day to the next.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    climate = sim.add_argument_group("climate (either a schedule file or a constant climate)")
    climate.add_argument("--schedule", metavar="CSV", help="daily schedule CSV "
                         "(day,temperature_c,light_h)")
    climate.add_argument("--temperature", type=float, metavar="C",
                         help="constant temperature in C, 15-40 (default 25)")
    climate.add_argument("--light", type=float, metavar="H",
                         help="constant light hours per day, 2-24 (default 16)")
    climate.add_argument("--days", type=int, metavar="N", help="number of days (default 14)")
    sim.add_argument("--feed", choices=FEEDS, default="water",
                     help="liquid offered in the cage (default water, as in the benchmark)")
    sim.add_argument("--n0", type=float, default=500.0, metavar="N",
                     help="pupae per sex at set-up (default 500)")
    sim.add_argument("--params", metavar="TOML",
                     help="parameter set (default: the paper's Tables I-III)")
    sim.add_argument("--method", choices=TABLEAUS, default=DEFAULT_INTEGRATOR.method,
                     help="fixed-step Runge-Kutta method (default dp5: Dormand-Prince 5th order)")
    sim.add_argument("--steps-per-day", type=int, default=DEFAULT_INTEGRATOR.steps_per_day,
                     metavar="M", help=f"integrator steps per day (default "
                     f"{DEFAULT_INTEGRATOR.steps_per_day}: error < 1e-5 of each state's range)")
    sim.add_argument("--out", metavar="CSV", help="write the daily states to this CSV "
                     "(otherwise a readable table is printed)")
    sim.add_argument("--plot", metavar="PNG", help="also plot the trajectories to this file")
    sim.set_defaults(handler=_cmd_simulate)

    synth = sub.add_parser(
        "synth",
        help="generate synthetic census experiments from the model",
        description="Simulate cage experiments with the model and draw census observations: "
                    "flies alive on day d are Binomial survivors of those counted on day d-1 "
                    "(with the model's survival ratio), daily egg-mass increments carry "
                    "lognormal noise, and a few cells are left blank. The default design is "
                    "the shipped set: 8 experiments, 20-32 C, 4-16 h light, all four feeds, "
                    "one climate change mid-run.",
        epilog="Example:\n  bsf-robust synth --out data/synthetic/census.csv --seed 20261212",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    synth.add_argument("--out", required=True, metavar="CSV", help="census CSV to write")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument("--params", metavar="TOML", help="parameter set to simulate "
                       "(default: the paper's)")
    synth.add_argument("--egg-sigma", type=float, default=0.1, metavar="S",
                       help="log-scale noise of daily egg increments (default 0.1)")
    synth.add_argument("--missing", type=float, default=0.03, metavar="F",
                       help="fraction of observation cells left blank (default 0.03)")
    synth.add_argument("--response", choices=(*LOGAN_CURVES, "light"),
                       help="instead of census data, write response-curve data of this "
                            "curve (temperature_c,response or light_h,response)")
    synth.set_defaults(handler=_cmd_synth)

    fit = sub.add_parser(
        "fit",
        help="least-squares parameter identification",
        description="Least-squares identification (the paper's lsqcurvefit step) with exact "
                    "CasADi Jacobians. A census CSV fits dynamic parameters (default the 12 "
                    "of Table III) in log-scaled, bounded variables with multistart; a "
                    "response-curve CSV (temperature_c,response or light_h,response) fits a "
                    "Logan-10 or the light curve. Writes estimates, a JSON report, the fitted "
                    "parameter TOML and plots to --out.",
        epilog="Examples:\n"
               "  bsf-robust fit --data data/synthetic/census.csv --out runs/fit\n"
               "  bsf-robust fit --data data/synthetic/census.csv --out runs/fit "
               "--parameters k1,k3,k_ovi\n"
               "  bsf-robust fit --data data/synthetic/logan_stage_response.csv --curve stage "
               "--out runs/curve",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fit.add_argument("--data", required=True, metavar="CSV",
                     help="census CSV, or response-curve CSV")
    fit.add_argument("--out", required=True, metavar="DIR", help="output folder")
    fit.add_argument("--params", metavar="TOML", help="initial/fixed parameter set "
                     "(default: the paper's)")
    fit.add_argument("--parameters", metavar="NAMES", default=",".join(DYNAMIC_PARAMETER_NAMES),
                     help="comma-separated dynamic parameters to fit (default: all 12)")
    fit.add_argument("--starts", type=int, default=4, metavar="N",
                     help="multistart: number of starting points (default 4)")
    fit.add_argument("--seed", type=int, default=0, help="seed of the multistart points")
    fit.add_argument("--curve", choices=LOGAN_CURVES, help="which Logan-10 curve "
                     "temperature response data describe (needed for temperature_c data)")
    fit.set_defaults(handler=_cmd_fit)

    cal = sub.add_parser(
        "calibrate",
        help="Bayesian calibration (PyMC NUTS) on census data",
        description="Bayesian calibration of the 12 dynamic parameters (Table III) on a census "
                    "file with PyMC's NUTS. Priors are lognormal around the paper's values "
                    "(sigma_log 0.3); the likelihood runs the model for every experiment: "
                    "flies alive on day d are Binomial survivors of the previous count with "
                    "the model's survival ratio, daily egg-mass increments have lognormal noise "
                    "of estimated scale. Gradients are CasADi's exact adjoint, compiled to C. "
                    "Writes posterior.nc (ArviZ InferenceData), summary.csv, diagnostics.json "
                    "and figures; warns where R-hat > 1.01, bulk ESS < 400 or NUTS diverged.",
        epilog="Example:\n  bsf-robust calibrate --data data/synthetic/census.csv "
               "--out runs/posterior\n  (4 chains x 1000 draws on 2 cores: a few minutes)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cal.add_argument("--data", required=True, metavar="CSV", help="census CSV")
    cal.add_argument("--out", required=True, metavar="DIR", help="output folder")
    cal.add_argument("--draws", type=int, default=1000, help="draws per chain (default 1000)")
    cal.add_argument("--tune", type=int, default=1000, help="tuning steps per chain "
                     "(default 1000)")
    cal.add_argument("--chains", type=int, default=4, help="chains (default 4)")
    cal.add_argument("--cores", type=int, default=2, help="parallel chains (default 2)")
    cal.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    cal.add_argument("--params", metavar="TOML", help="prior centres and fixed parameters "
                     "(default: the paper's)")
    cal.add_argument("--prior-sigma", type=float, default=0.3, metavar="S",
                     help="lognormal prior sigma_log of each parameter (default 0.3)")
    cal.add_argument("--curves", action="store_true", help="also calibrate Logan alpha/p of "
                     "the three curves and light a1/a2 (with the positivity guard)")
    cal.add_argument("--target-accept", type=float, default=0.9, metavar="A",
                     help="NUTS target acceptance (default 0.9)")
    cal.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    cal.set_defaults(handler=_cmd_calibrate)

    opt = sub.add_parser(
        "optimize",
        help="optimise a daily temperature/light schedule (nominal or robust)",
        description="Optimise ONE 14-day schedule with CasADi + IPOPT. 'nominal' is the "
                    "paper's OCP for one parameter set; 'mean', 'cvar' and 'worst' optimise "
                    "over S posterior draws (scenarios), minimising the expected egg-related "
                    "loss, its CVaR at level alpha (the mean of the worst alpha share) or the "
                    "worst case. Writes schedule.csv and summary.json (with the draws used, "
                    "so 'evaluate' can hold them out) and schedule.png.",
        epilog="Examples:\n"
               "  bsf-robust optimize --mode nominal --out runs/nominal\n"
               "  bsf-robust optimize --mode cvar --alpha 0.1 --posterior runs/posterior "
               "--scenarios 100 --out runs/cvar",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    opt.add_argument("--mode", choices=MODES, default="nominal")
    opt.add_argument("--posterior", metavar="PATH", help="posterior.nc or its folder "
                     "(without it, robust modes draw scenarios from the prior)")
    opt.add_argument("--scenarios", type=int, default=100, metavar="S",
                     help="posterior draws optimised over (default 100)")
    opt.add_argument("--alpha", type=float, default=0.1, help="CVaR tail share (default 0.1)")
    opt.add_argument("--objective", choices=("paper", "profit"), default="paper",
                     help="paper: the weighted egg/effort objective; profit: egg value minus "
                          "energy cost (defaults of control.Economics, listed in the README)")
    opt.add_argument("--days", type=int, default=14, help="horizon in days (default 14)")
    opt.add_argument("--feed", choices=FEEDS, default="water")
    opt.add_argument("--n0", type=float, default=500.0, help="pupae per sex (default 500)")
    opt.add_argument("--params", metavar="TOML", help="parameter set (default: the paper's)")
    opt.add_argument("--seed", type=int, default=0, help="seed for choosing the scenarios")
    opt.add_argument("--transcription", choices=("single", "multiple"), default="single",
                     help="single shooting (default, faster) or multiple shooting")
    opt.add_argument("--out", required=True, metavar="DIR", help="output folder")
    opt.set_defaults(handler=_cmd_optimize)

    ev = sub.add_parser(
        "evaluate",
        help="compare schedules out of sample on held-out posterior draws",
        description="Simulate the benchmark and each --schedule on posterior draws NOT used "
                    "by any of the optimisations (read from the summary.json beside each "
                    "schedule.csv), and report the egg-mass distribution of each: mean, sd, "
                    "p05, p50, p95, cvar05 (mean of the worst 5 %), P(beats benchmark). Also "
                    "the value of the stochastic solution (robust vs nominal) and the "
                    "expected value of perfect information, with 95 % confidence intervals.",
        epilog="Example:\n  bsf-robust evaluate --schedule runs/nominal/schedule.csv "
               "--schedule runs/mean/schedule.csv --posterior runs/posterior --out runs/eval",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ev.add_argument("--schedule", action="append", required=True, metavar="CSV",
                    help="schedule CSV (repeatable)")
    ev.add_argument("--posterior", metavar="PATH", help="posterior.nc or its folder "
                    "(without it: draws from the prior)")
    ev.add_argument("--draws", type=int, metavar="N", help="use N held-out draws (default all)")
    ev.add_argument("--evpi-draws", type=int, default=20, metavar="K",
                    help="draws for the EVPI estimate, one OCP each (default 20; 0 skips)")
    ev.add_argument("--feed", choices=FEEDS, default="water")
    ev.add_argument("--n0", type=float, default=500.0)
    ev.add_argument("--params", metavar="TOML")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--out", required=True, metavar="DIR")
    ev.set_defaults(handler=_cmd_evaluate)

    sens = sub.add_parser(
        "sensitivity",
        help="global sensitivity analysis (SALib Sobol or Morris)",
        description="Global sensitivity of final egg mass (egg_mass_mg_final), the day egg "
                    "mass reaches 90 % of its final value, Sum T, Sum tau and final live "
                    "females, plus time-resolved indices of egg mass, to a factor space: "
                    "'parameters' (default: the 12 dynamic parameters uniform on +-30 %), "
                    "'posterior' (between posterior 5 and 95 % quantiles; needs "
                    "--posterior), 'climate' (constant T, light, feed) or a TOML file. All "
                    "samples run in one batched simulation. Sobol also reruns at 2N and "
                    "reports how much the total-order indices moved.",
        epilog="Examples:\n  bsf-robust sensitivity --method sobol --n 1024 --out runs/sobol\n"
               "  bsf-robust sensitivity --space climate --method morris --n 100 "
               "--out runs/morris",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sens.add_argument("--method", choices=("sobol", "morris"), default="sobol")
    sens.add_argument("--n", type=int, default=1024, help="base sample size (Sobol: a power "
                      "of 2; Morris: trajectories); default 1024")
    sens.add_argument("--space", default="parameters", metavar="SPACE",
                      help="parameters | posterior | climate | a factor-space TOML file")
    sens.add_argument("--posterior", metavar="PATH", help="posterior.nc (for --space posterior)")
    sens.add_argument("--params", metavar="TOML", help="parameter set (default: the paper's)")
    sens.add_argument("--seed", type=int, default=0)
    sens.add_argument("--no-convergence", action="store_true",
                      help="skip the Sobol rerun at 2N")
    sens.add_argument("--out", required=True, metavar="DIR")
    sens.set_defaults(handler=_cmd_sensitivity)

    rep = sub.add_parser(
        "report",
        help="write the HTML + Markdown report of a pipeline run",
        description="Build reports/report.html (self-contained, figures embedded) and "
                    "reports/report.md (figures in reports/figures/) from the artefacts of a "
                    "run folder made by 'bsf-robust all'.")
    rep.add_argument("--run", default="runs/all", metavar="DIR",
                     help="run folder (default runs/all)")
    rep.add_argument("--out", default="reports", metavar="DIR", help="report folder "
                     "(default reports)")
    rep.set_defaults(handler=_cmd_report)

    every = sub.add_parser(
        "all",
        help="the whole pipeline, then the report",
        description="Data check (quick least-squares fit) -> Bayesian calibration -> "
                    "sensitivity -> nominal, mean and CVaR optimisation -> out-of-sample "
                    "evaluation -> report. Steps whose inputs and settings are unchanged and "
                    "whose artefacts match their recorded hashes are reused; a corrupt or "
                    "stale artefact is rebuilt. --quick uses small settings (minutes).")
    every.add_argument("--quick", action="store_true", help="small sample sizes")
    every.add_argument("--out", default="runs/all", metavar="DIR",
                       help="run folder (default runs/all)")
    every.add_argument("--reports", default="reports", metavar="DIR",
                       help="report folder (default reports)")
    every.add_argument("--data", default="data/synthetic/census.csv", metavar="CSV",
                       help="census data (default the shipped synthetic set)")
    every.add_argument("--seed", type=int, default=0)
    every.set_defaults(handler=_cmd_all)
    return parser


def _cmd_report(args: argparse.Namespace) -> None:
    from .report import write_report

    html_path, md_path = write_report(args.run, args.out)
    print(f"wrote {html_path} and {md_path}")


def _cmd_all(args: argparse.Namespace) -> None:
    import time

    from .pipeline import run_pipeline

    clock = time.perf_counter()
    outcome = run_pipeline(Path(args.out), Path(args.data), Path(args.reports), args.quick,
                           args.seed)
    ran = [k for k, v in outcome.items() if v == "ran"]
    print(f"pipeline done in {time.perf_counter() - clock:.0f} s (ran: {', '.join(ran) or 'none'}"
          f"; reused: {', '.join(k for k in outcome if k not in ran) or 'none'}); report: "
          f"{args.reports}/report.html")


def _cmd_sensitivity(args: argparse.Namespace) -> None:
    import json

    from .report import plot_sensitivity_bars, plot_time_resolved
    from .sensitivity import FactorSpace, run_sensitivity

    if args.n < 2:
        raise InputError(f"--n must be >= 2, got {args.n}")
    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    if args.space == "parameters":
        space = FactorSpace.parameters(params)
    elif args.space == "climate":
        space = FactorSpace.climate()
    elif args.space == "posterior":
        if not args.posterior:
            raise InputError("--space posterior needs --posterior PATH")
        from .posterior import ParameterDraws

        space = FactorSpace.posterior(ParameterDraws.load(args.posterior))
    else:
        space = FactorSpace.load(args.space)
    result = run_sensitivity(space, params, args.method, args.n, args.seed,
                             check_convergence=not args.no_convergence)
    with atomic_outputs(args.out) as out:
        (out / f"{args.method}.csv").write_text(result.to_csv_text())
        (out / "sensitivity.json").write_text(json.dumps({
            "method": args.method, "n": args.n, "space": space.label,
            "factors": dict(zip(space.names, space.bounds, strict=True)),
            "simulations": result.n_simulations, "seconds": result.seconds,
            "convergence_max_abs_ST_change_N_to_2N": result.convergence,
            "time_resolved": {k: v.tolist() for k, v in result.time_resolved.items()}},
            indent=2))
        plot_sensitivity_bars(result, out / f"{args.method}_indices.png")
        plot_time_resolved(result, out / "time_resolved.png")
    key = "ST" if args.method == "sobol" else "mu_star"
    res = result.indices["egg_mass_mg_final"]
    order = np.argsort(-res[key])
    print(f"egg_mass_mg_final, {args.method}, {space.label}:")
    for j in order[:6]:
        print(f"  {space.names[j]:>14}: {key} {res[key][j]:.3f} +- {res[key + '_conf'][j]:.3f}")
    if result.convergence:
        worst = max(result.convergence.values())
        print(f"convergence: total-order indices moved by at most {worst:.3f} from N to 2N")
    print(f"{result.n_simulations} simulations in {result.seconds:.1f} s; wrote {args.out}/")


def _draws(args: argparse.Namespace, params: ParameterSet, n_prior: int):
    from .posterior import ParameterDraws

    if args.posterior:
        return ParameterDraws.load(args.posterior)
    print("note: no --posterior given; using draws from the prior (lognormal, sigma_log 0.3)",
          file=sys.stderr)
    return ParameterDraws.from_prior(params, n_prior, seed=1)


def _cmd_optimize(args: argparse.Namespace) -> None:
    import json

    from .control import Economics, OCPSettings, optimize
    from .report import plot_trajectories

    if args.n0 <= 0 or args.scenarios < 1 or args.days < 1:
        raise InputError("--n0, --scenarios and --days must be positive")
    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    cage = Cage(feed=args.feed, n_female_0=args.n0, n_male_0=args.n0)
    settings = OCPSettings(n_days=args.days, mode=args.mode, alpha=args.alpha,
                           objective=args.objective, transcription=args.transcription)
    if args.mode == "nominal":
        theta, used, source = params.theta(cage)[None, :], None, "parameter set"
    else:
        draws = _draws(args, params, 4000)
        valid = np.flatnonzero(draws.valid(params))
        if args.scenarios > valid.size:
            raise InputError(f"--scenarios {args.scenarios} exceeds the {valid.size} usable "
                             "draws")
        used = np.sort(np.random.default_rng(args.seed).choice(valid, args.scenarios,
                                                               replace=False))
        theta, source = draws.theta(params, cage, used), draws.source
        used = used.tolist()
    result = optimize(theta, settings,
                      progress=lambda msg: print(f"optimize: {msg}", file=sys.stderr))
    summary = result.summary(used, source) | {
        "economics_report": Economics().report(result.schedule, float(np.mean(
            result.egg_mass_mg))), "feed": args.feed, "n0": args.n0}
    with atomic_outputs(args.out) as out:
        result.schedule.save(out / "schedule.csv")
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        sim = Simulator()
        plot_trajectories({"benchmark": sim.simulate(Schedule.benchmark(args.days), params, cage),
                           args.mode: sim.simulate(result.schedule, params, cage)},
                          out / "schedule.png",
                          title=f"{args.mode} schedule vs benchmark (simulated with the "
                                "parameter set)")
    print(f"{args.mode}: {result.status}, objective {result.objective:.6g}, "
          f"Sum T {result.schedule.sum_temperature_cd:.1f} C*d, Sum tau "
          f"{result.schedule.sum_light_h:.1f} h, egg mass {np.mean(result.egg_mass_mg):.1f} mg "
          f"(mean over {result.egg_mass_mg.size} scenario(s)), {result.solve_seconds:.1f} s; "
          f"wrote {args.out}/")


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from .evaluate import NamedSchedule, evaluate
    from .report import plot_egg_distributions, plot_fan, plot_schedules

    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    cage = Cage(feed=args.feed, n_female_0=args.n0, n_male_0=args.n0)
    schedules = [NamedSchedule.load(p) for p in args.schedule]
    draws = _draws(args, params, 4000)
    if args.draws is not None and args.draws < 2:
        raise InputError("--draws must be >= 2")
    result = evaluate(schedules, draws, params, cage, args.draws, args.seed, args.evpi_draws,
                      progress=lambda msg: print(f"evaluate: {msg}", file=sys.stderr))
    with atomic_outputs(args.out) as out:
        (out / "evaluation.json").write_text(result.to_json())
        (out / "value_of_information.json").write_text(
            result.value_of_information_json(draws.source))
        plot_egg_distributions(result, out / "egg_mass_distributions.png")
        plot_fan(result, out / "egg_mass_fan.png")
        plot_schedules(result.schedules, out / "schedules.png")
    print(f"{'schedule':>12} {'mean':>7} {'sd':>6} {'p05':>7} {'p50':>7} {'p95':>7} "
          f"{'cvar05':>7} {'P(>bench)':>9} {'Sum T':>6} {'Sum tau':>7}")
    for name, s in result.stats.items():
        print(f"{name:>12} {s.mean:>7.1f} {s.sd:>6.1f} {s.p05:>7.1f} {s.p50:>7.1f} "
              f"{s.p95:>7.1f} {s.cvar05:>7.1f} {s.prob_beats_benchmark:>9.2f} "
              f"{s.sum_temperature_cd:>6.0f} {s.sum_light_h:>7.0f}")
    for label, group in (("VSS", result.vss), ("EVPI", result.evpi)):
        for key, d in group.items():
            print(f"{label} {key}: {d.mean:.4g} (95% CI {d.ci_low:.4g} .. {d.ci_high:.4g}, "
                  f"n={d.n})")
    print(f"{result.held_out.size} held-out draws; wrote {args.out}/")


def _cmd_calibrate(args: argparse.Namespace) -> None:
    import json

    from .data import CensusData

    for flag, value in (("--draws", args.draws), ("--chains", args.chains),
                        ("--cores", args.cores)):
        if value < 1:
            raise InputError(f"{flag} must be >= 1, got {value}")
    if args.tune < 0 or not 0 < args.target_accept < 1 or args.prior_sigma <= 0:
        raise InputError("--tune must be >= 0, --target-accept in (0, 1), --prior-sigma > 0")
    census = CensusData.load(args.data)
    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    print(f"calibrate: {len(census)} experiments from {args.data}; building the model "
          "(compiles C once per machine)...", file=sys.stderr)
    from .calibrate import CalibrationSettings, calibrate, predictive_bands
    from .posterior import ParameterDraws
    from .report import (
        most_correlated,
        plot_pair,
        plot_predictive_bands,
        plot_prior_posterior,
        plot_rank,
    )

    settings = CalibrationSettings(prior_sigma_log=args.prior_sigma, curves=args.curves,
                                   draws=args.draws, tune=args.tune, chains=args.chains,
                                   cores=args.cores, seed=args.seed,
                                   target_accept=args.target_accept)
    idata, diag, summary, cal = calibrate(census, settings, params,
                                          progressbar=not args.no_progress)
    names = settings.parameter_names()
    draws = ParameterDraws.from_idata(idata, args.data, names)
    with atomic_outputs(args.out) as out:
        idata.to_netcdf(str(out / "posterior.nc"), engine="h5netcdf")
        summary.to_csv(out / "summary.csv")
        (out / "diagnostics.json").write_text(json.dumps(
            diag.to_dict() | {"settings": settings.__dict__ | {"names": list(names)},
                              "data": args.data}, indent=2, default=str))
        plot_rank(idata, names, out / "trace_rank.png")
        plot_pair(idata, most_correlated(draws.values, names), out / "pair.png")
        plot_predictive_bands(census, predictive_bands(cal, draws, seed=args.seed),
                              out / "posterior_predictive.png")
        plot_prior_posterior(draws.values, names, [cal.nominal(n) for n in names],
                             settings.prior_sigma_log, out / "prior_posterior.png")
    print(summary[["mean", "sd", "hdi_3%", "hdi_97%", "ess_bulk", "r_hat"]].to_string(
        float_format=lambda v: f"{v:.4g}"))
    print(f"\n{len(draws)} draws in {diag.sampling_seconds:.0f} s; worst R-hat "
          f"{diag.max_r_hat:.3f}, lowest bulk ESS {diag.min_ess_bulk:.0f}, "
          f"{diag.divergences} divergences; wrote {args.out}/posterior.nc")


def _cmd_synth(args: argparse.Namespace) -> None:
    from .data import ObservationModel, synthesize, synthesize_response

    if args.egg_sigma < 0 or not 0 <= args.missing < 1:
        raise InputError("--egg-sigma must be >= 0 and --missing in [0, 1)")
    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    if args.response:
        atomic_write_text(args.out, synthesize_response(args.response, params, args.seed))
        print(f"wrote {args.out}: {args.response} response curve, seed {args.seed}")
        return
    label = f"{args.params}" if args.params else "paper (data/parameters/paper.toml)"
    census = synthesize(params=params, seed=args.seed, params_label=label,
                        observation=ObservationModel(args.egg_sigma, args.missing))
    census.save(args.out)
    print(f"wrote {args.out}: {len(census)} experiments, seed {args.seed}")


def _cmd_fit(args: argparse.Namespace) -> None:
    import json

    from .data import CENSUS_COLUMNS, CensusData
    from .fit import ResponseData, fit_census, fit_light_curve, fit_logan_curve
    from .report import plot_census_fit, plot_curve_fit, plot_fit_residuals

    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    header = _first_header(args.data)
    if header != ",".join(CENSUS_COLUMNS):
        curve_data = ResponseData.load(args.data)
        if curve_data.variable == "temperature_c":
            if args.curve is None:
                raise InputError("temperature response data need --curve energy|stage|egg",
                                 args.data)
            result = fit_logan_curve(curve_data, params.curve(args.curve))
            fitted = replace(params, **{f"logan_{args.curve}": result.curve})
        else:
            result = fit_light_curve(curve_data, params.light)
            fitted = replace(params, light=result.curve)
        with atomic_outputs(args.out) as out:
            (out / "curve_fit.json").write_text(json.dumps(result.to_dict(), indent=2))
            (out / "parameters.toml").write_text(fitted.validate().to_toml())
            plot_curve_fit(result, out / "curve_fit.png")
        for name in result.free:
            print(f"{name:>8}: {getattr(result.curve, name):.6g} "
                  f"+- {result.standard_errors[name]:.2g}")
        print(f"RMSE {result.rmse:.4g}; wrote {args.out}/curve_fit.json, parameters.toml, "
              "curve_fit.png")
        return

    census = CensusData.load(args.data)
    names = [n.strip() for n in args.parameters.split(",") if n.strip()]
    if args.starts < 1:
        raise InputError(f"--starts must be >= 1, got {args.starts}")
    fit = fit_census(census, names, params, starts=args.starts, seed=args.seed,
                     progress=lambda msg: print(f"fit: {msg}", file=sys.stderr))
    report = fit.to_dict() | {"data": args.data, "seed": args.seed, "starts": args.starts}
    with atomic_outputs(args.out) as out:
        (out / "fit_report.json").write_text(json.dumps(report, indent=2))
        rows = ["parameter,initial,estimate,standard_error,relative_se"]
        rows += [f"{n},{i:.6g},{e:.6g},{s:.6g},{s / e:.4g}" for n, i, e, s in
                 zip(fit.names, fit.initial, fit.estimates, fit.standard_errors, strict=True)]
        (out / "estimates.csv").write_text("\n".join(rows) + "\n")
        (out / "parameters.toml").write_text(fit.parameters(params).to_toml())
        plot_census_fit(census, fit.predictions, out / "fit_trajectories.png",
                        title=f"least-squares fit to {Path(args.data).name}")
        plot_fit_residuals(census, fit.predictions, out / "fit_residuals.png")
    print(f"{'parameter':>10} {'initial':>11} {'estimate':>11} {'std.err':>10} {'rel.se':>8}")
    for n, i, e, s in zip(fit.names, fit.initial, fit.estimates, fit.standard_errors,
                          strict=True):
        print(f"{n:>10} {i:>11.5g} {e:>11.5g} {s:>10.3g} {s / e:>8.1%}")
    print(f"\n{'experiment':>30} {'RMSE females':>13} {'RMSE males':>11} {'RMSE eggs (mg)':>15}")
    for exp in fit.experiments:
        print(f"{exp.name:>30} {exp.rmse_females:>13.2f} {exp.rmse_males:>11.2f} "
              f"{exp.rmse_egg_mass_mg:>15.2f}")
    print(f"\negg noise (log sd) {fit.egg_sigma_log:.3f}, count dispersion "
          f"{fit.count_dispersion:.2f}, {fit.runtime_s:.1f} s; wrote {args.out}/")


def _first_header(path: str) -> str:
    """The first line of a CSV that is not a '#' note (used to tell file kinds apart)."""
    try:
        with open(path) as fh:
            for line in fh:
                if not line.lstrip().startswith("#"):
                    return ",".join(c.strip() for c in line.strip().split(","))
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read: {err.__class__.__name__}", path) from None
    return ""


def _cmd_simulate(args: argparse.Namespace) -> None:
    if args.schedule and any(v is not None for v in (args.temperature, args.light, args.days)):
        raise InputError("give either --schedule or --temperature/--light/--days, not both")
    if args.n0 <= 0:
        raise InputError(f"--n0 must be positive, got {args.n0:g}")
    if args.steps_per_day < 1:
        raise InputError(f"--steps-per-day must be >= 1, got {args.steps_per_day}")
    integrator = Integrator(args.method, args.steps_per_day)
    if args.schedule:
        schedule = Schedule.load(args.schedule)
        label = Path(args.schedule).stem
    else:
        temperature_c = 25.0 if args.temperature is None else args.temperature
        light_h = 16.0 if args.light is None else args.light
        days = 14 if args.days is None else args.days
        for flag, value, (lo, hi) in (("--temperature", temperature_c, TEMPERATURE_BOUNDS_C),
                                      ("--light", light_h, LIGHT_BOUNDS_H), ("--days", days,
                                                                             (1, 10_000))):
            if not lo <= value <= hi:
                raise InputError(f"{flag} {value:g} is outside [{lo:g}, {hi:g}]")
        schedule = Schedule.constant(temperature_c, light_h, days)
        label = f"constant {temperature_c:g} C, {light_h:g} h"
        if (temperature_c, light_h) == (25.0, 16.0):
            label = f"benchmark ({label})"
    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    cage = Cage(feed=args.feed, n_female_0=args.n0, n_male_0=args.n0)
    traj = Simulator(integrator=integrator).simulate(schedule, params, cage)

    if args.plot:
        from .report import plot_trajectories

        plot_trajectories({label: traj}, args.plot,
                          title=f"{schedule.n_days} days, feed {cage.feed}, N0 = {args.n0:g}")
    if args.out:
        atomic_write_text(args.out, _csv_text(traj))
        print(f"wrote {args.out} ({schedule.n_days + 1} rows)")
    else:
        print(_readable_table(traj))
    for key, value in traj.summary().items():
        print(f"{key:>30}: {_fmt(value)}")


def _csv_text(traj: Trajectory) -> str:
    header, rows = traj.table()
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([[_fmt(v) for v in row] for row in rows])
    return out.getvalue()


def _readable_table(traj: Trajectory) -> str:
    lines = [f"{'day':>4} {'T (C)':>6} {'light (h)':>9} {'females':>8} {'males':>8} "
             f"{'egg mass (mg)':>14}"]
    for day in traj.days:
        has_climate = day < traj.schedule.n_days
        temp = f"{traj.schedule.temperature_c[day]:.1f}" if has_climate else ""
        light = f"{traj.schedule.light_h[day]:.1f}" if has_climate else ""
        lines.append(f"{day:>4} {temp:>6} {light:>9} {traj.females_alive[day]:>8.1f} "
                     f"{traj.males_alive[day]:>8.1f} {traj.egg_mass_mg[day]:>14.2f}")
    return "\n".join(lines)


def _fmt(value) -> str:
    if value is None:
        return "never"
    if isinstance(value, float):
        return f"{value:.10g}"
    return str(value)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as done:  # --help or a usage error, already printed
        return int(done.code or 0)
    try:
        args.handler(args)
    except InputError as err:
        print(f"{PROG}: error: {err.one_line()}", file=sys.stderr)
        return 2
    except NumericalError as err:
        print(f"{PROG}: numerical failure: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"{PROG}: error: {err.filename or ''}: {err.strerror or err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
