"""The compaction steps at the jamming transition, one minimiser against another, side by side.

    nice -n 5 .venv/bin/python benchmarks/bench_jamming_steps.py \
        [--run runs/paper10-seed4] [--steps 5,6,7,9] [--half] [--scene S] [--packing P] \
        [--case RUN STEPS SCENE PACKING ...] [--candidates baseline,...] [--csv out.csv] \
        [--dot-check N]

The table of the commit that made first_order_stall (paper steps 0.05 and 0.055 from a
pma paper run's own checkpoints, paper10-seed4's step 0.07):

    nice -n 5 .venv/bin/python benchmarks/bench_jamming_steps.py \
        --case runs/jamspeed/paper-dotfix 10,11 scenes/paper.toml runs/paper10/packing.npz \
        --case runs/paper10-seed4 7 - - --candidates baseline,stall-3000,stall-10000

Each measured step starts where the real run's step started: the checkpoint
``<run>/pma/state/step_NNNN.npz`` of the step before, mapped into the step's die
(gma.pma.driver.compaction_die and map_to_die, as the driver does).  ``--half``
measures the steps of scenes/paper.toml instead (0.005 increments): the
checkpoint of step k of the 0.01 run, at eps33 = 0.01 k, mapped to eps33 + 0.005,
relaxed with scenes/paper.toml's [pma] section (its particles are those of
paper10: same count, seed, density, aspect).  Every candidate relaxes every
step from the same start, one after the other in this process, with the
driver's relax_increment (the scene's tolerance, budgets, unjammed energy
floor) and the candidate's options on top; classified with driver.classify.

Columns: seconds, energy-gradient evaluations (all of them: L-BFGS, line
searches, Newton), of them first-order ones, factorisations, Newton steps,
state (jammed = residual below the scene's tolerance; unjammed = energy below
the floor; not_converged), residual, the final energy E and E relative to the
baseline's.  Different minimisers may end in different minima after a
rearrangement (the energies then differ by more than round-off): expected.

``--dot-check N``: N L-BFGS evaluations from the first case's start with
gma.pma.minimize's own dot products and with numpy's (threaded BLAS), side by side.
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
from gma import scene as scene_mod  # noqa: E402
from gma.packing import load_packing  # noqa: E402
from gma.pma import driver, kernel  # noqa: E402
from gma.pma.minimize import NewtonOptions, set_dot_product  # noqa: E402
from gma.pma.system import System  # noqa: E402

# name -> (NewtonOptions fields on top of relax_increment's, scene [pma] overrides)
CANDIDATES = {
    # the default: L-BFGS until the residual is below first_order_until (1e-5), then Newton
    "baseline": ({}, {}),
    "lbfgs-1e-2": ({}, {"first_order_until": 1e-2}),
    "lbfgs-1e-1": ({}, {"first_order_until": 1e-1}),
    "lbfgs-1e-3": ({}, {"first_order_until": 1e-3}),
    "lbfgs-1e-4": ({}, {"first_order_until": 1e-4}),
    "newton": ({}, {"first_order_until": 0.0}),
    "fire": ({}, {"first_order": "fire"}),
    # L-BFGS with the Gauss-Newton Hessian's diagonal blocks as its initial inverse Hessian
    "jacobi": ({"first_order": "lbfgs-jacobi"}, {}),
    "jacobi-50": ({"first_order": "lbfgs-jacobi", "precondition_every": 50}, {}),
    "jacobi-1000": ({"first_order": "lbfgs-jacobi", "precondition_every": 1000}, {}),
    # L-BFGS with the factorised (shifted) Gauss-Newton Hessian as its initial inverse Hessian
    "hessian": ({"first_order": "lbfgs-hessian"}, {}),
    "hessian-1000": ({"first_order": "lbfgs-hessian", "precondition_every": 1000}, {}),
    "lbfgs-m20": ({"lbfgs_memory": 20}, {}),
    "lbfgs-m30": ({"lbfgs_memory": 30}, {}),
    "lbfgs-m50": ({"lbfgs_memory": 50}, {}),
    "lbfgs-m5": ({"lbfgs_memory": 5}, {}),
    "stall-1000": ({"first_order_stall": 1000}, {}),
    "stall-3000": ({"first_order_stall": 3000}, {}),
    "stall-10000": ({"first_order_stall": 10000}, {}),
}


def relax(system, x, sc, extra):
    options = driver.increment_options(sc, driver.unjammed_floor(system))
    return system.relax(x, sc.pma.tolerance, replace(options, **extra))


def starts(run: Path, steps, half: bool, scene=None, packing=None):
    """(scene, packing radii, [(step label, eps33 from, eps33 to, positions)])."""
    sc = scene_mod.load(scene or run / "scene.toml")
    pk = load_packing(packing or run / "packing.npz")
    path = sc.compaction_steps()
    states = run / "pma" / "state" if (run / "pma" / "state").is_dir() else run / "state"
    out = []
    for k in steps:
        if half:
            x = driver.load_checkpoint(states / f"step_{k:04d}.npz")
            out.append((f"{path[k] + 0.005:.3f}", path[k], round(path[k] + 0.005, 12), x))
        else:
            x = driver.load_checkpoint(states / f"step_{k - 1:04d}.npz")
            out.append((f"{path[k]:.3f}", path[k - 1], path[k], x))
    if half and scene is None:
        sc = scene_mod.load(REPO / "scenes" / "paper.toml")
    return sc, pk.radii, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default="runs/paper10-seed4")
    ap.add_argument("--steps", default="5,6,7,9")
    ap.add_argument("--half", action="store_true")
    ap.add_argument("--scene", default=None, help="the run's scene (default <run>/scene.toml)")
    ap.add_argument("--packing", default=None, help="default <run>/packing.npz")
    ap.add_argument("--case", nargs=4, action="append", default=None,
                    metavar=("RUN", "STEPS", "SCENE", "PACKING"),
                    help="more runs in one table (repeatable; replaces --run/--steps/--scene/"
                         "--packing): a record directory with state/ checkpoints, its steps, "
                         "its scene and packing ('-': <run>/scene.toml, <run>/packing.npz)")
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--dot-check", type=int, default=0, metavar="N",
                    help="instead: N L-BFGS evaluations from the first case's start with "
                         "minimize's own dot products and with numpy's (BLAS), seconds each")
    ap.add_argument("--csv", default=None)
    a = ap.parse_args(argv)
    specs = a.case or [(a.run, a.steps, a.scene or "-", a.packing or "-")]
    names = a.candidates.split(",")
    rows = []
    if a.dot_check:
        run_, steps_, scene_, packing_ = specs[0]
        run = Path(run_) if Path(run_).is_absolute() else REPO / run_
        sc0, radii, cases = starts(run, [int(steps_.split(",")[0])], a.half,
                                   None if scene_ == "-" else scene_,
                                   None if packing_ == "-" else packing_)
        dot_check(sc0, radii, cases[0], a.dot_check)
        return
    for run_, steps_, scene_, packing_ in specs:
        run = Path(run_) if Path(run_).is_absolute() else REPO / run_
        steps = [int(s) for s in steps_.split(",")]
        sc0, radii, cases = starts(run, steps, a.half, None if scene_ == "-" else scene_,
                                   None if packing_ == "-" else packing_)
        rows += measure(sc0, radii, cases, names, f"{sc0.name}:")
    report(rows, names, a.csv)


def dot_check(sc, radii, case, n):
    """n L-BFGS evaluations (one burst, no Newton) from the case's start, with minimize's own
    dot products and with numpy's ``a @ b`` (threaded BLAS): seconds and final energy of each."""
    label, e0, e1, x_prev = case
    A0, c0, _, _ = driver.compaction_die(sc.box0, e0)
    A, c, pts, nrm = driver.compaction_die(sc.box0, e1)
    x = driver.map_to_die(A0, c0, x_prev, A, c)
    options = NewtonOptions(max_iterations=1, first_order_until=sc.pma.first_order_until,
                            first_order_iterations=n)
    for name, kind in (("own loop", "own"), ("numpy a @ b", "blas")):
        previous = set_dot_product(kind)
        try:
            s = System(radii, kernel.Law.from_scene(sc), pts, nrm, c)
            s.fun(x.ravel())          # compiled kernels loaded before the clock starts
            t = time.perf_counter()
            r = s.relax(x, sc.pma.tolerance, options)
            dt = time.perf_counter() - t
        finally:
            set_dot_product(previous)
        print(f"{label} {name:>12}: {r.fallback_iterations} L-BFGS evaluations, {dt:.2f} s "
              f"({1e3 * dt / max(r.evaluations, 1):.2f} ms per evaluation), E = {r.energy:.6e} J",
              flush=True)


