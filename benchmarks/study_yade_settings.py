"""What YADE's solver settings cost and what they do to C_ij, at one saved jammed state.

    .venv/bin/python benchmarks/study_yade_settings.py --scene runs/bench/small_bench.toml \
        --state runs/bench/small_bench_run/state/step_0002.yade.gz [--out runs/bench/study]

(the state of benchmarks/bench_yade.py's small run is the default).  Runs
yade_scripts/probe.py on the state with the probes 11, 33, 12, 11+33 at
h = 1e-4 (central), once with a tight reference tolerance and once per
variant of one setting (tolerance, damping, affine premap, time-step safety,
check interval), and prints per variant the relaxation steps, seconds, and
the relative error of C11, C33, C66 = q12 / 4 and C13 = (q11+33 - q11 - q33) / 2
(q = (E+ + E- - 2 E0) / (h^2 V)) against the reference.  Then the cost of a
compaction-sized increment (probe 33 at h = 0.005, one-sided, the increment
of the small scene) per damping and premap setting.  Timings on a shared
machine are noisy; the step counts are not.

Paper size (``study_yade_settings.py paper``; ``make study STUDY=yade-settings SCENE=paper10``
via gma.study): which YADE relaxation settings reach the minimum fastest at 7,357 spheres,
measured over states and repeats (issue 14).

    .venv/bin/python benchmarks/study_yade_settings.py paper [--scene paper10] [--grid default]
        [--runs runs] [--reports reports] [--prepare-only]

States (cached in runs/bench/yade_settings/states/, built once): the kept state
benchmarks/states/paper_eps0.09.npz (a converged gma.pma state) premapped affinely by one
0.01 increment to eps33 = 0.10 (``inc0.10``); the kept state premapped to 0.14 and relaxed by gma.pma
(gma.pma.driver.relax_increment, the scene's pma settings; one jump: past jamming Newton
converges in a few iterations where the 0.09 -> 0.10 increment, at pma's jamming transition,
costs minutes), that premapped to 0.24 and relaxed, and both premapped by 0.01: 0.14 -> 0.15
(``inc0.15``) and 0.24 -> 0.25 (``inc0.25``): the starts of compaction increments past
jamming, as the study's path steps begin.  The probe: the pma-relaxed state at eps33 =
0.15 (an exact minimum) under the one-sided probe 33 of the scene's magnitude (2e-5 for
paper10), affinely premapped, as yadelib.run_probes applies it (``probe0.15``).

Runs: per state, setting and repeat, benchmarks/yade_paper.py ``relax`` in
``yade -n -x -j1``, one yade process at a time (one per state and setting, its repeats in
turn): Sim.relax with the study's stop rule (residual below yade.tolerance x
path_tolerance_factor = 1e-4 on path steps, yade.tolerance = 1e-5 for the probe, checked every
check_every = 200 steps behind the unbalanced-force gate, max_steps 20,000), the energy traced
every 50 DEM steps.  Repeats: the start with positions perturbed by 1e-9 R, seeds 1, 2, 3.
Settings (``GRIDS``): damping 0.2, 0.3, 0.5 at time-step safety 0.8, safety 0.95 at damping
0.3, and the schemes of yade_paper.py (FIRE-like velocity control with damping; YADE's density
scaling).

Accuracy: every run's end positions are relaxed by gma.pma (Newton to the scene's
pma.tolerance, 1e-9): the minimum of the basin it ended in.  The best minimum of a state is
the lowest of these over all its runs and the pma relaxation of the start itself.  The error
of a traced energy E: increments |E - E_best| / E_best (relative energy error); the probe
|E - E_best| / E2 with E2 = E_best - E0 - W1 the probe's second-order energy (E0 the energy
of the relaxed state, W1 the first-order work, the antisymmetric part of the affine energies
at +-h): the relative error of that probe's stiffness, since relative to E itself a 2e-5 probe
starts within 1e-5.  Steps (seconds) to an accuracy a: the first traced step from which on
the error stays below a to the end of the run, the stop rule's end included; a run that ends
above a has not reached it.  Seconds are CPU seconds of the yade process (on a shared machine
the time it takes on a core of its own; the wall seconds are in the CSV too).

Files: reports/<scene>/yade_settings.csv (one row per run), yade_settings_summary.csv and
yade_settings.md (per state and setting: median and range over the repeats; the winner per
quantity; the choice).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import gma  # noqa: E402,F401  (before numpy: gma.pin_cpu_kernels)
import numpy as np  # noqa: E402

PROBES = "11,33,12,11+33"
H = 1e-4
REFERENCE = {"tolerance": 1e-8}
VARIANTS = [
    {"tolerance": 1e-3}, {"tolerance": 1e-4}, {"tolerance": 1e-5}, {"tolerance": 1e-6},
    {"tolerance": 1e-5, "damping": 0.2}, {"tolerance": 1e-5, "damping": 0.7},
    {"tolerance": 1e-5, "damping": 0.9}, {"tolerance": 1e-4, "damping": 0.8},
    {"tolerance": 1e-5, "affine_premap": False},
    {"tolerance": 1e-5, "timestep_safety": 0.5}, {"tolerance": 1e-5, "timestep_safety": 1.0},
    {"tolerance": 1e-5, "check_every": 50},
]
INCREMENT_VARIANTS = [
    {"damping": 0.2}, {"damping": 0.5}, {"damping": 0.7}, {"damping": 0.9},
    {"damping": 0.5, "affine_premap": False}, {"damping": 0.5, "tolerance": 1e-3},
]


def probe(scene, state, out, settings, probes=PROBES, mags=(H,), scheme="central", threads=1):
    cmd = ["yade", f"-j{threads}", "-n", "-x", "yade_scripts/probe.py", "--scene", str(scene),
           "--state", str(state), "--out", str(out), "--probes", probes,
           "--magnitudes", ",".join(map(str, mags)), "--scheme", scheme, "--quiet"]
    for k, v in settings.items():
        cmd += ["--yade", f"{k}={v}"]
    t0 = time.time()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"study: {' '.join(cmd)} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    d = json.loads(Path(out).read_text())
    d["wall"] = time.time() - t0
    return d


def stiffness(d):
    E0, V = d["base"]["energy"], d["base"]["volume"]
    q = {}
    for name in PROBES.split(","):
        rows = {r["sign"]: r for r in d["rows"] if r["probe"] == name}
        q[name] = (rows[1]["energy"] + rows[-1]["energy"] - 2 * E0) / (H * H * V)
    return {"C11": q["11"], "C33": q["33"], "C66": q["12"] / 4,
            "C13": (q["11+33"] - q["11"] - q["33"]) / 2}


def label(s):
    return ", ".join(f"{k}={v}" for k, v in s.items())


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "paper":
        return paper_main(argv[1:])
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=str(REPO / "runs/bench/small_bench.toml"))
    p.add_argument("--state", default=str(REPO / "runs/bench/small_bench_run/state/step_0002.yade.gz"))
    p.add_argument("--out", default=str(REPO / "runs/bench/study"))
    p.add_argument("--skip-increments", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ref = probe(args.scene, args.state, out / "ref.json", REFERENCE)
    cref = stiffness(ref)
    steps_ref = sum(r["iterations"] for r in ref["rows"])
    print(f"reference ({label(REFERENCE)}): " + ", ".join(f"{k} = {v:.4e} Pa" for k, v in cref.items())
          + f"; {steps_ref} steps, {ref['seconds']:.1f} s", flush=True)
    print(f"{'variant':42s} {'steps':>7s} {'s':>6s}  " + "  ".join(f"{k:>9s}" for k in cref), flush=True)
    for i, s in enumerate(VARIANTS):
        d = probe(args.scene, args.state, out / f"v{i}.json", s)
        c = stiffness(d)
        steps = sum(r["iterations"] for r in d["rows"])
        nc = sum(1 for r in d["rows"] if r["flag"])
        print(f"{label(s):42s} {steps:7d} {d['seconds']:6.1f}  "
              + "  ".join(f"{(c[k] - cref[k]) / abs(cref[k]):9.1e}" for k in cref)
              + (f"  ({nc} not converged)" if nc else ""), flush=True)
    if not args.skip_increments:
        print("\ncompaction-sized increment (probe 33, h = 0.005, one-sided) from the same state:")
        for i, s in enumerate(INCREMENT_VARIANTS):
            st = {"tolerance": 1e-5, **s}
            d = probe(args.scene, args.state, out / f"inc{i}.json", st, probes="33", mags=(0.005,),
                      scheme="one-sided")
            r = d["rows"][0]
            print(f"  {label(st):42s} {r['iterations']:7d} steps {r['seconds']:6.1f} s  residual "
                  f"{r['residual']:.1e} {r['flag']}", flush=True)
    return 0


# ==========================================================================
# paper size (module docstring, second part)
# ==========================================================================
sys.path.insert(0, str(REPO))
YADE_PAPER = REPO / "benchmarks" / "yade_paper.py"
KEPT_STATE = REPO / "benchmarks" / "states" / "paper_eps0.09.npz"
ACCURACIES = (1e-2, 1e-3, 1e-4)
SEEDS = (1, 2, 3)
TRACE_EVERY = 50
PROBE_NAME = "33"
# the settings: name -> YadePaper relax setting (damping, timestep_safety, scheme)
SETTINGS = {
    "d0.5": {"damping": 0.5, "timestep_safety": 0.8, "scheme": "plain"},
    "d0.3": {"damping": 0.3, "timestep_safety": 0.8, "scheme": "plain"},
    "d0.2": {"damping": 0.2, "timestep_safety": 0.8, "scheme": "plain"},
    "d0.3-s0.95": {"damping": 0.3, "timestep_safety": 0.95, "scheme": "plain"},
    "fire-d0.2": {"damping": 0.2, "timestep_safety": 0.8, "scheme": "fire"},
    "density-d0.3": {"damping": 0.3, "timestep_safety": 0.8, "scheme": "density"},
}
OLD_SETTING = "d0.5"     # the project's default damping before paper10
CHOSEN = "d0.3"          # the study's choice (reports/paper10/yade_settings.md)
# state -> {setting: seeds}; the states run in this order (the cheap probe relaxations
# first), each seed over all its settings before the next seed, so a cut study has the same
# repeats of every setting.  Every setting has three repeats at every state: three states past
# jamming (increments to eps33 0.10, 0.15, 0.25) and the probe relaxation at 0.15.
GRIDS = {
    "default": {state: {k: SEEDS for k in SETTINGS}
                for state in ("probe0.15", "inc0.15", "inc0.25", "inc0.10")},
    # one repeat of two settings on two states: a smoke run of the whole chain
    "quick": {"inc0.15": {"d0.5": (1,), "d0.3": (1,)}, "probe0.15": {"d0.5": (1,), "d0.3": (1,)}},
}


def _log(line):
    print(line, flush=True)


def _pma_system(scene, A, c, n):
    from gma import geometry
    from gma.pma import kernel
    from gma.pma.system import System
    pts, nrm = geometry.walls(A, c)
    return System(np.full(n, scene.particles.radius), kernel.Law.from_scene(scene), pts, nrm, c)


def pma_relax(scene, x, A, c):
    """gma.pma's relaxation (the scene's pma budget) of positions x in box (A, c)."""
    from gma.pma import driver
    system = _pma_system(scene, A, c, len(x))
    r = driver.relax_increment(system, np.asarray(x, dtype=float), scene)
    return r.x.reshape(-1, 3), float(r.energy), float(r.residual), bool(r.converged)


def pma_energy(scene, x, A, c) -> float:
    system = _pma_system(scene, A, c, len(x))
    return float(system.fun(np.asarray(x, dtype=float).ravel())[0])


# the pma-relaxed states and where each is premapped from (None: the kept state)
SOURCES = {0.14: None, 0.15: 0.14, 0.24: 0.14}


def prepare_states(scene, work: Path, kept: Path = KEPT_STATE, log=_log) -> dict:
    """The start states (module docstring): {name: path of a start npz}, cached in work."""
    from gma import geometry
    from gma.conventions import PROBE_SETS, strain_tensor
    from gma.pma import driver
    work.mkdir(parents=True, exist_ok=True)
    with np.load(kept) as z:
        x0, eps0 = np.array(z["positions"], dtype=float), float(z["eps33"])
    box = lambda e: driver.compaction_die(scene.box0, e)[:2]   # noqa: E731
    starts = {}

    def save(name, x, A, c, eps, **extra):
        path = work / f"{name}.npz"
        np.savez(path, positions=x, A=A, c=c, eps33=eps, **extra)
        starts[name] = path

    def relaxed(eps):
        """The pma-relaxed state at eps (cached): premapped from its source in SOURCES (the
        kept state for the first), then gma.pma's relaxation."""
        path = work / f"pma_eps{eps:.2f}.npz"
        if path.exists():
            with np.load(path) as z:
                return np.array(z["positions"], dtype=float)
        prev_eps = SOURCES[eps]
        xp = x0 if prev_eps is None else relaxed(prev_eps)
        prev_eps = eps0 if prev_eps is None else prev_eps
        A0, c0 = box(prev_eps)
        A, c = box(eps)
        t = time.time()
        x, e, res, ok = pma_relax(scene, driver.map_to_die(A0, c0, xp, A, c), A, c)
        np.savez(path, positions=x, A=A, c=c, eps33=eps, energy=e, residual=res, converged=ok)
        log(f"study: pma state at eps33 = {eps:.2f}: E = {e:.6e} J, residual {res:.1e}"
            f"{'' if ok else ' (NOT converged)'}, {time.time() - t:.0f} s")
        return x

    for name, (src, eps) in {"inc0.10": (eps0, 0.10), "inc0.15": (0.14, 0.15),
                             "inc0.25": (0.24, 0.25)}.items():
        path = work / f"{name}.npz"
        if path.exists():
            starts[name] = path
            continue
        xs = x0 if abs(src - eps0) < 1e-9 else relaxed(src)
        A0, c0 = box(src)
        A, c = box(eps)
        save(name, driver.map_to_die(A0, c0, xs, A, c), A, c, eps, kind="increment", source_eps33=src)
    path = work / "probe0.15.npz"
    if path.exists():
        starts["probe0.15"] = path
    else:
        eps = 0.15
        xr = relaxed(eps)
        A0, c0 = box(eps)
        unit = dict(PROBE_SETS[scene.probes.set])[PROBE_NAME]
        h = scene.probes.magnitude
        out = {}
        for sign in (1, -1):
            de = strain_tensor([h * sign * float(u) for u in unit])
            out[sign] = geometry.deform(A0, c0, xr, de, scene.probes.shear_mode)
        E0 = pma_energy(scene, xr, A0, c0)
        e_aff = {s: pma_energy(scene, out[s][2], out[s][0], out[s][1]) for s in (1, -1)}
        A1, c1, x1 = out[1]
        save("probe0.15", x1, A1, c1, eps, kind="probe", E0=E0, W1=0.5 * (e_aff[1] - e_aff[-1]),
             E_affine=e_aff[1], magnitude=h, probe=PROBE_NAME)
    return starts


