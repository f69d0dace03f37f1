"""Command line: ``python -m gma <command> ...`` (the Makefile's targets call these)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _packing(args) -> int:
    from gma import packing, scene as scene_mod

    sc = scene_mod.load(scene_mod.resolve(args.scene))
    out = Path(args.out)
    if out.exists() and not args.force:
        old = packing.load_packing(out)
        if packing.matches_scene(old, sc):
            out.touch()   # up to date for make: the scene file changed elsewhere only
            print(f"{out}: exists and matches the scene's particles (seed {old.seed}, "
                  f"relative density {old.rel_density:.6f}); kept")
            return 0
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
    return fit_run_dir(args.run_dir, out=args.out)


def _shear_modes(args) -> int:
    from gma.shearmodes import main_cli
    return main_cli(args)


def _study(args) -> int:
    from gma.study import main as study_main
    return study_main(args.rest)


def _sensitivity(args) -> int:
    from gma.sensitivity import study_run_dir
    study_run_dir(args.run_dir, out=args.out)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gma", description=__doc__)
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
    p = sub.add_parser("study", help="what accuracy costs in time (gma.study; --help there)",
                       add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_study)
    args = parser.parse_args(argv)
    from gma.scene import SceneError
    from gma.record import RecordError
    try:
        return args.func(args)
    except (SceneError, RecordError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
