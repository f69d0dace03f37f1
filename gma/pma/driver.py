"""The in-house engine's compaction pieces: relaxation with the scene's budget, the checks
that declare a run diverged, probes and their rearrangement flags, the tangent table and the
checkpoints; ``compact`` runs the compaction (gma.compaction's driver over
gma.pma.engine.PmaEngine).

Each compaction step maps the particles affinely into the step's die (``map_to_die``) and
minimises the energy (``gma.pma.minimize``) until the residual of ``gma.geometry.residual`` is
below ``scene.pma.tolerance``.  The contacts file of step 0 and of each probe point holds
record.CONTACT_KEYS, positions, radii, wall_points, wall_normals, volume, eps33, step, energy,
sigma, and at probe points the exact tangent ``C_hessian``, ``C_affine``, ``C_nonaffine``
(6, 6) Pa; tangent.csv a row per probe point (TangentTable); state/step_NNNN.npz the
positions.

Probe points (``scene.pma.probes``): 'relax' relaxes each perturbation of the
scene's probe set (``scene.probes``: set, magnitude h, scheme, shear mode)
from the equilibrium, like YADE; 'hessian' computes the exact tangent
``C = (Phi_ee - Xi^T H^-1 Xi) / V`` (gma.pma.system.Tangent); 'both' does
both.  A relaxed probe whose second-order energy change drops below the
smooth prediction (the Hessian tangent if computed, else the other side of
the central pair) is flagged ``rearranged`` in the ``flag`` column, one off
the Hessian prediction by more than REARRANGEMENT_TOL ``nonsmooth``
(flag_rearrangements); a relaxation that stops unconverged is flagged
``not_converged``.

Divergence (the run stops with DivergenceError naming the step and cause,
the record of the completed steps intact): a non-finite energy or
position, a particle centre outside the box, or an overlap above
MAX_OVERLAP R.  Why 0.75 R: the Hertz law is a small-strain law used far
beyond its range at the end of the paper's path; the largest overlaps
measured at the end are 0.56 R (small scene, relative density 0.983) and
0.51 R (tiny at 0.99), sphere-wall contacts both, so the limit must lie above
them, and an overlap of 0.75 R (centres 1.25 R apart, a wall 0.25 R from a
centre) is reached on this path only by a runaway relaxation.

Resume: the state is the positions alone (the box comes from the loading path), and the
computation is deterministic, so a resumed run reproduces an uninterrupted one; tangent.csv
rows of uncommitted steps are dropped on resume.
"""
from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import numpy as np

from gma import geometry, record
from gma.compaction import Divergence
from gma.conventions import PROBE_SETS, STRAIN_COLUMNS, probe_signs, strain_tensor
from gma.packing import validate_packing
from gma.pma import kernel, minimize
from gma.pma.minimize import NewtonOptions
from gma.pma.system import VOIGT_WEIGHTS, System

ENGINE = "pma"
ENGINE_VERSION = "gma.pma 1"


def engines_used(scene, backend: str | None = None) -> tuple[str, ...]:
    """meta.json's engines_used: the kernel's laws, its energy-gradient backend (System's
    default unless given), the minimiser's methods (the scene's first-order one) and the
    tangent."""
    backend = backend or System.default_backend()
    return (kernel.ENGINE_NAMES + (f"energy_gradient_{backend}",)
            + minimize.ENGINE_NAMES + (f"first_order_{scene.pma.first_order}", "hessian_tangent"))
# Largest overlap (fraction of R) before the run is declared diverged (module docstring).
MAX_OVERLAP = 0.75
# A probe's second-order energy change q off the Hessian prediction by more than
# this fraction is flagged 'nonsmooth' (smooth changes differ by O(h / strain of
# the contacts), 1e-5..1e-2 measured at h = 1e-4, more where a contact opens or
# closes within +/- h) ...
REARRANGEMENT_TOL = 0.1
# ... and below (1 - DROP_TOL) of the prediction, or below zero, 'rearranged'
# (an energy drop: the probe took the packing into another minimum).
DROP_TOL = 0.5
# Compaction increments: L-BFGS until the residual is below scene.pma.first_order_until
# (1e-5 by default), then Newton (measured on the small scene with SuperLU: 10-30x faster
# than Newton alone, whose factorisations are wasted on the long rearrangement paths after
# an increment).  Unjammed probe relaxations use the same value.


