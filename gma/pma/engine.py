"""The in-house engine behind the compaction driver's contract (gma.compaction.Engine).

State: the particle positions and the box; a relaxation minimises the energy
(gma.pma.minimize through System.relax) until the residual of gma.geometry.residual is below
``scene.pma.tolerance``.  A box is imposed by mapping the particles affinely from the current
box (gma.pma.driver.map_to_die), also for a zero increment (the first step), so that every
step's start is computed the same way.  Probe points (``scene.pma.probes``): 'relax' relaxes
each perturbation of the scene's probe set from the equilibrium, like YADE, 'hessian' computes
the exact tangent (gma.pma.system.Tangent, written to tangent.csv and as C_hessian, C_affine,
C_nonaffine into the contacts file), 'both' does both; relaxed probes are flagged by
gma.pma.driver.flag_rearrangements.  Checkpoints are the positions (state/step_NNNN.npz),
every step's kept: they are small, and jamming and the studies start from them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gma import geometry
from gma.compaction import Box, ProbePoint, Relaxed
from gma.conventions import EFFECTS
from gma.pma import driver, kernel
from gma.pma.system import System


@dataclass
class PmaOptions:
    """verbose: a line per probe relaxation; executor: a gma.parallel executor for the probe
    relaxations (None or serial: here)."""
    verbose: bool = False
    executor: object = None


class PmaEngine:
    """gma.compaction.Engine for gma.pma."""

    name = driver.ENGINE
    checkpoint_suffix = ".npz"
    keeps_every_checkpoint = True
    iteration_unit = "it"

    def __init__(self, scene, radii, options: PmaOptions | None = None):
        self.scene = scene
        self.radii = np.asarray(radii, dtype=float)
        self.options = options or PmaOptions()
        self.law = kernel.Law.from_scene(scene)
        self.system: System | None = None
        self.x = None
        self.box: Box | None = None
        self.tangents = None
        self.last = None          # (minimiser result, System.measure dict, state) of relax
        self.start_unjammed = False  # the step starts from an unjammed state (impose_box)

    # --- the run's record ---

    def identity(self) -> dict:
        return {"engine_version": driver.ENGINE_VERSION, "effects": EFFECTS,
                "engines_used": driver.engines_used(self.scene)}

    def attach(self, writer) -> None:
        self.tangents = driver.TangentTable(writer.run_dir / "tangent.csv",
                                            writer.completed_steps())

    def run_meta(self) -> dict:
        return {}

    def final_meta(self, steps, timings) -> dict:
        return {}

    def counters(self) -> dict:
        return {}

    # --- state ---

    def _set_box(self, box: Box) -> None:
        pts, nrm = box.walls()
        if self.system is None:
            self.system = System(self.radii, self.law, pts, nrm, box.c,
                                 ordering=self.scene.pma.ordering)
        else:
            self.system.set_walls(pts, nrm, box.c)
        self.box = box

    def build(self, positions, box: Box) -> None:
        self.x = np.array(positions, dtype=float)
        self._set_box(box)

    def impose_box(self, box: Box) -> None:
        # whether the step starts from an unjammed state: a function of the checkpoint the
        # step starts from, so a resumed run decides as an uninterrupted one
        self.start_unjammed = bool(self.scene.pma.unjammed_surrogate) and driver.below_floor(
            self.system, self.x)
        self.x = driver.map_to_die(self.box.A, self.box.c, self.x, box.A, box.c)
        self._set_box(box)

    def save_checkpoint(self, path, step: int, eps33: float) -> None:
        driver.save_checkpoint(path, self.x, step, eps33)

    def load_checkpoint(self, path, box: Box) -> None:
        self.x = driver.load_checkpoint(path)
        self._set_box(box)

    # --- relaxation and measurement ---

    def measure(self) -> Relaxed:
        return self._measure()[0]

    def _measure(self) -> tuple[Relaxed, dict]:
        """The measured state and System.measure's dict."""
        system, x = self.system, self.x
        V = self.box.volume
        m = system.measure(x, V)
        state = driver.classify(system, m, self.scene)
        stats = geometry.contact_statistics(m["contacts"]["id1"], m["contacts"]["id2"],
                                            system.n)
        pts, nrm = system.wall_points, system.wall_normals
        quantities = {"energy_pp": m["energy_pp"], "energy_pw": m["energy_pw"],
                      "energy": m["energy"], "sigma": m["sigma"], "residual": m["residual"],
                      **stats}
        contacts = dict(m["contacts"])
        contacts.update(positions=x, radii=self.radii, wall_points=pts, wall_normals=nrm,
                        volume=V, energy=m["energy"], sigma=m["sigma"])
        return Relaxed(quantities, contacts, state, 0), m

    def relax(self, where: str, recorded: bool, log) -> Relaxed:
        # every step is relaxed to the scene's tolerance, recorded or not
        r = driver.relax_from(self.system, self.x, self.scene, self.start_unjammed)
        self.x = r.x.reshape(-1, 3)
        driver.check_state(self.system, self.x, where)
        relaxed, m = self._measure()
        relaxed.iterations = r.iterations
        self.last = (r, m, relaxed.state)
        return relaxed

    def step_columns(self, probe_seconds: float) -> dict:
        r, m, _ = self.last
        return {"factorizations": r.factorizations,
                "first_order_evaluations": r.fallback_iterations,
                "max_overlap": m["max_overlap"] / self.system.radius}

    # --- probes ---

    def probe(self, step: int, eps33: float, checkpoint, where: str, record_rows,
              log) -> ProbePoint:
        """The tangent and/or the relaxed probes of the relaxed state (scene.pma.probes)."""
        scene, system, x, box = self.scene, self.system, self.x, self.box
        r, m, state = self.last
        unjammed = state == geometry.STATE_UNJAMMED
        pts, nrm = box.walls()
        tangent = None
        contacts = {}
        if scene.pma.probes in ("hessian", "both"):
            tangent = self._tangent(state)
            contacts = {"C_hessian": tangent.hessian, "C_affine": tangent.affine,
                        "C_nonaffine": tangent.nonaffine}
        rows = []
        if scene.pma.probes in ("relax", "both"):
            if unjammed:
                rows = driver.unjammed_probe_rows(system, box.A, box.c, x, step, scene, m)
            else:
                rows = self._relaxed_probes(step, r, m, tangent, pts, nrm,
                                            log if self.options.verbose else None)
        if rows:
            record_rows(rows)     # all at once: the flags compare the rows with each other
        if tangent is not None:
            self.tangents.append(step, eps33, tangent)
        notes = []
        if tangent is not None:
            notes.append(f"C33 = {tangent.hessian[2, 2]:.4g} Pa")
            if tangent.flags:
                notes.append(f"tangent {';'.join(tangent.flags)}")
        return ProbePoint(rows, contacts, notes)

    def _tangent(self, state: str):
        system, x, V = self.system, self.x, self.box.volume
        if state == geometry.STATE_UNJAMMED:   # no load-bearing network: C = 0
            return driver.unjammed_tangent(system, x, V)
        tangent = system.tangent(x, V, self.scene.probes.shear_mode)
        if state == geometry.STATE_NOT_CONVERGED:
            tangent.flags.append(geometry.STATE_NOT_CONVERGED)
        return tangent

    def _relaxed_probes(self, step: int, r, m: dict, tangent, pts, nrm, progress) -> list[dict]:
        scene, system, x, box = self.scene, self.system, self.x, self.box
        phi_e = kernel.strain_derivatives(system.contacts(x), self.law, x, box.c, pts, nrm,
                                          scene.probes.shear_mode).phi_e
        # no load-bearing network (all rattlers): its contacts of vanishing overlap converge
        # like the compaction increments
        no_network = bool(system.rattlers(x).all())
        # the equilibrium Hessian's factor for modified Newton: the tangent's (exact) when it
        # was computed, else the relaxation's last one
        factor = tangent.factor if tangent is not None and tangent.factor is not None \
            else r.factor
        rows = driver.relax_probes(
            system, box.A, box.c, x, step, scene, factor=factor,
            progress=progress,
            first_order_until=(scene.pma.first_order_until or None) if no_network else None,
            executor=self.options.executor)
        return driver.flag_probe_rows(rows, m["energy"], phi_e, tangent, self.law, system.radius)
