"""Initial states, `lax.scan` rollouts, chunked runs with overflow recovery, ensembles.

- `init_state`: validates input and builds a `State` (host).
- `rollout`: jittable, differentiable scan of `n_steps`, returning the final state and
  only what `observe(state)` asks for, optionally with `jax.checkpoint` per step.
- `run`: host loop over jitted chunks (each the same scan); after each chunk checks the
  capacity error bits and non-finite values, grows the neighbour list and re-runs the
  chunk when it overflowed.
- `rollout(..., ensemble=True)` / `run(..., ensemble=True)`: the same for a batch
  (leading axis), members mapped one after another in one compiled call.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import integrate
from . import neighbors as nb
from .. import validate as V
from ..backend import CHUNK_COMPILER_OPTIONS
from .forces import kinematics, total_forces
from ..params import Params
from ..scene import Scene
from .space import make_space
from ..state import State

OVERLAP_TOLERANCE = 0.05  # initial overlap allowed, as a fraction of R_i + R_j


def _check_initial_overlaps(scene, position, radius, tolerance):
    """Rejects coincident grains and overlaps beyond `tolerance` (host, O(N K))."""
    nbrs = None
    if position.shape[0] > 1:
        tmp_scene = scene.replace(skin=0.0) if scene.neighbor_method == "all_pairs" else scene
        nbrs = nb.allocate(tmp_scene, jnp.asarray(position), extra_capacity=0)
        idx = np.asarray(nbrs.idx)
        n = position.shape[0]
        disp, _ = make_space(scene.box, scene.periodic)
        j = np.where(idx < n, idx, 0)
        d = np.asarray(disp(jnp.asarray(position)[:, None, :], jnp.asarray(position)[j]))
        r = np.sqrt((d ** 2).sum(-1))
        rsum = radius[:, None] + radius[j]
        real = idx < n
        if np.any(real & (r < 1e-9 * rsum)):
            i = int(np.argwhere(real & (r < 1e-9 * rsum))[0, 0])
            raise ValueError(f"position: grains {i} and {int(idx[i][np.argmin(np.where(real[i], r[i], np.inf))])} "
                             "coincide (distance 0); initial grains must be separated")
        rel = np.where(real, (rsum - r) / rsum, -np.inf)
        worst = rel.max(initial=-np.inf)
        if worst > tolerance:
            i, k = np.unravel_index(np.argmax(rel), rel.shape)
            raise ValueError(
                f"position: grains {i} and {int(idx[i, k])} overlap by {worst:.3g} of their contact "
                f"distance; initial overlaps must be <= overlap_tolerance = {tolerance} "
                "(pass a larger overlap_tolerance to accept compressed starts)")


def _check_scene_grains(scene, radius, mass, frozen):
    """The grains a scene promises: one radius and mass (monodisperse), no frozen grains."""
    if scene.monodisperse:
        if np.ptp(radius) > 0:
            raise ValueError(f"radius: Scene(monodisperse=True) needs one radius for every grain, got radii "
                             f"{radius.min():.6g} to {radius.max():.6g} d (use monodisperse=False)")
        m = mass[~frozen]
        if m.size and np.ptp(m) > 0:
            raise ValueError(f"mass: Scene(monodisperse=True) needs one mass for every mobile grain, got "
                             f"{m.min():.6g} to {m.max():.6g} m (use monodisperse=False)")
    if not scene.frozen_grains and frozen.any():
        raise ValueError(f"frozen: Scene(frozen_grains=False) has no frozen grains, got {int(frozen.sum())} "
                         "(use frozen_grains=True)")


def init_state(scene: Scene, params: Params, position, radius, mass=None, velocity=None,
               angular_velocity=None, frozen=None, *, overlap_tolerance: float = OVERLAP_TOLERANCE,
               extra_capacity: int = 2, force_dt: bool = False, dtype=None) -> State:
    """Validates inputs and builds the initial `State`.

    Args:
      position: (N, 3) d.  radius: (N,) or scalar, d.  mass: (N,) m (default: density
        of a unit-diameter grain of mass 1, m = (2R)^3).  velocity, angular_velocity: (N, 3).
      frozen: (N,) bool, grains that are not integrated (rough walls).
      overlap_tolerance: largest initial overlap as a fraction of R_i + R_j.
      extra_capacity: neighbour slots beyond the measured maximum.
      force_dt: accept dt > t_c/5.
    """
    if dtype is None:
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    V.check_params(scene, params)
    position = np.array(position, dtype=float)  # a copy: wrapped in place below (input may be a jax view)
    if position.ndim != 2 or position.shape[1] != 3 or position.shape[0] < 1:
        raise ValueError(f"position must have shape (N, 3) with N >= 1, got {position.shape}")
    n = position.shape[0]
    V.check_finite("position", position)
    radius = np.broadcast_to(np.asarray(radius, dtype=float), (n,)).copy()
    V.check_range("radius", radius, 0.0, scene.max_diameter / 2, low_open=True)
    mass = (2.0 * radius) ** 3 if mass is None else np.broadcast_to(np.asarray(mass, dtype=float), (n,)).copy()
    V.check_range("mass", mass, 0.0, low_open=True)
    velocity = np.zeros((n, 3)) if velocity is None else np.asarray(velocity, dtype=float).reshape(n, 3)
    V.check_finite("velocity", velocity)
    frozen = np.zeros(n, bool) if frozen is None else np.asarray(frozen, dtype=bool).reshape(n)
    _check_scene_grains(scene, radius, mass, frozen)
    if angular_velocity is not None:
        angular_velocity = np.asarray(angular_velocity, dtype=float).reshape(n, 3)
        V.check_finite("angular_velocity", angular_velocity)
    V.check_range("overlap_tolerance", overlap_tolerance, 0.0, 1.0)
    for a, periodic in enumerate(scene.periodic):
        if periodic:
            position[:, a] = np.mod(position[:, a], scene.box[a])
    _check_initial_overlaps(scene, position, radius, overlap_tolerance)
    V.check_time_step(scene, params, mass, radius, frozen, force=force_dt,
                      impact_speed=max(1.0, float(np.abs(velocity).max()) * 2))

    f = lambda a: jnp.asarray(a, dtype=dtype)
    x = f(position)
    neighbor = nb.allocate(scene, x, extra_capacity=extra_capacity) if n > 1 else None
    k = 0 if neighbor is None else neighbor.idx.shape[1]
    h = scene.contact.history_size
    zeros = jnp.zeros((n, 3), dtype)
    rot = scene.rotation
    w = (f(angular_velocity) if angular_velocity is not None else zeros) if rot else None
    state = State(
        position=x, velocity=f(velocity), angular_velocity=w, force=zeros,
        torque=zeros if rot else None, force_prev=None, torque_prev=None,
        history=jnp.zeros((n, k, h), dtype) if h and neighbor is not None else None,
        wall_history=jnp.zeros((n, len(scene.walls), h), dtype) if h and scene.walls else None,
        radius=f(radius), mass=f(mass), frozen=jnp.asarray(frozen), neighbor=neighbor,
        step=jnp.zeros((), jnp.int32),
        position_residual=f(position - np.asarray(x, float)) if scene.compensated_positions else None)
    return initial_forces(scene, params, state)


@functools.partial(jax.jit, static_argnums=0)
def initial_forces(scene: Scene, params: Params, state: State) -> State:
    """Fills `force`/`torque` at the current positions (history unchanged). Jitted
    (once per scene): evaluated op by op, each primitive compiled on a first call."""
    kin = kinematics(state.position, state.velocity, state.velocity, state.angular_velocity,
                     state.angular_velocity, state.radius, state.mass, state.frozen, scene.frozen_mass,
                     state.position_residual)
    # Zero dt: forces of the current contacts without integrating their slip again.
    f = total_forces(scene, params.replace(dt=jnp.zeros_like(params.dt)), kin, state.neighbor,
                     state.history, state.wall_history)
    force = f.force + state.mass[:, None] * params.gravity[None, :]
    changes = dict(force=force)
    if scene.rotation:
        changes["torque"] = f.torque
    if scene.integrator == "extrapolated":
        changes["force_prev"] = jnp.stack([force, force])
        if integrate.extrapolates_spin(scene):
            changes["torque_prev"] = jnp.stack([f.torque, f.torque])
    return state.replace(**changes)


@dataclasses.dataclass(frozen=True)
class ObserveWithParams:
    """An observation that reads the parameters as well: `fn(params, state) -> pytree`,
    passed as `observe` to `rollout` or `run`. The parameters are then arguments of the
    compiled chunk, not constants of the observation, so runs with other parameter
    values (another friction, another tilt) reuse the compiled program: a compiled chunk
    is keyed by the observation's identity (keep one instance per observation)."""

    fn: Callable


