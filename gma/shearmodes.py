"""A run record in the other shear-probe mode, derived from a finished one (issue 8).

``probes.shear_mode`` changes only how a *shear* probe meets the walls
(gma.geometry.deform): 'tilt' rotates the walls with the affine deformation,
'slide' maps the particles affinely and gives the box only the normal part of
the increment, which for the pure shear probes 23, 13, 12 leaves the walls
where they are.  The compaction path and the normal probes (11, 22, 33 and
the normal pairs) are the same in both modes, so a record in the other mode
is derived from a finished one by re-probing the shear perturbations of each
probe-point checkpoint::

    python -m gma shear-modes runs/small/pma            # -> runs/small-slide/pma/
    make shear-modes SCENE=small ENGINE=yade            # the same through make

The derived record ``runs/<scene>-<mode>/<engine>/`` is complete and fits
with ``python -m gma fit``: meta.json with the scene in the new mode (name
``<scene>-<mode>``, its own hash) and a ``derived_from`` entry; steps.csv and
contacts/ copied; probes.csv with the normal rows copied and the shear rows
recomputed; for gma.pma also tangent.csv and the contacts' C_hessian /
C_affine / C_nonaffine recomputed in the new mode (the exact tangent
System.tangent(shear_mode=mode)).  Engines: gma.pma re-probes its
``state/step_NNNN.npz`` here; YADE re-probes ``state/step_NNNN.yade.gz`` with
``yade -n -x yade_scripts/probe.py --shear-mode MODE --probes 23,13,12``
(one YADE process per probe point; its JSON is kept in ``shear_probes/`` and
reused when the derivation is run again, so an interrupted derivation resumes).

What the slide tangent is.  With the walls unchanged by a shear increment,
the relaxed energy E*(e) = min_y Phi(y, e) of a shear e is the energy of the
same walls with the particles free, i.e. E*(e) = E*(0) for every pure shear
near a strict minimum: C44 = C55 = C66 = 0 and no shear-normal coupling,
exactly; the affine (unrelaxed) part is large and the non-affine relaxation
cancels it.  A relaxed slide probe returns to the equilibrium, so its energy
change is the relaxation's noise.  See tests/test_shear_modes.py.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from gma import geometry, record
from gma import scene as scene_mod
from gma.conventions import PROBE_SETS, STRAIN_COLUMNS, strain_tensor
from gma.yade_process import PROBE, yade_command

MODES = ("tilt", "slide")
REPO = Path(__file__).resolve().parent.parent


def shear_probe_names(probe_set: str) -> tuple[str, ...]:
    """Names of the perturbations of a probe set with a shear component."""
    return tuple(n for n, u in PROBE_SETS[probe_set] if any(float(v) for v in u[3:]))


def derived_dir(run_dir, mode: str) -> Path:
    """runs/<scene>/<engine> -> runs/<scene>-<mode>/<engine>."""
    run_dir = Path(run_dir)
    return run_dir.parent.parent / f"{run_dir.parent.name}-{mode}" / run_dir.name


# the writer moved to gma.scene; the old name stays for the callers that import it here
scene_toml = scene_mod.to_toml


def mode_scene(sc, mode: str):
    """The scene ``sc`` in shear mode ``mode``, named <name>-<mode> (tilt keeps the name)."""
    if mode not in MODES:
        raise ValueError(f"shear mode {mode!r}: must be one of {MODES}")
    name = sc.name if mode == "tilt" else f"{sc.name}-{mode}"
    return sc.with_changes(scene={"name": name}, probes={"shear_mode": mode})


# --------------------------------------------------------------------------
# gma.pma

def pma_shear_probes(run_dir, step: int, sc, names, log=None) -> tuple[list, object, dict]:
    """Relax the perturbations ``names`` of probe point ``step`` of a gma.pma record
    in scene ``sc``'s shear mode; returns (probe rows, Tangent in that mode,
    contact-file updates)."""
    from gma.packing import load_packing
    from gma.pma import driver, kernel
    from gma.pma.minimize import NewtonOptions
    from gma.pma.system import System

    run_dir = Path(run_dir)
    mode = sc.probes.shear_mode
    z = record.read_contacts(run_dir / "contacts" / f"step_{step:04d}.npz", step)
    radii = np.array(z["radii"])
    eps = float(z["eps33"])
    x = driver.load_checkpoint(run_dir / "state" / f"step_{step:04d}.npz")
    law = kernel.Law.from_scene(sc)
    A, c, pts, nrm = driver.scene_die(sc, eps)
    system = System(radii, law, pts, nrm, c, ordering=sc.pma.ordering)
    V = geometry.volume(A)
    tan = system.tangent(x, V, mode)
    E0 = sum(kernel.energies(system.contacts(x), law))
    phi_e = kernel.strain_derivatives(system.contacts(x), law, x, c, pts, nrm, mode).phi_e
    pr = sc.probes
    keys0 = driver.contact_keys(system.contacts(x))
    rows = []
    unit = dict(PROBE_SETS[pr.set])
    try:
        for name in names:
            for sign in driver.probe_signs(pr.scheme):
                t0 = time.perf_counter()
                de = [pr.magnitude * sign * float(u) for u in unit[name]]
                A2, c2, x2 = geometry.deform(A, c, x, strain_tensor(de), mode)
                system.set_walls(*geometry.walls(A2, c2), c2)
                r = system.relax(x2, sc.pma.tolerance,
                                 NewtonOptions(max_iterations=sc.pma.max_iterations),
                                 factor=tan.factor)
                xr = r.x.reshape(-1, 3)
                driver.check_state(system, xr, f"step {step}, probe {name} {sign:+d} ({mode})")
                cc = system.contacts(xr)
                epp, epw = kernel.energies(cc, law)
                rows.append({"step": step, "probe": name, "sign": sign,
                             **dict(zip(STRAIN_COLUMNS, de)), "energy": epp + epw,
                             "residual": r.residual, "iterations": r.iterations,
                             "seconds": time.perf_counter() - t0,
                             "flag": "" if r.converged else "not_converged",
                             "energy_pp": epp, "energy_pw": epw, "volume": geometry.volume(A2),
                             "magnitude": pr.magnitude,
                             "contacts_changed": int(len(np.setxor1d(keys0, driver.contact_keys(cc))))})
    finally:
        system.set_walls(pts, nrm, c)
    driver.flag_rearrangements(rows, E0, phi_e, driver.tangent_K(tan),
                               floor_abs=driver.energy_floor(law, system.radius))
    for row in rows:
        row.pop("q", None)
    if log:
        log(f"  step {step} (eps33 = {eps:.4f}): {len(rows)} {mode} probes, C44 = "
            f"{tan.hessian[3, 3]:.4g} Pa (tangent)")
    return rows, tan, {"C_hessian": tan.hessian, "C_affine": tan.affine,
                       "C_nonaffine": tan.nonaffine}


# --------------------------------------------------------------------------
# YADE

def yade_shear_probes(run_dir, step: int, scene_path, names, mode: str, json_path,
                      yade: str = "yade", threads: int = 1, log=None) -> list:
    """Probe rows of ``names`` at probe point ``step`` of a YADE record, from
    yade_scripts/probe.py (reused from ``json_path`` when it exists)."""
    json_path = Path(json_path)
    if not json_path.exists():
        state = Path(run_dir) / "state" / f"step_{step:04d}.yade.gz"
        if not state.exists():
            raise record.RecordError(f"{state}: no checkpoint of probe point {step}")
        cmd = yade_command(PROBE, ["--scene", scene_path, "--state", state, "--out", json_path,
                                   "--probes", ",".join(names), "--shear-mode", mode,
                                   "--quiet"], threads=threads if threads > 1 else None,
                           yade=yade)
        t0 = time.time()
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if res.returncode != 0 or not json_path.exists():
            raise RuntimeError(f"{' '.join(cmd)}: exit {res.returncode}\n{res.stderr[-2000:]}")
        if log:
            log(f"  step {step}: YADE {mode} probes in {time.time() - t0:.0f} s")
    data = json.loads(json_path.read_text())
    if data.get("shear_mode") != mode:
        raise record.RecordError(f"{json_path}: shear mode {data.get('shear_mode')!r}, wanted "
                                 f"{mode!r}; delete it")
    rows = data["rows"]
    for r in rows:
        r["step"] = step
    return rows


# --------------------------------------------------------------------------
# the derived record

def derive(run_dir, out_dir=None, mode: str = "slide", yade: str = "yade", log=print,
           partial: bool = False) -> Path:
    """Write the record of ``run_dir`` in shear mode ``mode`` (module docstring); returns it.

    ``partial``: derive from a record still running (its committed steps); the derived
    record is then not marked complete and says so in meta.json (derived_from.partial)."""
    run_dir = Path(run_dir)
    src, src_complete, base = _source(run_dir, mode, partial)
    meta = src.meta
    engine = meta["engine"]
    sc = mode_scene(base, mode)
    out = Path(out_dir) if out_dir else derived_dir(run_dir, mode)
    # the work area: YADE's JSON per probe point (kept, so a rerun resumes)
    work = out.parent / f".{out.name}.derive"
    if _up_to_date(run_dir, out, work, src_complete, log):
        return out
    names = shear_probe_names(base.probes.set)
    t_start = time.time()
    work.mkdir(parents=True, exist_ok=True)
    scene_path = work / "scene.toml"
    scene_path.write_text(scene_mod.to_toml(sc))
    if out.exists():
        shutil.rmtree(out)        # an unfinished derived record: rebuilt from the pieces
    writer = record.RecordWriter(out, engine, scene=sc, resume=False,
                                 engine_version=meta.get("engine_version", ""),
                                 effects=meta.get("effects", ()),
                                 engines_used=meta.get("engines_used", ()))
    _, step_rows, _ = record.read_csv_rows(run_dir / "steps.csv", record.STEP_COLUMNS)
    _, probe_rows, _ = record.read_csv_rows(run_dir / "probes.csv", record.PROBE_COLUMNS)
    probe_steps = sorted({int(r["step"]) for r in probe_rows})
    reprobe = _shear_prober(engine, run_dir, out, sc, names, scene_path, work, yade, log)
    log(f"shear-modes: {run_dir} -> {out}: {len(probe_steps)} probe points, probes "
        f"{', '.join(names)} in mode {mode!r} ({engine})")
    n_new = _copy_steps(writer, src, step_rows, probe_rows, probe_steps, names, reprobe)
    seconds = time.time() - t_start
    writer.write_meta(
        derived_from={"run_dir": str(run_dir), "scene_hash": meta.get("scene_hash"),
                      "from_shear_mode": base.probes.shear_mode, "shear_mode": mode,
                      "recomputed_probes": list(names), "recomputed_rows": n_new,
                      "copied": "steps.csv, contacts/, the normal probe rows",
                      "command": f"python -m gma shear-modes {run_dir} --mode {mode}",
                      "seconds": seconds, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                      "partial": not src_complete,
                      "last_step": int(step_rows[-1]["step"]) if step_rows else -1},
        timings={**meta.get("timings", {}), "derive_s": seconds})
    writer.close()
    if src_complete:
        record.atomic_write_bytes(out / "complete", b"")
    log(f"shear-modes: {out} {'complete' if src_complete else 'written (partial: the source run is not complete)'}"
        f" ({n_new} probe rows recomputed, {seconds:.0f} s)")
    return out


def _source(run_dir: Path, mode: str, partial: bool):
    """(record, whether it is complete, its scene) of a record that can be derived in
    ``mode``; a RecordError or ValueError says why not."""
    src_complete = (run_dir / "complete").exists()
    if not src_complete and not partial:
        raise record.RecordError(f"{run_dir}: not complete (finish `make compact` first, or "
                                 f"pass --partial)")
    src = record.read_record(run_dir)
    engine = src.meta.get("engine")
    if engine not in ("pma", "yade"):
        raise record.RecordError(f"{run_dir}/meta.json: engine {engine!r}, not pma or yade")
    base = scene_mod.from_dict(src.meta["scene"], source=f"{run_dir}/meta.json")
    if base.probes.shear_mode == mode:
        raise ValueError(f"{run_dir}: already in shear mode {mode!r}")
    return src, src_complete, base


def _up_to_date(run_dir: Path, out: Path, work: Path, src_complete: bool, log) -> bool:
    """Whether ``out`` is complete and newer than the source record.  An older one is derived
    again, its work area removed: the probe rows kept there are the old source's."""
    src_time = (run_dir / ("complete" if src_complete else "steps.csv")).stat().st_mtime
    if not (out / "complete").exists():
        return False
    if (out / "complete").stat().st_mtime >= src_time:
        log(f"{out}: complete already, newer than {run_dir} (delete it to derive again)")
        return True
    log(f"{out}: older than {run_dir}: derived again")
    shutil.rmtree(work, ignore_errors=True)
    return False


