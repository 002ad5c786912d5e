"""A derivative-free fit of friction mu to flow-rule targets: Gauss-Newton steps on
secant slopes of the simulated V(mu), each iteration one ensemble evaluation.

No gradient estimator of steady V has passed its validation against paired finite
differences (README, "Measured: gradients of steady chute flow"), so the slopes here come
from the evaluations themselves: for every target the weighted least-squares slope
b_t = dV_t/dmu through the last `memory` evaluations (two: the secant), weights
1/sem^2. With w_t = 1/(sigma_t^2 + sem_t^2) (sigma_t the data's error, 0 when not
given; sem_t the prediction's) and residuals r_t = V_t(mu_k) - V_t^data,

    loss = mean_t w_t r_t^2,
    step = -sum_t w_t b_t r_t / sum_t w_t b_t^2,   sigma_mu = 1 / sqrt(sum_t w_t b_t^2)

(the Gauss-Newton step of the loss, and mu's standard error from the errors of data and
prediction). The first evaluation has no slope: the first step is +-`probe`, towards
more friction where the layers flow too fast (a rougher contact slows a chute: dV/dmu
< 0 at every point measured). Steps are capped at `max_step` and mu kept in `bounds`.

"converged" (`Proposal.converged`), on this evidence at the last evaluation:
1. every target's members flowed steadily (`jaxdem.analysis.steady_flow`);
2. the slope is resolved: the pooled slope (inverse-variance mean of the b_t) is
   nonzero by more than 2 of its standard errors (the b_t's errors from the
   predictions' sem); this is also `identifiable`;
3. the next Gauss-Newton step is within sigma_mu: the last mu agrees with the best
   estimate the data and predictions allow.
The fitted mu is the last evaluated one (whose predictions are reported).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class Proposal:
    """What the evaluations so far say: the next mu, the loss at the last one, the
    Gauss-Newton step (None before a slope exists), sigma_mu, the pooled slope and its
    error (d/tau per unit mu), and the verdict with its reason."""

    next_mu: float
    loss: float
    step: Optional[float]
    sigma_mu: Optional[float]
    slope: Optional[float]
    slope_error: Optional[float]
    identifiable: bool
    converged: bool
    reason: str


def _weights(ev, sigma):
    s2 = np.zeros_like(ev.sem) if sigma is None else np.nan_to_num(np.asarray(sigma, float)) ** 2
    return 1.0 / (s2 + ev.sem ** 2)


def secant_step(evaluations, target_vx, sigma=None, *, probe=0.1, max_step=0.2, bounds=(0.02, 2.0),
                memory=3) -> Proposal:
    """The next mu after `evaluations` (a list of `chutes.Evaluation`, oldest first) for
    target velocities `target_vx` (n,) with errors `sigma` (n,) or None (module text)."""
    last = evaluations[-1]
    w = _weights(last, sigma)
    r = last.mean_vx - np.asarray(target_vx, float)
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(r)):
        raise ValueError(f"the evaluation at mu = {last.mu:g} has a non-finite mean_vx or sem: "
                         "run the members longer (more --average-steps)")
    loss = float(np.mean(w * r * r))
    clip = lambda mu: float(np.clip(mu, *bounds))
    steady = bool(np.all(last.steady))
    unsteady = "" if steady else "; not steady: " + next(x for x in last.reasons if x)
    recent = evaluations[-memory:]
    mus = np.asarray([e.mu for e in recent])
    spread = np.sum((mus - mus.mean()) ** 2)
    if len(recent) < 2 or spread == 0:
        direction = 1.0 if np.sum(w * r) >= 0 else -1.0
        nxt = clip(last.mu + direction * probe)
        if nxt == last.mu:
            nxt = clip(last.mu - direction * probe)
        why = "one evaluation: dV/dmu not measured yet" if len(recent) < 2 else \
            f"the last {len(recent)} evaluations share mu = {last.mu:g}: dV/dmu not measurable"
        return Proposal(nxt, loss, None, None, None, None, False, False, f"{why} (a probe step follows){unsteady}")
    v = np.stack([e.mean_vx for e in recent])          # (m, n)
    e2 = np.stack([e.sem for e in recent]) ** 2
    a = 1.0 / e2                                        # per-point weights of each target's line
    mbar = np.sum(a * mus[:, None], axis=0) / np.sum(a, axis=0)
    sxx = np.sum(a * (mus[:, None] - mbar) ** 2, axis=0)
    b = np.sum(a * (mus[:, None] - mbar) * v, axis=0) / sxx
    b_error = 1.0 / np.sqrt(sxx)
    pooled_w = 1.0 / b_error ** 2
    slope = float(np.sum(pooled_w * b) / np.sum(pooled_w))
    slope_error = float(1.0 / np.sqrt(np.sum(pooled_w)))
    identifiable = abs(slope) > 2.0 * slope_error
    curvature = float(np.sum(w * b * b))
    step = float(-np.sum(w * b * r) / curvature)
    sigma_mu = float(1.0 / np.sqrt(curvature))
    capped = float(np.clip(step, -max_step, max_step))
    nxt = clip(last.mu + capped)
    if not identifiable:
        reason = (f"dV/dmu not resolved: pooled slope {slope:.3g} +- {slope_error:.2g} d/tau per unit mu "
                  "(needs more than 2 errors: wider mu steps or longer averaging)")
    elif abs(step) > sigma_mu:
        reason = (f"the next step {step:+.3g} is larger than mu's error {sigma_mu:.2g}"
                  + (f" (capped at {max_step:g})" if capped != step else "")
                  + (f"; mu held at its bound {nxt:g}" if nxt == last.mu else ""))
    else:
        reason = (f"the next step {step:+.3g} is within mu's error {sigma_mu:.2g}; dV/dmu = {slope:.3g} +- "
                  f"{slope_error:.2g} d/tau per unit mu")
    converged = steady and identifiable and abs(step) <= sigma_mu
    return Proposal(nxt, loss, step, sigma_mu, slope, slope_error, identifiable, converged, reason + unsteady)


def fit_mu(model, mu0: float, target_vx, sigma=None, *, max_iterations=8, history=(), checkpoint=None,
           progress=None, **step_options):
    """Evaluates `model` (a `chutes.ChuteModel`, or anything with `evaluate(mu)`) from
    mu0 until `secant_step` says converged or `max_iterations` evaluations are done.
    `history`: evaluations of an interrupted fit (continued from its proposal);
    `checkpoint(evaluations, proposal)` is called after every evaluation, `progress`
    with each evaluation and proposal. Returns (evaluations, last proposal)."""
    evaluations = list(history)
    proposal = secant_step(evaluations, target_vx, sigma, **step_options) if evaluations else None
    mu = mu0 if proposal is None else proposal.next_mu
    while len(evaluations) < max_iterations and not (proposal is not None and proposal.converged):
        evaluations.append(model.evaluate(mu))
        proposal = secant_step(evaluations, target_vx, sigma, **step_options)
        if checkpoint is not None:
            checkpoint(evaluations, proposal)
        if progress is not None:
            progress(len(evaluations), evaluations[-1], proposal)
        mu = proposal.next_mu
    return evaluations, proposal
