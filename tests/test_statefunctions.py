"""gma.statefunctions: the collapse test and the out-of-sample prediction on synthetic paths
whose truth is known."""
from __future__ import annotations

import numpy as np
import pytest

from gma import statefunctions as sf
from gma.conventions import ORTHO9


def _true_params(p, d):
    """The synthetic truth: Kn, Ks power laws of the pressure, fabric linear in d."""
    return {"Kn": 2e9 * (p / 1e6) ** (1 / 3), "Ks": 4e8 * (p / 1e6) ** 0.45,
            "a20": 0.1 + 2.0 * d, "a40": 0.05 + 1.0 * d, "a20p": 3.0 * d}


def _path(name, p, d, Z, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    params = _true_params(p, d)
    for k in params:
        scale = params[k] if k in sf.STIFFNESS_PARAMS else 1.0
        params[k] = params[k] + noise * scale * rng.standard_normal(len(p))
    C = np.array([sf.model_components(_true_params(p, d), i) for i in range(len(p))])
    f = 1e-3 * (p / 1e6) * (1 + 0.2 * Z)       # a mean force that is not p's function alone
    return sf.PathTable(name, {"pressure": p, "mean_force": f, "coordination": Z,
                               "fabric_deviator": d}, params, C)


def _paths(noise=0.0):
    n = 8
    t = np.linspace(0.1, 1.0, n)
    # three paths: the same pressure range, different coordination and fabric histories
    return [
        _path("r0", 1e6 * (1 + 20 * t), 0.02 + 0.05 * t, 6.5 + 3.0 * t, noise, 1),
        _path("r1", 1e6 * (1 + 30 * t ** 1.5), 0.00 * t, 6.2 + 1.0 * t, noise, 2),
        _path("r-0.5", 1e6 * (1 + 10 * t), -0.01 - 0.04 * t, 7.0 + 5.0 * t ** 2, noise, 3),
    ]


def test_the_true_state_variable_collapses_best_and_near_the_noise_floor():
    paths = _paths(noise=0.01)
    for param in sf.STIFFNESS_PARAMS:
        ranked = sf.rank_collapses(paths, param)
        assert ranked[0].variable == "pressure"
        # 1 % noise: the pooled rms is the noise (about 0.01 in log), the ratio near 1
        assert 0.005 < ranked[0].pooled_rms < 0.02
        assert ranked[0].ratio < 1.5
        worst = ranked[-1]
        assert worst.ratio > 3 and worst.pooled_rms > 5 * ranked[0].pooled_rms
    for param in sf.FABRIC_PARAMS:
        c = sf.collapse(paths, param, sf.FABRIC_VARIABLE)
        assert c.ratio < 1.5 and c.pooled_rms < 0.02


def test_a_parameter_that_depends_on_the_path_does_not_collapse():
    paths = _paths(noise=0.01)
    # Kn that jumps by 30 % between paths at the same pressure
    for k, p in enumerate(paths):
        p.params["Kn"] = p.params["Kn"] * (1 + 0.3 * k)
    c = sf.collapse(paths, "Kn", "pressure")
    assert c.ratio > 5
    assert max(c.per_path_rms.values()) > 0.1


def test_out_of_sample_prediction_recovers_C_when_the_truth_is_in_the_form():
    paths = _paths(noise=0.0)
    preds = sf.leave_one_out(paths)
    assert [p.path for p in preds] == [p.name for p in paths]
    for pr in preds:
        assert pr.path not in pr.trained_on
        assert pr.variables["Kn"] == "pressure" and pr.variables["a20"] == sf.FABRIC_VARIABLE
        # the truth (log-linear, linear) lies in the quadratic forms: only round-off and
        # the extrapolation of an exact fit remain
        assert max(pr.median_abs_error.values()) < 1e-8, pr.median_abs_error
        assert set(pr.median_abs_error) == set(ORTHO9)


def test_out_of_sample_error_shows_a_wrong_state_function():
    paths = _paths(noise=0.0)
    pr = sf.predict_path(paths[:2], paths[2], variables={
        "Kn": "coordination", "Ks": "coordination", "a20": sf.FABRIC_VARIABLE,
        "a40": sf.FABRIC_VARIABLE, "a20p": sf.FABRIC_VARIABLE})
    assert max(pr.median_abs_error.values()) > 0.05


def test_fabric_deviator_limits():
    z = np.tile([0.0, 0.0, 1.0], (10, 1))
    assert sf.fabric_deviator(z) == pytest.approx(1.0)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    plane = np.c_[np.cos(ang), np.sin(ang), np.zeros_like(ang)]
    assert sf.fabric_deviator(plane) == pytest.approx(-0.5)
    rng = np.random.default_rng(5)
    n = rng.standard_normal((40000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # isotropic: zero within the sampling error (sd of P2(n3) is 1/sqrt(5) per normal)
    assert abs(sf.fabric_deviator(n)) < 4 / np.sqrt(5 * len(n))


def test_bad_input_is_named():
    paths = _paths()
    with pytest.raises(sf.StateFunctionError, match="two or more"):
        sf.collapse(paths[:1], "Kn", "pressure")
    with pytest.raises(sf.StateFunctionError, match="three or more"):
        sf.leave_one_out(paths[:2])
    with pytest.raises(sf.StateFunctionError, match="among the training"):
        sf.predict_path(paths, paths[0])
    short = sf.PathTable("short", {k: v[:3] for k, v in paths[0].state.items()},
                         {k: v[:3] for k, v in paths[0].params.items()}, paths[0].C[:3])
    with pytest.raises(sf.StateFunctionError, match="at least 4"):
        sf.fit_state_function([short], "Kn", "pressure")
    bad = _paths()
    bad[0].params["Kn"][0] = 0.0
    with pytest.raises(sf.StateFunctionError, match="positive"):
        sf.fit_state_function(bad, "Kn", "pressure")
    with pytest.raises(sf.StateFunctionError, match="unit normals"):
        sf.fabric_deviator(np.zeros((0, 3)))
