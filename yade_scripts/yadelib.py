"""What the YADE scripts share: the scene's YADE model, relaxation, measurements, probes.

Two layers:

* pure numpy (importable anywhere, tested in the venv): which effects a scene
  asks for and whether YADE here simulates them (``check_supported``), the
  Box-wall layout of a box ``(A, c)`` (``wall_layout``), the box-to-box affine
  map (``box_map``), and everything recorded from one configuration
  (``measure``: energies split particle-particle / particle-wall, wall stress,
  contact statistics, residual, the contacts npz arrays);
* ``Sim``: the YADE scene (imports YADE when built).  It holds N spheres with
  body ids 0..N-1 and six Box walls with ids N..N+5 in the order of
  ``gma.conventions.WALL_NAMES`` (x-, x+, y-, y+, z-, z+).

The YADE model (YADE 2023.02a; see ../shared/YADE_NOTES.md, re-checked by
tests/test_yade_*.py):

* FrictMat(young=E, poisson=nu, frictionAngle=0) for spheres and walls;
  Ip2_FrictMat_FrictMat_MindlinPhys + Law2_ScGeom_MindlinPhys_Mindlin:
  F = kno pen^1.5 with kno = n_H for sphere-sphere and for sphere-Box (Box
  walls give R* = R/2), shear force exactly 0 (frictionAngle 0);
* Box walls (Ig2_Box_Sphere_ScGeom, Bo1_Box_Aabb) of thickness
  WALL_THICKNESS_RADII R, fixed, ``isDamped=False``; a wall is placed by its
  inner face (point p, inward normal n from gma.geometry.walls): centre at
  p - (t/2) n, rotated by the quaternion taking the axis normal to n (tilted
  faces for shear probes);
* NewtonIntegrator(gravity 0, damping = scene.yade.damping),
  GlobalStiffnessTimeStepper(safety = scene.yade.timestep_safety), no energy
  tracking, no other engine.

Measurements are taken after a *measure step*: one O.step() with the
NewtonIntegrator dead, so that positions, overlaps, forces and energies all
belong to the same configuration (a normal step moves the particles after the
forces are computed).  It also makes ``law.normElastEnergy()`` safe after a
load (it segfaults before the law has run in the current scene).
"""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from gma import compaction, geometry, hertz
from gma.conventions import (CONTAINER_EFFECTS, N_WALLS, WALL_NAMES, effects_of, probe_signs,
                              wall_particle_id)

# Box wall thickness in radii: >= 2 R so that no centre crosses a wall's mid-plane
# (a thin Box reverses its force once a centre is inside it).
WALL_THICKNESS_RADII = 2.0
# Sphere-sphere overlap over R above which the run stops: beyond R a centre is
# inside the other sphere and the contact geometry (and the Hertz law's energy,
# which both engines evaluate as 0.4 n_H pen^2.5 at any overlap) means nothing.
# The die compaction of the paper does reach large overlaps: relative density
# 0.58 / (1 - 0.41) = 0.98 at its end, overlaps of 0.1-0.3 R.  A sphere-wall
# overlap is limited by the wall test instead (centre behind the face: the
# particle left the box; the Box is 2 R thick, so its force stays right).
MAX_OVERLAP_RATIO = 1.0
# During a relaxation the walls are fixed, so elastic + kinetic energy can only
# decrease (damping); more than this factor over its start value is an
# integration blow-up.
ENERGY_GROWTH_LIMIT = 2.0

# Relaxation checks: the full measurement runs every FULL_CHECK_EVERY chunks of check_every
# steps (divergence checks, progress) and whenever the cheap gate (Sim._gate_open) is open;
# below GATE_ENERGY_PER_PARTICLE n_H R^2.5 per particle (overlaps of order 1e-3 R) the gate
# is always open because the residual's force floor may rule there.
FULL_CHECK_EVERY = 10
GATE_ENERGY_PER_PARTICLE = 1e-7

# The engines a scene gets (class names in O.engines order) and their functors.
ENGINES = ("ForceResetter", "InsertionSortCollider", "InteractionLoop",
           "GlobalStiffnessTimeStepper", "NewtonIntegrator")
FUNCTORS = ("Bo1_Sphere_Aabb", "Bo1_Box_Aabb", "Ig2_Sphere_Sphere_ScGeom", "Ig2_Box_Sphere_ScGeom",
            "Ip2_FrictMat_FrictMat_MindlinPhys", "Law2_ScGeom_MindlinPhys_Mindlin")


class UnsupportedEffect(ValueError):
    """The scene asks for something this YADE model does not simulate."""


class Divergence(compaction.Divergence):
    """The dynamic relaxation blew up; the message names the step and the cause."""


# --------------------------------------------------------------------------
# pure numpy: scene checks, geometry, measurements
# --------------------------------------------------------------------------

