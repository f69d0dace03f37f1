"""Stiffness C_ij of one probe point from the energies of its perturbations.

Model (conventions of :mod:`gma.conventions`: compression positive, Voigt
order 11, 22, 33, 23, 13, 12, tensor strain components in the probe rows)::

    dW = (E_probe - E_0) / V = sigma : de + 1/2 de : C : de   (+ O(h^3))

With ``g`` the *engineering* Voigt vector of the tensor increment ``de``
(``g = (de11, de22, de33, 2 de23, 2 de13, 2 de12)``) and ``sigma_v``, ``C_v``
the Voigt stress (tensor components, Pa) and stiffness (C44 = C2323, Pa)::

    sigma : de = sigma_v . g            (a shear de23 = h gives 2 sigma23 h)
    de : C : de = g^T C_v g             (a shear de23 = h gives 4 C2323 h^2)

so every probe is one linear equation in the unknown components
``C_IJ`` (I <= J): coefficient ``g_I^2 / 2`` for a diagonal and ``g_I g_J``
for an off-diagonal component.  Each equation is divided by ``h_p^2``
(``h_p`` = largest |de| of the probe) so that the design matrix is that of
unit perturbations; its condition number is what ``condition`` reports.

Schemes (``scheme=``)

``"one-sided"``  The paper's: the ``+h`` rows only,
    ``dW - sigma_v . g = 1/2 g^T C g`` with ``sigma`` given (from the walls;
    shear stresses not given are taken as zero).  Error O(h) from the cubic
    term of the energy.
``"central"``    Every probe at ``+h`` and ``-h``:
    ``(dW+ + dW-) / 2 = 1/2 g^T C g + O(h^4)`` (sigma and the cubic term drop
    out) and ``(dW+ - dW-) / 2 = sigma_v . g + O(h^3)``, solved for sigma by
    least squares over the probes (``sigma`` reported; only the components
    the probe set excites are determined, the others are 0 in ``sigma`` and
    False in ``sigma_known``).  Error O(h^2).
``"lstsq"``      Every row is an equation ``sigma_v . g + 1/2 g^T C g = dW``;
    unknowns C and, when ``sigma`` is not given, sigma too.  Any
    over-determined set (``full21``; both signs with a given sigma = the
    one-sided model on both signs) is solved by least squares.  On complete
    +/- pairs without a given sigma it is exactly the central scheme.

Unknowns (``unknowns=``): ``"ortho9"`` (C11, C22, C33, C44, C55, C66, C12,
C13, C23), ``"full21"`` (every C_IJ, I <= J) or ``"auto"`` (21 when the
probes determine all 21, else 9).

Error estimate per component (``error``, Pa) = sqrt(third_order^2 +
residual^2 + noise^2), the three parts also given separately in
``error_parts``:

``third_order``  |C+ - C-| / 2, with C+ and C- the one-sided estimates from
    the +h rows alone and from the -h rows alone, both with the reference
    stress: the given ``sigma``, its components not given (the shear ones
    when only the three normal wall stresses are) taken from the probe
    stress of the central scheme (else 0).  That is the leading O(h) truncation error of
    the one-sided scheme (the cubic term of the energy).  The central scheme
    cancels that term (its error is O(h^2)), so for it this is a conservative
    bound.  Zero when a sign or the reference stress is missing.
``residual``     standard errors of an over-determined least-squares fit:
    sqrt(diag((A^T A)^-1) * |r|^2 / (m - n)); zero when m = n.
``noise``        propagation of an assumed energy noise, independent per
    energy with standard deviation ``energy_noise * |E_0|`` (J), through the
    linear estimator: sqrt(sum_j L_kj^2) * sd (``L`` maps the energies to C).

Flags (``flags``, a tuple of strings; nothing here raises for an unjammed
or rearranging state):

``no_load_bearing``  E_0 <= 0 or every |E_probe - E_0| is at or below the
    energy floor ``max(energy_noise * |E_0|, 1e-300 J)``: C = 0.
``rearrangement``    a probe's energy is inconsistent with the quadratic
    model: an energy drop ``dW+ + dW- < -tol`` (central) or
    ``dW - sigma . g < -tol`` (one-sided; ``tol`` = 6 energy noise sd / V
    per energy involved), or the +h and -h second differences of a probe
    disagree, |q+ - q-| > ``asymmetry_tol`` * |q+ + q-| + tol (needs both
    signs and the reference stress), or, without a reference stress, the
    odd parts of the pairs disagree with those of the singles by more than
    ``asymmetry_tol`` times the pair's second difference.
``stress_mismatch``  the probe stress (central) differs from the given wall
    stress by more than ``stress_tol`` relative to |sigma_wall|.
``rank_deficient``   the probes do not determine the unknowns (min-norm
    least squares solution).
``probe:<flag>``     an engine flag found in the probe rows' ``flag`` column.

Checks that could not be done are flagged, not skipped in silence:

``central_incomplete``       ``scheme=None`` on a record with both signs where a probe
    lacks its mirrored row (a row missing, doubled, or not the mirror): it
    was evaluated one-sided (error O(h), not O(h^2)).  A record of '+' rows
    only is one-sided by design and not flagged.
``third_order_unestimated``  both signs and a reference stress were there,
    but the '+' rows or the '-' rows alone do not determine the unknowns, so
    ``error`` lacks its ``third_order`` part.
``rearrangement_unchecked``  part of the ``rearrangement`` test could not run: a
    record with both signs where a probe has no complete +/- pair (the pair
    tests, energy drop and asymmetry, ran on the complete pairs only; the
    notes name the others); no reference stress and no pair probe whose
    components the single probes determine (no asymmetry test); or one sign
    only without a reference stress (scheme 'lstsq': no test at all).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gma.conventions import ORTHO9, PROBE_SETS, STRAIN_COLUMNS, VOIGT_INDEX, probe_signs
from gma.tensors import Stiffness

# --- names -------------------------------------------------------------------

_ORTHO9_IJ = tuple(VOIGT_INDEX[k] for k in ORTHO9)
FULL21_IJ = tuple((i, j) for i in range(6) for j in range(i, 6))
FULL21 = tuple(f"C{i + 1}{j + 1}" for i, j in FULL21_IJ)
TI_NAMES = ("C11", "C33", "C44", "C12", "C13", "C66")

SCHEMES = ("central", "one-sided", "lstsq")

# Default relative energy noise (sd of each energy / |E_0|): the upper end of
# what a relaxation leaves (YADE's dynamic relaxation to a residual force of
# 1e-5 of the force scale: 1e-12..1e-10; the in-house Newton solver: ~1e-15,
# round-off); see docs/notes_fit.md.  Used for the noise part of the error,
# the energy floor and the tolerance of the energy-drop test, and as the
# default of magnitude_error_curve.
DEFAULT_ENERGY_NOISE = 1e-10
# |q+ - q-| / |q+ + q-| above this: the two sides of a probe disagree by more
# than a smooth energy allows at h well below the nonlinearity strain.
DEFAULT_ASYMMETRY_TOL = 0.5
# Relative mismatch of probe stress and wall stress that is flagged.
DEFAULT_STRESS_TOL = 0.05
# Engine flag values that mean "nothing to report".
_CLEAN_FLAGS = {"", "0", "ok", "nan", "none", "false"}


def engineering(de) -> np.ndarray:
    """Engineering Voigt strain (..., 6) from tensor components (..., 6) (de11..de12)."""
    g = np.array(de, dtype=float, copy=True)
    g[..., 3:] *= 2.0
    return g


def _unknown_ij(unknowns: str):
    if unknowns == "ortho9":
        return _ORTHO9_IJ, ORTHO9
    if unknowns == "full21":
        return FULL21_IJ, FULL21
    raise ValueError(f"unknowns={unknowns!r}: allowed 'ortho9', 'full21', 'auto'")


def design_rows(g: np.ndarray, ij) -> np.ndarray:
    """Rows (m, n) of 1/2 g^T C g in the unknowns C_IJ listed in ``ij``."""
    g = np.atleast_2d(g)
    cols = []
    for i, j in ij:
        cols.append(0.5 * g[:, i] ** 2 if i == j else g[:, i] * g[:, j])
    return np.stack(cols, axis=1)


def voigt_from_unknowns(x: np.ndarray, ij) -> np.ndarray:
    """Symmetric (6, 6) Voigt matrix from the values ``x`` of the components ``ij``."""
    C = np.zeros((6, 6))
    for v, (i, j) in zip(x, ij):
        C[i, j] = C[j, i] = v
    return C


def _ortho_vector(x: np.ndarray, ij) -> np.ndarray:
    """(9,) ORTHO9 values of the components ``ij`` with values ``x`` (others 0)."""
    M = voigt_from_unknowns(x, ij)
    return np.array([M[i, j] for i, j in _ORTHO9_IJ])


def _sigma_voigt(sigma):
    """(Voigt (6,) or None, (6,) bool: which components were given)."""
    if sigma is None:
        return None, np.zeros(6, bool)
    s = np.asarray(sigma, dtype=float)
    if s.shape == (3, 3):
        return np.array([s[0, 0], s[1, 1], s[2, 2], s[1, 2], s[0, 2], s[0, 1]]), np.ones(6, bool)
    if s.shape == (3,):
        return np.concatenate([s, np.zeros(3)]), np.array([True] * 3 + [False] * 3)
    if s.shape == (6,):
        return s.copy(), np.ones(6, bool)
    raise ValueError(f"sigma: shape {s.shape}; expected (3, 3), Voigt (6,) or normal (3,)")


def _ti_projection(C: np.ndarray):
    """(dict of C11, C33, C44, C12, C13, C66, relative symmetry defect) via gma.tensors."""
    t = Stiffness(C).ti()
    ti = {"C11": t.C11, "C33": t.C33, "C44": t.C44, "C12": t.C12, "C13": t.C13, "C66": t.C66}
    return {k: float(v) for k, v in ti.items()}, float(t.defect)


# --- input ---------------------------------------------------------------------

@dataclass(frozen=True)
class ProbeData:
    """The probe rows of one probe point as arrays.

    names (m,) str; sign (m,) +1/-1; de (m, 6) tensor increments (compression
    positive, magnitude and sign included); energy (m,) J; flags (m,) str.
    """

    names: tuple
    sign: np.ndarray
    de: np.ndarray
    energy: np.ndarray
    flags: tuple = ()

    @classmethod
    def from_rows(cls, rows) -> "ProbeData":
        """From a DataFrame (probes.csv columns) or a list of dicts."""
        if hasattr(rows, "to_dict"):
            rows = rows.to_dict("records")
        rows = list(rows)
        names = tuple(str(r["probe"]) for r in rows)
        sign = np.array([float(r["sign"]) for r in rows])
        de = np.array([[float(r[c]) for c in STRAIN_COLUMNS] for r in rows]).reshape(-1, 6)
        energy = np.array([float(r["energy"]) for r in rows])
        flags = tuple(_flag_text(r.get("flag", "")) for r in rows)
        return cls(names, sign, de, energy, flags)


def _flag_text(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float) and math.isnan(v):
        return ""
    return str(v).strip()


# --- result --------------------------------------------------------------------

@dataclass(frozen=True)
class ProbeResult:
    """Stiffness of one probe point (all stiffnesses and stresses in Pa).

    C              (6, 6) Voigt stiffness (tensor shear: C44 = C2323); with
                   ``ortho9`` unknowns the non-orthotropic entries are 0.
    components     the 9 orthotropic components ORTHO9 -> value.
    full           all 21 C_IJ (FULL21 names) when solved for, else {}.
    ti             TI projection: C11, C33, C44, C12, C13 and C66 = (C11-C12)/2.
    symmetry_defect  distance of C from transverse isotropy (gma.tensors).
    condition      2-norm condition number of the unit-perturbation design matrix.
    error          ORTHO9 -> error estimate (Pa) (module docstring);
    error_parts    {'third_order', 'residual', 'noise'} -> ORTHO9 -> Pa.
    sigma          (6,) Voigt stress (Pa, compression positive): estimated from
                   the probes (central/lstsq without sigma) or the one given.
    sigma_known    (6,) bool: which components of ``sigma`` are determined.
    sigma_source   'probes' or 'given'.
    sigma_wall     (6,) the given stress or None (shear 0 when only the
                   normal three were given).
    sigma_mismatch max |sigma - sigma_wall| / max |sigma_wall| over the
                   components both determined and given (0 when not applicable).
    flags          tuple of flag strings (module docstring).
    scheme, unknowns, n_equations, magnitude (largest |de|).
    """

    C: np.ndarray
    components: dict
    full: dict
    ti: dict
    symmetry_defect: float
    condition: float
    error: dict
    error_parts: dict
    sigma: np.ndarray
    sigma_known: np.ndarray
    sigma_source: str
    sigma_wall: np.ndarray | None
    sigma_mismatch: float
    flags: tuple
    scheme: str
    unknowns: tuple
    n_equations: int
    magnitude: float
    notes: tuple = field(default=())


# --- the linear estimators -------------------------------------------------------

def _pairs(data: ProbeData):
    """Indices (plus, minus) per probe name; ValueError unless complete mirrored pairs."""
    by_name: dict[str, dict[int, list[int]]] = {}
    order = []
    for k, (n, s) in enumerate(zip(data.names, data.sign)):
        if n not in by_name:
            by_name[n] = {1: [], -1: []}
            order.append(n)
        by_name[n][1 if s > 0 else -1].append(k)
    plus, minus = [], []
    for n in order:
        p, m = by_name[n][1], by_name[n][-1]
        if len(p) != 1 or len(m) != 1:
            raise ValueError(f"central scheme: probe {n!r} has {len(p)} '+' and {len(m)} '-' "
                             f"rows; it needs exactly one of each")
        dp, dm = data.de[p[0]], data.de[m[0]]
        if not np.allclose(dp, -dm, rtol=1e-9, atol=1e-15 * max(np.abs(dp).max(), 1e-300)):
            raise ValueError(f"central scheme: probe {n!r}: the '-' increment {dm} is not the "
                             f"mirror of the '+' increment {dp}")
        plus.append(p[0])
        minus.append(m[0])
    return np.array(plus, int), np.array(minus, int), order


def _add_flag(flags: list, flag: str) -> None:
    if flag not in flags:
        flags.append(flag)


def _complete_pairs(data: ProbeData):
    """(plus, minus, unpaired): the row indices of the probes with one '+' row and its mirrored
    '-' row, and the names of the other probes (in record order)."""
    names = list(dict.fromkeys(data.names))
    plus, minus, unpaired = [], [], []
    for n in names:
        rows = np.flatnonzero(np.asarray(data.names) == n)
        try:
            p, m, _ = _pairs(ProbeData(tuple(data.names[k] for k in rows), data.sign[rows],
                                       data.de[rows], data.energy[rows],
                                       tuple(data.flags[k] for k in rows)))
        except ValueError:
            unpaired.append(n)
            continue
        plus.append(rows[p[0]])
        minus.append(rows[m[0]])
    return np.array(plus, int), np.array(minus, int), unpaired


class _Linear:
    """One linear estimator: C unknowns (and sigma unknowns) from energies.

    ``solve(energies, E0)`` returns (x, sigma_hat, residual vector) for any
    energy vector; it is linear (affine) in (energies, E0), which the noise
    propagation and the magnitude curve use.
    """

    def __init__(self, data: ProbeData, V: float, scheme: str, ij, sigma_v, rows=None):
        self.data, self.V, self.scheme, self.ij = data, float(V), scheme, ij
        self.sigma_v = sigma_v
        n = len(ij)
        if scheme == "central":
            self.plus, self.minus, self.order = _pairs(data)
            g = engineering(data.de[self.plus])
            self.h = np.abs(data.de[self.plus]).max(axis=1)
            self.A = design_rows(g, ij) / self.h[:, None] ** 2
            self.G = g / self.h[:, None]                      # odd part, unit
            self.n_sigma = 0
        else:
            sel = np.arange(len(data.names)) if rows is None else np.asarray(rows, int)
            self.rows = sel
            g = engineering(data.de[sel])
            self.h = np.abs(data.de[sel]).max(axis=1)
            if np.any(self.h <= 0):
                raise ValueError("a probe row has a zero strain increment")
            A = design_rows(g, ij) / self.h[:, None] ** 2
            if sigma_v is None:
                if scheme == "one-sided":
                    raise ValueError("one-sided scheme: needs sigma (the wall stress)")
                S = g / self.h[:, None] ** 2
                A = np.hstack([A, S])
                self.n_sigma = 6
            else:
                self.n_sigma = 0
            self.g = g
            self.A = A
        # Drop the C components the probes never excite (C44.. for normal6):
        # they are reported as 0 and listed as undetermined.
        keep = np.abs(self.A[:, :n]).max(axis=0) > 0
        self.undetermined = tuple(k for k, f in zip(ij, keep) if not f)
        self.ij = tuple(k for k, f in zip(ij, keep) if f)
        self.A = np.hstack([self.A[:, :n][:, keep], self.A[:, n:]])
        n = self.n = len(self.ij)
        # Drop sigma columns the probes never excite (e.g. shear for normal6).
        if self.n_sigma:
            sc = self.A[:, n:]
            self.sigma_cols = np.flatnonzero(np.abs(sc).max(axis=0) > 0)
            self.A = np.hstack([self.A[:, :n], sc[:, self.sigma_cols]])
        self.rank = np.linalg.matrix_rank(self.A)
        self.pinv = np.linalg.pinv(self.A)

    def rhs(self, energies, E0):
        d = self.data
        dW = (np.asarray(energies, float) - E0) / self.V
        if self.scheme == "central":
            return 0.5 * (dW[self.plus] + dW[self.minus]) / self.h ** 2
        b = dW[self.rows]
        if self.sigma_v is not None:
            b = b - self.g @ self.sigma_v
        return b / self.h ** 2

    def solve(self, energies, E0):
        b = self.rhs(energies, E0)
        x = self.pinv @ b
        r = b - self.A @ x
        sig = None
        if self.scheme == "central":
            dW = (np.asarray(energies, float) - E0) / self.V
            odd = 0.5 * (dW[self.plus] - dW[self.minus]) / self.h
            sig, self.sigma_known = _solve_sigma(self.G, odd)
        elif self.n_sigma:
            sig = np.zeros(6)
            sig[self.sigma_cols] = x[self.n:]
            known = np.zeros(6, bool)
            known[self.sigma_cols] = True
            self.sigma_known = known
        return x[: self.n], sig, r

    def condition(self) -> float:
        s = np.linalg.svd(self.A[:, : self.n], compute_uv=False)
        return float(s[0] / s[-1]) if s[-1] > 0 else math.inf

    def noise_gain(self):
        """(n,) sqrt(sum_j L_kj^2) per unit energy noise (J) of each energy incl. E0."""
        m = len(self.data.energy)
        E = np.zeros(m)
        base, _, _ = self.solve(E, 0.0)
        cols = []
        for j in range(m):
            E[j] = 1.0
            x, _, _ = self.solve(E, 0.0)
            cols.append(x - base)
            E[j] = 0.0
        x0, _, _ = self.solve(E, 1.0)
        cols.append(x0 - base)
        L = np.stack(cols, axis=1)
        return np.sqrt((L ** 2).sum(axis=1))


def _solve_sigma(G: np.ndarray, odd: np.ndarray):
    """Least-squares sigma (6,) from odd parts odd = G sigma; undetermined columns -> 0."""
    cols = np.flatnonzero(np.abs(G).max(axis=0) > 0)
    sig = np.zeros(6)
    known = np.zeros(6, bool)
    if len(cols):
        sol, *_ = np.linalg.lstsq(G[:, cols], odd, rcond=None)
        sig[cols] = sol
        known[cols] = True
    return sig, known


@dataclass
class _Evaluation:
    """One probe point on its way to a ProbeResult: the inputs every step reads, and the
    flags and notes the steps add (in the order the module docstring lists them)."""

    data: ProbeData
    E0: float
    V: float
    sigma_wall: np.ndarray | None      # the given stress as Voigt (6,), or None
    sigma_given: np.ndarray            # (6,) bool: which components of it were given
    scheme: str
    noise_sd: float                    # J per energy
    flags: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def plus_rows(self) -> np.ndarray:
        return np.flatnonzero(self.data.sign > 0)

    @property
    def minus_rows(self) -> np.ndarray:
        return np.flatnonzero(self.data.sign < 0)

    @property
    def both_signs(self) -> bool:
        return bool(len(self.plus_rows) and len(self.minus_rows))

    @property
    def model_rows(self):
        """The rows of the scheme's own estimator (None: all of them)."""
        return self.plus_rows if self.scheme == "one-sided" else None

    @property
    def model_sigma(self):
        """The stress the scheme's estimator takes as known (central solves for it)."""
        return self.sigma_wall if self.scheme in ("one-sided", "lstsq") else None

    @property
    def dW(self) -> np.ndarray:
        """Energy change per unit volume of each probe row (Pa)."""
        return (self.data.energy - self.E0) / self.V

    @property
    def tol_E(self) -> float:
        """Tolerance of the energy tests per energy involved, Pa * (strain)^2."""
        return 6.0 * self.noise_sd / self.V

    def linear(self, ij, sigma_v=None, rows=None, scheme=None) -> "_Linear":
        return _Linear(self.data, self.V, scheme or self.scheme, ij, sigma_v, rows)


