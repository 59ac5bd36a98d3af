"""What the benchmark scripts share besides the package's worlds and judges
(:mod:`bsf_robust.workflow.worlds`): the checkout they measure and the one header of their
JSON files (benchmarks/README.md). The scripts import it as a module of this folder
(``from _common import ...``; ``python benchmarks/x.py`` puts the folder on the path) and
import no other script.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from functools import cache
from pathlib import Path

from bsf_robust.core.io import current_source

ROOT = Path(__file__).resolve().parents[1]


def this_tree() -> None:
    """Refuse to measure code other than this tree's: a benchmark run from another worktree
    with this one's virtual environment imports the editable install's package."""
    import bsf_robust

    here = Path(bsf_robust.__file__).resolve().parents[1]
    if here != ROOT:
        raise SystemExit(f"bsf_robust is imported from {here}, not {ROOT}: use that tree's "
                         "own .venv (make .venv/.installed-test there)")
    # The header names the code the run starts with: a long run's first write came after
    # later commits (season_study.json said b6f1b86 for 04ba8dd's code).
    _checkout()
    _source()


@cache
def _source() -> str:
    return current_source()


@cache
def _checkout() -> tuple[str | None, bool | None]:
    """The checkout's commit and whether tracked files differ from it, at the run's start
    (:func:`this_tree`; None, None outside a git checkout)."""
    try:
        def git(*args: str) -> str:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                                  check=True).stdout.strip()

        return git("rev-parse", "HEAD"), bool(git("status", "--porcelain",
                                                  "--untracked-files=no"))
    except (OSError, subprocess.CalledProcessError):
        return None, None


def header(settings: dict) -> dict:
    """The one header of a benchmark JSON: the script, the commit and the package's source
    hash (:func:`current_source`, which a commit with uncommitted changes does not name),
    the run's ``settings`` and its command line."""
    script = Path(sys.argv[0]).resolve()
    script = script.relative_to(ROOT) if script.is_relative_to(ROOT) else script
    commit, dirty = _checkout()
    return {"script": str(script), "commit": commit, "uncommitted_changes": dirty,
            "source": _source(), "settings": settings,
            "command": shlex.join(["python", str(script), *sys.argv[1:]])}


def write_json(path: str | Path, results: dict, settings: dict) -> None:
    """Write ``results`` to ``path`` under the run's :func:`header` (first key, ``header``),
    so every JSON says what made it and how to make it again."""
    Path(path).write_text(json.dumps({"header": header(settings)} | results, indent=1) + "\n")
