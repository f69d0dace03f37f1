"""Energy minimisation: damped Newton on a sparse Hessian, L-BFGS phases.

Knows no physics: it takes callables.

``minimize(fun, hess, x0, residual, tol, ...)``

* ``fun(x) -> (E, g)``: energy and gradient (flat arrays).
* ``hess(x, dofs) -> scipy.sparse`` (nd, nd): the Hessian restricted to the
  boolean dof mask ``dofs`` with the other dofs held fixed.
* ``residual(x, g) -> float``: the convergence measure; converged when <= tol.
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
                 need_indefinite: bool = True):
        self.dofs = np.array(dofs, dtype=bool, copy=True)
        self.shift = shift
        A = H if shift == 0 else H + shift * sp.eye(H.shape[0], format="csc")
        if extra is not None and np.any(extra):
            A = A + sp.diags(extra, format="csc")
        self.fact = linalg.factor_symmetric(A, need_indefinite=need_indefinite)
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
              extra=None) -> Factor:
    """Factor of H + diag(extra) + mu scale I, the smallest mu in {shift0, 1e-8, 1e-7 ...}
    that makes it positive definite (the last one tried if none does)."""
    mu = shift0
    for tries in range(1, max_tries + 1):
        f = Factor(H, dofs, mu * scale, extra, need_indefinite=tries == max_tries)
        f.tries = tries
        if f.positive_definite:
            f.mu = mu
            return f
        mu = 1e-8 if mu == 0 else mu * 10.0
    f.mu = mu
    if f.lu is None:
        f = Factor(H, dofs, mu * scale + 1.0 * scale, extra)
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


def minimize(fun, hess, x0, residual, tol: float, max_iterations: int = 500, split=None,
             block: int = 3, max_step=None, weak_shift: float = 1e-3, factor: Factor | None = None, reuse: bool = True,
             reuse_rate: float = 0.1, max_failures: int = 3, fallback_iterations: int = 200,
             hess_psd=None, retry_true: int = 2, first_order_until=None,
             first_order_iterations: int = 20000, x_scale=None, extrapolate: bool = True, max_extrapolation: float = 3.0,
             max_crawl: int = 20, first_order: str = "lbfgs", lbfgs_memory: int = 10,
             callback=None, energy_floor=None, first_order_stall: int = 0) -> MinimizeResult:
    """Minimise fun from x0 until residual(x, g) <= tol (see the module docstring)."""
    if first_order not in FIRST_ORDER:
        raise ValueError(f"minimize: first_order {first_order!r} is not one of {list(FIRST_ORDER)}")
    extra = {}
    if first_order in NEEDS_HESSIAN:
        extra["hess"] = hess_psd or hess
    if first_order == "lbfgs" and first_order_stall:
        extra["stall"] = first_order_stall
    burst = functools.partial(FIRST_ORDER[first_order], memory=lbfgs_memory, block=block,
                              energy_floor=energy_floor, **extra)
    t0 = time.perf_counter()
    x = np.array(x0, dtype=float, copy=True)
    E, g = fun(x)
    res = MinimizeResult(x=x, energy=E, grad=g, residual=residual(x, g), converged=False,
                         evaluations=1)
    if not np.isfinite(E):
        res.message = "energy is not finite at the start"
        return res
    res.below_floor = energy_floor is not None and E < energy_floor
    if first_order_until is not None and res.residual > max(first_order_until, tol) \
            and not res.below_floor:
        # far from the minimum (rearrangements after a load increment): cheap
        # L-BFGS iterations first, Newton for the quadratic end game
        burst(fun, residual, res, tol, first_order_iterations, x_ref=x,
                  stop=max(first_order_until, tol), x_scale=x_scale)
        x, E, g = res.x, res.energy, res.grad
    budget = first_order_iterations - res.fallback_iterations  # L-BFGS evaluations left
    failures = 0
    mu = 0.0
    keep = factor            # a factorisation that may be reused
    level = 0                # 0: the Hessian was positive definite last time
    short = 0                # consecutive damped steps
    after_budget = []        # residuals of the Newton steps after the L-BFGS budget ran out
    since_true = 0
    while res.residual > tol and res.iterations < max_iterations and not res.below_floor:
        res.iterations += 1
        if split is None:
            newton, weak = np.ones(len(x), dtype=bool), np.zeros(len(x), dtype=bool)
        else:
            newton, weak = split(x)
        solve = newton | weak
        p = np.zeros_like(x)
        if solve.any():
            if keep is not None and reuse and keep.matches(solve):
                fac = keep
            else:
                fac = None
                try_true = hess_psd is None or level == 0 or since_true >= retry_true
                if try_true:
                    H = hess(x, solve)
                    extra = block_shifts(H, weak[solve], block, weak_shift) if weak.any() else None
                    since_true = 0
                    if hess_psd is None:
                        scale = float(np.mean(np.abs(H.diagonal()))) or 1.0
                        fac = factorize(H, solve, scale, shift0=mu, extra=extra)
                        res.factorizations += fac.tries
                    else:
                        f = Factor(H, solve, 0.0, extra, need_indefinite=False)
                        f.mu, f.kind = 0.0, "hessian"
                        res.factorizations += 1
                        if f.positive_definite:
                            fac = f
                            level = 0
                        else:
                            level = max(level, 1)
                else:
                    since_true += 1
                if fac is None:
                    # indefinite Hessian: the caller's positive semi-definite
                    # approximation (Gauss-Newton), shifted only if singular
                    H = hess_psd(x, solve)
                    extra = block_shifts(H, weak[solve], block, weak_shift) if weak.any() else None
                    scale = float(np.mean(np.abs(H.diagonal()))) or 1.0
                    fac = factorize(H, solve, scale, shift0=mu, extra=extra)
                    fac.kind = "psd"
                    res.factorizations += fac.tries
                    res.psd_steps += 1
                res.max_shift = max(res.max_shift, fac.mu)
            p[solve] = -fac.solve(g[solve])
        else:
            fac = None
        slope = _dot(g, p)
        accepted = False
        # no descent direction (an indefinite reused factor, round-off): a failure
        if np.isfinite(slope) and slope < 0:
            alpha = _cap(p, max_step, block)
            tiny = abs(slope) <= 1e-11 * max(abs(E), 1e-300)
            while alpha > 1e-12:
                xn = x + alpha * p
                En, gn = fun(xn)
                res.evaluations += 1
                if np.isfinite(En):
                    if En <= E + 1e-4 * alpha * slope:
                        accepted = True
                        break
                    if tiny or En - E <= 1e-13 * abs(E):
                        rn = residual(xn, gn)
                        if rn < res.residual:
                            accepted = True
                            break
                alpha *= 0.5
                res.backtracks += 1
        if not accepted:
            # refactor; the Gauss-Newton matrix next, or a larger shift
            keep = None
            if hess_psd is not None and (level == 0 or getattr(fac, "kind", "") == "hessian"):
                level, since_true = 1, 0
            else:
                mu = max(mu * 10.0, 1e-6)
            failures += 1
            if failures >= max_failures:
                burst(fun, residual, res, tol, fallback_iterations, x_ref=x,
                          stop=first_order_until, x_scale=x_scale)
                x, E, g = res.x, res.energy, res.grad
                failures = 0
            continue
        failures = 0
        r_old = res.residual
        if extrapolate and alpha == 1.0:
            # The minimum along p lies beyond the Newton point (degenerate minima:
            # contacts that should open, E ~ overlap^2.5, Newton only reaches 1/3):
            # one secant step on the directional derivative, kept if lower.
            s1 = _dot(gn, p)
            if s1 < 0 and np.isfinite(s1):
                a2 = min(slope / (slope - s1), max_extrapolation)
                if a2 > 1.05:
                    x2 = x + a2 * p
                    E2, g2 = fun(x2)
                    res.evaluations += 1
                    if np.isfinite(E2) and E2 < En:
                        xn, En, gn, alpha = x2, E2, g2, a2
                        res.extrapolations += 1
        x, E, g = xn, En, gn
        res.x, res.energy, res.grad = x, E, g
        res.residual = residual(x, g)
        res.newton_iterations += 1
        if energy_floor is not None and E < energy_floor:
            res.below_floor = True
        res.history.append((res.iterations, E, res.residual, alpha,
                            getattr(fac, "mu", 0.0), getattr(fac, "kind", "")))
        if alpha >= 1.0:
            mu = mu / 10.0 if mu > 1e-8 else 0.0
        # keep the factor while it converges fast; otherwise refactor next time
        if fac is not None and reuse and alpha >= 1.0 and res.residual < reuse_rate * r_old:
            keep = fac
        else:
            keep = None
        # damped Newton crawling (contacts closing along the step, the jamming
        # transition): back to cheap L-BFGS iterations for two decades of residual
        short = short + 1 if alpha < 0.25 else 0
        if first_order_until is not None and budget <= 0 and short >= max_crawl:
            # the L-BFGS budget is spent and Newton makes no headway (the jamming
            # transition): more iterations here only cost time
            res.message = (f"not converged: damped Newton crawled {short} steps in a row "
                           f"(alpha < 1/4) after the L-BFGS budget was spent")
            break
        if first_order_until is not None and budget <= 0:
            after_budget.append(res.residual)
            if (len(after_budget) > max_crawl
                    and res.residual > 0.1 * after_budget[-1 - max_crawl]):
                # full steps now and then, but no progress either
                res.message = (f"not converged: {max_crawl} Newton steps after the L-BFGS budget "
                               f"was spent lowered the residual less than tenfold")
                break
        if first_order_until is not None and short >= 3 and res.residual > tol and budget > 0:
            short = 0
            used = res.fallback_iterations
            burst(fun, residual, res, tol, budget, x_ref=x,
                      stop=max(tol, 1e-2 * res.residual), x_scale=x_scale)
            budget -= res.fallback_iterations - used
            x, E, g = res.x, res.energy, res.grad
            keep = None
        if callback is not None:
            callback(res)
    res.converged = bool(res.residual <= tol)
    res.factor = keep if keep is not None else None
    if not res.message:
        res.message = ("converged" if res.converged else "energy below the floor"
                       if res.below_floor else f"not converged after {res.iterations} iterations")
    res.seconds = time.perf_counter() - t0
    return res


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
                 stall: int = 0):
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
    """
    stop = tol if stop is None else stop
    scale = float(x_scale) if x_scale else (float(np.max(np.abs(x_ref))) or 1.0)
    x, E, g = res.x.copy(), res.energy, res.grad.copy()
    r = res.residual
    n = len(x)
    S = np.zeros((memory, n))        # ring buffers of the correction pairs
    Y = np.zeros((memory, n))
    rho = np.zeros(memory)
    pairs = 0                        # pairs stored (<= memory); the newest at (head - 1) % memory
    head = 0
    count = 0
    floor = -np.inf if energy_floor is None else energy_floor
    mark_count, mark_r = 0, r       # the stall test's reference point
    while count < iterations and r > stop and E >= floor:
        if stall and count - mark_count >= stall:
            if r > 0.1 * mark_r:
                break
            mark_count, mark_r = count, r
        slope = np.nan
        if pairs:
            order = (head - 1 - np.arange(pairs)) % memory    # newest first
            d = _two_loop(g, S, Y, rho, order, block)
            slope = _dot(g, d)
        if not (np.isfinite(slope) and slope < 0):
            # no curvature pairs yet, or no descent from them: steepest descent, 1e-3 x_scale
            pairs = 0
            d = -g * (1e-3 * scale / (float(np.max(np.abs(g))) or 1.0))
            slope = _dot(g, d)
        alpha = _cap(d, 0.25 * scale, block)
        accepted = False
        while alpha > 1e-10 and count < iterations:
            xn = x + alpha * d
            En, gn = fun(xn)
            count += 1
            if np.isfinite(En):
                if En <= E + 1e-4 * alpha * slope:
                    accepted = True
                    break
                if En - E <= 1e-13 * abs(E):
                    rn = residual(xn, gn)
                    if rn < r:
                        accepted = True
                        break
            alpha *= 0.5
        if not accepted:
            if not pairs:
                break
            pairs = 0          # a stale curvature model: restart from steepest descent
            continue
        s_new = xn - x
        y_new = gn - g
        sy = _dot(s_new, y_new)
        if sy > 1e-12 * float(np.sqrt(_dot(s_new, s_new) * _dot(y_new, y_new))):
            S[head] = s_new
            Y[head] = y_new
            rho[head] = 1.0 / sy
            head = (head + 1) % memory
            pairs = min(pairs + 1, memory)
        x, E, g = xn, En, gn
        r = residual(x, g)
    res.x, res.energy, res.grad, res.residual = x, E, g, r
    res.below_floor = E < floor
    res.evaluations += count
    res.fallback_iterations += count
    res.iterations += 1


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


