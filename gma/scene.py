"""Scenes: the TOML file that defines a run, validated once at load.

``load(path) -> Scene`` reads a TOML file with the standard library's
``tomllib``, checks every key against ``SCHEMA`` and returns a frozen
dataclass tree.  Any problem raises ``SceneError`` whose message names the
key, the bad value and what is allowed; an unknown key names the closest
known one.  This module imports with the standard library alone, so YADE's
own Python can use it.

``SCHEMA`` is the single source of the scene reference: the README's table
is generated from it (``python -m gma scene-doc``).
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from gma.conventions import PROBE_SCHEMES, PROBE_SETS
from gma.hertz import WALL_LAWS


def _normal(v):
    return list(v) if isinstance(v, tuple) else v


class SceneError(ValueError):
    """A scene file is malformed; the message names the key and what is allowed."""


@dataclass(frozen=True)
class Field:
    """One scene setting: its type, default (``REQUIRED`` if none), check and meaning."""

    kind: type | tuple[type, ...]
    default: Any
    doc: str
    check: Callable[[Any], str | None] | None = None
    unit: str = ""


REQUIRED = object()


# --- checks: each returns None when the value is fine, else what is allowed ---

def _between(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
    def check(v):
        ok_lo = v > lo if lo_open else v >= lo
        ok_hi = v < hi if hi_open else v <= hi
        if ok_lo and ok_hi and math.isfinite(v):
            return None
        return f"a number in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    return check


def _positive(v):
    return None if (math.isfinite(v) and v > 0) else "a finite number > 0"


def _non_negative(v):
    return None if (math.isfinite(v) and v >= 0) else "a finite number >= 0"


def _positive_int(v):
    return None if v >= 1 else "an integer >= 1"


def _non_negative_int(v):
    return None if v >= 0 else "an integer >= 0"


def _one_of(options):
    def check(v):
        return None if v in options else "one of " + ", ".join(repr(o) for o in options)
    return check


def _zero(what):
    def check(v):
        return None if v == 0 else f"0 ({what})"
    return check


def _zero_vector(v):
    if len(v) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v):
        if all(c == 0 for c in v):
            return None
    return "[0, 0, 0] (the packing is weightless: the engines simulate no gravity)"


def _strictly_increasing_strains(v):
    if len(v) == 0:
        return "a non-empty list of eps33 values"
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not (0 <= x < 1):
            return "a list of eps33 values each in [0, 1)"
    if any(b <= a for a, b in zip(v, v[1:])):
        return "a strictly increasing list of eps33 values in [0, 1)"
    return None


#: engine -> the scene section holding that engine's own solver settings
ENGINE_SECTIONS = {"yade": "yade", "pma": "pma"}


def _digest(settings: dict) -> str:
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


SCHEMA: dict[str, dict[str, Field]] = {
    "scene": {
        "name": Field(str, REQUIRED, "Scene name; the run directory is runs/<name>/."),
        "description": Field(str, "", "Free text shown in reports."),
    },
    "particles": {
        "count": Field(int, REQUIRED, "Number of spheres.", _positive_int),
        "radius": Field(float, REQUIRED, "Sphere radius (all spheres identical).", _positive, "m"),
        "rel_density": Field(float, REQUIRED,
                             "Initial relative density (solid fraction) of the packing in the box; "
                             "the box volume is count * 4/3 pi R^3 / rel_density.",
                             _between(0.0, 0.74, lo_open=True, hi_open=True)),
        "aspect": Field(float, 1.0, "Box height over base side, lz0 / lx0 (square base).",
                        _between(0.1, 10.0)),
        "seed": Field(int, 1, "Seed of the random initial packing.", _non_negative),
        "gap": Field(float, 1e-3,
                     "Minimum gap between spheres and to walls in the initial packing, as a fraction "
                     "of the radius (the packing is built with radii inflated by this much).",
                     _between(0.0, 0.1)),
    },
    "material": {
        "young": Field(float, REQUIRED, "Young's modulus E of the spheres.", _positive, "Pa"),
        "poisson": Field(float, REQUIRED, "Poisson's ratio nu.",
                         _between(-1.0, 0.5, lo_open=True, hi_open=True)),
        "density": Field(float, 2500.0,
                         "Mass density, used only by YADE's dynamics (inertia of the relaxation); "
                         "quasi-static results do not depend on it.", _positive, "kg/m^3"),
    },
    "contact": {
        "law": Field(str, "hertz", "Normal contact law: only 'hertz' (F = n_H gamma^1.5).",
                     _one_of(("hertz",))),
        "friction": Field(float, 0.0, "Interparticle friction coefficient; the Hertz law here is "
                          "frictionless, so only 0 is supported.", _zero("frictionless Hertz law")),
        "wall_law": Field(str, "box",
                          "Sphere-wall law. 'box': YADE Box walls of the spheres' own material, "
                          "F = n_H (R - d)^1.5 with d the centre-to-plane distance (the same n_H as "
                          "sphere-sphere).", _one_of(WALL_LAWS)),
    },
    "body_forces": {
        "gravity": Field(list, [0.0, 0.0, 0.0], "Gravity vector; the study is weightless.",
                         _zero_vector, "m/s^2"),
    },
    "walls": {
        "kind": Field(str, "rigid", "Walls are rigid planes.", _one_of(("rigid",))),
        "friction": Field(float, 0.0, "Wall friction coefficient; only 0 (frictionless walls).",
                          _zero("frictionless walls")),
    },
    "loading": {
        "final_eps33": Field(float, REQUIRED, "Final nominal axial strain 1 - lz/lz0 (compression).",
                             _between(0.0, 1.0, hi_open=True)),
        "increment": Field(float, 0.005, "Compaction increment of eps33 between recorded steps.",
                           _between(0.0, 0.1, lo_open=True)),
        "probe_eps33": Field(list, REQUIRED,
                             "eps33 values of the probe points (each is rounded to the nearest "
                             "compaction step).", _strictly_increasing_strains),
        "lateral_ratio": Field(float, 0.0,
                               "Axisymmetric strain path about axis 3: r = eps11/eps33 = "
                               "eps22/eps33 (nominal strains). 0: the die (lateral walls fixed); "
                               "1: isotropic compression; -0.5: isochoric to first order. With "
                               "walls the lateral walls move; in a periodic cell the cell does.",
                               _between(-1.0, 1.0)),
        "container": Field(str, "walls",
                           "'walls': the box of six frictionless rigid walls (the paper's die); "
                           "'periodic': a deformable periodic cell of the same size, no walls "
                           "(the same particles, density and strain path; probes are cell "
                           "deformations, probes.shear_mode 'tilt'; gma.pma's minimum-image "
                           "cell and YADE's periodic Cell).",
                           _one_of(("walls", "periodic"))),
    },
    "probes": {
        "set": Field(str, "paper9",
                     "Perturbation set: " + ", ".join(repr(k) for k in PROBE_SETS)
                     + " (paper9: the paper's six singles and three normal pairs).",
                     _one_of(tuple(PROBE_SETS))),
        "magnitude": Field(float, 1e-4, "Probe strain magnitude h (tensor components).",
                           _between(0.0, 0.05, lo_open=True)),
        "scheme": Field(str, "central",
                        "'central': each perturbation at +h and -h (sigma drops out); 'one-sided': "
                        "+h only, with sigma from the walls (the paper's scheme).",
                        _one_of(PROBE_SCHEMES)),
        "shear_mode": Field(str, "tilt",
                            "How shear probes meet the walls (normal probes are the same in both). "
                            "'tilt': the walls rotate with the affine deformation (the box becomes "
                            "a parallelepiped); measures the tangent shear stiffness of the "
                            "packing. 'slide': the particles are mapped affinely, the box takes "
                            "only the normal part of the increment (a pure shear leaves the "
                            "frictionless walls where they are); the particles relax back to the "
                            "same equilibrium, so it measures zero shear stiffness up to the "
                            "relaxation noise (exactly 0 for the Hessian tangent). `python -m gma "
                            "shear-modes RUN_DIR` derives the slide record of a tilt run.",
                            _one_of(("tilt", "slide"))),
    },
    "yade": {
        "damping": Field(float, 0.5, "NewtonIntegrator numerical damping.", _between(0.0, 1.0, hi_open=True)),
        "timestep_safety": Field(float, 0.8, "GlobalStiffnessTimeStepper safety coefficient.",
                                 _between(0.0, 1.0, lo_open=True)),
        "tolerance": Field(float, 1e-5,
                           "Relaxation stops when the equilibrium residual (max net force on a "
                           "particle over gma.geometry.force_scale: the larger of the mean contact "
                           "force and n_H (1e-3 R)^1.5, so it works with few or no contacts) is "
                           "below this.",
                           _between(0.0, 1.0, lo_open=True)),
        "path_tolerance_factor": Field(float, 1.0,
                                       "Steps between probe points relax to tolerance x this "
                                       "(probe points, their probes and step 0 always to tolerance): "
                                       "a frictionless packing keeps no memory of how loosely it was "
                                       "relaxed on the way, only of the minimum it ends in.",
                                       _between(1.0, 1e6)),
        "max_steps": Field(int, 200000, "Cap on DEM steps per relaxation; a capped relaxation is "
                           "recorded as not converged.", _positive_int),
        "path_max_steps": Field(int, 0, "Cap on DEM steps of a step between probe points (0: "
                                "max_steps).  Those steps are the loading protocol, not "
                                "measurements: near jamming damped dynamics relax there slowly "
                                "and a capped step is recorded as not converged; probe points, "
                                "their probes and step 0 keep max_steps.", _non_negative_int),
        "check_every": Field(int, 200, "DEM steps between convergence and divergence checks.",
                             _positive_int),
        "threads": Field(int, 1, "OpenMP threads for YADE (-j); THREADS= overrides.", _positive_int),
        "affine_premap": Field(bool, True, "Map the particles affinely with each increment and probe "
                               "before relaxing (fewer relaxation steps, same end state).", None),
    },
    "pma": {
        "tolerance": Field(float, 1e-9,
                           "Equilibrium tolerance on the same residual as yade.tolerance "
                           "(max net force over gma.geometry.force_scale).", _between(0.0, 1.0, lo_open=True)),
        "max_iterations": Field(int, 500, "Newton iterations per minimisation.", _positive_int),
        "first_order_until": Field(float, 1e-5,
                                   "A compaction increment runs L-BFGS until the residual is below "
                                   "this, then Newton (0: Newton from the start).",
                                   _between(0.0, 1.0)),
        "first_order_iterations": Field(int, 20000,
                                        "L-BFGS evaluations per minimisation, all its first-order "
                                        "phases together; a relaxation that runs out of them and of "
                                        "max_iterations is recorded as not converged (at the jamming "
                                        "transition, where nothing converges fast, this bounds the "
                                        "cost of a step).", _positive_int),
        "first_order_stall": Field(int, 0,
                                   "L-BFGS evaluations after which a first-order phase whose "
                                   "residual has not fallen tenfold hands over to Newton (0: "
                                   "never). Off: measured faster where L-BFGS creeps towards the "
                                   "unjammed floor, slower or unconverged where an increment "
                                   "rearranges the packing (benchmarks/bench_jamming_steps.py).",
                                   _non_negative_int),
        "newton_stagnation": Field(int, 5,
                                   "Full Newton steps in a row that may leave the residual above a "
                                   "tenth of where they started before an L-BFGS burst takes over (to "
                                   "a hundredth of the residual, within first_order_iterations); 0: "
                                   "never. Newton hops about a contact at the edge of opening, where "
                                   "the Hertz stiffness has no bounded derivative: measured on the "
                                   "periodic paper path's step 0.34 (one start, so no interval), "
                                   "100 Newton steps not converged without it, 11 and converged "
                                   "with 5 (docs/jamming.md).",
                                   _non_negative_int),
        "ordering": Field(str, "nested-dissection",
                          "Elimination order of the Cholesky factorisations (Newton steps, "
                          "tangents), in either container: 'nested-dissection' (geometric, on the "
                          "particles' positions, wrapped into the cell where periodic; gma.pma."
                          "linalg.nested_dissection; CHOLMOD keeps it where it fills less than "
                          "AMD) or 'amd' (CHOLMOD's own). Measured on paper-size Hessians (one "
                          "matrix per state, so no interval; the median of two factorisations "
                          "each, the ordering included; "
                          "benchmarks/bench_ordering.py): periodic 1.16 against 1.86 s; between "
                          "walls, on the die path's checkpoints, 0.41 against 0.37 s at eps33 = "
                          "0.075, 0.43 against 0.48 s at 0.15, 0.48 against 0.69 s at 0.30 and "
                          "0.47 against 0.72 s at 0.40.",
                          _one_of(("nested-dissection", "amd"))),
        "lbfgs_memory": Field(int, 10,
                              "Correction pairs of the L-BFGS phases (gma.pma.minimize). More "
                              "pairs cost more per iteration (four passes over 22,000 dofs per "
                              "pair at the paper size) and model the slow collective modes of a "
                              "packing near jamming better (docs/jamming.md, 'L-BFGS memory').",
                              _positive_int),
        "first_order": Field(str, "lbfgs",
                             "First-order method of those phases: 'lbfgs' (gma.pma.minimize's own "
                             "L-BFGS), 'scipy-lbfgsb' (scipy's L-BFGS-B, 3-5x dearer per "
                             "iteration at the paper scale) or 'fire' (the inertial FIRE 2.0, "
                             "gma.pma.minimize.fire; 2-4x the L-BFGS evaluations on tiny and more "
                             "at the jamming transition) or 'lbfgs-jacobi' (L-BFGS whose initial "
                             "inverse Hessian is the inverse of the Hessian's diagonal blocks: "
                             "measured 2.3x fewer evaluations on the paper's last unjammed step, "
                             "5x more on its first jammed one, one start each, "
                             "benchmarks/bench_jamming_steps.py). "
                             " Each finds a minimum; after a rearranging increment not always the "
                             "same one.",
                             _one_of(("lbfgs", "scipy-lbfgsb", "fire", "lbfgs-jacobi"))),
        "unjammed_surrogate": Field(int, 0,
                                    "L-BFGS evaluations of the harmonic surrogate (gma.pma."
                                    "surrogate) on a step that starts from an unjammed state: "
                                    "stopped at the first configuration below the unjammed "
                                    "floor, else dropped for the Hertz relaxation from the "
                                    "same start (0: off, every step relaxes the Hertz energy). "
                                    "It reaches another unjammed configuration than the Hertz "
                                    "relaxation, so the path after it is another sample "
                                    "(docs/jamming.md).", _non_negative_int),
        "probes": Field(str, "both",
                        "'hessian': exact tangent only; 'relax': nonlinear probe relaxations like "
                        "YADE; 'both'.", _one_of(("hessian", "relax", "both"))),
    },
}


def _type_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {int: "integer", float: "number", str: "string", bool: "true/false", list: "list"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _coerce(key: str, value: Any, field: Field) -> Any:
    """Type-check (ints accepted for floats) and return the value in its canonical type."""
    kind = field.kind
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(f"{key} = {value!r}: expected a number")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{key} = {value!r}: expected an integer")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise SceneError(f"{key} = {value!r}: expected true or false")
        return value
    if kind is list:
        if not isinstance(value, list):
            raise SceneError(f"{key} = {value!r}: expected a list")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise SceneError(f"{key} = {value!r}: expected a list of numbers")
        return tuple(float(v) for v in value)
    if not isinstance(value, kind):
        raise SceneError(f"{key} = {value!r}: expected a {_type_name(kind)}")
    return value


def _closest(name: str, known) -> str:
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.5)
    return f" (did you mean '{match[0]}'?)" if match else ""


# --- the frozen dataclass tree, one class per section, built from SCHEMA ---

def _section_class(section: str, fields: dict[str, Field]):
    return dataclasses.make_dataclass(
        section.title().replace("_", "") + "Section",
        [(name, Any) for name in fields],
        frozen=True,
    )


_SECTION_CLASSES = {name: _section_class(name, fields) for name, fields in SCHEMA.items()}


@dataclass(frozen=True)
class Scene:
    """A validated scene.  Sections are frozen dataclasses named as in the TOML file."""

    scene: Any
    particles: Any
    material: Any
    contact: Any
    body_forces: Any
    walls: Any
    loading: Any
    probes: Any
    yade: Any
    pma: Any
    source: str = ""

    @property
    def name(self) -> str:
        return self.scene.name

    def to_dict(self) -> dict:
        """Normalised content (every key, defaults filled in, lists as lists)."""
        out = {}
        for section in SCHEMA:
            values = dataclasses.asdict(getattr(self, section))
            out[section] = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}
        return out

    def explicit_dict(self) -> dict:
        """The settings that differ from the schema's defaults (what the hash covers)."""
        out = {}
        for section, values in self.to_dict().items():
            fields = SCHEMA[section]
            kept = {k: v for k, v in values.items()
                    if fields[k].default is REQUIRED or _normal(fields[k].default) != v}
            if kept:
                out[section] = kept
        return out

    @property
    def hash(self) -> str:
        """sha256 (first 16 hex digits) of the settings that differ from the defaults.

        Identifies the run: a new setting whose default keeps the old behaviour
        leaves the hash, and so the records made before it, unchanged."""
        return _digest(self.explicit_dict())

    def engine_hash(self, engine: str) -> str:
        """The hash of what ``engine``'s record depends on: every section but the other
        engines' own ([yade] settings cannot change a gma.pma record, nor [pma] a YADE one).
        A record stays valid for a scene whose other engine's settings were tuned."""
        if engine not in ENGINE_SECTIONS:
            raise SceneError(f"engine {engine!r}: unknown; known engines: {', '.join(ENGINE_SECTIONS)}")
        skip = set(ENGINE_SECTIONS.values()) - {ENGINE_SECTIONS[engine]}
        return _digest({k: v for k, v in self.explicit_dict().items() if k not in skip})

    @property
    def common_hash(self) -> str:
        """The hash of the sections both engines share (the physics and the path): two
        records of the same common hash ran the same experiment, each with its own solver."""
        skip = set(ENGINE_SECTIONS.values())
        return _digest({k: v for k, v in self.explicit_dict().items() if k not in skip})

    # --- derived geometry, used by both engines ---

    @property
    def particle_volume(self) -> float:
        """Total solid volume (m^3)."""
        return self.particles.count * 4.0 / 3.0 * math.pi * self.particles.radius**3

    @property
    def box0(self) -> tuple[float, float, float]:
        """Initial box (lx, ly, lz) in m giving exactly the initial relative density."""
        v = self.particle_volume / self.particles.rel_density
        side = (v / self.particles.aspect) ** (1.0 / 3.0)
        return (side, side, side * self.particles.aspect)

    def compaction_steps(self) -> list[float]:
        """eps33 of each recorded step, 0 first, the probe points included exactly."""
        inc = self.loading.increment
        n = int(math.floor(self.loading.final_eps33 / inc + 1e-9))
        path = {round(i * inc, 12) for i in range(n + 1)}
        path.add(round(self.loading.final_eps33, 12))
        path.update(round(e, 12) for e in self.loading.probe_eps33)
        return sorted(path)

    def probe_steps(self) -> list[int]:
        """Indices into compaction_steps() of the probe points."""
        path = self.compaction_steps()
        wanted = {round(e, 12) for e in self.loading.probe_eps33}
        return [i for i, e in enumerate(path) if e in wanted]

    def with_changes(self, **sections: dict) -> "Scene":
        """A new validated scene with some keys replaced: with_changes(yade={'threads': 2})."""
        data = self.to_dict()
        for section, values in sections.items():
            if section not in data:
                raise SceneError(f"[{section}]: unknown section{_closest(section, SCHEMA)}")
            data[section].update(values)
        return from_dict(data, source=self.source)


