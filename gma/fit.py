r"""Fit the five GMA parameters (Kn, Ks, a20, a40, a'20) to a measured stiffness.

Data
    The measured C ((6, 6) Voigt, Pa, or a :class:`gma.probes.ProbeResult`) is
    projected onto transverse isotropy (:func:`gma.tensors.ti_projection`);
    the data are its components ``components`` (default :data:`TI6` = C11,
    C33, C44, C12, C13 and C66 = (C11 - C12)/2).  C66 is in by default
    because the in-plane shear modulus is a small difference of two large
    numbers (C11 ~ C12 when Ks << Kn); with relative weights it is then
    fitted to the same relative accuracy as the others.  The model is TI, so
    a model C always has C66 = (C11 - C12)/2: an exact fit of the five
    independent components is an exact fit of all six.

Objective
    ``sum_i r_i^2``, ``r_i = w_i (C_i^model - C_i^measured)``, with
    ``weights="relative"`` (default): w_i = 1 / max(|C_i|, rel_floor max_j |C_j|)
    (relative error per component; ``rel_floor`` = 1e-12 only guards an
    exactly zero component); ``"absolute"``: w_i = 1 / max_j |C_j| (absolute
    error, made dimensionless); ``"sd"``: w_i = 1 / sd_i (chi-square, needs
    ``sd``); or a dict / sequence of user weights w_i (1/Pa).

Constraints
    Kn > 0 and Ks > 0 by working in log Kn and rho = log(Ks/Kn), rho in
    [log 1e-12, log 1e6] (Ks/Kn < 1e-10 is reported as "Ks > 0 active");
    a'20 in [-1, 2] (1 + a'20 P2 >= 0, exact) as a box bound; (a20, a40) in the
    exact feasible set F of 1 + a20 P2 + a40 P4 >= 0 on [-1, 1]
    (:mod:`gma.distribution`) through the map ``ti_fabric_from_free`` of R^2
    onto the interior of F, and, when the optimum approaches the boundary, a
    second solve on the boundary itself ((a20, a40) = d / g(d), d = (cos phi,
    sin phi), g the gauge of F); the lower cost wins.  Active constraints are
    reported (``active``).

Globality
    1. Exact inverse.  For fixed a'20 = c the compliance is bilinear,
       S = s_n H(a20, a40; c) + s_s B(a20, a40; c) with H, B affine in (a20,
       a40) (s_n = 1/Kn, s_s = 1/Ks; gma.model.parts), and a40 enters only as
       a40 (s_n - s_s) (G = H + B does not depend on a40).  So the five TI
       compliances S11, S33, S44, S12, S13 of the data are linear in
       v = (s_n, s_s, a20 s_n, a20 s_s, a40 (s_n - s_s)): M(c) v = S, a 5x5
       system, and a solution needs the one consistency condition
       g(c) = v[2] v[1] - v[3] v[0] = 0 (the same a20 from both columns).
       g is evaluated on a grid of c over [-1.05, 2.05] (245 points), each
       sign change refined by Brent's method, each root turned into (Kn, Ks,
       a20, a40, a'20) and polished by least squares on the six components.
       A feasible solution that matches every component to EXACT_TOL is an
       exact inverse (``exact=True``): objective 0, the global minimum.  All
       roots of g are found except two within one grid cell (0.0127 in a'20);
       more than one feasible solution is flagged ``non_unique``.  When g
       vanishes identically (Kn = Ks: a family of solutions) a few members
       are taken.
    2. Otherwise (no feasible exact solution, C not positive definite, or
       fewer/more components), multi-start: the cost is evaluated in closed
       form on a deterministic grid of 9 ratios Ks/Kn x 17 fabrics x 7 a'20
       (the best Kn for each is linear least squares: C is proportional to Kn
       at fixed ratio), the best distinct starts plus the (projected)
       infeasible exact solutions are refined by trust-region least squares,
       and the best is kept.  This is a search, not a proof; a test compares
       it with a dense brute-force search.

Uncertainty
    J = d r / d theta at the optimum, theta = (log Kn, log Ks, a20, a40,
    a'20), by central differences; with active constraints J is restricted
    to their tangent space (the active constraints are held fixed).  With
    measurement errors (``sd``: per component, e.g. ProbeResult.error,
    propagated through the TI projection as independent errors of the nine
    orthotropic components, so the six TI data are correlated) the
    covariance is the sandwich  cov = A W Sigma_d W A^T, A = pinv(J);
    without, cov = s^2 pinv(J^T J) with s^2 = |r|^2 / (m - n) when m > n and
    the fit is not exact; otherwise zero and the flag ``no_uncertainty``.  sd_Kn =
    Kn sd(log Kn) (likewise Ks); ``corr`` is the correlation matrix.

Identifiability
    Singular values of J (in theta, restricted to the tangent space of the
    active constraints): ``condition`` = s_max / s_min (inf when rank
    deficient), ``rank`` with tolerance 1e-10 s_max, ``weak_direction`` the
    right singular vector of s_min (in theta).  ``identifiable`` = full rank
    and condition < IDENT_COND (1e8); flags ``not_identifiable`` /
    ``weakly_identifiable`` (condition > WEAK_COND = 1e4: a relative data
    error e can move the parameters by up to condition * e).  Examples: at
    Kn = Ks, S = s delta_ik (N^-1 F N^-1)_jl with F = int n n xi: a40 drops
    out and a20, a'20 enter through two numbers only (rank 3); at
    Ks/Kn = 1e-8, C is rank one plus O(Ks) and one combination of (Ks,
    a20, a40) is carried by the O(Ks/Kn) part of C11, C13, C33 only
    (condition ~ 1e8); at Ks -> 0 (active) a20, a40 enter through one number.

No load, no fit
    A measured C with max |TI component| <= zero_floor (default 1e-3 Pa) or
    flagged ``no_load_bearing`` upstream gives all parameters 0 and the
    flag ``no_load_bearing``; nothing raises and nothing is NaN.  A measured
    C so far from positive definite that no positive model does better than
    C = 0 (the infimum is Kn -> 0) gives parameters 0 and ``no_positive_fit``;
    a TI projection that is not positive definite is flagged
    ``measured_not_positive_definite`` (no model C can match it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq, least_squares

from gma import model
from gma.distribution import (A20P_BOUNDS, TI_CORNER, ti_argmin, ti_fabric_from_free,
                              ti_free_from_fabric, ti_gauge, ti_min)
from gma.conventions import ORTHO9, VOIGT_INDEX
from gma.tensors import Stiffness, stiffness_to_compliance, ti_projection, ti_stiffness

TI5 = ("C11", "C33", "C44", "C12", "C13")
TI6 = TI5 + ("C66",)
PARAM_NAMES = ("Kn", "Ks", "a20", "a40", "a20p")
THETA_NAMES = ("log_Kn", "log_Ks", "a20", "a40", "a20p")
_S_IDX = ((0, 0), (2, 2), (3, 3), (0, 1), (0, 2))        # S11, S33, S44, S12, S13

#: Ks/Kn range of the search; a bound reached is reported as active.
RATIO_BOUNDS = (1e-12, 1e6)
RHO_BOUNDS = (math.log(RATIO_BOUNDS[0]), math.log(RATIO_BOUNDS[1]))
#: Ks/Kn below this is reported as the active constraint Ks > 0 (the cost is
#: flat there, so the optimiser stops anywhere below; Ks/Kn = 1e-8 is fitted).
RATIO_ACTIVE = 1e-10
#: max |relative residual| (all components) below which a fit is exact:
#: the polish reaches ~1e-14; 1e-9 leaves room for Ks/Kn ~ 1e-8, where the
#: data themselves carry ~1e-8 relative round-off in C66.
EXACT_TOL = 1e-9
#: In the exactness test a component's scale is at least this times the largest
#: (the model's round-off in a component that should vanish is ~1e-16 of it).
EXACT_FLOOR = 1e-6
#: Constraint violation accepted for an exact solution (then projected onto F).
FEAS_TOL = 1e-9
#: Distance to a bound / positivity margin reported as an active constraint.
ACTIVE_TOL = 1e-6
#: Stiffness (Pa) at or below which there is no load-bearing network.
ZERO_FLOOR = 1e-3
REL_FLOOR = 1e-12
#: The exact-solution search stops after this many distinct feasible solutions.
MAX_EXACT = 6
WEAK_COND = 1e4
IDENT_COND = 1e8
_C_GRID = np.linspace(A20P_BOUNDS[0] - 0.05, A20P_BOUNDS[1] + 0.05, 245)
_FD_STEP = 1e-6


# --------------------------------------------------------------------------
# Model evaluation
# --------------------------------------------------------------------------
def model_stiffness(theta, method: str = "closed") -> np.ndarray:
    """(6, 6) model stiffness (Pa) at theta = (log Kn, log Ks, a20, a40, a'20)."""
    return model.stiffness(model.TIParams(math.exp(theta[0]), math.exp(theta[1]),
                                          float(theta[2]), float(theta[3]), float(theta[4])),
                           method)


def _components(C: np.ndarray, names) -> np.ndarray:
    return np.array([C[VOIGT_INDEX[k]] for k in names])


def theta_from_params(p) -> np.ndarray:
    """theta (5,) from TIParams or a (Kn, Ks, a20, a40, a20p) sequence."""
    v = p.as_array() if hasattr(p, "as_array") else np.asarray(p, float)
    return np.array([math.log(v[0]), math.log(v[1]), v[2], v[3], v[4]])


def params_from_theta(theta) -> model.TIParams:
    return model.TIParams(math.exp(theta[0]), math.exp(theta[1]), float(theta[2]),
                          float(theta[3]), float(theta[4]))


# --------------------------------------------------------------------------
# Measured data
# --------------------------------------------------------------------------
@lru_cache(maxsize=1)
def _projection_matrix() -> np.ndarray:
    """(6, 9): TI6 components of the projection of each unit ORTHO9 matrix (linear map)."""
    cols = []
    for k in ORTHO9:
        E = np.zeros((6, 6))
        i, j = VOIGT_INDEX[k]
        E[i, j] = E[j, i] = 1.0
        t = ti_projection(E)
        cols.append([t.C11, t.C33, t.C44, t.C12, t.C13, t.C66])
    return np.array(cols).T


_TI5_TO_6 = np.vstack([np.eye(5), [0.5, 0.0, 0.0, -0.5, 0.0]])


@dataclass(frozen=True)
class Measured:
    """TI data of one point: ti (TI6 -> Pa), C (6, 6) or None, cov6 (6, 6) Pa^2 or None."""

    ti: dict
    C: np.ndarray | None
    cov6: np.ndarray | None
    flags: tuple = ()
    symmetry_defect: float = 0.0


def measured(C, sd=None) -> Measured:
    """Measured TI data from a (6, 6) C, a ProbeResult, or a dict of components.

    sd: per-component standard deviations (Pa): a dict with ORTHO9 keys
    (independent errors of the orthotropic components, propagated through
    the projection), a dict with TI5 keys (independent; C66 follows from
    C11 and C12) or with TI6 keys (six independent), or None.  For a
    ProbeResult its ``error`` is used when ``sd`` is None.
    """
    flags: tuple = ()
    if hasattr(C, "components") and hasattr(C, "C"):          # a ProbeResult
        flags = tuple(C.flags)
        if sd is None:
            sd = C.error
        C = C.C
    if isinstance(C, dict):
        if all(k in C for k in ORTHO9):
            M = Stiffness.from_components({k: C[k] for k in ORTHO9}).voigt
        elif all(k in C for k in TI5):
            M = ti_stiffness(*(float(C[k]) for k in TI5))
        else:
            raise ValueError(f"measured C: a dict needs the keys {ORTHO9} or {TI5}")
        C = M
    C = np.asarray(C, float)
    if C.shape != (6, 6):
        raise ValueError(f"measured C: shape {C.shape}, expected (6, 6)")
    if not np.all(np.isfinite(C)):
        C = np.nan_to_num(C, nan=0.0, posinf=0.0, neginf=0.0)
        flags = flags + ("invalid_input",)
    t = ti_projection(C)
    ti = {"C11": t.C11, "C33": t.C33, "C44": t.C44, "C12": t.C12, "C13": t.C13,
          # directly, not as (C11 - C12)/2 of the rounded constants
          "C66": 0.25 * (0.5 * (C[0, 0] + C[1, 1]) - C[0, 1]) + 0.5 * C[5, 5]}
    cov6 = None
    if sd is not None:
        sd = dict(sd) if not isinstance(sd, dict) else sd
        if all(k in sd for k in ORTHO9):
            P = _projection_matrix()
            v = np.array([float(sd[k]) for k in ORTHO9]) ** 2
            cov6 = P @ np.diag(v) @ P.T
        elif all(k in sd for k in TI6):
            cov6 = np.diag([float(sd[k]) ** 2 for k in TI6])
        elif all(k in sd for k in TI5):
            cov6 = _TI5_TO_6 @ np.diag([float(sd[k]) ** 2 for k in TI5]) @ _TI5_TO_6.T
        else:
            raise ValueError(f"sd: needs the keys {ORTHO9}, {TI6} or {TI5}")
        if not np.any(cov6):
            cov6 = None
    return Measured({k: float(v) for k, v in ti.items()}, C, cov6, flags, float(t.defect))


# --------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class FitResult:
    """Fit of one point.

    params      Kn, Ks (Pa), a20, a40, a20p -> value (all 0 with no_load_bearing)
    measured    TI6 -> Pa (the data);  fitted: TI6 and ORTHO9 -> Pa (model C)
    rel_error   component -> (fitted - measured) / max(|measured|, floor)
                (TI6 and ORTHO9; the ORTHO9 ones against the measured
                orthotropic components)
    residuals   the weighted residuals r_i of the objective (components order)
    objective   sum r_i^2
    exact       True when an exact feasible inverse was found (see module docstring)
    n_exact     number of distinct feasible exact solutions found
    solutions   the exact solutions (tuple of params dicts)
    active      active constraints, e.g. 'a20p=2', 'xi=0 at theta=45.0deg',
                'Ks/Kn<1e-10 (Ks>0)'
    sd          parameter -> standard deviation (same unit as the parameter)
    corr        (5, 5) correlation matrix in PARAM_NAMES order
    cov_theta   (5, 5) covariance of theta = (log Kn, log Ks, a20, a40, a20p)
    uncertainty_source  'measurement', 'residual' or 'none'
    singular_values (5,), condition, rank, identifiable, weak_direction (5,),
                directions (5, k) (see determined_combinations)
    margin_xi   min of 4 pi xi (>= 0);  margin_xip = min of 4 pi xi'
    flags       tuple of strings
    """

    params: dict
    measured: dict
    fitted: dict
    rel_error: dict
    residuals: np.ndarray
    objective: float
    exact: bool
    n_exact: int
    solutions: tuple
    active: tuple
    sd: dict
    corr: np.ndarray
    cov_theta: np.ndarray
    uncertainty_source: str
    singular_values: np.ndarray
    condition: float
    rank: int
    identifiable: bool
    weak_direction: np.ndarray
    margin_xi: float
    margin_xip: float
    flags: tuple
    components: tuple
    n_evaluations: int = 0
    notes: tuple = field(default=())
    #: right singular vectors of the weighted Jacobian in theta (columns, (5, k)), in the
    #: order of singular_values: the parameter combinations the data fix best to worst
    directions: np.ndarray = field(default_factory=lambda: np.zeros((5, 0)))

    @property
    def ti_params(self) -> model.TIParams | None:
        """The parameters as TIParams (None with no_load_bearing)."""
        if not self.params["Kn"] > 0:
            return None
        return model.TIParams(*(self.params[k] for k in PARAM_NAMES))


# --------------------------------------------------------------------------
# Exact inverse: a 1-D root search in a'20
# --------------------------------------------------------------------------
def _svec(S: np.ndarray) -> np.ndarray:
    return np.array([S[i, j] for i, j in _S_IDX])


def _moment_matrix(c: float, method: str) -> np.ndarray:
    """(5, 5) M(c) with M v = (S11, S33, S44, S12, S13), v = (s_n, s_s, a20 s_n,
    a20 s_s, a40 (s_n - s_s)) (module docstring)."""
    base = model.parts(model.TIParams(1.0, 1.0, 0.0, 0.0, c), method)
    pa = model.parts(model.TIParams(1.0, 1.0, 1.0, 0.0, c), method)
    pb = model.parts(model.TIParams(1.0, 1.0, 0.0, 1.0, c), method)
    H0, B0 = base.H, base.G - base.H
    H1, B1 = pa.H - H0, (pa.G - pa.H) - B0
    H2, B2 = pb.H - H0, (pb.G - pb.H) - B0
    # a40 enters only as a40 (s_n - s_s): G = H + B does not depend on a40.
    if not np.allclose(H2, -B2, rtol=1e-12, atol=1e-12 * np.abs(H0).max()):
        raise RuntimeError("gma.model: G depends on a40; the exact inverse assumes it does not")
    return np.stack([_svec(X) for X in (H0, B0, H1, B1, H2)], axis=1)


@lru_cache(maxsize=4)
def _moment_grid(method: str) -> np.ndarray:
    return np.stack([_moment_matrix(float(c), method) for c in _C_GRID])


def _consistency(M: np.ndarray, s: np.ndarray):
    """v (..., 5) solving M v = s, and g = v[2] v[1] - v[3] v[0] (0 iff the a20 of the
    s_n column equals the a20 of the s_s column)."""
    rhs = np.broadcast_to(s, M.shape[:-1])[..., None]
    v = np.linalg.solve(M, rhs)[..., 0]
    return v, v[..., 2] * v[..., 1] - v[..., 3] * v[..., 0]


def _candidate(c: float, s: np.ndarray, scale: float, method: str):
    """(Kn, Ks, a20, a40, c) at a root c of the consistency function, or None."""
    try:
        v, _ = _consistency(_moment_matrix(c, method), s)
    except np.linalg.LinAlgError:
        return None
    sn, ss = v[0], v[1]
    if not (sn > 0 and ss > 0):
        return None
    a = (sn * v[2] + ss * v[3]) / (sn * sn + ss * ss)
    # Kn = Ks: a40 does not enter; take 0 (flagged not identifiable later).
    b = v[4] / (sn - ss) if abs(sn - ss) > 1e-12 * abs(sn) else 0.0
    return (1.0 / (sn * scale), 1.0 / (ss * scale), float(a), float(b), float(c))


def exact_candidates(ti: dict, method: str = "closed") -> list:
    """Real solutions (Kn, Ks, a20, a40, a'20), Kn, Ks > 0, of the five TI equations.

    In S-space: for each a'20 = c, M(c) v = S is a 5x5 linear system; a
    solution needs g(c) = v[2] v[1] - v[3] v[0] = 0 (a20 the same from the s_n
    and the s_s columns).  Roots of g on the grid _C_GRID (sign changes,
    refined by Brent's method).  Feasibility is not checked here.
    """
    try:
        C = ti_stiffness(*(ti[k] for k in TI5))
        if np.linalg.eigvalsh(C).min() <= 0:
            return []
        s = _svec(stiffness_to_compliance(C))
    except np.linalg.LinAlgError:
        return []
    scale = float(np.linalg.norm(s))
    s = s / scale
    try:
        v, g = _consistency(_moment_grid(method), s)
    except np.linalg.LinAlgError:
        return []
    # g at round-off level: |g| against the size of its two terms
    noise = np.abs(g) <= 1e-10 * (np.abs(v[:, 2] * v[:, 1]) + np.abs(v[:, 3] * v[:, 0]) + 1e-300)
    out = []

    def g_at(c):
        return float(_consistency(_moment_matrix(c, method), s)[1])

    if noise.mean() > 0.5:
        # g = 0 along the whole range: a family of solutions (e.g. Kn = Ks, where
        # S depends on a20 and a'20 only through N^-1 F N^-1); a few of them.
        picks = np.flatnonzero(noise)[np.linspace(0, noise.sum() - 1, 6).astype(int)]
        for k in picks:
            cand = _candidate(float(_C_GRID[k]), s, scale, method)
            if cand is not None and all(np.isfinite(cand)):
                out.append(cand)
        return out
    for k in range(len(_C_GRID) - 1):
        g0, g1 = g[k], g[k + 1]
        if g0 == 0.0:
            roots = [_C_GRID[k]]
        elif g0 * g1 < 0 and not (noise[k] and noise[k + 1]):
            try:
                roots = [brentq(g_at, _C_GRID[k], _C_GRID[k + 1], xtol=1e-15, rtol=1e-15)]
            except (ValueError, RuntimeError, np.linalg.LinAlgError):
                roots = []
        else:
            roots = []
        for c in roots:
            cand = _candidate(float(c), s, scale, method)
            if cand is not None and all(np.isfinite(cand)):
                out.append(cand)
    return out


# --------------------------------------------------------------------------
# Start grid (data independent, cached)
# --------------------------------------------------------------------------
_START_RATIOS = 10.0 ** np.arange(-8.0, 1.0)
_START_C = (-0.8, -0.4, 0.0, 0.5, 1.0, 1.5, 1.9)


def _boundary_point(phi: float) -> tuple[float, float]:
    d = np.array([math.cos(phi), math.sin(phi)])
    g = float(ti_gauge(d[0], d[1]))
    return float(d[0] / g), float(d[1] / g)


@lru_cache(maxsize=1)
def _start_fabrics():
    pts = [(0.0, 0.0)]
    for r in (0.5, 0.9):
        for k in range(8):
            a, b = _boundary_point(2 * math.pi * k / 8 + 0.3)
            pts.append((r * a, r * b))
    return tuple(pts)


@lru_cache(maxsize=4)
def _start_grid(method: str):
    """theta (K, 5) with Kn = 1 and the model's TI6 components (K, 6) there."""
    th, comps = [], []
    for t in _START_RATIOS:
        for a, b in _start_fabrics():
            for c in _START_C:
                theta = np.array([0.0, math.log(t), a, b, c])
                th.append(theta)
                comps.append(_components(model_stiffness(theta, method), TI6))
    return np.array(th), np.array(comps)


# --------------------------------------------------------------------------
# The local solves
# --------------------------------------------------------------------------
class _Problem:
    def __init__(self, data: np.ndarray, w: np.ndarray, names, method):
        self.d, self.w, self.names, self.method = data, w, tuple(names), method
        self.nfev = 0

    def resid_theta(self, theta):
        self.nfev += 1
        f = _components(model_stiffness(theta, self.method), self.names)
        return self.w * (f - self.d)

    # interior: y = (log Kn, rho, z1, z2, c)
    @staticmethod
    def theta_from_y(y):
        a, b = ti_fabric_from_free(y[2:4])
        return np.array([y[0], y[0] + y[1], a, b, y[4]])

    @staticmethod
    def y_from_theta(theta):
        a, b = theta[2], theta[3]
        g = float(ti_gauge(a, b))
        if g >= 1.0 - 1e-9:
            a, b = (a, b) if g == 0 else (a * (1 - 1e-6) / g, b * (1 - 1e-6) / g)
        z = ti_free_from_fabric(a, b)
        rho = float(np.clip(theta[1] - theta[0], RHO_BOUNDS[0] + 1e-9, RHO_BOUNDS[1] - 1e-9))
        c = float(np.clip(theta[4], A20P_BOUNDS[0] + 1e-9, A20P_BOUNDS[1] - 1e-9))
        return np.array([theta[0], rho, z[0], z[1], c])

    # stage 1 (loose, unconstrained Levenberg-Marquardt): every variable mapped
    # smoothly onto its open interval, z as in the interior map
    _RHO_MID = 0.5 * (RHO_BOUNDS[0] + RHO_BOUNDS[1])
    _RHO_HALF = 0.5 * (RHO_BOUNDS[1] - RHO_BOUNDS[0])
    _C_MID = 0.5 * (A20P_BOUNDS[0] + A20P_BOUNDS[1])
    _C_HALF = 0.5 * (A20P_BOUNDS[1] - A20P_BOUNDS[0])

    def _theta_from_u(self, u):
        a, b = ti_fabric_from_free(u[2:4])
        rho = self._RHO_MID + self._RHO_HALF * math.tanh(u[1])
        return np.array([u[0], u[0] + rho, a, b, self._C_MID + self._C_HALF * math.tanh(u[4])])

    def solve_rough(self, theta0, max_nfev: int = 12):
        """A few Levenberg-Marquardt steps from theta0 (the search stage; MINPACK counts
        max_nfev in iterations of about n + 1 evaluations)."""
        y = self.y_from_theta(theta0)
        u0 = np.array([y[0], math.atanh((y[1] - self._RHO_MID) / self._RHO_HALF), y[2], y[3],
                       math.atanh((y[4] - self._C_MID) / self._C_HALF)])
        res = least_squares(lambda u: self.resid_theta(self._theta_from_u(u)), u0, method="lm",
                            xtol=1e-8, ftol=1e-8, gtol=1e-8, max_nfev=max_nfev)
        return self._theta_from_u(res.x), float(res.cost * 2.0)

    def solve_interior(self, theta0, tol: float = 1e-13, max_nfev: int = 100):
        y0 = self.y_from_theta(theta0)
        k_lo, k_hi = self.k_bounds()
        y0[0] = min(max(y0[0], k_lo + 1e-9), k_hi - 1e-9)
        lo = [k_lo, RHO_BOUNDS[0], -np.inf, -np.inf, A20P_BOUNDS[0]]
        hi = [k_hi, RHO_BOUNDS[1], np.inf, np.inf, A20P_BOUNDS[1]]
        res = least_squares(lambda y: self.resid_theta(self.theta_from_y(y)), y0,
                            bounds=(lo, hi), method="trf", x_scale=1.0,
                            xtol=tol, ftol=tol, gtol=tol, max_nfev=max_nfev)
        theta = self.theta_from_y(res.x)
        return theta, float(res.cost * 2.0)

    def _solve_face(self, theta0, fabric, y_fab0, fab_lo, fab_hi):
        """(log Kn, rho, *fabric variables, c) with (a20, a40) = fabric(y_fab)."""
        nf = len(y_fab0)

        def th(y):
            a, b = fabric(y[2:2 + nf])
            return np.array([y[0], y[0] + y[1], a, b, y[2 + nf]])

        rho = float(np.clip(theta0[1] - theta0[0], RHO_BOUNDS[0] + 1e-9, RHO_BOUNDS[1] - 1e-9))
        c = float(np.clip(theta0[4], A20P_BOUNDS[0] + 1e-9, A20P_BOUNDS[1] - 1e-9))
        k_lo, k_hi = self.k_bounds()
        y0 = np.array([min(max(theta0[0], k_lo + 1e-9), k_hi - 1e-9), rho, *y_fab0, c])
        lo = [k_lo, RHO_BOUNDS[0], *fab_lo, A20P_BOUNDS[0]]
        hi = [k_hi, RHO_BOUNDS[1], *fab_hi, A20P_BOUNDS[1]]
        res = least_squares(lambda y: self.resid_theta(th(y)), y0, bounds=(lo, hi),
                            method="trf", xtol=1e-13, ftol=1e-13, gtol=1e-13, max_nfev=60)
        return th(res.x), float(res.cost * 2.0)

    def solve_boundary(self, theta0):
        """On the boundary of F: (a20, a40) = d(phi) / g(d(phi))."""
        phi0 = math.atan2(theta0[3], theta0[2])
        return self._solve_face(theta0, lambda y: _boundary_point(y[0]), [phi0],
                                [phi0 - math.pi], [phi0 + math.pi])

    def solve_corner(self, theta0):
        """At the corner of F (xi = 0 at the poles and on the equator)."""
        return self._solve_face(theta0, lambda y: TI_CORNER, [], [], [])

    def k_bounds(self):
        """log K range: e^+-60 around the data scale (C is proportional to the K's)."""
        k0 = math.log(float(np.max(np.abs(self.d))))
        return k0 - 60.0, k0 + 60.0

    def polish_free(self, theta0):
        """Least squares in theta, only the model's domain as bounds (exact solutions)."""
        k_lo, k_hi = self.k_bounds()
        lo = [k_lo, k_lo, -50.0, -50.0, -2.4]
        hi = [k_hi, k_hi, 50.0, 50.0, 4.9]
        x0 = np.clip(np.asarray(theta0, float), np.add(lo, 1e-9), np.subtract(hi, 1e-9))
        res = least_squares(self.resid_theta, x0, bounds=(lo, hi), method="trf",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=300)
        return res.x, float(res.cost * 2.0)


def _is_exact(theta, d6: np.ndarray, big: float, method: str) -> bool:
    """All six TI components matched to EXACT_TOL relative (EXACT_FLOOR of the largest
    as the scale of a component that is zero but for round-off)."""
    f = _components(model_stiffness(theta, method), TI6)
    return bool(np.max(np.abs(f - d6) / np.maximum(np.abs(d6), EXACT_FLOOR * big)) < EXACT_TOL)


def _feasible_theta(theta, tol=FEAS_TOL):
    a, b, c = theta[2], theta[3], theta[4]
    ok = (ti_min(a, b) >= -tol and A20P_BOUNDS[0] - tol <= c <= A20P_BOUNDS[1] + tol
          and RHO_BOUNDS[0] <= theta[1] - theta[0] <= RHO_BOUNDS[1])
    return bool(ok)


def _project_theta(theta):
    """Onto the closed feasible set: c clipped, (a20, a40) radially onto F."""
    t = np.array(theta, float)
    t[4] = min(max(t[4], A20P_BOUNDS[0]), A20P_BOUNDS[1])
    g = float(ti_gauge(t[2], t[3]))
    if g > 1.0:
        t[2] /= g
        t[3] /= g
    return t


def _active(theta) -> tuple[list[str], list[np.ndarray]]:
    """Active constraints (names, gradients in theta) at theta."""
    names, grads = [], []
    a, b, c = theta[2], theta[3], theta[4]
    if abs(c - A20P_BOUNDS[0]) < ACTIVE_TOL:
        names.append(f"a20p={A20P_BOUNDS[0]:g}")
        grads.append(np.eye(5)[4])
    if abs(c - A20P_BOUNDS[1]) < ACTIVE_TOL:
        names.append(f"a20p={A20P_BOUNDS[1]:g}")
        grads.append(np.eye(5)[4])
    m = float(ti_min(a, b))
    if m < ACTIVE_TOL:
        f = lambda u: 1.0 + a * (3 * u - 1) / 2 + b * (35 * u * u - 30 * u + 3) / 8
        us = [float(ti_argmin(a, b))]
        for u in (0.0, 1.0):                                  # ties at the corner
            if abs(u - us[0]) > 1e-6 and f(u) < ACTIVE_TOL:
                us.append(u)
        for u in us:
            names.append(f"xi=0 at theta={math.degrees(math.acos(math.sqrt(u))):.1f}deg")
            grads.append(np.array([0, 0, (3 * u - 1) / 2, (35 * u * u - 30 * u + 3) / 8, 0.0]))
    rho = theta[1] - theta[0]
    if rho < math.log(RATIO_ACTIVE):
        names.append(f"Ks/Kn<{RATIO_ACTIVE:g} (Ks>0)")
        grads.append(np.array([-1.0, 1.0, 0, 0, 0]))
    if abs(rho - RHO_BOUNDS[1]) < 1e-6:
        names.append(f"Ks/Kn={RATIO_BOUNDS[1]:g}")
        grads.append(np.array([-1.0, 1.0, 0, 0, 0]))
    return names, grads


def _jacobian(prob: _Problem, theta) -> np.ndarray:
    cols = []
    for k in range(5):
        e = np.zeros(5)
        e[k] = _FD_STEP
        cols.append((prob.resid_theta(theta + e) - prob.resid_theta(theta - e)) / (2 * _FD_STEP))
    return np.stack(cols, axis=1)


def _weights(d: np.ndarray, names, weights, cov6, rel_floor) -> np.ndarray:
    big = float(np.max(np.abs(d)))
    if isinstance(weights, str):
        if weights == "relative":
            return 1.0 / np.maximum(np.abs(d), rel_floor * big)
        if weights == "absolute":
            return np.full(len(d), 1.0 / big)
        if weights == "sd":
            if cov6 is None:
                raise ValueError("weights='sd' needs sd")
            idx = [TI6.index(k) for k in names]
            sd = np.sqrt(np.diag(cov6)[idx])
            return 1.0 / np.maximum(sd, rel_floor * big)
        raise ValueError(f"weights={weights!r}: 'relative', 'absolute', 'sd' or user weights")
    if isinstance(weights, dict):
        w = np.array([float(weights[k]) for k in names])
    else:
        w = np.asarray(weights, float)
    if w.shape != (len(names),) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"user weights: {len(names)} non-negative values, one per component")
    return w