def run_setting(scene_path, start: Path, out_dir: Path, tag: str, setting: dict, tolerance: float,
                seeds, max_steps: int, log=_log) -> None:
    """One yade process: the repeats of one setting on one state (skips finished seeds)."""
    todo = [s for s in seeds if not (out_dir / f"{tag}_seed{s}.json").exists()]
    if not todo:
        return
    cmd = ["yade", "-j1", "-n", "-x", str(YADE_PAPER), "relax", "--scene", str(scene_path),
           "--start", str(start), "--out-dir", str(out_dir), "--tag", tag,
           "--setting", json.dumps(setting), "--seeds", ",".join(map(str, todo)),
           "--tolerance", repr(tolerance), "--trace-every", str(TRACE_EVERY),
           "--max-steps", str(max_steps)]
    out_dir.mkdir(parents=True, exist_ok=True)
    logf = out_dir / f"{tag}.log"
    t = time.time()
    with open(logf, "a") as fh:
        r = subprocess.run(cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT,
                           env=dict(os.environ, OMP_NUM_THREADS="1"))
    if r.returncode != 0:
        raise RuntimeError(f"study: {' '.join(cmd)} failed (exit {r.returncode}); see {logf}")
    log(f"study: {tag}: seeds {todo} in {time.time() - t:.0f} s")


