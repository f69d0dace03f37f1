"""What the GMA parameters are functions of: the collapse across loading paths and the
out-of-sample prediction (gma.statefunctions), from records.

    python -m analysis paths RUN [RUN ...] [--engine pma] [--runs runs] [--out reports]
        [--name NAME]

Each RUN is a run directory name under --runs (``<runs>/<RUN>/<engine>/``, a record with its
fit.csv), one loading path each; the lateral ratio r = deps11/deps33 is read from the
record's scene (0, the die, when the scene has none).  Per probe point: the fitted
parameters (points flagged unjammed or without a load-bearing network are left out:
gma.stats.EXCLUDE_PARAM_FLAGS), the measured C, and the state variables: the mean
pressure from steps.csv, the coordination without rattlers, the mean normal force and the
contact-normal fabric deviator from contacts/step_<k>.npz.

Writes reports/<NAME>/paths.md, paths_collapse.csv, paths_prediction.csv and
paths_collapse.png, paths_prediction.png (NAME defaults to the runs joined by '+').
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.data import load_engine
from gma import statefunctions as sf
from gma.conventions import ORTHO9
from gma.stats import EXCLUDE_PARAM_FLAGS


class PathDataError(ValueError):
    """A record cannot give a path table; the message names the file and what is missing."""


def _flags(v) -> set:
    return set(filter(None, (x.strip() for x in str(v).split(";")))) if isinstance(v, str) else set()


def contact_state(npz: Path) -> tuple[float, float]:
    """(mean normal force of the loaded particle-particle contacts, fabric deviator)."""
    if not npz.exists():
        raise PathDataError(f"{npz}: missing (the probe point's contacts; rerun the record)")
    with np.load(npz) as z:
        for key in ("fn", "normal", "is_wall"):
            if key not in z.files:
                raise PathDataError(f"{npz}: no '{key}' array")
        keep = (~z["is_wall"].astype(bool)) & (z["fn"] > 0)
        fn, normals = z["fn"][keep], z["normal"][keep]
    if not len(fn):
        return math.nan, math.nan
    return float(np.mean(fn)), sf.fabric_deviator(normals)


def lateral_ratio(meta: dict) -> float:
    return float((meta.get("scene") or {}).get("loading", {}).get("lateral_ratio", 0.0))


def path_table(run_dir: Path, engine: str, name: str) -> sf.PathTable:
    er = load_engine(run_dir, engine)
    if er.record is None or not er.has_fit:
        raise PathDataError(f"{run_dir}: " + ("; ".join(er.problems) or "no record or fit.csv")
                            + f" (run `make compact` and `make fit` for {name})")
    fit = er.fit
    keep = [not (_flags(f) & set(EXCLUDE_PARAM_FLAGS)) for f in fit.get("flags", [""] * len(fit))]
    fit = fit[np.array(keep, dtype=bool)]
    fit = fit.dropna(subset=list(sf.PARAMS))
    steps = er.record.steps.set_index("step")
    rows = []
    for _, r in fit.iterrows():
        k = int(r["step"])
        s = steps.loc[k]
        f_mean, dev = contact_state(run_dir / "contacts" / f"step_{k:04d}.npz")
        rows.append({"step": k, "eps33": float(r["eps33"]),
                     "pressure": float(s["sigma11"] + s["sigma22"] + s["sigma33"]) / 3.0,
                     "coordination": float(s["coordination"]), "mean_force": f_mean,
                     "fabric_deviator": dev,
                     **{p: float(r[p]) for p in sf.PARAMS}, **{c: float(r[c]) for c in ORTHO9}})
    t = pd.DataFrame(rows)
    if not len(t):
        raise PathDataError(f"{run_dir}/fit.csv: no probe point with fitted parameters")
    state = {v: t[v].to_numpy() for v in (*sf.STATE_VARIABLES, sf.FABRIC_VARIABLE)}
    last = er.record.steps.iloc[-1]
    return sf.PathTable(name, state, {p: t[p].to_numpy() for p in sf.PARAMS},
                        t[list(ORTHO9)].to_numpy(), t["eps33"].to_numpy(),
                        lateral_ratio(er.meta),
                        last_stress_ratio=float(last["sigma11"] / last["sigma33"]))


def collapse_table(paths) -> pd.DataFrame:
    rows = []
    for param in sf.PARAMS:
        for rank, c in enumerate(sf.rank_collapses(paths, param)):
            rows.append({"param": param, "variable": c.variable, "rank": rank + 1,
                         "pooled_rms": c.pooled_rms, "own_rms": c.own_rms, "ratio": c.ratio,
                         **{f"rms_{k}": v for k, v in c.per_path_rms.items()}})
    return pd.DataFrame(rows)


def prediction_table(preds) -> pd.DataFrame:
    rows = []
    for pr in preds:
        rows.append({"path": pr.path, "trained_on": "+".join(pr.trained_on),
                     **{f"var_{k}": v for k, v in pr.variables.items()},
                     **{k: v for k, v in pr.median_abs_error.items()}})
    return pd.DataFrame(rows)


def _fmt_rms(param: str, v: float) -> str:
    return f"{100 * v:.1f} %" if param in sf.STIFFNESS_PARAMS else f"{v:.3f}"


def write_paths_report(names, runs="runs", out="reports", engine="pma", name=None) -> dict:
    paths = [path_table(Path(runs) / n / engine, engine, n) for n in names]
    return report_paths(paths, Path(out) / (name or "+".join(names)), engine)


def report_paths(paths, odir: Path, engine: str) -> dict:
    """odir/paths.md and its tables and figures, from the paths' tables (path_table)."""
    odir.mkdir(parents=True, exist_ok=True)
    col = collapse_table(paths)
    col.to_csv(odir / "paths_collapse.csv", index=False)
    lines = [f"# What the GMA parameters are functions of: {len(paths)} loading paths ({engine})",
             "", "Paths (lateral ratio r = deps11/deps33; probe points used, unjammed ones left out):", ""]
    lines += [f"- `{p.name}`: r = {p.lateral_ratio:g}, {len(p)} points, eps33 "
              f"{p.eps33.min():.3f} .. {p.eps33.max():.3f}" for p in paths]
    lines += ["", "## Collapse", "",
              "One function of the state variable fitted to all paths (pooled) against each path's "
              "own fit of the same quadratic form (own). A ratio near 1 is a collapse; Kn, Ks in "
              "relative (log) units, the fabric parameters in absolute units. "
              + "; ".join(f"{k}: {v}" for k, v in sf.STATE_VARIABLES.items())
              + f"; {sf.FABRIC_DESCRIPTION}.", "",
              "| parameter | state variable | pooled rms | own rms | ratio |", "|---|---|---|---|---|"]
    for _, r in col.iterrows():
        best = " (best)" if r["rank"] == 1 else ""
        lines.append(f"| {r['param']} | {r['variable']}{best} | {_fmt_rms(r['param'], r['pooled_rms'])} "
                     f"| {_fmt_rms(r['param'], r['own_rms'])} | {r['ratio']:.2f} |")
    res = {"md": odir / "paths.md", "collapse": col}
    _fig_collapse(paths, col, odir / "paths_collapse.png")
    lines += ["", "![collapse](paths_collapse.png)"]
    if len(paths) >= 3:
        preds = sf.leave_one_out(paths)
        pt = prediction_table(preds)
        pt.to_csv(odir / "paths_prediction.csv", index=False)
        lines += ["", "## Out-of-sample prediction", "",
                  "C along each path from the state functions fitted on the other paths (each "
                  "parameter's best variable on those paths), through the GMA model; median "
                  "|predicted - measured| / |measured| over the path's points:", "",
                  "| path | " + " | ".join(ORTHO9) + " |", "|---|" + "---|" * len(ORTHO9)]
        for pr in preds:
            lines.append(f"| {pr.path} | " + " | ".join(f"{100 * pr.median_abs_error[k]:.1f} %"
                                                        for k in ORTHO9) + " |")
        _fig_prediction(preds, odir / "paths_prediction.png")
        lines += ["", "![prediction](paths_prediction.png)"]
        res["prediction"] = pt
    else:
        lines += ["", f"The out-of-sample prediction needs three or more paths ({len(paths)} given)."]
    res["md"].write_text("\n".join(lines) + "\n")
    return res