def _shear_prober(engine: str, run_dir: Path, out: Path, sc, names, scene_path: Path,
                  work: Path, yade: str, log):
    """reprobe(step, eps33, contact arrays or None) -> the probe rows of ``names`` at probe
    point ``step`` in ``sc``'s shear mode.  gma.pma's also appends the tangent of that mode
    to out/tangent.csv and puts its C_hessian, C_affine, C_nonaffine into the arrays."""
    if engine == "pma":
        from gma.pma.driver import TangentTable
        tangents = TangentTable(out / "tangent.csv", set())

        def reprobe(k, eps33, arrays):
            new, tan, upd = pma_shear_probes(run_dir, k, sc, names, log=log)
            if arrays is not None and "C_hessian" in arrays:
                arrays.update(upd)
            tangents.append(k, eps33, tan)
            return new
        return reprobe

    def reprobe(k, eps33, arrays):
        return yade_shear_probes(run_dir, k, scene_path, names, sc.probes.shear_mode,
                                 work / f"step_{k:04d}.json", yade=yade,
                                 threads=int(sc.yade.threads), log=log)
    return reprobe


def _copy_steps(writer, src, step_rows, probe_rows, probe_steps, names, reprobe) -> int:
    """Every step of the source into ``writer``: its row and contacts copied, at the probe
    points the probe rows of ``names`` from reprobe, the others copied; returns the number
    of rows recomputed."""
    contact_steps = set(src.contact_steps())
    n_new = 0
    for srow in step_rows:
        k = int(srow["step"])
        arrays = None
        if k in contact_steps:
            arrays = src.contacts(k)
        if k in probe_steps:
            new = reprobe(k, float(srow["eps33"]), arrays)
            kept = [r for r in probe_rows if int(r["step"]) == k and r["probe"] not in names]
            if arrays is not None:
                writer.write_contacts(k, arrays)
            writer.append_probes(kept + new)
            n_new += len(new)
        elif arrays is not None:
            writer.write_contacts(k, arrays)
        writer.append_step(srow)
    return n_new


def main_cli(args) -> int:
    """``python -m gma shear-modes RUN_DIR [--mode slide] [--out DIR] [--yade yade]``."""
    derive(args.run_dir, args.out, args.mode, yade=args.yade,
           log=lambda m: print(m, flush=True), partial=args.partial)
    return 0

