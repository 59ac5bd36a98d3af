"""The ``bsf-robust`` command line (SPEC section 5): a thin shell over the stages.

Each command's options are generated from its settings dataclass (:mod:`bsf_robust.workflow.stages`,
:mod:`bsf_robust.core.settings`); the input files (``--data``, ``--params``, ``--posterior``, ...)
are defined once in :data:`INPUTS`. Exit codes: 0 success, 2 bad input (one line on stderr,
no traceback), 1 numerical failure.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import InputError, NumericalError
from ..core.io import atomic_write_text, read_text
from ..core.progress import Reporter
from ..core.settings import add_options, from_args
from ..decisions.closedloop import ClosedLoopSettings
from ..decisions.design import DesignSettings
from ..inference.priors import CalibrationSettings
from ..model.parameters import ParameterSet, paper_parameters
from ..model.schedule import Schedule
from ..model.simulate import Simulator, Trajectory
from .artefacts import input_hash
from .pipeline import PipelineSettings, run_pipeline
from .report import ReportSettings, RunArtefacts, render
from .stages import (
    CompareSettings,
    EvaluateSettings,
    FitSettings,
    OptimizeSettings,
    ReplanSettings,
    SensitivitySettings,
    SimulateSettings,
    SynthSettings,
)

PROG = "bsf-robust"

#: The input and output options, defined once: (flag, metavar, help).
INPUTS: dict[str, tuple[str, str, str]] = {
    "data": ("--data", "CSV", "census CSV (SPEC section 3)"),
    "params": ("--params", "TOML", "parameter set (default: the paper's Tables I-III)"),
    "posterior": ("--posterior", "PATH", "posterior.nc or its folder (without it, draws from "
                  f"the prior: lognormal, sigma_log {CalibrationSettings().prior_sigma_log:g})"),
    "schedule": ("--schedule", "CSV", "schedule CSV: day,temperature_c,light_h"),
    "census": ("--census", "CSV", "census of the running cage, days 0..d observed (SPEC "
               "section 3; the climate of the last row is ignored)"),
    "world": ("--world", "TOML", "the world to draw from: parameters, cage-to-cage sd, noise "
              "and experiments (data/worlds/reference.toml made the shipped census); "
              "without it the parameter set, no cage effects, the default design"),
    "candidates": ("--candidates", "CSV", "candidate experiments in the census schema (their "
                   "days, climate, feed and N0; observation cells ignored; default: constant "
                   "and two-phase climates from the data's range to above it)"),
    "out": ("--out", "DIR", "output folder (written atomically)"),
}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


@dataclass(frozen=True)
class Command:
    """One subcommand: its settings class, the inputs it reads and what it does."""

    name: str
    help: str
    description: str
    settings: type | None
    inputs: dict[str, bool]  # input name -> required
    handler: Callable[[object, argparse.Namespace, Callable[[str], None]], None]
    epilog: str = ""


def _params(args) -> ParameterSet:
    return ParameterSet.load(args.params) if getattr(args, "params", None) else \
        paper_parameters()


def _provenance(args, *names: str) -> dict[str, str]:
    out = {}
    for name in names:
        value = getattr(args, name, None)
        if isinstance(value, list):
            for k, item in enumerate(value):
                out[f"{name}[{k}]"] = input_hash(Path(item))
                summary = Path(item).with_name("summary.json")
                if summary.exists():
                    out[f"{name}[{k}].summary"] = input_hash(summary)
        else:
            out[name] = input_hash(value)
    return out


def _draws(args, params: ParameterSet, say):
    from ..inference.posterior import ParameterDraws

    if args.posterior:
        return ParameterDraws.load(args.posterior)
    draws = ParameterDraws.from_prior(params, 4000, seed=1)
    say(f"no --posterior given; using {draws.source}")
    return draws


# -- handlers -------------------------------------------------------------------------------


def _simulate(settings: SimulateSettings, args, say) -> None:
    given = {"temperature", "light", "days"} & set(vars(args))
    if args.schedule and given:
        raise InputError("give either --schedule or --temperature/--light/--days, not both")
    if args.schedule:
        schedule = Schedule.load(args.schedule)
        label = Path(args.schedule).stem
    else:
        schedule = Schedule.constant(settings.temperature, settings.light, settings.days)
        label = f"constant {settings.temperature:g} C, {settings.light:g} h"
        if (settings.temperature, settings.light) == (25.0, 16.0):
            label = f"benchmark ({label})"
    cage = settings.cage.cage()
    traj = Simulator(integrator=settings.integrator).simulate(schedule, _params(args), cage)
    if args.plot:
        from .plots import plot_trajectories

        plot_trajectories({label: traj}, args.plot, title=f"{schedule.n_days} days, feed "
                          f"{cage.feed}, N0 = {settings.cage.n0:g}")
    if args.out:
        atomic_write_text(args.out, _csv_text(traj))
        print(f"wrote {args.out} ({schedule.n_days + 1} rows)")
    else:
        print(_readable_table(traj))
    for key, value in traj.summary().items():
        print(f"{key:>30}: {_fmt(value)}")


def _synth(settings: SynthSettings, args, say) -> None:
    from ..model.census import synthesize, synthesize_response

    params = _params(args)
    if settings.response:
        atomic_write_text(args.out, synthesize_response(settings.response, params,
                                                        settings.seed))
        print(f"wrote {args.out}: {settings.response} response curve, seed {settings.seed}")
        return
    if args.world:
        from ..model.census import World

        if any(k.startswith("noise.") for k in vars(args)) or args.params:
            raise InputError("with --world, parameters and noise come from the world file")
        census = World.load(args.world).synthesize(settings.seed)
    else:
        label = f"{args.params}" if args.params else "paper (data/parameters/paper.toml)"
        census = synthesize(params=params, seed=settings.seed, params_label=label,
                            observation=settings.noise)
    census.save(args.out)
    print(f"wrote {args.out}: {len(census)} experiments, seed {settings.seed}")


def _fit(settings: FitSettings, args, say) -> None:
    from ..model.census import CENSUS_COLUMNS, CensusData
    from .stages import run_curve_fit, run_fit

    params = _params(args)
    provenance = _provenance(args, "data", "params")
    if _first_header(args.data) != ",".join(CENSUS_COLUMNS):
        from ..inference.fit import ResponseData

        artefact = run_curve_fit(settings, ResponseData.load(args.data), params, provenance)
        artefact.save(args.out)
        for name, se in artefact.report["standard_errors"].items():
            print(f"{name:>8}: {artefact.report['values'][name]:.6g} +- {se:.2g}")
        print(f"RMSE {artefact.report['rmse']:.4g}; wrote {args.out}/")
        return
    census = CensusData.load(args.data)
    clock = time.perf_counter()
    artefact = run_fit(settings, census, params, provenance, progress=say)
    artefact.save(args.out, time.perf_counter() - clock)
    report = artefact.report
    print(f"{'parameter':>10} {'initial':>11} {'estimate':>11} {'std.err':>10} {'rel.se':>8}")
    for n, p in report["parameters"].items():
        print(f"{n:>10} {p['initial']:>11.5g} {p['estimate']:>11.5g} "
              f"{p['standard_error']:>10.3g} {p['relative_se']:>8.1%}")
    print(f"\n{'experiment':>30} {'RMSE females':>13} {'RMSE males':>11} {'RMSE eggs (mg)':>15}")
    for exp in report["experiments"]:
        print(f"{exp['name']:>30} {exp['rmse_females']:>13.2f} {exp['rmse_males']:>11.2f} "
              f"{exp['rmse_egg_mass_mg']:>15.2f}")
    print(f"\negg noise (log sd) {report['egg_sigma_log']:.3f}, count dispersion "
          f"{report['count_dispersion']:.2f}, {report['runtime_s']:.1f} s; wrote {args.out}/")


def _first_header(path: str) -> str:
    """The first line of a CSV that is not a '#' note (used to tell file kinds apart)."""
    for line in read_text(path).splitlines():
        if not line.lstrip().startswith("#"):
            return ",".join(c.strip() for c in line.strip().split(","))
    return ""


def _calibrate(settings: CalibrationSettings, args, say) -> None:
    from ..model.census import CensusData
    from .stages import run_calibrate

    census = CensusData.load(args.data)
    clock = time.perf_counter()
    artefact = run_calibrate(settings, census, _params(args), _provenance(args, "data", "params"),
                             progressbar=args.progress and say.bars, progress=say)
    artefact.save(args.out, time.perf_counter() - clock)
    summary, diag = artefact.summary, artefact.diagnostics
    print(summary[["mean", "sd", "hdi_3%", "hdi_97%", "ess_bulk", "r_hat"]].to_string(
        float_format=lambda v: f"{v:.4g}"))
    print(f"\n{summary.shape[0]} variables, {settings.chains} x {settings.draws} draws in "
          f"{diag['sampling_seconds']:.0f} s; worst R-hat {diag['max_r_hat']:.3f}, lowest bulk "
          f"ESS {diag['min_ess_bulk']:.0f}, {diag['divergences']} divergences; "
          f"{diag['predictive_coverage_90']:.0%} of observations inside the 90 % predictive "
          f"band; wrote {args.out}/posterior.nc")


def _sensitivity(settings: SensitivitySettings, args, say) -> None:
    from ..inference.posterior import ParameterDraws
    from .stages import run_sensitivity_stage

    draws = ParameterDraws.load(args.posterior) if args.posterior else None
    names = ["params", "posterior"]
    if settings.space not in ("parameters", "climate", "posterior"):
        args.space_file = settings.space
        names.append("space_file")
    clock = time.perf_counter()
    artefact = run_sensitivity_stage(settings, _params(args), draws,
                                     _provenance(args, *names), progress=say)
    artefact.save(args.out, time.perf_counter() - clock)
    key = "ST" if settings.method == "sobol" else "mu_star"
    details = artefact.details
    print(f"egg_mass_mg_final, {settings.method}, {details['space']}:")
    for row in artefact.rows()[:6]:
        print(f"  {row['parameter']:>14}: {key} {float(row[key]):.3f} "
              f"+- {float(row[key + '_conf']):.3f}")
    if details["convergence_max_abs_ST_change_N_to_2N"]:
        worst = max(details["convergence_max_abs_ST_change_N_to_2N"].values())
        print(f"convergence: total-order indices moved by at most {worst:.3f} from N to 2N")
    print(f"{details['simulations']} simulations in {details['seconds']:.1f} s; "
          f"wrote {args.out}/")


def _optimize(settings: OptimizeSettings, args, say) -> None:
    from .stages import run_optimize

    params = _params(args)
    robust = settings.ocp.mode not in ("nominal", None)  # None: cvar given --posterior
    draws = _draws(args, params, say) if robust or args.posterior else None
    clock = time.perf_counter()
    artefact = run_optimize(settings, params, draws,
                            _provenance(args, "params", *(["posterior"] if draws else [])),
                            progress=say)
    artefact.save(args.out, time.perf_counter() - clock)
    s = artefact.summary
    print(f"{s['mode']}: {s['solver_status']}, objective {s['objective']:.6g}, Sum T "
          f"{s['sum_temperature_cd']:.1f} C*d, Sum tau {s['sum_light_h']:.1f} h, egg mass "
          f"{s['egg_mass_mg']:.1f} mg (mean over {s['n_scenarios']} scenario(s)), "
          f"{s['solve_seconds']:.1f} s; wrote {args.out}/")
    if "held_out" in s:
        out = s["held_out"]
        print(f"held out ({out['draws']} new cages): objective {out['objective']:.6g} (95 % CI "
              f"{out['objective_ci'][0]:.6g} .. {out['objective_ci'][1]:.6g}), egg mass "
              f"{out['egg_mass_mg']:.1f} mg (95 % CI {out['egg_mass_mg_ci'][0]:.1f} .. "
              f"{out['egg_mass_mg_ci'][1]:.1f})")
        if "egg_mass_mg_posterior_90" in out:
            print("the posterior's 90 % interval of its mean over new cages: {:.1f} .. {:.1f} "
                  "mg (what the data leave open)".format(*out["egg_mass_mg_posterior_90"]))
    ext = s["extrapolation"]
    if ext["days_outside"]:
        print(f"extrapolation: {ext['days_outside']} day(s) outside the data's "
              f"{ext['data_temperature_range_c'][0]:g}-{ext['data_temperature_range_c'][1]:g} C,"
              f" up to {ext['max_excess_c']:.1f} C beyond")


def _replan(settings: ReplanSettings, args, say) -> None:
    from ..model.census import CensusData
    from .stages import replan

    clock = time.perf_counter()
    census = CensusData.load(args.census)
    artefact = replan(settings, census, Path(args.posterior), _params(args),
                      _provenance(args, "params", "census", "posterior"), progress=say)
    artefact.save(args.out, time.perf_counter() - clock)
    s = artefact.summary
    now, before = s["predicted_egg_mass_mg"], s["prior_predicted_egg_mass_mg"]
    print(f"replanned days {s['replanned_from_day']}..{settings.ocp.n_days - 1} of "
          f"'{s['experiment']}' ({s['update']['method']} update, effective sample size "
          f"{s['update']['effective_sample_size']:.0f}): {s['mode']} {s['solver_status']}; "
          f"predicted egg mass {now['mean']:.1f} mg (p05 {now['p05']:.1f}, p95 "
          f"{now['p95']:.1f}); before the update {before['mean']:.1f} mg; wrote {args.out}/")


def _closed_loop(settings: ClosedLoopSettings, args, say) -> None:
    from ..core.parallel import discard_partial, partial_store
    from ..decisions.closedloop import Truths
    from ..decisions.replan import load_posterior
    from ..model.census import World
    from .stages import closed_loop

    clock = time.perf_counter()
    params = _params(args)
    draws, noise, _ = load_posterior(Path(args.posterior))
    cage = settings.cage.cage()
    truths = (Truths.of_world(World.load(args.world), settings.cages, settings.seed, cage)
              if args.world else
              Truths.of_posterior(draws, params, settings.cages, settings.seed, cage, noise))
    provenance = _provenance(args, "params", "posterior", *(["world"] if args.world else []))
    store = partial_store(Path(args.out)) / settings.unit_key(
        json.dumps(provenance, sort_keys=True))
    artefact = closed_loop(settings, draws, noise, params, truths, provenance, store, say)
    artefact.save(args.out, time.perf_counter() - clock)
    discard_partial(Path(args.out))
    s, eggs = artefact.summary, artefact.summary["final_egg_mass_mg"]
    value = s["value_of_replanning"]
    ci = "" if value["ci"] is None else f" (95 % CI {value['ci'][0]:.4g} .. {value['ci'][1]:.4g})"
    print(f"{s['cages']} cages of {s['truth']}: final egg mass benchmark "
          f"{eggs['benchmark']['mean']:.1f} mg, open loop {eggs['open_loop']['mean']:.1f}, "
          f"replanned {eggs['replanned']['mean']:.1f}; value of replanning "
          f"{value['mean']:.4g}{ci} (paper objective); wrote {args.out}/")


def _design(settings: DesignSettings, args, say) -> None:
    from ..core.parallel import discard_partial, partial_store
    from ..model.census import CensusData
    from .stages import run_design

    clock = time.perf_counter()
    candidates = CensusData.load(args.candidates) if args.candidates else None
    store = partial_store(Path(args.out))
    artefact = run_design(settings, Path(args.posterior), _params(args), candidates,
                          _provenance(args, "params", "posterior",
                                      *(["candidates"] if args.candidates else [])),
                          store, say)
    artefact.save(args.out, time.perf_counter() - clock)
    discard_partial(Path(args.out))
    for row in artefact.summary["candidates"]:
        value = row["evsi_egg_mass_mg"]
        print(f"{row['name']:>28}: EVSI {value['mean']:8.2f} mg per future cage (95 % CI "
              f"{value['ci'][0]:.2f} .. {value['ci'][1]:.2f}); k-hat max "
              f"{row['max_khat']:.2f}, {row['refits']} refits of {row['outcomes']}")
    print(f"recommended: {artefact.summary['recommended'] or 'none'}; wrote {args.out}/")


def _compare(settings: CompareSettings, args, say) -> None:
    from ..core.parallel import discard_partial, partial_store
    from ..model.census import CensusData
    from .stages import run_compare

    clock = time.perf_counter()
    census = CensusData.load(args.data)
    artefact = run_compare(settings, census, _params(args), _provenance(args, "data", "params"),
                           partial_store(Path(args.out)), say)
    artefact.save(args.out, time.perf_counter() - clock)
    discard_partial(Path(args.out))
    s = artefact.summary
    # k>0.7: PSIS-LOO's cells; LOCO k: the largest k-hat of a held-out cage's score (and how
    # many cages were refitted); a row whose ranking score has a k-hat above 0.7 is marked.
    print(f"{'model':>22} {'elpd':>9} {'se':>6} {'diff':>7} {'dse':>6} {'k>0.7':>5} "
          f"{'LOCO k':>6} {'refits':>6} {'90% band':>8}   ({s['method']}; PSIS-LOO's k over "
          f"{s['cells']} cells)")
    for m in s["models"]:
        loco = ("     -      -" if m["loco_khat_max"] is None else
                f"{m['loco_khat_max']:6.2f} {m['loco_refits']:6d}")
        print(f"{m['name']:>22} {m['elpd']:9.1f} {m['se']:6.1f} {m['elpd_diff']:7.1f} "
              f"{m['dse']:6.1f} {m['n_high_k']:5d} {loco} {m['coverage90']:8.0%}"
              + ("" if m["reliable"] else "   unreliable"))
    print(f"{s['verdict']}; wrote {args.out}/")


def _evaluate(settings: EvaluateSettings, args, say) -> None:
    from ..decisions.evaluate import NamedSchedule
    from .stages import run_evaluate

    params = _params(args)
    schedules = [NamedSchedule.load(p) for p in args.schedule]
    draws = _draws(args, params, say)
    clock = time.perf_counter()
    artefact = run_evaluate(settings, schedules, draws, params,
                            _provenance(args, "params", "posterior", "schedule"), progress=say)
    artefact.save(args.out, time.perf_counter() - clock)
    print(f"{'schedule':>12} {'mean':>7} {'sd':>6} {'p05':>7} {'p50':>7} {'p95':>7} "
          f"{'cvar05':>7} {'P(>bench)':>9} {'Sum T':>6} {'Sum tau':>7}")
    for name, s in artefact.stats.items():
        print(f"{name:>12} {s['mean']:>7.1f} {s['sd']:>6.1f} {s['p05']:>7.1f} "
              f"{s['p50']:>7.1f} {s['p95']:>7.1f} {s['cvar05']:>7.1f} "
              f"{s['prob_beats_benchmark']:>9.2f} {s['sum_temperature_cd']:>6.0f} "
              f"{s['sum_light_h']:>7.0f}")
    voi = artefact.value_of_information
    for label in ("vss", "evpi"):
        for key, d in voi[label].items():
            print(f"{label.upper()} {key}: {d['mean']:.4g} (95% CI {d['ci_low']:.4g} .. "
                  f"{d['ci_high']:.4g}, n={d['n']})")
    print(f"{voi['held_out_draws']} held-out draws; wrote {args.out}/")


def _report(settings: ReportSettings, args, say) -> None:
    from .artefacts import Manifest

    run = Path(args.run)
    provenance = {p.parent.name: Manifest.read(p.parent).content
                  for p in sorted(run.glob("*/manifest.json"))}
    artefact = render(RunArtefacts.load(run), provenance, settings)
    artefact.save(args.out)
    print(f"wrote {args.out}/report.html and {args.out}/report.md")


def _all(settings: PipelineSettings, args, say) -> None:
    clock = time.perf_counter()
    outcome = run_pipeline(settings, log=say)
    ran = [k for k, v in outcome.items() if v == "ran"]
    print(f"pipeline done in {time.perf_counter() - clock:.0f} s (ran: {', '.join(ran) or 'none'}"
          f"; reused: {', '.join(k for k in outcome if k not in ran) or 'none'}); report: "
          f"{settings.reports}/report.html")


COMMANDS: tuple[Command, ...] = (
    Command("simulate", "simulate one cage under a daily schedule",
            "Simulate one breeding cage (N0 female and N0 male pupae) under a daily "
            "temperature/light schedule and report live flies, life stages and cumulative egg "
            "mass per day. Without --schedule the climate is constant (default: the paper's "
            "benchmark, 25 C and 16 h light for 14 days).",
            SimulateSettings, {"schedule": False, "params": False}, _simulate,
            "Examples:\n  bsf-robust simulate --temperature 25 --light 16 --days 14\n"
            "  bsf-robust simulate --schedule plan.csv --feed milk --out run.csv --plot run.png"
            "\n\nA schedule CSV has the header day,temperature_c,light_h with days 0..N-1;\n"
            "temperature 15-40 C and light 2-24 h apply from that day to the next."),
    Command("synth", "generate synthetic census experiments from the model",
            "Simulate cage experiments with the model and draw census observations with the "
            "observation model (bsf_robust.model.observation): flies alive on day d are Binomial "
            "survivors of those counted on day d-1, daily egg-mass increments carry lognormal "
            "noise, and a few cells are left blank.",
            SynthSettings, {"world": False, "params": False}, _synth,
            "Example:\n  bsf-robust synth --world data/worlds/reference.toml --seed 20261213 "
            "--out data/synthetic/census.csv"),
    Command("fit", "least-squares parameter identification",
            "Least-squares identification (the paper's lsqcurvefit step) with exact CasADi "
            "Jacobians. A census CSV fits dynamic parameters (default the 12 of Table III) in "
            "log-scaled, bounded variables with multistart; a response-curve CSV "
            "(temperature_c,response or light_h,response) fits a Logan-10 or the light curve.",
            FitSettings, {"data": True, "params": False}, _fit,
            "Examples:\n  bsf-robust fit --data data/synthetic/census.csv --out runs/fit\n"
            "  bsf-robust fit --data data/synthetic/logan_stage_response.csv --curve stage "
            "--out runs/curve"),
    Command("calibrate", "Bayesian calibration (PyMC NUTS) on census data",
            "Bayesian calibration on a census file with PyMC's NUTS: lognormal priors around "
            "the parameter set, the likelihood of bsf_robust.model.observation (Binomial "
            "survivors, lognormal egg increments of estimated scale), gradients by CasADi's "
            "exact adjoint "
            "compiled to C. Writes posterior.nc (ArviZ InferenceData with experiment/day "
            "dims), summary.csv, diagnostics.json and figures; warns where R-hat > 1.01, bulk "
            "ESS < 400 or NUTS diverged.",
            CalibrationSettings, {"data": True, "params": False}, _calibrate,
            "Example:\n  bsf-robust calibrate --data data/synthetic/census.csv --out "
            "runs/posterior\n  (4 chains x 1000 draws on 2 cores: a few minutes)"),
    Command("sensitivity", "global sensitivity analysis (SALib Sobol or Morris)",
            "Global sensitivity of final egg mass (egg_mass_mg_final), the day egg mass "
            "reaches 90 % of its final value, Sum T, Sum tau and final live females, plus "
            "time-resolved indices of egg mass, to a factor space. All samples run in one "
            "batched simulation.",
            SensitivitySettings, {"posterior": False, "params": False}, _sensitivity,
            "Examples:\n  bsf-robust sensitivity --method sobol --n 1024 --out runs/sobol\n"
            "  bsf-robust sensitivity --space climate --method morris --n 100 --out runs/morris"),
    Command("optimize", "optimise a daily temperature/light schedule (nominal or robust)",
            "Optimise ONE schedule with CasADi + IPOPT. 'nominal' is the paper's OCP for one "
            "parameter set; 'mean', 'cvar' and 'worst' optimise over S posterior draws "
            "(scenarios). Writes schedule.csv, summary.json (with the draws used, so "
            "'evaluate' can hold them out) and schedule.png (cycle.png with --cycle). "
            "Operations: --cycle plans the cycle length, --cage-starts a room of cages "
            "under one climate, --feed auto the feed.",
            OptimizeSettings, {"posterior": False, "params": False}, _optimize,
            "Examples:\n  bsf-robust optimize --mode nominal --out runs/nominal\n"
            "  bsf-robust optimize --mode cvar --alpha 0.1 --posterior runs/posterior "
            "--scenarios 100 --out runs/cvar\n"
            "  bsf-robust optimize --cycle 4:21 --turnaround 1 --mode mean --posterior "
            "runs/posterior --out runs/cycle\n"
            "  bsf-robust optimize --cage-starts 0,4,8 --out runs/room\n"
            "  bsf-robust optimize --feed auto --cost-milk 0.05 --out runs/feeds"),
    Command("replan", "replan the remaining days of a running cage from its census",
            "Update the posterior of earlier cages with the census of one running cage "
            "(days 0..d; its own cage effect): importance reweighting of the posterior draws, "
            "or, when their effective sample size is below --min-ess, the calibration rerun "
            "with this cage. Then re-optimise days d..N-1 (the observed days fixed as "
            "applied, each scenario's state at day d from the updated predictive). Writes "
            "schedule.csv (all N days) and summary.json with replanned_from_day, "
            "predicted_egg_mass_mg and prior_predicted_egg_mass_mg (SPEC section 9).",
            ReplanSettings, {"census": True, "posterior": True, "params": False}, _replan,
            "Example:\n  bsf-robust replan --census running.csv --experiment cage_7 "
            "--posterior runs/posterior --days 14 --mode cvar --out runs/replan"),
    Command("closed-loop", "closed-loop study: virtual cages counted and replanned",
            "K virtual cages drawn from --world (or the posterior's new-cage predictive), "
            "each run day by day under the benchmark climate, the open-loop robust plan and "
            "replanning: every R days the census the cage would produce (the observation "
            "model) updates the posterior and the remaining days are re-optimised. Writes "
            "closed_loop.json (distributions per policy, the value of replanning with a 95 % "
            "CI), cages.csv and closed_loop.png. Cages run serially, on --workers local "
            "processes or on a Dask cluster (--scheduler); finished cages are kept in "
            "<out>.partial/ so an interrupted study resumes.",
            ClosedLoopSettings, {"posterior": True, "world": False, "params": False},
            _closed_loop,
            "Example:\n  bsf-robust closed-loop --posterior runs/posterior --world "
            "data/worlds/reference.toml --cages 20 --replan-every 1 --workers 2 --out "
            "runs/closed-loop"),
    Command("design", "which experiment next: the value of sample information (EVSI)",
            "Rank candidate experiments (one cage each: a climate schedule, feed and N0) by "
            "the expected value of sample information for the plan: outcomes of each drawn "
            "from the posterior predictive of a new cage, the posterior given each by "
            "Pareto-smoothed importance weights (a Laplace refit where k-hat says they "
            "cannot be trusted), the plan re-optimised and valued against the current one "
            "on cages it was not fitted to. Writes design.json (EVSI with 95 % CIs, "
            "information gain, cost and net value per candidate; recommended), design.csv "
            "(the recommended experiment as the census sheet a lab fills in) and design.png "
            "(SPEC section 10). Units run on every core by default, on --workers or on "
            "--scheduler; finished "
            "ones wait in <out>.partial/ so an interrupted study resumes.",
            DesignSettings, {"posterior": True, "candidates": False, "params": False},
            _design,
            "Example:\n  bsf-robust design --posterior runs/posterior --outcomes 32 "
            "--out runs/design\n  then run design.csv's cage, append it to the "
            "census, calibrate and optimize"),
    Command("compare", "model criticism: which observation model the census supports",
            "Calibrate model variants on one census (binomial or beta-binomial deaths, with "
            "or without cage effects) and rank them by the expected log predictive density "
            "of data they were not fitted to: PSIS-LOO over census cells, and "
            "leave-one-cage-out (the honest score for the next cage), warm from each "
            "model's posterior, refitting only the cages whose k-hat says its draws cannot "
            "stand in. A verdict resting on a k-hat above 0.7 is never clear. Writes "
            "compare.json (per model: elpd, se, elpd_diff, dse, Pareto k, LOCO k-hat, the "
            "90 % band's coverage; best; method), compare.png (az.plot_compare) and each "
            "model's posterior folder under models/ (SPEC section 11). Refits run serially, "
            "on --workers or on --scheduler; finished ones wait in <out>.partial/.",
            CompareSettings, {"data": True, "params": False}, _compare,
            "Example:\n  bsf-robust compare --data data/synthetic/census.csv --out "
            "runs/compare\n  (4 default calibrations, about 25 minutes on 2 cores, then "
            "leave-one-cage-out, about 6 more; benchmarks/compare_loco.json)"),
    Command("evaluate", "compare schedules out of sample on held-out posterior draws",
            "Simulate the benchmark and each --schedule on posterior draws NOT used by any of "
            "the optimisations (read from the summary.json beside each schedule.csv): mean, "
            "sd, p05, p50, p95, cvar05, P(beats benchmark), the value of the stochastic "
            "solution and the expected value of perfect information with 95 % CIs.",
            EvaluateSettings, {"schedule": True, "posterior": False, "params": False},
            _evaluate,
            "Example:\n  bsf-robust evaluate --schedule runs/nominal/schedule.csv --schedule "
            "runs/mean/schedule.csv --posterior runs/posterior --out runs/eval"),
    Command("report", "write the HTML + Markdown report of a pipeline run",
            "Build report.html (self-contained, figures embedded) and report.md (figures in "
            "figures/) from the artefacts of a run folder made by 'bsf-robust all'.",
            ReportSettings, {}, _report),
    Command("all", "the whole pipeline, then the report",
            "Data check (quick least-squares fit) -> Bayesian calibration -> sensitivity -> "
            "nominal, mean and CVaR optimisation -> out-of-sample evaluation -> report. Steps "
            "whose settings, inputs and code are unchanged and whose artefacts match their "
            "recorded hashes are reused; a corrupt or stale artefact is rebuilt.",
            PipelineSettings, {}, _all),
)


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Plan black soldier fly egg production under "
                     "uncertainty, with the adult life-cycle model of Kobelski et al. (daily "
                     "temperature and light schedules).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="COMMAND")
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.description,
                           epilog=cmd.epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
        files = p.add_argument_group("input and output")
        for name, required in cmd.inputs.items():
            flag, metavar, text = INPUTS[name]
            kwargs = {"action": "append"} if name == "schedule" and required else {}
            files.add_argument(flag, metavar=metavar, help=text, required=required, **kwargs)
        if cmd.name in ("simulate", "synth"):
            files.add_argument("--out", metavar="CSV", required=cmd.name == "synth",
                               help="CSV to write" + (" (otherwise a readable table is printed)"
                                                      if cmd.name == "simulate" else ""))
        elif cmd.name == "report":
            files.add_argument("--run", default="runs/all", metavar="DIR",
                               help="run folder (default runs/all)")
            files.add_argument("--out", default="reports", metavar="DIR",
                               help="report folder (default reports)")
        elif cmd.name != "all":
            flag, metavar, text = INPUTS["out"]
            files.add_argument(flag, metavar=metavar, help=text, required=True)
        if cmd.name == "simulate":
            files.add_argument("--plot", metavar="PNG", help="also plot the trajectories")
        if cmd.name == "calibrate":
            p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                           help="show the sampler's progress bar")
        p.add_argument("--quiet", action="store_true", help="no progress messages or bars "
                       "(bars are drawn only on a terminal)")
        if cmd.settings is not None:
            add_options(p, cmd.settings)
        p.set_defaults(command=cmd)
    return parser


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
    cmd: Command = args.command

    # Messages as lines, and rich bars for long loops on a terminal (none when piped).
    say = Reporter(prefix=f"{cmd.name}: ", quiet=args.quiet)

    try:
        settings = from_args(cmd.settings, args) if cmd.settings is not None else None
        cmd.handler(settings, args, say)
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
