"""A packing between walls: the kernel wrapped with a neighbour list, for the minimiser.

``System(radii, law, wall_points, wall_normals, centre)`` holds what does not
change during one relaxation (radii, Hertz constants, the walls) and a
Verlet neighbour list reused across evaluations.  Its methods are the
callables ``gma.pma.minimize`` takes (flat position vectors, 3 dofs per
particle) plus ``relax``, ``tangent`` (the exact tangent from the Hessian)
and ``measure`` (energies, wall forces and stress, contact records).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gma import geometry
from gma.pma import compiled, kernel, linalg
from gma.pma.minimize import Factor, NewtonOptions, factorize, minimize

# Voigt weights: e_k are tensor components, so d2E/de_k de_l = w_k w_l C_kl V
# with C the tensor-component Voigt matrix (C44 = C2323).
# Relative Tikhonov shift of a singular network Hessian in the tangent.
TANGENT_SHIFT = 1e-10
VOIGT_WEIGHTS = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])


def to_voigt(K: np.ndarray, volume: float) -> np.ndarray:
    """(6, 6) Pa: C_kl = K_kl / (w_k w_l V) for K = d2E/de_k de_l (J)."""
    return K / np.outer(VOIGT_WEIGHTS, VOIGT_WEIGHTS) / volume


@dataclass
class Tangent:
    """Exact tangent at an equilibrium: C = (Phi_ee - Xi^T H^-1 Xi) / V, Voigt (6, 6) Pa.

    ``affine`` = Phi_ee / V (prestress terms included), ``nonaffine`` =
    Xi^T H^-1 Xi / V (subtracted), ``hessian`` = affine - nonaffine.  Rattlers
    and their contacts are excluded.  ``flags``: 'unjammed' (no load-bearing
    network: C = 0), 'hessian_not_positive_definite', 'near_singular'.
    """

    hessian: np.ndarray
    affine: np.ndarray
    nonaffine: np.ndarray
    n_network: int
    n_rattlers: int
    volume: float
    flags: list = field(default_factory=list)
    seconds: float = 0.0
    factor: object = None
    response: np.ndarray | None = None   # dy/de (N, 3, 6) m: the relaxed non-affine motion


class System:
    """Spheres between planar walls (see the module docstring).

    radii (N,) m; law kernel.Law; wall_points, wall_normals (6, 3); centre (3,)
    m, the point the affine maps are taken about.  ``skin`` (m) of the
    neighbour list, 0.4 R by default.  ``backend``: 'compiled' (gma.pma.compiled,
    the default where numba is installed) or 'numpy' (gma.pma.kernel) for the
    energy and gradient the minimiser calls; the Hessian, the tangent and the
    measurements always use gma.pma.kernel.  ``ordering`` (gma.pma.linalg.ORDERINGS) of the
    Cholesky factorisations of the Newton steps and the tangent: 'amd' (CHOLMOD's own) or
    'nested-dissection' (by the particles' positions; CHOLMOD keeps it where it fills less).
    """

    BACKENDS = ("compiled", "numpy")

    @staticmethod
    def default_backend() -> str:
        return "compiled" if compiled.AVAILABLE else "numpy"

    def __init__(self, radii, law: kernel.Law, wall_points, wall_normals, centre, skin=None,
                 backend: str | None = None, ordering: str = "amd"):
        if ordering not in linalg.ORDERINGS:
            raise ValueError(f"System: ordering {ordering!r} is not one of "
                             f"{list(linalg.ORDERINGS)}")
        self.ordering = ordering
        if backend is None:
            backend = self.default_backend()
        if backend not in self.BACKENDS:
            raise ValueError(f"System: backend {backend!r} is not one of {list(self.BACKENDS)}")
        if backend == "compiled" and not compiled.AVAILABLE:
            raise ValueError("System: backend 'compiled' needs numba; install it or pass "
                             "backend='numpy'")
        self.backend = backend
        self.radii = np.asarray(radii, dtype=float)
        self.n = len(self.radii)
        self.law = law
        self.radius = float(np.max(self.radii)) if self.n else 0.0
        self.skin = 0.4 * self.radius if skin is None else float(skin)
        self.nlist = kernel.NeighbourList(
            self.skin, compiled.moved_beyond if backend == "compiled" else None)
        self.set_walls(wall_points, wall_normals, centre)
        self.evaluations = 0

    def set_walls(self, wall_points, wall_normals, centre) -> None:
        self.wall_points = np.asarray(wall_points, dtype=float)
        self.wall_normals = np.asarray(wall_normals, dtype=float)
        self.centre = np.asarray(centre, dtype=float)
        self._cache_x = None
        self._fast_x = None
        self._wall_lists, self._wall_lists_build = None, -1

    # --- contacts, cached on the last position vector ---

    def contacts(self, x) -> kernel.Contacts:
        x = np.asarray(x, dtype=float).reshape(self.n, 3)
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache_c
        self.nlist.get(x, self.radii)
        c = kernel.find_contacts(x, self.radii, (self.nlist.i0, self.nlist.j0),
                                 self.wall_points, self.wall_normals)
        self._cache_x = x.copy()
        self._cache_c = c
        self._cache_rat = None
        return c

    def rattlers(self, x) -> np.ndarray:
        c = self.contacts(x)
        if self._cache_rat is None:
            self._cache_rat = kernel.rattlers(c)
        return self._cache_rat

    # --- the minimiser's callables (flat vectors) ---

    def fun(self, xf):
        self.evaluations += 1
        if self.backend == "numpy":
            c = self.contacts(xf)
            epp, epw = kernel.energies(c, self.law)
            return epp + epw, kernel.gradient(c, self.law).ravel()
        x = np.asarray(xf, dtype=float).reshape(self.n, 3)
        epp, epw, g, f_sum, count = compiled.energy_gradient(
            x, self.radii, *self.candidates(x), self.wall_points, self.wall_normals,
            self.law.n_pp, self.law.n_pw, self._wall_lists)
        # what residual() needs of this configuration, without a contact search
        self._fast_x = x.copy()
        self._fast_mean_force = f_sum / count if count else None
        return epp + epw, g.ravel()

    def compiled_energy(self):
        """fun in gma.pma.compiled_lbfgs's form (its L-BFGS bursts then run compiled), or None
        where this system's fun is not the compiled Hertz one (the numpy backend, a subclass
        with its own energy)."""
        if self.backend != "compiled" or type(self).fun is not System.fun:
            return None
        from gma.pma.compiled_lbfgs import CompiledEnergy
        n_pp, n_pw = float(self.law.n_pp), float(self.law.n_pw)

        def args():
            start, members = self._wall_lists
            c = np.ascontiguousarray
            return (c(self.radii, dtype=np.float64), c(self.nlist.i0, dtype=np.int64),
                    c(self.nlist.j0, dtype=np.int64), c(self.wall_points, dtype=np.float64),
                    c(self.wall_normals, dtype=np.float64), c(start, dtype=np.int64),
                    c(members, dtype=np.int64), n_pp, n_pw)

        def reference():
            ref = self.nlist.reference
            return ref if ref is not None and ref.shape == (self.n, 3) else None

        def finish(x_last, f_sum, count, evaluations):
            self._fast_x = x_last
            self._fast_mean_force = f_sum / count if count else None
            self.evaluations += evaluations

        return CompiledEnergy(compiled.walls_kernel, args, reference, (0.5 * self.skin) ** 2,
                              self.candidates, geometry.force_scale(self.law.n_pp, self.radius),
                              finish)

    def candidates(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The neighbour list's candidate pairs (i0, j0) at positions x (N, 3), rebuilt where a
        particle has moved too far, and with it the wall lists (self._wall_lists)."""
        self.nlist.get(x, self.radii)
        if self._wall_lists_build != self.nlist.builds:
            # the particles each wall can reach while the list stands (|x - reference| is
            # at most skin / 2): the wall loop runs over a few hundred, not all N
            self._wall_lists = compiled.wall_candidates(
                self.nlist.reference, self.radii, self.wall_points, self.wall_normals,
                self.skin)
            self._wall_lists_build = self.nlist.builds
        return self.nlist.i0, self.nlist.j0

    def hess(self, xf, dofs):
        c = self.contacts(xf)
        free = np.asarray(dofs).reshape(self.n, 3).all(axis=1)
        return kernel.hessian(c, self.law, free=free)

    def hess_psd(self, xf, dofs):
        """The Gauss-Newton Hessian (no prestress terms): used where the Hessian is indefinite."""
        c = self.contacts(xf)
        free = np.asarray(dofs).reshape(self.n, 3).all(axis=1)
        return kernel.hessian(c, self.law, free=free, geometric=False)

    def split(self, xf):
        c = self.contacts(xf)
        rat = self.rattlers(xf)
        engaged = np.zeros(self.n, dtype=bool)
        engaged[c.i] = engaged[c.j] = True
        engaged[c.wp] = True
        newton = engaged & ~rat
        weak = engaged & rat
        return np.repeat(newton, 3), np.repeat(weak, 3)

    def contact_force_list(self, c) -> np.ndarray:
        f, fw = kernel.contact_forces(c, self.law)
        return np.concatenate([f, fw])

    def residual(self, xf, g) -> float:
        g = np.asarray(g).reshape(-1, 3)
        if self._fast_x is not None and np.array_equal(
                np.asarray(xf).reshape(self.n, 3), self._fast_x):
            mean = self._fast_mean_force
            return geometry.residual(g, self.law.n_pp, self.radius,
                                     None if mean is None else np.array([mean]))
        c = self.contacts(xf)
        return geometry.residual(g, self.law.n_pp, self.radius, self.contact_force_list(c))

    def relax(self, x0, tol: float, options: NewtonOptions = NewtonOptions(), factor=None):
        """Minimise the energy from positions x0 (N, 3): a MinimizeResult (x flat).  The blocks
        are the spheres' three dofs (whatever options.block says), a Newton step moves a sphere
        a quarter radius at most, and the L-BFGS steps scale with the radius."""
        return minimize(self.fun, self.hess, np.asarray(x0, dtype=float).ravel(), self.residual,
                        tol, replace(options, block=3), split=self.split,
                        hess_psd=self.hess_psd, factor=factor, x_scale=self.radius,
                        max_step=0.25 * self.radius,
                        ordering_points=(lambda xf: xf) if self.ordering == "nested-dissection"
                        else None)

    # --- the exact tangent ---

    def tangent(self, x, volume: float, shear_mode: str = "tilt") -> Tangent:
        import time
        t0 = time.perf_counter()
        c = self.contacts(x)
        rat = kernel.rattlers(c)
        net = ~rat
        flags = []
        if not net.any():
            z = np.zeros((6, 6))
            return Tangent(z, z.copy(), z.copy(), 0, int(rat.sum()), volume, ["unjammed"],
                           time.perf_counter() - t0)
        ppm, pwm = kernel.network_masks(c, rat)
        sd = kernel.strain_derivatives(c, self.law, np.asarray(x).reshape(self.n, 3), self.centre,
                                       self.wall_points, self.wall_normals, shear_mode, ppm, pwm)
        H = kernel.hessian(c, self.law, free=net, pp_mask=ppm, pw_mask=pwm)
        Xi = sd.xi[net].reshape(-1, 6)
        order = linalg.elimination_order(self.ordering, H, np.asarray(x).reshape(self.n, 3)[net])
        fac = Factor(H, np.repeat(net, 3), 0.0, order=order)
        fac.mu = 0.0
        if fac.lu is None:
            # floppy modes left in the network: a tiny Tikhonov shift (their
            # strain coupling vanishes at an equilibrium, so the shift only
            # makes the solve defined)
            flags.append("singular")
            scale = float(np.mean(np.abs(H.diagonal()))) or 1.0
            fac = Factor(H, np.repeat(net, 3), TANGENT_SHIFT * scale, order=order)
            fac.mu = TANGENT_SHIFT
        if fac.negative != 0:
            flags.append("hessian_not_positive_definite")
        if fac.min_pivot_ratio < 1e-12:
            flags.append("near_singular")
        Z = fac.solve(Xi)
        response = np.zeros((self.n, 3, 6))
        response[net] = -Z.reshape(-1, 3, 6)
        Kna = Xi.T @ Z
        Kna = 0.5 * (Kna + Kna.T)
        aff = to_voigt(sd.phi_ee, volume)
        nonaff = to_voigt(Kna, volume)
        return Tangent(aff - nonaff, aff, nonaff, int(net.sum()), int(rat.sum()), volume, flags,
                       time.perf_counter() - t0, fac, response)

    # --- measurements ---

    def measure(self, x, volume: float) -> dict:
        """Energies (J), wall forces (6, 3) N, stress (3, 3) Pa and contact records of x."""
        x = np.asarray(x, dtype=float).reshape(self.n, 3)
        c = self.contacts(x)
        epp, epw = kernel.energies(c, self.law)
        f, fw = kernel.contact_forces(c, self.law)
        wf = kernel.wall_forces(c, self.law)
        pts = kernel.wall_contact_points(c, x)
        on_wall = -fw[:, None] * c.normal
        sigma = geometry.wall_stress(on_wall, pts, volume)
        _, _, k = kernel.hertz_law(self.law.n_pp, c.g)
        _, _, kw = kernel.hertz_law(self.law.n_pw, c.h)
        record = {
            "id1": np.concatenate([c.i, c.wp]).astype(np.int64),
            "id2": np.concatenate([c.j, -1 - c.ww]).astype(np.int64),
            "branch": np.concatenate([c.l, -c.dist[:, None] * c.normal]).reshape(-1, 3),
            "normal": np.concatenate([c.u, -c.normal]).reshape(-1, 3),
            "overlap": np.concatenate([c.g, c.h]),
            "kn": np.concatenate([k, kw]),
            "fn": np.concatenate([f, fw]),
            "is_wall": np.concatenate([np.zeros(c.n_pp, bool), np.ones(c.n_pw, bool)]),
        }
        g = kernel.gradient(c, self.law)
        return {
            "energy_pp": epp, "energy_pw": epw, "energy": epp + epw,
            "wall_forces": wf, "sigma": sigma, "contacts": record,
            "residual": geometry.residual(g, self.law.n_pp, self.radius,
                                          np.concatenate([f, fw])),
            "max_overlap": float(max(np.max(c.g, initial=0.0), np.max(c.h, initial=0.0))),
            "min_wall_distance": float(np.min(kernel.wall_distances(
                x, self.wall_points, self.wall_normals), initial=np.inf)),
            "n_pp": c.n_pp, "n_pw": c.n_pw,
        }


def evaluate_state(positions, radii, wall_points, wall_normals, law: kernel.Law, volume=None,
                   centre=None) -> dict:
    """Energy (pp, pw), wall forces and wall stress of a configuration (no relaxation).

    ``volume`` defaults to the volume of the parallelepiped the six walls bound.
    """
    wall_points = np.asarray(wall_points, dtype=float)
    wall_normals = np.asarray(wall_normals, dtype=float)
    if centre is None:
        centre = wall_points.mean(axis=0)
    if volume is None:
        A = np.column_stack([wall_points[2 * a + 1] - wall_points[2 * a] for a in range(3)])
        volume = geometry.volume(A)
    s = System(radii, law, wall_points, wall_normals, centre)
    return s.measure(positions, float(volume))


def state_from_contacts_npz(path, scene=None, young=None, poisson=None, wall_law="box") -> dict:
    """Recompute a contacts/step_NNNN.npz state (either engine's) with this kernel.

    The material comes from ``scene`` (a Scene or a scene path) or from
    ``young`` and ``poisson``.  Returns evaluate_state's dict plus 'file' (the
    arrays read).
    """
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    radii = data["radii"]
    if scene is not None:
        if not hasattr(scene, "material"):
            from gma import scene as scene_mod
            scene = scene_mod.load(scene)
        law = kernel.Law.from_scene(scene)
    else:
        if young is None or poisson is None:
            raise ValueError("state_from_contacts_npz: pass scene= or young= and poisson=")
        law = kernel.Law.from_material(young, poisson, float(np.max(radii)), wall_law)
    out = evaluate_state(data["positions"], radii, data["wall_points"], data["wall_normals"], law,
                         volume=float(data["volume"]))
    out["file"] = data
    return out
