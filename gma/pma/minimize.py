"""Energy minimisation: damped Newton on a sparse Hessian, L-BFGS phases.

Knows no physics: it takes callables.

``minimize(fun, hess, x0, residual, tol, options=NewtonOptions(), *, split=None,
hess_psd=None, factor=None, x_scale=None, max_step=None, callback=None)``

* ``fun(x) -> (E, g)``: energy and gradient (flat arrays).
* ``hess(x, dofs) -> scipy.sparse`` (nd, nd): the Hessian restricted to the
  boolean dof mask ``dofs`` with the other dofs held fixed.
* ``residual(x, g) -> float``: the convergence measure; converged when <= tol.
* ``options``: the tuning knobs named below (``block``, ``weak_shift``,
  ``first_order_until`` ...), the fields of the frozen :class:`NewtonOptions`;
  ``dataclasses.replace(options, knob=value)`` varies one.  The keyword
  arguments are the problem's own data: the callables below, a factorisation to
  start from, and its lengths (``x_scale``, ``max_step``).
* ``split(x) -> (newton, weak)`` (optional): bool dof masks.  ``newton``
  dofs get the plain Newton step; ``weak`` dofs (rattlers in the caller's
  words: too few constraints for a nonsingular block) are solved with them
  but their diagonal blocks (``block`` x ``block``) get their own shift
  max(0, -lambda_min) + ``weak_shift`` lambda_max, so a zero or negative
  curvature never gives a singular solve or an uphill step (the gradient of a
  sum of contact energies has no component along a zero mode of the contact
  stiffness, so the shift costs nothing there); the remaining dofs (no
  gradient, no curvature: free particles) are held.

* ``hess_psd(x, dofs)`` (optional): a positive semi-definite approximation
  (for contacts: the Gauss-Newton part, without the negative prestress
  terms) used where the Hessian is indefinite.

Phases.  With ``first_order_until`` set, L-BFGS (``first_order``: 'lbfgs', our
own two-loop recursion, or 'scipy-lbfgsb', scipy's L-BFGS-B, whose bound
handling costs several times more per iteration) runs first until the
residual is below it (after a load increment the packing travels a long,
rough path of rearrangements, where a factorisation per step is wasted), and
again for two decades of residual whenever damped Newton crawls (three steps
in a row with alpha < 1/4, e.g. at the jamming transition), within a total
of ``first_order_iterations`` L-BFGS iterations per call; Newton does the
quadratic end game.  Measured on the small scene: 10-30x faster than Newton
alone.  Once that budget is spent, ``max_crawl`` crawling steps in a row end
the call (not converged), and so do ``max_crawl`` Newton steps that together
lower the residual less than tenfold: at the paper scale's jamming transition
500 such Newton steps cost 4 minutes and gained nothing.

``first_order_stall`` (evaluations, 0: off): an L-BFGS burst also ends, and Newton
takes over, once its residual has not fallen tenfold within that many evaluations
(_lbfgs_burst's ``stall``): at the jamming transition L-BFGS creeps for a hundred
thousand evaluations with the residual flat, above first_order_until, before the
energy crosses the unjammed floor or the residual the hand-over.  Off by default:
measured (benchmarks/bench_jamming_steps.py, paper scale, the same starts, a loaded
2-core machine) it wins where L-BFGS creeps towards the floor and loses where the
increment rearranges the packing, where the Newton steps it starts crawl and
refactorise: paper step 0.05 (unjammed) 303 s and 163,308 evaluations without,
99 s (3000) and 139 s (10,000) with; paper step 0.055 64 s converged without, 156 s
not converged (3000) and 191 s (10,000) with; paper10-seed4 step 0.07 57 s not
converged at the 20,000 budget without, 300 s and 586 factorisations (3000) with.

Newton step: H p = -g by a sparse Cholesky (gma.pma.linalg: CHOLMOD; a
breakdown proves H is not positive definite; SuperLU with diagonal pivots
gives the inertia where that is needed).  Where H is indefinite, ``hess_psd`` is
factorised instead (for ``retry_true`` iterations before H is tried again);
without it, or if that is singular, a Levenberg shift mu I grows (x10) until
the matrix is positive definite.  Line search: backtracking (Armijo) on the
energy, with the step capped to ``max_step`` per block (trust region), so the
unbounded derivative of the Hertz stiffness at contact onset (k ~
overlap^1/2) costs a few backtracks, not a stall; after a full step whose end
still slopes down (a degenerate minimum, E ~ overlap^2.5 of a contact that
should open, where Newton only gets to a third), one secant extrapolation
is tried.  Where the predicted decrease is below the resolution of the
energy (the last iterations at tight tolerances) a step is accepted when it
lowers the residual instead.  A factorisation can be reused over iterations
(and supplied from outside, e.g. the equilibrium Hessian for a probe
relaxation) while the residual drops by ``reuse_rate`` per step (modified
Newton); otherwise it is refactorised.

Energy floor: with ``energy_floor`` set, the call stops as soon as the energy
is below it (``below_floor``), in the Newton steps and inside the L-BFGS bursts
alike: every step lowers the energy, so the minimum it would go on to reach lies
lower still (for a sum of contact energies, a state with no load below a
stated energy: the caller's "unjammed").  ``converged`` stays the residual's.

After ``max_failures`` failed Newton steps in a row, ``fallback_iterations``
of L-BFGS run before Newton resumes.  The result reports ``converged``, the
residual, the iterations (Newton steps plus one per L-BFGS burst), the
L-BFGS evaluations (``fallback_iterations``), factorisations and backtracks.

The loops' dot products are single-threaded ones of this module (see DOT_PRODUCTS);
``set_dot_product`` swaps them for numpy's, for A/B measurements.  ``fire`` is an inertial
minimiser (FIRE 2.0) with the same callables and result, its knobs in :class:`FireOptions`.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from gma.pma import linalg

ENGINE_NAMES = ("newton_sparse_cholesky_linesearch",)


@dataclass
class MinimizeResult:
    """x, energy, gradient at x, residual, converged flag and counters."""

    x: np.ndarray
    energy: float
    grad: np.ndarray
    residual: float
    converged: bool
    iterations: int = 0
    newton_iterations: int = 0
    fallback_iterations: int = 0
    factorizations: int = 0
    evaluations: int = 0
    backtracks: int = 0
    psd_steps: int = 0
    extrapolations: int = 0
    max_shift: float = 0.0
    seconds: float = 0.0
    message: str = ""
    below_floor: bool = False    # stopped at an energy below ``energy_floor``
    factor: object = None
    history: list = field(default_factory=list)


class Factor:
    """A factorisation of (H + mu I + diag(extra)) over a dof mask, with what it says of the
    inertia (gma.pma.linalg: CHOLMOD where positive definite, else SuperLU).

    ``need_indefinite=False``: the caller only uses positive definite factors
    (a failed Cholesky is then not redone by SuperLU).
    """

    def __init__(self, H: sp.spmatrix, dofs: np.ndarray, shift: float, extra=None,
                 need_indefinite: bool = True, order=None):
        """``order``: an elimination order of H's dofs (gma.pma.linalg.factor_symmetric);
        None: AMD."""
        self.dofs = np.array(dofs, dtype=bool, copy=True)
        self.shift = shift
        A = H if shift == 0 else H + shift * sp.eye(H.shape[0], format="csc")
        if extra is not None and np.any(extra):
            A = A + sp.diags(extra, format="csc")
        self.fact = linalg.factor_symmetric(A, need_indefinite=need_indefinite, order=order)
        if self.fact is None:   # exactly singular, or not positive definite (and not needed)
            self.negative, self.min_pivot_ratio = -1, 0.0
        else:
            self.negative, self.min_pivot_ratio = self.fact.negative, self.fact.min_pivot_ratio

    @property
    def lu(self):
        """The factorisation (None when there is nothing to solve with)."""
        return self.fact

    @property
    def positive_definite(self) -> bool:
        return self.negative == 0 and self.min_pivot_ratio > 1e-14

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self.fact is None:
            raise np.linalg.LinAlgError("the matrix is singular or not positive definite")
        return self.fact.solve(b)

    def matches(self, dofs) -> bool:
        return self.dofs.shape == dofs.shape and bool(np.array_equal(self.dofs, dofs))


def factorize(H, dofs, scale: float, shift0: float = 0.0, max_tries: int = 12,
              extra=None, order=None) -> Factor:
    """Factor of H + diag(extra) + mu scale I, the smallest mu in {shift0, 1e-8, 1e-7 ...}
    that makes it positive definite (the last one tried if none does)."""
    mu = shift0
    for tries in range(1, max_tries + 1):
        f = Factor(H, dofs, mu * scale, extra, need_indefinite=tries == max_tries, order=order)
        f.tries = tries
        if f.positive_definite:
            f.mu = mu
            return f
        mu = 1e-8 if mu == 0 else mu * 10.0
    f.mu = mu
    if f.lu is None:
        f = Factor(H, dofs, mu * scale + 1.0 * scale, extra, order=order)
        f.mu, f.tries = mu + 1.0, max_tries + 1
    return f


def block_shifts(H, weak_local, block: int, rel: float) -> np.ndarray:
    """Per-dof shift (nd,) for the weak blocks of H (local dof mask weak_local)."""
    shift = np.zeros(H.shape[0])
    idx = np.nonzero(weak_local)[0]
    if len(idx) == 0:
        return shift
    starts = idx[::block]
    Hc = sp.csr_matrix(H)
    blocks = np.zeros((len(starts), block, block))
    for a in range(block):
        for b in range(block):
            blocks[:, a, b] = np.asarray(Hc[starts + a, starts + b]).ravel()
    w = np.linalg.eigvalsh(0.5 * (blocks + blocks.transpose(0, 2, 1)))
    lam_max = np.maximum(np.abs(w).max(axis=1), 1e-300)
    mu = np.maximum(0.0, -w[:, 0]) + rel * lam_max
    shift[idx] = np.repeat(mu, block)
    return shift


def _cap(p, max_step, block):
    """Largest alpha <= 1 keeping every block's displacement below max_step."""
    if max_step is None or len(p) == 0:
        return 1.0
    # no block can be longer than sqrt(block) times the largest component
    if float(np.max(np.abs(p))) * np.sqrt(block) <= max_step:
        return 1.0
    q = p.reshape(-1, block)
    m = float(np.sqrt(np.max(np.einsum("ij,ij->i", q, q))))
    return 1.0 if m <= max_step else max_step / m


