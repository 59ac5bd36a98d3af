"""Learning while producing (SPEC section 13): a season of cycles of K production cages,
each cycle's schedules chosen for its eggs and, under ``dual``, for what their censuses
teach the cages still to come.

The season's posterior is a weighted set of draws (:class:`Belief`): the calibrated
posterior's, or the refit engine's (:class:`~bsf_robust.inference.refit.Refit`: Laplace
corrected by Pareto-smoothed importance weights). A cycle's censuses reweight it exactly
for those draws, each cage's own effect integrated by quadrature
(:class:`~bsf_robust.inference.predictive.EffectIntegral`, as replanning and the design
step); where the weights can no longer be trusted (effective sample size below
``--min-ess`` or Pareto k-hat above ``--max-khat``) the whole census is refitted instead,
and the season counts and says so.

Policies (:data:`POLICIES`), all on the same plan to run (the OCP of ``--mode``, CVaR 0.1
by default, over ``--scenarios`` new cages of the season's posterior):

- ``plan-once``: the first posterior's plan, every cycle; it never learns.
- ``passive``: update, replan, exploit (every cage on the plan).
- ``thompson``: each cage planned (mean mode) for new cages of one posterior draw.
- ``design-then-plan``: the first cycle gives one cage to the probe of the largest EVSI
  (the value of its census for the cages to come), then ``passive``.
- ``dual`` (the default): every cycle, k of the K cages may run a probe (the plan with its
  temperature moved by ``--probe-shifts``) when the pre-posterior value of their censuses
  for the K x (N - 1) cages still to come exceeds the eggs the probes cost this cycle, each
  later cage credited with what the probes teach it beyond the plan cages of the cycles
  before it (a cage five cycles on has seen five cycles of them). The
  value is the design step's quantity, ``E_y[J(u*) - J(u(y))]`` under the posterior given
  the outcome y (:func:`probe_values`): outcomes drawn from the predictive (a draw by its
  weight, a fresh cage effect, its observation noise, the record the cages keep), the
  posterior given y by the exact reweighting, u(y) the best of a menu of the plan's
  temperature shifts by the OCP's risk measure. As the posterior contracts the outcomes stop
  moving the choice, the value falls below the cost and probing stops.

A simulated season (:func:`run_season`) runs one policy in one world with a known truth:
the cages' effects and observation noise drawn from streams of (world, cycle, cage) alone,
the same for every policy (common random numbers); every schedule judged by its mean egg
mass on the same new cages of the truth as the world's best plan (the oracle).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.special import logsumexp

from ..core.errors import InputError, NumericalError
from ..core.estimates import mean_ci
from ..core.settings import Settings, group, option
from ..inference.posterior import ParameterDraws
from ..inference.predictive import EffectIntegral
from ..inference.priors import CAGE_EFFECT_ON, CalibrationSettings
from ..inference.refit import psis
from ..model.census import RECORD_FORMS, CensusData, Experiment, ExperimentDesign
from ..model.equations import TEMPERATURE_BOUNDS_C, THETA_INDEX
from ..model.observation import NoiseDraws, ObservationNoise, measure
from ..model.parameters import CageOptions, ParameterSet
from ..model.schedule import Schedule
from ..model.simulate import BatchSimulator
from .control import EGG, MODES, OCPSettings, default_starts, optimize, risk_measure

POLICIES: tuple[str, ...] = ("dual", "passive", "thompson", "design-then-plan", "plan-once")

#: The prefix of the season's cage names (``season_c03_k2``: cycle 3, cage 2).
CAGE_PREFIX = "season"


def cage_name(cycle: int, k: int) -> str:
    return f"{CAGE_PREFIX}_c{cycle:02d}_k{k + 1}"


def shifted(schedule: Schedule, shift_c: float) -> Schedule:
    """``schedule`` with every day's temperature moved by ``shift_c``, within the model's
    control box."""
    return Schedule(np.clip(schedule.temperature_c + shift_c, *TEMPERATURE_BOUNDS_C),
                    schedule.light_h.copy())


@dataclass(frozen=True)
class SeasonOCPSettings(OCPSettings):
    """The plan of a season's cages: a scenario mode over new cages of its posterior (CVaR
    0.1, the default of every plan made from a posterior)."""

    mode: str = option("cvar", "mean, cvar or worst: one schedule over S new cages",
                       choices=MODES[1:])


@dataclass(frozen=True)
class SeasonDecision(Settings):
    """How a season's cycle is decided: what :func:`decide` and :func:`run_season` share."""

    ocp: SeasonOCPSettings = group(SeasonOCPSettings, "problem")
    cages: int = option(4, "production cages per cycle", minimum=1, metavar="K")
    particles: int = option(1000, "draws the season's posterior holds (a seeded subset of the "
                            "calibrated posterior's, or the refit's)", minimum=20)
    scenarios: int = option(40, "new cages each plan is optimised over", minimum=1,
                            metavar="S")
    probe_shifts_c: tuple[float, ...] = option(
        (-2.0, 2.0, 4.0), "the probes: the plan with its temperature moved by these degrees",
        flag="--probe-shifts", unit="C", metavar="C")
    max_probe_cages: int = option(2, "most of a cycle's cages dual gives to a probe",
                                  minimum=1)
    outcomes: int = option(32, "pre-posterior outcomes each probe is valued on", minimum=4)
    lookahead_cycles: int = option(6, "later cycles a probe's value is computed for, each "
                                   "beyond what the plan cages of the cycles before it teach; "
                                   "a cycle further on is credited with the last one's",
                                   minimum=1, metavar="H")
    effect_nodes: int = option(15, "cage effects simulated per draw in each update, between "
                               "which a cage's likelihood is interpolated", minimum=5)
    min_ess: float = option(50.0, "fewest effective draws a fast update may leave (below: "
                            "the whole census refitted)", minimum=1.0)
    max_khat: float = option(0.7, "largest Pareto k-hat of a fast update's weights (above: "
                             "the whole census refitted)", above=0.0)
    refit: bool = option(True, "refit the whole census where the fast update cannot be "
                         "trusted (off: keep the fast update, said untrusted; all --quick, "
                         "where a refit's compile would be most of the step)")
    record: str = option("eggs", "what a production cage's census keeps (SPEC section 12): "
                         "daily eggs with the set-up counts, every cell, or the eggs with "
                         "counts at set-up and clearing", choices=(*RECORD_FORMS[:2], "ends"))
    cage: CageOptions = group(CageOptions, "cage")
    seed: int = option(0, "seed of the plans' scenarios, the outcomes and the refits")

    def __post_init__(self):
        super().__post_init__()
        self.ocp.single_cage("a season")
        if not self.probe_shifts_c or 0.0 in self.probe_shifts_c:
            raise InputError("--probe-shifts must be non-zero degrees, e.g. -2,2,4")

    @property
    def menu_shifts_c(self) -> tuple[float, ...]:
        """The shifts of the plan the future cages choose among in a probe's value: none
        (first), the probes' and half of them."""
        return (0.0, *sorted({*self.probe_shifts_c, *(s / 2 for s in self.probe_shifts_c)}))


