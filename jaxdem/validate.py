"""Input checks: bad input raises a ValueError naming the argument and its valid range.

Checks run on the host with concrete values; under a transformation (grad, vmap)
values are tracers and the checks that need numbers are skipped.
"""
from __future__ import annotations

import warnings

import jax
import numpy as np

WARN_DT_FRACTION = 1.0 / 20.0   # warn when dt > t_c / 20
MAX_DT_FRACTION = 1.0 / 5.0     # refuse when dt > t_c / 5 (unless forced)
HERTZ_IMPACT_SPEED = 1.0        # d/tau, speed used to estimate a Hertzian contact time
# Largest gamma_n dt at which one step of a single contact's dashpot is stable (linear
# analysis of dv/dt = -gamma_n v, v the relative normal velocity): integrator "lammps"
# (dashpot on the half-step velocity) 2; "extrapolated" (on v + dt/2 (2 F_k - F_k-1)/m) 1/2;
# "extrapolated" with contact_edges="window" (quadratic extrapolation) 1/4. The rates of a
# grain's contacts add up: a settled 100-grain packing at rest (k_n = 2e5, gamma_n = 1000)
# self-excites from gamma_n dt = 0.7, 0.18, 0.1 respectively (~0.36 of the limit). The
# t_c rule alone does not bound gamma_n dt: t_c -> infinity at critical damping and the
# undamped t_c is used above it (tests/test_hard_cases.py).
DASHPOT_LIMIT = {"lammps": 2.0, "extrapolated": 0.5, "window": 0.25}
WARN_DASHPOT_FRACTION = 1.0 / 4.0  # warn when gamma_n dt > limit / 4
MAX_DASHPOT_FRACTION = 1.0 / 3.0   # refuse when gamma_n dt > limit / 3 (unless forced)


def _concrete(x):
    try:
        return np.asarray(x, dtype=float)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
        return None


def check_finite(name, value):
    v = _concrete(value)
    if v is not None and not np.all(np.isfinite(v)):
        got = value if v.size < 8 else "an array with non-finite entries"
        raise ValueError(f"{name} must be finite (no NaN/inf), got {got}")
    return v


def check_range(name, value, low=None, high=None, low_open=False):
    """Requires low <= value (low < value if low_open) and value <= high."""
    v = check_finite(name, value)
    if v is None:
        return
    if low is not None and (np.any(v <= low) if low_open else np.any(v < low)):
        op = ">" if low_open else ">="
        upper = "" if high is None else f" and <= {high}"
        raise ValueError(f"{name} must be {op} {low}{upper}, got {value if v.size < 8 else v.min()}")
    if high is not None and np.any(v > high):
        raise ValueError(f"{name} must be <= {high}, got {value if v.size < 8 else v.max()}")


def check_material(k_n, gamma_n, k_t=None, gamma_t=None, mu=None, dt=None):
    """The contact law's ranges: k_n > 0, gamma_n >= 0, k_t >= 0, gamma_t >= 0, mu >= 0,
    dt > 0, all finite (None: not given). LAMMPS refuses the same negative coefficients."""
    check_range("k_n", k_n, 0.0, low_open=True)
    check_range("gamma_n", gamma_n, 0.0)
    for name, value in (("k_t", k_t), ("gamma_t", gamma_t), ("mu", mu)):
        if value is not None:
            check_range(name, value, 0.0)
    if dt is not None:
        check_range("dt", dt, 0.0, low_open=True)


def check_wall_offset(scene, wall_offset):
    """Finite offsets, and a radius > 0 for every cylinder and cone wall."""
    offsets = check_finite("wall_offset", wall_offset)
    for k, wall in enumerate(scene.walls):
        if wall.kind != "plane" and offsets is not None and np.any(offsets[..., k] <= 0):
            raise ValueError(f"wall_offset[{k}] (the {wall.kind} wall's radius) must be > 0 (in d), "
                             f"got {offsets[..., k]}")


def check_params(scene, params):
    t = params.tangential
    check_material(params.normal.k_n, params.normal.gamma_n, *((t.k_t, t.gamma_t, t.mu) if t else ()),
                   dt=params.dt)
    check_finite("gravity", params.gravity)
    check_wall_offset(scene, params.wall_offset)
    for group in (params.rolling, params.twisting):
        if group is not None:
            for name, value in vars(group).items():
                check_range(name, value, 0.0)


def contact_time(scene, k_n, gamma_n, m_eff, r_eff=0.25, impact_speed=HERTZ_IMPACT_SPEED):
    """Binary contact time (tau) of the scene's normal sub-model (`contact.normal`):
    Hooke pi / sqrt(k_n/m_eff - gamma_n^2/4) (undamped value when overdamped); Hertz
    undamped 3.218 (m_eff/k)^(2/5) v^(-1/5) at `impact_speed`. Traceable (jnp):
    calibration ties its time step to it inside differentiated functions."""
    return scene.contact.normal.contact_time(k_n, gamma_n, m_eff, r_eff, impact_speed)


def damping_rate(scene, k_n, gamma_n, m_eff, r_eff=0.25, impact_speed=HERTZ_IMPACT_SPEED):
    """Decay rate (1/tau) of a binary contact's relative normal velocity under its dashpot
    alone (`contact.damping`): gamma_n times the normal prefactor at the undamped peak
    overlap of an impact at `impact_speed` (1 for Hooke)."""
    model = scene.contact
    return model.damping.rate(model.normal, k_n, gamma_n, m_eff, r_eff, impact_speed)