def _choose_scheme(data: ProbeData, scheme: str | None, flags: list, notes: list) -> str:
    """The scheme asked for, or for None: central when every probe has its mirrored pair."""
    if scheme is None:
        try:
            _pairs(data)
            scheme = "central"
        except ValueError as exc:
            scheme = "one-sided"
            if np.any(data.sign < 0):
                flags.append("central_incomplete")
                notes.append(f"evaluated one-sided: {exc}")
    if scheme not in SCHEMES:
        raise ValueError(f"scheme={scheme!r}: allowed {SCHEMES}")
    return scheme


def _choose_unknowns(ev: _Evaluation, unknowns: str) -> str:
    """'auto': the 21 components when the probes determine them, else the nine."""
    if unknowns != "auto":
        return unknowns
    try:
        full = ev.linear(FULL21_IJ, ev.model_sigma, ev.model_rows)
    except ValueError:
        return "ortho9"
    return "full21" if full.rank == full.A.shape[1] and not full.undetermined else "ortho9"


def _note_design(ev: _Evaluation, lin: "_Linear") -> None:
    """Flags of the engine rows and of the design: engine flags, rank, unexcited components."""
    for f in sorted(set(ev.data.flags)):
        if f.lower() not in _CLEAN_FLAGS:
            ev.flags.append(f"probe:{f}")
    if lin.rank < lin.A.shape[1]:
        ev.flags.append("rank_deficient")
    if lin.undetermined:
        ev.notes.append("not excited by the probes, reported as 0: "
                        + ", ".join(f"C{i + 1}{j + 1}" for i, j in lin.undetermined))


