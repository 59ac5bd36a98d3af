"""The main job: data check -> calibration -> sensitivity -> nominal + robust optimisation ->
out-of-sample evaluation -> report, reusing fresh artefacts.

Each step runs one ``bsf-robust`` command into its own folder of the run directory and then
writes ``manifest.json``: a key (hash of the command, the package version and the manifests or
files it reads) and the SHA-256 of every file it wrote. A step is reused only if its key is
unchanged and every file still has its recorded hash; a corrupt or stale artefact is rebuilt,
never silently used. A failed step stops the pipeline with the step named; the steps before
it, and the failed step's previous outputs, stay as they were (outputs are atomic).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from . import __version__
from .errors import InputError, NumericalError
from .io import atomic_write_text

MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Step:
    """One pipeline step: a folder, the CLI arguments that fill it, and what it reads."""

    name: str
    args: tuple[str, ...]
    reads: tuple[str, ...] = ()  # files (data) or earlier step names


def pipeline_steps(run: Path, data: Path, reports: Path, quick: bool, seed: int) -> list[Step]:
    """The steps of ``bsf-robust all`` with their settings (quick: minutes; default: more)."""
    draws, tune, chains = (150, 150, 2) if quick else (1000, 1000, 4)
    sobol_n = "256" if quick else "1024"
    scenarios = "30" if quick else "100"
    eval_draws = ["--draws", "400"] if quick else []
    evpi = "5" if quick else "20"
    post = str(run / "calibrate")
    return [
        Step("data", ("fit", "--data", str(data), "--out", str(run / "data"), "--starts", "1",
                      "--parameters", "k_ovi,gamma_f,gamma_m"), (str(data),)),
        Step("calibrate", ("calibrate", "--data", str(data), "--out", post, "--draws",
                           str(draws), "--tune", str(tune), "--chains", str(chains), "--seed",
                           str(seed), "--no-progress"), (str(data),)),
        Step("sensitivity", ("sensitivity", "--method", "sobol", "--n", sobol_n, "--out",
                             str(run / "sensitivity"), "--seed", str(seed))),
        Step("nominal", ("optimize", "--mode", "nominal", "--out", str(run / "nominal"))),
        Step("mean", ("optimize", "--mode", "mean", "--posterior", post, "--scenarios",
                      scenarios, "--seed", str(seed), "--out", str(run / "mean")),
             ("calibrate",)),
        Step("cvar", ("optimize", "--mode", "cvar", "--alpha", "0.1", "--posterior", post,
                      "--scenarios", scenarios, "--seed", str(seed + 1), "--out",
                      str(run / "cvar")), ("calibrate",)),
        Step("evaluate", ("evaluate", "--schedule", str(run / "nominal" / "schedule.csv"),
                          "--schedule", str(run / "mean" / "schedule.csv"), "--schedule",
                          str(run / "cvar" / "schedule.csv"), "--posterior", post,
                          "--evpi-draws", evpi, "--seed", str(seed), *eval_draws, "--out",
                          str(run / "evaluate")), ("calibrate", "nominal", "mean", "cvar")),
        Step("report", ("report", "--run", str(run), "--out", str(reports)),
             ("data", "calibrate", "sensitivity", "nominal", "mean", "cvar", "evaluate")),
    ]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): _sha256(p) for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != MANIFEST}


def _key(step: Step, run: Path) -> str:
    parts = [__version__, *step.args]
    for item in step.reads:
        manifest = run / item / MANIFEST
        if manifest.exists():
            parts.append(manifest.read_text())
        elif Path(item).is_file():
            parts.append(_sha256(Path(item)))
        else:
            parts.append(f"missing:{item}")
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


def step_folder(step: Step, run: Path, reports: Path) -> Path:
    return reports if step.name == "report" else run / step.name


def freshness(step: Step, run: Path, reports: Path) -> tuple[bool, str]:
    """(reusable, why) for a step's existing artefacts."""
    folder = step_folder(step, run, reports)
    manifest_path = folder / MANIFEST
    if not manifest_path.exists():
        return False, "no artefacts yet"
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError:
        return False, "unreadable manifest"
    if manifest.get("key") != _key(step, run):
        return False, "inputs or settings changed"
    for name, digest in manifest.get("files", {}).items():
        path = folder / name
        if not path.exists():
            return False, f"missing artefact {name}"
        if _sha256(path) != digest:
            return False, f"corrupt artefact {name} (hash mismatch)"
    return True, "fresh"


def run_pipeline(run: Path, data: Path, reports: Path, quick: bool = False, seed: int = 0,
                 runner: Callable[[list[str]], int] | None = None,
                 log: Callable[[str], None] | None = None) -> dict[str, str]:
    """Run every step that is not fresh; returns step -> 'reused' | 'ran'."""
    from .cli import main as cli_main

    runner = runner or cli_main
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    steps = pipeline_steps(run, data, reports, quick, seed)
    outcome = {}
    for number, step in enumerate(steps, start=1):
        prefix = f"[{number}/{len(steps)}] {step.name}"
        fresh, why = freshness(step, run, reports)
        if fresh:
            log(f"{prefix}: reused (fresh artefacts)")
            outcome[step.name] = "reused"
            continue
        log(f"{prefix}: running ({why}) ...")
        clock = time.perf_counter()
        code = runner(list(step.args))
        if code != 0:
            error = InputError if code == 2 else NumericalError
            raise error(f"pipeline stopped at step '{step.name}' (exit code {code}); earlier "
                        "artefacts are intact")
        folder = step_folder(step, run, reports)
        atomic_write_text(folder / MANIFEST, json.dumps(
            {"step": step.name, "key": _key(step, run), "args": list(step.args),
             "files": _files(folder), "seconds": time.perf_counter() - clock}, indent=2))
        log(f"{prefix}: done in {time.perf_counter() - clock:.0f} s")
        outcome[step.name] = "ran"
    return outcome
