r"""GMA with static constraint: compliance and stiffness (paper Sec. 2).

Integral form (paper Eqs. Eq-Nij, Eq-Sijkl), with L = l^2 rho_c::

    N_ij   = L int n_i n_j xi'(n) dOmega
    S_ijkl = L N^-1_jp N^-1_lq int s_ik n_p n_q xi(n) dOmega,
    s      = s_n n (x) n + s_s (I - n (x) n)        (s_t = s_s),

with s_n = 1/k_n, s_s = 1/k_s.  Writing N = L Nhat, S depends on L and k only
through Kn = L k_n and Ks = L k_s (Pa), the model's parameters::

    S = s_s G + (s_n - s_s) H,   s_n = 1/Kn, s_s = 1/Ks (1/Pa)
    G_ijkl = Nhat^-1_jp Nhat^-1_lq delta_ik int n_p n_q xi,
    H_ijkl = Nhat^-1_jp Nhat^-1_lq int n_i n_k n_p n_q xi.

Symmetrisation ("by symmetrizing its components")
    The raw S_ijkl has the major symmetry (ij)<->(kl) (N and s are
    symmetric) but not the minor ones: the static constraint returns a
    strain eps_ij = S_ijkl sigma_kl that need not be symmetric in i, j.  We
    take the minor-symmetric part 1/4 (S_ijkl + S_jikl + S_ijlk + S_jilk),
    i.e. the symmetric part of the strain, then go to Voigt with the factors
    2 and 4 of engineering shear (:func:`gma.tensors.compliance_to_voigt`).
    This is the only part of S that enters the energy sigma:S:sigma.

TI closed form (``method="closed"``)
    Derived from the integral form (sympy, outside the repository; checked
    here against quadrature in tests/test_model.py).  With a = a20,
    b = a40, c = a'20 and Kn, Ks::

      S11 = 15/(7 (c-5)^2) [ (21 - 6a + b)/Kn + (14 - a - b)/Ks ]
      S33 = 5/(7 (2c+5)^2) [ (63 + 36a + 8b)/Kn + (42 + 6a - 8b)/Ks ]
      S44 = 5/(7 (c-5)^2 (2c+5)^2) [ (c+10)^2 (21 + 3a - 4b)/Kn
            + (126 (25 + 5c + 4c^2) + 45 a (5 - 20c - c^2) + 4b (c+10)^2)/Ks ]
      S12 = 5/(7 (c-5)^2) (21 - 6a + b) (1/Kn - 1/Ks)
      S13 = -5/(7 (c-5)(2c+5)) (21 + 3a - 4b) (1/Kn - 1/Ks)
      S66 = 2 (S11 - S12),  S22 = S11, S23 = S13, S55 = S44.

    The paper's printed Eq. (Eq-Sij-Trans) agrees except in S44: its 1/Ks
    term prints ``45 (5 - 20c - c^2)`` where the integral gives
    ``45 a20 (5 - 20c - c^2)`` (:func:`compliance_paper_printed` keeps the
    printed version; docs/notes_model.md gives the numbers).

Stable stiffness
    C = inv(S) loses accuracy by cancellation when Ks << Kn: S = s_n A + s_s B
    with A = H positive definite and B = G - H positive semi-definite with
    the exact null vector v = Voigt(Nhat) (a stress proportional to the
    fabric tensor makes every contact force normal, so the tangential
    compliance does no work).  :func:`stable_inverse` rotates to an
    orthonormal basis whose first vector is v/|v|, sets the B row and column
    of v to their exact value 0, and inverts by the Schur complement, so no
    1/Ks-sized terms cancel: C is accurate for any Ks/Kn, including the
    limit Ks = 0 (then C = v v^T / (s_n v.A.v), the frictionless limit).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, astuple
from typing import NamedTuple

import numpy as np

from gma.conventions import VOIGT_ORDER
from gma.distribution import Fabric, as_fabric, quadrature_for_degree, sphere_quadrature, \
    xi_of_directions, is_feasible
from gma.tensors import compliance_to_voigt

METHODS = ("closed", "quadrature")


@dataclass(frozen=True)
class TIParams:
    """The five GMA parameters of a TI packing.

    Kn = l^2 rho_c k_n, Ks = l^2 rho_c k_s (Pa); a20, a40 (fabric of xi) and
    a20p = a'20 (fabric of xi'), dimensionless.
    """

    Kn: float
    Ks: float
    a20: float = 0.0
    a40: float = 0.0
    a20p: float = 0.0

    NAMES = ("Kn", "Ks", "a20", "a40", "a20p")

    def __post_init__(self):
        if not self.Kn > 0 or not math.isfinite(self.Kn):
            raise ValueError(f"Kn must be positive and finite, got {self.Kn}")
        if not self.Ks >= 0 or not math.isfinite(self.Ks):
            raise ValueError(f"Ks must be >= 0 and finite, got {self.Ks}")
        if self.a20p >= 5.0 or self.a20p <= -2.5:
            raise ValueError(f"a20p = {self.a20p}: the fabric tensor is singular at 5 and -5/2 "
                             "(feasible a20p is in [-1, 2])")

    @property
    def fabric(self) -> Fabric:
        """Coefficients of xi."""
        return Fabric.ti(self.a20, self.a40)

    @property
    def fabric_p(self) -> Fabric:
        """Coefficients of xi'."""
        return Fabric.ti(self.a20p)

    def feasible(self, tol: float = 0.0) -> bool:
        """True when xi and xi' are non-negative everywhere (exact, see gma.distribution)."""
        return is_feasible(self.a20, self.a40, self.a20p, tol)

    def as_array(self) -> np.ndarray:
        """(5,) in the order of NAMES."""
        return np.array(astuple(self), dtype=float)

    @classmethod
    def from_array(cls, x) -> "TIParams":
        return cls(*(float(v) for v in x))