def cycle_seed(seed: int, cycle: int) -> list[int]:
    """The seed of a cycle's decision: the season's and the cycle's alone, so a season run
    cycle by cycle (``season next``) decides as one run whole (``season simulate``)."""
    return [seed, 31, cycle]


# -- the season's posterior ------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Belief:
    """The season's posterior: draws (with their cage sd: each cage its own effect), their
    observation noise, normalised log weights, the census experiments it has seen, and how
    it got there (``refits`` whole-census refits, ``updates`` fast ones)."""

    draws: ParameterDraws
    noise: NoiseDraws
    log_weights: np.ndarray
    seen: tuple[str, ...]
    refits: int = 0
    updates: int = 0

    def __post_init__(self):
        if self.draws.cage_sd is None:
            raise InputError("a season needs a posterior with cage effects (each production "
                             "cage its own fecundity): calibrate with cage effects")
        lw = np.asarray(self.log_weights, dtype=float)
        object.__setattr__(self, "log_weights", lw - logsumexp(lw))

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_weights)

    @property
    def ess(self) -> float:
        return float(1.0 / np.sum(self.weights ** 2))

    @classmethod
    def of_draws(cls, draws: ParameterDraws, noise: NoiseDraws, seen: tuple[str, ...],
                 params: ParameterSet, particles: int, seed: int) -> Belief:
        """A calibrated posterior's usable draws (a seeded subset of ``particles``), equal
        weights."""
        valid = np.flatnonzero(draws.valid(params))
        if valid.size < 2:
            raise InputError(f"{valid.size} usable posterior draws: too few for a season",
                             draws.source)
        rng = np.random.default_rng([seed, 32])
        keep = np.sort(rng.choice(valid, min(particles, valid.size), replace=False))
        return cls(draws.subset(keep), noise.subset(keep), np.zeros(keep.size), seen)

    @classmethod
    def refitted(cls, census: CensusData, calibration: CalibrationSettings,
                 params: ParameterSet, particles: int, seed: int, max_khat: float = 0.7,
                 refits: int = 0, updates: int = 0) -> tuple[Belief, dict]:
        """The posterior of the whole ``census`` by the refit engine (Laplace from the
        prior's centre, corrected by Pareto-smoothed importance weights), with what it
        says of itself (k-hat, ESS: above 0.7 the correction rests on a few draws)."""
        from ..inference.calibrate import Calibration
        from ..inference.refit import Refit

        refit = Refit(Calibration(census, calibration, params))
        fit = refit.corrected(particles, seed)
        if fit is None:
            raise NumericalError(f"the refit of {census.source} left no usable draws: "
                                 "calibrate it (bsf-robust calibrate) and pass --posterior")
        belief = cls(fit.draws, refit.noise_at(fit.points), np.log(fit.weights),
                     tuple(e.name for e in census), refits + 1, updates)
        return belief, {"method": "refit", "khat": _finite(fit.khat), "ess": fit.ess,
                        "trusted": bool(fit.khat <= max_khat)}

    def updated(self, census: CensusData, settings: SeasonDecision, params: ParameterSet,
                calibration: CalibrationSettings, seed: int) -> tuple[Belief, dict]:
        """This posterior given the census's experiments it has not seen: reweighted by
        their likelihood (each cage's effect integrated), or, where those weights cannot be
        trusted (ESS below ``min_ess``, k-hat above ``max_khat``), the whole census
        refitted (:meth:`refitted`). The second value says which, with its numbers."""
        new = [e for e in census if e.name not in self.seen]
        if not new:
            return self, {"method": "none", "cages": 0}
        empty = [e.name for e in new if not np.isfinite(e.observations()[:, 1:]).any()]
        if empty:
            # Marked seen, a blank sheet would never be read again once filled in.
            raise InputError(f"the census's new cages {', '.join(empty)} hold no observations "
                             "after set-up: fill in their records first", census.source)
        log_l = np.zeros(len(self.draws))
        for exp in new:
            integral = EffectIntegral.of(ExperimentDesign(exp.name, exp.cage, exp.schedule),
                                         self.draws, params, settings.effect_nodes,
                                         settings.ocp.threads)
            log_l += integral.log_likelihood(exp.observations().T, self.noise.egg_sigma_log,
                                             self.noise.death_dispersion)
        ratio = self.log_weights + log_l
        khat = psis(ratio).khat  # inf with fewer than two finite ratios
        candidate = (replace(self, log_weights=ratio, seen=(*self.seen, *(e.name for e in new)),
                             updates=self.updates + 1)
                     if np.isfinite(ratio).any() else None)
        ess = 0.0 if candidate is None else candidate.ess
        info = {"cages": len(new), "ess": ess, "khat": _finite(khat)}
        if candidate is not None and ess >= settings.min_ess and khat <= settings.max_khat:
            return candidate, info | {"method": "importance"}
        reason = (f"the fast update's ESS {ess:.0f} (at least {settings.min_ess:g} wanted), "
                  f"k-hat {khat:.2f} (at most {settings.max_khat:g})")
        if not settings.refit:
            # No draw can make the census: with refits off the posterior stays as it was,
            # the cages seen (a refit would put another posterior in its place).
            kept = candidate or replace(self, seen=(*self.seen, *(e.name for e in new)))
            return kept, info | {"method": "importance" if candidate else "kept",
                                 "trusted": False, "reason": f"{reason}; refits are off"}
        try:
            belief, refit = Belief.refitted(census, calibration, params, settings.particles,
                                            seed, settings.max_khat, self.refits, self.updates)
        except NumericalError as err:
            if candidate is None:
                raise
            # The refit found no posterior to stand in: the fast update, said untrusted.
            return candidate, info | {"method": "importance", "trusted": False,
                                      "reason": f"{reason}; the refit failed: {err}"}
        if not refit["trusted"] and candidate is not None and candidate.ess > belief.ess:
            # An untrusted refit resting on fewer draws than the fast update: keep the update.
            return candidate, info | {"method": "importance", "trusted": False,
                                      "refit": refit, "reason": f"{reason}; the refit is "
                                      f"no better (k-hat {refit['khat']}, ESS "
                                      f"{refit['ess']:.0f})"}
        return belief, info | {"method": "refit", "refit": refit, "reason": reason}

    def resample(self, n: int, seed) -> ParameterDraws:
        """``n`` draws by their weights (seeded)."""
        rng = np.random.default_rng(seed)
        return self.draws.subset(rng.choice(len(self.draws), n, p=self.weights))

    # A belief is the season folder's ``belief.csv``: one row per draw, every number in
    # full precision, so ``--from`` resumes exactly where the last call stopped.
    def to_csv_text(self) -> str:
        rho = self.noise.death_dispersion
        header = [*self.draws.names, "cage_sd", "egg_sigma_log",
                  *(["death_dispersion"] if rho is not None else []), "log_weight"]
        columns = [*self.draws.values.T, self.draws.cage_sd, self.noise.egg_sigma_log,
                   *([rho] if rho is not None else []), self.log_weights]
        lines = [f"# seen: {' '.join(self.seen)}", f"# refits: {self.refits}; updates: "
                 f"{self.updates}; source: {self.draws.source}", ",".join(header)]
        lines += [",".join(repr(float(v)) for v in row) for row in zip(*columns, strict=True)]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_csv_text(cls, text: str, file: str) -> Belief:
        try:
            lines = text.splitlines()
            seen = tuple(lines[0].removeprefix("# seen: ").split())
            counts = lines[1].removeprefix("# refits: ").split(";")
            refits, updates = int(counts[0]), int(counts[1].split(":")[1])
            source = lines[1].split("source: ", 1)[1]
            header = lines[2].split(",")
            values = np.array([[float(v) for v in line.split(",")] for line in lines[3:]])
        except (IndexError, ValueError) as err:
            raise InputError(f"not a season belief ({err})", file) from None
        if values.ndim != 2 or values.shape[1] != len(header) or "cage_sd" not in header:
            raise InputError(f"the belief's rows do not have its {len(header)} columns", file)
        col = {name: values[:, j] for j, name in enumerate(header)}
        names = tuple(header[:header.index("cage_sd")])
        draws = ParameterDraws(names, values[:, :len(names)], source, col["cage_sd"])
        noise = NoiseDraws(col["egg_sigma_log"], col.get("death_dispersion"))
        return cls(draws, noise, col["log_weight"], seen, refits, updates)


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


