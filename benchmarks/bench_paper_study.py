"""The whole pma paper study, candidates side by side, one process each, started together:
'base' (the scene as it is), 'surrogate' (the harmonic surrogate of the unjammed steps,
pma.unjammed_surrogate = --budget), 'memory20' and 'memory30' (pma.lbfgs_memory), and
'python-burst' (the L-BFGS loop in Python, as before gma.pma.compiled_lbfgs: the same record
as 'base' but the seconds, which the table checks).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_paper_study.py \
        [--scene scenes/paper.toml] [--packing runs/paper10/packing.npz] \
        [--candidates base,surrogate] [--budget 40000] [--out runs/bench/paper_study] \
        [--seeds-glob 'reference/paper10-seed*/pma'] [--report-only]

Each candidate is the scene with its [pma] change, run by ``python -m gma.pma compact`` into
``<out>/<candidate>/pma`` (a record like any other: interrupted, it resumes, and the figures
then cover the last invocation only; meta.json says so) and fitted.  The processes run at the
same time, so they share the machine's load: compare them with each other, not with a figure
taken another day.  Printed and written to ``<out>/paper_study.csv``:

* per candidate: wall and CPU seconds of its process (os.wait4), the CPU seconds in the
  unjammed steps, at the transition (the first ten jammed steps) and after, with their
  L-BFGS evaluations; the eps33 of the first jammed step;
* the path's outcome against the path-to-path variation: for each exact-tangent component
  C11, C33, C13, C44, C66 at the probe points the seed members also have, the difference
  between the candidates over sqrt(2) times the seed members' standard deviation there (a
  difference within about 2 of that is what another sample of the protocol gives).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from common import TRANSITION_STEPS, path_regimes  # noqa: E402,F401
from gma import scene as scene_mod  # noqa: E402

# candidate -> its [pma] changes (budget substituted)
CANDIDATES = {"base": {}, "surrogate": {"unjammed_surrogate": "budget"},
              "memory20": {"lbfgs_memory": 20}, "memory30": {"lbfgs_memory": 30},
              "python-burst": {}}
# candidate -> Python run in its process before the compaction: 'python-burst' is the code
# before gma.pma.compiled_lbfgs (the L-BFGS loop in Python; the same iterates, so the same
# record but the seconds)
PROCESS_SETUP = {"python-burst": "from gma.pma import minimize; minimize.set_compiled_burst(False)"}
COMPONENTS = ("C11", "C33", "C13", "C44", "C66")


def scene_of(base, name: str, budget: int):
    changes = {k: (budget if v == "budget" else v) for k, v in CANDIDATES[name].items()}
    sc = base.with_changes(scene={"name": f"{base.name}-{name}"})
    return sc.with_changes(pma=changes) if changes else sc


def launch(sc, packing: Path, out: Path, setup: str = "") -> subprocess.Popen:
    out.mkdir(parents=True, exist_ok=True)
    scene_file = out / "scene.toml"
    if not scene_file.exists():
        scene_file.write_text(scene_mod.to_toml(sc))
    log = open(out / "compact.log", "a")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    entry = (["-c", f"import sys; {setup}; from gma.pma.__main__ import main; "
              f"sys.argv[0] = 'gma.pma'; sys.exit(main())"] if setup else ["-m", "gma.pma"])
    return subprocess.Popen([sys.executable, *entry, "compact", str(scene_file),
                             "--packing", str(packing), "--out", str(out / "pma")],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)


def run_side_by_side(cands: dict, packing: Path) -> dict:
    """{name: (wall s, CPU s, exit code)} of the processes, started together."""
    procs, t0 = {}, time.perf_counter()
    for name, (sc, out) in cands.items():
        procs[name] = launch(sc, packing, out, PROCESS_SETUP.get(name, ""))
        print(f"{name}: started, pid {procs[name].pid}, log {out / 'compact.log'}", flush=True)
    times = {}
    by_pid = {p.pid: n for n, p in procs.items()}
    while by_pid:
        pid, status, usage = os.wait4(-1, 0)
        if pid not in by_pid:
            continue
        name = by_pid.pop(pid)
        times[name] = (time.perf_counter() - t0, usage.ru_utime + usage.ru_stime,
                       os.waitstatus_to_exitcode(status))
        print(f"{name}: finished (exit {times[name][2]}) after {times[name][0]:.0f} s wall, "
              f"{times[name][1]:.0f} s CPU", flush=True)
    return times


def regimes(steps: pd.DataFrame) -> dict:
    """CPU-less split of a record's steps: seconds and L-BFGS evaluations of the unjammed
    steps, the first TRANSITION_STEPS jammed ones, and the rest; the first jammed eps33."""
    split = path_regimes(steps)
    first = split["first"]
    out = {"first_jammed_eps33": float(steps["eps33"].iloc[first]) if first < len(steps)
           else np.nan,
           "not_converged": int((steps["state"] == "not_converged").sum())}
    for k in ("unjammed", "transition", "after"):
        part = split[k]
        out[f"{k}_s"] = float(part["seconds"].sum())
        out[f"{k}_evaluations"] = int(part["first_order_evaluations"].sum())
    return out


def seed_spread(pattern: str) -> pd.DataFrame:
    """Per eps33 and component: the seed members' standard deviation of the exact tangent."""
    frames = [pd.read_csv(p / "tangent.csv") for p in sorted(REPO.glob(pattern))
              if (p / "tangent.csv").exists()]
    if len(frames) < 2:
        return pd.DataFrame()
    allc = pd.concat(frames)
    allc["eps33"] = allc["eps33"].round(6)
    return allc.groupby("eps33")[[f"hess_{c}" for c in COMPONENTS]].std(ddof=1)


