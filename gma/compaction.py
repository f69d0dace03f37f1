"""The compaction driver, written once for every engine, and the contract an engine fulfils.

The split follows ASE's calculator/optimiser one: an *engine* (gma.pma.engine.PmaEngine,
yade_scripts/yade_engine.py's YadeEngine) knows the physics of one simulator and nothing of
the run; the driver (``compact``) knows the run and no physics.  The driver owns

* the loading path (``LoadingPath``: the recorded steps, the probe points and the box of
  each step, the one place a new path or container is written),
* the record (gma.record.RecordWriter: lock, resume, the order of writes that commits a
  step),
* the progress lines, the meta.json timings, and what a divergence leaves behind.

The engine (``Engine``) is told a box and asked to relax, to measure, to probe and to save
or load its state.  Per step the driver

1. imposes the step's box (``impose_box``: walls moved, particles mapped affinely),
2. relaxes (``relax``; the engine measures the relaxed state),
3. saves the checkpoint (the equilibrium, before any probe),
4. probes at probe points (``probe``: the probes.csv rows, written as they come, and arrays
   for the contacts file),
5. writes contacts/step_NNNN.npz (step 0 and probe points),
6. commits the step with its steps.csv row,

and starts the next step from the reloaded checkpoint of this one, in an uninterrupted run as
after a resume: a run that always reloads resumes to a record equal to the uninterrupted one
(every column but the seconds).  Engines whose checkpoints are large keep only those of probe
points and of the last committed step (``Engine.keeps_every_checkpoint``).

Standard library and numpy only: YADE's own Python imports this module.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from gma import cpu_kernels_pinned, geometry, record
from gma.progress import format_duration


class Divergence(RuntimeError):
    """An engine's relaxation ran away; the message names the step and the cause."""


# How the log line names a step's state (gma.geometry.classify_state).
STATE_WORDS = {geometry.STATE_JAMMED: "jammed", geometry.STATE_UNJAMMED: "unjammed",
               geometry.STATE_NOT_CONVERGED: "NOT CONVERGED"}


# --------------------------------------------------------------------------
# the loading path