def measure(sc0, radii, cases, names, prefix=""):
    """Every candidate on every case: the table rows."""
    law = kernel.Law.from_scene(sc0)
    rows = []
    for label, e0, e1, x_prev in cases:
        label = prefix + label
        A0, c0, _, _ = driver.compaction_die(sc0.box0, e0)
        A, c, pts, nrm = driver.compaction_die(sc0.box0, e1)
        x = driver.map_to_die(A0, c0, x_prev, A, c)
        ref_E = None
        for name in names:
            extra, pma = CANDIDATES[name]
            sc = sc0.with_changes(pma=pma) if pma else sc0
            s = System(radii, law, pts, nrm, c)
            s.evaluations = 0
            t = time.perf_counter()
            r = relax(s, x, sc, extra)
            dt = time.perf_counter() - t
            m = s.measure(r.x.reshape(-1, 3), 1.0)
            state = driver.classify(s, m, sc)
            floor = driver.unjammed_floor(s)
            if ref_E is None:
                ref_E = m["energy"]
            row = {"step": label, "candidate": name, "seconds": round(dt, 2),
                   "evaluations": s.evaluations, "first_order": r.fallback_iterations,
                   "factorizations": r.factorizations, "newton": r.newton_iterations,
                   "state": state, "residual": f"{m['residual']:.1e}",
                   "energy_J": f"{m['energy']:.6e}", "E/floor": f"{m['energy'] / floor:.3g}",
                   "dE_rel": f"{(m['energy'] - ref_E) / ref_E:+.1e}" if ref_E else "",
                   "rattlers": int(s.rattlers(r.x).sum())}
            rows.append(row)
            print("  ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return rows


def report(rows, names, csv_path=None):
    """The table, the totals per candidate, and the csv."""
    keys = list(rows[0])
    widths = {k: max(len(k), *(len(str(r[k])) for r in rows)) for k in keys}
    print()
    print(" | ".join(k.ljust(widths[k]) for k in keys))
    print("-|-".join("-" * widths[k] for k in keys))
    for r in rows:
        print(" | ".join(str(r[k]).ljust(widths[k]) for k in keys))
    print()
    for name in names:
        mine = [r for r in rows if r["candidate"] == name]
        print(f"{name:>14}: {sum(r['seconds'] for r in mine):8.1f} s, "
              f"{sum(r['state'] != 'not_converged' for r in mine)}/{len(mine)} classified")
    if csv_path:
        with open(csv_path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