def _two_loop_fused(g, S, Y, rho, order, block):
    """_two_loop_py in explicit loops (no temporaries: 0.24 ms against 0.34 ms at 22,000 dofs
    and 10 pairs, compiled)."""
    n = g.shape[0]
    m = order.shape[0]
    q = g.copy()
    a = np.empty(m)
    for t in range(m):
        k = order[t]
        acc = 0.0
        for i in range(n):
            acc += S[k, i] * q[i]
        at = rho[k] * acc
        a[t] = at
        for i in range(n):
            q[i] -= at * Y[k, i]
    k0 = order[0]
    sy = 0.0
    yy = 0.0
    for i in range(n):
        sy += S[k0, i] * Y[k0, i]
        yy += Y[k0, i] * Y[k0, i]
    gamma = sy / yy
    for i in range(n):
        q[i] *= gamma
    for t in range(m - 1, -1, -1):
        k = order[t]
        acc = 0.0
        for i in range(n):
            acc += Y[k, i] * q[i]
        c = a[t] - rho[k] * acc
        for i in range(n):
            q[i] += c * S[k, i]
    for b0 in range(0, n, block):
        loaded = False
        for i in range(b0, b0 + block):
            if g[i] != 0.0:
                loaded = True
        for i in range(b0, b0 + block):
            q[i] = -q[i] if loaded else 0.0
    return q


