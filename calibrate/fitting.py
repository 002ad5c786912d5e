"""Gradient fits of material parameters to collision targets (optax), with the
Gauss-Newton uncertainty and an identifiability verdict.

Loss: L = 1/2 sum_i r_i^2 with r = (simulated - measured) / sigma over every measured
value (`collisions.CollisionModel.residuals`); sigma from the table, else the assumed
errors `collisions.DEFAULT_SIGMA`.

Optimiser (`optimizer=`): "lbfgs" (default: `optax.lbfgs` with its zoom line search)
or "adam" (`optax.adam`), on the coordinates of `space.ParameterSpace` (ln p for fitted
parameters), chained after `optax.freeze` of the frozen ones.

Stated criteria (tests/test_calibrate.py checks that each is withheld without evidence):
- converged: the Gauss-Newton step from the final point, delta = -J^+ r (J = dr/d ln p,
  pseudo-inverse over the identifiable directions), is at most `xtol` (default 1e-6) in
  every fitted parameter: by the local linear model each parameter is within a relative
  1e-6 of the least-squares optimum; and every row's collision ended (the spheres
  separated) within the simulated time. The iterations stop when the optimiser's own
  step falls below xtol/10 and this check passes, or at `max_iterations`.
- identifiable: with the residuals scaled by the table's sigma (or the assumed errors),
  the Gauss-Newton standard deviation of ln p is at most `IDENTIFIABLE_LOG_STD` = 1: the
  data fix the parameter within a factor e at one sigma. Directions with a singular value
  of J below `RANK_RTOL` x the largest count as undetermined (infinite variance): a
  parameter that only enters through a combination with another (k_n and gamma_n from
  e_n alone) or not at all (mu from impacts that never reach the Coulomb cap) is not
  identifiable, and its fitted value is reported as None.
- uncertainty (one standard deviation, parameter units): the Gauss-Newton covariance
  (J^T J)^-1 with the table's sigma when it gives one for every observable; otherwise
  s^2 (J^T J)^-1 with s^2 = sum r^2 / (n - p) (needs more observations n than fitted
  parameters p; else None).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import collisions as C
from .collisions import CollisionModel
from .setup import material_names
from .space import ParameterSpace, material

IDENTIFIABLE_LOG_STD = 1.0
RANK_RTOL = 1e-9
OPTIMIZERS = ("lbfgs", "adam")
# Largest L-BFGS step in ln p (global norm) before the line search: a factor e^2 per
# iteration. Without it a start where the loss is flat (mu = 0: every impact slides
# without friction) takes a line-search step onto the far plateau (mu ~ 1e3: every
# impact sticks), where the gradient vanishes too.
MAX_STEP = 2.0
# Pre-search grids (geometric) of the tangential parameters: with
# k_t/k_n near 2/7 the tangential and normal oscillations of a contact resonate, and
# impact observables have local minima in k_t_ratio (and mu) away from the best fit.
# name: (low, high, points); local fits start from the best MULTISTART grid points
# when k_t_ratio is fitted (its loss has a second minimum near the best one).
PRESEARCH_RANGE = {"mu": (0.05, 1.5, 5), "k_t_ratio": (0.1, 1.0, 9)}
MULTISTART = 3


@dataclasses.dataclass
class FitResult:
    """What a fit found and how it got there (JSON-ready through `to_dict`).

    Attributes:
      kind: "restitution" or "impacts".  setup: the `collisions.ImpactSetup` as a dict.
      fit: fitted names.  fitted: name -> value, None where not identifiable.
      endpoint: every material parameter where the optimiser stopped (frozen ones as
        given, bit for bit; for unidentifiable names this is not an estimate).
      start: the start values (zeros raised to `space.START_FLOOR`).  frozen: name -> value of the frozen parameters.
      uncertainty: name -> one standard deviation (None if not estimable);
        uncertainty_basis: "sigma", "residuals" or None.
      identifiable: name -> bool;  log_std: name -> std of ln p at the data errors.
      singular_values: of J (scaled residuals vs ln p).
      predicted: every observable of the kind per row at the fit; measured: the table's
        observables per row (None where not measured).
      conditions: per-row impact conditions (v_normal, or incidence_deg and speed).
      loss_history: L at every iterate (start first).  iterations: optimiser updates.
      simulations: loss or loss+gradient evaluations (each one simulation of all rows).
      wall_time: seconds, compilation included.  converged: bool;  reason: why it stopped.
      local_minima: the other local fits of a multistart (material, loss, converged).
    """

    kind: str
    setup: dict
    fit: tuple
    fitted: dict
    endpoint: dict
    start: dict
    frozen: dict
    uncertainty: dict
    uncertainty_basis: Optional[str]
    identifiable: dict
    log_std: dict
    singular_values: list
    predicted: dict
    measured: dict
    conditions: dict
    loss_history: list
    iterations: int
    simulations: int
    wall_time: float
    converged: bool
    reason: str
    optimizer: str
    local_minima: list

    def to_dict(self) -> dict:
        return _jsonable(dataclasses.asdict(self))


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if x is None or isinstance(x, (str, bool, np.bool_)):
        return bool(x) if isinstance(x, np.bool_) else x
    if isinstance(x, (int, np.integer)):
        return int(x)
    x = float(x)
    return x if math.isfinite(x) else None


def check_problem(model: CollisionModel, space: ParameterSpace):
    """Refuses a fit the data cannot support before any simulation."""
    n_obs, n_fit = model.n_observations, len(space.fit)
    if n_obs < n_fit:
        raise ValueError(f"{model.targets.source}: {n_obs} measured value(s) for {n_fit} fitted parameters "
                         f"({', '.join(space.fit)}): a fit needs at least as many measured values as parameters")
    names, expected = set(space.values), set(material_names(model.setup))
    if names != expected:
        raise ValueError(f"parameters {sorted(names)} do not match the setup's {sorted(expected)}")


# The traced functions take the optimiser coordinates x, the table's `Rows`, and the
# fitted names `fit` (static): compiled once per table shape and setup, and reused.
def _jacobian(x, rows, fit):
    fixed = {k: v for k, v in x.items() if k not in fit}

    def of_fitted(xf):
        pred = C.predict(rows, material({**fixed, **dict(zip(fit, xf))}, fit))
        r = C.residuals_of(rows, pred)
        return r, (r, pred)

    J, (r, pred) = jax.jacfwd(of_fitted, has_aux=True)(tuple(x[k] for k in fit))
    return r, jnp.stack(J, axis=-1), pred


jacobian = jax.jit(_jacobian, static_argnames="fit")
jacobian.__doc__ = """(r, J = dr/d ln p over the fitted names, predictions) in forward mode: one
simulation carrying a tangent per fitted parameter."""


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _loss(x, rows, fit):
    """L = 1/2 |r|^2. Its derivative (custom rule) is J^T r from the forward-mode
    Jacobian, over the fitted names only (zero for frozen ones): reverse mode through
    the collision's scan compiled twice as slowly for the same numbers (checked
    against finite differences in tests/test_calibrate.py)."""
    r = C.residuals(rows, material(x, fit))
    return 0.5 * jnp.sum(r * r)


@_loss.defjvp
def _loss_jvp(fit, primals, tangents):
    x, rows = primals
    r, J, _ = _jacobian(x, rows, fit)
    g = J.T @ r
    dx = tangents[0]
    return 0.5 * jnp.sum(r * r), sum(g[i] * dx[k] for i, k in enumerate(fit))


loss = jax.jit(_loss, static_argnums=2)


batched_loss = jax.jit(lambda xs, rows, fit: jax.vmap(lambda x: _loss(x, rows, fit))(xs), static_argnums=2)


@functools.lru_cache(maxsize=None)
def _optimizer(name, frozen, learning_rate):
    """optax.freeze of the frozen leaves (`frozen`: sorted (name, bool) pairs), then
    L-BFGS (bounded step, zoom line search starting at the full quasi-Newton step) or
    Adam. Cached: the same optimiser object keeps the compiled steps reusable."""
    mask = dict(frozen)
    if name == "lbfgs":
        return optax.chain(optax.freeze(mask), optax.scale_by_lbfgs(), optax.scale(-1.0),
                           optax.clip_by_global_norm(MAX_STEP),
                           optax.scale_by_zoom_linesearch(max_linesearch_steps=20, max_learning_rate=1.0,
                                                          initial_guess_strategy="one"))
    return optax.chain(optax.freeze(mask), optax.adam(learning_rate))


@functools.partial(jax.jit, static_argnames=("fit", "key"))
def _lbfgs_step(x, state, value, grad, rows, fit, key):
    value_fn = lambda y, rows: _loss(y, rows, fit)
    updates, state = _optimizer(*key).update(grad, state, x, value=value, grad=grad, value_fn=value_fn,
                                             rows=rows)
    return optax.apply_updates(x, updates), state, updates


@functools.partial(jax.jit, static_argnames=("fit", "key"))
def _adam_step(x, state, rows, fit, key):
    value, grad = jax.value_and_grad(_loss)(x, rows, fit)
    updates, state = _optimizer(*key).update(grad, state, x)
    return optax.apply_updates(x, updates), state, updates, value


def gauss_newton(J, r, rtol=RANK_RTOL):
    """Minimum-norm Gauss-Newton step -J^+ r over the directions with singular value
    above rtol x the largest; also returns the singular values and V."""
    U, S, Vt = np.linalg.svd(np.asarray(J, float), full_matrices=False)
    keep = S > rtol * (S[0] if S.size and S[0] > 0 else 1.0)
    coef = np.where(keep, (U.T @ np.asarray(r, float)) / np.where(keep, S, 1.0), 0.0)
    return -(Vt.T @ coef), S, Vt, keep


def log_std(S, Vt, keep, scale=1.0):
    """Standard deviations of ln p from J = U S V^T (residuals at unit error): sqrt of
    diag(V S^-2 V^T) x scale, infinite along undetermined directions."""
    var = np.zeros(Vt.shape[1])
    for s, v, k in zip(S, Vt, keep):
        contrib = v * v
        var = var + (contrib / s ** 2 if k else np.where(contrib > 1e-12, np.inf, 0.0))
    return np.sqrt(var) * scale


def presearch_candidates(space: ParameterSpace) -> list:
    """Start candidates (optimiser coordinates): the start, then the geometric grid of
    PRESEARCH_RANGE over the fitted tangential parameters (others at their start)."""
    names = [k for k in space.fit if k in PRESEARCH_RANGE]
    start = {k: math.log(v) if k in space.fit else v for k, v in space.start.items()}
    if not names:
        return [start]
    grids = [np.log(np.geomspace(*PRESEARCH_RANGE[k][:2], PRESEARCH_RANGE[k][2])) for k in names]
    mesh = np.meshgrid(*grids, indexing="ij")
    return [start] + [{**start, **dict(zip(names, values))} for values in zip(*(m.ravel() for m in mesh))]


def fit(model: CollisionModel, space: ParameterSpace, *, optimizer: str = "lbfgs", max_iterations: int = 50,
        xtol: float = 1e-6, learning_rate: float = 0.05, presearch: bool = True,
        progress: Optional[Callable] = None) -> FitResult:
    """Fits `space.fit` to `model`'s targets by gradients through the collisions.

    Args:
      optimizer: "lbfgs" or "adam" (`learning_rate` in ln p per step).
      max_iterations: bound on optimiser updates per local fit, >= 1.
      xtol: convergence tolerance on the Gauss-Newton step, relative (module docstring).
      presearch: when mu or k_t_ratio is fitted, first evaluate the loss on the grid of
        PRESEARCH_RANGE (one batched simulation per point, counted in `simulations`),
        then fit locally from the best point, and with k_t_ratio fitted from the best
        points of the MULTISTART best k_t_ratio grid values; the lowest loss wins and
        the others are kept in `FitResult.local_minima`.
      progress: `progress(iteration, loss, material)` after each iteration.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"max_iterations must be a whole number >= 1, got {max_iterations}")
    if not (xtol > 0 and math.isfinite(xtol)):
        raise ValueError(f"xtol must be > 0, got {xtol}")
    check_problem(model, space)
    t_start = time.perf_counter()
    rows, fit_names = model.rows, space.fit
    dtype = rows.params.dt.dtype
    as_x = lambda c: {k: jnp.asarray(v, dtype) for k, v in c.items()}
    simulations = 0
    candidates = presearch_candidates(space) if presearch else []
    starts = [space.init(dtype)]
    if len(candidates) > 1:
        batch = {k: jnp.asarray([c[k] for c in candidates], dtype) for k in candidates[0]}
        losses = np.asarray(batched_loss(batch, rows, fit_names), float)
        simulations += len(candidates)
        order = np.argsort(np.where(np.isfinite(losses), losses, np.inf), kind="stable")
        starts = [as_x(candidates[order[0]])]
        if "k_t_ratio" in space.fit:  # the best point of each of the best k_t_ratio grid values
            seen = {candidates[order[0]]["k_t_ratio"]}
            for i in order[1:]:
                if len(starts) == MULTISTART:
                    break
                if candidates[i]["k_t_ratio"] not in seen:
                    seen.add(candidates[i]["k_t_ratio"])
                    starts.append(as_x(candidates[i]))
    key = (optimizer, tuple(sorted(space.frozen.items())), float(learning_rate))
    runs = [_local_fit(x0, rows, space, key, max_iterations, xtol, progress) for x0 in starts]
    simulations += sum(r["simulations"] for r in runs)
    best = min(range(len(runs)), key=lambda b: runs[b]["history"][-1])
    others = [dict(material={k: float(v) for k, v in space.material(r["x"]).items()}, loss=r["history"][-1],
                   converged=r["converged"]) for b, r in enumerate(runs) if b != best]
    return _result(model, space, runs[best], optimizer, sum(r["iterations"] for r in runs), simulations,
                   time.perf_counter() - t_start, others)


