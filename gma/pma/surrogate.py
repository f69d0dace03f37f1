"""Unjammed compaction steps relaxed on a harmonic surrogate of the Hertz energy
(``pma.unjammed_surrogate``, off by default).

Why.  The Hertz energy 0.4 n g^2.5 is degenerate at zero overlap g (force ~ g^1.5,
stiffness ~ g^0.5 -> 0), so a minimiser approaches the zero-energy set of an unjammed
packing slowly: at the paper scale the last unjammed increment of the die took 163,308
L-BFGS evaluations to bring the energy below the unjammed floor.  Whether a configuration
without overlaps exists in a box does not depend on the repulsive law, and the harmonic
energy

    E_h = sum 0.5 k_pp g^2 + sum 0.5 k_pw h^2,   k = n sqrt(REFERENCE_OVERLAP R)

(the Hertz contact's secant stiffness at the reference overlap, so that the residual's force
floor is the same) has the same zero set, walls included, and does not degenerate there.

What.  Where the step starts from an unjammed state (a state below the floor, mapped into
the step's box), E_h is minimised with L-BFGS from that start, at most
``pma.unjammed_surrogate`` evaluations, and stopped at the first configuration whose *Hertz*
energy is below the floor: a Hertz state of the step, unjammed by the same criterion as
every other (gma.geometry.classify_state).  If the budget runs out first, or E_h reaches a
minimum above zero (the packing jams in this step), the surrogate's work is dropped and the
Hertz relaxation runs from the same start as without the surrogate: a jammed state is always
a Hertz minimum reached from the mapped unjammed state, never from the surrogate's.

What it changes.  The two laws share their zero set, not their paths to it: the unjammed
configuration reached is another one (equally valid) than the Hertz relaxation's, so the
path after it is another sample of the same protocol.  docs/jamming.md measures it.
"""
from __future__ import annotations

import numpy as np

from gma.pma import compiled, kernel, periodic
from gma.pma.minimize import MinimizeResult, NewtonOptions
from gma.pma.system import System

# The overlap (in R) at which the surrogate's spring has the Hertz contact's secant stiffness.
REFERENCE_OVERLAP = 1e-3
# The surrogate's residual at which E_h is taken as converged to a minimum above zero.
SURROGATE_TOLERANCE = 1e-6


class BelowFloor(Exception):
    """A configuration with a Hertz energy below the unjammed floor was evaluated."""

    def __init__(self, x):
        super().__init__("Hertz energy below the unjammed floor")
        self.x = x


class HarmonicSystem(System):
    """The walled System of ``system``'s spheres and walls with the harmonic energy E_h for the
    minimiser (module docstring); contacts, rattlers and split are the System's (they are
    geometric).  ``fun`` raises BelowFloor at the first configuration whose Hertz energy is
    below ``hertz_floor``."""

    def __init__(self, system: System, hertz_floor: float,
                 reference_overlap: float = REFERENCE_OVERLAP):
        super().__init__(system.radii, system.law, system.wall_points, system.wall_normals,
                         system.centre, skin=system.skin, backend="compiled",
                         ordering=system.ordering)
        root = np.sqrt(reference_overlap * self.radius)
        self.k_pp, self.k_pw = self.law.n_pp * root, self.law.n_pw * root
        self.hertz_floor = float(hertz_floor)

    def fun(self, xf):
        self.evaluations += 1
        x = np.asarray(xf, dtype=float).reshape(self.n, 3)
        E, E_hertz, g, f_sum, count = compiled.harmonic_energy_gradient(
            x, self.radii, *self.candidates(x), self.wall_points, self.wall_normals,
            self.law.n_pp, self.law.n_pw, self.k_pp, self.k_pw, self._wall_lists)
        if E_hertz < self.hertz_floor:
            raise BelowFloor(x.copy())
        self._fast_x = x.copy()
        self._fast_mean_force = f_sum / count if count else None
        return E, g.ravel()

    def hess(self, xf, dofs):
        raise NotImplementedError("the surrogate is minimised with L-BFGS only")

    hess_psd = hess


class PeriodicHarmonicSystem(periodic.PeriodicSystem):
    """HarmonicSystem's periodic twin: ``system``'s spheres in its cell with E_h."""

    def __init__(self, system: periodic.PeriodicSystem, hertz_floor: float):
        super().__init__(system.radii, system.n_h, system.H, skin=system._skin,
                         backend="compiled")
        self.k_h = self.n_h * np.sqrt(REFERENCE_OVERLAP * self.radius)
        self.hertz_floor = float(hertz_floor)

    def fun(self, xf):
        self.evaluations += 1
        x = np.asarray(xf, dtype=float).reshape(self.n, 3)
        p = self.pairs(x)
        E, E_hertz, g, f_sum, count = periodic.harmonic_energy_gradient_compiled(
            x, self.radii, p, self._shift, self.n_h, self.k_h)
        if E_hertz < self.hertz_floor:
            raise BelowFloor(x.copy())
        self._fast = (x.copy(), f_sum / count if count else None)
        return E, g.ravel()

    def hess(self, xf, dofs):
        raise NotImplementedError("the surrogate is minimised with L-BFGS only")

    hess_psd = hess


def hertz_energy(system, x) -> float:
    """The Hertz energy (J) of positions x (N, 3) in the system's walls or cell, from a contact
    search of its own (the system's neighbour list and caches are left as they are, so a run
    that asks this takes the same path as one that does not)."""
    x = np.asarray(x, dtype=float).reshape(-1, 3)
    if isinstance(system, periodic.PeriodicSystem):
        c = periodic.find_contacts(x, system.H, system.radii,
                                   periodic.candidate_pairs(x, system.H, system.radii, 0.0))
        return float(periodic.energy(c, system.n_h))
    pairs = kernel.candidate_pairs(x, system.radii, 0.0)
    c = kernel.find_contacts(x, system.radii, pairs, system.wall_points, system.wall_normals)
    return float(sum(kernel.energies(c, system.law)))


def relax_unjammed(system, x, budget: int, floor: float) -> tuple[MinimizeResult | None, int]:
    """The surrogate phase of a step that starts from an unjammed state x (N, 3), in the
    system's walls or periodic cell: (a MinimizeResult of the Hertz energy at a configuration
    below ``floor``, or None; the evaluations spent).  None: the budget ran out or E_h
    converged above zero; the caller relaxes the Hertz energy from x."""
    h = (PeriodicHarmonicSystem(system, floor) if isinstance(system, periodic.PeriodicSystem)
         else HarmonicSystem(system, floor))
    options = NewtonOptions(max_iterations=0, first_order_until=SURROGATE_TOLERANCE,
                            first_order_iterations=int(budget))
    try:
        h.relax(x, SURROGATE_TOLERANCE, options)
    except BelowFloor as stop:
        xf = stop.x.ravel()
        E, g = system.fun(xf)
        res = MinimizeResult(x=xf, energy=E, grad=g, residual=system.residual(xf, g),
                             converged=False, iterations=1,
                             fallback_iterations=h.evaluations, evaluations=h.evaluations + 1,
                             below_floor=True,
                             message="energy below the floor (harmonic surrogate)")
        return res, h.evaluations
    return None, h.evaluations
