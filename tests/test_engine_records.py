"""The compaction driver reproduces the kept records (tests/data/records/README.md).

tests/data/records/<scene>/<engine>/ holds the tables and meta.json of tiny (gma.pma and
YADE) and demo (gma.pma): tiny/yade made by the engine-specific driver before gma.compaction,
the pma records by the current code (the driver reproduced the former pma records exactly
before the minimisers' own dot product changed their round-off).  tiny with gma.pma is rerun
here; tests/record_compare.py says how to rerun the others.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from record_compare import compare_records

RECORDS = Path(__file__).parent / "data" / "records"


@pytest.mark.slow
def test_tiny_pma_record_equals_the_kept_one_but_the_timings(tiny_scene, tiny_packing, tmp_path):
    from gma.fitrun import fit_run_dir
    from gma.pma import driver

    packing = tmp_path / "packing.npz"
    tiny_packing.save(packing)
    out = tmp_path / "pma"
    driver.compact(tiny_scene, packing, out, log=lambda line: None)
    assert fit_run_dir(out) == 0
    assert compare_records(RECORDS / "tiny" / "pma", out) == []


@pytest.mark.slow
def test_tiny_pma_record_is_the_same_compiled_for_another_cpu(tiny_scene, tiny_packing,
                                                              tmp_path):
    """The same record with numba compiling for a generic x86-64 (SSE2, no FMA) instead of
    this machine's CPU: no compiled sum depends on the vector width (gma.pma.minimize's
    _dot_rows), so the kept record holds on any CPU, not only on the kind it was made on."""
    import os
    import subprocess
    import sys
    from conftest import REPO
    from gma.fitrun import fit_run_dir

    packing = tmp_path / "packing.npz"
    tiny_packing.save(packing)
    out = tmp_path / "pma"
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(tmp_path / "cache"),
               OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-m", "gma.pma", "compact",
                           str(REPO / "scenes" / "tiny.toml"), "--packing",
                           str(packing), "--out", str(out)], env=env, capture_output=True,
                          text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr[-2000:]
    assert fit_run_dir(out) == 0
    assert compare_records(RECORDS / "tiny" / "pma", out) == []


@pytest.mark.yade
@pytest.mark.slow
def test_tiny_yade_record_equals_the_kept_one_but_the_timings(tiny_packing, tmp_path):
    """The walled YADE scene (yadelib.Sim) is built and driven as when the kept record was
    made: same bodies, engines, functors and order of operations, so the same bits."""
    import subprocess
    import sys

    from conftest import REPO, SCENES, require_yade
    require_yade()
    packing = tmp_path / "packing.npz"
    tiny_packing.save(packing)
    out = tmp_path / "yade"
    r = subprocess.run(["yade", "-n", "-x", "-j1", str(REPO / "yade_scripts" / "compact.py"),
                        "--scene", str(SCENES / "tiny.toml"), "--packing", str(packing),
                        "--out", str(out), "--threads", "1"], cwd=REPO, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    fit = subprocess.run([sys.executable, "-m", "gma", "fit", str(out)], cwd=REPO,
                         capture_output=True, text=True)
    assert fit.returncode == 0, fit.stderr[-2000:]
    assert compare_records(RECORDS / "tiny" / "yade", out) == []


def test_the_comparison_names_a_changed_value_and_ignores_the_seconds(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(RECORDS / "tiny" / "pma", run)
    steps = run / "steps.csv"
    lines = steps.read_text().splitlines()
    header = lines[0].split(",")
    row = lines[5].split(",")
    row[header.index("seconds")] = "123.0"
    steps.write_text("\n".join(lines[:5] + [",".join(row)] + lines[6:]) + "\n")
    assert compare_records(RECORDS / "tiny" / "pma", run) == []
    row[header.index("energy")] = repr(float(row[header.index("energy")]) * (1 + 1e-15))
    steps.write_text("\n".join(lines[:5] + [",".join(row)] + lines[6:]) + "\n")
    diffs = compare_records(RECORDS / "tiny" / "pma", run)
    assert len(diffs) == 1 and diffs[0].startswith("steps.csv: row 4 (step 4), energy:"), diffs