# --------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------
def _exact_inverse(meas: Measured, method: str, rel_floor: float, big: float):
    """(exact solutions, infeasible candidates, notes, evaluations) of step 1 of the module
    docstring: the feasible roots that match all six TI components, at most MAX_EXACT; the
    infeasible ones become starts of the multi-start search."""
    d6 = np.array([meas.ti[k] for k in TI6])
    ex = _Problem(np.array([meas.ti[k] for k in TI6]),
                  1.0 / np.maximum(np.abs([meas.ti[k] for k in TI6]), rel_floor * big),
                  TI6, method)
    exact_sols, infeasible, notes = [], [], []
    for cand in exact_candidates(meas.ti, method):
        th0 = theta_from_params(cand)
        if not _feasible_theta(th0, tol=1e-3):
            infeasible.append(th0)             # clearly outside: only a start
            continue
        try:
            th, _ = ex.polish_free(th0)
        except (ValueError, OverflowError, np.linalg.LinAlgError):
            continue
        if not np.all(np.isfinite(th)):
            continue
        if _is_exact(th, d6, big, method) and _feasible_theta(th):
            th = _project_theta(th)
            if _is_exact(th, d6, big, method):
                if not any(np.allclose(th, s, rtol=1e-6, atol=1e-6) for s in exact_sols):
                    exact_sols.append(th)
                if len(exact_sols) >= MAX_EXACT:
                    notes.append(f"stopped after {MAX_EXACT} exact solutions")
                    break
                continue
        infeasible.append(th)
    return exact_sols, infeasible, notes, ex.nfev


