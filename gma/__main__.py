"""Command line: ``gma <command> ...`` or ``python -m gma <command> ...``: the Makefile's
targets without make (packing, compact, fit, report, study, shear-modes, sensitivity, ensemble,
bench)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _packing(args) -> int:
    from gma import packing, scene as scene_mod

    sc = scene_mod.load(scene_mod.resolve(args.scene))
    out = Path(args.out)
    if out.exists() and not args.force:
        try:
            old = packing.load_packing(out)
        except packing.PackingError as exc:
            print(f"{exc}: rebuilding it")
            old = None
        if old is not None and packing.matches_scene(old, sc):
            out.touch()   # up to date for make: the scene file changed elsewhere only
            print(f"{out}: exists and matches the scene's particles (seed {old.seed}, "
                  f"relative density {old.rel_density:.6f}); kept")
            return 0
        if old is not None:
            print(f"{out}: made for other particle settings than {sc.source}; rebuilding")
    p = packing.packing_for_scene(sc, progress=(print if args.verbose else None))
    p.save(out)
    print(f"{out}: {len(p.radii)} spheres, relative density {p.rel_density:.6f}, "
          f"min gap {p.min_gap / sc.particles.radius:.2e} R, min wall gap "
          f"{p.min_wall_gap / sc.particles.radius:.2e} R, {p.seconds:.1f} s")
    return 0


def _scene_doc(args) -> int:
    from gma.scene import reference_markdown
    print(reference_markdown())
    return 0


def _check_scene(args) -> int:
    from gma import scene as scene_mod
    sc = scene_mod.load(scene_mod.resolve(args.scene))
    print(f"{sc.source}: ok, scene '{sc.name}', hash {sc.hash}, {len(sc.compaction_steps())} "
          f"steps, {len(sc.probe_steps())} probe points")
    return 0


def _fit(args) -> int:
    from gma.fitrun import fit_run_dir
    return fit_run_dir(args.run_dir, out=args.out, scene=args.scene)


def _shear_modes(args) -> int:
    from gma.shearmodes import main_cli
    return main_cli(args)


def _study(args) -> int:
    from gma.study import main as study_main
    return study_main(args.rest)


def _crosscheck(args) -> int:
    from gma.crosscheck import crosscheck_run_dir
    return crosscheck_run_dir(args.run_dir)


def _jamming(args) -> int:
    from gma.jamming import main_cli
    try:
        return main_cli(args)
    except ValueError as exc:         # no unjammed -> jammed transition on the recorded path
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _sensitivity(args) -> int:
    from gma.sensitivity import study_run_dir
    study_run_dir(args.run_dir, out=args.out)
    return 0


# --- the Makefile's other targets, so that `gma` runs the harness without make -------------

REPO = Path(__file__).resolve().parent.parent


def _yade_compact_command(args) -> list[str]:
    """The Makefile's compact target for ENGINE=yade (a yade process running compact.py)."""
    from gma.yade_process import COMPACT, yade_command
    cmd = yade_command(COMPACT, ["--scene", args.scene_path, "--packing", args.packing,
                                 "--out", args.out], threads=args.threads, yade=args.yade)
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    cmd += ["--probe-executor", args.executor or "serial"]
    if args.workers:
        cmd += ["--probe-workers", str(args.workers)]
    if args.scheduler:
        cmd += ["--scheduler", args.scheduler]
    return cmd


def _compact(args) -> int:
    from gma import scene as scene_mod
    args.scene_path = str(scene_mod.resolve(args.scene))
    name = scene_mod.load(args.scene_path).name
    args.packing = args.packing or str(Path("runs") / name / "packing.npz")
    args.out = args.out or str(Path("runs") / name / args.engine)
    if args.engine == "pma":
        import os
        from gma.pma.__main__ import main as pma_main
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        rest = ["compact", args.scene_path, "--packing", args.packing, "--out", args.out]
        for flag, value in (("--executor", args.executor), ("--workers", args.workers),
                            ("--scheduler", args.scheduler)):
            if value:
                rest += [flag, str(value)]
        return pma_main(rest)
    import subprocess
    return subprocess.call(_yade_compact_command(args), cwd=REPO)


# Subcommands that are another command line: all their arguments (--help too) go to its main.
# (module, the arguments put in front)
PASSTHROUGH = {"report": ("analysis.__main__", ["report"]), "ensemble": ("gma.ensemble", []),
               "pma": ("gma.pma.__main__", [])}


def _passthrough(name: str):
    def run(args) -> int:
        import importlib
        module, front = PASSTHROUGH[name]
        return importlib.import_module(module).main(front + list(args.rest))
    return run


def _bench(args) -> int:
    import runpy
    script = REPO / "benchmarks" / "bench.py"
    if not script.exists():
        print(f"error: {script}: the benchmarks ship with the repository only", file=sys.stderr)
        return 2
    sys.argv = [str(script), *args.rest]
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


