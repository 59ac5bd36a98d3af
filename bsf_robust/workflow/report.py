"""The report of a pipeline run: ``render(artefacts)`` -> HTML (self-contained) and Markdown.

Every number and setting in the text comes from the run's artefacts (their content and their
manifests), so a run on your own census, priors or sample sizes is described as it was run.
The only fixed numbers are the paper's own (Table III), quoted as such.
"""

from __future__ import annotations

import base64
import html
import math
import platform
import re
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path

from ..core.errors import InputError
from ..core.settings import Settings, describe, from_dict, option, to_dict
from ..decisions.control import Economics
from ..decisions.design import DesignSettings, ValueEstimate
from ..inference.priors import CAGE_SD_NAME, LIMB_NAMES, CalibrationSettings
from ..model.parameters import paper_parameters
from ..model.records import assumptions
from ..model.schedule import Schedule
from ..model.simulate import Integrator, Simulator
from .artefacts import Artefact, Manifest
from .plots import plot_schedule_drivers, plot_trajectories, png
from .registry import Stage, StepInputs, stages
from .stages import (
    DesignArtefact,
    EvaluateSettings,
    EvaluationArtefact,
    FitArtefact,
    OptimizeSettings,
    PlanArtefact,
    PosteriorArtefact,
    SeasonStudyArtefact,
    SeasonStudySettings,
    SensitivityArtefact,
    SensitivitySettings,
)

#: Table III of the paper, quoted (not computed): benchmark and optimal control.
PAPER_TABLE_III = {"benchmark": (350, 224, 447.6, "> 10"), "optimal control": (370, 72, 506.5, 6)}


@dataclass(frozen=True)
class ReportSettings(Settings):
    """What the report shows."""

    top_factors: int = option(8, "factors in the sensitivity table", minimum=1)
    plan: str | None = option(None, "the plan the report recommends, by its label (nominal, "
                              "mean, cvar0.1, ...; off: the CVaR plan, optimize's default "
                              "given a posterior)", metavar="LABEL")


@dataclass(frozen=True)
class RunArtefacts:
    """The artefacts of one pipeline run, found by their manifests' stages."""

    folder: str
    data_check: FitArtefact
    posterior: PosteriorArtefact
    sensitivity: SensitivityArtefact
    plans: dict[str, PlanArtefact]  # by mode label: nominal, mean, cvar0.1, ...
    evaluation: EvaluationArtefact
    operations: dict[str, PlanArtefact] = field(default_factory=dict)  # by PlanArtefact.kind
    design: DesignArtefact | None = None
    season: SeasonStudyArtefact | None = None

    @classmethod
    def load(cls, run: str | Path) -> RunArtefacts:
        run = Path(run)
        found: dict[str, list[Path]] = {}
        for manifest in sorted(run.glob("*/manifest.json")):
            found.setdefault(Manifest.read(manifest.parent).stage, []).append(manifest.parent)

        def one(kind: type[Artefact]):
            folders = found.get(kind.STAGE, [])
            if len(folders) != 1:
                raise InputError(f"expected one {kind.STAGE} artefact, found {len(folders)} "
                                 "(run 'bsf-robust all' first)", str(run))
            return kind.load(folders[0])

        every = [PlanArtefact.load(f) for f in found.get("optimize", [])]
        plans = [p for p in every if p.kind == "plan"]
        if not any(p.mode == "nominal" for p in plans):
            raise InputError("no nominal plan among the artefacts", str(run))
        return cls(str(run), one(FitArtefact), one(PosteriorArtefact), one(SensitivityArtefact),
                   {p.label: p for p in sorted(plans, key=lambda p: p.label != "nominal")},
                   one(EvaluationArtefact), {p.kind: p for p in every if p.kind != "plan"},
                   one(DesignArtefact) if DesignArtefact.STAGE in found else None,
                   one(SeasonStudyArtefact) if SeasonStudyArtefact.STAGE in found else None)


@dataclass(frozen=True, eq=False)
class ReportArtefact(Artefact):
    """``report.html`` and ``report.md`` with its figures in ``figures/``."""

    STAGE = "report"
    FILES = (("html_text", "report.html"), ("markdown", "report.md"))
    html_text: str = ""
    markdown: str = ""


@dataclass
class _Doc:
    """Sections of HTML and Markdown built side by side."""

    html: list[str] = field(default_factory=list)
    md: list[str] = field(default_factory=list)
    figures: dict[str, bytes] = field(default_factory=dict)
    nav: list[tuple[str, str]] = field(default_factory=list)

    def section(self, key: str, title: str, text: str) -> None:
        self.nav.append((key, title))
        self.html.append(f"<h2 id='{key}'>{html.escape(title)}</h2><p>{text}</p>")
        plain = html.unescape(re.sub(r"<[^>]+>", "", text)).replace("\n", " ").strip()
        self.md += [f"## {title}", "", re.sub(r" +", " ", plain), ""]

    def paragraph(self, text: str) -> None:
        """Plain text, escaped for HTML, as is in Markdown."""
        self.html.append(f"<p>{html.escape(text)}</p>")
        self.md += [text, ""]

    def bullets(self, items: list[str]) -> None:
        """A bulleted list of plain text."""
        self.html.append("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in items)
                         + "</ul>")
        self.md += [*(f"- {i}" for i in items), ""]

    def table(self, header: list[str], rows: list[list]) -> None:
        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row)
                       + "</tr>" for row in rows)
        self.html.append(f"<table><tr>{head}</tr>{body}</table>")
        self.md += ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
        self.md += ["| " + " | ".join(str(c).replace("|", "/") for c in row) + " |"
                    for row in rows]
        self.md.append("")

    def figure(self, name: str, data: bytes, caption: str) -> None:
        b64 = base64.b64encode(data).decode()
        self.html.append(f"<figure><img src='data:image/png;base64,{b64}' "
                         f"alt='{html.escape(caption)}'><figcaption>{html.escape(caption)}"
                         "</figcaption></figure>")
        self.figures[f"figures/{name}"] = data
        self.md += [f"![{caption}](figures/{name})", "", f"*{caption}*", ""]


def _f(value, digits: int = 1) -> str:
    return "never" if value is None else f"{value:.{digits}f}"


def _n(value, spec: str = ".6g") -> str:
    """A number of a table, "-" where there is none (a failed cycle length or feed)."""
    return "-" if value is None else format(value, spec)


def _ci(low: float, high: float, spec: str = ".4g") -> str:
    """The report's one form of a confidence interval: "low .. high"."""
    return f"{low:{spec}} .. {high:{spec}}"


def _mean_ci(estimate: ValueEstimate, spec: str = ".4g") -> str:
    """A design estimate as "mean (low .. high)"."""
    return f"{estimate.mean:{spec}} ({_ci(*estimate.ci, spec=spec)})"


def render(run: RunArtefacts, provenance: dict[str, str] | None = None,
           settings: ReportSettings = ReportSettings()) -> ReportArtefact:
    """The report of a run, every number and setting from its artefacts: the plan to run
    first, then one section per step (:class:`_Context` holds what several read)."""
    doc, ctx = _Doc(), _Context.of(run)
    # Whether the model follows the record comes before any plan made with it (SPEC
    # section 12): a plan from a model that misses the record's shape is no better than it.
    _fit_section(doc, run)
    _recommendation(doc, run, recommended_label(run, settings.plan))
    _model_section(doc, ctx)
    _data_section(doc, run)
    _calibration_section(doc, run)
    _sensitivity_section(doc, run, settings)
    _reproduction_section(doc, ctx)
    _plans_section(doc, run, ctx)
    _evaluation_section(doc, run)
    _operations(doc, run)
    _design(doc, run)
    _season(doc, run)
    _settings_section(doc, run)
    return _assemble(doc, provenance or {}, settings)


