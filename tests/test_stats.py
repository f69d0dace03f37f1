"""gma.stats: intervals, ensemble aggregates, and the symmetry-defect noise of one record."""
import math

import numpy as np
import pandas as pd
import pytest

from gma import fitrun, stats
from gma.fit import ORTHO9, PARAM_NAMES, VOIGT_INDEX, model_stiffness, theta_from_params
from gma.model import TIParams

TRUE = TIParams(8e9, 1.1e9, -0.3, 1.2, 0.4)


def _components(C):
    return {k: float(C[VOIGT_INDEX[k]]) for k in ORTHO9}


def test_summarize_one_value_has_no_spread():
    s = stats.summarize([3.0])
    assert s["n"] == 1 and s["mean"] == 3.0
    assert all(math.isnan(s[k]) for k in ("sd", "sem", "mad", "ci_lo", "ci_hi"))


def test_bootstrap_interval_covers_the_mean_at_its_level():
    # coverage of the percentile bootstrap of the mean for n = 12 normal samples: close to
    # 95 % (it is known to undercover slightly at small n: ~93 %)
    rng = np.random.default_rng(7)
    hits = 0
    trials = 300
    for t in range(trials):
        x = rng.normal(5.0, 2.0, size=12)
        lo, hi = stats.bootstrap_ci(x, resamples=800, seed=t)
        hits += lo <= 5.0 <= hi
    # binomial sd at p = 0.93, 300 trials: 1.5 %; accept 0.88 .. 0.99
    assert 0.88 <= hits / trials <= 0.99


def test_mad_estimates_sd_and_ignores_one_outlier():
    rng = np.random.default_rng(3)
    x = list(rng.normal(0.0, 1.0, size=400)) + [1e6]
    s = stats.summarize(x)
    assert abs(s["mad"] - 1.0) < 0.15        # sampling error of the MAD at n = 400: ~0.05
    assert s["sd"] > 1e3                       # the sd does not


def test_symmetry_noise_recovers_a_known_orthotropic_perturbation():
    """Independent relative noise s on each of the nine components: the pooled TI-defect
    estimate r^2 is unbiased for s^2 (three pairs per draw, 2,000 draws)."""
    C0 = _components(model_stiffness(theta_from_params(TRUE)))
    rng = np.random.default_rng(11)
    for s in (0.01, 0.05):
        r2 = []
        for _ in range(2000):
            c = {k: v * (1.0 + s * rng.standard_normal()) for k, v in C0.items()}
            r2.append(stats.symmetry_noise(c) ** 2)
        # mean of 2,000 chi2(3)/3-distributed estimates: relative sd sqrt(2/3/2000) = 1.8 %
        assert abs(math.sqrt(np.mean(r2)) / s - 1.0) < 0.03


def test_symmetry_noise_of_an_exact_ti_tensor_is_zero():
    C0 = _components(model_stiffness(theta_from_params(TRUE)))
    assert stats.symmetry_noise(C0) == pytest.approx(0.0, abs=1e-12)


def test_single_hessian_record_gets_a_non_zero_sd():
    C = model_stiffness(theta_from_params(TRUE)).copy()
    C[1, 1] *= 1.02                     # a packing is never exactly TI
    C[4, 4] *= 0.97
    step = pd.Series({"step": 3, "eps33": 0.2, "rel_density": 0.7, "volume": 1e-6,
                      "energy": 1.0})
    row, _ = fitrun.fit_row(step, None, C_hessian=C)
    assert row["uncertainty_source"] == "symmetry_defect"
    assert "no_uncertainty" not in row["flags"]
    assert row["symmetry_noise"] > 0
    for p in PARAM_NAMES:
        assert row["sd_" + p] > 0, p


