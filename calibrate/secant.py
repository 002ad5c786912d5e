"""A derivative-free fit of contact coefficients (friction mu, rolling friction mu_roll,
or both; with normal-impact rows also the normal damping gamma_n) to flow-rule targets:
Gauss-Newton steps on secant slopes of the simulated V(p), each iteration one ensemble
evaluation.

No gradient estimator of steady V has passed its validation against paired finite
differences (README, "Measured: gradients of steady chute flow"), so the slopes come
from the evaluations themselves. For every target t, the weighted least-squares plane
V_t(p) = a_t + J_t . p through the last `memory` evaluations (default: fitted
parameters + 2; with one parameter, three), weights 1/sem^2, gives the Jacobian row J_t
(d/tau per unit of each parameter) and its covariance. With w_t = 1/(sigma_t^2 +
sem_t^2) (sigma_t the data's error, 0 when not given; sem_t the prediction's), residuals
r_t = V_t(p_k) - V_t^data and the information matrix F = sum_t w_t J_t J_t^T,

    loss = mean_t w_t r_t^2,   step = -F^-1 sum_t w_t J_t r_t,   cov(p) = F^-1

(the Gauss-Newton step of the loss and the parameters' covariance from the errors of data
and predictions; one parameter: step = -sum w b r / sum w b^2, sigma = 1/sqrt(sum w b^2)).

F^-1 treats the rows' prediction errors as independent. They are not: a seed's pile (its
rough base, `jaxdem.scenes.chute`) is the same at every angle of its height, so a pile
that flows fast at one angle flows fast at the others (measured: experiments/results/
pile_variance.md, pile_variance_angles.md), and the errors do not average down over rows. With the seeds'
values per row (`Evaluation.per_seed`, k >= 2 seeds), the error of the gradient
g = J^T W r has two estimates: rows independent, A_rows = J^T W diag(sem^2) W J, and
seeds as clusters (the cluster-robust estimate), A_seeds = J^T W C W J with C the
covariance of the seeds' mean from their deviations, sum_j d_j d_j^T / (k (k - 1)). The
covariance takes the larger in every direction: the sandwich

    cov(p) = F^-1 (F + max(A_seeds - A_rows, 0)) F^-1 = F^-1 + F^-1 X F^-1,

X the positive part of A_seeds - A_rows (its eigen-decomposition, negative eigenvalues
dropped): equal to F^-1 when the seeds' deviations are no more correlated than the
rows' errors allow. A_seeds from k seeds has k - 1 degrees of freedom.

Exact rows (`Evaluation.exact`, e.g. `restitution_rows.RestitutionRows`): deterministic
residuals e_i (already in units of their sigma) with their exact Jacobian E = de/dp at
the evaluated point (automatic differentiation). They add to the same least squares,
F += E^T E, the gradient += E^T e, and loss = (sum_t w_t r_t^2 + sum_i e_i^2) / (n + m).
A parameter with a nonzero column of E is an exact one (gamma_n of restitution rows).
The flows' slopes of an exact parameter are measured only when the recent evaluations
vary it by at least VARIED_FRACTION of its probe (rms) and used in F only where their
pooled slope is resolved; otherwise the exact rows alone set it (its flow slopes are
never pooled with the exact rows' own: e_n's zero slope in mu does not dilute the
flows' dV/dmu).

Until the evaluations span every flow-measured direction the next step is a probe of
+-`probe` along the least-varied parameter (spreads compared in units of each
parameter's probe) that has no exact rows, towards more resistance where the layers flow
too fast (rougher contacts slow a chute: dV/dmu < 0 at every point measured) by the
weighted sum of the residuals times `signs` (+1 per flow row; -1 for a row whose value
rises with resistance, as an h_stop row's stop angle); the exact
parameters take the exact rows' own Gauss-Newton step meanwhile. A step is scaled down as
a whole until no component exceeds its parameter's `max_step`; each parameter is kept in
its `bounds`. `probe`, `max_step` and `bounds` are one value (or (low, high)) for every
parameter, or a dict name -> value. Where F scaled to unit diagonal (the parameters'
correlation matrix: free of their units) has k eigenvalues below SPAN_RTOL of its largest
(k combinations of coefficients the targets do not see), the step is the pseudo-inverse
of F over all but its k weakest directions in units of each parameter's probe (the
least-squares step of least length in probes).

Stated criteria, on the evidence at the last evaluation:
- identifiable (per parameter): its pooled slope (the inverse-variance mean over targets
  of dV_t/dp, errors from the planes' covariances) is nonzero by more than 2 of its
  standard errors, or (an exact parameter) the exact rows alone fix it within a factor e
  (standard error of ln p from E^T E at most EXACT_LOG_STD, the criterion of `calibrate
  restitution`); and its variance is inflated at most MAX_VARIANCE_INFLATION-fold by its
  correlation with the other fitted parameters (F_kk (F^-1)_kk: 1 for one parameter; the
  usual collinearity bound of regression): the data tell it apart from the others.
- converged: every target's members flowed steadily (`jaxdem.analysis.steady_flow`; an
  h_stop row: every layer stopped within its ramp, `stops`), every
  exact row's collision ended, every fitted parameter is identifiable, and every
  component of the next Gauss-Newton step is within that parameter's standard error: the
  last point agrees with the best estimate the data and predictions allow.
The fitted values are the last evaluated point's (whose predictions are reported).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

MAX_VARIANCE_INFLATION = 10.0
SPAN_RTOL = 1e-4  # information (eigenvalue of F) below this fraction of the largest: a direction not stepped along
VARIED_FRACTION = 0.1  # an exact parameter's flow slopes are measured when the points vary it by this many probes (rms)
EXACT_LOG_STD = 1.0  # an exact parameter is fixed by its rows when they give ln p to within this (one sigma)


@dataclasses.dataclass(frozen=True)
class Proposal:
    """What the evaluations so far say: the next point (name -> value), the loss at the
    last one, the Gauss-Newton step, each parameter's standard error, pooled slope and
    slope error (d/tau per unit; these four None before every direction is spanned; a
    slope None where the flows did not measure it), identifiable per name, and the
    verdict with its reason."""

    next_point: dict
    loss: float
    step: Optional[dict]
    sigma: Optional[dict]
    slope: Optional[dict]
    slope_error: Optional[dict]
    identifiable: dict
    converged: bool
    reason: str


def per_name(value, names, option) -> np.ndarray:
    """`value` (one for all, or name -> value) as an array over `names`."""
    if isinstance(value, dict):
        missing = [n for n in names if n not in value]
        if missing:
            raise ValueError(f"{option}: no value for {', '.join(missing)}")
        return np.asarray([value[n] for n in names], float)
    return np.full(len(names), value, float)


def _bounds(bounds, names):
    if isinstance(bounds, dict):
        b = np.asarray([bounds[n] for n in names], float)
        return b[:, 0], b[:, 1]
    return np.full(len(names), bounds[0], float), np.full(len(names), bounds[1], float)


def _weights(ev, sigma):
    s2 = np.zeros_like(ev.sem) if sigma is None else np.nan_to_num(np.asarray(sigma, float)) ** 2
    return 1.0 / (s2 + ev.sem ** 2)


def _exact(ev, n_names):
    """(residuals (m,), Jacobian (m, P), collisions ended) of an evaluation's exact rows."""
    if ev.exact is None:
        return np.zeros(0), np.zeros((0, n_names)), True
    return (np.asarray(ev.exact["residuals"], float), np.asarray(ev.exact["jacobian"], float).reshape(-1, n_names),
            bool(ev.exact["separated"]))