def rollout(scene: Scene, params: Params, state: State, n_steps: int,
            observe: Optional[Callable] = None, checkpoint: bool = False, ensemble: bool = False,
            observe_every: int = 1):
    """Scans `n_steps` steps (jittable and differentiable; capacity fixed).

    Args:
      observe: `observe(state) -> pytree`, recorded after every `observe_every`-th step
        (None: nothing), or an `ObserveWithParams` (then `fn(params, state)`, each
        member's own params in an ensemble); `n_steps` must be a multiple of `observe_every`.
      checkpoint: wrap the step in `jax.checkpoint` (reverse-mode memory O(state) per step).
      ensemble: params and state carry a leading batch axis; members run one after
        another inside the compiled call (`lax.map` over the batch), each rebuilding
        its list exactly when it would alone. Where several JAX devices hold the batch
        axis, each device maps over its share (`jax.shard_map`). Faster than `vmap` of
        the step on CPU, where batched gathers are slow (experiments/sweep_cost.py).
    Returns:
      (final state, stacked observations or None: (n_steps // observe_every, ...), with
       the batch axis second for an ensemble).
    """
    if observe_every < 1 or n_steps % observe_every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of observe_every ({observe_every}) >= 1")
    if ensemble:
        return _ensemble_rollout(scene, params, state, n_steps, observe, checkpoint, observe_every)
    if isinstance(observe, ObserveWithParams):
        observe = functools.partial(observe.fn, params)

    def body(s, _):
        s = integrate.step(scene, params, s)
        return s, (None if observe is None or observe_every > 1 else observe(s))

    if checkpoint:
        body = jax.checkpoint(body)
    if observe is None or observe_every == 1:
        return lax.scan(body, state, None, length=n_steps)

    def every(s, _):
        s, _ = lax.scan(body, s, None, length=observe_every)
        return s, observe(s)

    return lax.scan(every, state, None, length=n_steps // observe_every)


def _ensemble_rollout(scene, params, state, n_steps, observe, checkpoint, observe_every):
    def members(p, s):
        return lax.map(lambda ps: rollout(scene, ps[0], ps[1], n_steps, observe, checkpoint,
                                          observe_every=observe_every), (p, s))

    n_dev = jax.device_count()
    if n_dev > 1 and state.position.shape[0] % n_dev == 0:
        mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("batch",))
        spec = jax.sharding.PartitionSpec("batch")
        members = jax.shard_map(members, mesh=mesh, in_specs=(spec, spec), out_specs=spec)
    final, obs = members(params, state)
    return final, (None if obs is None else jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), obs))


