"""Rolling-resistance sub-model (LAMMPS pair granular `rolling sds`)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .edges import slip_time
from .parameters import Parameter
from .vectors import add, cross, dot, project, safe_sqrt, scale, sub, where

K_ROLL = Parameter("k_roll", "rolling", "mg/d")
GAMMA_ROLL = Parameter("gamma_roll", "rolling", "m/tau")
MU_ROLL = Parameter("mu_roll", "rolling", "")


@dataclasses.dataclass(frozen=True)
class SDSRolling:
    """Spring-dashpot-slider on the relative rolling displacement.

    v_roll = R_eff (w_i - w_j) x n (Wang et al. 2015, as LAMMPS; w_j = 0 for a wall,
    R_eff = R_i on a plane, from the wall's radius on curved walls: `walls`); xi (d)
    integrates v_roll and is kept in the tangent plane;
    F_roll = -k_roll xi - gamma_roll v_roll, capped at mu_roll |F_n| with the spring
    truncated to the cap; torque on grain i: R_eff n x F_roll (the partner's row gives
    the opposite). A sphere rolling on a wall with the cap mobilised decelerates at
    (5/7) mu_roll g. (LAMMPS rotates xi into the new tangent plane keeping its length;
    here it is projected, as the tangential spring: the same to first order in the
    rotation per step.)
    """

    name = "sds"
    history_size = 3
    parameters = (K_ROLL, GAMMA_ROLL, MU_ROLL)

    def energy(self, params, geom, history):
        """Energy of the rolling spring, k_roll |xi|^2 / 2 (mg d)."""
        return 0.5 * params.rolling.k_roll * dot(history, history)

    def torque(self, params, geom, spin_step, spin_damp, history, f_n, phi, dt, edges, v_n):
        """Torque (vector, mg d) on grain i and the new rolling spring xi (vector, d);
        zero outside `geom.contact`. spin_*: w_i - w_j (rad/tau)."""
        rp = params.rolling
        n = geom.normal
        roll_step = scale(geom.r_eff, cross(spin_step, n))
        roll_damp = roll_step if spin_damp is None else scale(geom.r_eff, cross(spin_damp, n))
        xi = add(history, scale(slip_time(edges, geom.overlap, v_n, dt, history), roll_step))
        xi = project(xi, n)
        f_r = sub(scale(-rp.k_roll, xi), scale(rp.gamma_roll, roll_damp))
        f_r2 = dot(f_r, f_r)
        cap = rp.mu_roll * jnp.abs(f_n)
        slipping = geom.contact & (f_r2 > cap * cap)
        ratio = jnp.where(slipping, cap / jnp.where(slipping, safe_sqrt(f_r2, slipping), 1.0), 1.0)
        k_safe = jnp.where(rp.k_roll > 0, rp.k_roll, 1.0)
        # at the cap: xi such that -k xi - gamma v_roll is the capped force
        xi_cap = scale(-1.0 / k_safe, add(scale(ratio, f_r), scale(rp.gamma_roll, roll_damp)))
        xi = where(slipping, xi_cap, xi)
        torque = scale(geom.r_eff * ratio * phi, cross(n, f_r))
        return where(geom.contact, torque), where(geom.contact, xi)
