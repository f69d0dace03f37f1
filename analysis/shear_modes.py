"""The report section "Shear probes: tilt against slide" (issue 8).

Reads, for each engine, the tilt record ``<runs>/<scene>/<engine>/`` and the
slide record ``<runs>/<scene>-slide/<engine>/`` (gma.shearmodes derives it;
``make shear-modes``), their fit.csv and, when present, the
``sensitivity.csv`` that ``python -m gma sensitivity`` writes (gma.sensitivity:
the fitted parameters with the measured shear components scaled down).
Nothing here computes physics: it reads the tables, draws and judges them
with the thresholds of analysis.claims.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from analysis import claims as cl
from analysis.data import ENGINE_LABELS, ENGINES, PARAM_LABELS, PARAMS, load_engine
from analysis.figures import new_figure, pa_scale, save_figure

MODES = ("tilt", "slide")
MODE_STYLE = {"tilt": {"ls": "-", "marker": "o"}, "slide": {"ls": "--", "marker": "s"}}
ENGINE_COLOR = {"yade": "#1f77b4", "pma": "#d62728"}
FIG_MODES = "shear_modes.png"
FIG_SENS = "shear_sensitivity.png"
# the fabric parameters the contacts give (gma.micro): compared with both fits
MICRO_PARAMS = ("a20", "a40", "a20p")


def mode_dir(root: Path, scene: str, mode: str) -> Path:
    return Path(root) / (scene if mode == "tilt" else f"{scene}-{mode}")


def load(scene: str, runs=("runs",)) -> dict:
    """{(engine, mode): (EngineRun, sensitivity DataFrame or None)} for what exists."""
    roots = [Path(r) for r in ([runs] if isinstance(runs, (str, Path)) else runs)]
    out = {}
    for eng in ENGINES:
        for mode in MODES:
            for root in roots:
                d = mode_dir(root, scene, mode) / eng
                if (d / "meta.json").exists():
                    run = load_engine(d, eng)
                    sens = None
                    if (d / "sensitivity.csv").exists():
                        sens = pd.read_csv(d / "sensitivity.csv")
                    out[(eng, mode)] = (run, sens)
                    break
    return out


def _fit(found, eng, mode):
    item = found.get((eng, mode))
    return None if item is None or not item[0].has_fit else item[0].fit.sort_values("eps33")


def claim_rows(found: dict) -> list:
    """[(claim, test, {(engine, mode): Outcome})] for the four claims of the comparison."""
    checks = [
        ("shear stiffness very close to zero", f"max(C44, C55, C66) / max(C11, C22, C33) < "
         f"{cl.SHEAR_RATIO_TOL:g} at every point", cl.check_shear),
        ("a20 -> -0.50", f"|a20 + 0.50| <= {cl.A20_TOL} at eps33 = 0.41",
         lambda r: cl.check_asymptote(r, "a20", cl.A20_TARGET, cl.A20_TOL)),
        ("a40 -> 2.00", f"|a40 - 2.00| <= {cl.A40_TOL} at eps33 = 0.41",
         lambda r: cl.check_asymptote(r, "a40", cl.A40_TARGET, cl.A40_TOL)),
        ("some discrepancy in the fit of the shear modulus", f"fit misses C44, C55 or C66 by "
         f"more than {cl.FIT_TOL:.0%} somewhere", cl.check_shear_misfit),
        ("the fit predicts the normal and coupling components", f"within {cl.FIT_TOL:.0%} at "
         f"every point", cl.check_fit),
    ]
    rows = []
    for name, test, fn in checks:
        out = {}
        for key, (run, _) in found.items():
            try:
                out[key] = fn(run)
            except Exception as exc:  # never stop the report
                out[key] = cl.Outcome("n/a", cl.UNTESTABLE, f"{type(exc).__name__}: {exc}")
        rows.append((name, test, out))
    return rows


def micro_agreement(found: dict) -> list:
    """[(engine, mode, {param: mean |fit - micro|}, n points)] over the fitted points."""
    out = []
    for eng in ENGINES:
        for mode in MODES:
            f = _fit(found, eng, mode)
            if f is None:
                continue
            d, n = {}, 0
            for p in MICRO_PARAMS:
                if p in f and "micro_" + p in f:
                    diff = (f[p] - f["micro_" + p]).abs().to_numpy(float)
                    diff = diff[np.isfinite(diff)]
                    d[p] = float(diff.mean()) if diff.size else math.nan
                    n = max(n, diff.size)
            out.append((eng, mode, d, n))
    return out


# --------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------
def fig_modes(found: dict, path) -> Path:
    """C44, C55, C66 (top) and the five parameters (bottom) against eps33, tilt (solid) and
    slide (dashed) per engine; the contact estimates of a20, a40, a'20 as crosses."""
    fig = new_figure((15.0, 7.5))
    fits = {(e, m): _fit(found, e, m) for e in ENGINES for m in MODES}
    fits = {k: v for k, v in fits.items() if v is not None}
    allC = np.concatenate([v[["C44", "C55", "C66"]].to_numpy(float).ravel()
                           for v in fits.values()]) if fits else np.array([1.0])
    div, unit = pa_scale(allC)
    for i, c in enumerate(("C44", "C55", "C66")):
        ax = fig.add_subplot(2, 5, i + 1)
        for (e, m), f in fits.items():
            ax.plot(f["eps33"], f[c] / div, color=ENGINE_COLOR[e], **MODE_STYLE[m], ms=3,
                    label=f"{ENGINE_LABELS[e]}, {m}")
        ax.axhline(0, color="#999999", lw=0.6)
        ax.set_title(f"{c} measured ({unit})", fontsize=9)
        ax.set_xlabel(r"$\epsilon_{33}$")
        ax.grid(alpha=0.3)
        if i == 0 and fits:
            ax.legend(fontsize=6.5)
    ax = fig.add_subplot(2, 5, 4)
    for (e, m), f in fits.items():
        if "err_ti_C44" in f:
            ax.plot(f["eps33"], 100 * f["err_ti_C44"].abs(), color=ENGINE_COLOR[e],
                    **MODE_STYLE[m], ms=3, label=f"C44, {e} {m}")
        norm = [c for c in ("err_ti_C11", "err_ti_C33", "err_ti_C12", "err_ti_C13") if c in f]
        if norm:
            ax.plot(f["eps33"], 100 * f[norm].abs().max(axis=1), color=ENGINE_COLOR[e],
                    ls=MODE_STYLE[m]["ls"], marker="x", ms=4, alpha=0.6,
                    label=f"max normal, {e} {m}")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_title("fit error |fit - measured| / |measured| (%)", fontsize=9)
    ax.set_xlabel(r"$\epsilon_{33}$")
    ax.grid(alpha=0.3)
    if fits:
        ax.legend(fontsize=5.5)
    fig.add_subplot(2, 5, 5).axis("off")
    for i, p in enumerate(PARAMS):
        ax = fig.add_subplot(2, 5, 6 + i)
        dv, un = (1.0, "")
        if p in ("Kn", "Ks") and fits:
            dv, un = pa_scale(np.concatenate([f[p].to_numpy(float) for f in fits.values()]))
        for (e, m), f in fits.items():
            ax.plot(f["eps33"], f[p] / dv, color=ENGINE_COLOR[e], **MODE_STYLE[m], ms=3,
                    label=f"{e}, {m}")
            if m == "tilt" and "micro_" + p in f and p in MICRO_PARAMS:
                ax.plot(f["eps33"], f["micro_" + p], color=ENGINE_COLOR[e], ls="none",
                        marker="x", ms=5, label=f"contacts, {e}")
        if p == "a20":
            ax.axhline(cl.A20_TARGET, color="k", lw=0.8, ls=":", label="paper -0.50")
        if p == "a40":
            ax.axhline(cl.A40_TARGET, color="k", lw=0.8, ls=":", label="paper 2.00")
        ax.set_title(PARAM_LABELS[p] + (f" ({un})" if un else ""), fontsize=9)
        ax.set_xlabel(r"$\epsilon_{33}$")
        ax.grid(alpha=0.3)
        if i in (2, 3) and fits:
            ax.legend(fontsize=5.5)
    fig.subplots_adjust(hspace=0.4, wspace=0.35)
    fig.suptitle("Shear probes: tilt (walls rotate, solid) against slide (walls only "
                 "translate, dashed)", fontsize=11)
    return save_figure(fig, path)