def unjammed_floor(system: System) -> float:
    """gma.geometry.unjammed_energy_floor of the system (J): below it a state is unjammed."""
    return geometry.unjammed_energy_floor(system.n, system.law.n_pp, system.radius)


def classify(system: System, m: dict, scene) -> str:
    """gma.geometry.classify_state of a measured state (System.measure's dict)."""
    return geometry.classify_state(m["energy"], system.n, system.law.n_pp, system.radius,
                                   m["residual"], scene.pma.tolerance)


def relax_increment(system, x, scene, floor: float | None = None):
    """Relax a compaction increment (or an unjammed probe) with the scene's pma budget; it
    stops as soon as the energy is below the unjammed floor (``floor``, default
    unjammed_floor of a walled System; a periodic system's is given)."""
    floor = unjammed_floor(system) if floor is None else floor
    return system.relax(x, scene.pma.tolerance, increment_options(scene, floor))


def relax_from(system, x, scene, start_unjammed: bool, floor: float | None = None):
    """relax_increment of a step starting at x, by way of the harmonic surrogate first
    (gma.pma.surrogate) where the scene asks for it and the step starts from an unjammed
    state; the surrogate's evaluations are counted in the result's.  ``system``: a walled
    System or a periodic one (then ``floor``, its unjammed floor, is given)."""
    floor = unjammed_floor(system) if floor is None else floor
    if not (start_unjammed and scene.pma.unjammed_surrogate):
        return relax_increment(system, x, scene, floor)
    from gma.pma import surrogate
    r, spent = surrogate.relax_unjammed(system, x, scene.pma.unjammed_surrogate, floor)
    if r is not None:
        return r
    r = relax_increment(system, x, scene, floor)
    r.fallback_iterations += spent
    r.evaluations += spent
    return r


def below_floor(system, x, floor: float | None = None) -> bool:
    """Whether positions x (N, 3) in the system's walls are an unjammed state (the energy
    below the floor), from a contact search of their own (gma.pma.surrogate.hertz_energy)."""
    from gma.pma import surrogate
    return surrogate.hertz_energy(system, x) < (unjammed_floor(system) if floor is None
                                                else floor)


def relax_state(system: System, x, scene, volume: float, start_unjammed: bool = False):
    """relax_from, then measured and classified: (x (N, 3), System.measure's dict with
    'iterations' and 'converged' added, state)."""
    r = relax_from(system, x, scene, start_unjammed)
    xr = r.x.reshape(-1, 3)
    m = system.measure(xr, volume)
    m["iterations"] = r.iterations
    m["converged"] = bool(r.converged)
    return xr, m, classify(system, m, scene)


def newton_options(scene, first_order_until=None, energy_floor=None) -> NewtonOptions:
    """minimize()'s options from the scene's pma budgets and first-order method, L-BFGS first
    until ``first_order_until`` (None: Newton from the start), stopped below ``energy_floor``
    (None: never)."""
    pma = scene.pma
    return NewtonOptions(max_iterations=pma.max_iterations,
                         first_order_iterations=pma.first_order_iterations,
                         first_order=pma.first_order, first_order_stall=pma.first_order_stall,
                         lbfgs_memory=pma.lbfgs_memory, stagnation=pma.newton_stagnation,
                         first_order_until=first_order_until, energy_floor=energy_floor)


def increment_options(scene, energy_floor) -> NewtonOptions:
    """newton_options of a compaction increment: L-BFGS first until the scene's
    first_order_until (0: Newton from the start), stopped below ``energy_floor``."""
    fou = scene.pma.first_order_until
    return newton_options(scene, fou if fou > 0 else None, energy_floor)


# Energy noise of a converged relaxation relative to E0 (round-off and the
# residual tolerance): the absolute floor of the rearrangement test.
ENERGY_NOISE = 1e-10

TANGENT_ENTRIES = tuple((i, i) for i in range(6)) + tuple(
    (i, j) for i in range(6) for j in range(i + 1, 6))
