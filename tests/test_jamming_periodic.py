"""gma.jamming_periodic: the jamming protocol in a periodic cube.

Lattices whose jamming point is known in closed form (FCC and simple cubic
touch at pi / (3 sqrt 2) and pi / 6; the energy floor is crossed at a packing
fraction computed from the Hertz law), a small random packing jammed just
above its phi_J and unjammed just below, the moduli of a compressed FCC
crystal against its closed form and finite differences, and the whole pipeline
on a small system, CLI included.
"""
import csv
import math

import numpy as np
import pytest

from gma import geometry, hertz
from gma import jamming_periodic as J
from gma.pma import periodic as P

R, N_H = J.material()


def _lattice_system(kind, phi):
    """(system, x) of a lattice at packing fraction phi > its touching density."""
    if kind == "fcc":
        x, H = J.fcc(3, 2 * R)             # touching: d = 2 R
        phi0 = J.PHI_FCC
    else:
        x, H = J.simple_cubic(4, 2 * R)
        phi0 = J.PHI_SC
    s = P.PeriodicSystem(np.full(len(x), R), N_H, H)
    assert math.isclose(J.packing_fraction(s), phi0, rel_tol=1e-12)
    return s, J.rescale(s, x, phi)


# --------------------------------------------------------------------------
# known jamming points

@pytest.mark.parametrize("kind, phi_start, phi_low, per_particle", [
    ("fcc", 0.76, 0.70, 6.0), ("sc", 0.55, 0.50, 3.0)])
def test_bisection_returns_the_floor_crossing_of_a_lattice(kind, phi_start, phi_low,
                                                          per_particle):
    """A compressed lattice stays in equilibrium under affine rescaling (every sphere is a
    centre of symmetry), so its relaxed energy is the Hertz energy of its N c contacts, and
    the floor is crossed at J.lattice_floor_phi exactly: the bracket must hold it, and be
    the requested width.  Simple cubic is a saddle under compression (the prestress makes
    transverse modes negative) but its gradient vanishes by symmetry, so the minimiser
    does not leave it: the test of the bisection is the same."""
    s, x = _lattice_system(kind, phi_start)
    r = J.relax(s, x, J.TRIAL_TOL)
    assert r.state == geometry.STATE_JAMMED and r.iterations == 0
    jp = J.locate_jamming(s, r.x, phi_low=phi_low)
    phi_touch = J.PHI_FCC if kind == "fcc" else J.PHI_SC
    target = J.lattice_floor_phi(phi_touch, per_particle)
    assert jp.phi_unjammed <= target <= jp.phi_jammed
    assert jp.phi_jammed - jp.phi_unjammed <= J.PHI_RTOL * jp.phi_jammed
    assert abs(jp.phi_j - target) <= jp.half_width
    # the floor crossing lies a few 1e-6 above touching (module docstring); the bisection
    # resolves that offset: it is several bracket widths
    assert 2e-6 < jp.phi_j - phi_touch < 1e-5
    assert (jp.phi_j - phi_touch) > 4 * jp.half_width
    assert jp.n_rattlers == 0 and jp.z_j == 2 * per_particle
    assert jp.flags == []


def test_lattice_floor_phi_is_where_the_energy_equals_the_floor():
    s, x = _lattice_system("fcc", J.fcc_floor_phi())
    c = s.contacts(x)
    floor = geometry.unjammed_energy_floor(s.n, N_H, R)
    assert len(c) == 6 * s.n
    assert math.isclose(P.energy(c, N_H), floor, rel_tol=1e-8)


# --------------------------------------------------------------------------
# a random packing around its jamming point

@pytest.fixture(scope="module")
def small_jammed():
    s, r0 = J.random_start(64, 1)
    jp = J.locate_jamming(s, r0.x)
    return s, jp