def _backtrack(fun, residual, x, E, r, p, slope, alpha, alpha_min, evaluations=None,
               tiny=False):
    """Backtracking (Armijo, c = 1e-4) from x (energy E, residual r) along the descent direction
    p (slope g.p < 0), halving alpha while it is above alpha_min and within ``evaluations``
    (None: no limit).  Where the energy cannot resolve the decrease (``tiny``: the predicted
    one is below its round-off; or a rise within 1e-13 |E|) a point of lower residual is
    taken.  ((alpha, x, E, g) of the accepted point, or None; the evaluations spent)."""
    count = 0
    while alpha > alpha_min and (evaluations is None or count < evaluations):
        xn = x + alpha * p
        En, gn = fun(xn)
        count += 1
        if np.isfinite(En):
            if En <= E + 1e-4 * alpha * slope:
                return (alpha, xn, En, gn), count
            if tiny or En - E <= 1e-13 * abs(E):
                if residual(xn, gn) < r:
                    return (alpha, xn, En, gn), count
        alpha *= 0.5
    return None, count


def _start(fun, residual, x0) -> MinimizeResult:
    """The result of a call at its start, x0 evaluated (a copy); its message says so where the
    energy is not finite there."""
    x = np.array(x0, dtype=float, copy=True)
    E, g = fun(x)
    res = MinimizeResult(x=x, energy=E, grad=g, residual=residual(x, g), converged=False,
                         evaluations=1)
    if not np.isfinite(E):
        res.message = "energy is not finite at the start"
    return res


def _finish(res: MinimizeResult, tol, t0, unconverged: str) -> MinimizeResult:
    """The end of a call: converged by the residual, the message where none is set yet
    (``unconverged`` for a call that ran out of iterations), the seconds since t0."""
    res.converged = bool(res.residual <= tol)
    if not res.message:
        res.message = ("converged" if res.converged else "energy below the floor"
                       if res.below_floor else unconverged)
    res.seconds = time.perf_counter() - t0
    return res


# --------------------------------------------------------------------------
# First-order bursts: in place on a MinimizeResult, at most ``iterations`` evaluations


def _scipy_lbfgsb_burst(fun, residual, res: MinimizeResult, tol, iterations, x_ref, stop=None,
                       x_scale=None, memory: int = 10, block: int = 3, energy_floor=None):
    """A burst of scipy's L-BFGS-B from res.x (in place on res), at most ``iterations``
    evaluations, stopped early once the residual is below ``stop`` (default tol)."""
    from scipy.optimize import minimize as sp_minimize

    stop = tol if stop is None else stop
    scale = float(x_scale) if x_scale else (float(np.max(np.abs(x_ref))) or 1.0)
    e_scale = abs(res.energy) if res.energy else 1.0
    best = {"x": res.x, "E": res.energy, "g": res.grad, "r": res.residual}
    count = [0]
    x0 = res.x.copy()

    def f(z):
        xx = x0 + z * scale
        E, g = fun(xx)
        count[0] += 1
        if np.isfinite(E) and E <= best["E"]:
            best.update(x=xx, E=E, g=g, r=None)
        if not np.isfinite(E):
            return np.inf, np.zeros_like(z)
        return E / e_scale, g * (scale / e_scale)

    def cb(intermediate_result):
        if best["r"] is None:
            best["r"] = residual(best["x"], best["g"])
        if best["r"] <= stop or (energy_floor is not None and best["E"] < energy_floor):
            raise StopIteration

    sp_minimize(f, np.zeros_like(x0), jac=True, method="L-BFGS-B", callback=cb,
                # scipy checks maxfun between iterations: it may finish a line search past it
                options={"maxiter": iterations, "maxfun": iterations, "ftol": 0.0,
                         "gtol": 0.0, "maxcor": memory})
    res.x, res.energy, res.grad = best["x"], best["E"], best["g"]
    res.residual = residual(res.x, res.grad)
    res.below_floor = energy_floor is not None and res.energy < energy_floor
    res.evaluations += count[0]
    res.fallback_iterations += count[0]
    res.iterations += 1