@dataclass(frozen=True)
class _Context:
    """What several sections read: the nominal plan's settings (horizon, integrator, cage),
    the paper's parameters, the benchmark and nominal optimum simulated with them, and the
    plans' economics."""

    plan_settings: OptimizeSettings
    paper: object
    bench: object  # Trajectory of the benchmark under the paper's parameters
    opt: object  # Trajectory of the nominal optimum
    econ: Economics

    @classmethod
    def of(cls, run: RunArtefacts) -> _Context:
        nominal = run.plans["nominal"]
        plan_settings = from_dict(OptimizeSettings, nominal.manifest.settings)
        ocp = plan_settings.ocp
        sim, paper = Simulator(integrator=ocp.integrator), paper_parameters()
        cage = plan_settings.cage.cage()
        return cls(plan_settings, paper,
                   sim.simulate(Schedule.benchmark(ocp.n_days), paper, cage),
                   sim.simulate(nominal.schedule, paper, cage),
                   Economics(**nominal.summary.economics))


#: Readable names of the census's kinds of cell (inference.misfit's order and keys).
_KINDS = {"females_alive": "live females", "males_alive": "live males",
          "egg_mass_mg": "egg mass"}


def _pct(value, spec: str = ".0%") -> str:
    """A share of a table, "-" where there is none (a kind a cage did not record)."""
    return "-" if value is None else format(value, spec)


def _fit_section(doc: _Doc, run: RunArtefacts) -> None:
    """Does the model follow the record? (SPEC section 12, fit honesty): the prior check's
    note from before sampling, the verdict of inference.misfit from diagnostics.json with
    the coverage per kind, the scales a misfit hides in, the cages not followed and the
    figure (runs calibrated before either existed have neither, and no section)."""
    diag = run.posterior.diagnostics
    fit, checked = diag.get("misfit"), diag.get("prior_check")
    if fit is None and not (checked and checked.get("note")):
        return
    if fit is None:
        doc.section("fit", "Does the model follow the record?",
                    f"Prior check: {html.escape(checked['note'])}.")
        return
    t = fit["thresholds"]
    level = f"{fit['level'] * 100:g} %"
    verdict = html.escape(fit["summary"][0].upper() + fit["summary"][1:])
    doc.section("fit", "Does the model follow the record?", f"""
<b>{verdict}.</b> The share of cells inside the {level} posterior predictive band alone is
fooled by a noise scale that absorbs a misfit, so each cage is judged per kind of cell (a
kind is not followed where under {t['cage_coverage_floor']:.0%} of its cells lie inside the
band and one lies more than {t['deviation_limit']:.0%} of the flies set up, or of the cage's
eggs, from the predictive median; at least {t['min_cells']} egg cells or
{t['min_count_cells']} count) and its eggs per phase of
the predicted egg curve (onset: the days before {t['phases']['peak'][0]:.0%} of the
predicted final mass, peak: to {t['phases']['tail'][0]:.0%}, tail: after; a phase is not
followed where the eggs laid in it differ from the model's by more than a factor
{math.exp(t['shape_log_limit']):.2f}, or {t['shape_noise_sds']:g} of the egg noise's sd over
the phase's days where that is more, and lie outside the {level} band of the model's laying
without observation noise on that side), and the noise and cage scales against what the
measurement can have (egg noise log sd at most {t['egg_noise_ceiling']:g}: a scale weighs
eggs to a few per cent; cage_sd and the deaths' dispersion at most
{t['scale_prior_factor']:g}x their prior scale).""")
    if checked and checked.get("note"):
        doc.paragraph(f"Prior check (before sampling): {checked['note']}.")
    cells = {k: sum(c["kinds"][k]["cells"] for c in fit["cages"]) for k in fit["coverage"]}
    doc.table(["kind of cell", "cells", f"inside the {level} predictive band",
               f"inside the {level} model band (no observation noise)"],
              [[_KINDS.get(k, k), cells[k], _pct(v),
                _pct(fit["egg_model_band_coverage"]) if k == "egg_mass_mg" else "-"]
               for k, v in fit["coverage"].items()])
    doc.table(["scale", "posterior median", "ceiling", "verdict"],
              [[s["name"], f"{s['median']:.3g}", f"{s['ceiling']:.3g}",
                "beyond what the measurement can have: misfit absorbed" if s["beyond"] else
                "within"] for s in fit["scales"]])
    missed = [c for c in fit["cages"] if not c["followed"]]
    if missed:
        doc.paragraph(f"The cages the model does not follow ({len(missed)} of "
                      f"{len(fit['cages'])}):")
        doc.bullets([line for c in missed for line in c["lines"]])
    phases = [n for n, _ in sorted(t["phases"].items(), key=lambda kv: kv[1][0])]
    doc.table(["cage", *(_KINDS[k] for k in fit["coverage"]), "eggs in the model band",
               *(f"eggs laid in the {p} / model's" for p in phases), "followed"],
              [[c["experiment"], *(_pct(c["kinds"][k]["coverage"]) for k in fit["coverage"]),
                _pct(c["egg_model_band_coverage"]),
                *(_pct(next((q["ratio"] for q in c["phases"] if q["phase"] == p), None))
                  for p in phases), "yes" if c["followed"] else "no"]
               for c in fit["cages"]])
    figure = run.posterior.figures.get("observed_vs_predicted.png")
    if figure is not None:
        doc.figure("calibrate_observed_vs_predicted.png", figure,
                   "Each observed cell against the posterior predictive median, per kind; "
                   "in colour the cages the model does not follow.")


def _model_section(doc: _Doc, ctx: _Context) -> None:
    """The model, the paper's ambiguities as decided, and the benchmark against the nominal
    optimum."""
    integrator: Integrator = ctx.plan_settings.ocp.integrator
    cage_options = ctx.plan_settings.cage
    doc.section("model", "The model and its assumptions", f"""
The adult black soldier fly life-cycle model of Kobelski et al.: young, active, mating,
fertilised and old flies of both sexes, energy reserves, and temperature (Logan-10), light and
feed effects; 11 states, daily piecewise-constant temperature and light. Decisions where the
paper is ambiguous (SPEC section 2): mating pairs are counted once in each sex; ageing
<code>mu = 1 - E/E0</code> with <code>E0 = N0</code>; stage rates normalised at 25 C; the other
curves as printed. Integration: fixed-step {html.escape(integrator.method)} with
{integrator.steps_per_day} steps per day. Plans are for a cage of N0 =
{cage_options.n0:g} pupae per sex with {html.escape(
        cage_options.feed)}.""")
    doc.figure("benchmark_vs_optimum.png", png(
        plot_trajectories, {"benchmark": ctx.bench, "nominal optimum": ctx.opt},
        title="benchmark vs nominal optimum (paper parameters)"),
        "Benchmark (25 C, 16 h) and the nominal optimum of the paper's OCP, simulated with "
        "the paper's parameters.")



