"""The design step's time at J = 32 on 2 workers (issue 22's target: 5 minutes), with the
replans' IPOPT tolerance at the planner's 1e-8 and at the design's default 1e-6, side by
side in one run: the seconds, the refits, and how far the EVSI moves.

Run: `.venv/bin/python benchmarks/design_time.py --posterior runs/all/calibrate
[--outcomes 32 --workers 2]`. Writes benchmarks/design_time.json.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from bsf_robust.core.io import current_source
from bsf_robust.core.parallel import Execution
from bsf_robust.decisions.design import DesignSettings
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.stages import run_design


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--posterior", default="runs/all/calibrate")
    parser.add_argument("--outcomes", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tols", default="1e-8,1e-6", help="replan tolerances, the first "
                        "the reference the others' EVSI is compared with")
    parser.add_argument("--out", default="benchmarks/design_time.json")
    args = parser.parse_args()
    base = DesignSettings(outcomes=args.outcomes, execution=Execution(workers=args.workers))
    runs = {}
    for tol in (float(t) for t in args.tols.split(",")):
        settings = replace(base, ocp=replace(base.ocp, tol=tol))
        clock = time.perf_counter()
        design = run_design(settings, Path(args.posterior), paper_parameters(), None, {})
        seconds = time.perf_counter() - clock
        summary = design.summary
        runs[f"{tol:g}"] = {
            "seconds": round(seconds, 1), "recommended": summary["recommended"],
            "evsi_egg_mass_mg": {r["name"]: r["evsi_egg_mass_mg"]["mean"]
                                 for r in summary["candidates"]},
            "refits": sum(r["refits"] for r in summary["candidates"]),
            "untrusted": sum(r["untrusted"] for r in summary["candidates"]),
            "outcome_evsi_mg": [o["evsi_egg_mass_mg"] for o in summary["outcomes"]]}
        print(f"tol {tol:g}: {seconds:.1f} s, recommended {summary['recommended']}",
              flush=True)
    reference = next(iter(runs.values()))
    for run in runs.values():
        run["largest_outcome_difference_mg"] = max(
            abs(a - b) for a, b in zip(run["outcome_evsi_mg"], reference["outcome_evsi_mg"],
                                       strict=True))
        run["seconds_ratio"] = run["seconds"] / reference["seconds"]
        del run["outcome_evsi_mg"]
    out = {"posterior": args.posterior, "outcomes": args.outcomes, "workers": args.workers,
           "source": current_source(), "runs": runs}
    print(json.dumps(out, indent=1))
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