# -- a cycle's decision ----------------------------------------------------------------------


@dataclass(frozen=True)
class Valuation:
    """The season's posterior's view of a set of schedules, each judged on the same new
    cages (one per draw, its own effect): the OCP objective and the final egg mass per draw
    and schedule (draws x schedules)."""

    objective: np.ndarray
    egg_mass_mg: np.ndarray

    @classmethod
    def of(cls, belief: Belief, schedules: list[Schedule], settings: SeasonDecision,
           params: ParameterSet, seed) -> Valuation:
        z = np.random.default_rng([*seed, 5]).standard_normal(len(belief.draws))
        theta = belief.draws.with_cage_effects(z, belief.draws.source).theta(
            params, settings.cage.cage())
        sim = BatchSimulator(settings.ocp.n_days, threads=settings.ocp.threads)
        judged = [settings.ocp.judge(u, theta, sim.run) for u in schedules]
        return cls(np.stack([j[0] for j in judged], 1), np.stack([j[1] for j in judged], 1))

    def risks(self, weights: np.ndarray, ocp: OCPSettings) -> np.ndarray:
        """Each schedule's risk measure of the OCP objective over the draws' new cages
        under ``weights`` (the OCP's mode: the mean, the CVaR of the worst alpha, the
        worst), the criterion a plan is chosen by."""
        return np.array([risk_measure(self.objective[:, p], ocp.mode, ocp.alpha, weights)
                         for p in range(self.objective.shape[1])])

    def band(self, weights: np.ndarray, p: int) -> dict:
        """Schedule p's final egg mass of a new cage: weighted mean and 90 % interval."""
        eggs = self.egg_mass_mg[:, p]
        order = np.argsort(eggs)
        cdf = np.cumsum(weights[order])
        lo, hi = (eggs[order][min(np.searchsorted(cdf, q), eggs.size - 1)] for q in (0.05, 0.95))
        return {"mean": float(weights @ eggs), "p05": float(lo), "p95": float(hi)}


