r"""Directional distributions xi(theta, phi) and xi'(theta, phi) of the GMA (paper Eq. xi).

    xi(theta, phi) = 1/(4 pi) { 1 + sum_{k even >= 2} [ a_k0 P_k(cos theta)
                     + sum_{m=1}^{k} P_k^m(cos theta) (a_km cos m phi + b_km sin m phi) ] }

theta is the polar angle from axis 3, phi the azimuth from axis 1 towards
axis 2; xi is a density with respect to the solid angle dOmega =
sin(theta) dtheta dphi (unit 1/sr) and integrates to 1 over the unit sphere
for any coefficients (every term with k >= 1 integrates to zero).  Only even
k is allowed: then xi(n) = xi(-n), as a distribution of contact directions
that counts +n and -n alike must be.  xi' is the same function with the
primed coefficients.

Associated Legendre functions
    ``P_k^m(x) = (1 - x^2)^(m/2) d^m P_k(x) / dx^m`` (Ferrers' functions,
    unnormalised, WITHOUT the Condon-Shortley phase (-1)^m; scipy's ``lpmv``
    includes that phase, so ``P_k^m = (-1)^m lpmv(m, k, x)``).  With this
    normalisation ``int_{-1}^{1} P_k^m(x)^2 dx = 2 (k+m)! / ((2k+1) (k-m)!)``.
    Only the m = 0 terms enter the transversely isotropic (TI) model, and for
    those every convention agrees.

Coefficients
    :class:`Fabric` holds ``a`` (dict (k, m) -> a_km, m >= 0; m = 0 is a_k0)
    and ``b`` (dict (k, m) -> b_km, m >= 1).  :func:`as_fabric` also accepts
    a single dict in which a negative m means the sine coefficient
    (``{(2, 0): a20, (2, 1): a21, (2, -1): b21}``).

Positivity of the TI distributions (exact)
    With u = cos^2 theta in [0, 1], ``4 pi xi = 1 + a20 P2 + a40 P4`` is the
    quadratic ``f(u) = 1 + a20 (3u - 1)/2 + a40 (35u^2 - 30u + 3)/8``; its
    minimum over [0, 1] is taken at u = 0, u = 1 or (when a40 > 0) at the
    vertex ``u* = 3/7 - 6 a20 / (35 a40)``, so :func:`ti_min` is exact.
    The feasible set F = {(a20, a40): f(u) >= 0 for all u} is convex (an
    intersection of half-planes, one per u) and compact, and contains the
    origin in its interior.  Its boundary is the closed curve made of

    * the arc  ``(a20, a40) = (-20 (7u - 3), 24) / (7 (15u^2 - 10u + 3))``,
      u in [0, 1], where the vertex touches zero, from (20/7, 8/7) at u = 0
      (theta = 90 deg) to (-10/7, 3/7) at u = 1 (theta = 0);
    * the segment of ``1 + a20 + a40 = 0`` (xi = 0 at the poles) from
      (-10/7, 3/7) to the corner (5/7, -12/7);
    * the segment of ``1 - a20/2 + 3 a40/8 = 0`` (xi = 0 on the equator)
      from (5/7, -12/7) back to (20/7, 8/7).

    The boundary is C1 except at the corner (5/7, -12/7).  For xi' (a'20
    only): ``1 + a'20 P2 >= 0`` iff a'20 in [-1, 2] (:data:`A20P_BOUNDS`).

    Gauge: since the Legendre terms average to zero over the sphere,
    ``g(a) = -min_u (a20 p2(u) + a40 p4(u)) = 1 - ti_min(a)`` is >= 0,
    positively homogeneous and convex: the Minkowski gauge of F, so
    F = {g <= 1} and the radial distance to the boundary in direction d is
    1 / g(d).

Parametrisations for an optimiser (:func:`ti_fabric_from_free`)
    * ``kind="tanh"`` (default): ``a = z tanh(g(z)) / g(z)`` maps R^2
      bijectively onto the interior of F (g(a) = tanh(g(z)) < 1), equals the
      identity to first order at z = 0 and is inverted by
      :func:`ti_free_from_fabric`.  It is C1 everywhere and smooth except on
      the ray through the corner.  Boundary points are approached as
      |z| -> infinity (margin 1 - g = 1 - tanh(t) ~ 2 exp(-2 t)).
    * ``kind="radial"``: ``a = z / max(1, g(z))``: the identity inside F, the
      radial projection onto the boundary outside; onto the closed set F,
      continuous, but with flat directions outside F.
    * Or keep (a20, a40) free and pass :func:`ti_positivity_margin`
      (``1 - g``, exact, concave, with its supergradient) as an inequality
      constraint ``margin >= 0`` (e.g. SLSQP).
    The same constructions with the 1-D gauge ``max(z/2, -z)`` give
    :func:`a20p_from_free` / :func:`free_from_a20p` for a'20 in (-1, 2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from numpy.polynomial import legendre as _leg

#: Closed interval of a'20 for which 1 + a'20 P2(cos theta) >= 0 everywhere.
A20P_BOUNDS = (-1.0, 2.0)
#: Corners/junctions of the feasible (a20, a40) region (see module docstring).
TI_CORNER = (5.0 / 7.0, -12.0 / 7.0)
TI_ARC_ENDS = ((20.0 / 7.0, 8.0 / 7.0), (-10.0 / 7.0, 3.0 / 7.0))


# --------------------------------------------------------------------------
# Coefficients and evaluation
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Fabric:
    """Coefficients of xi: ``a[(k, m)] = a_km`` (m >= 0), ``b[(k, m)] = b_km`` (m >= 1), dimensionless."""

    a: Mapping[tuple[int, int], float] = field(default_factory=dict)
    b: Mapping[tuple[int, int], float] = field(default_factory=dict)

    def __post_init__(self):
        for name, d, mmin in (("a", self.a, 0), ("b", self.b, 1)):
            for (k, m) in d:
                if k < 2 or k % 2 or not (mmin <= m <= k):
                    raise ValueError(
                        f"{name}[({k}, {m})]: need even k >= 2 and {mmin} <= m <= k")

    @classmethod
    def ti(cls, a20: float = 0.0, a40: float = 0.0, **higher: float) -> "Fabric":
        """Transversely isotropic fabric; ``higher`` like ``a60=0.1``."""
        a = {(2, 0): float(a20), (4, 0): float(a40)}
        for key, val in higher.items():
            k = int(key[1:-1])
            if not (key.startswith("a") and key.endswith("0")):
                raise ValueError(f"TI coefficients are named a<k>0, got {key!r}")
            a[(k, 0)] = float(val)
        return cls(a=a)

    @property
    def kmax(self) -> int:
        keys = list(self.a) + list(self.b)
        return max((k for k, _ in keys), default=0)

    @property
    def is_ti(self) -> bool:
        """True when only m = 0 terms are non-zero (axisymmetric about axis 3)."""
        return all(v == 0 for (k, m), v in self.a.items() if m) and all(
            v == 0 for v in self.b.values())


def as_fabric(coeffs) -> Fabric:
    """Fabric from a Fabric, None (isotropic) or a dict {(k, m): value} (m < 0: b_k|m|)."""
    if coeffs is None:
        return Fabric()
    if isinstance(coeffs, Fabric):
        return coeffs
    a, b = {}, {}
    for (k, m), v in dict(coeffs).items():
        (b if m < 0 else a)[(int(k), abs(int(m)))] = float(v)
    return Fabric(a=a, b=b)


def assoc_legendre(k: int, m: int, x) -> np.ndarray:
    """Ferrers' P_k^m(x) without Condon-Shortley phase (see module docstring); x in [-1, 1]."""
    x = np.asarray(x, dtype=float)
    coef = np.zeros(k + 1)
    coef[k] = 1.0
    d = _leg.legval(x, _leg.legder(coef, m)) if m else _leg.legval(x, coef)
    if m:
        d = d * np.power(np.clip(1.0 - x * x, 0.0, None), 0.5 * m)
    return d


