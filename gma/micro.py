r"""GMA parameters measured directly from a contact list (no fitting).

Input: a dict of numpy arrays, one entry per contact (Nc contacts)::

    id1, id2   (Nc,) int     particle ids; walls are -1..-6 (gma.conventions)
    branch     (Nc, 3) m     centre of id1 to centre of id2 (wall: centre to wall foot)
    normal     (Nc, 3)       unit contact normal
    overlap    (Nc,) m
    kn         (Nc,) N/m     tangent normal stiffness dF/dgamma
    fn         (Nc,) N       normal force
    is_wall    (Nc,) bool

Directions are n = l/|l| from the branch vector (for spheres and walls this is
the contact normal); ``normal``, ``overlap``, ``fn``, ``id1``, ``id2`` are
not needed by the estimates.

Which contacts count: particle-particle contacts with kn > 0 (walls are
excluded unless ``include_walls=True``; contacts with kn <= 0 carry no force
and would have infinite compliance, they are dropped and counted in
``n_dropped``).

Estimators (L = l^2 rho_c, s_n = 1/kn, w = |l|^2, w_s = s_n |l|^2)::

    N_ij      = (1/V) sum l_i l_j                              (1/m)
    l2rho_c   = L = (1/V) sum |l|^2 = mean|l|^2 Nc / V = tr N  (1/m)
    a20p      = (15 N33 / tr N - 5) / 2  = 5 E_w[P2(n3)]
    a20, a40  = (2k+1) E_{w_s}[P_k(n3)], k = 2, 4
    Kn        = L k_n,  k_n = sum w / sum w s_n  (|l|^2-weighted harmonic mean of kn)
    C_affine  = (1/V) sum kn |l|^2 n_i n_j n_k n_l             (Pa)

a'20 inverts Eq. (Nij-trans) through N33 / tr N.  The ratio route
a'20 = 5 (r - 1)/(r + 2), r = N33 / ((N11 + N22)/2), gives the same number
identically, because tr N = L exactly for the contact sum; both are the
Legendre moment 5 E_w[P2].  Even Legendre moments are insensitive to the
sign of n, so counting each contact once is the same as counting +n and -n.

Kn: the static-constraint compliance averages s_n |l|^2, so with
L s_n_avg = (1/V) sum s_n |l|^2 the model's Kn = L / s_n_avg is L times the
|l|^2-weighted harmonic mean of kn (the plain harmonic mean when |l| is
constant).  No Ks is estimated: the Hertz contacts here are frictionless.

C_affine is the kinematic (Voigt-bound) stiffness of normal springs under
the affine displacement l -> (I + eps) l: material term only (no initial
stress / geometric term f_n (I - n n)/|l|), and only normal stiffness.

Standard errors (``*_se``) use the Kish effective sample size of the weights.
"""
from __future__ import annotations

import math

import numpy as np

from gma.conventions import VOIGT_LABELS, VOIGT_ORDER
from gma.distribution import estimate_fabric
from gma.tensors import ti_projection

REQUIRED_KEYS = ("branch", "kn", "is_wall")


def affine_stiffness(branch: np.ndarray, kn: np.ndarray, volume: float) -> np.ndarray:
    """(6,6) affine stiffness (Pa): C_ijkl = (1/V) sum kn |l|^2 n_i n_j n_k n_l.

    ``branch`` (Nc, 3) m, ``kn`` (Nc,) N/m, ``volume`` m^3.
    """
    l = np.asarray(branch, dtype=float)
    kn = np.asarray(kn, dtype=float)
    length2 = np.sum(l * l, axis=1)
    n = l / np.sqrt(length2)[:, None]
    nv = np.stack([n[:, i] * n[:, j] for i, j in VOIGT_ORDER], axis=1)  # (Nc, 6)
    return (nv * (kn * length2)[:, None]).T @ nv / float(volume)


def select(contacts: dict, include_walls: bool = False) -> np.ndarray:
    """(Nc,) bool mask of the contacts the estimates use (see module docstring)."""
    for key in REQUIRED_KEYS:
        if key not in contacts:
            raise KeyError(f"contact list lacks {key!r}")
    kn = np.asarray(contacts["kn"], dtype=float)
    mask = kn > 0
    if not include_walls:
        mask &= ~np.asarray(contacts["is_wall"], dtype=bool)
    return mask


