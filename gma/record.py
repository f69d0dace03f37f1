"""The run record: one per engine and scene, the same for YADE and gma.pma.

Layout of ``runs/<scene>/<engine>/``::

    meta.json              engine, version, scene (normalised) and its hash, effects, timings
    steps.csv              one row per recorded loading step (STEP_COLUMNS first)
    probes.csv             one row per (probe point, perturbation, sign) (PROBE_COLUMNS first)
    contacts/step_NNNN.npz per contact arrays + positions and walls of that step
    state/                 engine checkpoints (engine-specific, for resume)
    writer.lock            while a writer runs: its pid, host, start time and command

One writer per run directory: ``RecordWriter`` takes ``writer.lock`` (a POSIX
record lock, held until the process ends or ``close()``; the kernel drops it
when the process dies, even by SIGKILL) before it reads or changes anything.
A second writer meets ``RecordLocked`` naming the holder; a lock file left by
a dead process is taken over with a note on stderr.  meta.json's ``resumes``
lists every resume: the step resumed after (null: from the start) and when.

Damage is always named: the readers (``read_record``, ``Record.contacts``,
``read_checkpoint_npz``) raise ``RecordError`` naming the file, the row and
the column of an empty, non-numeric, non-finite or out-of-range field
(FIELD_RANGES), of a probe point whose contacts file is missing, and of an
unreadable or missing checkpoint; the writer refuses a non-finite number.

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


# Columns that hold text (every other column must be a finite number).
TEXT_COLUMNS = ("probe", "flag", "state")
# What a field may hold, by column: (lowest, highest, which ends are open); missing: any
# finite number.  Only what the physics rules out (a negative energy, volume or count, a
# sign other than +-1), so that a damaged record is told from a strange one.
_NONNEG = (0.0, math.inf, "")
_POS = (0.0, math.inf, "low")
FIELD_RANGES = {
    "steps.csv": {"step": _NONNEG, "lx": _POS, "ly": _POS, "lz": _POS, "volume": _POS,
                  "energy_pp": _NONNEG, "energy_pw": _NONNEG, "energy": _NONNEG,
                  "W": _NONNEG, "rel_density": _POS, "n_contacts": _NONNEG,
                  "n_wall_contacts": _NONNEG, "coordination": _NONNEG, "n_rattlers": _NONNEG,
                  "iterations": _NONNEG, "converged": (0.0, 1.0, ""),
                  "probe_point": (0.0, 1.0, "")},
    "probes.csv": {"step": _NONNEG, "energy": _NONNEG, "iterations": _NONNEG,
                   "energy_pp": _NONNEG, "energy_pw": _NONNEG, "volume": _POS},
}
INTEGER_COLUMNS = ("step", "sign", "converged", "probe_point")
LOCK_NAME = "writer.lock"


class RecordError(RuntimeError):
    """A record file is malformed; the message names the file and the row."""


#: Marker file of a record kept without its contacts and checkpoints (make reference).
KEPT_WITHOUT_CONTACTS = "KEPT_WITHOUT_CONTACTS"


class RecordLocked(RecordError):
    """Another live process is writing the run directory (its lock names it)."""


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


def read_csv_rows(path: Path, required) -> tuple[list[str], list[dict], list[str]]:
    """(header, rows, dropped) of a record CSV: rows as dicts of strings, ``dropped`` the
    warnings of a cut last line (dropped, not an error); a missing file is (required, [], [])."""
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


def _same_scene_for_engine(meta: dict, scene) -> bool:
    """The record's stored scene and ``scene`` agree in every section its engine depends on
    (Scene.engine_hash): another engine's solver settings may differ."""
    from gma import scene as scene_mod
    engine = meta.get("engine", "")
    if engine not in scene_mod.ENGINE_SECTIONS or not isinstance(meta.get("scene"), dict):
        return False
    try:
        stored = scene_mod.from_dict(meta["scene"])
    except scene_mod.SceneError:
        return False
    if stored.hash != meta.get("scene_hash"):
        return False        # the stored scene is not the one the hash was taken of
    return stored.engine_hash(engine) == scene.engine_hash(engine)


def _check_hash(run_dir, meta: dict, scene) -> None:
    if meta.get("scene_hash") != scene.hash and not _same_scene_for_engine(meta, scene):
        done = (Path(run_dir) / "complete").exists()
        raise RecordError(
            f"{run_dir}: the record was made with scene hash {meta.get('scene_hash')}, the "
            f"scene{f' {scene.source}' if getattr(scene, 'source', '') else ''} now hashes to "
            f"{scene.hash}; the scene changed, so the record cannot be "
            f"{'reported with the new settings' if done else 'resumed'}: move or delete the "
            f"directory (or restore the scene) and run again")


