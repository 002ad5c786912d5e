"""Energies of a state (mg d): kinetic (translational and rotational), gravitational,
and the elastic energy stored in the contacts' springs (each filled slot's `energy`:
normal k_n overlap^2/2 for Hooke, (2/5) k overlap^(5/2) for Hertz; tangential, rolling
and twisting springs k x^2/2 at the current stiffness).

Frozen grains carry no kinetic or gravitational energy (they do not move). A damped
system's total energy never rises; a spring that breaks takes its energy with it.
All functions are jittable and differentiable.
"""
from __future__ import annotations

import jax.numpy as jnp

from .. import contact as C
from ..engine.forces import components, kinematics, pair_geometry, wall_geometry
from ..params import Params
from ..scene import Scene


def _mobile_mass(state):
    return jnp.where(state.frozen, 0.0, state.mass)


def kinetic_energy(state):
    """(translational sum m v^2/2, rotational sum I w^2/2 with I = (2/5) m R^2; 0
    without rotation) over the mobile grains (mg d)."""
    m = _mobile_mass(state)
    trans = 0.5 * jnp.sum(m * jnp.sum(state.velocity * state.velocity, axis=-1))
    if state.angular_velocity is None:
        return trans, jnp.zeros_like(trans)
    inertia = 0.4 * m * state.radius ** 2
    return trans, 0.5 * jnp.sum(inertia * jnp.sum(state.angular_velocity ** 2, axis=-1))


def gravitational_energy(params: Params, state):
    """-sum m x . g over the mobile grains (mg d; zero at the origin)."""
    return -jnp.sum(_mobile_mass(state) * (state.position @ params.gravity))


def _kin(scene, state):
    v, w = state.velocity, state.angular_velocity
    return kinematics(state.position, v, v, w, w, state.radius, state.mass, state.frozen, scene.frozen_mass,
                      state.position_residual)


def pair_energies(scene: Scene, params: Params, state):
    """Elastic energy of each grain-grain contact per neighbour slot (N, K) (mg d): every
    pair appears in both of its grains' rows, each with half its energy."""
    kin = _kin(scene, state)
    _, geom, _ = pair_geometry(scene, params, kin, state.neighbor.idx)
    return 0.5 * C.stored_energy(scene.contact, params, geom, components(state.history, scene.contact))


def contact_energy(scene: Scene, params: Params, state):
    """Elastic energy stored in all contacts, grain-grain and grain-wall (mg d)."""
    e = jnp.sum(pair_energies(scene, params, state)) if state.neighbor is not None else 0.0
    if scene.walls:
        geom, _ = wall_geometry(scene, params, _kin(scene, state))
        e = e + jnp.sum(C.stored_energy(scene.contact, params, geom, components(state.wall_history, scene.contact)))
    return e


def total_energy(scene: Scene, params: Params, state):
    """Kinetic + gravitational + contact energy (mg d)."""
    trans, rot = kinetic_energy(state)
    return trans + rot + gravitational_energy(params, state) + contact_energy(scene, params, state)
