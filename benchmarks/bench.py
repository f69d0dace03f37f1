"""`make bench`: speed figures of both engines and of the parallel probes, by packing size.

    .venv/bin/python benchmarks/bench.py [--sizes tiny,small,paper,10000] [--yade tiny,small]
        [--yade-runs paper10 [--yade-run-probes 4] [--yade-run-dem-steps 1000]]
        [--yade-paper paper10 [--yade-paper-steps 1000,300]]
        [--workers 1,2] [--csv runs/bench/bench.csv]
        [--quick]

In-house engine (gma.pma), for each size (a scene name, or a sphere count: the
paper scene with that many spheres, same density and material): the packing,
a coarse compaction to eps33 = 0.10 (increments of 0.02) or, where --states
holds a converged state of that size (<scene>_eps<E>.npz, e.g.
benchmarks/states/paper_eps0.09.npz), that state, then at that state
kernel evaluations/s (energy + gradient), and one probe point (the scene's
probe set and scheme) relaxed serially in this process and as tasks on a local
pool (gma.parallel) of each --workers count: seconds per probe point, probe
relaxations/s, and the speed-up of the pool over one worker.

YADE, for each --yade scene: benchmarks/bench_yade.py (its shortened compaction
to the second probe point, then DEM steps/s and seconds per probe with -j1),
then that checkpoint's probe point as independent `yade probe.py` tasks on a
local pool of each --workers count (seconds per probe point, speed-up).  For
each --yade-runs scene the same pool figures on the first finished probe point
of the existing run runs/<scene>/yade (its serial figure is the run's own
probe_seconds; its steps/s the run's), so the paper scale needs no extra
compaction; with --yade-run-dem-steps M, fixed work instead (--yade-run-probes
relaxations of exactly M DEM steps from the run's newest checkpoint, serial
and on the pool), for a run whose probe point is not finished yet.

YADE at the paper size (--yade-paper SCENE, default paper10; '' skips it):
benchmarks/bench_yade.py's paper_rate, DEM steps/s from the kept state
benchmarks/states/paper_eps0.09.npz premapped to eps33 = 0.10 (about 26k contacts), one
yade process with -j1 and then a short one with -j2 (--yade-paper-steps: timed DEM steps of
each after a warm-up), each with the machine's load during it (load average, runnable
processes, the other busy processes and their CPU; rows scene = '<scene>-state0.1', figures
<name>_j1 / <name>_j2); also appended to runs/bench/yade_paper_rate.csv, one line per
measurement with the host's CPU model, so machines and loads can be compared over time.

Growth with N: for each figure, the exponent a of figure ~ N^a fitted (least
squares in log-log) over the sizes measured, printed and written as rows with
scene = 'growth'.  All rows go to --csv (long format: engine, scene,
particles, figure, value; each measured row also with time, the UTC time its block of
figures was finished, and load1_start, load1_end, the 1-minute load average at the block's
start and end, in which the benchmark's own processes count).  Nothing is asserted.
benchmarks/render_performance.py renders the CSVs into docs/performance.md (make bench runs
it at the end).  The machine is shared: the 1- and 2-worker runs are measured one after
the other in the same run, so their ratio is the figure to compare; absolute seconds vary
with the load.

--quick: sizes tiny,small and YADE tiny, and the paper-size YADE rate on fewer DEM steps
(300 with -j1, 150 with -j2).  How long the benchmark takes: docs/performance.md.  The
size above the paper is 10,000 spheres: gma.packing does not pack 15,000 at 0.58 (it stops
with the largest overlap 1.94 R, a generator limit at that size); without a kept state a
size's coarse approach crosses the jamming transition at minutes per step.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from common import write_csv  # noqa: E402
import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
from gma import geometry, parallel, scene as scene_mod  # noqa: E402
from gma.conventions import PROBE_SETS  # noqa: E402
from gma.packing import load_packing, packing_for_scene  # noqa: E402
from gma.pma import driver, kernel  # noqa: E402
from gma.pma.system import System  # noqa: E402

EPS = 0.10
INCREMENT = 0.02


def size_scene(size: str):
    if size.isdigit():
        return scene_mod.load(REPO / "scenes" / "paper.toml").with_changes(
            scene={"name": f"paper-n{size}"}, particles={"count": int(size)})
    return scene_mod.load(REPO / "scenes" / f"{size}.toml")


def packing(sc):
    p = REPO / "runs" / sc.name / "packing.npz"
    if p.exists():
        pk = load_packing(p)
        if len(pk.radii) == sc.particles.count:
            return pk
    return packing_for_scene(sc)


def saved_state(sc, states: Path | None):
    """(eps33, positions) of a converged state kept for this size (``<scene>_eps<E>.npz`` in
    ``states``, a pma checkpoint), or None.  Past the jamming transition a coarse approach
    costs minutes per increment at the paper scale."""
    if states is None:
        return None
    found = sorted(states.glob(f"{sc.name}_eps*.npz"))
    if not found:
        return None
    f = found[0]
    eps = float(f.stem.split("_eps")[1])
    return eps, driver.load_checkpoint(f), f


def bench_pma(size: str, workers: list[int], log, states: Path | None = None) -> list[dict]:
    sc = size_scene(size)
    n = sc.particles.count
    t = time.perf_counter()
    pk = packing(sc)
    t_pack = time.perf_counter() - t
    law = kernel.Law.from_scene(sc)
    A_prev, c_prev, pts, nrm = driver.compaction_die(sc.box0, 0.0)
    s = System(pk.radii, law, pts, nrm, c_prev)
    x = pk.positions.copy()
    r = None
    t = time.perf_counter()
    kept = saved_state(sc, states)
    path = [round(k * INCREMENT, 12) for k in range(1, int(round(EPS / INCREMENT)) + 1)]
    if kept is not None:
        eps, x, f = kept
        path = [eps]
        A_prev, c_prev, _, _ = driver.compaction_die(sc.box0, eps)
        log(f"pma {sc.name}: starting from the kept state {f.name} (eps33 {eps}), no approach")
    for e in path:
        A, c, pts, nrm = driver.compaction_die(sc.box0, e)
        x = driver.map_to_die(A_prev, c_prev, x, A, c)
        s.set_walls(pts, nrm, c)
        r = driver.relax_increment(s, x, sc)
        x = r.x.reshape(-1, 3)
        A_prev, c_prev = A, c
    t_comp = time.perf_counter() - t
    xf = x.ravel()
    n_eval = 20
    t = time.perf_counter()
    for k in range(n_eval):
        s.fun(xf + (k + 1) * 1e-15 * s.radius)
    evals = n_eval / (time.perf_counter() - t)
    n_probes = len(PROBE_SETS[sc.probes.set]) * len(driver.probe_signs(sc.probes.scheme))
    out = {"kernel_evals_per_s": evals, "packing_s": t_pack}
    if kept is None:        # the coarse approach's cost (not comparable with a kept state's)
        out["compaction_s"] = t_comp
    t = time.perf_counter()
    rows_serial = driver.relax_probes(s, A, c, x, 1, sc, factor=r.factor)
    out["probe_point_s_serial"] = time.perf_counter() - t
    for w in workers:
        with parallel.make_executor("local", workers=w) as ex:
            # warm-up on another probe point number: the workers start and import the engine;
            # the timed point below rebuilds its System in every worker as a real one does
            driver.relax_probes(s, A, c, x, 0, sc, executor=ex)
            t = time.perf_counter()
            rows = driver.relax_probes(s, A, c, x, 1, sc, executor=ex)
            out[f"probe_point_s_{w}w"] = time.perf_counter() - t
        dev = max(abs(a["energy"] - b["energy"]) / max(abs(a["energy"]), 1e-300)
                  for a, b in zip(rows_serial, rows))
        out[f"max_rel_energy_diff_{w}w"] = dev
    out["probe_relaxations_per_s"] = n_probes / out["probe_point_s_serial"]
    if 1 in workers:
        for w in workers:
            if w != 1:
                out[f"speedup_{w}w_over_1w"] = out["probe_point_s_1w"] / out[f"probe_point_s_{w}w"]
    log(f"pma {sc.name} ({n} spheres, eps33 {path[-1]}): "
        + ", ".join(f"{k} = {v:.4g}" for k, v in out.items()))
    return [{"engine": "pma", "scene": sc.name, "particles": n, "probes": n_probes,
             "figure": k, "value": v} for k, v in out.items()]


def _yade_pool_figures(tasks: list[dict], workers: list[int], out: dict) -> None:
    """Seconds per probe point on a local pool of each worker count, relaxations/s, speed-ups
    (into ``out``, which holds the serial figure)."""
    for w in workers:
        with parallel.make_executor("local", workers=w, threads=True) as ex:
            t = time.perf_counter()
            ex.map(parallel.yade_probe_task, tasks)
            out[f"probe_point_s_{w}w"] = time.perf_counter() - t
    out["probe_relaxations_per_s"] = len(tasks) / out["probe_point_s_serial"]
    for w in workers:
        if w != 1 and 1 in workers:
            out[f"speedup_{w}w_over_1w"] = out["probe_point_s_1w"] / out[f"probe_point_s_{w}w"]


def bench_yade(name: str, workers: list[int], log, work: Path) -> list[dict]:
    import csv
    import bench_yade as by
    tmp = work / f"{name}_bench_yade.csv"
    by.main(["--scenes", name, "--threads", "1", "--work", str(work), "--csv", str(tmp)])
    with open(tmp) as fh:
        res = list(csv.DictReader(fh))[0]
    vpath = work / f"{name}_bench.toml"
    sc = scene_mod.load(vpath)
    last = len(sc.compaction_steps()) - 1
    ck = work / f"{name}_bench_run" / "state" / f"step_{last:04d}.yade.gz"
    n = int(res["particles"])
    out = {"dem_steps_per_s": float(res["dem_steps_per_s"]),
           "seconds_per_probe": float(res["seconds_per_probe"]),
           "probe_point_s_serial": float(res["seconds_per_probe_point"]),
           "median_steps_per_probe": float(res["median_steps_per_probe"])}
    names = [p for p, _ in PROBE_SETS[sc.probes.set]]
    tasks = parallel.yade_probe_tasks(vpath, ck, last, names, sc.probes.scheme)
    _yade_pool_figures(tasks, workers, out)
    log(f"yade {name} ({n} spheres): " + ", ".join(f"{k} = {v:.4g}" for k, v in out.items()))
    return [{"engine": "yade", "scene": name, "particles": n, "probes": len(tasks), "figure": k,
             "value": v} for k, v in out.items()]


def bench_yade_run_fixed(name: str, workers: list[int], log, probes: int, dem_steps: int,
                         step: int | None = None) -> list[dict]:
    """Fixed work: ``probes`` probe relaxations of exactly ``dem_steps`` DEM steps each from a
    checkpoint of runs/<name>/yade (step ``step``, default the newest), on 1..n workers: the
    pool's speed-up on the paper scale without waiting for a relaxation to converge."""
    run = REPO / "runs" / name / "yade"
    sc_path = REPO / "scenes" / f"{name}.toml"
    sc = scene_mod.load(sc_path)
    cks = sorted((run / "state").glob("step_*.yade.gz"))
    if step is not None:
        cks = [c for c in cks if c.name == f"step_{step:04d}.yade.gz"]
    if not cks:
        # make bench asks for it by default: a clone without the run still benches the rest
        log(f"yade {name}: skipped, no checkpoint "
            f"{'of step %d ' % step if step is not None else ''}in {run}/state (run `make "
            f"compact SCENE={name} ENGINE=yade` for one)")
        return []
    ck = cks[-1]
    k = int(ck.name[5:9])
    names = [p for p, _ in PROBE_SETS[sc.probes.set]]
    tasks = parallel.yade_probe_tasks(sc_path, ck, k, names, sc.probes.scheme,
                                      overrides={"tolerance": 1e-14, "max_steps": dem_steps,
                                                 "check_every": min(200, dem_steps)})[:probes]
    out = {}
    t = time.perf_counter()
    for task in tasks:
        parallel.yade_probe_task(task)
    out["probe_point_s_serial"] = time.perf_counter() - t
    out["seconds_per_probe"] = out["probe_point_s_serial"] / len(tasks)
    out["dem_steps_per_s"] = dem_steps * len(tasks) / out["probe_point_s_serial"]
    _yade_pool_figures(tasks, workers, out)
    n = sc.particles.count
    log(f"yade {name} ({n} spheres, checkpoint of step {k}, {len(tasks)} probes of {dem_steps} "
        f"DEM steps each): " + ", ".join(f"{key} = {v:.4g}" for key, v in out.items()))
    return [{"engine": "yade", "scene": f"{name}-fixed{dem_steps}", "particles": n,
             "probes": len(tasks), "figure": key, "value": v} for key, v in out.items()]