def _carries_no_load(ev: _Evaluation) -> bool:
    """No positive energy, every probe relaxed to an unjammed state (the engine's flag: the
    energy below the unjammed floor, gma.geometry.classify_state), or no probe moves the
    energy above the noise floor."""
    floor = max(ev.noise_sd, 1e-300)
    all_unjammed = len(ev.data.flags) > 0 and all(
        "unjammed" in str(f).lower().split(";") for f in ev.data.flags)
    return (not ev.E0 > 0 or all_unjammed
            or bool(np.all(np.abs(ev.data.energy - ev.E0) <= floor)))


def _unloaded_result(ev: _Evaluation, lin: "_Linear", unknowns: str, names) -> ProbeResult:
    """C = 0 for a point without a load-bearing network; the given stress, if any."""
    ev.flags.insert(0, "no_load_bearing")
    zero = {k: 0.0 for k in ORTHO9}
    sig = ev.sigma_wall if ev.sigma_wall is not None else np.zeros(6)
    return ProbeResult(
        C=np.zeros((6, 6)), components=dict(zero),
        full={k: 0.0 for k in FULL21} if unknowns == "full21" else {},
        ti={k: 0.0 for k in TI_NAMES}, symmetry_defect=0.0, condition=lin.condition(),
        error=dict(zero), error_parts={p: dict(zero) for p in
                                       ("third_order", "residual", "noise")},
        sigma=sig, sigma_known=ev.sigma_given.copy(),
        sigma_source="given" if ev.sigma_wall is not None else "probes",
        sigma_wall=ev.sigma_wall, sigma_mismatch=0.0, flags=tuple(ev.flags), scheme=ev.scheme,
        unknowns=names, n_equations=lin.A.shape[0], magnitude=float(np.abs(ev.data.de).max()),
        notes=tuple(ev.notes))