def _lbfgs_burst(fun, residual, res: MinimizeResult, tol, iterations, x_ref, stop=None,
                 x_scale=None, memory: int = 10, block: int = 3, energy_floor=None,
                 stall: int = 0, hess=None, precondition_every: int = 0,
                 precondition: str = "jacobi"):
    """A burst of L-BFGS from res.x (in place on res), at most ``iterations``
    evaluations, stopped once the residual is below ``stop`` (default tol).

    Unconstrained L-BFGS (two-loop recursion, ``memory`` pairs, the first
    step scaled to 1e-3 x_scale, every step capped to a quarter x_scale per
    block, backtracking Armijo on the energy; at the energy's resolution a
    step that lowers the residual is taken).  scipy's L-BFGS-B spends about
    0.1 ms per correction pair per iteration at 22,000 dofs in its bound
    handling, several times the compiled energy and gradient; this costs a
    few dot products per pair.

    ``stall`` (evaluations, 0: never): the burst also ends when the residual is not below a
    tenth of what it was ``stall`` evaluations before (L-BFGS creeping through a flat
    landscape, the jamming transition: Newton takes over).

    ``hess`` (optional, ``hess(x, dofs)``, positive semi-definite): the initial inverse Hessian
    of the recursion is, with ``precondition`` 'jacobi', the inverse of its diagonal blocks
    (:func:`block_jacobi`), with 'hessian' the whole matrix's, shifted to positive definite
    and factorised (:func:`hessian_solve`), instead of a multiple of the identity; rebuilt
    every ``precondition_every`` evaluations (0: once, at the start).  Why: the stiffness of the
    blocks spans decades where some contacts have just closed (Hertz: k ~ overlap^1/2), and a
    scalar H0 takes every block's step at the stiffest one's scale.
    """
    energy = _compiled_energy(fun) if hess is None and block == 3 else None
    if energy is not None:
        from gma.pma import compiled_lbfgs
        return compiled_lbfgs.burst(energy, res, tol, iterations, x_ref, stop, x_scale, memory,
                                    block, energy_floor, stall)
    stop = tol if stop is None else stop
    scale = float(x_scale) if x_scale else (float(np.max(np.abs(x_ref))) or 1.0)
    x, E, g = res.x.copy(), res.energy, res.grad.copy()
    r = res.residual
    pairs = _Pairs(memory, len(x))
    count = 0
    floor = -np.inf if energy_floor is None else energy_floor
    mark_count, mark_r = 0, r       # the stall test's reference point
    h0, built = None, -1
    while count < iterations and r > stop and E >= floor:
        if stall and count - mark_count >= stall:
            if r > 0.1 * mark_r:
                break
            mark_count, mark_r = count, r
        if hess is not None and (built < 0 or (precondition_every
                                               and count - built >= precondition_every)):
            H = hess(x, np.ones(len(x), dtype=bool))
            h0 = block_jacobi(H, block) if precondition == "jacobi" else hessian_solve(H)
            built = count
        d, slope = pairs.descent(g, block, scale, h0)
        step, used = _backtrack(fun, residual, x, E, r, d, slope, _cap(d, 0.25 * scale, block),
                                1e-10, iterations - count)
        count += used
        if step is None:
            if not pairs.count:
                break
            pairs.count = 0          # a stale curvature model: restart from steepest descent
            continue
        _, xn, En, gn = step
        pairs.add(xn - x, gn - g)
        x, E, g = xn, En, gn
        r = residual(x, g)
    res.x, res.energy, res.grad, res.residual = x, E, g, r
    res.below_floor = E < floor
    res.evaluations += count
    res.fallback_iterations += count
    res.iterations += 1


# Whether plain L-BFGS bursts run compiled (gma.pma.compiled_lbfgs) where the energy offers it:
# the same iterates, bits and evaluations as the Python loop, without its per-iteration
# overhead.  set_compiled_burst switches it for A/B measurements and tests.
_compiled_burst = True


def set_compiled_burst(on: bool) -> bool:
    """Run plain L-BFGS bursts compiled (True) or in Python; returns the previous setting."""
    global _compiled_burst
    previous, _compiled_burst = _compiled_burst, bool(on)
    return previous


def _compiled_energy(fun):
    """The CompiledEnergy of fun's system (a bound ``fun`` whose object has compiled_energy()),
    or None: the burst then runs in Python.  Only with this module's own compiled dot product
    and recursion (set_dot_product 'own'), so the two loops sum in the same order."""
    if not (_compiled_burst and _dot_kind == "own" and hasattr(_two_loop, "py_func")):
        return None
    getter = getattr(getattr(fun, "__self__", None), "compiled_energy", None)
    return getter() if getter is not None else None


class _Pairs:
    """L-BFGS correction pairs (s, y, 1/s.y) in ring buffers of ``memory``: ``count`` in use,
    the newest at (head - 1) % memory."""

    def __init__(self, memory: int, n: int):
        self.memory = memory
        self.S = np.zeros((memory, n))
        self.Y = np.zeros((memory, n))
        self.rho = np.zeros(memory)
        self.count = 0
        self.head = 0

    def descent(self, g, block, scale, h0=None):
        """(d, g.d): the two-loop direction (initial inverse Hessian: ``h0``'s blocks, (nb,
        block, block), else s.y / y.y of the newest pair), or where there are no pairs or they
        give no descent steepest descent with a largest component of 1e-3 scale (the pairs are
        then dropped)."""
        slope = np.nan
        if self.count:
            order = (self.head - 1 - np.arange(self.count)) % self.memory    # newest first
            if h0 is None:
                d = _two_loop(g, self.S, self.Y, self.rho, order, block)
            elif callable(h0):
                q = g.copy()
                a = _first_loop(q, self.S, self.Y, self.rho, order)
                q = h0(q)
                _second_loop(q, self.S, self.Y, self.rho, order, a)
                d = _descent_held(q, g, block)
            else:
                d = _two_loop_h0(g, self.S, self.Y, self.rho, order, h0)
            slope = _dot(g, d)
        if not (np.isfinite(slope) and slope < 0):
            self.count = 0
            d = -g * (1e-3 * scale / (float(np.max(np.abs(g))) or 1.0))
            slope = _dot(g, d)
        return d, slope

    def add(self, s, y):
        """Store the pair unless its curvature s.y is not positive beyond round-off."""
        sy = _dot(s, y)
        if sy > 1e-12 * float(np.sqrt(_dot(s, s) * _dot(y, y))):
            self.S[self.head] = s
            self.Y[self.head] = y
            self.rho[self.head] = 1.0 / sy
            self.head = (self.head + 1) % self.memory
            self.count = min(self.count + 1, self.memory)