def bench_yade_run(name: str, workers: list[int], log, probes: int = 0) -> list[dict]:
    """The parallel YADE probes on a finished probe point of an existing run (runs/<name>/yade):
    where a shortened compaction costs too much (the paper scene), the run's own first probe
    point checkpoint is the state.  ``probes`` > 0 keeps only that many tasks (in set order)."""
    import csv
    run = REPO / "runs" / name / "yade"
    sc_path = REPO / "scenes" / f"{name}.toml"
    sc = scene_mod.load(sc_path)
    done = []
    if (run / "steps.csv").exists():
        with open(run / "steps.csv") as fh:
            done = [r for r in csv.DictReader(fh) if r["probe_point"] in ("1", "True")]
    if not done:
        raise SystemExit(f"bench: {run} has no finished probe point yet; run `make compact "
                         f"SCENE={name} ENGINE=yade` (it resumes) until one is recorded, or "
                         f"time fixed work from its newest checkpoint: --yade-run-dem-steps N")
    row = done[0]
    k = int(row["step"])
    ck = run / "state" / f"step_{k:04d}.yade.gz"
    names = [p for p, _ in PROBE_SETS[sc.probes.set]]
    tasks = parallel.yade_probe_tasks(sc_path, ck, k, names, sc.probes.scheme)
    if probes:
        tasks = tasks[:probes]
    n_all = len(names) * len(driver.probe_signs(sc.probes.scheme))
    serial = float(row["probe_seconds"]) * len(tasks) / n_all   # the run's own serial probes
    tm = json.loads((run / "meta.json").read_text()).get("timings", {})
    out = {"dem_steps_per_s": float(tm.get("dem_steps", 0)) /
           max(float(tm.get("seconds_relax_and_probes", 0.0)), 1e-9),
           "probe_point_s_serial": serial, "seconds_per_probe": serial / len(tasks)}
    _yade_pool_figures(tasks, workers, out)
    n = sc.particles.count
    log(f"yade {name} ({n} spheres, run's step {k}, {len(tasks)} probes): "
        + ", ".join(f"{key} = {v:.4g}" for key, v in out.items()))
    return [{"engine": "yade", "scene": name, "particles": n, "probes": len(tasks), "figure": key,
             "value": v} for key, v in out.items()]