class ComplianceParts(NamedTuple):
    """Parts of the compliance: ``S = s_s G + (s_n - s_s) H`` (1/Pa) with s_n = 1/Kn, s_s = 1/Ks.

    G, H: (6,6) dimensionless Voigt matrices (engineering shear); v: (6,) Voigt(Nhat),
    the exact null vector of G - H (Nhat = N / l^2 rho_c, dimensionless).
    """

    G: np.ndarray
    H: np.ndarray
    v: np.ndarray


# --------------------------------------------------------------------------
# Fabric tensor
# --------------------------------------------------------------------------
def fabric_tensor_ti(a20p: float, l2rho_c: float = 1.0) -> np.ndarray:
    """(3,3) N of paper Eq. (Nij-trans): l2rho_c/15 diag(5 - a'20, 5 - a'20, 5 + 2 a'20).

    Unit: that of ``l2rho_c`` (l^2 rho_c in m^2/m^3 = 1/m).
    """
    return l2rho_c / 15.0 * np.diag([5.0 - a20p, 5.0 - a20p, 5.0 + 2.0 * a20p])


def fabric_tensor(fabric_p, l2rho_c: float = 1.0, n_theta: int | None = None,
                  n_phi: int | None = None) -> np.ndarray:
    """(3,3) N = l2rho_c int n n xi' dOmega by product quadrature (exact by default)."""
    fab = as_fabric(fabric_p)
    nodes, w = _nodes(2 + fab.kmax, n_theta, n_phi)
    wp = w * xi_of_directions(nodes, fab)
    return l2rho_c * np.einsum("g,gi,gj->ij", wp, nodes, nodes)


def _stress_voigt(t: np.ndarray) -> np.ndarray:
    return np.array([t[i, j] for i, j in VOIGT_ORDER])


def _nodes(degree, n_theta, n_phi):
    if n_theta is None and n_phi is None:
        return quadrature_for_degree(degree)
    d_t, d_p = degree // 2 + 2, degree + 2
    return sphere_quadrature(n_theta or d_t, n_phi or d_p)


