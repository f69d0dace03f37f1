"""The L-BFGS burst of gma.pma.minimize with its whole iteration compiled (numba).

``minimize._lbfgs_burst`` spends part of every iteration in Python and in numpy's small passes
between the energy evaluations (the step, the Armijo test, the residual, the pair update, the
neighbour list's test; what that costs at the paper size: docs/jamming.md).  This module runs
the same iteration, in the same order of floating-point operations, as one compiled loop; it
returns to Python only to rebuild a neighbour list.  Same evaluations, same
iterates, same bits (tests/test_compiled_lbfgs.py checks that against the Python burst on
walled and periodic systems through rebuilds).

The energy comes from a :class:`CompiledEnergy`, which a system offers by its
``compiled_energy()`` method (gma.pma.system.System, gma.pma.periodic.PeriodicSystem): a
compiled ``kernel(x (N, 3), args) -> (E, dE/dx (N, 3), force sum, contact count)``, its
arguments for the current neighbour list, the list's reference positions and rebuild test,
and the residual's force floor.  The minimiser knows no physics: it only calls these.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a pinned dependency
    numba = None

AVAILABLE = numba is not None

DONE = 0
REBUILD = 1


@dataclass
class CompiledEnergy:
    """What the compiled burst needs of a system (see the module docstring).

    ``kernel``: a numba-compiled kernel(x (N, 3), args) -> (E, grad (N, 3), f_sum, count).
    ``args()``: its arguments for the current neighbour list.  ``reference()``: the list's
    reference positions (N, 3), or None where no list is built yet.  ``limit2``: the squared
    displacement from them beyond which the list is rebuilt.  ``rebuild(x)``: rebuild it at x
    (N, 3), as the system's own energy call would.  ``force_floor``: the residual's force
    scale floor (gma.geometry.force_scale).  ``finish(x, f_sum, count, evaluations)``: leave
    the system as its own energy calls would have (the caches of the last evaluated point and
    the evaluation count)."""

    kernel: Callable
    args: Callable
    reference: Callable
    limit2: float
    rebuild: Callable
    force_floor: float
    finish: Callable


def _row_norm2(a, b, c):
    """a^2 + b^2 + c^2 summed as numpy's einsum("ij,ij->i") sums a row of three, (a^2 + c^2)
    + b^2, so that the residual and the step cap are the Python loop's to the bit
    (tests/test_compiled_lbfgs.py checks it against numpy)."""
    return (a * a + c * c) + b * b


def _residual(g, f_sum, count, force_floor):
    """gma.geometry.residual of the gradient g (N, 3) with the mean contact force
    f_sum / count (the force floor where there is no contact)."""
    m = -np.inf
    for p in range(g.shape[0]):
        v = _row_norm2(g[p, 0], g[p, 1], g[p, 2])
        if v > m:
            m = v
    scale = force_floor
    if count > 0:
        mean = abs(f_sum / count)
        if mean >= force_floor:
            scale = mean
    return np.sqrt(m) / scale


def _max_abs(v):
    """The largest |v_i| of a flat array (0 for an empty one)."""
    big = 0.0
    for i in range(v.shape[0]):
        a = abs(v[i])
        if a > big:
            big = a
    return big


def _cap(p, max_step, block):
    """minimize._cap: the largest alpha <= 1 keeping every block's step below max_step."""
    n = p.shape[0]
    if _max_abs(p) * np.sqrt(block) <= max_step:
        return 1.0
    m2 = -np.inf
    for b0 in range(0, n, block):
        acc = _row_norm2(p[b0], p[b0 + 1], p[b0 + 2])
        if acc > m2:
            m2 = acc
    m = np.sqrt(m2)
    return 1.0 if m <= max_step else max_step / m


def _keep(ints, floats, head, npairs, count, E, r):
    """The burst's state into its arrays (see _core)."""
    ints[0] = head
    ints[1] = npairs
    ints[2] = count
    floats[0] = E
    floats[1] = r


