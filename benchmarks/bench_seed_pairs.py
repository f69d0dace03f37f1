"""Two pma settings on the same packings, paired by seed: the ratio of their costs with a t interval.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_seed_pairs.py \
        --runs 'runs/small-r0-walls-n4000' 'runs/small-r0-walls-seed*-n4000' \
        --set first_order_iterations=200000 --set max_iterations=100 --set probes=hessian \
        --candidates base,memory20 [--out runs/bench/seed_pairs] [--report-only]

One compaction path through the jamming transition is one sample of its cost: which minimum
the packing falls into after a rearrangement, and how long the minimiser creeps there, differ
from seed to seed (and with round-off).  So a change of setting is judged over several seeds:
each run directory's scene and packing is compacted once per candidate (``gma.pma.driver.compact``
in this process, one after the other; start one process per candidate to use both cores), with
the ``--set`` [pma] overrides common to all and the candidate's own on top.

Printed: per record the seconds, L-BFGS evaluations (all; the steps up to the first jammed one;
the first ten jammed; the rest), Newton iterations, factorisations and not converged steps; then
for each candidate against the first the geometric mean of the per-seed ratios with its 95 %
Student t interval (for the not converged steps the mean difference).  Records go to
``<out>/<candidate>/<run name>/`` and are reused when complete.
"""
from __future__ import annotations

import argparse
import glob
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from scipy import stats  # noqa: E402
from common import TRANSITION_STEPS, path_regimes  # noqa: E402,F401
from gma import scene as scene_mod  # noqa: E402
from gma.pma import driver  # noqa: E402

CANDIDATES = {"base": {}, "memory20": {"lbfgs_memory": 20}, "memory30": {"lbfgs_memory": 30},
              "jacobi": {"first_order": "lbfgs-jacobi"}}


def parse_set(items) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        if not _:
            raise SystemExit(f"error: --set {item!r}: write key=value ([pma] keys)")
        for cast in (int, float):
            try:
                value = cast(value)
                break
            except ValueError:
                continue
        out[key] = value
    return out


def summary(record: Path) -> dict:
    d = pd.read_csv(record / "steps.csv")
    split = path_regimes(d)
    j = split["first"]
    ev = d["first_order_evaluations"]
    return {"seconds": float(d["seconds"].sum()), "evaluations": int(ev.sum()),
            "unjammed": int(split["unjammed"]["first_order_evaluations"].sum()),
            "first_ten_jammed": int(split["transition"]["first_order_evaluations"].sum()),
            "rest": int(split["after"]["first_order_evaluations"].sum()),
            "newton": int(d["iterations"].sum()), "factorizations": int(d["factorizations"].sum()),
            "not_converged": int((d["state"] == "not_converged").sum()),
            "first_jammed_eps33": float(d["eps33"].iloc[j]) if j < len(d) else np.nan}


def paired(table: pd.DataFrame, names) -> pd.DataFrame:
    rows = []
    ref = table[table.candidate == names[0]].set_index("run")
    for name in names[1:]:
        other = table[table.candidate == name].set_index("run")
        runs = sorted(set(ref.index) & set(other.index))
        for col in ("seconds", "evaluations", "unjammed", "first_ten_jammed", "rest",
                    "not_converged"):
            a, b = ref.loc[runs, col].astype(float), other.loc[runs, col].astype(float)
            diff = col == "not_converged"
            v = (b - a) if diff else np.log(b / a)
            m, se = float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v)))
            q = float(stats.t.ppf(0.975, len(v) - 1))
            lo, hi = m - q * se, m + q * se
            rows.append({"candidate": name, "against": names[0], "quantity": col, "seeds": len(v),
                         "measure": "mean difference" if diff else "geometric-mean ratio",
                         "value": m if diff else np.exp(m), "low": lo if diff else np.exp(lo),
                         "high": hi if diff else np.exp(hi)})
    return pd.DataFrame(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", required=True,
                    help="run directories (globs) with scene.toml and packing.npz")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="[pma] overrides for every candidate")
    ap.add_argument("--candidates", default="base,memory20")
    ap.add_argument("--out", default="runs/bench/seed_pairs")
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    names = a.candidates.split(",")
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown or len(names) < 2:
        print(f"error: --candidates {a.candidates!r}: two or more of {list(CANDIDATES)}",
              file=sys.stderr)
        return 2
    runs = sorted({Path(p) for pat in a.runs for p in glob.glob(str(REPO / pat))
                   if (Path(p) / "scene.toml").exists() and (Path(p) / "packing.npz").exists()})
    if len(runs) < 2:
        print(f"error: --runs {a.runs}: fewer than two run directories with scene.toml and "
              f"packing.npz", file=sys.stderr)
        return 2
    common = parse_set(a.set)
    out = REPO / a.out
    rows = []
    for name in names:
        for run in runs:
            rec = out / name / run.name
            if not (rec / "complete").exists() and not a.report_only:
                sc = scene_mod.load(run / "scene.toml").with_changes(
                    pma={**common, **CANDIDATES[name]})
                t = time.perf_counter()
                driver.compact(sc, run / "packing.npz", rec, log=lambda line: None)
                print(f"{name} {run.name}: {time.perf_counter() - t:.0f} s", flush=True)
            if (rec / "complete").exists():
                rows.append({"candidate": name, "run": run.name, **summary(rec)})
    table = pd.DataFrame(rows)
    pd.set_option("display.width", 200)
    print(table.round({"seconds": 1, "first_jammed_eps33": 3}).to_string(index=False))
    result = paired(table, names)
    print()
    print(result.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "records.csv", index=False)
    result.to_csv(out / "paired.csv", index=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
