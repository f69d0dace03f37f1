"""Speed of the GMA fit: seconds to fit 41 probe points (the paper's count).

    .venv/bin/python benchmarks/bench_fit.py [--points 41] [--repeat 3] [--csv FILE]

Four sets of 41 measured stiffnesses, each fitted with gma.fit.fit:

exact      C from feasible parameters along a compaction-like path (Kn, Ks
           growing, a20 -> -0.5, a40 -> 1.9, a'20 growing): the exact
           inverse finds them (the common case when the five TI components
           are in the model's image).
noisy      the same with 1 % noise on the five TI components and their sd
           given (still mostly exact; uncertainties by the sandwich formula).
infeasible C that no feasible parameter set reproduces (C44 twice the GMA
           value): the multi-start search with active constraints.
pipeline   gma.fitrun.fit_row on synthetic probe rows (paper9, central, a Hertz
           contact network per point, no contacts): probes -> C -> fit.

The first call builds the cached grids (a'20 grid of the exact inverse, the
start grid); that one-off cost is printed separately.  Figures: the best of
``--repeat`` runs by CPU time; wall and CPU seconds are both printed (on a
shared machine the CPU seconds are the figure to compare with the 5 s target).
Nothing is asserted (speed is measured, not tested).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from gma import fit as F  # noqa: E402
from gma import model  # noqa: E402
from gma import fitrun, probes  # noqa: E402
from gma.record import STEP_COLUMNS  # noqa: E402
from common import write_csv  # noqa: E402


def path_params(n: int) -> list:
    t = np.linspace(0.0, 1.0, n)
    out = []
    for x in t:
        kn = 1e8 * 10 ** (2 * x)
        out.append(model.TIParams(kn, kn * (0.05 + 0.25 * x), -0.5 * x, 1.9 * x, -0.3 + 1.5 * x))
    return out


def sets(n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    ps = path_params(n)
    exact = [model.stiffness(p) for p in ps]
    noisy = []
    for C in exact:
        ti = F.measured(C).ti
        noisy.append(({k: ti[k] * (1 + 0.01 * rng.normal()) for k in F.TI5},
                      {k: 0.01 * abs(ti[k]) for k in F.TI5}))
    infeasible = []
    for C in exact:
        D = C.copy()
        D[3, 3] *= 2.0
        D[4, 4] *= 2.0
        infeasible.append(D)
    return {"exact": exact, "noisy": noisy, "infeasible": infeasible}


def pipeline_inputs(n: int):
    out = []
    for k in range(n):
        net = probes.random_network(n_contacts=1500, eps_c=2e-3 + 4e-2 * k / max(n - 1, 1),
                                    seed=k)
        rows, E0 = probes.synthetic_rows(net, "paper9", 1e-4, "central", step=k)
        step = {c: 0.0 for c in STEP_COLUMNS}
        step.update(step=k, eps33=0.01 * k, volume=net.V, energy=E0, sigma11=net.sigma[0],
                    sigma22=net.sigma[1], sigma33=net.sigma[2], rel_density=0.6)
        out.append((step, pd.DataFrame(rows)))
    return out


def run_set(name, items):
    flags = {"exact": 0, "constraint_active": 0}
    t0 = time.perf_counter()
    c0 = time.process_time()
    for it in items:
        if name == "noisy":
            r = F.fit(it[0], sd=it[1])
        elif name == "pipeline":
            row, _ = fitrun.fit_row(it[0], it[1], "central")
            flags["exact"] += int(row["exact"])
            continue
        else:
            r = F.fit(it)
        flags["exact"] += int(r.exact)
        flags["constraint_active"] += int("constraint_active" in r.flags)
    return time.perf_counter() - t0, time.process_time() - c0, flags


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=41)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--csv", default=None)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    F._moment_grid("closed")
    F._start_grid("closed")
    warm = time.perf_counter() - t0
    print(f"one-off: cached grids built in {warm:.3f} s")
    data = sets(args.points)
    data["pipeline"] = pipeline_inputs(args.points)
    rows = []
    for name, items in data.items():
        best, cpu, info = min((run_set(name, items) for _ in range(args.repeat)),
                              key=lambda x: x[1])
        print(f"{name:10s} {len(items)} points: {best:7.3f} s wall, {cpu:7.3f} s CPU  "
              f"({1e3 * cpu / len(items):6.1f} ms CPU/point; exact {info['exact']}/{len(items)}"
              + (f", constraint active {info['constraint_active']}" if name != "pipeline" else "")
              + ")")
        rows.append({"set": name, "points": len(items), "seconds": best, "cpu_seconds": cpu,
                     "ms_per_point": 1e3 * cpu / len(items), "exact": info["exact"]})
    if args.csv:
        write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
