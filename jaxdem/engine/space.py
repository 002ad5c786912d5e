"""Displacement and shift functions for x,y-periodic / z-free, fully periodic and free boxes.

jax-md's `space.periodic` wraps every axis; the chute needs mixed periodicity, so these
follow jax-md's `(displacement_fn, shift_fn)` convention with a per-axis choice. The
minimum image is `d - L round(d / L)` (exactly antisymmetric, which keeps pair forces
equal and opposite to the last bit; faster than `mod` on CPU: docs/performance.md).
"""
from __future__ import annotations

import jax.numpy as jnp


def minimum_image(d, length: float, periodic: bool):
    """Minimum-image of one displacement component `d` (any shape) along an axis."""
    if not periodic:
        return d
    return d - length * jnp.round(d / length)


def make_space(box, periodic):
    """Returns `(displacement_fn, shift_fn)` for a box with per-axis periodicity.

    Args:
      box: (3,) box lengths in d.
      periodic: (3,) bools.
    Returns:
      displacement_fn(Ra, Rb) -> Ra - Rb (minimum image), shapes (..., 3).
      shift_fn(R, dR) -> R + dR, wrapped into [0, L) along periodic axes.
    """
    box = tuple(float(b) for b in box)
    periodic = tuple(bool(p) for p in periodic)

    def displacement_fn(Ra, Rb, **unused_kwargs):
        d = Ra - Rb
        return jnp.stack([minimum_image(d[..., a], box[a], periodic[a]) for a in range(3)], axis=-1)

    def shift_fn(R, dR, **unused_kwargs):
        R = R + dR
        return jnp.stack(
            [R[..., a] - box[a] * jnp.floor(R[..., a] / box[a]) if periodic[a] else R[..., a]
             for a in range(3)], axis=-1)

    return displacement_fn, shift_fn


def two_sum(a, b):
    """s = fl(a + b) and its rounding error e, a + b = s + e exactly (Knuth's TwoSum,
    any magnitudes; XLA does not reassociate floating-point sums)."""
    s = a + b
    b_virtual = s - a
    return s, (a - (s - b_virtual)) + (b - b_virtual)


def make_compensated_shift(box, periodic):
    """Returns shift_fn(R, C, dR) -> (R', C') for compensated positions (exact position R + C):
    R' + C' = R + C + dR with R' = fl(R + C + dR) wrapped into [0, L) along periodic axes
    (the wrap's rounding also goes into C'), |C'| <= ulp(R'). Shapes (..., 3)."""
    box = tuple(float(b) for b in box)
    periodic = tuple(bool(p) for p in periodic)

    def shift_fn(R, C, dR):
        s, e = two_sum(R, dR + C)
        axes = []
        for a in range(3):
            s_a, e_a = s[..., a], e[..., a]
            if periodic[a]:
                s_a, e_wrap = two_sum(s_a, -box[a] * jnp.floor(s_a / box[a]))
                e_a = e_a + e_wrap
            axes.append((s_a, e_a))
        return jnp.stack([p for p, _ in axes], axis=-1), jnp.stack([c for _, c in axes], axis=-1)

    return shift_fn