def _free_directions(grads) -> np.ndarray:
    """(5, k) orthonormal basis of the theta directions the active constraints leave free."""
    if not grads:
        return np.eye(5)
    _, sg, vg = np.linalg.svd(np.array(grads))
    r_g = int(np.sum(sg > 1e-12))
    return vg[r_g:].T


@dataclass(frozen=True)
class _Uncertainty:
    """What the Jacobian at the optimum says (module docstring, Uncertainty and
    Identifiability), in the free directions of the active constraints."""

    singular_values: np.ndarray
    weak_direction: np.ndarray
    rank: int
    condition: float
    identifiable: bool
    directions: np.ndarray
    cov_theta: np.ndarray
    source: str


def _identifiability(JT: np.ndarray, T: np.ndarray):
    """(singular values, weak direction, rank, condition, Vt) of the restricted Jacobian."""
    if not T.shape[1]:
        return np.zeros(0), np.zeros(5), 0, 1.0, np.zeros((0, 0))
    _, sv, Vt = np.linalg.svd(JT)
    weak = T @ Vt[-1]
    rank = int(np.sum(sv > 1e-10 * sv[0])) if sv[0] > 0 else 0
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    return sv, weak, rank, cond, Vt


def _parameter_covariance(JT, T, meas: Measured, names, w, exact: bool, res_final):
    """(cov_theta (5, 5), source): sandwich with measurement errors, else the residual
    variance of an inexact over-determined fit, else zero ('none')."""
    if T.shape[1] == 0:
        return np.zeros((5, 5)), "none"
    A = np.linalg.pinv(JT, rcond=1e-12)
    source = "none"
    if meas.cov6 is not None:
        idx = [TI6.index(k) for k in names]
        Sd = meas.cov6[np.ix_(idx, idx)]
        cov_eta = A @ (w[:, None] * Sd * w[None, :]) @ A.T
        source = "measurement"
    elif len(names) > T.shape[1] and not exact and np.any(res_final):
        s2 = float(res_final @ res_final) / (len(names) - T.shape[1])
        cov_eta = s2 * A @ A.T
        source = "residual"
    else:
        cov_eta = np.zeros((T.shape[1], T.shape[1]))
    return T @ cov_eta @ T.T, source