def _censuses(belief: Belief, schedule: Schedule, rows: np.ndarray, n: int,
              settings: SeasonDecision, params: ParameterSet, seed) -> np.ndarray:
    """Each outcome's n cages on ``schedule`` (the outcome's draw ``rows``, each cage its own
    effect and noise) and the log-likelihood of each under every draw, each cage's effect
    integrated (outcomes, n, draws). Cage c's stream is ``[*seed, c]`` whatever n: the
    first cages of a longer horizon are the shorter one's."""
    cage = settings.cage.cage()
    design = ExperimentDesign("probe", cage, schedule, record=settings.record)
    integral = EffectIntegral.of(design, belief.draws, params, settings.effect_nodes,
                                 settings.ocp.threads)
    sim = BatchSimulator(settings.ocp.n_days, threads=settings.ocp.threads)
    outcome_draws, noise = belief.draws.subset(rows), belief.noise.subset(rows)
    out = np.empty((len(rows), n, len(belief.draws)))
    for c in range(n):
        rng = np.random.default_rng([*seed, c])
        drawn = outcome_draws.with_cage_effects(rng.standard_normal(len(rows)), "")
        observed = ObservationNoise().sample(measure(sim.run(drawn.theta(params, cage),
                                                             schedule)),
                                             rng, noise.egg_sigma_log, blanks=False,
                                             death_dispersion=noise.death_dispersion)
        for o in range(len(rows)):
            out[o, c] = integral.log_likelihood(design.kept(observed[o]),
                                                belief.noise.egg_sigma_log,
                                                belief.noise.death_dispersion)
    return out


@dataclass(frozen=True)
class Outcomes:
    """The pre-posterior outcomes every probe of a cycle is valued on, the same for each
    (paired): ``settings.outcomes`` draws of the season's posterior by weight, and under
    each the censuses of K plan cages a cycle for the first H = min(``later_cycles``,
    ``lookahead_cycles``) cycles, this one included, as the cumulative log-likelihood of
    the first n of them under every draw, n = 0 .. K H (outcomes, K H + 1, draws)."""

    rows: np.ndarray
    on_plan: np.ndarray
    later_cycles: int

    @classmethod
    def of(cls, belief: Belief, plan: Schedule, settings: SeasonDecision,
           params: ParameterSet, seed, later_cycles: int) -> Outcomes:
        later = max(later_cycles, 1)
        rows = np.random.default_rng([*seed, 0]).choice(len(belief.draws), settings.outcomes,
                                                        p=belief.weights)
        n = settings.cages * min(later, settings.lookahead_cycles)
        plan_cages = _censuses(belief, plan, rows, n, settings, params, [*seed, 1])
        return cls(rows, np.concatenate([np.zeros((len(rows), 1, len(belief.draws))),
                                         np.cumsum(plan_cages, axis=1)], axis=1), later)