TANGENT_NAMES = tuple(f"C{i + 1}{j + 1}" for i, j in TANGENT_ENTRIES)
TANGENT_PREFIXES = ("hess_", "affine_", "nonaffine_")
TANGENT_COLUMNS = (("step", "eps33", "volume", "n_network", "n_rattlers", "seconds", "flag")
                   + tuple(p + n for p in TANGENT_PREFIXES for n in TANGENT_NAMES))


class DivergenceError(Divergence):
    """The relaxation ran away; the message names the step and the cause."""


# --------------------------------------------------------------------------
# small files

# the record's own atomic write (temporary file in the same folder, fsync, rename)
_atomic_write = record.atomic_write_bytes


class TangentTable:
    """tangent.csv: one row per probe point with the 21 C_ij of the Hessian
    tangent and of its affine and non-affine parts (Pa, Voigt, C44 = C2323)."""

    def __init__(self, path: Path, completed: set[int]):
        self.path = Path(path)
        self.rows: list[dict] = []
        if self.path.exists():
            with open(self.path, newline="") as fh:
                for r in csv.DictReader(fh):
                    try:
                        if int(r["step"]) in completed:
                            self.rows.append(r)
                    except (KeyError, ValueError):
                        continue
            self._write()

    def _write(self):
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=TANGENT_COLUMNS, lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        for r in self.rows:
            w.writerow(r)
        _atomic_write(self.path, buf.getvalue().encode())

    def append(self, step: int, eps33: float, tangent) -> None:
        row = {"step": step, "eps33": repr(float(eps33)), "volume": repr(float(tangent.volume)),
               "n_network": tangent.n_network, "n_rattlers": tangent.n_rattlers,
               "seconds": repr(float(tangent.seconds)), "flag": ";".join(tangent.flags)}
        for prefix, C in zip(TANGENT_PREFIXES, (tangent.hessian, tangent.affine, tangent.nonaffine)):
            for name, (i, j) in zip(TANGENT_NAMES, TANGENT_ENTRIES):
                row[prefix + name] = repr(float(C[i, j]))
        self.rows = [r for r in self.rows if int(r["step"]) != step] + [row]
        self._write()


def read_tangent(path) -> list[dict]:
    """tangent.csv rows with numbers converted (flag kept as text)."""
    out = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            out.append({k: (v if k == "flag" else float(v)) for k, v in r.items()})
    return out


def save_checkpoint(path: Path, positions, step: int, eps33: float) -> None:
    buf = io.BytesIO()
    np.savez(buf, positions=np.asarray(positions, dtype=float), step=step, eps33=eps33)
    _atomic_write(path, buf.getvalue())


def load_checkpoint(path: Path) -> np.ndarray:
    """The positions of a checkpoint; RecordError naming the file if missing or unreadable."""
    return record.read_checkpoint_npz(path, "positions")


# --------------------------------------------------------------------------
# checks

def check_state(system: System, x, where: str) -> None:
    """Raise DivergenceError if x (N, 3) is not a sane state of the walled system."""
    x = np.asarray(x).reshape(-1, 3)
    check_positions_finite(x, where)
    dist = kernel.wall_distances(x, system.wall_points, system.wall_normals)
    if np.any(dist < 0):
        p, w = np.unravel_index(int(np.argmin(dist)), dist.shape)
        raise DivergenceError(f"{where}: particle {p} left the box through wall {w} "
                              f"(centre {-dist[p, w] / system.radius:.3f} R beyond the plane)")
    c = system.contacts(x)
    gmax = float(np.max(c.g, initial=0.0))
    hmax = float(np.max(c.h, initial=0.0))
    if gmax >= hmax:
        k = int(np.argmax(c.g)) if len(c.g) else 0
        what = f"particles {c.i[k]} and {c.j[k]}" if len(c.g) else ""
    else:
        k = int(np.argmax(c.h))
        what = f"particle {c.wp[k]} and wall {c.ww[k]}"
    check_energy_and_overlap(sum(kernel.energies(c, system.law)), max(gmax, hmax),
                             system.radius, where, what)


