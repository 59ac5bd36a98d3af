"""Independent units of a study (closed-loop cages, ...) run serially, on local processes or
on a Dask cluster, through joblib; finished units are kept on disk so an interrupted study
resumes where it stopped.

``workers=1`` runs in this process; ``workers=N`` uses joblib's process pool (loky), and
``workers=0`` one process per core; ``scheduler=ADDRESS`` connects a
``dask.distributed.Client`` and runs the same calls through
joblib's ``dask`` backend (``pip install 'bsf-robust[cluster]'``). Every unit's result depends
only on its arguments (each carries its own seed), so all three give the same results.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .io import atomic_write_text, current_source
from .progress import steps
from .settings import Settings, option, to_dict


@dataclass(frozen=True)
class Execution(Settings):
    """Where a study's independent units run (their results do not depend on it)."""

    workers: int = option(1, "local processes for the independent units", minimum=1,
                          metavar="N")
    scheduler: str | None = option(None, "Dask scheduler address: run the units on that "
                                   "cluster", metavar="ADDRESS")

    @property
    def processes(self) -> int:
        """The local processes the units run on: ``workers``, or with 0 (the design
        study's default, :class:`bsf_robust.decisions.design.DesignExecution`) one per
        core of this machine."""
        return self.workers or os.cpu_count() or 1

    def unit_threads(self, threads: int) -> int:
        """Threads a unit's compiled functions map over: ``threads`` when the units run here;
        on local workers at most the cores each is left (2 workers x 2 threads on 2 cores: a
        design study of 192 units took 332 s, on 1 thread each 237 s, the same results to
        the digit); one on a cluster, whose workers' cores are not known here."""
        if self.scheduler is not None:
            return 1
        if self.processes == 1:
            return threads
        return max(1, min(threads, (os.cpu_count() or 1) // self.processes))


#: Serial, in this process.
SERIAL = Execution()


def run_units(fn: Callable[..., dict], units: Sequence[tuple[str, tuple]],
              execution: Execution = SERIAL, store: Path | None = None,
              progress: Callable[[str], None] | None = None) -> dict[str, dict]:
    """``{key: fn(*args)}`` for every ``(key, args)`` unit, JSON-serialisable results.

    With ``store`` each result is written to ``store/<key>.json`` as it arrives and units
    already there are not run again (resume after an interruption).
    """
    done: dict[str, dict] = {}
    if store is not None:
        store.mkdir(parents=True, exist_ok=True)
        for key, _ in units:
            path = store / f"{key}.json"
            if path.exists():
                done[key] = json.loads(path.read_text())
    todo = [(key, args) for key, args in units if key not in done]
    if progress and done:
        progress(f"resuming: {len(done)} of {len(units)} units already done")
    with steps(progress, len(todo), "units") as advance:
        for key, result in _results(fn, todo, execution.processes, execution.scheduler):
            done[key] = result
            if store is not None:
                atomic_write_text(store / f"{key}.json", json.dumps(result))
            advance(f"{len(done)}/{len(units)} units done ({key})")
    return {key: done[key] for key, _ in units}


def study_key(settings: Settings, *inputs: str) -> str:
    """Hash of what a study's units depend on: its settings but not where they run
    (``execution``), its ``inputs`` (texts) and the code, so that a unit finished by another
    version is never resumed into this one's results."""
    doc = {k: v for k, v in to_dict(settings).items() if k != "execution"}
    text = "\0".join((json.dumps(doc, sort_keys=True), *inputs, current_source()))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def partial_store(out: Path) -> Path:
    """Where a study's finished units wait until its artefact is written: ``<out>.partial``
    beside the output folder (the study keys a folder inside it by what its units depend
    on, so other settings or inputs start afresh)."""
    return out.parent / f"{out.name}.partial"


def discard_partial(out: Path) -> None:
    """Remove the units of ``out``'s study once its artefact is written."""
    shutil.rmtree(partial_store(out), ignore_errors=True)


def _keyed(fn: Callable[..., dict], key: str, args: tuple) -> tuple[str, dict]:
    return key, fn(*args)


def _results(fn, todo, workers: int, scheduler: str | None):
    if not todo:
        return
    if scheduler is None and workers <= 1:
        for key, args in todo:
            yield key, fn(*args)
        return
    from joblib import Parallel, delayed, parallel_config

    with _backend(scheduler) as backend, _exit_on_sigterm():
        with parallel_config(**backend):
            jobs = Parallel(n_jobs=-1 if scheduler else workers,
                            return_as="generator_unordered")
            yield from jobs(delayed(_keyed)(fn, key, args) for key, args in todo)


@contextlib.contextmanager
def _exit_on_sigterm():
    """SIGTERM (``kill``, a batch system's time limit) as SystemExit while units run, so
    joblib unwinds and ends its workers: killed outright, the parent left loky's workers
    computing the queued units for over an hour."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the abort
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


@contextlib.contextmanager
def _backend(scheduler: str | None):
    """joblib's backend settings: local processes, or a Dask client for ``scheduler``."""
    if scheduler is None:
        yield {"backend": "loky"}
        return
    try:
        from dask.distributed import Client
    except ImportError:
        raise InputError("--scheduler needs dask.distributed: pip install "
                         "'bsf-robust[cluster]'") from None
    try:
        client = Client(scheduler, timeout="10s")
    except OSError as err:
        raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
    with client:
        yield {"backend": "dask"}
