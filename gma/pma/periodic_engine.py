"""gma.pma in a deformable periodic cell, behind the compaction driver's contract
(gma.compaction.Engine): the periodic twin of the walled PmaEngine (scene
``loading.container = "periodic"``).

The cell is the box of the loading path (gma.compaction.LoadingPath.box: its edge matrix A is
the cell matrix H, the same size, density and strain path as the die), with no walls: every
contact is a minimum-image sphere-sphere contact (gma.pma.periodic).  A box is imposed by
mapping the particles affinely with the cell (x' = c' + F (x - c), F = A' A^-1), so that
fractional coordinates and image shifts are unchanged.  Relaxation: gma.pma.minimize through
PeriodicSystem.relax with the scene's pma budget, stopping at the unjammed energy floor like
the walled engine; the state is classified by gma.geometry.classify_state.  The stress is the
contact virial (there are no walls to measure it on).

Probe points: the exact tangent of the cell (gma.pma.periodic.tangent: affine minus
non-affine, the second derivative of the relaxed energy per volume with respect to the cell's
strain), written to tangent.csv and the contacts file as the walled engine writes its own.
Relaxed probes (``pma.probes = "relax"`` or ``"both"``) as cell deformations are not
implemented: such a scene is refused when the engine is made, naming the key.

The contacts file keeps the walled layout: ``wall_points``/``wall_normals`` are the cell's
faces (drawn as the box; no contact touches them, ``is_wall`` is all False) and ``cell`` is H.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gma import geometry
from gma.compaction import Box, ProbePoint, Relaxed
from gma.conventions import effects_of
from gma.pma import driver, minimize
from gma.pma.engine import PmaEngine
from gma.pma.periodic import COMPILED, PeriodicSystem


class UnsupportedPeriodicSetting(ValueError):
    """The scene asks the periodic engine for something it does not do."""


@dataclass
class PeriodicOptions:
    verbose: bool = False
    executor: object = None       # unused: the tangent needs no probe relaxations


def check_supported(scene) -> None:
    """UnsupportedPeriodicSetting naming the key of anything this engine does not simulate."""
    if scene.pma.probes != "hessian":
        raise UnsupportedPeriodicSetting(
            f"pma.probes = {scene.pma.probes!r}: in a periodic cell gma.pma computes the exact "
            f"tangent only; set pma.probes = \"hessian\" (relaxed probes as cell deformations "
            f"are not implemented)")
    if scene.probes.shear_mode != "tilt":
        raise UnsupportedPeriodicSetting(
            f"probes.shear_mode = {scene.probes.shear_mode!r}: a periodic cell has no walls to "
            f"slide along; its shear is the cell's ('tilt')")


class PmaPeriodicEngine(PmaEngine):
    """gma.compaction.Engine for gma.pma in a periodic cell: PmaEngine's record, checkpoints
    and step columns; its own cell, relaxation, measurement and tangent."""

    def __init__(self, scene, radii, options: PeriodicOptions | None = None):
        check_supported(scene)
        super().__init__(scene, radii, options or PeriodicOptions())
        self.system: PeriodicSystem | None = None

    def identity(self) -> dict:
        backend = "compiled" if COMPILED else "numpy"
        used = (("hertz_sphere_sphere", "periodic_minimum_image", f"energy_gradient_{backend}")
                + minimize.ENGINE_NAMES
                + (f"first_order_{self.scene.pma.first_order}", "periodic_exact_tangent"))
        return {"engine_version": driver.ENGINE_VERSION, "effects": effects_of(self.scene),
                "engines_used": used}

    def run_meta(self) -> dict:
        return {"container": "periodic"}

    # --- state ---

    def _set_box(self, box: Box) -> None:
        if self.system is None:
            self.system = PeriodicSystem(self.radii, self.law.n_pp, box.A)
        else:
            self.system.set_cell(box.A)
        self.box = box

    def impose_box(self, box: Box) -> None:
        F = box.A @ np.linalg.inv(self.box.A)
        self.x = box.c + (self.x - self.box.c) @ F.T
        self._set_box(box)

    # --- relaxation and measurement ---

    def _floor(self) -> float:
        return geometry.unjammed_energy_floor(self.system.n, self.law.n_pp, self.system.radius)

    def _measure(self) -> tuple[Relaxed, dict]:
        system, x, box = self.system, self.x, self.box
        m = system.measure(x)
        state = geometry.classify_state(m["energy"], system.n, self.law.n_pp, system.radius,
                                        m["residual"], self.scene.pma.tolerance)
        c = m["contacts"]
        stats = geometry.contact_statistics(c["id1"], c["id2"], system.n)
        quantities = {"energy_pp": m["energy"], "energy_pw": 0.0, "energy": m["energy"],
                      "sigma": m["sigma"], "residual": m["residual"], **stats}
        pts, nrm = box.walls()
        contacts = dict(c)
        contacts.update(positions=x, radii=self.radii, wall_points=pts, wall_normals=nrm,
                        cell=box.A, volume=box.volume, energy=m["energy"], sigma=m["sigma"])
        return Relaxed(quantities, contacts, state, 0), m

    def relax(self, where: str, recorded: bool, log) -> Relaxed:
        r = self.system.relax(self.x, self.scene.pma.tolerance,
                              driver.increment_options(self.scene, self._floor()))
        self.x = r.x.reshape(-1, 3)
        relaxed, m = self._measure()
        if not np.isfinite(m["energy"]) or m["max_overlap"] > driver.MAX_OVERLAP * self.system.radius:
            raise driver.DivergenceError(
                f"{where}: the relaxation diverged (energy {m['energy']:.3e} J, largest "
                f"overlap {m['max_overlap'] / self.system.radius:.3f} R)")
        relaxed.iterations = r.iterations
        self.last = (r, m, relaxed.state)
        return relaxed

    # --- probes ---

    def probe(self, step: int, eps33: float, checkpoint, where: str, record_rows,
              log) -> ProbePoint:
        _, _, state = self.last
        tangent = self.system.tangent(self.x)
        if state == geometry.STATE_NOT_CONVERGED and state not in tangent.flags:
            tangent.flags.append(state)
        self.tangents.append(step, eps33, tangent)
        notes = [f"C33 = {tangent.C[2, 2]:.4g} Pa"]
        if tangent.flags:
            notes.append(f"tangent {';'.join(tangent.flags)}")
        return ProbePoint([], {"C_hessian": tangent.C, "C_affine": tangent.affine,
                               "C_nonaffine": tangent.nonaffine}, notes)
