"""The jamming point of a run, and power-law exponents for the jamming literature.

Jamming point (``locate(run_dir)``, ``python -m gma jamming RUN_DIR``).  A
relaxed state is 'unjammed', 'jammed' or 'not_converged' by
gma.geometry.classify_state (the energy per particle below
UNJAMMED_ENERGY_PER_PARTICLE n_H R^2.5 is unjammed; both engines use it).  The
run's steps.csv ``state`` column (or, in a record without it, that function of
the step's energy and residual) gives the last unjammed step before the first
jammed one.  Between the two the die strain is bisected (:func:`bisect_onset`):
at each trial eps33 the state of the lower bracket (the latest unjammed state
found; at first the recorded one) is mapped affinely into the trial die and
relaxed with gma.pma's compaction relaxation (gma.pma.driver.relax_state: the
scene's pma settings, the same energy floor); unjammed moves the lower bracket
up (and its state with it, as a slower compaction would), anything else moves
the upper one down, until the bracket is at most ``tol`` (1e-4) wide.  The
converged jammed state of smallest trial strain (the upper end, unless that one did not
converge) is the packing at jamming: its coordination with rattlers removed (gma.geometry.contact_statistics: particles with fewer than
four contacts, removed recursively), the number of rattlers, the relative
density, stress and energy.  Written to ``RUN_DIR/jamming.json``.

The start state must be readable by gma: gma.pma's checkpoint
state/step_NNNN.npz, or the positions of a contacts file
contacts/step_NNNN.npz (YADE records have them at step 0 and the probe
points); the relaxations are always gma.pma's, so for a YADE record this is
the jamming point gma.pma finds from YADE's last unjammed state.

Exponents (``exponent_fit``).  Power laws y ~ A dphi^beta above jamming, fitted
per sample (a seed) by least squares in log-log; the interval is Student's t
over the seeds' exponents (one sample: the regression's standard error), and
the same per decade of dphi (local exponents; the laws are asymptotic,
dphi -> 0, so the decade nearest jamming is the test).  HERTZ_EXPONENTS: the
frictionless Hertz values (O'Hern, Silbert, Liu and Nagel, PRE 68, 011306,
2003: for a pair potential ~ overlap^alpha, p ~ dphi^(alpha - 1), B ~
dphi^(alpha - 2), G ~ dphi^(alpha - 3/2), Z - Z_iso ~ dphi^(1/2), with alpha = 5/2).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gma import geometry

# Width of the final bracket in eps33.
JAMMING_TOL = 1e-4
# Frictionless Hertz spheres (module docstring): the exponent of each quantity in dphi.
HERTZ_EXPONENTS = {
    "pressure": 1.5,
    "bulk_modulus": 0.5,
    "shear_modulus": 1.0,
    "excess_coordination": 0.5,
    "shear_to_bulk": 0.5,
}
# Isostatic coordination of frictionless spheres (2 d, d = 3).
Z_ISOSTATIC = 6.0


# --------------------------------------------------------------------------
# exponents

def fit_power_law(x, y) -> dict:
    """Least-squares fit of log y = log A + beta log x over the points with x > 0 and y > 0.

    Returns beta, prefactor A, the standard error of beta (0 with two points) and n."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    lx, ly = np.log(x[ok]), np.log(y[ok])
    n = int(ok.sum())
    if n < 2 or np.ptp(lx) == 0:
        return {"beta": math.nan, "prefactor": math.nan, "se": math.nan, "n": n}
    beta, la = np.polyfit(lx, ly, 1)
    se = 0.0
    if n > 2:
        r = ly - (la + beta * lx)
        se = float(np.sqrt(np.sum(r * r) / (n - 2) / np.sum((lx - lx.mean()) ** 2)))
    return {"beta": float(beta), "prefactor": float(np.exp(la)), "se": se, "n": n}