def check_supported(scene) -> None:
    """Raise UnsupportedEffect naming the key if the scene asks for an effect not simulated here.

    gma.scene rejects most of these at load; this is the engine's own check,
    so a schema that grows (friction, gravity, another law) cannot run here
    silently without the effect.
    """
    problems = []
    if scene.contact.law != "hertz":
        problems.append(f"contact.law = {scene.contact.law!r} (only 'hertz')")
    if scene.contact.friction != 0:
        problems.append(f"contact.friction = {scene.contact.friction!r} (only 0: frictionless Hertz)")
    if scene.contact.wall_law != "box":
        problems.append(f"contact.wall_law = {scene.contact.wall_law!r} (only 'box')")
    if scene.loading.container not in CONTAINER_EFFECTS:
        problems.append(f"loading.container = {scene.loading.container!r} (one of "
                        f"{sorted(CONTAINER_EFFECTS)})")
    elif scene.loading.container == "periodic" and scene.probes.shear_mode != "tilt":
        problems.append(f"probes.shear_mode = {scene.probes.shear_mode!r} in a periodic cell (only "
                        f"'tilt': there are no walls to slide along; the cell's shear is a tilt)")
    if scene.walls.kind != "rigid":
        problems.append(f"walls.kind = {scene.walls.kind!r} (only 'rigid')")
    if scene.walls.friction != 0:
        problems.append(f"walls.friction = {scene.walls.friction!r} (only 0: frictionless walls)")
    g = tuple(scene.body_forces.gravity)
    if any(v != 0 for v in g):
        problems.append(f"body_forces.gravity = {list(g)!r} (only [0, 0, 0]: weightless)")
    if problems:
        raise UnsupportedEffect("the YADE model simulates frictionless Hertz spheres in a rigid "
                                "frictionless Box-walled die or a periodic Cell, without gravity; "
                                "unsupported: " + "; ".join(problems))


def effects(scene) -> list[str]:
    """Effects simulated for a (supported) scene."""
    check_supported(scene)
    return list(effects_of(scene))


def is_periodic(scene) -> bool:
    return scene.loading.container == "periodic"


def wall_thickness(radius: float) -> float:
    return WALL_THICKNESS_RADII * radius


def wall_layout(A, c, thickness: float) -> list[dict]:
    """Box-wall bodies for the box (A, c): per wall its centre, half-extents, rotation.

    Wall k has axis a = k // 2 and, unrotated, the inward normal +e_a (k even)
    or -e_a (k odd).  It is rotated by the smallest rotation taking that normal
    to the face's inward normal n (rotation ``axis``, ``angle``), and placed
    with its inner face on the face: centre = p - (t/2) n.  The half-extent is
    t/2 along the normal and half the face's edge plus t along the others, so
    that the walls overlap at the edges of the die.
    """
    A = np.asarray(A, dtype=float)
    points, normals = geometry.walls(A, c)
    out = []
    for k in range(N_WALLS):
        a = k // 2
        e = np.zeros(3)
        e[a] = 1.0 if k % 2 == 0 else -1.0
        n = normals[k]
        cross = np.cross(e, n)
        s = float(np.linalg.norm(cross))
        angle = math.atan2(s, float(e @ n))
        axis = cross / s if s > 0 else np.array([1.0, 0.0, 0.0])
        half = np.empty(3)
        for b in range(3):
            half[b] = thickness / 2 if b == a else 0.5 * float(np.linalg.norm(A[:, b])) + thickness
        out.append({"centre": points[k] - 0.5 * thickness * n, "half_extents": half,
                    "axis": axis, "angle": angle, "point": points[k], "normal": n})
    return out


def box_map(A0, c0, A1, c1, positions) -> np.ndarray:
    """Positions mapped affinely from box (A0, c0) to box (A1, c1): c1 + A1 A0^-1 (x - c0)."""
    F = np.asarray(A1, dtype=float) @ np.linalg.inv(np.asarray(A0, dtype=float))
    return np.asarray(c1, dtype=float) + (np.asarray(positions, dtype=float) - c0) @ F.T


def wall_distances(positions, A, c) -> np.ndarray:
    """(N, 6) signed distances (m) of the centres to the six wall planes, positive inside."""
    points, normals = geometry.walls(A, c)
    x = np.asarray(positions, dtype=float)
    return np.einsum("nk,wk->nw", x, normals) - np.einsum("wk,wk->w", points, normals)