_STATIC = ("scene", "n_steps", "observe", "checkpoint", "ensemble", "observe_every")
_CHUNK_JIT = {friction: jax.jit(rollout, static_argnames=_STATIC, compiler_options=options)
              for friction, options in CHUNK_COMPILER_OPTIONS.items()}


def _rollout_jit(scene, params, state, n_steps, observe, ensemble, observe_every=1):
    """One jitted chunk of `run` (the scan, with the chunk compiler options), compiled per scene."""
    return _CHUNK_JIT[scene.friction](scene, params, state, n_steps, observe, ensemble=ensemble,
                                      observe_every=observe_every)


def _error_code(state):
    if state.neighbor is None:
        return 0
    return int(np.bitwise_or.reduce(np.asarray(state.neighbor.error.code).reshape(-1)))


def _with_neighbor(state, new):
    """`state` with neighbour list `new`, history carried by partner id."""
    hist = None if state.history is None else nb.remap_history(state.neighbor.idx, new.idx, state.history)
    return state.replace(neighbor=new, history=hist)


def trim_neighbors(scene: Scene, state: State) -> State:
    """`state` with its neighbour list trimmed to the slots it needs (`neighbors.trim`:
    the run from it is the run from `state` up to the order of the row sums), history
    carried by partner id. For one system (not a batch)."""
    if state.neighbor is None:
        return state
    new = nb.trim(scene, state.position, state.neighbor)
    return state if new is state.neighbor else _with_neighbor(state, new)


