"""Studies beyond the die: the same packing on other axisymmetric strain paths and in a
periodic cell (``make paths``).

    python -m gma.paths SCENE [--ratios "0 0.5 1"] [--containers "walls periodic"]
        [--sizes "500 1000"] [--seeds "2 3"] [--engine pma] [--pma-probes hessian] [--runs runs]

Every member is the scene with ``loading.lateral_ratio`` r and ``loading.container`` set, run
like an ensemble member (gma.ensemble.run_member: its own scene.toml, the scene's packing,
the record, fit.csv), in ``runs/<scene>-r<r>-<container>[-seed<s>][-n<N>]/``.  To compare paths at the
same states, each member's probe points and final strain are those at which its volume equals
the base scene's at the base's probe points and final strain (``same_volume_strain``), on as
many compaction steps.  ``--sizes``: the walls/periodic pair of the die (r = 0) at other sphere
counts as well, for the decay of the boundary effect with N; ``--seeds``: that pair at other
packing seeds too, at every size, for its seed spread.  ``--pma-probes hessian`` (the
default) makes a member cost only its path: the exact tangent at every probe point.

The analysis (the collapse of the parameters on state variables, the out-of-sample prediction,
the boundary effect) is analysis's: ``python -m analysis paths-study SCENE ...``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gma.ensemble import member_name

REPO = Path(__file__).resolve().parent.parent


def same_volume_strain(eps33: float, ratio: float) -> float:
    """eps33 on the path ``ratio`` at which V/V0 = (1 - r e)^2 (1 - e) equals the die's
    1 - eps33 (bisection to round-off, then rounded to 1e-6)."""
    if not 0.0 <= eps33 < 1.0:
        raise ValueError(f"eps33 = {eps33}: must be in [0, 1)")
    if not -0.5 <= ratio <= 1.0:
        # dV/de = -(1 - r e)(1 + 2r - 3 r e) V0: below r = -1/2 the volume grows at first
        raise ValueError(f"lateral ratio {ratio:g}: the volume falls monotonically with eps33 "
                         f"only for -1/2 <= r <= 1; give such a path's probe points by hand")
    target = 1.0 - eps33
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if (1 - ratio * mid) ** 2 * (1 - mid) > target:
            lo = mid
        else:
            hi = mid
    return round(0.5 * (lo + hi), 6)


def member_scene(base, ratio: float, container: str, count: int | None = None,
                 pma_probes: str | None = "hessian", seed: int | None = None):
    """The base scene on path ``ratio`` in ``container`` (with ``count`` spheres of packing
    ``seed``): probe points and final strain at the base's volumes, the same number of
    compaction steps."""
    count = int(count or base.particles.count)
    seed = int(base.particles.seed if seed is None else seed)
    final = same_volume_strain(base.loading.final_eps33, ratio)
    n_steps = len(base.compaction_steps()) - 1
    probes = [same_volume_strain(e, ratio) for e in base.loading.probe_eps33]
    variant = f"r{ratio:g}-{container}" + ("" if seed == base.particles.seed else f"-seed{seed}")
    changes = {"scene": {"name": member_name(base.name, variant, count, base.particles.count)},
               "particles": {"count": count, "seed": seed},
               "loading": {"lateral_ratio": float(ratio), "container": container,
                           "final_eps33": final, "increment": round(final / n_steps, 8),
                           "probe_eps33": probes}}
    if pma_probes:
        changes["pma"] = {"probes": pma_probes}
    return base.with_changes(**changes)


def members(base, ratios, containers, sizes=(), pma_probes: str | None = "hessian",
            seeds=()):
    """[(name, scene)]: every ratio in every container at the base size, then the die in every
    container at each other size, then the die in every container at each of the other
    ``seeds`` at every size (the seed spread of the boundary effect)."""
    out = [(sc.name, sc) for sc in (member_scene(base, r, c, None, pma_probes)
                                    for r in ratios for c in containers)]
    other_sizes = [int(n) for n in sizes if int(n) != base.particles.count]
    for n in other_sizes:
        out += [(sc.name, sc) for sc in (member_scene(base, 0.0, c, n, pma_probes)
                                         for c in containers)]
    for seed in (int(s) for s in seeds if int(s) != base.particles.seed):
        for n in [None] + other_sizes:
            out += [(sc.name, sc) for sc in (member_scene(base, 0.0, c, n, pma_probes, seed)
                                             for c in containers)]
    return out


def run(scene: str, ratios=(0.0, 0.5, 1.0), containers=("walls", "periodic"), sizes=(),
        engine="pma", runs="runs", pma_probes="hessian", log=print, seeds=()) -> list[Path]:
    from gma import scene as scene_mod
    from gma.ensemble import run_member
    base = scene_mod.load(scene_mod.resolve(scene, REPO / "scenes"))
    todo = members(base, ratios, containers, sizes, pma_probes, seeds)
    done = []
    for k, (name, sc) in enumerate(todo):
        log(f"paths: {k + 1}/{len(todo)}: {name} (r = {sc.loading.lateral_ratio:g}, "
            f"{sc.loading.container}, {sc.particles.count} spheres, seed {sc.particles.seed}, "
            f"eps33 to {sc.loading.final_eps33:.4f})")
        done.append(run_member(Path(runs) / name, sc, engine, log=log))
    return done


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split()]
    except ValueError:
        raise SystemExit(f"error: {text!r}: expected numbers separated by spaces") from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gma.paths", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--ratios", default="0 0.5 1")
    ap.add_argument("--containers", default="walls periodic")
    ap.add_argument("--sizes", default="")
    ap.add_argument("--seeds", default="", help="other packing seeds of the die's "
                    "walls/periodic pair, at every size")
    ap.add_argument("--engine", default="pma", choices=("pma", "yade"))
    ap.add_argument("--pma-probes", default="hessian", choices=("hessian", "relax", "both"))
    ap.add_argument("--runs", default="runs")
    a = ap.parse_args(argv)
    containers = a.containers.split()
    bad = [c for c in containers if c not in ("walls", "periodic")]
    if bad:
        print(f"error: --containers {bad}: each must be 'walls' or 'periodic'", file=sys.stderr)
        return 2
    from gma.record import RecordError
    from gma.scene import SceneError
    try:
        run(a.scene, _floats(a.ratios), containers, [int(v) for v in _floats(a.sizes)],
            a.engine, a.runs, a.pma_probes, seeds=[int(v) for v in _floats(a.seeds)])
    except (SceneError, RecordError, ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
