"""Pouliquen's flow rule for steady flow down a rough incline, fitted to (theta, h, V)
measurements and, optionally, h_stop(theta) measurements.

Pouliquen (1999), in the form Silbert et al. (2003) used for DEM chutes:

    Fr = V / sqrt(g h cos theta) = beta h / h_stop(theta),
    h_stop(theta) = A d (tan theta_2 - tan theta) / (tan theta - tan theta_1),

theta_1 < theta < theta_2 (no steady flow outside: below theta_1 every layer stops,
above theta_2 none does), beta ~ 0.14 for glass beads. V is the depth-averaged velocity
of a layer of thickness h (d/tau with g = 1, d = 1: the chute's `mean_vx`).
"""
from __future__ import annotations

import numpy as np

IDENTIFIABLE_COND = 1e6  # largest / smallest singular value of the weighted Jacobian, at most


def h_stop(theta_deg, A, theta1_deg, theta2_deg, d=1.0):
    """h_stop(theta) (d) of the flow rule (module docstring); inf at or below theta_1, 0 at
    or above theta_2."""
    t = np.tan(np.radians(np.asarray(theta_deg, float)))
    t1, t2 = np.tan(np.radians(theta1_deg)), np.tan(np.radians(theta2_deg))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(t <= t1, np.inf, np.where(t >= t2, 0.0, A * d * (t2 - t) / (t - t1)))


def froude(V, h, theta_deg, g=1.0):
    """Fr = V / sqrt(g h cos theta)."""
    return np.asarray(V, float) / np.sqrt(g * np.asarray(h, float) * np.cos(np.radians(np.asarray(theta_deg, float))))


def _unpack(q, lo, hi):
    """Unconstrained q -> (beta, A, tan theta_1, tan theta_2) with beta, A > 0 and
    tan theta_1 < tan(lo) <= tan(hi) < tan theta_2 (every measured angle inside)."""
    return np.exp(q[0]), np.exp(q[1]), np.tan(np.radians(lo)) - np.exp(q[2]), np.tan(np.radians(hi)) + np.exp(q[3])


