"""``python -m gma.pma compact SCENE --packing PACKING --out RUN_DIR [-v]``

Runs (or resumes, when RUN_DIR holds a record of the same scene) the die
compaction of SCENE with the in-house engine and writes the run record.
Exit codes: 0 done, 2 bad input (scene, packing, record), 3 diverged.
"""
from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gma.pma", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("compact", help="die compaction of a scene, written as a run record")
    p.add_argument("scene", help="scene file (scenes/<name>.toml) or name")
    p.add_argument("--packing", required=True, help="initial packing npz (python -m gma packing)")
    p.add_argument("--out", required=True, help="run directory, e.g. runs/<scene>/pma")
    p.add_argument("--no-resume", action="store_true",
                   help="refuse to continue an existing record instead of resuming it")
    p.add_argument("--stop-after", type=int, default=None, help="stop after this step (tests)")
    p.add_argument("-v", "--verbose", action="store_true", help="a line per probe relaxation")
    args = parser.parse_args(argv)

    from gma import scene as scene_mod
    from gma.packing import PackingError
    from gma.pma.driver import DivergenceError, compact
    from gma.record import RecordError

    try:
        sc = scene_mod.load(scene_mod.resolve(args.scene))
        compact(sc, args.packing, args.out, resume=not args.no_resume, verbose=args.verbose,
                stop_after=args.stop_after)
    except (scene_mod.SceneError, RecordError, PackingError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except DivergenceError as exc:
        print(f"error: diverged: {exc}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