def check_positions_finite(x, where: str) -> None:
    """Raise DivergenceError naming the first particle of x (N, 3) with a NaN or inf."""
    bad = ~np.all(np.isfinite(x), axis=1)
    if np.any(bad):
        raise DivergenceError(f"{where}: position of particle {int(np.nonzero(bad)[0][0])} "
                              f"is not finite (NaN/inf)")


def check_energy_and_overlap(energy: float, max_overlap: float, radius: float, where: str,
                             between: str) -> None:
    """Raise DivergenceError if the energy is not finite or the largest overlap (``between``
    the bodies named) is beyond what the Hertz law is used for (MAX_OVERLAP R): the same
    test in both containers."""
    if not np.isfinite(energy):
        raise DivergenceError(f"{where}: the energy is not finite")
    if max_overlap > MAX_OVERLAP * radius:
        raise DivergenceError(f"{where}: overlap {max_overlap / radius:.3f} R between "
                              f"{between} exceeds the limit {MAX_OVERLAP} R of the Hertz law here")


# --------------------------------------------------------------------------
# probes

def contact_keys(c: kernel.Contacts) -> np.ndarray:
    """Sorted int64 keys of a contact set (pairs i * N + j, walls -1 - (6 p + w))."""
    return np.sort(np.concatenate([c.i * np.int64(c.n) + c.j, -1 - (6 * c.wp + c.ww)]))


def relax_probes(system: System, A, c, x_eq, step: int, scene, factor=None, progress=None,
                 first_order_until=None, executor=None):
    """Relax every perturbation of the scene's probe set from the equilibrium x_eq.

    Returns probes.csv rows (record.PROBE_COLUMNS + energy_pp, energy_pw,
    volume, magnitude, contacts_changed = contacts made or broken relative to
    the equilibrium: a contact onset within +/- h makes the energy non-smooth
    there, so probe and Hessian C differ by more than O(h^2)); the system's
    walls are restored afterwards.

    ``executor`` (gma.parallel, kind local or dask): the probes run as
    independent tasks (probe_task), each worker rebuilding the System from
    x_eq; rows come back in the probe-set order whatever order they finish
    in.  Without one (or a serial one) they run here, reusing ``factor``.
    """
    pr = scene.probes
    items = [(name, unit, sign) for name, unit in PROBE_SETS[pr.set]
             for sign in probe_signs(pr.scheme)]
    if executor is not None and executor.kind != "serial":
        tasks = [{"key": f"pma-step{step:04d}-{name}{sign:+d}", "scene": scene.to_dict(),
                  "radii": system.radii, "A": np.asarray(A, dtype=float),
                  "c": np.asarray(c, dtype=float), "x_eq": np.asarray(x_eq, dtype=float),
                  "step": step, "probe": name, "sign": sign,
                  "first_order_until": first_order_until} for name, _, sign in items]
        rows = executor.map(probe_task, tasks)
        if progress:
            progress(f"    {len(rows)} probes on {executor.describe()}: "
                     f"{sum(r['seconds'] for r in rows):.2f} s of relaxation")
        return rows
    rows = []
    base_walls = (system.wall_points, system.wall_normals, system.centre)
    keys0 = contact_keys(system.contacts(x_eq))
    try:
        for done, (name, unit, sign) in enumerate(items, start=1):
            row = _relax_one(system, A, c, x_eq, keys0, step, scene, name, unit, sign, factor,
                             first_order_until)
            rows.append(row)
            if progress:
                progress(f"    probe {name:>5} {sign:+d} ({done}/{len(items)}): "
                         f"{row['iterations']} it, residual {row['residual']:.1e}, "
                         f"{row['seconds']:.2f} s{'' if not row['flag'] else ' NOT CONVERGED'}")
    finally:
        system.set_walls(*base_walls)
    return rows