# --------------------------------------------------------------------------
# Parts of the compliance: closed form, quadrature, contacts
# --------------------------------------------------------------------------
def _closed_parts(p: TIParams, printed: bool = False) -> ComplianceParts:
    a, b, c = p.a20, p.a40, p.a20p
    d1 = 7.0 * (c - 5.0) ** 2
    d3 = 7.0 * (2.0 * c + 5.0) ** 2
    d13 = 7.0 * (c - 5.0) * (2.0 * c + 5.0)
    d44 = 7.0 * (c - 5.0) ** 2 * (2.0 * c + 5.0) ** 2
    q1 = 21.0 - 6.0 * a + b
    q3 = 21.0 + 3.0 * a - 4.0 * b
    a11, b11 = 15.0 * q1 / d1, 15.0 * (14.0 - a - b) / d1
    a33, b33 = 5.0 * (63.0 + 36.0 * a + 8.0 * b) / d3, 10.0 * q3 / d3
    a44 = 5.0 * (c + 10.0) ** 2 * q3 / d44
    a_sh = 1.0 if printed else a      # the printed S44 drops this a20
    b44 = 5.0 * (126.0 * (25.0 + 5.0 * c + 4.0 * c * c)
                 + 45.0 * a_sh * (5.0 - 20.0 * c - c * c)
                 + 4.0 * b * (c + 10.0) ** 2) / d44
    a12 = 5.0 * q1 / d1
    a13 = -5.0 * q3 / d13
    h = np.zeros((6, 6))
    g = np.zeros((6, 6))
    h[0, 0] = h[1, 1] = a11
    h[2, 2] = a33
    h[3, 3] = h[4, 4] = a44
    h[0, 1] = h[1, 0] = a12
    h[0, 2] = h[2, 0] = h[1, 2] = h[2, 1] = a13
    h[5, 5] = 2.0 * (a11 - a12)
    g[0, 0] = g[1, 1] = a11 + b11          # G = A + B, with G12 = G13 = 0 exactly
    g[2, 2] = a33 + b33
    g[3, 3] = g[4, 4] = a44 + b44
    g[5, 5] = 2.0 * (a11 + b11)
    v = _stress_voigt(fabric_tensor_ti(c))
    return ComplianceParts(g, h, v)


def _assemble_parts(nhat: np.ndarray, f: np.ndarray, q4: np.ndarray) -> ComplianceParts:
    """Parts from Nhat (3,3), F_pq = int n_p n_q xi (3,3), Q_ipkq = int n_i n_p n_k n_q xi."""
    ni = np.linalg.inv(nhat)
    ni = 0.5 * (ni + ni.T)
    g4 = np.einsum("jp,lq,ik,pq->ijkl", ni, ni, np.eye(3), f)
    h4 = np.einsum("jp,lq,ipkq->ijkl", ni, ni, q4)
    g, h = compliance_to_voigt(g4), compliance_to_voigt(h4)
    return ComplianceParts(0.5 * (g + g.T), 0.5 * (h + h.T), _stress_voigt(nhat))


def quadrature_parts(fabric, fabric_p, n_theta: int | None = None,
                     n_phi: int | None = None) -> ComplianceParts:
    """Parts of S by product quadrature of the integral form, for any coefficients.

    Default rule: exact for the polynomial integrands (degree 4 + kmax of xi,
    2 + kmax of xi'), see :func:`gma.distribution.quadrature_for_degree`.
    """
    fab, fab_p = as_fabric(fabric), as_fabric(fabric_p)
    nodes, w = _nodes(4 + max(fab.kmax, fab_p.kmax), n_theta, n_phi)
    wp = w * xi_of_directions(nodes, fab_p)
    wx = w * xi_of_directions(nodes, fab)
    nhat = np.einsum("g,gi,gj->ij", wp, nodes, nodes)
    f = np.einsum("g,gi,gj->ij", wx, nodes, nodes)
    q4 = np.einsum("g,gi,gj,gk,gl->ijkl", wx, nodes, nodes, nodes, nodes, optimize=True)
    return _assemble_parts(nhat, f, q4)


