"""Parameter sets: the paper's Tables I-III as typed, documented structures, TOML in and out.

A :class:`ParameterSet` plus a :class:`Cage` (feed, start counts) gives the numeric vector theta
that the model function takes as input (:data:`bsf_robust.model.equations.THETA_NAMES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import tomli_w

from ..core.errors import InputError
from ..core.io import atomic_write_text, read_toml, toml_number
from ..core.settings import Settings, option
from .equations import (
    DYNAMIC_PARAMETER_NAMES,
    GUARD_TEMPERATURES_C,
    LOGAN_CURVES,
    LOGAN_FIELDS,
    N_THETA,
    THETA_INDEX,
    THETA_NAMES,
    light_factor,
    logan10,
    logan_denominator,
)

FEEDS: tuple[str, ...] = ("none", "water", "agar", "milk")

_T3 = "Kobelski et al., Table III (fitted to Nakamura 2016), rate at 25 C"
_T1 = "Kobelski et al., Table I (fitted to Chia 2018)"
_T2_FEED = "Kobelski et al., Table II (fitted to Bertinetti 2019)"
_T2_LIGHT = "Kobelski et al., Table II (fitted to Hoc 2019)"


def _p(unit: str, source: str, doc: str):
    return field(metadata={"unit": unit, "source": source, "doc": doc})


@dataclass(frozen=True)
class StageRates:
    """Transition rates between life stages at 25 C, Table III (Eqs. 11-20)."""

    k1: float = _p("1/d", _T3, "female young -> active")
    k2: float = _p("1/d", _T3, "male young -> active")
    k3: float = _p("1/d", _T3, "active pair -> mating (times r_L, per N_m0)")
    k4: float = _p("1/d", _T3, "mating -> fertilised female + old male")
    k5: float = _p("1/d", _T3, "fertilised -> old female (end of oviposition)")
    k_ovi: float = _p("mg/(female d)", _T3, "egg mass laid per fertilised female, Eq. (21)")


@dataclass(frozen=True)
class EnergyRates:
    """Energy reserve use, Table III (Eqs. 9-10). Energy is unitless: 1 per fly at emergence."""

    eps_f: float = _p("1/mg", _T3, "female reserve cost per mg eggs (before feed/temperature)")
    eps_m: float = _p("1/d", _T3, "male reserve cost per mating pair and day")
    beta_f: float = _p("1/d", _T3, "female maintenance drain")
    beta_m: float = _p("1/d", _T3, "male maintenance drain")
    gamma_f: float = _p("1/d", _T3, "female ageing/stress drain, times mu_f")
    gamma_m: float = _p("1/d", _T3, "male ageing/stress drain, times mu_m")


@dataclass(frozen=True)
class LoganCurve:
    """Logan-10 temperature response, Eqs. (1)-(2), Table I."""

    alpha: float = _p("-", _T1, "maximum observed process rate")
    k_L: float = _p("-", _T1, "(alpha - k_base) / k_base")
    p: float = _p("1/C", _T1, "temperature sensitivity")
    T_let: float = _p("C", _T1, "lethal maximum temperature")
    T_R: float = _p("C", _T1, "reference temperature")
    dT: float = _p("C", _T1, "width of the high-temperature boundary layer")

    def __call__(self, temperature_c):
        return logan10(temperature_c, self.alpha, self.k_L, self.p, self.T_let, self.T_R, self.dT)

    def min_denominator(self) -> float:
        """Smallest denominator of Eq. (1) on the guard grid; must be > 0 (SPEC section 2)."""
        return float(np.min(logan_denominator(GUARD_TEMPERATURES_C, self.k_L, self.p,
                                              self.T_let, self.T_R, self.dT)))


@dataclass(frozen=True)
class LightCurve:
    """Light response of partner finding, Eq. (3), Table II."""

    a1: float = _p("-", _T2_LIGHT, "saturation level")
    a2: float = _p("1/h", _T2_LIGHT, "rate of saturation in light hours")

    def __call__(self, light_h):
        return light_factor(light_h, self.a1, self.a2)


@dataclass(frozen=True)
class FeedFactors:
    """Feed effects on energy use and egg production, Table II (Eqs. 9, 21)."""

    k_fed1_f: float = _p("-", _T2_FEED, "female maintenance multiplier")
    k_fed1_m: float = _p("-", _T2_FEED, "male maintenance multiplier")
    k_fed2: float = _p("-", _T2_FEED, "egg production multiplier")


@dataclass(frozen=True)
class Cage:
    """One breeding cage: feed offered and pupae per sex at set-up (SPEC default N0 = 500)."""

    feed: str = "water"
    n_female_0: float = 500.0
    n_male_0: float = 500.0

    def __post_init__(self):
        if self.feed not in FEEDS:
            raise InputError(f"unknown feed '{self.feed}' (expected one of {', '.join(FEEDS)})")
        if not (self.n_female_0 > 0 and self.n_male_0 > 0):
            raise InputError(f"start counts must be positive, got N0 = {self.n_female_0}, "
                             f"{self.n_male_0}")


@dataclass(frozen=True)
class CageOptions(Settings):
    """The cage a command plans or simulates for (the shared ``--feed``/``--n0`` options)."""

    feed: str = option("water", "liquid offered in the cage (water as in the benchmark)",
                       choices=FEEDS)
    n0: float = option(500.0, "pupae per sex at set-up", above=0.0, metavar="N")

    def cage(self) -> Cage:
        return Cage(feed=self.feed, n_female_0=self.n0, n_male_0=self.n0)


@dataclass(frozen=True)
class ParameterSet:
    """All model parameters: Tables I-III plus the stage-rate reference temperature."""

    stage_rates: StageRates
    energy: EnergyRates
    logan_energy: LoganCurve
    logan_stage: LoganCurve
    logan_egg: LoganCurve
    light: LightCurve
    feeds: dict[str, FeedFactors]
    T_ref_stage: float = 25.0

    def theta(self, cage: Cage = Cage()) -> np.ndarray:
        """The model's parameter vector for this cage, ordered as :data:`THETA_NAMES`."""
        values = self.dynamic() | {
            f"{f}_{c}": getattr(self.curve(c), f) for c in LOGAN_CURVES for f in LOGAN_FIELDS
        }
        values |= {"a1": self.light.a1, "a2": self.light.a2, "T_ref_stage": self.T_ref_stage,
                   "n_female_0": cage.n_female_0, "n_male_0": cage.n_male_0}
        feed = self.feeds[cage.feed]
        values |= {f.name: getattr(feed, f.name) for f in fields(FeedFactors)}
        return np.array([values[name] for name in THETA_NAMES], dtype=float)

    def curve(self, name: str) -> LoganCurve:
        return getattr(self, f"logan_{name}")

    def dynamic(self) -> dict[str, float]:
        """The 12 dynamic parameters of Table III by name."""
        groups = (self.stage_rates, self.energy)
        return {f.name: getattr(g, f.name) for g in groups for f in fields(g)}

    def with_dynamic(self, **values: float) -> ParameterSet:
        """A copy with some of the 12 dynamic parameters replaced."""
        unknown = set(values) - set(DYNAMIC_PARAMETER_NAMES)
        if unknown:
            raise InputError(f"unknown dynamic parameter(s): {', '.join(sorted(unknown))}")
        stage = {k: v for k, v in values.items() if k in StageRates.__dataclass_fields__}
        energy = {k: v for k, v in values.items() if k in EnergyRates.__dataclass_fields__}
        return replace(self, stage_rates=replace(self.stage_rates, **stage),
                       energy=replace(self.energy, **energy))

    def with_values(self, values: dict[str, float], file: str | None = None) -> ParameterSet:
        """A copy with parameters replaced by their theta names (rate constants, Logan-10
        fields as ``<field>_<curve>``, light ``a1``/``a2``), validated."""
        out = self
        for name, raw in values.items():
            value = toml_number(raw, name, file)
            field_, _, curve = name.rpartition("_")
            if name in DYNAMIC_PARAMETER_NAMES:
                out = out.with_dynamic(**{name: value})
            elif curve in LOGAN_CURVES and field_ in LOGAN_FIELDS:
                out = replace(out, **{f"logan_{curve}": replace(out.curve(curve),
                                                                **{field_: value})})
            elif name in ("a1", "a2"):
                out = replace(out, light=replace(out.light, **{name: value}))
            else:
                raise InputError(f"unknown parameter '{name}' (a rate constant, "
                                 "<field>_<curve> of a Logan curve, a1 or a2)", file)
        return out.validate(file)

    def logan_min_denominator(self) -> float:
        """Smallest Logan-10 denominator over all three curves on [15, 40] C (SPEC section 2).

        The denominator is a difference of near-equal terms; a perturbed curve may cross zero,
        which turns rates negative or infinite. Such sets must be rejected.
        """
        return min(self.curve(c).min_denominator() for c in LOGAN_CURVES)

    def validate(self, file: str | None = None) -> ParameterSet:
        """Reject non-finite, non-positive rates and Logan curves that are not positive."""
        for name, value in zip(THETA_NAMES, self.theta(), strict=True):
            if not np.isfinite(value):
                raise InputError(f"parameter {name} is not finite", file)
        for name, value in self.dynamic().items():
            if value < 0:
                raise InputError(f"parameter {name} must be >= 0, got {value}", file)
        for c in LOGAN_CURVES:
            if self.curve(c).min_denominator() <= 0:
                raise InputError(f"the {c} Logan-10 curve is not positive on 15-40 C (its "
                                 "denominator reaches 0)", file)
        return self

    # -- TOML ---------------------------------------------------------------------------------

    def to_toml(self) -> str:
        """TOML text, one table per group, every value with its unit and source (SPEC 3)."""
        doc: dict = {"T_ref_stage": _entry(self.T_ref_stage, "C", "SPEC section 2",
                                           "reference temperature of the stage rates")}
        for group in ("stage_rates", "energy", "light"):
            doc[group] = _group_entries(getattr(self, group))
        doc["logan"] = {c: _group_entries(self.curve(c)) for c in LOGAN_CURVES}
        doc["feeds"] = {name: _group_entries(f) for name, f in self.feeds.items()}
        return ("# bsf-robust parameter set (SPEC section 3): one table per group, each value\n"
                "# with its unit, source and meaning. Load with ParameterSet.load or --params.\n\n"
                + tomli_w.dumps(doc))

    def save(self, path: str | Path) -> None:
        atomic_write_text(Path(path), self.to_toml())

    @classmethod
    def load(cls, path: str | Path) -> ParameterSet:
        """Read a parameter TOML file; any problem is an :class:`InputError` naming the key."""
        return cls.from_dict(read_toml(path), str(path))

    @classmethod
    def from_dict(cls, doc: dict, file: str | None = None) -> ParameterSet:
        reader = _Reader(doc, file)
        logan = reader.table("logan")
        feeds = reader.table("feeds")
        missing = set(FEEDS) - set(feeds)
        if missing:
            raise InputError(f"[feeds] lacks {', '.join(sorted(missing))}", file)
        params = cls(
            stage_rates=reader.group(StageRates, "stage_rates", doc.get("stage_rates")),
            energy=reader.group(EnergyRates, "energy", doc.get("energy")),
            logan_energy=reader.group(LoganCurve, "logan.energy", logan.get("energy")),
            logan_stage=reader.group(LoganCurve, "logan.stage", logan.get("stage")),
            logan_egg=reader.group(LoganCurve, "logan.egg", logan.get("egg")),
            light=reader.group(LightCurve, "light", doc.get("light")),
            feeds={name: reader.group(FeedFactors, f"feeds.{name}", feeds[name]) for name in FEEDS},
            T_ref_stage=reader.value("T_ref_stage", doc.get("T_ref_stage")),
        )
        return params.validate(file)


