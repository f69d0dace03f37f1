"""YADE speed figures: tiny and small (DEM steps/s, relaxation steps and seconds per probe) and
the paper size from its kept state (DEM steps/s with the machine's load).

    .venv/bin/python benchmarks/bench_yade.py [--scenes tiny,small] [--threads 1,2] [--work DIR]
    .venv/bin/python benchmarks/bench_yade.py --scenes "" --paper paper10 [--paper-steps 1000,300]

Paper size (``--paper SCENE``, ``paper_rate``): the kept state
benchmarks/states/paper_eps0.09.npz premapped affinely to eps33 = 0.10 (the die of the scene,
gma.pma.driver.map_to_die; about 26k contacts), built by benchmarks/yade_paper.py with
yadelib.Sim, then ``--paper-warmup`` DEM steps and the timed ones (``--paper-steps``: -j1's,
-j2's; -j2 is kept short) for each thread count of ``--paper-threads``, one yade process at
a time.  With each figure the machine's load during that yade process (``machine_load``):
the 1-minute load average at its start and end (/proc/loadavg; the benchmark's own process
counts in it), the mean number of runnable processes (procs_running of /proc/stat, sampled
every second, the benchmark's yade included), the other processes' CPU use over the same
interval from /proc/<pid>/stat (``other_busy_processes``: those using at least 0.1 core,
listed as pid:name:nice:cores; ``other_cpu_cores``: all others' CPU summed, in cores), the
niceness the benchmark ran at, the CPU model.  Besides steps per wall second, steps per CPU
second of the yade process (all its threads): on a shared machine the per-core speed, which
tells machines apart where the wall figure only tells loads apart.  The figures are
printed, returned as rows for bench.py's CSV, and appended to runs/bench/yade_paper_rate.csv
(one line per measurement: the history to compare machines and loads).

Tiny and small (``--scenes``):

For each scene: its packing (runs/<s>/packing.npz, built if missing) is
compacted by compact.py in a shortened variant of the scene (large
increments straight to the scene's second probe point, one probe point there) so that
the state is jammed without walking the whole path (increments of up to 0.1); then probe.py re-probes
that state with the scene's probe set for each thread count.  Prints, per
scene and thread count: DEM steps/s (3,000 plain steps, and overall in the
probe relaxations including loads and convergence checks), relaxation steps
per probe (median), seconds per probe and per probe point (all probes), and
what the compaction of the variant cost.  Nothing is asserted; the figures go
to stdout (and --csv FILE if given).

Timings on a shared machine are noisy; run it on an idle one for numbers to quote.
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import os
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
from gma import scene as scene_mod  # noqa: E402
from common import write_csv  # noqa: E402

PAPER_STATE = REPO / "benchmarks" / "states" / "paper_eps0.09.npz"
PAPER_EPS = 0.10
YADE_PAPER = REPO / "benchmarks" / "yade_paper.py"
BUSY_CORES = 0.1


def variant(scene_path: Path, work: Path) -> tuple[Path, float]:
    """A copy of the scene that reaches its second probe point (or first) in few large increments."""
    sc = scene_mod.load(scene_path)
    probes = list(sc.loading.probe_eps33)
    target = probes[1] if len(probes) > 1 else probes[0]
    text = scene_path.read_text()
    out = []
    section = None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("["):
            section = s.strip("[]")
        key = s.split("=")[0].strip() if "=" in s and not s.startswith("#") else None
        if section == "loading" and key == "final_eps33":
            line = f"final_eps33 = {target!r}"
        elif section == "loading" and key == "increment":
            line = f"increment = {min(0.1, target / 2)!r}"
        elif section == "loading" and key == "probe_eps33":
            line = f"probe_eps33 = [{target!r}]"
        elif section == "scene" and key == "name":
            line = f'name = "{sc.name}_bench"'
        out.append(line)
    if not any(l.strip().startswith("increment") for l in out):
        out = [l if l.strip() != "[loading]" else f"[loading]\nincrement = {min(0.1, target / 2)!r}"
               for l in out]
    path = work / f"{sc.name}_bench.toml"
    path.write_text("\n".join(out) + "\n")
    return path, target


def yade(args, log: Path) -> float:
    t0 = time.time()
    with open(log, "w") as fh:
        r = subprocess.run(args, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        sys.exit(f"bench_yade: {' '.join(map(str, args))} failed (exit {r.returncode}); see {log}")
    return time.time() - t0


# --------------------------------------------------------------------------
# the machine's load
# --------------------------------------------------------------------------
def _proc_times() -> dict:
    """{pid: (cpu seconds, ppid, comm, nice)} of every process now (/proc/<pid>/stat)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                text = fh.read()
        except OSError:
            continue
        comm = text[text.index("(") + 1:text.rindex(")")]
        f = text[text.rindex(")") + 2:].split()
        # fields after comm: state(3) ppid(4) ... utime(14) stime(15) ... nice(19), 1-based
        out[int(d)] = ((int(f[11]) + int(f[12])) / tick, int(f[1]), comm, int(f[16]))
    return out


