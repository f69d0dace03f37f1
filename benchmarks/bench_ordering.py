"""The Cholesky of a paper-size Hessian ordered by AMD (CHOLMOD's own) and by the geometric
nested dissection of gma.pma.linalg, one after the other, on the same matrix.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_ordering.py \
        [--walls runs/jamspeed/paper-dotfix/state/step_0040.npz] \
        [--periodic runs/paper-r0-periodic/pma/state/step_0040.npz] [--repeat 3]

For each container: the Gauss-Newton Hessian of the checkpoint's positions (shifted by 1e-6 of
its mean diagonal, so that rattlers do not make it singular), then per order the seconds of
ordering + symbolic + numeric factorisation (linalg.factor_symmetric, the median of --repeat)
and the factor's entries; the nested dissection forced as well (CHOLMOD's nmethods = 1; by
default it keeps whichever of the given order and AMD fills less).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from gma import geometry, scene as scene_mod  # noqa: E402
from gma.packing import load_packing  # noqa: E402
from gma.pma import driver, kernel, linalg  # noqa: E402
from gma.pma.periodic import PeriodicSystem, wrapped  # noqa: E402
from gma.pma.system import System  # noqa: E402


def step_of(path: Path) -> int:
    return int(path.stem.split("_")[1])


def walls_case(checkpoint: Path):
    sc = scene_mod.load(REPO / "scenes" / "paper.toml")
    pk = load_packing(REPO / "runs" / "paper10" / "packing.npz")
    x = driver.load_checkpoint(checkpoint)
    _, c, pts, nrm = driver.compaction_die(sc.box0, sc.compaction_steps()[step_of(checkpoint)])
    s = System(pk.radii, kernel.Law.from_scene(sc), pts, nrm, c)
    return s.hess_psd(x.ravel(), np.ones(3 * s.n, dtype=bool)), x


def periodic_case(checkpoint: Path):
    run = checkpoint.parents[2]
    sc = scene_mod.load(run / "scene.toml")
    pk = load_packing(run / "packing.npz")
    x = np.load(checkpoint)["positions"]
    A, _ = geometry.compaction_box(sc.box0, sc.compaction_steps()[step_of(checkpoint)])
    s = PeriodicSystem(pk.radii, kernel.Law.from_scene(sc).n_pp, A)
    return s.hess_psd(x.ravel(), np.ones(3 * s.n, dtype=bool)), wrapped(x, A)


def measure(H, points, repeat: int):
    H = sp.csc_matrix(H + sp.identity(H.shape[0]) * 1e-6 * float(np.abs(H.diagonal()).mean()))
    from cvxopt import cholmod
    rows = []
    for name, pts, forced in (("amd", None, False), ("nested-dissection", points, False),
                              ("nested-dissection, forced", points, True)):
        seconds = []
        for _ in range(repeat):
            if forced:
                cholmod.options["nmethods"] = 1
            try:
                t = time.perf_counter()
                f = linalg.factor_symmetric(
                    H, order=None if pts is None else linalg.nested_dissection(H, pts))
                seconds.append(time.perf_counter() - t)
            finally:
                cholmod.options.pop("nmethods", None)
        rows.append((name, float(np.median(seconds)), f.nnz()))
    return H.shape[0], rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--walls", default="runs/jamspeed/paper-dotfix/state/step_0040.npz")
    ap.add_argument("--periodic", default="runs/paper-r0-periodic/pma/state/step_0040.npz")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    for label, make, path in (("walls", walls_case, a.walls), ("periodic", periodic_case, a.periodic)):
        p = REPO / path
        if not p.exists():
            print(f"{label}: {p} does not exist; run the paper study first", file=sys.stderr)
            continue
        H, pts = make(p)
        n, rows = measure(H, pts, a.repeat)
        for name, sec, nnz in rows:
            print(f"{label} ({n} dofs, {p.name}): {name:>26}: {sec:.3f} s, {nnz:,} entries in L",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
