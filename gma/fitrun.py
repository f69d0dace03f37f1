"""The fit table of a run record: ``runs/<scene>/<engine>/fit.csv``.

For every probe point (a step with rows in probes.csv and a row in
steps.csv; or, in a gma.pma record with pma.probes = 'hessian', a row in
tangent.csv: its exact tangent is fitted instead, flag ``hessian_tangent``)
:func:`fit_record`

1. reconstructs C from the probe energies (:func:`gma.probes.stiffness_from_probes`):
   E_0 = steps.energy, V = steps.volume (the reference volume of the point),
   sigma = the full wall stress of the step's contacts file
   (:func:`wall_stress_from_contacts`: frictionless walls still give shear
   stress through the moment of their forces; with probes.shear_mode 'slide'
   its normal part only, since the box then does not shear), or (sigma11, sigma22, sigma33)
   from steps.csv with the shear taken as 0 where there is no contacts file,
   the scheme of the scene (meta.scene.probes.scheme;
   if the rows do not fit it, the scheme the rows allow);
2. fits the five GMA parameters to it (:func:`gma.fit.fit`), with the probe
   error estimates as measurement errors;
3. adds the contact estimates of :func:`gma.micro.estimate` (prefix
   ``micro_``) when the step has a contacts file.

Columns (one row per probe point; no NaN and no inf anywhere)::

    step, eps33, rel_density,
    C11 C22 C33 C44 C55 C66 C12 C13 C23       measured (Pa)
    Kn, Ks, a20, a40, a20p                    fitted (Pa, Pa, -, -, -)
    fit_C11 .. fit_C23                        the fitted model's components (Pa)
    err_C11 .. err_C23                        (fit - measured) / |measured|
    flags                                     ';'-joined (probes and fit)
    sd_Kn, sd_Ks, sd_a20, sd_a40, sd_a20p     parameter standard deviations, propagated from
                                              the measurement errors sd_C11 .. sd_C23: the
                                              probes' numerical error and the record's sample
                                              noise from its TI defect (gma.stats), combined;
                                              ``uncertainty_source`` says which entered
    then: ti_C11 ti_C33 ti_C44 ti_C12 ti_C13 ti_C66 (the TI data of the fit),
    err_ti_*, sd_C11 .. sd_C23 (measurement errors, Pa), uncertainty_source,
    symmetry_noise (the relative sample noise r of gma.stats.symmetry_noise),
    n_determined, determined, undetermined (gma.fit.determined_combinations: the parameter
    combinations C known to 1 % fixes to 10 %, with their sd, and the others), exact (0/1),
    n_exact, objective, condition, rank, identifiable (0/1), active
    (';'-joined), margin_xi, margin_xip, corr_<p>_<q> (upper triangle),
    symmetry_defect, probe_condition, probe_scheme, sigma11_probe ..
    sigma12_probe (Pa, the probe stress; 0 where not determined),
    stress_mismatch, volume, energy, micro_* (gma.micro.estimate).

Values that would be undefined are 0 with a flag instead of NaN:
``no_load_bearing`` (unjammed point: C = 0, parameters 0), ``micro_none``
(micro estimates NaN: no usable contact), ``micro_missing`` (no contacts
file at that step, while others have one), ``probe_error`` (probe rows
that no scheme accepts), ``nonfinite:<column>`` (anything else); an
infinite condition number is written as 1e300.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from gma import geometry, micro, stats
from gma.conventions import ORTHO9, VOIGT_LABELS
from gma.fit import PARAM_NAMES, TI6, determined_combinations, fit
from gma.probes import DEFAULT_ENERGY_NOISE, stiffness_from_probes
from gma.tensors import Stiffness

INF_CONDITION = 1e300


def _probe_setting(meta: dict, key: str, default=None):
    """scene.probes.<key> of a record's meta.json (default when absent)."""
    sc = (meta or {}).get("scene") or {}
    return (sc.get("probes") or {}).get(key, default)


