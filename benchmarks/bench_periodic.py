"""Speed of the periodic cell (gma.pma.periodic): figures printed, never asserted.

    .venv/bin/python benchmarks/bench_periodic.py [--scene paper] [--phi 0.58,0.64]
        [--seconds 3] [--backends compiled,numpy]

Energy + gradient evaluations per second (PeriodicSystem.fun, the minimiser's hot path,
at a fresh position each time, the Verlet list built once) for the scene's sphere count
(paper: 7,357), radius and material, in a periodic cell of the scene's initial box shape
sized for each packing fraction phi.  The spheres are placed uniformly at random: the cost
of an evaluation is set by the candidate pairs (density and skin) and the contacts, which
a random placement at phi = 0.64 has about as many of as a jammed packing (~3 per
sphere).  Both wall-clock and process CPU rates are given: on a shared machine the CPU
rate is the figure of the code, the wall rate that of the machine at that moment.  Also
the Verlet list build (the compiled cell list, and next to it the k-d trees it replaced) and
the sparse Hessian assembly, once each.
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
from gma import hertz, scene as scene_mod  # noqa: E402
from gma.pma import periodic  # noqa: E402


def energy_gradient_rate(scene: str = "paper", phi: float = 0.64, seconds: float = 3.0,
                         backend: str | None = None, seed: int = 0) -> dict:
    """Evaluations per second of PeriodicSystem.fun at the scene's size; printed and returned."""
    sc = scene_mod.load(REPO / "scenes" / f"{scene}.toml")
    n, radius = sc.particles.count, sc.particles.radius
    n_h = hertz.hertz_constant(sc.material.young, sc.material.poisson, radius)
    H = np.diag(sc.box0)
    H = H * (n * 4.0 / 3.0 * np.pi * radius ** 3 / phi / periodic.cell_volume(H)) ** (1 / 3)
    x = np.random.default_rng(seed).uniform(0, 1, (n, 3)) @ H.T
    s = periodic.PeriodicSystem(np.full(n, radius), n_h, H, backend=backend)
    xf = x.ravel()
    t = time.perf_counter()
    s.fun(xf)                                    # builds the list (and compiles, once)
    first = time.perf_counter() - t
    t = time.perf_counter()
    pairs = periodic.candidate_pairs(x, H, s.radii, s.skin)
    t_list = time.perf_counter() - t
    t = time.perf_counter()
    periodic.tree_pairs(x, H, s.radii, s.skin)       # the k-d trees the cell list replaced
    t_tree = time.perf_counter() - t
    c = s.contacts(x)
    t = time.perf_counter()
    periodic.hessian(c, n_h)
    t_hess = time.perf_counter() - t
    count = 0
    w0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < seconds:
        count += 1
        s.fun(xf + count * 1e-15 * radius)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    out = {"scene": scene, "n": n, "phi": phi, "backend": s.backend, "pairs": len(pairs),
           "contacts": len(c), "evaluations": count, "evals_per_s_wall": count / wall,
           "evals_per_s_cpu": count / cpu if cpu > 0 else float("nan"),
           "ms_per_eval_cpu": 1e3 * cpu / count, "first_call_s": first,
           "verlet_build_s": t_list, "verlet_tree_s": t_tree, "hessian_assembly_s": t_hess}
    print(f"periodic {scene} N={n} phi={phi:.2f} [{s.backend}]: {out['evals_per_s_cpu']:,.0f} "
          f"energy+gradient evaluations/s CPU ({out['ms_per_eval_cpu']:.2f} ms), "
          f"{out['evals_per_s_wall']:,.0f}/s wall; {len(pairs):,} candidate pairs, "
          f"{len(c):,} contacts; Verlet build {t_list * 1e3:.0f} ms (k-d trees "
          f"{t_tree * 1e3:.0f} ms), Hessian assembly "
          f"{t_hess * 1e3:.0f} ms; first call {first:.2f} s", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="paper")
    ap.add_argument("--phi", default="0.58,0.64", help="packing fractions, comma-separated")
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per figure")
    ap.add_argument("--backends", default=None,
                    help="comma-separated (compiled, numpy); default: both where available")
    a = ap.parse_args(argv)
    backends = (a.backends.split(",") if a.backends else
                (["compiled", "numpy"] if periodic.COMPILED else ["numpy"]))
    for phi in (float(v) for v in a.phi.split(",")):
        for b in backends:
            energy_gradient_rate(a.scene, phi, a.seconds, b)
    return 0


if __name__ == "__main__":
    sys.exit(main())