def _data_section(doc: _Doc, run: RunArtefacts) -> None:
    """The census: where it came from (a banner for synthetic data), its climates and feeds,
    and the least-squares data check: whether it converged, the parameters at a bound of
    their box (warnings: the optimum lies outside it), its estimates and the fit per
    experiment."""
    from .stages.fit import status_line

    diag = run.posterior.diagnostics
    const = run.posterior.idata.constant_data
    check = run.data_check.report
    synthetic = any(line.startswith("generator: bsf-robust") for line in diag["provenance"])
    temps, lights = const["temperature_c"].values, const["light_h"].values
    banner = ("<b>Synthetic data</b>: this census was made by the project's own generator "
              f"({html.escape('; '.join(diag['provenance']))}). " if synthetic else "")
    # Fit reports from before the convergence status (issue 38) have no "converged" key.
    status = (f" The {html.escape(status_line(check))}." if "converged" in check else "")
    warnings = "".join(f" <b>Warning</b>: {html.escape(w)}." for w in check.get("warnings", []))
    doc.section("data", "Data used", f"""{banner}Calibration data:
<code>{html.escape(str(diag['data']))}</code>, {len(diag['experiments'])} experiments
({html.escape(', '.join(diag['experiments']))}); temperatures
{float(temps[temps == temps].min()):g}-{float(temps[temps == temps].max()):g} C, light
{float(lights[lights == lights].min()):g}-{float(lights[lights == lights].max()):g} h, feeds
{html.escape(', '.join(sorted(set(map(str, const['feed'].values)))))}. Data check (least
squares of {html.escape(', '.join(check['parameters']))}): egg noise (log sd)
{check['egg_sigma_log']:.3f}, count dispersion
{check['count_dispersion']:.2f} (1 if the Binomial survival model holds).{status}{warnings}""")
    assumed = assumptions(diag["provenance"])
    if assumed:
        doc.paragraph("Assumptions: what the record does not say, supplied when it was "
                      "imported (bsf-robust import) and taken as known by every step:")
        doc.bullets(assumed)
    # A parameter at a bound has no meaningful standard error: the table says which bound.
    doc.table(["parameter", "initial", "estimate", "standard error"],
              [[n, f"{p['initial']:.4g}", f"{p['estimate']:.4g}",
                f"at its {p['at_bound']} bound" if p.get("at_bound") else
                f"{p['standard_error']:.3g} ({p['relative_se']:.0%})"]
               for n, p in check["parameters"].items()])
    doc.table(["experiment", "RMSE females", "RMSE males", "RMSE egg mass (mg)"],
              [[e["name"], _f(e["rmse_females"], 2), _f(e["rmse_males"], 2),
                _f(e["rmse_egg_mass_mg"], 2)] for e in check["experiments"]])



def _calibration_section(doc: _Doc, run: RunArtefacts) -> None:
    """The calibration: model, priors, sampler diagnostics, what the data teach, the prior's
    weight (az.psens), the figures and the plausibility against the literature."""
    post = run.posterior
    diag = post.diagnostics
    cal = CalibrationSettings.of_manifest(post.manifest.settings)
    warnings = diag["warnings"]
    priors = diag.get("priors", {})
    model = ("the curve upper limbs fixed at the parameter set" if cal.fixed_curves else
             "the upper limbs of the egg and energy curves around the parameter set (" +
             "; ".join(f"{n}: " + (f"its positivity bound minus a lognormal margin, "
                                  f"sigma_log {priors[n]['sigma']:g}"
                                  if priors[n]["family"] == "margin" else
                                  f"{priors[n]['family']}, sigma_log {priors[n]['sigma']:g}")
                       for n in LIMB_NAMES if n in priors) + ")")
    cages = (f"a fecundity effect per cage (lognormal multiplier on k_ovi; cage_sd half-normal, "
             f"scale {cal.cage_sd_prior:g})" if cal.cage_effects else "no cage effects (pooled)")
    held = (" (eps_f the laying drain held over k_ovi)" if "eps_f" in diag["parameter_names"]
            and "eps_f" not in cal.parameter_names() else "")
    doc.section("calibrate", "Bayesian calibration", f"""
PyMC NUTS on {html.escape(', '.join(cal.parameter_names()))}{held}: lognormal priors
(sigma_log {cal.prior_sigma_log:g}) on the rate constants around the parameter set but k_ovi,
whose prior spans {cal.fecundity_low_mg:g}-{cal.fecundity_high_mg:g} mg of eggs per female
(99 %), {model}, and {cages}; the likelihood runs the model for every experiment (Binomial
survival from the previous count, lognormal egg increments).
{cal.chains} chains x {cal.draws} draws after {cal.tune} tuning steps, target acceptance
{cal.target_accept:g}: {diag['sampling_seconds']:.0f} s of sampling; worst R-hat
{diag['max_r_hat']:.3f}, lowest bulk ESS {diag['min_ess_bulk']:.0f}, {diag['divergences']}
divergences. {'Warnings: ' + html.escape('; '.join(warnings)) if warnings else
                  'No convergence warnings.'} Posterior predictive check:
{diag['predictive_coverage_90']:.0%} of the observations lie inside the 90 % band of the
predictive with observation noise (the noise-free model band holds
{diag['model_band_coverage_90']:.0%}).""")
    if diag.get("untaught"):  # runs calibrated before it was recorded have none
        doc.paragraph(f"What rests on the prior: {diag['untaught']}.")
    taught = _prior_posterior_rows(post)
    if taught:
        low, high = diag["data_temperature_range_c"]
        doc.paragraph(f"What the data teach (temperatures {low:g}-{high:g} C): a posterior "
                      "sd far below the prior's means the data identify the parameter; near "
                      "1, it stays at its prior and a plan must hedge.")
        doc.table(["parameter", "prior mean", "prior sd", "posterior mean", "posterior sd",
                   "90 % interval", "sd ratio"], taught)
        psens = diag.get("prior_sensitivity", {})
        if psens:
            driven = [n for n, v in psens.items() if v["verdict"] == "prior-driven"]
            conflict = [n for n, v in psens.items()
                        if v["verdict"] == "potential prior-data conflict"]
            doc.paragraph(
                "Which conclusions rest on the prior (power-scaling sensitivity, az.psens: "
                "how far a parameter's posterior moves when the prior or the likelihood is "
                "raised to a power near 1; 0.05 and above counts as sensitive). "
                + (f"<b>Prior-driven</b> (the data do not teach them): "
                   f"{html.escape(', '.join(driven))}. " if driven else
                   "No parameter is prior-driven. ")
                + (f"Sensitive to both (a potential prior-data conflict, or a prior as "
                   f"informative as the data): {html.escape(', '.join(conflict))}."
                   if conflict else ""))
            doc.table(["parameter", "prior sensitivity", "likelihood sensitivity", "verdict"],
                      [[n, f"{v['prior']:.3f}", f"{v['likelihood']:.3f}", v["verdict"]]
                       for n, v in psens.items()])
        doc.figure("calibrate_curve_bands.png", post.figures["curve_bands.png"],
                   "Egg and energy temperature responses under prior and posterior draws "
                   "(5-95 % bands); grey: the temperatures in the data.")
    summary = post.summary
    doc.table(["parameter", "mean", "sd", "hdi 3%", "hdi 97%", "bulk ESS", "R-hat"], [
        [name, *(f"{row[c]:.4g}" for c in ("mean", "sd", "hdi_3%", "hdi_97%")),
         f"{row['ess_bulk']:.0f}", f"{row['r_hat']:.3f}"] for name, row in summary.iterrows()])
    for name, caption in (
            ("posterior_predictive.png", "Posterior predictive (model plus observation "
             "noise): median and 5-95 % band over the census data."),
            ("model_band.png", "Model trajectories under posterior draws, without observation "
             "noise (the mean trajectory band, narrower than what a census records)."),
            ("prior_posterior.png", "Prior (line) against posterior (histogram) of each "
             "parameter."),
            ("trace_rank.png", "Trace and rank plots: flat, overlapping rank bars mean the "
             "chains mix."),
            ("pair.png", "Pair plot of the most correlated parameters.")):
        doc.figure(f"calibrate_{name}", post.figures[name], caption)

    _group_contrasts(doc, post)
    if "plausibility" in diag:  # runs calibrated before it was recorded have none
        _plausibility(doc, diag["plausibility"])


