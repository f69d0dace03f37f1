"""gma.compaction's driver on its own: a run, a resume, a divergence and the checkpoints kept,
with an engine of no physics (particles carried affinely by the box, an energy that is a
function of the strain alone), so that what is tested is the driver's bookkeeping."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from gma import compaction, geometry, record
from gma.compaction import Divergence, ProbePoint, Relaxed


class AffineEngine:
    """Particles that follow the box; energy = STIFFNESS * volume * strain^2 of the box."""

    name = "affine"
    checkpoint_suffix = ".npz"
    iteration_unit = "it"
    STIFFNESS = 1e6

    def __init__(self, keeps_every_checkpoint=True, diverge_at_step=None):
        self.keeps_every_checkpoint = keeps_every_checkpoint
        self.diverge_at_step = diverge_at_step
        self.loads = []
        self.box = None
        self.box0 = None
        self.x = None
        self.step = 0

    def identity(self):
        return {"engine_version": "affine 1", "effects": ["none"], "engines_used": ["affine"]}

    def attach(self, writer):
        pass

    def run_meta(self):
        return {"affine": True}

    def build(self, positions, box):
        self.x, self.box, self.box0 = np.array(positions, float), box, box

    def impose_box(self, box):
        F = box.A @ np.linalg.inv(self.box.A)
        self.x = box.c + (self.x - self.box.c) @ F.T
        self.box = box
        self.step += 1

    def _strain(self):
        return 1.0 - self.box.A[2, 2] / self.box0.A[2, 2]

    def measure(self):
        e = self._strain()
        energy = self.STIFFNESS * self.box.volume * e * e
        n = len(self.x)
        contacts = {"id1": np.zeros(0, int), "id2": np.zeros(0, int),
                    "branch": np.zeros((0, 3)), "normal": np.zeros((0, 3)),
                    "overlap": np.zeros(0), "kn": np.zeros(0), "fn": np.zeros(0),
                    "is_wall": np.zeros(0, bool), "positions": self.x}
        q = {"energy_pp": energy, "energy_pw": 0.0, "energy": energy,
             "sigma": np.diag([0.0, 0.0, 2 * self.STIFFNESS * e]), "residual": 0.0,
             "n_contacts": 0, "n_wall_contacts": 0, "coordination": 0.0, "n_rattlers": n}
        state = geometry.STATE_JAMMED if energy > 0 else geometry.STATE_UNJAMMED
        return Relaxed(q, contacts, state, 1)

    def relax(self, where, recorded, log):
        if self.diverge_at_step is not None and self.step - 1 == self.diverge_at_step:
            raise Divergence(f"{where}: made to diverge")
        return self.measure()

    def save_checkpoint(self, path, step, eps33):
        record.atomic_write_bytes(path, json.dumps({"x": self.x.tolist(),
                                                    "box0": self.box0.A.tolist()}).encode())

    def load_checkpoint(self, path, box):
        d = json.loads(path.read_text())
        self.x = np.array(d["x"])
        self.box = box
        self.box0 = compaction.Box(np.array(d["box0"]), box.c)
        self.loads.append(path.name)

    def probe(self, step, eps33, checkpoint, where, record_rows, log):
        rows = [{"step": step, "probe": "n33", "sign": s, "de11": 0.0, "de22": 0.0,
                 "de33": s * 1e-4, "de23": 0.0, "de13": 0.0, "de12": 0.0,
                 "energy": self.measure().quantities["energy"], "residual": 0.0,
                 "iterations": 0, "seconds": 0.0, "flag": ""} for s in (1, -1)]
        record_rows(rows)
        return ProbePoint(rows, {"C_test": np.eye(6)}, ["two probes"])

    def step_columns(self, probe_seconds):
        return {"strain": self._strain()}

    def counters(self):
        return {"affine_steps": 1}

    def final_meta(self, steps, timings):
        return {"affine_steps_recorded": len(steps)}


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _run(tiny_scene, tiny_packing, out, engine, **options):
    lines = []
    compaction.compact(engine, tiny_scene, tiny_packing, out,
                       compaction.CompactionOptions(log=lines.append, **options))
    return lines


def test_a_run_writes_every_step_the_probe_points_and_the_engines_columns(tiny_scene,
                                                                          tiny_packing,
                                                                          tmp_path):
    out = tmp_path / "run"
    lines = _run(tiny_scene, tiny_packing, out, AffineEngine())
    path = tiny_scene.compaction_steps()
    probe_steps = tiny_scene.probe_steps()
    steps = _rows(out / "steps.csv")
    assert [int(r["step"]) for r in steps] == list(range(len(path)))
    assert [float(r["eps33"]) for r in steps] == path
    assert list(steps[0])[-1] == "strain"
    assert [int(r["probe_point"]) for r in steps] == [int(k in probe_steps) for k in
                                                      range(len(path))]
    for r in steps:
        box = compaction.loading_path(tiny_scene).box(float(r["eps33"]))
        assert float(r["lz"]) == box.A[2, 2] and float(r["volume"]) == box.volume
        assert float(r["rel_density"]) == tiny_scene.particle_volume / box.volume
    assert sorted(int(r["step"]) for r in _rows(out / "probes.csv")) == sorted(2 * probe_steps)
    assert sorted(p.name for p in (out / "contacts").glob("*.npz")) == [
        f"step_{k:04d}.npz" for k in [0] + probe_steps]
    with np.load(out / "contacts" / f"step_{probe_steps[0]:04d}.npz") as z:
        assert int(z["step"]) == probe_steps[0] and np.array_equal(z["C_test"], np.eye(6))
    meta = json.loads((out / "meta.json").read_text())
    assert meta["affine"] and meta["affine_steps_recorded"] == len(path)
    assert meta["timings"]["affine_steps"] == len(path) and meta["timings"]["invocations"] == 1
    assert (out / "complete").exists() and not (out / record.LOCK_NAME).exists()
    assert sum("probe point" in ln and "two probes, 2 probes" in ln for ln in lines) == \
        len(probe_steps)


def test_a_resumed_run_reloads_the_last_checkpoint_and_equals_the_uninterrupted_one(
        tiny_scene, tiny_packing, tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    _run(tiny_scene, tiny_packing, whole, AffineEngine())
    _run(tiny_scene, tiny_packing, split, AffineEngine(), stop_after=7)
    assert not (split / "complete").exists()
    engine = AffineEngine()
    lines = _run(tiny_scene, tiny_packing, split, engine)
    assert engine.loads[0] == "step_0007.npz"
    assert any("resuming after step 7" in ln for ln in lines)
    for name in ("steps.csv", "probes.csv"):
        a, b = _rows(whole / name), _rows(split / name)
        for r in a + b:
            r.pop("seconds")
        assert a == b, name
    meta = json.loads((split / "meta.json").read_text())
    assert [r["after_step"] for r in meta["resumes"]] == [7]
    assert meta["timings"]["invocations"] == 2 and meta["timings"]["affine_steps"] == \
        len(tiny_scene.compaction_steps())


def test_every_step_after_the_first_starts_from_the_reloaded_checkpoint(tiny_scene,
                                                                        tiny_packing, tmp_path):
    engine = AffineEngine()
    _run(tiny_scene, tiny_packing, tmp_path / "run", engine)
    n = len(tiny_scene.compaction_steps())
    assert engine.loads == [f"step_{k:04d}.npz" for k in range(n - 1)]


def test_a_divergence_names_the_step_and_keeps_the_record_before_it(tiny_scene, tiny_packing,
                                                                    tmp_path):
    out = tmp_path / "run"
    with pytest.raises(Divergence, match=r"^step 9 \(eps33 = 0\.0900\): made to diverge; the "
                                         r"record is intact up to step 8$"):
        _run(tiny_scene, tiny_packing, out, AffineEngine(diverge_at_step=9))
    assert [int(r["step"]) for r in _rows(out / "steps.csv")] == list(range(9))
    assert not (out / "complete").exists() and not (out / record.LOCK_NAME).exists()


def test_an_engine_with_large_checkpoints_keeps_the_probe_points_and_the_last(tiny_scene,
                                                                             tiny_packing,
                                                                             tmp_path):
    out = tmp_path / "run"
    _run(tiny_scene, tiny_packing, out, AffineEngine(keeps_every_checkpoint=False))
    last = len(tiny_scene.compaction_steps()) - 1
    kept = sorted(p.name for p in (out / "state").glob("*.npz"))
    assert kept == [f"step_{k:04d}.npz" for k in sorted(set(tiny_scene.probe_steps()) | {last})]


def test_a_complete_record_is_left_alone_and_a_changed_scene_refused(tiny_scene, tiny_packing,
                                                                    tmp_path):
    out = tmp_path / "run"
    _run(tiny_scene, tiny_packing, out, AffineEngine())
    before = (out / "steps.csv").read_text()
    lines = _run(tiny_scene, tiny_packing, out, AffineEngine())
    assert lines == [f"{out}: complete already (delete the directory to rerun)"]
    assert (out / "steps.csv").read_text() == before
    changed = tiny_scene.with_changes(material={"young": 9e9})
    with pytest.raises(record.RecordError, match="scene changed"):
        _run(changed, tiny_packing, out, AffineEngine())


def test_a_run_without_pinned_cpu_kernels_says_so(tiny_scene, tiny_packing, tmp_path,
                                                   monkeypatch):
    """OPENBLAS_CORETYPE unset (numpy imported before gma, or a process started without it):
    the run's first lines say that its record may differ on another CPU; pinned, they do not
    (README, 'The same run on another machine')."""
    monkeypatch.setenv("OPENBLAS_CORETYPE", "Haswell")
    pinned = _run(tiny_scene, tiny_packing, tmp_path / "pinned", AffineEngine(), stop_after=0)
    assert not any("OpenBLAS chose its kernels" in line for line in pinned)
    monkeypatch.delenv("OPENBLAS_CORETYPE")
    loose = _run(tiny_scene, tiny_packing, tmp_path / "loose", AffineEngine(), stop_after=0)
    assert any("OpenBLAS chose its kernels by this CPU" in line for line in loose[:2])
