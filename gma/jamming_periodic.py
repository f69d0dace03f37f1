"""Isotropic jamming of frictionless monodisperse Hertz spheres in a periodic cube.

The engine (gma.pma.periodic) held against the jamming literature: O'Hern,
Silbert, Liu and Nagel, PRE 68, 011306 (2003).  No walls, no die: a periodic
cube, so the packing is isotropic and the only control parameter is the
packing fraction phi.

Protocol (one seed, one size N)
    1. Start: N centres uniform in a cube at phi = PHI_START (0.70, well above
       jamming) from ``numpy.random.default_rng(seed)``, relaxed (an infinitely
       fast quench).
    2. Jamming point of that configuration: bisection on phi between PHI_LOW
       (unjammed) and the start (jammed).  Each trial rescales the latest
       *jammed* state (the bracket's upper end) affinely, cell and positions
       together, to the trial phi and relaxes it at fixed cell (a
       decompression: the contact network is followed down to where it stops
       carrying load).  The relaxed state is classified by
       gma.geometry.classify_state: 'unjammed' when its elastic energy is below
       the floor UNJAMMED_ENERGY_PER_PARTICLE n_H R^2.5 per particle, 'jammed'
       when above it with the residual below TRIAL_TOL.  Unjammed moves the
       lower end up, anything else the upper end down ('not_converged' counts
       as carrying load, flagged, and its state is not used as a start) until
       (phi_hi - phi_lo) <= PHI_RTOL phi_hi.  phi_J is the midpoint; Z_J and
       the rattlers are those of the jammed upper end.
    3. Above jamming: from that jammed state, affine compression to
       phi_J + dphi for dphi log-spaced (``dphi_grid``), each state reached
       from the previous one and relaxed to STATE_TOL; at each the virial
       pressure p = tr(sigma) / 3, the exact tangent (periodic.tangent, with its
       non-affine part) and its isotropic (Voigt) averages B, G
       (``isotropic_moduli``), the coordination Z with rattlers removed
       (gma.geometry.contact_statistics: fewer than 4 contacts, removed
       iteratively) and Z - 6, G / B.

Energy floor and the smallest dphi.  The floor 1e-13 n_H R^2.5 per particle is
reached by a random packing (about 3 loaded contacts per particle) at an
overlap of about 6e-6 R, i.e. about dphi = 6e-6 above the point where the
packing first carries load: the bisection finds the *floor crossing*, not the
onset itself (for FCC the offset is exact: ``fcc_floor_phi``).  dphi is
measured from that crossing, so in the first decade above 1e-5 the true
distance to the onset is larger by up to ~60 % and the local exponents there
are biased low (a quantity ~ (dphi + delta)^beta has the local slope beta dphi
/ (dphi + delta)).  DPHI_MIN = 1e-5 is kept as the brief's and the paper's
range start; the decade [1e-5, 1e-4) is reported, but read with that in mind.

Moduli.  periodic.tangent's C is the second derivative of the relaxed energy per
volume with respect to the cell's strain, Voigt order 11 22 33 23 13 12, tensor
components (C44 = C2323), so the standard isotropic averages of a Voigt
stiffness apply: B = (C11+C22+C33 + 2 (C12+C13+C23)) / 9, G = ((C11+C22+C33) -
(C12+C13+C23) + 3 (C44+C55+C66)) / 15 (for an isotropic C, B = lambda + 2 mu /
3 and G = mu exactly).  Under the pressure p that is not the tangent of the
Cauchy stress, which O'Hern et al. measure (B = phi dp/dphi, G = d tau /
d gamma); the two differ by terms of order p (periodic.cauchy_stress_tangent),
small next to B (p / B ~ dphi) but not next to G far from jamming (p / G ~
dphi^(1/2)).  Both are kept: B, G from C (the brief) and B_cauchy, G_cauchy
from the Cauchy stress tangent.

Finite size.  A jammed periodic packing of N' non-rattlers needs N_iso =
3 (N' - 1) + 1 contacts (Goodrich, Liu and Nagel, PRL 109, 095704, 2012: 3
global translations, plus one for a positive pressure), so at jamming Z_J = 6 -
4 / N', below 6: Z - 6 is then negative close to jamming and has no power law
there; Z - Z_iso(N') = 2 (N_c - N_iso) / N' is recorded too.  At fixed cell
shape a jammed packing can have a negative shear modulus (Dagois-Bohy et al.,
PRL 109, 095703, 2012), most often near jamming and at small N: such states are
kept in the CSV and drop out of the log-log fits (counted in the exponent
table).

Exponents (gma.jamming.exponent_fit): per seed, least squares in log-log, the
interval Student's t over the seeds (95 %), over the whole range and per decade
of dphi, compared with gma.jamming.HERTZ_EXPONENTS.

CLI: ``python -m gma.jamming_periodic --sizes 128,512,2048 --seeds 1,2,3,4 --out
reports/jamming`` writes states.csv (every state), jamming.csv (every jamming
point), exponents.csv, summary.md and jamming.png; it skips the (N, seed) whose
rows are complete in the CSVs.  An (N, seed) in progress keeps its bracket after every bisection
trial and its last state after every state in ``progress/N<N>_seed<seed>.npz`` of --out
(:class:`SeedProgress`); interrupted, it resumes from there with the trials and states an
uninterrupted run would make, and one without that file is redone from its start.  A
progress file past its bisection carries its jamming point, so one copied to another --out
without the CSVs' rows resumes there: the jamming point's row is rewritten from it and the
states are redone from it, the bisection kept.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from gma import geometry, hertz
from gma.pma import periodic
from gma.pma.minimize import NewtonOptions, minimize

# The project's paper material (scenes/paper.toml).  Exponents do not depend on it; the
# moduli and the pressure scale as n_H / R^(1/2) = E / (3 (1 - nu^2)) sqrt(2).
RADIUS = 250e-6
YOUNG = 7e9
POISSON = 0.30
# Start well above any random close packing (about 0.64) so that the quench jams.
PHI_START = 0.70
# Lower end of the bisection's bracket: below random loose packing, so unjammed (moved
# down by PHI_LOW_STEP if it is not).
PHI_LOW = 0.60
PHI_LOW_STEP = 0.05
# Relative width of the final bracket in phi (the brief's 1e-6): well below the energy
# floor's own offset (~6e-6, module docstring), so the bisection is not what limits phi_J.
PHI_RTOL = 1e-6
# Residual (max net force over the mean contact force) of the bisection's trials: the
# classification needs only jammed or not; 1e-8 is reached in a few Newton steps.
TRIAL_TOL = 1e-8
# Residual of the measured states: the tangent assumes a minimum (periodic.EQUILIBRIUM_TOL
# is 1e-6); 1e-10 leaves the force balance error four decades below that.
STATE_TOL = 1e-10
MAX_ITERATIONS = 1000
# L-BFGS evaluations a relaxation may spend before Newton (scenes/paper.toml's budget for the
# same reason): at N = 7,357 the minimiser's default of 20,000 ran out within 1e-4 of the onset,
# and Newton from there stagnated, leaving the state at phi_J + 1e-5 not converged (2.8e-3 after
# 20,000 evaluations and 30 Newton steps) and five of the bisection's trials too.  A relaxation
# that needs fewer is unchanged by it.
FIRST_ORDER_ITERATIONS = 400_000
# dphi range and sampling (module docstring for the lower end).
DPHI_MIN = 1e-5
DPHI_MAX = 1e-1
PER_DECADE = 4
# Smallest N whose cell holds the minimum image up to phi_J + DPHI_MAX (half the cube's
# width above 2 R): N 4/3 pi R^3 / 0.75 > (4 R)^3 needs N > 11.5; 16 leaves room for a skin.
MIN_N = 16
CONFIDENCE = 0.95

STATE_COLUMNS = ["N", "seed", "phi_J", "dphi", "phi", "p", "B", "G", "G_over_B", "B_cauchy",
                 "G_cauchy", "Z", "Z_minus_6", "Z_minus_Z_iso_N", "n_rattlers", "n_contacts",
                 "n_isostatic", "energy", "residual", "converged", "flags", "seconds",
                 "cpu_seconds"]
JAMMING_COLUMNS = ["N", "seed", "phi_J", "phi_unjammed", "phi_jammed", "half_width", "Z_J",
                   "n_rattlers", "n_contacts", "n_isostatic", "excess_contacts", "energy_J",
                   "energy_floor", "p_J", "n_trials", "flags", "seconds", "cpu_seconds"]
EXPONENT_COLUMNS = ["quantity", "N", "decade", "exponent", "lo", "hi", "expected", "agrees",
                    "n_samples", "n_points", "n_nonpositive"]
# quantity name in gma.jamming.HERTZ_EXPONENTS -> states.csv column; the extras carry the
# same expected exponents (module docstring: finite size, Cauchy moduli).
QUANTITIES = {"pressure": "p", "bulk_modulus": "B", "shear_modulus": "G",
              "excess_coordination": "Z_minus_6", "shear_to_bulk": "G_over_B"}
EXTRAS = {"excess_coordination_finite_n": ("Z_minus_Z_iso_N", "excess_coordination"),
          "bulk_modulus_cauchy": ("B_cauchy", "bulk_modulus"),
          "shear_modulus_cauchy": ("G_cauchy", "shear_modulus")}


# --------------------------------------------------------------------------
# cells and packing fractions

def material(radius: float = RADIUS, young: float = YOUNG, poisson: float = POISSON):
    """(radius m, n_H N/m^1.5) of the spheres."""
    return float(radius), hertz.hertz_constant(young, poisson, radius)


def particle_volume(radii) -> float:
    return float(np.sum(4.0 / 3.0 * np.pi * np.asarray(radii, dtype=float) ** 3))


def packing_fraction(system) -> float:
    """Solid volume over the cell's volume."""
    return particle_volume(system.radii) / system.volume