def _two_loop_py(g, S, Y, rho, order, block):
    """L-BFGS direction -H g by the two-loop recursion over the pairs ``order`` (newest first),
    H0 = (s.y / y.y of the newest pair) I; blocks of ``block`` dofs whose gradient is exactly
    zero get no step.  Why: the secant pairs couple every dof, so a particle that has lost its
    last contact keeps being moved along its old steps (by the s terms) with nothing in the
    energy to stop it, until it runs into a neighbour and the line search cuts the whole step;
    without a gradient it has no descent to offer, so holding it keeps d a descent direction."""
    q = g.copy()
    a = np.empty(len(order))
    for t, k in enumerate(order):
        a[t] = rho[k] * (S[k] @ q)
        q -= a[t] * Y[k]
    k0 = order[0]
    q *= (S[k0] @ Y[k0]) / (Y[k0] @ Y[k0])
    for t in range(len(order) - 1, -1, -1):
        k = order[t]
        b = rho[k] * (Y[k] @ q)
        q += (a[t] - b) * S[k]
    zero = ~np.any(g.reshape(-1, block) != 0.0, axis=1)
    q.reshape(-1, block)[zero] = 0.0
    return -q


def _dot_rows(a, b):
    """a . b of two flat float arrays, summed in eight lanes (element i into lane i mod 8, the
    tail into lane 0) combined as ((l0 + l1) + (l2 + l3)) + ((l4 + l5) + (l6 + l7)).

    Why this order and not the compiler's: a reduction compiled with fastmath is summed in as
    many lanes as the CPU's vectors hold, so the same run gave other minima on another CPU
    (tiny's record differed between numba's native and generic targets on one machine, and the
    kept records could not be rerun on another machine). A fixed order is the same sum on any
    CPU; numba's SLP vectorizer, off by default, would pack the eight lanes into vectors."""
    n = a.shape[0]
    full = n - n % 8
    l0 = l1 = l2 = l3 = l4 = l5 = l6 = l7 = 0.0
    for i in range(0, full, 8):
        l0 += a[i] * b[i]
        l1 += a[i + 1] * b[i + 1]
        l2 += a[i + 2] * b[i + 2]
        l3 += a[i + 3] * b[i + 3]
        l4 += a[i + 4] * b[i + 4]
        l5 += a[i + 5] * b[i + 5]
        l6 += a[i + 6] * b[i + 6]
        l7 += a[i + 7] * b[i + 7]
    for i in range(full, n):
        l0 += a[i] * b[i]
    return ((l0 + l1) + (l2 + l3)) + ((l4 + l5) + (l6 + l7))


def _first_loop(q, S, Y, rho, order):
    """The recursion's first loop over the pairs ``order`` (newest first), in place on q;
    returns the coefficients alpha."""
    n = q.shape[0]
    m = order.shape[0]
    a = np.empty(m)
    for t in range(m):
        k = order[t]
        at = rho[k] * _dot_rows(S[k], q)
        a[t] = at
        for i in range(n):
            q[i] -= at * Y[k, i]
    return a


def _second_loop(q, S, Y, rho, order, a):
    """The recursion's second loop (oldest pair first), in place on q."""
    n = q.shape[0]
    for t in range(order.shape[0] - 1, -1, -1):
        k = order[t]
        c = a[t] - rho[k] * _dot_rows(Y[k], q)
        for i in range(n):
            q[i] += c * S[k, i]


def _descent_held(q, g, block):
    """-q, with no step on the blocks whose gradient is exactly zero (in place)."""
    n = q.shape[0]
    for b0 in range(0, n, block):
        loaded = False
        for i in range(b0, b0 + block):
            if g[i] != 0.0:
                loaded = True
        for i in range(b0, b0 + block):
            q[i] = -q[i] if loaded else 0.0
    return q


def _two_loop_fused(g, S, Y, rho, order, block):
    """_two_loop_py in explicit loops (no temporaries: 0.24 ms against 0.34 ms at 22,000 dofs
    and 10 pairs, compiled)."""
    n = g.shape[0]
    q = g.copy()
    a = _first_loop(q, S, Y, rho, order)
    k0 = order[0]
    gamma = _dot_rows(S[k0], Y[k0]) / _dot_rows(Y[k0], Y[k0])
    for i in range(n):
        q[i] *= gamma
    _second_loop(q, S, Y, rho, order, a)
    return _descent_held(q, g, block)


def _two_loop_h0_fused(g, S, Y, rho, order, h0):
    """_two_loop_fused with the initial inverse Hessian given as blocks h0 (nb, b, b), scaled
    by s.y / y.h0.y of the newest pair (so that it matches the pair's curvature on average)."""
    n = g.shape[0]
    nb = h0.shape[0]
    block = h0.shape[1]
    q = g.copy()
    a = _first_loop(q, S, Y, rho, order)
    k0 = order[0]
    sy = 0.0
    yhy = 0.0
    r = np.empty(n)
    for b in range(nb):
        for u in range(block):
            acc_q = 0.0
            acc_y = 0.0
            for v in range(block):
                acc_q += h0[b, u, v] * q[b * block + v]
                acc_y += h0[b, u, v] * Y[k0, b * block + v]
            r[b * block + u] = acc_q
            sy += S[k0, b * block + u] * Y[k0, b * block + u]
            yhy += Y[k0, b * block + u] * acc_y
    gamma = sy / yhy if yhy > 0.0 else 1.0
    for i in range(n):
        q[i] = gamma * r[i]
    _second_loop(q, S, Y, rho, order, a)
    return _descent_held(q, g, block)