def fig_sensitivity(found: dict, path) -> Path:
    """a20 and a40 fitted with the measured shear scaled by s (gma.sensitivity), per probe
    point (colour: eps33), from each engine's tilt record."""
    import matplotlib
    fig = new_figure((11.0, 4.2))
    axes = [fig.add_subplot(1, 3, k + 1) for k in range(3)]
    cmap = matplotlib.colormaps["viridis"]
    for eng in ENGINES:
        item = found.get((eng, "tilt"))
        if item is None or item[1] is None or not len(item[1]):
            continue
        s = item[1]
        e_all = s["eps33"].unique()
        lo, hi = float(np.min(e_all)), float(np.max(e_all))
        for e, g in s.groupby("eps33"):
            g = g.sort_values("factor")
            col = cmap((e - lo) / (hi - lo) if hi > lo else 0.5)
            for ax, p in zip(axes, ("a20", "a40", "max_err")):
                y = 100 * g[p] if p == "max_err" else g[p]
                ax.plot(g["factor"], y, color=col, ls="-" if eng == "pma" else "--",
                        marker="o", ms=3, label=f"{eng} eps33 = {e:.2f}")
    for ax, p in zip(axes, ("a20", "a40", "max_err")):
        ax.set_xscale("log")
        ax.set_xlabel("shear scale s (C44, C55, C66 x s)")
        ax.grid(alpha=0.3)
        ax.set_title({"a20": PARAM_LABELS["a20"], "a40": PARAM_LABELS["a40"],
                      "max_err": "largest TI fit error (%)"}[p], fontsize=10)
    axes[0].axhline(cl.A20_TARGET, color="k", lw=0.8, ls=":")
    axes[1].axhline(cl.A40_TARGET, color="k", lw=0.8, ls=":")
    if axes[0].lines:
        axes[0].legend(fontsize=5.5, ncol=2)
    fig.suptitle("How the fitted fabric hangs on the measured shear stiffness", fontsize=11)
    fig.subplots_adjust(wspace=0.3)
    return save_figure(fig, path)