def measure(positions, radius, A, c, raw, net_forces, n_h) -> tuple[dict, dict]:
    """Everything recorded about one configuration, from YADE's raw contact data.

    positions (N, 3) m; radius m; (A, c) the box; net_forces (N, 3) N on the
    spheres; raw: per real interaction with positive overlap, in YADE's own
    order and sign: ``id1``, ``id2`` (body ids; walls are N..N+5 and are
    ``id1`` of a wall contact, as YADE's Box-Sphere functor orders them),
    ``pen`` (m), ``kno`` (N/m^1.5), ``normal`` (Nc, 3) (YADE's, id1 -> id2).

    Returns (quantities, arrays): the scalar quantities of a steps.csv row
    (energy_pp, energy_pw, energy, sigma (3, 3), residual, contact statistics,
    n_real) and the contacts npz arrays of gma.record.CONTACT_KEYS (record
    convention: a wall is id -1 - wall_id and always id2, normals from id1 to
    id2) plus positions, radii, wall_points, wall_normals, volume, kno.
    """
    x = np.asarray(positions, dtype=float)
    n = len(x)
    id1 = np.asarray(raw["id1"], dtype=np.int64)
    id2 = np.asarray(raw["id2"], dtype=np.int64)
    pen = np.asarray(raw["pen"], dtype=float)
    kno = np.asarray(raw["kno"], dtype=float)
    normal = np.asarray(raw["normal"], dtype=float).reshape(-1, 3)
    w1 = id1 >= n
    w2 = id2 >= n
    if np.any(w1 & w2):
        raise ValueError("a wall-wall interaction: the walls must not interact")
    is_wall = w1 | w2
    # record convention: the sphere is id1, the wall id2 = -1 - wall_id, normal towards the wall
    sphere = np.where(w1, id2, id1)
    other = np.where(w1, -1 - (id1 - n), np.where(w2, -1 - (id2 - n), id2))
    rec_normal = np.where(w1[:, None], -normal, normal)
    branch = np.empty_like(rec_normal)
    pp = ~is_wall
    branch[pp] = x[other[pp]] - x[sphere[pp]]
    branch[is_wall] = rec_normal[is_wall] * (radius - pen[is_wall])[:, None]
    g = np.maximum(pen, 0.0)
    fn = kno * g * np.sqrt(g)
    kn = 1.5 * kno * np.sqrt(g)
    e = 0.4 * kno * g * g * np.sqrt(g)
    energy_pp = float(e[pp].sum())
    energy_pw = float(e[is_wall].sum())
    vol = geometry.volume(A)
    wall_points = x[sphere[is_wall]] + branch[is_wall]
    sigma = geometry.wall_stress(fn[is_wall, None] * rec_normal[is_wall], wall_points, vol)
    stats = geometry.contact_statistics(sphere, other, n)
    res = geometry.residual(net_forces, n_h, radius, fn)
    points, normals = geometry.walls(A, c)
    quantities = {"energy_pp": energy_pp, "energy_pw": energy_pw, "energy": energy_pp + energy_pw,
                  "sigma": sigma, "residual": res, "volume": vol, **stats}
    arrays = {"id1": sphere, "id2": other, "branch": branch, "normal": rec_normal,
              "overlap": pen, "kn": kn, "fn": fn, "is_wall": is_wall, "kno": kno,
              "positions": x, "radii": np.full(n, float(radius)), "wall_points": points,
              "wall_normals": normals, "volume": vol}
    return quantities, arrays


def measure_periodic(positions, radius, A, c, raw, net_forces, n_h) -> tuple[dict, dict]:
    """measure() for a periodic Cell (A its matrix hSize, c the centre the record keeps): every
    contact is sphere-sphere, between id1 and the image of id2 shifted by A cellDist (``raw``
    has YADE's ``cell_dist`` (Nc, 3) besides measure()'s keys); the branch is that pair vector
    and the stress the contact virial (gma.geometry.virial_stress), as gma.pma's periodic cell
    records them."""
    x = np.asarray(positions, dtype=float)
    n = len(x)
    id1 = np.asarray(raw["id1"], dtype=np.int64)
    id2 = np.asarray(raw["id2"], dtype=np.int64)
    if np.any(id1 >= n) or np.any(id2 >= n):
        raise ValueError("a body other than the spheres interacts in the periodic Cell")
    pen = np.asarray(raw["pen"], dtype=float)
    kno = np.asarray(raw["kno"], dtype=float)
    normal = np.asarray(raw["normal"], dtype=float).reshape(-1, 3)
    shift = np.asarray(raw["cell_dist"], dtype=float).reshape(-1, 3) @ np.asarray(A, dtype=float).T
    branch = x[id2] + shift - x[id1]
    g = np.maximum(pen, 0.0)
    fn = kno * g * np.sqrt(g)
    kn = 1.5 * kno * np.sqrt(g)
    energy = float((0.4 * kno * g * g * np.sqrt(g)).sum())
    vol = geometry.volume(A)
    sigma = geometry.virial_stress(fn, np.linalg.norm(branch, axis=1), normal, vol)
    stats = geometry.contact_statistics(id1, id2, n)
    points, normals = geometry.walls(A, c)
    quantities = {"energy_pp": energy, "energy_pw": 0.0, "energy": energy, "sigma": sigma,
                  "residual": geometry.residual(net_forces, n_h, radius, fn), "volume": vol,
                  **stats}
    arrays = {"id1": id1, "id2": id2, "branch": branch, "normal": normal, "overlap": pen,
              "kn": kn, "fn": fn, "is_wall": np.zeros(len(id1), dtype=bool), "kno": kno,
              "positions": x, "radii": np.full(n, float(radius)), "wall_points": points,
              "wall_normals": normals, "cell": np.asarray(A, dtype=float), "volume": vol}
    return quantities, arrays