# Keys that were renamed: (section, old key) -> new key.  The old name is still read (the
# scenes in records made before are written with it) as the new one.
RENAMED = {("pma", "periodic_ordering"): "ordering"}


def _renamed_keys(section: str, given: dict) -> dict:
    """The section's settings with every renamed key under its new name; SceneError where
    both names are given with different values."""
    out = dict(given)
    for (sec, old), new in RENAMED.items():
        if sec != section or old not in out:
            continue
        value = out.pop(old)
        if new in out and out[new] != value:
            raise SceneError(f"{section}.{old} = {value!r} and {section}.{new} = {out[new]!r}: "
                             f"{old} is the old name of {new}; keep {new} alone")
        out.setdefault(new, value)
    return out


def from_dict(data: Any, source: str = "<dict>") -> Scene:
    """Validate a parsed TOML document and return the Scene.  Raises SceneError."""
    if not isinstance(data, dict):
        raise SceneError(f"{source}: the scene must be a TOML table, got {type(data).__name__}")
    for section in data:
        if section not in SCHEMA:
            raise SceneError(f"[{section}]: unknown section{_closest(section, SCHEMA)}; "
                             f"known sections: {', '.join(SCHEMA)}")
    built = {}
    for section, fields in SCHEMA.items():
        given = data.get(section, {})
        if not isinstance(given, dict):
            raise SceneError(f"[{section}] = {given!r}: expected a table of settings")
        given = _renamed_keys(section, given)
        for key in given:
            if key not in fields:
                raise SceneError(f"{section}.{key}: unknown key{_closest(key, fields)}; "
                                 f"known keys of [{section}]: {', '.join(fields)}")
        values = {}
        for key, field in fields.items():
            full = f"{section}.{key}"
            if key not in given:
                if field.default is REQUIRED:
                    raise SceneError(f"{full}: missing; {field.doc}")
                value = field.default
                if isinstance(value, list):
                    value = tuple(value)
            else:
                value = _coerce(full, given[key], field)
            if field.check is not None:
                problem = field.check(value)
                if problem:
                    shown = list(value) if isinstance(value, tuple) else value
                    raise SceneError(f"{full} = {shown!r}: must be {problem}")
            values[key] = value
        built[section] = _SECTION_CLASSES[section](**values)
    scene = Scene(**built, source=source)
    _check_consistency(scene)
    return scene