# --------------------------------------------------------------------------
# the section
# --------------------------------------------------------------------------
def _g(x, d=3):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "n/a" if not math.isfinite(x) else f"{x:.{d}g}"


def section(doc, scene: str, runs, out_dir: Path) -> dict:
    """Add the section to ``doc`` (analysis.report.Doc); returns {figure name: path}."""
    doc.h(2, "Shear probes: tilt against slide")
    found = load(scene, runs)
    _intro(doc, scene)
    if not _comparable(doc, found, scene):
        return {}
    figures = {"shear_modes": fig_modes(found, out_dir / FIG_MODES)}
    doc.fig(figures["shear_modes"], "Top: the measured shear components and the fit errors "
            "(C44 and the largest normal one) in both modes. Bottom: the five fitted parameters "
            "in both modes; crosses: the contact estimates (gma.micro) of a20, a40 (contact "
            "directions weighted s_n |l|^2) and a'20 (fabric tensor); dotted: the paper's "
            "limits.")
    _point_table(doc, found)
    keys = [(e, m) for e in ENGINES for m in MODES if _fit(found, e, m) is not None]
    fitted = {k: v for k, v in found.items() if k in keys}
    _claims_table(doc, fitted, keys)
    _contacts_list(doc, fitted)
    figures.update(_sensitivity(doc, found, out_dir))
    return figures


def _intro(doc, scene: str) -> None:
    doc.p("`probes.shear_mode` decides how a shear probe meets the frictionless walls: "
          "**tilt** rotates the walls with the affine deformation (the box becomes a "
          "parallelepiped; the tangent stiffness of the packing), **slide** maps the particles "
          "affinely and leaves the walls (only the normal part of an increment moves them), "
          "which relaxes back to the same equilibrium: its exact shear stiffness is zero "
          "(gma.shearmodes). Normal probes are the same in both. The slide record "
          f"`runs/{scene}-slide/<engine>/` is derived from the tilt record by re-probing the "
          "shear perturbations of each probe-point checkpoint (`make shear-modes SCENE="
          f"{scene} ENGINE=<engine>`).")


def _comparable(doc, found: dict, scene: str) -> bool:
    """Whether some engine has fit tables in both modes; says which records are missing."""
    have = sorted(f"{ENGINE_LABELS[e]} {m}" for (e, m), (r, _) in found.items() if r.has_fit)
    missing = [f"{ENGINE_LABELS[e]} {m}" for e in ENGINES for m in MODES
               if f"{ENGINE_LABELS[e]} {m}" not in have]
    if not have:
        doc.p("No fit table in either mode: nothing to compare (run `make fit` and `make "
              "shear-modes`).")
        return False
    if missing:
        doc.p(f"Missing (no record or fit table): {', '.join(missing)}.")
    if not any(_fit(found, e, "tilt") is not None and _fit(found, e, "slide") is not None
               for e in ENGINES):
        doc.p("No engine has fit tables in both modes: no comparison (run `make shear-modes "
              f"SCENE={scene} ENGINE=<engine>`).")
        return False
    return True