def basin_minimum(scene, run_json: Path) -> dict:
    """gma.pma's relaxation of a run's end positions (cached next to the run)."""
    cache = run_json.with_name(run_json.stem + "_min.json")
    if cache.exists():
        return json.loads(cache.read_text())
    end = run_json.with_name(run_json.stem + "_end.npz")
    if not end.exists():
        d = {"energy": math.nan, "residual": math.nan, "converged": False, "seconds": 0.0}
    else:
        with np.load(end) as z:
            x, A, c = z["positions"], z["A"], z["c"]
        t = time.time()
        xm, e, res, ok = pma_relax(scene, x, A, c)
        d = {"energy": e, "residual": res, "converged": ok, "seconds": time.time() - t,
             "moved_R": float(np.max(np.linalg.norm(xm - x, axis=1))) / scene.particles.radius}
    cache.write_text(json.dumps(d))
    return d


def start_minimum(scene, start: Path, work: Path) -> dict:
    cache = work / f"{start.stem}_pma_min.json"
    if cache.exists():
        return json.loads(cache.read_text())
    with np.load(start) as z:
        x, A, c = z["positions"], z["A"], z["c"]
    t = time.time()
    _, e, res, ok = pma_relax(scene, x, A, c)
    d = {"energy": e, "residual": res, "converged": ok, "seconds": time.time() - t}
    cache.write_text(json.dumps(d))
    return d


