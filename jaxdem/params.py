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
class RollingParams:
    """Rolling resistance (`contact.rolling.SDSRolling`): k_roll spring (mg/d),
    gamma_roll dashpot (m/tau), mu_roll cap coefficient (dimensionless)."""

    k_roll: jax.Array
    gamma_roll: jax.Array
    mu_roll: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TwistingParams:
    """Twisting resistance (`contact.twisting.SDSTwisting`): k_twist spring (mg d per
    rad), gamma_twist dashpot (m d^2/tau), mu_twist cap (d)."""

    k_twist: jax.Array
    gamma_twist: jax.Array
    mu_twist: jax.Array


GROUPS = {"rolling": RollingParams, "twisting": TwistingParams}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """All differentiable parameters of a scene.

    Attributes:
      normal: `NormalParams`.
      tangential: `TangentialParams`, or None in a frictionless scene.
      dt: time step (tau), scalar.
      gravity: (3,) acceleration (g).
      wall_offset: (n_walls,) each wall's parameter (d, `walls`): a plane's offset
        {x : n . x = offset}, a cylinder's radius, a cone's orifice radius.
      rolling, twisting: `RollingParams`, `TwistingParams`, or None where the scene has
        no such sub-model (Marshall twisting has no parameters of its own: None).
    """

    normal: NormalParams
    tangential: Optional[TangentialParams]
    dt: jax.Array
    gravity: jax.Array
    wall_offset: jax.Array
    rolling: Optional[RollingParams] = None
    twisting: Optional[TwistingParams] = None

    def replace(self, **changes) -> "Params":
        return dataclasses.replace(self, **changes)


def make_params(scene: Scene, *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5,
                dt=1e-4, gravity=(0.0, 0.0, -1.0), wall_offset=None, dtype=None, **resistance) -> Params:
    """Builds `Params` for `scene`, defaulting to the Silbert (2001) reference grain.

    k_t defaults to (2/7) k_n. Tangential parameters are dropped when the scene is
    frictionless, gamma_t when it has no tangential dashpot (then gamma_t must be 0);
    every value given is range-checked either way (`validate.check_material`).
    `resistance`: the parameters the scene's rolling and twisting sub-models declare
    (k_roll, gamma_roll, mu_roll; k_twist, gamma_twist, mu_twist), required when the
    sub-model is on, refused when it is off. `dtype` defaults to float64 when x64 is
    enabled, else float32.
    """
    V.check_material(k_n, gamma_n, k_t, gamma_t, mu, dt)
    if dtype is None:
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    f = lambda v: jnp.asarray(v, dtype=dtype)
    if k_t is None:
        k_t = 2.0 / 7.0 * np.asarray(k_n)
    n_walls = len(scene.walls)
    if wall_offset is None:
        curved = [w.kind for w in scene.walls if w.kind != "plane"]
        if curved:
            raise ValueError(f"wall_offset is required with {' and '.join(curved)} walls (their radii, d)")
        wall_offset = np.zeros(n_walls)
    wall_offset = np.asarray(wall_offset, dtype=float).reshape(-1)
    if wall_offset.shape != (n_walls,):
        raise ValueError(f"wall_offset must have one entry per wall ({n_walls}), got {wall_offset.shape[0]}")
    V.check_wall_offset(scene, wall_offset)
    if scene.friction and not scene.tangential_damping and np.any(np.asarray(gamma_t) != 0):
        raise ValueError(f"gamma_t must be 0 in a scene with tangential_damping=False, got {gamma_t}")
    tangential = (TangentialParams(f(k_t), f(gamma_t) if scene.tangential_damping else None, f(mu))
                  if scene.friction else None)
    groups = {}
    declared = {p.name: p for p in scene.contact.parameters if p.group in GROUPS}
    for name in resistance:
        if name not in declared:
            raise ValueError(f"{name}: not a parameter of this scene's contact model (rolling={scene.rolling!r}, "
                             f"twisting={scene.twisting!r})")
    for group, cls in GROUPS.items():
        names = [p.name for p in declared.values() if p.group == group]
        if not names:
            continue
        missing = [k for k in names if resistance.get(k) is None]
        if missing:
            raise ValueError(f"{', '.join(missing)}: required by {group}={getattr(scene, group)!r} (no default)")
        for k in names:
            p = declared[k]
            V.check_range(k, resistance[k], p.low, low_open=p.low_open)
        groups[group] = cls(**{k: f(resistance[k]) for k in names})
    return Params(NormalParams(f(k_n), f(gamma_n)), tangential, f(dt),
                  f(np.asarray(gravity, dtype=float).reshape(3)), f(wall_offset), **groups)
