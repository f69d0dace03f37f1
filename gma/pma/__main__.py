"""``python -m gma.pma compact SCENE --packing PACKING --out RUN_DIR [-v] [--executor serial|local|dask] [--workers N] [--scheduler tcp://host:port]``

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
    p.add_argument("--executor", default=None,
                   help="probe relaxations: serial (the default), local (a process pool) or dask "
                        "(default: $EXECUTOR or serial; gma.parallel)")
    p.add_argument("--workers", type=int, default=None,
                   help="pool size (default: $WORKERS or all cores)")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler address tcp://host:port (default: $SCHEDULER; none: a "
                        "LocalCluster)")
    args = parser.parse_args(argv)

    from gma import scene as scene_mod
    from gma.packing import PackingError
    from gma.compaction import Divergence
    from gma.pma.driver import compact
    from gma.record import RecordError
    from gma import parallel

    try:
        sc = scene_mod.load(scene_mod.resolve(args.scene))
    except scene_mod.SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        from gma.usererror import os_error_message
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return 2
    try:
        # made (and a Dask scheduler contacted) before any work starts
        executor = parallel.from_env(args.workers, args.scheduler, args.executor)
    except parallel.ExecutorError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        with executor:
            print(f"pma: probe relaxations on {executor.describe()}", flush=True)
            compact(sc, args.packing, args.out, resume=not args.no_resume, verbose=args.verbose,
                    stop_after=args.stop_after, executor=executor)
    except parallel.TaskError as exc:
        print(f"error: a probe task failed: {exc}", file=sys.stderr)
        return 3
    except (scene_mod.SceneError, RecordError, PackingError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:          # permissions, a missing file or directory: the path
        from gma.usererror import os_error_message
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return 2
    except Divergence as exc:
        print(f"error: diverged: {exc}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
