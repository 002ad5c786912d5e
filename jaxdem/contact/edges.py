"""How a contact's start and end fall between time steps (`Scene.contact_edges`).

"sampled" (LAMMPS): a force acts on the steps whose sampled overlap is positive.
"window": each force is weighted by the part of the step's impulse window spent in
contact, and a new contact's slip is integrated from its start: the same law integrated
to second order across the contact's edges.
"""
from __future__ import annotations

import jax.numpy as jnp


def impulse_window(edges, overlap, v_n, dt, real):
    """Fraction of the step's impulse window [t - dt/2, t + dt/2] spent in contact, and
    the overlap at the middle of that part (overlap taken linear in t, rate -v_n).

    Velocity Verlet applies F(t) as the impulse dt F(t) over that window; the dashpot
    force jumps at overlap = 0, so a contact opening or closing inside the window is a
    first-order error and makes e_n a sawtooth in the parameters at fixed dt. Weighting
    the force by the in-contact fraction `phi` integrates the same law to second order;
    "sampled" keeps plain sampling (phi = 1 in contact, 0 outside).

    Returns:
      (near mask, phi, overlap to evaluate the law at).
    """
    if edges == "sampled":
        contact = real & (overlap > 0)
        return contact, jnp.where(contact, 1.0, 0.0), overlap
    travel = jnp.abs(v_n) * dt  # overlap change over one step
    moving = real & (travel > 0)
    phi_moving = jnp.clip(0.5 + overlap / jnp.where(moving, travel, 1.0), 0.0, 1.0)
    phi = jnp.where(moving, phi_moving, jnp.where(real & (overlap > 0), 1.0, 0.0))
    near = real & (phi > 0)
    overlap_eval = jnp.where(phi < 1.0, 0.5 * phi * travel, overlap)
    return near, phi, jnp.where(near, overlap_eval, 0.0)


def slip_time(edges, overlap, v_n, dt, history):
    """Time over which this step's relative velocity is integrated into a history
    spring: dt, and with "window" for a contact that began inside the step (no history
    yet, overlap smaller than one step's approach -v_n dt) only the part since it began,
    overlap / (-v_n) (overlap linear in t). A full dt there leaves an O(dt) offset in
    the spring for the rest of the contact: first order in its impulse.
    `history`: the spring's components (a tuple) before this step."""
    if edges == "sampled":
        return dt
    approach = -v_n * dt
    fresh = (sum(h * h for h in history) == 0) & (approach > overlap)
    since = jnp.clip(overlap / jnp.where(fresh, approach, 1.0), 0.0, 1.0)
    return jnp.where(fresh, since * dt, dt)
