"""Does dual control learn the season's plan faster than the other policies (SPEC section 13)?

Whole seasons of each policy in worlds around the reference world (``season simulate``'s
study, :func:`bsf_robust.workflow.stages.season.season_study`), the first posterior the given
one (default: the quick run's, ``bsf-robust all --quick``), and the issue's validation
figures: the share of plan-once's regret dual closes (paired 95 % CI over worlds), dual's
regret against passive, design-then-plan and thompson, the share of worlds within 2 % of
the oracle from cycle 5 on, and the safety decile. A second seed gives the held-out worlds.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from _common import ROOT, this_tree, write_json

from bsf_robust.core.parallel import Execution
from bsf_robust.decisions.season import POLICIES
from bsf_robust.model.census import World
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.registry import open_posterior
from bsf_robust.workflow.stages.season import SeasonStudySettings, season_study
from bsf_robust.workflow.worlds import REFERENCE_WORLD


def main() -> None:
    this_tree()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--posterior", default=str(ROOT / "runs" / "quick" / "run" / "calibrate"))
    parser.add_argument("--worlds", type=int, default=6)
    parser.add_argument("--cycles", type=int, default=6)
    parser.add_argument("--cages", type=int, default=4)
    parser.add_argument("--particles", type=int, default=300)
    parser.add_argument("--scenarios", type=int, default=20)
    parser.add_argument("--outcomes", type=int, default=16)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policies", default=",".join(POLICIES))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "season_study.json"))
    parser.add_argument("--store", default=None,
                        help="folder keeping finished units (a rerun resumes from it)")
    args = parser.parse_args()
    settings = SeasonStudySettings(
        cages=args.cages, particles=args.particles, scenarios=args.scenarios,
        outcomes=args.outcomes, seed=args.seed, policies=tuple(args.policies.split(",")),
        cycles=args.cycles, worlds=args.worlds, execution=Execution(workers=args.workers))
    clock = time.perf_counter()
    artefact = season_study(settings, World.load(REFERENCE_WORLD), paper_parameters(),
                            open_posterior(args.posterior), {},
                            Path(args.store) if args.store else None, progress=print)
    seconds = time.perf_counter() - clock
    s = artefact.summary
    for policy, row in s["policies"].items():
        r = row["cumulative_regret"]
        print(f"{policy:>16}: regret {r['mean']:.3%} (95 % CI {r['ci'][0]:.3%} .. "
              f"{r['ci'][1]:.3%}); per cycle x oracle "
              + " ".join(f"{v:.3f}" for v in row["ratio_to_oracle_per_cycle"])
              + "; probes per cycle " + " ".join(f"{v:.1f}" for v in row["probes_per_cycle"])
              + f"; {row['refits']} refits")
    for policy, row in s.get("dual_against", {}).items():
        d = row["regret_difference"]
        print(f"dual against {policy}: regret difference {d['mean']:.3%} (95 % CI "
              f"{d['ci'][0]:.3%} .. {d['ci'][1]:.3%}), relative {row['relative']}")
    print(f"safety: {s.get('safety')}; {seconds:.0f} s")
    write_json(args.out, s | {"seconds": seconds}, vars(args))


if __name__ == "__main__":
    main()
