"""Speed of the in-house engine (gma.pma): figures printed, never asserted.

    .venv/bin/python benchmarks/bench_pma.py [--scenes tiny,small,paper] [--eps 0.10]
        [--increment 0.005] [--then 3] [--load-state F] [--csv out.csv] [--full]

For each scene: the packing (runs/<scene>/packing.npz if present, else built
with gma.packing.packing_for_scene), compaction to eps33 = --eps with the
driver's relaxation (Newton iterations and seconds per increment), then at
that state: kernel evaluations per second (energy + gradient; the compiled
kernel and the numpy one on the same configuration), Hessian
assembly and the factorisation times of both backends (SuperLU and CHOLMOD, the
same matrix one after the other), one Hessian tangent, and the relaxation of
each probe of the scene's set at +h (seconds per probe).  ``--load-state``
starts from a real run's state at --eps instead (the paper scale past the
jamming transition, which a coarse approach crosses only slowly), e.g.

    .venv/bin/python benchmarks/bench_pma.py --scenes paper --eps 0.09 --then 2 \
        --load-state benchmarks/states/paper_eps0.09.npz

(that file: step 18 of a pma run of the paper scene with pma.probes = 'hessian',
first_order_iterations = 5000, max_iterations = 60; converged, residual 3.8e-11).
``--first-order lbfgs,scipy-lbfgsb`` repeats each scene with either first-order
method, from the same state (its increments side by side).
``--full`` also runs the whole study (python -m gma.pma compact) into a
temporary directory and reports its wall time.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
from gma import geometry, scene as scene_mod  # noqa: E402
from gma.conventions import PROBE_SETS, strain_tensor  # noqa: E402
from gma.packing import load_packing, packing_for_scene  # noqa: E402
from gma.pma import driver, kernel  # noqa: E402
from gma.pma import linalg  # noqa: E402
from gma.pma.minimize import NewtonOptions  # noqa: E402
from gma.pma.system import System  # noqa: E402


def packing(sc):
    p = REPO / "runs" / sc.name / "packing.npz"
    if p.exists():
        pk = load_packing(p)
        if len(pk.radii) == sc.particles.count:
            return pk, 0.0
    t = time.perf_counter()
    pk = packing_for_scene(sc)
    return pk, time.perf_counter() - t


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def load_positions(path: str) -> np.ndarray:
    """Positions (N, 3) from a .npy array or a run's state/step_NNNN.npz checkpoint."""
    if path.endswith(".npy"):
        return np.load(path).reshape(-1, 3)
    return driver.load_checkpoint(Path(path))


