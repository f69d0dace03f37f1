"""Shear-probe modes (issue 8): 'tilt' and 'slide' give the same normal components, 'slide'
measures (almost) no shear stiffness, the derived slide record fits, and the shear
sensitivity study recovers known parameters on a synthetic record."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pandas as pd
import pytest

from gma import geometry, model, shearmodes, sensitivity
from gma.conventions import ORTHO9, PROBE_SETS, VOIGT_INDEX
from gma.fit import PARAM_NAMES
from gma.fitrun import fit_record
from gma.probes import DEFAULT_ENERGY_NOISE, stiffness_from_probes
from gma.record import read_record
from gma.pma import driver, kernel
from gma.pma.system import System

from conftest import REPO, SCENES, require_yade

NORMAL = ("C11", "C22", "C33", "C12", "C13", "C23")
SHEAR = ("C44", "C55", "C66")
# Slide-mode shear components.  The exact slide tangent is zero (shearmodes docstring);
# relaxed probes return to the equilibrium, so the measured ones are the energies' noise
# propagated through the probe estimator: bounded by NOISE_SDS standard deviations of the
# estimate's noise part (gma.probes) at each engine's documented energy noise
# (docs/notes_fit.md: the Newton solver ~1e-15 of E0, YADE's dynamic relaxation at most 1e-10,
# DEFAULT_ENERGY_NOISE).  Measured on tiny: pma 0.1-0.3 sd (|C| / C44_tilt 2e-10..1e-9),
# YADE 0.02-0.08 sd (6e-7..3e-6); a wrong sign, factor or mode gives order C44.
ENERGY_NOISE = {"pma": 1e-15, "yade": DEFAULT_ENERGY_NOISE}
NOISE_SDS = 5.0
# The exact slide tangent's shear over tilt C44: round-off, 1e-15 measured.
TANGENT_FRACTION = 1e-9


@pytest.fixture(scope="module")
def tiny_records(tiny_scene, tiny_packing, tmp_path_factory):
    """A tiny gma.pma record (tilt, the scene's) and the slide record derived from it."""
    root = tmp_path_factory.mktemp("shear_modes")
    pk = root / "packing.npz"
    tiny_packing.save(pk)
    tilt = root / "tiny" / "pma"
    driver.compact(tiny_scene, pk, tilt, log=lambda line: None)
    slide = shearmodes.derive(tilt, log=lambda line: None)
    return tilt, slide


def _measured(run_dir):
    return fit_record(read_record(run_dir)).set_index("step")


def _noise_bound(run_dir, step):
    """SHEAR -> NOISE_SDS x the noise sd (Pa) of the probe estimate at ``step`` of a record,
    at the documented energy noise of its engine."""
    rec = read_record(run_dir)
    rows = rec.probes[rec.probes["step"] == step].to_dict("records")
    st = rec.steps[rec.steps["step"] == step].iloc[0]
    res = stiffness_from_probes(rows, float(st["energy"]), float(st["volume"]),
                                energy_noise=ENERGY_NOISE[rec.meta["engine"]])
    return {c: NOISE_SDS * res.error_parts["noise"][c] for c in SHEAR}


def test_derived_record_is_a_complete_slide_record(tiny_records, tiny_scene):
    tilt, slide = tiny_records
    assert slide == tilt.parent.parent / "tiny-slide" / "pma"
    assert (slide / "complete").exists()
    rec = read_record(slide)
    meta = rec.meta
    assert meta["scene"]["probes"]["shear_mode"] == "slide"
    sc = shearmodes.mode_scene(tiny_scene, "slide")
    assert meta["scene_hash"] == sc.hash and meta["scene_name"] == "tiny-slide"
    d = meta["derived_from"]
    assert d["from_shear_mode"] == "tilt" and d["recomputed_probes"] == ["23", "13", "12"]
    src = read_record(tilt)
    pd.testing.assert_frame_equal(rec.steps, src.steps)
    assert len(rec.probes) == len(src.probes)
    assert rec.contact_steps() == src.contact_steps()
    # the scene's TOML text reloads to the same scene
    from gma.scene import from_dict
    import tomllib
    assert from_dict(tomllib.loads(shearmodes.scene_toml(sc))).hash == sc.hash
    # deriving again is a no-op
    assert shearmodes.derive(tilt, log=lambda line: None) == slide


def test_normal_components_identical_in_both_modes(tiny_records, tiny_scene):
    """Relaxed normal probes in slide mode equal the tilt record's rows (same maps, same
    deterministic relaxation), and so do the normal blocks of the two exact tangents."""
    tilt, slide = tiny_records
    names = [n for n, _ in PROBE_SETS[tiny_scene.probes.set] if n not in ("23", "13", "12")]
    src = read_record(tilt)
    sc_slide = shearmodes.mode_scene(tiny_scene, "slide")
    for k in tiny_scene.probe_steps():
        rows, tan_s, _ = shearmodes.pma_shear_probes(tilt, k, sc_slide, names)
        ref = src.probes[src.probes["step"] == k].set_index(["probe", "sign"])
        for r in rows:
            assert r["energy"] == pytest.approx(float(ref.loc[(r["probe"], r["sign"]), "energy"]),
                                                rel=1e-12)
        _, tan_t, _ = shearmodes.pma_shear_probes(tilt, k, tiny_scene, [])
        np.testing.assert_allclose(tan_s.hessian[:3, :3], tan_t.hessian[:3, :3], rtol=1e-9)
    a, b = _measured(tilt), _measured(slide)
    for c in NORMAL:
        np.testing.assert_allclose(b[c], a[c], rtol=1e-12)


def test_slide_measures_almost_no_shear_stiffness(tiny_records, tiny_scene):
    tilt, slide = tiny_records
    a, b = _measured(tilt), _measured(slide)
    # points whose shear probes rearranged the packing are left out: there tilting does not
    # meet resistance (tiny at eps33 = 0.25 on the path of the own L-BFGS: the exact Hessian
    # C66 is itself -1.0e7 Pa against C44 = 8.4e7 Pa, a stable state next to a shear
    # instability; the fit flags it)
    stable = ~a["flags"].fillna("").str.contains("rearranged")
    jammed = a.index[(a["C44"] > 0) & stable]
    assert len(jammed) >= 2
    for k in jammed:
        ref = float(a.loc[k, "C44"])
        assert min(float(a.loc[k, c]) for c in SHEAR) > 0.1 * ref     # tilt resists shear
        bound = _noise_bound(slide, k)
        for c in SHEAR:
            assert abs(float(b.loc[k, c])) < bound[c], (k, c, b.loc[k, c], bound[c], ref)
            assert bound[c] < 1e-6 * ref           # the bound is the noise, not a fraction
    # the exact slide tangent (tangent.csv of the derived record): zero shear, no coupling
    tt = {int(r["step"]): r for r in driver.read_tangent(tilt / "tangent.csv")}
    ts = {int(r["step"]): r for r in driver.read_tangent(slide / "tangent.csv")}
    for k in jammed:
        ref = tt[k]["hess_C44"]
        for c in ("C44", "C55", "C66", "C14", "C15", "C16", "C34", "C36", "C45"):
            assert abs(ts[k]["hess_" + c]) < TANGENT_FRACTION * ref, (k, c)
        for c in ("C11", "C33", "C12", "C13"):
            assert ts[k]["hess_" + c] == pytest.approx(tt[k]["hess_" + c], rel=1e-9)


def test_slide_tangent_matches_slide_probe_relaxations_off_equilibrium_walls(tiny_records,
                                                                             tiny_scene):
    """The slide tangent against relaxed probes of a general (normal + shear) increment:
    the shear part of the increment adds nothing to the relaxed energy in slide mode."""
    tilt, _ = tiny_records
    k = tiny_scene.probe_steps()[-1]
    sc = tiny_scene
    with np.load(tilt / "contacts" / f"step_{k:04d}.npz") as z:
        radii, eps = np.array(z["radii"]), float(z["eps33"])
    x = driver.load_checkpoint(tilt / "state" / f"step_{k:04d}.npz")
    A, c, pts, nrm = driver.compaction_die(sc.box0, eps)
    law = kernel.Law.from_scene(sc)
    s = System(radii, law, pts, nrm, c)
    E0 = sum(kernel.energies(s.contacts(x), law))

    def relaxed(de):
        A2, c2, x2 = geometry.deform(A, c, x, np.array(de), "slide")
        s.set_walls(*geometry.walls(A2, c2), c2)
        r = s.relax(x2, 1e-10)
        s.set_walls(pts, nrm, c)
        return sum(kernel.energies(s.contacts(r.x.reshape(-1, 3)), law))

    h = 1e-5
    pure = np.diag([0.0, 0.0, h])
    mixed = pure + h * np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]]) * 0.7
    e_pure, e_mixed = relaxed(pure) - E0, relaxed(mixed) - E0
    assert e_mixed == pytest.approx(e_pure, rel=1e-6)


