"""Assemble reports/<scene>/report.md and a self-contained report.html (figures embedded).

The report is a list of blocks (heading, paragraph, list, table, figure),
rendered twice: as Markdown (figures linked as the PNG files next to it) and
as HTML (the same PNGs embedded as base64, so the one file can be mailed).
Whatever is missing (an engine's record, a fit table, the study) is said in
the report, never raised.
"""
from __future__ import annotations

import base64
import html
import math
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from analysis import claims as claims_mod
from analysis.statistics import (QUANTITIES, engine_agreement, interval_text,
                                 MINIMISER_TAGS, member_count_caption, scene_statistics,
                                 variation_table)
from analysis import figures as figs
from analysis.data import (C_COMPONENTS, ENGINE_LABELS, ENGINES, PARAMS, SceneRuns, ensemble_band, load_scene,
                           path_energy_stress, probe_energy_stress, three_stages)

FIGURE_FILES = {
    "packing": "fig2_packing.png",
    "stress": "fig3_stress.png",
    "stiffness": "fig4_stiffness.png",
    "params": "fig5_params.png",
    "distributions": "fig6_distributions.png",
    "engines": "engines.png",
    "micro": "micro.png",
    "affine": "affine.png",
    "pareto": "study_pareto.png",
}


# --------------------------------------------------------------------------
# Blocks and their two renderings
# --------------------------------------------------------------------------
@dataclass
class Doc:
    blocks: list = field(default_factory=list)

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def ul(self, items):
        items = list(items)
        if items:
            self.blocks.append(("ul", items))

    def table(self, header, rows):
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def fig(self, path: Path, caption: str):
        self.blocks.append(("fig", Path(path), caption))


def _md_cell(x) -> str:
    return str(x).replace("|", "\\|").replace("\n", " ")


def to_markdown(doc: Doc) -> str:
    out = []
    for b in doc.blocks:
        if b[0] == "h":
            out.append("#" * b[1] + " " + b[2])
        elif b[0] == "p":
            out.append(b[1])
        elif b[0] == "ul":
            out.append("\n".join("- " + str(i) for i in b[1]))
        elif b[0] == "table":
            head, rows = b[1], b[2]
            lines = ["| " + " | ".join(_md_cell(c) for c in head) + " |",
                     "| " + " | ".join("---" for _ in head) + " |"]
            lines += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows]
            out.append("\n".join(lines))
        elif b[0] == "fig":
            out.append(f"![{b[1].stem}]({b[1].name})\n\n*{b[2]}*")
    return "\n\n".join(out) + "\n"


def _inline_html(text: str) -> str:
    t = html.escape(str(text), quote=False)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", t)
    t = re.sub(r"(?<![\w*])\*([^*\n]+)\*(?![\w*])", r"<em>\1</em>", t)
    return t


