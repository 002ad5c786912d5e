"""A derivative-free fit of contact coefficients (friction mu, rolling friction mu_roll,
or both) to flow-rule targets: Gauss-Newton steps on secant slopes of the simulated
V(p), each iteration one ensemble evaluation.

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
Until the evaluations span every fitted direction the next step is a probe of +-`probe`
along the least-varied parameter, towards more resistance where the layers flow too
fast (rougher contacts slow a chute: dV/dmu < 0 at every point measured). A step is
scaled down as a whole until no component exceeds `max_step`; each parameter is kept in
`bounds`. Directions along which F holds less than SPAN_RTOL of its largest eigenvalue
(a combination of coefficients the targets do not see) are not stepped along: the step
is F's pseudo-inverse over the others.

Stated criteria, on the evidence at the last evaluation:
- identifiable (per parameter): its pooled slope (the inverse-variance mean over targets
  of dV_t/dp, errors from the planes' covariances) is nonzero by more than 2 of its
  standard errors, and its variance is inflated at most MAX_VARIANCE_INFLATION-fold by its
  correlation with the other fitted parameters (F_kk (F^-1)_kk: 1 for one parameter; the
  usual collinearity bound of regression): the data tell it apart from the others.
- converged: every target's members flowed steadily (`jaxdem.analysis.steady_flow`), every
  fitted parameter is identifiable, and every component of the next Gauss-Newton step is
  within that parameter's standard error: the last point agrees with the best estimate
  the data and predictions allow.
The fitted values are the last evaluated point's (whose predictions are reported).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

MAX_VARIANCE_INFLATION = 10.0
SPAN_RTOL = 1e-4  # information (eigenvalue of F) below this fraction of the largest: a direction not stepped along


@dataclasses.dataclass(frozen=True)
class Proposal:
    """What the evaluations so far say: the next point (name -> value), the loss at the
    last one, the Gauss-Newton step, each parameter's standard error, pooled slope and
    slope error (d/tau per unit; these four None before every direction is spanned),
    identifiable per name, and the verdict with its reason."""

    next_point: dict
    loss: float
    step: Optional[dict]
    sigma: Optional[dict]
    slope: Optional[dict]
    slope_error: Optional[dict]
    identifiable: dict
    converged: bool
    reason: str


def _weights(ev, sigma):
    s2 = np.zeros_like(ev.sem) if sigma is None else np.nan_to_num(np.asarray(sigma, float)) ** 2
    return 1.0 / (s2 + ev.sem ** 2)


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


def secant_step(evaluations, target_vx, sigma=None, *, names=("mu",), probe=0.1, max_step=0.2, bounds=(0.02, 2.0),
                memory=None) -> Proposal:
    """The next point after `evaluations` (a list of `chutes.Evaluation`, oldest first, each
    with a `point` dict holding `names`) for target velocities `target_vx` (n,) with errors
    `sigma` (n,) or None (module text); `bounds` apply to every fitted parameter."""
    names = tuple(names)
    memory = len(names) + 2 if memory is None else memory
    last = evaluations[-1]
    w = _weights(last, sigma)
    r = last.mean_vx - np.asarray(target_vx, float)
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(r)):
        raise ValueError(f"the evaluation at {_show(last.point, names)} has a non-finite mean_vx or sem: "
                         "run the members longer (more --average-steps)")
    loss = float(np.mean(w * r * r))
    here = np.asarray([last.point[n] for n in names], float)
    clip = lambda p: np.clip(p, *bounds)
    steady = bool(np.all(last.steady))
    unsteady = "" if steady else "; not steady: " + next(x for x in last.reasons if x)
    unknown = dict.fromkeys(names, False)
    recent = evaluations[-memory:]
    points = np.asarray([[e.point[n] for n in names] for e in recent], float)  # (m, P)
    spread = np.sum((points - points.mean(axis=0)) ** 2, axis=0)
    if len(recent) < len(names) + 1 or np.linalg.matrix_rank(points - points.mean(axis=0)) < len(names):
        k = int(np.argmin(spread))
        direction = 1.0 if np.sum(w * r) >= 0 else -1.0
        nxt = here.copy()
        nxt[k] = clip(here[k] + direction * probe)
        if nxt[k] == here[k]:
            nxt[k] = clip(here[k] - direction * probe)
        n, m = names[k], len(recent)
        why = (f"dV/d{n} not measured yet: {n} has not varied in the last {m} evaluation(s)" if spread[k] == 0 else
               f"dV/d{n} not measurable: the last {m} evaluations do not vary {n} independently of the others")
        return Proposal(dict(zip(names, nxt.tolist())), loss, None, None, None, None, unknown, False,
                        f"{why} (a probe step follows){unsteady}")
    v = np.stack([e.mean_vx for e in recent])            # (m, n)
    e = np.stack([e.sem for e in recent])
    jac, jac_var = _planes(points, v, e)                  # (n, P) each
    pooled_w = 1.0 / jac_var
    slope = np.sum(pooled_w * jac, axis=0) / np.sum(pooled_w, axis=0)
    slope_error = 1.0 / np.sqrt(np.sum(pooled_w, axis=0))
    info = jac.T @ (w[:, None] * jac)                     # (P, P)
    lam, vec = np.linalg.eigh(info)
    keep = lam > SPAN_RTOL * max(lam.max(), 0.0)
    g = jac.T @ (w * r)
    step = -vec[:, keep] @ ((vec[:, keep].T @ g) / lam[keep])
    if keep.all():
        cov = np.linalg.inv(info)
        sigma_p = np.sqrt(np.diag(cov))
        inflation = np.diag(info) * np.diag(cov)
    else:  # (almost) no information along some direction: its combination is not moved
        sigma_p = np.full(len(names), np.inf)
        inflation = np.full(len(names), np.inf)
    resolved = np.abs(slope) > 2.0 * slope_error
    separable = inflation <= MAX_VARIANCE_INFLATION
    identifiable = resolved & separable
    largest = np.max(np.abs(step)) / max_step
    capped = step / largest if largest > 1.0 else step
    nxt = clip(here + capped)
    reasons = [f"dV/d{n} not resolved: pooled slope {slope[k]:.3g} +- {slope_error[k]:.2g} d/tau per unit {n} "
               "(needs more than 2 errors: wider steps or longer averaging)" for k, n in enumerate(names)
               if not resolved[k]]
    alike = [k for k in range(len(names)) if resolved[k] and not separable[k]]
    if alike:
        reasons.append(f"{', '.join(names[k] for k in alike)} not told apart from the other fitted coefficients: "
                       f"variance inflated {', '.join(f'{inflation[k]:.3g}' for k in alike)}-fold by their "
                       f"correlation (at most {MAX_VARIANCE_INFLATION:g}; targets at more heights and angles "
                       "separate them)")
    within = np.abs(step) <= sigma_p
    for k, n in enumerate(names):
        if identifiable.all() and not within[k]:
            reasons.append(f"the next step {step[k]:+.3g} of {n} is larger than its error {sigma_p[k]:.2g}"
                           + (f" (capped at {max_step:g})" if largest > 1.0 else "")
                           + (f"; {n} held at its bound {nxt[k]:g}" if nxt[k] == here[k] else ""))
    if not reasons:
        reasons = [f"the next step of {n} {step[k]:+.3g} is within its error {sigma_p[k]:.2g}; dV/d{n} = "
                   f"{slope[k]:.3g} +- {slope_error[k]:.2g} d/tau per unit {n}" for k, n in enumerate(names)]
    converged = steady and bool(identifiable.all()) and bool(within.all())
    as_dict = lambda a: dict(zip(names, (float(x) for x in a)))
    return Proposal(as_dict(nxt), loss, as_dict(step), as_dict(sigma_p), as_dict(slope), as_dict(slope_error),
                    {n: bool(x) for n, x in zip(names, identifiable)}, converged, "; ".join(reasons) + unsteady)


def _show(point, names):
    return ", ".join(f"{n} = {point[n]:g}" for n in names)


def fit(model, start: dict, target_vx, sigma=None, *, max_iterations=8, history=(), checkpoint=None,
        progress=None, **step_options):
    """Evaluates `model` (a `chutes.ChuteModel`, or anything with `evaluate(point)`) from
    the point `start` (name -> value: the fitted parameters) until `secant_step` says
    converged or `max_iterations` evaluations are done. `history`: evaluations of an
    interrupted fit (continued from its proposal); `checkpoint(evaluations, proposal)` is
    called after every evaluation, `progress` with each evaluation and proposal. Returns
    (evaluations, last proposal)."""
    step_options = dict(step_options, names=tuple(start))
    evaluations = list(history)
    proposal = secant_step(evaluations, target_vx, sigma, **step_options) if evaluations else None
    point = dict(start) if proposal is None else proposal.next_point
    while len(evaluations) < max_iterations and not (proposal is not None and proposal.converged):
        evaluations.append(model.evaluate(point))
        proposal = secant_step(evaluations, target_vx, sigma, **step_options)
        if checkpoint is not None:
            checkpoint(evaluations, proposal)
        if progress is not None:
            progress(len(evaluations), evaluations[-1], proposal)
        point = proposal.next_point
    return evaluations, proposal