def cube(n: int, phi: float, radius: float) -> np.ndarray:
    """The cube (3, 3) holding n spheres of radius ``radius`` at packing fraction phi."""
    return np.eye(3) * (n * 4.0 / 3.0 * np.pi * radius ** 3 / phi) ** (1.0 / 3.0)


def rescale(system, x, phi: float) -> np.ndarray:
    """Positions at packing fraction phi: cell and positions scaled together about the
    origin (fractional coordinates kept), from the system's current cell; the system's
    cell is set to the new one.  phi is computed from the cell each time, so repeated
    rescalings do not drift."""
    s = (packing_fraction(system) / float(phi)) ** (1.0 / 3.0)
    # F = I - de = s I
    return system.deform(np.asarray(x, dtype=float).reshape(system.n, 3), (1.0 - s) * np.eye(3))


# --------------------------------------------------------------------------
# relaxation and classification

@dataclass
class Relaxed:
    """A relaxation at fixed cell: positions (N, 3), classify_state's state, energy J,
    residual (geometry.residual, the true one), the minimiser's counters."""

    x: np.ndarray
    state: str
    energy: float
    residual: float
    converged: bool
    iterations: int
    lbfgs_iterations: int
    seconds: float
    message: str


def relax(system, x, tol: float, max_iterations: int = MAX_ITERATIONS) -> Relaxed:
    """Minimise the energy at fixed cell from x (N, 3) and classify the result.

    The minimisation stops as soon as the energy is below the unjammed floor
    (gma.pma.minimize's ``energy_floor``): the minimiser only lowers the energy, so the
    relaxed state is then unjammed whatever further iterations would do, and an unloaded
    packing has no force scale for its residual to fall against (geometry.classify_state's
    reason), so without this stop it would crawl towards E = 0.
    """
    t0 = time.perf_counter()
    n, R = system.n, system.radius
    floor = geometry.unjammed_energy_floor(n, system.n_h, R)
    options = NewtonOptions(max_iterations=max_iterations, block=3, first_order_until=1e-3,
                            first_order_iterations=FIRST_ORDER_ITERATIONS, energy_floor=floor)
    r = minimize(system.fun, system.hess, np.asarray(x, dtype=float).ravel(), system.residual,
                 tol, options, split=system.split, hess_psd=system.hess_psd, x_scale=R,
                 max_step=0.25 * R)
    res = system.residual(r.x, r.grad)
    state = geometry.classify_state(r.energy, n, system.n_h, R, res, tol)
    return Relaxed(r.x.reshape(n, 3), state, float(r.energy), float(res),
                   state != geometry.STATE_NOT_CONVERGED, int(r.iterations),
                   int(r.fallback_iterations), time.perf_counter() - t0, r.message)


def random_start(n: int, seed: int, phi: float = PHI_START, radius: float = RADIUS,
                 n_h: float | None = None, tol: float = TRIAL_TOL):
    """(system, relaxed) of n centres uniform in the cube at phi from default_rng(seed),
    relaxed.  Raises ValueError if that is not jammed (phi too low for a packing)."""
    if n_h is None:
        n_h = material(radius)[1]
    H = cube(n, phi, radius)
    x = np.random.default_rng(seed).uniform(0.0, 1.0, (n, 3)) @ H.T
    system = periodic.PeriodicSystem(np.full(n, radius), n_h, H)
    r = relax(system, x, tol)
    if r.state != geometry.STATE_JAMMED:
        raise ValueError(f"random start N = {n}, seed {seed} at phi = {phi}: relaxed state is "
                         f"{r.state} ({r.message}); start at a higher packing fraction")
    return system, r


# --------------------------------------------------------------------------
# network statistics and moduli

def network(system, x) -> dict:
    """Z with rattlers removed (gma.geometry.contact_statistics), the rattlers, the
    network's contacts, the finite-size isostatic count 3 (N' - 1) + 1 and Z_iso(N')."""
    c = system.contacts(x)
    st = geometry.contact_statistics(c.i, c.j, system.n)
    n_net = system.n - st["n_rattlers"]
    n_c = int(round(st["coordination"] * n_net / 2)) if n_net else 0
    n_iso = 3 * (n_net - 1) + 1 if n_net else 0
    return {"Z": float(st["coordination"]), "n_rattlers": int(st["n_rattlers"]),
            "n_contacts": n_c, "n_isostatic": n_iso, "n_network": n_net,
            "Z_iso_N": 2.0 * n_iso / n_net if n_net else math.nan}


def isotropic_moduli(C) -> tuple[float, float]:
    """(B, G) Pa: Voigt isotropic averages of a (6, 6) stiffness in tensor components
    (module docstring).  A non-symmetric matrix (the Cauchy stress tangent) enters through
    its symmetric part, which is what the formulas' sums see."""
    C = np.asarray(C, dtype=float)
    C = 0.5 * (C + C.T)
    d = C[0, 0] + C[1, 1] + C[2, 2]
    o = C[0, 1] + C[0, 2] + C[1, 2]
    s = C[3, 3] + C[4, 4] + C[5, 5]
    return float((d + 2.0 * o) / 9.0), float((d - o + 3.0 * s) / 15.0)


# --------------------------------------------------------------------------
# the jamming point

@dataclass
class JammingPoint:
    """The bracket of the jamming packing fraction and the jammed state at its upper end."""

    n: int
    seed: int
    phi_j: float                 # the bracket's midpoint
    phi_unjammed: float
    phi_jammed: float
    half_width: float
    z_j: float                   # at the jammed end, rattlers removed
    n_rattlers: int
    n_contacts: int              # network contacts at the jammed end
    n_isostatic: int             # 3 (N' - 1) + 1
    energy_j: float
    energy_floor: float
    p_j: float
    trials: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    x: np.ndarray | None = None  # the jammed state's positions and cell (not written)
    H: np.ndarray | None = None

    def row(self) -> dict:
        return {"N": self.n, "seed": self.seed, "phi_J": self.phi_j,
                "phi_unjammed": self.phi_unjammed, "phi_jammed": self.phi_jammed,
                "half_width": self.half_width, "Z_J": self.z_j, "n_rattlers": self.n_rattlers,
                "n_contacts": self.n_contacts, "n_isostatic": self.n_isostatic,
                "excess_contacts": self.n_contacts - self.n_isostatic,
                "energy_J": self.energy_j, "energy_floor": self.energy_floor, "p_J": self.p_j,
                "n_trials": len(self.trials), "flags": ";".join(self.flags),
                "seconds": round(self.seconds, 3), "cpu_seconds": round(self.cpu_seconds, 3)}


@dataclass
class Bracket:
    """The bisection between trials, all a resumed bisection continues from: the lower end
    ``lo`` (while ``low_found`` is False, the next packing fraction to try for an unjammed
    lower end), the upper end and the jammed state there (positions, cell), the trials and
    flags so far, and the seconds spent on this (N, seed) up to here (the start's relaxation
    included)."""

    lo: float
    phi_hi: float
    x_hi: np.ndarray
    H_hi: np.ndarray
    low_found: bool = False
    trials: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    def trials_left(self, rtol: float) -> int:
        """Bisection trials still to make (the search for the lower end not counted)."""
        width, goal = self.phi_hi - self.lo, rtol * self.phi_hi
        return max(0, math.ceil(math.log2(width / goal))) if width > goal else 0


def start_bracket(system, x, phi_low: float = PHI_LOW, tol: float = TRIAL_TOL) -> Bracket:
    """The bracket before the first trial: the system's current packing fraction and ``x``
    (N, 3), which must be a relaxed jammed state, above; phi_low below."""
    n_h, R = system.n_h, system.radius
    phi_hi = packing_fraction(system)
    x_hi = np.asarray(x, dtype=float).reshape(system.n, 3)
    c = system.contacts(x_hi)
    e_hi = periodic.energy(c, n_h)
    if geometry.classify_state(e_hi, system.n, n_h, R, system.residual(x_hi.ravel(),
                               periodic.gradient(c, n_h).ravel()), tol) != geometry.STATE_JAMMED:
        raise ValueError(f"locate_jamming: the start at phi = {phi_hi:.6f} is not a relaxed "
                         f"jammed state")
    if not phi_low < phi_hi:
        raise ValueError(f"locate_jamming: phi_low {phi_low} is not below the start {phi_hi}")
    return Bracket(float(phi_low), phi_hi, x_hi.copy(), system.H.copy())


