"""The one place where the project's conventions are stated.

Everything else imports these names; nothing else restates them.

Units
    SI everywhere: m, Pa, N, J, s.

Signs
    Compression is positive for strain and stress in every record and report.
    A positive ``de33`` shortens the box along axis 3: the deformation applied
    to the box and the particles is ``x' = c + (I - de) (x - c)``, with ``de``
    the symmetric (tensor, not engineering) strain increment. An engine that
    works tension-positive flips the sign once, in its adapter.

Strain measure along the compaction path
    ``eps33 = 1 - lz / lz0`` (nominal strain of the box height; the lateral
    walls stay), so the relative density is ``rho0 / (1 - eps33)``.

Voigt notation
    Order 11, 22, 33, 23, 13, 12.  Stress and stiffness use tensor components
    (C44 = C2323); strain uses engineering shear (gamma_23 = 2 eps_23), so
    ``sigma_v = C_v @ eps_v`` and compliance shear terms carry the factors
    (S44 = 4 S2323).  Transverse isotropy is about axis 3:
    C11 = C22, C13 = C23, C44 = C55, C66 = (C11 - C12) / 2.

Stiffness components
    The nine of an orthotropic C are named and ordered ``ORTHO9`` (C11, C22,
    C33, C44, C55, C66, C12, C13, C23); ``VOIGT_INDEX`` gives each one's
    (row, column) in the (6, 6) Voigt matrix.

Walls
    Six planes, ids 0..5 in the order x-, x+, y-, y+, z-, z+; each is a point
    on its inner face and a unit normal pointing into the box.  In contact
    records a wall is the particle id ``-1 - wall_id`` (so -1 .. -6).

Probe sets
    Each perturbation is a symmetric tensor strain increment of unit
    magnitude (times the scene's probe magnitude h).  ``paper9`` is the
    paper's set: six single components and three normal pairs.  The
    ``central`` scheme relaxes each perturbation at +h and -h, ``one-sided``
    at +h alone (``probe_signs``).

Effects
    Both engines simulate frictionless Hertz spheres in a rigid frictionless
    die without gravity; meta.json names these ``EFFECTS``.
"""
from __future__ import annotations

import numpy as np

VOIGT_ORDER = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))
VOIGT_LABELS = ("11", "22", "33", "23", "13", "12")
STRAIN_COLUMNS = ("de11", "de22", "de33", "de23", "de13", "de12")

ORTHO9 = ("C11", "C22", "C33", "C44", "C55", "C66", "C12", "C13", "C23")
VOIGT_INDEX = {"C11": (0, 0), "C22": (1, 1), "C33": (2, 2), "C44": (3, 3), "C55": (4, 4),
               "C66": (5, 5), "C12": (0, 1), "C13": (0, 2), "C23": (1, 2)}

EFFECTS = ("hertz_normal_contact", "rigid_frictionless_walls")
#: the effects simulated per container (scene ``loading.container``)
CONTAINER_EFFECTS = {"walls": EFFECTS, "periodic": ("hertz_normal_contact", "periodic_cell")}


def effects_of(scene) -> tuple[str, ...]:
    """meta.json's effects of a scene: Hertz contacts and the container's boundary."""
    return CONTAINER_EFFECTS[getattr(scene.loading, "container", "walls")]

WALL_NAMES = ("x-", "x+", "y-", "y+", "z-", "z+")
N_WALLS = 6


def wall_particle_id(wall_id: int) -> int:
    """Particle id used for wall ``wall_id`` (0..5) in contact records: -1..-6."""
    return -1 - int(wall_id)


def _unit(**components: float) -> tuple[float, ...]:
    """Tensor strain components in STRAIN_COLUMNS order from keywords like e11=1."""
    return tuple(float(components.get("e" + lab, 0.0)) for lab in VOIGT_LABELS)


# name -> tensor strain components (de11, de22, de33, de23, de13, de12) of the
# unit perturbation.  Shear entries are tensor components: e23 = 1 means
# eps_23 = eps_32 = 1 (engineering gamma_23 = 2).
PROBE_SETS: dict[str, tuple[tuple[str, tuple[float, ...]], ...]] = {
    "paper9": (
        ("11", _unit(e11=1)),
        ("22", _unit(e22=1)),
        ("33", _unit(e33=1)),
        ("23", _unit(e23=1)),
        ("13", _unit(e13=1)),
        ("12", _unit(e12=1)),
        ("11+22", _unit(e11=1, e22=1)),
        ("11+33", _unit(e11=1, e33=1)),
        ("22+33", _unit(e22=1, e33=1)),
    ),
    # Only normal perturbations: enough for C11..C33, C12, C13, C23.
    "normal6": (
        ("11", _unit(e11=1)),
        ("22", _unit(e22=1)),
        ("33", _unit(e33=1)),
        ("11+22", _unit(e11=1, e22=1)),
        ("11+33", _unit(e11=1, e33=1)),
        ("22+33", _unit(e22=1, e33=1)),
    ),
}
# Every pair of Voigt components: 6 singles + 15 pairs, the full 21 of a
# general anisotropic C (over-determined for the nine of an orthotropic one).
PROBE_SETS["full21"] = tuple(
    [(lab, _unit(**{"e" + lab: 1})) for lab in VOIGT_LABELS]
    + [
        (f"{a}+{b}", _unit(**{"e" + a: 1, "e" + b: 1}))
        for i, a in enumerate(VOIGT_LABELS)
        for b in VOIGT_LABELS[i + 1:]
    ]
)

PROBE_SCHEMES = ("central", "one-sided")


def probe_signs(scheme: str) -> tuple[int, ...]:
    """Signs of h at which each perturbation is relaxed: (1, -1) central, (1,) one-sided."""
    return (1, -1) if scheme == "central" else (1,)


def strain_tensor(components) -> np.ndarray:
    """(3, 3) symmetric tensor from (de11, de22, de33, de23, de13, de12)."""
    e11, e22, e33, e23, e13, e12 = (float(c) for c in components)
    return np.array([[e11, e12, e13], [e12, e22, e23], [e13, e23, e33]])


def affine_map(strain_increment: np.ndarray) -> np.ndarray:
    """Deformation gradient (3, 3) of a compression-positive strain increment.

    ``x' = c + F (x - c)`` with ``F = I - de``.
    """
    return np.eye(3) - np.asarray(strain_increment, dtype=float)


def relative_density_from_eps33(rho0: float, eps33: float) -> float:
    """Relative density after nominal axial strain eps33 with fixed lateral walls."""
    return rho0 / (1.0 - eps33)