@dataclass(frozen=True)
class Box:
    """A container: edge vectors A (3, 3) m (columns) and centre c (3,) m."""
    A: np.ndarray
    c: np.ndarray

    @property
    def volume(self) -> float:
        return geometry.volume(self.A)

    @property
    def lengths(self) -> tuple[float, float, float]:
        """The edge lengths (m): steps.csv's lx, ly, lz."""
        return tuple(float(np.linalg.norm(self.A[:, a])) for a in range(3))

    def walls(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (6, 3), inward unit normals (6, 3)) of the faces (gma.geometry.walls)."""
        return geometry.walls(self.A, self.c)


class LoadingPath:
    """What the container does over a run: the recorded steps' eps33, the probe points, and the
    box at each strain.  Both engines get every box from here (``box``); a new loading path
    (another lateral strain, another container) is a change of this class alone."""

    def __init__(self, scene):
        self.box0 = tuple(float(v) for v in scene.box0)
        self.eps33 = list(scene.compaction_steps())
        self.probe_steps = list(scene.probe_steps())
        self.lateral_ratio = float(scene.loading.lateral_ratio)
        self.container = scene.loading.container

    def box(self, eps33: float) -> Box:
        """The box at nominal axial strain eps33 on the axisymmetric path of the scene's
        lateral ratio (gma.geometry.compaction_box: r = 0 the die, bottom fixed, top moved
        down, lateral walls fixed).  In a periodic container it is the cell (A its matrix)."""
        A, c = geometry.compaction_box(self.box0, eps33, self.lateral_ratio)
        return Box(A, c)

    def box_of_step(self, step: int) -> Box:
        return self.box(self.eps33[step])

    @property
    def initial_box(self) -> Box:
        """The box the packing was made in (zero strain)."""
        return self.box(0.0)


def loading_path(scene) -> LoadingPath:
    """The loading path of a scene."""
    return LoadingPath(scene)


# --------------------------------------------------------------------------
# the engine contract

@dataclass
class Relaxed:
    """A relaxed and measured state, as an engine reports it.

    quantities: energy_pp, energy_pw, energy (J), sigma (3, 3) Pa, residual, and the contact
    statistics of gma.geometry.contact_statistics (n_contacts, n_wall_contacts, coordination,
    n_rattlers); contacts: the contacts npz arrays (gma.record.CONTACT_KEYS and extras);
    state: gma.geometry.classify_state's word; iterations: the engine's own unit of work
    (``Engine.iteration_unit``)."""
    quantities: dict
    contacts: dict
    state: str
    iterations: int


@dataclass
class ProbePoint:
    """What an engine found at a probe point: the probes.csv rows (recorded already), arrays
    added to the contacts file (e.g. an exact tangent), and phrases for the progress line."""
    rows: list[dict]
    contacts: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


class Engine(Protocol):
    """What the driver asks of an engine.  A fresh engine is started by ``build`` (a new run)
    or ``load_checkpoint`` (a resumed one)."""

    name: str                     # meta.json's engine: "pma", "yade"
    checkpoint_suffix: str        # state/step_NNNN<suffix>
    keeps_every_checkpoint: bool  # False: only probe points' and the last committed step's
    iteration_unit: str           # what Relaxed.iterations counts, for the progress line

    def identity(self) -> dict:
        """RecordWriter's engine_version, effects and engines_used of a new record."""

    def attach(self, writer: record.RecordWriter) -> None:
        """The record is open: the engine's own tables may be opened (or trimmed to the
        committed steps after a resume)."""

    def build(self, positions, box: Box) -> None:
        """Start from the packing's positions (N, 3) m in ``box``."""

    def run_meta(self) -> dict:
        """meta.json fields describing the engine as it runs now (written at every start)."""

    def impose_box(self, box: Box) -> None:
        """Move the walls to ``box``, the particles mapped affinely from the current box."""

    def relax(self, where: str, recorded: bool, log: Callable[[str], None]) -> Relaxed:
        """Relax in the current box and measure.  ``recorded``: the state goes into the record
        in full (step 0, probe points); an engine may relax the others less tightly.  Raises
        Divergence naming ``where`` and the cause."""

    def measure(self) -> Relaxed:
        """Measure the current state without moving anything."""

    def save_checkpoint(self, path: Path, step: int, eps33: float) -> None:
        """Save the current state atomically."""

    def load_checkpoint(self, path: Path, box: Box) -> None:
        """Continue from a saved state (``box`` the box it was saved in).  Raises
        gma.record.RecordError naming the file if it cannot be read."""

    def probe(self, step: int, eps33: float, checkpoint: Path, where: str,
              record_rows: Callable[[list[dict]], None],
              log: Callable[[str], None]) -> ProbePoint:
        """Probe the relaxed state (saved in ``checkpoint``): every perturbation of the scene's
        probe set.  Each probes.csv row goes to ``record_rows`` once, as soon as it is final
        (a run killed within a long probe point keeps what it has; the rows of an uncommitted
        step are dropped on resume), and all of them into the returned ProbePoint.  Leaves the
        engine free to be reloaded from the checkpoint."""

    def step_columns(self, probe_seconds: float) -> dict:
        """The engine's own steps.csv columns of the step just relaxed (after the common
        ones)."""

    def counters(self) -> dict:
        """Counts of work done since the last call (summed into meta.json's timings)."""

    def final_meta(self, steps: list[dict], timings: dict) -> dict:
        """meta.json fields written when the run completes, from the committed steps.csv rows
        (strings) and the run's timings; a "timings" entry adds keys to meta's timings."""


# --------------------------------------------------------------------------
# the driver

def print_line(line: str) -> None:
    print(line, flush=True)


@dataclass
class CompactionOptions:
    """resume: continue an existing record (else refuse it); stop_after: stop after committing
    this step (tests, studies); log: where progress lines go."""
    resume: bool = True
    stop_after: int | None = None
    log: Callable[[str], None] = print_line


@dataclass
class _Invocation:
    """Time and work of this invocation, for the progress lines and meta.json."""
    start: float = field(default_factory=time.perf_counter)
    relax_s: float = 0.0
    probes_s: float = 0.0
    steps_done: int = 0
    points_done: int = 0
    counters: dict = field(default_factory=dict)

    def add_counters(self, counts: dict) -> None:
        for key, value in counts.items():
            self.counters[key] = self.counters.get(key, 0) + value


def compact(engine: Engine, scene, packing, out_dir,
            options: CompactionOptions | None = None) -> Path:
    """Run (or resume) the compaction of ``scene`` with ``engine`` from ``packing`` (a
    gma.packing.Packing checked by validate_packing against the scene) into the run record
    ``out_dir``; returns out_dir.  The record's lock is released at the end, so that another
    process may resume it while this one goes on.

    Raises gma.record.RecordError for a record that cannot be continued, Divergence (the
    engine's subclass) for a run that ran away, the record intact up to the step before.
    """
    options = options or CompactionOptions()
    try:
        return _Run(engine, scene, packing, Path(out_dir), options).run()
    finally:
        record.WriterLock(out_dir).release_all()