def _relax_one(system, A, c, x_eq, keys0, step, scene, name, unit, sign, factor,
               first_order_until) -> dict:
    """One probe relaxation (perturbation ``name`` at ``sign`` h) from x_eq: its probes.csv row.
    Leaves the system's walls on the perturbed box."""
    pr = scene.probes
    h = pr.magnitude
    t0 = time.perf_counter()
    de = [h * sign * float(u) for u in unit]
    A2, c2, x2 = geometry.deform(A, c, x_eq, strain_tensor(de), pr.shear_mode)
    pts, nrm = geometry.walls(A2, c2)
    system.set_walls(pts, nrm, c2)
    r = system.relax(x2, scene.pma.tolerance,
                     newton_options(scene, first_order_until, unjammed_floor(system)),
                     factor=factor)
    xr = r.x.reshape(-1, 3)
    check_state(system, xr, f"step {step}, probe {name} {sign:+d}")
    cc = system.contacts(xr)
    epp, epw = kernel.energies(cc, system.law)
    state = geometry.classify_state(epp + epw, system.n, system.law.n_pp, system.radius,
                                    r.residual, scene.pma.tolerance)
    return probe_row(step, name, sign, de, energies=(epp, epw), residual=r.residual,
                     iterations=r.iterations, state=state, volume=geometry.volume(A2),
                     magnitude=h, seconds=time.perf_counter() - t0,
                     contacts_changed=int(len(np.setxor1d(keys0, contact_keys(cc)))))


def probe_row(step: int, name: str, sign: int, de, *, energies, residual, iterations, state,
              volume, magnitude, seconds, contacts_changed) -> dict:
    """The probes.csv row of one probe relaxation, in either container: the strain ``de`` of
    the probe, the relaxed state's (E_pp, E_pw) ``energies``, residual, iterations and state
    (flagged, like YADE's rows, when it is not 'jammed': unjammed, not_converged)."""
    epp, epw = energies
    return {"step": step, "probe": name, "sign": sign,
            **dict(zip(STRAIN_COLUMNS, de)),
            "energy": epp + epw, "residual": residual, "iterations": iterations,
            "seconds": seconds,
            "flag": "" if state == geometry.STATE_JAMMED else state,
            "energy_pp": epp, "energy_pw": epw, "volume": volume,
            "magnitude": magnitude, "contacts_changed": contacts_changed}


# Worker-side cache of probe_task: the System, its equilibrium factor and contact keys of the
# last probe point seen (a worker gets many tasks of the same point in a row).
_TASK_CACHE: dict = {}


def probe_task(task: dict) -> dict:
    """One probe relaxation as an independent task (gma.parallel): its probes.csv row.

    task: scene (Scene.to_dict()), radii (N,) m, A (3, 3) and c (3,) m the
    die, x_eq (N, 3) m the equilibrium, step, probe (name in the scene's
    set), sign, first_order_until.  The System is rebuilt from these (and
    kept for the next task of the same point); the equilibrium factor is
    recomputed once per point by a Newton relaxation from x_eq.
    """
    from gma import scene as scene_mod

    x_eq = np.asarray(task["x_eq"], dtype=float)
    ident = (task["step"], x_eq.shape, hash(x_eq.tobytes()),
             json.dumps(task["scene"], sort_keys=True, default=str))
    cached = _TASK_CACHE.get("point")
    if cached is None or cached[0] != ident:
        sc = scene_mod.from_dict(task["scene"])
        law = kernel.Law.from_scene(sc)
        pts, nrm = geometry.walls(task["A"], task["c"])
        system = System(task["radii"], law, pts, nrm, task["c"], ordering=sc.pma.ordering)
        r0 = system.relax(x_eq, sc.pma.tolerance, newton_options(sc))
        keys0 = contact_keys(system.contacts(x_eq))
        cached = (ident, sc, system, r0.factor, keys0)
        _TASK_CACHE["point"] = cached
    _, sc, system, factor, keys0 = cached
    unit = dict(PROBE_SETS[sc.probes.set])[task["probe"]]
    pts, nrm = geometry.walls(task["A"], task["c"])
    try:
        return _relax_one(system, task["A"], task["c"], x_eq, keys0, task["step"], sc,
                          task["probe"], unit, int(task["sign"]), factor,
                          task.get("first_order_until"))
    finally:
        system.set_walls(pts, nrm, task["c"])