def time_to(trace: np.ndarray, err: np.ndarray, a: float):
    """(steps, cpu seconds, wall seconds) from which the error stays below a; NaNs if never."""
    bad = np.flatnonzero(~(err < a))
    if len(bad) == 0:
        k = 0
    elif bad[-1] == len(err) - 1:
        return math.nan, math.nan, math.nan
    else:
        k = bad[-1] + 1
    return float(trace[k, 0]), float(trace[k, 2]), float(trace[k, 1])


def analyse(scene, starts: dict, grid: dict, run_dir: Path, work: Path, log=_log):
    """Rows (one per run) with steps and seconds to each accuracy and the stop rule's end."""
    rows = []
    for state, plan in grid.items():
        start = starts[state]
        with np.load(start) as z:
            meta = {k: z[k].item() for k in z.files if z[k].ndim == 0}
        runs = {}
        for name, seeds in plan.items():
            for seed in seeds:
                f = run_dir / state / f"{name}_seed{seed}.json"
                if f.exists():
                    runs[(name, seed)] = (json.loads(f.read_text()), basin_minimum(scene, f))
        if not runs:
            continue
        smin = start_minimum(scene, start, work)
        e_best = min([smin["energy"]] + [m["energy"] for _, m in runs.values()
                                         if math.isfinite(m["energy"])])
        probe = meta.get("kind") == "probe"
        scale = (e_best - meta["E0"] - meta["W1"]) if probe else e_best
        for (name, seed), (d, m) in runs.items():
            end = d["end"]
            tr = np.array(d["trace"], dtype=float).reshape(-1, 5)
            # the stop rule's end state closes the trace
            if math.isfinite(end.get("energy", math.nan)):
                tr = np.vstack([tr, [end["steps"], end["seconds"], end["cpu_seconds"],
                                     end["energy"], 0.0]])
            err = np.abs(tr[:, 3] - e_best) / abs(scale)
            row = {"state": state, "eps33": meta["eps33"], "kind": meta.get("kind", ""),
                   "setting": name, **{k: v for k, v in d["setting"].items()}, "seed": seed,
                   "tolerance": d["tolerance"], "stop_state": end["state"],
                   "converged": int(bool(end["converged"])), "stop_steps": end["steps"],
                   "stop_cpu_s": end["cpu_seconds"], "stop_wall_s": end["seconds"],
                   "stop_residual": end["residual"], "stop_err": float(err[-1]) if len(err) else math.nan,
                   "basin_err": (m["energy"] - e_best) / abs(scale),
                   "start_err": float(abs(meta.get("E_affine", math.nan) - e_best) / abs(scale))
                   if probe else math.nan,
                   "E_best": e_best, "error_scale": scale, "E_end": end["energy"],
                   "E_basin": m["energy"], "start_pma_min": smin["energy"],
                   "fire_resets": d.get("fire_resets", 0), "build_s": d["build_seconds"],
                   "error": d.get("error", "")}
            for a in ACCURACIES:
                st, cpu, wall = time_to(tr, err, a) if len(tr) else (math.nan,) * 3
                row[f"steps_{a:g}"], row[f"cpu_s_{a:g}"], row[f"wall_s_{a:g}"] = st, cpu, wall
            # the same against the minimum of the basin the run ended in: how fast it converges
            # wherever it goes, apart from which minimum it finds
            if math.isfinite(m["energy"]):
                own = np.abs(tr[:, 3] - m["energy"]) / abs(scale)
                for a in ACCURACIES:
                    st, cpu, _ = time_to(tr, own, a) if len(tr) else (math.nan,) * 3
                    row[f"own_steps_{a:g}"], row[f"own_cpu_s_{a:g}"] = st, cpu
            rows.append(row)
    return rows