def _residual_error(lin: "_Linear", resid: np.ndarray) -> np.ndarray:
    """(9,) standard errors of an over-determined full-rank fit; zeros otherwise."""
    m_eq, n_unk = lin.A.shape
    if not (m_eq > n_unk and lin.rank == n_unk):
        return np.zeros(9)
    s2 = float(resid @ resid) / (m_eq - n_unk)
    cov = s2 * np.linalg.inv(lin.A.T @ lin.A)
    return _ortho_vector(np.sqrt(np.clip(np.diag(cov)[: lin.n], 0, None)), lin.ij)


def _point_stress(ev: _Evaluation, lin: "_Linear", sig_hat, stress_tol: float):
    """(sigma, known, source, mismatch): the probe stress when the scheme estimates one
    (compared with the given stress; flag 'stress_mismatch'), else the given stress."""
    if sig_hat is not None:
        sig, known, source = sig_hat, lin.sigma_known, "probes"
    else:
        sig, known, source = ev.sigma_wall, ev.sigma_given.copy(), "given"
    mismatch = 0.0
    both = known & ev.sigma_given
    if ev.sigma_wall is not None and source == "probes" and both.any():
        ref = max(float(np.abs(ev.sigma_wall[both]).max()), 1e-300)
        mismatch = float(np.abs(sig[both] - ev.sigma_wall[both]).max() / ref)
        if mismatch > stress_tol:
            ev.flags.append("stress_mismatch")
    return sig, known, source, mismatch


