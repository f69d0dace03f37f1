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


_NO_SHIFT = np.zeros((1, 3))


def _touching_pairs(x, radii, i0, j0, shift, shifted):
    """The first pass of the kernels (this module's and gma.pma.periodic's): (touching (M,)
    the indices k of the candidate pairs in contact, d2 < (R_i + R_j)^2, in increasing
    order, separation (M, 4) their l = x_j - x_i (+ shift[k] where ``shifted``) and |l|^2,
    their count).  Found without a branch, because the test is true about half the time near
    jamming and its mispredictions cost more than the contact law; the second pass applies the
    law to the touching pairs alone, in the candidates' order, so the sums are term for term
    those of one pass with a branch."""
    m = i0.shape[0]
    touching = np.empty(m, dtype=np.int64)
    separation = np.empty((m, 4))
    found = 0
    for k in range(m):
        i = i0[k]
        j = j0[k]
        lx = x[j, 0] - x[i, 0]
        ly = x[j, 1] - x[i, 1]
        lz = x[j, 2] - x[i, 2]
        if shifted:
            lx += shift[k, 0]
            ly += shift[k, 1]
            lz += shift[k, 2]
        rs = radii[i] + radii[j]
        d2 = lx * lx + ly * ly + lz * lz
        separation[found, 0] = lx
        separation[found, 1] = ly
        separation[found, 2] = lz
        separation[found, 3] = d2
        touching[found] = k
        found += 1 if d2 < rs * rs else 0     # kept only where in contact
    return touching, separation, found


def _energy_gradient(x, radii, i0, j0, wall_points, wall_normals, wall_start, wall_members,
                     n_pp, n_pw, k_pp, k_pw):
    """The Hertz energies, and the gradient, force sum and contact count of the Hertz law, or
    where k_pp > 0 of the harmonic surrogate 0.5 k g^2 (force k g; gma.pma.surrogate), whose
    energy is the sixth value (0 for Hertz)."""
    harmonic = k_pp > 0.0
    n = x.shape[0]
    touching, separation, found = _touching_pairs(x, radii, i0, j0, _NO_SHIFT, False)
    grad = np.zeros((n, 3))
    e_pp = 0.0
    e_h = 0.0
    f_sum = 0.0
    count = found
    for t in range(found):
        k = touching[t]
        i = i0[k]
        j = j0[k]
        lx = separation[t, 0]
        ly = separation[t, 1]
        lz = separation[t, 2]
        d = np.sqrt(separation[t, 3])
        g = radii[i] + radii[j] - d
        sg = np.sqrt(g)
        e_pp += g * g * sg
        if harmonic:
            e_h += k_pp * g * g
            f = k_pp * g
        else:
            f = n_pp * g * sg
        f_sum += f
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


def _scan(fs, rs, members, q0, q1, fi0, fi1, fi2, ri, H, diagonal, s0, s1, s2, i, found_j,
          found_s, m):
    """Append to found_j / found_s (from entry m) every particle j > i among the cell-ordered
    entries q0 .. q1 - 1 whose image at shift (s0, s1, s2) is within R_i + R_j + skin (ri =
    R_i + skin) of fractional position (fi0, fi1, fi2); found_s holds the shift as one code, 9 (s0 + 1) +
    3 (s1 + 1) + s2 + 1.  Returns the new count.  No branch on the tests: the entry is
    written, then kept or not."""
    code = 9 * (s0 + 1) + 3 * (s1 + 1) + s2 + 1
    for q in range(q0, q1):
        d0 = fs[q, 0] + s0 - fi0
        d1 = fs[q, 1] + s1 - fi1
        d2 = fs[q, 2] + s2 - fi2
        if diagonal:
            lx = H[0, 0] * d0
            ly = H[1, 1] * d1
            lz = H[2, 2] * d2
        else:
            lx = H[0, 0] * d0 + H[0, 1] * d1 + H[0, 2] * d2
            ly = H[1, 0] * d0 + H[1, 1] * d1 + H[1, 2] * d2
            lz = H[2, 0] * d0 + H[2, 1] * d1 + H[2, 2] * d2
        rc = ri + rs[q]
        j = members[q]
        found_j[m] = j
        found_s[m] = code
        keep = (lx * lx + ly * ly + lz * lz < rc * rc) & (j > i)
        m += 1 if keep else 0
    return m


