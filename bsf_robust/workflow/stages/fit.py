"""The data check and least squares stage (the paper's lsqcurvefit step)."""


from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from ...core.errors import InputError
from ...core.parallel import Execution
from ...core.progress import Progress
from ...core.settings import Settings, group, option, to_dict
from ...model.census import CensusData
from ...model.equations import (
    DYNAMIC_PARAMETER_NAMES,
    LOGAN_CURVES,
)
from ...model.parameters import ParameterSet
from ..artefacts import Artefact, Manifest
from ..plots import (
    plot_census_fit,
    plot_curve_fit,
    plot_fit_residuals,
    png,
)


@dataclass(frozen=True)
class FitSettings(Settings):
    """Least-squares identification (the paper's lsqcurvefit step)."""

    parameters: tuple[str, ...] = option(DYNAMIC_PARAMETER_NAMES, "comma-separated dynamic "
                                         "parameters to fit to a census", metavar="NAMES")
    starts: int = option(4, "multistart: number of starting points", minimum=1)
    seed: int = option(0, "seed of the multistart points")
    curve: str | None = option(None, "which Logan-10 curve temperature response data "
                               "describe (needed for temperature_c,response data)",
                               choices=LOGAN_CURVES)
    execution: Execution = group(Execution, "execution (multistarts)")


@dataclass(frozen=True, eq=False)
class FitArtefact(Artefact):
    """A census fit: estimates, goodness of fit and the fitted parameter set."""

    STAGE = "fit"
    FILES = (("report", "fit_report.json"), ("parameters_toml", "parameters.toml"))
    report: dict
    parameters_toml: str

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        rows = ["parameter,initial,estimate,standard_error,relative_se"]
        rows += [f"{n},{p['initial']:.6g},{p['estimate']:.6g},{p['standard_error']:.6g},"
                 f"{p['relative_se']:.4g}" for n, p in self.report["parameters"].items()]
        (out / "estimates.csv").write_text("\n".join(rows) + "\n")


def run_fit(settings: FitSettings, census: CensusData, params: ParameterSet,
            provenance: dict[str, str], progress: Progress = None) -> FitArtefact:
    from ...inference.fit import fit_census

    fit = fit_census(census, settings.parameters, params, starts=settings.starts,
                     seed=settings.seed, progress=progress, execution=settings.execution)
    report = fit.to_dict() | {"data": census.source, "seed": settings.seed,
                              "starts": settings.starts}
    title = f"least-squares fit to {Path(census.source or 'census').name}"
    figures = {"fit_trajectories.png": png(plot_census_fit, census, fit.predictions,
                                           title=title),
               "fit_residuals.png": png(plot_fit_residuals, census, fit.predictions)}
    return FitArtefact(Manifest("fit", to_dict(settings), provenance), figures, report,
                       fit.parameters(params).to_toml())


@dataclass(frozen=True, eq=False)
class CurveFitArtefact(Artefact):
    """A Logan-10 or light-curve fit to response data."""

    STAGE = "curve-fit"
    FILES = (("report", "curve_fit.json"), ("parameters_toml", "parameters.toml"))
    report: dict
    parameters_toml: str


def run_curve_fit(settings: FitSettings, data, params: ParameterSet,
                  provenance: dict[str, str]) -> CurveFitArtefact:
    from ...inference.fit import fit_light_curve, fit_logan_curve

    if data.variable == "temperature_c":
        if settings.curve is None:
            raise InputError("temperature response data need --curve energy|stage|egg",
                             data.source)
        result = fit_logan_curve(data, params.curve(settings.curve))
        fitted = replace(params, **{f"logan_{settings.curve}": result.curve})
    else:
        result = fit_light_curve(data, params.light)
        fitted = replace(params, light=result.curve)
    return CurveFitArtefact(Manifest("curve-fit", to_dict(settings), provenance),
                            {"curve_fit.png": png(plot_curve_fit, result)}, result.to_dict(),
                            fitted.validate().to_toml())