def check_configuration(positions, forces, radius, A, c, max_overlap_pp, kinetic, elastic,
                        energy_start, energy_floor, where: str, walls: bool = True) -> None:
    """Raise Divergence naming ``where`` and the cause if the relaxation blew up (``walls``:
    a centre behind a wall is one; in a periodic Cell a centre crossing a face is not)."""
    x = np.asarray(positions, dtype=float)
    f = np.asarray(forces, dtype=float)
    if not (np.isfinite(x).all() and np.isfinite(f).all() and math.isfinite(kinetic)
            and math.isfinite(elastic)):
        bad = int(np.flatnonzero(~(np.isfinite(x).all(axis=1) & np.isfinite(f).all(axis=1)))[0]) \
            if not (np.isfinite(x).all() and np.isfinite(f).all()) else -1
        raise Divergence(f"{where}: NaN/inf in the state (first bad particle {bad}, kinetic energy "
                         f"{kinetic}, elastic energy {elastic})")
    d = wall_distances(x, A, c) if walls else np.ones((1, 1))
    i, w = np.unravel_index(int(np.argmin(d)), d.shape)
    if d[i, w] < 0:
        raise Divergence(f"{where}: particle {i} left the box through wall {WALL_NAMES[w]} "
                         f"(centre {-d[i, w] / radius:.3g} R beyond it)")
    if max_overlap_pp > MAX_OVERLAP_RATIO:
        raise Divergence(f"{where}: a sphere-sphere overlap of {max_overlap_pp:.3g} R, beyond the "
                         f"Hertz law's range ({MAX_OVERLAP_RATIO} R)")
    if kinetic + elastic > ENERGY_GROWTH_LIMIT * energy_start + energy_floor:
        raise Divergence(f"{where}: kinetic energy blow-up (kinetic {kinetic:.3e} J + elastic "
                         f"{elastic:.3e} J > {ENERGY_GROWTH_LIMIT} x {energy_start:.3e} J at the start "
                         f"of the relaxation; time step too large?)")


def step_row(step: int, eps33: float, A, q: dict, extra: dict) -> dict:
    """A steps.csv row (record.STEP_COLUMNS + extras) from measure()'s quantities."""
    sig = q["sigma"]
    vol = q["volume"]
    row = {"step": step, "eps33": eps33, "lx": float(np.linalg.norm(A[:, 0])),
           "ly": float(np.linalg.norm(A[:, 1])), "lz": float(np.linalg.norm(A[:, 2])),
           "volume": vol, "energy_pp": q["energy_pp"], "energy_pw": q["energy_pw"],
           "energy": q["energy"], "W": q["energy"] / vol, "sigma11": float(sig[0, 0]),
           "sigma22": float(sig[1, 1]), "sigma33": float(sig[2, 2]),
           "n_contacts": q["n_contacts"], "n_wall_contacts": q["n_wall_contacts"],
           "coordination": q["coordination"], "n_rattlers": q["n_rattlers"],
           "residual": q["residual"]}
    row.update(extra)
    return row


def box_tag(A, c) -> str:
    return json.dumps({"A": np.asarray(A, dtype=float).tolist(), "c": np.asarray(c, dtype=float).tolist()})


def box_from_tag(text: str) -> tuple[np.ndarray, np.ndarray]:
    d = json.loads(text)
    return np.array(d["A"], dtype=float), np.array(d["c"], dtype=float)


# --------------------------------------------------------------------------
# the YADE scene
# --------------------------------------------------------------------------

class State:
    """One measured configuration: positions, forces, quantities, npz arrays."""

    def __init__(self, positions, forces, quantities, arrays, A, c):
        self.positions = positions
        self.forces = forces
        self.q = quantities
        self.arrays = arrays
        self.A = A
        self.c = c

    @property
    def energy(self) -> float:
        return self.q["energy"]

    @property
    def residual(self) -> float:
        return self.q["residual"]