def _check_consistency(scene: Scene) -> None:
    """Rules that involve more than one key."""
    final = scene.loading.final_eps33
    for e in scene.loading.probe_eps33:
        if e > final + 1e-12:
            raise SceneError(f"loading.probe_eps33 contains {e}: must be <= loading.final_eps33 = {final}")
    if scene.loading.increment > final and final > 0:
        raise SceneError(f"loading.increment = {scene.loading.increment}: must be <= "
                         f"loading.final_eps33 = {final}")
    if scene.probes.scheme == "one-sided" and scene.probes.set == "full21":
        raise SceneError("probes.scheme = 'one-sided' with probes.set = 'full21': the one-sided "
                         "scheme is the paper's nine-probe scheme; use 'paper9' or 'central'")


def load(path: str | Path) -> Scene:
    """Read and validate a scene TOML file.  Raises SceneError naming the key."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such scene file (scenes live in scenes/<name>.toml)")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise SceneError(f"{path}: not UTF-8 text: {exc}") from None
    return from_dict(data, source=str(path))


def to_toml(scene: Scene) -> str:
    """TOML text of a scene: every key of every section (defaults written out), so that
    ``load`` of the text gives a scene of the same hash."""
    lines = []
    for section, values in scene.to_dict().items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        # a JSON string is a valid TOML basic string (same escapes)
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def resolve(name_or_path: str, scenes_dir: str | Path = "scenes") -> Path:
    """'small' -> scenes/small.toml; a path is returned as it is."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        return p
    return Path(scenes_dir) / f"{name_or_path}.toml"


def reference_markdown() -> str:
    """The README's scene reference table, generated from SCHEMA."""
    lines = ["| key | type | default | unit | meaning |", "| --- | --- | --- | --- | --- |"]
    for section, fields in SCHEMA.items():
        for key, f in fields.items():
            default = "required" if f.default is REQUIRED else json.dumps(f.default)
            lines.append(f"| `{section}.{key}` | {_type_name(f.kind)} | {default} | {f.unit} | {f.doc} |")
    return "\n".join(lines)