def locate_jamming(system, x, phi_low: float = PHI_LOW, rtol: float = PHI_RTOL,
                   tol: float = TRIAL_TOL, n: int | None = None, seed: int = -1,
                   log=None, bracket: Bracket | None = None, on_trial=None) -> JammingPoint:
    """Bisection of phi between phi_low and the system's current packing fraction, where
    ``x`` (N, 3) must be a relaxed jammed state (module docstring, step 2); or, given a
    ``bracket`` (x and phi_low then unused), from that bracket on, with the same trials as
    the bisection it was saved from.  ``on_trial(bracket)`` is called after every trial.
    The system's cell is left at the jammed end."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = system.n if n is None else n
    R, n_h = system.radius, system.n_h
    floor = geometry.unjammed_energy_floor(system.n, n_h, R)
    b = start_bracket(system, x, phi_low, tol) if bracket is None else bracket
    seconds0, cpu0 = b.seconds, b.cpu_seconds

    def trial(phi):
        system.set_cell(b.H_hi)
        xt = rescale(system, b.x_hi, phi)
        r = relax(system, xt, tol)
        b.trials.append({"phi": float(phi), "state": r.state, "energy": r.energy,
                         "residual": r.residual, "iterations": r.iterations,
                         "seconds": round(r.seconds, 3)})
        if r.state == geometry.STATE_NOT_CONVERGED and "not_converged_trials" not in b.flags:
            b.flags.append("not_converged_trials")
        return r

    def done(r):
        b.seconds = seconds0 + time.perf_counter() - t0
        b.cpu_seconds = cpu0 + time.process_time() - c0
        if log:
            left = b.trials_left(rtol) if b.low_found else "?"
            log(f"    trial {len(b.trials)}, phi = {b.trials[-1]['phi']:.8f}: {r.state:9s} "
                f"E / floor = {r.energy / floor:9.3g}, {r.iterations} it ({r.seconds:.2f} s); "
                f"bracket {b.phi_hi - b.lo:.1e} wide, {left} trials left")
        if on_trial is not None:
            on_trial(b)

    while not b.low_found:
        r = trial(b.lo)
        if r.state == geometry.STATE_UNJAMMED:
            b.low_found = True
        else:
            # jammed already at the lower end: it becomes the upper end
            b.flags.append("phi_low_moved")
            if r.state == geometry.STATE_JAMMED:
                b.phi_hi, b.x_hi, b.H_hi = b.lo, r.x, system.H.copy()
            b.lo -= PHI_LOW_STEP
            if b.lo <= 0.3:
                raise ValueError(f"locate_jamming: still jammed at phi = {b.lo + PHI_LOW_STEP}")
        done(r)
    while b.phi_hi - b.lo > rtol * b.phi_hi:
        mid = 0.5 * (b.lo + b.phi_hi)
        r = trial(mid)
        if r.state == geometry.STATE_UNJAMMED:
            b.lo = mid
        else:
            b.phi_hi = mid
            if r.state == geometry.STATE_JAMMED:
                # the next trials start from the jammed state nearest jamming
                b.x_hi, b.H_hi = r.x, system.H.copy()
            # a not-converged trial moves the bound but keeps the last jammed start;
            # phi_hi then marks a bound, not the jammed state's packing fraction
        done(r)
    system.set_cell(b.H_hi)
    flags = list(b.flags)
    phi_state = packing_fraction(system)
    if not math.isclose(phi_state, b.phi_hi, rel_tol=1e-12):
        flags.append("jammed_state_above_bracket")
    net = network(system, b.x_hi)
    c = system.contacts(b.x_hi)
    sigma = periodic.stress(c, n_h, system.volume)
    return JammingPoint(n, seed, 0.5 * (b.lo + b.phi_hi), b.lo, b.phi_hi,
                        0.5 * (b.phi_hi - b.lo), net["Z"], net["n_rattlers"], net["n_contacts"],
                        net["n_isostatic"], periodic.energy(c, n_h), floor,
                        float(np.trace(sigma) / 3.0), list(b.trials), flags,
                        seconds0 + time.perf_counter() - t0, cpu0 + time.process_time() - c0,
                        b.x_hi.copy(), b.H_hi.copy())


# --------------------------------------------------------------------------
# states above jamming

def dphi_grid(dphi_min: float = DPHI_MIN, dphi_max: float = DPHI_MAX,
              per_decade: int = PER_DECADE) -> np.ndarray:
    """Log-spaced dphi from dphi_min to dphi_max inclusive, per_decade points a decade."""
    if not (0 < dphi_min < dphi_max):
        raise ValueError(f"dphi range: need 0 < dphi_min < dphi_max, got {dphi_min}, {dphi_max}")
    k = max(1, int(round(per_decade * math.log10(dphi_max / dphi_min))))
    return np.logspace(math.log10(dphi_min), math.log10(dphi_max), k + 1)


@dataclass
class State:
    """One relaxed state at phi = phi_J + dphi (module docstring, step 3)."""

    dphi: float
    phi: float
    p: float
    B: float
    G: float
    B_cauchy: float
    G_cauchy: float
    Z: float
    n_rattlers: int
    n_contacts: int
    n_isostatic: int
    Z_iso_N: float
    energy: float
    residual: float
    converged: bool
    flags: list
    seconds: float
    cpu_seconds: float = math.nan
    C: np.ndarray | None = None

    def row(self, n: int, seed: int, phi_j: float) -> dict:
        return {"N": n, "seed": seed, "phi_J": phi_j, "dphi": self.dphi, "phi": self.phi,
                "p": self.p, "B": self.B, "G": self.G,
                "G_over_B": self.G / self.B if self.B else math.nan,
                "B_cauchy": self.B_cauchy, "G_cauchy": self.G_cauchy, "Z": self.Z,
                "Z_minus_6": self.Z - 6.0, "Z_minus_Z_iso_N": self.Z - self.Z_iso_N,
                "n_rattlers": self.n_rattlers, "n_contacts": self.n_contacts,
                "n_isostatic": self.n_isostatic, "energy": self.energy,
                "residual": self.residual, "converged": bool(self.converged),
                "flags": ";".join(self.flags), "seconds": round(self.seconds, 3),
                "cpu_seconds": round(self.cpu_seconds, 3)}


def measure(system, x, relaxed: Relaxed | None = None, dphi: float = math.nan,
            seconds: float = 0.0) -> State:
    """p, B, G (from the exact tangent and from the Cauchy stress tangent), Z and the
    rattlers of the relaxed state x in the system's cell."""
    x = np.asarray(x, dtype=float).reshape(system.n, 3)
    t = system.tangent(x)
    B, G = isotropic_moduli(t.C)
    Bc, Gc = isotropic_moduli(periodic.cauchy_stress_tangent(t.C, t.sigma))
    net = network(system, x)
    flags = list(t.flags)
    state_ok = True
    if relaxed is not None:
        if relaxed.state != geometry.STATE_JAMMED:
            flags.insert(0, f"state_{relaxed.state}")
            state_ok = False
    c = system.contacts(x)
    E = periodic.energy(c, system.n_h)
    res = relaxed.residual if relaxed is not None else geometry.residual(
        periodic.gradient(c, system.n_h), system.n_h, system.radius,
        periodic.contact_forces(c, system.n_h))
    return State(float(dphi), packing_fraction(system), float(np.trace(t.sigma) / 3.0), B, G,
                 Bc, Gc, net["Z"], net["n_rattlers"], net["n_contacts"], net["n_isostatic"],
                 net["Z_iso_N"], float(E), float(res), bool(t.converged and state_ok), flags,
                 seconds + t.seconds, t.C)