def _fig_collapse(paths, col, path: Path) -> None:
    from analysis.figures import new_figure, save_figure
    fig = new_figure((12, 6.5))
    axes = fig.subplots(2, 3).ravel()
    for ax, param in zip(axes, sf.PARAMS):
        best = col[(col["param"] == param) & (col["rank"] == 1)].iloc[0]
        v = best["variable"]
        for p in paths:
            ax.plot(p.state[v], p.params[param], "o-", ms=3, label=f"{p.name} (r = {p.lateral_ratio:g})")
        f = sf.fit_state_function(paths, param, v)
        xs = np.linspace(*f.x_range, 100)
        ax.plot(xs, f(xs), "k--", lw=1, label="pooled fit")
        if param in sf.STIFFNESS_PARAMS:
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.set_xlabel(v)
        ax.set_title(f"{param}: ratio {best['ratio']:.2f}")
    axes[0].legend(fontsize=7)
    axes[-1].axis("off")
    save_figure(fig, path)


def _fig_prediction(preds, path: Path) -> None:
    from analysis.figures import new_figure, save_figure
    fig = new_figure((8, 3.6))
    ax = fig.subplots()
    w = 0.8 / len(preds)
    x = np.arange(len(ORTHO9))
    for i, pr in enumerate(preds):
        ax.bar(x + i * w, [100 * pr.median_abs_error[k] for k in ORTHO9], w, label=pr.path)
    ax.set_xticks(x + 0.4 - w / 2, ORTHO9)
    ax.set_ylabel("median |error| (%)")
    ax.set_title("C predicted out of sample from the other paths' state functions")
    ax.legend(fontsize=7)
    save_figure(fig, path)


