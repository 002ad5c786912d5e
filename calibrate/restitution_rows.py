"""Normal-impact targets as the exact rows of a flow-rule fit (`secant`): beside the
flows, a table of restitution data (`targets.Restitution`) fixes the normal damping
gamma_n, which the flows barely see.

Each row is the engine's binary collision of two equal unit spheres (d = 1, m = 1,
m_eff = 1/2), or with `wall` of one unit sphere on a flat wall (m_eff = 1, as
`calibrate restitution --wall`: a drop test on a plate), under the chutes' normal law
and stiffness (`collisions.CollisionModel`, at its default resolution of 200 steps per
contact: the contact law itself, not the chutes' time step). Its residual is that of
`calibrate restitution` (`collisions.residuals_of`: (simulated - measured) / sigma, in
log form for e_n, t_c and max_overlap; sigma from the table, else
`collisions.DEFAULT_SIGMA`), and its Jacobian in the fitted coefficients is exact
(forward-mode automatic differentiation through the collision). A normal impact does
not involve mu or mu_roll: their columns are zero, so the secant fit never pools
those zeros with the flows' slopes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import collisions as C
from .setup import ImpactSetup
from .targets import RESTITUTION_COLUMNS, Restitution

SEEN = ("k_n", "gamma_n")  # the coefficients a normal impact of the law depends on


class RestitutionRows:
    """The exact rows at a point: `rows(point)` -> dict(residuals (m,), jacobian (m, P) in
    the order of `names`, separated (every collision ended), predicted (observable ->
    per-row values)). `material`: the chutes' contact law (keys k_n, gamma_n, normal,
    limit_damping); the point's values replace its gamma_n (k_n is not fitted here).
    `wall`: the impacts are a sphere on a flat wall instead of two equal spheres."""

    def __init__(self, targets: Restitution, material: dict, names, wall: bool = False):
        self.targets, self.names = targets, tuple(names)
        setup = ImpactSetup(model=material.get("normal", "hooke"), wall=bool(wall),
                            limit_damping=bool(material.get("limit_damping")))
        self.base = {k: float(material[k]) for k in SEEN}
        self.model = C.CollisionModel(targets, setup, self.base)
        self.entering = [n for n in self.names if n in SEEN]
        dtype = self.model.rows.params.dt.dtype
        base = {k: jnp.asarray(v, dtype) for k, v in self.base.items()}
        entering = self.entering

        def material_of(x):
            return dict(base, **{n: x[i] for i, n in enumerate(entering)})

        def evaluate(rows, x):
            pred = C.predict(rows, material_of(x))
            jac = jax.jacfwd(lambda y: C.residuals(rows, material_of(y)))(x)
            return C.residuals_of(rows, pred), jac, pred

        self._evaluate = jax.jit(evaluate)
        self._dtype = dtype

    def __call__(self, point: dict) -> dict:
        x = jnp.asarray([point[n] for n in self.entering], self._dtype)
        res, jac, pred = self._evaluate(self.model.rows, x)
        res, jac = np.asarray(res, float), np.asarray(jac, float).reshape(len(res), len(self.entering))
        full = np.zeros((len(res), len(self.names)))
        for i, n in enumerate(self.entering):
            full[:, self.names.index(n)] = jac[:, i]
        if not (np.all(np.isfinite(res)) and np.all(np.isfinite(full))):
            raise ValueError(f"the impact rows at {point} gave a non-finite residual or slope")
        return dict(residuals=res.tolist(), jacobian=full.tolist(), separated=bool(np.all(pred["separated"])),
                    predicted={k: np.asarray(pred[k], float).tolist() for k in self.model.observables})

    def report(self, exact: dict) -> list:
        """One row per impact: v_normal, and per observable the prediction and the
        measurement (None where not measured)."""
        data = self.model.data()
        rows = []
        for i, v in enumerate(np.asarray(self.targets.v_normal, float)):
            row = dict(v_normal=float(v))
            for k in self.model.observables:
                row[k] = exact["predicted"][k][i]
                row[f"{k}_measured"] = None if np.isnan(data[k][i]) else float(data[k][i])
            rows.append(row)
        return rows


def targets_to_dict(t: Restitution) -> dict:
    col = lambda a: None if a is None else [None if np.isnan(x) else float(x) for x in a]
    return dict({c.name: col(getattr(t, c.name)) for c in RESTITUTION_COLUMNS}, source=t.source)


def targets_from_dict(d) -> Restitution:
    col = lambda a: None if a is None else [np.nan if x is None else x for x in a]
    return Restitution(**{k: col(v) for k, v in d.items() if k != "source"}, source=d["source"])