def wall_stress_from_contacts(contacts) -> np.ndarray | None:
    """(3, 3) Pa, compression positive: gma.geometry.wall_stress of a contacts file's wall rows.

    Frictionless walls push along their normals only, yet the stress has shear
    components: the wall forces are not spread evenly over a wall (their moment),
    0.3-0.5 % of sigma_33 in the paper-sized box.  A one-sided probe needs them: a
    shear probe's first-order energy 2 sigma_23 h V is then 10^4-10^5 times its
    second-order one, and taking sigma_23 = 0 puts that into C44.  None when the
    file lacks what is needed (positions, or wall rows)."""
    need = ("id1", "id2", "branch", "normal", "fn", "positions", "volume")
    if contacts is None or any(k not in contacts for k in need):
        return None
    wall = np.asarray(contacts["id2"]) < 0
    if not wall.any():
        return None
    x = np.asarray(contacts["positions"], float)[np.asarray(contacts["id1"])[wall]]
    points = x + np.asarray(contacts["branch"], float)[wall]
    on_wall = np.asarray(contacts["fn"], float)[wall, None] * np.asarray(contacts["normal"], float)[wall]
    return geometry.wall_stress(on_wall, points, float(contacts["volume"]))


def _probe_point(rows: pd.DataFrame, step_row, scheme, energy_noise, contacts=None,
                 shear_mode: str = "tilt"):
    E0 = float(step_row["energy"])
    V = float(step_row["volume"])
    full = wall_stress_from_contacts(contacts)
    if full is not None and shear_mode == "slide":
        # the box takes only the normal part of a probe: the walls do no work in shear
        full = np.diag(np.diag(full))
    sigma = full if full is not None else [float(step_row[k]) for k in
                                           ("sigma11", "sigma22", "sigma33")]
    try:
        return stiffness_from_probes(rows, E0, V, sigma=sigma, scheme=scheme,
                                     energy_noise=energy_noise), []
    except ValueError as exc:
        first = str(exc)
    try:
        res = stiffness_from_probes(rows, E0, V, sigma=sigma, scheme=None,
                                    energy_noise=energy_noise)
        return res, [f"scheme {scheme!r} refused ({first}); used {res.scheme!r}"]
    except ValueError as exc:
        return None, [f"probe rows unusable: {first}; {exc}"]


def _no_probe_columns(probe_scheme: str) -> dict:
    """The probe columns of a point that has no probe stiffness."""
    return {"symmetry_defect": 0.0, "probe_condition": 0.0, "probe_scheme": probe_scheme,
            "stress_mismatch": 0.0, **{f"sigma{lab}_probe": 0.0 for lab in VOIGT_LABELS}}


def _hessian_measurement(C_hessian, flags: list):
    """(C, sd, source, fit, probe columns) of a point fitted to its exact Hessian tangent."""
    C = np.asarray(C_hessian, dtype=float)
    flags.append("hessian_tangent")
    if not C.any():
        flags.append("no_load_bearing")
    # exact for this packing, but one packing is one sample: its own TI defect is the
    # estimate of its sample noise (gma.stats)
    meas_sd = stats.symmetry_sd(Stiffness(C).components())
    return C, meas_sd, "symmetry_defect", fit(C, sd=meas_sd), _no_probe_columns("hessian")


def _unusable_measurement(flags: list):
    """(C, sd, source, fit, probe columns) of a point whose probe rows no scheme accepts."""
    flags += ["probe_error", "no_load_bearing"]
    C = np.zeros((6, 6))
    return C, {k: 0.0 for k in ORTHO9}, "none", fit(C), _no_probe_columns("")


def _probe_measurement(pr, scheme, flags: list):
    """(C, sd, source, fit, probe columns) of a point's probe stiffness."""
    flags += list(pr.flags)
    if scheme is not None and pr.scheme != scheme and "central_incomplete" not in flags:
        # the record's scheme could not be used (e.g. a central record that lost its
        # '-' rows): the point stands on another scheme, and says so
        flags.append("central_incomplete" if scheme == "central" else "scheme_fallback")
    C = pr.C
    # the probes' own numerical error and the sample noise of the packing, independent
    defect = stats.symmetry_sd(Stiffness(C).components())
    meas_sd = {k: math.hypot(float(pr.error[k]), defect[k]) for k in ORTHO9}
    probe_extra = {"symmetry_defect": pr.symmetry_defect, "probe_condition": pr.condition,
                   "probe_scheme": pr.scheme, "stress_mismatch": pr.sigma_mismatch,
                   **{f"sigma{lab}_probe": float(pr.sigma[i]) if pr.sigma_known[i] else 0.0
                      for i, lab in enumerate(VOIGT_LABELS)}}
    return C, meas_sd, "probe_error+symmetry_defect", fit(pr, sd=meas_sd), probe_extra


