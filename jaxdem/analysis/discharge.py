"""Discharge of a silo or hopper: the rate from a cumulative count, and the Beverloo fit.

Beverloo, Leniger and van de Velde (1961): the mass flow rate through a circular orifice
of diameter D is independent of the fill height and

    W = C rho_b sqrt(g) (D - k d)^(5/2),

rho_b the bulk density (packing fraction x grain density), d the grain diameter; C is
about 0.58 and k 1.3-2.9 in experiments.
"""
from __future__ import annotations

import numpy as np


def rate_window_start(time, cumulative, transient: float = 0.2) -> float:
    """Where `discharge_rate` starts measuring: after the last sample before the first
    increase of the cumulative series, plus the `transient` fraction of the rest."""
    t, c = np.asarray(time, float), np.asarray(cumulative, float)
    grew = np.flatnonzero(c > c[0])
    start = t[max(grew[0] - 1, 0)] if len(grew) else t[0]
    return float(start + transient * (t[-1] - start))


def discharge_rate(time, cumulative, transient: float = 0.2, blocks: int = 8):
    """Mean rate of a cumulative series (grains, or mass, per unit time) and its standard
    error.

    Skipped: the time before the first increase (the flow reaching the counter) and the
    first `transient` fraction of the rest (the flow establishing; `rate_window_start`). The rest is cut into `blocks`
    blocks of equal length in samples, each block's rate is its increase over its
    duration, the rate is the total increase over the total duration (the length-weighted
    mean of the block rates) and the error is the block rates' standard deviation over
    sqrt(blocks) (blocks taken as independent: each must be long against the time over
    which the rate is correlated). NaN rate if fewer than 2 samples per block.

    Args:
      time: (T,) increasing times at the samples.  cumulative: (T,) non-decreasing.
    Returns: (rate, standard error).
    """
    t, c = np.asarray(time, float), np.asarray(cumulative, float)
    if t.shape != c.shape or t.ndim != 1:
        raise ValueError(f"time and cumulative must be 1-d of one length, got {t.shape} and {c.shape}")
    if not 0.0 <= transient < 1.0:
        raise ValueError(f"transient must be in [0, 1), got {transient}")
    if int(blocks) != blocks or blocks < 2:
        raise ValueError(f"blocks must be a whole number >= 2, got {blocks}")
    keep = t >= rate_window_start(t, c, transient) if len(t) else np.zeros(0, bool)
    t, c = t[keep], c[keep]
    if len(t) < 2 * blocks:
        return float("nan"), float("nan")
    edges = np.linspace(0, len(t) - 1, blocks + 1).round().astype(int)
    block = np.diff(c[edges]) / np.diff(t[edges])
    rate = float((c[-1] - c[0]) / (t[-1] - t[0]))
    return rate, float(np.std(block, ddof=1) / np.sqrt(blocks))


def clogged(time, cumulative, window: float):
    """The clogging label: True when nothing left during the last `window` of the series
    (an arch over the orifice), False when something did, None when the series is
    shorter than 2 `window` (too short to tell a clog from a flow still reaching the
    counter)."""
    t, c = np.asarray(time, float), np.asarray(cumulative, float)
    if not window > 0:
        raise ValueError(f"window must be > 0, got {window}")
    if len(t) < 2 or t[-1] - t[0] < 2 * window:
        return None
    before = np.flatnonzero(t <= t[-1] - window)
    return bool(c[-1] == c[before[-1]])


def beverloo_fit(orifice, rate, rate_sem, rho_b: float, g: float = 1.0, d: float = 1.0) -> dict:
    """Fits C and k of the Beverloo law (module docstring) to mass rates W(D).

    The law is linear in W^(2/5) = a (D - k d), a = (C rho_b sqrt(g))^(2/5): a weighted
    straight-line fit of W^(2/5) against D (weights from rate_sem, propagated:
    sigma(W^(2/5)) = (2/5) W^(-3/5) sigma_W) gives a and b = -a k d, hence
    C = a^(5/2) / (rho_b sqrt(g)) and k = -b / (a d), with standard errors propagated
    from the fit's covariance (scaled by the reduced chi^2 where that exceeds 1, with
    more points than parameters).

    Args:
      orifice: (M,) orifice diameters D (d), M >= 2 distinct.  rate, rate_sem: (M,) mass
        rates W > 0 (m/tau) and their standard errors (> 0).
      rho_b: bulk density (m/d^3).  g: gravity (mg/m = d/tau^2).  d: grain diameter (d).
    Returns: dict C, C_err, k, k_err, chi2_dof (NaN for M = 2), points.
    """
    D, W, s = (np.asarray(a, float) for a in (orifice, rate, rate_sem))
    if not (D.shape == W.shape == s.shape and D.ndim == 1):
        raise ValueError(f"orifice, rate and rate_sem must be 1-d of one length, got {D.shape}, {W.shape}, {s.shape}")
    if len(np.unique(D)) < 2:
        raise ValueError(f"the Beverloo fit needs at least 2 distinct orifice diameters, got {D.tolist()}")
    if not (np.all(np.isfinite(W)) and np.all(W > 0)):
        raise ValueError(f"rates must be finite and > 0, got {W.tolist()}")
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"rate_sem must be finite and > 0, got {s.tolist()}")
    if not rho_b > 0 or not g > 0 or not d > 0:
        raise ValueError(f"rho_b, g and d must be > 0, got {rho_b}, {g}, {d}")
    y, sy = W ** 0.4, 0.4 * W ** -0.6 * s
    X = np.stack([D, np.ones_like(D)], 1) / sy[:, None]
    cov = np.linalg.inv(X.T @ X)
    a, b = cov @ (X.T @ (y / sy))
    dof = len(D) - 2
    chi2_dof = float(np.sum(((y - a * D - b) / sy) ** 2) / dof) if dof > 0 else float("nan")
    if dof > 0:
        cov = cov * max(chi2_dof, 1.0)
    if not a > 0:
        raise ValueError(f"the rates do not grow with the orifice diameter (slope of W^(2/5) = {a:.3g})")
    C = a ** 2.5 / (rho_b * np.sqrt(g))
    k = -b / (a * d)
    # gradients of C(a) and k(a, b) for the propagation
    dC = np.array([2.5 * a ** 1.5 / (rho_b * np.sqrt(g)), 0.0])
    dk = np.array([b / (a * a * d), -1.0 / (a * d)])
    return dict(C=float(C), C_err=float(np.sqrt(dC @ cov @ dC)), k=float(k), k_err=float(np.sqrt(dk @ cov @ dk)),
                chi2_dof=chi2_dof, points=len(D))
