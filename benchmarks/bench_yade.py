"""YADE speed figures for tiny and small: DEM steps/s, relaxation steps and seconds per probe.

    .venv/bin/python benchmarks/bench_yade.py [--scenes tiny,small] [--threads 1,2] [--work DIR]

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
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from gma import scene as scene_mod  # noqa: E402
from common import write_csv  # noqa: E402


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", default="tiny,small")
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
    if args.csv:
        write_csv(args.csv, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
