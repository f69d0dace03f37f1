"""Two run records compared file by file, equal except timings.

The tables a run leaves (steps.csv, probes.csv, tangent.csv, fit.csv) must agree as text in
every column but the seconds, and meta.json in every field but the timings and the
timestamps.  tests/data/records/ holds records made by the drivers the current one replaced;
tests/test_engine_records.py reruns tiny with gma.pma against it, and for the other scenes
and engines, from the repository root:

    .venv/bin/python -m gma packing tiny --out /tmp/cmp/tiny/packing.npz
    OPENBLAS_NUM_THREADS=1 yade -n -x -j1 yade_scripts/compact.py --scene scenes/tiny.toml \\
        --packing /tmp/cmp/tiny/packing.npz --out /tmp/cmp/tiny/yade --threads 1
    .venv/bin/python -m gma fit /tmp/cmp/tiny/yade
    .venv/bin/python tests/record_compare.py tests/data/records/tiny/yade /tmp/cmp/tiny/yade

(demo with pma: ``python -m gma packing demo ...``, ``python -m gma.pma compact
scenes/demo.toml --packing ... --out ...``, fit, compare with tests/data/records/demo/pma).
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

TABLES = ("steps.csv", "probes.csv", "tangent.csv", "fit.csv")
# wall-clock columns of the tables and meta.json fields that are times or dates
TIME_COLUMNS = frozenset({"seconds", "relax_seconds", "probe_seconds"})
TIME_FIELDS = frozenset({"timings", "created", "finished"})


def _read(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def compare_table(expected: Path, got: Path) -> list[str]:
    """Differences of one CSV table as lines naming file, row, step and column."""
    name = expected.name
    if not expected.exists() and not got.exists():
        return []
    if not expected.exists() or not got.exists():
        return [f"{name}: only in {'the expected record' if expected.exists() else 'the run'}"]
    h1, rows1 = _read(expected)
    h2, rows2 = _read(got)
    out = []
    if h1 != h2:
        out.append(f"{name}: columns {h1} != {h2}")
    if len(rows1) != len(rows2):
        out.append(f"{name}: {len(rows1)} rows expected, {len(rows2)} found")
    for i, (a, b) in enumerate(zip(rows1, rows2)):
        for col in h1:
            if col not in TIME_COLUMNS and a.get(col) != b.get(col):
                out.append(f"{name}: row {i} (step {a.get('step')}), {col}: expected "
                           f"{a.get(col)!r}, found {b.get(col)!r}")
    return out


def _scene_settings(meta: dict):
    """The stored scene's settings that differ from the defaults (what its hash covers): a
    key the schema gained since, at its default, is the same scene."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from gma import scene as scene_mod
    return scene_mod.from_dict(meta["scene"]).explicit_dict()


def compare_meta(expected: Path, got: Path) -> list[str]:
    m1 = json.loads(expected.read_text())
    m2 = json.loads(got.read_text())
    out = [f"meta.json {key}: expected {m1.get(key)!r}, found {m2.get(key)!r}"
           for key in sorted((set(m1) | set(m2)) - TIME_FIELDS - {"scene"})
           if m1.get(key) != m2.get(key)]
    if "scene" in m1 or "scene" in m2:
        s1, s2 = _scene_settings(m1), _scene_settings(m2)
        if s1 != s2:
            out.append(f"meta.json scene: expected settings {s1!r}, found {s2!r}")
    return out


def compare_records(expected_dir, run_dir) -> list[str]:
    """Every difference between two run records but the timings; empty when they agree."""
    expected_dir, run_dir = Path(expected_dir), Path(run_dir)
    out = []
    for name in TABLES:
        out += compare_table(expected_dir / name, run_dir / name)
    return out + compare_meta(expected_dir / "meta.json", run_dir / "meta.json")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: record_compare.py EXPECTED_RECORD RUN_DIR")
    diffs = compare_records(sys.argv[1], sys.argv[2])
    print("\n".join(diffs) if diffs else "equal except timings")
    sys.exit(1 if diffs else 0)