class _Run:
    """One invocation of the driver on one run directory."""

    def __init__(self, engine: Engine, scene, packing, out: Path, options: CompactionOptions):
        self.engine = engine
        self.scene = scene
        self.packing = packing
        self.out = out
        self.options = options
        self.log = options.log
        self.path = loading_path(scene)
        self.probe_index = {s: j for j, s in enumerate(self.path.probe_steps)}
        self.invocation = _Invocation()

    # --- start ---

    def run(self) -> Path:
        if (self.out / "complete").exists():
            record.check_scene(self.out, self.scene)   # a scene edited since is refused
            self.log(f"{self.out}: complete already (delete the directory to rerun)")
            return self.out
        if not cpu_kernels_pinned():
            self.log(f"{self.engine.name}: note: OpenBLAS chose its kernels by this CPU "
                     f"(OPENBLAS_CORETYPE is unset: numpy was imported before gma, or the "
                     f"process was started without it), so this record may differ from one made "
                     f"on a CPU of another vector width (README: 'The same run on another "
                     f"machine')")
        self.writer = record.RecordWriter(self.out, self.engine.name, scene=self.scene,
                                          resume=self.options.resume, **self.engine.identity())
        self.engine.attach(self.writer)
        self.prior_timings = dict(self.writer.meta.get("timings", {}))
        first = self._start(self.packing)
        self.writer.write_meta(**self.engine.run_meta())
        last = len(self.path.eps33) - 1
        for k in range(first, last + 1):
            self._step(k)
            if self.options.stop_after is not None and k >= self.options.stop_after:
                self.log(f"{self.engine.name}: stopped after step {k} (stop_after)")
                return self.out
            if k < last:
                self.engine.load_checkpoint(self._checkpoint(k), self.path.box_of_step(k))
        self._finish()
        return self.out

    def _checkpoint(self, step: int) -> Path:
        return self.writer.state_path(step, self.engine.checkpoint_suffix)

    def _start(self, packing) -> int:
        """Build or reload the engine; the first step to run."""
        done = self.writer.completed_steps()
        name, eps = self.engine.name, self.path.eps33
        if not done:
            self.engine.build(np.array(packing.positions, dtype=float), self.path.initial_box)
            self.log(f"{name}: compacting {self.scene.name}: {self.scene.particles.count} "
                     f"spheres, {len(eps)} steps to eps33 = {eps[-1]:.4f}, "
                     f"{len(self.path.probe_steps)} probe points")
            return 0
        last = max(done)
        if sorted(done) != list(range(last + 1)):
            raise record.RecordError(f"{self.out}/steps.csv: steps {sorted(done)} are not "
                                     f"0..{last}")
        ck = self._checkpoint(last)
        if not ck.exists():
            raise record.RecordError(f"{ck}: checkpoint of the last complete step {last} is "
                                     f"missing; delete {self.out} to start over")
        self.engine.load_checkpoint(ck, self.path.box_of_step(last))
        self.log(f"{name}: {self.scene.name}: resuming after step {last} (eps33 = "
                 f"{eps[last]:.4f}) from {ck}, {len(eps) - 1 - last} steps left")
        return last + 1

    # --- one step ---

    def _step(self, k: int) -> None:
        t_step = time.perf_counter()
        eps = self.path.eps33[k]
        box = self.path.box(eps)
        is_probe = k in self.probe_index
        recorded = is_probe or k == 0
        where = f"step {k} (eps33 = {eps:.4f})"
        try:
            self.engine.impose_box(box)
            relaxed = self.engine.relax(where, recorded, self.log)
        except Divergence as exc:
            raise type(exc)(f"{exc}; the record is intact up to step {k - 1}") from exc
        self.invocation.relax_s += time.perf_counter() - t_step
        ck = self._checkpoint(k)
        self.engine.save_checkpoint(ck, k, eps)
        point = None
        probe_s = 0.0
        if is_probe:
            t_probe = time.perf_counter()
            j = self.probe_index[k]
            try:
                point = self.engine.probe(k, eps, ck, f"{where}, probe point {j + 1} of "
                                          f"{len(self.probe_index)}", self.writer.append_probes,
                                          self.log)
            except Divergence as exc:
                raise type(exc)(f"{exc}; the record is intact up to step {k - 1}") from exc
            probe_s = time.perf_counter() - t_probe
            self.invocation.probes_s += probe_s
            self.invocation.points_done += 1
        if recorded:
            self.writer.write_contacts(k, {**relaxed.contacts, "eps33": eps, "step": k,
                                           **(point.contacts if point else {})})
        seconds = time.perf_counter() - t_step
        self.writer.append_step(self._step_row(k, eps, box, relaxed, is_probe, seconds, probe_s))
        if not self.engine.keeps_every_checkpoint and k > 0 and (k - 1) not in self.probe_index:
            old = self._checkpoint(k - 1)
            if old.exists():
                old.unlink()
        self.invocation.steps_done += 1
        self.invocation.add_counters(self.engine.counters())
        self.writer.write_meta(timings=self._timings())
        self._progress(k, eps, relaxed, seconds, point)

    def _step_row(self, k, eps, box: Box, relaxed: Relaxed, is_probe: bool, seconds: float,
                  probe_s: float) -> dict:
        q = relaxed.quantities
        sigma = q["sigma"]
        V = box.volume
        lx, ly, lz = box.lengths
        return {"step": k, "eps33": eps, "lx": lx, "ly": ly, "lz": lz, "volume": V,
                "energy_pp": q["energy_pp"], "energy_pw": q["energy_pw"], "energy": q["energy"],
                "W": q["energy"] / V, "sigma11": float(sigma[0, 0]),
                "sigma22": float(sigma[1, 1]), "sigma33": float(sigma[2, 2]),
                "rel_density": self.scene.particle_volume / V,
                "n_contacts": q["n_contacts"], "n_wall_contacts": q["n_wall_contacts"],
                "coordination": q["coordination"], "n_rattlers": q["n_rattlers"],
                "residual": q["residual"], "seconds": seconds,
                # converged: a classified state (unjammed, or jammed to the tolerance)
                "converged": relaxed.state != geometry.STATE_NOT_CONVERGED,
                "state": relaxed.state, "iterations": relaxed.iterations,
                "probe_point": is_probe, **self.engine.step_columns(probe_s)}

    # --- progress and timings ---

    def _timings(self) -> dict:
        """meta.json's timings: this invocation's added to those of the ones before."""
        prior, s = self.prior_timings, self.invocation
        out = {"seconds_total": prior.get("seconds_total", 0.0)
               + time.perf_counter() - s.start,
               "seconds_relax": prior.get("seconds_relax", 0.0) + s.relax_s,
               "seconds_probes": prior.get("seconds_probes", 0.0) + s.probes_s,
               "invocations": int(prior.get("invocations", 0)) + 1}
        out["seconds_relax_and_probes"] = out["seconds_relax"] + out["seconds_probes"]
        for key, value in s.counters.items():
            out[key] = prior.get(key, 0) + value
        return out

    def _progress(self, k: int, eps: float, relaxed: Relaxed, seconds: float,
                  point: ProbePoint | None) -> None:
        q, s = relaxed.quantities, self.invocation
        last = len(self.path.eps33) - 1
        points_left = sum(1 for p in self.path.probe_steps if p > k)
        left = ((last - k) * s.relax_s / s.steps_done
                + (points_left * s.probes_s / s.points_done if s.points_done else 0.0))
        line = (f"step {k}/{last} eps33 = {eps:.4f}: E = {q['energy']:.4e} J, sigma33 = "
                f"{q['sigma'][2, 2]:.4e} Pa, residual {q['residual']:.1e}, "
                f"{relaxed.iterations} {self.engine.iteration_unit}, contacts "
                f"{q['n_contacts']}+{q['n_wall_contacts']}, {STATE_WORDS[relaxed.state]} "
                f"({seconds:.2f} s; elapsed {format_duration(time.perf_counter() - s.start)}, "
                f"left ~{format_duration(left)})")
        if point is not None:
            flagged = [f"{r['probe']}{r['sign']:+d}:{r['flag']}" for r in point.rows
                       if r["flag"]]
            notes = list(point.notes) + ([f"{len(point.rows)} probes"] if point.rows else [])
            notes += [f"flagged {', '.join(flagged)}"] if flagged else []
            line += (f" | probe point {self.probe_index[k] + 1}/{len(self.probe_index)}"
                     + (": " + ", ".join(notes) if notes else ""))
        self.log(line)

    # --- end ---

    def _finish(self) -> None:
        timings = self._timings()
        timings["seconds_last_invocation"] = time.perf_counter() - self.invocation.start
        extra = dict(self.engine.final_meta(self.writer.committed_rows(), timings))
        timings.update(extra.pop("timings", {}))
        self.writer.write_meta(timings=timings, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                               **extra)
        record.atomic_write_bytes(self.out / "complete", b"")
        self.log(f"{self.engine.name}: {self.scene.name} complete "
                 f"({format_duration(timings['seconds_last_invocation'])} this invocation, "
                 f"{len(self.path.eps33)} steps); record in {self.out}")
