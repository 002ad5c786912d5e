"""Packings: lattice fills, random packings at a given density, and settling under gravity.

- `loose_lattice`: N jittered sites of a loose simple-cubic lattice (a fill to pour).
- `settle`: runs a pile until its translational kinetic energy per grain is below a
  threshold; `weight_energy` scales a packing's threshold to its contact law.
- `random_pack`: an unjammed random packing at packing fraction phi exactly (FIRE on
  a soft-sphere overlap energy, jax-md), e.g. the benchmarks' slab.
"""
from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import minimize, partition

from ..analysis.energy import kinetic_energy
from ..engine.rollout import run, trim_neighbors

SETTLE_KE = 1e-5  # translational kinetic energy per grain (mg d) judged settled (a chute's pile)
SETTLE_FRACTION = 0.4  # a packing is settled below this fraction of its `weight_energy`
MIN_RESOLVED = 10  # the weight's static overlap must span this many round-off steps of the positions
FILL_SPACING = 1.05  # lattice spacing of a loose fill, in max diameters (phi 0.45)


def loose_lattice(rng, lx, ly, z_start, n, spacing, jitter):
    """n points on a jittered simple-cubic lattice filling (lx, ly) from z_start up,
    in random order of the lattice sites of each layer."""
    nx, ny = int(lx // spacing), int(ly // spacing)
    if nx < 1 or ny < 1:
        raise ValueError(f"box ({lx}, {ly}) is smaller than one lattice spacing {spacing}")
    n_layers = -(-n // (nx * ny))
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(n_layers), indexing="ij")
    sites = np.stack([(i.ravel() + 0.5) * lx / nx, (j.ravel() + 0.5) * ly / ny,
                      z_start + k.ravel() * spacing], axis=1)
    sites = sites[np.lexsort((rng.random(len(sites)), sites[:, 2]))][:n]
    return sites + rng.uniform(-jitter, jitter, size=sites.shape)


def translational_energy_per_grain(state) -> float:
    """Translational kinetic energy per mobile grain (mg d; 0 without mobile grains)."""
    n = int(np.sum(~np.asarray(state.frozen)))
    return float(kinetic_energy(state)[0]) / n if n else 0.0


def _weight_contact(scene, params, mass, radius):
    """(normal law, the stiffest k_n, r_eff = R / 2, the overlap at which the law's spring
    force is the mean grain's weight m |g|)."""
    weight = float(np.mean(mass) * np.linalg.norm(np.asarray(params.gravity)))
    k_n = float(np.max(np.asarray(params.normal.k_n)))
    r_eff = 0.5 * float(np.mean(radius))
    law = scene.contact.normal
    return law, k_n, r_eff, float(law.static_overlap(k_n, weight, r_eff))


def weight_overlap(scene, params, mass, radius) -> float:
    """Static overlap (d) of a contact between two grains of the mean radius R of `radius`
    (N,) carrying the weight m |g| of one of the mean mass m of `mass` (N,): the normal
    law's overlap at that force (Hooke m g / k_n, Hertz (m g / k)^(2/3)), r_eff = R / 2,
    the stiffest k_n of several materials."""
    return _weight_contact(scene, params, mass, radius)[3]


def weight_energy(scene, params, mass, radius) -> float:
    """Elastic energy (mg d) of that contact (`weight_overlap`): the normal law's energy at
    delta_w (Hooke (m g)^2 / (2 k_n), Hertz (2/5) m g delta_w). A pile whose translational
    kinetic energy per grain is a fraction of it vibrates with an amplitude below delta_w:
    the contacts of its top grains stay closed, so they can be counted."""
    law, k_n, r_eff, delta = _weight_contact(scene, params, mass, radius)
    return float(law.energy(k_n, delta, r_eff))


def settle(scene, params, state, max_steps, chunk=2000, ke=SETTLE_KE, progress=False):
    """Runs until the translational kinetic energy per mobile grain is below `ke` (mg d,
    checked per chunk) or max_steps, with a progress bar if asked. Returns (state, steps, energy
    per grain at the end, inf if no step ran: a fill at rest is not settled); the state's
    neighbour list trimmed to the settled pile (`rollout.trim_neighbors`: a list grown
    while the fill fell and packed can hold twice the slots the pile needs)."""
    done, energy = 0, float("inf")
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=max_steps, desc="settling", unit="step", dynamic_ncols=True)
    try:
        while done < max_steps and not energy < ke:  # at least one chunk
            n = min(chunk, max_steps - done)
            state, _, _ = run(scene, params, state, n, chunk=n)
            done += n
            energy = translational_energy_per_grain(state)
            if bar is not None:
                bar.set_postfix_str(f"KE/grain = {energy:.2g} mg d (settled below {ke:g})")
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    return trim_neighbors(scene, state), done, energy


def slab_box(n: int, phi: float, height: float = 20.0):
    """Square-footprint slab: Lx = Ly, pile height `height` (d) so N (pi/6) / (Lx Ly H) = phi."""
    volume = n * math.pi / 6.0 / phi
    lx = math.sqrt(volume / height)
    return lx, lx, height


def jittered_lattice(n, lx, ly, h, rng, jitter=0.8):
    """N of the sites of a simple-cubic-ish lattice filling [0,Lx)x[0,Ly)x[0.5,H-0.5],
    chosen at random (the vacancies and a uniform jitter of +-jitter/2 spacings break
    the crystal), so the start is already at the target density with small overlaps."""
    a0 = (lx * ly * (h - 1.0) / n) ** (1.0 / 3.0)
    nx, ny = max(1, int(round(lx / a0))), max(1, int(round(ly / a0)))
    nz = int(math.ceil(n / (nx * ny)))
    ax, ay = lx / nx, ly / ny
    az = (h - 1.0) / max(nz - 1, 1)
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    g = g[rng.choice(len(g), size=n, replace=False)]
    pos = (g + 0.5) * np.array([ax, ay, az]) + np.array([0.0, 0.0, 0.5 - 0.5 * az])
    pos += jitter * (rng.uniform(-0.5, 0.5, (n, 3)) * np.array([ax, ay, az]))
    pos[:, 0] %= lx
    pos[:, 1] %= ly
    pos[:, 2] = np.clip(pos[:, 2], 0.5, h - 0.5)
    return pos