def estimate(contacts: dict, volume: float, include_walls: bool = False) -> dict[str, float]:
    """Flat dict of floats (one CSV row, names without prefix) estimated from ``contacts``.

    ``volume`` (m^3) is the reference volume V.  Keys: n_contacts, n_dropped,
    n_wall_contacts, l2rho_c (1/m), mean_l2 (m^2), N11..N12 (1/m, Voigt order),
    a20p (from N), a20p_se, a20, a20_se, a40, a40_se, kn_hmean (N/m), Kn (Pa),
    C11_affine .. C12_affine (the 21 upper-triangle entries, Pa, as
    ``C<IJ>_affine`` with I, J Voigt indices 1..6) and affine_ti_defect (the
    relative TI symmetry defect of C_affine, gma.tensors.ti_projection).
    With no usable contact every estimate is NaN.
    """
    volume = float(volume)
    if not volume > 0:
        raise ValueError(f"volume must be positive, got {volume}")
    mask = select(contacts, include_walls)
    is_wall = np.asarray(contacts["is_wall"], dtype=bool)
    out: dict[str, float] = {
        "n_contacts": float(mask.sum()),
        "n_dropped": float(np.sum(~mask & (include_walls | ~is_wall))),
        "n_wall_contacts": float(is_wall.sum()),
    }
    names = (["l2rho_c", "mean_l2"] + [f"N{lab}" for lab in VOIGT_LABELS]
             + ["a20p", "a20p_se", "a20", "a20_se", "a40", "a40_se", "kn_hmean", "Kn"]
             + [f"C{i + 1}{j + 1}_affine" for i in range(6) for j in range(i, 6)]
             + ["affine_ti_defect"])
    if not mask.any():
        out.update({k: math.nan for k in names})
        return out
    l = np.asarray(contacts["branch"], dtype=float)[mask]
    kn = np.asarray(contacts["kn"], dtype=float)[mask]
    length2 = np.sum(l * l, axis=1)
    n = l / np.sqrt(length2)[:, None]
    nmat = l.T @ l / volume
    l2rho_c = float(length2.sum() / volume)
    out["l2rho_c"] = l2rho_c
    out["mean_l2"] = float(length2.mean())
    for lab, (i, j) in zip(VOIGT_LABELS, VOIGT_ORDER):
        out[f"N{lab}"] = float(nmat[i, j])
    fab_p, err_p = estimate_fabric(n, length2, kmax=2)
    # a20p = 5 E_w[P2] = (15 N33 / tr N - 5) / 2, identically (see module docstring)
    out["a20p"] = float(7.5 * nmat[2, 2] / np.trace(nmat) - 2.5)
    out["a20p_se"] = float(err_p[(2, 0)])
    s_n = 1.0 / kn
    fab, err = estimate_fabric(n, s_n * length2, kmax=4)
    out["a20"], out["a20_se"] = float(fab.a[(2, 0)]), float(err[(2, 0)])
    out["a40"], out["a40_se"] = float(fab.a[(4, 0)]), float(err[(4, 0)])
    kn_h = float(length2.sum() / np.sum(s_n * length2))
    out["kn_hmean"] = kn_h
    out["Kn"] = l2rho_c * kn_h
    c_aff = affine_stiffness(l, kn, volume)
    for i in range(6):
        for j in range(i, 6):
            out[f"C{i + 1}{j + 1}_affine"] = float(c_aff[i, j])
    out["affine_ti_defect"] = ti_projection(c_aff).defect
    return out


def synthetic_contacts(params, n_contacts: int, rng: np.random.Generator,
                       l_mean: float = 1.0e-3, l_spread: float = 0.1,
                       volume: float | None = None) -> tuple[dict, float]:
    """A contact list drawn from known TI GMA parameters, and its volume (m^3).

    ``params`` is a :class:`gma.model.TIParams` with a'20 strictly inside
    (-1, 2).  Directions are drawn from xi' (rejection sampling), |l| uniform
    in l_mean (1 +- l_spread) independently of direction, so the
    |l|^2-weighted direction density is xi'.  Each contact gets
    ``s_n = (L / Kn) xi(n) / xi'(n)``, so the s_n |l|^2-weighted density is xi
    and (1/V) sum s_n |l|^2 = L^2 / Kn in expectation (L = l^2 rho_c).  The
    default volume makes the contact density 6 contacts per (2 l_mean)^3.
    Contacts are particle-particle (ids >= 0); overlap and fn follow Hertz,
    fn = (2/3) kn overlap, for an arbitrary 1 um mean overlap.
    """
    from gma.distribution import sample_directions, xi_of_directions

    nc = int(n_contacts)
    n = sample_directions(params.fabric_p, nc, rng)
    length = l_mean * rng.uniform(1.0 - l_spread, 1.0 + l_spread, nc)
    if volume is None:
        volume = nc * (2.0 * l_mean) ** 3 / 6.0
    # L in expectation (not the sample value), so the parameters are the population's
    l2rho_c = nc * l_mean**2 * (1.0 + l_spread**2 / 3.0) / volume
    ratio = xi_of_directions(n, params.fabric) / xi_of_directions(n, params.fabric_p)
    kn = params.Kn / l2rho_c / ratio
    overlap = 1.0e-6 * rng.uniform(0.5, 1.5, nc)
    ids = np.sort(rng.choice(10 * nc + 10, size=(nc, 2), replace=True), axis=1)
    contacts = {
        "id1": ids[:, 0], "id2": ids[:, 1] + 1,
        "branch": n * length[:, None], "normal": n.copy(),
        "overlap": overlap, "kn": kn, "fn": 2.0 / 3.0 * kn * overlap,
        "is_wall": np.zeros(nc, dtype=bool),
    }
    return contacts, float(volume)
