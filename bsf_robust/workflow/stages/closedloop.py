"""The closed-loop stage: a study of virtual cages (:mod:`bsf_robust.decisions.closedloop`)
as an artefact, ``closed_loop.json``, ``cages.csv`` and its figure."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ...core.progress import Progress
from ...core.settings import to_dict
from ...decisions.closedloop import POLICIES, ClosedLoopSettings, Truths, study
from ...inference.posterior import ParameterDraws
from ...model.observation import NoiseDraws
from ...model.parameters import ParameterSet
from ..artefacts import Artefact, Manifest
from ..plots import plot_closed_loop, png


@dataclass(frozen=True, eq=False)
class ClosedLoopArtefact(Artefact):
    """``closed_loop.json`` (summary), ``cages.csv`` (one row per cage) and a figure."""

    STAGE = "closed-loop"
    FILES = (("summary", "closed_loop.json"),)
    summary: dict
    cages: list = field(repr=False)

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        header = ["cage", "k_ovi", "replans", *(f"{p}_{q}" for p in POLICIES
                                                for q in ("egg_mass_mg", "objective"))]
        lines = [",".join(header)] + [",".join(
            [str(c["cage"]), f"{c['k_ovi']:.6g}", str(c["replans"]),
             *(f"{c[p][q]:.6g}" for p in POLICIES for q in ("egg_mass_mg", "objective"))])
            for c in self.cages]
        (out / "cages.csv").write_text("\n".join(lines) + "\n")


def closed_loop(settings: ClosedLoopSettings, draws: ParameterDraws,
                noise: NoiseDraws, params: ParameterSet, truths: Truths,
                provenance: dict[str, str], store: Path | None = None,
                progress: Progress = None) -> ClosedLoopArtefact:
    """Run the study (:func:`bsf_robust.decisions.closedloop.study`); ``store`` keeps
    finished cages."""
    summary, results = study(settings, draws, noise, params, truths, store, progress)
    figure = png(plot_closed_loop, results, POLICIES)
    return ClosedLoopArtefact(Manifest("closed-loop", to_dict(settings), provenance),
                              {"closed_loop.png": figure}, summary, results)
