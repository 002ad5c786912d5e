"""One time step: velocity Verlet for translation and rotation (LAMMPS `fix nve/sphere`).

    v += dt/2 F/m;  w += dt/2 T/I;  x += dt v        (drift)
    rebuild the neighbour list if some grain moved > skin/2; remap history (rebuild)
    F, T = contacts(x, v, w) + m g;  v += dt/2 F/m;  w += dt/2 T/I   (kick)

The phases are separate functions (drift, rebuild decision, rebuild, kick) so that each
can be profiled and reused.
With `Scene.integrator == "extrapolated"` the dashpots see v + dt/2 F_next/m, F_next
extrapolated from the last forces, instead of the half-step v (second order in dt for
damped contacts instead of first); with `contact_edges="window"` contact forces are also
weighted by their impulse window (`contact.impulse_window`).
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from . import neighbors as nb
from .forces import kinematics, total_forces
from ..params import Params
from ..scene import Scene
from .space import make_compensated_shift, make_space

INERTIA = 0.4  # solid sphere: I = 2/5 m R^2


def _frozen(scene, state):
    return state.frozen if scene.frozen_grains else None


def _zero_if_frozen(scene, state, inv):
    frozen = _frozen(scene, state)
    return (inv if frozen is None else jnp.where(frozen, 0.0, inv))[:, None]


def _inv_mass(scene, state):
    return _zero_if_frozen(scene, state, 1.0 / state.mass)


def _inv_inertia(scene, state):
    return _zero_if_frozen(scene, state, 1.0 / (INERTIA * state.mass * state.radius ** 2))


def drift(scene: Scene, params: Params, state):
    """First half-kick and the position update."""
    half = 0.5 * params.dt
    v = state.velocity + half * state.force * _inv_mass(scene, state)
    if scene.compensated_positions:
        x, residual = make_compensated_shift(scene.box, scene.periodic)(state.position, state.position_residual,
                                                                        params.dt * v)
        changes = dict(position=x, position_residual=residual, velocity=v)
    else:
        _, shift_fn = make_space(scene.box, scene.periodic)
        changes = dict(position=shift_fn(state.position, params.dt * v), velocity=v)
    if scene.rotation:
        changes["angular_velocity"] = state.angular_velocity + half * state.torque * _inv_inertia(scene, state)
    return state.replace(**changes)


def needs_rebuild(scene: Scene, state):
    if state.neighbor is None:
        return jnp.zeros((), bool)
    return nb.needs_rebuild(scene, state.position, state.neighbor)


def rebuild(scene: Scene, state):
    """Rebuilds the list at the current positions and carries history by partner id."""
    new = nb.update(scene, state.neighbor, state.position)
    if state.history is None:
        return state.replace(neighbor=new)
    return state.replace(neighbor=new, history=nb.remap_history(state.neighbor.idx, new.idx, state.history))


def maybe_rebuild(scene: Scene, state, need):
    if state.neighbor is None:
        return state
    return lax.cond(need, lambda s: rebuild(scene, s), lambda s: s, state)


def _extrapolate(scene, current, previous):
    """Force one step ahead: linear 2 F_k - F_k-1, or with contact_edges="window"
    quadratic 3 F_k - 3 F_k-1 + F_k-2 (more accurate there: docs/performance.md)."""
    if scene.contact_edges == "window":
        return 3.0 * current - 3.0 * previous[0] + previous[1]
    return 2.0 * current - previous[0]


def extrapolates_spin(scene):
    """The damping spin is needed only by the tangential, rolling and twisting dashpots."""
    return scene.integrator == "extrapolated" and scene.rotation and (scene.tangential_damping or scene.contact.spins)


def kick(scene: Scene, params: Params, state):
    """Forces at the new positions and the second half-kick."""
    half = 0.5 * params.dt
    inv_m = _inv_mass(scene, state)
    v_half, w_half = state.velocity, state.angular_velocity
    if scene.integrator == "extrapolated":
        v_damp = v_half + half * _extrapolate(scene, state.force, state.force_prev) * inv_m
        w_damp = (w_half + half * _extrapolate(scene, state.torque, state.torque_prev) * _inv_inertia(scene, state)
                  if extrapolates_spin(scene) else None)
    else:
        v_damp, w_damp = v_half, w_half
    kin = kinematics(state.position, v_half, v_damp, w_half, w_damp, state.radius, state.mass,
                     _frozen(scene, state), scene.frozen_mass, state.position_residual)
    f = total_forces(scene, params, kin, state.neighbor, state.history, state.wall_history)
    force = f.force + state.mass[:, None] * params.gravity[None, :]
    changes = dict(force=force, velocity=v_half + half * force * inv_m, history=f.history,
                   wall_history=f.wall_history, step=state.step + 1)
    if scene.integrator == "extrapolated":
        changes["force_prev"] = jnp.stack([state.force, state.force_prev[0]])
        if extrapolates_spin(scene):
            changes["torque_prev"] = jnp.stack([state.torque, state.torque_prev[0]])
    if scene.rotation:
        changes["torque"] = f.torque
        changes["angular_velocity"] = w_half + half * f.torque * _inv_inertia(scene, state)
    return state.replace(**changes)


def step(scene: Scene, params: Params, state):
    """One velocity-Verlet step of a single system."""
    state = drift(scene, params, state)
    state = maybe_rebuild(scene, state, needs_rebuild(scene, state))
    return kick(scene, params, state)