def resistance_time(scene, params, mass, radius):
    """Half-period (tau) of the fastest rolling or twisting spring oscillation of a grain
    (moment of inertia I = 2/5 m R^2): pi sqrt(I / (k_roll R^2)) (rolling, R_eff = R
    against a wall), pi sqrt(I / k_twist) (SDS twisting); None without them."""
    times = []
    inertia = 0.4 * mass * radius ** 2
    if params.rolling is not None:
        k = _concrete(params.rolling.k_roll)
        if k is not None and np.max(k) > 0:
            times.append(np.pi * np.sqrt(np.min(inertia / (np.max(k) * radius ** 2))))
    if params.twisting is not None:
        k = _concrete(params.twisting.k_twist)
        if k is not None and np.max(k) > 0:
            times.append(np.pi * np.sqrt(np.min(inertia) / np.max(k)))
    return min(times) if times else None


def dashpot_limit(scene):
    """Largest stable gamma_n dt of a single contact for the scene's integrator."""
    return DASHPOT_LIMIT["window" if scene.contact_edges == "window" else scene.integrator]


def check_time_step(scene, params, mass, radius, frozen, force: bool = False, impact_speed=None):
    """Warns when dt > t_c/20 and refuses dt > t_c/5 unless `force`; the same for the
    dashpot: warns when gamma_n dt > limit/4, refuses above limit/3 (`DASHPOT_LIMIT`).

    t_c is the shortest binary contact time of the system (lightest pair); the dashpot
    rate is that of the heaviest contact (the largest Hertzian overlap)."""
    dt = _concrete(params.dt)
    k_n = _concrete(params.normal.k_n)
    gamma_n = _concrete(params.normal.gamma_n)
    m = _concrete(mass)
    if dt is None or k_n is None or gamma_n is None or m is None:
        return None
    mobile = ~np.asarray(frozen)
    if not mobile.any():
        return None
    m_min = m[mobile].min()
    m_eff = m_min / 2 if mobile.sum() > 1 else m_min  # lightest pair: shortest t_c
    if scene.frozen_mass == "own" and not mobile.all():  # a frozen partner acts with its own mass
        m_frozen = m[~mobile].min()
        m_eff = min(m_eff, m_min * m_frozen / (m_min + m_frozen))
    r_min = float(np.min(_concrete(radius)))
    t_c = float(np.min(contact_time(scene, k_n, gamma_n, m_eff, r_eff=r_min / 2,
                                    impact_speed=impact_speed or HERTZ_IMPACT_SPEED)))
    t_res = resistance_time(scene, params, m[mobile], np.broadcast_to(_concrete(radius), m.shape)[mobile])
    if t_res is not None and t_res < t_c:
        t_c = float(t_res)  # a rolling or twisting spring oscillates faster than a contact
    ratio = float(np.max(dt)) / t_c
    if ratio > MAX_DT_FRACTION and not force:
        raise ValueError(
            f"dt = {float(np.max(dt)):.3g} tau is {ratio:.3g} contact times (t_c = {t_c:.3g} tau); "
            f"dt must be <= t_c/5 = {t_c * MAX_DT_FRACTION:.3g} (and <= t_c/20 = {t_c * WARN_DT_FRACTION:.3g} "
            "for accurate contacts): contacts would be resolved by fewer than 5 steps and "
            "overlaps blow up. Pass force=True (CLI: --force) to run anyway.")
    if ratio > WARN_DT_FRACTION:
        warnings.warn(f"dt = {float(np.max(dt)):.3g} tau is more than t_c/20 (t_c = {t_c:.3g} tau): "
                      "contact dynamics are resolved coarsely", stacklevel=3)
    m_max = m[mobile].max()
    r_max = float(np.max(_concrete(radius)))
    g_dt = float(np.max(damping_rate(scene, k_n, gamma_n, m_max, r_eff=r_max,
                                     impact_speed=impact_speed or HERTZ_IMPACT_SPEED) * dt))
    limit = dashpot_limit(scene)
    if g_dt > MAX_DASHPOT_FRACTION * limit and not force:
        raise ValueError(
            f"dt = {float(np.max(dt)):.3g} tau with gamma_n = {float(np.max(gamma_n)):.4g}: gamma_n dt = {g_dt:.3g} "
            f"(dashpot rate x dt) must be <= {MAX_DASHPOT_FRACTION * limit:.3g}, a third of the largest stable "
            f"value {limit:g} for this integrator (and <= {WARN_DASHPOT_FRACTION * limit:.3g} for accurate "
            "damping): an explicit dashpot step this long reverses and amplifies the relative velocity, "
            "and packings at rest gain energy. Reduce dt. Pass force=True (CLI: --force) to run anyway.")
    if g_dt > WARN_DASHPOT_FRACTION * limit:
        warnings.warn(f"gamma_n dt = {g_dt:.3g} is more than {WARN_DASHPOT_FRACTION * limit:.3g} (a quarter of "
                      f"the dashpot's stability limit {limit:g} for this integrator): damping is resolved "
                      "coarsely", stacklevel=3)
    return t_c