_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; max-width: 1200px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.88em; }
th, td { border: 1px solid #ccc; padding: 4px 8px; vertical-align: top; text-align: left; }
th { background: #f0f0f0; }
tr:nth-child(even) td { background: #fafafa; }
code { background: #f4f4f4; padding: 0 3px; border-radius: 3px; }
figure { margin: 1.5em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.9em; color: #444; }
.holds { color: #1a7f37; font-weight: 600; } .fails { color: #b42318; font-weight: 600; }
.untestable { color: #7a6000; font-weight: 600; }
"""


def _verdict_html(cell: str) -> str:
    t = _inline_html(cell)
    for word, cls in ((claims_mod.FAILS, "fails"), (claims_mod.UNTESTABLE, "untestable"),
                      (claims_mod.HOLDS, "holds")):
        t = t.replace(f"<strong>{word}</strong>", f'<span class="{cls}">{word}</span>')
    return t


def to_html(doc: Doc, title: str) -> str:
    out = [f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
           f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"]
    for b in doc.blocks:
        if b[0] == "h":
            out.append(f"<h{b[1]}>{_inline_html(b[2])}</h{b[1]}>")
        elif b[0] == "p":
            out.append(f"<p>{_inline_html(b[1])}</p>")
        elif b[0] == "ul":
            out.append("<ul>" + "".join(f"<li>{_inline_html(i)}</li>" for i in b[1]) + "</ul>")
        elif b[0] == "table":
            rows = ["<tr>" + "".join(f"<th>{_inline_html(c)}</th>" for c in b[1]) + "</tr>"]
            rows += ["<tr>" + "".join(f"<td>{_verdict_html(c)}</td>" for c in r) + "</tr>"
                     for r in b[2]]
            out.append("<table>" + "".join(rows) + "</table>")
        elif b[0] == "fig":
            data = base64.b64encode(b[1].read_bytes()).decode("ascii")
            out.append(f"<figure><img alt='{html.escape(b[1].name)}' "
                       f"src='data:image/png;base64,{data}'>"
                       f"<figcaption>{_inline_html(b[2])}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------
# Pieces of the report
# --------------------------------------------------------------------------
def _g(x, digits=4) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}g}"


def _count(x) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return f"{int(x):,}" if math.isfinite(x) and x.is_integer() else _g(x)


def _seconds(x) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(x):
        return "n/a"
    if x >= 3600:
        return f"{x / 3600:.2f} h"
    if x >= 60:
        return f"{x / 60:.1f} min"
    return f"{x:.3g} s"


def _rate(x) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "n/a" if not math.isfinite(x) else f"{x:,.3g} /s"


def _timing_formatter(key: str):
    """How a meta.json timing prints: rates per second, durations in s/min/h, counts."""
    k = key.lower()
    if "per_second" in k or k.endswith(("_per_s", "_rate")):
        return _rate
    if "second" in k or k.endswith(("_s", "time")):
        return _seconds
    return _count


def machine_info() -> dict:
    """nproc, memory, platform and library versions of the machine making the report."""
    mem = "unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = f"{int(line.split()[1]) / 1024 ** 2:.1f} GiB"
                break
    except OSError:
        pass
    import matplotlib
    return {"nproc": str(os.cpu_count()), "memory": mem, "platform": platform.platform(),
            "python": sys.version.split()[0], "numpy": np.__version__,
            "pandas": pd.__version__, "matplotlib": matplotlib.__version__}


def _flatten(d: dict, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _common_hash(meta: dict) -> str:
    """Scene.common_hash of a record's stored scene (the physics and path both engines
    share; each engine's own solver section may differ); the full hash if it cannot be read."""
    from gma import scene as scene_mod
    try:
        return scene_mod.from_dict(meta.get("scene") or {}).common_hash
    except scene_mod.SceneError:
        return meta.get("scene_hash", "")


def _scene_section(doc: Doc, sr: SceneRuns):
    doc.h(2, "What was run")
    runs = sr.engines
    metas = {e: r.meta for e, r in runs.items() if r.record is not None}
    scene = next((m.get("scene") for m in metas.values() if m.get("scene")), {})
    desc = scene.get("scene", {}).get("description", "") if scene else ""
    if desc:
        doc.p(f"Scene `{sr.scene}`: {desc}")
    hashes = {e: _common_hash(m) for e, m in metas.items()}
    if len(set(hashes.values())) > 1:
        doc.p("**Warning: the engines' records were made with different scenes** (the "
              "sections both engines share hash to "
              + ", ".join(f"{e}: `{h}`" for e, h in hashes.items())
              + "); the comparisons below compare different runs.")
    rows = []
    for e in ENGINES:
        r = runs[e]
        m = r.meta
        st = r.steps
        rows.append([
            r.label,
            "yes" if r.has_record else "**missing**",
            m.get("engine_version", "") or "n/a",
            f"`{m.get('scene_hash', '')}`" if m else "n/a",
            (f"{len(st)} (eps33 {st['eps33'].min():.3f} .. {st['eps33'].max():.3f})"
             if r.has_record else "0"),
            str(len(set(r.probes["step"]))) if r.has_record and len(r.probes) else "0",
            "yes" if (r.run_dir / "complete").exists() else "no",
            f"{len(r.fit)} rows" if r.has_fit else "**missing**",
            "yes" if r.tangent is not None else "no",
            ", ".join(m.get("effects", [])) or "n/a",
            ", ".join(m.get("engines_used", [])) or "n/a",
        ])
    doc.table(["engine", "record", "version", "scene hash", "steps", "probe points",
               "complete", "fit.csv", "tangent.csv", "effects", "engines used"], rows)
    problems = [f"**{r.label}**: {p}" for r in runs.values() for p in r.problems]
    if problems:
        doc.p("Missing or unreadable (the sections that need them say so):")
        doc.ul(problems)
    if scene:
        flat = _flatten({k: v for k, v in scene.items() if k != "scene"})
        keys = ["particles.count", "particles.radius", "particles.rel_density",
                "particles.aspect", "particles.seed", "material.young", "material.poisson",
                "loading.final_eps33", "loading.increment", "loading.probe_eps33", "probes.set",
                "probes.magnitude", "probes.scheme", "probes.shear_mode", "yade.tolerance",
                "yade.damping", "pma.tolerance", "pma.probes"]
        doc.p("The scene (normalised, from the record's meta.json; the hash identifies it):")
        doc.table(["key", "value"], [[f"`{k}`", _fmt_value(flat[k])] for k in keys if k in flat])
    if len(sr.members) > 1:
        doc.p(f"Ensemble: {len(sr.members)} runs of this scene (different seeds) were found; "
              f"the claims use the first, the figures of stress, stiffness and parameters show "
              f"the spread (min..max) over all of them as bands:")
        doc.ul(f"`{n}`" for n in sr.member_names)


def _fmt_value(v) -> str:
    if isinstance(v, list):
        return ", ".join(_g(x) for x in v)
    if isinstance(v, float):
        return _g(v)
    return str(v)


def _machine_section(doc: Doc, sr: SceneRuns, report_seconds: float):
    doc.h(2, "Machine and timings")
    info = machine_info()
    doc.p("This report was made on: " + ", ".join(f"{k} {v}" for k, v in info.items()) + ".")
    for r in sr.engines.values():
        mach = r.meta.get("machine")
        if mach:
            text = ", ".join(f"{k} {v}" for k, v in mach.items()) if isinstance(mach, dict) \
                else str(mach)
            doc.p(f"{r.label} ran on: {text}.")
    stages = []
    for r in sr.engines.values():
        for k in _flatten(r.meta.get("timings", {}) or {}):
            if k not in stages:
                stages.append(k)
    engines = [e for e in ENGINES if sr.engines[e].record is not None]
    rows = []
    for k in stages:
        # 'seconds_relax', 'compaction_s' are times; 'dem_steps', 'invocations' are counts
        fmt = _timing_formatter(k)
        rows.append([f"`{k}`"] + [fmt(_flatten(sr.engines[e].meta.get("timings", {}) or {})
                                       .get(k, math.nan)) for e in engines])
    if any("threads" in sr.engines[e].meta for e in engines):
        rows.append(["threads"] + [str(sr.engines[e].meta.get("threads", "n/a"))
                                   for e in engines])
    if engines:
        rows.append(["sum of steps.csv `seconds`"] + [
            _seconds(sr.engines[e].steps["seconds"].sum()) if sr.engines[e].has_record
            else "n/a" for e in engines])
        rows.append(["sum of probes.csv `seconds`"] + [
            _seconds(sr.engines[e].probes["seconds"].sum())
            if sr.engines[e].has_record and len(sr.engines[e].probes) else "n/a"
            for e in engines])
        doc.p("Time per stage (meta.json `timings`, and the sums of the per-step seconds):")
        doc.table(["stage"] + [sr.engines[e].label for e in engines], rows)
    else:
        doc.p("No run record, so no timings.")
    for e in engines:      # meta.json `resumes` (gma.record): every restart of the run
        res = sr.engines[e].meta.get("resumes") or []
        doc.p(f"{sr.engines[e].label}: " + (
            f"resumed {len(res)} time(s) (meta.json `resumes`): " + "; ".join(
                ("from the start" if r.get("after_step") is None else
                 f"after step {r.get('after_step')}") + f" at {r.get('time', '?')}" for r in res)
            if res else "ran without a resume."))
    doc.p(f"This report took {_seconds(report_seconds)} to build.")


def _claims_section(doc: Doc, sr: SceneRuns, st: dict):
    doc.h(2, "The paper's claims")
    counted = "; ".join(f"{sr.engines[e].label}: {member_count_caption(st[e])}" for e in ENGINES)
    doc.p("Each claim of the paper tested on each engine. The trend and asymptote claims are "
          "judged on the ensemble mean with its 95 % interval when there is an ensemble, else "
          "on the record with its own interval (probe error and TI defect); the others on the "
          f"primary run. Here: {counted}. Verdicts: **holds**, **does not hold**, **not "
          "testable here** (with why). The test column states the threshold; the thresholds "
          "are the named constants of `analysis/claims.py`.")
    result = claims_mod.evaluate(sr.engines, st)
    rows = []
    for i, item in enumerate(result, start=1):
        c = item["claim"]
        cells = [str(i), c.paper, c.test]
        whys = []
        for e in ENGINES:
            o = item["outcomes"][e]
            cells.append(f"**{o.verdict}**: {o.value}")
            whys.append(f"{sr.engines[e].label}: {o.why}")
        cells.append("; ".join(whys))
        cells.append(f"`{c.key}`")
        rows.append(cells)
    doc.table(["#", "claim (paper)", "test and threshold"]
              + [sr.engines[e].label for e in ENGINES] + ["why", "id"], rows)
    return result


def unjammed_points(fit) -> list[float]:
    """eps33 of the probe points of a fit table that carry no load (claims.UNJAMMED_FLAGS)."""
    if fit is None or not len(fit):
        return []
    return [float(e) for e in fit.loc[claims_mod.unjammed_mask(fit), "eps33"]]


def _jamming_section(doc: Doc, sr: SceneRuns, out_dir: Path | None = None) -> None:
    """The state of each step (gma.geometry.classify_state), the jamming point of each
    engine's run (gma.jamming, RUN_DIR/jamming.json), and the periodic validation against the
    jamming literature when `make jamming-periodic` has made it (reports/jamming/)."""
    import json
    from gma import geometry
    doc.h(2, "Jamming")
    doc.p(f"Every relaxed state is classified the same way in both engines "
          f"(gma.geometry.classify_state): **unjammed** when its elastic energy per particle is "
          f"below {geometry.UNJAMMED_ENERGY_PER_PARTICLE:g} n_H R^2.5 (C = 0 is recorded, "
          f"nothing is fitted, and every claim skips the point), **jammed** when above it and "
          f"relaxed to the tolerance, else **not converged**.")
    rows = []
    for e in ENGINES:
        er = sr.engines[e]
        if not er.has_record:
            continue
        steps = er.steps
        if "state" in steps:
            counts = steps["state"].astype(str).value_counts().to_dict()
            by_state = ", ".join(f"{counts.get(k, 0)} {k}" for k in
                                 (geometry.STATE_UNJAMMED, geometry.STATE_JAMMED,
                                  geometry.STATE_NOT_CONVERGED))
            first_jammed = steps.loc[steps["state"].astype(str) == geometry.STATE_JAMMED, "eps33"]
        else:
            by_state = "not recorded (a record older than the classification)"
            first_jammed = pd.Series(dtype=float)
        unj = unjammed_points(er.fit if er.has_fit else None)
        jam = er.run_dir / "jamming.json"
        if jam.is_file():
            j = json.loads(jam.read_text())
            point = (f"{j['eps33']:.4f} +/- {j['half_width']:.0e} (relative density "
                     f"{j['rel_density']:.4f}); Z = {j['coordination']:.3f} without "
                     f"{j['n_rattlers']} rattlers")
        else:
            point = f"not located (`make jamming SCENE={sr.scene} ENGINE={e}`)"
        rows.append([er.label, by_state,
                     _g(float(first_jammed.min()), 4) if len(first_jammed) else "none",
                     f"{len(unj)}" + (f" (eps33 {', '.join(_g(x, 3) for x in unj)})" if unj else ""),
                     point])
    if not rows:
        doc.p("No record yet.")
    else:
        doc.table(["engine", "steps by state", "first jammed step (eps33)",
                   "unjammed probe points (skipped by the claims)",
                   "jamming point (bisection to 1e-4 in eps33)"], rows)
    if out_dir is not None:
        _periodic_jamming(doc, Path(out_dir).parent / "jamming")


def _periodic_jamming(doc: Doc, folder: Path) -> None:
    """The periodic isotropic-compression validation (gma.jamming_periodic) against O'Hern,
    Silbert, Liu and Nagel (PRE 68, 011306, 2003), if it has been run."""
    from gma import jamming_periodic as jp
    from gma.jamming import HERTZ_EXPONENTS
    jam, exps = folder / "jamming.csv", folder / "exponents.csv"
    if not (jam.is_file() and exps.is_file()):
        doc.p("The periodic validation against the jamming literature has not been run here "
              "(`make jamming-periodic`; docs/jamming.md).")
        return
    summary = jp.jamming_summary(jp.read_csv(jam))
    ex = pd.read_csv(exps)
    ex = ex[ex["decade"] == "all"]
    quantities = list(dict.fromkeys(ex["quantity"]))
    shown = [q for q in ("pressure", "bulk_modulus", "shear_modulus", "excess_coordination",
                         "shear_to_bulk") if q in quantities]
    doc.p("Frictionless Hertz spheres compressed isotropically in a periodic cube "
          "(gma.jamming_periodic, `make jamming-periodic`): the jamming packing fraction and "
          "the coordination at jamming (rattlers removed), and the exponents of the power laws "
          "above jamming fitted over dphi = 1e-5..1e-1, 95 % Student t intervals over the "
          "seeds, against O'Hern et al. (2003): phi_J about 0.64, Z_J = 6, p ~ dphi^1.5, "
          "B ~ dphi^0.5, G ~ dphi^1, Z - 6 ~ dphi^0.5, G/B ~ dphi^0.5. Per decade, the onset "
          f"correction and what agrees: {folder / 'summary.md'} and docs/jamming.md.")
    rows = []
    for r in summary:
        n = int(r["N"])
        cells = [str(n), str(r["seeds"]),
                 f"{r['phi_J']:.4f} [{r['phi_J_lo']:.4f}, {r['phi_J_hi']:.4f}]",
                 f"{r['Z_J']:.3f} [{r['Z_J_lo']:.3f}, {r['Z_J_hi']:.3f}]"]
        for q in shown:
            e = ex[(ex["quantity"] == q) & (ex["N"] == n)]
            if len(e):
                e = e.iloc[0]
                mark = "yes" if str(e["agrees"]).lower() in ("true", "1") else "no"
                cells.append(f"{e['exponent']:.2f} [{e['lo']:.2f}, {e['hi']:.2f}] {mark}")
            else:
                cells.append("")
        rows.append(cells)
    doc.table(["N", "seeds", "phi_J", "Z_J"]
              + [f"{q} (expected {HERTZ_EXPONENTS[q]:g})" for q in shown], rows)


def _member_fits(st: dict) -> dict:
    """engine -> [member fit tables] of an ensemble (thin lines in the figures)."""
    return {e: [t for t in s.members.values()] for e, s in st.items() if s.kind == "ensemble"}


def _band_caption(st: dict) -> str:
    parts = []
    for e, s in st.items():
        if s.kind == "ensemble":
            parts.append(f"{ENGINE_LABELS[e]}: {s.n_members} members (thin lines), shaded band "
                         f"+/- one seed sd about the ensemble mean")
        elif s.kind == "single":
            parts.append(f"{ENGINE_LABELS[e]}: one record, shaded band +/- one sd propagated "
                         f"from its probe error and TI defect")
    return "; ".join(parts) + "." if parts else ""


def _answer_headline(doc: Doc, sr: SceneRuns, st: dict) -> None:
    """The fabric parameters at the densest point, with intervals, per engine."""
    rows = []
    for e in ENGINES:
        s = st[e]
        if s.kind == "none" or s.agg is None or not len(s.agg):
            continue
        last = float(s.agg.loc[s.agg["n"] > 0, "eps33"].max()) if (s.agg["n"] > 0).any() else None
        if last is None:
            continue
        cells = [sr.engines[e].label, member_count_caption(s), f"{last:.3f}"]
        for q, scale in (("Kn", 1e-9), ("Ks", 1e-9), ("a20", 1.0), ("a40", 1.0), ("a20p", 1.0)):
            cells.append(interval_text(s.at(last, q), scale))
        if s.estimand is not None and len(s.estimand):
            est = s.estimand[s.estimand["eps33"] == last]
            cells.append(", ".join(f"{q} {float(est[q].iloc[0]):.3g} +/- "
                                   f"{float(est['sd_' + q].iloc[0]):.2g}"
                                   for q in ("a20", "a40", "a20p")) if len(est) else "n/a")
        else:
            cells.append("n/a (one member)")
        rows.append(cells)
    if rows:
        doc.p("**At the densest probe point** (mean and 95 % interval: bootstrap over the "
              "members of an ensemble, or +/- 1.96 sd of one record; Kn, Ks in GPa). The last "
              "column fits the ensemble-mean C, the estimand of the average packing, with the "
              "standard error of the mean C as its data error.")
        doc.table(["engine", "members", "eps33", "Kn", "Ks", "a20", "a40", "a'20",
                   "fit of the mean C"], rows)


def _statistics_section(doc: Doc, sr: SceneRuns, st: dict, out_dir: Path, figures: dict):
    doc.h(2, "Statistics: what the numbers are worth")
    doc.p("One compaction path is one sample of the packing. Per engine: how many members, "
          "which probe points were left out or refitted on the exact tangent, the spread of "
          "every C component and parameter (mean, sd, median, MAD, bootstrap 95 % interval of "
          "the mean), and how well one record's own TI defect predicts the seed-to-seed sd.")
    for e in ENGINES:
        s = st[e]
        label = sr.engines[e].label
        if s.kind == "none":
            doc.p(f"{label}: no fit table.")
            continue
        doc.h(3, f"{label}: {member_count_caption(s)}")
        notes = list(s.skipped)
        if s.substituted:
            notes.append(f"{len(s.substituted)} probe point(s) whose probes rearranged or did not "
                         f"converge were fitted on the record's exact Hessian tangent instead: "
                         + ", ".join(f"{m} at eps33 = {x:.3f}" for m, x in s.substituted))
        excl = s.agg[s.agg["n_excluded"] > 0] if s.agg is not None and len(s.agg) else None
        if excl is not None and len(excl):
            pts = excl.groupby("eps33")["n_excluded"].max()
            notes.append("left out of the aggregate (flagged, no tangent to replace them): "
                         + ", ".join(f"{int(n)} member(s) at eps33 = {x:.3f}" for x, n in pts.items()))
        if notes:
            doc.ul(notes)
        agg = s.agg
        if agg is None or not len(agg):
            continue
        pts = sorted(agg.loc[agg["n"] > 0, "eps33"].unique())
        show = [pts[0], pts[len(pts) // 2], pts[-1]] if len(pts) >= 3 else pts
        rows = []
        for x in dict.fromkeys(show):
            for q in QUANTITIES:
                r = s.at(x, q)
                if not r or not r["n"]:
                    continue
                scale = 1e-6 if q.startswith(("C", "K")) else 1.0
                rows.append([f"{x:.3f}", q, str(int(r["n"])), _g(r["mean"] * scale),
                             _g(r["sd"] * scale, 2), _g(r["median"] * scale),
                             _g(r["mad"] * scale, 2),
                             f"[{_g(r['ci_lo'] * scale)}, {_g(r['ci_hi'] * scale)}]"])
        doc.p("C and Kn, Ks in MPa; first, middle and densest probe point (all points: "
              f"`{e}_ensemble.csv` next to this report).")
        doc.table(["eps33", "quantity", "n", "mean", "sd", "median", "MAD (as sd)",
                   "95 % interval of the mean"], rows)
        agg.to_csv(out_dir / f"{e}_ensemble.csv", index=False)
        if s.estimand is not None and len(s.estimand):
            s.estimand.to_csv(out_dir / f"{e}_fit_of_mean.csv", index=False)
        if s.defect is not None and len(s.defect):
            d = s.defect[np.isfinite(s.defect["ratio"])]
            by_q = d.groupby("quantity")["ratio"].median()
            doc.p("Single-record noise (TI defect) against the seed sd, median ratio over the "
                  "points (1 = a perfect predictor; below 1 it underestimates the seed spread): "
                  + ", ".join(f"{q} {by_q[q]:.2f}" for q in by_q.index) + ".")
    if st["yade"].kind != "none" and st["pma"].kind != "none":
        z = engine_agreement(st["yade"], st["pma"])
        if len(z) and np.isfinite(z["z"]).any():
            figures["agreement"] = figs.fig_agreement(z, out_dir / "fig_engine_agreement.png")
            doc.fig(figures["agreement"], "YADE minus pma per C component and probe point, in "
                    "units of the seed spread (z); dashed: +/- 2.")


def _variation_section(doc: Doc, sr: SceneRuns, scene: str, runs, out_dir: Path) -> None:
    """The sources of variation of `make variation` (gma.variation), measured separately."""
    roots = [runs] if isinstance(runs, (str, Path)) else list(runs)
    yade = sr.engines["yade"].fit if sr.engines["yade"].has_fit else None
    tab = variation_table(scene, roots[0], "pma", yade)
    doc.h(2, "Sources of variation")
    if not len(tab):
        doc.p(f"Not measured: `make variation SCENE={scene}` runs the members (other seeds, the "
              "same packing perturbed by 1e-9 R, another minimiser) that this section compares.")
        return
    tab.to_csv(out_dir / "variation.csv", index=False)
    e = float(tab["eps33"].iloc[0])
    tags = [t for t in MINIMISER_TAGS if tab.get(f"n_minimiser_{t}", pd.Series([0])).max() > 0]
    doc.p(f"At eps33 = {e:.3f} (the densest point every source reaches), pma: the sd over other "
          "packings (seed), over the same packing with its initial positions moved by 1e-9 R "
          "(path), the mean paired difference of another minimiser against gma.pma's L-BFGS ("
          + ", ".join(MINIMISER_TAGS[t] for t in tags) + "; +/- its standard error: a bias, not "
          "noise), and YADE minus pma on the same packing (engine). C, Kn, Ks in MPa.")
    rows = []
    for _, r in tab.iterrows():
        sc = _variation_unit(r["quantity"])
        rows.append([r["quantity"], _sd_cell(r, "seed"), _sd_cell(r, "path")]
                    + [f"{_g(r[f'minimiser_bias_{t}'] * sc, 3)} +/- "
                       f"{_g(r[f'minimiser_bias_sem_{t}'] * sc, 2)} ({int(r[f'n_minimiser_{t}'])})"
                       for t in tags]
                    + [_g(r["engine_diff"] * sc, 3), r["dominant"]])
    doc.table(["quantity", "seed sd (n)", "path sd (n)"]
              + [f"{MINIMISER_TAGS[t]} bias (pairs)" for t in tags]
              + ["engine: YADE - pma", "dominant"], rows)
    ytab = variation_table(scene, roots[0], "yade")
    if len(ytab):
        ytab.to_csv(out_dir / "variation_yade.csv", index=False)
        doc.p(f"YADE at eps33 = {float(ytab['eps33'].iloc[0]):.3f}: the sd over its seed members "
              "and over its path members (the same packing moved by 1e-9 R; `gma.variation "
              "--engine yade`), C, Kn, Ks in MPa; few members, so rough.")
        doc.table(["quantity", "seed sd (n)", "path sd (n)", "dominant"],
                  [[r["quantity"], _sd_cell(r, "seed"), _sd_cell(r, "path"), r["dominant"]]
                   for _, r in ytab.iterrows()])


def _variation_unit(quantity: str) -> float:
    """The factor to the variation tables' units: C, Kn, Ks in MPa, the fabric as it is."""
    return 1e-6 if quantity.startswith(("C", "K")) else 1.0


def _sd_cell(row, source: str) -> str:
    """'sd (n)' of a variation table row over ``source`` (seed or path members)."""
    sd = row.get(f"sd_{source}", math.nan) * _variation_unit(row["quantity"])
    return f"{_g(sd, 3)} ({int(row.get(f'n_{source}', 0))})"


def _determined_section(doc: Doc, sr: SceneRuns) -> None:
    """Per probe point: which parameter combinations C known to 1 % fixes to 10 %."""
    doc.h(2, "What C determines")
    doc.p("At each probe point, the Jacobian of the inverse map (C to the five parameters; "
          "gma.fit.determined_combinations, in theta = log Kn, log Ks, a20, a40, a'20): the "
          "combinations that the measured C, known to 1 % per component, fixes to 10 % (sd in "
          "brackets), and those it does not. A combination missing from both columns is not "
          "determined at all (rank deficient).")
    any_rows = False
    for e in ENGINES:
        f = sr.engines[e].fit
        if f is None or not len(f) or "n_determined" not in f:
            continue
        def text(v):
            return v if isinstance(v, str) and v.strip() else "none"
        rows = [[f"{float(r['eps33']):.3f}", str(int(r["n_determined"])),
                 text(r.get("determined")), text(r.get("undetermined"))]
                for _, r in f.sort_values("eps33").iterrows() if np.isfinite(r["n_determined"])]
        doc.p(f"{sr.engines[e].label}:")
        doc.table(["eps33", "fixed", "fixed to 10 % by 1 % data", "not fixed"], rows)
        any_rows = True
    if not any_rows:
        doc.p("No fit table with the identifiability columns (rerun `make fit`).")


def _stress_frames(sr: SceneRuns):
    paths, probes = {}, {}
    for e in ENGINES:
        r = sr.engines[e]
        if r.has_record:
            paths[e] = path_energy_stress(r.steps)
            probes[e] = probe_energy_stress(r.steps, r.probes)
    return paths, probes


def _bands(sr: SceneRuns):
    """Ensemble bands (None when there is one member): stress, stiffness and parameters."""
    if len(sr.members) < 2:
        return None, None, None
    stress, stiff, params = {}, {}, {}
    for e in ENGINES:
        steps = [m[e].steps for m in sr.members if m[e].has_record]
        stress[e] = ensemble_band(steps, "eps33", "sigma33")
        fits = [m[e].fit for m in sr.members if m[e].has_fit]
        stiff[e] = {c: ensemble_band(fits, "eps33", c) for c in C_COMPONENTS}
        params[e] = {p: ensemble_band(fits, "eps33", p) for p in PARAMS}
    return stress, stiff, params


def _packing_stages(sr: SceneRuns):
    """(engine, [(title, contacts)]) at the contact steps nearest eps33 = 0, 0.26 and the end."""
    for e in ("pma", "yade"):
        r = sr.engines[e]
        if not r.has_record:
            continue
        steps = r.record.contact_steps()
        if not steps:
            continue
        eps = r.steps.set_index("step")["eps33"]
        rho = r.steps.set_index("step")["rel_density"]
        known = [s for s in steps if s in eps.index]
        if not known:
            continue
        picks = []
        for target in (0.0, 0.26, float(eps.loc[known].max())):
            s = min(known, key=lambda s: abs(float(eps.loc[s]) - target))
            if s not in picks:
                picks.append(s)
        out = []
        for s in picks:
            try:
                c = r.record.contacts(s)
            except Exception as exc:  # RecordError: an unreadable contacts file
                r.notes.append(str(exc))
                continue
            out.append((f"eps33 = {float(eps.loc[s]):.3f}, "
                        f"rel. density {float(rho.loc[s]):.3f}", c))
        if out:
            return e, out
    return None, []


def _distribution_stages(sr: SceneRuns) -> dict:
    out = {}
    for e in ENGINES:
        r = sr.engines[e]
        if not r.has_fit or not all(p in r.fit for p in ("a20", "a40", "a20p")):
            continue
        f = r.fit.sort_values("eps33").reset_index(drop=True)
        f = f[np.isfinite(f[["a20", "a40", "a20p"]].to_numpy(float)).all(axis=1)]
        rows = []
        for i in three_stages(f):
            rho = f.at[i, "rel_density"] if "rel_density" in f else math.nan
            rows.append((f"eps33 = {f.at[i, 'eps33']:.3f}, rho = {_g(rho, 3)}",
                         float(f.at[i, "a20"]), float(f.at[i, "a40"]), float(f.at[i, "a20p"])))
        if rows:
            out[e] = rows
    return out


def _engine_table(doc: Doc, sr: SceneRuns):
    y, p = sr.engines["yade"], sr.engines["pma"]
    if not (y.has_record and p.has_record):
        missing = [r.label for r in (y, p) if not r.has_record]
        doc.p("The engine comparison needs both records; missing: " + ", ".join(missing) + ".")
        return
    m = pd.merge(y.steps, p.steps, on="step", suffixes=("_y", "_p"))
    if not len(m):
        doc.p("The two records share no step.")
        return
    rows = []
    for col, name in (("sigma33", "sigma_33 (walls)"), ("sigma11", "sigma_11 (walls)"),
                      ("energy", "elastic energy"), ("coordination", "coordination"),
                      ("n_contacts", "contacts"), ("n_rattlers", "rattlers")):
        if col + "_y" not in m:
            continue
        a, b = m[col + "_y"].to_numpy(float), m[col + "_p"].to_numpy(float)
        big = np.nanmax(np.abs(b)) if len(b) else 0.0
        ok = np.abs(b) > 1e-3 * big if big > 0 else np.zeros_like(b, bool)
        rel = np.abs(a - b)[ok] / np.abs(b)[ok]
        rows.append([name, f"{len(m)} steps", _g(100 * rel.max(), 3) + " %" if ok.any() else "n/a",
                     _g(100 * np.median(rel), 3) + " %" if ok.any() else "n/a",
                     _g(a[-1]), _g(b[-1])])
    if y.has_fit and p.has_fit:
        mf = pd.merge(y.fit, p.fit, on="step", suffixes=("_y", "_p"))
        for c in C_COMPONENTS + PARAMS:
            if c + "_y" not in mf or not len(mf):
                continue
            a, b = mf[c + "_y"].to_numpy(float), mf[c + "_p"].to_numpy(float)
            ok = np.isfinite(a) & np.isfinite(b) & (np.abs(b) > 0)
            rel = np.abs(a - b)[ok] / np.abs(b)[ok]
            rows.append([c, f"{len(mf)} probe points",
                         _g(100 * rel.max(), 3) + " %" if ok.any() else "n/a",
                         _g(100 * np.median(rel), 3) + " %" if ok.any() else "n/a",
                         _g(a[-1]), _g(b[-1])])
    doc.p("Relative difference |YADE - pma| / |pma| at common steps (entries below 1e-3 of "
          "the largest skipped), and the values at the last common step:")
    doc.table(["quantity", "compared at", "max", "median", "YADE (last)", "pma (last)"], rows)


def _affine_table(doc: Doc, sr: SceneRuns):
    sources = figs.affine_sources(sr.engines["pma"].tangent,
                                  {e: r.fit for e, r in sr.engines.items() if r.has_fit})
    if not sources:
        doc.p("No affine stiffness: neither `runs/<scene>/pma/tangent.csv` nor `micro_<C>_affine` "
              "columns in a fit table.")
        return
    rows = []
    for label, df in sources:
        df = df.sort_values("eps33").reset_index(drop=True)
        for i in three_stages(df):
            cells = [label, f"{df.at[i, 'eps33']:.3f}"]
            for c in ("C11", "C33", "C12", "C13", "C44", "C66"):
                a, r = df.get("affine_" + c), df.get("relaxed_" + c)
                if a is None or r is None or not a.at[i]:
                    cells.append("n/a")
                else:
                    cells.append(_g(r.at[i] / a.at[i], 3))
            rows.append(cells)
    doc.p("Relaxed over affine stiffness per component at the first, middle and densest point "
          "(1 = affine; the shortfall is the non-affine relaxation):")
    doc.table(["source", "eps33", "C11", "C33", "C12", "C13", "C44", "C66"], rows)


def _micro_table(doc: Doc, sr: SceneRuns):
    rows = []
    for e in ENGINES:
        r = sr.engines[e]
        if not r.has_fit:
            continue
        f = r.fit.sort_values("eps33").reset_index(drop=True)
        for i in three_stages(f):
            cells = [r.label, f"{f.at[i, 'eps33']:.3f}"]
            for p in PARAMS:
                fit_v = f.at[i, p] if p in f else math.nan
                mic = f.at[i, "micro_" + p] if "micro_" + p in f else math.nan
                cells.append(f"{_g(fit_v, 3)} / {_g(mic, 3)}")
            rows.append(cells)
    if rows:
        doc.p("Fitted / contact-measured (`micro_`) parameters at the first, middle and densest "
              "point (n/a: no `micro_` estimate in fit.csv; gma.micro estimates no Ks, the contacts being frictionless):")
        doc.table(["engine", "eps33"] + list(PARAMS), rows)


def _relative_seed_spread(st: dict | None, study: pd.DataFrame):
    """(median relative seed sd of C at the study's points, members, mean seconds per member)
    from the pma ensemble; None without one."""
    s = (st or {}).get("pma")
    if s is None or s.kind != "ensemble":
        return None
    pts = set()
    for v in study.get("eps33", pd.Series(dtype=str)).astype(str):
        for x in re.split(r"[;, ]+", v):
            try:
                pts.add(round(float(x), 6))
            except ValueError:
                pass
    agg = s.agg[s.agg["quantity"].isin(C_COMPONENTS) & (s.agg["n"] >= 2)]
    if pts:
        agg = agg[agg["eps33"].isin(pts)] if agg["eps33"].isin(pts).any() else agg
    rel = (agg["sd"] / agg["mean"].abs()).replace([np.inf, -np.inf], np.nan).dropna()
    if not len(rel):
        return None
    secs = []
    for name in s.members:
        meta = Path(name) / "pma" / "meta.json"
        if meta.is_file():
            import json
            secs.append(float(json.loads(meta.read_text()).get("timings", {})
                              .get("seconds_total", np.nan)))
    secs = [x for x in secs if np.isfinite(x)]
    return float(rel.median()), s.n_members, float(np.mean(secs)) if secs else math.nan


def _yade_settings(doc: Doc, out_dir: Path) -> None:
    """YADE's relaxation settings (make study STUDY=yade-settings): the summary table, if made."""
    path = out_dir / "yade_settings_summary.csv"
    if not path.exists():
        return
    s = pd.read_csv(path)

    def cell(r, q, fmt):
        med, lo, hi = (r.get(f"{q}_{k}") for k in ("median", "min", "max"))
        n = r.get(f"{q}_n")
        txt = f"{fmt(med)} [{fmt(lo)}-{fmt(hi)}]"
        return txt + (f" {int(n)}/{int(r['repeats'])}" if n < r["repeats"] else "")

    rows = [[r["state"], r["setting"], int(r["repeats"]),
             cell(r, "steps_0.001", lambda v: _g(v, 5)), cell(r, "stop_steps", lambda v: _g(v, 5)),
             cell(r, "stop_cpu_s", lambda v: _g(v, 3)), cell(r, "stop_err", lambda v: _g(v, 2))]
            for _, r in s.iterrows()]
    doc.p("YADE's relaxation settings (`make study STUDY=yade-settings`; states past jamming, "
          "repeats with the start perturbed by 1e-9 R): DEM steps to a relative energy error of "
          "1e-3 against the best minimum found from the state (the probe: of its C), and to the "
          "study's stop rule, with its CPU seconds and the error it ends at; median [min-max] "
          "over the repeats. All accuracies and the choice: `yade_settings.md`.")
    doc.table(["state", "setting", "repeats", "steps to 1e-3", "stop steps", "stop CPU s",
               "stop err"], rows)


def _study_section(doc: Doc, sr: SceneRuns, out_dir: Path, st: dict | None = None):
    doc.h(2, "What accuracy costs")
    _yade_settings(doc, out_dir)
    if sr.study is None:
        doc.p(f"Not yet: {sr.study_problem}.")
        return None
    s = sr.study
    doc.p("Each row: one setting of one knob, its cost in seconds and its error: `err_C` the "
          "largest relative error of the stiffness against the reference run, `err_params` the "
          "error of the fitted parameters. * marks the Pareto front of each engine (no other "
          "setting of that engine is both faster and more accurate in `err_C`).")
    front = set()
    for _, g in s.groupby(s["engine"].astype(str)):
        front |= set(figs.pareto_front(g, "seconds", "err_C").index)
    rows = [[str(r["engine"]), str(r["knob"]), _fmt_value(r["value"]), _seconds(r["seconds"]),
             _g(r["err_C"], 3), _g(r["err_params"], 3), "*" if i in front else ""]
            for i, r in s.sort_values(["engine", "knob", "seconds"]).iterrows()]
    spread = _relative_seed_spread(st, s)
    if spread is not None:
        rel, n, member_s = spread
        for row, (_, r) in zip(rows, s.sort_values(["engine", "knob", "seconds"]).iterrows()):
            row.insert(5, _g(float(r["err_C"]) / rel, 2) if rel > 0 else "n/a")
        doc.table(["engine", "knob", "value", "seconds", "err_C", "err_C / seed sd",
                   "err_params", "front"], rows)
        doc.p(f"The yardstick: the seed-to-seed sd of C at the study's probe points is "
              f"{100 * rel:.2g} % (median relative sd over the nine components, {n} members of "
              f"the pma ensemble). A setting whose err_C / seed sd is well below 1 buys accuracy "
              f"that the sample noise swamps; one more seed costs about "
              f"{_seconds(member_s)} (a member's whole run) and shrinks the standard error of "
              f"the ensemble mean from sd/sqrt({n}) to sd/sqrt({n + 1}).")
    else:
        doc.table(["engine", "knob", "value", "seconds", "err_C", "err_params", "front"], rows)
        doc.p("No ensemble, so no seed spread to set these errors against (`make ensemble`).")
    if "probe_points" in s.columns:
        doc.p(f"`gma.study` (mode {s['mode'].iloc[0] if 'mode' in s else '?'}): seconds = wall "
              "seconds of measuring C at one probe point (mean over the probe points "
              f"{', '.join(dict.fromkeys(s['probe_points'].astype(str)))} = eps33 "
              f"{', '.join(dict.fromkeys(s['eps33'].astype(str)))}); errors = the worst over "
              "them, against the exact Hessian tangent of the same configuration relaxed to "
              "1e-11 (and its fit); one knob changed at a time from the scene's settings.")
    if "recommended" in s.columns:
        rec = s[pd.to_numeric(s["recommended"], errors="coerce").fillna(0) == 1]
        if len(rec):
            doc.p("Recommended setting per engine: the cheapest measured setting meeting err_C <= "
                  f"{_g(rec['target_C'].iloc[0]) if 'target_C' in rec else '?'} and err_params <= "
                  f"{_g(rec['target_params'].iloc[0]) if 'target_params' in rec else '?'} "
                  "(knob `combined`: each knob's own choice, combined and measured):")
            doc.ul([f"{r['engine']}: `{r['setting']}`: err_C {_g(r['err_C'], 3)}, err_params "
                    f"{_g(r['err_params'], 3)}, {_seconds(r['seconds'])} per probe point"
                    for _, r in rec.iterrows()])
    path = figs.fig_pareto(s, out_dir / FIGURE_FILES["pareto"])
    doc.fig(path, "What accuracy costs: seconds against error, log-log; lines join the Pareto "
                  "front of each engine.")
    return path


def _size_section(body: Doc, out_dir: Path) -> None:
    """The size effect of an ensemble (reports/<scene>/size_effect.csv from `make ensemble`)."""
    path = out_dir / "size_effect.csv"
    if not path.exists():
        return
    from analysis import sizes
    body.h(2, "Packing size and seeds")
    e, header, rows = sizes.densest_common(pd.read_csv(path))
    if e is None:
        body.p("`make ensemble` found no member with a fit table.")
        return
    body.p(f"Mean +/- sd over seeds at eps33 = {e:g}, the densest probe point every size "
           "shares (C, Kn, Ks in MPa); members `runs/<scene>-seed<s>[-n<N>]/`, from `make "
           "ensemble`.")
    body.table(header, rows)
    png = out_dir / "size_effect.png"
    if png.exists():
        body.fig(png, "C_ij and the fitted parameters against the number of spheres "
                 "(mean +/- sd over seeds).")


def _flags_section(doc: Doc, sr: SceneRuns):
    items = []
    for r in sr.engines.values():
        if r.has_fit and "flags" in r.fit:
            counts: dict = {}
            for v in r.fit["flags"].astype(object).where(r.fit["flags"].notna(), "").astype(str):
                for flag in filter(None, (x.strip() for x in v.split(";"))):
                    counts[flag] = counts.get(flag, 0) + 1
            if counts:
                items.append(f"{r.label} fit flags: " + ", ".join(
                    f"`{k}` at {n} point(s)" for k, n in sorted(counts.items())))
        items += [f"{r.label}: {n}" for n in r.notes]
    if items:
        doc.h(2, "Notes")
        doc.ul(items)


def _opening(doc: Doc, scene: str, sr: SceneRuns) -> list:
    """Title, provenance and what is missing; returns the missing-record sentences."""
    doc.h(1, f"GMA cross-validation report: scene `{scene}`")
    doc.p(f"Made {time.strftime('%Y-%m-%d %H:%M:%S %z')} by `python -m analysis report {scene}` "
          f"from {', '.join(f'`{r}`' for r in sr.member_names)}. YADE DEM and the in-house "
          f"quasi-static engine (pma) against the Granular Micromechanics Approach "
          f"(Poorsolhjouy and Gonzalez).")
    missing = [f"{r.label}: {p}" for r in sr.engines.values() for p in r.problems]
    if not sr.available("record"):
        doc.p("**No run record of either engine was found**: run `make compact SCENE="
              f"{scene}` first. The sections below say what each one needs.")
    else:
        for r in sr.engines.values():
            if not r.has_record:
                doc.p(f"**The {r.label} run record is missing** ({r.run_dir}); this report "
                      f"shows the other engine only.")
    return missing


@dataclass
class _FigureContext:
    """What the figure sections share: the runs, their statistics and bands, the fit
    tables, where the PNGs go and the figures made so far (name -> path)."""

    sr: SceneRuns
    st: dict
    out_dir: Path
    figures: dict
    paths: dict
    probes: dict
    bands: tuple
    fits: dict

    def path(self, name: str) -> Path:
        return self.out_dir / FIGURE_FILES[name]


def _packing_figure(body: Doc, fc: _FigureContext) -> None:
    eng, stages = _packing_stages(fc.sr)
    body.h(3, "The packing (paper Fig. 2)")
    if not stages:
        body.p("No contact files (`contacts/step_NNNN.npz`) in either record.")
        return
    label = fc.sr.engines[eng].label
    fc.figures["packing"] = figs.fig_packing(stages, fc.path("packing"), f"The packing ({label})")
    body.fig(fc.figures["packing"], f"The packing ({label}) at the recorded "
             f"contact steps nearest the paper's stages (eps33 = 0, 0.26 and the end): 3-D "
             f"view and a slice through the box centre, coloured by contacts per particle.")


def _stress_figure(body: Doc, fc: _FigureContext) -> None:
    body.h(3, "Axial stress: walls and energy (paper Fig. 3)")
    if not fc.paths:
        body.p("No run record: no stress figure.")
        return
    fc.figures["stress"] = figs.fig_stress(fc.paths, fc.probes, fc.path("stress"), fc.bands[0])
    body.fig(fc.figures["stress"], "sigma_33 from the wall forces (solid), from the '33' probe "
             "energies (symbols: central (E+ - E-) / (V_t 2h), or one-sided (E+ - E_t) / "
             "(V_t h)), and from the energy along the path, dE/deps33 / V0 (dotted; "
             "nominal eps33, so the work conjugate is the energy over the initial volume).")


def _fit_figures(body: Doc, answer: Doc, fc: _FigureContext) -> None:
    """Fig. 4 (stiffness) and Fig. 6 (distributions) in the evidence, Fig. 5 (the
    parameters) in the answer."""
    body.h(3, "Stiffness and the GMA fit (paper Fig. 4)")
    if not fc.fits:
        body.p("No fit table (`runs/<scene>/<engine>/fit.csv`, `make fit`): no stiffness, "
               "parameter or distribution figures.")
        return
    _, b_stiff, b_params = fc.bands
    fc.figures["stiffness"] = figs.fig_stiffness(fc.fits, fc.path("stiffness"), b_stiff,
                                                 members=_member_fits(fc.st))
    body.fig(fc.figures["stiffness"], "The nine stiffness components from the probes (lines; "
             "solid YADE, dashed pma) and from the fitted GMA parameters (symbols). "
             + _band_caption(fc.st))
    fc.figures["params"] = figs.fig_params(fc.fits, fc.path("params"), b_params,
                                           members=_member_fits(fc.st))
    answer.h(3, "The GMA parameters (paper Fig. 5)")
    answer.fig(fc.figures["params"], "The five fitted GMA parameters against eps33 (top) and "
               "relative density (bottom). " + _band_caption(fc.st))
    stages_d = _distribution_stages(fc.sr)
    body.h(3, "The directional distributions (paper Fig. 6)")
    if stages_d:
        fc.figures["distributions"] = figs.fig_distributions(stages_d, fc.path("distributions"))
        body.fig(fc.figures["distributions"], "xi' (left) and xi (right) in a meridian plane "
                 "(angle from the compaction axis, up) at the first, middle and densest "
                 "probe point; dotted: the isotropic 1/(4 pi).")
    else:
        body.p("The fit tables lack a20, a40 or a20p.")


def _engines_figure(body: Doc, fc: _FigureContext) -> None:
    body.h(3, "YADE against the in-house engine")
    if fc.paths:
        sr = fc.sr
        steps = {e: sr.engines[e].steps for e in ENGINES if sr.engines[e].has_record}
        fc.figures["engines"] = figs.fig_engines(steps, {e: fc.fits.get(e) for e in ENGINES},
                                                 fc.path("engines"))
        body.fig(fc.figures["engines"], "Both engines: wall stress, coordination, four "
                 "stiffness components, and the relative difference of all nine at common "
                 "probe points.")
    _engine_table(body, fc.sr)


def _micro_figure(body: Doc, fc: _FigureContext) -> None:
    body.h(3, "Fitted against contact-measured parameters")
    if not fc.fits:
        body.p("No fit table: no comparison.")
        return
    fc.figures["micro"] = figs.fig_micro(fc.fits, fc.path("micro"))
    body.fig(fc.figures["micro"], "Fitted parameters (lines, band: sd) against the estimates "
             "from the contact lists (`micro_` columns of fit.csv; bars: standard error).")
    _micro_table(body, fc.sr)


def _affine_figure(body: Doc, fc: _FigureContext) -> None:
    body.h(3, "Affine against relaxed stiffness")
    tangent = fc.sr.engines["pma"].tangent
    if figs.affine_sources(tangent, fc.fits):
        fc.figures["affine"] = figs.fig_affine(tangent, fc.fits, fc.path("affine"))
        body.fig(fc.figures["affine"], "Affine stiffness (dashed: pma tangent.csv `affine_`, "
                 "or the contact sum `micro_<C>_affine`) against the relaxed one (solid: the "
                 "exact Hessian tangent `hess_`, or the probe stiffness).")
    _affine_table(body, fc.sr)


def _evidence(body: Doc, answer: Doc, scene: str, runs, fc: _FigureContext) -> None:
    """The figures and the sections after them, in report order."""
    sr, st, out_dir, figures = fc.sr, fc.st, fc.out_dir, fc.figures
    body.h(2, "Figures")
    _packing_figure(body, fc)
    _stress_figure(body, fc)
    _fit_figures(body, answer, fc)
    _engines_figure(body, fc)
    _micro_figure(body, fc)
    _affine_figure(body, fc)

    from analysis import shear_modes     # issue 8: tilt against slide shear probes
    figures.update(shear_modes.section(body, scene, runs, out_dir))

    _statistics_section(body, sr, st, out_dir, figures)
    _jamming_section(body, sr, out_dir)
    _variation_section(body, sr, scene, runs, out_dir)
    _determined_section(body, sr)
    _size_section(body, out_dir)

    pareto = _study_section(body, sr, out_dir, st)
    if pareto is not None:
        figures["pareto"] = pareto
    _flags_section(body, sr)


# --------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------
def build_report(scene: str, runs=("runs",), out="reports") -> dict:
    """Write <out>/<scene>/report.md, report.html and the PNG figures.

    Returns {'md': path, 'html': path, 'figures': {name: path}, 'claims': [...],
    'missing': [sentences]}.
    """
    t0 = time.perf_counter()
    out_dir = Path(out) / scene
    out_dir.mkdir(parents=True, exist_ok=True)
    sr = load_scene(scene, runs, out)
    doc = Doc()
    missing = _opening(doc, scene, sr)
    head = Doc()
    _scene_section(head, sr)
    body = Doc()
    st = scene_statistics(sr, ENGINES)
    answer = Doc()
    claim_result = _claims_section(answer, sr, st)
    _answer_headline(answer, sr, st)

    paths, probes = _stress_frames(sr)
    fc = _FigureContext(sr=sr, st=st, out_dir=out_dir, figures={}, paths=paths, probes=probes,
                        bands=_bands(sr),
                        fits={e: r.fit for e, r in sr.engines.items() if r.has_fit})
    _evidence(body, answer, scene, runs, fc)

    seconds = time.perf_counter() - t0
    # the answer first (claims, headline numbers, Fig. 5), then the evidence, then bookkeeping
    doc.blocks += answer.blocks
    doc.blocks += body.blocks
    doc.h(2, "Bookkeeping")
    doc.blocks += head.blocks
    _machine_section(doc, sr, seconds)
    md_path = out_dir / "report.md"
    html_path = out_dir / "report.html"
    md_path.write_text(to_markdown(doc))
    html_path.write_text(to_html(doc, f"GMA report: {scene}"))
    return {"md": md_path, "html": html_path, "figures": fc.figures, "claims": claim_result,
            "missing": missing}
