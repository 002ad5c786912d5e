"""Packing geometry and contact statistics of a (static) packing (Silbert et al. 2002).

Definitions:
- Contacts: grain pairs with positive overlap (each pair once, i < j), contacts of
  grains with walls, and of mobile grains with frozen grains (which, like walls,
  support but are not counted as grains). Forces are the contact law's at the state
  (nothing integrated): f_n the normal force (+ repulsive), f_t |tangential force|.
- Coordination z of a mobile grain: its number of contacts (walls and frozen grains
  included). Rattlers, removed iteratively: a mobile grain with fewer than k_min
  contacts with non-rattlers (walls and frozen grains always count) is a rattler;
  repeat until none is found. k_min = 4 for frictionless packings; for frictional ones
  an iterated 4 can remove every grain, so k_min = 2 is the default there (say which).
- Mobilisation zeta = |F_t| / (mu |F_n|) per contact; plastic: zeta > 1 - PLASTIC_TOL.
- Isostatic coordination (as many contact constraints as degrees of freedom): 6 for
  frictionless spheres (1 constraint per contact, 3 dof), 4 for frictional ones (3 per
  contact, 6 dof), reached as mu grows large.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import contact as C
from ..engine.forces import components, kinematics, pair_geometry, wall_geometry

PLASTIC_TOL = 1e-6  # zeta > 1 - PLASTIC_TOL: a sliding (plastic) contact
ISOSTATIC_Z = {False: 6.0, True: 4.0}  # frictionless / frictional spheres


def _network(scene, params, state):
    p0 = params.replace(dt=jnp.zeros_like(params.dt))
    kin = kinematics(state.position, state.velocity, state.velocity, state.angular_velocity,
                     state.angular_velocity, state.radius, state.mass, state.frozen, scene.frozen_mass,
                     state.position_residual)
    out = {}
    if state.neighbor is not None:
        _, geom, rel = pair_geometry(scene, p0, kin, state.neighbor.idx)
        res = C.evaluate(scene.contact, p0, geom, rel, components(state.history, scene.contact))
        out["pair"] = (geom.contact, res.f_n, None if res.f_t is None else C.safe_sqrt(C.dot(res.f_t, res.f_t),
                                                                                       geom.contact))
    if scene.walls:
        geom, rel = wall_geometry(scene, p0, kin)
        res = C.evaluate(scene.contact, p0, geom, rel, components(state.wall_history, scene.contact))
        out["wall"] = (geom.contact, res.f_n, None if res.f_t is None else C.safe_sqrt(C.dot(res.f_t, res.f_t),
                                                                                       geom.contact))
    return out


_network_jit = jax.jit(_network, static_argnums=0)


def contact_network(scene, params, state) -> dict:
    """The contacts of a state (host numpy).

    Returns dict: pairs (M, 2) grain indices i < j, pair_fn (M,), pair_ft (M,) (zeros
    without friction), walls (Mw, 2) (grain, wall index), wall_fn, wall_ft (Mw,).
    """
    net = _network_jit(scene, params, state)
    out = dict(pairs=np.zeros((0, 2), int), pair_fn=np.zeros(0), pair_ft=np.zeros(0),
               walls=np.zeros((0, 2), int), wall_fn=np.zeros(0), wall_ft=np.zeros(0))
    if "pair" in net:
        contact, f_n, f_t = (None if a is None else np.asarray(a) for a in net["pair"])
        idx = np.asarray(state.neighbor.idx)
        i, k = np.nonzero(contact)
        j = idx[i, k]
        once = i < j
        out.update(pairs=np.stack([i[once], j[once]], 1), pair_fn=f_n[i, k][once],
                   pair_ft=np.zeros(once.sum()) if f_t is None else f_t[i, k][once])
    if "wall" in net:
        contact, f_n, f_t = (None if a is None else np.asarray(a) for a in net["wall"])
        i, w = np.nonzero(contact)
        out.update(walls=np.stack([i, w], 1), wall_fn=f_n[i, w],
                   wall_ft=np.zeros(len(i)) if f_t is None else f_t[i, w])
    return out


def coordination(network: dict, frozen, k_min: int) -> dict:
    """Contacts per mobile grain and the iterated rattler removal (module docstring).

    Args:
      network: `contact_network`.  frozen: (N,) bool.  k_min: the rattler threshold.
    Returns dict: z (N,) contacts per grain (0 for frozen grains), rattler (N,) bool,
      z_mean (mean z of the mobile grains), z_mean_no_rattlers (mean over the
      non-rattlers of their contacts with non-rattlers), rattler_fraction (of the
      mobile grains), pz (counts of mobile grains with z = 0, 1, ...), k_min.
    """
    frozen = np.asarray(frozen, bool)
    n = len(frozen)
    mobile = ~frozen
    i, j = network["pairs"].T if len(network["pairs"]) else (np.zeros(0, int), np.zeros(0, int))
    support = np.bincount(network["walls"][:, 0], minlength=n) if len(network["walls"]) else np.zeros(n, int)
    support = support + np.bincount(i[frozen[j]], minlength=n) + np.bincount(j[frozen[i]], minlength=n)
    both = mobile[i] & mobile[j]
    i, j = i[both], j[both]

    def counts(keep):
        inner = keep[i] & keep[j]
        return support + np.bincount(i[inner], minlength=n) + np.bincount(j[inner], minlength=n)

    z = np.where(mobile, counts(mobile), 0)
    keep = mobile.copy()
    while True:
        drop = keep & (counts(keep) < k_min)
        if not drop.any():
            break
        keep &= ~drop
    z_keep = counts(keep)
    n_mobile = int(mobile.sum())
    return dict(z=z, rattler=mobile & ~keep, z_mean=float(z[mobile].mean()) if n_mobile else float("nan"),
                z_mean_no_rattlers=float(z_keep[keep].mean()) if keep.any() else float("nan"),
                rattler_fraction=float((mobile & ~keep).sum() / n_mobile) if n_mobile else float("nan"),
                pz=np.bincount(z[mobile], minlength=1), k_min=int(k_min))


def mobilisation(f_t, f_n, mu):
    """zeta = |F_t| / (mu |F_n|) per contact (inf where mu |F_n| = 0 < |F_t|, 0 where both
    vanish) and the plastic fraction, zeta > 1 - PLASTIC_TOL. Returns (zeta, fraction)."""
    f_t, cap = np.abs(np.asarray(f_t, float)), float(mu) * np.abs(np.asarray(f_n, float))
    with np.errstate(divide="ignore", invalid="ignore"):
        zeta = np.where(cap > 0, f_t / np.where(cap > 0, cap, 1.0), np.where(f_t > 0, np.inf, 0.0))
    return zeta, float(np.mean(zeta > 1.0 - PLASTIC_TOL)) if len(zeta) else float("nan")


def force_distribution(f_n, bins=40, f_max=5.0, height=None, slab=2.0):
    """P(f/<f>) of the normal contact forces f_n (M,): (bin centres, probability density)
    over [0, f_max] in units of the mean force; with `height` (M,) (the contacts' heights,
    d), each force in units of the mean of its slab [k slab, (k + 1) slab) instead (a pile
    under gravity carries more force with depth: one mean over every depth mixes
    pressures). Raises ValueError for no forces, negative or non-finite ones, or a zero
    mean (of all forces or of a slab's): P(f/<f>) does not exist there."""
    f = np.asarray(f_n, float)
    if f.size == 0:
        raise ValueError("force_distribution: f_n is empty (no contacts)")
    if not np.all(np.isfinite(f)) or np.any(f < 0):
        raise ValueError("force_distribution: f_n must be finite and >= 0")
    if height is None:
        if not f.mean() > 0:
            raise ValueError("force_distribution: every force is zero (mean force 0)")
        scaled = f / f.mean()
    else:
        slab_of = np.floor(np.asarray(height, float) / slab).astype(int)
        _, index = np.unique(slab_of, return_inverse=True)
        mean = np.bincount(index, weights=f) / np.bincount(index)
        if not np.all(mean > 0):
            raise ValueError(f"force_distribution: every force in the slab of {slab:g} d at "
                             f"z = {slab * np.unique(slab_of)[np.argmin(mean)]:g} d is zero")
        scaled = f / mean[index]
    hist, edges = np.histogram(scaled, bins=bins, range=(0.0, f_max), density=False)
    return 0.5 * (edges[1:] + edges[:-1]), hist / (len(f) * (edges[1] - edges[0]))


def radial_distribution(position, box, periodic, r_max, dr, reference=None, density=None):
    """g(r) of grain centres: pair counts in shells [r, r + dr) around the `reference`
    grains (default all), divided by n_ref density (4/3) pi ((r + dr)^3 - r^3); minimum
    image along periodic axes. density: grains per d^3 (default N / box volume: give it
    for boxes that are not fully periodic). Returns (shell centres, g)."""
    x = np.asarray(position, float)
    n = len(x)
    ref = np.arange(n) if reference is None else np.flatnonzero(reference)
    box, periodic = np.asarray(box, float), np.asarray(periodic, bool)
    edges = np.arange(0.0, r_max + 0.5 * dr, dr)
    counts = np.zeros(len(edges) - 1)
    for start in range(0, len(ref), 512):
        d = x[ref[start:start + 512], None, :] - x[None, :, :]
        d = np.where(periodic, d - box * np.round(d / box), d)
        r = np.sqrt(np.sum(d * d, axis=-1))
        counts += np.histogram(r[r > 0], bins=edges)[0]
    rho = n / np.prod(box) if density is None else density
    shells = 4.0 / 3.0 * np.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    return 0.5 * (edges[1:] + edges[:-1]), counts / (len(ref) * rho * shells)


def slab_packing_fraction(position, radius, z_lo, z_hi, area):
    """Packing fraction of the slab z_lo < z < z_hi (area in d^2): the exact volume of
    each sphere inside the slab, pi [R^2 u - u^3/3] between the slab's limits relative to
    the centre, u clipped to [-R, R]."""
    z, r = np.asarray(position, float)[:, 2], np.asarray(radius, float)
    lo, hi = np.clip(z_lo - z, -r, r), np.clip(z_hi - z, -r, r)
    cap = lambda u: np.pi * (r * r * u - u ** 3 / 3.0)
    return float(np.sum(cap(hi) - cap(lo)) / (area * (z_hi - z_lo)))


def isostaticity(z_mean_no_rattlers, frictional: bool) -> dict:
    """The coordination against the isostatic value (6 frictionless, 4 frictional):
    z, isostatic_z, excess = z - isostatic_z (> 0: hyperstatic)."""
    z_iso = ISOSTATIC_Z[bool(frictional)]
    return dict(z=z_mean_no_rattlers, isostatic_z=z_iso, excess=z_mean_no_rattlers - z_iso)
