"""Compiled (numba) energy and gradient: the minimiser's hot path.

``energy_gradient(x, radii, i0, j0, wall_points, wall_normals, n_pp, n_pw)``
returns (E_pp, E_pw, dE/dx (N, 3), the sum of the contact force magnitudes,
the number of contacts) for the same energy as gma.pma.kernel
(Hertz sphere-sphere over the candidate pairs i0 < j0 and sphere-plane walls,
positive overlaps only), in one pass over the pairs instead of kernel's
find_contacts + gradient (a dozen numpy passes and temporaries).

Why compiled: at the paper scale one numpy evaluation costs 2.2 ms and an
L-BFGS relaxation of a jammed 0.5 % increment takes 1,000-7,000 of them
(benchmarks/bench_pma.py prints both kernels side by side).  The numpy kernel
stays the reference (tests/test_pma_compiled.py checks this one against it)
and is what the Hessian, the tangent and the measurements use.
"""
from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a pinned dependency
    numba = None

AVAILABLE = numba is not None


def _energy_gradient(x, radii, i0, j0, wall_points, wall_normals, wall_start, wall_members,
                     n_pp, n_pw, k_pp, k_pw):
    """The Hertz energies, and the gradient, force sum and contact count of the Hertz law, or
    where k_pp > 0 of the harmonic surrogate 0.5 k g^2 (force k g; gma.pma.surrogate), whose
    energy is the sixth value (0 for Hertz)."""
    harmonic = k_pp > 0.0
    n = x.shape[0]
    grad = np.zeros((n, 3))
    e_pp = 0.0
    e_h = 0.0
    f_sum = 0.0
    count = 0
    for k in range(i0.shape[0]):
        i = i0[k]
        j = j0[k]
        lx = x[j, 0] - x[i, 0]
        ly = x[j, 1] - x[i, 1]
        lz = x[j, 2] - x[i, 2]
        rs = radii[i] + radii[j]
        d2 = lx * lx + ly * ly + lz * lz
        if d2 >= rs * rs:
            continue
        d = np.sqrt(d2)
        g = rs - d
        sg = np.sqrt(g)
        e_pp += g * g * sg
        if harmonic:
            e_h += k_pp * g * g
            f = k_pp * g
        else:
            f = n_pp * g * sg
        f_sum += f
        count += 1
        f = f / d                  # f u = (f / d) l
        grad[i, 0] += f * lx
        grad[i, 1] += f * ly
        grad[i, 2] += f * lz
        grad[j, 0] -= f * lx
        grad[j, 1] -= f * ly
        grad[j, 2] -= f * lz
    e_pw = 0.0
    for w in range(wall_points.shape[0]):
        nx = wall_normals[w, 0]
        ny = wall_normals[w, 1]
        nz = wall_normals[w, 2]
        off = wall_points[w, 0] * nx + wall_points[w, 1] * ny + wall_points[w, 2] * nz
        for idx in range(wall_start[w], wall_start[w + 1]):
            p = wall_members[idx]
            h = radii[p] - (x[p, 0] * nx + x[p, 1] * ny + x[p, 2] * nz - off)
            if h <= 0.0:
                continue
            sh = np.sqrt(h)
            e_pw += h * h * sh
            if harmonic:
                e_h += k_pw * h * h
                fw = k_pw * h
            else:
                fw = n_pw * h * sh
            f_sum += fw
            count += 1
            grad[p, 0] -= fw * nx
            grad[p, 1] -= fw * ny
            grad[p, 2] -= fw * nz
    return 0.4 * n_pp * e_pp, 0.4 * n_pw * e_pw, grad, f_sum, count, 0.5 * e_h


def _moved_beyond(positions, reference, limit2):
    """Whether any particle is more than sqrt(limit2) from its reference position (the
    neighbour list's rebuild test; the squared distances summed as kernel.NeighbourList's)."""
    for p in range(positions.shape[0]):
        dx = positions[p, 0] - reference[p, 0]
        dy = positions[p, 1] - reference[p, 1]
        dz = positions[p, 2] - reference[p, 2]
        if dx * dx + dy * dy + dz * dz > limit2:
            return True
    return False


def _walls_kernel(x, args):
    """The Hertz energy and gradient in gma.pma.compiled_lbfgs's kernel form: args = (radii,
    i0, j0, wall_points, wall_normals, wall_start, wall_members, n_pp, n_pw)."""
    radii, i0, j0, wall_points, wall_normals, wall_start, wall_members, n_pp, n_pw = args
    e_pp, e_pw, grad, f_sum, count, _ = _energy_gradient_jit(
        x, radii, i0, j0, wall_points, wall_normals, wall_start, wall_members, n_pp, n_pw,
        0.0, 0.0)
    return e_pp + e_pw, grad, f_sum, count


