"""What accuracy costs in time: ``python -m gma study SCENE`` -> reports/<scene>/study.csv.

For each engine and each knob that trades accuracy for time, one knob is
changed at a time from the scene's own settings (the baseline), at two probe
points of the scene's finished records (the middle and the densest one), and
each setting's stiffness C_ij and fitted GMA parameters are compared with a
converged reference against the wall seconds the setting took.

Reference (per engine and probe point, independent of every knob)
    The exact Hessian tangent ``gma.pma.system.System.tangent`` of the same
    configuration: the engine's positions at that probe point (YADE: its
    ``contacts/step_NNNN.npz``; pma: its ``state/step_NNNN.npz``) relaxed by
    gma.pma to a residual of REFERENCE_TOLERANCE (1e-11; the positions barely
    move: the displacement is reported), then the tangent; its fit
    (``gma.fit.fit``) is the reference fit.

Knobs (``MODES``; the scene's own value is always included)
    YADE (each setting: one ``yade -jN -n -x yade_scripts/probe.py`` on the
    probe point's checkpoint ``state/step_NNNN.yade.gz``, the same relaxation
    as ``compact.py``): ``tolerance`` (yade.tolerance of the probe
    relaxations), ``damping``, ``magnitude`` (probe strain h), ``scheme``
    (central / one-sided), ``threads`` (-j1 / -j2).
    pma (in process, ``gma.pma.driver.relax_probes`` from the checkpoint):
    ``tolerance`` (pma.tolerance of the probe relaxations), ``magnitude``,
    ``scheme``, ``probes`` ('relax': nonlinear probe relaxations, what
    ``make fit`` uses; 'hessian': the exact tangent at the checkpoint's
    equilibrium; 'both': the record's default, C from the relaxations, the
    cost of both).
    The probe C comes from ``gma.probes.stiffness_from_probes`` (E0, volume
    and the wall stress of the checkpoint state), the fit from
    ``gma.fit.fit``, as ``make fit`` does.

Figures (per setting and probe point, then the worst over the points)
    ``seconds``    wall seconds of measuring C at one probe point with that
                   setting (YADE: the probe relaxations including the
                   checkpoint reload before each, not the YADE start-up;
                   pma: the probe relaxations or the tangent); the mean over
                   the probe points.
    ``err_C``      max over the nine orthotropic components k of
                   |C_k - C_k^ref| / max(|C_k^ref|, C_FLOOR max_l |C_l^ref|).
    ``err_params`` max of |dKn| / Kn_ref, |dKs| / Ks_ref, |da20|, |da40|,
                   |da'20| (relative for the moduli, absolute for the
                   dimensionless fabric parameters) against the reference fit.

Timing: with ``--jobs 2`` (the default mode's default on two or more cores)
two single-threaded YADE runs share the machine; the ``threads`` settings
(-j1 and -j2) always run alone, after the others, so that -j2 has the cores
to itself and -j1 is timed the same way.  The concurrent runs' seconds are
then scaled to running alone by the ratio of the baseline's seconds alone
(threads = 1) to the same setting's concurrent seconds at that probe point
(normalize_concurrent; columns ``seconds_measured``, ``time_factor``,
``timing``).  ``--jobs 1`` runs everything alone (about twice the time).

Recommended setting per engine: first, for each knob, among its values
with err_C <= target_C and err_params <= target_params, the one with the
lowest err_C among those within TIE (15 %) of the cheapest (if no value
meets the targets, the most accurate one); these choices combined are run
once more (knob ``combined``: knobs interact, e.g. a one-sided scheme with
a smaller h).  The recommended setting (column ``recommended`` = 1) is then
a measured one: among all measured settings of the engine that meet both
targets (the combined one included), the lowest err_C within TIE of the
cheapest; if none does, the most accurate.  pma's ``probes`` knob is left
out: 'hessian' is the reference itself (exact, and the cheapest); the
recommendation is that of the relaxed probes, which ``make fit`` uses and
which cross-check YADE.

Mode ``yade-settings`` (``make study STUDY=yade-settings SCENE=paper10``): not the knobs above
but YADE's relaxation settings at the paper size (damping, time-step safety, relaxation
scheme; states past jamming, repeats, DEM steps and seconds to each accuracy and to the stop
rule), run by ``benchmarks/study_yade_settings.py paper`` (its docstring), which writes
reports/<scene>/yade_settings.{csv,md}; it needs no finished record.

Files (reports/<scene>/): ``study.csv`` (one row per engine, knob and value;
columns STUDY_COLUMNS then the extras), ``study_points.csv`` (one row per
setting and probe point), ``study_reference.csv`` (the reference C and fit
per engine and point).  YADE's probe JSON files are kept in
runs/<scene>/study/ and reused on a rerun (``--fresh`` to discard them).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import pandas as pd

from gma import geometry
from gma import scene as scene_mod
from gma.conventions import ORTHO9, VOIGT_INDEX
from gma.fit import PARAM_NAMES, fit
from gma.probes import stiffness_from_probes
from gma import yade_process

REPO = Path(__file__).resolve().parent.parent
REFERENCE_TOLERANCE = 1e-11
C_FLOOR = 1e-3
TIE = 0.15
TARGET_C = 0.01
TARGET_PARAMS = 0.01
STUDY_COLUMNS = ("engine", "knob", "value", "seconds", "err_C", "err_params")

# Knob values per mode; the scene's own value is added to each list.
MODES = {
    "default": {
        "points": ("middle", "densest"),
        "yade": {"tolerance": [1e-3, 1e-4, 1e-5, 1e-6, 1e-7],
                 "damping": [0.3, 0.5, 0.7, 0.9],
                 "magnitude": [1e-6, 1e-5, 1e-4, 1e-3],
                 "scheme": ["central", "one-sided"],
                 "threads": [1, 2]},
        "pma": {"tolerance": [1e-5, 1e-7, 1e-9, 1e-11],
                "magnitude": [1e-6, 1e-5, 1e-4, 1e-3],
                "scheme": ["central", "one-sided"],
                "probes": ["relax", "hessian", "both"]},
        "recommended": True,
    },
    "quick": {
        "points": ("densest",),
        "yade": {"tolerance": [1e-3], "scheme": ["one-sided"], "magnitude": [1e-3]},
        "pma": {"tolerance": [1e-5], "magnitude": [1e-3], "probes": ["hessian"]},
        "recommended": True,
    },
}
YADE_KNOBS = ("tolerance", "damping", "magnitude", "scheme", "threads")
PMA_KNOBS = ("tolerance", "magnitude", "scheme", "probes")


def _fmt_time(s: float) -> str:
    s = max(0.0, float(s))
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def _fmt_value(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def setting_key(setting: dict) -> str:
    return ";".join(f"{k}={_fmt_value(setting[k])}" for k in sorted(setting))


# --------------------------------------------------------------------------
# comparison with the reference
# --------------------------------------------------------------------------
def ortho(C) -> dict:
    C = np.asarray(C, dtype=float)
    return {k: float(C[i, j]) for k, (i, j) in VOIGT_INDEX.items()}


def c_errors(C, C_ref) -> dict:
    """err_<k> per ORTHO9 component and err_C (their max), see the module docstring."""
    a, b = ortho(C), ortho(C_ref)
    floor = C_FLOOR * max(abs(v) for v in b.values())
    out = {f"err_{k}": abs(a[k] - b[k]) / max(abs(b[k]), floor, 1e-300) for k in ORTHO9}
    out["err_C"] = max(out.values())
    return out


def param_errors(p: dict, p_ref: dict) -> dict:
    out = {}
    for k in PARAM_NAMES:
        if k in ("Kn", "Ks"):
            out[f"err_{k}"] = (abs(p[k] - p_ref[k]) / abs(p_ref[k]) if p_ref[k] else math.nan)
        else:
            out[f"err_{k}"] = abs(p[k] - p_ref[k])
    vals = [v for v in out.values() if math.isfinite(v)]
    out["err_params"] = max(vals) if vals else math.nan
    return out


def _fit_params(C_or_probe) -> tuple[dict, tuple]:
    res = fit(C_or_probe)
    if "no_load_bearing" in res.flags:
        return {k: math.nan for k in PARAM_NAMES}, tuple(res.flags)
    return {k: float(res.params[k]) for k in PARAM_NAMES}, tuple(res.flags)


def evaluate(C_or_probe, ref: dict) -> dict:
    """Errors of a measured C (ProbeResult or (6, 6) Pa) against a reference dict."""
    C = C_or_probe.C if hasattr(C_or_probe, "C") else np.asarray(C_or_probe)
    params, fflags = _fit_params(C_or_probe)
    out = {**c_errors(C, ref["C"]), **param_errors(params, ref["params"])}
    out.update({k: v for k, v in ortho(C).items()})
    out.update({f"fit_{k}": v for k, v in params.items()})
    pflags = tuple(C_or_probe.flags) if hasattr(C_or_probe, "C") else ()
    out["flags"] = ";".join(dict.fromkeys(pflags + fflags))
    return out


# --------------------------------------------------------------------------
# the reference: exact tangent of the engine's configuration, tightly relaxed
# --------------------------------------------------------------------------
def reference(scene, positions, eps33: float, log=print) -> dict:
    """Relax ``positions`` (N, 3) m in the die at ``eps33`` to REFERENCE_TOLERANCE, then
    the Hessian tangent.  Returns C (6, 6) Pa, params, displacement (max over the
    load-bearing network, in R), energy change (relative), seconds, flags."""
    from gma.pma import kernel
    from gma.pma.driver import scene_die
    from gma.pma.system import System

    t0 = time.perf_counter()
    law = kernel.Law.from_scene(scene)
    A, c, pts, nrm = scene_die(scene, eps33)
    R = scene.particles.radius
    system = System(np.full(len(positions), R), law, pts, nrm, c, ordering=scene.pma.ordering)
    x0 = np.asarray(positions, dtype=float)
    e0 = sum(kernel.energies(system.contacts(x0), law))
    r = system.relax(x0, REFERENCE_TOLERANCE)
    x = r.x.reshape(-1, 3)
    V = geometry.volume(A)
    tan = system.tangent(x, V, scene.probes.shear_mode)
    net = ~system.rattlers(x)
    disp = float(np.max(np.linalg.norm(x - x0, axis=1)[net], initial=0.0)) / R
    e1 = sum(kernel.energies(system.contacts(x), law))
    params, fflags = _fit_params(tan.hessian)
    flags = list(tan.flags) + list(fflags) + ([] if r.converged else ["not_converged"])
    return {"C": tan.hessian, "params": params, "displacement_R": disp,
            "energy_change": (e1 - e0) / abs(e0) if e0 else 0.0, "residual": float(r.residual),
            "seconds": time.perf_counter() - t0, "flags": ";".join(flags), "volume": V}


# --------------------------------------------------------------------------
# probe points and records
# --------------------------------------------------------------------------
def pick_points(record_dir: Path, which) -> list[tuple[int, float]]:
    """(step, eps33) of the named probe points ('first', 'middle', 'densest') of a record."""
    from gma.record import read_record

    steps = read_record(record_dir).steps      # every field checked (damage named)
    pp = steps[steps["probe_point"] == 1] if "probe_point" in steps else steps.iloc[:0]
    pp = pp.sort_values("step")
    if pp.empty:
        raise FileNotFoundError(f"{record_dir}/steps.csv: no probe point")
    rows = list(pp[["step", "eps33"]].itertuples(index=False))
    pick = {"first": 0, "middle": (len(rows) - 1) // 2 if len(rows) % 2 else len(rows) // 2,
            "densest": len(rows) - 1}
    out = []
    for w in which:
        k = pick[w]
        if (int(rows[k].step), float(rows[k].eps33)) not in out:
            out.append((int(rows[k].step), float(rows[k].eps33)))
    return out


def _check_record(record_dir: Path, scene) -> None:
    if not (record_dir / "complete").exists():
        raise FileNotFoundError(f"{record_dir}/complete: the record is not finished "
                                f"(make compact SCENE={scene.name} first)")
    from gma.record import check_scene

    check_scene(record_dir, scene)      # a scene edited since the run: refused (hash message)


# --------------------------------------------------------------------------
# YADE
# --------------------------------------------------------------------------
def yade_baseline(scene) -> dict:
    return {"tolerance": scene.yade.tolerance, "damping": scene.yade.damping,
            "magnitude": scene.probes.magnitude, "scheme": scene.probes.scheme,
            "threads": 1}


def yade_probe_command(scene_path, state, out, setting) -> list[str]:
    """probe.py on one checkpoint with one setting's magnitude, scheme, tolerance, damping."""
    args = ["--scene", scene_path, "--state", state, "--out", out,
            "--magnitudes", repr(float(setting["magnitude"])), "--scheme", setting["scheme"],
            "--quiet", "--yade", f"tolerance={float(setting['tolerance'])!r}",
            "--yade", f"damping={float(setting['damping'])!r}"]
    return yade_process.yade_command(yade_process.PROBE, args, threads=int(setting["threads"]))