def test_random_packing_is_jammed_above_and_unjammed_below_its_phi_j(small_jammed):
    s, jp = small_jammed
    dphi = 1e-5                    # ten bracket widths, and above the floor's own offset
    assert dphi > 10 * 2 * jp.half_width
    for sign, want in ((1, geometry.STATE_JAMMED), (-1, geometry.STATE_UNJAMMED)):
        s.set_cell(jp.H)
        x = J.rescale(s, jp.x, jp.phi_j + sign * dphi)
        r = J.relax(s, x, J.TRIAL_TOL)
        assert r.state == want, (sign, r.state, r.energy, r.message)
    # plausibility of the jamming point of a 64-sphere quench from 0.70: the spread over
    # seeds of small periodic packings is a few per cent around 0.64
    assert 0.60 < jp.phi_j < 0.68


def test_random_packing_at_jamming_is_at_least_isostatic(small_jammed):
    """A stable packing of N' non-rattlers under a positive pressure in a periodic cell
    needs at least 3 (N' - 1) + 1 contacts (counting argument; a broken rattler rule or
    contact count fails it).  Just above the floor it has few more: the excess grows like
    N dphi^(1/2); with dphi ~ 6e-6 that is about one contact at N = 64, so more than 4
    would mean the bisection stopped well above jamming."""
    s, jp = small_jammed
    assert jp.n_isostatic == 3 * (64 - jp.n_rattlers - 1) + 1
    assert 0 <= jp.n_contacts - jp.n_isostatic <= 4
    assert jp.energy_j >= jp.energy_floor           # the jammed end is above the floor
    assert jp.p_j > 0


# --------------------------------------------------------------------------
# moduli of a compressed FCC crystal

def _fcc_closed_form(d):
    """Exact tangent constants of FCC Hertz spheres at nearest-neighbour distance d (the
    non-affine part vanishes; tests/test_periodic.py derives them): C11, C12, C44, p."""
    g = 2 * R - d
    f, k = float(hertz.force(N_H, g)), float(hertz.stiffness(N_H, g))
    c11 = math.sqrt(2) * (k / d - f / d ** 2)
    c12 = (k / d + f / d ** 2) / math.sqrt(2)
    c44 = (k / d - f / d ** 2) / math.sqrt(2)
    return c11, c12, c44, 2 * math.sqrt(2) * f / d ** 2


def _fcc_at(d):
    x, H = J.fcc(3, d)
    return P.PeriodicSystem(np.full(len(x), R), N_H, H), x


def test_isotropic_moduli_of_an_isotropic_stiffness():
    lam, mu = 3.0e7, 1.1e7
    C = np.zeros((6, 6))
    C[:3, :3] = lam
    C[[0, 1, 2], [0, 1, 2]] = lam + 2 * mu
    C[[3, 4, 5], [3, 4, 5]] = mu
    B, G = J.isotropic_moduli(C)
    assert math.isclose(B, lam + 2 * mu / 3, rel_tol=1e-14)
    assert math.isclose(G, mu, rel_tol=1e-14)