def _dot_loop(a, b):
    """a . b of two flat float arrays, in one loop (compiled below)."""
    acc = 0.0
    for i in range(a.shape[0]):
        acc += a[i] * b[i]
    return acc


def _dot_einsum(a, b) -> float:
    """a . b without BLAS (numpy's own einsum loop)."""
    return float(np.einsum("i,i->", a, b))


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
    # fastmath: the reductions vectorise (without it the fused loops are slower than np.dot)
    _two_loop = _numba.njit(cache=True, nogil=True, fastmath=True)(_two_loop_fused)
    _dot = _numba.njit(cache=True, nogil=True, fastmath=True)(_dot_loop)
except ImportError:  # pragma: no cover
    _two_loop = _two_loop_py
    _dot = _dot_einsum


def _fire_burst(fun, residual, res: MinimizeResult, tol, iterations, x_ref, stop=None,
                x_scale=None, memory: int = 10, block: int = 3, energy_floor=None, hess=None):
    """A burst of :func:`fire` from res.x (in place on res), time step from ``hess``."""
    stop = tol if stop is None else stop
    scale = float(x_scale) if x_scale else (float(np.max(np.abs(x_ref))) or 1.0)
    # the budget counts evaluations, and fire's first one is of the start
    r = fire(fun, res.x, residual, stop, max_iterations=max(iterations - 1, 0), hess=hess, block=block,
             max_step=0.25 * scale, energy_floor=energy_floor)
    res.x, res.energy, res.grad, res.residual = r.x, r.energy, r.grad, r.residual
    res.below_floor = r.below_floor
    res.evaluations += r.evaluations
    res.fallback_iterations += r.evaluations
    res.iterations += 1


