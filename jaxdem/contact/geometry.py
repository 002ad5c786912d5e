"""The contact geometry and relative kinematics every sub-model reads: one structure
for grain-grain pairs (arrays (N, K): row i, neighbour slot k) and grain-wall contacts
((N, W)); `forces` builds them from the neighbour list or the walls."""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp


class Geometry(NamedTuple):
    """normal: unit vector from partner to grain i; overlap: d (R_i + R_j - r, negative
    before contact, 0 outside `near`); contact: bool mask (overlap > 0 and a real
    partner); near: `contact`, plus pairs within the pre-contact margin (evaluated by
    contact_edges="window"); r_eff: R_i R_j/(R_i + R_j) (R_i against a wall), d;
    m_eff: effective mass (m of the mobile grain against frozen grains and walls)."""

    normal: tuple
    overlap: jnp.ndarray
    contact: jnp.ndarray
    near: jnp.ndarray
    r_eff: jnp.ndarray
    m_eff: jnp.ndarray


class Relative(NamedTuple):
    """Relative motion of grain i against its partner.
      v_n: normal velocity (scalar along the normal, d/tau; negative approaching) seen
        by the dashpot.
      slip_step: contact-point slip velocity (vector) integrated into the tangential
        spring this step (the half-step one, as LAMMPS); slip_damp: the one seen by
        the tangential dashpot (None without it).
      spin_step, spin_damp: w_i - w_j (rad/tau; w_j = 0 for a wall) for the rolling and
        twisting springs and dashpots (None without those sub-models; spin_damp None:
        the step one)."""

    v_n: jnp.ndarray
    slip_step: Optional[tuple] = None
    slip_damp: Optional[tuple] = None
    spin_step: Optional[tuple] = None
    spin_damp: Optional[tuple] = None
