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
Relaxed probes (``pma.probes = "relax"`` or ``"both"``): each perturbation deforms the cell
(and maps the particles with it), the packing relaxes at that cell, and the rows are flagged
like the walled engine's; they run serially here.

The contacts file keeps the walled layout: ``wall_points``/``wall_normals`` are the cell's
faces (drawn as the box; no contact touches them, ``is_wall`` is all False) and ``cell`` is H.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from gma import geometry, hertz
from gma.compaction import Box, ProbePoint, Relaxed
from gma.conventions import PROBE_SETS, effects_of, probe_signs, strain_tensor
from gma.pma import driver, kernel, minimize
from gma.pma.engine import PmaEngine
from gma.pma.periodic import COMPILED, PeriodicSystem


class UnsupportedPeriodicSetting(ValueError):
    """The scene asks the periodic engine for something it does not do."""


@dataclass
class PeriodicOptions:
    verbose: bool = False
    executor: object = None       # unused: the cell probes run serially


def check_supported(scene) -> None:
    """UnsupportedPeriodicSetting naming the key of anything this engine does not simulate."""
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
            self.system = PeriodicSystem(self.radii, self.law.n_pp, box.A,
                                         ordering=self.scene.pma.ordering)
        else:
            self.system.set_cell(box.A)
        self.box = box

    def impose_box(self, box: Box) -> None:
        # as the walled engine's: a function of the checkpoint the step starts from
        self.start_unjammed = bool(self.scene.pma.unjammed_surrogate) and driver.below_floor(
            self.system, self.x, self._floor())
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
        r = driver.relax_from(self.system, self.x, self.scene, self.start_unjammed,
                              self._floor())
        self.x = r.x.reshape(-1, 3)
        driver.check_positions_finite(self.x, where)
        relaxed, m = self._measure()
        c = m["contacts"]
        k = int(np.argmax(c["overlap"])) if len(c["overlap"]) else 0
        driver.check_energy_and_overlap(
            m["energy"], m["max_overlap"], self.system.radius, where,
            f"particles {c['id1'][k]} and {c['id2'][k]}" if len(c["overlap"]) else "")
        relaxed.iterations = r.iterations
        self.last = (r, m, relaxed.state)
        return relaxed

    # --- probes ---

    def probe(self, step: int, eps33: float, checkpoint, where: str, record_rows,
              log) -> ProbePoint:
        """The exact cell tangent and/or the relaxed probes as cell deformations
        (scene.pma.probes)."""
        _, m, state = self.last
        tangent, contacts, notes = None, {}, []
        if self.scene.pma.probes in ("hessian", "both"):
            tangent = self.system.tangent(self.x)
            if state == geometry.STATE_NOT_CONVERGED and state not in tangent.flags:
                tangent.flags.append(state)
            contacts = {"C_hessian": tangent.C, "C_affine": tangent.affine,
                        "C_nonaffine": tangent.nonaffine}
            notes.append(f"C33 = {tangent.C[2, 2]:.4g} Pa")
            if tangent.flags:
                notes.append(f"tangent {';'.join(tangent.flags)}")
        rows = []
        if self.scene.pma.probes in ("relax", "both"):
            box = self.box
            if state == geometry.STATE_UNJAMMED:
                rows = driver.unjammed_probe_rows(self.system, box.A, box.c, self.x, step,
                                                  self.scene, {**m, "energy_pp": m["energy"],
                                                               "energy_pw": 0.0})
            else:
                rows = self._relaxed_probes(step, m, tangent,
                                            log if self.options.verbose else None)
            record_rows(rows)
        if tangent is not None:
            self.tangents.append(step, eps33, tangent)
        return ProbePoint(rows, contacts, notes)

    def _relaxed_probes(self, step: int, m: dict, tangent, progress) -> list[dict]:
        """Each perturbation of the probe set as a deformation of the cell (the particles
        mapped with it, gma.geometry.deform in tilt mode), relaxed at that cell; the cell is
        restored afterwards.  Rows and flags as the walled engine's (driver.relax_probes,
        driver.flag_rearrangements), with the first strain derivative of the energy from the
        contacts (the cell's own: every contact is a pair)."""
        scene, system, x, box = self.scene, self.system, self.x, self.box
        pr = scene.probes
        c0 = system.contacts(x)
        keys0 = _pair_keys(c0)
        f0 = hertz.force(self.law.n_pp, c0.g)
        phi_e = (f0 * c0.d) @ kernel.voigt_products(c0.u)[1]
        items = [(name, unit, sign) for name, unit in PROBE_SETS[pr.set]
                 for sign in probe_signs(pr.scheme)]
        rows = []
        try:
            for done, (name, unit, sign) in enumerate(items, start=1):
                rows.append(self._relax_one(step, name, unit, sign, keys0))
                if progress:
                    r = rows[-1]
                    progress(f"    probe {name:>5} {sign:+d} ({done}/{len(items)}): "
                             f"{r['iterations']} it, residual {r['residual']:.1e}, "
                             f"{r['seconds']:.2f} s{'' if not r['flag'] else ' ' + r['flag']}")
        finally:
            system.set_cell(box.A)
        return driver.flag_probe_rows(rows, m["energy"], phi_e, tangent, self.law, system.radius)

    def _relax_one(self, step: int, name: str, unit, sign: int, keys0) -> dict:
        scene, system, box = self.scene, self.system, self.box
        h = scene.probes.magnitude
        t0 = time.perf_counter()
        de = [h * sign * float(u) for u in unit]
        A2, _, x2 = geometry.deform(box.A, box.c, self.x, strain_tensor(de), "tilt")
        system.set_cell(A2)
        r = system.relax(x2, scene.pma.tolerance,
                         driver.newton_options(scene, None, self._floor()))
        mr = system.measure(r.x)
        state = geometry.classify_state(mr["energy"], system.n, self.law.n_pp, system.radius,
                                        mr["residual"], scene.pma.tolerance)
        return driver.probe_row(step, name, sign, de, energies=(mr["energy"], 0.0),
                                residual=mr["residual"], iterations=r.iterations, state=state,
                                volume=geometry.volume(A2), magnitude=h,
                                seconds=time.perf_counter() - t0,
                                contacts_changed=len(keys0 ^ _pair_keys(system.contacts(r.x))))


def _pair_keys(c) -> set:
    """The contacts of a periodic contact set as (i, j, image) keys."""
    return set(zip(c.i.tolist(), c.j.tolist(), map(tuple, np.asarray(c.n, dtype=int).tolist())))