# --------------------------------------------------------------------------
# the study of gma.paths: paths, boundary effect, state functions, prediction

BOUNDARY_QUANTITIES = ("C11", "C33", "C13", "C44", "C66", "C12", "Kn", "Ks", "a20", "a40", "a20p")


def boundary_table(walls: sf.PathTable, periodic: sf.PathTable) -> pd.DataFrame:
    """Per probe point (the same volumes: gma.paths), walls against periodic: the relative
    difference (walls - periodic) / |periodic| of the C components and of Kn, Ks, and the
    difference of the fabric parameters."""
    n = min(len(walls), len(periodic))
    rows = []
    for i in range(n):
        row = {"point": i, "eps33": float(walls.eps33[i])}
        for q in BOUNDARY_QUANTITIES:
            if q in ORTHO9:
                j = ORTHO9.index(q)
                a, b = walls.C[i, j], periodic.C[i, j]
                row[q] = (a - b) / abs(b) if b else math.nan
            elif q in sf.STIFFNESS_PARAMS:
                a, b = walls.params[q][i], periodic.params[q][i]
                row[q] = (a - b) / abs(b) if b else math.nan
            else:
                row[q] = walls.params[q][i] - periodic.params[q][i]
        rows.append(row)
    return pd.DataFrame(rows)


def boundary_decay(by_size: dict) -> dict:
    """The die's boundary effect against N from {N: [boundary_table of each seed]}: per N the
    median over points of max |relative C difference| of the normal components, its mean over
    the seeds with a t interval (gma.stats.t_interval; one seed: no interval), and the size at
    which a N^(-1/3) law (surface over volume) fitted to the means reaches 5 %."""
    from gma.stats import t_interval
    per_seed, med, spread = {}, {}, {}
    for n, tabs in sorted(by_size.items()):
        vals = [float(t[["C11", "C33", "C13", "C12"]].abs().max(axis=1).median())
                for t in (tabs if isinstance(tabs, list) else [tabs])]
        per_seed[n] = vals
        med[n] = float(np.mean(vals))
        if len(vals) >= 2:
            mean, lo, hi, sd, k = t_interval(vals)
            spread[n] = {"sd": sd, "lo": lo, "hi": hi, "seeds": k}
    out = {"median_normal": med, "per_seed": per_seed, "spread": spread}
    ns = np.array([n for n, v in med.items() if v > 0])
    if len(ns) >= 2:
        vs = np.array([med[n] for n in ns])
        b, a = np.polyfit(np.log(ns), np.log(vs), 1)          # log v = a + b log N
        out["exponent"] = float(b)
        amp = float(np.exp(np.mean(np.log(vs) + np.log(ns) / 3.0)))   # v = amp N^-1/3
        out["n_for_5pct_third_law"] = float((amp / 0.05) ** 3)
    return out