def _group_contrasts(doc: _Doc, post: PosteriorArtefact) -> None:
    """The posterior fecundity ratios between groups of cages (SPEC section 12), where the
    census has groups (none otherwise, nor in runs calibrated before they existed)."""
    contrasts = post.diagnostics.get("group_contrasts")
    if not contrasts:
        return
    doc.paragraph("Groups of cages (the census's group column): each group's cages share a "
                  "fecundity effect above their cage effects. Fecundity of group A over group "
                  "B, other things equal: the posterior median and 90 % interval of the "
                  "ratio; an interval that excludes 1 tells the groups apart.")
    greater = all("probability_greater" in c for c in contrasts)
    doc.table(["group A", "group B", "fecundity A / B: median", "90 % interval",
               *(["P(A lays more)"] if greater else [])],
              [[c["group"], c["versus"], f"{c['ratio_median']:.3g}",
                _ci(c["q05"], c["q95"], ".3g"),
                *([f"{c['probability_greater']:.2f}"] if greater else [])] for c in contrasts])
    figure = post.figures.get("group_contrasts.png")
    if figure is not None:
        doc.figure("calibrate_group_contrasts.png", figure,
                   "Fecundity ratios between groups: posterior median and 90 % interval; "
                   "dashed: no difference.")



def _sensitivity_section(doc: _Doc, run: RunArtefacts, settings: ReportSettings) -> None:
    """The Sobol or Morris ranking of the final egg mass."""
    sens = run.sensitivity
    sens_settings = from_dict(SensitivitySettings, sens.manifest.settings)
    key = "ST" if sens.method == "sobol" else "mu_star"
    space = (f"each of the 12 dynamic parameters uniform on &plusmn;{sens_settings.spread:.0%} "
             "of its value" if sens_settings.space == "parameters" else
             html.escape(sens.details["space"]))
    doc.section("sensitivity", "Sensitivity ranking", f"""
{sens.method.capitalize()} indices of the final egg mass, N = {sens_settings.n}
({sens.details['simulations']} simulations), over {space}, at the benchmark climate (top
{settings.top_factors} by {key}).""")
    if sens.method == "sobol":
        doc.table(["factor", "S1", "+-", "ST", "+-"], [
            [r["parameter"], *(f"{float(r[c]):.3f}" for c in ("S1", "S1_conf", "ST", "ST_conf"))]
            for r in sens.rows()[:settings.top_factors]])
    else:
        doc.table(["factor", "mu*", "+-", "sigma"], [
            [r["parameter"], *(f"{float(r[c]):.3f}" for c in ("mu_star", "mu_star_conf",
                                                                "sigma"))]
            for r in sens.rows()[:settings.top_factors]])
    doc.figure("sensitivity_indices.png", sens.figures[f"{sens.method}_indices.png"],
               "Indices with 95 % confidence intervals per output.")
    doc.figure("sensitivity_time_resolved.png", sens.figures["time_resolved.png"],
               f"{key} of cumulative egg mass on each day.")



def _reproduction_section(doc: _Doc, ctx: _Context) -> None:
    """Table III of the paper against this implementation."""
    ocp, bench, opt = ctx.plan_settings.ocp, ctx.bench, ctx.opt
    nominal_schedule = opt.schedule
    doc.section("reproduction", "Paper reproduction",
                "Table III of the paper (quoted) against this implementation (paper "
                "parameters, the run's integrator).")
    doc.table(["", "Sum T (C*d)", "Sum tau (h)", f"m_e({ocp.n_days} d) (mg)", "day 400 mg"], [
        *[[f"paper: {k}", *v] for k, v in PAPER_TABLE_III.items()],
        ["ours: benchmark", _f(bench.schedule.sum_temperature_cd),
         _f(bench.schedule.sum_light_h), _f(bench.egg_mass_mg_final),
         bench.day_egg_mass_reaches(400)],
        ["ours: nominal optimum", _f(nominal_schedule.sum_temperature_cd),
         _f(nominal_schedule.sum_light_h), _f(opt.egg_mass_mg_final),
         opt.day_egg_mass_reaches(400)]])



def _plans_section(doc: _Doc, run: RunArtefacts, ctx: _Context) -> None:
    """Every plan beside the recommended one: in sample and held out, energy, validation and
    what drives each."""
    ocp, econ, evaluation = ctx.plan_settings.ocp, ctx.econ, run.evaluation
    voi = evaluation.value_of_information
    modes = "; ".join(f"<code>{html.escape(k)}</code>: {_describe_plan(p)}"
                      for k, p in run.plans.items())
    doc.section("plan", "The plans compared", f"""
The recommended plan beside the others: one {ocp.n_days}-day schedule per mode
({modes}). In-sample egg mass is what each plan was optimised on; the held-out columns
simulate every schedule on the same {voi['held_out_draws']} posterior draws that no
optimisation used, so they compare like with
like. Energy and cost with <code>Economics</code>: {econ.ua_w_per_k:g} W/K cage, cooling COP
{econ.cop_cooling:g}, {econ.light_w:g} W light, {econ.price_eur_per_kwh:.2f} EUR/kWh, ambient
{econ.T_amb:g} C.""")
    rows = []
    for label, plan in run.plans.items():
        s, held = plan.summary, evaluation.stats.get(label, {})
        energy = econ.report(plan.schedule, held.get("mean", s.egg_mass_mg))
        rows.append([label, s.solver_status, _f(plan.schedule.sum_temperature_cd),
                     _f(plan.schedule.sum_light_h), _f(s.egg_mass_mg),
                     s.n_scenarios if s.mode != "nominal" else "parameter set",
                     _f(held.get("mean")), _f(held.get("p05")),
                     _f(energy["heating_cooling_kwh"], 2), _f(energy["lighting_kwh"], 2),
                     _f(energy["energy_cost_eur"], 2), _f(s.solve_seconds, 2)])
    doc.table(["schedule", "IPOPT", "Sum T", "Sum tau", "egg mass in sample (mg)",
               "optimised on", "held-out mean (mg)", "held-out p05 (mg)", "heat/cool kWh",
               "light kWh", "energy cost EUR", "solve s"], rows)
    doc.figure("evaluate_schedules.png", evaluation.figures["schedules.png"],
               "Benchmark, nominal and robust schedules.")
    _plan_validation(doc, run)
    _plan_drivers(doc, run, ctx.paper)



def _evaluation_section(doc: _Doc, run: RunArtefacts) -> None:
    """Every schedule on the same held-out draws: distribution, VSS and EVPI, and what the
    gains rest on."""
    evaluation = run.evaluation
    voi = evaluation.value_of_information
    eval_settings = from_dict(EvaluateSettings, evaluation.manifest.settings)
    evpi_n = len(voi.get("evpi_draw_indices", []))
    doc.section("evaluation", "Out of sample: egg mass against the benchmark", f"""
Every schedule simulated on {voi['held_out_draws']} posterior draws not used by any
optimisation (a paired comparison; seed {eval_settings.seed}). VSS: robust minus nominal on
those draws; EVPI: on {evpi_n} of them chosen at random (seeded), the per-draw optimum against
the robust schedule, with 95 % confidence intervals.""")
    doc.table(["schedule", "mean", "sd", "p05", "p50", "p95", "cvar05", "P(beats benchmark)",
               "Sum T", "Sum tau"], [
        [k, *(_f(v[c]) for c in ("mean", "sd", "p05", "p50", "p95", "cvar05")),
         _f(v["prob_beats_benchmark"], 2), _f(v["sum_temperature_cd"], 0),
         _f(v["sum_light_h"], 0)] for k, v in evaluation.stats.items()])
    doc.table(["quantity", "estimate", "95 % CI", "draws"], [
        [f"{label.upper()} {k}", f"{d['mean']:.4g}", _ci(d["ci_low"], d["ci_high"]),
         d["n"]]
        for label in ("vss", "evpi") for k, d in voi[label].items()])
    doc.figure("evaluate_egg_mass_distributions.png",
               evaluation.figures["egg_mass_distributions.png"],
               "Final egg mass on held-out posterior draws.")
    doc.figure("evaluate_egg_mass_fan.png", evaluation.figures["egg_mass_fan.png"],
               "Egg mass over time on held-out draws (median, 25-75 % and 5-95 % bands).")
    _decision_sensitivity(doc, evaluation)



