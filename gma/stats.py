"""Statistics of the study: intervals, ensemble aggregates, and the noise of a single record.

A frictionless packing is chaotic at rearrangements, so one compaction path is one
sample of the packing the GMA describes.  Three tools turn samples into numbers with
honest intervals:

* :func:`summarize`: n, mean, sd, standard error, median, MAD (scaled to an sd) and a
  percentile-bootstrap interval of the mean (CI_LEVEL) of a set of members' values;
* :func:`aggregate`: per probe point (eps33) and quantity, the summary over the members
  of an ensemble (their fit tables), with the rows that a flag disqualifies left out and
  counted, never averaged in silently;
* :func:`symmetry_noise`: the sample noise of one record estimated from its own
  transverse-isotropy defect.  A TI packing has C11 = C22, C44 = C55, C13 = C23; one
  finite packing measures each pair as two noisy estimates of one value, so with a
  relative noise r on every orthotropic component, E[(a - b)^2 / (2 m^2)] = r^2
  (m = (a + b) / 2).  Pooled over the three pairs it is a three-degree-of-freedom
  estimate of r^2; :func:`symmetry_sd` turns it into an sd per component (r |C_k|),
  which gma.fitrun propagates through the fit.  How well it predicts the seed-to-seed
  sd is measured on an ensemble (:func:`defect_prediction`), not assumed.

Pure functions on numbers and pandas tables; no file I/O.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from gma.conventions import ORTHO9
from gma.fit import PARAM_NAMES

#: Coverage of every interval the project reports.
CI_LEVEL = 0.95
#: Bootstrap resamples; the interval's Monte Carlo error is then below 1 % of its width.
BOOTSTRAP_RESAMPLES = 4000
#: Fixed so that a report built twice from the same records is the same.
BOOTSTRAP_SEED = 20240613
#: MAD of a normal sample times this estimates its sd.
MAD_TO_SD = 1.482602218505602
#: The pairs that transverse isotropy about axis 3 makes equal.
TI_PAIRS = (("C11", "C22"), ("C44", "C55"), ("C13", "C23"))

#: Flags of a fit.csv row whose C (and so parameters) must not enter an aggregate: a probe
#: relaxation that rearranged or did not converge, probes that no scheme accepts, input that
#: was not finite, a measured C that no positive model can match.
EXCLUDE_C_FLAGS = ("rearrangement", "probe:not_converged", "probe_error", "rank_deficient",
                   "invalid_input", "no_positive_fit", "not_converged")
#: Flags whose parameters are undefined although C is real (an unjammed point: C = 0).
EXCLUDE_PARAM_FLAGS = ("no_load_bearing", "unjammed")

SUMMARY_COLUMNS = ("n", "mean", "sd", "sem", "median", "mad", "ci_lo", "ci_hi")


def bootstrap_ci(values, level: float = CI_LEVEL, resamples: int = BOOTSTRAP_RESAMPLES,
                 seed: int = BOOTSTRAP_SEED, stat=np.mean) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) of ``stat`` over the finite values; NaN if n < 2."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(resamples, x.size))
    boot = stat(x[idx], axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(boot, [a, 1.0 - a])
    return float(lo), float(hi)


def t_interval(values, confidence: float = 0.95) -> tuple[float, float, float, float, int]:
    """(mean, lo, hi, sd, n) of the finite values: Student's t interval of the mean (lo = hi =
    sd = nan for one value, everything nan for none)."""
    from scipy import stats as sp_stats

    v = np.asarray([a for a in values if math.isfinite(a)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan, math.nan, math.nan, 0
    m = float(v.mean())
    if len(v) < 2:
        return m, math.nan, math.nan, math.nan, 1
    sd = float(v.std(ddof=1))
    half = float(sp_stats.t.ppf(0.5 + confidence / 2, len(v) - 1) * sd / math.sqrt(len(v)))
    return m, m - half, m + half, sd, len(v)


def summarize(values) -> dict:
    """n, mean, sd (ddof 1), sem, median, mad (x MAD_TO_SD), ci_lo, ci_hi of the finite values.

    With one value the sd, sem, mad and interval are NaN: one member says nothing about the
    spread (a single record's own estimate is :func:`symmetry_sd`).
    """
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return {k: (0 if k == "n" else math.nan) for k in SUMMARY_COLUMNS}
    mean = float(x.mean())
    median = float(np.median(x))
    if n == 1:
        return {"n": 1, "mean": mean, "sd": math.nan, "sem": math.nan, "median": median,
                "mad": math.nan, "ci_lo": math.nan, "ci_hi": math.nan}
    sd = float(x.std(ddof=1))
    lo, hi = bootstrap_ci(x)
    return {"n": n, "mean": mean, "sd": sd, "sem": sd / math.sqrt(n), "median": median,
            "mad": float(MAD_TO_SD * np.median(np.abs(x - median))), "ci_lo": lo, "ci_hi": hi}


# --------------------------------------------------------------------------
# the noise of one record from its transverse-isotropy defect
# --------------------------------------------------------------------------
def symmetry_noise(components: dict) -> float:
    """Pooled relative noise r of one measured C (module docstring); NaN if no pair is usable.

    components: ORTHO9 -> Pa.  A pair with mean <= 0 (an unloaded or broken point) is skipped.
    """
    terms = []
    for a, b in TI_PAIRS:
        va, vb = float(components[a]), float(components[b])
        m = 0.5 * (va + vb)
        if not (math.isfinite(va) and math.isfinite(vb)) or m <= 0:
            continue
        terms.append((va - vb) ** 2 / (2.0 * m * m))
    if not terms:
        return math.nan
    return math.sqrt(float(np.mean(terms)))


def symmetry_sd(components: dict) -> dict:
    """ORTHO9 -> sd (Pa) = symmetry_noise x |C_k|; all 0 when the noise is undefined."""
    r = symmetry_noise(components)
    if not math.isfinite(r):
        r = 0.0
    return {k: r * abs(float(components[k])) for k in ORTHO9}


# --------------------------------------------------------------------------
# ensembles
# --------------------------------------------------------------------------
def _flag_set(v) -> set:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return set()
    return {x.strip() for x in str(v).split(";") if x.strip()}


def usable(flags, quantity: str) -> bool:
    """Whether a fit.csv row with these flags may enter the aggregate of ``quantity``."""
    fs = _flag_set(flags)
    if fs & set(EXCLUDE_C_FLAGS):
        return False
    if quantity in PARAM_NAMES and fs & set(EXCLUDE_PARAM_FLAGS):
        return False
    return True


def point_key(eps33: float) -> float:
    """Probe points of different members are the same point when eps33 agrees to 1e-6."""
    return round(float(eps33), 6)


def aggregate(tables: dict, quantities=ORTHO9 + PARAM_NAMES) -> pd.DataFrame:
    """Per probe point and quantity: the summary over members, flagged rows left out.

    tables: member name -> fit table (columns eps33, flags, the quantities; an optional
    ``source`` column says where a row's C came from, e.g. 'tangent' where the probes of that
    point rearranged and the record's exact tangent replaced them).  Returns the long table
    eps33, quantity, SUMMARY_COLUMNS, n_members (members with that point), n_excluded,
    n_tangent, excluded (';'-joined member names).
    """
    rows = []
    keyed = {}
    for name, t in tables.items():
        if t is None or not len(t):
            continue
        for _, r in t.iterrows():
            keyed.setdefault(point_key(r["eps33"]), []).append((name, r))
    for e in sorted(keyed):
        entries = keyed[e]
        for q in quantities:
            vals, excluded, n_tan = [], [], 0
            for name, r in entries:
                if q not in r.index:
                    continue
                if not usable(r.get("flags", ""), q):
                    excluded.append(name)
                    continue
                vals.append(float(r[q]))
                n_tan += int(str(r.get("source", "")) == "tangent")
            rows.append({"eps33": e, "quantity": q, **summarize(vals),
                         "n_members": len(entries), "n_excluded": len(excluded),
                         "n_tangent": n_tan, "excluded": ";".join(map(str, excluded))})
    cols = ["eps33", "quantity", *SUMMARY_COLUMNS, "n_members", "n_excluded", "n_tangent",
            "excluded"]
    return pd.DataFrame(rows, columns=cols)


def wide(agg: pd.DataFrame, stat: str = "mean") -> pd.DataFrame:
    """One row per eps33, one column per quantity, of one summary column of :func:`aggregate`."""
    if not len(agg):
        return pd.DataFrame()
    return agg.pivot(index="eps33", columns="quantity", values=stat).reset_index()


def fit_of_mean(agg: pd.DataFrame) -> pd.DataFrame:
    """The fit of the ensemble-mean C at each point (the estimand), with the standard error of
    the mean C as its measurement error: eps33, n, Kn .. a20p, sd_Kn .. sd_a20p, flags."""
    from gma.fit import fit

    rows = []
    for e, g in agg[agg["quantity"].isin(ORTHO9)].groupby("eps33"):
        g = g.set_index("quantity")
        if any(k not in g.index for k in ORTHO9) or not np.isfinite(g.loc[list(ORTHO9), "mean"]).all():
            continue
        mean = {k: float(g.loc[k, "mean"]) for k in ORTHO9}
        sem = {k: float(g.loc[k, "sem"]) for k in ORTHO9}
        n = int(g["n"].min())
        res = fit(mean, sd=sem if n > 1 and all(np.isfinite(list(sem.values()))) else None)
        row = {"eps33": e, "n": n, **res.params,
               **{f"sd_{p}": res.sd[p] for p in PARAM_NAMES},
               "flags": ";".join(res.flags)}
        rows.append(row)
    return pd.DataFrame(rows)


def defect_prediction(tables: dict, agg: pd.DataFrame) -> pd.DataFrame:
    """How well the symmetry-defect sd of single members predicts the seed-to-seed sd.

    Per point and ORTHO9 component: the seed sd over members (from ``agg``), the root mean
    square over members of their symmetry_sd, and their ratio (1: a perfect predictor).
    """
    rows = []
    keyed = {}
    for name, t in tables.items():
        for _, r in (t.iterrows() if t is not None else ()):
            if usable(r.get("flags", ""), "C11"):
                keyed.setdefault(point_key(r["eps33"]), []).append(r)
    for e, entries in sorted(keyed.items()):
        if len(entries) < 2:
            continue
        pred = [symmetry_sd({k: float(r[k]) for k in ORTHO9}) for r in entries]
        for k in ORTHO9:
            sel = agg[(agg["eps33"] == e) & (agg["quantity"] == k)]
            if not len(sel):
                continue
            seed_sd = float(sel["sd"].iloc[0])
            p = math.sqrt(float(np.mean([d[k] ** 2 for d in pred])))
            rows.append({"eps33": e, "quantity": k, "seed_sd": seed_sd, "defect_sd": p,
                         "ratio": p / seed_sd if seed_sd > 0 else math.nan})
    return pd.DataFrame(rows, columns=["eps33", "quantity", "seed_sd", "defect_sd", "ratio"])