def _add_harness_commands(sub) -> None:
    p = sub.add_parser("compact", help="compaction of a scene by one engine (make compact)")
    p.add_argument("scene", help="scene name (scenes/<name>.toml) or path")
    p.add_argument("--engine", default="yade", choices=("yade", "pma"))
    p.add_argument("--packing", default=None, help="default: runs/<scene>/packing.npz")
    p.add_argument("--out", default=None, help="default: runs/<scene>/<engine>")
    p.add_argument("--threads", type=int, default=None, help="YADE threads (-j)")
    p.add_argument("--executor", default=None, help="probe relaxations: serial, local or dask")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--scheduler", default=None, help="Dask scheduler tcp://host:port")
    p.add_argument("--yade", default="yade", help="YADE executable")
    p.set_defaults(func=_compact)
    for name, what in (("report", "the report of a scene from its records (make report-only; "
                                  "analysis)"),
                       ("ensemble", "seeds and sizes, fitted and aggregated (gma.ensemble)"),
                       ("pma", "the in-house engine's command line (gma.pma: gma pma compact ...)")):
        p = sub.add_parser(name, help=what, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=_passthrough(name))
    p = sub.add_parser("bench", help="speed figures (benchmarks/bench.py; --help there)",
                       add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_bench)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # argparse would take a leading --help of these for its own
    if argv and argv[0] in ("study", "bench", *PASSTHROUGH):
        rest = argparse.Namespace(rest=argv[1:])
        if argv[0] == "study":
            return _study(rest)
        if argv[0] == "bench":
            return _bench(rest)
        return _passthrough(argv[0])(rest)
    parser = argparse.ArgumentParser(prog="gma", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("packing", help="build the initial packing of a scene")
    p.add_argument("scene", help="scene name (scenes/<name>.toml) or path")
    p.add_argument("--out", required=True, help="npz file to write")
    p.add_argument("--force", action="store_true", help="rebuild even if the file exists")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=_packing)
    p = sub.add_parser("scene-doc", help="print the scene reference (Markdown)")
    p.set_defaults(func=_scene_doc)
    p = sub.add_parser("check-scene", help="validate a scene file")
    p.add_argument("scene")
    p.set_defaults(func=_check_scene)
    p = sub.add_parser("fit", help="reconstruct C_ij and fit the GMA parameters of a run record")
    p.add_argument("run_dir")
    p.add_argument("--out", default=None, help="default: RUN_DIR/fit.csv")
    p.add_argument("--scene", default=None,
                   help="refuse the record unless it was made with this scene file (its hash)")
    p.set_defaults(func=_fit)
    p = sub.add_parser("shear-modes", help="derive the record of a finished run in the other "
                                           "shear-probe mode (re-probes the shear perturbations)")
    p.add_argument("run_dir", help="a complete record, e.g. runs/small/pma")
    p.add_argument("--mode", default="slide", choices=("tilt", "slide"))
    p.add_argument("--out", default=None, help="default: runs/<scene>-<mode>/<engine>")
    p.add_argument("--yade", default="yade", help="YADE executable (YADE records)")
    p.add_argument("--partial", action="store_true",
                   help="derive from a run still in progress (its committed steps)")
    p.set_defaults(func=_shear_modes)
    p = sub.add_parser("sensitivity", help="refit a fit table with its shear components scaled "
                                           "down (1, 0.3, 0.1, 0.03, 0.01)")
    p.add_argument("run_dir", help="a record with fit.csv")
    p.add_argument("--out", default=None, help="default: RUN_DIR/sensitivity.csv")
    p.set_defaults(func=_sensitivity)
    p = sub.add_parser("crosscheck", help="a record's probe C against the exact tangent of its "
                       "own recorded states (gma.crosscheck): RUN_DIR/tangent_check.csv")
    p.add_argument("run_dir")
    p.set_defaults(func=_crosscheck)
    p = sub.add_parser("jamming", help="the jamming point of a run record: bisection on eps33 "
                       "between its last unjammed and first jammed steps (gma.jamming): "
                       "RUN_DIR/jamming.json")
    p.add_argument("run_dir")
    p.add_argument("--tol", type=float, default=1e-4, help="bracket width in eps33 (1e-4)")
    p.add_argument("--unjammed-surrogate", type=int, default=None, metavar="N",
                   help="the trials' pma.unjammed_surrogate budget (L-BFGS evaluations of the "
                        "harmonic surrogate; 0: off) in place of the record's scene's")
    p.add_argument("--out", default=None,
                   help="where the result goes (default RUN_DIR/jamming.json)")
    p.set_defaults(func=_jamming)
    p = sub.add_parser("study", help="what accuracy costs in time (gma.study; --help there)",
                       add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_study)
    _add_harness_commands(sub)
    args = parser.parse_args(argv)
    from gma.scene import SceneError
    from gma.record import RecordError
    from gma.packing import PackingError
    from gma.usererror import os_error_message
    try:
        return args.func(args)
    except (SceneError, RecordError, PackingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:          # permissions, a missing file or directory: the path
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