if AVAILABLE:
    _energy_gradient_jit = numba.njit(cache=True, nogil=True, fastmath=False)(_energy_gradient)
    _moved_beyond_jit = numba.njit(cache=True, nogil=True, fastmath=False)(_moved_beyond)
    walls_kernel = numba.njit(cache=True, nogil=True, fastmath=False)(_walls_kernel)
else:  # pragma: no cover
    _energy_gradient_jit = _moved_beyond_jit = walls_kernel = None


def energy_gradient(x, radii, i0, j0, wall_points, wall_normals, n_pp: float, n_pw: float,
                    wall_lists=None):
    """(E_pp J, E_pw J, gradient (N, 3) N, sum of contact forces N, contacts) of positions
    x (N, 3); see the module docstring.  ``wall_lists`` (start (W + 1,), members): the
    particles each wall can touch (:func:`wall_candidates`), in increasing order; default
    every particle at every wall (the same sums: a particle off the list has no overlap)."""
    return _call(x, radii, i0, j0, wall_points, wall_normals, n_pp, n_pw, 0.0, 0.0,
                 wall_lists)[:5]


def harmonic_energy_gradient(x, radii, i0, j0, wall_points, wall_normals, n_pp: float,
                             n_pw: float, k_pp: float, k_pw: float, wall_lists=None):
    """(E_h J, E_Hertz J, dE_h/dx (N, 3) N, sum of the harmonic contact forces N, contacts) of
    the harmonic surrogate 0.5 k g^2 (spring constants k_pp, k_pw > 0 N/m) with the same
    contacts, and the Hertz energy of the same positions (gma.pma.surrogate)."""
    if not (k_pp > 0 and k_pw > 0):
        raise ValueError(f"harmonic_energy_gradient: k_pp = {k_pp!r}, k_pw = {k_pw!r}: both "
                         f"must be positive")
    epp, epw, g, f_sum, count, e_h = _call(x, radii, i0, j0, wall_points, wall_normals,
                                           n_pp, n_pw, k_pp, k_pw, wall_lists)
    return e_h, epp + epw, g, f_sum, count


def _call(x, radii, i0, j0, wall_points, wall_normals, n_pp, n_pw, k_pp, k_pw, wall_lists):
    if not AVAILABLE:
        raise RuntimeError("gma.pma.compiled needs numba (pip install numba, pinned in "
                           "pyproject.toml); or use System(..., backend='numpy')")
    n, nw = len(x), len(wall_points)
    if wall_lists is None:
        wall_lists = (np.arange(nw + 1, dtype=np.int64) * n, np.tile(np.arange(n), nw))
    start, members = wall_lists
    return _energy_gradient_jit(np.ascontiguousarray(x, dtype=np.float64),
                                np.ascontiguousarray(radii, dtype=np.float64),
                                np.ascontiguousarray(i0, dtype=np.int64),
                                np.ascontiguousarray(j0, dtype=np.int64),
                                np.ascontiguousarray(wall_points, dtype=np.float64),
                                np.ascontiguousarray(wall_normals, dtype=np.float64),
                                np.ascontiguousarray(start, dtype=np.int64),
                                np.ascontiguousarray(members, dtype=np.int64),
                                float(n_pp), float(n_pw), float(k_pp), float(k_pw))


def wall_candidates(x, radii, wall_points, wall_normals, skin: float):
    """(start (W + 1,), members): for each wall the particles (increasing index) whose
    surface is within ``skin`` of its plane at positions x.  While no particle moves more than
    skin / 2 from x (the neighbour list's test) and the walls stay, no other particle can
    touch a wall, so energy_gradient over these lists equals the sum over every particle."""
    x = np.asarray(x, dtype=float)
    lists = []
    for p0, nrm in zip(np.asarray(wall_points, float), np.asarray(wall_normals, float)):
        reach = radii - (x @ nrm - p0 @ nrm)          # the overlap with the plane
        lists.append(np.nonzero(reach > -skin)[0])
    start = np.concatenate([[0], np.cumsum([len(m) for m in lists])]).astype(np.int64)
    members = np.concatenate(lists).astype(np.int64) if lists else np.zeros(0, np.int64)
    return start, members


def moved_beyond(positions, reference, limit: float) -> bool:
    """Whether any particle of positions (N, 3) is more than ``limit`` from reference."""
    return bool(_moved_beyond_jit(np.ascontiguousarray(positions, dtype=np.float64),
                                  np.ascontiguousarray(reference, dtype=np.float64),
                                  float(limit) ** 2))