def _point_table(doc, found: dict) -> None:
    """Tilt against slide at every probe point of each engine with both fits."""
    rows = []
    for eng in ENGINES:
        t, s = _fit(found, eng, "tilt"), _fit(found, eng, "slide")
        if t is None or s is None:
            continue
        m = t.merge(s, on="step", suffixes=("_t", "_s"))
        for _, r in m.iterrows():
            rows.append([ENGINE_LABELS[eng], f"{r['eps33_t']:.3f}"]
                        + [f"{_g(r[c + '_t'])} / {_g(r[c + '_s'])}"
                           for c in ("C44", "C66", "a20", "a40", "a20p")]
                        + [f"{_g(r.get('micro_a20_t'))} / {_g(r.get('micro_a40_t'))} / "
                           f"{_g(r.get('micro_a20p_t'))}"]
                        + [f"{_g(100 * r[f'err_ti_{c}_t'], 2)} / {_g(100 * r[f'err_ti_{c}_s'], 2)}"
                           for c in ("C44", "C11", "C33")])
    if rows:
        doc.p("Tilt / slide at every probe point (Pa for C; fit errors in % of the measured "
              "TI component; contacts: gma.micro's a20 / a40 / a'20, the same in both modes):")
        doc.table(["engine", "eps33", "C44", "C66", "a20", "a40", "a'20", "contacts",
                   "err C44 %", "err C11 %", "err C33 %"], rows)


def _claims_table(doc, fitted: dict, keys: list) -> None:
    crows = claim_rows(fitted)
    doc.p("Which mode reproduces which claim of the paper (thresholds of `analysis/claims.py`):")
    doc.table(["claim (paper)", "test"] + [f"{ENGINE_LABELS[e]}, {m}" for e, m in keys],
              [[n, t] + [f"**{o[k].verdict}**: {o[k].value}" for k in keys]
               for n, t, o in crows])


def _contacts_list(doc, fitted: dict) -> None:
    """Per engine and fabric parameter: which mode's fit is closer to the contacts'."""
    agr = micro_agreement(fitted)
    if not agr:
        return
    lines = []
    for eng in ENGINES:
        by = {m: d for e, m, d, _ in agr if e == eng}
        if not by:
            continue
        parts = []
        for p in MICRO_PARAMS:
            vals = {m: by[m].get(p, math.nan) for m in by}
            ok = {m: v for m, v in vals.items() if math.isfinite(v)}
            best = min(ok, key=ok.get) if ok else "n/a"
            parts.append(f"{p}: " + ", ".join(f"{m} {_g(v)}" for m, v in vals.items())
                         + f" (closer: {best})")
        lines.append(f"{ENGINE_LABELS[eng]}: mean |fit - contacts| over the points, "
                     + "; ".join(parts))
    doc.p("Which fit agrees with what the contacts say (gma.micro):")
    doc.ul(lines)


def _sensitivity(doc, found: dict, out_dir: Path) -> dict:
    """The shear sensitivity of the tilt records that have one: figure and table."""
    sens = [(e, v[1]) for (e, m), v in found.items() if m == "tilt" and v[1] is not None
            and len(v[1])]
    if not sens:
        return {}
    figures = {"shear_sensitivity": fig_sensitivity(found, out_dir / FIG_SENS)}
    doc.p("Sensitivity (gma.sensitivity, `python -m gma sensitivity RUN_DIR`): the tilt "
          "record's measured C44, C55, C66 scaled by s, everything else kept, refitted.")
    doc.fig(figures["shear_sensitivity"], "Fitted a20, a40 and the largest TI fit error "
            "against the shear scale s, one line per probe point (colour: eps33).")
    srows = []
    for eng, s in sens:
        for fac, g in s.groupby("factor", sort=False):
            dense = g[g["eps33"] == g["eps33"].max()].iloc[0]
            srows.append([ENGINE_LABELS[eng], _g(fac), f"{_g(g['a20'].median())} "
                          f"[{_g(g['a20'].min())}, {_g(g['a20'].max())}]",
                          f"{_g(g['a40'].median())} [{_g(g['a40'].min())}, "
                          f"{_g(g['a40'].max())}]", _g(dense["a20"]), _g(dense["a40"]),
                          _g(100 * g["max_err"].max(), 2)])
    doc.table(["engine", "shear scale s", "a20 median [min, max]", "a40 median [min, max]",
               "a20 densest", "a40 densest", "max fit error %"], srows)
    return figures