def _interval(values, ses, confidence: float) -> tuple[float, float, float]:
    """(mean, low, high): Student's t over several samples, or one sample's standard error."""
    from scipy import stats

    from gma.stats import t_interval

    v = np.asarray([b for b in values if math.isfinite(b)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan, math.nan
    q = 0.5 + confidence / 2
    if len(v) >= 2:
        m, lo, hi, _, _ = t_interval(v, confidence)
        return m, lo, hi
    se, dof = ses[0]
    m = float(v[0])
    if not (dof >= 1 and math.isfinite(se)):
        return m, math.nan, math.nan
    half = float(stats.t.ppf(q, dof) * se)
    return m, m - half, m + half


@dataclass
class ExponentFit:
    """A power law y ~ A dphi^beta over samples (seeds); see exponent_fit."""

    quantity: str
    beta: float
    low: float
    high: float
    prefactor: float
    n_samples: int
    per_sample: list
    decades: list = field(default_factory=list)   # dicts: lo, hi, beta, low, high, n_points, n_samples
    expected: float | None = None
    agrees: bool | None = None                    # expected within [low, high]

    def to_dict(self) -> dict:
        return asdict(self)


def exponent_fit(samples, quantity: str = "", expected: float | None = None,
                 confidence: float = 0.95, decades: bool = True, min_points: int = 3,
                 dphi_range=None) -> ExponentFit:
    """Exponent beta of y ~ A dphi^beta with an interval from the samples, and per decade.

    ``samples``: (dphi, y) array pairs, one per seed (or one pair).  Each sample
    is fitted alone (fit_power_law, points with dphi > 0 and y > 0, within
    ``dphi_range`` (lo, hi) if given); beta is the mean over the samples, the
    interval Student's t at ``confidence`` over their exponents (one sample:
    from the regression's standard error).  ``decades``: the same within each
    decade [10^k, 10^(k+1)) of dphi holding at least ``min_points`` points of a
    sample (local exponents, nearest jamming first).  ``expected`` (e.g.
    HERTZ_EXPONENTS[quantity]): ``agrees`` tells whether it lies in the interval.
    """
    pairs = []
    for d, y in samples:
        d = np.asarray(d, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        if dphi_range is not None:
            keep = (d >= dphi_range[0]) & (d <= dphi_range[1])
            d, y = d[keep], y[keep]
        pairs.append((d, y))
    fits = [fit_power_law(d, y) for d, y in pairs]
    betas = [f["beta"] for f in fits]
    m, lo, hi = _interval(betas, [(f["se"], f["n"] - 2) for f in fits], confidence)
    pref = [f["prefactor"] for f in fits if math.isfinite(f["prefactor"])]
    out = ExponentFit(quantity, m, lo, hi, float(np.exp(np.mean(np.log(pref)))) if pref else math.nan,
                      len([b for b in betas if math.isfinite(b)]), betas, expected=expected)
    if decades:
        pos = np.concatenate([d[(d > 0) & np.isfinite(d)] for d, _ in pairs]) if pairs else []
        if len(pos):
            k0, k1 = int(math.floor(math.log10(pos.min()))), int(math.ceil(math.log10(pos.max())))
            for k in range(k0, k1):
                a, b = 10.0 ** k, 10.0 ** (k + 1)
                sub = []
                for d, y in pairs:
                    s = (d >= a) & (d < b) & (y > 0)
                    if int(s.sum()) >= min_points:
                        sub.append(fit_power_law(d[s], y[s]))
                if not sub:
                    continue
                dm, dlo, dhi = _interval([f["beta"] for f in sub],
                                         [(f["se"], f["n"] - 2) for f in sub], confidence)
                out.decades.append({"lo": a, "hi": b, "beta": dm, "low": dlo, "high": dhi,
                                    "n_points": int(sum(f["n"] for f in sub)),
                                    "n_samples": len(sub)})
    if expected is not None and math.isfinite(lo) and math.isfinite(hi):
        out.agrees = bool(lo <= expected <= hi)
    return out


# --------------------------------------------------------------------------
# the jamming point

@dataclass
class Trial:
    """One relaxation of the bisection."""

    eps33: float
    state: str
    energy: float
    residual: float
    iterations: int
    seconds: float


@dataclass
class Onset:
    """The bracket of the jamming strain and the packing at its upper (jammed) end."""

    eps33_unjammed: float
    eps33_jammed: float
    eps33: float                   # the bracket's midpoint
    half_width: float
    rel_density: float             # at eps33 (the midpoint)
    rel_density_unjammed: float
    rel_density_jammed: float
    coordination: float            # of the packing at jamming (below), rattlers removed
    n_rattlers: int
    n_contacts: int
    n_wall_contacts: int
    energy: float                  # J, the packing at jamming
    sigma: list                    # sigma11, sigma22, sigma33 (Pa) of the packing at jamming
    pressure: float                # their mean
    # the packing at jamming: the converged jammed trial of smallest eps33 (the bracket's
    # upper end unless that one did not converge), its eps33 and relative density
    eps33_packing: float = math.nan
    rel_density_packing: float = math.nan
    trials: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    positions: np.ndarray | None = None   # the jammed end (not written to JSON)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("positions", None)
        return d


class _Relaxed(NamedTuple):
    """A trial's outcome: its strain, the relaxed positions, relax's measure and the state."""

    eps33: float
    x: np.ndarray
    measure: dict
    state: str


class _Bisection:
    """The trials of bisect_onset and its lower bracket end, whose state each trial starts
    from (mapped into the trial die)."""

    def __init__(self, system, box0, relax, eps_lo, x_lo, log):
        self.system, self.box0, self.relax, self.log = system, box0, relax, log
        self.trials: list[Trial] = []
        self.flags: list[str] = []
        self.best = None           # (eps, m) of the converged jammed trial of smallest eps
        self.move_lower(eps_lo, x_lo)

    def move_lower(self, eps, x) -> None:
        self.eps_lo, self.x_lo = eps, x
        self.A_lo, self.c_lo = geometry.compaction_box(self.box0, eps)

    def trial(self, eps) -> _Relaxed:
        from gma.pma import driver

        A, c = geometry.compaction_box(self.box0, eps)
        x = driver.map_to_die(self.A_lo, self.c_lo, self.x_lo, A, c)
        self.system.set_walls(*geometry.walls(A, c), c)
        t0 = time.perf_counter()
        xr, m, state = self.relax(self.system, x, geometry.volume(A))
        tr = Trial(float(eps), state, float(m["energy"]), float(m["residual"]),
                   int(m.get("iterations", 0)), time.perf_counter() - t0)
        self.trials.append(tr)
        if state == geometry.STATE_NOT_CONVERGED and "not_converged_trials" not in self.flags:
            self.flags.append("not_converged_trials")
        if state == geometry.STATE_JAMMED and (self.best is None or eps < self.best[0]):
            self.best = (float(eps), m)
        if self.log:
            self.log(f"  eps33 = {eps:.6f}: {state}, E = {tr.energy:.3e} J, residual "
                     f"{tr.residual:.1e} ({tr.seconds:.1f} s)")
        return _Relaxed(eps, xr, m, state)


def _upper_end(bis: _Bisection, eps_hi, extend: list, max_extend: int) -> _Relaxed:
    """The relaxed upper end, jammed or not converged (both count as carrying load); while it
    comes out unjammed (path dependence), it becomes the lower end and the next strain of
    ``extend`` the upper one."""
    while True:
        hi = bis.trial(eps_hi)
        if hi.state != geometry.STATE_UNJAMMED:
            return hi
        if not extend or max_extend <= 0:
            raise ValueError(f"bisect_onset: unjammed at the upper end eps33 = {eps_hi} too")
        bis.flags.append("bracket_moved")
        bis.move_lower(eps_hi, hi.x)
        eps_hi = extend.pop(0)
        max_extend -= 1


def _narrow(bis: _Bisection, hi: _Relaxed, tol: float) -> _Relaxed:
    """Halve the bracket until it is at most ``tol`` wide; returns its upper end."""
    while hi.eps33 - bis.eps_lo > tol:
        mid = bis.trial(0.5 * (bis.eps_lo + hi.eps33))
        if mid.state == geometry.STATE_UNJAMMED:
            bis.move_lower(mid.eps33, mid.x)
        else:
            hi = mid
    return hi


def _onset(bis: _Bisection, hi: _Relaxed, particle_volume: float) -> Onset:
    """The Onset of the final bracket, the packing at jamming measured on bis.best."""
    if hi.state == geometry.STATE_NOT_CONVERGED:
        bis.flags.append("jammed_end_not_converged")
    eps_pk, m_pk = bis.best if bis.best is not None else (float(hi.eps33), hi.measure)
    if bis.best is None:
        bis.flags.append("no_converged_jammed_trial")
    stats = geometry.contact_statistics(m_pk["contacts"]["id1"], m_pk["contacts"]["id2"],
                                        bis.system.n)

    def density(eps):
        return particle_volume / geometry.volume(geometry.compaction_box(bis.box0, eps)[0])

    eps_lo, eps_hi = bis.eps_lo, hi.eps33
    sig = [float(m_pk["sigma"][i, i]) for i in range(3)]
    mid = 0.5 * (eps_lo + eps_hi)
    return Onset(eps33_unjammed=float(eps_lo), eps33_jammed=float(eps_hi), eps33=float(mid),
                 half_width=float(0.5 * (eps_hi - eps_lo)), rel_density=density(mid),
                 rel_density_unjammed=density(eps_lo), rel_density_jammed=density(eps_hi),
                 coordination=float(stats["coordination"]), n_rattlers=int(stats["n_rattlers"]),
                 n_contacts=int(stats["n_contacts"]), n_wall_contacts=int(stats["n_wall_contacts"]),
                 energy=float(m_pk["energy"]), sigma=sig, pressure=float(np.mean(sig)),
                 eps33_packing=eps_pk, rel_density_packing=density(eps_pk),
                 trials=[asdict(t) for t in bis.trials], flags=bis.flags, positions=hi.x)


def bisect_onset(system, box0, x_lo, eps_lo: float, eps_hi: float, relax, tol: float = JAMMING_TOL,
                 particle_volume: float | None = None, log=None, max_extend: int = 0,
                 eps_extend=()) -> Onset:
    """Bisection of the die strain between an unjammed state x_lo (N, 3) at eps_lo and eps_hi.

    ``system`` (gma.pma.system.System) is re-walled at each trial die
    (gma.geometry.compaction_box(box0, eps)); ``relax(system, x, volume) ->
    (x_relaxed (N, 3), measure dict, state)`` (gma.pma.driver.relax_state).  Each trial
    maps the lower bracket's state into the trial die (gma.pma.driver.map_to_die) and relaxes
    it; unjammed moves the lower end (and its state) up, jammed or not converged the
    upper end down, until eps_hi - eps_lo <= tol.  The upper end is relaxed first;
    should it come out unjammed (path dependence), the bracket moves on to the next of
    ``eps_extend`` (at most ``max_extend`` times) and the flag 'bracket_moved' is set.
    A not converged trial sets 'not_converged_trials' (it counts as carrying load: the
    jamming strain is then an upper bound).  The coordination, rattlers, stress and energy
    are those of the converged jammed trial of smallest eps33 (``eps33_packing``; the
    bracket's upper end unless that one did not converge: flag 'jammed_end_not_converged').
    """
    if not eps_hi > eps_lo:
        raise ValueError(f"bisect_onset: eps_hi {eps_hi} is not above eps_lo {eps_lo}")
    x_lo = np.asarray(x_lo, dtype=float).reshape(system.n, 3)
    bis = _Bisection(system, box0, relax, eps_lo, x_lo, log)
    hi = _narrow(bis, _upper_end(bis, eps_hi, list(eps_extend), max_extend), tol)
    if particle_volume is None:
        particle_volume = float(np.sum(4.0 / 3.0 * np.pi * system.radii ** 3))
    return _onset(bis, hi, particle_volume)


def step_states(steps, scene, engine: str) -> list[str]:
    """The state of every recorded step: the ``state`` column, else classify_state of its
    energy and residual with the engine's tolerance (records written before the column)."""
    if "state" in steps.columns:
        return [str(s) for s in steps["state"]]
    p = scene.particles
    from gma.pma import kernel
    law = kernel.Law.from_scene(scene)
    tol = scene.pma.tolerance if engine == "pma" else scene.yade.tolerance
    return [geometry.classify_state(float(e), p.count, law.n_pp, p.radius, float(r), tol)
            for e, r in zip(steps["energy"], steps["residual"])]


def start_positions(run_dir: Path, step: int) -> np.ndarray:
    """Positions (N, 3) of a recorded step: gma.pma's checkpoint or a contacts file."""
    from gma import record

    ck = run_dir / "state" / f"step_{step:04d}.npz"
    if ck.exists():
        return record.read_checkpoint_npz(ck, "positions").reshape(-1, 3)
    cf = run_dir / "contacts" / f"step_{step:04d}.npz"
    if cf.exists():
        return np.asarray(record.read_contacts(cf)["positions"], dtype=float).reshape(-1, 3)
    raise record.RecordError(f"{run_dir}: step {step} has neither a gma.pma checkpoint "
                             f"({ck.name}) nor a contacts file with positions ({cf.name}); "
                             f"the bisection needs the last unjammed state")


def locate(run_dir, tol: float = JAMMING_TOL, log=None, write: bool = True,
           unjammed_surrogate: int | None = None, out_path=None) -> dict:
    """The jamming point of a run record (module docstring); written to ``out_path`` (default
    RUN_DIR/jamming.json).  ``unjammed_surrogate``: the trials' pma.unjammed_surrogate budget
    in place of the record's scene's (gma.pma.surrogate; 0: off)."""
    from gma import record, scene as scene_mod
    from gma.pma import driver, kernel
    from gma.pma.system import System

    run_dir = Path(run_dir)
    rec = record.read_record(run_dir)
    sc = scene_mod.from_dict(rec.meta["scene"])
    if unjammed_surrogate is not None:
        sc = sc.with_changes(pma={"unjammed_surrogate": int(unjammed_surrogate)})
    steps = rec.steps.sort_values("step").reset_index(drop=True)
    states = step_states(steps, sc, rec.meta.get("engine", ""))
    jammed = [i for i, s in enumerate(states) if s == geometry.STATE_JAMMED]
    if not jammed:
        raise ValueError(f"{run_dir}: no recorded step is jammed (states: "
                         f"{sorted(set(states))}); no jamming point on this path")
    j = jammed[0]
    before = [i for i in range(j) if states[i] == geometry.STATE_UNJAMMED]
    if not before:
        raise ValueError(f"{run_dir}: jammed from the first recorded step on; no unjammed "
                         f"state to start the bisection from")
    u = before[-1]
    flags = []
    if j - u > 1:
        flags.append(f"steps_between_not_converged:{','.join(str(int(steps['step'][i])) for i in range(u + 1, j))}")
    k_u, k_j = int(steps["step"][u]), int(steps["step"][j])
    eps_u, eps_j = float(steps["eps33"][u]), float(steps["eps33"][j])
    later = [float(steps["eps33"][i]) for i in range(j + 1, min(j + 3, len(steps)))]
    x0 = start_positions(run_dir, k_u)
    # the radii as recorded (step 0's contacts file); a record without it has the scene's
    # monodisperse radius
    if (run_dir / "contacts" / "step_0000.npz").is_file():
        radii = np.asarray(rec.contacts(0)["radii"], dtype=float)
        if len(radii) != len(x0):
            raise record.RecordError(f"{run_dir}: contacts/step_0000.npz has {len(radii)} radii "
                                     f"for {len(x0)} particles")
    else:
        radii = np.full(len(x0), sc.particles.radius)
    law = kernel.Law.from_scene(sc)
    A, c = geometry.compaction_box(sc.box0, eps_u)
    system = System(radii, law, *geometry.walls(A, c), c, ordering=sc.pma.ordering)

    def relax(system, x, volume):
        # every trial starts from the lower bracket's state, unjammed
        return driver.relax_state(system, x, sc, volume, start_unjammed=True)

    if log:
        log(f"{run_dir}: jamming between step {k_u} (eps33 = {eps_u:.4f}, unjammed) and step "
            f"{k_j} (eps33 = {eps_j:.4f}, jammed); bisecting to {tol:g}")
    t0 = time.perf_counter()
    onset = bisect_onset(system, sc.box0, x0, eps_u, eps_j, relax, tol=tol,
                         particle_volume=sc.particle_volume, log=log, max_extend=len(later),
                         eps_extend=later)
    out = {"run_dir": str(run_dir), "engine": rec.meta.get("engine", ""), "scene": sc.name,
           "criterion": (f"unjammed: relaxed elastic energy below "
                         f"{geometry.UNJAMMED_ENERGY_PER_PARTICLE:g} n_H R^2.5 per particle "
                         f"(gma.geometry.classify_state); jammed: above it with residual below "
                         f"pma.tolerance = {sc.pma.tolerance:g}"),
           "tolerance_eps33": tol, "from_step": k_u, "to_step": k_j,
           "unjammed_surrogate": sc.pma.unjammed_surrogate,
           "seconds": time.perf_counter() - t0, **onset.to_dict()}
    out["flags"] = flags + out["flags"]
    out["z_isostatic"] = Z_ISOSTATIC
    out_path = Path(out_path) if out_path else run_dir / "jamming.json"
    if write:
        record.atomic_write_bytes(out_path, (json.dumps(out, indent=1) + "\n").encode())
    if log:
        log(f"{out_path}: eps33 = {onset.eps33:.5f} +- {onset.half_width:.1e} "
            f"(relative density {onset.rel_density:.5f}), Z = {onset.coordination:.3f} without "
            f"{onset.n_rattlers} rattlers at eps33 = {onset.eps33_packing:.5f}"
            + (f"; flags {', '.join(out['flags'])}" if out["flags"] else ""))
    return out


def main_cli(args) -> int:
    """``python -m gma jamming RUN_DIR [--tol 1e-4] [--unjammed-surrogate N] [--out PATH]``."""
    locate(args.run_dir, tol=args.tol, log=lambda s: print(s, flush=True),
           unjammed_surrogate=args.unjammed_surrogate, out_path=args.out)
    return 0