def _synthetic_table(params_list):
    rows = []
    for k, p in enumerate(params_list):
        C = model.stiffness(model.TIParams(*p))
        row = {"step": 10 * (k + 1), "eps33": 0.1 * (k + 1), "flags": ""}
        row.update({c: float(C[VOIGT_INDEX[c]]) for c in ORTHO9})
        rows.append(row)
    return pd.DataFrame(rows)


def test_sensitivity_on_a_synthetic_record_with_known_parameters():
    known = [(1e9, 2e8, -0.3, 0.4, 0.3), (2e9, 5e8, 0.2, -0.2, 0.5)]
    table = sensitivity.study(_synthetic_table(known))
    assert len(table) == len(known) * len(sensitivity.FACTORS)
    assert list(table["factor"].unique()) == list(sensitivity.FACTORS)
    for (step, g), p in zip(table.groupby("step"), known):
        one = g[g["factor"] == 1.0].iloc[0]
        for name, v in zip(PARAM_NAMES, p):
            assert one[name] == pytest.approx(v, rel=1e-5, abs=1e-6), (step, name)
        assert one["max_err"] < 1e-6
        base = g[g["factor"] == 1.0].iloc[0]
        for _, r in g.iterrows():
            for c in sensitivity.SHEAR:
                assert r[c] == pytest.approx(r["factor"] * base[c], rel=1e-12)
        # a weaker shear stiffness cannot be fitted as well: the error grows as s falls
        errs = g.sort_values("factor", ascending=False)["max_err"].to_numpy()
        assert errs[-1] > 0.1 and errs[-1] >= errs[0]