def _settings_section(doc: _Doc, run: RunArtefacts) -> None:
    """Versions, the source hash and every setting of every step."""
    post, sens, evaluation = run.posterior, run.sensitivity, run.evaluation
    versions = {p: version(p) for p in ("bsf-robust", "casadi", "numpy", "scipy", "pymc",
                                        "arviz", "SALib", "matplotlib")}
    doc.section("settings", "Settings and versions", f"""
Python {platform.python_version()}; {html.escape(', '.join(f'{k} {v}' for k, v in
                                                      versions.items()))}; source hash
<code>{post.manifest.source[:12]}</code>. Every setting of every step:""")
    steps = [("data check", run.data_check), ("calibrate", post), ("sensitivity", sens),
             *((f"optimize {k}", p) for k, p in run.plans.items()), ("evaluate", evaluation),
             *((f"optimize {k}", p) for k, p in run.operations.items()),
             *((("design", run.design),) if run.design is not None else ()),
             *((("season simulate", run.season),) if run.season is not None else ())]
    doc.table(["step", "setting", "value", "meaning"], [
        [step, name, value, meaning] for step, artefact in steps
        for name, value, meaning in describe(from_dict(stages()[artefact.manifest.stage].settings,
                                                       artefact.manifest.settings))])


def _prior_posterior_rows(post: PosteriorArtefact) -> list[list[str]]:
    """Prior against posterior of the curve limbs and cage_sd (what the data teach)."""
    import numpy as np

    rows = []
    for name, prior in post.diagnostics.get("priors", {}).items():
        if name not in (*LIMB_NAMES, CAGE_SD_NAME) or name not in post.idata.posterior:
            continue
        values = post.idata.posterior[name].values.reshape(-1)
        lo, hi = np.quantile(values, [0.05, 0.95])
        rows.append([name, f"{prior['mean']:.3g}", f"{prior['sd']:.3g}", f"{values.mean():.3g}",
                     f"{values.std():.3g}", f"{lo:.3g} .. {hi:.3g}",
                     f"{values.std() / prior['sd']:.2f}"])
    return rows


def _plausibility(doc: _Doc, found: dict) -> None:
    """The model's adult-fly figures next to the published ranges (from diagnostics.json)."""
    paper, median = found["parameter set"], found["posterior median"]
    feeds = list(paper["model"])
    water, none = paper["model"]["water"], paper["model"]["none"]
    eggs = paper["published"][0]
    doc.section("plausibility", "Plausibility against the literature", f"""
The model's adult-fly figures at {paper['climate']['temperature_c']:g} C and
{paper['climate']['light_h']:g} h light over a lifetime ({paper['lifetime_days']} days), per
feed, with the parameter set and with the posterior median, next to published figures (eggs
per female: m_e / N_f0; longevity: the mean female lifespan; pre-oviposition: the first day by
which 1 % of the lifetime's eggs are laid). The parameter set lays
{water['eggs_per_female_cycle_mg']:.2f} mg per female with water in a 14-day cycle, where
{html.escape(eggs['source'])} found {eggs['low']:g}-{eggs['high']:g} mg: absolute yields, and the
money of the profit objective and of the daily table, are off by that factor; comparisons
between plans scale with the same fecundity. A census of your own cages recalibrates it
(bsf-robust calibrate). Table II makes a cage without feed ("none") lay more than one with
water ({none['eggs_per_female_mg']:.3f} against {water['eggs_per_female_mg']:.3f} mg per
female): its egg production multiplier k_fed2 is the larger, as printed in the paper.""")
    rows = []
    for pub in paper["published"]:
        key = pub["key"]
        rows.append([f"{pub['label']} ({pub['unit']})",
                     f"{pub['low']:g}-{pub['high']:g} ({pub['conditions']}; {pub['source']})",
                     *(f"{paper['model'][f][key]:.2f}" for f in feeds),
                     f"{median['model']['water'][key]:.2f}"])
    doc.table(["figure", "published", *(f"model, {f}" for f in feeds),
               "posterior median, water"], rows)


def _design(doc: _Doc, run: RunArtefacts) -> None:
    """Which experiment next (SPEC section 10): EVSI per candidate and the recommendation."""
    if run.design is None:
        return
    s = run.design.summary
    settings = from_dict(DesignSettings, run.design.manifest.settings)
    best = s.recommended
    over = (f", and over {s.plan_replications} independent current plans"
            if s.plan_replications > 1 else "")
    doc.section("design", "Which experiment next: the value of sample information", f"""
The plans above hedge where the data do not reach. Each candidate experiment below (one cage
of {settings.cage.n0:g} + {settings.cage.n0:g} flies with {html.escape(settings.cage.feed)},
{settings.days} days) was simulated {settings.outcomes} times from the posterior predictive of
a new cage; each outcome's posterior (importance weights, Pareto-smoothed; a Laplace refit where
k-hat > {settings.max_khat:g} or the effective sample size is below {settings.min_ess:g}
{"" if settings.refit else "(refits off in this run: such outcomes count as untrusted)"})
re-optimised the {html.escape(s.mode)} plan over {settings.scenarios} new cages, valued
against the current plan on other cages. EVSI is the mean gain (the current plan's value less
the re-optimised one's, so positive is better) with its 95 % CI over the outcomes and the
valuation cages they share (a bootstrap of those cages){over} (conditional on
{html.escape(s.intervals_conditional_on)}), in egg mass and in the expected objective (the
paper's loss:
eggs of every day and the climate's effort); the net value counts {settings.future_cages}
future cages' expected gain against what the experiment's cage does not give as a
production cage ({s.production_egg_mass_mg:.1f} mg, objective
{s.production_objective:.4g} under the current plan). Candidates are ranked by that net
value in the objective.
{f"<b>Recommended: {html.escape(best)}</b>: run it (design.csv is its census sheet), append "
 "its census to the data, calibrate and plan again." if best else
 "<b>No candidate's net value lies above 0 with confidence</b>: the data already teach what "
 "the plan needs, the candidates do not reach it, or too few future cages would gain."}""")
    doc.table(["candidate", "hottest (C)", "EVSI mg/cage (95 % CI)",
               "EVSI expected objective (95 % CI)", "info. gain T_let_egg (nats)",
               "cost (mg)", "cost (objective)", "net value (objective, 95 % CI)",
               "max k-hat", "refits (untrusted)", "failed plans"], [
        [r.name, f"{max(r.temperature_c):g}",
         _mean_ci(r.evsi_egg_mass_mg, ".2f"), _mean_ci(r.evsi_mean_objective),
         _n(r.information_gain.get("T_let_egg"), ".3f"), _f(r.cost_egg_mass_mg),
         f"{r.cost_objective:.4g}", _mean_ci(r.net_value_objective),
         _f(r.max_khat, 2), f"{r.refits}/{r.outcomes} ({r.untrusted})",
         str(r.failed_plans)]
        for r in s.candidates])
    doc.figure("design.png", run.design.figures["design.png"],
               "EVSI per candidate (red: recommended) and the posterior egg curve with each "
               "candidate's hottest temperature; grey: the data's temperatures.")


