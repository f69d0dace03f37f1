"""YADE behind the compaction driver's contract (gma.compaction.Engine): the one adapter the
driver talks to inside a yade process.

State: YADE's scene (yadelib.Sim: N spheres and six Box walls; yadelib.PeriodicSim in a periodic
Cell, scene ``loading.container = "periodic"``), saved and loaded with O.save /
O.load (state/step_NNNN.yade.gz; only probe points' and the last committed step's are kept:
they are large).  A box is imposed by moving the walls and, with ``yade.affine_premap``,
mapping the particles affinely from the box they are in (not when the box is the one they are
in already: the first step after a build); in a periodic Cell the Cell takes the box.  A
relaxation runs dynamic relaxation with the walls (the Cell) fixed (yadelib.Sim.relax) until
the equilibrium residual is below ``yade.tolerance``; a step the record holds in full (step 0, probe points) relaxes to that tolerance, the others
to ``yade.tolerance * yade.path_tolerance_factor`` with at most ``yade.path_max_steps`` DEM
steps when set.  A probe point relaxes each perturbation of the scene's probe set from the
probe point's checkpoint (yadelib.run_probes), here or as independent yade tasks
(``YadeOptions.probe_executor``: 'local' a pool of ``yade -n -x -j1 yade_scripts/probe.py``
processes, 'dask' the venv's python sending the same tasks to a Dask scheduler,
gma.parallel).

Only inside YADE (the Sim imports yade when built); standard library and numpy otherwise.
"""
from __future__ import annotations

import json
import os
import subprocess
import time
from dataclasses import dataclass

import numpy as np

