"""The ``bsf-robust`` command line (SPEC section 5).

Exit codes: 0 success, 2 bad input (one line on stderr, no traceback), 1 numerical failure.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from collections.abc import Sequence
from pathlib import Path

from .errors import InputError, NumericalError
from .io import atomic_write_text
from .model import LIGHT_BOUNDS_H, TEMPERATURE_BOUNDS_C
from .parameters import FEEDS, Cage, ParameterSet, paper_parameters
from .schedule import Schedule
from .simulate import DEFAULT_STEPS_PER_DAY, Simulator, Trajectory

PROG = "bsf-robust"


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Plan black soldier fly egg production under uncertainty, with the adult "
                    "life-cycle model of Kobelski et al. (daily temperature and light schedules).",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="COMMAND")
    sim = sub.add_parser(
        "simulate",
        help="simulate one cage under a daily schedule",
        description="Simulate one breeding cage (N0 female and N0 male pupae) under a daily "
                    "temperature/light schedule and report live flies, life stages and "
                    "cumulative egg mass per day. Without --schedule the climate is constant "
                    "(default: the paper's benchmark, 25 C and 16 h light for 14 days).",
        epilog="Examples:\n"
               "  bsf-robust simulate --temperature 25 --light 16 --days 14\n"
               "  bsf-robust simulate --schedule plan.csv --feed milk --out run.csv "
               "--plot run.png\n\n"
               "A schedule CSV has the header day,temperature_c,light_h with days 0..N-1;\n"
               "temperature 15-40 C and light 2-24 h apply from that day to the next.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    climate = sim.add_argument_group("climate (either a schedule file or a constant climate)")
    climate.add_argument("--schedule", metavar="CSV", help="daily schedule CSV "
                         "(day,temperature_c,light_h)")
    climate.add_argument("--temperature", type=float, metavar="C",
                         help="constant temperature in C, 15-40 (default 25)")
    climate.add_argument("--light", type=float, metavar="H",
                         help="constant light hours per day, 2-24 (default 16)")
    climate.add_argument("--days", type=int, metavar="N", help="number of days (default 14)")
    sim.add_argument("--feed", choices=FEEDS, default="water",
                     help="liquid offered in the cage (default water, as in the benchmark)")
    sim.add_argument("--n0", type=float, default=500.0, metavar="N",
                     help="pupae per sex at set-up (default 500)")
    sim.add_argument("--params", metavar="TOML",
                     help="parameter set (default: the paper's Tables I-III)")
    sim.add_argument("--steps-per-day", type=int, default=DEFAULT_STEPS_PER_DAY, metavar="M",
                     help=f"RK4 steps per day (default {DEFAULT_STEPS_PER_DAY}, error < 1e-5)")
    sim.add_argument("--out", metavar="CSV", help="write the daily states to this CSV "
                     "(otherwise a readable table is printed)")
    sim.add_argument("--plot", metavar="PNG", help="also plot the trajectories to this file")
    sim.set_defaults(handler=_cmd_simulate)
    return parser


def _cmd_simulate(args: argparse.Namespace) -> None:
    if args.schedule and any(v is not None for v in (args.temperature, args.light, args.days)):
        raise InputError("give either --schedule or --temperature/--light/--days, not both")
    if args.n0 <= 0:
        raise InputError(f"--n0 must be positive, got {args.n0:g}")
    if args.steps_per_day < 1:
        raise InputError(f"--steps-per-day must be >= 1, got {args.steps_per_day}")
    if args.schedule:
        schedule = Schedule.load(args.schedule)
        label = Path(args.schedule).stem
    else:
        temperature_c = 25.0 if args.temperature is None else args.temperature
        light_h = 16.0 if args.light is None else args.light
        days = 14 if args.days is None else args.days
        for flag, value, (lo, hi) in (("--temperature", temperature_c, TEMPERATURE_BOUNDS_C),
                                      ("--light", light_h, LIGHT_BOUNDS_H), ("--days", days,
                                                                             (1, 10_000))):
            if not lo <= value <= hi:
                raise InputError(f"{flag} {value:g} is outside [{lo:g}, {hi:g}]")
        schedule = Schedule.constant(temperature_c, light_h, days)
        label = f"constant {temperature_c:g} C, {light_h:g} h"
        if (temperature_c, light_h) == (25.0, 16.0):
            label = f"benchmark ({label})"
    params = ParameterSet.load(args.params) if args.params else paper_parameters()
    cage = Cage(feed=args.feed, n_female_0=args.n0, n_male_0=args.n0)
    traj = Simulator(steps_per_day=args.steps_per_day).simulate(schedule, params, cage)

    if args.plot:
        from .report import plot_trajectories

        plot_trajectories({label: traj}, args.plot,
                          title=f"{schedule.n_days} days, feed {cage.feed}, N0 = {args.n0:g}")
    if args.out:
        atomic_write_text(args.out, _csv_text(traj))
        print(f"wrote {args.out} ({schedule.n_days + 1} rows)")
    else:
        print(_readable_table(traj))
    for key, value in traj.summary().items():
        print(f"{key:>30}: {_fmt(value)}")


def _csv_text(traj: Trajectory) -> str:
    header, rows = traj.table()
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([[_fmt(v) for v in row] for row in rows])
    return out.getvalue()


def _readable_table(traj: Trajectory) -> str:
    lines = [f"{'day':>4} {'T (C)':>6} {'light (h)':>9} {'females':>8} {'males':>8} "
             f"{'egg mass (mg)':>14}"]
    for day in traj.days:
        has_climate = day < traj.schedule.n_days
        temp = f"{traj.schedule.temperature_c[day]:.1f}" if has_climate else ""
        light = f"{traj.schedule.light_h[day]:.1f}" if has_climate else ""
        lines.append(f"{day:>4} {temp:>6} {light:>9} {traj.females_alive[day]:>8.1f} "
                     f"{traj.males_alive[day]:>8.1f} {traj.egg_mass_mg[day]:>14.2f}")
    return "\n".join(lines)


def _fmt(value) -> str:
    if value is None:
        return "never"
    if isinstance(value, float):
        return f"{value:.10g}"
    return str(value)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as done:  # --help or a usage error, already printed
        return int(done.code or 0)
    try:
        args.handler(args)
    except InputError as err:
        print(f"{PROG}: error: {err.one_line()}", file=sys.stderr)
        return 2
    except NumericalError as err:
        print(f"{PROG}: numerical failure: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"{PROG}: error: {err.filename or ''}: {err.strerror or err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
