"""Kinematic self-identification from the redundant encoder (the paper's eq. 12-13).

For every sampled configuration m, forward kinematics with the candidate parameters and
the measured readings gives O(m); the closure residuals are

    E_i(m) = |O(m) - B_i(m)|^2 - l_bi^2,   J = sum_m E(m)^T E(m)

minimised by scipy's differential evolution (rand/1/bin, population 10 n, F = 0.5,
CR = 0.8; scipy redraws a parameter that leaves its range uniformly inside it, as the
paper does), the objective vectorised over the whole population, followed by a bounded
local refinement (least squares, trust-region reflective) from the DE result.  The datum
(see :mod:`.params`) is eliminated from the search, so no bound decides the scale.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ..config import TRUSTED_CONDITION
from ..kinematics import Geometry
from .params import Datum, SearchSpace, from_vector, keyed

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DESettings:
    popsize: int = 10  # x n parameters (scipy's convention): N = 10 n as in the paper
    mutation: float = 0.5
    recombination: float = 0.8
    strategy: str = "rand1bin"
    maxiter: int = 200  # recommended: a short global search, then the bounded refinement
    tol: float = 1e-6
    seed: int = 1

    @classmethod
    def paper(cls, seed: int = 1, maxiter: int = 5000) -> "DESettings":
        """The paper's settings, run to convergence (about 5000 generations here)."""
        return cls(maxiter=maxiter, tol=1e-10, seed=seed)


def residuals(P: np.ndarray, q: np.ndarray, template: Geometry) -> np.ndarray:
    """Closure residuals E (..., M, 3) in m^2 for physical parameters P (..., 12) and readings q (M, 3).

    In the paper's linear form: B_i = A_i + lac_i (cos q, sin q) + las_i (-sin q, cos q) with
    lac_i = l_ai cos(dq_ai), las_i = l_ai sin(dq_ai), so the readings' sines and cosines are
    taken once (M x 3) and each parameter set costs two products per point (no per-member
    trigonometry over the M x 3 readings: the whole DE population is evaluated at once).
    """
    P = np.asarray(P, float)
    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[-1] != 3:
        raise ValueError(f"readings of shape (M, 3) expected, got {q.shape}")
    cq, sq = np.cos(q).T, np.sin(q).T  # (3, M)
    la, lb, dq = P[..., 3:6], P[..., 6:9], P[..., 9:12]
    lac, las = (la * np.cos(dq))[..., None], (la * np.sin(dq))[..., None]  # (..., 3, 1)
    base = template.base
    ax = np.empty(P.shape[:-1] + (3, 1))
    ay = np.empty(P.shape[:-1] + (3, 1))
    ax[..., 0, 0], ay[..., 0, 0] = base[0, 0], base[0, 1]
    ax[..., 1, 0], ay[..., 1, 0] = base[1, 0], P[..., 0]
    ax[..., 2, 0], ay[..., 2, 0] = P[..., 1], P[..., 2]
    x = ax + lac * cq - las * sq  # (..., 3, M): B_i
    y = ay + lac * sq + las * cq
    lb2 = (lb * lb)[..., None]  # (..., 3, 1)
    d = x * x + y * y - lb2
    # the 2x2 linear system of forward_from_points, per point
    a11, a12 = 2.0 * (x[..., 1, :] - x[..., 0, :]), 2.0 * (y[..., 1, :] - y[..., 0, :])
    a21, a22 = 2.0 * (x[..., 2, :] - x[..., 0, :]), 2.0 * (y[..., 2, :] - y[..., 0, :])
    r1, r2 = d[..., 1, :] - d[..., 0, :], d[..., 2, :] - d[..., 0, :]
    det = a11 * a22 - a12 * a21
    xo = ((r1 * a22 - a12 * r2) / det)[..., None, :]
    yo = ((a11 * r2 - a21 * r1) / det)[..., None, :]
    dx, dy = xo - x, yo - y
    return np.swapaxes(dx * dx + dy * dy - lb2, -1, -2)


def objective(P, q, template) -> np.ndarray:
    E = residuals(P, q, template)
    return np.sum(E * E, axis=(-1, -2))


@dataclass
class StageResult:
    parameters: np.ndarray  # physical, SI
    objective: float
    evaluations: int
    iterations: int
    time_s: float
    success: bool
    message: str


@dataclass
class Identification:
    de: StageResult
    refined: StageResult
    space: SearchSpace
    datum: Datum
    singular_values: np.ndarray
    condition_number: float
    condition_number_without_datum: float
    std: dict
    residual_rms_m2: float
    at_bounds: list[str]
    samples: int
    settings: DESettings
    warnings: list[str] = field(default_factory=list)
    de_history: list[float] = field(default_factory=list)  # DE's best objective after each generation (m^4)

    @property
    def geometry(self) -> Geometry:
        return from_vector(self.refined.parameters, self.space.nominal)

    def parameters_dict(self, stage: str = "refined") -> dict:
        p = (self.refined if stage == "refined" else self.de).parameters
        return {k: round(v, 9) for k, v in keyed(p).items()}


def _fd_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, steps: np.ndarray) -> np.ndarray:
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = steps[k]
        cols.append((fun(x + e) - fun(x - e)) / (2 * steps[k]))
    return np.stack(cols, axis=-1)


MAX_PLANNED_CONDITION = TRUSTED_CONDITION  # the report's "trusted" bound on the identification's conditioning


def planned_conditioning(targets_m: np.ndarray, nominal: Geometry, datum: Datum) -> float:
    """The identification's condition number for stations at ``targets_m`` (K, 2), read with
    the nominal geometry: what the collected readings will allow, known before any motion (the
    same column-normalised Jacobian the report gives after the fact)."""
    from ..kinematics import inverse

    q = inverse(nominal, np.asarray(targets_m, float), check=False)
    if q.shape[0] < 12 or not np.all(np.isfinite(q)):
        return math.inf
    space = SearchSpace(nominal, datum)
    return _conditioning(space, q, nominal, space.from_physical(space.p0))[1]