def flow_rule_fit(theta_deg, h, V, V_sigma=None, stop_theta_deg=None, stop_h=None, stop_sigma=None, d=1.0,
                  g=1.0, max_iterations=200) -> dict:
    """Least-squares fit of beta, A, theta_1, theta_2 (module docstring).

    Residuals are logarithmic: log Fr_model - log Fr for each flowing layer and log
    h_stop model - log h_stop for each h_stop row, divided by the relative errors where
    given (V_sigma / V, stop_sigma / h_stop), else unweighted. Levenberg-Marquardt with a
    finite-difference Jacobian in the unconstrained coordinates of `_unpack`.
    Identifiable (the label): at least one degree of freedom and the weighted Jacobian's
    condition number at most IDENTIFIABLE_COND; without h_stop rows beta and A enter only
    as beta / A, and the fit is reported not identifiable.

    Args:
      theta_deg, h, V: (M,) flowing layers: angle (deg), thickness (d), depth-averaged
        velocity (d/tau), all V > 0.  V_sigma: (M,) standard errors of V, or None.
      stop_theta_deg, stop_h, stop_sigma: (K,) h_stop measurements, or None.
    Returns dict: beta, A, theta1, theta2 (deg), their standard errors (*_err, from the
      Jacobian, scaled by the reduced chi^2 where that exceeds 1; None when not
      identifiable), chi2_dof, identifiable and identifiable_reason, predicted_froude
      (M,), predicted_h_stop (K,), points, iterations.
    """
    th, hh, vv = (np.atleast_1d(np.asarray(a, float)) for a in (theta_deg, h, V))
    if not (th.shape == hh.shape == vv.shape and th.ndim == 1 and len(th) >= 1):
        raise ValueError(f"theta_deg, h and V must be 1-d of one length >= 1, got {th.shape}, {hh.shape}, {vv.shape}")
    st = np.zeros(0) if stop_theta_deg is None else np.atleast_1d(np.asarray(stop_theta_deg, float))
    sh = np.zeros(0) if stop_h is None else np.atleast_1d(np.asarray(stop_h, float))
    if st.shape != sh.shape:
        raise ValueError(f"stop_theta_deg and stop_h must have one length, got {st.shape} and {sh.shape}")
    for name, a in (("theta_deg", th), ("stop_theta_deg", st)):
        if not np.all((a > 0) & (a < 90)):
            raise ValueError(f"{name} must be in (0, 90) degrees, got {a.tolist()}")
    for name, a in (("h", hh), ("V", vv), ("stop_h", sh)):
        if not np.all(np.isfinite(a) & (a > 0)):
            raise ValueError(f"{name} must be finite and > 0, got {a.tolist()}")
    w_flow = np.ones_like(vv) if V_sigma is None else vv / np.asarray(V_sigma, float)
    w_stop = np.ones_like(sh) if stop_sigma is None else sh / np.asarray(stop_sigma, float)
    if not (np.all(np.isfinite(w_flow) & (w_flow > 0)) and np.all(np.isfinite(w_stop) & (w_stop > 0))):
        raise ValueError("V_sigma and stop_sigma must be finite and > 0")
    fr = froude(vv, hh, th, g)
    angles = np.concatenate([th, st])
    lo, hi = angles.min(), angles.max()
    t, ts = np.tan(np.radians(th)), np.tan(np.radians(st))

    def residuals(q):
        beta, A, t1, t2 = _unpack(q, lo, hi)
        hs_flow = A * d * (t2 - t) / (t - t1)
        r = [(np.log(beta * hh / hs_flow) - np.log(fr)) * w_flow]
        if len(st):
            r.append((np.log(A * d * (t2 - ts) / (ts - t1)) - np.log(sh)) * w_stop)
        return np.concatenate(r)

    def jacobian(q, eps=1e-7):
        r0 = residuals(q)
        return np.stack([(residuals(q + eps * e) - r0) / eps for e in np.eye(4)], 1)

    # start: theta_1 2 deg below the lowest angle, theta_2 5 above the highest, A = 1 d, beta from the mean
    q = np.array([0.0, 0.0, np.log(np.tan(np.radians(lo)) - np.tan(np.radians(max(lo - 2.0, 0.5)))),
                  np.log(np.tan(np.radians(min(hi + 5.0, 89.0))) - np.tan(np.radians(hi)))])
    q[0] = np.mean(np.log(fr) - np.log(hh / _h_flow(q, lo, hi, t, d)))
    lam, cost, iterations = 1e-3, np.sum(residuals(q) ** 2), 0
    while iterations < max_iterations:
        iterations += 1
        J, r = jacobian(q), residuals(q)
        JtJ = J.T @ J
        step = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), -J.T @ r)
        new = np.sum(residuals(q + step) ** 2)
        if new < cost:
            q, lam, improved = q + step, lam / 3, cost - new
            cost = new
            if improved < 1e-14 * (1 + cost):
                break
        else:
            lam *= 4
            if lam > 1e12:
                break
    J, r = jacobian(q), residuals(q)
    dof = len(r) - 4
    sv = np.linalg.svd(J, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    identifiable = dof >= 1 and cond <= IDENTIFIABLE_COND
    reason = ("" if identifiable else
              f"{len(r)} residuals for 4 parameters: no degree of freedom" if dof < 1 else
              "beta and A enter only as beta / A without h_stop rows" if not len(st) else
              f"the weighted Jacobian's condition number {cond:.3g} exceeds {IDENTIFIABLE_COND:g}")
    chi2_dof = float(cost / dof) if dof >= 1 else float("nan")
    beta, A, t1, t2 = _unpack(q, lo, hi)
    out = dict(beta=float(beta), A=float(A), theta1=float(np.degrees(np.arctan(t1))),
               theta2=float(np.degrees(np.arctan(t2))), chi2_dof=chi2_dof, identifiable=bool(identifiable),
               identifiable_reason=reason, points=len(r), iterations=iterations,
               predicted_froude=(beta * hh / _h_flow(q, lo, hi, t, d)).tolist(),
               predicted_h_stop=(A * d * (t2 - ts) / (ts - t1)).tolist())
    errors = dict.fromkeys(("beta_err", "A_err", "theta1_err", "theta2_err"))
    if identifiable:
        cov = np.linalg.inv(J.T @ J) * max(chi2_dof, 1.0)
        # d(beta, A, theta_1, theta_2)/dq: exp, exp, and the angles through arctan of tan(lo/hi) -/+ exp
        grad = np.diag([beta, A, -np.exp(q[2]) / (1 + t1 * t1) * 180 / np.pi,
                        np.exp(q[3]) / (1 + t2 * t2) * 180 / np.pi])
        sd = np.sqrt(np.diag(grad @ cov @ grad.T))
        errors = dict(zip(errors, map(float, sd)))
    out.update(errors)
    return out


def _h_flow(q, lo, hi, t, d):
    _, A, t1, t2 = _unpack(q, lo, hi)
    return A * d * (t2 - t) / (t - t1)