def test_fcc_moduli_against_closed_form_and_finite_differences():
    """B, G of the exact tangent against the closed form (round-off only: 1e-10), and B
    against central second differences of the energy over isotropic rescaling by
    J.rescale (the crystal stays in equilibrium, so that is the relaxed energy E*):
    d2E/deps2 = sum over the normal block of K = 9 V B.  Step h = 1e-6 at a contact strain
    2e-3: truncation ~ (h / 2e-3)^2 ~ 3e-7, round-off ~ 1e-16 / (h / 2e-3)^2 ~ 4e-10, so
    1e-5.  The Cauchy bulk modulus phi dp/dphi (central differences of the virial
    pressure, same budget) must match B_cauchy and differ from B by 2 p / 3 (the stress
    terms of cauchy_stress_tangent for an isotropic stress), which is 5e-4 B here:
    resolved fifty times over."""
    d = 2 * R * (1 - 2e-3)
    s, x = _fcc_at(d)
    st = J.measure(s, x)
    c11, c12, c44, p = _fcc_closed_form(d)
    B_cf = (3 * c11 + 6 * c12) / 9
    G_cf = (3 * c11 - 3 * c12 + 9 * c44) / 15
    assert st.converged and st.flags == [], st.flags
    assert math.isclose(st.B, B_cf, rel_tol=1e-10)
    assert math.isclose(st.G, G_cf, rel_tol=1e-10)
    assert math.isclose(st.p, p, rel_tol=1e-10)
    assert st.Z == 12.0 and st.n_rattlers == 0

    h = 1e-6
    phi0 = J.packing_fraction(s)
    V0 = s.volume

    def at(eps):
        s2, x2 = _fcc_at(d)
        # compression eps along each axis: lengths times (1 - eps), phi / (1 - eps)^3
        x2 = J.rescale(s2, x2, phi0 / (1 - eps) ** 3)
        c = s2.contacts(x2)
        return P.energy(c, N_H), float(np.trace(P.stress(c, N_H, s2.volume)) / 3)

    (Ep, pp), (E0, _), (Em, pm) = at(h), at(0.0), at(-h)
    B_fd = (Ep + Em - 2 * E0) / h ** 2 / (9 * V0)
    assert math.isclose(B_fd, st.B, rel_tol=1e-5), (B_fd, st.B)
    # phi dp/dphi with dphi / phi = 3 deps
    B_c_fd = (pp - pm) / (2 * h) / 3
    assert math.isclose(B_c_fd, st.B_cauchy, rel_tol=1e-5), (B_c_fd, st.B_cauchy)
    assert math.isclose(st.B_cauchy - st.B, 2 * p / 3, rel_tol=1e-6)
    assert (st.B_cauchy - st.B) / st.B > 50 * 1e-5


# --------------------------------------------------------------------------
# the pipeline

def test_dphi_grid():
    g = J.dphi_grid(1e-5, 1e-1, 4)
    assert len(g) == 17 and math.isclose(g[0], 1e-5) and math.isclose(g[-1], 1e-1)
    np.testing.assert_allclose(np.diff(np.log10(g)), 0.25)
    with pytest.raises(ValueError):
        J.dphi_grid(1e-1, 1e-5)


