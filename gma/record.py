"""The run record: one per engine and scene, the same for YADE and gma.pma.

Layout of ``runs/<scene>/<engine>/``::

    meta.json              engine, version, scene (normalised) and its hash, effects, timings
    steps.csv              one row per recorded loading step (STEP_COLUMNS first)
    probes.csv             one row per (probe point, perturbation, sign) (PROBE_COLUMNS first)
    contacts/step_NNNN.npz per contact arrays + positions and walls of that step
    state/                 engine checkpoints (engine-specific, for resume)

Atomicity: every file is written to a temporary file in the same folder and
renamed over the old one, so a killed run never leaves a half-written file.
A step is complete when its row is in steps.csv: an engine writes the
contacts, the probe rows and its checkpoint of a step first and the step row
last.  Probe rows of a step with no step row are left-overs of an interrupted
probe point: the reader drops them with a warning and ``RecordWriter`` with
``resume=True`` removes them before the engine redoes that point.

The writer uses the standard library and numpy only (it runs inside YADE);
the reader returns pandas DataFrames (pandas is imported lazily).
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import time
import warnings
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 1

STEP_COLUMNS = (
    "step", "eps33", "lx", "ly", "lz", "volume", "energy_pp", "energy_pw", "energy", "W",
    "sigma11", "sigma22", "sigma33", "rel_density", "n_contacts", "n_wall_contacts",
    "coordination", "n_rattlers", "residual", "seconds",
)
# Columns both engines add after the required ones.
STEP_EXTRA_COLUMNS = ("converged", "iterations", "probe_point")

PROBE_COLUMNS = (
    "step", "probe", "sign", "de11", "de22", "de33", "de23", "de13", "de12", "energy",
    "residual", "iterations", "seconds", "flag",
)

CONTACT_KEYS = ("id1", "id2", "branch", "normal", "overlap", "kn", "fn", "is_wall")
"""Per-contact arrays of contacts/step_NNNN.npz (Nc rows each):

id1, id2   int; particle ids, a wall is -1 - wall_id (-1..-6, gma.conventions)
branch     (Nc, 3) m; centre of id1 to centre of id2; for a wall contact the
           centre to the foot of the perpendicular on the wall plane
normal     (Nc, 3) unit vector from id1 towards id2 (towards the wall)
overlap    m; 2R - d between spheres, R - distance to the plane at a wall
kn         N/m; tangent normal stiffness dF/d(overlap)
fn         N; normal force magnitude (>= 0, compression)
is_wall    bool
Also in each file: positions (N, 3) m, radii (N,) m, wall_points (6, 3) m and
wall_normals (6, 3) (inward unit normals), volume m^3, eps33, step.
"""


class RecordError(RuntimeError):
    """A record file is malformed; the message names the file and the row."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _format(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "1" if value else "0"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return str(value)


def _csv_text(columns, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_format(row.get(c, "")) for c in columns])
    return buf.getvalue()


def _read_csv_rows(path: Path, required) -> tuple[list[str], list[dict], list[str]]:
    """Rows of a record CSV as dicts of strings; a cut last line is dropped with a warning."""
    if not path.exists():
        return list(required), [], []
    text = path.read_text()
    lines = text.split("\n")
    dropped = []
    if lines and lines[-1] == "":
        lines = lines[:-1]
    elif lines:
        # No newline at the end: the last line was cut in the middle of a write.
        dropped.append(f"{path}: row {len(lines) - 1} is incomplete (no line end) and was dropped")
        lines = lines[:-1]
    if not lines:
        raise RecordError(f"{path}: empty file, no header row")
    header = next(csv.reader([lines[0]]))
    missing = [c for c in required if c not in header]
    if missing:
        raise RecordError(f"{path}: header row lacks the columns {missing}")
    rows = []
    for i, line in enumerate(lines[1:], start=1):
        fields = next(csv.reader([line]))
        if len(fields) != len(header):
            if i == len(lines) - 1:
                dropped.append(f"{path}: row {i} has {len(fields)} of {len(header)} fields and "
                               f"was dropped")
                continue
            raise RecordError(f"{path}: row {i} has {len(fields)} fields, the header has "
                              f"{len(header)}; the file is corrupted (delete the run directory "
                              f"or restore the file)")
        rows.append(dict(zip(header, fields)))
    return header, rows, dropped