def _grow(scene, state, ensemble):
    """Reallocates the neighbour list(s) with more room."""
    if not ensemble:
        return _with_neighbor(state, nb.grow(scene, state.position, state.neighbor))
    members = [jax.tree.map(lambda a, b=b: a[b], state) for b in range(state.position.shape[0])]
    return stack_states(scene, [_grow(scene, m, False) for m in members])


def stack_states(scene: Scene, states):
    """Stacks states into a batch with common neighbour capacities (lists rebuilt at
    each member's reference positions, history carried by partner id). A rebuilt list
    can need more room than any member had (its occupancy at the reference plus the
    allocation's spare slots): the members are then rebuilt once more at the largest."""
    if states[0].neighbor is not None:
        def largest(lists):
            cells = [n.cell_list_capacity for n in lists]
            return max(n.max_occupancy for n in lists), None if cells[0] is None else max(cells)

        def rebuilt(cap, cell):
            return [nb.allocate(scene, s.position, min_capacity=cap, min_cell_capacity=cell or 0,
                                reference=s.neighbor.reference_position) for s in states]

        lists = rebuilt(*largest([s.neighbor for s in states]))
        if len({(n.max_occupancy, n.cell_list_capacity) for n in lists}) > 1:
            lists = rebuilt(*largest(lists))
        states = [_with_neighbor(s, n) for s, n in zip(states, lists)]
    return jax.tree.map(lambda *a: jnp.stack(a), *states)


def run(scene: Scene, params: Params, state: State, n_steps: int, observe: Optional[Callable] = None,
        chunk: int = 1000, ensemble: bool = False, progress: Optional[Callable] = None,
        observe_every: int = 1, keep_observations: bool = True):
    """Runs `n_steps` in jitted chunks; never loses contacts to a full buffer.

    After each chunk the host checks the overflow bits: on overflow the list grows and
    the chunk is re-run from its start. Non-finite positions or velocities raise
    FloatingPointError naming the chunk.

    Args:
      observe, observe_every: as `rollout` (chunks must be multiples of observe_every).
      progress: optional `progress(steps_done, state, observations of the chunk)` called
        after each chunk.
      keep_observations: False drops each chunk's observations after `progress` (for
        long runs that reduce them there).
    Returns:
      (final state, observations concatenated over chunks (None if `observe` is None or
       not kept), number of capacity regrowths).
    """
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if observe is not None and (observe_every < 1 or chunk % observe_every or n_steps % observe_every):
        raise ValueError(f"chunk ({chunk}) and n_steps ({n_steps}) must be multiples of observe_every "
                         f"({observe_every}) >= 1")
    done, obs, regrowths = 0, [], 0
    while done < n_steps:
        n = min(chunk, n_steps - done)
        new, o = _rollout_jit(scene, params, state, n, observe, ensemble, observe_every)
        if _error_code(new) & nb.OVERFLOW_BITS:
            state = _grow(scene, state, ensemble)
            regrowths += 1
            continue
        if not (np.all(np.isfinite(np.asarray(new.position))) and np.all(np.isfinite(np.asarray(new.velocity)))):
            raise FloatingPointError(
                f"non-finite positions or velocities in steps {done}..{done + n}: the time step is "
                "too large for the contact stiffness or the input is invalid")
        state = new
        if o is not None and keep_observations:
            obs.append(o)
        done += n
        if progress is not None:
            progress(done, state, o)
    observations = None if not obs else jax.tree.map(lambda *a: jnp.concatenate(a, axis=0), *obs)
    return state, observations, regrowths