def test_pipeline_gives_finite_exponents_near_the_hertz_values():
    """N = 64, two seeds, dphi 1e-4 .. 1e-1 (the first decade, biased by the energy
    floor's offset, left out: module docstring).  Measured at N = 64 and 128: p 1.47,
    B 0.52 over 1e-5 .. 1e-1, closer to 1.5 and 0.5 above 1e-4.  The bounds +-0.15 (10 %
    of p's exponent) cover the finite-dphi curvature seen there (local exponents 1.45 ..
    1.60) and would catch states that are not relaxed (affine compression from phi_J
    gives B ~ dphi^0.5 only with the non-affine part missing: B too large by a factor
    growing near jamming) or a phi_J far from the state's (a dphi origin off by 1e-4
    bends p's exponent below 1.2 here)."""
    grid = J.dphi_grid(1e-4, 1e-1, 2)
    rows = []
    for seed in (1, 2):
        jp, states = J.run_seed(64, seed, grid)
        assert all(st.converged for st in states), [st.flags for st in states]
        rows += [st.row(64, seed, jp.phi_j) for st in states]
        ps = [st.p for st in states]
        assert all(np.diff(ps) > 0)        # pressure rises with compression
    ex = {(r["quantity"], r["decade"]): r for r in J.exponents(rows)}
    for q in ("pressure", "bulk_modulus", "shear_modulus", "shear_to_bulk"):
        assert math.isfinite(ex[q, "all"]["exponent"]), q
    assert abs(ex["pressure", "all"]["exponent"] - 1.5) < 0.15
    assert abs(ex["bulk_modulus", "all"]["exponent"] - 0.5) < 0.15
    assert ex["pressure", "all"]["expected"] == 1.5


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    for args, words in ((["--sizes", "8"], "at least 16"), (["--sizes", "a,b"], "integers"),
                        (["--sizes", "64,64"], "repeated")):
        with pytest.raises(SystemExit) as e:
            J.main(args + ["--seeds", "1", "--out", str(tmp_path)])
        assert e.value.code == 2
        assert words in capsys.readouterr().err
    with pytest.raises(SystemExit):
        J.main(["--sizes", "64", "--seeds", "1", "--out", str(tmp_path),
                "--dphi-min", "1e-2", "--dphi-max", "1e-3"])
    assert "dphi-min" in capsys.readouterr().err


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_cli_writes_every_file_and_resumes(tmp_path, capsys):
    out = tmp_path / "jam"
    args = ["--sizes", "32", "--seeds", "1", "--out", str(out), "--dphi-min", "1e-3",
            "--dphi-max", "1e-1", "--per-decade", "1", "--quiet"]
    assert J.main(args) == 0
    for name in ("states.csv", "jamming.csv", "exponents.csv", "summary.md", "jamming.png"):
        assert (out / name).stat().st_size > 0, name
    states = _rows(out / "states.csv")
    assert len(states) == 3 and {r["N"] for r in states} == {"32"}
    assert set(J.STATE_COLUMNS) <= set(states[0])
    ex = _rows(out / "exponents.csv")
    assert set(J.EXPONENT_COLUMNS) <= set(ex[0])
    assert "| pressure | 1.5 |" in (out / "summary.md").read_text()
    capsys.readouterr()
    # a second run skips the complete (N, seed) and leaves its rows as they were
    before = (out / "states.csv").read_text()
    assert J.main(args) == 0
    assert "skipped" in capsys.readouterr().out
    assert (out / "states.csv").read_text() == before
    # an interrupted run (a state row missing) is redone from its start
    lines = before.splitlines(keepends=True)
    (out / "states.csv").write_text("".join(lines[:-1]))
    assert J.main(args) == 0
    assert "skipped" not in capsys.readouterr().out
    again = _rows(out / "states.csv")
    assert len(again) == 3 and len(_rows(out / "jamming.csv")) == 1
    # the same physics again: deterministic from the seed
    assert [r["p"] for r in again] == [r["p"] for r in states]
    # another dphi grid in the same directory is refused, not mixed in or deleted
    assert J.main(args[:-7] + ["--dphi-min", "1e-4", "--quiet"]) == 1
    assert "another dphi grid" in capsys.readouterr().err
    assert len(_rows(out / "states.csv")) == 3


def _physics(rows):
    """The rows without their timings (a resumed run's seconds differ)."""
    return [{k: v for k, v in r.items() if k not in ("seconds", "cpu_seconds")} for r in rows]


_RESUME_ARGS = ["--sizes", "32", "--seeds", "1", "--dphi-min", "1e-3", "--dphi-max", "1e-1",
                "--per-decade", "1", "--quiet"]


class _Relaxations:
    """Counts J.relax calls, and raises KeyboardInterrupt at call ``stop`` (a kill)."""

    def __init__(self, monkeypatch):
        self.calls, self.stop, self._relax = 0, None, J.relax
        monkeypatch.setattr(J, "relax", self)

    def __call__(self, *a, **k):
        if self.stop is not None and self.calls + 1 == self.stop:
            raise KeyboardInterrupt
        self.calls += 1
        return self._relax(*a, **k)