def probe_values(belief: Belief, probe: Schedule, outcomes: Outcomes, valuation: Valuation,
                 settings: SeasonDecision, params: ParameterSet, seed) -> dict:
    """What giving k = 1..``max_probe_cages`` of the cycle's K cages to ``probe`` (the others
    on the plan) is worth to each cage of the ``outcomes.later_cycles`` cycles to come
    beyond what the plan cages teach it anyway: the pre-posterior value of the censuses it
    will have seen with the probes less that of the censuses without them, paired by
    outcome, in the OCP's risk measure of its objective (by which the later cage chooses)
    and in mean egg mass, averaged over the later cages (those beyond
    ``settings.lookahead_cycles`` credited with the last computed cycle's value), with the
    Monte Carlo error of the outcomes; and what the probes' censuses move the posterior
    beyond this cycle's plan cages' (nats).

    A cage j cycles on has seen this cycle's censuses and those of the j - 1 cycles
    between, taken as cycles of K plan cages: with the probes, k probe cages and K j - k on
    the plan; without, K j on the plan. Crediting every later cage with what the probes add
    to this cycle's census alone (the value at j = 1) had dual probe two cages in the first
    cycle of every world of a 6-world study, and lose their eggs to passive.

    Each outcome reweights the draws exactly, the outcome's own draw left out: up to K H
    cages of one draw would otherwise pile the weight onto it, a particle standing in for
    the truth, and the value would lean towards that of perfect information. The later
    cage's plan is the menu's best by the risk measure under the posterior given the
    outcome, valued against the menu's best under the posterior as it is (the columns of
    ``valuation``: the menu)."""
    K = settings.cages
    k_max = min(settings.max_probe_cages, max(K - 1, 1))
    rows, on_plan, L = outcomes.rows, outcomes.on_plan, outcomes.later_cycles
    H = (on_plan.shape[1] - 1) // K
    on_probe = np.cumsum(_censuses(belief, probe, rows, k_max, settings, params, seed), axis=1)

    def best(weights: np.ndarray) -> tuple[int, np.ndarray]:
        risks = valuation.risks(weights, settings.ocp)
        return int(np.argmin(risks)), risks

    # EVSI's baseline is the menu's best under the posterior as it is, not the plan to run:
    # a census that changes nothing is worth nothing even where the menu holds a better
    # plan than the OCP's over its scenarios.
    now, _ = best(belief.weights)

    def given(o: int, k: int, j: int) -> tuple[np.ndarray, float, float]:
        """Outcome o's posterior after k probe cages and K j - k on the plan, and its
        value to a later cage (risk measure, mean egg mass)."""
        lw = belief.log_weights + on_plan[o, K * j - k]
        if k:
            lw = lw + on_probe[o, k - 1]
        lw[rows[o]] = -np.inf
        lw = lw - logsumexp(lw)
        after = np.exp(lw)
        choice, risks = best(after)
        return lw, risks[now] - risks[choice], float(
            after @ (valuation.egg_mass_mg[:, choice] - valuation.egg_mass_mg[:, now]))

    n = len(rows)
    gain, gain_mg, information = (np.zeros((n, k_max)) for _ in range(3))
    for o in range(n):
        for j in range(1, H + 1):
            # The value falls with j; past the lookahead each cycle gets the last one's.
            share = (1 if j < H else L - H + 1) / L
            base_lw, base, base_mg = given(o, 0, j)
            for k in range(1, k_max + 1):
                lw, value, value_mg = given(o, k, j)
                gain[o, k - 1] += share * (value - base)
                gain_mg[o, k - 1] += share * (value_mg - base_mg)
                if j == 1:
                    after = np.exp(lw)
                    positive = after > 0
                    information[o, k - 1] = float(after[positive] @ (lw[positive]
                                                                     - base_lw[positive]))
    return {"objective": [mean_ci(gain[:, k]).as_dict() for k in range(k_max)],
            "egg_mass_mg": [mean_ci(gain_mg[:, k]).as_dict() for k in range(k_max)],
            "information_nats": [float(information[:, k].mean()) for k in range(k_max)]}


@dataclass(frozen=True)
class Decision:
    """A cycle's K schedules and, per cage, why (``season.json``'s ``cages``), with the
    plan to run, the probes weighed (dual, design-then-plan) and the cycle's numbers."""

    schedules: tuple[Schedule, ...]
    cages: tuple[dict, ...]
    plan: Schedule
    probes: tuple[dict, ...] = ()


def plan_to_run(belief: Belief, settings: SeasonDecision, params: ParameterSet, seed,
                start: Schedule | None) -> Schedule:
    """The OCP's plan over ``scenarios`` new cages of the season's posterior (drawn by the
    weights), from the last cycle's plan and the default starts."""
    draws = belief.resample(settings.scenarios, [*seed, 1]).with_cage_effects(
        np.random.default_rng([*seed, 2]).standard_normal(settings.scenarios), belief.draws.source)
    theta = draws.theta(params, settings.cage.cage())
    starts = default_starts(settings.ocp.n_days)
    return optimize(theta, settings.ocp, starts if start is None else (start, *starts)).schedule


