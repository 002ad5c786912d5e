"""Twisting-resistance sub-models (LAMMPS pair granular `twisting sds` / `marshall`)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .edges import slip_time
from .parameters import Parameter
from .vectors import dot, safe_sqrt, scale, where

K_TWIST = Parameter("k_twist", "twisting", "mg d (per rad)")
GAMMA_TWIST = Parameter("gamma_twist", "twisting", "m d^2/tau")
MU_TWIST = Parameter("mu_twist", "twisting", "d")


def _twist(k, damp, mu, geom, spin_step, spin_damp, history, f_n, phi, dt, edges, v_n):
    """Marshall (2009) eqs. 29, 30, 34, 44 as LAMMPS: w_t = (w_i - w_j) . n; the twist
    angle theta integrates w_t; M = -k theta - damp w_t, capped at mu |F_n| (there
    M = -mu |F_n| sign(w_t), theta truncated to match); torque on i: M n."""
    n = geom.normal
    w_step = dot(spin_step, n)
    w_damp = w_step if spin_damp is None else dot(spin_damp, n)
    theta = history[0] + slip_time(edges, geom.overlap, v_n, dt, history) * w_step
    m = -k * theta - damp * w_damp
    cap = mu * jnp.abs(f_n)
    over = geom.contact & (jnp.abs(m) > cap)
    sign = jnp.sign(w_damp)
    k_safe = jnp.where(k > 0, k, 1.0)
    theta = jnp.where(over, (cap * sign - damp * w_damp) / k_safe, theta)
    m = jnp.where(over, -cap * sign, m)
    return where(geom.contact, scale(m * phi, n)), (jnp.where(geom.contact, theta, 0.0),)


@dataclasses.dataclass(frozen=True)
class SDSTwisting:
    """Twisting spring k_twist (mg d per rad), dashpot gamma_twist, cap mu_twist |F_n|
    (mu_twist is a length, d)."""

    name = "sds"
    history_size = 1
    parameters = (K_TWIST, GAMMA_TWIST, MU_TWIST)

    def energy(self, params, geom, history):
        """Energy of the twisting spring, k_twist theta^2 / 2 (mg d)."""
        return 0.5 * params.twisting.k_twist * history[0] * history[0]

    def torque(self, params, geom, spin_step, spin_damp, history, f_n, phi, dt, edges, v_n):
        tw = params.twisting
        return _twist(tw.k_twist, tw.gamma_twist, tw.mu_twist, geom, spin_step, spin_damp, history, f_n, phi,
                      dt, edges, v_n)


@dataclasses.dataclass(frozen=True)
class MarshallTwisting:
    """Coefficients from the tangential sub-model and the contact radius
    a = sqrt(overlap R_eff) (Marshall 2009, eq. 32, as LAMMPS): k = k_t a^2 / 2,
    damping gamma_t m_eff a^2 / 2, cap (2/3) mu a |F_n|. No parameters of its own."""

    name = "marshall"
    history_size = 1
    parameters = ()

    def energy(self, params, geom, history):
        """Energy of the twisting spring, (k_t a^2 / 2) theta^2 / 2 (mg d)."""
        a2 = jnp.where(geom.contact, geom.overlap * geom.r_eff, 0.0)
        return 0.25 * params.tangential.k_t * a2 * history[0] * history[0]

    def torque(self, params, geom, spin_step, spin_damp, history, f_n, phi, dt, edges, v_n):
        tp = params.tangential
        a2 = jnp.where(geom.contact, geom.overlap * geom.r_eff, 0.0)
        a = safe_sqrt(a2, geom.contact)
        gamma_t = 0.0 if tp.gamma_t is None else tp.gamma_t
        return _twist(0.5 * tp.k_t * a2, 0.5 * gamma_t * geom.m_eff * a2, (2.0 / 3.0) * tp.mu * a, geom,
                      spin_step, spin_damp, history, f_n, phi, dt, edges, v_n)