def _regret(estimate: dict) -> str:
    """A regret (share of the oracle's eggs) as "mean (low .. high)" in per cent."""
    ci = estimate["ci"]
    return f"{estimate['mean']:.2%}" + ("" if ci is None else f" ({_ci(*ci, spec='.2%')})")


def _season(doc: _Doc, run: RunArtefacts) -> None:
    """A season that learns while it produces (SPEC section 13): each policy's regret to
    the oracle over the study's worlds, dual's against the others' (paired by world)."""
    if run.season is None:
        return
    s = run.season.summary
    settings = from_dict(SeasonStudySettings, run.season.manifest.settings)
    doc.section("season", "A season that learns while it produces", f"""
Seasons of {s['cycles']} cycles of {settings.cages} production cages under each policy, in
{s['worlds']} worlds around {html.escape(str(s['world']))} ({html.escape(s['truths'])}); the
same cages and noise for every policy. Each cycle's posterior is the last one updated with
the cycle's censuses (exact reweighting; a refit of the whole census where its weights cannot
be trusted). <i>dual</i> gives a cage to a probe (the plan moved by
{", ".join(f"{v:+g}" for v in settings.probe_shifts_c)} C) where what its census teaches the
cages of the cycles left is worth more than the eggs it costs; <i>plan-once</i> runs the first
posterior's plan all season. Regret is the share of the oracle's eggs (each world's best plan)
a policy's season misses, with its 95 % CI over the worlds (negative: the oracle's plan,
optimised over 100 cages of the truth, is not quite the best on the judge's 400).""")
    doc.table(["policy", "cumulative regret (95 % CI)", "eggs per cycle x oracle",
               "probes per cycle", "refits"], [
        [p, _regret(row["cumulative_regret"]),
         " ".join(f"{v:.3f}" for v in row["ratio_to_oracle_per_cycle"]),
         " ".join(f"{v:.1f}" for v in row["probes_per_cycle"]), str(row["refits"])]
        for p, row in s["policies"].items()])
    if s.get("dual_against"):
        doc.table(["dual against", "regret difference (95 % CI, paired by world)",
                   "share of its regret dual closes"], [
            [p, _regret(row["regret_difference"]),
             "n/a" if row["relative"] is None else f"{row['relative']:.0%}"]
            for p, row in s["dual_against"].items()])
    doc.figure("season.png", run.season.figures["season.png"],
               "Each policy's eggs per cycle as a share of the oracle's (mean over the "
               "worlds), its cumulative regret with the 95 % CI, and the probe cages per "
               "cycle.")


def _decision_sensitivity(doc: _Doc, evaluation) -> None:
    """What each plan's gain rests on (SPEC section 11): the sentence per plan and the
    figure, from evaluation.json."""
    plans = {k: v["decision_sensitivity"] for k, v in evaluation.stats.items()
             if v.get("decision_sensitivity")}
    if not plans:
        return
    doc.section("decision-sensitivity", "What the gain rests on", f"""
The held-out draws binned (equal counts) by the egg curve's fall-off, which a census below it
cannot teach: T_let_egg, dT_egg and the temperature where the curve has fallen to half its
peak (the model's bound, {next(iter(plans.values()))['model_bound_c']:g} C, where it does not
fall that far). Each plan's mean gain over the benchmark per bin, with its 95 % CI.""")
    doc.table(["schedule", "what the gain rests on"],
              [[k, html.escape(v["sentence"])] for k, v in plans.items() if "sentence" in v])
    doc.figure("evaluate_decision_sensitivity.png",
               evaluation.figures["decision_sensitivity.png"],
               "Gain over the benchmark along the parameters the data do not identify; grey: "
               "the temperatures the data reach, dashed: where the gain turns positive.")


def _operations(doc: _Doc, run: RunArtefacts) -> None:
    """What a producer runs (SPEC section 8): the cycle length, a room, the feed."""
    ops = run.operations
    if not ops:
        return
    doc.section("operations", "Operations: cycle length, a room of cages, the feed", """
A producer clears a cage after N days and needs D days to clean and restock it, so a cage
lays m_e(t_N) every N + D days; a room holds several cages under one climate; the feed is
bought. Each is a decision below, planned as the other plans and judged on held-out new cages
where a posterior is at hand.""")
    cycle = ops.get("cycle")
    if cycle is not None:
        s, d = cycle.summary, cycle.summary.turnaround_days
        best = next(r for r in s.cycle_search if r.best)
        bench, held = s.benchmark_cycle, best.held_out
        on = (f"{s.n_scenarios} new cages" if s.mode != "nominal" else
              "the parameter set")
        held_text = "" if held is None else (
            f"; on {s.held_out.draws} held-out new cages {held.egg_mass_per_cage_day:.1f}"
            f" (95 % CI {_ci(*held.egg_mass_per_cage_day_ci, spec='.1f')}; 5-95 % of "
            f"cages {_ci(*held.egg_mass_per_cage_day_band, spec='.1f')}) against the "
            f"benchmark climate's best cycle ({bench.held_out.cycle_days} days) "
            f"{bench.held_out.egg_mass_per_cage_day:.1f}")
        doc.paragraph(
            f"Cycle length: {s.mode} plans for N = {s.cycle_search[0].cycle_days}.."
            f"{s.cycle_search[-1].cycle_days} days with a turnaround of {d} day(s), each "
            f"N warm-started from its neighbour; the objective per cage-day is the N-day "
            f"objective without the running egg term (Q = 0: it rewards eggs kept in the cage) "
            f"divided by N + D. Best: {s.cycle_days} days, "
            f"{s.egg_mass_per_cage_day:.1f} mg eggs per cage-day on {on} against "
            f"{bench.egg_mass_per_cage_day:.1f} for the 25 C / 16 h benchmark climate "
            f"cleared at its best, {bench.cycle_days} days "
            f"(x{s.egg_mass_per_cage_day / bench.egg_mass_per_cage_day:.2f})"
            f"{held_text}.")
        for warning in s.warnings or ():
            doc.paragraph(f"Note: {warning}.")
        doc.figure("operations_cycle.png", cycle.figures["cycle.png"],
                   f"Eggs per cage-day against the cycle length N, m_e(N) / (N + {d}).")
        doc.table(["N (days)", "egg mass (mg)", "per cage-day, plan", "held out (5-95 %)",
                   "per cage-day, 25 C / 16 h", "IPOPT", "solve s"], [
            [r.cycle_days, _n(r.egg_mass_mg, ".1f"), _n(r.egg_mass_per_cage_day, ".2f"),
             "-" if r.held_out is None or r.held_out.egg_mass_per_cage_day is None else
             f"{r.held_out.egg_mass_per_cage_day:.2f} "
             f"({_ci(*r.held_out.egg_mass_per_cage_day_band, spec='.1f')})",
             _f(r.benchmark_egg_mass_per_cage_day, 2), html.escape(r.solver_status),
             _n(r.solve_seconds, ".2f")] for r in s.cycle_search])
    room = ops.get("room")
    if room is not None:
        s, r = room.summary, room.summary.room
        held = "" if r.held_out_egg_mass_mg is None else (
            f"; on held-out new cages {r.held_out_egg_mass_mg:.0f} against "
            f"{r.held_out_benchmark_egg_mass_mg:.0f} mg")
        doc.paragraph(
            f"A room of {r.cages} cages stocked on days "
            f"{', '.join(map(str, s.cage_starts))} of a {room.schedule.n_days}-day horizon "
            f"under one climate ({s.mode} plan), each laying until the horizon's end: "
            f"{s.egg_mass_mg:.0f} mg in all (per cage "
            f"{', '.join(f'{e:.0f}' for e in r.egg_mass_mg_per_cage)}) against "
            f"{r.benchmark_egg_mass_mg:.0f} mg under the 25 C / 16 h benchmark climate "
            f"(x{s.egg_mass_mg / r.benchmark_egg_mass_mg:.2f}){held}.")
    feeds = ops.get("feeds")
    if feeds is not None:
        s = feeds.summary
        doc.paragraph(
            f"Feed as a decision: each feed planned ({s.mode}), each feed's cost per "
            f"stocked cage-day added to its objective (EUR, converted to the paper objective at "
            f"the egg value); chosen: {html.escape(s.feed)}. Table II's feed factors decide "
            "this ranking, and plainly: they make a cage without feed lay more eggs than one "
            "with water at the benchmark climate (k_fed2; see the plausibility section), "
            "where starved adults live 5 days against 11-14 with water (Chia et al. 2018).")
        doc.table(["feed", "egg mass (mg)", "held-out egg mass (mg)", "feed cost (EUR)",
                   "objective", "with feed cost"], [
            [f + (" (chosen)" if f == s.feed else "" if row.success else " (failed)"),
             _n(row.egg_mass_mg, ".1f"), _n(row.held_out_egg_mass_mg, ".1f"),
             _n(row.feed_cost_eur, ".3f"), _n(row.objective),
             _n(row.objective_with_feed_cost)]
            for f, row in s.feeds.items()])