def decide(policy: str, belief: Belief, settings: SeasonDecision, params: ParameterSet,
           cycle: int, cycles_left: int, previous: Schedule | None,
           first_plan: Schedule | None) -> Decision:
    """The K schedules of cycle ``cycle`` (0 first) with ``cycles_left`` cycles to go, this
    one included (the module docstring's policies); ``previous`` is the last cycle's plan
    (a warm start), ``first_plan`` the season's first (plan-once's)."""
    if policy not in POLICIES:
        raise InputError(f"unknown policy '{policy}' (one of {', '.join(POLICIES)})")
    seed = cycle_seed(settings.seed, cycle)
    K, w = settings.cages, belief.weights
    if policy == "plan-once" and first_plan is not None:
        plan = first_plan
    elif policy == "thompson":
        plan = previous or Schedule.benchmark(settings.ocp.n_days)
    else:
        plan = plan_to_run(belief, settings, params, seed, previous)
    if policy == "thompson":
        schedules, reasons = _thompson(belief, settings, params, seed, plan)
        valuation = Valuation.of(belief, list(schedules), settings, params, seed)
        cages = tuple({"role": "thompson", "reason": reason} | _expected(valuation, w, k)
                      for k, reason in enumerate(reasons))
        return Decision(schedules, cages, schedules[0])
    shifts = settings.menu_shifts_c
    menu = [shifted(plan, s) for s in shifts]
    valuation = Valuation.of(belief, menu, settings, params, seed)
    probes: list[dict] = []
    n_probe, probe_at = 0, None
    future = K * (cycles_left - 1)
    learning = policy == "dual" or (policy == "design-then-plan" and cycle == 0)
    if learning and (future > 0 or policy == "design-then-plan"):
        # The eggs a probe cage does not give, in the risk measure its value is in (the
        # mean would call a warmer probe than the CVaR plan a gain).
        risks = valuation.risks(w, settings.ocp)
        outcomes = Outcomes.of(belief, menu[0], settings, params, [*seed, 3],
                               cycles_left - 1)
        for shift in settings.probe_shifts_c:
            p = shifts.index(shift)
            value = probe_values(belief, menu[p], outcomes, valuation, settings, params,
                                 [*seed, 6, p])
            cost = risks[p] - risks[0]
            nets = [future * v["mean"] - (k + 1) * cost
                    for k, v in enumerate(value["objective"])]
            probes.append({"shift_c": shift, "value_per_later_cage": value,
                           "cost_per_cage_objective": float(cost),
                           "cost_per_cage_egg_mass_mg": float(
                               w @ (valuation.egg_mass_mg[:, 0] - valuation.egg_mass_mg[:, p])),
                           "net_objective": nets})
        if policy == "design-then-plan":
            best = max(probes, key=lambda r: r["value_per_later_cage"]["objective"][0]["mean"])
            n_probe, probe_at = 1, best
        else:
            # A probe leaves at least one cage on the plan (a single cage may probe).
            k_best = [(net, k + 1, r) for r in probes for k, net in enumerate(r["net_objective"])
                      if k + 1 < K or (K == 1 and k == 0)]
            if k_best:
                net, k, r = max(k_best, key=lambda t: t[0])
                if net > 0:
                    n_probe, probe_at = k, r
    schedules, cages = [], []
    for k in range(K):
        if k < n_probe:
            p = shifts.index(probe_at["shift_c"])
            value = probe_at["value_per_later_cage"]
            worth = future * value["egg_mass_mg"][n_probe - 1]["mean"]
            costs = n_probe * probe_at["cost_per_cage_egg_mass_mg"]
            net = probe_at["net_objective"][n_probe - 1]
            reason = (f"probe: the plan {probe_at['shift_c']:+g} C; the censuses of its "
                      f"{n_probe} cage(s) are worth {worth:.1f} mg over the {future} later "
                      f"cages against {costs:.1f} mg they cost (net {net:+.3g} in the plan's "
                      "risk measure, by which it is chosen)"
                      if policy == "dual" else
                      f"the experiment cage: the probe of the largest value of information "
                      f"(the plan {probe_at['shift_c']:+g} C)")
            record = {"role": "probe", "shift_c": probe_at["shift_c"], "reason": reason,
                      "information_nats": value["information_nats"][n_probe - 1],
                      "value_for_later_cages_objective": future
                      * value["objective"][n_probe - 1]["mean"] / n_probe,
                      "value_for_later_cages_egg_mass_mg": future
                      * value["egg_mass_mg"][n_probe - 1]["mean"] / n_probe}
        else:
            p = 0
            reason = {"plan-once": "the season's first plan (plan-once never updates)",
                      "passive": "the plan to run for the posterior so far",
                      }.get(policy, "the plan to run" + (
                          "; no probe's value for the later cages exceeds its cost"
                          if policy == "dual" and n_probe == 0 else ""))
            record = {"role": "plan", "reason": reason, "information_nats": None,
                      "value_for_later_cages_objective": 0.0,
                      "value_for_later_cages_egg_mass_mg": 0.0}
        schedules.append(menu[p])
        cages.append(record | _expected(valuation, w, p))
    return Decision(tuple(schedules), tuple(cages), plan, tuple(probes))


def _expected(valuation: Valuation, weights: np.ndarray, p: int) -> dict:
    return {"expected_egg_mass_mg": valuation.band(weights, p),
            "expected_objective": float(weights @ valuation.objective[:, p])}


def _thompson(belief: Belief, settings: SeasonDecision, params: ParameterSet, seed,
              start: Schedule) -> tuple[tuple[Schedule, ...], list[str]]:
    """Each cage's schedule: the mean-mode plan over ``scenarios`` new cages of one draw of
    the season's posterior (drawn by the weights)."""
    rng = np.random.default_rng([*seed, 4])
    rows = rng.choice(len(belief.draws), settings.cages, p=belief.weights)
    ocp, cage = replace(settings.ocp, mode="mean"), settings.cage.cage()
    schedules = []
    for row in rows:
        cages = belief.draws.subset(np.full(settings.scenarios, row)).with_cage_effects(
            rng.standard_normal(settings.scenarios), belief.draws.source)
        schedules.append(optimize(cages.theta(params, cage), ocp,
                                  (start, Schedule.benchmark(ocp.n_days))).schedule)
    return tuple(schedules), [f"planned for posterior draw {row} (Thompson sampling)"
                              for row in rows]