def _trial(xt, x, p, alpha, reference, have_reference, limit2):
    """xt = x + alpha p, and whether the neighbour list is to be rebuilt at xt: there is none
    yet, or a particle of xt is more than sqrt(limit2) from its reference position.  The step
    and gma.pma.compiled's rebuild test (moved_beyond) in one pass over the dofs, with the same
    arithmetic as the two."""
    moved = not have_reference
    for b0 in range(0, x.shape[0], 3):
        for i in range(b0, b0 + 3):
            xt[i] = x[i] + alpha * p[i]
        if not have_reference:
            continue
        q = b0 // 3
        dx = xt[b0] - reference[q, 0]
        dy = xt[b0 + 1] - reference[q, 1]
        dz = xt[b0 + 2] - reference[q, 2]
        if dx * dx + dy * dy + dz * dz > limit2:
            moved = True
    return moved


def _hand_back(x, xn, g, d, x_last, xc, xt, gc, p, last_accepted, done):
    """The burst's working arrays into the caller's: x (the iterate), g (its gradient), xn
    (the trial), d (the pending direction) and, when done, x_last (the last evaluated point:
    the iterate if its evaluation was accepted, else the trial)."""
    n = x.shape[0]
    for i in range(n):
        a = xc[i]
        b = xt[i]
        x[i] = a
        xn[i] = b
        g[i] = gc[i]
        d[i] = p[i]
    if done:
        for i in range(n):
            x_last[i] = x[i] if last_accepted else xn[i]


def _core(x, g, d, xn, x_last, S, Y, rho, rows, ints, floats, kernel, args, reference,
          have_reference, limit2, force_floor, scale, block, stop, floor, iterations, stall,
          two_loop, dot):
    """The burst from (x, g) with the state ints = [head, pairs, evaluations, mark evaluations,
    pending, evaluations of the pending line search, f_count of the last evaluation] and
    floats = [E, r, mark r, pending alpha, pending slope, f_sum of the last evaluation]; x, g,
    d (the pending direction), xn (the trial point) and x_last (the last evaluated point) in
    place.  Returns DONE or REBUILD (the neighbour list is to be rebuilt at xn before the
    pending evaluation).

    S, Y and rho have one row more than the memory: ``rows`` maps the ring's slots to rows,
    and its last entry is the spare row into which a new pair is written; kept, it takes its
    slot's row and the pair it replaces becomes the spare.  So a pair is written once, and a
    pair the curvature test rejects leaves the ring as it was.  Within the call the iterate
    and trial swap buffers instead of being copied; _hand_back puts them where the caller
    expects them on return."""
    n = x.shape[0]
    memory = S.shape[0] - 1
    n3 = n // 3
    E = floats[0]
    r = floats[1]
    head = ints[0]
    npairs = ints[1]
    count = ints[2]
    xc = x            # the iterate
    xt = xn           # the trial
    gc = g            # the iterate's gradient
    p = d             # the direction
    last_accepted = False
    while True:
        if ints[4] == 0:
            if not (count < iterations and r > stop and E >= floor):
                break
            if stall > 0 and count - ints[3] >= stall:
                if r > 0.1 * floats[2]:
                    break
                ints[3] = count
                floats[2] = r
            slope = np.nan
            if npairs > 0:
                order = np.empty(npairs, dtype=np.int64)
                for t in range(npairs):
                    order[t] = rows[(head - 1 - t) % memory]
                p = two_loop(gc, S, Y, rho, order, block)
                slope = dot(gc, p)
            if not (np.isfinite(slope) and slope < 0):
                npairs = 0
                big = _max_abs(gc)
                if big == 0.0:
                    big = 1.0
                c = 1e-3 * scale / big
                p = np.empty(n)
                for i in range(n):
                    p[i] = -gc[i] * c
                slope = dot(gc, p)
            alpha = _cap(p, 0.25 * scale, block)
            used = 0
        else:
            alpha = floats[3]
            slope = floats[4]
            used = ints[5]
            ints[4] = 0
        accepted = False
        En = 0.0
        gn = gc
        while alpha > 1e-10 and used < iterations - count:
            if _trial(xt, xc, p, alpha, reference, have_reference, limit2):
                _keep(ints, floats, head, npairs, count, E, r)
                ints[4] = 1
                ints[5] = used
                floats[3] = alpha
                floats[4] = slope
                _hand_back(x, xn, g, d, x_last, xc, xt, gc, p, last_accepted, False)
                return REBUILD
            En, gn3, f_sum, f_count = kernel(xt.reshape((n3, 3)), args)
            gn = gn3.reshape(n)
            floats[5] = f_sum
            ints[6] = f_count
            used += 1
            last_accepted = False
            if np.isfinite(En):
                if En <= E + 1e-4 * alpha * slope:
                    accepted = True
                    break
                if En - E <= 1e-13 * abs(E):
                    if _residual(gn3, f_sum, f_count, force_floor) < r:
                        accepted = True
                        break
            alpha *= 0.5
        count += used
        if not accepted:
            if npairs == 0:
                break
            npairs = 0
            continue
        spare = rows[memory]
        for i in range(n):
            S[spare, i] = xt[i] - xc[i]
            Y[spare, i] = gn[i] - gc[i]
        s = S[spare]
        y = Y[spare]
        sy = dot(s, y)
        if sy > 1e-12 * np.sqrt(dot(s, s) * dot(y, y)):
            rho[spare] = 1.0 / sy
            rows[memory] = rows[head]
            rows[head] = spare
            head = (head + 1) % memory
            npairs = min(npairs + 1, memory)
        xc, xt = xt, xc
        gc = gn
        last_accepted = True
        E = En
        r = _residual(gn.reshape((n3, 3)), floats[5], ints[6], force_floor)
    _keep(ints, floats, head, npairs, count, E, r)
    _hand_back(x, xn, g, d, x_last, xc, xt, gc, p, last_accepted, True)
    return DONE