def test_synthetic_ensemble_recovers_parameter_mean_and_sd():
    """Members drawn around a known point: the aggregate of their fits recovers the mean and
    sd of the drawn parameters within the sampling error of 30 members."""
    rng = np.random.default_rng(5)
    theta0 = theta_from_params(TRUE)
    spread = np.array([0.03, 0.05, 0.05, 0.08, 0.03])     # in theta: log Kn, log Ks, a20, a40, a'20
    tables, drawn = {}, []
    for m in range(30):
        th = theta0 + spread * rng.standard_normal(5)
        drawn.append(th)
        row = {"eps33": 0.3, "flags": "", **_components(model_stiffness(th))}
        from gma.fit import fit
        res = fit(model_stiffness(th))
        row.update(res.params)
        tables[f"m{m}"] = pd.DataFrame([row])
    agg = stats.aggregate(tables).set_index("quantity")
    drawn = np.array(drawn)
    for i, p in enumerate(("a20", "a40", "a20p")):
        j = i + 2
        true_mean, true_sd = theta0[j], spread[j]
        n = agg.loc[p, "n"]
        assert n == 30
        assert abs(agg.loc[p, "mean"] - true_mean) < 3 * true_sd / math.sqrt(n), p
        # sd of a sample sd: sd / sqrt(2 (n - 1)) -> within 3 of those
        assert abs(agg.loc[p, "sd"] - true_sd) < 3 * true_sd / math.sqrt(2 * (n - 1)), p
        # the fits are exact: the aggregate is the drawn sample's own statistics
        assert agg.loc[p, "mean"] == pytest.approx(drawn[:, j].mean(), abs=1e-6)
        assert agg.loc[p, "ci_lo"] < agg.loc[p, "mean"] < agg.loc[p, "ci_hi"]
    kn = np.exp(drawn[:, 0])
    assert agg.loc["Kn", "mean"] == pytest.approx(kn.mean(), rel=1e-6)


def test_flagged_rows_are_left_out_and_counted():
    good = pd.DataFrame([{"eps33": 0.1, "flags": "", "C11": 1.0, "Kn": 2.0}])
    bad = pd.DataFrame([{"eps33": 0.1, "flags": "rearrangement", "C11": -5e3, "Kn": 9.0}])
    unj = pd.DataFrame([{"eps33": 0.1, "flags": "no_load_bearing", "C11": 0.0, "Kn": 0.0}])
    agg = stats.aggregate({"a": good, "b": bad, "c": unj}, quantities=("C11", "Kn"))
    c11 = agg[agg["quantity"] == "C11"].iloc[0]
    kn = agg[agg["quantity"] == "Kn"].iloc[0]
    assert c11["n"] == 2 and c11["n_excluded"] == 1 and c11["excluded"] == "b"
    assert c11["mean"] == pytest.approx(0.5)        # the unjammed zero is a real C
    assert kn["n"] == 1 and kn["n_excluded"] == 2 and kn["mean"] == 2.0
    # members may be named by number (analysis.figures.member_band): the names are listed
    agg = stats.aggregate({0: good, 1: bad}, quantities=("C11",))
    assert agg.iloc[0]["excluded"] == "1"


def test_fit_of_mean_matches_the_known_point():
    C0 = _components(model_stiffness(theta_from_params(TRUE)))
    rng = np.random.default_rng(2)
    tables = {f"m{i}": pd.DataFrame([{"eps33": 0.4, "flags": "",
                                      **{k: v * (1 + 0.01 * rng.standard_normal())
                                         for k, v in C0.items()}}]) for i in range(20)}
    est = stats.fit_of_mean(stats.aggregate(tables, quantities=ORTHO9)).iloc[0]
    assert est["n"] == 20
    # the mean of 20 members carries 1 % / sqrt(20) = 0.22 % noise per component
    assert est["Kn"] == pytest.approx(TRUE.Kn, rel=0.02)
    assert abs(est["a20p"] - TRUE.a20p) < 5 * est["sd_a20p"]
    assert est["sd_a20p"] > 0