class RecordWriter:
    """Writes one engine's run record, step by step, atomically.

    ``resume=False`` refuses to touch an existing record (nothing already
    computed is overwritten): pass ``resume=True`` to continue it, or delete
    the directory.  With ``resume=True`` and a record of another scene hash it
    refuses as well.
    """

    def __init__(self, run_dir, engine: str, scene=None, resume: bool = False,
                 engine_version: str = "", effects=(), engines_used=()):
        self.run_dir = Path(run_dir)
        self.engine = engine
        self.contacts_dir = self.run_dir / "contacts"
        self.state_dir = self.run_dir / "state"
        meta_path = self.run_dir / "meta.json"
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            if not resume:
                raise RecordError(
                    f"{self.run_dir}: a run record exists already; resume it (resume=True, "
                    f"what `make compact` does) or delete the directory to start over")
            if scene is not None and meta.get("scene_hash") != scene.hash:
                raise RecordError(
                    f"{self.run_dir}: the record was made with scene hash "
                    f"{meta.get('scene_hash')}, the scene now hashes to {scene.hash}; the scene "
                    f"changed, so the record cannot be resumed: move or delete the directory")
            self.meta = meta
        else:
            self.meta = {
                "schema_version": SCHEMA_VERSION,
                "engine": engine,
                "engine_version": engine_version,
                "scene_name": scene.name if scene is not None else "",
                "scene_hash": scene.hash if scene is not None else "",
                "scene": scene.to_dict() if scene is not None else {},
                "effects": list(effects),
                "engines_used": list(engines_used),
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "timings": {},
            }
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.contacts_dir.mkdir(exist_ok=True)
        self.state_dir.mkdir(exist_ok=True)
        self._steps_header, self._steps, dropped1 = _read_csv_rows(
            self.run_dir / "steps.csv", STEP_COLUMNS)
        self._probes_header, self._probes, dropped2 = _read_csv_rows(
            self.run_dir / "probes.csv", PROBE_COLUMNS)
        for msg in dropped1 + dropped2:
            warnings.warn(msg + " (it is recomputed on resume)")
        done = self.completed_steps()
        stale = [r for r in self._probes if int(r["step"]) not in done]
        if stale:
            warnings.warn(f"{self.run_dir / 'probes.csv'}: dropping {len(stale)} probe rows of "
                          f"the interrupted probe point(s) "
                          f"{sorted({int(r['step']) for r in stale})}")
            self._probes = [r for r in self._probes if int(r["step"]) in done]
        if dropped1 or dropped2 or stale:
            self._rewrite_steps()
            self._rewrite_probes()
        self.write_meta()

    # --- queries ---

    def completed_steps(self) -> set[int]:
        """Step numbers whose row is in steps.csv."""
        return {int(r["step"]) for r in self._steps}

    def last_step(self):
        """The row (dict of strings) of the last complete step, or None."""
        return self._steps[-1] if self._steps else None

    def state_path(self, step: int, suffix: str) -> Path:
        """Engine checkpoint path of a step, e.g. state/step_0007.yade.gz."""
        return self.state_dir / f"step_{step:04d}{suffix}"

    # --- writes ---

    def _columns(self, required, header, row):
        cols = list(header) if header else list(required)
        for c in required:
            if c not in cols:
                cols.append(c)
        for c in row:
            if c not in cols:
                cols.append(c)
        return cols

    def _rewrite_steps(self):
        atomic_write_bytes(self.run_dir / "steps.csv",
                            _csv_text(self._steps_header, self._steps).encode())

    def _rewrite_probes(self):
        atomic_write_bytes(self.run_dir / "probes.csv",
                            _csv_text(self._probes_header, self._probes).encode())

    def append_step(self, row: dict) -> None:
        """Commit a step: its contacts, probes and checkpoint must be written already."""
        missing = [c for c in STEP_COLUMNS if c not in row]
        if missing:
            raise RecordError(f"steps.csv row for step {row.get('step')}: missing {missing}")
        step = int(row["step"])
        if step in self.completed_steps():
            raise RecordError(f"steps.csv: step {step} is recorded already")
        for k, v in row.items():
            if isinstance(v, (float, np.floating)) and not math.isfinite(v):
                raise RecordError(f"steps.csv row for step {step}: {k} = {v} is not finite")
        self._steps_header = self._columns(STEP_COLUMNS, self._steps_header, row)
        self._steps.append({k: _format(v) for k, v in row.items()})
        self._rewrite_steps()

    def append_probes(self, rows: list[dict]) -> None:
        """Add probe rows (of the step about to be committed)."""
        for row in rows:
            missing = [c for c in PROBE_COLUMNS if c not in row]
            if missing:
                raise RecordError(f"probes.csv row {row.get('step')}/{row.get('probe')}: "
                                  f"missing {missing}")
            self._probes_header = self._columns(PROBE_COLUMNS, self._probes_header, row)
            self._probes.append({k: _format(v) for k, v in row.items()})
        self._rewrite_probes()

    def write_contacts(self, step: int, arrays: dict) -> Path:
        """contacts/step_NNNN.npz from a dict with CONTACT_KEYS (and extras)."""
        missing = [k for k in CONTACT_KEYS if k not in arrays]
        if missing:
            raise RecordError(f"contacts of step {step}: missing arrays {missing}")
        path = self.contacts_dir / f"step_{step:04d}.npz"
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        atomic_write_bytes(path, buf.getvalue())
        return path

    def write_meta(self, **fields) -> None:
        """Update meta.json (shallow merge; 'timings' merges its keys)."""
        timings = fields.pop("timings", None)
        self.meta.update(fields)
        if timings:
            self.meta.setdefault("timings", {}).update(timings)
        atomic_write_bytes(self.run_dir / "meta.json",
                            (json.dumps(self.meta, indent=2, sort_keys=True) + "\n").encode())


