"""Axisymmetric strain paths (loading.lateral_ratio) and the periodic container
(loading.container = "periodic") in gma.pma, and the state-function analysis over paths."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from gma import scene as scene_mod
from gma.compaction import loading_path
from gma.packing import packing_for_scene
from gma import paths
from gma.conventions import ORTHO9
from gma.pma import driver

from conftest import REPO, SCENES, require_yade

TINY_PROBES = [0.18, 0.21, 0.24, 0.27, 0.30]     # eps33 of the die (r = 0)


def tiny_base():
    """tiny with five probe points (the state functions need four or more per path)."""
    base = scene_mod.load(SCENES / "tiny.toml")
    return base.with_changes(scene={"name": "tinyp"}, loading={"probe_eps33": TINY_PROBES})


def path_scene(r: float, container: str = "walls", count: int | None = None):
    return paths.member_scene(tiny_base(), r, container, count)


def test_same_volume_strain_and_members():
    for e in (0.0, 0.05, 0.3):
        assert paths.same_volume_strain(e, 0.0) == pytest.approx(e, abs=1e-6)
        assert paths.same_volume_strain(e, 1.0) == pytest.approx(1 - (1 - e) ** (1 / 3), abs=1e-6)
    e = paths.same_volume_strain(0.2, 0.5)
    assert (1 - 0.5 * e) ** 2 * (1 - e) == pytest.approx(0.8, abs=3e-6)
    with pytest.raises(ValueError, match="monotonically"):
        paths.same_volume_strain(0.2, -0.8)
    base = tiny_base()
    m = dict(paths.members(base, [0.0, 1.0], ["walls", "periodic"], [300]))
    assert list(m) == ["tinyp-r0-walls", "tinyp-r0-periodic", "tinyp-r1-walls",
                       "tinyp-r1-periodic", "tinyp-r0-walls-n300", "tinyp-r0-periodic-n300"]
    r1 = m["tinyp-r1-periodic"]
    assert r1.loading.container == "periodic" and r1.pma.probes == "hessian"
    # the same volumes at the probe points, on as many steps as the base
    V = lambda sc, e: (1 - sc.loading.lateral_ratio * e) ** 2 * (1 - e)
    for e0, e1 in zip(base.loading.probe_eps33, r1.loading.probe_eps33):
        assert V(r1, e1) == pytest.approx(1 - e0, abs=3e-6)
    assert m["tinyp-r0-walls"].hash != base.hash          # hessian probes: another record
    assert m["tinyp-r0-walls-n300"].particles.count == 300
    # other seeds: the die's pair at every size, named by seed; the base seed's names unchanged
    ms = dict(paths.members(base, [0.0], ["walls", "periodic"], [300], seeds=[1, 2]))
    assert list(ms) == ["tinyp-r0-walls", "tinyp-r0-periodic", "tinyp-r0-walls-n300",
                        "tinyp-r0-periodic-n300", "tinyp-r0-walls-seed2",
                        "tinyp-r0-periodic-seed2", "tinyp-r0-walls-seed2-n300",
                        "tinyp-r0-periodic-seed2-n300"]
    assert ms["tinyp-r0-periodic-seed2-n300"].particles.seed == 2
    assert ms["tinyp-r0-walls"].hash == m["tinyp-r0-walls"].hash


def _make(root, sc, pk):
    d = root / "runs" / sc.name / "pma"
    driver.compact(sc, pk, d, log=lambda line: None)
    fit = subprocess.run([sys.executable, "-m", "gma", "fit", str(d)], cwd=REPO,
                         capture_output=True, text=True)
    assert fit.returncode == 0, fit.stderr[-2000:]
    return d


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    """pma records (exact tangent) of tiny on r = 0, 0.5, 1 with walls and r = 0 periodic, from
    one packing: <root>/runs/<name>/pma/ with fit.csv."""
    root = tmp_path_factory.mktemp("paths")
    pk = root / "packing.npz"
    packing_for_scene(scene_mod.load(SCENES / "tiny.toml")).save(pk)
    return root, {(r, c): _make(root, path_scene(r, c), pk)
                  for r, c in ((0.0, "walls"), (0.5, "walls"), (1.0, "walls"), (0.0, "periodic"))}


ISO_N = 500     # at 150 spheres the sample noise of C is as large as the die's anisotropy


@pytest.fixture(scope="module")
def iso_records(tmp_path_factory):
    """500 spheres (seed 1): r = 1 in both containers and the die, the same densities."""
    root = tmp_path_factory.mktemp("iso")
    out = {}
    for r, c in ((1.0, "periodic"), (1.0, "walls"), (0.0, "walls")):
        sc = path_scene(r, c, ISO_N)
        pk = root / "packing.npz"
        if not pk.exists():
            packing_for_scene(sc).save(pk)
        out[(r, c)] = _make(root, sc, pk)
    return out


def test_lateral_ratio_zero_in_walls_is_the_die_scene():
    base = scene_mod.load(SCENES / "tiny.toml")
    explicit = base.with_changes(loading={"lateral_ratio": 0.0, "container": "walls"})
    assert explicit.hash == base.hash          # the same record, not a new experiment
    a, b = loading_path(base), loading_path(explicit)
    for e in (0.0, 0.1, 0.3):
        np.testing.assert_array_equal(a.box(e).A, b.box(e).A)
    r1 = loading_path(base.with_changes(loading={"lateral_ratio": 1.0}))
    np.testing.assert_allclose(np.diag(r1.box(0.1).A), np.array(base.box0) * 0.9, rtol=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize("container", ["walls", "periodic"])
def test_isotropic_path_keeps_C11_equal_C33_within_the_symmetry_defect(iso_records, container):
    """On r = 1 the packing stays isotropic: C33 - (C11 + C22)/2 is sample noise, of the size
    the record's own transverse-isotropy defect estimates (fit.csv sd_C, uncertainty_source
    symmetry_defect).  That estimate is off the seed sd by a factor 0.7-2.0 (docs/statistics.md),
    so the rms z over the probe points may reach 2 under isotropy; 2.5 is the bound.  Measured
    at 500 spheres, seeds 1-3: rms z 0.23-1.59 on r = 1."""
    fit = pd.read_csv(iso_records[(1.0, container)] / "fit.csv")
    assert len(fit) == len(TINY_PROBES) and (fit["uncertainty_source"] == "symmetry_defect").all()
    d = fit["C33"] - 0.5 * (fit["C11"] + fit["C22"])
    sd = np.sqrt(fit["sd_C33"] ** 2 + 0.25 * (fit["sd_C11"] ** 2 + fit["sd_C22"] ** 2))
    z = (d / sd).to_numpy()
    assert float(np.sqrt(np.mean(z ** 2))) <= 2.5, z


@pytest.mark.slow
def test_the_lateral_ratio_reaches_the_box_and_the_stress(iso_records):
    """The recorded box follows the path, and the stress is isotropic on r = 1 (sigma11/sigma33
    0.96-1.10 measured at 500 spheres, seeds 1-3) where the die's lateral stress ratio is
    0.80-0.87."""
    for (r, c), run in iso_records.items():
        steps = pd.read_csv(run / "steps.csv")
        s0 = steps.iloc[0]
        for _, row in steps.iterrows():
            lat = 1 - r * row["eps33"]
            assert row["lx"] == pytest.approx(s0["lx"] * lat, rel=1e-12)
            assert row["ly"] == pytest.approx(s0["ly"] * lat, rel=1e-12)
            assert row["lz"] == pytest.approx(s0["lz"] * (1 - row["eps33"]), rel=1e-12)
        last = steps.iloc[-1]
        k1, k2 = last["sigma11"] / last["sigma33"], last["sigma22"] / last["sigma33"]
        if r == 1.0:
            assert 0.85 < k1 < 1.15 and 0.85 < k2 < 1.15, (c, k1, k2)
        else:
            assert k1 < 0.92 and k2 < 0.92, (c, k1, k2)


def test_periodic_record_names_its_container_and_has_no_wall(records):
    import json
    _, d = records
    for r in (0.0,):
        run = d[(r, "periodic")]
        meta = json.loads((run / "meta.json").read_text())
        assert meta["effects"] == ["hertz_normal_contact", "periodic_cell"]
        assert meta["container"] == "periodic"
        assert meta["scene"]["loading"]["container"] == "periodic"
        assert "periodic_exact_tangent" in meta["engines_used"]
        steps = pd.read_csv(run / "steps.csv")
        assert (steps["n_wall_contacts"] == 0).all()
        assert set(steps["state"]) <= {"unjammed", "jammed"}      # every step classified
        last = steps.iloc[-1]
        with np.load(run / "contacts" / f"step_{int(last['step']):04d}.npz") as z:
            assert not z["is_wall"].any()
            np.testing.assert_array_equal(np.diag(z["cell"]), [last["lx"], last["ly"], last["lz"]])
            C = z["C_hessian"]
        # the normal stiffnesses are positive; C as a whole need not be positive definite
        # under the prestress of a strain-controlled path (one sample of tiny's periodic die
        # ends with an eigenvalue of -4 % of the largest)
        assert np.all(np.diag(C)[:3] > 0) and np.all(np.isfinite(C))
        walled = json.loads((d[(r, "walls")] / "meta.json").read_text())
        assert walled["effects"] == ["hertz_normal_contact", "rigid_frictionless_walls"]


def test_periodic_engine_refuses_what_it_does_not_simulate(tmp_path):
    sc = path_scene(0.0, "periodic").with_changes(probes={"shear_mode": "slide"})
    with pytest.raises(ValueError, match=r"probes.shear_mode = 'slide'.*tilt"):
        driver.make_engine(sc, np.full(sc.particles.count, sc.particles.radius))


def test_relaxed_cell_probes_give_the_exact_cell_tangent(tmp_path):
    """pma.probes = "both" in a periodic cell: the relaxed probes as cell deformations
    (central, h = 1e-4) against the exact tangent of the same state, fitted by gma fit: at a
    point where no probe changes the contacts, every component within 0.5 %; a probe that
    makes or breaks a contact is flagged.  Measured on tiny's die path, one sample of it: at
    eps33 = 0.30 every component within 0.08 %; at 0.25, where contacts change within the
    probes, the normal components within 2.6 % and C44 5 % off (an earlier sample: 0.33 % and
    30 %)."""
    sc = path_scene(0.0, "periodic").with_changes(pma={"probes": "both"},
                                                  loading={"probe_eps33": [0.25, 0.30]})
    pk = tmp_path / "packing.npz"
    packing_for_scene(sc).save(pk)
    out = tmp_path / sc.name / "pma"
    driver.compact(sc, pk, out, log=lambda line: None)
    from gma.fitrun import fit_run_dir
    assert fit_run_dir(out) == 0
    fit = pd.read_csv(out / "fit.csv").set_index("eps33")
    tangent = pd.read_csv(out / "tangent.csv").set_index("eps33")
    probes = pd.read_csv(out / "probes.csv")
    assert len(probes) == 2 * 18 and probes["volume"].nunique() > 2
    rel = {e: {k: fit.loc[e, k] / tangent.loc[e, f"hess_{k}"] - 1 for k in ORTHO9}
           for e in (0.25, 0.30)}
    # where no probe of a point is flagged (nonsmooth: more than 10 % off the Hessian's
    # prediction; rearranged), the probes are the tangent's difference quotients: every
    # component within 0.5 %; a flagged probe has made or broken a contact
    flagged = probes["flag"].fillna("").str.contains("nonsmooth|rearranged")
    bad = set(probes.loc[flagged, "step"])
    smooth = [e for e in (0.25, 0.30) if int(tangent.loc[e, "step"]) not in bad]
    assert smooth, probes.loc[flagged, ["step", "probe", "flag"]]
    for e in smooth:
        assert max(abs(v) for v in rel[e].values()) < 0.005, (e, rel[e])
    assert (probes.loc[flagged, "contacts_changed"] > 0).all()


@pytest.mark.yade
@pytest.mark.slow
def test_yade_in_a_periodic_cell_agrees_with_the_exact_cell_tangent(tmp_path):
    """YADE's periodic Cell (yadelib.PeriodicSim) on tiny's die path: no walls, the cell follows
    the path, every recorded state has gma.pma's periodic energy and virial stress (the same
    positions and cell: round-off only), and the relaxed probes as cell deformations give the
    exact cell tangent of gma.pma at the same state (gma crosscheck) wherever no probe
    rearranged the packing.  Measured on one sample of the path: energies equal to 2e-15; at
    eps33 = 0.30 every component within 0.01 %, at 0.25 within 0.9 % (C55), at 0.20 the shear
    components 4-9 % off (C44 is 4 % of C11 there, near jamming) and the normal ones within
    0.1 %; on another, a probe at 0.30 rearranged the packing (flagged) and 0.25 agreed to
    0.002 %."""
    require_yade()
    from gma.pma.kernel import Law
    from gma.pma.periodic import PeriodicSystem
    sc = path_scene(0.0, "periodic").with_changes(scene={"name": "tinyper"},
                                                  loading={"probe_eps33": [0.25, 0.30]})
    root = tmp_path / "tinyper"
    root.mkdir()
    sp = root / "scene.toml"
    sp.write_text(scene_mod.to_toml(sc))
    pk = root / "packing.npz"
    packing_for_scene(sc).save(pk)
    out = root / "yade"
    r = subprocess.run(["yade", "-n", "-x", "-j1", str(REPO / "yade_scripts" / "compact.py"),
                        "--scene", str(sp), "--packing", str(pk), "--out", str(out),
                        "--threads", "1"], cwd=REPO, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    import json
    meta = json.loads((out / "meta.json").read_text())
    assert meta["container"] == "periodic" and "wall_thickness" not in meta
    assert meta["effects"] == ["hertz_normal_contact", "periodic_cell"]
    assert not any("Box" in f for f in meta["functors"])
    steps = pd.read_csv(out / "steps.csv")
    assert (steps["n_wall_contacts"] == 0).all() and (steps["energy_pw"] == 0).all()
    path = loading_path(sc)
    law = Law.from_scene(sc)
    for f in sorted((out / "contacts").glob("step_*.npz")):
        k = int(f.stem.split("_")[1])
        row = steps.set_index("step").loc[k]
        with np.load(f) as z:
            np.testing.assert_array_equal(z["cell"], path.box_of_step(k).A)
            system = PeriodicSystem(z["radii"], law.n_pp, z["cell"])
            m = system.measure(z["positions"])
        assert m["energy"] == pytest.approx(row["energy"], rel=1e-12), k
        assert m["sigma"][2, 2] == pytest.approx(row["sigma33"], rel=1e-9), k
        assert m["sigma"][0, 0] == pytest.approx(row["sigma11"], rel=1e-9), k
    for cmd in (["fit"], ["crosscheck"]):
        rr = subprocess.run([sys.executable, "-m", "gma", *cmd, str(out)], cwd=REPO,
                            capture_output=True, text=True)
        assert rr.returncode == 0, rr.stderr[-2000:]
    check = pd.read_csv(out / "tangent_check.csv").set_index("eps33")
    # a point where a probe relaxation rearranged the packing is flagged and is no test of the
    # probe method; at the others every component agrees (measured: 0.002 % at eps33 = 0.25
    # on one sample of the path, where another had 0.9 %, C55)
    rearranged = check["probe_flags"].fillna("").str.contains("rearrangement")
    clean = [e for e in (0.25, 0.30) if not rearranged[e]]
    assert clean, check["probe_flags"]
    for e in clean:
        assert check.loc[e, "max_rel"] < 0.01, (e, check.loc[e, "max_rel"])


def test_paths_study_report(records, tmp_path):
    """analysis paths-study over the members: paths, boundary effect, state functions and the
    prediction, with their tables and figures."""
    root, d = records
    base = tmp_path / "tinyp.toml"
    base.write_text(scene_mod.to_toml(tiny_base()))
    r = subprocess.run([sys.executable, "-m", "analysis", "paths-study", str(base), "--ratios",
                        "0 0.5 1", "--containers", "walls periodic", "--runs", str(root / "runs"),
                        "--out", str(tmp_path)], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    # the periodic r = 0.5 and r = 1 members were not run: named, not an error
    assert "missing: tinyp-r0.5-periodic" in r.stdout and "missing: tinyp-r1-periodic" in r.stdout
    out = tmp_path / "tinyp-paths"
    md = (out / "paths.md").read_text()
    for h in ("## Paths", "## Boundary effect", "## State functions and prediction (walls)",
              "## Out-of-sample prediction"):
        assert h in md, h
    assert "State functions and prediction (periodic)" not in md     # one periodic path only
    bt = pd.read_csv(out / "paths_boundary.csv")
    assert set(bt["lateral_ratio"]) == {0.0} and len(bt) == len(TINY_PROBES)
    col = pd.read_csv(out / "walls" / "paths_collapse.csv")
    assert set(col["param"]) == {"Kn", "Ks", "a20", "a40", "a20p"}
    assert (col["pooled_rms"] > 0).all() and np.isfinite(col["ratio"]).all()
    pred = pd.read_csv(out / "walls" / "paths_prediction.csv")
    assert list(pred["path"]) == [f"tinyp-r{r:g}-walls" for r in (0.0, 0.5, 1.0)]
    for f in ("walls/paths_collapse.png", "walls/paths_prediction.png"):
        assert (out / f).stat().st_size > 10_000


@pytest.mark.yade
@pytest.mark.slow
def test_yade_moves_the_lateral_walls_on_the_isotropic_path(tmp_path):
    """YADE on r = 1 (tiny, a short path past jamming): the walls follow the loading path's box
    and the stress is isotropic within the packing's scatter."""
    require_yade()
    base = scene_mod.load(SCENES / "tiny.toml")
    sc = base.with_changes(scene={"name": "tiny-r1"},
                           loading={"lateral_ratio": 1.0, "final_eps33": 0.1, "increment": 0.02,
                                    "probe_eps33": [0.1]})
    sp = tmp_path / "r1.toml"
    sp.write_text(scene_mod.to_toml(sc))
    pk = tmp_path / "packing.npz"
    packing_for_scene(sc).save(pk)
    out = tmp_path / "yade"
    r = subprocess.run(["yade", "-n", "-x", "-j1", str(REPO / "yade_scripts" / "compact.py"),
                        "--scene", str(sp), "--packing", str(pk), "--out", str(out),
                        "--threads", "1"], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    steps = pd.read_csv(out / "steps.csv")
    lp = loading_path(sc)
    for _, row in steps.iterrows():
        A = lp.box(float(row["eps33"])).A
        assert (row["lx"], row["ly"], row["lz"]) == pytest.approx(tuple(np.diag(A)), rel=1e-12)
    last = steps.iloc[-1]
    assert last["state"] == "jammed"
    k = last["sigma11"] / last["sigma33"], last["sigma22"] / last["sigma33"]
    # measured 0.99 and 0.94 here; gma.pma at 500 spheres: 0.96-1.10 on r = 1, 0.80-0.87 on
    # the die (r = 0), so the bounds tell the paths apart
    assert all(0.88 < v < 1.12 for v in k), k