def _plan_validation(doc: _Doc, run: RunArtefacts) -> None:
    """In sample against held out, with CIs; how S was chosen; the optimality gap; how far
    each plan leaves the data's temperatures (SPEC sections 4 and 7)."""
    rows, growth = [], []
    for label, plan in run.plans.items():
        s = plan.summary
        if s.held_out is None:
            continue
        out, ext, gap = s.held_out, s.extrapolation, s.optimality_gap
        inside = out.objective_ci[0] <= s.in_sample.objective <= out.objective_ci[1]
        rows.append([label, s.n_scenarios if s.mode != "nominal" else "parameter set",
                     f"{s.in_sample.objective:.6g}",
                     f"{out.objective:.6g} ({_ci(*out.objective_ci, spec='.6g')})",
                     "yes" if inside else "no", _f(s.in_sample.egg_mass_mg),
                     f"{out.egg_mass_mg:.1f} ({_ci(*out.egg_mass_mg_ci, spec='.1f')})",
                     "-" if out.egg_mass_mg_posterior_90 is None else
                     _ci(*out.egg_mass_mg_posterior_90, spec=".1f"),
                     "-" if gap is None else "n/a" if not gap.available else
                     f"{gap.estimate:.3g} (<= {gap.ci_high:.3g})",
                     "-" if ext.days_outside is None else ext.days_outside,
                     "-" if ext.max_excess_c is None else _f(ext.max_excess_c)])
        growth += [[label, g.scenarios, f"{g.in_sample_objective:.6g}",
                    f"{g.held_out_objective:.6g} "
                    f"({_ci(*g.held_out_objective_ci, spec='.6g')})",
                    "yes" if g.inside_ci else "no",
                    _f(g.solve_seconds, 1)] for g in s.scenario_growth or ()]
        chance = s.chance
        if chance is not None:
            doc.paragraph(f"Chance constraint of {label}: P(egg mass >= "
                          f"{chance.min_egg_mass_mg:g} mg) >= {chance.confidence:g}; "
                          f"achieved {chance.achieved_in_sample:.2f} in sample, "
                          f"{chance.achieved_held_out:.3f} on held-out new cages.")
    if not rows:
        return
    doc.paragraph("Each plan judged on its own scenarios (in sample, optimistic) and on "
                  "held-out new cages it never saw, with 95 % confidence intervals; the gap is "
                  "the multiple-replication estimate of how far the plan is from the best plan "
                  "for the predictive (with its one-sided 95 % bound), valid for the "
                  "expected-value objective without a chance constraint only (n/a: the "
                  "sample CVaR and maximum are biased low, and a chance-constrained plan "
                  "may be infeasible in a batch). Those CIs are Monte Carlo error: they "
                  "shrink with more held-out cages. What the data leave open about the plan's "
                  "mean egg mass over new cages (the level of the population the census's "
                  "cages come from; a room's total with several cages) is the posterior's "
                  "90 % interval beside them.")
    doc.table(["plan", "scenarios", "objective in sample", "held out (95 % CI)",
               "in sample inside CI", "egg mass in sample (mg)", "held out (95 % CI)",
               "mean over new cages: posterior 90 %", "optimality gap", "days beyond data",
               "max excess (C)"], rows)
    if len(growth) > len(rows):
        doc.table(["plan", "S", "in sample", "held out (95 % CI)", "inside", "solve s"],
                  growth)


def _plan_drivers(doc: _Doc, run: RunArtefacts, base) -> None:
    """What drives each schedule: the curves' posterior peaks against its temperatures."""
    import numpy as np

    from ..model.equations import CURVE_GRID_C, logan10_draws

    post, diag = run.posterior, run.posterior.diagnostics
    span = diag.get("data_temperature_range_c")
    if not span:
        return
    curves, peaks = {}, {}
    values = {name: var.values.reshape(-1) for name, var in post.idata.posterior.items()
              if var.ndim == 2}  # one value per draw: parameters, not cage effects
    for curve in ("egg", "energy"):
        curves[curve] = logan10_draws(curve, values, base.curve(curve))
        peaks[curve] = np.quantile(CURVE_GRID_C[np.argmax(curves[curve], axis=1)],
                                   [0.05, 0.5, 0.95])
    schedules = {label: p.schedule for label, p in run.plans.items()}
    priors = diag.get("priors", {})
    width = ""
    if "T_let_egg" in priors:
        sd = float(post.idata.posterior["T_let_egg"].values.std())
        width = (f" The egg curve's lethal temperature has posterior sd {sd:.2f} C against "
                 f"the prior's {priors['T_let_egg']['sd']:.2f} C: "
                 + ("the data barely teach it, so a plan above the data hedges against a "
                    "fall-off anywhere in that range." if sd > 0.5 * priors["T_let_egg"]["sd"]
                    else "the data identify it."))
    plans = "; ".join(f"{label}: up to {p.schedule.temperature_c.max():.1f} C, "
                      f"{int(np.sum(p.schedule.temperature_c > span[1] + 1e-6))} day(s) above "
                      f"{span[1]:g} C" for label, p in run.plans.items())
    text = (f"The posterior egg curve peaks at {peaks['egg'][1]:.1f} C (5-95 % of draws: "
            f"{peaks['egg'][0]:.1f}-{peaks['egg'][2]:.1f} C), the energy curve at "
            f"{peaks['energy'][1]:.1f} C; the census data run at {span[0]:g}-{span[1]:g} C."
            f"{width} Schedules: {plans}.")
    doc.paragraph(text)
    doc.figure("plan_drivers.png", png(plot_schedule_drivers, CURVE_GRID_C, curves,
                                       tuple(span), schedules),
               "What drives the schedules: posterior curves (scaled to their median's peak), "
               "the data's temperatures (grey) and the days each plan spends at each "
               "temperature.")