def bench(name: str, eps_target: float, increment: float | None, full: bool,
          then: int = 0, save_state: str | None = None, load_state: str | None = None,
          first_order: str | None = None) -> dict:
    sc = scene_mod.load(REPO / "scenes" / f"{name}.toml")
    if first_order:
        sc = sc.with_changes(pma={"first_order": first_order})
    pk, t_pack = packing(sc)
    law = kernel.Law.from_scene(sc)
    inc = increment or sc.loading.increment
    if load_state:
        # a state of a real run at eps_target (e.g. past the jamming transition, which a
        # coarse approach crosses only at great cost); no approach is timed
        x = load_positions(load_state)
        path = [eps_target]
        A_prev, c_prev, pts, nrm = driver.compaction_die(sc.box0, eps_target)
    else:
        path = [round(i * inc, 12) for i in range(int(round(eps_target / inc)) + 1)]
        x = pk.positions.copy()
        A_prev, c_prev, pts, nrm = driver.compaction_die(sc.box0, 0.0)
    # --then: more increments of the scene's own size after the target (per-increment
    # figures of the real path, past a coarse approach)
    path += [round(path[-1] + (k + 1) * sc.loading.increment, 12) for k in range(then)]
    n_coarse = len(path) - 1 - then
    s = System(pk.radii, law, pts, nrm, c_prev)
    its, secs, fo = [], [], []
    for step, e in enumerate(path[1:], start=1):
        A, c, pts, nrm = driver.compaction_die(sc.box0, e)
        x = driver.map_to_die(A_prev, c_prev, x, A, c)
        s.set_walls(pts, nrm, c)
        t = time.perf_counter()
        r = driver.relax_increment(s, x, sc)
        dt = time.perf_counter() - t
        if step > n_coarse or then == 0 or load_state:
            secs.append(dt)
            its.append(r.newton_iterations)
            fo.append(r.fallback_iterations)
        x = r.x.reshape(-1, 3)
        A_prev, c_prev = A, c
        print(f"  {name}: eps33 {e:.3f}: {r.newton_iterations} Newton it, {r.fallback_iterations} "
              f"L-BFGS evaluations, {dt:.2f} s, residual {r.residual:.1e}", flush=True)
    A, c = A_prev, c_prev
    V = geometry.volume(A)
    xf = x.ravel()
    cc = s.contacts(x)
    # kernel evaluations per second (energy + gradient at a fresh position each time)
    n_eval = 20
    t = time.perf_counter()
    for k in range(n_eval):
        s.fun(xf + (k + 1) * 1e-15 * s.radius)
    evals = n_eval / (time.perf_counter() - t)
    # the numpy reference kernel on the same configuration, right after
    s_np = System(pk.radii, law, s.wall_points, s.wall_normals, s.centre, backend="numpy")
    s_np.fun(xf)
    t = time.perf_counter()
    for k in range(n_eval):
        s_np.fun(xf + (k + 1) * 1e-15 * s.radius)
    evals_np = n_eval / (time.perf_counter() - t)
    net = ~kernel.rattlers(cc)          # the load-bearing network (as the tangent)
    ppm, pwm = kernel.network_masks(cc, ~net)
    t = time.perf_counter()
    H = kernel.hessian(cc, law, free=net, pp_mask=ppm, pw_mask=pwm)
    t_hess = time.perf_counter() - t
    # the two factorisation backends on the same matrix, side by side
    t = time.perf_counter()
    f_lu = linalg.factor_symmetric(H, backend="superlu")
    t_lu = time.perf_counter() - t
    t = time.perf_counter()
    f_ch = linalg.factor_symmetric(H, backend="cholmod", need_indefinite=False)
    t_ch = time.perf_counter() - t
    t = time.perf_counter()
    tan = s.tangent(x, V, sc.probes.shear_mode)
    t_tan = time.perf_counter() - t
    if save_state:
        np.save(save_state, x)
    # probes at +h, Newton from the affine map, the equilibrium factor (the tangent's) reused
    newton = NewtonOptions(max_iterations=sc.pma.max_iterations)
    r0 = s.relax(x, sc.pma.tolerance, newton)
    r0.factor = tan.factor
    probe_t, probe_it = [], []
    for pname, unit in PROBE_SETS[sc.probes.set]:
        de = [sc.probes.magnitude * u for u in unit]
        A2, c2, x2 = geometry.deform(A, c, x, strain_tensor(de), sc.probes.shear_mode)
        p2, n2 = geometry.walls(A2, c2)
        s.set_walls(p2, n2, c2)
        t = time.perf_counter()
        r = s.relax(x2, sc.pma.tolerance, newton, factor=r0.factor)
        probe_t.append(time.perf_counter() - t)
        probe_it.append(r.iterations)
        A_, c_, p_, n_ = driver.compaction_die(sc.box0, path[-1])
        s.set_walls(p_, n_, c_)
    out = {
        "scene": name, "particles": len(pk.radii), "packing_s": t_pack, "eps33": path[-1],
        "increments": len(path) - 1, "contacts_pp": cc.n_pp, "contacts_pw": cc.n_pw,
        "dofs": xf.size, "hessian_nnz": H.nnz,
        "first_order": sc.pma.first_order, "kernel": s.backend,
        "kernel_evals_per_s": evals, "kernel_evals_per_s_numpy": evals_np, "hessian_assembly_s": t_hess, "lu_factor_s": t_lu,
        "lu_nnz": f_lu.nnz() if f_lu is not None else -1,
        "cholmod_factor_s": t_ch, "cholmod_nnz": f_ch.nnz() if f_ch is not None else -1,
        "newton_it_per_increment": _mean(its), "lbfgs_evals_per_increment": _mean(fo),
        "s_per_increment": _mean(secs), "s_per_increment_max": float(np.max(secs, initial=np.nan)),
        "tangent_s": t_tan, "probe_relax_s": float(np.mean(probe_t)),
        "probe_relax_s_max": float(np.max(probe_t)), "probe_newton_it": float(np.mean(probe_it)),
        "C33_hessian_Pa": float(tan.hessian[2, 2]),
    }
    if full:
        with tempfile.TemporaryDirectory() as tmp:
            ppath = Path(tmp) / "packing.npz"
            pk.save(ppath)
            t = time.perf_counter()
            driver.compact(sc, ppath, Path(tmp) / "pma", log=lambda line: None)
            out["full_study_s"] = time.perf_counter() - t
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="tiny,small,paper")
    ap.add_argument("--eps", type=float, default=0.10, help="eps33 of the measured state")
    ap.add_argument("--increment", type=float, default=None, help="default: the scene's")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--then", type=int, default=0,
                    help="after --eps, this many increments of the scene's size; the "
                         "per-increment figures are theirs")
    ap.add_argument("--save-state", default=None,
                    help="save the measured state's positions (.npy; SCENE is replaced)")
    ap.add_argument("--load-state", default=None,
                    help="start from these positions at --eps (.npy, or a pma run's "
                         "state/step_NNNN.npz; SCENE is replaced) instead of compacting to it")
    ap.add_argument("--full", action="store_true", help="also time the whole study")
    ap.add_argument("--first-order", default=None,
                    help="comma-separated pma.first_order methods to run side by side from the "
                         "same state (lbfgs,scipy-lbfgsb); default: the scene's")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = []
    methods = args.first_order.split(",") if args.first_order else [None]
    for name, method in ((n, m) for n in args.scenes.split(",") for m in methods):
        r = bench(name, args.eps, args.increment, args.full, args.then,
                  args.save_state.replace("SCENE", name) if args.save_state else None,
                  args.load_state.replace("SCENE", name) if args.load_state else None,
                  method)
        rows.append(r)
        print(f"{name}: " + ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                      for k, v in r.items()), flush=True)
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=sorted({k for r in rows for k in r}))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
