"""Hertz spheres in a periodic cell of any shape: energy, derivatives, exact tangent, relaxation.

Pure functions first (no state, no walls, no die), then ``PeriodicSystem``, a
thin wrapper with a Verlet list that gives ``gma.pma.minimize`` its callables.
Nothing here knows about the compaction driver.

Conventions (``gma.conventions``): SI, compression positive, Voigt order 11,
22, 33, 23, 13, 12, stiffness in tensor components (C44 = C2323).

Cell
    ``H`` (3, 3) m, its columns the three cell vectors (any shape, right- or
    left-handed); a point has fractional coordinates ``s = H^-1 x``.
    Positions ``x`` (N, 3) are Cartesian and need not lie inside the cell:
    every function gives the same result for ``x`` and ``wrap(x, H)``.

Minimum image
    A pair (i, j) interacts through one image, ``l = x_j - x_i + H n``
    (n integer (3,)).  That image is unique when the cut-off ``r_c`` (2 R_max
    for contacts, 2 R_max + skin for a neighbour list) is at most half the
    smallest width of the cell (distance between opposite faces, ``1 / |row
    a of H^-1|``): two images closer than r_c would be a lattice vector
    shorter than 2 r_c, and no lattice vector is shorter than the smallest
    width.  ``candidate_pairs`` raises ValueError otherwise.  Then, with the
    fractional coordinates wrapped into [0, 1), every image within r_c has n_a
    in {-1, 0, 1}, which is all the search looks at.

Energy (identical spheres, the law of ``gma.hertz``: F = n_H g^1.5, energy
0.4 n_H g^2.5; radii may differ, the constant n_H is one)::

    E = sum over pairs of hertz.energy(n_H, g),  g = R_i + R_j - |l|

Affine strain.  The cell and the particles map together,
``H' = F H``, ``x' = F x``, ``F = I - D(e)``, ``D = sum_k e_k B_k`` (compression
positive, ``e`` tensor components (e11, e22, e33, e23, e13, e12), ``B_k`` the
symmetric unit tensors; ``deform``).  Fractional coordinates and image shifts
are unchanged, so every pair vector maps as ``l' = F l``: the same
kinematics as the die's probes (``gma.geometry.deform``; a translation is
immaterial in a periodic cell).  With ``Phi(y, e)`` the energy of the
positions ``F(e) y`` in the cell ``F(e) H``, ``strain_derivatives`` gives at
e = 0, per contact of force f, stiffness k, length d, normal u
(``a_k = u . B_k u``)::

    Phi_e  = sum f d a_k                                      (J)
    Xi     = d2 Phi / dy_j de_k = -k d a_k u + f (2 B_k u - a_k u)   (N; -Xi on y_i)
    Phi_ee = sum k d^2 a_k a_l - f d ((B_k u).(B_l u) - a_k a_l)      (J)

prestress (geometric) terms included; ``Phi_e / (w V)`` is the stress, w =
(1, 1, 1, 2, 2, 2).

Which modulus ``tangent`` returns.  ``C = K / (w_k w_l V)`` with

    K = d2 E* / de de = Phi_ee - Xi^T H^+ Xi,   E*(e) = min_y Phi(y, e),

``V`` the volume of the cell at the state (the reference volume).  That is
the second derivative of the relaxed energy per reference volume with
respect to the strain ``e`` of the cell, exactly what the probes measure
(``gma.probes``: ``(E(h) - E_0) / V = sigma . g + 1/2 g^T C g``, g the
engineering Voigt vector of the increment) and what jax-md's
``athermal_moduli`` computes (its ``perturbation = I + gamma eps`` is our F
with the sign of e flipped, which the second derivative does not see).
Under a pre-stress it is neither the tangent of the Cauchy stress nor a
Green-Lagrange modulus: the Cauchy stress of the relaxed states changes as
``d sigma_k / d gamma_l = C_kl + (tr(B_l) sigma:B_k - sigma:(B_k B_l)) /
(w_k w_l)`` (``cauchy_stress_tangent``; not major-symmetric), since the volume
and the stress's reference change with the strain.  For Hertz packings the
difference is of order sigma / C ~ the contact strain (1e-3 at the paper's
pressures), small but well above the accuracy of the tangent.

Non-affine part, the way jax-md and matscipy do it: solve H z = Xi for the
relaxation of the positions under a unit strain (dy/de = -z) and subtract
Xi^T z.  H has three translational zero modes; Xi has no component along
them (every contact adds +xi to one sphere and -xi to the other).  jax-md
tethers every particle (H + 1e-10 I) and matscipy drops the three lowest
eigenvectors; here one network sphere is held fixed (its 3 rows and columns
removed), which is exact: the reduced solution also satisfies the removed
rows (H's rows and Xi both sum to zero over the particles), so it solves the
full system, and Xi^T z is blind to the translation it differs by from H^+ Xi.
Rattlers (fewer than 4 contacts, removed iteratively with their contacts,
``gma.geometry.contact_statistics``'s rule) are excluded with their contacts:
at a stable minimum their contacts carry no force.  Further zero modes of the
network (an unstable or floppy state) make the reduced H singular: a tiny
Tikhonov shift then makes the solve defined and the result is flagged.

Tangent flags: 'unjammed' (no network; C = 0), 'not_equilibrium' (the
residual force is above ``equilibrium_tol``: the formula assumes a minimum),
'hessian_not_positive_definite' (a saddle: E* is not the energy of a stable
state), 'singular' (floppy modes; shifted), 'near_singular', 'solve_residual'
(the linear solve's relative residual above ``solve_tol``).  ``converged`` is
True when none of the last five is raised.
"""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from gma import geometry, hertz
from gma.conventions import VOIGT_ORDER, affine_map
from gma.pma import compiled, linalg
from gma.pma.minimize import MinimizeResult, NewtonOptions, minimize
from gma.tensors import VOIGT_WEIGHTS