def parts(p: TIParams, method: str = "closed") -> ComplianceParts:
    """Parts (G, H, v) of the TI compliance by ``method`` ("closed" or "quadrature")."""
    if method == "closed":
        return _closed_parts(p)
    if method == "quadrature":
        return quadrature_parts(p.fabric, p.fabric_p)
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


# --------------------------------------------------------------------------
# Compliance and stiffness
# --------------------------------------------------------------------------
def _from_parts(pt: ComplianceParts, Kn: float, Ks: float) -> np.ndarray:
    if not Ks > 0:
        raise ValueError("the compliance is unbounded for Ks = 0; use stiffness()")
    s_n, s_s = 1.0 / Kn, 1.0 / Ks
    return s_s * pt.G + (s_n - s_s) * pt.H


def stable_inverse(a: np.ndarray, bhat: np.ndarray, b_scale: float, v: np.ndarray) -> np.ndarray:
    """(6,6) inverse of ``a + b_scale * bhat`` where ``bhat @ v = 0`` exactly (in exact arithmetic).

    ``a`` symmetric positive definite, ``bhat`` symmetric positive
    semi-definite with null vector ``v`` (6,); ``b_scale`` >= 0 or ``inf``.
    See the module docstring.  Units: the inverse of those of ``a``.
    """
    q, _ = np.linalg.qr(np.asarray(v, float).reshape(6, 1), mode="complete")
    a1 = q.T @ a @ q
    a1 = 0.5 * (a1 + a1.T)
    b1 = q.T @ bhat @ q
    b1 = 0.5 * (b1 + b1.T)
    alpha = a1[0, 0]
    bv = a1[1:, 0]
    c1 = np.zeros((6, 6))
    if math.isinf(b_scale):
        c1[0, 0] = 1.0 / alpha
    else:
        d = a1[1:, 1:] + b_scale * b1[1:, 1:]
        dinv = np.linalg.inv(d)
        dinv = 0.5 * (dinv + dinv.T)
        y = dinv @ bv
        schur = alpha - bv @ y
        c1[0, 0] = 1.0 / schur
        c1[1:, 0] = c1[0, 1:] = -y / schur
        c1[1:, 1:] = dinv + np.outer(y, y) / schur
    c = q @ c1 @ q.T
    return 0.5 * (c + c.T)


def _stiffness_from_parts(pt: ComplianceParts, Kn: float, Ks: float) -> np.ndarray:
    s_n = 1.0 / Kn
    s_s = math.inf if Ks == 0 else 1.0 / Ks
    return stable_inverse(s_n * pt.H, pt.G - pt.H, s_s, pt.v)


def compliance(p: TIParams, method: str = "closed") -> np.ndarray:
    """(6,6) compliance (1/Pa, Voigt 11,22,33,23,13,12, engineering shear) of TI params ``p``."""
    return _from_parts(parts(p, method), p.Kn, p.Ks)


def stiffness(p: TIParams, method: str = "closed") -> np.ndarray:
    """(6,6) stiffness (Pa, tensor components) = inverse of :func:`compliance`, computed stably.

    Finite for Ks = 0 (the frictionless limit, rank one).
    """
    return _stiffness_from_parts(parts(p, method), p.Kn, p.Ks)


def compliance_paper_printed(p: TIParams) -> np.ndarray:
    """(6,6) compliance (1/Pa) from the paper's printed Eq. (Eq-Sij-Trans), verbatim.

    Differs from :func:`compliance` in S44 = S55 only (see module docstring).
    """
    return _from_parts(_closed_parts(p, printed=True), p.Kn, p.Ks)


def compliance_general(fabric, fabric_p, Kn: float, Ks: float, n_theta: int | None = None,
                       n_phi: int | None = None) -> np.ndarray:
    """(6,6) compliance (1/Pa) by quadrature for ANY coefficients of xi and xi' (Fabric or dict)."""
    return _from_parts(quadrature_parts(fabric, fabric_p, n_theta, n_phi), Kn, Ks)