def _reference_stress(ev: _Evaluation, lin: "_Linear", sig_hat):
    """The stress of the one-sided and asymmetry estimates: the given components, the probe
    estimate for the others (e.g. shear next to the walls' normal stresses); None without a
    given stress."""
    if ev.sigma_wall is None:
        return None
    sigma_ref = ev.sigma_wall.copy()
    if sig_hat is not None:
        fill = ~ev.sigma_given & lin.sigma_known
        sigma_ref[fill] = sig_hat[fill]
    return sigma_ref


def _third_order_error(ev: _Evaluation, ij, sigma_ref) -> np.ndarray:
    """(9,) |C+ - C-| / 2 of the one-sided estimates from each sign alone (zeros, with a
    note, when a sign or the reference stress is missing or a sign alone is not enough)."""
    if sigma_ref is None or not ev.both_signs:
        ev.notes.append("third-order error not estimated (needs both signs and a given stress)")
        return np.zeros(9)
    try:
        cp = ev.linear(ij, sigma_ref, ev.plus_rows, scheme="one-sided")
        cm = ev.linear(ij, sigma_ref, ev.minus_rows, scheme="one-sided")
    except ValueError as exc:
        why = str(exc)
    else:
        if cp.rank == cp.n and cm.rank == cm.n and cp.ij == cm.ij:
            xp, _, _ = cp.solve(ev.data.energy, ev.E0)
            xm, _, _ = cm.solve(ev.data.energy, ev.E0)
            return _ortho_vector(0.5 * np.abs(xp - xm), cp.ij)
        why = (f"the '+' rows determine {cp.rank} of {cp.n} unknowns, the '-' rows "
               f"{cm.rank} of {cm.n}")
    ev.flags.append("third_order_unestimated")
    ev.notes.append(f"third-order error not estimated: {why}")
    return np.zeros(9)


def _energy_drop(ev: _Evaluation, q, rows, variance: float, what: str) -> bool:
    """Some q below zero by more than the noise of the energies in it (``variance``: the
    sum of their squared coefficients, in units of one energy's variance); noted."""
    low = q < -ev.tol_E * math.sqrt(variance)
    if np.any(low):
        ev.notes.append(what + ", ".join(ev.data.names[k] for k in rows[low]))
        return True
    return False


def _pair_energy_drop(ev: _Evaluation, pl, mi) -> bool:
    """dW+ + dW- below zero for a complete pair: the energy fell (E+ + E- - 2 E0)."""
    return _energy_drop(ev, ev.dW[pl] + ev.dW[mi], pl, 6.0,
                        "energy drop: dW+ + dW- < 0 for probe(s) ")


def _second_differences_disagree(ev: _Evaluation, pl, mi, sigma_ref, asymmetry_tol) -> bool:
    """The +h and -h second differences of a pair, about the reference stress, differ."""
    dW, g_all = ev.dW, engineering(ev.data.de)
    qp = dW[pl] - g_all[pl] @ sigma_ref
    qm = dW[mi] - g_all[mi] @ sigma_ref
    bad = np.abs(qp - qm) > asymmetry_tol * np.abs(qp + qm) + 2.0 * ev.tol_E
    if np.any(bad):
        ev.notes.append("+h/-h second differences disagree for probe(s) "
                        + ", ".join(ev.data.names[k] for k in pl[bad]))
        return True
    return False


def _odd_parts_disagree(ev: _Evaluation, pl, mi, asymmetry_tol) -> bool:
    """Without a reference stress: the pairs' odd parts against the stress of the singles
    (flag 'rearrangement_unchecked' when no pair can be tested that way)."""
    dW, g_all = ev.dW, engineering(ev.data.de)
    q = dW[pl] + dW[mi]
    odd = 0.5 * (dW[pl] - dW[mi])
    G = g_all[pl]
    singles = np.count_nonzero(G, axis=1) == 1
    pairs_ok = np.zeros(0, bool)
    found = False
    if singles.any() and (~singles).any():
        s_single, known_s = _solve_sigma(G[singles], odd[singles])
        pairs_ok = np.all((G[~singles] != 0) <= known_s, axis=1)
        pred = G[~singles] @ s_single
        bad = pairs_ok & (np.abs(odd[~singles] - pred)
                          > asymmetry_tol * np.abs(q[~singles]) + 2.0 * ev.tol_E)
        if np.any(bad):
            found = True
            ev.notes.append("odd parts of pair probe(s) disagree with the singles")
    if not pairs_ok.any():
        _add_flag(ev.flags, "rearrangement_unchecked")
        ev.notes.append("no asymmetry test: no reference stress, and no pair probe "
                        "whose components single probes determine")
    return found


