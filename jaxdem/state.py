"""Simulation state: a pytree carried through `lax.scan`.

Fields that a scene does not need are None (no leaf, nothing computed): a
frictionless scene has no `history`/`wall_history`, a scene without rotation no
`angular_velocity`/`torque`, a scene without walls no `wall_history`, a "lammps"
integrator no `force_prev`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Attributes (N grains, K neighbour slots, W walls; lengths in d, time in tau):
      position: (N, 3), wrapped into the box along periodic axes.
      velocity: (N, 3) at the full step.
      angular_velocity: (N, 3) rad/tau, or None.
      force: (N, 3) total force at the current positions (contacts + gravity), mg.
      torque: (N, 3), or None.
      force_prev: (2, N, 3) forces one and two steps earlier (extrapolated integrator), or None.
      torque_prev: (2, N, 3), or None.
      history: (N, K, H) contact history per neighbour slot (H components: the contact
        model's `history_slices`, e.g. the elastic tangential displacement), aligned
        with `neighbor.idx`, or None.
      wall_history: (N, W, H), or None.
      radius: (N,) d.  mass: (N,) m.  frozen: (N,) bool (not integrated, infinite mass).
      neighbor: jax-md Dense `NeighborList` (idx (N, K), padding index N), or None (N = 1).
      step: int32 steps taken.
      position_residual: (N, 3) the rounding error of `position` (the exact position is
        position + position_residual, |residual| <= ulp(position)), with
        `Scene.compensated_positions`; else None.
    """

    position: jax.Array
    velocity: jax.Array
    angular_velocity: Optional[jax.Array]
    force: jax.Array
    torque: Optional[jax.Array]
    force_prev: Optional[jax.Array]
    torque_prev: Optional[jax.Array]
    history: Optional[jax.Array]
    wall_history: Optional[jax.Array]
    radius: jax.Array
    mass: jax.Array
    frozen: jax.Array
    neighbor: Any
    step: jax.Array
    position_residual: Optional[jax.Array] = None

    def replace(self, **changes) -> "State":
        return dataclasses.replace(self, **changes)

    @property
    def n_particles(self) -> int:
        return self.position.shape[0]