def run_yade(scene_path, state, out: Path, setting, fresh: bool = False) -> tuple[dict, bool]:
    """probe.py's JSON for one setting on one checkpoint (reused if present); (data, cached)."""
    if out.exists() and not fresh:
        try:
            d = json.loads(out.read_text())
            if d.get("study_key") == setting_key(setting) and d.get("state") == str(state):
                return d, True
        except (OSError, ValueError):
            pass
    env = dict(os.environ, OMP_NUM_THREADS=str(int(setting["threads"])))
    cmd = yade_probe_command(scene_path, state, out, setting)
    t0 = time.time()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env)
    if r.returncode != 0 or not out.exists():
        raise RuntimeError(f"study: {' '.join(cmd)} failed (exit {r.returncode}):\n"
                           f"{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    d = json.loads(out.read_text())
    d["study_key"] = setting_key(setting)
    d["state"] = str(state)
    d["process_seconds"] = time.time() - t0
    out.write_text(json.dumps(d))
    return d, False


def yade_measure(d: dict, setting) -> tuple[object, dict]:
    b = d["base"]
    pr = stiffness_from_probes(d["rows"], b["energy"], b["volume"], sigma=np.array(b["sigma"]),
                               scheme=setting["scheme"])
    rows = d["rows"]
    info = {"seconds": float(sum(r["seconds"] for r in rows)),
            "iterations": int(sum(r["iterations"] for r in rows)),
            "n_not_converged": int(sum(1 for r in rows if r.get("flag"))),
            "process_seconds": float(d.get("process_seconds", d.get("seconds", 0.0)))}
    return pr, info


# --------------------------------------------------------------------------
# pma
# --------------------------------------------------------------------------
class PmaPoint:
    """One probe point of the pma record: the system at the checkpoint's equilibrium."""

    def __init__(self, scene, record_dir: Path, step: int, eps33: float):
        from gma.pma import kernel
        from gma.pma.driver import load_checkpoint, scene_die
        from gma.pma.system import System

        self.scene, self.step, self.eps33 = scene, step, eps33
        self.x = load_checkpoint(record_dir / "state" / f"step_{step:04d}.npz")
        self.law = kernel.Law.from_scene(scene)
        self.A, self.c, pts, nrm = scene_die(scene, eps33)
        self.system = System(np.full(len(self.x), scene.particles.radius), self.law, pts, nrm,
                             self.c, ordering=scene.pma.ordering)
        self.V = geometry.volume(self.A)
        m = self.system.measure(self.x, self.V)
        self.E0, self.sigma = m["energy"], m["sigma"]

    def run(self, setting) -> tuple[object, dict]:
        from gma.pma.driver import relax_probes

        kind = setting["probes"]
        info = {"seconds": 0.0, "iterations": 0, "n_not_converged": 0, "process_seconds": 0.0}
        tan = None
        if kind in ("hessian", "both"):
            t0 = time.perf_counter()
            tan = self.system.tangent(self.x, self.V, self.scene.probes.shear_mode)
            info["seconds"] += time.perf_counter() - t0
            result = tan.hessian
        if kind in ("relax", "both"):
            from gma.pma.minimize import Factor, block_shifts
            t0 = time.perf_counter()
            # the equilibrium factorisation relax_probes reuses, as in the driver: the
            # tangent's when one was computed ('both'), else the point's own (counted here)
            if tan is not None and tan.factor is not None:
                fac = tan.factor
            else:
                xf = self.x.ravel()
                newton, weak = self.system.split(xf)
                solve = newton | weak
                H = self.system.hess(xf, solve)
                fac = Factor(H, solve, 0.0,
                             block_shifts(H, weak[solve], 3, 1e-3) if weak.any() else None)
                fac = fac if fac.positive_definite else None
            info["seconds"] += time.perf_counter() - t0
            sc = self.scene.with_changes(
                probes={"magnitude": float(setting["magnitude"]), "scheme": setting["scheme"]},
                pma={"tolerance": float(setting["tolerance"])})
            t0 = time.perf_counter()
            rows = relax_probes(self.system, self.A, self.c, self.x, self.step, sc, factor=fac)
            info["seconds"] += time.perf_counter() - t0
            info["iterations"] = int(sum(r["iterations"] for r in rows))
            info["n_not_converged"] = int(sum(1 for r in rows if r["flag"]))
            result = stiffness_from_probes(rows, self.E0, self.V, sigma=self.sigma,
                                           scheme=setting["scheme"])
        info["process_seconds"] = info["seconds"]
        info["timing"] = "in process"
        return result, info


def pma_baseline(scene) -> dict:
    return {"tolerance": scene.pma.tolerance, "magnitude": scene.probes.magnitude,
            "scheme": scene.probes.scheme, "probes": "relax"}


# --------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------
def settings_for(baseline: dict, knobs: dict) -> list[tuple[str, object, dict]]:
    """(knob, value, setting) for every knob value, one knob changed at a time."""
    out = []
    for knob, values in knobs.items():
        vals = list(values)
        if baseline[knob] not in vals:
            vals.append(baseline[knob])
        for v in sorted(vals, key=lambda v: (isinstance(v, str), v)):
            out.append((knob, v, {**baseline, knob: v}))
    return out


def normalize_concurrent(points: pd.DataFrame) -> pd.DataFrame:
    """Seconds of YADE runs timed concurrently, scaled to running alone.

    Per probe point, f = (seconds of the baseline run alone: the threads = 1
    run) / (seconds of the same setting run concurrently); every concurrent
    row's seconds are multiplied by f (``seconds_measured`` keeps the raw
    value, ``time_factor`` the factor).  The DEM step counts do not depend on
    the timing; only the time per step does, about uniformly.
    """
    points = points.copy()
    points["seconds_measured"] = points["seconds"]
    points["time_factor"] = 1.0
    conc = points["timing"].astype(str).str.endswith("concurrent")
    for step in points.loc[conc, "step"].unique():
        at = (points["step"] == step) & (points["engine"] == "yade")
        alone = points[at & (points["knob"] == "threads") & (points["value"].astype(str) == "1")]
        if alone.empty:
            continue
        same = points[at & conc & (points["setting"] == alone["setting"].iloc[0])]
        if same.empty or not same["seconds"].iloc[0] > 0:
            continue
        f = float(alone["seconds"].iloc[0]) / float(same["seconds"].iloc[0])
        points.loc[at & conc, "time_factor"] = f
        points.loc[at & conc, "seconds"] = points.loc[at & conc, "seconds_measured"] * f
    return points


def aggregate(points: pd.DataFrame) -> pd.DataFrame:
    """study.csv rows: the worst error and the mean seconds over the probe points."""
    rows = []
    for (eng, knob, value), g in points.groupby(["engine", "knob", "value_text"], sort=False):
        g = g.sort_values("step")
        r = {"engine": eng, "knob": knob, "value": g["value"].iloc[0],
             "seconds": float(g["seconds"].mean()), "err_C": float(g["err_C"].max()),
             "err_params": float(g["err_params"].max()),
             "default": int(g["default"].iloc[0]), "setting": g["setting"].iloc[0],
             "probe_points": ";".join(str(s) for s in g["step"]),
             "eps33": ";".join(f"{e:g}" for e in g["eps33"]),
             "iterations": int(g["iterations"].sum()),
             "n_not_converged": int(g["n_not_converged"].sum()),
             "timing": ";".join(dict.fromkeys(g["timing"].astype(str))),
             "seconds_measured": float(g["seconds_measured"].mean()),
             "time_factor": float(g["time_factor"].mean()),
             "flags": ";".join(dict.fromkeys(f for v in g["flags"].fillna("")
                                             for f in str(v).split(";") if f))}
        for _, p in g.iterrows():
            r[f"seconds_{int(p['step'])}"] = float(p["seconds"])
            r[f"err_C_{int(p['step'])}"] = float(p["err_C"])
            r[f"err_params_{int(p['step'])}"] = float(p["err_params"])
        for k in ORTHO9:
            r[f"err_{k}"] = float(g[f"err_{k}"].max())
        for k in PARAM_NAMES:
            r[f"err_{k}"] = float(g[f"err_{k}"].max())
        rows.append(r)
    return pd.DataFrame(rows)


def recommend(table: pd.DataFrame, engine: str, baseline: dict, target_c=TARGET_C,
              target_params=TARGET_PARAMS) -> dict:
    """The recommended value per knob (module docstring) -> setting dict."""
    best = dict(baseline)
    # pma's 'probes' knob is stated apart: 'hessian' is the reference itself (exact and
    # cheapest); the combined recommendation is that of the relaxed probes make fit uses
    g = table[(table["engine"] == engine) & ~table["knob"].isin(("combined", "probes"))]
    for knob, gk in g.groupby("knob", sort=False):
        best[knob] = gk.loc[_pick(gk, target_c, target_params), "value"]
    return best


def _pick(g: pd.DataFrame, target_c, target_params):
    """Index of the row the rule picks (module docstring)."""
    ok = g[(g["err_C"] <= target_c) & (g["err_params"] <= target_params)]
    if ok.empty:
        return g.sort_values(["err_C", "seconds"]).index[0]
    tmin = ok["seconds"].min()
    return ok[ok["seconds"] <= (1 + TIE) * tmin].sort_values(["err_C", "seconds"]).index[0]


def mark_recommended(table: pd.DataFrame, target_c=TARGET_C, target_params=TARGET_PARAMS):
    """Column ``recommended``: 1 on the recommended measured setting of each engine."""
    table["recommended"] = 0
    for eng, g in table.groupby("engine", sort=False):
        g = g[g["knob"] != "probes"] if eng == "pma" else g
        if len(g):
            table.loc[_pick(g, target_c, target_params), "recommended"] = 1
    return table


def run_study(scene_path, runs="runs", reports="reports", mode="default", engines=("yade", "pma"),
              jobs=None, fresh=False, target_c=TARGET_C, target_params=TARGET_PARAMS,
              log=None) -> Path:
    """Run the study (module docstring) and write the tables; returns study.csv's path."""
    if log is None:
        def log(line):
            print(line, flush=True)
    cfg = MODES[mode]
    scene = scene_mod.load(Path(scene_path).resolve())   # YADE runs in the repository
    run_root = Path(runs).resolve() / scene.name
    out_dir = Path(reports) / scene.name
    work = run_root / "study"
    work.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = jobs or (min(2, os.cpu_count() or 1) if "threads" in cfg["yade"] else 1)
    t_start = time.time()
    point_rows: list[dict] = []
    ref_rows: list[dict] = []

    def add_row(engine, knob, value, setting, default, step, eps33, measured, info, ref):
        ev = evaluate(measured, ref)
        point_rows.append({"engine": engine, "knob": knob, "value": value,
                           "value_text": _fmt_value(value), "setting": setting_key(setting),
                           "default": int(default), "step": step, "eps33": eps33, **info, **ev})
        return ev

    for engine in engines:
        rec = run_root / engine
        _check_record(rec, scene)
        points = pick_points(rec, cfg["points"])
        refs = _references(scene, engine, rec, points, ref_rows, log)
        if engine == "yade":
            base = yade_baseline(scene)
            knobs = cfg["yade"]

            def run_plan(plan, solo=False):
                _run_yade_plan(scene, rec, points, refs, plan, base, work, jobs, fresh, add_row,
                               log, t_start, solo=solo)
        else:
            base = pma_baseline(scene)
            knobs = cfg["pma"]
            pts = {s: PmaPoint(scene, rec, s, e) for s, e in points}

            def run_plan(plan, solo=False):
                _run_pma_plan(pts, refs, plan, base, add_row, log, t_start)
        run_plan(settings_for(base, knobs))
        if cfg["recommended"]:
            best = recommend(aggregate(normalize_concurrent(pd.DataFrame(point_rows))), engine,
                             base, target_c, target_params)
            changed = {k: v for k, v in best.items() if v != base[k]}
            log(f"study: {engine}: the knobs' choices combined, {setting_key(best)}: measuring it")
            # a multi-threaded YADE setting is timed alone, as those of the threads knob are
            run_plan([("combined", setting_key(changed) if changed else "baseline", best)],
                     solo=engine == "yade" and best["threads"] != 1)
    return _write_tables(point_rows, ref_rows, out_dir, mode, target_c, target_params, log,
                         t_start)


def _references(scene, engine: str, rec: Path, points, ref_rows: list, log) -> dict:
    """{step: reference} at the probe points (rows appended to ``ref_rows``)."""
    refs = {}
    for step, eps in points:
        if engine == "yade":
            from gma.record import read_contacts
            x = np.array(read_contacts(rec / "contacts" / f"step_{step:04d}.npz")
                         ["positions"], dtype=float)
        else:
            from gma.pma.driver import load_checkpoint
            x = load_checkpoint(rec / "state" / f"step_{step:04d}.npz")
        ref = reference(scene, x, eps)
        refs[step] = ref
        ref_rows.append({"engine": engine, "step": step, "eps33": eps,
                         **{k: v for k, v in ortho(ref["C"]).items()},
                         **ref["params"], "displacement_R": ref["displacement_R"],
                         "energy_change": ref["energy_change"], "residual": ref["residual"],
                         "seconds": ref["seconds"], "flags": ref["flags"]})
        log(f"study: {engine} reference at step {step} (eps33 = {eps:g}): relaxed to "
            f"{ref['residual']:.1e} (moved {ref['displacement_R']:.1e} R, energy "
            f"{ref['energy_change']:+.1e}), C33 = {ref['C'][2, 2]:.4g} Pa, Kn = "
            f"{ref['params']['Kn']:.4g} Pa ({ref['seconds']:.1f} s)")
    return refs


def _write_tables(point_rows, ref_rows, out_dir: Path, mode, target_c, target_params, log,
                  t_start) -> Path:
    """study.csv, study_points.csv and study_reference.csv; returns study.csv's path."""
    points_df = normalize_concurrent(pd.DataFrame(point_rows))
    table = aggregate(points_df)
    mark_recommended(table, target_c, target_params)
    table["mode"] = mode
    table["target_C"] = target_c
    table["target_params"] = target_params
    cols = list(STUDY_COLUMNS) + [c for c in table.columns if c not in STUDY_COLUMNS]
    table = table[cols]
    _write_csv(table, out_dir / "study.csv")
    _write_csv(points_df.drop(columns=["value_text"]), out_dir / "study_points.csv")
    _write_csv(pd.DataFrame(ref_rows), out_dir / "study_reference.csv")
    log(f"study: {len(table)} settings, {len(points_df)} measurements in "
        f"{_fmt_time(time.time() - t_start)} -> {out_dir / 'study.csv'}")
    for _, r in table[table["recommended"] == 1].iterrows():
        log(f"study: recommended {r['engine']}: {r['setting']}: err_C {r['err_C']:.2e}, "
            f"err_params {r['err_params']:.2e}, {r['seconds']:.2f} s per probe point")
    return out_dir / "study.csv"


def _write_csv(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    df.to_csv(tmp, index=False, float_format="%.10g")
    os.replace(tmp, path)


def _run_yade_plan(scene, rec, points, refs, plan, base, work, jobs, fresh, add_row, log,
                   t_start, solo=False):
    scene_path = Path(scene.source) if scene.source else None
    # one job per distinct (setting, point); threads settings run alone, after the rest
    jobs_list = {}
    for knob, value, setting in plan:
        for step, eps in points:
            key = (setting_key(setting), step)
            alone = solo or knob == "threads"
            if key not in jobs_list:
                jobs_list[key] = {"setting": setting, "step": step, "eps": eps, "alone": alone,
                                  "uses": []}
            jobs_list[key]["alone"] |= alone
            jobs_list[key]["uses"].append((knob, value))
    # the baseline for the threads knob (-j1) is timed alone; a separate measurement
    # from the baseline of the other knobs when jobs > 1
    entries = []
    for key, j in jobs_list.items():
        if jobs > 1 and j["alone"] and any(k != "threads" for k, _ in j["uses"]) and not solo:
            shared = [(k, v) for k, v in j["uses"] if k != "threads"]
            alone = [(k, v) for k, v in j["uses"] if k == "threads"]
            entries.append({**j, "alone": False, "uses": shared, "tag": ""})
            entries.append({**j, "alone": True, "uses": alone, "tag": "_alone"})
        else:
            entries.append({**j, "tag": "_alone" if (j["alone"] and jobs > 1) else ""})
    total = len(entries)
    done = [0]
    run_seconds = []

    def one(e):
        st = rec / "state" / f"step_{e['step']:04d}.yade.gz"
        name = (f"yade_{e['step']:04d}_" + setting_key(e["setting"]).replace(";", "_")
                .replace("=", "-") + e["tag"] + ".json")
        d, cached = run_yade(scene_path, st, work / name, e["setting"], fresh)
        return e, d, cached

    concurrent = jobs > 1 and len([e for e in entries if not e["alone"]]) > 1

    def finish(e, d, cached):
        pr, info = yade_measure(d, e["setting"])
        info["timing"] = "alone" if e["alone"] or not concurrent else f"{jobs} concurrent"
        for knob, value in e["uses"]:
            ev = add_row("yade", knob, value, e["setting"], e["setting"] == base and knob != "combined",
                    e["step"], e["eps"], pr, info, refs[e["step"]])
        done[0] += 1
        if not cached:
            run_seconds.append(info["process_seconds"])
        per = float(np.mean(run_seconds)) if run_seconds else 0.0
        left = per * (total - done[0]) / max(1, jobs)
        log(f"study: yade {done[0]}/{total} {setting_key(e['setting'])} step {e['step']}"
            f"{' (alone)' if e['alone'] and jobs > 1 else ''}: {info['seconds']:.1f} s, "
            f"{info['iterations']} DEM steps, err_C {ev['err_C']:.2e}, err_params "
            f"{ev['err_params']:.2e}{' (cached)' if cached else ''}; elapsed "
            f"{_fmt_time(time.time() - t_start)}, left ~{_fmt_time(left)}")

    shared = [e for e in entries if not e["alone"]]
    alone = [e for e in entries if e["alone"]]
    if jobs > 1 and len(shared) > 1:
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futs = [pool.submit(one, e) for e in shared]
            for f in as_completed(futs):
                finish(*f.result())
    else:
        for e in shared:
            finish(*one(e))
    for e in alone:
        finish(*one(e))


def _run_pma_plan(pts, refs, plan, base, add_row, log, t_start):
    total = len(plan) * len(pts)
    k = 0
    for knob, value, setting in plan:
        for step, pt in pts.items():
            measured, info = pt.run(setting)
            if info["seconds"] < 1.0:
                # sub-second timings are noisy: the fastest of three (same result)
                info["seconds"] = min([info["seconds"]] + [pt.run(setting)[1]["seconds"]
                                                          for _ in range(2)])
                info["process_seconds"] = info["seconds"]
            ev = add_row("pma", knob, value, setting, setting == base and knob != "combined",
                         step, pt.eps33, measured, info, refs[step])
            k += 1
            log(f"study: pma {k}/{total} {knob} = {_fmt_value(value)} step {step}: "
                f"{info['seconds']:.2f} s, err_C {ev['err_C']:.2e}, err_params "
                f"{ev['err_params']:.2e}; elapsed {_fmt_time(time.time() - t_start)}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m gma study", description=__doc__.split("\n")[0])
    p.add_argument("scene", help="scene name (scenes/<name>.toml) or path")
    p.add_argument("--runs", default="runs")
    p.add_argument("--out", default="reports")
    p.add_argument("--mode", default="default", choices=sorted(MODES) + ["yade-settings"])
    p.add_argument("--engines", default="yade,pma")
    p.add_argument("--jobs", type=int, default=None,
                   help="concurrent YADE runs (default: 2 on two or more cores)")
    p.add_argument("--fresh", action="store_true", help="rerun YADE settings already on disk")
    p.add_argument("--target-c", type=float, default=TARGET_C)
    p.add_argument("--target-params", type=float, default=TARGET_PARAMS)
    a = p.parse_args(argv)
    if a.mode == "yade-settings":
        sys.path.insert(0, str(REPO / "benchmarks"))
        import study_yade_settings
        return study_yade_settings.paper_main(["--scene", a.scene, "--runs", a.runs,
                                               "--reports", a.out])
    run_study(scene_mod.resolve(a.scene), a.runs, a.out, a.mode,
              tuple(a.engines.replace(",", " ").split()), a.jobs, a.fresh, a.target_c,
              a.target_params)
    return 0