def _pair_tests(ev: _Evaluation, sigma_ref, asymmetry_tol) -> bool:
    """The +/- pair tests of the rearrangement check, on the complete pairs."""
    pl, mi, unpaired = _complete_pairs(ev.data)
    if unpaired:
        _add_flag(ev.flags, "rearrangement_unchecked")
        ev.notes.append("no +/- pair test for probe(s) " + ", ".join(unpaired)
                        + " (no complete mirrored pair)")
    if not len(pl):
        return False
    found = _pair_energy_drop(ev, pl, mi)
    if sigma_ref is not None:
        found = _second_differences_disagree(ev, pl, mi, sigma_ref, asymmetry_tol) or found
    else:
        found = _odd_parts_disagree(ev, pl, mi, asymmetry_tol) or found
    return found


def _drop_below_linear_term(ev: _Evaluation, sigma_ref) -> bool:
    """dW - sigma . g below zero (beyond the noise) for a row of a non-central scheme."""
    dW, g_all = ev.dW, engineering(ev.data.de)
    sel = ev.plus_rows if ev.scheme == "one-sided" else np.arange(len(dW))
    return _energy_drop(ev, dW[sel] - g_all[sel] @ sigma_ref, sel, 2.0,
                        "energy drop below the linear term for probe(s) ")


def _rearranged(ev: _Evaluation, sigma_ref, asymmetry_tol: float) -> bool:
    """The energies against the quadratic model (module docstring, flag 'rearrangement')."""
    found = False
    if ev.scheme == "central" or ev.both_signs:
        found = _pair_tests(ev, sigma_ref, asymmetry_tol)
    elif sigma_ref is None:
        # one sign, no reference stress (scheme 'lstsq'): neither the pair tests nor the
        # drop below the linear term can be evaluated
        _add_flag(ev.flags, "rearrangement_unchecked")
        ev.notes.append("no rearrangement test: one sign only and no reference stress")
    if ev.scheme != "central" and sigma_ref is not None:
        found = _drop_below_linear_term(ev, sigma_ref) or found
    return found


def _ortho_dict(v) -> dict:
    return dict(zip(ORTHO9, map(float, v)))


# --- the public function -------------------------------------------------------------

def stiffness_from_probes(probes, E0: float, V: float, sigma=None, *, scheme: str | None = None,
                          unknowns: str = "auto", energy_noise: float = DEFAULT_ENERGY_NOISE,
                          asymmetry_tol: float = DEFAULT_ASYMMETRY_TOL,
                          stress_tol: float = DEFAULT_STRESS_TOL) -> ProbeResult:
    """C_ij of one probe point.

    probes   rows of probes.csv of that point (DataFrame, list of dicts) or ProbeData
    E0       total elastic energy at the probe point (J)
    V        reference volume of the probe point (m^3)
    sigma    stress at the point (Pa, compression positive): (3, 3), Voigt (6,)
             or the normal three (3,) (shear taken as 0).  Needed by the
             one-sided scheme; compared with the probe stress otherwise.
    scheme   'central', 'one-sided', 'lstsq' or None (central when every
             probe has a mirrored +/- pair, else one-sided).
    unknowns 'ortho9', 'full21' or 'auto'.
    energy_noise  assumed sd of each energy relative to |E0| (module docstring).
    """
    data = probes if isinstance(probes, ProbeData) else ProbeData.from_rows(probes)
    if len(data.names) == 0:
        raise ValueError("no probe rows")
    E0 = float(E0)
    V = float(V)
    if not V > 0:
        raise ValueError(f"V = {V}: the reference volume must be > 0")
    sigma_wall, sigma_given = _sigma_voigt(sigma)
    flags: list[str] = []
    notes: list[str] = []
    scheme = _choose_scheme(data, scheme, flags, notes)
    ev = _Evaluation(data, E0, V, sigma_wall, sigma_given, scheme,
                     noise_sd=abs(energy_noise) * abs(E0), flags=flags, notes=notes)

    unknowns = _choose_unknowns(ev, unknowns)
    ij, names = _unknown_ij(unknowns)
    lin = ev.linear(ij, ev.model_sigma, ev.model_rows)
    _note_design(ev, lin)
    if _carries_no_load(ev):
        return _unloaded_result(ev, lin, unknowns, names)

    x, sig_hat, resid = lin.solve(data.energy, E0)
    C = voigt_from_unknowns(x, lin.ij)
    e_res = _residual_error(lin, resid)
    e_noise = _ortho_vector(lin.noise_gain() * ev.noise_sd, lin.ij)
    sig, known, source, mismatch = _point_stress(ev, lin, sig_hat, stress_tol)
    sigma_ref = _reference_stress(ev, lin, sig_hat)
    e_third = _third_order_error(ev, ij, sigma_ref)
    err = np.sqrt(e_third ** 2 + e_res ** 2 + e_noise ** 2)
    if _rearranged(ev, sigma_ref, asymmetry_tol):
        flags.append("rearrangement")

    ti, defect = _ti_projection(C)
    return ProbeResult(
        C=C, components=Stiffness(C).components(),
        full=({nm: float(C[i, j]) for nm, (i, j) in zip(FULL21, FULL21_IJ)}
              if unknowns == "full21" else {}),
        ti=ti, symmetry_defect=defect, condition=lin.condition(), error=_ortho_dict(err),
        error_parts={"third_order": _ortho_dict(e_third), "residual": _ortho_dict(e_res),
                     "noise": _ortho_dict(e_noise)},
        sigma=np.asarray(sig, float), sigma_known=np.asarray(known, bool), sigma_source=source,
        sigma_wall=sigma_wall, sigma_mismatch=mismatch, flags=tuple(flags), scheme=scheme,
        unknowns=names, n_equations=lin.A.shape[0], magnitude=float(np.abs(data.de).max()),
        notes=tuple(notes))