def growth(rows: list[dict]) -> list[dict]:
    """Exponent a of figure ~ N^a per engine and figure (two or more sizes, positive values)."""
    out = []
    for engine in sorted({r["engine"] for r in rows}):
        figs = {}
        for r in rows:
            if r["engine"] == engine and r["value"] > 0 and not r["figure"].startswith("max_rel"):
                figs.setdefault(r["figure"], []).append((r["particles"], r["value"]))
        for fig, pts in figs.items():
            if len({p for p, _ in pts}) < 2:
                continue
            lx = np.log([p for p, _ in pts])
            ly = np.log([v for _, v in pts])
            a = float(np.polyfit(lx, ly, 1)[0])
            out.append({"engine": engine, "scene": "growth", "particles": "",
                        "probes": "", "figure": fig, "value": a})
    return out


def stamped(new: list[dict], load1_start: float) -> list[dict]:
    """The rows of one block of figures with when it finished (``time``, UTC) and the machine's
    1-minute load average at its start and end (``load1_start``, ``load1_end``)."""
    import datetime
    t = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    end = os.getloadavg()[0]
    return [{**r, "time": t, "load1_start": load1_start, "load1_end": end} for r in new]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="tiny,small,paper,10000",
                    help="pma sizes: scene names or sphere counts (paper scene with N spheres)")
    ap.add_argument("--yade", default="tiny,small", help="YADE scenes ('' for none)")
    ap.add_argument("--yade-runs", default="",
                    help="YADE pool figures on the first probe point of these existing runs "
                         "(runs/<scene>/yade), e.g. paper10")
    ap.add_argument("--yade-run-probes", type=int, default=0,
                    help="with --yade-runs: time only this many probes (0: the whole set)")
    ap.add_argument("--yade-run-dem-steps", type=int, default=0,
                    help="with --yade-runs: time fixed work instead, --yade-run-probes (default "
                         "2) relaxations of exactly this many DEM steps from the run's newest "
                         "checkpoint (or --yade-run-step's)")
    ap.add_argument("--yade-run-step", type=int, default=None)
    ap.add_argument("--yade-paper", default="paper10",
                    help="scene of the paper-size YADE rate from the kept state ('' : none)")
    ap.add_argument("--yade-paper-steps", default="",
                    help="timed DEM steps with -j1,-j2 (default 1000,300; --quick 300,150)")
    ap.add_argument("--states", default=str(REPO / "benchmarks" / "states"),
                    help="folder of kept converged states <scene>_eps<E>.npz for the pma sizes "
                         "('' : always compact)")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--csv", default=str(REPO / "runs" / "bench" / "bench.csv"))
    ap.add_argument("--quick", action="store_true", help="sizes tiny,small; YADE tiny")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.quick:
        args.sizes, args.yade = "tiny,small", "tiny"
    paper_steps = args.yade_paper_steps or ("300,150" if args.quick else "1000,300")
    workers = [int(w) for w in args.workers.split(",") if w]
    work = Path(args.csv).parent
    work.mkdir(parents=True, exist_ok=True)

    def log(line):
        print(line, flush=True)

    log(f"bench: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start")
    rows = []
    for size in [s for s in args.sizes.split(",") if s]:
        load0 = os.getloadavg()[0]
        rows += stamped(bench_pma(size, workers, log, Path(args.states) if args.states else None),
                        load0)
        write_csv(args.csv, rows + growth(rows))
    for name in [s for s in args.yade.split(",") if s]:
        load0 = os.getloadavg()[0]
        rows += stamped(bench_yade(name, workers, log, work), load0)
        write_csv(args.csv, rows + growth(rows))
    for name in [s for s in args.yade_runs.split(",") if s]:
        load0 = os.getloadavg()[0]
        if args.yade_run_dem_steps:
            rows += stamped(bench_yade_run_fixed(name, workers, log, args.yade_run_probes or 2,
                                                 args.yade_run_dem_steps, args.yade_run_step),
                            load0)
        else:
            rows += stamped(bench_yade_run(name, workers, log, args.yade_run_probes), load0)
        write_csv(args.csv, rows + growth(rows))
    if args.yade_paper:
        import bench_yade as by
        load0 = os.getloadavg()[0]
        rows += stamped(by.paper_rate(args.yade_paper, [1, 2],
                                      [int(n) for n in paper_steps.split(",")],
                                      100 if args.quick else 200, work, log=log), load0)
        write_csv(args.csv, rows + growth(rows))
    g = growth(rows)
    write_csv(args.csv, rows + g)
    log("growth with N (figure ~ N^a):")
    for r in g:
        log(f"  {r['engine']:4s} {r['figure']:28s} a = {r['value']:.2f}")
    log(f"bench: load average {os.getloadavg()[0]:.2f} at the end; {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