class Sim:
    """The YADE scene of a gma scene: build, place walls, relax, measure, save, load."""

    walls = True
    functors = FUNCTORS

    def __init__(self, scene):
        check_supported(scene)
        self.scene = scene
        self.n = scene.particles.count
        self.radius = scene.particles.radius
        self.n_h = hertz.hertz_constant(scene.material.young, scene.material.poisson, self.radius)
        self.thickness = wall_thickness(self.radius)
        # energy of every particle overlapping by 1e-3 R: the floor of the blow-up test
        self.energy_floor = self.n * float(hertz.energy(self.n_h, 1e-3 * self.radius))
        import yade.wrapper as yw
        from yade import utils
        from yade.minieigenHP import Matrix3, Quaternion, Vector3
        self.yw = yw
        self.Matrix3 = Matrix3
        self.utils = utils
        self.Vector3 = Vector3
        self.Quaternion = Quaternion
        self.O = yw.Omega()
        self.A = None
        self.c = None

    # --- construction ---

    def build(self, positions, A, c) -> None:
        yw, O, utils = self.yw, self.O, self.utils
        sc = self.scene
        O.reset()
        mat = O.materials.append(yw.FrictMat(young=sc.material.young, poisson=sc.material.poisson,
                                             frictionAngle=0.0, density=sc.material.density,
                                             label="grains"))
        x = np.asarray(positions, dtype=float)
        if x.shape != (self.n, 3):
            raise ValueError(f"packing has {x.shape} positions, the scene wants ({self.n}, 3)")
        self._before_bodies(A)
        ids = O.bodies.append([utils.sphere(tuple(p), self.radius, material=mat) for p in x])
        assert ids == list(range(self.n))
        self._add_container(A, c, mat)
        pw = utils.PWaveTimeStep()
        safety = sc.yade.timestep_safety
        bound = [getattr(yw, name)() for name in self.functors if name.startswith("Bo1_")]
        geom = [getattr(yw, name)() for name in self.functors if name.startswith("Ig2_")]
        O.engines = [
            yw.ForceResetter(),
            yw.InsertionSortCollider(bound),
            yw.InteractionLoop(geom, [yw.Ip2_FrictMat_FrictMat_MindlinPhys()],
                               [yw.Law2_ScGeom_MindlinPhys_Mindlin()]),
            yw.GlobalStiffnessTimeStepper(timestepSafetyCoefficient=safety, timeStepUpdateInterval=10,
                                          maxDt=2 * pw, defaultDt=safety * pw),
            yw.NewtonIntegrator(damping=sc.yade.damping, gravity=(0, 0, 0)),
        ]
        O.dt = safety * pw
        O.trackEnergy = False
        self.bind()
        self.set_box(A, c)

    def _before_bodies(self, A) -> None:
        pass

    def _add_container(self, A, c, mat) -> None:
        """The six Box walls (ids N..N+5), fixed and undamped; set_box places them."""
        for w in wall_layout(A, c, self.thickness):
            b = self.utils.box(tuple(w["centre"]), tuple(w["half_extents"]), fixed=True,
                               material=mat)
            b.state.isDamped = False
            self.O.bodies.append(b)

    def bind(self) -> None:
        """(Re-)fetch the engines after a build or a load (old references die with the scene)."""
        O, yw = self.O, self.yw
        names = [type(e).__name__ for e in O.engines]
        if tuple(names) != ENGINES:
            raise RuntimeError(f"unexpected engines {names}; expected {list(ENGINES)}")
        self.collider = O.engines[1]
        self.loop = O.engines[2]
        self.law = self.loop.lawDispatcher.functors[0]
        self.stepper = O.engines[3]
        self.newton = O.engines[4]
        self.newton.dead = False
        # the scene's solver settings win over those saved in a checkpoint (resume, studies)
        self.newton.damping = self.scene.yade.damping
        self.stepper.timestepSafetyCoefficient = self.scene.yade.timestep_safety
        if "gma_box" in O.tags.keys():
            self.A, self.c = box_from_tag(O.tags["gma_box"])

    def engines_used(self) -> list[str]:
        return [type(e).__name__ for e in self.O.engines]

    def functors_used(self) -> list[str]:
        e = self.O.engines
        out = [type(f).__name__ for f in e[1].boundDispatcher.functors]
        out += [type(f).__name__ for f in e[2].geomDispatcher.functors]
        out += [type(f).__name__ for f in e[2].physDispatcher.functors]
        out += [type(f).__name__ for f in e[2].lawDispatcher.functors]
        return out

    # --- kinematics ---

    def place_walls(self, A, c) -> None:
        """Put the six walls on the faces of box (A, c) (positions and orientations)."""
        O, V3, Q = self.O, self.Vector3, self.Quaternion
        for k, w in enumerate(wall_layout(A, c, self.thickness)):
            b = O.bodies[self.n + k]
            b.state.pos = V3(*w["centre"])
            b.state.ori = Q(V3(*w["axis"]), float(w["angle"]))
            b.state.vel = V3(0, 0, 0)
            b.state.angVel = V3(0, 0, 0)
            b.shape.extents = V3(*w["half_extents"])
        self.A = np.array(A, dtype=float)
        self.c = np.array(c, dtype=float)
        O.tags["gma_box"] = box_tag(self.A, self.c)
        self.collider.doSort = True

    def set_box(self, A, c) -> None:
        """The container to box (A, c): here the six walls (place_walls)."""
        self.place_walls(A, c)

    def positions(self) -> np.ndarray:
        b = self.O.bodies
        return np.array([tuple(b[i].state.pos) for i in range(self.n)])

    def forces(self) -> np.ndarray:
        f = self.O.forces.f
        return np.array([tuple(f(i)) for i in range(self.n)])

    def set_positions(self, x) -> None:
        b, V3 = self.O.bodies, self.Vector3
        for i, p in enumerate(np.asarray(x, dtype=float)):
            b[i].state.pos = V3(*p)
        self.collider.doSort = True

    def zero_velocities(self) -> None:
        b, z = self.O.bodies, self.Vector3(0, 0, 0)
        for i in range(self.n):
            b[i].state.vel = z
            b[i].state.angVel = z

    # --- measurement ---

    def measure_step(self) -> None:
        """One step with the integrator dead: forces and overlaps of the current positions.

        Measured (paper10, step 13's checkpoint): right after O.load, O.forces sums the
        measure steps in a row (sphere and wall forces 2x after load() and one state(), 3x
        after one more, and the next normal step integrates 4x); after any O.run they are
        exact again (net forces equal gma.pma's to 3e-9).  So only the first residual of a
        relaxation that follows a load is inflated (it then runs, as it would anyway);
        energies, overlaps and contact forces come from the interactions, not O.forces.
        """
        self.newton.dead = True
        try:
            self.O.step()
        finally:
            self.newton.dead = False

    def raw_contacts(self) -> dict:
        """Every real interaction with positive overlap; in a periodic Cell also its image
        shift ``cell_dist``."""
        id1, id2, pen, kno, nrm, shift = [], [], [], [], [], []
        periodic = not self.walls
        for i in self.O.interactions:
            if not i.isReal:
                continue
            g = i.geom
            p = g.penetrationDepth
            if not p > 0:
                continue
            id1.append(i.id1)
            id2.append(i.id2)
            pen.append(p)
            kno.append(i.phys.kno)
            nrm.append(tuple(g.normal))
            if periodic:
                shift.append(tuple(i.cellDist))
        raw = {"id1": np.array(id1, dtype=np.int64), "id2": np.array(id2, dtype=np.int64),
               "pen": np.array(pen, dtype=float), "kno": np.array(kno, dtype=float),
               "normal": np.array(nrm, dtype=float).reshape(-1, 3)}
        if periodic:
            raw["cell_dist"] = np.array(shift, dtype=float).reshape(-1, 3)
        return raw

    def state(self, step: bool = True) -> State:
        """Measure the current configuration (after a measure step unless step=False)."""
        if step:
            self.measure_step()
        x = self.positions()
        f = self.forces()
        q, arrays = measure(x, self.radius, self.A, self.c, self.raw_contacts(), f, self.n_h)
        return State(x, f, q, arrays, self.A, self.c)

    def law_energy(self) -> float:
        """law.normElastEnergy() (call only after a step in the current scene)."""
        return float(self.law.normElastEnergy())

    def kinetic(self) -> float:
        return float(self.utils.kineticEnergy())

    # --- relaxation ---

    def relax(self, where: str, progress=None, every: float = 30.0,
              tolerance: float | None = None, max_steps: int | None = None) -> tuple[State, dict]:
        """Relax with fixed walls until residual < tolerance or the energy is below the unjammed
        floor (gma.geometry.classify_state), checked every check_every steps.

        ``tolerance`` and ``max_steps`` default to the scene's yade.tolerance and max_steps.

        Velocities are zeroed first (quasi-static: each increment starts at
        rest).  Returns (state, info) with info = converged, iterations (DEM
        steps, measure steps included), seconds.  Raises Divergence.
        ``progress(message)`` is called every ``every`` seconds of a long one.
        """
        y = self.scene.yade
        tol = y.tolerance if tolerance is None else tolerance
        cap = y.max_steps if not max_steps else int(max_steps)
        t0 = time.time()
        it0 = self.O.iter
        self.zero_velocities()
        st = self.state()
        e_start = st.energy
        self._check(st, e_start, f"{where}, before relaxing")
        steps = 0
        t_print = t0
        floor = geometry.unjammed_energy_floor(self.n, self.n_h, self.radius)
        gate_energy = GATE_ENERGY_PER_PARTICLE * self.n * self.n_h * self.radius ** 2.5
        chunks = 0
        while st.residual >= tol and st.energy >= floor and steps < cap:
            n = min(y.check_every, cap - steps)
            self.O.run(n, True)
            steps += n
            chunks += 1
            if steps < cap and chunks % FULL_CHECK_EVERY and not self._gate_open(tol, gate_energy):
                continue
            st = self.state()
            self._check(st, e_start, f"{where}, after {steps} relaxation steps")
            if progress is not None and time.time() - t_print > every:
                t_print = time.time()
                progress(f"  {where}: relaxing, {steps} steps, {t_print - t0:.0f} s, residual "
                         f"{st.residual:.1e} (tolerance {tol:g}), E = {st.energy:.3e} J")
        state = geometry.classify_state(st.energy, self.n, self.n_h, self.radius, st.residual, tol)
        info = {"converged": state != geometry.STATE_NOT_CONVERGED, "state": state, "tolerance": tol,
                "iterations": self.O.iter - it0, "seconds": time.time() - t0}
        return st, info

    def _gate_open(self, tol: float, gate_energy: float) -> bool:
        """Cheap necessary condition for convergence, so the full measurement (0.24 s at the
        paper size, against 1.4 ms for unbalancedForce) runs only when it can succeed.

        unbalancedForce is a mean net force over a mean contact force, never above our
        max-based residual while the mean contact force exceeds the residual's force floor;
        below the gate energy (typical overlaps under 1e-3 R) the floor may rule, so the gate
        stays open there.
        """
        if self.law_energy() < gate_energy:
            return True
        return float(self.utils.unbalancedForce()) < tol

    def _check(self, st: State, e_start: float, where: str) -> None:
        check_configuration(st.positions, st.forces, self.radius, self.A, self.c,
                            float(self.utils.maxOverlapRatio()) if st.q["n_contacts"] else 0.0,
                            self.kinetic(), st.energy, e_start, self.energy_floor, where,
                            walls=self.walls)
        if not math.isfinite(st.residual):
            raise Divergence(f"{where}: the equilibrium residual is {st.residual}")

    # --- checkpoints ---

    def save(self, path) -> None:
        """O.save to a temporary file in the same folder, then rename (atomic)."""
        path = os.fspath(path)
        head, tail = os.path.split(path)
        tmp = os.path.join(head, f".tmp{os.getpid()}_{tail}")
        self.O.tags["gma_box"] = box_tag(self.A, self.c)
        self.O.save(tmp)
        os.replace(tmp, path)

    def load(self, path) -> None:
        """O.load a checkpoint, re-bind the engines and run a measure step (YADE needs one)."""
        self.O.load(os.fspath(path))
        self.bind()
        if self.A is None:
            raise RuntimeError(f"{path}: checkpoint without the gma_box tag")
        self.measure_step()