# --- synthetic energies (tests, the magnitude study) ----------------------------------

def contact_voigt(normals) -> np.ndarray:
    """(Nc, 6) vectors m with n.de.n = m . g (g engineering Voigt): (n1^2, n2^2, n3^2, n2n3, n1n3, n1n2)."""
    n = np.asarray(normals, float)
    return np.stack([n[:, 0] ** 2, n[:, 1] ** 2, n[:, 2] ** 2,
                     n[:, 1] * n[:, 2], n[:, 0] * n[:, 2], n[:, 0] * n[:, 1]], axis=1)


@dataclass(frozen=True)
class TaylorEnergy:
    """E(de) = E0 + V (sigma.g + 1/2 g.C.g + 1/6 T3[g,g,g] + 1/24 T4[g,g,g,g]) (J).

    g is the engineering Voigt vector of the tensor increment de (..., 6);
    sigma (6,) Pa, C (6, 6) Pa, T3 (6, 6, 6) Pa, T4 (6, 6, 6, 6) Pa (symmetric;
    None for none); E0 J, V m^3.  The exact values are known, so the probe
    estimators can be checked against them.
    """

    E0: float
    V: float
    sigma: np.ndarray
    C: np.ndarray
    T3: np.ndarray | None = None
    T4: np.ndarray | None = None

    def energy(self, de) -> np.ndarray:
        g = engineering(np.atleast_2d(de))
        w = g @ self.sigma + 0.5 * np.einsum("ki,ij,kj->k", g, self.C, g)
        if self.T3 is not None:
            w = w + np.einsum("ijk,ni,nj,nk->n", self.T3, g, g, g) / 6.0
        if self.T4 is not None:
            w = w + np.einsum("ijkl,ni,nj,nk,nl->n", self.T4, g, g, g, g) / 24.0
        return self.E0 + self.V * w


@dataclass(frozen=True)
class ContactNetworkEnergy:
    """Affine Hertz contact network: E(de) = sum (2/5) n_H (delta + l m.g)_+^(5/2) (J).

    n_H N/m^1.5; overlaps (Nc,) m at the probe point (> 0); lengths (Nc,) m
    (branch lengths); normals (Nc, 3); V m^3.  Compression-positive de
    shortens a branch by l n.de.n, so the overlap grows by that much.  Exact
    derivatives at de = 0: sigma, C, T3, T4 (Pa).  Contacts open when a probe
    exceeds their overlap strain delta / l: the realistic non-smoothness.
    """

    n_H: float
    overlaps: np.ndarray
    lengths: np.ndarray
    normals: np.ndarray
    V: float

    @property
    def m(self):
        return contact_voigt(self.normals)

    @property
    def E0(self) -> float:
        return float(np.sum(0.4 * self.n_H * self.overlaps ** 2.5))

    def energy(self, de) -> np.ndarray:
        g = engineering(np.atleast_2d(de))
        gam = self.overlaps[None, :] + self.lengths[None, :] * (g @ self.m.T)
        gam = np.maximum(gam, 0.0)
        return 0.4 * self.n_H * np.sum(gam ** 2.5, axis=1)

    def _w(self, power: float, coef: float, order: int):
        return coef * self.n_H * self.overlaps ** power * self.lengths ** order / self.V

    @property
    def sigma(self):
        return self._w(1.5, 1.0, 1) @ self.m

    @property
    def C(self):
        w = self._w(0.5, 1.5, 2)
        return np.einsum("a,ai,aj->ij", w, self.m, self.m)

    @property
    def T3(self):
        w = self._w(-0.5, 0.75, 3)
        m = self.m
        return np.einsum("a,ai,aj,ak->ijk", w, m, m, m)

    @property
    def T4(self):
        w = self._w(-1.5, -0.375, 4)
        m = self.m
        return np.einsum("a,ai,aj,ak,al->ijkl", w, m, m, m, m)

    def taylor(self, order: int = 4) -> TaylorEnergy:
        """Its Taylor expansion to ``order`` (2, 3 or 4) at de = 0."""
        return TaylorEnergy(self.E0, self.V, self.sigma, self.C,
                            self.T3 if order >= 3 else None, self.T4 if order >= 4 else None)


def random_network(n_contacts: int = 4000, eps_c: float = 1e-2, radius: float = 250e-6,
                   young: float = 7e9, poisson: float = 0.3, anisotropy: float = 0.3,
                   seed: int = 0) -> ContactNetworkEnergy:
    """A synthetic Hertz network at mean overlap strain ``eps_c`` = <delta> / (2R).

    Normals: uniform on the sphere, then stretched along axis 3 by
    (1 + anisotropy) (a transversely isotropic fabric); overlaps
    delta = 2 R eps_c X with X exponential (mean 1), so there are contacts
    at every small overlap (they open under large probes); branch 2R; the
    volume is that of n_contacts / 3 spheres (coordination 6) at relative
    density 0.64.
    """
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(n_contacts, 3))
    n[:, 2] *= 1.0 + anisotropy
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    x = rng.exponential(size=n_contacts)
    overlaps = 2 * radius * eps_c * np.maximum(x, 1e-6)
    n_h = young * math.sqrt(2 * radius) / (3 * (1 - poisson ** 2))
    n_spheres = n_contacts / 3.0
    V = n_spheres * (4.0 / 3.0) * math.pi * radius ** 3 / 0.64
    return ContactNetworkEnergy(n_h, overlaps, np.full(n_contacts, 2 * radius), n, V)


