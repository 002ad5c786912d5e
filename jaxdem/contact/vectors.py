"""3-vectors as tuples (x, y, z) of arrays of any shape, and guarded square roots.

The pair kernel is memory-bound: separate component arrays are faster than (..., 3)
arrays (docs/performance.md). Every sqrt and division in the contact law is double-`where` guarded,
so gradients are finite at zero overlap, zero slip and zero force.
"""
from __future__ import annotations

import jax.numpy as jnp


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def scale(s, a):
    return (s * a[0], s * a[1], s * a[2])


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def where(mask, a, b=0.0):
    """Componentwise jnp.where(mask, a, b) (b a vector or a scalar)."""
    bb = b if isinstance(b, tuple) else (b, b, b)
    return tuple(jnp.where(mask, x, y) for x, y in zip(a, bb))


def project(a, n):
    """a minus its component along the unit vector n (into the tangent plane)."""
    return sub(a, scale(dot(a, n), n))


def safe_sqrt(x, mask):
    """sqrt(x) where mask, 0 elsewhere; the gradient is finite everywhere."""
    return jnp.where(mask, jnp.sqrt(jnp.where(mask, x, 1.0)), 0.0)