def _conditioning(space: SearchSpace, q: np.ndarray, nominal: Geometry, z: np.ndarray):
    """(singular values, condition number, Jz, steps): the column-normalised Jacobian of the
    residuals in the search coordinates z, at ``z``."""
    steps = 1e-7 * np.maximum(np.abs(space.upper - space.lower), 1e-6)
    Jz = _fd_jacobian(lambda zz: residuals(space.to_physical(zz), q, nominal).ravel(), z, steps)
    norms = np.linalg.norm(Jz, axis=0)
    norms[norms == 0] = 1.0
    sv = np.linalg.svd(Jz / norms, compute_uv=False)
    return sv, (float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf), Jz, steps


def identify(q: np.ndarray, nominal: Geometry, datum: Datum, settings: DESettings = DESettings(), *,
             progress: Optional[Callable[[int, float], None]] = None, refine: bool = True) -> Identification:
    """Identify the 12 parameters from encoder readings ``q`` (M, 3) in rad."""
    # (imported here: 0.4 s that a process driving the robot, which only reads the result, never pays)
    from scipy.optimize import differential_evolution, least_squares

    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[1] != 3 or q.shape[0] < 12:
        raise ValueError(f"identification needs readings of shape (M >= 12, 3), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("identification readings contain NaN or infinity")
    space = SearchSpace(nominal, datum)
    counter = {"n": 0}

    def f_vec(Z):  # scipy passes (n, S)
        counter["n"] += Z.shape[1]
        return objective(space.to_physical(Z.T), q, nominal)

    history: list[float] = []  # the best objective after each generation

    def cb(intermediate_result):
        history.append(float(intermediate_result.fun))
        if progress is not None:
            progress(len(history), history[-1])

    t0 = time.perf_counter()
    res = differential_evolution(
        f_vec, space.bounds, strategy=settings.strategy, maxiter=settings.maxiter, popsize=settings.popsize,
        mutation=settings.mutation, recombination=settings.recombination, tol=settings.tol, atol=0.0,
        seed=np.random.default_rng(settings.seed), polish=False, init="latinhypercube", updating="deferred",
        vectorized=True, callback=cb)
    t_de = time.perf_counter() - t0
    de = StageResult(space.to_physical(res.x), float(res.fun), counter["n"], int(res.nit), t_de, bool(res.success),
                     str(res.message))

    z = res.x
    if refine:
        scale = np.maximum(space.upper - space.lower, 1e-9)
        t1 = time.perf_counter()
        lsq = least_squares(lambda zz: residuals(space.to_physical(zz), q, nominal).ravel(), z,
                            bounds=(space.lower, space.upper), method="trf", x_scale=scale, ftol=1e-15,
                            xtol=1e-15, gtol=1e-15, max_nfev=2000)
        t_ls = time.perf_counter() - t1
        z = lsq.x
        refined = StageResult(space.to_physical(z), float(2.0 * lsq.cost), int(lsq.nfev), int(lsq.nfev), t_ls,
                              bool(lsq.success), str(lsq.message))
        if refined.objective > de.objective:  # never worse than DE
            z = res.x
            refined = StageResult(de.parameters, de.objective, 0, 0, t_ls, False, "refinement did not improve on DE")
    else:
        refined = de

    # identifiability at the optimum: column-normalised Jacobian of E in z
    sv, cond, Jz, steps = _conditioning(space, q, nominal, z)
    # the same without a datum (all 12 physical parameters free): shows the invisible direction
    p_opt = space.to_physical(z)
    Jp = _fd_jacobian(lambda pp: residuals(pp, q, nominal).ravel(), p_opt,
                      np.where(np.arange(12) >= 9, 1e-8, 1e-8))
    npn = np.linalg.norm(Jp, axis=0)
    npn[npn == 0] = 1.0
    sv12 = np.linalg.svd(Jp / npn, compute_uv=False)
    cond12 = float(sv12[0] / sv12[-1]) if sv12[-1] > 0 else math.inf
    # standard deviations from the residual noise (delta method through p(z))
    E = residuals(p_opt, q, nominal).ravel()
    dof = max(E.size - space.n, 1)
    sigma2 = float(E @ E) / dof
    std = {}
    try:
        cov_z = sigma2 * np.linalg.inv(Jz.T @ Jz)
        Dp = _fd_jacobian(lambda zz: space.to_physical(zz), z, steps)
        cov_p = Dp @ cov_z @ Dp.T
        sd = np.sqrt(np.maximum(np.diag(cov_p), 0.0))
        std = {k: round(v, 12) for k, v in keyed(sd).items()}
    except np.linalg.LinAlgError:
        std = {k: None for k in keyed(p_opt)}
    span = space.upper - space.lower
    at_bounds = [c for c, zz, lo, hi, s in zip(space.columns, z, space.lower, space.upper, span)
                 if zz - lo < 1e-6 * s or hi - zz < 1e-6 * s]
    warnings = []
    if at_bounds:
        warnings.append(f"parameters at their search bounds: {', '.join(at_bounds)}: the bounds decided them; "
                        "do not trust this result (widen the bounds, check the data and the working modes)")
    if cond >= TRUSTED_CONDITION:
        warnings.append(f"the identification is badly conditioned (condition number {cond:.3g}): the path does not "
                        "excite every parameter; use the recommended grid path")
    return Identification(de, refined, space, datum, sv, cond, cond12, std, math.sqrt(sigma2), at_bounds,
                          int(q.shape[0]), settings, warnings, history)