ENGINE_NAMES = ("hertz_sphere_sphere_periodic_minimum_image",)

# The symmetric unit tensors B_k of the Voigt strain components (B_23 has ones at (2,3), (3,2)).
BASIS = np.zeros((6, 3, 3))
for _k, (_a, _b) in enumerate(VOIGT_ORDER):
    BASIS[_k, _a, _b] = BASIS[_k, _b, _a] = 1.0
_W2 = np.outer(VOIGT_WEIGHTS, VOIGT_WEIGHTS)
# Relative Tikhonov shift of a singular network Hessian in the tangent (flagged 'singular').
TANGENT_SHIFT = 1e-10
# Defaults of the tangent's checks: residual force (geometry.residual) and relative solve residual.
EQUILIBRIUM_TOL = 1e-6
SOLVE_TOL = 1e-8
# Default Verlet skin, a fraction of the largest radius (reduced in a cell too small for it).
SKIN = 0.4


# --------------------------------------------------------------------------
# the cell

def cell_volume(H) -> float:
    """Volume (m^3) of the cell whose columns are the cell vectors."""
    return float(abs(np.linalg.det(np.asarray(H, dtype=float))))


def cell_widths(H) -> np.ndarray:
    """(3,) m: distance between the two faces spanned by the other two cell vectors."""
    return 1.0 / np.linalg.norm(np.linalg.inv(np.asarray(H, dtype=float)), axis=1)


def to_fractional(x, H) -> np.ndarray:
    """Fractional coordinates s (N, 3) of Cartesian positions x: x = H s."""
    return np.asarray(x, dtype=float) @ np.linalg.inv(np.asarray(H, dtype=float)).T


def to_cartesian(s, H) -> np.ndarray:
    """Cartesian positions (N, 3) of fractional coordinates s."""
    return np.asarray(s, dtype=float) @ np.asarray(H, dtype=float).T


def wrap(x, H) -> np.ndarray:
    """Positions mapped into the cell (fractional coordinates in [0, 1))."""
    s = to_fractional(x, H)
    return to_cartesian(s - np.floor(s), H)


def deform(H, x, strain_increment):
    """(H', x') after a compression-positive tensor strain increment (3, 3):
    ``F = I - de``, ``H' = F H``, ``x' = F x`` (fractional coordinates kept)."""
    F = affine_map(strain_increment)
    return F @ np.asarray(H, dtype=float), np.asarray(x, dtype=float) @ F.T


def to_voigt(K, volume: float) -> np.ndarray:
    """(6, 6) Pa: C_kl = K_kl / (w_k w_l V) for K = d2E/de_k de_l (J), e tensor components."""
    return np.asarray(K, dtype=float) / _W2 / float(volume)


# --------------------------------------------------------------------------
# neighbour search (minimum image)

@dataclass
class Pairs:
    """Candidate pairs i < j with their image shift n (M, 3) int: l = x_j - x_i + H n."""

    i: np.ndarray
    j: np.ndarray
    n: np.ndarray

    def __len__(self) -> int:
        return len(self.i)


def _check_cutoff(H, cutoff: float) -> None:
    w = float(np.min(cell_widths(H)))
    if not cutoff <= 0.5 * w:
        raise ValueError(f"periodic cell too small for minimum image: cut-off {cutoff:.6g} m "
                         f"exceeds half the smallest cell width {w:.6g} m (use a larger cell "
                         f"or a smaller skin)")


def candidate_pairs(x, H, radii, skin: float = 0.0) -> Pairs:
    """Every pair (i < j, image n) with |x_j - x_i + H n| < R_i + R_j + skin (unique image),
    sorted by (i, j).

    Shifts refer to the positions as given (not wrapped), so a list stays valid while
    the particles move continuously.  Raises ValueError if 2 R_max + skin is above half
    the smallest cell width (module docstring).  A compiled cell list
    (gma.pma.compiled.binned_pairs) where numba is installed, else :func:`tree_pairs`.
    """
    if not compiled.AVAILABLE:
        return tree_pairs(x, H, radii, skin)
    x = np.asarray(x, dtype=float)
    H = np.asarray(H, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if len(x) == 0:
        return Pairs(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3), np.int64))
    rc = 2.0 * float(np.max(radii)) + float(skin)
    _check_cutoff(H, rc)
    s = to_fractional(x, H)
    w = np.floor(s)
    i, j, n = compiled.binned_pairs(s - w, w, H, cell_widths(H), radii, skin, rc, wrap=True)
    return Pairs(i, j, n)