def write_study(scene: str, ratios, containers, sizes=(), runs="runs", out="reports",
                engine="pma", seeds=()) -> dict:
    """reports/<scene>-paths[-yade]/paths.md: the members of gma.paths (paths, boundary effect
    with its seed spread when ``seeds`` were run, state functions, prediction) with their
    figures and tables."""
    from gma import scene as scene_mod
    base = scene_mod.load(scene_mod.resolve(scene, Path(__file__).resolve().parent.parent / "scenes"))
    name = f"{base.name}-paths" + ("" if engine == "pma" else f"-{engine}")
    odir = Path(out) / name
    odir.mkdir(parents=True, exist_ok=True)
    every, absent = _member_tables(base, ratios, containers, sizes, runs, engine, seeds)
    missing = [f"{mname}: {why}" for mname, _, why in absent]
    seed0 = base.particles.seed
    found = {k[:3]: t for k, t in every.items() if k[3] == seed0}
    n_paths = len(set(k[0] for k in found))
    lines = [f"# Beyond the die: {scene} on {n_paths} strain path{'s' * (n_paths != 1)}, "
             f"{', '.join(sorted(set(k[1] for k in found)))} ({engine})", ""]
    lines += _missing_lines(base, absent, engine)
    N0 = base.particles.count
    res = {"md": odir / "paths.md", "missing": missing}
    lines += _paths_lines(found, N0)
    boundary_lines, boundary = _boundary_section(every, ratios, sizes, N0, seed0, odir)
    lines += boundary_lines
    res.update(boundary)
    for c in containers:
        tabs = [found[(r, c, N0)] for r in ratios if (r, c, N0) in found]
        if len(tabs) < 2:
            continue
        sub = report_paths(tabs, odir / c, engine)
        lines += ["", f"## State functions and prediction ({c})", "",
                  f"[{c}/paths.md]({c}/paths.md): "]
        lines += (sub["md"].read_text().split("\n", 2)[2]).replace("](paths_", f"]({c}/paths_").split("\n")
        res[c] = sub
    res["md"].write_text("\n".join(lines) + "\n")
    return res


def _member_tables(base, ratios, containers, sizes, runs, engine, seeds=()):
    """({(lateral ratio, container, sphere count, seed): PathTable}, [(name, scene, why) of
    the members without one])."""
    from gma import paths as paths_mod
    found, missing = {}, []
    for mname, sc in paths_mod.members(base, ratios, containers, sizes, None, seeds):
        key = (sc.loading.lateral_ratio, sc.loading.container, sc.particles.count,
               sc.particles.seed)
        try:
            found[key] = path_table(Path(runs) / mname / engine, engine, mname)
        except PathDataError as exc:
            missing.append((mname, sc, str(exc)))
    return found, missing


def _missing_lines(base, absent, engine: str) -> list:
    """The report's list of the members without a record: the base seed's one by one (with
    why), the other seeds' grouped by sphere count (a seed study run at some sizes only
    leaves whole groups), each group with the command that runs exactly it."""
    if not absent:
        return []
    seed0 = base.particles.seed
    own = [(m, why) for m, sc, why in absent if sc.particles.seed == seed0]
    groups: dict = {}
    for _, sc, _ in absent:
        if sc.particles.seed != seed0:
            groups.setdefault(sc.particles.count, set()).add(sc.particles.seed)
    engine_arg = "" if engine == "pma" else f" ENGINE={engine}"
    lines = [f"Members without a record ({len(absent)}; `make paths SCENE={base.name}"
             f"{engine_arg}` runs them):", ""]
    lines += [f"- {m}: {why}" for m, why in own]
    flag = "" if engine == "pma" else f" --engine {engine}"
    for n, seeds in sorted(groups.items()):
        listed = " ".join(str(s) for s in sorted(seeds))
        lines.append(f"- the die's walls/periodic pair at {n:,} spheres, seeds {listed}: "
                     f"`python -m gma.paths {base.name} --ratios 0 --sizes \"{n}\" "
                     f"--seeds \"{listed}\"{flag}`")
    return lines + [""]