def compress(system, jp: JammingPoint, dphis, tol: float = STATE_TOL,
             on_state=None, start: int = 0, x=None) -> list[State]:
    """States at phi_J + dphi for the increasing ``dphis``, each from the previous one by
    affine compression and relaxation (the first from the jammed end of ``jp``).
    ``on_state(k, state, x)`` is called after each, with the state's positions (N, 3) in
    the system's cell.  ``start`` > 0 resumes after the first ``start`` states, from their
    last's positions ``x`` with the system's cell set to its cell (those states are not
    returned)."""
    dphis = np.sort(np.asarray(dphis, dtype=float))
    if jp.x is None:
        raise ValueError("compress: the jamming point carries no jammed state")
    if jp.phi_j + dphis[0] <= jp.phi_jammed:
        raise ValueError(f"compress: phi_J + {dphis[0]:g} is not above the jammed end of the "
                         f"bracket {jp.phi_jammed:.8f}")
    if not 0 <= start <= len(dphis) or (start > 0 and x is None):
        raise ValueError(f"compress: start = {start} of {len(dphis)} states, positions "
                         f"{'missing' if x is None else 'given'}")
    if start == 0:
        system.set_cell(jp.H)
        x = jp.x
    out = []
    for k in range(start, len(dphis)):
        d = dphis[k]
        t0, c0 = time.perf_counter(), time.process_time()
        x = rescale(system, x, jp.phi_j + d)
        r = relax(system, x, tol)
        x = r.x
        st = measure(system, x, r, d, time.perf_counter() - t0)
        st.cpu_seconds = time.process_time() - c0
        out.append(st)
        if on_state is not None:
            on_state(k, st, x)
    return out


@dataclass
class Resumed:
    """What a progress file holds: during the bisection its ``bracket``; after it the jamming
    point ``jp``, the number of states done and the last state's positions ``x`` and cell
    ``H`` (those of the jamming point itself before the first state)."""
    bracket: Bracket | None = None
    jp: JammingPoint | None = None
    states_done: int = 0
    x: np.ndarray | None = None
    H: np.ndarray | None = None

    @property
    def bisecting(self) -> bool:
        return self.bracket is not None


class SeedProgress:
    """One (N, seed)'s progress in a file, so that an interrupted run resumes where it stopped
    and makes the same trials and states as one that was not interrupted: after the start's
    relaxation and every bisection trial the bracket (:class:`Bracket`), after the jamming
    point and every state the jamming point, the states done and the last one's positions
    and cell.  Written to a temporary file and renamed, so a kill leaves the previous one.
    ``identity`` (N, seed and the protocol's settings) must match on load."""

    def __init__(self, path, identity: dict):
        self.path = Path(path)
        self.identity = {k: (float(v) if isinstance(v, float) else v) for k, v in
                         identity.items()}

    def load(self) -> Resumed | None:
        """None if there is no file, else what it holds.  Raises ValueError naming the file if
        it is unreadable or of other settings."""
        if not self.path.exists():
            return None
        try:
            meta, arrays = _read_progress(self.path)
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{self.path}: not a readable progress file ({exc}); delete it "
                             f"to start this (N, seed) again") from None
        if meta.get("identity") != self.identity:
            raise ValueError(f"{self.path}: made with other settings ({meta.get('identity')}, "
                             f"not {self.identity}); delete it to start this (N, seed) again, "
                             f"or run with the settings it was made with")
        if meta["stage"] == "bisection":
            b = meta["bracket"]
            return Resumed(bracket=Bracket(b["lo"], b["phi_hi"], arrays["x"], arrays["H"],
                                           b["low_found"], b["trials"], b["flags"],
                                           b["seconds"], b["cpu_seconds"]))
        jp = JammingPoint(**meta["jamming"], x=arrays["x_j"], H=arrays["H_j"])
        return Resumed(jp=jp, states_done=int(meta["states_done"]), x=arrays["x"],
                       H=arrays["H"])

    def save_bracket(self, b: Bracket) -> None:
        bracket = {"lo": b.lo, "phi_hi": b.phi_hi, "low_found": b.low_found,
                   "trials": b.trials, "flags": b.flags, "seconds": b.seconds,
                   "cpu_seconds": b.cpu_seconds}
        self._write({"stage": "bisection", "bracket": bracket}, x=b.x_hi, H=b.H_hi)

    def save_states(self, jp: JammingPoint, done: int, x, H) -> None:
        point = {f.name: getattr(jp, f.name) for f in fields(jp) if f.name not in ("x", "H")}
        self._write({"stage": "states", "jamming": point, "states_done": int(done)},
                    x=x, H=H, x_j=jp.x, H_j=jp.H)

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)

    def _write(self, meta: dict, **arrays) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(meta, identity=self.identity)
        tmp = self.path.with_name(self.path.name + ".tmp.npz")
        np.savez(tmp, meta=np.array(json.dumps(meta)),
                 **{k: np.asarray(v, dtype=float) for k, v in arrays.items()})
        os.replace(tmp, self.path)