@pytest.mark.yade
def test_yade_slide_record_from_a_tiny_checkpoint(tmp_path, tiny_scene, tiny_packing):
    """YADE: a short tiny run (one probe point at eps33 = 0.1, jammed), the slide record
    derived from it through yade_scripts/probe.py, and probe.py's normal probe 33 in slide
    mode against the record's tilt rows."""
    yade = require_yade()
    pk = tmp_path / "packing.npz"
    tiny_packing.save(pk)
    sc = tiny_scene.with_changes(loading={"final_eps33": 0.1, "increment": 0.025,
                                          "probe_eps33": [0.1]}, yade={"max_steps": 20000})
    scene_path = tmp_path / "tiny.toml"
    scene_path.write_text(shearmodes.scene_toml(sc))
    tilt = tmp_path / "tiny" / "yade"
    subprocess.run([yade, "-n", "-x", str(REPO / "yade_scripts" / "compact.py"), "--scene",
                    str(scene_path), "--packing", str(pk), "--out", str(tilt)], cwd=REPO,
                   check=True, capture_output=True, timeout=600)
    slide = shearmodes.derive(tilt, yade=yade, log=lambda line: None)
    a, b = _measured(tilt), _measured(slide)
    k = sc.probe_steps()[0]
    for c in NORMAL:
        assert b.loc[k, c] == pytest.approx(a.loc[k, c], rel=1e-12)
    ref = float(a.loc[k, "C44"])
    assert ref > 0
    bound = _noise_bound(slide, k)
    for c in SHEAR:
        assert abs(float(b.loc[k, c])) < bound[c], (c, b.loc[k, c], bound[c], ref)
        assert bound[c] < 1e-3 * ref
    # the normal probe itself, run again in slide mode, repeats the tilt record's rows
    out = tmp_path / "slide33.json"
    subprocess.run([yade, "-n", "-x", str(REPO / "yade_scripts" / "probe.py"), "--scene",
                    str(scene_path), "--state", str(tilt / "state" / f"step_{k:04d}.yade.gz"),
                    "--out", str(out), "--probes", "33", "--shear-mode", "slide", "--quiet"],
                   cwd=REPO, check=True, capture_output=True, timeout=600)
    rows = json.loads(out.read_text())["rows"]
    rec = read_record(tilt).probes.set_index(["probe", "sign"])
    for r in rows:
        assert r["energy"] == pytest.approx(float(rec.loc[("33", r["sign"]), "energy"]), rel=1e-12)


def test_report_section_compares_both_modes(tiny_records, tmp_path):
    """analysis.shear_modes on the tiny records: figures, the claims per mode (slide: shear
    near zero holds; tilt: it does not), the contacts next to both fits, the sensitivity."""
    from analysis.report import Doc
    from analysis import shear_modes as sm
    from gma.fitrun import fit_run_dir

    tilt, slide = tiny_records
    for d in (tilt, slide):
        if not (d / "fit.csv").exists():
            fit_run_dir(d)
    sensitivity.study_run_dir(tilt)
    doc = Doc()
    figs = sm.section(doc, "tiny", [tilt.parent.parent], tmp_path)
    assert set(figs) == {"shear_modes", "shear_sensitivity"}
    assert all(p.exists() for p in figs.values())
    found = sm.load("tiny", [tilt.parent.parent])
    rows = {name: out for name, _, out in sm.claim_rows(found)}
    shear = rows["shear stiffness very close to zero"]
    assert shear[("pma", "slide")].verdict == "holds"
    assert shear[("pma", "tilt")].verdict == "does not hold"
    agr = {(e, m): d for e, m, d, _ in sm.micro_agreement(found)}
    assert set(agr[("pma", "tilt")]) == {"a20", "a40", "a20p"}
    text = str(doc.blocks)
    assert "Which mode reproduces which claim" in text and "closer:" in text