def unjammed_tangent(system: System, x, volume: float):
    """The tangent of an unjammed state (classify): C = 0, flag 'unjammed', no solve."""
    from gma.pma.system import Tangent
    z = np.zeros((6, 6))
    return Tangent(z, z.copy(), z.copy(), 0, int(system.rattlers(x).sum()), volume,
                   [geometry.STATE_UNJAMMED], 0.0)


def unjammed_probe_rows(system: System, A, c, x, step: int, scene, m: dict) -> list[dict]:
    """probes.csv rows of an unjammed probe point: nothing is relaxed; every perturbation
    gets the state's own energy (C = 0: gma.probes flags such a point no_load_bearing) and
    the flag 'unjammed'."""
    pr = scene.probes
    rows = []
    for name, unit, sign in ((n, u, s) for n, u in PROBE_SETS[pr.set]
                             for s in probe_signs(pr.scheme)):
        de = [pr.magnitude * sign * float(u) for u in unit]
        A2, _, _ = geometry.deform(A, c, x, strain_tensor(de), pr.shear_mode)
        rows.append({"step": step, "probe": name, "sign": sign, **dict(zip(STRAIN_COLUMNS, de)),
                     "energy": m["energy"], "residual": m["residual"], "iterations": 0,
                     "seconds": 0.0, "flag": geometry.STATE_UNJAMMED,
                     "energy_pp": m["energy_pp"], "energy_pw": m["energy_pw"],
                     "volume": geometry.volume(A2), "magnitude": pr.magnitude,
                     "contacts_changed": 0})
    return rows


def energy_floor(law: kernel.Law, radius: float) -> float:
    """Absolute energy resolution (J) of a relaxation: 1e-6 of the energy of a contact at
    the force floor of gma.geometry.force_scale (overlap 1e-3 R).  Unjammed states have
    energies far below it (pure noise), jammed ones far above."""
    return 1e-6 * 0.4 * law.n_pp * (1e-3 * radius) ** 2.5


def flag_rearrangements(rows, E0: float, phi_e, K=None, tol: float = REARRANGEMENT_TOL,
                        drop: float = DROP_TOL, noise: float = ENERGY_NOISE,
                        floor_abs: float = 0.0) -> list[dict]:
    """Flag probe rows whose energy left the smooth branch.

    q = E - E0 - phi_e . de is the second-order part of the energy change
    (phi_e = dE/de at the equilibrium, J; de the tensor increment).  The
    smooth prediction ``ref`` is 1/2 de K de with K (6, 6) J the Hessian
    tangent d2E/de2, or, without K, the larger q of the +/- pair.

    'rearranged'  q < 0 (the energy fell below the tangent plane) or
                  q < (1 - drop) ref: an energy drop, the probe moved the
                  packing into another minimum;
    'nonsmooth'   otherwise |q - ref| > tol |ref| (only with K): contacts
                  made or broken within the probe bend the energy.
    Both with an absolute floor noise |E0| + floor_abs.
    """
    floor = noise * abs(E0) + floor_abs + 1e-300
    phi_e = np.asarray(phi_e, dtype=float)
    des = [np.array([float(r[k]) for k in STRAIN_COLUMNS]) for r in rows]
    qs = [float(r["energy"]) - E0 - float(phi_e @ de) for r, de in zip(rows, des)]
    by_name: dict[str, list[int]] = {}
    for k, r in enumerate(rows):
        by_name.setdefault(r["probe"], []).append(k)
    for k, r in enumerate(rows):
        q, de = qs[k], des[k]
        r["q"] = q
        if geometry.STATE_UNJAMMED in str(r.get("flag", "")).split(";"):
            continue     # energies below the unjammed floor: their changes are noise
        if K is not None:
            ref = 0.5 * float(de @ K @ de)
        else:
            ref = max([qs[m] for m in by_name[r["probe"]]])
        new = None
        if q < -floor or q < (1 - drop) * ref - floor:
            new = "rearranged"
        elif K is not None and abs(q - ref) > tol * abs(ref) + floor:
            new = "nonsmooth"
        if new:
            flags = [f for f in str(r.get("flag", "")).split(";") if f]
            if new not in flags:
                flags.append(new)
            r["flag"] = ";".join(flags)
        r["q"] = q
    return rows


