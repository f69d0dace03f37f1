"""What the five GMA parameters are functions of, across loading paths.

The paper leaves open "the functional dependency of these 5 GMA parameters with loading-path
and macroscopic state variables".  Given the fitted parameters along several strain paths
(``PathTable``: one per path, one row per probe point), this module asks two questions and
answers each with numbers, not pictures:

1. Collapse: does a parameter follow ONE function of a state variable on every path?  The
   stiffness parameters Kn, Ks are tried against the mean pressure p = tr(sigma)/3, the mean
   normal contact force <f_n> and the coordination number Z (rattlers removed); the fabric
   parameters a20, a40, a'20 against the deviator of the contact-normal fabric
   d = F33 - (F11 + F22)/2, F = <n (x) n> (d = 0 for an isotropic fabric; 5 d is the
   unweighted a'20 of the contacts themselves).  The same flexible form is fitted to every
   candidate, so the comparison is fair: a quadratic in log-log for the (positive) stiffness
   parameters, log y = c0 + c1 log x + c2 log^2 x, and a quadratic polynomial for the fabric
   parameters.  The collapse residual is the rms of the pooled fit (all paths, one function);
   the noise floor is the rms of each path's own fit of the same form; their ratio is 1 for
   a perfect collapse and grows with the spread between paths.  Residuals are relative (in
   log) for Kn, Ks and absolute for the fabric parameters.

2. Prediction (out of sample): fit the state functions on all paths but one, evaluate them
   at the left-out path's own state variables, build C from the predicted parameters with
   the GMA model (gma.fit.model_stiffness, the closed form checked against quadrature) and
   compare with the measured C of that path, per component.

Pure functions of arrays; reading records is analysis's (analysis/paths.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gma.conventions import ORTHO9, VOIGT_INDEX

STIFFNESS_PARAMS = ("Kn", "Ks")
FABRIC_PARAMS = ("a20", "a40", "a20p")
PARAMS = STIFFNESS_PARAMS + FABRIC_PARAMS
#: state variable -> what it is (the stiffness parameters' candidates)
STATE_VARIABLES = {
    "pressure": "mean pressure p = tr(sigma)/3 (Pa)",
    "mean_force": "mean normal force of the particle-particle contacts <f_n> (N)",
    "coordination": "coordination number Z, rattlers removed",
}
FABRIC_VARIABLE = "fabric_deviator"
FABRIC_DESCRIPTION = "contact-normal fabric deviator d = F33 - (F11 + F22)/2, F = <n n>"
DEGREE = 2          # the quadratic of both forms
MIN_POINTS = DEGREE + 2   # a path's own fit needs a residual degree of freedom


class StateFunctionError(ValueError):
    """The paths cannot support the fit asked for (too few points, non-positive values)."""


@dataclass
class PathTable:
    """One loading path: per probe point its state variables, fitted parameters and C."""
    name: str
    state: dict[str, np.ndarray]     # STATE_VARIABLES and FABRIC_VARIABLE -> (n,)
    params: dict[str, np.ndarray]    # PARAMS -> (n,)
    C: np.ndarray                    # (n, 9) measured components in ORTHO9 order, Pa
    eps33: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lateral_ratio: float = math.nan
    # sigma11/sigma33 at the record's last step, where the path ends (past the last probe
    # point when that one is left out)
    last_stress_ratio: float = math.nan

    def __len__(self) -> int:
        return len(self.C)


def _is_stiffness(param: str) -> bool:
    return param in STIFFNESS_PARAMS


def _design(x: np.ndarray, log_x: bool) -> np.ndarray:
    u = np.log(x) if log_x else np.asarray(x, float)
    return np.vander(u, DEGREE + 1, increasing=True)


def _transform(param: str, y: np.ndarray) -> np.ndarray:
    return np.log(y) if _is_stiffness(param) else np.asarray(y, float)


def _check(param: str, variable: str, x, y, where: str) -> None:
    if len(x) < MIN_POINTS:
        raise StateFunctionError(f"{where}: {len(x)} points for {param} against {variable}; "
                                 f"the quadratic form needs at least {MIN_POINTS}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise StateFunctionError(f"{where}: non-finite {param} or {variable}")
    if _is_stiffness(param) and (np.any(x <= 0) or np.any(y <= 0)):
        raise StateFunctionError(f"{where}: {param} against {variable} needs positive values "
                                 f"(log-log form); leave out unjammed points first")


@dataclass(frozen=True)
class StateFunction:
    """y = f(x): the fitted form for one parameter and one state variable."""
    param: str
    variable: str
    coef: np.ndarray
    x_range: tuple[float, float]

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        t = _design(x, _is_stiffness(self.param)) @ self.coef
        return np.exp(t) if _is_stiffness(self.param) else t


def fit_state_function(paths, param: str, variable: str) -> StateFunction:
    """The pooled least-squares fit of ``param`` against ``variable`` over ``paths``."""
    x = np.concatenate([p.state[variable] for p in paths])
    y = np.concatenate([p.params[param] for p in paths])
    _check(param, variable, x, y, "+".join(p.name for p in paths))
    log_x = _is_stiffness(param)
    coef, *_ = np.linalg.lstsq(_design(x, log_x), _transform(param, y), rcond=None)
    return StateFunction(param, variable, coef, (float(x.min()), float(x.max())))


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(r)))) if len(r) else math.nan


def _residuals(f: StateFunction, path: PathTable) -> np.ndarray:
    y = path.params[f.param]
    return _transform(f.param, y) - _transform(f.param, f(path.state[f.variable]))


@dataclass(frozen=True)
class Collapse:
    param: str
    variable: str
    pooled_rms: float        # one function for all paths (log units for Kn, Ks)
    own_rms: float           # each path its own function: the noise floor of the form
    ratio: float             # pooled / own: 1 for a perfect collapse
    per_path_rms: dict       # path -> rms of its points about the pooled function
    function: StateFunction


def collapse(paths, param: str, variable: str) -> Collapse:
    """How well one function of ``variable`` describes ``param`` on every path."""
    if len(paths) < 2:
        raise StateFunctionError(f"collapse of {param}: {len(paths)} path(s); it compares "
                                 f"paths, so it needs two or more")
    f = fit_state_function(paths, param, variable)
    pooled = np.concatenate([_residuals(f, p) for p in paths])
    own = np.concatenate([_residuals(fit_state_function([p], param, variable), p) for p in paths])
    # the own fits use DEGREE + 1 coefficients per path, the pooled one DEGREE + 1 in all:
    # compare residual variances per degree of freedom, not raw sums
    n = len(pooled)
    dof_pooled = n - (DEGREE + 1)
    dof_own = n - len(paths) * (DEGREE + 1)
    pooled_rms = math.sqrt(float(np.sum(pooled ** 2)) / max(dof_pooled, 1))
    own_rms = math.sqrt(float(np.sum(own ** 2)) / max(dof_own, 1))
    return Collapse(param, variable, pooled_rms, own_rms,
                    pooled_rms / own_rms if own_rms > 0 else math.inf,
                    {p.name: _rms(_residuals(f, p)) for p in paths}, f)


def candidates(param: str) -> tuple[str, ...]:
    return tuple(STATE_VARIABLES) if _is_stiffness(param) else (FABRIC_VARIABLE,)


def rank_collapses(paths, param: str) -> list[Collapse]:
    """Every candidate variable's collapse of ``param``, best (smallest pooled rms) first."""
    return sorted((collapse(paths, param, v) for v in candidates(param)),
                  key=lambda c: c.pooled_rms)