QUANTITIES = tuple([f"steps_{a:g}" for a in ACCURACIES] + [f"cpu_s_{a:g}" for a in ACCURACIES]
                   + ["stop_steps", "stop_cpu_s", "stop_err"])
OWN = tuple([f"own_steps_{a:g}" for a in ACCURACIES] + ["basin_err"])


def summarise(rows: list[dict]):
    """Per (state, setting): median, min, max over repeats of each quantity; reached counts."""
    import pandas as pd
    df = pd.DataFrame(rows)
    out = []
    for (state, name), g in df.groupby(["state", "setting"], sort=False):
        r = {"state": state, "eps33": g["eps33"].iloc[0], "setting": name, "repeats": len(g),
             "converged": int(g["converged"].sum())}
        for q in QUANTITIES + OWN:
            if q not in g:
                continue
            v = g[q].astype(float)
            fin = v[np.isfinite(v)]
            r[f"{q}_n"] = len(fin)
            # a repeat that never reached the accuracy counts as infinitely slow in the median
            vv = np.where(np.isfinite(v), v, np.inf)
            med = float(np.median(vv))
            r[f"{q}_median"] = med if math.isfinite(med) else math.nan
            r[f"{q}_min"] = float(fin.min()) if len(fin) else math.nan
            r[f"{q}_max"] = float(fin.max()) if len(fin) else math.nan
        out.append(r)
    return pd.DataFrame(out)