def synthetic_rows(energy, probe_set: str = "paper9", magnitude: float = 1e-4,
                   scheme: str = "central", noise: float = 0.0, rng=None,
                   step: int = 0) -> tuple[list[dict], float]:
    """Probe rows (probes.csv columns) of a synthetic energy and the (noisy) E0.

    energy: TaylorEnergy or ContactNetworkEnergy (anything with .energy(de)
    and .E0).  noise: sd of each energy relative to |E0| (gaussian, seeded
    by ``rng``).  Returns (rows, E0).
    """
    rng = np.random.default_rng(rng)
    signs = probe_signs(scheme)
    rows = []
    for name, unit in PROBE_SETS[probe_set]:
        for s in signs:
            de = s * magnitude * np.asarray(unit, float)
            rows.append({"step": step, "probe": name, "sign": s,
                         **dict(zip(STRAIN_COLUMNS, de)), "residual": 0.0, "iterations": 0,
                         "seconds": 0.0, "flag": "", "_de": de})
    E = energy.energy(np.array([r.pop("_de") for r in rows]))
    E0 = float(energy.E0)
    if noise:
        E = E + rng.normal(scale=noise * abs(E0), size=E.shape)
        E0 = E0 + float(rng.normal(scale=noise * abs(E0)))
    for r, e in zip(rows, E):
        r["energy"] = float(e)
    return rows, E0


# --- the magnitude study ------------------------------------------------------------------

@dataclass(frozen=True)
class MagnitudeCurve:
    """Error of the probe estimate of C against the probe magnitude h.

    magnitudes (k,); error (k,) = root-mean-square relative error
    sqrt(E |dC|^2) / |C| over the nine orthotropic components (``metric``
    'frobenius') or the largest per-component relative rms error
    ('max_relative'); truncation (k,) the noise-free part; roundoff (k,) the
    noise part; mc_error (k,) a Monte Carlo estimate when n_samples > 0 (else
    empty); best_magnitude, best_error at the minimum of ``error``.
    """

    magnitudes: np.ndarray
    error: np.ndarray
    truncation: np.ndarray
    roundoff: np.ndarray
    mc_error: np.ndarray
    best_magnitude: float
    best_error: float
    scheme: str
    noise: float
    metric: str

    def error_at(self, h: float) -> float:
        """log-log interpolation of ``error`` at magnitude h."""
        return float(np.exp(np.interp(math.log(h), np.log(self.magnitudes), np.log(self.error))))

    def ratio_at(self, h: float) -> float:
        """error_at(h) / best_error."""
        return self.error_at(h) / self.best_error


DEFAULT_MAGNITUDES = np.logspace(-8, -2, 61)


def magnitude_error_curve(magnitudes=None, *, energy=None, scheme: str = "central",
                          probe_set: str = "paper9", noise: float = DEFAULT_ENERGY_NOISE,
                          noise_model="gaussian", metric: str = "frobenius",
                          n_samples: int = 0, seed: int = 0) -> MagnitudeCurve:
    """Error of C from probes of magnitude h, truncation against round-off.

    magnitudes  probe magnitudes h (default 1e-8 .. 1e-2, 61 values)
    energy      a synthetic energy (TaylorEnergy / ContactNetworkEnergy; its
                exact C is the reference); default random_network() (mean
                overlap strain 1e-2, exponential overlaps)
    scheme      'central' or 'one-sided' (the wall stress = the exact sigma)
    noise       sd of every energy (E0 and each probe) relative to |E0|
    noise_model 'gaussian' or 'uniform' (both: independent, sd = noise |E0|;
                the rms error is then exact, from the linear estimator), or a
                callable (rng, energies, E0) -> (noisy energies, noisy E0)
                (Monte Carlo only: set n_samples)
    metric      'frobenius' or 'max_relative' (see MagnitudeCurve)
    n_samples   Monte Carlo repetitions reported in mc_error (0: none)
    """
    hs = np.asarray(DEFAULT_MAGNITUDES if magnitudes is None else magnitudes, float)
    if energy is None:
        energy = random_network()
    C_ref = np.asarray(energy.C)
    ref = np.array([C_ref[i, j] for i, j in _ORTHO9_IJ])
    sigma_ref = np.asarray(energy.sigma)
    rng = np.random.default_rng(seed)
    analytic = noise_model in ("gaussian", "uniform")
    if not analytic and not callable(noise_model):
        raise ValueError(f"noise_model={noise_model!r}: 'gaussian', 'uniform' or a callable")
    if not analytic and n_samples <= 0:
        raise ValueError("a callable noise_model needs n_samples > 0")

    def norm(err_sq):  # err_sq: (9,) expected squared errors
        if metric == "frobenius":
            return math.sqrt(float(err_sq.sum()) / float(ref @ ref))
        if metric == "max_relative":
            return math.sqrt(float(np.max(err_sq / np.maximum(ref ** 2, 1e-300))))
        raise ValueError(f"metric={metric!r}: 'frobenius' or 'max_relative'")

    trunc, round_, total, mc = [], [], [], []
    for h in hs:
        rows, E0 = synthetic_rows(energy, probe_set, h, scheme)
        data = ProbeData.from_rows(rows)
        lin = _Linear(data, energy.V, scheme, _ORTHO9_IJ,
                      sigma_ref if scheme == "one-sided" else None,
                      np.flatnonzero(data.sign > 0) if scheme == "one-sided" else None)
        x, _, _ = lin.solve(data.energy, E0)
        dt = _ortho_vector(x, lin.ij) - ref
        sd = noise * abs(E0)
        gain = _ortho_vector(lin.noise_gain(), lin.ij) * sd
        trunc.append(norm(dt ** 2))
        round_.append(norm(gain ** 2))
        if analytic:
            total.append(norm(dt ** 2 + gain ** 2))
        if n_samples > 0:
            errs = np.zeros(9)
            for _ in range(n_samples):
                if analytic:
                    draw = (rng.normal(size=len(data.energy) + 1) if noise_model == "gaussian"
                            else rng.uniform(-math.sqrt(3), math.sqrt(3),
                                             size=len(data.energy) + 1))
                    En, E0n = data.energy + sd * draw[:-1], E0 + sd * draw[-1]
                else:
                    En, E0n = noise_model(rng, data.energy.copy(), E0)
                xn, _, _ = lin.solve(En, E0n)
                errs += (_ortho_vector(xn, lin.ij) - ref) ** 2
            mc.append(norm(errs / n_samples))
    err = np.array(total) if analytic else np.array(mc)
    k = int(np.argmin(err))
    return MagnitudeCurve(hs, err, np.array(trunc), np.array(round_), np.array(mc),
                          float(hs[k]), float(err[k]), scheme, float(noise), metric)