def check_scene(run_dir, scene) -> None:
    """RecordError (the hash message) when the record in ``run_dir`` was made with another
    scene than ``scene``; nothing when there is no record."""
    meta_path = Path(run_dir) / "meta.json"
    if not meta_path.exists():
        return
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as exc:
        raise RecordError(f"{meta_path}: not valid JSON ({exc})") from None
    _check_hash(run_dir, meta, scene)


def check_field(path, row: int, column: str, text) -> float | str:
    """The value of one record CSV field, or RecordError naming file, row and column."""
    if column in TEXT_COLUMNS:
        return "" if text is None else str(text)
    where = f"{path}: row {row}, column {column}"
    if text is None or str(text).strip() == "":
        raise RecordError(f"{where}: empty field (a damaged record: restore the file, or delete "
                          f"the run directory and rerun `make compact`)")
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise RecordError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise RecordError(f"{where}: {text!r} is not finite (no engine writes that: the record "
                          f"is damaged; restore the file or rerun `make compact`)")
    lo, hi, open_ = FIELD_RANGES.get(Path(path).name, {}).get(column, (-math.inf, math.inf, ""))
    if column == "sign" and Path(path).name == "probes.csv" and v not in (1.0, -1.0):
        raise RecordError(f"{where}: {text!r} out of range (a sign is 1 or -1)")
    if v < lo or v > hi or (open_ == "low" and v == lo):
        rng = f"{'(' if open_ == 'low' else '['}{lo:g}, {hi:g}]"
        raise RecordError(f"{where}: {text!r} out of range {rng}")
    if column in INTEGER_COLUMNS and v != int(v):
        raise RecordError(f"{where}: {text!r} is not a whole number")
    return v


def check_finite_row(where: str, row: dict) -> None:
    """RecordError naming ``where`` and the column of a non-finite number in a row to write."""
    for k, v in row.items():
        if isinstance(v, (bool, np.bool_)):
            continue
        if isinstance(v, (int, float, np.integer, np.floating)) and not math.isfinite(float(v)):
            raise RecordError(f"{where}: {k} = {v} is not finite; not written")