def stiffness_general(fabric, fabric_p, Kn: float, Ks: float, n_theta: int | None = None,
                      n_phi: int | None = None) -> np.ndarray:
    """(6,6) stiffness (Pa) by quadrature for any coefficients, inverted stably."""
    return _stiffness_from_parts(quadrature_parts(fabric, fabric_p, n_theta, n_phi), Kn, Ks)


# --------------------------------------------------------------------------
# Discrete (summation) form, paper Eqs. (StaticConst), (epsilon-Sijkl)
# --------------------------------------------------------------------------
def fabric_tensor_from_contacts(branch: np.ndarray, volume: float) -> np.ndarray:
    """(3,3) N_ij = (1/V) sum l_i l_j (1/m); ``branch`` (Nc, 3) in m, ``volume`` in m^3."""
    l = np.asarray(branch, dtype=float)
    return l.T @ l / float(volume)


def _contact_parts(branch, s_n, s_s, volume):
    """Raw parts of the summation form: N, A4 (s_n part), B4 (s_s part) as (3,3,3,3) moments."""
    l = np.asarray(branch, dtype=float)
    nc = l.shape[0]
    if l.ndim != 2 or l.shape[1] != 3 or nc == 0:
        raise ValueError("branch must be (Nc, 3) with Nc >= 1")
    s_n = np.broadcast_to(np.asarray(s_n, dtype=float), (nc,))
    s_s = np.broadcast_to(np.asarray(s_s, dtype=float), (nc,))
    length = np.linalg.norm(l, axis=1)
    n = l / length[:, None]
    nn = np.einsum("ai,ak->aik", n, n).reshape(nc, 9)
    ll = np.einsum("ap,aq->apq", l, l).reshape(nc, 9)
    vol = float(volume)
    nmat = l.T @ l / vol
    # Q_ikpq = (1/V) sum w n_i n_k l_p l_q -> reorder to (i, p, k, q)
    qa = ((nn * s_n[:, None]).T @ ll / vol).reshape(3, 3, 3, 3).transpose(0, 2, 1, 3)
    qb_nn = ((nn * s_s[:, None]).T @ ll / vol).reshape(3, 3, 3, 3).transpose(0, 2, 1, 3)
    fs = (ll * s_s[:, None]).sum(axis=0).reshape(3, 3) / vol
    qb = np.einsum("ik,pq->ipkq", np.eye(3), fs) - qb_nn
    return nmat, qa, qb


def _contract(nmat, m4):
    ni = np.linalg.inv(nmat)
    ni = 0.5 * (ni + ni.T)
    s = compliance_to_voigt(np.einsum("jp,lq,ipkq->ijkl", ni, ni, m4))
    return 0.5 * (s + s.T)


def compliance_from_contacts(branch: np.ndarray, s_n, s_s, volume: float) -> np.ndarray:
    """(6,6) compliance (1/Pa) of the summation form S_ijkl = N^-1_jp N^-1_lq (1/V) sum s_ik l_p l_q.

    ``branch`` (Nc, 3) branch vectors (m); ``s_n``, ``s_s`` (Nc,) or scalars:
    normal and tangential contact compliances (m/N), ``s = s_n n n + s_s (I - n n)``;
    ``volume`` (m^3).  Minor-symmetrised as in the integral form.
    """
    nmat, qa, qb = _contact_parts(branch, s_n, s_s, volume)
    return _contract(nmat, qa + qb)


def stiffness_from_contacts(branch: np.ndarray, s_n, s_s, volume: float) -> np.ndarray:
    """(6,6) stiffness (Pa) = inverse of :func:`compliance_from_contacts`, computed stably.

    ``s_s`` may be the scalar ``inf`` (no tangential stiffness: the rank-one limit).
    """
    if np.isscalar(s_s) and math.isinf(s_s):
        nmat, qa, qb = _contact_parts(branch, s_n, 1.0, volume)
        scale = math.inf
    else:
        nmat, qa, qb = _contact_parts(branch, s_n, s_s, volume)
        scale = 1.0
    return stable_inverse(_contract(nmat, qa), _contract(nmat, qb), scale, _stress_voigt(nmat))