def _uncertainty(prob: _Problem, theta, grads, meas: Measured, names, w, exact: bool,
                 res_final, flags: list) -> _Uncertainty:
    """Identifiability and covariance at ``theta``; adds their flags to ``flags``."""
    T = _free_directions(grads)
    JT = _jacobian(prob, theta) @ T
    sv, weak, rank, cond, Vt = _identifiability(JT, T)
    identifiable = bool(rank == T.shape[1] and cond < IDENT_COND)
    directions = T @ Vt.T if T.shape[1] else np.zeros((5, 0))
    if not identifiable:
        flags.append("not_identifiable")
    if rank < T.shape[1] and "non_unique" not in flags:
        # a rank-deficient Jacobian at an exact fit is a family of exact solutions (Kn = Ks
        # with any fabric: a40 drops out), whatever the root search returned
        flags.append("non_unique")
    elif cond > WEAK_COND:
        flags.append("weakly_identifiable")
    cov_theta, source = _parameter_covariance(JT, T, meas, names, w, exact, res_final)
    if source == "none":
        flags.append("no_uncertainty")
    return _Uncertainty(sv, weak, rank, cond, identifiable, directions, cov_theta, source)


def _parameter_statistics(p: model.TIParams, cov_theta: np.ndarray):
    """(sd per parameter, correlation matrix) from the covariance in theta."""
    sd_theta = np.sqrt(np.clip(np.diag(cov_theta), 0, None))
    sd_out = {"Kn": p.Kn * sd_theta[0], "Ks": p.Ks * sd_theta[1], "a20": sd_theta[2],
              "a40": sd_theta[3], "a20p": sd_theta[4]}
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = cov_theta / np.outer(sd_theta, sd_theta)
    corr = np.where(np.outer(sd_theta, sd_theta) > 0, corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    return sd_out, corr


def _fitted_and_errors(theta, meas: Measured, method: str, floor: float):
    """(fitted, rel_error) of the model at ``theta``: the ORTHO9 and TI6 components, and
    (fit - measured) / max(|measured|, floor) against the measured C (ORTHO9) and its TI
    projection (``ti_`` keys)."""
    Cfit = Stiffness(model_stiffness(theta, method))
    fitted = Cfit.components(ORTHO9)
    fitted_ti = Cfit.components(TI6)
    rel_err = {k: (fitted_ti[k] - meas.ti[k]) / max(abs(meas.ti[k]), floor) for k in TI6}
    mv = Stiffness(meas.C).components(ORTHO9)
    rel_err_o = {k: (fitted[k] - mv[k]) / max(abs(mv[k]), floor) for k in ORTHO9}
    return ({**fitted, **fitted_ti},
            {**rel_err_o, **{f"ti_{k}": v for k, v in rel_err.items()}})


def fit(C, *, sd=None, components=TI6, weights="relative", method: str = "closed",
        n_starts: int = 4, rel_floor: float = REL_FLOOR, zero_floor: float = ZERO_FLOOR,
        exact_inverse: bool = True) -> FitResult:
    """Fit (Kn, Ks, a20, a40, a20p) to a measured stiffness (see the module docstring).

    C          (6, 6) Voigt stiffness (Pa), a ProbeResult or a dict of components
    sd         per-component measurement errors (Pa), see :func:`measured`
    components data components (subset of TI6, at least 5 for identifiability)
    weights    'relative' | 'absolute' | 'sd' | dict or sequence of weights (1/Pa)
    method     gma.model method, 'closed' (default) or 'quadrature'
    n_starts   refined starts of the multi-start search
    """
    names = tuple(components)
    if not set(names) <= set(TI6) or len(set(names)) != len(names):
        raise ValueError(f"components: distinct names from {TI6}")
    meas = measured(C, sd)
    flags = [f for f in meas.flags if f != "no_load_bearing"]
    d = np.array([meas.ti[k] for k in names])
    big = float(np.max(np.abs([meas.ti[k] for k in TI5])))
    if "no_load_bearing" in meas.flags or not big > zero_floor or "invalid_input" in flags:
        return _empty(meas, names, ["no_load_bearing"] + flags)
    w = _weights(d, names, weights, meas.cov6, rel_floor)
    prob = _Problem(d, w, names, method)
    notes = []

    exact_sols, infeasible = [], []
    if exact_inverse:
        exact_sols, infeasible, ex_notes, ex_nfev = _exact_inverse(meas, method, rel_floor, big)
        notes += ex_notes
        prob.nfev += ex_nfev
    if exact_sols:
        # among several exact solutions: the one with the smallest objective
        costs = [float(np.sum(prob.resid_theta(t) ** 2)) for t in exact_sols]
        theta = exact_sols[int(np.argmin(costs))]
        if len(exact_sols) > 1:
            flags.append("non_unique")
            notes.append(f"{len(exact_sols)} feasible exact solutions")
    else:
        theta, cost = _multistart(prob, meas, names, w, d, infeasible, n_starts, method)
        if cost >= float(np.sum((w * d) ** 2)) * (1.0 - 1e-9):
            # no positive model beats C = 0: the infimum is Kn -> 0, not a fit
            return _empty(meas, names, ["no_positive_fit"] + flags, rel_floor * big)
    if np.linalg.eigvalsh(ti_stiffness(*(meas.ti[k] for k in TI5))).min() <= 0:
        flags.append("measured_not_positive_definite")

    res_final = prob.resid_theta(theta)
    d6 = np.array([meas.ti[k] for k in TI6])
    exact = bool(exact_sols) or _is_exact(theta, d6, big, method)
    active, grads = _active(theta)
    if active:
        flags.append("constraint_active")
    unc = _uncertainty(prob, theta, grads, meas, names, w, exact, res_final, flags)
    p = params_from_theta(theta)
    sd_out, corr = _parameter_statistics(p, unc.cov_theta)
    fitted, rel_error = _fitted_and_errors(theta, meas, method, rel_floor * big)
    return FitResult(
        params=dict(zip(PARAM_NAMES, (p.Kn, p.Ks, p.a20, p.a40, p.a20p))),
        measured=dict(meas.ti), fitted=fitted, rel_error=rel_error,
        residuals=res_final, objective=float(res_final @ res_final), exact=exact,
        n_exact=len(exact_sols),
        solutions=tuple(dict(zip(PARAM_NAMES, params_from_theta(t).as_array()))
                        for t in exact_sols),
        active=tuple(active), sd=sd_out, corr=corr, cov_theta=unc.cov_theta,
        uncertainty_source=unc.source, singular_values=unc.singular_values,
        condition=unc.condition, rank=unc.rank, identifiable=unc.identifiable,
        weak_direction=unc.weak_direction, directions=unc.directions,
        margin_xi=float(ti_min(p.a20, p.a40)),
        margin_xip=float(1.0 + min(p.a20p, -0.5 * p.a20p)), flags=tuple(flags),
        components=names, n_evaluations=prob.nfev, notes=tuple(notes))


def _start_points(names, w, d, infeasible, n_starts: int, method: str) -> list:
    """The starts of the multi-start search: the best distinct grid shapes at their best Kn,
    then the projected infeasible exact candidates."""
    th_grid, comp_grid = _start_grid(method)
    idx = [TI6.index(k) for k in names]
    F = comp_grid[:, idx]                                  # model at Kn = 1
    num = (F * (w * w * d)).sum(axis=1)
    den = (F * F * (w * w)).sum(axis=1)
    kn = np.where(num > 0, num / den, 0.0)
    cost = ((w * (kn[:, None] * F - d)) ** 2).sum(axis=1)
    order = np.argsort(cost)
    starts = []

    def add(k, kn_k):
        th = th_grid[k].copy()
        th[0] = math.log(kn_k)
        th[1] += th[0]
        # distinct fabric / a'20 / ratio
        if not any(np.linalg.norm(th[1:] - th[0] - (s[1:] - s[0])) < 1e-9 for s in starts):
            starts.append(th)

    for k in order:
        if len(starts) >= n_starts:
            break
        if kn[k] > 0:
            add(k, kn[k])
    if len(starts) < n_starts:
        # C = 0 beats every grid shape (the data are far from positive definite):
        # the shapes closest to a positive Kn, at the data's scale
        scale = math.sqrt(float(np.sum((w * d) ** 2)))
        for k in np.argsort(-num / np.sqrt(den)):
            if len(starts) >= n_starts:
                break
            add(k, scale / math.sqrt(den[k]))
    for th in infeasible:
        starts.append(_project_theta(th))
    return starts


_SOLVE_ERRORS = (ValueError, OverflowError, np.linalg.LinAlgError)


def _best_rough(prob: _Problem, starts):
    """Stage 1: every start, loosely; the best (theta, cost)."""
    best, best_cost = None, math.inf
    for th0 in starts:
        try:
            th, c = prob.solve_rough(th0)
        except _SOLVE_ERRORS:
            continue
        if c < best_cost:
            best, best_cost = th, c
    if best is None:                                     # pragma: no cover - defensive
        best = starts[0] if starts else np.array([0.0, 0.0, 0.0, 0.0, 0.0])
        best_cost = float(np.sum(prob.resid_theta(best) ** 2))
    return best, best_cost


def _refine(prob: _Problem, rough, rough_cost):
    """Stage 2: the best start tightly, and near the boundary of F the optimum on the
    boundary itself and at the corner; the lowest cost wins."""
    best, best_cost = rough, rough_cost
    try:
        th, c = prob.solve_interior(rough, max_nfev=60)
        if c <= best_cost:
            best, best_cost = th, c
    except _SOLVE_ERRORS:
        pass
    if float(ti_min(best[2], best[3])) < 1e-2:
        faces = [prob.solve_boundary]
        if math.hypot(best[2] - TI_CORNER[0], best[3] - TI_CORNER[1]) < 0.2:
            faces.append(prob.solve_corner)
        for solve in faces:
            try:
                thb, cb = solve(rough if ti_min(rough[2], rough[3]) < 1e-2 else best)
                if cb <= best_cost:
                    best, best_cost = thb, cb
            except _SOLVE_ERRORS:
                pass
    return best, best_cost


def _snap_to_bounds(prob: _Problem, best, best_cost):
    """a'20 and Ks/Kn within 1e-7 of a bound put on it, when that costs nothing."""
    snapped = best.copy()
    for bound in A20P_BOUNDS:
        if abs(snapped[4] - bound) < 1e-7:
            snapped[4] = bound
    rho = snapped[1] - snapped[0]
    for bound in RHO_BOUNDS:
        if abs(rho - bound) < 1e-7:
            snapped[1] = snapped[0] + bound
    c_snap = float(np.sum(prob.resid_theta(snapped) ** 2))
    if c_snap <= best_cost * (1 + 1e-9) + 1e-300:
        return snapped, c_snap
    return best, best_cost


def _multistart(prob: _Problem, meas: Measured, names, w, d, infeasible, n_starts, method):
    """Step 2 of the module docstring: (theta, cost) of the best refined start."""
    starts = _start_points(names, w, d, infeasible, n_starts, method)
    rough, rough_cost = _best_rough(prob, starts)
    best, best_cost = _refine(prob, rough, rough_cost)
    return _snap_to_bounds(prob, best, best_cost)


def _empty(meas: Measured, names, flags, floor: float | None = None) -> FitResult:
    """All parameters 0 (no load-bearing network, or no positive fit): fitted C = 0;
    rel_error -1 per component when ``floor`` is given (the scale floor), else 0."""
    z = {k: 0.0 for k in PARAM_NAMES}
    fitted = {k: 0.0 for k in ORTHO9 + TI6}
    if floor is None:
        rel = {k: 0.0 for k in ORTHO9}
        rel.update({f"ti_{k}": 0.0 for k in TI6})
    else:
        mv = Stiffness(meas.C).components(ORTHO9)
        rel = {k: -mv[k] / max(abs(mv[k]), floor) for k in ORTHO9}
        rel.update({f"ti_{k}": -meas.ti[k] / max(abs(meas.ti[k]), floor) for k in TI6})
    return FitResult(
        params=z, measured=dict(meas.ti), fitted=fitted, rel_error=rel,
        residuals=np.zeros(len(names)), objective=0.0, exact=False, n_exact=0, solutions=(),
        active=(), sd=dict(z), corr=np.eye(5), cov_theta=np.zeros((5, 5)),
        uncertainty_source="none", singular_values=np.zeros(5), condition=0.0, rank=0,
        identifiable=False, weak_direction=np.zeros(5), margin_xi=1.0, margin_xip=1.0,
        flags=tuple(dict.fromkeys(flags)), components=tuple(names))


# --------------------------------------------------------------------------
# What C determines
# --------------------------------------------------------------------------
#: The question the report answers per point: which parameter combinations does C known to
#: DATA_REL_ERROR (independent, per component) fix to TARGET_ERROR (in theta units: a
#: relative error for log Kn and log Ks, an absolute one for a20, a40, a'20)?
DATA_REL_ERROR = 0.01
TARGET_ERROR = 0.10


def determined_combinations(res: FitResult, data_rel_error: float = DATA_REL_ERROR,
                            target: float = TARGET_ERROR) -> list[dict]:
    """The parameter combinations of a relative-weights fit, best determined first.

    Each: ``direction`` (5,) unit vector in theta = (log Kn, log Ks, a20, a40, a'20),
    ``sd`` = data_rel_error / singular value (the sd of that combination when every datum
    carries an independent relative error data_rel_error; the Jacobian of the inverse map is
    V S^-1 U^T), ``fixed`` = sd <= target, and ``text`` (e.g. '0.71 a20 - 0.70 a40').
    Combinations beyond the rank have sd inf.
    """
    out = []
    sv = np.asarray(res.singular_values, float)
    D = np.asarray(res.directions, float)
    for k in range(D.shape[1]):
        v = D[:, k] / max(float(np.linalg.norm(D[:, k])), 1e-300)
        v = v if v[int(np.argmax(np.abs(v)))] > 0 else -v
        s = float(sv[k]) if k < len(sv) else 0.0
        sd = data_rel_error / s if s > 1e-10 * max(float(sv[0]) if len(sv) else 0.0, 1e-300) \
            else math.inf
        terms = [f"{c:+.2f} {n}" for c, n in zip(v, THETA_NAMES) if abs(c) >= 0.05]
        out.append({"direction": v, "sd": sd, "fixed": bool(sd <= target),
                    "text": " ".join(terms).lstrip("+")})
    return out