def winners(summary) -> list[dict]:
    """Per state and quantity: the setting with the lowest median (NaN = not reached)."""
    out = []
    for state, g in summary.groupby("state", sort=False):
        for q in QUANTITIES:
            med = g[f"{q}_median"].astype(float)
            if not np.isfinite(med).any():
                out.append({"state": state, "quantity": q, "winner": "none reached"})
                continue
            i = med.idxmin()
            out.append({"state": state, "quantity": q, "winner": g.loc[i, "setting"],
                        "median": float(med[i]), "min": float(g.loc[i, f"{q}_min"]),
                        "max": float(g.loc[i, f"{q}_max"]),
                        "runner_up": (g.loc[med.drop(i).idxmin(), "setting"]
                                      if np.isfinite(med.drop(i)).any() else ""),
                        "runner_up_median": (float(med.drop(i).min())
                                             if np.isfinite(med.drop(i)).any() else math.nan)})
    return out


def choose(summary) -> dict:
    """The choice: among the settings with three or more repeats on every state where all of
    them were measured (the common states), whose repeats all converged and ended within 1e-3
    of the best minimum (increments) and 1e-2 of the probe's C, the lowest sum over the common
    states of the median CPU seconds to the stop rule.  Past jamming every run may end in a
    basin above the best minimum; if none qualifies, the settings whose repeats all reached
    within 1e-2 of the minimum of their own basin on every common state (they converge, only
    elsewhere) compete instead, and only if none does, all of them."""
    full = summary[summary["repeats"] >= 3]
    if full.empty:
        full = summary
    names = list(dict.fromkeys(full["setting"]))
    common = [st for st, g in full.groupby("state", sort=False) if set(names) <= set(g["setting"])]
    tot, ok, own = {}, {}, {}
    for name in names:
        g = full[(full["setting"] == name) & full["state"].isin(common)]
        tot[name] = float(g["stop_cpu_s_median"].sum())
        lim = np.where(g["state"].str.startswith("probe"), 1e-2, 1e-3)
        ok[name] = bool((g["converged"] == g["repeats"]).all()
                        and (g["stop_err_max"].astype(float).values <= lim).all())
        own[name] = bool((g["own_steps_0.01_n"] == g["repeats"]).all())
    good = {k: v for k, v in tot.items() if ok[k]}
    own_good = {k: v for k, v in tot.items() if own[k]}
    pool = good or own_good or tot
    best = min(pool, key=pool.get) if pool else ""
    return {"setting": best, "total_stop_cpu_s": pool.get(best, math.nan), "states": common,
            "all_within_bounds": bool(good), "totals": tot, "within_bounds": ok,
            "own_basin": own, "rule": "best minimum" if good else
            ("own basin" if own_good else "none converged")}