def _paths_lines(found: dict, count: int) -> list:
    """The stress ratio and the stiffness along each path of ``count`` spheres."""
    lines = ["## Paths", "", "| path | container | points | eps33 range | sigma11/sigma33 "
             "(last) | C33/C11 (last) |", "|---|---|---|---|---|---|"]
    j11, j33 = ORTHO9.index("C11"), ORTHO9.index("C33")
    for (r, c, n), t in sorted(found.items()):
        if n != count:
            continue
        lines.append(f"| r = {r:g} | {c} | {len(t)} | {t.eps33.min():.3f} .. {t.eps33.max():.3f} "
                     f"| {t.last_stress_ratio:.3f} | {t.C[-1, j33] / t.C[-1, j11]:.3f} |")
    return lines


def _boundary_section(every: dict, ratios, sizes, N0: int, seed0: int,
                      odir: Path) -> tuple[list, dict]:
    """Walls against periodic on every path with both (paths_boundary.csv), and the die's
    boundary effect against the sphere count over the seeds run; (lines, {"decay",
    "boundary"} when made)."""
    found = {k[:3]: t for k, t in every.items() if k[3] == seed0}
    pairs = {r: (found[(r, "walls", N0)], found[(r, "periodic", N0)])
             for r in ratios if (r, "walls", N0) in found and (r, "periodic", N0) in found}
    if not pairs:
        return [], {}
    lines = ["", "## Boundary effect: walls against a periodic cell", "",
             "At the same volumes and strain path, (walls - periodic) / |periodic| of C and "
             "Kn, Ks (the fabric parameters: walls - periodic), median over the probe points "
             "(each point's values in paths_boundary.csv):", "",
             "| path | " + " | ".join(BOUNDARY_QUANTITIES) + " |",
             "|---|" + "---|" * len(BOUNDARY_QUANTITIES)]
    frames = []
    for r, (w, p) in pairs.items():
        bt = boundary_table(w, p).assign(lateral_ratio=r, count=N0, seed=seed0)
        frames.append(bt)
        cells = [(f"{100 * bt[q].median():+.1f} %" if q in ORTHO9 or q in sf.STIFFNESS_PARAMS
                  else f"{bt[q].median():+.3f}") for q in BOUNDARY_QUANTITIES]
        lines.append(f"| r = {r:g} | " + " | ".join(cells) + " |")
    by_size = {}
    for n in [N0] + [int(v) for v in sizes if int(v) != N0]:
        for seed in sorted({k[3] for k in every}):
            w, p = every.get((0.0, "walls", n, seed)), every.get((0.0, "periodic", n, seed))
            if w is None or p is None:
                continue
            bt = boundary_table(w, p)
            if not (n == N0 and seed == seed0):
                frames.append(bt.assign(lateral_ratio=0.0, count=n, seed=seed))
            by_size.setdefault(n, []).append(bt)
    pd.concat(frames, ignore_index=True).to_csv(odir / "paths_boundary.csv", index=False)
    res = {}
    if len(by_size) >= 2:
        dec = boundary_decay(by_size)
        lines += _decay_lines(dec)
        res["decay"] = dec
    res["boundary"] = pairs
    return lines, res


def _decay_lines(dec: dict) -> list:
    lines = ["", "The die's boundary effect against the sphere count (median over the "
             "probe points of the largest |relative difference| of C11, C33, C13, C12; "
             "mean over the packing seeds, with the t 95 % interval of that mean where "
             "there are two or more):", "",
             "| N | seeds | boundary effect | 95 % interval | per seed |", "|---|---|---|---|---|"]
    for n, v in dec["median_normal"].items():
        sp = dec["spread"].get(n)
        ci = f"[{100 * sp['lo']:.1f}, {100 * sp['hi']:.1f}] %" if sp else "one seed"
        each = ", ".join(f"{100 * x:.1f}" for x in dec["per_seed"][n])
        lines.append(f"| {n} | {len(dec['per_seed'][n])} | {100 * v:.1f} % | {ci} | {each} |")
    if "exponent" in dec:
        lines += ["", f"Fitted exponent of N: {dec['exponent']:.2f} (a surface effect "
                  f"is -1/3); on the N^(-1/3) law the walled die's C is within 5 % of the "
                  f"periodic one from N = {dec['n_for_5pct_third_law']:.0f} spheres."]
    return lines
