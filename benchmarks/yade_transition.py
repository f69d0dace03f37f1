"""YADE's first compaction steps of a walled scene under other relaxation settings.

    cd benchmarks && yade -n -x -j1 yade_transition.py [--scene-run runs/small-r0-walls] \
        [--dt-cap F] [--damping D] [--max-steps M] STEPS

Near jamming YADE's relaxations creep to the step cap (docs/paths.md). This builds the run's
packing in yadelib.Sim, sets GlobalStiffnessTimeStepper's cap to F PWaveTimeSteps (the driver's
is 2) and NewtonIntegrator's damping to D (the scene's yade.damping by default), and relaxes the
first STEPS compaction steps as the driver does (affine premap, then Sim.relax with the scene's
tolerance and yade.max_steps), printing each step's state, DEM steps, time step over
PWaveTimeStep, residual, energy and coordination, and every two minutes of a long one its DEM
steps, residual and energy so far.  --max-steps M replaces the scene's
yade.max_steps (the cap on DEM steps of each relaxation).  One process, one path: compare settings in
processes started together.
"""
import argparse
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(sys.argv[0])))
sys.path.insert(0, REPO)

from gma import geometry, scene as scene_mod  # noqa: E402
from gma.packing import load_packing  # noqa: E402
from yade_scripts import yadelib  # noqa: E402


def main(argv):
    ap = argparse.ArgumentParser(prog="yade_transition.py")
    ap.add_argument("--scene-run", default="runs/small-r0-walls",
                    help="a directory with scene.toml and packing.npz (relative to the repository)")
    ap.add_argument("--dt-cap", type=float, default=2.0,
                    help="GlobalStiffnessTimeStepper.maxDt in PWaveTimeSteps (the driver's: 2)")
    ap.add_argument("--damping", type=float, default=None,
                    help="NewtonIntegrator.damping (default: the scene's yade.damping)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="DEM steps a relaxation may take (default: the scene's yade.max_steps)")
    ap.add_argument("steps", type=int, help="compaction steps to relax")
    a = ap.parse_args(argv)
    run = os.path.join(REPO, a.scene_run)
    sc = scene_mod.load(os.path.join(run, "scene.toml"))
    if a.damping is not None:
        if not 0.0 <= a.damping < 1.0:
            ap.error(f"--damping {a.damping}: NewtonIntegrator's damping is in [0, 1)")
        sc = sc.with_changes(yade={"damping": a.damping})
    if a.max_steps is not None:
        if a.max_steps < 1:
            ap.error(f"--max-steps {a.max_steps}: at least 1")
        sc = sc.with_changes(yade={"max_steps": a.max_steps})
    pk = load_packing(os.path.join(run, "packing.npz"))
    sim = yadelib.Sim(sc)
    path = sc.compaction_steps()
    A, c = geometry.compaction_box(sc.box0, path[0])
    sim.build(pk.positions, A, c)
    pw = sim.utils.PWaveTimeStep()
    sim.stepper.maxDt = a.dt_cap * pw
    label = f"cap {a.dt_cap:g} damping {sc.yade.damping:g} max_steps {sc.yade.max_steps}"
    for k in range(1, a.steps + 1):
        A1, c1 = geometry.compaction_box(sc.box0, path[k])
        sim.set_positions(yadelib.box_map(sim.A, sim.c, A1, c1, sim.positions()))
        sim.set_box(A1, c1)
        t = time.time()
        st, info = sim.relax(f"step {k}", progress=lambda m: print(m, flush=True), every=120.0)
        print(f"{label} step {k} eps33 {path[k]:.3f}: {info['state']}, {info['iterations']} DEM "
              f"steps, dt {sim.O.dt / pw:.2f} PWaveTimeStep, residual {st.residual:.2e}, "
              f"E {st.energy:.4e} J, Z {st.q.get('coordination', float('nan')):.3f}, "
              f"{time.time() - t:.1f} s", flush=True)


main(sys.argv[1:])
