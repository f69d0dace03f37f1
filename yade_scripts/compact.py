"""Quasi-static die compaction of a scene's packing in YADE, with probes; writes the run record.

Run (what ``make compact ENGINE=yade`` does)::

    yade -n -x [-jN] yade_scripts/compact.py --scene scenes/<s>.toml \
        --packing runs/<s>/packing.npz --out runs/<s>/yade [--threads N] \
        [--probe-executor serial|local|dask] [--probe-workers N] [--scheduler tcp://host:port]

Arguments after the script name reach ``sys.argv`` unchanged under ``yade -x``.
The number of OpenMP threads is fixed when YADE starts: if ``--threads`` (or,
without it, ``scene.yade.threads``) differs from YADE's ``-j``, the script
restarts YADE once with the right ``-j``.

The run is gma.compaction's driver over yade_scripts/yade_engine.py's YadeEngine: the
loading path, the record (order of writes, resume from the last committed step, the lock),
the progress lines and the timings are the driver's, the same as gma.pma's; the YADE model,
its relaxation and its probes are the adapter's (module docstrings there).  This script
checks the inputs before anything is simulated, restarts YADE for the thread count, contacts
a Dask scheduler when asked, and turns the driver's errors into exit codes.

Parallel probes (``--probe-executor``; ``make compact EXECUTOR=... WORKERS=...
SCHEDULER=...``): 'serial' (the default here) relaxes the probes in this YADE, one after the
other; 'local' runs each (perturbation, sign) as its own ``yade -n -x -j1
yade_scripts/probe.py --probes NAME --sign S`` process loading the probe point's checkpoint,
``--probe-workers`` at a time (default: all cores; a thread pool of this YADE's
standard-library python, gma.parallel); 'dask' hands the same tasks to the venv's python
(``--probe-python``, default .venv/bin/python), which sends them to the Dask scheduler
``--scheduler`` (``python -m gma.parallel yade-probes``; YADE's python has no dask).  The
scheduler is contacted before anything is simulated.  The rows are written in the probe-set
order whatever order the tasks finish in, and a task whose yade dies is run again.

Exit codes: 0 done, 2 bad input (scene, packing, unsupported effect: nothing simulated; a
record that cannot be continued), 3 divergence or failed probe tasks (the record stays intact
up to the last good step).
"""
import argparse
import os
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(sys.argv[0])))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

from gma.conventions import PROBE_SETS  # noqa: E402


def parse(argv):
    p = argparse.ArgumentParser(prog="yade -n -x yade_scripts/compact.py", description=__doc__.split("\n")[0])
    p.add_argument("--scene", required=True, help="scene TOML file")
    p.add_argument("--packing", required=True, help="packing npz (gma.packing)")
    p.add_argument("--out", required=True, help="run record directory (runs/<scene>/yade)")
    p.add_argument("--threads", type=int, default=None,
                   help="OpenMP threads (default: scene.yade.threads); YADE is restarted with -jN "
                        "if it runs with another count")
    p.add_argument("--probe-executor", default="serial", choices=("serial", "local", "dask"),
                   help="where the probe relaxations run (module docstring; default serial)")
    p.add_argument("--probe-workers", type=int, default=None,
                   help="parallel probe tasks (default: all cores)")
    p.add_argument("--scheduler", default="",
                   help="Dask scheduler address for --probe-executor dask (none: a LocalCluster "
                        "per probe point)")
    p.add_argument("--probe-python", default="",
                   help="python with dask for --probe-executor dask (default: .venv/bin/python)")
    p.add_argument("--probe-threads", type=int, default=1,
                   help="OpenMP threads of each probe task's yade (default 1)")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop (exit 0, no 'complete') after committing this step (tests, studies)")
    p.add_argument("--debug-dt-factor", type=float, default=None,
                   help="tests only: fixed time step of this many PWaveTimeSteps, time stepper off "
                        "(a large factor makes the relaxation diverge)")
    return p.parse_args(argv)


def fail(code, msg):
    print(f"compact.py: error: {msg}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    raise SystemExit(code)


def reexec_with_threads(threads):
    """Restart YADE with -j<threads> (OpenMP threads are fixed at start)."""
    if os.environ.get("GMA_YADE_REEXEC"):
        return False
    os.environ["GMA_YADE_REEXEC"] = "1"
    argv = ["yade", "-n", "-x", f"-j{threads}", sys.argv[0]] + sys.argv[1:]
    print(f"compact.py: YADE runs with {O.numThreads} thread(s), {threads} wanted: restarting as "
          f"{' '.join(argv)}", flush=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvp("yade", argv)
    return True


def main(argv):
    args = parse(argv)
    from gma import compaction, record
    from gma import scene as scene_mod
    from gma.packing import PackingError, validate_packing
    from yade_scripts import yadelib
    from yade_scripts.yade_engine import ProbeTasksFailed, YadeEngine, YadeOptions, check_dask

    # --- inputs, checked before anything is simulated ---
    try:
        sc = scene_mod.load(args.scene)
        yadelib.check_supported(sc)
    except (scene_mod.SceneError, yadelib.UnsupportedEffect) as exc:
        fail(2, f"{args.scene}: {exc}; nothing was simulated")
    try:
        pk = validate_packing(args.packing, sc)   # the same checks and messages as gma.pma's
    except (FileNotFoundError, PackingError) as exc:
        fail(2, f"{exc}; nothing was simulated")
    threads = args.threads if args.threads else sc.yade.threads
    if O.numThreads != threads:
        if not reexec_with_threads(threads):
            print(f"compact.py: warning: running with {O.numThreads} threads ({threads} wanted)",
                  flush=True)

    options = YadeOptions(scene_path=args.scene, probe_executor=args.probe_executor,
                          probe_workers=args.probe_workers, scheduler=args.scheduler,
                          probe_python=args.probe_python, probe_threads=args.probe_threads,
                          debug_dt_factor=args.debug_dt_factor)
    executor = None
    try:
        if args.probe_executor == "local":
            from gma import parallel
            executor = parallel.make_executor("local", args.probe_workers, threads=True)
        elif args.probe_executor == "dask":
            answer = check_dask(options)
            if answer:
                print(f"compact.py: {answer}", flush=True)
    except ProbeTasksFailed as exc:
        fail(exc.code, str(exc))
    engine = YadeEngine(sc, options, executor)
    if args.debug_dt_factor:
        print(f"compact.py: debug: fixed dt = {args.debug_dt_factor} x PWaveTimeStep",
              flush=True)
    print(f"{sc.name}: {len(sc.probe_steps())} probe points x "
          f"{len(yadelib.probe_signs(sc.probes.scheme)) * len(PROBE_SETS[sc.probes.set])} "
          f"probes, {O.numThreads} thread(s), YADE {engine.version}", flush=True)
    try:
        compaction.compact(engine, sc, pk, args.out,
                           compaction.CompactionOptions(resume=True, stop_after=args.stop_after))
    except compaction.Divergence as exc:
        fail(3, str(exc))
    except ProbeTasksFailed as exc:
        fail(exc.code, str(exc))
    except record.RecordError as exc:
        fail(2, str(exc))


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except OSError as exc:  # a user's mistake: permissions, a missing file or directory
        from gma.usererror import os_error_message
        fail(2, os_error_message(exc))