def _planes(points, values, errors):
    """Per target the weighted least-squares plane through (points (m, P), values (m, n))
    with errors (m, n): the slopes (n, P) and their variances (n, P)."""
    x = np.concatenate([np.ones((len(points), 1)), points - points.mean(axis=0)], axis=1)  # (m, P + 1)
    slopes, variances = [], []
    for t in range(values.shape[1]):
        a = 1.0 / errors[:, t] ** 2
        cov = np.linalg.inv(x.T @ (a[:, None] * x))
        beta = cov @ (x.T @ (a * values[:, t]))
        slopes.append(beta[1:])
        variances.append(np.diag(cov)[1:])
    return np.asarray(slopes), np.asarray(variances)


def _pile_excess(ev, jac, w):
    """What the seeds' correlation across rows adds to the information's inverse (P, P):
    the part of A_seeds - A_rows that is positive (module text), zero without per-seed values."""
    per_seed = ev.per_seed
    if per_seed is None or len(per_seed) < 2:
        return np.zeros((jac.shape[1], jac.shape[1]))
    k = len(per_seed)
    a = jac * w[:, None]                                        # (n, P): W J
    dev = (per_seed - per_seed.mean(axis=0)) @ a                # (k, P): each seed's deviation of J^T W r
    seeds = dev.T @ dev / (k * (k - 1))                         # J^T W C_seeds W J
    rows = a.T @ (ev.sem[:, None] ** 2 * a)                     # J^T W diag(sem^2) W J
    lam, vec = np.linalg.eigh(seeds - rows)
    return (vec * np.maximum(lam, 0.0)) @ vec.T


