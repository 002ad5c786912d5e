"""Forces and torques on every grain from grain-grain and grain-wall contacts.

Data flow: positions, half-step velocities (slip integration) and damping velocities
-> gather partner data over the Dense neighbour list (N, K) into one
`contact.Geometry` and `contact.Relative` -> `contact.evaluate` (the scene's contact
model) -> sum over slots -> (N, 3) force, torque and the new (N, K, H) history (H
components per contact, `ContactModel.history_size`). Walls do the same on (N, W).
Each grain's row is summed on its own (full list, no scatter), so the forces on i and
j are exact negatives of each other.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp

from .. import contact as C
from ..backend import interleave, materialize
from ..params import Params
from ..scene import PRECONTACT_MARGIN, Scene
from .space import minimum_image


class Kinematics(NamedTuple):
    """Per-grain data the contact law needs, as (N,) component tuples.
    v_step/w_step: half-step velocities (integrated into the slip);
    v_damp/w_damp: velocities seen by the dashpots (w_damp None without the
    tangential dashpot)."""

    position: tuple
    v_step: tuple
    v_damp: tuple
    w_step: Optional[tuple]
    w_damp: Optional[tuple]
    radius: jnp.ndarray
    inv_mass: jnp.ndarray
    frozen: Optional[jnp.ndarray]  # None in a scene without frozen grains
    residual: Optional[tuple] = None  # position rounding errors (Scene.compensated_positions)


class Forces(NamedTuple):
    force: jnp.ndarray            # (N, 3) contact force, mg
    torque: Optional[jnp.ndarray]  # (N, 3)
    history: Optional[jnp.ndarray]
    wall_history: Optional[jnp.ndarray]


def _split(a):
    return (a[:, 0], a[:, 1], a[:, 2])


def components(history, model):
    """The (..., H) contact history as a tuple of its H component arrays (None without history)."""
    return None if history is None else tuple(history[..., h] for h in range(model.history_size))


def kinematics(position, v_step, v_damp, w_step, w_damp, radius, mass, frozen, frozen_mass="infinite",
               residual=None) -> Kinematics:
    """The contact law's per-grain inputs; frozen grains act with infinite mass
    (`Scene.frozen_mass` "infinite", inverse mass 0) or their own ("own"); `residual`
    (N, 3): `State.position_residual` (compensated positions) or None."""
    inv_mass = 1.0 / mass if frozen is None or frozen_mass == "own" else jnp.where(frozen, 0.0, 1.0 / mass)
    sp = lambda a: None if a is None else _split(a)
    return Kinematics(_split(position), _split(v_step), _split(v_damp), sp(w_step), sp(w_damp),
                      radius, inv_mass, frozen, sp(residual))


def _slip(scene, dv, n, r_i, w_i, r_j=None, w_j=None):
    """Tangential relative velocity of the contact point, v_t - (R_i w_i + R_j w_j) x n."""
    v_t = C.sub(dv, C.scale(C.dot(dv, n), n))
    if not scene.rotation:
        return v_t
    rw = C.scale(r_i, w_i)
    if w_j is not None:
        rw = C.add(rw, C.scale(r_j, w_j))
    return C.sub(v_t, C.cross(rw, n))


def _slips(scene, dv_step, dv_damp, n, r_i, w_i, r_j=None, w_j=None):
    """(slip integrated into the history, slip seen by the tangential dashpot or None).
    w_i, w_j: (step, damp) angular velocities of grain i and partner j (w_j None for walls)."""
    slip_step = _slip(scene, dv_step, n, r_i, w_i[0], r_j, None if w_j is None else w_j[0])
    if not scene.tangential_damping:
        return slip_step, None
    if scene.integrator == "lammps":
        return slip_step, slip_step
    return slip_step, _slip(scene, dv_damp, n, r_i, w_i[1], r_j, None if w_j is None else w_j[1])


def _spins(scene, w_i, w_j):
    """(w_i - w_j at the step, at the damping velocity or None) for rolling/twisting
    (None without them). w_i, w_j: (step, damp) tuples (w_j None for walls)."""
    if not scene.contact.spins:
        return None, None
    rel = lambda a, b: a if b is None else C.sub(a, b)
    step = rel(w_i[0], None if w_j is None else w_j[0])
    damp = None if w_i[1] is None else rel(w_i[1], None if w_j is None else w_j[1])
    return step, damp


def _row_sums(out, n, r_i):
    """Sums over the slots of each row: force (N, 3) and, with rotation (r_i given),
    torque (N, 3) = sum -R_i n x f_t + the rolling/twisting torques."""
    f = C.scale(out.f_n, n)
    if out.f_t is not None:
        f = C.add(f, out.f_t)
    force = jnp.stack([jnp.sum(c, axis=1) for c in f], axis=-1)
    if r_i is None:
        return force, None
    tau = C.scale(-r_i, C.cross(n, out.f_t))
    if out.torque is not None:
        tau = C.add(tau, out.torque)
    return force, jnp.stack([jnp.sum(c, axis=1) for c in tau], axis=-1)


def pair_geometry(scene: Scene, params: Params, kin: Kinematics, idx):
    """Grain-grain contact geometry per slot of a Dense neighbour list idx (N, K),
    padding N. Returns (branch vector x_i - x_j (minimum image) as an (N, K) component
    tuple, d; `contact.Geometry`; `contact.Relative`)."""
    n_part = idx.shape[0]
    valid = idx < n_part
    # Per-grain inputs written once: XLA CPU otherwise fuses their producers (e.g. the
    # extrapolated damping velocity) into every gather and computes them K times per
    # grain (docs/performance.md).
    kin = Kinematics(*materialize(tuple(kin), params.dt == params.dt))
    g = lambda a: a[idx]  # padding gathers particle N-1; masked by `valid` below
    col = lambda a: a[:, None]
    d = tuple(minimum_image(col(kin.position[a]) - g(kin.position[a]), scene.box[a], scene.periodic[a])
              for a in range(3))
    if kin.residual is not None:  # compensated positions: the difference of the exact positions
        d = tuple(d[a] + (col(kin.residual[a]) - g(kin.residual[a])) for a in range(3))
    # a monodisperse scene's partners have the grain's own radius (and, without frozen
    # grains, its mass): the same numbers without the gathers (docs/performance.md)
    r_i = col(kin.radius)
    r_j = r_i if scene.monodisperse else g(kin.radius)
    rsum = r_i + r_j
    r2 = C.dot(d, d)
    inv_m_i = col(kin.inv_mass)
    inv_m_sum = inv_m_i + (inv_m_i if scene.monodisperse and not scene.frozen_grains
                           else g(kin.inv_mass))  # 0 only for frozen-frozen pairs
    # every listed pair closer than the contact distance plus the pre-contact margin
    reach = rsum + PRECONTACT_MARGIN * scene.max_diameter
    real = valid & (r2 > 0) & (r2 < reach * reach) & (inv_m_sum > 0)
    if scene.frozen_mass == "own" and kin.frozen is not None:  # frozen-frozen pairs: no contact
        real = real & ~(col(kin.frozen) & g(kin.frozen))
    r = C.safe_sqrt(r2, real)
    inv_r = jnp.where(real, 1.0 / jnp.where(real, r, 1.0), 0.0)
    n = C.scale(inv_r, d)
    overlap = jnp.where(real, rsum - r, 0.0)
    contact = real & (overlap > 0)
    m_eff = jnp.where(real, 1.0 / jnp.where(real, inv_m_sum, 1.0), 0.0)
    r_eff = r_i * r_j / rsum
    geom = C.Geometry(n, overlap, contact, real, r_eff, m_eff)

    dv_damp = tuple(col(kin.v_damp[a]) - g(kin.v_damp[a]) for a in range(3))
    rel = C.Relative(C.dot(dv_damp, n))
    if scene.friction:
        dv_step = tuple(col(kin.v_step[a]) - g(kin.v_step[a]) for a in range(3))
        wi = lambda w: None if w is None else tuple(col(c) for c in w)
        wj = lambda w: None if w is None else tuple(g(c) for c in w)
        w_i, w_j = (wi(kin.w_step), wi(kin.w_damp)), (wj(kin.w_step), wj(kin.w_damp))
        slip_step, slip_damp = _slips(scene, dv_step, dv_damp, n, r_i, w_i, r_j, w_j)
        slip_step, slip_damp = materialize((slip_step, slip_damp), params.dt == params.dt)
        rel = rel._replace(slip_step=slip_step, slip_damp=slip_damp)
        if scene.contact.spins:
            spin_step, spin_damp = _spins(scene, w_i, w_j)
            rel = rel._replace(spin_step=spin_step, spin_damp=spin_damp)
    return d, geom, rel


def pair_contacts(scene: Scene, params: Params, kin: Kinematics, idx, history):
    """Per-slot grain-grain contacts over a Dense neighbour list idx (N, K), padding N.

    Returns:
      (branch vector x_i - x_j (minimum image) as an (N, K) component tuple, d;
       unit normal tuple; `contact.ContactOut` on grain i from slot k, zero on
       padding and non-contacts).
    """
    d, geom, rel = pair_geometry(scene, params, kin, idx)
    return d, geom.normal, C.evaluate(scene.contact, params, geom, rel, components(history, scene.contact))


def pair_forces(scene: Scene, params: Params, kin: Kinematics, idx, history) -> Forces:
    """Grain-grain contact forces summed per grain over the Dense list idx (N, K)."""
    _, n, out = pair_contacts(scene, params, kin, idx, history)
    force, torque = _row_sums(out, n, kin.radius[:, None] if scene.rotation else None)
    new_hist = None if out.history is None else interleave(out.history)
    return Forces(force, torque, new_hist, None)


def _wall_r_eff(r_i, wall_radius):
    """R_eff = R_i R_w / (R_i + R_w) of a grain against a wall of radius R_w (`walls`:
    negative for concave walls, 0 for a flat contact: R_eff = R_i), (N, W)."""
    den = r_i + wall_radius
    curved = (wall_radius != 0) & (den != 0)
    return jnp.where(curved, r_i * wall_radius / jnp.where(curved, den, 1.0), r_i)


def wall_geometry(scene: Scene, params: Params, kin: Kinematics):
    """Grain-wall contact geometry on (N, W) (m_eff = m_i; R_eff = R_i on planes, from
    the wall's radius on curved walls: `walls`): (`contact.Geometry`, `contact.Relative`)."""
    col = lambda a: a[:, None]
    r_i = col(kin.radius)
    if all(w.kind == "plane" for w in scene.walls):  # constant normals: one product for all walls
        normals = [w.normal for w in scene.walls]
        n = tuple(jnp.asarray([nw[a] for nw in normals], dtype=kin.radius.dtype)[None, :] for a in range(3))
        height = C.dot(tuple(col(c) for c in kin.position), n) - params.wall_offset[None, :]
        r_eff = jnp.broadcast_to(r_i, height.shape)
    else:  # per wall: its surface's height, normal and radius at each grain, as (N, W) columns
        columns = [w.surface(tuple(col(c) for c in kin.position), params.wall_offset[k])
                   for k, w in enumerate(scene.walls)]
        height = jnp.concatenate([h for h, _, _ in columns], axis=1)
        n = tuple(jnp.concatenate([nw[a] for _, nw, _ in columns], axis=1) for a in range(3))
        r_eff = jnp.concatenate([r_i + jnp.zeros_like(h) if rw is None else _wall_r_eff(r_i, rw)
                                 for h, _, rw in columns], axis=1)
    if kin.residual is not None:  # compensated positions: the height moves with the normal
        height = height + C.dot(tuple(col(c) for c in kin.residual), n)
    overlap_raw = r_i - height
    real = overlap_raw > -PRECONTACT_MARGIN * scene.max_diameter
    if kin.frozen is not None:
        real = real & ~col(kin.frozen)
    overlap = jnp.where(real, overlap_raw, 0.0)
    contact = real & (overlap > 0)
    m_eff = jnp.where(real, 1.0 / jnp.where(real, col(kin.inv_mass), 1.0), 0.0)
    n_full = tuple(jnp.broadcast_to(c, overlap.shape) for c in n)
    geom = C.Geometry(n_full, overlap, contact, real, r_eff, m_eff)
    dv_damp = tuple(col(c) for c in kin.v_damp)
    rel = C.Relative(C.dot(dv_damp, n_full))
    if scene.friction:
        wi = lambda w: None if w is None else tuple(col(c) for c in w)
        v_step = tuple(col(c) for c in kin.v_step)
        w_i = (wi(kin.w_step), wi(kin.w_damp))
        slip_step, slip_damp = _slips(scene, v_step, dv_damp, n_full, r_i, w_i)
        spin_step, spin_damp = _spins(scene, w_i, None)
        rel = rel._replace(slip_step=slip_step, slip_damp=slip_damp, spin_step=spin_step, spin_damp=spin_damp)
    return geom, rel


def wall_forces(scene: Scene, params: Params, kin: Kinematics, wall_history) -> Forces:
    """Grain-wall contacts on (N, W): the grains' law with `wall_geometry`'s R_eff, m_eff = m_i."""
    geom, rel = wall_geometry(scene, params, kin)
    out = C.evaluate(scene.contact, params, geom, rel, components(wall_history, scene.contact))
    force, torque = _row_sums(out, geom.normal, kin.radius[:, None] if scene.rotation else None)
    new_hist = None if out.history is None else interleave(out.history)
    return Forces(force, torque, None, new_hist)


def total_forces(scene: Scene, params: Params, kin: Kinematics, neighbor, history, wall_history) -> Forces:
    """All contact forces (N, 3), torques (N, 3) and updated histories."""
    n_part = kin.radius.shape[0]
    dtype = kin.radius.dtype
    force = jnp.zeros((n_part, 3), dtype)
    torque = jnp.zeros((n_part, 3), dtype) if scene.rotation else None
    new_hist = new_wall_hist = None
    if neighbor is not None:
        pf = pair_forces(scene, params, kin, neighbor.idx, history)
        force, torque, new_hist = pf.force, pf.torque, pf.history
    if scene.walls:
        wf = wall_forces(scene, params, kin, wall_history)
        force = force + wf.force
        if scene.rotation:
            torque = torque + wf.torque
        new_wall_hist = wf.wall_history
    return Forces(force, torque, new_hist, new_wall_hist)
