"""Command line: ``python -m analysis report SCENE [--runs ROOT ...] [--out reports]``.

Writes reports/<scene>/report.md, report.html (self-contained, figures
embedded) and the PNG figures, from runs/<scene>/<engine>/ (engine yade and
pma), their fit.csv, runs/<scene>/pma/tangent.csv and reports/<scene>/study.csv
when present.  Several --runs roots (or runs/<scene>-seed<k>/ directories)
form an ensemble whose spread the figures show as bands.  A missing record
or table is stated in the report; the exit status is 0 whenever a report
was written.
"""
from __future__ import annotations

import argparse
import sys


def _report(args) -> int:
    from pathlib import Path

    from analysis.report import build_report

    repo = Path(__file__).resolve().parent.parent
    scenes = repo / "scenes"
    if not any((Path(r) / args.scene).is_dir() for r in args.runs) \
            and not (scenes / f"{args.scene}.toml").exists():
        known = ", ".join(sorted(p.stem for p in scenes.glob("*.toml")))
        print(f"error: {Path(args.runs[0]) / args.scene}: no such run directory, and no scene "
              f"{scenes / (args.scene + '.toml')}; check the scene name (scenes: {known})",
              file=sys.stderr)
        return 2
    res = build_report(args.scene, runs=args.runs, out=args.out)
    print(f"{res['md']}")
    print(f"{res['html']}")
    print(f"{len(res['figures'])} figures: " + ", ".join(p.name for p in res["figures"].values()))
    for m in res["missing"]:
        print(f"missing: {m}")
    counts: dict = {}
    for item in res["claims"]:
        for o in item["outcomes"].values():
            counts[o.verdict] = counts.get(o.verdict, 0) + 1
    print("claims (engine verdicts): " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    return 0


def _sizes(args) -> int:
    from analysis.sizes import write_size_effect
    res = write_size_effect(args.scene, runs=args.runs, reports=args.out, engine=args.engine)
    print(res["md"])
    return 0


def _paths(args) -> int:
    from analysis.paths import write_paths_report
    print(write_paths_report(args.runs_, args.runs, args.out, args.engine, args.name)["md"])
    return 0


def _paths_study(args) -> int:
    from analysis.paths import write_study
    res = write_study(args.scene, [float(v) for v in args.ratios.split()],
                      args.containers.split(), [int(v) for v in args.sizes.split()],
                      args.runs, args.out, args.engine,
                      seeds=[int(v) for v in args.seeds.split()])
    print(res["md"])
    for m in res["missing"]:
        print(f"missing: {m}")
    return 0


def _run_options(p) -> None:
    """--runs, --out and --engine, as every analysis of run records takes them."""
    p.add_argument("--runs", default="runs")
    p.add_argument("--out", default="reports")
    p.add_argument("--engine", default="pma", choices=("pma", "yade"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("report", help="write reports/<scene>/report.md and report.html")
    p.add_argument("scene", help="scene name (the run directory is <runs>/<scene>/)")
    p.add_argument("--runs", nargs="+", default=["runs"],
                   help="run roots (default: runs); <root>/<scene> and <root>/<scene>-seed<k> "
                        "of every root are read, the first found is the primary run")
    p.add_argument("--out", default="reports", help="reports root (default: reports)")
    p.set_defaults(func=_report)
    p = sub.add_parser("sizes", help="the size effect of an ensemble (make ensemble SIZES=...): "
                       "reports/<scene>/size_effect.{csv,md,png}")
    p.add_argument("scene")
    _run_options(p)
    p.set_defaults(func=_sizes)
    p = sub.add_parser("paths", help="what the GMA parameters are functions of across loading "
                       "paths: reports/<name>/paths.{md,png}, paths_*.csv")
    p.add_argument("runs_", nargs="+", metavar="RUN", help="run directories, one per path")
    _run_options(p)
    p.add_argument("--name", default=None, help="report name (default: the runs joined by '+')")
    p.set_defaults(func=_paths)
    p = sub.add_parser("paths-study", help="the members of gma.paths (make paths): paths, "
                       "boundary effect, state functions: reports/<scene>-paths[-yade]/paths.md")
    p.add_argument("scene")
    p.add_argument("--ratios", default="0 0.5 1")
    p.add_argument("--containers", default="walls periodic")
    p.add_argument("--sizes", default="")
    p.add_argument("--seeds", default="", help="the other packing seeds of the die's pair")
    _run_options(p)
    p.set_defaults(func=_paths_study)
    args = parser.parse_args(argv)
    from gma.record import RecordError
    from gma.scene import SceneError
    from gma.usererror import os_error_message
    from analysis.paths import PathDataError
    from gma.statefunctions import StateFunctionError
    try:
        return args.func(args)
    except (RecordError, SceneError, PathDataError, StateFunctionError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:          # permissions on reports/ or runs/, a missing file: the path
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