def _exact_step(e, jac_e, columns, fixed_change):
    """The exact rows' Gauss-Newton step over `columns` (bool (P,)), the other parameters
    changing by `fixed_change` (P,)."""
    step = np.zeros(jac_e.shape[1])
    if columns.any():
        step[columns] = -np.linalg.pinv(jac_e[:, columns]) @ (e + jac_e @ fixed_change)
    return step


def _cap(step, max_step):
    largest = np.max(np.abs(step) / max_step)
    return (step / largest if largest > 1.0 else step), largest


def secant_step(evaluations, target_vx, sigma=None, *, names=("mu",), probe=0.1, max_step=0.2, bounds=(0.02, 2.0),
                memory=None, signs=None) -> Proposal:
    """The next point after `evaluations` (a list of `chutes.Evaluation`, oldest first, each
    with a `point` dict holding `names`) for target velocities `target_vx` (n,) with errors
    `sigma` (n,) or None (module text)."""
    names = tuple(names)
    memory = len(names) + 2 if memory is None else memory
    probe, max_step = per_name(probe, names, "probe"), per_name(max_step, names, "max_step")
    low, high = _bounds(bounds, names)
    last = evaluations[-1]
    w = _weights(last, sigma)
    r = last.mean_vx - np.asarray(target_vx, float)
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(r)):
        raise ValueError(f"the evaluation at {_show(last.point, names)} has a non-finite mean_vx or sem: "
                         "run the members longer (more --average-steps)")
    e, jac_e, separated = _exact(last, len(names))
    loss = float((np.sum(w * r * r) + np.sum(e * e)) / (len(r) + len(e)))
    exact = np.any(jac_e != 0.0, axis=0)
    here = np.asarray([last.point[n] for n in names], float)
    clip = lambda p: np.clip(p, low, high)
    steady = bool(np.all(last.steady))
    unsteady = "" if steady else "; not steady: " + next(x for x in last.reasons if x)
    if not separated:
        unsteady += "; the impact rows' collisions did not all end within the simulated time"
    unknown = dict.fromkeys(names, False)
    recent = evaluations[-memory:]
    points = np.asarray([[ev.point[n] for n in names] for ev in recent], float)  # (m, P)
    spread = np.mean((points - points.mean(axis=0)) ** 2, axis=0) / probe ** 2  # in probes^2
    measured = ~exact | (spread >= VARIED_FRACTION ** 2)  # the parameters the flow planes span
    scaled = (points - points.mean(axis=0))[:, measured] / probe[measured]
    if len(recent) < measured.sum() + 1 or np.linalg.matrix_rank(scaled) < measured.sum():
        free = np.flatnonzero(~exact) if not exact.all() else np.arange(len(names))
        k = int(free[np.argmin(spread[free])])
        direction = 1.0 if np.sum(w * r * (1.0 if signs is None else np.asarray(signs, float))) >= 0 else -1.0
        nxt = here.copy()
        nxt[k] = clip(here + direction * probe)[k]
        if nxt[k] == here[k]:
            nxt[k] = clip(here - direction * probe)[k]
        change = nxt - here
        exact_move, _ = _cap(_exact_step(e, jac_e, exact, change), max_step)
        nxt = clip(nxt + exact_move)
        n, m = names[k], len(recent)
        why = (f"dV/d{n} not measured yet: {n} has not varied in the last {m} evaluation(s)" if spread[k] == 0 else
               f"dV/d{n} not measurable: the last {m} evaluations do not vary {n} independently of the others")
        if exact.any():
            why += f"; {', '.join(names[j] for j in np.flatnonzero(exact))} stepped by the impact rows alone"
        return Proposal(dict(zip(names, nxt.tolist())), loss, None, None, None, None, unknown, False,
                        f"{why} (a probe step follows){unsteady}")
    v = np.stack([ev.mean_vx for ev in recent])            # (m, n)
    err = np.stack([ev.sem for ev in recent])
    jac = np.zeros((len(r), len(names)))
    jac_var = np.full((len(r), len(names)), np.inf)
    jac[:, measured], jac_var[:, measured] = _planes(points[:, measured], v, err)  # (n, P) each
    pooled_w = 1.0 / jac_var
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(measured, np.sum(pooled_w * jac, axis=0) / np.sum(pooled_w, axis=0), np.nan)
        slope_error = np.where(measured, 1.0 / np.sqrt(np.sum(pooled_w, axis=0)), np.nan)
    resolved = measured & (np.abs(slope) > 2.0 * slope_error)
    jac = np.where(exact & ~resolved, 0.0, jac)  # an exact parameter's unresolved flow slopes: the rows alone set it
    info = jac.T @ (w[:, None] * jac) + jac_e.T @ jac_e  # (P, P)
    g = jac.T @ (w * r) + jac_e.T @ e
    diag = np.sqrt(np.maximum(np.diag(info), 0.0))
    unit = np.where(diag > 0, 1.0 / np.where(diag > 0, diag, 1.0), 0.0)
    corr = np.linalg.eigvalsh(info * np.outer(unit, unit))  # F scaled to unit diagonal: free of units
    unseen = int(np.sum(corr <= SPAN_RTOL * max(corr.max(), 0.0)))
    lam, vec = np.linalg.eigh(info * np.outer(probe, probe))  # ascending; the step's metric: probes
    keep = np.arange(len(names)) >= unseen
    step = probe * (-vec[:, keep] @ ((vec[:, keep].T @ (probe * g)) / lam[keep]))
    if keep.all():
        cov = np.linalg.inv(info)
        cov = cov + cov @ _pile_excess(last, jac, w) @ cov
        sigma_p = np.sqrt(np.diag(cov))
        inflation = np.diag(info) * np.diag(cov)
    else:  # (almost) no information along some direction: its combination is not moved
        sigma_p = np.full(len(names), np.inf)
        inflation = np.full(len(names), np.inf)
    fixed = np.zeros(len(names), bool)
    if exact.any():
        info_e = jac_e[:, exact].T @ jac_e[:, exact]
        with np.errstate(divide="ignore", invalid="ignore"):
            log_std = np.sqrt(np.maximum(np.diag(np.linalg.pinv(info_e)), 0.0)) / np.abs(here[exact])
        rank_ok = np.linalg.matrix_rank(info_e) == exact.sum()
        fixed[exact] = rank_ok & (log_std <= EXACT_LOG_STD)
    separable = inflation <= MAX_VARIANCE_INFLATION
    identifiable = (resolved | fixed) & separable
    capped, largest = _cap(step, max_step)
    nxt = clip(here + capped)
    reasons = []
    for k, n in enumerate(names):
        if resolved[k] or fixed[k]:
            continue
        if not exact[k]:
            reasons.append(f"dV/d{n} not resolved: pooled slope {slope[k]:.3g} +- {slope_error[k]:.2g} d/tau per "
                           f"unit {n} (needs more than 2 errors: wider steps or longer averaging)")
        else:
            reasons.append(f"{n} not fixed by the impact rows (standard error of ln {n} above {EXACT_LOG_STD:g}) "
                           "nor resolved by the flows")
    alike = [k for k in range(len(names)) if (resolved[k] or fixed[k]) and not separable[k]]
    if alike:
        reasons.append(f"{', '.join(names[k] for k in alike)} not told apart from the other fitted coefficients: "
                       f"variance inflated {', '.join(f'{inflation[k]:.3g}' for k in alike)}-fold by their "
                       f"correlation (at most {MAX_VARIANCE_INFLATION:g}; targets at more heights and angles "
                       "separate them)")
    within = np.abs(step) <= sigma_p
    for k, n in enumerate(names):
        if identifiable.all() and not within[k]:
            reasons.append(f"the next step {step[k]:+.3g} of {n} is larger than its error {sigma_p[k]:.2g}"
                           + (f" (capped at {max_step[k]:g})" if largest > 1.0 else "")
                           + (f"; {n} held at its bound {nxt[k]:g}" if nxt[k] == here[k] else ""))
    if not reasons:
        reasons = [f"the next step of {n} {step[k]:+.3g} is within its error {sigma_p[k]:.2g}; "
                   + (f"dV/d{n} = {slope[k]:.3g} +- {slope_error[k]:.2g} d/tau per unit {n}" if resolved[k] else
                      f"{n} fixed by the impact rows")
                   for k, n in enumerate(names)]
    converged = steady and separated and bool(identifiable.all()) and bool(within.all())
    as_dict = lambda a: dict(zip(names, (float(x) if np.isfinite(x) else None for x in a)))
    sigma_dict = dict(zip(names, (float(x) for x in sigma_p)))
    return Proposal(dict(zip(names, (float(x) for x in nxt))), loss, dict(zip(names, (float(x) for x in step))),
                    sigma_dict, as_dict(slope), as_dict(slope_error),
                    {n: bool(x) for n, x in zip(names, identifiable)}, converged, "; ".join(reasons) + unsteady)