class Record:
    """A run record read back: .steps, .probes (DataFrames), .meta (dict), .contacts(step)."""

    def __init__(self, run_dir, steps, probes, meta, warnings_=()):
        self.run_dir = Path(run_dir)
        self.steps = steps
        self.probes = probes
        self.meta = meta
        self.warnings = list(warnings_)

    @property
    def engine(self) -> str:
        return self.meta.get("engine", self.run_dir.name)

    def contact_steps(self) -> list[int]:
        done = set(int(s) for s in self.steps["step"]) if len(self.steps) else set()
        out = []
        for p in sorted(self.run_dir.glob("contacts/step_*.npz")):
            try:
                s = int(p.stem.split("_")[1])
            except (IndexError, ValueError):
                continue
            if s in done:
                out.append(s)
        return out

    def contacts(self, step: int) -> dict:
        path = self.run_dir / "contacts" / f"step_{step:04d}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise RecordError(f"{path}: no contacts file for step {step}") from None
        except Exception as exc:  # zipfile.BadZipFile, ValueError, EOFError ...
            raise RecordError(f"{path}: unreadable contacts file ({exc})") from None
        missing = [k for k in CONTACT_KEYS if k not in data]
        if missing:
            raise RecordError(f"{path}: missing arrays {missing}")
        return data


def read_record(run_dir) -> Record:
    """Read a run record.  A cut last row is dropped with a warning naming it;
    any other damage raises RecordError naming the file and the row."""
    import pandas as pd

    run_dir = Path(run_dir)
    meta_path = run_dir / "meta.json"
    if not meta_path.exists():
        raise RecordError(f"{run_dir}: no meta.json, not a run record (run `make compact` first)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise RecordError(f"{meta_path}: not valid JSON ({exc})") from None
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise RecordError(f"{meta_path}: schema_version {meta.get('schema_version')}, this code "
                          f"reads {SCHEMA_VERSION}")
    notes = []
    frames = {}
    for name, required in (("steps.csv", STEP_COLUMNS), ("probes.csv", PROBE_COLUMNS)):
        header, rows, dropped = _read_csv_rows(run_dir / name, required)
        for msg in dropped:
            warnings.warn(msg)
        notes += dropped
        frame = pd.DataFrame(rows, columns=header)
        for col in header:
            if col in ("probe", "flag"):
                frame[col] = frame[col].astype(object).where(frame[col].notna(), "").astype(str)
                continue
            try:
                frame[col] = pd.to_numeric(frame[col])
            except (ValueError, TypeError):
                bad = next(i for i, v in enumerate(frame[col], start=1)
                           if not _is_number(v))
                raise RecordError(f"{run_dir / name}: row {bad}, column {col}: "
                                  f"{frame[col].iloc[bad - 1]!r} is not a number") from None
        frames[name] = frame
    steps, probes = frames["steps.csv"], frames["probes.csv"]
    done = set(steps["step"].astype(int)) if len(steps) else set()
    if len(probes):
        stale = ~probes["step"].astype(int).isin(done)
        if stale.any():
            msg = (f"{run_dir / 'probes.csv'}: {int(stale.sum())} rows of unfinished probe "
                   f"point(s) {sorted(set(probes.loc[stale, 'step'].astype(int)))} were dropped")
            warnings.warn(msg)
            notes.append(msg)
            probes = probes[~stale].reset_index(drop=True)
    return Record(run_dir, steps, probes, meta, notes)


def _is_number(v) -> bool:
    try:
        float(v)
        return True
    except (TypeError, ValueError):
        return False