def _read_progress(path, arrays: bool = True):
    """(meta dict, {name: array}) of a SeedProgress file (the arrays left out without
    ``arrays``)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        held = {k: z[k] for k in z.files if k != "meta"} if arrays else {}
    return meta, held


def run_seed(n: int, seed: int, dphis, phi_start: float = PHI_START, phi_low: float = PHI_LOW,
             rtol: float = PHI_RTOL, radius: float = RADIUS, log=None, on_jamming=None,
             on_state=None, progress: SeedProgress | None = None):
    """The whole protocol for one (N, seed): (JammingPoint, [State]).  With ``progress``
    it is saved as it goes and resumed from what the file holds (the states done before
    the resume are not returned; ``on_jamming`` is not called again once it was)."""
    t0, c0 = time.perf_counter(), time.process_time()
    n_h = material(radius)[1]
    saved = progress.load() if progress is not None else None
    on_trial = progress.save_bracket if progress is not None else None
    if saved is None:
        system, r0 = random_start(n, seed, phi_start, radius)
        if log:
            log(f"  start at phi = {phi_start}: relaxed in {r0.seconds:.1f} s "
                f"({r0.lbfgs_iterations} L-BFGS, {r0.iterations} Newton iterations)")
        bracket = start_bracket(system, r0.x, phi_low)
        # the start's relaxation is the bisection's price too
        bracket.seconds, bracket.cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
        if on_trial is not None:
            on_trial(bracket)
        saved = Resumed(bracket=bracket)
    if saved.bisecting:
        bracket = saved.bracket
        system = periodic.PeriodicSystem(np.full(n, radius), n_h, bracket.H_hi)
        if log and bracket.trials:
            log(f"  resumed after {len(bracket.trials)} bisection trials "
                f"({bracket.seconds:.0f} s spent)")
        jp = locate_jamming(system, None, rtol=rtol, n=n, seed=seed, log=log, bracket=bracket,
                            on_trial=on_trial)
        if on_jamming is not None:
            on_jamming(jp)
        if progress is not None:
            progress.save_states(jp, 0, jp.x, jp.H)
        start, x = 0, None
    else:
        jp, start, x = saved.jp, saved.states_done, saved.x
        system = periodic.PeriodicSystem(np.full(n, radius), n_h, saved.H)
        if log:
            log(f"  resumed after {start} of {len(dphis)} states")

    def state_done(k, st, x):
        if on_state is not None:
            on_state(k, st, jp)
        if progress is not None:
            progress.save_states(jp, k + 1, x, system.H)

    states = compress(system, jp, dphis, on_state=state_done, start=start, x=x)
    return jp, states


# --------------------------------------------------------------------------
# FCC: a configuration whose jamming point is known exactly

def fcc(m: int, d: float):
    """(x (4 m^3, 3), H) m^3 conventional cubic FCC cells at nearest-neighbour distance d."""
    import itertools

    a = math.sqrt(2.0) * d
    base = np.array([[0, 0, 0], [0, .5, .5], [.5, 0, .5], [.5, .5, 0]])
    s = np.array([b + np.array(ijk) for ijk in itertools.product(range(m), repeat=3)
                  for b in base]) / m
    H = np.eye(3) * a * m
    return s @ H.T, H


def simple_cubic(m: int, d: float):
    """(x (m^3, 3), H) a simple cubic lattice of spacing d."""
    import itertools

    s = np.array(list(itertools.product(range(m), repeat=3)), dtype=float) / m
    H = np.eye(3) * d * m
    return s @ H.T, H


PHI_FCC = math.pi / (3.0 * math.sqrt(2.0))
PHI_SC = math.pi / 6.0


def lattice_floor_phi(phi_touch: float, contacts_per_particle: float) -> float:
    """The packing fraction at which a lattice of identical Hertz spheres touching at
    phi_touch, each with ``contacts_per_particle`` (= coordination / 2) contacts, reaches
    the unjammed energy floor under affine compression: E / N = c 0.4 n_H g^2.5 =
    UNJAMMED_ENERGY_PER_PARTICLE n_H R^2.5, d = 2 R - g, phi = phi_touch (2 R / d)^3.
    What the bisection must return for it (the floor crossing, module docstring)."""
    g = (geometry.UNJAMMED_ENERGY_PER_PARTICLE / (0.4 * contacts_per_particle)) ** 0.4  # g / R
    return phi_touch * (2.0 / (2.0 - g)) ** 3


def fcc_floor_phi() -> float:
    return lattice_floor_phi(PHI_FCC, 6.0)


# --------------------------------------------------------------------------
# analysis: exponents and jamming statistics

def _t_interval(values, confidence: float = CONFIDENCE):
    """(mean, lo, hi, sd, n): gma.stats.t_interval."""
    from gma.stats import t_interval
    return t_interval(values, confidence)


def jamming_summary(jam_rows) -> list[dict]:
    """Per N: phi_J and Z_J mean with Student-t intervals over the seeds, rattlers, excess
    contacts over the isostatic count, the finite-size Z_iso, seconds per seed."""
    out = []
    for n in sorted({int(r["N"]) for r in jam_rows}):
        rows = [r for r in jam_rows if int(r["N"]) == n]
        phi = _t_interval([float(r["phi_J"]) for r in rows])
        z = _t_interval([float(r["Z_J"]) for r in rows])
        rat = [int(r["n_rattlers"]) for r in rows]
        exc = [int(r["excess_contacts"]) for r in rows]
        ziso = [2.0 * int(r["n_isostatic"]) / (n - int(r["n_rattlers"])) for r in rows]
        out.append({"N": n, "seeds": len(rows), "phi_J": phi[0], "phi_J_lo": phi[1],
                    "phi_J_hi": phi[2], "phi_J_sd": phi[3], "Z_J": z[0], "Z_J_lo": z[1],
                    "Z_J_hi": z[2], "Z_iso_N": float(np.mean(ziso)),
                    "rattlers_mean": float(np.mean(rat)),
                    "rattler_fraction": float(np.mean(rat)) / n,
                    "excess_contacts": exc,
                    "seconds_per_seed": float(np.mean([float(r["seconds"]) for r in rows])),
                    "cpu_per_seed": _mean_known(r.get("cpu_seconds") for r in rows)})
    return out


def _decade_label(lo: float, hi: float) -> str:
    return f"{lo:.0e}..{hi:.0e}"


def exponents(state_rows, confidence: float = CONFIDENCE) -> list[dict]:
    """Rows of exponents.csv: for every N and quantity (QUANTITIES and EXTRAS), the
    exponent over all dphi and per decade (gma.jamming.exponent_fit over the seeds,
    converged states only), with the expected Hertz value and whether it is inside.

    Then the same against dphi + delta (decade labels '+delta ...'), delta of each seed
    from its pressure (onset_offset: fitted with a free exponent, so nothing of the
    expected values goes in): the distance to where the packing first carries load
    rather than to the energy floor's crossing.  All quantities share that onset.
    """
    from gma import jamming

    rows = [r for r in state_rows if _truthy(r["converged"])]
    out = []
    names = [(q, col, q) for q, col in QUANTITIES.items()] + \
            [(q, col, ref) for q, (col, ref) in EXTRAS.items()]
    for n in sorted({int(r["N"]) for r in rows}):
        sub = [r for r in rows if int(r["N"]) == n]
        seeds = sorted({int(r["seed"]) for r in sub})
        by_seed = {s: sorted((r for r in sub if int(r["seed"]) == s),
                             key=lambda r: float(r["dphi"])) for s in seeds}
        delta = {s: onset_offset([float(r["dphi"]) for r in rs],
                                 [float(r["p"]) for r in rs])["delta"]
                 for s, rs in by_seed.items()}
        for shifted in (False, True):
            prefix = "+delta " if shifted else ""
            for q, col, ref in names:
                expected = jamming.HERTZ_EXPONENTS[ref]
                samples = []
                for s, rs in by_seed.items():
                    d = np.array([float(r["dphi"]) for r in rs])
                    if shifted:
                        if not math.isfinite(delta[s]):
                            continue
                        d = d + delta[s]
                    samples.append((d, np.array([float(r[col]) for r in rs])))
                if not samples:
                    continue
                fit = jamming.exponent_fit(samples, q, expected, confidence=confidence)
                d_all = np.concatenate([d for d, _ in samples])
                y_all = np.concatenate([y for _, y in samples])
                out.append(_exp_row(q, n, prefix + "all", fit.beta, fit.low, fit.high, expected,
                                    fit.agrees, fit.n_samples, int(np.sum(y_all > 0)),
                                    int(np.sum(~(y_all > 0)))))
                for dec in fit.decades:
                    m = (d_all >= dec["lo"]) & (d_all < dec["hi"])
                    agrees = (bool(dec["low"] <= expected <= dec["high"])
                              if math.isfinite(dec["low"]) and math.isfinite(dec["high"])
                              else None)
                    out.append(_exp_row(q, n, prefix + _decade_label(dec["lo"], dec["hi"]),
                                        dec["beta"], dec["low"], dec["high"], expected, agrees,
                                        dec["n_samples"], dec["n_points"],
                                        int(np.sum(~(y_all[m] > 0)))))
    return out


def _exp_row(q, n, decade, beta, lo, hi, expected, agrees, n_samples, n_points, n_nonpos):
    return {"quantity": q, "N": n, "decade": decade, "exponent": beta, "lo": lo, "hi": hi,
            "expected": expected, "agrees": "" if agrees is None else bool(agrees),
            "n_samples": n_samples, "n_points": n_points, "n_nonpositive": n_nonpos}


def _truthy(v) -> bool:
    return v is True or str(v).strip().lower() in ("true", "1")


# --------------------------------------------------------------------------
# figure and summary

def figure(state_rows, path, exponent_rows=None) -> Path:
    """p, B, G, Z - 6 (and Z - Z_iso(N')), G / B against dphi, log-log, every converged
    state (small points) and the mean over the seeds per N (lines), with the expected
    slopes drawn through the data's middle.  Written to ``path`` (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from gma import jamming

    rows = [r for r in state_rows if _truthy(r["converged"])]
    panels = [("pressure", "p", "p (Pa)"), ("bulk_modulus", "B", "B (Pa)"),
              ("shear_modulus", "G", "G (Pa)"), ("excess_coordination", "Z_minus_6", "Z - 6"),
              ("excess_coordination", "Z_minus_Z_iso_N", "Z - Z_iso(N') = 2 (N_c - N_iso) / N'"),
              ("shear_to_bulk", "G_over_B", "G / B")]
    fig, axes = plt.subplots(2, 3, figsize=(13, 8))
    sizes = sorted({int(r["N"]) for r in rows})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (q, col, label) in zip(axes.ravel(), panels):
        allx, ally = [], []
        for k, n in enumerate(sizes):
            sub = [r for r in rows if int(r["N"]) == n]
            d = np.array([float(r["dphi"]) for r in sub])
            y = np.array([float(r[col]) for r in sub])
            pos = y > 0
            ax.loglog(d[pos], y[pos], ".", ms=3, alpha=0.4, color=colours[k % len(colours)])
            ds = np.unique(np.round(d, 12))
            means = []
            for dv in ds:
                yy = y[np.isclose(d, dv, rtol=1e-9) & pos]
                means.append(np.exp(np.mean(np.log(yy))) if len(yy) else np.nan)
            ax.loglog(ds, means, "-", lw=1.2, color=colours[k % len(colours)], label=f"N = {n}")
            allx.extend(d[pos])
            ally.extend(y[pos])
        beta = jamming.HERTZ_EXPONENTS[q]
        if allx:
            lx, ly = np.log(np.array(allx)), np.log(np.array(ally))
            xm, ym = float(np.mean(lx)), float(np.mean(ly))
            xs = np.array([min(allx), max(allx)])
            ax.loglog(xs, np.exp(ym + beta * (np.log(xs) - xm)) * 3.0, "k--", lw=1,
                      label=f"slope {beta:g}")
        ax.set_xlabel("dphi = phi - phi_J")
        ax.set_ylabel(label)
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Frictionless monodisperse Hertz spheres, periodic cube, isotropic compression "
                 "(gma.jamming_periodic)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fmt_int(v, lo, hi, digits=4):
    if not math.isfinite(v):
        return "n/a"
    if math.isfinite(lo) and math.isfinite(hi):
        return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
    return f"{v:.{digits}f}"


def summary_markdown(jam_rows, state_rows, exponent_rows, commands=()) -> str:
    """The summary: jamming points per N, exponents over the whole range and per decade."""
    sizes = sorted({int(r["N"]) for r in exponent_rows})
    lines = _summary_header(commands) + _jamming_point_lines(jam_rows)
    lines += _whole_range_lines(exponent_rows, sizes)
    for shifted in (False, True):
        lines += _local_exponent_lines(exponent_rows, sizes, shifted)
    lines += _cost_lines(jam_rows, state_rows) + _offset_lines(state_rows)
    lines.append("")
    return "\n".join(lines)


def _summary_header(commands) -> list:
    lines = ["# Jamming of frictionless Hertz spheres in a periodic cube", ""]
    if commands:
        lines += ["Regenerate (the commands that filled this directory, in order; complete "
                  "(N, seed) are skipped):", ""] + [f"    {c}" for c in commands] + [""]
    lines += [f"Material: R = {RADIUS:g} m, E = {YOUNG:g} Pa, nu = {POISSON:g}; "
              f"phi_J by bisection (relative bracket {PHI_RTOL:g}) on the energy floor "
              f"{geometry.UNJAMMED_ENERGY_PER_PARTICLE:g} n_H R^2.5 per particle; intervals "
              f"95 % Student t over the seeds.", ""]
    return lines


def _jamming_point_lines(jam_rows) -> list:
    lines = ["## Jamming points", "",
             "phi_J: the energy floor's crossing (the onset itself lies delta below it: last "
             "section).  Z_J, rattlers and N_c - N_iso (N_iso = 3 (N' - 1) + 1) at the jammed "
             "end of the bracket.", "",
             "| N | seeds | phi_J | Z_J (rattlers removed) | Z_iso(N') = 6 - 4/N' | "
             "rattlers (fraction) | N_c - N_iso per seed | s per seed |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in jamming_summary(jam_rows):
        lines.append(f"| {s['N']} | {s['seeds']} | {_fmt_int(s['phi_J'], s['phi_J_lo'], s['phi_J_hi'])} "
                     f"| {_fmt_int(s['Z_J'], s['Z_J_lo'], s['Z_J_hi'], 3)} | {s['Z_iso_N']:.3f} "
                     f"| {s['rattlers_mean']:.1f} ({100 * s['rattler_fraction']:.1f} %) "
                     f"| {', '.join(str(e) for e in s['excess_contacts'])} "
                     f"| {s['seconds_per_seed']:.0f} |")
    return lines


def _exponent_row(exponent_rows, q: str, n: int, decade: str) -> str:
    rr = [r for r in exponent_rows if r["quantity"] == q and int(r["N"]) == n
          and r["decade"] == decade]
    return _exp_cell(rr[0]) if rr else ""


def _exponent_table(exponent_rows, header: list, columns) -> list:
    """Rows per quantity (expected exponent, then a cell per (N, decade) of ``columns``)."""
    from gma import jamming
    lines = ["| quantity | expected | " + " | ".join(header) + " |",
             "| --- | --- |" + " --- |" * len(header)]
    for q in list(QUANTITIES) + list(EXTRAS):
        cells = [_exponent_row(exponent_rows, q, n, d) for n, d in columns]
        exp = jamming.HERTZ_EXPONENTS[EXTRAS[q][1] if q in EXTRAS else q]
        lines.append(f"| {q} | {exp:g} | " + " | ".join(cells) + " |")
    return lines


def _whole_range_lines(exponent_rows, sizes) -> list:
    lines = []
    for key, title in (("all", "## Exponents over the whole range (against dphi)"),
                       ("+delta all", "## Exponents over the whole range against dphi + delta")):
        lines += ["", title, ""]
        lines += _exponent_table(exponent_rows, [f"N = {n}" for n in sizes],
                                 [(n, key) for n in sizes])
    lines += ["", "Cell: exponent [95 % interval] (yes/no: the expected value inside); "
              "(k <= 0) counts states with a non-positive value, left out of the log-log fit.",
              ""]
    return lines


def _decades(exponent_rows, n: int, prefix: str, shifted: bool) -> list:
    decs = []
    for r in exponent_rows:
        dn = r["decade"]
        if int(r["N"]) != n or not dn.startswith(prefix) or dn.endswith("all"):
            continue
        if not shifted and dn.startswith("+delta"):
            continue
        if dn not in decs:
            decs.append(dn)
    decs.sort(key=lambda t: float(t[len(prefix):].split("..")[0]))
    return decs


def _local_exponent_lines(exponent_rows, sizes, shifted: bool) -> list:
    if shifted:
        lines = ["## Local exponents against dphi + delta", "",
                 "delta per seed from its pressure (last section; fitted with a free "
                 "exponent): the distance to the onset of rigidity rather than to the "
                 "energy floor's crossing; decades of dphi + delta.", ""]
    else:
        lines = ["## Local exponents per decade of dphi", ""]
    prefix = "+delta " if shifted else ""
    for n in sizes:
        decs = _decades(exponent_rows, n, prefix, shifted)
        if not decs:
            continue
        lines += [f"N = {n}", ""]
        lines += _exponent_table(exponent_rows, [t[len(prefix):] for t in decs],
                                 [(n, d) for d in decs])
        lines.append("")
    return lines


def _cost_lines(jam_rows, state_rows) -> list:
    bad = [r for r in state_rows if not _truthy(r["converged"])]
    sec, cpu = {}, {}
    for r in state_rows:
        sec.setdefault(int(r["N"]), []).append(float(r["seconds"]))
        cpu.setdefault(int(r["N"]), []).append(r.get("cpu_seconds"))
    jam = {s["N"]: s for s in jamming_summary(jam_rows)}
    lines = ["## Cost and convergence", "",
             f"{len(state_rows)} states, {len(bad)} not converged (left out of the fits)"
             + (": " + ", ".join(f"N={r['N']} seed={r['seed']} dphi={float(r['dphi']):.2g} "
                                 f"({r['flags']})" for r in bad[:10]) if bad else "") + ".", "",
             "Wall seconds are under whatever else the machine runs; CPU seconds are this "
             "process's (one thread).", "",
             "| N | states | wall s per state (mean, max) | CPU s per state (mean) | start + "
             "bisection wall s per seed | CPU s per seed |",
             "| --- | --- | --- | --- | --- | --- |"]
    for n in sorted(sec):
        j = jam.get(n, {})
        lines.append(f"| {n} | {len(sec[n])} | {np.mean(sec[n]):.2f}, {np.max(sec[n]):.2f} "
                     f"| {_fmt_known(_mean_known(cpu[n]), 2)} "
                     f"| {j.get('seconds_per_seed', math.nan):.0f} "
                     f"| {_fmt_known(j.get('cpu_per_seed', math.nan), 0)} |")
    return lines


def _offset_lines(state_rows) -> list:
    off = onset_offsets(state_rows)
    if not off:
        return []
    lines = ["", "## Offset of the floor crossing from the onset", "",
             f"p = A (dphi + delta)^beta fitted per seed for dphi <= {OFFSET_DPHI_MAX:g} "
             f"(three parameters, nothing assumed of beta): delta is how far below the "
             f"bisection's phi_J (the energy floor's crossing) the pressure extrapolates to "
             f"zero; beta the pressure exponent measured from there.", "",
             "| N | seeds | delta | beta |", "| --- | --- | --- | --- |"]
    for o in off:
        lines.append(f"| {o['N']} | {o['seeds']} | "
                     f"{o['delta']:.2e} [{o['delta_lo']:.2e}, {o['delta_hi']:.2e}] | "
                     f"{_fmt_int(o['beta'], o['beta_lo'], o['beta_hi'], 3)} |")
    return lines


def _mean_known(values) -> float:
    v = [float(x) for x in values if x not in (None, "") and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def _fmt_known(v, digits) -> str:
    return f"{v:.{digits}f}" if math.isfinite(v) else "n/a"


# Upper end of the offset fit: two decades above DPHI_MIN, where the offset (~6e-6) still
# bends the curve, but below 1e-3, above which the local exponent drifts from 1.5.
OFFSET_DPHI_MAX = 1e-3


def onset_offset(dphi, y, dphi_max: float = OFFSET_DPHI_MAX) -> dict:
    """Fit log y = log A + beta log(dphi + delta), delta >= 0, over 0 < dphi <= dphi_max:
    where the power law of y puts its zero below the origin of dphi.  Returns delta, beta
    (nan with fewer than 4 points)."""
    from scipy.optimize import least_squares

    d = np.asarray(dphi, dtype=float)
    y = np.asarray(y, dtype=float)
    k = (d > 0) & (d <= dphi_max) & (y > 0) & np.isfinite(y)
    d, ly = d[k], np.log(y[k])
    if len(d) < 4:
        return {"delta": math.nan, "beta": math.nan, "n": int(len(d))}
    b0, a0 = np.polyfit(np.log(d), ly, 1)
    scale = float(d.min())

    def resid(q):
        return q[0] + q[1] * np.log(d + q[2] * scale) - ly

    # delta in units of the smallest dphi, bounded to [0, 10]: larger would mean the
    # origin of dphi is wrong by more than the grid resolves
    r = least_squares(resid, [a0, b0, 0.5], bounds=([-np.inf, 0.0, 0.0], [np.inf, 5.0, 10.0]))
    return {"delta": float(r.x[2] * scale), "beta": float(r.x[1]), "n": int(len(d))}


def onset_offsets(state_rows) -> list[dict]:
    """Per N: onset_offset of the pressure per seed, mean and Student-t interval."""
    rows = [r for r in state_rows if _truthy(r["converged"])]
    out = []
    for n in sorted({int(r["N"]) for r in rows}):
        fits = []
        for s in sorted({int(r["seed"]) for r in rows if int(r["N"]) == n}):
            rs = [r for r in rows if int(r["N"]) == n and int(r["seed"]) == s]
            fits.append(onset_offset([float(r["dphi"]) for r in rs], [float(r["p"]) for r in rs]))
        dl = _t_interval([f["delta"] for f in fits])
        bt = _t_interval([f["beta"] for f in fits])
        if dl[4] == 0:
            continue
        out.append({"N": n, "seeds": dl[4], "delta": dl[0], "delta_lo": dl[1],
                    "delta_hi": dl[2], "beta": bt[0], "beta_lo": bt[1], "beta_hi": bt[2]})
    return out


def _exp_cell(r) -> str:
    def f(v):
        v = float(v)
        return f"{v:.2f}" if math.isfinite(v) else "n/a"
    a = str(r["agrees"]).strip().lower()
    mark = {"true": " yes", "false": " no"}.get(a, "")
    s = f"{f(r['exponent'])} [{f(r['lo'])}, {f(r['hi'])}]{mark}"
    if int(r["n_nonpositive"]):
        s += f" ({r['n_nonpositive']} <= 0)"
    return s


# --------------------------------------------------------------------------
# files

def read_csv(path) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_csv(path, rows, columns) -> None:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in columns})
    os.replace(tmp, path)


def append_csv(path, row, columns) -> None:
    path = Path(path)
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in columns})
        f.flush()