def xi_unnormalised(x, phi, fabric) -> np.ndarray:
    """4 pi xi as a function of x = cos(theta) and phi (rad); broadcasting arrays, dimensionless."""
    fab = as_fabric(fabric)
    x = np.asarray(x, dtype=float)
    phi = np.asarray(phi, dtype=float)
    out = np.ones(np.broadcast(x, phi).shape)
    for (k, m), v in fab.a.items():
        if v:
            term = assoc_legendre(k, m, x)
            out = out + v * (term if m == 0 else term * np.cos(m * phi))
    for (k, m), v in fab.b.items():
        if v:
            out = out + v * assoc_legendre(k, m, x) * np.sin(m * phi)
    return out


def xi(theta, phi, fabric) -> np.ndarray:
    """xi(theta, phi) (1/sr) of paper Eq. (xi); theta, phi in rad, broadcasting."""
    return xi_unnormalised(np.cos(theta), phi, fabric) / (4.0 * math.pi)


def xi_prime(theta, phi, fabric_p) -> np.ndarray:
    """xi'(theta, phi) (1/sr): the same function with the primed coefficients."""
    return xi(theta, phi, fabric_p)


def xi_of_directions(n: np.ndarray, fabric) -> np.ndarray:
    """xi (1/sr) at unit vectors ``n`` (..., 3)."""
    n = np.asarray(n, dtype=float)
    x = np.clip(n[..., 2], -1.0, 1.0)
    phi = np.arctan2(n[..., 1], n[..., 0])
    return xi_unnormalised(x, phi, fabric) / (4.0 * math.pi)


