"""gma.study (make study): the error measures, the recommendation rule, and the quick
mode end to end on a shortened tiny scene with both engines (YADE: marked yade and slow)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from gma import study

from conftest import REPO, SCENES, require_yade

# The shortened tiny scene: five increments of 0.05, one probe point at 0.25 (at 0.12,
# reached by increments of 0.02, YADE's state was marginal: C44 of the exact tangent
# 5e-4 of C11, and a probe rearranged it).
SCENE_CHANGES = (("name = \"tiny\"", "name = \"tiny_study\""),
                 ("final_eps33 = 0.30", "final_eps33 = 0.25"),
                 ("increment = 0.01", "increment = 0.05"),
                 ("probe_eps33 = [0.20, 0.25, 0.30]", "probe_eps33 = [0.25]"),
                 ("max_steps = 100000", "max_steps = 20000"))
# YADE (central, h = 1e-4, tolerance 1e-5) against the exact tangent of its own configuration.
# Documented: the relative (Frobenius) error of central probes at h = 1e-4 stays below 1.4e-3
# for every mean contact strain >= 1e-3 at the energy noise YADE leaves (docs/notes_fit.md).
# That is what is tested, from the study's per-component errors.  (err_C, the worst single
# component relative to itself, is no fixed multiple of it: 1.7-2.6 times on one sample of the
# state, 10 times on another, where C66 is 6 % of C11.)  Measured: 5e-4; a wrong sign, factor
# or component order gives order 1.
CENTRAL_ERROR_H1E4 = 1.4e-3


def _frobenius_error(row, ref) -> float:
    """||C - C_ref|| / ||C_ref|| over the nine orthotropic components, from a study row's
    err_<k> (each relative to max(|C_k^ref|, C_FLOOR max |C^ref|), gma.study) and the
    reference C."""
    c_ref = np.array([ref[k] for k in study.ORTHO9], dtype=float)
    denom = np.maximum(np.abs(c_ref), study.C_FLOOR * np.abs(c_ref).max())
    err = np.array([row[f"err_{k}"] for k in study.ORTHO9]) * denom
    return float(np.linalg.norm(err) / np.linalg.norm(c_ref))


def test_c_errors_are_relative_per_component_with_a_floor():
    ref = np.diag([100.0, 100.0, 200.0, 10.0, 10.0, 0.0])
    C = ref.copy()
    C[2, 2] = 202.0          # 1 %
    C[5, 5] = 0.1            # against the floor 1e-3 * 200 = 0.2: 0.5
    e = study.c_errors(C, ref)
    assert e["err_C33"] == pytest.approx(0.01)
    assert e["err_C66"] == pytest.approx(0.5)
    assert e["err_C"] == pytest.approx(0.5)
    assert e["err_C11"] == 0.0


def test_param_errors_relative_for_moduli_absolute_for_fabric():
    ref = {"Kn": 1e9, "Ks": 1e8, "a20": -0.2, "a40": 0.5, "a20p": 0.3}
    p = {"Kn": 1.02e9, "Ks": 1e8, "a20": -0.25, "a40": 0.5, "a20p": 0.3}
    e = study.param_errors(p, ref)
    assert e["err_Kn"] == pytest.approx(0.02)
    assert e["err_a20"] == pytest.approx(0.05)
    assert e["err_params"] == pytest.approx(0.05)


def test_settings_include_the_scene_value_and_change_one_knob_at_a_time():
    base = {"tolerance": 3e-5, "damping": 0.5, "magnitude": 2e-5, "scheme": "central",
            "threads": 1}
    plan = study.settings_for(base, {"tolerance": [1e-3, 1e-6], "scheme": ["one-sided"]})
    tol = [v for k, v, _ in plan if k == "tolerance"]
    assert tol == sorted([1e-3, 1e-6, 3e-5])
    for knob, value, setting in plan:
        assert setting[knob] == value
        assert all(setting[k] == base[k] for k in base if k != knob)


def test_recommend_takes_the_cheapest_value_within_the_targets():
    rows = [("tolerance", 1e-3, 1.0, 0.2, 0.3), ("tolerance", 1e-4, 2.0, 5e-3, 6e-3),
            ("tolerance", 1e-5, 2.1, 1e-3, 1e-3), ("tolerance", 1e-6, 4.0, 1e-4, 1e-4),
            ("scheme", "central", 2.0, 1e-3, 1e-3), ("scheme", "one-sided", 1.0, 0.05, 0.05)]
    t = pd.DataFrame([{"engine": "yade", "knob": k, "value": v, "seconds": s, "err_C": c,
                       "err_params": p} for k, v, s, c, p in rows])
    best = study.recommend(t, "yade", {"tolerance": 1e-5, "scheme": "central"})
    # 1e-4 and 1e-5 both meet 1 %, 2.1 s is within 15 % of 2.0 s: the more accurate 1e-5
    assert best == {"tolerance": 1e-5, "scheme": "central"}
    best = study.recommend(t, "yade", {"tolerance": 1e-5, "scheme": "central"}, 0.1, 0.1)
    assert best == {"tolerance": 1e-5, "scheme": "one-sided"}


def _scene(tmp_path):
    text = (SCENES / "tiny.toml").read_text()
    for a, b in SCENE_CHANGES:
        assert a in text, a
        text = text.replace(a, b)
    path = tmp_path / "tiny_study.toml"
    path.write_text(text)
    return path


@pytest.mark.yade
@pytest.mark.slow
def test_quick_study_on_tiny_both_engines_and_the_report(tmp_path, tiny_packing):
    require_yade()
    scene = _scene(tmp_path)
    run = tmp_path / "runs" / "tiny_study"
    run.mkdir(parents=True)
    tiny_packing.save(run / "packing.npz")
    yade = subprocess.Popen(["yade", "-n", "-x", str(REPO / "yade_scripts" / "compact.py"),
                             "--scene", str(scene), "--packing", str(run / "packing.npz"),
                             "--out", str(run / "yade")], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    pma = subprocess.run([sys.executable, "-m", "gma.pma", "compact", str(scene), "--packing",
                          str(run / "packing.npz"), "--out", str(run / "pma")], cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    out, _ = yade.communicate(timeout=600)
    assert pma.returncode == 0, pma.stdout[-2000:] + pma.stderr[-2000:]
    assert yade.returncode == 0, out[-3000:]

    r = subprocess.run([sys.executable, "-m", "gma", "study", str(scene), "--runs",
                        str(tmp_path / "runs"), "--out", str(tmp_path / "reports"),
                        "--mode", "quick"], cwd=REPO, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "left ~" in r.stdout                       # progress with the time left
    t = pd.read_csv(tmp_path / "reports" / "tiny_study" / "study.csv")
    assert list(t.columns[:6]) == list(study.STUDY_COLUMNS)
    assert set(t["engine"]) == {"yade", "pma"}
    for eng, knobs in (("yade", {"tolerance", "scheme", "magnitude", "combined"}),
                       ("pma", {"tolerance", "magnitude", "probes", "combined"})):
        assert knobs <= set(t.loc[t["engine"] == eng, "knob"]), eng
    assert (t["seconds"] > 0).all()
    assert np.isfinite(t["err_C"]).all() and (t["err_C"] >= 0).all()
    assert (t["recommended"] == 1).sum() == 2
    y = t[t["engine"] == "yade"]
    base = y[(y["knob"] == "scheme") & (y["value"] == "central")].iloc[0]
    one = y[(y["knob"] == "scheme") & (y["value"] == "one-sided")].iloc[0]
    ref = pd.read_csv(tmp_path / "reports" / "tiny_study" / "study_reference.csv")
    assert _frobenius_error(base, ref.set_index("engine").loc["yade"]) < CENTRAL_ERROR_H1E4
    assert one["iterations"] < base["iterations"]     # half the relaxations
    hess = t[(t["engine"] == "pma") & (t["knob"] == "probes") & (t["value"] == "hessian")]
    assert hess["err_C"].iloc[0] < 1e-6               # the reference itself, 1e-9 vs 1e-11
    pts = pd.read_csv(tmp_path / "reports" / "tiny_study" / "study_points.csv")
    assert pts["step"].nunique() == 1                 # quick: the densest point only
    assert (ref["displacement_R"] < 1e-2).all()      # YADE's state barely moves

    rep = subprocess.run([sys.executable, "-m", "analysis", "report", "tiny_study", "--runs",
                          str(tmp_path / "runs"), "--out", str(tmp_path / "reports")],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stdout[-2000:] + rep.stderr[-2000:]
    md = (tmp_path / "reports" / "tiny_study" / "report.md").read_text()
    section = md.split("What accuracy costs", 1)[1]
    assert "Recommended setting per engine" in section
    assert (tmp_path / "reports" / "tiny_study" / "study_pareto.png").stat().st_size > 0
