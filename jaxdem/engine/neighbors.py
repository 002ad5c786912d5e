"""Neighbour lists on `jax_md.partition` with contact history that survives rebuilds.

The jax-md list is built with `dr_threshold = 0` and cutoff `max_diameter + skin`,
and the rebuild decision is ours (`needs_rebuild`): that is what lets the history be
remapped only on steps that rebuilt, and lets an ensemble share one decision. Inside a
run the list is rebuilt by `update` (jax-md's cell list, our pruning: the same list,
faster). Capacity never overflows silently: both set jax-md's error bits, the host
checks them after each chunk (`overflowed`) and `grow` reallocates with more room.
"""
from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np
from jax_md import partition

from ..scene import Scene
from .space import make_space, minimum_image

OVERFLOW_BITS = int(partition.PEC.NEIGHBOR_LIST_OVERFLOW | partition.PEC.CELL_LIST_OVERFLOW)


def check_scene_box(scene: Scene):
    """Fails loudly where jax-md would silently fall back to O(N^2) candidates."""
    if scene.neighbor_method == "cell" and min(scene.box) < 3.0 * scene.cutoff:
        raise ValueError(
            f"Scene.box={scene.box} is too small for a cell list: every side must be at least "
            f"3 x cutoff = {3 * scene.cutoff:.4g} d (cutoff = max_diameter + skin); "
            "use Scene(neighbor_method='all_pairs') for small systems")


@functools.lru_cache(maxsize=None)
def neighbor_fn(scene: Scene):
    """The jax-md `NeighborListFns` of a scene (cached so compiled code is reused)."""
    check_scene_box(scene)
    displacement_fn, _ = make_space(scene.box, scene.periodic)
    return partition.neighbor_list(
        displacement_fn, np.asarray(scene.box), r_cutoff=scene.cutoff, dr_threshold=0.0,
        capacity_multiplier=1.0, disable_cell_list=scene.neighbor_method == "all_pairs",
        format=partition.NeighborListFormat.Dense, custom_mask_function=_int32_ids)


def _int32_ids(idx):
    """Candidate ids as int32, the dtype of jax-md's list buffer: its all-pairs candidates
    are `jnp.arange(N)`, int64 under x64, and scattering them into the int32 list is a
    FutureWarning in JAX (an error in later releases). jax-md applies this mask to the
    candidates before pruning them."""
    return idx.astype(jnp.int32)


_CANONICAL_CELL_FNS = {}


def _canonical(scene: Scene, nbrs):
    # jax-md makes a fresh cell-list closure at every allocation; the closure depends on
    # the scene alone, so share one per scene to keep pytree structures (and jit caches) equal.
    if nbrs.cell_list_fn is None:
        return nbrs
    fn = _CANONICAL_CELL_FNS.setdefault(scene, nbrs.cell_list_fn)
    return dataclasses.replace(nbrs, cell_list_fn=fn)


# The slot count K of a list is rounded up to a multiple of this: XLA CPU vectorizes the
# per-slot kernels along K, and a K that is not a multiple of the SIMD width leaves a
# scalar tail in every row (8 float32 lanes with AVX2; measured: docs/performance.md)
SLOT_MULTIPLE = 8