def _fmt(v, kind="g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if kind == "s":
        return f"{v:.0f}" if v >= 10 else f"{v:.1f}"
    if kind == "n":
        return f"{v:,.0f}"
    return f"{v:.1e}"


def _cell(r, q) -> str:
    """median [min-max] of a summary row's quantity, with how many repeats reached it."""
    kind = "n" if "steps" in q else ("s" if "cpu" in q else "g")
    n, rep = int(r[q + "_n"]), int(r["repeats"])
    if n == 0:
        return f"not reached (0/{rep})"
    cell = f"{_fmt(r[q + '_median'], kind)} [{_fmt(r[q + '_min'], kind)}-{_fmt(r[q + '_max'], kind)}]"
    if n < rep:
        cell += f" ({n}/{rep} reached; median over all, the others as never)"
    return cell


def markdown(summary, win, choice, grid_name, load: str) -> str:
    lines = [f"# YADE relaxation settings at the paper size (grid {grid_name})", "",
             "Median [min-max] over the repeats (seeds 1, 2, 3: the start positions perturbed by "
             "1e-9 R; 'n=1': one repeat). Steps and CPU seconds of the yade process to each "
             "accuracy (error below it from then on to the end); 'n/3' counts the repeats that "
             "reached it ('-': none, or a repeat that did not reach it makes the median '-'). "
             "Increments: relative energy error against the best minimum found from that state; "
             "probe: error relative to the probe's second-order energy (the error of its C). "
             "stop: the study's stop rule (residual 1e-4 for increments, 1e-5 for the probe, "
             "every 200 steps); stop err: the error it ended at.", ""]
    head = ["state", "setting"] + [f"steps to {a:g}" for a in ACCURACIES] +            [f"s to {a:g}" for a in ACCURACIES] + ["stop steps", "stop s", "stop err"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("| " + " | ".join("---" for _ in head) + " |")
    for _, r in summary.iterrows():
        cells = [r["state"], r["setting"] + (f" (n={int(r['repeats'])})" if r["repeats"] < 3 else "")]
        for q in QUANTITIES:
            cells.append(_cell(r, q))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Against the minimum of the basin each run ended in (gma.pma from its end "
              "positions): steps to each accuracy there, and how far that basin's minimum lies "
              "above the best one (basin err, in the same units): the speed of convergence apart "
              "from which minimum a run finds.", ""]
    head = ["state", "setting"] + [f"steps to {a:g} (own)" for a in ACCURACIES] + ["basin err"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("| " + " | ".join("---" for _ in head) + " |")
    for _, r in summary.iterrows():
        cells = [r["state"], r["setting"] + (f" (n={int(r['repeats'])})" if r["repeats"] < 3 else "")]
        for q in OWN:
            cells.append(_cell(r, q) if f"{q}_median" in r else "-")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Winner per state and quantity (lowest median; range over its repeats; the "
              "runner-up's median):", ""]
    lines.append("| state | quantity | winner | median [min-max] | runner-up (median) |")
    lines.append("| --- | --- | --- | --- | --- |")
    for w in win:
        if w["winner"] == "none reached":
            lines.append(f"| {w['state']} | {w['quantity']} | none reached | | |")
            continue
        kind = "n" if "steps" in w["quantity"] else ("s" if "cpu" in w["quantity"] else "g")
        lines.append(f"| {w['state']} | {w['quantity']} | {w['winner']} | {_fmt(w['median'], kind)} "
                     f"[{_fmt(w['min'], kind)}-{_fmt(w['max'], kind)}] | {w['runner_up']} "
                     f"({_fmt(w['runner_up_median'], kind)}) |")
    def _mark(k):
        if choice["within_bounds"][k]:
            return ""
        return " (out of bounds)" if choice["own_basin"][k] else " (out of bounds, own basin not reached)"

    lines += ["", f"Choice (the lowest sum over the states {', '.join(choice['states'])} of the "
              f"median CPU seconds to the stop rule, among the settings with three repeats there "
              f"whose repeats all converged and ended within 1e-3 of the best minimum, 1e-2 of "
              f"the probe's C; if none does, among those whose repeats all came within 1e-2 of "
              f"their own basin's minimum; chosen by: {choice['rule']}): **{choice['setting']}**"
              f" ({_fmt(choice['total_stop_cpu_s'], 's')} CPU s summed; totals: "
              + ", ".join(f"{k} {_fmt(v, 's')}{_mark(k)}"
                          for k, v in sorted(choice["totals"].items(), key=lambda kv: kv[1]))
              + ").", ""]
    if load:
        lines.append(f"Machine while measuring: {load}.")
    return "\n".join(lines) + "\n"


def paper_main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="study_yade_settings.py paper",
                                description="YADE relaxation settings at the paper size")
    p.add_argument("--scene", default="paper10")
    p.add_argument("--grid", default="default", choices=sorted(GRIDS))
    p.add_argument("--runs", default=str(REPO / "runs"))
    p.add_argument("--reports", default=str(REPO / "reports"))
    p.add_argument("--kept", default=str(KEPT_STATE))
    p.add_argument("--prepare-only", action="store_true")
    p.add_argument("--analyse-only", action="store_true", help="tables from the runs on disk")
    p.add_argument("--states", default="", help="only these states (comma-separated)")
    p.add_argument("--settings", default="", help="only these settings (comma-separated)")
    a = p.parse_args(argv)
    from gma import scene as scene_mod
    scene_path = Path(scene_mod.resolve(a.scene)).resolve()
    scene = scene_mod.load(scene_path)
    work = Path(a.runs) / "bench" / "yade_settings"
    run_dir = work / "runs"     # one folder for every grid: the same run is the same file
    starts = prepare_states(scene, work / "states", Path(a.kept))
    if a.prepare_only:
        return 0
    grid = {k: {n: sd for n, sd in v.items() if not a.settings or n in a.settings.split(",")}
            for k, v in GRIDS[a.grid].items() if not a.states or k in a.states.split(",")}
    y = scene.yade
    t0 = time.time()
    load = {}
    if not a.analyse_only:
        sys.path.insert(0, str(REPO / "benchmarks"))
        import bench_yade as by
        load = {"start": f"load average {by._loadavg():.2f}, nice {os.nice(0)}, "
                         f"{os.cpu_count()} cores ({by.cpu_model()})"}
        for state, plan in grid.items():
            probe = state.startswith("probe")
            tol = y.tolerance if probe else y.tolerance * y.path_tolerance_factor
            for seed in sorted({sd for seeds in plan.values() for sd in seeds}):
                for name, seeds in plan.items():
                    if seed in seeds:
                        run_setting(scene_path, starts[state], run_dir / state, name,
                                    SETTINGS[name], tol, (seed,), y.max_steps)
        load["end"] = f"load average {by._loadavg():.2f}"
        _log(f"study: runs done in {(time.time() - t0) / 60:.1f} min")
    rows = analyse(scene, starts, grid, run_dir, work / "states")
    if not rows:
        _log("study: no runs on disk")
        return 1
    import pandas as pd
    out = Path(a.reports) / scene.name
    out.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(rows)
    df.to_csv(out / "yade_settings.csv", index=False, float_format="%.10g")
    summary = summarise(rows)
    summary.to_csv(out / "yade_settings_summary.csv", index=False, float_format="%.6g")
    win = winners(summary)
    pd.DataFrame(win).to_csv(out / "yade_settings_winners.csv", index=False, float_format="%.6g")
    choice = choose(summary)
    cpu = float(df["stop_cpu_s"].sum() + df["build_s"].sum())
    load_text = "; ".join(f"{k}: {v}" for k, v in load.items())
    load_text += (f"; {len(df)} runs, {cpu / 60:.1f} min of one core (CPU of the yade "
                  "relaxations and builds)")
    (out / "yade_settings.md").write_text(markdown(summary, win, choice, a.grid, load_text))
    _log(f"study: {len(df)} runs -> {out / 'yade_settings.csv'}, {out / 'yade_settings.md'}; "
         f"choice {choice['setting']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