def recommended_label(run: RunArtefacts, asked: str | None) -> str:
    """The plan the report recommends: ``asked`` (ReportSettings.plan) if given, else the
    CVaR plan (``optimize``'s default given a posterior), else the first scenario plan, else
    the nominal one."""
    if asked is not None:
        if asked not in run.plans:
            raise InputError(f"--plan {asked}: the run has no such plan (it has "
                             f"{', '.join(run.plans)})", run.folder)
        return asked
    return next((k for k in run.plans if k.startswith("cvar")),
                next((k for k in run.plans if k != "nominal"), "nominal"))


def _recommendation(doc: _Doc, run: RunArtefacts, label: str) -> None:
    """The report's opening: the plan to run, why (its held-out eggs against the
    benchmark's, what its gain rests on, how far it leaves the data, what the design step
    would change) and the daily table a climate controller is programmed from."""
    plan, stats = run.plans[label], run.evaluation.stats
    s, held, bench = plan.summary, stats.get(label), stats["benchmark"]
    why = [f"It is the {html.escape(_describe_plan(plan))}."]
    if held is not None:
        why.append(f"On {run.evaluation.value_of_information['held_out_draws']} new cages no "
                   f"plan was optimised on, it lays {held['mean']:.1f} mg on average against "
                   f"the benchmark's {bench['mean']:.1f} ({held['mean'] / bench['mean'] - 1:+.1%})"
                   f"; one cage in 20 lays less than {held['p05']:.1f} mg (its p05) against "
                   f"the benchmark's {bench['p05']:.1f}; it beats the benchmark in "
                   f"{held['prob_beats_benchmark']:.0%} of cages.")
    if s.held_out is not None:
        out = s.held_out
        level = out.egg_mass_mg_posterior_90
        own = f"{out.egg_mass_mg:.1f} ({_ci(*out.egg_mass_mg_ci, spec='.1f')})"
        why.append(f"Its own validation: {own} mg on its held-out new cages" + (
                       f"; what the census leaves open about that level, its posterior 90 % "
                       f"interval: {_ci(*level, spec='.1f')} mg." if level else "."))
    rests = (held or {}).get("decision_sensitivity") or {}
    if "sentence" in rests:
        why.append(f"What its gain rests on: {html.escape(rests['sentence'])}.")
    ext = s.extrapolation
    if ext.days_outside:
        low, high = ext.data_temperature_range_c
        why.append(f"It spends {ext.days_outside} day(s) outside the data's {low:g}-{high:g} "
                   f"C, up to {ext.max_excess_c:.1f} C beyond: there it rests on the "
                   "prior of the curves' fall-off.")
    if run.design is not None:
        d = run.design.summary
        best = None if d.recommended is None else d.candidate(d.recommended)
        untrusted = "" if best is None or not best.untrusted else (
            f" ({best.untrusted} of its {best.outcomes} outcomes rest on weights the "
            "design step does not trust)")
        why.append(
            f"The design step recommends the experiment <b>{html.escape(best.name)}</b>: "
            f"for its own {html.escape(d.mode)} plan, an expected gain of "
            f"{_mean_ci(best.evsi_egg_mass_mg, '.2f')} mg per future cage and a net value "
            f"for {best.future_cages} cages of {_mean_ci(best.net_value_objective)} in "
            f"the expected objective (above 0: worth running){untrusted}; run it, calibrate again "
            "and this plan may change." if best is not None else
            "The design step finds no experiment whose net value lies above 0 with "
            "confidence: the data already teach what this plan needs, or the candidates do "
            "not reach it.")
    fit = run.posterior.diagnostics.get("misfit")
    if fit is not None and fit["verdict"] != "follows":
        why.insert(0, "<b>Caution</b>: the model does not follow the record (the section "
                      "above), so this plan and its gains are the model's, on a shape the "
                      f"record does not have ({len(fit['not_followed'])} of "
                      f"{len(fit['cages'])} cages not followed).")
    doc.section("recommendation", f"The plan to run: {label}", " ".join(why) + (
        " The other plans follow as comparisons."))
    _daily_table(doc, label, plan.schedule, Economics(**s.economics))


def _daily_table(doc: _Doc, label: str, sch: Schedule, econ: Economics) -> None:
    """The daily climate of the recommended plan, with its energy and cost."""
    import numpy as np

    heat, light = econ.heating_kwh(sch.temperature_c), econ.lighting_kwh(sch.light_h)
    cost = (heat + light) * econ.price_eur_per_kwh
    text = (f"Daily climate of the {label} plan, as a climate controller takes it (heating or "
            f"cooling and light energy per day, {econ.price_eur_per_kwh:.2f} EUR/kWh): "
            f"{heat.sum():.2f} kWh heat/cool, {light.sum():.2f} kWh light, "
            f"{cost.sum():.2f} EUR in all.")
    doc.paragraph(text)
    doc.table(["day", "temperature (C)", "light (h)", "heat/cool kWh", "light kWh", "EUR"],
              [[d, f"{t:.1f}", f"{h:.1f}", f"{q:.3f}", f"{w:.3f}", f"{c:.3f}"]
               for d, t, h, q, w, c in zip(np.arange(sch.n_days), sch.temperature_c,
                                           sch.light_h, heat, light, cost, strict=True)])


def _describe_plan(plan: PlanArtefact) -> str:
    s = plan.summary
    if s.mode == "nominal":
        return "the paper's OCP for the parameter set"
    what = {"mean": "expected value", "worst": "worst case"}.get(s.mode) or \
        f"CVaR at alpha {s.alpha:g} (the mean of the worst {s.alpha:.0%})"
    return f"{what} of the egg-related loss over {s.n_scenarios} new cages of the posterior"


def _assemble(doc: _Doc, provenance: dict[str, str], settings: ReportSettings) -> ReportArtefact:
    css = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;"
           "line-height:1.45}table{border-collapse:collapse;margin:1em 0;font-size:90%}"
           "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
           "th{background:#eee}img{max-width:100%;border:1px solid #ddd}figure{margin:1em 0}"
           "figcaption{font-size:90%;color:#444}nav a{margin-right:1em}")
    nav = " ".join(f'<a href="#{key}">{html.escape(title)}</a>' for key, title in doc.nav)
    head = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>bsf-robust "
            f"report</title><style>{css}</style></head><body><h1>bsf-robust report</h1>"
            f"<p>Planning black soldier fly egg production under uncertainty.</p><nav>{nav}</nav>")
    text_html = "\n".join([head, *doc.html, "</body></html>"])
    text_md = "\n".join(["# bsf-robust report", "",
                         "Planning black soldier fly egg production under uncertainty.", "",
                         *doc.md])
    return ReportArtefact(Manifest("report", to_dict(settings), provenance), doc.figures,
                          text_html, text_md)


def report_command(settings: ReportSettings, args, say) -> None:
    run = Path(args.run)
    provenance = {p.parent.name: Manifest.read(p.parent).content
                  for p in sorted(run.glob("*/manifest.json"))}
    artefact = render(RunArtefacts.load(run), provenance, settings)
    artefact.save(args.out)
    print(f"wrote {args.out}/report.html and {args.out}/report.md")


def _step(settings: ReportSettings, inputs: StepInputs, progress) -> ReportArtefact:
    return render(RunArtefacts.load(inputs.run), inputs.provenance, settings)


STAGE = Stage(
    "report", "write the HTML + Markdown report of a pipeline run",
    "Build report.html (self-contained, figures embedded) and report.md (figures in "
    "figures/) from the artefacts of a run folder made by 'bsf-robust all'.",
    ReportSettings, report_command,
    outputs=(("--run", {"default": "runs/all", "metavar": "DIR",
                        "help": "run folder (default runs/all)"}),
             ("--out", {"default": "reports", "metavar": "DIR",
                        "help": "report folder (default reports)"})),
    artefact=ReportArtefact, step=_step)
