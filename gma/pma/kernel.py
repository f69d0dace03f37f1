"""Hertz energy, gradient, sparse Hessian and strain derivatives (pure functions).

Units: positions and radii m, energy J, forces N, stiffness N/m.

Energy of a configuration of spheres (centres ``x`` (N, 3), radii ``R`` (N,))
between planar walls (points ``p_w`` (6, 3) on the inner faces, inward unit
normals ``n_w`` (6, 3), any orientation)::

    E = sum_pairs 0.4 n_pp g^2.5 + sum_(sphere, wall) 0.4 n_pw h^2.5
    g = R_i + R_j - |x_j - x_i|          (sphere-sphere overlap)
    h = R_i - (x_i - p_w) . n_w          (sphere-wall overlap, wall_law 'box')

only positive overlaps counting.  This is exactly what YADE's frictionless
Mindlin law does with Box walls of the spheres' material (gma.hertz):
``n_pw = n_pp = n_H``, overlap R minus the centre-to-plane distance.

Strain derivatives.  The tangent needs the energy as a function of the
positions *and* of a homogeneous strain increment ``e`` (6,) applied to the
whole system, in the parametrisation the probes use (gma.geometry.deform)::

    x = c + F (y - c),  F = I - D(e),  D = sum_k e_k B_k  (compression positive)
    walls: p' = c + G (p - c), n' = G^-T n / |G^-T n|,  G = F ('tilt') or
           I - diag(D) ('slide')

with ``e`` the tensor components (e11, e22, e33, e23, e13, e12) and ``B_k``
the symmetric unit tensors (B_23 has ones at (2,3) and (3,2)).  Phi(y, e) is
the energy of the mapped system; at e = 0 it is E(y).  ``strain_derivatives``
returns Phi_e (6,), the mixed block Xi = d2 Phi / dy de (3N, 6) and the
affine block Phi_ee (6, 6), prestress (geometric) terms included, all at
e = 0.  The relaxed energy E*(e) = min_y Phi(y, e) then has
d2E*/de2 = Phi_ee - Xi^T H^-1 Xi (H = d2 Phi/dy2 = the Hessian).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from gma import hertz
from gma.conventions import VOIGT_ORDER
from gma.pma import compiled

# Names recorded in meta.json (engines_used).
ENGINE_NAMES = ("hertz_sphere_sphere", "hertz_sphere_wall_plane")

# The unit tensors B_k of the Voigt strain components.
BASIS = np.zeros((6, 3, 3))
for _k, (_a, _b) in enumerate(VOIGT_ORDER):
    BASIS[_k, _a, _b] = 1.0
    BASIS[_k, _b, _a] = 1.0


@dataclass(frozen=True)
class Law:
    """Hertz constants (N / m^1.5) of sphere-sphere and sphere-wall contacts."""

    n_pp: float
    n_pw: float

    @classmethod
    def from_scene(cls, scene) -> "Law":
        m, p = scene.material, scene.particles
        return cls(hertz.hertz_constant(m.young, m.poisson, p.radius),
                   hertz.wall_constant(m.young, m.poisson, p.radius, scene.contact.wall_law))

    @classmethod
    def from_material(cls, young: float, poisson: float, radius: float,
                      wall_law: str = "box") -> "Law":
        return cls(hertz.hertz_constant(young, poisson, radius),
                   hertz.wall_constant(young, poisson, radius, wall_law))


# --------------------------------------------------------------------------
# neighbour search

def candidate_pairs(positions: np.ndarray, radii: np.ndarray, skin: float) -> np.ndarray:
    """(M, 2) int pairs i < j with |x_j - x_i| < R_i + R_j + skin, sorted by (i, j): a
    compiled cell list (gma.pma.compiled.binned_pairs) where numba is installed, else
    :func:`tree_pairs`."""
    if not compiled.AVAILABLE or len(positions) < 2:
        return tree_pairs(positions, radii, skin)
    x = np.asarray(positions, dtype=float)
    rc = 2.0 * float(np.max(radii)) + float(skin)
    lo = x.min(axis=0)
    span = np.maximum(x.max(axis=0) - lo, rc)
    f = np.minimum((x - lo) / span, 1.0)
    i, j, _ = compiled.binned_pairs(f, np.zeros_like(f), np.diag(span), span, radii, skin, rc,
                                    wrap=False)
    return np.stack([i, j], axis=1)


def tree_pairs(positions: np.ndarray, radii: np.ndarray, skin: float) -> np.ndarray:
    """:func:`candidate_pairs` by scipy's cKDTree: the reference the cell list is tested
    against, and the list without numba."""
    if len(positions) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    rmax = float(np.max(radii))
    pairs = cKDTree(positions).query_pairs(2 * rmax + skin, output_type="ndarray")
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) and float(np.min(radii)) != rmax:
        d = np.linalg.norm(positions[pairs[:, 1]] - positions[pairs[:, 0]], axis=1)
        pairs = pairs[d < radii[pairs[:, 0]] + radii[pairs[:, 1]] + skin]
    # a fixed order makes sums reproducible whatever the tree returned: by (i, j), sorted as
    # one int64 key i N + j (the order of np.lexsort((j, i)) at a twentieth of its cost)
    n = np.int64(len(positions))
    key = np.sort(pairs[:, 0] * n + pairs[:, 1])
    return np.stack([key // n, key % n], axis=1)


class NeighbourList:
    """Verlet list: candidate pairs within R_i + R_j + skin, rebuilt when any
    particle has moved more than skin / 2 since the last build (so no pair
    closer than R_i + R_j can be missing)."""

    def __init__(self, skin: float, moved_beyond=None):
        """``moved_beyond(positions, reference, limit) -> bool`` (optional): the rebuild test
        (gma.pma.compiled's, which stops at the first particle beyond); default numpy's."""
        self.skin = float(skin)
        self.moved_beyond = moved_beyond
        self.reference = None
        self.pairs = np.zeros((0, 2), dtype=np.int64)
        self.i0 = self.j0 = np.zeros(0, dtype=np.int64)
        self.builds = 0

    def get(self, positions: np.ndarray, radii: np.ndarray) -> np.ndarray:
        if self.reference is None or self.reference.shape != positions.shape:
            return self._build(positions, radii)
        if self.moved_beyond is not None:
            if self.moved_beyond(positions, self.reference, 0.5 * self.skin):
                return self._build(positions, radii)
            return self.pairs
        moved = positions - self.reference
        if float(np.max(np.einsum("ij,ij->i", moved, moved), initial=0.0)) > (0.5 * self.skin) ** 2:
            return self._build(positions, radii)
        return self.pairs

    def _build(self, positions, radii):
        self.pairs = candidate_pairs(positions, radii, self.skin)
        self.i0 = np.ascontiguousarray(self.pairs[:, 0])
        self.j0 = np.ascontiguousarray(self.pairs[:, 1])
        self.reference = np.array(positions, dtype=float, copy=True)
        self.builds += 1
        return self.pairs


# --------------------------------------------------------------------------
# contacts

@dataclass
class Contacts:
    """Active contacts (positive overlap) of a configuration.

    Sphere-sphere (M rows): i, j (i < j), l = x_j - x_i (M, 3) m, d = |l| m,
    u = l / d, g = overlap m.  Sphere-wall (W rows): wp particle, ww wall id,
    dist centre-to-plane m, h = overlap m, normal = inward wall normal (W, 3).
    """

    n: int
    i: np.ndarray
    j: np.ndarray
    l: np.ndarray
    d: np.ndarray
    u: np.ndarray
    g: np.ndarray
    wp: np.ndarray
    ww: np.ndarray
    dist: np.ndarray
    h: np.ndarray
    normal: np.ndarray
    sg: np.ndarray | None = None        # sqrt(g), sqrt(h): cached by find_contacts
    sh: np.ndarray | None = None
    _forces: tuple | None = None

    @property
    def n_pp(self) -> int:
        return len(self.i)

    @property
    def n_pw(self) -> int:
        return len(self.wp)


def wall_distances(positions, wall_points, wall_normals) -> np.ndarray:
    """(N, 6) signed distances (m) of the centres to the wall planes, positive inside."""
    wall_normals = np.asarray(wall_normals, dtype=float)
    off = np.einsum("wk,wk->w", np.asarray(wall_points, dtype=float), wall_normals)
    return np.asarray(positions) @ wall_normals.T - off


def find_contacts(positions, radii, pairs, wall_points, wall_normals) -> Contacts:
    """Contacts with positive overlap among candidate ``pairs`` and with the walls.

    ``pairs`` is an (M, 2) array or a tuple (i, j) of contiguous index arrays
    (faster: NeighbourList.i0, .j0).
    """
    x = np.asarray(positions, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if isinstance(pairs, tuple):
        i0, j0 = pairs
    else:
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        i0, j0 = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
    l = x.take(j0, axis=0) - x.take(i0, axis=0)
    d2 = np.einsum("ij,ij->i", l, l)
    r0 = float(radii[0]) if len(radii) else 0.0
    if len(radii) and np.all(radii == r0):
        rs = 2.0 * r0
        k = np.flatnonzero(d2 < rs * rs)
        i, j, l = i0.take(k), j0.take(k), l.take(k, axis=0)
        d = np.sqrt(d2.take(k))
        g = rs - d
    else:
        d = np.sqrt(d2)
        g = radii.take(i0) + radii.take(j0) - d
        m = g > 0
        i, j, l, d, g = i0[m], j0[m], l[m], d[m], g[m]
    u = l / d[:, None]
    dist = wall_distances(x, wall_points, wall_normals)
    hw = radii[:, None] - dist
    wp, ww = np.nonzero(hw > 0)
    c = Contacts(n=len(x), i=i, j=j, l=l, d=d, u=u, g=g, wp=wp, ww=ww,
                 dist=dist[wp, ww], h=hw[wp, ww],
                 normal=np.asarray(wall_normals, dtype=float)[ww])
    c.sg, c.sh = np.sqrt(c.g), np.sqrt(c.h)
    return c


def hertz_law(n, g):
    """(energy J, force N, stiffness N/m) per contact of Hertz constant n (N / m^1.5) and
    overlap g > 0 (m): 0.4 n g^2.5, n g^1.5, 1.5 n g^0.5."""
    s = np.sqrt(g)
    return 0.4 * n * g * g * s, n * g * s, 1.5 * n * s


def _roots(c: Contacts):
    if getattr(c, "sg", None) is None:
        c.sg, c.sh = np.sqrt(c.g), np.sqrt(c.h)
    return c.sg, c.sh


def energies(c: Contacts, law: Law) -> tuple[float, float]:
    """(sphere-sphere, sphere-wall) elastic energy, J."""
    sg, sh = _roots(c)
    return (0.4 * law.n_pp * float(np.dot(c.g * c.g, sg)),
            0.4 * law.n_pw * float(np.dot(c.h * c.h, sh)))


def contact_forces(c: Contacts, law: Law) -> tuple[np.ndarray, np.ndarray]:
    """Normal force magnitudes (N): (sphere-sphere (M,), sphere-wall (W,))."""
    if getattr(c, "_forces", None) is None:
        sg, sh = _roots(c)
        c._forces = (law.n_pp * c.g * sg, law.n_pw * c.h * sh)
    return c._forces


_AR3 = np.arange(3)


def gradient(c: Contacts, law: Law) -> np.ndarray:
    """dE/dx (N, 3), N (minus the net force on each particle)."""
    f, fw = contact_forces(c, law)
    fu = f[:, None] * c.u            # force on j is +f u (pushes j away from i)
    fwn = fw[:, None] * c.normal     # force of the wall on the sphere is +fw n
    out = np.empty((c.n, 3))
    n = c.n
    for a in range(3):
        out[:, a] = (np.bincount(c.i, fu[:, a], n) - np.bincount(c.j, fu[:, a], n)
                     - np.bincount(c.wp, fwn[:, a], n))
    return out


def wall_forces(c: Contacts, law: Law) -> np.ndarray:
    """(6, 3) total force (N) the particles exert on each wall (outward, -n)."""
    _, fw = contact_forces(c, law)
    out = np.zeros((6, 3))
    for a in range(3):
        out[:, a] = -np.bincount(c.ww, fw * c.normal[:, a], 6)
    return out


def wall_contact_points(c: Contacts, positions) -> np.ndarray:
    """(W, 3) feet of the perpendiculars from the centres on the wall planes, m."""
    return np.asarray(positions)[c.wp] - c.dist[:, None] * c.normal


# --------------------------------------------------------------------------
# Hessian

def pair_blocks(c: Contacts, law: Law, geometric: bool = True) -> np.ndarray:
    """(M, 3, 3) d2E/dx_j2 of each sphere-sphere contact: k u u^T - (f/d)(I - u u^T).

    ``geometric=False`` drops the (negative) prestress term: k u u^T, the
    positive semi-definite Gauss-Newton part.
    """
    _, f, k = hertz_law(law.n_pp, c.g)
    uu = c.u[:, :, None] * c.u[:, None, :]
    if not geometric:
        return k[:, None, None] * uu
    t = (f / c.d)[:, None, None]
    return (k[:, None, None] + t) * uu - t * np.eye(3)


def wall_blocks(c: Contacts, law: Law) -> np.ndarray:
    """(W, 3, 3) d2E/dx2 of each sphere-wall contact: k n n^T."""
    _, _, k = hertz_law(law.n_pw, c.h)
    return k[:, None, None] * c.normal[:, :, None] * c.normal[:, None, :]


def hessian(c: Contacts, law: Law, free=None, pp_mask=None, pw_mask=None,
            geometric: bool = True) -> sp.csc_matrix:
    """Sparse Hessian d2E/dx2 (3F, 3F) over the ``free`` particles (bool (N,),
    all by default), dof 3 a + k of the a-th free particle.

    A contact with one end not free contributes its diagonal block to the free
    end (the other end is held fixed).  ``pp_mask`` / ``pw_mask`` select which
    contacts count (all by default).  ``geometric=False``: the Gauss-Newton
    part only (no prestress term), positive semi-definite.
    """
    n = c.n
    free = np.ones(n, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    local = np.full(n, -1, dtype=np.int64)
    local[free] = np.arange(int(free.sum()))
    nf = int(free.sum())
    K = pair_blocks(c, law, geometric)
    i, j = c.i, c.j
    if pp_mask is not None:
        K, i, j = K[pp_mask], i[pp_mask], j[pp_mask]
    Kw = wall_blocks(c, law)
    wp = c.wp
    if pw_mask is not None:
        Kw, wp = Kw[pw_mask], wp[pw_mask]
    # diagonal blocks, summed per particle with bincount
    diag = np.zeros((n, 9))
    Kf, Kwf = K.reshape(-1, 9), Kw.reshape(-1, 9)
    for q in range(9):
        diag[:, q] = (np.bincount(i, Kf[:, q], n) + np.bincount(j, Kf[:, q], n)
                      + np.bincount(wp, Kwf[:, q], n))
    li, lj = local[i], local[j]
    both = (li >= 0) & (lj >= 0)
    li, lj, Kb = li[both], lj[both], -Kf[both]
    a = np.arange(3)
    ra = np.repeat(a, 3)   # row offset within block for q = 3 r + s
    ca = np.tile(a, 3)
    fl = np.nonzero(free)[0]
    rows = np.concatenate([
        (3 * np.arange(nf))[:, None] + ra,
        (3 * li)[:, None] + ra, (3 * lj)[:, None] + ra]).ravel()
    cols = np.concatenate([
        (3 * np.arange(nf))[:, None] + ca,
        (3 * lj)[:, None] + ca, (3 * li)[:, None] + ca]).ravel()
    data = np.concatenate([diag[fl], Kb, Kb]).ravel()
    H = sp.csc_matrix((data, (rows, cols)), shape=(3 * nf, 3 * nf))
    return H


# --------------------------------------------------------------------------
# strain derivatives

def _wall_strain_terms(wall_points, wall_normals, centre, shear_mode: str):
    """Taylor coefficients at e = 0 of the mapped wall distance
    dist(y, e) = alpha(e) . (y - c) - beta(e) for each wall.

    Returns alpha1 (6w, 3, 6), alpha2 (6w, 3, 6, 6), beta1 (6w, 6), beta2 (6w, 6, 6):
    first and second derivatives with respect to e (alpha0 = n, beta0 = q . n).
    """
    nw = len(wall_normals)
    B = BASIS
    G = B.copy() if shear_mode == "tilt" else np.array([np.diag(np.diag(b)) for b in B])
    if shear_mode not in ("tilt", "slide"):
        raise ValueError(f"shear_mode {shear_mode!r}: must be 'tilt' or 'slide'")
    alpha1 = np.zeros((nw, 3, 6))
    alpha2 = np.zeros((nw, 3, 6, 6))
    beta1 = np.zeros((nw, 6))
    beta2 = np.zeros((nw, 6, 6))
    for w in range(nw):
        n = np.asarray(wall_normals[w], dtype=float)
        q = np.asarray(wall_points[w], dtype=float) - centre
        Gn = G @ n            # (6, 3): G_k n
        Bn = B @ n            # (6, 3): B_k n
        a = Gn @ n            # (6,): n . G_k n
        m1 = Gn - a[:, None] * n     # d m / d e_k
        alpha1[w] = (m1 - Bn).T
        beta1[w] = -a * (q @ n)
        GG = np.einsum("kab,lbc->klac", G, G)
        GGn = GG @ n                 # (6, 6, 3): G_k G_l n
        GnGn = Gn @ Gn.T             # (6, 6)
        m2 = (GGn + GGn.transpose(1, 0, 2)
              - a[:, None, None] * Gn[None, :, :] - a[None, :, None] * Gn[:, None, :]
              - 3 * GnGn[:, :, None] * n + 3 * np.outer(a, a)[:, :, None] * n)
        BGn = np.einsum("kab,lb->kla", B, Gn)   # (6, 6, 3): B_k G_l n
        Dm1 = (BGn + BGn.transpose(1, 0, 2)
               - a[None, :, None] * Bn[:, None, :] - a[:, None, None] * Bn[None, :, :])
        alpha2[w] = (m2 - Dm1).transpose(2, 0, 1)
        Gq = G @ q                   # (6, 3)
        beta2[w] = m2 @ q - (Gq @ m1.T + (Gq @ m1.T).T)
    return alpha1, alpha2, beta1, beta2


def voigt_products(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For unit vectors u (M, 3): Bu (M, 6, 3) = B_k u and a (M, 6) = u . B_k u."""
    Bu = np.einsum("kab,mb->mka", BASIS, u)
    a = np.einsum("mka,ma->mk", Bu, u)
    return Bu, a


@dataclass
class StrainDerivatives:
    """Derivatives of Phi(y, e) at e = 0 (see the module docstring).

    phi_e (6,) J; xi (N, 3, 6) N (rows of particles outside the selection
    are zero); phi_ee (6, 6) J.
    """

    phi_e: np.ndarray
    xi: np.ndarray
    phi_ee: np.ndarray


def strain_derivatives(c: Contacts, law: Law, positions, centre, wall_points, wall_normals,
                       shear_mode: str = "tilt", pp_mask=None, pw_mask=None) -> StrainDerivatives:
    """Phi_e, Xi and Phi_ee at e = 0 over the selected contacts (all by default)."""
    n = c.n
    centre = np.asarray(centre, dtype=float)
    sel = np.ones(c.n_pp, dtype=bool) if pp_mask is None else np.asarray(pp_mask, dtype=bool)
    selw = np.ones(c.n_pw, dtype=bool) if pw_mask is None else np.asarray(pw_mask, dtype=bool)
    # --- sphere-sphere
    u, d, g = c.u[sel], c.d[sel], c.g[sel]
    i, j = c.i[sel], c.j[sel]
    _, f, k = hertz_law(law.n_pp, g)
    Bu, a = voigt_products(u)
    phi_e = (f * d) @ a
    # Phi_{y_j, e_k} = -k d a_k u + f (2 B_k u - a_k u)
    xi_c = (-(k * d)[:, None, None] * a[:, None, :] * u[:, :, None]
            + f[:, None, None] * (2 * Bu.transpose(0, 2, 1) - a[:, None, :] * u[:, :, None]))
    BuBu = np.einsum("mka,mla->mkl", Bu, Bu)
    aa = a[:, :, None] * a[:, None, :]
    phi_ee = np.einsum("m,mkl->kl", k * d * d, aa) - np.einsum("m,mkl->kl", f * d, BuBu - aa)
    xi = np.zeros((n, 18))
    xf = xi_c.reshape(-1, 18)
    for q in range(18):
        xi[:, q] = np.bincount(j, xf[:, q], n) - np.bincount(i, xf[:, q], n)
    # --- sphere-wall: h = R - dist, dist = alpha(e) . (y - c) - beta(e)
    alpha1, alpha2, beta1, beta2 = _wall_strain_terms(wall_points, wall_normals, centre, shear_mode)
    wp, ww, hh, nrm = c.wp[selw], c.ww[selw], c.h[selw], c.normal[selw]
    _, fw, kw = hertz_law(law.n_pw, hh)
    r = np.asarray(positions, dtype=float)[wp] - centre
    dh_de = -(np.einsum("wak,wa->wk", alpha1[ww], r) - beta1[ww])             # (W, 6)
    d2h_de2 = -(np.einsum("waks,wa->wks", alpha2[ww], r) - beta2[ww])       # (W, 6, 6)
    d2h_dyde = -alpha1[ww]                                                 # (W, 3, 6)
    phi_e = phi_e + fw @ dh_de
    phi_ee = (phi_ee + np.einsum("w,wk,wl->kl", kw, dh_de, dh_de)
              + np.einsum("w,wkl->kl", fw, d2h_de2))
    # dh/dy = -n
    xw = (-kw[:, None, None] * nrm[:, :, None] * dh_de[:, None, :]
          + fw[:, None, None] * d2h_dyde).reshape(-1, 18)
    for q in range(18):
        xi[:, q] += np.bincount(wp, xw[:, q], n)
    return StrainDerivatives(phi_e=phi_e, xi=xi.reshape(n, 3, 6), phi_ee=0.5 * (phi_ee + phi_ee.T))


# --------------------------------------------------------------------------
# rattlers

def rattlers(c: Contacts, n: int | None = None) -> np.ndarray:
    """bool (N,): particles with fewer than 4 contacts (walls counted), removed
    iteratively with their contacts -- gma.geometry.contact_statistics's rule."""
    n = c.n if n is None else n
    rat = np.zeros(n, dtype=bool)
    act = np.ones(c.n_pp, dtype=bool)
    actw = np.ones(c.n_pw, dtype=bool)
    while True:
        counts = (np.bincount(c.i[act], minlength=n) + np.bincount(c.j[act], minlength=n)
                  + np.bincount(c.wp[actw], minlength=n))
        new = (~rat) & (counts < 4)
        if not new.any():
            return rat
        rat |= new
        act &= ~(rat[c.i] | rat[c.j])
        actw &= ~rat[c.wp]


def network_masks(c: Contacts, rat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pp, pw) bool masks of the contacts between non-rattlers (the load-bearing network)."""
    return ~(rat[c.i] | rat[c.j]), ~rat[c.wp]
