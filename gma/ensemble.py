"""Ensembles: the same study over seeds and packing sizes (``make ensemble``).

    python -m gma.ensemble SCENE --seeds "1 2 3" [--sizes "150 300"] [--engine pma|yade]
        [--executor local] [--workers N] [--scheduler ADDR] [--runs runs] [--reports reports]

Each member is the scene with ``particles.seed = s`` and ``particles.count = N``
(``Scene.with_changes``; the box follows from the count and the density), in
``<runs>/<scene>-seed<s>/`` when N is the scene's own count (the convention
analysis.data reads as seed bands) or ``<runs>/<scene>-seed<s>-n<N>/``
otherwise, each with its own ``scene.toml``, ``packing.npz``, the engine's run
record and ``fit.csv`` (python -m gma fit).  Members that are complete are
not rerun (a record resumes like ``make compact``).  The probe relaxations use
the executor given (gma.parallel; made before any work, so an unreachable
scheduler stops it at once).  ``make ensemble`` then runs analysis (the size
effect, ``<reports>/<scene>/size_effect.{csv,md,png}``, and the report, whose
statistics use every member).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def member_name(scene: str, variant: str, count: int, base_count: int) -> str:
    """The run directory name of a member: ``<scene>-<variant>`` (``seed<s>`` here,
    ``r<r>-<container>`` in gma.paths), with ``-n<count>`` when its sphere count is not the
    scene's."""
    return f"{scene}-{variant}" + ("" if count == base_count else f"-n{count}")


def members(base, seeds, sizes, pma_probes=None):
    """[(name, scene)] of the ensemble, sizes outer, seeds inner.

    pma_probes: override of the members' pma.probes ('hessian' makes a member cost only its
    path: the exact tangent at each probe point, no probe relaxations).
    """
    out = []
    extra = {"pma": {"probes": pma_probes}} if pma_probes else {}
    for n in (sizes or [base.particles.count]):
        for s in seeds:
            name = member_name(base.name, f"seed{s}", n, base.particles.count)
            out.append((name, base.with_changes(scene={"name": name},
                                                particles={"seed": int(s), "count": int(n)},
                                                **extra)))
    return out


def run_member(d: Path, sc, engine="pma", executor=None, log=print, yade_args=(),
               make_packing=None) -> Path:
    """One member in directory ``d``: its scene.toml, packing.npz (``make_packing(scene)``,
    default gma.packing.packing_for_scene), the engine's record and fit.csv; what is complete
    is not redone (a record resumes like ``make compact``).  Returns ``d``."""
    from gma import scene as scene_mod
    from gma.packing import packing_for_scene

    name = d.name
    d.mkdir(parents=True, exist_ok=True)
    sp = d / "scene.toml"
    text = scene_mod.to_toml(sc)
    # the same settings are the same hash (the text also changes when the schema gains a key)
    if sp.exists() and sp.read_text() != text and scene_mod.load(sp).hash != sc.hash:
        if (d / engine / "meta.json").exists():
            # never repurpose a member: its record belongs to the scene it was made with
            raise RuntimeError(f"{sp}: this member was made with other settings than asked "
                               f"now; move {d} away (or run with the settings it was made "
                               f"with)")
        sp.write_text(text)
    elif not sp.exists():
        sp.write_text(text)
    sc = scene_mod.load(sp)
    pk = d / "packing.npz"
    if not pk.exists():
        p = (make_packing or packing_for_scene)(sc)
        p.save(pk)
        log(f"ensemble: {name}: packing of {sc.particles.count} spheres (seed "
            f"{sc.particles.seed}) in {p.seconds:.1f} s")
    out = d / engine
    if not (out / "complete").exists():
        log(f"ensemble: {name}: compacting with {engine}")
        if engine == "pma":
            from gma.pma import driver
            driver.compact(sc, pk, out, log=lambda line, _n=name: log(f"  {_n}: {line}"),
                           executor=executor)
        else:
            from gma.yade_process import COMPACT, run_logged, yade_command
            cmd = yade_command(COMPACT, ["--scene", sp, "--packing", pk, "--out", out,
                                         "--threads", 1, *yade_args], threads=1)
            code, tail = run_logged(cmd, lambda line, _n=name: log(f"  {_n}: {line}"))
            if code != 0:
                raise RuntimeError(f"{name}: yade compact failed ({code}): {tail[-3000:]}")
    fit = out / "fit.csv"
    if not fit.exists() or fit.stat().st_mtime < (out / "complete").stat().st_mtime:
        r = subprocess.run([sys.executable, "-m", "gma", "fit", str(out)], cwd=REPO,
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{name}: gma fit failed: {r.stderr[-1500:]}")
        log(f"ensemble: {name}: fitted -> {fit}")
    return d


def run(scene: str, seeds, sizes=(), engine="pma", executor=None, runs="runs",
        log=print, yade_args=(), pma_probes=None) -> list[Path]:
    """Every member of the ensemble (members()), in order.  The size effect and the report
    are analysis's (``python -m analysis sizes|report``; the Makefile runs them after)."""
    from gma import scene as scene_mod

    base = scene_mod.load(scene_mod.resolve(scene, REPO / "scenes"))
    runs = Path(runs)
    return [run_member(runs / name, sc, engine, executor, log, yade_args)
            for name, sc in members(base, list(seeds), list(sizes), pma_probes)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gma.ensemble", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--seeds", default="1 2 3", help='e.g. "1 2 3"')
    ap.add_argument("--sizes", default="", help='sphere counts, e.g. "150 300" (default: the scene\'s)')
    ap.add_argument("--engine", default="pma", choices=("pma", "yade"))
    ap.add_argument("--executor", default="local")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--reports", default="reports", help="(unused; kept for old command lines)")
    ap.add_argument("--no-report", action="store_true", help="(unused: the report is analysis's)")
    ap.add_argument("--pma-probes", default=None, choices=("hessian", "relax", "both"),
                    help="override the members' pma.probes (hessian: the exact tangent only)")
    a = ap.parse_args(argv)
    from gma import parallel
    seeds = [int(s) for s in a.seeds.replace(",", " ").split()]
    sizes = [int(s) for s in a.sizes.replace(",", " ").split()]
    try:
        ex = parallel.make_executor(a.executor, a.workers, a.scheduler) if a.engine == "pma" else None
    except parallel.ExecutorError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    yade_args = ["--probe-executor", a.executor] + (["--probe-workers", str(a.workers)]
                                                     if a.workers else []) \
        + (["--scheduler", a.scheduler] if a.scheduler else [])
    from gma.record import RecordError
    from gma.scene import SceneError
    try:
        run(a.scene, seeds, sizes, a.engine, ex, a.runs, yade_args=yade_args,
            pma_probes=a.pma_probes)
    except (RecordError, SceneError, RuntimeError) as exc:   # a locked or foreign member
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        if ex is not None:
            ex.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
