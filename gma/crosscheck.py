"""Cross-check of a record's probe stiffness against the exact tangent of its own states.

    python -m gma crosscheck RUN_DIR      # -> RUN_DIR/tangent_check.csv

For every probe point of a record with a contacts file (YADE's or gma.pma's), the state
the engine relaxed to (positions and walls of ``contacts/step_NNNN.npz``, or positions and
cell for a periodic cell) is rebuilt in gma.pma with the scene's law, and its exact tangent C = (Phi_ee - Xi^T H^-1 Xi) / V is
computed twice: at the recorded positions (``at_record``), and after gma.pma relaxes the
state to its own tolerance from there (``relaxed``; a Newton polish of a state that was
relaxed to the engine's tolerance, so it stays in the same basin: the energy change is in
the table).  The probe C of the record's fit table is then compared component by
component: ``rel_<C>`` = (probe - tangent_relaxed) / |tangent_relaxed|.  This isolates the
probe method (finite strain probes, relaxation tolerance, one-sided differences) from the
path: both use the same packing state.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from gma.conventions import ORTHO9, VOIGT_INDEX

#: Agreement the cross-check reports against: the probe C within 2 % of the exact tangent.
AGREEMENT_TOL = 0.02


def _scene_of(run_dir: Path):
    from gma import scene as scene_mod
    own = run_dir.parent / "scene.toml"
    if own.is_file():
        return scene_mod.load(own)
    shipped = Path(__file__).resolve().parent.parent / "scenes" / f"{run_dir.parent.name}.toml"
    if shipped.is_file():
        return scene_mod.load(shipped)
    raise FileNotFoundError(f"{run_dir}: no scene file ({own} or {shipped}); the scene is "
                            f"needed for the contact law")


def tangent_of_state(contacts_path, scene) -> dict:
    """Exact tangents of one recorded state: at the record and after a gma.pma relaxation
    (between the record's walls, or in its periodic cell when the contacts file has
    ``cell``)."""
    from gma import geometry
    from gma.pma import driver
    from gma.pma.kernel import Law

    with np.load(contacts_path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    law = Law.from_scene(scene)
    radii = np.asarray(data["radii"], float)
    if "cell" in data:
        from gma.pma.periodic import PeriodicSystem
        system = PeriodicSystem(radii, law.n_pp, np.asarray(data["cell"], float),
                                ordering=scene.pma.ordering)

        def measure(x):
            return system.measure(x)

        def tangent(x):
            t = system.tangent(x)
            return t.C, t.flags
    else:
        from gma.pma.system import System
        wp, wn = np.asarray(data["wall_points"], float), np.asarray(data["wall_normals"], float)
        system = System(radii, law, wp, wn, wp.mean(axis=0), ordering=scene.pma.ordering)
        V = float(data["volume"])

        def measure(x):
            return system.measure(x, V)

        def tangent(x):
            t = system.tangent(x, V)
            return t.hessian, t.flags
    floor = geometry.unjammed_energy_floor(system.n, law.n_pp, system.radius)
    x0 = np.asarray(data["positions"], float)
    r = driver.relax_increment(system, x0, scene, floor)
    x1 = r.x.reshape(-1, 3)
    (C0, flags0), (C1, flags1) = tangent(x0), tangent(x1)
    return {"at_record": C0, "relaxed": C1, "energy_record": measure(x0)["energy"],
            "energy_relaxed": measure(x1)["energy"], "converged": bool(r.converged),
            "flags": ";".join(dict.fromkeys(list(flags0) + list(flags1))),
            "max_move": float(np.max(np.linalg.norm(x1 - x0, axis=1)))}


def crosscheck(run_dir, log=print) -> pd.DataFrame:
    """The tangent_check table of a record (module docstring)."""
    from gma.record import read_record
    run_dir = Path(run_dir)
    scene = _scene_of(run_dir)
    fit_path = run_dir / "fit.csv"
    if not fit_path.is_file():
        raise FileNotFoundError(f"{fit_path} is missing: run `python -m gma fit {run_dir}` first")
    fit = pd.read_csv(fit_path)
    rec = read_record(run_dir)
    have = set(int(s) for s in rec.contact_steps())
    rows = []
    for _, fr in fit.sort_values("step").iterrows():
        s = int(fr["step"])
        if s not in have:
            continue
        path = run_dir / "contacts" / f"step_{s:04d}.npz"
        t = tangent_of_state(path, scene)
        row = {"step": s, "eps33": float(fr["eps33"]), "energy_record": t["energy_record"],
               "energy_relaxed": t["energy_relaxed"],
               "energy_change": (t["energy_relaxed"] - t["energy_record"])
               / max(abs(t["energy_record"]), 1e-300),
               "max_move_over_R": t["max_move"] / float(scene.particles.radius),
               "pma_converged": int(t["converged"]), "tangent_flags": t["flags"],
               "probe_flags": str(fr.get("flags", "") if isinstance(fr.get("flags", ""), str) else "")}
        worst = 0.0
        for k in ORTHO9:
            tr = float(t["relaxed"][VOIGT_INDEX[k]])
            row[f"probe_{k}"] = float(fr[k])
            row[f"tangent_{k}"] = tr
            row[f"tangent_record_{k}"] = float(t["at_record"][VOIGT_INDEX[k]])
            rel = (float(fr[k]) - tr) / max(abs(tr), 1e-300)
            row[f"rel_{k}"] = rel
            worst = max(worst, abs(rel))
        row["max_rel"] = worst
        row["within_tol"] = int(worst <= AGREEMENT_TOL)
        rows.append(row)
        log(f"{run_dir}: step {s} (eps33 = {row['eps33']:.3f}): probe C against the exact tangent "
            f"of the same state: max |rel| {100 * worst:.2f} % (energy change on polishing "
            f"{row['energy_change']:.1e})")
    return pd.DataFrame(rows)


def crosscheck_run_dir(run_dir) -> int:
    from gma.fitrun import write_table
    table = crosscheck(run_dir)
    out = write_table(table, Path(run_dir) / "tangent_check.csv")
    n_ok = int(table["within_tol"].sum()) if len(table) else 0
    med = float(np.median(table["max_rel"])) if len(table) else math.nan
    print(f"{out}: {len(table)} probe points, {n_ok} within {AGREEMENT_TOL:.0%} in every "
          f"component (median of the worst component {100 * med:.2f} %)")
    return 0