def _show(point, names):
    return ", ".join(f"{n} = {point[n]:g}" for n in names)


def fit(model, start: dict, target_vx, sigma=None, *, max_iterations=8, history=(), checkpoint=None,
        progress=None, exact=None, **step_options):
    """Evaluates `model` (a `chutes.ChuteModel`, or anything with `evaluate(point)`) from
    the point `start` (name -> value: the fitted parameters) until `secant_step` says
    converged or `max_iterations` evaluations are done. `exact(point) -> dict`: the exact
    rows at a point (`Evaluation.exact`), attached to each evaluation; `history`:
    evaluations of an interrupted fit (continued from its proposal); `checkpoint(evaluations,
    proposal)` is called after every evaluation, `progress` with each evaluation and
    proposal. Returns (evaluations, last proposal)."""
    step_options = dict(step_options, names=tuple(start))
    evaluations = list(history)
    proposal = secant_step(evaluations, target_vx, sigma, **step_options) if evaluations else None
    point = dict(start) if proposal is None else proposal.next_point
    while len(evaluations) < max_iterations and not (proposal is not None and proposal.converged):
        ev = model.evaluate(point)
        evaluations.append(ev if exact is None else dataclasses.replace(ev, exact=exact(point)))
        proposal = secant_step(evaluations, target_vx, sigma, **step_options)
        if checkpoint is not None:
            checkpoint(evaluations, proposal)
        if progress is not None:
            progress(len(evaluations), evaluations[-1], proposal)
        point = proposal.next_point
    return evaluations, proposal
