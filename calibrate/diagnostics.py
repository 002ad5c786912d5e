"""What a fit's figures show, computed from the model: the fitted curve over a dense
range of impact conditions, and the loss with its gradient along each fitted parameter
(the evidence that the loss is smooth and the gradient right where the fit went)."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import collisions as C
from . import fitting as F
from .collisions import CollisionModel
from .space import ParameterSpace
from .targets import ObliqueImpacts, Restitution


def fitted_curve(model: CollisionModel, material: dict, points: int = 40) -> dict:
    """The kind's observables at `material` over a dense range of conditions: speeds
    from 0.7x the slowest to 1.4x the fastest row (restitution), incidences 0-89
    degrees at the table's first speed (impacts). Returns lists, the condition first."""
    if model.kind == "restitution":
        v = np.geomspace(0.7 * model.v_normal.min(), 1.4 * model.v_normal.max(), points)
        targets, key = Restitution(v_normal=v, e_n=np.full(points, 0.5)), ("v_normal", v)
    else:
        a = np.linspace(0.0, 89.0, points)
        speed = float(np.hypot(model.v_normal[0], model.v_tangential[0]))
        targets = ObliqueImpacts(incidence_deg=a, rebound_angle_deg=np.zeros(points), speed=np.full(points, speed))
        key = ("incidence_deg", a)
    dense = CollisionModel(targets, model.setup, material)
    dtype = dense.rows.params.dt.dtype
    pred = jax.jit(C.predict)(dense.rows, {k: jnp.asarray(v, dtype) for k, v in material.items()})
    out = {key[0]: key[1].tolist()}
    out.update({k: np.asarray(v, float).tolist() for k, v in pred.items() if k != "separated"})
    return out


@functools.partial(jax.jit, static_argnames=("fit", "name"))
def _loss_and_slope(xs, rows, fit, name):
    """Loss and dL/d ln p_name (reverse mode) at a batch of coordinates."""
    value, grad = jax.vmap(jax.value_and_grad(lambda y: F._loss(y, rows, fit)))(xs)
    return value, grad[name]


def loss_profile(model: CollisionModel, space: ParameterSpace, material: dict, name: str,
                 factor: float = 2.0, points: int = 41) -> dict:
    """L and dL/d ln p along fitted parameter `name` over [p / factor, p factor]
    around `material` (others fixed there), with the finite-difference slope of the
    sampled L beside jax's. Returns lists: value, loss, grad, fd_grad."""
    dtype = model.rows.params.dt.dtype
    fit_names = space.fit
    base = {k: (np.log(v) if k in fit_names else v) for k, v in material.items()}
    ln = np.log(material[name]) + np.linspace(-np.log(factor), np.log(factor), points)
    xs = {k: jnp.asarray(ln if k == name else np.full(points, v), dtype) for k, v in base.items()}
    loss, grad = _loss_and_slope(xs, model.rows, fit_names, name)
    loss, grad = np.asarray(loss, float), np.asarray(grad, float)
    return dict(name=name, value=np.exp(ln).tolist(), loss=loss.tolist(), grad=grad.tolist(),
                fd_grad=np.gradient(loss, ln).tolist())