def _tree(times: dict, root: int) -> set:
    pids = {root}
    grew = True
    while grew:
        grew = False
        for pid, (_, ppid, _, _) in times.items():
            if ppid in pids and pid not in pids:
                pids.add(pid)
                grew = True
    return pids


def _loadavg() -> float:
    with open("/proc/loadavg") as fh:
        return float(fh.read().split()[0])


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "?"


def _procs_running() -> int:
    with open("/proc/stat") as fh:
        for line in fh:
            if line.startswith("procs_running"):
                return int(line.split()[1])
    return 0


def machine_load(cmd, **popen) -> tuple[int, dict]:
    """Run ``cmd`` and measure what else the machine did meanwhile: (return code, load dict)."""
    import subprocess
    load0 = _loadavg()
    t_a = _proc_times()
    w0 = time.time()
    proc = subprocess.Popen(cmd, **popen)
    mine = {os.getpid(), proc.pid}
    seen = dict(t_a)
    running = []
    while proc.poll() is None:       # follow the child's process tree while it runs
        try:
            proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        running.append(_procs_running())
        now = _proc_times()
        mine |= _tree(now, proc.pid)
        seen.update({p: v for p, v in now.items() if p not in t_a})
    wall = time.time() - w0
    t_b = _proc_times()
    busy, other = [], 0.0
    for pid, (cpu, _, comm, nice) in {**seen, **t_b}.items():
        if pid in mine:
            continue
        start = t_a[pid][0] if pid in t_a else 0.0
        end = t_b[pid][0] if pid in t_b else seen[pid][0]
        cores = max(0.0, end - start) / max(wall, 1e-9)
        other += cores
        if cores >= BUSY_CORES:
            busy.append(f"{pid}:{comm}:nice{nice}:{cores:.2f}")
    return proc.returncode, {"load1_start": load0, "load1_end": _loadavg(),
                             "runnable_mean": float(np.mean(running)) if running else math.nan,
                             "other_busy_processes": len(busy), "other_cpu_cores": other,
                             "busy": " ".join(busy), "nice": os.nice(0),
                             "cores": os.cpu_count(), "cpu": cpu_model(), "wall_seconds": wall}


# --------------------------------------------------------------------------
# the paper size from its kept state
# --------------------------------------------------------------------------
def paper_start(scene, work: Path, state: Path = PAPER_STATE, eps: float = PAPER_EPS) -> Path:
    """The kept state premapped to eps33 = ``eps`` in the scene's die: a start npz."""
    from gma.pma import driver
    with np.load(state) as z:
        x, eps0 = np.array(z["positions"], dtype=float), float(z["eps33"])
    if len(x) != scene.particles.count:
        raise SystemExit(f"bench_yade: {state} has {len(x)} spheres, {scene.source} wants "
                         f"{scene.particles.count}")
    A0, c0, _, _ = driver.compaction_die(scene.box0, eps0)
    A, c, _, _ = driver.compaction_die(scene.box0, eps)
    out = work / f"{scene.name}_start_eps{eps:g}.npz"
    np.savez(out, positions=driver.map_to_die(A0, c0, x, A, c), A=A, c=c, eps33=eps,
             source=str(state))
    return out


