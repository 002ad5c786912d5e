"""Dense slab of unit spheres for the benchmarks: `jaxdem.scenes.packing.random_pack`
(an unjammed FIRE pack at phi exactly), settled under gravity with LAMMPS when `lmp`
exists (a loaded pile, as in a real run), cached as .npz. Without LAMMPS the unsettled
pack is used. Grains are ordered by cell (`order_by_cell`) so that neighbour gathers
have some locality.
"""
from __future__ import annotations

import json
import os
import tempfile
import time

import numpy as np

from jaxdem.scenes.packing import bulk_phi, order_by_cell, random_pack


def cached_pack(n: int, phi: float = 0.58, height: float = 20.0, seed: int = 0, cache_dir=None,
                settle_steps: int = 0, lmp=None, verbose: bool = True):
    """`random_pack`, optionally settled under gravity by LAMMPS (`bench_lammps.settle`,
    frictional reference grain, `settle_steps` steps of 1e-4), cached as an .npz under
    `cache_dir` (None: no cache). Returns (position, velocity, angular_velocity, box, info)."""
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
    pos, box, info = random_pack(n, phi, height, seed)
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


