"""Moving grains between runs of fixed shape: parking them out of the flow, finding free
spots to put them in, and teleporting them with the state made consistent.

A jitted run has a fixed number of grains, so grains that are not (yet, or any longer)
part of the flow are parked: frozen (not integrated; frozen pairs do not interact) at
sites of a lattice PARK_SPACING apart (beyond every neighbour cutoff) far below the
scene, out of every contact. `teleport` moves grains, rebuilds the neighbour list,
zeroes the moved grains' contact history (pairs and walls), sets their velocities and
spins, and recomputes the forces of the grains whose contacts changed; every other
grain's state is carried bit for bit.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..engine import integrate
from ..engine.rollout import initial_forces

PARK_DEPTH = 50.0  # d below z = 0: top layer of the parking lattice
PARK_SPACING = 2.0  # d between parked grains (beyond every neighbour cutoff)
CLEARANCE = 0.05  # d: gap of an inserted grain to every other grain and to the walls

_initial_forces = jax.jit(initial_forces, static_argnums=0)
_rebuild = jax.jit(integrate.rebuild, static_argnums=0)


def park_sites(scene, first: int, count: int):
    """Sites first .. first + count - 1 of the parking lattice: layers over the box's
    footprint, PARK_SPACING apart, downward from z = -PARK_DEPTH. (count, 3)."""
    nx, ny = max(1, int(scene.box[0] // PARK_SPACING)), max(1, int(scene.box[1] // PARK_SPACING))
    k = np.arange(first, first + count)
    return np.stack([(k % nx + 0.5) * PARK_SPACING, (k // nx % ny + 0.5) * PARK_SPACING,
                     -PARK_DEPTH - (k // (nx * ny)) * PARK_SPACING], 1).reshape(-1, 3)


def free_spots(rng, sample, x, r, present, radii, attempts: int = 200, wrap=None):
    """Positions for grains of `radii`, each at least CLEARANCE from every present grain
    and every spot placed before it (rejection sampling; minimum image along x and y for
    `wrap` = (lx, ly), a box periodic in x and y).

    Args:
      sample: sample(rng, radius) -> a candidate (3,) position (inside the walls with
        CLEARANCE: the caller's region).
      x, r, present: (N, 3), (N,), (N,) bool: the grains in the way.
      radii: (M,) the grains to place.
    Returns: (placed (K, 3), K <= M: the first K radii found a spot within `attempts`
      tries each; the caller keeps the rest for later).
    """
    keep_x, keep_r = x[present], r[present]
    period = None if wrap is None else np.array([wrap[0], wrap[1]])
    placed = []
    for ri in radii:
        for _ in range(attempts):
            p = sample(rng, ri)
            d = keep_x - p
            if period is not None:
                d[:, :2] -= period * np.round(d[:, :2] / period)
            if not len(keep_x) or np.all(np.sum(d * d, axis=1) >= (keep_r + ri + CLEARANCE) ** 2):
                break
        else:
            break
        placed.append(p)
        keep_x, keep_r = np.vstack([keep_x, p]), np.append(keep_r, ri)
    return np.asarray(placed).reshape(-1, 3)


@jax.jit
def _reset_rows(state, fresh, moved, touched, velocity):
    """`state` with the moved grains' velocities set, spins and contact history zeroed,
    and the forces of moved or touched grains taken from `fresh`."""
    m, t = moved[:, None], touched[:, None]
    changes = dict(velocity=jnp.where(m, velocity, state.velocity), force=jnp.where(t, fresh.force, state.force))
    if state.angular_velocity is not None:
        changes["angular_velocity"] = jnp.where(m, 0.0, state.angular_velocity)
        changes["torque"] = jnp.where(t, fresh.torque, state.torque)
    if state.force_prev is not None:
        changes["force_prev"] = jnp.where(t[None], fresh.force_prev, state.force_prev)
    if state.torque_prev is not None:
        changes["torque_prev"] = jnp.where(t[None], fresh.torque_prev, state.torque_prev)
    if state.history is not None:
        pair_moved = m | jnp.concatenate([moved, jnp.zeros(1, bool)])[state.neighbor.idx]
        changes["history"] = jnp.where(pair_moved[..., None], 0.0, state.history)
    if state.wall_history is not None:
        changes["wall_history"] = jnp.where(m[..., None], 0.0, state.wall_history)
    return state.replace(**changes)


def teleport(scene, params, state, moved, position, frozen, velocity=None):
    """The state with the `moved` grains at `position` ((N, 3), other rows ignored),
    frozen flags `frozen` (N,), velocities `velocity` ((N, 3) rows of the moved grains;
    default 0), zero spin and history; the neighbour list rebuilt there (an overflow
    sets its error bits: the next `run` chunk grows it); forces recomputed for the moved
    grains and their old and new neighbours."""
    moved = np.asarray(moved, bool)
    pad = np.concatenate([moved, [False]])
    touched = moved | pad[np.asarray(state.neighbor.idx)].any(axis=1)
    x = np.where(moved[:, None], position, np.asarray(state.position))
    changes = dict(position=jnp.asarray(x, state.position.dtype), frozen=jnp.asarray(frozen, bool))
    if state.position_residual is not None:  # the moved grains' new positions as given (float64 input)
        exact = np.asarray(position, float) - np.asarray(changes["position"], float)
        changes["position_residual"] = jnp.asarray(
            np.where(moved[:, None], exact, np.asarray(state.position_residual)), state.position.dtype)
    state = _rebuild(scene, state.replace(**changes))
    touched |= pad[np.asarray(state.neighbor.idx)].any(axis=1)
    v = jnp.zeros_like(state.velocity) if velocity is None else jnp.asarray(velocity, state.velocity.dtype)
    m = jnp.asarray(moved)
    cleared = _reset_rows(state, state, m, jnp.zeros_like(m), v)
    return _reset_rows(cleared, _initial_forces(scene, params, cleared), m, jnp.asarray(touched), v)