class WriterLock:
    """``run_dir/writer.lock``: one writer per run directory (module docstring).

    A POSIX record lock (fcntl.lockf) on the file: held by this process until
    ``release()`` or its end, never inherited by a forked child, dropped by the
    kernel when the process dies.  The file says who holds it (JSON: pid,
    host, started, command).  Two writers of one directory in the same process
    share the lock (a count).  Never open the lock file otherwise while holding it:
    closing any descriptor of it drops a POSIX lock.
    """

    _held: dict = {}    # resolved path -> [fd, count] of this process

    def __init__(self, run_dir):
        self.path = Path(run_dir) / LOCK_NAME
        self.took_over = None       # the holder info of a stale lock taken over
        self._key = None

    @staticmethod
    def info(path) -> dict:
        try:
            return json.loads(Path(path).read_text() or "{}")
        except (OSError, ValueError):
            return {}

    def _holder_info(self, wait: float = 2.0) -> dict:
        # the holder writes its details right after it takes the lock: a second writer that
        # arrives in that instant waits for them rather than naming nobody
        deadline = time.monotonic() + wait
        info = self.info(self.path)
        while not info.get("pid") and time.monotonic() < deadline:
            time.sleep(0.02)
            info = self.info(self.path)
        return info

    @staticmethod
    def describe(info: dict) -> str:
        if not info:
            return "a process that left no details"
        return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started "
                f"{info.get('started', '?')}" + (f" (`{info['command']}`)"
                                                 if info.get("command") else ""))

    def acquire(self) -> "WriterLock":
        import atexit
        import fcntl
        import socket
        import sys

        key = os.path.realpath(self.path)
        held = WriterLock._held.get(key)
        if held is not None:
            held[1] += 1
            self._key = key
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                info = self._holder_info()
                pid = info.get("pid")
                alive = ""
                if isinstance(pid, int) and info.get("host") == socket.gethostname() \
                        and not _pid_alive(pid):
                    alive = " (that pid has ended; a process it started still holds the lock)"
                raise RecordLocked(
                    f"{self.path.parent}: another process is writing this run record: "
                    f"{self.describe(info)}{alive}; wait for it to finish, or stop it "
                    f"(kill {pid}) and run again, which resumes the record") from None
            # the holder that released it may have removed the file meanwhile: retry then
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        # read through our own descriptor: closing any other one of this file would drop
        # the POSIX lock (fcntl semantics)
        try:
            old = json.loads(os.pread(fd, 65536, 0).decode() or "{}")
        except ValueError:
            old = {}
        if not isinstance(old, dict):
            old = {}
        if old.get("pid"):
            self.took_over = old
            print(f"note: {self.path}: taking over the lock of {self.describe(old)}, which is no "
                  f"longer running (killed or crashed); its record is resumed", file=sys.stderr,
                  flush=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "command": " ".join(sys.argv)[:500]}
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps(me) + "\n").encode())
        os.fsync(fd)
        WriterLock._held[key] = [fd, 1]
        self._key = key
        atexit.register(self.release)
        return self

    def release_all(self) -> None:
        """Drop every share this process has of the lock of this directory (if any)."""
        key = os.path.realpath(self.path)
        held = WriterLock._held.get(key)
        if held is not None:
            held[1] = 1
            self._key = key
            self.release()

    def release(self) -> None:
        """Drop this writer's share of the lock; the last one removes the file."""
        if self._key is None:
            return
        held = WriterLock._held.get(self._key)
        key, self._key = self._key, None
        if held is None:
            return
        held[1] -= 1
        if held[1] > 0:
            return
        del WriterLock._held[key]
        fd = held[0]
        try:
            if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                os.unlink(self.path)
        except OSError:
            pass
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.lock = WriterLock(self.run_dir).acquire()
        try:
            self._open(meta_path, scene, resume, engine, engine_version, effects, engines_used)
        except BaseException:
            self.lock.release()
            raise

    def close(self) -> None:
        """Release the run directory's lock (also done when the process ends)."""
        self.lock.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _open(self, meta_path, scene, resume, engine, engine_version, effects, engines_used):
        resumed = False
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
            except ValueError as exc:
                raise RecordError(f"{meta_path}: not valid JSON ({exc}); restore it or delete "
                                  f"the run directory") from None
            resumed = not (self.run_dir / "complete").exists()
            if not resume:
                raise RecordError(
                    f"{self.run_dir}: a run record exists already; resume it (resume=True, "
                    f"what `make compact` does) or delete the directory to start over")
            if scene is not None:
                _check_hash(self.run_dir, meta, scene)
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
        self.contacts_dir.mkdir(exist_ok=True)
        self.state_dir.mkdir(exist_ok=True)
        self._steps_header, self._steps, dropped1 = read_csv_rows(
            self.run_dir / "steps.csv", STEP_COLUMNS)
        self._probes_header, self._probes, dropped2 = read_csv_rows(
            self.run_dir / "probes.csv", PROBE_COLUMNS)
        check_rows(self.run_dir / "steps.csv", self._steps_header, self._steps, STEP_COLUMNS)
        check_rows(self.run_dir / "probes.csv", self._probes_header, self._probes, PROBE_COLUMNS)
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
        if resumed:
            self.resume_entry = {"after_step": max(done) if done else None,
                                 "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            self.meta.setdefault("resumes", []).append(self.resume_entry)
        else:
            self.resume_entry = None
        self.write_meta()

    # --- queries ---

    def completed_steps(self) -> set[int]:
        """Step numbers whose row is in steps.csv."""
        return {int(r["step"]) for r in self._steps}

    def last_step(self):
        """The row (dict of strings) of the last complete step, or None."""
        return self._steps[-1] if self._steps else None

    def committed_rows(self) -> list[dict]:
        """The steps.csv rows committed so far (dicts of strings)."""
        return [dict(r) for r in self._steps]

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
        check_finite_row(f"steps.csv row for step {step}", row)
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
            check_finite_row(f"probes.csv row {row.get('step')}/{row.get('probe')}/"
                             f"{row.get('sign')}", row)
            self._probes_header = self._columns(PROBE_COLUMNS, self._probes_header, row)
            self._probes.append({k: _format(v) for k, v in row.items()})
        self._rewrite_probes()

    def write_contacts(self, step: int, arrays: dict) -> Path:
        """contacts/step_NNNN.npz from a dict with CONTACT_KEYS (and extras)."""
        missing = [k for k in CONTACT_KEYS if k not in arrays]
        if missing:
            raise RecordError(f"contacts of step {step}: missing arrays {missing}")
        path = self.contacts_dir / f"step_{step:04d}.npz"
        for k, v in arrays.items():
            a = np.asarray(v)
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                i = int(np.flatnonzero(~np.isfinite(a).reshape(len(a), -1).all(axis=1))[0]) \
                    if a.ndim else 0
                raise RecordError(f"contacts of step {step}: {k}[{i}] is not finite; not "
                                  f"written")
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
        return read_contacts(self.run_dir / "contacts" / f"step_{step:04d}.npz", step)


def read_contacts(path, step=None) -> dict:
    """The arrays of a contacts/step_NNNN.npz, or RecordError naming the file (missing,
    unreadable, lacking CONTACT_KEYS, an array of the wrong length) and the array and row
    of a non-finite number."""
    path = Path(path)
    if step is None:
        try:
            step = int(path.stem.split("_")[1])
        except (IndexError, ValueError):
            step = "?"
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
    for k, a in data.items():
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).reshape(max(len(a), 1) if a.ndim else 1,
                                                         -1).all(axis=1))
            raise RecordError(f"{path}: array {k}, row {int(bad[0])}: not finite (the "
                              f"file is damaged: restore it or rerun `make compact`)")
    n = len(data["id1"])
    bad = [k for k in CONTACT_KEYS if len(np.atleast_1d(data[k])) != n]
    if bad:
        raise RecordError(f"{path}: arrays {bad} do not have the {n} rows of id1")
    return data


