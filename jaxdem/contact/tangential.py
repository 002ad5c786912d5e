"""Tangential sub-model: the history spring with a Coulomb cap (LAMMPS linear_history,
pair gran/*/history)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from ..backend import materialize
from .edges import slip_time
from .parameters import Parameter
from .vectors import add, dot, project, safe_sqrt, scale, sub, where

# k_t's default, (2/7) k_n, depends on k_n: make_params fills it in (default None here)
K_T = Parameter("k_t", "tangential", "mg/d", 0.0, False, None)
GAMMA_T = Parameter("gamma_t", "tangential", "1/tau", 0.0, False, 0.0)
MU = Parameter("mu", "tangential", "", 0.0, False, 0.5)


@dataclasses.dataclass(frozen=True)
class LinearHistoryTangential:
    """F_t = f(overlap) (-k_t s - gamma_t m_eff v_t), |F_t| <= mu |F_n|.

    s, the elastic tangential displacement (d), integrates the contact-point slip
    velocity (the half-step one, as LAMMPS) and is projected into the current tangent
    plane each step; at the cap the spring is truncated so that |F_t| = mu |F_n|. The
    torque on grain i is -R_i n x F_t. `dashpot`: the gamma_t term exists (False: no
    gamma_t parameter and no dashpot code, as the Silbert grain's gamma_t = 0).
    """

    dashpot: bool = True
    name = "linear_history"
    history_size = 3

    @property
    def parameters(self):
        return (K_T, GAMMA_T, MU) if self.dashpot else (K_T, MU)

    def energy(self, params, pref, history):
        """Energy of the spring, f k_t |s|^2 / 2 (mg d) at the current prefactor f."""
        e = 0.5 * params.tangential.k_t * dot(history, history)
        return e if pref is None else pref * e

    def force(self, params, geom, slip_step, slip_damp, history, f_n, pref, phi, dt, edges, v_n):
        """Tangential force (vector, mg) on grain i, the new spring s (vector, d), and
        f_n as used (written once: `backend.materialize`). Zero outside `geom.contact`."""
        tp = params.tangential
        n = geom.normal
        s = add(history, scale(slip_time(edges, geom.overlap, v_n, dt, history), slip_step))
        s = project(s, n)
        damp = None if slip_damp is None else scale(tp.gamma_t * geom.m_eff, slip_damp)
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
        return where(geom.contact, f_t), where(geom.contact, s), f_n
