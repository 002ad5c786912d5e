"""Material and run parameters: a pytree of float arrays (what optax, grad and vmap see).

Units: grain diameter d = 1, grain mass m = 1, gravity g = 1, tau = sqrt(d/g).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import validate as V
from .scene import Scene


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NormalParams:
    """k_n: normal stiffness (mg/d for Hooke; mg/d per sqrt-strain factor for Hertz).
    gamma_n: normal damping rate, 1/tau (force = gamma_n m_eff v_n)."""

    k_n: jax.Array
    gamma_n: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TangentialParams:
    """k_t: tangential history-spring stiffness (mg/d); gamma_t: tangential damping
    rate (1/tau), None when the scene has no tangential dashpot; mu: Coulomb friction
    coefficient (dimensionless)."""

    k_t: jax.Array
    gamma_t: Optional[jax.Array]
    mu: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """All differentiable parameters of a scene.

    Attributes:
      normal: `NormalParams`.
      tangential: `TangentialParams`, or None in a frictionless scene.
      dt: time step (tau), scalar.
      gravity: (3,) acceleration (g).
      wall_offset: (n_walls,) plane offsets (d), wall i is {x : n_i . x = offset_i}.
    """

    normal: NormalParams
    tangential: Optional[TangentialParams]
    dt: jax.Array
    gravity: jax.Array
    wall_offset: jax.Array

    def replace(self, **changes) -> "Params":
        return dataclasses.replace(self, **changes)


def make_params(scene: Scene, *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5,
                dt=1e-4, gravity=(0.0, 0.0, -1.0), wall_offset=None, dtype=None) -> Params:
    """Builds `Params` for `scene`, defaulting to the Silbert (2001) reference grain.

    k_t defaults to (2/7) k_n. Tangential parameters are dropped when the scene is
    frictionless, gamma_t when it has no tangential dashpot (then gamma_t must be 0);
    every value given is range-checked either way (`validate.check_material`).
    `dtype` defaults to float64 when x64 is enabled, else float32.
    """
    V.check_material(k_n, gamma_n, k_t, gamma_t, mu, dt)
    if dtype is None:
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    f = lambda v: jnp.asarray(v, dtype=dtype)
    if k_t is None:
        k_t = 2.0 / 7.0 * np.asarray(k_n)
    n_walls = len(scene.walls)
    if wall_offset is None:
        wall_offset = np.zeros(n_walls)
    wall_offset = np.asarray(wall_offset, dtype=float).reshape(-1)
    if wall_offset.shape != (n_walls,):
        raise ValueError(f"wall_offset must have one entry per wall ({n_walls}), got {wall_offset.shape[0]}")
    if scene.friction and not scene.tangential_damping and np.any(np.asarray(gamma_t) != 0):
        raise ValueError(f"gamma_t must be 0 in a scene with tangential_damping=False, got {gamma_t}")
    tangential = (TangentialParams(f(k_t), f(gamma_t) if scene.tangential_damping else None, f(mu))
                  if scene.friction else None)
    return Params(NormalParams(f(k_n), f(gamma_n)), tangential, f(dt),
                  f(np.asarray(gravity, dtype=float).reshape(3)), f(wall_offset))