class PeriodicSim(Sim):
    """The YADE scene of a gma scene in a periodic Cell (``loading.container = "periodic"``):
    N spheres, no walls, O.periodic with the Cell's hSize the box's edge matrix A.

    Positions stay in the record's frame (the box centred at c): periodic space is the same
    wherever the lattice of images is anchored, and an affine map x' = c' + F (x - c) with
    F = A' A^-1 maps every image x + A n to x' + A' n, so imposing a box is setting hSize (and,
    with yade.affine_premap, mapping the particles as in the die).  hSize is set between
    relaxations, with the Cell's velocity gradient zero throughout: the frictionless Hertz law
    keeps no tangential history that a jump of the cell would leave stale, and each
    relaxation starts at rest.  The stress is the contact virial (measure_periodic)."""

    walls = False
    functors = ("Bo1_Sphere_Aabb", "Ig2_Sphere_Sphere_ScGeom", "Ip2_FrictMat_FrictMat_MindlinPhys",
                "Law2_ScGeom_MindlinPhys_Mindlin")

    def _before_bodies(self, A) -> None:
        self.O.periodic = True
        self._set_cell(A)

    def _add_container(self, A, c, mat) -> None:
        pass

    def _set_cell(self, A) -> None:
        self.O.cell.hSize = self.Matrix3(*np.asarray(A, dtype=float).ravel())

    def set_box(self, A, c) -> None:
        """The Cell to box (A, c): hSize = A, its velocity gradient zero."""
        check_cell_size(A, self.radius)
        self._set_cell(A)
        self.O.cell.velGrad = self.Matrix3(*np.zeros(9))
        self.A = np.array(A, dtype=float)
        self.c = np.array(c, dtype=float)
        self.O.tags["gma_box"] = box_tag(self.A, self.c)
        self.collider.doSort = True

    def place_walls(self, A, c) -> None:
        raise TypeError("a periodic Cell has no walls: use set_box")

    def state(self, step: bool = True) -> State:
        if step:
            self.measure_step()
        x = self.positions()
        f = self.forces()
        q, arrays = measure_periodic(x, self.radius, self.A, self.c, self.raw_contacts(), f,
                                     self.n_h)
        return State(x, f, q, arrays, self.A, self.c)


