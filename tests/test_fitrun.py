"""gma.fitrun: the fit table of a (synthetic) run record."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from gma import fitrun
from gma.fit import EXACT_TOL, ORTHO9, PARAM_NAMES, TI6
from gma.tensors import tensor_norm
from gma.probes import random_network, synthetic_rows
from gma.record import STEP_COLUMNS, RecordWriter, read_record

# The synthetic probe points: exact energies of Hertz networks at mean contact strain eps_c,
# probed centrally at h = 1e-4, so what separates the probe estimates from the exact values is
# the truncation of the central differences alone.
EPS_C = {4: 1e-2, 8: 3e-2}
H = 1e-4
# C: docs/notes_fit.md gives 5.6e-5 (Frobenius, noise-free) for central probes at h = 1e-4 on
# these networks at eps_c = 1e-2, less further from jamming; measured per component 6.1e-5
# (eps_c = 1e-2) and 3.3e-5 (3e-2).  Bound: 3 x the documented figure.
C_TRUNCATION = 5.6e-5
C_MARGIN = 3.0
# Stress (odd part): sigma ~ sum delta^1.5, so the central difference is off by
# h^2 / 6 sigma'' / sigma ~ h^2 / (6 eps_c^2) (delta / l = eps_c X, X exponential):
# 1.7e-5 at eps_c = 1e-2, 1.9e-6 at 3e-2; measured 1.1e-5 and 1.5e-6.  Bound: 3 x that.
STRESS_MARGIN = 3.0


def stress_truncation(eps_c: float) -> float:
    return H ** 2 / (6 * eps_c ** 2)


REQUIRED = (["step", "eps33", "rel_density", *ORTHO9, *PARAM_NAMES]
            + ["fit_" + k for k in ORTHO9] + ["err_" + k for k in ORTHO9] + ["flags"]
            + ["sd_" + p for p in PARAM_NAMES])


def _contacts(net):
    nc = len(net.overlaps)
    n = net.normals
    return {"id1": np.arange(nc), "id2": np.arange(nc) + nc,
            "branch": net.lengths[:, None] * n, "normal": n, "overlap": net.overlaps,
            "kn": 1.5 * net.n_H * np.sqrt(net.overlaps), "fn": net.n_H * net.overlaps ** 1.5,
            "is_wall": np.zeros(nc, bool), "volume": net.V}


def _step_row(step, eps33, net):
    E0 = 0.0 if net is None else net.E0
    V = 2e-6 if net is None else net.V
    sig = np.zeros(6) if net is None else net.sigma
    row = {c: 0.0 for c in STEP_COLUMNS}
    row.update(step=step, eps33=eps33, volume=V, energy=E0, energy_pp=E0, W=E0 / V,
               sigma11=sig[0], sigma22=sig[1], sigma33=sig[2], rel_density=0.58 / (1 - eps33),
               lx=1e-2, ly=1e-2, lz=1e-2 * (1 - eps33))
    return row


def voigt_of(row) -> np.ndarray:
    """(6, 6) orthotropic Voigt matrix of the nine components of a fit.csv row."""
    C = np.zeros((6, 6))
    for k in ORTHO9:
        i, j = int(k[1]) - 1, int(k[2]) - 1
        C[i, j] = C[j, i] = row[k]
    return C


class FakeRecord:
    def __init__(self, steps, probes, meta, contacts):
        self.steps, self.probes, self.meta, self._contacts = steps, probes, meta, contacts

    def contact_steps(self):
        return sorted(self._contacts)

    def contacts(self, step):
        return self._contacts[step]


@pytest.fixture(scope="module")
def synthetic():
    nets = {s: random_network(n_contacts=1500, eps_c=EPS_C[s], seed=seed)
            for s, seed in ((4, 1), (8, 2))}
    steps, probes, contacts = [], [], {}
    # step 0: unjammed (no energy at all), with an empty contact list
    steps.append(_step_row(0, 0.0, None))
    zero = type("Z", (), {"E0": 0.0, "energy": staticmethod(lambda de: np.zeros(len(de)))})
    rows, _ = synthetic_rows(zero, "paper9", H, "central", step=0)
    probes += rows
    contacts[0] = {k: v[:0] for k, v in _contacts(nets[4]).items() if k != "volume"}
    for s, net in nets.items():
        steps.append(_step_row(s, 0.02 * s, net))
        rows, _ = synthetic_rows(net, "paper9", H, "central", step=s)
        probes += rows
    contacts[4] = _contacts(nets[4])                 # step 8 has no contacts file
    meta = {"scene": {"probes": {"set": "paper9", "magnitude": H, "scheme": "central"}}}
    rec = FakeRecord(pd.DataFrame(steps), pd.DataFrame(probes), meta, contacts)
    return rec, nets, fitrun.fit_record(rec)


def test_columns_and_no_nan(synthetic):
    _, _, table = synthetic
    assert list(table["step"]) == [0, 4, 8]
    for c in REQUIRED:
        assert c in table.columns, c
    num = table.select_dtypes(include=[np.number])
    assert np.all(np.isfinite(num.to_numpy()))
    assert not table.isna().any().any()
    assert any(c.startswith("micro_") for c in table.columns)


def test_unjammed_point(synthetic):
    _, _, table = synthetic
    row = table.iloc[0]
    assert "no_load_bearing" in row["flags"].split(";")
    assert all(row[p] == 0.0 for p in PARAM_NAMES)
    assert all(row[k] == 0.0 for k in ORTHO9)
    assert "micro_none" in row["flags"]


def test_a_point_whose_every_probe_relaxed_unjammed_is_not_fitted(synthetic):
    """The engine flags a probe relaxation that ends below the unjammed floor 'unjammed'
    (YADE's probes of a packing at the edge of jamming still move the energy above the
    noise): when every probe of a point is, the point carries no load and is not fitted."""
    rec, _, _ = synthetic
    probes = rec.probes.copy()
    probes["flag"] = probes.get("flag", "").astype(object) if "flag" in probes else ""
    probes.loc[probes["step"] == 4, "flag"] = "unjammed"
    table = fitrun.fit_record(FakeRecord(rec.steps, probes, rec.meta, rec._contacts))
    row = table[table["step"] == 4].iloc[0]
    assert "no_load_bearing" in row["flags"].split(";")
    assert all(row[p] == 0.0 for p in PARAM_NAMES)
    other = table[table["step"] == 8].iloc[0]
    assert "no_load_bearing" not in other["flags"] and other["Kn"] > 0


def test_jammed_points_measured_and_fitted(synthetic):
    _, nets, table = synthetic
    for s, net in nets.items():
        row = table[table["step"] == s].iloc[0]
        C = net.C
        for k in ("C11", "C33", "C44", "C12", "C13"):
            i, j = int(k[1]) - 1, int(k[2]) - 1
            assert row[k] == pytest.approx(C[i, j], rel=C_MARGIN * C_TRUNCATION), (s, k)
        assert row["Kn"] > 0 and row["Ks"] >= 0
        assert row["probe_scheme"] == "central"
        stress_tol = STRESS_MARGIN * stress_truncation(EPS_C[s])
        assert row["stress_mismatch"] < stress_tol, (s, row["stress_mismatch"])
        assert abs(row["sigma33_probe"] / net.sigma[2] - 1) < stress_tol
        # The fitted model reproduces the measured C to within its TI fit error: the fit is
        # exact on the TI projection P(C) (gma.fit.EXACT_TOL), so fitted and measured differ
        # by an entry of C - P(C), at most the symmetry defect ||C - P(C)|| (gma.tensors); C33
        # is its own projection, so err_C33 is the exact fit's residual alone.
        assert row["exact"] == 1
        assert all(abs(row["err_ti_" + k]) <= EXACT_TOL for k in TI6)
        assert abs(row["err_C33"]) <= EXACT_TOL
        measured = voigt_of(row)
        bound = row["symmetry_defect"] * tensor_norm(measured) + EXACT_TOL * abs(measured).max()
        for k in ORTHO9:
            assert abs(row["fit_" + k] - row[k]) <= bound, (s, k)
        assert "no_load_bearing" not in row["flags"]
    r4 = table[table["step"] == 4].iloc[0]
    r8 = table[table["step"] == 8].iloc[0]
    assert r4["micro_Kn"] > 0 and r4["micro_n_contacts"] == 1500
    assert "micro_missing" in r8["flags"] and r8["micro_Kn"] == 0.0


def test_fit_run_dir_on_disk(tmp_path, synthetic):
    rec, nets, _ = synthetic
    run = tmp_path / "run"
    w = RecordWriter(run, engine="pma")
    w.write_meta(scene=rec.meta["scene"])
    for _, srow in rec.steps.iterrows():
        s = int(srow["step"])
        w.append_probes(rec.probes[rec.probes["step"] == s].to_dict("records"))
        if s == 4:
            w.write_contacts(s, rec.contacts(4))
        row = srow.to_dict()
        row["step"] = s
        w.append_step(row)
    assert fitrun.fit_run_dir(run) == 0
    table = pd.read_csv(run / "fit.csv", keep_default_na=False)
    assert len(table) == 3
    num = table.drop(columns=["flags", "active", "probe_scheme", "uncertainty_source",
                              "determined", "undetermined"])
    assert np.all(np.isfinite(num.to_numpy(float)))
    back = fitrun.fit_record(read_record(run))
    assert np.allclose(back["Kn"], table["Kn"], rtol=1e-12)