def tree_pairs(x, H, radii, skin: float = 0.0) -> Pairs:
    """:func:`candidate_pairs` by k-d trees over the 27 images (scipy's cKDTree): the
    reference the cell list is tested against, and the list without numba."""
    x = np.asarray(x, dtype=float)
    H = np.asarray(H, dtype=float)
    radii = np.asarray(radii, dtype=float)
    n_p = len(x)
    empty = Pairs(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3), np.int64))
    if n_p == 0:
        return empty
    rmax = float(np.max(radii))
    rc = 2.0 * rmax + float(skin)
    _check_cutoff(H, rc)
    s = to_fractional(x, H)
    w = np.floor(s)
    sw = s - w
    xw = to_cartesian(sw, H)
    tree = cKDTree(xw)
    reach = rc / cell_widths(H)            # fractional reach along each axis (<= 1/2)
    out_i, out_j, out_n = [], [], []
    p0 = np.asarray(tree.query_pairs(rc, output_type="ndarray"), dtype=np.int64).reshape(-1, 2)
    out_i.append(p0[:, 0])
    out_j.append(p0[:, 1])
    out_n.append(np.zeros((len(p0), 3), dtype=np.int64))
    for n in np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64):
        if not n.any():
            continue
        # ghosts at shift n: only the particles within reach of the faces they cross
        keep = np.ones(n_p, dtype=bool)
        for a in range(3):
            if n[a] == 1:
                keep &= sw[:, a] < reach[a]
            elif n[a] == -1:
                keep &= sw[:, a] > 1.0 - reach[a]
        idx = np.flatnonzero(keep)
        if len(idx) == 0:
            continue
        ghost = cKDTree(xw[idx] + H @ n)
        sdm = tree.sparse_distance_matrix(ghost, rc, output_type="ndarray")
        if len(sdm) == 0:
            continue
        ii = sdm["i"].astype(np.int64)
        jj = idx[sdm["j"].astype(np.int64)]
        m = ii < jj                        # (j, i, -n) is the same image pair
        out_i.append(ii[m])
        out_j.append(jj[m])
        out_n.append(np.broadcast_to(n, (int(m.sum()), 3)).astype(np.int64))
    i = np.concatenate(out_i)
    j = np.concatenate(out_j)
    nn = np.concatenate(out_n)
    # shifts relative to the unwrapped positions: x_w = x - H w
    nn = nn + (w[i] - w[j]).astype(np.int64)
    if len(i) and float(np.min(radii)) != rmax:
        d = np.linalg.norm(x[j] - x[i] + nn @ H.T, axis=1)
        k = d < radii[i] + radii[j] + skin
        i, j, nn = i[k], j[k], nn[k]
    order = np.lexsort((nn[:, 2], nn[:, 1], nn[:, 0], j, i))   # reproducible sums
    return Pairs(i[order], j[order], nn[order])


# --------------------------------------------------------------------------
# contacts

@dataclass
class Contacts:
    """Contacts with positive overlap (M rows): i < j, image n (M, 3), l = x_j - x_i + H n
    (M, 3) m, d = |l| m, u = l / d, g = overlap m; ``n_particles`` N."""

    n_particles: int
    i: np.ndarray
    j: np.ndarray
    n: np.ndarray
    l: np.ndarray
    d: np.ndarray
    u: np.ndarray
    g: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    def select(self, mask) -> "Contacts":
        m = np.asarray(mask, dtype=bool)
        return Contacts(self.n_particles, self.i[m], self.j[m], self.n[m], self.l[m],
                        self.d[m], self.u[m], self.g[m])


