"""The spring-dashpot contact law (LAMMPS gran/hooke/history, gran/hertz/history), on component arrays of any shape.

One function serves grain-grain pairs (shape (N, K): row i, neighbour slot k) and
grain-wall contacts (shape (N, W)). Vectors are tuples `(x, y, z)` of arrays: the pair
kernel is memory-bound and separate components measured ~1.5x faster than (..., 3).
Every sqrt and division is double-`where` guarded, so gradients are finite at zero
overlap, zero tangential velocity and zero tangential force.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax import lax

from .params import Params
from .scene import PRECONTACT_MARGIN, Scene


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def safe_sqrt(x, mask):
    """sqrt(x) where mask, 0 elsewhere; the gradient is finite everywhere."""
    return jnp.where(mask, jnp.sqrt(jnp.where(mask, x, 1.0)), 0.0)


def materialize(tree, always_true):
    """Returns `tree` unchanged, written to memory once.

    XLA's CPU backend fuses the whole tangential expression (slip, projection, Coulomb
    cap) into each of its consumers and recomputes it there (five copies measured in the
    pair kernel), and it drops `optimization_barrier`. A `lax.cond` on a runtime
    predicate is a fusion boundary: measured 1.13 -> 1.78 M particle-steps/s at N = 10k
    (experiments/profile_variants.py). `always_true` must be a traced boolean that is
    true (we pass dt == dt: dt is validated finite, and is 0 in `initial_forces`); under vmap it becomes a select, which is still correct.
    """
    return lax.cond(always_true, lambda t: t, lambda t: jax.tree.map(jnp.zeros_like, t), tree)


class Geometry(NamedTuple):
    """Contact geometry. normal: unit vector from partner to grain i; overlap: d
    (R_i + R_j - r, negative before contact, 0 outside `near`); contact: bool mask
    (overlap > 0 and a real partner); near: `contact`, plus (with the extrapolated
    integrator) pairs whose contact starts or ends within half a step; r_eff:
    R_i R_j/(R_i+R_j), d; m_eff: effective mass (m of the mobile grain against frozen
    grains/walls)."""

    normal: tuple
    overlap: jnp.ndarray
    contact: jnp.ndarray
    near: jnp.ndarray
    r_eff: jnp.ndarray
    m_eff: jnp.ndarray


def impulse_window(scene: Scene, overlap, v_n, dt, real):
    """Fraction of the step's impulse window [t - dt/2, t + dt/2] spent in contact, and
    the overlap at the middle of that part (overlap taken linear in t, rate -v_n).

    Velocity Verlet applies F(t) as the impulse dt F(t) over that window; the dashpot
    force jumps at overlap = 0, so a contact opening or closing inside the window is a
    first-order error and makes e_n a sawtooth in the parameters at fixed dt. Weighting
    the force by the in-contact fraction `phi` integrates the same law to second order.
    `Scene.contact_edges == "sampled"` keeps LAMMPS's plain sampling (phi = 1 in
    contact, 0 outside).

    Returns:
      (near mask, phi, overlap to evaluate the law at).
    """
    if scene.contact_edges == "sampled":
        contact = real & (overlap > 0)
        return contact, jnp.where(contact, 1.0, 0.0), overlap
    travel = jnp.abs(v_n) * dt  # overlap change over one step
    moving = real & (travel > 0)
    phi_moving = jnp.clip(0.5 + overlap / jnp.where(moving, travel, 1.0), 0.0, 1.0)
    phi = jnp.where(moving, phi_moving, jnp.where(real & (overlap > 0), 1.0, 0.0))
    near = real & (phi > 0)
    overlap_eval = jnp.where(phi < 1.0, 0.5 * phi * travel, overlap)
    return near, phi, jnp.where(near, overlap_eval, 0.0)


def slip_time(scene: Scene, geom: Geometry, v_n, dt, history):
    """Time over which this step's slip velocity is integrated into the history: dt, and
    with contact_edges="window" for a contact that began inside the step (no history
    yet, overlap smaller than one step's approach -v_n dt) only the part since it began,
    overlap / (-v_n) (overlap linear in t). A full dt there leaves an O(dt) offset in
    the spring for the rest of the contact: first order in the tangential impulse."""
    if scene.contact_edges == "sampled":
        return dt
    approach = -v_n * dt
    fresh = (dot(history, history) == 0) & (approach > geom.overlap)
    since = jnp.clip(geom.overlap / jnp.where(fresh, approach, 1.0), 0.0, 1.0)
    return jnp.where(fresh, since * dt, dt)


class ContactForce(NamedTuple):
    """Force on grain i: normal part `f_n` (scalar along the normal, + = repulsive),
    tangential vector `f_t`, and the updated elastic tangential displacement
    `history` (None without friction)."""

    f_n: jnp.ndarray
    f_t: Optional[tuple]
    history: Optional[tuple]


def normal_prefactor(scene: Scene, overlap, mask, r_eff):
    """The normal and tangential forces' prefactor f(overlap): 1 (Hooke), sqrt(overlap/d) (Hertz),
    sqrt(overlap R_eff) (LAMMPS gran/hertz/history)."""
    if scene.normal == "hooke":
        return None
    mask = mask & (overlap > 0)
    if scene.normal == "hertz":
        return safe_sqrt(overlap, mask)
    return safe_sqrt(overlap * r_eff, mask)


def contact_force(scene: Scene, params: Params, geom: Geometry, v_damp, v_slip_damp,
                  v_slip_step, history) -> ContactForce:
    """Normal spring-dashpot, then tangential history spring with Coulomb cap.

    Args:
      geom: `Geometry`.
      v_damp: relative normal velocity (scalar along the normal, d/tau) seen by the dashpot.
      v_slip_damp: relative tangential contact-point velocity (vector) seen by gamma_t
        (None without the tangential dashpot).
      v_slip_step: relative tangential contact-point velocity integrated into the
        history this step (the half-step velocity, as LAMMPS).
      history: elastic tangential displacement Delta s_t (vector, d) before this step.
    Returns:
      `ContactForce` (already weighted by the impulse window), zero outside `geom.near`;
      tangential force and history zero outside `geom.contact`.
    """
    k_n, gamma_n = params.normal.k_n, params.normal.gamma_n
    dt = params.dt
    near, phi, overlap = impulse_window(scene, geom.overlap, v_damp, dt, geom.near)
    pref = normal_prefactor(scene, overlap, near, geom.r_eff)
    f_n = k_n * overlap - gamma_n * geom.m_eff * v_damp
    if pref is not None:
        f_n = pref * f_n
    if scene.limit_damping:
        f_n = jnp.maximum(f_n, 0.0)
    f_n = jnp.where(near, f_n, 0.0)  # the law's force; the impulse weight phi comes last
    if not scene.friction:
        return ContactForce(phi * f_n, None, None)

    tp = params.tangential
    n = geom.normal
    # Integrate the slip, then project into the current tangent plane (LAMMPS).
    s = add(history, scale(slip_time(scene, geom, v_damp, dt, history), v_slip_step))
    s = sub(s, scale(dot(s, n), n))
    damp = None if v_slip_damp is None else scale(tp.gamma_t * geom.m_eff, v_slip_damp)
    s, damp, f_n = materialize((s, damp, f_n), dt == dt)
    f_t = scale(-tp.k_t, s) if damp is None else scale(-1.0, add(scale(tp.k_t, s), damp))
    if pref is not None:
        f_t = scale(pref, f_t)
    f_t2 = dot(f_t, f_t)
    cap = tp.mu * jnp.abs(f_n)
    slipping = geom.contact & (f_t2 > cap * cap)
    f_t_mag = safe_sqrt(f_t2, slipping)
    ratio = jnp.where(slipping, cap / jnp.where(slipping, f_t_mag, 1.0), 1.0)
    # Truncate the spring so that |F_t| = mu |F_n| (LAMMPS pair gran/*/history).
    if damp is None:
        s_cap = scale(ratio, s)
    else:
        k_t_safe = jnp.where(tp.k_t > 0, tp.k_t, 1.0)
        lever = scale(1.0 / k_t_safe, damp)
        s_cap = sub(scale(ratio, add(s, lever)), lever)
    s = tuple(jnp.where(slipping, sc, si) for sc, si in zip(s_cap, s))
    f_t = scale(ratio * phi, f_t)
    f_t = tuple(jnp.where(geom.contact, c, 0.0) for c in f_t)
    s = tuple(jnp.where(geom.contact, c, 0.0) for c in s)
    return ContactForce(phi * f_n, f_t, s)
