"""The spring-dashpot contact law of PHYSICS.md, on component arrays of any shape.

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
from .scene import Scene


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
    """Contact geometry. normal: unit vector from partner to grain i; overlap: d;
    contact: bool mask (overlap > 0 and a real partner); r_eff: R_i R_j/(R_i+R_j), d;
    m_eff: effective mass (m of the mobile grain against frozen grains/walls)."""

    normal: tuple
    overlap: jnp.ndarray
    contact: jnp.ndarray
    r_eff: jnp.ndarray
    m_eff: jnp.ndarray


class ContactForce(NamedTuple):
    """Force on grain i: normal part `f_n` (scalar along the normal, + = repulsive),
    tangential vector `f_t`, and the updated elastic tangential displacement
    `history` (None without friction)."""

    f_n: jnp.ndarray
    f_t: Optional[tuple]
    history: Optional[tuple]


def normal_prefactor(scene: Scene, geom: Geometry):
    """f(overlap) of PHYSICS.md: 1 (Hooke), sqrt(overlap/d) (Hertz),
    sqrt(overlap R_eff) (LAMMPS gran/hertz/history)."""
    if scene.normal == "hooke":
        return None
    if scene.normal == "hertz":
        return safe_sqrt(geom.overlap, geom.contact)
    return safe_sqrt(geom.overlap * geom.r_eff, geom.contact)


def contact_force(scene: Scene, params: Params, geom: Geometry, v_damp, v_slip_damp,
                  v_slip_step, history) -> ContactForce:
    """Normal spring-dashpot, then tangential history spring with Coulomb cap.

    Args:
      geom: `Geometry`.
      v_damp: relative normal velocity (scalar along the normal, d/tau) seen by the dashpot.
      v_slip_damp: relative tangential contact-point velocity (vector) seen by gamma_t.
      v_slip_step: relative tangential contact-point velocity integrated into the
        history this step (the half-step velocity, as LAMMPS).
      history: elastic tangential displacement Delta s_t (vector, d) before this step.
    Returns:
      `ContactForce`, zero outside `geom.contact`.
    """
    k_n, gamma_n = params.normal.k_n, params.normal.gamma_n
    pref = normal_prefactor(scene, geom)
    f_n = k_n * geom.overlap - gamma_n * geom.m_eff * v_damp
    if pref is not None:
        f_n = pref * f_n
    if scene.limit_damping:
        f_n = jnp.maximum(f_n, 0.0)
    f_n = jnp.where(geom.contact, f_n, 0.0)
    if not scene.friction:
        return ContactForce(f_n, None, None)

    tp = params.tangential
    n = geom.normal
    dt = params.dt
    # Integrate the slip, then project into the current tangent plane (LAMMPS).
    s = add(history, scale(dt, v_slip_step))
    s = sub(s, scale(dot(s, n), n))
    damp = scale(tp.gamma_t * geom.m_eff, v_slip_damp)
    s, damp, f_n = materialize((s, damp, f_n), dt == dt)
    f_t = scale(-1.0, add(scale(tp.k_t, s), damp))
    if pref is not None:
        f_t = scale(pref, f_t)
    f_t2 = dot(f_t, f_t)
    cap = tp.mu * jnp.abs(f_n)
    slipping = geom.contact & (f_t2 > cap * cap)
    f_t_mag = safe_sqrt(f_t2, slipping)
    ratio = jnp.where(slipping, cap / jnp.where(slipping, f_t_mag, 1.0), 1.0)
    # Truncate the spring so that |F_t| = mu |F_n| (LAMMPS pair gran/*/history).
    k_t_safe = jnp.where(tp.k_t > 0, tp.k_t, 1.0)
    lever = scale(1.0 / k_t_safe, damp)
    s_cap = sub(scale(ratio, add(s, lever)), lever)
    s = tuple(jnp.where(slipping, sc, si) for sc, si in zip(s_cap, s))
    f_t = scale(ratio, f_t)
    f_t = tuple(jnp.where(geom.contact, c, 0.0) for c in f_t)
    s = tuple(jnp.where(geom.contact, c, 0.0) for c in s)
    return ContactForce(f_n, f_t, s)
