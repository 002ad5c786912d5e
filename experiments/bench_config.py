"""Dense slab of unit spheres for benchmarks: random pack at phi, settled under gravity.

1. `jittered_lattice`: N random sites of a lattice at the target density, jittered.
2. `random_pack`: FIRE on a harmonic soft-sphere overlap energy (grain-grain, a floor at
   z = 0 and a lid at z = H) until no overlap exceeds `tol` d. Below random close
   packing (~0.64) this reaches zero energy: an unjammed random pack with packing
   fraction N (pi/6) / (Lx Ly H) exactly, but no load-bearing contacts.
3. `cached_pack(settle_steps=...)`: lets that pack settle under gravity with LAMMPS
   (frictional reference grain), so that the benchmark sees a loaded pile, as in a
   real run; cached as .npz. Without LAMMPS the unsettled pack is used.
Grains are ordered by cell (z, y, x slabs of 1 d), the order a lattice generator
would give, so that neighbour gathers have some locality.

Uses jax_md's cell list and FIRE; nothing from the jaxdem force code.
"""
from __future__ import annotations

import math
import time

import numpy as np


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


def cached_pack(n: int, phi: float = 0.58, height: float = 20.0, seed: int = 0, cache_dir=None,
                settle_steps: int = 0, lmp=None, verbose: bool = True):
    """`random_pack`, optionally settled under gravity by LAMMPS (`bench_lammps.settle`,
    frictional reference grain, `settle_steps` steps of 1e-4), cached as an .npz under
    `cache_dir` (None: no cache). Returns (position, velocity, angular_velocity, box, info)."""
    import json
    import os
    import tempfile
    settle_steps = settle_steps if lmp else 0
    path = None
    if cache_dir is not None:
        os.makedirs(cache_dir, exist_ok=True)
        path = os.path.join(cache_dir, f"pack_N{n}_phi{phi:g}_H{height:g}_seed{seed}_settle{settle_steps}.npz")
        if os.path.exists(path):
            z = np.load(path)
            info = json.loads(str(z["info"]))
            info["cached"] = path
            if verbose:
                print(f"  config N={n}: cached {path}", flush=True)
            return z["position"], z["velocity"], z["angular_velocity"], tuple(float(b) for b in z["box"]), info
    pos, box, info = random_pack(n, phi, height, seed, verbose=verbose)
    vel = np.zeros_like(pos)
    omega = np.zeros_like(pos)
    info["phi_bulk_unsettled"] = bulk_phi(pos, box)
    if settle_steps:
        from bench_lammps import settle
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="settle_") as tmp:
            pos, vel, omega, sinfo = settle(lmp, pos, (box[0], box[1], box[2] + 2.0), settle_steps, tmp)
        info.update(sinfo)
        pos, vel, omega = order_by_cell(pos, vel, omega)
        if verbose:
            print(f"  settled N={n} with LAMMPS: {settle_steps} steps in {time.perf_counter() - t0:.1f} s, "
                  f"KE/grain {sinfo['settle_ke_per_grain']:.2e}, top z {pos[:, 2].max():.3f}", flush=True)
    info["phi_bulk"] = bulk_phi(pos, box)
    info["z_top"] = float(pos[:, 2].max())
    info["cached"] = False
    if path is not None:
        np.savez(path, position=pos, velocity=vel, angular_velocity=omega, box=np.asarray(box),
                 info=json.dumps(info))
    return pos, vel, omega, box, info


def random_pack(n: int, phi: float = 0.58, height: float = 20.0, seed: int = 0, tol: float = 1e-5,
                max_steps: int = 40000, chunk: int = 50, verbose: bool = True):
    """Returns (positions (N, 3) float64, (Lx, Ly, H), info dict)."""
    import jax
    import jax.numpy as jnp
    from jax_md import minimize, partition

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
    if verbose:
        print(f"  config N={n}: box {lx:.3f} x {ly:.3f} x {h:.1f}, phi={info['phi']:.4f}, "
              f"FIRE {steps} steps, max overlap {worst:.2e} d, {info['seconds']:.1f} s", flush=True)
    return pos, (lx, ly, h), info