def find_contacts(x, H, radii, pairs: Pairs | None = None) -> Contacts:
    """Contacts with positive overlap among ``pairs`` (default: all, found with skin 0)."""
    x = np.asarray(x, dtype=float)
    H = np.asarray(H, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if pairs is None:
        pairs = candidate_pairs(x, H, radii, 0.0)
    l = x[pairs.j] - x[pairs.i] + pairs.n @ H.T
    d = np.sqrt(np.einsum("ij,ij->i", l, l))
    g = radii[pairs.i] + radii[pairs.j] - d
    k = g > 0
    return Contacts(len(x), pairs.i[k], pairs.j[k], pairs.n[k], l[k], d[k],
                    l[k] / d[k, None], g[k])


def energy(c: Contacts, n_h: float) -> float:
    """Elastic energy (J)."""
    return float(np.sum(hertz.energy(n_h, c.g)))


def contact_forces(c: Contacts, n_h: float) -> np.ndarray:
    """(M,) N, repulsive normal force magnitudes."""
    return hertz.force(n_h, c.g)


def _scatter(c: Contacts, v: np.ndarray) -> np.ndarray:
    """(N, ...) sum over contacts of +v on j and -v on i; v (M, ...)."""
    n = c.n_particles
    flat = v.reshape(len(v), int(np.prod(v.shape[1:])))
    out = np.empty((n, flat.shape[1]))
    for q in range(flat.shape[1]):
        out[:, q] = np.bincount(c.j, flat[:, q], n) - np.bincount(c.i, flat[:, q], n)
    return out.reshape((n,) + v.shape[1:])


def gradient(c: Contacts, n_h: float) -> np.ndarray:
    """dE/dx (N, 3), N: minus the net contact force on each sphere."""
    # dE/dx_j = -f u (the force on j is +f u, away from i)
    return -_scatter(c, contact_forces(c, n_h)[:, None] * c.u)


def energy_gradient(x, H, radii, n_h: float, pairs: Pairs | None = None):
    """(E J, dE/dx (N, 3) N) of positions x in cell H."""
    c = find_contacts(x, H, radii, pairs)
    return energy(c, n_h), gradient(c, n_h)


def stress(c: Contacts, n_h: float, volume: float) -> np.ndarray:
    """Virial stress (3, 3) Pa, compression positive: (1 / V) sum f l (x) l / d."""
    return geometry.virial_stress(contact_forces(c, n_h), c.d, c.u, volume)


def stress_voigt(sigma) -> np.ndarray:
    """(6,) Voigt tensor components of a (3, 3) stress."""
    s = np.asarray(sigma, dtype=float)
    return np.array([s[a, b] for a, b in VOIGT_ORDER])


# --------------------------------------------------------------------------
# Hessian

def pair_blocks(c: Contacts, n_h: float, geometric: bool = True) -> np.ndarray:
    """(M, 3, 3) d2E/dx_j dx_j of each contact: k u u^T - (f / d) (I - u u^T).

    ``geometric=False`` drops the (negative) prestress term: k u u^T, positive
    semi-definite.
    """
    k = hertz.stiffness(n_h, c.g)
    uu = c.u[:, :, None] * c.u[:, None, :]
    if not geometric:
        return k[:, None, None] * uu
    t = (contact_forces(c, n_h) / c.d)[:, None, None]
    return (k[:, None, None] + t) * uu - t * np.eye(3)


def hessian(c: Contacts, n_h: float, free=None, geometric: bool = True) -> sp.csc_matrix:
    """Sparse Hessian d2E/dx2 (3F, 3F) N/m over the ``free`` spheres (bool (N,), all by
    default), dof 3 a + b of the a-th free sphere.  A contact with one end not free adds
    its block to the free end's diagonal (the other end held fixed).  Over all spheres it
    is singular: the three translations are zero modes."""
    n = c.n_particles
    free = np.ones(n, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    nf = int(free.sum())
    local = np.full(n, -1, dtype=np.int64)
    local[free] = np.arange(nf)
    K = pair_blocks(c, n_h, geometric).reshape(-1, 9)
    diag = np.zeros((n, 9))
    for q in range(9):
        diag[:, q] = np.bincount(c.i, K[:, q], n) + np.bincount(c.j, K[:, q], n)
    li, lj = local[c.i], local[c.j]
    both = (li >= 0) & (lj >= 0)
    li, lj, Kb = li[both], lj[both], -K[both]
    ra = np.repeat(np.arange(3), 3)
    ca = np.tile(np.arange(3), 3)
    own = 3 * np.arange(nf)
    rows = np.concatenate([own[:, None] + ra, (3 * li)[:, None] + ra,
                           (3 * lj)[:, None] + ra]).ravel()
    cols = np.concatenate([own[:, None] + ca, (3 * lj)[:, None] + ca,
                           (3 * li)[:, None] + ca]).ravel()
    data = np.concatenate([diag[free], Kb, Kb]).ravel()
    return sp.csc_matrix((data, (rows, cols)), shape=(3 * nf, 3 * nf))


# --------------------------------------------------------------------------
# strain derivatives

@dataclass
class StrainDerivatives:
    """Phi_e (6,) J, Xi (N, 3, 6) N and Phi_ee (6, 6) J at e = 0 (module docstring)."""

    phi_e: np.ndarray
    xi: np.ndarray
    phi_ee: np.ndarray


def strain_derivatives(c: Contacts, n_h: float) -> StrainDerivatives:
    """Derivatives of Phi(y, e) = E(F(e) y, F(e) H) at e = 0 over the contacts ``c``."""
    f = contact_forces(c, n_h)
    k = hertz.stiffness(n_h, c.g)
    u, d = c.u, c.d
    Bu = np.einsum("kab,mb->mka", BASIS, u)          # (M, 6, 3): B_k u
    a = np.einsum("mka,ma->mk", Bu, u)               # (M, 6): u . B_k u
    phi_e = (f * d) @ a
    xi_c = (-(k * d)[:, None, None] * u[:, :, None] * a[:, None, :]
            + f[:, None, None] * (2.0 * Bu.transpose(0, 2, 1) - u[:, :, None] * a[:, None, :]))
    BuBu = np.einsum("mka,mla->mkl", Bu, Bu)
    aa = a[:, :, None] * a[:, None, :]
    phi_ee = np.einsum("m,mkl->kl", k * d * d, aa) - np.einsum("m,mkl->kl", f * d, BuBu - aa)
    return StrainDerivatives(phi_e, _scatter(c, xi_c), 0.5 * (phi_ee + phi_ee.T))


def strain_gradient(c: Contacts, n_h: float, F) -> np.ndarray:
    """dE/de_k (6,) J at the deformation F = I - D(e) of a reference cell, with positions
    held: the first derivative of the relaxed energy E*(e) at a relaxed state (envelope
    theorem).  Pair vectors l = F l_ref, so dl/de_k = -B_k F^-1 l."""
    f = contact_forces(c, n_h)
    ly = np.linalg.solve(np.asarray(F, dtype=float), c.l.T).T       # F^-1 l
    return np.einsum("m,ma,kab,mb->k", f, c.u, BASIS, ly)


def cauchy_stress_tangent(C, sigma) -> np.ndarray:
    """(6, 6) Pa: d sigma_k / d gamma_l of the Cauchy stress of the relaxed states (Voigt
    tensor components over engineering strain, compression positive) from the tangent C of
    ``tangent`` and the stress sigma (3, 3) Pa at the state:
    C_kl + (tr(B_l) sigma:B_k - sigma:(B_k B_l)) / (w_k w_l).  Not major-symmetric under a
    pre-stress (module docstring)."""
    s = np.asarray(sigma, dtype=float)
    sB = np.einsum("ab,kab->k", s, BASIS)
    trB = np.einsum("kaa->k", BASIS)
    sBB = np.einsum("ab,kbc,lca->kl", s, BASIS, BASIS)
    return np.asarray(C, dtype=float) + (np.outer(sB, trB) - sBB) / _W2


# --------------------------------------------------------------------------
# rattlers and the exact tangent

def rattlers(c: Contacts) -> np.ndarray:
    """bool (N,): spheres with fewer than 4 contacts, removed iteratively with their
    contacts (gma.geometry.contact_statistics's rule, no walls here)."""
    n = c.n_particles
    rat = np.zeros(n, dtype=bool)
    act = np.ones(len(c), dtype=bool)
    while True:
        counts = np.bincount(c.i[act], minlength=n) + np.bincount(c.j[act], minlength=n)
        new = (~rat) & (counts < 4)
        if not new.any():
            return rat
        rat |= new
        act &= ~(rat[c.i] | rat[c.j])


@dataclass
class Tangent:
    """The exact tangent of a periodic packing (module docstring).

    C (6, 6) Pa = affine - nonaffine, affine = Phi_ee / (w w V), nonaffine =
    Xi^T H^+ Xi / (w w V) (subtracted), over the network (rattlers excluded); sigma
    (3, 3) Pa the virial stress; volume V m^3; converged and flags as in the module
    docstring; equilibrium_residual (geometry.residual of the state), solve_residual
    (relative, of the linear solve), asymmetry (relative, of Xi^T H^-1 Xi before it is
    symmetrised); response dy/de (N, 3, 6) m, the non-affine relaxation per unit strain
    (zero for rattlers and the held sphere ``pinned``).  ``hessian`` is C (the walled
    System's Tangent name).
    """

    C: np.ndarray
    affine: np.ndarray
    nonaffine: np.ndarray
    sigma: np.ndarray
    volume: float
    n_network: int
    n_rattlers: int
    n_contacts: int
    converged: bool
    flags: list = field(default_factory=list)
    equilibrium_residual: float = 0.0
    solve_residual: float = 0.0
    asymmetry: float = 0.0
    pinned: int = -1
    seconds: float = 0.0
    response: np.ndarray | None = None

    @property
    def hessian(self) -> np.ndarray:
        return self.C


_FAILURES = ("not_equilibrium", "hessian_not_positive_definite", "singular", "near_singular",
             "solve_residual")


def tangent(x, H, radii, n_h: float, pairs: Pairs | None = None,
            equilibrium_tol: float = EQUILIBRIUM_TOL, solve_tol: float = SOLVE_TOL,
            ordering: str = "amd") -> Tangent:
    """The exact tangent C (6, 6) Pa of the packing x (N, 3) in the cell H at an energy
    minimum: the second derivative of the relaxed energy per volume of the cell with
    respect to the cell's strain (module docstring).  ``ordering`` of the Hessian's
    factorisation (gma.pma.linalg.ORDERINGS)."""
    t0 = time.perf_counter()
    x = np.asarray(x, dtype=float)
    H = np.asarray(H, dtype=float)
    radii = np.asarray(radii, dtype=float)
    V = cell_volume(H)
    c = find_contacts(x, H, radii, pairs)
    f_all = contact_forces(c, n_h)
    radius = float(np.max(radii)) if len(radii) else 0.0
    eq = geometry.residual(gradient(c, n_h), n_h, radius, f_all)
    sigma = stress(c, n_h, V)
    flags = []
    if eq > equilibrium_tol:
        flags.append("not_equilibrium")
    rat = rattlers(c)
    net = ~rat
    z6 = np.zeros((6, 6))
    if not net.any():
        flags.insert(0, "unjammed")
        return Tangent(z6, z6.copy(), z6.copy(), sigma, V, 0, int(rat.sum()), len(c),
                       not any(f in flags for f in _FAILURES), flags, eq,
                       seconds=time.perf_counter() - t0, response=np.zeros((len(x), 3, 6)))
    cn = c.select(~(rat[c.i] | rat[c.j]))
    sd = strain_derivatives(cn, n_h)
    counts = np.bincount(cn.i, minlength=len(x)) + np.bincount(cn.j, minlength=len(x))
    pinned = int(np.argmax(np.where(net, counts, -1)))
    free = net.copy()
    free[pinned] = False
    Hr = hessian(cn, n_h, free=free)
    Xi = sd.xi[free].reshape(-1, 6)
    order = linalg.elimination_order(ordering, Hr, wrapped(x, H)[free])
    fac = linalg.factor_symmetric(Hr, need_indefinite=True, order=order)
    if fac is None:
        flags.append("singular")
        scale = float(np.mean(np.abs(Hr.diagonal()))) or 1.0
        Hs = Hr + TANGENT_SHIFT * scale * sp.eye(Hr.shape[0], format="csc")
        fac = linalg.factor_symmetric(Hs, need_indefinite=True, order=order)
    if fac.negative != 0:
        flags.append("hessian_not_positive_definite")
    if fac.min_pivot_ratio < 1e-12 and "singular" not in flags:
        flags.append("near_singular")
    Z = fac.solve(Xi) if Xi.shape[0] else np.zeros((0, 6))
    nx = float(np.linalg.norm(Xi))
    res = float(np.linalg.norm(Hr @ Z - Xi) / nx) if nx > 0 else 0.0
    if res > solve_tol:
        flags.append("solve_residual")
    Kna = Xi.T @ Z
    asym = float(np.linalg.norm(Kna - Kna.T) / (np.linalg.norm(Kna) or 1.0))
    Kna = 0.5 * (Kna + Kna.T)
    response = np.zeros((len(x), 3, 6))
    response[free] = -Z.reshape(-1, 3, 6)
    aff, nonaff = to_voigt(sd.phi_ee, V), to_voigt(Kna, V)
    return Tangent(aff - nonaff, aff, nonaff, sigma, V, int(net.sum()), int(rat.sum()), len(c),
                   not any(f in flags for f in _FAILURES), flags, eq, res, asym, pinned,
                   time.perf_counter() - t0, response)


# --------------------------------------------------------------------------
# compiled energy and gradient (the minimiser's hot path)

def _energy_gradient_loop(x, radii, i0, j0, shift, n_h, k_h):
    """The Hertz energy, and the gradient, force sum and contact count of the Hertz law, or
    where k_h > 0 of the harmonic surrogate 0.5 k_h g^2 (gma.pma.surrogate), whose energy is
    the fifth value (0 for Hertz).  Two passes, as gma.pma.compiled's kernel (the first is
    compiled._touching_pairs)."""
    harmonic = k_h > 0.0
    n = x.shape[0]
    touching, separation, found = compiled._touching_pairs(x, radii, i0, j0, shift, True)
    grad = np.zeros((n, 3))
    e = 0.0
    e_h = 0.0
    f_sum = 0.0
    for t in range(found):
        k = touching[t]
        i = i0[k]
        j = j0[k]
        lx = separation[t, 0]
        ly = separation[t, 1]
        lz = separation[t, 2]
        d = np.sqrt(separation[t, 3])
        g = radii[i] + radii[j] - d
        e += _law_energy(n_h, g)
        if harmonic:
            e_h += k_h * g * g
            f = k_h * g
        else:
            f = _law_force(n_h, g)
        f_sum += f
        f = f / d
        grad[i, 0] += f * lx
        grad[i, 1] += f * ly
        grad[i, 2] += f * lz
        grad[j, 0] -= f * lx
        grad[j, 1] -= f * ly
        grad[j, 2] -= f * lz
    return e, grad, f_sum, found, 0.5 * e_h


def wrapped(x, H) -> np.ndarray:
    """Positions x (N, 3) mapped into the cell H (fractional coordinates in [0, 1)), as
    Cartesian positions: what a geometric ordering of the cell's Hessian bisects."""
    x = np.asarray(x, dtype=float).reshape(-1, 3)
    s = x @ np.linalg.inv(np.asarray(H, dtype=float)).T
    return (s - np.floor(s)) @ np.asarray(H, dtype=float).T


def _kernel(x, args):
    """The Hertz energy and gradient in gma.pma.compiled_lbfgs's kernel form: args = (radii,
    i0, j0, shift, n_h)."""
    radii, i0, j0, shift, n_h = args
    e, grad, f_sum, count, _ = _loop(x, radii, i0, j0, shift, n_h, 0.0)
    return e, grad, f_sum, count


try:   # numba is a pinned dependency; the law is gma.hertz's, compiled, not restated
    import numba as _numba
    _law_energy = _numba.njit(hertz.energy)
    _law_force = _numba.njit(hertz.force)
    _loop = _numba.njit(nogil=True)(_energy_gradient_loop)
    _kernel = _numba.njit(nogil=True)(_kernel)
    COMPILED = True
except ImportError:  # pragma: no cover
    COMPILED = False


def energy_gradient_compiled(x, radii, pairs: Pairs, shift, n_h: float):
    """(E J, dE/dx (N, 3) N, sum of the contact forces N, contacts) over candidate ``pairs``
    with Cartesian image shifts ``shift`` = pairs.n @ H.T (M, 3): the same numbers as
    energy_gradient, in one compiled pass (numba)."""
    return _compiled_pass(x, radii, pairs, shift, n_h, 0.0)[:4]


def harmonic_energy_gradient_compiled(x, radii, pairs: Pairs, shift, n_h: float, k_h: float):
    """(E_h J, E_Hertz J, dE_h/dx (N, 3) N, sum of the harmonic contact forces N, contacts) of
    the harmonic surrogate 0.5 k_h g^2 (k_h > 0 N/m) over the same contacts, and the Hertz
    energy of the same positions (gma.pma.surrogate)."""
    if not k_h > 0:
        raise ValueError(f"harmonic_energy_gradient_compiled: k_h = {k_h!r} must be positive")
    e, grad, f_sum, count, e_h = _compiled_pass(x, radii, pairs, shift, n_h, k_h)
    return e_h, e, grad, f_sum, count


def _compiled_pass(x, radii, pairs: Pairs, shift, n_h: float, k_h: float):
    if not COMPILED:
        raise RuntimeError("energy_gradient_compiled needs numba (a pinned dependency)")
    return _loop(np.ascontiguousarray(x, dtype=np.float64),
                 np.ascontiguousarray(radii, dtype=np.float64),
                 np.ascontiguousarray(pairs.i, dtype=np.int64),
                 np.ascontiguousarray(pairs.j, dtype=np.int64),
                 np.ascontiguousarray(shift, dtype=np.float64), float(n_h), float(k_h))


# --------------------------------------------------------------------------
# a packing in a periodic cell, for the minimiser

class PeriodicSystem:
    """Spheres of radii (N,) m in the periodic cell H (3, 3) m with the Hertz constant
    n_h (N / m^1.5), a Verlet list of candidate pairs (rebuilt when a sphere has moved
    more than skin / 2 since the last build, or when the cell changes) and the callables
    ``gma.pma.minimize`` takes (flat position vectors).

    ``skin`` defaults to SKIN R_max, reduced to fit a small cell (half the smallest width
    minus 2 R_max).  ``backend``: 'compiled' (energy_gradient_compiled, the default where
    numba is installed; ten times the numpy pass per evaluation) or 'numpy' for ``fun``; the
    Hessian, the tangent and the measurements always use the numpy functions above.

    In the Newton steps one network sphere is held (the three translations are zero modes
    of the Hessian; the energy does not depend on them) and rattlers are 'weak' dofs
    (gma.pma.minimize); the L-BFGS phases move every sphere.
    """

    BACKENDS = ("compiled", "numpy")

    def __init__(self, radii, n_h: float, H, skin: float | None = None,
                 backend: str | None = None, ordering: str = "amd"):
        backend = backend or ("compiled" if COMPILED else "numpy")
        if backend not in self.BACKENDS or (backend == "compiled" and not COMPILED):
            raise ValueError(f"PeriodicSystem: backend {backend!r} is not available; use one of "
                             f"{[b for b in self.BACKENDS if b != 'compiled' or COMPILED]}")
        if ordering not in linalg.ORDERINGS:
            raise ValueError(f"PeriodicSystem: ordering {ordering!r} is not one of "
                             f"{list(linalg.ORDERINGS)}")
        self.backend = backend
        self.ordering = ordering
        self.radii = np.asarray(radii, dtype=float)
        self.n = len(self.radii)
        self.n_h = float(n_h)
        self.radius = float(np.max(self.radii)) if self.n else 0.0
        self._skin = skin
        self.evaluations = 0
        self.builds = 0
        self.set_cell(H)

    # --- cell and neighbour list ---

    @property
    def volume(self) -> float:
        return cell_volume(self.H)

    def set_cell(self, H) -> None:
        self.H = np.array(H, dtype=float)
        room = 0.5 * float(np.min(cell_widths(self.H))) - 2.0 * self.radius
        if room <= 0:
            raise ValueError(f"periodic cell too small: half its smallest width is below "
                             f"2 R = {2 * self.radius:.6g} m")
        want = SKIN * self.radius if self._skin is None else float(self._skin)
        self.skin = min(want, 0.99 * room) if self._skin is None else want
        self._ref = None
        self._cache_x = None

    def deform(self, x, strain_increment):
        """Apply a compression-positive strain increment (3, 3) to the cell (in place) and
        to the positions x (returned, (N, 3))."""
        H, x2 = deform(self.H, np.asarray(x, dtype=float).reshape(self.n, 3), strain_increment)
        self.set_cell(H)
        return x2

    def pairs(self, x) -> Pairs:
        x = np.asarray(x, dtype=float).reshape(self.n, 3)
        if self._ref is not None:
            if self.backend == "compiled":
                # the same test, stopped at the first sphere beyond (gma.pma.compiled)
                if not compiled.moved_beyond(x, self._ref, 0.5 * self.skin):
                    return self._pairs
            else:
                m = x - self._ref
                if float(np.max(np.einsum("ij,ij->i", m, m), initial=0.0)) \
                        <= (0.5 * self.skin) ** 2:
                    return self._pairs
        self._pairs = candidate_pairs(x, self.H, self.radii, self.skin)
        self._shift = self._pairs.n @ self.H.T
        self._ref = x.copy()
        self.builds += 1
        return self._pairs

    def contacts(self, x) -> Contacts:
        x = np.asarray(x, dtype=float).reshape(self.n, 3)
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache_c
        c = find_contacts(x, self.H, self.radii, self.pairs(x))
        self._cache_x, self._cache_c, self._cache_rat = x.copy(), c, None
        return c

    def rattlers(self, x) -> np.ndarray:
        c = self.contacts(x)
        if self._cache_rat is None:
            self._cache_rat = rattlers(c)
        return self._cache_rat

    # --- the minimiser's callables ---

    def fun(self, xf):
        """(E J, dE/dx flat N) -- the hot path: one pass over the candidate pairs."""
        self.evaluations += 1
        x = np.asarray(xf, dtype=float).reshape(self.n, 3)
        p = self.pairs(x)
        if self.backend == "compiled":
            e, grad, f_sum, count = energy_gradient_compiled(x, self.radii, p, self._shift,
                                                             self.n_h)
            self._fast = (x.copy(), f_sum / count if count else None)
            return e, grad.ravel()
        l = x[p.j] - x[p.i] + self._shift
        d = np.sqrt(np.einsum("ij,ij->i", l, l))
        g = self.radii[p.i] + self.radii[p.j] - d
        k = np.flatnonzero(g > 0)
        gk, dk = g[k], d[k]
        fl = (hertz.force(self.n_h, gk) / dk)[:, None] * l[k]
        grad = np.empty((self.n, 3))
        ik, jk = p.i[k], p.j[k]
        for a in range(3):
            grad[:, a] = np.bincount(ik, fl[:, a], self.n) - np.bincount(jk, fl[:, a], self.n)
        self._fast = (x.copy(), float(np.mean(hertz.force(self.n_h, gk))) if len(k) else None)
        return float(np.sum(hertz.energy(self.n_h, gk))), grad.ravel()

    def compiled_energy(self):
        """fun in gma.pma.compiled_lbfgs's form (its L-BFGS bursts then run compiled), or None
        where this system's fun is not the compiled Hertz one."""
        if self.backend != "compiled" or type(self).fun is not PeriodicSystem.fun:
            return None
        from gma.pma.compiled_lbfgs import CompiledEnergy

        def args():
            c = np.ascontiguousarray
            return (c(self.radii, dtype=np.float64), c(self._pairs.i, dtype=np.int64),
                    c(self._pairs.j, dtype=np.int64), c(self._shift, dtype=np.float64),
                    float(self.n_h))

        def finish(x_last, f_sum, count, evaluations):
            self._fast = (x_last, f_sum / count if count else None)
            self.evaluations += evaluations

        return CompiledEnergy(_kernel, args, lambda: self._ref, (0.5 * self.skin) ** 2,
                              self.pairs, geometry.force_scale(self.n_h, self.radius), finish)

    def hess(self, xf, dofs):
        free = np.asarray(dofs).reshape(self.n, 3).all(axis=1)
        return hessian(self.contacts(xf), self.n_h, free=free)

    def hess_psd(self, xf, dofs):
        """The Gauss-Newton Hessian (no prestress terms), where the Hessian is indefinite."""
        free = np.asarray(dofs).reshape(self.n, 3).all(axis=1)
        return hessian(self.contacts(xf), self.n_h, free=free, geometric=False)

    def split(self, xf):
        """(newton, weak) dof masks: network spheres but one (held), and rattlers in contact."""
        c = self.contacts(xf)
        rat = self.rattlers(xf)
        engaged = np.zeros(self.n, dtype=bool)
        engaged[c.i] = engaged[c.j] = True
        newton = engaged & ~rat
        if newton.any():
            newton[int(np.argmax(newton))] = False
        return np.repeat(newton, 3), np.repeat(engaged & rat, 3)

    def residual(self, xf, g) -> float:
        x = np.asarray(xf, dtype=float).reshape(self.n, 3)
        fast = getattr(self, "_fast", None)
        if fast is not None and np.array_equal(x, fast[0]):
            mean = fast[1]
            return geometry.residual(g, self.n_h, self.radius,
                                     None if mean is None else np.array([mean]))
        return geometry.residual(g, self.n_h, self.radius,
                                 contact_forces(self.contacts(x), self.n_h))

    def relax(self, x0, tol: float, options: NewtonOptions = NewtonOptions(),
              factor=None) -> MinimizeResult:
        """Minimise the energy at fixed cell from x0 (N, 3) (gma.pma.minimize; x flat).  The
        blocks are the spheres' three dofs (whatever options.block says), a Newton step moves a
        sphere a quarter radius at most, and the L-BFGS steps scale with the radius."""
        points = ((lambda xf: wrapped(xf, self.H)) if self.ordering == "nested-dissection"
                  else None)
        return minimize(self.fun, self.hess, np.asarray(x0, dtype=float).ravel(), self.residual,
                        tol, replace(options, block=3), split=self.split,
                        hess_psd=self.hess_psd, factor=factor, x_scale=self.radius,
                        max_step=0.25 * self.radius, ordering_points=points)

    # --- the tangent and measurements ---

    def tangent(self, x, **kw) -> Tangent:
        x = np.asarray(x, dtype=float).reshape(self.n, 3)
        kw.setdefault("ordering", self.ordering)
        return tangent(x, self.H, self.radii, self.n_h, self.pairs(x), **kw)

    def measure(self, x) -> dict:
        """Energy (J), stress (3, 3) Pa, residual, contact records (gma.record's keys;
        no walls: is_wall all False, branch = the minimum-image pair vector) of x."""
        x = np.asarray(x, dtype=float).reshape(self.n, 3)
        c = self.contacts(x)
        f = contact_forces(c, self.n_h)
        return {
            "energy": energy(c, self.n_h),
            "sigma": stress(c, self.n_h, self.volume),
            "volume": self.volume,
            "residual": geometry.residual(gradient(c, self.n_h), self.n_h, self.radius, f),
            "max_overlap": float(np.max(c.g, initial=0.0)),
            "n_contacts": len(c),
            "contacts": {
                "id1": c.i.astype(np.int64), "id2": c.j.astype(np.int64),
                "branch": c.l.copy(), "normal": c.u.copy(), "overlap": c.g.copy(),
                "kn": hertz.stiffness(self.n_h, c.g), "fn": f,
                "is_wall": np.zeros(len(c), dtype=bool),
            },
        }
