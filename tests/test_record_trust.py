"""A record you can trust (issue 18): exact YADE resume, resumes named, one writer per run
directory, damage always named, one packing check for both engines, a changed scene refused,
and one line (no traceback) for a user's mistake.

The pma cases run on the tiny scene (a whole run takes a few seconds); the YADE ones are
marked ``yade`` (a skip is a failure in CI, tests/conftest.py).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gma import record
from gma import scene as scene_mod
from gma.packing import Packing, PackingError, validate_packing
from gma.record import RecordError, RecordLocked, RecordWriter, read_record

from conftest import REPO, SCENES, require_yade

PY = sys.executable
COMPACT = REPO / "yade_scripts" / "compact.py"
TIMING_COLUMNS = ("seconds", "relax_seconds", "probe_seconds")


def _env():
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(cmd, timeout=600, **kw):
    return subprocess.run([str(c) for c in cmd], cwd=kw.pop("cwd", REPO), capture_output=True,
                          text=True, timeout=timeout, env=kw.pop("env", _env()), **kw)


def _one_line_error(r, *needles):
    """rc 2, no traceback, and one stderr line holding every needle."""
    text = r.stdout + r.stderr
    assert r.returncode == 2, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, r.stderr[-3000:]
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


def _pma_cmd(scene, packing, out):
    return [PY, "-m", "gma.pma", "compact", scene, "--packing", packing, "--out", out]


@pytest.fixture(scope="module")
def pma_run(tmp_path_factory, tiny_packing):
    """A finished pma record of tiny (runs/tiny/pma under a temporary root), stopped once
    after step 21 and resumed, and its packing."""
    root = tmp_path_factory.mktemp("trust_pma") / "runs"
    pk = root / "tiny" / "packing.npz"
    tiny_packing.save(pk)
    out = root / "tiny" / "pma"
    r1 = _run(_pma_cmd(SCENES / "tiny.toml", pk, out) + ["--stop-after", 21])
    assert r1.returncode == 0, r1.stderr[-2000:]
    r2 = _run(_pma_cmd(SCENES / "tiny.toml", pk, out))
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert (out / "complete").exists()
    return {"root": root, "out": out, "packing": pk}


def _copy(run, tmp_path, name="copy"):
    dst = tmp_path / name / "tiny" / "pma"
    shutil.copytree(run["out"], dst)
    return dst


# --------------------------------------------------------------------------
# 1. YADE resume equals the uninterrupted run, bit for bit
# --------------------------------------------------------------------------

def _yade(*args, threads=1):
    return ["yade", "-n", "-x", f"-j{threads}", COMPACT] + list(args)


def _csv_rows(path):
    try:
        return pd.read_csv(path)
    except Exception:
        return None


@pytest.mark.yade
@pytest.mark.slow
def test_yade_resume_after_a_kill_inside_a_probe_point_is_bit_identical(tmp_path, tiny_scene,
                                                                        tiny_packing):
    require_yade()
    pk = tmp_path / "packing.npz"
    tiny_packing.save(pk)
    scene = SCENES / "tiny.toml"
    kill_step = tiny_scene.probe_steps()[1]
    logs = {k: open(tmp_path / f"{k}.log", "w") for k in ("A", "B1", "B2")}
    cmd = lambda out: [str(c) for c in _yade("--scene", scene, "--packing", pk,  # noqa: E731
                                             "--out", out)]
    a = subprocess.Popen(cmd(tmp_path / "A"), cwd=REPO, stdout=logs["A"],
                         stderr=subprocess.STDOUT, start_new_session=True)
    b = subprocess.Popen(cmd(tmp_path / "B"), cwd=REPO, stdout=logs["B1"],
                         stderr=subprocess.STDOUT, start_new_session=True)
    probes_b = tmp_path / "B" / "probes.csv"
    t0 = time.time()
    killed = False
    try:
        while time.time() - t0 < 1800 and b.poll() is None:   # tiny: ~1 min unloaded
            rows = _csv_rows(probes_b) if probes_b.exists() else None
            if rows is not None and "step" in rows and (rows["step"] == kill_step).sum() >= 3:
                os.killpg(b.pid, signal.SIGKILL)     # inside probe point 2, mid-probe
                b.wait()
                killed = True
                break
            time.sleep(0.05)
        assert killed, "run B finished before it could be killed"
        steps_at_kill = pd.read_csv(tmp_path / "B" / "steps.csv")["step"].tolist()
        assert max(steps_at_kill) == kill_step - 1
        assert (tmp_path / "B" / record.LOCK_NAME).exists()       # the dead writer's lock
        b2 = subprocess.run(cmd(tmp_path / "B"), cwd=REPO, stdout=logs["B2"],
                            stderr=subprocess.STDOUT, timeout=900)
        a.wait(timeout=900)
    finally:
        for p in (a, b):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        for f in logs.values():
            f.close()
    log_b2 = (tmp_path / "B2.log").read_text()
    assert a.returncode == 0, (tmp_path / "A.log").read_text()[-3000:]
    assert b2.returncode == 0, log_b2[-3000:]
    assert "taking over the lock" in log_b2 and "no longer running" in log_b2
    assert f"resuming after step {kill_step - 1}" in log_b2
    A, B = tmp_path / "A", tmp_path / "B"
    for name in ("steps.csv", "probes.csv"):
        ta, tb = pd.read_csv(A / name), pd.read_csv(B / name)
        assert list(ta.columns) == list(tb.columns), name
        assert len(ta) == len(tb), name
        for col in ta.columns:
            if col in TIMING_COLUMNS:
                continue
            assert ta[col].equals(tb[col]), (name, col, ta[col][ta[col] != tb[col]].head())
    # the contacts files too, array by array
    files = sorted(p.name for p in (A / "contacts").glob("*.npz"))
    assert files == sorted(p.name for p in (B / "contacts").glob("*.npz"))
    for f in files:
        with np.load(A / "contacts" / f) as za, np.load(B / "contacts" / f) as zb:
            assert za.files == zb.files
            for k in za.files:
                np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{f}: {k}")
    ma, mb = (json.loads((d / "meta.json").read_text()) for d in (A, B))
    assert "resumes" not in ma
    assert [r["after_step"] for r in mb["resumes"]] == [kill_step - 1]
    assert mb["timings"]["invocations"] == 2
    assert not (A / record.LOCK_NAME).exists() and not (B / record.LOCK_NAME).exists()


# --------------------------------------------------------------------------
# 2. meta.json names every resume, and the report shows it
# --------------------------------------------------------------------------

def test_meta_names_every_resume_and_the_report_shows_it(pma_run, tmp_path):
    meta = json.loads((pma_run["out"] / "meta.json").read_text())
    res = meta["resumes"]
    assert [r["after_step"] for r in res] == [21]
    assert time.strptime(res[0]["time"][:19], "%Y-%m-%dT%H:%M:%S")
    # a finished record opened again is not a resume
    r = _run(_pma_cmd(SCENES / "tiny.toml", pma_run["packing"], pma_run["out"]))
    assert r.returncode == 0 and "complete already" in r.stdout
    assert json.loads((pma_run["out"] / "meta.json").read_text())["resumes"] == res
    # a run killed before its first step resumes "from the start"
    w = RecordWriter(tmp_path / "r", "pma")
    w.close()
    w = RecordWriter(tmp_path / "r", "pma", resume=True)
    w.close()
    assert json.loads((tmp_path / "r" / "meta.json").read_text())["resumes"][0]["after_step"] \
        is None
    # the report's bookkeeping part
    from analysis.report import build_report
    rep = build_report("tiny", runs=[pma_run["root"]], out=tmp_path / "reports")
    md = rep["md"].read_text()
    assert "resumed 1 time(s)" in md and f"after step 21 at {res[0]['time']}" in md


# --------------------------------------------------------------------------
# 3. one writer per run directory
# --------------------------------------------------------------------------

HOLD = r"""
import sys, time
from gma.record import RecordWriter
w = RecordWriter(sys.argv[1], "pma", resume=True)
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
"""


def _holder(run_dir, seconds):
    p = subprocess.Popen([PY, "-c", HOLD, str(run_dir), str(seconds)], cwd=REPO, env=_env(),
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_a_second_writer_is_refused_naming_the_first(tmp_path):
    run = tmp_path / "r"
    p = _holder(run, 60)
    try:
        info = json.loads((run / record.LOCK_NAME).read_text())
        assert info["pid"] == p.pid and info["host"] and info["started"]
        with pytest.raises(RecordLocked) as exc:
            RecordWriter(run, "pma", resume=True)
        msg = str(exc.value)
        assert f"pid {p.pid}" in msg and info["host"] in msg and info["started"] in msg
        assert "another process is writing" in msg
    finally:
        p.kill()
        p.wait()


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path, capfd):
    run = tmp_path / "r"
    p = _holder(run, 60)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert json.loads((run / record.LOCK_NAME).read_text())["pid"] == p.pid
    w = RecordWriter(run, "pma", resume=True)
    assert w.lock.took_over["pid"] == p.pid
    err = capfd.readouterr().err
    assert f"pid {p.pid}" in err and "taking over the lock" in err
    assert json.loads((run / record.LOCK_NAME).read_text())["pid"] == os.getpid()
    w.close()
    assert not (run / record.LOCK_NAME).exists()


@pytest.mark.slow
def test_two_make_compact_started_at_once_one_runs_the_other_names_it(tmp_path, tiny_packing):
    """Two `make compact` on the same run directory at the same moment."""
    run = tmp_path / "runs" / "tiny"
    tiny_packing.save(run / "packing.npz")
    os.utime(run / "packing.npz")          # newer than scenes/tiny.toml: not rebuilt
    cmd = ["make", "-s", "compact", "SCENE=tiny", "ENGINE=pma", f"RUN={run}"]
    procs = [subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=_env()) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    rcs = [p.returncode for p in procs]
    assert sorted(rcs) == [0, 2], (rcs, outs)
    loser = outs[rcs.index(2)][1]
    assert "another process is writing this run record" in loser, loser
    assert "pid " in loser and "Traceback" not in loser
    assert (run / "pma" / "complete").exists()
    rec = read_record(run / "pma")
    assert len(rec.steps) == 31 and not rec.steps["step"].duplicated().any()
    assert not (run / "pma" / record.LOCK_NAME).exists()


# --------------------------------------------------------------------------
# 4. damage always named, in every reader
# --------------------------------------------------------------------------

def _edit_csv(path, row, col, value):
    lines = path.read_text().split("\n")
    header = lines[0].split(",")
    fields = lines[row].split(",")
    fields[header.index(col)] = value
    lines[row] = ",".join(fields)
    path.write_text("\n".join(lines))


DAMAGE = [
    ("probes.csv", 3, "energy", "", "probes.csv: row 3, column energy: empty field"),
    ("probes.csv", 5, "energy", "nan", "probes.csv: row 5, column energy: 'nan' is not finite"),
    ("steps.csv", 22, "sigma33", "inf", "steps.csv: row 22, column sigma33: 'inf' is not finite"),
    ("steps.csv", 25, "energy", "-1.0", "steps.csv: row 25, column energy: '-1.0' out of range"),
    ("probes.csv", 2, "sign", "2", "probes.csv: row 2, column sign: '2' out of range"),
    ("steps.csv", 4, "volume", "0.0", "steps.csv: row 4, column volume: '0.0' out of range"),
]


@pytest.mark.parametrize("name,row,col,value,msg", DAMAGE)
def test_a_damaged_field_is_named_by_every_reader(pma_run, tmp_path, name, row, col, value,
                                                  msg):
    run = _copy(pma_run, tmp_path)
    _edit_csv(run / name, row, col, value)
    with pytest.raises(RecordError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        read_record(run)
    # fit (python -m gma fit): one line, no pandas traceback
    _one_line_error(_run([PY, "-m", "gma", "fit", run]), msg)
    assert not (run / "fit.csv").exists()
    # the report: the record is not used, the problem is named
    from analysis.data import load_engine
    er = load_engine(run, "pma")
    assert er.record is None and any(msg in p for p in er.problems), er.problems
    # study and shear modes read the record the same way
    from gma import shearmodes, study
    with pytest.raises(RecordError, match=msg.split(":")[0]):
        study.pick_points(run, ["first"])
    with pytest.raises(RecordError, match=msg.split(":")[0]):
        shearmodes.derive(run, tmp_path / "slide", log=lambda m: None)
    # the writer refuses to resume it
    with pytest.raises(RecordError, match=msg.split(":")[0]):
        RecordWriter(run, "pma", resume=True)


def test_a_missing_or_damaged_contacts_file_is_named(pma_run, tmp_path, tiny_scene):
    k = tiny_scene.probe_steps()[0]
    run = _copy(pma_run, tmp_path, "a")
    (run / "contacts" / f"step_{k:04d}.npz").unlink()
    m = f"step_{k:04d}.npz: missing"
    with pytest.raises(RecordError, match=m):
        read_record(run)
    _one_line_error(_run([PY, "-m", "gma", "fit", run]), m, "probe_point")
    # a non-finite number inside a contacts file
    run = _copy(pma_run, tmp_path, "b")
    path = run / "contacts" / f"step_{k:04d}.npz"
    with np.load(path) as z:
        arrays = {n: z[n] for n in z.files}
    arrays["fn"] = arrays["fn"].copy()
    arrays["fn"][7] = np.nan
    np.savez(path, **arrays)
    with pytest.raises(RecordError, match=r"array fn, row 7: not finite"):
        read_record(run).contacts(k)
    _one_line_error(_run([PY, "-m", "gma", "fit", run]), f"step_{k:04d}.npz", "fn, row 7")
    # a truncated one
    run = _copy(pma_run, tmp_path, "c")
    path = run / "contacts" / f"step_{k:04d}.npz"
    path.write_bytes(path.read_bytes()[:300])
    _one_line_error(_run([PY, "-m", "gma", "fit", run]), f"step_{k:04d}.npz", "unreadable")


def test_a_missing_or_unreadable_checkpoint_is_named(pma_run, tmp_path, tiny_scene):
    from gma import study
    from gma.pma.driver import load_checkpoint
    k = tiny_scene.probe_steps()[0]
    run = _copy(pma_run, tmp_path)
    ck = run / "state" / f"step_{k:04d}.npz"
    ck.write_bytes(ck.read_bytes()[:100])
    with pytest.raises(RecordError, match=f"step_{k:04d}.npz: unreadable checkpoint"):
        load_checkpoint(ck)
    with pytest.raises(RecordError, match=f"step_{k:04d}.npz: unreadable checkpoint"):
        study.PmaPoint(tiny_scene, run, k, tiny_scene.compaction_steps()[k])
    ck.unlink()
    with pytest.raises(RecordError, match=f"step_{k:04d}.npz: missing checkpoint"):
        load_checkpoint(ck)
    # resuming a record whose last checkpoint is damaged: rc 2, the file named
    run2 = tmp_path / "resume" / "pma"
    r = _run(_pma_cmd(SCENES / "tiny.toml", pma_run["packing"], run2) + ["--stop-after", 2])
    assert r.returncode == 0, r.stderr
    last = run2 / "state" / "step_0002.npz"
    last.write_bytes(b"PK\x03\x04 cut")
    _one_line_error(_run(_pma_cmd(SCENES / "tiny.toml", pma_run["packing"], run2)),
                    "step_0002.npz", "unreadable checkpoint")


def test_the_writer_never_writes_a_non_finite_number(tmp_path):
    w = RecordWriter(tmp_path / "r", "pma")
    row = {c: 1e-4 for c in record.PROBE_COLUMNS}
    row.update(step=0, probe="11", sign=1, flag="", energy=float("nan"))
    with pytest.raises(RecordError, match="energy = nan is not finite"):
        w.append_probes([row])
    row.update(energy=1.0, energy_pw=float("inf"))
    with pytest.raises(RecordError, match="energy_pw = inf"):
        w.append_probes([row])
    c = {k: np.zeros(3) for k in record.CONTACT_KEYS}
    c["fn"] = np.array([1.0, np.nan, 2.0])
    with pytest.raises(RecordError, match=r"fn\[1\] is not finite"):
        w.write_contacts(0, c)
    c["fn"] = np.ones(3)
    c["energy"] = float("inf")
    with pytest.raises(RecordError, match="energy"):
        w.write_contacts(0, c)
    assert not (tmp_path / "r" / "probes.csv").exists() or \
        "nan" not in (tmp_path / "r" / "probes.csv").read_text()
    assert not list((tmp_path / "r" / "contacts").glob("*.npz"))
    w.close()


def test_a_damaged_fit_table_is_named_in_the_report(pma_run, tmp_path):
    run = _copy(pma_run, tmp_path)
    assert _run([PY, "-m", "gma", "fit", run]).returncode == 0
    _edit_csv(run / "fit.csv", 2, "C33", "nan")
    from analysis.data import load_engine
    er = load_engine(run, "pma")
    assert er.fit is None
    assert any("fit.csv: row 2, column C33: 'nan' is not a finite number" in p
               for p in er.problems), er.problems


# --------------------------------------------------------------------------
# 5. both engines validate the packing the same way
# --------------------------------------------------------------------------

def _bad_packings(tmp_path, pk: Packing, tiny_scene):
    R = tiny_scene.particles.radius
    out = {}

    def save(name, **changes):
        d = dict(positions=pk.positions.copy(), radii=pk.radii, box=pk.box, seed=pk.seed,
                 rel_density=pk.rel_density, min_gap=pk.min_gap, min_wall_gap=pk.min_wall_gap,
                 seconds=0.0, method="test")
        d.update(changes)
        path = tmp_path / f"{name}.npz"
        Packing(**d).save(path)
        return path

    x = pk.positions.copy()
    x[1] = x[0] + np.array([0.5 * R, 0, 0])       # centres 0.5 R apart: overlap 1.5 R
    out["overlap"] = (save("overlap", positions=x), "spheres 0 and 1 overlap by 1.5 R")
    x = pk.positions.copy()
    x[3, 2] = pk.box[2] + 2 * R
    out["outside"] = (save("outside", positions=x), "the centre of sphere 3")
    out["count"] = (save("count", positions=pk.positions[:-1], radii=pk.radii[:-1]),
                    "149 spheres")
    out["radius"] = (save("radius", radii=pk.radii * 1.01), "do not match scene tiny")
    good = tmp_path / "good.npz"
    pk.save(good)
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(good.read_bytes()[:2000])
    out["truncated"] = (trunc, "not a readable packing file")
    return out


def test_validate_packing_refuses_what_neither_engine_may_simulate(tmp_path, tiny_packing,
                                                                   tiny_scene):
    assert validate_packing(_save(tmp_path, tiny_packing), tiny_scene).positions.shape == (150, 3)
    for name, (path, msg) in _bad_packings(tmp_path, tiny_packing, tiny_scene).items():
        with pytest.raises(PackingError) as exc:
            validate_packing(path, tiny_scene)
        assert str(path) in str(exc.value) and msg in str(exc.value), (name, exc.value)
        # pma: rc 2, the same message, nothing simulated
        out = tmp_path / f"pma_{name}"
        line = _one_line_error(_run(_pma_cmd(SCENES / "tiny.toml", path, out), timeout=120),
                               path, msg)
        assert str(exc.value) in line
        assert not (out / "steps.csv").exists()


def _save(tmp_path, pk):
    p = tmp_path / "ok.npz"
    pk.save(p)
    return p


@pytest.mark.yade
def test_yade_refuses_the_same_packings_with_the_same_messages(tmp_path, tiny_packing,
                                                               tiny_scene):
    require_yade()
    for name, (path, msg) in _bad_packings(tmp_path, tiny_packing, tiny_scene).items():
        if name in ("radius", "count"):
            continue            # the same code path as 'outside' and 'overlap'; time
        out = tmp_path / f"yade_{name}"
        r = _run(_yade("--scene", SCENES / "tiny.toml", "--packing", path, "--out", out),
                 timeout=120)
        expected = None
        try:
            validate_packing(path, tiny_scene)
        except PackingError as exc:
            expected = str(exc)
        assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
        assert "Traceback" not in r.stderr
        assert expected in r.stderr and "nothing was simulated" in r.stderr, r.stderr
        assert not out.exists()


# --------------------------------------------------------------------------
# 6. a scene changed after a finished run is refused; make refits after a resume
# --------------------------------------------------------------------------

def _changed_scene(tmp_path):
    text = (SCENES / "tiny.toml").read_text().replace("young = 7e9", "young = 9e9")
    assert "young = 9e9" in text
    p = tmp_path / "tiny.toml"
    p.write_text(text)
    return p


def test_a_scene_changed_after_a_finished_run_is_refused(pma_run, tmp_path):
    scene = _changed_scene(tmp_path)
    h_old = json.loads((pma_run["out"] / "meta.json").read_text())["scene_hash"]
    h_new = scene_mod.load(scene).hash
    line = _one_line_error(_run(_pma_cmd(scene, pma_run["packing"], pma_run["out"])),
                           h_old, h_new, "the scene changed")
    assert "complete already" not in line
    # the same check wherever the record is read against the scene
    _one_line_error(_run([PY, "-m", "gma", "fit", pma_run["out"], "--scene", scene]),
                    h_old, h_new)
    with pytest.raises(RecordError, match="scene changed"):
        RecordWriter(pma_run["out"], "pma", scene_mod.load(scene), resume=True)
    from analysis.data import load_engine
    er = load_engine(pma_run["out"], "pma", scene_file=scene)
    assert er.record is None and any(h_new in p for p in er.problems)
    from gma.study import _check_record
    with pytest.raises(RecordError, match=h_new):
        _check_record(pma_run["out"], scene_mod.load(scene))


def _scene_with(tmp_path, name, section, line):
    """tiny.toml with ``line`` added to ``[section]`` (appended: TOML allows one table once,
    so the section must not exist yet, or the line goes at the end of the last one)."""
    text = (SCENES / "tiny.toml").read_text()
    if f"[{section}]" in text:
        head, tail = text.split(f"[{section}]", 1)
        text = f"{head}[{section}]\n{line}{tail}"
    else:
        text += f"\n[{section}]\n{line}\n"
    p = tmp_path / name
    p.write_text(text)
    return p


def test_the_other_engines_settings_do_not_invalidate_a_record(pma_run, tmp_path):
    """A gma.pma record depends on the common sections and [pma]: tuning YADE's damping in
    the scene keeps it valid (resume, fit, report); tuning [pma] or the physics does not."""
    yade_tuned = scene_mod.load(_scene_with(tmp_path, "yade.toml", "yade", "damping = 0.25"))
    base = scene_mod.load(SCENES / "tiny.toml")
    assert yade_tuned.hash != base.hash
    assert yade_tuned.engine_hash("pma") == base.engine_hash("pma")
    assert yade_tuned.engine_hash("yade") != base.engine_hash("yade")
    assert yade_tuned.common_hash == base.common_hash
    record.check_scene(pma_run["out"], yade_tuned)          # no error
    from analysis.data import load_engine
    tuned_file = tmp_path / "yade.toml"
    er = load_engine(pma_run["out"], "pma", scene_file=tuned_file)
    assert er.record is not None and not any("scene changed" in p for p in er.problems)
    pma_tuned = scene_mod.load(_scene_with(tmp_path, "pma.toml", "pma", "first_order = \"fire\""))
    assert pma_tuned.engine_hash("pma") != base.engine_hash("pma")
    assert pma_tuned.engine_hash("yade") == base.engine_hash("yade")
    with pytest.raises(RecordError, match="scene changed"):
        record.check_scene(pma_run["out"], pma_tuned)
    physics = scene_mod.load(_changed_scene(tmp_path))
    assert physics.common_hash != base.common_hash
    with pytest.raises(RecordError, match="scene changed"):
        record.check_scene(pma_run["out"], physics)
    # a stored scene that does not hash to the recorded hash is not trusted
    meta = json.loads((pma_run["out"] / "meta.json").read_text())
    forged = tmp_path / "forged"
    forged.mkdir()
    (forged / "meta.json").write_text(json.dumps(dict(meta, scene=pma_tuned.to_dict())))
    with pytest.raises(RecordError, match="scene changed"):
        record.check_scene(forged, pma_tuned)


@pytest.mark.yade
def test_yade_refuses_a_changed_scene_of_a_finished_run(pma_run, tmp_path):
    """A finished record (meta.json, complete) of the old scene, and YADE on the new one."""
    require_yade()
    scene = _changed_scene(tmp_path)
    run = tmp_path / "yade"
    w = RecordWriter(run, "yade", scene_mod.load(SCENES / "tiny.toml"))
    w.close()
    (run / "complete").touch()
    r = _run(_yade("--scene", scene, "--packing", pma_run["packing"], "--out", run), timeout=120)
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert "the scene changed" in r.stderr and scene_mod.load(scene).hash in r.stderr
    assert "complete already" not in r.stdout


def test_make_fit_depends_on_the_record_content(pma_run, tmp_path):
    run = tmp_path / "runs" / "tiny"
    shutil.copytree(pma_run["root"] / "tiny", run)
    # the record's files older than `complete`, as a finished run leaves them
    for p in (run / "pma").iterdir():
        if p.is_file():
            os.utime(p, (time.time() - 100, time.time() - 100))
    os.utime(run / "packing.npz", (time.time() - 200, time.time() - 200))
    make = ["make", "-s", "fit", "SCENE=tiny", "ENGINE=pma", f"RUN={run}"]
    # scenes/tiny.toml may be newer than this copy: tell make the record is up to date
    old = ["-o", str(run / "pma" / "complete")]
    r = _run(make + old)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (run / "pma" / "fit.csv").exists()
    assert _run(["make", "-q", "fit", "SCENE=tiny", "ENGINE=pma", f"RUN={run}"] + old
                ).returncode == 0
    # a resume rewrites steps.csv and probes.csv: fit.csv is stale now
    time.sleep(1.1)
    (run / "pma" / "steps.csv").touch()
    assert _run(["make", "-q", "fit", "SCENE=tiny", "ENGINE=pma", f"RUN={run}"] + old
                ).returncode == 1
    dry = _run(["make", "-n", "fit", "SCENE=tiny", "ENGINE=pma", f"RUN={run}"] + old).stdout
    assert "-m gma fit" in dry and "--scene scenes/tiny.toml" in dry


# --------------------------------------------------------------------------
# 7. a user's mistake: one line naming the path and what to do
# --------------------------------------------------------------------------

def test_a_scene_or_file_that_does_not_exist(tmp_path, tiny_packing):
    pk = _save(tmp_path, tiny_packing)
    _one_line_error(_run(_pma_cmd("nosuchscene", pk, tmp_path / "o")),
                    "scenes/nosuchscene.toml", "no such scene file")
    _one_line_error(_run([PY, "-m", "gma", "check-scene", "nosuchscene"]),
                    "scenes/nosuchscene.toml")
    _one_line_error(_run([PY, "-m", "gma", "packing", "nosuchscene", "--out", tmp_path / "p"]),
                    "scenes/nosuchscene.toml")
    _one_line_error(_run([PY, "-m", "analysis", "report", "nosuchscene", "--runs",
                          tmp_path / "runs", "--out", tmp_path / "rep"]),
                    "nosuchscene", "check the scene name")
    _one_line_error(_run(_pma_cmd(SCENES / "tiny.toml", tmp_path / "none.npz", tmp_path / "o")),
                    "none.npz", "make packing")
    _one_line_error(_run([PY, "-m", "gma", "fit", tmp_path / "nothing"]),
                    "nothing", "make compact")


def _as_user():
    """Commands run as this user; as root (CI), as nobody, since root ignores permissions."""
    if os.geteuid() != 0:
        return []
    if not shutil.which("setpriv"):
        pytest.skip("root without setpriv: permissions cannot be tested")
    return ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]


@pytest.fixture
def readonly_root():
    """A directory others may read but not write (permissions 0755 of another owner, or
    0555 of this one)."""
    d = Path(tempfile.mkdtemp(prefix="gma_ro_"))
    os.chmod(d, 0o755)
    yield d
    for p in [d, *d.rglob("*")]:
        os.chmod(p, 0o755)
    shutil.rmtree(d, ignore_errors=True)


def _lock_down(path: Path):
    mode = 0o555 if os.geteuid() != 0 else 0o755
    for p in [path, *path.rglob("*")]:
        os.chmod(p, mode if p.is_dir() else 0o644)


def test_permissions_on_runs_and_reports(pma_run, readonly_root, tiny_packing):
    who = _as_user()
    runs = readonly_root / "runs"
    shutil.copytree(pma_run["root"], runs)
    (runs / "tiny" / "pma" / "fit.csv").unlink(missing_ok=True)
    reports = readonly_root / "reports"
    reports.mkdir()
    _lock_down(readonly_root)
    pk = runs / "tiny" / "packing.npz"
    env = _env()
    cache = Path(tempfile.mkdtemp(prefix="gma_numba_"))     # numba's cache=True needs one
    os.chmod(cache, 0o777)
    env.update(NUMBA_CACHE_DIR=str(cache), MPLCONFIGDIR=str(cache), HOME=str(cache))
    # a new run under a runs/ one cannot write
    line = _one_line_error(_run(who + _pma_cmd(SCENES / "tiny.toml", pk, runs / "new" / "pma"),
                                env=env), runs / "new", "permission denied")
    assert "chmod" in line
    # a fit into a record one cannot write
    _one_line_error(_run(who + [PY, "-m", "gma", "fit", runs / "tiny" / "pma"], env=env),
                    "permission denied", runs / "tiny" / "pma")
    # a report into a reports/ one cannot write
    _one_line_error(_run(who + [PY, "-m", "analysis", "report", "tiny", "--runs", runs, "--out",
                                reports], env=env), reports, "permission denied")
    # a packing one cannot write
    _one_line_error(_run(who + [PY, "-m", "gma", "packing", "tiny", "--out",
                                runs / "x" / "packing.npz"], env=env), runs / "x",
                    "permission denied")
    shutil.rmtree(cache, ignore_errors=True)


@pytest.mark.yade
def test_yade_user_mistakes_get_one_line(tmp_path, readonly_root, tiny_packing):
    require_yade()
    pk = _save(tmp_path, tiny_packing)
    r = _run(_yade("--scene", tmp_path / "nosuch.toml", "--packing", pk, "--out", tmp_path / "o"),
             timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "nosuch.toml: no such scene file" in r.stderr
    r = _run(_yade("--scene", SCENES / "tiny.toml", "--packing", tmp_path / "none.npz", "--out",
                   tmp_path / "o"), timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "none.npz: no packing" in r.stderr
    who = _as_user()
    shutil.copy(pk, readonly_root / "packing.npz")
    _lock_down(readonly_root)
    r = _run(who + [str(c) for c in _yade("--scene", SCENES / "tiny.toml", "--packing",
                                          readonly_root / "packing.npz", "--out",
                                          readonly_root / "runs" / "yade")],
             timeout=120, cwd=readonly_root if who else REPO)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stdout[-2000:] + r.stderr[-2000:]
    assert "permission denied" in r.stderr and str(readonly_root / "runs") in r.stderr
