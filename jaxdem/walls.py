"""Wall shapes: static geometry (hashable, part of the `Scene`) with one differentiable
parameter each in `Params.wall_offset` (d):

- `PlaneWall(normal)`: the plane {x : normal . x = offset}; grains on the + side.
- `CylinderWall(center)`: the inside of the cylinder of radius offset about the
  vertical axis through (cx, cy) (a silo).
- `ConeWall(center, z0, half_angle)`: the inside of the cone about the vertical axis
  through (cx, cy) with radius offset at height z0, widening upward at `half_angle`
  degrees from the vertical (a hopper); it ends at z0 in a rounded rim around the
  orifice of radius offset.

`surface` gives, per grain, the height of its centre above the surface (distance,
positive on the grains' side), the unit normal from the wall to the grain, on the
component arrays the force code uses, and the wall's radius R_w in the contact's
R_eff = R_i R_w / (R_i + R_w) (m_eff = m_i): None for a plane (R_eff = R_i), and for
the curved walls LAMMPS's convention, R_w = -2 r with r the surface's distance from the
axis at the contact point (negative: the grains are inside; `fix wall/gran ...
zcylinder` and the cone of `fix wall/gran/region`). To first order in R_i / r this is
the Hertz contact's equivalent radius sqrt(R' R'') of a sphere on a concave cylinder
(principal radii R_i and R_i r / (r - R_i)). Only the laws that read R_eff see it:
Hertz as LAMMPS (`hertz_lammps`), rolling and Marshall twisting. The cone's rim is a
flat contact. Geometry is numpy-free of jax at import (the command line's checks build
scenes without importing jax).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


def _jnp():
    import jax.numpy as jnp
    return jnp


def _radial(jnp, position, center):
    """(dx, dy, rho, 1/rho (0 on the axis)) of component arrays about the vertical axis."""
    from .contact.vectors import safe_sqrt
    dx, dy = position[0] - center[0], position[1] - center[1]
    rho2 = dx * dx + dy * dy
    off_axis = rho2 > 0
    rho = safe_sqrt(rho2, off_axis)
    return dx, dy, rho, jnp.where(off_axis, 1.0 / jnp.where(off_axis, rho, 1.0), 0.0)


@dataclasses.dataclass(frozen=True)
class PlaneWall:
    """A flat frictional wall {x : normal . x = offset}; grains live on the + side.

    `normal` is static (a unit 3-vector); the offset is a parameter
    (`Params.wall_offset`, one entry per wall, in d) so it can be differentiated.
    """

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    kind = "plane"

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
            raise ValueError(f"PlaneWall.normal must be a finite non-zero 3-vector, got {self.normal}")
        object.__setattr__(self, "normal", tuple(float(c) for c in n / np.linalg.norm(n)))

    def surface(self, position, offset):
        """Height n . x - offset, the constant normal n, R_w None (flat)."""
        height = sum(p * c for p, c in zip(position, self.normal)) - offset
        return height, tuple(_jnp().full_like(height, c) for c in self.normal), None


@dataclasses.dataclass(frozen=True)
class CylinderWall:
    """Inside of a vertical cylinder about (cx, cy), radius = the wall's offset (d):
    height R - rho, normal -(x - c)/rho (toward the axis), R_w = -2 R."""

    center: tuple[float, float] = (0.0, 0.0)
    kind = "cylinder"

    def __post_init__(self):
        c = np.asarray(self.center, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"CylinderWall.center must be a finite (x, y) pair, got {self.center}")
        object.__setattr__(self, "center", tuple(float(v) for v in c))

    def surface(self, position, offset):
        jnp = _jnp()
        dx, dy, rho, inv = _radial(jnp, position, self.center)
        return offset - rho, (-dx * inv, -dy * inv, jnp.zeros_like(rho)), jnp.full_like(rho, -2.0 * offset)


@dataclasses.dataclass(frozen=True)
class ConeWall:
    """Inside of a vertical cone about (cx, cy): radius R0 (the wall's offset, d) at
    height z0, R0 + (z - z0) tan(half_angle) above. In the (rho, z) plane, with
    u = (rho - R0, z - z0): on the funnel (u . t >= 0, t = (sin a, cos a)) the height is
    u . m and the normal m = (-cos a, sin a); below the rim the nearest surface point is
    the rim: height |u|, normal u/|u|. R_w on the funnel: -2 (rho + height cos a), the
    contact point's distance from the axis; at the rim 0 (flat)."""

    center: tuple[float, float] = (0.0, 0.0)
    z0: float = 0.0
    half_angle: float = 30.0
    kind = "cone"

    def __post_init__(self):
        c = np.asarray(self.center, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"ConeWall.center must be a finite (x, y) pair, got {self.center}")
        if not math.isfinite(self.z0):
            raise ValueError(f"ConeWall.z0 must be finite, got {self.z0}")
        if not 0.0 < self.half_angle < 90.0:
            raise ValueError(f"ConeWall.half_angle must be in (0, 90) degrees, got {self.half_angle}")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "z0", float(self.z0))
        object.__setattr__(self, "half_angle", float(self.half_angle))

    def surface(self, position, offset):
        from .contact.vectors import safe_sqrt
        jnp = _jnp()
        dx, dy, rho, inv = _radial(jnp, position, self.center)
        a = math.radians(self.half_angle)
        u_r, u_z = rho - offset, position[2] - self.z0
        funnel = u_r * math.sin(a) + u_z * math.cos(a) >= 0
        u2 = u_r * u_r + u_z * u_z
        u = safe_sqrt(u2, u2 > 0)
        inv_u = jnp.where(u2 > 0, 1.0 / jnp.where(u2 > 0, u, 1.0), 0.0)
        height = jnp.where(funnel, -u_r * math.cos(a) + u_z * math.sin(a), u)
        n_r = jnp.where(funnel, -math.cos(a), u_r * inv_u)
        n_z = jnp.where(funnel, math.sin(a), u_z * inv_u)
        wall_radius = jnp.where(funnel, -2.0 * (rho + height * math.cos(a)), 0.0)
        return height, (n_r * dx * inv, n_r * dy * inv, n_z), wall_radius


WALLS = {w.kind: w for w in (PlaneWall, CylinderWall, ConeWall)}


def wall_to_dict(wall) -> dict:
    return {"kind": wall.kind, **dataclasses.asdict(wall)}


def wall_from_dict(d: dict):
    """Inverse of `wall_to_dict` (a dict without "kind" is a plane: run files before the
    other shapes)."""
    d = dict(d)
    kind = d.pop("kind", "plane")
    if kind not in WALLS:
        raise ValueError(f"unknown wall kind {kind!r}: one of {tuple(WALLS)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    wall = WALLS[kind](**values)  # validates
    for k, v in values.items():  # re-normalising a unit vector can move it by an ulp (and change the hash)
        object.__setattr__(wall, k, v)
    return wall
