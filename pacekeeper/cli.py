"""``pacekeeper`` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from coordination.mission import MissionError

DEFAULT_MISSION = Path(__file__).resolve().parent.parent / "configs" / "paper-7.2-collision-avoidance.yaml"


class Progress:
    """A one-line progress bar on stderr, redrawn at most every 0.2 s."""

    def __init__(self, label: str, stream=None):
        self.label, self.stream = label, stream or sys.stderr
        self._last = 0.0
        self._start = time.monotonic()

    def __call__(self, fraction: float) -> None:
        now = time.monotonic()
        if fraction < 1.0 and now - self._last < 0.2:
            return
        self._last = now
        width = 30
        filled = int(round(width * fraction))
        end = "\n" if fraction >= 1.0 else ""
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% "
                          f"{now - self._start:5.1f} s{end}")
        self.stream.flush()


def _default_out(mission_name: str, runner: str) -> Path:
    return Path("runs") / f"{mission_name}-{runner}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_sim(args) -> int:
    from pacekeeper.missionfile import load_mission
    from pacekeeper.output import format_summary, write_run
    from sim.simulator import Options, simulate

    mission = load_mission(args.mission, args.set, seed=args.seed)
    progress = None if args.quiet else Progress(f"sim {mission.name}")
    result = simulate(mission, Options(avoidance=False if args.no_avoidance else None, progress=progress))
    out = write_run(args.out or _default_out(mission.name, "sim"), mission, result, plots=not args.no_plots)
    print(format_summary(result.summary))
    print(f"run directory: {out}  (summary.json, timeseries.csv, mission.yaml, *.png)")
    return 0


def cmd_check(args) -> int:
    from pacekeeper.missionfile import load_mission
    from sim.analysis import analyse, format_analysis

    mission = load_mission(args.mission, args.set)
    report = analyse(mission, window_s=args.window)
    print(json.dumps(report, indent=2, default=str) if args.json else format_analysis(report))
    print(f"{args.mission}: valid (schema version {mission.version})", file=sys.stderr)
    return 0


def cmd_demo(args) -> int:
    args.mission = str(DEFAULT_MISSION)
    args.set, args.seed, args.no_avoidance, args.no_plots = [], None, False, False
    args.out = args.out or "runs/demo"
    return cmd_sim(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pacekeeper", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    def mission_args(p):
        p.add_argument("mission", help="mission file (YAML)")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                       help="override a mission field, e.g. --set gains.a=2 --set vehicles.0.model.type=ideal")

    p = sub.add_parser("sim", help="run a mission in the fast single-process simulator")
    mission_args(p)
    p.add_argument("--out", help="run directory (default: runs/<mission>-sim-<time>)")
    p.add_argument("--no-avoidance", action="store_true", help="switch the collision-avoidance law off")
    p.add_argument("--seed", type=int, help="override the mission's seed")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("check", help="validate a mission and print its derived quantities")
    mission_args(p)
    p.add_argument("--window", type=float, default=1.0, help="window T [s] of the PE-like condition eq. 10")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("demo", help="run the default mission (paper section 7.2) and write plots")
    p.add_argument("--out", help="run directory (default: runs/demo)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MissionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