def order_by_cell(pos, *arrays):
    """Sorts grains by 1-d cells, z slowest (the order a lattice generator gives)."""
    cell = np.floor(pos).astype(np.int64)
    order = np.lexsort((cell[:, 0], cell[:, 1], cell[:, 2]))
    return (pos[order],) + tuple(a[order] for a in arrays)


def bulk_phi(pos, box, margin=2.0):
    """Packing fraction from the grain centres in margin < z < z_top - margin (unit spheres)."""
    z = pos[:, 2]
    lo, hi = margin, z.max() - margin
    k = np.count_nonzero((z > lo) & (z < hi))
    return k * math.pi / 6.0 / (box[0] * box[1] * (hi - lo))


def random_pack(n: int, phi: float = 0.58, height: float = 20.0, seed: int = 0, tol: float = 1e-5,
                max_steps: int = 40000, chunk: int = 50):
    """An unjammed random packing of N unit spheres at packing fraction phi exactly, in a
    square slab (`slab_box`) between a floor at z = 0 and a lid at z = height.

    FIRE (jax-md) on a harmonic soft-sphere overlap energy, grain-grain and against
    floor and lid, from a `jittered_lattice`, until no overlap exceeds `tol` d (below
    random close packing, ~0.64, it reaches zero energy: no load-bearing contacts).
    Grains come out ordered by cell (`order_by_cell`).

    Returns (positions (N, 3) float64, (Lx, Ly, H), info: phi, fire_steps,
    max_overlap, seconds, converged, seed).
    """
    lx, ly, h = slab_box(n, phi, height)
    box = np.array([lx, ly, h + 2.0])  # cell-list extent; z is not periodic
    rng = np.random.default_rng(seed)
    pos = jittered_lattice(n, lx, ly, h, rng)

    L = jnp.asarray([lx, ly], dtype=jnp.float32)

    def disp(a, b, **kw):
        d = a - b
        dxy = d[..., :2] - L * jnp.round(d[..., :2] / L)
        return jnp.concatenate([dxy, d[..., 2:]], axis=-1)

    def shift(r, dr, **kw):
        r = r + dr
        rxy = r[..., :2] - L * jnp.floor(r[..., :2] / L)
        return jnp.concatenate([rxy, r[..., 2:]], axis=-1)

    skin = 0.25
    nfn = partition.neighbor_list(disp, box, r_cutoff=1.0 + skin, dr_threshold=skin,
                                  capacity_multiplier=1.25, format=partition.NeighborListFormat.Dense)

    def energy(r, neighbor, **kw):
        idx = neighbor.idx
        d = disp(r[:, None, :], r[jnp.minimum(idx, n - 1)])
        r2 = jnp.sum(d * d, axis=-1)
        valid = (idx < n) & (r2 < 1.0)
        dist = jnp.sqrt(jnp.where(valid, r2, 1.0))
        e_pair = 0.25 * jnp.sum(jnp.where(valid, (1.0 - dist) ** 2, 0.0))  # 1/2 per pair, counted twice
        z = r[:, 2]
        e_wall = 0.5 * jnp.sum(jnp.maximum(0.5 - z, 0.0) ** 2 + jnp.maximum(z - (h - 0.5), 0.0) ** 2)
        return e_pair + e_wall

    def max_overlap(r, neighbor):
        idx = neighbor.idx
        d = disp(r[:, None, :], r[jnp.minimum(idx, n - 1)])
        dist = jnp.sqrt(jnp.sum(d * d, axis=-1))
        ov = jnp.where(idx < n, 1.0 - dist, -1.0)
        z = r[:, 2]
        return jnp.maximum(jnp.max(ov), jnp.max(jnp.maximum(0.5 - z, z - (h - 0.5))))

    init_fn, apply_fn = minimize.fire_descent(energy, shift, dt_start=0.05, dt_max=0.2)

    @jax.jit
    def run_chunk(fire_state, nbrs):
        def body(carry, _):
            s, nb = carry
            nb = nb.update(s.position)
            return (apply_fn(s, neighbor=nb), nb), None
        (s, nb), _ = jax.lax.scan(body, (fire_state, nbrs), None, length=chunk)
        nb = nb.update(s.position)
        return s, nb, max_overlap(s.position, nb)

    t0 = time.perf_counter()
    r = jnp.asarray(pos, dtype=jnp.float32)
    nbrs = nfn.allocate(r)
    fire_state = init_fn(r, neighbor=nbrs)
    steps = 0
    worst = float("inf")
    while steps < max_steps:
        new_state, new_nbrs, worst_j = run_chunk(fire_state, nbrs)
        if new_nbrs.did_buffer_overflow:
            nbrs = nfn.allocate(fire_state.position)
            continue
        fire_state, nbrs = new_state, new_nbrs
        steps += chunk
        worst = float(worst_j)
        if worst < tol:
            break
    pos = np.asarray(fire_state.position, dtype=np.float64)
    (pos,) = order_by_cell(pos)
    info = dict(phi=n * math.pi / 6.0 / (lx * ly * h), fire_steps=steps, max_overlap=worst,
                seconds=time.perf_counter() - t0, converged=bool(worst < tol), seed=seed)
    return pos, (lx, ly, h), info