def allocate(scene: Scene, position, extra_capacity: int = 2, min_capacity: int = 0,
             min_cell_capacity: int = 0, reference=None, slot_multiple=None):
    """Allocates a Dense list (host, not jittable).

    Args:
      position: (N, 3) positions the list is valid for.
      extra_capacity: slots beyond the measured maximum (neighbours and cell occupancy).
      min_capacity / min_cell_capacity: lower bounds on the capacities after growth.
      reference: positions to build the list at (default `position`); rebuilding at a
        previous list's reference keeps the rebuild schedule of a run unchanged.
      slot_multiple: the slot count is rounded up to a multiple of it where that stays
        below N (default `SLOT_MULTIPLE`; 1: the capacity as measured and bounded, e.g.
        a checkpoint's).
    """
    build_at = position if reference is None else reference
    fns = neighbor_fn(scene)
    nbrs = fns.allocate(build_at, extra_capacity=extra_capacity)
    n = position.shape[0]
    cap = max(nbrs.max_occupancy, min(min_capacity, n - 1))
    multiple = SLOT_MULTIPLE if slot_multiple is None else slot_multiple
    rounded = -(-cap // multiple) * multiple
    cap = rounded if rounded < n else cap
    cell_cap = nbrs.cell_list_capacity
    if cell_cap is not None:
        cell_cap = max(cell_cap, min_cell_capacity)
    if cap != nbrs.max_occupancy or cell_cap != nbrs.cell_list_capacity:
        nbrs = dataclasses.replace(nbrs, max_occupancy=cap, cell_list_capacity=cell_cap)
        nbrs = nbrs.update(build_at)
    return _canonical(scene, nbrs)


# the 27 cells around a cell (and itself), as jax-md orders them
_SHIFTS = np.asarray([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], np.int32)


def update(scene: Scene, nbrs, position):
    """Rebuilds the Dense list at `position` (jittable; capacities fixed).

    With a cell list: jax-md's cell list, then the candidates of the 27 cells around each
    grain kept where the scene's metric puts them within the cutoff, compacted in
    candidate order (the list jax-md's `update` gives, slot order included;
    tests/test_engine.py), without jax-md's second distance pass over every candidate
    (docs/performance.md). The distances are taken per component and the compaction
    finds each slot's cell and place within it from per-cell counts, instead of a
    running count over all 27 x cell-capacity candidates and a scatter (the same list;
    docs/performance.md). Overflow of either capacity sets the same error bits as
    jax-md (sticky).
    """
    if nbrs.cell_list_fn is None:
        return nbrs.update(position)
    n, k_slots = position.shape[0], nbrs.max_occupancy
    cl = nbrs.cell_list_fn.update(position, nbrs.cell_list_capacity)
    cap = cl.id_buffer.shape[3]
    cells = cl.id_buffer.shape[:3]  # (z, y, x) cells: jax-md hashes x fastest
    per_side = jnp.asarray(cells[::-1], jnp.int32)
    neighbour_cells = jnp.mod(cl.particle_cell_id[:, None, :] + _SHIFTS[None], per_side)
    cell_1d = jnp.sum(neighbour_cells * jnp.asarray([1, cells[2], cells[2] * cells[1]], jnp.int32), axis=2)
    cand = cl.id_buffer.reshape(-1, cap)[cell_1d.reshape(-1)].reshape(n, -1)  # (n, 27 cap), cell-major
    partner = jnp.minimum(cand, n - 1)
    d = [minimum_image(position[:, a][:, None] - position[:, a][partner], scene.box[a], scene.periodic[a])
         for a in range(3)]
    keep = ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < scene.cutoff ** 2) & (cand < n)
            & (cand != jnp.arange(n, dtype=cand.dtype)[:, None]))
    # slot s holds the (s + 1)-th kept candidate: its cell is the first whose running
    # count of kept candidates exceeds s, its place in that cell where the cell's own
    # running count passes s minus the cells before
    within = jnp.cumsum(keep.reshape(n, len(_SHIFTS), cap).astype(jnp.int32), axis=2)
    per_cell = within[:, :, -1]
    ends = jnp.cumsum(per_cell, axis=1)
    slots = jnp.arange(k_slots, dtype=jnp.int32)
    cell = jnp.minimum(jnp.sum(ends[:, None, :] <= slots[None, :, None], axis=2), len(_SHIFTS) - 1)
    rank = slots[None, :] - jnp.take_along_axis(ends - per_cell, cell, axis=1)
    place = jnp.sum(jnp.take_along_axis(within, cell[:, :, None], axis=1) <= rank[:, :, None], axis=2)
    found = jnp.take_along_axis(cand, cell * cap + place, axis=1)
    idx = jnp.where(slots[None, :] < ends[:, -1:], found, n).astype(nbrs.idx.dtype)
    err = nbrs.error.update(partition.PEC.CELL_LIST_OVERFLOW, cl.did_buffer_overflow)
    err = err.update(partition.PEC.NEIGHBOR_LIST_OVERFLOW, ends[:, -1].max() > k_slots)
    return dataclasses.replace(nbrs, idx=idx, reference_position=position, error=err)


def needs_rebuild(scene: Scene, position, nbrs):
    """True when some grain moved more than skin/2 since the list was built."""
    displacement_fn, _ = make_space(scene.box, scene.periodic)
    d = displacement_fn(position, nbrs.reference_position)
    return jnp.max(jnp.sum(d * d, axis=-1)) > (0.5 * scene.skin) ** 2


def remap_history(old_idx, new_idx, history):
    """Carries each persisting contact's history to its new slot (matched by partner id).

    Args:
      old_idx: (N, K_old) partner ids before the rebuild (padding = N).
      new_idx: (N, K_new) partner ids after.
      history: (N, K_old, 3).
    Returns:
      (N, K_new, 3), bit-identical for persisting partners, zero for new ones and padding.
    """
    n = old_idx.shape[0]
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    return jnp.sum(jnp.where(match[..., None], history[:, None, :, :], 0.0), axis=2)


def trim(scene: Scene, position, nbrs):
    """The list rebuilt at its reference positions with the slot count it needs there
    (`allocate`: the most listed + spare, rounded), never more than it has; the cell
    capacity is kept, since it orders the grains within each cell: the slots keep their
    order, and a run goes on as it would have, up to the order XLA sums the shorter rows
    in (bit-identical in most cases measured; tests/test_engine.py), faster where the list
    had grown for a denser past (a pile's fall from its fill: docs/performance.md)."""
    new = allocate(scene, position, min_cell_capacity=nbrs.cell_list_capacity or 0,
                   reference=nbrs.reference_position)
    return new if new.max_occupancy < nbrs.max_occupancy else nbrs


def overflowed(nbrs) -> bool:
    """Host check of the capacity error bits."""
    return bool(int(nbrs.error.code) & OVERFLOW_BITS)


def grow(scene: Scene, position, nbrs, factor: float = 1.5):
    """Reallocates a list that overflowed with at least `factor` x its capacities.

    The new list is built at the old list's reference positions, so a re-run of the
    chunk rebuilds on exactly the same steps as a run that had room from the start.
    """
    cap = int(np.ceil(factor * nbrs.max_occupancy)) + 1
    cell_cap = None if nbrs.cell_list_capacity is None else int(np.ceil(factor * nbrs.cell_list_capacity)) + 1
    return allocate(scene, position, min_capacity=cap, min_cell_capacity=cell_cap or 0,
                    reference=nbrs.reference_position)