def predict_params(functions: dict, path: PathTable) -> dict[str, np.ndarray]:
    """Each parameter from its state function at ``path``'s own state variables."""
    return {param: f(path.state[f.variable]) for param, f in functions.items()}


def model_components(params: dict, i: int) -> np.ndarray:
    """The nine ORTHO9 components of the GMA model C at point i of ``params`` (Pa)."""
    from gma.fit import model_stiffness, theta_from_params
    theta = theta_from_params([params[k][i] for k in PARAMS])
    C = model_stiffness(theta)
    return np.array([C[VOIGT_INDEX[k]] for k in ORTHO9])


@dataclass(frozen=True)
class Prediction:
    path: str
    trained_on: tuple[str, ...]
    variables: dict                  # param -> the state variable used
    C_predicted: np.ndarray          # (n, 9)
    C_measured: np.ndarray           # (n, 9)
    rel_error: np.ndarray            # (n, 9): (predicted - measured) / |measured|
    median_abs_error: dict           # component -> median |rel_error| over the path

    @property
    def worst_component(self) -> str:
        return max(self.median_abs_error, key=self.median_abs_error.get)


def predict_path(train, test: PathTable, variables: dict | None = None) -> Prediction:
    """Out of sample: state functions fitted on ``train`` give ``test``'s C.

    ``variables``: param -> state variable (default: each parameter's best collapse on
    ``train``, so the test path plays no part in the choice)."""
    names = {p.name for p in train}
    if test.name in names:
        raise StateFunctionError(f"predict_path: {test.name} is among the training paths")
    if variables is None:
        variables = {param: rank_collapses(train, param)[0].variable for param in PARAMS}
    functions = {param: fit_state_function(train, param, variables[param]) for param in PARAMS}
    pred = predict_params(functions, test)
    Cp = np.array([model_components(pred, i) for i in range(len(test))])
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = (Cp - test.C) / np.abs(test.C)
    med = {k: float(np.nanmedian(np.abs(rel[:, j]))) for j, k in enumerate(ORTHO9)}
    return Prediction(test.name, tuple(p.name for p in train), dict(variables), Cp,
                      np.asarray(test.C, float), rel, med)


def leave_one_out(paths) -> list[Prediction]:
    """predict_path for each path from all the others (three or more paths)."""
    if len(paths) < 3:
        raise StateFunctionError(f"leave_one_out: {len(paths)} paths; the state functions "
                                 f"are fitted on two or more others, so it needs three or more")
    return [predict_path([q for q in paths if q is not p], p) for p in paths]


def fabric_deviator(normals: np.ndarray) -> float:
    """d = F33 - (F11 + F22)/2 of F = <n (x) n> over the given unit normals (0: isotropic,
    1: all along axis 3, -1/2: all in the 1-2 plane)."""
    n = np.asarray(normals, float)
    if n.ndim != 2 or n.shape[1] != 3 or not len(n):
        raise StateFunctionError(f"fabric_deviator: expected (m, 3) unit normals, got {n.shape}")
    F = n.T @ n / len(n)
    return float(F[2, 2] - 0.5 * (F[0, 0] + F[1, 1]))
