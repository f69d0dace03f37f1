"""YADE's first compaction steps of a walled scene with the time stepper's cap at F PWaveTimeSteps.

    cd benchmarks && yade -n -x -j1 yade_dt_cap.py [--scene-run runs/small-r0-walls] F STEPS

The driver caps GlobalStiffnessTimeStepper at 2 PWaveTimeSteps (yade_scripts/yadelib.py). Near
jamming the contacts are soft (Hertz: k ~ overlap^1/2) and the stepper asks for more; this
builds the run's packing in yadelib.Sim, raises the cap to F, and relaxes the first STEPS
compaction steps as the driver does (affine premap, then Sim.relax with the scene's tolerance and
yade.max_steps), printing each step's state, DEM steps, time step over PWaveTimeStep, residual,
energy and coordination.  One process, one path: compare F's in processes started together.
"""
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(sys.argv[0])))
sys.path.insert(0, REPO)

from gma import geometry, scene as scene_mod  # noqa: E402
from gma.packing import load_packing  # noqa: E402
from yade_scripts import yadelib  # noqa: E402


def main(argv):
    run = os.path.join(REPO, "runs", "small-r0-walls")
    if argv and argv[0] == "--scene-run":
        run, argv = os.path.join(REPO, argv[1]), argv[2:]
    factor, steps = float(argv[0]), int(argv[1])
    sc = scene_mod.load(os.path.join(run, "scene.toml"))
    pk = load_packing(os.path.join(run, "packing.npz"))
    sim = yadelib.Sim(sc)
    path = sc.compaction_steps()
    A, c = geometry.compaction_box(sc.box0, path[0])
    sim.build(pk.positions, A, c)
    pw = sim.utils.PWaveTimeStep()
    sim.stepper.maxDt = factor * pw
    for k in range(1, steps + 1):
        A1, c1 = geometry.compaction_box(sc.box0, path[k])
        sim.set_positions(yadelib.box_map(sim.A, sim.c, A1, c1, sim.positions()))
        sim.set_box(A1, c1)
        t = time.time()
        st, info = sim.relax(f"step {k}")
        print(f"F {factor:g} step {k} eps33 {path[k]:.3f}: {info['state']}, {info['iterations']} DEM "
              f"steps, dt {sim.O.dt / pw:.2f} PWaveTimeStep, residual {st.residual:.2e}, "
              f"E {st.energy:.4e} J, Z {st.q.get('coordination', float('nan')):.3f}, "
              f"{time.time() - t:.1f} s", flush=True)


main(sys.argv[1:])
