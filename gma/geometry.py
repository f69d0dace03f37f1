"""Box, walls, affine maps and contact statistics shared by both engines.

Standard library and numpy only (YADE's Python imports it).  Conventions are
those of ``gma.conventions`` (compression positive, walls x-, x+, y-, y+, z-, z+).

The box is a parallelepiped given by its centre ``c`` (3,) m and edge matrix
``A`` (3, 3) m whose columns are the three edge vectors; the undeformed box of
the compaction path is axis-aligned, ``A = diag(lx, ly, lz)``, with its
bottom face at z = 0 and its lower corner at the origin.  A strain increment
``de`` (compression positive) maps it affinely about its centre,
``A' = F A``, ``x' = c + F (x - c)``, ``F = I - de``.
"""
from __future__ import annotations

import numpy as np

from gma.conventions import N_WALLS, affine_map


def compaction_box(box0, eps33: float, lateral_ratio: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(A, c) of the box after nominal axial strain eps33 on the axisymmetric path of
    ``lateral_ratio`` r = eps11/eps33 = eps22/eps33 (nominal strains, compression positive):
    r = 0 is the die, r = 1 isotropic compression, r = -1/2 isochoric to first order.  The
    lower corner stays at the origin (the bottom and the x-, y- walls fixed, the others moved
    in), so the die's top alone moves."""
    lx0, ly0, lz0 = (float(v) for v in box0)
    lat = 1.0 - float(lateral_ratio) * eps33
    lx, ly, lz = lx0 * lat, ly0 * lat, lz0 * (1.0 - eps33)
    return np.diag([lx, ly, lz]), np.array([lx / 2, ly / 2, lz / 2])


def walls(A: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (6, 3), inward unit normals (6, 3)) of the faces of box (A, c).

    Face 2a is the one at c - A[:, a] / 2, face 2a+1 at c + A[:, a] / 2.  The
    face normal is the row a of A^-1 (normal to the other two edges).
    """
    A = np.asarray(A, dtype=float)
    c = np.asarray(c, dtype=float)
    inv = np.linalg.inv(A)
    points = np.empty((N_WALLS, 3))
    normals = np.empty((N_WALLS, 3))
    for a in range(3):
        n = inv[a] / np.linalg.norm(inv[a])
        points[2 * a] = c - A[:, a] / 2
        normals[2 * a] = n
        points[2 * a + 1] = c + A[:, a] / 2
        normals[2 * a + 1] = -n
    return points, normals


def volume(A: np.ndarray) -> float:
    """Box volume (m^3)."""
    return float(abs(np.linalg.det(A)))


def deform(A, c, positions, strain_increment, shear_mode: str = "tilt"):
    """Apply a compression-positive strain increment (3, 3) to the box and the particles.

    Returns (A', c, positions').  ``shear_mode='tilt'``: the box deforms with
    the particles (its faces rotate).  ``'slide'``: the particles deform
    affinely, the faces keep their orientation and only the normal part of
    each face's displacement is applied (frictionless walls can only push),
    i.e. the box takes the normal part of the increment only.
    """
    de = np.asarray(strain_increment, dtype=float)
    F = affine_map(de)
    new_pos = c + (np.asarray(positions) - c) @ F.T
    if shear_mode == "tilt":
        return F @ A, np.asarray(c, dtype=float), new_pos
    if shear_mode == "slide":
        return affine_map(np.diag(np.diag(de))) @ A, np.asarray(c, dtype=float), new_pos
    raise ValueError(f"shear_mode {shear_mode!r}: must be 'tilt' or 'slide'")


def wall_stress(forces_on_walls: np.ndarray, contact_points: np.ndarray, vol: float) -> np.ndarray:
    """Stress (3, 3) Pa, compression positive, from the forces the particles exert on the walls.

    sigma_ij = (1 / V) sum_c f_i x_j over wall contacts (symmetrised), with f
    the force on the wall (N) and x its point of application (m).  For an
    axis-aligned box this is the total force on the two x walls over two
    faces' areas, and so on.  The result does not depend on the origin because
    the wall forces balance.
    """
    f = np.asarray(forces_on_walls, dtype=float).reshape(-1, 3)
    x = np.asarray(contact_points, dtype=float).reshape(-1, 3)
    s = f.T @ x / vol
    return 0.5 * (s + s.T)


def virial_stress(fn, distance, normal, vol: float) -> np.ndarray:
    """Contact virial stress (3, 3) Pa, compression positive: (1 / V) sum fn d n (x) n over
    sphere-sphere contacts (fn the normal force magnitude, d the centre distance, n the unit
    normal): the stress of a periodic cell, which has no walls to measure it on."""
    u = np.asarray(normal, dtype=float).reshape(-1, 3)
    return np.einsum("m,ma,mb->ab", np.asarray(fn, dtype=float) * np.asarray(distance, dtype=float),
                     u, u) / float(vol)


def contact_statistics(id1, id2, n_particles: int) -> dict:
    """Counts of a contact list (walls have negative ids).

    Rattlers: particles with fewer than 4 contacts (walls counted), removed
    iteratively together with their contacts, since a sphere held by fewer
    than d + 1 = 4 frictionless contacts carries no load in a stable network.
    coordination = (2 n_pp + n_pw) / (N - n_rattlers) over the remaining
    network (0 when nothing is left).
    """
    id1 = np.asarray(id1, dtype=np.int64)
    id2 = np.asarray(id2, dtype=np.int64)
    is_wall = (id1 < 0) | (id2 < 0)
    active = np.ones(len(id1), dtype=bool)
    rattler = np.zeros(n_particles, dtype=bool)
    while True:
        counts = np.zeros(n_particles, dtype=np.int64)
        for ids in (id1[active], id2[active]):
            ids = ids[ids >= 0]
            np.add.at(counts, ids, 1)
        new = (~rattler) & (counts < 4)
        if not new.any():
            break
        rattler |= new
        drop = np.zeros(len(id1), dtype=bool)
        for ids in (id1, id2):
            ok = ids >= 0
            drop[ok] |= rattler[ids[ok]]
        active &= ~drop
    n_rattlers = int(rattler.sum())
    n_pp = int((active & ~is_wall).sum())
    n_pw = int((active & is_wall).sum())
    kept = n_particles - n_rattlers
    return {
        "n_contacts": int((~is_wall).sum()),
        "n_wall_contacts": int(is_wall.sum()),
        "n_rattlers": n_rattlers,
        "coordination": (2 * n_pp + n_pw) / kept if kept else 0.0,
    }


def force_scale(n_h: float, radius: float, contact_forces=None) -> float:
    """Force (N) that residuals are measured against.

    The larger of the mean contact force and n_H (1e-3 R)^1.5, the force of a
    contact overlapping by a thousandth of the radius: relative to the load
    when the packing carries one, and still meaningful with few or no contacts.
    """
    floor = n_h * (1e-3 * radius) ** 1.5
    if contact_forces is None or len(contact_forces) == 0:
        return floor
    return max(float(np.mean(np.abs(contact_forces))), floor)


# A relaxed state whose elastic energy per particle is below this many n_H R^2.5 carries no
# load: "unjammed".  n_H R^2.5 is the Hertz energy scale (0.4 n_H R^2.5 is one contact
# overlapping by R).  1e-13 is the energy of about three contacts per particle overlapping by
# 6e-6 R; a jammed packing that close to its jamming point (dphi ~ 1e-5) is not resolved by the
# compaction increments anyway.  Both engines classify with this one function.
UNJAMMED_ENERGY_PER_PARTICLE = 1e-13
STATE_JAMMED = "jammed"
STATE_UNJAMMED = "unjammed"
STATE_NOT_CONVERGED = "not_converged"


def unjammed_energy_floor(n_particles: int, n_h: float, radius: float) -> float:
    """Total elastic energy (J) below which a relaxed state of n_particles is unjammed."""
    return UNJAMMED_ENERGY_PER_PARTICLE * int(n_particles) * n_h * radius ** 2.5


def classify_state(energy: float, n_particles: int, n_h: float, radius: float,
                   residual_value: float, tolerance: float) -> str:
    """'unjammed' (energy below the floor), 'jammed' (residual below tolerance) or 'not_converged'.

    The energy test comes first: an unloaded packing has no meaningful force
    scale, so its residual need not fall, but its energy does.
    """
    if energy < unjammed_energy_floor(n_particles, n_h, radius):
        return STATE_UNJAMMED
    if residual_value < tolerance:
        return STATE_JAMMED
    return STATE_NOT_CONVERGED


def residual(net_forces: np.ndarray, n_h: float, radius: float, contact_forces=None) -> float:
    """Equilibrium residual: max over particles of |net force| / force_scale (dimensionless)."""
    f = np.asarray(net_forces, dtype=float).reshape(-1, 3)
    if len(f) == 0:
        return 0.0
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", f, f))) / force_scale(n_h, radius, contact_forces))