def complete_runs(jam_rows, state_rows, grid) -> set:
    """(N, seed) whose jamming row and every state of ``grid`` are in the CSVs."""
    done = set()
    for j in jam_rows:
        key = (int(j["N"]), int(j["seed"]))
        d = np.array(sorted(float(r["dphi"]) for r in state_rows
                            if (int(r["N"]), int(r["seed"])) == key))
        if len(d) == len(grid) and np.allclose(d, np.sort(grid), rtol=1e-9):
            done.add(key)
    return done


# --------------------------------------------------------------------------
# command line

def _int_list(text: str, what: str, minimum: int) -> list[int]:
    try:
        vals = [int(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--{what} {text!r}: a comma-separated list of integers, e.g. 128,512") from None
    if not vals:
        raise argparse.ArgumentTypeError(f"--{what} {text!r}: empty")
    bad = [v for v in vals if v < minimum]
    if bad:
        raise argparse.ArgumentTypeError(f"--{what} {text!r}: every value must be at least "
                                         f"{minimum} (got {bad})")
    if len(set(vals)) != len(vals):
        raise argparse.ArgumentTypeError(f"--{what} {text!r}: a value is repeated")
    return vals


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m gma.jamming_periodic",
        description="Isotropic jamming of frictionless Hertz spheres in a periodic cube: "
                    "phi_J, Z_J and the exponents of p, B, G, Z - 6, G/B against the "
                    "literature (O'Hern et al. 2003).  Resumable: complete (N, seed) in the "
                    "CSVs are skipped, and one in progress resumes after its last trial or "
                    "state (OUT/progress/).")
    ap.add_argument("--sizes", required=True,
                    type=lambda s: _int_list(s, "sizes", MIN_N), help="e.g. 128,512,2048")
    ap.add_argument("--seeds", required=True,
                    type=lambda s: _int_list(s, "seeds", 0), help="e.g. 1,2,3,4")
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--dphi-min", type=float, default=DPHI_MIN)
    ap.add_argument("--dphi-max", type=float, default=DPHI_MAX)
    ap.add_argument("--per-decade", type=int, default=PER_DECADE)
    ap.add_argument("--phi-start", type=float, default=PHI_START)
    ap.add_argument("--quiet", action="store_true", help="no per-trial lines")
    return ap


def _estimate_left(done_seconds: dict, todo: list, current=None, elapsed_current=0.0) -> float:
    """Seconds left: per N the mean measured seconds per (N, seed); sizes not yet measured
    from the nearest measured size scaled by N^1.5 (the measured cost grows a little faster
    than N: the sparse factorisations of the Newton steps)."""
    if not done_seconds:
        return math.nan

    def per_seed(n):
        if n in done_seconds:
            return float(np.mean(done_seconds[n]))
        m = min(done_seconds, key=lambda k: abs(math.log(k / n)))
        return float(np.mean(done_seconds[m])) * (n / m) ** 1.5

    left = sum(per_seed(n) for n, _ in todo)
    if current is not None:
        left += max(0.0, per_seed(current) - elapsed_current)
    return left


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    _check_arguments(ap, a)
    grid = dphi_grid(a.dphi_min, a.dphi_max, a.per_decade)
    out = a.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from gma.usererror import os_error_message
        print(os_error_message(exc), file=sys.stderr)
        return 1
    opened = _open_results(out, grid)
    if opened is None:
        return 1
    state_rows, jam_rows, done = opened
    code = _run_missing(a, out, grid, state_rows, jam_rows, done)
    if code:
        return code
    return _write_analysis(a, out, grid)


def _check_arguments(ap, a) -> None:
    if not (0 < a.dphi_min < a.dphi_max <= 0.2):
        ap.error(f"--dphi-min {a.dphi_min} / --dphi-max {a.dphi_max}: need 0 < min < max <= 0.2")
    if a.per_decade < 1:
        ap.error(f"--per-decade {a.per_decade}: at least 1")
    if not (0.66 <= a.phi_start <= 0.9):
        ap.error(f"--phi-start {a.phi_start}: between 0.66 (above random close packing) and 0.9")


def _open_results(out: Path, grid):
    """(state rows, jamming rows, complete (N, seed)) of the directory, with the incomplete
    runs dropped from its CSVs; None (the problem printed) if it holds another command's
    files or another dphi grid."""
    states_csv, jam_csv = out / "states.csv", out / "jamming.csv"
    try:
        state_rows, jam_rows = read_csv(states_csv), read_csv(jam_csv)
        foreign = sorted({float(r["dphi"]) for r in state_rows}
                         - {float(g) for g in grid})
        foreign = [d for d in foreign if not np.any(np.isclose(d, grid, rtol=1e-9))]
    except (KeyError, ValueError) as exc:
        print(f"{out}: states.csv or jamming.csv is not one this command wrote ({exc}); "
              f"move it away or use another --out", file=sys.stderr)
        return None
    grid_file = out / "grid.json"
    if grid_file.exists():
        try:
            old = np.asarray(json.loads(grid_file.read_text())["dphi"], dtype=float)
        except (ValueError, KeyError, TypeError) as exc:
            print(f"{grid_file}: not readable ({exc}); move it away or use another --out",
                  file=sys.stderr)
            return None
        if len(old) != len(grid) or not np.allclose(old, grid, rtol=1e-9):
            foreign = [float(old[0]), float(old[-1]), len(old)]
    elif foreign:
        foreign = [min(foreign), max(foreign), math.nan]
    if foreign:
        # resuming would delete the other grid's states as incomplete: refuse instead
        print(f"{out}: made with another dphi grid ({foreign[0]:.3g} .. {foreign[1]:.3g}); run "
              f"with the same --dphi-min/--dphi-max/--per-decade or use another --out",
              file=sys.stderr)
        return None
    grid_file.write_text(json.dumps({"dphi": [float(g) for g in grid]}) + "\n")
    done = complete_runs(jam_rows, state_rows, grid)
    # an incomplete (N, seed) keeps the rows its progress file says are done (it resumes
    # from there); without one it is redone from its start
    partial = {}
    for key in {(int(r["N"]), int(r["seed"])) for r in jam_rows + state_rows} - done:
        stage, states_done, _ = _progress_stage(progress_path(out, *key))
        partial[key] = states_done if stage == "states" else -1
    for key in _progress_keys(out) - done - set(partial):
        stage, states_done, _ = _progress_stage(progress_path(out, *key))
        if stage == "states":        # a progress file brought without the CSVs' rows
            partial[key] = states_done
    restored = False
    for key, k in list(partial.items()):
        if k < 0:
            continue
        path = progress_path(out, *key)
        own = [j for j in jam_rows if (int(j["N"]), int(j["seed"])) == key]
        if len(own) != 1:
            # the progress file holds the jamming point: its row is rewritten from it
            jam_rows = [j for j in jam_rows if j not in own] + [_progress_jamming_row(path)]
            restored = True
            print(f"{path}: N = {key[0]}, seed {key[1]}: its jamming point is taken from the "
                  f"progress file into {jam_csv}", file=sys.stderr)
        if _state_count(state_rows, key) < k:
            # the states' rows are not in the progress file: they are redone from the
            # jamming point it holds, and the bisection is kept
            _rewind_to_jamming_point(path)
            partial[key] = 0
            print(f"{path}: {states_csv} lacks states it counts as done; N = {key[0]}, "
                  f"seed {key[1]} redoes its states from its jamming point (the bisection is "
                  f"kept)", file=sys.stderr)

    first = np.sort(grid)

    def kept(r, is_state: bool) -> bool:
        key = (int(r["N"]), int(r["seed"]))
        if key in done:
            return True
        k = partial.get(key, -1)
        if k < 0:                    # no progress file, or one still in its bisection
            return False
        if not is_state:
            return True
        return k > 0 and float(r["dphi"]) <= float(first[k - 1]) * (1 + 1e-9)

    kept_states = [r for r in state_rows if kept(r, True)]
    kept_jams = [r for r in jam_rows if kept(r, False)]
    if restored or len(kept_states) != len(state_rows) or len(kept_jams) != len(jam_rows):
        state_rows, jam_rows = kept_states, kept_jams
        write_csv(states_csv, state_rows, STATE_COLUMNS)
        write_csv(jam_csv, jam_rows, JAMMING_COLUMNS)
    return state_rows, jam_rows, done


def progress_path(out: Path, n: int, seed: int) -> Path:
    """Where run_seed's progress for (N, seed) is kept while it is incomplete."""
    return Path(out) / "progress" / f"N{n}_seed{seed}.npz"


def _progress_keys(out: Path) -> set:
    """The (N, seed) of the progress files in ``out``."""
    keys = set()
    for f in (Path(out) / "progress").glob("N*_seed*.npz"):
        n, _, seed = f.stem[1:].partition("_seed")
        if n.isdigit() and seed.isdigit():
            keys.add((int(n), int(seed)))
    return keys


def _saved_progress(path: Path) -> tuple:
    """(SeedProgress, Resumed) of a progress file, under the settings it was made with."""
    meta, _ = _read_progress(path, arrays=False)
    progress = SeedProgress(path, meta["identity"])
    return progress, progress.load()


def _progress_jamming_row(path: Path) -> dict:
    """The jamming.csv row of the jamming point a progress file past its bisection holds."""
    return {k: str(v) for k, v in _saved_progress(path)[1].jp.row().items()}


def _rewind_to_jamming_point(path: Path) -> None:
    """Make a progress file past its bisection hold no state done: the next state starts from
    its jamming point, as it did the first time."""
    progress, saved = _saved_progress(path)
    progress.save_states(saved.jp, 0, saved.jp.x, saved.jp.H)


def _progress_stage(path: Path):
    """(stage, states done, bisection trials held) of a progress file, (None, 0, 0) if there is
    none or it cannot be read (SeedProgress.load then says why)."""
    try:
        meta, _ = _read_progress(path, arrays=False)
        held = meta["bracket"]["trials"] if meta["stage"] == "bisection" \
            else meta["jamming"]["trials"]
        return meta["stage"], int(meta.get("states_done", 0)), len(held)
    except (OSError, ValueError, KeyError):
        return None, 0, 0


def _state_count(state_rows, key) -> int:
    return sum(1 for r in state_rows if (int(r["N"]), int(r["seed"])) == key)


def _identity(a, grid, n: int, seed: int) -> dict:
    return {"N": int(n), "seed": int(seed), "phi_start": float(a.phi_start),
            "phi_low": float(PHI_LOW), "rtol": float(PHI_RTOL), "radius": float(RADIUS),
            "first_order_iterations": int(FIRST_ORDER_ITERATIONS),
            "dphi": [float(g) for g in np.sort(grid)]}


def _run_missing(a, out: Path, grid, state_rows, jam_rows, done) -> int:
    """Every (N, seed) asked for and not complete, with progress lines; 1 if one fails."""
    from gma.progress import format_duration

    states_csv, jam_csv = out / "states.csv", out / "jamming.csv"
    todo = [(n, s) for n in a.sizes for s in a.seeds if (n, s) not in done]
    for n, s in sorted(done):
        # left by a run killed between its last row and the file's removal
        progress_path(out, n, s).unlink(missing_ok=True)
        if n in a.sizes and s in a.seeds:
            print(f"N = {n}, seed {s}: complete in {states_csv}, skipped", flush=True)
    done_seconds: dict = {}
    for j in jam_rows:
        n, s = int(j["N"]), int(j["seed"])
        tot = float(j["seconds"]) + sum(float(r["seconds"]) for r in state_rows
                                        if int(r["N"]) == n and int(r["seed"]) == s)
        done_seconds.setdefault(n, []).append(tot)
    # the states kept of an interrupted (N, seed) are not redone
    total_states = sum(len(grid) - _state_count(state_rows, key) for key in todo)
    states_done = 0
    log = None if a.quiet else (lambda m: print(m, flush=True))
    for idx, (n, s) in enumerate(todo):
        t_seed = time.perf_counter()
        print(f"N = {n}, seed {s} ({idx + 1}/{len(todo)}): random start at phi = "
              f"{a.phi_start}, bisection to {PHI_RTOL:g}", flush=True)

        def on_jamming(jp, n=n, s=s):
            append_csv(jam_csv, jp.row(), JAMMING_COLUMNS)
            print(f"  phi_J = {jp.phi_j:.7f} +- {jp.half_width:.1e}, Z_J = {jp.z_j:.4f} "
                  f"({jp.n_rattlers} rattlers, N_c - N_iso = {jp.n_contacts - jp.n_isostatic}), "
                  f"{len(jp.trials)} trials, {jp.seconds:.1f} s", flush=True)

        states_clock = None     # (when this seed's first state began, states done before it)

        def on_state(k, st, jp, n=n, s=s):
            nonlocal states_done, states_clock
            append_csv(states_csv, st.row(n, s, jp.phi_j), STATE_COLUMNS)
            states_done += 1
            left = _estimate_left(done_seconds, todo[idx + 1:], n, time.perf_counter() - t_seed)
            if not math.isfinite(left):
                # no complete seed yet: this seed's states so far (the bisection not counted)
                if states_clock is None:
                    states_clock = (time.perf_counter() - st.seconds, states_done - 1)
                t0, before = states_clock
                left = ((time.perf_counter() - t0) / (states_done - before)
                        * (total_states - states_done))
            print(f"  dphi = {st.dphi:.2e}: p = {st.p:.3e} Pa, B = {st.B:.3e}, G = {st.G:.3e}, "
                  f"Z = {st.Z:.4f}, {st.n_rattlers} rattlers"
                  + ("" if st.converged else f", NOT CONVERGED {st.flags}")
                  + f" ({st.seconds:.1f} s) | {states_done}/{total_states} states, about "
                  f"{format_duration(left)} left", flush=True)

        progress = SeedProgress(progress_path(out, n, s), _identity(a, grid, n, s))
        stage, k, trials = _progress_stage(progress.path)
        if stage is not None:
            print(f"  resuming from {progress.path}: "
                  + (f"after {trials} bisection trials" if stage == "bisection"
                     else f"after {k} of {len(grid)} states"), flush=True)
        try:
            run_seed(n, s, grid, phi_start=a.phi_start, log=log, on_jamming=on_jamming,
                     on_state=on_state, progress=progress)
        except ValueError as exc:
            print(f"N = {n}, seed {s}: {exc}", file=sys.stderr)
            return 1
        progress.remove()
        done_seconds.setdefault(n, []).append(time.perf_counter() - t_seed)
    return 0


def _write_analysis(a, out: Path, grid) -> int:
    """exponents.csv, commands.txt, summary.md and the figure over every complete (N, seed)
    of the directory."""
    states_csv, jam_csv = out / "states.csv", out / "jamming.csv"
    # the analysis covers every complete (N, seed) in the directory (several invocations
    # may have filled it, e.g. more seeds at the small sizes): commands.txt lists them
    state_rows, jam_rows = read_csv(states_csv), read_csv(jam_csv)
    done = complete_runs(jam_rows, state_rows, grid)
    state_rows = [r for r in state_rows if (int(r["N"]), int(r["seed"])) in done]
    jam_rows = [r for r in jam_rows if (int(r["N"]), int(r["seed"])) in done]
    exp_rows = exponents(state_rows)
    write_csv(out / "exponents.csv", exp_rows, EXPONENT_COLUMNS)
    command = ("python -m gma.jamming_periodic --sizes " + ",".join(map(str, a.sizes))
               + " --seeds " + ",".join(map(str, a.seeds)) + f" --out {out}"
               + (f" --dphi-min {a.dphi_min:g}" if a.dphi_min != DPHI_MIN else "")
               + (f" --dphi-max {a.dphi_max:g}" if a.dphi_max != DPHI_MAX else "")
               + (f" --per-decade {a.per_decade}" if a.per_decade != PER_DECADE else "")
               + (f" --phi-start {a.phi_start:g}" if a.phi_start != PHI_START else ""))
    cmd_file = out / "commands.txt"
    commands = cmd_file.read_text().splitlines() if cmd_file.exists() else []
    if command not in commands:
        commands.append(command)
        cmd_file.write_text("\n".join(commands) + "\n")
    (out / "summary.md").write_text(summary_markdown(jam_rows, state_rows, exp_rows, commands))
    fig = figure(state_rows, out / "jamming.png", exp_rows)
    print(f"{states_csv}, {jam_csv}, {out / 'exponents.csv'}, {out / 'summary.md'}, {fig}",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
