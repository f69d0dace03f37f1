"""A harmonic surrogate of the Hertz energy at the jamming transition, against the Hertz
relaxation, side by side on the compaction steps of bench_jamming_steps.py.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_jamming_surrogate.py \
        --case runs/jamspeed/paper-dotfix 10,11 scenes/paper.toml runs/paper10/packing.npz \
        --case runs/paper10-seed4 7 - - \
        [--candidates baseline,surrogate,surrogate-newton,warm-2000] [--seconds 330] \
        [--reference-overlap 1e-3] [--surrogate-tol 1e-6] [--csv out.csv]

The cases and their starts are bench_jamming_steps.py's (``--case RUN STEPS SCENE PACKING``:
the checkpoint of the step before, mapped into the step's die).

Why a surrogate.  The Hertz energy 0.4 n_H g^2.5 is degenerate at zero overlap g (force
~ g^1.5, stiffness ~ g^0.5 -> 0), so a minimiser approaches the zero-energy set of an
unjammed packing slowly; whether a configuration without overlaps exists in a box does
not depend on the repulsive law.  The harmonic energy

    E_h = sum 0.5 k_pp g^2 + sum 0.5 k_pw h^2,   k = n sqrt(reference_overlap R)

(the secant stiffness of the Hertz contact at the reference overlap, so that the force
floor of gma.geometry.force_scale is the same) has the same zero set, walls included, and
does not degenerate there.

Candidates (each from the same start, with the scene's tolerance and budgets):

``baseline``          gma.pma.driver.relax_increment (Hertz: L-BFGS to first_order_until,
                      then Newton, stopped below the unjammed floor).
``surrogate``         the scheme: minimise E_h from the start (the same L-BFGS-then-Newton
                      minimiser, to ``--surrogate-tol``); as soon as a configuration it
                      evaluates has a Hertz energy below the unjammed floor it stops there
                      (an unjammed Hertz state: classify's test is the energy alone);
                      otherwise the packing is jammed and relax_increment continues from
                      the surrogate's minimum.
``surrogate-newton``  the same with Newton on E_h from the start (no L-BFGS phase).
``warm-N``            N evaluations of L-BFGS on E_h (the same floor stop), then
                      relax_increment whatever E_h has reached: the surrogate as a warm start.

Columns: seconds (wall clock), cpu_s (this process's CPU time, threads summed: the figure
to compare on a loaded machine) and energy-gradient evaluations of the whole candidate, of
them on the surrogate (sur_s, sur_evals); how the surrogate phase ended (sur_end:
below_floor, converged, budget, warm-N, timeout, '-') and the candidate (end:
surrogate, surrogate-timeout, hertz, hertz-timeout); the state by driver.classify of the
Hertz energy and residual of the final configuration, its residual, E and E / floor,
largest overlap, contacts and rattlers; the neighbour-list builds.  ``--seconds`` caps
one candidate on one step (a wall-clock check in the energy function; the state is then
the lowest-energy configuration evaluated, and the minimiser's own counters are lost).
Evaluation counts are deterministic; seconds depend on the machine's load.

Measured (2-core machine shared with other jobs, OMP_NUM_THREADS=1, nice 10): seconds are
CPU seconds of one side-by-side run where marked c, else wall seconds of separate runs
(cap: stopped by --seconds):

    step                   candidate          seconds  evaluations  state          E/floor
    paper 0.050            baseline           174.2 c      163,308  unjammed       1
      (unjammed)           surrogate           32.8 c       27,551  unjammed       0.999
                           warm-2000           89.5         67,125  unjammed       1
                           surrogate-newton   240 cap      124,710  not_converged  10.8
    paper 0.055            baseline           121.8         34,448  jammed         2.35e5
      (first jammed)       surrogate          200 cap      166,229  not_converged  203
                           warm-2000          132.8        107,518  jammed         1.67e4
    paper10-seed4 0.060    baseline            29.6         20,077  not_converged  7.86e6
                           surrogate           51.8         37,418  not_converged  5.54e6
                           warm-2000           33.0         22,057  not_converged  8.23e6
    paper10-seed4 0.070    baseline            29.0 c       20,062  not_converged  5.56e7
                           surrogate           16.8 c       12,204  jammed         6.78e7
                           warm-2000          109.4         14,524  jammed         6.18e7

The unjammed step reaches the floor in a sixth of the evaluations on the surrogate (5x
less CPU).  The first jammed steps are another matter: at paper 0.055 L-BFGS on E_h creeps
as on the Hertz energy (so the slowing down there is not the law's degeneracy alone) and
had not finished after 166,000 evaluations; at seed4 0.060 the Hertz relaxation from the
harmonic minimum spent its whole 20,000-evaluation budget again and ended not converged
(residual 1.8); at seed4 0.070 it converged in 2,551 (the baseline does not converge in
the budget).  The candidates end in different minima (energies up to 14x apart at 0.055):
near jamming the minimum reached depends on the path.  On the small scene
(runs/small-r0-walls, step 0.015) the surrogate ended jammed (E 1.3e-5 J, a converged
Hertz minimum) where the Hertz relaxation from the same start was still descending (35x
the floor after 20,000 evaluations; the record: unjammed): the two laws share the zero
set, not the basins.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import bench_jamming_steps as steps  # noqa: E402
import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402
from gma.pma import driver, kernel, surrogate  # noqa: E402
from gma.pma.system import System  # noqa: E402

# name -> (surrogate minimiser: 'lbfgs' (then Newton), 'newton' or 'warm'; L-BFGS
# evaluations of a warm start); None: the Hertz baseline
CANDIDATES = {
    "baseline": None,
    "surrogate": ("lbfgs", 0),
    "surrogate-newton": ("newton", 0),
    "warm-2000": ("warm", 2000),
    "warm-10000": ("warm", 10000),
}


class OutOfTime(Exception):
    """The wall-clock budget of a candidate ran out inside an energy evaluation."""


class Timed:
    """Mixin of a System: a wall-clock deadline checked at every evaluation and the
    lowest-energy configuration evaluated (what is left when the deadline stops a call)."""

    deadline = np.inf
    best_E, best_x = np.inf, None

    def start_clock(self, seconds: float):
        self.deadline = time.perf_counter() + seconds
        self.best_E, self.best_x = np.inf, None

    def keep(self, x, E):
        if E < self.best_E:
            self.best_E, self.best_x = E, np.array(x, dtype=float).reshape(-1, 3)
        if time.perf_counter() > self.deadline:
            raise OutOfTime()


class TimedSystem(Timed, System):
    """The Hertz System with the deadline."""

    def fun(self, xf):
        E, g = super().fun(xf)
        self.keep(xf, E)
        return E, g


class HarmonicSystem(Timed, surrogate.HarmonicSystem):
    """gma.pma.surrogate's HarmonicSystem of the walled ``system`` with the deadline, and the
    Hessians of E_h (for the surrogate-newton candidate) and its contact forces."""

    def fun(self, xf):
        E, g = super().fun(xf)
        self.keep(xf, E)
        return E, g

    def hertz_form(self, c: kernel.Contacts):
        """(contacts, law) on which kernel's Hertz blocks are the harmonic ones: a Hertz
        contact of constant n' = k / (1.5 sqrt(1.5 g)) at overlap 1.5 g has the stiffness
        1.5 n' sqrt(1.5 g) = k and the force n' (1.5 g)^1.5 = k g."""
        g, h = 1.5 * c.g, 1.5 * c.h
        law = kernel.Law(n_pp=self.k_pp / (1.5 * np.sqrt(g)),
                         n_pw=self.k_pw / (1.5 * np.sqrt(h)))
        return replace(c, g=g, h=h, sg=None, sh=None, _forces=None), law

    def hess(self, xf, dofs):
        c, law = self.hertz_form(self.contacts(xf))
        return kernel.hessian(c, law, free=np.asarray(dofs).reshape(self.n, 3).all(axis=1))

    def hess_psd(self, xf, dofs):
        c, law = self.hertz_form(self.contacts(xf))
        return kernel.hessian(c, law, free=np.asarray(dofs).reshape(self.n, 3).all(axis=1),
                              geometric=False)

    def contact_force_list(self, c) -> np.ndarray:
        return np.concatenate([self.k_pp * c.g, self.k_pw * c.h])


def surrogate_phase(h: HarmonicSystem, x, sc, kind, warm, tol):
    """Minimise E_h from x: (configuration (N, 3), how it ended)."""
    o = driver.increment_options(sc, None)
    if kind == "newton":
        o = replace(o, first_order_until=None)
    elif kind == "warm":
        # one L-BFGS burst of ``warm`` evaluations and no Newton step after it
        o = replace(o, first_order_until=tol, first_order_iterations=warm, max_iterations=1)
    try:
        r = h.relax(x, tol, o)
    except surrogate.BelowFloor as stop:
        return stop.x, "below_floor"
    end = "converged" if r.converged else "budget"
    if kind == "warm":
        end = "converged" if r.converged else f"warm-{warm}"
    return r.x.reshape(-1, 3), end


def measure(sc0, radii, cases, names, prefix, seconds, reference_overlap, tol):
    """Every candidate on every case: the table rows."""
    law = kernel.Law.from_scene(sc0)
    rows = []
    for label, e0, e1, x_prev in cases:
        A0, c0, _, _ = driver.compaction_die(sc0.box0, e0)
        A, c, pts, nrm = driver.compaction_die(sc0.box0, e1)
        x0 = driver.map_to_die(A0, c0, x_prev, A, c)
        for name in names:
            spec = CANDIDATES[name]
            s = TimedSystem(radii, law, pts, nrm, c)
            floor = driver.unjammed_floor(s)
            s.fun(x0.ravel())      # compiled kernels loaded before the clock starts
            s.evaluations = 0
            t, cpu = time.perf_counter(), time.process_time()
            x, sur_end, sur_evals, sur_s, builds = x0, "-", 0, 0.0, -s.nlist.builds
            if spec is not None:
                hs = HarmonicSystem(System(radii, law, pts, nrm, c), floor, reference_overlap)
                try:
                    hs.fun(x0.ravel())
                except surrogate.BelowFloor:
                    pass
                hs.evaluations = 0
                hs.start_clock(seconds)
                try:
                    x, sur_end = surrogate_phase(hs, x0, sc0, spec[0], spec[1], tol)
                except OutOfTime:
                    x, sur_end = hs.best_x, "timeout"
                sur_evals, sur_s = hs.evaluations, time.perf_counter() - t
                builds += hs.nlist.builds - 1
            E_x = sum(kernel.energies(s.contacts(x), law))
            end = "surrogate-timeout" if sur_end == "timeout" else "surrogate"
            if sur_end not in ("below_floor", "timeout") and not E_x < floor:
                s.start_clock(seconds - (time.perf_counter() - t))
                try:
                    r = s.relax(x, sc0.pma.tolerance, driver.increment_options(sc0, floor))
                    x, end = r.x.reshape(-1, 3), "hertz"
                except OutOfTime:
                    x, end = s.best_x, "hertz-timeout"
            dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
            builds += s.nlist.builds
            m = s.measure(x, 1.0)
            row = {"step": prefix + label, "candidate": name, "seconds": round(dt, 2),
                   "cpu_s": round(dcpu, 2),
                   "evaluations": s.evaluations + sur_evals, "sur_s": round(sur_s, 2),
                   "sur_evals": sur_evals, "sur_end": sur_end, "end": end,
                   "state": driver.classify(s, m, sc0), "residual": f"{m['residual']:.1e}",
                   "energy_J": f"{m['energy']:.6e}", "E/floor": f"{m['energy'] / floor:.3g}",
                   "max_overlap_R": f"{m['max_overlap'] / s.radius:.2e}",
                   "contacts": m["n_pp"] + m["n_pw"], "rattlers": int(s.rattlers(x).sum()),
                   "nlist_builds": builds}
            rows.append(row)
            print("  ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", nargs=4, action="append", required=True,
                    metavar=("RUN", "STEPS", "SCENE", "PACKING"),
                    help="a record directory with state/ checkpoints, its steps, its scene and "
                         "packing ('-': <run>/scene.toml, <run>/packing.npz); repeatable")
    ap.add_argument("--candidates", default="baseline,surrogate,surrogate-newton,warm-2000")
    ap.add_argument("--seconds", type=float, default=330.0,
                    help="wall-clock cap of one candidate on one step")
    ap.add_argument("--reference-overlap", type=float, default=1e-3,
                    help="k = n sqrt(this x R): the overlap (fraction of R) at which the "
                         "harmonic and Hertz forces agree")
    ap.add_argument("--surrogate-tol", type=float, default=1e-6,
                    help="the residual of the harmonic minimum handed to the Hertz relaxation")
    ap.add_argument("--csv", default=None)
    a = ap.parse_args(argv)
    names = a.candidates.split(",")
    for name in names:
        if name not in CANDIDATES:
            ap.error(f"candidate {name!r} is not one of {list(CANDIDATES)}")
    rows = []
    for run_, steps_, scene_, packing_ in a.case:
        run = Path(run_) if Path(run_).is_absolute() else REPO / run_
        sc0, radii, cases = steps.starts(run, [int(k) for k in steps_.split(",")], False,
                                         None if scene_ == "-" else scene_,
                                         None if packing_ == "-" else packing_)
        rows += measure(sc0, radii, cases, names, f"{sc0.name}:", a.seconds,
                        a.reference_overlap, a.surrogate_tol)
    steps.report(rows, names, a.csv)


if __name__ == "__main__":
    main()