def _local_fit(x, rows, space, key, max_iterations, xtol, progress):
    """The optimiser loop from one start x: dict(x, history, iterations, simulations,
    converged, reason, jac = (r, J, predictions) at the end)."""
    optimizer, fit_names = key[0], space.fit
    opt = _optimizer(*key)
    jac_fn = lambda x: jacobian(x, rows, fit_names)
    lbfgs_step = lambda x, state, value, grad: _lbfgs_step(x, state, value, grad, rows, fit_names, key)
    adam_step = lambda x, state: _adam_step(x, state, rows, fit_names, key)
    state = opt.init(x)
    history, iterations, simulations, jac = [], 0, 0, None
    converged, reason = False, f"max_iterations ({max_iterations}) reached"
    if optimizer == "lbfgs":  # value and gradient at the start from the forward-mode Jacobian
        r, J, _ = jac_fn(x)
        simulations += 1
        value = 0.5 * jnp.sum(r * r)
        g = J.T @ r
        grad = {k: (g[space.fit.index(k)] if k in space.fit else jnp.zeros_like(v)).astype(v.dtype)
                for k, v in x.items()}
        history.append(float(value))
    while iterations < max_iterations:
        if optimizer == "lbfgs":
            x, state, updates = lbfgs_step(x, state, value, grad)
            simulations += int(optax.tree_utils.tree_get(state, "info").num_linesearch_steps)
            new_grad = optax.tree_utils.tree_get(state, "grad")
            value = optax.tree_utils.tree_get(state, "value")
            curvature = sum(float((new_grad[k] - grad[k]) * updates[k]) for k in space.fit)
            grad = new_grad
            if not curvature > 0:
                # not convex along the step (ln mu far below the optimum, or a step the
                # line search accepted without the curvature condition): a memory pair
                # with y.s <= 0 would spoil the quasi-Newton direction, so make the next
                # pair zero (L-BFGS skips it) by moving its reference to this iterate
                masked = {k: (v if k in space.fit else jnp.zeros_like(v)) for k, v in grad.items()}
                state = optax.tree_utils.tree_set(state, params=x, updates=masked)
        else:
            x, state, updates, value = adam_step(x, state)  # value at the previous iterate
            simulations += 1
        iterations += 1
        history.append(float(value))
        if progress is not None:
            progress(iterations, float(value), {k: float(v) for k, v in space.material(x).items()})
        if not all(np.isfinite(float(v)) for v in x.values()):
            reason = "the optimiser produced a non-finite parameter"
            break
        step = max(abs(float(updates[k])) for k in space.fit)
        if step <= 0.1 * xtol or (optimizer == "adam" and iterations % 10 == 0):
            jac = jac_fn(x)
            simulations += 1
            gn = float(np.max(np.abs(gauss_newton(jac[1], jac[0])[0])))
            if gn <= xtol:
                converged, reason = True, f"Gauss-Newton step {gn:.2g} <= xtol {xtol:g}"
                break
            if step == 0.0:
                reason = f"the optimiser made no progress; Gauss-Newton step {gn:.2g} > xtol {xtol:g}"
                break
            jac = None
    if jac is None:
        jac = jac_fn(x)
        simulations += 1
    if optimizer == "adam":  # its values lag one iterate: add the final one
        r = np.asarray(jac[0], float)
        history.append(0.5 * float(r @ r))
    return dict(x=x, history=history, iterations=iterations, simulations=simulations,
                converged=converged, reason=reason, jac=jac)