# YADE's periodic collider refuses a body whose bound (2 R enlarged by its Verlet distance,
# 3 R by default) spans half the cell: measured, a cell of 6.08 R runs and one of 5.77 R is
# refused.  Past 4 R a sphere would also touch its own image.
MIN_CELL_WIDTH_RADII = 6.5


def check_cell_size(A, radius: float) -> None:
    """ValueError unless every width of the cell A is more than MIN_CELL_WIDTH_RADII radii."""
    A = np.asarray(A, dtype=float)
    vol = abs(float(np.linalg.det(A)))
    widths = [vol / float(np.linalg.norm(np.cross(A[:, (a + 1) % 3], A[:, (a + 2) % 3])))
              for a in range(3)]
    if min(widths) <= MIN_CELL_WIDTH_RADII * radius:
        raise ValueError(f"the periodic cell is {min(widths) / radius:.2f} radii wide (widths "
                         f"{', '.join(f'{w:.4g}' for w in widths)} m); YADE needs more than {MIN_CELL_WIDTH_RADII} "
                         f"radii: use more particles (particles.count) or a smaller strain")


def make_sim(scene) -> Sim:
    """The YADE scene for the scene's container: Sim (the walled die) or PeriodicSim."""
    return PeriodicSim(scene) if is_periodic(scene) else Sim(scene)