if AVAILABLE:
    _keep = numba.njit(cache=True, nogil=True)(_keep)
    _trial = numba.njit(cache=True, nogil=True)(_trial)
    _hand_back = numba.njit(cache=True, nogil=True)(_hand_back)
    _row_norm2 = numba.njit(cache=True, nogil=True)(_row_norm2)
    _max_abs = numba.njit(cache=True, nogil=True)(_max_abs)
    _residual = numba.njit(cache=True, nogil=True)(_residual)
    _cap = numba.njit(cache=True, nogil=True)(_cap)
    _core = numba.njit(nogil=True)(_core)


def burst(energy: CompiledEnergy, res, tol, iterations, x_ref, stop=None, x_scale=None,
          memory: int = 10, block: int = 3, energy_floor=None, stall: int = 0):
    """minimize._lbfgs_burst (plain L-BFGS, no preconditioner) on a CompiledEnergy, in place on
    the MinimizeResult res: the same iterates and evaluations."""
    from gma.pma import minimize as mz
    stop = tol if stop is None else stop
    scale = float(x_scale) if x_scale else (float(np.max(np.abs(x_ref))) or 1.0)
    x = np.array(res.x, dtype=float)
    g = np.array(res.grad, dtype=float)
    n = len(x)
    S = np.zeros((memory + 1, n))
    Y = np.zeros((memory + 1, n))
    rho = np.zeros(memory + 1)
    rows = np.arange(memory + 1, dtype=np.int64)
    d = np.zeros(n)
    xn = np.zeros(n)
    x_last = np.zeros(n)
    ints = np.zeros(7, dtype=np.int64)
    floats = np.array([res.energy, res.residual, res.residual, 0.0, 0.0, 0.0])
    floor = -np.inf if energy_floor is None else float(energy_floor)
    while True:
        ref = energy.reference()
        have = ref is not None
        status = _core(x, g, d, xn, x_last, S, Y, rho, rows, ints, floats, energy.kernel,
                       energy.args(), ref if have else np.zeros((1, 3)), have,
                       float(energy.limit2), float(energy.force_floor), scale, int(block),
                       float(stop), floor, int(iterations), int(stall), mz._two_loop, mz._dot)
        if status == DONE:
            break
        energy.rebuild(xn.reshape(-1, 3).copy())
    count = int(ints[2])
    if count:
        # the last evaluated point (the last iterate or a rejected trial) in the system's caches
        energy.finish(x_last.reshape(-1, 3).copy(), float(floats[5]), int(ints[6]), count)
    res.x, res.energy, res.grad, res.residual = x, float(floats[0]), g, float(floats[1])
    res.below_floor = res.energy < floor
    res.evaluations += count
    res.fallback_iterations += count
    res.iterations += 1