def next_cycle_census(decision: Decision, settings: SeasonDecision, cycle: int,
                      census: CensusData) -> CensusData:
    """The cycle's cages as census sheets (names new to ``census``; climate, feed and N0
    filled, the observation cells blank)."""
    taken = {e.name for e in census}
    cage = settings.cage.cage()
    experiments = []
    for k, schedule in enumerate(decision.schedules):
        name = cage_name(cycle, k)
        if name in taken:
            raise InputError(f"the census already has a cage '{name}': is this cycle "
                             "decided twice? (pass --from the last season folder)",
                             census.source)
        blank = np.full(schedule.n_days + 1, np.nan)
        experiments.append(Experiment(name, cage, schedule, blank, blank.copy(), blank.copy()))
    return CensusData(tuple(experiments), (
        f"season cycle {cycle}: {len(experiments)} production cages by bsf-robust season next",
        "fill in egg_mass_mg each day (and the live counts where kept), append to the "
        "census and call season next --from this folder"))


# -- seasons in known worlds -----------------------------------------------------------------


@dataclass(frozen=True)
class SeasonWorld:
    """One world of a season study: the truth's parameters (a population: each cage its own
    effect on k_ovi, sd ``cage_sd``), its observation noise, its best plan (the oracle) and
    the judge's new cages of it."""

    index: int
    theta: np.ndarray
    cage_sd: float
    noise: ObservationNoise
    oracle: Schedule
    judge_theta: np.ndarray
    wide: bool

    def judged(self, schedule: Schedule) -> float:
        """The truth's mean final egg mass of a new cage under ``schedule`` (the judge's
        cages: the same for every schedule, paired)."""
        states = BatchSimulator(schedule.n_days).run(self.judge_theta, schedule)
        return float(states[:, -1, EGG].mean())

    def census(self, schedule: Schedule, name: str, settings: SeasonDecision, seed: int,
               cycle: int, k: int) -> Experiment:
        """The census of cage k of ``cycle``: its effect and noise drawn from the stream of
        (seed, world, cycle, cage) alone, whatever the policy (common random numbers)."""
        rng = np.random.default_rng([seed, 33, self.index, cycle, k])
        theta = self.theta.copy()
        theta[THETA_INDEX[CAGE_EFFECT_ON]] *= np.exp(self.cage_sd * rng.standard_normal())
        levels = measure(BatchSimulator(schedule.n_days).run(theta[None, :], schedule))[0]
        observed = ExperimentDesign(name, settings.cage.cage(), schedule,
                                    record=settings.record).kept(self.noise.sample(levels, rng))
        return Experiment(name, settings.cage.cage(), schedule, *observed.T)


def season_worlds(centre: ParameterSet, cage_sd: float, noise: ObservationNoise,
                  belief: Belief, params: ParameterSet, n: int, spread: float,
                  wide_share: float, wide_spread: float, settings: SeasonDecision,
                  seed: int, oracle_cages: int) -> list[SeasonWorld]:
    """``n`` truths around ``centre``: each the centre plus ``spread`` times a draw's
    deviation from the season's first posterior's mean (wider than that posterior, its
    correlations kept), the last ``wide_share`` of them ``wide_spread`` times; draws whose
    curves the model cannot run are passed over. Each with its oracle (the mean-mode plan
    over ``oracle_cages`` new cages of it, from the default starts and the season's first
    plan, which every policy runs first: IPOPT's optimum from the default starts alone was
    up to 1 % below the policies' plans on the judge's cages) and 400 judge cages."""
    rng = np.random.default_rng([seed, 34])
    starts = (plan_to_run(belief, settings, params, cycle_seed(settings.seed, 0), None),
              *default_starts(settings.ocp.n_days))
    w, names = belief.weights, belief.draws.names
    # Temperatures move by degrees, rates and scales (the limbs' widths dT too, lognormal
    # in the prior) by factors: they stay positive.
    additive = np.array([name.startswith("T_") for name in names])
    values = np.where(additive, belief.draws.values, np.log(np.abs(belief.draws.values)))
    mean = w @ values
    base = centre.theta(settings.cage.cage())
    at = [THETA_INDEX[name] for name in names]
    n_wide = round(wide_share * n)
    worlds, tried = [], 0
    while len(worlds) < n:
        tried += 1
        if tried > 50 * n:
            raise NumericalError("no runnable truth found around the world file")
        wide = len(worlds) >= n - n_wide
        step = (wide_spread if wide else spread) * (values[rng.choice(len(w), p=w)] - mean)
        theta = base.copy()
        theta[at] = np.where(additive, base[at] + step, base[at] * np.exp(step))
        if not ParameterDraws(names, theta[at][None, :], "truth").valid(centre)[0]:
            continue
        m = len(worlds)
        cages = np.tile(theta, (oracle_cages + 400, 1))
        z = np.random.default_rng([seed, 35, m]).standard_normal(oracle_cages + 400)
        cages[:, THETA_INDEX[CAGE_EFFECT_ON]] *= np.exp(cage_sd * z)
        oracle = optimize(cages[:oracle_cages], replace(settings.ocp, mode="mean"),
                          starts).schedule
        worlds.append(SeasonWorld(m, theta, cage_sd, noise, oracle, cages[oracle_cages:],
                                  wide))
    return worlds