def block_jacobi(H, block: int, rel_shift: float = 1e-2) -> np.ndarray:
    """The inverses (nb, block, block) of the diagonal blocks of the sparse symmetric H, each
    shifted by ``rel_shift`` times the mean diagonal of the nonzero blocks (so a block with
    little or no curvature, a contact just closed or none, gets a bounded step, not an
    infinite one)."""
    H = sp.coo_matrix(H)
    n = H.shape[0]
    nb = n // block
    keep = (H.row // block) == (H.col // block)
    D = np.zeros((nb, block, block))
    np.add.at(D, (H.row[keep] // block, H.row[keep] % block, H.col[keep] % block),
              H.data[keep])
    trace = np.einsum("bii->b", D) / block
    loaded = trace > 0
    shift = rel_shift * (float(trace[loaded].mean()) if loaded.any() else 1.0)
    D += shift * np.eye(block)
    return np.linalg.inv(D)


def hessian_solve(H, rel_shift: float = 1e-4):
    """q -> (H + mu I)^-1 q for the sparse symmetric positive semi-definite H, with mu the
    smallest of rel_shift, 10 rel_shift ... times the mean diagonal that makes the Cholesky
    factorisation succeed (:func:`factorize`)."""
    d = np.abs(H.diagonal())
    scale = float(d[d > 0].mean()) if np.any(d > 0) else 1.0
    fac = factorize(sp.csc_matrix(H), np.ones(H.shape[0], dtype=bool), scale, rel_shift)
    return fac.solve


def _dot_einsum(a, b) -> float:
    """a . b without BLAS (numpy's own einsum loop)."""
    return float(np.einsum("i,i->", a, b))


def _dot_blas(a, b) -> float:
    """a . b by numpy's ``a @ b`` (its threaded BLAS)."""
    return float(a @ b)


# Why not ``a @ b``: numpy hands a dot product of this size (22,000 dofs at the paper scale) to
# its threaded OpenBLAS, whose threads wait for a core that the rest of the machine keeps busy:
# 9.7 ms a dot product on this 2-core machine at load 4-5 against 8 us with one thread, so the
# four dot products of an L-BFGS iteration cost 30-50 ms, ten to twenty times the energy,
# gradient and two-loop recursion together (1,000 L-BFGS evaluations from paper10-seed4's
# step 0.07: 50.9 s with ``a @ b``, 3.5 s with this loop, one run side by side,
# ``benchmarks/bench_jamming_steps.py --dot-check 1000``).  The dot products of the
# minimisers' loops are therefore their own single-threaded loops.  (CHOLMOD's factorisation
# keeps its threads: 0.32 s against 0.72 s single-threaded on a paper-scale Hessian.)
try:   # compiled where numba is installed (a pinned dependency): a tenth of the numpy loop's cost
    import numba as _numba
    # no fastmath anywhere: its sums depend on the CPU's vector width (_dot_rows)
    # the loops the two recursions share first: the compiled callers bind these names
    _dot_rows = _numba.njit(cache=True, nogil=True)(_dot_rows)
    _first_loop = _numba.njit(cache=True, nogil=True)(_first_loop)
    _second_loop = _numba.njit(cache=True, nogil=True)(_second_loop)
    _descent_held = _numba.njit(cache=True, nogil=True)(_descent_held)
    _two_loop = _numba.njit(cache=True, nogil=True)(_two_loop_fused)
    _two_loop_h0 = _numba.njit(cache=True, nogil=True)(_two_loop_h0_fused)
    _dot_own = _dot_rows
except ImportError:  # pragma: no cover
    _two_loop = _two_loop_py
    _two_loop_h0 = _two_loop_h0_fused
    _dot_own = _dot_einsum

# The dot products set_dot_product chooses from: 'own' (the default: the compiled loop, numpy's
# einsum without numba), 'einsum' (numpy's einsum loop, no BLAS), 'blas' (numpy's a @ b).
DOT_PRODUCTS = {"own": _dot_own, "einsum": _dot_einsum, "blas": _dot_blas}
_dot = _dot_own
_dot_kind = "own"


def set_dot_product(kind: str) -> str:
    """Make ``kind`` (a key of DOT_PRODUCTS) the dot product of the minimisers' loops, for
    every later call in this process; returns the kind it replaces, to restore it with.  For
    A/B measurements of the summation order and of BLAS's threads (``benchmarks/
    bench_jamming_steps.py --dot-check``): another kind sums in another order, so the
    round-off and, at rearrangements, the path differ from the records'."""
    global _dot, _dot_kind
    if kind not in DOT_PRODUCTS:
        raise ValueError(f"set_dot_product: {kind!r} is not one of {list(DOT_PRODUCTS)}")
    previous = _dot_kind
    _dot, _dot_kind = DOT_PRODUCTS[kind], kind
    return previous


def _fire_burst(fun, residual, res: MinimizeResult, tol, iterations, x_ref, stop=None,
                x_scale=None, memory: int = 10, block: int = 3, energy_floor=None, hess=None):
    """A burst of :func:`fire` from res.x (in place on res), time step from ``hess``."""
    stop = tol if stop is None else stop
    scale = float(x_scale) if x_scale else (float(np.max(np.abs(x_ref))) or 1.0)
    # the budget counts evaluations, and fire's first one is of the start
    options = FireOptions(max_iterations=max(iterations - 1, 0), block=block,
                          energy_floor=energy_floor)
    r = fire(fun, res.x, residual, stop, options, hess=hess, max_step=0.25 * scale)
    res.x, res.energy, res.grad, res.residual = r.x, r.energy, r.grad, r.residual
    res.below_floor = r.below_floor
    res.evaluations += r.evaluations
    res.fallback_iterations += r.evaluations
    res.iterations += 1


# The first-order methods of NewtonOptions.first_order; those in NEEDS_HESSIAN get the
# positive semi-definite Hessian (hess_psd, else hess) as ``hess``.
FIRST_ORDER = {"lbfgs": _lbfgs_burst, "lbfgs-jacobi": _lbfgs_burst,
               "lbfgs-hessian": _lbfgs_burst,
               "scipy-lbfgsb": _scipy_lbfgsb_burst, "fire": _fire_burst}
NEEDS_HESSIAN = ("fire", "lbfgs-jacobi", "lbfgs-hessian")


# --------------------------------------------------------------------------
# Damped Newton

@dataclass(frozen=True)
class NewtonOptions:
    """The tuning of :func:`minimize` (the module docstring tells what each knob does);
    ``dataclasses.replace(options, knob=value)`` varies one."""

    max_iterations: int = 500          # Newton iterations, an L-BFGS burst counting one
    block: int = 3                     # dofs per block (a particle's): weak shifts, step caps
    weak_shift: float = 1e-3           # the weak blocks' shift, relative to their lambda_max
    reuse: bool = True                 # modified Newton: keep a factor that converges fast ...
    reuse_rate: float = 0.1            # ... lowering the residual by this much a full step
    max_failures: int = 3              # failed Newton steps in a row before a burst ...
    fallback_iterations: int = 200     # ... of this many first-order evaluations
    retry_true: int = 2                # hess_psd iterations before the Hessian is tried again
    first_order_until: float | None = None   # L-BFGS first, to this residual (None: Newton only)
    first_order_iterations: int = 20000      # L-BFGS evaluations of the first and crawl phases
    first_order: str = "lbfgs"         # the first-order method, a key of FIRST_ORDER
    lbfgs_memory: int = 10             # correction pairs of L-BFGS and L-BFGS-B
    first_order_stall: int = 0         # evaluations without a tenfold drop ending L-BFGS (0: off)
    precondition_every: int = 200      # lbfgs-jacobi: evaluations between preconditioner rebuilds
    extrapolate: bool = True           # the secant step past a full Newton step ...
    max_extrapolation: float = 3.0     # ... to at most this alpha
    max_crawl: int = 20                # the crawl and stall stops once the budget is spent
    stagnation: int = 0                # full Newton steps without a tenfold drop before a burst (0: off)
    energy_floor: float | None = None  # stop below this energy (None: never)

    def __post_init__(self):
        if self.first_order not in FIRST_ORDER:
            raise ValueError(f"NewtonOptions: first_order {self.first_order!r} is not one of "
                             f"{list(FIRST_ORDER)}")
        for name in ("max_iterations", "max_failures", "fallback_iterations", "retry_true",
                     "first_order_iterations", "first_order_stall", "max_crawl",
                     "precondition_every", "stagnation"):
            if getattr(self, name) < 0:
                raise ValueError(f"NewtonOptions: {name} = {getattr(self, name)!r} is negative")
        for name in ("block", "lbfgs_memory"):
            if getattr(self, name) < 1:
                raise ValueError(f"NewtonOptions: {name} = {getattr(self, name)!r}, "
                                 f"at least 1 is needed")
        if self.first_order_until is not None and not self.first_order_until >= 0:
            raise ValueError(f"NewtonOptions: first_order_until = {self.first_order_until!r}: "
                             f"a residual (>= 0) or None")


def minimize(fun, hess, x0, residual, tol: float, options: NewtonOptions = NewtonOptions(), *,
             split=None, hess_psd=None, factor: Factor | None = None, x_scale=None,
             max_step=None, callback=None, ordering_points=None) -> MinimizeResult:
    """Minimise fun from x0 until residual(x, g) <= tol (see the module docstring).

    ``factor``: a factorisation to start from (modified Newton, e.g. the equilibrium Hessian's
    for a probe relaxation).  ``x_scale``: the length that scales the L-BFGS steps (default
    the largest |x| at a burst's start).  ``max_step``: the longest displacement of a block in
    a Newton step (None: no cap).  ``callback(result)`` after every Newton step taken.
    ``ordering_points(x)``: positions (blocks, 3) to order the Newton factorisations by
    (nested dissection, gma.pma.linalg); None: AMD.
    """
    return _Newton(fun, hess, residual, tol, options, split=split, hess_psd=hess_psd,
                   x_scale=x_scale, max_step=max_step, callback=callback,
                   ordering_points=ordering_points).run(x0, factor)


def _first_order_burst(options: NewtonOptions, hess, hess_psd):
    """options.first_order's burst with the options' settings bound: ``burst(fun, residual,
    res, tol, iterations, x_ref, stop, x_scale)``."""
    extra = {}
    if options.first_order in NEEDS_HESSIAN:
        extra["hess"] = hess_psd or hess
    if options.first_order.startswith("lbfgs") and options.first_order_stall:
        extra["stall"] = options.first_order_stall
    if options.first_order in ("lbfgs-jacobi", "lbfgs-hessian"):
        extra["precondition_every"] = options.precondition_every
        extra["precondition"] = options.first_order.split("-")[1]
    return functools.partial(FIRST_ORDER[options.first_order], memory=options.lbfgs_memory,
                             block=options.block, energy_floor=options.energy_floor, **extra)


class _Newton:
    """One minimize() call: the problem, its options and what the iterations carry over."""

    def __init__(self, fun, hess, residual, tol, options: NewtonOptions, *, split, hess_psd,
                 x_scale, max_step, callback, ordering_points=None):
        self.fun, self.hess, self.residual, self.tol, self.o = fun, hess, residual, tol, options
        self.ordering_points = ordering_points
        self.split, self.hess_psd = split, hess_psd
        self.x_scale, self.max_step, self.callback = x_scale, max_step, callback
        self.burst = _first_order_burst(options, hess, hess_psd)
        self.res: MinimizeResult | None = None
        self.keep = None          # a factorisation that may be reused
        self.mu = 0.0             # the Levenberg shift, relative to the mean |diagonal|
        self.level = 0            # 0: the Hessian was positive definite last time
        self.since_true = 0       # hess_psd factorisations since the Hessian was last tried
        self.failures = 0         # failed steps in a row
        self.short = 0            # consecutive damped steps
        self.budget = 0           # L-BFGS evaluations left
        self.after_budget = []    # residuals of the Newton steps after the L-BFGS budget ran out
        self.newton_since_burst = []   # residuals after each Newton step since the last burst

    def run(self, x0, factor) -> MinimizeResult:
        o, tol = self.o, self.tol
        t0 = time.perf_counter()
        res = self.res = _start(self.fun, self.residual, x0)
        if res.message:
            return res
        res.below_floor = o.energy_floor is not None and res.energy < o.energy_floor
        if o.first_order_until is not None and res.residual > max(o.first_order_until, tol) \
                and not res.below_floor:
            # far from the minimum (rearrangements after a load increment): cheap
            # L-BFGS iterations first, Newton for the quadratic end game
            self.first_order(o.first_order_iterations, max(o.first_order_until, tol))
        self.budget = o.first_order_iterations - res.fallback_iterations
        self.keep = factor
        while res.residual > tol and res.iterations < o.max_iterations and not res.below_floor:
            message = self.iteration()
            if message:
                res.message = message
                break
        res.factor = self.keep
        return _finish(res, tol, t0, f"not converged after {res.iterations} iterations")

    def first_order(self, iterations, stop):
        """A first-order burst from res.x, in place on res."""
        self.burst(self.fun, self.residual, self.res, self.tol, iterations, x_ref=self.res.x,
                   stop=stop, x_scale=self.x_scale)

    def iteration(self) -> str:
        """One Newton iteration: '' to go on, else why the call ends."""
        res = self.res
        res.iterations += 1
        p, fac = self.direction()
        step = self.line_search(p)
        if step is None:
            self.failed(fac)
            return ""
        self.failures = 0
        alpha, xn, En, gn, slope = step
        if self.o.extrapolate and alpha == 1.0:
            alpha, xn, En, gn = self.extrapolated(p, slope, alpha, xn, En, gn)
        self.take(xn, En, gn, alpha, fac)
        self.newton_since_burst.append(res.residual)
        # damped Newton crawling (contacts closing along the step, the jamming
        # transition): back to cheap L-BFGS iterations for two decades of residual
        self.short = self.short + 1 if alpha < 0.25 else 0
        message = self.spent_budget_stop()
        if message:
            return message
        if self.o.first_order_until is not None and res.residual > self.tol and self.budget > 0 \
                and (self.short >= 3 or self.stagnant()):
            self.short = 0
            self.newton_since_burst = []
            used = res.fallback_iterations
            self.first_order(self.budget, max(self.tol, 1e-2 * res.residual))
            self.budget -= res.fallback_iterations - used
            self.keep = None
        if self.callback is not None:
            self.callback(res)
        return ""

    def stagnant(self) -> bool:
        """Whether the last o.stagnation Newton steps since the last burst have not lowered the
        residual tenfold: Newton hopping about a contact at the edge of opening (the Hertz
        stiffness ~ overlap^1/2 has no bounded derivative there), where an L-BFGS burst gets
        past it."""
        k = self.o.stagnation
        h = self.newton_since_burst
        return bool(k) and len(h) > k and h[-1] > 0.1 * h[-1 - k]

    def direction(self):
        """(p, factor): the Newton direction, zero on the held dofs, and the factor it was
        solved with (None where no dof is solved)."""
        x = self.res.x
        if self.split is None:
            newton, weak = np.ones(len(x), dtype=bool), np.zeros(len(x), dtype=bool)
        else:
            newton, weak = self.split(x)
        solve = newton | weak
        p = np.zeros_like(x)
        if not solve.any():
            return p, None
        fac = self.factor(solve, weak)
        p[solve] = -fac.solve(self.res.grad[solve])
        return p, fac

    def factor(self, solve, weak) -> Factor:
        """The kept factor where it covers these dofs; else the Hessian's, or, where that is
        indefinite (or was, for retry_true iterations since), hess_psd's."""
        if self.keep is not None and self.o.reuse and self.keep.matches(solve):
            return self.keep
        fac = None
        if self.hess_psd is None or self.level == 0 or self.since_true >= self.o.retry_true:
            fac = self.hessian_factor(solve, weak)
        else:
            self.since_true += 1
        if fac is None:
            # indefinite Hessian: the caller's positive semi-definite
            # approximation (Gauss-Newton), shifted only if singular
            fac = self.shifted_factor(self.hess_psd(self.res.x, solve), solve, weak)
            fac.kind = "psd"
            self.res.psd_steps += 1
        self.res.max_shift = max(self.res.max_shift, fac.mu)
        return fac

    def hessian_factor(self, solve, weak) -> Factor | None:
        """The Hessian's factor: without hess_psd shifted until positive definite; with it
        unshifted, None where it is not positive definite."""
        H = self.hess(self.res.x, solve)
        self.since_true = 0
        if self.hess_psd is None:
            return self.shifted_factor(H, solve, weak)
        f = Factor(H, solve, 0.0, self.weak_shifts(H, solve, weak), need_indefinite=False,
                   order=self.order(H, solve))
        f.mu, f.kind = 0.0, "hessian"
        self.res.factorizations += 1
        if not f.positive_definite:
            self.level = max(self.level, 1)
            return None
        self.level = 0
        return f

    def shifted_factor(self, H, solve, weak) -> Factor:
        """factorize's factor of H with the weak blocks' shifts, mu from the current one."""
        extra = self.weak_shifts(H, solve, weak)
        scale = float(np.mean(np.abs(H.diagonal()))) or 1.0
        fac = factorize(H, solve, scale, shift0=self.mu, extra=extra, order=self.order(H, solve))
        self.res.factorizations += fac.tries
        return fac

    def order(self, H, solve):
        """The nested-dissection order of H (the Hessian over the solved dofs) by the ordering
        positions of their blocks, once for all of a factorisation's shifted retries (a shift
        does not change the pattern); None without ordering positions (AMD)."""
        if self.ordering_points is None:
            return None
        b = self.o.block
        points = np.asarray(self.ordering_points(self.res.x)).reshape(-1, 3)[
            np.asarray(solve).reshape(-1, b).all(axis=1)]
        return linalg.nested_dissection(H, points, block=b)

    def weak_shifts(self, H, solve, weak):
        """block_shifts of the weak dofs among the solved ones (None without weak dofs)."""
        if not weak.any():
            return None
        return block_shifts(H, weak[solve], self.o.block, self.o.weak_shift)

    def line_search(self, p):
        """(alpha, x, E, g, slope) of the step along p, the first trial capped to max_step per
        block; None where p is no descent direction (an indefinite reused factor, round-off)
        or no trial is accepted."""
        res = self.res
        slope = _dot(res.grad, p)
        if not (np.isfinite(slope) and slope < 0):
            return None
        tiny = abs(slope) <= 1e-11 * max(abs(res.energy), 1e-300)
        step, evaluations = _backtrack(self.fun, self.residual, res.x, res.energy, res.residual,
                                       p, slope, _cap(p, self.max_step, self.o.block), 1e-12,
                                       tiny=tiny)
        res.evaluations += evaluations
        res.backtracks += evaluations - (step is not None)
        return None if step is None else (*step, slope)

    def failed(self, fac):
        """No step: refactorise next time, the Gauss-Newton matrix next or a larger shift;
        after max_failures in a row, a first-order burst."""
        self.keep = None
        if self.hess_psd is not None and (self.level == 0
                                          or getattr(fac, "kind", "") == "hessian"):
            self.level, self.since_true = 1, 0
        else:
            self.mu = max(self.mu * 10.0, 1e-6)
        self.failures += 1
        if self.failures >= self.o.max_failures:
            self.first_order(self.o.fallback_iterations, self.o.first_order_until)
            self.failures = 0

    def extrapolated(self, p, slope, alpha, xn, En, gn):
        """After a full step whose end still slopes down the minimum along p lies beyond the
        Newton point (degenerate minima: contacts that should open, E ~ overlap^2.5, Newton only
        reaches 1/3): one secant step on the directional derivative, kept if lower.
        (alpha, x, E, g) of the point kept."""
        s1 = _dot(gn, p)
        if s1 < 0 and np.isfinite(s1):
            a2 = min(slope / (slope - s1), self.o.max_extrapolation)
            if a2 > 1.05:
                x2 = self.res.x + a2 * p
                E2, g2 = self.fun(x2)
                self.res.evaluations += 1
                if np.isfinite(E2) and E2 < En:
                    self.res.extrapolations += 1
                    return a2, x2, E2, g2
        return alpha, xn, En, gn

    def take(self, x, E, g, alpha, fac):
        """Move to the step's point; keep its factor while it converges fast, otherwise
        refactorise next time."""
        res, o = self.res, self.o
        r_old = res.residual
        res.x, res.energy, res.grad = x, E, g
        res.residual = self.residual(x, g)
        res.newton_iterations += 1
        if o.energy_floor is not None and E < o.energy_floor:
            res.below_floor = True
        res.history.append((res.iterations, E, res.residual, alpha,
                            getattr(fac, "mu", 0.0), getattr(fac, "kind", "")))
        if alpha >= 1.0:
            self.mu = self.mu / 10.0 if self.mu > 1e-8 else 0.0
        if fac is not None and o.reuse and alpha >= 1.0 and res.residual < o.reuse_rate * r_old:
            self.keep = fac
        else:
            self.keep = None

    def spent_budget_stop(self) -> str:
        """Once the L-BFGS budget is spent, Newton steps that crawl (max_crawl in a row with
        alpha < 1/4) or make no headway (max_crawl lowering the residual less than tenfold)
        only cost time (the jamming transition): why the call ends, or ''."""
        o, res = self.o, self.res
        if o.first_order_until is None or self.budget > 0:
            return ""
        if self.short >= o.max_crawl:
            return (f"not converged: damped Newton crawled {self.short} steps in a row "
                    f"(alpha < 1/4) after the L-BFGS budget was spent")
        self.after_budget.append(res.residual)
        if len(self.after_budget) > o.max_crawl \
                and res.residual > 0.1 * self.after_budget[-1 - o.max_crawl]:
            return (f"not converged: {o.max_crawl} Newton steps after the L-BFGS budget "
                    f"was spent lowered the residual less than tenfold")
        return ""


# --------------------------------------------------------------------------
# FIRE: an inertial minimiser

@dataclass(frozen=True)
class FireOptions:
    """The tuning of :func:`fire` (its docstring tells what each knob does);
    ``dataclasses.replace(options, knob=value)`` varies one."""

    max_iterations: int = 20000
    block: int = 3                     # dofs per block, for the step cap
    energy_floor: float | None = None  # stop below this energy (None: never)
    dt_start: float = 0.1
    n_delay: int = 5
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.1
    f_alpha: float = 0.99
    dt_min: float = 0.02
    curvature_every: int = 2000        # iterations between estimates of dt_max (0: never)

    def __post_init__(self):
        for name in ("max_iterations", "n_delay", "curvature_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"FireOptions: {name} = {getattr(self, name)!r} is negative")
        if self.block < 1:
            raise ValueError(f"FireOptions: block = {self.block!r}, at least 1 is needed")
        if not (0.0 < self.f_dec <= 1.0 <= self.f_inc and 0.0 < self.f_alpha <= 1.0):
            raise ValueError(f"FireOptions: f_dec = {self.f_dec!r}, f_alpha = {self.f_alpha!r} "
                             f"must lie in (0, 1] and f_inc = {self.f_inc!r} at or above 1")


def gershgorin_bound(H) -> float:
    """An upper bound of the largest eigenvalue of the symmetric matrix H: max_i sum_j |H_ij|."""
    H = sp.csr_matrix(H)
    if H.shape[0] == 0:
        return 0.0
    return float(np.max(np.asarray(abs(H).sum(axis=1)).ravel(), initial=0.0))


def fire(fun, x0, residual, tol: float, options: FireOptions = FireOptions(), *, hess=None,
         dt_max: float | None = None, max_step=None, callback=None) -> MinimizeResult:
    """FIRE (Bitzek, Koskinen, Gaehler, Moseler and Gumbsch, PRL 97, 170201, 2006), in the
    form of FIRE 2.0 (Guenole et al., Comput. Mater. Sci. 175, 109584, 2020): damped
    dynamics of unit masses in the force field -grad E, with the velocity mixed towards the
    force direction (weight alpha) and the time step grown (x f_inc, after n_delay steps of
    power F.v > 0, up to dt_max) while it goes downhill; where the power turns negative
    the last half step is taken back, the velocity is zeroed, dt shrinks (x f_dec, not
    below dt_min dt_max) and alpha is reset.  Semi-implicit Euler steps, each displacement
    capped to ``max_step`` per block.  The knobs (f_inc, n_delay ...) are the fields of
    :class:`FireOptions`.

    Knows no physics: the same callables and result as :func:`minimize` (``fun(x) -> (E, g)``,
    ``residual(x, g)``, converged when <= tol).  ``dt_max`` (units of sqrt(x^2/E)): the
    largest time step; default 1/sqrt(lambda) with lambda the Gershgorin bound of
    ``hess(x, all dofs)``'s largest eigenvalue (half the stability limit of the
    integrator), re-estimated every ``curvature_every`` iterations; one of the two is
    needed.  ``dt_start``: the first step as a fraction of dt_max.  ``callback(result)``
    after every step.

    ``energy_floor``: stop as soon as the energy is below it (``below_floor`` set,
    converged False, message 'energy below the floor'): for a sum of contact energies,
    whatever minimum the dynamics would go on to reach lies lower still.

    Iterations = evaluations (one per step).  FIRE's energy is not monotone (the
    kinetic energy is not counted); the result is the last state.
    """
    return _Fire(fun, residual, tol, options, hess=hess, dt_max=dt_max, max_step=max_step,
                 callback=callback).run(x0)


class _Fire:
    """One fire() call: the problem, its options and the dynamics' state."""

    def __init__(self, fun, residual, tol, options: FireOptions, *, hess, dt_max, max_step,
                 callback):
        self.fun, self.residual, self.tol, self.o = fun, residual, tol, options
        self.hess, self.max_step, self.callback = hess, max_step, callback
        self.fixed_dt = dt_max is not None
        self.dtm = dt_max         # the largest time step
        self.dt = 0.0
        self.alpha = options.alpha_start
        self.v = None             # the velocities
        self.positive = 0         # steps in a row with positive power

    def step_limit(self, x):
        """1/sqrt of the Gershgorin bound of hess(x)'s largest eigenvalue (None without
        curvature)."""
        if self.hess is None:
            raise ValueError("fire: give dt_max or hess")
        lam = gershgorin_bound(self.hess(x, np.ones(len(x), dtype=bool)))
        return 1.0 / np.sqrt(lam) if lam > 0 else None

    def run(self, x0) -> MinimizeResult:
        o, tol = self.o, self.tol
        t0 = time.perf_counter()
        res = _start(self.fun, self.residual, x0)
        if res.message:
            return res
        if not self.fixed_dt:
            self.dtm = self.step_limit(res.x)
        if o.energy_floor is not None and res.energy < o.energy_floor:
            res.below_floor = True
        if self.dtm is None:           # no curvature anywhere: nothing is in contact
            res.converged = res.residual <= tol
            res.message = "converged" if res.converged else "no curvature: nothing to relax"
            res.seconds = time.perf_counter() - t0
            return res
        self.dynamics(res, res.x, res.grad)
        return _finish(res, tol, t0, f"not converged after {res.iterations} FIRE steps")

    def dynamics(self, res: MinimizeResult, x, g):
        """FIRE steps from x (gradient g) until converged, max_iterations, a non-finite energy
        or the energy floor; the last state into res."""
        o, tol = self.o, self.tol
        self.dt = o.dt_start * self.dtm
        self.alpha = o.alpha_start
        self.v = np.zeros_like(x)
        self.positive = 0
        E, r, it = res.energy, res.residual, 0
        while r > tol and it < o.max_iterations and not res.below_floor:
            it += 1
            x = self.move(x, g)
            E, g = self.fun(x)
            res.evaluations += 1
            if not np.isfinite(E):
                res.message = f"energy is not finite after {it} FIRE steps"
                break
            r = self.residual(x, g)
            if o.energy_floor is not None and E < o.energy_floor:
                res.below_floor = True
            if not self.fixed_dt and o.curvature_every and it % o.curvature_every == 0:
                self.dtm = self.step_limit(x) or self.dtm
                self.dt = min(self.dt, self.dtm)
            if self.callback is not None:
                res.x, res.energy, res.grad, res.residual = x, E, g, r
                self.callback(res)
        res.x, res.energy, res.grad, res.residual = x, E, g, r
        res.iterations = it
        res.fallback_iterations = it

    def move(self, x, g):
        """One semi-implicit Euler step from x (gradient g), velocity and time step adapted
        first: the new x."""
        o = self.o
        F = -g
        power = _dot(F, self.v)
        if power > 0:
            self.positive += 1
            if self.positive > o.n_delay:
                self.dt = min(self.dt * o.f_inc, self.dtm)
                self.alpha *= o.f_alpha
        else:
            self.positive = 0
            self.dt = max(self.dt * o.f_dec, o.dt_min * self.dtm)
            self.alpha = o.alpha_start
            x = x - 0.5 * self.dt * self.v          # take back half of the last (uphill) step
            self.v[:] = 0.0
        self.v += self.dt * F
        fn = float(np.sqrt(_dot(F, F)))
        if fn > 0:
            vn = float(np.sqrt(_dot(self.v, self.v)))
            self.v = (1.0 - self.alpha) * self.v + (self.alpha * vn / fn) * F
        dx = self.dt * self.v
        cap = _cap(dx, self.max_step, o.block)
        if cap < 1.0:
            dx *= cap
            self.v *= cap
        return x + dx