def _entry(value: float, unit: str, source: str, doc: str) -> dict:
    return {"value": float(value), "unit": unit, "source": source, "doc": doc}


def _group_entries(group) -> dict:
    return {f.name: _entry(getattr(group, f.name), f.metadata["unit"], f.metadata["source"],
                           f.metadata["doc"]) for f in fields(group)}


@dataclass
class _Reader:
    """Pulls typed groups out of a TOML document with errors that name the key."""

    doc: dict
    file: str | None

    def table(self, key: str, doc: dict | None = None) -> dict:
        value = (self.doc if doc is None else doc).get(key)
        if not isinstance(value, dict):
            raise InputError(f"missing table [{key}]", self.file)
        return value

    def value(self, key: str, entry) -> float:
        raw = entry.get("value") if isinstance(entry, dict) else entry
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise InputError(f"{key} needs a numeric value, got {raw!r}", self.file)
        return float(raw)

    def group(self, cls, key: str, table):
        if not isinstance(table, dict):
            raise InputError(f"missing table [{key}]", self.file)
        names = [f.name for f in fields(cls)]
        unknown = set(table) - set(names)
        if unknown:
            raise InputError(f"unknown key(s) in [{key}]: {', '.join(sorted(unknown))}", self.file)
        missing = [n for n in names if n not in table]
        if missing:
            raise InputError(f"[{key}] lacks {', '.join(missing)}", self.file)
        return cls(**{n: self.value(f"{key}.{n}", table[n]) for n in names})