def flag_probe_rows(rows, E0: float, phi_e, tangent, law: kernel.Law, radius: float) -> list:
    """flag_rearrangements of a probe point's rows against the tangent's K when there is one,
    at the relaxation's energy resolution; the rows without their working column q."""
    flag_rearrangements(rows, E0, phi_e, tangent_K(tangent) if tangent is not None else None,
                        floor_abs=energy_floor(law, radius))
    for row in rows:
        row.pop("q", None)
    return rows


def tangent_K(tangent) -> np.ndarray:
    """d2E/de2 (6, 6) J of a Tangent (e_k tensor components)."""
    return tangent.hessian * np.outer(VOIGT_WEIGHTS, VOIGT_WEIGHTS) * tangent.volume


# --------------------------------------------------------------------------
# the run

def compaction_die(box0, eps33):
    """The die of box ``box0`` (lx, ly, lz) m at axial strain ``eps33``: (A (3, 3) box
    vectors, centre c (3,), wall points (6, 3), inward wall normals (6, 3)), from
    geometry.compaction_box and geometry.walls."""
    A, c = geometry.compaction_box(box0, eps33)
    pts, nrm = geometry.walls(A, c)
    return A, c, pts, nrm


def scene_die(scene, eps33):
    """compaction_die of the scene's loading path (gma.compaction.LoadingPath) at ``eps33``:
    the box the compaction had at that strain."""
    from gma.compaction import loading_path

    box = loading_path(scene).box(eps33)
    pts, nrm = box.walls()
    return box.A, box.c, pts, nrm


def map_to_die(A_prev, c_prev, x, A, c):
    """Map x affinely from the axis-aligned box (A_prev, c_prev) to the axis-aligned box (A, c):
    geometry.deform by the strain increment 1 - l_a / l_a,prev of each axis about the old
    centre, then the centre's translation.  Per axis, so that an axis whose length does not
    change gets an exactly zero strain."""
    A_prev = np.asarray(A_prev, dtype=float)
    A = np.asarray(A, dtype=float)
    for M, which in ((A_prev, "A_prev"), (A, "A")):
        if np.any(M != np.diag(np.diag(M))):
            raise ValueError(f"map_to_die: {which} is not an axis-aligned box: {M.tolist()}")
    de = np.diag(1.0 - np.diag(A) / np.diag(A_prev))
    _, _, x2 = geometry.deform(A_prev, c_prev, x, de, "tilt")
    return x2 + (c - c_prev)


def make_engine(scene, radii, verbose: bool = False, executor=None):
    """The gma.pma engine of the scene's container: PmaEngine between walls, PmaPeriodicEngine
    in a periodic cell (which refuses, naming the key, what it does not simulate)."""
    if scene.loading.container == "periodic":
        from gma.pma.periodic_engine import PeriodicOptions, PmaPeriodicEngine
        return PmaPeriodicEngine(scene, radii, PeriodicOptions(verbose=verbose, executor=executor))
    from gma.pma.engine import PmaEngine, PmaOptions
    return PmaEngine(scene, radii, PmaOptions(verbose=verbose, executor=executor))


def compact(scene, packing_path, out_dir, resume: bool = True, verbose: bool = False,
            log=None, stop_after: int | None = None, executor=None) -> Path:
    """Run (or resume) the compaction of ``scene`` (Scene or path) with gma.pma: the driver
    gma.compaction.compact over gma.pma.engine.PmaEngine; returns out_dir.

    ``stop_after``: stop after committing that step (tests); ``log``: a function taking a
    line (default: print to stdout, flushed); ``executor``: a gma.parallel executor for the
    probe relaxations (relax_probes; default serial, here); ``verbose``: a line per probe.
    """
    from gma import compaction, scene as scene_mod

    if not hasattr(scene, "pma"):
        scene = scene_mod.load(scene)
    packing = validate_packing(packing_path, scene)
    engine = make_engine(scene, packing.radii, verbose=verbose, executor=executor)
    options = compaction.CompactionOptions(resume=resume, stop_after=stop_after,
                                           log=log or compaction.print_line)
    return compaction.compact(engine, scene, packing, out_dir, options)