def _wrapped_cell(c, count, wrap):
    """(cell, image shift, valid) of neighbour cell index c along an axis of ``count`` cells."""
    if 0 <= c < count:
        return c, 0, True
    if not wrap:
        return c, 0, False
    return (c + count, -1, True) if c < 0 else (c - count, 1, True)


def _binned_pairs(f, w, H, radii, skin, ncell, wrap):
    """Candidate pairs by a cell list: every (i < j, image n) with |l| < R_i + R_j + skin,
    l = H (f_j + n - f_i), for fractional positions f (N, 3) in [0, 1) of the box H (3, 3),
    binned into ncell (3,) cells a side, each at least the cutoff 2 R_max + skin wide.  With
    ``wrap`` the box is a periodic cell: a neighbour cell across a face is an image, n = +-1
    along that axis (at most one image of a pair is within the cutoff, the cell being more than
    twice the cutoff wide); without it n = 0.  The shift returned is n + w_i - w_j, relative to
    the positions H (f + w).  Sorted by (i, j): the order of the sums the kernels make.

    Why: it replaces k-d trees (scipy's cKDTree over 27 images in a periodic cell, 18-21 ms at
    the paper size; 7-9 ms between walls) and their sort, which the minimiser calls every
    couple of hundred evaluations near jamming.  A pair at the cutoff is never a contact, so
    where rounding puts it in or out of this list or the tree's changes no sum."""
    n = f.shape[0]
    nc0, nc1, nc2 = ncell[0], ncell[1], ncell[2]
    cell_of = np.empty(n, dtype=np.int64)
    coords = np.empty((n, 3), dtype=np.int64)
    for p in range(n):
        for a in range(3):
            c = int(f[p, a] * ncell[a])
            coords[p, a] = min(max(c, 0), ncell[a] - 1)
        cell_of[p] = (coords[p, 0] * nc1 + coords[p, 1]) * nc2 + coords[p, 2]
    start = np.zeros(nc0 * nc1 * nc2 + 1, dtype=np.int64)
    for p in range(n):
        start[cell_of[p] + 1] += 1
    for c in range(nc0 * nc1 * nc2):
        start[c + 1] += start[c]
    cursor = start[:-1].copy()
    members = np.empty(n, dtype=np.int64)
    for p in range(n):
        members[cursor[cell_of[p]]] = p
        cursor[cell_of[p]] += 1
    fs = np.empty((n, 3))            # positions and radii in cell order: a row of cells is
    rs = np.empty(n)                 # one contiguous range
    for q in range(n):
        for a in range(3):
            fs[q, a] = f[members[q], a]
        rs[q] = radii[members[q]]
    cap = 16 * n + 16
    out_i = np.empty(cap, dtype=np.int64)
    out_j = np.empty(cap, dtype=np.int64)
    out_n = np.empty((cap, 3), dtype=np.int64)
    fullest = 0
    for c in range(nc0 * nc1 * nc2):
        fullest = max(fullest, start[c + 1] - start[c])
    found_j = np.empty(27 * fullest + 1, dtype=np.int64)   # room for every neighbour of one i
    found_s = np.empty(27 * fullest + 1, dtype=np.int64)
    diagonal = H[0, 1] == 0.0 and H[0, 2] == 0.0 and H[1, 0] == 0.0 and H[1, 2] == 0.0 \
        and H[2, 0] == 0.0 and H[2, 1] == 0.0
    total = 0
    for i in range(n):
        fi0, fi1, fi2 = f[i, 0], f[i, 1], f[i, 2]
        ri = radii[i] + skin
        c2i = coords[i, 2]
        m = 0
        for o0 in range(-1, 2):
            c0, s0, ok0 = _wrapped_cell(coords[i, 0] + o0, nc0, wrap)
            if not ok0:
                continue
            for o1 in range(-1, 2):
                c1, s1, ok1 = _wrapped_cell(coords[i, 1] + o1, nc1, wrap)
                if not ok1:
                    continue
                base = (c0 * nc1 + c1) * nc2
                if not wrap or (1 <= c2i <= nc2 - 2):      # one range, no image along 3
                    lo = max(c2i - 1, 0)
                    hi = min(c2i + 1, nc2 - 1)
                    m = _scan(fs, rs, members, start[base + lo], start[base + hi + 1], fi0,
                              fi1, fi2, ri, H, diagonal, s0, s1, 0, i, found_j, found_s, m)
                else:
                    for o2 in range(-1, 2):
                        c2, s2, _ = _wrapped_cell(c2i + o2, nc2, wrap)
                        m = _scan(fs, rs, members, start[base + c2], start[base + c2 + 1],
                                  fi0, fi1, fi2, ri, H, diagonal, s0, s1, s2, i, found_j,
                                  found_s, m)
        for a in range(1, m):        # by j (one image per pair within the cutoff)
            t = a
            while t > 0 and found_j[t - 1] > found_j[t]:
                found_s[t], found_s[t - 1] = found_s[t - 1], found_s[t]
                found_j[t], found_j[t - 1] = found_j[t - 1], found_j[t]
                t -= 1
        if total + m > cap:
            cap = 2 * (total + m)
            grown_i = np.empty(cap, dtype=np.int64)
            grown_j = np.empty(cap, dtype=np.int64)
            grown_n = np.empty((cap, 3), dtype=np.int64)
            grown_i[:total] = out_i[:total]
            grown_j[:total] = out_j[:total]
            grown_n[:total] = out_n[:total]
            out_i, out_j, out_n = grown_i, grown_j, grown_n
        for t in range(m):
            j = found_j[t]
            out_i[total] = i
            out_j[total] = j
            code = found_s[t]
            out_n[total, 0] = code // 9 - 1 + int(w[i, 0]) - int(w[j, 0])
            out_n[total, 1] = (code // 3) % 3 - 1 + int(w[i, 1]) - int(w[j, 1])
            out_n[total, 2] = code % 3 - 1 + int(w[i, 2]) - int(w[j, 2])
            total += 1
    return out_i[:total].copy(), out_j[:total].copy(), out_n[:total].copy()


def binned_pairs(f, w, H, widths, radii, skin: float, cutoff: float, wrap: bool):
    """(i, j, n) of :func:`_binned_pairs` for fractional positions f (N, 3) in [0, 1) with
    integer offsets w (N, 3) (the positions are H (f + w)), the cells as many a side as fit
    the ``cutoff`` (2 R_max + skin) into the box's ``widths`` (3,), the distances between its
    opposite faces."""
    ncell = np.maximum(np.floor(np.asarray(widths, dtype=float) / float(cutoff)), 1)
    ncell = ncell.astype(np.int64)
    if wrap and np.any(ncell < 2):
        raise ValueError(f"binned_pairs: a periodic cell {widths} wide needs at least two "
                         f"cells of the cutoff {cutoff} a side")
    return _binned_pairs_jit(np.ascontiguousarray(f, dtype=np.float64),
                             np.ascontiguousarray(w, dtype=np.float64),
                             np.ascontiguousarray(H, dtype=np.float64),
                             np.ascontiguousarray(radii, dtype=np.float64), float(skin),
                             ncell, bool(wrap))


def _walls_kernel(x, args):
    """The Hertz energy and gradient in gma.pma.compiled_lbfgs's kernel form: args = (radii,
    i0, j0, wall_points, wall_normals, wall_start, wall_members, n_pp, n_pw)."""
    radii, i0, j0, wall_points, wall_normals, wall_start, wall_members, n_pp, n_pw = args
    e_pp, e_pw, grad, f_sum, count, _ = _energy_gradient_jit(
        x, radii, i0, j0, wall_points, wall_normals, wall_start, wall_members, n_pp, n_pw,
        0.0, 0.0)
    return e_pp + e_pw, grad, f_sum, count


if AVAILABLE:
    _touching_pairs = numba.njit(cache=True, nogil=True, inline="always")(_touching_pairs)
    _energy_gradient_jit = numba.njit(cache=True, nogil=True, fastmath=False)(_energy_gradient)
    _moved_beyond_jit = numba.njit(cache=True, nogil=True, fastmath=False)(_moved_beyond)
    walls_kernel = numba.njit(cache=True, nogil=True, fastmath=False)(_walls_kernel)
    _scan = numba.njit(cache=True, nogil=True, inline="always")(_scan)
    _wrapped_cell = numba.njit(cache=True, nogil=True, inline="always")(_wrapped_cell)
    _binned_pairs_jit = numba.njit(cache=True, nogil=True)(_binned_pairs)
else:  # pragma: no cover
    _energy_gradient_jit = _moved_beyond_jit = walls_kernel = _binned_pairs_jit = None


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
