"""gma.ensemble member naming and analysis.sizes aggregation (no compaction: synthetic fit tables)."""
from __future__ import annotations

import json

import pandas as pd

from analysis import sizes
from gma import ensemble
from gma import scene as scene_mod

from conftest import SCENES


def test_members_seed_and_size_dirs():
    base = scene_mod.load(SCENES / "tiny.toml")
    m = ensemble.members(base, [1, 2], [150, 300])
    assert [n for n, _ in m] == ["tiny-seed1", "tiny-seed2", "tiny-seed1-n300", "tiny-seed2-n300"]
    sc = dict(m)["tiny-seed2-n300"]
    assert sc.particles.seed == 2 and sc.particles.count == 300 and sc.name == "tiny-seed2-n300"


def test_size_table_mean_and_sd_over_seeds(tmp_path):
    for name, count, c33 in (("tiny-seed1", 150, 1.0e8), ("tiny-seed2", 150, 3.0e8),
                             ("tiny-seed1-n300", 300, 2.0e8)):
        d = tmp_path / name / "pma"
        d.mkdir(parents=True)
        (d / "meta.json").write_text(json.dumps({"scene": {"particles": {"count": count}}}))
        pd.DataFrame([{"step": 5, "eps33": 0.3, "C33": c33, "Kn": 1e9, "flags": ""}]).to_csv(
            d / "fit.csv", index=False)
    t = sizes.size_table("tiny", runs=tmp_path)
    r = t[(t["quantity"] == "C33")].set_index("count")
    assert r.loc[150, "mean"] == 2.0e8 and r.loc[150, "seeds"] == 2
    assert abs(r.loc[150, "sd"] - 2 ** 0.5 * 1e8) < 1
    assert r.loc[300, "mean"] == 2.0e8
    res = sizes.write_size_effect("tiny", runs=tmp_path, reports=tmp_path / "rep")
    assert "| 300 | 1 |" in res["md"].read_text()


def test_report_shows_the_size_effect(tmp_path):
    from analysis.report import build_report
    for name, count, c33 in (("tiny-seed1", 150, 1.0e8), ("tiny-seed2", 150, 3.0e8),
                             ("tiny-seed1-n300", 300, 2.0e8)):
        d = tmp_path / "runs" / name / "pma"
        d.mkdir(parents=True)
        (d / "meta.json").write_text(json.dumps({"scene": {"particles": {"count": count}}}))
        pd.DataFrame([{"step": 5, "eps33": 0.3, "C33": c33, "Kn": 1e9, "flags": ""}]).to_csv(
            d / "fit.csv", index=False)
    sizes.write_size_effect("tiny", runs=tmp_path / "runs", reports=tmp_path / "reports")
    res = build_report("tiny", runs=[tmp_path / "runs"], out=tmp_path / "reports")
    md = res["md"].read_text()
    assert "## Packing size and seeds" in md
    assert "| 150 | 2 |  | 200 +/- 1.4e+02 |" in md and "| 300 | 1 |  | 200 |" in md