def _result(model, space, run, optimizer, iterations, simulations, wall, others):
    """Final evaluation of the best local fit `run`: predictions, uncertainty and
    identifiability from the residuals and Jacobian at its final iterate."""
    x, history, converged, reason, jac = run["x"], run["history"], run["converged"], run["reason"], run["jac"]
    material = space.material(x)
    r, J, pred = jac
    r, J = np.asarray(r, float), np.asarray(J, float)
    _, S, Vt, keep = gauss_newton(J, r)
    separated = np.asarray(pred["separated"], bool)
    if not separated.all():
        converged = False
        reason = (f"rows {np.flatnonzero(~separated) + 1} did not separate within the simulated time "
                  f"(over-damped contact at the fitted parameters); {reason}")
    std_unit = log_std(S, Vt, keep)
    identifiable = {k: bool(s <= IDENTIFIABLE_LOG_STD) for k, s in zip(space.fit, std_unit)}
    n, p = model.n_observations, len(space.fit)
    if all(model.sigma_given.values()):
        basis, scale = "sigma", 1.0
    elif n > p:
        basis, scale = "residuals", math.sqrt(float(r @ r) / (n - p))
    else:
        basis, scale = None, None
    end = {k: float(v) for k, v in material.items()}
    uncertainty = {k: (float(end[k] * s * scale) if scale is not None and np.isfinite(s) else None)
                   for k, s in zip(space.fit, std_unit)}
    measured = model.data()
    predicted = {k: np.asarray(pred[k], float) for k in C.KIND_OBSERVABLES[model.kind]}
    if model.kind == "restitution":
        conditions = {"v_normal": model.v_normal}
    else:
        conditions = {"incidence_deg": model.targets.incidence_deg,
                      "speed": np.hypot(model.v_normal, model.v_tangential)}
    return FitResult(
        kind=model.kind, setup=dataclasses.asdict(model.setup), fit=space.fit,
        fitted={k: (end[k] if identifiable[k] else None) for k in space.fit}, endpoint=end,
        start=space.start, frozen={k: v for k, v in space.values.items() if k not in space.fit},
        uncertainty=uncertainty, uncertainty_basis=basis, identifiable=identifiable,
        log_std=dict(zip(space.fit, std_unit)), singular_values=list(S), predicted=predicted,
        measured=measured, conditions=conditions, loss_history=history, iterations=iterations,
        simulations=simulations, wall_time=wall, converged=bool(converged), reason=reason, optimizer=optimizer,
        local_minima=others)