def paper_parameters() -> ParameterSet:
    """The paper's parameter set (Tables I-III), the default everywhere."""
    return ParameterSet(
        stage_rates=StageRates(k1=0.34, k2=0.35, k3=1.84, k4=0.3, k5=0.79, k_ovi=0.79),
        energy=EnergyRates(eps_f=0.0287, eps_m=0.0404, beta_f=1.22e-4, beta_m=9.25e-5,
                           gamma_f=0.3513, gamma_m=0.1773),
        logan_energy=LoganCurve(alpha=0.08, k_L=-0.9753, p=-0.0157, T_let=40, T_R=15, dT=10),
        logan_stage=LoganCurve(alpha=2.3823, k_L=-0.6729, p=-0.0329, T_let=40, T_R=15, dT=15),
        logan_egg=LoganCurve(alpha=0.511, k_L=-0.2342, p=-0.0824, T_let=40, T_R=20, dT=2),
        light=LightCurve(a1=1.8825, a2=0.3711),
        feeds={
            "none": FeedFactors(k_fed1_f=1.69, k_fed1_m=3.12, k_fed2=2.26),
            "water": FeedFactors(k_fed1_f=1.27, k_fed1_m=1.04, k_fed2=1.78),
            "agar": FeedFactors(k_fed1_f=1.0, k_fed1_m=1.0, k_fed2=3.03),
            "milk": FeedFactors(k_fed1_f=0.58, k_fed1_m=0.87, k_fed2=4.06),
        },
    )


def logan_denominators(theta: np.ndarray) -> np.ndarray:
    """Logan-10 denominators for a batch of parameter vectors.

    theta: (B, N_THETA). Returns (B, 3, len(GUARD_TEMPERATURES_C)) over the guard grid;
    :func:`positive_logan_mask` turns it into the accept/reject test for sampled sets.
    """
    theta = np.atleast_2d(theta)
    if theta.shape[1] != N_THETA:
        raise ValueError(f"theta needs {N_THETA} columns, got {theta.shape[1]}")

    def col(name):
        return theta[:, [THETA_INDEX[f"{name}_{c}"] for c in LOGAN_CURVES]][:, :, None]

    return logan_denominator(GUARD_TEMPERATURES_C[None, None, :], col("k_L"), col("p"),
                             col("T_let"), col("T_R"), col("dT"))


def positive_logan_mask(theta: np.ndarray) -> np.ndarray:
    """True for each parameter vector whose three Logan curves stay positive on [15, 40] C."""
    return np.all(logan_denominators(theta) > 0, axis=(1, 2))
