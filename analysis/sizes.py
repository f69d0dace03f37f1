"""The size effect of an ensemble: C_ij and the fitted GMA parameters against the sphere count.

Members (gma.ensemble): ``<runs>/<scene>-seed<k>/<engine>/fit.csv`` (the scene's own
count, read from the record's meta.json) and ``<runs>/<scene>-seed<k>-n<N>/<engine>/fit.csv``.
For every size N and every probe point (eps33) the mean and the sample sd over the
seeds of the measured C_ij and of the fitted parameters are tabulated
(``size_effect.csv``: N, eps33, quantity, mean, sd, seeds); ``size_effect.md`` shows
them at the densest probe point common to all sizes, and ``size_effect.png`` plots
them against N there (error bars: +/- sd over seeds).  Flagged placeholder values are
NaN (analysis.data.mask_flagged) and left out of the means.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.data import C_COMPONENTS, PARAMS, mask_flagged

QUANTITIES = C_COMPONENTS + PARAMS
SHOWN = ("C11", "C33", "C13", "C44", "C66", "Kn", "Ks", "a20", "a40", "a20p")


def find_members(scene: str, runs="runs", engine="pma") -> list[dict]:
    pat = re.compile(re.escape(scene) + r"-seed(\d+)(?:-n(\d+))?$")
    out = []
    root = Path(runs)
    for d in sorted(root.iterdir()) if root.is_dir() else []:
        m = pat.match(d.name)
        fit = d / engine / "fit.csv"
        if not m or not fit.exists():
            continue
        n = m.group(2)
        if n is None:
            meta = json.loads((d / engine / "meta.json").read_text())
            n = meta["scene"]["particles"]["count"]
        out.append({"dir": d, "seed": int(m.group(1)), "count": int(n), "fit": fit})
    return out


def size_table(scene: str, runs="runs", engine="pma") -> pd.DataFrame:
    frames = []
    for mem in find_members(scene, runs, engine):
        f = mask_flagged(pd.read_csv(mem["fit"]))
        f = f.assign(count=mem["count"], seed=mem["seed"], eps33=f["eps33"].round(6))
        frames.append(f)
    cols = ["count", "eps33", "quantity", "mean", "sd", "seeds"]
    if not frames:
        return pd.DataFrame(columns=cols)
    all_ = pd.concat(frames, ignore_index=True)
    rows = []
    for (n, e), g in all_.groupby(["count", "eps33"]):
        for q in QUANTITIES:
            if q not in g:
                continue
            v = pd.to_numeric(g[q], errors="coerce").dropna()
            rows.append({"count": int(n), "eps33": float(e), "quantity": q,
                         "mean": float(v.mean()) if len(v) else np.nan,
                         "sd": float(v.std(ddof=1)) if len(v) > 1 else np.nan,
                         "seeds": int(len(v))})
    return pd.DataFrame(rows, columns=cols)


def densest_common(tab: pd.DataFrame) -> tuple[float | None, list, list]:
    """(eps33, header, rows) of the size table at the densest probe point every size shares."""
    sizes = sorted(tab["count"].unique()) if len(tab) else []
    if not sizes:
        return None, [], []
    common = set.intersection(*[set(tab.loc[tab["count"] == n, "eps33"]) for n in sizes])
    e = max(common) if common else float(tab["eps33"].max())
    at = tab[tab["eps33"] == e]
    rows = []
    for n in sizes:
        a = at[at["count"] == n].set_index("quantity")
        cells = []
        for q in SHOWN:
            if q not in a.index:
                cells.append("")
                continue
            scale = 1e-6 if q.startswith(("C", "K")) else 1.0
            m, sd = a.loc[q, "mean"] * scale, a.loc[q, "sd"] * scale
            cells.append(f"{m:.4g}" + (f" +/- {sd:.2g}" if sd == sd else ""))
        seeds = int(a["seeds"].max()) if len(a) else 0
        rows.append([str(n), str(seeds)] + cells)
    return e, ["N", "seeds"] + list(SHOWN), rows


def write_size_effect(scene: str, runs="runs", reports="reports", engine="pma") -> dict:
    tab = size_table(scene, runs, engine)
    out = Path(reports) / scene
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path, png_path = (out / "size_effect.csv", out / "size_effect.md",
                                   out / "size_effect.png")
    tab.to_csv(csv_path, index=False)
    lines = [f"# Size effect: {scene} ({engine})", ""]
    e, header, rows = densest_common(tab)
    if e is None:
        lines.append("No ensemble members with a fit table were found.")
    else:
        lines += [f"Mean +/- sd over seeds at eps33 = {e:g} (the densest probe point all sizes "
                  f"share); C in MPa, Kn and Ks in MPa.", "",
                  "| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        sizes = sorted(tab["count"].unique())
        _figure(tab[tab["eps33"] == e], sizes, e, png_path, scene)
        lines += ["", f"![size effect]({png_path.name})"]
    md_path.write_text("\n".join(lines) + "\n")
    return {"csv": csv_path, "md": md_path, "png": png_path if png_path.exists() else None}


def _figure(at: pd.DataFrame, sizes, eps33, path: Path, scene: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, group, scale, unit in ((axes[0], ("C11", "C33", "C13", "C44", "C66"), 1e-6, "MPa"),
                                   (axes[1], ("Kn", "Ks"), 1e-6, "MPa")):
        for q in group:
            d = at[at["quantity"] == q].set_index("count").reindex(sizes)
            ax.errorbar(sizes, d["mean"] * scale, yerr=(d["sd"] * scale).fillna(0), marker="o",
                        capsize=3, label=q)
        ax.set_xscale("log")
        ax.set_xlabel("spheres N")
        ax.set_ylabel(unit)
        ax.legend(fontsize=8)
    axes[0].set_title(f"{scene}: C_ij at eps33 = {eps33:g}")
    axes[1].set_title("fitted l^2 rho_c k_n, k_s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