# --------------------------------------------------------------------------
# probes
# --------------------------------------------------------------------------

def run_probes(sim: Sim, checkpoint, step: int, perturbations, magnitude: float, scheme: str,
               shear_mode: str, where: str, on_row=None, progress=print, signs=None,
               reload_at_end: bool = True) -> list[dict]:
    """Probe the state saved in ``checkpoint``: each perturbation, each sign, relaxed.

    perturbations: [(name, unit tensor components (6,))]; each is applied as
    the affine strain increment de = h * sign * unit (compression positive)
    to the box (gma.geometry.deform, ``shear_mode``) and, with
    scene.yade.affine_premap, to the particles, then relaxed.  The state is
    reloaded from the checkpoint before each probe and at the end.  Returns
    the probes.csv rows; ``on_row(row)`` is called as each one completes.
    ``signs``: only these signs (default: those of the scheme; probe.py --sign
    runs one side as an independent task, gma.parallel).  ``reload_at_end=False``: the
    caller reloads the checkpoint itself (compact.py, which starts every step from the
    reloaded checkpoint of the one before).
    """
    from gma.conventions import STRAIN_COLUMNS, strain_tensor

    rows = []
    signs = tuple(signs) if signs else probe_signs(scheme)
    total = len(perturbations) * len(signs)
    done = 0
    t_start = time.time()
    for name, unit in perturbations:
        for sign in signs:
            t0 = time.time()
            sim.load(checkpoint)
            A0, c0 = sim.A, sim.c
            x0 = sim.positions()
            de_c = [magnitude * sign * float(u) for u in unit]
            A1, c1, x1 = geometry.deform(A0, c0, x0, strain_tensor(de_c), shear_mode)
            if sim.scene.yade.affine_premap:
                sim.set_positions(x1)
            sim.set_box(A1, c1)
            st, info = sim.relax(f"{where}, probe {name} sign {sign:+d}")
            row = {"step": step, "probe": name, "sign": sign,
                   **{col: v for col, v in zip(STRAIN_COLUMNS, de_c)},
                   "energy": st.energy, "residual": st.residual, "iterations": info["iterations"],
                   "seconds": time.time() - t0,
                   "flag": "" if info["state"] == geometry.STATE_JAMMED else info["state"],
                   "energy_pp": st.q["energy_pp"], "energy_pw": st.q["energy_pw"],
                   "volume": st.q["volume"], "magnitude": magnitude}
            rows.append(row)
            if on_row is not None:
                on_row(row)
            done += 1
            if progress:
                el = time.time() - t_start
                progress(f"  {where}: probe {name:>5} {sign:+d} ({done}/{total}): "
                         f"{info['iterations']} steps, {row['seconds']:.1f} s, residual "
                         f"{st.residual:.1e}{'' if info['converged'] else ' NOT CONVERGED'}; "
                         f"point done in ~{el / done * (total - done):.0f} s")
    if reload_at_end:
        sim.load(checkpoint)
    return rows
