"""The forward model of collision targets: the engine's own binary collision, one per
table row, as a differentiable function of the material parameters.

Each row is simulated by `jaxdem.scenes.collision.measure` (sphere 0, d = 1, m = 1, against an
equal sphere at rest or a flat wall), vmapped over the rows. Two choices make the
observables smooth in the parameters and accurate enough to calibrate the contact law
itself (not one discretisation of it):

- `contact_edges="window"`: contact forces are weighted by the part of each step's
  impulse window spent in contact, and a new contact's slip is integrated from its
  start (second order at any dt). With LAMMPS's plain sampling e_n jumps by
  ~gamma_n dt whenever t_c/dt crosses an integer (a sawtooth in the parameters whose
  gradient has the wrong sign; README "Known limitations").
- the time step is tied to the law's undamped contact time at the row's normal speed,
  dt = t_0(k_n, v_n) / steps_per_contact, inside the differentiated function (Hooke:
  t_0 = pi sqrt(m_eff/k_n); Hertz: 3.218 (m_eff/k)^(2/5) v_n^(-1/5)), and the contact
  starts half a step after the first one: every candidate the optimiser tries is
  resolved by the same number of steps. gamma_n dt = 2 pi zeta / steps_per_contact
  (zeta = damping ratio < 1) stays far inside the dashpot's stability limit.

At the default 200 steps per contact the simulated Hooke e_n and t_c are within
1e-4 and 3e-5 (relative) of the closed form for e_n in [0.1, 0.99]
(tests/test_calibrate.py): the fitted parameters are those of the contact law.

`Rows` (a pytree: arrays are leaves, the scene and setup static) holds everything the
traced functions read, so compiled fits are reused by every table of the same shape.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem import validate as V
from jaxdem.scenes.collision import Collision, collision_setup, impact_state, measure
from jaxdem.params import NormalParams, TangentialParams

from .setup import ImpactSetup
from .targets import ObliqueImpacts, Restitution, observed, sigma_column

# Assumed measurement errors (one standard deviation) where the table gives none: they
# weight observables against each other and set the scale at which identifiability is
# judged (`calibrate.fitting`). "relative": a fraction of the measured value; "rolling": a
# fraction of the rolling spin 2 v_t,in / d of the incoming tangential velocity.
DEFAULT_SIGMA = {"e_n": ("absolute", 1e-3), "t_c": ("relative", 1e-3), "max_overlap": ("relative", 1e-3),
                 "rebound_angle_deg": ("absolute", 0.1), "vt_ratio": ("absolute", 1e-3),
                 "spin_out": ("rolling", 1e-3)}
POSITIVE_OBSERVABLES = ("e_n", "t_c", "max_overlap")
# The `collision.measure` key of each observable, and the observables of each kind.
_MEASURED = {"e_n": "e_n", "t_c": "t_c", "max_overlap": "max_overlap", "rebound_angle_deg": "rebound_angle",
             "vt_ratio": "vt_ratio", "spin_out": "spin_out"}
KIND_OBSERVABLES = {"restitution": Restitution.OBSERVABLES, "impacts": ObliqueImpacts.OBSERVABLES}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rows:
    """The traced part of a target table: per-row impact conditions (d/tau), the
    measured values, their sigma and weight (1 measured, 0 not) per observable, the
    template collision's params and state (leaves); the collision's scene, the number
    of steps and the setup (static)."""

    v_normal: jax.Array
    v_tangential: jax.Array
    data: dict
    sigma: dict
    weight: dict
    params: object
    state: object
    scene: object = dataclasses.field(metadata=dict(static=True))
    n_steps: int = dataclasses.field(metadata=dict(static=True))
    setup: ImpactSetup = dataclasses.field(metadata=dict(static=True))
    kind: str = dataclasses.field(metadata=dict(static=True))
    observables: tuple = dataclasses.field(metadata=dict(static=True))

    @property
    def collision(self) -> Collision:
        return Collision(self.scene, self.params, self.state, self.n_steps, self.setup.wall)


def contact_time_0(scene, setup: ImpactSetup, k_n, v_n):
    """Undamped binary contact time t_0 (tau) of the law at normal speed v_n."""
    wall = setup.wall
    return V.contact_time(scene, k_n, 0.0, 1.0 if wall else 0.5, r_eff=0.5 if wall else 0.25, impact_speed=v_n)


def time_step(rows: Rows, k_n, v_n):
    """dt = t_0 / steps_per_contact (or the setup's fixed time_step)."""
    if rows.setup.time_step is not None:
        return jnp.asarray(rows.setup.time_step, rows.params.dt.dtype) + 0.0 * k_n
    return contact_time_0(rows.scene, rows.setup, k_n, v_n) / rows.setup.steps_per_contact


def row_params(rows: Rows, material: dict, v_n):
    """jaxdem Params of one row: the template's, with the material and the row's dt."""
    p = rows.params
    f = lambda x: jnp.asarray(x, p.dt.dtype)
    k_n = f(material["k_n"])
    tangential = None
    if p.tangential is not None:
        tangential = TangentialParams(k_t=f(material["k_t_ratio"]) * k_n,
                                      gamma_t=f(material["gamma_t"]) if rows.setup.tangential_damping else None,
                                      mu=f(material["mu"]))
    return p.replace(normal=NormalParams(k_n, f(material["gamma_n"])), tangential=tangential,
                     dt=f(time_step(rows, k_n, v_n)))


def simulate(rows: Rows, material: dict) -> dict:
    """All `collision.measure` outputs per row, (n_rows,) arrays (incl. `separated`)."""
    col = rows.collision

    def one(v_n, v_t):
        params = row_params(rows, material, v_n)
        return measure(col, params, impact_state(col, params.dt, v_n, v_t))

    return jax.vmap(one)(rows.v_normal, rows.v_tangential)


def predict(rows: Rows, material: dict) -> dict:
    """Simulated observables of the table's kind per row, plus `separated`."""
    out = simulate(rows, material)
    pred = {k: out[_MEASURED[k]] for k in KIND_OBSERVABLES[rows.kind]}
    pred["separated"] = out["separated"]
    return pred


def residuals_of(rows: Rows, pred: dict) -> jnp.ndarray:
    """Residuals (n_observables x n_rows, zero where not measured): (prediction - data)
    / sigma, and for the positive observables (e_n, t_c, max_overlap) its log form
    ln(prediction / data) data / sigma, equal to first order near the data and steep
    where the prediction collapses (an over-damped candidate's e_n -> 0)."""
    parts = []
    for k in rows.observables:
        p, d, s, w = pred[k], rows.data[k], rows.sigma[k], rows.weight[k]
        if k in POSITIVE_OBSERVABLES:
            r = jnp.log(jnp.maximum(p, jnp.finfo(p.dtype).tiny) / d) * (d / s)
        else:
            r = (p - d) / s
        parts.append(jnp.where(w > 0, r, 0.0))
    return jnp.concatenate(parts)


def residuals(rows: Rows, material: dict) -> jnp.ndarray:
    return residuals_of(rows, predict(rows, material))


# Simulated time in undamped contact times t_0: the entry half step, the contact and
# free flight after it. A damped Hooke contact lasts t_0 / sqrt(1 - zeta^2): 1.24 t_0
# at e_n = 0.1, 2.4 t_0 at e_n = 1e-3 (zeta = 0.91). Candidates more damped than that
# do not separate in time, which the fit's result reports. Independent of the data, so
# that tables of one shape share compiled code.
COVER = 5.0


def n_steps(setup: ImpactSetup, scene=None, k_n=None, v_n=None) -> int:
    """COVER t_0 in steps (with a fixed time_step: t_0 of the start k_n, slowest row)."""
    if setup.time_step is None:
        return int(math.ceil(COVER * setup.steps_per_contact)) + 2
    return int(math.ceil(COVER * float(contact_time_0(scene, setup, k_n, v_n)) / setup.time_step)) + 2


def default_sigma(name, data, v_t):
    kind, value = DEFAULT_SIGMA[name]
    if kind == "absolute":
        return np.full_like(data, value)
    if kind == "relative":
        return value * np.maximum(np.abs(data), 1e-300)
    return value * np.maximum(2.0 * np.abs(v_t), 1e-12)


class CollisionModel:
    """A target table under a setup: the traced `rows` and what the host needs to
    report (targets, which sigmas the table gave, the number of measured values)."""

    def __init__(self, targets, setup: ImpactSetup, material: dict):
        self.targets, self.setup = targets, setup
        if isinstance(targets, Restitution):
            kind = "restitution"
            v_n = targets.v_normal
            v_t = np.zeros_like(v_n)
        elif isinstance(targets, ObliqueImpacts):
            kind = "impacts"
            if not setup.friction:
                raise ValueError("oblique impacts need a frictional setup (friction=True)")
            speed = np.full(targets.n_rows, setup.speed) if targets.speed is None else targets.speed
            speed = np.where(np.isnan(speed), setup.speed, speed)
            a = np.deg2rad(targets.incidence_deg)
            v_n, v_t = speed * np.cos(a), speed * np.sin(a)
        else:
            raise TypeError(f"unknown target kind {type(targets).__name__}")
        self.kind, self.v_normal, self.v_tangential = kind, v_n, v_t
        self.observables = tuple(k for k in targets.OBSERVABLES if observed(targets, k) is not None)
        data, sigma, weight, self.sigma_given = {}, {}, {}, {}
        for k in self.observables:
            mask = observed(targets, k)
            d = np.where(mask, getattr(targets, k), 1.0)
            given = getattr(targets, sigma_column(k), None)
            s = default_sigma(k, d, v_t)
            if given is not None:
                s = np.where(np.isnan(given), s, given)
            data[k], sigma[k], weight[k] = d, np.where(mask, s, 1.0), mask.astype(float)
            self.sigma_given[k] = given is not None and bool(np.all(~np.isnan(given[mask])))
        self.n_observations = int(sum(w.sum() for w in weight.values()))
        m = material
        # template collision (host): scene, state layout; rows set kinematics and dt
        k_t = float(m["k_t_ratio"]) * float(m["k_n"]) if setup.friction else None
        probe = dict(model=setup.model, wall=setup.wall, friction=setup.friction,
                     tangential_damping=setup.tangential_damping, limit_damping=setup.limit_damping,
                     integrator=setup.integrator, contact_edges=setup.contact_edges)
        col = collision_setup(k_n=float(m["k_n"]), gamma_n=float(m["gamma_n"]), k_t=k_t,
                              gamma_t=float(m.get("gamma_t", 0.0)), mu=float(m.get("mu", 0.0)),
                              v_normal=float(np.max(v_n)), dt=1e-6, force_dt=True, **probe)
        dtype = col.params.dt.dtype
        f = lambda a: jnp.asarray(a, dtype)
        self.rows = Rows(v_normal=f(v_n), v_tangential=f(v_t), data=jax.tree.map(f, data),
                         sigma=jax.tree.map(f, sigma), weight=jax.tree.map(f, weight), params=col.params,
                         state=col.state, scene=col.scene,
                         n_steps=n_steps(setup, col.scene, float(m["k_n"]), float(np.min(v_n))),
                         setup=setup, kind=kind, observables=self.observables)

    def simulated(self, material: dict) -> dict:
        """The kind's observables per row simulated at `material` (numpy): synthetic
        data at these conditions, e.g. to check identifiability before an experiment."""
        dtype = self.rows.params.dt.dtype
        pred = jax.jit(predict)(self.rows, {k: jnp.asarray(v, dtype) for k, v in material.items()})
        return {k: np.asarray(v, float) for k, v in pred.items()}

    def data(self) -> dict:
        """Measured values per observable (NaN where not measured)."""
        return {k: np.where(np.asarray(self.rows.weight[k]) > 0, np.asarray(self.rows.data[k]), np.nan)
                for k in self.observables}