def _fit_columns(res, C: np.ndarray, meas_sd: dict, source: str) -> dict:
    """The columns of a fit result, from the parameters to the correlations, in table order
    (``flags`` holds its place, filled in last)."""
    out: dict = dict(Stiffness(C).components())
    for p in PARAM_NAMES:
        out[p] = res.params[p]
    for k in ORTHO9:
        out["fit_" + k] = res.fitted[k]
    for k in ORTHO9:
        out["err_" + k] = res.rel_error[k]
    out["flags"] = ""
    for p in PARAM_NAMES:
        out["sd_" + p] = res.sd[p]
    for k in TI6:
        out["ti_" + k] = res.measured[k]
    for k in TI6:
        out["err_ti_" + k] = res.rel_error["ti_" + k]
    for k in ORTHO9:
        out["sd_" + k] = float(meas_sd.get(k, 0.0))
    combos = determined_combinations(res)
    out["n_determined"] = sum(c["fixed"] for c in combos)
    out["determined"] = "; ".join(f"{c['text']} ({c['sd']:.2g})" for c in combos if c["fixed"])
    out["undetermined"] = "; ".join(f"{c['text']} ({c['sd']:.2g})" for c in combos
                                    if not c["fixed"] and math.isfinite(c["sd"]))
    out["uncertainty_source"] = source if res.uncertainty_source != "none" else "none"
    noise = stats.symmetry_noise(Stiffness(C).components())
    out["symmetry_noise"] = noise if math.isfinite(noise) else 0.0
    out.update({"exact": int(res.exact), "n_exact": res.n_exact, "objective": res.objective,
                "condition": res.condition if math.isfinite(res.condition) else INF_CONDITION,
                "rank": res.rank, "identifiable": int(res.identifiable),
                "active": ";".join(res.active), "margin_xi": res.margin_xi,
                "margin_xip": res.margin_xip})
    for i, p in enumerate(PARAM_NAMES):
        for j in range(i + 1, len(PARAM_NAMES)):
            out[f"corr_{p}_{PARAM_NAMES[j]}"] = float(res.corr[i, j])
    return out


def _micro_columns(contacts, volume: float, flags: list) -> dict:
    """The ``micro_`` columns of gma.micro.estimate (0 where undefined, flag 'micro_none')."""
    est = micro.estimate(contacts, volume)
    if any(isinstance(v, float) and math.isnan(v) for v in est.values()):
        flags.append("micro_none")
    return {"micro_" + k: 0.0 if not math.isfinite(float(v)) else float(v)
            for k, v in est.items()}


def _zero_nonfinite(out: dict, flags: list) -> None:
    """Every non-finite float of ``out`` set to 0, each named by a 'nonfinite:' flag."""
    for k, v in list(out.items()):
        if isinstance(v, (float, np.floating)) and not math.isfinite(v):
            out[k] = 0.0
            flags.append(f"nonfinite:{k}")


def fit_row(step_row, rows: pd.DataFrame | None, scheme=None, contacts=None,
            energy_noise: float = DEFAULT_ENERGY_NOISE, shear_mode: str = "tilt",
            C_hessian: np.ndarray | None = None) -> tuple[dict, list]:
    """One fit.csv row (dict) for a probe point, and notes (list of str).

    With ``rows`` None and ``C_hessian`` (6, 6) Pa given (a gma.pma record with
    pma.probes = 'hessian': tangent.csv, no probes), the exact tangent is what is
    fitted: flag 'hessian_tangent', probe_scheme 'hessian', measurement errors 0.
    """
    out: dict = {"step": int(step_row["step"]), "eps33": float(step_row["eps33"]),
                 "rel_density": float(step_row["rel_density"])}
    flags: list[str] = []
    if rows is None:
        pr, notes = None, []
    else:
        pr, notes = _probe_point(rows, step_row, scheme, energy_noise, contacts, shear_mode)
    if pr is None and C_hessian is not None:
        C, meas_sd, source, res, probe_extra = _hessian_measurement(C_hessian, flags)
    elif pr is None:
        C, meas_sd, source, res, probe_extra = _unusable_measurement(flags)
    else:
        C, meas_sd, source, res, probe_extra = _probe_measurement(pr, scheme, flags)
    out.update(_fit_columns(res, C, meas_sd, source))
    flags += list(res.flags)
    out.update(probe_extra)
    out["volume"] = float(step_row["volume"])
    out["energy"] = float(step_row["energy"])
    if contacts is not None:
        out.update(_micro_columns(contacts, float(step_row["volume"]), flags))
    _zero_nonfinite(out, flags)
    out["flags"] = ";".join(dict.fromkeys(flags))
    return out, notes + list(getattr(pr, "notes", ()))