def run_season(world: SeasonWorld, policy: str, first: Belief, census: CensusData,
               settings: SeasonDecision, params: ParameterSet,
               calibration: CalibrationSettings, cycles: int) -> dict:
    """One policy's season in one world: each cycle decided (:func:`decide`), its cages
    run in the truth (:meth:`SeasonWorld.census`), the posterior updated with them (not
    under plan-once, nor after the last cycle), every cage judged against the oracle on the
    judge's cages."""
    oracle = world.judged(world.oracle)
    belief, previous, first_plan = first, None, None
    rows = []
    for cycle in range(cycles):
        decision = decide(policy, belief, settings, params, cycle, cycles - cycle, previous,
                          first_plan)
        previous = decision.plan
        first_plan = decision.plan if first_plan is None else first_plan
        judged = [world.judged(u) for u in decision.schedules]
        new = tuple(world.census(u, cage_name(cycle, k), settings, settings.seed, cycle, k)
                    for k, u in enumerate(decision.schedules))
        census = CensusData((*census.experiments, *new), census.provenance, census.source)
        update = {"method": "none"}
        # After the last cycle no decision is left to use what its cages teach.
        if policy != "plan-once" and cycle < cycles - 1:
            belief, update = belief.updated(census, settings, params, calibration,
                                            settings.seed * 1000 + cycle)
        rows.append({"cycle": cycle, "egg_mass_mg": judged,
                     "ratio_to_oracle": float(np.mean(judged) / oracle),
                     "probes": sum(c["role"] == "probe" for c in decision.cages),
                     "schedules": [{"temperature_c": u.temperature_c.tolist(),
                                    "light_h": u.light_h.tolist()} for u in decision.schedules],
                     "update": update, "ess": belief.ess})
    eggs = np.array([r["egg_mass_mg"] for r in rows])
    return {"world": world.index, "policy": policy, "wide": world.wide,
            "oracle_egg_mass_mg": oracle, "cycles": rows,
            "share_of_oracle": float(eggs.mean() / oracle),
            "refits": belief.refits, "updates": belief.updates}


def summarise(results: list[dict], policies: tuple[str, ...], cycles: int) -> dict:
    """The study's figures (``season.json``): per policy the cumulative regret (1 - its
    share of the oracle's eggs) with its 95 % CI over worlds, eggs per cycle x the oracle's,
    the cycles to within 2 % of the oracle; dual against each other policy paired by world
    (the share of plan-once's regret it closes, its regret against the others'), and its
    safety: the worst decile of its season against plan-once's."""
    by = {p: sorted((r for r in results if r["policy"] == p), key=lambda r: r["world"])
          for p in policies}
    worlds = {p: [r["world"] for r in rows] for p, rows in by.items()}
    if len({tuple(w) for w in worlds.values()}) != 1:
        # The CIs pair the policies by world: a missing season would pair other worlds.
        raise NumericalError(f"the policies' seasons cover different worlds: {worlds}")
    regret = {p: np.array([1 - r["share_of_oracle"] for r in rows]) for p, rows in by.items()}
    ratio = {p: np.array([[c["ratio_to_oracle"] for c in r["cycles"]] for r in rows])
             for p, rows in by.items()}
    out = {"worlds": len(next(iter(by.values()))), "cycles": cycles, "policies": {}}
    for p in policies:
        within = [next((c for c in range(cycles) if (row[c:] >= 0.98).all()), None)
                  for row in ratio[p]]
        out["policies"][p] = {
            "cumulative_regret": mean_ci(regret[p]).as_dict(),
            "ratio_to_oracle_per_cycle": ratio[p].mean(axis=0).tolist(),
            "cycles_to_within_2_percent": within,
            "share_within_2_percent_from_cycle_5": float(np.mean(
                (ratio[p][:, 4:] >= 0.98).all(axis=1))) if cycles > 4 else None,
            "probes_per_cycle": np.mean([[c["probes"] for c in r["cycles"]] for r in by[p]],
                                        axis=0).tolist(),
            "refits": int(sum(r["refits"] for r in by[p])),
        }
    if "dual" in policies:
        dual = regret["dual"]
        paired = {}
        for p in policies:
            if p == "dual":
                continue
            diff = regret[p] - dual
            paired[p] = {"regret_difference": mean_ci(diff).as_dict(),
                         "relative": float(diff.mean() / regret[p].mean())
                         if regret[p].mean() > 0 else None}
        out["dual_against"] = paired
        if "plan-once" in policies:
            once = np.array([r["share_of_oracle"] for r in by["plan-once"]])
            own = np.array([r["share_of_oracle"] for r in by["dual"]])
            change = own / once - 1
            out["safety"] = {"worst_world": float(change.min()),
                             "decile_10": float(np.quantile(change, 0.1)),
                             "worlds_below_1_percent": int((change < -0.01).sum())}
    return out