def _whole_and_killed(tmp_path, relax, stop_in_states=None, stop_in_bisection=None):
    """An uninterrupted run in tmp_path/whole and one killed at the given relaxation in
    tmp_path/killed: (whole, killed, trials, relaxations of the whole run)."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert J.main(_RESUME_ARGS + ["--out", str(whole)]) == 0
    total = relax.calls
    trials = int(_rows(whole / "jamming.csv")[0]["n_trials"])
    assert total == 1 + trials + 3
    relax.calls = 0
    # the quench, then the trials, then the states: the call after the ones to keep raises
    relax.stop = (1 + trials // 2 if stop_in_bisection else 1 + trials + stop_in_states) + 1
    with pytest.raises(KeyboardInterrupt):
        J.main(_RESUME_ARGS + ["--out", str(killed)])
    relax.stop = None
    return whole, killed, trials, total


@pytest.mark.parametrize("stop_at", ["bisection", "states"])
def test_an_interrupted_seed_resumes_where_it_stopped(tmp_path, capsys, monkeypatch, stop_at):
    """Killed in the middle of its bisection or of its states, an (N, seed) resumes from its
    progress file: the trials and states already made are not made again, and every row is
    the uninterrupted run's but the seconds."""
    relax = _Relaxations(monkeypatch)
    whole, out, trials, total = _whole_and_killed(
        tmp_path, relax, stop_in_states=2 if stop_at == "states" else None,
        stop_in_bisection=stop_at == "bisection")
    assert J.progress_path(out, 32, 1).exists()
    assert len(J.read_csv(out / "jamming.csv")) == (1 if stop_at == "states" else 0)
    capsys.readouterr()
    assert J.main(_RESUME_ARGS + ["--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert (f"after {trials // 2} bisection trials" if stop_at == "bisection"
            else "after 2 of 3 states") in said, said
    assert relax.calls == total, "a trial or state was made twice"
    assert not J.progress_path(out, 32, 1).exists()
    for name in ("jamming.csv", "states.csv"):
        assert _physics(_rows(out / name)) == _physics(_rows(whole / name)), name


@pytest.mark.parametrize("lost", ["both CSVs", "states.csv"])
def test_a_progress_file_without_its_rows_keeps_its_bisection(tmp_path, capsys, monkeypatch,
                                                              lost):
    """A progress file past its bisection brought to another directory without the CSVs (or
    with states.csv lost): the jamming point is taken from the file, the states are redone
    from it, no bisection trial is made again, and the rows are an uninterrupted run's."""
    relax = _Relaxations(monkeypatch)
    whole, killed, _, _ = _whole_and_killed(tmp_path, relax, stop_in_states=2)
    moved = tmp_path / "moved"
    (moved / "progress").mkdir(parents=True)
    J.progress_path(killed, 32, 1).rename(J.progress_path(moved, 32, 1))
    if lost == "states.csv":
        (killed / "jamming.csv").rename(moved / "jamming.csv")
    relax.calls = 0
    capsys.readouterr()
    assert J.main(_RESUME_ARGS + ["--out", str(moved)]) == 0
    err = capsys.readouterr().err
    assert "bisection is kept" in err, err
    assert ("jamming point is taken from the progress file" in err) == (lost == "both CSVs")
    assert relax.calls == 3, "the bisection was made again"
    for name in ("jamming.csv", "states.csv"):
        assert _physics(_rows(moved / name)) == _physics(_rows(whole / name)), name


def test_a_progress_file_of_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "jam"
    grid = J.dphi_grid(1e-3, 1e-1, 1)
    a = J.parser().parse_args(["--sizes", "32", "--seeds", "1", "--out", str(out),
                               "--dphi-min", "1e-3", "--per-decade", "1"])
    J.SeedProgress(J.progress_path(out, 32, 1), J._identity(a, grid, 32, 1)).save_bracket(
        J.Bracket(0.6, 0.7, np.zeros((32, 3)), np.eye(3)))
    before = J.progress_path(out, 32, 1).read_bytes()
    assert J.main(["--sizes", "32", "--seeds", "1", "--out", str(out), "--dphi-min", "1e-3",
                   "--per-decade", "1", "--phi-start", "0.72", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "other settings" in err and "delete it" in err
    assert J.progress_path(out, 32, 1).read_bytes() == before