# The first-order methods minimize(first_order=...) takes; those in NEEDS_HESSIAN get the
# positive semi-definite Hessian (hess_psd, else hess) as ``hess``.
FIRST_ORDER = {"lbfgs": _lbfgs_burst, "scipy-lbfgsb": _scipy_lbfgsb_burst, "fire": _fire_burst}
NEEDS_HESSIAN = ("fire",)


# --------------------------------------------------------------------------
# FIRE: an inertial minimiser

def gershgorin_bound(H) -> float:
    """An upper bound of the largest eigenvalue of the symmetric matrix H: max_i sum_j |H_ij|."""
    H = sp.csr_matrix(H)
    if H.shape[0] == 0:
        return 0.0
    return float(np.max(np.asarray(abs(H).sum(axis=1)).ravel(), initial=0.0))


def fire(fun, x0, residual, tol: float, max_iterations: int = 20000, hess=None,
         dt_max: float | None = None, block: int = 3, max_step=None, energy_floor=None,
         dt_start: float = 0.1, n_delay: int = 5, f_inc: float = 1.1, f_dec: float = 0.5,
         alpha_start: float = 0.1, f_alpha: float = 0.99, dt_min: float = 0.02,
         curvature_every: int = 2000, callback=None) -> MinimizeResult:
    """FIRE (Bitzek, Koskinen, Gaehler, Moseler and Gumbsch, PRL 97, 170201, 2006), in the
    form of FIRE 2.0 (Guenole et al., Comput. Mater. Sci. 175, 109584, 2020): damped
    dynamics of unit masses in the force field -grad E, with the velocity mixed towards the
    force direction (weight alpha) and the time step grown (x f_inc, after n_delay steps of
    power F.v > 0, up to dt_max) while it goes downhill; where the power turns negative
    the last half step is taken back, the velocity is zeroed, dt shrinks (x f_dec, not
    below dt_min dt_max) and alpha is reset.  Semi-implicit Euler steps, each displacement
    capped to ``max_step`` per block.

    Knows no physics: the same callables and result as :func:`minimize` (``fun(x) -> (E, g)``,
    ``residual(x, g)``, converged when <= tol).  ``dt_max`` (units of sqrt(x^2/E)): the
    largest time step; default 1/sqrt(lambda) with lambda the Gershgorin bound of
    ``hess(x, all dofs)``'s largest eigenvalue (half the stability limit of the
    integrator), re-estimated every ``curvature_every`` iterations; one of the two is
    needed.  ``dt_start``: the first step as a fraction of dt_max.

    ``energy_floor``: stop as soon as the energy is below it (``below_floor`` set,
    converged False, message 'energy below the floor'): for a sum of contact energies,
    whatever minimum the dynamics would go on to reach lies lower still.

    Iterations = evaluations (one per step).  FIRE's energy is not monotone (the
    kinetic energy is not counted); the result is the last state.
    """
    t0 = time.perf_counter()
    x = np.array(x0, dtype=float, copy=True)
    E, g = fun(x)
    res = MinimizeResult(x=x, energy=E, grad=g, residual=residual(x, g), converged=False,
                         evaluations=1)
    res.below_floor = False
    if not np.isfinite(E):
        res.message = "energy is not finite at the start"
        return res
    all_dofs = np.ones(len(x), dtype=bool)

    def step_limit(x):
        if hess is None:
            raise ValueError("fire: give dt_max or hess")
        lam = gershgorin_bound(hess(x, all_dofs))
        return 1.0 / np.sqrt(lam) if lam > 0 else None

    fixed_dt = dt_max is not None
    dtm = dt_max if fixed_dt else step_limit(x)
    if energy_floor is not None and E < energy_floor:
        res.below_floor = True
    if dtm is None:           # no curvature anywhere: nothing is in contact
        res.converged = res.residual <= tol
        res.message = "converged" if res.converged else "no curvature: nothing to relax"
        res.seconds = time.perf_counter() - t0
        return res
    dt = dt_start * dtm
    alpha = alpha_start
    v = np.zeros_like(x)
    positive = 0
    it = 0
    r = res.residual
    while r > tol and it < max_iterations and not res.below_floor:
        it += 1
        F = -g
        power = _dot(F, v)
        if power > 0:
            positive += 1
            if positive > n_delay:
                dt = min(dt * f_inc, dtm)
                alpha *= f_alpha
        else:
            positive = 0
            dt = max(dt * f_dec, dt_min * dtm)
            alpha = alpha_start
            x = x - 0.5 * dt * v          # take back half of the last (uphill) step
            v[:] = 0.0
        v += dt * F
        fn = float(np.sqrt(_dot(F, F)))
        if fn > 0:
            vn = float(np.sqrt(_dot(v, v)))
            v = (1.0 - alpha) * v + (alpha * vn / fn) * F
        dx = dt * v
        cap = _cap(dx, max_step, block)
        if cap < 1.0:
            dx *= cap
            v *= cap
        x = x + dx
        E, g = fun(x)
        res.evaluations += 1
        if not np.isfinite(E):
            res.message = f"energy is not finite after {it} FIRE steps"
            break
        r = residual(x, g)
        if energy_floor is not None and E < energy_floor:
            res.below_floor = True
        if not fixed_dt and curvature_every and it % curvature_every == 0:
            dtm = step_limit(x) or dtm
            dt = min(dt, dtm)
        if callback is not None:
            res.x, res.energy, res.grad, res.residual = x, E, g, r
            callback(res)
    res.x, res.energy, res.grad, res.residual = x, E, g, r
    res.iterations = it
    res.fallback_iterations = it
    res.converged = bool(r <= tol)
    if not res.message:
        res.message = ("converged" if res.converged else "energy below the floor"
                       if res.below_floor else f"not converged after {it} FIRE steps")
    res.seconds = time.perf_counter() - t0
    return res
