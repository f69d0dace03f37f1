"""Run record: round trip, atomic writes, cut files read up to the last complete step, resume."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gma.record import (CONTACT_KEYS, PROBE_COLUMNS, STEP_COLUMNS, RecordError, RecordWriter,
                        read_record)


def step_row(step):
    row = {c: float(step) + 0.5 for c in STEP_COLUMNS}
    row["step"] = step
    row.update(converged=True, iterations=10 * step, probe_point=step % 2)
    return row


def probe_rows(step):
    rows = []
    for name in ("11", "22+33"):
        for sign in (1, -1):
            r = {c: 1e-4 * sign for c in PROBE_COLUMNS}
            r.update(step=step, probe=name, sign=sign, energy=1.0 + step, iterations=3, flag="")
            rows.append(r)
    return rows


def contacts(n=5):
    rng = np.random.default_rng(0)
    return {"id1": np.arange(n), "id2": np.arange(n) + 1, "branch": rng.normal(size=(n, 3)),
            "normal": rng.normal(size=(n, 3)), "overlap": rng.random(n), "kn": rng.random(n),
            "fn": rng.random(n), "is_wall": np.zeros(n, bool), "volume": 2.0}


def write_run(run_dir, tiny_scene, steps=3):
    w = RecordWriter(run_dir, "pma", tiny_scene, engine_version="test")
    for s in range(steps):
        w.write_contacts(s, contacts())
        w.append_probes(probe_rows(s))
        w.append_step(step_row(s))
    return w


def test_round_trip(tmp_path, tiny_scene):
    write_run(tmp_path / "r", tiny_scene)
    rec = read_record(tmp_path / "r")
    assert list(rec.steps.columns[: len(STEP_COLUMNS)]) == list(STEP_COLUMNS)
    assert rec.steps["step"].tolist() == [0, 1, 2]
    assert rec.steps["eps33"].tolist() == [0.5, 1.5, 2.5]
    assert len(rec.probes) == 12 and set(rec.probes["probe"]) == {"11", "22+33"}
    assert rec.probes["sign"].tolist()[:2] == [1, -1]
    assert rec.meta["scene_hash"] == tiny_scene.hash and rec.meta["engine"] == "pma"
    assert rec.contact_steps() == [0, 1, 2]
    c = rec.contacts(1)
    for k in CONTACT_KEYS:
        assert k in c
    np.testing.assert_array_equal(c["branch"], contacts()["branch"])
    assert not list((tmp_path / "r").glob(".*tmp*"))


def test_existing_record_is_never_overwritten(tmp_path, tiny_scene):
    write_run(tmp_path / "r", tiny_scene)
    with pytest.raises(RecordError, match="exists already"):
        RecordWriter(tmp_path / "r", "pma", tiny_scene)
    other = tiny_scene.with_changes(particles={"seed": 9})
    with pytest.raises(RecordError, match="scene changed"):
        RecordWriter(tmp_path / "r", "pma", other, resume=True)
    assert len(read_record(tmp_path / "r").steps) == 3


def test_cut_in_the_middle_of_a_row(tmp_path, tiny_scene):
    write_run(tmp_path / "r", tiny_scene)
    path = tmp_path / "r" / "steps.csv"
    text = path.read_text()
    path.write_text(text[: len(text) - 7])        # the last row loses its end
    with pytest.warns(UserWarning) as caught:
        rec = read_record(tmp_path / "r")
    messages = [str(w.message) for w in caught]
    assert any("steps.csv: row 3" in m for m in messages)
    assert any("probes.csv" in m and "[2] were dropped" in m for m in messages)
    assert rec.steps["step"].tolist() == [0, 1]
    # the probe rows of the lost step are dropped too, with a warning naming the step
    assert set(rec.probes["step"]) == {0, 1}
    assert any("[2]" in w for w in rec.warnings)


def test_cut_probe_file(tmp_path, tiny_scene):
    write_run(tmp_path / "r", tiny_scene)
    path = tmp_path / "r" / "probes.csv"
    text = path.read_text()
    path.write_text(text[: len(text) - 3])
    with pytest.warns(UserWarning, match=r"probes.csv: row 12"):
        rec = read_record(tmp_path / "r")
    assert len(rec.probes) == 11


def test_corrupted_middle_row_names_file_and_row(tmp_path, tiny_scene):
    write_run(tmp_path / "r", tiny_scene)
    path = tmp_path / "r" / "steps.csv"
    lines = path.read_text().split("\n")
    lines[2] = lines[2].replace(",", ";", 3)
    path.write_text("\n".join(lines))
    with pytest.raises(RecordError, match=r"steps.csv: row 2"):
        read_record(tmp_path / "r")
    lines = path.read_text().split("\n")
    lines[2] = lines[1].replace("0.5", "abc", 1)
    path.write_text("\n".join(lines))
    with pytest.raises(RecordError, match=r"steps.csv: row 2, column"):
        read_record(tmp_path / "r")


def test_corrupted_contacts_and_meta(tmp_path, tiny_scene):
    write_run(tmp_path / "r", tiny_scene)
    (tmp_path / "r" / "contacts" / "step_0001.npz").write_bytes(b"PK\x03\x04broken")
    rec = read_record(tmp_path / "r")
    with pytest.raises(RecordError, match="step_0001.npz"):
        rec.contacts(1)
    (tmp_path / "r" / "meta.json").write_text("{")
    with pytest.raises(RecordError, match="meta.json"):
        read_record(tmp_path / "r")
    with pytest.raises(RecordError, match="make compact"):
        read_record(tmp_path / "nothing")


def test_resume_appends_without_duplicating(tmp_path, tiny_scene):
    w = write_run(tmp_path / "r", tiny_scene, steps=2)
    # an interrupted probe point: probe rows of step 2 written, no step row
    w.append_probes(probe_rows(2)[:3])
    with pytest.warns(UserWarning, match="interrupted probe point"):
        w2 = RecordWriter(tmp_path / "r", "pma", tiny_scene, resume=True)
    assert w2.completed_steps() == {0, 1}
    w2.append_probes(probe_rows(2))
    w2.append_step(step_row(2))
    with pytest.raises(RecordError, match="recorded already"):
        w2.append_step(step_row(2))
    rec = read_record(tmp_path / "r")
    assert rec.steps["step"].tolist() == [0, 1, 2]
    assert len(rec.probes) == 12
    assert not rec.probes.duplicated(["step", "probe", "sign"]).any()


def test_meta_update_and_non_finite_rejected(tmp_path, tiny_scene):
    w = write_run(tmp_path / "r", tiny_scene, steps=1)
    w.write_meta(timings={"compaction": 1.5})
    w.write_meta(timings={"probes": 2.5})
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    assert meta["timings"] == {"compaction": 1.5, "probes": 2.5}
    bad = step_row(1)
    bad["energy"] = float("nan")
    with pytest.raises(RecordError, match="energy"):
        w.append_step(bad)
    missing = step_row(1)
    del missing["sigma33"]
    with pytest.raises(RecordError, match="sigma33"):
        w.append_step(missing)


def test_writer_imports_without_pandas():
    import subprocess
    import sys
    code = ("import sys; sys.modules['pandas'] = None; sys.modules['scipy'] = None\n"
            "import gma.record, gma.scene, gma.geometry, gma.hertz, gma.packing\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "ok", out.stderr
