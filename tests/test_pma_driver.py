"""gma.pma driver: the run record of the tiny scene, probes against the Hessian
tangent, resume after SIGKILL mid-probe, divergence, the unjammed start."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gma import geometry, hertz
from gma.conventions import PROBE_SETS
from gma.record import CONTACT_KEYS, PROBE_COLUMNS, STEP_COLUMNS, STEP_EXTRA_COLUMNS, read_record
from gma.pma import driver, kernel
from gma.pma.system import System

from hertz_sum import affine_energy, hertz_energy, voigt_tensor

REPO = Path(__file__).resolve().parent.parent
# Probe C (central differences, h = 1e-4) against the exact Hessian tangent: the
# difference is O(h^2) (measured 1e-6..1e-4) where no contact is made or broken
# within +/- h; the bound is 0.1 %.
PROBE_VS_HESSIAN = 1e-3
# Equal runs (resumed vs uninterrupted): the computation is deterministic, so
# the agreement is to round-off; 1e-9 relative is the relaxation tolerance.
RESUME_RTOL = 1e-9
# The recorded energies against the brute-force Hertz sum over the checkpointed positions
# (tests/hertz_sum.py): the same terms summed in another order, measured 1e-14 at most on
# tiny; 1e-12 leaves a factor 100 for longer sums.  States below the unjammed floor
# (gma.geometry) carry energies of 1e-18 J, compared absolutely against that floor.
SUM_RTOL = 1e-12
# C_affine against the central second difference of the brute-force energy under the affine
# map of box and particles (no relaxation) at h = AFFINE_H: round-off ~3e-17 / h^2 of C
# (measured 3e-7 at h = 1e-5 and 3e-6 at 3e-6 on tiny's probe points), the O(h^2) term below
# it at 1e-5 (1e-4 at h = 1e-4); the bound is 30 times the measured.
AFFINE_H = 1e-5
AFFINE_FD_RTOL = 1e-5


@pytest.fixture(scope="session")
def tiny_packing_file(tiny_packing, tmp_path_factory):
    path = tmp_path_factory.mktemp("pma_packing") / "packing.npz"
    tiny_packing.save(path)
    return path


@pytest.fixture(scope="session")
def tiny_run(tiny_scene, tiny_packing_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("pma_tiny") / "pma"
    lines = []
    t0 = time.perf_counter()
    driver.compact(tiny_scene, tiny_packing_file, out, log=lines.append)
    return {"dir": out, "log": lines, "seconds": time.perf_counter() - t0}


def _check_energy_against_positions(rec, scene):
    """Every step: the box from the scene's path alone, and the energies (J) and W (J/m^3)
    against the Hertz sum over the step's checkpointed positions and that box's walls."""
    m, R = scene.material, scene.particles.radius
    floor = geometry.unjammed_energy_floor(scene.particles.count,
                                           hertz.hertz_constant(m.young, m.poisson, R), R)
    for _, row in rec.steps.iterrows():
        k = int(row["step"])
        A, c = geometry.compaction_box(scene.box0, float(row["eps33"]))
        V = geometry.volume(A)
        assert row["volume"] == pytest.approx(V, rel=1e-14), k
        np.testing.assert_allclose(row[["lx", "ly", "lz"]].to_numpy(float), np.diag(A),
                                   rtol=1e-14)
        x = driver.load_checkpoint(rec.run_dir / "state" / f"step_{k:04d}.npz")
        e_pp, e_pw, _, _ = hertz_energy(x, R, *geometry.walls(A, c), m.young, m.poisson)
        for got, want in ((row["energy_pp"], e_pp), (row["energy_pw"], e_pw),
                          (row["energy"], e_pp + e_pw), (row["W"] * V, e_pp + e_pw)):
            assert abs(got - want) <= SUM_RTOL * want + (floor if want < floor else 0.0), \
                (k, got, want)


def _affine_contacts(A, c, x, de, radius, material):
    """The contacts (pairs and wall pairs) after the affine strain increment de."""
    A2, c2, x2 = geometry.deform(A, c, x, de, "tilt")
    pts, nrm = geometry.walls(A2, c2)
    _, _, pairs, wall_pairs = hertz_energy(x2, radius, pts, nrm, material.young,
                                           material.poisson)
    return pairs | wall_pairs


def _check_affine_and_nonaffine(z, scene):
    """C_affine (Pa) of a contacts file against finite differences of the brute-force energy
    under affine strain increments along the 21 probe directions but those (fewer than half)
    along which a contact opens or closes within the step; C_nonaffine is what the relaxation takes
    away, so positive semidefinite."""
    m, R = scene.material, scene.particles.radius
    A, c = geometry.compaction_box(scene.box0, float(z["eps33"]))
    V = geometry.volume(A)
    x = z["positions"]
    E0 = affine_energy(A, c, x, np.zeros((3, 3)), R, m.young, m.poisson)
    C_aff = z["C_affine"]
    scale = np.abs(np.diag(C_aff)).max()
    crossed = []
    for name, unit in PROBE_SETS["full21"]:
        de = voigt_tensor(unit, AFFINE_H)
        if len({frozenset(_affine_contacts(A, c, x, sgn * de, R, m)) for sgn in (-1, 0, 1)}) > 1:
            # a contact opens or closes within +-h: the energy is not twice differentiable
            # there, and the difference quotient is no test of C_affine
            crossed.append(name)
            continue
        q = (affine_energy(A, c, x, de, R, m.young, m.poisson)
             + affine_energy(A, c, x, -de, R, m.young, m.poisson) - 2 * E0) / (V * AFFINE_H ** 2)
        g = np.asarray(unit, float) * np.array([1, 1, 1, 2, 2, 2])     # engineering Voigt
        assert abs(q - g @ C_aff @ g) <= AFFINE_FD_RTOL * scale, (int(z["step"]), name)
    assert len(crossed) < len(PROBE_SETS["full21"]) / 2, (int(z["step"]), crossed)
    C_na = z["C_nonaffine"]
    np.testing.assert_allclose(C_na, C_na.T, rtol=0, atol=1e-12 * scale)
    assert np.linalg.eigvalsh(C_na).min() >= -1e-12 * scale


@pytest.mark.slow
def test_record_is_complete_and_consistent(tiny_run, tiny_scene):
    out = tiny_run["dir"]
    assert (out / "complete").exists()
    rec = read_record(out)
    steps = rec.steps
    path = tiny_scene.compaction_steps()
    assert list(steps["step"]) == list(range(len(path)))
    np.testing.assert_allclose(steps["eps33"], path)
    for col in STEP_COLUMNS + STEP_EXTRA_COLUMNS:
        assert col in steps.columns
    # every step classified (gma.geometry.classify_state): unjammed below the energy floor,
    # else jammed and converged to the tolerance
    assert steps["converged"].astype(bool).all()
    assert set(steps["state"]) <= {"unjammed", "jammed"}, set(steps["state"])
    jammed = steps["state"] == "jammed"
    assert (steps.loc[jammed, "residual"] <= tiny_scene.pma.tolerance).all()
    assert (steps.loc[~jammed, "energy"] < geometry.unjammed_energy_floor(
        tiny_scene.particles.count, kernel.Law.from_scene(tiny_scene).n_pp,
        tiny_scene.particles.radius)).all()
    _check_energy_against_positions(rec, tiny_scene)
    # solid volume over the recorded box, not the formula the driver writes it with
    p = tiny_scene.particles
    solid = p.count * 4.0 / 3.0 * np.pi * p.radius ** 3
    np.testing.assert_allclose(steps["rel_density"], solid / (steps["lx"] * steps["ly"] * steps["lz"]),
                               rtol=1e-12)
    np.testing.assert_allclose(steps["volume"], steps["lx"] * steps["ly"] * steps["lz"], rtol=1e-12)
    probe_steps = tiny_scene.probe_steps()
    assert list(steps["probe_point"].astype(bool)) == [k in probe_steps for k in steps["step"]]
    # compaction: stress grows, compression positive
    assert steps["sigma33"].iloc[-1] > 0 and steps["sigma33"].iloc[-1] > steps["sigma11"].iloc[-1]
    # probes: 9 perturbations x 2 signs per probe point, the applied tensor increment
    pr = rec.probes
    assert list(pr.columns[:len(PROBE_COLUMNS)]) == list(PROBE_COLUMNS)
    assert len(pr) == len(probe_steps) * 18
    h = tiny_scene.probes.magnitude
    units = dict(PROBE_SETS["paper9"])
    for _, r in pr.iterrows():
        want = h * r["sign"] * np.array(units[r["probe"]])
        np.testing.assert_allclose(r[list(PROBE_COLUMNS[3:9])].to_numpy(float), want, atol=1e-20)
    assert (pr["residual"] <= tiny_scene.pma.tolerance).all()
    # contacts files: step 0 and the probe points, with the tangent at probe points
    assert sorted(rec.contact_steps()) == sorted({0, *probe_steps})
    for k in probe_steps:
        z = rec.contacts(k)
        for key in CONTACT_KEYS + ("positions", "radii", "wall_points", "wall_normals", "volume",
                                   "eps33", "step", "C_hessian", "C_affine", "C_nonaffine"):
            assert key in z
        _check_affine_and_nonaffine(z, tiny_scene)
        st = geometry.contact_statistics(z["id1"], z["id2"], tiny_scene.particles.count)
        row = steps[steps["step"] == k].iloc[0]
        assert st["n_contacts"] == row["n_contacts"] and st["n_rattlers"] == row["n_rattlers"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["engine"] == "pma"
    assert meta["effects"] == ["hertz_normal_contact", "rigid_frictionless_walls"]
    assert meta["engines_used"] == ["hertz_sphere_sphere", "hertz_sphere_wall_plane",
                                    "energy_gradient_compiled",
                                    "newton_sparse_cholesky_linesearch", "first_order_lbfgs",
                                    "hessian_tangent"]
    assert meta["timings"]["seconds_total"] > 0
    tan = driver.read_tangent(out / "tangent.csv")
    assert [int(t["step"]) for t in tan] == probe_steps
    assert all(c in tan[0] for c in driver.TANGENT_COLUMNS)
    # progress lines name the step, eps33, the probe point and the time left
    assert any("probe point 1/3" in line and "left ~" in line for line in tiny_run["log"])


@pytest.mark.slow
def test_probe_stiffness_matches_hessian_tangent(tiny_run, tiny_scene):
    """C from the relaxed probes (gma.probes, central) equals C from the Hessian to 0.1 %
    at every probe point where no probe made or broke a contact (the energy is smooth)."""
    from gma.probes import stiffness_from_probes

    rec = read_record(tiny_run["dir"])
    tan = {int(t["step"]): t for t in driver.read_tangent(tiny_run["dir"] / "tangent.csv")}
    smooth = 0
    for k in tiny_scene.probe_steps():
        rows = rec.probes[rec.probes["step"] == k]
        st = rec.steps[rec.steps["step"] == k].iloc[0]
        C = stiffness_from_probes(rows.to_dict("records"), st["energy"], st["volume"],
                                  scheme="central").C
        H = rec.contacts(k)["C_hessian"]
        scale = np.abs(H).max()
        for i, j in ((0, 0), (1, 1), (2, 2), (3, 3), (4, 4), (5, 5), (0, 1), (0, 2), (1, 2)):
            assert tan[k][f"hess_C{i + 1}{j + 1}"] == pytest.approx(H[i, j], rel=1e-12)
            # where a contact opens or closes within +-h the energy has a kink there, and how
            # far the difference quotient is off depends on where in the step it lies (2 % of
            # the largest component on one sample of tiny's path, 3 % on another): no test
            if rows["contacts_changed"].max() == 0:
                assert abs(C[i, j] - H[i, j]) <= PROBE_VS_HESSIAN * max(abs(H[i, j]), 0.05 * scale), \
                    (k, i, j, C[i, j], H[i, j])
        smooth += rows["contacts_changed"].max() == 0
        # the probes' odd part is the stress: (E+ - E-) / (2 h V) = sigma33 of the walls
        h = tiny_scene.probes.magnitude
        e = rows.set_index(["probe", "sign"])["energy"]
        s33 = (e[("33", 1)] - e[("33", -1)]) / (2 * h * st["volume"])
        assert s33 == pytest.approx(st["sigma33"], rel=1e-5)   # O(h^2): 1e-6 measured
    assert smooth >= 1


@pytest.mark.slow
def test_resume_after_sigkill_mid_probe_equals_uninterrupted(tiny_run, tiny_scene,
                                                            tiny_packing_file, tmp_path):
    out = tmp_path / "pma"
    cmd = [sys.executable, "-m", "gma.pma", "compact", str(REPO / "scenes" / "tiny.toml"),
           "--packing", str(tiny_packing_file), "--out", str(out), "--executor", "serial", "-v"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=REPO, env=env)
    second_point = tiny_scene.probe_steps()[1]
    seen_commit = False
    killed = False
    for line in proc.stdout:
        if line.startswith(f"step {second_point - 1}/"):
            seen_commit = True
        if seen_commit and "probe    22 +1" in line:   # mid-probe of the second point
            proc.send_signal(signal.SIGKILL)
            killed = True
            break
    proc.wait(timeout=120)
    assert killed, "the run finished before it could be killed"
    assert not (out / "complete").exists()
    rec = read_record(out)
    assert rec.steps["step"].max() == second_point - 1
    # resume
    res = subprocess.run(cmd[:-1], capture_output=True, text=True, cwd=REPO, timeout=300)
    # (serial probes: a line per probe to kill on; the resumed run is serial too, so
    # that it reuses the equilibrium factor exactly like the in-process reference run)
    assert res.returncode == 0, res.stderr
    assert "resuming" in res.stdout
    assert (out / "complete").exists()
    a, b = read_record(tiny_run["dir"]), read_record(out)
    assert len(a.steps) == len(b.steps) and len(a.probes) == len(b.probes)
    for col in ("energy", "sigma11", "sigma22", "sigma33", "n_contacts", "n_rattlers"):
        np.testing.assert_allclose(b.steps[col], a.steps[col], rtol=RESUME_RTOL, atol=1e-30)
    np.testing.assert_allclose(b.probes["energy"], a.probes["energy"], rtol=RESUME_RTOL)
    ta = driver.read_tangent(tiny_run["dir"] / "tangent.csv")
    tb = driver.read_tangent(out / "tangent.csv")
    assert [t["step"] for t in ta] == [t["step"] for t in tb]
    for x, y in zip(ta, tb):
        assert y["hess_C33"] == pytest.approx(x["hess_C33"], rel=RESUME_RTOL)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["timings"]["seconds_total"] > 0


def test_divergence_stops_with_the_step_and_cause_and_keeps_the_record(
        tiny_scene, tiny_packing_file, tmp_path, monkeypatch):
    sc = tiny_scene.with_changes(loading={"final_eps33": 0.08, "probe_eps33": [0.08]})
    monkeypatch.setattr(driver, "MAX_OVERLAP", 1e-4)
    out = tmp_path / "pma"
    with pytest.raises(driver.DivergenceError, match=r"step \d+ \(eps33 = 0\.\d+\): overlap"):
        driver.compact(sc, tiny_packing_file, out, log=lambda s: None)
    rec = read_record(out)
    assert len(rec.steps) >= 1 and not (out / "complete").exists()


def test_left_the_box_is_divergence():
    R = 1e-3
    A, c = np.diag([4 * R, 4 * R, 4 * R]), np.full(3, 2 * R)
    pts, nrm = geometry.walls(A, c)
    s = System(np.array([R]), kernel.Law.from_material(7e9, 0.3, R), pts, nrm, c)
    with pytest.raises(driver.DivergenceError, match="particle 0 left the box through wall 5"):
        driver.check_state(s, np.array([[2 * R, 2 * R, 4.1 * R]]), "step 3 (eps33 = 0.03)")
    with pytest.raises(driver.DivergenceError, match="not finite"):
        driver.check_state(s, np.array([[np.nan, 2 * R, 2 * R]]), "step 3")


def test_cli_rejects_a_packing_of_another_scene(tmp_path, tiny_packing_file):
    res = subprocess.run([sys.executable, "-m", "gma.pma", "compact", str(REPO / "scenes/small.toml"),
                          "--packing", str(tiny_packing_file), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    # the shared packing check (gma.packing.validate_packing) names the file and the fix
    assert res.returncode == 2 and "packing.npz: 150 spheres" in res.stderr
    assert "rebuild it with `make packing SCENE=small`" in res.stderr


def test_flag_rearrangements_marks_an_energy_drop_only():
    E0, h = 1.0, 1e-4
    phi = np.array([0.0, 0.0, 2.0, 0, 0, 0])
    K = np.diag([1e3, 1e3, 1e3, 1e2, 1e2, 1e2])

    def row(name, sign, q):
        de = np.zeros(6)
        de[2] = sign * h
        return {"probe": name, "sign": sign, **dict(zip(PROBE_COLUMNS[3:9], de)),
                "energy": E0 + phi @ de + q, "flag": ""}

    smooth = 0.5 * h * h * 1e3
    rows = [row("33", 1, smooth * 1.01), row("33", -1, smooth * 0.99)]
    driver.flag_rearrangements(rows, E0, phi, K)
    assert [r["flag"] for r in rows] == ["", ""]
    rows = [row("33", 1, smooth * 1.3), row("33", -1, -smooth)]   # the -h side dropped
    driver.flag_rearrangements(rows, E0, phi, K)
    assert [r["flag"] for r in rows] == ["nonsmooth", "rearranged"]
    # without the Hessian: the two sides of the pair are compared
    rows = [row("33", 1, smooth), row("33", -1, 0.2 * smooth)]
    driver.flag_rearrangements(rows, E0, phi, None)
    assert [r["flag"] for r in rows] == ["", "rearranged"]
    rows = [dict(row("33", 1, -smooth), flag="not_converged")]
    driver.flag_rearrangements(rows, E0, phi, None)
    assert rows[0]["flag"] == "not_converged;rearranged"


@pytest.mark.slow
def test_a_probe_that_triggers_a_rearrangement_is_flagged(tiny_run, tiny_scene):
    """Just past jamming a probe of h = 1e-3 makes the packing snap into another
    minimum: its energy falls below the tangent plane (q < 0, impossible on the
    smooth branch, whose K is positive definite there).  Each such probe is
    flagged 'rearranged'; gma.probes reports the flag instead of averaging it in."""
    from gma.probes import stiffness_from_probes

    law = kernel.Law.from_scene(tiny_scene)
    sc = tiny_scene.with_changes(probes={"magnitude": 1e-3})
    found = []
    for k in range(6, 16):
        x = driver.load_checkpoint(tiny_run["dir"] / "state" / f"step_{k:04d}.npz")
        A, c, pts, nrm = driver.compaction_die(sc.box0, sc.compaction_steps()[k])
        s = System(tiny_scene_radii(tiny_scene), law, pts, nrm, c)
        V = geometry.volume(A)
        cc = s.contacts(x)
        E0 = sum(kernel.energies(cc, law))
        t = s.tangent(x, V)
        phi = kernel.strain_derivatives(cc, law, x, c, pts, nrm).phi_e
        rows = driver.relax_probes(s, A, c, x, k, sc)
        driver.flag_rearrangements(rows, E0, phi, driver.tangent_K(t),
                                   floor_abs=driver.energy_floor(law, s.radius))
        drops = [r for r in rows if r["q"] < -driver.ENERGY_NOISE * E0]
        for r in drops:
            assert "rearranged" in r["flag"]
            assert r["contacts_changed"] > 0
        if drops:
            found.append(k)
            res = stiffness_from_probes(rows, E0, V, scheme="central")
            assert any(f == "probe:rearranged" or f.startswith("probe:") and "rearranged" in f
                       for f in res.flags)
        if len(found) >= 1:
            break
    assert found, "no probe of h = 1e-3 rearranged the tiny packing near jamming"


def tiny_scene_radii(sc):
    return np.full(sc.particles.count, sc.particles.radius)


@pytest.mark.slow
def test_state_from_contacts_npz_reproduces_the_step_rows(tiny_run, tiny_scene):
    """The cross-check hook YADE's tests use: energy (pp, pw), wall forces and
    stress recomputed from a contacts file equal the record to round-off."""
    from gma.pma import state_from_contacts_npz

    rec = read_record(tiny_run["dir"])
    for k in tiny_scene.probe_steps():
        ev = state_from_contacts_npz(tiny_run["dir"] / "contacts" / f"step_{k:04d}.npz",
                                     scene=tiny_scene)
        row = rec.steps[rec.steps["step"] == k].iloc[0]
        for key in ("energy_pp", "energy_pw", "energy"):
            assert ev[key] == pytest.approx(row[key], rel=1e-12)
        for a in range(3):
            assert ev["sigma"][a, a] == pytest.approx(row[f"sigma{a + 1}{a + 1}"], rel=1e-12)
        # wall forces balance pairwise (x-/x+, ...) at equilibrium
        wf = ev["wall_forces"]
        np.testing.assert_allclose(wf[0::2] + wf[1::2], 0, atol=1e-8 * np.abs(wf).max())
        z = ev["file"]
        m = sum(1 for _ in z["id1"])
        assert m == len(ev["contacts"]["id1"])
        np.testing.assert_allclose(np.sort(ev["contacts"]["fn"]), np.sort(z["fn"]), rtol=1e-12)
    # material from young/poisson gives the same numbers
    k = tiny_scene.probe_steps()[-1]
    m = tiny_scene.material
    ev2 = state_from_contacts_npz(tiny_run["dir"] / "contacts" / f"step_{k:04d}.npz",
                                  young=m.young, poisson=m.poisson)
    row = rec.steps[rec.steps["step"] == k].iloc[0]
    assert ev2["energy"] == pytest.approx(row["energy"], rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["hessian", "relax"])
def test_pma_probes_setting_chooses_what_is_computed(mode, tiny_scene, tiny_packing_file, tmp_path):
    sc = tiny_scene.with_changes(loading={"final_eps33": 0.08, "probe_eps33": [0.08]},
                                 pma={"probes": mode})
    out = tmp_path / "pma"
    driver.compact(sc, tiny_packing_file, out, log=lambda s: None)
    rec = read_record(out)
    k = sc.probe_steps()[0]
    z = rec.contacts(k)
    tan = driver.read_tangent(out / "tangent.csv") if (out / "tangent.csv").exists() else []
    if mode == "hessian":
        assert len(rec.probes) == 0 and "C_hessian" in z and [t["step"] for t in tan] == [k]
        # a Hessian-only record is fitted to its exact tangent (python -m gma fit)
        from gma.fitrun import fit_run_dir
        assert fit_run_dir(out) == 0
        fit = pd.read_csv(out / "fit.csv")
        assert list(fit["step"]) == [k] and "hessian_tangent" in fit["flags"][0]
        assert fit["probe_scheme"][0] == "hessian"
        assert fit["C33"][0] == pytest.approx(tan[0]["hess_C33"], rel=1e-12)
        assert fit["C12"][0] == pytest.approx(tan[0]["hess_C12"], rel=1e-12)
        assert fit["Kn"][0] > 0
    else:
        assert len(rec.probes) == 18 and "C_hessian" not in z and tan == []


def test_increment_budget_is_honoured_and_reported(tiny_scene, tiny_packing):
    """scene.pma.first_order_iterations and max_iterations bound a compaction increment; one
    that runs out says so (converged False), it does not loop on."""
    sc = tiny_scene.with_changes(pma={"first_order_iterations": 30, "max_iterations": 2})
    law = kernel.Law.from_scene(sc)
    A0, c0, _, _ = driver.compaction_die(sc.box0, 0.0)
    A, c, pts, nrm = driver.compaction_die(sc.box0, 0.08)
    x = driver.map_to_die(A0, c0, tiny_packing.positions, A, c)
    s = System(tiny_packing.radii, law, pts, nrm, c)
    r = driver.relax_increment(s, x, sc)
    assert not r.converged and r.residual > sc.pma.tolerance
    assert r.fallback_iterations <= 30 + 5     # one L-BFGS iteration may evaluate a few times
    assert r.newton_iterations <= 2
    full = driver.relax_increment(s, x, tiny_scene)
    assert full.converged and full.residual <= tiny_scene.pma.tolerance


def test_one_sided_probes_need_the_walls_shear_stress(tiny_run, tiny_scene):
    """Frictionless walls still carry shear stress (the moment of their normal forces): the
    one-sided scheme must subtract its first-order energy.  With the full wall stress of the
    contacts file the +h rows of the run give the Hessian's shear stiffness to the O(h) of a
    one-sided difference; with the shear stress taken as 0 they are off by 2 sigma_23 / h."""
    from gma import fitrun

    rec = read_record(tiny_run["dir"])
    k = tiny_scene.probe_steps()[-1]
    rows = rec.probes[(rec.probes["step"] == k) & (rec.probes["sign"] == 1)]
    st = rec.steps[rec.steps["step"] == k].iloc[0]
    contacts = rec.contacts(k)
    sigma = fitrun.wall_stress_from_contacts(contacts)
    np.testing.assert_allclose(sigma, contacts["sigma"], rtol=0, atol=1e-9 * np.abs(sigma).max())
    assert np.abs(sigma[1, 2]) > 1e-4 * sigma[2, 2]          # there is shear stress to miss
    H = contacts["C_hessian"]
    with_shear, _ = fitrun._probe_point(rows, st, "one-sided", 1e-12, contacts)
    without, _ = fitrun._probe_point(rows, st, "one-sided", 1e-12, None)
    for i in (3, 4, 5):
        assert abs(with_shear.C[i, i] - H[i, i]) <= 0.05 * H[i, i], (i, with_shear.C[i, i], H[i, i])
    worst = max(abs(without.C[i, i] - H[i, i]) / H[i, i] for i in (3, 4, 5))
    assert worst > 0.5
    # in slide mode the box does not shear, so the walls' shear stress does no work
    slide, _ = fitrun._probe_point(rows, st, "one-sided", 1e-12, contacts, "slide")
    np.testing.assert_allclose(slide.C, without.C, rtol=1e-12, atol=0)


def test_walled_tangent_and_newton_are_the_same_with_either_ordering(tiny_run, tiny_scene):
    """pma.ordering changes only the elimination order of the factorisations: the exact
    tangent of the last probe point and a Newton relaxation of a perturbed state agree with
    AMD's to round-off, the nested dissection forced (CHOLMOD otherwise keeps AMD where it
    fills less, as at tiny's size).  Forced, a factorisation given no order fails, so this
    also shows that the order reaches the tangent's and the Newton steps' factorisations."""
    pytest.importorskip("cvxopt")
    from cvxopt import cholmod

    law = kernel.Law.from_scene(tiny_scene)
    k = len(tiny_scene.compaction_steps()) - 1
    x = driver.load_checkpoint(tiny_run["dir"] / "state" / f"step_{k:04d}.npz")
    A, c, pts, nrm = driver.compaction_die(tiny_scene.box0, tiny_scene.compaction_steps()[k])
    V = geometry.volume(A)
    x_start = x + 1e-3 * tiny_scene.particles.radius * np.random.default_rng(5).standard_normal(
        x.shape)
    out = {}
    for ordering in ("amd", "nested-dissection"):
        s = System(tiny_scene_radii(tiny_scene), law, pts, nrm, c, ordering=ordering)
        if ordering != "amd":
            cholmod.options["nmethods"] = 1      # the given order only (none given: no method)
        try:
            out[ordering] = (s.tangent(x, V),
                             s.relax(x_start, 1e-10, driver.newton_options(tiny_scene)))
        finally:
            cholmod.options.pop("nmethods", None)
    (ta, ra), (tn, rn) = out["amd"], out["nested-dissection"]
    assert ta.flags == tn.flags == []
    np.testing.assert_allclose(tn.hessian, ta.hessian, rtol=0,
                               atol=1e-9 * np.abs(ta.hessian).max())
    assert ra.converged and rn.converged and ra.factorizations > 0
    np.testing.assert_allclose(rn.x, ra.x, rtol=0, atol=1e-9 * tiny_scene.particles.radius)


def test_an_unknown_ordering_is_named():
    with pytest.raises(ValueError, match="ordering 'metis'"):
        System(np.ones(2), kernel.Law(1.0, 1.0), np.zeros((6, 3)), np.eye(3).repeat(2, 0),
               np.zeros(3), ordering="metis")
