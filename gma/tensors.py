"""Voigt notation for 4th-order elasticity tensors and transverse isotropy.

Conventions come from :mod:`gma.conventions` (``VOIGT_ORDER`` = 11, 22, 33,
23, 13, 12).  Stiffness matrices hold tensor components (``C44 = C2323``);
compliance matrices act on engineering strain, so their entries carry the
factors 2 and 4 (``S44 = 4 S2323``, ``S14 = 2 S1123``).  With these two rules
``S_v = inv(C_v)`` holds for the 6x6 matrices.

Shapes and units: a "stiffness" is ``(6, 6)`` or ``(3, 3, 3, 3)`` in Pa, a
"compliance" the same shapes in 1/Pa.

Transverse isotropy (TI) is about axis 3: ``C11 = C22``, ``C13 = C23``,
``C44 = C55``, ``C66 = (C11 - C12) / 2``, every other entry of the upper
triangle zero.

Projection onto TI
------------------
:func:`ti_projection` is the orthogonal projection in the space of
4th-order tensors with the Frobenius inner product
``<A, B> = sum_ijkl A_ijkl B_ijkl``.  In Voigt (tensor-component) entries this
is the weighted inner product ``sum_IJ w_I w_J A_IJ B_IJ`` with
``w = (1, 1, 1, 2, 2, 2)``.  The minimiser of ``||C - T||`` over TI tensors
``T`` has the closed form (p = (C11 + C22)/2, q = (C12 + C21)/2, r = C66)::

    C33 = C33
    C13 = (C13 + C31 + C23 + C32) / 4
    C44 = (C44 + C55) / 2
    C11 = 3p/4 + q/4 + r/2
    C12 = p/4 + 3q/4 - r/2          (so C66 = (C11 - C12)/2 = (p - q)/4 + r/2)

which is also the average over all rotations about axis 3 (the Frobenius
inner product is rotation invariant, so the group average is the orthogonal
projection onto the invariant, i.e. TI, subspace).  The relative symmetry
defect is ``||C - P(C)|| / ||C||`` in the same norm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gma.conventions import ORTHO9, VOIGT_INDEX, VOIGT_ORDER

#: Voigt weight of each index pair in the Frobenius norm: 1 for normal, 2 for shear.
VOIGT_WEIGHTS = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
# Factor between compliance-Voigt and tensor components: S_v[I,J] = f_I f_J S_ijkl.
_ENG = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])

_VOIGT_OF = np.empty((3, 3), dtype=int)
for _I, (_i, _j) in enumerate(VOIGT_ORDER):
    _VOIGT_OF[_i, _j] = _VOIGT_OF[_j, _i] = _I


def voigt_index(i: int, j: int) -> int:
    """Voigt index (0..5) of the tensor index pair (i, j), i, j in 0..2."""
    return int(_VOIGT_OF[i, j])


def symmetrize_minor(t4: np.ndarray) -> np.ndarray:
    """(3,3,3,3) -> (3,3,3,3): average over i<->j and k<->l (same unit)."""
    t4 = np.asarray(t4, dtype=float)
    return 0.25 * (t4 + t4.transpose(1, 0, 2, 3) + t4.transpose(0, 1, 3, 2)
                   + t4.transpose(1, 0, 3, 2))


def symmetrize_full(t4: np.ndarray) -> np.ndarray:
    """(3,3,3,3) -> (3,3,3,3): minor symmetries, then major (ij)<->(kl)."""
    m = symmetrize_minor(t4)
    return 0.5 * (m + m.transpose(2, 3, 0, 1))


def _to_voigt(t4: np.ndarray) -> np.ndarray:
    m = symmetrize_minor(t4)
    out = np.empty((6, 6))
    for a, (i, j) in enumerate(VOIGT_ORDER):
        for b, (k, l) in enumerate(VOIGT_ORDER):
            out[a, b] = m[i, j, k, l]
    return out


def _from_voigt(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.shape != (6, 6):
        raise ValueError(f"expected a (6, 6) Voigt matrix, got shape {v.shape}")
    return v[np.ix_(_VOIGT_OF.ravel(), _VOIGT_OF.ravel())].reshape(3, 3, 3, 3)


def stiffness_to_voigt(c4: np.ndarray) -> np.ndarray:
    """(3,3,3,3) stiffness (Pa) -> (6,6), ``C_IJ = C_ijkl`` after minor symmetrisation."""
    return _to_voigt(c4)


def voigt_to_stiffness(cv: np.ndarray) -> np.ndarray:
    """(6,6) stiffness (Pa) -> (3,3,3,3) with both minor symmetries filled in."""
    return _from_voigt(cv)


def compliance_to_voigt(s4: np.ndarray) -> np.ndarray:
    """(3,3,3,3) compliance (1/Pa) -> (6,6), ``S_IJ = f_I f_J S_ijkl``, f = (1,1,1,2,2,2).

    The tensor is minor-symmetrised first (only that part acts between
    symmetric stress and symmetric strain).
    """
    return _to_voigt(s4) * np.outer(_ENG, _ENG)


def voigt_to_compliance(sv: np.ndarray) -> np.ndarray:
    """(6,6) compliance (1/Pa, engineering shear) -> (3,3,3,3) tensor components."""
    return _from_voigt(np.asarray(sv, dtype=float) / np.outer(_ENG, _ENG))


def _sym_inv(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=float)
    inv = np.linalg.inv(0.5 * (m + m.T))
    return 0.5 * (inv + inv.T)


def stiffness_to_compliance(cv: np.ndarray) -> np.ndarray:
    """(6,6) stiffness (Pa) -> (6,6) compliance (1/Pa): inverse of the symmetric part.

    Plain LU inversion; for the GMA model use :func:`gma.model.stiffness`,
    which inverts stably when Ks << Kn.
    """
    return _sym_inv(cv)


def compliance_to_stiffness(sv: np.ndarray) -> np.ndarray:
    """(6,6) compliance (1/Pa) -> (6,6) stiffness (Pa): inverse of the symmetric part."""
    return _sym_inv(sv)


def ti_stiffness(C11: float, C33: float, C44: float, C12: float, C13: float) -> np.ndarray:
    """(6,6) TI stiffness (Pa) about axis 3 from its five constants; C66 = (C11 - C12)/2."""
    c = np.zeros((6, 6))
    c[0, 0] = c[1, 1] = C11
    c[2, 2] = C33
    c[3, 3] = c[4, 4] = C44
    c[5, 5] = 0.5 * (C11 - C12)
    c[0, 1] = c[1, 0] = C12
    c[0, 2] = c[2, 0] = c[1, 2] = c[2, 1] = C13
    return c


def ti_compliance(S11: float, S33: float, S44: float, S12: float, S13: float) -> np.ndarray:
    """(6,6) TI compliance (1/Pa, engineering shear) from five constants; S66 = 2 (S11 - S12)."""
    s = ti_stiffness(S11, S33, S44, S12, S13)
    s[5, 5] = 2.0 * (S11 - S12)
    return s


def tensor_inner(a_v: np.ndarray, b_v: np.ndarray) -> float:
    """Frobenius inner product of the 4th-order tensors of two (6,6) tensor-component matrices."""
    w = np.outer(VOIGT_WEIGHTS, VOIGT_WEIGHTS)
    return float(np.sum(w * np.asarray(a_v, float) * np.asarray(b_v, float)))


def tensor_norm(a_v: np.ndarray) -> float:
    """Frobenius norm (same unit) of the 4th-order tensor of a (6,6) tensor-component matrix."""
    return float(np.sqrt(tensor_inner(a_v, a_v)))


def ti_basis() -> np.ndarray:
    """(5,6,6): the TI stiffness matrices with one of (C11, C33, C44, C12, C13) equal to 1."""
    return np.array([ti_stiffness(*row) for row in np.eye(5)])


@dataclass(frozen=True)
class TIConstants:
    """Five TI constants (unit of the input) and the relative symmetry defect (-)."""

    C11: float
    C33: float
    C44: float
    C12: float
    C13: float
    defect: float

    @property
    def C66(self) -> float:
        return 0.5 * (self.C11 - self.C12)

    def matrix(self) -> np.ndarray:
        """(6,6) TI matrix (tensor components) of these constants."""
        return ti_stiffness(self.C11, self.C33, self.C44, self.C12, self.C13)

    def as_dict(self) -> dict[str, float]:
        return {"C11": self.C11, "C33": self.C33, "C44": self.C44, "C12": self.C12,
                "C13": self.C13, "C66": self.C66, "ti_defect": self.defect}


def _ti_constants(c: np.ndarray) -> tuple[float, float, float, float, float]:
    p = 0.5 * (c[0, 0] + c[1, 1])
    q = 0.5 * (c[0, 1] + c[1, 0])
    r = c[5, 5]
    c11 = 0.75 * p + 0.25 * q + 0.5 * r
    c12 = 0.25 * p + 0.75 * q - 0.5 * r
    c13 = 0.25 * (c[0, 2] + c[2, 0] + c[1, 2] + c[2, 1])
    c44 = 0.5 * (c[3, 3] + c[4, 4])
    return float(c11), float(c[2, 2]), float(c44), float(c12), float(c13)


def ti_projection(m: np.ndarray, kind: str = "stiffness") -> TIConstants:
    """Orthogonal (tensor-Frobenius) projection of a (6,6) matrix onto TI about axis 3.

    ``kind="stiffness"``: ``m`` holds tensor components (Pa); the result gives
    C11, C33, C44, C12, C13 (C66 derived).  ``kind="compliance"``: ``m`` is an
    engineering-shear compliance (1/Pa); it is projected as a 4th-order
    tensor and the returned constants are its Voigt entries S11, S33, S44,
    S12, S13 (in the C-named fields; ``S66 = 2 (S11 - S12)``).  ``defect`` is
    ``||m - P(m)|| / ||m||`` in the 4th-order Frobenius norm (0 for ``m = 0``).
    """
    m = np.asarray(m, dtype=float)
    if m.shape != (6, 6):
        raise ValueError(f"expected a (6, 6) matrix, got shape {m.shape}")
    if kind == "stiffness":
        t = m
    elif kind == "compliance":
        t = m / np.outer(_ENG, _ENG)
    else:
        raise ValueError(f"kind must be 'stiffness' or 'compliance', got {kind!r}")
    consts = _ti_constants(t)
    proj = ti_stiffness(*consts)
    norm = tensor_norm(t)
    defect = tensor_norm(t - proj) / norm if norm > 0 else 0.0
    if kind == "compliance":
        f = np.outer(_ENG, _ENG)
        consts = tuple(float(v) for v in (proj * f)[[0, 2, 3, 0, 0], [0, 2, 3, 1, 2]])
    return TIConstants(*consts, defect=float(defect))


def ti_project_matrix(m: np.ndarray, kind: str = "stiffness") -> np.ndarray:
    """(6,6) projection P(m) of :func:`ti_projection`, in the convention of ``kind``."""
    c = ti_projection(m, kind)
    if kind == "stiffness":
        return c.matrix()
    return ti_compliance(c.C11, c.C33, c.C44, c.C12, c.C13)


class Stiffness:
    """A stiffness as its (6, 6) Voigt matrix ``voigt`` (Pa; tensor components, C44 = C2323;
    rows and columns in VOIGT_ORDER), with its components by name (ORTHO9, as
    ``VOIGT_INDEX`` places them), its TI projection and its symmetry defect."""

    __slots__ = ("voigt",)

    def __init__(self, voigt):
        v = np.asarray(voigt, dtype=float)
        if v.shape != (6, 6):
            raise ValueError(f"expected a (6, 6) Voigt matrix, got shape {v.shape}")
        self.voigt = v

    @classmethod
    def from_components(cls, values: dict) -> "Stiffness":
        """The symmetric matrix with the named components (VOIGT_INDEX names), 0 elsewhere."""
        v = np.zeros((6, 6))
        for name, value in values.items():
            i, j = VOIGT_INDEX[name]
            v[i, j] = v[j, i] = float(value)
        return cls(v)

    def __getitem__(self, name: str) -> float:
        """One component by name, e.g. ``C["C44"]`` (Pa)."""
        return float(self.voigt[VOIGT_INDEX[name]])

    def components(self, names=ORTHO9) -> dict[str, float]:
        """name -> Pa of ``names`` (default the nine orthotropic components)."""
        return {k: self[k] for k in names}

    def ti(self) -> TIConstants:
        """The orthogonal projection onto TI about axis 3 (:func:`ti_projection`)."""
        return ti_projection(self.voigt)

    @property
    def symmetry_defect(self) -> float:
        """||C - P(C)|| / ||C|| in the 4th-order Frobenius norm (0 for C = 0)."""
        return self.ti().defect

    def tensor(self) -> np.ndarray:
        """(3, 3, 3, 3) with both minor symmetries filled in."""
        return voigt_to_stiffness(self.voigt)


def rotation_about_axis3(angle: float) -> np.ndarray:
    """(3,3) rotation matrix by ``angle`` (rad) about axis 3."""
    ca, sa = np.cos(angle), np.sin(angle)
    return np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])


def rotate_tensor4(t4: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(3,3,3,3) tensor rotated by (3,3) ``rot``: R_ia R_jb R_kc R_ld T_abcd."""
    return np.einsum("ia,jb,kc,ld,abcd->ijkl", rot, rot, rot, rot, t4)