# --------------------------------------------------------------------------
# Quadrature on the sphere
# --------------------------------------------------------------------------
def sphere_quadrature(n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """Product rule on the unit sphere: nodes (n_theta*n_phi, 3), weights (sr) summing to 4 pi.

    Gauss-Legendre in x = cos(theta) (exact for polynomials of degree
    <= 2 n_theta - 1 in x) times the trapezoid rule on n_phi equally spaced
    azimuths (exact for trigonometric polynomials of degree < n_phi).  A
    polynomial of total degree d in the components of n is integrated exactly
    when n_theta >= (d + 1)/2 and n_phi >= d + 1 (see :func:`quadrature_for_degree`).
    """
    x, wx = _leg.leggauss(int(n_theta))
    phi = 2.0 * math.pi * np.arange(int(n_phi)) / int(n_phi)
    s = np.sqrt(1.0 - x * x)
    nodes = np.stack([np.outer(s, np.cos(phi)), np.outer(s, np.sin(phi)),
                      np.outer(x, np.ones_like(phi))], axis=-1).reshape(-1, 3)
    weights = np.outer(wx, np.full(phi.shape, 2.0 * math.pi / int(n_phi))).ravel()
    return nodes, weights


def quadrature_for_degree(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights exact for polynomials in n of total degree <= ``degree`` (one spare point)."""
    return sphere_quadrature(degree // 2 + 2, degree + 2)


def sphere_integral(func, degree: int) -> float:
    """Integral over the unit sphere of ``func(n)`` (n: (M, 3) -> (M,)), exact to ``degree``."""
    nodes, w = quadrature_for_degree(degree)
    return float(np.sum(w * func(nodes)))


# --------------------------------------------------------------------------
# Sampling and moment estimates
# --------------------------------------------------------------------------
def _uniform_directions(rng: np.random.Generator, size: int) -> np.ndarray:
    v = rng.normal(size=(size, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def sample_directions(fabric, size: int, rng: np.random.Generator) -> np.ndarray:
    """(size, 3) unit vectors drawn from density xi (rejection from the uniform law).

    The envelope is 1.25 x the maximum of 4 pi xi on a fine grid; a proposal
    above the envelope raises, so an envelope that is too low cannot pass
    silently.  Raises if xi is negative somewhere on the grid.
    """
    fab = as_fabric(fabric)
    nodes, _ = sphere_quadrature(4 * fab.kmax + 16, 8 * fab.kmax + 32)
    grid = xi_of_directions(nodes, fab) * 4.0 * math.pi
    if grid.min() < -1e-12:
        raise ValueError("xi is negative somewhere: not a probability density")
    bound = 1.25 * grid.max()
    out = np.empty((0, 3))
    while out.shape[0] < size:
        need = size - out.shape[0]
        prop = _uniform_directions(rng, int(need * bound * 1.1) + 16)
        val = xi_of_directions(prop, fab) * 4.0 * math.pi
        if np.any(val > bound):
            raise RuntimeError("rejection envelope too low; refine the grid")
        keep = rng.uniform(0.0, bound, size=val.shape) < val
        out = np.concatenate([out, prop[keep]])
    return out[:size]


def estimate_fabric(n: np.ndarray, weights=None, kmax: int = 4, ti: bool = True):
    """Coefficients of xi from weighted directions by Legendre moments.

    ``n`` (M, 3) unit vectors (sign irrelevant), ``weights`` (M,) >= 0 (None:
    equal).  ``a_k0 = (2k+1) E_w[P_k(n3)]``, and for m >= 1 (``ti=False``)
    ``a_km = 2 (2k+1) (k-m)!/(k+m)! E_w[P_k^m(n3) cos m phi]`` (b with sin).
    Returns ``(fabric, stderr)``: ``stderr`` maps the same keys ((k, m), and
    (k, -m) for b) to the standard error estimated with the Kish effective
    sample size ``(sum w)^2 / sum w^2``.
    """
    n = np.asarray(n, dtype=float)
    w = np.ones(n.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (n.shape[0],) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be (M,) non-negative with a positive sum")
    wn = w / w.sum()
    n_eff = 1.0 / np.sum(wn * wn)
    x = np.clip(n[:, 2], -1.0, 1.0)
    phi = np.arctan2(n[:, 1], n[:, 0])
    a, b, err = {}, {}, {}

    def moment(values, scale):
        mean = float(np.sum(wn * values))
        var = float(np.sum(wn * (values - mean) ** 2))
        return scale * mean, scale * math.sqrt(var / n_eff)

    for k in range(2, kmax + 1, 2):
        for m in range(0, 1 if ti else k + 1):
            p = assoc_legendre(k, m, x)
            if m == 0:
                a[(k, 0)], err[(k, 0)] = moment(p, 2 * k + 1)
                continue
            scale = 2.0 * (2 * k + 1) * math.factorial(k - m) / math.factorial(k + m)
            a[(k, m)], err[(k, m)] = moment(p * np.cos(m * phi), scale)
            b[(k, m)], err[(k, -m)] = moment(p * np.sin(m * phi), scale)
    return Fabric(a=a, b=b), err


# --------------------------------------------------------------------------
# Exact positivity of the TI distributions
# --------------------------------------------------------------------------
def _p2u(u):
    return 0.5 * (3.0 * u - 1.0)


def _p4u(u):
    return (35.0 * u * u - 30.0 * u + 3.0) / 8.0


def ti_argmin(a20, a40) -> np.ndarray:
    """u = cos^2(theta) in [0, 1] where 1 + a20 P2 + a40 P4 is smallest (broadcasting)."""
    a20, a40 = np.broadcast_arrays(np.asarray(a20, float), np.asarray(a40, float))
    f0 = 1.0 - 0.5 * a20 + 0.375 * a40
    f1 = 1.0 + a20 + a40
    u = np.where(f1 < f0, 1.0, 0.0)
    fbest = np.minimum(f0, f1)
    with np.errstate(divide="ignore", invalid="ignore"):
        us = 3.0 / 7.0 - 6.0 * a20 / (35.0 * a40)
    inner = (a40 > 0) & (us > 0) & (us < 1)
    us = np.where(inner, us, 0.0)
    fs = 1.0 + a20 * _p2u(us) + a40 * _p4u(us)
    return np.where(inner & (fs < fbest), us, u)


def ti_min(a20, a40) -> np.ndarray:
    """Exact min over the sphere of 4 pi xi = 1 + a20 P2 + a40 P4 (dimensionless, broadcasting)."""
    u = ti_argmin(a20, a40)
    return 1.0 + np.asarray(a20, float) * _p2u(u) + np.asarray(a40, float) * _p4u(u)


def ti_positivity_margin(a20: float, a40: float) -> tuple[float, np.ndarray]:
    """``(m, grad)``: m = min of 4 pi xi (>= 0 iff feasible) and its (super)gradient (2,).

    m is concave; grad = (P2, P4) at the minimiser (Danskin), which is the
    gradient wherever the minimiser is unique (everywhere except where
    a40 <= 0 and the poles and the equator tie).
    """
    u = float(ti_argmin(a20, a40))
    return float(ti_min(a20, a40)), np.array([_p2u(u), _p4u(u)])


def ti_gauge(a20, a40) -> np.ndarray:
    """Minkowski gauge g = 1 - ti_min of the feasible region (>= 0; feasible iff g <= 1)."""
    return 1.0 - ti_min(a20, a40)


def ti_min_p(a20p) -> np.ndarray:
    """Exact min over the sphere of 4 pi xi' = 1 + a'20 P2: 1 + min(a'20, -a'20/2)."""
    a = np.asarray(a20p, dtype=float)
    return 1.0 + np.minimum(a, -0.5 * a)


def is_feasible(a20: float, a40: float, a20p: float = 0.0, tol: float = 0.0) -> bool:
    """True when xi(a20, a40) >= -tol and xi'(a20p) >= -tol everywhere (exact)."""
    return bool(ti_min(a20, a40) >= -tol and ti_min_p(a20p) >= -tol)


def ti_boundary(n: int = 400) -> np.ndarray:
    """(M, 2) points (a20, a40) around the closed boundary of the feasible region (M ~ n)."""
    n_arc = max(n // 2, 2)
    u = np.linspace(0.0, 1.0, n_arc)
    den = 7.0 * (15.0 * u * u - 10.0 * u + 3.0)
    arc = np.stack([-20.0 * (7.0 * u - 3.0) / den, 24.0 / den], axis=1)
    t = np.linspace(0.0, 1.0, max(n // 4, 2))[1:, None]
    c = np.array(TI_CORNER)
    seg1 = arc[-1] + t * (c - arc[-1])
    seg2 = c + t * (arc[0] - c)
    return np.concatenate([arc, seg1, seg2])


def _gauge_map(z: np.ndarray, gauge: float, kind: str) -> np.ndarray:
    if gauge == 0.0:
        return z.copy()
    if kind == "tanh":
        return z * (math.tanh(gauge) / gauge)
    if kind == "radial":
        return z / max(1.0, gauge)
    raise ValueError(f"kind must be 'tanh' or 'radial', got {kind!r}")


def _gauge_unmap(a: np.ndarray, gauge: float) -> np.ndarray:
    if gauge >= 1.0:
        raise ValueError("point is not in the interior of the feasible region")
    if gauge == 0.0:
        return a.copy()
    return a * (math.atanh(gauge) / gauge)


def ti_fabric_from_free(z, kind: str = "tanh") -> tuple[float, float]:
    """(a20, a40) in the feasible region from free z (2,) in R^2 (see module docstring)."""
    z = np.asarray(z, dtype=float).reshape(2)
    a = _gauge_map(z, float(ti_gauge(z[0], z[1])), kind)
    return float(a[0]), float(a[1])


def ti_free_from_fabric(a20: float, a40: float) -> np.ndarray:
    """Inverse of ``ti_fabric_from_free(kind="tanh")`` for an interior point: z (2,)."""
    a = np.array([a20, a40], dtype=float)
    return _gauge_unmap(a, float(ti_gauge(a20, a40)))


def _gauge_p(z: float) -> float:
    return max(0.5 * z, -z)


def a20p_from_free(z: float, kind: str = "tanh") -> float:
    """a'20 in (-1, 2) (``kind="tanh"``; [-1, 2] for "radial") from a free real z."""
    return float(_gauge_map(np.array([float(z)]), _gauge_p(float(z)), kind)[0])


def free_from_a20p(a20p: float) -> float:
    """Inverse of ``a20p_from_free(kind="tanh")`` for a'20 in (-1, 2)."""
    return float(_gauge_unmap(np.array([float(a20p)]), _gauge_p(float(a20p)))[0])