def read_checkpoint_npz(path, key: str = "positions") -> np.ndarray:
    """An npz checkpoint's array ``key`` (gma.pma's state/step_NNNN.npz), or RecordError
    naming the file when it is missing, unreadable or holds a non-finite number."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            a = np.array(z[key], dtype=float)
    except FileNotFoundError:
        raise RecordError(f"{path}: missing checkpoint; delete the run directory to start "
                          f"over") from None
    except Exception as exc:  # zipfile.BadZipFile, KeyError, ValueError, EOFError, OSError
        raise RecordError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {exc}); "
                          f"delete the run directory to start over") from None
    if not np.isfinite(a).all():
        i = int(np.flatnonzero(~np.isfinite(a).reshape(len(a), -1).all(axis=1))[0])
        raise RecordError(f"{path}: checkpoint array {key}, row {i}: not finite")
    return a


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
        header, rows, dropped = read_csv_rows(run_dir / name, required)
        for msg in dropped:
            warnings.warn(msg)
        notes += dropped
        check_rows(run_dir / name, header, rows, required)
        frame = pd.DataFrame(rows, columns=header)
        for col in header:
            if col in TEXT_COLUMNS:
                frame[col] = frame[col].astype(object).where(frame[col].notna(), "").astype(str)
                continue
            frame[col] = pd.to_numeric(frame[col].replace("", np.nan))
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
    if len(steps):
        dup = steps["step"].duplicated()
        if dup.any():
            i = int(np.flatnonzero(dup.to_numpy())[0])
            raise RecordError(f"{run_dir / 'steps.csv'}: row {i + 1}, column step: step "
                              f"{int(steps['step'].iloc[i])} is recorded twice")
    # a record kept as reference data (make reference) holds the tables only, by design
    kept = (run_dir / KEPT_WITHOUT_CONTACTS).exists()
    if "probe_point" in steps.columns and not kept:
        # both engines write the contacts of every probe point before its step row
        for i, (s, pp) in enumerate(zip(steps["step"], steps["probe_point"]), start=1):
            path = run_dir / "contacts" / f"step_{int(s):04d}.npz"
            if pp == 1 and not path.exists():
                raise RecordError(f"{path}: missing: the contacts file of probe point step "
                                  f"{int(s)} ({run_dir / 'steps.csv'} row {i}, column "
                                  f"probe_point); restore it, or delete the run directory and "
                                  f"rerun `make compact`")
    return Record(run_dir, steps, probes, meta, notes)


def check_rows(path, header, rows, required) -> None:
    """RecordError naming file, row and column of the first bad field (check_field); an
    extra (engine-specific) column may be empty in a row that does not have it."""
    req = set(required)
    for i, row in enumerate(rows, start=1):
        for col in header:
            v = row.get(col)
            if col not in req and col not in TEXT_COLUMNS and (v is None or v == ""):
                continue
            check_field(path, i, col, v)


def read_csv_table(path, required=("step",), text=TEXT_COLUMNS):
    """A CSV table beside the record (tangent.csv, ...) as a DataFrame, every field checked
    like the record's (check_field: RecordError naming file, row and column); columns in
    ``text`` stay text."""
    import pandas as pd

    path = Path(path)
    if not path.exists():
        raise RecordError(f"{path}: missing")
    header, rows, dropped = read_csv_rows(path, required)
    for msg in dropped:
        warnings.warn(msg)
    for i, row in enumerate(rows, start=1):
        for col in header:
            if col in text:
                continue
            check_field(path, i, col, row.get(col))
    frame = pd.DataFrame(rows, columns=header)
    for col in header:
        if col in text:
            frame[col] = frame[col].astype(object).where(frame[col].notna(), "").astype(str)
        else:
            frame[col] = pd.to_numeric(frame[col])
    return frame


def _is_number(v) -> bool:
    try:
        float(v)
        return True
    except (TypeError, ValueError):
        return False