from gma import geometry, record
from gma.compaction import Box, ProbePoint, Relaxed
from gma.conventions import PROBE_SETS
from yade_scripts import yadelib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class ProbeTasksFailed(RuntimeError):
    """Parallel probe tasks failed; ``code`` is the exit code the run stops with (3 a task's
    failure, 2 a setup problem)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


@dataclass
class YadeOptions:
    """scene_path: the scene file (parallel probe tasks load it); probe_executor: serial |
    local | dask; probe_workers: tasks at a time (default all cores); scheduler: Dask
    address ('' a LocalCluster per probe point); probe_python: python with dask (default
    .venv/bin/python); probe_threads: OpenMP threads per probe task; debug_dt_factor: tests
    only, a fixed time step of this many PWaveTimeSteps with the time stepper off."""
    scene_path: str = ""
    probe_executor: str = "serial"
    probe_workers: int | None = None
    scheduler: str = ""
    probe_python: str = ""
    probe_threads: int = 1
    debug_dt_factor: float | None = None

    def python(self) -> str:
        if self.probe_python:
            return self.probe_python
        venv = os.path.join(REPO, ".venv", "bin", "python")
        return venv if os.path.exists(venv) else "python3"


class YadeEngine:
    """gma.compaction.Engine for YADE."""

    name = "yade"
    checkpoint_suffix = ".yade.gz"
    keeps_every_checkpoint = False
    iteration_unit = "DEM steps"

    def __init__(self, scene, options: YadeOptions | None = None, executor=None):
        import yade.config
        self.scene = scene
        self.options = options or YadeOptions()
        self.executor = executor            # gma.parallel executor for probe_executor local
        self.sim = yadelib.make_sim(scene)
        self.version = yade.config.version
        self.dem_steps = 0                  # DEM steps of compaction relaxations not counted yet
        self.last = None                    # (yadelib.State, relax info, dt, kinetic)

    # --- the run's record ---

    def identity(self) -> dict:
        return {"engine_version": self.version, "effects": yadelib.effects(self.scene),
                "engines_used": list(yadelib.ENGINES)}

    def attach(self, writer) -> None:
        pass

    def run_meta(self) -> dict:
        y, sim = self.scene.yade, self.sim
        container = ({"wall_thickness": sim.thickness} if sim.walls
                     else {"container": "periodic"})
        return {"engine_version": self.version, "effects": yadelib.effects(self.scene),
                "engines_used": sim.engines_used(), "functors": sim.functors_used(),
                **container, "threads": int(sim.O.numThreads),
                "solver": {"damping": y.damping, "timestep_safety": y.timestep_safety,
                           "tolerance": y.tolerance, "check_every": y.check_every,
                           "max_steps": y.max_steps, "affine_premap": y.affine_premap,
                           "path_tolerance_factor": y.path_tolerance_factor,
                           "path_max_steps": y.path_max_steps,
                           "measure": "forces and overlaps after one step with the integrator "
                                      "dead (positions unchanged)"}}

    def counters(self) -> dict:
        out = {"dem_steps": self.dem_steps}
        self.dem_steps = 0
        return out

    def final_meta(self, steps, timings) -> dict:
        busy = timings["seconds_relax_and_probes"]
        return {"not_converged_steps": sum(1 for r in steps if r.get("converged") == "0"),
                "timings": {"steps_per_second": timings.get("dem_steps", 0) / busy
                            if busy > 0 else 0.0,
                            "threads": int(self.sim.O.numThreads)}}

    # --- state ---

    def _fix_time_step(self) -> None:
        """--debug-dt-factor: the time stepper off and a fixed (too large) time step."""
        if self.options.debug_dt_factor:
            self.sim.stepper.dead = True
            self.sim.O.dt = self.options.debug_dt_factor * self.sim.utils.PWaveTimeStep()

    def build(self, positions, box: Box) -> None:
        self.sim.build(positions, box.A, box.c)
        self._fix_time_step()

    def impose_box(self, box: Box) -> None:
        sim = self.sim
        moved = not (np.array_equal(sim.A, box.A) and np.array_equal(sim.c, box.c))
        if moved and self.scene.yade.affine_premap:
            sim.set_positions(yadelib.box_map(sim.A, sim.c, box.A, box.c, sim.positions()))
        sim.set_box(box.A, box.c)

    def save_checkpoint(self, path, step: int, eps33: float) -> None:
        self.sim.save(path)

    def load_checkpoint(self, path, box: Box) -> None:
        """O.load (yadelib.Sim.load): an O.load changes what YADE carries from step to step
        (forces summed over the measure steps right after a load, the time stepper's count),
        which is why the driver reloads after every step, resumed or not."""
        try:
            self.sim.load(path)
        except Exception as exc:  # YADE raises RuntimeError / boost archive errors
            raise record.RecordError(
                f"{path}: unreadable checkpoint ({type(exc).__name__}: "
                f"{str(exc).strip()[:300]}); delete the run directory to start over") from None
        if not (np.array_equal(self.sim.A, box.A) and np.array_equal(self.sim.c, box.c)):
            raise record.RecordError(f"{path}: the checkpoint's box is not the loading path's "
                                     f"box of its step; delete the run directory to start over")
        self._fix_time_step()

    # --- relaxation and measurement ---

    def relax(self, where: str, recorded: bool, log) -> Relaxed:
        y = self.scene.yade
        st, info = self.sim.relax(where, progress=log,
                                  tolerance=y.tolerance * (1.0 if recorded
                                                           else y.path_tolerance_factor),
                                  max_steps=None if recorded else y.path_max_steps)
        self.dem_steps += info["iterations"]
        # of the relaxed state, before any probe
        self.last = (st, info, float(self.sim.O.dt), self.sim.kinetic())
        return Relaxed(st.q, st.arrays, info["state"], info["iterations"])

    def measure(self) -> Relaxed:
        st = self.sim.state()
        state = geometry.classify_state(st.energy, self.sim.n, self.sim.n_h, self.sim.radius,
                                        st.residual, self.scene.yade.tolerance)
        return Relaxed(st.q, st.arrays, state, 1)

    def step_columns(self, probe_seconds: float) -> dict:
        _, info, dt, kinetic = self.last
        return {"relax_seconds": info["seconds"], "probe_seconds": probe_seconds, "dt": dt,
                "kinetic": kinetic}

    # --- probes ---

    def probe(self, step: int, eps33: float, checkpoint, where: str, record_rows,
              log) -> ProbePoint:
        pr = self.scene.probes
        perturbations = PROBE_SETS[pr.set]
        t0 = time.time()
        if self.options.probe_executor == "serial":
            # the driver reloads the checkpoint for the next step itself
            rows = yadelib.run_probes(self.sim, checkpoint, step, perturbations, pr.magnitude,
                                      pr.scheme, pr.shear_mode, where,
                                      on_row=lambda row: record_rows([row]), progress=log,
                                      reload_at_end=False)
        else:
            rows = self._parallel_probes(os.fspath(checkpoint), step,
                                         [n for n, _ in perturbations], where, log)
            record_rows(rows)
        per_probe = (time.time() - t0) / max(len(rows), 1)
        return ProbePoint(rows, {}, [f"{per_probe:.1f} s per probe"])

    def _parallel_probes(self, ck: str, step: int, names, where: str, log) -> list[dict]:
        """The rows of a probe point from independent yade tasks (gma.parallel), in task
        order."""
        from gma import parallel
        opt = self.options
        tasks = parallel.yade_probe_tasks(opt.scene_path, ck, step, names,
                                          self.scene.probes.scheme, threads=opt.probe_threads)
        t0 = time.time()
        if opt.probe_executor == "local":
            try:
                rows = self.executor.map(parallel.yade_probe_task, tasks)
            except parallel.TaskError as exc:
                raise ProbeTasksFailed(f"{where}: {exc}; the record is intact up to step "
                                       f"{step - 1}", 3) from None
        else:
            rows = self._dask_probes(ck, step, tasks, where)
        log(f"  {where}: {len(rows)} probes as {opt.probe_executor} tasks in "
            f"{time.time() - t0:.1f} s ({sum(r['seconds'] for r in rows):.1f} s of relaxation)")
        return rows

    def _dask_probes(self, ck: str, step: int, tasks, where: str) -> list[dict]:
        """The tasks run by the venv's python on a Dask scheduler (YADE's python has no
        dask), through files next to the checkpoint."""
        opt = self.options
        tpath = os.path.join(os.path.dirname(ck), f".probe_tasks_{step:04d}.json")
        rpath = os.path.join(os.path.dirname(ck), f".probe_rows_{step:04d}.json")
        with open(tpath, "w") as fh:
            json.dump(tasks, fh)
        cmd = [opt.python(), "-m", "gma.parallel", "yade-probes", "--tasks", tpath,
               "--out", rpath, "--executor", "dask"]
        if opt.scheduler:
            cmd += ["--scheduler", opt.scheduler]
        if opt.probe_workers:
            cmd += ["--workers", str(opt.probe_workers)]
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if r.returncode != 0:
            raise ProbeTasksFailed(f"{where}: dask probes failed: "
                                   f"{(r.stderr or r.stdout).strip()[-2000:]}; the record is "
                                   f"intact up to step {step - 1}",
                                   3 if r.returncode == 3 else 2)
        with open(rpath) as fh:
            rows = json.load(fh)
        os.unlink(tpath)
        os.unlink(rpath)
        return rows


def check_dask(options: YadeOptions) -> str:
    """Contact the Dask scheduler through the venv's python before any work: its answer, or
    ProbeTasksFailed (code 2)."""
    if not options.scheduler:
        return ""
    cmd = [options.python(), "-m", "gma.parallel", "check", "--scheduler", options.scheduler]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        raise ProbeTasksFailed(f"--probe-executor dask: {(r.stderr or r.stdout).strip()} "
                               f"(checked with {' '.join(cmd)})", 2)
    return r.stdout.strip()