def paper_rate(name: str = "paper10", threads=(1, 2), steps=(1000, 300), warmup: int = 200,
               work: Path = REPO / "runs" / "bench", state: Path = PAPER_STATE,
               history: Path | None = None, log=print) -> list[dict]:
    """DEM steps/s at the paper size (module docstring) per thread count; rows of bench.csv."""
    import datetime
    import platform
    import subprocess
    work.mkdir(parents=True, exist_ok=True)
    scene_path = REPO / "scenes" / f"{name}.toml"
    sc = scene_mod.load(scene_path)
    start = paper_start(sc, work, state)
    rows, hist = [], []
    for th, n in zip(threads, steps):
        out = work / f"{name}_rate_j{th}.json"
        out.unlink(missing_ok=True)
        cmd = ["yade", f"-j{th}", "-n", "-x", str(YADE_PAPER), "rate", "--scene", str(scene_path),
               "--start", str(start), "--out", str(out), "--warmup", str(max(warmup // th, 50)),
               "--steps", str(n)]
        logf = work / f"{name}_rate_j{th}.log"
        with open(logf, "w") as fh:
            rc, load = machine_load(cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT,
                                    env=dict(os.environ, OMP_NUM_THREADS=str(th)))
        if rc != 0 or not out.exists():
            sys.exit(f"bench_yade: {' '.join(cmd)} failed (exit {rc}); see {logf}")
        d = json.loads(out.read_text())
        log(f"yade {name} paper size -j{th} ({d['particles']} spheres, {d['start_contacts']} "
            f"contacts at eps33 = {PAPER_EPS} from {state.name}): {d['dem_steps_per_s']:.1f} DEM "
            f"steps/s, {d['dem_steps_per_cpu_s']:.1f} per CPU second ({d['steps']} steps after "
            f"{d['warmup_steps']} of warm-up; YADE on {d['threads']} thread(s)); load average "
            f"{load['load1_start']:.2f} -> {load['load1_end']:.2f}, "
            f"{load['runnable_mean']:.1f} runnable on average, "
            f"{load['other_busy_processes']} other busy process(es) "
            f"({load['other_cpu_cores']:.2f} cores used by others: {load['busy'] or 'none'}), "
            f"nice {load['nice']}, {load['cores']} cores ({load['cpu']})")
        base = {"engine": "yade", "scene": f"{name}-state{PAPER_EPS:g}", "particles": d["particles"],
                "probes": ""}
        for fig, v in (("dem_steps_per_s", d["dem_steps_per_s"]),
                       ("dem_steps_per_cpu_s", d["dem_steps_per_cpu_s"]),
                       ("runnable_mean", load["runnable_mean"]),
                       ("load1_start", load["load1_start"]),
                       ("load1_end", load["load1_end"]),
                       ("other_busy_processes", load["other_busy_processes"]),
                       ("other_cpu_cores", load["other_cpu_cores"]), ("nice", load["nice"])):
            rows.append({**base, "figure": f"{fig}_j{th}", "value": v,
                         "detail": load["busy"] if fig.startswith("other") else ""})
        hist.append({"time": datetime.datetime.now().isoformat(timespec="seconds"),
                     "host": platform.node(), "cpu": load["cpu"], "cores": load["cores"],
                     "scene": name, "state": state.name, "eps33": PAPER_EPS,
                     "particles": d["particles"], "contacts": d["start_contacts"],
                     "threads": d["threads"], "warmup_steps": d["warmup_steps"],
                     "steps": d["steps"], "dem_steps_per_s": d["dem_steps_per_s"],
                     "dem_steps_per_cpu_s": d["dem_steps_per_cpu_s"], "seconds": d["seconds"],
                     "cpu_seconds": d["cpu_seconds"], "dt": d["dt"], **{k: load[k] for k in (
                         "load1_start", "load1_end", "runnable_mean", "other_busy_processes", "other_cpu_cores",
                         "nice", "busy", "wall_seconds")}})
    history = history or work / "yade_paper_rate.csv"
    _append_csv(history, hist)
    return rows


def _append_csv(path: Path, rows: list[dict]) -> None:
    old = []
    if path.exists():
        with open(path) as fh:
            old = list(csv.DictReader(fh))
    write_csv(path, old + rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", default="tiny,small")
    p.add_argument("--paper", default="", help="scene of the paper-size rate (e.g. paper10; '' none)")
    p.add_argument("--paper-threads", default="1,2")
    p.add_argument("--paper-steps", default="1000,300", help="timed DEM steps per thread count")
    p.add_argument("--paper-warmup", type=int, default=200)
    p.add_argument("--threads", default="1,2")
    p.add_argument("--work", default=str(REPO / "runs" / "bench"))
    p.add_argument("--csv", default="")
    args = p.parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for name in [s for s in args.scenes.split(",") if s]:
        scene_path = REPO / "scenes" / f"{name}.toml"
        pk = REPO / "runs" / name / "packing.npz"
        if not pk.exists():
            subprocess.run([sys.executable, "-m", "gma", "packing", name, "--out", str(pk)],
                           cwd=REPO, check=True)
        vpath, target = variant(scene_path, work)
        run = work / f"{name}_bench_run"
        last = len(scene_mod.load(vpath).compaction_steps()) - 1
        ck = run / "state" / f"step_{last:04d}.yade.gz"
        if not ck.exists():
            if run.exists():
                import shutil
                shutil.rmtree(run)
            t = yade(["yade", "-n", "-x", "yade_scripts/compact.py", "--scene", vpath, "--packing", pk,
                      "--out", run, "--threads", "1"], work / f"{name}_compact.log")
            with open(run / "steps.csv") as fh:
                steps = list(csv.DictReader(fh))
            print(f"{name}: compacted to eps33 = {target} in {last} increments: {t:.1f} s, relaxation "
                  f"steps {[int(r['iterations']) for r in steps]}", flush=True)
        for th in [int(t) for t in args.threads.split(",") if t]:
            out = work / f"{name}_probe_j{th}.json"
            t = yade(["yade", f"-j{th}", "-n", "-x", "yade_scripts/probe.py", "--scene", vpath,
                      "--state", ck, "--out", out, "--quiet", "--rate-steps", "3000"], work / f"{name}_probe_j{th}.log")
            d = json.loads(out.read_text())
            rows = d["rows"]
            its = [r["iterations"] for r in rows]
            secs = [r["seconds"] for r in rows]
            res = {"scene": name, "threads": th, "particles": d["scene"]["particles"]["count"],
                   "contacts": d["base"]["n_contacts"] + d["base"]["n_wall_contacts"],
                   "eps33": target, "probes": len(rows),
                   "dem_steps_per_s": d["dem_steps_per_second"],
                   "probe_steps_per_s": sum(its) / sum(secs),
                   "median_steps_per_probe": statistics.median(its),
                   "seconds_per_probe": statistics.mean(secs),
                   "seconds_per_probe_point": sum(secs), "wall_seconds": t}
            results.append(res)
            print(f"{name} -j{th}: {res['particles']} spheres, {res['contacts']} contacts at eps33 = "
                  f"{target}: {res['dem_steps_per_s']:.0f} DEM steps/s ({res['probe_steps_per_s']:.0f} "
                  f"in probes, with loads and checks), {res['median_steps_per_probe']:.0f} "
                  f"relaxation steps per probe (median), {res['seconds_per_probe']:.2f} s per probe, "
                  f"{res['seconds_per_probe_point']:.1f} s per probe point of {len(rows)} probes",
                  flush=True)
    if args.paper:
        prow = paper_rate(args.paper, [int(t) for t in args.paper_threads.split(",") if t],
                          [int(n) for n in args.paper_steps.split(",") if n], args.paper_warmup,
                          work)
        results += [{"scene": r["scene"], "figure": r["figure"], "value": r["value"]} for r in prow]
    if args.csv:
        write_csv(args.csv, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