def fit_record(record, energy_noise: float = DEFAULT_ENERGY_NOISE,
               tangent: pd.DataFrame | None = None) -> pd.DataFrame:
    """The fit.csv table (module docstring) of a run record.

    ``record``: anything with ``.steps`` and ``.probes`` (DataFrames with the
    record columns), ``.meta`` (dict; meta['scene']['probes']['scheme'])
    and optionally ``.contact_steps()`` / ``.contacts(step)``
    (gma.record.Record).  ``tangent``: gma.pma's tangent.csv; a probe point
    with a tangent row and no probe rows (pma.probes = 'hessian') is fitted to
    its exact Hessian tangent (hess_ columns).  Rows sorted by step.
    """
    steps = record.steps
    probes = record.probes
    meta = getattr(record, "meta", {})
    scheme = _probe_setting(meta, "scheme")
    shear_mode = _probe_setting(meta, "shear_mode", "tilt")
    contact_steps = set()
    if hasattr(record, "contact_steps"):
        contact_steps = set(int(s) for s in record.contact_steps())
    rows = []
    hessian = {}
    if tangent is not None and len(tangent):
        hessian = {int(r["step"]): tangent_matrix(r) for _, r in tangent.iterrows()}
    if (len(probes) == 0 and not hessian) or len(steps) == 0:
        return pd.DataFrame(columns=["step", "eps33", "rel_density", *ORTHO9, *PARAM_NAMES,
                                     *("fit_" + k for k in ORTHO9),
                                     *("err_" + k for k in ORTHO9), "flags",
                                     *("sd_" + p for p in PARAM_NAMES)])
    by_step = ({int(s): g for s, g in probes.groupby(probes["step"].astype(int))}
               if len(probes) else {})
    step_rows = {int(r["step"]): r for _, r in steps.iterrows()}
    for s in sorted(set(by_step) | set(hessian)):
        if s not in step_rows:
            continue
        contacts = record.contacts(s) if s in contact_steps else None
        row, _ = fit_row(step_rows[s], by_step.get(s), scheme, contacts, energy_noise,
                         shear_mode, C_hessian=hessian.get(s))
        rows.append(row)
    table = pd.DataFrame(rows)
    micro_cols = [c for c in table.columns if c.startswith("micro_")]
    if micro_cols:
        missing = table[micro_cols].isna().all(axis=1)
        table[micro_cols] = table[micro_cols].fillna(0.0)
        table.loc[missing, "flags"] = [";".join(filter(None, (f, "micro_missing")))
                                       for f in table.loc[missing, "flags"]]
    return table.reset_index(drop=True)


def tangent_matrix(row) -> np.ndarray:
    """(6, 6) Pa from a tangent.csv row's hess_Cij columns (upper triangle, Voigt)."""
    C = np.zeros((6, 6))
    for i in range(6):
        for j in range(i, 6):
            C[i, j] = C[j, i] = float(row[f"hess_C{i + 1}{j + 1}"])
    return C


def write_table(table: pd.DataFrame, path) -> Path:
    """Write ``table`` to ``path`` atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    table.to_csv(tmp, index=False, float_format="%.17g")
    os.replace(tmp, path)
    return path


def fit_run_dir(run_dir, out=None, scene=None) -> int:
    """``python -m gma fit RUN_DIR``: read the record, write RUN_DIR/fit.csv (or ``out``).

    ``scene`` (a scene file): refuse a record made with another scene hash (RecordError)."""
    from gma.record import check_scene, read_csv_table, read_record

    record = read_record(run_dir)
    if scene is not None:
        from gma import scene as scene_mod
        check_scene(run_dir, scene_mod.load(scene))
    tangent_path = Path(run_dir) / "tangent.csv"
    tangent = read_csv_table(tangent_path) if tangent_path.exists() else None
    table = fit_record(record, tangent=tangent)
    path = write_table(table, Path(out) if out else Path(run_dir) / "fit.csv")
    n_flag = int((table["flags"] != "").sum()) if len(table) else 0
    n_exact = int(table["exact"].sum()) if "exact" in table else 0
    print(f"{path}: {len(table)} probe points, {n_exact} fitted exactly, "
          f"{n_flag} with flags")
    return 0