def compare(a: Path, b: Path, spread: pd.DataFrame) -> pd.DataFrame:
    """z = (C_b - C_a) / (sqrt(2) sd_seeds) per shared probe point and component."""
    ta, tb = (pd.read_csv(p / "tangent.csv").assign(eps33=lambda d: d["eps33"].round(6))
              .set_index("eps33") for p in (a, b))
    rows = []
    for e in sorted(set(ta.index) & set(tb.index) & set(spread.index)):
        row = {"eps33": e}
        for c in COMPONENTS:
            col = f"hess_{c}"
            row[f"rel_{c}"] = (tb.at[e, col] - ta.at[e, col]) / ta.at[e, col]
            row[f"z_{c}"] = (tb.at[e, col] - ta.at[e, col]) / (np.sqrt(2) * spread.at[e, col])
        rows.append(row)
    return pd.DataFrame(rows)


def records_equal(a: Path, b: Path) -> bool:
    """steps.csv and tangent.csv of two records equal as text in every column but the seconds
    (tests/record_compare.py's comparison, the one the kept records are held to)."""
    sys.path.insert(0, str(REPO / "tests"))
    from record_compare import compare_table
    return not any(compare_table(a / name, b / name) for name in ("steps.csv", "tangent.csv"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="scenes/paper.toml")
    ap.add_argument("--packing", default="runs/paper10/packing.npz")
    ap.add_argument("--candidates", default="base,surrogate")
    ap.add_argument("--budget", type=int, default=40000)
    ap.add_argument("--out", default="runs/bench/paper_study")
    ap.add_argument("--seeds-glob", default="reference/paper10-seed*/pma")
    ap.add_argument("--report-only", action="store_true",
                    help="only the comparison of the records already in --out")
    a = ap.parse_args(argv)
    base = scene_mod.load(REPO / a.scene)
    out = REPO / a.out
    names = a.candidates.split(",")
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        print(f"error: --candidates {unknown}: known are {list(CANDIDATES)}", file=sys.stderr)
        return 2
    cands = {n: (scene_of(base, n, a.budget), out / n) for n in names}
    times = {} if a.report_only else run_side_by_side(cands, REPO / a.packing)
    rows = []
    for n, (sc, d) in cands.items():
        rec = d / "pma"
        if not (rec / "complete").exists():
            print(f"{n}: {rec} is not complete; run without --report-only", file=sys.stderr)
            continue
        subprocess.run([sys.executable, "-m", "gma", "fit", str(rec)], cwd=REPO, check=True,
                       capture_output=True)
        meta = json.loads((rec / "meta.json").read_text())
        wall, cpu, code = times.get(n, (np.nan, np.nan, 0))
        rows.append({"candidate": n, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
                     "record_s": round(meta["timings"]["seconds_total"], 1),
                     "invocations": meta["timings"].get("invocations", 1),
                     **regimes(pd.read_csv(rec / "steps.csv"))})
    if not rows:
        return 1
    table = pd.DataFrame(rows)
    print(table.to_string(index=False))
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "paper_study.csv", index=False)
    if "base" in names and "python-burst" in names:
        same = records_equal(cands["base"][1] / "pma", cands["python-burst"][1] / "pma")
        print(f"\nbase and python-burst records equal but the seconds: {same}")
    if len(rows) >= 2:
        spread = seed_spread(a.seeds_glob)
        if spread.empty:
            print(f"no seed members at {a.seeds_glob}: the path comparison needs two or more")
            return 0
        z = compare(cands[names[0]][1] / "pma", cands[names[1]][1] / "pma", spread)
        z.to_csv(out / "paper_study_paths.csv", index=False)
        zcols = [f"z_{c}" for c in COMPONENTS]
        print(f"\n{names[1]} against {names[0]}: (C_b - C_a) / (sqrt(2) sd of the seeds), at the "
              f"{len(z)} probe points both have with the seed members:")
        print(z.to_string(index=False, float_format=lambda v: f"{v:+.2f}"))
        allz = z[zcols].to_numpy().ravel()
        print(f"rms z {np.sqrt(np.mean(allz ** 2)):.2f}, largest |z| {np.max(np.abs(allz)):.2f} "
              f"over {allz.size} values")
    return 0


if __name__ == "__main__":
    sys.exit(main())
